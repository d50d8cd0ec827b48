//! ResNet34 as the official `ResnetEncoder` runs it (torchvision's layout under
//! `encoder.encoder.`): conv1 7x7/2 -> BN -> ReLU -> max-pool 3x3/2 -> layer1..4 of basic blocks
//! (3x3 conv, BN, ReLU, 3x3 conv, BN, + the identity or a 1x1/2 conv + BN, ReLU). BatchNorms are
//! applied with their convs (`Conv2d::with_batch_norm`: f16 weights kept, the scale after the product). The outputs of the layers `id_pick` names are kept for FAX.

use crate::error::{Error, Result};
use crate::gpu::Tensor;
use crate::gpu::{GpuContext, Schedule};
use crate::model::layers::{BatchNorm, Conv2d};
use crate::model::weights::{Vb, Weights};
use crate::ops::conv2d::{max_pool, max_pool_ref, pool_out_size, Conv2dFlags};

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

/// torchvision's conv (no bias) `{conv}` and the BatchNorm `{bn}` after it.
fn conv_bn(
    vb: &Vb,
    (conv, bn): (&str, &str),
    io: (usize, usize),
    geometry: (usize, usize, usize),
) -> Result<Conv2d> {
    let bn = BatchNorm::load(&vb.pp(bn), io.1)?;
    Ok(Conv2d::load(&vb.pp(conv), io, geometry, false)?.with_batch_norm(&bn))
}

/// A basic block: out = ReLU(conv2(ReLU(conv1(x))) + shortcut(x)).
#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    /// The 1x1/2 conv + BN of the first block of layers 2-4; the identity otherwise.
    pub downsample: Option<Conv2d>,
}

#[derive(Clone, Debug)]
pub struct ResnetWeights {
    pub stem: Conv2d,
    pub layers: Vec<Vec<BasicBlock>>,
    /// Which layers' outputs are the encoder's features (0 = layer1).
    pub id_pick: Vec<usize>,
}

impl ResnetWeights {
    pub fn load(w: &Weights) -> Result<Self> {
        let cfg = w.config.encoder.as_ref().ok_or_else(|| {
            Error::Config("the model has no camera encoder (no `encoder` config)".into())
        })?;
        let vb = w.vb().pp("encoder").pp("encoder");
        let stem = conv_bn(&vb, ("conv1", "bn1"), (3, 64), (7, 2, 3))?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (l, (&blocks, &c)) in BLOCKS.iter().zip(&CHANNELS).enumerate() {
            let mut layer = Vec::new();
            for b in 0..blocks {
                let vb = vb.pp(format!("layer{}", l + 1)).pp(b);
                let stride = if b == 0 && l > 0 { 2 } else { 1 };
                let block_in = if b == 0 { cin } else { c };
                layer.push(BasicBlock {
                    conv1: conv_bn(&vb, ("conv1", "bn1"), (block_in, c), (3, stride, 1))?,
                    conv2: conv_bn(&vb, ("conv2", "bn2"), (c, c), (3, 1, 1))?,
                    downsample: if stride != 1 || block_in != c {
                        let vb = vb.pp("downsample");
                        Some(conv_bn(&vb, ("0", "1"), (block_in, c), (1, stride, 0))?)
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

/// ResNet34 on the GPU for a fixed batch of images: the recorded steps and the maps that
/// hold the picked layers' outputs. Every map is channel-blocked (`ops::conv2d::to_blocked`):
/// a load or store moves four channels.
pub struct ResnetGpu {
    pub schedule: Schedule,
    /// [images, 4, h, w] channel-blocked, written by the image preparation before this runs.
    pub input: Tensor,
    /// The picked layers' outputs, each channel-blocked [images, C, h_l, w_l].
    pub features: Vec<Tensor>,
}

impl ResnetGpu {
    pub fn new(
        ctx: &GpuContext,
        w: &ResnetWeights,
        images: usize,
        hw: (usize, usize),
    ) -> Result<Self> {
        let map = |name: &str, c: usize, (h, wd): (usize, usize)| {
            ctx.tensor(name, &[images, c, h, wd]).blocked()
        };
        let input = map("encoder.encoder.input", 4, hw);
        let mut schedule = Schedule::new();
        // Every step holds its buffers through its bind group: nothing else is kept.
        let conv = |c: &Conv2d, x: &Tensor, size, out: &Tensor, flags| {
            c.upload(ctx).forward(ctx, (images, size), x, out, flags)
        };
        let bias_only = Conv2dFlags::default();
        // x = relu(bn1(conv1(x))); x = maxpool(x)
        let stem_hw = w.stem.shape(images, hw).out_size();
        let stem = map("encoder.encoder.conv1.out", 64, stem_hw);
        schedule.push(conv(&w.stem, &input, hw, &stem, Conv2dFlags::RELU)?);
        let mut size = pool_out_size(stem_hw, 3, 2, 1);
        // Each layer: its blocks' outputs in one map (a block without downsample adds its
        // input in place: conv2 accumulates onto it), conv1's output in another.
        let mut cur = map("encoder.encoder.maxpool.out", 64, size);
        schedule.push(max_pool(
            ctx,
            "encoder.encoder.maxpool",
            (images * 64 / 4, stem_hw),
            (3, 2, 1),
            &stem,
            &cur,
        )?);
        let mut outs = Vec::new();
        for (l, layer) in w.layers.iter().enumerate() {
            let c = CHANNELS[l];
            let out_hw = layer[0].conv1.shape(images, size).out_size();
            let name = format!("encoder.encoder.layer{}", l + 1);
            let mid = map(&format!("{name}.mid"), c, out_hw);
            let main = match layer[0].downsample {
                Some(_) => map(&format!("{name}.out"), c, out_hw),
                None => cur.clone(),
            };
            for block in layer {
                // out = relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))
                schedule.push(conv(&block.conv1, &cur, size, &mid, Conv2dFlags::RELU)?);
                if let Some(d) = &block.downsample {
                    schedule.push(conv(d, &cur, size, &main, bias_only)?);
                }
                size = out_hw;
                schedule.push(conv(
                    &block.conv2,
                    &mid,
                    size,
                    &main,
                    Conv2dFlags::ADD_RELU,
                )?);
                cur = main.clone();
            }
            outs.push(cur.clone());
        }
        let features = w.id_pick.iter().map(|&i| outs[i].clone()).collect();
        Ok(ResnetGpu {
            schedule,
            input,
            features,
        })
    }
}
