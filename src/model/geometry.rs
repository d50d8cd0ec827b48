//! Poses, agent-to-ego transforms, agent selection and the STTF sampling maps
//! (REFERENCE.md sections 2 and 3), all in f64 on the host.

use nalgebra::{Matrix3, Matrix4};

use crate::error::Result;
use crate::model::ModelConfig;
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
    scene.validate(config)?;
    let (l, h, w) = (config.slots(), config.height(), config.width());
    let cell = config.metres_per_cell()?;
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

/// Agent -> world for a pose `[x, y, z, roll, yaw, pitch]` (metres, degrees, CARLA frame).
pub fn pose_matrix(pose: &[f64; 6]) -> Matrix4<f64> {
    let [x, y, z, roll, yaw, pitch] = *pose;
    let (sr, cr) = roll.to_radians().sin_cos();
    let (sy, cy) = yaw.to_radians().sin_cos();
    let (sp, cp) = pitch.to_radians().sin_cos();
    #[rustfmt::skip]
    let m = Matrix4::new(
        cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x,
        sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y,
        sp,      -cp * sr,                cp * cr,                 z,
        0.0,     0.0,                     0.0,                     1.0,
    );
    m
}

/// `T_i = inv(M(ego)) M(agent_i)` for every agent; the ego's pose is `poses[0]`.
pub fn agent_to_ego(poses: &[[f64; 6]]) -> Vec<Matrix4<f64>> {
    let ego = pose_matrix(&poses[0]);
    // A rigid transform's inverse is exact from its parts: R^T and -R^T t.
    let r = ego.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(r * ego.fixed_view::<3, 1>(0, 3));
    let mut ego_inv = Matrix4::identity();
    ego_inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ego_inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    poses.iter().map(|p| ego_inv * pose_matrix(p)).collect()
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

/// The largest angle between an agent's up axis and the ego's for which its BEV map is warped
/// in: road grades stay far below it, a vehicle on its side (90 degrees) is past it.
pub const MAX_TILT_DEGREES: f64 = 30.0;

impl std::fmt::Display for DropReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Distances with millimetres: 70.001 m must not read as the range itself.
        match self {
            DropReason::OutOfRange { distance, range } => write!(
                f,
                "{distance:.3} m away, beyond the communication range of {range} m"
            ),
            DropReason::TooManyAgents { distance } => {
                write!(f, "{distance:.3} m away, all slots taken by nearer agents")
            }
            DropReason::Tilted { degrees } => write!(
                f,
                "tilted {degrees:.1} degrees against the ego's ground plane (at most {MAX_TILT_DEGREES} are warped in)"
            ),
        }
    }
}

/// The angle between an agent's up axis and the ego's, from its agent -> ego transform.
pub fn tilt_degrees(t: &Matrix4<f64>) -> f64 {
    t[(2, 2)].clamp(-1.0, 1.0).acos().to_degrees()
}

/// Which agents fill the slots: the ego, then those within range and not tilted past
/// [`MAX_TILT_DEGREES`], the nearest when there are more than slots. Slots keep the scene's order.
#[derive(Clone, Debug, PartialEq)]
pub struct Selection {
    pub kept: Vec<usize>,
    pub dropped: Vec<(usize, DropReason)>,
}

pub fn select_agents(transforms: &[Matrix4<f64>], com_range: f64, slots: usize) -> Selection {
    let distance = |t: &Matrix4<f64>| t[(0, 3)].hypot(t[(1, 3)]);
    let mut order: Vec<usize> = (1..transforms.len()).collect();
    // Nearest first; ties by scene order, so the choice never depends on sort stability.
    order.sort_by(|&a, &b| {
        distance(&transforms[a])
            .total_cmp(&distance(&transforms[b]))
            .then(a.cmp(&b))
    });
    let mut kept = vec![0];
    let mut dropped = Vec::new();
    for i in order {
        let d = distance(&transforms[i]);
        let tilt = tilt_degrees(&transforms[i]);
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

/// Where the warp kernels sample: destination (row, col) -> source (row, col) in the plain
/// [H, W] map, as `[[a, b, c], [d, e, f]]` applied to (row, col, 1).
pub type SamplingMap = [[f64; 3]; 2];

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

/// Why a transform is not a rigid motion, if it is not (tolerances fit f32 storage).
pub fn rigidity_error(t: &Matrix4<f64>) -> Option<String> {
    if t.iter().any(|v| !v.is_finite()) {
        return Some("holds NaN or infinite values".into());
    }
    let bottom = [t[(3, 0)], t[(3, 1)], t[(3, 2)], t[(3, 3)]];
    if bottom
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .any(|(v, w)| (v - w).abs() > 1e-6)
    {
        return Some(format!("last row is {bottom:?}, not [0, 0, 0, 1]"));
    }
    let r = t.fixed_view::<3, 3>(0, 0);
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > 1e-3 {
        return Some(format!(
            "rotation part is not orthonormal (|R^T R - I| = {err:.2e})"
        ));
    }
    if r.determinant() < 0.0 {
        return Some("rotation part is a reflection (determinant -1)".into());
    }
    let shift = t[(0, 3)].hypot(t[(1, 3)]).hypot(t[(2, 3)]);
    if shift > MAX_METRES {
        return Some(format!("translation of {shift:.3e} m is beyond any scene"));
    }
    None
}

/// Coordinates beyond this many metres are rejected as corrupt rather than dropped as far away.
pub const MAX_METRES: f64 = 1.0e6;
