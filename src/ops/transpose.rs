//! Batched transpose between channel-first and token-major maps (`shaders/transpose.wgsl`,
//! `shaders/transpose_tiles.wgsl`).

use super::kernels::{choose_measured, Candidate};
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
    choose_measured(
        ctx,
        "transpose",
        &format!("{batch} x {rows} x {cols}"),
        &candidates(rows, cols),
        |kernel, _| {
            // Tiles of 4 x 4 per invocation, or one value (x: rows, y: columns, z: the batch).
            let (source, per) = if kernel.kernel == ShaderSource::TRANSPOSE_TILES.name {
                (&ShaderSource::TRANSPOSE_TILES, 4)
            } else {
                (&ShaderSource::TRANSPOSE, 1)
            };
            Step::build(
                ctx,
                label,
                source,
                &Defines::new(),
                &params,
                &[("x", x), ("out", out)],
                [
                    (rows / per).div_ceil(64).clamp(1, 65535) as u32,
                    (cols / per).clamp(1, 65535) as u32,
                    batch.max(1) as u32,
                ],
            )
        },
    )
}

/// The kernels that can transpose `rows` x `cols` matrices: in 4 x 4 tiles where both are
/// multiples of 4 (vec4 accesses), and one value per invocation.
pub fn candidates(rows: usize, cols: usize) -> Vec<Candidate> {
    let mut list = Vec::new();
    if rows.is_multiple_of(4) && cols.is_multiple_of(4) {
        list.push(Candidate::portable(ShaderSource::TRANSPOSE_TILES.name));
    }
    list.push(Candidate::portable(ShaderSource::TRANSPOSE.name));
    list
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
