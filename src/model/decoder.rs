//! The decoder and segmentation heads (docs/numerics.md section 5): per stage
//! conv3x3 -> BN -> ReLU -> nearest x2 -> conv3x3 -> BN -> ReLU, then a 3x3 conv per head,
//! softmax and argmax. BatchNorms are folded into the convs at load; the conv of the upsampled
//! map runs as four 2x2 sub-pixel convs of the stage's map (`ops::conv::subpixel_layout`, the
//! upsampled map is never stored); both heads are one conv over their stacked output channels.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule};
use crate::model::{ModelConfig, Weights};
use crate::ops::conv::{conv3x3, conv_weights_for_kernel, ConvFlags, ConvShape};
use crate::ops::conv2d::fold_batch_norm;
use crate::ops::segmentation::segmentation;

/// One 3x3 conv, BatchNorm folded in: weights in PyTorch's [out, in, 3, 3], bias `[out]`.
pub struct Conv {
    pub in_channels: usize,
    pub out_channels: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Conv {
    pub fn padded_out(&self) -> usize {
        self.out_channels.next_multiple_of(4)
    }

    /// Weights and bias in the kernel's layout, which depends on whether the input is upsampled.
    pub fn kernel_weights(&self, upsample: bool) -> (Vec<f32>, Vec<f32>) {
        conv_weights_for_kernel(
            &self.weights,
            &self.bias,
            self.in_channels,
            self.out_channels,
            upsample,
        )
    }
}

/// A segmentation head: its name in the outputs, class count and first channel in the stacked
/// head logits.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Head {
    pub name: &'static str,
    pub classes: usize,
    pub start: usize,
}

pub struct DecoderWeights {
    /// Two convs per stage, BatchNorm folded.
    pub convs: Vec<Conv>,
    pub heads: Vec<Head>,
    /// Both heads stacked into one conv.
    pub head_conv: Conv,
}

/// A conv (and optionally the BatchNorm after it) from the file, folded and laid out.
fn conv_bn(w: &Weights, conv: &str, bn: Option<&str>, cin: usize, cout: usize) -> Result<Conv> {
    let mut weight = w.f32(&format!("{conv}.weight"), &[cout, cin, 3, 3])?;
    let mut bias = w.f32(&format!("{conv}.bias"), &[cout])?;
    if let Some(bn) = bn {
        fold_batch_norm(&mut weight, &mut bias, &w.batch_norm(bn, cout)?);
    }
    Ok(Conv {
        in_channels: cin,
        out_channels: cout,
        weights: weight,
        bias,
    })
}

impl DecoderWeights {
    /// The decoder's and heads' tensors; their sizes come from the config, checked there.
    pub fn load(w: &Weights) -> Result<Self> {
        let cfg = &w.config;
        let (input_dim, ch) = (cfg.decoder.input_dim, &cfg.decoder.num_ch_dec);
        // Stages run from the deepest (num_ch_dec[L-1]) to the shallowest (num_ch_dec[0]).
        let mut convs = Vec::new();
        let mut cin = input_dim;
        for (s, &cout) in ch.iter().rev().enumerate() {
            let k = 6 * s;
            convs.push(conv_bn(
                w,
                &format!("decoder.decoder.{k}"),
                Some(&format!("decoder.decoder.{}", k + 1)),
                cin,
                cout,
            )?);
            convs.push(conv_bn(
                w,
                &format!("decoder.decoder.{}", k + 3),
                Some(&format!("decoder.decoder.{}", k + 4)),
                cout,
                cout,
            )?);
            cin = cout;
        }
        let seg_dim = cfg.seg_head_dim;
        let names = cfg.heads_classes();
        // Stack the live heads' weights into one conv (PyTorch layout, then the kernel's).
        let total: usize = names.iter().map(|n| n.1).sum();
        let (mut weight, mut bias, mut heads) = (Vec::new(), Vec::new(), Vec::new());
        for (name, n) in names {
            let key = format!("seg_head.{name}_head");
            weight.extend(w.f32(&format!("{key}.weight"), &[n, seg_dim, 3, 3])?);
            bias.extend(w.f32(&format!("{key}.bias"), &[n])?);
            heads.push(Head {
                name,
                classes: n,
                start: heads.iter().map(|h: &Head| h.classes).sum(),
            });
        }
        Ok(DecoderWeights {
            convs,
            heads,
            head_conv: Conv {
                in_channels: seg_dim,
                out_channels: total,
                weights: weight,
                bias,
            },
        })
    }
}

/// One head's outputs on the GPU.
pub struct HeadGpu {
    pub head: Head,
    /// [classes, S, S]
    pub prob: wgpu::Buffer,
    /// [S, S] u32 class per cell
    pub map: wgpu::Buffer,
}

pub struct DecoderGpu {
    pub schedule: Schedule,
    pub heads: Vec<HeadGpu>,
    /// Output side S (the grid times 2^stages).
    pub size: usize,
    /// Both heads' logits stacked [channels padded to 4, S, S].
    pub logits: wgpu::Buffer,
}

impl DecoderGpu {
    /// The decoder reading `input` [C, H, W].
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &DecoderWeights,
        input: &wgpu::Buffer,
    ) -> Result<Self> {
        let (mut h, mut wd) = (config.height(), config.width());
        let stages = w.convs.len() / 2;
        let (out_h, out_w) = (h << stages, wd << stages);
        if out_h != out_w {
            return Err(Error::Config(format!(
                "the decoder output {out_h}x{out_w} must be square"
            )));
        }
        // Ping-pong buffers big enough for every stage's output.
        let mut largest = 0;
        for (s, pair) in w.convs.chunks(2).enumerate() {
            let a = (h << s) * (wd << s);
            largest = largest
                .max(pair[0].padded_out() * a)
                .max(pair[1].padded_out() * a * 4);
        }
        let ping = ctx.storage("decoder.ping", (largest * 4) as u64);
        let pong = ctx.storage("decoder.pong", (largest * 4) as u64);
        let one = ctx.storage_from("decoder.one", &[1.0f32]);
        // Every buffer a step reads lives as long as its bind group: nothing else is kept.
        let mut schedule = Schedule::new();
        let mut src = input.clone();
        let mut conv_step = |label: String,
                             conv: &Conv,
                             src: &wgpu::Buffer,
                             dst: &wgpu::Buffer,
                             height,
                             width,
                             upsample,
                             relu|
         -> Result<()> {
            let (weights, bias) = conv.kernel_weights(upsample);
            let weights = ctx.storage_from(&format!("{label}.weight"), &weights);
            let bias = ctx.storage_from(&format!("{label}.bias"), &bias);
            let shape = ConvShape {
                sets: 1,
                in_channels: conv.in_channels,
                out_channels: conv.padded_out(),
                height,
                width,
            };
            let flags = ConvFlags {
                bias: true,
                relu,
                upsample,
                ..Default::default()
            };
            schedule.push(conv3x3(
                ctx, &label, shape, flags, src, &weights, &one, &bias, dst,
            )?);
            Ok(())
        };
        for (s, pair) in w.convs.chunks(2).enumerate() {
            // conv, BN, ReLU at the stage's input size, then the conv of its x2 upsampling (four
            // sub-pixel 2x2 convs of the map), BN, ReLU at twice it.
            conv_step(
                format!("decoder.stage{s}.conv0"),
                &pair[0],
                &src,
                &ping,
                h,
                wd,
                false,
                true,
            )?;
            h *= 2;
            wd *= 2;
            conv_step(
                format!("decoder.stage{s}.conv1"),
                &pair[1],
                &ping,
                &pong,
                h,
                wd,
                true,
                true,
            )?;
            src = pong.clone();
        }
        let area = h * wd;
        let logits = ctx.storage("heads.logits", (w.head_conv.padded_out() * area * 4) as u64);
        conv_step(
            "heads.conv".into(),
            &w.head_conv,
            &src,
            &logits,
            h,
            wd,
            false,
            false,
        )?;
        let mut heads = Vec::new();
        for head in &w.heads {
            let prob = ctx.storage(
                &format!("{}.prob", head.name),
                (head.classes * area * 4) as u64,
            );
            let map = ctx.storage(&format!("{}.map", head.name), (area * 4) as u64);
            schedule.push(segmentation(
                ctx,
                &format!("{}.softmax_argmax", head.name),
                &logits,
                &prob,
                &map,
                head.classes,
                head.start,
                area,
            )?);
            heads.push(HeadGpu {
                head: head.clone(),
                prob,
                map,
            });
        }
        Ok(DecoderGpu {
            schedule,
            heads,
            size: h,
            logits,
        })
    }
}

/// IoU of one class as CoBEVT scores it per frame: zero when the class is absent from the
/// prediction or from the truth, else |P and T| / |P or T|.
pub fn iou(pred: &[u8], truth: &[u8], class: u8) -> f64 {
    let (mut inter, mut p, mut t) = (0usize, 0usize, 0usize);
    for (&a, &b) in pred.iter().zip(truth) {
        let (ia, ib) = (a == class, b == class);
        p += ia as usize;
        t += ib as usize;
        inter += (ia && ib) as usize;
    }
    if p == 0 || t == 0 {
        return 0.0;
    }
    inter as f64 / (p + t - inter) as f64
}

impl crate::model::stage::Stage for DecoderGpu {
    fn name(&self) -> &'static str {
        "decoder"
    }

    fn steps(&self, _frame: &crate::model::stage::FrameSpec) -> Vec<&crate::gpu::Step> {
        self.schedule.steps.iter().collect()
    }
}
