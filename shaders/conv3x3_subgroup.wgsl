// 3x3 convolution as an implicit GEMM, for adapters where subgroup shuffles are cheap and loads
// are not (lavapipe): C[pixel, out] = sum_k A[pixel, k] B[k, out] with k = (tap, in channel),
// A read straight from the input map (padding as flags bits 4-5 say) and B the weights in [ky, kx, in, out]
// order. Same contract and flags as conv3x3.wgsl; the input channels are a multiple of 4.
// With UPSAMPLE (a conv of the nearest x2 upsampled input) a workgroup takes one output parity
// and the 2x2 taps of ops::conv::subpixel_layout on the input itself: 4 taps instead of 9.
//
// A workgroup is one subgroup of SG lanes and owns ROWS (32) output pixels x 4 * COLS * SG
// output channels; each lane keeps a tile of ROWS pixels x 4 * COLS channels (COLS = 2, or 1 for
// maps with few channels, where wider tiles would leave lanes idle), loads four input channels of
// its share of the pixels per step, and takes the other pixels' values by subgroupShuffle (the
// structure of gemm_subgroup.wgsl). Loops over the tile are unrolled so every index in them is
// a constant; the epilogue's are not, so the tile lives in memory (see gemm_subgroup.wgsl).

const SG: u32 = {{SG}}u;
const ROWS: u32 = {{ROWS}}u;
// Lanes that share one pixel tile: SG, or fewer for maps with fewer vec4 channels than lanes
// (the heads), where the subgroup then works on SG / CG pixel tiles side by side.
const CG: u32 = {{CG}}u;
const GROUPS: u32 = SG / CG;
const PER_LANE: u32 = {{PER_LANE}}u; // ROWS / CG
const COLS: u32 = {{COLS}}u; // vec4 columns per lane: 1 or 2

//#include conv3x3_common
@group(0) @binding(1) var<storage, read> x: array<f32>;         // [C_in, h, w]
@group(0) @binding(5) var<storage, read_write> out: array<f32>; // [K, C_out, H, W]

fn finish(acc: vec4<f32>, o4: u32, pixel: u32, area: u32, k: u32, on: bool) {
    var v = acc;
    if (on && (p.flags & FLAG_BIAS) != 0u) {
        v += bias[o4];
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        v = max(v, vec4<f32>(0.0));
    }
    let obase = (k * p.out_channels + o4 * 4u) * area + pixel;
    for (var e = 0u; e < 4u; e++) {
        var s = v[e];
        if ((p.flags & FLAG_RESIDUAL) != 0u) {
            s += x[(o4 * 4u + e) * area + pixel];
        }
        out[obase + e * area] = s;
    }
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let area = p.height * p.width;
    let c4 = p.out_channels / 4u;
    let up = (p.flags & FLAG_UPSAMPLE) != 0u;
    // The pixels a workgroup walks: the output map, or (UPSAMPLE) the input-sized grid of one
    // output parity. Taps read the input, which has the grid's size in both cases.
    let shift = select(0u, 1u, up);
    let grid_h = p.height >> shift;
    let grid_w = p.width >> shift;
    let grid_area = grid_h * grid_w;
    let taps = select(9u, 4u, up);
    let side = select(3u, 2u, up);
    let parity = select(0u, wg.z % 4u, up);
    let k = select(wg.z, wg.z / 4u, up);
    let py = parity / 2u;
    let px = parity % 2u;
    let oy = select(-1, i32(py) - 1, up);
    let ox = select(-1, i32(px) - 1, up);
    let group = lane / CG;
    let lane_in = lane % CG;
    let pix0 = (wg.y * GROUPS + group) * ROWS;
    let col0 = (wg.x * CG + lane_in) * COLS;
    let cl0 = min(col0, c4 - 1u);
    let cl1 = min(col0 + COLS - 1u, c4 - 1u);
    let on = enabled[k] != 0.0;

    // This lane's share of the tile's pixels, clamped into the grid.
    var my_row: array<i32, PER_LANE>;
    var my_col: array<i32, PER_LANE>;
    //#unroll J {{PER_LANE}}
    {
        let q = min(pix0 + lane_in + $Ju * CG, grid_area - 1u);
        my_row[$J] = i32(q / grid_w);
        my_col[$J] = i32(q % grid_w);
    }
    //#end

    var acc: array<array<vec4<f32>, 2>, ROWS>;
    if (on) {
        let wbase = (select(k, k * 4u + parity, up)) * taps * p.in_channels * c4;
        for (var t = 0u; t < taps; t++) {
            let dy = oy + i32(t / side);
            let dx = ox + i32(t % side);
            var src: array<u32, PER_LANE>;
            var inside: array<bool, PER_LANE>;
            //#unroll J {{PER_LANE}}
            {
                let r = padded_index(my_row[$J] + dy, i32(grid_h));
                let c = padded_index(my_col[$J] + dx, i32(grid_w));
                inside[$J] = r >= 0 && c >= 0;
                src[$J] = select(0u, u32(max(r, 0)) * grid_w + u32(max(c, 0)), inside[$J]);
            }
            //#end
            for (var i = 0u; i < p.in_channels; i += 4u) {
                var mine: array<vec4<f32>, PER_LANE>;
                //#unroll J {{PER_LANE}}
                if (inside[$J]) {
                    let s = src[$J] + i * grid_area;
                    mine[$J] = vec4<f32>(x[s], x[s + grid_area], x[s + 2u * grid_area], x[s + 3u * grid_area]);
                }
                //#end
                let kr = wbase + (t * p.in_channels + i) * c4;
                let b00 = ld_w(kr + cl0);
                let b01 = ld_w(kr + c4 + cl0);
                let b02 = ld_w(kr + 2u * c4 + cl0);
                let b03 = ld_w(kr + 3u * c4 + cl0);
                let b10 = ld_w(kr + cl1);
                let b11 = ld_w(kr + c4 + cl1);
                let b12 = ld_w(kr + 2u * c4 + cl1);
                let b13 = ld_w(kr + 3u * c4 + cl1);
                //#unroll R {{ROWS}}
                {
                    let av = subgroupShuffle(mine[$Ru / CG], group * CG + $Ru % CG);
                    acc[$R][0] += av.x * b00 + av.y * b01 + av.z * b02 + av.w * b03;
                    if (COLS == 2u) {
                        acc[$R][1] += av.x * b10 + av.y * b11 + av.z * b12 + av.w * b13;
                    }
                }
                //#end
            }
        }
    }
    // The epilogue reads the tile at run-time indices, so it lives in memory (see
    // gemm_subgroup.wgsl): a gather without branches on lavapipe, and half the compile of
    // staging it through workgroup memory (0.62 against 1.16 s at 128 -> 64 channels, Zen 5
    // EPYC, Mesa 25); a per-register-row epilogue once took LLVM seconds to compile.
    let rows_here = select(0u, min(ROWS, grid_area - pix0), pix0 < grid_area);
    // Rows and the lane's columns in one loop: the epilogue once in the code.
    for (var i = 0u; i < 2u * rows_here; i++) {
        let j = i % 2u;
        var pixel = pix0 + i / 2u;
        if (up) {
            pixel = ((pixel / grid_w) * 2u + py) * p.width + (pixel % grid_w) * 2u + px;
        }
        if (j < COLS && col0 + j < c4) {
            finish(acc[i / 2u][j], col0 + j, pixel, area, k, on);
        }
    }
}
