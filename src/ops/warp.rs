//! The STTF feature warp (`shaders/warp.wgsl`) and the ROI mask (`shaders/roi_mask.wgsl`).

use crate::error::Result;
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

crate::kernel_params! {
    struct WarpParams {
        slots: u32,
        channels: u32,
        height: u32,
        width: u32,
    }
}

crate::kernel_params! {
    struct RoiParams {
        slots: u32,
        height: u32,
        width: u32,
        _pad: u32,
    }
}

/// Where the warp kernels sample: destination (row, col) -> source (row, col) in the plain
/// [H, W] map, as `[[a, b, c], [d, e, f]]` applied to (row, col, 1).
pub type SamplingMap = [[f64; 3]; 2];

/// The per-slot sampling maps as the kernels read them: two vec4 per slot.
pub fn pack_maps(maps: &[SamplingMap]) -> Vec<[f32; 4]> {
    maps.iter()
        .flat_map(|m| {
            m.iter()
                .map(|row| [row[0] as f32, row[1] as f32, row[2] as f32, 0.0])
        })
        .collect()
}

/// `dst` [L, C, H, W] = `src` resampled through each slot's map (bilinear, zeros outside), and
/// the same values token-major in `tokens` [L, H, W, C]; slots from `used[0]` on (one u32,
/// written per frame) are zero. `channels` is a multiple of 4.
pub fn warp(
    ctx: &GpuContext,
    label: &str,
    (slots, channels, height, width): (usize, usize, usize, usize),
    (src, maps, used): (&Tensor, &Tensor, &Tensor),
    dst: &Tensor,
    tokens: &Tensor,
) -> Result<Step> {
    if !channels.is_multiple_of(4) {
        return Err(crate::error::Error::Kernel(format!(
            "{label}: {channels} channels, the warp needs a multiple of 4"
        )));
    }
    let all = slots * channels * height * width;
    src.expect_len(label, "src", all)?;
    maps.expect_len(label, "maps", slots * 8)?;
    used.expect(label, "used", &[1])?;
    dst.expect_len(label, "dst", all)?;
    tokens.expect_len(label, "tokens", all)?;
    let (src, maps, used, dst, tokens) = (
        src.buffer(),
        maps.buffer(),
        used.buffer(),
        dst.buffer(),
        tokens.buffer(),
    );
    let params = WarpParams {
        slots: slots as u32,
        channels: channels as u32,
        height: height as u32,
        width: width as u32,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::WARP,
        &Defines::new(),
        &params,
        &[
            ("src", src),
            ("maps", maps),
            ("dst", dst),
            ("tokens", tokens),
            ("used", used),
        ],
        super::grid_1d(slots * height * width, 64),
    )
}

/// `mask` [L, H, W] = `cav[l]` where slot l's nearest-warped map of ones covers the cell.
pub fn roi_mask(
    ctx: &GpuContext,
    label: &str,
    (slots, height, width): (usize, usize, usize),
    (maps, cav): (&Tensor, &Tensor),
    mask: &Tensor,
) -> Result<Step> {
    maps.expect_len(label, "maps", slots * 8)?;
    cav.expect(label, "cav", &[slots])?;
    mask.expect_len(label, "mask", slots * height * width)?;
    let (maps, cav, mask) = (maps.buffer(), cav.buffer(), mask.buffer());
    let params = RoiParams {
        slots: slots as u32,
        height: height as u32,
        width: width as u32,
        _pad: 0,
    };
    Step::build(
        ctx,
        label,
        &ShaderSource::ROI_MASK,
        &Defines::new(),
        &params,
        &[("maps", maps), ("cav", cav), ("mask", mask)],
        super::grid_1d(slots * height * width, 64),
    )
}

fn source(m: &SamplingMap, row: usize, col: usize) -> (f64, f64) {
    let (r, c) = (row as f64, col as f64);
    (
        m[0][0] * r + m[0][1] * c + m[0][2],
        m[1][0] * r + m[1][1] * c + m[1][2],
    )
}

/// CPU reference of the warp, in f64 coordinates.
pub fn warp_ref(
    src: &[f32],
    maps: &[SamplingMap],
    channels: usize,
    height: usize,
    width: usize,
) -> Vec<f32> {
    let area = height * width;
    let mut dst = vec![0.0f32; src.len()];
    for (l, m) in maps.iter().enumerate() {
        for row in 0..height {
            for col in 0..width {
                let (sr, sc) = source(m, row, col);
                let (r0, c0) = (sr.floor(), sc.floor());
                let (fr, fc) = (sr - r0, sc - c0);
                for c in 0..channels {
                    let plane = &src[(l * channels + c) * area..][..area];
                    let mut v = 0.0f64;
                    for (dr, wr) in [(0.0, 1.0 - fr), (1.0, fr)] {
                        for (dc, wc) in [(0.0, 1.0 - fc), (1.0, fc)] {
                            let (rr, cc) = (r0 + dr, c0 + dc);
                            if rr >= 0.0
                                && rr <= (height - 1) as f64
                                && cc >= 0.0
                                && cc <= (width - 1) as f64
                            {
                                v += wr * wc * plane[rr as usize * width + cc as usize] as f64;
                            }
                        }
                    }
                    dst[(l * channels + c) * area + row * width + col] = v as f32;
                }
            }
        }
    }
    dst
}

/// CPU reference of the ROI mask (round half to even, as the kernel and grid_sample).
pub fn roi_mask_ref(maps: &[SamplingMap], cav: &[f32], height: usize, width: usize) -> Vec<f32> {
    let mut mask = vec![0.0f32; maps.len() * height * width];
    for (l, m) in maps.iter().enumerate() {
        for row in 0..height {
            for col in 0..width {
                let (sr, sc) = source(m, row, col);
                let (sr, sc) = (sr.round_ties_even(), sc.round_ties_even());
                let inside =
                    sr >= 0.0 && sr <= (height - 1) as f64 && sc >= 0.0 && sc <= (width - 1) as f64;
                mask[(l * height + row) * width + col] = if inside { cav[l] } else { 0.0 };
            }
        }
    }
    mask
}
