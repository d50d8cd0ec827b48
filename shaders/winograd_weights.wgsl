// Winograd's weight transform U = G g G^T on the GPU, for 3x3 weights a frame writes (CoMoE's
// generated kernel): ops::winograd::transform_weights does the same for static weights on the
// host, in f64. g in the 3x3 kernels' layout [3, 3, C_in, C_out / 4] vec4s
// (ops::conv::kernel_layout), U [E, C_in, C_out / 4] vec4s: the batched GEMM's B, one matrix
// per element-wise product (E = N * N, N = T + 2, T = {{T}}). An invocation is one input
// channel and four output channels (`pairs` of them, C_in * C_out / 4).

const T: u32 = {{T}}u;
const N: u32 = T + 2u;

struct Params {
    pairs: u32,
    // N, passed so that the loops over it keep a run-time trip count (NIR unrolls constant
    // ones; see winograd_common.wgsl)
    side: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> g: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> u: array<vec4<f32>>;

// Row a of G (N x 3), Lavin and Gray's F(2x2, 3x3) or F(4x4, 3x3).
fn g_row(a: u32) -> vec3<f32> {
//#if {{F4}}
    switch (a) {
        case 0u: { return vec3<f32>(0.25, 0.0, 0.0); }
        case 1u: { return vec3<f32>(-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0); }
        case 2u: { return vec3<f32>(-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0); }
        case 3u: { return vec3<f32>(1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0); }
        case 4u: { return vec3<f32>(1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0); }
        default: { return vec3<f32>(0.0, 0.0, 1.0); }
    }
//#else
    switch (a) {
        case 0u: { return vec3<f32>(1.0, 0.0, 0.0); }
        case 1u: { return vec3<f32>(0.5, 0.5, 0.5); }
        case 2u: { return vec3<f32>(0.5, -0.5, 0.5); }
        default: { return vec3<f32>(0.0, 0.0, 1.0); }
    }
//#endif
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = gid.x + gid.y * nwg.x * 64u; // ops::grid_1d
    if (j >= p.pairs) {
        return;
    }
    var w: array<vec4<f32>, 9>; // [ky * 3 + kx]
    for (var k = 0u; k < 9u; k++) {
        w[k] = g[k * p.pairs + j];
    }
    for (var a = 0u; a < p.side; a++) {
        // Row a of G g: three taps along kx.
        let ga = g_row(a);
        let r0 = ga.x * w[0] + ga.y * w[3] + ga.z * w[6];
        let r1 = ga.x * w[1] + ga.y * w[4] + ga.z * w[7];
        let r2 = ga.x * w[2] + ga.y * w[5] + ga.z * w[8];
        for (var b = 0u; b < p.side; b++) {
            let gb = g_row(b);
            u[(a * p.side + b) * p.pairs + j] = gb.x * r0 + gb.y * r1 + gb.z * r2;
        }
    }
}
