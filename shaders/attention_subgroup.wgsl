// Window / grid attention of SwapFusion for adapters where subgroup shuffles are cheap and loads
// are not (lavapipe). Same contract as attention.wgsl: online softmax, masked keys skipped,
// the 3-D relative-position bias from the table.
//
// A workgroup is one subgroup: SG queries of one (group, head). The key loop is the same for
// every lane, so each key's k and v are loaded once per subgroup - lane d loads vec4 d of them
// (d < dim_head / 4 <= SG) - and every lane takes the pieces by subgroupShuffle: two vec4
// loads per key per lane instead of 2 * dim_head / 4. Register loops are unrolled.

const DH4: u32 = {{DH4}}u; // dim_head / 4, at most SG
const SG: u32 = {{SG}}u;

struct Params {
    agents: u32,
    height: u32,
    width: u32,
    window: u32,
    heads: u32,
    channels: u32,
    grid_mode: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> mask: array<f32>;
@group(0) @binding(3) var<storage, read> table: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

fn token_row(g: u32, t: u32) -> u32 {
    let ws = p.window;
    let area = ws * ws;
    let l = t / area;
    let w1 = (t % area) / ws;
    let w2 = t % ws;
    let groups_x = p.width / ws;
    let gx = g / groups_x;
    let gy = g % groups_x;
    var r: u32;
    var c: u32;
    if (p.grid_mode == 0u) {
        r = gx * ws + w1;
        c = gy * ws + w2;
    } else {
        r = w1 * (p.height / ws) + gx;
        c = w2 * (p.width / ws) + gy;
    }
    return (l * p.height + r) * p.width + c;
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let ws = p.window;
    let area = ws * ws;
    let tokens = p.agents * area;
    let head = wg.y;
    let group = wg.z;
    // Lanes past the last query compute a copy of it (they must keep shuffling) and store nothing.
    let tq_raw = wg.x * SG + lane;
    let tq = min(tq_raw, tokens - 1u);
    let c4 = p.channels / 4u;
    let stride = 3u * c4;
    let row_q = token_row(group, tq);
    var q: array<vec4<f32>, DH4>;
    //#unroll D {{DH4}}
    q[$D] = qkv[row_q * stride + head * DH4 + $Du] * p.scale;
    //#end
    let lq = i32(tq / area);
    let w1q = i32((tq % area) / ws);
    let w2q = i32(tq % ws);
    let span = i32(2u * ws - 1u);
    let iws = i32(ws);
    let il = i32(p.agents);
    let piece = lane % DH4;

    var run_max = -3.0e38;
    var run_sum = 0.0;
    var acc: array<vec4<f32>, DH4>;
    // Keys in (l, w1, w2) order, their map rows and bias indices stepped without divisions.
    let gx = group / (p.width / ws);
    let gy = group % (p.width / ws);
    var r0 = gx * ws;
    var dr = 1u;
    var c0 = gy * ws;
    var dc = 1u;
    if (p.grid_mode != 0u) {
        r0 = gx;
        dr = p.height / ws;
        c0 = gy;
        dc = p.width / ws;
    }
    for (var lk = 0u; lk < p.agents; lk++) {
        let slot_base = lk * p.height * p.width;
        let rel_l = (lq - i32(lk) + il - 1) * span * span;
        for (var w1k = 0u; w1k < ws; w1k++) {
            let row_base = slot_base + (r0 + w1k * dr) * p.width + c0;
            let rel_lw1 = rel_l + (w1q - i32(w1k) + iws - 1) * span + w2q + iws - 1;
            for (var w2k = 0u; w2k < ws; w2k++) {
                let row_k = row_base + w2k * dc;
                if (mask[row_k] == 0.0) {
                    continue;
                }
                let kbase = row_k * stride + c4 + head * DH4;
                let kpiece = qkv[kbase + piece];
                let vpiece = qkv[kbase + c4 + piece];
                var s = 0.0;
                //#unroll D {{DH4}}
                s += dot(q[$D], subgroupShuffle(kpiece, $Du));
                //#end
                s += table[u32(rel_lw1 - i32(w2k)) * p.heads + head];
                let new_max = max(run_max, s);
                let correction = exp(run_max - new_max);
                let weight = exp(s - new_max);
                run_sum = run_sum * correction + weight;
                //#unroll D {{DH4}}
                acc[$D] = acc[$D] * correction + weight * subgroupShuffle(vpiece, $Du);
                //#end
                run_max = new_max;
            }
        }
    }
    if (tq_raw < tokens) {
        let inv = select(0.0, 1.0 / run_sum, run_sum > 0.0);
        //#unroll D {{DH4}}
        out[row_q * c4 + head * DH4 + $Du] = acc[$D] * inv;
        //#end
    }
}
