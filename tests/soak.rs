//! The soak test: many frames on one engine with agent counts varying frame to frame. GPU
//! buffers and host memory must stay flat and a repeated frame must stay bit-identical. Its own
//! test binary, so that no other test's allocations show in this process's memory.
//! The same through the stream (`Engine::stream`, frames in flight two at a time).
//! CI runs the short versions; `cargo test --release --test soak -- --ignored` the long ones.

mod common;

use common::repo;

use std::sync::Arc;

use cobevmoe::model::Weights;
use cobevmoe::{AdapterChoice, Engine, GpuContext, RunOptions};
use common::{rng, tiny_scene};
use rand::Rng;

/// This process's resident memory in KiB, from /proc (Linux). Where /proc is missing the
/// memory check cannot be made: that is said, never passed silently.
fn rss_kib() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4)
}

/// The soaks one at a time: host memory is the process's, and each must see only its own.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The tiny model's engine on a context of its own, so that other tests' buffers do not show
/// in its counters.
fn tiny_engine() -> (Arc<GpuContext>, Engine) {
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    let weights = Weights::open(repo("tests/golden/tiny.safetensors")).unwrap();
    let engine = Engine::new(ctx.clone(), &weights).unwrap();
    (ctx, engine)
}

fn soak(frames: usize) {
    let _alone = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (ctx, mut engine) = tiny_engine();
    let mut r = rng(2000);
    let reference_scene = tiny_scene(&mut r, 3);
    let first = engine.run(&reference_scene, RunOptions::default()).unwrap();
    // Warm up allocator pools before the baseline.
    for agents in 1..=5 {
        engine
            .run(&tiny_scene(&mut r, agents), RunOptions::default())
            .unwrap();
    }
    let (buffers0, bytes0) = gpu_usage(&ctx);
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
    assert_flat("soak", frames, &ctx, (buffers0, bytes0), rss0);
}

/// Live GPU buffers and textures (texel copies), and their bytes.
fn gpu_usage(ctx: &GpuContext) -> (isize, isize) {
    let ((buffers, buffer_bytes), (textures, texture_bytes)) =
        (ctx.buffer_usage(), ctx.texture_usage());
    (buffers + textures, buffer_bytes + texture_bytes)
}

/// GPU buffers and textures exactly as they were, host memory within 16 MiB of where it was.
fn assert_flat(
    what: &str,
    frames: usize,
    ctx: &GpuContext,
    (buffers0, bytes0): (isize, isize),
    rss0: Option<u64>,
) {
    let (buffers1, bytes1) = gpu_usage(ctx);
    let rss1 = rss_kib();
    eprintln!(
        "{what}: {frames} frames; GPU buffers {buffers0} -> {buffers1}, {bytes0} -> {bytes1} bytes; host RSS {rss0:?} -> {rss1:?} KiB"
    );
    assert_eq!(
        (buffers0, bytes0),
        (buffers1, bytes1),
        "GPU buffers or texel copies grew"
    );
    match (rss0, rss1) {
        (Some(a), Some(b)) => assert!(b <= a + 16 * 1024, "host memory grew from {a} to {b} KiB"),
        _ if cfg!(target_os = "linux") => {
            panic!("no /proc/self/statm: the memory check cannot run")
        }
        _ => eprintln!("{what}: host memory not checked (no /proc on this system)"),
    }
}

/// [`soak`] through the stream: every result in push order, the repeated frame bit-identical
/// to the sequential engine's, a scene the engine refuses now and then in its place.
fn stream_soak(frames: usize) {
    let _alone = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (ctx, mut engine) = tiny_engine();
    let mut r = rng(2100);
    let reference_scene = tiny_scene(&mut r, 3);
    let first = engine.run(&reference_scene, RunOptions::default()).unwrap();
    let mut bad = tiny_scene(&mut r, 2);
    bad.features[7] = f32::NAN;
    // Warm up allocator pools before the baseline (the stream's queue included).
    {
        let mut stream = engine.stream().unwrap();
        for agents in 1..=5 {
            stream.push(&tiny_scene(&mut r, agents), RunOptions::default());
        }
        stream.finish();
    }
    let baseline = gpu_usage(&ctx);
    let rss0 = rss_kib();
    // What each pushed frame should be: its agent count, the reference, or refused.
    enum Want {
        Agents(usize),
        Reference,
        Refused,
    }
    let mut wanted = std::collections::VecDeque::new();
    let check = |i: usize, got: cobevmoe::Result<cobevmoe::Frame>, want: Want| match want {
        Want::Agents(n) => {
            let f = got.unwrap_or_else(|e| panic!("frame {i}: {e}"));
            assert_eq!(f.kept.len() + f.dropped.len(), n, "frame {i}");
        }
        Want::Reference => {
            let f = got.unwrap_or_else(|e| panic!("frame {i}: {e}"));
            assert_eq!(
                f.fused, first.fused,
                "frame {i}: the repeated frame changed"
            );
            assert_eq!(f.segmentation[0].map, first.segmentation[0].map);
        }
        Want::Refused => assert!(
            matches!(got, Err(cobevmoe::Error::Scene(_))),
            "frame {i}: the bad scene was not refused"
        ),
    };
    let mut stream = engine.stream().unwrap();
    let mut returned = 0;
    for i in 0..frames {
        let out = if i % 50 == 0 {
            wanted.push_back(Want::Reference);
            stream.push(&reference_scene, RunOptions::default())
        } else if i % 97 == 0 {
            wanted.push_back(Want::Refused);
            stream.push(&bad, RunOptions::default())
        } else {
            let agents = 1 + r.random_range(0..5usize);
            wanted.push_back(Want::Agents(agents));
            stream.push(&tiny_scene(&mut r, agents), RunOptions::default())
        };
        if let Some(got) = out {
            check(returned, got, wanted.pop_front().unwrap());
            returned += 1;
        }
    }
    for got in stream.finish() {
        check(returned, got, wanted.pop_front().unwrap());
        returned += 1;
    }
    assert_eq!(returned, frames, "one result per frame");
    assert_eq!(engine.in_flight(), 0);
    assert_flat("stream soak", frames, &ctx, baseline, rss0);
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

#[test]
fn stream_soak_short() {
    stream_soak(200);
}

#[test]
#[ignore = "long: cargo test --release --test soak -- --ignored"]
fn stream_soak_long() {
    stream_soak(10_000);
}
