//! The model: its config and weights, then one module per stage of the paper's pipeline.

pub mod comoe;
pub mod compressor;
pub mod config;
pub mod decoder;
pub mod encoder;
pub mod geometry;
pub mod layers;
pub mod lidar;
pub mod lidar_config;
pub mod stage;
pub mod sttf;
pub mod swap_fusion;
pub mod weights;

pub use config::{
    ComoeConfig, EncoderConfig, FaxConfig, FusionConfig, FusionModuleConfig, ModelConfig, PoolType,
};
pub use weights::{HostTensor, Matrix, TensorData, TensorSpec, Weights};

use crate::error::Result;

/// Every stage's weights, read and checked on the host (no GPU needed): what `Engine::new`
/// uploads, and what the weights fuzz target exercises.
pub struct ModelWeights {
    pub fusion: swap_fusion::SwapFusionWeights,
    /// The NaiveCompressor, when the config has a compression ratio.
    pub compressor: Option<compressor::CompressorWeights>,
    pub comoe: Option<comoe::ComoeWeights>,
    /// The segmentation head (decoder and heads), when the model has one.
    pub decoder: Option<decoder::DecoderWeights>,
    /// The camera encoder, when the model has one.
    pub encoder: Option<encoder::EncoderWeights>,
    /// The LiDAR encoder and the detection head, when the model has them.
    pub lidar: Option<lidar::LidarWeights>,
    pub detection: Option<lidar::DetectionWeights>,
}

impl ModelWeights {
    /// Every tensor of every stage the engine runs, for `config`, as the loaders read them.
    pub fn tensor_specs(config: &ModelConfig) -> Result<Vec<TensorSpec>> {
        let recorder = Weights::recorder(config.clone());
        Self::load(&recorder)?;
        Ok(recorder.recorded())
    }

    pub fn load(w: &Weights) -> Result<Self> {
        Ok(ModelWeights {
            fusion: swap_fusion::SwapFusionWeights::load(w, "fusion_net.")?,
            compressor: compressor::CompressorWeights::load(w)?,
            comoe: comoe::ComoeWeights::load(w)?,
            decoder: decoder::DecoderWeights::load(w)?,
            encoder: encoder::EncoderWeights::load(w)?,
            lidar: lidar::LidarWeights::load(w)?,
            detection: lidar::DetectionWeights::load(w)?,
        })
    }
}
