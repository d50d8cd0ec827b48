// Batched transpose: out[b, s, r] = x[b, r, s]. Moves maps between the channel-first layout of
// the interface ([L, C, H*W]) and the token-major layout the kernels work in ([L, H*W, C]).
//
// The grid is 3-D (x: r in 64s, y: s, z: b), so no invocation divides: on lavapipe an integer
// division by a runtime value is a scalar `div` per lane, and the 1-D form's four of them per
// element cost about as much as its two memory accesses.

//#include transpose_common
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let per = p.rows * p.cols;
    // Each dimension covers at most 65535 workgroups (the dispatch limit); larger maps stride
    // over it. Consecutive invocations write consecutive words.
    for (var r = gid.x; r < p.rows; r += groups.x * 64u) {
        for (var s = gid.y; s < p.cols; s += groups.y) {
            out[gid.z * per + s * p.rows + r] = x[gid.z * per + r * p.cols + s];
        }
    }
}
