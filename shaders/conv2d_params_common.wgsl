// The parameters, flags, weights and bias of the conv2d kernels (pulled in with
// `//#include conv2d_params_common`, by conv2d_common.wgsl and by kernels that lay out their maps
// themselves, conv2d_pointwise.wgsl): each declares its input map (binding 1) and output
// (binding 4).

struct Params {
    images: u32,
    in_channels: u32, // a multiple of 4 (the RGB input is padded with a zero channel)
    out_channels: u32, // a multiple of 4 (the weights padded with zero output channels)
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    // FLAG_* bits below
    flags: u32,
    // conv2d_winograd's input patch side (4), a run-time trip count (NIR unrolls constant ones)
    patch_side: u32,
}

// The flag bits, defined here once (ops::conv2d::FLAGS must agree: a test reads these lines).
const FLAG_BIAS: u32 = 1u;
const FLAG_RELU: u32 = 2u;
// out = act(conv + bias + out): the residual already sits in the output buffer (a ResNet
// block's identity or downsample branch), added before the activation
const FLAG_ADD: u32 = 4u;
// acc * scale before the bias: the BatchNorm's scale, for weights kept as the file's f16
// values (PACKED) instead of folded; `bias` holds C_out / 4 scale vec4s after the bias
const FLAG_SCALE: u32 = 8u;

@group(0) @binding(0) var<uniform> p: Params;
// weights: [k, k, C_in, C_out / 4], PACKED four f16s in a vec2<u32>. W_TEXELS: from their texel
// copy (gpu/texels.rs), one texture fetch a load where lavapipe compiles a storage load into a
// branch per lane and component.
//#if {{W_TEXELS}}
//#include texels_common
//#if {{PACKED}}
@group(0) @binding(2) var weights: texture_2d<u32>;
fn weight_bits(i: u32) -> vec2<u32> { return textureLoad(weights, texel_at(i), 0).xy; }
//#else
@group(0) @binding(2) var weights: texture_2d<f32>;
fn weight_f32(i: u32) -> vec4<f32> { return textureLoad(weights, texel_at(i), 0); }
//#endif
//#else
//#if {{PACKED}}
@group(0) @binding(2) var<storage, read> weights: array<vec2<u32>>;
fn weight_bits(i: u32) -> vec2<u32> { return weights[i]; }
//#else
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>;
fn weight_f32(i: u32) -> vec4<f32> { return weights[i]; }
//#endif
//#endif
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;    // [C_out / 4]
// Output channels 4 i .. 4 i + 3 of one weight row. PACKED: two words of f16 pairs, half the
// components of a vec4<f32> (a storage load costs per component and lane on lavapipe).
fn weight4(i: u32) -> vec4<f32> {
//#if {{PACKED}}
    let w = weight_bits(i);
    return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y));
//#else
    return weight_f32(i);
//#endif
}
