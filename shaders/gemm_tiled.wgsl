// C[M, N] = A[M, K] B[K, N] + epilogue, for GPUs: the tier that stages tiles through workgroup
// memory (on a GPU a workgroup-memory read is a fraction of a global one, and every element of
// a tile staged there is read by a whole row or column of invocations). Same contract as
// gemm.wgsl (epilogue flags, C's column range, a batch of products along the grid's z); K and
// N multiples of 4, M arbitrary; B f32, or f16 where the adapter has SHADER_F16 ({{W}}), with
// f32 accumulation.
//
// A workgroup of 16 x 16 invocations owns a 64 x 64 tile of C; each invocation a 4 x 4 block
// (four rows of one vec4 column) in registers. Per step of 16 along K every invocation loads
// one vec4 of A (row-major along K, stored transposed so that a k-row of the tile is
// contiguous) and one vec4 of B into workgroup memory; after a barrier each reads 4 values of
// A and one vec4 of B per k, 16 FMAs per 5 reads. (lavapipe turns every workgroup-memory access
// into a per-lane loop, so there the subgroup GEMM is the fast path: BENCHMARKS.md.)
{{ENABLE_F16}}

//#include gemm_common

const BM: u32 = 64u; // rows of C a workgroup
const BN4: u32 = 16u; // vec4 columns of C a workgroup (64 columns)
const BK: u32 = 16u; // steps of K a tile

var<workgroup> tile_a: array<array<f32, BM>, BK>; // [k][row]
var<workgroup> tile_b: array<array<vec4<f32>, BN4>, BK>; // [k][vec4 column]

@compute @workgroup_size(16, 16)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let a0 = wg.z * p.m * k4;
    let b0 = wg.z * p.k * n4;
    let c0 = wg.z * p.m * p.c_stride4;
    let row0 = wg.y * BM;
    let col0 = wg.x * BN4;
    let t = lid.y * 16u + lid.x;
    // The tile loads: A's 64 rows x 4 vec4s of K, B's 16 rows of K x 16 vec4 columns, one
    // vec4 of each per invocation.
    let a_row = t / 4u;
    let a_k4 = t % 4u;
    let b_k = t / BN4;
    let b_col = t % BN4;
    let a_src = a0 + min(row0 + a_row, p.m - 1u) * k4;
    var acc: array<vec4<f32>, 4>;
    for (var kt = 0u; kt < p.k; kt += BK) {
        var av = vec4<f32>(0.0);
        let ka = kt / 4u + a_k4;
        if (ka < k4) {
            av = a[a_src + ka];
        }
        tile_a[a_k4 * 4u][a_row] = av.x;
        tile_a[a_k4 * 4u + 1u][a_row] = av.y;
        tile_a[a_k4 * 4u + 2u][a_row] = av.z;
        tile_a[a_k4 * 4u + 3u][a_row] = av.w;
        var bv = vec4<f32>(0.0);
        let kb = kt + b_k;
        if (kb < p.k && col0 + b_col < n4) {
            bv = vec4<f32>(ld_b(b0 + kb * n4 + col0 + b_col));
        }
        tile_b[b_k][b_col] = bv;
        workgroupBarrier();
        for (var k = 0u; k < BK; k++) {
            let b = tile_b[k][lid.x];
            for (var i = 0u; i < 4u; i++) {
                acc[i] += tile_a[k][lid.y * 4u + i] * b;
            }
        }
        workgroupBarrier();
    }
    let col = col0 + lid.x;
    if (col >= n4) {
        return;
    }
    let bias = bias_of(col);
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + lid.y * 4u + i;
        if (row < p.m) {
            let idx = c0 + row * p.c_stride4 + p.c_offset4 + col;
            c[idx] = epilogue(acc[i], bias, idx);
        }
    }
}
