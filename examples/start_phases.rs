//! Where a warm start goes before the first frame: reading the weights file, the GPU context,
//! the host-side weight checks, and the engine build (with the time spent creating pipelines).
//!
//! `cargo run --release --example start_phases [-- weights/cobevmoe-world.safetensors]`
//! (the command line's `engine: built in` covers the last two; it loads the weights once.)

use std::sync::Arc;
use std::time::Instant;

use cobevmoe::gpu::{AdapterChoice, GpuContext};
use cobevmoe::model::{ModelWeights, Weights};
use cobevmoe::Engine;

fn main() -> anyhow::Result<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "weights/cobevmoe-world.safetensors".into());
    let t = Instant::now();
    let weights = Weights::open(&path)?;
    println!("weights file read and parsed: {:.0?}", t.elapsed());
    let t = Instant::now();
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto)?);
    println!(
        "GPU context: {:.0?} ({})",
        t.elapsed(),
        ctx.adapter_description()
    );
    let t = Instant::now();
    ModelWeights::load(&weights)?;
    println!(
        "every tensor checked and converted on the host: {:.0?}",
        t.elapsed()
    );
    let t = Instant::now();
    let engine = Engine::new(ctx.clone(), &weights)?;
    println!(
        "engine built (the checks again, uploads, pipelines): {:.0?}, of which creating {} pipelines {:.0?}; {} dispatches a frame",
        t.elapsed(),
        ctx.pipeline_count(),
        ctx.compile_time(),
        engine.dispatches_per_frame()
    );
    Ok(())
}
