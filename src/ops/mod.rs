//! One module per kernel family: the Rust wrapper that binds and sizes a WGSL kernel, and next
//! to it the plain CPU reference that tests hold it to.

pub mod agent_mean;
pub mod attention;
pub mod comoe;
pub mod conv;
pub mod conv2d;
pub mod cross_attention;
pub mod fax;
pub mod gemm;
pub mod image;
pub mod kernels;
pub mod layer_norm;
pub mod segmentation;
pub mod transpose;
pub mod warp;

/// A grid for `invocations` one-dimensional work items in workgroups of `size`, folded into a
/// second dimension when it would pass the 65535-per-dimension limit. Kernels rebuild the index
/// as `gid.x + gid.y * num_workgroups.x * size`.
pub(crate) fn grid_1d(invocations: usize, size: usize) -> [u32; 3] {
    let groups = invocations.div_ceil(size).max(1);
    let x = groups.min(65535);
    let y = groups.div_ceil(x);
    [x as u32, y as u32, 1]
}
