// Max-pooling, a square window of any size, stride and padding (padded cells never win, as in
// torch's max_pool2d): out[n, c, y, x] = max over the window at (y*s - pad, x*s - pad).
// One invocation per output cell; channels are planes of the batch, or (T = vec4<f32>) groups of
// four channels of a channel-blocked map, pooled together.

struct Params {
    planes: u32, // images x channels
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<{{T}}>;
@group(0) @binding(2) var<storage, read_write> out: array<{{T}}>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let area = p.out_height * p.out_width;
    if (i >= p.planes * area) {
        return;
    }
    let plane = i / area;
    let top = i32(((i % area) / p.out_width) * p.stride) - i32(p.padding);
    let left = i32((i % p.out_width) * p.stride) - i32(p.padding);
    let base = plane * p.in_height * p.in_width;
    var m = {{T}}(-3.4028235e38);
    for (var ky = 0u; ky < p.kernel; ky++) {
        let r = top + i32(ky);
        if (r < 0 || r >= i32(p.in_height)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let c = left + i32(kx);
            if (c >= 0 && c < i32(p.in_width)) {
                m = max(m, x[base + u32(r) * p.in_width + u32(c)]);
            }
        }
    }
    out[i] = m;
}
