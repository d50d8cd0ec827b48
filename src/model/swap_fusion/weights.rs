//! The encoder's tensors, in the official names.

use crate::error::{Error, Result};
use crate::model::weights::TensorSpec;
use crate::model::{Matrix, ModelConfig, Weights};
use crate::ops::attention::{AttentionShape, Partition};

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

/// Every tensor of the encoder under `prefix`, in the official names, as its loader reads them
/// (the index buffers are optional): what a weights file must hold, and what writers of test
/// models produce.
pub fn tensor_specs(config: &ModelConfig, prefix: &str) -> Vec<TensorSpec> {
    let recorder = Weights::recorder(config.clone());
    SwapFusionWeights::load(&recorder, prefix).expect("a recorder answers every lookup");
    recorder.recorded()
}
