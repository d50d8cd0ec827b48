// ROI mask: which ego cells each slot's warped map covers, by a nearest-neighbour warp of a map
// of ones (in the plain frame, as CoBEVT does), times the slot's cav mask. One invocation per
// (slot, pixel); round() is round-half-to-even, as grid_sample's nearest mode.

struct Params {
    slots: u32,
    height: u32,
    width: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> maps: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> cav: array<f32>;
@group(0) @binding(3) var<storage, read_write> mask: array<f32>;

//#include sttf_common

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let area = p.height * p.width;
    if (i >= p.slots * area) {
        return;
    }
    let slot = i / area;
    let pixel = i % area;
    let src_cell = round(source_cell(maps[2u * slot], maps[2u * slot + 1u], pixel, p.width));
    let sr = src_cell.x;
    let sc = src_cell.y;
    let inside = sr >= 0.0 && sr <= f32(p.height - 1u) && sc >= 0.0 && sc <= f32(p.width - 1u);
    mask[i] = select(0.0, cav[slot], inside);
}
