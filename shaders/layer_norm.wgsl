// LayerNorm over the last axis of a row-major [rows, cols] matrix, one invocation per row.
// cols is a multiple of 4; statistics in two passes (mean, then centred variance) as PyTorch does.

//#include layer_norm_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = gid.x + gid.y * groups.x * 64u;
    if (row >= p.rows) {
        return;
    }
    let n4 = p.cols / 4u;
    let base = row * n4;
    var sum = vec4<f32>(0.0);
    for (var i = 0u; i < n4; i++) {
        sum += x[base + i];
    }
    let mean = (sum.x + sum.y + sum.z + sum.w) / f32(p.cols);
    var sq = vec4<f32>(0.0);
    for (var i = 0u; i < n4; i++) {
        let d = x[base + i] - mean;
        sq += d * d;
    }
    let variance = (sq.x + sq.y + sq.z + sq.w) / f32(p.cols);
    let inv_std = inverseSqrt(variance + p.eps);
    for (var i = 0u; i < n4; i++) {
        y[base + i] = (x[base + i] - mean) * inv_std * gamma[i] + beta[i];
    }
}
