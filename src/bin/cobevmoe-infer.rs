//! cobevmoe-infer: run CoBEVMoE on scene files.
//!
//! Exit status: 0 on success, 2 for bad input or usage (a malformed scene or weights file, a
//! missing path, colliding output names), 1 for an engine failure (no adapter, a GPU error, an
//! output that cannot be written); over several scenes, the worst. Every scene is attempted;
//! a scene's outputs are written together or not at all.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use clap::Parser;
use cobevmoe::model::Weights;
use cobevmoe::output::{output_bytes, output_name, write_together};
use cobevmoe::picture::{detection_png, diagnostics_png, segmentation_png};
use cobevmoe::{check_scene, AdapterChoice, Engine, Error, Frame, GpuContext, RunOptions, Scene};

// A closed pipe (`cobevmoe-infer ... | head -1`) must not stop the work or lose outputs:
// the report is written with errors ignored, never with println!'s panic.
macro_rules! out_line {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($t)*);
    }};
}
macro_rules! err_line {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($t)*);
    }};
}
macro_rules! err_text {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stderr(), $($t)*);
    }};
}

const DEFAULT_WEIGHTS: &str = "weights/cobevmoe-world.safetensors";
const DEFAULT_LIDAR_WEIGHTS: &str = "weights/cobevmoe-dair-lidar.safetensors";

#[derive(Parser)]
#[command(
    version,
    about = "CoBEVMoE collaborative BEV segmentation on the GPU (wgpu)",
    long_about = "Fuses several agents' BEV maps into the ego's frame with SwapFusion, CoMoE's \
                  dynamic experts and the FusionModule, decodes vehicle, road and lane maps, and \
                  writes <scene>.out.safetensors per scene. A scene holds each agent's map \
                  (`features`) or its camera images with their calibrations (`images`, \
                  `intrinsics`, `extrinsics`: encoded on the GPU by ResNet34 and FAX first), \
                  placed by `poses` or `transforms`. --encode writes camera scenes' maps as \
                  feature scenes; --eval scores a folder of scenes against their ground truth. \
                  See docs/scene-format.md for the input format.",
    after_help = "Outputs: STEM.out.safetensors per scene in --out (STEM: the scene's file name \
                  without .scene.bin or .bin), with --png also STEM.png and STEM.experts.png. \
                  Two scenes whose outputs would have the same name are refused before any work. \
                  Every scene is checked against the model first, then each valid one is run; \
                  a scene's files are written together or not at all, a failed scene never stops \
                  the others, and the run ends with a summary of what failed and why.\n\n\
                  Exit status: the worst over the scenes: 0 success, 2 bad input or usage, \
                  1 engine failure."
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
    /// Also write STEM.png: the segmentation around the ego, ground truth beside it when the
    /// scene has some; with --diagnostics also STEM.experts.png (the experts, their gate and SE
    /// weights).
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
    /// Seconds a frame may run on the GPU before it fails as too slow (default: no limit, or
    /// COBEVMOE_WAIT_LIMIT; 0: no limit). A frame on a loaded software adapter can take minutes.
    #[arg(long, value_name = "SECONDS", value_parser = parse_wait)]
    wait_limit: Option<WaitLimit>,
    /// Print the adapter, its features and limits, and the model config, then exit.
    #[arg(long)]
    info: bool,
    /// Fuse one frame of seeded random maps and compare it with the CPU reference, then exit.
    #[arg(long)]
    check: bool,
    /// Evaluate every scene file (*.bin) of a folder against its ground truth: per-class IoU
    /// per frame, then the mean over frames (OpenCOOD's camera evaluation); a table at the end.
    /// A bad scene is reported and skipped. Writes no outputs (see --json).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["scenes", "info", "check"])]
    eval: Option<PathBuf>,
    /// Instead of fusing, encode each camera scene's agents and write the maps as a BEV-feature
    /// scene, STEM.scene.bin in --out (same placement and ground truth): what each vehicle
    /// would send; --eval then scores such a folder without encoding again.
    #[arg(long, conflicts_with_all = ["png", "dump", "diagnostics"])]
    encode: bool,
    /// With --eval: keep only the first K agents of each scene (1: the ego alone).
    #[arg(long, value_name = "K", requires = "eval", value_parser = parse_agents)]
    agents: Option<usize>,
    /// With --eval: Gaussian noise on every collaborator's x and y (SIGMA_M metres) and yaw
    /// (SIGMA_DEG degrees), as OpenCOOD's localisation-noise setting; seeded by --seed and the
    /// scene's file name.
    #[arg(long, value_name = "SIGMA_M,SIGMA_DEG", requires = "eval", value_parser = parse_noise, allow_hyphen_values = true)]
    pose_noise: Option<(f64, f64)>,
    /// With --eval: the pose noise's seed.
    #[arg(long, default_value_t = 0, requires = "eval")]
    seed: u64,
    /// With --eval: send every collaborator's map to the ego as a message of this encoding
    /// (f32, f16 or int8; docs/message-format.md) and fuse what the ego decodes from the
    /// bytes, so that the encoding's cost in IoU is measured.
    #[arg(long, value_name = "ENCODING", requires = "eval")]
    message_encoding: Option<cobevmoe::Encoding>,
    /// With --eval: also write the figures as JSON (the same bytes on every run).
    #[arg(long, value_name = "PATH", requires = "eval")]
    json: Option<PathBuf>,
}

/// A --wait-limit value: seconds, or none for 0. Its own type, since clap reads a field of
/// `Option<Option<T>>` as a flag whose value may be left out (that field panicked on use).
#[derive(Clone, Copy, Debug)]
struct WaitLimit(Option<std::time::Duration>);

fn parse_wait(text: &str) -> Result<WaitLimit, String> {
    cobevmoe::gpu::parse_wait_limit(text)
        .map(WaitLimit)
        .map_err(|why| format!("'{text}': {why}"))
}

/// The context the flags ask for: the adapter, then the wait limit when --wait-limit is given.
fn open_context(args: &Args) -> Result<Arc<GpuContext>, Failure> {
    open_context_for(&args.adapter, args.wait_limit)
}

fn open_context_for(adapter: &str, wait: Option<WaitLimit>) -> Result<Arc<GpuContext>, Failure> {
    let ctx = GpuContext::new(AdapterChoice::parse(adapter)).map_err(engine_failure)?;
    if let Some(WaitLimit(limit)) = wait {
        ctx.set_wait_limit(limit);
    }
    Ok(Arc::new(ctx))
}

fn parse_agents(text: &str) -> Result<usize, String> {
    match text.trim().parse::<usize>() {
        Ok(k) if k >= 1 => Ok(k),
        _ => Err(format!(
            "'{text}': give a whole number of agents, at least 1 (the ego alone)"
        )),
    }
}

fn parse_noise(text: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = text.split(',').collect();
    let bad =
        || format!("'{text}': give SIGMA_M,SIGMA_DEG, two finite numbers >= 0 (e.g. 0.2,0.2)");
    if parts.len() != 2 {
        return Err(bad());
    }
    let m: f64 = parts[0].trim().parse().map_err(|_| bad())?;
    let d: f64 = parts[1].trim().parse().map_err(|_| bad())?;
    if !(m.is_finite() && d.is_finite() && m >= 0.0 && d >= 0.0) {
        return Err(bad());
    }
    Ok((m, d))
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
    // Bad input, or input this adapter cannot hold: the user changes the input or the adapter.
    let status = match e {
        Error::Scene(_) | Error::Input(_) | Error::Message(_) | Error::Capacity(_) => 2,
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
            err_line!("cobevmoe-infer: {}", f.message);
            ExitCode::from(f.status)
        }
    }
}

/// The model to run: --weights, else the shipped camera model, or the shipped LiDAR model
/// when every scene given holds LiDAR points.
fn weights_for(args: &Args, lidar: bool) -> PathBuf {
    if let Some(p) = &args.weights {
        return p.clone();
    }
    let (here, shipped) = if lidar {
        (DEFAULT_LIDAR_WEIGHTS, cobevmoe::DEFAULT_LIDAR_MODEL)
    } else {
        (DEFAULT_WEIGHTS, cobevmoe::DEFAULT_MODEL)
    };
    let here = PathBuf::from(here);
    if here.exists() {
        return here;
    }
    // Run from elsewhere: the model shipped beside the sources this binary was built from.
    PathBuf::from(shipped)
}

/// Whether the scenes to run are LiDAR scenes (all of them; a mix without --weights is
/// refused, since no one shipped model takes both).
fn lidar_scenes(args: &Args) -> Result<bool, Failure> {
    if args.weights.is_some() || args.scenes.is_empty() {
        return Ok(false);
    }
    let kinds: Vec<(PathBuf, bool)> = args
        .scenes
        .iter()
        .filter_map(|p| Scene::open(p).ok().map(|s| (p.clone(), s.points.is_some())))
        .collect();
    let lidar = kinds.iter().filter(|k| k.1).count();
    if lidar > 0 && lidar < kinds.len() {
        let (l, c) = (
            kinds.iter().find(|k| k.1).unwrap(),
            kinds.iter().find(|k| !k.1).unwrap(),
        );
        return Err(Failure {
            status: 2,
            message: format!(
                "{} holds LiDAR points and {} does not: the shipped LiDAR and camera models are separate files; run them apart or name one with --weights",
                l.0.display(),
                c.0.display()
            ),
        });
    }
    Ok(lidar > 0)
}

/// `message` for `path`, prefixed with the path unless it already names it.
fn about(path: &Path, message: &str) -> String {
    let shown = path.display().to_string();
    // "scene: x.bin cannot be read: ..." names the file after its kind: the path first, once.
    if let Some((kind, rest)) = message.split_once(": ") {
        if let Some(tail) = rest.strip_prefix(&shown) {
            return format!("{shown}: {kind}:{tail}");
        }
    }
    if message.starts_with(&shown) {
        message.to_string()
    } else {
        format!("{shown}: {message}")
    }
}

/// The names of the files a scene's run writes into `--out`.
fn output_files(scene: &Path, args: &Args) -> Vec<String> {
    let name = output_name(scene);
    let stem = name.trim_end_matches(".out.safetensors").to_string();
    if args.encode {
        return vec![format!("{stem}.scene.bin")];
    }
    let mut files = vec![name];
    if args.png {
        files.push(format!("{stem}.png"));
        if args.diagnostics {
            files.push(format!("{stem}.experts.png"));
        }
    }
    files
}

/// Where a path leads: the file itself, or, for one that does not exist (yet), its folder's
/// real path and its name, so that `./q.out.safetensors` and `q.out.safetensors` are one file
/// whether or not it is there.
fn resolved(p: &Path) -> PathBuf {
    if let Ok(real) = p.canonicalize() {
        return real;
    }
    let folder = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match (folder.canonicalize(), p.file_name()) {
        (Ok(d), Some(name)) => d.join(name),
        _ => p.to_path_buf(),
    }
}

/// Refuse, before any work, a list in which a scene is given twice, or two scenes would write
/// a file of the same name (`x` and `x.experts` both write `x.experts.png` with --png
/// --diagnostics), or an output would replace the weights file.
fn check_output_names(args: &Args, weights: &Path) -> Result<(), Failure> {
    let refuse = |message: String| Failure { status: 2, message };
    let same = |a: &Path, b: &Path| resolved(a) == resolved(b);
    let mut seen: std::collections::HashMap<String, &PathBuf> = Default::default();
    for p in &args.scenes {
        for name in output_files(p, args) {
            if let Some(first) = seen.insert(name.clone(), p) {
                return Err(refuse(if same(first, p) {
                    format!("{} is given twice", p.display())
                } else {
                    format!(
                        "{} and {} would both write {name}: rename one, or run them with different --out folders",
                        first.display(),
                        p.display()
                    )
                }));
            }
            // No output may replace an input: `q.bin q.out.safetensors --out .` would.
            let target = args.out.join(&name);
            if let Some(input) = args.scenes.iter().find(|s| same(&target, s)) {
                return Err(refuse(format!(
                    "the output {name} of {} would replace the input scene {}: give another --out",
                    p.display(),
                    input.display()
                )));
            }
            if same(&args.out.join(&name), weights) {
                return Err(refuse(format!(
                    "the output {name} of {} would replace the weights file {}",
                    p.display(),
                    weights.display()
                )));
            }
        }
    }
    Ok(())
}

/// Make `--out` (or find it) and prove it takes files, before an engine is built.
fn prepare_out(out: &Path) -> Result<(), Failure> {
    let refuse = |message: String| Failure { status: 2, message };
    std::fs::create_dir_all(out).map_err(|e| {
        refuse(format!(
            "--out {}: cannot make the folder: {e}",
            out.display()
        ))
    })?;
    let probe = out.join(format!(".cobevmoe-probe-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .map_err(|e| refuse(format!("--out {}: cannot write there: {e}", out.display())))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// `--info` and `--check` read and check the scenes they are given against the model, and run
/// none of them: say so rather than pass over them in silence.
fn skipped_note(flag: &str, checked: usize) {
    if checked > 0 {
        out_line!(
            "note: {flag} checked {checked} scene{} against the model and runs none (run without {flag} to infer)",
            if checked == 1 { "" } else { "s" }
        );
    }
}

/// Run `work` (one frame: one GPU submission, so nothing finer to report), printing a line to
/// stderr every 10 s while it runs, so that a frame of minutes on a loaded software adapter
/// does not look hung.
fn with_progress<T>(work: impl FnOnce() -> T) -> T {
    let (done, wait) = std::sync::mpsc::channel::<()>();
    std::thread::scope(|s| {
        s.spawn(move || {
            let t = Instant::now();
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                wait.recv_timeout(std::time::Duration::from_secs(10))
            {
                err_line!(
                    "  ... the frame is running: {:.0} s",
                    t.elapsed().as_secs_f64()
                );
            }
        });
        let out = work();
        let _ = done.send(());
        out
    })
}

/// The thread opening the adapter while the inputs are checked, waited for however `run` ends:
/// a process that exits while lavapipe's LLVM is being loaded aborts ("LLVM ERROR:
/// inconsistency in registered CommandLine options", seen once in the suite on a bad input)
/// instead of ending with the input's exit status.
struct Opening(Option<std::thread::JoinHandle<Result<Arc<GpuContext>, Failure>>>);

impl Drop for Opening {
    fn drop(&mut self) {
        if let Some(thread) = self.0.take() {
            let _ = thread.join();
        }
    }
}

fn run(args: &Args) -> Result<u8, Failure> {
    if let Some(dir) = &args.eval {
        return evaluate(args, dir);
    }
    if args.scenes.is_empty() && !args.info && !args.check {
        return Err(Failure {
            status: 2,
            message: "no scene given (try --help)".into(),
        });
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(Failure {
            status: 2,
            message: format!("--out {} is a file, not a folder", args.out.display()),
        });
    }
    // A run opens the adapter while it reads the weights and scenes, and where the adapter
    // compiles at first use its helpers start on the pipelines the last run asked for (about
    // 0.2 s earlier than the engine's build would start them; a cold start is compile-bound).
    let mut opening = Opening((!args.info && !args.check).then(|| {
        let (adapter, wait) = (args.adapter.clone(), args.wait_limit);
        std::thread::spawn(move || {
            let ctx = open_context_for(&adapter, wait)?;
            ctx.compile_remembered_ahead();
            Ok::<_, Failure>(ctx)
        })
    }));
    let path = weights_for(args, lidar_scenes(args)?);
    check_output_names(args, &path)?;
    let weights = Weights::open(&path).map_err(bad_input)?;
    let cfg = &weights.config;
    // Every scene is read and checked against the model before an engine is built.
    let mut failed: Vec<(PathBuf, Failure)> = Vec::new();
    let mut ready = Vec::new();
    for p in &args.scenes {
        match Scene::open(p).and_then(|s| check_scene(cfg, &s)) {
            Ok(_) => ready.push(p.clone()),
            Err(e) => {
                let f = bad_input(e);
                err_line!("cobevmoe-infer: {}", about(p, &f.message));
                failed.push((p.clone(), f));
            }
        }
    }
    if ready.is_empty() && !args.info && !args.check {
        return Ok(summary(args.scenes.len(), &failed));
    }
    if !args.info && !args.check {
        prepare_out(&args.out)?;
    }
    let ctx = match opening.0.take() {
        Some(thread) => thread.join().map_err(|_| Failure {
            status: 1,
            message: "opening the adapter failed".into(),
        })??,
        None => open_context(args)?,
    };
    if let Some(w) = ctx.tuner().take_warning() {
        err_line!("warning: {w}");
    }
    out_line!(
        "{}",
        if args.info {
            ctx.report()
        } else {
            format!("adapter: {}", ctx.adapter_description())
        }
    );
    out_line!(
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
    out_line!("model identity: {}", weights.identity);
    out_line!(
        "engine: cobevmoe {}, output format {}",
        env!("CARGO_PKG_VERSION"),
        cobevmoe::output::FORMAT_VERSION
    );
    if args.info {
        out_line!("{}", ctx.tuner().report());
        let text = serde_json::to_string_pretty(cfg).unwrap_or_else(|e| e.to_string());
        out_line!("model config:\n{text}");
        // Every tensor, as a run would check it: --info on a broken file says so.
        cobevmoe::model::ModelWeights::load(&weights).map_err(bad_input)?;
        out_line!("weights: every tensor present, shaped as the config says, finite");
        skipped_note("--info", ready.len());
        return Ok(summary(args.scenes.len(), &failed));
    }
    let t = Instant::now();
    let mut engine = Engine::new(ctx.clone(), &weights).map_err(bad_input)?;
    out_line!(
        "engine: built in {:.0} ms, {} dispatches per frame, CoMoE + FusionModule {}",
        ms(t),
        engine.dispatches_per_frame(),
        if engine.has_comoe() {
            "on"
        } else {
            "off (plain CoBEVT)"
        }
    );
    if let Some(w) = ctx.tuner().take_warning() {
        err_line!("warning: {w}");
    }
    if args.check {
        skipped_note("--check", ready.len());
        return self_check(&mut engine, &weights);
    }
    if args.diagnostics && !engine.has_comoe() {
        out_line!("note: --diagnostics asks for the experts, and this model has no CoMoE stage");
    }
    let options = RunOptions {
        dump: args.dump,
        diagnostics: args.diagnostics,
        probabilities: true,
    };
    let total = ready.len();
    for (i, scene_path) in ready.iter().enumerate() {
        out_line!("[{}/{total}] {}", i + 1, scene_path.display());
        if let Err(f) = one_scene(&mut engine, args, options, scene_path) {
            err_line!("cobevmoe-infer: {}", about(scene_path, &f.message));
            failed.push((scene_path.clone(), f));
        }
    }
    // The driver compiled at the first frames: keep its pipeline cache for the next start.
    ctx.save_caches();
    if let Some(w) = ctx.tuner().take_warning() {
        err_line!("warning: {w}");
    }
    Ok(summary(args.scenes.len(), &failed))
}

/// `--eval DIR`: every scene of the folder against its ground truth, a progress line per scene
/// (one line overwritten on a terminal), the table of mean IoU at the end, `--json` if asked.
/// A scene that cannot be read or run is reported and skipped; the exit status is the worst
/// over the scenes, as for a plain run.
fn evaluate(args: &Args, dir: &Path) -> Result<u8, Failure> {
    use cobevmoe::eval::{scene_files, EvalOptions, Evaluation, SceneScore, Skipped};
    use std::io::{IsTerminal, Write};
    let files = scene_files(dir).map_err(bad_input)?;
    // A folder of LiDAR scenes takes the LiDAR model (by its first readable scene).
    let lidar = args.weights.is_none()
        && files
            .iter()
            .find_map(|f| Scene::open(f).ok())
            .is_some_and(|s| s.points.is_some());
    let path = weights_for(args, lidar);
    if let Some(json) = &args.json {
        if json.is_dir() {
            return Err(Failure {
                status: 2,
                message: format!("--json {} is a folder, not a file", json.display()),
            });
        }
    }
    let weights = Weights::open(&path).map_err(bad_input)?;
    let ctx = open_context(args)?;
    out_line!("adapter: {}", ctx.adapter_description());
    let mut engine = Engine::new(ctx, &weights).map_err(bad_input)?;
    let options = EvalOptions {
        agents: args.agents,
        pose_noise: args.pose_noise,
        seed: args.seed,
        message_encoding: args.message_encoding,
    };
    out_line!(
        "eval: {} scene files in {}, model {}; agents {}, pose noise {}{}",
        files.len(),
        dir.display(),
        path.display(),
        options
            .agents
            .map_or("all".to_string(), |k| format!("the first {k}")),
        options
            .pose_noise
            .map_or("none".to_string(), |(m, d)| format!(
                "{m} m, {d} degrees (seed {})",
                options.seed
            )),
        options.message_encoding.map_or(String::new(), |e| format!(
            "; collaborators' maps through {e} messages"
        )),
    );
    let mut evaluation = Evaluation::new(options);
    let mut status = 0u8;
    let tty = std::io::stderr().is_terminal();
    let t = Instant::now();
    let run_options = RunOptions {
        dump: false,
        diagnostics: false,
        probabilities: false,
    };
    for (i, file) in files.iter().enumerate() {
        let name = file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let scored = (|| -> Result<SceneScore, Failure> {
            let scene = Scene::open(file).map_err(bad_input)?;
            if scene.gt_dynamic.is_none() && scene.gt_static.is_none() && scene.gt_boxes.is_none() {
                return Err(Failure {
                    status: 2,
                    message:
                        "no ground truth to score against (gt_dynamic, gt_static, or gt_boxes)"
                            .into(),
                });
            }
            let (scene, noise) = options.apply(&scene, &name).map_err(bad_input)?;
            let scene = match options.message_encoding {
                Some(e) => cobevmoe::eval::through_messages(&mut engine, &scene, e)
                    .map_err(engine_failure)?,
                None => scene,
            };
            check_scene(engine.config(), &scene).map_err(bad_input)?;
            let frame = engine.run(&scene, run_options).map_err(engine_failure)?;
            let boxes = match (
                frame.detections,
                &scene.gt_boxes,
                engine.config().detection_params(),
            ) {
                (Some(d), Some(t), Some(p)) => {
                    Some((d, cobevmoe::detection::countable_truth(&p, t)))
                }
                _ => None,
            };
            Ok(SceneScore {
                name: name.clone(),
                agents_used: frame.kept.len(),
                iou: frame.iou.unwrap_or_default(),
                boxes,
                noise: options.pose_noise.map(|_| noise),
            })
        })();
        match scored {
            Ok(s) => evaluation.scored.push(s),
            Err(f) => {
                if tty {
                    err_line!();
                }
                err_line!("cobevmoe-infer: skipped {}", about(file, &f.message));
                status = status.max(f.status);
                evaluation.skipped.push(Skipped {
                    name: name.clone(),
                    reason: f.message,
                });
            }
        }
        let m = evaluation.mean();
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        let done = i + 1;
        let width = 24;
        let fill = width * done / files.len();
        let figures = match (lidar, evaluation.ap()) {
            (true, Some(ap)) => format!("AP@0.3 {} @0.5 {} @0.7 {}", f(ap[0]), f(ap[1]), f(ap[2])),
            (true, None) => "AP -".to_string(),
            _ => format!(
                "mean vehicle {} road {} lane {}",
                f(m.vehicle),
                f(m.road),
                f(m.lane)
            ),
        };
        let line = format!(
            "[{}{}] {done}/{} {:.1} s/scene, {figures}",
            "#".repeat(fill),
            ".".repeat(width - fill),
            files.len(),
            t.elapsed().as_secs_f64() / done as f64,
        );
        if tty {
            err_text!("\r{line}");
            let _ = std::io::stderr().flush();
        } else {
            err_line!("{line}");
        }
    }
    if tty {
        err_line!();
    }
    let m = evaluation.mean();
    let f = |v: Option<f64>| v.map_or("     -".into(), |v| format!("{v:6.3}"));
    if let Some(ap) = evaluation.ap() {
        out_line!("| scenes scored | AP@0.3 | AP@0.5 | AP@0.7 |");
        out_line!("|---------------|--------|--------|--------|");
        out_line!(
            "| {:13} | {} | {} | {} |",
            evaluation.scored.len(),
            f(ap[0]),
            f(ap[1]),
            f(ap[2])
        );
    } else {
        out_line!("| scenes scored | vehicle | road   | lane   |");
        out_line!("|---------------|---------|--------|--------|");
        out_line!(
            "| {:13} | {}  | {} | {} |",
            evaluation.scored.len(),
            f(m.vehicle),
            f(m.road),
            f(m.lane)
        );
    }
    if !evaluation.skipped.is_empty() {
        out_line!(
            "skipped {} of {} scenes:",
            evaluation.skipped.len(),
            files.len()
        );
        for s in &evaluation.skipped {
            out_line!("  {}: {}", s.name, s.reason);
        }
    }
    out_line!(
        "time: {:.1} s for {} scenes",
        t.elapsed().as_secs_f64(),
        files.len()
    );
    if let Some(json) = &args.json {
        if let Some(parent) = json.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| Failure {
                status: 1,
                message: format!("--json {}: cannot make its folder: {e}", json.display()),
            })?;
        }
        write_together(&[(json.clone(), evaluation.to_json().into_bytes())])
            .map_err(engine_failure)?;
        out_line!("wrote {}", json.display());
    }
    Ok(status)
}

/// The closing lines of a run over several scenes, and the exit status: the worst of them.
fn summary(total: usize, failed: &[(PathBuf, Failure)]) -> u8 {
    if failed.is_empty() {
        if total > 1 {
            out_line!("done: all {total} scenes written");
        }
        return 0;
    }
    out_line!(
        "done: {} of {total} scenes written, {} failed:",
        total - failed.len(),
        failed.len()
    );
    for (p, f) in failed {
        out_line!("  {}", about(p, &f.message));
    }
    failed.iter().map(|(_, f)| f.status).max().unwrap_or(0)
}

fn one_scene(
    engine: &mut Engine,
    args: &Args,
    options: RunOptions,
    path: &Path,
) -> Result<(), Failure> {
    let scene = Scene::open(path).map_err(bad_input)?;
    if args.encode {
        return encode_to_features(engine, args, path, &scene);
    }
    let t = Instant::now();
    let frame = with_progress(|| engine.run(&scene, options)).map_err(engine_failure)?;
    let wall = ms(t);
    report(
        &frame,
        &scene,
        wall,
        engine
            .config()
            .encoder
            .as_ref()
            .map(|e| (e.image_height, e.image_width)),
    );
    // Measured, not guessed from a slow first frame: the time the context spent compiling.
    let compiled = engine.context().compile_time().as_secs_f64();
    let ahead = engine.context().compiled_ahead();
    let first = first_frame();
    if first && ahead.compiled > 0 {
        out_line!(
            "  (the engine's build compiled {} of its {} kernels on helper devices before this \
             frame, {:.1} s of their time: the adapter compiles each at its first use; Mesa \
             keeps them in its shader cache for later runs)",
            ahead.compiled,
            engine.context().pipeline_count(),
            ahead.seconds
        );
    } else if first && compiled > 2.0 {
        out_line!(
            "  (compiling the engine's {} kernels took {compiled:.1} s of this run, loading \
             included: the adapter compiles each on first use; Mesa keeps them in its shader \
             cache for later runs)",
            engine.context().pipeline_count()
        );
    }
    let cfg = engine.config();
    // The names check_output_names vetted: the output file, then the pictures.
    let names = output_files(path, args);
    // Everything is prepared in memory, then written as one: the whole set or nothing.
    let mut files = vec![(
        args.out.join(&names[0]),
        output_bytes(&frame, cfg, engine.identity()).map_err(engine_failure)?,
    )];
    if args.png {
        let picture = match &cfg.lidar {
            Some(l) => detection_png(&frame, &scene, l.lidar_range),
            None => segmentation_png(&frame, &scene, cfg.metres_per_cell() * cfg.height() as f64),
        };
        files.push((args.out.join(&names[1]), picture.map_err(engine_failure)?));
        if frame.diagnostics.is_some() {
            files.push((
                args.out.join(&names[2]),
                diagnostics_png(&frame, cfg.height(), cfg.width()).map_err(engine_failure)?,
            ));
        }
    }
    write_together(&files).map_err(engine_failure)?;
    for (p, _) in &files {
        out_line!("  wrote {}", p.display());
    }
    Ok(())
}

/// `--encode`: the scene's agents through the camera encoder, written as a BEV-feature scene.
fn encode_to_features(
    engine: &mut Engine,
    args: &Args,
    path: &Path,
    scene: &Scene,
) -> Result<(), Failure> {
    let Some(cams) = scene.cameras.as_ref() else {
        return Err(Failure {
            status: 2,
            message: "--encode takes camera scenes, and this one holds BEV features already".into(),
        });
    };
    let t = Instant::now();
    let maps = engine.encode(cams).map_err(engine_failure)?;
    let c = engine.config();
    let shape = [cams.shape[0], c.channels(), c.height(), c.width()];
    let mut features = Scene::new(maps, shape, scene.placement.clone()).map_err(engine_failure)?;
    features.gt_dynamic = scene.gt_dynamic.clone();
    features.gt_static = scene.gt_static.clone();
    let bytes = features.to_bytes().map_err(engine_failure)?;
    let target = args.out.join(&output_files(path, args)[0]);
    write_together(&[(target.clone(), bytes)]).map_err(engine_failure)?;
    out_line!(
        "  encoded {} agents in {:.0} ms; wrote {}",
        shape[0],
        ms(t),
        target.display()
    );
    Ok(())
}

fn report(frame: &Frame, scene: &Scene, wall: f64, model_image: Option<(usize, usize)>) {
    out_line!(
        "  agents: {} in the scene, slots hold {:?}",
        scene.agents(),
        frame.kept
    );
    if let Some(c) = &scene.cameras {
        let [_, m, h, w] = c.shape;
        let resized = match model_image {
            Some(size) if size != (h, w) => format!(
                "; resized to the model's {} x {} (fidelity is defined at the model's size)",
                size.0, size.1
            ),
            _ => String::new(),
        };
        out_line!(
            "  cameras: {m} images of {h} x {w} per agent, encoded for the {} kept{resized}",
            frame.kept.len()
        );
    }
    for (i, why) in &frame.dropped {
        out_line!("  dropped agent {i}: {why}");
    }
    if let Some(g) = &frame.gate {
        let g: Vec<String> = g.iter().map(|a| format!("{a:.3}")).collect();
        out_line!("  gate: [{}]", g.join(", "));
    }
    if let Some(v) = &frame.se_weights {
        let v: Vec<String> = v.iter().map(|a| format!("{a:.3}")).collect();
        out_line!("  SE weights (slot maps, then F_res): [{}]", v.join(", "));
    }
    if frame.stage_ms.is_empty() {
        out_line!("  time: {wall:.1} ms (the adapter has no GPU timestamps)");
    } else {
        let stages: Vec<String> = frame
            .stage_ms
            .iter()
            .map(|(s, t)| format!("{s} {t:.1} ms"))
            .collect();
        out_line!("  time: {wall:.1} ms wall; GPU {}", stages.join(", "));
    }
    if let Some(d) = &frame.detections {
        let best = d
            .scores
            .first()
            .map_or(String::new(), |s| format!(", best score {s:.3}"));
        out_line!("  detections: {} boxes{best}", d.boxes.len());
    }
    if let (Some(ap), Some(truth)) = (&frame.ap, &scene.gt_boxes) {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        out_line!(
            "  AP against {} truth boxes: @0.3 {}, @0.5 {}, @0.7 {}",
            truth.len(),
            f(ap[0]),
            f(ap[1]),
            f(ap[2])
        );
    }
    if let Some(p) = &scene.points {
        let counts: Vec<String> = (0..p.agents())
            .map(|i| (p.offsets[i + 1] - p.offsets[i]).to_string())
            .collect();
        out_line!("  points: [{}] per agent", counts.join(", "));
    }
    if let Some(iou) = &frame.iou {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        out_line!(
            "  IoU: vehicle {}, road {}, lane {}",
            f(iou.vehicle),
            f(iou.road),
            f(iou.lane)
        );
    }
    if let Some(d) = &frame.diagnostics {
        out_line!("  diagnostics: PCD {:.4}, DEML {:.4}", d.pcd, d.deml);
    }
}

/// `--check`: the library's self-check (SwapFusion on seeded maps against the CPU reference).
fn self_check(engine: &mut Engine, weights: &Weights) -> Result<u8, Failure> {
    let c = engine.self_check(weights).map_err(engine_failure)?;
    out_line!("fusion frame: {:.1} ms", c.gpu_ms);
    out_line!("CPU reference: {:.1} ms", c.reference_ms);
    out_line!("{}: max |GPU - CPU| = {:.2e}", c.checked, c.max_abs_diff);
    if c.max_abs_diff > c.tolerance {
        return Err(Failure {
            status: 1,
            message: format!(
                "self-check failed: {} differs from the CPU reference by {} (tolerance {})",
                c.checked, c.max_abs_diff, c.tolerance
            ),
        });
    }
    out_line!(
        "self-check passed: {} within {:.0e} of the CPU reference (the other stages are held to the PyTorch goldens by cargo test)",
        c.checked,
        c.tolerance
    );
    Ok(0)
}

/// True once per process: for the note on the first frame's compile time.
fn first_frame() -> bool {
    static SEEN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    !SEEN.swap(true, std::sync::atomic::Ordering::Relaxed)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
