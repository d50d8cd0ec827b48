//! The LiDAR encoder's first two steps (docs/numerics.md section 10): PillarVFE
//! (`shaders/pillar_features.wgsl`: the augmented features, the folded linear layer, ReLU and
//! the max over a pillar's slots) and the scatter (`shaders/pillar_scatter.wgsl`: the canvas
//! gathered from a cell -> pillar table, so nothing needs clearing).

use crate::error::{Error, Result};
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

/// Features per point slot: x, y, z, intensity, the offsets from the pillar's mean and from its
/// centre.
pub const AUGMENTED: usize = 10;

crate::kernel_params! {
    struct FeatureParams {
        capacity: u32,
        slots: u32,
        channels: u32,
        voxel_x: f32,
        voxel_y: f32,
        centre_x: f32,
        centre_y: f32,
        centre_z: f32,
    }
}

crate::kernel_params! {
    struct ScatterParams {
        channels: u32,
        cells: u32,
        offset: u32,
        _pad0: u32,
    }
}

/// The pillar grid as the kernels see it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PillarShape {
    /// Pillars the buffers hold (the config's max_voxel).
    pub capacity: usize,
    /// T: the slots of a pillar (max_points_per_voxel).
    pub slots: usize,
    pub channels: usize,
    pub voxel: [f32; 3],
    /// The centre of cell (0, 0, 0): voxel / 2 + the range's minimum, per axis (one voxel in
    /// z: every pillar's z centre).
    pub centre0: [f32; 3],
}

/// `out` [capacity, C] (the first `frame[0]` rows written) = PillarVFE of the pillars given
/// as `points` (grouped by pillar, vec4 x, y, z, intensity), `starts` [capacity + 1] and
/// `coords` [capacity, 2] (row, column); `weight` [C, 10] and `bias` `[C]` with BatchNorm folded.
#[allow(clippy::too_many_arguments)]
pub fn pillar_features(
    ctx: &GpuContext,
    label: &str,
    shape: PillarShape,
    (points, starts, coords, frame): (&Tensor, &Tensor, &Tensor, &Tensor),
    (weight, bias): (&Tensor, &Tensor),
    out: &Tensor,
) -> Result<Step> {
    let c = shape.channels;
    starts.expect_len(label, "starts", shape.capacity + 1)?;
    coords.expect_len(label, "coords", 2 * shape.capacity)?;
    weight.expect_len(label, "weight", c * AUGMENTED)?;
    bias.expect_len(label, "bias", c)?;
    out.expect_len(label, "out", shape.capacity * c)?;
    if !points.len().is_multiple_of(4) {
        return Err(Error::Kernel(format!(
            "{label}: points of {} values: whole vec4 rows are needed",
            points.len()
        )));
    }
    let v = shape.voxel;
    let o = shape.centre0;
    let params = FeatureParams {
        capacity: shape.capacity as u32,
        slots: shape.slots as u32,
        channels: c as u32,
        voxel_x: v[0],
        voxel_y: v[1],
        centre_x: o[0],
        centre_y: o[1],
        centre_z: o[2],
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::PILLAR_FEATURES,
        &Defines::new(),
        &params,
        &[
            ("points", points.buffer()),
            ("starts", starts.buffer()),
            ("coords", coords.buffer()),
            ("frame", frame.buffer()),
            ("weight", weight.buffer()),
            ("bias", bias.buffer()),
            ("out", out.buffer()),
        ],
        super::grid_1d(shape.capacity * c, 64),
    )
}

/// Canvas `slot` [C, cells] of `canvas` [slots, C, cells] from `table` `[cells]` (a pillar
/// index, or `u32::MAX` for none) and the pillars' `features` [pillars, C].
pub fn pillar_scatter(
    ctx: &GpuContext,
    label: &str,
    (channels, slot): (usize, usize),
    table: &Tensor,
    features: &Tensor,
    canvas: &Tensor,
) -> Result<Step> {
    let cells = table.len();
    let offset = slot * channels * cells;
    if canvas.len() < offset + channels * cells {
        return Err(Error::Kernel(format!(
            "{label}: canvas {slot} of {channels} x {cells} past the {} values of '{}'",
            canvas.len(),
            canvas.name()
        )));
    }
    let params = ScatterParams {
        channels: channels as u32,
        cells: cells as u32,
        offset: offset as u32,
        _pad0: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::PILLAR_SCATTER,
        &Defines::new(),
        &params,
        &[
            ("table", table.buffer()),
            ("features", features.buffer()),
            ("canvas", canvas.buffer()),
        ],
        super::grid_1d(channels * cells, 64),
    )
}

/// The CPU reference of [`pillar_features`] for `pillars` pillars: HEAL's order of operations
/// (mean of the points, the 10 features, the folded linear layer, ReLU, the max over all
/// `slots`, empty ones giving ReLU(bias)).
pub fn pillar_features_ref(
    shape: PillarShape,
    (points, starts, coords): (&[f32], &[u32], &[u32]),
    pillars: usize,
    (weight, bias): (&[f32], &[f32]),
) -> Vec<f32> {
    let c = shape.channels;
    let mut out = vec![0.0f32; pillars * c];
    for m in 0..pillars {
        let (s0, s1) = (starts[m] as usize, starts[m + 1] as usize);
        let pts = &points[s0 * 4..s1 * 4];
        let n = s1 - s0;
        let mut mean = [0.0f32; 3];
        for q in pts.chunks(4) {
            for k in 0..3 {
                mean[k] += q[k];
            }
        }
        let mean = mean.map(|v| v / n as f32);
        let centre = [
            coords[2 * m + 1] as f32 * shape.voxel[0] + shape.centre0[0],
            coords[2 * m] as f32 * shape.voxel[1] + shape.centre0[1],
            shape.centre0[2],
        ];
        for ch in 0..c {
            let w = &weight[ch * AUGMENTED..(ch + 1) * AUGMENTED];
            let mut best = if n < shape.slots {
                bias[ch].max(0.0)
            } else {
                0.0
            };
            for q in pts.chunks(4) {
                let f = [
                    q[0],
                    q[1],
                    q[2],
                    q[3],
                    q[0] - mean[0],
                    q[1] - mean[1],
                    q[2] - mean[2],
                    q[0] - centre[0],
                    q[1] - centre[1],
                    q[2] - centre[2],
                ];
                let y: f32 = f.iter().zip(w).map(|(a, b)| a * b).sum::<f32>() + bias[ch];
                best = best.max(y.max(0.0));
            }
            out[m * c + ch] = best;
        }
    }
    out
}

/// The CPU reference of [`pillar_scatter`].
pub fn pillar_scatter_ref(channels: usize, table: &[u32], features: &[f32]) -> Vec<f32> {
    let cells = table.len();
    let mut out = vec![0.0; channels * cells];
    for (cell, &m) in table.iter().enumerate() {
        if m != u32::MAX {
            for c in 0..channels {
                out[c * cells + cell] = features[m as usize * channels + c];
            }
        }
    }
    out
}
