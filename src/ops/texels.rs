//! Texel copies of flat arrays (`shaders/to_texels.wgsl`, `gpu/texels.rs`): what kernels that
//! fetch an operand through a texture read, written from the operand's buffer.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{Binding, Defines, GpuContext, ShaderSource, Step, Tensor, TexelFormat, Texels};

crate::kernel_params! {
    struct Params {
        len: u32,
        _pad: [u32; 3],
    }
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
    let params = Params {
        len: len as u32,
        _pad: [0; 3],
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
        super::grid_1d(len, 64),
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
