//! DMoE fusion against the PyTorch goldens, in both paths, and its gate's guarantees.

mod common;

use common::{golden, repo, tensor_f32};

use cobevmoe::model::Weights;
use cobevmoe::{Engine, RunOptions, Scene};
use common::{assert_close, ctx};
use safetensors::SafeTensors;

fn check_case(engine: &mut Engine, case: &str, tol: f32) {
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let e = std::fs::read(golden(&format!("{case}.expected.safetensors"))).unwrap();
    let want_gate = tensor_f32(&e, "gate");
    let want_fused = tensor_f32(&e, "fused");
    // Linear path (the default).
    let linear = engine.run(&scene, RunOptions::default()).unwrap();
    assert_close(
        &format!("{case}: gate (linear)"),
        linear.gate.as_ref().unwrap(),
        &want_gate,
        1e-5,
    );
    assert_close(
        &format!("{case}: DMoE output (linear)"),
        &linear.fused,
        &want_fused,
        tol,
    );
    // Per-expert path, with the diagnostics.
    let per = engine
        .run(
            &scene,
            RunOptions {
                diagnostics: true,
                ..Default::default()
            },
        )
        .unwrap();
    assert_close(
        &format!("{case}: gate (per expert)"),
        per.gate.as_ref().unwrap(),
        &want_gate,
        1e-5,
    );
    assert_close(
        &format!("{case}: DMoE output (per expert)"),
        &per.fused,
        &want_fused,
        tol,
    );
    let d = per.diagnostics.as_ref().unwrap();
    assert_close(
        &format!("{case}: experts"),
        &d.experts,
        &tensor_f32(&e, "experts"),
        tol,
    );
    let (pcd, deml) = (
        tensor_f32(&e, "pcd")[0] as f64,
        tensor_f32(&e, "deml")[0] as f64,
    );
    assert!(
        (d.pcd - pcd).abs() <= tol as f64,
        "{case}: PCD {} vs {pcd}",
        d.pcd
    );
    assert!(
        (d.deml - deml).abs() <= tol as f64 * deml.abs().max(1.0),
        "{case}: DEML {} vs {deml}",
        d.deml
    );
    eprintln!(
        "{case}: PCD {:.6} (ref {pcd:.6}), DEML {:.6} (ref {deml:.6})",
        d.pcd, d.deml
    );
    // The two paths agree with each other.
    assert_close(
        &format!("{case}: linear vs per expert"),
        &linear.fused,
        &per.fused,
        1e-4,
    );
}

#[test]
fn tiny_goldens_in_both_paths() {
    let mut engine =
        Engine::new(ctx(), &Weights::open(golden("tiny.safetensors")).unwrap()).unwrap();
    assert!(engine.has_dmoe());
    for case in common::TINY_CASES {
        check_case(&mut engine, case, 1e-4);
    }
}

#[test]
fn full_size_golden_in_both_paths() {
    let weights = repo("weights/cobevmoe-opv2v.safetensors");
    let mut engine = Engine::load(ctx(), weights).unwrap();
    check_case(&mut engine, "full_three_agents", 1e-3);
}

#[test]
fn the_gate_gives_a_lone_ego_everything_and_padding_nothing() {
    let mut engine =
        Engine::new(ctx(), &Weights::open(golden("tiny.safetensors")).unwrap()).unwrap();
    let alone = Scene::open(golden("tiny_ego_only.scene.bin")).unwrap();
    let gate = engine
        .run(&alone, RunOptions::default())
        .unwrap()
        .gate
        .unwrap();
    assert_eq!(gate, vec![1.0, 0.0, 0.0]);
    // Five agents for three slots: one out of range and one in excess are dropped; the two
    // collaborators that got slots share the weight with the ego, and nothing else gets any.
    let crowded = Scene::open(golden("tiny_five_agents.scene.bin")).unwrap();
    let frame = engine.run(&crowded, RunOptions::default()).unwrap();
    assert_eq!(frame.dropped.len(), 2);
    let gate = frame.gate.unwrap();
    assert!(gate.iter().all(|&a| a > 0.0) && (gate.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    let padded = Scene::open(golden("tiny_transforms_padded.scene.bin")).unwrap();
    let gate = engine
        .run(&padded, RunOptions::default())
        .unwrap()
        .gate
        .unwrap();
    assert_eq!(gate[2], 0.0, "the padded slot");
}

#[test]
fn a_file_without_dmoe_runs_as_plain_cobevt() {
    let bytes = std::fs::read(golden("tiny.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<_> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("dmoe."))
        .collect();
    let plain = safetensors::serialize(kept, meta.metadata().clone()).unwrap();
    let mut engine = Engine::new(ctx(), &Weights::from_bytes(&plain).unwrap()).unwrap();
    assert!(!engine.has_dmoe());
    let scene = Scene::open(golden("tiny_rot30.scene.bin")).unwrap();
    let frame = common::run_dumped(&mut engine, &scene);
    assert!(frame.gate.is_none());
    assert_eq!(&frame.fused, frame.f_c.as_ref().unwrap(), "fused = F_c");
    let e = std::fs::read(golden("tiny_rot30.expected.safetensors")).unwrap();
    assert_close(
        "plain CoBEVT: F_c",
        &frame.fused,
        &tensor_f32(&e, "f_c"),
        1e-4,
    );
}
