//! The CoMoE and FusionModule kernels, each with its CPU reference: the slots' pooling
//! (`comoe_pool.wgsl`), per-slot linear layers in one dispatch (`slot_linear.wgsl`), the masked
//! gate (`gate.wgsl`), gated sums (`gated_sum.wgsl`), spatial means (`spatial_mean.wgsl`) and the
//! FusionModule's per-frame conv weights (`fusion_weights.wgsl`). The experts' batched dynamic
//! convolution is `ops::conv`; the FusionModule's 1x1 conv and squeeze-excitation are `ops::gemm`.

use crate::error::{Error, Result};
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct MeanParams {
        rows: u32,
        area: u32,
        offset: u32,
        _pad: u32,
    }
}

/// `out[offset + r]` = mean over the `area` cells of row r of `x` [rows, area] (area % 4 == 0).
pub fn spatial_mean(
    ctx: &GpuContext,
    label: &str,
    (x, area): (&Tensor, usize),
    out: &Tensor,
    offset: usize,
) -> Result<Step> {
    if area == 0 || !area.is_multiple_of(4) || !x.len().is_multiple_of(area) {
        return Err(Error::Kernel(format!(
            "{label}: maps of {area} cells, the mean needs a multiple of 4 dividing x"
        )));
    }
    let rows = x.len() / area;
    if out.len() < offset + rows {
        return Err(Error::Kernel(format!(
            "{label}: out `{}` {:?} has no room for {rows} means at {offset}",
            out.name(),
            out.shape()
        )));
    }
    let (x, out) = (x.buffer(), out.buffer());
    let p = MeanParams {
        rows: rows as u32,
        area: area as u32,
        offset: offset as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::SPATIAL_MEAN,
        &Defines::new(),
        &p,
        &[("x", x), ("out", out)],
        [rows.div_ceil(64) as u32, 1, 1],
    )
}

pub fn spatial_mean_ref(x: &[f32], area: usize) -> Vec<f32> {
    x.chunks(area)
        .map(|r| (r.iter().map(|&v| v as f64).sum::<f64>() / area as f64) as f32)
        .collect()
}

/// CoMoE's pooling of a slot map [C, H, W] (`pool_type` in the released config).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pooling {
    /// `dynamic`: a 3-D average pool over (C, H, W) jointly, cubic kernel, no padding.
    Dynamic { kernel: usize, stride: usize },
    /// `static`: adaptive average pooling of H, W to size x size, per channel.
    Static { size: usize },
}

impl Pooling {
    /// The pooled grid (c, y, x) of a [C, H, W] map, `None` where the pool does not fit.
    pub fn output(self, c: usize, h: usize, w: usize) -> Option<[usize; 3]> {
        match self {
            Pooling::Dynamic { kernel, stride } => {
                if kernel == 0 || stride == 0 || kernel > c.min(h).min(w) {
                    return None;
                }
                let n = |d: usize| (d - kernel) / stride + 1;
                Some([n(c), n(h), n(w)])
            }
            Pooling::Static { size } => (size > 0).then_some([c, size, size]),
        }
    }

    /// The half-open ranges of input (c, y, x) that pooled cell (oc, oy, ox) averages.
    fn window(self, o: [usize; 3], out: [usize; 3], dims: [usize; 3]) -> [(usize, usize); 3] {
        match self {
            Pooling::Dynamic { kernel, stride } => o.map(|v| (v * stride, v * stride + kernel)),
            Pooling::Static { .. } => {
                let bin = |i: usize, n: usize, d: usize| (i * d / n, ((i + 1) * d).div_ceil(n));
                [
                    (o[0], o[0] + 1),
                    bin(o[1], out[1], dims[1]),
                    bin(o[2], out[2], dims[2]),
                ]
            }
        }
    }
}

crate::kernel_params! {
    struct PoolParams {
        slots: u32,
        channels: u32,
        height: u32,
        width: u32,
        kernel: u32,
        stride: u32,
        out_c: u32,
        out_h: u32,
        out_w: u32,
        _pad: [u32; 3],
    }
}

/// `z` [L, P] = each slot's map of `x` [L, C, H, W] pooled and flattened (c, y, x); slots whose
/// `cav` is 0 hold zero maps and get z = 0 without a read.
pub fn pool(
    ctx: &GpuContext,
    label: &str,
    pooling: Pooling,
    (x, [slots, c, h, w]): (&Tensor, [usize; 4]),
    cav: &Tensor,
    z: &Tensor,
) -> Result<Step> {
    let out = pooling.output(c, h, w).ok_or_else(|| {
        Error::Kernel(format!(
            "{label}: {pooling:?} does not fit a [{c}, {h}, {w}] map"
        ))
    })?;
    x.expect_len(label, "x", slots * c * h * w)?;
    cav.expect(label, "cav", &[slots])?;
    z.expect_len(label, "z", slots * out.iter().product::<usize>())?;
    let (x, cav, z) = (x.buffer(), cav.buffer(), z.buffer());
    let (kernel, stride, is_static) = match pooling {
        Pooling::Dynamic { kernel, stride } => (kernel, stride, false),
        Pooling::Static { .. } => (0, 0, true),
    };
    let p = PoolParams {
        slots: slots as u32,
        channels: c as u32,
        height: h as u32,
        width: w as u32,
        kernel: kernel as u32,
        stride: stride as u32,
        out_c: out[0] as u32,
        out_h: out[1] as u32,
        out_w: out[2] as u32,
        _pad: [0; 3],
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::COMOE_POOL,
        &Defines::new().set("STATIC", is_static),
        &p,
        &[("x", x), ("cav", cav), ("z", z)],
        [
            (slots * out.iter().product::<usize>()).div_ceil(64) as u32,
            1,
            1,
        ],
    )
}

/// CPU reference of [`pool`], in f64, for every slot (zero maps included).
pub fn pool_ref(pooling: Pooling, x: &[f32], dims: [usize; 3]) -> Vec<f32> {
    let [c, h, w] = dims;
    let out = pooling.output(c, h, w).expect("a pool that fits");
    let mut z = Vec::new();
    for map in x.chunks(c * h * w) {
        for oc in 0..out[0] {
            for oy in 0..out[1] {
                for ox in 0..out[2] {
                    let [(c0, c1), (y0, y1), (x0, x1)] = pooling.window([oc, oy, ox], out, dims);
                    let mut sum = 0.0f64;
                    for ch in c0..c1 {
                        for y in y0..y1 {
                            for xx in x0..x1 {
                                sum += map[(ch * h + y) * w + xx] as f64;
                            }
                        }
                    }
                    z.push((sum / ((c1 - c0) * (y1 - y0) * (x1 - x0)) as f64) as f32);
                }
            }
        }
    }
    z
}

crate::kernel_params! {
    struct SlotLinearParams {
        slots: u32,
        in_dim: u32,
        out_dim: u32,
        relu: u32,
    }
}

/// `out[k]` = (ReLU) `w[k] x[k] + bias[k]` for every slot k in one dispatch: `x` [L, in],
/// `w` [L, out, in] (each slot's layer as PyTorch stores it), `bias` [L, out].
pub fn slot_linear(
    ctx: &GpuContext,
    label: &str,
    x: &Tensor,
    (w, bias): (&Tensor, &Tensor),
    out: &Tensor,
    [slots, out_dim, in_dim]: [usize; 3],
    relu: bool,
) -> Result<Step> {
    x.expect_len(label, "x", slots * in_dim)?;
    w.expect_len(label, "w", slots * out_dim * in_dim)?;
    bias.expect_len(label, "bias", slots * out_dim)?;
    out.expect_len(label, "out", slots * out_dim)?;
    let (x, w, bias, out) = (x.buffer(), w.buffer(), bias.buffer(), out.buffer());
    let p = SlotLinearParams {
        slots: slots as u32,
        in_dim: in_dim as u32,
        out_dim: out_dim as u32,
        relu: relu as u32,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::SLOT_LINEAR,
        &Defines::new(),
        &p,
        &[("x", x), ("w", w), ("bias", bias), ("out", out)],
        [(slots * out_dim).div_ceil(64) as u32, 1, 1],
    )
}

pub fn slot_linear_ref(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    [out_dim, in_dim]: [usize; 2],
    relu: bool,
) -> Vec<f32> {
    let slots = x.len() / in_dim;
    let mut out = Vec::with_capacity(slots * out_dim);
    for k in 0..slots {
        for o in 0..out_dim {
            let row = &w[(k * out_dim + o) * in_dim..][..in_dim];
            let v = bias[k * out_dim + o] as f64
                + row
                    .iter()
                    .zip(&x[k * in_dim..][..in_dim])
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum::<f64>();
            out.push(if relu { v.max(0.0) } else { v } as f32);
        }
    }
    out
}

crate::kernel_params! {
    struct GateParams {
        slots: u32,
        channels: u32,
        fill: f32,
        _pad: u32,
    }
}

/// `gate` `[L]` = softmax(g m + (1 - m) fill) with g = `weight` `pooled` + `bias` and m = `cav`.
pub fn gate(
    ctx: &GpuContext,
    label: &str,
    pooled: &Tensor,
    (weight, bias): (&Tensor, &Tensor),
    cav: &Tensor,
    out: &Tensor,
    fill: f32,
) -> Result<Step> {
    let (slots, channels) = (out.len(), pooled.len());
    if !channels.is_multiple_of(4) {
        return Err(Error::Kernel(format!(
            "{label}: {channels} channels, the gate needs a multiple of 4"
        )));
    }
    weight.expect_len(label, "weight", slots * channels)?;
    bias.expect(label, "bias", &[slots])?;
    cav.expect(label, "cav", &[slots])?;
    let (pooled, weight, bias, cav, out) = (
        pooled.buffer(),
        weight.buffer(),
        bias.buffer(),
        cav.buffer(),
        out.buffer(),
    );
    let p = GateParams {
        slots: slots as u32,
        channels: channels as u32,
        fill,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::GATE,
        &Defines::new(),
        &p,
        &[
            ("pooled", pooled),
            ("weight", weight),
            ("bias", bias),
            ("cav", cav),
            ("gate", out),
        ],
        [1, 1, 1],
    )
}

/// CPU reference of the gate, in f64; `weight` is [L, C] as PyTorch stores it.
pub fn gate_ref(pooled: &[f32], weight: &[f32], bias: &[f32], cav: &[f32], fill: f32) -> Vec<f32> {
    let c = pooled.len();
    let v: Vec<f64> = bias
        .iter()
        .zip(cav)
        .enumerate()
        .map(|(k, (&b, &m))| {
            let g = b as f64
                + (0..c)
                    .map(|i| weight[k * c + i] as f64 * pooled[i] as f64)
                    .sum::<f64>();
            g * m as f64 + (1.0 - m as f64) * fill as f64
        })
        .collect();
    let max = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = v.iter().map(|x| (x - max).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| (x / s) as f32).collect()
}

crate::kernel_params! {
    struct GatedSumParams {
        experts: u32,
        n4: u32,
        residual: u32,
        scale: f32,
    }
}

/// `out` `[n]` = (`base` when `residual`) + `scale` sum_k `gate[k] x[k, :]`, `x` [experts, n],
/// n % 4 == 0.
/// `base` is given exactly for the residual form.
pub fn gated_sum(
    ctx: &GpuContext,
    label: &str,
    (gate, x): (&Tensor, &Tensor),
    base: Option<&Tensor>,
    out: &Tensor,
    scale: f32,
) -> Result<Step> {
    let (experts, n) = (gate.len(), out.len());
    let residual = base.is_some();
    x.expect_len(label, "x", experts * n)?;
    if let Some(b) = base {
        b.expect_len(label, "base", n)?;
    }
    let base = base.map_or(ctx.unused(), |b| b.buffer());
    let (gate, x, out) = (gate.buffer(), x.buffer(), out.buffer());
    if !n.is_multiple_of(4) {
        return Err(Error::Kernel(format!(
            "{label}: {n} values per expert, the sum needs a multiple of 4"
        )));
    }
    let p = GatedSumParams {
        experts: experts as u32,
        n4: (n / 4) as u32,
        residual: residual as u32,
        scale,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::GATED_SUM,
        &Defines::new(),
        &p,
        &[("gate", gate), ("x", x), ("base", base), ("out", out)],
        super::grid_1d(n / 4, 64),
    )
}

pub fn gated_sum_ref(gate: &[f32], x: &[f32], base: Option<&[f32]>, scale: f32) -> Vec<f32> {
    let n = x.len() / gate.len();
    (0..n)
        .map(|j| {
            let s: f64 = gate
                .iter()
                .enumerate()
                .map(|(k, &a)| a as f64 * x[k * n + j] as f64)
                .sum();
            (s * scale as f64 + base.map_or(0.0, |b| b[j] as f64)) as f32
        })
        .collect()
}

crate::kernel_params! {
    struct FusionWeightsParams {
        out_dim: u32,
        slots: u32,
        channels: u32,
        _pad: u32,
    }
}

/// This frame's FusionModule conv weights: `w` [out, (L+1) C] with input block j scaled by
/// `v[j]`, split into `a_slots` [out, used C] (the `used[0]` leading slots, compact) and
/// `a_res` [out, C] (the F_res block).
pub fn fusion_weights(
    ctx: &GpuContext,
    label: &str,
    [out_dim, slots, channels]: [usize; 3],
    (w, v, used): (&Tensor, &Tensor, &Tensor),
    a_slots: &Tensor,
    a_res: &Tensor,
) -> Result<Step> {
    w.expect_len(label, "w", out_dim * (slots + 1) * channels)?;
    v.expect(label, "v", &[slots + 1])?;
    used.expect(label, "used", &[1])?;
    a_slots.expect_len(label, "a_slots", out_dim * slots * channels)?;
    a_res.expect_len(label, "a_res", out_dim * channels)?;
    let (w, v, used, a_slots, a_res) = (
        w.buffer(),
        v.buffer(),
        used.buffer(),
        a_slots.buffer(),
        a_res.buffer(),
    );
    let p = FusionWeightsParams {
        out_dim: out_dim as u32,
        slots: slots as u32,
        channels: channels as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::FUSION_WEIGHTS,
        &Defines::new(),
        &p,
        &[
            ("w", w),
            ("v", v),
            ("used", used),
            ("a_slots", a_slots),
            ("a_res", a_res),
        ],
        super::grid_1d(out_dim * (slots + 1) * channels, 64),
    )
}

/// CPU reference of [`fusion_weights`]: (a_slots [out, used C], a_res [out, C]).
pub fn fusion_weights_ref(
    w: &[f32],
    v: &[f32],
    used: usize,
    slots: usize,
    channels: usize,
) -> (Vec<f32>, Vec<f32>) {
    let row = (slots + 1) * channels;
    let (mut a_slots, mut a_res) = (Vec::new(), Vec::new());
    for r in w.chunks(row) {
        for (j, block) in r.chunks(channels).enumerate() {
            let scaled = block.iter().map(|&x| x * v[j]);
            if j == slots {
                a_res.extend(scaled);
            } else if j < used {
                a_slots.extend(scaled);
            }
        }
    }
    (a_slots, a_res)
}
