// 2-D convolution (any square kernel, stride, zero padding) as an implicit GEMM, for adapters
// where subgroup shuffles are cheap and loads are not (lavapipe): C[pixel, out] = sum_k
// A[pixel, k] B[k, out] with k = (tap, in channel), A read straight from the input image and B
// the weights in [ky, kx, in, out] order. Same contract as conv2d.wgsl.
//
// The structure of conv3x3_subgroup.wgsl: a workgroup is one subgroup of SG lanes and owns
// ROWS output pixels x 4 * COLS * CG output channels; each lane keeps ROWS pixels
// x 4 * COLS channels (a tile the epilogue reads at run-time indices), loads four input channels of its share of the pixels per
// step, and takes the other pixels' values by subgroupShuffle. Maps with fewer vec4 output
// channels than lanes put SG / CG lane groups on side-by-side pixel tiles. The pixels are the
// images' maps one after another, so that a tile may span images: a small map (ResNet's
// layer4, 4 x 4) fills the tile's rows instead of half of them. The finished tile goes to an
// epilogue compiled once, read at run-time indices (see gemm_subgroup.wgsl).

const SG: u32 = {{SG}}u;
const ROWS: u32 = {{ROWS}}u;
const CG: u32 = {{CG}}u; // lanes that share one pixel tile
const GROUPS: u32 = SG / CG;
const PER_LANE: u32 = {{PER_LANE}}u; // ROWS / CG
const COLS: u32 = {{COLS}}u; // vec4 columns per lane: 1 or 2

//#include conv2d_common

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let area = p.out_height * p.out_width;
    let in_area = p.in_height * p.in_width;
    let c4 = p.out_channels / 4u;
    let pixels = p.images * area; // every image's output map, one after another
    let group = lane / CG;
    let lane_in = lane % CG;
    let pix0 = (wg.y * GROUPS + group) * ROWS;
    let col0 = (wg.x * CG + lane_in) * COLS;
    let cl0 = min(col0, c4 - 1u);
    let cl1 = min(col0 + COLS - 1u, c4 - 1u);
    // Where tap (0, 0) of this lane's share of the tile's pixels reads: its image's first input
    // element (floats, or vec4s of four channels) and the tap's row and column (pixels clamped
    // into the last map: the copies past its end are computed and never stored).
    let per_image = select(p.in_channels, p.in_channels / 4u, IN_BLOCKED) * in_area;
    var x0: array<u32, PER_LANE>;
    var top: array<i32, PER_LANE>;
    var left: array<i32, PER_LANE>;
    //#unroll J {{PER_LANE}}
    {
        let f = min(pix0 + lane_in + $Ju * CG, pixels - 1u);
        let q = f % area;
        x0[$J] = (f / area) * per_image;
        top[$J] = i32((q / p.out_width) * p.stride) - i32(p.padding);
        left[$J] = i32((q % p.out_width) * p.stride) - i32(p.padding);
    }
    //#end

    var acc: array<array<vec4<f32>, 2>, ROWS>;
    let taps = p.kernel * p.kernel;
    for (var t = 0u; t < taps; t++) {
        let dy = i32(t / p.kernel);
        let dx = i32(t % p.kernel);
        var src: array<u32, PER_LANE>;
        var inside: array<bool, PER_LANE>;
        //#unroll J {{PER_LANE}}
        {
            let r = top[$J] + dy;
            let c = left[$J] + dx;
            inside[$J] = r >= 0 && c >= 0 && r < i32(p.in_height) && c < i32(p.in_width);
            src[$J] = x0[$J] + u32(max(r, 0)) * p.in_width + u32(max(c, 0));
        }
        //#end
        for (var i = 0u; i < p.in_channels; i += 4u) {
            var mine: array<vec4<f32>, PER_LANE>;
            //#unroll J {{PER_LANE}}
            if (inside[$J]) {
//#if {{IN_BLOCKED}}
                mine[$J] = x[src[$J] + (i / 4u) * in_area];
//#else
                let s = src[$J] + i * in_area;
                mine[$J] = vec4<f32>(x[s], x[s + in_area], x[s + 2u * in_area], x[s + 3u * in_area]);
//#endif
            }
            //#end
            let kr = (t * p.in_channels + i) * c4;
            let b00 = weight4(kr + cl0);
            let b01 = weight4(kr + c4 + cl0);
            let b02 = weight4(kr + 2u * c4 + cl0);
            let b03 = weight4(kr + 3u * c4 + cl0);
            let b10 = weight4(kr + cl1);
            let b11 = weight4(kr + c4 + cl1);
            let b12 = weight4(kr + 2u * c4 + cl1);
            let b13 = weight4(kr + 3u * c4 + cl1);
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
    // The epilogue reads the tile at run-time indices, so it lives in memory (see
    // gemm_subgroup.wgsl): a gather without branches on lavapipe, and no register allocation
    // of the whole tile for LLVM.
    let rows_here = select(0u, min(ROWS, pixels - pix0), pix0 < pixels);
    for (var r = 0u; r < rows_here; r++) {
        let image = (pix0 + r) / area;
        let pixel = (pix0 + r) % area;
        if (col0 < c4) {
            finish(acc[r][0], col0, pixel, image);
        }
        if (COLS == 2u && col0 + 1u < c4) {
            finish(acc[r][1], col0 + 1u, pixel, image);
        }
    }
}
