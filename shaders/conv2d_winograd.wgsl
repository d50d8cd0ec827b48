// 3x3 convolution, stride 1, zero padding 1, by Winograd's F(2x2, 3x3): each 2x2 output tile
// is A^T [ (G g G^T) . (B^T d B) ] A over the tile's 4x4 input patch d, so that a tile costs 16
// products per input channel where the direct sum costs 36. Same contract as conv2d.wgsl for
// that shape (bias, residual in `out`, ReLU; either layout).
//
// The structure of conv2d_subgroup.wgsl: a workgroup is one subgroup of SG lanes and owns TILES
// output tiles x 4 * CG output channels (SG / CG lane groups on side-by-side tiles where the
// map has fewer vec4 channels than lanes); the images' tiles are one run, so that a workgroup
// may span images: a map of a few tiles (ResNet's layer4, 4 x 4: four) fills its TILES.
// Per step of four input channels each lane transforms the input patches of its share of the
// tiles (B^T d B, adds only) and the 3x3 weights of its four output channels (G g G^T); the
// other lanes take the patches by
// subgroupShuffle, a register move on lavapipe, where every storage load is a per-lane loop:
// loads, not multiplies, decide there, and a patch is 16 loads for 4 pixels where the direct
// kernel reads 9 per pixel. The finished tiles go to an epilogue compiled once, read at
// run-time indices.

const SG: u32 = {{SG}}u;
const TILES: u32 = {{TILES}}u; // tiles per lane group
const CG: u32 = {{CG}}u; // lanes that share one set of tiles
const GROUPS: u32 = SG / CG;
const PER_LANE: u32 = {{PER_LANE}}u; // ceil(TILES / CG): patches each lane transforms

//#include conv2d_common


// Four input channels at (r, c) of the image at x0, zero outside the map.
fn pixel(x0: u32, r: i32, c: i32, i: u32, in_area: u32) -> vec4<f32> {
    if (r < 0 || c < 0 || r >= i32(p.in_height) || c >= i32(p.in_width)) {
        return vec4<f32>(0.0);
    }
    let s = x0 + u32(r) * p.in_width + u32(c);
//#if {{IN_BLOCKED}}
    return x[s + (i / 4u) * in_area];
//#else
    let t = s + i * in_area;
    return vec4<f32>(x[t], x[t + in_area], x[t + 2u * in_area], x[t + 3u * in_area]);
//#endif
}

// Tile r's 16 element-wise products take this channel step: the transformed patch from the
// lane that made it, times the transformed weights of the four input channels. A function
// called with a constant r (NIR inlines it back) so that main stays short for naga, whose
// WGSL front end is quadratic in a function's expressions (main unrolled all 16 tiles: 70 ms).
fn products(acc: ptr<function, array<array<vec4<f32>, TILES>, 16>>,
            mine: ptr<function, array<array<vec4<f32>, 16>, PER_LANE>>,
            u: ptr<function, array<array<vec4<f32>, 16>, 4>>, r: u32, group: u32) {
    //#unroll E 16
    {
        let v = subgroupShuffle((*mine)[r / CG][$E], group * CG + r % CG);
        (*acc)[$E][r] += v.x * (*u)[0][$E] + v.y * (*u)[1][$E] + v.z * (*u)[2][$E] + v.w * (*u)[3][$E];
    }
    //#end
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let area = p.out_height * p.out_width;
    let in_area = p.in_height * p.in_width;
    let c4 = p.out_channels / 4u;
    let tiles_w = (p.out_width + 1u) / 2u;
    let n_tiles = tiles_w * ((p.out_height + 1u) / 2u); // an image's
    let all_tiles = p.images * n_tiles;
    let group = lane / CG;
    let lane_in = lane % CG;
    let tile0 = (wg.y * GROUPS + group) * TILES;
    let col = wg.x * CG + lane_in;
    let cl = min(col, c4 - 1u);
    let per_image = select(p.in_channels, p.in_channels / 4u, IN_BLOCKED) * in_area;

    // The image and top-left input cell of the patches this lane transforms (tiles clamped into
    // the last map: the copies past its end are computed and never stored).
    var x0: array<u32, PER_LANE>;
    var top: array<i32, PER_LANE>;
    var left: array<i32, PER_LANE>;
    //#unroll J {{PER_LANE}}
    {
        let f = min(tile0 + min(lane_in + $Ju * CG, TILES - 1u), all_tiles - 1u);
        let t = f % n_tiles;
        x0[$J] = (f / n_tiles) * per_image;
        top[$J] = i32((t / tiles_w) * 2u) - 1;
        left[$J] = i32((t % tiles_w) * 2u) - 1;
    }
    //#end

    var acc: array<array<vec4<f32>, TILES>, 16>;
    for (var i = 0u; i < p.in_channels; i += 4u) {
        // B^T d B of this lane's patches: v[a * 4 + b], four input channels in each vec4.
        var mine: array<array<vec4<f32>, 16>, PER_LANE>;
        //#unroll J {{PER_LANE}}
        {
            // The patch's loads in a rolled loop (a run-time trip count: NIR unrolls constant
            // ones): unrolled, their per-lane branches took LLVM half of the kernel's compile
            // (3.4 -> 1.7 s channel-blocked, 5.4 -> 2.3 s channel-first, and 10-20 % faster;
            // Zen 5 EPYC, Mesa 25, `compile_time`).
            var d: array<vec4<f32>, 16>;
            for (var a = 0u; a < p.patch_side; a++) {
                for (var b = 0u; b < p.patch_side; b++) {
                    d[a * 4u + b] = pixel(x0[$J], top[$J] + i32(a), left[$J] + i32(b), i, in_area);
                }
            }
            var t: array<vec4<f32>, 16>;
            //#unroll B 4
            t[$B] = d[$B] - d[8 + $B];
            t[4 + $B] = d[4 + $B] + d[8 + $B];
            t[8 + $B] = d[8 + $B] - d[4 + $B];
            t[12 + $B] = d[4 + $B] - d[12 + $B];
            //#end
            //#unroll A 4
            mine[$J][$A * 4] = t[$A * 4] - t[$A * 4 + 2];
            mine[$J][$A * 4 + 1] = t[$A * 4 + 1] + t[$A * 4 + 2];
            mine[$J][$A * 4 + 2] = t[$A * 4 + 2] - t[$A * 4 + 1];
            mine[$J][$A * 4 + 3] = t[$A * 4 + 1] - t[$A * 4 + 3];
            //#end
        }
        //#end
        // G g G^T of this lane's four output channels, for each of the four input channels.
        var u: array<array<vec4<f32>, 16>, 4>;
        //#unroll C 4
        {
            let kr = (i + $Cu) * c4 + cl;
            let kstep = p.in_channels * c4; // from one tap to the next
            var g: array<vec4<f32>, 9>;
            //#unroll T 9
            g[$T] = weight4(kr + $Tu * kstep);
            //#end
            var s: array<vec4<f32>, 12>;
            //#unroll B 3
            s[$B] = g[$B];
            s[3 + $B] = 0.5 * (g[$B] + g[3 + $B] + g[6 + $B]);
            s[6 + $B] = 0.5 * (g[$B] - g[3 + $B] + g[6 + $B]);
            s[9 + $B] = g[6 + $B];
            //#end
            //#unroll A 4
            u[$C][$A * 4] = s[$A * 3];
            u[$C][$A * 4 + 1] = 0.5 * (s[$A * 3] + s[$A * 3 + 1] + s[$A * 3 + 2]);
            u[$C][$A * 4 + 2] = 0.5 * (s[$A * 3] - s[$A * 3 + 1] + s[$A * 3 + 2]);
            u[$C][$A * 4 + 3] = s[$A * 3 + 2];
            //#end
        }
        //#end
        //#unroll R {{TILES}}
        products(&acc, &mine, &u, $Ru, group);
        //#end
    }
    if (col >= c4) {
        return;
    }
    // A^T m A per tile, in a loop with a run-time trip count: the products are then read at
    // run-time indices and live in memory (see gemm_subgroup.wgsl). Measured on lavapipe (Zen 5
    // EPYC, Mesa 25, `compile_time`): the compile 13.8 -> 6.0 s at 16 tiles, the run within
    // 0-4 % of the tile staged through workgroup memory.
    let tiles_here = select(0u, min(TILES, all_tiles - tile0), tile0 < all_tiles);
    for (var rr = 0u; rr < tiles_here; rr++) {
        var q: array<vec4<f32>, 8>;
        for (var b = 0u; b < 4u; b++) {
            q[b] = acc[b][rr] + acc[4u + b][rr] + acc[8u + b][rr];
            q[4u + b] = acc[4u + b][rr] - acc[8u + b][rr] - acc[12u + b][rr];
        }
        var o: array<vec4<f32>, 4>;
        o[0] = q[0] + q[1] + q[2];
        o[1] = q[1] - q[2] - q[3];
        o[2] = q[4] + q[5] + q[6];
        o[3] = q[5] - q[6] - q[7];
        let f = tile0 + rr;
        let t = f % n_tiles;
        for (var k = 0u; k < 4u; k++) {
            let r = (t / tiles_w) * 2u + k / 2u;
            let c = (t % tiles_w) * 2u + k % 2u;
            if (r < p.out_height && c < p.out_width) {
                finish(o[k], col, r * p.out_width + c, f / n_tiles);
            }
        }
    }
}
