// Mean over the agent slots: out[p, c] = mean_l x[l, p, c], for a token-major [L, P, C] map.

struct Params {
    slots: u32,
    // vec4s per slot: P * C / 4
    per_slot: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.per_slot) {
        return;
    }
    var sum = vec4<f32>(0.0);
    for (var l = 0u; l < p.slots; l++) {
        sum += x[l * p.per_slot + i];
    }
    out[i] = sum / f32(p.slots);
}
