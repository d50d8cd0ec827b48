// The DMoE gate, literally as the paper writes it: g = W mean(F_c) + b, a = softmax(g), then a
// second softmax over the real slots only (masked ones get -inf, so exactly zero weight).
// Tiny (L x C, C a multiple of 4): one invocation, in two dispatches (STAGE 1: g and a; STAGE 2:
// the masked softmax of a). On lavapipe one kernel holding both softmaxes' exp calls ran
// 50 times slower than the two apart (3.5 ms against 0.07 ms, measured).

const STAGE: u32 = {{STAGE}}u;

struct Params {
    slots: u32,
    channels: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pooled: array<vec4<f32>>; // [C]
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>; // [L, C]
@group(0) @binding(3) var<storage, read> bias: array<f32>;         // [L]
@group(0) @binding(4) var<storage, read> cav: array<f32>;          // [L]
@group(0) @binding(5) var<storage, read_write> gate: array<f32>;   // [L]: a, then a~

@compute @workgroup_size(1)
fn main() {
    if (STAGE == 1u) {
        var g_max = -3.0e38;
        let c4 = p.channels / 4u;
        for (var k = 0u; k < p.slots; k++) {
            var g = bias[k];
            for (var c = 0u; c < c4; c++) {
                g += dot(weight[k * c4 + c], pooled[c]);
            }
            gate[k] = g;
            g_max = max(g_max, g);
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
    } else {
        // a_k in (0, 1], so the second softmax needs no shift; masked slots are skipped outright.
        var total = 0.0;
        for (var k = 0u; k < p.slots; k++) {
            var e = 0.0;
            if (cav[k] != 0.0) {
                e = exp(gate[k]);
            }
            gate[k] = e;
            total += e;
        }
        for (var k = 0u; k < p.slots; k++) {
            gate[k] = gate[k] / total;
        }
    }
}
