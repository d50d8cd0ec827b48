//! Softmax and argmax of a segmentation head (`shaders/segmentation.wgsl`).

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct Params {
        classes: u32,
        start: u32,
        area: u32,
        _pad: u32,
    }
}

/// `prob` [classes, area] and the class `map` `[area]` (u32 per cell) of the head whose logits are
/// channels `start .. start + classes` of `logits` [_, area]; classes <= 255.
pub fn segmentation(
    ctx: &GpuContext,
    label: &str,
    logits: &Tensor,
    (start, classes): (usize, usize),
    prob: &Tensor,
    map: &Tensor,
) -> Result<Step> {
    let area = map.len();
    if !area.is_multiple_of(4) || classes == 0 || classes > 255 {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: {classes} classes over {area} cells is not supported"
        )));
    }
    if logits.len() < (start + classes) * area || !logits.len().is_multiple_of(area) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: logits `{}` {:?} hold no channels {start}..{} of {area} cells",
            logits.name(),
            logits.shape(),
            start + classes
        )));
    }
    prob.expect_len(label, "prob", classes * area)?;
    let (logits, prob, map) = (logits.buffer(), prob.buffer(), map.buffer());
    let params = Params {
        classes: classes as u32,
        start: start as u32,
        area: area as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::SEGMENTATION,
        &Defines::new(),
        &params,
        &[("logits", logits), ("prob", prob), ("map", map)],
        super::grid_1d(area, 64),
    )
}

/// CPU reference: softmax over classes and the first-maximum argmax, per pixel.
pub fn segmentation_ref(
    logits: &[f32],
    classes: usize,
    start: usize,
    area: usize,
) -> (Vec<f32>, Vec<u8>) {
    let mut prob = vec![0.0f32; classes * area];
    let mut map = vec![0u8; area];
    for px in 0..area {
        let v = |k: usize| logits[(start + k) * area + px] as f64;
        let mut best = 0;
        for k in 1..classes {
            if v(k) > v(best) {
                best = k;
            }
        }
        let total: f64 = (0..classes).map(|k| (v(k) - v(best)).exp()).sum();
        for k in 0..classes {
            prob[k * area + px] = ((v(k) - v(best)).exp() / total) as f32;
        }
        map[px] = best as u8;
    }
    (prob, map)
}
