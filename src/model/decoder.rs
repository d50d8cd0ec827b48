//! The decoder and segmentation heads (docs/numerics.md section 5): per stage
//! conv3x3 -> BN -> ReLU -> nearest x2 -> conv3x3 -> BN -> ReLU, then a 3x3 conv per head,
//! softmax and argmax. BatchNorms are folded into the convs at load; the conv of the upsampled
//! map runs as four 2x2 sub-pixel convs of the stage's map (`ops::conv::subpixel_layout`, the
//! upsampled map is never stored); both heads are one conv over their stacked output channels.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Handle, ReadPlan, Readback, Schedule, Tensor};
use crate::model::layers::{BatchNorm, Conv2d};
use crate::model::weights::Vb;
use crate::model::Weights;
use crate::ops::segmentation::segmentation;

/// A segmentation head: its name in the outputs, class count and first channel in the stacked
/// head logits.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Head {
    pub name: &'static str,
    pub classes: usize,
    pub start: usize,
}

pub struct DecoderWeights {
    /// Two 3x3 convs per stage, deepest first, BatchNorm folded.
    pub convs: Vec<Conv2d>,
    pub heads: Vec<Head>,
    /// Both heads stacked into one 3x3 conv.
    pub head_conv: Conv2d,
}

/// `decoder.decoder.{k}` (Conv2d 3x3 with bias) and the BatchNorm `{k + 1}` after it, folded.
fn conv_bn(vb: &Vb, k: usize, io: (usize, usize)) -> Result<Conv2d> {
    let bn = BatchNorm::load(&vb.pp(k + 1), io.1)?;
    Ok(Conv2d::load(&vb.pp(k), io, (3, 1, 1), true)?.folded(&bn))
}

impl DecoderWeights {
    /// The decoder's and heads' tensors, or `None` for a model without a segmentation head;
    /// their sizes come from the config, checked there.
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let cfg = &w.config;
        let Some(head) = cfg.segmentation() else {
            return Ok(None);
        };
        let vb = w.vb().pp("decoder").pp("decoder");
        let (input_dim, ch) = (head.decoder.input_dim, &head.decoder.num_ch_dec);
        // Stages run from the deepest (num_ch_dec[L-1]) to the shallowest (num_ch_dec[0]):
        // Conv, BN, ReLU, Upsample, Conv, BN, ReLU (six modules a stage).
        let mut convs = Vec::new();
        let mut cin = input_dim;
        for (s, &cout) in ch.iter().rev().enumerate() {
            convs.push(conv_bn(&vb, 6 * s, (cin, cout))?);
            convs.push(conv_bn(&vb, 6 * s + 3, (cout, cout))?);
            cin = cout;
        }
        // Stack the live heads (`seg_head.{name}_head`, 3x3 with bias) into one conv.
        let seg_dim = head.seg_head_dim;
        let (mut weight, mut bias, mut heads) = (Vec::new(), Vec::new(), Vec::new());
        for (name, n) in head.heads_classes() {
            let head = Conv2d::load(
                &w.vb().pp("seg_head").pp(format!("{name}_head")),
                (seg_dim, n),
                (3, 1, 1),
                true,
            )?;
            weight.extend(head.weight);
            bias.extend(head.bias.unwrap_or_default());
            heads.push(Head {
                name,
                classes: n,
                start: heads.iter().map(|h: &Head| h.classes).sum(),
            });
        }
        Ok(Some(DecoderWeights {
            convs,
            head_conv: Conv2d {
                name: "seg_head".into(),
                in_channels: seg_dim,
                out_channels: bias.len(),
                kernel: 3,
                stride: 1,
                padding: 1,
                weight,
                bias: Some(bias),
                scale: None,
            },
            heads,
        }))
    }
}

/// One segmentation head's result.
#[derive(Clone, Debug)]
pub struct Segmentation {
    /// `dynamic` (0 background, 1 vehicle) or `static` (0 background, 1 road, 2 lane).
    pub name: &'static str,
    pub classes: usize,
    /// Side of the square output map.
    pub size: usize,
    /// Argmax class per cell [S, S].
    pub map: Vec<u8>,
    /// Softmax probabilities [classes, S, S], with `RunOptions::probabilities`.
    pub prob: Option<Vec<f32>>,
    /// The head's logits [classes, S, S], with `RunOptions::dump`.
    pub logits: Option<Vec<f32>>,
}

/// Where the heads' outputs lie in a frame's readback: per head its class map and
/// (optionally) probabilities, and the stacked logits.
pub struct HeadReads {
    heads: Vec<(Handle, Option<Handle>)>,
    logits: Option<Handle>,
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
        config: &crate::model::ModelConfig,
        w: &DecoderWeights,
        input: &Tensor,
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
        let padded = |c: &Conv2d| c.out_channels.next_multiple_of(4);
        let mut largest = 0;
        for (s, pair) in w.convs.chunks(2).enumerate() {
            let a = (h << s) * (wd << s);
            largest = largest
                .max(padded(&pair[0]) * a)
                .max(padded(&pair[1]) * a * 4);
        }
        let ping = ctx.tensor("decoder.ping", &[largest]);
        let pong = ctx.tensor("decoder.pong", &[largest]);
        // Every buffer a step reads lives as long as its bind group: nothing else is kept.
        let mut schedule = Schedule::new();
        let mut src = input.clone();
        for pair in w.convs.chunks(2) {
            // conv, BN, ReLU at the stage's input size
            let c0 = pair[0].upload_3x3(ctx, false)?;
            let mid = ping.view(&[c0.out_channels, h, wd])?;
            schedule.push(c0.forward(ctx, (h, wd), &src, &mid, true)?);
            // nearest x2, conv, BN, ReLU: four sub-pixel 2x2 convs of the map
            h *= 2;
            wd *= 2;
            let c1 = pair[1].upload_3x3(ctx, true)?;
            let out = pong.view(&[c1.out_channels, h, wd])?;
            schedule.push(c1.forward(ctx, (h, wd), &mid, &out, true)?);
            src = out;
        }
        let area = h * wd;
        let head_conv = w.head_conv.upload_3x3(ctx, false)?;
        let logits = ctx.tensor("seg_head.logits", &[head_conv.out_channels, h, wd]);
        schedule.push(head_conv.forward(ctx, (h, wd), &src, &logits, false)?);
        let mut heads = Vec::new();
        for head in &w.heads {
            let prob = ctx.tensor(&format!("{}.prob", head.name), &[head.classes, h, wd]);
            let map = ctx.tensor(&format!("{}.map", head.name), &[h, wd]);
            schedule.push(segmentation(
                ctx,
                &format!("{}.softmax_argmax", head.name),
                &logits,
                (head.start, head.classes),
                &prob,
                &map,
            )?);
            heads.push(HeadGpu {
                head: head.clone(),
                prob: prob.buffer().clone(),
                map: map.buffer().clone(),
            });
        }
        debug_assert_eq!(area, h * wd);
        Ok(DecoderGpu {
            schedule,
            heads,
            size: h,
            logits: logits.buffer().clone(),
        })
    }
}

impl DecoderGpu {
    /// What this stage hands the frame's read plan: every head's class map, and its
    /// probabilities and the logits when asked.
    pub fn plan<'a>(
        &'a self,
        plan: &mut ReadPlan<'a>,
        probabilities: bool,
        logits: bool,
    ) -> HeadReads {
        HeadReads {
            heads: self
                .heads
                .iter()
                .map(|h| (plan.add(&h.map), plan.add_if(probabilities, &h.prob)))
                .collect(),
            logits: plan.add_if(logits, &self.logits),
        }
    }

    /// The heads' results from a frame's readback.
    pub fn read(&self, back: &Readback, reads: &HeadReads) -> Vec<Segmentation> {
        let (size, area) = (self.size, self.size * self.size);
        let logits = reads.logits.map(|h| back.f32(h));
        self.heads
            .iter()
            .zip(&reads.heads)
            .map(|(h, &(map, prob))| Segmentation {
                name: h.head.name,
                classes: h.head.classes,
                size,
                map: back.bytes(map).chunks(4).map(|w| w[0]).collect(),
                prob: prob.map(|p| back.f32(p)),
                logits: logits.as_ref().map(|l| {
                    let start = h.head.start * area;
                    l[start..start + h.head.classes * area].to_vec()
                }),
            })
            .collect()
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
