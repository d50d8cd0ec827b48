// Per-pixel softmax over one head's classes and the argmax class map.
// Logits are channel-first [channels, area]; the head owns channels start .. start + classes.
// One invocation per pixel; ties go to the lowest class, as argmax does. The class map is one
// u32 per cell (narrowed to u8 on the host): packing four cells per word needs a loop of stores
// per invocation, which leaked host memory on every dispatch on Mesa 22.3's lavapipe.

struct Params {
    classes: u32,
    start: u32,
    area: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read_write> prob: array<f32>;   // [classes, area]
@group(0) @binding(3) var<storage, read_write> map: array<u32>;    // [area]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let px = gid.x + gid.y * groups.x * 64u;
    if (px >= p.area) {
        return;
    }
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
    map[px] = best;
}
