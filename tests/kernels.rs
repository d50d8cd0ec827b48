//! Every kernel against its CPU reference on random inputs (small shapes, odd sizes to reach the
//! ragged edges), on the adapter's default features: lavapipe in CI.

mod common;

kernel_tests!(common::ctx);
