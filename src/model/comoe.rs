//! CoMoE and the FusionModule, as the CoBEVMoE authors released them (docs/numerics.md section 6;
//! godk0509/CoBEVMoE `opencood/models/cobevmoe.py`).
//!
//! Released forward, per frame (X_k the warped slot maps, m the cav mask, F_c SwapFusion's map):
//! `z_k = pool(X_k)`, `h_k = mlplist[k](z_k)` (one MLP per slot), `W_k = deconv(h_k)` reshaped
//! to a 3x3 kernel, `E_k = conv(pad(F_c), W_k)`, `a = softmax(gate(mean F_c) m + (1 - m) fill)`,
//! `F_res = F_c + w_res sum_k a_k E_k`; then the FusionModule: S = [X_0 .. X_{L-1}, F_res],
//! `v = sigmoid(se.3(ReLU(se.1(mean S))))`, `fused = ReLU(BN(conv1x1(v * S)))`.
//!
//! Two schedules compute F_res. The default is the linear path: the experts share pad(F_c) and
//! the a_k sum to 1, so `sum_k a_k E_k = conv(pad(F_c), reshape((sum_k a_k h_k) D + b))`: one
//! generator product and one convolution. The per-expert path (diagnostics) generates every
//! W_k, convolves all L experts in one dispatch (padded ones too: DEML counts them) and takes
//! the gated sum. Padded slots' maps are zero, so the FusionModule's conv skips their columns.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Handle, ReadPlan, Readback, Schedule, Step, Tensor};
use crate::model::config::{ComoeConfig, FusionModuleConfig};
use crate::model::layers::{BatchNorm, Linear};
use crate::model::weights::Vb;
use crate::model::{ModelConfig, TensorData, Weights};
use crate::ops::comoe::{fusion_weights, gate, gated_sum, pool, slot_linear, spatial_mean};
use crate::ops::conv::{conv3x3, kernel_layout, ConvFlags, ConvShape};
use crate::ops::gemm::{gemm, Activation, Epilogue, GemmWeight};

/// `mlplist.{k}`: `fc1` (ReLU) and `fc2`, one per slot.
pub struct SlotMlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

pub struct ComoeWeights {
    pub config: ComoeConfig,
    pub module: FusionModuleConfig,
    /// `comoe.mlplist`, one per slot.
    pub mlplist: Vec<SlotMlp>,
    /// `kernel_generator.deconv` (a ConvTranspose2d(latent, C*C, 3) of a 1x1 map is a
    /// product): its weight as a [latent, C*C*9] matrix, columns in the dynamic-conv kernel's
    /// (tap, in, out) order (`ops::conv::kernel_layout`), still in its file dtype.
    pub generator: TensorData,
    /// `[C*C*9]` in the same column order (each output channel's bias repeated over its taps).
    pub generator_bias: Vec<f32>,
    /// `moe.gate`: [L, C].
    pub gate: Linear,
    /// `fusion_module.se.1` and `.3` (1x1 convs of the squeezed maps), zero-padded to
    /// multiples of 4 (exact: ReLU(0) = 0, and padded weights are zero).
    pub se1: Linear,
    pub se3: Linear,
    /// `fusion_module.conv` (1x1 over [X_0 .. X_{L-1}, F_res]) with `fusion_module.bn`
    /// folded in: [out, (L+1) C].
    pub conv: Linear,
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

impl ComoeWeights {
    /// The `comoe.*` and `fusion_module.*` tensors, or `None` for a plain CoBEVT model (no
    /// `comoe` in the config, no such tensor in the file).
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let names = w.names();
        if names.iter().any(|n| n.starts_with("dmoe.")) {
            return Err(Error::Config(crate::model::config::DMOE_REPLACED.into()));
        }
        let cfg = &w.config;
        let (Some(config), Some(module)) = (&cfg.comoe, &cfg.fusion_module) else {
            if let Some(n) = names
                .iter()
                .find(|n| n.starts_with("comoe.") || n.starts_with("fusion_module."))
            {
                return Err(Error::Config(format!(
                    "the file holds {n} but its config has no 'comoe' and 'fusion_module' sections"
                )));
            }
            return Ok(None);
        };
        let (c, l) = (cfg.channels(), cfg.slots());
        let (p, hidden, latent) = (
            config.mlp_input_dim,
            config.mlp_hidden_dim,
            config.latent_dim,
        );
        let vb = w.vb().pp("comoe");
        // Sizes come from the config, which is only trusted once the tensors' shapes agree.
        let mlplist = (0..l)
            .map(|k| {
                let vb = vb.pp("mlplist").pp(k);
                Ok(SlotMlp {
                    fc1: Linear::load(&vb.pp("fc1"), hidden, p, true)?,
                    fc2: Linear::load(&vb.pp("fc2"), latent, hidden, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;

        let g = vb.pp("kernel_generator").pp("deconv");
        let deconv = g.float("weight", &[latent, c * c, 3, 3])?;
        let index: Vec<usize> = kernel_layout(c, c, c)
            .into_iter()
            .map(|i| i.expect("square, unpadded"))
            .collect();
        let generator = match &deconv {
            TensorData::F16(bits) => TensorData::F16(permute(bits, latent, &index)),
            other => TensorData::F32(permute(&other.to_f32(), latent, &index)),
        };
        let bias = g.f32("bias", &[c * c])?;
        let generator_bias = index.iter().map(|&old| bias[old / 9]).collect();

        let fm: Vb = w.vb().pp("fusion_module");
        let maps = l + 1;
        let att = module.attention_channels(l);
        let (att4, maps4) = (att.next_multiple_of(4), maps.next_multiple_of(4));
        let out = module.out_channels;
        let se = fm.pp("se");
        Ok(Some(ComoeWeights {
            config: config.clone(),
            module: module.clone(),
            mlplist,
            generator,
            generator_bias,
            gate: Linear::load(&vb.pp("moe").pp("gate"), l, c, true)?,
            se1: Linear::load_1x1(&se.pp(1), att, maps * c, true)?.padded(att4, maps * c),
            se3: Linear::load_1x1(&se.pp(3), maps, att, true)?.padded(maps4, att4),
            // conv then BatchNorm (eval), folded: y = s (W x + b) + shift.
            conv: Linear::load_1x1(&fm.pp("conv"), out, maps * c, true)?
                .folded(&BatchNorm::load(&fm.pp("bn"), out)?),
        }))
    }
}

/// The CoMoE + FusionModule stage on the GPU. It reads the warped slots, the cav mask, the
/// number of slots with agents and F_c; `prefix`, then `linear` or `per_expert`, then the
/// FusionModule (`module`, and the slot product built for this frame's agent count) make the
/// stage of a frame.
pub struct ComoeGpu {
    pub prefix: Schedule,
    pub linear: Schedule,
    pub per_expert: Schedule,
    pub module: Schedule,
    /// The FusionModule conv over the slot maps, for 1..=L slots with agents; the F_res part
    /// that finishes it is `finish`.
    slot_conv: Vec<Step>,
    finish: Step,
    /// a `[L]`
    pub gate: wgpu::Buffer,
    /// E_k [L, C, H, W], written by the per-expert path only.
    pub experts: wgpu::Buffer,
    pub f_res: wgpu::Buffer,
    /// The SE weights v [L+1] (slots, then F_res), padded to a multiple of 4.
    pub se_weights: wgpu::Buffer,
    /// The stage's output [out_channels, H, W]: what the decoder reads.
    pub fused: Tensor,
}

const BIAS: Epilogue = Epilogue {
    bias: true,
    ..Epilogue::NONE
};
const BIAS_RELU: Epilogue = Epilogue {
    bias: true,
    activation: Activation::Relu,
    ..Epilogue::NONE
};
const BIAS_SIGMOID: Epilogue = Epilogue {
    bias: true,
    activation: Activation::Sigmoid,
    ..Epilogue::NONE
};

/// Where CoMoE's outputs lie in a frame's readback.
pub struct ComoeReads {
    gate: Handle,
    se_weights: Handle,
    f_res: Option<Handle>,
    experts: Option<Handle>,
}

/// CoMoE's outputs of one frame: the gate `[L]`, the SE weights [L + 1], and when asked F_res
/// [C, H, W] and every slot's expert [L, C, H, W].
pub struct ComoeOutputs {
    pub gate: Vec<f32>,
    pub se_weights: Vec<f32>,
    pub f_res: Option<Vec<f32>>,
    pub experts: Option<Vec<f32>>,
}

/// The GPU tensors a CoMoE stage reads: the frame's warped slot maps [L, C, H, W], cav mask
/// `[L]`, slots-with-agents count (one u32) and F_c [C, H, W].
pub struct ComoeInputs<'a> {
    pub warped: &'a Tensor,
    pub cav: &'a Tensor,
    pub used: &'a Tensor,
    pub f_c: &'a Tensor,
}

/// Every slot's layer stacked: weights [L, out, in] and biases [L, out], as `slot_linear`
/// takes them.
fn stacked(ctx: &GpuContext, name: &str, layers: &[&Linear]) -> (Tensor, Tensor) {
    let (out, inp) = (layers[0].out_dim(), layers[0].in_dim());
    let w: Vec<f32> = layers.iter().flat_map(|l| l.weight.to_f32()).collect();
    let b: Vec<f32> = layers
        .iter()
        .flat_map(|l| l.bias.clone().unwrap_or_default())
        .collect();
    (
        ctx.tensor_from(&format!("{name}.weight"), &[layers.len(), out, inp], &w),
        ctx.tensor_from(&format!("{name}.bias"), &[layers.len(), out], &b),
    )
}

impl ComoeGpu {
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &ComoeWeights,
        input: ComoeInputs,
    ) -> Result<Self> {
        let (l, c, h, wd) = (
            config.slots(),
            config.channels(),
            config.height(),
            config.width(),
        );
        let m = &w.config;
        let (area, latent, taps) = (h * wd, m.latent_dim, c * c * 9);
        let (hidden, out) = (m.mlp_hidden_dim, w.module.out_channels);
        let vector = |label: &str, v: &[f32]| ctx.tensor_from(label, &[v.len()], v);
        let ComoeInputs {
            warped,
            cav,
            used,
            f_c,
        } = input;

        let z = ctx.tensor("comoe.z", &[l, m.mlp_input_dim]);
        let pooled_fc = ctx.tensor("comoe.pooled_f_c", &[c]);
        let hid = ctx.tensor("comoe.mlplist.hidden", &[l, hidden]);
        let latents = ctx.tensor("comoe.h", &[l, latent]);
        let gate_out = ctx.tensor("comoe.gate", &[l]);
        let mixed = ctx.tensor("comoe.h_mix", &[1, latent]);
        let kernel_mix = ctx.tensor("comoe.kernel_mix", &[1, taps]);
        let kernels_all = ctx.tensor("comoe.kernels", &[l, taps]);
        let experts = ctx.tensor("comoe.experts", &[l, c, h, wd]);
        let f_res = ctx.tensor("comoe.f_res", &[c, h, wd]);
        let fused = ctx.tensor("fusion_module.fused", &[out, h, wd]);
        let ones = vector("comoe.all_slots", &vec![1.0; l]);
        let one = vector("comoe.one_set", &[1.0]);
        let conv = |sets| ConvShape {
            sets,
            in_channels: c,
            out_channels: c,
            height: h,
            width: wd,
        };
        // The experts' kernels are generated each frame.
        let expert_conv = ConvFlags {
            padding: m.padding_mode,
            per_frame_weights: true,
            ..Default::default()
        };
        let scale = m.moe_scale();

        let generator = GemmWeight::from_kn(
            ctx,
            "comoe.kernel_generator.deconv.weight",
            &w.generator,
            latent,
            taps,
        );
        let gen_bias = vector("comoe.kernel_generator.deconv.bias", &w.generator_bias);
        // The linear path generates w_res * W_mix directly: its bias scales with it.
        let gen_bias_scaled = if scale == 1.0 {
            gen_bias.clone()
        } else {
            let scaled: Vec<f32> = w.generator_bias.iter().map(|b| b * scale).collect();
            vector("comoe.kernel_generator.deconv.bias_scaled", &scaled)
        };

        // z_k = pool(X_k); h_k = mlplist[k](z_k); a = gate(mean_hw F_c)
        let mut prefix = Schedule::new();
        prefix.push(pool(
            ctx,
            "comoe.pool",
            m.pooling(),
            (warped, [l, c, h, wd]),
            cav,
            &z,
        )?);
        prefix.push(spatial_mean(
            ctx,
            "comoe.pool_f_c",
            (f_c, area),
            &pooled_fc,
            0,
        )?);
        let fc1: Vec<&Linear> = w.mlplist.iter().map(|m| &m.fc1).collect();
        let fc2: Vec<&Linear> = w.mlplist.iter().map(|m| &m.fc2).collect();
        let (fc1_w, fc1_b) = stacked(ctx, "comoe.mlplist.fc1", &fc1);
        let (fc2_w, fc2_b) = stacked(ctx, "comoe.mlplist.fc2", &fc2);
        prefix.push(slot_linear(
            ctx,
            "comoe.mlplist.fc1",
            &z,
            (&fc1_w, &fc1_b),
            &hid,
            [l, hidden, m.mlp_input_dim],
            true,
        )?);
        prefix.push(slot_linear(
            ctx,
            "comoe.mlplist.fc2",
            &hid,
            (&fc2_w, &fc2_b),
            &latents,
            [l, latent, hidden],
            false,
        )?);
        prefix.push(gate(
            ctx,
            "comoe.moe.gate",
            &pooled_fc,
            (
                &vector("comoe.moe.gate.weight", &w.gate.weight.to_f32()),
                &vector(
                    "comoe.moe.gate.bias",
                    w.gate.bias.as_deref().unwrap_or_default(),
                ),
            ),
            cav,
            &gate_out,
            m.mask_fill_value as f32,
        )?);

        // Linear path: h_mix = w_res sum a_k h_k; W = h_mix D + w_res b; one conv of pad(F_c).
        let mut linear = Schedule::new();
        linear.push(gated_sum(
            ctx,
            "comoe.mix_latent",
            (&gate_out, &latents),
            None,
            &mixed,
            scale,
        )?);
        linear.push(gemm(
            ctx,
            "comoe.generate_mixed",
            &mixed,
            &generator,
            Some(&gen_bias_scaled),
            &kernel_mix,
            BIAS,
        )?);
        linear.push(conv3x3(
            ctx,
            "comoe.conv_mixed",
            conv(1),
            ConvFlags {
                residual: m.use_residual,
                ..expert_conv
            },
            f_c,
            (&kernel_mix, &one, None),
            &f_res,
        )?);

        // Per-expert path: every W_k, every E_k in one dispatch, then the gated sum. Only
        // diagnostics frames run it: a cold start does not compile it ahead.
        let per_expert = ctx.as_optional(|| -> Result<Schedule> {
            let mut s = Schedule::new();
            s.push(gemm(
                ctx,
                "comoe.generate",
                &latents,
                &generator,
                Some(&gen_bias),
                &kernels_all,
                BIAS,
            )?);
            s.push(conv3x3(
                ctx,
                "comoe.experts",
                conv(l),
                expert_conv,
                f_c,
                (&kernels_all, &ones, None),
                &experts,
            )?);
            s.push(gated_sum(
                ctx,
                "comoe.gated_sum",
                (&gate_out, &experts),
                m.use_residual.then_some(f_c),
                &f_res,
                scale,
            )?);
            Ok(s)
        })?;

        // FusionModule: squeeze-excitation over [X_0 .. X_{L-1}, F_res], this frame's conv
        // weights (v folded in), then the conv as two products into `fused`.
        let maps = l + 1;
        let squeezed = ctx.tensor("fusion_module.squeeze", &[1, maps * c]);
        let se_hidden = ctx.tensor("fusion_module.se.1.out", &[1, w.se1.out_dim()]);
        let se_weights = ctx.tensor("fusion_module.se.3.out", &[1, w.se3.out_dim()]);
        let (se1, se3) = (w.se1.upload(ctx), w.se3.upload(ctx));
        let a_slots = ctx.tensor("fusion_module.conv.slots", &[out, l * c]);
        let a_res = ctx.tensor("fusion_module.conv.f_res", &[out, c]);
        let conv_w = vector("fusion_module.conv.weight", &w.conv.weight.to_f32());
        let mut row_bias = w.conv.bias.clone().unwrap_or_default();
        row_bias.resize(out.next_multiple_of(4), 0.0);
        let conv_b = vector("fusion_module.conv.bias", &row_bias);
        let mut module = Schedule::new();
        module.push(spatial_mean(
            ctx,
            "fusion_module.squeeze_slots",
            (warped, area),
            &squeezed,
            0,
        )?);
        module.push(spatial_mean(
            ctx,
            "fusion_module.squeeze_f_res",
            (&f_res, area),
            &squeezed,
            l * c,
        )?);
        // v = sigmoid(se.3(ReLU(se.1(squeezed))))
        module.push(se1.forward(ctx, &squeezed, &se_hidden, BIAS_RELU)?);
        module.push(se3.forward(ctx, &se_hidden, &se_weights, BIAS_SIGMOID)?);
        module.push(fusion_weights(
            ctx,
            "fusion_module.conv_weights",
            [out, l, c],
            (&conv_w, &se_weights.view(&[maps])?, used),
            &a_slots,
            &a_res,
        )?);
        // fused = A_slots X[..used]; then fused = ReLU(A_res F_res + b + fused).
        let slot_conv = (1..=l)
            .map(|n| {
                gemm(
                    ctx,
                    &format!("fusion_module.conv_slots.{n}"),
                    &a_slots.view(&[out, n * c])?,
                    &GemmWeight::maps(warped.buffer(), n * c, area),
                    None,
                    &fused,
                    Epilogue::NONE,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let finish = gemm(
            ctx,
            "fusion_module.conv_f_res",
            &a_res,
            &GemmWeight::maps(f_res.buffer(), c, area),
            Some(&conv_b),
            &fused,
            Epilogue {
                bias: true,
                activation: Activation::Relu,
                accumulate_first: true,
                row_bias: true,
                ..Epilogue::NONE
            },
        )?;
        Ok(ComoeGpu {
            prefix,
            linear,
            per_expert,
            module,
            slot_conv,
            finish,
            gate: gate_out.buffer().clone(),
            experts: experts.buffer().clone(),
            f_res: f_res.buffer().clone(),
            se_weights: se_weights.buffer().clone(),
            fused,
        })
    }

    /// What this stage hands the frame's read plan: the gate and the SE weights always, F_res
    /// when asked (`f_res`), the experts with the per-expert path (`experts`).
    pub fn plan<'a>(&'a self, plan: &mut ReadPlan<'a>, f_res: bool, experts: bool) -> ComoeReads {
        ComoeReads {
            gate: plan.add(&self.gate),
            se_weights: plan.add(&self.se_weights),
            f_res: plan.add_if(f_res, &self.f_res),
            experts: plan.add_if(experts, &self.experts),
        }
    }

    /// The stage's results from a frame's readback, for a model of `slots` slots.
    pub fn read(&self, back: &Readback, reads: &ComoeReads, slots: usize) -> ComoeOutputs {
        let mut se_weights = back.f32(reads.se_weights);
        se_weights.truncate(slots + 1);
        ComoeOutputs {
            gate: back.f32(reads.gate),
            se_weights,
            f_res: reads.f_res.map(|h| back.f32(h)),
            experts: reads.experts.map(|h| back.f32(h)),
        }
    }

    /// The stage's dispatches for a frame with `used` slots holding agents.
    pub fn steps(&self, used: usize, per_expert: bool) -> impl Iterator<Item = &Step> {
        let path = if per_expert {
            &self.per_expert
        } else {
            &self.linear
        };
        let slots = &self.slot_conv[used.clamp(1, self.slot_conv.len()) - 1];
        self.prefix
            .steps
            .iter()
            .chain(&path.steps)
            .chain(&self.module.steps)
            .chain([slots, &self.finish])
    }
}

/// The diagnostics of one frame, from the experts of all L slots and F_c (host, f64).
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostics {
    /// E_k of the slots that hold agents, in slot order [K, C, H, W].
    pub experts: Vec<f32>,
    /// Per-expert activation maps: mean over channels of E_k, [K, H, W].
    pub activation: Vec<f32>,
    /// 1 - mean over pairs of real experts of cos(mean_hw E_i, mean_hw E_j); 0 for fewer than 2.
    pub pcd: f64,
    /// The released DEML (its `improved_triplet_loss`, margin 0.5, weight 1).
    pub deml: f64,
    /// (d_pos, d_neg) per slot, padded slots included (d_neg is infinite for one slot).
    pub deml_terms: Vec<(f64, f64)>,
}

/// `experts` [L, C, H, W] (every slot), `f_c` [C, H, W], `cav` `[L]`.
pub fn diagnostics(experts: &[f32], f_c: &[f32], cav: &[f32], channels: usize) -> Diagnostics {
    let d = f_c.len();
    let area = d / channels;
    let l = cav.len();
    let e = |i: usize| &experts[i * d..(i + 1) * d];
    let real: Vec<usize> = (0..l).filter(|&k| cav[k] > 0.0).collect();
    let means: Vec<Vec<f64>> = real
        .iter()
        .map(|&i| {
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
    for i in 0..means.len() {
        for j in i + 1..means.len() {
            sims.push(cos(&means[i], &means[j]));
        }
    }
    let pcd = if sims.is_empty() {
        0.0
    } else {
        1.0 - sims.iter().sum::<f64>() / sims.len() as f64
    };
    // The released loss: mean squared distances over D = C H W; the hard negative is the
    // nearest other slot's expert, padded slots included; averaged over the real slots.
    let dist = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
            .sum::<f64>()
            / d as f64
    };
    let deml_terms: Vec<(f64, f64)> = (0..l)
        .map(|i| {
            let d_pos = dist(e(i), f_c);
            let d_neg = (0..l)
                .filter(|&j| j != i)
                .map(|j| dist(e(i), e(j)))
                .fold(f64::INFINITY, f64::min);
            (d_pos, d_neg)
        })
        .collect();
    let margin = 0.5;
    let valid: f64 = cav.iter().map(|&m| (m > 0.0) as u8 as f64).sum::<f64>() + 1e-6;
    let (pos, neg) = (0..l)
        .filter(|&k| cav[k] > 0.0)
        .fold((0.0, 0.0), |(p, n), k| {
            let (d_pos, d_neg) = deml_terms[k];
            (p + d_pos, n + (d_pos - d_neg + margin).max(0.0))
        });
    let deml = pos / valid + neg / valid;
    let mut activation = vec![0.0f32; real.len() * area];
    let mut kept = Vec::with_capacity(real.len() * d);
    for (n, &i) in real.iter().enumerate() {
        let map = &mut activation[n * area..(n + 1) * area];
        for plane in e(i).chunks(area) {
            for (a, &v) in map.iter_mut().zip(plane) {
                *a += v / channels as f32;
            }
        }
        kept.extend_from_slice(e(i));
    }
    Diagnostics {
        experts: kept,
        activation,
        pcd,
        deml,
        deml_terms,
    }
}

impl crate::model::stage::Stage for ComoeGpu {
    fn name(&self) -> &'static str {
        "comoe"
    }

    fn steps(&self, frame: &crate::model::stage::FrameSpec) -> Vec<&Step> {
        ComoeGpu::steps(self, frame.used, frame.diagnostics).collect()
    }
}
