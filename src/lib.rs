//! cobevmoe: a GPU inference runtime for CoBEVMoE collaborative BEV perception.
//!
//! Build an [`Engine`] once from a weights file on a [`GpuContext`], then run frames on it.
//! Every kernel is hand-written WGSL (`shaders/`) run through wgpu; each has a plain CPU
//! reference in [`ops`] that the tests hold it to.

pub mod engine;
pub mod error;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod output;
pub mod picture;
pub mod scene;

pub use engine::{Engine, Frame, Iou, RunOptions, Segmentation};
pub use error::{Error, Result};
pub use gpu::{AdapterChoice, GpuContext};
pub use scene::{Placement, Scene};
