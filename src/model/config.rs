//! The model config carried in the weights file's `config` metadata (docs/numerics.md section 9),
//! with the official CoBEVT argument names.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::ops::comoe::Pooling;
use crate::ops::conv::PaddingMode;

pub use super::lidar_config::{DetectionConfig, LidarConfig};

/// SwapFusion arguments (`fax_fusion` in the official yaml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    pub input_dim: usize,
    pub mlp_dim: usize,
    pub agent_size: usize,
    pub window_size: usize,
    pub dim_head: usize,
    pub depth: usize,
    #[serde(default)]
    pub mask: bool,
}

/// How CoMoE pools a slot map (`pool_type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoolType {
    /// A 3-D average pool over (C, H, W) jointly.
    Dynamic,
    /// Adaptive average pooling of H, W per channel.
    Static,
}

/// The camera encoder's ResNet (`encoder` in the official yaml): which ResNet, the image size
/// the model takes, and which layers' outputs FAX reads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    pub num_layers: usize,
    pub image_height: usize,
    pub image_width: usize,
    pub id_pick: Vec<usize>,
    /// Whether training started from ImageNet weights; no bearing on inference.
    #[serde(default)]
    pub pretrained: bool,
}

impl EncoderConfig {
    fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        if self.num_layers != 34 {
            return bad(format!(
                "encoder.num_layers is {}: only ResNet34 (the released models') is supported",
                self.num_layers
            ));
        }
        if self.id_pick.is_empty() || self.id_pick.iter().any(|&i| i > 3) {
            return bad(format!(
                "encoder.id_pick {:?} must name ResNet layers 0..=3",
                self.id_pick
            ));
        }
        let ok = |n: usize| (32..=4096).contains(&n) && n.is_multiple_of(32);
        if !ok(self.image_height) || !ok(self.image_width) {
            return bad(format!(
                "encoder image size {}x{} must be multiples of 32 (ResNet's strides), 32..=4096",
                self.image_height, self.image_width
            ));
        }
        Ok(())
    }
}

/// FAX's arguments (`fax` in the official yaml), official names; per-level lists have one entry
/// per ResNet level the encoder picks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaxConfig {
    pub dim: Vec<usize>,
    pub middle: Vec<usize>,
    pub bev_embedding: BevEmbeddingConfig,
    pub cross_view: CrossViewConfig,
    pub cross_view_swap: CrossViewSwapConfig,
    pub self_attn: SelfAttnConfig,
    /// The trainer's record of the ResNet levels' shapes (checked by tools/convert.py).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone_output_shape: Option<serde_json::Value>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BevEmbeddingConfig {
    pub sigma: f64,
    pub bev_height: usize,
    pub bev_width: usize,
    pub h_meters: f64,
    pub w_meters: f64,
    pub offset: f64,
    pub upsample_scales: Vec<usize>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CrossViewConfig {
    pub image_height: usize,
    pub image_width: usize,
    #[serde(default)]
    pub no_image_features: bool,
    #[serde(default = "yes")]
    pub skip: bool,
    pub heads: Vec<usize>,
    pub dim_head: Vec<usize>,
    pub qkv_bias: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CrossViewSwapConfig {
    /// The official `add_rel_pos_emb` returns its input: no effect either way.
    #[serde(default)]
    pub rel_pos_emb: bool,
    pub q_win_size: Vec<[usize; 2]>,
    pub feat_win_size: Vec<[usize; 2]>,
    pub bev_embedding_flag: Vec<bool>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelfAttnConfig {
    pub dim_head: usize,
    pub window_size: usize,
    /// Inert at inference.
    #[serde(default)]
    pub dropout: f64,
}

impl FaxConfig {
    pub fn levels(&self) -> usize {
        self.middle.len()
    }

    /// The BEV size at level `i`.
    pub fn bev_size(&self, i: usize) -> (usize, usize) {
        let s = self.bev_embedding.upsample_scales[i];
        (
            self.bev_embedding.bev_height / s,
            self.bev_embedding.bev_width / s,
        )
    }

    /// Everything the engine relies on, against the ResNet levels' (channels, h, w).
    pub fn validate(&self, levels: &[(usize, (usize, usize))]) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        let n = self.levels();
        let per_level = [
            ("dim", self.dim.len()),
            ("cross_view.heads", self.cross_view.heads.len()),
            ("cross_view.dim_head", self.cross_view.dim_head.len()),
            (
                "cross_view_swap.q_win_size",
                self.cross_view_swap.q_win_size.len(),
            ),
            (
                "cross_view_swap.feat_win_size",
                self.cross_view_swap.feat_win_size.len(),
            ),
            (
                "cross_view_swap.bev_embedding_flag",
                self.cross_view_swap.bev_embedding_flag.len(),
            ),
            (
                "bev_embedding.upsample_scales",
                self.bev_embedding.upsample_scales.len(),
            ),
        ];
        if n != levels.len() {
            return bad(format!(
                "fax.middle has {n} levels, the encoder picks {} ResNet layers",
                levels.len()
            ));
        }
        if let Some((name, len)) = per_level.iter().find(|(_, len)| *len < n) {
            return bad(format!("fax.{name} has {len} entries for {n} levels"));
        }
        let be = &self.bev_embedding;
        if let Some(s) = be.upsample_scales[..n].iter().find(|&&s| s == 0 || s > 64) {
            return bad(format!(
                "fax.bev_embedding.upsample_scales {:?}: {s} is no scale (1..=64)",
                be.upsample_scales
            ));
        }
        if be.bev_height == 0 || be.bev_width == 0 || be.bev_height > 4096 || be.bev_width > 4096 {
            return bad(format!(
                "fax.bev_embedding: a {} x {} BEV (1..=4096 a side)",
                be.bev_height, be.bev_width
            ));
        }
        if !(be.h_meters.is_finite()
            && be.w_meters.is_finite()
            && be.h_meters > 0.0
            && be.w_meters > 0.0
            && be.offset.is_finite())
        {
            return bad(format!(
                "fax.bev_embedding: {} x {} metres, offset {} (positive, finite)",
                be.h_meters, be.w_meters, be.offset
            ));
        }
        if let Some(m) = self.middle.iter().find(|&&m| m > 16) {
            return bad(format!(
                "fax.middle {:?}: {m} Bottlenecks at a level, at most 16",
                self.middle
            ));
        }
        if !self.cross_view.skip {
            return bad(
                "fax.cross_view.skip false is not supported (the released models keep the skips)"
                    .into(),
            );
        }
        let d = self.dim[0];
        if d == 0 || d > 2048 || !d.is_multiple_of(16) || self.dim.iter().any(|&x| x != d) {
            return bad(format!(
                "fax.dim {:?}: one width, a multiple of 16 up to 2048, at every level",
                self.dim
            ));
        }
        for (i, &(_, feat)) in levels.iter().enumerate() {
            let (bh, bw) = self.bev_size(i);
            let (heads, dh) = (self.cross_view.heads[i], self.cross_view.dim_head[i]);
            if heads == 0 || heads > 64 || dh == 0 || !dh.is_multiple_of(4) || dh > 64 {
                return bad(format!(
                    "fax level {i}: {heads} heads of {dh}: 1..=64 heads, dim_head a multiple of 4, at most 64"
                ));
            }
            let shape = crate::ops::cross_attention::CrossShape {
                agents: 1,
                q_cams: 1,
                k_cams: 1,
                heads,
                dim_head: dh,
                bev: (bh, bw),
                q_win: self.cross_view_swap.q_win_size[i].into(),
                feat,
                k_win: self.cross_view_swap.feat_win_size[i].into(),
                grid: false,
            };
            shape
                .check()
                .or_else(|why| bad(format!("fax level {i}: {why}")))?;
            if i + 1 < n && self.bev_size(i + 1) != (bh / 2, bw / 2) {
                return bad(format!(
                    "fax level {}: the BEV map must halve at each level ({bh} x {bw} -> {:?})",
                    i + 1,
                    self.bev_size(i + 1)
                ));
            }
        }
        let (bh, bw) = self.bev_size(n - 1);
        let sa = &self.self_attn;
        if sa.window_size != bh
            || bh != bw
            || sa.dim_head == 0
            || !d.is_multiple_of(sa.dim_head)
            || !sa.dim_head.is_multiple_of(4)
        {
            return bad(format!(
                "fax.self_attn: window {} over the last {bh} x {bw} BEV map with dim_head {} (the window must be the square map, dim_head divide {d})",
                sa.window_size, sa.dim_head
            ));
        }
        Ok(())
    }
}

/// CoMoE's arguments (`comoe` in the released yaml), every one of them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComoeConfig {
    pub feature_dim: usize,
    pub mlp_input_dim: usize,
    pub mlp_hidden_dim: usize,
    pub latent_dim: usize,
    pub kernel_size: usize,
    pub pool_type: PoolType,
    pub pool_kernel_size: usize,
    pub pool_stride: usize,
    pub padding_mode: PaddingMode,
    pub mask_fill_value: f64,
    pub use_residual: bool,
    pub residual_weight: f64,
}

impl ComoeConfig {
    pub fn pooling(&self) -> Pooling {
        match self.pool_type {
            PoolType::Dynamic => Pooling::Dynamic {
                kernel: self.pool_kernel_size,
                stride: self.pool_stride,
            },
            PoolType::Static => Pooling::Static {
                size: self.pool_kernel_size,
            },
        }
    }

    /// The factor on the experts' sum in F_res (1 when F_res is the sum itself).
    pub fn moe_scale(&self) -> f32 {
        if self.use_residual {
            self.residual_weight as f32
        } else {
            1.0
        }
    }
}

/// The FusionModule's arguments (`fusion_module` in the released yaml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionModuleConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub attention_reduction: usize,
}

impl FusionModuleConfig {
    /// Hidden width of the squeeze-excitation over the L + 1 maps: (L + 1) C / r, floored.
    pub fn attention_channels(&self, slots: usize) -> usize {
        (slots + 1) * self.in_channels / self.attention_reduction
    }
}

/// The spatial transform's arguments (`sttf`): metres per BEV pixel of the camera model's
/// 256 x 256 output and its downsampling to the fused grid.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SttfConfig {
    pub resolution: f64,
    pub downsample_rate: f64,
    #[serde(default = "yes")]
    pub use_roi_mask: bool,
}

fn yes() -> bool {
    true
}

/// The decoder's arguments (`decoder`, NaiveDecoder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    pub input_dim: usize,
    pub num_layer: usize,
    /// Channels per stage, shallowest first (the stages run from the last entry to the first).
    pub num_ch_dec: Vec<usize>,
}

/// Which segmentation heads are live (`target`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Target {
    Dynamic,
    Static,
    Both,
}

/// The segmentation head's part of the config: the decoder and the heads after it.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentationHead {
    pub decoder: DecoderConfig,
    pub seg_head_dim: usize,
    pub target: Target,
    pub output_class: usize,
    pub output_class_static: Option<usize>,
}

impl SegmentationHead {
    /// The live heads: name and classes, in the order of their stacked logits.
    pub fn heads_classes(&self) -> Vec<(&'static str, usize)> {
        let n = self.output_class;
        match self.target {
            Target::Dynamic => vec![("dynamic", n)],
            Target::Static => vec![("static", n)],
            Target::Both => vec![
                ("dynamic", n),
                ("static", self.output_class_static.unwrap_or(n)),
            ],
        }
    }
}

/// The model's arguments, as the official `model.args` names them (plus `bev_shape`,
/// `output_class_static` and `com_range`, which the official code takes from elsewhere), every
/// one typed and validated once, in [`ModelConfig::from_json`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub max_cav: usize,
    pub fax_fusion: FusionConfig,
    /// The camera and BEV track's warp (absent from a LiDAR model, which warps as HEAL does).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sttf: Option<SttfConfig>,
    /// The LiDAR encoder (docs/numerics.md section 10), with the detection head its model has.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar: Option<LidarConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection: Option<DetectionConfig>,
    /// The segmentation head: `decoder`, `seg_head_dim`, `target` and `output_class` (all or
    /// none; read them through [`ModelConfig::segmentation`]). A model with another head (the
    /// LiDAR track's detection head) need not have them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoder: Option<DecoderConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seg_head_dim: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<Target>,
    /// Classes of the live head(s); with `target` both, the dynamic head's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output_class: Option<usize>,
    /// The static head's classes with `target` both (default: `output_class`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output_class_static: Option<usize>,
    /// CoBEVMoE's expert fusion; without it (and `fusion_module`) the model is plain CoBEVT.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub comoe: Option<ComoeConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_module: Option<FusionModuleConfig>,
    /// Communication range in metres (x-y distance to the ego); 70 when the file does not say.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub com_range: Option<f64>,
    /// The camera encoder's ResNet (`encoder` in the official yaml).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<EncoderConfig>,
    /// The camera encoder's cross-view transformer (`fax`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fax: Option<FaxConfig>,
    /// The NaiveCompressor's ratio (`model.args.compression`): each agent's map goes C ->
    /// C / ratio -> C (`naive_compressor.*`) before the warp; absent or 0, no compressor. A
    /// ratio must divide the channels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compression: Option<usize>,
    /// BEV grid of every agent's feature map, [H, W] (our key: the official code derives it
    /// from the camera encoder's config, which a model that runs from BEV features lacks).
    pub bev_shape: [usize; 2],
    /// Arguments of stages this runtime does not run (the official trainer's other keys),
    /// kept as the file has them and never read.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

impl ModelConfig {
    pub fn from_json(text: &str) -> Result<Self> {
        // The key at fault by its path (`fax_fusion.input_dim: invalid type ...`), not a column.
        let mut json = serde_json::Deserializer::from_str(text);
        let config: ModelConfig = serde_path_to_error::deserialize(&mut json).map_err(|e| {
            let at = e.path().to_string();
            let what = e.into_inner();
            // serde_json's own position means little in a one-line metadata entry.
            let what = what.to_string();
            let what = what.split(" at line ").next().unwrap_or(&what).to_string();
            Error::Config(if at == "." {
                format!("cannot read the config metadata: {what}")
            } else {
                format!("cannot read the config metadata: {at}: {what}")
            })
        })?;
        config.validate()?;
        Ok(config)
    }

    pub fn channels(&self) -> usize {
        self.fax_fusion.input_dim
    }
    pub fn height(&self) -> usize {
        self.bev_shape[0]
    }
    pub fn width(&self) -> usize {
        self.bev_shape[1]
    }
    pub fn slots(&self) -> usize {
        self.max_cav
    }
    pub fn heads(&self) -> usize {
        self.fax_fusion.input_dim / self.fax_fusion.dim_head
    }

    /// Metres per BEV cell: `sttf.resolution * sttf.downsample_rate` (0.390625 * 8 for OPV2V);
    /// for a LiDAR model the range's x extent over the map's width.
    pub fn metres_per_cell(&self) -> f64 {
        match (&self.sttf, &self.lidar) {
            (Some(s), _) => s.resolution * s.downsample_rate,
            (None, Some(l)) => (l.lidar_range[3] - l.lidar_range[0]) / self.width() as f64,
            (None, None) => f64::NAN,
        }
    }

    /// Whether the ROI mask is used (else every cell of a real slot counts; a LiDAR model,
    /// as HEAL's CoBEVT, masks by the cav flags alone).
    pub fn use_roi_mask(&self) -> bool {
        self.sttf.as_ref().is_some_and(|s| s.use_roi_mask)
    }

    /// The segmentation head's config, when the model has one (validated: all its fields or
    /// none).
    pub fn segmentation(&self) -> Option<SegmentationHead> {
        Some(SegmentationHead {
            decoder: self.decoder.clone()?,
            seg_head_dim: self.seg_head_dim?,
            target: self.target?,
            output_class: self.output_class?,
            output_class_static: self.output_class_static,
        })
    }

    /// Side of the square maps the segmentation head predicts (the BEV grid upsampled
    /// `num_layer` times), when the model has one.
    pub fn output_size(&self) -> Option<usize> {
        self.segmentation()
            .map(|s| self.height() << s.decoder.num_layer)
    }

    /// The live segmentation heads: name and classes, in the order of their stacked logits
    /// (none for a model without a segmentation head).
    pub fn heads_classes(&self) -> Vec<(&'static str, usize)> {
        self.segmentation()
            .map_or_else(Vec::new, |s| s.heads_classes())
    }

    /// A LiDAR model's post-processing parameters.
    pub fn detection_params(&self) -> Option<crate::detection::DetectionParams> {
        Some(self.detection.as_ref()?.params(self.lidar.as_ref()?))
    }

    /// The NaiveCompressor's ratio, when the model compresses its agents' maps (the official
    /// code's `compression > 0`).
    pub fn compression_ratio(&self) -> Option<usize> {
        self.compression.filter(|&r| r > 0)
    }

    /// Communication range in metres (70 when the file does not say).
    pub fn com_range(&self) -> f64 {
        self.com_range.unwrap_or(70.0)
    }

    /// Reject configs the kernels cannot run, naming the argument at fault.
    pub fn validate(&self) -> Result<()> {
        let f = &self.fax_fusion;
        let bad = |what: String| Err(Error::Config(what));
        if self.max_cav == 0 {
            return bad("max_cav must be at least 1".into());
        }
        if f.agent_size != self.max_cav {
            return bad(format!(
                "fax_fusion.agent_size ({}) must equal max_cav ({}): the bias table spans the slots",
                f.agent_size, self.max_cav
            ));
        }
        if f.input_dim == 0 || !f.input_dim.is_multiple_of(4) {
            return bad(format!(
                "fax_fusion.input_dim ({}) must be a positive multiple of 4",
                f.input_dim
            ));
        }
        if f.dim_head == 0
            || !f.dim_head.is_multiple_of(4)
            || !f.input_dim.is_multiple_of(f.dim_head)
        {
            return bad(format!(
                "fax_fusion.dim_head ({}) must be a multiple of 4 that divides input_dim ({})",
                f.dim_head, f.input_dim
            ));
        }
        if f.mlp_dim == 0 || !f.mlp_dim.is_multiple_of(4) {
            return bad(format!(
                "fax_fusion.mlp_dim ({}) must be a positive multiple of 4",
                f.mlp_dim
            ));
        }
        let [h, w] = self.bev_shape;
        if f.window_size == 0
            || h == 0
            || w == 0
            || h % f.window_size != 0
            || w % f.window_size != 0
        {
            return bad(format!(
                "bev_shape {h}x{w} must be a non-empty multiple of fax_fusion.window_size ({})",
                f.window_size
            ));
        }
        if f.depth == 0 {
            return bad("fax_fusion.depth must be at least 1".into());
        }
        // Bounds far beyond any real model, so that a corrupt file cannot ask for absurd
        // allocations (or overflow a size computation) before a tensor is even read.
        for (name, value, max) in [
            ("max_cav", self.max_cav, 64),
            ("fax_fusion.input_dim", f.input_dim, 4096),
            ("fax_fusion.mlp_dim", f.mlp_dim, 65536),
            ("fax_fusion.window_size", f.window_size, 64),
            ("fax_fusion.depth", f.depth, 64),
            ("bev_shape[0]", h, 1024),
            ("bev_shape[1]", w, 1024),
        ] {
            if value > max {
                return bad(format!("{name} is {value}, beyond the supported {max}"));
            }
        }
        let map_bytes = (self.max_cav * f.input_dim.max(f.mlp_dim) * h * w * 4) as u64;
        if map_bytes > 1 << 32 {
            return bad(format!(
                "one [max_cav, channels, H, W] map would take {} MiB",
                map_bytes >> 20
            ));
        }
        match (&self.sttf, &self.lidar) {
            (Some(s), None) => {
                let cell = self.metres_per_cell();
                if !(cell.is_finite() && cell > 0.0) {
                    return bad(format!(
                        "sttf gives {cell} metres per cell (resolution {} x downsample_rate {})",
                        s.resolution, s.downsample_rate
                    ));
                }
            }
            (None, None) => {
                return bad(
                    "no `sttf` section: a camera or BEV model warps its agents' maps by it".into(),
                )
            }
            (Some(_), Some(_)) => return bad(
                "both `sttf` and `lidar`: a LiDAR model warps its maps as HEAL does, without sttf"
                    .into(),
            ),
            (None, Some(_)) => {}
        }
        self.validate_lidar()?;
        self.validate_heads()?;
        self.validate_encoder()?;
        if let Some(r) = self.com_range {
            if !(r.is_finite() && r > 0.0) {
                return bad(format!(
                    "com_range ({r}) must be a positive number of metres"
                ));
            }
        }
        self.validate_compression()?;
        self.validate_comoe()
    }

    /// The NaiveCompressor's ratio divides the channels (its encoder's C / ratio outputs), on
    /// the camera and BEV track (the LiDAR track's HEAL model has no such module here).
    fn validate_compression(&self) -> Result<()> {
        let Some(r) = self.compression_ratio() else {
            return Ok(());
        };
        let c = self.channels();
        if self.lidar.is_some() {
            return Err(Error::Config(format!(
                "compression is {r} on a LiDAR model: the NaiveCompressor runs on the camera and BEV track only"
            )));
        }
        if r > c || !c.is_multiple_of(r) {
            return Err(Error::Config(format!(
                "compression ({r}) must divide the map's channels (fax_fusion.input_dim {c}): the NaiveCompressor sends C / ratio channels"
            )));
        }
        Ok(())
    }

    /// The camera encoder: both sections or neither, each valid, FAX against the ResNet levels
    /// the encoder picks, and its maps of exactly the size the fusion takes.
    fn validate_encoder(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        let (enc, fax) = match (&self.encoder, &self.fax) {
            (None, None) => return Ok(()),
            (Some(e), Some(f)) => (e, f),
            (Some(_), None) => {
                return bad(
                    "an `encoder` section without `fax`: the camera encoder needs both".into(),
                )
            }
            (None, Some(_)) => {
                return bad(
                    "a `fax` section without `encoder`: the camera encoder needs both".into(),
                )
            }
        };
        enc.validate()?;
        fax.validate(&crate::model::encoder::resnet::picked_levels(enc))?;
        let (h, w) = fax.bev_size(fax.levels() - 1);
        let (c, fh, fw) = (self.channels(), self.height(), self.width());
        if (fax.dim[0], h, w) != (c, fh, fw) {
            return bad(format!(
                "the camera encoder gives [{}, {h}, {w}] maps (fax.dim, fax.bev_embedding), the fusion takes [{c}, {fh}, {fw}]",
                fax.dim[0]
            ));
        }
        Ok(())
    }

    /// The LiDAR encoder and its detection head come together, without the camera encoder,
    /// and give the maps the fusion takes.
    fn validate_lidar(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        let (lidar, det) = match (&self.lidar, &self.detection) {
            (None, None) => return Ok(()),
            (Some(l), Some(d)) => (l, d),
            (Some(_), None) => {
                return bad("a `lidar` section without `detection`: the LiDAR model's head".into())
            }
            (None, Some(_)) => {
                return bad(
                    "a `detection` section without `lidar`: its anchors come from the pillar grid"
                        .into(),
                )
            }
        };
        if self.encoder.is_some() || self.fax.is_some() {
            return bad(
                "both a camera encoder (`encoder`, `fax`) and `lidar`: a model has one encoder"
                    .into(),
            );
        }
        lidar.validate()?;
        let (c, h, w) = lidar.map_shape();
        let (mc, mh, mw) = (self.channels(), self.height(), self.width());
        if (c, h, w) != (mc, mh, mw) {
            return bad(format!(
                "the LiDAR encoder gives [{c}, {h}, {w}] maps (the pillar grid through the backbone and shrink_header), the fusion takes [{mc}, {mh}, {mw}] (fax_fusion.input_dim, bev_shape)"
            ));
        }
        let fused = self.fusion_module.as_ref().map_or(mc, |f| f.out_channels);
        det.validate(lidar, fused, (mh, mw))
    }

    /// The model has one head, and each head's fields are all there: the segmentation head,
    /// or a LiDAR model's detection head.
    fn validate_heads(&self) -> Result<()> {
        if self.detection.is_some() {
            let seg: Vec<&str> = [
                ("decoder", self.decoder.is_some()),
                ("seg_head_dim", self.seg_head_dim.is_some()),
                ("target", self.target.is_some()),
                ("output_class", self.output_class.is_some()),
            ]
            .iter()
            .filter(|f| f.1)
            .map(|f| f.0)
            .collect();
            if !seg.is_empty() {
                return Err(Error::Config(format!(
                    "a detection model with segmentation fields ({}): a model has one head",
                    seg.join(", ")
                )));
            }
            return Ok(());
        }
        let fields = [
            ("decoder", self.decoder.is_some()),
            ("seg_head_dim", self.seg_head_dim.is_some()),
            ("target", self.target.is_some()),
            ("output_class", self.output_class.is_some()),
        ];
        let missing: Vec<&str> = fields.iter().filter(|f| !f.1).map(|f| f.0).collect();
        match missing.len() {
            0 => self.validate_decoder(),
            4 => Err(Error::Config(
                "the model has no head: a segmentation head needs decoder, seg_head_dim, target and output_class".into(),
            )),
            _ => Err(Error::Config(format!(
                "the segmentation head lacks {} (it needs decoder, seg_head_dim, target and output_class)",
                missing.join(", ")
            ))),
        }
    }

    /// The decoder and heads must fit the fused map and each other.
    fn validate_decoder(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        let head = self
            .segmentation()
            .expect("validate_heads checked the fields");
        let d = &head.decoder;
        let (layers, ch) = (d.num_layer, &d.num_ch_dec);
        if layers == 0 || layers > 6 {
            return bad(format!("decoder.num_layer {layers} must be 1..=6"));
        }
        let side = self.height().max(self.width()) << layers;
        if side > 2048 {
            return bad(format!(
                "the decoder's output would be {side} cells a side (bev_shape {}x{} upsampled {layers} times by decoder.num_layer), beyond 2048",
                self.height(),
                self.width()
            ));
        }
        if ch.len() != layers {
            return bad(format!(
                "decoder.num_ch_dec has {} entries for num_layer {layers}",
                ch.len()
            ));
        }
        if ch.iter().any(|&c| c == 0 || c > 4096) {
            return bad(format!("decoder.num_ch_dec {ch:?} must lie in 1..=4096"));
        }
        let fused = self
            .fusion_module
            .as_ref()
            .map_or(self.channels(), |f| f.out_channels);
        if d.input_dim != fused {
            return bad(format!(
                "decoder.input_dim ({}) must equal the fused channels ({fused})",
                d.input_dim
            ));
        }
        if head.seg_head_dim != ch[0] {
            return bad(format!(
                "seg_head_dim ({}) must equal the decoder's last channels ({})",
                head.seg_head_dim, ch[0]
            ));
        }
        for (name, n) in self.heads_classes() {
            if n == 0 || n > 255 {
                return bad(format!("the {name} head's {n} classes must lie in 1..=255"));
            }
        }
        Ok(())
    }

    /// CoMoE and the FusionModule come together, and must fit the maps they fuse.
    fn validate_comoe(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(what));
        if self.other.contains_key("dmoe") {
            return bad(DMOE_REPLACED.into());
        }
        let (c, [h, w], l) = (self.channels(), self.bev_shape, self.max_cav);
        let (m, f) = match (&self.comoe, &self.fusion_module) {
            (None, None) => return Ok(()),
            (Some(m), Some(f)) => (m, f),
            (Some(_), None) => return bad(
                "the config has 'comoe' but no 'fusion_module': the released model always has both"
                    .into(),
            ),
            (None, Some(_)) => return bad(
                "the config has 'fusion_module' but no 'comoe': the released model always has both"
                    .into(),
            ),
        };
        if m.feature_dim != c {
            return bad(format!(
                "comoe.feature_dim ({}) must equal the fused maps' channels, fax_fusion.input_dim ({c})",
                m.feature_dim
            ));
        }
        if m.kernel_size % 2 == 0 {
            return bad(format!(
                "comoe.kernel_size ({}) must be odd to keep the map's size",
                m.kernel_size
            ));
        }
        if m.kernel_size != 3 {
            return bad(format!(
                "comoe.kernel_size {} is not supported: this engine's expert convolution is 3x3 (the published value)",
                m.kernel_size
            ));
        }
        let pooled = m.pooling().output(c, h, w).ok_or_else(|| {
            Error::Config(format!(
                "comoe: a {:?} pool of kernel {} and stride {} does not fit a [{c}, {h}, {w}] map",
                m.pool_type, m.pool_kernel_size, m.pool_stride
            ))
        })?;
        let flat: usize = pooled.iter().product();
        if flat != m.mlp_input_dim {
            return bad(format!(
                "comoe: the {:?} pool of a [{c}, {h}, {w}] map (kernel {}, stride {}) gives {} = {flat} values, but mlp_input_dim is {}: the released model cannot run this config either",
                m.pool_type,
                m.pool_kernel_size,
                m.pool_stride,
                pooled.map(|d| d.to_string()).join(" x "),
                m.mlp_input_dim
            ));
        }
        if m.mlp_hidden_dim == 0 || m.latent_dim == 0 || !m.latent_dim.is_multiple_of(4) {
            return bad(format!(
                "comoe: mlp_hidden_dim ({}) must be positive and latent_dim ({}) a positive multiple of 4",
                m.mlp_hidden_dim, m.latent_dim
            ));
        }
        for (name, value) in [
            ("mlp_input_dim", m.mlp_input_dim),
            ("mlp_hidden_dim", m.mlp_hidden_dim),
            ("latent_dim", m.latent_dim),
        ] {
            if value > 65536 {
                return bad(format!(
                    "comoe.{name} is {value}, beyond the supported 65536"
                ));
            }
        }
        for (name, value) in [
            ("mask_fill_value", m.mask_fill_value),
            ("residual_weight", m.residual_weight),
        ] {
            if !value.is_finite() || value.abs() > f32::MAX as f64 {
                return bad(format!("comoe.{name} ({value}) must be a finite f32"));
            }
        }
        if m.padding_mode == PaddingMode::Reflect && (h < 2 || w < 2) {
            return bad(format!(
                "comoe.padding_mode reflect needs maps of at least 2 x 2 cells, not {h} x {w}"
            ));
        }
        if f.in_channels != c {
            return bad(format!(
                "fusion_module.in_channels ({}) must equal the maps' channels ({c})",
                f.in_channels
            ));
        }
        if f.attention_reduction == 0 || f.attention_channels(l) == 0 {
            return bad(format!(
                "fusion_module.attention_reduction ({}) leaves no channel of (max_cav + 1) * in_channels = {}",
                f.attention_reduction,
                (l + 1) * c
            ));
        }
        if f.out_channels == 0 || f.out_channels > 4096 {
            return bad(format!(
                "fusion_module.out_channels ({}) must be in 1..=4096",
                f.out_channels
            ));
        }
        if let Some(d) = &self.decoder {
            if f.out_channels != d.input_dim {
                return bad(format!(
                    "fusion_module.out_channels ({}) must equal decoder.input_dim ({}): the decoder reads the FusionModule's output",
                    f.out_channels, d.input_dim
                ));
            }
        }
        Ok(())
    }
}

/// Why a file of the earlier `dmoe` variant no longer loads.
pub const DMOE_REPLACED: &str = "this file holds the 'dmoe' variant (an earlier reading of the CoBEVMoE paper), which no released checkpoint uses: the engine now runs CoBEVMoE as its authors released it ('comoe' and 'fusion_module'); convert a released checkpoint with tools/convert.py, or regenerate the file with tools/regenerate.py";

#[cfg(test)]
mod tests {
    use super::*;

    fn json(window: usize, agent_size: usize) -> String {
        serde_json::json!({
            "max_cav": 5, "bev_shape": [32, 32],
            "fax_fusion": {"input_dim": 128, "mlp_dim": 256, "agent_size": agent_size,
                           "window_size": window, "dim_head": 32, "depth": 3, "mask": true},
            "com_range": 70.0,
            "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": true},
            "decoder": {"input_dim": 128, "num_layer": 3, "num_ch_dec": [32, 64, 128]},
            "seg_head_dim": 32, "target": "both", "output_class": 2, "output_class_static": 3
        })
        .to_string()
    }

    #[test]
    fn the_opv2v_config_reads_typed() {
        let c = ModelConfig::from_json(&json(8, 5)).unwrap();
        assert_eq!(
            (c.slots(), c.channels(), c.heads(), c.height()),
            (5, 128, 4, 32)
        );
        assert_eq!(c.com_range(), 70.0);
        assert_eq!((c.metres_per_cell(), c.output_size()), (3.125, Some(256)));
        assert_eq!(c.heads_classes(), vec![("dynamic", 2), ("static", 3)]);
    }

    #[test]
    fn huge_maps_blame_the_grid_and_the_upsampling_together() {
        let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
        v["bev_shape"] = serde_json::json!([512, 512]);
        let err = ModelConfig::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("4096 cells a side (bev_shape 512x512 upsampled 3 times"),
            "{err}"
        );
    }

    #[test]
    fn a_config_that_does_not_parse_names_the_key() {
        let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
        v["fax_fusion"]["input_dim"] = serde_json::json!("x");
        let err = ModelConfig::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains("fax_fusion.input_dim: invalid type"), "{err}");
        assert!(!err.contains("column"), "{err}");
        let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
        v.as_object_mut().unwrap().remove("max_cav");
        let err = ModelConfig::from_json(&v.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing field `max_cav`"), "{err}");
    }

    #[test]
    fn the_segmentation_head_is_all_its_fields_or_none_and_a_model_needs_a_head() {
        let edit = |drop: &[&str]| {
            let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
            for k in drop {
                v.as_object_mut().unwrap().remove(*k);
            }
            ModelConfig::from_json(&v.to_string())
        };
        let err = edit(&["seg_head_dim", "target"]).unwrap_err().to_string();
        assert!(err.contains("lacks seg_head_dim, target"), "{err}");
        let all = ["decoder", "seg_head_dim", "target", "output_class"];
        let err = edit(&all).unwrap_err().to_string();
        assert!(err.contains("the model has no head"), "{err}");
        let c = edit(&[]).unwrap();
        let head = c.segmentation().unwrap();
        assert_eq!((head.seg_head_dim, head.decoder.num_layer), (32, 3));
    }

    fn with_comoe(edit: impl Fn(&mut serde_json::Value)) -> Result<ModelConfig> {
        let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
        v["decoder"] =
            serde_json::json!({"input_dim": 128, "num_layer": 3, "num_ch_dec": [32, 64, 128]});
        v["comoe"] = serde_json::json!({
            "feature_dim": 128, "mlp_input_dim": 256, "mlp_hidden_dim": 512, "latent_dim": 128,
            "kernel_size": 3, "pool_type": "dynamic", "pool_kernel_size": 8, "pool_stride": 8,
            "padding_mode": "reflect", "mask_fill_value": -1e9, "use_residual": true,
            "residual_weight": 1.0});
        v["fusion_module"] =
            serde_json::json!({"in_channels": 128, "out_channels": 128, "attention_reduction": 4});
        edit(&mut v);
        ModelConfig::from_json(&v.to_string())
    }

    #[test]
    fn the_published_comoe_config_reads_with_every_option_typed() {
        let c = with_comoe(|_| {}).unwrap();
        let m = c.comoe.as_ref().unwrap();
        assert_eq!(
            m.pooling(),
            Pooling::Dynamic {
                kernel: 8,
                stride: 8
            }
        );
        assert_eq!(m.padding_mode, PaddingMode::Reflect);
        assert_eq!((m.mask_fill_value, m.moe_scale()), (-1e9, 1.0));
        assert_eq!(c.fusion_module.as_ref().unwrap().attention_channels(5), 192);
        for (mode, want) in [
            ("constant", PaddingMode::Zeros),
            ("replicate", PaddingMode::Replicate),
            ("circular", PaddingMode::Circular),
        ] {
            let c = with_comoe(|v| v["comoe"]["padding_mode"] = mode.into()).unwrap();
            assert_eq!(c.comoe.unwrap().padding_mode, want);
        }
        let c = with_comoe(|v| v["comoe"]["use_residual"] = false.into()).unwrap();
        assert_eq!(c.comoe.unwrap().moe_scale(), 1.0);
    }

    #[test]
    fn comoe_configs_that_cannot_run_are_refused_naming_the_numbers() {
        // The published cobevmoe_static.yaml: a static pool of 8 gives 128 * 8 * 8 values.
        let err = with_comoe(|v| v["comoe"]["pool_type"] = "static".into())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("8192") && err.contains("mlp_input_dim is 256"),
            "{err}"
        );
        let err = with_comoe(|v| v["comoe"]["kernel_size"] = 4.into())
            .unwrap_err()
            .to_string();
        assert!(err.contains("kernel_size (4) must be odd"), "{err}");
        let err = with_comoe(|v| v["comoe"]["pool_type"] = "max".into())
            .unwrap_err()
            .to_string();
        assert!(err.contains("max") && err.contains("dynamic"), "{err}");
        let err = with_comoe(|v| v["comoe"]["feature_dim"] = 64.into())
            .unwrap_err()
            .to_string();
        assert!(err.contains("feature_dim (64)"), "{err}");
        let err = with_comoe(|v| {
            v.as_object_mut().unwrap().remove("fusion_module");
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains("no 'fusion_module'"), "{err}");
        let err = with_comoe(|v| v["fusion_module"]["out_channels"] = 64.into())
            .unwrap_err()
            .to_string();
        assert!(err.contains("decoder.input_dim (128)"), "{err}");
        let err = with_comoe(|v| v["comoe"]["residual_weight"] = "one".into())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("residual_weight") || err.contains("invalid type"),
            "{err}"
        );
        let err = with_comoe(|v| v["dmoe"] = serde_json::json!({}))
            .unwrap_err()
            .to_string();
        assert!(err.contains("'dmoe' variant"), "{err}");
    }

    #[test]
    fn a_compression_ratio_divides_the_channels_or_is_refused_and_0_means_none() {
        let with = |ratio: serde_json::Value| {
            let mut v: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
            v["compression"] = ratio;
            ModelConfig::from_json(&v.to_string())
        };
        assert_eq!(
            with(serde_json::json!(4)).unwrap().compression_ratio(),
            Some(4)
        );
        assert_eq!(
            with(serde_json::json!(128)).unwrap().compression_ratio(),
            Some(128)
        );
        assert_eq!(
            with(serde_json::json!(0)).unwrap().compression_ratio(),
            None
        );
        let plain = ModelConfig::from_json(&json(8, 5)).unwrap();
        assert_eq!(plain.compression_ratio(), None);
        for bad in [3, 256] {
            let err = with(serde_json::json!(bad)).unwrap_err().to_string();
            assert!(
                err.contains(&format!(
                    "compression ({bad}) must divide the map's channels"
                )),
                "{err}"
            );
        }
        let err = with(serde_json::json!(-2)).unwrap_err().to_string();
        assert!(err.contains("compression: invalid value"), "{err}");
        let err = with(serde_json::json!("4")).unwrap_err().to_string();
        assert!(err.contains("compression: invalid type"), "{err}");
    }

    #[test]
    fn com_range_is_a_positive_number_or_refused() {
        let with = |v: serde_json::Value| {
            let mut c: serde_json::Value = serde_json::from_str(&json(8, 5)).unwrap();
            c["com_range"] = v;
            ModelConfig::from_json(&c.to_string())
        };
        assert_eq!(with(50.0.into()).unwrap().com_range(), 50.0);
        let err = with("70".into()).unwrap_err().to_string();
        assert!(err.contains("invalid type: string \"70\""), "{err}");
        let err = with((-5.0).into()).unwrap_err().to_string();
        assert!(err.contains("com_range (-5)"), "{err}");
        let err = with(0.0.into()).unwrap_err().to_string();
        assert!(err.contains("com_range (0)"), "{err}");
    }

    #[test]
    fn configs_the_kernels_cannot_run_are_rejected_by_argument() {
        let err = ModelConfig::from_json(&json(7, 5)).unwrap_err().to_string();
        assert!(err.contains("window_size (7)"), "{err}");
        let err = ModelConfig::from_json(&json(8, 4)).unwrap_err().to_string();
        assert!(
            err.contains("agent_size (4) must equal max_cav (5)"),
            "{err}"
        );
        let err = ModelConfig::from_json("{}").unwrap_err().to_string();
        assert!(err.contains("missing field"), "{err}");
    }
}
