//! One frame of input: the agents' BEV maps and where the agents are (docs/numerics.md section 9).
//! Built in memory by a vehicle stack, or read from a `scene.bin` safetensors file; validated
//! against the model before it reaches the GPU, every fault with its own message.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};
use safetensors::{Dtype, SafeTensorError, SafeTensors};

use crate::error::{Error, Result};
use crate::pose::{agent_to_ego, rigidity_error, MAX_DEGREES, MAX_METRES};

pub const FORMAT_TAG: &str = "cobevmoe-scene";
pub const FORMAT_VERSION: &str = "1";
pub use crate::tensor::MAX_FEATURE;
/// The classes of the ground-truth maps, as CoBEVT scores them.
pub const DYNAMIC_CLASSES: [&str; 2] = ["background", "vehicle"];
pub const STATIC_CLASSES: [&str; 3] = ["background", "road", "lane"];
/// The largest scene file read: 2 GiB (a full-size scene of five agents' maps is 2.6 MB).
pub const MAX_SCENE_BYTES: u64 = 2 << 30;

/// Where the agents are.
#[derive(Clone, Debug, PartialEq)]
pub enum Placement {
    /// `[x, y, z, roll, yaw, pitch]` per agent, metres and degrees, in the world frame.
    Poses(Vec<[f64; 6]>),
    /// Agent -> ego transforms; the ego's (index 0) is the identity.
    Transforms(Vec<Matrix4<f64>>),
}

/// Camera input for every agent (docs/scene-format.md): exactly what the official model is fed.
#[derive(Clone, Debug, PartialEq)]
pub struct Cameras {
    /// [N, M, H, W, 3] u8 RGB, agent 0 the ego.
    pub images: Vec<u8>,
    /// (N, M, H, W)
    pub shape: [usize; 4],
    /// Per camera (agent-major), in pixels, used as given.
    pub intrinsics: Vec<Matrix3<f64>>,
    /// Per camera, camera to vehicle (docs/numerics.md section 7 says which vehicle).
    pub extrinsics: Vec<Matrix4<f64>>,
}

/// The largest camera image side a scene may hold.
pub const MAX_IMAGE_SIDE: usize = 8192;

impl Cameras {
    /// Shapes agree, intrinsics finite and invertible, extrinsics rigid motions.
    pub fn check(&self) -> Result<()> {
        let [n, m, h, w] = self.shape;
        if m == 0 || h == 0 || w == 0 || h > MAX_IMAGE_SIDE || w > MAX_IMAGE_SIDE {
            return Err(bad(format!(
                "'images' are {m} cameras of {h} x {w} per agent: at least one camera, sides 1..={MAX_IMAGE_SIDE}"
            )));
        }
        if self.images.len() != n * m * h * w * 3 {
            return Err(bad(format!(
                "'images' hold {} bytes, [{n}, {m}, {h}, {w}, 3] needs {}",
                self.images.len(),
                n * m * h * w * 3
            )));
        }
        if self.intrinsics.len() != n * m || self.extrinsics.len() != n * m {
            return Err(bad(format!(
                "{} intrinsics and {} extrinsics for {n} agents of {m} cameras",
                self.intrinsics.len(),
                self.extrinsics.len()
            )));
        }
        for (k, (i, e)) in self.intrinsics.iter().zip(&self.extrinsics).enumerate() {
            let (agent, camera) = (k / m, k % m);
            if i.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!(
                    "intrinsics of agent {agent}, camera {camera} hold NaN or infinite values"
                )));
            }
            // A pinhole camera's focal lengths are positive: a negative one mirrors the image.
            if !(i[(0, 0)] > 0.0 && i[(1, 1)] > 0.0) {
                return Err(bad(format!(
                    "intrinsics of agent {agent}, camera {camera} have focal lengths fx {} and fy {}: both must be positive (pixels)",
                    i[(0, 0)],
                    i[(1, 1)]
                )));
            }
            // Singular relative to the matrix's own scale (the encoder takes its inverse).
            let scale = i.abs().max().max(f64::MIN_POSITIVE);
            if i.determinant().abs() <= 1e-9 * scale.powi(3) {
                return Err(bad(format!(
                    "intrinsics of agent {agent}, camera {camera} are singular (determinant {:e}): {:?}",
                    i.determinant(),
                    i.transpose().as_slice()
                )));
            }
            if let Some(why) = rigidity_error(e) {
                return Err(bad(format!(
                    "extrinsics of agent {agent}, camera {camera} are not a rigid motion: {why}"
                )));
            }
        }
        Ok(())
    }
}

/// The most points one agent may give: DAIR-V2X scans hold about 10^5; 40 times that keeps
/// a frame's host memory bounded (64 MB of points an agent).
pub const MAX_AGENT_POINTS: usize = 4_000_000;
/// The largest point coordinate, metres: a LiDAR sees a few hundred metres at most.
pub const MAX_POINT_METRES: f32 = 1.0e4;

/// LiDAR input for every agent (docs/numerics.md section 10).
#[derive(Clone, Debug, PartialEq)]
pub struct PointClouds {
    /// [P, 4] f32 row-major: x, y, z, intensity; each agent's points in its own lidar frame,
    /// the agents one after another.
    pub points: Vec<f32>,
    /// [N + 1]: agent i owns rows `offsets[i]..offsets[i + 1]`.
    pub offsets: Vec<usize>,
}

impl PointClouds {
    pub fn agents(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Agent i's points, [P_i, 4] row-major.
    pub fn agent(&self, i: usize) -> &[f32] {
        &self.points[self.offsets[i] * 4..self.offsets[i + 1] * 4]
    }

    /// Offsets from 0 to P without going back, each agent within [`MAX_AGENT_POINTS`], every
    /// coordinate finite and within [`MAX_POINT_METRES`], intensities finite and within
    /// [`MAX_FEATURE`]. An agent may give no points (an empty map).
    pub fn check(&self) -> Result<()> {
        if !self.points.len().is_multiple_of(4) {
            return Err(bad(format!(
                "'points' hold {} values, not a whole number of [x, y, z, intensity] rows",
                self.points.len()
            )));
        }
        let p = self.points.len() / 4;
        if self.offsets.len() < 2 {
            return Err(bad(format!(
                "'point_offsets' has {} entries: it needs N + 1 (at least 2: the ego's points start at 0 and end at its count)",
                self.offsets.len()
            )));
        }
        if self.offsets[0] != 0 {
            return Err(bad(format!(
                "'point_offsets' starts at {}: agent 0's points start at row 0",
                self.offsets[0]
            )));
        }
        for (i, w) in self.offsets.windows(2).enumerate() {
            if w[1] < w[0] {
                return Err(bad(format!(
                    "'point_offsets' goes back at agent {i}: {} then {} (offsets never decrease)",
                    w[0], w[1]
                )));
            }
            if w[1] - w[0] > MAX_AGENT_POINTS {
                return Err(bad(format!(
                    "agent {i} gives {} points, beyond the {MAX_AGENT_POINTS} an agent may give",
                    w[1] - w[0]
                )));
            }
        }
        let last = *self.offsets.last().unwrap();
        if last != p {
            return Err(bad(format!(
                "'point_offsets' ends at {last}, but 'points' holds {p} rows: the last offset is the number of points"
            )));
        }
        let agent_of = |row: usize| self.offsets.partition_point(|&o| o <= row) - 1;
        for (row, pt) in self.points.chunks_exact(4).enumerate() {
            if let Some(k) = pt.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!(
                    "point {row} (agent {}) holds a non-finite {}",
                    agent_of(row),
                    ["x", "y", "z", "intensity"][k]
                )));
            }
            if let Some(k) = pt[..3].iter().position(|v| v.abs() > MAX_POINT_METRES) {
                return Err(bad(format!(
                    "point {row} (agent {}) has {} = {:e} m, beyond the {MAX_POINT_METRES:e} m a point may lie from its sensor",
                    agent_of(row),
                    ["x", "y", "z"][k],
                    pt[k]
                )));
            }
            if pt[3].abs() > MAX_FEATURE {
                return Err(bad(format!(
                    "point {row} (agent {}) has intensity {:e}, beyond the supported magnitude {MAX_FEATURE:e}",
                    agent_of(row),
                    pt[3]
                )));
            }
        }
        Ok(())
    }
}

/// A truth box of the LiDAR track: [x, y, z, h, w, l, yaw], the ego's lidar frame, metres and
/// radians, z the box's centre (HEAL's `hwl` order).
pub type TruthBox = [f32; 7];

#[derive(Clone, Debug)]
pub struct Scene {
    /// [N, C, H, W], agent 0 the ego; empty when the scene gives camera input instead.
    pub features: Vec<f32>,
    /// (N, C, H, W); (N, 0, 0, 0) for a camera scene.
    pub shape: [usize; 4],
    /// The agents' cameras, when the scene gives images instead of BEV maps.
    pub cameras: Option<Cameras>,
    /// The agents' LiDAR points, when the scene gives those instead.
    pub points: Option<PointClouds>,
    /// Truth boxes of a LiDAR scene, when it has them.
    pub gt_boxes: Option<Vec<TruthBox>>,
    pub placement: Placement,
    /// Ground-truth class maps [S, S], when the scene has them.
    pub gt_dynamic: Option<GroundTruth>,
    pub gt_static: Option<GroundTruth>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruth {
    pub size: [usize; 2],
    pub classes: Vec<u8>,
}

fn bad(msg: impl Into<String>) -> Error {
    Error::Scene(msg.into())
}

impl Scene {
    /// A scene from maps already in memory. `features` is [N, C, H, W] row-major.
    pub fn new(features: Vec<f32>, shape: [usize; 4], placement: Placement) -> Result<Self> {
        if features.len() != shape.iter().product::<usize>() {
            return Err(bad(format!(
                "features hold {} values, shape {shape:?} needs {}",
                features.len(),
                shape.iter().product::<usize>()
            )));
        }
        Ok(Scene {
            features,
            shape,
            cameras: None,
            points: None,
            gt_boxes: None,
            placement,
            gt_dynamic: None,
            gt_static: None,
        })
    }

    /// A scene of camera input: each agent's images with their calibrations.
    pub fn from_cameras(cameras: Cameras, placement: Placement) -> Result<Self> {
        let n = cameras.shape[0];
        cameras.check()?;
        Ok(Scene {
            features: Vec::new(),
            shape: [n, 0, 0, 0],
            cameras: Some(cameras),
            points: None,
            gt_boxes: None,
            placement,
            gt_dynamic: None,
            gt_static: None,
        })
    }

    /// A scene of LiDAR input: each agent's points in its own lidar frame.
    pub fn from_points(points: PointClouds, placement: Placement) -> Result<Self> {
        points.check()?;
        Ok(Scene {
            features: Vec::new(),
            shape: [points.agents(), 0, 0, 0],
            cameras: None,
            points: Some(points),
            gt_boxes: None,
            placement,
            gt_dynamic: None,
            gt_static: None,
        })
    }

    pub fn agents(&self) -> usize {
        self.shape[0]
    }

    /// Agent -> ego transforms of every agent (computed from poses in f64).
    pub fn transforms(&self) -> Vec<Matrix4<f64>> {
        match &self.placement {
            Placement::Poses(p) if !p.is_empty() => agent_to_ego(p),
            Placement::Poses(_) => Vec::new(),
            Placement::Transforms(t) => t.clone(),
        }
    }

    /// The scene as a `scene.bin` file's bytes (f32 features and placement, u8 ground truth).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let f32_bytes = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
        let f64_bytes = |v: &[f64]| bytemuck::cast_slice::<f64, u8>(v).to_vec();
        let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = match &self.cameras {
            None if self.points.is_some() => {
                let p = self.points.as_ref().unwrap();
                let offsets: Vec<i64> = p.offsets.iter().map(|&o| o as i64).collect();
                let mut t = vec![
                    (
                        "points".into(),
                        Dtype::F32,
                        vec![p.points.len() / 4, 4],
                        f32_bytes(&p.points),
                    ),
                    (
                        "point_offsets".into(),
                        Dtype::I64,
                        vec![offsets.len()],
                        bytemuck::cast_slice::<i64, u8>(&offsets).to_vec(),
                    ),
                ];
                if let Some(b) = &self.gt_boxes {
                    let flat: Vec<f32> = b.iter().flatten().copied().collect();
                    t.push((
                        "gt_boxes".into(),
                        Dtype::F32,
                        vec![b.len(), 7],
                        f32_bytes(&flat),
                    ));
                }
                t
            }
            None => vec![(
                "features".into(),
                Dtype::F32,
                self.shape.to_vec(),
                f32_bytes(&self.features),
            )],
            Some(c) => {
                let [n, m, h, w] = c.shape;
                // Row-major matrices, as the file stores them.
                let rows3: Vec<f64> = c
                    .intrinsics
                    .iter()
                    .flat_map(|k| k.transpose().as_slice().to_vec())
                    .collect();
                let rows4: Vec<f64> = c
                    .extrinsics
                    .iter()
                    .flat_map(|e| e.transpose().as_slice().to_vec())
                    .collect();
                vec![
                    (
                        "images".into(),
                        Dtype::U8,
                        vec![n, m, h, w, 3],
                        c.images.clone(),
                    ),
                    (
                        "intrinsics".into(),
                        Dtype::F64,
                        vec![n, m, 3, 3],
                        f64_bytes(&rows3),
                    ),
                    (
                        "extrinsics".into(),
                        Dtype::F64,
                        vec![n, m, 4, 4],
                        f64_bytes(&rows4),
                    ),
                ]
            }
        };
        match &self.placement {
            Placement::Poses(p) => {
                let v: Vec<f32> = p.iter().flatten().map(|&x| x as f32).collect();
                tensors.push(("poses".into(), Dtype::F32, vec![p.len(), 6], f32_bytes(&v)));
            }
            Placement::Transforms(t) => {
                // Row-major, as the file format stores [N, 4, 4].
                let v: Vec<f32> = t
                    .iter()
                    .flat_map(|m| m.transpose().iter().map(|&x| x as f32).collect::<Vec<_>>())
                    .collect();
                tensors.push((
                    "transforms".into(),
                    Dtype::F32,
                    vec![t.len(), 4, 4],
                    f32_bytes(&v),
                ));
            }
        }
        for (name, gt) in [
            ("gt_dynamic", &self.gt_dynamic),
            ("gt_static", &self.gt_static),
        ] {
            if let Some(gt) = gt {
                tensors.push((name.into(), Dtype::U8, gt.size.to_vec(), gt.classes.clone()));
            }
        }
        let meta = std::collections::BTreeMap::from([
            ("format".to_string(), FORMAT_TAG.to_string()),
            ("version".to_string(), FORMAT_VERSION.to_string()),
        ]);
        Ok(crate::tensor_file::write(tensors, &meta))
    }

    /// Read a `scene.bin` file (a regular file of at most [`MAX_SCENE_BYTES`]).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let bytes = crate::tensor_file::read(path.as_ref(), MAX_SCENE_BYTES, Error::Scene)?;
        Self::from_bytes(&bytes)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        crate::tensor_file::check_layout(bytes).map_err(bad)?;
        let unreadable = |e: SafeTensorError| match e {
            SafeTensorError::HeaderTooSmall
            | SafeTensorError::InvalidHeaderLength
            | SafeTensorError::MetadataIncompleteBuffer => bad(format!(
                "the file is truncated ({} bytes; {e})",
                bytes.len()
            )),
            e => bad(format!("not a safetensors file ({e})")),
        };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(unreadable)?;
        let info = meta.metadata().clone().unwrap_or_default();
        match info.get("format").map(String::as_str) {
            Some(FORMAT_TAG) => {}
            Some(other) => {
                return Err(bad(format!(
                    "format tag is '{other}', expected '{FORMAT_TAG}'"
                )))
            }
            None => {
                return Err(bad(format!(
                    "no 'format' metadata (expected '{FORMAT_TAG}')"
                )))
            }
        }
        match info.get("version").map(String::as_str) {
            Some(FORMAT_VERSION) => {}
            Some(v) => {
                return Err(bad(format!(
                "format version '{v}' is not supported (this build reads version {FORMAT_VERSION})"
            )))
            }
            None => return Err(bad("no 'version' metadata")),
        }
        let st = SafeTensors::deserialize(bytes).map_err(unreadable)?;
        let names = st.names();
        let get = |name: &str| st.tensor(name).ok();

        let inputs = [
            ("features", get("features").is_some()),
            ("images", get("images").is_some()),
            ("points", get("points").is_some()),
        ];
        let given: Vec<&str> = inputs.iter().filter(|(_, g)| *g).map(|(n, _)| *n).collect();
        if given.len() > 1 {
            return Err(bad(format!(
                "{} given: a scene holds BEV maps ('features'), camera input ('images') or LiDAR points ('points'), one of them",
                given.iter().map(|n| format!("'{n}'")).collect::<Vec<_>>().join(" and ")
            )));
        }
        let lidar = match get("points") {
            Some(p) => {
                let clouds = point_clouds(&p, get("point_offsets"))?;
                clouds.check()?;
                Some(clouds)
            }
            None if get("point_offsets").is_some() => {
                return Err(bad("'point_offsets' given without 'points'"))
            }
            None => None,
        };
        let (feature_values, fshape, cameras) = match (get("features"), get("images")) {
            _ if lidar.is_some() => (Vec::new(), [lidar.as_ref().unwrap().agents(), 0, 0, 0], None),
            (Some(_), Some(_)) => unreachable!("refused above"),
            (None, None) => {
                return Err(bad(
                    "no input given: a scene needs 'features' (BEV maps), camera input ('images', 'intrinsics', 'extrinsics') or LiDAR input ('points', 'point_offsets')",
                ))
            }
            (Some(features), None) => {
                let fshape: [usize; 4] = features.shape().try_into().map_err(|_| {
                    bad(format!(
                        "'features' has shape {:?}, expected [N, C, H, W]",
                        features.shape()
                    ))
                })?;
                (floats("features", &features)?, fshape, None)
            }
            (None, Some(images)) => {
                let c = cameras(&images, get("intrinsics"), get("extrinsics"))?;
                (Vec::new(), [c.shape[0], 0, 0, 0], Some(c))
            }
        };
        let n = fshape[0];

        let placement = match (get("poses"), get("transforms")) {
            (Some(_), Some(_)) => return Err(bad("both 'poses' and 'transforms' given; give one")),
            (None, None) => return Err(bad("neither 'poses' nor 'transforms' given")),
            (Some(p), None) => {
                if p.shape() != [n, 6] {
                    return Err(bad(format!(
                        "'poses' has shape {:?}, expected [{n}, 6] (one per agent)",
                        p.shape()
                    )));
                }
                let v = doubles("poses", &p)?;
                Placement::Poses(v.chunks(6).map(|c| c.try_into().unwrap()).collect())
            }
            (None, Some(t)) => {
                if t.shape() != [n, 4, 4] {
                    return Err(bad(format!(
                        "'transforms' has shape {:?}, expected [{n}, 4, 4] (one per agent)",
                        t.shape()
                    )));
                }
                let v = doubles("transforms", &t)?;
                Placement::Transforms(v.chunks(16).map(Matrix4::from_row_slice).collect())
            }
        };
        let mut scene = match (cameras, lidar) {
            (_, Some(p)) => Scene::from_points(p, placement)?,
            (None, None) => Scene::new(feature_values, fshape, placement)?,
            (Some(c), None) => Scene::from_cameras(c, placement)?,
        };
        if let Some(b) = get("gt_boxes") {
            if scene.points.is_none() {
                return Err(bad(
                    "'gt_boxes' belong to a LiDAR scene (with 'points'); a segmentation scene's truth is 'gt_dynamic' and 'gt_static'",
                ));
            }
            let boxes = truth_boxes(&b)?;
            check_truth_boxes(&boxes)?;
            scene.gt_boxes = Some(boxes);
        }
        if scene.points.is_some() {
            if let Some(name) = ["gt_dynamic", "gt_static"]
                .into_iter()
                .find(|n| get(n).is_some())
            {
                return Err(bad(format!(
                    "'{name}' belongs to a segmentation scene; a LiDAR scene's truth is 'gt_boxes' [K, 7]"
                )));
            }
        }
        scene.gt_dynamic = get("gt_dynamic")
            .map(|t| class_map("gt_dynamic", &t))
            .transpose()?;
        scene.gt_static = get("gt_static")
            .map(|t| class_map("gt_static", &t))
            .transpose()?;
        if let Some(extra) = names.iter().find(|n| {
            ![
                "features",
                "images",
                "intrinsics",
                "extrinsics",
                "poses",
                "transforms",
                "gt_dynamic",
                "gt_static",
                "points",
                "point_offsets",
                "gt_boxes",
            ]
            .contains(n)
        }) {
            return Err(bad(format!("unknown tensor '{extra}'")));
        }
        Ok(scene)
    }

    /// Everything about the scene that holds whatever the model: agents, finite and bounded
    /// features, ground-truth classes, placements. `model::geometry::plan_frame` adds the
    /// checks against the model.
    pub fn check(&self) -> Result<()> {
        let [n, c, h, w] = self.shape;
        if n == 0 {
            return Err(bad("the scene has no agents (agent 0 must be the ego)"));
        }
        if let Some(cameras) = &self.cameras {
            cameras.check()?;
        }
        if let Some(points) = &self.points {
            points.check()?;
        }
        if let Some(boxes) = &self.gt_boxes {
            check_truth_boxes(boxes)?;
        }
        if let Some(i) = self.features.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "features of agent {} hold a non-finite value (channel {}, cell {})",
                i / (c * h * w),
                i / (h * w) % c,
                i % (h * w)
            )));
        }
        if let Some(i) = self.features.iter().position(|v| v.abs() > MAX_FEATURE) {
            return Err(bad(format!(
                "features of agent {} hold {:e} (channel {}, cell {}): beyond the supported magnitude {MAX_FEATURE:e} (docs/scene-format.md)",
                i / (c * h * w),
                self.features[i],
                i / (h * w) % c,
                i % (h * w)
            )));
        }

        for (name, gt, classes) in [
            ("gt_dynamic", &self.gt_dynamic, &DYNAMIC_CLASSES[..]),
            ("gt_static", &self.gt_static, &STATIC_CLASSES[..]),
        ] {
            let Some(gt) = gt else { continue };
            if let Some(i) = gt.classes.iter().position(|&k| k as usize >= classes.len()) {
                return Err(bad(format!(
                    "'{name}' holds class {} at row {}, column {}: its classes are {}",
                    gt.classes[i],
                    i / gt.size[1].max(1),
                    i % gt.size[1].max(1),
                    classes
                        .iter()
                        .enumerate()
                        .map(|(k, n)| format!("{k} ({n})"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        }
        match &self.placement {
            Placement::Poses(p) => {
                if p.len() != n {
                    return Err(bad(format!("{} poses for {n} agents", p.len())));
                }
                for (i, pose) in p.iter().enumerate() {
                    if pose.iter().any(|v| !v.is_finite()) {
                        return Err(bad(format!(
                            "pose of agent {i} holds NaN or infinite values"
                        )));
                    }
                    if pose[..3].iter().any(|v| v.abs() > MAX_METRES)
                        || pose[3..].iter().any(|v| v.abs() > MAX_DEGREES)
                    {
                        return Err(bad(format!(
                            "pose of agent {i} is out of any plausible range (positions within {MAX_METRES} m, angles within {MAX_DEGREES} degrees): {pose:?}"
                        )));
                    }
                }
            }
            Placement::Transforms(t) => {
                if t.len() != n {
                    return Err(bad(format!("{} transforms for {n} agents", t.len())));
                }
                for (i, m) in t.iter().enumerate() {
                    if let Some(why) = rigidity_error(m) {
                        return Err(bad(format!(
                            "transform of agent {i} is not a rigid motion: {why}"
                        )));
                    }
                }
                if (t[0] - Matrix4::identity()).abs().max() > 1e-5 {
                    return Err(bad("transform of agent 0 (the ego) must be the identity"));
                }
            }
        }
        Ok(())
    }
}

fn floats(name: &str, t: &safetensors::tensor::TensorView) -> Result<Vec<f32>> {
    match t.dtype() {
        Dtype::F32 => Ok(bytemuck::pod_collect_to_vec(t.data())),
        Dtype::F16 => Ok(bytemuck::pod_collect_to_vec::<u8, u16>(t.data())
            .into_iter()
            .map(|b| half::f16::from_bits(b).to_f32())
            .collect()),
        d => Err(bad(format!(
            "'{name}' has dtype {d:?}, expected F32 or F16"
        ))),
    }
}

fn doubles(name: &str, t: &safetensors::tensor::TensorView) -> Result<Vec<f64>> {
    match t.dtype() {
        Dtype::F64 => Ok(bytemuck::pod_collect_to_vec(t.data())),
        Dtype::F32 => Ok(bytemuck::pod_collect_to_vec::<u8, f32>(t.data())
            .into_iter()
            .map(f64::from)
            .collect()),
        d => Err(bad(format!(
            "'{name}' has dtype {d:?}, expected F32 or F64"
        ))),
    }
}

/// The camera tensors: `images` [N, M, H, W, 3] u8 with `intrinsics` [N, M, 3, 3] and
/// `extrinsics` [N, M, 4, 4] (f32 or f64, row-major).
fn cameras(
    images: &safetensors::tensor::TensorView,
    intrinsics: Option<safetensors::tensor::TensorView>,
    extrinsics: Option<safetensors::tensor::TensorView>,
) -> Result<Cameras> {
    if images.dtype() != Dtype::U8 {
        return Err(bad(format!(
            "'images' has dtype {:?}, expected U8 (RGB bytes)",
            images.dtype()
        )));
    }
    let [n, m, h, w, three]: [usize; 5] = images.shape().try_into().map_err(|_| {
        bad(format!(
            "'images' has shape {:?}, expected [N, M, H, W, 3]",
            images.shape()
        ))
    })?;
    if three != 3 {
        return Err(bad(format!(
            "'images' has {three} channels, expected 3 (RGB)"
        )));
    }
    let (Some(k), Some(e)) = (intrinsics, extrinsics) else {
        return Err(bad(
            "camera input needs 'images', 'intrinsics' and 'extrinsics' together",
        ));
    };
    for (name, t, side) in [("intrinsics", &k, 3), ("extrinsics", &e, 4)] {
        if t.shape() != [n, m, side, side] {
            return Err(bad(format!(
                "'{name}' has shape {:?}, expected [{n}, {m}, {side}, {side}] (one per camera)",
                t.shape()
            )));
        }
    }
    let cameras = Cameras {
        images: images.data().to_vec(),
        shape: [n, m, h, w],
        intrinsics: doubles("intrinsics", &k)?
            .chunks(9)
            .map(Matrix3::from_row_slice)
            .collect(),
        extrinsics: doubles("extrinsics", &e)?
            .chunks(16)
            .map(Matrix4::from_row_slice)
            .collect(),
    };
    // (checked by Scene::from_cameras)
    Ok(cameras)
}

fn class_map(name: &str, t: &safetensors::tensor::TensorView) -> Result<GroundTruth> {
    if t.dtype() != Dtype::U8 {
        return Err(bad(format!(
            "'{name}' has dtype {:?}, expected U8",
            t.dtype()
        )));
    }
    let size: [usize; 2] = t.shape().try_into().map_err(|_| {
        bad(format!(
            "'{name}' has shape {:?}, expected [S, S]",
            t.shape()
        ))
    })?;
    Ok(GroundTruth {
        size,
        classes: t.data().to_vec(),
    })
}

/// `points` [P, 4] f32 with `point_offsets` [N + 1] (u32, i32 or i64).
fn point_clouds(
    points: &safetensors::tensor::TensorView,
    offsets: Option<safetensors::tensor::TensorView>,
) -> Result<PointClouds> {
    if points.dtype() != Dtype::F32 {
        return Err(bad(format!(
            "'points' has dtype {:?}, expected F32",
            points.dtype()
        )));
    }
    if points.shape().len() != 2 || points.shape()[1] != 4 {
        return Err(bad(format!(
            "'points' has shape {:?}, expected [P, 4] (x, y, z, intensity)",
            points.shape()
        )));
    }
    let Some(o) = offsets else {
        return Err(bad(
            "'points' needs 'point_offsets' [N + 1]: where each agent's points start",
        ));
    };
    if o.shape().len() != 1 {
        return Err(bad(format!(
            "'point_offsets' has shape {:?}, expected [N + 1]",
            o.shape()
        )));
    }
    let offsets: Vec<i64> = match o.dtype() {
        Dtype::I64 => bytemuck::pod_collect_to_vec(o.data()),
        Dtype::I32 => bytemuck::pod_collect_to_vec::<u8, i32>(o.data())
            .into_iter()
            .map(i64::from)
            .collect(),
        Dtype::U32 => bytemuck::pod_collect_to_vec::<u8, u32>(o.data())
            .into_iter()
            .map(i64::from)
            .collect(),
        d => {
            return Err(bad(format!(
                "'point_offsets' has dtype {d:?}, expected I64, I32 or U32"
            )))
        }
    };
    if let Some((i, v)) = offsets.iter().enumerate().find(|(_, &v)| v < 0) {
        return Err(bad(format!(
            "'point_offsets' entry {i} is {v}: offsets are row numbers, never negative"
        )));
    }
    Ok(PointClouds {
        points: bytemuck::pod_collect_to_vec(points.data()),
        offsets: offsets.into_iter().map(|v| v as usize).collect(),
    })
}

/// `gt_boxes` [K, 7] f32 or f64.
fn truth_boxes(t: &safetensors::tensor::TensorView) -> Result<Vec<TruthBox>> {
    if t.shape().len() != 2 || t.shape()[1] != 7 {
        return Err(bad(format!(
            "'gt_boxes' has shape {:?}, expected [K, 7] (x, y, z, h, w, l, yaw)",
            t.shape()
        )));
    }
    Ok(doubles("gt_boxes", t)?
        .chunks(7)
        .map(|c| std::array::from_fn(|k| c[k] as f32))
        .collect())
}

/// Truth boxes finite, within [`MAX_POINT_METRES`], of positive size at most 100 m.
fn check_truth_boxes(boxes: &[TruthBox]) -> Result<()> {
    for (k, b) in boxes.iter().enumerate() {
        if b.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!(
                "truth box {k} holds NaN or infinite values: {b:?}"
            )));
        }
        if b[..3].iter().any(|v| v.abs() > MAX_POINT_METRES) {
            return Err(bad(format!(
                "truth box {k} lies {:e} m away, beyond the {MAX_POINT_METRES:e} m a box may: {b:?}",
                b[..3].iter().fold(0f32, |m, v| m.max(v.abs()))
            )));
        }
        if !(b[3] > 0.0 && b[4] > 0.0 && b[5] > 0.0) || b[3..6].iter().any(|&v| v > 100.0) {
            return Err(bad(format!(
                "truth box {k} has size h {} w {} l {}: each must be positive and at most 100 m",
                b[3], b[4], b[5]
            )));
        }
    }
    Ok(())
}
