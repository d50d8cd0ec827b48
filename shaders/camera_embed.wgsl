// FAX's camera-relative embeddings (CrossViewSwapAttention): for group g (a camera) and cell
// `pix`, e = W dir[g, pix] + bias - cam[g] (a 1x1 conv of a K-vector per cell, less the camera
// centre's embedding), then e / (|e| + 1e-7) over the channels. dir is per group (the image
// plane's rays) or shared by all groups (the BEV grid, SHARED_DIRS). Written channel-first
// [g, dim, pixels] (the keys' image embedding, to which the key projection is then added) or,
// with TOKEN_MAJOR, [g, pixels, dim] plus base[g / base_div, pix] (the queries' BEV embedding
// plus the BEV map itself).

struct Params {
    groups: u32,
    pixels: u32,
    dim: u32,
    inputs: u32, // K, at most 4
    base_div: u32,
    flags: u32,
    _pad0: u32,
    _pad1: u32,
}

// The flag bits (ops::fax::EMBED_FLAGS must agree: a test reads these lines).
const FLAG_SHARED_DIRS: u32 = 1u;
const FLAG_TOKEN_MAJOR: u32 = 2u;
const FLAG_BIAS: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> dirs: array<f32>;    // [g or 1, pixels, K]
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>; // [dim], K padded to 4 with zeros
@group(0) @binding(3) var<storage, read> bias: array<f32>;    // [dim] (FLAG_BIAS)
@group(0) @binding(4) var<storage, read> cam: array<f32>;     // [g, dim]
@group(0) @binding(5) var<storage, read> base: array<f32>;    // [g / base_div, pixels, dim] (TOKEN_MAJOR)
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.groups * p.pixels) {
        return;
    }
    let g = i / p.pixels;
    let pix = i % p.pixels;
    let shared_dirs = (p.flags & FLAG_SHARED_DIRS) != 0u;
    let d0 = (select(g, 0u, shared_dirs) * p.pixels + pix) * p.inputs;
    var dir = vec4<f32>(0.0);
    for (var k = 0u; k < p.inputs; k++) {
        dir[k] = dirs[d0 + k];
    }
    let has_bias = (p.flags & FLAG_BIAS) != 0u;
    var norm2 = 0.0;
    for (var c = 0u; c < p.dim; c++) {
        let e = dot(weights[c], dir) + select(0.0, bias[c], has_bias) - cam[g * p.dim + c];
        norm2 += e * e;
    }
    let inv = 1.0 / (sqrt(norm2) + 1e-7);
    let token = (p.flags & FLAG_TOKEN_MAJOR) != 0u;
    for (var c = 0u; c < p.dim; c++) {
        let e = (dot(weights[c], dir) + select(0.0, bias[c], has_bias) - cam[g * p.dim + c]) * inv;
        if (token) {
            out[(g * p.pixels + pix) * p.dim + c] = e + base[((g / p.base_div) * p.pixels + pix) * p.dim + c];
        } else {
            out[(g * p.dim + c) * p.pixels + pix] = e;
        }
    }
}
