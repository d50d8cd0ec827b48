// The parameters, bindings, GELU and epilogue shared by gemm.wgsl and gemm_subgroup.wgsl
// (pulled in with `//#include gemm_common`). A, C are f32; B (the weights) is {{W}}.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    // FLAG_* bits below
    flags: u32,
    // C's row stride and first column, in vec4s: a product may fill a column range of a wider
    // matrix (the k, v part of qkv).
    c_stride4: u32,
    c_offset4: u32,
    _pad0: u32,
    _pad1: u32,
}

// The flag bits, defined here once (ops::gemm::FLAGS must agree: a test reads these lines).
const FLAG_BIAS: u32 = 1u;
const FLAG_GELU: u32 = 2u;
// C += result: the residual of a pre-norm block
const FLAG_ACCUMULATE: u32 = 4u;
const FLAG_RELU: u32 = 8u;
const FLAG_SIGMOID: u32 = 16u;
// C holds a partial product of this output, added before the activation
const FLAG_ACCUMULATE_FIRST: u32 = 32u;
// the bias is per row of C (a 1x1 conv's output channel), not per column
const FLAG_ROW_BIAS: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
// B_TEXELS: B (a weight matrix, static) from its texel copy (gpu/texels.rs), read with one
// texture fetch where lavapipe compiles a storage load into a branch per lane and component.
//#if {{B_TEXELS}}
//#include texels_common
@group(0) @binding(2) var b: texture_2d<{{W}}>;
fn ld_b(i: u32) -> vec4<{{W}}> { return textureLoad(b, texel_at(i), 0); }
//#else
@group(0) @binding(2) var<storage, read> b: array<vec4<{{W}}>>;
fn ld_b(i: u32) -> vec4<{{W}}> { return b[i]; }
//#endif
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> c: array<vec4<f32>>;

// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7): WGSL has no erf builtin.
fn erf_approx(x: vec4<f32>) -> vec4<f32> {
    let s = sign(x);
    let ax = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * ax);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return s * (1.0 - poly * exp(-ax * ax));
}

// The bias of output vec4 column `col`, or zero: loaded once per column by the kernels, not once
// per output (every load is a per-lane loop on lavapipe).
fn bias_of(col: u32) -> vec4<f32> {
    if ((p.flags & (FLAG_BIAS | FLAG_ROW_BIAS)) == FLAG_BIAS) {
        return bias[col];
    }
    return vec4<f32>(0.0);
}

// The fused epilogue for output vec4 `idx` of C, with its column's `bias_of`: bias, a partial
// product already in C, activation, residual.
fn epilogue(v_in: vec4<f32>, b: vec4<f32>, idx: u32) -> vec4<f32> {
    var v = v_in + b;
    if ((p.flags & FLAG_ROW_BIAS) != 0u) {
        let row = idx / p.c_stride4;
        v += vec4<f32>(bias[row / 4u][row % 4u]);
    }
    if ((p.flags & FLAG_ACCUMULATE_FIRST) != 0u) {
        v += c[idx];
    }
    if ((p.flags & FLAG_GELU) != 0u) {
        v = 0.5 * v * (1.0 + erf_approx(v * 0.70710678118654752));
    }
    if ((p.flags & FLAG_RELU) != 0u) {
        v = max(v, vec4<f32>(0.0));
    }
    if ((p.flags & FLAG_SIGMOID) != 0u) {
        v = 1.0 / (1.0 + exp(-v));
    }
    if ((p.flags & FLAG_ACCUMULATE) != 0u) {
        v += c[idx];
    }
    return v;
}
