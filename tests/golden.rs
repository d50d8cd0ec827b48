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

/// The tiny model with the NaiveCompressor (ratio 4, `naive_compressor.*`), converted from a
/// checkpoint by tools/convert.py: its two padded-slot cases through every stage.
const COMPRESS_CASES: [&str; 2] = ["tiny_compress_rot30", "tiny_compress_five_agents"];

#[test]
fn compression_model_matches_pytorch_at_the_compressor_and_every_later_stage() {
    use common::goldens::{assert_relative, check_case, Extra};
    let mut engine = engine_for(&golden("tiny_compress.safetensors"));
    assert_eq!(engine.config().compression_ratio(), Some(4));
    for case in COMPRESS_CASES {
        let e = Expected::open(case);
        let scene = cobevmoe::Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
        let f = common::run_dumped(&mut engine, &scene);
        // The compressor's stage: its two halves' outputs, for the kept agents only.
        let compressed = f
            .compressed
            .as_ref()
            .expect("the compressed maps with dump");
        assert_eq!(compressed.len(), f.kept.len() * 8 * 16 * 16, "{case}");
        assert_close(
            &format!("{case}: compressed"),
            compressed,
            &e.f32("compressed"),
            1e-4,
        );
        assert_close(
            &format!("{case}: restored"),
            f.restored.as_ref().unwrap(),
            &e.f32("restored"),
            1e-4,
        );
        // What the warp made of them (padded slots zero), F_c, then the whole frame.
        assert_close(
            &format!("{case}: warped"),
            f.warped.as_ref().unwrap(),
            &e.f32("warped"),
            1e-4,
        );
        assert_relative(
            &format!("{case}: F_c"),
            f.f_c.as_ref().unwrap(),
            &e.f32("f_c"),
            1e-4,
        );
        // The output file carries both maps under their names, at their shapes.
        let bytes = cobevmoe::output::output_bytes(&f, engine.config(), engine.identity()).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let n = f.kept.len();
        assert_eq!(st.tensor("compressed").unwrap().shape(), [n, 8, 16, 16]);
        assert_eq!(st.tensor("restored").unwrap().shape(), [n, 32, 16, 16]);
        let stages: Vec<&str> = f.stage_ms.iter().map(|s| s.0).collect();
        if !stages.is_empty() {
            assert_eq!(stages[..2], ["compress", "warp"], "{case}: stage order");
        }
        check_case(&mut engine, case, Extra { experts: true });
    }
}

/// The compressor's two halves are the stage's only dispatches (three convs), and its CPU
/// reference (folded weights) agrees with the GPU on the kept agents.
#[test]
fn compression_stage_is_three_convs_and_its_cpu_reference_agrees() {
    use cobevmoe::model::{compressor::CompressorWeights, ModelWeights};
    let weights = Weights::open(golden("tiny_compress.safetensors")).unwrap();
    let plain = engine_for(&golden("tiny.safetensors"));
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    assert_eq!(
        engine.dispatches_per_frame(),
        plain.dispatches_per_frame() + 3,
        "the compressor adds its encoder's conv and its decoder's two"
    );
    let k: CompressorWeights = ModelWeights::load(&weights).unwrap().compressor.unwrap();
    assert_eq!((k.ratio, k.compressed_channels()), (4, 8));
    let case = "tiny_compress_rot30";
    let scene = cobevmoe::Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let f = common::run_dumped(&mut engine, &scene);
    let (code, restored) = k.reference(&scene.features, f.kept.len(), (16, 16));
    assert_close(
        "CPU compressed",
        f.compressed.as_ref().unwrap(),
        &code,
        1e-4,
    );
    assert_close(
        "CPU restored",
        f.restored.as_ref().unwrap(),
        &restored,
        1e-4,
    );
}

/// A file whose config and tensors disagree about the compressor is refused, each fault in
/// its own words; so is a ratio that does not divide the channels.
#[test]
fn compressor_files_that_disagree_with_their_config_are_refused() {
    let load_error = |bytes: Vec<u8>| match Weights::from_bytes(&bytes) {
        Ok(w) => match Engine::new(ctx(), &w) {
            Ok(_) => panic!("the file loaded"),
            Err(e) => e.to_string(),
        },
        Err(e) => e.to_string(),
    };
    let no_ratio = common::edited_golden(
        "tiny_compress.safetensors",
        |_| {},
        |c| {
            c.as_object_mut().unwrap().remove("compression");
        },
    );
    let err = load_error(no_ratio);
    assert!(
        err.contains("naive_compressor.") && err.contains("no compression ratio"),
        "{err}"
    );
    let no_tensors = common::edited_golden(
        "tiny_compress.safetensors",
        |t| t.retain(|t| !t.0.starts_with("naive_compressor.")),
        |_| {},
    );
    let err = load_error(no_tensors);
    assert!(
        err.contains("missing tensor 'naive_compressor.encoder."),
        "{err}"
    );
    let bad_ratio = common::edited_golden(
        "tiny_compress.safetensors",
        |_| {},
        |c| c["compression"] = serde_json::json!(3),
    );
    let err = load_error(bad_ratio);
    assert!(
        err.contains("compression (3) must divide the map's channels"),
        "{err}"
    );
}
