//! The soak test: many frames on one engine with agent counts varying frame to frame. GPU
//! buffers and host memory must stay flat and a repeated frame must stay bit-identical. Its own
//! test binary, so that no other test's allocations show in this process's memory.
//! CI runs the short version; `cargo test --release --test soak -- --ignored` the long one.

mod common;

use common::repo;

use std::sync::Arc;

use cobevmoe::model::Weights;
use cobevmoe::{AdapterChoice, Engine, GpuContext, Placement, RunOptions, Scene};
use common::{rng, uniform};
use rand::Rng;

fn tiny_scene(r: &mut rand::rngs::SmallRng, agents: usize) -> Scene {
    let poses = (0..agents)
        .map(|i| {
            let far = if i == 4 { 120.0 } else { 0.0 }; // a fifth agent lies beyond range
            [
                r.random_range(-30.0..30.0) + far,
                r.random_range(-30.0..30.0),
                0.0,
                0.0,
                r.random_range(-180.0..180.0),
                0.0,
            ]
        })
        .collect();
    Scene::new(
        uniform(r, agents * 32 * 16 * 16, 1.0),
        [agents, 32, 16, 16],
        Placement::Poses(poses),
    )
    .unwrap()
}

/// This process's resident memory in KiB, from /proc (Linux). Where /proc is missing the
/// memory check cannot be made: that is said, never passed silently.
fn rss_kib() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4)
}

fn soak(frames: usize) {
    // A context of its own, so that other tests' buffers do not show in its counters.
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    let mut engine = Engine::new(
        ctx.clone(),
        &Weights::open(repo("tests/golden/tiny.safetensors")).unwrap(),
    )
    .unwrap();
    let mut r = rng(2000);
    let reference_scene = tiny_scene(&mut r, 3);
    let first = engine.run(&reference_scene, RunOptions::default()).unwrap();
    // Warm up allocator pools before the baseline.
    for agents in 1..=5 {
        engine
            .run(&tiny_scene(&mut r, agents), RunOptions::default())
            .unwrap();
    }
    let (buffers0, bytes0) = ctx.buffer_usage();
    let rss0 = rss_kib();
    for i in 0..frames {
        let agents = 1 + r.random_range(0..5usize);
        let frame = engine
            .run(&tiny_scene(&mut r, agents), RunOptions::default())
            .unwrap();
        assert_eq!(frame.kept.len() + frame.dropped.len(), agents);
        if i % 50 == 0 {
            let again = engine.run(&reference_scene, RunOptions::default()).unwrap();
            assert_eq!(
                again.fused, first.fused,
                "frame {i}: the repeated frame changed"
            );
            assert_eq!(again.segmentation[0].map, first.segmentation[0].map);
        }
    }
    let (buffers1, bytes1) = ctx.buffer_usage();
    let rss1 = rss_kib();
    eprintln!(
        "soak: {frames} frames; GPU buffers {buffers0} -> {buffers1}, {bytes0} -> {bytes1} bytes; host RSS {rss0:?} -> {rss1:?} KiB"
    );
    assert_eq!((buffers0, bytes0), (buffers1, bytes1), "GPU buffers grew");
    match (rss0, rss1) {
        (Some(a), Some(b)) => assert!(b <= a + 16 * 1024, "host memory grew from {a} to {b} KiB"),
        _ if cfg!(target_os = "linux") => {
            panic!("no /proc/self/statm: the memory check cannot run")
        }
        _ => eprintln!("soak: host memory not checked (no /proc on this system)"),
    }
}

#[test]
fn soak_short() {
    soak(200);
}

#[test]
#[ignore = "long: cargo test --release --test soak -- --ignored"]
fn soak_long() {
    soak(5000);
}
