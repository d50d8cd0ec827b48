// The parameters and the weight bindings shared by conv3x3.wgsl, conv3x3_subgroup.wgsl and
// conv3x3_rows.wgsl (pulled in with `//#include conv3x3_common`); each declares its input map
// (binding 1) and output (binding 5), scalar or vec4.

struct Params {
    sets: u32,
    in_channels: u32,
    out_channels: u32,
    height: u32, // of the output
    width: u32,
    // FLAG_* bits below; bits PADDING_SHIFT.. the padding mode (0 zeros, 1 reflect,
    // 2 replicate, 3 circular)
    flags: u32,
    _pad0: u32,
    _pad1: u32,
}

// The flag bits, defined here once (ops::conv::FLAGS must agree: a test reads these lines).
const FLAG_RESIDUAL: u32 = 1u;
const FLAG_BIAS: u32 = 2u;
const FLAG_RELU: u32 = 4u;
const FLAG_UPSAMPLE: u32 = 8u;
const PADDING_SHIFT: u32 = 4u;

@group(0) @binding(0) var<uniform> p: Params;
// weights: [K, 3, 3, C_in, C_out/4], upsampling [K, 4, 2, 2, C_in, C_out/4]; W_TEXELS: from their
// texel copy (gpu/texels.rs), one texture fetch a load where lavapipe compiles a storage load
// into a branch per lane and component.
//#if {{W_TEXELS}}
//#include texels_common
@group(0) @binding(2) var weights: texture_2d<f32>;
fn ld_w(i: u32) -> vec4<f32> { return textureLoad(weights, texel_at(i), 0); }
//#else
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>;
fn ld_w(i: u32) -> vec4<f32> { return weights[i]; }
//#endif
@group(0) @binding(3) var<storage, read> enabled: array<f32>;       // [K]
@group(0) @binding(4) var<storage, read> bias: array<vec4<f32>>;    // [C_out/4]

//#include padding_common
// Where padded index `i` of an axis reads under this conv's padding mode (flag bits
// PADDING_SHIFT..), or -1 for a zero.
fn padded_index(i: i32, n: i32) -> i32 {
    return pad_index(i, n, (p.flags >> PADDING_SHIFT) & 3u);
}
