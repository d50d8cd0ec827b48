//! The same kernel cases as `tests/kernels.rs`, on a context with SHADER_F16 and subgroups
//! switched off: the fallback paths an adapter without them takes (f16 weights widened to f32,
//! kernels without subgroup operations) must pass the very same tests.

mod common;

kernel_tests!(common::fallback_ctx);
