//! Weights from a safetensors file: official tensor names, f32 or f16, every shape checked
//! against the config before anything reaches the GPU.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::config::ModelConfig;
use crate::error::{Error, Result};
pub use crate::tensor::{HostTensor, Matrix, TensorData};

/// The largest weights file read: 8 GiB (the full model in f16 is 48 MB).
pub const MAX_WEIGHTS_BYTES: u64 = 8 << 30;

/// A tensor a stage reads: its name, shape, and whether it is an optional index buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub index: bool,
}

/// What a weights file says it is: shown by `--info`, in every report and in every output.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelIdentity {
    /// The file's `name` metadata, else its file name (`None` for bytes with neither).
    pub name: Option<String>,
    /// FNV-1a 64 of the whole file, in hex: the same bytes, the same fingerprint.
    pub fingerprint: String,
    /// The file's `training` metadata (what it was trained on, for how long), when it has one:
    /// a file without it is not known to be trained.
    pub training: Option<String>,
}

impl std::fmt::Display for ModelIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (fingerprint {}; {})",
            self.name.as_deref().unwrap_or("unnamed"),
            self.fingerprint,
            match &self.training {
                Some(t) => format!("trained: {t}"),
                None => "no training metadata: not known to be trained".into(),
            }
        )
    }
}

pub struct Weights {
    pub config: ModelConfig,
    pub identity: ModelIdentity,
    tensors: HashMap<String, HostTensor>,
    /// Tensors of a dtype the engine cannot use, by name: an error only when one is asked for.
    unusable: Unusable,
    /// Set for a [`Weights::recorder`]: the lookups made.
    recording: Option<std::cell::RefCell<Vec<TensorSpec>>>,
}

/// Tensors of a type no layer reads, each with why.
type Unusable = HashMap<String, String>;

fn unreadable(e: safetensors::SafeTensorError) -> Error {
    Error::WeightsFormat(format!("not a readable safetensors file ({e})"))
}

impl Weights {
    /// Read a weights file (a regular file of at most [`MAX_WEIGHTS_BYTES`]).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let bytes =
            crate::tensor_file::read(path.as_ref(), MAX_WEIGHTS_BYTES, Error::WeightsFormat)?;
        let mut w = Self::from_bytes(&bytes)?;
        if w.identity.name.is_none() {
            w.identity.name = path
                .as_ref()
                .file_name()
                .map(|n| n.to_string_lossy().into_owned());
        }
        Ok(w)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        crate::tensor_file::check_layout(bytes).map_err(Error::WeightsFormat)?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(unreadable)?;
        let config_text = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("config"))
            .ok_or_else(|| Error::WeightsFormat("metadata has no 'config' entry".into()))?;
        let config = ModelConfig::from_json(config_text)?;
        let entry = |key: &str| meta.metadata().as_ref().and_then(|m| m.get(key)).cloned();
        // The fingerprint (a serial hash of ~100 MB, 0.1-0.2 s) beside the tensors' copies.
        std::thread::scope(|scope| {
            let fingerprint = scope.spawn(|| crate::tensor_file::fnv1a64(bytes));
            let tensors = Self::tensors(bytes);
            let fingerprint = fingerprint.join().expect("the fingerprint thread");
            let (tensors, unusable) = tensors?;
            Ok(Weights {
                config,
                identity: ModelIdentity {
                    name: entry("name"),
                    fingerprint: format!("{fingerprint:016x}"),
                    training: entry("training"),
                },
                tensors,
                unusable,
                recording: None,
            })
        })
    }

    /// Every tensor of a safetensors file, and those of a type no layer reads (with why).
    fn tensors(bytes: &[u8]) -> Result<(HashMap<String, HostTensor>, Unusable)> {
        let st = SafeTensors::deserialize(bytes).map_err(unreadable)?;
        let mut tensors = HashMap::new();
        let mut unusable = HashMap::new();
        for (name, view) in st.tensors() {
            let raw = view.data();
            let data = match view.dtype() {
                Dtype::F32 => TensorData::F32(bytemuck::pod_collect_to_vec(raw)),
                Dtype::F16 => TensorData::F16(bytemuck::pod_collect_to_vec(raw)),
                Dtype::I64 => TensorData::I64(bytemuck::pod_collect_to_vec(raw)),
                other => {
                    unusable.insert(
                        name,
                        format!("{other:?} (floats must be F32 or F16, indices I64)"),
                    );
                    continue;
                }
            };
            let shape = view.shape().to_vec();
            tensors.insert(name, HostTensor { shape, data });
        }
        Ok((tensors, unusable))
    }

    /// A source that holds no tensor and answers every lookup with zeros of the asked shape,
    /// recording the name and shape: a stage's loader run on it lists the tensors that stage
    /// needs (`recorded`), so the list can never drift from the loader.
    pub fn recorder(config: ModelConfig) -> Self {
        Weights {
            config,
            identity: ModelIdentity {
                name: Some("recorder".into()),
                fingerprint: String::new(),
                training: None,
            },
            tensors: HashMap::new(),
            unusable: HashMap::new(),
            recording: Some(std::cell::RefCell::new(Vec::new())),
        }
    }

    /// The tensors a recorder was asked for, in the order asked.
    pub fn recorded(&self) -> Vec<TensorSpec> {
        self.recording
            .as_ref()
            .map_or_else(Vec::new, |r| r.borrow().clone())
    }

    fn record(&self, name: &str, shape: &[usize], index: bool) -> Option<HostTensor> {
        let list = self.recording.as_ref()?;
        list.borrow_mut().push(TensorSpec {
            name: name.to_string(),
            shape: shape.to_vec(),
            index,
        });
        let n = shape.iter().product();
        Some(HostTensor {
            shape: shape.to_vec(),
            data: if index {
                TensorData::I64(vec![0; n])
            } else {
                TensorData::F32(vec![0.0; n])
            },
        })
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name) || self.unusable.contains_key(name)
    }

    /// Names present in the file, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .tensors
            .keys()
            .chain(self.unusable.keys())
            .cloned()
            .collect();
        names.sort();
        names
    }

    fn lookup(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, HostTensor>> {
        if let Some(zeros) = self.record(name, shape, false) {
            return Ok(Cow::Owned(zeros));
        }
        if let Some(dtype) = self.unusable.get(name) {
            return Err(Error::TensorDtype {
                name: name.to_string(),
                dtype: dtype.clone(),
            });
        }
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| Error::MissingTensor(name.to_string()))?;
        if t.shape != shape {
            return Err(Error::TensorShape {
                name: name.to_string(),
                expected: shape.to_vec(),
                actual: t.shape.clone(),
            });
        }
        Ok(Cow::Borrowed(t))
    }

    /// A floating-point tensor of exactly `shape`, in its file dtype, with every value finite.
    pub fn float(&self, name: &str, shape: &[usize]) -> Result<Cow<'_, TensorData>> {
        let t = self.lookup(name, shape)?;
        let finite = match &t.data {
            TensorData::F32(v) => v.iter().all(|x| x.is_finite()),
            TensorData::F16(v) => v.iter().all(|&b| half::f16::from_bits(b).is_finite()),
            TensorData::I64(_) => {
                return Err(Error::TensorDtype {
                    name: name.to_string(),
                    dtype: "I64".into(),
                })
            }
        };
        if !finite {
            return Err(Error::TensorValue {
                name: name.to_string(),
                reason: "holds NaN or infinite values".into(),
            });
        }
        Ok(match t {
            Cow::Borrowed(t) => Cow::Borrowed(&t.data),
            Cow::Owned(t) => Cow::Owned(t.data),
        })
    }

    /// A floating-point tensor widened to f32.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        Ok(self.float(name, shape)?.to_f32())
    }

    /// A BatchNorm's `running_var` `[n]`: finite and never negative (a variance below zero is a
    /// corrupt file; folded as if valid it would turn whole maps into one class).
    pub fn variances(&self, name: &str, n: usize) -> Result<Vec<f32>> {
        let v = self.f32(name, &[n])?;
        if let Some(i) = v.iter().position(|&x| x < 0.0) {
            return Err(Error::TensorValue {
                name: name.to_string(),
                reason: format!("channel {i} has the negative variance {}", v[i]),
            });
        }
        Ok(v)
    }

    /// A linear layer's (out, in) weight.
    pub fn matrix(&self, name: &str, out_dim: usize, in_dim: usize) -> Result<Matrix> {
        Ok(Matrix {
            out_dim,
            in_dim,
            data: self.float(name, &[out_dim, in_dim])?.into_owned(),
        })
    }

    /// An integer index buffer (int64 in PyTorch checkpoints), when the file has it.
    pub fn optional_index(&self, name: &str, shape: &[usize]) -> Result<Option<Vec<i64>>> {
        if self.record(name, shape, true).is_some() || !self.contains(name) {
            return Ok(None);
        }
        let t = self.lookup(name, shape)?;
        match &t.data {
            TensorData::I64(v) => Ok(Some(v.clone())),
            TensorData::F32(_) => Err(Error::TensorDtype {
                name: name.to_string(),
                dtype: "F32 (an index must be I64)".into(),
            }),
            TensorData::F16(_) => Err(Error::TensorDtype {
                name: name.to_string(),
                dtype: "F16 (an index must be I64)".into(),
            }),
        }
    }
}

/// A prefix-scoped view of the weights (as candle's `VarBuilder::pp`): a block's loader is
/// handed the view of its own module and asks for its tensors by their local names, so that
/// each name is spelled once, where the official module declares it.
#[derive(Clone)]
pub struct Vb<'a> {
    weights: &'a Weights,
    prefix: String,
}

impl Weights {
    /// The view of the whole file (no prefix).
    pub fn vb(&self) -> Vb<'_> {
        Vb {
            weights: self,
            prefix: String::new(),
        }
    }
}

impl<'a> Vb<'a> {
    /// The view of submodule `name` (`vb.pp("layers").pp(3)` reads `layers.3.*`).
    pub fn pp(&self, name: impl std::fmt::Display) -> Vb<'a> {
        Vb {
            weights: self.weights,
            prefix: self.name(&name.to_string()),
        }
    }

    /// The full name of tensor `leaf` of this module.
    pub fn name(&self, leaf: &str) -> String {
        if self.prefix.is_empty() {
            leaf.to_string()
        } else {
            format!("{}.{leaf}", self.prefix)
        }
    }

    /// This module's own name (its prefix): a GPU buffer label.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    pub fn config(&self) -> &'a ModelConfig {
        &self.weights.config
    }

    pub fn contains(&self, leaf: &str) -> bool {
        self.weights.contains(&self.name(leaf))
    }

    /// [`Weights::float`] of `leaf`.
    pub fn float(&self, leaf: &str, shape: &[usize]) -> Result<TensorData> {
        Ok(self.weights.float(&self.name(leaf), shape)?.into_owned())
    }

    /// [`Weights::f32`] of `leaf`.
    pub fn f32(&self, leaf: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.weights.f32(&self.name(leaf), shape)
    }

    /// [`Weights::variances`] of `leaf`.
    pub fn variances(&self, leaf: &str, n: usize) -> Result<Vec<f32>> {
        self.weights.variances(&self.name(leaf), n)
    }

    /// [`Weights::matrix`] of `leaf`.
    pub fn matrix(&self, leaf: &str, out_dim: usize, in_dim: usize) -> Result<Matrix> {
        self.weights.matrix(&self.name(leaf), out_dim, in_dim)
    }

    /// [`Weights::optional_index`] of `leaf`.
    pub fn optional_index(&self, leaf: &str, shape: &[usize]) -> Result<Option<Vec<i64>>> {
        self.weights.optional_index(&self.name(leaf), shape)
    }
}
