//! The per-scene output file (docs/numerics.md section 9), written whole or not at all.

use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::Dtype;

use crate::engine::Frame;
use crate::error::{Error, Result};
use crate::model::weights::ModelIdentity;
use crate::model::ModelConfig;

/// The output file format's version, in every output's metadata (`format`): raised when a
/// tensor's name, shape or meaning changes.
pub const FORMAT_VERSION: &str = "cobevmoe-output 1";

/// `<stem>.out.safetensors` for a scene path: `drive/three_cars.scene.bin` -> `three_cars`,
/// `drive/.bin` -> `scene` (never a hidden name).
pub fn output_name(scene: &Path) -> String {
    let name = scene
        .file_name()
        .map_or("scene".into(), |n| n.to_string_lossy().into_owned());
    let stem = name.strip_suffix(".bin").unwrap_or(&name);
    let stem = stem.strip_suffix(".scene").unwrap_or(stem);
    // Never a hidden file: `.bin` or `.x.scene.bin` would start the output's name with a dot.
    let stem = stem.trim_start_matches('.');
    let stem = if stem.is_empty() { "scene" } else { stem };
    format!("{stem}.out.safetensors")
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

/// The output file's bytes: what the frame carries, under the interface's names, and in its
/// metadata the model that made it (name, fingerprint, training), the engine's version and the
/// format's.
pub fn output_bytes(frame: &Frame, config: &ModelConfig, model: &ModelIdentity) -> Result<Vec<u8>> {
    let (l, c, h, w) = (
        config.slots(),
        config.channels(),
        config.height(),
        config.width(),
    );
    let mut t: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![(
        "fused".into(),
        Dtype::F32,
        vec![c, h, w],
        f32_bytes(&frame.fused),
    )];
    for s in &frame.segmentation {
        if let Some(p) = &s.prob {
            t.push((
                format!("{}_prob", s.name),
                Dtype::F32,
                vec![s.classes, s.size, s.size],
                f32_bytes(p),
            ));
        }
        t.push((
            format!("{}_map", s.name),
            Dtype::U8,
            vec![s.size, s.size],
            s.map.clone(),
        ));
    }
    if let Some(g) = &frame.gate {
        t.push(("gate".into(), Dtype::F32, vec![l], f32_bytes(g)));
    }
    if let Some(v) = &frame.se_weights {
        t.push(("se_weights".into(), Dtype::F32, vec![l + 1], f32_bytes(v)));
    }
    if let Some(v) = &frame.f_res {
        t.push(("f_res".into(), Dtype::F32, vec![c, h, w], f32_bytes(v)));
    }
    if let Some(v) = &frame.warped {
        t.push(("warped".into(), Dtype::F32, vec![l, c, h, w], f32_bytes(v)));
    }
    if let Some(v) = &frame.roi_mask {
        t.push(("roi_mask".into(), Dtype::F32, vec![l, h, w], f32_bytes(v)));
    }
    if let Some(v) = &frame.bev {
        let n = v.len() / (c * h * w);
        t.push(("bev".into(), Dtype::F32, vec![n, c, h, w], f32_bytes(v)));
    }
    if let (Some(code), Some(restored)) = (&frame.compressed, &frame.restored) {
        let n = restored.len() / (c * h * w);
        let small = code.len() / (n.max(1) * h * w);
        t.push((
            "compressed".into(),
            Dtype::F32,
            vec![n, small, h, w],
            f32_bytes(code),
        ));
        t.push((
            "restored".into(),
            Dtype::F32,
            vec![n, c, h, w],
            f32_bytes(restored),
        ));
    }
    if let (Some(v), true) = (&frame.f_c, frame.warped.is_some()) {
        t.push(("f_c".into(), Dtype::F32, vec![c, h, w], f32_bytes(v)));
    }
    if let Some(d) = &frame.diagnostics {
        let k = d.experts.len() / (c * h * w);
        t.push((
            "experts".into(),
            Dtype::F32,
            vec![k, c, h, w],
            f32_bytes(&d.experts),
        ));
        t.push((
            "pcd".into(),
            Dtype::F32,
            vec![1],
            f32_bytes(&[d.pcd as f32]),
        ));
        t.push((
            "deml".into(),
            Dtype::F32,
            vec![1],
            f32_bytes(&[d.deml as f32]),
        ));
    }
    if let Some(d) = &frame.detections {
        let boxes: Vec<f32> = d.boxes.iter().flatten().copied().collect();
        t.push((
            "boxes".into(),
            Dtype::F32,
            vec![d.boxes.len(), 7],
            f32_bytes(&boxes),
        ));
        t.push((
            "scores".into(),
            Dtype::F32,
            vec![d.scores.len()],
            f32_bytes(&d.scores),
        ));
    }
    if let (Some([cls, reg, dir]), Some(det)) = (&frame.head_maps, &config.detection) {
        let [a, r, b] = det.head_channels();
        t.push(("cls".into(), Dtype::F32, vec![a, h, w], f32_bytes(cls)));
        t.push(("reg".into(), Dtype::F32, vec![r, h, w], f32_bytes(reg)));
        t.push(("dir".into(), Dtype::F32, vec![b, h, w], f32_bytes(dir)));
    }
    if let (Some(v), Some(lidar)) = (&frame.pillars, &config.lidar) {
        let (nx, ny) = lidar.grid_size();
        let pc = lidar.pillar_channels();
        let n = v.len() / (pc * nx * ny);
        t.push((
            "pillars".into(),
            Dtype::F32,
            vec![n, pc, ny, nx],
            f32_bytes(v),
        ));
    }
    let dropped: Vec<String> = frame
        .dropped
        .iter()
        .map(|(i, why)| format!("{i}: {why}"))
        .collect();
    let mut meta = std::collections::BTreeMap::from([
        ("kept".to_string(), format!("{:?}", frame.kept)),
        ("dropped".to_string(), format!("{dropped:?}")),
        ("format".to_string(), FORMAT_VERSION.to_string()),
        (
            "engine".to_string(),
            format!("cobevmoe {}", env!("CARGO_PKG_VERSION")),
        ),
        ("model_fingerprint".to_string(), model.fingerprint.clone()),
    ]);
    if let Some(n) = &model.name {
        meta.insert("model".into(), n.clone());
    }
    if let Some(t) = &model.training {
        meta.insert("model_training".into(), t.clone());
    }
    if let Some(ap) = &frame.ap {
        let f = |v: &Option<f64>| v.map_or("null".into(), |v| format!("{v}"));
        meta.insert(
            "ap".into(),
            format!(
                "{{\"0.3\": {}, \"0.5\": {}, \"0.7\": {}}}",
                f(&ap[0]),
                f(&ap[1]),
                f(&ap[2])
            ),
        );
    }
    Ok(crate::tensor_file::write(t, &meta))
}

/// The temporary file beside `path` that its bytes go to first: a short name of its own (a
/// name built from the output's could pass the file system's limit where the output's does not).
fn partial_path(path: &Path, index: usize) -> PathBuf {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    dir.join(format!(".cobevmoe-partial-{}-{index}", std::process::id()))
}

/// Write several files as one: every one to its temporary file first, then all renamed into
/// place. If any step fails, the files of this call that were already in place and every
/// temporary file are removed: all of them are written or none (an older file at one of the
/// paths is replaced only when all succeed).
pub fn write_together(files: &[(PathBuf, Vec<u8>)]) -> Result<()> {
    let fail = |path: &Path, source| Error::Io {
        path: path.display().to_string(),
        source,
    };
    for (path, _) in files {
        if path.is_dir() {
            return Err(fail(
                path,
                std::io::Error::new(
                    std::io::ErrorKind::IsADirectory,
                    "a folder is in the way of this output file",
                ),
            ));
        }
    }
    let temps: Vec<PathBuf> = files
        .iter()
        .enumerate()
        .map(|(i, (p, _))| partial_path(p, i))
        .collect();
    let cleanup = |placed: &[PathBuf]| {
        temps.iter().chain(placed).for_each(|p| {
            let _ = std::fs::remove_file(p);
        })
    };
    for ((path, bytes), tmp) in files.iter().zip(&temps) {
        let written = (|| {
            // A leftover of a killed run with the same process id is replaced.
            let mut f = std::fs::File::create(tmp)?;
            f.write_all(bytes)?;
            f.sync_all()
        })();
        if let Err(e) = written {
            cleanup(&[]);
            return Err(fail(path, e));
        }
    }
    let mut placed = Vec::new();
    for ((path, _), tmp) in files.iter().zip(&temps) {
        if let Err(e) = std::fs::rename(tmp, path) {
            cleanup(&placed);
            return Err(fail(path, e));
        }
        placed.push(path.clone());
    }
    Ok(())
}
