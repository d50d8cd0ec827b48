// The FusionModule's 1x1 conv weights for this frame. W [out, (L+1) C] is the conv with its
// BatchNorm folded in; input map j (slots 0..L-1, then F_res) is scaled by its SE weight v_j,
// which is the same as scaling the map. Split for the two products that make the conv:
// the slots that hold agents, compact [out, used * C] (the other slots' maps are zero, so
// their columns are skipped, exactly), and F_res [out, C].

struct Params {
    out_dim: u32,
    slots: u32,
    channels: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;             // [out, (L+1) C]
@group(0) @binding(2) var<storage, read> v: array<f32>;             // [L+1]
@group(0) @binding(3) var<storage, read> used: array<u32>;          // slots that hold agents
@group(0) @binding(4) var<storage, read_write> a_slots: array<f32>; // [out, used * C]
@group(0) @binding(5) var<storage, read_write> a_res: array<f32>;   // [out, C]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let row = (p.slots + 1u) * p.channels;
    if (i >= p.out_dim * row) {
        return;
    }
    let o = i / row;
    let j = (i % row) / p.channels;
    let c = i % p.channels;
    let n = used[0];
    if (j == p.slots) {
        a_res[o * p.channels + c] = w[i] * v[j];
    } else if (j < n) {
        a_slots[(o * n + j) * p.channels + c] = w[i] * v[j];
    }
}
