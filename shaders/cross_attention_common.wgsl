// The parameters and bindings shared by cross_attention.wgsl and cross_attention_subgroup.wgsl
// (pulled in with `//#include cross_attention_common`). Q [agents, q_cams, H*W, heads*dh], K and
// V [agents, k_cams, h*w, heads*dh] token rows; out [agents, H*W, heads*dh].

struct Params {
    agents: u32,
    q_cams: u32,
    k_cams: u32,
    heads: u32,
    bev_height: u32,
    bev_width: u32,
    q_win_h: u32,
    q_win_w: u32,
    feat_height: u32,
    feat_width: u32,
    k_win_h: u32,
    k_win_w: u32,
    // 0: window partition of the keys, 1: grid partition
    grid: u32,
    scale: f32,
    // cross_attention_subgroup's QPL and DH4, as run-time trip counts (NIR unrolls constant ones)
    queries_per_lane: u32,
    dim4: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;
