//! Shared test support: one GPU context per test binary (lavapipe compiles each pipeline once),
//! seeded random data, tolerance checks and a writer of random-weight model files.
#![allow(dead_code)]

use std::sync::{Arc, OnceLock};

pub mod goldens;
pub mod kernel_cases;

use cobevmoe::model::swap_fusion::tensor_specs;
use cobevmoe::model::ModelConfig;
use cobevmoe::ops::attention::{AttentionShape, Partition};
use cobevmoe::{AdapterChoice, GpuContext};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// A path inside the repository.
pub fn repo(p: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Run the command-line tool with `args`.
pub fn infer(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_cobevmoe-infer"))
        .args(args)
        .env("COBEVMOE_TUNE", "rule")
        .output()
        .expect("the binary runs")
}

/// A fresh path under the temporary folder (nothing there yet).
pub fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("cobevmoe-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_file(&d);
    d
}

/// A command's standard output and error together.
pub fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A file of `tests/golden/` (written by `tools/regenerate.py`).
pub fn golden(name: &str) -> std::path::PathBuf {
    repo("tests/golden").join(name)
}

/// The bytes of a golden case's expected tensors.
pub fn expected(case: &str) -> Vec<u8> {
    let path = golden(&format!("{case}.expected.safetensors"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// An f32 tensor of a safetensors file's bytes, by name.
pub fn tensor_f32(bytes: &[u8], name: &str) -> Vec<f32> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let t = st
        .tensor(name)
        .unwrap_or_else(|e| panic!("tensor {name}: {e}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
    bytemuck::pod_collect_to_vec(t.data())
}

/// The golden scenes of the tiny model (`tools/regenerate.py` writes them).
pub const TINY_CASES: [&str; 5] = [
    "tiny_ego_only",
    "tiny_rot30",
    "tiny_rot90_135_edge",
    "tiny_five_agents",
    "tiny_transforms_padded",
];

/// A frame of `scene` with every intermediate read back (`RunOptions::dump`).
pub fn run_dumped(engine: &mut cobevmoe::Engine, scene: &cobevmoe::Scene) -> cobevmoe::Frame {
    let options = cobevmoe::RunOptions {
        dump: true,
        ..Default::default()
    };
    engine.run(scene, options).unwrap()
}

pub fn ctx() -> Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        // The profile's fixed choices: the suite's timings and compiles stay what they were;
        // tests/tuning.rs exercises the measured choice on contexts of its own.
        let ctx = GpuContext::with_options(cobevmoe::gpu::ContextOptions {
            adapter: AdapterChoice::Auto,
            tuning: Some(cobevmoe::gpu::TuningOptions::rule()),
            // No compile-ahead helpers: tests run side by side on the suite's cores already.
            compile_helpers: Some(0),
            ..Default::default()
        })
        .expect("a GPU adapter (install mesa-vulkan-drivers)");
        eprintln!("adapter: {}", ctx.adapter_description());
        Arc::new(ctx)
    })
    .clone()
}

/// A context of its own whose `op` runs the first of `kernels` a problem lists (the rule's
/// choice otherwise), without compile-ahead helpers.
pub fn forced_ctx(op: &str, kernels: &[&str]) -> Arc<GpuContext> {
    let force = kernels
        .iter()
        .map(|k| (op.to_string(), k.to_string()))
        .collect();
    let ctx = GpuContext::with_options(cobevmoe::gpu::ContextOptions {
        tuning: Some(cobevmoe::gpu::TuningOptions {
            force,
            ..cobevmoe::gpu::TuningOptions::rule()
        }),
        compile_helpers: Some(0),
        ..Default::default()
    })
    .expect("a GPU adapter (install mesa-vulkan-drivers)");
    Arc::new(ctx)
}

/// How many problems of `ctx` ran `kernel` because it was forced.
pub fn forced_runs(ctx: &GpuContext, kernel: &str) -> usize {
    ctx.tuner()
        .used()
        .iter()
        .filter(|(_, k, o)| k == kernel && *o == cobevmoe::gpu::tuning::Origin::Forced)
        .count()
}

/// A context with SHADER_F16 and subgroups switched off, for the fallback paths.
pub fn fallback_ctx() -> Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        let ctx = GpuContext::with_options(cobevmoe::gpu::ContextOptions {
            allow_f16: false,
            allow_subgroups: false,
            tuning: Some(cobevmoe::gpu::TuningOptions::rule()),
            ..Default::default()
        })
        .expect("a GPU adapter (install mesa-vulkan-drivers)");
        assert!(!ctx.has_f16() && !ctx.has_subgroups());
        Arc::new(ctx)
    })
    .clone()
}

pub fn rng(seed: u64) -> SmallRng {
    SmallRng::seed_from_u64(seed)
}

pub fn uniform(rng: &mut SmallRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// `n` uniform values rounded to f16: their bits, and the values the GPU reads from them.
pub fn uniform_f16(rng: &mut SmallRng, n: usize, scale: f32) -> (Vec<u16>, Vec<f32>) {
    let bits: Vec<u16> = uniform(rng, n, scale)
        .iter()
        .map(|&v| half::f16::from_f32(v).to_bits())
        .collect();
    let values = bits
        .iter()
        .map(|&b| half::f16::from_bits(b).to_f32())
        .collect();
    (bits, values)
}

/// A features scene of the tiny model (`tests/golden/tiny.safetensors`: 32 channels, 16 x 16)
/// with `agents` at random poses in range, but for a fifth one far away (dropped).
pub fn tiny_scene(r: &mut SmallRng, agents: usize) -> cobevmoe::Scene {
    let poses = (0..agents)
        .map(|i| {
            let far = if i == 4 { 120.0 } else { 0.0 };
            [
                r.random_range(-30.0..30.0) + far,
                r.random_range(-30.0..30.0),
                0.0,
                0.0,
                r.random_range(-180.0..180.0),
                0.0,
            ]
        })
        .collect();
    cobevmoe::Scene::new(
        uniform(r, agents * 32 * 16 * 16, 1.0),
        [agents, 32, 16, 16],
        cobevmoe::Placement::Poses(poses),
    )
    .unwrap()
}

/// Largest absolute difference; panics with the first offending index when above `tol`.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        // NaN counts as the worst possible difference.
        let d = if (g - w).is_nan() {
            f32::INFINITY
        } else {
            (g - w).abs()
        };
        if d > worst.1 {
            worst = (i, d);
        }
    }
    eprintln!("{what}: max |diff| {:.3e} (tolerance {tol:.0e})", worst.1);
    assert!(
        worst.1 <= tol,
        "{what}: max |diff| {} at {} (got {}, want {}), tolerance {tol}",
        worst.1,
        worst.0,
        got[worst.0],
        want[worst.0]
    );
}

/// [`assert_close`] over `want`'s length, the values beyond it (channels padded to a multiple
/// of 4 in `got`) exactly zero.
pub fn assert_close_padded(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_close(what, &got[..want.len()], want, tol);
    assert!(
        got[want.len()..].iter().all(|&v| v == 0.0),
        "{what}: padding channels are zero"
    );
}

pub fn config(
    c: usize,
    hw: usize,
    slots: usize,
    depth: usize,
    window: usize,
    dim_head: usize,
    mlp: usize,
) -> ModelConfig {
    let json = serde_json::json!({
        "max_cav": slots,
        "bev_shape": [hw, hw],
        "fax_fusion": {
            "input_dim": c, "mlp_dim": mlp, "agent_size": slots, "window_size": window,
            "dim_head": dim_head, "depth": depth, "mask": true
        },
        "com_range": 70.0,
        "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": true},
        "decoder": {"input_dim": c, "num_layer": 1, "num_ch_dec": [8]},
        "seg_head_dim": 8,
        "target": "dynamic",
        "output_class": 2
    });
    ModelConfig::from_json(&json.to_string()).unwrap()
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    F32,
    F16,
}

/// A safetensors model with random weights of PyTorch-like scale for `config`. `edit` may change
/// or drop tensors before writing (for the bad-weights tests).
pub fn random_model_with(
    config: &ModelConfig,
    seed: u64,
    storage: Storage,
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>),
) -> Vec<u8> {
    let mut rng = rng(seed);
    let mut tensors = Vec::new();
    for spec in tensor_specs(config, "fusion_net.") {
        let n: usize = spec.shape.iter().product();
        if spec.index {
            let w = config.fax_fusion.window_size;
            let shape = AttentionShape {
                agents: config.slots(),
                height: config.height(),
                width: config.width(),
                window: w,
                heads: config.heads(),
                dim_head: config.fax_fusion.dim_head,
                partition: Partition::Window,
            };
            let t = shape.tokens_per_group();
            let idx: Vec<i64> = (0..t * t)
                .map(|k| shape.relative_index(k / t, k % t) as i64)
                .collect();
            tensors.push((
                spec.name,
                safetensors::Dtype::I64,
                spec.shape,
                bytemuck::cast_slice(&idx).to_vec(),
            ));
            continue;
        }
        let values: Vec<f32> =
            if spec.name.ends_with("norm.weight") || spec.name.ends_with("mlp_head.2.weight") {
                (0..n).map(|_| 1.0 + rng.random_range(-0.3..0.3)).collect()
            } else if spec.shape.len() == 2 && !spec.name.contains("bias_table") {
                let bound = 1.0 / (spec.shape[1] as f32).sqrt();
                uniform(&mut rng, n, bound)
            } else {
                uniform(&mut rng, n, 0.5)
            };
        let (dtype, bytes) = match storage {
            Storage::F32 => (
                safetensors::Dtype::F32,
                bytemuck::cast_slice(&values).to_vec(),
            ),
            Storage::F16 => {
                let h: Vec<u16> = values
                    .iter()
                    .map(|&v| half::f16::from_f32(v).to_bits())
                    .collect();
                (safetensors::Dtype::F16, bytemuck::cast_slice(&h).to_vec())
            }
        };
        tensors.push((spec.name, dtype, spec.shape, bytes));
    }
    // A one-stage decoder (c -> 8 channels) and the dynamic head, from the config above.
    let c = config.channels();
    let mut float = |name: String, shape: Vec<usize>, lo: f32, hi: f32| {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
        tensors.push((
            name,
            safetensors::Dtype::F32,
            shape,
            bytemuck::cast_slice(&v).to_vec(),
        ));
    };
    for (k, cin) in [(0, c), (3, 8)] {
        let a = (6.0 / (cin * 9) as f32).sqrt();
        float(
            format!("decoder.decoder.{k}.weight"),
            vec![8, cin, 3, 3],
            -a,
            a,
        );
        float(format!("decoder.decoder.{k}.bias"), vec![8], -0.1, 0.1);
        float(
            format!("decoder.decoder.{}.weight", k + 1),
            vec![8],
            0.7,
            1.3,
        );
        float(
            format!("decoder.decoder.{}.bias", k + 1),
            vec![8],
            -0.2,
            0.2,
        );
        float(
            format!("decoder.decoder.{}.running_mean", k + 1),
            vec![8],
            -0.2,
            0.2,
        );
        float(
            format!("decoder.decoder.{}.running_var", k + 1),
            vec![8],
            0.6,
            1.4,
        );
    }
    float(
        "seg_head.dynamic_head.weight".into(),
        vec![2, 8, 3, 3],
        -0.3,
        0.3,
    );
    float("seg_head.dynamic_head.bias".into(), vec![2], -0.1, 0.1);
    edit(&mut tensors);
    let meta = [("config".to_string(), serde_json::to_string(config).unwrap())];
    write_tensors(tensors, &meta)
}

/// A tensor to write or read back: name, dtype, shape, little-endian bytes.
pub type Tensor = cobevmoe::tensor_file::Tensor;

/// A safetensors file's bytes: the one writer of the tests (the runtime's own, deterministic).
pub fn write_tensors(tensors: Vec<Tensor>, meta: &[(String, String)]) -> Vec<u8> {
    cobevmoe::tensor_file::write(tensors, &meta.iter().cloned().collect())
}

/// A golden model file (`tests/golden/NAME`) with its tensors and its config changed: the one
/// way the tests make a bad or altered weights file.
pub fn edited_golden(
    name: &str,
    tensors: impl FnOnce(&mut Vec<Tensor>),
    config: impl FnOnce(&mut serde_json::Value),
) -> Vec<u8> {
    let (mut all, mut meta) = read_tensors(&std::fs::read(golden(name)).unwrap());
    tensors(&mut all);
    if let Some((_, v)) = meta.iter_mut().find(|(k, _)| k == "config") {
        let mut cfg: serde_json::Value = serde_json::from_str(v).unwrap();
        config(&mut cfg);
        *v = cfg.to_string();
    }
    write_tensors(all, &meta)
}

/// The tensors and metadata of a safetensors file, owned, for tests that edit a file.
pub fn read_tensors(bytes: &[u8]) -> (Vec<Tensor>, Vec<(String, String)>) {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let meta = meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    (tensors, meta)
}

pub fn random_model(config: &ModelConfig, seed: u64, storage: Storage) -> Vec<u8> {
    random_model_with(config, seed, storage, |_| {})
}

/// A [L, H, W] mask: slots below `real` are present (slot 0 fully, others with some cells cut
/// off, as an ROI mask does at the edge of the ego map); the rest are padding.
pub fn agent_mask(rng: &mut SmallRng, slots: usize, hw: usize, real: usize) -> Vec<f32> {
    let mut mask = vec![0.0f32; slots * hw];
    for l in 0..real {
        for p in 0..hw {
            mask[l * hw + p] = if l == 0 || rng.random_bool(0.75) {
                1.0
            } else {
                0.0
            };
        }
    }
    mask
}

/// The tiny camera model: `tests/golden/tiny_camera.safetensors` with the default model's
/// ResNet34 put back (tools/camera_goldens.py borrows it: ResNet's weights do not depend on
/// the image size, and its 87 MB of f32 would not be a small golden).
pub fn tiny_camera_weights() -> cobevmoe::model::Weights {
    cobevmoe::model::Weights::from_bytes(&tiny_camera_bytes()).unwrap()
}

/// [`tiny_camera_weights`] as a file's bytes.
pub fn tiny_camera_bytes() -> Vec<u8> {
    let (mut tensors, meta) =
        read_tensors(&std::fs::read(golden("tiny_camera.safetensors")).unwrap());
    let (default, _) = read_tensors(&std::fs::read(repo(cobevmoe::SEEDED_OPV2V_MODEL)).unwrap());
    tensors.extend(
        default
            .into_iter()
            .filter(|t| t.0.starts_with("encoder.encoder.")),
    );
    write_tensors(tensors, &meta)
}

/// A 1-D GPU tensor holding `data` (a kernel case's input; `view` gives it a shape).
#[allow(dead_code)]
pub fn upload<T: bytemuck::Pod>(ctx: &GpuContext, name: &str, data: &[T]) -> cobevmoe::gpu::Tensor {
    ctx.tensor_from(name, &[std::mem::size_of_val(data) / 4], data)
}

/// A zeroed 1-D GPU tensor of `n` values.
#[allow(dead_code)]
pub fn zeros(ctx: &GpuContext, name: &str, n: usize) -> cobevmoe::gpu::Tensor {
    ctx.tensor(name, &[n])
}
