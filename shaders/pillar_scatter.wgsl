// PointPillarScatter as a gather: every cell of the canvas [channels, ny, nx] takes its
// pillar's features, or zero where no pillar is (the canvas is written whole: nothing to clear).

struct Params {
    channels: u32,
    cells: u32,  // ny * nx
    offset: u32, // where this canvas starts in `canvas` (a slot of a batch of canvases)
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> table: array<u32>;      // [cells]: pillar or 0xffffffff
@group(0) @binding(2) var<storage, read> features: array<f32>;   // [pillars, channels]
@group(0) @binding(3) var<storage, read_write> canvas: array<f32>; // [.., channels, cells]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.channels * p.cells) {
        return;
    }
    let c = i / p.cells;
    let m = table[i % p.cells];
    var v = 0.0;
    if (m != 0xffffffffu) {
        v = features[m * p.channels + c];
    }
    canvas[p.offset + i] = v;
}
