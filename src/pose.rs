//! Poses and rigid transforms (docs/numerics.md section 2), in f64 with nalgebra only: the pose
//! matrix of an OPV2V `lidar_pose`, agent -> ego transforms, rigidity and tilt checks.

use nalgebra::{Matrix3, Matrix4};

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

/// The largest angle between an agent's up axis and the ego's for which its BEV map is warped
/// in: road grades stay far below it, a vehicle on its side (90 degrees) is past it.
pub const MAX_TILT_DEGREES: f64 = 30.0;

/// The angle between an agent's up axis and the ego's, from its agent -> ego transform.
pub fn tilt_degrees(t: &Matrix4<f64>) -> f64 {
    t[(2, 2)].clamp(-1.0, 1.0).acos().to_degrees()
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

/// The largest pose angle read (degrees): any real angle, wound a few hundred turns at most,
/// lies within it; beyond it sin and cos lose the precision a pose needs.
pub const MAX_DEGREES: f64 = 1e5;
