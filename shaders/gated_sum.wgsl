// out[j] = base[j] (when residual) + scale * sum_k gate[k] * x[k, j], for x [K, n], gate [K].
// Serves both CoMoE sums: the mixed latent sum_k a_k h_k and F_res = F_c + w_res sum_k a_k E_k.
// Slots whose gate is exactly zero (padded, with the published fill value) are skipped: exact.

struct Params {
    experts: u32,
    // vec4s per expert
    n4: u32,
    residual: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> gate: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> base: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let j = gid.x + gid.y * groups.x * 64u;
    if (j >= p.n4) {
        return;
    }
    var v = vec4<f32>(0.0);
    for (var k = 0u; k < p.experts; k++) {
        let a = gate[k];
        if (a != 0.0) {
            v += a * x[k * p.n4 + j];
        }
    }
    v *= p.scale;
    if (p.residual != 0u) {
        v += base[j];
    }
    out[j] = v;
}
