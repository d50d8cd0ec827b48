//! LiDAR points to pillars on the host (docs/numerics.md section 10): the sensor's own vehicle
//! removed, then each point in the file's order dropped into its pillar, deterministically.
//! HEAL shuffles the points first (at test time too) and voxelises with spconv; we keep the
//! file's order and otherwise spconv's rules: the cell of a point is `floor((p - min) / voxel)`
//! per axis in f32, a point whose cell leaves the grid on any axis is skipped, pillars are
//! numbered in order of first appearance up to `max_pillars` (a later new pillar's points are
//! dropped), and a pillar keeps its first `max_points` points.
//!
//! A [`Voxelizer`] owns its buffers: after the first frame of the largest agent, voxelising
//! allocates nothing.

/// Where pillars are cut: the model config's `lidar` section, as the voxeliser needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct PillarGrid {
    /// [x_min, y_min, z_min, x_max, y_max, z_max], metres, the agent's lidar frame.
    pub range: [f32; 6],
    /// Voxel sizes (x, y, z); one voxel in z (a pillar).
    pub voxel: [f32; 3],
    /// Columns (x) and rows (y) of the grid: `round((max - min) / voxel)`.
    pub nx: usize,
    pub ny: usize,
    pub max_points: usize,
    pub max_pillars: usize,
    /// [x_min, y_min, x_max, y_max] of the sensor's own vehicle, bounds included: its points
    /// are removed (HEAL's loader does so for every agent).
    pub ego_box: [f32; 4],
}

/// One agent's pillars: `features` [M, max_points, 4] (x, y, z, intensity; zeros past each
/// pillar's count), `coords` (row = y cell, column = x cell), `counts`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Pillars {
    pub features: Vec<f32>,
    pub coords: Vec<[u32; 2]>,
    pub counts: Vec<u32>,
}

impl Pillars {
    pub fn len(&self) -> usize {
        self.counts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }
}

const EMPTY: u32 = u32::MAX;

/// The voxeliser with its buffers (a cell -> pillar table of the grid's size, reset cell by
/// cell after each agent).
pub struct Voxelizer {
    grid: PillarGrid,
    table: Vec<u32>,
    pillars: Pillars,
}

impl Voxelizer {
    pub fn new(grid: PillarGrid) -> Self {
        let cells = grid.nx * grid.ny;
        Voxelizer {
            table: vec![EMPTY; cells],
            pillars: Pillars::default(),
            grid,
        }
    }

    pub fn grid(&self) -> &PillarGrid {
        &self.grid
    }

    /// One agent's points `[P, 4]` (row-major) to its pillars, borrowed until the next call.
    pub fn voxelize(&mut self, points: &[f32]) -> &Pillars {
        for c in &self.pillars.coords {
            self.table[c[0] as usize * self.grid.nx + c[1] as usize] = EMPTY;
        }
        let g = &self.grid;
        let t = g.max_points;
        let p = &mut self.pillars;
        p.coords.clear();
        p.counts.clear();
        p.features.clear();
        for pt in points.chunks_exact(4) {
            let (x, y) = (pt[0], pt[1]);
            if x >= g.ego_box[0] && x <= g.ego_box[2] && y >= g.ego_box[1] && y <= g.ego_box[3] {
                continue;
            }
            let Some(cx) = cell(pt[0], g.range[0], g.voxel[0], g.nx) else {
                continue;
            };
            let Some(cy) = cell(pt[1], g.range[1], g.voxel[1], g.ny) else {
                continue;
            };
            if cell(pt[2], g.range[2], g.voxel[2], 1).is_none() {
                continue;
            }
            let slot = &mut self.table[cy * g.nx + cx];
            if *slot == EMPTY {
                if p.counts.len() >= g.max_pillars {
                    continue;
                }
                *slot = p.counts.len() as u32;
                p.coords.push([cy as u32, cx as u32]);
                p.counts.push(0);
                p.features.resize(p.features.len() + t * 4, 0.0);
            }
            let m = *slot as usize;
            let k = p.counts[m] as usize;
            if k < t {
                p.features[(m * t + k) * 4..(m * t + k + 1) * 4].copy_from_slice(pt);
                p.counts[m] += 1;
            }
        }
        &self.pillars
    }
}

/// `floor((v - min) / size)` in f32 when it lies in `0..n`.
fn cell(v: f32, min: f32, size: f32, n: usize) -> Option<usize> {
    let c = ((v - min) / size).floor();
    // NaN fails both comparisons; scenes refuse non-finite points before this.
    if c >= 0.0 && c < n as f32 {
        Some(c as usize)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> PillarGrid {
        PillarGrid {
            range: [-12.8, -6.4, -3.5, 12.8, 6.4, 1.5],
            voxel: [0.4, 0.4, 5.0],
            nx: 64,
            ny: 32,
            max_points: 3,
            max_pillars: 2,
            ego_box: [-1.95, -1.1, 2.95, 1.1],
        }
    }

    #[test]
    fn file_order_first_come_and_both_caps() {
        let mut v = Voxelizer::new(grid());
        #[rustfmt::skip]
        let pts = [
            5.0, 3.0, 0.0, 0.1,   // pillar 0: row (3 + 6.4) / 0.4 = 23, column 44
            5.05, 3.05, 0.5, 0.2, // pillar 0
            -5.0, -3.0, 0.0, 0.3, // pillar 1
            9.0, 0.0, 0.0, 0.4,   // a third pillar: over the cap, dropped
            5.1, 3.1, -1.0, 0.5,  // pillar 0, third point
            5.15, 3.15, 1.0, 0.6, // pillar 0, fourth: over the point cap
            0.0, 0.0, 0.0, 0.7,   // on the sensor's own vehicle
            5.0, 3.0, 1.5, 0.8,   // z at the range's top: outside (the upper bound is open)
            12.8, 0.0, 0.0, 0.9,  // x at the range's end: outside
        ];
        let p = v.voxelize(&pts);
        assert_eq!(p.coords, vec![[23, 44], [8, 19]]);
        assert_eq!(p.counts, vec![3, 1]);
        assert_eq!(
            &p.features[..12],
            &pts[..4]
                .iter()
                .chain(&pts[4..8])
                .chain(&pts[16..20])
                .copied()
                .collect::<Vec<_>>()[..]
        );
        assert_eq!(&p.features[12..16], &pts[8..12]);
        assert!(p.features[16..].iter().all(|&x| x == 0.0));
        // the table is reset between agents
        let p = v.voxelize(&pts[12..16]);
        assert_eq!(
            (p.coords.clone(), p.counts.clone()),
            (vec![[16, 54]], vec![1])
        );
        assert!(v.voxelize(&[]).is_empty());
    }

    #[test]
    fn cells_are_cut_in_f32() {
        // (2.8 - (-6.4)) / 0.4 is 23 in f32 and 22.999... in f64 from the same f32 inputs:
        // spconv cuts in f32
        assert_eq!(cell(2.8, -6.4, 0.4, 32), Some(23));
        assert_eq!(cell(-4.4, -6.4, 0.4, 32), Some(5));
        assert_eq!(cell(-6.4, -6.4, 0.4, 32), Some(0));
        assert_eq!(cell(-6.41, -6.4, 0.4, 32), None);
        assert_eq!(cell(f32::NAN, -6.4, 0.4, 32), None);
    }
}
