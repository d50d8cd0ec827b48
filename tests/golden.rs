//! Golden-output regression tests: the engine against tensors the PyTorch reference in `tools/`
//! computed (in float64) for the scenes in `tests/golden/` (`tools/regenerate.py` makes them).
//! Tolerances are docs/numerics.md section 8: 1e-4 with f32 weights, 1e-3 with f16 weights.

mod common;

use common::golden;

use std::path::Path;

use cobevmoe::model::Weights;
use cobevmoe::Engine;
use common::{assert_close, ctx, repo};
use safetensors::SafeTensors;

struct Expected {
    bytes: Vec<u8>,
}

impl Expected {
    fn open(case: &str) -> Self {
        let path = golden(&format!("{case}.expected.safetensors"));
        Expected {
            bytes: std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        }
    }
    fn f32(&self, name: &str) -> Vec<f32> {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st
            .tensor(name)
            .unwrap_or_else(|e| panic!("golden tensor {name}: {e}"));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        bytemuck::pod_collect_to_vec(t.data())
    }
}

fn engine_for(weights: &Path) -> Engine {
    Engine::new(ctx(), &Weights::open(weights).unwrap()).unwrap()
}

/// The fusion encoder on the reference's warped maps and ROI masks must give its F_c.
fn check_fusion(engine: &mut Engine, case: &str, tol: f32) {
    let e = Expected::open(case);
    let got = engine.fuse(&e.f32("warped"), &e.f32("roi_mask")).unwrap();
    assert_close(&format!("{case}: F_c"), &got, &e.f32("f_c"), tol);
}

#[test]
fn tiny_model_fusion_matches_pytorch_on_every_scene() {
    let mut engine = engine_for(&golden("tiny.safetensors"));
    for case in common::TINY_CASES {
        check_fusion(&mut engine, case, 1e-4);
    }
}

#[test]
fn default_model_fusion_matches_pytorch_full_size() {
    let weights = repo("weights/cobevmoe-opv2v.safetensors");
    let mut engine = engine_for(&weights);
    check_fusion(&mut engine, "full_agents_3", 1e-3);
}
