//! Hostile inputs, long runs and device trouble: nothing panics, nothing drifts, every fault
//! is an error that names it.

mod common;

use common::repo;

use std::sync::Arc;

use cobevmoe::model::geometry::plan_frame;
use cobevmoe::model::{ModelWeights, Weights};
use cobevmoe::{AdapterChoice, Engine, GpuContext, RunOptions, Scene};
use common::rng;
use rand::Rng;

fn micro() -> Weights {
    Weights::open(repo("fuzz/micro.safetensors")).unwrap()
}

fn tiny_lidar() -> Weights {
    Weights::open(repo("tests/golden/lidar/tiny_lidar.safetensors")).unwrap()
}

/// What the fuzz targets run, for the replay and mutation tests below.
fn scene_path(bytes: &[u8], weights: &Weights) {
    if let Ok(scene) = Scene::from_bytes(bytes) {
        let _ = plan_frame(&weights.config, &scene);
        if let Some(points) = &scene.points {
            let lidar = tiny_lidar().config;
            if let Ok(plan) = plan_frame(&lidar, &scene) {
                let grid = lidar.lidar.as_ref().unwrap().pillar_grid();
                let mut vox = cobevmoe::points::Voxelizer::new(grid.clone());
                for &i in &plan.selection.kept {
                    let p = vox.voxelize(points.agent(i));
                    assert!(p.len() <= grid.max_pillars);
                    assert!(p.points.len() / 4 <= grid.max_pillars * grid.max_points);
                }
            }
        }
        let _ = scene.to_bytes();
    }
}

fn weights_path(bytes: &[u8]) {
    if let Ok(w) = Weights::from_bytes(bytes) {
        let _ = ModelWeights::load(&w);
    }
}

fn files(dir: &str) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for d in [
        format!("fuzz/corpus/{dir}"),
        format!("fuzz/regressions/{dir}"),
    ] {
        if let Ok(entries) = std::fs::read_dir(repo(&d)) {
            for e in entries.flatten() {
                out.push(std::fs::read(e.path()).unwrap());
            }
        }
    }
    out
}

#[test]
fn the_fuzz_corpus_and_its_regressions_replay_without_panic() {
    let w = micro();
    let scenes = files("scene");
    let weights = files("weights");
    assert!(
        !scenes.is_empty() && !weights.is_empty(),
        "the corpus is in fuzz/corpus"
    );
    scenes.iter().for_each(|b| scene_path(b, &w));
    weights.iter().for_each(|b| weights_path(b));
}

#[test]
fn mutated_scenes_and_weights_never_panic() {
    // A deterministic miniature of the fuzz targets: flipped bytes, cut files, spliced lengths.
    let w = micro();
    let mut r = rng(1000);
    // Inputs big enough to carry a header (the corpus also holds a few bytes-long ones).
    let seeds: Vec<Vec<u8>> = files("scene")
        .into_iter()
        .filter(|b| b.len() >= 64)
        .collect();
    let weight_seed = std::fs::read(repo("fuzz/micro.safetensors")).unwrap();
    for round in 0..600 {
        let (base, is_scene) = if round % 3 == 2 {
            (&weight_seed, false)
        } else {
            (&seeds[round % seeds.len()], true)
        };
        let mut b = base.clone();
        match round % 4 {
            0 => b.truncate(r.random_range(0..b.len())),
            1 => {
                for _ in 0..r.random_range(1..8) {
                    let i = r.random_range(0..b.len());
                    b[i] ^= 1 << r.random_range(0..8);
                }
            }
            2 => {
                // A header length field far beyond the file.
                let n: u64 = r.random_range(0..u64::MAX);
                b[..8].copy_from_slice(&n.to_le_bytes());
            }
            _ => {
                // Corrupt inside the JSON header, where shapes and offsets live.
                let header =
                    (u64::from_le_bytes(b[..8].try_into().unwrap()) as usize).min(b.len() - 8);
                let i = 8 + r.random_range(0..header.max(1));
                b[i] = b"0123456789[],:\"-e".as_slice()[r.random_range(0..17)];
            }
        }
        if is_scene {
            scene_path(&b, &w);
        } else {
            weights_path(&b);
        }
    }
}

/// Point clouds a sensor or an attacker might send: far, exactly on cell and range edges, all
/// outside, one agent empty, every point in one pillar, as many as an agent may give. Each is
/// a clear error at reading or a frame that runs (an empty grid is a correct empty map).
#[test]
fn hostile_point_clouds_are_refused_or_run() {
    use cobevmoe::scene::{PointClouds, MAX_AGENT_POINTS};
    use cobevmoe::Placement;
    let mut engine = Engine::new(common::ctx(), &tiny_lidar()).unwrap();
    let poses = Placement::Poses(vec![
        [0.0, 0.0, 1.9, 0.0, 0.0, 0.0],
        [6.0, 2.0, 1.9, 0.0, 30.0, 0.0],
    ]);
    let mut r = rng(1001);
    let mut cases: Vec<(&str, Vec<f32>, usize)> = Vec::new();
    let far: Vec<f32> = (0..400)
        .flat_map(|i| [9e3 * if i % 2 == 0 { 1.0 } else { -1.0 }, 5e3, -9e3, 1.0])
        .collect();
    cases.push(("all far outside the range", far, 200));
    let edges: Vec<f32> = (0..64)
        .flat_map(|i| {
            [
                -12.8 + 0.4 * i as f32,
                6.4 - 0.2 * (i % 3) as f32,
                if i % 2 == 0 { 1.5 } else { -3.5 },
                0.5,
            ]
        })
        .collect();
    cases.push(("on the cells' and the range's edges", edges, 32));
    let one: Vec<f32> = (0..5000).flat_map(|_| [3.01, 1.01, 0.0, 0.2]).collect();
    cases.push(("five thousand points in one pillar", one, 5000));
    let random: Vec<f32> = (0..6000)
        .flat_map(|_| {
            [
                r.random_range(-20.0..20.0),
                r.random_range(-10.0..10.0),
                r.random_range(-5.0..3.0),
                r.random_range(0.0..1.0),
            ]
        })
        .collect();
    cases.push(("the second agent without points", random, 6000));
    for (what, points, first) in cases {
        let n = points.len() / 4;
        let clouds = PointClouds {
            points,
            offsets: vec![0, first, n],
        };
        let scene = Scene::from_points(clouds, poses.clone()).unwrap();
        let f = engine
            .run(&scene, RunOptions::default())
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(f.detections.is_some(), "{what}");
    }
    let nan = PointClouds {
        points: vec![0.0, f32::NAN, 0.0, 0.0],
        offsets: vec![0, 1],
    };
    assert!(Scene::from_points(nan, Placement::Poses(vec![[0.0; 6]])).is_err());
    let too_many = PointClouds {
        points: vec![0.0; (MAX_AGENT_POINTS + 1) * 4],
        offsets: vec![0, MAX_AGENT_POINTS + 1],
    };
    let e = Scene::from_points(too_many, Placement::Poses(vec![[0.0; 6]])).unwrap_err();
    assert!(
        e.to_string()
            .contains("beyond the 4000000 an agent may give"),
        "{e}"
    );
}

#[test]
fn oversized_and_truncated_headers_are_named() {
    let good = std::fs::read(repo("fuzz/corpus/scene/poses.bin")).unwrap();
    let mut huge = good.clone();
    huge[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let err = Scene::from_bytes(&huge).unwrap_err().to_string();
    assert!(err.starts_with("scene:"), "{err}");
    let err = Scene::from_bytes(&good[..3]).unwrap_err().to_string();
    assert!(err.contains("truncated"), "{err}");
    let weights = std::fs::read(repo("fuzz/micro.safetensors")).unwrap();
    let mut huge = weights.clone();
    huge[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let err = Weights::from_bytes(&huge).err().unwrap().to_string();
    assert!(err.contains("not a safetensors file"), "{err}");
    let err = Weights::from_bytes(&weights[..weights.len() - 10])
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("truncated") && err.contains("holds"), "{err}");
}

#[test]
fn weights_of_another_config_are_named() {
    // The tiny model's tensors under the full model's config: the first tensor read mismatches.
    let full = Weights::open(repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    let relabelled = common::edited_golden(
        "tiny.safetensors",
        |_| {},
        |c| *c = serde_json::to_value(&full.config).unwrap(),
    );
    let err = ModelWeights::load(&Weights::from_bytes(&relabelled).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("fusion_net.layers.0.window_attention") && err.contains("shape"),
        "{err}"
    );
}

#[test]
fn absurd_configs_are_rejected_before_any_allocation() {
    let w = micro();
    let mut cfg = serde_json::to_value(&w.config).unwrap();
    cfg["bev_shape"] = serde_json::json!([1_000_000, 8]);
    let err = cobevmoe::model::ModelConfig::from_json(&cfg.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("bev_shape"), "{err}");
    let mut cfg = serde_json::to_value(&w.config).unwrap();
    cfg["decoder"]["num_layer"] = serde_json::json!(20);
    // The config is validated once, as the file is read: before any tensor is.
    let err = cobevmoe::model::ModelConfig::from_json(&cfg.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("num_layer 20"), "{err}");
}

#[test]
fn a_lost_device_is_an_error_not_a_hang() {
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    let mut engine = Engine::new(
        ctx.clone(),
        &Weights::open(repo("tests/golden/tiny.safetensors")).unwrap(),
    )
    .unwrap();
    let scene = Scene::open(repo("tests/golden/tiny_rot30.scene.bin")).unwrap();
    engine.run(&scene, RunOptions::default()).unwrap();
    ctx.device.destroy();
    let started = std::time::Instant::now();
    let err = engine
        .run(&scene, RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        started.elapsed().as_secs() < 30,
        "it took {:?}",
        started.elapsed()
    );
    assert!(err.starts_with("GPU error"), "{err}");
}

#[test]
fn the_micro_model_runs_end_to_end() {
    let mut engine = Engine::new(common::ctx(), &micro()).unwrap();
    let scene = Scene::open(repo("fuzz/corpus/scene/three_agents_one_far.bin")).unwrap();
    let frame = engine
        .run(
            &scene,
            RunOptions {
                diagnostics: true,
                ..Default::default()
            },
        )
        .unwrap();
    assert_eq!(frame.kept, vec![0, 1]);
    assert_eq!(frame.dropped.len(), 1);
}

#[test]
fn a_frame_past_the_wait_limit_is_slow_not_broken_and_the_engine_goes_on() {
    // A context of its own: the limit is the context's.
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    let weights = Weights::open(repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    let mut engine = Engine::new(ctx.clone(), &weights).unwrap();
    let scene = Scene::open(repo("tests/golden/full_agents_3.scene.bin")).unwrap();
    let clean = engine.run(&scene, RunOptions::default()).unwrap();
    // A full-size frame takes far more than a millisecond on any adapter.
    ctx.set_wait_limit(Some(std::time::Duration::from_millis(1)));
    let err = engine
        .run(&scene, RunOptions::default())
        .unwrap_err()
        .to_string();
    for needle in [
        "wait limit of 0.001 s",
        "waited",
        "--wait-limit",
        "COBEVMOE_WAIT_LIMIT",
    ] {
        assert!(err.contains(needle), "'{needle}' missing from: {err}");
    }
    assert!(!err.starts_with("GPU error"), "{err}");
    // The late frame still finishes on the GPU; the next one runs behind it, unharmed.
    ctx.set_wait_limit(None);
    let again = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(again.fused, clean.fused);
}

#[test]
fn the_wait_limit_reads_seconds_and_refuses_the_rest() {
    use cobevmoe::gpu::parse_wait_limit;
    assert_eq!(parse_wait_limit("0").unwrap(), None);
    assert_eq!(
        parse_wait_limit("2.5").unwrap(),
        Some(std::time::Duration::from_millis(2500))
    );
    for bad in ["-1", "nan", "inf", "soon", ""] {
        assert!(parse_wait_limit(bad).is_err(), "{bad}");
    }
}
