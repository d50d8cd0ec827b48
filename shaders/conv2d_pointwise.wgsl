// A 1x1 stride-1 conv over channel-first maps (FAX's BEV maps) as row strips, for adapters where
// loads are expensive (lavapipe): out[o, pixels] = sum_i W[i, o] x[i, pixels]. Same contract,
// parameters, flags and weights layout as conv2d.wgsl, channel-first maps only, the images'
// areas multiples of 4.
//
// A lane owns four consecutive pixels of one image (one vec4 of a channel's plane) and OCB = 4 *
// OC4 output channels, in vec4 accumulators along the pixels. Per input channel it loads its
// vec4 of the input plane once; the channel's OC4 weight vec4s are loaded spread over the lanes
// (one each) and taken from each other by subgroupShuffle, so every loaded input value serves
// OCB multiply-adds. Where the input was one (pixel, four channels) gather per step, as in the
// implicit GEMM of conv2d_subgroup.wgsl, channel-first maps cost four scalar loads a vec4.

const SG: u32 = {{SG}}u;
const OC4: u32 = {{OC4}}u; // output vec4s per lane, at most SG
const OCB: u32 = 4u * OC4;

//#include conv2d_params_common
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>; // [images, C_in, area / 4]
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>; // [images, C_out, area / 4]

// The taps of one input channel for output channels 4 o .. 4 o + 3: called with constant
// arguments, which NIR inlines back (naga's front end is quadratic in a function's length).
fn taps(acc: ptr<function, array<vec4<f32>, OCB>>, xv: vec4<f32>, wl: vec4<f32>, o: u32) {
    let w = subgroupShuffle(wl, o);
    (*acc)[o * 4u] += xv * w.x;
    (*acc)[o * 4u + 1u] += xv * w.y;
    (*acc)[o * 4u + 2u] += xv * w.z;
    (*acc)[o * 4u + 3u] += xv * w.w;
}

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let area4 = p.out_height * p.out_width / 4u;
    let strips = p.images * area4;
    let strip_raw = wg.x * SG + lane;
    let strip = min(strip_raw, strips - 1u);
    let image = strip / area4;
    let q = strip % area4;
    let c4 = p.out_channels / 4u;
    let o0 = wg.y * OCB;
    // This lane's weight vec4 of each input channel (clamped: the last block of channels may
    // be partly past the end; lanes past OC4 load a copy).
    let wcol = min(o0 / 4u + lane % OC4, c4 - 1u);
    let x0 = image * p.in_channels * area4 + q;
    var acc: array<vec4<f32>, OCB>;
    for (var i = 0u; i < p.in_channels; i++) {
        let xv = x[x0 + i * area4];
        let wl = weight4(i * c4 + wcol);
        //#unroll O {{OC4}}
        taps(&acc, xv, wl, $Ou);
        //#end
    }
    if (strip_raw >= strips) {
        return;
    }
    // The epilogue in a loop of run-time trip count, indexing the accumulators (which then live
    // in memory: see gemm_subgroup.wgsl).
    let oc_here = select(0u, min(OCB, p.out_channels - o0), o0 < p.out_channels);
    for (var oo = 0u; oo < oc_here; oo++) {
        let o = o0 + oo;
        var v = acc[oo];
        if ((p.flags & FLAG_SCALE) != 0u) {
            v *= bias[c4 + o / 4u][o % 4u];
        }
        if ((p.flags & FLAG_BIAS) != 0u) {
            v += vec4<f32>(bias[o / 4u][o % 4u]);
        }
        let at = (image * p.out_channels + o) * area4 + q;
        if ((p.flags & FLAG_ADD) != 0u) {
            v += out[at];
        }
        if ((p.flags & FLAG_RELU) != 0u) {
            v = max(v, vec4<f32>(0.0));
        }
        out[at] = v;
    }
}
