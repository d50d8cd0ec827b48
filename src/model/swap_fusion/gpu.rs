//! The encoder on the GPU: every buffer, pipeline and bind group made at load.

use super::weights::{attention_shape, AttentionWeights, FeedForwardWeights, SwapFusionWeights};
use crate::error::Result;
use crate::gpu::{GpuContext, Schedule, Step, Tensor};
use crate::model::layers::{LayerNormGpu, LinearGpu};
use crate::model::ModelConfig;
use crate::ops::agent_mean::agent_mean;
use crate::ops::attention::{attention, AttentionShape, Partition};
use crate::ops::gemm::{self, Activation, Epilogue, GemmOutput};
use crate::ops::kernels::Candidate;
use crate::ops::transpose::transpose;

/// The encoder on the GPU: weights and scratch buffers made once; `schedule` is its part of a
/// frame, reading [`SwapFusionGpu::tokens`] (the frame's maps token-major, [L*H*W, C], written
/// before it: by the warp), `mask` `[L*H*W]` and `key_slots` (one u32: slots past it hold no key),
/// writing `output` [C, H*W].
pub struct SwapFusionGpu {
    pub schedule: Schedule,
    /// Written per frame by [`SwapFusionGpu::set_key_slots`]: the slots that hold keys (read by
    /// the attention kernels, and by the engine's warp) and the grid of the k, v projections.
    key_slots: Tensor,
    kv_grid: wgpu::Buffer,
    key_rows: wgpu::Buffer,
    /// The window attention's shape (the grid attention's rows are the same).
    attention: AttentionShape,
    tokens: Tensor,
    rows: usize,
    hw: usize,
    channels: usize,
    kv_kernel: Candidate,
}

/// The token-major maps every sub-layer shares: the residual stream `x` [L*H*W, C] and its
/// scratch.
struct Scratch {
    x: Tensor,
    normed: Tensor,
    qkv: Tensor,
    attended: Tensor,
    hidden: Tensor,
    /// The k, v projections' grid, written per frame.
    kv_grid: wgpu::Buffer,
    /// The grid of the attention's refresh of qkv's texel copy (the live slots' rows), written
    /// per frame.
    key_rows: wgpu::Buffer,
}

/// `PreNormResidual(Attention)`: `x = x + to_out(attention(to_qkv(LN(x))))` over window or
/// grid groups. q is projected for every slot; k and v only for the slots that hold agents
/// (docs/numerics.md section 4: a padded slot's keys are all masked), over a per-frame grid.
struct AttentionGpu {
    name: String,
    norm: LayerNormGpu,
    to_q: LinearGpu,
    to_kv: LinearGpu,
    to_out: LinearGpu,
    table: Tensor,
    shape: AttentionShape,
}

impl AttentionGpu {
    fn new(ctx: &GpuContext, a: &AttentionWeights, shape: AttentionShape) -> Self {
        let c = shape.channels();
        AttentionGpu {
            name: a.name.clone(),
            norm: a.norm.upload(ctx),
            to_q: a.to_qkv.rows(0..c).upload(ctx),
            to_kv: a.to_qkv.rows(c..3 * c).upload(ctx),
            to_out: a.to_out.upload(ctx),
            table: ctx.tensor_from(
                &format!("{}.fn.relative_position_bias_table.weight", a.name),
                &[shape.table_rows(), shape.heads],
                &a.bias_table,
            ),
            shape,
        }
    }

    /// The steps, and the kernel the k, v projection runs (its per-frame grid is that
    /// kernel's).
    fn record(
        &self,
        ctx: &GpuContext,
        s: &mut Schedule,
        t: &Scratch,
        (mask, key_slots): (&Tensor, &Tensor),
    ) -> Result<Candidate> {
        let c = self.shape.channels();
        // normed = LN(x)
        s.push(self.norm.forward(ctx, &t.x, &t.normed)?);
        // qkv = to_qkv(normed): q for every row, k and v for the rows of live slots
        let q_columns = GemmOutput {
            columns: Some((3 * c, 0)),
            indirect: None,
        };
        s.push(
            self.to_q
                .forward_to(ctx, &t.normed, &t.qkv, Epilogue::NONE, q_columns)?,
        );
        let kv_columns = GemmOutput {
            columns: Some((3 * c, c)),
            indirect: Some(&t.kv_grid),
        };
        let (kv, kv_kernel) =
            self.to_kv
                .forward_to_kernel(ctx, &t.normed, &t.qkv, Epilogue::NONE, kv_columns)?;
        s.push(kv);
        // attended = softmax(q k^T / sqrt(d) + bias) v
        s.push(attention(
            ctx,
            &format!("{}.fn.attend", self.name),
            &self.shape,
            (&t.qkv, mask, key_slots),
            (&self.table, Some(&t.key_rows)),
            &t.attended,
        )?);
        // x = x + to_out(attended)
        let residual = Epilogue {
            accumulate: true,
            ..Epilogue::NONE
        };
        s.push(self.to_out.forward(ctx, &t.attended, &t.x, residual)?);
        Ok(kv_kernel)
    }
}

/// `PreNormResidual(FeedForward)`: `x = x + fc2(GELU(fc1(LN(x))))`.
struct FeedForwardGpu {
    norm: LayerNormGpu,
    fc1: LinearGpu,
    fc2: LinearGpu,
}

impl FeedForwardGpu {
    fn new(ctx: &GpuContext, f: &FeedForwardWeights) -> Self {
        FeedForwardGpu {
            norm: f.norm.upload(ctx),
            fc1: f.fc1.upload(ctx),
            fc2: f.fc2.upload(ctx),
        }
    }

    fn record(&self, ctx: &GpuContext, s: &mut Schedule, t: &Scratch) -> Result<()> {
        s.push(self.norm.forward(ctx, &t.x, &t.normed)?);
        let gelu = Epilogue {
            activation: Activation::Gelu,
            ..Epilogue::NONE
        };
        s.push(self.fc1.forward(ctx, &t.normed, &t.hidden, gelu)?);
        let residual = Epilogue {
            accumulate: true,
            ..Epilogue::NONE
        };
        s.push(self.fc2.forward(ctx, &t.hidden, &t.x, residual)?);
        Ok(())
    }
}

impl SwapFusionGpu {
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &SwapFusionWeights,
        mask: &Tensor,
        key_slots: &Tensor,
        output: &Tensor,
    ) -> Result<Self> {
        let (l, c, hw) = (
            config.slots(),
            config.channels(),
            config.height() * config.width(),
        );
        let rows = l * hw;
        let hidden = config.fax_fusion.mlp_dim;
        let t = Scratch {
            x: ctx.tensor("fusion_net.x", &[rows, c]),
            normed: ctx.tensor("fusion_net.normed", &[rows, c]),
            qkv: ctx.tensor("fusion_net.qkv", &[rows, 3 * c]),
            attended: ctx.tensor("fusion_net.attended", &[rows, c]),
            hidden: ctx.tensor("fusion_net.hidden", &[rows, hidden]),
            kv_grid: ctx.indirect_args("fusion_net.kv_grid"),
            key_rows: ctx.indirect_args("fusion_net.key_rows"),
        };
        let mut s = Schedule::new();
        let mut kv_kernel = None;
        let window = attention_shape(config, Partition::Window);
        let grid = attention_shape(config, Partition::Grid);
        for block in &w.blocks {
            // x = window_attention(x); x = window_ffd(x); the same over grids
            for (a, f, shape) in [
                (&block.window_attention, &block.window_ffd, window),
                (&block.grid_attention, &block.grid_ffd, grid),
            ] {
                let kernel =
                    AttentionGpu::new(ctx, a, shape).record(ctx, &mut s, &t, (mask, key_slots))?;
                // One grid for every k, v projection: they run one kernel (one shape, one
                // choice).
                if let Some(other) = kv_kernel.filter(|k: &Candidate| *k != kernel) {
                    return Err(crate::error::Error::Kernel(format!(
                        "{}: the k, v projections run {} and {}, and share one grid",
                        a.name, other.kernel, kernel.kernel
                    )));
                }
                kv_kernel = Some(kernel);
                FeedForwardGpu::new(ctx, f).record(ctx, &mut s, &t)?;
            }
        }
        // F_c = mlp_head(mean over all slots): Reduce, LayerNorm, Linear; channel-first.
        let mean = ctx.tensor("fusion_net.mean", &[hw, c]);
        let mean_normed = ctx.tensor("fusion_net.mlp_head.2.out", &[hw, c]);
        let head_out = ctx.tensor("fusion_net.mlp_head.3.out", &[hw, c]);
        s.push(agent_mean(ctx, "fusion_net.agent_mean", &t.x, &mean, l)?);
        s.push(w.head_norm.upload(ctx).forward(ctx, &mean, &mean_normed)?);
        s.push(
            w.head
                .upload(ctx)
                .forward(ctx, &mean_normed, &head_out, Epilogue::NONE)?,
        );
        s.push(transpose(
            ctx,
            "fusion_net.to_channels",
            &head_out,
            output,
            (1, hw, c),
        )?);
        let fusion = SwapFusionGpu {
            schedule: s,
            key_slots: key_slots.clone(),
            kv_grid: t.kv_grid,
            key_rows: t.key_rows,
            attention: window,
            tokens: t.x,
            rows,
            hw,
            channels: c,
            kv_kernel: kv_kernel.expect("every block projects k and v"),
        };
        fusion.set_key_slots(ctx, l);
        Ok(fusion)
    }

    /// The residual stream [L*H*W, C], token-major: a frame's input maps go here.
    pub fn tokens(&self) -> &Tensor {
        &self.tokens
    }

    /// Keys live in slots `0..slots` this frame: writes `key_slots`, and the grids of the k, v
    /// projections and of the attention's texel copy so that they cover just those slots' rows.
    pub fn set_key_slots(&self, ctx: &GpuContext, slots: usize) {
        let slots = slots.clamp(1, self.rows / self.hw);
        ctx.queue.write_buffer(
            self.key_slots.buffer(),
            0,
            bytemuck::bytes_of(&(slots as u32)),
        );
        let grid = gemm::grid(
            &self.kv_kernel,
            self.rows,
            slots * self.hw,
            2 * self.channels,
        );
        ctx.queue
            .write_buffer(&self.kv_grid, 0, bytemuck::cast_slice(&grid));
        let rows = crate::ops::attention::key_rows_grid(&self.attention, slots);
        ctx.queue
            .write_buffer(&self.key_rows, 0, bytemuck::cast_slice(&rows));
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
