// 3x3 convolutions, stride 1, padding 1 (zeros, or the mode in flags bits 4-5), for a batch of
// weight sets in one dispatch:
// out[k, o, p] = bias[o] + sum_{i, ky, kx} in[i, p + (ky-1, kx-1)] W_k[i, ky, kx, o]
//                then ReLU when asked, then + in[o, p] when residual (F_res = F_c + conv).
// Serves the CoMoE experts (one weight set per expert, generated per frame) and the decoder and
// heads (one fixed set, BatchNorm folded in at load).
// With UPSAMPLE the input is the half-size map and the conv is of its nearest x2 upsampling,
// computed as the 2x2 conv of ops::conv::subpixel_layout that this output cell's parity selects
// (4 taps instead of 9; the decoder never stores the upsampled map).
// Weights are laid out [ky, kx, in, out] so one vec4 load gives four output channels; one
// invocation per (4 output channels, output pixel, weight set). Sets whose enable flag is zero
// write zeros (padded CoMoE slots).

//#include conv3x3_common
@group(0) @binding(1) var<storage, read> x: array<f32>;         // [C_in, h, w]
@group(0) @binding(5) var<storage, read_write> out: array<f32>; // [K, C_out, H, W]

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
    let up = (p.flags & FLAG_UPSAMPLE) != 0u;
    let shift = select(0u, 1u, up);
    let in_h = p.height >> shift;
    let in_w = p.width >> shift;
    let in_area = in_h * in_w;
    let row = i32(pixel / p.width);
    let col = i32(pixel % p.width);
    // 3x3 taps around (row, col), or the 2x2 taps of this cell's parity around (row, col) / 2.
    let taps = select(9u, 4u, up);
    let side = select(3u, 2u, up);
    let parity = select(0u, u32(row % 2) * 2u + u32(col % 2), up);
    let base_r = select(row - 1, (row >> 1u) + (row % 2) - 1, up);
    let base_c = select(col - 1, (col >> 1u) + (col % 2) - 1, up);
    var acc = vec4<f32>(0.0);
    if (enabled[k] != 0.0) {
        if ((p.flags & FLAG_BIAS) != 0u) {
            acc = bias[o4];
        }
        let wbase = select(k, k * 4u + parity, up) * taps * p.in_channels * c4;
        for (var t = 0u; t < taps; t++) {
            let r = padded_index(base_r + i32(t / side), i32(in_h));
            let c = padded_index(base_c + i32(t % side), i32(in_w));
            if (r < 0 || c < 0) {
                continue;
            }
            let src = u32(r) * in_w + u32(c);
            for (var i = 0u; i < p.in_channels; i++) {
                acc += x[i * in_area + src] * ld_w(wbase + (t * p.in_channels + i) * c4 + o4);
            }
        }
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        acc = max(acc, vec4<f32>(0.0));
    }
    let obase = (k * p.out_channels + o4 * 4u) * area + pixel;
    for (var e = 0u; e < 4u; e++) {
        var v = acc[e];
        if ((p.flags & FLAG_RESIDUAL) != 0u) {
            v += x[(o4 * 4u + e) * area + pixel];
        }
        out[obase + e * area] = v;
    }
}
