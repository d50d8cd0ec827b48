//! Batched transpose between channel-first and token-major maps (`shaders/transpose.wgsl`).

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct Params {
        batch: u32,
        rows: u32,
        cols: u32,
        _pad: u32,
    }
}

/// `out` [batch, cols, rows] = transpose of each [rows, cols] matrix of `x` [batch, rows, cols]
/// (channel-first maps to token-major and back); both hold exactly that many values.
pub fn transpose(
    ctx: &GpuContext,
    label: &str,
    x: &Tensor,
    out: &Tensor,
    (batch, rows, cols): (usize, usize, usize),
) -> Result<Step> {
    x.expect_len(label, "x", batch * rows * cols)?;
    out.expect_len(label, "out", batch * rows * cols)?;
    let (x, out) = (x.buffer(), out.buffer());
    let params = Params {
        batch: batch as u32,
        rows: rows as u32,
        cols: cols as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::TRANSPOSE,
        &Defines::new(),
        &params,
        &[("x", x), ("out", out)],
        // x: rows in 64s, y: columns, z: the batch (see the shader)
        [
            rows.div_ceil(64).clamp(1, 65535) as u32,
            cols.clamp(1, 65535) as u32,
            batch.max(1) as u32,
        ],
    )
}

pub fn transpose_ref(x: &[f32], batch: usize, rows: usize, cols: usize) -> Vec<f32> {
    let per = rows * cols;
    let mut out = vec![0.0; x.len()];
    for b in 0..batch {
        for r in 0..rows {
            for c in 0..cols {
                out[b * per + c * rows + r] = x[b * per + r * cols + c];
            }
        }
    }
    out
}
