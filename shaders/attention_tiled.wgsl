// Window / grid attention of SwapFusion for GPUs: the tier that streams key / value tiles through
// workgroup memory. Same contract as attention.wgsl (online softmax, masked keys skipped, keys
// only in slots below key_slots[0], the 3-D relative-position bias from the table).
//
// A workgroup is 64 queries of one (group, head), an invocation one query. The group's keys,
// in (l, w1, w2) order, go through workgroup memory KT at a time (k, v and the mask): every
// invocation loads a share of the tile, and after a barrier each query reads all KT keys from
// there instead of from global memory (64 queries share each load). KT = 256 / DH4 keys keep
// the tile at 8 KiB (within WebGPU's 16 KiB).

const DH4: u32 = {{DH4}}u; // dim_head / 4
const KT: u32 = 256u / DH4; // keys a tile
const Q: u32 = 64u; // queries a workgroup

//#include attention_common

var<workgroup> tile_k: array<array<vec4<f32>, DH4>, KT>;
var<workgroup> tile_v: array<array<vec4<f32>, DH4>, KT>;
var<workgroup> tile_live: array<f32, KT>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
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

    // This invocation's query (a copy of the last past the end: it loads, stores nothing).
    let tq_raw = wg.x * Q + lid.x;
    let tq = min(tq_raw, tokens - 1u);
    let row_q = token_row(group, tq);
    let q = scaled_query(row_q, head);
    let lq = i32(tq / area);
    let w1q = i32((tq % area) / ws);
    let w2q = i32(tq % ws);

    var run_max = -3.0e38;
    var run_sum = 0.0;
    var acc: array<vec4<f32>, DH4>;
    let keys = min(p.agents, key_slots[0]) * area;
    for (var k0 = 0u; k0 < keys; k0 += KT) {
        // The tile: element e of 2 * KT * DH4 is (k or v, key, vec4), a share per invocation.
        for (var e = lid.x; e < 2u * KT * DH4; e += Q) {
            let which = e / (KT * DH4);
            let j = (e / DH4) % KT;
            let d = e % DH4;
            let tk = k0 + j;
            var value = vec4<f32>(0.0);
            if (tk < keys) {
                let row_k = token_row(group, tk);
                value = ld_qkv(row_k * stride + (1u + which) * c4 + head * DH4 + d);
            }
            if (which == 0u) {
                tile_k[j][d] = value;
            } else {
                tile_v[j][d] = value;
            }
        }
        for (var j = lid.x; j < KT; j += Q) {
            let tk = k0 + j;
            var live = 0.0;
            if (tk < keys) {
                live = ld_mask(token_row(group, tk));
            }
            tile_live[j] = live;
        }
        workgroupBarrier();
        for (var j = 0u; j < KT; j++) {
            if (tile_live[j] == 0.0) {
                continue;
            }
            let tk = k0 + j;
            let lk = i32(tk / area);
            let w1k = i32((tk % area) / ws);
            let w2k = i32(tk % ws);
            let rel = (lq - lk + il - 1) * span * span + (w1q - w1k + iws - 1) * span + w2q - w2k + iws - 1;
            var s = ld_table(u32(rel) * p.heads + head);
            for (var d = 0u; d < DH4; d++) {
                s += dot(q[d], tile_k[j][d]);
            }
            let new_max = max(run_max, s);
            let correction = exp(run_max - new_max);
            let weight = exp(s - new_max);
            run_sum = run_sum * correction + weight;
            for (var d = 0u; d < DH4; d++) {
                acc[d] = acc[d] * correction + weight * tile_v[j][d];
            }
            run_max = new_max;
        }
        workgroupBarrier();
    }
    if (tq_raw < tokens) {
        let inv = select(0.0, 1.0 / run_sum, run_sum > 0.0);
        for (var d = 0u; d < DH4; d++) {
            out[row_q * c4 + head * DH4 + d] = acc[d] * inv;
        }
    }
}
