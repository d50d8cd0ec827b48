//! Linear layers as a register-tiled GEMM with a fused epilogue (`shaders/gemm.wgsl`).

use super::kernels::{choose, choose_measured_kernel, subgroup_size, Candidate, WeightStorage};
use super::texels::static_texels;
use crate::error::Result;
use std::sync::Arc;

use crate::gpu::{Binding, Defines, GpuContext, ShaderSource, Step, Tensor, TexelFormat, Texels};

/// The activation applied after the bias.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Activation {
    #[default]
    None,
    /// Exact GELU, with the error function.
    Gelu,
    Relu,
    Sigmoid,
}

impl Activation {
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Gelu => gelu_ref(x),
            Activation::Relu => x.max(0.0),
            Activation::Sigmoid => (1.0 / (1.0 + (-(x as f64)).exp())) as f32,
        }
    }
}

/// The flag bits of `shaders/gemm_common.wgsl`, under its names (a unit test holds this table
/// to the shader's `const` lines).
pub const FLAGS: [(&str, u32); 7] = [
    ("FLAG_BIAS", 1),
    ("FLAG_GELU", 2),
    ("FLAG_ACCUMULATE", 4),
    ("FLAG_RELU", 8),
    ("FLAG_SIGMOID", 16),
    ("FLAG_ACCUMULATE_FIRST", 32),
    ("FLAG_ROW_BIAS", 64),
];

/// What happens to `A B` before it is stored.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Epilogue {
    pub bias: bool,
    pub activation: Activation,
    /// `C += result`: the residual of a pre-norm block, fused into the projection.
    pub accumulate: bool,
    /// `C = activation(A B + bias + C)`: C holds a partial product of the same output (the
    /// FusionModule's conv, whose input maps come in two buffers).
    pub accumulate_first: bool,
    /// The bias is per row of C, not per column: C [out, area] is a 1x1 conv's channel-first
    /// output, `bias` `[m]` (a multiple of 4 long).
    pub row_bias: bool,
}

impl Epilogue {
    pub const NONE: Epilogue = Epilogue {
        bias: false,
        activation: Activation::None,
        accumulate: false,
        accumulate_first: false,
        row_bias: false,
    };

    fn flags(self) -> u32 {
        let t = super::FlagTable(&FLAGS);
        t.bit(self.bias, "FLAG_BIAS")
            | t.bit(self.activation == Activation::Gelu, "FLAG_GELU")
            | t.bit(self.accumulate, "FLAG_ACCUMULATE")
            | t.bit(self.activation == Activation::Relu, "FLAG_RELU")
            | t.bit(self.activation == Activation::Sigmoid, "FLAG_SIGMOID")
            | t.bit(self.accumulate_first, "FLAG_ACCUMULATE_FIRST")
            | t.bit(self.row_bias, "FLAG_ROW_BIAS")
    }
}

/// A weight matrix on the GPU, stored [K, N] (input-major, the transpose of PyTorch's (out, in))
/// so that a vec4 load reads four output columns. f16 storage is used as is where the adapter
/// has SHADER_F16; the kernel accumulates in f32 either way.
pub struct GemmWeight {
    pub buffer: wgpu::Buffer,
    pub k: usize,
    pub n: usize,
    pub f16: bool,
    /// Matrices of [K, N] one after another (1 but for [`GemmWeight::batched`]).
    pub batch: usize,
    /// B as a tensor where it is static (a weight matrix): its texel copy, which the `_texels`
    /// kernels read, is made at their first build and kept with it (`Tensor::texel_copy`);
    /// `None` for maps a frame writes ([`GemmWeight::maps`]).
    static_b: Option<Tensor>,
}

impl GemmWeight {
    /// Upload a PyTorch-layout (out = n, in = k) matrix of f32 values, keeping f32.
    pub fn from_torch_f32(ctx: &GpuContext, label: &str, w: &[f32], n: usize, k: usize) -> Self {
        Self::f32_kn(ctx, label, &transpose_host(w, n, k), k, n)
    }

    /// Upload a PyTorch-layout matrix given as f16 bits: stored as f16 when the adapter can read
    /// it, widened to f32 otherwise.
    pub fn from_torch_f16(ctx: &GpuContext, label: &str, w: &[u16], n: usize, k: usize) -> Self {
        Self::f16_kn(ctx, label, &transpose_host(w, n, k), k, n)
    }

    /// Upload a linear layer's (out, in) weight as the kernel chosen for its products reads
    /// it fastest (`candidates`: f16 kept for the packed subgroup GEMM, f32 for the other
    /// subgroup GEMM, else the file's dtype).
    pub fn from_matrix(ctx: &GpuContext, label: &str, m: &crate::tensor::Matrix) -> Self {
        // A layer's products have many rows (the GEMV's few-row case takes [K, N] weights).
        const MANY_ROWS: usize = 1 << 16;
        let f16 = matches!(m.data, crate::tensor::TensorData::F16(_));
        let kernel = choose(
            ctx,
            &candidates(ctx, (MANY_ROWS, m.in_dim, m.out_dim), (f16, true), false),
        );
        match (&m.data, kernel.weights) {
            (
                crate::tensor::TensorData::F16(bits),
                WeightStorage::AsStored | WeightStorage::PackedF16,
            ) => Self::from_torch_f16(ctx, label, bits, m.out_dim, m.in_dim),
            _ => Self::from_torch_f32(ctx, label, &m.to_f32(), m.out_dim, m.in_dim),
        }
    }

    /// Upload a matrix already in [K, N] order (a transposed-conv weight reshaped to
    /// (in, out * kh * kw) is one), f16 bits as [`GemmWeight::from_torch_f16`] keeps them, any
    /// other dtype widened to f32.
    pub fn from_kn(
        ctx: &GpuContext,
        label: &str,
        data: &crate::tensor::TensorData,
        k: usize,
        n: usize,
    ) -> Self {
        match data {
            crate::tensor::TensorData::F16(bits) => Self::f16_kn(ctx, label, bits, k, n),
            other => Self::f32_kn(ctx, label, &other.to_f32(), k, n),
        }
    }

    /// The first `k` rows of a stack of f32 maps [rows, n] as B: a 1x1 convolution over
    /// channel-first maps is `C [out, area] = A [out, k] B [k, area]`.
    pub fn maps(buffer: &wgpu::Buffer, k: usize, n: usize) -> Self {
        GemmWeight {
            buffer: buffer.clone(),
            k,
            n,
            f16: false,
            batch: 1,
            static_b: None,
        }
    }

    /// `batch` matrices [K, N] of f32 one after another in `buffer`, written per frame (Winograd's
    /// transformed weights where a frame writes the conv's weights).
    pub fn batched_maps(buffer: &wgpu::Buffer, batch: usize, k: usize, n: usize) -> Self {
        GemmWeight {
            batch,
            ..Self::maps(buffer, k, n)
        }
    }

    fn f32_kn(ctx: &GpuContext, label: &str, kn: &[f32], k: usize, n: usize) -> Self {
        let buffer = ctx.storage_from(label, kn);
        GemmWeight {
            static_b: Some(Tensor::over(label, buffer.clone(), &[kn.len()])),
            buffer,
            k,
            n,
            f16: false,
            batch: 1,
        }
    }

    /// `batch` f32 matrices [K, N] one after another, as [`gemm_batched`] reads them (static:
    /// the texel kernels read their copy).
    pub fn batched(
        ctx: &GpuContext,
        label: &str,
        kn: &[f32],
        batch: usize,
        k: usize,
        n: usize,
    ) -> Self {
        assert_eq!(
            kn.len(),
            batch * k * n,
            "{label}: {batch} matrices of {k} x {n}"
        );
        GemmWeight {
            batch,
            ..Self::f32_kn(ctx, label, kn, k, n)
        }
    }

    fn f16_kn(ctx: &GpuContext, label: &str, kn: &[u16], k: usize, n: usize) -> Self {
        if !ctx.has_f16() {
            let wide = crate::tensor::TensorData::F16(kn.to_vec()).to_f32();
            return Self::f32_kn(ctx, label, &wide, k, n);
        }
        let buffer = ctx.storage_from(label, kn);
        GemmWeight {
            // f16 pairs: a word two values.
            static_b: Some(Tensor::over(label, buffer.clone(), &[kn.len() / 2])),
            buffer,
            k,
            n,
            f16: true,
            batch: 1,
        }
    }
}

impl GemmWeight {
    /// Whether B is static, so that the `_texels` kernels can read it from a copy.
    pub fn static_b(&self) -> bool {
        self.static_b.is_some()
    }

    /// B's texel copy (f16 pairs as u32 texels, f32 as vec4 ones), made and written at the
    /// first call; `None` where B is not static.
    fn texels(&self, ctx: &GpuContext, label: &str) -> Result<Option<Arc<Texels>>> {
        let format = if self.f16 {
            TexelFormat::Vec4U32
        } else {
            TexelFormat::Vec4
        };
        self.static_b
            .as_ref()
            .map(|b| static_texels(ctx, label, b, format))
            .transpose()
    }
}

/// [rows, cols] row-major to [cols, rows].
pub fn transpose_host<T: Copy + Default>(x: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut out = vec![T::default(); x.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = x[r * cols + c];
        }
    }
    out
}

crate::kernel_params! {
    struct Params {
        m: u32,
        n: u32,
        k: u32,
        flags: u32,
        c_stride4: u32,
        c_offset4: u32,
        _pad: [u32; 2],
    }
}

/// Where a product's rows go in C, and how many of them a frame computes.
#[derive(Clone, Copy, Debug, Default)]
pub struct GemmOutput<'a> {
    /// C's row length (a multiple of 4) and the product's first column in it (a multiple of 4);
    /// `None`: C is exactly [m, n].
    pub columns: Option<(usize, usize)>,
    /// A grid written per frame (see [`grid`]), so that a frame computes only the first
    /// rows it needs (the keys of the slots that hold agents); `None`: all `m` rows.
    pub indirect: Option<&'a wgpu::Buffer>,
}

/// The kernels that can compute an `m x k x n` product with weights stored f16 (`f16`) or
/// f32, over all `m` rows or a per-frame number of them (`indirect`), preferred first: a GEMV
/// for a few rows against f16 weights (the CoMoE kernel generator: bound by weight loads, 8
/// halves a load), the register-tiled subgroup GEMM reading f16 weights as packed pairs (N a
/// multiple of 8: half the weight loads; on lavapipe over AVX2 every storage load is a
/// per-lane branch, measured 1.2-1.5x faster than f32 weights at SwapFusion's shapes, `cargo
/// bench --bench engine -- --gemm-candidates`), the same GEMM with f32 weights (widened at load;
/// `vec4<f16>` loads were no faster); then the portable family: the GPU tier's GEMM staging
/// 64 x 64 tiles through workgroup memory (`gemm_tiled`, the rule where subgroups are not the
/// fast path; measured against the next where the context measures), the register-blocked
/// GEMM that needs nothing (`gemm`).
pub fn candidates(
    ctx: &GpuContext,
    (m, k, n): (usize, usize, usize),
    (f16, static_b): (bool, bool),
    indirect: bool,
) -> Vec<Candidate> {
    let mut list = Vec::new();
    // Each subgroup kernel first with B from its texel copy, where B is static and the copy
    // fits: on lavapipe the B loads then compile into one call each (the packed kernel 13 %
    // faster to compile) and ran 15-22 % faster (`examples/compile_time ab`, Zen 5 EPYC, Mesa
    // 25: 4096 x 2304 x 256 51.3 against 65.8 ms, 5120 x 256 x 128 4.4 against 5.5).
    let words = if f16 { k * n / 2 } else { k * n };
    let fit = static_b && ctx.texels_fit(words / 4);
    if let Some(sg) = subgroup_size(ctx) {
        let mut push = |kernel: &'static str, weights: WeightStorage| {
            let kernel = Candidate::subgroup(kernel, sg).with_weights(weights);
            // No f16 texels (W = f16 reads vec4<f16>): only the f32 and the packed kernels.
            let f16_reads = weights == WeightStorage::F32 && f16;
            let twin = kernel.texel_twin().filter(|_| fit && !f16_reads);
            // Products of many rows first on 16-row tiles of the packed texel kernel: half the
            // register tile compiles in half the time (0.59-0.61 s against 1.25-1.46 alone on
            // lavapipe, Zen 5 EPYC, Mesa 25) and ran 8-10 % slower (SwapFusion's fc1 6.89
            // against 6.40 ms, its qkv 10.34 against 9.44, `compile_time ab`): within the
            // tuner's 15 % it is kept, and a cold start compiles the smaller one;
            // `COBEVMOE_TUNE=fastest` takes the 32-row tiles.
            if m > 128
                && twin.is_some_and(|t| t.kernel == ShaderSource::GEMM_SUBGROUP_PACKED_TEXELS.name)
            {
                list.push(
                    Candidate::subgroup(ShaderSource::GEMM_SUBGROUP_PACKED_TEXELS_R16.name, sg)
                        .with_weights(weights),
                );
            }
            list.extend(twin);
            list.push(kernel);
        };
        if f16 && m <= 8 && !indirect && n.is_multiple_of(8) && (k / 4).is_multiple_of(sg as usize)
        {
            push(ShaderSource::GEMV_SUBGROUP.name, WeightStorage::PackedF16);
        }
        if f16 && n.is_multiple_of(8) {
            push(
                ShaderSource::GEMM_SUBGROUP_PACKED.name,
                WeightStorage::PackedF16,
            );
        }
        push(ShaderSource::GEMM_SUBGROUP.name, WeightStorage::F32);
    }
    // The portable family: the workgroup-memory tiles first (a GPU's fast path), then the
    // register-blocked kernel.
    list.push(Candidate::portable(ShaderSource::GEMM_TILED.name));
    list.push(Candidate::portable(ShaderSource::GEMM.name));
    list
}

/// The workgroup grid of `kernel` that computes the first `m` rows of a product built for
/// `built_m` rows and `n` columns: what an indirect [`GemmOutput`] holds for a frame.
pub fn grid(kernel: &Candidate, built_m: usize, m: usize, n: usize) -> [u32; 3] {
    batch_grid(kernel, (built_m, 1), m, n)
}

/// [`grid`] for `batch` products along z, each of `built_m` rows.
fn batch_grid(
    kernel: &Candidate,
    (built_m, batch): (usize, usize),
    m: usize,
    n: usize,
) -> [u32; 3] {
    let columns = match kernel.subgroup {
        // One subgroup per workgroup, 8 * SG columns.
        Some(sg) => (n / 4).div_ceil(2 * sg as usize),
        // 64 columns a workgroup.
        None if kernel.kernel == ShaderSource::GEMM_TILED.name => (n / 4).div_ceil(16),
        // Each invocation 8 columns; workgroups of 8 x 8 invocations.
        None => (n / 4).div_ceil(2).div_ceil(8),
    };
    [
        columns as u32,
        m.div_ceil(batch_rows(kernel, built_m, batch)) as u32,
        batch as u32,
    ]
}

/// Rows of C one workgroup of `kernel` computes in a product built for `built_m` rows: a
/// per-frame grid computes its rows in whole tiles of these.
pub fn tile_rows(kernel: &Candidate, built_m: usize) -> usize {
    batch_rows(kernel, built_m, 1)
}

/// [`tile_rows`] in a batch of `batch` products: a batch runs the subgroup GEMM on 16-row
/// tiles (see [`batched_kernel`]).
fn batch_rows(kernel: &Candidate, built_m: usize, batch: usize) -> usize {
    match kernel.subgroup {
        Some(_) if batch > 1 => 16,
        Some(_) => rows_of(kernel, built_m),
        None if kernel.kernel == ShaderSource::GEMM_TILED.name => 64,
        // 4 rows an invocation, 8 invocations down a workgroup.
        None => 32,
    }
}

/// Rows of C per subgroup workgroup: 32; 16 for a product of at most 128 rows; M rounded up to
/// a power of two for one of at most 16. 64 measured ~10 % faster on lavapipe, but its unrolled
/// tile (512 live floats a lane) took LLVM 14 s to compile against 4.6 s at 32 (0.5 s since the
/// epilogue leaves the unrolled code: gemm_subgroup.wgsl), and the cold first frame holds every
/// compile (BENCHMARKS.md). With few rows (the FusionModule's 128, FAX's 1x1 convs' 32 and 128,
/// a map as B) 16 ran as fast or faster (interleaved, Zen 5 EPYC, Mesa 25: 128 x 384 x 1024
/// 3.88 against 3.87 ms, 128 x 32 x 16384 6.5 against 10.1) and compiles in half the time
/// (0.78 against 1.60 s, the f32 kernel).
fn subgroup_rows(m: usize) -> usize {
    match m {
        0..=16 => m.max(1).next_power_of_two(),
        17..=128 => 16,
        _ => 32,
    }
}

/// Rows of C per workgroup of subgroup kernel `kernel` for a product of `m` rows: 16 for the
/// 16-row candidate, else [`subgroup_rows`].
fn rows_of(kernel: &Candidate, m: usize) -> usize {
    if kernel.kernel == ShaderSource::GEMM_SUBGROUP_PACKED_TEXELS_R16.name {
        16
    } else {
        subgroup_rows(m)
    }
}

/// `c = epilogue(a @ w + bias)` for `a` [m, k] (m = its elements / k) and `c` [m, n]; `bias`
/// `[n]` (or `[m]` with `row_bias`) is read exactly when the epilogue asks for it.
pub fn gemm(
    ctx: &GpuContext,
    label: &str,
    a: &Tensor,
    w: &GemmWeight,
    bias: Option<&Tensor>,
    c: &Tensor,
    epilogue: Epilogue,
) -> Result<Step> {
    gemm_to(ctx, label, a, (w, bias), c, epilogue, GemmOutput::default())
}

/// [`gemm`] into a column range of a wider C, or over a per-frame number of rows.
pub fn gemm_to(
    ctx: &GpuContext,
    label: &str,
    a: &Tensor,
    weights: (&GemmWeight, Option<&Tensor>),
    c: &Tensor,
    epilogue: Epilogue,
    output: GemmOutput,
) -> Result<Step> {
    gemm_to_kernel(ctx, label, a, weights, c, epilogue, output).map(|(step, _)| step)
}

/// [`gemm_to`], and the kernel it runs: a per-frame grid ([`GemmOutput::indirect`]) is that
/// kernel's ([`grid`]).
pub fn gemm_to_kernel(
    ctx: &GpuContext,
    label: &str,
    a: &Tensor,
    (w, bias): (&GemmWeight, Option<&Tensor>),
    c: &Tensor,
    epilogue: Epilogue,
    output: GemmOutput,
) -> Result<(Step, Candidate)> {
    let (stride, offset) = output.columns.unwrap_or((w.n, 0));
    if w.k == 0 || !a.len().is_multiple_of(w.k) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: A `{}` {:?} is not a whole number of rows of {}",
            a.name(),
            a.shape(),
            w.k
        )));
    }
    let m = a.len() / w.k;
    if w.batch != 1 {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: B holds {} matrices: a batch runs gemm_batched",
            w.batch
        )));
    }
    c.expect_len(label, "C", m * stride)?;
    if epilogue.bias != bias.is_some() {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: the epilogue's bias is {}, a bias tensor {}",
            epilogue.bias,
            if bias.is_some() { "given" } else { "not given" }
        )));
    }
    if let Some(b) = bias {
        // A row bias is read a vec4 at a time: padded to a multiple of 4.
        let n = if epilogue.row_bias {
            m.next_multiple_of(4)
        } else {
            w.n
        };
        b.expect_len(label, "bias", n)?;
    }
    let bias = bias.map_or(ctx.unused(), |b| b.buffer());
    let (a, c) = (a.buffer(), c.buffer());
    if !w.k.is_multiple_of(4)
        || !w.n.is_multiple_of(4)
        || !stride.is_multiple_of(4)
        || !offset.is_multiple_of(4)
        || offset + w.n > stride
    {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: linear layer {}x{} into columns {offset}.. of {stride}: sizes must be multiples of 4 and fit",
            w.n, w.k
        )));
    }
    let params = Params {
        m: m as u32,
        n: w.n as u32,
        k: w.k as u32,
        flags: epilogue.flags(),
        c_stride4: (stride / 4) as u32,
        c_offset4: (offset / 4) as u32,
        _pad: [0; 2],
    };
    let defines = if w.f16 {
        Defines::new()
            .set("W", "f16")
            .set("ENABLE_F16", "enable f16;")
    } else {
        Defines::new().set("W", "f32").set("ENABLE_F16", "")
    };
    let indirect = output.indirect.is_some();
    let listed = |indirect: bool| candidates(ctx, (m, w.k, w.n), (w.f16, w.static_b()), indirect);
    let rule = choose(ctx, &listed(indirect));
    // Trials write a scratch C: an accumulating epilogue reads C, and C may be another step's.
    let trial_c = std::cell::OnceCell::new();
    let build = |kernel: Candidate, trial: bool| -> Result<Step> {
        let c = if trial {
            trial_c.get_or_init(|| ctx.storage("gemm: trial C", (m * stride * 4) as u64))
        } else {
            c
        };
        kernel_step(
            ctx,
            label,
            kernel,
            (a, w, bias, c),
            (m, 1),
            &params,
            &defines,
        )
    };
    // The GEMV reads weights packed for it alone: it keeps the rule. A product over a
    // per-frame number of rows is measured over all of them (the trial's grid is the full
    // one), and its grid is then computed for the kernel chosen.
    let gemv = |c: &Candidate| c.source().same_file(&ShaderSource::GEMV_SUBGROUP);
    let (step, kernel) = if gemv(&rule) {
        // A forced GEMV twin (tests of both) where the rule is a GEMV.
        let forced = ctx
            .tuner()
            .forced("gemm")
            .into_iter()
            .find_map(|k| listed(false).into_iter().find(|c| c.kernel == k && gemv(c)));
        let kernel = forced.unwrap_or(rule);
        (build(kernel, false)?, kernel)
    } else {
        let readable: Vec<Candidate> = listed(indirect).into_iter().filter(|c| !gemv(c)).collect();
        let key = format!(
            "m {m} k {} n {} f16 {} stride {stride} {epilogue:?}",
            w.k, w.n, w.f16
        );
        choose_measured_kernel(ctx, "gemm", &key, &readable, build)?
    };
    // Counted at the built rows: a per-frame grid may compute fewer.
    let step = step.with_flops(2 * (m * w.k * w.n) as u64);
    let step = match output.indirect {
        Some(args) => step.indirect(args),
        None => step,
    };
    Ok((step, kernel))
}

/// The step of `kernel` (a candidate of [`candidates`]) computing `batch` products of `m` rows
/// each over A, B (its texel copy where the kernel reads one) and C.
fn kernel_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    (a, w, bias, c): (&wgpu::Buffer, &GemmWeight, &wgpu::Buffer, &wgpu::Buffer),
    (m, batch): (usize, usize),
    params: &Params,
    defines: &Defines,
) -> Result<Step> {
    let copy = if kernel.reads_texels() {
        let Some(t) = w.texels(ctx, label)? else {
            return Err(crate::error::Error::Kernel(format!(
                "{label}: {} reads a static B, and B is a map",
                kernel.kernel
            )));
        };
        Some(t)
    } else {
        None
    };
    let b: Binding = match &copy {
        Some(t) => t.into(),
        None => (&w.buffer).into(),
    };
    let bindings = [
        ("a", a.into()),
        ("b", b),
        ("bias", bias.into()),
        ("c", c.into()),
    ];
    gemm_step(
        ctx,
        label,
        kernel,
        (m, batch),
        w,
        params,
        defines,
        &bindings,
    )
}

/// `batch` products at once, `C[i] = A[i] B[i]` for `i < batch` (the grid's z), no epilogue:
/// `a` [batch, m, k], `w` holding [batch, k, n] (see [`GemmWeight::batched`]), `c` [batch, m,
/// n], on `kernel` (a subgroup GEMM or the portable one, as [`batched_kernel`] picks; not the
/// GEMV). Winograd's element-wise products (ops::winograd).
pub fn gemm_batched(
    ctx: &GpuContext,
    label: &str,
    (a, w, c): (&Tensor, &GemmWeight, &Tensor),
    batch: usize,
    kernel: Candidate,
) -> Result<Step> {
    let (k, n) = (w.k, w.n);
    if batch == 0 || k == 0 || !a.len().is_multiple_of(batch * k) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: A `{}` {:?} is not {batch} products of rows of {k}",
            a.name(),
            a.shape()
        )));
    }
    let m = a.len() / (batch * k);
    c.expect_len(label, "C", batch * m * n)?;
    if !k.is_multiple_of(4) || !n.is_multiple_of(4) || w.batch != batch {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: {batch} products of {m}x{k}x{n} with B holding {} (sizes multiples of 4)",
            w.batch
        )));
    }
    if kernel.source().same_file(&ShaderSource::GEMV_SUBGROUP) || w.f16 {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: batched products run the f32 GEMMs, not {}",
            kernel.kernel
        )));
    }
    let params = Params {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        flags: Epilogue::NONE.flags(),
        c_stride4: (n / 4) as u32,
        c_offset4: 0,
        _pad: [0; 2],
    };
    let defines = Defines::new().set("W", "f32").set("ENABLE_F16", "");
    let buffers = (a.buffer(), w, ctx.unused(), c.buffer());
    Ok(
        kernel_step(ctx, label, kernel, buffers, (m, batch), &params, &defines)?
            .with_flops(2 * (batch * m * k * n) as u64),
    )
}

/// The kernel [`gemm_batched`] runs on `ctx`: the f32 subgroup GEMM reading B from its buffer,
/// on 16-row tiles, where subgroups are the fast path, else the GPU tier's tiled GEMM. That
/// pipeline is the FusionModule's on lavapipe (its 128-row f32 products), so the Winograd convs
/// add no GEMM compile to a cold start; at the decoder's shapes (36 products of 256 x 128 x 64, lavapipe on the Zen 5
/// EPYC, `examples/compile_time ab`) it ran within the host's noise of the texel twin on 32-row
/// tiles (4.8 against 4.1 ms, then 3.5 against 5.4 for the texel twin on 16 rows).
pub fn batched_kernel(ctx: &GpuContext) -> Candidate {
    let portable = Candidate::portable(ShaderSource::GEMM_TILED.name);
    match subgroup_size(ctx) {
        Some(sg) => {
            let f32_gemm = Candidate::subgroup(ShaderSource::GEMM_SUBGROUP.name, sg)
                .with_weights(WeightStorage::F32);
            choose(ctx, &[f32_gemm, portable])
        }
        None => portable,
    }
}

/// The step of one GEMM kernel over `batch` products of `m` rows (the grid's z).
#[allow(clippy::too_many_arguments)]
fn gemm_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    (m, batch): (usize, usize),
    w: &GemmWeight,
    params: &Params,
    defines: &Defines,
    bindings: &[(&str, Binding)],
) -> Result<Step> {
    let texels = kernel.reads_texels();
    let defines = &defines.clone().set("B_TEXELS", texels);
    let source = kernel.source();
    let grid = batch_grid(&kernel, (m, batch), m, w.n);
    let step = match kernel.subgroup {
        Some(sg) if source.same_file(&ShaderSource::GEMV_SUBGROUP) => {
            // One packed vec4 (8 columns) per lane: measured 6 ms against 10 with two.
            const COLS8: usize = 1;
            // One row a workgroup (m of them): one pipeline for every few-row product. A
            // tile of m rounded up to a power of two made CoMoE's 5-row products a second
            // pipeline, 0.65 s of a cold start's compile, for no faster a stage (17.5-17.9 ms
            // either way, Zen 5 EPYC, Mesa 25).
            Step::build_bound(
                ctx,
                label,
                source,
                &Defines::new()
                    .set("B_TEXELS", texels)
                    .set("W", "u32")
                    .set("ENABLE_F16", "")
                    .set("SG", sg)
                    .set("COLS8", COLS8),
                params,
                bindings,
                [(w.n / 8).div_ceil(COLS8 * sg as usize) as u32, m as u32, 1],
            )?
        }
        Some(sg) => {
            let rows = batch_rows(&kernel, m, batch);
            let packed = kernel.weights == WeightStorage::PackedF16;
            let defines = if packed {
                defines.clone().set("W", "u32").set("ENABLE_F16", "")
            } else {
                defines.clone()
            };
            let defines = defines
                .set("PACKED", packed)
                .set("SG", sg)
                .set("ROWS", rows)
                .set("PER_LANE", rows.div_ceil(sg as usize));
            Step::build_bound(ctx, label, source, &defines, params, bindings, grid)?
        }
        None => Step::build_bound(ctx, label, source, defines, params, bindings, grid)?,
    };
    Ok(step)
}

/// Exact GELU, `x * Phi(x)` with the error function, as torch.nn.GELU().
pub fn gelu_ref(x: f32) -> f32 {
    (0.5 * x as f64 * (1.0 + libm::erf(x as f64 / std::f64::consts::SQRT_2))) as f32
}

/// CPU reference: `c = epilogue(a @ w_t^T)` with `w_t` in PyTorch layout (out = n, in = k);
/// `c_in` is the previous C for the accumulate epilogue.
#[allow(clippy::too_many_arguments)]
pub fn gemm_ref(
    a: &[f32],
    w_t: &[f32],
    bias: Option<&[f32]>,
    m: usize,
    k: usize,
    n: usize,
    activation: Activation,
    c_in: Option<&[f32]>,
) -> Vec<f32> {
    let mut c = vec![0.0f32; m * n];
    for i in 0..m {
        let row = &a[i * k..(i + 1) * k];
        for j in 0..n {
            let wrow = &w_t[j * k..(j + 1) * k];
            let mut s = 0.0f32;
            for t in 0..k {
                s += row[t] * wrow[t];
            }
            if let Some(b) = bias {
                s += b[j];
            }
            s = activation.apply(s);
            if let Some(prev) = c_in {
                s += prev[i * n + j];
            }
            c[i * n + j] = s;
        }
    }
    c
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_flag_table_is_the_shaders() {
        crate::ops::conv::assert_flags_are_the_shaders(
            include_str!("../../shaders/gemm_common.wgsl"),
            &super::FLAGS,
        );
    }
}
