// A 3x3 conv by Winograd's minimal filtering (ops::winograd), its last step and the kernel the
// conv3x3 and conv2d candidates name: `conv3x3_winograd` F(2x2, 3x3), `conv3x3_winograd_f4`
// F(4x4, 3x3). The output transform (the inverse of winograd_input.wgsl's tiles): the
// E = N * N element-wise products m [E, images * tiles, C / 4] (vec4s, four output channels
// each; the batched GEMM of ops::winograd wrote them) give tile t's T x T output cells as
// A^T m A (T = {{T}}, N = T + 2), then the conv's epilogue: the bias, what `out` held (ADD, a
// ResNet block's residual), ReLU, the input map added (RESIDUAL, CoMoE's); a weight set that is
// off writes zeros, or the input (as the direct kernels do). out [images, C, H, W], channel-first
// or channel-blocked (BLOCKED) as the input. An invocation is one tile and four channels.

//#include winograd_common

const FLAG_BIAS: u32 = 1u;
const FLAG_RELU: u32 = 2u;
const FLAG_RESIDUAL: u32 = 4u;
const FLAG_ADD: u32 = 8u;

@group(0) @binding(1) var<storage, read> m: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> enabled: array<f32>;
// Four channels of one cell of `out` and of the conv's input `x` (the residual) at `s`
// (map_start's), as one vec4 where BLOCKED, else from four planes `area` apart.
//#if {{BLOCKED}}
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> x: array<vec4<f32>>;
fn load_out(s: u32, area: u32) -> vec4<f32> { return out[s]; }
fn load_x(s: u32, area: u32) -> vec4<f32> { return x[s]; }
fn store_out(s: u32, area: u32, v: vec4<f32>) { out[s] = v; }
//#else
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<storage, read> x: array<f32>;
fn load_out(s: u32, area: u32) -> vec4<f32> {
    return vec4<f32>(out[s], out[s + area], out[s + 2u * area], out[s + 3u * area]);
}
fn load_x(s: u32, area: u32) -> vec4<f32> {
    return vec4<f32>(x[s], x[s + area], x[s + 2u * area], x[s + 3u * area]);
}
fn store_out(s: u32, area: u32, v: vec4<f32>) {
    out[s] = v.x;
    out[s + area] = v.y;
    out[s + 2u * area] = v.z;
    out[s + 3u * area] = v.w;
}
//#endif

// A^T applied to one line of the products (a column, then a row): N values -> T.
fn at(d: array<vec4<f32>, N>) -> array<vec4<f32>, T> {
    var r: array<vec4<f32>, T>;
//#if {{F4}}
    let s12 = d[1] + d[2];
    let d12 = d[1] - d[2];
    let s34 = d[3] + d[4];
    let d34 = d[3] - d[4];
    r[0] = d[0] + s12 + s34;
    r[1] = d12 + 2.0 * d34;
    r[2] = s12 + 4.0 * s34;
    r[3] = d12 + 8.0 * d34 + d[5];
//#else
    r[0] = d[0] + d[1] + d[2];
    r[1] = d[1] - d[2] - d[3];
//#endif
    return r;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c4n = p.channels / 4u;
    let i = gid.x + gid.y * nwg.x * 64u; // ops::grid_1d
    let runs = p.images * p.tiles; // every image's tiles
    if (i >= runs * c4n) {
        return;
    }
    let c4 = i % c4n;
    let tile = i / c4n; // in the run
    let t = tile % p.tiles; // in its image
    let stride = runs * c4n;

    var d: array<vec4<f32>, E>;
    for (var k = 0u; k < p.products; k++) {
        d[k] = m[k * stride + tile * c4n + c4];
    }
    // A^T m, column by column (T x N), then (A^T m) A, row by row (T x T).
    var u: array<vec4<f32>, T * N>;
    for (var b = 0u; b < N; b++) {
        var line: array<vec4<f32>, N>;
        for (var a = 0u; a < N; a++) {
            line[a] = d[a * N + b];
        }
        let r = at(line);
        for (var a = 0u; a < T; a++) {
            u[a * N + b] = r[a];
        }
    }
    var o: array<vec4<f32>, T * T>;
    for (var a = 0u; a < T; a++) {
        var line: array<vec4<f32>, N>;
        for (var b = 0u; b < N; b++) {
            line[b] = u[a * N + b];
        }
        let r = at(line);
        for (var b = 0u; b < T; b++) {
            o[a * T + b] = r[b];
        }
    }

    let on = enabled[0] != 0.0;
    var b4 = vec4<f32>(0.0);
    if ((p.flags & FLAG_BIAS) != 0u) {
        b4 = bias[c4];
    }
    let area = p.height * p.width;
    let base = map_start(tile, c4, c4n);
    let row0 = (t / p.tiles_w) * T;
    let col0 = (t % p.tiles_w) * T;
    for (var k = 0u; k < p.cells; k++) {
        let r = row0 + k / T;
        let c = col0 + k % T;
        if (r < p.height && c < p.width) {
            var value = select(vec4<f32>(0.0), o[k] + b4, on);
            let s = base + r * p.width + c;
            if ((p.flags & FLAG_ADD) != 0u) {
                value += load_out(s, area);
            }
            if ((p.flags & FLAG_RELU) != 0u) {
                value = max(value, vec4<f32>(0.0));
            }
            if ((p.flags & FLAG_RESIDUAL) != 0u) {
                value += load_x(s, area);
            }
            store_out(s, area, value);
        }
    }
}
