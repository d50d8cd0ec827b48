// Camera images to the encoder's input: u8 RGB [images, Hs, Ws, 3] (four bytes a word) to f32
// [images, 4, H, W] (or channel-blocked [images, 1, H, W, 4]): x / 255, then per channel (x - mean) / std; the fourth channel is zero
// (the first conv takes input channels in fours). An image of another size than the model's is
// resized bilinearly with half-pixel centres (torch's interpolate, align_corners=False) on the
// way; at the model's size every sample lands on a pixel and the values pass unchanged.

struct Params {
    images: u32,
    src_height: u32,
    src_width: u32,
    height: u32,
    width: u32,
    mean_r: f32,
    mean_g: f32,
    mean_b: f32,
    inv_std_r: f32,
    inv_std_g: f32,
    inv_std_b: f32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<u32>;
//#if {{BLOCKED}}
@group(0) @binding(2) var<storage, read_write> out: array<vec4<f32>>; // [images, 1, H, W, 4]
//#else
@group(0) @binding(2) var<storage, read_write> out: array<f32>;       // [images, 4, H, W]
//#endif

fn byte_at(i: u32) -> f32 {
    return f32((src[i / 4u] >> (8u * (i % 4u))) & 255u);
}

// Where output index `o` of an axis of `n_out` samples the axis of `n_in`: the two taps and the
// second's weight.
fn taps(o: u32, n_in: u32, n_out: u32) -> vec3<f32> {
    let s = max((f32(o) + 0.5) * f32(n_in) / f32(n_out) - 0.5, 0.0);
    let i0 = min(u32(s), n_in - 1u);
    let i1 = min(i0 + 1u, n_in - 1u);
    return vec3<f32>(f32(i0), f32(i1), s - f32(i0));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * 64u;
    let area = p.height * p.width;
    if (i >= p.images * area) {
        return;
    }
    let n = i / area;
    let y = (i % area) / p.width;
    let x = i % p.width;
    let ty = taps(y, p.src_height, p.height);
    let tx = taps(x, p.src_width, p.width);
    let row0 = (n * p.src_height + u32(ty.x)) * p.src_width;
    let row1 = (n * p.src_height + u32(ty.y)) * p.src_width;
    let base = n * 4u * area + y * p.width + x;
    let mean = vec3<f32>(p.mean_r, p.mean_g, p.mean_b);
    let inv_std = vec3<f32>(p.inv_std_r, p.inv_std_g, p.inv_std_b);
    var px = vec4<f32>(0.0);
    for (var c = 0u; c < 3u; c++) {
        let a = byte_at((row0 + u32(tx.x)) * 3u + c);
        let b = byte_at((row0 + u32(tx.y)) * 3u + c);
        let d = byte_at((row1 + u32(tx.x)) * 3u + c);
        let e = byte_at((row1 + u32(tx.y)) * 3u + c);
        let top = a + (b - a) * tx.z;
        let bottom = d + (e - d) * tx.z;
        let v = (top + (bottom - top) * ty.z) / 255.0;
        px[c] = (v - mean[c]) * inv_std[c];
    }
//#if {{BLOCKED}}
    out[n * area + y * p.width + x] = px;
//#else
    out[base] = px.x;
    out[base + area] = px.y;
    out[base + 2u * area] = px.z;
    out[base + 3u * area] = 0.0;
//#endif
}
