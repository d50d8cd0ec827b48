//! The message one vehicle sends another (docs/message-format.md): its bytes, every malformed
//! case refused with its own error, the checks on receipt, and frames fused from messages on the
//! shipped model and its sample scene.

mod common;

use cobevmoe::message::{
    crc32, receive, Encoding, Expect, MapData, Message, MessageError, Refusal, HEADER_BYTES,
};
use cobevmoe::model::geometry::DropReason;
use cobevmoe::{Ego, EgoInput, Engine, MessageOptions, Outcome, Placement, RunOptions, Scene};

const SHAPE: [usize; 3] = [3, 4, 5];
const FP: u64 = 0x0123_4567_89ab_cdef;
const POSE: [f64; 6] = [120.0, -40.0, 1.7, 0.5, 20.0, -1.0];

fn small_map() -> Vec<f32> {
    let mut r = common::rng(11);
    let mut m = common::uniform(&mut r, SHAPE.iter().product(), 3.0);
    // A channel of zeros and a channel that never crosses zero: the quantiser's edge cases.
    m[..20].fill(0.0);
    for v in &mut m[20..40] {
        *v = v.abs() + 2.0;
    }
    m
}

fn message(encoding: Encoding) -> Message {
    Message::encode(7, 1_000_000, POSE, FP, SHAPE, &small_map(), encoding).unwrap()
}

/// `bytes` with the trailing CRC-32 written again: a fault behind a valid checksum.
fn resealed(mut bytes: Vec<u8>) -> Vec<u8> {
    let n = bytes.len() - 4;
    let crc = crc32(&bytes[..n]);
    bytes[n..].copy_from_slice(&crc.to_le_bytes());
    bytes
}

fn refused(bytes: &[u8]) -> MessageError {
    Message::from_bytes(bytes).expect_err("refused")
}

#[test]
fn every_encoding_round_trips_byte_exactly() {
    for e in Encoding::ALL {
        let m = message(e);
        let bytes = m.to_bytes().unwrap();
        assert_eq!(bytes.len(), e.message_bytes(SHAPE).unwrap(), "{e}");
        let back = Message::from_bytes(&bytes).unwrap();
        assert_eq!(back, m, "{e}");
        assert_eq!(
            back.to_bytes().unwrap(),
            bytes,
            "{e}: bytes after a round trip"
        );
        assert_eq!(back.encoding(), e);
    }
    // f32 carries the values' bits as they are, -0.0 and the smallest subnormal included.
    let mut map = small_map();
    map[0] = -0.0;
    map[1] = f32::from_bits(1);
    let m = Message::encode(1, 0, POSE, FP, SHAPE, &map, Encoding::F32).unwrap();
    let back = Message::from_bytes(&m.to_bytes().unwrap())
        .unwrap()
        .map_f32();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&back), bits(&map));
}

#[test]
fn the_header_is_little_endian_at_the_documented_offsets() {
    let b = message(Encoding::F16).to_bytes().unwrap();
    assert_eq!(&b[0..4], b"CBVM");
    assert_eq!(&b[4..6], &[1, 0], "version");
    assert_eq!(b[6], 1, "encoding f16");
    assert_eq!(b[7], 0, "reserved");
    assert_eq!(&b[8..12], &[7, 0, 0, 0], "agent id");
    assert_eq!(&b[12..24], &[3, 0, 0, 0, 4, 0, 0, 0, 5, 0, 0, 0], "C, H, W");
    assert_eq!(&b[24..32], &1_000_000i64.to_le_bytes(), "timestamp");
    assert_eq!(
        &b[32..40],
        &[0xef, 0xcd, 0xab, 0x89, 0x67, 0x45, 0x23, 0x01]
    );
    assert_eq!(&b[40..48], &120.0f64.to_le_bytes(), "x");
    assert_eq!(&b[80..88], &(-1.0f64).to_le_bytes(), "pitch");
    assert_eq!(
        &b[88..96],
        &120u64.to_le_bytes(),
        "map bytes: 60 f16 values"
    );
    // The first channel is zeros; the second's first value, in f16, little-endian.
    assert_eq!(&b[96..98], &[0, 0]);
    let v = small_map()[20];
    assert_eq!(
        &b[136..138],
        &half::f16::from_f32(v).to_bits().to_le_bytes()
    );
    let n = b.len() - 4;
    assert_eq!(&b[n..], &crc32(&b[..n]).to_le_bytes(), "CRC-32 trailer");
}

#[test]
fn int8_is_the_documented_rule_rounding_half_to_even() {
    // Range [-128, 127] gives scale 1 and zero point 0: q is x rounded, ties to even.
    let mut ch = vec![-128.0, 127.0, 0.5, 1.5, 2.5, -0.5, -2.5, 3.4, 0.0, 0.0];
    // Second channel, [0, 5.1]: lo widens to 0, s = 0.02, z = rint(-128 - 0) = -128.
    ch.extend([0.0, 5.1, 0.01, 0.03, 2.55, 1.0, 0.0, 0.0, 0.0, 0.0]);
    let m = Message::encode(1, 0, POSE, FP, [2, 2, 5], &ch, Encoding::Int8).unwrap();
    let MapData::Int8 {
        scale,
        zero_point,
        values,
    } = &m.map
    else {
        unreachable!()
    };
    assert_eq!(scale[0], 1.0);
    assert_eq!(zero_point, &[0, -128]);
    assert_eq!(
        &values[..10],
        &[-128, 127, 0, 2, 2, 0, -2, 3, 0, 0],
        "channel 0"
    );
    assert_eq!(scale[1], 5.1f32 / 255.0);
    let s = scale[1];
    let want: Vec<i8> = ch[10..]
        .iter()
        .map(|&x| ((x / s).round_ties_even() as i32 - 128) as i8)
        .collect();
    assert_eq!(&values[10..], &want[..], "channel 1");
    assert_eq!(values[10], -128, "0 is exact: q = z");
    // Decoding: (q - z) * s; zeros come back as zeros, every value within half a step.
    let back = m.map_f32();
    for (i, (&x, &y)) in ch.iter().zip(&back).enumerate() {
        let step = scale[i / 10];
        assert!((x - y).abs() <= step / 2.0 + 1e-6, "{i}: {x} -> {y}");
        if x == 0.0 {
            assert_eq!(y, 0.0, "{i}");
        }
    }
    // An all-zero channel: scale 1, zero point 0, all zero.
    let z = Message::encode(1, 0, POSE, FP, [1, 2, 2], &[0.0; 4], Encoding::Int8).unwrap();
    assert_eq!(
        z.map,
        MapData::Int8 {
            scale: vec![1.0],
            zero_point: vec![0],
            values: vec![0; 4]
        }
    );
}

#[test]
fn a_truncated_message_is_refused_at_every_length() {
    for e in Encoding::ALL {
        let b = message(e).to_bytes().unwrap();
        for n in 0..b.len() {
            match refused(&b[..n]) {
                MessageError::Truncated { have, need, .. } => {
                    assert_eq!(have, n);
                    assert!(need > n);
                }
                other => panic!("{e}, {n} bytes: {other}"),
            }
        }
        let mut long = b.clone();
        long.push(0);
        assert!(matches!(
            refused(&long),
            MessageError::TrailingBytes { extra: 1, .. }
        ));
    }
}

#[test]
fn each_malformed_header_is_refused_with_its_own_error() {
    let good = message(Encoding::Int8).to_bytes().unwrap();
    let patched = |at: usize, with: &[u8]| {
        let mut b = good.clone();
        b[at..at + with.len()].copy_from_slice(with);
        resealed(b)
    };
    assert_eq!(
        refused(&patched(0, b"CBVX")),
        MessageError::Magic { found: *b"CBVX" }
    );
    assert_eq!(
        refused(&patched(4, &2u16.to_le_bytes())),
        MessageError::Version { found: 2 }
    );
    // A version this reader does not know is named as such, however short the rest.
    assert_eq!(
        refused(&patched(4, &[0, 1])[..8]),
        MessageError::Version { found: 256 }
    );
    assert_eq!(
        refused(&patched(6, &[9])),
        MessageError::Encoding { code: 9 }
    );
    let text = |e: MessageError| e.to_string();
    assert!(text(refused(&patched(7, &[1]))).contains("reserved byte 7 is 1"));
    assert!(text(refused(&patched(12, &[0, 0, 0, 0]))).contains("at least 1"));
    assert!(text(refused(&patched(88, &7u64.to_le_bytes()))).contains("says 7 map bytes"));
    // Another C with the payload size unchanged: the size no longer matches the shape.
    assert!(matches!(
        refused(&patched(12, &[4, 0, 0, 0])),
        MessageError::Header(_)
    ));
    let huge = patched(12, &u32::MAX.to_le_bytes());
    assert!(
        text(refused(&huge)).contains("beyond the"),
        "{}",
        text(refused(&huge))
    );
    // One flipped bit anywhere: the checksum.
    for at in [9, 50, HEADER_BYTES + 3, good.len() - 10] {
        let mut b = good.clone();
        b[at] ^= 0x10;
        assert!(
            matches!(refused(&b), MessageError::Checksum { .. }),
            "bit flipped at {at}: {}",
            refused(&b)
        );
    }
}

#[test]
fn non_finite_values_poses_and_scales_are_refused() {
    let f32b = message(Encoding::F32).to_bytes().unwrap();
    let put = |b: &[u8], at: usize, v: &[u8]| {
        let mut b = b.to_vec();
        b[at..at + v.len()].copy_from_slice(v);
        resealed(b)
    };
    // Channel 1, cell 2 of a [3, 4, 5] map is value 22.
    let at = HEADER_BYTES + 22 * 4;
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        assert_eq!(
            refused(&put(&f32b, at, &bad.to_le_bytes())),
            MessageError::NonFinite {
                channel: 1,
                cell: 2
            }
        );
    }
    assert!(matches!(
        refused(&put(&f32b, at, &2e6f32.to_le_bytes())),
        MessageError::Magnitude { channel: 1, .. }
    ));
    let f16b = message(Encoding::F16).to_bytes().unwrap();
    for bits in [0x7c00u16, 0xfc00, 0x7e00] {
        assert_eq!(
            refused(&put(&f16b, HEADER_BYTES + 59 * 2, &bits.to_le_bytes())),
            MessageError::NonFinite {
                channel: 2,
                cell: 19
            }
        );
    }
    // Poses: x NaN, yaw infinite, y beyond 10^6 m.
    for (k, v) in [(0, f64::NAN), (4, f64::INFINITY), (1, 2e6)] {
        let e = refused(&put(&f32b, 40 + 8 * k, &v.to_le_bytes()));
        assert!(matches!(e, MessageError::Pose(_)), "{e}");
    }
    let int8 = message(Encoding::Int8).to_bytes().unwrap();
    // Scales of channel 2: NaN, infinite, zero, negative; one so large its bytes decode past 10^6.
    for v in [f32::NAN, f32::INFINITY, 0.0, -0.5] {
        let e = refused(&put(&int8, HEADER_BYTES + 8, &v.to_le_bytes()));
        assert!(
            matches!(e, MessageError::Scale { channel: 2, .. }),
            "{v}: {e}"
        );
    }
    let e = refused(&put(&int8, HEADER_BYTES + 8, &1e5f32.to_le_bytes()));
    assert!(
        matches!(e, MessageError::ScaleRange { channel: 2, .. }),
        "{e}"
    );
}

#[test]
fn a_map_that_cannot_travel_is_refused_on_the_sending_side() {
    let mut map = small_map();
    let send = |m: &[f32], e| Message::encode(1, 0, POSE, FP, SHAPE, m, e);
    assert!(matches!(
        send(&map[1..], Encoding::F32),
        Err(MessageError::Unencodable(_))
    ));
    map[5] = 70000.0;
    let e = send(&map, Encoding::F16).unwrap_err().to_string();
    assert!(e.contains("beyond f16's range"), "{e}");
    assert!(send(&map, Encoding::F32).is_ok() && send(&map, Encoding::Int8).is_ok());
    map[5] = f32::NAN;
    for enc in Encoding::ALL {
        assert!(matches!(send(&map, enc), Err(MessageError::Unencodable(_))));
    }
    let e = Message::encode(1, 0, [f64::NAN; 6], FP, SHAPE, &small_map(), Encoding::F32);
    assert!(matches!(e, Err(MessageError::Pose(_))));
}

fn expect() -> Expect {
    Expect {
        fingerprint: FP,
        shape: SHAPE,
        ego_id: 1,
        ego_time_us: 1_000_000,
        max_age_us: 100_000,
    }
}

fn sent(id: u32, time: i64, fp: u64, shape: [usize; 3]) -> Vec<u8> {
    let map = vec![0.25; shape.iter().product()];
    Message::encode(id, time, POSE, fp, shape, &map, Encoding::F16)
        .unwrap()
        .to_bytes()
        .unwrap()
}

#[test]
fn receipt_refuses_another_model_shape_age_and_duplicate_ids_each_by_name() {
    let t = 1_000_000;
    let msgs = [
        sent(2, t, FP, SHAPE),                // 0 good
        sent(3, t, FP ^ 1, SHAPE),            // 1 another model
        sent(4, t, FP, [2, 4, 5]),            // 2 fewer channels
        sent(5, t - 100_001, FP, SHAPE),      // 3 stale by 1 us
        sent(6, t - 100_000, FP, SHAPE),      // 4 exactly at the limit: kept
        sent(7, t + 100_001, FP, SHAPE),      // 5 ahead of the ego's clock
        sent(2, t, FP, SHAPE),                // 6 id 2 again
        sent(1, t, FP, SHAPE),                // 7 the ego's own id
        sent(8, t, FP, SHAPE)[..50].to_vec(), // 8 truncated
        sent(3, t, FP, SHAPE),                // 9 id 3: its first message was refused
    ];
    let views: Vec<&[u8]> = msgs.iter().map(|b| &b[..]).collect();
    let got = receive(&views, &expect());
    let r: Vec<Result<u32, Refusal>> = got
        .iter()
        .map(|g| g.result.clone().map(|m| m.agent_id))
        .collect();
    assert_eq!(r[0], Ok(2));
    assert_eq!(
        r[1],
        Err(Refusal::Fingerprint {
            got: FP ^ 1,
            want: FP
        })
    );
    assert_eq!(
        r[2],
        Err(Refusal::Shape {
            got: [2, 4, 5],
            want: SHAPE
        })
    );
    assert_eq!(
        r[3],
        Err(Refusal::Stale {
            age_us: 100_001,
            limit_us: 100_000
        })
    );
    assert_eq!(r[4], Ok(6));
    assert_eq!(
        r[5],
        Err(Refusal::Future {
            ahead_us: 100_001,
            limit_us: 100_000
        })
    );
    assert_eq!(
        r[6],
        Err(Refusal::DuplicateAgent {
            id: 2,
            ego: false,
            first: 0
        })
    );
    assert_eq!(
        r[7],
        Err(Refusal::DuplicateAgent {
            id: 1,
            ego: true,
            first: 0
        })
    );
    assert!(matches!(
        r[8],
        Err(Refusal::Malformed(MessageError::Truncated { .. }))
    ));
    assert_eq!(r[9], Ok(3));
    assert_eq!(got[8].agent_id, None);
    assert_eq!(got[1].agent_id, Some(3));
    // Every reason reads as what it is.
    let text: Vec<String> = r
        .iter()
        .filter_map(|x| x.clone().err())
        .map(|e| e.to_string())
        .collect();
    for (t, want) in text.iter().zip([
        "another model",
        "the model takes",
        "stale: 100.001 ms",
        "from the future",
        "message 0 of this frame",
        "the ego's own id",
        "truncated",
    ]) {
        assert!(t.contains(want), "{t:?} lacks {want:?}");
    }
    // A later limit keeps the stale one; extreme clocks do not overflow.
    let mut wide = expect();
    wide.max_age_us = 200_000;
    assert!(receive(&views[3..4], &wide)[0].result.is_ok());
    let far = sent(9, i64::MIN, FP, SHAPE);
    let mut late = expect();
    late.ego_time_us = i64::MAX;
    assert!(matches!(
        receive(&[&far[..]], &late)[0].result,
        Err(Refusal::Stale {
            age_us: i64::MAX,
            ..
        })
    ));
}

// The shipped model and sample: three cars' maps from the default model's encoder.

fn world() -> (Engine, Scene) {
    let engine = Engine::load(common::ctx(), cobevmoe::DEFAULT_MODEL).unwrap();
    let scene = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    (engine, scene)
}

fn poses(scene: &Scene) -> Vec<[f64; 6]> {
    match &scene.placement {
        Placement::Poses(p) => p.clone(),
        _ => panic!("the sample places its cars by poses"),
    }
}

const T: i64 = 5_000_000;

/// The sample's collaborators (agents 1.. as ids 11, 12, ...) as messages' bytes.
fn collaborators(engine: &Engine, scene: &Scene, e: Encoding) -> Vec<Vec<u8>> {
    let per: usize = engine.map_shape().iter().product();
    let p = poses(scene);
    (1..scene.agents())
        .map(|i| {
            let map = &scene.features[i * per..(i + 1) * per];
            engine
                .message(10 + i as u32, p[i], T - 20_000, map, e)
                .unwrap()
                .to_bytes()
                .unwrap()
        })
        .collect()
}

fn ego<'a>(engine: &Engine, scene: &'a Scene) -> Ego<'a> {
    let per: usize = engine.map_shape().iter().product();
    Ego {
        agent_id: 10,
        pose: poses(scene)[0],
        time_us: T,
        input: EgoInput::Map(&scene.features[..per]),
    }
}

fn views(v: &[Vec<u8>]) -> Vec<&[u8]> {
    v.iter().map(|b| &b[..]).collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn f32_messages_give_the_scenes_frame_and_bad_messages_change_nothing() {
    let (mut engine, scene) = world();
    let want = engine.run(&scene, RunOptions::default()).unwrap();
    let good = collaborators(&engine, &scene, Encoding::F32);
    let (frame, receipts) = engine
        .run_with_messages(
            &ego(&engine, &scene),
            &views(&good),
            MessageOptions::default(),
        )
        .unwrap();
    assert_eq!(
        bits(&frame.fused),
        bits(&want.fused),
        "the same frame as the scene's"
    );
    assert_eq!(frame.kept, [0, 1, 2]);
    let slots: Vec<Outcome> = receipts.iter().map(|r| r.outcome.clone()).collect();
    assert_eq!(
        slots,
        [Outcome::Fused { slot: 1 }, Outcome::Fused { slot: 2 }]
    );

    // Every kind of bad message, around and between the good ones.
    let e = ego(&engine, &scene);
    let p = poses(&scene)[1];
    let per: usize = engine.map_shape().iter().product();
    let map = &scene.features[per..2 * per];
    let from = |id: u32, time: i64| engine.message(id, p, time, map, Encoding::F16).unwrap();
    let mut wrong_model = from(30, T);
    wrong_model.fingerprint ^= 1;
    let small: Vec<f32> = map[..per / 2].to_vec();
    let wrong_shape = cobevmoe::Message::encode(
        31,
        T,
        p,
        engine.fingerprint(),
        [64, 32, 32],
        &small,
        Encoding::F16,
    )
    .unwrap();
    let mut nan = from(32, T).to_bytes().unwrap();
    nan[HEADER_BYTES + 2 * 1000..HEADER_BYTES + 2 * 1000 + 2].copy_from_slice(&[0x00, 0x7e]);
    let nan = resealed(nan);
    let mut version = from(33, T).to_bytes().unwrap();
    version[4] = 9;
    let bad = [
        from(34, T).to_bytes().unwrap()[..4000].to_vec(), // truncated
        version,
        wrong_model.to_bytes().unwrap(),
        nan,
        from(35, T - 150_000).to_bytes().unwrap(), // stale
        wrong_shape.to_bytes().unwrap(),
        from(11, T).to_bytes().unwrap(), // agent 11 again (after the good one)
        from(10, T).to_bytes().unwrap(), // the ego's id
    ];
    let mut all = vec![bad[0].clone(), good[0].clone()];
    all.extend(bad[1..4].iter().cloned());
    all.push(good[1].clone());
    all.extend(bad[4..].iter().cloned());
    let (frame2, receipts) = engine
        .run_with_messages(&e, &views(&all), MessageOptions::default())
        .unwrap();
    assert_eq!(
        bits(&frame2.fused),
        bits(&frame.fused),
        "bad messages changed the frame"
    );
    assert_eq!(frame2.kept, frame.kept);
    let reasons: Vec<String> = receipts.iter().map(|r| r.outcome.to_string()).collect();
    let want_reasons = [
        "truncated",
        "fused in slot 1",
        "format version 9",
        "another model",
        "non-finite value at channel 0, cell 1000",
        "fused in slot 2",
        "stale: 150.000 ms",
        "the model takes [128, 32, 32]",
        "message 1 of this frame carries it already",
        "the ego's own id",
    ];
    assert_eq!(reasons.len(), want_reasons.len());
    for (got, want) in reasons.iter().zip(want_reasons) {
        assert!(got.contains(want), "{got:?} lacks {want:?}");
    }
}

#[test]
fn a_far_message_is_dropped_by_the_selection_and_a_bad_ego_fails_the_frame() {
    let (mut engine, scene) = world();
    let mut far_pose = poses(&scene)[0];
    far_pose[0] += 95.0;
    let per: usize = engine.map_shape().iter().product();
    let far = engine
        .message(
            40,
            far_pose,
            T,
            &scene.features[per..2 * per],
            Encoding::Int8,
        )
        .unwrap()
        .to_bytes()
        .unwrap();
    let e = ego(&engine, &scene);
    let (frame, receipts) = engine
        .run_with_messages(&e, &[&far[..]], MessageOptions::default())
        .unwrap();
    assert_eq!(frame.kept, [0]);
    assert!(matches!(
        receipts[0].outcome,
        Outcome::Dropped(DropReason::OutOfRange { .. })
    ));
    assert_eq!(receipts[0].agent_id, Some(40));
    let mut bad = e;
    bad.input = EgoInput::Map(&scene.features[..per - 1]);
    let err = engine
        .run_with_messages(&bad, &[&far[..]], MessageOptions::default())
        .unwrap_err();
    assert!(err.to_string().contains("the ego's map holds"), "{err}");
    let opts = MessageOptions {
        max_age_us: -1,
        ..Default::default()
    };
    assert!(engine.run_with_messages(&e, &[], opts).is_err());
}

#[test]
fn f16_messages_fuse_within_1e3_of_f32_and_int8_is_reported() {
    let (mut engine, mut scene) = world();
    // IoU wants the frame's scene to hold the truth: run the received scene with it.
    let truth = (scene.gt_dynamic.take(), scene.gt_static.take());
    let mut frames = Vec::new();
    for enc in Encoding::ALL {
        let msgs = collaborators(&engine, &scene, enc);
        let e = ego(&engine, &scene);
        let (mut received, receipts) = engine
            .receive_messages(&e, &views(&msgs), cobevmoe::message::DEFAULT_MAX_AGE_US)
            .unwrap();
        assert!(receipts
            .iter()
            .all(|r| matches!(r.outcome, Outcome::Accepted { .. })));
        received.gt_dynamic = truth.0.clone();
        received.gt_static = truth.1.clone();
        let frame = engine.run(&received, RunOptions::default()).unwrap();
        eprintln!(
            "{enc}: {} bytes a message, IoU {:?}",
            msgs[0].len(),
            frame.iou.unwrap()
        );
        frames.push(frame);
    }
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let f16 = diff(&frames[1].fused, &frames[0].fused);
    let int8 = diff(&frames[2].fused, &frames[0].fused);
    let scale = frames[0].fused.iter().fold(0.0f32, |a, x| a.max(x.abs()));
    let f = &frames[0].fused;
    let rms = (f.iter().map(|x| x * x).sum::<f32>() / f.len() as f32).sqrt();
    let mean =
        |a: &[f32]| a.iter().zip(f).map(|(x, y)| (x - y).abs()).sum::<f32>() / f.len() as f32;
    let over = frames[1]
        .fused
        .iter()
        .zip(f)
        .filter(|(x, y)| (*x - *y).abs() > 1e-3)
        .count();
    eprintln!("fused map, max |x - f32|: f16 {f16:.3e}, int8 {int8:.3e} (max |f32| {scale:.3}, rms {rms:.3}); mean: f16 {:.3e}, int8 {:.3e}; f16 cells beyond 1e-3: {over} of {}", mean(&frames[1].fused), mean(&frames[2].fused), f.len());
    // Issue 24 asks for 1e-3 on the fused map, measured as every fused-map golden is: the
    // largest difference over the map's largest value (`assert_relative`). f16 gives about
    // 2e-4 here (largest absolute difference 1.7e-3 on values up to 8.3: IEEE half keeps 11
    // bits, so the sent maps' values, up to 6.2, round by up to 2e-3). Also held: the fused
    // map moves no more than f16 moves the maps sent. A wrong rounding or byte order breaks both.
    common::goldens::assert_relative("f16 messages: fused", &frames[1].fused, f, 1e-3);
    let per: usize = engine.map_shape().iter().product();
    let rounding = scene.features[per..]
        .iter()
        .map(|&x| (half::f16::from_f32(x).to_f32() - x).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "f16: fused map within {f16:.3e} absolute, the sent maps' own f16 rounding up to {rounding:.3e}"
    );
    assert!(
        f16 <= rounding,
        "f16 messages moved the fused map by {f16}, beyond f16's rounding of the sent maps ({rounding})"
    );
    // int8 is reported, not held to a tolerance: only that it is a frame of the same agents.
    assert!(int8.is_finite() && frames[2].kept == frames[0].kept);
}

#[test]
fn encode_messages_carry_what_the_encoder_makes() {
    let mut engine = Engine::load(common::ctx(), cobevmoe::DEFAULT_MODEL).unwrap();
    let cameras = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE).unwrap();
    let cams = cameras.cameras.as_ref().unwrap();
    let p = poses(&cameras);
    let ids: Vec<u32> = (0..p.len() as u32).map(|i| 100 + i).collect();
    let msgs = engine
        .encode_messages(cams, &ids, &p, T, Encoding::F32)
        .unwrap();
    let maps = engine.encode(cams).unwrap();
    let per: usize = engine.map_shape().iter().product();
    for (k, m) in msgs.iter().enumerate() {
        assert_eq!(m.agent_id, 100 + k as u32);
        assert_eq!(m.pose, p[k]);
        assert_eq!(m.fingerprint, engine.fingerprint());
        assert_eq!(bits(&m.map_f32()), bits(&maps[k * per..(k + 1) * per]));
    }
    assert!(engine
        .encode_messages(cams, &ids[..1], &p, T, Encoding::F32)
        .is_err());
    // The ego from its own cameras is the ego from its own encoded map, bit for bit.
    let others: Vec<Vec<u8>> = msgs[1..].iter().map(|m| m.to_bytes().unwrap()).collect();
    let own = cobevmoe::eval::first_agents(&cameras, 1).unwrap();
    let from = |input| Ego {
        agent_id: 100,
        pose: p[0],
        time_us: T,
        input,
    };
    let opts = MessageOptions::default();
    let own_cams = own.cameras.as_ref().unwrap();
    let (a, ra) = engine
        .run_with_messages(&from(EgoInput::Cameras(own_cams)), &views(&others), opts)
        .unwrap();
    let own_map = msgs[0].map_f32();
    let (b, _) = engine
        .run_with_messages(&from(EgoInput::Map(&own_map)), &views(&others), opts)
        .unwrap();
    assert_eq!(bits(&a.fused), bits(&b.fused));
    assert_eq!(a.kept, [0, 1, 2]);
    assert!(ra
        .iter()
        .all(|r| matches!(r.outcome, Outcome::Fused { .. })));
    // Another agent's cameras are not the ego's own.
    assert!(engine
        .run_with_messages(&from(EgoInput::Cameras(cams)), &[], opts)
        .is_err());
}
