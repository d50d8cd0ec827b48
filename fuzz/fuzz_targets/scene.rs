//! The scene reader and validator, and the host's frame planning, on arbitrary bytes: any
//! input must give a scene or an error, never a panic.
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

fuzz_target!(|data: &[u8]| {
    if let Ok(scene) = Scene::from_bytes(data) {
        if let Ok(plan) = plan_frame(config(), &scene) {
            assert_eq!(plan.cav.len(), config().slots());
            assert!(plan.feature_maps.iter().flatten().flatten().all(|v| v.is_finite()));
        }
        let _ = scene.to_bytes();
    }
});
