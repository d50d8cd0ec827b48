// FAX's BEV queries (CrossViewSwapAttention with bev_embedding_flag): for camera g and BEV cell
// `pix`, q = e / (|e| + 1e-7) + base[g / base_div, pix] with e = table[pix] - cam[g]. `table`
// is bev_embed(grid) = W grid + bias, which depends on the weights only and is computed once
// at load; per frame only the cameras' centres (`cam`) change. camera_embed.wgsl computes the
// same from the grid (any width) at six loads a channel where this takes two: token-major,
// the width a multiple of 4.

struct Params {
    groups: u32,
    pixels: u32,
    dim4: u32, // the width / 4
    base_div: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> table: array<vec4<f32>>; // [pixels, dim4]
@group(0) @binding(2) var<storage, read> cam: array<vec4<f32>>;   // [groups, dim4]
@group(0) @binding(3) var<storage, read> base: array<vec4<f32>>;  // [groups / base_div, pixels, dim4]
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>; // [groups, pixels, dim4]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.groups * p.pixels) {
        return;
    }
    let g = i / p.pixels;
    let pix = i % p.pixels;
    let t0 = pix * p.dim4;
    let c0 = g * p.dim4;
    var norm2 = 0.0;
    for (var c = 0u; c < p.dim4; c++) {
        let e = table[t0 + c] - cam[c0 + c];
        norm2 += dot(e, e);
    }
    let inv = 1.0 / (sqrt(norm2) + 1e-7);
    let b0 = ((g / p.base_div) * p.pixels + pix) * p.dim4;
    for (var c = 0u; c < p.dim4; c++) {
        out[i * p.dim4 + c] = (table[t0 + c] - cam[c0 + c]) * inv + base[b0 + c];
    }
}
