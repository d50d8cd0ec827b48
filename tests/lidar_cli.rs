//! cobevmoe-infer on LiDAR scenes: the shipped LiDAR model taken by itself for the sample, its
//! outputs; a mix of LiDAR and camera scenes refused without --weights; --eval over a folder
//! of LiDAR scenes (AP over the frames together, the same JSON bytes on every run).

mod common;

use cobevmoe::model::Weights;
use cobevmoe::{Engine, RunOptions, Scene};
use common::{ctx, golden, infer, repo, temp_dir, text};

#[test]
fn the_sample_takes_the_lidar_model_by_itself() {
    let out = temp_dir("lidar-sample");
    let o = infer(&[
        cobevmoe::SAMPLE_LIDAR_SCENE,
        "--png",
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(0), "{t}");
    assert!(t.contains("cobevmoe-dair-lidar.safetensors"), "{t}");
    assert!(t.contains("points: [94453, 112161] per agent"), "{t}");
    assert!(t.contains("detections: 664 boxes"), "{t}");
    assert!(t.contains("AP against 54 truth boxes"), "{t}");
    let bytes = std::fs::read(out.join("junction_lidar.out.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("boxes").unwrap().shape(), &[664, 7]);
    assert_eq!(st.tensor("scores").unwrap().shape(), &[664]);
    assert!(out.join("junction_lidar.png").exists());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_mix_of_lidar_and_camera_scenes_needs_weights() {
    let out = temp_dir("lidar-mix");
    let camera = repo("samples/three_cars.scene.bin");
    let o = infer(&[
        cobevmoe::SAMPLE_LIDAR_SCENE,
        camera.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("holds LiDAR points and"), "{t}");
    assert!(t.contains("name one with --weights"), "{t}");
    assert!(!out.exists(), "nothing written");
}

#[test]
fn eval_of_a_lidar_folder_scores_ap_over_its_frames() {
    let dir = temp_dir("lidar-eval");
    std::fs::create_dir_all(&dir).unwrap();
    let weights = golden("lidar/tiny_lidar.safetensors");
    let mut engine = Engine::new(ctx(), &Weights::open(&weights).unwrap()).unwrap();
    // Two tiny scenes with truth boxes placed on some of the model's own detections (moved a
    // little) and one far from any: AP neither 0 nor 1.
    let mut acc = cobevmoe::detection::ApAccumulator::default();
    for (k, case) in ["tiny_lidar_two_agents", "tiny_lidar_ego_only"]
        .iter()
        .enumerate()
    {
        let mut scene = Scene::open(golden(&format!("lidar/{case}.scene.bin"))).unwrap();
        let f = engine.run(&scene, RunOptions::default()).unwrap();
        let det = f.detections.unwrap();
        let mut truth: Vec<[f32; 7]> = det.boxes.iter().step_by(3).take(6).copied().collect();
        for (i, b) in truth.iter_mut().enumerate() {
            b[0] += 0.3 * (i % 3) as f32;
        }
        truth.push([9.0, -4.0, -1.0, 1.5, 1.7, 4.0, 0.3 * k as f32]);
        scene.gt_boxes = Some(truth.clone());
        let p = engine.config().detection_params().unwrap();
        acc.add(&det, &cobevmoe::detection::countable_truth(&p, &truth));
        std::fs::write(
            dir.join(format!("{case}.scene.bin")),
            scene.to_bytes().unwrap(),
        )
        .unwrap();
    }
    let json = |name: &str| dir.join(name);
    let run = |j: &std::path::Path| {
        infer(&[
            "--weights",
            weights.to_str().unwrap(),
            "--eval",
            dir.to_str().unwrap(),
            "--json",
            j.to_str().unwrap(),
        ])
    };
    let (a, b) = (run(&json("a.json")), run(&json("b.json")));
    assert_eq!(a.status.code(), Some(0), "{}", text(&a));
    assert_eq!(b.status.code(), Some(0), "{}", text(&b));
    let (ja, jb) = (
        std::fs::read(json("a.json")).unwrap(),
        std::fs::read(json("b.json")).unwrap(),
    );
    assert_eq!(ja, jb, "the JSON is the same bytes on every run");
    let v: serde_json::Value = serde_json::from_slice(&ja).unwrap();
    for (t, key) in ["0.3", "0.5", "0.7"].iter().enumerate() {
        let want = acc.ap(t).unwrap();
        let got = v["ap"][key].as_f64().unwrap();
        assert!((got - want).abs() < 1e-12, "AP@{key}: {got} against {want}");
    }
    let ap3 = v["ap"]["0.3"].as_f64().unwrap();
    assert!(ap3 > 0.0 && ap3 < 1.0, "AP@0.3 {ap3}");
    assert!(
        text(&a).contains("| scenes scored | AP@0.3 | AP@0.5 | AP@0.7 |"),
        "{}",
        text(&a)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
