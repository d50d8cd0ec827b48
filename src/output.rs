//! The per-scene output file (REFERENCE.md section 9), written whole or not at all.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::Dtype;

use crate::engine::Frame;
use crate::error::{Error, Result};
use crate::model::ModelConfig;

/// `<stem>.out.safetensors` for a scene path: `drive/three_cars.scene.bin` -> `three_cars`.
pub fn output_name(scene: &Path) -> String {
    let name = scene
        .file_name()
        .map_or("scene".into(), |n| n.to_string_lossy().into_owned());
    let stem = name.strip_suffix(".bin").unwrap_or(&name);
    let stem = stem.strip_suffix(".scene").unwrap_or(stem);
    format!("{stem}.out.safetensors")
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

/// The output file's bytes: what the frame carries, under the interface's names.
pub fn output_bytes(frame: &Frame, config: &ModelConfig) -> Result<Vec<u8>> {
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
    let views = t
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::Gpu {
            what: "packing the output".into(),
            reason: e.to_string(),
        })?;
    let dropped: Vec<String> = frame
        .dropped
        .iter()
        .map(|(i, why)| format!("{i}: {why}"))
        .collect();
    let meta = HashMap::from([
        ("kept".to_string(), format!("{:?}", frame.kept)),
        ("dropped".to_string(), format!("{dropped:?}")),
    ]);
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::Gpu {
        what: "packing the output".into(),
        reason: e.to_string(),
    })
}

/// Write `bytes` to `path` atomically: a temporary file beside it, synced, then renamed, so a
/// reader never sees half a file and a failure leaves nothing behind.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.display().to_string(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp: PathBuf = dir.join(format!(
        ".{}.partial-{}",
        path.file_name()
            .map_or("out".into(), |n| n.to_string_lossy().into_owned()),
        std::process::id()
    ));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    Ok(())
}
