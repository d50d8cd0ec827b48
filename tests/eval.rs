//! `cobevmoe-infer --eval`: a folder of scenes scored as the PyTorch reference scores it, the
//! ablations (first K agents, pose noise), bad scenes skipped, JSON that is the same bytes on
//! every run.

mod common;

use common::{expected, golden, infer, repo, temp_dir, text};
use serde_json::Value;

/// A folder holding copies of golden scenes under the given names.
fn folder(name: &str, scenes: &[(&str, &str)]) -> std::path::PathBuf {
    let d = temp_dir(name);
    std::fs::create_dir_all(&d).unwrap();
    for (src, dst) in scenes {
        std::fs::copy(golden(src), d.join(dst)).unwrap();
    }
    d
}

fn eval(dir: &std::path::Path, extra: &[&str]) -> (std::process::Output, Option<Value>) {
    let json = dir.with_extension("json");
    let _ = std::fs::remove_file(&json);
    let weights = repo("tests/golden/tiny.safetensors");
    let mut args = vec![
        "--eval",
        dir.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = infer(&args);
    let v = std::fs::read(&json)
        .ok()
        .map(|b| serde_json::from_slice(&b).unwrap());
    (o, v)
}

/// CoBEVT's per-frame IoU of one class from two u8 maps.
fn iou(pred: &[u8], truth: &[u8], class: u8) -> f64 {
    let (mut i, mut p, mut t) = (0, 0, 0);
    for (&a, &b) in pred.iter().zip(truth) {
        p += (a == class) as usize;
        t += (b == class) as usize;
        i += (a == class && b == class) as usize;
    }
    if p == 0 || t == 0 {
        0.0
    } else {
        i as f64 / (p + t - i) as f64
    }
}

fn u8_tensor(bytes: &[u8], name: &str) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    st.tensor(name).unwrap().data().to_vec()
}

#[test]
fn eval_scores_as_the_reference_does() {
    let d = folder("eval-score", &[("tiny_rot30.scene.bin", "a.scene.bin")]);
    let (o, json) = eval(&d, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let json = json.expect("the JSON is written");
    // The reference's class maps (its expected outputs) against the scene's ground truth.
    let want = expected("tiny_rot30");
    let scene = std::fs::read(golden("tiny_rot30.scene.bin")).unwrap();
    let (gd, gs) = (
        u8_tensor(&scene, "gt_dynamic"),
        u8_tensor(&scene, "gt_static"),
    );
    let (pd, ps) = (
        u8_tensor(&want, "dynamic_map"),
        u8_tensor(&want, "static_map"),
    );
    let reference = [
        ("vehicle", iou(&pd, &gd, 1)),
        ("road", iou(&ps, &gs, 1)),
        ("lane", iou(&ps, &gs, 2)),
    ];
    for (class, r) in reference {
        let got = json["iou"][class].as_f64().unwrap();
        assert!(
            (got - r).abs() <= 1e-3,
            "{class}: engine {got}, reference {r}"
        );
    }
    assert_eq!(json["scored"], 1);
    assert_eq!(json["scenes"][0]["agents"], 2);
    let log = text(&o);
    assert!(log.contains("| scenes scored | vehicle"), "{log}");
}

#[test]
fn eval_refuses_a_folder_without_scenes() {
    let d = folder("eval-empty", &[]);
    std::fs::write(d.join("notes.txt"), b"not a scene").unwrap();
    let (o, json) = eval(&d, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("holds no scene files"), "{}", text(&o));
    assert!(json.is_none(), "nothing is written");
    let missing = d.join("absent");
    let (o, _) = eval(&missing, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("is not a folder"), "{}", text(&o));
}

#[test]
fn eval_reports_and_skips_bad_scenes() {
    let d = folder(
        "eval-bad",
        &[
            ("tiny_rot30.scene.bin", "a.scene.bin"),
            // no ground truth
            ("tiny_ego_only.scene.bin", "b.scene.bin"),
        ],
    );
    std::fs::write(d.join("c.scene.bin"), b"definitely not a scene").unwrap();
    let (o, json) = eval(&d, &[]);
    let log = text(&o);
    assert_eq!(o.status.code(), Some(2), "{log}");
    assert!(log.contains("skipped 2 of 3 scenes"), "{log}");
    assert!(log.contains("b.scene.bin: no ground truth"), "{log}");
    let json = json.expect("the figures of the good scenes are written");
    assert_eq!(json["scored"], 1);
    let skipped: Vec<&str> = json["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(skipped, ["b.scene.bin", "c.scene.bin"]);
}

#[test]
fn eval_ablations_and_the_same_bytes_every_run() {
    let d = folder(
        "eval-noise",
        &[
            ("tiny_rot30.scene.bin", "a.scene.bin"),
            ("tiny_rot30.scene.bin", "b.scene.bin"),
        ],
    );
    let args = ["--pose-noise", "0.4,2", "--seed", "5"];
    let (o, first) = eval(&d, &args);
    assert!(o.status.success(), "{}", text(&o));
    let first_bytes = std::fs::read(d.with_extension("json")).unwrap();
    let (_, _) = eval(&d, &args);
    let second_bytes = std::fs::read(d.with_extension("json")).unwrap();
    assert_eq!(first_bytes, second_bytes, "two runs, two different files");
    let first = first.unwrap();
    let noise = &first["scenes"][0]["pose_noise"];
    assert_eq!(
        noise[0],
        serde_json::json!([0.0, 0.0, 0.0]),
        "the ego is never moved"
    );
    assert_ne!(noise[1][0], 0.0);
    // Each scene draws its own noise (seeded by its name).
    assert_ne!(
        first["scenes"][0]["pose_noise"],
        first["scenes"][1]["pose_noise"]
    );
    // The ego alone.
    let (o, alone) = eval(&d, &["--agents", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(alone.unwrap()["scenes"][0]["agents"], 1);
    // Options are checked by name.
    for (flag, value, needle) in [
        ("--agents", "0", "at least 1"),
        ("--pose-noise", "0.2", "SIGMA_M,SIGMA_DEG"),
        ("--pose-noise", "-1,0", "SIGMA_M,SIGMA_DEG"),
    ] {
        let (o, _) = eval(&d, &[flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        assert!(text(&o).contains(needle), "{flag} {value}: {}", text(&o));
    }
}

#[test]
fn eval_through_messages_f32_scores_as_the_plain_run_and_names_its_encoding() {
    let d = folder(
        "eval-messages",
        &[
            ("tiny_rot30.scene.bin", "a.scene.bin"),
            ("tiny_rot30.scene.bin", "b.scene.bin"),
        ],
    );
    let (o, plain) = eval(&d, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let plain = plain.unwrap();
    assert!(
        plain.get("message_encoding").is_none(),
        "a plain run's JSON is unchanged"
    );
    // f32 messages carry the maps' bits and the poses in f64: the very same figures.
    let (o, f32) = eval(&d, &["--message-encoding", "f32"]);
    assert!(o.status.success(), "{}", text(&o));
    let f32 = f32.unwrap();
    assert_eq!(f32["iou"], plain["iou"]);
    assert_eq!(f32["scenes"], plain["scenes"]);
    assert_eq!(f32["message_encoding"], "f32");
    for e in ["f16", "int8"] {
        let (o, v) = eval(&d, &["--message-encoding", e]);
        assert!(o.status.success(), "{e}: {}", text(&o));
        assert!(
            text(&o).contains(&format!("through {e} messages")),
            "{}",
            text(&o)
        );
        let v = v.unwrap();
        assert_eq!(v["message_encoding"], e);
        assert_eq!(v["scored"], 2);
    }
    let (o, _) = eval(&d, &["--message-encoding", "f8"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("f32, f16 and int8"), "{}", text(&o));
    // Messages carry poses: a scene placed by transforms is skipped, saying why.
    let t = folder(
        "eval-messages-transforms",
        &[("tiny_transforms_padded.scene.bin", "t.scene.bin")],
    );
    let (o, v) = eval(&t, &["--message-encoding", "f16"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("transforms"), "{}", text(&o));
    assert_eq!(v.unwrap()["skipped"][0]["name"], "t.scene.bin");
}
