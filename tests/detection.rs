//! The LiDAR track's post-processing and AP (src/detection.rs) against the PyTorch reference
//! (tools/lidar_goldens.py: tools/reference/detection.py, itself checked against HEAL): the
//! same boxes and scores from the same head maps, frame by frame, and the same AP over them.

mod common;

use cobevmoe::detection::{postprocess, ApAccumulator, Box7, DetectionParams, HeadMaps};
use safetensors::{Dtype, SafeTensors};

fn floats(st: &SafeTensors, name: &str) -> Vec<f32> {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    match t.dtype() {
        Dtype::F32 => bytemuck::pod_collect_to_vec(t.data()),
        Dtype::F16 => bytemuck::pod_collect_to_vec::<u8, u16>(t.data())
            .into_iter()
            .map(|b| half::f16::from_bits(b).to_f32())
            .collect(),
        d => panic!("{name}: {d:?}"),
    }
}

fn boxes(v: &[f32]) -> Vec<Box7> {
    v.chunks(7).map(|c| c.try_into().unwrap()).collect()
}

#[test]
fn boxes_scores_and_ap_match_the_reference() {
    let bytes = std::fs::read(common::golden("lidar/postprocess.safetensors")).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let params: DetectionParams = serde_json::from_str(&meta["params"]).unwrap();
    let frames: usize = meta["frames"].parse().unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let anchors = params.anchors();
    let mut acc = ApAccumulator::default();
    let mut compared = 0;
    for f in 0..frames {
        let get = |n: &str| floats(&st, &format!("frame{f}.{n}"));
        let (cls, reg, dir) = (get("cls"), get("reg"), get("dir"));
        let det = postprocess(
            &params,
            &anchors,
            &HeadMaps {
                cls: &cls,
                reg: &reg,
                dir: &dir,
            },
        );
        let want = boxes(&get("boxes"));
        let want_scores = get("scores");
        assert_eq!(
            det.boxes.len(),
            want.len(),
            "frame {f}: number of detections"
        );
        for (i, (b, w)) in det.boxes.iter().zip(&want).enumerate() {
            for k in 0..7 {
                assert!(
                    (b[k] - w[k]).abs() <= 1e-4,
                    "frame {f} box {i} [{k}]: {b:?} against {w:?}"
                );
            }
            assert!(
                (det.scores[i] - want_scores[i]).abs() <= 1e-6,
                "frame {f} score {i}"
            );
        }
        compared += want.len();
        let truth = cobevmoe::detection::countable_truth(&params, &boxes(&get("truth")));
        assert_eq!(
            truth,
            boxes(&get("counted_truth")),
            "frame {f}: counted truth"
        );
        acc.add(&det, &truth);
    }
    assert!(compared > 1000, "{compared} boxes compared");
    let want_ap: Vec<f64> = bytemuck::pod_collect_to_vec(st.tensor("ap").unwrap().data());
    for (t, w) in want_ap.iter().enumerate() {
        let got = acc.ap(t).unwrap();
        assert!(
            (got - w).abs() < 1e-9,
            "AP@{}: {got} against {w}",
            acc.thresholds()[t]
        );
    }
}
