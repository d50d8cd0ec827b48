// out[c, p] = x[c, p] * gain[c] * scale[c] + shift[c]: the channel attention's excitation and the
// folded inference BatchNorm in one pass over a channel-first [C, H*W] map.

struct Params {
    channels: u32,
    area: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gain: array<f32>;
@group(0) @binding(3) var<storage, read> scale: array<f32>;
@group(0) @binding(4) var<storage, read> shift: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.channels * p.area) {
        return;
    }
    let c = i / p.area;
    out[i] = x[i] * gain[c] * scale[c] + shift[c];
}
