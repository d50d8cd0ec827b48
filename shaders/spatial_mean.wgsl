// Mean over the spatial cells of channel-first maps: out[offset + r] = mean_p x[r, p] for
// x [rows, area]. One invocation per (map, channel) row: CoMoE's pooled F_c and the
// FusionModule's squeeze over the L slot maps and F_res (written side by side).

struct Params {
    rows: u32,
    area: u32,
    offset: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x;
    if (r >= p.rows) {
        return;
    }
    let n4 = p.area / 4u;
    var sum = vec4<f32>(0.0);
    for (var i = 0u; i < n4; i++) {
        sum += x[r * n4 + i];
    }
    out[p.offset + r] = (sum.x + sum.y + sum.z + sum.w) / f32(p.area);
}
