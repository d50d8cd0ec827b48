//! CoMoE and the FusionModule, as the CoBEVMoE authors released them, against the PyTorch
//! goldens (`tools/regenerate.py`), in both paths; the gate's guarantees; files of other kinds.

mod common;

use common::goldens::{check_case, Extra};
use common::{assert_close, ctx, golden, repo, tensor_f32};

use cobevmoe::model::Weights;
use cobevmoe::{Engine, RunOptions, Scene};

const TINY_STATIC_CASES: [&str; 2] = ["tiny_static_rot30", "tiny_static_five_agents"];
const FULL_CASES: [&str; 5] = [
    "full_agents_1",
    "full_agents_2",
    "full_agents_3",
    "full_agents_4",
    "full_agents_5",
];

#[test]
fn tiny_goldens_in_both_paths_reflect_padding_dynamic_pool() {
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    assert!(engine.has_comoe());
    for case in common::TINY_CASES {
        check_case(&mut engine, case, Extra { experts: true });
    }
}

#[test]
fn tiny_static_goldens_constant_padding_static_pool_no_residual_soft_fill() {
    let mut engine = Engine::load(ctx(), golden("tiny_static.safetensors")).unwrap();
    let m = engine.config().comoe.clone().unwrap();
    assert_eq!(
        (m.pool_type, m.padding_mode, m.use_residual),
        (
            cobevmoe::model::PoolType::Static,
            cobevmoe::ops::conv::PaddingMode::Zeros,
            false
        )
    );
    for case in TINY_STATIC_CASES {
        check_case(&mut engine, case, Extra { experts: true });
    }
}

/// The default model is the released architecture at full size, made as a user would: a
/// trainer's state_dict and config.yaml converted by tools/convert.py (f16).
#[test]
fn converted_full_size_model_on_1_to_5_agents_in_both_paths() {
    let mut engine = Engine::load(ctx(), repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    assert!(engine.has_comoe());
    for (n, case) in FULL_CASES.iter().enumerate() {
        let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
        assert_eq!(scene.agents(), n + 1, "{case}");
        check_case(&mut engine, case, Extra { experts: false });
    }
}

#[test]
fn the_gate_gives_a_lone_ego_everything_and_padding_nothing() {
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    let alone = Scene::open(golden("tiny_ego_only.scene.bin")).unwrap();
    let gate = engine
        .run(&alone, RunOptions::default())
        .unwrap()
        .gate
        .unwrap();
    assert_eq!(gate, vec![1.0, 0.0, 0.0]);
    let padded = Scene::open(golden("tiny_transforms_padded.scene.bin")).unwrap();
    let gate = engine
        .run(&padded, RunOptions::default())
        .unwrap()
        .gate
        .unwrap();
    assert_eq!(gate[2], 0.0, "the padded slot, fill -1e9");
    // A soft fill value (-2) gives the padded slot a share, as the released code does.
    let mut soft = Engine::load(ctx(), golden("tiny_static.safetensors")).unwrap();
    let scene = Scene::open(golden("tiny_static_rot30.scene.bin")).unwrap();
    let gate = soft
        .run(&scene, RunOptions::default())
        .unwrap()
        .gate
        .unwrap();
    assert!(gate[2] > 0.0, "fill -2: {gate:?}");
}

/// The tiny model's file with its tensors and config changed by `edit`.
fn edited_tiny(
    keep: impl Fn(&str) -> bool,
    extra: Vec<(String, Vec<f32>, Vec<usize>)>,
    config: impl FnOnce(&mut serde_json::Value),
) -> Vec<u8> {
    common::edited_golden(
        "tiny.safetensors",
        |tensors| {
            tensors.retain(|t| keep(&t.0));
            for (n, v, s) in extra {
                let bytes = bytemuck::cast_slice(&v).to_vec();
                tensors.push((n, safetensors::Dtype::F32, s, bytes));
            }
        },
        config,
    )
}

#[test]
fn a_file_without_comoe_runs_as_plain_cobevt() {
    let plain = edited_tiny(
        |n| !n.starts_with("comoe.") && !n.starts_with("fusion_module."),
        vec![],
        |c| {
            let o = c.as_object_mut().unwrap();
            o.remove("comoe");
            o.remove("fusion_module");
        },
    );
    let mut engine = Engine::new(ctx(), &Weights::from_bytes(&plain).unwrap()).unwrap();
    assert!(!engine.has_comoe());
    let scene = Scene::open(golden("tiny_rot30.scene.bin")).unwrap();
    let frame = common::run_dumped(&mut engine, &scene);
    assert!(frame.gate.is_none() && frame.se_weights.is_none());
    assert_eq!(&frame.fused, frame.f_c.as_ref().unwrap(), "fused = F_c");
    let e = std::fs::read(golden("tiny_rot30.expected.safetensors")).unwrap();
    assert_close(
        "plain CoBEVT: F_c",
        &frame.fused,
        &tensor_f32(&e, "f_c"),
        1e-4,
    );
}

fn load_error(bytes: &[u8]) -> String {
    match Weights::from_bytes(bytes).and_then(|w| Engine::new(ctx(), &w)) {
        Ok(_) => panic!("the file loaded"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn files_of_the_old_dmoe_variant_or_half_a_comoe_are_refused_by_name() {
    // A dmoe.* tensor: one clear error saying what changed.
    let old = edited_tiny(
        |_| true,
        vec![("dmoe.gate.weight".into(), vec![0.0; 96], vec![3, 32])],
        |_| {},
    );
    let err = load_error(&old);
    assert!(
        err.contains("'dmoe' variant") && err.contains("comoe"),
        "{err}"
    );
    // The old config section alone.
    let old = edited_tiny(
        |_| true,
        vec![],
        |c| {
            c["dmoe"] = serde_json::json!({"latent_dim": 32});
        },
    );
    assert!(load_error(&old).contains("'dmoe' variant"));
    // comoe tensors without their config.
    let headless = edited_tiny(
        |_| true,
        vec![],
        |c| {
            c.as_object_mut().unwrap().remove("comoe");
        },
    );
    let err = load_error(&headless);
    assert!(err.contains("has 'fusion_module' but no 'comoe'"), "{err}");
    let tensors_only = edited_tiny(
        |_| true,
        vec![],
        |c| {
            let o = c.as_object_mut().unwrap();
            o.remove("comoe");
            o.remove("fusion_module");
        },
    );
    let err = load_error(&tensors_only);
    assert!(
        err.contains("comoe.") && err.contains("no 'comoe'"),
        "{err}"
    );
    // A missing per-slot MLP tensor, named.
    let missing = edited_tiny(|n| n != "comoe.mlplist.2.fc1.bias", vec![], |_| {});
    let err = load_error(&missing);
    assert!(err.contains("comoe.mlplist.2.fc1.bias"), "{err}");
    // A pool that does not give mlp_input_dim values (the published cobevmoe_static.yaml).
    let mismatch = edited_tiny(
        |_| true,
        vec![],
        |c| {
            c["comoe"]["pool_type"] = "static".into();
            c["comoe"]["pool_kernel_size"] = 8.into();
        },
    );
    let err = load_error(&mismatch);
    assert!(
        err.contains("2048") && err.contains("mlp_input_dim is 16"),
        "{err}"
    );
    // Unknown option values are named by serde.
    let bad_mode = edited_tiny(
        |_| true,
        vec![],
        |c| {
            c["comoe"]["padding_mode"] = "mirror".into();
        },
    );
    let err = load_error(&bad_mode);
    assert!(err.contains("mirror") && err.contains("reflect"), "{err}");
}
