// FAX's first cross-view queries projected, without the per-camera queries: to_q(q) =
// Linear(LayerNorm(q)) for q = e / r + base (e = table[pix] - cam[g], r = |e| + 1e-7, as
// bev_query.wgsl), one row per camera g and BEV cell pix. LayerNorm then Linear is
// W (gamma (q - mean) / std + beta) + b = (Wg q - mean Wg 1) / std + (W beta + b) with Wg = W gamma,
// and Wg q = (Wg table[pix] - Wg cam[g]) / r + Wg base[pix]: Wg table (`ptable`) depends on the
// weights only and is made at load, Wg cam (`pcam`) on the cameras only (the host makes it),
// Wg base (`pbase`) is one product over the cells, not over cells x cameras. What is left per row
// are r, the mean and the variance of q, from sums over e and base in one pass, base taken
// relative to its row's first value k (so that a mean far from zero costs no precision):
// with s = base - k, sum (q - k) = S(e) / r + S(s), sum (q - k)^2 = |e|^2 / r^2 + 2 e.s / r + |s|^2.

struct Params {
    groups: u32,
    pixels: u32,
    dim4: u32,   // LayerNorm's width / 4
    inner4: u32, // the projection's width / 4
    base_div: u32,
    eps: f32,
    pcam_at: u32, // where pcam starts in its buffer, in vec4s (it may follow the cameras)
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> table: array<vec4<f32>>;  // [pixels, dim4]
@group(0) @binding(2) var<storage, read> cam: array<vec4<f32>>;    // [groups, dim4]
@group(0) @binding(3) var<storage, read> base: array<vec4<f32>>;   // [groups / base_div, pixels, dim4]
@group(0) @binding(4) var<storage, read> ptable: array<vec4<f32>>; // [pixels, inner4]
@group(0) @binding(5) var<storage, read> pcam: array<vec4<f32>>;   // [pcam_at + groups * inner4]
@group(0) @binding(6) var<storage, read> pbase: array<vec4<f32>>;  // [groups / base_div, pixels, inner4]
// Wg 1 in the first inner4 vec4s, W beta + b in the next.
@group(0) @binding(7) var<storage, read> affine: array<vec4<f32>>; // [2, inner4]
@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>; // [groups, pixels, inner4]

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
    let b0 = ((g / p.base_div) * p.pixels + pix) * p.dim4;
    let k = base[b0].x;
    var e_sum = vec4<f32>(0.0);
    var e2 = vec4<f32>(0.0);
    var es = vec4<f32>(0.0);
    var s_sum = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    for (var c = 0u; c < p.dim4; c++) {
        let e = table[t0 + c] - cam[c0 + c];
        let s = base[b0 + c] - k;
        e_sum += e;
        e2 += e * e;
        es += e * s;
        s_sum += s;
        s2 += s * s;
    }
    let one = vec4<f32>(1.0);
    let inv = 1.0 / (sqrt(dot(e2, one)) + 1e-7);
    let width = f32(4u * p.dim4);
    // The mean of q - k, and of its square.
    let shifted = (dot(e_sum, one) * inv + dot(s_sum, one)) / width;
    let square = (dot(e2, one) * inv * inv + 2.0 * dot(es, one) * inv + dot(s2, one)) / width;
    let mean = shifted + k;
    let rstd = inverseSqrt(max(square - shifted * shifted, 0.0) + p.eps);
    let pt0 = pix * p.inner4;
    let pc0 = p.pcam_at + g * p.inner4;
    let pb0 = ((g / p.base_div) * p.pixels + pix) * p.inner4;
    for (var j = 0u; j < p.inner4; j++) {
        let wq = (ptable[pt0 + j] - pcam[pc0 + j]) * inv + pbase[pb0 + j];
        out[i * p.inner4 + j] = (wq - mean * affine[j]) * rstd + affine[p.inner4 + j];
    }
}
