// Window / grid attention of SwapFusion for adapters where subgroup shuffles are cheap and loads
// are not (lavapipe). Same contract as attention.wgsl: online softmax, masked keys weighted zero
// (and skipped a block of keys at a time), the 3-D relative-position bias from the table.
//
// A workgroup is one subgroup: SG * QPL queries of one (group, head), QPL per lane. The key loop
// is the same for every lane, so each key's k and v are loaded once per subgroup - lane d loads
// vec4 d of them (d < dim_head / 4 <= SG) - and every lane takes the pieces by subgroupShuffle:
// two vec4 loads per key per lane instead of 2 * dim_head / 4, shared by the lane's QPL queries.
// Keys go a block of a key row at a time (KB keys of one window row of one agent; the whole row
// where it fits the lanes): all the block's scores first, then one rescale of the running sums
// per block instead of one per key.

const DH4: u32 = {{DH4}}u; // dim_head / 4, at most SG
const SG: u32 = {{SG}}u;
const QPL: u32 = {{QPL}}u; // queries per lane
const WS: u32 = {{WS}}u; // the window side, p.window
const KB: u32 = {{KB}}u; // keys a block: the window side, at most SG
// When the window is SG wide and the tiles hold whole rows of queries, lane i's query sits in
// column i of its window row, so the bias a key needs in each lane is one of 2 ws - 1 values
// along a table row: two loads per key row, then shuffles, instead of one gather per key.
const BIAS_SHUFFLE: bool = {{BIAS_SHUFFLE}};

//#include attention_common
//#include attention_block_common

// The block's other unrolled work is in functions too, as attention_block_common.wgsl's.

// The bias of one key (column offset `off` from lane's query in its window row) for each of
// the lane's queries: from the key row's two table values a query by shuffles, or loaded
// (`rel_k`: the key's part of the table index).
fn key_bias(lo: ptr<function, array<f32, QPL>>, hi: ptr<function, array<f32, QPL>>, off: i32,
            rel_q: ptr<function, array<i32, QPL>>, rel_k: i32, head: u32) -> array<f32, QPL> {
    let iws = i32(WS);
    var e: array<f32, QPL>;
    //#unroll J {{QPL}}
    {
//#if {{BIAS_SHUFFLE}}
        let from_lo = subgroupShuffle((*lo)[$J], u32(clamp(off + iws - 1, 0, iws - 1)));
        let from_hi = subgroupShuffle((*hi)[$J], u32(clamp(off - 1, 0, iws - 1)));
        e[$J] = select(from_hi, from_lo, off <= 0);
//#else
        e[$J] = ld_table(u32((*rel_q)[$J] - rel_k) * p.heads + head);
//#endif
    }
    //#end
    return e;
}

// Query j's rescale for a block: its new running max over the live keys, their weights (a
// masked key's zero), the running sum and the accumulator corrected.
fn rescale(s: ptr<function, array<array<f32, KB>, QPL>>, live: ptr<function, array<bool, KB>>,
           run_max: ptr<function, array<f32, QPL>>, run_sum: ptr<function, array<f32, QPL>>,
           acc: ptr<function, array<array<vec4<f32>, DH4>, QPL>>, j: u32) -> array<f32, KB> {
    var m = (*run_max)[j];
    //#unroll K {{KB}}
    m = select(m, max(m, (*s)[j][$K]), (*live)[$K]);
    //#end
    let correction = exp((*run_max)[j] - m);
    var sum = (*run_sum)[j] * correction;
    var wt: array<f32, KB>;
    //#unroll K {{KB}}
    wt[$K] = select(0.0, exp((*s)[j][$K] - m), (*live)[$K]);
    sum += wt[$K];
    //#end
    (*run_sum)[j] = sum;
    (*run_max)[j] = m;
    //#unroll D {{DH4}}
    (*acc)[j][$D] *= correction;
    //#end
    return wt;
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let ws = WS;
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
    //#unroll J {{QPL}}
    {
        tq_raw[$J] = wg.x * SG * QPL + $Ju * SG + lane;
        let tq = min(tq_raw[$J], tokens - 1u);
        row_q[$J] = token_row(group, tq);
        rel_q[$J] = (i32(tq / area) + il - 1) * span * span + (i32((tq % area) / ws) + iws - 1) * span + i32(tq % ws) + iws - 1;
    }
    //#end
    // The queries' loads and the outputs' stores in rolled loops (run-time trip counts: NIR
    // unrolls constant ones). On lavapipe (Mesa 24.1 on) every storage access of a lane-varying
    // address becomes a branch per lane and component, and LLVM's time grows faster than the
    // branches: unrolled, these 2 * QPL * DH4 accesses took most of this kernel's 10 s compile.
    let dh4 = p.channels / (4u * p.heads);
    for (var j = 0u; j < p.queries_per_lane; j++) {
        let qbase = row_q[j] * stride + head * DH4;
        for (var d = 0u; d < dh4; d++) {
            q[j][d] = ld_q(qbase + d) * p.scale;
        }
    }

    var run_max: array<f32, QPL>;
    var run_sum: array<f32, QPL>;
    var acc: array<array<vec4<f32>, DH4>, QPL>;
    //#unroll J {{QPL}}
    run_max[$J] = -3.0e38;
    //#end
    // Keys in (l, w1, w2) order, their map rows and bias offsets stepped without divisions.
    let walk = key_walk(group);
    let r0 = walk.r0;
    let dr = walk.dr;
    let c0 = walk.c0;
    let dc = walk.dc;
    let top = i32(p.table_rows) - 1;
    let key_agents = min(p.agents, key_slots[0]);
    for (var lk = 0u; lk < key_agents; lk++) {
        let slot_base = lk * p.height * p.width;
        // BIAS_SHUFFLE: the tile is QPL whole window rows of one agent (query j in row
        // w1q0 + j), so the two bias loads query j needs against key row w1k depend on
        // j - w1k alone: the WS + QPL - 1 pairs are loaded once per key agent, entry
        // j - w1k + WS - 1, instead of QPL pairs per key row.
        var blo: array<f32, WS + QPL - 1u>;
        var bhi: array<f32, WS + QPL - 1u>;
        if (BIAS_SHUFFLE) {
            let rel_k0 = i32(lk) * span * span;
            for (var e = 0u; e < WS + QPL - 1u; e++) {
                // A (j, w1k) pair with j - w1k = e - (WS - 1).
                let j = max(i32(e) - i32(WS) + 1, 0);
                let rel = rel_q[j] - rel_k0 - (j - i32(e) + i32(WS) - 1) * span;
                blo[e] = ld_table(u32(clamp(rel - iws + 1, 0, top)) * p.heads + head);
                bhi[e] = ld_table(u32(clamp(rel + 1, 0, top)) * p.heads + head);
            }
        }
        for (var w1k = 0u; w1k < ws; w1k++) {
            let row_base = slot_base + (r0 + w1k * dr) * p.width + c0;
            let rel_k1 = i32(lk) * span * span + i32(w1k) * span;
            var lo: array<f32, QPL>;
            var hi: array<f32, QPL>;
            if (BIAS_SHUFFLE) {
                //#unroll J {{QPL}}
                lo[$J] = blo[$Ju + WS - 1u - w1k];
                hi[$J] = bhi[$Ju + WS - 1u - w1k];
                //#end
            }

            // The row in blocks of KB keys (all of it where it fits the lanes): the code
            // unrolls a block's keys for every query, so a wider row would multiply the
            // compile (FAX's 32-wide windows: 10 s for the whole row, Zen 5 EPYC, Mesa 25).
            for (var kb = 0u; kb < ws; kb += KB) {
                let blk = row_base + kb * dc;
                // The block's mask in one load (KB <= SG), lane w2 taking key w2's: a load costs
                // per lane on lavapipe even when every lane reads one address. A block without
                // a live key is skipped whole.
                let mask_mine = ld_mask(blk + min(lane, KB - 1u) * dc);
                var live: array<bool, KB>;
                var any_live = false;
                //#unroll K {{KB}}
                live[$K] = subgroupShuffle(mask_mine, $Ku) != 0.0;
                any_live = any_live || live[$K];
                //#end
                if (!any_live) {
                    continue;
                }
                // The block's scores: s[j][w2] = q_j . k_w2 + bias, for every key of the block
                // (a masked one's weight is zeroed below). Behind a branch per key, as the
                // masked keys of a partly live block once were skipped, the 8-query kernel took
                // LLVM twice as long (4.1-5.2 s against 2.4-2.7, Zen 5 EPYC, Mesa 25).
                var s: array<array<f32, KB>, QPL>;
                //#unroll K {{KB}}
                {
                    let row_k = blk + $Ku * dc;
                    let kpiece = ld_qkv(row_k * stride + c4 + head * DH4 + piece);
                    var kd: array<vec4<f32>, DH4>;
                    //#unroll D {{DH4}}
                    kd[$D] = subgroupShuffle(kpiece, $Du);
                    //#end
                    var e = key_bias(&lo, &hi, i32(lane) - i32(kb) - $K, &rel_q, rel_k1 + i32(kb) + $K, head);
                    let sk = key_scores(&q, &kd, &e);
                    //#unroll J {{QPL}}
                    s[$J][$K] = sk[$J];
                    //#end
                }
                //#end

                // One rescale per block: new running max, weights of its keys, running sums.
                var wt: array<array<f32, KB>, QPL>;
                //#unroll J {{QPL}}
                wt[$J] = rescale(&s, &live, &run_max, &run_sum, &acc, $Ju);
                //#end

                // acc_j += sum over the block's live keys of wt[j][w2] v_w2, dimension piece by
                // piece so that each accumulator takes the whole block's keys in one chain.
                var vp: array<vec4<f32>, KB>;
                //#unroll K {{KB}}
                vp[$K] = ld_qkv((blk + $Ku * dc) * stride + 2u * c4 + head * DH4 + piece);
                //#end
                //#unroll D {{DH4}}
                {
                    var vd: array<vec4<f32>, KB>;
                    //#unroll K {{KB}}
                    vd[$K] = subgroupShuffle(vp[$K], $Du);
                    //#end
                    weigh_values(&acc, $Du, &wt, &vd);
                }
                //#end
            }
        }
    }
    for (var j = 0u; j < p.queries_per_lane; j++) {
        if (tq_raw[j] < tokens) {
            let inv = select(0.0, 1.0 / run_sum[j], run_sum[j] > 0.0);
            for (var d = 0u; d < dh4; d++) {
                out[row_q[j] * c4 + head * DH4 + d] = acc[j][d] * inv;
            }
        }
    }
}
