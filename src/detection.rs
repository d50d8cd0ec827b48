//! The LiDAR track's post-processing and AP on the host (docs/numerics.md section 10), as
//! HEAL's VoxelPostprocessor (inference, batch 1) and OpenCOOD's eval_utils compute them:
//! anchors, box decoding, the direction bins, the large-box and abnormal-z filters, rotated
//! NMS over the best [`NMS_TOP`], the range mask; BEV polygon IoU, greedy matching by score,
//! VOC all-point AP. Decoding runs in f32 as the official code does; polygon areas in f64.
//!
//! Boxes are `[x, y, z, h, w, l, yaw]` (HEAL's `hwl` order), metres and radians, the ego's
//! lidar frame, z the box's centre.

/// Only the best this many boxes enter NMS; the rest are dropped (HEAL's `nms_rotated`).
pub const NMS_TOP: usize = 1000;
/// remove_large_pred_bbx: the corners' x and y extents, metres.
pub const MAX_EXTENT: f32 = 6.0;
/// remove_bbx_abnormal_z: the corners' lowest and highest z, metres.
pub const Z_RANGE: [f32; 2] = [-3.0, 1.0];
/// The IoU thresholds AP is reported at.
pub const AP_THRESHOLDS: [f64; 3] = [0.3, 0.5, 0.7];

pub type Box7 = [f32; 7];

/// What post-processing needs of a model config's `lidar` and `detection` sections.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct DetectionParams {
    /// The pillar grid's range [x_min, y_min, z_min, x_max, y_max, z_max] and voxel sizes.
    pub lidar_range: [f64; 6],
    pub voxel_size: [f64; 3],
    /// Anchor size (h, w, l), yaws (degrees), one per anchor, and the feature stride.
    pub anchor_hwl: [f64; 3],
    pub anchor_yaws_deg: Vec<f64>,
    pub feature_stride: usize,
    pub dir_offset: f64,
    pub num_bins: usize,
    pub score_threshold: f64,
    pub nms_thresh: f64,
    pub gt_range: [f64; 6],
}

impl DetectionParams {
    /// The head maps' size (rows, columns): the anchor grid, `ceil(extent / voxel) / stride`.
    pub fn map_size(&self) -> (usize, usize) {
        let r = &self.lidar_range;
        let w = ((r[3] - r[0]) / self.voxel_size[0]).ceil() as usize;
        let h = ((r[4] - r[1]) / self.voxel_size[1]).ceil() as usize;
        (h / self.feature_stride, w / self.feature_stride)
    }

    /// Every anchor, `[rows * columns * A]` in (row, column, anchor) order, as f32: centres on
    /// `linspace(min + voxel, max - voxel, n)` (HEAL's, not the cells' centres), z -1.
    pub fn anchors(&self) -> Vec<Box7> {
        let (h, w) = self.map_size();
        let r = &self.lidar_range;
        let lin = |lo: f64, hi: f64, n: usize, i: usize| {
            // numpy's linspace: lo + i * step, the last exactly hi
            if n == 1 {
                lo
            } else if i == n - 1 {
                hi
            } else {
                lo + i as f64 * ((hi - lo) / (n - 1) as f64)
            }
        };
        let [ah, aw, al] = self.anchor_hwl;
        let mut out = Vec::with_capacity(h * w * self.anchor_yaws_deg.len());
        for row in 0..h {
            let y = lin(r[1] + self.voxel_size[1], r[4] - self.voxel_size[1], h, row);
            for col in 0..w {
                let x = lin(r[0] + self.voxel_size[0], r[3] - self.voxel_size[0], w, col);
                for yaw in &self.anchor_yaws_deg {
                    out.push([
                        x as f32,
                        y as f32,
                        -1.0,
                        ah as f32,
                        aw as f32,
                        al as f32,
                        yaw.to_radians() as f32,
                    ]);
                }
            }
        }
        out
    }
}

/// The heads' raw maps: cls [A, H, W], reg [7A, H, W], dir [bins * A, H, W], row-major.
pub struct HeadMaps<'a> {
    pub cls: &'a [f32],
    pub reg: &'a [f32],
    pub dir: &'a [f32],
}

/// Detections by descending score.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Detections {
    pub boxes: Vec<Box7>,
    pub scores: Vec<f32>,
}

fn limit_period(v: f32, offset: f32, period: f32) -> f32 {
    v - (v / period + offset).floor() * period
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The 8 corners of a box: (+-l/2, +-w/2, +-h/2) in HEAL's order (0 (+,-,-), 1 (+,+,-),
/// 2 (-,+,-), 3 (-,-,-), then the top in the same order), turned by yaw, plus the centre.
pub fn corners(b: &Box7) -> [[f32; 3]; 8] {
    const S: [[f32; 3]; 8] = [
        [1.0, -1.0, -1.0],
        [1.0, 1.0, -1.0],
        [-1.0, 1.0, -1.0],
        [-1.0, -1.0, -1.0],
        [1.0, -1.0, 1.0],
        [1.0, 1.0, 1.0],
        [-1.0, 1.0, 1.0],
        [-1.0, -1.0, 1.0],
    ];
    let (l, w, h) = (b[5], b[4], b[3]);
    let (c, s) = (b[6].cos(), b[6].sin());
    S.map(|k| {
        let (x, y, z) = (k[0] * l / 2.0, k[1] * w / 2.0, k[2] * h / 2.0);
        [x * c - y * s + b[0], x * s + y * c + b[1], z + b[2]]
    })
}

/// The footprint: corners 0..3 in x and y (counter-clockwise), in f64.
pub fn footprint(b: &Box7) -> [[f64; 2]; 4] {
    let c = corners(b);
    std::array::from_fn(|i| [c[i][0] as f64, c[i][1] as f64])
}

fn area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// The area shared by two convex polygons (Sutherland-Hodgman: one clipped by each edge of the
/// other, both made counter-clockwise).
pub fn intersection_area(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    let ccw = |p: &[[f64; 2]]| -> Vec<[f64; 2]> {
        let mut v = p.to_vec();
        if area(&v) < 0.0 {
            v.reverse();
        }
        v
    };
    let clip = ccw(b);
    let mut poly = ccw(a);
    for i in 0..clip.len() {
        if poly.is_empty() {
            break;
        }
        let (p, q) = (clip[i], clip[(i + 1) % clip.len()]);
        let side = |v: [f64; 2]| (q[0] - p[0]) * (v[1] - p[1]) - (q[1] - p[1]) * (v[0] - p[0]);
        let mut out = Vec::with_capacity(poly.len() + 2);
        for j in 0..poly.len() {
            let (cur, next) = (poly[j], poly[(j + 1) % poly.len()]);
            let (sc, sn) = (side(cur), side(next));
            if sc >= 0.0 {
                out.push(cur);
            }
            if (sc >= 0.0) != (sn >= 0.0) {
                let t = sc / (sc - sn);
                out.push([
                    cur[0] + t * (next[0] - cur[0]),
                    cur[1] + t * (next[1] - cur[1]),
                ]);
            }
        }
        poly = out;
    }
    if poly.len() < 3 {
        0.0
    } else {
        area(&poly).abs()
    }
}

/// BEV IoU of two footprints (0 when both are degenerate).
pub fn bev_iou(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    let inter = intersection_area(a, b);
    let union = area(a).abs() + area(b).abs() - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Indices into `scores` kept by rotated NMS, best first: the best [`NMS_TOP`] by a stable
/// descending sort (ties: the lower index first), each suppressing later ones with IoU above
/// `threshold` (compared in f32, as HEAL's array is).
pub fn nms(footprints: &[[[f64; 2]; 4]], scores: &[f32], threshold: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order.truncate(NMS_TOP);
    let mut alive = vec![true; order.len()];
    let mut pick = Vec::new();
    for i in 0..order.len() {
        if !alive[i] {
            continue;
        }
        pick.push(order[i]);
        for j in i + 1..order.len() {
            if alive[j]
                && (bev_iou(&footprints[order[i]], &footprints[order[j]]) as f32) > threshold as f32
            {
                alive[j] = false;
            }
        }
    }
    pick
}

/// The heads' maps to detections (HEAL's post_process at batch 1, the ego alone).
pub fn postprocess(p: &DetectionParams, anchors: &[Box7], maps: &HeadMaps) -> Detections {
    let (h, w) = p.map_size();
    let a = p.anchor_yaws_deg.len();
    let bins = p.num_bins;
    let cells = h * w;
    let mut boxes = Vec::new();
    let mut scores = Vec::new();
    let period = (2.0 * std::f64::consts::PI / bins as f64) as f32;
    let two_pi = (2.0 * std::f64::consts::PI) as f32;
    let dir_offset = p.dir_offset as f32;
    let threshold = p.score_threshold as f32;
    for cell in 0..cells {
        for k in 0..a {
            let score = sigmoid(maps.cls[k * cells + cell]);
            if score.partial_cmp(&threshold) != Some(std::cmp::Ordering::Greater) {
                continue;
            }
            let an = &anchors[cell * a + k];
            let d: [f32; 7] = std::array::from_fn(|c| maps.reg[(k * 7 + c) * cells + cell]);
            let diag = (an[4] * an[4] + an[5] * an[5]).sqrt();
            let mut b = [
                d[0] * diag + an[0],
                d[1] * diag + an[1],
                d[2] * an[3] + an[2],
                d[3].exp() * an[3],
                d[4].exp() * an[4],
                d[5].exp() * an[5],
                d[6] + an[6],
            ];
            // the direction bin: the first maximum
            let mut label = 0;
            for bin in 1..bins {
                if maps.dir[(k * bins + bin) * cells + cell]
                    > maps.dir[(k * bins + label) * cells + cell]
                {
                    label = bin;
                }
            }
            let rot = limit_period(b[6] - dir_offset, 0.0, period);
            b[6] = limit_period(rot + dir_offset + period * label as f32, 0.5, two_pi);
            boxes.push(b);
            scores.push(score);
        }
    }
    // the size and z filters on the corners
    let keep: Vec<usize> = (0..boxes.len())
        .filter(|&i| {
            let c = corners(&boxes[i]);
            let ext = |k: usize| {
                let (lo, hi) = c
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(v[k]), hi.max(v[k]))
                    });
                (lo, hi)
            };
            let (x0, x1) = ext(0);
            let (y0, y1) = ext(1);
            let (z0, z1) = ext(2);
            // HEAL's filter tests the y extent twice (once for "z", as a truth value)
            x1 - x0 <= MAX_EXTENT
                && y1 - y0 <= MAX_EXTENT
                && y1 - y0 != 0.0
                && z0 >= Z_RANGE[0]
                && z1 <= Z_RANGE[1]
        })
        .collect();
    let boxes: Vec<Box7> = keep.iter().map(|&i| boxes[i]).collect();
    let scores: Vec<f32> = keep.iter().map(|&i| scores[i]).collect();
    let prints: Vec<_> = boxes.iter().map(footprint).collect();
    let mut out = Detections::default();
    for i in nms(&prints, &scores, p.nms_thresh) {
        let g = &p.gt_range;
        let inside = corners(&boxes[i])
            .iter()
            .all(|c| (0..3).all(|k| c[k] as f64 >= g[k] && c[k] as f64 <= g[k + 3]));
        if inside {
            out.boxes.push(boxes[i]);
            out.scores.push(scores[i]);
        }
    }
    out
}

/// The truth boxes the evaluation counts: all 8 corners inside the range in x and y (no z
/// test, unlike the predictions), compared in f32 as the official code does.
pub fn countable_truth(p: &DetectionParams, truth: &[Box7]) -> Vec<Box7> {
    let g = p.gt_range.map(|v| v as f32);
    truth
        .iter()
        .filter(|b| {
            corners(b)
                .iter()
                .all(|c| c[0] >= g[0] && c[0] <= g[3] && c[1] >= g[1] && c[1] <= g[4])
        })
        .copied()
        .collect()
}

/// OpenCOOD's per-frame true / false positives and the AP over the frames, per threshold.
#[derive(Clone, Debug)]
pub struct ApAccumulator {
    thresholds: Vec<f64>,
    /// Per threshold: (score, true positive) of every detection, and the truth count.
    hits: Vec<Vec<(f32, bool)>>,
    truth: Vec<usize>,
}

impl Default for ApAccumulator {
    fn default() -> Self {
        Self::new(&AP_THRESHOLDS)
    }
}

impl ApAccumulator {
    pub fn new(thresholds: &[f64]) -> Self {
        ApAccumulator {
            thresholds: thresholds.to_vec(),
            hits: vec![Vec::new(); thresholds.len()],
            truth: vec![0; thresholds.len()],
        }
    }

    pub fn thresholds(&self) -> &[f64] {
        &self.thresholds
    }

    /// One frame: detections by any order (sorted here, stably, by descending score), each
    /// matched greedily to the remaining truth of the highest IoU when it reaches the
    /// threshold (IoU in f32, >=).
    pub fn add(&mut self, det: &Detections, truth: &[Box7]) {
        let prints: Vec<_> = det.boxes.iter().map(footprint).collect();
        let truth_prints: Vec<_> = truth.iter().map(footprint).collect();
        let mut order: Vec<usize> = (0..det.scores.len()).collect();
        order.sort_by(|&a, &b| det.scores[b].total_cmp(&det.scores[a]));
        for (t, &threshold) in self.thresholds.iter().enumerate() {
            self.truth[t] += truth.len();
            let mut remaining: Vec<usize> = (0..truth.len()).collect();
            for &i in &order {
                let best = remaining
                    .iter()
                    .enumerate()
                    .map(|(r, &g)| (r, bev_iou(&prints[i], &truth_prints[g]) as f32))
                    .fold(None, |acc: Option<(usize, f32)>, (r, v)| match acc {
                        Some((_, m)) if m >= v => acc,
                        _ => Some((r, v)),
                    });
                let hit = matches!(best, Some((_, v)) if v as f64 >= threshold as f32 as f64);
                if hit {
                    remaining.remove(best.unwrap().0);
                }
                self.hits[t].push((det.scores[i], hit));
            }
        }
    }

    /// AP at threshold index `t`: None when no truth was seen.
    pub fn ap(&self, t: usize) -> Option<f64> {
        let gt = self.truth[t];
        if gt == 0 {
            return None;
        }
        let mut hits = self.hits[t].clone();
        hits.sort_by(|a, b| b.0.total_cmp(&a.0));
        let (mut tp, mut fp) = (0usize, 0usize);
        let mut rec = Vec::with_capacity(hits.len());
        let mut prec = Vec::with_capacity(hits.len());
        for (_, hit) in hits {
            if hit {
                tp += 1;
            } else {
                fp += 1;
            }
            rec.push(tp as f64 / gt as f64);
            prec.push(tp as f64 / (tp + fp) as f64);
        }
        Some(voc_ap(&rec, &prec))
    }
}

/// VOC all-point AP: precision made monotone from the right, summed over the recall steps.
pub fn voc_ap(rec: &[f64], prec: &[f64]) -> f64 {
    let mrec: Vec<f64> = std::iter::once(0.0)
        .chain(rec.iter().copied())
        .chain([1.0])
        .collect();
    let mut mpre: Vec<f64> = std::iter::once(0.0)
        .chain(prec.iter().copied())
        .chain([0.0])
        .collect();
    for i in (0..mpre.len() - 1).rev() {
        mpre[i] = mpre[i].max(mpre[i + 1]);
    }
    (1..mrec.len())
        .filter(|&i| mrec[i] != mrec[i - 1])
        .map(|i| (mrec[i] - mrec[i - 1]) * mpre[i])
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: f32, y: f32) -> Box7 {
        [x, y, -1.0, 1.5, 1.8, 4.0, 0.0]
    }

    #[test]
    fn iou_of_known_overlaps() {
        let a = footprint(&b(0.0, 0.0));
        assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-12);
        // shifted half a length: 2 x 1.8 shared of 6 x 1.8
        assert!((bev_iou(&a, &footprint(&b(2.0, 0.0))) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(bev_iou(&a, &footprint(&b(10.0, 0.0))), 0.0);
        // a quarter turn of a 4 x 1.8 box about its centre: 1.8 x 1.8 shared
        let mut t = b(0.0, 0.0);
        t[6] = std::f32::consts::FRAC_PI_2;
        let want = 1.8 * 1.8 / (2.0 * 4.0 * 1.8 - 1.8 * 1.8);
        assert!((bev_iou(&a, &footprint(&t)) - want).abs() < 1e-6);
        // a square turned 45 degrees inside a larger one: the octagon's area
        let sq = |s: f32, yaw: f32| footprint(&[0.0, 0.0, 0.0, 1.0, s, s, yaw]);
        let inter = intersection_area(&sq(2.0, 0.0), &sq(2.0, std::f32::consts::FRAC_PI_4));
        assert!((inter - 8.0 * (2f64.sqrt() - 1.0)).abs() < 1e-5, "{inter}");
    }

    #[test]
    fn known_ap() {
        // two truths; by score a hit, a miss, a hit: AP = 0.5 x 1 + 0.5 x 2/3
        let mut acc = ApAccumulator::new(&[0.5]);
        let det = Detections {
            boxes: vec![b(10.1, 0.0), b(30.0, 0.0), b(0.2, 0.1)],
            scores: vec![0.9, 0.8, 0.7],
        };
        acc.add(&det, &[b(0.0, 0.0), b(10.0, 0.0)]);
        assert!((acc.ap(0).unwrap() - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-12);
        // a duplicate is a false positive; frames accumulate
        let mut acc = ApAccumulator::new(&[0.3, 0.7]);
        acc.add(
            &Detections {
                boxes: vec![b(0.0, 0.0), b(0.1, 0.0)],
                scores: vec![0.6, 0.9],
            },
            &[b(0.0, 0.0)],
        );
        acc.add(&Detections::default(), &[b(5.0, 5.0)]);
        assert_eq!(acc.ap(0), Some(0.5));
        assert_eq!(acc.ap(1), Some(0.5));
        assert_eq!(ApAccumulator::default().ap(0), None);
    }

    #[test]
    fn nms_suppresses_the_weaker_overlap_and_keeps_order() {
        let prints = [
            footprint(&b(0.0, 0.0)),
            footprint(&b(0.5, 0.0)),
            footprint(&b(9.0, 0.0)),
        ];
        assert_eq!(nms(&prints, &[0.5, 0.9, 0.7], 0.15), vec![1, 2]);
        // ties: the lower index first
        assert_eq!(nms(&prints[..1].repeat(2), &[0.5, 0.5], 0.15), vec![0]);
    }

    #[test]
    fn limit_period_as_heal() {
        assert!(
            (limit_period(4.0, 0.5, std::f32::consts::TAU) - (4.0 - std::f32::consts::TAU)).abs()
                < 1e-6
        );
        assert_eq!(limit_period(0.5, 0.0, std::f32::consts::PI), 0.5);
    }
}
