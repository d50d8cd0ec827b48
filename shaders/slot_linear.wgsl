// One linear layer per slot, all slots in one dispatch: out[k] = act(W_k x_k + b_k) with each
// slot k its own weights (CoMoE's `mlplist.{k}.fc1` / `fc2`). W [L, out, in] as PyTorch stores
// each layer; one invocation per (slot, output unit). Tiny layers (L x 512 x 256 at most in the
// published model): a plain dot product per invocation is enough.

struct Params {
    slots: u32,
    in_dim: u32,
    out_dim: u32,
    relu: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;         // [L, in]
@group(0) @binding(2) var<storage, read> w: array<f32>;         // [L, out, in]
@group(0) @binding(3) var<storage, read> bias: array<f32>;      // [L, out]
@group(0) @binding(4) var<storage, read_write> out: array<f32>; // [L, out]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.slots * p.out_dim) {
        return;
    }
    let k = i / p.out_dim;
    let row = i * p.in_dim;
    let xin = k * p.in_dim;
    var acc = 0.0;
    for (var j = 0u; j < p.in_dim; j++) {
        acc += w[row + j] * x[xin + j];
    }
    acc += bias[i];
    if (p.relu != 0u) {
        acc = max(acc, 0.0);
    }
    out[i] = acc;
}
