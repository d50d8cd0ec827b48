//! The engine: built once from a weights file on one GPU context, then run frame after frame.
//! Every buffer, pipeline and bind group is made in `Engine::new`; a frame is uploads, one
//! command submission and one readback.

use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule};
use crate::model::swap_fusion::{SwapFusionGpu, SwapFusionWeights};
use crate::model::{ModelConfig, Weights};

pub struct Engine {
    ctx: Arc<GpuContext>,
    config: ModelConfig,
    features: wgpu::Buffer,
    mask: wgpu::Buffer,
    fused: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// The whole frame, in dispatch order.
    schedule: Schedule,
    _fusion: SwapFusionGpu,
}

impl Engine {
    /// Load a weights file and build the engine on `ctx`.
    pub fn load(ctx: Arc<GpuContext>, path: impl AsRef<Path>) -> Result<Self> {
        Self::new(ctx, &Weights::open(path)?)
    }

    pub fn new(ctx: Arc<GpuContext>, weights: &Weights) -> Result<Self> {
        let config = weights.config.clone();
        let fusion_weights = SwapFusionWeights::load(weights, "fusion_net.")?;
        let (l, c, hw) = (
            config.slots(),
            config.channels(),
            config.height() * config.width(),
        );
        let features = ctx.storage("frame.features", (l * c * hw * 4) as u64);
        let mask = ctx.storage("frame.mask", (l * hw * 4) as u64);
        let fused = ctx.storage("frame.f_c", (c * hw * 4) as u64);
        let readback = ctx.staging("frame.readback", (c * hw * 4) as u64);
        let mut fusion =
            SwapFusionGpu::new(&ctx, &config, &fusion_weights, &features, &mask, &fused)?;
        let mut schedule = Schedule::new();
        schedule.extend(std::mem::take(&mut fusion.schedule));
        ctx.take_errors("building the engine")?;
        Ok(Engine {
            ctx,
            config,
            features,
            mask,
            fused,
            readback,
            schedule,
            _fusion: fusion,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Dispatches in one frame (all recorded into a single submission).
    pub fn dispatches_per_frame(&self) -> usize {
        self.schedule.len()
    }

    /// SwapFusion on already-aligned agent maps: `features` [L, C, H, W] (padded slots zero) and
    /// `mask` [L, H, W] (1 where a slot's cell is real). Returns F_c [C, H, W].
    /// Takes `&mut self`: a frame owns the engine's buffers until its result is read back.
    pub fn fuse(&mut self, features: &[f32], mask: &[f32]) -> Result<Vec<f32>> {
        let (l, c, h, w) = (
            self.config.slots(),
            self.config.channels(),
            self.config.height(),
            self.config.width(),
        );
        if features.len() != l * c * h * w {
            return Err(Error::Input(format!(
                "features hold {} values, the model takes [{l}, {c}, {h}, {w}] = {}",
                features.len(),
                l * c * h * w
            )));
        }
        if mask.len() != l * h * w {
            return Err(Error::Input(format!(
                "mask holds {} values, the model takes [{l}, {h}, {w}] = {}",
                mask.len(),
                l * h * w
            )));
        }
        if let Some(i) = features.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "features hold a non-finite value at slot {}, channel {}",
                i / (c * h * w),
                (i / (h * w)) % c
            )));
        }
        if mask.iter().any(|&m| m != 0.0 && m != 1.0) {
            return Err(Error::Input("mask values must be 0 or 1".into()));
        }
        if mask[..h * w].iter().any(|&m| m != 1.0) {
            return Err(Error::Input(
                "the ego slot's mask must be all ones (every query needs a key)".into(),
            ));
        }
        self.ctx
            .queue
            .write_buffer(&self.features, 0, bytemuck::cast_slice(features));
        self.ctx
            .queue
            .write_buffer(&self.mask, 0, bytemuck::cast_slice(mask));
        let bytes = (c * h * w * 4) as u64;
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        self.schedule.record(&mut encoder);
        encoder.copy_buffer_to_buffer(&self.fused, 0, &self.readback, 0, bytes);
        self.ctx.submit_and_wait("frame", encoder)?;
        let data = self.ctx.read_staging(&self.readback, bytes)?;
        Ok(bytemuck::pod_collect_to_vec(&data))
    }
}
