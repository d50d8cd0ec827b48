//! FAX, CoBEVT's cross-view transformer (`fax.*`), as the official `FAXModule` runs it
//! (docs/numerics.md section 7): from a learned BEV prior, per level a CrossViewSwapAttention
//! (`cross_view`), its Bottlenecks and a downsample (`bottleneck`); then self-attention over the
//! last BEV map (`self_attn`). The modules here follow the weights' own structure, each with a
//! `load` (its tensors, from its prefix) and a GPU form whose `record` follows the official
//! forward line by line.
//!
//! Layouts: convs run channel-first ([cams or 1, C, h*w]), attention and MLPs token-major
//! ([rows, C]); transposes move between them. The camera geometry (each feature cell's ray, the
//! camera centres' embedding) is `crate::camera`'s, computed on the host in f64 per frame.

mod bottleneck;
mod cross_view;
mod self_attn;

use nalgebra::{Matrix3, Matrix4};

use crate::camera::level_geometry;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule, Tensor};
use crate::model::{FaxConfig, Weights};

use bottleneck::{Bottleneck, BottleneckGpu, Downsample, DownsampleGpu};
use cross_view::{CrossViewSwapAttention, CrossViewSwapAttentionGpu};
use self_attn::{SelfAttention, SelfAttentionGpu};

/// One level of FAX: its cross-view attention, then its Bottlenecks and (but the last) a
/// downsample, as `FAXModule.forward`'s loop body.
struct Level {
    cross_view: CrossViewSwapAttention,
    layers: Vec<Bottleneck>,
    downsample: Option<Downsample>,
}

pub struct FaxWeights {
    pub config: FaxConfig,
    /// The ResNet levels FAX reads: (channels, (h, w)).
    pub levels_in: Vec<(usize, (usize, usize))>,
    /// `bev_embedding.learned_features` [d, H0, W0].
    prior: Vec<f32>,
    levels: Vec<Level>,
    self_attn: SelfAttention,
}

impl FaxWeights {
    /// The floats per camera of level `i`'s centres buffer: the centre's embedding (d), and
    /// its projection by the first attention's `to_q` where the level projects its queries.
    pub fn centre_width(&self, i: usize) -> usize {
        let d = self.config.dim[0];
        let cv = &self.config.cross_view;
        if self.levels[i].cross_view.projects_queries() {
            d + cv.heads[i] * cv.dim_head[i]
        } else {
            d
        }
    }

    pub fn load(w: &Weights) -> Result<Self> {
        let (Some(enc), Some(cfg)) = (&w.config.encoder, &w.config.fax) else {
            return Err(Error::Config(
                "the model has no camera encoder (no `encoder` / `fax` config)".into(),
            ));
        };
        let vb = w.vb().pp("fax");
        let levels_in = super::resnet::picked_levels(enc);
        let d = cfg.dim[0];
        let (bh0, bw0) = cfg.bev_size(0);
        let prior = vb
            .pp("bev_embedding")
            .f32("learned_features", &[d, bh0, bw0])?;
        let mut levels = Vec::new();
        for (i, &level_in) in levels_in.iter().enumerate() {
            let layers = (0..cfg.middle[i])
                .map(|j| Bottleneck::load(&vb.pp("layers").pp(i).pp(j), d))
                .collect::<Result<Vec<_>>>()?;
            let last = i + 1 == levels_in.len();
            levels.push(Level {
                cross_view: CrossViewSwapAttention::load(
                    &vb.pp("cross_views").pp(i),
                    cfg,
                    i,
                    level_in,
                )?,
                layers,
                downsample: if last {
                    None
                } else {
                    Some(Downsample::load(
                        &vb.pp("downsample_layers").pp(i).pp(0),
                        d,
                    )?)
                },
            });
        }
        Ok(FaxWeights {
            config: cfg.clone(),
            levels_in,
            prior,
            levels,
            self_attn: SelfAttention::load(&vb.pp("self_attn"), cfg)?,
        })
    }
}

/// FAX on the GPU for one agent's `cams` cameras, reading the ResNet levels' maps.
pub struct FaxGpu {
    pub schedule: Schedule,
    /// The agent's BEV map [d, H, W].
    pub output: wgpu::Buffer,
    /// Per level: the rays [cams, h*w, 4] and the camera centres' embedding [cams, d], written
    /// per frame from [`FaxGpu::geometry`].
    rays: Vec<Tensor>,
    centres: Vec<Tensor>,
    cams: usize,
}

impl FaxGpu {
    /// `features`: ResNet's picked levels, channel-blocked [cams, C, h, w].
    pub fn new(ctx: &GpuContext, w: &FaxWeights, cams: usize, features: &[Tensor]) -> Result<Self> {
        let cfg = &w.config;
        let d = cfg.dim[0];
        let mut s = Schedule::new();
        let (mut rays, mut centres) = (Vec::new(), Vec::new());
        // x = self.bev_embedding.get_prior()
        let mut bev = cfg.bev_size(0);
        let mut x = ctx.tensor_from(
            "fax.bev_embedding.learned_features",
            &[d, bev.0, bev.1],
            &w.prior,
        );
        for (i, level) in w.levels.iter().enumerate() {
            let (_, (fh, fw)) = w.levels_in[i];
            let ray = ctx.tensor(&format!("fax.cross_views.{i}.rays"), &[cams, fh * fw, 4]);
            // The centres' embedding [cams, d], then (where the level projects its queries) its
            // projection [cams, inner].
            let centre = ctx.tensor(
                &format!("fax.cross_views.{i}.centres"),
                &[cams * w.centre_width(i)],
            );
            // x = cross_view(i, x, self.bev_embedding, feature, I_inv, E_inv)
            let cross_view =
                CrossViewSwapAttentionGpu::new(ctx, &level.cross_view, cfg, cams, bev)?;
            x = cross_view.record(ctx, &mut s, &x, &features[i], (&ray, &centre))?;
            // x = layer(x)
            for (j, b) in level.layers.iter().enumerate() {
                BottleneckGpu::new(ctx, b, i, j, bev)?.record(ctx, &mut s, &x)?;
            }
            // x = downsample_layer(x)
            if let Some(down) = &level.downsample {
                let (next, size) = DownsampleGpu::new(ctx, down, i, bev).record(ctx, &mut s, &x)?;
                x = next;
                bev = size;
            }
            rays.push(ray);
            centres.push(centre);
        }
        // x = self.self_attn(x)
        let output = SelfAttentionGpu::new(ctx, &w.self_attn, cfg, bev).record(ctx, &mut s, &x)?;
        Ok(FaxGpu {
            schedule: s,
            output: output.buffer().clone(),
            rays,
            centres,
            cams,
        })
    }

    /// One agent's camera geometry per level: each feature cell's ray [cams, h*w, 4] and the
    /// camera centres' embedding [cams, d], from intrinsics (inverted here, in f64) and
    /// camera-to-vehicle extrinsics.
    pub fn geometry(
        &self,
        w: &FaxWeights,
        intrinsics: &[Matrix3<f64>],
        extrinsics: &[Matrix4<f64>],
    ) -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
        if intrinsics.len() != self.cams || extrinsics.len() != self.cams {
            return Err(Error::Scene(format!(
                "{} cameras given, the encoder was built for {}",
                intrinsics.len(),
                self.cams
            )));
        }
        let cfg = &w.config;
        let image = (cfg.cross_view.image_height, cfg.cross_view.image_width);
        let d = cfg.dim[0];
        w.levels
            .iter()
            .zip(&w.levels_in)
            .map(|(level, &(_, feat))| {
                let cam_embed = level.cross_view.cam_embed();
                let (rays, mut centres) =
                    level_geometry(intrinsics, extrinsics, (feat, image), cam_embed, d)
                        .ok_or_else(|| Error::Scene("a singular intrinsic matrix".into()))?;
                if let Some(wg) = level.cross_view.query_projection() {
                    let projected = crate::ops::fax::project_rows(&centres, wg, d);
                    centres.extend(projected);
                }
                Ok((rays, centres))
            })
            .collect()
    }

    /// Level `i`'s ray buffer, which the encoder fills per agent.
    pub fn rays(&self, i: usize) -> &wgpu::Buffer {
        self.rays[i].buffer()
    }

    pub fn centres(&self, i: usize) -> &wgpu::Buffer {
        self.centres[i].buffer()
    }
}
