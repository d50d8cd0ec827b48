//! The scene reader and validator, and the host's frame planning, on arbitrary bytes: any
//! input must give a scene or an error, never a panic. A LiDAR scene is also planned against
//! the tiny LiDAR model and every agent's points voxelised (bounded by the config's caps).
#![no_main]

use std::sync::OnceLock;

use cobevmoe::model::geometry::plan_frame;
use cobevmoe::model::{ModelConfig, Weights};
use cobevmoe::Scene;
use libfuzzer_sys::fuzz_target;

fn config() -> &'static ModelConfig {
    static CONFIG: OnceLock<ModelConfig> = OnceLock::new();
    CONFIG.get_or_init(|| {
        Weights::from_bytes(include_bytes!("../micro.safetensors"))
            .expect("the micro model loads")
            .config
    })
}

fn lidar_config() -> &'static ModelConfig {
    static CONFIG: OnceLock<ModelConfig> = OnceLock::new();
    CONFIG.get_or_init(|| {
        Weights::from_bytes(include_bytes!("../../tests/golden/lidar/tiny_lidar.safetensors"))
            .expect("the tiny LiDAR model loads")
            .config
    })
}

fuzz_target!(|data: &[u8]| {
    if let Ok(scene) = Scene::from_bytes(data) {
        if let (Some(points), Ok(plan)) = (&scene.points, plan_frame(lidar_config(), &scene)) {
            let lidar = lidar_config().lidar.as_ref().unwrap();
            let mut vox = cobevmoe::points::Voxelizer::new(lidar.pillar_grid());
            for &i in &plan.selection.kept {
                let p = vox.voxelize(points.agent(i));
                assert!(p.len() <= lidar.max_voxel);
                assert!(p.points.len() / 4 <= lidar.max_voxel * lidar.max_points_per_voxel);
            }
        }
        if let Ok(plan) = plan_frame(config(), &scene) {
            assert_eq!(plan.cav.len(), config().slots());
            assert!(plan.feature_maps.iter().flatten().flatten().all(|v| v.is_finite()));
        }
        let _ = scene.to_bytes();
    }
});
