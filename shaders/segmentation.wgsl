// Per-pixel softmax over one head's classes and the argmax class map.
// Logits are channel-first [channels, area]; the head owns channels start .. start + classes.
// One invocation per 4 pixels: the u8 class map is written packed, four pixels per u32, in
// little-endian byte order, so it reads back as bytes. Ties go to the lowest class, as argmax.

struct Params {
    classes: u32,
    start: u32,
    area: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read_write> prob: array<f32>;   // [classes, area]
@group(0) @binding(3) var<storage, read_write> map: array<u32>;    // [area / 4]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let quad = gid.x + gid.y * groups.x * 64u;
    if (quad * 4u >= p.area) {
        return;
    }
    var packed = 0u;
    for (var e = 0u; e < 4u; e++) {
        let px = quad * 4u + e;
        var best = 0u;
        var top = logits[p.start * p.area + px];
        for (var k = 1u; k < p.classes; k++) {
            let v = logits[(p.start + k) * p.area + px];
            if (v > top) {
                top = v;
                best = k;
            }
        }
        var total = 0.0;
        for (var k = 0u; k < p.classes; k++) {
            total += exp(logits[(p.start + k) * p.area + px] - top);
        }
        for (var k = 0u; k < p.classes; k++) {
            prob[k * p.area + px] = exp(logits[(p.start + k) * p.area + px] - top) / total;
        }
        packed |= best << (8u * e);
    }
    map[quad] = packed;
}
