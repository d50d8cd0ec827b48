//! Frames as a stream (`Engine::submit` / `receive`, `Engine::stream`): the same results as
//! `Engine::run` frame by frame, in order, with at most `stream_depth` frames in flight; a
//! failed frame is reported for itself and the stream goes on.

mod common;

use std::sync::Arc;
use std::time::Duration;

use cobevmoe::model::Weights;
use cobevmoe::scene::GroundTruth;
use cobevmoe::{Engine, Error, Frame, GpuContext, Placement, RunOptions, Scene};
use common::{repo, rng};
use rand::Rng;

fn engine(model: &str) -> Engine {
    engine_on(common::ctx(), model)
}

fn engine_on(ctx: Arc<GpuContext>, model: &str) -> Engine {
    Engine::new(
        ctx,
        &Weights::open(repo(&format!("tests/golden/{model}"))).unwrap(),
    )
    .unwrap()
}

/// A scene of the tiny model (32 channels, 16 x 16), `agents` in range but for a fifth one
/// far away (dropped), with random ground truth of `truth` cells when given.
fn scene(r: &mut rand::rngs::SmallRng, agents: usize, truth: Option<usize>) -> Scene {
    let mut s = common::tiny_scene(r, agents);
    if let Some(size) = truth {
        let classes = |r: &mut rand::rngs::SmallRng, k: u8| GroundTruth {
            size: [size, size],
            classes: (0..size * size).map(|_| r.random_range(0..k)).collect(),
        };
        s.gt_dynamic = Some(classes(r, 2));
        s.gt_static = Some(classes(r, 3));
    }
    s
}

/// Everything a frame returns but its GPU timings, as text: f32s print as the shortest text
/// that reads back to the same bits, so equal text is equal bits.
fn contents(frame: &Frame) -> String {
    let mut f = frame.clone();
    f.stage_ms.clear();
    format!("{f:?}")
}

fn options(i: usize) -> RunOptions {
    RunOptions {
        dump: i % 3 == 1,
        diagnostics: i % 4 == 2,
        probabilities: i.is_multiple_of(2),
    }
}

/// Frames of `run`, then the same scenes streamed at `depth` on the same engine.
fn stream_matches_run(depth: usize) {
    let mut engine = engine("tiny.safetensors");
    let size = engine.config().output_size().unwrap();
    let mut r = rng(7100 + depth as u64);
    let scenes: Vec<Scene> = (0..10)
        .map(|i| {
            scene(
                &mut r,
                [3, 1, 5, 2, 4, 1, 3, 5, 2, 3][i],
                (i % 2 == 0).then_some(size),
            )
        })
        .collect();
    let want: Vec<String> = scenes
        .iter()
        .enumerate()
        .map(|(i, s)| contents(&engine.run(s, options(i)).unwrap()))
        .collect();
    engine.set_stream_depth(depth).unwrap();
    let mut got = Vec::new();
    let mut stream = engine.stream().unwrap();
    for (i, s) in scenes.iter().enumerate() {
        let out = stream.push(s, options(i));
        // The first result comes with the depth-th push, then one per push.
        assert_eq!(out.is_some(), i + 1 >= depth, "push {i} at depth {depth}");
        got.extend(out);
    }
    got.extend(stream.finish());
    assert_eq!(got.len(), scenes.len());
    for (i, (g, w)) in got.into_iter().zip(&want).enumerate() {
        let g = g.unwrap_or_else(|e| panic!("frame {i}: {e}"));
        assert!(
            g.iou.is_some() == (i % 2 == 0),
            "frame {i}: IoU of its own truth"
        );
        assert_eq!(
            &contents(&g),
            w,
            "frame {i} at depth {depth} differs from run"
        );
    }
    assert_eq!(engine.in_flight(), 0);
}

#[test]
fn a_stream_gives_runs_results_in_order() {
    stream_matches_run(2);
}

#[test]
fn a_deeper_stream_gives_runs_results_in_order() {
    stream_matches_run(3);
}

#[test]
fn a_stream_of_camera_scenes_gives_runs_results() {
    let mut engine = Engine::new(common::ctx(), &common::tiny_camera_weights()).unwrap();
    let scenes: Vec<Scene> = [1, 3, 2]
        .iter()
        .map(|n| Scene::open(common::golden(&format!("tiny_camera_agents_{n}.scene.bin"))).unwrap())
        .collect();
    let want: Vec<String> = scenes
        .iter()
        .map(|s| {
            contents(
                &engine
                    .run(
                        s,
                        RunOptions {
                            dump: true,
                            ..Default::default()
                        },
                    )
                    .unwrap(),
            )
        })
        .collect();
    let mut got = Vec::new();
    let mut stream = engine.stream().unwrap();
    for s in &scenes {
        got.extend(stream.push(
            s,
            RunOptions {
                dump: true,
                ..Default::default()
            },
        ));
    }
    got.extend(stream.finish());
    for (i, (g, w)) in got.into_iter().zip(&want).enumerate() {
        assert_eq!(
            &contents(&g.unwrap()),
            w,
            "camera frame {i} differs from run"
        );
    }
}

#[test]
fn at_most_depth_frames_are_in_flight_and_they_come_back_in_order() {
    let mut engine = engine("tiny.safetensors");
    let mut r = rng(7200);
    let scenes: Vec<Scene> = (1..=3).map(|n| scene(&mut r, n, None)).collect();
    let want: Vec<String> = scenes
        .iter()
        .map(|s| contents(&engine.run(s, RunOptions::default()).unwrap()))
        .collect();
    assert_eq!(engine.stream_depth(), cobevmoe::STREAM_DEPTH);
    let a = engine.submit(&scenes[0], RunOptions::default()).unwrap();
    let b = engine.submit(&scenes[1], RunOptions::default()).unwrap();
    assert_eq!(engine.in_flight(), 2);
    let refused = engine
        .submit(&scenes[2], RunOptions::default())
        .unwrap_err();
    assert!(
        matches!(&refused, Error::Stream(m) if m.contains("2 frames are in flight") && m.contains("receive frame")),
        "{refused}"
    );
    // Whole-frame calls wait for the queue and share the first slot: refused meanwhile.
    for e in [
        engine.run(&scenes[2], RunOptions::default()).unwrap_err(),
        engine.set_stream_depth(3).unwrap_err(),
        engine.stream().err().unwrap(),
    ] {
        assert!(
            matches!(&e, Error::Stream(m) if m.contains("in flight")),
            "{e}"
        );
    }
    let early = engine.receive(b).unwrap_err();
    assert!(
        matches!(&early, Error::Stream(m) if m.contains("submission order")),
        "{early}"
    );
    assert_eq!(
        engine.in_flight(),
        2,
        "a ticket out of turn changes nothing"
    );
    assert_eq!(contents(&engine.receive(a).unwrap()), want[0]);
    let c = engine.submit(&scenes[2], RunOptions::default()).unwrap();
    assert_eq!(contents(&engine.receive(b).unwrap()), want[1]);
    let twice = engine.receive(a).unwrap_err();
    assert!(
        matches!(&twice, Error::Stream(m) if m.contains("already received")),
        "{twice}"
    );
    let mut other = self::engine("tiny.safetensors");
    let foreign = other.receive(c).unwrap_err();
    assert!(
        matches!(&foreign, Error::Stream(m) if m.contains("another engine")),
        "{foreign}"
    );
    assert_eq!(contents(&engine.receive(c).unwrap()), want[2]);
    assert_eq!([a.seq() + 1, b.seq() + 1], [b.seq(), c.seq()]);
    for depth in [0, cobevmoe::MAX_STREAM_DEPTH + 1] {
        let e = engine.set_stream_depth(depth).unwrap_err();
        assert!(
            matches!(&e, Error::Stream(m) if m.contains("stream depth")),
            "{e}"
        );
    }
    assert_eq!(
        contents(&engine.run(&scenes[1], RunOptions::default()).unwrap()),
        want[1]
    );
}

#[test]
fn a_bad_frame_in_the_middle_fails_alone() {
    let mut engine = engine("tiny.safetensors");
    let mut r = rng(7300);
    let mut scenes: Vec<Scene> = (0..7).map(|i| scene(&mut r, 1 + i % 4, None)).collect();
    // Scenes that `run` refuses: a non-finite feature; a collaborator's non-finite pose.
    scenes[2].features[5] = f32::NAN;
    if let Placement::Poses(p) = &mut scenes[5].placement {
        p[1][4] = f64::INFINITY;
    }
    let want: Vec<Result<String, String>> = scenes
        .iter()
        .map(|s| {
            engine
                .run(s, RunOptions::default())
                .map(|f| contents(&f))
                .map_err(|e| e.to_string())
        })
        .collect();
    assert!(
        want[2].is_err() && want[5].is_err(),
        "{:?}",
        [&want[2], &want[5]]
    );
    assert_eq!(want.iter().filter(|w| w.is_err()).count(), 2);
    let mut got = Vec::new();
    let mut stream = engine.stream().unwrap();
    for s in &scenes {
        got.extend(stream.push(s, RunOptions::default()));
    }
    got.extend(stream.finish());
    let got: Vec<Result<String, String>> = got
        .into_iter()
        .map(|g| g.map(|f| contents(&f)).map_err(|e| e.to_string()))
        .collect();
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        match (g, w) {
            (Ok(g), Ok(w)) => assert!(g == w, "frame {i} differs from run"),
            _ => assert_eq!(g, w, "frame {i}"),
        }
    }
}

#[test]
fn a_frame_past_the_wait_limit_fails_alone() {
    // A context of its own: the wait limit is the context's, and other tests run beside this.
    let ctx = Arc::new(
        GpuContext::with_options(cobevmoe::gpu::ContextOptions {
            tuning: Some(cobevmoe::gpu::TuningOptions::rule()),
            ..Default::default()
        })
        .unwrap(),
    );
    let mut engine = engine_on(ctx.clone(), "tiny.safetensors");
    let mut r = rng(7400);
    let scenes: Vec<Scene> = (0..8).map(|i| scene(&mut r, 1 + i % 5, None)).collect();
    let want: Vec<String> = scenes
        .iter()
        .map(|s| contents(&engine.run(s, RunOptions::default()).unwrap()))
        .collect();
    engine.set_stream_depth(cobevmoe::MAX_STREAM_DEPTH).unwrap();
    let tickets: Vec<_> = scenes
        .iter()
        .map(|s| engine.submit(s, RunOptions::default()).unwrap())
        .collect();
    // The last frames of a full queue cannot be done a nanosecond after their submission.
    ctx.set_wait_limit(Some(Duration::from_nanos(1)));
    let results: Vec<_> = tickets.into_iter().map(|t| engine.receive(t)).collect();
    ctx.set_wait_limit(None);
    let mut late = 0;
    for (i, res) in results.into_iter().enumerate() {
        match res {
            Ok(f) => assert_eq!(contents(&f), want[i], "frame {i}"),
            Err(Error::WaitLimit { .. }) => late += 1,
            Err(e) => panic!("frame {i}: {e}"),
        }
    }
    assert!(late > 0, "no frame met the wait limit");
    assert_eq!(engine.in_flight(), 0);
    // The stream goes on: every slot again, late frames' copies queued before them.
    let mut stream = engine.stream().unwrap();
    let mut got = Vec::new();
    for s in &scenes {
        got.extend(stream.push(s, RunOptions::default()));
    }
    got.extend(stream.finish());
    for (i, g) in got.into_iter().enumerate() {
        assert_eq!(
            contents(&g.unwrap()),
            want[i],
            "frame {i} after the late ones"
        );
    }
}

#[test]
fn dropping_a_stream_or_an_engine_with_frames_in_flight_is_fine() {
    let mut engine = engine("tiny.safetensors");
    let mut r = rng(7500);
    let scenes: Vec<Scene> = (0..3).map(|i| scene(&mut r, 2 + i, None)).collect();
    let want = contents(&engine.run(&scenes[2], RunOptions::default()).unwrap());
    {
        let mut stream = engine.stream().unwrap();
        assert!(stream.push(&scenes[0], RunOptions::default()).is_none());
        assert!(stream
            .push(&scenes[1], RunOptions::default())
            .unwrap()
            .is_ok());
        assert_eq!(stream.pending(), 1);
    }
    assert_eq!(
        engine.in_flight(),
        0,
        "the dropped stream's frame is dropped"
    );
    assert_eq!(
        contents(&engine.run(&scenes[2], RunOptions::default()).unwrap()),
        want
    );
    let _a = engine.submit(&scenes[0], RunOptions::default()).unwrap();
    let _b = engine.submit(&scenes[1], RunOptions::default()).unwrap();
    drop(engine);
    // The context is still usable after an engine went with frames in flight.
    let mut again = self::engine("tiny.safetensors");
    assert_eq!(
        contents(&again.run(&scenes[2], RunOptions::default()).unwrap()),
        want
    );
}
