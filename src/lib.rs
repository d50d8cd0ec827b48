//! cobevmoe: a GPU inference runtime for CoBEVMoE collaborative BEV perception.
//!
//! Build an [`Engine`] once from a weights file on a [`GpuContext`], then run frames on it.
//! Every kernel is hand-written WGSL (`shaders/`) run through wgpu; each has a plain CPU
//! reference in [`ops`] that the tests hold it to.

pub mod camera;
pub mod detection;
pub mod engine;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod message;
pub mod model;
pub mod ops;
pub mod output;
pub mod picture;
pub mod points;
pub mod pose;
pub mod scene;
pub mod tensor;
pub mod tensor_file;

pub use engine::{
    check_scene, DispatchTime, Ego, EgoInput, Engine, Frame, Iou, MessageOptions, Outcome, Receipt,
    RunOptions, Segmentation, SelfCheck, Stream, Ticket, MAX_STREAM_DEPTH, STREAM_DEPTH,
};
pub use error::{Error, Result};
pub use gpu::{AdapterChoice, GpuContext};
pub use message::{Encoding, Message};
pub use scene::{Placement, Scene};

/// The shipped default model, by absolute path: found from any working directory, and from a
/// crate that depends on this one by path or git (the file lives beside these sources). CoBEVMoE
/// trained on the synthetic world of `tools/world` (128 x 128 cameras; `weights/README.md`).
pub const DEFAULT_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/weights/cobevmoe-world.safetensors"
);

/// The released CoBEVMoE at its full OPV2V configuration (four 512 x 512 cameras) with seeded
/// weights: what the full-size goldens and benchmarks run, not a trained model.
pub const SEEDED_OPV2V_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/weights/cobevmoe-opv2v.safetensors"
);

/// The sample scene of the README, by absolute path (as [`DEFAULT_MODEL`]): three cars of a
/// held-out town of the synthetic world, as BEV maps from the default model's camera encoder,
/// with the ego's ground truth.
pub const SAMPLE_SCENE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/samples/world.scene.bin");

/// The LiDAR model `cobevmoe-infer` takes for a LiDAR scene when none is named (the published
/// DAIR-V2X sizes, seeded: no trained LiDAR checkpoint can be had here).
pub const DEFAULT_LIDAR_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/weights/cobevmoe-dair-lidar.safetensors"
);

/// The LiDAR sample scene: a vehicle and a roadside unit at a junction of the synthetic world,
/// with truth boxes.
pub const SAMPLE_LIDAR_SCENE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/samples/junction_lidar.scene.bin"
);

/// The sample camera scene of the README: the same three cars as [`SAMPLE_SCENE`], four
/// 128 x 128 cameras each, with the ego's ground truth.
pub const SAMPLE_CAMERA_SCENE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/samples/world_cameras.scene.bin"
);
