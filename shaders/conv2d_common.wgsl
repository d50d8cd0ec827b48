// The parameters and bindings shared by conv2d.wgsl and conv2d_subgroup.wgsl (pulled in with
// `//#include conv2d_common`): a square kernel of any size, any stride, zero padding, over a
// batch of images with one weight set (the camera encoder's convs, BatchNorm folded at load).
// Maps are channel-first [images, C, H, W], or channel-blocked [images, C/4, H, W, 4]
// (IN_BLOCKED, OUT_BLOCKED): four channels of a cell in one vec4, so that one load or store moves
// four values (every storage access is a per-lane loop on lavapipe); ResNet's maps are blocked.

const IN_BLOCKED: bool = {{IN_BLOCKED}};

struct Params {
    images: u32,
    in_channels: u32, // a multiple of 4 (the RGB input is padded with a zero channel)
    out_channels: u32, // a multiple of 4 (the weights padded with zero output channels)
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    // FLAG_* bits below
    flags: u32,
    _pad0: u32,
}

// The flag bits, defined here once (ops::conv2d::FLAGS must agree: a test reads these lines).
const FLAG_BIAS: u32 = 1u;
const FLAG_RELU: u32 = 2u;
// out = act(conv + bias + out): the residual already sits in the output buffer (a ResNet
// block's identity or downsample branch), added before the activation
const FLAG_ADD: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Params;
//#if {{IN_BLOCKED}}
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;       // [images, C_in/4, H_in, W_in, 4]
//#else
@group(0) @binding(1) var<storage, read> x: array<f32>;             // [images, C_in, H_in, W_in]
//#endif
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>; // [k, k, C_in, C_out / 4]
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;    // [C_out / 4]
//#if {{OUT_BLOCKED}}
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>; // [images, C_out/4, H_out, W_out, 4]
//#else
@group(0) @binding(4) var<storage, read_write> out: array<f32>;     // [images, C_out, H_out, W_out]
//#endif

// Bias, the residual in `out`, ReLU, for output channels o4 * 4 .. + 3 of one pixel, stored.
fn finish(acc: vec4<f32>, o4: u32, pixel: u32, image: u32) {
    var v = acc;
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
