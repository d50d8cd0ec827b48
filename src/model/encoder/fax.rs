//! FAX, CoBEVT's cross-view transformer (`fax.*`), as the official `FAXModule` runs it
//! (docs/numerics.md section 7): from a learned BEV prior, per level a CrossViewSwapAttention (window
//! cross-attention of BEV query windows against every camera's image windows, an MLP, the same
//! against dilated image grids, an MLP, a post-LayerNorm), two Bottlenecks and a downsample;
//! then self-attention over the last BEV map with a relative position bias.
//!
//! Layouts: convs run channel-first ([cams or 1, C, h*w]), attention and MLPs token-major
//! ([rows, C]); transposes move between them. The camera geometry (each feature cell's ray, the
//! camera centres' embedding) is computed on the host in f64 per frame: it depends only on the
//! calibration and is small (4 values a cell).

use nalgebra::{Matrix3, Matrix4};

use crate::camera::{bev_grid, centre_embed, image_rays, BevPlane};
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule};
use crate::model::{FaxConfig, Weights};
use crate::ops::attention::{attention, AttentionShape, Partition};
use crate::ops::conv2d::{conv2d, conv2d_weights, fold_batch_norm, Conv2dFlags, Conv2dShape};
use crate::ops::cross_attention::{cross_attention, CrossShape};
use crate::ops::fax::{
    batch_norm_affine, bn_relu, camera_embed, embed_weights, pixel_unshuffle, EmbedShape,
};
use crate::ops::gemm::{gemm, Activation, Epilogue, GemmWeight};
use crate::ops::layer_norm::layer_norm;
use crate::ops::transpose::transpose;

const LN_EPS: f32 = 1e-5;

/// A LayerNorm then a linear layer (`to_q`, `to_k`, `to_v`: `.0` and `.1`).
struct NormLinear {
    gamma: Vec<f32>,
    beta: Vec<f32>,
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    out: usize,
}

struct Linear {
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    out: usize,
    inp: usize,
}

struct CrossWin {
    to_q: NormLinear,
    to_k: NormLinear,
    to_v: NormLinear,
    proj: Linear,
}

/// A conv [out, in, k, k] with its BatchNorm folded (or none), and its geometry.
struct Conv {
    weights: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    k: usize,
}

/// A BatchNorm as (scale, shift) per channel, then ReLU and a 1x1 conv [d, C]: FAX's key and
/// value projections of the image features.
type Projection = ((Vec<f32>, Vec<f32>), Vec<f32>);

struct Level {
    /// The values' projection and (unless no_image_features) the keys'.
    value: Projection,
    key: Option<Projection>,
    /// `bev_embed` (weight [d, 2], bias) where the level has one.
    bev_embed: Option<(Vec<f32>, Vec<f32>)>,
    img_embed: Vec<f32>, // [d, 4]
    cam_embed: Vec<f32>, // [d, 4]
    attend: [CrossWin; 2],
    prenorm: [(Vec<f32>, Vec<f32>); 2],
    mlp: [(Linear, Linear); 2],
    postnorm: (Vec<f32>, Vec<f32>),
    bottlenecks: Vec<[Conv; 3]>,
    downsample: Option<[Conv; 3]>,
}

pub struct FaxWeights {
    pub config: FaxConfig,
    /// The ResNet levels FAX reads: (channels, (h, w)).
    pub levels_in: Vec<(usize, (usize, usize))>,
    prior: Vec<f32>,
    levels: Vec<Level>,
    self_qkv: Vec<f32>,
    self_out: Vec<f32>,
    self_bias_table: Vec<f32>,
}

impl FaxWeights {
    pub fn load(w: &Weights) -> Result<Self> {
        let (Some(enc), Some(cfg)) = (&w.config.encoder, &w.config.fax) else {
            return Err(Error::Config(
                "the model has no camera encoder (no `encoder` / `fax` config)".into(),
            ));
        };
        let levels_in = super::resnet::picked_levels(enc);
        let d = cfg.dim[0];
        let f = |name: &str, shape: &[usize]| w.f32(&format!("fax.{name}"), shape);
        let bn = |name: &str, c: usize| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok(batch_norm_affine(&w.batch_norm(&format!("fax.{name}"), c)?))
        };
        let ln = |name: &str| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((
                f(&format!("{name}.weight"), &[d])?,
                f(&format!("{name}.bias"), &[d])?,
            ))
        };
        let linear = |name: &str, out: usize, inp: usize, bias: bool| -> Result<Linear> {
            Ok(Linear {
                weight: f(&format!("{name}.weight"), &[out, inp])?,
                bias: if bias {
                    Some(f(&format!("{name}.bias"), &[out])?)
                } else {
                    None
                },
                out,
                inp,
            })
        };
        let conv = |name: &str,
                    bn_name: Option<&str>,
                    cin: usize,
                    cout: usize,
                    k: usize|
         -> Result<Conv> {
            let mut weights = f(&format!("{name}.weight"), &[cout, cin, k, k])?;
            let mut bias = vec![0.0f32; cout];
            if let Some(b) = bn_name {
                fold_batch_norm(
                    &mut weights,
                    &mut bias,
                    &w.batch_norm(&format!("fax.{b}"), cout)?,
                );
            }
            Ok(Conv {
                weights,
                bias,
                cin,
                cout,
                k,
            })
        };
        let (bh0, bw0) = cfg.bev_size(0);
        let prior = f("bev_embedding.learned_features", &[d, bh0, bw0])?;
        let mut levels = Vec::new();
        for (i, &(c_feat, _)) in levels_in.iter().enumerate() {
            let p = format!("cross_views.{i}");
            let inner = cfg.cross_view.heads[i] * cfg.cross_view.dim_head[i];
            let qkv_bias = cfg.cross_view.qkv_bias;
            let attend = |a: usize| -> Result<CrossWin> {
                let norm_linear = |which: &str| -> Result<NormLinear> {
                    let key = format!("{p}.cross_win_attend_{a}.{which}");
                    let (gamma, beta) = ln(&format!("{key}.0"))?;
                    let l = linear(&format!("{key}.1"), inner, d, qkv_bias)?;
                    Ok(NormLinear {
                        gamma,
                        beta,
                        weight: l.weight,
                        bias: l.bias,
                        out: inner,
                    })
                };
                Ok(CrossWin {
                    to_q: norm_linear("to_q")?,
                    to_k: norm_linear("to_k")?,
                    to_v: norm_linear("to_v")?,
                    proj: linear(&format!("{p}.cross_win_attend_{a}.proj"), d, inner, true)?,
                })
            };
            let mlp = |m: usize| -> Result<(Linear, Linear)> {
                Ok((
                    linear(&format!("{p}.mlp_{m}.0"), 2 * d, d, true)?,
                    linear(&format!("{p}.mlp_{m}.2"), d, 2 * d, true)?,
                ))
            };
            let bottlenecks = (0..cfg.middle[i])
                .map(|j| -> Result<[Conv; 3]> {
                    let b = format!("layers.{i}.{j}");
                    Ok([
                        conv(
                            &format!("{b}.conv1"),
                            Some(&format!("{b}.bn1")),
                            d,
                            d / 4,
                            1,
                        )?,
                        conv(
                            &format!("{b}.conv2"),
                            Some(&format!("{b}.bn2")),
                            d / 4,
                            d / 4,
                            3,
                        )?,
                        conv(
                            &format!("{b}.conv3"),
                            Some(&format!("{b}.bn3")),
                            d / 4,
                            d,
                            1,
                        )?,
                    ])
                })
                .collect::<Result<Vec<_>>>()?;
            let downsample = if i + 1 < levels_in.len() {
                let b = format!("downsample_layers.{i}.0");
                Some([
                    conv(&format!("{b}.0"), None, d, d / 4, 3)?,
                    conv(&format!("{b}.2"), Some(&format!("{b}.3")), d, d, 3)?,
                    conv(&format!("{b}.5"), Some(&format!("{b}.6")), d, d, 1)?,
                ])
            } else {
                None
            };
            levels.push(Level {
                value: (
                    bn(&format!("{p}.feature_linear.0"), c_feat)?,
                    f(&format!("{p}.feature_linear.2.weight"), &[d, c_feat, 1, 1])?,
                ),
                key: if cfg.cross_view.no_image_features {
                    None
                } else {
                    Some((
                        bn(&format!("{p}.feature_proj.0"), c_feat)?,
                        f(&format!("{p}.feature_proj.2.weight"), &[d, c_feat, 1, 1])?,
                    ))
                },
                bev_embed: if cfg.cross_view_swap.bev_embedding_flag[i] {
                    Some((
                        f(&format!("{p}.bev_embed.weight"), &[d, 2, 1, 1])?,
                        f(&format!("{p}.bev_embed.bias"), &[d])?,
                    ))
                } else {
                    None
                },
                img_embed: f(&format!("{p}.img_embed.weight"), &[d, 4, 1, 1])?,
                cam_embed: f(&format!("{p}.cam_embed.weight"), &[d, 4, 1, 1])?,
                attend: [attend(1)?, attend(2)?],
                prenorm: [
                    ln(&format!("{p}.prenorm_1"))?,
                    ln(&format!("{p}.prenorm_2"))?,
                ],
                mlp: [mlp(1)?, mlp(2)?],
                postnorm: ln(&format!("{p}.postnorm"))?,
                bottlenecks,
                downsample,
            });
        }
        let ws = cfg.self_attn.window_size;
        let heads = d / cfg.self_attn.dim_head;
        Ok(FaxWeights {
            config: cfg.clone(),
            levels_in,
            prior,
            levels,
            self_qkv: f("self_attn.to_qkv.weight", &[3 * d, d])?,
            self_out: f("self_attn.to_out.0.weight", &[d, d])?,
            self_bias_table: f(
                "self_attn.rel_pos_bias.weight",
                &[(2 * ws - 1) * (2 * ws - 1), heads],
            )?,
        })
    }
}

/// The BEV plane FAX's config describes.
fn bev_plane(cfg: &FaxConfig) -> BevPlane {
    let b = &cfg.bev_embedding;
    BevPlane {
        height: b.bev_height,
        width: b.bev_width,
        h_meters: b.h_meters,
        w_meters: b.w_meters,
        offset: b.offset,
    }
}

/// FAX on the GPU for one agent's `cams` cameras, reading the ResNet levels' buffers.
pub struct FaxGpu {
    pub schedule: Schedule,
    /// The agent's BEV map [d, H, W].
    pub output: wgpu::Buffer,
    /// Per level: the rays [cams, h*w, 4] and the camera centres' embedding [cams, d], written
    /// per frame by [`FaxGpu::write_cameras`].
    rays: Vec<wgpu::Buffer>,
    centres: Vec<wgpu::Buffer>,
    cams: usize,
}

impl FaxGpu {
    pub fn new(
        ctx: &GpuContext,
        w: &FaxWeights,
        cams: usize,
        features: &[(wgpu::Buffer, usize, (usize, usize))],
    ) -> Result<Self> {
        let cfg = &w.config;
        let d = cfg.dim[0];
        let f32s = |n: usize| (n * 4) as u64;
        let up = |label: &str, v: &[f32]| ctx.storage_from(label, v);
        let mut s = Schedule::new();
        let n = cams;
        // The BEV map so far, channel-first; level 0 starts from the learned prior.
        let (bh0, bw0) = cfg.bev_size(0);
        let mut x_cf = up("fax.prior", &w.prior);
        let (mut rays, mut centres) = (Vec::new(), Vec::new());
        let zeros_d = up("fax.zeros", &vec![0.0f32; 3 * d.max(4)]);
        let mut bev = (bh0, bw0);
        for (i, lw) in w.levels.iter().enumerate() {
            let l = format!("fax.{i}");
            let (c_feat, (fh, fw)) = w.levels_in[i];
            let (feat, _, _) = &features[i];
            let (heads, dh) = (cfg.cross_view.heads[i], cfg.cross_view.dim_head[i]);
            let inner = heads * dh;
            let fa = fh * fw;
            let cells = bev.0 * bev.1;
            let ray = ctx.storage(&format!("{l}.rays"), f32s(n * fa * 4));
            let centre = ctx.storage(&format!("{l}.centres"), f32s(n * d));
            // Keys: the image embedding, plus BN-ReLU-1x1 of the features; values: BN-ReLU-1x1.
            let key_cf = ctx.storage(&format!("{l}.key"), f32s(n * d * fa));
            let img = EmbedShape {
                groups: n,
                pixels: fa,
                dim: d,
                inputs: 4,
                shared_dirs: false,
                token_major: None,
            };
            s.push(camera_embed(
                ctx,
                &format!("{l}.img_embed"),
                img,
                &ray,
                &up(
                    &format!("{l}.img_embed.w"),
                    &embed_weights(&lw.img_embed, d, 4),
                ),
                &zeros_d,
                &centre,
                &zeros_d,
                &key_cf,
            )?);
            let normed = ctx.storage(&format!("{l}.normed"), f32s(n * c_feat * fa));
            let one_by_one =
                |label: String, wt: &[f32], x: &wgpu::Buffer, out: &wgpu::Buffer, add: bool| {
                    let shape = Conv2dShape {
                        images: n,
                        in_channels: c_feat,
                        out_channels: d,
                        in_height: fh,
                        in_width: fw,
                        kernel: 1,
                        stride: 1,
                        padding: 0,
                    };
                    conv2d(
                        ctx,
                        &label,
                        shape,
                        // ResNet's features are channel-blocked (as bn_relu leaves them).
                        Conv2dFlags {
                            add,
                            in_blocked: true,
                            ..Conv2dFlags::default()
                        },
                        x,
                        &up(
                            &format!("{label}.w"),
                            &conv2d_weights(wt, d, c_feat, 1, c_feat, d),
                        ),
                        &zeros_d,
                        out,
                    )
                };
            if let Some(((scale, shift), wt)) = &lw.key {
                s.push(bn_relu(
                    ctx,
                    &format!("{l}.key_bn"),
                    true,
                    (n, c_feat, fa),
                    feat,
                    &up("s", scale),
                    &up("t", shift),
                    &normed,
                )?);
                s.push(one_by_one(
                    format!("{l}.key_proj"),
                    wt,
                    &normed,
                    &key_cf,
                    true,
                )?);
            }
            let val_cf = ctx.storage(&format!("{l}.value"), f32s(n * d * fa));
            s.push(bn_relu(
                ctx,
                &format!("{l}.value_bn"),
                true,
                (n, c_feat, fa),
                feat,
                &up("s", &lw.value.0 .0),
                &up("t", &lw.value.0 .1),
                &normed,
            )?);
            s.push(one_by_one(
                format!("{l}.value_proj"),
                &lw.value.1,
                &normed,
                &val_cf,
                false,
            )?);
            let key_tok = ctx.storage(&format!("{l}.key_tok"), f32s(n * fa * d));
            let val_tok = ctx.storage(&format!("{l}.value_tok"), f32s(n * fa * d));
            s.push(transpose(
                ctx,
                &format!("{l}.key_t"),
                &key_cf,
                &key_tok,
                n,
                d,
                fa,
            )?);
            s.push(transpose(
                ctx,
                &format!("{l}.value_t"),
                &val_cf,
                &val_tok,
                n,
                d,
                fa,
            )?);
            // The BEV map token-major: the window stage's skip, then updated in place.
            let z = ctx.storage(&format!("{l}.z"), f32s(cells * d));
            s.push(transpose(ctx, &format!("{l}.x_t"), &x_cf, &z, 1, d, cells)?);
            let q_cams = if lw.bev_embed.is_some() { n } else { 1 };
            let q_in = match &lw.bev_embed {
                Some((bw_, bb)) => {
                    let q_in = ctx.storage(&format!("{l}.query"), f32s(n * cells * d));
                    let shape = EmbedShape {
                        groups: n,
                        pixels: cells,
                        dim: d,
                        inputs: 2,
                        shared_dirs: true,
                        token_major: Some(n),
                    };
                    let grid = up(
                        &format!("{l}.bev_grid"),
                        &bev_grid(&bev_plane(cfg), cfg.bev_embedding.upsample_scales[i]),
                    );
                    s.push(camera_embed(
                        ctx,
                        &format!("{l}.bev_embed"),
                        shape,
                        &grid,
                        &up("w", &embed_weights(bw_, d, 2)),
                        &up("b", bb),
                        &centre,
                        &z,
                        &q_in,
                    )?);
                    q_in
                }
                None => z.clone(),
            };
            let normed_tok = ctx.storage(&format!("{l}.ln"), f32s(n * fa.max(cells) * d));
            let norm_linear = |label: String,
                               nl: &NormLinear,
                               x: &wgpu::Buffer,
                               rows: usize,
                               out: &wgpu::Buffer|
             -> Result<Vec<crate::gpu::Step>> {
                let ln_step = layer_norm(
                    ctx,
                    &format!("{label}.ln"),
                    x,
                    &up("g", &nl.gamma),
                    &up("b", &nl.beta),
                    &normed_tok,
                    rows,
                    d,
                    LN_EPS,
                )?;
                let wt = GemmWeight::from_torch_f32(ctx, &label, &nl.weight, nl.out, d);
                let bias = nl.bias.as_ref().map_or(zeros_d.clone(), |b| up("bias", b));
                let ep = Epilogue {
                    bias: nl.bias.is_some(),
                    ..Epilogue::NONE
                };
                Ok(vec![
                    ln_step,
                    gemm(ctx, &label, &normed_tok, &wt, &bias, out, rows, ep)?,
                ])
            };
            let linear = |label: String,
                          lin: &Linear,
                          x: &wgpu::Buffer,
                          rows: usize,
                          out: &wgpu::Buffer,
                          activation: Activation,
                          accumulate: bool| {
                let wt = GemmWeight::from_torch_f32(ctx, &label, &lin.weight, lin.out, lin.inp);
                let bias = lin.bias.as_ref().map_or(zeros_d.clone(), |b| up("bias", b));
                let ep = Epilogue {
                    bias: lin.bias.is_some(),
                    activation,
                    accumulate,
                    ..Epilogue::NONE
                };
                gemm(ctx, &label, x, &wt, &bias, out, rows, ep)
            };
            let q = ctx.storage(&format!("{l}.q"), f32s(q_cams * cells * inner));
            let k = ctx.storage(&format!("{l}.k"), f32s(n * fa * inner));
            let v = ctx.storage(&format!("{l}.v"), f32s(n * fa * inner));
            let a = ctx.storage(&format!("{l}.attended"), f32s(cells * inner));
            let hidden = ctx.storage(&format!("{l}.hidden"), f32s(cells * 2 * d));
            let (qh, qw) = (
                cfg.cross_view_swap.q_win_size[i][0],
                cfg.cross_view_swap.q_win_size[i][1],
            );
            let (kh, kw) = (
                cfg.cross_view_swap.feat_win_size[i][0],
                cfg.cross_view_swap.feat_win_size[i][1],
            );
            for stage in 0..2 {
                let at = &lw.attend[stage];
                let tag = format!("{l}.attend_{}", stage + 1);
                let (query, qc) = if stage == 0 { (&q_in, q_cams) } else { (&z, 1) };
                for step in norm_linear(format!("{tag}.to_q"), &at.to_q, query, qc * cells, &q)? {
                    s.push(step);
                }
                for step in norm_linear(format!("{tag}.to_k"), &at.to_k, &key_tok, n * fa, &k)? {
                    s.push(step);
                }
                for step in norm_linear(format!("{tag}.to_v"), &at.to_v, &val_tok, n * fa, &v)? {
                    s.push(step);
                }
                let shape = CrossShape {
                    agents: 1,
                    q_cams: qc,
                    k_cams: n,
                    heads,
                    dim_head: dh,
                    bev,
                    q_win: (qh, qw),
                    feat: (fh, fw),
                    k_win: (kh, kw),
                    grid: stage == 1,
                };
                s.push(cross_attention(
                    ctx,
                    &format!("{tag}.attend"),
                    shape,
                    (&q, &k, &v),
                    &a,
                )?);
                // Mean over cameras before the projection (it is affine: the same values), then
                // the skip, already in z (the BEV map, then the window stage's output).
                s.push(linear(
                    format!("{tag}.proj"),
                    &at.proj,
                    &a,
                    cells,
                    &z,
                    Activation::None,
                    true,
                )?);
                // z += mlp(prenorm(z))
                let (g, b) = &lw.prenorm[stage];
                s.push(layer_norm(
                    ctx,
                    &format!("{l}.prenorm_{}", stage + 1),
                    &z,
                    &up("g", g),
                    &up("b", b),
                    &normed_tok,
                    cells,
                    d,
                    LN_EPS,
                )?);
                let (fc1, fc2) = &lw.mlp[stage];
                s.push(linear(
                    format!("{l}.mlp_{}.0", stage + 1),
                    fc1,
                    &normed_tok,
                    cells,
                    &hidden,
                    Activation::Gelu,
                    false,
                )?);
                s.push(linear(
                    format!("{l}.mlp_{}.2", stage + 1),
                    fc2,
                    &hidden,
                    cells,
                    &z,
                    Activation::None,
                    true,
                )?);
            }
            let (g, b) = &lw.postnorm;
            s.push(layer_norm(
                ctx,
                &format!("{l}.postnorm"),
                &z,
                &up("g", g),
                &up("b", b),
                &normed_tok,
                cells,
                d,
                LN_EPS,
            )?);
            let next = ctx.storage(&format!("{l}.out"), f32s(d * cells));
            s.push(transpose(
                ctx,
                &format!("{l}.out_t"),
                &normed_tok,
                &next,
                1,
                cells,
                d,
            )?);
            x_cf = next;
            // Bottlenecks: 1x1 -> 3x3 -> 1x1 + identity (added in place), ReLU.
            let conv = |label: String,
                        c: &Conv,
                        x: &wgpu::Buffer,
                        size: (usize, usize),
                        out: &wgpu::Buffer,
                        flags: Conv2dFlags| {
                let shape = Conv2dShape {
                    images: 1,
                    in_channels: c.cin,
                    out_channels: c.cout,
                    in_height: size.0,
                    in_width: size.1,
                    kernel: c.k,
                    stride: 1,
                    padding: c.k / 2,
                };
                conv2d(
                    ctx,
                    &label,
                    shape,
                    flags,
                    x,
                    &up(
                        &format!("{label}.w"),
                        &conv2d_weights(&c.weights, c.cout, c.cin, c.k, c.cin, c.cout),
                    ),
                    &up(&format!("{label}.b"), &c.bias),
                    out,
                )
            };
            let relu = Conv2dFlags {
                bias: true,
                relu: true,
                add: false,
                ..Conv2dFlags::default()
            };
            let b1 = ctx.storage(&format!("{l}.b1"), f32s(d / 4 * cells));
            let b2 = ctx.storage(&format!("{l}.b2"), f32s(d / 4 * cells));
            for (j, [c1, c2, c3]) in lw.bottlenecks.iter().enumerate() {
                let tag = format!("{l}.layers.{j}");
                s.push(conv(format!("{tag}.conv1"), c1, &x_cf, bev, &b1, relu)?);
                s.push(conv(format!("{tag}.conv2"), c2, &b1, bev, &b2, relu)?);
                s.push(conv(
                    format!("{tag}.conv3"),
                    c3,
                    &b2,
                    bev,
                    &x_cf,
                    Conv2dFlags {
                        bias: true,
                        relu: true,
                        add: true,
                        ..Conv2dFlags::default()
                    },
                )?);
            }
            if let Some([c1, c2, c3]) = &lw.downsample {
                let tag = format!("{l}.downsample");
                let t1 = ctx.storage(&format!("{tag}.t1"), f32s(d / 4 * cells));
                s.push(conv(
                    format!("{tag}.0"),
                    c1,
                    &x_cf,
                    bev,
                    &t1,
                    Conv2dFlags::default(),
                )?);
                let half = (bev.0 / 2, bev.1 / 2);
                let t2 = ctx.storage(&format!("{tag}.t2"), f32s(d * half.0 * half.1));
                s.push(pixel_unshuffle(
                    ctx,
                    &format!("{tag}.unshuffle"),
                    (1, d / 4, bev.0, bev.1),
                    &t1,
                    &t2,
                )?);
                let t3 = ctx.storage(&format!("{tag}.t3"), f32s(d * half.0 * half.1));
                s.push(conv(format!("{tag}.2"), c2, &t2, half, &t3, relu)?);
                let out = ctx.storage(&format!("{tag}.out"), f32s(d * half.0 * half.1));
                s.push(conv(
                    format!("{tag}.5"),
                    c3,
                    &t3,
                    half,
                    &out,
                    Conv2dFlags {
                        bias: true,
                        relu: false,
                        add: false,
                        ..Conv2dFlags::default()
                    },
                )?);
                x_cf = out;
                bev = half;
            }
            rays.push(ray);
            centres.push(centre);
        }
        // Self-attention over the last map's tokens: one window of the whole map.
        let cells = bev.0 * bev.1;
        let tok = ctx.storage("fax.self_attn.tokens", f32s(cells * d));
        s.push(transpose(ctx, "fax.self_attn.t", &x_cf, &tok, 1, d, cells)?);
        let qkv = ctx.storage("fax.self_attn.qkv", f32s(cells * 3 * d));
        s.push(gemm(
            ctx,
            "fax.self_attn.to_qkv",
            &tok,
            &GemmWeight::from_torch_f32(ctx, "qkv", &w.self_qkv, 3 * d, d),
            &zeros_d,
            &qkv,
            cells,
            Epilogue::NONE,
        )?);
        let shape = AttentionShape {
            agents: 1,
            height: bev.0,
            width: bev.1,
            window: cfg.self_attn.window_size,
            heads: d / cfg.self_attn.dim_head,
            dim_head: cfg.self_attn.dim_head,
            partition: Partition::Window,
        };
        let attended = ctx.storage("fax.self_attn.attended", f32s(cells * d));
        let mask = up("fax.self_attn.mask", &vec![1.0f32; cells]);
        let slots = ctx.storage_from("fax.self_attn.slots", &[1u32]);
        s.push(attention(
            ctx,
            "fax.self_attn.attend",
            &shape,
            &qkv,
            &mask,
            &slots,
            &up("table", &w.self_bias_table),
            &attended,
        )?);
        s.push(gemm(
            ctx,
            "fax.self_attn.to_out",
            &attended,
            &GemmWeight::from_torch_f32(ctx, "out", &w.self_out, d, d),
            &zeros_d,
            &tok,
            cells,
            Epilogue::NONE,
        )?);
        let output = ctx.storage("fax.bev", f32s(d * cells));
        s.push(transpose(ctx, "fax.bev_t", &tok, &output, 1, cells, d)?);
        Ok(FaxGpu {
            schedule: s,
            output,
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
        let mut out = Vec::new();
        for (i, lw) in w.levels.iter().enumerate() {
            let (_, feat) = w.levels_in[i];
            let (mut rays, mut centres) = (Vec::new(), Vec::new());
            for (k, e) in intrinsics.iter().zip(extrinsics) {
                let k_inv = k
                    .try_inverse()
                    .ok_or_else(|| Error::Scene("a singular intrinsic matrix".into()))?;
                rays.extend(image_rays(&k_inv, e, feat, image));
                centres.extend(centre_embed(&lw.cam_embed, e, d));
            }
            out.push((rays, centres));
        }
        Ok(out)
    }

    /// Level `i`'s ray buffer, which the encoder fills per agent.
    pub fn rays(&self, i: usize) -> &wgpu::Buffer {
        &self.rays[i]
    }

    pub fn centres(&self, i: usize) -> &wgpu::Buffer {
        &self.centres[i]
    }
}
