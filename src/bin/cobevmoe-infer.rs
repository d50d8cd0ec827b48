//! cobevmoe-infer: the command-line face of the engine.
//!
//! Exit status: 0 on success, 2 for bad input or usage, 1 for an engine failure.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use clap::Parser;
use cobevmoe::model::swap_fusion::{swap_fusion_ref, SwapFusionWeights};
use cobevmoe::model::Weights;
use cobevmoe::{AdapterChoice, Engine, Error, GpuContext};

const DEFAULT_WEIGHTS: &str = "weights/cobevmoe-opv2v.safetensors";

#[derive(Parser)]
#[command(
    version,
    about = "CoBEVMoE collaborative BEV perception on the GPU (wgpu)"
)]
struct Args {
    /// Weights file (safetensors with a `config` metadata entry).
    #[arg(long, default_value = DEFAULT_WEIGHTS)]
    weights: PathBuf,
    /// Adapter: auto, software, gpu, or part of an adapter's name (also COBEVMOE_ADAPTER).
    #[arg(long, default_value = "auto")]
    adapter: String,
    /// Print the adapter, its features and limits, and the model config, then exit.
    #[arg(long)]
    info: bool,
    /// Run one frame of seeded random agent maps through the fusion encoder and compare it
    /// with the CPU reference (an installation check).
    #[arg(long)]
    check: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cobevmoe-infer: {e}");
            let input_fault = matches!(
                e,
                Error::Input(_)
                    | Error::Io { .. }
                    | Error::WeightsFormat(_)
                    | Error::MissingTensor(_)
                    | Error::TensorShape { .. }
                    | Error::TensorDtype { .. }
                    | Error::TensorValue { .. }
                    | Error::Config(_)
            );
            ExitCode::from(if input_fault { 2 } else { 1 })
        }
    }
}

fn run(args: &Args) -> cobevmoe::Result<()> {
    let ctx = Arc::new(GpuContext::new(AdapterChoice::parse(&args.adapter))?);
    println!("{}", ctx.report());
    let weights = Weights::open(&args.weights)?;
    let cfg = &weights.config;
    println!(
        "model: {} ({} slots, C={}, {}x{}, SwapFusion depth {}, window {}, {} heads)",
        args.weights.display(),
        cfg.slots(),
        cfg.channels(),
        cfg.height(),
        cfg.width(),
        cfg.fax_fusion.depth,
        cfg.fax_fusion.window_size,
        cfg.heads()
    );
    if args.info && !args.check {
        return Ok(());
    }
    let t = Instant::now();
    let mut engine = Engine::new(ctx.clone(), &weights)?;
    println!(
        "engine built in {:.1} ms ({} dispatches per frame)",
        ms(t),
        engine.dispatches_per_frame()
    );

    // Seeded features for every slot, ego and two collaborators real, the rest padding.
    let (l, c, hw) = (cfg.slots(), cfg.channels(), cfg.height() * cfg.width());
    let real = 3.min(l);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let mut features: Vec<f32> = (0..l * c * hw).map(|_| next()).collect();
    features[real * c * hw..].fill(0.0);
    let mut mask = vec![0.0f32; l * hw];
    mask[..real * hw].fill(1.0);

    let t = Instant::now();
    let fused = engine.fuse(&features, &mask)?;
    println!("first frame (pipelines compiled): {:.1} ms", ms(t));
    let t = Instant::now();
    let fused_again = engine.fuse(&features, &mask)?;
    println!("warm frame: {:.1} ms", ms(t));
    let t = Instant::now();
    let want = swap_fusion_ref(
        cfg,
        &SwapFusionWeights::load(&weights, "fusion_net.")?,
        &features,
        &mask,
    );
    println!("CPU reference: {:.1} ms", ms(t));
    let worst = fused
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!(
        "F_c max |GPU - CPU| = {worst:.2e}; repeat frame identical: {}",
        fused == fused_again
    );
    if worst > 1e-4 {
        return Err(Error::Gpu {
            what: "self-check".into(),
            reason: format!("the GPU result differs from the CPU reference by {worst}"),
        });
    }
    Ok(())
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
