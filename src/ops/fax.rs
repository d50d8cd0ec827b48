//! The small kernels of FAX (the camera encoder's cross-view transformer): a standalone
//! BatchNorm + ReLU (`shaders/bn_relu.wgsl`), PixelUnshuffle (`shaders/pixel_unshuffle.wgsl`)
//! and the camera-relative embeddings (`shaders/camera_embed.wgsl`), each with its CPU reference.

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, Layout, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct BnParams {
        total: u32,
        area: u32,
        channels: u32,
        _pad: u32,
    }
}

/// `out = ReLU(x * scale[c] + shift[c])` over maps [batch, C, area], channel-first or
/// channel-blocked ([`super::conv2d::to_blocked`]) as `x` is (`out` the same layout).
pub fn bn_relu(
    ctx: &GpuContext,
    label: &str,
    (batch, channels, area): (usize, usize, usize),
    x: &Tensor,
    (scale, shift): (&Tensor, &Tensor),
    out: &Tensor,
) -> Result<Step> {
    let total = batch * channels * area;
    let blocked = x.layout() == Layout::ChannelBlocked;
    x.expect_len(label, "x", total)?;
    out.expect_len(label, "out", total)?;
    scale.expect(label, "scale", &[channels])?;
    shift.expect(label, "shift", &[channels])?;
    let (x, scale, shift, out) = (x.buffer(), scale.buffer(), shift.buffer(), out.buffer());
    let params = BnParams {
        total: total as u32,
        area: area as u32,
        channels: channels as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::BN_RELU,
        &Defines::new().set("BLOCKED", blocked),
        &params,
        &[("x", x), ("scale", scale), ("shift", shift), ("out", out)],
        super::grid_1d(total, 64),
    )
}

pub fn bn_relu_ref(
    x: &[f32],
    channels: usize,
    area: usize,
    scale: &[f32],
    shift: &[f32],
) -> Vec<f32> {
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let c = (i / area) % channels;
            (v as f64 * scale[c] as f64 + shift[c] as f64).max(0.0) as f32
        })
        .collect()
}

crate::kernel_params! {
    struct UnshuffleParams {
        batch: u32,
        channels: u32,
        height: u32,
        width: u32,
    }
}

/// torch's PixelUnshuffle(2) of `x` [batch, C, H, W] (H, W even) into `out` [batch, 4C, H/2, W/2].
pub fn pixel_unshuffle(
    ctx: &GpuContext,
    label: &str,
    (batch, channels, height, width): (usize, usize, usize, usize),
    x: &Tensor,
    out: &Tensor,
) -> Result<Step> {
    if !height.is_multiple_of(2) || !width.is_multiple_of(2) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: PixelUnshuffle(2) of a {height} x {width} map: the sides must be even"
        )));
    }
    x.expect_len(label, "x", batch * channels * height * width)?;
    out.expect_len(label, "out", batch * channels * height * width)?;
    let (x, out) = (x.buffer(), out.buffer());
    let params = UnshuffleParams {
        batch: batch as u32,
        channels: channels as u32,
        height: height as u32,
        width: width as u32,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::PIXEL_UNSHUFFLE,
        &Defines::new(),
        &params,
        &[("x", x), ("out", out)],
        super::grid_1d(batch * channels * height * width, 64),
    )
}

pub fn pixel_unshuffle_ref(
    x: &[f32],
    (batch, channels, height, width): (usize, usize, usize, usize),
) -> Vec<f32> {
    let (h2, w2) = (height / 2, width / 2);
    let mut out = vec![0.0; x.len()];
    for b in 0..batch {
        for c in 0..channels {
            for y in 0..height {
                for xx in 0..width {
                    let co = c * 4 + (y % 2) * 2 + xx % 2;
                    out[((b * 4 * channels + co) * h2 + y / 2) * w2 + xx / 2] =
                        x[((b * channels + c) * height + y) * width + xx];
                }
            }
        }
    }
    out
}

crate::kernel_params! {
    struct ShuffleParams {
        batch: u32,
        channels: u32,
        scale: u32,
        height: u32,
        width: u32,
        total: u32,
        offset: u32,
        _pad0: u32,
    }
}

/// Where [`pixel_shuffle`] writes: output channels `offset..offset + C` of a map of `total`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChannelRange {
    pub total: usize,
    pub offset: usize,
}

/// torch's PixelShuffle(`scale`) of `x` [batch, C scale^2, H, W] into channels
/// `range.offset..+C` of `out` [batch, range.total, scale H, scale W] (the LiDAR backbone's
/// transposed convs of kernel = stride, after their 1x1 conv).
pub fn pixel_shuffle(
    ctx: &GpuContext,
    label: &str,
    (batch, channels, height, width): (usize, usize, usize, usize),
    scale: usize,
    range: ChannelRange,
    x: &Tensor,
    out: &Tensor,
) -> Result<Step> {
    if range.offset + channels > range.total || scale == 0 {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: channels {}..{} of a {}-channel map, scale {scale}",
            range.offset,
            range.offset + channels,
            range.total
        )));
    }
    let area = height * width * scale * scale;
    x.expect_len(label, "x", batch * channels * area)?;
    out.expect_len(label, "out", batch * range.total * area)?;
    let params = ShuffleParams {
        batch: batch as u32,
        channels: channels as u32,
        scale: scale as u32,
        height: height as u32,
        width: width as u32,
        total: range.total as u32,
        offset: range.offset as u32,
        _pad0: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::PIXEL_SHUFFLE,
        &Defines::new(),
        &params,
        &[("x", x.buffer()), ("out", out.buffer())],
        super::grid_1d(batch * channels * area, 64),
    )
}

/// The CPU reference of [`pixel_shuffle`]: the output range's values, [batch, C, sH, sW].
pub fn pixel_shuffle_ref(
    x: &[f32],
    (batch, channels, height, width): (usize, usize, usize, usize),
    s: usize,
) -> Vec<f32> {
    let (ho, wo) = (height * s, width * s);
    let mut out = vec![0.0; x.len()];
    for b in 0..batch {
        for c in 0..channels {
            for y in 0..ho {
                for xx in 0..wo {
                    let ci = (c * s + y % s) * s + xx % s;
                    out[((b * channels + c) * ho + y) * wo + xx] =
                        x[((b * channels * s * s + ci) * height + y / s) * width + xx / s];
                }
            }
        }
    }
    out
}

/// The flag bits of `shaders/camera_embed.wgsl` (a unit test holds this table to its lines).
pub const EMBED_FLAGS: [(&str, u32); 3] = [
    ("FLAG_SHARED_DIRS", 1),
    ("FLAG_TOKEN_MAJOR", 2),
    ("FLAG_BIAS", 4),
];

/// What a camera embedding computes and where it writes (see `shaders/camera_embed.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EmbedShape {
    /// Cameras (all agents').
    pub groups: usize,
    pub pixels: usize,
    pub dim: usize,
    /// Entries of each cell's direction vector: 4 (image plane) or 2 (BEV grid).
    pub inputs: usize,
    /// One direction set for all groups (the BEV grid) rather than one per group.
    pub shared_dirs: bool,
    /// Token-major output plus `base[g / base_div]`; channel-first without.
    pub token_major: Option<usize>,
}

crate::kernel_params! {
    struct EmbedParams {
        groups: u32,
        pixels: u32,
        dim: u32,
        inputs: u32,
        base_div: u32,
        flags: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// What a camera embedding reads, by name (see [`camera_embed`]).
pub struct EmbedInputs<'a> {
    /// Each cell's direction [groups or 1 (shared), pixels, inputs].
    pub dirs: &'a Tensor,
    /// [dim, 4] as [`embed_weights`] lays them out.
    pub weights: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    /// The camera centres' embedding [groups, dim].
    pub cam: &'a Tensor,
    /// What a token-major embedding is added onto, [groups / base_div, pixels, dim]: given
    /// exactly when the shape is token-major.
    pub base: Option<&'a Tensor>,
}

/// The normalised embedding `W dir + bias - cam[g]` of every (group, cell); see
/// [`EmbedShape`], written to `out` ([groups, dim, pixels], or token-major [groups, pixels, dim]
/// plus `base`).
pub fn camera_embed(
    ctx: &GpuContext,
    label: &str,
    shape: EmbedShape,
    inputs: EmbedInputs<'_>,
    out: &Tensor,
) -> Result<Step> {
    if !(1..=4).contains(&shape.inputs) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: an embedding of {}-vectors (1 to 4)",
            shape.inputs
        )));
    }
    let (g, px, d) = (shape.groups, shape.pixels, shape.dim);
    let dir_groups = if shape.shared_dirs { 1 } else { g };
    inputs
        .dirs
        .expect_len(label, "dirs", dir_groups * px * shape.inputs)?;
    inputs.weights.expect_len(label, "weights", d * 4)?;
    if let Some(b) = inputs.bias {
        b.expect(label, "bias", &[d])?;
    }
    inputs.cam.expect_len(label, "cam", g * d)?;
    match (shape.token_major, inputs.base) {
        (Some(div), Some(base)) => base.expect_len(label, "base", g / div.max(1) * px * d)?,
        (None, None) => {}
        _ => {
            return Err(crate::error::Error::Kernel(format!(
                "{label}: a base map is given exactly for a token-major embedding"
            )))
        }
    }
    out.expect_len(label, "out", g * px * d)?;
    let t = super::FlagTable(&EMBED_FLAGS);
    let params = EmbedParams {
        groups: g as u32,
        pixels: px as u32,
        dim: d as u32,
        inputs: shape.inputs as u32,
        base_div: shape.token_major.unwrap_or(1).max(1) as u32,
        flags: t.bit(shape.shared_dirs, "FLAG_SHARED_DIRS")
            | t.bit(shape.token_major.is_some(), "FLAG_TOKEN_MAJOR")
            | t.bit(inputs.bias.is_some(), "FLAG_BIAS"),
        _pad0: 0,
        _pad1: 0,
    };
    let unused = ctx.unused();
    Step::build(
        ctx,
        label,
        &ShaderSource::CAMERA_EMBED,
        &Defines::new(),
        &params,
        &[
            ("dirs", inputs.dirs.buffer()),
            ("weights", inputs.weights.buffer()),
            ("bias", inputs.bias.map_or(unused, |b| b.buffer())),
            ("cam", inputs.cam.buffer()),
            ("base", inputs.base.map_or(unused, |b| b.buffer())),
            ("out", out.buffer()),
        ],
        super::grid_1d(g * px, 64),
    )
}

/// `bev_embed(grid)`, `[pixels, dim]`: the 1x1 conv `weights` `[dim, K]` and `bias` `[dim]`
/// over each cell's K-vector `grid` `[pixels, K]`, in f64 rounded once (for [`bev_query_proj`]).
pub fn bev_embed_table(weights: &[f32], bias: &[f32], grid: &[f32], dim: usize) -> Vec<f32> {
    let k = weights.len() / dim.max(1);
    grid.chunks_exact(k.max(1))
        .flat_map(|cell| {
            (0..dim).map(move |c| {
                let dot: f64 = (0..k)
                    .map(|j| weights[c * k + j] as f64 * cell[j] as f64)
                    .sum();
                (dot + bias[c] as f64) as f32
            })
        })
        .collect()
}

/// FAX's BEV queries `normalise(table[pix] - cam[g]) + base[g / base_div, pix]`, token-major
/// `[groups, pixels, dim]`, in f64: what [`camera_embed`] makes from the BEV grid (shared, with
/// a bias, token-major) with the grid's embedding `table` `[pixels, dim]` ([`bev_embed_table`]);
/// the engine never makes them, [`bev_query_proj`] projects them from their parts.
pub fn bev_query_ref(
    (groups, pixels, dim, base_div): (usize, usize, usize, usize),
    table: &[f32],
    cam: &[f32],
    base: &[f32],
) -> Vec<f32> {
    let mut out = vec![0.0f32; groups * pixels * dim];
    for g in 0..groups {
        for p in 0..pixels {
            let e: Vec<f64> = (0..dim)
                .map(|c| table[p * dim + c] as f64 - cam[g * dim + c] as f64)
                .collect();
            let inv = 1.0 / (e.iter().map(|v| v * v).sum::<f64>().sqrt() + 1e-7);
            for c in 0..dim {
                let b = base[((g / base_div) * pixels + p) * dim + c] as f64;
                out[(g * pixels + p) * dim + c] = (e[c] * inv + b) as f32;
            }
        }
    }
    out
}

crate::kernel_params! {
    struct BevQueryProjParams {
        groups: u32,
        pixels: u32,
        dim4: u32,
        inner4: u32,
        bases: u32,
        eps: f32,
        pcam_at: u32,
        _pad0: u32,
    }
}

/// `to_q` (a LayerNorm then a linear layer) of the BEV queries of [`bev_query_ref`], `out`
/// `[groups, pixels, inner]`, without making the queries: from the table, the cameras and the
/// base as it takes them, their projections by `W gamma` (`ptable` [pixels, inner] made at
/// load by [`bev_query_proj_tables`], `pcam` [groups, inner] per frame by [`project_rows`],
/// from element `pcam.1` of its buffer on: it may follow the cameras in theirs),
/// `pbase` = `base W gamma^T` [groups / base_div, pixels, inner] (one product over the cells,
/// where the queries' would be over cells x cameras), and `affine` [2, inner] (`W gamma 1`,
/// then `W beta + b`). `dim` and `inner` multiples of 4; `eps` the LayerNorm's.
#[allow(clippy::too_many_arguments)]
pub fn bev_query_proj(
    ctx: &GpuContext,
    label: &str,
    (groups, pixels, dim, base_div): (usize, usize, usize, usize),
    (inner, eps): (usize, f32),
    (table, cam, base): (&Tensor, &Tensor, &Tensor),
    (ptable, pcam, pbase, affine): (&Tensor, (&Tensor, usize), &Tensor, &Tensor),
    out: &Tensor,
) -> Result<Step> {
    let (pcam, pcam_at) = pcam;
    if dim % 4 != 0 || inner % 4 != 0 || pcam_at % 4 != 0 || base_div == 0 || groups % base_div != 0
    {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: projected BEV queries of width {dim} to {inner} (multiples of 4) for {groups} cameras in groups of {base_div}"
        )));
    }
    let bases = groups / base_div;
    table.expect_len(label, "table", pixels * dim)?;
    cam.expect_len(label, "cam", groups * dim)?;
    base.expect_len(label, "base", bases * pixels * dim)?;
    ptable.expect_len(label, "ptable", pixels * inner)?;
    pcam.expect_len(label, "pcam", pcam_at + groups * inner)?;
    pbase.expect_len(label, "pbase", bases * pixels * inner)?;
    affine.expect_len(label, "affine", 2 * inner)?;
    out.expect_len(label, "out", groups * pixels * inner)?;
    let params = BevQueryProjParams {
        groups: groups as u32,
        pixels: pixels as u32,
        dim4: (dim / 4) as u32,
        inner4: (inner / 4) as u32,
        bases: bases as u32,
        eps,
        pcam_at: (pcam_at / 4) as u32,
        _pad0: 0,
    };
    let step = Step::build(
        ctx,
        label,
        &ShaderSource::BEV_QUERY_PROJ,
        &Defines::new().set("GPB", base_div),
        &params,
        &[
            ("table", table.buffer()),
            ("cam", cam.buffer()),
            ("base", base.buffer()),
            ("ptable", ptable.buffer()),
            ("pcam", pcam.buffer()),
            ("pbase", pbase.buffer()),
            ("affine", affine.buffer()),
            ("out", out.buffer()),
        ],
        super::grid_1d(bases * pixels, 64),
    )?;
    // The sums over the width and the output's affine combination.
    Ok(step.with_flops((groups * pixels * (10 * dim + 6 * inner)) as u64))
}

/// `W gamma` for `w` `[inner, dim]` and the LayerNorm's `gamma` `[dim]` (each input column scaled),
/// rounded once to f32: the one product every part of [`bev_query_proj`]'s inputs is made by
/// (the table's and the cameras' projections here, the BEV map's by the GPU's GEMM).
pub fn w_gamma(w: &[f32], gamma: &[f32]) -> Vec<f32> {
    let dim = gamma.len().max(1);
    w.iter()
        .enumerate()
        .map(|(i, &v)| (v as f64 * gamma[i % dim] as f64) as f32)
        .collect()
}

/// `rows` [n, dim] times `wg^T` for `wg` = [`w_gamma`] [inner, dim]: [n, inner], in f64
/// rounded once (what [`bev_query_proj`] takes as `ptable`, and `pcam` per frame). Split over
/// the cores: the table's projection at load is 16384 x 128 x 128 multiply-adds (0.1 s on one).
pub fn project_rows(rows: &[f32], wg: &[f32], dim: usize) -> Vec<f32> {
    let dim = dim.max(1);
    let inner = wg.len() / dim;
    let project = |rows: &[f32], out: &mut [f32]| {
        for (row, o) in rows
            .chunks_exact(dim)
            .zip(out.chunks_exact_mut(inner.max(1)))
        {
            for (j, o) in o.iter_mut().enumerate() {
                let dot: f64 = wg[j * dim..(j + 1) * dim]
                    .iter()
                    .zip(row)
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum();
                *o = dot as f32;
            }
        }
    };
    let n = rows.len() / dim;
    let mut out = vec![0.0f32; n * inner];
    let parts = std::thread::available_parallelism()
        .map_or(1, |p| p.get())
        .min(n.div_ceil(1024).max(1));
    if parts == 1 {
        // The cameras' few rows, per frame: no thread.
        project(rows, &mut out);
        return out;
    }
    let per = n.div_ceil(parts).max(1);
    std::thread::scope(|scope| {
        for (rows, out) in rows
            .chunks(per * dim)
            .zip(out.chunks_mut(per * inner.max(1)))
        {
            scope.spawn(|| project(rows, out));
        }
    });
    out
}

/// What [`bev_query_proj`] takes from the weights: `ptable` (the table's rows by `wg` =
/// [`w_gamma`], [`project_rows`]) and `affine` (`wg 1`, then `W beta + b`), for `w` [inner, dim].
pub fn bev_query_proj_tables(
    table: &[f32],
    (w, wg): (&[f32], &[f32]),
    beta: &[f32],
    bias: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>) {
    let dim = beta.len().max(1);
    let inner = w.len() / dim;
    let ptable = project_rows(table, wg, dim);
    let mut affine = vec![0.0f32; 2 * inner];
    for j in 0..inner {
        let row = j * dim..(j + 1) * dim;
        let g: f64 = wg[row.clone()].iter().map(|&a| a as f64).sum();
        let c: f64 = w[row]
            .iter()
            .zip(beta)
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum::<f64>()
            + bias.map_or(0.0, |b| b[j] as f64);
        affine[j] = g as f32;
        affine[inner + j] = c as f32;
    }
    (ptable, affine)
}

/// CPU reference of [`bev_query_proj`] the way the official module computes it: the queries
/// ([`bev_query_ref`]), LayerNorm, the linear layer (`w` [inner, dim], `bias`), in f64.
#[allow(clippy::too_many_arguments)]
pub fn bev_query_proj_ref(
    shape: (usize, usize, usize, usize),
    (table, cam, base): (&[f32], &[f32], &[f32]),
    (gamma, beta, eps): (&[f32], &[f32], f32),
    w: &[f32],
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let dim = shape.2;
    let inner = w.len() / dim;
    let q = bev_query_ref(shape, table, cam, base);
    let normed = super::layer_norm::layer_norm_ref(&q, gamma, beta, dim, eps);
    normed
        .chunks_exact(dim)
        .flat_map(|row| {
            (0..inner).map(move |j| {
                let dot: f64 = w[j * dim..(j + 1) * dim]
                    .iter()
                    .zip(row)
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum();
                (dot + bias.map_or(0.0, |b| b[j] as f64)) as f32
            })
        })
        .collect()
}

/// A 1x1 conv's weight [dim, K] as the kernel reads it: one vec4 per channel, K padded to 4.
pub fn embed_weights(w: &[f32], dim: usize, inputs: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; dim * 4];
    for c in 0..dim {
        out[c * 4..c * 4 + inputs].copy_from_slice(&w[c * inputs..(c + 1) * inputs]);
    }
    out
}

/// CPU reference of [`camera_embed`] (`weights` [dim, K]), in f64.
pub fn camera_embed_ref(
    shape: EmbedShape,
    dirs: &[f32],
    weights: &[f32],
    bias: &[f32],
    cam: &[f32],
    base: &[f32],
) -> Vec<f32> {
    let (g_n, px, d, k) = (shape.groups, shape.pixels, shape.dim, shape.inputs);
    let mut out = vec![0.0f32; g_n * px * d];
    for g in 0..g_n {
        for p in 0..px {
            let dir = &dirs[((if shape.shared_dirs { 0 } else { g }) * px + p) * k..][..k];
            let e: Vec<f64> = (0..d)
                .map(|c| {
                    (0..k)
                        .map(|j| weights[c * k + j] as f64 * dir[j] as f64)
                        .sum::<f64>()
                        + bias[c] as f64
                        - cam[g * d + c] as f64
                })
                .collect();
            let norm = e.iter().map(|v| v * v).sum::<f64>().sqrt() + 1e-7;
            for c in 0..d {
                let v = e[c] / norm;
                match shape.token_major {
                    Some(div) => {
                        out[(g * px + p) * d + c] =
                            (v + base[((g / div) * px + p) * d + c] as f64) as f32
                    }
                    None => out[(g * d + c) * px + p] = v as f32,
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
            include_str!("../../shaders/camera_embed.wgsl"),
            &super::EMBED_FLAGS,
        );
    }
}
