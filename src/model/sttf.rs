//! The spatial transform (docs/numerics.md section 3) as a stage: every slot's map warped into
//! the ego's frame (channel-first for CoMoE and the outputs, token-major for SwapFusion) and
//! its ROI mask. The per-slot sampling maps are planned on the host (`geometry::plan_frame`)
//! and uploaded per frame.

use crate::error::Result;
use crate::gpu::{GpuContext, Schedule, Step, Tensor};
use crate::model::stage::{FrameSpec, Stage};
use crate::model::ModelConfig;
use crate::ops::warp::{roi_mask, warp};

/// The buffers the warp reads and writes.
pub struct SttfBuffers<'a> {
    /// Agent maps as received, [L, C, H, W].
    pub raw: &'a Tensor,
    /// Per-slot sampling maps of the warp and of the ROI mask (two vec4 each).
    pub feature_maps: &'a Tensor,
    pub roi_maps: &'a Tensor,
    pub cav: &'a Tensor,
    /// How many leading slots hold agents (one u32, written per frame).
    pub key_slots: &'a Tensor,
    /// Outputs: channel-first [L, C, H, W], token-major [L*H*W, C], mask [L, H, W].
    pub warped: &'a Tensor,
    pub tokens: &'a Tensor,
    pub mask: &'a Tensor,
}

pub struct SttfGpu {
    schedule: Schedule,
}

impl SttfGpu {
    pub fn new(ctx: &GpuContext, config: &ModelConfig, b: SttfBuffers<'_>) -> Result<Self> {
        let (l, c, h, w) = (
            config.slots(),
            config.channels(),
            config.height(),
            config.width(),
        );
        let mut schedule = Schedule::new();
        schedule.push(warp(
            ctx,
            "sttf.warp",
            (l, c, h, w),
            (b.raw, b.feature_maps, b.key_slots),
            b.warped,
            b.tokens,
        )?);
        schedule.push(roi_mask(
            ctx,
            "sttf.roi_mask",
            (l, h, w),
            (b.roi_maps, b.cav),
            b.mask,
        )?);
        Ok(SttfGpu { schedule })
    }
}

impl Stage for SttfGpu {
    fn name(&self) -> &'static str {
        "warp"
    }

    fn steps(&self, _frame: &FrameSpec) -> Vec<&Step> {
        self.schedule.steps.iter().collect()
    }
}
