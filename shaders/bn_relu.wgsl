// A BatchNorm (eval, folded to a scale and shift per channel) then ReLU, on channel-first maps
// [batch, C, area] or channel-blocked ones [batch, C/4, area, 4] (BLOCKED): FAX's key and value projections normalise before their 1x1 conv, so the
// BatchNorm cannot be folded into a conv's weights.

struct Params {
    total: u32, // batch x C x area
    area: u32,
    channels: u32,
    _pad: u32,
}

const BLOCKED: bool = {{BLOCKED}};

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> scale: array<f32>; // [C]
@group(0) @binding(3) var<storage, read> shift: array<f32>; // [C]
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.total) {
        return;
    }
    let c = select((i / p.area) % p.channels, ((i / 4u) / p.area % (p.channels / 4u)) * 4u + i % 4u, BLOCKED);
    out[i] = max(x[i] * scale[c] + shift[c], 0.0);
}
