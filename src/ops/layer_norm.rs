//! LayerNorm over channels of a token-major map (`shaders/layer_norm.wgsl`, and
//! `layer_norm_subgroup.wgsl` where subgroups are the fast path).

use super::kernels::{choose_measured, subgroup_size, Candidate};
use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct Params {
        rows: u32,
        cols: u32,
        eps: f32,
        _pad: u32,
    }
}

/// The kernels that can normalise rows of `cols` values on `ctx`: a row spread over a
/// subgroup (where a row is a whole number of vec4s per lane), and a row per invocation.
pub fn candidates(ctx: &GpuContext, cols: usize) -> Vec<Candidate> {
    let mut list = Vec::new();
    if let Some(sg) = subgroup_size(ctx).filter(|&sg| cols.is_multiple_of(4 * sg as usize)) {
        list.push(Candidate::subgroup(
            ShaderSource::LAYER_NORM_SUBGROUP.name,
            sg,
        ));
    }
    list.push(Candidate::portable(ShaderSource::LAYER_NORM.name));
    list
}

/// `y = LayerNorm(x) * gamma + beta` row by row over the last axis of `x` [.., cols] (cols a
/// multiple of 4); `y` as `x`, `gamma` and `beta` `[cols]`.
pub fn layer_norm(
    ctx: &GpuContext,
    label: &str,
    x: &Tensor,
    (gamma, beta): (&Tensor, &Tensor),
    y: &Tensor,
    eps: f32,
) -> Result<Step> {
    let cols = x.shape().last().copied().unwrap_or(0);
    if cols == 0 || !cols.is_multiple_of(4) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: rows of {cols} values (a multiple of 4 is needed)"
        )));
    }
    let rows = x.len() / cols;
    y.expect_len(label, "y", x.len())?;
    gamma.expect(label, "gamma", &[cols])?;
    beta.expect(label, "beta", &[cols])?;
    let (x, gamma, beta, y) = (x.buffer(), gamma.buffer(), beta.buffer(), y.buffer());
    let params = Params {
        rows: rows as u32,
        cols: cols as u32,
        eps,
        _pad: 0,
    };
    let bindings = [("x", x), ("gamma", gamma), ("beta", beta), ("y", y)];
    choose_measured(
        ctx,
        "layer_norm",
        &format!("rows {rows} cols {cols}"),
        &candidates(ctx, cols),
        |kernel, _trial| {
            if let Some(sg) = kernel.subgroup {
                // One subgroup per workgroup, a row spread over its lanes, 32 rows per workgroup.
                const ROWS_PER_WORKGROUP: usize = 32;
                return Step::build(
                    ctx,
                    label,
                    &ShaderSource::LAYER_NORM_SUBGROUP,
                    &Defines::new()
                        .set("SG", sg)
                        .set("CPL", cols / (4 * sg as usize))
                        .set("RPW", ROWS_PER_WORKGROUP),
                    &params,
                    &bindings,
                    [rows.div_ceil(ROWS_PER_WORKGROUP) as u32, 1, 1],
                );
            }
            Step::build(
                ctx,
                label,
                &ShaderSource::LAYER_NORM,
                &Defines::new(),
                &params,
                &bindings,
                super::grid_1d(rows, 64),
            )
        },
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
