//! The BEV map's convolutional blocks between FAX levels: `layers.{i}.{j}` (Bottlenecks:
//! 1x1 -> 3x3 -> 1x1 + the identity, ReLU) and `downsample_layers.{i}.0` (3x3 to d/4,
//! PixelUnshuffle(2), 3x3, ReLU, 1x1). Every BatchNorm goes with its conv (`Conv2d::with_batch_norm`).

use crate::error::Result;
use crate::gpu::{GpuContext, Schedule, Tensor};
use crate::model::layers::{BatchNorm, Conv2d, Conv2dGpu};
use crate::model::weights::Vb;
use crate::ops::conv2d::Conv2dFlags;
use crate::ops::fax::pixel_unshuffle;

/// A conv without bias and the BatchNorm after it.
fn conv_bn(vb: &Vb, conv: &str, bn: &str, io: (usize, usize), k: usize) -> Result<Conv2d> {
    let bn = BatchNorm::load(&vb.pp(bn), io.1)?;
    Ok(Conv2d::load(&vb.pp(conv), io, (k, 1, k / 2), false)?.with_batch_norm(&bn))
}

pub(super) struct Bottleneck {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
}

impl Bottleneck {
    pub(super) fn load(vb: &Vb, d: usize) -> Result<Self> {
        Ok(Bottleneck {
            conv1: conv_bn(vb, "conv1", "bn1", (d, d / 4), 1)?,
            conv2: conv_bn(vb, "conv2", "bn2", (d / 4, d / 4), 3)?,
            conv3: conv_bn(vb, "conv3", "bn3", (d / 4, d), 1)?,
        })
    }
}

pub(super) struct BottleneckGpu {
    /// All three by the conv kernels (the 1x1s' candidates: the implicit GEMM and row strips).
    reduce: Conv2dGpu,
    conv2: Conv2dGpu,
    expand: Conv2dGpu,
    bev: (usize, usize),
    mid: [Tensor; 2],
}

impl BottleneckGpu {
    pub(super) fn new(
        ctx: &GpuContext,
        b: &Bottleneck,
        i: usize,
        j: usize,
        bev: (usize, usize),
    ) -> Result<Self> {
        let c = b.conv1.out_channels;
        let mid = |k: usize| ctx.tensor(&format!("fax.layers.{i}.{j}.out{k}"), &[c, bev.0, bev.1]);
        Ok(BottleneckGpu {
            reduce: b.conv1.upload(ctx),
            conv2: b.conv2.upload(ctx),
            expand: b.conv3.upload(ctx),
            bev,
            mid: [mid(1), mid(2)],
        })
    }

    /// `x = ReLU(bn3(conv3(ReLU(bn2(conv2(ReLU(bn1(conv1(x)))))))) + x)`, in place.
    pub(super) fn record(&self, ctx: &GpuContext, s: &mut Schedule, x: &Tensor) -> Result<()> {
        let one = (1, self.bev);
        s.push(
            self.reduce
                .forward(ctx, one, x, &self.mid[0], Conv2dFlags::RELU)?,
        );
        s.push(
            self.conv2
                .forward(ctx, one, &self.mid[0], &self.mid[1], Conv2dFlags::RELU)?,
        );
        // The identity is x itself: the conv adds what its output holds.
        s.push(
            self.expand
                .forward(ctx, one, &self.mid[1], x, Conv2dFlags::ADD_RELU)?,
        );
        Ok(())
    }
}

pub(super) struct Downsample {
    /// 3x3 to d/4, no bias, no norm.
    reduce: Conv2d,
    /// After PixelUnshuffle(2): 3x3 + BN (`.3`), ReLU; 1x1 + BN (`.6`).
    conv: Conv2d,
    project: Conv2d,
}

impl Downsample {
    pub(super) fn load(vb: &Vb, d: usize) -> Result<Self> {
        Ok(Downsample {
            reduce: Conv2d::load(&vb.pp(0), (d, d / 4), (3, 1, 1), false)?,
            conv: conv_bn(vb, "2", "3", (d, d), 3)?,
            project: conv_bn(vb, "5", "6", (d, d), 1)?,
        })
    }
}

pub(super) struct DownsampleGpu {
    name: String,
    convs: [Conv2dGpu; 3],
    bev: (usize, usize),
}

impl DownsampleGpu {
    pub(super) fn new(ctx: &GpuContext, w: &Downsample, i: usize, bev: (usize, usize)) -> Self {
        DownsampleGpu {
            name: format!("fax.downsample_layers.{i}.0"),
            convs: [
                w.reduce.upload(ctx),
                w.conv.upload(ctx),
                w.project.upload(ctx),
            ],
            bev,
        }
    }

    /// The downsampled map [d, H/2, W/2] of `x` [d, H, W], and its size.
    pub(super) fn record(
        &self,
        ctx: &GpuContext,
        s: &mut Schedule,
        x: &Tensor,
    ) -> Result<(Tensor, (usize, usize))> {
        let [reduce, conv, project] = &self.convs;
        let (d, (h, w)) = (x.shape()[0], self.bev);
        let half = (h / 2, w / 2);
        let t = |k: usize, shape: &[usize]| ctx.tensor(&format!("{}.out{k}", self.name), shape);
        let reduced = t(0, &[d / 4, h, w]);
        s.push(reduce.forward(ctx, (1, self.bev), x, &reduced, Conv2dFlags::default())?);
        let unshuffled = t(1, &[d, half.0, half.1]);
        s.push(pixel_unshuffle(
            ctx,
            &format!("{}.1", self.name),
            (1, d / 4, h, w),
            &reduced,
            &unshuffled,
        )?);
        let mid = t(4, &[d, half.0, half.1]);
        s.push(conv.forward(ctx, (1, half), &unshuffled, &mid, Conv2dFlags::RELU)?);
        let out = t(6, &[d, half.0, half.1]);
        s.push(project.forward(ctx, (1, half), &mid, &out, Conv2dFlags::default())?);
        Ok((out, half))
    }
}
