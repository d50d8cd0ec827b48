// Winograd's input transform for a 3x3 conv, stride 1, one cell of padding (`p.flags`: 0
// zeros, 1 reflect, 2 replicate, 3 circular, as conv3x3_common.wgsl's bits), over a batch of
// maps x [images, C, H, W] (channel-first, or channel-blocked: BLOCKED): each map is cut into
// tiles of T x T output cells (T = {{T}}: the candidates F(2x2, 3x3) and F(4x4, 3x3)), the
// images' tiles one run; tile t reads its N x N input patch d (N = T + 2, starting one cell up
// and left of the tile) and writes B^T d B, whose element e is row t of the e-th of the
// E = N * N products (ops::winograd): v [E, images * tiles, C / 4] vec4s, four input channels a
// vec4, so that each product's A is [images * tiles, C] row-major. An invocation is one tile
// and four channels; the transform is additions and small constant multiples only.

//#include winograd_common

//#if {{BLOCKED}}
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
//#else
@group(0) @binding(1) var<storage, read> x: array<f32>;
//#endif
@group(0) @binding(2) var<storage, read_write> v: array<vec4<f32>>;

//#include padding_common
// Where padded index `i` of an axis of length `n` reads (the padding mode in `p.flags`), or -1
// for a zero. Cells further out than the one of padding (ragged edge tiles) feed only outputs
// beyond the map: any cell of the map will do there, and a negative one reads a zero.
fn padded(i: i32, n: i32) -> i32 {
    let j = pad_index(i, n, p.flags & 3u);
    return select(-1, min(j, n - 1), j >= 0);
}

// B^T applied to one line of the patch (a column, then a row): d -> B^T d.
fn bt(d: array<vec4<f32>, N>) -> array<vec4<f32>, N> {
    var r: array<vec4<f32>, N>;
//#if {{F4}}
    r[0] = 4.0 * d[0] - 5.0 * d[2] + d[4];
    r[1] = d[3] + d[4] - 4.0 * (d[1] + d[2]);
    r[2] = d[4] - d[3] + 4.0 * (d[1] - d[2]);
    r[3] = d[4] - d[2] + 2.0 * (d[3] - d[1]);
    r[4] = d[4] - d[2] + 2.0 * (d[1] - d[3]);
    r[5] = 4.0 * d[1] - 5.0 * d[3] + d[5];
//#else
    r[0] = d[0] - d[2];
    r[1] = d[1] + d[2];
    r[2] = d[2] - d[1];
    r[3] = d[1] - d[3];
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
    let top = i32((t / p.tiles_w) * T) - 1;
    let left = i32((t % p.tiles_w) * T) - 1;
    let area = p.height * p.width;
    let base = map_start(tile, c4, c4n);

    // The loads and the stores in loops of a run-time trip count (`p.products` = E, see
    // winograd_common.wgsl); the arrays they index at run time live in memory, the transform
    // between them has constant indices.
    var d: array<vec4<f32>, E>;
    for (var k = 0u; k < p.products; k++) {
        let r = padded(top + i32(k / N), i32(p.height));
        let c = padded(left + i32(k % N), i32(p.width));
        var value = vec4<f32>(0.0);
        if (r >= 0 && c >= 0) {
            let s = base + u32(r) * p.width + u32(c);
//#if {{BLOCKED}}
            value = x[s];
//#else
            value = vec4<f32>(x[s], x[s + area], x[s + 2u * area], x[s + 3u * area]);
//#endif
        }
        d[k] = value;
    }
    // B^T d, column by column, then (B^T d) B, row by row.
    var u: array<vec4<f32>, E>;
    for (var b = 0u; b < N; b++) {
        var line: array<vec4<f32>, N>;
        for (var a = 0u; a < N; a++) {
            line[a] = d[a * N + b];
        }
        let r = bt(line);
        for (var a = 0u; a < N; a++) {
            u[a * N + b] = r[a];
        }
    }
    var w: array<vec4<f32>, E>;
    for (var a = 0u; a < N; a++) {
        var line: array<vec4<f32>, N>;
        for (var b = 0u; b < N; b++) {
            line[b] = u[a * N + b];
        }
        let r = bt(line);
        for (var b = 0u; b < N; b++) {
            w[a * N + b] = r[b];
        }
    }
    let stride = runs * c4n;
    for (var k = 0u; k < p.products; k++) {
        v[k * stride + tile * c4n + c4] = w[k];
    }
}
