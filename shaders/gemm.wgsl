// C[M, N] = A[M, K] B[K, N] with a fused epilogue: + bias[N], then an activation (exact GELU,
// ReLU or sigmoid), then += C.
//
// Register-blocked tiling: each invocation owns a 4-row x 8-column block of C in registers and
// walks K four at a time, so every loaded vec4 of A feeds 8 FMAs and every vec4 of B feeds 16.
// No shared memory: it works on every adapter (the subgroup and shared-memory variants are
// chosen per adapter elsewhere). A, C are f32; B (the weights) is {{W}}, read as vec4.
// K and N are multiples of 4; M is arbitrary.
{{ENABLE_F16}}

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // bit 0: add bias, bit 1: GELU, bit 2: accumulate into C (residual), bit 3: ReLU,
    // bit 4: sigmoid
    flags: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<{{W}}>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> c: array<vec4<f32>>;

const ROWS: u32 = 4u;

// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7): WGSL has no erf builtin.
fn erf_approx(x: vec4<f32>) -> vec4<f32> {
    let s = sign(x);
    let ax = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * ax);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return s * (1.0 - poly * exp(-ax * ax));
}

fn gelu(x: vec4<f32>) -> vec4<f32> {
    return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752));
}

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
    var rows: array<u32, 4>;
    for (var i = 0u; i < ROWS; i++) {
        rows[i] = min(row0 + i, p.m - 1u) * k4;
    }
    var acc: array<array<vec4<f32>, 2>, 4>;
    for (var kk = 0u; kk < k4; kk++) {
        var av: array<vec4<f32>, 4>;
        for (var i = 0u; i < ROWS; i++) {
            av[i] = a[rows[i] + kk];
        }
        for (var j = 0u; j < 4u; j++) {
            let krow = (kk * 4u + j) * n4;
            let b0 = vec4<f32>(b[krow + col0]);
            let b1 = vec4<f32>(b[krow + col1]);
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
            var v = acc[i][h];
            if ((p.flags & 1u) != 0u) {
                v += bias[col];
            }
            if ((p.flags & 2u) != 0u) {
                v = gelu(v);
            }
            if ((p.flags & 8u) != 0u) {
                v = max(v, vec4<f32>(0.0));
            }
            if ((p.flags & 16u) != 0u) {
                v = 1.0 / (1.0 + exp(-v));
            }
            let idx = row * n4 + col;
            if ((p.flags & 4u) != 0u) {
                v += c[idx];
            }
            c[idx] = v;
        }
    }
}
