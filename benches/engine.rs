//! `cargo bench --bench engine [-- --json PATH] [--quick] [--frames] [--profile] [--only WORD]`: per-kernel GFLOP/s and GB/s, per-stage
//! GPU times, end-to-end frames for 1, 3 and 5 agents, cold start, and memory.
//! `-- --camera-profile`: the README's main job (trained model, 3 cars' cameras) per stage, with
//! GFLOP/s against the adapter's peak (`--profile` prints the same for a 3-agent features frame).
//! `-- --gemm-candidates` / `-- --conv-candidates`: each kernel candidate forced, interleaved.
//! `-- --lidar`: a LiDAR frame of the shipped LiDAR model, per stage, with its GFLOP.
//! `-- --conv-candidates`: every conv2d candidate forced in turn at the camera encoder's 3x3
//! stride-1 shapes (the implicit GEMM against Winograd's F(2x2, 3x3)), interleaved rounds, then exit.
//! `-- --stream [--stream-frames N] [--rounds R]`: N frames (100) at 1 and 3 agents through the
//! sequential `Engine::run` loop and through `Engine::stream`, R (2) alternating rounds:
//! sustained frames per second and latency per frame (submit to result), then exit.
//! `-- --cold`: the first frame's dispatches one by one, compilation included (run it with an
//! empty `MESA_SHADER_CACHE_DIR`), then exit.
//! `tools/bench_torch.py --engine PATH` puts the PyTorch numbers beside these.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use cobevmoe::gpu::{Schedule, Step};
use cobevmoe::model::{swap_fusion::attention_shape, Weights};
use cobevmoe::ops::attention::{attention, Partition};
use cobevmoe::ops::conv::{conv3x3, ConvFlags, ConvShape, PaddingMode};
use cobevmoe::ops::gemm::{gemm, Epilogue, GemmWeight};
use cobevmoe::ops::warp::warp;
use cobevmoe::{AdapterChoice, Engine, GpuContext, Placement, RunOptions, Scene};

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Seconds per dispatch of `make()` repeated `reps` times in one submission: the fastest of
/// `rounds` submissions (on a shared machine the other tenants only ever add time, so the
/// fastest round is the steadiest figure for what a kernel can do; frames use medians).
fn time_kernel(ctx: &GpuContext, reps: usize, rounds: usize, make: &dyn Fn() -> Step) -> f64 {
    let mut s = Schedule::new();
    for _ in 0..reps {
        s.push(make());
    }
    s.run(ctx).unwrap(); // compile and warm
    let mut times: Vec<f64> = (0..rounds)
        .map(|_| {
            let t = Instant::now();
            s.run(ctx).unwrap();
            t.elapsed().as_secs_f64() / reps as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[0]
}

struct Row {
    name: String,
    seconds: f64,
    flops: f64,
    bytes: f64,
}

fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0)
        / 1024.0
}

fn with_agents(base: &Scene, agents: usize) -> Scene {
    let n = base.agents();
    let per = base.features.len() / n;
    let Placement::Poses(poses) = &base.placement else {
        panic!("the sample has poses")
    };
    let mut f = Vec::with_capacity(agents * per);
    let mut p = Vec::new();
    for i in 0..agents {
        f.extend_from_slice(&base.features[(i % n) * per..(i % n + 1) * per]);
        let mut pose = poses[i % n];
        if i >= n {
            pose[0] += 4.0 * i as f64; // copies a few metres on, within range
        }
        p.push(pose);
    }
    let [_, c, h, w] = base.shape;
    Scene::new(f, [agents, c, h, w], Placement::Poses(p)).unwrap()
}

/// Median and 90th percentile of `v` (sorted here).
fn median_p90(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9))
}

/// `--stream`: `frames` frames of the sample at 1 and 3 agents, one at a time (`run`) and as
/// a stream (frame t+1 submitted before frame t is read back), in `rounds` rounds that
/// alternate which goes first, so that both meet the same noise. Latency is submit to
/// result: for the stream, from the push of a frame to the push (or `finish`) that returns it.
fn stream_frames(engine: &mut Engine, base: &Scene, frames: usize, rounds: usize) {
    println!(
        "\nstream: {frames} frames a run, {rounds} rounds, depth {}",
        engine.stream_depth()
    );
    println!("agents  mode        frames/s   latency median   p90 (ms)");
    for agents in [1, 3] {
        let scene = with_agents(base, agents);
        engine.run(&scene, RunOptions::default()).unwrap(); // warm
                                                            // [sequential, stream]: sustained rate of each round, latencies of every frame.
        let mut rates = [Vec::new(), Vec::new()];
        let mut latency = [Vec::new(), Vec::new()];
        // The sequential frames' GPU time (stage timestamps) and the rest of their wall time:
        // what the stream can hide is the host's part.
        let (mut gpu, mut host) = (Vec::new(), Vec::new());
        for round in 0..rounds {
            for k in 0..2 {
                let mode = (k + round) % 2;
                let start = Instant::now();
                if mode == 0 {
                    for _ in 0..frames {
                        let t = Instant::now();
                        let f = engine.run(&scene, RunOptions::default()).unwrap();
                        let wall = t.elapsed().as_secs_f64() * 1e3;
                        latency[0].push(wall);
                        gpu.push(f.stage_ms.iter().map(|s| s.1).sum::<f64>());
                        host.push(wall - gpu.last().unwrap());
                    }
                } else {
                    let mut pushed = std::collections::VecDeque::new();
                    let mut stream = engine.stream().unwrap();
                    for _ in 0..frames {
                        pushed.push_back(Instant::now());
                        if let Some(f) = stream.push(&scene, RunOptions::default()) {
                            f.unwrap();
                            let t: Instant = pushed.pop_front().unwrap();
                            latency[1].push(t.elapsed().as_secs_f64() * 1e3);
                        }
                    }
                    for f in stream.finish() {
                        f.unwrap();
                        let t = pushed.pop_front().unwrap();
                        latency[1].push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
                rates[mode].push(frames as f64 / start.elapsed().as_secs_f64());
            }
        }
        for (mode, name) in ["sequential", "stream"].iter().enumerate() {
            let (med, p90) = median_p90(&mut latency[mode]);
            let r: Vec<String> = rates[mode].iter().map(|r| format!("{r:.3}")).collect();
            println!(
                "{agents:>6}  {name:<10} {:>9.3}   {med:>14.1} {p90:>6.1}   (rounds: {})",
                rates[mode].iter().sum::<f64>() / rates[mode].len() as f64,
                r.join(", ")
            );
        }
        let ratio: Vec<String> = rates[1]
            .iter()
            .zip(&rates[0])
            .map(|(s, q)| format!("{:.3}", s / q))
            .collect();
        println!(
            "{agents:>6}  stream / sequential per round: {}",
            ratio.join(", ")
        );
    }
}

/// `--encoder`: the camera encoder of the default model for one agent (4 cameras, 512 x 512),
/// every dispatch timed on its own (fastest of `rounds`), summed per stage as
/// tools/bench_torch.py --encoder reports PyTorch's; GFLOP/s of the convs.
fn encoder_stages(ctx: &GpuContext, weights: &Weights, rounds: usize) {
    use cobevmoe::model::encoder::{fax::FaxGpu, resnet::ResnetGpu, EncoderWeights};
    let w = EncoderWeights::load(weights)
        .unwrap()
        .expect("the default model has an encoder");
    let cams = 4;
    let resnet = ResnetGpu::new(ctx, &w.resnet, cams, w.image).unwrap();
    let fax = FaxGpu::new(ctx, &w.fax, cams, &resnet.features).unwrap();
    // Which stage a dispatch belongs to, by its label (the tensor names of the official
    // modules: encoder.encoder.layer3.1.conv2, fax.cross_views.0.cross_win_attend_1.attend).
    let stage = |label: &str| -> String {
        if let Some(rest) = label.strip_prefix("encoder.encoder.") {
            return format!("resnet.{}", rest.split('.').next().unwrap_or(""));
        }
        if label.starts_with("fax.self_attn") {
            return "fax.self_attn".into();
        }
        let parts: Vec<&str> = label.split('.').collect();
        let (module, level) = (parts.get(1).copied(), parts.get(2).copied().unwrap_or("?"));
        let part = match module {
            Some("layers") => "bottlenecks",
            Some("downsample_layers") => "downsample",
            _ if label.ends_with(".attend") => "attention",
            _ => "cross_view (rest)",
        };
        format!("fax.{level}.{part}")
    };
    let mut totals: Vec<(String, f64)> = Vec::new();
    let mut conv_secs = 0.0f64;
    let mut each: Vec<(String, f64)> = Vec::new();
    let steps: Vec<&Step> = resnet
        .schedule
        .steps
        .iter()
        .chain(&fax.schedule.steps)
        .collect();
    // Warm every pipeline once.
    {
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            for s in &steps {
                s.record(&mut pass);
            }
        }
        ctx.submit_and_wait("warm", enc).unwrap();
    }
    for s in &steps {
        let mut best = f64::INFINITY;
        for _ in 0..rounds.max(2) {
            let t = Instant::now();
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                s.record(&mut pass);
            }
            ctx.submit_and_wait("step", enc).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
        }
        each.push((format!("{} ({})", s.label, s.kernel), best));
        let name = stage(&s.label);
        match totals.iter_mut().find(|t| t.0 == name) {
            Some(t) => t.1 += best,
            None => totals.push((name, best)),
        }
        // ResNet's convs, whichever kernel runs them (the Winograd convs' kernels are named
        // by their last step, `conv3x3_winograd*`, and time their transforms with it).
        if s.label.starts_with("encoder.encoder.") && s.kernel.starts_with("conv") {
            conv_secs += best;
        }
    }
    println!(
        "camera encoder, one agent (4 cameras, {} x {}), ms per stage:",
        w.image.0, w.image.1
    );
    let sum: f64 = totals.iter().map(|t| t.1).sum();
    for (name, secs) in &totals {
        println!("{name:<32} {:>10.1}", secs * 1e3);
    }
    println!("{:<32} {:>10.1}", "total", sum * 1e3);
    each.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("the slowest dispatches outside ResNet:");
    for (label, secs) in each
        .iter()
        .filter(|e| !e.0.starts_with("encoder.encoder."))
        .take(30)
    {
        println!("  {label:<64} {:>8.1}", secs * 1e3);
    }
    let flops = 2.0 * w.resnet.conv_macs(cams, w.image) as f64;
    println!(
        "ResNet convs: {:.1} GFLOP in {:.0} ms, {:.1} GFLOP/s",
        flops / 1e9,
        conv_secs * 1e3,
        flops / conv_secs / 1e9
    );
}

/// `--lidar`: the shipped LiDAR model on the LiDAR sample (a vehicle and a roadside unit,
/// about 10^5 points each), per stage (GPU timestamps) and end to end (wall: voxelising,
/// uploads, the submission, readback and the host's post-processing), median of `rounds` after
/// one warm-up frame; with the stages' GFLOP. `tools/bench_torch.py --lidar --engine JSON`
/// times the reference on the same model and scene and prints the ratios.
fn lidar_frames(ctx: &Arc<GpuContext>, rounds: usize, json: Option<String>) {
    let weights = Weights::open(repo("weights/cobevmoe-dair-lidar.safetensors")).unwrap();
    let mut engine = Engine::new(ctx.clone(), &weights).unwrap();
    let scene = Scene::open(repo("samples/junction_lidar.scene.bin")).unwrap();
    engine.run(&scene, RunOptions::default()).unwrap();
    let mut walls = Vec::new();
    let mut stages: std::collections::BTreeMap<&'static str, Vec<f64>> = Default::default();
    let mut kept = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        let f = engine.run(&scene, RunOptions::default()).unwrap();
        walls.push(t.elapsed().as_secs_f64() * 1e3);
        for (name, ms) in f.stage_ms {
            stages.entry(name).or_default().push(ms);
        }
        kept = f.kept.clone();
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let cfg = engine.config().clone();
    let lidar = cfg.lidar.as_ref().unwrap();
    // Multiply-adds x 2 of the stages that do the arithmetic (per frame, every kept agent).
    let (levels, _) = lidar.backbone_levels();
    let b = &lidar.backbone;
    let mut backbone = 0usize;
    let mut cin = lidar.pillar_channels();
    for (i, &(c, h, w)) in levels.iter().enumerate() {
        backbone += h * w * 9 * c * (cin + b.layer_nums[i] * c);
        let s = b.upsample_strides[i];
        backbone += h * w * c * b.num_upsample_filter[i] * s * s;
        cin = c;
    }
    let (sc, sh, sw) = lidar.map_shape();
    let shrink = sh * sw * 9 * sc * (lidar.shrink_header.input_dim + sc);
    let agents = kept.len();
    let encoder_gflop = 2.0 * agents as f64 * (backbone + shrink) as f64 / 1e9;
    let mut wall = walls.clone();
    println!(
        "LiDAR frame ({} agents, points {:?}), median of {rounds} after a warm-up, on {}:",
        agents,
        scene.points.as_ref().unwrap().offsets,
        ctx.adapter_description()
    );
    let mut out = serde_json::Map::new();
    for (name, v) in stages.iter_mut() {
        let m = median(v);
        println!("  {name:<16} {m:>10.1} ms");
        out.insert(name.to_string(), serde_json::json!(m));
    }
    let w = median(&mut wall);
    println!(
        "  {:<16} {w:>10.1} ms wall (voxels, uploads, GPU, readback, NMS)",
        "frame"
    );
    println!(
        "  lidar_encoder convs: {encoder_gflop:.1} GFLOP ({:.1} GFLOP/s)",
        encoder_gflop
            / (out
                .get("lidar_encoder")
                .and_then(|v| v.as_f64())
                .unwrap_or(f64::NAN)
                / 1e3)
    );
    out.insert("frame".into(), serde_json::json!(w));
    if let Some(path) = json {
        let doc = serde_json::json!({"adapter": ctx.adapter_description(), "lidar": out,
                                     "encoder_gflop": encoder_gflop});
        std::fs::write(&path, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let json = args
        .iter()
        .position(|a| a == "--json")
        .map(|i| args[i + 1].clone());
    let quick = args.iter().any(|a| a == "--quick");
    // `--only WORD`: just the kernels whose name contains WORD (no frames).
    let only = args
        .iter()
        .position(|a| a == "--only")
        .map(|i| args[i + 1].clone());
    let (reps, rounds) = if quick { (2, 3) } else { (4, 5) };

    // Cold start: a fresh context (no pipeline in our cache; Mesa's disk cache may be warm).
    let t = Instant::now();
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    if args.iter().any(|a| a == "--conv-candidates") {
        conv_candidates(rounds);
        return;
    }
    if args.iter().any(|a| a == "--gemm-candidates") {
        gemm_candidates(rounds);
        return;
    }
    if args.iter().any(|a| a == "--lidar") {
        lidar_frames(&ctx, rounds, json);
        return;
    }
    if args.iter().any(|a| a == "--camera-profile") {
        // The README's main job, per stage: the trained model on the 3-car camera sample.
        let weights = Weights::open(repo("weights/cobevmoe-world.safetensors")).unwrap();
        let mut engine = Engine::new(ctx.clone(), &weights).unwrap();
        let scene = Scene::open(repo("samples/world_cameras.scene.bin")).unwrap();
        let runs: Vec<_> = (0..rounds.min(3))
            .map_while(|_| engine.profile_dispatches(&scene, true).unwrap())
            .collect();
        if runs.is_empty() {
            println!("the adapter has no timestamps");
        } else {
            println!(
                "3 agents, 128 x 128 cameras, median of {} profiles",
                runs.len()
            );
            stage_rates(&runs, &ctx.adapter_description());
            slowest_dispatches(
                &runs,
                "encoder",
                std::env::var("TOP")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(40),
            );
        }
        return;
    }
    let weights = Weights::open(repo("weights/cobevmoe-opv2v.safetensors")).unwrap();
    let mut engine = Engine::new(ctx.clone(), &weights).unwrap();
    let base = Scene::open(repo("samples/three_cars.scene.bin")).unwrap();
    let three = with_agents(&base, 3);
    if args.iter().any(|a| a == "--encoder") {
        // `--weights PATH`: another model's encoder (the trained 128 x 128 one).
        let other = args
            .iter()
            .position(|a| a == "--weights")
            .map(|i| Weights::open(&args[i + 1]).unwrap());
        encoder_stages(&ctx, other.as_ref().unwrap_or(&weights), rounds);
        // End to end: one agent of the sample camera scene through Engine::encode (one
        // submission, inputs uploaded, the images resized to the model's, the map read back),
        // fastest of `rounds`, on the same model as the stages (tools/bench_torch.py's
        // encode_scene takes the same images to the same model).
        if let Some(w) = &other {
            engine = Engine::new(ctx.clone(), w).unwrap();
        }
        let sample = Scene::open(repo("samples/three_cars_cameras.scene.bin")).unwrap();
        let c = sample.cameras.as_ref().unwrap();
        let [_, m, h, w] = c.shape;
        let one = cobevmoe::scene::Cameras {
            images: c.images[..m * h * w * 3].to_vec(),
            shape: [1, m, h, w],
            intrinsics: c.intrinsics[..m].to_vec(),
            extrinsics: c.extrinsics[..m].to_vec(),
        };
        engine.encode(&one).unwrap();
        let best = (0..rounds)
            .map(|_| {
                let t = Instant::now();
                engine.encode(&one).unwrap();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        println!(
            "end to end, Engine::encode of one agent: {:.1} ms (fastest of {rounds})",
            best * 1e3
        );
        return;
    }
    if args.iter().any(|a| a == "--stream") {
        let number = |flag: &str, default: usize| {
            args.iter()
                .position(|a| a == flag)
                .map_or(default, |i| args[i + 1].parse().expect("a number"))
        };
        println!("adapter: {}", ctx.adapter_description());
        stream_frames(
            &mut engine,
            &base,
            number("--stream-frames", 100),
            number("--rounds", 2),
        );
        return;
    }
    if args.iter().any(|a| a == "--cold") {
        let built = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let Some(mut p) = engine.profile_dispatches(&three, false).unwrap() else {
            println!("the adapter has no timestamps");
            return;
        };
        println!(
            "context + load + build {:.0} ms; first frame, one pass per dispatch, {:.0} ms wall",
            built * 1e3,
            t.elapsed().as_secs_f64() * 1e3
        );
        let total: f64 = p.iter().map(|d| d.ms).sum();
        p.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        println!("GPU time of the first dispatches, {total:.0} ms in all; the slowest:");
        for d in p.iter().take(25) {
            println!("{:<48} {:>10.1} ms  {}", d.label, d.ms, d.kernel);
        }
        return;
    }
    engine.run(&three, RunOptions::default()).unwrap();
    let cold = t.elapsed().as_secs_f64();
    let cfg = weights.config.clone();
    println!("adapter: {}", ctx.adapter_description());
    println!(
        "cold start (context, load, build, first frame): {:.0} ms",
        cold * 1e3
    );

    // End to end and per stage (GPU timestamps), median over frames.
    let mut frames = serde_json::Map::new();
    println!("\nframes (ms, median of {rounds}):");
    println!("agents         warp  swap_fusion        comoe      decoder   total(wall)");
    let agent_counts: &[usize] = if only.is_some() { &[] } else { &[1, 3, 5] };
    for &agents in agent_counts {
        let scene = with_agents(&base, agents);
        engine.run(&scene, RunOptions::default()).unwrap();
        let mut runs = Vec::new();
        for _ in 0..rounds {
            let t = Instant::now();
            let f = engine.run(&scene, RunOptions::default()).unwrap();
            runs.push((t.elapsed().as_secs_f64() * 1e3, f.stage_ms));
        }
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (total, stages) = &runs[runs.len() / 2];
        let get = |n: &str| stages.iter().find(|s| s.0 == n).map_or(f64::NAN, |s| s.1);
        println!(
            "{agents:>6} {:>12.1} {:>12.1} {:>12.1} {:>12.1} {:>12.1}",
            get("warp"),
            get("swap_fusion"),
            get("comoe"),
            get("decoder"),
            total
        );
        frames.insert(
            agents.to_string(),
            serde_json::json!({"warp": get("warp"), "swap_fusion": get("swap_fusion"), "comoe": get("comoe"), "decoder": get("decoder"), "total": total}),
        );
    }
    let (buffers, gpu_bytes) = ctx.buffer_usage();
    let (textures, texel_bytes) = ctx.texture_usage();
    if args.iter().any(|a| a == "--profile") {
        // Every dispatch of a 3-agent frame, in a pass of its own; summed by label over the
        // SwapFusion blocks (median of `rounds` profiles).
        let mut runs: Vec<Vec<cobevmoe::DispatchTime>> = Vec::new();
        for _ in 0..rounds {
            match engine.profile_dispatches(&three, true).unwrap() {
                Some(p) => runs.push(p),
                None => break,
            }
        }
        if let Some(first) = runs.first() {
            stage_rates(&runs, &ctx.adapter_description());
            let mut groups: Vec<(String, f64, usize)> = Vec::new();
            for (i, d) in first.iter().enumerate() {
                let label = &d.label;
                let mut t: Vec<f64> = runs.iter().map(|r| r[i].ms).collect();
                t.sort_by(f64::total_cmp);
                // "fusion.layers.2.grid_ffd.net.0" -> "fusion.layers.*.grid_ffd.net.0"
                let parts: Vec<&str> = label.split('.').collect();
                let key = parts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        if i > 0 && parts[i - 1] == "layers" {
                            "*"
                        } else {
                            p
                        }
                    })
                    .collect::<Vec<_>>()
                    .join(".");
                match groups.iter_mut().find(|g| g.0 == key) {
                    Some(g) => {
                        g.1 += t[t.len() / 2];
                        g.2 += 1;
                    }
                    None => groups.push((key, t[t.len() / 2], 1)),
                }
            }
            let total: f64 = groups.iter().map(|g| g.1).sum();
            println!("\nprofile, 3 agents (ms summed over the dispatches of each kind):");
            for (key, ms, n) in &groups {
                println!("{key:<50} {n:>3} x {:>8.2} = {ms:>8.2}", ms / *n as f64);
            }
            println!("{:<50} {:>8.2}", "sum", total);
        }
    }
    if args.iter().any(|a| a == "--frames") {
        // `--frames`: the end-to-end part only
        if let Some(path) = json {
            let doc = serde_json::json!({"adapter": ctx.adapter_description(), "frames": frames});
            std::fs::write(&path, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
        }
        return;
    }

    // Kernels at the model's shapes.
    let (l, c, hw) = (cfg.slots(), cfg.channels(), cfg.height() * cfg.width());
    let rows = l * hw;
    let mut table = Vec::new();
    let zeros = |n: usize| ctx.tensor("bench", &[n]);
    let bias_gelu = Epilogue {
        bias: true,
        activation: cobevmoe::ops::gemm::Activation::Gelu,
        accumulate: false,
        accumulate_first: false,
        row_bias: false,
    };
    let residual = Epilogue {
        accumulate: true,
        accumulate_first: false,
        row_bias: false,
        ..Epilogue::NONE
    };
    let bias_residual = Epilogue {
        bias: true,
        accumulate: true,
        accumulate_first: false,
        row_bias: false,
        ..Epilogue::NONE
    };
    let kv_rows = 3 * hw; // the k, v projection of a 3-agent frame
    for (name, m, k, n, f16, epilogue) in [
        ("gemm q 5120x128x128", rows, c, c, false, Epilogue::NONE),
        (
            "gemm kv 3072x128x256 (3 agents)",
            kv_rows,
            c,
            2 * c,
            false,
            Epilogue::NONE,
        ),
        ("gemm out 5120x128x128 +=", rows, c, c, false, residual),
        (
            "gemm fc1 5120x128x256 +b, GELU",
            rows,
            c,
            2 * c,
            false,
            bias_gelu,
        ),
        (
            "gemm fc2 5120x256x128 +b, +=",
            rows,
            2 * c,
            c,
            false,
            bias_residual,
        ),
        (
            "gemm qkv 5120x128x384",
            rows,
            c,
            3 * c,
            false,
            Epilogue::NONE,
        ),
        (
            "gemm qkv 5120x128x384, f16 weights",
            rows,
            c,
            3 * c,
            true,
            Epilogue::NONE,
        ),
        (
            "generator 1x128x147456 f16 (GEMV)",
            1,
            128,
            c * c * 9,
            true,
            Epilogue::NONE,
        ),
    ] {
        let (a, bias, out) = (zeros(m * k), zeros(n), zeros(m * n));
        let w = if f16 {
            GemmWeight::from_torch_f16(&ctx, "w", &vec![0u16; n * k], n, k)
        } else {
            GemmWeight::from_torch_f32(&ctx, "w", &vec![0.0; n * k], n, k)
        };
        let s = time_kernel(&ctx, reps, rounds, &|| {
            gemm(
                &ctx,
                "g",
                &a,
                &w,
                epilogue.bias.then_some(&bias),
                &out,
                epilogue,
            )
            .unwrap()
        });
        let wbytes = if f16 { 2.0 } else { 4.0 };
        table.push(Row {
            name: name.into(),
            seconds: s,
            flops: 2.0 * (m * n * k) as f64,
            bytes: 4.0 * (m * k + m * n) as f64 + wbytes * (k * n) as f64,
        });
    }
    let qkv = zeros(rows * 3 * c);
    let att_out = zeros(rows * c);
    for real in [1usize, 3, 5] {
        let mut mask = vec![0.0f32; rows];
        mask[..real * hw].fill(1.0);
        let mask = ctx.tensor_from("mask", &[rows], &mask);
        let shape = attention_shape(&cfg, Partition::Window);
        let table_b = ctx.tensor("table", &[shape.table_rows(), shape.heads]);
        let slots = ctx.tensor_from("key_slots", &[1], &[real as u32]);
        let s = time_kernel(&ctx, reps, rounds, &|| {
            attention(
                &ctx,
                "a",
                &shape,
                (&qkv, &mask, &slots),
                (&table_b, None),
                &att_out,
            )
            .unwrap()
        });
        let keys = (real * shape.window * shape.window) as f64;
        let flops = (shape.heads * rows) as f64 * keys * shape.dim_head as f64 * 4.0;
        table.push(Row {
            name: format!("attention window, {real} of {l} real"),
            seconds: s,
            flops,
            bytes: 4.0 * (rows * 4 * c) as f64,
        });
    }
    for (name, cin, cout, side, up) in [
        ("conv 128->128 at 32x32", 128, 128, 32, false),
        (
            "conv 128->128 at 64x64 (upsampled input, 2x2 sub-pixel taps)",
            128,
            128,
            64,
            true,
        ),
        ("conv 128->64 at 64x64", 128, 64, 64, false),
        (
            "conv 64->64 at 128x128 (upsampled input, 2x2 sub-pixel taps)",
            64,
            64,
            128,
            true,
        ),
        ("conv 64->32 at 128x128", 64, 32, 128, false),
        (
            "conv 32->32 at 256x256 (upsampled input, 2x2 sub-pixel taps)",
            32,
            32,
            256,
            true,
        ),
        (
            "comoe expert conv 128->128 at 32x32 (reflect padding)",
            128,
            128,
            32,
            false,
        ),
        ("heads conv 32->8 (5 classes) at 256x256", 32, 8, 256, false),
    ] {
        let in_side = if up { side / 2 } else { side };
        // An upsampled input is convolved as four 2x2 convs (ops::conv::subpixel_layout).
        let taps = if up { 4 } else { 9 };
        let (x, w, b, out) = (
            zeros(cin * in_side * in_side),
            zeros(cin * if up { 16 } else { 9 } * cout),
            zeros(cout),
            zeros(cout * side * side),
        );
        let one = ctx.tensor_from("one", &[1], &[1.0f32]);
        let shape = ConvShape {
            sets: 1,
            in_channels: cin,
            out_channels: cout,
            height: side,
            width: side,
        };
        let flags = ConvFlags {
            bias: true,
            relu: true,
            upsample: up,
            padding: if name.starts_with("comoe") {
                PaddingMode::Reflect
            } else {
                PaddingMode::Zeros
            },
            ..Default::default()
        };
        let s = time_kernel(&ctx, reps, rounds, &|| {
            conv3x3(&ctx, "c", shape, flags, &x, (&w, &one, Some(&b)), &out).unwrap()
        });
        table.push(Row {
            name: name.into(),
            seconds: s,
            flops: 2.0 * (cin * cout * taps * side * side) as f64,
            bytes: 4.0
                * (cin * in_side * in_side
                    + cin * cout * if up { 16 } else { 9 }
                    + cout * side * side) as f64,
        });
    }
    // The camera encoder's convs at 512 x 512 images, one agent's 4 cameras per dispatch
    // (ResNet34 layers, then FAX's bottleneck and downsample convs).
    for (name, cin, cout, side, (k, st, pad)) in [
        (
            "resnet conv1 7x7/2 4->64 at 512 (4 images)",
            4,
            64,
            512,
            (7, 2, 3),
        ),
        (
            "resnet layer1 3x3 64->64 at 128 (4 images)",
            64,
            64,
            128,
            (3, 1, 1),
        ),
        (
            "resnet layer2 3x3/2 64->128 at 128 (4 images)",
            64,
            128,
            128,
            (3, 2, 1),
        ),
        (
            "resnet layer2 3x3 128->128 at 64 (4 images)",
            128,
            128,
            64,
            (3, 1, 1),
        ),
        (
            "resnet layer2 1x1/2 64->128 at 128 (4 images)",
            64,
            128,
            128,
            (1, 2, 0),
        ),
        (
            "resnet layer3 3x3 256->256 at 32 (4 images)",
            256,
            256,
            32,
            (3, 1, 1),
        ),
        (
            "resnet layer4 3x3 512->512 at 16 (4 images)",
            512,
            512,
            16,
            (3, 1, 1),
        ),
        ("fax bottleneck 1x1 128->32 at 128", 128, 32, 128, (1, 1, 0)),
        ("fax bottleneck 3x3 32->32 at 128", 32, 32, 128, (3, 1, 1)),
    ] {
        use cobevmoe::ops::conv2d::{conv2d, Conv2dShape};
        let images = if name.contains("4 images") { 4 } else { 1 };
        let shape = Conv2dShape {
            images,
            in_channels: cin,
            out_channels: cout,
            in_height: side,
            in_width: side,
            kernel: k,
            stride: st,
            padding: pad,
        };
        // ResNet's maps are channel-blocked; FAX's convs channel-first.
        let ([x, w, b, out], flags) =
            conv2d_operands(&ctx, shape, name.starts_with("resnet"), true);
        let s = time_kernel(&ctx, reps, rounds, &|| {
            conv2d(&ctx, "c", shape, flags, &x, (&w, Some(&b)), &out).unwrap()
        });
        table.push(Row {
            name: name.into(),
            seconds: s,
            flops: 2.0 * shape.macs() as f64,
            bytes: 4.0 * (images * cin * side * side + k * k * cin * cout + shape.out_len()) as f64,
        });
    }
    {
        let (x, g, b, y) = (
            ctx.tensor("x", &[rows, c]),
            zeros(c),
            zeros(c),
            zeros(rows * c),
        );
        let s = time_kernel(&ctx, reps, rounds, &|| {
            cobevmoe::ops::layer_norm::layer_norm(&ctx, "ln", &x, (&g, &b), &y, 1e-5).unwrap()
        });
        table.push(Row {
            name: format!("layer_norm {rows}x{c}"),
            seconds: s,
            flops: (rows * c * 8) as f64,
            bytes: 8.0 * (rows * c) as f64,
        });
    }
    {
        let h = cfg.height();
        let (src, maps, dst, tokens) = (
            zeros(l * c * hw),
            zeros(l * 8),
            zeros(l * c * hw),
            zeros(l * c * hw),
        );
        let all = ctx.tensor_from("used", &[1], &[l as u32]);
        let s = time_kernel(&ctx, reps, rounds, &|| {
            warp(&ctx, "w", (l, c, h, h), (&src, &maps, &all), &dst, &tokens).unwrap()
        });
        table.push(Row {
            name: format!("warp {l}x{c}x{h}x{h}"),
            seconds: s,
            flops: (l * c * hw * 8) as f64,
            bytes: 12.0 * (l * c * hw) as f64,
        });
    }
    if let Some(word) = &only {
        table.retain(|r| r.name.contains(word.as_str()));
    }
    println!("\nkernels (per dispatch, fastest of {rounds} rounds):");
    println!(
        "{:<44} {:>10} {:>10} {:>9}",
        "kernel", "ms", "GFLOP/s", "GB/s"
    );
    let mut kernels = Vec::new();
    for r in &table {
        println!(
            "{:<44} {:>10.3} {:>10.1} {:>9.2}",
            r.name,
            r.seconds * 1e3,
            r.flops / r.seconds / 1e9,
            r.bytes / r.seconds / 1e9
        );
        kernels.push(serde_json::json!({"name": r.name, "ms": r.seconds * 1e3, "gflops": r.flops / r.seconds / 1e9, "gbps": r.bytes / r.seconds / 1e9}));
    }
    println!(
        "\nmemory: peak host RSS {:.0} MiB; GPU {buffers} buffers, {:.1} MiB; {textures} texel copies, {:.1} MiB",
        peak_rss_mib(),
        gpu_bytes as f64 / (1 << 20) as f64,
        texel_bytes as f64 / (1 << 20) as f64
    );
    if let Some(path) = json {
        let doc = serde_json::json!({
            "adapter": ctx.adapter_description(),
            "cold_start_ms": cold * 1e3,
            "frames": frames,
            "kernels": kernels,
            "peak_rss_mib": peak_rss_mib(),
            "gpu_buffer_mib": gpu_bytes as f64 / (1 << 20) as f64,
            "gpu_texture_mib": texel_bytes as f64 / (1 << 20) as f64,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
        println!("wrote {path}");
    }
}

/// `--conv-candidates`: the conv2d candidates of a 3x3 stride-1 conv, each forced on its own
/// context, at ResNet34's and FAX's shapes for the shipped model's 128 x 128 cameras and the
/// published 512 x 512 ones; rounds interleaved (one round of every candidate, then the next),
/// each figure the median of its rounds. GFLOP/s count the direct conv's multiply-adds for
/// every candidate (Winograd does fewer), so they compare time.
fn conv_candidates(rounds: usize) {
    use cobevmoe::gpu::{ContextOptions, TuningOptions};
    use cobevmoe::ops::conv2d::{candidates, conv2d, Conv2dFlags, Conv2dShape};
    let probe = GpuContext::new(AdapterChoice::Auto).unwrap();
    println!("adapter: {}", probe.adapter_description());
    // (name, images, channels, side, channel-blocked)
    let cases = [
        ("128px resnet layer1 64 at 32", 4, 64, 32, true),
        ("128px resnet layer2 128 at 16", 4, 128, 16, true),
        ("128px resnet layer3 256 at 8", 4, 256, 8, true),
        ("128px fax bottleneck 32 at 32", 1, 32, 32, false),
        ("512px resnet layer1 64 at 128", 4, 64, 128, true),
        ("512px resnet layer2 128 at 64", 4, 128, 64, true),
        ("512px resnet layer3 256 at 32", 4, 256, 32, true),
        ("512px fax bottleneck 32 at 128", 1, 32, 128, false),
    ];
    let shape_of = |&(_, images, c, side, _): &(&str, usize, usize, usize, bool)| Conv2dShape {
        images,
        in_channels: c,
        out_channels: c,
        in_height: side,
        in_width: side,
        kernel: 3,
        stride: 1,
        padding: 1,
    };
    let blocked = Conv2dFlags {
        in_blocked: true,
        out_blocked: true,
        ..Default::default()
    };
    let names: Vec<&str> = candidates(&probe, &shape_of(&cases[0]), &blocked)
        .iter()
        .filter(|c| c.subgroup.is_some())
        .map(|c| c.kernel)
        .collect();
    drop(probe);
    // One context per candidate and weight storage (f32; f16 pairs with the BatchNorm scale
    // after the product, as the engine keeps f16 files' convs), every case's schedule built
    // on it (compile timed).
    let mut runs = Vec::new();
    for (name, packed) in names.iter().flat_map(|n| [(n, false), (n, true)]) {
        let ctx = GpuContext::with_options(ContextOptions {
            tuning: Some(TuningOptions {
                force: vec![("conv2d".into(), name.to_string())],
                ..TuningOptions::rule()
            }),
            ..Default::default()
        })
        .unwrap();
        // Per case: the schedule, its first run (compilation included) and its timed rounds,
        // or None where the case does not list this candidate.
        let mut scheds = Vec::new();
        for case in &cases {
            let shape = shape_of(case);
            let ([x, w, b, out], flags) = conv2d_operands(&ctx, shape, case.4, packed);
            if !candidates(&ctx, &shape, &flags)
                .iter()
                .any(|c| c.kernel == *name)
            {
                scheds.push(None);
                continue;
            }
            let mut s = Schedule::new();
            s.push(conv2d(&ctx, "c", shape, flags, &x, (&w, Some(&b)), &out).unwrap());
            let start = Instant::now();
            s.run(&ctx).unwrap();
            scheds.push(Some((s, start.elapsed().as_secs_f64(), Vec::new())));
        }
        let storage = if packed { "f16" } else { "f32" };
        runs.push((format!("{name} {storage}"), ctx, scheds));
    }
    for _ in 0..rounds.max(3) {
        for (_, ctx, scheds) in runs.iter_mut() {
            for (s, _, times) in scheds.iter_mut().flatten() {
                let t = Instant::now();
                s.run(ctx).unwrap();
                times.push(t.elapsed().as_secs_f64());
            }
        }
    }
    println!(
        "{:<34} {:<22} {:>9} {:>9} {:>10}",
        "3x3 conv, stride 1", "kernel", "ms", "GFLOP/s", "first (s)"
    );
    for (i, case) in cases.iter().enumerate() {
        let macs = shape_of(case).macs() as f64;
        for (name, _, scheds) in runs.iter_mut() {
            let Some((_, first, times)) = &mut scheds[i] else {
                continue;
            };
            times.sort_by(f64::total_cmp);
            let median = times[times.len() / 2];
            println!(
                "{:<34} {:<22} {:>9.2} {:>9.1} {:>10.2}",
                case.0,
                name,
                median * 1e3,
                2.0 * macs / median / 1e9,
                first
            );
        }
    }
}

/// The software adapter's arithmetic peak, GFLOP/s, where it can be stated: lavapipe runs on
/// the host's cores with vectors of the width its name gives ("256 bits"), and the x86 cores
/// here issue two vector FMA per cycle (Zen 3, and Intel's with two FMA units): cores x clock x
/// 2 x 2 x lanes. `None` for other adapters (a GPU's peak is its datasheet's).
fn software_peak_gflops(adapter: &str) -> Option<(f64, String)> {
    let bits: f64 = adapter
        .split(" bits")
        .next()?
        .rsplit(' ')
        .next()?
        .parse()
        .ok()?;
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz: f64 = cpuinfo
        .lines()
        .find(|l| l.starts_with("cpu MHz"))?
        .split(':')
        .nth(1)?
        .trim()
        .parse()
        .ok()?;
    let cores = std::thread::available_parallelism().ok()?.get() as f64;
    let peak = cores * mhz / 1e3 * 2.0 * 2.0 * bits / 32.0;
    Some((
        peak,
        format!(
            "{cores} cores x {mhz:.0} MHz x 2 FMA x 2 x {} lanes",
            bits / 32.0
        ),
    ))
}

/// Per stage of a profiled frame: GPU time (the sum of its dispatches, median over runs),
/// counted GFLOP, GFLOP/s, the share of the adapter's peak, and the kernels that ran with
/// their share of the stage's time.
/// The `n` slowest dispatches of `stage` (median over the runs), with their GFLOP/s: where a
/// stage's time goes, dispatch by dispatch.
fn slowest_dispatches(runs: &[Vec<cobevmoe::DispatchTime>], stage: &str, n: usize) {
    let first = &runs[0];
    let mut rows: Vec<(usize, f64)> = (0..first.len())
        .filter(|&i| first[i].stage == stage)
        .map(|i| (i, median_ms(runs, i)))
        .collect();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("\nthe {n} slowest dispatches of {stage} (ms, GFLOP/s):");
    for &(i, ms) in rows.iter().take(n) {
        let d = &first[i];
        let rate = d.flops as f64 / (ms / 1e3) / 1e9;
        println!("  {:<60} {:<28} {ms:>8.2} {rate:>7.1}", d.label, d.kernel);
    }
}

/// Dispatch `i`'s median time over the profiles `runs`.
fn median_ms(runs: &[Vec<cobevmoe::DispatchTime>], i: usize) -> f64 {
    let mut t: Vec<f64> = runs.iter().map(|r| r[i].ms).collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn stage_rates(runs: &[Vec<cobevmoe::DispatchTime>], adapter: &str) {
    let first = &runs[0];
    let median = |i: usize| median_ms(runs, i);
    let peak = software_peak_gflops(adapter);
    match &peak {
        Some((p, how)) => println!("\npeak: {p:.0} GFLOP/s ({how})"),
        None => println!("\npeak: not known for this adapter"),
    }
    println!(
        "{:<14} {:>9} {:>8} {:>8} {:>7}  kernels (share of the stage's time)",
        "stage", "ms", "GFLOP", "GFLOP/s", "% peak"
    );
    let mut stages: Vec<&str> = Vec::new();
    for d in first {
        if !stages.contains(&d.stage) {
            stages.push(d.stage);
        }
    }
    for stage in stages {
        let idx: Vec<usize> = (0..first.len())
            .filter(|&i| first[i].stage == stage)
            .collect();
        let ms: f64 = idx.iter().map(|&i| median(i)).sum();
        let flops: f64 = idx.iter().map(|&i| first[i].flops as f64).sum();
        let mut kernels: Vec<(&str, f64)> = Vec::new();
        for &i in &idx {
            match kernels.iter_mut().find(|k| k.0 == first[i].kernel) {
                Some(k) => k.1 += median(i),
                None => kernels.push((first[i].kernel, median(i))),
            }
        }
        kernels.sort_by(|a, b| b.1.total_cmp(&a.1));
        let rate = flops / (ms / 1e3) / 1e9;
        let share = peak.as_ref().map_or(String::from("-"), |(p, _)| {
            format!("{:.1}", 100.0 * rate / p)
        });
        let names: Vec<String> = kernels
            .iter()
            .take(4)
            .map(|(k, t)| format!("{k} {:.0}%", 100.0 * t / ms))
            .collect();
        println!(
            "{stage:<14} {ms:>9.1} {:>8.2} {rate:>8.1} {share:>7}  {}",
            flops / 1e9,
            names.join(", ")
        );
    }
}

/// `--gemm-candidates`: each subgroup GEMM candidate forced on a context of its own, at
/// SwapFusion's shapes (3 agents' 5 slots of 32 x 32 tokens, C = 128), weights as each
/// candidate stores them (the packed kernel f16 pairs, the other f32), rounds interleaved.
fn gemm_candidates(rounds: usize) {
    use cobevmoe::gpu::{ContextOptions, TuningOptions};
    use cobevmoe::ops::gemm::{gemm, GemmWeight};
    let probe = GpuContext::new(AdapterChoice::Auto).unwrap();
    println!("adapter: {}", probe.adapter_description());
    drop(probe);
    let (rows, c) = (5 * 32 * 32, 128);
    // (name, m, k, n)
    let cases = [
        ("q 5120x128x128", rows, c, c),
        ("kv 3072x128x256", 3 * 1024, c, 2 * c),
        ("qkv 5120x128x384", rows, c, 3 * c),
        ("fc1 5120x128x256", rows, c, 2 * c),
        ("fc2 5120x256x128", rows, 2 * c, c),
        ("long K 5120x1024x128", rows, 8 * c, c),
        ("long K 4096x2304x256", 4096, 18 * c, 2 * c),
    ];
    let names = ["gemm_subgroup", "gemm_subgroup_packed"];
    let mut runs = Vec::new();
    for name in names {
        let ctx = GpuContext::with_options(ContextOptions {
            tuning: Some(TuningOptions {
                force: vec![("gemm".into(), name.to_string())],
                ..TuningOptions::rule()
            }),
            ..Default::default()
        })
        .unwrap();
        let mut scheds = Vec::new();
        for &(_, m, k, n) in &cases {
            let (a, out) = (ctx.tensor("a", &[m * k]), ctx.tensor("c", &[m * n]));
            let w = if name == "gemm_subgroup" {
                GemmWeight::from_torch_f32(&ctx, "w", &vec![0.0; n * k], n, k)
            } else {
                GemmWeight::from_torch_f16(&ctx, "w", &vec![0u16; n * k], n, k)
            };
            let mut s = Schedule::new();
            s.push(gemm(&ctx, "g", &a, &w, None, &out, Epilogue::NONE).unwrap());
            s.run(&ctx).unwrap();
            scheds.push((s, Vec::new()));
        }
        runs.push((name, ctx, scheds));
    }
    for _ in 0..rounds.max(3) {
        for (_, ctx, scheds) in runs.iter_mut() {
            for (s, times) in scheds.iter_mut() {
                let t = Instant::now();
                s.run(ctx).unwrap();
                times.push(t.elapsed().as_secs_f64());
            }
        }
    }
    println!(
        "{:<20} {:<22} {:>9} {:>9}",
        "gemm", "kernel", "ms", "GFLOP/s"
    );
    for (i, &(label, m, k, n)) in cases.iter().enumerate() {
        for (name, _, scheds) in runs.iter_mut() {
            let times = &mut scheds[i].1;
            times.sort_by(f64::total_cmp);
            let median = times[times.len() / 2];
            let flops = 2.0 * (m * k * n) as f64;
            println!(
                "{label:<20} {name:<22} {:>9.2} {:>9.1}",
                median * 1e3,
                flops / median / 1e9
            );
        }
    }
}

/// Zeroed operands of a conv2d bench on `ctx` (input, weights, bias, output; the maps
/// channel-blocked where `blocked`) and the benches' flags: bias and ReLU, no residual.
fn conv2d_operands(
    ctx: &GpuContext,
    shape: cobevmoe::ops::conv2d::Conv2dShape,
    blocked: bool,
    packed: bool,
) -> (
    [cobevmoe::gpu::Tensor; 4],
    cobevmoe::ops::conv2d::Conv2dFlags,
) {
    let t = |n: usize| ctx.tensor("bench", &[n]);
    let map = |n: usize| if blocked { t(n).blocked() } else { t(n) };
    let k = shape.kernel;
    let operands = [
        map(shape.images * shape.in_channels * shape.in_height * shape.in_width),
        // Packed: f16 pairs, and the scale after the bias (a kept BatchNorm).
        t(k * k * shape.in_channels * shape.out_channels / if packed { 2 } else { 1 }),
        t(shape.out_channels * if packed { 2 } else { 1 }),
        map(shape.out_len()),
    ];
    let flags = cobevmoe::ops::conv2d::Conv2dFlags {
        bias: true,
        relu: true,
        add: false,
        in_blocked: blocked,
        out_blocked: blocked,
        packed,
        scale: packed,
    };
    (operands, flags)
}
