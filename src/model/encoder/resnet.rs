//! ResNet34 as the official `ResnetEncoder` runs it (torchvision's layout under
//! `encoder.encoder.`): conv1 7x7/2 -> BN -> ReLU -> max-pool 3x3/2 -> layer1..4 of basic blocks
//! (3x3 conv, BN, ReLU, 3x3 conv, BN, + the identity or a 1x1/2 conv + BN, ReLU). BatchNorms are
//! folded into their convs at load. The outputs of the layers `id_pick` names are kept for FAX.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Schedule};
use crate::model::Weights;
use crate::ops::conv2d::{
    conv2d, conv2d_ref, conv2d_weights, fold_batch_norm, max_pool, max_pool_ref, pool_out_size,
    Conv2dFlags, Conv2dShape,
};

/// ResNet34: basic blocks per layer and the layers' channels.
pub const BLOCKS: [usize; 4] = [3, 4, 6, 3];
pub const CHANNELS: [usize; 4] = [64, 128, 256, 512];

/// The (channels, (h, w)) of the ResNet layers `cfg.id_pick` names, at the model's image size.
pub fn picked_levels(cfg: &crate::model::EncoderConfig) -> Vec<(usize, (usize, usize))> {
    let sizes = ResnetWeights::layer_sizes((cfg.image_height, cfg.image_width));
    cfg.id_pick
        .iter()
        .map(|&i| (CHANNELS[i], sizes[i]))
        .collect()
}

/// A conv with its BatchNorm folded in: weights in torch's [out, in, k, k], bias `[out]`.
#[derive(Clone, Debug)]
pub struct ConvBn {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

impl ConvBn {
    /// `{conv}.weight` (no bias, as torchvision's) and BatchNorm `{bn}.*`, folded.
    fn load(
        w: &Weights,
        conv: &str,
        bn: &str,
        (cin, cout): (usize, usize),
        (kernel, stride, padding): (usize, usize, usize),
    ) -> Result<Self> {
        let mut weights = w.f32(&format!("{conv}.weight"), &[cout, cin, kernel, kernel])?;
        let mut bias = vec![0.0f32; cout];
        fold_batch_norm(&mut weights, &mut bias, &w.batch_norm(bn, cout)?);
        Ok(ConvBn {
            in_channels: cin,
            out_channels: cout,
            kernel,
            stride,
            padding,
            weights,
            bias,
        })
    }

    /// Input channels as the kernel takes them (in fours: the RGB stem reads a zero fourth).
    fn padded_in(&self) -> usize {
        self.in_channels.next_multiple_of(4)
    }

    pub fn shape(&self, images: usize, (h, w): (usize, usize)) -> Conv2dShape {
        Conv2dShape {
            images,
            in_channels: self.padded_in(),
            out_channels: self.out_channels,
            in_height: h,
            in_width: w,
            kernel: self.kernel,
            stride: self.stride,
            padding: self.padding,
        }
    }

    fn kernel_weights(&self) -> Vec<f32> {
        conv2d_weights(
            &self.weights,
            self.out_channels,
            self.in_channels,
            self.kernel,
            self.padded_in(),
            self.out_channels,
        )
    }

    /// CPU reference on an input with `padded_in` channels.
    fn reference(
        &self,
        x: &[f32],
        prior: &[f32],
        images: usize,
        hw: (usize, usize),
        flags: Conv2dFlags,
    ) -> Vec<f32> {
        let mut w = vec![0.0f32; self.out_channels * self.padded_in() * self.kernel * self.kernel];
        let taps = self.kernel * self.kernel;
        for o in 0..self.out_channels {
            for i in 0..self.in_channels {
                let from = (o * self.in_channels + i) * taps;
                let to = (o * self.padded_in() + i) * taps;
                w[to..to + taps].copy_from_slice(&self.weights[from..from + taps]);
            }
        }
        conv2d_ref(x, &w, &self.bias, prior, self.shape(images, hw), flags)
    }
}

/// A basic block: out = ReLU(conv2(ReLU(conv1(x))) + shortcut(x)).
#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    /// The 1x1/2 conv + BN of the first block of layers 2-4; the identity otherwise.
    pub downsample: Option<ConvBn>,
}

#[derive(Clone, Debug)]
pub struct ResnetWeights {
    pub stem: ConvBn,
    pub layers: Vec<Vec<BasicBlock>>,
    /// Which layers' outputs are the encoder's features (0 = layer1).
    pub id_pick: Vec<usize>,
}

impl ResnetWeights {
    pub fn load(w: &Weights) -> Result<Self> {
        let cfg = w.config.encoder.as_ref().ok_or_else(|| {
            Error::Config("the model has no camera encoder (no `encoder` config)".into())
        })?;
        let p = "encoder.encoder";
        let stem = ConvBn::load(
            w,
            &format!("{p}.conv1"),
            &format!("{p}.bn1"),
            (3, 64),
            (7, 2, 3),
        )?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (l, (&blocks, &c)) in BLOCKS.iter().zip(&CHANNELS).enumerate() {
            let mut layer = Vec::new();
            for b in 0..blocks {
                let key = format!("{p}.layer{}.{b}", l + 1);
                let stride = if b == 0 && l > 0 { 2 } else { 1 };
                let block_in = if b == 0 { cin } else { c };
                layer.push(BasicBlock {
                    conv1: ConvBn::load(
                        w,
                        &format!("{key}.conv1"),
                        &format!("{key}.bn1"),
                        (block_in, c),
                        (3, stride, 1),
                    )?,
                    conv2: ConvBn::load(
                        w,
                        &format!("{key}.conv2"),
                        &format!("{key}.bn2"),
                        (c, c),
                        (3, 1, 1),
                    )?,
                    downsample: if stride != 1 || block_in != c {
                        Some(ConvBn::load(
                            w,
                            &format!("{key}.downsample.0"),
                            &format!("{key}.downsample.1"),
                            (block_in, c),
                            (1, stride, 0),
                        )?)
                    } else {
                        None
                    },
                });
            }
            layers.push(layer);
            cin = c;
        }
        Ok(ResnetWeights {
            stem,
            layers,
            id_pick: cfg.id_pick.clone(),
        })
    }

    /// Multiply-adds of every conv for `images` of `hw` (benchmarks' FLOP counts: twice this).
    pub fn conv_macs(&self, images: usize, hw: (usize, usize)) -> usize {
        let mut macs = self.stem.shape(images, hw).macs();
        let stem_hw = self.stem.shape(images, hw).out_size();
        let mut size = pool_out_size(stem_hw, 3, 2, 1);
        for block in self.layers.iter().flatten() {
            let out = block.conv1.shape(images, size).out_size();
            macs += block.conv1.shape(images, size).macs() + block.conv2.shape(images, out).macs();
            if let Some(d) = &block.downsample {
                macs += d.shape(images, size).macs();
            }
            size = out;
        }
        macs
    }

    /// Each layer's output size for images of `hw`: 1/4 (layer1) to 1/32 (layer4).
    pub fn layer_sizes(hw: (usize, usize)) -> Vec<(usize, usize)> {
        let stem = (hw.0.div_ceil(2), hw.1.div_ceil(2));
        let mut size = pool_out_size(stem, 3, 2, 1);
        let mut sizes = vec![size];
        for _ in 1..4 {
            size = (size.0.div_ceil(2), size.1.div_ceil(2));
            sizes.push(size);
        }
        sizes
    }

    /// CPU reference: the picked layers' outputs for `x` [images, 4, h, w] (normalised, the
    /// fourth channel zero), each [images, C, h_l, w_l].
    pub fn reference(&self, x: &[f32], images: usize, hw: (usize, usize)) -> Vec<Vec<f32>> {
        let relu = Conv2dFlags {
            bias: true,
            relu: true,
            add: false,
            ..Conv2dFlags::default()
        };
        let stem = self.stem.reference(x, &[], images, hw, relu);
        let stem_hw = self.stem.shape(images, hw).out_size();
        let mut size = pool_out_size(stem_hw, 3, 2, 1);
        let mut cur = max_pool_ref(&stem, images * 64, stem_hw, (3, 2, 1));
        let mut outs = Vec::new();
        for layer in &self.layers {
            for block in layer {
                let mid = block.conv1.reference(&cur, &[], images, size, relu);
                let out_hw = block.conv1.shape(images, size).out_size();
                let shortcut = match &block.downsample {
                    Some(d) => d.reference(
                        &cur,
                        &[],
                        images,
                        size,
                        Conv2dFlags {
                            bias: true,
                            relu: false,
                            add: false,
                            ..Conv2dFlags::default()
                        },
                    ),
                    None => cur.clone(),
                };
                cur = block.conv2.reference(
                    &mid,
                    &shortcut,
                    images,
                    out_hw,
                    Conv2dFlags {
                        bias: true,
                        relu: true,
                        add: true,
                        ..Conv2dFlags::default()
                    },
                );
                size = out_hw;
            }
            outs.push(cur.clone());
        }
        self.id_pick.iter().map(|&i| outs[i].clone()).collect()
    }
}

/// ResNet34 on the GPU for a fixed batch of images: the recorded steps and the buffers that
/// hold the picked layers' outputs. Every map is channel-blocked (`ops::conv2d::to_blocked`):
/// a load or store moves four channels.
pub struct ResnetGpu {
    pub schedule: Schedule,
    /// [images, 1, h, w, 4] (channel-blocked), written by the image preparation before this runs.
    pub input: wgpu::Buffer,
    /// The picked layers' outputs, each channel-blocked [images, C/4, h_l, w_l, 4], with their
    /// channels and sizes.
    pub features: Vec<(wgpu::Buffer, usize, (usize, usize))>,
}

impl ResnetGpu {
    pub fn new(
        ctx: &GpuContext,
        w: &ResnetWeights,
        images: usize,
        hw: (usize, usize),
    ) -> Result<Self> {
        let f32s = |n: usize| (n * 4) as u64;
        let input = ctx.storage("resnet.input", f32s(images * 4 * hw.0 * hw.1));
        let mut schedule = Schedule::new();
        let relu = Conv2dFlags {
            bias: true,
            relu: true,
            add: false,
            in_blocked: true,
            out_blocked: true,
        };
        // Every step holds its buffers through its bind group: nothing else is kept.
        let conv =
            |label: String, c: &ConvBn, x: &wgpu::Buffer, size, out: &wgpu::Buffer, flags| {
                let weights = ctx.storage_from(&format!("{label}.weight"), &c.kernel_weights());
                let bias = ctx.storage_from(&format!("{label}.bias"), &c.bias);
                conv2d(
                    ctx,
                    &label,
                    c.shape(images, size),
                    flags,
                    x,
                    &weights,
                    &bias,
                    out,
                )
            };
        let stem_hw = w.stem.shape(images, hw).out_size();
        let stem = ctx.storage("resnet.stem", f32s(images * 64 * stem_hw.0 * stem_hw.1));
        schedule.push(conv(
            "resnet.conv1".into(),
            &w.stem,
            &input,
            hw,
            &stem,
            relu,
        )?);
        let mut size = pool_out_size(stem_hw, 3, 2, 1);
        // Each layer: its blocks' outputs in one buffer (a block without downsample adds its
        // input in place: conv2 accumulates onto it), conv1's output in another.
        let mut cur = ctx.storage("resnet.layer0", f32s(images * 64 * size.0 * size.1));
        let pool = max_pool(
            ctx,
            "resnet.maxpool",
            true,
            images * 64 / 4,
            stem_hw,
            (3, 2, 1),
            &stem,
            &cur,
        )?;
        schedule.push(pool);
        let mut outs = Vec::new();
        for (l, layer) in w.layers.iter().enumerate() {
            let c = CHANNELS[l];
            let out_hw = layer[0].conv1.shape(images, size).out_size();
            let n = f32s(images * c * out_hw.0 * out_hw.1);
            let mid = ctx.storage(&format!("resnet.layer{}.mid", l + 1), n);
            let main = match layer[0].downsample {
                Some(_) => ctx.storage(&format!("resnet.layer{}", l + 1), n),
                None => cur.clone(),
            };
            for (b, block) in layer.iter().enumerate() {
                let key = format!("resnet.layer{}.{b}", l + 1);
                schedule.push(conv(
                    format!("{key}.conv1"),
                    &block.conv1,
                    &cur,
                    size,
                    &mid,
                    relu,
                )?);
                if let Some(d) = &block.downsample {
                    schedule.push(conv(
                        format!("{key}.downsample"),
                        d,
                        &cur,
                        size,
                        &main,
                        Conv2dFlags {
                            bias: true,
                            relu: false,
                            add: false,
                            in_blocked: true,
                            out_blocked: true,
                        },
                    )?);
                }
                size = out_hw;
                schedule.push(conv(
                    format!("{key}.conv2"),
                    &block.conv2,
                    &mid,
                    size,
                    &main,
                    Conv2dFlags {
                        bias: true,
                        relu: true,
                        add: true,
                        in_blocked: true,
                        out_blocked: true,
                    },
                )?);
                cur = main.clone();
            }
            outs.push((cur.clone(), c, size));
        }
        let features = w.id_pick.iter().map(|&i| outs[i].clone()).collect();
        Ok(ResnetGpu {
            schedule,
            input,
            features,
        })
    }
}
