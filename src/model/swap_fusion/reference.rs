//! The CPU reference of the whole encoder, in f32 on the host, that the GPU stage is held to.

use super::weights::{attention_shape, AttentionWeights, FeedForwardWeights, SwapFusionWeights};
use crate::model::layers::NORM_EPS;
use crate::model::ModelConfig;
use crate::ops::agent_mean::agent_mean_ref;
use crate::ops::attention::{attention_ref, Partition};
use crate::ops::gemm::{gemm_ref, Activation};
use crate::ops::layer_norm::layer_norm_ref;
use crate::ops::transpose::transpose_ref;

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
        let y = layer_norm_ref(t, &a.norm.gamma, &a.norm.beta, c, NORM_EPS);
        let qkv = gemm_ref(
            &y,
            &a.to_qkv.weight.to_f32(),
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
            &a.to_out.weight.to_f32(),
            None,
            rows,
            c,
            c,
            Activation::None,
            Some(t),
        );
    };
    let feed = |t: &mut Vec<f32>, f: &FeedForwardWeights| {
        let y = layer_norm_ref(t, &f.norm.gamma, &f.norm.beta, c, NORM_EPS);
        let h = gemm_ref(
            &y,
            &f.fc1.weight.to_f32(),
            f.fc1.bias.as_deref(),
            rows,
            c,
            hidden,
            Activation::Gelu,
            None,
        );
        *t = gemm_ref(
            &h,
            &f.fc2.weight.to_f32(),
            f.fc2.bias.as_deref(),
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
    let y = layer_norm_ref(&mean, &w.head_norm.gamma, &w.head_norm.beta, c, NORM_EPS);
    let fc = gemm_ref(
        &y,
        &w.head.weight.to_f32(),
        w.head.bias.as_deref(),
        hw,
        c,
        c,
        Activation::None,
        None,
    );
    transpose_ref(&fc, 1, hw, c)
}
