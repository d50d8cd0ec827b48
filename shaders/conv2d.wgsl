// 2-D convolution, any square kernel, stride and zero padding, for any adapter:
// out[n, o, y, x] = act(bias[o] + sum_{i, ky, kx} in[n, i, y*s + ky - pad, x*s + kx - pad]
//                   W[ky, kx, i, o] (+ out[n, o, y, x] with FLAG_ADD)).
// One invocation per (output pixel, 4 output channels, image); weights [ky, kx, in, out] so
// one vec4 load gives the four channels.

//#include conv2d_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let area = p.out_height * p.out_width;
    let pixel = gid.x;
    let o4 = gid.y;
    let image = gid.z;
    let c4 = p.out_channels / 4u;
    if (pixel >= area || o4 >= c4 || image >= p.images) {
        return;
    }
    let in_area = p.in_height * p.in_width;
    let top = i32((pixel / p.out_width) * p.stride) - i32(p.padding);
    let left = i32((pixel % p.out_width) * p.stride) - i32(p.padding);
    // (in units of x's elements: floats, or vec4s of four channels)
    let x0 = image * select(p.in_channels, p.in_channels / 4u, IN_BLOCKED) * in_area;
    var acc = vec4<f32>(0.0);
    for (var t = 0u; t < p.kernel * p.kernel; t++) {
        let r = top + i32(t / p.kernel);
        let c = left + i32(t % p.kernel);
        if (r < 0 || c < 0 || r >= i32(p.in_height) || c >= i32(p.in_width)) {
            continue;
        }
        let src = x0 + u32(r) * p.in_width + u32(c);
//#if {{IN_BLOCKED}}
        for (var i = 0u; i < p.in_channels; i += 4u) {
            let xv = x[src + (i / 4u) * in_area];
            let w0 = (t * p.in_channels + i) * c4 + o4;
            acc += xv.x * weight4(w0) + xv.y * weight4(w0 + c4) + xv.z * weight4(w0 + 2u * c4) + xv.w * weight4(w0 + 3u * c4);
        }
//#else
        for (var i = 0u; i < p.in_channels; i++) {
            acc += x[src + i * in_area] * weight4((t * p.in_channels + i) * c4 + o4);
        }
//#endif
    }
    finish(acc, o4, pixel, image);
}
