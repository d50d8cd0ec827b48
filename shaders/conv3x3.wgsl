// 3x3 convolutions, stride 1, zero padding 1, for a batch of weight sets in one dispatch:
// out[k, o, p] = bias[o] + sum_{i, ky, kx} in[i, p + (ky-1, kx-1)] W_k[i, ky, kx, o]
//                (+ in[o, p] when residual), then ReLU when asked.
// Serves the DMoE experts (one weight set per expert, generated per frame) and the decoder and
// heads (one fixed set, BatchNorm folded in at load).
// With UPSAMPLE the input is the half-size map and is read as its nearest x2 upsampling, so the
// decoder never stores the upsampled map.
// Weights are laid out [ky, kx, in, out] so one vec4 load gives four output channels; one
// invocation per (4 output channels, output pixel, weight set). Sets whose enable flag is zero
// write zeros (padded DMoE slots).

//#include conv3x3_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let area = p.height * p.width;
    let pixel = gid.x;
    let o4 = gid.y;
    let k = gid.z;
    let c4 = p.out_channels / 4u;
    if (pixel >= area || o4 >= c4 || k >= p.sets) {
        return;
    }
    let up = (p.flags & 8u) != 0u;
    let shift = select(0u, 1u, up);
    let in_w = p.width >> shift;
    let in_area = (p.height >> shift) * in_w;
    let row = i32(pixel / p.width);
    let col = i32(pixel % p.width);
    var acc = vec4<f32>(0.0);
    if (enabled[k] != 0.0) {
        if ((p.flags & 2u) != 0u) {
            acc = bias[o4];
        }
        let wbase = k * p.in_channels * 9u * c4;
        for (var t = 0u; t < 9u; t++) {
            let r = row + i32(t / 3u) - 1;
            let c = col + i32(t % 3u) - 1;
            if (r < 0 || r >= i32(p.height) || c < 0 || c >= i32(p.width)) {
                continue;
            }
            let src = (u32(r) >> shift) * in_w + (u32(c) >> shift);
            for (var i = 0u; i < p.in_channels; i++) {
                acc += x[i * in_area + src] * weights[wbase + (t * p.in_channels + i) * c4 + o4];
            }
        }
    }
    if ((p.flags & 4u) != 0u) {
        acc = max(acc, vec4<f32>(0.0));
    }
    let obase = (k * p.out_channels + o4 * 4u) * area + pixel;
    for (var e = 0u; e < 4u; e++) {
        var v = acc[e];
        if ((p.flags & 1u) != 0u) {
            v += x[(o4 * 4u + e) * area + pixel];
        }
        out[obase + e * area] = v;
    }
}
