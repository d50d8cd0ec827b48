// torch's PixelUnshuffle(2): [batch, C, H, W] to [batch, 4C, H/2, W/2], output channel
// c * 4 + dy * 2 + dx holding input cell (2y + dy, 2x + dx) of channel c.

struct Params {
    batch: u32,
    channels: u32, // of the input
    height: u32, // of the input, even
    width: u32, // even
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    if (i >= p.batch * p.channels * p.height * p.width) {
        return;
    }
    // i indexes the output [b, 4C, H/2, W/2], so consecutive invocations write consecutive words.
    let w2 = p.width / 2u;
    let area2 = (p.height / 2u) * w2;
    let xo = i % w2;
    let yo = (i / w2) % (p.height / 2u);
    let co = (i / area2) % (4u * p.channels);
    let b = i / (area2 * 4u * p.channels);
    let c = co / 4u;
    let dy = (co % 4u) / 2u;
    let dx = co % 2u;
    out[i] = x[((b * p.channels + c) * p.height + 2u * yo + dy) * p.width + 2u * xo + dx];
}
