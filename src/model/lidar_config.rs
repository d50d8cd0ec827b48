//! The LiDAR track's config sections (docs/numerics.md section 10): `lidar` (HEAL's preprocess
//! and `m1` arguments: the pillar grid, PillarVFE, the scatter, the BEV backbone, the
//! shrinker) and `detection` (the heads, anchors, direction bins and post-processing), with
//! HEAL's argument names, each validated against the kernels and against the fusion's maps.

use serde::{Deserialize, Serialize};

use crate::detection::DetectionParams;
use crate::error::{Error, Result};
use crate::points::PillarGrid;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PillarVfeConfig {
    pub use_norm: bool,
    pub with_distance: bool,
    pub use_absolute_xyz: bool,
    pub num_filters: Vec<usize>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScatterConfig {
    pub num_features: usize,
}

/// HEAL's BaseBEVBackbone arguments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    pub layer_nums: Vec<usize>,
    pub layer_strides: Vec<usize>,
    pub num_filters: Vec<usize>,
    pub upsample_strides: Vec<usize>,
    pub num_upsample_filter: Vec<usize>,
}

/// HEAL's DownsampleConv arguments (`kernal_size` as HEAL spells it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShrinkConfig {
    pub kernal_size: Vec<usize>,
    pub stride: Vec<usize>,
    pub padding: Vec<usize>,
    pub dim: Vec<usize>,
    pub input_dim: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LidarConfig {
    /// [x_min, y_min, z_min, x_max, y_max, z_max], metres.
    pub lidar_range: [f64; 6],
    pub voxel_size: [f64; 3],
    pub max_points_per_voxel: usize,
    /// Pillars at test time (HEAL's max_voxel_test).
    pub max_voxel: usize,
    /// [x_min, y_min, x_max, y_max] of the sensor's own vehicle, whose points are removed.
    pub ego_points_box: [f64; 4],
    pub pillar_vfe: PillarVfeConfig,
    pub point_pillar_scatter: ScatterConfig,
    pub backbone: BackboneConfig,
    pub shrink_header: ShrinkConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AnchorArgs {
    pub l: f64,
    pub w: f64,
    pub h: f64,
    /// Yaws in degrees, one per anchor.
    pub r: Vec<f64>,
    pub feature_stride: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DirArgs {
    pub dir_offset: f64,
    pub num_bins: usize,
    #[serde(default)]
    pub anchor_yaw: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectionConfig {
    pub in_head: usize,
    pub anchor_number: usize,
    pub anchor_args: AnchorArgs,
    pub dir_args: DirArgs,
    pub score_threshold: f64,
    pub nms_thresh: f64,
    pub order: String,
    pub gt_range: [f64; 6],
}

/// (channels, rows, columns) of a map.
pub type MapShape = (usize, usize, usize);

fn bad<T>(what: String) -> Result<T> {
    Err(Error::Config(what))
}

impl LidarConfig {
    /// Columns (x) and rows (y) of the pillar grid, as HEAL rounds them.
    pub fn grid_size(&self) -> (usize, usize) {
        let r = &self.lidar_range;
        let n = |k: usize| ((r[k + 3] - r[k]) / self.voxel_size[k]).round() as usize;
        (n(0), n(1))
    }

    pub fn pillar_grid(&self) -> PillarGrid {
        let (nx, ny) = self.grid_size();
        PillarGrid {
            range: self.lidar_range.map(|v| v as f32),
            voxel: self.voxel_size.map(|v| v as f32),
            nx,
            ny,
            max_points: self.max_points_per_voxel,
            max_pillars: self.max_voxel,
            ego_box: self.ego_points_box.map(|v| v as f32),
        }
    }

    /// PFN output channels (the scatter's canvas).
    pub fn pillar_channels(&self) -> usize {
        self.pillar_vfe.num_filters[0]
    }

    /// Each backbone level's (channels, rows, columns), and the concat's.
    pub fn backbone_levels(&self) -> (Vec<MapShape>, MapShape) {
        let (nx, ny) = self.grid_size();
        let b = &self.backbone;
        let (mut h, mut w) = (ny, nx);
        let mut levels = Vec::new();
        for (s, c) in b.layer_strides.iter().zip(&b.num_filters) {
            // a 3x3 conv with stride s and padding 1
            h = (h + 2 - 3) / s + 1;
            w = (w + 2 - 3) / s + 1;
            levels.push((*c, h, w));
        }
        let up = (
            levels[0].1 * b.upsample_strides[0],
            levels[0].2 * b.upsample_strides[0],
        );
        (levels, (b.num_upsample_filter.iter().sum(), up.0, up.1))
    }

    /// The shrinker's output (channels, rows, columns): the agent's BEV map.
    pub fn map_shape(&self) -> (usize, usize, usize) {
        let (_, (_, mut h, mut w)) = self.backbone_levels();
        let s = &self.shrink_header;
        for i in 0..s.dim.len() {
            let (k, st, p) = (s.kernal_size[i], s.stride[i], s.padding[i]);
            h = (h + 2 * p - k) / st + 1;
            w = (w + 2 * p - k) / st + 1;
        }
        (*s.dim.last().unwrap(), h, w)
    }

    pub fn validate(&self) -> Result<()> {
        let r = &self.lidar_range;
        let v = &self.voxel_size;
        if r.iter().chain(v).any(|x| !x.is_finite())
            || (0..3).any(|k| r[k + 3] <= r[k] || v[k] <= 0.0)
        {
            return bad(format!(
                "lidar.lidar_range {r:?} and voxel_size {v:?}: each maximum above its minimum, voxels positive"
            ));
        }
        let nz = ((r[5] - r[2]) / v[2]).round();
        if nz != 1.0 {
            return bad(format!(
                "lidar: the range's height {} m over voxel_size z {} m gives {nz} voxels; a pillar grid has one",
                r[5] - r[2],
                v[2]
            ));
        }
        let (nx, ny) = self.grid_size();
        if nx == 0 || ny == 0 || nx > 4096 || ny > 4096 {
            return bad(format!(
                "lidar: a {nx} x {ny} pillar grid (1..=4096 a side)"
            ));
        }
        if !(1..=256).contains(&self.max_points_per_voxel)
            || !(1..=1 << 20).contains(&self.max_voxel)
        {
            return bad(format!(
                "lidar.max_points_per_voxel {} (1..=256) and max_voxel {} (1..=1048576)",
                self.max_points_per_voxel, self.max_voxel
            ));
        }
        let p = &self.pillar_vfe;
        if !p.use_norm || p.with_distance || !p.use_absolute_xyz || p.num_filters.len() != 1 {
            return bad(format!(
                "lidar.pillar_vfe {p:?}: the engine runs HEAL's PointPillar layer (use_norm, use_absolute_xyz, no distance, one entry in num_filters)"
            ));
        }
        let c = p.num_filters[0];
        if c == 0 || !c.is_multiple_of(4) || c > 1024 || self.point_pillar_scatter.num_features != c
        {
            return bad(format!(
                "lidar.pillar_vfe.num_filters [{c}] (a multiple of 4, at most 1024) must equal point_pillar_scatter.num_features ({})",
                self.point_pillar_scatter.num_features
            ));
        }
        let b = &self.backbone;
        let n = b.layer_nums.len();
        if n == 0
            || [
                b.layer_strides.len(),
                b.num_filters.len(),
                b.upsample_strides.len(),
                b.num_upsample_filter.len(),
            ]
            .iter()
            .any(|&l| l != n)
        {
            return bad(format!(
                "lidar.backbone: layer_nums, layer_strides, num_filters, upsample_strides and num_upsample_filter need one entry per level ({b:?})"
            ));
        }
        let chans = b.num_filters.iter().chain(&b.num_upsample_filter);
        if chans
            .clone()
            .any(|&c| c == 0 || !c.is_multiple_of(4) || c > 2048)
            || b.layer_strides
                .iter()
                .chain(&b.upsample_strides)
                .any(|&s| s == 0 || s > 8)
            || b.layer_nums.iter().any(|&l| l > 64)
        {
            return bad(format!(
                "lidar.backbone {b:?}: channels multiples of 4 up to 2048, strides 1..=8, at most 64 convs a level"
            ));
        }
        let (levels, _) = self.backbone_levels();
        let sizes: Vec<(usize, usize)> = levels
            .iter()
            .zip(&b.upsample_strides)
            .map(|(&(_, h, w), &u)| (h * u, w * u))
            .collect();
        if sizes.iter().any(|s| *s != sizes[0]) {
            return bad(format!(
                "lidar.backbone: the deblocks give maps of {sizes:?} (each level's size times its upsample stride): they must agree to be concatenated"
            ));
        }
        let s = &self.shrink_header;
        let k = s.dim.len();
        if k == 0
            || [s.kernal_size.len(), s.stride.len(), s.padding.len()]
                .iter()
                .any(|&l| l != k)
        {
            return bad(format!(
                "lidar.shrink_header {s:?}: one kernal_size, stride and padding per dim"
            ));
        }
        let concat: usize = b.num_upsample_filter.iter().sum();
        if s.input_dim != concat {
            return bad(format!(
                "lidar.shrink_header.input_dim ({}) must equal the backbone's concat ({concat} = sum of num_upsample_filter)",
                s.input_dim
            ));
        }
        if s.dim
            .iter()
            .any(|&d| d == 0 || !d.is_multiple_of(4) || d > 2048)
            || s.kernal_size.iter().any(|&k| k == 0 || k > 7)
            || s.stride.iter().any(|&st| st == 0 || st > 8)
        {
            return bad(format!(
                "lidar.shrink_header {s:?}: dims multiples of 4, kernels 1..=7, strides 1..=8"
            ));
        }
        Ok(())
    }
}

impl DetectionConfig {
    pub fn params(&self, lidar: &LidarConfig) -> DetectionParams {
        let a = &self.anchor_args;
        DetectionParams {
            lidar_range: lidar.lidar_range,
            voxel_size: lidar.voxel_size,
            anchor_hwl: [a.h, a.w, a.l],
            anchor_yaws_deg: a.r.clone(),
            feature_stride: a.feature_stride,
            dir_offset: self.dir_args.dir_offset,
            num_bins: self.dir_args.num_bins,
            score_threshold: self.score_threshold,
            nms_thresh: self.nms_thresh,
            gt_range: self.gt_range,
        }
    }

    /// Output channels of the three heads: cls A, reg 7A, dir bins x A.
    pub fn head_channels(&self) -> [usize; 3] {
        let a = self.anchor_number;
        [a, 7 * a, self.dir_args.num_bins * a]
    }

    pub fn validate(&self, lidar: &LidarConfig, fused: usize, map: (usize, usize)) -> Result<()> {
        let a = &self.anchor_args;
        if self.order != "hwl" {
            return bad(format!(
                "detection.order '{}': the engine decodes HEAL's 'hwl' boxes",
                self.order
            ));
        }
        if self.anchor_number == 0 || self.anchor_number > 16 || a.r.len() != self.anchor_number {
            return bad(format!(
                "detection.anchor_number ({}) must be 1..=16 and equal the anchor yaws anchor_args.r ({:?})",
                self.anchor_number, a.r
            ));
        }
        if !(1..=8).contains(&self.dir_args.num_bins) {
            return bad(format!(
                "detection.dir_args.num_bins ({}) must be 1..=8",
                self.dir_args.num_bins
            ));
        }
        if self.in_head != fused {
            return bad(format!(
                "detection.in_head ({}) must equal the fused map's channels ({fused})",
                self.in_head
            ));
        }
        let vals = [
            a.l,
            a.w,
            a.h,
            self.dir_args.dir_offset,
            self.score_threshold,
            self.nms_thresh,
        ];
        if vals
            .iter()
            .chain(&a.r)
            .chain(&self.gt_range)
            .any(|v| !v.is_finite())
            || !(a.l > 0.0 && a.w > 0.0 && a.h > 0.0)
        {
            return bad(format!(
                "detection: anchor sizes positive and every value finite ({self:?})"
            ));
        }
        if a.feature_stride == 0 {
            return bad("detection.anchor_args.feature_stride must be at least 1".into());
        }
        let grid = self.params(lidar).map_size();
        if grid != map {
            return bad(format!(
                "detection: the anchors span a {} x {} grid (the range over voxel_size, over feature_stride {}), the fused map is {} x {}",
                grid.0, grid.1, a.feature_stride, map.0, map.1
            ));
        }
        Ok(())
    }
}
