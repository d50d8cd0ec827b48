// Multi-head attention inside one window or grid group of SwapFusion, all agents together.
//
// One invocation per (query token, head, group). Tokens of a group are t = l*ws*ws + w1*ws + w2;
// where they live in the [L, H, W] map depends on the partition (window: contiguous ws x ws
// blocks, grid: dilated by H/ws). Scores are never stored: an online softmax keeps the running
// max and sum, and masked keys (mask == 0) are skipped, which is exact since they would get
// weight zero. The bias comes from the 3-D relative-position table.
// qkv is [M, 3C] (q | k | v, head h in channels h*DH ..), out is [M, C].

const DH4: u32 = {{DH4}}u; // dim_head / 4

//#include attention_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ws = p.window;
    let area = ws * ws;
    let tokens = p.agents * area;
    let tq = gid.x;
    let head = gid.y;
    let group = gid.z;
    if (tq >= tokens) {
        return;
    }
    let c4 = p.channels / 4u;
    let stride = 3u * c4;
    let row_q = token_row(group, tq);

    let q = scaled_query(row_q, head);
    let lq = i32(tq / area);
    let w1q = i32((tq % area) / ws);
    let w2q = i32(tq % ws);
    let span = i32(2u * ws - 1u);
    let iws = i32(ws);
    let il = i32(p.agents);

    var run_max = -3.0e38;
    var run_sum = 0.0;
    var acc: array<vec4<f32>, DH4>;
    // Keys in (l, w1, w2) order, their map rows and bias indices stepped without divisions.
    let walk = key_walk(group);
    let r0 = walk.r0;
    let dr = walk.dr;
    let c0 = walk.c0;
    let dc = walk.dc;
    let key_agents = min(p.agents, key_slots[0]);
    for (var lk = 0u; lk < key_agents; lk++) {
        let slot_base = lk * p.height * p.width;
        let rel_l = (lq - i32(lk) + il - 1) * span * span;
        for (var w1k = 0u; w1k < ws; w1k++) {
            let row_base = slot_base + (r0 + w1k * dr) * p.width + c0;
            let rel_lw1 = rel_l + (w1q - i32(w1k) + iws - 1) * span + w2q + iws - 1;
            for (var w2k = 0u; w2k < ws; w2k++) {
                let row_k = row_base + w2k * dc;
                if (ld_mask(row_k) == 0.0) {
                    continue;
                }
                let kbase = row_k * stride + c4 + head * DH4;
                var s = 0.0;
                for (var d = 0u; d < DH4; d++) {
                    s += dot(q[d], ld_qkv(kbase + d));
                }
                s += ld_table(u32(rel_lw1 - i32(w2k)) * p.heads + head);
                let new_max = max(run_max, s);
                let correction = exp(run_max - new_max);
                let weight = exp(s - new_max);
                run_sum = run_sum * correction + weight;
                let vbase = kbase + c4;
                for (var d = 0u; d < DH4; d++) {
                    acc[d] = acc[d] * correction + weight * ld_qkv(vbase + d);
                }
                run_max = new_max;
            }
        }
    }
    // A row with every key masked cannot happen (the ego's cells are always unmasked); write
    // zeros rather than NaN if a caller's mask breaks that rule.
    let inv = select(0.0, 1.0 / run_sum, run_sum > 0.0);
    for (var d = 0u; d < DH4; d++) {
        out[row_q * c4 + head * DH4 + d] = acc[d] * inv;
    }
}
