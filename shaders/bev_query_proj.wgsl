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
// An invocation takes one BEV cell for the GPB = {{GPB}} cameras that share its base (the
// cameras of one agent): the table's, the base's and their projections' loads serve all of
// them (per-lane loads are what this kernel's time goes to on lavapipe: 2x faster than an
// invocation per camera and cell, `compile_time ab`, Zen 5 EPYC, Mesa 25).

struct Params {
    groups: u32,
    pixels: u32,
    dim4: u32,   // LayerNorm's width / 4
    inner4: u32, // the projection's width / 4
    bases: u32,  // groups / GPB
    eps: f32,
    pcam_at: u32, // where pcam starts in its buffer, in vec4s (it may follow the cameras)
    _pad0: u32,
}

const GPB: u32 = {{GPB}}u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> table: array<vec4<f32>>;  // [pixels, dim4]
@group(0) @binding(2) var<storage, read> cam: array<vec4<f32>>;    // [groups, dim4]
@group(0) @binding(3) var<storage, read> base: array<vec4<f32>>;   // [bases, pixels, dim4]
@group(0) @binding(4) var<storage, read> ptable: array<vec4<f32>>; // [pixels, inner4]
@group(0) @binding(5) var<storage, read> pcam: array<vec4<f32>>;   // [pcam_at + groups * inner4]
@group(0) @binding(6) var<storage, read> pbase: array<vec4<f32>>;  // [bases, pixels, inner4]
// Wg 1 in the first inner4 vec4s, W beta + b in the next.
@group(0) @binding(7) var<storage, read> affine: array<vec4<f32>>; // [2, inner4]
@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>; // [groups, pixels, inner4]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.bases * p.pixels) {
        return;
    }
    let b = i / p.pixels;
    let pix = i % p.pixels;
    let g0 = b * GPB; // the first camera of the base
    let t0 = pix * p.dim4;
    let b0 = (b * p.pixels + pix) * p.dim4;
    let k = base[b0].x;
    // Per camera: sums of e, e^2 and e s; s's own sums are the base's.
    var e_sum: array<vec4<f32>, GPB>;
    var e2: array<vec4<f32>, GPB>;
    var es: array<vec4<f32>, GPB>;
    var s_sum = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    for (var c = 0u; c < p.dim4; c++) {
        let t = table[t0 + c];
        let s = base[b0 + c] - k;
        s_sum += s;
        s2 += s * s;
        //#unroll G {{GPB}}
        {
            let e = t - cam[(g0 + $Gu) * p.dim4 + c];
            e_sum[$G] += e;
            e2[$G] += e * e;
            es[$G] += e * s;
        }
        //#end
    }
    let one = vec4<f32>(1.0);
    let width = f32(4u * p.dim4);
    var inv: array<f32, GPB>;
    var mean: array<f32, GPB>;
    var rstd: array<f32, GPB>;
    //#unroll G {{GPB}}
    {
        let r = 1.0 / (sqrt(dot(e2[$G], one)) + 1e-7);
        // The mean of q - k, and of its square.
        let shifted = (dot(e_sum[$G], one) * r + dot(s_sum, one)) / width;
        let square = (dot(e2[$G], one) * r * r + 2.0 * dot(es[$G], one) * r + dot(s2, one)) / width;
        inv[$G] = r;
        mean[$G] = shifted + k;
        rstd[$G] = inverseSqrt(max(square - shifted * shifted, 0.0) + p.eps);
    }
    //#end
    let pt0 = pix * p.inner4;
    let pb0 = (b * p.pixels + pix) * p.inner4;
    for (var j = 0u; j < p.inner4; j++) {
        let pt = ptable[pt0 + j];
        let pb = pbase[pb0 + j];
        let a = affine[j];
        let a1 = affine[p.inner4 + j];
        //#unroll G {{GPB}}
        {
            let g = g0 + $Gu;
            let wq = (pt - pcam[p.pcam_at + g * p.inner4 + j]) * inv[$G] + pb;
            out[(g * p.pixels + pix) * p.inner4 + j] = (wq - mean[$G] * a) * rstd[$G] + a1;
        }
        //#end
    }
}
