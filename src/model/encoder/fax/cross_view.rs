//! One level's `CrossViewSwapAttention` (`fax.cross_views.{i}`): the BEV map attends to every
//! camera's image features through window cross-attention (`cross_win_attend_1`) and then
//! grid cross-attention over dilated image cells (`cross_win_attend_2`), each followed by a
//! pre-norm MLP, then a post-LayerNorm.

use crate::camera::{bev_grid, BevPlane};
use crate::error::Result;
use crate::gpu::{GpuContext, Layout, Schedule, Tensor};
use crate::model::layers::{
    BatchNorm, Conv2d, Conv2dGpu, LayerNorm, LayerNormGpu, Linear, LinearGpu,
};
use crate::model::weights::Vb;
use crate::model::FaxConfig;
use crate::ops::conv2d::Conv2dFlags;
use crate::ops::cross_attention::{cross_attention, CrossShape};
use crate::ops::fax::{
    bev_embed_table, bev_query_proj, bev_query_proj_tables, bn_relu, camera_embed, embed_weights,
    w_gamma, EmbedInputs, EmbedShape,
};
use crate::ops::gemm::{Activation, Epilogue};
use crate::ops::transpose::transpose;

/// `nn.Sequential(BatchNorm2d(C), ReLU, Conv2d(C, d, 1, bias=False))`: the image features'
/// key (`feature_proj`) and value (`feature_linear`) projections.
struct FeatureProjection {
    /// The module's name (`...feature_proj`, `...feature_linear`).
    name: String,
    bn: BatchNorm,
    conv: Conv2d,
}

impl FeatureProjection {
    fn load(vb: &Vb, c_feat: usize, d: usize) -> Result<Self> {
        Ok(FeatureProjection {
            name: vb.prefix().to_string(),
            bn: BatchNorm::load(&vb.pp(0), c_feat)?,
            conv: Conv2d::load(&vb.pp(2), (c_feat, d), (1, 1, 0), false)?,
        })
    }
}

/// `CrossWinAttention`: `to_q`, `to_k`, `to_v` (each a LayerNorm then a linear layer) and
/// `proj`.
struct CrossWinAttention {
    to_q: (LayerNorm, Linear),
    to_k: (LayerNorm, Linear),
    to_v: (LayerNorm, Linear),
    proj: Linear,
}

impl CrossWinAttention {
    fn load(vb: &Vb, d: usize, inner: usize, qkv_bias: bool) -> Result<Self> {
        let norm_linear = |name: &str| -> Result<(LayerNorm, Linear)> {
            let vb = vb.pp(name);
            Ok((
                LayerNorm::load(&vb.pp(0), d)?,
                Linear::load(&vb.pp(1), inner, d, qkv_bias)?,
            ))
        };
        Ok(CrossWinAttention {
            to_q: norm_linear("to_q")?,
            to_k: norm_linear("to_k")?,
            to_v: norm_linear("to_v")?,
            proj: Linear::load(&vb.pp("proj"), d, inner, true)?,
        })
    }
}

/// `nn.Sequential(Linear(d, 2d), GELU, Linear(2d, d))`.
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(vb: &Vb, d: usize) -> Result<Self> {
        Ok(Mlp {
            fc1: Linear::load(&vb.pp(0), 2 * d, d, true)?,
            fc2: Linear::load(&vb.pp(2), d, 2 * d, true)?,
        })
    }
}

pub(super) struct CrossViewSwapAttention {
    level: usize,
    /// The image features' channels and size (ResNet's picked level).
    c_feat: usize,
    feat: (usize, usize),
    /// `feature_proj`: absent with `no_image_features` (the keys are the embedding alone).
    feature_proj: Option<FeatureProjection>,
    feature_linear: FeatureProjection,
    /// `bev_embed` (Conv2d(2, d, 1)) where the level's `bev_embedding_flag` is set.
    bev_embed: Option<Conv2d>,
    img_embed: Conv2d,
    cam_embed: Conv2d,
    cross_win_attend: [CrossWinAttention; 2],
    /// `W gamma` of the first attention's `to_q` where the level has `bev_embed`: its to_q
    /// runs as `ops::fax::bev_query_proj`, whose inputs are all projected by it.
    w_gamma: Option<Vec<f32>>,
    prenorm: [LayerNorm; 2],
    mlp: [Mlp; 2],
    postnorm: LayerNorm,
}

impl CrossViewSwapAttention {
    pub(super) fn load(
        vb: &Vb,
        cfg: &FaxConfig,
        i: usize,
        (c_feat, feat): (usize, (usize, usize)),
    ) -> Result<Self> {
        let d = cfg.dim[0];
        let inner = cfg.cross_view.heads[i] * cfg.cross_view.dim_head[i];
        let qkv_bias = cfg.cross_view.qkv_bias;
        let cross_win_attend = [
            CrossWinAttention::load(&vb.pp("cross_win_attend_1"), d, inner, qkv_bias)?,
            CrossWinAttention::load(&vb.pp("cross_win_attend_2"), d, inner, qkv_bias)?,
        ];
        let bev_embed = if cfg.cross_view_swap.bev_embedding_flag[i] {
            Some(Conv2d::load(&vb.pp("bev_embed"), (2, d), (1, 1, 0), true)?)
        } else {
            None
        };
        let w_gamma = bev_embed.as_ref().map(|_| {
            let (norm, linear) = &cross_win_attend[0].to_q;
            w_gamma(&linear.weight.to_f32(), &norm.gamma)
        });
        Ok(CrossViewSwapAttention {
            level: i,
            c_feat,
            feat,
            feature_proj: if cfg.cross_view.no_image_features {
                None
            } else {
                Some(FeatureProjection::load(&vb.pp("feature_proj"), c_feat, d)?)
            },
            feature_linear: FeatureProjection::load(&vb.pp("feature_linear"), c_feat, d)?,
            bev_embed,
            img_embed: Conv2d::load(&vb.pp("img_embed"), (4, d), (1, 1, 0), false)?,
            cam_embed: Conv2d::load(&vb.pp("cam_embed"), (4, d), (1, 1, 0), false)?,
            cross_win_attend,
            w_gamma,
            prenorm: [
                LayerNorm::load(&vb.pp("prenorm_1"), d)?,
                LayerNorm::load(&vb.pp("prenorm_2"), d)?,
            ],
            mlp: [
                Mlp::load(&vb.pp("mlp_1"), d)?,
                Mlp::load(&vb.pp("mlp_2"), d)?,
            ],
            postnorm: LayerNorm::load(&vb.pp("postnorm"), d)?,
        })
    }

    /// Whether the first attention's `to_q` runs as `ops::fax::bev_query_proj` (see
    /// [`CrossViewSwapAttention::query_projection`]).
    pub(super) fn projects_queries(&self) -> bool {
        self.w_gamma.is_some()
    }

    /// `cam_embed`'s weight [d, 4]: the host embeds the camera centres with it.
    pub(super) fn cam_embed(&self) -> &[f32] {
        &self.cam_embed.weight
    }

    /// Where the level has BEV queries per camera (`bev_embed`), its first attention's `to_q`
    /// runs as `ops::fax::bev_query_proj`, which takes the cameras' embeddings projected by
    /// `W gamma` [inner, d] (`to_q`'s linear weight, each input scaled by its LayerNorm's):
    /// that product, made at load.
    pub(super) fn query_projection(&self) -> Option<&[f32]> {
        self.w_gamma.as_deref()
    }
}

/// A [`FeatureProjection`] on the GPU: the BatchNorm as (scale, shift), the 1x1 conv.
struct FeatureProjectionGpu {
    /// The module's name (`feature_proj`, `feature_linear`).
    name: String,
    scale_shift: (Tensor, Tensor),
    conv: Conv2dGpu,
    /// The image features it projects: cameras and size.
    maps: (usize, (usize, usize)),
}

impl FeatureProjectionGpu {
    fn new(ctx: &GpuContext, p: &FeatureProjection, maps: (usize, (usize, usize))) -> Self {
        let (s, t) = p.bn.affine_f32();
        let name = &p.name;
        FeatureProjectionGpu {
            name: name.to_string(),
            scale_shift: (
                ctx.tensor_from(&format!("{name}.0.scale"), &[s.len()], &s),
                ctx.tensor_from(&format!("{name}.0.shift"), &[t.len()], &t),
            ),
            conv: p.conv.upload(ctx),
            maps,
        }
    }

    /// `out (+)= Conv1x1(ReLU(BN(x)))` for `x` ResNet's channel-blocked [cams, C, h*w];
    /// `normed` holds the BatchNorm's output.
    fn record(
        &self,
        ctx: &GpuContext,
        s: &mut Schedule,
        x: &Tensor,
        normed: &Tensor,
        out: &Tensor,
        add: bool,
    ) -> Result<()> {
        let (cams, (fh, fw)) = self.maps;
        let c = self.scale_shift.0.len();
        let (scale, shift) = &self.scale_shift;
        s.push(bn_relu(
            ctx,
            &format!("{}.0", self.name),
            (cams, c, fh * fw),
            x,
            (scale, shift),
            normed,
        )?);
        s.push(self.conv.forward(
            ctx,
            (cams, (fh, fw)),
            normed,
            out,
            Conv2dFlags {
                add,
                ..Conv2dFlags::default()
            },
        )?);
        Ok(())
    }
}

struct CrossWinAttentionGpu {
    name: String,
    to_q: (LayerNormGpu, LinearGpu),
    to_k: (LayerNormGpu, LinearGpu),
    to_v: (LayerNormGpu, LinearGpu),
    proj: LinearGpu,
}

/// A level's scratch maps, shared by both attention stages.
struct Scratch {
    /// LayerNorm outputs [rows, d], sized for the most rows normed at once.
    normed: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    attended: Tensor,
    hidden: Tensor,
}

impl CrossWinAttentionGpu {
    fn new(ctx: &GpuContext, a: &CrossWinAttention, name: String) -> Self {
        let pair = |(n, l): &(LayerNorm, Linear)| (n.upload(ctx), l.upload(ctx));
        CrossWinAttentionGpu {
            name,
            to_q: pair(&a.to_q),
            to_k: pair(&a.to_k),
            to_v: pair(&a.to_v),
            proj: a.proj.upload(ctx),
        }
    }

    /// `skip += proj(mean over query cameras(attend(to_q(q), to_k(k), to_v(v))))`: the mean
    /// is taken before the projection (it is affine, the same values), and the skip (the
    /// BEV map, token-major) is the output, updated in place. A `query` of `None`: `to_q(q)`
    /// is in `scratch.q` already (`bev_query_proj`).
    fn record(
        &self,
        ctx: &GpuContext,
        s: &mut Schedule,
        scratch: &Scratch,
        (query, key, value): (Option<&Tensor>, &Tensor, &Tensor),
        shape: CrossShape,
        skip: &Tensor,
    ) -> Result<()> {
        let inner = shape.heads * shape.dim_head;
        let d = skip.shape()[1];
        let norm_linear =
            |s: &mut Schedule, (n, l): &(LayerNormGpu, LinearGpu), x: &Tensor, out: &Tensor| {
                let rows = x.len() / d;
                let normed = scratch.normed.view(&[rows, d])?;
                s.push(n.forward(ctx, x, &normed)?);
                s.push(l.forward(ctx, &normed, &out.view(&[rows, inner])?, Epilogue::NONE)?);
                Ok::<(), crate::error::Error>(())
            };
        // q = self.to_q(q); k = self.to_k(k); v = self.to_v(v)
        if let Some(query) = query {
            norm_linear(s, &self.to_q, query, &scratch.q)?;
        }
        norm_linear(s, &self.to_k, key, &scratch.k)?;
        norm_linear(s, &self.to_v, value, &scratch.v)?;
        // a = softmax(q k^T * scale) v, averaged over the query cameras
        let q_rows = shape.q_cams * shape.bev.0 * shape.bev.1;
        s.push(cross_attention(
            ctx,
            &format!("{}.attend", self.name),
            shape,
            (&scratch.q.view(&[q_rows, inner])?, &scratch.k, &scratch.v),
            &scratch.attended,
        )?);
        // z = self.proj(a); z = z + skip
        s.push(self.proj.forward(
            ctx,
            &scratch.attended,
            skip,
            Epilogue {
                accumulate: true,
                ..Epilogue::NONE
            },
        )?);
        Ok(())
    }
}

/// `to_q` of the per-camera BEV queries as `bev_query_proj` takes it: `W gamma` (a linear
/// layer over the BEV map's cells), the table's projection and `[W gamma 1, W beta + b]`.
struct QueryProjectionGpu {
    w_gamma: LinearGpu,
    ptable: Tensor,
    affine: Tensor,
    eps: f32,
}

impl QueryProjectionGpu {
    fn new(
        ctx: &GpuContext,
        (norm, linear): &(LayerNorm, Linear),
        (table, wg): (&[f32], &[f32]),
        name: &str,
    ) -> Self {
        let d = norm.gamma.len();
        let (ptable, affine) = bev_query_proj_tables(
            table,
            (&linear.weight.to_f32(), wg),
            &norm.beta,
            linear.bias.as_deref(),
        );
        let inner = affine.len() / 2;
        let w_gamma = Linear {
            name: format!("{name}.w_gamma"),
            weight: crate::tensor::Matrix {
                out_dim: inner,
                in_dim: d,
                data: crate::tensor::TensorData::F32(wg.to_vec()),
            },
            bias: None,
        };
        QueryProjectionGpu {
            w_gamma: w_gamma.upload(ctx),
            ptable: ctx.tensor_from(
                &format!("{name}.ptable"),
                &[table.len() / d, inner],
                &ptable,
            ),
            affine: ctx.tensor_from(&format!("{name}.affine"), &[2, inner], &affine),
            eps: norm.eps,
        }
    }
}

/// A level's `CrossViewSwapAttention` on the GPU for `cams` cameras and a BEV map of `bev`.
pub(super) struct CrossViewSwapAttentionGpu {
    prefix: String,
    cams: usize,
    c_feat: usize,
    bev: (usize, usize),
    feat: (usize, usize),
    feature_proj: Option<FeatureProjectionGpu>,
    feature_linear: FeatureProjectionGpu,
    /// `bev_embed(grid)` [cells, d], computed at load ([`bev_embed_table`]), and the first
    /// attention's `to_q` of the per-camera queries made from it, where the level has one.
    w_embed: Option<(Tensor, QueryProjectionGpu)>,
    img_embed: Tensor,
    attend: [CrossWinAttentionGpu; 2],
    prenorm: [LayerNormGpu; 2],
    mlp: [(LinearGpu, LinearGpu); 2],
    postnorm: LayerNormGpu,
    heads: usize,
    dim_head: usize,
    q_win: (usize, usize),
    k_win: (usize, usize),
}

impl CrossViewSwapAttentionGpu {
    pub(super) fn new(
        ctx: &GpuContext,
        w: &CrossViewSwapAttention,
        cfg: &FaxConfig,
        cams: usize,
        bev: (usize, usize),
    ) -> Result<Self> {
        let i = w.level;
        let prefix = format!("fax.cross_views.{i}");
        let d = cfg.dim[0];
        let win = |v: &[[usize; 2]]| (v[i][0], v[i][1]);
        let embed = |c: &Conv2d, inputs: usize| {
            let laid = embed_weights(&c.folded_weight(), d, inputs);
            ctx.tensor_from(&format!("{}.weight", c.name), &[d, 4], &laid)
        };
        let plane = &cfg.bev_embedding;
        let plane = BevPlane {
            height: plane.bev_height,
            width: plane.bev_width,
            h_meters: plane.h_meters,
            w_meters: plane.w_meters,
            offset: plane.offset,
        };
        let mlp = |m: &Mlp| (m.fc1.upload(ctx), m.fc2.upload(ctx));
        Ok(CrossViewSwapAttentionGpu {
            prefix: prefix.clone(),
            cams,
            c_feat: w.c_feat,
            bev,
            feat: w.feat,
            feature_proj: w
                .feature_proj
                .as_ref()
                .map(|p| FeatureProjectionGpu::new(ctx, p, (cams, w.feat))),
            feature_linear: FeatureProjectionGpu::new(ctx, &w.feature_linear, (cams, w.feat)),
            // w_embed = self.bev_embed(world): the weights' alone, so once, here, with its
            // projection by to_q (fax.dim and heads x dim_head multiples of 4, as
            // bev_query_proj needs).
            w_embed: w
                .bev_embed
                .as_ref()
                .zip(w.query_projection())
                .map(|(c, wg)| {
                    let grid = bev_grid(&plane, cfg.bev_embedding.upsample_scales[i]);
                    let table = bev_embed_table(&c.folded_weight(), &c.bias_or_zeros(), &grid, d);
                    let q = QueryProjectionGpu::new(
                        ctx,
                        &w.cross_win_attend[0].to_q,
                        (&table, wg),
                        &format!("{prefix}.cross_win_attend_1.to_q"),
                    );
                    let table = ctx.tensor_from(
                        &format!("{prefix}.w_embed"),
                        &[table.len() / d, d],
                        &table,
                    );
                    (table, q)
                }),
            img_embed: embed(&w.img_embed, 4),
            attend: [
                CrossWinAttentionGpu::new(
                    ctx,
                    &w.cross_win_attend[0],
                    format!("{prefix}.cross_win_attend_1"),
                ),
                CrossWinAttentionGpu::new(
                    ctx,
                    &w.cross_win_attend[1],
                    format!("{prefix}.cross_win_attend_2"),
                ),
            ],
            prenorm: [w.prenorm[0].upload(ctx), w.prenorm[1].upload(ctx)],
            mlp: [mlp(&w.mlp[0]), mlp(&w.mlp[1])],
            postnorm: w.postnorm.upload(ctx),
            heads: cfg.cross_view.heads[i],
            dim_head: cfg.cross_view.dim_head[i],
            q_win: win(&cfg.cross_view_swap.q_win_size),
            k_win: win(&cfg.cross_view_swap.feat_win_size),
        })
    }
}

impl CrossViewSwapAttentionGpu {
    /// `CrossViewSwapAttention.forward` for the BEV map `x` [d, H, W], the image `feature`s
    /// (ResNet's channel-blocked [cams, C, h, w]) and the cameras' geometry (each feature
    /// cell's ray, the camera centres' embedding): the level's new BEV map [d, H, W].
    pub(super) fn record(
        &self,
        ctx: &GpuContext,
        s: &mut Schedule,
        x: &Tensor,
        feature: &Tensor,
        (rays, centres): (&Tensor, &Tensor),
    ) -> Result<Tensor> {
        let p = &self.prefix;
        let (n, d) = (self.cams, x.shape()[0]);
        let (fh, fw) = self.feat;
        let (fa, cells) = (fh * fw, self.bev.0 * self.bev.1);
        // The centres' embedding [n, d], where the level projects its queries followed by their
        // projection (`FaxWeights::centre_width`).
        let all_centres = centres;
        let centres = &all_centres.view(&[n, d])?;
        // img_embed = normalise(img_embed(rays) - cam_embed(centres)): the keys' position part
        let key = ctx.tensor(&format!("{p}.key"), &[n, d, fa]);
        let image = EmbedShape {
            groups: n,
            pixels: fa,
            dim: d,
            inputs: 4,
            shared_dirs: false,
            token_major: None,
        };
        let embed = EmbedInputs {
            dirs: rays,
            weights: &self.img_embed,
            bias: None,
            cam: centres,
            base: None,
        };
        s.push(camera_embed(
            ctx,
            &format!("{p}.img_embed"),
            image,
            embed,
            &key,
        )?);
        // key = img_embed + feature_proj(feature); val = feature_linear(feature)
        let normed = ctx
            .tensor(&format!("{p}.feature_bn"), &[n, self.c_feat, fa])
            .blocked();
        debug_assert_eq!(feature.layout(), Layout::ChannelBlocked);
        if let Some(proj) = &self.feature_proj {
            proj.record(ctx, s, feature, &normed, &key, true)?;
        }
        let val = ctx.tensor(&format!("{p}.value"), &[n, d, fa]);
        self.feature_linear
            .record(ctx, s, feature, &normed, &val, false)?;
        // Keys and values token-major, [cams * h * w, d].
        let key_tok = ctx.tensor(&format!("{p}.key_tokens"), &[n * fa, d]);
        let val_tok = ctx.tensor(&format!("{p}.value_tokens"), &[n * fa, d]);
        s.push(transpose(
            ctx,
            &format!("{p}.key_t"),
            &key,
            &key_tok,
            (n, d, fa),
        )?);
        s.push(transpose(
            ctx,
            &format!("{p}.value_t"),
            &val,
            &val_tok,
            (n, d, fa),
        )?);
        // The BEV map token-major: the window stage's skip, then updated in place.
        let z = ctx.tensor(&format!("{p}.x_tokens"), &[cells, d]);
        s.push(transpose(ctx, &format!("{p}.x_t"), x, &z, (1, d, cells))?);
        let q_cams = if self.w_embed.is_some() { n } else { 1 };
        let inner = self.heads * self.dim_head;
        let scratch = Scratch {
            normed: ctx.tensor(&format!("{p}.normed"), &[(n * fa).max(cells), d]),
            q: ctx.tensor(&format!("{p}.q"), &[q_cams * cells, inner]),
            k: ctx.tensor(&format!("{p}.k"), &[n * fa, inner]),
            v: ctx.tensor(&format!("{p}.v"), &[n * fa, inner]),
            attended: ctx.tensor(&format!("{p}.attended"), &[cells, inner]),
            hidden: ctx.tensor(&format!("{p}.hidden"), &[cells, 2 * d]),
        };
        // The window stage's to_q(query) for query = normalise(bev_embed(grid) -
        // cam_embed(centres)) + x, per camera: made from projections of its parts, never
        // making the per-camera queries (`bev_query_proj`); without bev_embed, query = x.
        if let Some((table, proj)) = &self.w_embed {
            let base = ctx.tensor(&format!("{p}.x_tokens_w_gamma"), &[cells, inner]);
            s.push(proj.w_gamma.forward(ctx, &z, &base, Epilogue::NONE)?);
            s.push(bev_query_proj(
                ctx,
                &format!("{p}.cross_win_attend_1.to_q"),
                (n, cells, d, n),
                (inner, proj.eps),
                (table, centres, &z),
                (&proj.ptable, (all_centres, n * d), &base, &proj.affine),
                &scratch.q,
            )?);
        }
        let normed = scratch.normed.view(&[cells, d])?;
        for stage in 0..2 {
            // Window attention of the query windows first, then grid attention of z.
            let (query, q_cams) = if stage == 0 {
                (self.w_embed.is_none().then_some(&z), q_cams)
            } else {
                (Some(&z), 1)
            };
            let shape = CrossShape {
                agents: 1,
                q_cams,
                k_cams: n,
                heads: self.heads,
                dim_head: self.dim_head,
                bev: self.bev,
                q_win: self.q_win,
                feat: self.feat,
                k_win: self.k_win,
                grid: stage == 1,
            };
            // z = cross_win_attend(query, key, val, skip=z)
            self.attend[stage].record(ctx, s, &scratch, (query, &key_tok, &val_tok), shape, &z)?;
            // z = z + mlp(prenorm(z))
            let (fc1, fc2) = &self.mlp[stage];
            s.push(self.prenorm[stage].forward(ctx, &z, &normed)?);
            let gelu = Epilogue {
                activation: Activation::Gelu,
                ..Epilogue::NONE
            };
            s.push(fc1.forward(ctx, &normed, &scratch.hidden, gelu)?);
            let residual = Epilogue {
                accumulate: true,
                ..Epilogue::NONE
            };
            s.push(fc2.forward(ctx, &scratch.hidden, &z, residual)?);
        }
        // x = postnorm(z), channel-first again
        s.push(self.postnorm.forward(ctx, &z, &normed)?);
        let out = ctx.tensor(&format!("{p}.out"), &[d, self.bev.0, self.bev.1]);
        s.push(transpose(
            ctx,
            &format!("{p}.out_t"),
            &normed,
            &out,
            (1, cells, d),
        )?);
        Ok(out)
    }
}
