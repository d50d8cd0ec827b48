//! Mean over agent slots (`shaders/agent_mean.wgsl`), the first step of the SwapFusion head.

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct Params {
        slots: u32,
        per_slot: u32,
        _pad: [u32; 2],
    }
}

/// `out` [P, C] = mean over l of `x` [L, P, C] (all slots, padded ones too, as CoBEVT does).
pub fn agent_mean(
    ctx: &GpuContext,
    label: &str,
    x: &Tensor,
    out: &Tensor,
    slots: usize,
) -> Result<Step> {
    let per_slot = out.len();
    if !per_slot.is_multiple_of(4) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: slots of {per_slot} values (a multiple of 4 is needed)"
        )));
    }
    x.expect_len(label, "x", slots * per_slot)?;
    let (x, out) = (x.buffer(), out.buffer());
    let params = Params {
        slots: slots as u32,
        per_slot: (per_slot / 4) as u32,
        _pad: [0; 2],
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::AGENT_MEAN,
        &Defines::new(),
        &params,
        &[("x", x), ("out", out)],
        super::grid_1d(per_slot / 4, 64),
    )
}

pub fn agent_mean_ref(x: &[f32], slots: usize) -> Vec<f32> {
    let per = x.len() / slots;
    (0..per)
        .map(|i| (0..slots).map(|l| x[l * per + i]).sum::<f32>() / slots as f32)
        .collect()
}
