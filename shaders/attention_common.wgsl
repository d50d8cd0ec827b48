// The parameters, bindings, query loads and token addressing shared by attention.wgsl,
// attention_tiled.wgsl and attention_subgroup.wgsl (pulled in with `//#include
// attention_common`; each defines DH4 first).

struct Params {
    agents: u32,
    height: u32,
    width: u32,
    window: u32,
    heads: u32,
    channels: u32,
    grid_mode: u32,
    scale: f32,
    // attention_subgroup's QPL, as a run-time trip count (NIR unrolls constant ones)
    queries_per_lane: u32,
    // rows of the bias table, (2L - 1)(2ws - 1)^2
    table_rows: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
// TEXELS: qkv and the bias table come from texel copies (gpu/texels.rs), read with one texture
// fetch each where lavapipe compiles a storage load into a branch per lane and component. The
// mask stays a buffer: the subgroup kernel loads it once per key row, and its copy would be
// refreshed for every attention of a frame that writes it once.
@group(0) @binding(2) var<storage, read> mask: array<f32>;
fn ld_mask(i: u32) -> f32 { return mask[i]; }
// The copy holds k and v of the slots with keys only (ops::attention: a window of each row,
// those rows, refreshed each frame), so the queries come from the buffer (`ld_q`: a lane loads
// its own once).
//#if {{TEXELS}}
//#include texels_common
@group(0) @binding(1) var qkv: texture_2d<f32>;
@group(0) @binding(3) var table: texture_2d<f32>;
@group(0) @binding(6) var<storage, read> queries: array<vec4<f32>>;
fn ld_qkv(i: u32) -> vec4<f32> { return textureLoad(qkv, texel_at(i), 0); }
fn ld_q(i: u32) -> vec4<f32> { return queries[i]; }
fn ld_table(i: u32) -> f32 { return textureLoad(table, texel_at(i), 0).x; }
//#else
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> table: array<f32>;
fn ld_qkv(i: u32) -> vec4<f32> { return qkv[i]; }
fn ld_q(i: u32) -> vec4<f32> { return qkv[i]; }
fn ld_table(i: u32) -> f32 { return table[i]; }
//#endif
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;
// Keys live only in slots 0 .. key_slots[0] (written per frame; the mask is zero beyond).
@group(0) @binding(5) var<storage, read> key_slots: array<u32>;

// The query at map row `row_q`, head `head`, scaled: for the kernels with a query per
// invocation (the subgroup kernel loads its QPL queries in rolled loops of its own).
fn scaled_query(row_q: u32, head: u32) -> array<vec4<f32>, DH4> {
    let base = row_q * 3u * (p.channels / 4u) + head * DH4;
    var q: array<vec4<f32>, DH4>;
    for (var d = 0u; d < DH4; d++) {
        q[d] = ld_q(base + d) * p.scale;
    }
    return q;
}

// Row of token t of group g in the [L*H*W] token-major map.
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

// Where a group's keys lie: key (l, w1, w2) sits at map row r0 + w1 * dr, column c0 + w2 * dc
// of slot l (both kernels step through them without divisions).
struct KeyWalk {
    r0: u32,
    dr: u32,
    c0: u32,
    dc: u32,
}

fn key_walk(g: u32) -> KeyWalk {
    let ws = p.window;
    let gx = g / (p.width / ws);
    let gy = g % (p.width / ws);
    if (p.grid_mode != 0u) {
        return KeyWalk(gx, p.height / ws, gy, p.width / ws);
    }
    return KeyWalk(gx * ws, 1u, gy * ws, 1u);
}
