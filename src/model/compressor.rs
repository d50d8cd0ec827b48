//! CoBEVT's NaiveCompressor (`model.args.compression`, tensors `naive_compressor.*`) as a
//! stage: every agent's map, as the encoder made it (or the scene gave it), goes C -> C / ratio
//! -> C before the STTF warp, where the official camera models (CoBEVT's and CoBEVMoE's) put it.
//!
//! The module (docs/numerics.md section 11): an encoder, Conv2d(C, C/r, 3, pad 1) -> BN -> ReLU,
//! then a decoder, Conv2d(C/r, C, 3, pad 1) -> BN -> ReLU -> Conv2d(C, C, 3, pad 1) -> BN ->
//! ReLU; every BatchNorm with eps 1e-3 (not torch's default), folded into its conv at load.
//! The encoder half is what a vehicle would send (C / r channels), the decoder half runs at the
//! ego: the two are separate step lists ([`CompressorGpu::encoder_steps`],
//! [`CompressorGpu::decoder_steps`]) so that a message layer can record the first on the
//! sender and the second on the receiver.

use super::layers::{BatchNorm, Conv2d};
use super::weights::{Vb, Weights};
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Step, Tensor};
use crate::model::stage::{FrameSpec, Stage};
use crate::model::ModelConfig;
use crate::ops::conv2d::Conv2dFlags;

/// The NaiveCompressor's BatchNorm epsilon (`naive_compress.py`: eps=1e-3, momentum 0.01).
pub const COMPRESSOR_BN_EPS: f32 = 1e-3;

/// The compressor's three convs, each with its BatchNorm folded in (ReLU follows all three).
#[derive(Clone, Debug)]
pub struct CompressorWeights {
    pub ratio: usize,
    /// `naive_compressor.encoder.{0,1}`: C -> C / ratio.
    pub encoder: Conv2d,
    /// `naive_compressor.decoder.{0,1}` and `.{3,4}`: C / ratio -> C -> C.
    pub decoder: [Conv2d; 2],
}

/// `{vb}.{k}` (Conv2d 3x3, pad 1, with bias) and the BatchNorm `{k + 1}` after it, folded.
fn conv_bn(vb: &Vb, k: usize, io: (usize, usize)) -> Result<Conv2d> {
    let bn = BatchNorm::load_eps(&vb.pp(k + 1), io.1, COMPRESSOR_BN_EPS)?;
    Ok(Conv2d::load(&vb.pp(k), io, (3, 1, 1), true)?.folded(&bn))
}

impl CompressorWeights {
    /// The compressor's tensors, or `None` for a model without one; a file holding
    /// `naive_compressor.*` tensors with no ratio in its config is refused (running without
    /// them would change the outputs).
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let Some(ratio) = w.config.compression_ratio() else {
            if let Some(n) = w
                .names()
                .into_iter()
                .find(|n| n.starts_with("naive_compressor."))
            {
                return Err(Error::Config(format!(
                    "the file holds {n} but its config has no compression ratio ('compression' absent or 0)"
                )));
            }
            return Ok(None);
        };
        let c = w.config.channels();
        let small = c / ratio;
        let vb = w.vb().pp("naive_compressor");
        let (enc, dec) = (vb.pp("encoder"), vb.pp("decoder"));
        Ok(Some(CompressorWeights {
            ratio,
            encoder: conv_bn(&enc, 0, (c, small))?,
            decoder: [conv_bn(&dec, 0, (small, c))?, conv_bn(&dec, 3, (c, c))?],
        }))
    }

    /// Channels of the compressed map (C / ratio).
    pub fn compressed_channels(&self) -> usize {
        self.encoder.out_channels
    }

    /// The compressor on the CPU, for tests: `maps` [n, C, H, W] -> (compressed
    /// [n, C / ratio, H, W], restored [n, C, H, W]).
    pub fn reference(&self, maps: &[f32], n: usize, hw: (usize, usize)) -> (Vec<f32>, Vec<f32>) {
        let relu = Conv2dFlags::RELU;
        let small = padded_out(&self.encoder);
        let code = small.reference(maps, &[], n, hw, relu);
        let mid = self.decoder[0].reference(&code, &[], n, hw, relu);
        let restored = self.decoder[1].reference(&mid, &[], n, hw, relu);
        (strip(&code, n, &small, &self.encoder, hw), restored)
    }
}

/// `conv` with zero output channels appended up to a multiple of 4 (the kernels write fours):
/// a zero weight row and bias give ReLU(0) = 0, which the next conv reads with zero weights.
fn padded_out(conv: &Conv2d) -> Conv2d {
    let out = conv.out_channels.next_multiple_of(4);
    let mut weight = conv.folded_weight().into_owned();
    weight.resize(out * conv.in_channels * conv.kernel * conv.kernel, 0.0);
    let mut bias = conv.bias_or_zeros();
    bias.resize(out, 0.0);
    Conv2d {
        out_channels: out,
        weight,
        bias: Some(bias),
        scale: None,
        ..conv.clone()
    }
}

/// The first `conv.out_channels` channels of each of `n` maps laid out with `padded`'s.
fn strip(x: &[f32], n: usize, padded: &Conv2d, conv: &Conv2d, (h, w): (usize, usize)) -> Vec<f32> {
    let (per, keep) = (padded.out_channels * h * w, conv.out_channels * h * w);
    (0..n)
        .flat_map(|i| x[i * per..i * per + keep].iter().copied())
        .collect()
}

/// The compressor on the GPU over the first `n` slots of the frame (`n` = the frame's agents;
/// a padded slot is never compressed, as the official code compresses before it pads).
pub struct CompressorGpu {
    /// Per agent count n = 1..=L: the encoder's step, and the decoder's two.
    halves: Vec<(Step, [Step; 2])>,
    /// [L, C / ratio (in fours), H, W]: what a vehicle would send.
    compressed: Tensor,
    /// [L, C, H, W]: the decoder half's output, the warp's input.
    restored: Tensor,
    compressed_channels: usize,
}

impl CompressorGpu {
    /// Reading `raw` [L, C, H, W] (the agents' maps), writing [`CompressorGpu::restored`].
    pub fn new(
        ctx: &GpuContext,
        config: &ModelConfig,
        w: &CompressorWeights,
        raw: &Tensor,
    ) -> Result<Self> {
        let (l, c, h, wd) = (
            config.slots(),
            config.channels(),
            config.height(),
            config.width(),
        );
        let encoder = padded_out(&w.encoder);
        let small = encoder.out_channels;
        let compressed = ctx.tensor("naive_compressor.compressed", &[l, small, h, wd]);
        let mid = ctx.tensor("naive_compressor.mid", &[l, c, h, wd]);
        let restored = ctx.tensor("naive_compressor.restored", &[l, c, h, wd]);
        let (enc, d0, d1) = (
            encoder.upload(ctx),
            w.decoder[0].upload(ctx),
            w.decoder[1].upload(ctx),
        );
        let relu = Conv2dFlags::RELU;
        let mut halves = Vec::with_capacity(l);
        for n in 1..=l {
            let x = raw.view(&[n, c, h, wd])?;
            let code = compressed.view(&[n, small, h, wd])?;
            let m = mid.view(&[n, c, h, wd])?;
            let out = restored.view(&[n, c, h, wd])?;
            halves.push((
                enc.forward(ctx, (n, (h, wd)), &x, &code, relu)?,
                [
                    d0.forward(ctx, (n, (h, wd)), &code, &m, relu)?,
                    d1.forward(ctx, (n, (h, wd)), &m, &out, relu)?,
                ],
            ));
        }
        Ok(CompressorGpu {
            halves,
            compressed,
            restored,
            compressed_channels: w.compressed_channels(),
        })
    }

    /// The encoder half for `used` agents (C -> C / ratio into [`CompressorGpu::compressed`]):
    /// what the sending vehicle runs.
    pub fn encoder_steps(&self, used: usize) -> Vec<&Step> {
        self.half(used).map_or_else(Vec::new, |(e, _)| vec![e])
    }

    /// The decoder half for `used` agents (C / ratio -> C into [`CompressorGpu::restored`]):
    /// what the ego runs on the maps it received.
    pub fn decoder_steps(&self, used: usize) -> Vec<&Step> {
        self.half(used)
            .map_or_else(Vec::new, |(_, d)| d.iter().collect())
    }

    fn half(&self, used: usize) -> Option<&(Step, [Step; 2])> {
        used.checked_sub(1).and_then(|i| self.halves.get(i))
    }

    /// The compressed maps [L, C / ratio padded to 4, H, W] (slots past the frame's agents
    /// hold stale values).
    pub fn compressed(&self) -> &Tensor {
        &self.compressed
    }

    /// The restored maps [L, C, H, W], the warp's input.
    pub fn restored(&self) -> &Tensor {
        &self.restored
    }

    /// Channels a compressed map carries (C / ratio; the buffer pads them to fours).
    pub fn compressed_channels(&self) -> usize {
        self.compressed_channels
    }

    /// The first `used` compressed maps [used, C / ratio, H, W] of a read-back `compressed`
    /// buffer.
    pub fn unpad(&self, buffer: &[f32], used: usize, area: usize) -> Vec<f32> {
        let per = self.compressed.shape()[1] * area;
        let keep = self.compressed_channels * area;
        (0..used)
            .flat_map(|i| buffer[i * per..i * per + keep].iter().copied())
            .collect()
    }
}

impl Stage for CompressorGpu {
    fn name(&self) -> &'static str {
        "compress"
    }

    fn steps(&self, frame: &FrameSpec) -> Vec<&Step> {
        let mut steps = self.encoder_steps(frame.used);
        steps.extend(self.decoder_steps(frame.used));
        steps
    }
}
