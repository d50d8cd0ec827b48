// The experts' dynamic 3x3 convolutions, all in one dispatch: for each expert k,
// out[k, o, p] = (x[o, p] when residual) + sum_{i, ky, kx} x[i, p + (ky-1, kx-1)] W_k[i, ky, kx, o],
// zero padding, no bias (the generated bias is already inside W_k's product, see dmoe.rs).
// W_k is laid out [in, ky, kx, out] (the generator's columns are permuted at load), so one vec4
// load gives four output channels. One invocation per (4 output channels, pixel, expert).
// Experts whose enable flag is zero (padded slots) write zeros.

struct Params {
    experts: u32,
    channels: u32,
    height: u32,
    width: u32,
    residual: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;            // [C, H, W]
@group(0) @binding(2) var<storage, read> kernels: array<vec4<f32>>; // [K, C, 3, 3, C/4]
@group(0) @binding(3) var<storage, read> enabled: array<f32>;      // [K]
@group(0) @binding(4) var<storage, read_write> out: array<f32>;    // [K, C, H, W]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let area = p.height * p.width;
    let pixel = gid.x;
    let o4 = gid.y;
    let k = gid.z;
    let c4 = p.channels / 4u;
    if (pixel >= area || o4 >= c4 || k >= p.experts) {
        return;
    }
    let row = i32(pixel / p.width);
    let col = i32(pixel % p.width);
    var acc = vec4<f32>(0.0);
    if (enabled[k] != 0.0) {
        let wbase = k * p.channels * 9u * c4;
        for (var i = 0u; i < p.channels; i++) {
            let plane = i * area;
            for (var t = 0u; t < 9u; t++) {
                let r = row + i32(t / 3u) - 1;
                let c = col + i32(t % 3u) - 1;
                if (r >= 0 && r < i32(p.height) && c >= 0 && c < i32(p.width)) {
                    let v = x[plane + u32(r) * p.width + u32(c)];
                    acc += v * kernels[wbase + (i * 9u + t) * c4 + o4];
                }
            }
        }
    }
    let obase = (k * p.channels + o4 * 4u) * area + pixel;
    for (var e = 0u; e < 4u; e++) {
        var v = acc[e];
        if (p.residual != 0u) {
            v += x[(o4 * 4u + e) * area + pixel];
        }
        out[obase + e * area] = v;
    }
}
