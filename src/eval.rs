//! Evaluation over a folder of scenes, as OpenCOOD's camera evaluation scores it: per-class IoU
//! per frame (a class absent from the prediction or the truth scores 0), then the mean over
//! frames. Also the two ablations of the paper's tables: keeping only the first K agents, and
//! Gaussian noise on the collaborators' localisation (x, y in metres, yaw in degrees), seeded.
//!
//! A LiDAR model's folder is scored as OpenCOOD's detection evaluation does: each frame's
//! detections matched to its truth boxes (BEV IoU, greedy by score), then AP at 0.3, 0.5 and
//! 0.7 over all frames together (`crate::detection::ApAccumulator`).
//!
//! The noise is drawn per scene from a generator seeded by the run's seed and the scene's file
//! name, so a scene gets the same noise whatever else is in the folder; `tools/evaluate.py`
//! draws the same numbers (the generator is specified in [`NoiseRng`]).

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use crate::engine::Iou;
use crate::error::{Error, Result};
use crate::scene::{Placement, Scene};

/// What an evaluation changes in each scene before it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EvalOptions {
    /// Keep only the first K agents (1: the ego alone); None keeps every agent.
    pub agents: Option<usize>,
    /// Standard deviations of the collaborators' pose noise: metres (x and y), degrees (yaw).
    pub pose_noise: Option<(f64, f64)>,
    /// The noise's seed.
    pub seed: u64,
    /// Send the collaborators' maps through messages of this encoding (`through_messages`).
    pub message_encoding: Option<crate::message::Encoding>,
}

impl EvalOptions {
    /// The scene as evaluated: agents past K dropped, collaborators' poses perturbed. Returns
    /// the noise drawn per agent `(dx, dy, dyaw)` (the ego's is zero).
    pub fn apply(&self, scene: &Scene, name: &str) -> Result<(Scene, Vec<[f64; 3]>)> {
        let mut s = match self.agents {
            Some(k) => first_agents(scene, k)?,
            None => scene.clone(),
        };
        let n = s.agents();
        let mut noise = vec![[0.0; 3]; n];
        if let Some((metres, degrees)) = self.pose_noise {
            let mut rng = NoiseRng::for_scene(self.seed, name);
            for d in noise.iter_mut().skip(1) {
                *d = [
                    metres * rng.gaussian(),
                    metres * rng.gaussian(),
                    degrees * rng.gaussian(),
                ];
            }
            perturb(&mut s.placement, &noise);
        }
        Ok((s, noise))
    }
}

/// The scene with only its first `k` agents (the ego is agent 0; ground truth is the ego's and
/// stays).
pub fn first_agents(scene: &Scene, k: usize) -> Result<Scene> {
    if k == 0 {
        return Err(Error::Input("--agents must be at least 1 (the ego)".into()));
    }
    let n = scene.agents();
    if k >= n {
        return Ok(scene.clone());
    }
    let mut s = scene.clone();
    let per_agent = s.shape[1] * s.shape[2] * s.shape[3];
    s.features.truncate(k * per_agent);
    s.shape[0] = k;
    if let Some(c) = s.cameras.as_mut() {
        let [_, m, h, w] = c.shape;
        c.images.truncate(k * m * h * w * 3);
        c.intrinsics.truncate(k * m);
        c.extrinsics.truncate(k * m);
        c.shape[0] = k;
    }
    if let Some(p) = s.points.as_mut() {
        p.offsets.truncate(k + 1);
        p.points.truncate(p.offsets[k] * 4);
    }
    s.placement = match &s.placement {
        Placement::Poses(p) => Placement::Poses(p[..k].to_vec()),
        Placement::Transforms(t) => Placement::Transforms(t[..k].to_vec()),
    };
    Ok(s)
}

/// Adds `(dx, dy, dyaw)` to every agent's placement, as OpenCOOD's noise setting perturbs the
/// `lidar_pose`: to x, y and yaw of a pose; for a transform, the same motion in the ego frame
/// (a rotation of dyaw about the agent's own origin, then the shift).
fn perturb(placement: &mut Placement, noise: &[[f64; 3]]) {
    match placement {
        Placement::Poses(p) => {
            for (pose, d) in p.iter_mut().zip(noise) {
                pose[0] += d[0];
                pose[1] += d[1];
                pose[4] += d[2];
            }
        }
        Placement::Transforms(t) => {
            for (m, d) in t.iter_mut().zip(noise) {
                if *d == [0.0; 3] {
                    continue;
                }
                let (s, c) = d[2].to_radians().sin_cos();
                #[rustfmt::skip]
                let rz = Matrix4::new(
                    c, -s, 0.0, 0.0,
                    s, c, 0.0, 0.0,
                    0.0, 0.0, 1.0, 0.0,
                    0.0, 0.0, 0.0, 1.0,
                );
                let mut moved = *m * rz;
                moved[(0, 3)] += d[0];
                moved[(1, 3)] += d[1];
                *m = moved;
            }
        }
    }
}

/// The scene as the ego would fuse it from messages: each collaborator's map (a camera scene's
/// encoded first) sent as a message in `encoding` with this engine's fingerprint, its bytes
/// received (`Engine::receive_messages`) beside the ego's own map; the ground truth stays. What
/// `--eval --message-encoding` measures. A message refused on its way is an error: the figures
/// would not be the encoding's.
pub fn through_messages(
    engine: &mut crate::engine::Engine,
    scene: &Scene,
    encoding: crate::message::Encoding,
) -> Result<Scene> {
    let Placement::Poses(poses) = &scene.placement else {
        return Err(Error::Input(
            "messages carry poses, and this scene places its agents by transforms".into(),
        ));
    };
    let maps = match &scene.cameras {
        Some(c) => engine.encode(c)?,
        None if scene.points.is_some() => {
            return Err(Error::Input(
                "messages carry BEV maps of camera models; this scene gives LiDAR points".into(),
            ))
        }
        None => scene.features.clone(),
    };
    let per_map: usize = engine.map_shape().iter().product();
    let mut sent = Vec::new();
    for (i, (map, pose)) in maps.chunks_exact(per_map).zip(poses).enumerate().skip(1) {
        sent.push(
            engine
                .message(i as u32, *pose, 0, map, encoding)?
                .to_bytes()?,
        );
    }
    let views: Vec<&[u8]> = sent.iter().map(|b| &b[..]).collect();
    let ego = crate::engine::Ego {
        agent_id: 0,
        pose: poses[0],
        time_us: 0,
        input: crate::engine::EgoInput::Map(&maps[..per_map]),
    };
    let (mut out, receipts) =
        engine.receive_messages(&ego, &views, crate::message::DEFAULT_MAX_AGE_US)?;
    if let Some((i, r)) = receipts
        .iter()
        .enumerate()
        .find(|(_, r)| !matches!(r.outcome, crate::engine::Outcome::Accepted { .. }))
    {
        return Err(Error::Input(format!(
            "agent {}'s message was {}",
            i + 1,
            r.outcome
        )));
    }
    out.gt_dynamic = scene.gt_dynamic.clone();
    out.gt_static = scene.gt_static.clone();
    Ok(out)
}

/// The pose-noise generator, simple enough to write again in any language: splitmix64 seeded
/// with `seed ^ fnv1a64(name)`, uniform doubles from the top 53 bits, and Box-Muller pairs
/// (`sqrt(-2 ln(1 - u1)) * cos(2 pi u2)`, then the `sin` of the same pair).
pub struct NoiseRng {
    state: u64,
    spare: Option<f64>,
}

impl NoiseRng {
    pub fn new(seed: u64) -> Self {
        NoiseRng {
            state: seed,
            spare: None,
        }
    }

    pub fn for_scene(seed: u64, name: &str) -> Self {
        Self::new(seed ^ fnv1a64(name.as_bytes()))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal.
    pub fn gaussian(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * (1.0 - u1).ln()).sqrt();
        let a = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }
}

pub use crate::tensor_file::fnv1a64;

/// The scene files of a folder, sorted by name: `*.bin` (`x.scene.bin` as the tools write
/// them), not descending into sub-folders. An empty result is an error naming the folder.
pub fn scene_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let io = |e: std::io::Error| Error::Io {
        path: dir.display().to_string(),
        source: e,
    };
    if !dir.is_dir() {
        return Err(Error::Input(format!(
            "{} is not a folder (--eval takes a folder of scene files)",
            dir.display()
        )));
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let p = entry.map_err(io)?.path();
        if p.extension().is_some_and(|e| e == "bin") && !p.is_dir() {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::Input(format!(
            "{} holds no scene files (*.bin)",
            dir.display()
        )));
    }
    Ok(files)
}

/// One evaluated scene.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneScore {
    pub name: String,
    pub agents_used: usize,
    pub iou: Iou,
    /// A LiDAR frame's detections and the truth boxes it counts.
    pub boxes: Option<(crate::detection::Detections, Vec<crate::detection::Box7>)>,
    /// `(dx, dy, dyaw)` per scene agent, when pose noise was asked for.
    pub noise: Option<Vec<[f64; 3]>>,
}

/// A scene that could not be scored, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Skipped {
    pub name: String,
    pub reason: String,
}

/// The running totals of an evaluation.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub options: EvalOptions,
    pub scored: Vec<SceneScore>,
    pub skipped: Vec<Skipped>,
}

impl Evaluation {
    pub fn new(options: EvalOptions) -> Self {
        Evaluation {
            options,
            ..Default::default()
        }
    }

    /// Mean IoU over the scored frames that have the class's ground truth.
    pub fn mean(&self) -> Iou {
        let mean = |f: fn(&Iou) -> Option<f64>| {
            let v: Vec<f64> = self.scored.iter().filter_map(|s| f(&s.iou)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        Iou {
            vehicle: mean(|i| i.vehicle),
            road: mean(|i| i.road),
            lane: mean(|i| i.lane),
        }
    }

    /// AP at [`crate::detection::AP_THRESHOLDS`] over the scored LiDAR frames (None at a
    /// threshold without truth; all None when no frame has boxes).
    pub fn ap(&self) -> Option<Vec<Option<f64>>> {
        let mut acc = crate::detection::ApAccumulator::default();
        let mut any = false;
        for s in &self.scored {
            if let Some((det, truth)) = &s.boxes {
                acc.add(det, truth);
                any = true;
            }
        }
        any.then(|| (0..acc.thresholds().len()).map(|t| acc.ap(t)).collect())
    }

    /// The evaluation as JSON: options, means, every scene's IoU and noise, the skipped scenes
    /// with their reasons. No timings and a fixed key order, so two runs give the same bytes.
    pub fn to_json(&self) -> String {
        use serde_json::{json, Map, Value};
        let iou = |i: &Iou| {
            let mut m = Map::new();
            for (k, v) in [("lane", i.lane), ("road", i.road), ("vehicle", i.vehicle)] {
                m.insert(k.into(), v.map_or(Value::Null, |x| json!(x)));
            }
            Value::Object(m)
        };
        let scenes: Vec<Value> = self
            .scored
            .iter()
            .map(|s| {
                let mut m = Map::new();
                m.insert("agents".into(), json!(s.agents_used));
                m.insert("iou".into(), iou(&s.iou));
                m.insert("name".into(), json!(s.name));
                if let Some(n) = &s.noise {
                    m.insert("pose_noise".into(), json!(n));
                }
                if let Some((det, truth)) = &s.boxes {
                    m.insert("detections".into(), json!(det.boxes.len()));
                    m.insert("truth_boxes".into(), json!(truth.len()));
                }
                Value::Object(m)
            })
            .collect();
        let skipped: Vec<Value> = self
            .skipped
            .iter()
            .map(|s| json!({"name": s.name, "reason": s.reason}))
            .collect();
        let o = &self.options;
        let mut root = Map::new();
        root.insert("agents".into(), o.agents.map_or(Value::Null, |k| json!(k)));
        if let Some(ap) = self.ap() {
            let mut m = Map::new();
            for (t, v) in crate::detection::AP_THRESHOLDS.iter().zip(ap) {
                m.insert(format!("{t}"), v.map_or(Value::Null, |x| json!(x)));
            }
            root.insert("ap".into(), Value::Object(m));
        }
        root.insert("iou".into(), iou(&self.mean()));
        // Only when asked for: the figures of a plain run keep their bytes.
        if let Some(e) = o.message_encoding {
            root.insert("message_encoding".into(), json!(e.name()));
        }
        root.insert(
            "pose_noise".into(),
            o.pose_noise
                .map_or(Value::Null, |(m, d)| json!({"degrees": d, "metres": m})),
        );
        root.insert("scenes".into(), Value::Array(scenes));
        root.insert("scored".into(), json!(self.scored.len()));
        root.insert("seed".into(), json!(o.seed));
        root.insert("skipped".into(), Value::Array(skipped));
        let mut text = serde_json::to_string_pretty(&Value::Object(root)).expect("plain values");
        text.push('\n');
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_noise_generator_is_the_specified_one() {
        // splitmix64 from 0: the published first output.
        assert_eq!(NoiseRng::new(0).next_u64(), 0xe220_a839_7b1d_cdaf);
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        let mut r = NoiseRng::new(7);
        let v: Vec<f64> = (0..20000).map(|_| r.gaussian()).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn the_noise_is_what_tools_evaluate_py_draws() {
        // The same four numbers from the Python generator (tools/test_tools.py holds them too).
        let mut r = NoiseRng::for_scene(3, "a.scene.bin");
        let want = [
            0.22888514311469707,
            -0.29646552437685253,
            0.4740352040031889,
            -0.4560163215470704,
        ];
        for w in want {
            let g = r.gaussian();
            assert!((g - w).abs() < 1e-15, "{g} against {w}");
        }
    }

    #[test]
    fn noise_on_poses_and_on_transforms_moves_agents_alike() {
        let poses = vec![
            [1.0, 2.0, 1.9, 0.0, 10.0, 0.0],
            [11.0, -3.0, 1.9, 0.0, 40.0, 0.0],
        ];
        let noise = [[0.0; 3], [0.3, -0.2, 2.0]];
        let mut p = Placement::Poses(poses.clone());
        perturb(&mut p, &noise);
        let from_poses = match &p {
            Placement::Poses(p) => crate::pose::agent_to_ego(p),
            _ => unreachable!(),
        };
        // A transforms scene perturbed the same way lands where the perturbed poses do when
        // the ego's yaw is zero (the noise is in the world frame for poses, the ego's for
        // transforms; they agree when the two frames are aligned).
        let aligned = vec![
            [0.0, 0.0, 1.9, 0.0, 0.0, 0.0],
            [11.0, -3.0, 1.9, 0.0, 40.0, 0.0],
        ];
        let mut t = Placement::Transforms(crate::pose::agent_to_ego(&aligned));
        perturb(&mut t, &noise);
        let mut q = Placement::Poses(aligned);
        perturb(&mut q, &noise);
        let (Placement::Transforms(t), Placement::Poses(q)) = (t, q) else {
            unreachable!()
        };
        let q = crate::pose::agent_to_ego(&q);
        assert!((t[1] - q[1]).abs().max() < 1e-12);
        assert!((from_poses[0] - Matrix4::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn first_agents_keeps_the_ego_and_refuses_zero() {
        let s = Scene::new(
            vec![0.5; 3 * 2 * 4],
            [3, 2, 2, 2],
            Placement::Poses(vec![[0.0; 6], [5.0, 0.0, 0.0, 0.0, 0.0, 0.0], [9.0; 6]]),
        )
        .unwrap();
        let one = first_agents(&s, 1).unwrap();
        assert_eq!(one.shape, [1, 2, 2, 2]);
        assert_eq!(one.features.len(), 8);
        assert_eq!(one.placement, Placement::Poses(vec![[0.0; 6]]));
        assert_eq!(first_agents(&s, 9).unwrap().shape[0], 3);
        assert!(first_agents(&s, 0).is_err());
    }
}
