// 2-D convolution as an implicit GEMM for GPUs, the tier that stages tiles through workgroup
// memory: C [pixels of all images, C_out] = A [pixels, k * k * C_in] W [k * k * C_in, C_out],
// A's row of a pixel being its receptive field (tap-major, as the weights' rows: [ky, kx, in]),
// never stored. Same contract as conv2d.wgsl (any square kernel, stride and zero padding;
// either layout; packed f16 weights; the epilogue of conv2d_common's `finish`).
//
// A workgroup of 16 x 16 invocations owns 64 pixels x 64 output channels; each invocation 4
// pixels x one vec4 of channels in registers. Per step of 16 rows of K every invocation gathers
// 4 values of A (zero outside the map or past K) and loads one vec4 of the weights into
// workgroup memory; after a barrier each reads 4 A values and one weight vec4 per row.

//#include conv2d_common

const BM: u32 = 64u; // pixels a workgroup
const BN4: u32 = 16u; // vec4s of output channels a workgroup
const BK: u32 = 16u; // rows of K a tile

var<workgroup> tile_a: array<array<f32, BM>, BK>; // [k][pixel]
var<workgroup> tile_w: array<array<vec4<f32>, BN4>, BK>; // [k][vec4 of channels]

// Input channel `i` at (r, c) of the image whose map starts at x0, zero outside the map.
fn input_at(x0: u32, i: u32, r: i32, c: i32, in_area: u32) -> f32 {
    if (r < 0 || c < 0 || r >= i32(p.in_height) || c >= i32(p.in_width)) {
        return 0.0;
    }
    let s = x0 + u32(r) * p.in_width + u32(c);
//#if {{IN_BLOCKED}}
    return x[s + (i / 4u) * in_area][i % 4u];
//#else
    return x[s + i * in_area];
//#endif
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let area = p.out_height * p.out_width;
    let in_area = p.in_height * p.in_width;
    let pixels = p.images * area;
    let c4 = p.out_channels / 4u;
    let kk = p.kernel * p.kernel * p.in_channels;
    let per_image = select(p.in_channels, p.in_channels / 4u, IN_BLOCKED) * in_area;
    let m0 = wg.y * BM;
    let col0 = wg.x * BN4;
    let t = lid.y * 16u + lid.x;

    // A's loads: pixel t % 64 of the tile, rows (t / 64) * 4 .. + 3 of the K step.
    let a_pixel = t % BM;
    let a_k = (t / BM) * 4u;
    let m = min(m0 + a_pixel, pixels - 1u);
    let image = m / area;
    let pixel = m % area;
    let top = i32((pixel / p.out_width) * p.stride) - i32(p.padding);
    let left = i32((pixel % p.out_width) * p.stride) - i32(p.padding);
    let x0 = image * per_image;
    // W's loads: row t / 16 of the K step, vec4 column t % 16.
    let w_k = t / BN4;
    let w_col = t % BN4;

    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < kk; k0 += BK) {
        for (var j = 0u; j < 4u; j++) {
            let kr = k0 + a_k + j;
            var v = 0.0;
            if (kr < kk) {
                let tap = kr / p.in_channels;
                let i = kr % p.in_channels;
                v = input_at(x0, i, top + i32(tap / p.kernel), left + i32(tap % p.kernel), in_area);
            }
            tile_a[a_k + j][a_pixel] = v;
        }
        var wv = vec4<f32>(0.0);
        let kr = k0 + w_k;
        if (kr < kk && col0 + w_col < c4) {
            wv = weight4(kr * c4 + col0 + w_col);
        }
        tile_w[w_k][w_col] = wv;
        workgroupBarrier();
        for (var k = 0u; k < BK; k++) {
            let w = tile_w[k][lid.x];
            for (var e = 0u; e < 4u; e++) {
                acc[e] += tile_a[k][lid.y * 4u + e] * w;
            }
        }
        workgroupBarrier();
    }
    let o4 = col0 + lid.x;
    if (o4 >= c4) {
        return;
    }
    for (var e = 0u; e < 4u; e++) {
        let me = m0 + lid.y * 4u + e;
        if (me < pixels) {
            finish(acc[e], o4, me % area, me / area);
        }
    }
}
