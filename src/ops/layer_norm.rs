//! LayerNorm over channels of a token-major map (`shaders/layer_norm.wgsl`).

use bytemuck::{Pod, Zeroable};

use crate::gpu::{Defines, GpuContext, ShaderSource, Step};
use crate::Result;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    _pad: u32,
}

/// `y = LayerNorm(x) * gamma + beta` row by row; `x`, `y` are [rows, cols], cols a multiple of 4.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm(
    ctx: &GpuContext,
    label: &str,
    x: &wgpu::Buffer,
    gamma: &wgpu::Buffer,
    beta: &wgpu::Buffer,
    y: &wgpu::Buffer,
    rows: usize,
    cols: usize,
    eps: f32,
) -> Result<Step> {
    debug_assert_eq!(cols % 4, 0);
    let params = ctx.uniform(
        label,
        &Params {
            rows: rows as u32,
            cols: cols as u32,
            eps,
            _pad: 0,
        },
    );
    Step::new(
        ctx,
        label,
        &ShaderSource::LAYER_NORM,
        &Defines::new(),
        &[&params, x, gamma, beta, y],
        super::grid_1d(rows, 64),
    )
}

/// CPU reference: two-pass mean and biased variance, as torch.nn.LayerNorm.
pub fn layer_norm_ref(x: &[f32], gamma: &[f32], beta: &[f32], cols: usize, eps: f32) -> Vec<f32> {
    let mut y = vec![0.0; x.len()];
    for (row, out) in x.chunks(cols).zip(y.chunks_mut(cols)) {
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for c in 0..cols {
            out[c] = ((row[c] as f64 - mean) * inv * gamma[c] as f64 + beta[c] as f64) as f32;
        }
    }
    y
}
