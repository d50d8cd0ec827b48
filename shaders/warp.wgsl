// STTF feature warp: every slot's [C, H, W] map resampled into the ego frame, bilinear with
// align_corners semantics (pixel centres at integer coordinates) and zeros outside the map.
// The host folds CoBEVT's transpose-and-flip into one map per slot: destination (row, col) ->
// source (row, col), rows `a` and `b` of a 2x3 matrix. One invocation per (slot, pixel).
// It writes the map twice: channel-first for CoMoE and the outputs, token-major for
// SwapFusion (so no transpose follows). Slots past `used[0]` hold no agent: zeros, no taps.

struct Params {
    slots: u32,
    channels: u32,
    height: u32,
    width: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
// per slot: vec4(a0, a1, a2, _), vec4(b0, b1, b2, _)
@group(0) @binding(2) var<storage, read> maps: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;            // [L, C, H, W]
@group(0) @binding(4) var<storage, read_write> tokens: array<vec4<f32>>;  // [L, H, W, C]
@group(0) @binding(5) var<storage, read> used: array<u32>;                // slots with agents

//#include sttf_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let area = p.height * p.width;
    if (i >= p.slots * area) {
        return;
    }
    let slot = i / area;
    let pixel = i % area;
    let src_cell = source_cell(maps[2u * slot], maps[2u * slot + 1u], pixel, p.width);
    let sr = src_cell.x;
    let sc = src_cell.y;
    let r0 = floor(sr);
    let c0 = floor(sc);
    let fr = sr - r0;
    let fc = sc - c0;
    // The four taps and their weights; a tap outside the map contributes zero.
    var offs: array<u32, 4>;
    var wts: array<f32, 4>;
    var n = 0u;
    for (var t = 0u; t < 4u; t++) {
        let rr = r0 + f32(t / 2u);
        let cc = c0 + f32(t % 2u);
        if (rr >= 0.0 && rr <= f32(p.height - 1u) && cc >= 0.0 && cc <= f32(p.width - 1u)) {
            let wr = select(1.0 - fr, fr, t / 2u == 1u);
            let wc = select(1.0 - fc, fc, t % 2u == 1u);
            offs[n] = u32(rr) * p.width + u32(cc);
            wts[n] = wr * wc;
            n++;
        }
    }
    if (slot >= used[0]) {
        n = 0u;
    }
    let base = slot * p.channels * area;
    let token = (slot * area + pixel) * (p.channels / 4u);
    for (var c4 = 0u; c4 < p.channels / 4u; c4++) {
        var v = vec4<f32>(0.0);
        for (var e = 0u; e < 4u; e++) {
            let plane = base + (c4 * 4u + e) * area;
            var s = 0.0;
            for (var t = 0u; t < n; t++) {
                s += wts[t] * src[plane + offs[t]];
            }
            dst[plane + pixel] = s;
            v[e] = s;
        }
        tokens[token + c4] = v;
    }
}
