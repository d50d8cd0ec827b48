// The parameters and the weight bindings shared by conv3x3.wgsl, conv3x3_subgroup.wgsl and
// conv3x3_rows.wgsl (pulled in with `//#include conv3x3_common`); each declares its input map
// (binding 1) and output (binding 5), scalar or vec4.

struct Params {
    sets: u32,
    in_channels: u32,
    out_channels: u32,
    height: u32, // of the output
    width: u32,
    // bit 0: residual, bit 1: bias, bit 2: ReLU, bit 3: nearest x2 upsample of the input
    flags: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>; // [K, 3, 3, C_in, C_out/4], upsampling [K, 4, 2, 2, C_in, C_out/4]
@group(0) @binding(3) var<storage, read> enabled: array<f32>;       // [K]
@group(0) @binding(4) var<storage, read> bias: array<vec4<f32>>;    // [C_out/4]
