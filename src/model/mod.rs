//! The model: its config and weights, then one module per stage of the paper's pipeline.

pub mod config;
pub mod decoder;
pub mod dmoe;
pub mod geometry;
pub mod swap_fusion;
pub mod weights;

pub use config::{FusionConfig, ModelConfig};
pub use weights::{HostTensor, Matrix, TensorData, Weights};
