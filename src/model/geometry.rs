//! Poses, agent-to-ego transforms, agent selection and the STTF sampling maps
//! (docs/numerics.md sections 2 and 3), all in f64 on the host.

use nalgebra::{Matrix3, Matrix4};

use crate::error::Result;
use crate::model::ModelConfig;
pub use crate::ops::warp::SamplingMap;
pub use crate::pose::{
    agent_to_ego, pose_matrix, rigidity_error, tilt_degrees, MAX_METRES, MAX_TILT_DEGREES,
};
use crate::scene::Scene;

/// The host's part of a frame: which agent goes in which slot, and each slot's sampling maps
/// and cav flag. Validates the scene first.
#[derive(Clone, Debug, PartialEq)]
pub struct FramePlan {
    pub selection: Selection,
    pub feature_maps: Vec<SamplingMap>,
    pub roi_maps: Vec<SamplingMap>,
    pub cav: Vec<f32>,
}

pub fn plan_frame(config: &ModelConfig, scene: &Scene) -> Result<FramePlan> {
    scene.check()?;
    if let Some(lidar) = &config.lidar {
        return plan_lidar_frame(config, lidar, scene);
    }
    if let Some(points) = &scene.points {
        return Err(crate::error::Error::Scene(format!(
            "the scene gives LiDAR points ({} agents, {} points) but the model is a segmentation model without a LiDAR encoder (no encoder_m1.* tensors): give it a LiDAR model",
            points.agents(),
            points.points.len() / 4
        )));
    }
    if let Some(cameras) = &scene.cameras {
        if config.encoder.is_none() {
            let [_, m, ih, iw] = cameras.shape;
            return Err(crate::error::Error::Scene(format!(
                "the scene gives camera input ({m} images of {ih} x {iw} per agent) but the model has no camera encoder (no encoder.* / fax.* tensors): give it the agents' BEV maps as 'features', or use a model converted with its encoder"
            )));
        }
    } else {
        let [n, c, h, w] = scene.shape;
        let (mc, mh, mw) = (config.channels(), config.height(), config.width());
        if [c, h, w] != [mc, mh, mw] {
            return Err(crate::error::Error::Scene(format!(
                "features are [{n}, {c}, {h}, {w}], the model takes [N, {mc}, {mh}, {mw}]"
            )));
        }
    }
    let (l, h, w) = (config.slots(), config.height(), config.width());
    let cell = config.metres_per_cell();
    let transforms = scene.transforms();
    let selection = select_agents(&transforms, config.com_range(), l);
    let mut plan = FramePlan {
        feature_maps: Vec::with_capacity(l),
        roi_maps: Vec::with_capacity(l),
        cav: vec![0.0; l],
        selection,
    };
    for slot in 0..l {
        // Padded slots keep the identity: their zero maps stay zero, their mask is cav = 0.
        let kept = plan.selection.kept.get(slot);
        let t = kept.map_or(Matrix4::identity(), |&i| transforms[i]);
        plan.feature_maps.push(feature_sampling(&t, h, w, cell));
        plan.roi_maps.push(if config.use_roi_mask() {
            roi_sampling(&t, h, w, cell)
        } else {
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
        });
        plan.cav[slot] = kept.is_some() as u8 as f32;
    }
    Ok(plan)
}

/// A LiDAR model's frame (HEAL's CoBEVT): agents within the communication range by the x-y
/// distance of their poses in the world (of the transforms when the scene gives those), no
/// tilt test, HEAL's pairwise warp, the cav flags as the mask.
fn plan_lidar_frame(
    config: &ModelConfig,
    lidar: &crate::model::lidar_config::LidarConfig,
    scene: &Scene,
) -> Result<FramePlan> {
    if scene.points.is_none() {
        return Err(crate::error::Error::Scene(
            "the model is a LiDAR model (encoder_m1.*): give it a scene of 'points' and 'point_offsets'".into(),
        ));
    }
    let (l, h, w) = (config.slots(), config.height(), config.width());
    let transforms = scene.transforms();
    let distances: Vec<f64> = match &scene.placement {
        crate::scene::Placement::Poses(p) if !p.is_empty() => p
            .iter()
            .map(|q| (q[0] - p[0][0]).hypot(q[1] - p[0][1]))
            .collect(),
        _ => transforms
            .iter()
            .map(|t| t[(0, 3)].hypot(t[(1, 3)]))
            .collect(),
    };
    let selection = select_by(&distances, None, config.com_range(), l);
    let r = &lidar.lidar_range;
    let (height_m, width_m) = (r[4] - r[1], r[3] - r[0]);
    let mut plan = FramePlan {
        feature_maps: Vec::with_capacity(l),
        roi_maps: vec![[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]; l],
        cav: vec![0.0; l],
        selection,
    };
    for slot in 0..l {
        let kept = plan.selection.kept.get(slot);
        let t = kept.map_or(Matrix4::identity(), |&i| transforms[i]);
        plan.feature_maps
            .push(pairwise_sampling(&t, (h, w), (height_m, width_m)));
        plan.cav[slot] = kept.is_some() as u8 as f32;
    }
    Ok(plan)
}

/// HEAL's warp of one agent's map into the ego's (normalize_pairwise_tfm of T_{agent <- ego},
/// then affine_grid and grid_sample with align_corners=False) as a sampling map in pixel
/// units: destination (row, col) -> source (row, col), pixel centres at integers. `t` maps the
/// agent's frame to the ego's; the range is `metres` (height, width) over `cells`.
pub fn pairwise_sampling(
    t: &Matrix4<f64>,
    (h, w): (usize, usize),
    (height_m, width_m): (f64, f64),
) -> SamplingMap {
    let inv = t.try_inverse().unwrap_or_else(Matrix4::identity);
    // theta of normalize_pairwise_tfm (normalised coordinates)
    let t00 = inv[(0, 0)];
    let t01 = inv[(0, 1)] * height_m / width_m;
    let t02 = inv[(0, 3)] / (width_m / 2.0);
    let t10 = inv[(1, 0)] * width_m / height_m;
    let t11 = inv[(1, 1)];
    let t12 = inv[(1, 3)] / (height_m / 2.0);
    let (hf, wf) = (h as f64, w as f64);
    // x_n = (2 c + 1) / W - 1, source column ((x_s + 1) W - 1) / 2; rows likewise
    let (x0, y0) = (0.5 - wf / 2.0, 0.5 - hf / 2.0);
    let col = [
        t01 * wf / hf,
        t00,
        t00 * x0 + t01 * (wf / hf) * y0 + t02 * wf / 2.0 + (wf - 1.0) / 2.0,
    ];
    let row = [
        t11,
        t10 * hf / wf,
        t10 * (hf / wf) * x0 + t11 * y0 + t12 * hf / 2.0 + (hf - 1.0) / 2.0,
    ];
    [row, col]
}

/// Why an agent of the scene got no slot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DropReason {
    /// Farther than the model's communication range (x-y distance to the ego, metres).
    OutOfRange { distance: f64, range: f64 },
    /// Within range, but the slots were taken by nearer agents.
    TooManyAgents { distance: f64 },
    /// Its ground plane is tilted against the ego's by more than [`MAX_TILT_DEGREES`]: a BEV
    /// map seen that steeply has no meaningful footprint in the ego's (degrees).
    Tilted { degrees: f64 },
}

/// `value` with as many decimals (at least `min`, at most 9) as it takes to read as other than
/// `limit`: 70.0000004 m beyond a range of 70 m must not print as "70.000".
fn past(value: f64, limit: f64, min: usize) -> String {
    (min..=9)
        .map(|d| format!("{value:.d$}"))
        .find(|t| t.parse::<f64>().is_ok_and(|v| v != limit))
        .unwrap_or_else(|| format!("{value:e}"))
}

impl std::fmt::Display for DropReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DropReason::OutOfRange { distance, range } => write!(
                f,
                "{} m away, beyond the communication range of {range} m",
                past(*distance, *range, 3)
            ),
            DropReason::TooManyAgents { distance } => {
                write!(
                    f,
                    "{distance:.3} m away, all slots taken by nearer agents (or as near, earlier in the scene)"
                )
            }
            DropReason::Tilted { degrees } => write!(
                f,
                "tilted {} degrees against the ego's ground plane (at most {MAX_TILT_DEGREES} are warped in)",
                past(*degrees, MAX_TILT_DEGREES, 1)
            ),
        }
    }
}

/// Which agents fill the slots: the ego, then those within range and not tilted past
/// [`MAX_TILT_DEGREES`], the nearest when there are more than slots. Slots keep the scene's order.
#[derive(Clone, Debug, PartialEq)]
pub struct Selection {
    pub kept: Vec<usize>,
    pub dropped: Vec<(usize, DropReason)>,
}

pub fn select_agents(transforms: &[Matrix4<f64>], com_range: f64, slots: usize) -> Selection {
    let distances: Vec<f64> = transforms
        .iter()
        .map(|t| t[(0, 3)].hypot(t[(1, 3)]))
        .collect();
    let tilts: Vec<f64> = transforms.iter().map(tilt_degrees).collect();
    select_by(&distances, Some(&tilts), com_range, slots)
}

/// The selection from each agent's distance to the ego and, when given, its tilt.
fn select_by(distances: &[f64], tilts: Option<&[f64]>, com_range: f64, slots: usize) -> Selection {
    let mut order: Vec<usize> = (1..distances.len()).collect();
    // Nearest first; ties by scene order, so the choice never depends on sort stability.
    order.sort_by(|&a, &b| distances[a].total_cmp(&distances[b]).then(a.cmp(&b)));
    let mut kept = vec![0];
    let mut dropped = Vec::new();
    for i in order {
        let d = distances[i];
        let tilt = tilts.map_or(0.0, |t| t[i]);
        if tilt > MAX_TILT_DEGREES {
            dropped.push((i, DropReason::Tilted { degrees: tilt }));
        } else if d > com_range {
            dropped.push((
                i,
                DropReason::OutOfRange {
                    distance: d,
                    range: com_range,
                },
            ));
        } else if kept.len() < slots {
            kept.push(i);
        } else {
            dropped.push((i, DropReason::TooManyAgents { distance: d }));
        }
    }
    kept.sort_unstable();
    dropped.sort_by_key(|d| d.0);
    Selection { kept, dropped }
}

/// The STTF map A (source pixel (x, y) -> destination pixel) of a grid `height` x `width`:
/// rotation about (width/2, height/2), then the translation in cells.
pub fn sttf_affine(
    t: &Matrix4<f64>,
    height: usize,
    width: usize,
    metres_per_cell: f64,
) -> Matrix3<f64> {
    let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
    let (r00, r01, r10, r11) = (t[(0, 0)], t[(0, 1)], t[(1, 0)], t[(1, 1)]);
    let tx = t[(0, 3)] / metres_per_cell;
    let ty = t[(1, 3)] / metres_per_cell;
    Matrix3::new(
        r00,
        r01,
        cx - (r00 * cx + r01 * cy) + tx,
        r10,
        r11,
        cy - (r10 * cx + r11 * cy) + ty,
        0.0,
        0.0,
        1.0,
    )
}

/// The bilinear feature warp of CoBEVT, which works in a transposed and flipped frame: view the
/// map as (W, H), reverse the last axis, warp with A built for that frame, undo both. Folded
/// here into one map on the plain frame, so the kernel needs no transposes.
pub fn feature_sampling(
    t: &Matrix4<f64>,
    height: usize,
    width: usize,
    metres_per_cell: f64,
) -> SamplingMap {
    // In the transposed frame the grid is `width` rows by `height` columns.
    let a = sttf_affine(t, width, height, metres_per_cell);
    let inv = affine_inverse(&a);
    let h1 = height as f64 - 1.0;
    // Destination (r, s) is (u, v) = (h1 - r, s) there; the source (u', v') is (h1 - u', v') here.
    [
        [
            inv[(0, 0)],
            -inv[(0, 1)],
            h1 * (1.0 - inv[(0, 0)]) - inv[(0, 2)],
        ],
        [-inv[(1, 0)], inv[(1, 1)], inv[(1, 0)] * h1 + inv[(1, 2)]],
    ]
}

/// The ROI mask's nearest warp, in the plain frame (the official code does not transpose it).
pub fn roi_sampling(
    t: &Matrix4<f64>,
    height: usize,
    width: usize,
    metres_per_cell: f64,
) -> SamplingMap {
    let inv = affine_inverse(&sttf_affine(t, height, width, metres_per_cell));
    // inv maps (x = col, y = row); reorder to (row, col).
    [
        [inv[(1, 1)], inv[(1, 0)], inv[(1, 2)]],
        [inv[(0, 1)], inv[(0, 0)], inv[(0, 2)]],
    ]
}

/// Inverse of a 2-D affine map in homogeneous form (general 2x2 part: the transform's x-y
/// block need not be a rotation when roll or pitch are non-zero).
fn affine_inverse(a: &Matrix3<f64>) -> Matrix3<f64> {
    a.try_inverse().unwrap_or_else(Matrix3::zeros)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_value_just_past_a_limit_prints_past_it() {
        let r = super::DropReason::OutOfRange {
            distance: 70.000_000_4,
            range: 70.0,
        };
        assert_eq!(
            r.to_string(),
            "70.0000004 m away, beyond the communication range of 70 m"
        );
        let far = super::DropReason::OutOfRange {
            distance: 95.25,
            range: 70.0,
        };
        assert!(far.to_string().starts_with("95.250 m away"), "{far}");
        let t = super::DropReason::Tilted {
            degrees: super::MAX_TILT_DEGREES + 1e-4,
        };
        assert!(t.to_string().starts_with("tilted 30.0001 degrees"), "{t}");
    }
}
