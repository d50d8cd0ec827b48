//! 3x3 convolutions (`shaders/conv3x3*.wgsl`): the CoMoE experts (a batch of generated weight
//! sets in one dispatch, padded as the config says) and the decoder and heads (fixed weights,
//! BatchNorm folded; a conv of an x2-upsampled map as four sub-pixel 2x2 convs of the map).

use super::kernels::{choose_measured, push_with_texel_twin, subgroup_size, Candidate};
use super::texels::{static_texels, texels_of};
use super::winograd::{self, conv3x3_winograd, Tile};
use crate::error::Result;
use crate::gpu::{Binding, Defines, GpuContext, ShaderSource, Step, Tensor, TexelFormat};

/// How a convolution reads outside its input, as torch's `F.pad` names the modes (one cell on
/// each side for a 3x3 kernel).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PaddingMode {
    /// Zeros (`constant`, value 0, in torch's terms).
    #[default]
    #[serde(rename = "constant")]
    Zeros,
    /// Mirrored without repeating the edge: the cell left of column 0 is column 1.
    Reflect,
    /// The edge cell repeated.
    Replicate,
    /// Wrapped around: the cell left of column 0 is the last column.
    Circular,
}

impl PaddingMode {
    /// The value of the kernels' flag bits 4-5 (`padded_index` in `conv3x3_common.wgsl`).
    pub(crate) fn code(self) -> u32 {
        match self {
            PaddingMode::Zeros => 0,
            PaddingMode::Reflect => 1,
            PaddingMode::Replicate => 2,
            PaddingMode::Circular => 3,
        }
    }

    /// Where padded index `i` of an axis of length `n` reads, `None` for a zero.
    pub fn index(self, i: isize, n: isize) -> Option<usize> {
        if (0..n).contains(&i) {
            return Some(i as usize);
        }
        let j = match self {
            PaddingMode::Zeros => return None,
            PaddingMode::Reflect if i < 0 => -i,
            PaddingMode::Reflect => 2 * (n - 1) - i,
            PaddingMode::Replicate => i.clamp(0, n - 1),
            PaddingMode::Circular => i.rem_euclid(n),
        };
        Some(j as usize)
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ConvFlags {
    /// Add the input map (needs in == out channels): F_res = F_c + conv(F_c).
    pub residual: bool,
    pub bias: bool,
    pub relu: bool,
    /// Read the input as its nearest x2 upsampling (input is half the output size).
    pub upsample: bool,
    /// What lies outside the input (zeros only with `upsample`).
    pub padding: PaddingMode,
    /// The weights are written per frame (CoMoE's generated kernels): a kernel reading them
    /// from a texel copy refreshes it in its prelude; else it is written once, at build.
    pub per_frame_weights: bool,
}

/// The flag bits of `shaders/conv3x3_common.wgsl`, under its names (the unit test below holds
/// this table to the shader's `const` lines).
pub const FLAGS: [(&str, u32); 5] = [
    ("FLAG_RESIDUAL", 1),
    ("FLAG_BIAS", 2),
    ("FLAG_RELU", 4),
    ("FLAG_UPSAMPLE", 8),
    ("PADDING_SHIFT", 4),
];

impl ConvFlags {
    fn bits(self) -> u32 {
        let t = super::FlagTable(&FLAGS);
        t.bit(self.residual, "FLAG_RESIDUAL")
            | t.bit(self.bias, "FLAG_BIAS")
            | t.bit(self.relu, "FLAG_RELU")
            | t.bit(self.upsample, "FLAG_UPSAMPLE")
            | self.padding.code() << t.get("PADDING_SHIFT")
    }
}

/// `const NAME: u32 = Vu;` lines of a WGSL source, for the tests that hold Rust's flag tables
/// to the shaders'.
pub fn wgsl_u32_consts(text: &str) -> Vec<(String, u32)> {
    text.lines()
        .filter_map(|l| {
            let rest = l.trim().strip_prefix("const ")?;
            let (name, value) = rest.split_once(": u32 = ")?;
            let v = value.trim().trim_end_matches(';').trim_end_matches('u');
            Some((name.to_string(), v.parse().ok()?))
        })
        .collect()
}

/// A kernel family's Rust flag table against the `const` lines of its WGSL (the unit tests).
#[cfg(test)]
pub(crate) fn assert_flags_are_the_shaders(wgsl: &str, table: &[(&str, u32)]) {
    let ours: Vec<(String, u32)> = table.iter().map(|(n, v)| (n.to_string(), *v)).collect();
    assert_eq!(wgsl_u32_consts(wgsl), ours);
}

/// Output vec4 columns per lane and lanes per pixel tile of the implicit-GEMM convs
/// (`conv3x3_subgroup`, `conv2d_subgroup`) for `c4` output vec4s on subgroups of `sg`: two
/// columns, or one where the map has too few channels to fill them; fewer vec4 channels than
/// lanes put lane groups on side-by-side pixel tiles.
pub(crate) fn subgroup_columns(c4: usize, sg: usize) -> (usize, usize) {
    let cols = if c4 >= 2 * sg { 2 } else { 1 };
    let cg = if cols == 1 && c4 < sg && sg.is_multiple_of(c4) {
        c4
    } else {
        sg
    };
    (cols, cg)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_flag_table_is_the_shaders() {
        super::assert_flags_are_the_shaders(
            include_str!("../../shaders/conv3x3_common.wgsl"),
            &super::FLAGS,
        );
    }
}

#[derive(Clone, Copy, Debug)]
pub struct ConvShape {
    /// Weight sets (experts) in one dispatch.
    pub sets: usize,
    pub in_channels: usize,
    /// A multiple of 4 (pad the weights with zero output channels).
    pub out_channels: usize,
    /// Output size.
    pub height: usize,
    pub width: usize,
}

crate::kernel_params! {
    struct Params {
        sets: u32,
        in_channels: u32,
        out_channels: u32,
        height: u32,
        width: u32,
        flags: u32,
        _pad: [u32; 2],
    }
}

/// `out` [K, C_out, H, W] = conv3x3 of `x` with each enabled weight set of `weights`
/// [K, 3, 3, C_in, C_out] (see [`kernel_layout`]; [K, 4, 2, 2, C_in, C_out] with an upsampled
/// input, see [`subpixel_layout`]); `bias` `[C_out]` read when `flags.bias`.
/// Where subgroups are the fast path this is a row-strip stencil for maps of at most 64
/// channels and for upsampled maps (`conv3x3_rows.wgsl`) or an implicit GEMM where C_in is a
/// multiple of 4 (`conv3x3_subgroup.wgsl`), else the direct kernel (`conv3x3.wgsl`).
/// `enabled` `[K]` is written per frame (a set that is off is skipped); the bias is read exactly
/// when one is given.
pub fn conv3x3(
    ctx: &GpuContext,
    label: &str,
    shape: ConvShape,
    flags: ConvFlags,
    x: &Tensor,
    weights: (&Tensor, &Tensor, Option<&Tensor>),
    out: &Tensor,
) -> Result<Step> {
    conv3x3_host(ctx, label, (shape, flags), x, weights, None, out)
}

/// [`conv3x3`] with the weights also on the host (`host`, the same values in the same layout,
/// for static weights): the Winograd candidates (`ops::winograd`) transform them at build (a
/// frame's weights, on the GPU each frame) and are measured beside the direct kernels where
/// they apply.
pub fn conv3x3_host(
    ctx: &GpuContext,
    label: &str,
    (shape, flags): (ConvShape, ConvFlags),
    x: &Tensor,
    (weights, enabled, bias): (&Tensor, &Tensor, Option<&Tensor>),
    host: Option<&[f32]>,
    out: &Tensor,
) -> Result<Step> {
    let flags = ConvFlags {
        bias: bias.is_some(),
        ..flags
    };
    let (in_h, in_w) = if flags.upsample {
        (shape.height / 2, shape.width / 2)
    } else {
        (shape.height, shape.width)
    };
    let taps = if flags.upsample { 16 } else { 9 };
    x.expect_len(label, "x", shape.in_channels * in_h * in_w)?;
    weights.expect_len(
        label,
        "weights",
        shape.sets * taps * shape.in_channels * shape.out_channels,
    )?;
    enabled.expect(label, "enabled", &[shape.sets])?;
    if let Some(b) = bias {
        b.expect(label, "bias", &[shape.out_channels])?;
    }
    out.expect_len(
        label,
        "out",
        shape.sets * shape.out_channels * shape.height * shape.width,
    )?;
    if let Some(host) = host {
        weights.expect_len(label, "host weights", host.len())?;
    }
    let bias_buffer = bias.map_or(ctx.unused(), |b| b.buffer());
    if !shape.out_channels.is_multiple_of(4)
        || (flags.upsample && (!shape.height.is_multiple_of(2) || !shape.width.is_multiple_of(2)))
        || (flags.upsample && flags.padding != PaddingMode::Zeros)
        // Reflecting one cell needs two (torch: padding < size).
        || (flags.padding == PaddingMode::Reflect && (shape.height < 2 || shape.width < 2))
    {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: unsupported convolution {shape:?} {flags:?}"
        )));
    }
    let params = Params {
        sets: shape.sets as u32,
        in_channels: shape.in_channels as u32,
        out_channels: shape.out_channels as u32,
        height: shape.height as u32,
        width: shape.width as u32,
        flags: flags.bits(),
        _pad: [0; 2],
    };
    // Timed with every weight set on (the frame's `enabled` is written per frame, zero at load).
    let trial_enabled = std::cell::OnceCell::new();
    choose_measured(
        ctx,
        "conv3x3",
        &format!("{shape:?} {flags:?}"),
        &candidates_with(ctx, &shape, flags, host.is_some()),
        |kernel, trial| {
            let enabled = if trial {
                trial_enabled.get_or_init(|| {
                    ctx.tensor_from(
                        "conv3x3: every set on",
                        &[shape.sets],
                        &vec![1.0f32; shape.sets],
                    )
                })
            } else {
                enabled
            };
            if let Some(tile) = Tile::of(kernel.kernel) {
                return conv3x3_winograd(
                    ctx,
                    label,
                    tile,
                    (shape, flags),
                    x,
                    (weights, host, enabled, bias),
                    out,
                );
            }
            // The texel kernels' copy of the weights: written now, or by the step's prelude
            // each frame where a frame writes the weights.
            let copy = if !kernel.reads_texels() {
                None
            } else if flags.per_frame_weights {
                let (t, step) = texels_of(ctx, label, weights, TexelFormat::Vec4)?;
                Some((t, Some(step)))
            } else {
                Some((static_texels(ctx, label, weights, TexelFormat::Vec4)?, None))
            };
            let w: Binding = match &copy {
                Some((t, _)) => t.into(),
                None => weights.buffer().into(),
            };
            let bindings = [
                ("x", x.buffer().into()),
                ("weights", w),
                ("enabled", enabled.buffer().into()),
                ("bias", bias_buffer.into()),
                ("out", out.buffer().into()),
            ];
            let step = conv3x3_step(ctx, label, kernel, shape, flags, &params, &bindings)?;
            Ok(match copy {
                Some((_, Some(refresh))) => step.after(vec![refresh]),
                _ => step,
            })
        },
    )
    // Every set on; an upsampled input's output cell takes 4 taps (the sub-pixel form).
    .map(|s| {
        let taps = if flags.upsample { 4 } else { 9 };
        let macs = shape.sets * shape.in_channels * shape.out_channels * taps;
        s.with_flops(2 * (macs * shape.height * shape.width) as u64)
    })
}

/// Output channels and vec4s of a grid row one lane of the row-strip kernel takes: where the
/// map's channels allow, 32 channels (16 upsampled) and one vec4, so that each loaded input
/// value serves that many channels' taps; else at most 8, and two vec4s where the row has a
/// multiple of 8 cells and the input is not upsampled, one otherwise. Measured on lavapipe
/// (`compile_time ab`, Zen 5 EPYC, Mesa 25): 64 -> 32 at 128 x 128 ran 27 % faster on 32
/// channels than on 8 (12.0 against 16.5 ms; compile 0.4-0.7 s against 0.7), the decoder's
/// upsampled convs 3-14 % faster on 16 (compile 0.9 s against 0.7) and 15-20 % on 32, whose
/// compile (1.3-1.7 s) cost the features sample's cold start more than its frames gained.
fn row_layout(out_channels: usize, grid_w: usize, upsample: bool) -> (usize, usize) {
    if upsample && out_channels.is_multiple_of(16) {
        (16, 1)
    } else if !upsample && out_channels.is_multiple_of(32) {
        (32, 1)
    } else if grid_w.is_multiple_of(8) && !upsample {
        (out_channels.min(8), 2)
    } else {
        (out_channels.min(8), 1)
    }
}

/// Whether a grid row's strips of `strips` vec4s are a multiple of the subgroup, so that the
/// row-strip kernel's lanes take their strips' edge vec4s from each other (`HALO`).
fn shared_edges(grid_w: usize, strips: usize, sg: usize) -> bool {
    (grid_w / (4 * strips)).is_multiple_of(sg)
}

/// The step of one conv3x3 kernel (a candidate of [`candidates`]).
fn conv3x3_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    shape: ConvShape,
    flags: ConvFlags,
    params: &Params,
    bindings: &[(&str, Binding)],
) -> Result<Step> {
    let texels = kernel.reads_texels();
    // The cells a kernel walks: the output map, or with an upsampled input the input-sized grid
    // of each output parity (four of them).
    let (grid_h, grid_w, parities) = if flags.upsample {
        (shape.height / 2, shape.width / 2, 4)
    } else {
        (shape.height, shape.width, 1)
    };
    if let Some(sg) = kernel.subgroup {
        let sg = sg as usize;
        let strips = kernel.source().same_file(&ShaderSource::CONV3X3_ROWS);
        if strips {
            // Few layouts, so few pipelines (the cold start compiles each, a second or less on
            // lavapipe since the row loads lost their branch): see `row_layout`. Upsampling,
            // two vec4s ran 1-9 % faster than one on the decoder's maps (Mesa 25, the Zen 5
            // EPYC) but took LLVM 1.8 s to compile against 0.7.
            let (ocb, strips_per_lane) = row_layout(shape.out_channels, grid_w, flags.upsample);
            let weights_per_channel = if flags.upsample { 16 } else { 9 } * ocb / 4;
            return Step::build_bound(
                ctx,
                label,
                kernel.source(),
                &Defines::new()
                    .set("W_TEXELS", texels)
                    .set("SG", sg)
                    .set("OCB", ocb)
                    .set("OC4", ocb / 4)
                    .set("UP", flags.upsample)
                    .set("STRIPS", strips_per_lane)
                    .set("NW", weights_per_channel)
                    .set("WPL", weights_per_channel.div_ceil(sg))
                    .set("WPL_MAX", (16 * ocb / 4).div_ceil(sg))
                    .set("HALO", shared_edges(grid_w, strips_per_lane, sg)),
                params,
                bindings,
                [
                    (grid_h * grid_w / (4 * strips_per_lane)).div_ceil(sg) as u32,
                    shape.out_channels.div_ceil(ocb) as u32,
                    shape.sets as u32,
                ],
            );
        }
        {
            // The implicit GEMM: two vec4 columns per lane, or one where the map has too few
            // channels to fill them; narrow maps (fewer vec4 channels than lanes) put lane
            // groups on side-by-side pixel tiles.
            let c4 = shape.out_channels / 4;
            let (cols, cg) = subgroup_columns(c4, sg);
            // 32 output pixels a tile, 64 vec4 accumulators a lane at two columns: the tile
            // lives in memory (the epilogue indexes it), so its size no longer drives LLVM's
            // register allocation. Two columns at 32 pixels against 16 (`compile_time ab`,
            // Zen 5 EPYC, Mesa 25): 128 -> 64 at 64 x 64 0-16 % faster, upsampled 128 at
            // 64 x 64 10 %, 128 at 32 x 32 7 %, for 0.93 against 0.47 s of compile; 64 pixels
            // ran 13 % faster than 16 but took 2.7 s.
            let rows = 32;
            return Step::build_bound(
                ctx,
                label,
                kernel.source(),
                &Defines::new()
                    .set("W_TEXELS", texels)
                    .set("SG", sg)
                    .set("CG", cg)
                    .set("ROWS", rows)
                    .set("PER_LANE", rows / cg)
                    .set("COLS", cols),
                params,
                bindings,
                [
                    c4.div_ceil(cols * cg) as u32,
                    (grid_h * grid_w).div_ceil(rows * (sg / cg)) as u32,
                    (shape.sets * parities) as u32,
                ],
            );
        }
    }
    Step::build_bound(
        ctx,
        label,
        &ShaderSource::CONV3X3,
        &Defines::new().set("W_TEXELS", false),
        params,
        bindings,
        [
            (shape.height * shape.width).div_ceil(64) as u32,
            (shape.out_channels / 4) as u32,
            shape.sets as u32,
        ],
    )
}

/// Where each weight of the kernels' (ky, kx, in, out_padded) layout comes from in PyTorch's
/// (out, in, ky, kx): `index[new] = Some(old)`, `None` for a padding output channel. Tap-major,
/// so that four consecutive input channels of one tap are four consecutive rows of the
/// implicit GEMM's B.
pub fn kernel_layout(
    in_channels: usize,
    out_channels: usize,
    out_padded: usize,
) -> Vec<Option<usize>> {
    let mut index = vec![None; in_channels * 9 * out_padded];
    for o in 0..out_channels {
        for i in 0..in_channels {
            for t in 0..9 {
                index[(t * in_channels + i) * out_padded + o] = Some((o * in_channels + i) * 9 + t);
            }
        }
    }
    index
}

/// Conv weights [out, in, 3, 3] and bias to the kernel's layout, `out` padded to a multiple of 4:
/// [3, 3, in, out] taps, or with `upsample` the sub-pixel layout of [`subpixel_layout`].
pub fn conv_weights_for_kernel(
    w: &[f32],
    bias: &[f32],
    in_channels: usize,
    out_channels: usize,
    upsample: bool,
) -> (Vec<f32>, Vec<f32>) {
    let padded = out_channels.next_multiple_of(4);
    let weights = if upsample {
        subpixel_layout(w, in_channels, out_channels, padded)
    } else {
        kernel_layout(in_channels, out_channels, padded)
            .into_iter()
            .map(|i| i.map_or(0.0, |i| w[i]))
            .collect()
    };
    let mut b = bias.to_vec();
    b.resize(padded, 0.0);
    (weights, b)
}

/// A 3x3 conv of a nearest x2 upsampled map, as four 2x2 convs of the map itself, one per
/// output parity (py, px): output row 2i + py, tap ky reads upsampled row 2i + py + ky - 1, which
/// is input row i + floor((py + ky - 1) / 2), so for py = 0 tap 0 reads row i - 1 and taps 1, 2
/// both read row i (for py = 1: taps 0, 1 row i, tap 2 row i + 1). Taps that read the same input
/// cell are summed here, once; the zero padding of the upsampled map is exactly the zero padding
/// of the input. 16 instead of 36 multiply-adds per (in, out) pair and output cell.
/// Layout [py, px, ty, tx, in, out_padded]; tap (ty, tx) reads input offset (py - 1 + ty, px - 1 + tx).
pub fn subpixel_layout(
    w: &[f32],
    in_channels: usize,
    out_channels: usize,
    out_padded: usize,
) -> Vec<f32> {
    let mut folded = vec![0.0f64; 16 * in_channels * out_padded];
    for o in 0..out_channels {
        for i in 0..in_channels {
            for (ky, kx) in (0..3).flat_map(|ky| (0..3).map(move |kx| (ky, kx))) {
                let v = w[((o * in_channels + i) * 3 + ky) * 3 + kx] as f64;
                for (py, px) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    // The input offset floor((py + ky - 1) / 2), shifted by 1 - py to 0 or 1.
                    let ty = (py + ky).div_ceil(2) - py;
                    let tx = (px + kx).div_ceil(2) - px;
                    let t = ((py * 2 + px) * 2 + ty) * 2 + tx;
                    folded[(t * in_channels + i) * out_padded + o] += v;
                }
            }
        }
    }
    folded.into_iter().map(|v| v as f32).collect()
}

/// The kernels that can run a 3x3 conv of `shape` with `flags` on `ctx`, preferred first.
/// Row strips where each loaded input value serves every tap: maps with few channels for their
/// size (the decoder's last stages, the heads) and convs of upsampled maps, zero padding and
/// no residual (measured on lavapipe: 1.2-2.2x the implicit GEMM on those, 1.1x at 128
/// channels upsampled), and wider maps whose rows' strips share their edges; the implicit GEMM
/// where C_in is a multiple of 4; the direct kernel.
pub fn candidates(ctx: &GpuContext, shape: &ConvShape, flags: ConvFlags) -> Vec<Candidate> {
    candidates_with(ctx, shape, flags, false)
}

/// [`candidates`], and where [`winograd::applies`] (the weights on the host where `host`), the
/// Winograd convs F(2x2, 3x3) and F(4x4, 3x3) after the direct kernels of their family (so the
/// rule keeps those): on subgroups where the GEMMs run there.
pub fn candidates_with(
    ctx: &GpuContext,
    shape: &ConvShape,
    flags: ConvFlags,
    host: bool,
) -> Vec<Candidate> {
    let mut list = Vec::new();
    let winograd = winograd::applies(shape, flags, host);
    let tiles = [Tile::F2, Tile::F4];
    if let Some(sg) = subgroup_size(ctx) {
        let grid_w = if flags.upsample {
            shape.width / 2
        } else {
            shape.width
        };
        // Wider maps too where the strips share their edges: 128 -> 64 at 64 x 64 ran 12.2
        // against 13.3 ms on the implicit GEMM (`compile_time ab`, Zen 5 EPYC, Mesa 25).
        let strips = !flags.residual
            && flags.padding == PaddingMode::Zeros
            && grid_w.is_multiple_of(4)
            && (flags.upsample
                || (shape.in_channels <= 64 && shape.out_channels <= 64)
                || shared_edges(
                    grid_w,
                    row_layout(shape.out_channels, grid_w, false).1,
                    sg as usize,
                ));
        // Each first with the weights from their texel copy where it fits: on lavapipe the
        // implicit GEMM then ran the decoder's 128 -> 128 at 32 x 32 in 10.3 against 15.0 ms and
        // 128 -> 64 at 64 x 64 in 21.5 against 29.0 (`examples/compile_time ab`, Zen 5 EPYC,
        // Mesa 25) and compiled in three quarters of the time.
        let taps = if flags.upsample { 16 } else { 9 };
        let fit = ctx.texels_fit(shape.sets * taps * shape.in_channels * shape.out_channels / 4);
        if strips {
            let rows = Candidate::subgroup(ShaderSource::CONV3X3_ROWS.name, sg);
            push_with_texel_twin(&mut list, rows, fit);
        }
        if shape.in_channels.is_multiple_of(4) {
            let gemm = Candidate::subgroup(ShaderSource::CONV3X3_SUBGROUP.name, sg);
            push_with_texel_twin(&mut list, gemm, fit);
        }
        if winograd {
            list.extend(tiles.map(|t| Candidate::subgroup(t.source().name, sg)));
        }
    }
    list.push(Candidate::portable(ShaderSource::CONV3X3.name));
    if winograd && subgroup_size(ctx).is_none() {
        list.extend(tiles.map(|t| Candidate::portable(t.source().name)));
    }
    list
}

/// CPU reference: plain 3x3 convolution in PyTorch's layout, `w` [K, C_out, C_in, 3, 3],
/// `x` [C_in, h, w] (half size when upsampling).
#[allow(clippy::too_many_arguments)]
pub fn conv3x3_ref(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    enabled: &[f32],
    in_channels: usize,
    out_channels: usize,
    height: usize,
    width: usize,
    flags: ConvFlags,
) -> Vec<f32> {
    let s = flags.upsample as usize;
    let (in_w, in_area) = (width >> s, (height >> s) * (width >> s));
    let area = height * width;
    let mut out = vec![0.0f32; enabled.len() * out_channels * area];
    for (k, &on) in enabled.iter().enumerate() {
        for o in 0..out_channels {
            for r in 0..height {
                for c in 0..width {
                    let mut v = 0.0f64;
                    if on != 0.0 {
                        v = bias.map_or(0.0, |b| b[o] as f64);
                        for i in 0..in_channels {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let pad = flags.padding;
                                    let rr =
                                        pad.index(r as isize + ky as isize - 1, height as isize);
                                    let cc =
                                        pad.index(c as isize + kx as isize - 1, width as isize);
                                    if let (Some(rr), Some(cc)) = (rr, cc) {
                                        let src = (rr >> s) * in_w + (cc >> s);
                                        let wi = (((k * out_channels + o) * in_channels + i) * 3
                                            + ky)
                                            * 3
                                            + kx;
                                        v += w[wi] as f64 * x[i * in_area + src] as f64;
                                    }
                                }
                            }
                        }
                    }
                    if flags.relu {
                        v = v.max(0.0);
                    }
                    if flags.residual {
                        v += x[o * area + r * width + c] as f64;
                    }
                    out[(k * out_channels + o) * area + r * width + c] = v as f32;
                }
            }
        }
    }
    out
}
