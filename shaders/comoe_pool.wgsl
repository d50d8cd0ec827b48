// CoMoE's pooling of each slot's map x_k [C, H, W] to the vector z_k its MLP reads, flattened
// in (c, y, x) order. STATIC false ("dynamic"): torch's avg_pool3d over (C, H, W) jointly, a
// cubic kernel `kernel` with `stride`, no padding. STATIC true ("static"): adaptive average
// pooling of H, W to out_h x out_w per channel (bin i spans floor(i H / n) .. ceil((i+1) H / n)).
// One invocation per output value; slots without an agent are zero maps, so their z is 0.

const STATIC: bool = {{STATIC}};

struct Params {
    slots: u32,
    channels: u32,
    height: u32,
    width: u32,
    kernel: u32,
    stride: u32,
    // the pooled grid: (out_c, out_h, out_w), out_c = channels when STATIC
    out_c: u32,
    out_h: u32,
    out_w: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;          // [L, C, H, W]
@group(0) @binding(2) var<storage, read> cav: array<f32>;        // [L]
@group(0) @binding(3) var<storage, read_write> z: array<f32>;    // [L, out_c * out_h * out_w]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let per = p.out_c * p.out_h * p.out_w;
    let i = gid.x;
    if (i >= p.slots * per) {
        return;
    }
    let k = i / per;
    let oc = (i % per) / (p.out_h * p.out_w);
    let oy = (i % (p.out_h * p.out_w)) / p.out_w;
    let ox = i % p.out_w;
    if (cav[k] == 0.0) {
        z[i] = 0.0;
        return;
    }
    var c0 = oc;
    var c1 = oc + 1u;
    var y0 = oy * p.stride;
    var y1 = y0 + p.kernel;
    var x0 = ox * p.stride;
    var x1 = x0 + p.kernel;
    if (!STATIC) {
        c0 = oc * p.stride;
        c1 = c0 + p.kernel;
    } else {
        y0 = (oy * p.height) / p.out_h;
        y1 = ((oy + 1u) * p.height + p.out_h - 1u) / p.out_h;
        x0 = (ox * p.width) / p.out_w;
        x1 = ((ox + 1u) * p.width + p.out_w - 1u) / p.out_w;
    }
    let area = p.height * p.width;
    var sum = 0.0;
    for (var c = c0; c < c1; c++) {
        let plane = (k * p.channels + c) * area;
        for (var y = y0; y < y1; y++) {
            for (var xx = x0; xx < x1; xx++) {
                sum += x[plane + y * p.width + xx];
            }
        }
    }
    z[i] = sum / f32((c1 - c0) * (y1 - y0) * (x1 - x0));
}
