//! The command-line tool: outputs, exit statuses, help, and that bad input leaves nothing behind.

use safetensors::SafeTensors;

mod common;

use std::process::Command;

use common::{infer, repo, temp_dir, text};

#[test]
fn golden_scene_through_the_cli_gives_the_golden_maps() {
    let out = temp_dir("golden");
    let o = infer(&[
        repo("tests/golden/tiny_rot30.scene.bin").to_str().unwrap(),
        "--weights",
        repo("tests/golden/tiny.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--png",
        "--diagnostics",
        "--dump",
    ]);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    for needle in [
        "adapter:",
        "slots hold [0, 1]",
        "gate: [",
        "time:",
        "IoU: vehicle",
        "PCD",
        "[1/1]",
    ] {
        assert!(log.contains(needle), "the report lacks '{needle}':\n{log}");
    }
    let bytes = std::fs::read(out.join("tiny_rot30.out.safetensors")).unwrap();
    let got = SafeTensors::deserialize(&bytes).unwrap();
    let want_bytes = std::fs::read(repo("tests/golden/tiny_rot30.expected.safetensors")).unwrap();
    let want = SafeTensors::deserialize(&want_bytes).unwrap();
    for name in ["dynamic_map", "static_map"] {
        let (g, w) = (got.tensor(name).unwrap(), want.tensor(name).unwrap());
        let agree = g
            .data()
            .iter()
            .zip(w.data())
            .filter(|(a, b)| a == b)
            .count() as f64
            / w.data().len() as f64;
        assert!(agree >= 0.999, "{name}: {agree}");
    }
    for name in [
        "fused",
        "dynamic_prob",
        "static_prob",
        "gate",
        "warped",
        "roi_mask",
        "f_c",
        "experts",
        "pcd",
        "deml",
    ] {
        assert!(got.tensor(name).is_ok(), "the output lacks {name}");
    }
    for png in ["tiny_rot30.png", "tiny_rot30.experts.png"] {
        let data = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&data[1..4], b"PNG", "{png}");
    }
    // The output says what made it: the model (its fingerprint as the report gives it), the
    // engine's version and the format's.
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let weights = std::fs::read(repo("tests/golden/tiny.safetensors")).unwrap();
    let fingerprint = format!("{:016x}", cobevmoe::eval::fnv1a64(&weights));
    assert_eq!(meta["model_fingerprint"], fingerprint);
    assert_eq!(meta["model"], "tiny.safetensors");
    assert_eq!(meta["format"], cobevmoe::output::FORMAT_VERSION);
    assert!(meta["engine"].starts_with("cobevmoe "), "{meta:?}");
    assert!(
        log.contains(&format!("fingerprint {fingerprint}"))
            && log.contains("not known to be trained"),
        "{log}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_malformed_scene_exits_2_with_one_line_and_no_output() {
    let out = temp_dir("bad");
    let bad = out.with_extension("scene.bin");
    std::fs::write(&bad, b"definitely not a scene").unwrap();
    let o = infer(&[
        bad.to_str().unwrap(),
        "--weights",
        repo("tests/golden/tiny.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let errors: Vec<String> = String::from_utf8_lossy(&o.stderr)
        .lines()
        .filter(|l| l.starts_with("cobevmoe-infer:"))
        .map(String::from)
        .collect();
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert!(errors[0].contains("not a safetensors file"), "{errors:?}");
    let left: Vec<_> = std::fs::read_dir(&out)
        .map(|d| d.collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "files were left behind: {left:?}");
    let _ = std::fs::remove_file(&bad);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn good_scenes_still_run_beside_a_bad_one() {
    let out = temp_dir("mixed");
    let o = infer(&[
        repo("tests/golden/tiny_ego_only.scene.bin")
            .to_str()
            .unwrap(),
        "/nonexistent/scene.bin",
        "--weights",
        repo("tests/golden/tiny.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(out.join("tiny_ego_only.out.safetensors").exists());
    // The bad scene is refused in the check before the engine is built, and named at the end.
    assert!(
        text(&o).contains("done: 1 of 2 scenes written, 1 failed"),
        "{}",
        text(&o)
    );
    assert!(
        text(&o).contains("  /nonexistent/scene.bin: "),
        "{}",
        text(&o)
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn usage_errors_exit_2() {
    assert_eq!(infer(&[]).status.code(), Some(2));
    assert_eq!(infer(&["--no-such-flag"]).status.code(), Some(2));
    let o = infer(&[
        "x.scene.bin",
        "--weights",
        "/nonexistent/weights.safetensors",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("/nonexistent/weights.safetensors"));
}

#[test]
fn help_documents_every_option() {
    let o = infer(&["--help"]);
    assert!(o.status.success());
    let help = text(&o);
    for flag in [
        "--weights",
        "--out",
        "--png",
        "--dump",
        "--diagnostics",
        "--adapter",
        "--info",
        "--check",
        "--eval",
        "--encode",
        "--wait-limit",
        "--pose-noise",
        "--message-encoding",
        "Exit status",
    ] {
        assert!(help.contains(flag), "--help does not mention {flag}");
    }
}

#[test]
fn no_adapter_at_all_exits_1_and_says_how_to_install_one() {
    // An empty Vulkan driver list: what a machine without any GPU driver looks like.
    let o = Command::new(env!("CARGO_BIN_EXE_cobevmoe-infer"))
        .arg(repo("tests/golden/tiny_ego_only.scene.bin"))
        .args([
            "--weights",
            repo("tests/golden/tiny.safetensors").to_str().unwrap(),
        ])
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("no GPU adapter found") && text(&o).contains("mesa-vulkan-drivers"),
        "{}",
        text(&o)
    );
}

#[test]
fn no_loader_warning_without_a_runtime_dir() {
    // Mesa's loader warns on every device open without XDG_RUNTIME_DIR; the tool gives itself
    // a private one, so a new user's first run prints no "error:" line that is not an error.
    let o = Command::new(env!("CARGO_BIN_EXE_cobevmoe-infer"))
        .args(["--info"])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
}

/// A camera scene end to end: the report says the images were resized, `--dump` writes the
/// encoder's maps, and the picture holds the ego's cameras beside the prediction.
#[test]
fn a_camera_scene_through_the_cli_with_its_maps_and_cameras() {
    let out = temp_dir("camera");
    let weights = temp_dir("camera-weights").with_extension("safetensors");
    std::fs::write(&weights, common::tiny_camera_bytes()).unwrap();
    let o = infer(&[
        repo("tests/golden/tiny_camera_resized.scene.bin")
            .to_str()
            .unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--png",
        "--dump",
    ]);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(
        log.contains("cameras: 4 images of 48 x 80 per agent, encoded for the 2 kept; resized to the model's 64 x 64"),
        "{log}"
    );
    let bytes = std::fs::read(out.join("tiny_camera_resized.out.safetensors")).unwrap();
    let got = SafeTensors::deserialize(&bytes).unwrap();
    let bev = got.tensor("bev").unwrap();
    assert_eq!(bev.shape(), [2, 32, 16, 16]);
    let want = std::fs::read(repo(
        "tests/golden/tiny_camera_resized.expected.safetensors",
    ))
    .unwrap();
    let want: Vec<f32> = common::tensor_f32(&want, "bev");
    let got: Vec<f32> = bytemuck::pod_collect_to_vec(bev.data());
    common::assert_close("bev", &got, &want, 1e-4);
    // The picture: the cameras' panel, then the prediction (no ground truth): two panels of
    // 128 cells x 4 px, 8 px apart.
    let png = std::fs::read(out.join("tiny_camera_resized.png")).unwrap();
    let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
    assert_eq!(width, 2 * 512 + 8, "camera panel beside the maps");
    let _ = std::fs::remove_file(&weights);
}

#[test]
fn check_says_what_it_compared() {
    let o = infer(&[
        "--check",
        "--weights",
        repo("tests/golden/tiny.safetensors").to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("self-check passed: SwapFusion's F_c within 1e-4 of the CPU reference"),
        "{t}"
    );
}

// A file that cannot be read is reported under its kind's prefix, like every other fault of it
// ("nope.bin: No such file" had no "scene:"), exit 2, nothing written.
#[test]
fn an_unreadable_scene_or_weights_file_is_named_under_its_kind() {
    let out = temp_dir("unreadable");
    let missing = out.join("nope.scene.bin");
    let o = infer(&[missing.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    let line = format!("{}: scene: cannot be read:", missing.display());
    assert!(t.contains(&line), "{t}");
    let o = infer(&[
        repo("samples/three_cars.scene.bin").to_str().unwrap(),
        "--weights",
        out.join("nope.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains("weights file: ") && t.contains("cannot be read"),
        "{t}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

// --wait-limit as the command line takes it (the field once panicked in clap on any use): a
// frame past the limit fails as slow, naming the limit and the knobs, and writes nothing; a
// value that is not seconds is refused with exit 2.
#[test]
fn the_wait_limit_flag_is_read_and_a_late_frame_names_it() {
    let out = temp_dir("wait-limit");
    let o = infer(&[
        repo("samples/three_cars.scene.bin").to_str().unwrap(),
        "--weights",
        repo("weights/cobevmoe-opv2v.safetensors").to_str().unwrap(),
        "--wait-limit",
        "0.001",
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("wait limit of 0.001 s") && t.contains("--wait-limit"),
        "{t}"
    );
    assert!(!out.join("three_cars.out.safetensors").exists(), "{t}");
    let o = infer(&["--wait-limit", "soon", "--info"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("'soon'"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&out);
}
