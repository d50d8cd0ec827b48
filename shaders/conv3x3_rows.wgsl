// 3x3 convolution as a direct stencil over strips of a row, for adapters where loads are
// expensive (lavapipe) and the map has few output channels for its size (the decoder's last
// stages and the heads), where the implicit GEMM of conv3x3_subgroup.wgsl loads each input
// value once per tap. Same contract, weights layout and flags as conv3x3.wgsl, residual aside.
//
// A lane owns a strip of 4 * STRIPS consecutive cells of one row of the input-sized grid and OCB
// output channels, in vec4 accumulators that run along the strip. Per input channel it loads the
// strip's 3-row neighbourhood as aligned vec4s (STRIPS + 2 per row), builds the column-shifted
// vectors with swizzles, and then every tap is one vec4 FMA per output channel and vec4 of the
// strip: each loaded value serves all nine taps. Weights are the same in every lane of a
// workgroup.
// With UPSAMPLE the grid is the input map and a lane produces the 2 x 8 output cells above its
// strip: one accumulator set per output parity, the 2x2 taps of ops::conv::subpixel_layout.
// Needs the grid's width to be a multiple of 4 * STRIPS.

const SG: u32 = {{SG}}u;
const OCB: u32 = {{OCB}}u; // output channels per lane, a multiple of 4
const OC4: u32 = {{OC4}}u; // OCB / 4
const UP: bool = {{UP}};
const STRIPS: u32 = {{STRIPS}}u; // vec4s of the row per lane
// The subgroup's lanes hold consecutive strips of one row (the row's strips a multiple of SG):
// each lane's neighbouring vec4s come from the lanes beside it by subgroupShuffle.
const HALO: bool = {{HALO}};
// One accumulator set per output parity (only the first is used without UPSAMPLE).
const PAR: u32 = 4u;
// The weights one input channel needs, NW = taps x OC4 vec4s, are loaded spread over the
// lanes (WPL each) and taken from each other by subgroupShuffle: loads are per-lane loops on
// lavapipe even where every lane reads the same address.
const NW: u32 = {{NW}}u;
const WPL: u32 = {{WPL}}u;

//#include conv3x3_common
// Flag bit 0 (residual) is not taken here.
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;         // [C_in, h, w / 4]
@group(0) @binding(5) var<storage, read_write> out: array<vec4<f32>>; // [K, C_out, H, W / 4]

fn finish(v_in: vec4<f32>, o: u32) -> vec4<f32> {
    var v = v_in;
    if ((p.flags & FLAG_BIAS) != 0u) {
        v += vec4<f32>(bias[o / 4u][o % 4u]);
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        v = max(v, vec4<f32>(0.0));
    }
    return v;
}

// The taps of one input channel for output channels 4 o .. 4 o + 3 (and parity `par` where
// upsampled): functions called with constant arguments, which NIR inlines back, so that main
// stays short for naga (its WGSL front end is quadratic in a function's expressions).
//#if {{UP}}
// Parity (py, px), tap (ty, tx) reads row py + ty, shift px + tx of s.
fn parity_taps(acc: ptr<function, array<array<array<vec4<f32>, STRIPS>, OCB>, PAR>>,
               s: ptr<function, array<vec4<f32>, 9 * STRIPS>>,
               wl: ptr<function, array<vec4<f32>, {{WPL_MAX}}>>, par: u32, o: u32) {
    var wv: array<vec4<f32>, 4>;
    //#unroll T 4
    wv[$T] = subgroupShuffle((*wl)[((par * 4u + $Tu) * OC4 + o) / SG], ((par * 4u + $Tu) * OC4 + o) % SG);
    //#end
    //#unroll Q {{STRIPS}}
    //#unroll E 4
    {
        var a = (*acc)[par][o * 4u + $Eu][$Q];
        //#unroll T 4
        a += (*s)[((par / 2u + $Tu / 2u) * 3u + (par % 2u + $Tu % 2u)) * STRIPS + $Qu] * wv[$T][$E];
        //#end
        (*acc)[par][o * 4u + $Eu][$Q] = a;
    }
    //#end
    //#end
}
//#else
fn plain_taps(acc: ptr<function, array<array<array<vec4<f32>, STRIPS>, OCB>, PAR>>,
              s: ptr<function, array<vec4<f32>, 9 * STRIPS>>,
              wl: ptr<function, array<vec4<f32>, {{WPL_MAX}}>>, o: u32) {
    var wv: array<vec4<f32>, 9>;
    //#unroll T 9
    wv[$T] = subgroupShuffle((*wl)[($Tu * OC4 + o) / SG], ($Tu * OC4 + o) % SG);
    //#end
    //#unroll Q {{STRIPS}}
    //#unroll E 4
    {
        var a = (*acc)[0][o * 4u + $Eu][$Q];
        //#unroll T 9
        a += (*s)[$Tu * STRIPS + $Qu] * wv[$T][$E];
        //#end
        (*acc)[0][o * 4u + $Eu][$Q] = a;
    }
    //#end
    //#end
}
//#endif

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let shift = select(0u, 1u, UP);
    let grid_h = p.height >> shift;
    let grid_w4 = (p.width >> shift) / 4u;
    let blocks_w = grid_w4 / STRIPS;
    let strips = grid_h * blocks_w;
    let strip_raw = wg.x * SG + lane;
    let strip = min(strip_raw, strips - 1u);
    let r = strip / blocks_w;
    let cb = (strip % blocks_w) * STRIPS; // first vec4 column of the lane's strip
    let o0 = wg.y * OCB;
    let k = wg.z;
    let c4 = p.out_channels / 4u;
    let taps = select(9u, 16u, UP); // per weight set: 9, or 4 parities x 4
    let on = enabled[k] != 0.0;

    var acc: array<array<array<vec4<f32>, STRIPS>, OCB>, PAR>;
    if (on) {
        for (var i = 0u; i < p.in_channels; i++) {
            // s[(3 * row + shift) * STRIPS + q]: vec4 q of the strip moved by (row - 1, shift - 1),
            // zero outside the map.
            var s: array<vec4<f32>, 9 * STRIPS>;
            // A row above or below the map is loaded from the nearest one and zeroed: a branch
            // around these loads took LLVM ~40 % more time (Zen 5 EPYC, Mesa 25) for no speed.
            //#unroll Y 3
            {
                let rr = i32(r) + $Y - 1;
                let inside = rr >= 0 && rr < i32(grid_h);
                let base = (i * grid_h + u32(clamp(rr, 0, i32(grid_h) - 1))) * grid_w4 + cb;
                // raw[j]: vec4 column cb - 1 + j of the row.
                var raw: array<vec4<f32>, STRIPS + 2u>;
                //#unroll Q {{STRIPS}}
                raw[$Q + 1] = x[base + $Qu];
                //#end
                if (HALO) {
                    // The neighbours' vec4s from the lanes beside (one row across the
                    // workgroup): two loads of the subgroup's edge lanes, not two per lane.
                    let left = subgroupShuffle(raw[STRIPS], max(lane, 1u) - 1u);
                    let right = subgroupShuffle(raw[1], min(lane + 1u, SG - 1u));
                    raw[0] = select(left, vec4<f32>(0.0), lane == 0u);
                    raw[STRIPS + 1u] = select(right, vec4<f32>(0.0), lane == SG - 1u);
                }
                if ((!HALO || lane == 0u) && cb > 0u) {
                    raw[0] = x[base - 1u];
                }
                if ((!HALO || lane == SG - 1u) && cb + STRIPS < grid_w4) {
                    raw[STRIPS + 1u] = x[base + STRIPS];
                }
                //#unroll Q {{STRIPS}}
                {
                    let prev = select(vec4<f32>(0.0), raw[$Q], inside);
                    let cur = select(vec4<f32>(0.0), raw[$Q + 1], inside);
                    let next = select(vec4<f32>(0.0), raw[$Q + 2], inside);
                    s[($Y * 3 + 0) * {{STRIPS}} + $Q] = vec4<f32>(prev.w, cur.xyz);
                    s[($Y * 3 + 1) * {{STRIPS}} + $Q] = cur;
                    s[($Y * 3 + 2) * {{STRIPS}} + $Q] = vec4<f32>(cur.yzw, next.x);
                }
                //#end
            }
            //#end
            // This lane's share of the channel's weights: entry n = tap * OC4 + o4.
            var wl: array<vec4<f32>, {{WPL_MAX}}>; // sized for either branch below
            //#unroll J {{WPL}}
            {
                let n = min($Ju * SG + lane, NW - 1u);
                // (clamped: the last block of channels may be partly past the end)
                wl[$J] = ld_w(((k * taps + n / OC4) * p.in_channels + i) * c4 + min(o0 / 4u + n % OC4, c4 - 1u));
            }
            //#end
            // Each accumulator takes all of the channel's taps in one chain, read and written
            // once: the epilogue indexes the accumulators at run time, so they live in memory.
            // (A text-level branch: naga parses only the taps this pipeline runs.)
//#if {{UP}}
                //#unroll P 4
                //#unroll O {{OC4}}
                parity_taps(&acc, &s, &wl, $Pu, $Ou);
                //#end
                //#end
//#else
                //#unroll O {{OC4}}
                plain_taps(&acc, &s, &wl, $Ou);
                //#end
//#endif
        }
    }
    if (strip_raw >= strips) {
        return;
    }
    // To an epilogue compiled once, in loops with run-time trip counts that index the
    // accumulators, which then live in memory (see gemm_subgroup.wgsl: a gather without branches
    // on lavapipe, where the workgroup memory they went through before is a branch per lane).
    let out_w4 = p.width / 4u;
    let oc_here = select(0u, min(OCB, p.out_channels - o0), o0 < p.out_channels);
    for (var oo = 0u; oo < oc_here; oo++) {
        let o = o0 + oo;
        let plane = (k * p.out_channels + o) * p.height;
        for (var q = 0u; q < STRIPS; q++) {
            if (UP) {
                for (var y = 0u; y < 2u; y++) {
                    let v0 = acc[2u * y][oo][q];
                    let v1 = acc[2u * y + 1u][oo][q];
                    let a0 = select(vec4<f32>(0.0), finish(v0, o), on);
                    let a1 = select(vec4<f32>(0.0), finish(v1, o), on);
                    let row = (plane + 2u * r + y) * out_w4 + 2u * (cb + q);
                    out[row] = vec4<f32>(a0.x, a1.x, a0.y, a1.y);
                    out[row + 1u] = vec4<f32>(a0.z, a1.z, a0.w, a1.w);
                }
            } else {
                let v = acc[0][oo][q];
                out[(plane + r) * out_w4 + cb + q] = select(vec4<f32>(0.0), finish(v, o), on);
            }
        }
    }
}
