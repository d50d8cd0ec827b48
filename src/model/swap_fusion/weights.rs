//! The encoder's tensors, in the official names.

use crate::error::{Error, Result};
use crate::model::layers::{LayerNorm, Linear};
use crate::model::weights::{TensorSpec, Vb};
use crate::model::{ModelConfig, Weights};
use crate::ops::attention::{AttentionShape, Partition};

/// `PreNormResidual(Attention)`: `norm`, then `fn.to_qkv` (no bias), the attention with its
/// relative position bias, `fn.to_out.0` (no bias).
pub struct AttentionWeights {
    /// The module's name (`fusion_net.layers.0.window_attention`).
    pub name: String,
    pub norm: LayerNorm,
    pub to_qkv: Linear,
    pub to_out: Linear,
    /// [(2L-1)(2ws-1)^2, heads]
    pub bias_table: Vec<f32>,
}

/// `PreNormResidual(FeedForward)`: `norm`, then `fn.net.0` (GELU) and `fn.net.3`.
pub struct FeedForwardWeights {
    pub norm: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
}

pub struct BlockWeights {
    pub window_attention: AttentionWeights,
    pub window_ffd: FeedForwardWeights,
    pub grid_attention: AttentionWeights,
    pub grid_ffd: FeedForwardWeights,
}

/// The encoder: `layers.{j}` and the head `mlp_head.2` (LayerNorm), `mlp_head.3` (Linear).
pub struct SwapFusionWeights {
    pub blocks: Vec<BlockWeights>,
    pub head_norm: LayerNorm,
    pub head: Linear,
}

impl AttentionWeights {
    fn load(vb: &Vb, config: &ModelConfig, shape: &AttentionShape) -> Result<Self> {
        let c = config.channels();
        let f = vb.pp("fn");
        let bias_table = f
            .pp("relative_position_bias_table")
            .f32("weight", &[shape.table_rows(), shape.heads])?;
        // The checkpoint's index buffer must be the one we compute, or its table means
        // something else.
        let n = shape.tokens_per_group();
        if let Some(index) = f.optional_index("relative_position_index", &[n, n])? {
            for i in 0..n {
                for j in 0..n {
                    if index[i * n + j] != shape.relative_index(i, j) as i64 {
                        return Err(Error::TensorValue {
                            name: f.name("relative_position_index"),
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
            name: vb.prefix().to_string(),
            norm: LayerNorm::load(&vb.pp("norm"), c)?,
            to_qkv: Linear::load(&f.pp("to_qkv"), 3 * c, c, false)?,
            to_out: Linear::load(&f.pp("to_out").pp(0), c, c, false)?,
            bias_table,
        })
    }
}

impl FeedForwardWeights {
    fn load(vb: &Vb, config: &ModelConfig) -> Result<Self> {
        let c = config.channels();
        let hidden = config.fax_fusion.mlp_dim;
        let net = vb.pp("fn").pp("net");
        Ok(FeedForwardWeights {
            norm: LayerNorm::load(&vb.pp("norm"), c)?,
            fc1: Linear::load(&net.pp(0), hidden, c, true)?,
            fc2: Linear::load(&net.pp(3), c, hidden, true)?,
        })
    }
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
        let vb = match prefix.trim_end_matches('.') {
            "" => w.vb(),
            p => w.vb().pp(p),
        };
        let c = config.channels();
        let window = attention_shape(config, Partition::Window);
        let grid = attention_shape(config, Partition::Grid);
        let blocks = (0..config.fax_fusion.depth)
            .map(|j| {
                let vb = vb.pp("layers").pp(j);
                Ok(BlockWeights {
                    window_attention: AttentionWeights::load(
                        &vb.pp("window_attention"),
                        config,
                        &window,
                    )?,
                    window_ffd: FeedForwardWeights::load(&vb.pp("window_ffd"), config)?,
                    grid_attention: AttentionWeights::load(
                        &vb.pp("grid_attention"),
                        config,
                        &grid,
                    )?,
                    grid_ffd: FeedForwardWeights::load(&vb.pp("grid_ffd"), config)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let head = vb.pp("mlp_head");
        Ok(SwapFusionWeights {
            blocks,
            head_norm: LayerNorm::load(&head.pp(2), c)?,
            head: Linear::load(&head.pp(3), c, c, true)?,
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
