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
pub mod model;
pub mod ops;
pub mod output;
pub mod picture;
pub mod points;
pub mod pose;
pub mod scene;
pub mod tensor;
pub mod tensor_file;

pub use engine::{check_scene, Engine, Frame, Iou, RunOptions, Segmentation, SelfCheck};
pub use error::{Error, Result};
pub use gpu::{AdapterChoice, GpuContext};
pub use scene::{Placement, Scene};

/// The shipped default model, by absolute path: found from any working directory, and from a
/// crate that depends on this one by path or git (the file lives beside these sources).
pub const DEFAULT_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/weights/cobevmoe-opv2v.safetensors"
);

/// The sample scene of the README, by absolute path (as [`DEFAULT_MODEL`]).
pub const SAMPLE_SCENE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/samples/three_cars.scene.bin");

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

/// The sample camera scene of the README (three cars, four 512 x 512 cameras each).
pub const SAMPLE_CAMERA_SCENE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/samples/three_cars_cameras.scene.bin"
);
