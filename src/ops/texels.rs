//! Texel copies of flat arrays (`shaders/to_texels.wgsl`, `gpu/texels.rs`): what kernels that
//! fetch an operand through a texture read, written from the operand's buffer.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{Binding, Defines, GpuContext, ShaderSource, Step, Tensor, TexelFormat, Texels};

crate::kernel_params! {
    struct Params {
        len: u32,
        columns: u32,
        src_stride: u32,
        offset: u32,
    }
}

/// Which part of the array a copy writes: each row's `columns` elements from `offset`, of rows
/// `stride` elements long (the grid's rows: a per-frame number where the step's grid is
/// indirect, see [`window_grid`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub stride: usize,
    pub offset: usize,
    pub columns: usize,
}

/// The grid of a windowed copy over the first `rows` rows.
pub fn window_grid(window: &Window, rows: usize) -> [u32; 3] {
    [window.columns.div_ceil(64) as u32, rows as u32, 1]
}

/// A step writing `src` (all of it, [`TexelFormat::words`] 4-byte words a texel) into `dst`,
/// which holds exactly that many texels.
pub fn copy_to_texels(ctx: &GpuContext, label: &str, src: &Tensor, dst: &Texels) -> Result<Step> {
    let words = dst.format().words();
    let len = src.len() / words;
    if !src.len().is_multiple_of(words) || len != dst.len() {
        return Err(Error::Kernel(format!(
            "{label}: `{}` {:?} does not fill a {:?} texel copy of {} texels",
            src.name(),
            src.shape(),
            dst.format(),
            dst.len()
        )));
    }
    copy_step(ctx, label, src, dst, len, None)
}

/// A step writing `window` of every row of `src` into its texel copy `dst` (texel i of the
/// copy is still element i: the rows outside, and the columns outside the window, are not
/// written).
pub fn copy_window_to_texels(
    ctx: &GpuContext,
    label: &str,
    src: &Tensor,
    dst: &Texels,
    window: Window,
) -> Result<Step> {
    let words = dst.format().words();
    let len = src.len() / words;
    if len != dst.len()
        || window.stride == 0
        || !len.is_multiple_of(window.stride)
        || window.offset + window.columns > window.stride
        || window.columns == 0
    {
        return Err(Error::Kernel(format!(
            "{label}: {window:?} of `{}` {:?} in a copy of {} texels",
            src.name(),
            src.shape(),
            dst.len()
        )));
    }
    copy_step(ctx, label, src, dst, len, Some(window))
}

fn copy_step(
    ctx: &GpuContext,
    label: &str,
    src: &Tensor,
    dst: &Texels,
    len: usize,
    window: Option<Window>,
) -> Result<Step> {
    let w = window.unwrap_or(Window {
        stride: 0,
        offset: 0,
        columns: 0,
    });
    let params = Params {
        len: len as u32,
        columns: w.columns as u32,
        src_stride: w.stride as u32,
        offset: w.offset as u32,
    };
    let grid = match window {
        Some(w) => window_grid(&w, len / w.stride),
        None => super::grid_1d(len, 64),
    };
    Step::build_bound(
        ctx,
        format!("{label}: texel copy"),
        &ShaderSource::TO_TEXELS,
        &{
            let (element, format, texel) = dst.format().wgsl();
            Defines::new()
                .set("ELEMENT", element)
                .set("FORMAT", format)
                .set("TEXEL", texel)
        },
        &params,
        &[("src", Binding::Buffer(src.buffer())), ("dst", dst.into())],
        grid,
    )
}

/// `src`'s texel copy (made at build, one per buffer, format and length: every step that
/// reads the buffer so shares it) and a step that refreshes it, for the prelude of a step that
/// reads what the frame wrote there.
pub fn texels_of(
    ctx: &GpuContext,
    label: &str,
    src: &Tensor,
    format: TexelFormat,
) -> Result<(Arc<Texels>, Step)> {
    let (texels, _) = copy_of(ctx, src, format)?;
    let step = copy_to_texels(ctx, label, src, &texels)?;
    Ok((texels, step))
}

/// [`texels_of`] refreshing only `window` of each row.
pub fn window_texels_of(
    ctx: &GpuContext,
    label: &str,
    src: &Tensor,
    format: TexelFormat,
    window: Window,
) -> Result<(Arc<Texels>, Step)> {
    let (texels, _) = copy_of(ctx, src, format)?;
    let step = copy_window_to_texels(ctx, label, src, &texels, window)?;
    Ok((texels, step))
}

/// `src`'s texel copy of `format` (all of it), and whether it was made now.
fn copy_of(ctx: &GpuContext, src: &Tensor, format: TexelFormat) -> Result<(Arc<Texels>, bool)> {
    let len = src.len() / format.words();
    src.texel_copy(format, len, || {
        ctx.texels(&format!("texels of {}", src.name()), len, format)
    })
}

/// `src`'s texel copy for a static operand (a weight matrix), written once when it is made (the
/// copy submitted then, not waited for: later submissions, the frames', run after it).
pub fn static_texels(
    ctx: &GpuContext,
    label: &str,
    src: &Tensor,
    format: TexelFormat,
) -> Result<Arc<Texels>> {
    let (texels, made) = copy_of(ctx, src, format)?;
    // Built either way: a later start's build makes (and runs) the copy where this one found it
    // made by a tuner's trial, so the copy's pipeline counts among those a build runs.
    let copy = copy_to_texels(ctx, label, src, &texels)?;
    if made {
        let mut s = crate::gpu::Schedule::new();
        s.push(copy);
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        s.record(&mut encoder);
        ctx.submit(label, encoder)?;
    }
    Ok(texels)
}

/// CPU reference: texel `i` of the copy of `x`, its words.
pub fn texel_ref(x: &[f32], format: TexelFormat, i: usize) -> Vec<f32> {
    let w = format.words();
    x[w * i..w * (i + 1)].to_vec()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_texel_row_is_the_shaders() {
        let consts =
            crate::ops::conv::wgsl_u32_consts(include_str!("../../shaders/texels_common.wgsl"));
        assert_eq!(
            consts,
            [("TEXEL_ROW_SHIFT".to_string(), crate::gpu::TEXEL_ROW_SHIFT)]
        );
    }
}
