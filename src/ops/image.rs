//! Camera images to the encoder's input (`shaders/image_prep.wgsl`): u8 RGB to normalised f32
//! planes, resized bilinearly when the image is not at the model's size.

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

/// ImageNet's per-channel mean and standard deviation, as the official loader normalises.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

crate::kernel_params! {
    struct Params {
        images: u32,
        src_height: u32,
        src_width: u32,
        height: u32,
        width: u32,
        mean_r: f32,
        mean_g: f32,
        mean_b: f32,
        inv_std_r: f32,
        inv_std_g: f32,
        inv_std_b: f32,
        _pad0: u32,
    }
}

/// `out` [images, 4, height, width] from `src` [images, src_h, src_w, 3] u8 (packed into u32
/// words, the byte count padded to a multiple of 4); with `blocked` channel-blocked
/// [images, 1, height, width, 4] (`ops::conv2d::to_blocked`).
/// Channel-blocked exactly when `out` is.
pub fn image_prep(
    ctx: &GpuContext,
    label: &str,
    (images, (src_h, src_w)): (usize, (usize, usize)),
    (height, width): (usize, usize),
    src: &Tensor,
    out: &Tensor,
) -> Result<Step> {
    let blocked = out.layout() == crate::gpu::Layout::ChannelBlocked;
    src.expect_len(label, "src", (images * src_h * src_w * 3).div_ceil(4))?;
    out.expect_len(label, "out", images * 4 * height * width)?;
    let (src, out) = (src.buffer(), out.buffer());
    let params = Params {
        images: images as u32,
        src_height: src_h as u32,
        src_width: src_w as u32,
        height: height as u32,
        width: width as u32,
        mean_r: IMAGENET_MEAN[0],
        mean_g: IMAGENET_MEAN[1],
        mean_b: IMAGENET_MEAN[2],
        inv_std_r: 1.0 / IMAGENET_STD[0],
        inv_std_g: 1.0 / IMAGENET_STD[1],
        inv_std_b: 1.0 / IMAGENET_STD[2],
        _pad0: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::IMAGE_PREP,
        &Defines::new().set("BLOCKED", blocked),
        &params,
        &[("src", src), ("out", out)],
        super::grid_1d(images * height * width, 64),
    )
}

/// CPU reference of [`image_prep`] on unpacked bytes, in f64.
pub fn image_prep_ref(
    src: &[u8],
    images: usize,
    (src_h, src_w): (usize, usize),
    (height, width): (usize, usize),
) -> Vec<f32> {
    let taps = |o: usize, n_in: usize, n_out: usize| {
        let s = ((o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0);
        let i0 = (s as usize).min(n_in - 1);
        (i0, (i0 + 1).min(n_in - 1), s - i0 as f64)
    };
    let area = height * width;
    let mut out = vec![0.0f32; images * 4 * area];
    for n in 0..images {
        for y in 0..height {
            let (y0, y1, ly) = taps(y, src_h, height);
            for x in 0..width {
                let (x0, x1, lx) = taps(x, src_w, width);
                for c in 0..3 {
                    let at =
                        |yy: usize, xx: usize| src[((n * src_h + yy) * src_w + xx) * 3 + c] as f64;
                    let top = at(y0, x0) + (at(y0, x1) - at(y0, x0)) * lx;
                    let bottom = at(y1, x0) + (at(y1, x1) - at(y1, x0)) * lx;
                    let v = (top + (bottom - top) * ly) / 255.0;
                    out[(n * 4 + c) * area + y * width + x] =
                        ((v - IMAGENET_MEAN[c] as f64) / IMAGENET_STD[c] as f64) as f32;
                }
            }
        }
    }
    out
}

/// Bytes packed four to a u32 word (little-endian, the last word zero-padded), as the kernel
/// reads them.
pub fn pack_bytes(bytes: &[u8]) -> Vec<u32> {
    bytes
        .chunks(4)
        .map(|c| {
            let mut w = [0u8; 4];
            w[..c.len()].copy_from_slice(c);
            u32::from_le_bytes(w)
        })
        .collect()
}
