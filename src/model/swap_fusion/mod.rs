//! SwapFusion, CoBEVT's fusion encoder (docs/numerics.md section 4):
//! `depth` x [window attention, window FFN, grid attention, grid FFN], each `x = x + f(LN(x))`,
//! then the head `F_c = Linear(LN(mean over slots))`.
//!
//! `weights` loads the official tensors (and, run on a recorder, lists them), `reference` is the
//! CPU reference of the whole encoder, `gpu` builds the stage's dispatches. The GPU works on
//! token-major maps [L, H*W, C]; the interface is channel-first [L, C, H, W].

mod gpu;
mod reference;
mod weights;

pub use gpu::SwapFusionGpu;
pub use reference::swap_fusion_ref;
pub use weights::{
    attention_shape, tensor_specs, AttentionWeights, BlockWeights, FeedForwardWeights,
    SwapFusionWeights,
};
