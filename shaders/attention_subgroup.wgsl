// Window / grid attention of SwapFusion for adapters where subgroup shuffles are cheap and loads
// are not (lavapipe). Same contract as attention.wgsl: online softmax, masked keys skipped,
// the 3-D relative-position bias from the table.
//
// A workgroup is one subgroup: SG queries of one (group, head). The key loop is the same for
// every lane, so each key's k and v are loaded once per subgroup - lane d loads vec4 d of them
// (d < dim_head / 4 <= SG) - and every lane takes the pieces by subgroupShuffle: two vec4
// loads per key per lane instead of 2 * dim_head / 4, shared by the lane's QPL queries.

const DH4: u32 = {{DH4}}u; // dim_head / 4, at most SG
const SG: u32 = {{SG}}u;
const QPL: u32 = 2u; // queries per lane (the key loop below is written out for two)
// When the window is SG wide and the tiles hold whole rows of queries, lane i's query sits in
// column i of its window row, so the bias a key needs in each lane is one of 2 ws - 1 values
// along a table row: two loads per key row, then shuffles, instead of one gather per key.
const BIAS_SHUFFLE: bool = {{BIAS_SHUFFLE}};

//#include attention_common

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let ws = p.window;
    let area = ws * ws;
    let tokens = p.agents * area;
    let head = wg.y;
    let group = wg.z;
    let c4 = p.channels / 4u;
    let stride = 3u * c4;
    let span = i32(2u * ws - 1u);
    let iws = i32(ws);
    let il = i32(p.agents);
    let piece = lane % DH4;

    // QPL queries per lane (lane + SG * j): each key's loads and shuffles serve them all. Lanes
    // past the last query compute a copy of it (they must keep shuffling) and store nothing.
    var tq_raw: array<u32, QPL>;
    var row_q: array<u32, QPL>;
    var rel_q: array<i32, QPL>; // the query's part of the bias index
    var q: array<array<vec4<f32>, DH4>, QPL>;
    //#unroll J 2
    {
        tq_raw[$J] = wg.x * SG * QPL + $Ju * SG + lane;
        let tq = min(tq_raw[$J], tokens - 1u);
        row_q[$J] = token_row(group, tq);
        rel_q[$J] = (i32(tq / area) + il - 1) * span * span + (i32((tq % area) / ws) + iws - 1) * span + i32(tq % ws) + iws - 1;
    }
    //#end
    let qbase0 = row_q[0] * stride + head * DH4;
    let qbase1 = row_q[1] * stride + head * DH4;
    //#unroll D {{DH4}}
    q[0][$D] = qkv[qbase0 + $Du] * p.scale;
    q[1][$D] = qkv[qbase1 + $Du] * p.scale;
    //#end

    var run_max: array<f32, QPL>;
    var run_sum: array<f32, QPL>;
    var acc: array<array<vec4<f32>, DH4>, QPL>;
    //#unroll J 2
    run_max[$J] = -3.0e38;
    //#end
    // Keys in (l, w1, w2) order, their map rows and bias offsets stepped without divisions.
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
    let key_agents = min(p.agents, key_slots[0]);
    for (var lk = 0u; lk < key_agents; lk++) {
        let slot_base = lk * p.height * p.width;
        for (var w1k = 0u; w1k < ws; w1k++) {
            let row_base = slot_base + (r0 + w1k * dr) * p.width + c0;
            let rel_k1 = i32(lk) * span * span + i32(w1k) * span;
            let top = i32(arrayLength(&table) / p.heads) - 1;
            var lo: array<f32, QPL>;
            var hi: array<f32, QPL>;
            if (BIAS_SHUFFLE) {
                //#unroll J 2
                lo[$J] = table[u32(clamp(rel_q[$J] - rel_k1 - iws + 1, 0, top)) * p.heads + head];
                hi[$J] = table[u32(clamp(rel_q[$J] - rel_k1 + 1, 0, top)) * p.heads + head];
                //#end
            }
            for (var w2k = 0u; w2k < ws; w2k++) {
                let row_k = row_base + w2k * dc;
                if (mask[row_k] == 0.0) {
                    continue;
                }
                let kbase = row_k * stride + c4 + head * DH4;
                let kpiece = qkv[kbase + piece];
                let vpiece = qkv[kbase + c4 + piece];
                var kd: array<vec4<f32>, DH4>;
                var vd: array<vec4<f32>, DH4>;
                //#unroll D {{DH4}}
                kd[$D] = subgroupShuffle(kpiece, $Du);
                vd[$D] = subgroupShuffle(vpiece, $Du);
                //#end
                let rel_k = rel_k1 + i32(w2k);
                // One block per query of the lane (QPL = 2), so that every index stays constant.
                {
                    var s: f32;
                    if (BIAS_SHUFFLE) {
                        let e = i32(lane) - i32(w2k);
                        let from_lo = subgroupShuffle(lo[0], u32(clamp(e + iws - 1, 0, iws - 1)));
                        let from_hi = subgroupShuffle(hi[0], u32(clamp(e - 1, 0, iws - 1)));
                        s = select(from_hi, from_lo, e <= 0);
                    } else {
                        s = table[u32(rel_q[0] - rel_k) * p.heads + head];
                    }
                    //#unroll D {{DH4}}
                    s += dot(q[0][$D], kd[$D]);
                    //#end
                    let new_max = max(run_max[0], s);
                    let correction = exp(run_max[0] - new_max);
                    let weight = exp(s - new_max);
                    run_sum[0] = run_sum[0] * correction + weight;
                    //#unroll D {{DH4}}
                    acc[0][$D] = acc[0][$D] * correction + weight * vd[$D];
                    //#end
                    run_max[0] = new_max;
                }
                {
                    var s: f32;
                    if (BIAS_SHUFFLE) {
                        let e = i32(lane) - i32(w2k);
                        let from_lo = subgroupShuffle(lo[1], u32(clamp(e + iws - 1, 0, iws - 1)));
                        let from_hi = subgroupShuffle(hi[1], u32(clamp(e - 1, 0, iws - 1)));
                        s = select(from_hi, from_lo, e <= 0);
                    } else {
                        s = table[u32(rel_q[1] - rel_k) * p.heads + head];
                    }
                    //#unroll D {{DH4}}
                    s += dot(q[1][$D], kd[$D]);
                    //#end
                    let new_max = max(run_max[1], s);
                    let correction = exp(run_max[1] - new_max);
                    let weight = exp(s - new_max);
                    run_sum[1] = run_sum[1] * correction + weight;
                    //#unroll D {{DH4}}
                    acc[1][$D] = acc[1][$D] * correction + weight * vd[$D];
                    //#end
                    run_max[1] = new_max;
                }
            }
        }
    }
    let inv0 = select(0.0, 1.0 / run_sum[0], run_sum[0] > 0.0);
    let inv1 = select(0.0, 1.0 / run_sum[1], run_sum[1] > 0.0);
    //#unroll D {{DH4}}
    if (tq_raw[0] < tokens) {
        out[row_q[0] * c4 + head * DH4 + $Du] = acc[0][$D] * inv0;
    }
    if (tq_raw[1] < tokens) {
        out[row_q[1] * c4 + head * DH4 + $Du] = acc[1][$D] * inv1;
    }
    //#end
}
