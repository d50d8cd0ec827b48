// Batched transpose: out[b, s, r] = x[b, r, s]. Moves maps between the channel-first layout of
// the interface ([L, C, H*W]) and the token-major layout the kernels work in ([L, H*W, C]).

struct Params {
    batch: u32,
    rows: u32,
    cols: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let per = p.rows * p.cols;
    if (i >= p.batch * per) {
        return;
    }
    // i indexes the output [b, s, r], so consecutive invocations write consecutive words.
    let b = i / per;
    let rem = i % per;
    let s = rem / p.rows;
    let r = rem % p.rows;
    out[i] = x[b * per + r * p.cols + s];
}
