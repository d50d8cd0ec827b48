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

struct Params {
    sets: u32,
    in_channels: u32,
    out_channels: u32,
    height: u32, // of the output
    width: u32,
    // bit 0: residual, bit 1: bias, bit 2: ReLU, bit 3: nearest x2 upsample of the input
    flags: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;             // [C_in, h, w]
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>; // [K, 3, 3, C_in, C_out/4]
@group(0) @binding(3) var<storage, read> enabled: array<f32>;       // [K]
@group(0) @binding(4) var<storage, read> bias: array<vec4<f32>>;    // [C_out/4]
@group(0) @binding(5) var<storage, read_write> out: array<f32>;     // [K, C_out, H, W]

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
