// Batched transpose in 4 x 4 tiles: out[b, s, r] = x[b, r, s] for rows and columns that are
// multiples of 4. The same contract as transpose.wgsl; each invocation reads four vec4s (four
// rows of a tile) and writes four (its columns): on lavapipe every buffer access is a loop over
// the lanes, so a quarter of the accesses of one element per invocation.

//#include transpose_common
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let r4 = p.rows / 4u;
    let c4 = p.cols / 4u;
    let base = gid.z * r4 * p.cols; // in vec4s: one matrix is rows * cols / 4 of them
    // Tile (tr, tc): x rows 4 tr.., columns 4 tc..; consecutive invocations write consecutive
    // vec4s of an output row. Each grid dimension strides past the dispatch limit.
    for (var tr = gid.x; tr < r4; tr += groups.x * 64u) {
        for (var tc = gid.y; tc < c4; tc += groups.y) {
            let src = base + 4u * tr * c4 + tc;
            let a0 = x[src];
            let a1 = x[src + c4];
            let a2 = x[src + 2u * c4];
            let a3 = x[src + 3u * c4];
            let dst = base + 4u * tc * r4 + tr;
            out[dst] = vec4<f32>(a0.x, a1.x, a2.x, a3.x);
            out[dst + r4] = vec4<f32>(a0.y, a1.y, a2.y, a3.y);
            out[dst + 2u * r4] = vec4<f32>(a0.z, a1.z, a2.z, a3.z);
            out[dst + 3u * r4] = vec4<f32>(a0.w, a1.w, a2.w, a3.w);
        }
    }
}
