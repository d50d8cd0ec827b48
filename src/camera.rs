//! Camera geometry on the host, in f64 (docs/numerics.md section 7): the official pixel and
//! BEV grids (`linspace(0, 1)` scaled, corners rather than cell centres), each feature cell's
//! ray through the inverse intrinsics and the camera-to-vehicle extrinsic, and the embedding
//! of a camera's centre. nalgebra only, beside `pose`; FAX uploads what these compute.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// Entry `i` of torch's `linspace(0, 1, n)`: both ends included (the official grids' convention).
pub fn unit_linspace(i: usize, n: usize) -> f64 {
    if n > 1 {
        i as f64 / (n - 1) as f64
    } else {
        0.0
    }
}

/// Each feature cell's ray, `E [K^-1 (u, v, 1), 1]`, [h*w, 4], for the pixel plane the official
/// code builds: u = linspace(0, 1, w) x image width, v likewise (corners, not cell centres).
pub fn image_rays(
    k_inv: &Matrix3<f64>,
    e: &Matrix4<f64>,
    (h, w): (usize, usize),
    (ih, iw): (usize, usize),
) -> Vec<f32> {
    let mut out = Vec::with_capacity(h * w * 4);
    for y in 0..h {
        for x in 0..w {
            let c = k_inv
                * Vector3::new(
                    unit_linspace(x, w) * iw as f64,
                    unit_linspace(y, h) * ih as f64,
                    1.0,
                );
            let d = e * Vector4::new(c.x, c.y, c.z, 1.0);
            out.extend(d.iter().map(|&v| v as f32));
        }
    }
    out
}

/// FAX's BEV plane (`fax.bev_embedding`): its pixels, the metres they span, the offset of the
/// vehicle along the forward axis (a fraction of the height).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevPlane {
    pub height: usize,
    pub width: usize,
    pub h_meters: f64,
    pub w_meters: f64,
    pub offset: f64,
}

/// The vehicle-frame metres of each BEV cell at 1/`scale`, [H*W, 2]: the unit grid stretched
/// to the full BEV's pixels, through the inverse of the official view matrix.
pub fn bev_grid(b: &BevPlane, scale: usize) -> Vec<f32> {
    let (h, w) = (b.height / scale, b.width / scale);
    let (bh, bw) = (b.height as f64, b.width as f64);
    let (sh, sw) = (bh / b.h_meters, bw / b.w_meters);
    let v = Matrix3::new(
        0.0,
        -sw,
        bw / 2.0,
        -sh,
        0.0,
        bh * b.offset + bh / 2.0,
        0.0,
        0.0,
        1.0,
    );
    let v_inv = v.try_inverse().expect("the view matrix is invertible");
    let mut out = Vec::with_capacity(h * w * 2);
    for y in 0..h {
        for x in 0..w {
            let g = v_inv * Vector3::new(unit_linspace(x, w) * bw, unit_linspace(y, h) * bh, 1.0);
            out.extend([g.x as f32, g.y as f32]);
        }
    }
    out
}

/// `cam_embed` [d, 4] of a camera centre (the extrinsic's last column).
pub fn centre_embed(cam_embed: &[f32], e: &Matrix4<f64>, d: usize) -> Vec<f32> {
    (0..d)
        .map(|c| {
            (0..4)
                .map(|j| cam_embed[c * 4 + j] as f64 * e[(j, 3)])
                .sum::<f64>() as f32
        })
        .collect()
}

/// One agent's cameras at one FAX level: every camera's feature-cell rays ([cams, h*w, 4], the
/// intrinsics inverted here in f64) and its centre's embedding ([cams, d]); `None` for a
/// singular intrinsic matrix.
pub fn level_geometry(
    intrinsics: &[Matrix3<f64>],
    extrinsics: &[Matrix4<f64>],
    (feat, image): ((usize, usize), (usize, usize)),
    cam_embed: &[f32],
    d: usize,
) -> Option<(Vec<f32>, Vec<f32>)> {
    let (mut rays, mut centres) = (Vec::new(), Vec::new());
    for (k, e) in intrinsics.iter().zip(extrinsics) {
        rays.extend(image_rays(&k.try_inverse()?, e, feat, image));
        centres.extend(centre_embed(cam_embed, e, d));
    }
    Some((rays, centres))
}
