//! Camera scenes through the whole engine against the PyTorch reference (tools/camera_goldens.py):
//! the encoder's BEV maps, the fused map, probabilities and class maps, for 1 to 3 agents and
//! for images the engine resizes.

mod common;

use cobevmoe::{Engine, RunOptions, Scene};
use common::{ctx, expected, golden, tensor_f32};

/// The largest |got - want| relative to the largest |want|.
fn relative(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs() as f64));
    let diff = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((*g as f64 - *w as f64).abs()));
    diff / scale.max(1e-30)
}

fn check_case(engine: &mut Engine, case: &str, tol: f64) {
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let options = RunOptions {
        dump: true,
        probabilities: true,
        ..Default::default()
    };
    let frame = engine.run(&scene, options).unwrap();
    let e = expected(case);
    let bev = relative(
        frame.bev.as_ref().expect("a camera frame dumps its maps"),
        &tensor_f32(&e, "bev"),
    );
    let fused = relative(&frame.fused, &tensor_f32(&e, "fused"));
    eprintln!("{case}: bev relative {bev:.2e}, fused {fused:.2e}");
    assert!(bev <= tol, "{case}: bev relative difference {bev:e}");
    assert!(fused <= tol, "{case}: fused relative difference {fused:e}");
    for seg in &frame.segmentation {
        let want = tensor_f32(&e, &format!("{}_prob", seg.name));
        let prob = relative(seg.prob.as_ref().unwrap(), &want);
        assert!(prob <= tol, "{case}: {} probabilities {prob:e}", seg.name);
        let st = safetensors::SafeTensors::deserialize(&e).unwrap();
        let map = st.tensor(&format!("{}_map", seg.name)).unwrap();
        let same = seg
            .map
            .iter()
            .zip(map.data())
            .filter(|(a, b)| a == b)
            .count();
        let share = same as f64 / seg.map.len() as f64;
        assert!(
            share >= 0.999,
            "{case}: {} class maps {:.4} equal",
            seg.name,
            share
        );
    }
}

#[test]
fn camera_scenes_of_one_to_three_agents_match_pytorch() {
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    for n in 1..=3 {
        check_case(&mut engine, &format!("tiny_camera_agents_{n}"), 1e-4);
    }
}

#[test]
fn images_of_another_size_are_resized_as_the_reference_does() {
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    check_case(&mut engine, "tiny_camera_resized", 1e-4);
}
