//! The model config carried in the weights file's `config` metadata (REFERENCE.md section 9),
//! with the official CoBEVT argument names.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// SwapFusion arguments (`fax_fusion` in the official yaml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionConfig {
    pub input_dim: usize,
    pub mlp_dim: usize,
    pub agent_size: usize,
    pub window_size: usize,
    pub dim_head: usize,
    pub depth: usize,
    #[serde(default)]
    pub mask: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub max_cav: usize,
    pub fax_fusion: FusionConfig,
    /// BEV grid of every agent's feature map, [H, W] (our key: the official code takes it from
    /// the camera encoder, which this runtime does not run).
    pub bev_shape: [usize; 2],
    /// Everything else the file carries (sttf, decoder, heads, dmoe, com_range, ...), kept for
    /// the stages that read it.
    #[serde(flatten)]
    pub rest: serde_json::Map<String, serde_json::Value>,
}

impl ModelConfig {
    pub fn from_json(text: &str) -> Result<Self> {
        let config: ModelConfig = serde_json::from_str(text)
            .map_err(|e| Error::Config(format!("cannot read the config metadata: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    pub fn channels(&self) -> usize {
        self.fax_fusion.input_dim
    }
    pub fn height(&self) -> usize {
        self.bev_shape[0]
    }
    pub fn width(&self) -> usize {
        self.bev_shape[1]
    }
    pub fn slots(&self) -> usize {
        self.max_cav
    }
    pub fn heads(&self) -> usize {
        self.fax_fusion.input_dim / self.fax_fusion.dim_head
    }

    /// Metres per BEV cell: `sttf.resolution * sttf.downsample_rate` (0.390625 * 8 for OPV2V).
    pub fn metres_per_cell(&self) -> Result<f64> {
        let sttf = self
            .rest
            .get("sttf")
            .ok_or_else(|| Error::Config("no 'sttf' section".into()))?;
        let num = |k: &str| {
            sttf.get(k)
                .and_then(|v| v.as_f64())
                .ok_or_else(|| Error::Config(format!("sttf.{k} is missing or not a number")))
        };
        let cell = num("resolution")? * num("downsample_rate")?;
        if !(cell.is_finite() && cell > 0.0) {
            return Err(Error::Config(format!("sttf gives {cell} metres per cell")));
        }
        Ok(cell)
    }

    /// Whether the ROI mask is used (else every cell of a real slot counts).
    pub fn use_roi_mask(&self) -> bool {
        self.rest
            .get("sttf")
            .and_then(|s| s.get("use_roi_mask"))
            .and_then(|v| v.as_bool())
            .unwrap_or(true)
    }

    /// Communication range in metres (70 when the file does not say).
    pub fn com_range(&self) -> f64 {
        self.rest
            .get("com_range")
            .and_then(|v| v.as_f64())
            .unwrap_or(70.0)
    }

    /// Reject configs the kernels cannot run, naming the argument at fault.
    pub fn validate(&self) -> Result<()> {
        let f = &self.fax_fusion;
        let bad = |what: String| Err(Error::Config(what));
        if self.max_cav == 0 {
            return bad("max_cav must be at least 1".into());
        }
        if f.agent_size != self.max_cav {
            return bad(format!(
                "fax_fusion.agent_size ({}) must equal max_cav ({}): the bias table spans the slots",
                f.agent_size, self.max_cav
            ));
        }
        if f.input_dim == 0 || !f.input_dim.is_multiple_of(4) {
            return bad(format!(
                "fax_fusion.input_dim ({}) must be a positive multiple of 4",
                f.input_dim
            ));
        }
        if f.dim_head == 0
            || !f.dim_head.is_multiple_of(4)
            || !f.input_dim.is_multiple_of(f.dim_head)
        {
            return bad(format!(
                "fax_fusion.dim_head ({}) must be a multiple of 4 that divides input_dim ({})",
                f.dim_head, f.input_dim
            ));
        }
        if f.mlp_dim == 0 || !f.mlp_dim.is_multiple_of(4) {
            return bad(format!(
                "fax_fusion.mlp_dim ({}) must be a positive multiple of 4",
                f.mlp_dim
            ));
        }
        let [h, w] = self.bev_shape;
        if f.window_size == 0
            || h == 0
            || w == 0
            || h % f.window_size != 0
            || w % f.window_size != 0
        {
            return bad(format!(
                "bev_shape {h}x{w} must be a non-empty multiple of fax_fusion.window_size ({})",
                f.window_size
            ));
        }
        if f.depth == 0 {
            return bad("fax_fusion.depth must be at least 1".into());
        }
        // Bounds far beyond any real model, so that a corrupt file cannot ask for absurd
        // allocations (or overflow a size computation) before a tensor is even read.
        for (name, value, max) in [
            ("max_cav", self.max_cav, 64),
            ("fax_fusion.input_dim", f.input_dim, 4096),
            ("fax_fusion.mlp_dim", f.mlp_dim, 65536),
            ("fax_fusion.window_size", f.window_size, 64),
            ("fax_fusion.depth", f.depth, 64),
            ("bev_shape[0]", h, 1024),
            ("bev_shape[1]", w, 1024),
        ] {
            if value > max {
                return bad(format!("{name} is {value}, beyond the supported {max}"));
            }
        }
        let map_bytes = (self.max_cav * f.input_dim.max(f.mlp_dim) * h * w * 4) as u64;
        if map_bytes > 1 << 32 {
            return bad(format!(
                "one [max_cav, channels, H, W] map would take {} MiB",
                map_bytes >> 20
            ));
        }
        self.metres_per_cell()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(window: usize, agent_size: usize) -> String {
        serde_json::json!({
            "max_cav": 5, "bev_shape": [32, 32],
            "fax_fusion": {"input_dim": 128, "mlp_dim": 256, "agent_size": agent_size,
                           "window_size": window, "dim_head": 32, "depth": 3, "mask": true},
            "com_range": 70.0,
            "sttf": {"resolution": 0.390625, "downsample_rate": 8, "use_roi_mask": true}
        })
        .to_string()
    }

    #[test]
    fn the_opv2v_config_reads_and_keeps_other_sections() {
        let c = ModelConfig::from_json(&json(8, 5)).unwrap();
        assert_eq!(
            (c.slots(), c.channels(), c.heads(), c.height()),
            (5, 128, 4, 32)
        );
        assert_eq!(c.rest["com_range"], 70.0);
    }

    #[test]
    fn configs_the_kernels_cannot_run_are_rejected_by_argument() {
        let err = ModelConfig::from_json(&json(7, 5)).unwrap_err().to_string();
        assert!(err.contains("window_size (7)"), "{err}");
        let err = ModelConfig::from_json(&json(8, 4)).unwrap_err().to_string();
        assert!(
            err.contains("agent_size (4) must equal max_cav (5)"),
            "{err}"
        );
        let err = ModelConfig::from_json("{}").unwrap_err().to_string();
        assert!(err.contains("missing field"), "{err}");
    }
}
