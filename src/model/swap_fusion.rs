//! SwapFusion, CoBEVT's fusion encoder (docs/numerics.md section 4):
//! `depth` x [window attention, window FFN, grid attention, grid FFN], each `x = x + f(LN(x))`,
//! then the head `F_c = Linear(LN(mean over slots))`.
//!
//! The GPU works on token-major maps [L, H*W, C]; the interface is channel-first [L, C, H, W].

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule, Step};
use crate::model::weights::TensorSpec;
use crate::model::{Matrix, ModelConfig, Weights};
use crate::ops::agent_mean::{agent_mean, agent_mean_ref};
use crate::ops::attention::{attention, attention_ref, AttentionShape, Partition};
use crate::ops::gemm::{
    gemm, gemm_grid, gemm_ref, gemm_to, Activation, Epilogue, GemmOutput, GemmWeight,
};
use crate::ops::layer_norm::{layer_norm, layer_norm_ref};
use crate::ops::transpose::{transpose, transpose_ref};

const LN_EPS: f32 = 1e-5;

pub struct Norm {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

pub struct AttentionWeights {
    pub norm: Norm,
    pub to_qkv: Matrix,
    pub to_out: Matrix,
    /// [(2L-1)(2ws-1)^2, heads]
    pub bias_table: Vec<f32>,
}

pub struct FeedForwardWeights {
    pub norm: Norm,
    pub fc1: Matrix,
    pub fc1_bias: Vec<f32>,
    pub fc2: Matrix,
    pub fc2_bias: Vec<f32>,
}

pub struct BlockWeights {
    pub window_attention: AttentionWeights,
    pub window_ffd: FeedForwardWeights,
    pub grid_attention: AttentionWeights,
    pub grid_ffd: FeedForwardWeights,
}

pub struct SwapFusionWeights {
    pub blocks: Vec<BlockWeights>,
    pub head_norm: Norm,
    pub head: Matrix,
    pub head_bias: Vec<f32>,
}

fn norm(w: &Weights, prefix: &str, c: usize) -> Result<Norm> {
    Ok(Norm {
        gamma: w.f32(&format!("{prefix}.weight"), &[c])?,
        beta: w.f32(&format!("{prefix}.bias"), &[c])?,
    })
}

fn attention_weights(
    w: &Weights,
    prefix: &str,
    config: &ModelConfig,
    shape: &AttentionShape,
) -> Result<AttentionWeights> {
    let c = config.channels();
    let table_name = format!("{prefix}.fn.relative_position_bias_table.weight");
    let bias_table = w.f32(&table_name, &[shape.table_rows(), shape.heads])?;
    // The checkpoint's index buffer must be the one we compute, or its table means something else.
    let n = shape.tokens_per_group();
    let index_name = format!("{prefix}.fn.relative_position_index");
    if let Some(index) = w.optional_index(&index_name, &[n, n])? {
        for i in 0..n {
            for j in 0..n {
                if index[i * n + j] != shape.relative_index(i, j) as i64 {
                    return Err(Error::TensorValue {
                        name: index_name,
                        reason: format!(
                            "entry ({i}, {j}) is {}, expected {}",
                            index[i * n + j],
                            shape.relative_index(i, j)
                        ),
                    });
                }
            }
        }
    }
    Ok(AttentionWeights {
        norm: norm(w, &format!("{prefix}.norm"), c)?,
        to_qkv: w.matrix(&format!("{prefix}.fn.to_qkv.weight"), 3 * c, c)?,
        to_out: w.matrix(&format!("{prefix}.fn.to_out.0.weight"), c, c)?,
        bias_table,
    })
}

fn ffd_weights(w: &Weights, prefix: &str, config: &ModelConfig) -> Result<FeedForwardWeights> {
    let c = config.channels();
    let hidden = config.fax_fusion.mlp_dim;
    Ok(FeedForwardWeights {
        norm: norm(w, &format!("{prefix}.norm"), c)?,
        fc1: w.matrix(&format!("{prefix}.fn.net.0.weight"), hidden, c)?,
        fc1_bias: w.f32(&format!("{prefix}.fn.net.0.bias"), &[hidden])?,
        fc2: w.matrix(&format!("{prefix}.fn.net.3.weight"), c, hidden)?,
        fc2_bias: w.f32(&format!("{prefix}.fn.net.3.bias"), &[c])?,
    })
}

/// The attention geometry of one partition under `config`.
pub fn attention_shape(config: &ModelConfig, partition: Partition) -> AttentionShape {
    AttentionShape {
        agents: config.slots(),
        height: config.height(),
        width: config.width(),
        window: config.fax_fusion.window_size,
        heads: config.heads(),
        dim_head: config.fax_fusion.dim_head,
        partition,
    }
}

impl SwapFusionWeights {
    /// Read and check every tensor under `prefix` (`fusion_net.` in a full model).
    pub fn load(w: &Weights, prefix: &str) -> Result<Self> {
        let config = &w.config;
        let c = config.channels();
        let window = attention_shape(config, Partition::Window);
        let grid = attention_shape(config, Partition::Grid);
        let blocks = (0..config.fax_fusion.depth)
            .map(|j| {
                let p = format!("{prefix}layers.{j}");
                Ok(BlockWeights {
                    window_attention: attention_weights(
                        w,
                        &format!("{p}.window_attention"),
                        config,
                        &window,
                    )?,
                    window_ffd: ffd_weights(w, &format!("{p}.window_ffd"), config)?,
                    grid_attention: attention_weights(
                        w,
                        &format!("{p}.grid_attention"),
                        config,
                        &grid,
                    )?,
                    grid_ffd: ffd_weights(w, &format!("{p}.grid_ffd"), config)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(SwapFusionWeights {
            blocks,
            head_norm: norm(w, &format!("{prefix}mlp_head.2"), c)?,
            head: w.matrix(&format!("{prefix}mlp_head.3.weight"), c, c)?,
            head_bias: w.f32(&format!("{prefix}mlp_head.3.bias"), &[c])?,
        })
    }
}

/// CPU reference of the whole encoder. `x` is [L, C, H, W], `mask` [L, H, W]; returns F_c [C, H, W].
pub fn swap_fusion_ref(
    config: &ModelConfig,
    w: &SwapFusionWeights,
    x: &[f32],
    mask: &[f32],
) -> Vec<f32> {
    let (l, c, hw) = (
        config.slots(),
        config.channels(),
        config.height() * config.width(),
    );
    let rows = l * hw;
    let hidden = config.fax_fusion.mlp_dim;
    let mut t = transpose_ref(x, l, c, hw);
    let attend = |t: &mut Vec<f32>, a: &AttentionWeights, partition| {
        let y = layer_norm_ref(t, &a.norm.gamma, &a.norm.beta, c, LN_EPS);
        let qkv = gemm_ref(
            &y,
            &a.to_qkv.to_f32(),
            None,
            rows,
            c,
            3 * c,
            Activation::None,
            None,
        );
        let att = attention_ref(
            &attention_shape(config, partition),
            &qkv,
            mask,
            &a.bias_table,
        );
        *t = gemm_ref(
            &att,
            &a.to_out.to_f32(),
            None,
            rows,
            c,
            c,
            Activation::None,
            Some(t),
        );
    };
    let feed = |t: &mut Vec<f32>, f: &FeedForwardWeights| {
        let y = layer_norm_ref(t, &f.norm.gamma, &f.norm.beta, c, LN_EPS);
        let h = gemm_ref(
            &y,
            &f.fc1.to_f32(),
            Some(&f.fc1_bias),
            rows,
            c,
            hidden,
            Activation::Gelu,
            None,
        );
        *t = gemm_ref(
            &h,
            &f.fc2.to_f32(),
            Some(&f.fc2_bias),
            rows,
            hidden,
            c,
            Activation::None,
            Some(t),
        );
    };
    for b in &w.blocks {
        attend(&mut t, &b.window_attention, Partition::Window);
        feed(&mut t, &b.window_ffd);
        attend(&mut t, &b.grid_attention, Partition::Grid);
        feed(&mut t, &b.grid_ffd);
    }
    let mean = agent_mean_ref(&t, l);
    let y = layer_norm_ref(&mean, &w.head_norm.gamma, &w.head_norm.beta, c, LN_EPS);
    let fc = gemm_ref(
        &y,
        &w.head.to_f32(),
        Some(&w.head_bias),
        hw,
        c,
        c,
        Activation::None,
        None,
    );
    transpose_ref(&fc, 1, hw, c)
}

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
            gemm_to(
                ctx,
                &format!("{name}.to_kv"),
                &self.normed,
                &self.weights[w_kv],
                &self.no_bias,
                &self.qkv,
                rows,
                PLAIN,
                GemmOutput {
                    columns: Some((3 * c, c)),
                    indirect: Some(&self.kv_grid),
                },
            )?,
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
        let grid = gemm_grid(ctx, self.rows, slots * self.hw, 2 * self.channels);
        ctx.queue
            .write_buffer(&self.kv_grid, 0, bytemuck::cast_slice(&grid));
    }
}

/// Every tensor of the encoder under `prefix`, in the official names, as its loader reads them
/// (the index buffers are optional): what a weights file must hold, and what writers of test
/// models produce.
pub fn tensor_specs(config: &ModelConfig, prefix: &str) -> Vec<TensorSpec> {
    let recorder = Weights::recorder(config.clone());
    SwapFusionWeights::load(&recorder, prefix).expect("a recorder answers every lookup");
    recorder.recorded()
}
