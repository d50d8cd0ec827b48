// torch's PixelShuffle(s) into a channel range of a wider map: input [batch, C s^2, H, W],
// channel c * s^2 + dy * s + dx of cell (y, x) to output channel `offset` + c at cell
// (s y + dy, s x + dx) of [batch, total, s H, s W]. A transposed conv whose kernel equals its
// stride (the LiDAR backbone's deblocks) is a 1x1 conv to C s^2 channels, then this.

struct Params {
    batch: u32,
    channels: u32, // C of the output range
    scale: u32,
    height: u32,   // of the input
    width: u32,
    total: u32,    // channels of the output map
    offset: u32,   // its first channel written
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let s = p.scale;
    let ho = p.height * s;
    let wo = p.width * s;
    if (i >= p.batch * p.channels * ho * wo) {
        return;
    }
    // i indexes the output range [b, C, sH, sW]: consecutive invocations write consecutive words
    let xo = i % wo;
    let yo = (i / wo) % ho;
    let c = (i / (wo * ho)) % p.channels;
    let b = i / (wo * ho * p.channels);
    let ci = (c * s + yo % s) * s + xo % s;
    let v = x[((b * p.channels * s * s + ci) * p.height + yo / s) * p.width + xo / s];
    out[((b * p.total + p.offset + c) * ho + yo) * wo + xo] = v;
}
