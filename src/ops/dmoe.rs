//! The DMoE kernels: spatial pooling (`spatial_mean.wgsl`), the gate (`gate.wgsl`), gated sums
//! (`gated_sum.wgsl`) and the per-channel affine of channel attention and BatchNorm
//! (`channel_affine.wgsl`), each with its CPU reference. The experts' batched dynamic
//! convolution is `ops::conv`.

use bytemuck::{Pod, Zeroable};

use crate::gpu::{Defines, GpuContext, ShaderSource, Step};
use crate::Result;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params4 {
    a: u32,
    b: u32,
    c: u32,
    d: u32,
}

fn params(ctx: &GpuContext, label: &str, v: [u32; 4]) -> wgpu::Buffer {
    ctx.uniform(
        label,
        &Params4 {
            a: v[0],
            b: v[1],
            c: v[2],
            d: v[3],
        },
    )
}

/// `out` [rows] = mean over `area` cells of each row of `x` [rows, area] (area a multiple of 4).
pub fn spatial_mean(
    ctx: &GpuContext,
    label: &str,
    x: &wgpu::Buffer,
    out: &wgpu::Buffer,
    rows: usize,
    area: usize,
) -> Result<Step> {
    debug_assert_eq!(area % 4, 0);
    let p = params(ctx, label, [rows as u32, area as u32, 0, 0]);
    Step::new(
        ctx,
        label,
        &ShaderSource::SPATIAL_MEAN,
        &Defines::new(),
        &[&p, x, out],
        [rows.div_ceil(64) as u32, 1, 1],
    )
}

pub fn spatial_mean_ref(x: &[f32], area: usize) -> Vec<f32> {
    x.chunks(area)
        .map(|r| (r.iter().map(|&v| v as f64).sum::<f64>() / area as f64) as f32)
        .collect()
}

/// `gate` [L] = softmax over real slots of softmax(W pooled + b) (the paper's double softmax):
/// two dispatches, see `shaders/gate.wgsl`.
#[allow(clippy::too_many_arguments)]
pub fn gate(
    ctx: &GpuContext,
    label: &str,
    pooled: &wgpu::Buffer,
    weight: &wgpu::Buffer,
    bias: &wgpu::Buffer,
    cav: &wgpu::Buffer,
    out: &wgpu::Buffer,
    slots: usize,
    channels: usize,
) -> Result<[Step; 2]> {
    if !channels.is_multiple_of(4) {
        return Err(crate::Error::Config(format!(
            "{label}: {channels} channels, the gate needs a multiple of 4"
        )));
    }
    let p = params(ctx, label, [slots as u32, channels as u32, 0, 0]);
    let stage = |n: u32, name: &str| {
        Step::new(
            ctx,
            name,
            &ShaderSource::GATE,
            &Defines::new().set("STAGE", n),
            &[&p, pooled, weight, bias, cav, out],
            [1, 1, 1],
        )
    };
    Ok([stage(1, label)?, stage(2, &format!("{label}.masked"))?])
}

/// CPU reference of the gate, in f64; `weight` is [L, C] as PyTorch stores it.
pub fn gate_ref(pooled: &[f32], weight: &[f32], bias: &[f32], cav: &[f32]) -> Vec<f32> {
    let c = pooled.len();
    let g: Vec<f64> = bias
        .iter()
        .enumerate()
        .map(|(k, &b)| {
            b as f64
                + (0..c)
                    .map(|i| weight[k * c + i] as f64 * pooled[i] as f64)
                    .sum::<f64>()
        })
        .collect();
    let softmax = |v: &[f64]| {
        let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = v.iter().map(|x| (x - m).exp()).collect();
        let s: f64 = e.iter().sum();
        e.into_iter().map(|x| x / s).collect::<Vec<f64>>()
    };
    let a = softmax(&g);
    let masked: Vec<f64> = a
        .iter()
        .zip(cav)
        .map(|(&x, &m)| if m != 0.0 { x } else { f64::NEG_INFINITY })
        .collect();
    softmax(&masked).into_iter().map(|x| x as f32).collect()
}

/// `out` [n] = (`base` when `residual`) + sum_k gate[k] x[k, :], `x` [experts, n], n % 4 == 0.
#[allow(clippy::too_many_arguments)]
pub fn gated_sum(
    ctx: &GpuContext,
    label: &str,
    gate: &wgpu::Buffer,
    x: &wgpu::Buffer,
    base: &wgpu::Buffer,
    out: &wgpu::Buffer,
    experts: usize,
    n: usize,
    residual: bool,
) -> Result<Step> {
    debug_assert_eq!(n % 4, 0);
    let p = params(
        ctx,
        label,
        [experts as u32, (n / 4) as u32, residual as u32, 0],
    );
    Step::new(
        ctx,
        label,
        &ShaderSource::GATED_SUM,
        &Defines::new(),
        &[&p, gate, x, base, out],
        super::grid_1d(n / 4, 64),
    )
}

pub fn gated_sum_ref(gate: &[f32], x: &[f32], base: Option<&[f32]>) -> Vec<f32> {
    let n = x.len() / gate.len();
    (0..n)
        .map(|j| {
            let mut v = base.map_or(0.0, |b| b[j]);
            for (k, &a) in gate.iter().enumerate() {
                if a != 0.0 {
                    v += a * x[k * n + j];
                }
            }
            v
        })
        .collect()
}

/// `out` [C, area] = x * gain[c] * scale[c] + shift[c].
#[allow(clippy::too_many_arguments)]
pub fn channel_affine(
    ctx: &GpuContext,
    label: &str,
    x: &wgpu::Buffer,
    gain: &wgpu::Buffer,
    scale: &wgpu::Buffer,
    shift: &wgpu::Buffer,
    out: &wgpu::Buffer,
    channels: usize,
    area: usize,
) -> Result<Step> {
    let p = params(ctx, label, [channels as u32, area as u32, 0, 0]);
    Step::new(
        ctx,
        label,
        &ShaderSource::CHANNEL_AFFINE,
        &Defines::new(),
        &[&p, x, gain, scale, shift, out],
        super::grid_1d(channels * area, 64),
    )
}

pub fn channel_affine_ref(x: &[f32], gain: &[f32], scale: &[f32], shift: &[f32]) -> Vec<f32> {
    let area = x.len() / gain.len();
    x.iter()
        .enumerate()
        .map(|(i, &v)| v * gain[i / area] * scale[i / area] + shift[i / area])
        .collect()
}
