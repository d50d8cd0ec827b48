//! LiDAR scenes (docs/numerics.md section 10): the file format's `points`, `point_offsets` and
//! `gt_boxes`, each malformed input its own message, and a LiDAR scene refused by name by a
//! model without a LiDAR encoder.

mod common;

use cobevmoe::model::Weights;
use cobevmoe::scene::{PointClouds, MAX_AGENT_POINTS};
use cobevmoe::{Engine, Placement, RunOptions, Scene};
use common::{ctx, golden};
use safetensors::Dtype;

type Tensors = Vec<(String, Dtype, Vec<usize>, Vec<u8>)>;
fn meta() -> Vec<(String, String)> {
    vec![
        ("format".into(), "cobevmoe-scene".into()),
        ("version".into(), "1".into()),
    ]
}

fn points(rows: usize) -> Vec<f32> {
    (0..rows * 4)
        .map(|i| ((i * 37) % 101) as f32 * 0.25 - 12.0)
        .collect()
}

fn valid() -> Tensors {
    let pts = points(10);
    let offsets: Vec<i64> = vec![0, 6, 10];
    let poses: Vec<f32> = vec![0.0, 0.0, 1.9, 0.0, 0.0, 0.0, 10.0, 2.0, 1.9, 0.0, 30.0, 0.0];
    let boxes: Vec<f32> = vec![5.0, 1.0, -1.0, 1.5, 1.8, 4.2, 0.3];
    vec![
        (
            "points".into(),
            Dtype::F32,
            vec![10, 4],
            bytemuck::cast_slice(&pts).to_vec(),
        ),
        (
            "point_offsets".into(),
            Dtype::I64,
            vec![3],
            bytemuck::cast_slice(&offsets).to_vec(),
        ),
        (
            "poses".into(),
            Dtype::F32,
            vec![2, 6],
            bytemuck::cast_slice(&poses).to_vec(),
        ),
        (
            "gt_boxes".into(),
            Dtype::F32,
            vec![1, 7],
            bytemuck::cast_slice(&boxes).to_vec(),
        ),
    ]
}

fn error(edit: impl FnOnce(&mut Tensors)) -> String {
    let mut t = valid();
    edit(&mut t);
    match Scene::from_bytes(&common::write_tensors(t, &meta())) {
        Err(e) => e.to_string(),
        Ok(s) => panic!("accepted: {:?}", s.points.map(|p| p.offsets)),
    }
}

fn set(t: &mut Tensors, name: &str, dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) {
    let e = t.iter_mut().find(|e| e.0 == name).unwrap();
    *e = (name.into(), dtype, shape, data);
}

fn offsets(t: &mut Tensors, o: &[i64]) {
    set(
        t,
        "point_offsets",
        Dtype::I64,
        vec![o.len()],
        bytemuck::cast_slice(o).to_vec(),
    );
}

fn set_point(t: &mut Tensors, index: usize, value: f32) {
    let e = t.iter_mut().find(|e| e.0 == "points").unwrap();
    e.3[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}

#[test]
fn a_lidar_scene_reads_and_survives_its_format() {
    let s = Scene::from_bytes(&common::write_tensors(valid(), &meta())).unwrap();
    let p = s.points.as_ref().unwrap();
    assert_eq!((s.agents(), p.offsets.clone()), (2, vec![0, 6, 10]));
    assert_eq!(p.agent(1), &points(10)[24..]);
    assert_eq!(s.gt_boxes.as_ref().unwrap()[0][5], 4.2);
    let again = Scene::from_bytes(&s.to_bytes().unwrap()).unwrap();
    assert_eq!(again.points, s.points);
    assert_eq!(again.gt_boxes, s.gt_boxes);
    assert_eq!(again.placement, s.placement);
    // offsets as i32 and u32 read alike
    for dtype in [Dtype::I32, Dtype::U32] {
        let mut t = valid();
        let o: Vec<u32> = vec![0, 6, 10];
        set(
            &mut t,
            "point_offsets",
            dtype,
            vec![3],
            bytemuck::cast_slice(&o).to_vec(),
        );
        let s2 = Scene::from_bytes(&common::write_tensors(t, &meta())).unwrap();
        assert_eq!(s2.points, s.points);
    }
}

#[test]
fn an_agent_without_points_is_an_empty_map_not_an_error() {
    let mut t = valid();
    offsets(&mut t, &[0, 10, 10]);
    let s = Scene::from_bytes(&common::write_tensors(t, &meta())).unwrap();
    assert!(s.points.unwrap().agent(1).is_empty());
}

#[test]
fn malformed_offsets_each_have_their_message() {
    let cases: Vec<(&[i64], &str)> = vec![
        (
            &[0, 11, 10],
            "'point_offsets' goes back at agent 1: 11 then 10",
        ),
        (
            &[0, 6, 9],
            "'point_offsets' ends at 9, but 'points' holds 10 rows",
        ),
        (&[2, 6, 10], "'point_offsets' starts at 2"),
        (&[0, -1, 10], "'point_offsets' entry 1 is -1"),
        (&[10], "'point_offsets' has 1 entries: it needs N + 1"),
    ];
    for (o, want) in cases {
        let got = error(|t| offsets(t, o));
        assert!(got.contains(want), "{o:?}: {got}");
    }
    let got = error(|t| set(t, "point_offsets", Dtype::F32, vec![3], vec![0; 12]));
    assert!(
        got.contains("'point_offsets' has dtype F32, expected I64, I32 or U32"),
        "{got}"
    );
    let got = error(|t| t.retain(|e| e.0 != "point_offsets"));
    assert!(got.contains("'points' needs 'point_offsets'"), "{got}");
    // poses for another number of agents than the offsets give
    let got = error(|t| offsets(t, &[0, 3, 6, 10]));
    assert!(got.contains("expected [3, 6]"), "{got}");
}

#[test]
fn bad_points_each_have_their_message() {
    let got = error(|t| set_point(t, 4 * 7 + 2, f32::NAN));
    assert!(
        got.contains("point 7 (agent 1) holds a non-finite z"),
        "{got}"
    );
    let got = error(|t| set_point(t, 4 * 2, 3.0e4));
    assert!(
        got.contains("point 2 (agent 0) has x = 3e4 m, beyond the 1e4 m"),
        "{got}"
    );
    let got = error(|t| set_point(t, 4 * 9 + 3, f32::INFINITY));
    assert!(
        got.contains("point 9 (agent 1) holds a non-finite intensity"),
        "{got}"
    );
    let got = error(|t| set(t, "points", Dtype::F32, vec![8, 5], vec![0; 160]));
    assert!(
        got.contains("'points' has shape [8, 5], expected [P, 4]"),
        "{got}"
    );
    let got = error(|t| set(t, "points", Dtype::F64, vec![10, 4], vec![0; 320]));
    assert!(
        got.contains("'points' has dtype F64, expected F32"),
        "{got}"
    );
}

#[test]
fn too_many_points_are_refused_by_the_limit() {
    let rows = MAX_AGENT_POINTS + 1;
    let p = PointClouds {
        points: vec![0.0; rows * 4],
        offsets: vec![0, rows],
    };
    let e = Scene::from_points(p, Placement::Poses(vec![[0.0; 6]])).unwrap_err();
    assert!(
        e.to_string().contains(&format!(
            "agent 0 gives {rows} points, beyond the {MAX_AGENT_POINTS}"
        )),
        "{e}"
    );
}

#[test]
fn truth_boxes_and_mixed_inputs() {
    let bad_box = |b: [f32; 7]| {
        error(|t| {
            set(
                t,
                "gt_boxes",
                Dtype::F32,
                vec![1, 7],
                bytemuck::cast_slice(&b).to_vec(),
            )
        })
    };
    let got = bad_box([0.0, 0.0, 0.0, 1.5, -1.0, 4.0, 0.0]);
    assert!(got.contains("truth box 0 has size h 1.5 w -1 l 4"), "{got}");
    let got = bad_box([f32::NAN, 0.0, 0.0, 1.5, 1.0, 4.0, 0.0]);
    assert!(got.contains("truth box 0 holds NaN"), "{got}");
    let got = error(|t| set(t, "gt_boxes", Dtype::F32, vec![7], vec![0; 28]));
    assert!(
        got.contains("'gt_boxes' has shape [7], expected [K, 7]"),
        "{got}"
    );
    let got = error(|t| {
        t.push(("features".into(), Dtype::F32, vec![2, 1, 1, 1], vec![0; 8]));
    });
    assert!(got.contains("'features' and 'points' given"), "{got}");
    let got = error(|t| t.push(("gt_static".into(), Dtype::U8, vec![2, 2], vec![0; 4])));
    assert!(
        got.contains("'gt_static' belongs to a segmentation scene"),
        "{got}"
    );
    let got = error(|t| t.retain(|e| e.0 != "points"));
    assert!(
        got.contains("'point_offsets' given without 'points'"),
        "{got}"
    );
}

#[test]
fn a_segmentation_model_refuses_a_lidar_scene_by_name() {
    let scene = Scene::from_bytes(&common::write_tensors(valid(), &meta())).unwrap();
    let mut engine =
        Engine::new(ctx(), &Weights::open(golden("tiny.safetensors")).unwrap()).unwrap();
    let e = engine
        .run(&scene, RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("the scene gives LiDAR points (2 agents, 10 points) but the model is a segmentation model"),
        "{e}"
    );
}
