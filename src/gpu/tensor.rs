//! Typed GPU tensors: a storage buffer with the shape and layout of what it holds, so that an op
//! checks what it is handed when the schedule is built (a swapped or undersized binding is an
//! error naming both, at load) instead of trusting positional buffers.

use super::context::GpuContext;
use crate::error::{Error, Result};

/// How a map's values are ordered in memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Row-major over `shape` (channel-first maps [n, c, h, w], token-major rows [rows, c]).
    Dense,
    /// A map [n, c, h, w] stored as [n, c/4, h, w, 4]: four channels of a cell side by side, one
    /// vec4 per access (ResNet's maps; `ops::conv2d::to_blocked`).
    ChannelBlocked,
}

/// A storage buffer of 4-byte elements (f32, or u32 for index and count buffers) viewed as
/// `shape`. Cloning shares the buffer; [`Tensor::view`] reads a prefix of it as another shape.
#[derive(Clone, Debug)]
pub struct Tensor {
    buffer: wgpu::Buffer,
    shape: Vec<usize>,
    layout: Layout,
    /// Elements the buffer holds (at least the shape's).
    capacity: usize,
    /// The buffer's label: the tensor's name (wgpu's errors name it too).
    name: std::sync::Arc<str>,
    /// Texel copies of the buffer made so far (by format and length), shared by every step that
    /// reads the buffer through one (`ops::texels`) and by every clone and view of it.
    texels: TexelCopies,
}

/// A buffer's texel copies: (format, texels, the copy).
pub(crate) type TexelCopies = std::sync::Arc<
    std::sync::Mutex<
        Vec<(
            super::texels::TexelFormat,
            usize,
            std::sync::Arc<super::texels::Texels>,
        )>,
    >,
>;

impl Tensor {
    /// A tensor over an existing buffer of at least `shape`'s elements.
    pub fn over(name: &str, buffer: wgpu::Buffer, shape: &[usize]) -> Self {
        let capacity = (buffer.size() / 4) as usize;
        Tensor {
            buffer,
            shape: shape.to_vec(),
            layout: Layout::Dense,
            capacity,
            name: name.into(),
            texels: Default::default(),
        }
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The buffer's label: the tensor's name, as a wgpu error reports it.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The same buffer as `shape`, which may hold fewer elements than it (a scratch buffer
    /// sized for the largest of several uses); an error when it would need more.
    pub fn view(&self, shape: &[usize]) -> Result<Tensor> {
        let len: usize = shape.iter().product();
        // A buffer that could not be made (beyond the adapter's limits) is a one-word
        // placeholder, already reported as a capacity error: let the view through.
        if len > self.capacity && self.capacity > 1 {
            return Err(Error::Kernel(format!(
                "a view {shape:?} of {} {:?} needs {len} elements, the buffer holds {}",
                self.name, self.shape, self.capacity
            )));
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            shape: shape.to_vec(),
            layout: self.layout,
            capacity: self.capacity,
            name: self.name.clone(),
            texels: self.texels.clone(),
        })
    }

    /// This buffer's texel copy of `len` texels of `format`, made by `make` the first time any
    /// clone or view of it asks; whether it was made now.
    pub fn texel_copy(
        &self,
        format: super::texels::TexelFormat,
        len: usize,
        make: impl FnOnce() -> Result<super::texels::Texels>,
    ) -> Result<(std::sync::Arc<super::texels::Texels>, bool)> {
        let mut copies = self.texels.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, _, t)) = copies.iter().find(|(f, n, _)| *f == format && *n == len) {
            return Ok((t.clone(), false));
        }
        let t = std::sync::Arc::new(make()?);
        copies.push((format, len, t.clone()));
        Ok((t, true))
    }

    /// The same values marked channel-blocked (what a kernel writing that layout leaves).
    pub fn blocked(mut self) -> Tensor {
        self.layout = Layout::ChannelBlocked;
        self
    }

    /// The same buffer, marked dense.
    pub fn dense(mut self) -> Tensor {
        self.layout = Layout::Dense;
        self
    }

    /// An error unless this tensor has exactly `shape`: `op` and `role` name the binding.
    pub fn expect(&self, op: &str, role: &str, shape: &[usize]) -> Result<()> {
        if self.shape != shape {
            return Err(Error::Kernel(format!(
                "{op}: {role} `{}` is {:?}, the op needs {shape:?}",
                self.name, self.shape
            )));
        }
        Ok(())
    }

    /// An error unless this tensor holds exactly `len` elements (a map read as flat rows).
    pub fn expect_len(&self, op: &str, role: &str, len: usize) -> Result<()> {
        if self.len() != len {
            return Err(Error::Kernel(format!(
                "{op}: {role} `{}` is {:?} ({} elements), the op needs {len}",
                self.name,
                self.shape,
                self.len()
            )));
        }
        Ok(())
    }
}

impl GpuContext {
    /// A zeroed f32 tensor of `shape`, labelled `label` (the tensor's name in wgpu's errors).
    pub fn tensor(&self, label: &str, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        Tensor::over(label, self.storage(label, 4 * n as u64), shape)
    }

    /// Scratch of `shape` that one step writes and reads within its own dispatches and that
    /// holds nothing between them (Winograd's transformed tiles and their products): every
    /// request of a `kind` shares one buffer, the largest asked for so far (a larger request
    /// makes a new one; the steps built before keep theirs). Steps run one after another on
    /// the one queue, each dispatch ordered after the last by wgpu's barriers, so a step's
    /// scratch is never another's at the same time: ResNet's and FAX's 34 Winograd convs of the
    /// camera sample hold one pair of buffers instead of 34 (about 70 MB; at 512 x 512 cameras
    /// about 0.9 GB).
    pub fn scratch(&self, kind: &'static str, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        let mut pool = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(view) = pool.get(kind).and_then(|t| t.view(shape).ok()) {
            return view;
        }
        let t = self.tensor(kind, &[n.max(1)]);
        pool.insert(kind, t.clone());
        t.view(shape).unwrap_or(t)
    }

    /// A tensor of `shape` holding `data` (f32 or u32 values, exactly `shape`'s count).
    pub fn tensor_from<T: bytemuck::Pod>(
        &self,
        label: &str,
        shape: &[usize],
        data: &[T],
    ) -> Tensor {
        debug_assert_eq!(std::mem::size_of::<T>(), 4);
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor::over(label, self.storage_from(label, data), shape)
    }
}
