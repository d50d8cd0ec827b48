//! The whole SwapFusion encoder on the GPU against the CPU reference, and the weight errors.

mod common;

use cobevmoe::model::swap_fusion::{swap_fusion_ref, SwapFusionWeights};
use cobevmoe::model::Weights;
use cobevmoe::{Engine, Error};
use common::{assert_close, config, ctx, random_model, random_model_with, rng, uniform, Storage};

#[allow(clippy::too_many_arguments)]
fn check_encoder(
    c: usize,
    hw: usize,
    slots: usize,
    depth: usize,
    window: usize,
    real: usize,
    storage: Storage,
    seed: u64,
) {
    let cfg = config(c, hw, slots, depth, window, 32.min(c), 2 * c);
    let weights = Weights::from_bytes(&random_model(&cfg, seed, storage)).unwrap();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    let mut r = rng(seed + 1);
    let mask = common::agent_mask(&mut r, slots, hw * hw, real);
    // Padded slots carry zero features, as the engine's callers send them.
    let mut x = uniform(&mut r, slots * c * hw * hw, 1.0);
    x[real * c * hw * hw..].fill(0.0);
    let got = engine.fuse(&x, &mask).unwrap();
    let want = swap_fusion_ref(
        &cfg,
        &SwapFusionWeights::load(&weights, "fusion_net.").unwrap(),
        &x,
        &mask,
    );
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    eprintln!("F_c max |value| {scale}");
    assert_close(
        &format!("encoder C={c} {hw}x{hw} L={slots} depth={depth}, {real} real"),
        &got,
        &want,
        1e-4,
    );
}

#[test]
fn full_size_encoder_matches_reference() {
    // The OPV2V shape: 3 blocks, 5 slots, 128 x 32 x 32, window 8, 4 heads of 32.
    check_encoder(128, 32, 5, 3, 8, 3, Storage::F32, 100);
}

#[test]
fn tiny_encoder_matches_reference_for_every_agent_count() {
    for real in 1..=5 {
        check_encoder(32, 16, 5, 1, 4, real, Storage::F32, 200 + real as u64);
    }
}

#[test]
fn tiny_encoder_with_f16_weights_matches_reference() {
    check_encoder(32, 16, 3, 2, 4, 2, Storage::F16, 300);
}

#[test]
fn a_frame_is_one_schedule_reused() {
    let cfg = config(32, 16, 3, 1, 4, 32, 64);
    let weights = Weights::from_bytes(&random_model(&cfg, 400, Storage::F32)).unwrap();
    // A context of its own: other tests compile pipelines on the shared one meanwhile. It
    // chooses kernels by rule: the dispatch count below is the rule's kernels' (a measured
    // choice of a buffer kernel instead of a texel-copy one changes it).
    let ctx = std::sync::Arc::new(
        cobevmoe::GpuContext::with_options(cobevmoe::gpu::ContextOptions {
            tuning: Some(cobevmoe::gpu::TuningOptions::rule()),
            ..Default::default()
        })
        .unwrap(),
    );
    let mut engine = Engine::new(ctx.clone(), &weights).unwrap();
    // Counted by what the engine asks for: the thread making the last run's remembered
    // pipelines (another test's, maybe) may still be adding to what is made.
    let pipelines = ctx.pipelines_asked();
    let mut r = rng(401);
    let x = uniform(&mut r, 3 * 32 * 256, 1.0);
    let mask = common::agent_mask(&mut r, 3, 256, 3);
    let first = engine.fuse(&x, &mask).unwrap();
    let second = engine.fuse(&x, &mask).unwrap();
    assert_eq!(
        first, second,
        "the same frame twice must give the same bits"
    );
    assert_eq!(
        ctx.pipelines_asked(),
        pipelines,
        "running frames asked for new pipelines"
    );
    // Warp (it writes SwapFusion's token-major input too) and ROI mask; per block 2 x (norm, q,
    // kv, attention, out) + 2 x (norm, fc1, fc2); head: 4; decoder: 2 convs per stage (1 stage),
    // the heads conv, one softmax-argmax. Where subgroups are the fast path, the rule's
    // attention reads qkv from a texel copy its prelude makes (the bias table's is made at
    // build; the mask is read from its buffer).
    let copies = if cobevmoe::ops::kernels::subgroup_size(&ctx).is_some() {
        2
    } else {
        0
    };
    assert_eq!(
        engine.dispatches_per_frame(),
        2 + 16 + copies + 4 + 2 + 1 + 1
    );
}

#[test]
fn bad_frames_are_rejected() {
    let cfg = config(32, 16, 3, 1, 4, 32, 64);
    let mut engine = Engine::new(
        ctx(),
        &Weights::from_bytes(&random_model(&cfg, 500, Storage::F32)).unwrap(),
    )
    .unwrap();
    let n = 3 * 32 * 256;
    let ones = vec![1.0; 3 * 256];
    let err = engine
        .fuse(&vec![0.0; n - 1], &ones)
        .unwrap_err()
        .to_string();
    assert!(err.contains("features hold"), "{err}");
    let mut x = vec![0.0; n];
    x[5 * 256] = f32::NAN;
    let err = engine.fuse(&x, &ones).unwrap_err().to_string();
    assert!(
        err.contains("non-finite value at slot 0, channel 5"),
        "{err}"
    );
    let mut mask = ones.clone();
    mask[3] = 0.0;
    let err = engine.fuse(&vec![0.0; n], &mask).unwrap_err().to_string();
    assert!(err.contains("ego slot"), "{err}");
}

// ---- weight errors: each names the tensor at fault ----

fn load_error(
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>),
) -> Error {
    let cfg = config(32, 16, 3, 1, 4, 32, 64);
    let bytes = random_model_with(&cfg, 600, Storage::F32, edit);
    match Weights::from_bytes(&bytes) {
        Err(e) => e,
        Ok(w) => match Engine::new(ctx(), &w) {
            Err(e) => e,
            Ok(_) => panic!("weights loaded"),
        },
    }
}

const QKV: &str = "fusion_net.layers.0.grid_attention.fn.to_qkv.weight";

#[test]
fn missing_tensor_is_named() {
    let err = load_error(|t| t.retain(|(n, ..)| n != QKV));
    assert!(
        matches!(err, Error::MissingTensor(ref n) if n == QKV),
        "{err}"
    );
    assert_eq!(
        err.to_string(),
        format!("weights file: missing tensor '{QKV}'")
    );
}

#[test]
fn misshaped_tensor_is_named() {
    let err = load_error(|t| {
        let e = t.iter_mut().find(|(n, ..)| n == QKV).unwrap();
        e.2 = vec![32, 96];
    });
    assert!(
        matches!(err, Error::TensorShape { ref name, .. } if name == QKV),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("shape [32, 96], expected [96, 32]"),
        "{err}"
    );
}

#[test]
fn wrongly_typed_tensor_is_named() {
    let name = "fusion_net.mlp_head.3.bias";
    let err = load_error(|t| {
        let e = t.iter_mut().find(|(n, ..)| n == name).unwrap();
        e.1 = safetensors::Dtype::I32;
    });
    assert!(
        matches!(err, Error::TensorDtype { name: ref n, .. } if n == name),
        "{err}"
    );
    assert!(err.to_string().contains("I32"), "{err}");
    // An index buffer stored as floats is wrong too.
    let index = "fusion_net.layers.0.window_attention.fn.relative_position_index";
    let err = load_error(|t| {
        let e = t.iter_mut().find(|(n, ..)| n == index).unwrap();
        e.1 = safetensors::Dtype::F64;
    });
    assert!(err.to_string().contains(index), "{err}");
}

#[test]
fn wrong_relative_position_index_is_named() {
    let index = "fusion_net.layers.0.window_attention.fn.relative_position_index";
    let err = load_error(|t| {
        let e = t.iter_mut().find(|(n, ..)| n == index).unwrap();
        e.3[8..16].copy_from_slice(&7i64.to_le_bytes());
    });
    assert!(
        matches!(err, Error::TensorValue { ref name, .. } if name == index),
        "{err}"
    );
}

#[test]
fn non_finite_weights_are_named() {
    let name = "fusion_net.layers.0.window_ffd.fn.net.0.bias";
    let err = load_error(|t| {
        let e = t.iter_mut().find(|(n, ..)| n == name).unwrap();
        e.3[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert!(
        err.to_string().contains(name) && err.to_string().contains("NaN"),
        "{err}"
    );
}

#[test]
fn files_that_are_not_models_are_rejected() {
    let err = Weights::from_bytes(b"not a safetensors file")
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("not a safetensors file"), "{err}");
    let no_config = common::write_tensors(Vec::new(), &[]);
    let err = Weights::from_bytes(&no_config).err().unwrap().to_string();
    assert!(err.contains("no 'config'"), "{err}");
    let err = Weights::open("/nonexistent/model.safetensors")
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("/nonexistent/model.safetensors"), "{err}");
}

/// The tensors the loaders read (recorded by running them on `Weights::recorder`) are exactly
/// the tensors the PyTorch reference exports, by name and shape, for every shipped model.
#[test]
fn the_loaders_read_exactly_the_reference_models_tensors() {
    for file in [
        "tests/golden/tiny.safetensors",
        "tests/golden/tiny_static.safetensors",
        "weights/cobevmoe-opv2v.safetensors",
        "fuzz/micro.safetensors",
    ] {
        let bytes = std::fs::read(common::repo(file)).unwrap();
        let config = Weights::from_bytes(&bytes).unwrap().config;
        let mut specs: Vec<(String, Vec<usize>)> =
            cobevmoe::model::ModelWeights::tensor_specs(&config)
                .unwrap()
                .into_iter()
                .map(|s| (s.name, s.shape))
                .collect();
        let (tensors, _) = common::read_tensors(&bytes);
        let mut stored: Vec<(String, Vec<usize>)> =
            tensors.into_iter().map(|t| (t.0, t.2)).collect();
        specs.sort();
        stored.sort();
        assert_eq!(specs, stored, "{file}");
    }
}
