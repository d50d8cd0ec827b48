//! FAX's closing self-attention (`fax.self_attn`): one window over the whole last BEV map,
//! with a relative position bias, no biases on the projections.

use crate::error::Result;
use crate::gpu::{GpuContext, Schedule, Tensor};
use crate::model::layers::{Linear, LinearGpu};
use crate::model::weights::Vb;
use crate::model::FaxConfig;
use crate::ops::attention::{attention, AttentionShape, Partition};
use crate::ops::gemm::Epilogue;
use crate::ops::transpose::transpose;

pub(super) struct SelfAttention {
    to_qkv: Linear,
    to_out: Linear,
    /// `rel_pos_bias.weight` [(2 ws - 1)^2, heads].
    bias_table: Vec<f32>,
    table_shape: [usize; 2],
}

impl SelfAttention {
    pub(super) fn load(vb: &Vb, cfg: &FaxConfig) -> Result<Self> {
        let d = cfg.dim[0];
        let ws = cfg.self_attn.window_size;
        let heads = d / cfg.self_attn.dim_head;
        let table_shape = [(2 * ws - 1) * (2 * ws - 1), heads];
        Ok(SelfAttention {
            to_qkv: Linear::load(&vb.pp("to_qkv"), 3 * d, d, false)?,
            to_out: Linear::load(&vb.pp("to_out").pp(0), d, d, false)?,
            bias_table: vb.pp("rel_pos_bias").f32("weight", &table_shape)?,
            table_shape,
        })
    }
}

pub(super) struct SelfAttentionGpu {
    to_qkv: LinearGpu,
    to_out: LinearGpu,
    table: Tensor,
    shape: AttentionShape,
}

impl SelfAttentionGpu {
    pub(super) fn new(
        ctx: &GpuContext,
        w: &SelfAttention,
        cfg: &FaxConfig,
        bev: (usize, usize),
    ) -> Self {
        let d = cfg.dim[0];
        SelfAttentionGpu {
            to_qkv: w.to_qkv.upload(ctx),
            to_out: w.to_out.upload(ctx),
            table: ctx.tensor_from(
                "fax.self_attn.rel_pos_bias.weight",
                &w.table_shape,
                &w.bias_table,
            ),
            shape: AttentionShape {
                agents: 1,
                height: bev.0,
                width: bev.1,
                window: cfg.self_attn.window_size,
                heads: d / cfg.self_attn.dim_head,
                dim_head: cfg.self_attn.dim_head,
                partition: Partition::Window,
            },
        }
    }

    /// `x = to_out(attend(to_qkv(x)))` for `x` [d, H, W]: the encoder's BEV map [d, H, W].
    pub(super) fn record(&self, ctx: &GpuContext, s: &mut Schedule, x: &Tensor) -> Result<Tensor> {
        let d = x.shape()[0];
        let cells = self.shape.height * self.shape.width;
        let tokens = ctx.tensor("fax.self_attn.tokens", &[cells, d]);
        s.push(transpose(
            ctx,
            "fax.self_attn.x_t",
            x,
            &tokens,
            (1, d, cells),
        )?);
        let qkv = ctx.tensor("fax.self_attn.qkv", &[cells, 3 * d]);
        s.push(self.to_qkv.forward(ctx, &tokens, &qkv, Epilogue::NONE)?);
        // Every cell is live, and the one group holds the keys.
        let mask = ctx.tensor_from("fax.self_attn.mask", &[cells], &vec![1.0f32; cells]);
        let slots = ctx.tensor_from("fax.self_attn.slots", &[1], &[1u32]);
        let attended = ctx.tensor("fax.self_attn.attended", &[cells, d]);
        s.push(attention(
            ctx,
            "fax.self_attn.attend",
            &self.shape,
            (&qkv, &mask, &slots),
            (&self.table, None),
            &attended,
        )?);
        s.push(
            self.to_out
                .forward(ctx, &attended, &tokens, Epilogue::NONE)?,
        );
        let out = ctx.tensor("fax.bev", &[d, self.shape.height, self.shape.width]);
        s.push(transpose(
            ctx,
            "fax.self_attn.out_t",
            &tokens,
            &out,
            (1, cells, d),
        )?);
        Ok(out)
    }
}
