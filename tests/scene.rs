//! Scene input: the file format and its validation, agent selection, and the STTF warp of the
//! engine, analytically and against the PyTorch goldens.

mod common;

use common::{expected, golden, repo, tensor_f32};

use cobevmoe::model::geometry::DropReason;
use cobevmoe::model::Weights;
use cobevmoe::{Engine, Placement, RunOptions, Scene};
use common::{assert_close, ctx, rng, uniform};
use nalgebra::Matrix4;
use safetensors::{Dtype, SafeTensors};

fn tiny_engine() -> Engine {
    Engine::new(ctx(), &Weights::open(golden("tiny.safetensors")).unwrap()).unwrap()
}

// ---------- goldens ----------

#[test]
fn golden_scenes_warp_mask_and_fuse_like_pytorch() {
    let mut engine = tiny_engine();
    for case in common::TINY_CASES {
        let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
        let frame = common::run_dumped(&mut engine, &scene);
        let e = expected(case);
        let st = SafeTensors::deserialize(&e).unwrap();
        let kept: Vec<i64> = bytemuck::pod_collect_to_vec(st.tensor("kept").unwrap().data());
        assert_eq!(
            frame.kept,
            kept.iter().map(|&k| k as usize).collect::<Vec<_>>(),
            "{case}: kept agents"
        );
        check_warp_mask_and_f_c(case, &frame, &e, 1e-4);
    }
}

/// Warped maps (to 1e-4 of their largest magnitude), ROI mask (exactly) and F_c (to `f_c_tol`)
/// of a dumped frame against the reference's tensors.
fn check_warp_mask_and_f_c(case: &str, frame: &cobevmoe::Frame, e: &[u8], f_c_tol: f32) {
    let want = tensor_f32(e, "warped");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert_close(
        &format!("{case}: warped"),
        frame.warped.as_ref().unwrap(),
        &want,
        1e-4 * scale,
    );
    assert_eq!(
        frame.roi_mask.as_ref().unwrap(),
        &tensor_f32(e, "roi_mask"),
        "{case}: ROI mask"
    );
    assert_close(
        &format!("{case}: F_c"),
        frame.f_c.as_ref().unwrap(),
        &tensor_f32(e, "f_c"),
        f_c_tol,
    );
}

#[test]
fn full_size_golden_scene_matches_pytorch() {
    let weights = repo("weights/cobevmoe-opv2v.safetensors");
    let mut engine = Engine::load(ctx(), weights).unwrap();
    let scene = Scene::open(golden("full_agents_3.scene.bin")).unwrap();
    let frame = common::run_dumped(&mut engine, &scene);
    let e = expected("full_agents_3");
    check_warp_mask_and_f_c("full", &frame, &e, 1e-3);
}

// ---------- analytic cases ----------

const C: usize = 32;
const HW: usize = 16;

fn scene_with(transforms: Vec<Matrix4<f64>>, seed: u64) -> Scene {
    let n = transforms.len();
    let mut r = rng(seed);
    Scene::new(
        uniform(&mut r, n * C * HW * HW, 1.0),
        [n, C, HW, HW],
        Placement::Transforms(transforms),
    )
    .unwrap()
}

fn yaw_shift(yaw_deg: f64, x: f64, y: f64) -> Matrix4<f64> {
    let (s, c) = yaw_deg.to_radians().sin_cos();
    #[rustfmt::skip]
    let m = Matrix4::new(c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    m
}

/// Slot `slot` of the warped dump, one channel.
fn plane(frame: &cobevmoe::Frame, slot: usize, channel: usize) -> Vec<f32> {
    let area = HW * HW;
    frame.warped.as_ref().unwrap()[(slot * C + channel) * area..][..area].to_vec()
}

fn source_plane(scene: &Scene, agent: usize, channel: usize) -> Vec<f32> {
    let area = HW * HW;
    scene.features[(agent * C + channel) * area..][..area].to_vec()
}

#[test]
fn identity_leaves_maps_unchanged_and_masks_whole() {
    let mut engine = tiny_engine();
    let scene = scene_with(vec![Matrix4::identity(), Matrix4::identity()], 1);
    let frame = common::run_dumped(&mut engine, &scene);
    let warped = frame.warped.unwrap();
    assert_eq!(
        &warped[..2 * C * HW * HW],
        &scene.features[..],
        "identity warp"
    );
    assert!(
        warped[2 * C * HW * HW..].iter().all(|&v| v == 0.0),
        "padded slot"
    );
    let mask = frame.roi_mask.unwrap();
    assert!(
        mask[..2 * HW * HW].iter().all(|&m| m == 1.0)
            && mask[2 * HW * HW..].iter().all(|&m| m == 0.0)
    );
}

/// `map` shifted so that out[r][c] = map[r - dr][c - dc], zeros where that falls outside.
fn shifted(map: &[f32], dr: i64, dc: i64) -> Vec<f32> {
    let n = HW as i64;
    (0..n * n)
        .map(|i| {
            let (r, c) = (i / n - dr, i % n - dc);
            if (0..n).contains(&r) && (0..n).contains(&c) {
                map[(r * n + c) as usize]
            } else {
                0.0
            }
        })
        .collect()
}

fn rot90(map: &[f32], k: usize) -> Vec<f32> {
    let mut m = map.to_vec();
    for _ in 0..k {
        m = (0..HW * HW)
            .map(|i| m[(i % HW) * HW + (HW - 1 - i / HW)])
            .collect();
    }
    m
}

// The directions below are the official STTF's (the engine matches the PyTorch reference on
// the golden scenes, rotations and shifts included): a collaborator ahead of the ego (+x) has
// its map moved up (towards row 0) in the ego's, one at +y to the right (higher columns).

#[test]
fn whole_cell_shifts_move_the_map_exactly_and_in_the_pinned_direction() {
    let mut engine = tiny_engine();
    // 1 and 2 cells (3.125 m each) along x, then along y: exact shifts, no interpolation.
    for (x, y, want) in [
        (3.125, 0.0, (-1, 0)),
        (6.25, 0.0, (-2, 0)),
        (0.0, 3.125, (0, 1)),
        (0.0, -6.25, (0, -2)),
    ] {
        let scene = scene_with(vec![Matrix4::identity(), yaw_shift(0.0, x, y)], 2);
        let frame = common::run_dumped(&mut engine, &scene);
        let (got, src) = (plane(&frame, 1, 3), source_plane(&scene, 1, 3));
        let (dr, dc) = want;
        assert!(
            shifted(&src, dr, dc) == got,
            "a shift of ({x}, {y}) m must move the map by {dr} rows and {dc} columns"
        );
    }
}

#[test]
fn quarter_turns_permute_the_map_exactly_and_in_the_pinned_direction() {
    let mut engine = tiny_engine();
    // (yaw, quarter turns of `rot90`, then the shift): the centre of rotation is (W/2, H/2) =
    // (8, 8), not the map's middle (7.5, 7.5), so a quarter turn also shifts by one cell.
    for (yaw, k, dr, dc) in [(90.0, 3, -1, 0), (-90.0, 1, 0, 1), (180.0, 2, -1, 1)] {
        let scene = scene_with(vec![Matrix4::identity(), yaw_shift(yaw, 0.0, 0.0)], 3);
        let frame = common::run_dumped(&mut engine, &scene);
        let (got, src) = (plane(&frame, 1, 5), source_plane(&scene, 1, 5));
        assert!(
            shifted(&rot90(&src, k), dr, dc) == got,
            "a {yaw} degree turn must be {k} quarter turns then a ({dr}, {dc}) shift"
        );
        // And not the opposite turn.
        assert!(shifted(&rot90(&src, 4 - k), dr, dc) != got || k == 2);
    }
}

#[test]
fn an_agent_200_m_away_is_dropped_and_reported() {
    let mut engine = tiny_engine();
    let scene = scene_with(
        vec![
            Matrix4::identity(),
            yaw_shift(0.0, 200.0, 0.0),
            yaw_shift(30.0, 10.0, 4.0),
        ],
        4,
    );
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(frame.kept, vec![0, 2]);
    assert!(
        matches!(frame.dropped[..], [(1, DropReason::OutOfRange { distance, .. })] if (distance - 200.0).abs() < 1e-9)
    );
}

#[test]
fn more_agents_than_slots_keeps_the_nearest() {
    let mut engine = tiny_engine(); // 3 slots
    let far = |d: f64| yaw_shift(0.0, d, 0.0);
    let scene = scene_with(
        vec![
            Matrix4::identity(),
            far(50.0),
            far(10.0),
            far(30.0),
            far(20.0),
        ],
        5,
    );
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(frame.kept, vec![0, 2, 4], "the nearest two, in scene order");
    let dropped: Vec<usize> = frame.dropped.iter().map(|d| d.0).collect();
    assert_eq!(dropped, vec![1, 3]);
    assert!(frame
        .dropped
        .iter()
        .all(|d| matches!(d.1, DropReason::TooManyAgents { .. })));
}

#[test]
fn poses_and_transforms_give_the_same_frame() {
    let mut engine = tiny_engine();
    let poses = vec![
        [120.0, -40.0, 1.7, 0.0, 20.0, 0.0],
        [128.0, -35.0, 1.7, 0.0, 65.0, 0.0],
    ];
    let mut r = rng(6);
    let features = uniform(&mut r, 2 * C * HW * HW, 1.0);
    let by_pose = Scene::new(
        features.clone(),
        [2, C, HW, HW],
        Placement::Poses(poses.clone()),
    )
    .unwrap();
    let by_transform = Scene::new(
        features,
        [2, C, HW, HW],
        Placement::Transforms(by_pose.transforms()),
    )
    .unwrap();
    let a = engine.run(&by_pose, RunOptions::default()).unwrap();
    let b = engine.run(&by_transform, RunOptions::default()).unwrap();
    assert_eq!(a.fused, b.fused);
}

#[test]
fn a_scene_survives_its_file_format() {
    let scene = scene_with(vec![Matrix4::identity(), yaw_shift(30.0, 5.0, 1.0)], 7);
    let back = Scene::from_bytes(&scene.to_bytes().unwrap()).unwrap();
    assert_eq!(back.features, scene.features);
    let (Placement::Transforms(a), Placement::Transforms(b)) = (&back.placement, &scene.placement)
    else {
        panic!()
    };
    assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs().max() < 1e-6));
}

// ---------- invalid scenes: each its own message ----------

type Tensors = Vec<(String, Dtype, Vec<usize>, Vec<u8>)>;

fn valid_tensors() -> Tensors {
    let mut r = rng(9);
    let features = uniform(&mut r, 2 * C * HW * HW, 1.0);
    let poses: Vec<f32> = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 2.0, 0.0, 0.0, 30.0, 0.0];
    vec![
        (
            "features".into(),
            Dtype::F32,
            vec![2, C, HW, HW],
            bytemuck::cast_slice(&features).to_vec(),
        ),
        (
            "poses".into(),
            Dtype::F32,
            vec![2, 6],
            bytemuck::cast_slice(&poses).to_vec(),
        ),
    ]
}

fn write(tensors: &Tensors, meta: &[(&str, &str)]) -> Vec<u8> {
    let meta: Vec<(String, String)> = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    common::write_tensors(tensors.clone(), &meta)
}

const META: &[(&str, &str)] = &[("format", "cobevmoe-scene"), ("version", "1")];

/// The error a scene file gives, at reading or at running.
fn scene_error(bytes: &[u8]) -> String {
    match Scene::from_bytes(bytes) {
        Err(e) => e.to_string(),
        Ok(scene) => tiny_engine()
            .run(&scene, RunOptions::default())
            .expect_err("the scene was accepted")
            .to_string(),
    }
}

fn edited(edit: impl FnOnce(&mut Tensors)) -> String {
    let mut t = valid_tensors();
    edit(&mut t);
    scene_error(&write(&t, META))
}

fn set_f32(t: &mut Tensors, name: &str, index: usize, value: f32) {
    let e = t.iter_mut().find(|e| e.0 == name).unwrap();
    e.3[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}

#[test]
fn the_valid_baseline_runs() {
    let scene = Scene::from_bytes(&write(&valid_tensors(), META)).unwrap();
    tiny_engine().run(&scene, RunOptions::default()).unwrap();
}

#[test]
fn not_a_safetensors_file() {
    let err = scene_error(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}");
    assert!(err.starts_with("scene: not a safetensors file"), "{err}");
}

#[test]
fn truncated_file() {
    let bytes = write(&valid_tensors(), META);
    let err = scene_error(&bytes[..bytes.len() / 2]);
    assert!(err.starts_with("scene: the file is truncated"), "{err}");
    let err = scene_error(&bytes[..5]);
    assert!(err.starts_with("scene: the file is truncated"), "{err}");
}

#[test]
fn wrong_format_tag_or_version() {
    let t = valid_tensors();
    let err = scene_error(&write(&t, &[("format", "other-thing"), ("version", "1")]));
    assert_eq!(
        err,
        "scene: format tag is 'other-thing', expected 'cobevmoe-scene'"
    );
    let err = scene_error(&write(
        &t,
        &[("format", "cobevmoe-scene"), ("version", "7")],
    ));
    assert_eq!(
        err,
        "scene: format version '7' is not supported (this build reads version 1)"
    );
    let err = scene_error(&write(&t, &[("version", "1")]));
    assert_eq!(
        err,
        "scene: no 'format' metadata (expected 'cobevmoe-scene')"
    );
}

#[test]
fn wrong_dtype() {
    let err = edited(|t| t[0].1 = Dtype::I32);
    assert_eq!(err, "scene: 'features' has dtype I32, expected F32 or F16");
    let err = edited(|t| t[1] = ("poses".into(), Dtype::I32, vec![2, 6], vec![0; 48]));
    assert_eq!(err, "scene: 'poses' has dtype I32, expected F32 or F64");
}

#[test]
fn feature_shape_that_disagrees_with_the_model() {
    let err = edited(|t| t[0].2 = vec![2, C, HW / 2, HW * 2]);
    assert_eq!(
        err,
        format!("scene: features are [2, {C}, 8, 32], the model takes [N, {C}, {HW}, {HW}]")
    );
    let err = edited(|t| t[1].2 = vec![3, 4]);
    assert!(
        err.contains("'poses' has shape [3, 4], expected [2, 6]"),
        "{err}"
    );
}

#[test]
fn zero_agents() {
    let err = edited(|t| {
        t[0] = ("features".into(), Dtype::F32, vec![0, C, HW, HW], vec![]);
        t[1] = ("poses".into(), Dtype::F32, vec![0, 6], vec![]);
    });
    assert_eq!(
        err,
        "scene: the scene has no agents (agent 0 must be the ego)"
    );
}

#[test]
fn nan_or_inf_features() {
    let err = edited(|t| set_f32(t, "features", C * HW * HW + 3 * HW * HW + 17, f32::NAN));
    assert_eq!(
        err,
        "scene: features of agent 1 hold a non-finite value (channel 3, cell 17)"
    );
    let err = edited(|t| set_f32(t, "features", 5, f32::INFINITY));
    assert_eq!(
        err,
        "scene: features of agent 0 hold a non-finite value (channel 0, cell 5)"
    );
}

#[test]
fn non_finite_or_implausible_poses() {
    let err = edited(|t| set_f32(t, "poses", 10, f32::NAN));
    assert_eq!(err, "scene: pose of agent 1 holds NaN or infinite values");
    let err = edited(|t| set_f32(t, "poses", 6, 3.0e30));
    assert!(
        err.starts_with("scene: pose of agent 1 is out of any plausible range"),
        "{err}"
    );
}

fn with_transforms(ts: &[Matrix4<f64>]) -> String {
    edited(|t| {
        let v: Vec<f32> = ts
            .iter()
            .flat_map(|m| m.transpose().iter().map(|&x| x as f32).collect::<Vec<_>>())
            .collect();
        t[1] = (
            "transforms".into(),
            Dtype::F32,
            vec![2, 4, 4],
            bytemuck::cast_slice(&v).to_vec(),
        );
    })
}

#[test]
fn transforms_that_are_not_rigid() {
    let mut scaled = yaw_shift(30.0, 5.0, 0.0);
    scaled[(0, 0)] *= 2.0;
    let err = with_transforms(&[Matrix4::identity(), scaled]);
    assert!(
        err.starts_with(
            "scene: transform of agent 1 is not a rigid motion: rotation part is not orthonormal"
        ),
        "{err}"
    );
    let mut mirrored = Matrix4::identity();
    mirrored[(1, 1)] = -1.0;
    let err = with_transforms(&[Matrix4::identity(), mirrored]);
    assert_eq!(err, "scene: transform of agent 1 is not a rigid motion: rotation part is a reflection (determinant -1)");
    let mut projective = yaw_shift(0.0, 1.0, 0.0);
    projective[(3, 0)] = 0.5;
    let err = with_transforms(&[Matrix4::identity(), projective]);
    assert!(err.contains("last row is"), "{err}");
    let mut nan = yaw_shift(0.0, 1.0, 0.0);
    nan[(0, 3)] = f64::NAN;
    let err = with_transforms(&[Matrix4::identity(), nan]);
    assert_eq!(
        err,
        "scene: transform of agent 1 is not a rigid motion: holds NaN or infinite values"
    );
    let err = with_transforms(&[yaw_shift(10.0, 0.0, 0.0), Matrix4::identity()]);
    assert_eq!(
        err,
        "scene: transform of agent 0 (the ego) must be the identity"
    );
}

#[test]
fn placement_missing_or_doubled() {
    let err = edited(|t| {
        t.pop();
    });
    assert_eq!(err, "scene: neither 'poses' nor 'transforms' given");
    let err = edited(|t| {
        let eye: Vec<f32> = (0..32)
            .map(|i| if i % 5 == 0 { 1.0 } else { 0.0 })
            .collect();
        t.push((
            "transforms".into(),
            Dtype::F32,
            vec![2, 4, 4],
            bytemuck::cast_slice(&eye).to_vec(),
        ));
    });
    assert_eq!(err, "scene: both 'poses' and 'transforms' given; give one");
}

// ---------- camera input ----------

/// A valid camera scene of `n` agents with 4 cameras of 8 x 12 pixels: plausible intrinsics,
/// cameras turned by 90 degrees about the vertical, poses in a row.
fn camera_scene(n: usize) -> Scene {
    use cobevmoe::scene::Cameras;
    use nalgebra::Matrix3;
    let m = 4;
    let k = Matrix3::new(30.0, 0.0, 6.0, 0.0, 30.0, 4.0, 0.0, 0.0, 1.0);
    let extrinsic = |c: usize| {
        let a = c as f64 * std::f64::consts::FRAC_PI_2;
        let mut e = Matrix4::identity();
        e[(0, 0)] = a.cos();
        e[(0, 1)] = -a.sin();
        e[(1, 0)] = a.sin();
        e[(1, 1)] = a.cos();
        e[(2, 3)] = 1.5;
        e
    };
    let cameras = Cameras {
        images: (0..n * m * 8 * 12 * 3)
            .map(|i| (i * 7 % 251) as u8)
            .collect(),
        shape: [n, m, 8, 12],
        intrinsics: vec![k; n * m],
        extrinsics: (0..n * m).map(|i| extrinsic(i % m)).collect(),
    };
    let poses = (0..n)
        .map(|i| [10.0 * i as f64, 0.0, 0.0, 0.0, 0.0, 0.0])
        .collect();
    Scene::from_cameras(cameras, Placement::Poses(poses)).unwrap()
}

/// `camera_scene(2)` as a file with one tensor replaced (or removed with `None`) or added.
fn camera_file_with(name: &str, tensor: Option<common::Tensor>) -> Vec<u8> {
    let (mut tensors, meta) = common::read_tensors(&camera_scene(2).to_bytes().unwrap());
    tensors.retain(|t| t.0 != name);
    tensors.extend(tensor);
    common::write_tensors(tensors, &meta)
}

fn f64_tensor(name: &str, shape: Vec<usize>, values: &[f64]) -> common::Tensor {
    (
        name.into(),
        Dtype::F64,
        shape,
        bytemuck::cast_slice(values).to_vec(),
    )
}

#[test]
fn a_camera_scene_reads_back_as_written() {
    let scene = camera_scene(3);
    let back = Scene::from_bytes(&scene.to_bytes().unwrap()).unwrap();
    assert_eq!(back.cameras, scene.cameras);
    assert_eq!(back.agents(), 3);
    assert!(back.features.is_empty());
}

#[test]
fn every_camera_input_fault_has_its_own_message() {
    let mut k = vec![0.0f64; 2 * 4 * 9];
    for c in 0..8 {
        k[c * 9..c * 9 + 9].copy_from_slice(&[30.0, 0.0, 6.0, 0.0, 30.0, 4.0, 0.0, 0.0, 1.0]);
    }
    let mut singular = k.clone();
    // Singular with positive focal lengths (a non-positive one is refused first, by name).
    singular[5 * 9..5 * 9 + 9].copy_from_slice(&[30.0, 0.0, 6.0, 0.0, 30.0, 12.0, 0.0, 0.0, 0.0]);
    let mut nan = k.clone();
    nan[9 + 4] = f64::NAN;
    let mut e = vec![0.0f64; 2 * 4 * 16];
    for c in 0..8 {
        for d in 0..4 {
            e[c * 16 + d * 5] = 1.0;
        }
    }
    let mut sheared = e.clone();
    sheared[3 * 16 + 1] = 0.5;
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (
            camera_file_with(
                "features",
                Some(("features".into(), Dtype::F32, vec![2, 1, 1, 1], vec![0; 8])),
            ),
            "'features' and 'images' given",
        ),
        (
            camera_file_with("images", None),
            "no input given: a scene needs 'features'",
        ),
        (
            camera_file_with(
                "images",
                Some((
                    "images".into(),
                    Dtype::F32,
                    vec![2, 4, 8, 12, 3],
                    vec![0; 2 * 4 * 8 * 12 * 3 * 4],
                )),
            ),
            "'images' has dtype F32, expected U8",
        ),
        (
            camera_file_with(
                "images",
                Some((
                    "images".into(),
                    Dtype::U8,
                    vec![2, 4, 8, 12, 4],
                    vec![0; 2 * 4 * 8 * 12 * 4],
                )),
            ),
            "'images' has 4 channels, expected 3",
        ),
        (
            camera_file_with(
                "images",
                Some((
                    "images".into(),
                    Dtype::U8,
                    vec![2, 8, 12, 3],
                    vec![0; 2 * 8 * 12 * 3],
                )),
            ),
            "expected [N, M, H, W, 3]",
        ),
        (
            camera_file_with("intrinsics", None),
            "'images', 'intrinsics' and 'extrinsics' together",
        ),
        (
            camera_file_with(
                "intrinsics",
                Some(f64_tensor("intrinsics", vec![2, 3, 3, 3], &k[..54])),
            ),
            "'intrinsics' has shape [2, 3, 3, 3], expected [2, 4, 3, 3]",
        ),
        (
            camera_file_with(
                "intrinsics",
                Some(f64_tensor("intrinsics", vec![2, 4, 3, 3], &singular)),
            ),
            "intrinsics of agent 1, camera 1 are singular",
        ),
        (
            camera_file_with(
                "intrinsics",
                Some(f64_tensor("intrinsics", vec![2, 4, 3, 3], &nan)),
            ),
            "intrinsics of agent 0, camera 1 hold NaN",
        ),
        (
            camera_file_with(
                "extrinsics",
                Some(f64_tensor("extrinsics", vec![2, 4, 4, 4], &sheared)),
            ),
            "extrinsics of agent 0, camera 3 are not a rigid motion",
        ),
    ];
    for (bytes, want) in cases {
        let err = Scene::from_bytes(&bytes).unwrap_err().to_string();
        assert!(err.contains(want), "expected '{want}' in: {err}");
    }
    // Well-formed camera input against a model without a camera encoder: named, not a panic.
    let err = tiny_engine()
        .run(&camera_scene(2), RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("the model has no camera encoder"), "{err}");
}
