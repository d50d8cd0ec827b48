// C[M, N] = A[M, K] B[K, N] with a fused epilogue: + bias[N], then an activation (exact GELU,
// ReLU or sigmoid), then += C.
//
// Register-blocked tiling: each invocation owns a 4-row x 8-column block of C in registers and
// walks K four at a time, so every loaded vec4 of A feeds 8 FMAs and every vec4 of B feeds 16.
// No shared memory and no subgroups: it works on every adapter (gemm_subgroup.wgsl is the
// software adapter's variant, chosen in ops::gemm). B is read as vec4.
// K and N are multiples of 4; M is arbitrary.
{{ENABLE_F16}}

//#include gemm_common

const ROWS: u32 = 4u;

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let col0 = gid.x * 2u;
    let row0 = gid.y * ROWS;
    if (row0 >= p.m || col0 >= n4) {
        return;
    }
    // Clamp the loads of a ragged edge; the stores below skip what lies outside C.
    let col1 = min(col0 + 1u, n4 - 1u);
    // A batch of products along the grid's z: A, B and C each hold the batch's matrices one
    // after another (z is 0 for a single product).
    let a0 = gid.z * p.m * k4;
    let b0 = gid.z * p.k * n4;
    let c0 = gid.z * p.m * p.c_stride4;
    var rows: array<u32, 4>;
    for (var i = 0u; i < ROWS; i++) {
        rows[i] = a0 + min(row0 + i, p.m - 1u) * k4;
    }
    var acc: array<array<vec4<f32>, 2>, 4>;
    for (var kk = 0u; kk < k4; kk++) {
        var av: array<vec4<f32>, 4>;
        for (var i = 0u; i < ROWS; i++) {
            av[i] = a[rows[i] + kk];
        }
        for (var j = 0u; j < 4u; j++) {
            let krow = b0 + (kk * 4u + j) * n4;
            let b0 = vec4<f32>(ld_b(krow + col0));
            let b1 = vec4<f32>(ld_b(krow + col1));
            for (var i = 0u; i < ROWS; i++) {
                acc[i][0] += av[i][j] * b0;
                acc[i][1] += av[i][j] * b1;
            }
        }
    }
    for (var i = 0u; i < ROWS; i++) {
        let row = row0 + i;
        if (row >= p.m) {
            break;
        }
        for (var h = 0u; h < 2u; h++) {
            let col = col0 + h;
            if (col >= n4) {
                break;
            }
            let idx = c0 + row * p.c_stride4 + p.c_offset4 + col;
            c[idx] = epilogue(acc[i][h], bias_of(col), idx);
        }
    }
}
