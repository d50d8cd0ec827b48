//! Kernel candidates, and the one place a kernel is chosen.
//!
//! Every op lists the kernels that can compute a given problem on a context (its
//! `candidates` function: which shader, compiled for which subgroup size, and how the op's
//! weights are stored for it), portable one last; [`choose`] picks among them. Today's rule is
//! the context's profile: on `software-subgroup` the first subgroup kernel, elsewhere the
//! portable one. A measured choice (the kernel-selection issue) replaces this function's
//! rule; no op decides for itself, and weights are stored as the chosen kernel reads them.

use crate::gpu::{GpuContext, Profile};

/// How a kernel reads the op's weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightStorage {
    /// The file's dtype: f16 kept where the adapter has SHADER_F16, else widened to f32.
    AsStored,
    /// Widened to f32 at load (exact): the software-subgroup GEMM multiplies f32 faster.
    F32,
    /// f16 halves packed in pairs into u32 words (read with unpack2x16float, no SHADER_F16).
    PackedF16,
}

/// One kernel that can compute an op's problem on a context.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Candidate {
    /// The shader's name (`ShaderSource::name`), as `Step::kernel` records it.
    pub kernel: &'static str,
    /// The subgroup size the kernel is compiled for; `None` for a portable kernel.
    pub subgroup: Option<u32>,
    pub weights: WeightStorage,
}

impl Candidate {
    /// A kernel that needs nothing but WGSL compute.
    pub const fn portable(kernel: &'static str) -> Self {
        Candidate {
            kernel,
            subgroup: None,
            weights: WeightStorage::AsStored,
        }
    }

    /// A kernel compiled for subgroups of `size`.
    pub const fn subgroup(kernel: &'static str, size: u32) -> Self {
        Candidate {
            kernel,
            subgroup: Some(size),
            weights: WeightStorage::AsStored,
        }
    }

    pub const fn with_weights(self, weights: WeightStorage) -> Self {
        Candidate { weights, ..self }
    }
}

/// The subgroup size subgroup candidates are compiled for on `ctx`, where they can run.
pub fn subgroup_size(ctx: &GpuContext) -> Option<u32> {
    ctx.fixed_subgroup_size()
}

/// The kernel an op runs, among its candidates (which always end with a portable one).
/// Today's rule: the profile's family, in the op's order of preference.
pub fn choose(ctx: &GpuContext, candidates: &[Candidate]) -> Candidate {
    let subgroups = matches!(ctx.profile(), Profile::SoftwareSubgroup { .. });
    candidates
        .iter()
        .find(|c| c.subgroup.is_some() == subgroups)
        .or_else(|| candidates.iter().find(|c| c.subgroup.is_none()))
        .copied()
        .expect("every op lists a portable kernel")
}
