//! cobevmoe-infer: run CoBEVMoE on scene files.
//!
//! Exit status: 0 on success, 2 for bad input or usage (a malformed scene or weights file, a
//! missing path), 1 for an engine failure (no adapter, a GPU error, an output that cannot be
//! written). Outputs are written whole or not at all.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use clap::Parser;
use cobevmoe::model::swap_fusion::{swap_fusion_ref, SwapFusionWeights};
use cobevmoe::model::Weights;
use cobevmoe::output::{output_bytes, output_name, write_atomically};
use cobevmoe::picture::{diagnostics_png, segmentation_png};
use cobevmoe::{AdapterChoice, Engine, Error, Frame, GpuContext, RunOptions, Scene};

const DEFAULT_WEIGHTS: &str = "weights/cobevmoe-opv2v.safetensors";

#[derive(Parser)]
#[command(
    version,
    about = "CoBEVMoE collaborative BEV segmentation on the GPU (wgpu)",
    long_about = "Fuses the BEV feature maps of several agents (the scene file's `features`, placed by \
                  `poses` or `transforms`) into the ego's frame with SwapFusion, CoMoE's dynamic experts and the FusionModule, decodes \
                  vehicle, road and lane maps, and writes <scene>.out.safetensors per scene. \
                  See docs/scene-format.md for the input format.",
    after_help = "Exit status: 0 success, 2 bad input or usage, 1 engine failure."
)]
struct Args {
    /// Scene files (scene.bin, format version 1). Many scenes share one engine.
    scenes: Vec<PathBuf>,
    /// Weights file (safetensors with a `config` metadata entry) [default: the shipped model].
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Folder for the outputs (created when missing).
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// Also write <scene>.png: the segmentation around the ego, ground truth beside it when
    /// the scene has some; with --diagnostics also <scene>.experts.png.
    #[arg(long)]
    png: bool,
    /// Also write the warped agent maps, ROI masks, F_c and F_res into the output file.
    #[arg(long)]
    dump: bool,
    /// Run CoMoE expert by expert and write the experts, PCD and DEML.
    #[arg(long)]
    diagnostics: bool,
    /// Adapter: auto, software, gpu, or part of an adapter's name (or set COBEVMOE_ADAPTER).
    #[arg(long, default_value = "auto")]
    adapter: String,
    /// Print the adapter, its features and limits, and the model config, then exit.
    #[arg(long)]
    info: bool,
    /// Fuse one frame of seeded random maps and compare it with the CPU reference, then exit.
    #[arg(long)]
    check: bool,
}

/// A failure and the exit status it earns.
struct Failure {
    status: u8,
    message: String,
}

fn bad_input(e: Error) -> Failure {
    Failure {
        status: 2,
        message: e.to_string(),
    }
}

fn engine_failure(e: Error) -> Failure {
    let status = match e {
        Error::Scene(_) | Error::Input(_) => 2,
        _ => 1,
    };
    Failure {
        status,
        message: e.to_string(),
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(status) => ExitCode::from(status),
        Err(f) => {
            eprintln!("cobevmoe-infer: {}", f.message);
            ExitCode::from(f.status)
        }
    }
}

fn weights_path(args: &Args) -> PathBuf {
    if let Some(p) = &args.weights {
        return p.clone();
    }
    let here = PathBuf::from(DEFAULT_WEIGHTS);
    if here.exists() {
        return here;
    }
    // Run from elsewhere: the model shipped beside the sources this binary was built from.
    Path::new(env!("CARGO_MANIFEST_DIR")).join(DEFAULT_WEIGHTS)
}

fn run(args: &Args) -> Result<u8, Failure> {
    if args.scenes.is_empty() && !args.info && !args.check {
        return Err(Failure {
            status: 2,
            message: "no scene given (try --help)".into(),
        });
    }
    let path = weights_path(args);
    let weights = Weights::open(&path).map_err(bad_input)?;
    let ctx =
        Arc::new(GpuContext::new(AdapterChoice::parse(&args.adapter)).map_err(engine_failure)?);
    println!(
        "{}",
        if args.info {
            ctx.report()
        } else {
            format!("adapter: {}", ctx.adapter_description())
        }
    );
    let cfg = &weights.config;
    println!(
        "model: {} ({} slots, C={}, {}x{}, SwapFusion depth {}, window {}, {} heads)",
        path.display(),
        cfg.slots(),
        cfg.channels(),
        cfg.height(),
        cfg.width(),
        cfg.fax_fusion.depth,
        cfg.fax_fusion.window_size,
        cfg.heads()
    );
    if args.info {
        return Ok(0);
    }
    let t = Instant::now();
    let mut engine = Engine::new(ctx.clone(), &weights).map_err(bad_input)?;
    println!(
        "engine: built in {:.0} ms, {} dispatches per frame, CoMoE + FusionModule {}",
        ms(t),
        engine.dispatches_per_frame(),
        if engine.has_comoe() {
            "on"
        } else {
            "off (plain CoBEVT)"
        }
    );
    if args.check {
        return self_check(&mut engine, &weights);
    }
    std::fs::create_dir_all(&args.out).map_err(|e| Failure {
        status: 1,
        message: format!("{}: {e}", args.out.display()),
    })?;
    let options = RunOptions {
        dump: args.dump,
        diagnostics: args.diagnostics,
        probabilities: true,
    };
    let mut worst = 0u8;
    let total = args.scenes.len();
    for (i, scene_path) in args.scenes.iter().enumerate() {
        println!("[{}/{total}] {}", i + 1, scene_path.display());
        if let Err(f) = one_scene(&mut engine, args, options, scene_path) {
            eprintln!("cobevmoe-infer: {}: {}", scene_path.display(), f.message);
            worst = worst.max(f.status);
            if f.status == 1 {
                break; // the engine itself failed: later scenes would too
            }
        }
    }
    Ok(worst)
}

fn one_scene(
    engine: &mut Engine,
    args: &Args,
    options: RunOptions,
    path: &Path,
) -> Result<(), Failure> {
    let scene = Scene::open(path).map_err(bad_input)?;
    let t = Instant::now();
    let frame = engine.run(&scene, options).map_err(engine_failure)?;
    let wall = ms(t);
    report(&frame, &scene, wall);
    let cfg = engine.config();
    let out = args.out.join(output_name(path));
    // Everything is prepared in memory before the first byte is written.
    let bytes = output_bytes(&frame, cfg).map_err(engine_failure)?;
    let pictures = if args.png {
        let stem = output_name(path)
            .trim_end_matches(".out.safetensors")
            .to_string();
        let mut p = vec![(
            args.out.join(format!("{stem}.png")),
            segmentation_png(&frame, &scene).map_err(engine_failure)?,
        )];
        if frame.diagnostics.is_some() {
            p.push((
                args.out.join(format!("{stem}.experts.png")),
                diagnostics_png(&frame, cfg.height(), cfg.width()).map_err(engine_failure)?,
            ));
        }
        p
    } else {
        Vec::new()
    };
    write_atomically(&out, &bytes).map_err(engine_failure)?;
    println!("  wrote {}", out.display());
    for (p, data) in pictures {
        write_atomically(&p, &data).map_err(engine_failure)?;
        println!("  wrote {}", p.display());
    }
    Ok(())
}

fn report(frame: &Frame, scene: &Scene, wall: f64) {
    println!(
        "  agents: {} in the scene, slots hold {:?}",
        scene.agents(),
        frame.kept
    );
    for (i, why) in &frame.dropped {
        println!("  dropped agent {i}: {why}");
    }
    if let Some(g) = &frame.gate {
        let g: Vec<String> = g.iter().map(|a| format!("{a:.3}")).collect();
        println!("  gate: [{}]", g.join(", "));
    }
    if let Some(v) = &frame.se_weights {
        let v: Vec<String> = v.iter().map(|a| format!("{a:.3}")).collect();
        println!("  SE weights (slot maps, then F_res): [{}]", v.join(", "));
    }
    if frame.stage_ms.is_empty() {
        println!("  time: {wall:.1} ms (the adapter has no GPU timestamps)");
    } else {
        let stages: Vec<String> = frame
            .stage_ms
            .iter()
            .map(|(s, t)| format!("{s} {t:.1} ms"))
            .collect();
        println!("  time: {wall:.1} ms wall; GPU {}", stages.join(", "));
    }
    if let Some(iou) = &frame.iou {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        println!(
            "  IoU: vehicle {}, road {}, lane {}",
            f(iou.vehicle),
            f(iou.road),
            f(iou.lane)
        );
    }
    if let Some(d) = &frame.diagnostics {
        println!("  diagnostics: PCD {:.4}, DEML {:.4}", d.pcd, d.deml);
    }
}

/// Fuse seeded random maps (ego and two collaborators) and hold the GPU to the CPU reference.
fn self_check(engine: &mut Engine, weights: &Weights) -> Result<u8, Failure> {
    let cfg = engine.config().clone();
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
    let fused = engine.fuse(&features, &mask).map_err(engine_failure)?;
    println!("fusion frame: {:.1} ms", ms(t));
    let t = Instant::now();
    let fusion = SwapFusionWeights::load(weights, "fusion_net.").map_err(bad_input)?;
    let want = swap_fusion_ref(&cfg, &fusion, &features, &mask);
    println!("CPU reference: {:.1} ms", ms(t));
    let worst = fused
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!("F_c max |GPU - CPU| = {worst:.2e}");
    if worst > 1e-4 {
        return Err(Failure {
            status: 1,
            message: format!(
                "self-check failed: the GPU differs from the CPU reference by {worst}"
            ),
        });
    }
    println!("self-check passed");
    Ok(0)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
