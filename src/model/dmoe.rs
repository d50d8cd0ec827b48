//! Dynamic Mixture-of-Experts fusion (REFERENCE.md section 6, our reading of the paper).
//!
//! Each real agent k is an expert whose 3x3 kernel is generated from its own pooled features:
//! `z_k = mean_hw x_k`, `h_k = MLP(z_k)`, `W_k = reshape(h_k D + b)`. The gate `a~` weights
//! the experts, `E_k = conv(F_c, W_k)`, `F_res = F_c + sum_k a~_k E_k`, then the optional
//! channel attention and BatchNorm.
//!
//! Two schedules compute F_res. The default is the linear path: nothing non-linear follows one
//! expert, so `sum_k a~_k E_k = conv(F_c, reshape((sum_k a~_k h_k) D + b))` (the a~ sum to 1):
//! one generator product and one convolution. The per-expert path (for diagnostics) generates
//! every W_k and convolves all experts in one dispatch, then takes the gated sum.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule};
use crate::model::{Matrix, ModelConfig, TensorData, Weights};
use crate::ops::conv::{conv3x3, kernel_layout, ConvFlags, ConvShape};
use crate::ops::dmoe::{channel_affine, gate, gated_sum, spatial_mean};
use crate::ops::gemm::{gemm, Activation, Epilogue, GemmWeight};

const BN_EPS: f64 = 1e-5;

pub struct ChannelAttentionWeights {
    /// Padded to a multiple of 4 hidden units with zero rows / columns (exact: ReLU(0) = 0).
    pub fc0: Matrix,
    pub fc0_bias: Vec<f32>,
    pub fc2: Matrix,
    pub fc2_bias: Vec<f32>,
}

pub struct DmoeWeights {
    pub latent: usize,
    pub mlp0: Matrix,
    pub mlp0_bias: Vec<f32>,
    pub mlp2: Matrix,
    pub mlp2_bias: Vec<f32>,
    /// The transposed-conv weight as a [latent, C*C*9] matrix, columns in the dynamic-conv
    /// kernel's (in, ky, kx, out) order; still in its file dtype.
    pub generator: TensorData,
    /// [C*C*9] in the same column order (each output-channel bias repeated over its 9 taps).
    pub generator_bias: Vec<f32>,
    pub gate: Vec<f32>,
    pub gate_bias: Vec<f32>,
    pub channel_attention: Option<ChannelAttentionWeights>,
    /// Inference BatchNorm folded to `x * scale + shift`.
    pub norm: Option<(Vec<f32>, Vec<f32>)>,
}

fn permute<T: Copy>(data: &[T], rows: usize, index: &[usize]) -> Vec<T> {
    let n = index.len();
    let mut out = Vec::with_capacity(data.len());
    for r in 0..rows {
        let row = &data[r * n..(r + 1) * n];
        out.extend(index.iter().map(|&old| row[old]));
    }
    out
}

fn pad_rows(m: &Matrix, rows: usize) -> Matrix {
    let mut v = m.to_f32();
    v.resize(rows * m.in_dim, 0.0);
    Matrix {
        out_dim: rows,
        in_dim: m.in_dim,
        data: TensorData::F32(v),
    }
}

fn pad_cols(m: &Matrix, cols: usize) -> Matrix {
    let v = m.to_f32();
    let mut out = vec![0.0; m.out_dim * cols];
    for r in 0..m.out_dim {
        out[r * cols..r * cols + m.in_dim].copy_from_slice(&v[r * m.in_dim..(r + 1) * m.in_dim]);
    }
    Matrix {
        out_dim: m.out_dim,
        in_dim: cols,
        data: TensorData::F32(out),
    }
}

impl DmoeWeights {
    /// The DMoE tensors, or `None` for a plain CoBEVT file (no `dmoe.*` tensor).
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        if !w.names().iter().any(|n| n.starts_with("dmoe.")) {
            return Ok(None);
        }
        let cfg = &w.config;
        let (c, l) = (cfg.channels(), cfg.slots());
        let latent = cfg
            .rest
            .get("dmoe")
            .and_then(|d| d.get("latent_dim"))
            .and_then(|v| v.as_u64())
            .ok_or_else(|| {
                Error::Config("the file has dmoe.* tensors but no dmoe.latent_dim".into())
            })? as usize;
        if latent == 0 || !latent.is_multiple_of(4) {
            return Err(Error::Config(format!(
                "dmoe.latent_dim ({latent}) must be a positive multiple of 4"
            )));
        }
        let p = "dmoe.kernel_generator";
        let deconv = w.float(&format!("{p}.deconv.weight"), &[latent, c * c, 3, 3])?;
        let index: Vec<usize> = kernel_layout(c, c, c)
            .into_iter()
            .map(|i| i.expect("square, unpadded"))
            .collect();
        let generator = match deconv {
            TensorData::F16(bits) => TensorData::F16(permute(bits, latent, &index)),
            other => TensorData::F32(permute(
                &Matrix {
                    out_dim: latent,
                    in_dim: c * c * 9,
                    data: other.clone(),
                }
                .to_f32(),
                latent,
                &index,
            )),
        };
        let bias = w.f32(&format!("{p}.deconv.bias"), &[c * c])?;
        let generator_bias = index.iter().map(|&old| bias[old / 9]).collect();

        let channel_attention = if w.contains("dmoe.channel_attention.fc.0.weight") {
            let r = (c / 16).max(1);
            let r4 = r.next_multiple_of(4);
            let mut fc0_bias = w.f32("dmoe.channel_attention.fc.0.bias", &[r])?;
            fc0_bias.resize(r4, 0.0);
            Some(ChannelAttentionWeights {
                fc0: pad_rows(&w.matrix("dmoe.channel_attention.fc.0.weight", r, c)?, r4),
                fc0_bias,
                fc2: pad_cols(&w.matrix("dmoe.channel_attention.fc.2.weight", c, r)?, r4),
                fc2_bias: w.f32("dmoe.channel_attention.fc.2.bias", &[c])?,
            })
        } else {
            None
        };
        let norm = if w.contains("dmoe.norm.weight") {
            let g = w.f32("dmoe.norm.weight", &[c])?;
            let b = w.f32("dmoe.norm.bias", &[c])?;
            let mean = w.f32("dmoe.norm.running_mean", &[c])?;
            let var = w.f32("dmoe.norm.running_var", &[c])?;
            let scale: Vec<f64> = (0..c)
                .map(|i| g[i] as f64 / (var[i] as f64 + BN_EPS).sqrt())
                .collect();
            let shift = (0..c)
                .map(|i| (b[i] as f64 - mean[i] as f64 * scale[i]) as f32)
                .collect();
            Some((scale.into_iter().map(|s| s as f32).collect(), shift))
        } else {
            None
        };
        Ok(Some(DmoeWeights {
            latent,
            mlp0: w.matrix(&format!("{p}.mlp.0.weight"), latent, c)?,
            mlp0_bias: w.f32(&format!("{p}.mlp.0.bias"), &[latent])?,
            mlp2: w.matrix(&format!("{p}.mlp.2.weight"), latent, latent)?,
            mlp2_bias: w.f32(&format!("{p}.mlp.2.bias"), &[latent])?,
            generator,
            generator_bias,
            gate: w.f32("dmoe.gate.weight", &[l, c])?,
            gate_bias: w.f32("dmoe.gate.bias", &[l])?,
            channel_attention,
            norm,
        }))
    }
}

/// The DMoE stage on the GPU. It reads the warped slots, the cav mask and F_c; `prefix`, then
/// `linear` or `per_expert`, then `suffix` make the stage of a frame.
pub struct DmoeGpu {
    pub prefix: Schedule,
    pub linear: Schedule,
    pub per_expert: Schedule,
    pub suffix: Schedule,
    /// a~ [L]
    pub gate: wgpu::Buffer,
    /// E_k [L, C, H, W], written by the per-expert path only.
    pub experts: wgpu::Buffer,
    /// The stage's output [C, H, W] (after channel attention and BatchNorm).
    pub fused: wgpu::Buffer,
    _keep: Vec<wgpu::Buffer>,
    _weights: Vec<GemmWeight>,
}

const BIAS: Epilogue = Epilogue {
    bias: true,
    activation: Activation::None,
    accumulate: false,
};
const BIAS_RELU: Epilogue = Epilogue {
    bias: true,
    activation: Activation::Relu,
    accumulate: false,
};
const BIAS_SIGMOID: Epilogue = Epilogue {
    bias: true,
    activation: Activation::Sigmoid,
    accumulate: false,
};

impl DmoeGpu {
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &DmoeWeights,
        warped: &wgpu::Buffer,
        cav: &wgpu::Buffer,
        f_c: &wgpu::Buffer,
    ) -> Result<Self> {
        let (l, c, h, wd) = (
            config.slots(),
            config.channels(),
            config.height(),
            config.width(),
        );
        let (area, latent, taps) = (h * wd, w.latent, c * c * 9);
        let f32s = |n: usize| (n * 4) as u64;
        let vector = |label: &str, v: &[f32]| ctx.storage_from(label, v);

        let pooled_slots = ctx.storage("dmoe.z", f32s(l * c));
        let pooled_fc = ctx.storage("dmoe.pooled_f_c", f32s(c));
        let hidden = ctx.storage("dmoe.mlp.hidden", f32s(l * latent));
        let latents = ctx.storage("dmoe.h", f32s(l * latent));
        let gate_out = ctx.storage("dmoe.gate", f32s(l));
        let mixed = ctx.storage("dmoe.h_mix", f32s(latent));
        let kernel_mix = ctx.storage("dmoe.kernel_mix", f32s(taps));
        let kernels_all = ctx.storage("dmoe.kernels", f32s(l * taps));
        let experts = ctx.storage("dmoe.experts", f32s(l * c * area));
        let f_res = ctx.storage("dmoe.f_res", f32s(c * area));
        let fused = ctx.storage("dmoe.fused", f32s(c * area));
        let one = vector("dmoe.one", &[1.0]);
        let no_bias = ctx.storage("dmoe.no_bias", f32s(c));
        let conv = |sets| ConvShape {
            sets,
            in_channels: c,
            out_channels: c,
            height: h,
            width: wd,
        };
        let residual = ConvFlags {
            residual: true,
            ..Default::default()
        };

        let mlp0 = GemmWeight::from_matrix(ctx, "dmoe.mlp.0", &w.mlp0);
        let mlp2 = GemmWeight::from_matrix(ctx, "dmoe.mlp.2", &w.mlp2);
        let generator = GemmWeight::from_kn(ctx, "dmoe.deconv", &w.generator, latent, taps);
        let (b0, b2) = (
            vector("dmoe.mlp.0.bias", &w.mlp0_bias),
            vector("dmoe.mlp.2.bias", &w.mlp2_bias),
        );
        let gen_bias = vector("dmoe.deconv.bias", &w.generator_bias);
        let (gate_w, gate_b) = (
            vector("dmoe.gate.weight", &w.gate),
            vector("dmoe.gate.bias", &w.gate_bias),
        );

        // z_k, h_k = MLP(z_k), and the gate from mean_hw F_c.
        let mut prefix = Schedule::new();
        prefix.push(spatial_mean(
            ctx,
            "dmoe.pool_slots",
            warped,
            &pooled_slots,
            l * c,
            area,
        )?);
        prefix.push(spatial_mean(
            ctx,
            "dmoe.pool_f_c",
            f_c,
            &pooled_fc,
            c,
            area,
        )?);
        prefix.push(gemm(
            ctx,
            "dmoe.mlp.0",
            &pooled_slots,
            &mlp0,
            &b0,
            &hidden,
            l,
            BIAS_RELU,
        )?);
        prefix.push(gemm(
            ctx,
            "dmoe.mlp.2",
            &hidden,
            &mlp2,
            &b2,
            &latents,
            l,
            BIAS,
        )?);
        let gate_steps = gate(
            ctx,
            "dmoe.gate",
            &pooled_fc,
            &gate_w,
            &gate_b,
            cav,
            &gate_out,
            l,
            c,
        )?;
        gate_steps.into_iter().for_each(|s| prefix.push(s));

        // Linear path: h_mix = sum a~_k h_k; W = h_mix D + b; F_res = F_c + conv(F_c, W).
        let mut linear = Schedule::new();
        linear.push(gated_sum(
            ctx,
            "dmoe.mix_latent",
            &gate_out,
            &latents,
            &latents,
            &mixed,
            l,
            latent,
            false,
        )?);
        linear.push(gemm(
            ctx,
            "dmoe.generate_mixed",
            &mixed,
            &generator,
            &gen_bias,
            &kernel_mix,
            1,
            BIAS,
        )?);
        linear.push(conv3x3(
            ctx,
            "dmoe.conv_mixed",
            conv(1),
            residual,
            f_c,
            &kernel_mix,
            &one,
            &no_bias,
            &f_res,
        )?);

        // Per-expert path: every W_k, every E_k in one dispatch, then F_res = F_c + sum a~_k E_k.
        let mut per_expert = Schedule::new();
        per_expert.push(gemm(
            ctx,
            "dmoe.generate",
            &latents,
            &generator,
            &gen_bias,
            &kernels_all,
            l,
            BIAS,
        )?);
        per_expert.push(conv3x3(
            ctx,
            "dmoe.experts",
            conv(l),
            ConvFlags::default(),
            f_c,
            &kernels_all,
            cav,
            &no_bias,
            &experts,
        )?);
        per_expert.push(gated_sum(
            ctx,
            "dmoe.gated_sum",
            &gate_out,
            &experts,
            f_c,
            &f_res,
            l,
            c * area,
            true,
        )?);

        // Channel attention (gain = sigmoid(MLP(mean_hw F_res))) and BatchNorm, in one affine.
        let mut suffix = Schedule::new();
        let mut keep = vec![
            pooled_slots,
            pooled_fc,
            hidden,
            latents,
            mixed,
            kernel_mix,
            kernels_all,
            f_res.clone(),
            one,
            no_bias,
            b0,
            b2,
            gen_bias,
            gate_w,
            gate_b,
        ];
        let mut weights = vec![mlp0, mlp2, generator];
        let gain = match &w.channel_attention {
            Some(ca) => {
                let r4 = ca.fc0.out_dim;
                let pooled = ctx.storage("dmoe.ca.pooled", f32s(c));
                let squeezed = ctx.storage("dmoe.ca.hidden", f32s(r4));
                let gain = ctx.storage("dmoe.ca.gain", f32s(c));
                let (fc0, fc2) = (
                    GemmWeight::from_matrix(ctx, "dmoe.ca.fc.0", &ca.fc0),
                    GemmWeight::from_matrix(ctx, "dmoe.ca.fc.2", &ca.fc2),
                );
                let (fb0, fb2) = (
                    vector("dmoe.ca.fc.0.bias", &ca.fc0_bias),
                    vector("dmoe.ca.fc.2.bias", &ca.fc2_bias),
                );
                suffix.push(spatial_mean(ctx, "dmoe.ca.pool", &f_res, &pooled, c, area)?);
                suffix.push(gemm(
                    ctx,
                    "dmoe.ca.fc.0",
                    &pooled,
                    &fc0,
                    &fb0,
                    &squeezed,
                    1,
                    BIAS_RELU,
                )?);
                suffix.push(gemm(
                    ctx,
                    "dmoe.ca.fc.2",
                    &squeezed,
                    &fc2,
                    &fb2,
                    &gain,
                    1,
                    BIAS_SIGMOID,
                )?);
                keep.extend([pooled, squeezed, fb0, fb2]);
                weights.extend([fc0, fc2]);
                gain
            }
            None => vector("dmoe.ca.none", &vec![1.0; c]),
        };
        let (scale, shift) = match &w.norm {
            Some((s, t)) => (vector("dmoe.norm.scale", s), vector("dmoe.norm.shift", t)),
            None => (
                vector("dmoe.norm.none_scale", &vec![1.0; c]),
                vector("dmoe.norm.none_shift", &vec![0.0; c]),
            ),
        };
        suffix.push(channel_affine(
            ctx,
            "dmoe.excite_and_norm",
            &f_res,
            &gain,
            &scale,
            &shift,
            &fused,
            c,
            area,
        )?);
        keep.extend([gain, scale, shift]);
        Ok(DmoeGpu {
            prefix,
            linear,
            per_expert,
            suffix,
            gate: gate_out,
            experts,
            fused,
            _keep: keep,
            _weights: weights,
        })
    }
}

/// The paper's diagnostics over the real experts, from E_k and F_c (host, f64).
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostics {
    /// E_k of the real experts [K, C, H, W].
    pub experts: Vec<f32>,
    /// Per-expert activation maps: mean over channels of E_k, [K, H, W].
    pub activation: Vec<f32>,
    /// 1 - mean over pairs of cos(mean_hw E_i, mean_hw E_j); 0 with fewer than two experts.
    pub pcd: f64,
    /// mean_k (d_pos + beta max(0, d_pos - d_neg + m)), m = 0.5, beta = 1.
    pub deml: f64,
    /// (d_pos, d_neg) per expert; d_neg is infinite for a single expert.
    pub deml_terms: Vec<(f64, f64)>,
}

pub fn diagnostics(experts: &[f32], f_c: &[f32], k: usize, channels: usize) -> Diagnostics {
    let d = f_c.len();
    let area = d / channels;
    let e = |i: usize| &experts[i * d..(i + 1) * d];
    let means: Vec<Vec<f64>> = (0..k)
        .map(|i| {
            e(i).chunks(area)
                .map(|p| p.iter().map(|&v| v as f64).sum::<f64>() / area as f64)
                .collect()
        })
        .collect();
    let cos = |a: &[f64], b: &[f64]| {
        let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let (na, nb) = (
            a.iter().map(|x| x * x).sum::<f64>().sqrt(),
            b.iter().map(|x| x * x).sum::<f64>().sqrt(),
        );
        dot / (na * nb).max(1e-8)
    };
    let mut sims = Vec::new();
    for i in 0..k {
        for j in i + 1..k {
            sims.push(cos(&means[i], &means[j]));
        }
    }
    let pcd = if sims.is_empty() {
        0.0
    } else {
        1.0 - sims.iter().sum::<f64>() / sims.len() as f64
    };
    let dist = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
            .sum::<f64>()
            / d as f64
    };
    let (margin, beta) = (0.5, 1.0);
    let deml_terms: Vec<(f64, f64)> = (0..k)
        .map(|i| {
            let d_pos = dist(e(i), f_c);
            let d_neg = (0..k)
                .filter(|&j| j != i)
                .map(|j| dist(e(i), e(j)))
                .fold(f64::INFINITY, f64::min);
            (d_pos, d_neg)
        })
        .collect();
    let deml = if k == 0 {
        0.0
    } else {
        deml_terms
            .iter()
            .map(|&(p, n)| p + beta * (p - n + margin).max(0.0))
            .sum::<f64>()
            / k as f64
    };
    let mut activation = vec![0.0f32; k * area];
    for i in 0..k {
        let map = &mut activation[i * area..(i + 1) * area];
        for plane in e(i).chunks(area) {
            for (a, &v) in map.iter_mut().zip(plane) {
                *a += v / channels as f32;
            }
        }
    }
    Diagnostics {
        experts: experts[..k * d].to_vec(),
        activation,
        pcd,
        deml,
        deml_terms,
    }
}
