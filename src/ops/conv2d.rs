//! General 2-D convolutions and max-pooling (`shaders/conv2d*.wgsl`, `shaders/max_pool.wgsl`):
//! the camera encoder's ResNet and FAX convs, any square kernel, stride and zero padding, over a
//! batch of images with one weight set (BatchNorm folded in at load, `fold_batch_norm`); 3x3
//! stride-1 ones also by `ops::winograd` where the layer keeps its weights on the host.

use super::conv::PaddingMode;
use super::kernels::{choose_measured, push_with_texel_twin, subgroup_size, Candidate};
use super::texels::static_texels;
use super::winograd::{winograd_conv, Tile, WinogradConv, WinogradWeights};
use crate::error::Result;
use crate::gpu::{Binding, Defines, GpuContext, Layout, ShaderSource, Step, Tensor, TexelFormat};

/// A conv over a batch of images; channels multiples of 4 (pad with zero channels).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dShape {
    pub images: usize,
    pub in_channels: usize,
    pub out_channels: usize,
    pub in_height: usize,
    pub in_width: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl Conv2dShape {
    /// Output height and width, as torch computes them.
    pub fn out_size(&self) -> (usize, usize) {
        let o = |n: usize| (n + 2 * self.padding - self.kernel) / self.stride + 1;
        (o(self.in_height), o(self.in_width))
    }

    pub fn out_len(&self) -> usize {
        let (h, w) = self.out_size();
        self.images * self.out_channels * h * w
    }

    /// Multiply-adds of one dispatch (for GFLOP/s figures: twice this).
    pub fn macs(&self) -> usize {
        self.out_len() * self.in_channels * self.kernel * self.kernel
    }
}

/// What a conv does after the product (the bias is added when one is given; whether input and
/// output are channel-blocked comes from their tensors' layouts).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Conv2dFlags {
    pub bias: bool,
    pub relu: bool,
    /// Add what the output buffer holds before the activation (a residual branch written
    /// there first).
    pub add: bool,
    /// The input, or the output, is channel-blocked ([`to_blocked`]) rather than channel-first
    /// (for the CPU reference; the GPU op reads it from the tensors).
    pub in_blocked: bool,
    pub out_blocked: bool,
    /// The weights are f16 pairs in u32 words ([`pack_f16_weights`]), half the components of
    /// f32 vec4s per load.
    pub packed: bool,
    /// Multiply by a per-channel scale before the bias (a BatchNorm kept out of f16 weights):
    /// the bias tensor holds `[2, C_out]`, the bias then the scale.
    pub scale: bool,
}

impl Conv2dFlags {
    pub const RELU: Conv2dFlags = Conv2dFlags {
        bias: false,
        relu: true,
        add: false,
        in_blocked: false,
        out_blocked: false,
        packed: false,
        scale: false,
    };
    pub const ADD_RELU: Conv2dFlags = Conv2dFlags {
        relu: true,
        add: true,
        ..Conv2dFlags::RELU
    };
}

/// A channel-first map [n, c, area] as the kernels' channel-blocked layout [n, c/4, area, 4]
/// (`c` a multiple of 4): four channels of a cell side by side, one vec4.
pub fn to_blocked(x: &[f32], n: usize, c: usize, area: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    for b in 0..n {
        for ch in 0..c {
            for p in 0..area {
                out[((b * (c / 4) + ch / 4) * area + p) * 4 + ch % 4] = x[(b * c + ch) * area + p];
            }
        }
    }
    out
}

/// The inverse of [`to_blocked`].
pub fn from_blocked(x: &[f32], n: usize, c: usize, area: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    for b in 0..n {
        for ch in 0..c {
            for p in 0..area {
                out[(b * c + ch) * area + p] = x[((b * (c / 4) + ch / 4) * area + p) * 4 + ch % 4];
            }
        }
    }
    out
}

/// The flag bits of `shaders/conv2d_params_common.wgsl` (a unit test holds this table to its lines).
pub const FLAGS: [(&str, u32); 4] = [
    ("FLAG_BIAS", 1),
    ("FLAG_RELU", 2),
    ("FLAG_ADD", 4),
    ("FLAG_SCALE", 8),
];

impl Conv2dFlags {
    fn bits(self) -> u32 {
        let t = super::FlagTable(&FLAGS);
        t.bit(self.bias, "FLAG_BIAS")
            | t.bit(self.relu, "FLAG_RELU")
            | t.bit(self.add, "FLAG_ADD")
            | t.bit(self.scale, "FLAG_SCALE")
    }
}

crate::kernel_params! {
    struct Params {
        images: u32,
        in_channels: u32,
        out_channels: u32,
        in_height: u32,
        in_width: u32,
        out_height: u32,
        out_width: u32,
        kernel: u32,
        stride: u32,
        padding: u32,
        flags: u32,
        // conv2d_winograd.wgsl's input patch side (4), a run-time trip count
        patch_side: u32,
    }
}

/// The kernels that can run `shape` on `ctx` (maps laid out as `flags` says): the implicit GEMM
/// over subgroups; Winograd's F(2x2, 3x3) in one kernel over subgroups for 3x3 stride-1 convs
/// ([`winograd_applies`]) and 1x1 convs of channel-first maps as row strips
/// ([`pointwise_applies`]), which only measurement picks (the rule keeps the implicit GEMM);
/// then the GPU tier's implicit GEMM through workgroup memory and the direct kernel (any shape
/// the op accepts).
pub fn candidates(ctx: &GpuContext, shape: &Conv2dShape, flags: &Conv2dFlags) -> Vec<Candidate> {
    candidates_with(ctx, shape, flags, false)
}

/// [`candidates`], and where [`winograd_gemm_applies`] (the weights on the host where `host`),
/// Winograd's F(2x2, 3x3) and F(4x4, 3x3) as transforms around a batched GEMM (`ops::winograd`,
/// the decoder's), after the direct kernels of their family: only measurement picks them.
pub fn candidates_with(
    ctx: &GpuContext,
    shape: &Conv2dShape,
    flags: &Conv2dFlags,
    host: bool,
) -> Vec<Candidate> {
    let mut list = Vec::new();
    let gemm_winograd = host && winograd_gemm_applies(shape, flags);
    let tiles = [Tile::F2, Tile::F4];
    if let Some(sg) = subgroup_size(ctx) {
        // Each first with the weights from their texel copy where it fits (one texture fetch a
        // load on lavapipe where a storage load is a branch per lane and component).
        let words = shape.kernel * shape.kernel * shape.in_channels * shape.out_channels
            / if flags.packed { 2 } else { 1 };
        let fit = ctx.texels_fit(words / if flags.packed { 2 } else { 4 });
        let gemm = Candidate::subgroup(ShaderSource::CONV2D_SUBGROUP.name, sg);
        push_with_texel_twin(&mut list, gemm, fit);
        if winograd_applies(shape, flags) {
            let winograd = Candidate::subgroup(ShaderSource::CONV2D_WINOGRAD.name, sg);
            push_with_texel_twin(&mut list, winograd, fit);
        }
        if gemm_winograd {
            list.extend(tiles.map(|t| Candidate::subgroup(t.source().name, sg)));
        }
        if pointwise_applies(shape, flags) {
            let rows = Candidate::subgroup(ShaderSource::CONV2D_POINTWISE.name, sg);
            push_with_texel_twin(&mut list, rows, fit);
        }
    }
    // The portable family: the GPU tier's implicit GEMM staging tiles through workgroup
    // memory (the rule where subgroups are not the fast path), then the direct kernel.
    list.push(Candidate::portable(ShaderSource::CONV2D_TILED.name));
    list.push(Candidate::portable(ShaderSource::CONV2D.name));
    if gemm_winograd && subgroup_size(ctx).is_none() {
        list.extend(tiles.map(|t| Candidate::portable(t.source().name)));
    }
    list
}

/// Output vec4s a lane of `conv2d_pointwise.wgsl` takes (32 channels, fewer where the conv
/// has fewer or the subgroup is narrower).
fn pointwise_vec4s(out_channels: usize, sg: usize) -> usize {
    (out_channels / 4).clamp(1, 8).min(sg)
}

/// Whether `conv2d_pointwise.wgsl` can run `shape`: 1x1, stride 1, no
/// padding, both maps channel-first, the images' areas multiples of 4 (a lane's vec4 of pixels
/// stays in one image).
pub fn pointwise_applies(shape: &Conv2dShape, flags: &Conv2dFlags) -> bool {
    (shape.kernel, shape.stride, shape.padding) == (1, 1, 0)
        && !flags.in_blocked
        && !flags.out_blocked
        && (shape.in_height * shape.in_width).is_multiple_of(4)
}

/// Whether the transform-and-GEMM Winograd convs can run `shape`: 3x3, stride 1, one cell of
/// zero padding, both maps in one layout (ResNet's blocked ones or FAX's channel-first ones),
/// at most 256 channels each way. Their transformed weights are f32 and 4x (F(4x4)) or 1.8x
/// (F(2x2)) the conv's: ResNet's layer3 at F(4x4) holds 9.4 MB a conv (11 convs; 2.3 against
/// 4.7-5.3 ms each on lavapipe, Zen 5 EPYC, Mesa 25), its layer4 at F(2x2) would hold 16.8 MB
/// a conv for 3.3 against 4.1 ms: the camera sample's peak memory grew 0.85 -> 0.89 GB at 128
/// channels, 1.10 GB at 256, 1.37 GB at 512 (`/usr/bin/time`), the encoder 4 %, 8 %, 8 % faster.
pub fn winograd_gemm_applies(shape: &Conv2dShape, flags: &Conv2dFlags) -> bool {
    winograd_gemm_geometry(shape) && flags.in_blocked == flags.out_blocked
}

/// The kernel, stride, padding and channels [`winograd_gemm_applies`] asks of a conv (what a
/// layer checks before it keeps its weights on the host for them).
pub fn winograd_gemm_geometry(shape: &Conv2dShape) -> bool {
    (shape.kernel, shape.stride, shape.padding) == (3, 1, 1)
        && shape.in_channels <= 256
        && shape.out_channels <= 256
}

/// Whether `conv2d_winograd.wgsl` is a candidate for `shape`: 3x3, stride 1, one cell of zero
/// padding, both maps channel-blocked (ResNet's) or, with packed f16 weights, both
/// channel-first (FAX's BEV maps: 1.3-3.1x faster than the implicit GEMM there; with f32
/// weights no faster, and each layout and storage is one more long compile: BENCHMARKS.md).
pub fn winograd_applies(shape: &Conv2dShape, flags: &Conv2dFlags) -> bool {
    (shape.kernel, shape.stride, shape.padding) == (3, 1, 1)
        && ((flags.in_blocked && flags.out_blocked)
            || (!flags.in_blocked && !flags.out_blocked && flags.packed))
}

/// Output tiles (2x2 pixels each) per lane group of the Winograd kernel on subgroups of `sg`:
/// sixteen (on lavapipe eight ran 1.1x slower at ResNet's layer 1 and 2.3x at layer 3: the
/// weights' transform, once per step, is shared by fewer tiles), fewer on wider subgroups
/// (a GPU's 32 or 64 lanes: the lane's 16 x tiles accumulators are registers there).
fn winograd_tiles(sg: usize) -> usize {
    (256 / sg).clamp(1, 16)
}

/// `out` [images, C_out, H_out, W_out] = conv of `x` [images, C_in, H, W] with `weights` in
/// the layout of [`conv2d_weights`] and, when given, `bias` `[C_out]`; `flags.relu`, `flags.add`
/// as [`Conv2dFlags`] says, and each map channel-blocked exactly when its tensor is.
pub fn conv2d(
    ctx: &GpuContext,
    label: &str,
    shape: Conv2dShape,
    flags: Conv2dFlags,
    x: &Tensor,
    (weights, bias): (&Tensor, Option<&Tensor>),
    out: &Tensor,
) -> Result<Step> {
    conv2d_host(ctx, label, (shape, flags), x, (weights, bias), None, out)
}

/// [`conv2d`] with the weights also on the host (`host`: f32 in the layout of
/// [`conv2d_weights`], the BatchNorm scale applied where `flags.scale`: what the conv multiplies
/// by), for the Winograd candidates that transform them at build ([`candidates_with`]).
pub fn conv2d_host(
    ctx: &GpuContext,
    label: &str,
    (shape, flags): (Conv2dShape, Conv2dFlags),
    x: &Tensor,
    (weights, bias): (&Tensor, Option<&Tensor>),
    host: Option<&[f32]>,
    out: &Tensor,
) -> Result<Step> {
    let flags = Conv2dFlags {
        bias: bias.is_some(),
        in_blocked: x.layout() == Layout::ChannelBlocked,
        out_blocked: out.layout() == Layout::ChannelBlocked,
        ..flags
    };
    let k = shape.kernel;
    x.expect_len(
        label,
        "x",
        shape.images * shape.in_channels * shape.in_height * shape.in_width,
    )?;
    // Packed: two f16s a word.
    let per_word = if flags.packed { 2 } else { 1 };
    weights.expect_len(
        label,
        "weights",
        k * k * shape.in_channels * shape.out_channels / per_word,
    )?;
    if flags.scale && bias.is_none() {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: a scale is read from the bias tensor, and none is given"
        )));
    }
    if let Some(b) = bias {
        let rows = if flags.scale { 2 } else { 1 };
        b.expect_len(label, "bias (and scale)", rows * shape.out_channels)?;
    }
    out.expect_len(label, "out", shape.out_len())?;
    let bias_buffer = bias.map_or(ctx.unused(), |b| b.buffer());
    if !shape.in_channels.is_multiple_of(4)
        || !shape.out_channels.is_multiple_of(4)
        || shape.kernel == 0
        || shape.stride == 0
        || shape.in_height + 2 * shape.padding < shape.kernel
        || shape.in_width + 2 * shape.padding < shape.kernel
    {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: conv {shape:?}: channels must be multiples of 4 and the kernel fit"
        )));
    }
    let (oh, ow) = shape.out_size();
    let params = Params {
        images: shape.images as u32,
        in_channels: shape.in_channels as u32,
        out_channels: shape.out_channels as u32,
        in_height: shape.in_height as u32,
        in_width: shape.in_width as u32,
        out_height: oh as u32,
        out_width: ow as u32,
        kernel: shape.kernel as u32,
        stride: shape.stride as u32,
        padding: shape.padding as u32,
        flags: flags.bits(),
        patch_side: 4,
    };
    choose_measured(
        ctx,
        "conv2d",
        &format!("{shape:?} {flags:?}"),
        &candidates_with(ctx, &shape, &flags, host.is_some()),
        |kernel, _trial| {
            // Listed only where the host holds the weights (`candidates_with`).
            if let (Some(tile), Some(host)) = (Tile::of(kernel.kernel), host) {
                return winograd_gemm_step(ctx, label, tile, (shape, flags), x, (host, bias), out);
            }
            // The texel kernels read the weights' copy, made (and written) at the first built.
            let format = if flags.packed {
                TexelFormat::Vec2U32
            } else {
                TexelFormat::Vec4
            };
            let copy = if kernel.reads_texels() {
                Some(static_texels(ctx, label, weights, format)?)
            } else {
                None
            };
            let w: Binding = match &copy {
                Some(t) => t.into(),
                None => weights.buffer().into(),
            };
            let bindings = [
                ("x", x.buffer().into()),
                ("weights", w),
                ("bias", bias_buffer.into()),
                ("out", out.buffer().into()),
            ];
            conv2d_step(ctx, label, kernel, shape, flags, &params, &bindings)
        },
    )
    .map(|s| s.with_flops(2 * shape.macs() as u64))
}

/// The Winograd conv `tile` by transforms around a batched GEMM (`ops::winograd`) for `shape`
/// (see [`winograd_gemm_applies`]), from the host's copy of the weights (the scale applied):
/// the bias tensor's first C_out values are the bias, a kept scale after them unread.
fn winograd_gemm_step(
    ctx: &GpuContext,
    label: &str,
    tile: Tile,
    (shape, flags): (Conv2dShape, Conv2dFlags),
    x: &Tensor,
    (host, bias): (&[f32], Option<&Tensor>),
    out: &Tensor,
) -> Result<Step> {
    let conv = WinogradConv {
        images: shape.images,
        in_channels: shape.in_channels,
        out_channels: shape.out_channels,
        height: shape.in_height,
        width: shape.in_width,
        blocked: flags.in_blocked,
        padding: PaddingMode::Zeros,
        relu: flags.relu,
        residual: false,
        add: flags.add,
    };
    // The one weight set, always on (the output transform's `enabled`).
    let on = ctx.tensor_from(&format!("{label}: on"), &[1], &[1.0f32]);
    let weights = WinogradWeights::Host(host);
    winograd_conv(ctx, label, tile, conv, x, (weights, &on, bias), out)
}

/// The step of one conv2d kernel (a candidate of [`candidates`]).
fn conv2d_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    shape: Conv2dShape,
    flags: Conv2dFlags,
    params: &Params,
    bindings: &[(&str, Binding)],
) -> Result<Step> {
    let c4 = shape.out_channels / 4;
    let (oh, ow) = shape.out_size();
    let texels = kernel.reads_texels();
    if kernel.source().same_file(&ShaderSource::CONV2D_WINOGRAD) {
        return winograd_step(ctx, label, kernel, shape, flags, params, bindings);
    }
    if kernel.source().same_file(&ShaderSource::CONV2D_POINTWISE) {
        // Listed only where `pointwise_applies`.
        let sg = kernel
            .subgroup
            .expect("the pointwise kernel is a subgroup candidate") as usize;
        let oc4 = pointwise_vec4s(shape.out_channels, sg);
        let strips = shape.images * oh * ow / 4;
        return Step::build_bound(
            ctx,
            label,
            kernel.source(),
            &Defines::new()
                .set("W_TEXELS", texels)
                .set("SG", sg)
                .set("OC4", oc4)
                .set("PACKED", flags.packed),
            params,
            bindings,
            [strips.div_ceil(sg) as u32, c4.div_ceil(oc4) as u32, 1],
        );
    }
    if let Some(sg) = kernel.subgroup {
        let sg = sg as usize;
        // Two vec4 columns per lane, or one where the map has too few channels to fill them;
        // fewer vec4 channels than lanes put lane groups on side-by-side pixel tiles. 32 pixels
        // a tile, as conv3x3_subgroup (the compile time of larger register tiles).
        let (cols, cg) = super::conv::subgroup_columns(c4, sg);
        const ROWS: usize = 32;
        return Step::build_bound(
            ctx,
            label,
            kernel.source(),
            &Defines::new()
                .set("W_TEXELS", texels)
                .set("SG", sg)
                .set("CG", cg)
                .set("ROWS", ROWS)
                .set("PER_LANE", ROWS / cg)
                .set("COLS", cols)
                .set("IN_BLOCKED", flags.in_blocked)
                .set("OUT_BLOCKED", flags.out_blocked)
                .set("PACKED", flags.packed),
            params,
            bindings,
            // The images' maps are one run of pixels (a tile may span several).
            [
                c4.div_ceil(cols * cg) as u32,
                (shape.images * oh * ow).div_ceil(ROWS * (sg / cg)) as u32,
                1,
            ],
        );
    }
    // The portable family: the GPU tier's tiles (64 pixels, the images' maps as one run, x 64
    // output channels a workgroup), or an invocation per (pixel, vec4 of channels, image).
    let grid = if kernel.kernel == ShaderSource::CONV2D_TILED.name {
        [
            c4.div_ceil(16) as u32,
            (shape.images * oh * ow).div_ceil(64) as u32,
            1,
        ]
    } else {
        [
            (oh * ow).div_ceil(64) as u32,
            c4 as u32,
            shape.images as u32,
        ]
    };
    Step::build_bound(
        ctx,
        label,
        kernel.source(),
        &Defines::new()
            .set("W_TEXELS", false)
            .set("IN_BLOCKED", flags.in_blocked)
            .set("OUT_BLOCKED", flags.out_blocked)
            .set("PACKED", flags.packed),
        params,
        bindings,
        grid,
    )
}

/// The step of `conv2d_winograd.wgsl` (listed only with a subgroup size).
fn winograd_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    shape: Conv2dShape,
    flags: Conv2dFlags,
    params: &Params,
    bindings: &[(&str, Binding)],
) -> Result<Step> {
    let texels = kernel.reads_texels();
    let sg = kernel
        .subgroup
        .expect("the Winograd kernel is a subgroup candidate") as usize;
    let c4 = shape.out_channels / 4;
    let (oh, ow) = shape.out_size();
    // One vec4 column per lane (each holds 16 products per tile); lane groups as the implicit
    // GEMM forms them.
    let (_, cg) = super::conv::subgroup_columns(c4, sg);
    let tiles = winograd_tiles(sg);
    let n_tiles = oh.div_ceil(2) * ow.div_ceil(2);
    Step::build_bound(
        ctx,
        label,
        kernel.source(),
        &Defines::new()
            .set("W_TEXELS", texels)
            .set("SG", sg)
            .set("CG", cg)
            .set("TILES", tiles)
            .set("PER_LANE", tiles.div_ceil(cg))
            .set("IN_BLOCKED", flags.in_blocked)
            .set("OUT_BLOCKED", flags.out_blocked)
            .set("PACKED", flags.packed),
        params,
        bindings,
        // The images' tiles are one run (a workgroup may span several).
        [
            c4.div_ceil(cg) as u32,
            (shape.images * n_tiles).div_ceil(tiles * (sg / cg)) as u32,
            1,
        ],
    )
}

/// Torch's conv weight [out, in, k, k] to the kernels' [k, k, in_padded, out_padded] (padded
/// channels zero; `in_padded`, `out_padded` at least `in`, `out`).
pub fn conv2d_weights(
    w: &[f32],
    out_channels: usize,
    in_channels: usize,
    kernel: usize,
    in_padded: usize,
    out_padded: usize,
) -> Vec<f32> {
    assert_eq!(w.len(), out_channels * in_channels * kernel * kernel);
    let taps = kernel * kernel;
    let mut laid = vec![0.0f32; taps * in_padded * out_padded];
    // A transpose, in blocks of output channels so that the writes of a (tap, input) row run
    // together (one output channel at a time wrote a value a cache line: 0.2 s for ResNet34).
    const BLOCK: usize = 16;
    for o0 in (0..out_channels).step_by(BLOCK) {
        let block = o0..(o0 + BLOCK).min(out_channels);
        for i in 0..in_channels {
            for t in 0..taps {
                let row = (t * in_padded + i) * out_padded;
                for o in block.clone() {
                    laid[row + o] = w[(o * in_channels + i) * taps + t];
                }
            }
        }
    }
    laid
}

/// Weights laid out by [`conv2d_weights`] as the packed kernels read them: each value rounded
/// to f16 (exact for weights that came from an f16 file), two to a little-endian u32 word, the
/// lower channel in the low half. `laid.len()` is even (output channels come in fours).
pub fn pack_f16_weights(laid: &[f32]) -> Vec<u32> {
    laid.chunks_exact(2)
        .map(|p| {
            let lo = half::f16::from_f32(p[0]).to_bits() as u32;
            let hi = half::f16::from_f32(p[1]).to_bits() as u32;
            lo | (hi << 16)
        })
        .collect()
}

/// Whether every value is an f16 exactly (weights that came from an f16 file): such weights
/// can be packed ([`pack_f16_weights`]) without changing them.
pub fn exact_in_f16(values: &[f32]) -> bool {
    use half::slice::HalfFloatSliceExt;
    // Round trips a block at a time (the slice conversions are vectorised): the camera
    // encoder's weights are checked at every load.
    let mut halves = [half::f16::ZERO; 1024];
    let mut back = [0.0f32; 1024];
    values.chunks(1024).all(|chunk| {
        let n = chunk.len();
        halves[..n].convert_from_f32_slice(chunk);
        halves[..n].convert_to_f32_slice(&mut back[..n]);
        chunk
            .iter()
            .zip(&back[..n])
            .all(|(a, b)| a.to_bits() == b.to_bits())
    })
}

/// CPU reference in torch's layout: `x` [images, in, h, w], `w` [out, in, k, k]; `prior` is
/// what the output buffer held (read with `flags.add`); with `flags.scale`, `bias` is
/// `[2, out]`, the bias then the scale the product is multiplied by first.
pub fn conv2d_ref(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    prior: &[f32],
    shape: Conv2dShape,
    flags: Conv2dFlags,
) -> Vec<f32> {
    let s = shape;
    let (oh, ow) = s.out_size();
    let (ci, co, k) = (s.in_channels, s.out_channels, s.kernel);
    let mut out = vec![0.0f32; s.out_len()];
    for n in 0..s.images {
        for o in 0..co {
            for y in 0..oh {
                for xx in 0..ow {
                    let mut v = 0.0f64;
                    for i in 0..ci {
                        for ky in 0..k {
                            let r = (y * s.stride + ky) as isize - s.padding as isize;
                            if r < 0 || r >= s.in_height as isize {
                                continue;
                            }
                            for kx in 0..k {
                                let c = (xx * s.stride + kx) as isize - s.padding as isize;
                                if c < 0 || c >= s.in_width as isize {
                                    continue;
                                }
                                let src = ((n * ci + i) * s.in_height + r as usize) * s.in_width
                                    + c as usize;
                                v += x[src] as f64 * w[((o * ci + i) * k + ky) * k + kx] as f64;
                            }
                        }
                    }
                    let at = ((n * co + o) * oh + y) * ow + xx;
                    if flags.scale {
                        v *= bias[co + o] as f64;
                    }
                    if flags.bias {
                        v += bias[o] as f64;
                    }
                    if flags.add {
                        v += prior[at] as f64;
                    }
                    if flags.relu {
                        v = v.max(0.0);
                    }
                    out[at] = v as f32;
                }
            }
        }
    }
    out
}

crate::kernel_params! {
    struct PoolParams {
        planes: u32,
        in_height: u32,
        in_width: u32,
        out_height: u32,
        out_width: u32,
        kernel: u32,
        stride: u32,
        padding: u32,
    }
}

/// Max-pooling of `x` [planes, h, w] (planes = images x channels) into `out`, as torch's
/// `max_pool2d(kernel, stride, padding)` (padded cells never win). With `blocked` the maps are
/// channel-blocked (as `x`'s layout says; `out` is the same) and `planes` counts groups of four
/// channels.
pub fn max_pool(
    ctx: &GpuContext,
    label: &str,
    (planes, (height, width)): (usize, (usize, usize)),
    (kernel, stride, padding): (usize, usize, usize),
    x: &Tensor,
    out: &Tensor,
) -> Result<Step> {
    let blocked = x.layout() == Layout::ChannelBlocked;
    let lanes = if blocked { 4 } else { 1 };
    if kernel == 0 || stride == 0 || 2 * padding > kernel || height + 2 * padding < kernel {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: max-pool {kernel}/{stride} padding {padding} of {height}x{width}"
        )));
    }
    let (oh, ow) = pool_out_size((height, width), kernel, stride, padding);
    x.expect_len(label, "x", planes * lanes * height * width)?;
    out.expect_len(label, "out", planes * lanes * oh * ow)?;
    let (x, out) = (x.buffer(), out.buffer());
    let params = PoolParams {
        planes: planes as u32,
        in_height: height as u32,
        in_width: width as u32,
        out_height: oh as u32,
        out_width: ow as u32,
        kernel: kernel as u32,
        stride: stride as u32,
        padding: padding as u32,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::MAX_POOL,
        &Defines::new().set("T", if blocked { "vec4<f32>" } else { "f32" }),
        &params,
        &[("x", x), ("out", out)],
        super::grid_1d(planes * oh * ow, 64),
    )
}

pub fn pool_out_size(
    (height, width): (usize, usize),
    kernel: usize,
    stride: usize,
    padding: usize,
) -> (usize, usize) {
    let o = |n: usize| (n + 2 * padding - kernel) / stride + 1;
    (o(height), o(width))
}

/// CPU reference of [`max_pool`].
pub fn max_pool_ref(
    x: &[f32],
    planes: usize,
    (height, width): (usize, usize),
    (kernel, stride, padding): (usize, usize, usize),
) -> Vec<f32> {
    let (oh, ow) = pool_out_size((height, width), kernel, stride, padding);
    let mut out = vec![f32::MIN; planes * oh * ow];
    for pl in 0..planes {
        for y in 0..oh {
            for xx in 0..ow {
                let o = &mut out[(pl * oh + y) * ow + xx];
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        let r = (y * stride + ky) as isize - padding as isize;
                        let c = (xx * stride + kx) as isize - padding as isize;
                        if (0..height as isize).contains(&r) && (0..width as isize).contains(&c) {
                            *o = o.max(x[(pl * height + r as usize) * width + c as usize]);
                        }
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_flag_table_is_the_shaders() {
        super::super::conv::assert_flags_are_the_shaders(
            include_str!("../../shaders/conv2d_params_common.wgsl"),
            &super::FLAGS,
        );
    }

    #[test]
    fn f16_exactness_is_decided_per_value_across_blocks() {
        use super::exact_in_f16;
        // Every finite f16 (subnormals, -0, the largest) widened: exact, over several blocks.
        let halves: Vec<f32> = (0..=u16::MAX)
            .map(half::f16::from_bits)
            .filter(|h| h.is_finite())
            .map(half::f16::to_f32)
            .collect();
        assert!(exact_in_f16(&halves));
        assert!(exact_in_f16(&[]));
        // One value that is not an f16, anywhere (a block's last, the ragged tail): not exact.
        for at in [0, 1023, 1024, 3000, halves.len() - 1] {
            let mut v = halves.clone();
            v[at] = f32::from_bits(v[at].to_bits() ^ 1);
            assert!(!exact_in_f16(&v), "a changed value at {at}");
        }
        assert!(!exact_in_f16(&[0.1]));
        assert!(!exact_in_f16(&[65520.0])); // rounds to infinity in f16
        assert!(!exact_in_f16(&[1e-8])); // below the smallest subnormal
    }
}
