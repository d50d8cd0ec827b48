//! What a new user and hostile files found (one test per finding, files made here): colliding
//! outputs, partial writes, unstable bytes, unbounded reads, bad data that used to pass, and
//! misleading messages.

mod common;

use std::path::{Path, PathBuf};

use cobevmoe::model::geometry::DropReason;
use cobevmoe::model::Weights;
use cobevmoe::scene::GroundTruth;
use cobevmoe::{Engine, Placement, RunOptions, Scene};
use common::{ctx, golden, infer, temp_dir, text};

fn tiny() -> String {
    golden("tiny.safetensors").to_str().unwrap().to_string()
}

/// A tiny-model scene: the ego and agents at (x, y, yaw) offsets, pitch and roll given.
fn scene_at(poses: &[[f64; 6]]) -> Scene {
    let n = poses.len();
    let mut r = common::rng(5);
    Scene::new(
        common::uniform(&mut r, n * 32 * 16 * 16, 1.0),
        [n, 32, 16, 16],
        Placement::Poses(poses.to_vec()),
    )
    .unwrap()
}

fn write_scene(dir: &Path, name: &str, scene: &Scene) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, scene.to_bytes().unwrap()).unwrap();
    p
}

fn two_agents() -> Scene {
    scene_at(&[[0.0; 6], [10.0, 2.0, 0.0, 0.0, 30.0, 0.0]])
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

// 1. Two scenes with the same file name from different folders.
#[test]
fn scenes_whose_outputs_would_collide_are_refused_before_any_work() {
    let root = temp_dir("collide");
    let a = write_scene(&root.join("a"), "same.scene.bin", &two_agents());
    let b = write_scene(&root.join("b"), "same.scene.bin", &two_agents());
    let out = root.join("out");
    let o = infer(&[
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains(a.to_str().unwrap()) && t.contains(b.to_str().unwrap()),
        "{t}"
    );
    assert!(t.contains("would both write same.out.safetensors"), "{t}");
    assert!(
        !t.contains("engine: built"),
        "refused before the engine: {t}"
    );
    assert!(!out.exists(), "nothing written");
    let _ = std::fs::remove_dir_all(&root);
}

// 2. One failed write: every scene attempted, the failing one leaves nothing, the end says why.
#[test]
fn a_failed_write_leaves_that_scene_unwritten_and_the_others_run() {
    let root = temp_dir("failed-write");
    let first = write_scene(&root, "first.scene.bin", &two_agents());
    let second = write_scene(&root, "second.scene.bin", &two_agents());
    let out = root.join("out");
    std::fs::create_dir_all(out.join("first.png")).unwrap(); // a folder in the picture's way
    let o = infer(&[
        first.to_str().unwrap(),
        second.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--png",
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert_eq!(
        files_in(&out),
        ["first.png", "second.out.safetensors", "second.png"],
        "first's outputs all or nothing, second's all: {t}"
    );
    assert!(t.contains("done: 1 of 2 scenes written, 1 failed"), "{t}");
    assert!(t.contains("first.png") && t.contains("folder"), "{t}");
    let _ = std::fs::remove_dir_all(&root);
}

// 3. Same input, same bytes.
#[test]
fn outputs_are_byte_identical_between_runs() {
    let root = temp_dir("same-bytes");
    // Agents dropped for two reasons, so `kept` and `dropped` both carry something.
    let scene = scene_at(&[
        [0.0; 6],
        [5.0, 1.0, 0.0, 0.0, 10.0, 0.0],
        [8.0, -2.0, 0.0, 0.0, 90.0, 0.0],
        [12.0, 4.0, 0.0, 0.0, 45.0, 0.0],
        [300.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]);
    let p = write_scene(&root, "busy.scene.bin", &scene);
    let mut outputs = Vec::new();
    for run in 0..4 {
        let out = root.join(format!("out{run}"));
        let o = infer(&[
            p.to_str().unwrap(),
            "--weights",
            &tiny(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        outputs.push(std::fs::read(out.join("busy.out.safetensors")).unwrap());
    }
    assert!(outputs.windows(2).all(|w| w[0] == w[1]), "outputs differ");
    let text = String::from_utf8_lossy(&outputs[0][8..300]).to_string();
    assert!(
        text.starts_with(r#"{"__metadata__":{"dropped":"#),
        "sorted metadata: {text}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

// 4. Reads with limits: devices and FIFOs are refused unopened, sizes checked against headers.
#[test]
fn only_regular_files_are_read_and_sizes_are_checked_first() {
    let t0 = std::time::Instant::now();
    let o = infer(&["/dev/zero", "--weights", &tiny()]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("not a regular file"), "{}", text(&o));
    let root = temp_dir("fifo");
    std::fs::create_dir_all(&root).unwrap();
    let fifo = root.join("pipe.scene.bin");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    if made.map(|s| s.success()).unwrap_or(false) {
        let o = infer(&[fifo.to_str().unwrap(), "--weights", &tiny()]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("not a regular file"), "{}", text(&o));
        let err = Weights::open(&fifo).err().unwrap().to_string();
        assert!(err.contains("not a regular file"), "{err}");
    }
    assert!(t0.elapsed().as_secs() < 30, "no read waits for data");
    // A header that promises more data than the file has: refused from the header alone.
    let mut bytes = two_agents().to_bytes().unwrap();
    bytes.truncate(bytes.len() - 100);
    let p = root.join("short.scene.bin");
    std::fs::write(&p, &bytes).unwrap();
    let err = Scene::open(&p).unwrap_err().to_string();
    assert!(
        err.contains("truncated") && err.contains("describes"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

fn run_error(scene: &Scene) -> String {
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    engine
        .run(scene, RunOptions::default())
        .unwrap_err()
        .to_string()
}

// 5a. Finite but huge features.
#[test]
fn features_beyond_the_documented_bound_are_refused() {
    let mut scene = two_agents();
    scene.features[40] = 3e38;
    let err = run_error(&scene);
    assert!(
        err.contains("3e38") && err.contains("supported magnitude 1e6"),
        "{err}"
    );
    // At the bound the frame runs, and nothing in it is NaN.
    scene.features[40] = 1e6;
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert!(frame.fused.iter().all(|v| v.is_finite()));
}

// 5b. An agent pitched 90 degrees.
#[test]
fn tilted_agents_are_dropped_with_their_reason() {
    let scene = scene_at(&[
        [0.0; 6],
        [10.0, 0.0, 0.0, 0.0, 0.0, 90.0],
        [-8.0, 3.0, 0.0, 20.0, 0.0, 0.0],
    ]);
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(frame.kept, vec![0, 2], "the 20-degree roll is kept");
    assert!(
        matches!(frame.dropped[..], [(1, DropReason::Tilted { degrees })] if (degrees - 90.0).abs() < 1e-6),
        "{:?}",
        frame.dropped
    );
    assert!(frame.dropped[0]
        .1
        .to_string()
        .contains("tilted 90.0 degrees"));
}

/// The tiny model's file with one tensor's values changed, or its config edited.
fn edited_model(
    edit_tensor: Option<(&str, f32)>,
    edit_config: impl FnOnce(&mut serde_json::Value),
) -> Vec<u8> {
    common::edited_golden(
        "tiny.safetensors",
        |tensors| {
            let Some((name, value)) = edit_tensor else {
                return;
            };
            for t in tensors.iter_mut().filter(|t| t.0 == name) {
                for c in t.3.chunks_mut(4) {
                    c.copy_from_slice(&value.to_le_bytes());
                }
            }
        },
        edit_config,
    )
}

// 5c. A negative BatchNorm variance.
#[test]
fn negative_batchnorm_variances_are_refused() {
    for name in [
        "decoder.decoder.1.running_var",
        "fusion_module.bn.running_var",
    ] {
        let bytes = edited_model(Some((name, -1.0)), |_| {});
        let err = Weights::from_bytes(&bytes)
            .and_then(|w| Engine::new(ctx(), &w))
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains(name) && err.contains("negative variance -1"),
            "{err}"
        );
    }
}

// 5d. com_range as a string, or negative.
#[test]
fn com_range_must_be_a_positive_number() {
    let err = Weights::from_bytes(&edited_model(None, |c| c["com_range"] = "70".into()))
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("com_range") || err.contains("invalid type: string"),
        "{err}"
    );
    let err = Weights::from_bytes(&edited_model(None, |c| c["com_range"] = (-3.0).into()))
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("com_range (-3) must be a positive number"),
        "{err}"
    );
}

// 5e. Ground truth with classes the heads do not have.
#[test]
fn ground_truth_classes_beyond_the_heads_are_refused() {
    for (value, dynamic) in [(7u8, true), (255, false), (2, true), (3, false)] {
        let mut scene = two_agents();
        let mut classes = vec![0u8; 128 * 128];
        classes[128 * 5 + 9] = value;
        let gt = Some(GroundTruth {
            size: [128, 128],
            classes,
        });
        if dynamic {
            scene.gt_dynamic = gt;
        } else {
            scene.gt_static = gt;
        }
        let err = run_error(&scene);
        let name = if dynamic { "gt_dynamic" } else { "gt_static" };
        assert!(
            err.contains(&format!("'{name}' holds class {value} at row 5, column 9")),
            "{err}"
        );
    }
}

// 5f. A header that names a tensor twice.
#[test]
fn a_header_naming_a_tensor_twice_is_refused() {
    let bytes = two_agents().to_bytes().unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap().trim_end();
    let start = header.find(r#""features":"#).unwrap();
    let end = start + header[start..].find('}').unwrap() + 1;
    let doubled = format!("{},{}", &header[..end], &header[start..]);
    let mut padded = doubled.into_bytes();
    padded.resize(padded.len().next_multiple_of(8), b' ');
    let mut file = (padded.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(&padded);
    file.extend_from_slice(&bytes[8 + n..]);
    let err = Scene::from_bytes(&file).unwrap_err().to_string();
    assert!(err.contains("names 'features' twice"), "{err}");
}

// 5, last rule: whatever the input, a NaN result is an engine failure, never a written output.
#[test]
fn a_frame_that_overflows_is_an_engine_failure_and_nothing_is_written() {
    // Finite weights so large that the heads' logits overflow.
    let bytes = edited_model(Some(("seg_head.dynamic_head.weight", 3e38)), |_| {});
    let root = temp_dir("overflow");
    std::fs::create_dir_all(&root).unwrap();
    let weights = root.join("huge.safetensors");
    std::fs::write(&weights, bytes).unwrap();
    let p = write_scene(&root, "s.scene.bin", &two_agents());
    let out = root.join("out");
    let o = infer(&[
        p.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("non-finite"), "{t}");
    assert!(files_in(&out).is_empty(), "{:?}", files_in(&out));
    let _ = std::fs::remove_dir_all(&root);
}

// 6. Messages that misled.
#[test]
fn messages_say_what_is_wrong() {
    // Trailing bytes are not "truncated".
    let mut bytes = two_agents().to_bytes().unwrap();
    bytes.extend_from_slice(&[0; 12]);
    let err = Scene::from_bytes(&bytes).unwrap_err().to_string();
    assert!(
        err.contains("12 trailing bytes after the last tensor"),
        "{err}"
    );
    // 70.001 m is not "70.0 m away".
    let scene = scene_at(&[[0.0; 6], [70.001, 0.0, 0.0, 0.0, 0.0, 0.0]]);
    let mut engine = Engine::load(ctx(), golden("tiny.safetensors")).unwrap();
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(
        frame.dropped[0].1.to_string(),
        "70.001 m away, beyond the communication range of 70 m"
    );
    // --out naming a file.
    let root = temp_dir("messages");
    std::fs::create_dir_all(&root).unwrap();
    let file = root.join("not-a-folder");
    std::fs::write(&file, b"x").unwrap();
    let p = write_scene(&root, "s.scene.bin", &two_agents());
    let o = infer(&[
        p.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--out",
        file.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("is a file, not a folder"), "{}", text(&o));
    // An I/O error names its path once.
    let missing = root.join("missing.scene.bin");
    let o = infer(&[missing.to_str().unwrap(), "--weights", &tiny()]);
    let t = String::from_utf8_lossy(&o.stderr).to_string();
    let line = t.lines().find(|l| l.contains("missing.scene.bin")).unwrap();
    assert_eq!(line.matches("missing.scene.bin").count(), 1, "{line}");
    let _ = std::fs::remove_dir_all(&root);
}

// 7. Newcomer friction.
#[test]
fn a_bad_scene_is_refused_before_the_engine_is_built() {
    let root = temp_dir("validate-first");
    let mut bad = two_agents();
    bad.features[3] = f32::NAN;
    let p = write_scene(&root, "bad.scene.bin", &bad);
    let o = infer(&[p.to_str().unwrap(), "--weights", &tiny()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains("non-finite") && !t.contains("engine: built"),
        "{t}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn info_prints_the_model_config() {
    let o = infer(&["--info", "--weights", &tiny()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(0), "{t}");
    assert!(
        t.contains("model config:")
            && t.contains("\"mask_fill_value\"")
            && t.contains("\"fax_fusion\""),
        "{t}"
    );
}

#[test]
fn a_scene_named_bin_gives_a_visible_output_name() {
    use cobevmoe::output::output_name;
    assert_eq!(
        output_name(Path::new("drive/.bin")),
        "scene.out.safetensors"
    );
    assert_eq!(output_name(Path::new(".x.scene.bin")), "x.out.safetensors");
    assert_eq!(
        output_name(Path::new("drive/three_cars.scene.bin")),
        "three_cars.out.safetensors"
    );
}

// The fuzz corpus's hostile seeds (tools/regenerate.py): each refused with its own message, or
// run with the fault reported.
#[test]
fn the_hostile_fuzz_seeds_get_their_messages() {
    let micro = Weights::open(common::repo("fuzz/micro.safetensors")).unwrap();
    let scene = |n: &str| {
        Scene::open(common::repo(&format!("fuzz/corpus/scene/hostile_{n}.bin")))
            .and_then(|s| cobevmoe::check_scene(&micro.config, &s))
    };
    for (name, want) in [
        ("huge_feature", "beyond the supported magnitude"),
        ("gt_class_7", "holds class 7"),
        ("trailing", "12 trailing bytes"),
        ("duplicate_features", "names 'features' twice"),
    ] {
        let err = scene(name).unwrap_err().to_string();
        assert!(err.contains(want), "{name}: {err}");
    }
    let tilted = scene("tilted").unwrap().selection;
    assert!(matches!(
        tilted.dropped[..],
        [(1, DropReason::Tilted { .. })]
    ));
    let far = scene("at_70_001m").unwrap().selection;
    assert!(far.dropped[0].1.to_string().starts_with("70.001 m away"));
    let weights = |n: &str| {
        Weights::open(common::repo(&format!(
            "fuzz/corpus/weights/hostile_{n}.safetensors"
        )))
        .and_then(|w| cobevmoe::model::ModelWeights::load(&w).map(|_| ()))
    };
    for (name, want) in [
        ("negative_variance", "negative variance"),
        ("com_range_text", "invalid type: string"),
        ("dmoe_tensor", "'dmoe' variant"),
    ] {
        let err = weights(name).unwrap_err().to_string();
        assert!(err.contains(want), "{name}: {err}");
    }
}

// Found by a second review: offsets that overflow, colliding picture names, late --out errors,
// --info on broken weights, long names.
#[test]
fn data_offsets_past_any_file_are_named_not_overflowed() {
    let bytes = two_agents().to_bytes().unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let start = header.find(r#""features":"#).unwrap();
    let offsets = start + header[start..].find("data_offsets").unwrap();
    let open = offsets + header[offsets..].find('[').unwrap();
    let close = open + header[open..].find(']').unwrap();
    let edited = format!(
        "{}[0,{}]{}",
        &header[..open],
        u64::MAX,
        &header[close + 1..]
    );
    let mut text = edited.trim_end().as_bytes().to_vec();
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut file = (text.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(&text);
    file.extend_from_slice(&bytes[8 + n..]);
    let err = Scene::from_bytes(&file).unwrap_err().to_string();
    assert!(err.contains("run past any file"), "{err}");
}

#[test]
fn picture_names_that_collide_and_scenes_given_twice_are_refused() {
    let root = temp_dir("png-collide");
    let x = write_scene(&root, "x.scene.bin", &two_agents());
    let xe = write_scene(&root, "x.experts.scene.bin", &two_agents());
    let out = root.join("out");
    let o = infer(&[
        x.to_str().unwrap(),
        xe.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--png",
        "--diagnostics",
        "--out",
        out.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("would both write x.experts.png"), "{t}");
    assert!(!out.exists());
    let o = infer(&[
        x.to_str().unwrap(),
        x.to_str().unwrap(),
        "--weights",
        &tiny(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("is given twice"), "{}", text(&o));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn an_unusable_out_folder_is_refused_before_the_engine_is_built() {
    let root = temp_dir("late-out");
    let p = write_scene(&root, "s.scene.bin", &two_agents());
    std::fs::write(root.join("file"), b"x").unwrap();
    let under_a_file = root.join("file").join("sub");
    let o = infer(&[
        p.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--out",
        under_a_file.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains("cannot make the folder") && !t.contains("engine: built"),
        "{t}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn info_checks_every_tensor() {
    let broken = common::edited_golden(
        "tiny.safetensors",
        |t| t.retain(|t| t.0 != "comoe.moe.gate.bias"),
        |_| {},
    );
    let root = temp_dir("info-broken");
    std::fs::create_dir_all(&root).unwrap();
    let w = root.join("broken.safetensors");
    std::fs::write(&w, broken).unwrap();
    let o = infer(&["--info", "--weights", w.to_str().unwrap()]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("comoe.moe.gate.bias"), "{t}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_long_scene_name_writes_its_outputs() {
    let root = temp_dir("long-name");
    let name = format!("{}.scene.bin", "n".repeat(225));
    let p = write_scene(&root, &name, &two_agents());
    let out = root.join("out");
    let o = infer(&[
        p.to_str().unwrap(),
        "--weights",
        &tiny(),
        "--png",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert_eq!(files_in(&out).len(), 2, "{:?}", files_in(&out));
    let _ = std::fs::remove_dir_all(&root);
}

/// The tiny camera model's file with its config edited (its tensors as they are: every case
/// below is refused from the config, before any tensor is read).
fn edited_camera_model(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    match Weights::from_bytes(&common::edited_golden(
        "tiny_camera.safetensors",
        |_| {},
        edit,
    )) {
        Ok(_) => "accepted".into(),
        Err(e) => e.to_string(),
    }
}

// A weights file not made by tools/convert.py: every camera section is validated as the file
// is read, so no per-level list, zero or size can reach an index, a division or a copy.
#[test]
fn camera_configs_that_cannot_run_are_refused_as_the_file_is_read() {
    use serde_json::json;
    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(|c| c["fax"]["cross_view"]["heads"] = json!([2, 2])),
            "fax.cross_view.heads has 2 entries for 3 levels",
        ),
        (
            Box::new(|c| c["fax"]["cross_view"]["dim_head"] = json!([0, 16, 16])),
            "fax level 0: 2 heads of 0",
        ),
        (
            Box::new(|c| c["fax"]["self_attn"]["dim_head"] = json!(0)),
            "fax.self_attn",
        ),
        (
            Box::new(|c| c["fax"]["bev_embedding"]["upsample_scales"] = json!([0, 4, 8])),
            "0 is no scale",
        ),
        (
            Box::new(|c| c["encoder"]["id_pick"] = json!([1, 2])),
            "fax.middle has 3 levels, the encoder picks 2",
        ),
        (
            Box::new(|c| {
                c["fax"]["dim"] = json!([64, 64, 64]);
            }),
            "the camera encoder gives [64, 16, 16] maps",
        ),
        (
            Box::new(|c| {
                c["fax"]["bev_embedding"]["bev_height"] = json!(256);
                c["fax"]["bev_embedding"]["bev_width"] = json!(256);
            }),
            "fax level 0",
        ),
        (
            Box::new(|c| {
                c.as_object_mut().unwrap().remove("fax");
            }),
            "an `encoder` section without `fax`",
        ),
        (
            Box::new(|c| c["fax"]["middle"] = json!([2, 100000, 2])),
            "at most 16",
        ),
    ];
    for (i, (edit, needle)) in cases.into_iter().enumerate() {
        let err = edited_camera_model(edit);
        assert!(err.starts_with("model config:"), "case {i}: {err}");
        assert!(err.contains(needle), "case {i}: '{needle}' not in: {err}");
    }
}

/// One agent of `m` cameras of `side` x `side` pixels, plausible calibrations.
fn camera_scene(m: usize, side: usize, focal: f64) -> Result<Scene, cobevmoe::Error> {
    use nalgebra::{Matrix3, Matrix4};
    let k = Matrix3::new(
        focal,
        0.0,
        side as f64 / 2.0,
        0.0,
        focal,
        side as f64 / 2.0,
        0.0,
        0.0,
        1.0,
    );
    let cams = cobevmoe::scene::Cameras {
        images: vec![128; m * side * side * 3],
        shape: [1, m, side, side],
        intrinsics: vec![k; m],
        extrinsics: vec![Matrix4::identity(); m],
    };
    Scene::from_cameras(cams, cobevmoe::Placement::Poses(vec![[0.0; 6]]))
}

// A negative focal length is no camera.
#[test]
fn a_negative_focal_length_is_refused() {
    let err = camera_scene(4, 8, -20.0).err().unwrap().to_string();
    assert!(err.contains("focal lengths fx -20 and fy -20"), "{err}");
    assert!(camera_scene(4, 8, 20.0).is_ok());
}

// More cameras than the adapter's buffers hold: refused by name before any GPU work runs, with
// the limit, as the adapter's capacity (not a GPU error in some binding).
#[test]
fn cameras_beyond_the_adapters_buffers_are_refused_by_name() {
    // A context of its own: what wgpu says of the placeholders stays out of the other tests'.
    let ctx =
        std::sync::Arc::new(cobevmoe::GpuContext::new(cobevmoe::AdapterChoice::Auto).unwrap());
    let mut engine = Engine::new(ctx.clone(), &common::tiny_camera_weights()).unwrap();
    // Each 64 x 64 image takes 256 KiB in ResNet's first layer; enough of them pass any
    // adapter's largest buffer.
    let m = (ctx.max_buffer_bytes() / (64 * 32 * 32 * 4) + 2) as usize;
    let scene = camera_scene(m, 1, 1.0).unwrap();
    let err = engine
        .run(&scene, RunOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.starts_with("adapter capacity:"), "{err}");
    assert!(
        err.contains("MiB in one buffer") && err.contains("encoder.encoder.conv1"),
        "{err}"
    );
    // The engine is unharmed: a normal camera scene runs after it.
    let ok = Scene::open(common::golden("tiny_camera_agents_1.scene.bin")).unwrap();
    engine.run(&ok, RunOptions::default()).unwrap();
}

// A closed stdout (`cobevmoe-infer ... | head -1`) does not stop the work or lose outputs.
#[test]
fn a_closed_stdout_neither_stops_the_run_nor_loses_outputs() {
    use std::process::{Command, Stdio};
    let out = temp_dir("closed-stdout");
    let mut child = Command::new(env!("CARGO_BIN_EXE_cobevmoe-infer"))
        .args([
            golden("tiny_rot30.scene.bin").to_str().unwrap(),
            "--weights",
            golden("tiny.safetensors").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away before the first line
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    assert!(out.join("tiny_rot30.out.safetensors").exists());
    let _ = std::fs::remove_dir_all(&out);
}

// An output that would replace one of the input scenes is refused before any work.
#[test]
fn an_output_that_would_replace_an_input_is_refused() {
    let dir = temp_dir("replace-input");
    std::fs::create_dir_all(&dir).unwrap();
    let q = dir.join("q.bin");
    std::fs::copy(golden("tiny_rot30.scene.bin"), &q).unwrap();
    let victim = dir.join("q.out.safetensors");
    std::fs::copy(golden("tiny_rot30.scene.bin"), &victim).unwrap();
    let before = std::fs::read(&victim).unwrap();
    let o = infer(&[
        q.to_str().unwrap(),
        victim.to_str().unwrap(),
        "--weights",
        golden("tiny.safetensors").to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("would replace the input scene"),
        "{}",
        text(&o)
    );
    assert_eq!(
        std::fs::read(&victim).unwrap(),
        before,
        "the input was touched"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// The same clash with an input that does not exist, in the current folder: the output of q.bin
// must not be written over the name given as another input (it was, and the missing input was
// then reported as unreadable).
#[test]
fn an_output_named_as_a_missing_input_is_refused_too() {
    let dir = temp_dir("replace-missing-input");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(golden("tiny_rot30.scene.bin"), dir.join("q.bin")).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cobevmoe-infer"))
        .current_dir(&dir)
        .args(["q.bin", "q.out.safetensors", "--out", ".", "--weights"])
        .arg(golden("tiny.safetensors"))
        .env("COBEVMOE_TUNE", "rule")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("would replace the input scene q.out.safetensors"),
        "{}",
        text(&o)
    );
    assert_eq!(files_in(&dir), ["q.bin"], "something was written");
    let _ = std::fs::remove_dir_all(&dir);
}
