// The maps and epilogue shared by conv2d.wgsl, conv2d_subgroup.wgsl and the other conv2d kernels
// (pulled in with `//#include conv2d_common`; the parameters and weights are conv2d_params_common.wgsl's):
// a square kernel of any size, any stride, zero padding, over a batch of images with one weight
// set (the camera encoder's convs, BatchNorm folded at load).
// Maps are channel-first [images, C, H, W], or channel-blocked [images, C/4, H, W, 4]
// (IN_BLOCKED, OUT_BLOCKED): four channels of a cell in one vec4, so that one load or store moves
// four values (every storage access is a per-lane loop on lavapipe); ResNet's maps are blocked.

const IN_BLOCKED: bool = {{IN_BLOCKED}};

//#include conv2d_params_common

//#if {{IN_BLOCKED}}
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;       // [images, C_in/4, H_in, W_in, 4]
//#else
@group(0) @binding(1) var<storage, read> x: array<f32>;             // [images, C_in, H_in, W_in]
//#endif
//#if {{OUT_BLOCKED}}
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>; // [images, C_out/4, H_out, W_out, 4]
//#else
@group(0) @binding(4) var<storage, read_write> out: array<f32>;     // [images, C_out, H_out, W_out]
//#endif

// The BatchNorm scale, the bias, the residual in `out`, ReLU, for output channels o4 * 4 .. + 3 of one pixel, stored.
fn finish(acc: vec4<f32>, o4: u32, pixel: u32, image: u32) {
    var v = acc;
    if ((p.flags & FLAG_SCALE) != 0u) {
        v *= bias[p.out_channels / 4u + o4];
    }
    if ((p.flags & FLAG_BIAS) != 0u) {
        v += bias[o4];
    }
    let area = p.out_height * p.out_width;
//#if {{OUT_BLOCKED}}
    let at = (image * (p.out_channels / 4u) + o4) * area + pixel;
    if ((p.flags & FLAG_ADD) != 0u) {
        v += out[at];
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        v = max(v, vec4<f32>(0.0));
    }
    out[at] = v;
//#else
    let base = (image * p.out_channels + o4 * 4u) * area + pixel;
    for (var e = 0u; e < 4u; e++) {
        var s = v[e];
        if ((p.flags & FLAG_ADD) != 0u) {
            s += out[base + e * area];
        }
        if ((p.flags & FLAG_RELU) != 0u) {
            s = max(s, 0.0);
        }
        out[base + e * area] = s;
    }
//#endif
}
