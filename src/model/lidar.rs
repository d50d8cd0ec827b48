//! The LiDAR encoder (docs/numerics.md section 10): per agent slot, its pillars (voxelised on
//! the host, `points`) through PillarVFE and the scatter, HEAL's BaseBEVBackbone (a strided
//! 3x3 conv and stride-1 3x3 convs a level, BatchNorm folded; each level's transposed conv of
//! kernel = stride as a 1x1 conv and a pixel shuffle into the concat) and the shrinker
//! (DownsampleConv), written into the fusion's slot maps. One frame runs it for every slot in
//! one pass (padded slots' pillars are empty: their maps are the empty canvas's, and the warp
//! never reads them).

use crate::error::Result;
use crate::gpu::{GpuContext, Step, Tensor};
use crate::model::layers::{BatchNorm, Conv2d, Conv2dGpu, Linear};
use crate::model::lidar_config::LidarConfig;
use crate::model::stage::{FrameSpec, Stage};
use crate::model::Weights;
use crate::ops::conv2d::Conv2dFlags;
use crate::ops::fax::{pixel_shuffle, ChannelRange};
use crate::ops::pillars::{pillar_features, pillar_scatter, PillarShape, AUGMENTED};
use crate::points::Pillars;

/// HEAL's BatchNorm epsilon in the pillar encoder and the backbone.
pub const LIDAR_BN_EPS: f32 = 1e-3;

/// A backbone level: its convs (the strided one first), BatchNorm folded.
pub struct Level {
    pub convs: Vec<Conv2d>,
    /// The transposed conv as a 1x1 conv to `up * stride^2` channels (BatchNorm folded).
    pub deblock: Conv2d,
    pub up_channels: usize,
    pub up_stride: usize,
}

/// The LiDAR encoder's weights, read and checked on the host.
pub struct LidarWeights {
    pub config: LidarConfig,
    /// PillarVFE's linear layer with its BatchNorm folded: [C, 10] and a bias.
    pub pfn: Linear,
    pub levels: Vec<Level>,
    /// DownsampleConv: per entry, its two convs (biases, ReLU after each).
    pub shrink: Vec<(Conv2d, Conv2d)>,
}

impl LidarWeights {
    /// `None` for a model without a LiDAR encoder.
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let Some(cfg) = &w.config.lidar else {
            return Ok(None);
        };
        let vb = w.vb();
        let c = cfg.pillar_channels();
        let pfn = vb.pp("encoder_m1.pillar_vfe.pfn_layers").pp(0);
        let bn = BatchNorm::load_eps(&pfn.pp("norm"), c, LIDAR_BN_EPS)?;
        let pfn = Linear::load(&pfn.pp("linear"), c, AUGMENTED, false)?.folded(&bn);
        let b = &cfg.backbone;
        let bb = vb.pp("backbone_m1");
        let mut levels = Vec::new();
        let mut cin = c;
        for i in 0..b.layer_nums.len() {
            let (cout, s) = (b.num_filters[i], b.layer_strides[i]);
            let block = bb.pp("blocks").pp(i);
            let mut convs = Vec::new();
            for k in 0..=b.layer_nums[i] {
                // [0] ZeroPad2d(1), then (conv, BN, ReLU) at 3k + 1, 3k + 2, 3k + 3: the first
                // conv strided with no padding of its own (the same as padding 1)
                let (ci, stride) = if k == 0 { (cin, s) } else { (cout, 1) };
                let conv = Conv2d::load(&block.pp(3 * k + 1), (ci, cout), (3, stride, 1), false)?;
                let bn = BatchNorm::load_eps(&block.pp(3 * k + 2), cout, LIDAR_BN_EPS)?;
                convs.push(conv.folded(&bn));
            }
            let (up, us) = (b.num_upsample_filter[i], b.upsample_strides[i]);
            let de = bb.pp("deblocks").pp(i);
            let t = de.pp(0).f32("weight", &[cout, up, us, us])?;
            // ConvTranspose2d(kernel = stride) weight [in, out, s, s] -> 1x1 conv rows
            // o * s^2 + dy * s + dx (PixelShuffle's order)
            let rows = up * us * us;
            let mut weight = vec![0.0f32; rows * cout];
            for ci in 0..cout {
                for q in 0..rows {
                    weight[q * cout + ci] = t[ci * rows + q];
                }
            }
            let bn = BatchNorm::load_eps(&de.pp(1), up, LIDAR_BN_EPS)?;
            let deblock = Conv2d {
                name: de.pp(0).prefix().to_string(),
                in_channels: cout,
                out_channels: rows,
                kernel: 1,
                stride: 1,
                padding: 0,
                weight,
                bias: None,
                scale: None,
            }
            .folded(&bn.repeated(us * us));
            levels.push(Level {
                convs,
                deblock,
                up_channels: up,
                up_stride: us,
            });
            cin = cout;
        }
        let sh = &cfg.shrink_header;
        let mut shrink = Vec::new();
        let mut ci = sh.input_dim;
        for i in 0..sh.dim.len() {
            let d = vb.pp("shrinker_m1.layers").pp(i).pp("double_conv");
            let (k, s, p) = (sh.kernal_size[i], sh.stride[i], sh.padding[i]);
            let a = Conv2d::load(&d.pp(0), (ci, sh.dim[i]), (k, s, p), true)?;
            let b2 = Conv2d::load(&d.pp(2), (sh.dim[i], sh.dim[i]), (3, 1, 1), true)?;
            shrink.push((a, b2));
            ci = sh.dim[i];
        }
        Ok(Some(LidarWeights {
            config: cfg.clone(),
            pfn,
            levels,
            shrink,
        }))
    }
}

/// One slot's pillar buffers: what a frame uploads for an agent.
struct SlotInputs {
    points: Tensor,
    starts: Tensor,
    coords: Tensor,
    frame: Tensor,
    table: Tensor,
}

/// The LiDAR encoder on the GPU for `slots` agents a frame, writing their maps into `out`
/// ([slots, C, H, W], the fusion's slot maps).
pub struct LidarGpu {
    inputs: Vec<SlotInputs>,
    /// Every slot's pillars scattered, [slots, C, ny, nx] (for dumps).
    canvas: Tensor,
    canvas_len: usize,
    steps: Vec<Step>,
    /// Kept so that their buffers live as long as the steps that bind them.
    _tensors: Vec<Tensor>,
    _convs: Vec<Conv2dGpu>,
    capacity: usize,
    slots_points: usize,
}

impl LidarGpu {
    pub fn new(ctx: &GpuContext, w: &LidarWeights, slots: usize, out: &Tensor) -> Result<Self> {
        let cfg = &w.config;
        let (nx, ny) = cfg.grid_size();
        let c = cfg.pillar_channels();
        let capacity = cfg.max_voxel;
        let slots_points = capacity * cfg.max_points_per_voxel;
        let grid = cfg.pillar_grid();
        let shape = PillarShape {
            capacity,
            slots: cfg.max_points_per_voxel,
            channels: c,
            voxel: grid.voxel,
            centre0: std::array::from_fn(|k| grid.voxel[k] / 2.0 + grid.range[k]),
        };
        let canvas = ctx.tensor("lidar.canvas", &[slots, c, ny, nx]);
        let mut steps = Vec::new();
        let mut inputs = Vec::new();
        let weight = ctx.tensor_from(
            "encoder_m1.pfn.weight",
            &[c * AUGMENTED],
            &w.pfn.weight.to_f32(),
        );
        let bias = ctx.tensor_from(
            "encoder_m1.pfn.bias",
            &[c],
            w.pfn.bias.as_ref().expect("folded"),
        );
        let mut tensors = Vec::new();
        for s in 0..slots {
            let i = SlotInputs {
                points: ctx.tensor(&format!("lidar.points{s}"), &[slots_points * 4]),
                starts: ctx.tensor(&format!("lidar.starts{s}"), &[capacity + 1]),
                coords: ctx.tensor(&format!("lidar.coords{s}"), &[2 * capacity]),
                frame: ctx.tensor(&format!("lidar.frame{s}"), &[4]),
                table: ctx.tensor(&format!("lidar.table{s}"), &[nx * ny]),
            };
            let feats = ctx.tensor(&format!("lidar.pillar_features{s}"), &[capacity * c]);
            steps.push(pillar_features(
                ctx,
                &format!("encoder_m1.pillar_vfe[{s}]"),
                shape,
                (&i.points, &i.starts, &i.coords, &i.frame),
                (&weight, &bias),
                &feats,
            )?);
            steps.push(pillar_scatter(
                ctx,
                &format!("scatter[{s}]"),
                (c, s),
                &i.table,
                &feats,
                &canvas,
            )?);
            tensors.push(feats);
            inputs.push(i);
        }
        tensors.extend([weight, bias]);
        let canvas_keep = canvas.clone();
        // The backbone over every slot's canvas at once (the convs take a batch of maps).
        let mut convs = Vec::new();
        let (levels, (concat_c, ch, cw)) = cfg.backbone_levels();
        let concat = ctx.tensor("lidar.concat", &[slots, concat_c, ch, cw]);
        let mut x = canvas;
        let (mut h, mut wd) = (ny, nx);
        let mut offset = 0;
        for (i, (level, &(lc, lh, lw))) in w.levels.iter().zip(&levels).enumerate() {
            let ping = [
                ctx.tensor(&format!("lidar.level{i}.a"), &[slots, lc, lh, lw]),
                ctx.tensor(&format!("lidar.level{i}.b"), &[slots, lc, lh, lw]),
            ];
            for (k, conv) in level.convs.iter().enumerate() {
                let g = conv.upload(ctx);
                let y = &ping[k % 2];
                steps.push(g.forward(ctx, (slots, (h, wd)), &x, y, Conv2dFlags::RELU)?);
                convs.push(g);
                x = y.clone();
                (h, wd) = (lh, lw);
            }
            let s2 = level.up_stride * level.up_stride;
            let up = ctx.tensor(
                &format!("lidar.deblock{i}"),
                &[slots, level.up_channels * s2, lh, lw],
            );
            let g = level.deblock.upload(ctx);
            steps.push(g.forward(ctx, (slots, (lh, lw)), &x, &up, Conv2dFlags::RELU)?);
            convs.push(g);
            steps.push(pixel_shuffle(
                ctx,
                &format!("backbone_m1.deblocks.{i}.shuffle"),
                (slots, level.up_channels, lh, lw),
                level.up_stride,
                ChannelRange {
                    total: concat_c,
                    offset,
                },
                &up,
                &concat,
            )?);
            offset += level.up_channels;
            tensors.extend(ping);
            tensors.push(up);
        }
        // The shrinker: each DoubleConv's two convs, biases and ReLU; the last into `out`.
        let mut x = concat.clone();
        let (mut h, mut wd) = (ch, cw);
        let n = w.shrink.len();
        for (i, (a, b)) in w.shrink.iter().enumerate() {
            let (ga, gb) = (a.upload(ctx), b.upload(ctx));
            let shape = a.shape(slots, (h, wd));
            let (oh, ow) = shape.out_size();
            let mid = ctx
                .tensor(
                    &format!("lidar.shrink{i}.a"),
                    &[slots, a.out_channels, oh, ow],
                )
                .blocked();
            steps.push(ga.forward(ctx, (slots, (h, wd)), &x, &mid, Conv2dFlags::RELU)?);
            let y = if i + 1 == n {
                out.clone()
            } else {
                ctx.tensor(
                    &format!("lidar.shrink{i}.b"),
                    &[slots, b.out_channels, oh, ow],
                )
            };
            steps.push(gb.forward(ctx, (slots, (oh, ow)), &mid, &y, Conv2dFlags::RELU)?);
            tensors.push(mid);
            convs.extend([ga, gb]);
            x = y;
            (h, wd) = (oh, ow);
        }
        tensors.push(concat);
        Ok(LidarGpu {
            inputs,
            canvas: canvas_keep,
            canvas_len: c * nx * ny,
            steps,
            _tensors: tensors,
            _convs: convs,
            capacity,
            slots_points,
        })
    }

    /// Every slot's canvas, [slots, C, ny, nx].
    pub fn canvas(&self) -> &Tensor {
        &self.canvas
    }

    /// Values of one slot's canvas.
    pub fn canvas_len(&self) -> usize {
        self.canvas_len
    }

    /// Upload agent pillars into `slot` (an empty `Pillars` for a padded slot).
    pub fn write(&self, ctx: &GpuContext, slot: usize, p: &Pillars) {
        let q = &ctx.queue;
        let i = &self.inputs[slot];
        let m = p.len().min(self.capacity);
        debug_assert!(p.points.len() / 4 <= self.slots_points);
        if !p.points.is_empty() {
            q.write_buffer(i.points.buffer(), 0, bytemuck::cast_slice(&p.points));
        }
        q.write_buffer(
            i.starts.buffer(),
            0,
            bytemuck::cast_slice(&p.starts[..m + 1]),
        );
        if m > 0 {
            q.write_buffer(i.coords.buffer(), 0, bytemuck::cast_slice(&p.coords[..m]));
        }
        q.write_buffer(
            i.frame.buffer(),
            0,
            bytemuck::cast_slice(&[m as u32, 0, 0, 0]),
        );
        q.write_buffer(i.table.buffer(), 0, bytemuck::cast_slice(&p.cells));
    }
}

impl Stage for LidarGpu {
    fn name(&self) -> &'static str {
        "lidar_encoder"
    }

    fn runs(&self, frame: &FrameSpec) -> bool {
        frame.lidar
    }

    fn steps(&self, _frame: &FrameSpec) -> Vec<&Step> {
        self.steps.iter().collect()
    }
}

/// The detection head's weights: `cls_head`, `reg_head` and `dir_head` (1x1 convs with biases
/// on the fused map) as one conv of their stacked outputs, zero rows to a multiple of 4.
pub struct DetectionWeights {
    pub heads: Conv2d,
    /// Output channels of cls, reg, dir.
    pub channels: [usize; 3],
}

impl DetectionWeights {
    pub fn load(w: &Weights) -> Result<Option<Self>> {
        let Some(det) = &w.config.detection else {
            return Ok(None);
        };
        let vb = w.vb();
        let cin = det.in_head;
        let channels = det.head_channels();
        let mut weight = Vec::new();
        let mut bias = Vec::new();
        for (name, &n) in ["cls_head", "reg_head", "dir_head"].iter().zip(&channels) {
            let conv = Conv2d::load(&vb.pp(name), (cin, n), (1, 1, 0), true)?;
            weight.extend(conv.weight);
            bias.extend(conv.bias.expect("loaded with a bias"));
        }
        let total: usize = channels.iter().sum();
        let padded = total.next_multiple_of(4);
        weight.resize(padded * cin, 0.0);
        bias.resize(padded, 0.0);
        Ok(Some(DetectionWeights {
            heads: Conv2d {
                name: "cls_head+reg_head+dir_head".into(),
                in_channels: cin,
                out_channels: padded,
                kernel: 1,
                stride: 1,
                padding: 0,
                weight,
                bias: Some(bias),
                scale: None,
            },
            channels,
        }))
    }
}

/// The detection head on the GPU: the fused map [C, H, W] to the stacked raw maps
/// [cls | reg | dir | zero padding, H, W]; post-processing runs on the host
/// (`crate::detection`).
pub struct DetectionHeadGpu {
    step: Step,
    pub maps: Tensor,
    pub channels: [usize; 3],
    _conv: Conv2dGpu,
}

impl DetectionHeadGpu {
    pub fn new(
        ctx: &GpuContext,
        w: &DetectionWeights,
        fused: &Tensor,
        (h, wd): (usize, usize),
    ) -> Result<Self> {
        let conv = w.heads.upload(ctx);
        let maps = ctx.tensor("detection.maps", &[w.heads.out_channels, h, wd]);
        let flags = Conv2dFlags {
            bias: true,
            relu: false,
            ..Conv2dFlags::default()
        };
        let step = conv.forward(ctx, (1, (h, wd)), fused, &maps, flags)?;
        Ok(DetectionHeadGpu {
            step,
            maps,
            channels: w.channels,
            _conv: conv,
        })
    }
}

impl Stage for DetectionHeadGpu {
    fn name(&self) -> &'static str {
        "detection_head"
    }

    fn steps(&self, _frame: &FrameSpec) -> Vec<&Step> {
        vec![&self.step]
    }
}
