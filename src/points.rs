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

/// One agent's pillars, compact: `points` [K, 4] (x, y, z, intensity) grouped by pillar, in
/// arrival order within each; pillar m holds rows `starts[m]..starts[m + 1]`; `coords` (row =
/// y cell, column = x cell) and `cells` (row * nx + column -> pillar, [`EMPTY`] where none).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Pillars {
    pub points: Vec<f32>,
    pub starts: Vec<u32>,
    pub coords: Vec<[u32; 2]>,
    pub cells: Vec<u32>,
}

impl Pillars {
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    pub fn count(&self, m: usize) -> usize {
        (self.starts[m + 1] - self.starts[m]) as usize
    }

    /// Pillar m's points, [n, 4] row-major.
    pub fn pillar(&self, m: usize) -> &[f32] {
        &self.points[self.starts[m] as usize * 4..self.starts[m + 1] as usize * 4]
    }

    /// HEAL's dense form: [M, T, 4] with zeros past each pillar's count.
    pub fn dense(&self, t: usize) -> Vec<f32> {
        let mut out = vec![0.0; self.len() * t * 4];
        for m in 0..self.len() {
            let p = self.pillar(m);
            out[m * t * 4..m * t * 4 + p.len()].copy_from_slice(p);
        }
        out
    }
}

/// No pillar at this cell.
pub const EMPTY: u32 = u32::MAX;

/// The voxeliser with its buffers (the cell -> pillar table of the grid's size is reset cell
/// by cell after each agent).
pub struct Voxelizer {
    grid: PillarGrid,
    pillars: Pillars,
    /// Per in-range point kept: (pillar, slot), in file order; per pillar its count.
    kept: Vec<(u32, u32)>,
    kept_rows: Vec<u32>,
    counts: Vec<u32>,
}

impl Voxelizer {
    pub fn new(grid: PillarGrid) -> Self {
        let cells = grid.nx * grid.ny;
        Voxelizer {
            pillars: Pillars {
                cells: vec![EMPTY; cells],
                starts: vec![0],
                ..Pillars::default()
            },
            kept: Vec::new(),
            kept_rows: Vec::new(),
            counts: Vec::new(),
            grid,
        }
    }

    pub fn grid(&self) -> &PillarGrid {
        &self.grid
    }

    /// One agent's points `[P, 4]` (row-major) to its pillars, borrowed until the next call.
    pub fn voxelize(&mut self, points: &[f32]) -> &Pillars {
        let g = &self.grid;
        let p = &mut self.pillars;
        for c in &p.coords {
            p.cells[c[0] as usize * g.nx + c[1] as usize] = EMPTY;
        }
        p.coords.clear();
        self.kept.clear();
        self.kept_rows.clear();
        self.counts.clear();
        for (row, pt) in points.chunks_exact(4).enumerate() {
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
            let slot = &mut p.cells[cy * g.nx + cx];
            if *slot == EMPTY {
                if p.coords.len() >= g.max_pillars {
                    continue;
                }
                *slot = p.coords.len() as u32;
                p.coords.push([cy as u32, cx as u32]);
                self.counts.push(0);
            }
            let m = *slot as usize;
            if (self.counts[m] as usize) < g.max_points {
                self.kept.push((m as u32, self.counts[m]));
                self.kept_rows.push(row as u32);
                self.counts[m] += 1;
            }
        }
        // group the kept points by pillar, arrival order within each
        p.starts.clear();
        p.starts.push(0);
        for &n in &self.counts {
            let last = *p.starts.last().unwrap();
            p.starts.push(last + n);
        }
        p.points.clear();
        p.points.resize(self.kept.len() * 4, 0.0);
        for (&(m, k), &row) in self.kept.iter().zip(&self.kept_rows) {
            let at = (p.starts[m as usize] + k) as usize * 4;
            let src = row as usize * 4;
            p.points[at..at + 4].copy_from_slice(&points[src..src + 4]);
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
        assert_eq!(p.starts, vec![0, 3, 4]);
        let want: Vec<f32> = [&pts[..4], &pts[4..8], &pts[16..20], &pts[8..12]].concat();
        assert_eq!(p.points, want);
        assert_eq!(p.cells[23 * 64 + 44], 0);
        assert_eq!(p.cells[8 * 64 + 19], 1);
        assert_eq!(p.cells.iter().filter(|&&c| c != EMPTY).count(), 2);
        let dense = p.dense(3);
        assert_eq!(&dense[..12], &want[..12]);
        assert_eq!(&dense[12..16], &want[12..16]);
        assert!(dense[16..].iter().all(|&x| x == 0.0));
        // the table is reset between agents
        let p = v.voxelize(&pts[12..16]);
        assert_eq!(
            (p.coords.clone(), p.starts.clone()),
            (vec![[16, 54]], vec![0, 1])
        );
        assert_eq!(p.cells.iter().filter(|&&c| c != EMPTY).count(), 1);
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
