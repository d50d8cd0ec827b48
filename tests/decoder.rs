//! The decoder and heads, end to end from the scene file to the class maps, against the goldens.

mod common;

use common::golden;

use cobevmoe::model::decoder::iou;
use cobevmoe::model::Weights;
use cobevmoe::{Engine, RunOptions, Scene};
use common::{assert_close, ctx, repo};
use safetensors::SafeTensors;

fn check(engine: &mut Engine, case: &str, tol: f32) {
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let frame = engine
        .run(
            &scene,
            RunOptions {
                probabilities: true,
                dump: true,
                ..Default::default()
            },
        )
        .unwrap();
    let bytes = std::fs::read(golden(&format!("{case}.expected.safetensors"))).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(frame.segmentation.len(), 2, "dynamic and static heads");
    for seg in &frame.segmentation {
        let prob: Vec<f32> =
            bytemuck::pod_collect_to_vec(st.tensor(&format!("{}_prob", seg.name)).unwrap().data());
        let map = st
            .tensor(&format!("{}_map", seg.name))
            .unwrap()
            .data()
            .to_vec();
        assert_eq!(seg.size * seg.size, map.len(), "{case}: map size");
        assert_close(
            &format!("{case}: {} probabilities", seg.name),
            seg.prob.as_ref().unwrap(),
            &prob,
            tol,
        );
        let logits: Vec<f32> = bytemuck::pod_collect_to_vec(
            st.tensor(&format!("{}_logits", seg.name)).unwrap().data(),
        );
        assert_close(
            &format!("{case}: {} logits", seg.name),
            seg.logits.as_ref().unwrap(),
            &logits,
            tol,
        );
        let same = seg.map.iter().zip(&map).filter(|(a, b)| a == b).count();
        let agree = same as f64 / map.len() as f64;
        eprintln!(
            "{case}: {} map agrees on {:.4} % of cells",
            seg.name,
            100.0 * agree
        );
        assert!(
            agree >= 0.999,
            "{case}: {} map agrees on only {agree}",
            seg.name
        );
    }
}

#[test]
fn tiny_goldens_end_to_end() {
    let mut engine =
        Engine::new(ctx(), &Weights::open(golden("tiny.safetensors")).unwrap()).unwrap();
    for case in common::TINY_CASES {
        check(&mut engine, case, 1e-4);
    }
}

#[test]
fn full_size_golden_end_to_end() {
    let weights = repo("weights/cobevmoe-opv2v.safetensors");
    let mut engine = Engine::load(ctx(), weights).unwrap();
    check(&mut engine, "full_agents_3", 1e-3);
}

/// The decoder's and heads' plain 3x3 convs and CoMoE's conv of the generated kernel by
/// Winograd's F(2x2, 3x3) and F(4x4, 3x3), forced (the measured choice may keep either where it
/// wins), against the PyTorch goldens at their tolerances: the tiny model's scenes, and the
/// full-size model at F(4x4) (128 channels, the larger f32 error). The other conv3x3 problems
/// run the first kernel after it that they list.
#[test]
fn winograd_decoder_convs_match_the_goldens() {
    let forced = |tile: &str| {
        common::forced_ctx(
            "conv3x3",
            &[
                tile,
                "conv3x3_rows_texels",
                "conv3x3_subgroup_texels",
                "conv3x3",
            ],
        )
    };
    let ran = |ctx: &cobevmoe::GpuContext, tile: &str| {
        let n = common::forced_runs(ctx, tile);
        assert!(n >= 1, "{tile} ran no conv");
        n
    };
    for tile in ["conv3x3_winograd", "conv3x3_winograd_f4"] {
        let ctx = forced(tile);
        let mut engine = Engine::new(
            ctx.clone(),
            &Weights::open(golden("tiny.safetensors")).unwrap(),
        )
        .unwrap();
        eprintln!("{tile}: {} tiny convs", ran(&ctx, tile));
        for case in common::TINY_CASES {
            check(&mut engine, case, 1e-4);
        }
    }
    let ctx = forced("conv3x3_winograd_f4");
    let mut engine = Engine::load(ctx.clone(), repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    // The full-size decoder's three plain convs, the heads' conv and CoMoE's conv of the
    // generated kernel (its weights transformed each frame, reflect padding, the residual).
    assert_eq!(ran(&ctx, "conv3x3_winograd_f4"), 5);
    check(&mut engine, "full_agents_3", 1e-3);
}

#[test]
fn iou_scores_as_cobevt() {
    let truth = [0u8, 1, 1, 0, 2, 2];
    let pred = [0u8, 1, 0, 0, 2, 1];
    assert!((iou(&pred, &truth, 1) - 1.0 / 3.0).abs() < 1e-12);
    assert!((iou(&pred, &truth, 2) - 0.5).abs() < 1e-12);
    assert_eq!(iou(&pred, &truth, 3), 0.0, "absent from both");
    assert_eq!(iou(&[0, 0], &[1, 1], 1), 0.0, "absent from the prediction");
}
