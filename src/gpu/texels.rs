//! Texel copies of flat arrays, for kernels that read an operand through texture fetches.
//!
//! On lavapipe (Mesa 24.1 on) a storage-buffer load at a lane-varying address is compiled into
//! a branch per lane and per component, each with its bounds check (about 70 ms of LLVM's time
//! per vec4 load site in our kernels: BENCHMARKS.md), while a texture fetch is one call into a
//! fetch function Mesa compiles once per format and gathers all lanes at once. A kernel whose
//! load sites dominate its compile can read its read-only operands from a texel copy instead:
//! a 2-D texture [`TEXEL_ROW`] texels wide, element `i` at `(i % TEXEL_ROW, i / TEXEL_ROW)`
//! (`shaders/texels_common.wgsl`), written from the buffer by `ops::texels::copy_to_texels`.
//! On a GPU it is one more candidate the tuner measures.

use super::context::GpuContext;
use crate::error::{Error, Result};

/// log2 of a texel copy's width; `TEXEL_ROW_SHIFT` of `shaders/texels_common.wgsl`.
pub const TEXEL_ROW_SHIFT: u32 = 12;
/// A texel copy's width in texels: 4096, within every adapter's 2-D limit (8192 at least).
pub const TEXEL_ROW: usize = 1 << TEXEL_ROW_SHIFT;

/// What one texel holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TexelFormat {
    /// Four f32s (`rgba32float`): a vec4 array's element.
    Vec4,
    /// One f32 (`r32float`), read as the fetch's `.x`.
    Scalar,
    /// Four u32s (`rgba32uint`): a `vec4<u32>` array's element (f16 pairs).
    Vec4U32,
    /// Two u32s (`rg32uint`): a `vec2<u32>` array's element (four f16s), read as the fetch's `.xy`.
    Vec2U32,
}

impl TexelFormat {
    pub fn wgpu(self) -> wgpu::TextureFormat {
        match self {
            TexelFormat::Vec4 => wgpu::TextureFormat::Rgba32Float,
            TexelFormat::Scalar => wgpu::TextureFormat::R32Float,
            TexelFormat::Vec4U32 => wgpu::TextureFormat::Rgba32Uint,
            TexelFormat::Vec2U32 => wgpu::TextureFormat::Rg32Uint,
        }
    }

    /// 4-byte words a texel holds.
    pub fn words(self) -> usize {
        match self {
            TexelFormat::Scalar => 1,
            TexelFormat::Vec2U32 => 2,
            TexelFormat::Vec4 | TexelFormat::Vec4U32 => 4,
        }
    }

    /// The copy kernel's defines: the array's element type, the storage texture's format, and
    /// the element `v` as the vec4 `textureStore` takes.
    pub fn wgsl(self) -> (&'static str, &'static str, &'static str) {
        match self {
            TexelFormat::Vec4 => ("vec4<f32>", "rgba32float", "v"),
            TexelFormat::Scalar => ("f32", "r32float", "vec4<f32>(v, 0.0, 0.0, 0.0)"),
            TexelFormat::Vec4U32 => ("vec4<u32>", "rgba32uint", "v"),
            TexelFormat::Vec2U32 => ("vec2<u32>", "rg32uint", "vec4<u32>(v, 0u, 0u)"),
        }
    }
}

/// A texel copy of `len` elements, bound as a sampled texture by the kernels that read it and as
/// a storage texture by the copy that writes it.
#[derive(Debug)]
pub struct Texels {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    format: TexelFormat,
    len: usize,
}

impl Texels {
    pub fn view(&self) -> &wgpu::TextureView {
        &self.view
    }

    pub fn format(&self) -> TexelFormat {
        self.format
    }

    /// Elements (texels) it holds.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl GpuContext {
    /// Whether a texel copy of `len` elements fits the adapter's 2-D texture limit.
    pub fn texels_fit(&self, len: usize) -> bool {
        len.div_ceil(TEXEL_ROW).max(1) <= self.limits.max_texture_dimension_2d as usize
            && TEXEL_ROW <= self.limits.max_texture_dimension_2d as usize
    }

    /// What `texels` holds, word by word (u32 texels' bits as f32s): for tests.
    pub fn read_texels(&self, texels: &Texels) -> Result<Vec<f32>> {
        let per = texels.format.words();
        let size = texels.texture.size();
        let bytes = (size.width * size.height) as u64 * 4 * per as u64;
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("texels read back"),
            size: bytes,
            usage: wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let mut encoder = self.device.create_command_encoder(&Default::default());
        encoder.copy_texture_to_buffer(
            texels.texture.as_image_copy(),
            wgpu::TexelCopyBufferInfo {
                buffer: &buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(size.width * 4 * per as u32),
                    rows_per_image: Some(size.height),
                },
            },
            size,
        );
        self.submit_and_wait("texels read back", encoder)?;
        let mut all = self.read_f32(&buffer, (bytes / 4) as usize)?;
        all.truncate(texels.len * per);
        Ok(all)
    }

    /// An uninitialised texel copy of `len` elements (made at build, written each frame or once).
    pub fn texels(&self, label: &str, len: usize, format: TexelFormat) -> Result<Texels> {
        if !self.texels_fit(len) {
            return Err(Error::Kernel(format!(
                "{label}: a texel copy of {len} elements needs {} rows of {TEXEL_ROW}, the adapter allows {}",
                len.div_ceil(TEXEL_ROW),
                self.limits.max_texture_dimension_2d
            )));
        }
        let texture = self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d {
                width: TEXEL_ROW as u32,
                height: len.div_ceil(TEXEL_ROW).max(1) as u32,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: format.wgpu(),
            usage: wgpu::TextureUsages::TEXTURE_BINDING
                | wgpu::TextureUsages::STORAGE_BINDING
                | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        Ok(Texels {
            view: texture.create_view(&Default::default()),
            texture,
            format,
            len,
        })
    }
}
