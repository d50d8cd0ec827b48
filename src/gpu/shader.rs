//! WGSL sources and the small preprocessor that specialises them.
//!
//! Shaders stay plain `.wgsl` files. Shapes never get pasted into their source: the few values a
//! kernel needs at compile time (a head width that sizes a register array, the storage type of
//! the weights) are written `{{NAME}}` and replaced here, and each distinct set of defines is one
//! entry in the pipeline cache.
//!
//! `//#include NAME` pulls in `shaders/NAME.wgsl` (see `INCLUDES`), for what kernel variants
//! share. One more directive, for kernels whose speed depends on registers: lines between
//! `//#unroll VAR COUNT` and `//#end` are repeated COUNT times with `$VAR` replaced by 0, 1, ...
//! Shader compilers (lavapipe's among them) keep a private array in registers only when every
//! index is a constant; unrolled text guarantees that.

use std::collections::BTreeMap;

/// A kernel's source, compiled in from `shaders/`.
#[derive(Clone, Copy, Debug)]
pub struct ShaderSource {
    pub name: &'static str,
    pub text: &'static str,
}

macro_rules! shader {
    ($name:literal) => {
        ShaderSource {
            name: $name,
            text: include_str!(concat!("../../shaders/", $name, ".wgsl")),
        }
    };
    // A variant of a file under a name of its own (a define switched): a kernel's name is what
    // the tuner measures, remembers and forces.
    ($name:literal, $file:literal) => {
        ShaderSource {
            name: $name,
            text: include_str!(concat!("../../shaders/", $file, ".wgsl")),
        }
    };
}

/// FNV-1a ([`crate::tensor_file::fnv1a64`]) over (name, text) pairs, each part ended by a
/// zero byte.
fn fingerprint_of<'a>(texts: impl Iterator<Item = (&'a str, &'a str)>) -> u64 {
    let mut bytes = Vec::new();
    for (name, text) in texts {
        for part in [name, text] {
            bytes.extend_from_slice(part.as_bytes());
            bytes.push(0);
        }
    }
    crate::tensor_file::fnv1a64(&bytes)
}

/// Files other shaders include with `//#include NAME`.
const INCLUDES: &[(&str, &str)] = &[
    (
        "attention_common",
        include_str!("../../shaders/attention_common.wgsl"),
    ),
    (
        "attention_block_common",
        include_str!("../../shaders/attention_block_common.wgsl"),
    ),
    (
        "gemm_common",
        include_str!("../../shaders/gemm_common.wgsl"),
    ),
    (
        "conv3x3_common",
        include_str!("../../shaders/conv3x3_common.wgsl"),
    ),
    (
        "padding_common",
        include_str!("../../shaders/padding_common.wgsl"),
    ),
    (
        "cross_attention_common",
        include_str!("../../shaders/cross_attention_common.wgsl"),
    ),
    (
        "conv2d_common",
        include_str!("../../shaders/conv2d_common.wgsl"),
    ),
    (
        "conv2d_params_common",
        include_str!("../../shaders/conv2d_params_common.wgsl"),
    ),
    (
        "layer_norm_common",
        include_str!("../../shaders/layer_norm_common.wgsl"),
    ),
    (
        "transpose_common",
        include_str!("../../shaders/transpose_common.wgsl"),
    ),
    (
        "sttf_common",
        include_str!("../../shaders/sttf_common.wgsl"),
    ),
    (
        "winograd_common",
        include_str!("../../shaders/winograd_common.wgsl"),
    ),
    (
        "texels_common",
        include_str!("../../shaders/texels_common.wgsl"),
    ),
];

/// Replace `//#include NAME` lines with the named file, whose own includes are replaced in
/// turn (no file includes itself, directly or through another).
fn include(text: &str) -> Result<String, String> {
    if !text.contains("//#include") {
        return Ok(text.to_string());
    }
    let mut out = String::with_capacity(text.len() * 2);
    for line in text.lines() {
        match line.trim().strip_prefix("//#include ") {
            Some(name) => {
                let body = INCLUDES
                    .iter()
                    .find(|(n, _)| *n == name.trim())
                    .ok_or_else(|| format!("no shader to include named '{}'", name.trim()))?;
                out.push_str(&include(body.1)?);
            }
            None => out.push_str(line),
        }
        out.push('\n');
    }
    Ok(out)
}

impl ShaderSource {
    pub const LAYER_NORM: ShaderSource = shader!("layer_norm");
    pub const GEMM: ShaderSource = shader!("gemm");
    pub const GEMM_SUBGROUP: ShaderSource = shader!("gemm_subgroup");
    /// The GPU tier's GEMM: tiles staged through workgroup memory.
    pub const GEMM_TILED: ShaderSource = shader!("gemm_tiled");
    /// The same file with `PACKED = true`: B read as f16 pairs in u32 words.
    pub const GEMM_SUBGROUP_PACKED: ShaderSource = shader!("gemm_subgroup_packed", "gemm_subgroup");
    /// The subgroup GEMMs and the GEMV with `B_TEXELS = true`: B (a weight matrix) read from its
    /// texel copy (`gpu/texels.rs`).
    pub const GEMM_SUBGROUP_TEXELS: ShaderSource = shader!("gemm_subgroup_texels", "gemm_subgroup");
    pub const GEMM_SUBGROUP_PACKED_TEXELS: ShaderSource =
        shader!("gemm_subgroup_packed_texels", "gemm_subgroup");
    pub const GEMV_SUBGROUP_TEXELS: ShaderSource = shader!("gemv_subgroup_texels", "gemv_subgroup");
    /// The packed texel GEMM on 16-row tiles for products of many rows (a candidate of its own:
    /// half the compile of the 32-row tile).
    pub const GEMM_SUBGROUP_PACKED_TEXELS_R16: ShaderSource =
        shader!("gemm_subgroup_packed_texels_r16", "gemm_subgroup");
    pub const ATTENTION: ShaderSource = shader!("attention");
    pub const ATTENTION_SUBGROUP: ShaderSource = shader!("attention_subgroup");
    /// The GPU tier's attention: key / value tiles through workgroup memory.
    pub const ATTENTION_TILED: ShaderSource = shader!("attention_tiled");
    /// The same file with `TEXELS = true`: qkv, the mask and the bias table read from texel
    /// copies (`gpu/texels.rs`).
    pub const ATTENTION_SUBGROUP_TEXELS: ShaderSource =
        shader!("attention_subgroup_texels", "attention_subgroup");
    /// The texel kernel with 8 queries a lane (`QPL`) where the others take 4: each key's loads
    /// and shuffles serve twice the queries, for three times the compile (a candidate of its
    /// own).
    pub const ATTENTION_SUBGROUP_TEXELS_Q8: ShaderSource =
        shader!("attention_subgroup_texels_q8", "attention_subgroup");
    pub const TO_TEXELS: ShaderSource = shader!("to_texels");
    pub const AGENT_MEAN: ShaderSource = shader!("agent_mean");
    pub const TRANSPOSE: ShaderSource = shader!("transpose");
    pub const TRANSPOSE_TILES: ShaderSource = shader!("transpose_tiles");
    pub const WARP: ShaderSource = shader!("warp");
    pub const ROI_MASK: ShaderSource = shader!("roi_mask");
    pub const SPATIAL_MEAN: ShaderSource = shader!("spatial_mean");
    pub const GATE: ShaderSource = shader!("gate");
    pub const GATED_SUM: ShaderSource = shader!("gated_sum");
    pub const CONV3X3: ShaderSource = shader!("conv3x3");
    pub const CONV3X3_SUBGROUP: ShaderSource = shader!("conv3x3_subgroup");
    pub const CONV3X3_ROWS: ShaderSource = shader!("conv3x3_rows");
    /// The subgroup convs with `W_TEXELS = true`: the weights read from their texel copy.
    pub const CONV3X3_SUBGROUP_TEXELS: ShaderSource =
        shader!("conv3x3_subgroup_texels", "conv3x3_subgroup");
    pub const CONV3X3_ROWS_TEXELS: ShaderSource = shader!("conv3x3_rows_texels", "conv3x3_rows");
    pub const LAYER_NORM_SUBGROUP: ShaderSource = shader!("layer_norm_subgroup");
    pub const GEMV_SUBGROUP: ShaderSource = shader!("gemv_subgroup");
    pub const SEGMENTATION: ShaderSource = shader!("segmentation");
    pub const COMOE_POOL: ShaderSource = shader!("comoe_pool");
    pub const SLOT_LINEAR: ShaderSource = shader!("slot_linear");
    pub const FUSION_WEIGHTS: ShaderSource = shader!("fusion_weights");
    pub const CONV2D: ShaderSource = shader!("conv2d");
    pub const CONV2D_SUBGROUP: ShaderSource = shader!("conv2d_subgroup");
    /// The GPU tier's implicit-GEMM conv: tiles through workgroup memory.
    pub const CONV2D_TILED: ShaderSource = shader!("conv2d_tiled");
    pub const CONV2D_WINOGRAD: ShaderSource = shader!("conv2d_winograd");
    /// 1x1 convs of channel-first maps as row strips.
    pub const CONV2D_POINTWISE: ShaderSource = shader!("conv2d_pointwise");
    pub const CONV2D_POINTWISE_TEXELS: ShaderSource =
        shader!("conv2d_pointwise_texels", "conv2d_pointwise");
    /// The subgroup conv2d kernels with `W_TEXELS = true`: the weights read from their texel
    /// copy.
    pub const CONV2D_SUBGROUP_TEXELS: ShaderSource =
        shader!("conv2d_subgroup_texels", "conv2d_subgroup");
    pub const CONV2D_WINOGRAD_TEXELS: ShaderSource =
        shader!("conv2d_winograd_texels", "conv2d_winograd");
    /// Winograd's input transform (a prelude of the Winograd conv3x3 candidates).
    pub const WINOGRAD_INPUT: ShaderSource = shader!("winograd_input");
    /// Winograd's weight transform for weights a frame writes (static ones are transformed on
    /// the host).
    pub const WINOGRAD_WEIGHTS: ShaderSource = shader!("winograd_weights");
    /// The Winograd conv3x3 candidates, named by their last step (the output transform):
    /// F(2x2, 3x3), and F(4x4, 3x3) with `F4 = true`.
    pub const CONV3X3_WINOGRAD: ShaderSource = shader!("conv3x3_winograd");
    pub const CONV3X3_WINOGRAD_F4: ShaderSource =
        shader!("conv3x3_winograd_f4", "conv3x3_winograd");
    pub const MAX_POOL: ShaderSource = shader!("max_pool");
    pub const IMAGE_PREP: ShaderSource = shader!("image_prep");
    pub const BN_RELU: ShaderSource = shader!("bn_relu");
    pub const PIXEL_UNSHUFFLE: ShaderSource = shader!("pixel_unshuffle");
    pub const CAMERA_EMBED: ShaderSource = shader!("camera_embed");
    pub const BEV_QUERY_PROJ: ShaderSource = shader!("bev_query_proj");
    pub const CROSS_ATTENTION: ShaderSource = shader!("cross_attention");
    pub const CROSS_ATTENTION_SUBGROUP: ShaderSource = shader!("cross_attention_subgroup");
    pub const PILLAR_FEATURES: ShaderSource = shader!("pillar_features");
    pub const PILLAR_SCATTER: ShaderSource = shader!("pillar_scatter");
    pub const PIXEL_SHUFFLE: ShaderSource = shader!("pixel_shuffle");

    /// Every kernel, for finding one by the name a cache file remembers (a unit test holds it
    /// to the files in `shaders/`).
    pub const ALL: &'static [ShaderSource] = &[
        Self::LAYER_NORM,
        Self::GEMM,
        Self::GEMM_SUBGROUP,
        Self::GEMM_TILED,
        Self::GEMM_SUBGROUP_PACKED,
        Self::GEMM_SUBGROUP_TEXELS,
        Self::GEMM_SUBGROUP_PACKED_TEXELS,
        Self::GEMV_SUBGROUP_TEXELS,
        Self::GEMM_SUBGROUP_PACKED_TEXELS_R16,
        Self::ATTENTION,
        Self::ATTENTION_SUBGROUP,
        Self::ATTENTION_TILED,
        Self::ATTENTION_SUBGROUP_TEXELS,
        Self::ATTENTION_SUBGROUP_TEXELS_Q8,
        Self::TO_TEXELS,
        Self::AGENT_MEAN,
        Self::TRANSPOSE,
        Self::TRANSPOSE_TILES,
        Self::WARP,
        Self::ROI_MASK,
        Self::SPATIAL_MEAN,
        Self::GATE,
        Self::GATED_SUM,
        Self::CONV3X3,
        Self::CONV3X3_SUBGROUP,
        Self::CONV3X3_ROWS,
        Self::CONV3X3_SUBGROUP_TEXELS,
        Self::CONV3X3_ROWS_TEXELS,
        Self::LAYER_NORM_SUBGROUP,
        Self::GEMV_SUBGROUP,
        Self::SEGMENTATION,
        Self::COMOE_POOL,
        Self::SLOT_LINEAR,
        Self::FUSION_WEIGHTS,
        Self::CONV2D,
        Self::CONV2D_SUBGROUP,
        Self::CONV2D_TILED,
        Self::CONV2D_WINOGRAD,
        Self::CONV2D_SUBGROUP_TEXELS,
        Self::CONV2D_WINOGRAD_TEXELS,
        Self::CONV2D_POINTWISE,
        Self::CONV2D_POINTWISE_TEXELS,
        Self::WINOGRAD_INPUT,
        Self::WINOGRAD_WEIGHTS,
        Self::CONV3X3_WINOGRAD,
        Self::CONV3X3_WINOGRAD_F4,
        Self::MAX_POOL,
        Self::IMAGE_PREP,
        Self::BN_RELU,
        Self::PIXEL_UNSHUFFLE,
        Self::CAMERA_EMBED,
        Self::BEV_QUERY_PROJ,
        Self::CROSS_ATTENTION,
        Self::CROSS_ATTENTION_SUBGROUP,
        Self::PILLAR_FEATURES,
        Self::PILLAR_SCATTER,
        Self::PIXEL_SHUFFLE,
    ];

    /// A fingerprint of every kernel's text and every included file (FNV-1a, stable across
    /// builds of the same sources): part of a choice file's identity, so that choices measured
    /// on other kernels are measured again.
    pub fn fingerprint() -> u64 {
        fingerprint_of(
            Self::ALL
                .iter()
                .map(|s| (s.name, s.text))
                .chain(INCLUDES.iter().copied()),
        )
    }

    /// The kernel of this name, if there is one.
    pub fn by_name(name: &str) -> Option<&'static ShaderSource> {
        Self::ALL.iter().find(|s| s.name == name)
    }

    /// Whether this kernel reads its read-only operands from texel copies (`gpu/texels.rs`):
    /// the twins named `{kernel}_texels` (and their own variants, `_texels_r16`).
    pub fn reads_texels(&self) -> bool {
        self.name.contains("_texels")
    }

    /// The twin of kernel `name` that reads from texel copies, if it has one.
    pub fn texel_twin(name: &str) -> Option<&'static ShaderSource> {
        Self::ALL
            .iter()
            .find(|s| s.name.strip_suffix("_texels") == Some(name))
    }

    /// Whether both are the same file (variants of one kernel under names of their own).
    pub fn same_file(&self, other: &ShaderSource) -> bool {
        self.text == other.text
    }
}

/// What a specialised shader declares for its callers: the fields of its `struct Params`
/// (padding `_...` left out, and the count of all) and its `@binding`s by number and name.
/// Read once per pipeline; `Step::build` holds each step's parameters and bindings to it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShaderInterface {
    pub params: Option<(Vec<String>, usize)>,
    pub bindings: Vec<(u32, String)>,
}

impl ShaderInterface {
    pub fn parse(text: &str) -> Self {
        ShaderInterface {
            params: shader_params(text),
            bindings: shader_bindings(text),
        }
    }
}

/// What a binding declares: the resource a bind group must give it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BindingKind {
    Uniform,
    Storage,
    /// A sampled 2-D texture read with `textureLoad` (`texture_2d<f32>`, or `texture_2d<u32>`
    /// where `uint`): a texel copy.
    Texels {
        uint: bool,
    },
    /// A write-only storage texture of this format (`texture_storage_2d<F, write>`).
    StorageTexels(wgpu::TextureFormat),
}

impl BindingKind {
    /// A texture of `width` x `height` texels that a binding of this kind takes (with `usage`
    /// besides the binding's own), for tools and compile-ahead helpers that bind a kernel to
    /// placeholders; `None` for a buffer binding.
    pub fn placeholder_texture(
        self,
        device: &wgpu::Device,
        (width, height): (u32, u32),
        usage: wgpu::TextureUsages,
    ) -> Option<wgpu::Texture> {
        let (format, own) = match self {
            BindingKind::Texels { uint: false } => (
                wgpu::TextureFormat::Rgba32Float,
                wgpu::TextureUsages::TEXTURE_BINDING,
            ),
            BindingKind::Texels { uint: true } => (
                wgpu::TextureFormat::Rgba32Uint,
                wgpu::TextureUsages::TEXTURE_BINDING,
            ),
            BindingKind::StorageTexels(f) => (f, wgpu::TextureUsages::STORAGE_BINDING),
            BindingKind::Uniform | BindingKind::Storage => return None,
        };
        Some(device.create_texture(&wgpu::TextureDescriptor {
            label: Some("placeholder texels"),
            size: wgpu::Extent3d {
                width,
                height,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage: own | usage,
            view_formats: &[],
        }))
    }
}

/// The `@binding(N) var<...> NAME` (or `var NAME: texture_...`) declarations of a WGSL source,
/// in binding order.
pub fn shader_bindings(text: &str) -> Vec<(u32, String)> {
    shader_binding_kinds(text)
        .into_iter()
        .map(|(n, name, _)| (n, name))
        .collect()
}

/// [`shader_bindings`] with what each declares.
pub fn shader_binding_kinds(text: &str) -> Vec<(u32, String, BindingKind)> {
    let mut out = Vec::new();
    for line in text.lines() {
        let Some(rest) = line.trim().strip_prefix("@group(0) @binding(") else {
            continue;
        };
        let Some((n, decl)) = rest.split_once(')') else {
            continue;
        };
        let decl = decl.trim();
        // `var<uniform> p: T` / `var<storage, ...> x: T`, or `var x: texture_...`.
        let (kind, named) = if let Some(r) = decl.strip_prefix("var<uniform>") {
            (Some(BindingKind::Uniform), r)
        } else if let Some(r) = decl.strip_prefix("var<storage") {
            (
                Some(BindingKind::Storage),
                r.split_once('>').map_or("", |(_, r)| r),
            )
        } else {
            let r = decl.strip_prefix("var").unwrap_or("");
            let ty = r.split_once(':').map_or("", |(_, t)| t.trim());
            let kind = if ty.starts_with("texture_2d<f32>") {
                Some(BindingKind::Texels { uint: false })
            } else if ty.starts_with("texture_2d<u32>") {
                Some(BindingKind::Texels { uint: true })
            } else if ty.starts_with("texture_storage_2d<rgba32float") {
                Some(BindingKind::StorageTexels(wgpu::TextureFormat::Rgba32Float))
            } else if ty.starts_with("texture_storage_2d<r32float") {
                Some(BindingKind::StorageTexels(wgpu::TextureFormat::R32Float))
            } else if ty.starts_with("texture_storage_2d<rgba32uint") {
                Some(BindingKind::StorageTexels(wgpu::TextureFormat::Rgba32Uint))
            } else if ty.starts_with("texture_storage_2d<rg32uint") {
                Some(BindingKind::StorageTexels(wgpu::TextureFormat::Rg32Uint))
            } else {
                None
            };
            (kind, r)
        };
        let name = named
            .trim()
            .split(|c: char| c == ':' || c.is_whitespace())
            .next()
            .unwrap_or("");
        if let (Ok(n), Some(kind)) = (n.parse(), kind) {
            out.push((n, name.to_string(), kind));
        }
    }
    out.sort_by_key(|b| b.0);
    out
}

/// The field names of the WGSL `struct Params { ... }`, padding (`_...`) left out, and the
/// number of fields in all.
pub fn shader_params(text: &str) -> Option<(Vec<String>, usize)> {
    let start = text.find("struct Params {")?;
    let body = &text[start + "struct Params {".len()..];
    let body = &body[..body.find('}')?];
    let fields: Vec<String> = body
        .lines()
        .map(|l| l.split("//").next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .filter_map(|l| l.split_once(':').map(|(n, _)| n.trim().to_string()))
        .collect();
    let all = fields.len();
    Some((
        fields.into_iter().filter(|f| !f.starts_with('_')).collect(),
        all,
    ))
}

/// Compile-time values for one specialisation of a shader, kept sorted so the cache key is stable.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Defines(BTreeMap<String, String>);

impl Defines {
    pub fn new() -> Self {
        Self::default()
    }

    /// The values by name (what a pipeline list on disk keeps).
    pub fn values(&self) -> &BTreeMap<String, String> {
        &self.0
    }

    pub fn from_values(values: BTreeMap<String, String>) -> Self {
        Self(values)
    }

    pub fn set(mut self, name: &str, value: impl ToString) -> Self {
        self.0.insert(name.to_string(), value.to_string());
        self
    }

    /// The cache key for `source` specialised with these defines.
    pub fn key(&self, source: &ShaderSource) -> String {
        Self::key_of(source.name, &self.0)
    }

    /// The cache key for the shader named `name` with `values` (what [`Defines::key`] makes,
    /// and a remembered pipeline's key).
    pub fn key_of(name: &str, values: &BTreeMap<String, String>) -> String {
        let mut key = name.to_string();
        for (k, v) in values {
            key.push_str(&format!(";{k}={v}"));
        }
        key
    }

    /// Replace every `{{NAME}}`; a placeholder left without a value is a programming error that
    /// is reported, not compiled.
    pub fn apply(&self, source: &ShaderSource) -> Result<String, String> {
        let mut text =
            include(source.text).map_err(|e| format!("shader '{}': {e}", source.name))?;
        for (k, v) in &self.0 {
            text = text.replace(&format!("{{{{{k}}}}}"), v);
        }
        let text = conditional(&text).map_err(|e| format!("shader '{}': {e}", source.name))?;
        let text = unroll(&text).map_err(|e| format!("shader '{}': {e}", source.name))?;
        if let Some(pos) = text.find("{{") {
            let end = text[pos..].find("}}").map_or(text.len(), |e| pos + e + 2);
            return Err(format!(
                "shader '{}' has no value for {}",
                source.name,
                &text[pos..end]
            ));
        }
        Ok(text)
    }
}

/// Keep or drop `//#if true|false` ... `//#else` ... `//#endif` blocks (the condition is a define,
/// `//#if {{NAME}}`): for variants whose code would not type-check in the other variant (a
/// binding that holds vec4s in one and scalars in the other). Blocks nest.
fn conditional(text: &str) -> Result<String, String> {
    if !text.contains("//#if ") {
        return Ok(text.to_string());
    }
    let mut out = String::with_capacity(text.len());
    // One entry per open block: whether its current branch is kept.
    let mut keep: Vec<bool> = Vec::new();
    for line in text.lines() {
        let t = line.trim();
        if let Some(cond) = t.strip_prefix("//#if ") {
            let on = match cond.trim() {
                "true" => true,
                "false" => false,
                other => return Err(format!("//#if takes true or false, not '{other}'")),
            };
            keep.push(on);
        } else if t == "//#else" {
            let top = keep.last_mut().ok_or("//#else without //#if")?;
            *top = !*top;
        } else if t == "//#endif" {
            keep.pop().ok_or("//#endif without //#if")?;
        } else if keep.iter().all(|&k| k) {
            out.push_str(line);
            out.push('\n');
        }
    }
    if !keep.is_empty() {
        return Err("//#if without //#endif".into());
    }
    Ok(out)
}

/// Expand `//#unroll VAR COUNT` ... `//#end` blocks; a block may hold blocks of other variables.
fn unroll(text: &str) -> Result<String, String> {
    if !text.contains("//#unroll") {
        return Ok(text.to_string());
    }
    let mut out = String::with_capacity(text.len() * 2);
    let mut lines = text.lines();
    while let Some(line) = lines.next() {
        let Some(spec) = line.trim().strip_prefix("//#unroll ") else {
            out.push_str(line);
            out.push('\n');
            continue;
        };
        let mut parts = spec.split_whitespace();
        let (Some(var), Some(count)) = (parts.next(), parts.next()) else {
            return Err(format!("bad unroll directive '{line}'"));
        };
        let count: usize = count
            .trim_end_matches('u')
            .parse()
            .map_err(|_| format!("unroll count '{count}' is not a number"))?;
        // The body up to the matching //#end, inner blocks included.
        let mut body = String::new();
        let mut depth = 1;
        loop {
            match lines.next() {
                Some(l) if l.trim() == "//#end" => {
                    depth -= 1;
                    if depth == 0 {
                        break;
                    }
                    body.push_str(l);
                }
                Some(l) => {
                    if l.trim().starts_with("//#unroll ") {
                        depth += 1;
                    }
                    body.push_str(l);
                }
                None => return Err(format!("'{line}' has no //#end")),
            }
            body.push('\n');
        }
        let token = format!("${var}");
        for i in 0..count {
            out.push_str(&unroll(&body.replace(&token, &i.to_string()))?);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kernel_file_is_listed_once_by_its_name() {
        let mut files: Vec<String> =
            std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders"))
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter_map(|n| n.strip_suffix(".wgsl").map(str::to_string))
                .filter(|n| !n.ends_with("_common"))
                .collect();
        // Variants of a file under names of their own (a define switched).
        for twin in [
            ShaderSource::GEMM_SUBGROUP_PACKED,
            ShaderSource::GEMM_SUBGROUP_TEXELS,
            ShaderSource::GEMM_SUBGROUP_PACKED_TEXELS,
            ShaderSource::GEMV_SUBGROUP_TEXELS,
            ShaderSource::GEMM_SUBGROUP_PACKED_TEXELS_R16,
            ShaderSource::ATTENTION_SUBGROUP_TEXELS,
            ShaderSource::ATTENTION_SUBGROUP_TEXELS_Q8,
            ShaderSource::CONV3X3_SUBGROUP_TEXELS,
            ShaderSource::CONV3X3_ROWS_TEXELS,
            ShaderSource::CONV3X3_WINOGRAD_F4,
            ShaderSource::CONV2D_SUBGROUP_TEXELS,
            ShaderSource::CONV2D_WINOGRAD_TEXELS,
            ShaderSource::CONV2D_POINTWISE_TEXELS,
        ] {
            files.push(twin.name.to_string());
        }
        files.sort();
        let mut listed: Vec<String> = ShaderSource::ALL
            .iter()
            .map(|s| s.name.to_string())
            .collect();
        listed.sort();
        assert_eq!(listed, files);
        assert_eq!(ShaderSource::by_name("warp").unwrap().name, "warp");
        assert!(ShaderSource::by_name("no_such_kernel").is_none());
    }

    const SRC: ShaderSource = ShaderSource {
        name: "probe",
        text: "const A: u32 = {{A}}u; var<private> x: {{T}};",
    };

    #[test]
    fn defines_fill_placeholders_and_key_the_cache() {
        let d = Defines::new().set("T", "f32").set("A", 4);
        assert_eq!(
            d.apply(&SRC).unwrap(),
            "const A: u32 = 4u; var<private> x: f32;"
        );
        assert_eq!(d.key(&SRC), "probe;A=4;T=f32");
    }

    #[test]
    fn the_kernels_fingerprint_follows_every_byte() {
        let a = [("gemm", "x = 1;"), ("common", "y")];
        let b = [("gemm", "x = 2;"), ("common", "y")];
        let moved = [("gemm", "x = 1"), ("common", ";y")];
        let of = |t: &[(&'static str, &'static str)]| fingerprint_of(t.iter().copied());
        assert_eq!(of(&a), of(&a));
        assert_ne!(of(&a), of(&b));
        assert_ne!(of(&a), of(&moved));
        assert_eq!(
            ShaderSource::fingerprint(),
            fingerprint_of(
                ShaderSource::ALL
                    .iter()
                    .map(|s| (s.name, s.text))
                    .chain(INCLUDES.iter().copied())
            )
        );
    }

    #[test]
    fn unroll_repeats_a_block_with_its_index() {
        let src = ShaderSource {
            name: "probe",
            text: "a\n//#unroll I {{N}}\nx[$I] = $I;\n//#end\nb",
        };
        let text = Defines::new().set("N", 3).apply(&src).unwrap();
        assert_eq!(text, "a\nx[0] = 0;\nx[1] = 1;\nx[2] = 2;\nb\n");
    }

    #[test]
    fn conditional_blocks_keep_one_branch_and_nest() {
        let src = ShaderSource {
            name: "probe",
            text: "a\n//#if {{X}}\nx\n//#if {{Y}}\nxy\n//#endif\n//#else\nnot x\n//#endif\nb",
        };
        let on = Defines::new()
            .set("X", true)
            .set("Y", false)
            .apply(&src)
            .unwrap();
        assert_eq!(on, "a\nx\nb\n");
        let off = Defines::new()
            .set("X", false)
            .set("Y", true)
            .apply(&src)
            .unwrap();
        assert_eq!(off, "a\nnot x\nb\n");
        let bad = ShaderSource {
            name: "probe",
            text: "//#if maybe\n//#endif",
        };
        assert!(Defines::new().apply(&bad).is_err());
    }

    #[test]
    fn unroll_blocks_nest() {
        let src = ShaderSource {
            name: "probe",
            text: "//#unroll I 2\n//#unroll J 2\nx[$I][$J] = $I$J;\n//#end\ny[$I];\n//#end",
        };
        let text = Defines::new().apply(&src).unwrap();
        assert_eq!(
            text,
            "x[0][0] = 00;\nx[0][1] = 01;\ny[0];\nx[1][0] = 10;\nx[1][1] = 11;\ny[1];\n"
        );
    }

    #[test]
    fn a_missing_define_is_reported() {
        let err = Defines::new().set("A", 1).apply(&SRC).unwrap_err();
        assert!(err.contains("{{T}}"), "{err}");
    }
}
