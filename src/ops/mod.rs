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
pub mod pillars;
pub mod segmentation;
pub mod texels;
pub mod transpose;
pub mod warp;
pub mod winograd;

/// A kernel family's flag bits, by the names its shared WGSL file gives them (each family's
/// table is held to those `const` lines by a unit test).
pub(crate) struct FlagTable(pub &'static [(&'static str, u32)]);

impl FlagTable {
    /// The value of flag `name`.
    pub(crate) fn get(&self, name: &str) -> u32 {
        self.0
            .iter()
            .find(|f| f.0 == name)
            .map(|f| f.1)
            .unwrap_or_else(|| panic!("{name} is not in the flag table"))
    }

    /// Flag `name`'s bit where `on`, else 0.
    pub(crate) fn bit(&self, on: bool, name: &str) -> u32 {
        if on {
            self.get(name)
        } else {
            0
        }
    }
}

/// A grid for `invocations` one-dimensional work items in workgroups of `size`, folded into a
/// second dimension when it would pass the 65535-per-dimension limit. Kernels rebuild the index
/// as `gid.x + gid.y * num_workgroups.x * size`.
pub(crate) fn grid_1d(invocations: usize, size: usize) -> [u32; 3] {
    let groups = invocations.div_ceil(size).max(1);
    let x = groups.min(65535);
    let y = groups.div_ceil(x);
    [x as u32, y as u32, 1]
}
