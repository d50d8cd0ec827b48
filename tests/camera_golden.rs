//! Camera scenes through the whole engine against the PyTorch reference (tools/camera_goldens.py):
//! the encoder's BEV maps, the fused map, probabilities and class maps, for 1 to 3 agents and
//! for images the engine resizes.

mod common;

use cobevmoe::{Engine, RunOptions, Scene};
use common::goldens::{
    check_camera_case as check_case, check_camera_scene as check_scene, first_agents, relative,
};
use common::{ctx, expected, golden, tensor_f32};

#[test]
fn camera_scenes_of_one_to_three_agents_match_pytorch() {
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    for n in 1..=3 {
        check_case(&mut engine, &format!("tiny_camera_agents_{n}"), 1e-4);
    }
}

#[test]
fn images_of_another_size_are_resized_as_the_reference_does() {
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    check_case(&mut engine, "tiny_camera_resized", 1e-4);
}

#[test]
fn encode_gives_each_agent_its_map_as_the_reference() {
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    let case = "tiny_camera_agents_3";
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let maps = engine.encode(scene.cameras.as_ref().unwrap()).unwrap();
    let rel = relative(&maps, &tensor_f32(&expected(case), "bev"));
    assert!(rel <= 1e-4, "encode: bev relative difference {rel:e}");
    // The maps are the agents' own: a features scene of them fuses as the camera scene does.
    let [n, _, _, _] = scene.cameras.as_ref().unwrap().shape;
    let c = engine.config().channels();
    let (h, w) = (engine.config().height(), engine.config().width());
    let features = Scene::new(maps, [n, c, h, w], scene.placement.clone()).unwrap();
    let from_maps = engine.run(&features, RunOptions::default()).unwrap();
    let from_cameras = engine.run(&scene, RunOptions::default()).unwrap();
    assert!(relative(&from_maps.fused, &from_cameras.fused) <= 1e-6);
}

/// The default model at its full configuration (four 512 x 512 cameras per agent, seeded
/// weights converted by tools/convert.py) on the first 1 to 3 agents of the sample camera
/// scene: the acceptance cases of the camera track. About 6 s of encoder per agent on the
/// software adapter.
#[test]
fn full_size_camera_scenes_match_pytorch() {
    let mut engine = Engine::load(ctx(), cobevmoe::SEEDED_OPV2V_MODEL).unwrap();
    let sample = Scene::open(common::repo("samples/three_cars_cameras.scene.bin")).unwrap();
    for n in 1..=3 {
        check_scene(
            &mut engine,
            &first_agents(&sample, n),
            &format!("full_camera_agents_{n}"),
            1e-4,
        );
    }
}

/// The shipped, trained default model on the README's camera sample (three cars of a held-out
/// town, four 128 x 128 cameras each): maps, fused map and probabilities against the PyTorch
/// reference holding the same file's weights (tools/camera_goldens.py --trained).
#[test]
fn the_trained_default_model_matches_pytorch_on_the_camera_sample() {
    let mut engine = Engine::load(ctx(), cobevmoe::DEFAULT_MODEL).unwrap();
    let sample = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE).unwrap();
    check_scene(&mut engine, &sample, "world_camera", 1e-4);
}

/// The camera encoder's 3x3 stride-1 convs by Winograd's transforms around a batched GEMM
/// (`ops::winograd`: ResNet's layers 1 to 3 on channel-blocked maps, FAX's on channel-first
/// ones), forced at F(4x4, 3x3), the larger f32 error (the measured choice keeps it where it
/// wins): the trained default model on the camera sample against the PyTorch reference at the
/// goldens' tolerance. The convs it does not list (strides, 1x1 and 7x7, 512 channels)
/// run the rule's kernel.
#[test]
fn the_trained_model_matches_pytorch_with_winograd_f4_convs() {
    let tile = "conv3x3_winograd_f4";
    // The first of these a conv lists.
    let ctx = common::forced_ctx(
        "conv2d",
        &[tile, "conv2d_subgroup_texels", "conv2d_tiled", "conv2d"],
    );
    let mut engine = Engine::load(ctx.clone(), cobevmoe::DEFAULT_MODEL).unwrap();
    let sample = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE).unwrap();
    check_scene(&mut engine, &sample, "world_camera", 1e-4);
    let ran = common::forced_runs(&ctx, tile);
    // ResNet's 24 stride-1 convs of layers 1 to 3, FAX's 3x3 convs of its BEV maps.
    assert!(ran >= 24, "{tile} ran {ran} convs");
    eprintln!("{tile}: {ran} convs");
}

/// The camera encoder is a stage like the others: a camera frame's GPU time, dispatch count
/// and per-dispatch profile include it, once per kept agent; a features frame's do not.
#[test]
fn the_camera_encoder_is_timed_counted_and_profiled_as_a_stage() {
    use cobevmoe::model::stage::FrameSpec;
    let weights = common::tiny_camera_weights();
    let mut engine = Engine::new(ctx(), &weights).unwrap();
    let scene = Scene::open(golden("tiny_camera_agents_2.scene.bin")).unwrap();
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    let features_frame = FrameSpec {
        used: 2,
        ..FrameSpec::default()
    };
    let camera_frame = FrameSpec {
        camera: true,
        ..features_frame
    };
    let one_agent = FrameSpec {
        used: 1,
        ..camera_frame
    };
    let (plain, camera, single) = (
        engine.dispatches(&features_frame),
        engine.dispatches(&camera_frame),
        engine.dispatches(&one_agent),
    );
    let per_agent = camera - plain;
    assert!(per_agent > 0, "{camera} against {plain}");
    // the fusion's dispatches do not depend on the agent count; the encoder's run per agent
    let fusion_of_one = single - per_agent / 2;
    assert_eq!(per_agent % 2, 0);
    assert!(fusion_of_one > 0);
    if engine.context().has_timestamps() {
        let names: Vec<&str> = frame.stage_ms.iter().map(|s| s.0).collect();
        assert_eq!(
            names,
            ["encoder", "warp", "swap_fusion", "comoe", "decoder"]
        );
        let profile = engine.profile_dispatches(&scene, true).unwrap().unwrap();
        assert_eq!(profile.len(), camera);
        assert!(
            profile
                .iter()
                .any(|d| d.label.starts_with("encoder.encoder.layer") && d.flops > 0),
            "{profile:?}"
        );
        let features = Scene::new(
            frame
                .bev
                .clone()
                .unwrap_or_else(|| vec![0.0; 2 * 32 * 16 * 16]),
            [2, 32, 16, 16],
            scene.placement.clone(),
        )
        .unwrap();
        let names: Vec<&str> = engine
            .run(&features, RunOptions::default())
            .unwrap()
            .stage_ms
            .iter()
            .map(|s| s.0)
            .collect();
        assert_eq!(names, ["warp", "swap_fusion", "comoe", "decoder"]);
    }
}
