// PillarVFE of HEAL's PointPillar (one PFN layer): per pillar and output channel, the 10
// augmented features of each of its points [x, y, z, r, offsets from the points' mean, offsets
// from the pillar's centre], the linear layer with its BatchNorm folded in, ReLU, and the max
// over all `slots` slots. HEAL feeds the empty slots' zeros through the layer too, so a pillar
// of fewer points than slots also takes ReLU(bias) into its max.

struct Params {
    capacity: u32,   // pillars the buffers hold; this frame's count is frame[0]
    slots: u32,      // T, HEAL's max_points_per_voxel
    channels: u32,   // output channels
    voxel_x: f32,    // voxel sizes
    voxel_y: f32,
    centre_x: f32,   // the centre of cell (0, 0, 0): voxel / 2 + range min
    centre_y: f32,
    centre_z: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>; // grouped by pillar
@group(0) @binding(2) var<storage, read> starts: array<u32>;       // [capacity + 1]
@group(0) @binding(3) var<storage, read> coords: array<u32>;       // [capacity, 2]: row (y), column (x)
@group(0) @binding(4) var<storage, read> frame: array<u32>;        // [0]: pillars this frame
@group(0) @binding(5) var<storage, read> weight: array<f32>;       // [channels, 10]
@group(0) @binding(6) var<storage, read> bias: array<f32>;         // [channels]
@group(0) @binding(7) var<storage, read_write> out: array<f32>;    // [capacity, channels]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let m = i / p.channels;
    let c = i % p.channels;
    if (m >= frame[0]) {
        return;
    }
    let s0 = starts[m];
    let n = starts[m + 1u] - s0;
    var sum = vec3<f32>(0.0);
    for (var k = 0u; k < n; k++) {
        sum += points[s0 + k].xyz;
    }
    let mean = sum / f32(n);
    let centre = vec3<f32>(f32(coords[2u * m + 1u]) * p.voxel_x + p.centre_x,
                           f32(coords[2u * m]) * p.voxel_y + p.centre_y,
                           p.centre_z);
    let wr = c * 10u;
    let b = bias[c];
    var best = 0.0; // ReLU outputs are >= 0
    if (n < p.slots) {
        best = max(b, 0.0);
    }
    for (var k = 0u; k < n; k++) {
        let q = points[s0 + k];
        let d = q.xyz - mean;
        let e = q.xyz - centre;
        var y = weight[wr] * q.x + weight[wr + 1u] * q.y + weight[wr + 2u] * q.z + weight[wr + 3u] * q.w;
        y += weight[wr + 4u] * d.x + weight[wr + 5u] * d.y + weight[wr + 6u] * d.z;
        y += weight[wr + 7u] * e.x + weight[wr + 8u] * e.y + weight[wr + 9u] * e.z;
        best = max(best, max(y + b, 0.0));
    }
    out[m * p.channels + c] = best;
}
