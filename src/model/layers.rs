//! The layer vocabulary every stage is built from: `Linear`, `Conv2d`, `BatchNorm`, `LayerNorm`,
//! each defined once, loaded from a prefix-scoped view of the weights ([`Vb`]) under the
//! official module's own tensor names, and uploaded once (`gpu`) into typed GPU tensors whose
//! buffer labels are those names, so that a wgpu error names the layer.
//!
//! Storage policy: a linear layer keeps its file dtype on the host; its GPU weight is stored as
//! the kernel chosen for its products reads it (`GemmWeight::from_matrix`: f16 where that
//! kernel reads halves, f32 otherwise). Convs and norms compute in f32 (f16 widens exactly);
//! a BatchNorm after a conv is folded into it in f64.

use super::weights::Vb;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Step, Tensor};
use crate::ops::conv::{conv3x3_host, conv_weights_for_kernel, ConvFlags, ConvShape};
use crate::ops::conv2d::{
    conv2d_host, conv2d_ref, conv2d_weights, exact_in_f16, pack_f16_weights,
    winograd_gemm_geometry, Conv2dFlags, Conv2dShape,
};
use crate::ops::gemm::{gemm_to_kernel, Epilogue, GemmOutput, GemmWeight};
use crate::tensor::{Matrix, TensorData};

/// torch's LayerNorm and BatchNorm epsilon, which every released model keeps.
pub const NORM_EPS: f32 = 1e-5;

/// `nn.Linear(in, out)`: `{vb}.weight` (out, in) and, with `bias`, `{vb}.bias`.
#[derive(Clone, Debug)]
pub struct Linear {
    pub name: String,
    pub weight: Matrix,
    pub bias: Option<Vec<f32>>,
}

impl Linear {
    pub fn load(vb: &Vb, out_dim: usize, in_dim: usize, bias: bool) -> Result<Self> {
        Self::load_shaped(vb, (out_dim, in_dim), &[out_dim, in_dim], bias)
    }

    /// A linear layer stored as a 1x1 conv's weight `{vb}.weight` (out, in, 1, 1).
    pub fn load_1x1(vb: &Vb, out_dim: usize, in_dim: usize, bias: bool) -> Result<Self> {
        Self::load_shaped(vb, (out_dim, in_dim), &[out_dim, in_dim, 1, 1], bias)
    }

    fn load_shaped(
        vb: &Vb,
        (out_dim, in_dim): (usize, usize),
        stored: &[usize],
        bias: bool,
    ) -> Result<Self> {
        Ok(Linear {
            name: vb.prefix().to_string(),
            weight: Matrix {
                out_dim,
                in_dim,
                data: vb.float("weight", stored)?,
            },
            bias: if bias {
                Some(vb.f32("bias", &[out_dim])?)
            } else {
                None
            },
        })
    }

    pub fn out_dim(&self) -> usize {
        self.weight.out_dim
    }

    pub fn in_dim(&self) -> usize {
        self.weight.in_dim
    }

    /// Output rows `range` as a layer of their own (q of a fused to_qkv), bias included.
    pub fn rows(&self, range: std::ops::Range<usize>) -> Linear {
        Linear {
            name: format!("{}[{}..{}]", self.name, range.start, range.end),
            bias: self.bias.as_ref().map(|b| b[range.clone()].to_vec()),
            weight: self.weight.rows(range),
        }
    }

    /// This layer zero-padded to `rows` outputs and `cols` inputs, in its own dtype: the kernels
    /// need multiples of 4, and zero rows and columns change nothing (a padded unit's output is
    /// its zero bias, and it meets zero weights downstream).
    pub fn padded(&self, rows: usize, cols: usize) -> Linear {
        let (out, inp) = (self.out_dim(), self.in_dim());
        // Zeros are exact in f16: f16 weights stay f16 (the few-row GEMV reads only those; f32
        // ones ran the subgroup GEMM, one pipeline more for a cold start to compile).
        fn pad<T: Copy + Default>(
            v: &[T],
            (out, inp): (usize, usize),
            (rows, cols): (usize, usize),
        ) -> Vec<T> {
            let mut w = vec![T::default(); rows * cols];
            for r in 0..out {
                w[r * cols..r * cols + inp].copy_from_slice(&v[r * inp..(r + 1) * inp]);
            }
            w
        }
        let data = match &self.weight.data {
            TensorData::F16(bits) => TensorData::F16(pad(bits, (out, inp), (rows, cols))),
            _ => TensorData::F32(pad(&self.weight.to_f32(), (out, inp), (rows, cols))),
        };
        Linear {
            name: self.name.clone(),
            weight: Matrix {
                out_dim: rows,
                in_dim: cols,
                data,
            },
            bias: self.bias.as_ref().map(|b| {
                let mut b = b.clone();
                b.resize(rows, 0.0);
                b
            }),
        }
    }

    /// This layer with `bn` (applied after it) folded in, in f32; the result has a bias.
    pub fn folded(&self, bn: &BatchNorm) -> Linear {
        let mut w = self.weight.to_f32();
        let mut bias = self
            .bias
            .clone()
            .unwrap_or_else(|| vec![0.0; self.out_dim()]);
        bn.fold_into(&mut w, &mut bias);
        Linear {
            name: self.name.clone(),
            weight: Matrix {
                data: TensorData::F32(w),
                ..self.weight.clone()
            },
            bias: Some(bias),
        }
    }

    pub fn upload(&self, ctx: &GpuContext) -> LinearGpu {
        LinearGpu {
            name: self.name.clone(),
            weight: GemmWeight::from_matrix(ctx, &format!("{}.weight", self.name), &self.weight),
            bias: self
                .bias
                .as_ref()
                .map(|b| ctx.tensor_from(&format!("{}.bias", self.name), &[b.len()], b)),
        }
    }
}

/// A linear layer on the GPU.
pub struct LinearGpu {
    pub name: String,
    pub weight: GemmWeight,
    pub bias: Option<Tensor>,
}

impl LinearGpu {
    /// `out = epilogue(x W^T + b)` for `x` [rows, in] and `out` [rows, out]: the bias is added
    /// when the layer has one (the epilogue's `bias` is the layer's), then the activation and a
    /// residual `+=` as the epilogue asks.
    pub fn forward(
        &self,
        ctx: &GpuContext,
        x: &Tensor,
        out: &Tensor,
        epilogue: Epilogue,
    ) -> Result<Step> {
        self.forward_to(ctx, x, out, epilogue, GemmOutput::default())
    }

    /// [`LinearGpu::forward`] into a column range of a wider `out`, or over a per-frame number
    /// of rows (`GemmOutput`).
    pub fn forward_to(
        &self,
        ctx: &GpuContext,
        x: &Tensor,
        out: &Tensor,
        epilogue: Epilogue,
        output: GemmOutput,
    ) -> Result<Step> {
        self.forward_to_kernel(ctx, x, out, epilogue, output)
            .map(|(step, _)| step)
    }

    /// [`LinearGpu::forward_to`], and the kernel it runs (a per-frame grid is that kernel's).
    pub fn forward_to_kernel(
        &self,
        ctx: &GpuContext,
        x: &Tensor,
        out: &Tensor,
        epilogue: Epilogue,
        output: GemmOutput,
    ) -> Result<(Step, crate::ops::kernels::Candidate)> {
        let epilogue = Epilogue {
            bias: self.bias.is_some(),
            ..epilogue
        };
        gemm_to_kernel(
            ctx,
            &self.name,
            x,
            (&self.weight, self.bias.as_ref()),
            out,
            epilogue,
            output,
        )
    }
}

/// `nn.LayerNorm(c)`: `{vb}.weight`, `{vb}.bias`.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub name: String,
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub eps: f32,
}

impl LayerNorm {
    pub fn load(vb: &Vb, c: usize) -> Result<Self> {
        Ok(LayerNorm {
            name: vb.prefix().to_string(),
            gamma: vb.f32("weight", &[c])?,
            beta: vb.f32("bias", &[c])?,
            eps: NORM_EPS,
        })
    }

    pub fn upload(&self, ctx: &GpuContext) -> LayerNormGpu {
        let c = self.gamma.len();
        LayerNormGpu {
            name: self.name.clone(),
            gamma: ctx.tensor_from(&format!("{}.weight", self.name), &[c], &self.gamma),
            beta: ctx.tensor_from(&format!("{}.bias", self.name), &[c], &self.beta),
            eps: self.eps,
        }
    }
}

pub struct LayerNormGpu {
    pub name: String,
    pub gamma: Tensor,
    pub beta: Tensor,
    pub eps: f32,
}

impl LayerNormGpu {
    /// `y = LN(x)` over the last axis of `x` [rows, c].
    pub fn forward(&self, ctx: &GpuContext, x: &Tensor, y: &Tensor) -> Result<Step> {
        crate::ops::layer_norm::layer_norm(
            ctx,
            &self.name,
            x,
            (&self.gamma, &self.beta),
            y,
            self.eps,
        )
    }
}

/// `nn.BatchNorm2d(c)` in eval mode: `{vb}.weight`, `.bias`, `.running_mean`, `.running_var`
/// (a negative variance is refused: folded as if valid it would turn whole maps into one class).
#[derive(Clone, Debug)]
pub struct BatchNorm {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
    /// torch's default 1e-5 ([`NORM_EPS`]); HEAL's LiDAR encoder and backbone use 1e-3.
    pub eps: f32,
}

impl BatchNorm {
    pub fn load(vb: &Vb, c: usize) -> Result<Self> {
        Self::load_eps(vb, c, NORM_EPS)
    }

    pub fn load_eps(vb: &Vb, c: usize, eps: f32) -> Result<Self> {
        Ok(BatchNorm {
            gamma: vb.f32("weight", &[c])?,
            beta: vb.f32("bias", &[c])?,
            mean: vb.f32("running_mean", &[c])?,
            var: vb.variances("running_var", c)?,
            eps,
        })
    }

    /// Each channel repeated `k` times in a row (a BatchNorm after a transposed conv, folded
    /// into the 1x1 conv that computes its k = stride^2 sub-pixel outputs per channel).
    pub fn repeated(&self, k: usize) -> BatchNorm {
        let rep = |v: &[f32]| v.iter().flat_map(|&x| std::iter::repeat_n(x, k)).collect();
        BatchNorm {
            gamma: rep(&self.gamma),
            beta: rep(&self.beta),
            mean: rep(&self.mean),
            var: rep(&self.var),
            eps: self.eps,
        }
    }

    /// The per-channel scale s = g / sqrt(var + eps) and shift beta - mean s, in f64.
    pub fn affine(&self) -> (Vec<f64>, Vec<f64>) {
        (0..self.gamma.len())
            .map(|c| {
                let s = self.gamma[c] as f64 / (self.var[c] as f64 + self.eps as f64).sqrt();
                (s, self.beta[c] as f64 - self.mean[c] as f64 * s)
            })
            .unzip()
    }

    /// [`BatchNorm::affine`] rounded to f32, as a standalone BatchNorm kernel takes it.
    pub fn affine_f32(&self) -> (Vec<f32>, Vec<f32>) {
        let (s, t) = self.affine();
        (
            s.into_iter().map(|v| v as f32).collect(),
            t.into_iter().map(|v| v as f32).collect(),
        )
    }

    /// Fold this BatchNorm, applied after a layer, into the layer's weights [out, ...] and bias
    /// `[out]`: w' = w s, b' = b s + shift, in f64.
    pub fn fold_into(&self, w: &mut [f32], bias: &mut [f32]) {
        let (scale, shift) = self.affine();
        let per = w.len() / bias.len();
        for (o, (s, t)) in scale.iter().zip(&shift).enumerate() {
            for v in &mut w[o * per..(o + 1) * per] {
                *v = (*v as f64 * s) as f32;
            }
            bias[o] = (bias[o] as f64 * s + t) as f32;
        }
    }
}

/// `nn.Conv2d(in, out, k, stride, padding)`: `{vb}.weight` [out, in, k, k] and, with `bias`,
/// `{vb}.bias`; a following BatchNorm folds in with [`Conv2d::folded`].
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub name: String,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    /// [out, in, k, k], f32.
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    /// A BatchNorm's per-channel scale kept out of `weight` ([`Conv2d::with_batch_norm`]) and
    /// applied to the product, so that the weights stay the file's f16 values; `None`: folded
    /// in, or no BatchNorm.
    pub scale: Option<Vec<f32>>,
}

impl Conv2d {
    /// `(cin, cout)`, `(kernel, stride, padding)` as `nn.Conv2d` takes them.
    pub fn load(
        vb: &Vb,
        (cin, cout): (usize, usize),
        (kernel, stride, padding): (usize, usize, usize),
        bias: bool,
    ) -> Result<Self> {
        if kernel == 0 || stride == 0 {
            return Err(Error::Config(format!(
                "{}: a conv with kernel {kernel}, stride {stride}",
                vb.prefix()
            )));
        }
        Ok(Conv2d {
            name: vb.prefix().to_string(),
            in_channels: cin,
            out_channels: cout,
            kernel,
            stride,
            padding,
            weight: vb.f32("weight", &[cout, cin, kernel, kernel])?,
            bias: if bias {
                Some(vb.f32("bias", &[cout])?)
            } else {
                None
            },
            scale: None,
        })
    }

    /// This conv with `bn` after it, as [`Conv2d::folded`] makes it, except that weights that
    /// are f16 values exactly (from an f16 file) stay as they are and the BatchNorm's scale is
    /// kept beside them: the kernels then read the weights as packed halves and multiply the
    /// product by the scale before the bias (f16 weights folded in f32 are no longer f16).
    pub fn with_batch_norm(mut self, bn: &BatchNorm) -> Conv2d {
        if self.scale.is_some() || !exact_in_f16(&self.weight) {
            return self.folded(bn);
        }
        let (scale, shift) = bn.affine();
        let mut bias = self
            .bias
            .take()
            .unwrap_or_else(|| vec![0.0; self.out_channels]);
        for (o, b) in bias.iter_mut().enumerate() {
            *b = (*b as f64 * scale[o] + shift[o]) as f32;
        }
        self.bias = Some(bias);
        self.scale = Some(scale.iter().map(|&s| s as f32).collect());
        self
    }

    /// The weights with the kept scale applied, [out, in, k, k]: what the layer multiplies by.
    pub fn folded_weight(&self) -> std::borrow::Cow<'_, [f32]> {
        match &self.scale {
            None => std::borrow::Cow::Borrowed(&self.weight),
            Some(scale) => {
                let per = self.weight.len() / self.out_channels;
                std::borrow::Cow::Owned(
                    self.weight
                        .iter()
                        .enumerate()
                        .map(|(i, &w)| (w as f64 * scale[i / per] as f64) as f32)
                        .collect(),
                )
            }
        }
    }

    /// This conv with `bn` (applied after it) folded in; the result always has a bias.
    pub fn folded(mut self, bn: &BatchNorm) -> Conv2d {
        if self.scale.is_some() {
            self.weight = self.folded_weight().into_owned();
            self.scale = None;
        }
        let mut bias = self
            .bias
            .take()
            .unwrap_or_else(|| vec![0.0; self.out_channels]);
        bn.fold_into(&mut self.weight, &mut bias);
        self.bias = Some(bias);
        self
    }

    /// The bias, zeros where the layer has none.
    pub fn bias_or_zeros(&self) -> Vec<f32> {
        self.bias
            .clone()
            .unwrap_or_else(|| vec![0.0; self.out_channels])
    }
}

impl Conv2d {
    /// Input channels as the kernels take them (in fours: the RGB stem reads a zero fourth).
    pub fn padded_in(&self) -> usize {
        self.in_channels.next_multiple_of(4)
    }

    /// The conv over `images` maps of `hw`.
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

    /// CPU reference on maps with [`Conv2d::padded_in`] channels; `prior` is what the output
    /// held (read with `flags.add`).
    pub fn reference(
        &self,
        x: &[f32],
        prior: &[f32],
        images: usize,
        hw: (usize, usize),
        flags: Conv2dFlags,
    ) -> Vec<f32> {
        let taps = self.kernel * self.kernel;
        let weight = self.folded_weight();
        let mut w = vec![0.0f32; self.out_channels * self.padded_in() * taps];
        for o in 0..self.out_channels {
            for i in 0..self.in_channels {
                let from = (o * self.in_channels + i) * taps;
                let to = (o * self.padded_in() + i) * taps;
                w[to..to + taps].copy_from_slice(&weight[from..from + taps]);
            }
        }
        let flags = Conv2dFlags {
            bias: self.bias.is_some(),
            ..flags
        };
        conv2d_ref(
            x,
            &w,
            &self.bias_or_zeros(),
            prior,
            self.shape(images, hw),
            flags,
        )
    }

    /// Upload for the general conv kernels (`ops::conv2d`): f16-exact weights as packed
    /// halves (with the kept BatchNorm scale after the bias, `Conv2dFlags::scale`), any other
    /// as f32 with the scale folded in.
    pub fn upload(&self, ctx: &GpuContext) -> Conv2dGpu {
        let packed = exact_in_f16(&self.weight);
        // f16-exact weights were not folded (`with_batch_norm`), or had no BatchNorm.
        let weight = if packed {
            std::borrow::Cow::Borrowed(&self.weight[..])
        } else {
            self.folded_weight()
        };
        let laid = conv2d_weights(
            &weight,
            self.out_channels,
            self.in_channels,
            self.kernel,
            self.padded_in(),
            self.out_channels,
        );
        let label = format!("{}.weight", self.name);
        let weight = if packed {
            let words = pack_f16_weights(&laid);
            ctx.tensor_from(&label, &[words.len()], &words)
        } else {
            ctx.tensor_from(&label, &[laid.len()], &laid)
        };
        let scale = self.scale.as_ref().filter(|_| packed);
        let bias = match scale {
            Some(s) => Some([self.bias_or_zeros(), s.clone()].concat()),
            None => self.bias.clone(),
        };
        // Where the layouts allow (checked per call), the Winograd candidates' weights: the
        // laid-out ones times the kept scale (output channels run fastest), as
        // `folded_weight` makes them.
        let geometry = self.shape(0, (0, 0));
        let host = winograd_gemm_geometry(&geometry).then(|| match &self.scale {
            Some(scale) if packed => laid
                .iter()
                .enumerate()
                .map(|(k, &v)| (v as f64 * scale[k % self.out_channels] as f64) as f32)
                .collect(),
            _ => laid.clone(),
        });
        Conv2dGpu {
            name: self.name.clone(),
            geometry,
            weight,
            bias: bias.map(|b| ctx.tensor_from(&format!("{}.bias", self.name), &[b.len()], &b)),
            packed,
            scale: scale.is_some(),
            host,
        }
    }

    /// Upload for the 3x3 kernels (`ops::conv::conv3x3`): output channels padded to fours,
    /// laid out for an upsampled input (four sub-pixel 2x2 convs) or a plain one.
    pub fn upload_3x3(&self, ctx: &GpuContext, upsample: bool) -> Result<Conv3x3Gpu> {
        if self.kernel != 3 || self.stride != 1 || self.padding != 1 {
            return Err(Error::Config(format!(
                "{}: a {}x{} conv with stride {} and padding {} where a 3x3 is expected",
                self.name, self.kernel, self.kernel, self.stride, self.padding
            )));
        }
        let (weights, bias) = conv_weights_for_kernel(
            &self.folded_weight(),
            &self.bias_or_zeros(),
            self.in_channels,
            self.out_channels,
            upsample,
        );
        Ok(Conv3x3Gpu {
            name: self.name.clone(),
            in_channels: self.in_channels,
            out_channels: self.out_channels.next_multiple_of(4),
            upsample,
            weight: ctx.tensor_from(&format!("{}.weight", self.name), &[weights.len()], &weights),
            // The Winograd candidates transform the plain layout (ops::winograd).
            host: (!upsample).then_some(weights),
            bias: self
                .bias
                .is_some()
                .then(|| ctx.tensor_from(&format!("{}.bias", self.name), &[bias.len()], &bias)),
            enabled: ctx.tensor_from(&format!("{}.enabled", self.name), &[1], &[1.0f32]),
        })
    }
}

/// A conv on the GPU for the general kernels: its geometry (channels, kernel, stride, padding;
/// the batch and map size come with each call) and its weights in the kernels' layout.
pub struct Conv2dGpu {
    pub name: String,
    geometry: Conv2dShape,
    pub weight: Tensor,
    /// The bias, and the scale after it where `scale`.
    pub bias: Option<Tensor>,
    /// The weights are packed f16 pairs (`Conv2dFlags::packed`).
    pub packed: bool,
    /// The bias tensor holds the kept BatchNorm scale too (`Conv2dFlags::scale`).
    pub scale: bool,
    /// The weights the conv multiplies by (f32, the kept scale applied) in the kernels' layout,
    /// on the host for the Winograd candidates that transform them at build
    /// (`ops::conv2d::winograd_gemm_geometry`: 3x3, stride 1, at most 256 channels).
    host: Option<Vec<f32>>,
}

impl Conv2dGpu {
    /// `out` = conv of `x` ([images, C_in, hw], channel-blocked or not as the tensor says),
    /// the bias added where the layer has one, then `flags`' residual and ReLU.
    pub fn forward(
        &self,
        ctx: &GpuContext,
        (images, hw): (usize, (usize, usize)),
        x: &Tensor,
        out: &Tensor,
        flags: Conv2dFlags,
    ) -> Result<Step> {
        let flags = Conv2dFlags {
            packed: self.packed,
            scale: self.scale,
            ..flags
        };
        conv2d_host(
            ctx,
            &self.name,
            (self.shape(images, hw), flags),
            x,
            (&self.weight, self.bias.as_ref()),
            self.host.as_deref(),
            out,
        )
    }

    /// The conv over `images` maps of `(h, w)`.
    pub fn shape(&self, images: usize, (h, w): (usize, usize)) -> Conv2dShape {
        Conv2dShape {
            images,
            in_height: h,
            in_width: w,
            ..self.geometry
        }
    }

    /// The output size for inputs of `hw`.
    pub fn out_size(&self, hw: (usize, usize)) -> (usize, usize) {
        self.shape(1, hw).out_size()
    }
}

/// A 3x3 conv on the GPU for the 3x3 kernels (one weight set).
pub struct Conv3x3Gpu {
    pub name: String,
    pub in_channels: usize,
    /// Padded to a multiple of 4.
    pub out_channels: usize,
    pub upsample: bool,
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    /// The weights as `weight` holds them, kept on the host where the Winograd candidates can
    /// run the conv (not upsampled).
    host: Option<Vec<f32>>,
    /// The one weight set, always on.
    enabled: Tensor,
}

impl Conv3x3Gpu {
    /// `out` [C_out, size] = conv of `x` (of half `size` when the layer reads it upsampled),
    /// zero padding, the bias where the layer has one, then ReLU when asked.
    pub fn forward(
        &self,
        ctx: &GpuContext,
        (height, width): (usize, usize),
        x: &Tensor,
        out: &Tensor,
        relu: bool,
    ) -> Result<Step> {
        let shape = ConvShape {
            sets: 1,
            in_channels: self.in_channels,
            out_channels: self.out_channels,
            height,
            width,
        };
        let flags = ConvFlags {
            relu,
            upsample: self.upsample,
            ..ConvFlags::default()
        };
        conv3x3_host(
            ctx,
            &self.name,
            (shape, flags),
            x,
            (&self.weight, &self.enabled, self.bias.as_ref()),
            self.host.as_deref(),
            out,
        )
    }
}
