//! Host tensors: values as a file stores them (f32, f16 bits, i64) and linear-layer matrices.
//! A leaf module: the kernels' wrappers (`ops`) and the model's loaders (`model`) both use it.

/// The largest feature magnitude a scene or a message may hold. Real BEV features are O(1-100);
/// this bound keeps every sum of squares and product in a frame far inside f32 (3e38 would
/// overflow the LayerNorm's variance and turn the fused map into NaN).
pub const MAX_FEATURE: f32 = 1.0e6;

#[derive(Clone, Debug)]
pub enum TensorData {
    F32(Vec<f32>),
    /// f16 bit patterns, kept as stored so they can go to the GPU unchanged.
    F16(Vec<u16>),
    I64(Vec<i64>),
}

#[derive(Clone, Debug)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: TensorData,
}

/// A (out, in) linear weight as PyTorch stores it, in its file dtype.
#[derive(Clone, Debug)]
pub struct Matrix {
    pub out_dim: usize,
    pub in_dim: usize,
    pub data: TensorData,
}

impl TensorData {
    /// The values widened to f32 (exact for f16).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            TensorData::F32(v) => v.clone(),
            TensorData::F16(v) => {
                // The slice conversion (F16C, 8 at a time): per value, loading the default
                // model's camera encoder took a quarter of a second more.
                use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
                let mut out = vec![0.0; v.len()];
                v.reinterpret_cast::<half::f16>()
                    .convert_to_f32_slice(&mut out);
                out
            }
            TensorData::I64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }
}

impl Matrix {
    /// The values widened to f32 (exact for f16): what the CPU reference computes with.
    pub fn to_f32(&self) -> Vec<f32> {
        self.data.to_f32()
    }

    /// Output rows `range` of this layer: a linear layer of its own (q or k, v of to_qkv).
    pub fn rows(&self, range: std::ops::Range<usize>) -> Matrix {
        let span = range.start * self.in_dim..range.end * self.in_dim;
        let data = match &self.data {
            TensorData::F32(v) => TensorData::F32(v[span].to_vec()),
            TensorData::F16(v) => TensorData::F16(v[span].to_vec()),
            TensorData::I64(v) => TensorData::I64(v[span].to_vec()),
        };
        Matrix {
            out_dim: range.len(),
            in_dim: self.in_dim,
            data,
        }
    }
}
