// C[M, N] = A[M, K] B[K, N] + epilogue for products with few rows (M <= 8: the CoMoE kernel
// generator, 1 x 128 x 147456), one row a workgroup, and f16 weights, on adapters where loads
// are expensive and subgroup shuffles cheap (lavapipe). Such a product is bound by its weight
// loads: B is read as packed pairs of halves, 8 columns per vec4<u32> load, twice what
// vec4<f16> gives, and widened with unpack2x16float (no SHADER_F16 needed). A is read once per
// SG vec4s of K, spread over the lanes, and passed round by subgroupShuffle.
// K / 4 is a multiple of SG and N a multiple of 8. Same epilogue flags as gemm.wgsl.

const SG: u32 = {{SG}}u;
const COLS8: u32 = {{COLS8}}u; // vec4<u32> (8 columns) per lane

//#include gemm_common

fn widen(u: u32) -> vec2<f32> {
    return unpack2x16float(u);
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let n8 = p.n / 8u;
    let k4 = p.k / 4u;
    let row = wg.y;
    let col0 = (wg.x * SG + lane) * COLS8;
    // Lanes past the edge clamp their loads and skip their stores, but keep shuffling.
    var cl: array<u32, COLS8>;
    //#unroll C {{COLS8}}
    cl[$C] = min(col0 + $Cu, n8 - 1u);
    //#end
    let my_row = row * k4;
    var acc: array<vec4<f32>, 2 * COLS8>;
    for (var kb = 0u; kb < k4; kb += SG) {
        let mine = a[my_row + kb + lane];
        // A rolled loop over the lanes' A values (its trip count is SG, as K / 4 is a multiple
        // of SG, but not a constant: NIR would unroll it): unrolled, its 4 * COLS8 * SG weight
        // loads took LLVM seconds to compile on lavapipe (Mesa 24.1 on: each lane-varying
        // storage access is a branch per lane and component); rolled it also runs faster
        // (8.4 against 10.1 ms at 1 x 128 x 65536, interleaved).
        let lanes_here = min(SG, k4 - kb);
        for (var l = 0u; l < lanes_here; l++) {
            let k0 = (kb + l) * 4u;
            //#unroll C {{COLS8}}
            {
                let u0 = ld_b(k0 * n8 + cl[$C]);
                let u1 = ld_b((k0 + 1u) * n8 + cl[$C]);
                let u2 = ld_b((k0 + 2u) * n8 + cl[$C]);
                let u3 = ld_b((k0 + 3u) * n8 + cl[$C]);
                let lo0 = vec4<f32>(widen(u0.x), widen(u0.y));
                let hi0 = vec4<f32>(widen(u0.z), widen(u0.w));
                let lo1 = vec4<f32>(widen(u1.x), widen(u1.y));
                let hi1 = vec4<f32>(widen(u1.z), widen(u1.w));
                let lo2 = vec4<f32>(widen(u2.x), widen(u2.y));
                let hi2 = vec4<f32>(widen(u2.z), widen(u2.w));
                let lo3 = vec4<f32>(widen(u3.x), widen(u3.y));
                let hi3 = vec4<f32>(widen(u3.z), widen(u3.w));
                let av = subgroupShuffle(mine, l);
                acc[2 * $C] += av.x * lo0 + av.y * lo1 + av.z * lo2 + av.w * lo3;
                acc[2 * $C + 1] += av.x * hi0 + av.y * hi1 + av.z * hi2 + av.w * hi3;
            }
            //#end
        }
    }
    // The epilogue reads the tile at run-time indices (see gemm_subgroup.wgsl: the tile then
    // lives in memory, a gather without branches on lavapipe).
    let base = row * p.c_stride4 + p.c_offset4;
    for (var col = 0u; col < COLS8; col++) {
        if (col0 + col < n8) {
            let c0 = 2u * (col0 + col);
            c[base + c0] = epilogue(acc[2u * col], bias_of(c0), base + c0);
            c[base + c0 + 1u] = epilogue(acc[2u * col + 1u], bias_of(c0 + 1u), base + c0 + 1u);
        }
    }
}
