//! The LiDAR track against the PyTorch reference (tools/lidar_goldens.py: tools/reference/
//! lidar.py, itself checked stage by stage against HEAL): the tiny seeded model on scenes of
//! two agents, the ego alone, and an agent out of range beside one without points. Pillars'
//! canvas, each agent's map, the warped slots, F_c, the fused map and the heads' maps to 1e-4
//! of their scale; the same boxes after NMS (centres within 1 cm, yaw 1e-3, scores 1e-4).

mod common;

use cobevmoe::model::Weights;
use cobevmoe::{Engine, RunOptions, Scene};
use common::{ctx, golden, tensor_f32};
use safetensors::SafeTensors;

const CASES: [&str; 3] = [
    "tiny_lidar_two_agents",
    "tiny_lidar_ego_only",
    "tiny_lidar_far_and_empty",
];

fn relative(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let worst = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= tol * scale,
        "{what}: max |diff| {worst} against scale {scale}"
    );
}

/// The same boxes after NMS, in order: centres within 1 cm, yaw within 1e-3 rad, scores 1e-4.
fn check_boxes(case: &str, det: &cobevmoe::detection::Detections, want: &[f32], scores: &[f32]) {
    assert_eq!(det.boxes.len(), scores.len(), "{case}: number of boxes");
    for (i, b) in det.boxes.iter().enumerate() {
        let w = &want[i * 7..(i + 1) * 7];
        let centre = (b[0] - w[0]).abs() < 0.01 && (b[1] - w[1]).abs() < 0.01;
        assert!(centre, "{case} box {i}: {b:?} against {w:?}");
        assert!(
            (b[6] - w[6]).abs() < 1e-3,
            "{case} box {i} yaw: {b:?} against {w:?}"
        );
        assert!((det.scores[i] - scores[i]).abs() < 1e-4, "{case} score {i}");
    }
}

/// Rows `kept` of a [N, per] tensor, in that order.
fn rows(v: &[f32], n: usize, kept: &[usize]) -> Vec<f32> {
    let per = v.len() / n;
    kept.iter()
        .flat_map(|&i| v[i * per..(i + 1) * per].to_vec())
        .collect()
}

#[test]
fn tiny_lidar_cases_match_pytorch() {
    let mut engine = Engine::new(
        ctx(),
        &Weights::open(golden("lidar/tiny_lidar.safetensors")).unwrap(),
    )
    .unwrap();
    for case in CASES {
        let scene = Scene::open(golden(&format!("lidar/{case}.scene.bin"))).unwrap();
        let opts = RunOptions {
            dump: true,
            ..RunOptions::default()
        };
        let f = engine.run(&scene, opts).unwrap();
        let bytes = std::fs::read(golden(&format!("lidar/{case}.expected.safetensors"))).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let kept: Vec<i64> = bytemuck::pod_collect_to_vec(st.tensor("kept").unwrap().data());
        let kept: Vec<usize> = kept.iter().map(|&k| k as usize).collect();
        assert_eq!(f.kept, kept, "{case}: kept agents");
        let n = scene.agents();
        let t = |name: &str| tensor_f32(&bytes, name);
        relative(
            &format!("{case}: pillars"),
            f.pillars.as_ref().unwrap(),
            &rows(&t("pillars"), n, &kept),
            1e-5,
        );
        relative(
            &format!("{case}: bev"),
            f.bev.as_ref().unwrap(),
            &rows(&t("bev"), n, &kept),
            1e-4,
        );
        relative(
            &format!("{case}: warped"),
            f.warped.as_ref().unwrap(),
            &t("warped"),
            1e-4,
        );
        relative(
            &format!("{case}: F_c"),
            f.f_c.as_ref().unwrap(),
            &t("f_c"),
            1e-4,
        );
        relative(&format!("{case}: fused"), &f.fused, &t("fused"), 1e-4);
        let [cls, reg, dir] = f.head_maps.as_ref().unwrap();
        relative(&format!("{case}: cls"), cls, &t("cls"), 1e-4);
        relative(&format!("{case}: reg"), reg, &t("reg"), 1e-4);
        relative(&format!("{case}: dir"), dir, &t("dir"), 1e-4);
        check_boxes(
            case,
            f.detections.as_ref().unwrap(),
            &t("boxes"),
            &t("scores"),
        );
    }
}

/// The shipped LiDAR model (the published DAIR-V2X sizes, seeded) on the LiDAR sample: a
/// vehicle and a roadside unit of about 10^5 points each. Every 61st value of the large
/// tensors (the golden keeps those), the heads' maps whole, the boxes.
#[test]
fn full_lidar_sample_matches_pytorch() {
    let mut engine = Engine::load(ctx(), cobevmoe::DEFAULT_LIDAR_MODEL).unwrap();
    let scene = Scene::open(cobevmoe::SAMPLE_LIDAR_SCENE).unwrap();
    let opts = RunOptions {
        dump: true,
        ..RunOptions::default()
    };
    let f = engine.run(&scene, opts).unwrap();
    let bytes = std::fs::read(golden("lidar/full_lidar.expected.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let stride: usize = meta.metadata().as_ref().unwrap()["stride"].parse().unwrap();
    let kept: Vec<i64> = bytemuck::pod_collect_to_vec(st.tensor("kept").unwrap().data());
    assert_eq!(f.kept, kept.iter().map(|&k| k as usize).collect::<Vec<_>>());
    let t = |name: &str| tensor_f32(&bytes, name);
    let strided = |v: &[f32]| v.iter().step_by(stride).copied().collect::<Vec<f32>>();
    // every agent is kept in this scene: slot order is scene order
    relative(
        "full: pillars",
        &strided(f.pillars.as_ref().unwrap()),
        &t("pillars_strided"),
        1e-5,
    );
    relative(
        "full: bev",
        &strided(f.bev.as_ref().unwrap()),
        &t("bev_strided"),
        1e-4,
    );
    relative(
        "full: warped",
        &strided(f.warped.as_ref().unwrap()),
        &t("warped_strided"),
        1e-4,
    );
    relative(
        "full: F_c",
        &strided(f.f_c.as_ref().unwrap()),
        &t("f_c_strided"),
        1e-4,
    );
    relative("full: fused", &strided(&f.fused), &t("fused_strided"), 1e-4);
    let [cls, reg, dir] = f.head_maps.as_ref().unwrap();
    relative("full: cls", cls, &t("cls"), 1e-4);
    relative("full: reg", reg, &t("reg"), 1e-4);
    relative("full: dir", dir, &t("dir"), 1e-4);
    check_boxes(
        "full",
        f.detections.as_ref().unwrap(),
        &t("boxes"),
        &t("scores"),
    );
    let ap: Vec<f64> = bytemuck::pod_collect_to_vec(st.tensor("ap").unwrap().data());
    let got = f.ap.as_ref().expect("the sample has truth boxes");
    for (g, w) in got.iter().zip(&ap) {
        assert!((g.unwrap_or(-1.0) - w).abs() < 1e-9, "AP {g:?} against {w}");
    }
}

/// The host voxeliser against the reference's, exactly: per agent every pillar's cell in order
/// of first appearance, its count, and its points as kept (every `stride`-th row of them).
fn check_pillars(case: &str, engine: &Engine, scene: &Scene, bytes: &[u8], stride: usize) {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let ints =
        |name: &str| -> Vec<i64> { bytemuck::pod_collect_to_vec(st.tensor(name).unwrap().data()) };
    let lidar = engine.config().lidar.as_ref().unwrap();
    let mut vox = cobevmoe::points::Voxelizer::new(lidar.pillar_grid());
    let points = scene.points.as_ref().unwrap();
    for i in 0..points.agents() {
        let p = vox.voxelize(points.agent(i));
        let coords: Vec<i64> = p
            .coords
            .iter()
            .flat_map(|c| [c[0] as i64, c[1] as i64])
            .collect();
        assert_eq!(
            coords,
            ints(&format!("agent{i}.pillar_coords")),
            "{case} agent {i}: pillar cells"
        );
        let counts: Vec<i64> = (0..p.len()).map(|m| p.count(m) as i64).collect();
        assert_eq!(
            counts,
            ints(&format!("agent{i}.pillar_counts")),
            "{case} agent {i}: pillar counts"
        );
        let rows: Vec<f32> = p
            .points
            .chunks(4)
            .step_by(stride)
            .flatten()
            .copied()
            .collect();
        assert_eq!(
            rows,
            tensor_f32(bytes, &format!("agent{i}.pillar_points")),
            "{case} agent {i}: points"
        );
    }
}

#[test]
fn the_voxeliser_is_the_reference_s_exactly() {
    let weights = Weights::open(golden("lidar/tiny_lidar.safetensors")).unwrap();
    let engine = Engine::new(ctx(), &weights).unwrap();
    for case in CASES {
        let scene = Scene::open(golden(&format!("lidar/{case}.scene.bin"))).unwrap();
        let bytes = std::fs::read(golden(&format!("lidar/{case}.expected.safetensors"))).unwrap();
        check_pillars(case, &engine, &scene, &bytes, 1);
    }
    let engine = Engine::load(ctx(), cobevmoe::DEFAULT_LIDAR_MODEL).unwrap();
    let scene = Scene::open(cobevmoe::SAMPLE_LIDAR_SCENE).unwrap();
    let bytes = std::fs::read(golden("lidar/full_lidar.expected.safetensors")).unwrap();
    check_pillars("full", &engine, &scene, &bytes, 61);
}
