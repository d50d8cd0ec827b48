// C[M, N] = A[M, K] B[K, N] + epilogue, for adapters whose loads are expensive and whose
// subgroup shuffles are register moves (lavapipe: every storage load is a per-lane loop there).
//
// A workgroup is one subgroup of SG lanes and owns a ROWS x (8 * SG)-column tile of C. Each
// lane keeps ROWS rows x 8 columns (in memory: the epilogue indexes them at run time). Per four steps of K, a lane loads ROWS / SG
// vec4s of A (its share of the tile's rows) and 8 vec4s of B (its columns); every lane then takes
// each row's A values from the lane that loaded them with subgroupShuffle. With ROWS = 32 and SG = 8,
// 256 vec4 FMAs per 12 vec4s loaded; a product with few rows (the CoMoE kernel generator, a matrix-vector product)
// takes ROWS = M rounded up to a power of two, so no lane multiplies rows that do not exist.
// Loops over registers are unrolled (see gpu/shader.rs) so that every index is a constant.
// PACKED (the kernel `gemm_subgroup_packed`): B holds f16 pairs in u32 words, [K, N / 8] vec4s,
// so a lane's 8 columns are 4 loads per four steps of K instead of 8 (N a multiple of 8).
// Same epilogue flags as gemm.wgsl. K and N are multiples of 4; M is arbitrary. Needs the
// SUBGROUP feature (naga takes the subgroup builtins without an enable directive).
{{ENABLE_F16}}

const SG: u32 = {{SG}}u;
const ROWS: u32 = {{ROWS}}u;
const PER_LANE: u32 = {{PER_LANE}}u; // ceil(ROWS / SG)

//#include gemm_common

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let row0 = wg.y * ROWS;
    let col0 = (wg.x * SG + lane) * 2u;
    // Lanes past the edge clamp their loads and skip their stores, but keep shuffling.
    let cl0 = min(col0, n4 - 1u);
    let cl1 = min(col0 + 1u, n4 - 1u);
    // PACKED: B is [K, N / 8] vec4<u32> (N a multiple of 8).
    let n8 = p.n / 8u;
    let c8 = min(wg.x * SG + lane, max(n8, 1u) - 1u);
    // A batch of products along the grid's z (Winograd's element-wise products): A, B and C
    // each hold the batch's matrices one after another. z is 0 for a single product.
    let a0 = wg.z * p.m * k4;
    let b0 = wg.z * p.k * select(n4, n8, {{PACKED}});
    let c0 = wg.z * p.m * p.c_stride4;
    var my_rows: array<u32, PER_LANE>;
    //#unroll J {{PER_LANE}}
    my_rows[$J] = a0 + min(row0 + lane + $Ju * SG, p.m - 1u) * k4;
    //#end
    var acc: array<array<vec4<f32>, 2>, ROWS>;
    for (var kk = 0u; kk < k4; kk++) {
        var mine: array<vec4<f32>, PER_LANE>;
        //#unroll J {{PER_LANE}}
        mine[$J] = a[my_rows[$J] + kk];
        //#end
//#if {{PACKED}}
        // The lane's 8 columns of a row of K are one vec4<u32> of f16 pairs: 4 loads where
        // two vec4s of f32 or f16 take 8 (a load is a per-lane loop on lavapipe).
        let k0 = b0 + kk * 4u * n8;
        let u0 = ld_b(k0 + c8);
        let u1 = ld_b(k0 + n8 + c8);
        let u2 = ld_b(k0 + 2u * n8 + c8);
        let u3 = ld_b(k0 + 3u * n8 + c8);
        let b00 = vec4<f32>(unpack2x16float(u0.x), unpack2x16float(u0.y));
        let b10 = vec4<f32>(unpack2x16float(u0.z), unpack2x16float(u0.w));
        let b01 = vec4<f32>(unpack2x16float(u1.x), unpack2x16float(u1.y));
        let b11 = vec4<f32>(unpack2x16float(u1.z), unpack2x16float(u1.w));
        let b02 = vec4<f32>(unpack2x16float(u2.x), unpack2x16float(u2.y));
        let b12 = vec4<f32>(unpack2x16float(u2.z), unpack2x16float(u2.w));
        let b03 = vec4<f32>(unpack2x16float(u3.x), unpack2x16float(u3.y));
        let b13 = vec4<f32>(unpack2x16float(u3.z), unpack2x16float(u3.w));
//#else
        let k0 = b0 + kk * 4u * n4;
        let b00 = vec4<f32>(ld_b(k0 + cl0));
        let b01 = vec4<f32>(ld_b(k0 + n4 + cl0));
        let b02 = vec4<f32>(ld_b(k0 + 2u * n4 + cl0));
        let b03 = vec4<f32>(ld_b(k0 + 3u * n4 + cl0));
        let b10 = vec4<f32>(ld_b(k0 + cl1));
        let b11 = vec4<f32>(ld_b(k0 + n4 + cl1));
        let b12 = vec4<f32>(ld_b(k0 + 2u * n4 + cl1));
        let b13 = vec4<f32>(ld_b(k0 + 3u * n4 + cl1));
//#endif
        // Each register row's products behind its own test of the row against M (uniform: the
        // workgroup's rows): rows past the end skip them, and LLVM then schedules the rows
        // one by one. On lavapipe that ran the packed kernel 12-13 % faster at SwapFusion's
        // fc1 shape (5120 x 128 x 256, interleaved in one process, Zen 5 EPYC, Mesa 25) and the
        // f32 one ~4 %, for ~8 % more compile time; the same in the convs ran them slower.
        //#unroll R {{ROWS}}
        {
            let av = subgroupShuffle(mine[$Ru / SG], $Ru % SG);
            if (row0 + $Ru < p.m) {
                acc[$R][0] += av.x * b00 + av.y * b01 + av.z * b02 + av.w * b03;
                acc[$R][1] += av.x * b10 + av.y * b11 + av.z * b12 + av.w * b13;
            }
        }
        //#end
    }
    // The epilogue reads the tile at a run-time row index, so the register tile lives in
    // memory: on lavapipe that is a gather without branches (workgroup memory, as this kernel
    // staged the tile before, is a branch per lane), and LLVM no longer allocates registers
    // for 2 * ROWS live vec4s. Measured there (Zen 5 EPYC, Mesa 25, `compile_time`): the
    // packed kernel's compile 0.83 -> 0.34 s, its run at SwapFusion's fc1 8.3 -> 7.1 ms.
    // Unrolled per register row instead, the epilogue's flag branches and per-lane stores
    // took LLVM 4.6 s (the cold first frame compiles every kernel).
    let bias0 = bias_of(cl0);
    let bias1 = bias_of(cl1);
    let rows_here = select(0u, min(ROWS, p.m - row0), row0 < p.m);
    // Rows and the lane's two columns in one loop, so that the epilogue is in the code once
    // (a fifth less to compile on lavapipe, the same speed).
    for (var i = 0u; i < 2u * rows_here; i++) {
        let col = col0 + i % 2u;
        let base = c0 + (row0 + i / 2u) * p.c_stride4 + p.c_offset4;
        if (col < n4) {
            c[base + col] = epilogue(acc[i / 2u][i % 2u], select(bias0, bias1, i % 2u == 1u), base + col);
        }
    }
}
