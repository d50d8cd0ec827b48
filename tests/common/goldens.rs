//! The end-to-end golden checks (whole frames against the PyTorch reference's tensors), shared
//! by the golden suites of both kernel profiles.

use cobevmoe::{Engine, Frame, RunOptions, Scene};
use safetensors::SafeTensors;

use super::{assert_close, expected, golden, tensor_f32};

/// Largest |got - want| over the largest |want|: the error relative to the tensor's scale.
pub fn assert_relative(what: &str, got: &[f32], want: &[f32], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, &w| m.max(w.abs() as f64));
    let diff = got.iter().zip(want).fold(0.0f64, |m, (&g, &w)| {
        let d = (g as f64 - w as f64).abs();
        if d.is_nan() {
            f64::INFINITY
        } else {
            m.max(d)
        }
    });
    let rel = diff / scale.max(1e-30);
    eprintln!("{what}: max |diff| {diff:.3e}, relative {rel:.3e} (tolerance {tol:.0e})");
    assert!(rel <= tol, "{what}: relative error {rel} > {tol}");
}

pub fn assert_scalar(what: &str, got: f64, want: f64, tol: f64) {
    let rel = (got - want).abs() / want.abs().max(1e-12);
    eprintln!("{what}: {got:.8} against {want:.8} (relative {rel:.2e})");
    assert!(
        rel <= tol || (got - want).abs() <= 1e-12,
        "{what}: {got} vs {want}"
    );
}

pub fn map_agreement(got: &[u8], want: &[u8]) -> f64 {
    let same = got.iter().zip(want).filter(|(a, b)| a == b).count();
    same as f64 / want.len() as f64
}

/// Which expected tensors a case carries beyond the common set.
#[derive(Clone, Copy)]
pub struct Extra {
    pub experts: bool,
}

pub fn check_case(engine: &mut Engine, case: &str, extra: Extra) {
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let e = std::fs::read(golden(&format!("{case}.expected.safetensors"))).unwrap();
    let want = |name: &str| tensor_f32(&e, name);
    let st = SafeTensors::deserialize(&e).unwrap();
    let options = |diagnostics| RunOptions {
        dump: true,
        diagnostics,
        probabilities: true,
    };
    // Linear path (the default), then the per-expert path with the diagnostics.
    let linear = engine.run(&scene, options(false)).unwrap();
    let per = engine.run(&scene, options(true)).unwrap();
    for (path, f) in [("linear", &linear), ("per expert", &per)] {
        let what = |t: &str| format!("{case} ({path}): {t}");
        assert_close(&what("gate"), f.gate.as_ref().unwrap(), &want("gate"), 1e-5);
        if st.tensor("f_res").is_ok() {
            assert_relative(
                &what("F_res"),
                f.f_res.as_ref().unwrap(),
                &want("f_res"),
                1e-4,
            );
        }
        assert_close(
            &what("SE weights"),
            f.se_weights.as_ref().unwrap(),
            &want("se_weights"),
            1e-5,
        );
        assert_relative(&what("fused"), &f.fused, &want("fused"), 1e-4);
        check_heads(f, &e, &st, &what(""));
    }
    assert_relative(
        &format!("{case}: linear against per expert, fused"),
        &linear.fused,
        &per.fused,
        1e-5,
    );
    assert_relative(
        &format!("{case}: linear against per expert, F_res"),
        linear.f_res.as_ref().unwrap(),
        per.f_res.as_ref().unwrap(),
        1e-5,
    );
    let d = per.diagnostics.as_ref().unwrap();
    assert_scalar(&format!("{case}: PCD"), d.pcd, want("pcd")[0] as f64, 1e-4);
    assert_scalar(
        &format!("{case}: DEML"),
        d.deml,
        want("deml")[0] as f64,
        1e-4,
    );
    if extra.experts {
        assert_relative(
            &format!("{case}: experts"),
            &d.experts,
            &want("experts"),
            1e-4,
        );
    }
    assert_eq!(
        d.experts.len(),
        per.kept.len() * per.f_c.as_ref().unwrap().len(),
        "{case}: experts of the real slots only"
    );
}

pub fn check_heads(f: &Frame, e: &[u8], st: &SafeTensors, what: &str) {
    for s in &f.segmentation {
        let prob = format!("{}_prob", s.name);
        assert_close(
            &format!("{what}{prob}"),
            s.prob.as_ref().unwrap(),
            &tensor_f32(e, &prob),
            1e-4,
        );
        let want_map = st.tensor(&format!("{}_map", s.name)).unwrap();
        let agree = map_agreement(&s.map, want_map.data());
        eprintln!("{what}{} map: {:.4} % equal", s.name, 100.0 * agree);
        assert!(agree >= 0.999, "{what}{} map: {agree}", s.name);
    }
}

/// The largest |got - want| relative to the largest |want|.
pub fn relative(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs() as f64));
    let diff = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((*g as f64 - *w as f64).abs()));
    diff / scale.max(1e-30)
}

pub fn check_camera_case(engine: &mut Engine, case: &str, tol: f64) {
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    check_camera_scene(engine, &scene, case, tol);
}

/// The first `n` agents of a camera scene.
pub fn first_agents(scene: &Scene, n: usize) -> Scene {
    use cobevmoe::scene::Cameras;
    use cobevmoe::Placement;
    let c = scene.cameras.as_ref().unwrap();
    let [_, m, h, w] = c.shape;
    let cameras = Cameras {
        images: c.images[..n * m * h * w * 3].to_vec(),
        shape: [n, m, h, w],
        intrinsics: c.intrinsics[..n * m].to_vec(),
        extrinsics: c.extrinsics[..n * m].to_vec(),
    };
    let placement = match &scene.placement {
        Placement::Poses(p) => Placement::Poses(p[..n].to_vec()),
        Placement::Transforms(t) => Placement::Transforms(t[..n].to_vec()),
    };
    Scene::from_cameras(cameras, placement).unwrap()
}

pub fn check_camera_scene(engine: &mut Engine, scene: &Scene, case: &str, tol: f64) {
    let options = RunOptions {
        dump: true,
        probabilities: true,
        ..Default::default()
    };
    let frame = engine.run(scene, options).unwrap();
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
