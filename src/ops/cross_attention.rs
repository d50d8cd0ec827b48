//! FAX's cross-view attention (`shaders/cross_attention.wgsl`): BEV query windows against the
//! keys of every camera in the paired image window or grid cell, averaged over the query's
//! cameras, and its CPU reference.

use super::kernels::{choose_measured, subgroup_size, Candidate};
use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

/// Sizes of one cross-attention; see the shader for the layouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CrossShape {
    pub agents: usize,
    /// Query copies per BEV cell (the cameras at FAX level 0, else 1), averaged.
    pub q_cams: usize,
    /// Cameras whose keys every query sees.
    pub k_cams: usize,
    pub heads: usize,
    pub dim_head: usize,
    pub bev: (usize, usize),
    pub q_win: (usize, usize),
    pub feat: (usize, usize),
    pub k_win: (usize, usize),
    /// Keys grid-partitioned (dilated) rather than in windows.
    pub grid: bool,
}

impl CrossShape {
    /// Windows must tile both maps and pair one to one (the official code asserts the counts).
    pub fn check(&self) -> std::result::Result<(), String> {
        let (bh, bw) = self.bev;
        let (fh, fw) = self.feat;
        let tiles = |n: usize, w: usize| w > 0 && n.is_multiple_of(w);
        if !(tiles(bh, self.q_win.0) && tiles(bw, self.q_win.1)) {
            return Err(format!(
                "query windows {:?} do not tile the {bh} x {bw} BEV map",
                self.q_win
            ));
        }
        if !(tiles(fh, self.k_win.0) && tiles(fw, self.k_win.1)) {
            return Err(format!(
                "key windows {:?} do not tile the {fh} x {fw} image features (padded features are not supported)",
                self.k_win
            ));
        }
        let q = (bh / self.q_win.0) * (bw / self.q_win.1);
        let k = (fh / self.k_win.0) * (fw / self.k_win.1);
        if q != k {
            return Err(format!("{q} query windows against {k} key windows"));
        }
        if !self.dim_head.is_multiple_of(4) || self.dim_head > 64 {
            return Err(format!(
                "dim_head {} must be a multiple of 4, at most 64",
                self.dim_head
            ));
        }
        Ok(())
    }

    /// The key cell (row, column) of key `i, j` of the window paired with BEV cell (y, x).
    pub fn key_cell(&self, (y, x): (usize, usize), (i, j): (usize, usize)) -> (usize, usize) {
        let window = (y / self.q_win.0) * (self.bev.1 / self.q_win.1) + x / self.q_win.1;
        let windows_w = self.feat.1 / self.k_win.1;
        let (kx, ky) = (window / windows_w, window % windows_w);
        if self.grid {
            (
                i * (self.feat.0 / self.k_win.0) + kx,
                j * (self.feat.1 / self.k_win.1) + ky,
            )
        } else {
            (kx * self.k_win.0 + i, ky * self.k_win.1 + j)
        }
    }
}

/// Query rows a lane of the subgroup kernel takes (its QPL; whole cells, so `q_cams` divides
/// it), and keys it scores a block (KB).
const QUERIES_PER_LANE: usize = 4;
const KEYS_PER_BLOCK: usize = 8;

crate::kernel_params! {
    struct Params {
        agents: u32,
        q_cams: u32,
        k_cams: u32,
        heads: u32,
        bev_height: u32,
        bev_width: u32,
        q_win_h: u32,
        q_win_w: u32,
        feat_height: u32,
        feat_width: u32,
        k_win_h: u32,
        k_win_w: u32,
        grid: u32,
        scale: f32,
        // cross_attention_subgroup.wgsl's QPL and DH4, as run-time trip counts
        queries_per_lane: u32,
        dim4: u32,
    }
}

/// The kernels that can run `s` on `ctx`: each key loaded once per subgroup (where a head's
/// vec4s fit the lanes and a lane's query rows hold whole cells), and the portable one.
pub fn candidates(ctx: &GpuContext, s: CrossShape) -> Vec<Candidate> {
    let mut list = Vec::new();
    if let Some(sg) = subgroup_size(ctx).filter(|&sg| {
        s.dim_head / 4 <= sg as usize && s.q_cams > 0 && QUERIES_PER_LANE.is_multiple_of(s.q_cams)
    }) {
        list.push(Candidate::subgroup(
            ShaderSource::CROSS_ATTENTION_SUBGROUP.name,
            sg,
        ));
    }
    list.push(Candidate::portable(ShaderSource::CROSS_ATTENTION.name));
    list
}

pub fn cross_attention(
    ctx: &GpuContext,
    label: &str,
    s: CrossShape,
    (q, k, v): (&Tensor, &Tensor, &Tensor),
    out: &Tensor,
) -> Result<Step> {
    s.check()
        .map_err(|why| crate::error::Error::Kernel(format!("{label}: {why}")))?;
    let inner = s.heads * s.dim_head;
    let (cells, keys) = (s.bev.0 * s.bev.1, s.feat.0 * s.feat.1);
    q.expect_len(label, "q", s.agents * s.q_cams * cells * inner)?;
    k.expect_len(label, "k", s.agents * s.k_cams * keys * inner)?;
    v.expect_len(label, "v", s.agents * s.k_cams * keys * inner)?;
    out.expect_len(label, "out", s.agents * cells * inner)?;
    let (q, k, v, out) = (q.buffer(), k.buffer(), v.buffer(), out.buffer());
    let params = Params {
        agents: s.agents as u32,
        q_cams: s.q_cams as u32,
        k_cams: s.k_cams as u32,
        heads: s.heads as u32,
        bev_height: s.bev.0 as u32,
        bev_width: s.bev.1 as u32,
        q_win_h: s.q_win.0 as u32,
        q_win_w: s.q_win.1 as u32,
        feat_height: s.feat.0 as u32,
        feat_width: s.feat.1 as u32,
        k_win_h: s.k_win.0 as u32,
        k_win_w: s.k_win.1 as u32,
        grid: s.grid as u32,
        scale: (s.dim_head as f32).powf(-0.5),
        queries_per_lane: QUERIES_PER_LANE as u32,
        dim4: (s.dim_head / 4) as u32,
    };
    let dh4 = s.dim_head / 4;
    choose_measured(
        ctx,
        "cross_attention",
        &format!("{s:?}"),
        &candidates(ctx, s),
        |kernel, _trial| {
            if let Some(sg) = kernel.subgroup {
                // QUERIES_PER_LANE query rows a lane: that / q_cams cells with all their cameras.
                let cells_per_group = sg as usize * QUERIES_PER_LANE / s.q_cams;
                let per_window = s.q_win.0 * s.q_win.1;
                let windows = (s.bev.0 / s.q_win.0) * (s.bev.1 / s.q_win.1);
                return Step::build(
                    ctx,
                    label,
                    &ShaderSource::CROSS_ATTENTION_SUBGROUP,
                    &Defines::new()
                        .set("SG", sg)
                        .set("DH4", dh4)
                        .set("QPL", QUERIES_PER_LANE)
                        .set("KB", KEYS_PER_BLOCK)
                        .set("QC", s.q_cams)
                        .set("CPL", QUERIES_PER_LANE / s.q_cams),
                    &params,
                    &[("q", q), ("k", k), ("v", v), ("out", out)],
                    [
                        per_window.div_ceil(cells_per_group) as u32,
                        s.heads as u32,
                        (s.agents * windows) as u32,
                    ],
                );
            }
            Step::build(
                ctx,
                label,
                &ShaderSource::CROSS_ATTENTION,
                &Defines::new().set("DH4", s.dim_head / 4),
                &params,
                &[("q", q), ("k", k), ("v", v), ("out", out)],
                [
                    (s.bev.0 * s.bev.1).div_ceil(64) as u32,
                    s.heads as u32,
                    s.agents as u32,
                ],
            )
        },
    )
    // Every query copy against its window's keys of every camera, scores and values.
    .map(|step| {
        let queries = s.agents * s.q_cams * cells;
        let keys = s.k_cams * s.k_win.0 * s.k_win.1;
        step.with_flops((4 * queries * keys * inner) as u64)
    })
}

/// CPU reference, in f64, with the softmax written out.
pub fn cross_attention_ref(s: CrossShape, q: &[f32], k: &[f32], v: &[f32]) -> Vec<f32> {
    let (bh, bw) = s.bev;
    let cells = bh * bw;
    let feat_area = s.feat.0 * s.feat.1;
    let row = s.heads * s.dim_head;
    let scale = (s.dim_head as f64).powf(-0.5);
    let mut out = vec![0.0f32; s.agents * cells * row];
    for a in 0..s.agents {
        for cell in 0..cells {
            for h in 0..s.heads {
                let mut total = vec![0.0f64; s.dim_head];
                for cq in 0..s.q_cams {
                    let qr = &q[((a * s.q_cams + cq) * cells + cell) * row + h * s.dim_head..]
                        [..s.dim_head];
                    let mut keys = Vec::new();
                    for c in 0..s.k_cams {
                        for i in 0..s.k_win.0 {
                            for j in 0..s.k_win.1 {
                                let (r, col) = s.key_cell((cell / bw, cell % bw), (i, j));
                                keys.push(
                                    ((a * s.k_cams + c) * feat_area + r * s.feat.1 + col) * row
                                        + h * s.dim_head,
                                );
                            }
                        }
                    }
                    let scores: Vec<f64> = keys
                        .iter()
                        .map(|&kb| {
                            scale
                                * (0..s.dim_head)
                                    .map(|d| qr[d] as f64 * k[kb + d] as f64)
                                    .sum::<f64>()
                        })
                        .collect();
                    let m = scores.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = scores.iter().map(|x| (x - m).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    for (kb, w) in keys.iter().zip(&e) {
                        for d in 0..s.dim_head {
                            total[d] += w / sum * v[kb + d] as f64;
                        }
                    }
                }
                for d in 0..s.dim_head {
                    out[(a * cells + cell) * row + h * s.dim_head + d] =
                        (total[d] / s.q_cams as f64) as f32;
                }
            }
        }
    }
    out
}
