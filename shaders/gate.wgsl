// The CoMoE gate as the released code computes it: g = W mean_hw(F_c) + b over the L slots,
// then one softmax of g * m + (1 - m) * fill, m the cav mask (fill -1e9 in the published config,
// which makes a padded slot's weight exactly 0 in f32). Tiny (L x C, C a multiple of 4): one
// invocation.

struct Params {
    slots: u32,
    channels: u32,
    fill: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pooled: array<vec4<f32>>; // [C]
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>; // [L, C]
@group(0) @binding(3) var<storage, read> bias: array<f32>;         // [L]
@group(0) @binding(4) var<storage, read> cav: array<f32>;          // [L]
@group(0) @binding(5) var<storage, read_write> gate: array<f32>;   // [L]

@compute @workgroup_size(1)
fn main() {
    let c4 = p.channels / 4u;
    var g_max = -3.4e38;
    for (var k = 0u; k < p.slots; k++) {
        var g = bias[k];
        for (var c = 0u; c < c4; c++) {
            g += dot(weight[k * c4 + c], pooled[c]);
        }
        let m = cav[k];
        let v = g * m + (1.0 - m) * p.fill;
        gate[k] = v;
        g_max = max(g_max, v);
    }
    var total = 0.0;
    for (var k = 0u; k < p.slots; k++) {
        let e = exp(gate[k] - g_max);
        gate[k] = e;
        total += e;
    }
    for (var k = 0u; k < p.slots; k++) {
        gate[k] = gate[k] / total;
    }
}
