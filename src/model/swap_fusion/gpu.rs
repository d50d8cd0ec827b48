//! The encoder on the GPU: every buffer, pipeline and bind group made at load.

use super::weights::{
    attention_shape, AttentionWeights, FeedForwardWeights, Norm, SwapFusionWeights,
};
use super::LN_EPS;
use crate::error::Result;
use crate::gpu::{GpuContext, Schedule, Step};
use crate::model::{Matrix, ModelConfig};
use crate::ops::agent_mean::agent_mean;
use crate::ops::attention::{attention, Partition};
use crate::ops::gemm::{self, gemm, gemm_to, Activation, Epilogue, GemmOutput, GemmWeight};
use crate::ops::kernels::Candidate;
use crate::ops::layer_norm::layer_norm;
use crate::ops::transpose::transpose;

/// The encoder on the GPU: weights and scratch buffers made once; `schedule` is its part of a
/// frame, reading [`SwapFusionGpu::tokens`] (the frame's maps token-major, [L*H*W, C], written
/// before it: by the warp), `mask` `[L*H*W]` and `key_slots` (one u32: slots past it hold no key),
/// writing `output` [C, H*W].
pub struct SwapFusionGpu {
    pub schedule: Schedule,
    /// Written per frame by [`SwapFusionGpu::set_key_slots`]: the slots that hold keys (read by
    /// the attention kernels, and by the engine's warp) and the grid of the k, v projections.
    key_slots: wgpu::Buffer,
    kv_grid: wgpu::Buffer,
    tokens: wgpu::Buffer,
    rows: usize,
    hw: usize,
    channels: usize,
    kv_kernel: Candidate,
    // Held so that the bindings stay valid for the engine's lifetime.
    _buffers: Vec<wgpu::Buffer>,
    _weights: Vec<GemmWeight>,
}

/// Scratch maps shared by every sub-layer (token-major), and what the schedule binds.
struct Builder<'a> {
    ctx: &'a GpuContext,
    config: &'a ModelConfig,
    rows: usize,
    x: wgpu::Buffer,
    normed: wgpu::Buffer,
    qkv: wgpu::Buffer,
    attended: wgpu::Buffer,
    hidden: wgpu::Buffer,
    no_bias: wgpu::Buffer,
    kv_grid: wgpu::Buffer,
    schedule: Schedule,
    buffers: Vec<wgpu::Buffer>,
    weights: Vec<GemmWeight>,
    /// The kernel the k, v projections run (every block's alike): their per-frame grid is
    /// that kernel's.
    kv_kernel: Option<Candidate>,
}

const PLAIN: Epilogue = Epilogue::NONE;
const RESIDUAL: Epilogue = Epilogue {
    bias: false,
    activation: Activation::None,
    accumulate: true,
    accumulate_first: false,
    row_bias: false,
};
const BIAS_GELU: Epilogue = Epilogue {
    bias: true,
    activation: Activation::Gelu,
    accumulate: false,
    accumulate_first: false,
    row_bias: false,
};
const BIAS_RESIDUAL: Epilogue = Epilogue {
    bias: true,
    activation: Activation::None,
    accumulate: true,
    accumulate_first: false,
    row_bias: false,
};
const BIAS: Epilogue = Epilogue {
    bias: true,
    activation: Activation::None,
    accumulate: false,
    accumulate_first: false,
    row_bias: false,
};

impl Builder<'_> {
    fn vector(&mut self, label: &str, values: &[f32]) -> wgpu::Buffer {
        let b = self.ctx.storage_from(label, values);
        self.buffers.push(b.clone());
        b
    }

    fn matrix(&mut self, label: &str, m: &Matrix) -> usize {
        self.weights
            .push(GemmWeight::from_matrix(self.ctx, label, m));
        self.weights.len() - 1
    }

    /// `normed = LN(x)`, the pre-norm of every sub-layer.
    fn pre_norm(&mut self, name: &str, norm: &Norm) -> Result<Step> {
        let gamma = self.vector(&format!("{name}.norm.weight"), &norm.gamma);
        let beta = self.vector(&format!("{name}.norm.bias"), &norm.beta);
        let (rows, c) = (self.rows, self.config.channels());
        layer_norm(
            self.ctx,
            &format!("{name}.norm"),
            &self.x,
            &gamma,
            &beta,
            &self.normed,
            rows,
            c,
            LN_EPS,
        )
    }

    /// `x = x + to_out(attention(to_qkv(LN(x))))` over window or grid groups.
    fn attention(
        &mut self,
        name: &str,
        a: &AttentionWeights,
        part: Partition,
        mask: &wgpu::Buffer,
        key_slots: &wgpu::Buffer,
    ) -> Result<()> {
        let (ctx, rows) = (self.ctx, self.rows);
        let norm = &a.norm;
        let table = self.vector(&format!("{name}.bias_table"), &a.bias_table);
        // q for every slot; k and v only for the slots that hold agents (docs/numerics.md section
        // 4: a padded slot's keys are all masked), over a grid written per frame.
        let c = self.config.channels();
        let w_q = self.matrix(&format!("{name}.to_qkv.q"), &a.to_qkv.rows(0..c));
        let w_kv = self.matrix(&format!("{name}.to_qkv.kv"), &a.to_qkv.rows(c..3 * c));
        let w_out = self.matrix(&format!("{name}.to_out"), &a.to_out);
        let shape = attention_shape(self.config, part);
        let steps = [
            self.pre_norm(name, norm)?,
            gemm_to(
                ctx,
                &format!("{name}.to_q"),
                &self.normed,
                &self.weights[w_q],
                &self.no_bias,
                &self.qkv,
                rows,
                PLAIN,
                GemmOutput {
                    columns: Some((3 * c, 0)),
                    indirect: None,
                },
            )?,
            {
                let output = GemmOutput {
                    columns: Some((3 * c, c)),
                    indirect: Some(&self.kv_grid),
                };
                let kernel = gemm::kernel_for(ctx, rows, &self.weights[w_kv], &output);
                debug_assert!(self.kv_kernel.is_none_or(|k| k == kernel));
                self.kv_kernel = Some(kernel);
                gemm_to(
                    ctx,
                    &format!("{name}.to_kv"),
                    &self.normed,
                    &self.weights[w_kv],
                    &self.no_bias,
                    &self.qkv,
                    rows,
                    PLAIN,
                    output,
                )?
            },
            attention(
                ctx,
                &format!("{name}.attend"),
                &shape,
                &self.qkv,
                mask,
                key_slots,
                &table,
                &self.attended,
            )?,
            gemm(
                ctx,
                &format!("{name}.to_out"),
                &self.attended,
                &self.weights[w_out],
                &self.no_bias,
                &self.x,
                rows,
                RESIDUAL,
            )?,
        ];
        steps.into_iter().for_each(|s| self.schedule.push(s));
        Ok(())
    }

    /// `x = x + fc2(GELU(fc1(LN(x))))`.
    fn feed_forward(&mut self, name: &str, f: &FeedForwardWeights) -> Result<()> {
        let (ctx, rows) = (self.ctx, self.rows);
        let norm = &f.norm;
        let b1 = self.vector(&format!("{name}.net.0.bias"), &f.fc1_bias);
        let b2 = self.vector(&format!("{name}.net.3.bias"), &f.fc2_bias);
        let w1 = self.matrix(&format!("{name}.net.0"), &f.fc1);
        let w2 = self.matrix(&format!("{name}.net.3"), &f.fc2);
        let steps = [
            self.pre_norm(name, norm)?,
            gemm(
                ctx,
                &format!("{name}.net.0"),
                &self.normed,
                &self.weights[w1],
                &b1,
                &self.hidden,
                rows,
                BIAS_GELU,
            )?,
            gemm(
                ctx,
                &format!("{name}.net.3"),
                &self.hidden,
                &self.weights[w2],
                &b2,
                &self.x,
                rows,
                BIAS_RESIDUAL,
            )?,
        ];
        steps.into_iter().for_each(|s| self.schedule.push(s));
        Ok(())
    }
}

impl SwapFusionGpu {
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &SwapFusionWeights,
        mask: &wgpu::Buffer,
        key_slots: &wgpu::Buffer,
        output: &wgpu::Buffer,
    ) -> Result<Self> {
        let (l, c, hw) = (
            config.slots(),
            config.channels(),
            config.height() * config.width(),
        );
        let rows = l * hw;
        let hidden = config.fax_fusion.mlp_dim;
        let f32s = |n: usize| (n * 4) as u64;
        let mut b = Builder {
            ctx,
            config,
            rows,
            x: ctx.storage("fusion.x", f32s(rows * c)),
            normed: ctx.storage("fusion.normed", f32s(rows * c)),
            qkv: ctx.storage("fusion.qkv", f32s(rows * 3 * c)),
            attended: ctx.storage("fusion.attended", f32s(rows * c)),
            hidden: ctx.storage("fusion.hidden", f32s(rows * hidden)),
            no_bias: ctx.storage("fusion.no_bias", f32s(3 * c.max(hidden))),
            kv_grid: ctx.indirect_args("fusion.kv_grid"),
            schedule: Schedule::new(),
            buffers: Vec::new(),
            weights: Vec::new(),
            kv_kernel: None,
        };
        let x = b.x.clone();
        for (j, block) in w.blocks.iter().enumerate() {
            let p = format!("fusion.layers.{j}");
            b.attention(
                &format!("{p}.window_attention"),
                &block.window_attention,
                Partition::Window,
                mask,
                key_slots,
            )?;
            b.feed_forward(&format!("{p}.window_ffd"), &block.window_ffd)?;
            b.attention(
                &format!("{p}.grid_attention"),
                &block.grid_attention,
                Partition::Grid,
                mask,
                key_slots,
            )?;
            b.feed_forward(&format!("{p}.grid_ffd"), &block.grid_ffd)?;
        }
        // Head: F_c = Linear(LN(mean over all slots)), back to channel-first.
        let mean = ctx.storage("fusion.mean", f32s(hw * c));
        let mean_normed = ctx.storage("fusion.mean_normed", f32s(hw * c));
        let head_out = ctx.storage("fusion.head_out", f32s(hw * c));
        let gamma = b.vector("fusion.mlp_head.2.weight", &w.head_norm.gamma);
        let beta = b.vector("fusion.mlp_head.2.bias", &w.head_norm.beta);
        let head_bias = b.vector("fusion.mlp_head.3.bias", &w.head_bias);
        let head = b.matrix("fusion.mlp_head.3", &w.head);
        let steps = [
            agent_mean(ctx, "fusion.agent_mean", &x, &mean, l, hw * c)?,
            layer_norm(
                ctx,
                "fusion.mlp_head.2",
                &mean,
                &gamma,
                &beta,
                &mean_normed,
                hw,
                c,
                LN_EPS,
            )?,
            gemm(
                ctx,
                "fusion.mlp_head.3",
                &mean_normed,
                &b.weights[head],
                &head_bias,
                &head_out,
                hw,
                BIAS,
            )?,
            transpose(ctx, "fusion.to_channels", &head_out, output, 1, hw, c)?,
        ];
        steps.into_iter().for_each(|s| b.schedule.push(s));
        let mut buffers = b.buffers;
        let tokens = b.x.clone();
        buffers.extend([
            b.x,
            b.normed,
            b.qkv,
            b.attended,
            b.hidden,
            b.no_bias,
            mean,
            mean_normed,
            head_out,
        ]);
        let fusion = SwapFusionGpu {
            schedule: b.schedule,
            key_slots: key_slots.clone(),
            kv_grid: b.kv_grid,
            tokens,
            rows,
            hw,
            channels: c,
            _buffers: buffers,
            _weights: b.weights,
            kv_kernel: b.kv_kernel.expect("every block projects k and v"),
        };
        fusion.set_key_slots(ctx, l);
        Ok(fusion)
    }

    /// The residual stream [L*H*W, C], token-major: a frame's input maps go here.
    pub fn tokens(&self) -> &wgpu::Buffer {
        &self.tokens
    }

    /// Keys live in slots `0..slots` this frame: writes `key_slots`, and the grid of the k, v
    /// projections so that they cover just those slots' rows.
    pub fn set_key_slots(&self, ctx: &GpuContext, slots: usize) {
        let slots = slots.clamp(1, self.rows / self.hw);
        ctx.queue
            .write_buffer(&self.key_slots, 0, bytemuck::bytes_of(&(slots as u32)));
        let grid = gemm::grid(
            &self.kv_kernel,
            self.rows,
            slots * self.hw,
            2 * self.channels,
        );
        ctx.queue
            .write_buffer(&self.kv_grid, 0, bytemuck::cast_slice(&grid));
    }
}

impl crate::model::stage::Stage for SwapFusionGpu {
    fn name(&self) -> &'static str {
        "swap_fusion"
    }

    fn steps(&self, _frame: &crate::model::stage::FrameSpec) -> Vec<&Step> {
        self.schedule.steps.iter().collect()
    }
}
