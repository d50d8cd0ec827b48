//! The engine: built once from a weights file on one GPU context, then run frame after frame.
//! Every buffer, pipeline and bind group is made in `Engine::new`; a frame is a few uploads, one
//! command submission and one readback of what was asked for (a typed `gpu::ReadPlan`).

use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{
    GpuContext, Handle, PendingRead, ReadPlan, Readback, Schedule, StageTimer, Tensor,
};
use crate::model::comoe::{diagnostics, ComoeGpu, ComoeInputs, ComoeReads, Diagnostics};
use crate::model::compressor::CompressorGpu;
pub use crate::model::decoder::Segmentation;
use crate::model::decoder::{iou, DecoderGpu, HeadReads};
use crate::model::encoder::{EncoderGpu, EncoderWeights};
use crate::model::geometry::{plan_frame, DropReason, FramePlan};
use crate::model::lidar::{DetectionHeadGpu, LidarGpu};
use crate::model::stage::{FrameSpec, Stage, Stamps};
use crate::model::sttf::{SttfBuffers, SttfGpu};
use crate::model::swap_fusion::SwapFusionGpu;
use crate::model::{ModelConfig, ModelWeights, Weights};
use crate::ops::transpose::transpose;
use crate::ops::warp::pack_maps;
use crate::scene::Scene;

/// The most stages a frame runs: an encoder (camera or LiDAR), the NaiveCompressor, warp,
/// SwapFusion, CoMoE + FusionModule, a head (decoder and heads, or the detection head).
const MAX_STAGES: usize = 6;

/// Frames in flight at once unless [`Engine::set_stream_depth`] says otherwise: frame t+1
/// submitted while frame t is read back.
pub const STREAM_DEPTH: usize = 2;
/// The most frames [`Engine::set_stream_depth`] allows in flight (a readback buffer each).
pub const MAX_STREAM_DEPTH: usize = 8;

static NEXT_ENGINE_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// A frame submitted by [`Engine::submit`], received by [`Engine::receive`]: its engine and
/// its place in submission order (`seq`, from 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ticket {
    engine: u64,
    seq: u64,
}

impl Ticket {
    /// The frame's place in its engine's submission order.
    pub fn seq(&self) -> u64 {
        self.seq
    }
}

/// A submitted frame: what `receive` needs, kept with the frame since the engine's own state
/// belongs to the next frame by then.
struct InFlight {
    seq: u64,
    slot: usize,
    index: wgpu::SubmissionIndex,
    pending: PendingRead,
    reads: FrameReads,
    options: RunOptions,
    used: usize,
    cav: Vec<f32>,
    selection: crate::model::geometry::Selection,
    stage_names: Vec<&'static str>,
    truth: Truth,
}

/// A scene's ground truth, copied at submission (the scene may be gone by `receive`).
struct Truth {
    dynamic: Option<crate::scene::GroundTruth>,
    statics: Option<crate::scene::GroundTruth>,
    boxes: Option<Vec<crate::scene::TruthBox>>,
}

/// Frames as a stream ([`Engine::stream`]): each [`Stream::push`] submits a frame and, once
/// `stream_depth` frames are pending, returns the oldest (with depth 2, frame t-1 as frame t
/// is submitted), so that frame t's readback and host work overlap frame t+1's uploads and
/// GPU work. Results come strictly in push order, one per push; a frame that fails (a scene
/// `run` refuses, a non-finite result, the wait limit) is its own `Err` in its place and the
/// stream goes on. [`Stream::finish`] returns the rest. Dropping a stream drops its frames
/// in flight without waiting for them ([`Engine::drop_in_flight`]).
pub struct Stream<'e> {
    engine: &'e mut Engine,
    /// Pushed frames not yet returned, oldest first: a ticket, or the error of a frame that
    /// was refused at submission (it holds its place in the order, not a readback slot).
    pending: std::collections::VecDeque<Result<Ticket>>,
}

impl Stream<'_> {
    /// Submit `scene`; return the oldest pending frame's result once `stream_depth` are
    /// pending, else `None` (the first `stream_depth - 1` pushes).
    pub fn push(&mut self, scene: &Scene, options: RunOptions) -> Option<Result<Frame>> {
        let submitted = self.engine.submit(scene, options);
        self.pending.push_back(submitted);
        if self.pending.len() >= self.engine.stream_depth() {
            self.pop_oldest()
        } else {
            None
        }
    }

    /// Frames pushed and not yet returned.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// The results of the frames still pending, in push order.
    pub fn finish(mut self) -> Vec<Result<Frame>> {
        std::iter::from_fn(|| self.pop_oldest()).collect()
    }

    fn pop_oldest(&mut self) -> Option<Result<Frame>> {
        Some(match self.pending.pop_front()? {
            Ok(ticket) => self.engine.receive(ticket),
            Err(e) => Err(e),
        })
    }
}

impl Drop for Stream<'_> {
    fn drop(&mut self) {
        self.engine.drop_in_flight();
    }
}

/// What a frame should read back besides the fused map.
#[derive(Clone, Copy, Debug, Default)]
pub struct RunOptions {
    /// Also return the warped slot maps, the ROI masks and F_c.
    pub dump: bool,
    /// Run CoMoE's per-expert path and return the experts, PCD and DEML.
    pub diagnostics: bool,
    /// Also return the per-class probabilities (the class maps always come back).
    pub probabilities: bool,
}

/// Per-frame IoU, as CoBEVT scores it, for the classes whose truth the scene carries.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Iou {
    pub vehicle: Option<f64>,
    pub road: Option<f64>,
    pub lane: Option<f64>,
}

/// The result of one frame.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The fused map [C, H, W], the decoder's input: the FusionModule's output, or F_c for a
    /// plain CoBEVT model.
    pub fused: Vec<f32>,
    /// F_c [C, H, W], SwapFusion's output, with `RunOptions::dump` or `diagnostics`.
    pub f_c: Option<Vec<f32>>,
    /// The CoMoE gate a `[L]` (zero for padded slots with the published fill value), when the
    /// model has CoMoE.
    pub gate: Option<Vec<f32>>,
    /// The FusionModule's squeeze-excitation weights [L + 1] (the slot maps, then F_res).
    pub se_weights: Option<Vec<f32>>,
    /// F_res [C, H, W], CoMoE's output, with `RunOptions::dump`.
    pub f_res: Option<Vec<f32>>,
    /// With `RunOptions::diagnostics` on a CoMoE model.
    pub diagnostics: Option<Diagnostics>,
    /// [L, C, H, W] with `RunOptions::dump`.
    pub warped: Option<Vec<f32>>,
    /// [L, H, W] with `RunOptions::dump`.
    pub roi_mask: Option<Vec<f32>>,
    /// On a model with the NaiveCompressor, with `RunOptions::dump`: each kept agent's
    /// compressed map [kept, C / ratio, H, W] (what a vehicle would send) and its restored map
    /// [kept, C, H, W] (the warp's input), in slot order.
    pub compressed: Option<Vec<f32>>,
    pub restored: Option<Vec<f32>>,
    /// The camera encoder's map of each kept agent [kept, C, H, W] (slot order, before the
    /// warp), with `RunOptions::dump` on a camera scene.
    pub bev: Option<Vec<f32>>,
    /// The segmentation heads' outputs, in the order of the model's heads (none for a model
    /// without a segmentation head).
    pub segmentation: Vec<Segmentation>,
    /// A LiDAR model's detections, by descending score (HEAL's post-processing).
    pub detections: Option<crate::detection::Detections>,
    /// The detection head's raw maps cls [A, H, W], reg [7A, H, W], dir [bins A, H, W], with
    /// `RunOptions::dump` on a LiDAR model.
    pub head_maps: Option<[Vec<f32>; 3]>,
    /// The pillars' canvas of each kept agent [kept, C, ny, nx] (slot order), with
    /// `RunOptions::dump` on a LiDAR scene.
    pub pillars: Option<Vec<f32>>,
    /// AP at 0.3, 0.5 and 0.7 of this frame's detections against its truth boxes, when the
    /// scene has some (None at a threshold when no truth box counts).
    pub ap: Option<Vec<Option<f64>>>,
    /// GPU time per stage in milliseconds, where the adapter has timestamps.
    pub stage_ms: Vec<(&'static str, f64)>,
    /// IoU against the scene's ground truth, when it has some.
    pub iou: Option<Iou>,
    /// Scene index of the agent in each used slot (slot 0 the ego).
    pub kept: Vec<usize>,
    /// Agents of the scene that got no slot, with the reason.
    pub dropped: Vec<(usize, DropReason)>,
}

pub struct Engine {
    ctx: Arc<GpuContext>,
    identity: crate::model::weights::ModelIdentity,
    config: ModelConfig,
    /// Agent maps as received, [L, C, H, W], padded slots zero.
    raw: Tensor,
    /// Per-slot sampling maps of the warp and of the ROI mask (two vec4 each).
    feature_maps: Tensor,
    roi_maps: Tensor,
    cav: Tensor,
    /// SwapFusion's inputs: aligned maps [L, C, H, W] and mask [L, H, W].
    warped: Tensor,
    mask: Tensor,
    f_c: Tensor,
    /// The readback ring: one staging buffer per frame in flight (`stream_depth`), each sized
    /// for a frame that asks for everything; whole-frame calls use the first.
    readbacks: Vec<wgpu::Buffer>,
    /// Frames submitted and not yet received, oldest first (consecutive `seq`s).
    in_flight: std::collections::VecDeque<InFlight>,
    next_seq: u64,
    /// Tells this engine's tickets from another's.
    id: u64,
    /// The NaiveCompressor over the slots' maps (`raw` to its restored maps, which the warp
    /// then reads), when the model has one.
    compressor: Option<CompressorGpu>,
    /// STTF warp and ROI mask.
    align: SttfGpu,
    /// `fuse`'s alternative to the warp: the given maps to SwapFusion's token-major input.
    to_tokens: Schedule,
    fusion: SwapFusionGpu,
    comoe: Option<ComoeGpu>,
    /// The segmentation head (decoder and heads), when the model has one.
    decoder: Option<DecoderGpu>,
    timer: Option<StageTimer>,
    /// The camera encoder's weights, and its GPU side, built at the first camera frame for
    /// that frame's camera layout (rebuilt only if a later frame has another).
    encoder_weights: Option<EncoderWeights>,
    encoder: Option<EncoderGpu>,
    /// The LiDAR encoder (its voxeliser on the host) and the detection head, on a LiDAR model.
    lidar: Option<LidarGpu>,
    voxelizer: Option<crate::points::Voxelizer>,
    detection: Option<DetectionHeadGpu>,
    detection_params: Option<crate::detection::DetectionParams>,
    anchors: Vec<crate::detection::Box7>,
}

impl Engine {
    /// Load a weights file and build the engine on `ctx`.
    pub fn load(ctx: Arc<GpuContext>, path: impl AsRef<Path>) -> Result<Self> {
        Self::new(ctx, &Weights::open(path)?)
    }

    pub fn new(ctx: Arc<GpuContext>, weights: &Weights) -> Result<Self> {
        // The pipelines the last run asked for, made beside the weight checks (detached: the
        // build waits only for those it reaches before they are done), and compiled on helper
        // devices where the adapter compiles at first dispatch (waited for at the end).
        drop(ctx.create_remembered_pipelines());
        ctx.compile_remembered_ahead();
        // Every tensor is read and checked on the host before anything reaches the GPU.
        let model = ModelWeights::load(weights)?;
        let mut engine = build_settled(&ctx, || Self::assemble(ctx.clone(), weights, &model))?;
        engine.encoder_weights = model.encoder;
        // Every pipeline of the frame is made: helpers compile them, waited for, where the
        // adapter would only at the first frame's dispatches (lavapipe).
        engine.ctx.compile_ahead();
        engine.ctx.save_caches();
        Ok(engine)
    }

    /// The engine's GPU side for `model`, every buffer, pipeline and bind group of a frame
    /// made (the camera encoder's at its first camera input; its weights are the caller's to
    /// add).
    fn assemble(ctx: Arc<GpuContext>, weights: &Weights, model: &ModelWeights) -> Result<Self> {
        let config = weights.config.clone();
        let fusion_weights = &model.fusion;
        let (l, c, h, w_) = (
            config.slots(),
            config.channels(),
            config.height(),
            config.width(),
        );
        let w = w_;
        let raw = ctx.tensor("frame.raw", &[l, c, h, w]);
        let feature_maps = ctx.tensor("frame.feature_maps", &[l, 8]);
        let roi_maps = ctx.tensor("frame.roi_maps", &[l, 8]);
        let cav = ctx.tensor("frame.cav", &[l]);
        let warped = ctx.tensor("frame.warped", &[l, c, h, w]);
        let mask = ctx.tensor("frame.mask", &[l, h, w]);
        // How many leading slots hold agents (one u32, written per frame by
        // `SwapFusionGpu::set_key_slots`): the warp and the attention key loops stop there.
        let key_slots = ctx.tensor_from("frame.key_slots", &[1], &[l as u32]);
        let f_c = ctx.tensor("frame.f_c", &[c, h, w]);
        let fusion = SwapFusionGpu::new(&ctx, &config, fusion_weights, &mask, &key_slots, &f_c)?;
        let mut to_tokens = Schedule::new();
        to_tokens.push(transpose(
            &ctx,
            "fuse.to_tokens",
            &warped,
            fusion.tokens(),
            (l, c, h * w),
        )?);
        // The compressor, where the model has one, sits between the agents' maps and the warp
        // (the official forward compresses each agent's map before it regroups and warps).
        let compressor = match &model.compressor {
            Some(w) => Some(CompressorGpu::new(&ctx, &config, w, &raw)?),
            None => None,
        };
        // The warp writes the maps channel-first (`warped`, for CoMoE and the outputs) and
        // token-major (SwapFusion's input).
        let align = SttfGpu::new(
            &ctx,
            &config,
            SttfBuffers {
                raw: compressor.as_ref().map_or(&raw, |k| k.restored()),
                feature_maps: &feature_maps,
                roi_maps: &roi_maps,
                cav: &cav,
                key_slots: &key_slots,
                warped: &warped,
                tokens: fusion.tokens(),
                mask: &mask,
            },
        )?;
        let comoe = match &model.comoe {
            Some(w) => {
                let input = ComoeInputs {
                    warped: &warped,
                    cav: &cav,
                    used: &key_slots,
                    f_c: &f_c,
                };
                Some(ComoeGpu::new(&ctx, &config, w, input)?)
            }
            None => None,
        };
        let fused = comoe.as_ref().map_or(&f_c, |d| &d.fused);
        let decoder = match &model.decoder {
            Some(w) => Some(DecoderGpu::new(&ctx, &config, w, fused)?),
            None => None,
        };
        let lidar = match &model.lidar {
            Some(w) => Some(LidarGpu::new(&ctx, w, l, &raw)?),
            None => None,
        };
        let voxelizer = config
            .lidar
            .as_ref()
            .map(|c| crate::points::Voxelizer::new(c.pillar_grid()));
        let detection = match &model.detection {
            Some(w) => Some(DetectionHeadGpu::new(&ctx, w, fused, (h, w_))?),
            None => None,
        };
        // Post-processing's parameters and anchors, once: a frame only reads them.
        let detection_params = config.detection_params();
        let anchors = detection_params
            .as_ref()
            .map_or_else(Vec::new, |p| p.anchors());
        // One pair of stamps per stage a frame can run (`stages`).
        let timer = StageTimer::new(&ctx, MAX_STAGES);
        ctx.take_errors("building the engine")?;
        let mut engine = Engine {
            ctx,
            identity: weights.identity.clone(),
            config,
            raw,
            feature_maps,
            roi_maps,
            cav,
            warped,
            mask,
            f_c,
            readbacks: Vec::new(),
            in_flight: std::collections::VecDeque::new(),
            next_seq: 0,
            id: NEXT_ENGINE_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            compressor,
            align,
            to_tokens,
            fusion,
            comoe,
            decoder,
            timer,
            encoder_weights: None,
            encoder: None,
            lidar,
            voxelizer,
            detection,
            detection_params,
            anchors,
        };
        let everything = RunOptions {
            dump: true,
            diagnostics: true,
            probabilities: true,
        };
        let camera = model.encoder.is_some() || engine.lidar.is_some();
        let bytes = engine.read_plan(everything, camera).0.bytes();
        engine.readbacks = (0..STREAM_DEPTH)
            .map(|_| engine.ctx.staging("frame.readback", bytes))
            .collect();
        engine.ctx.take_errors("making the readback buffers")?;
        Ok(engine)
    }

    /// Whether the model has CoMoE and the FusionModule (else it runs as plain CoBEVT).
    pub fn has_comoe(&self) -> bool {
        self.comoe.is_some()
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// What the model is: its name, the fingerprint of its weights file, its training.
    pub fn identity(&self) -> &crate::model::weights::ModelIdentity {
        &self.identity
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// The frame's stages in the order they run: the one list that recording, the dispatch
    /// count, the GPU time per stage and the per-dispatch profile all read. A stage that a
    /// frame does not need says so (`Stage::runs`).
    fn stages(&self) -> Vec<&dyn Stage> {
        let mut list: Vec<&dyn Stage> = Vec::with_capacity(MAX_STAGES);
        if let Some(e) = &self.encoder {
            list.push(e);
        }
        if let Some(e) = &self.lidar {
            list.push(e);
        }
        if let Some(k) = &self.compressor {
            list.push(k);
        }
        list.push(&self.align);
        list.push(&self.fusion);
        if let Some(c) = &self.comoe {
            list.push(c);
        }
        if let Some(d) = &self.decoder {
            list.push(d);
        }
        if let Some(d) = &self.detection {
            list.push(d);
        }
        list
    }

    /// Dispatches in one frame of `run` of a features scene with every slot used (all
    /// recorded into a single submission); see [`Engine::dispatches`] for a given frame.
    pub fn dispatches_per_frame(&self) -> usize {
        self.dispatches(&FrameSpec {
            used: self.config.slots(),
            ..FrameSpec::default()
        })
    }

    /// The stages `frame` runs, in order.
    fn stages_for(&self, frame: &FrameSpec) -> Vec<&dyn Stage> {
        self.stages()
            .into_iter()
            .filter(|s| s.runs(frame))
            .collect()
    }

    /// Dispatches of one frame: every stage that runs, each as many times as it runs.
    pub fn dispatches(&self, frame: &FrameSpec) -> usize {
        self.stages_for(frame)
            .iter()
            .map(|s| {
                s.steps(frame)
                    .iter()
                    .map(|st| st.dispatches())
                    .sum::<usize>()
            })
            .sum()
    }

    /// One frame from a scene: select and pad the agents, warp them into the ego frame, fuse.
    /// Takes `&mut self`: a frame owns the engine's buffers until its results are read back.
    /// It is [`Engine::submit`] then [`Engine::receive`], and refused while streamed frames
    /// are in flight (receive them first).
    pub fn run(&mut self, scene: &Scene, options: RunOptions) -> Result<Frame> {
        self.idle("Engine::run")?;
        let ticket = self.submit(scene, options)?;
        self.receive(ticket)
    }

    /// Validate, upload, record and submit one frame without waiting for it: its results
    /// come back from [`Engine::receive`], frames strictly in submission order. At most
    /// [`Engine::stream_depth`] frames are in flight; one more is refused (`Error::Stream`)
    /// until the oldest is received. A scene `run` refuses is refused here, with nothing put
    /// in flight.
    ///
    /// Why nothing but the readback is double-buffered: every per-frame input (agent maps or
    /// cameras or pillars, sampling maps, cav flags, key slots and their grids) is written with
    /// `Queue::write_buffer`, which runs on the queue's timeline at the start of the next
    /// submission, after every submission before it has finished with the buffer; the GPU runs
    /// one queue's frames one after another, so frame t+1's uploads, intermediates and
    /// timestamps never meet frame t's commands. What the host reads is the other way round:
    /// frame t's staging buffer must keep its bytes until `receive` maps it, while frame t+1's
    /// copy lands, so each frame in flight has its own readback slot (a ring of
    /// `stream_depth` buffers made when the engine is built), and everything `receive` needs
    /// of the host's side (the kept agents, cav flags, stage names, the scene's truth, where
    /// each result lies) is kept with the frame, not read from the engine.
    pub fn submit(&mut self, scene: &Scene, options: RunOptions) -> Result<Ticket> {
        let depth = self.readbacks.len();
        if self.in_flight.len() >= depth {
            return Err(Error::Stream(format!(
                "{} frames are in flight, the stream's depth: receive frame {} before submitting another",
                self.in_flight.len(),
                self.in_flight.front().map_or(0, |f| f.seq)
            )));
        }
        let FramePlan { selection, cav, .. } = self.upload(scene)?;
        let used = selection.kept.len();

        let camera_frame = scene.cameras.is_some();
        let lidar_frame = scene.points.is_some();
        let frame = FrameSpec {
            used,
            camera: camera_frame,
            lidar: lidar_frame,
            diagnostics: options.diagnostics,
        };
        // The stages in order, each its own passes (timestamped where the adapter can); camera
        // input is encoded into the slots of `raw` first, in the same submission.
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        let stages: Vec<&dyn Stage> = self
            .stages()
            .into_iter()
            .filter(|s| s.runs(&frame))
            .collect();
        for (i, stage) in stages.iter().enumerate() {
            let stamps = self.timer.as_ref().map(|t| Stamps {
                set: &t.set,
                begin: 2 * i as u32,
                end: 2 * i as u32 + 1,
            });
            stage.record(&mut encoder, &frame, stamps);
        }
        if let Some(t) = &self.timer {
            t.resolve(&mut encoder, stages.len());
        }
        let stage_names: Vec<&'static str> = stages.iter().map(|s| s.name()).collect();
        // Read back only what was asked for, in one copy list after the passes, into this
        // frame's own slot: the frames in flight are consecutive, at most `depth` of them.
        let seq = self.next_seq;
        let slot = (seq % depth as u64) as usize;
        let (plan, reads) = self.read_plan(options, camera_frame || lidar_frame);
        let pending = plan.record(&mut encoder, &self.readbacks[slot]);
        let index = self.ctx.submit("frame", encoder)?;
        self.next_seq += 1;
        self.in_flight.push_back(InFlight {
            seq,
            slot,
            index,
            pending,
            reads,
            options,
            used,
            cav,
            selection,
            stage_names,
            truth: Truth {
                dynamic: scene.gt_dynamic.clone(),
                statics: scene.gt_static.clone(),
                boxes: scene.gt_boxes.clone(),
            },
        });
        Ok(Ticket {
            engine: self.id,
            seq,
        })
    }

    /// Wait for the oldest frame in flight (`ticket` must be it: frames come back in
    /// submission order) and build its results, while the frames submitted after it keep
    /// running on the GPU. A frame that failed (the wait limit, counted from this call; a
    /// non-finite result) returns its error here and leaves the others in flight as they
    /// were. A ticket out of turn is refused and changes nothing.
    pub fn receive(&mut self, ticket: Ticket) -> Result<Frame> {
        if ticket.engine != self.id {
            return Err(Error::Stream(format!(
                "ticket of frame {} belongs to another engine",
                ticket.seq
            )));
        }
        match self.in_flight.front().map(|f| f.seq) {
            Some(oldest) if ticket.seq == oldest => {}
            Some(oldest) if ticket.seq > oldest => {
                return Err(Error::Stream(format!(
                    "frames come back in submission order: receive frame {oldest} before frame {}",
                    ticket.seq
                )))
            }
            _ => {
                return Err(Error::Stream(format!(
                    "frame {} was already received (or dropped with its stream)",
                    ticket.seq
                )))
            }
        }
        let f = self.in_flight.pop_front().expect("checked above");
        self.ctx.wait("frame", &f.index)?;
        let back = f
            .pending
            .read(&self.ctx, &self.readbacks[f.slot], &f.index)?;
        self.frame_results(
            back,
            f.reads,
            f.options,
            f.used,
            &f.cav,
            &f.stage_names,
            &f.truth,
        )
        .map(|mut frame| {
            frame.kept = f.selection.kept;
            frame.dropped = f.selection.dropped;
            frame
        })
    }

    /// Frames submitted and not yet received.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// How many frames may be in flight at once (2 unless [`Engine::set_stream_depth`]).
    pub fn stream_depth(&self) -> usize {
        self.readbacks.len()
    }

    /// Set how many frames may be in flight at once (1 to [`MAX_STREAM_DEPTH`]): one
    /// readback buffer each, made here, never per frame. Refused while frames are in flight.
    pub fn set_stream_depth(&mut self, depth: usize) -> Result<()> {
        self.idle("Engine::set_stream_depth")?;
        if !(1..=MAX_STREAM_DEPTH).contains(&depth) {
            return Err(Error::Stream(format!(
                "a stream depth of {depth}: it is 1 to {MAX_STREAM_DEPTH} frames"
            )));
        }
        let bytes = self.readbacks[0].size();
        self.readbacks.truncate(depth);
        while self.readbacks.len() < depth {
            self.readbacks
                .push(self.ctx.staging("frame.readback", bytes));
        }
        self.ctx.take_errors("making the readback buffers")
    }

    /// Forget the frames in flight without waiting for them (what dropping a [`Stream`]
    /// does): their results are never read; their work finishes on the GPU behind nothing
    /// the host waits for, and the next frame's copy into their readback slots is queued
    /// after it. Returns how many were dropped.
    pub fn drop_in_flight(&mut self) -> usize {
        let n = self.in_flight.len();
        self.in_flight.clear();
        n
    }

    /// A stream of frames on this engine: [`Stream::push`] submits a frame and returns the
    /// one `stream_depth - 1` pushes before it. Refused while frames are in flight.
    pub fn stream(&mut self) -> Result<Stream<'_>> {
        self.idle("Engine::stream")?;
        Ok(Stream {
            engine: self,
            pending: std::collections::VecDeque::new(),
        })
    }

    /// Whole-frame calls (`run`, `encode`, `fuse`, ...) use the first readback slot and wait
    /// for the queue: not while streamed frames are in flight.
    fn idle(&self, what: &str) -> Result<()> {
        match self.in_flight.front() {
            None => Ok(()),
            Some(f) => Err(Error::Stream(format!(
                "{what} while {} streamed frames are in flight: receive them first (frame {} is next)",
                self.in_flight.len(),
                f.seq
            ))),
        }
    }

    /// A frame's results from its readback: what `run` did after the wait, on the host.
    #[allow(clippy::too_many_arguments)]
    fn frame_results(
        &self,
        back: Readback,
        reads: FrameReads,
        options: RunOptions,
        used: usize,
        cav: &[f32],
        stage_names: &[&'static str],
        truth: &Truth,
    ) -> Result<Frame> {
        let c = self.config.channels();
        let fused = back.f32(reads.fused);
        let f_c = reads.f_c.map(|h| back.f32(h));
        let (warped, roi_mask) = (
            reads.warped.map(|h| back.f32(h)),
            reads.mask.map(|h| back.f32(h)),
        );
        let (gate, se_weights, f_res, experts) = match (&self.comoe, &reads.comoe) {
            (Some(m), Some(r)) => {
                let out = m.read(&back, r, self.config.slots());
                (Some(out.gate), Some(out.se_weights), out.f_res, out.experts)
            }
            _ => (None, None, None, None),
        };
        let diagnostics = match (experts, &f_c) {
            (Some(experts), Some(f_c)) => Some(diagnostics(&experts, f_c, cav, c)),
            _ => None,
        };
        let segmentation: Vec<Segmentation> = match (&self.decoder, &reads.segmentation) {
            (Some(d), Some(r)) => d.read(&back, r),
            _ => Vec::new(),
        };
        let stage_ms = match (&self.timer, reads.timer) {
            (Some(t), Some(h)) => {
                let ms = t.millis(back.bytes(h), stage_names.len());
                stage_names.iter().copied().zip(ms).collect()
            }
            _ => Vec::new(),
        };
        // Whatever the input, a result holding NaN or infinity is a failure, never an output.
        let probabilities = segmentation.iter().filter_map(|s| s.prob.as_deref());
        for (what, values) in [("the fused map", &fused[..])]
            .into_iter()
            .chain(probabilities.map(|p| ("the class probabilities", p)))
        {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite(format!(
                    "{what} holds a non-finite value ({}) at index {i}: the model overflows on this input; no result is returned",
                    values[i]
                )));
            }
        }
        let iou = iou_of(truth, &segmentation);
        let (detections, head_maps, ap) = match (&self.detection, reads.heads) {
            (Some(d), Some(h)) => {
                let all = back.f32(h);
                let [a, r, b] = d.channels;
                let area = self.config.height() * self.config.width();
                let (cls, rest) = all.split_at(a * area);
                let (reg, rest) = rest.split_at(r * area);
                let dir = &rest[..b * area];
                if let Some(i) = all[..(a + r + b) * area]
                    .iter()
                    .position(|v| !v.is_finite())
                {
                    return Err(Error::NonFinite(format!(
                        "the detection head's maps hold a non-finite value at index {i}: the model overflows on this input; no result is returned"
                    )));
                }
                let params = self.detection_params.as_ref().expect("a LiDAR model");
                let found = crate::detection::postprocess(
                    params,
                    &self.anchors,
                    &crate::detection::HeadMaps { cls, reg, dir },
                );
                let ap = truth.boxes.as_ref().map(|truth| {
                    let mut acc = crate::detection::ApAccumulator::default();
                    acc.add(&found, &crate::detection::countable_truth(params, truth));
                    (0..acc.thresholds().len()).map(|t| acc.ap(t)).collect()
                });
                let maps = options
                    .dump
                    .then(|| [cls.to_vec(), reg.to_vec(), dir.to_vec()]);
                (Some(found), maps, ap)
            }
            _ => (None, None, None),
        };
        let pillars = match (&self.lidar, reads.pillars) {
            (Some(l), Some(h)) => {
                let mut v = back.f32(h);
                v.truncate(used * l.canvas_len());
                Some(v)
            }
            _ => None,
        };
        let area = self.config.height() * self.config.width();
        let (compressed, restored) = match (&self.compressor, reads.compressed) {
            (Some(k), Some((a, b))) => {
                let mut restored = back.f32(b);
                restored.truncate(used * c * area);
                (Some(k.unpad(&back.f32(a), used, area)), Some(restored))
            }
            _ => (None, None),
        };
        let bev = match reads.bev {
            Some(h) => {
                let mut maps = back.f32(h);
                maps.truncate(used * c * self.config.height() * self.config.width());
                Some(maps)
            }
            _ => None,
        };
        Ok(Frame {
            bev,
            detections,
            head_maps,
            pillars,
            ap,
            stage_ms,
            iou,
            fused,
            f_c,
            gate,
            se_weights,
            f_res,
            diagnostics,
            segmentation,
            warped,
            roi_mask,
            compressed,
            restored,
            // Set by `receive`, which owns the selection.
            kept: Vec::new(),
            dropped: Vec::new(),
        })
    }

    /// The camera encoder alone: each agent of `cameras` to its BEV map, [N, C, H, W] (N at most
    /// the model's slots), in one submission. A vehicle encodes its own cameras and sends the
    /// map; the ego fuses the maps it receives with its own through [`Engine::run`] on a
    /// features scene.
    pub fn encode(&mut self, cameras: &crate::scene::Cameras) -> Result<Vec<f32>> {
        self.idle("Engine::encode")?;
        if self.encoder_weights.is_none() {
            return Err(Error::Scene(
                "the model has no camera encoder (no encoder.* / fax.* tensors)".into(),
            ));
        }
        cameras.check()?;
        let n = cameras.shape[0];
        let slots = self.config.slots();
        if n == 0 || n > slots {
            return Err(Error::Scene(format!(
                "{n} agents' cameras: one call encodes 1 to {slots} (the model's slots)"
            )));
        }
        self.build_encoder(cameras)?;
        let (weights, gpu) = self.encoder_parts();
        for agent in 0..n {
            gpu.write(&self.ctx, weights, cameras, agent, agent)?;
        }
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        let frame = FrameSpec {
            used: n,
            camera: true,
            lidar: false,
            diagnostics: false,
        };
        gpu.record(&mut encoder, &frame, None);
        let mut plan = ReadPlan::new();
        let maps = plan.add(self.raw.buffer());
        let mut out = plan
            .submit(&self.ctx, "encoding", encoder, &self.readbacks[0])?
            .f32(maps);
        out.truncate(n * (gpu.map_bytes() / 4) as usize);
        if let Some(i) = out.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite(format!(
                "the encoder's BEV maps hold a non-finite value at index {i}: the model overflows on these images"
            )));
        }
        Ok(out)
    }

    /// SwapFusion on already-aligned maps: `features` [L, C, H, W] (padded slots zero) and
    /// `mask` [L, H, W] (1 where a slot's cell is real). Returns F_c [C, H, W].
    pub fn fuse(&mut self, features: &[f32], mask: &[f32]) -> Result<Vec<f32>> {
        self.idle("Engine::fuse")?;
        let (l, c, h, w) = (
            self.config.slots(),
            self.config.channels(),
            self.config.height(),
            self.config.width(),
        );
        if features.len() != l * c * h * w {
            return Err(Error::Input(format!(
                "features hold {} values, the model takes [{l}, {c}, {h}, {w}] = {}",
                features.len(),
                l * c * h * w
            )));
        }
        if mask.len() != l * h * w {
            return Err(Error::Input(format!(
                "mask holds {} values, the model takes [{l}, {h}, {w}] = {}",
                mask.len(),
                l * h * w
            )));
        }
        if let Some(i) = features.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "features hold a non-finite value at slot {}, channel {}",
                i / (c * h * w),
                (i / (h * w)) % c
            )));
        }
        if mask.iter().any(|&m| m != 0.0 && m != 1.0) {
            return Err(Error::Input("mask values must be 0 or 1".into()));
        }
        if mask[..h * w].iter().any(|&m| m != 1.0) {
            return Err(Error::Input(
                "the ego slot's mask must be all ones (every query needs a key)".into(),
            ));
        }
        let q = &self.ctx.queue;
        q.write_buffer(self.warped.buffer(), 0, bytemuck::cast_slice(features));
        q.write_buffer(self.mask.buffer(), 0, bytemuck::cast_slice(mask));
        // Slots after the last one with any unmasked cell hold no key.
        let key_slots = (0..l)
            .rev()
            .find(|&s| mask[s * h * w..(s + 1) * h * w].iter().any(|&m| m != 0.0))
            .map_or(1, |s| s + 1);
        self.fusion.set_key_slots(&self.ctx, key_slots);
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        let mut pass = encoder.begin_compute_pass(&Default::default());
        self.to_tokens.record_into(&mut pass);
        self.fusion.schedule.record_into(&mut pass);
        drop(pass);
        let mut plan = ReadPlan::new();
        let f_c = plan.add(self.f_c.buffer());
        Ok(plan
            .submit(&self.ctx, "fusion frame", encoder, &self.readbacks[0])?
            .f32(f_c))
    }
}

/// One dispatch of [`Engine::profile_dispatches`]: its stage, label (the layer's tensor
/// name), the kernel that ran, its GPU milliseconds and its floating-point operations
/// (`Step::flops`: 0 for kernels that count none).
#[derive(Clone, Debug)]
pub struct DispatchTime {
    pub stage: &'static str,
    pub label: String,
    pub kernel: &'static str,
    pub ms: f64,
    pub flops: u64,
}

/// What [`Engine::self_check`] compared, and how closely.
#[derive(Clone, Debug)]
pub struct SelfCheck {
    /// The stage held to the CPU reference.
    pub checked: &'static str,
    pub max_abs_diff: f32,
    pub tolerance: f32,
    pub gpu_ms: f64,
    pub reference_ms: f64,
}

impl Engine {
    /// SwapFusion on seeded random maps (the ego and up to two collaborators, the other slots
    /// padded) on the GPU and in the plain Rust CPU reference: a check of this adapter that
    /// needs no files but the weights. `weights` must be the file the engine was built from.
    pub fn self_check(&mut self, weights: &Weights) -> Result<SelfCheck> {
        use crate::model::swap_fusion::{swap_fusion_ref, SwapFusionWeights};
        let cfg = self.config.clone();
        let (l, c, hw) = (cfg.slots(), cfg.channels(), cfg.height() * cfg.width());
        let real = 3.min(l);
        // xorshift64, uniform in [-1, 1): fixed values, so every run checks the same frame.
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
        let t = std::time::Instant::now();
        let fused = self.fuse(&features, &mask)?;
        let gpu_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let fusion = SwapFusionWeights::load(weights, "fusion_net.")?;
        let want = swap_fusion_ref(&cfg, &fusion, &features, &mask);
        let reference_ms = t.elapsed().as_secs_f64() * 1e3;
        let max_abs_diff = fused
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        Ok(SelfCheck {
            checked: "SwapFusion's F_c",
            max_abs_diff,
            tolerance: 1e-4,
            gpu_ms,
            reference_ms,
        })
    }
}

/// Where each part a frame asked for lies in its readback.
struct FrameReads {
    fused: Handle,
    f_c: Option<Handle>,
    warped: Option<Handle>,
    mask: Option<Handle>,
    /// The compressor's compressed and restored maps, with dump.
    compressed: Option<(Handle, Handle)>,
    /// gate, SE weights, F_res (dump), experts (diagnostics)
    comoe: Option<ComoeReads>,
    /// The segmentation head's outputs.
    segmentation: Option<HeadReads>,
    timer: Option<Handle>,
    /// The encoder's maps of the kept agents (in `raw`), with dump on a camera model.
    bev: Option<Handle>,
    /// The detection head's stacked maps (always, on a LiDAR model: post-processing reads
    /// them), and the pillars' canvas with dump.
    heads: Option<Handle>,
    pillars: Option<Handle>,
}

impl Engine {
    /// What a frame with `options` reads back: one list, which also sizes the staging buffer
    /// (the plan of a frame that asks for everything).
    /// `camera`: the frame encodes camera input (with dump, the encoder's maps come back too).
    fn read_plan(&self, options: RunOptions, camera: bool) -> (ReadPlan<'_>, FrameReads) {
        let dump = options.dump;
        let mut plan = ReadPlan::new();
        let reads = FrameReads {
            fused: plan.add(self.comoe.as_ref().map_or(&self.f_c, |d| &d.fused).buffer()),
            f_c: plan.add_if(dump || options.diagnostics, self.f_c.buffer()),
            warped: plan.add_if(dump, self.warped.buffer()),
            mask: plan.add_if(dump, self.mask.buffer()),
            compressed: self.compressor.as_ref().filter(|_| dump).map(|k| {
                (
                    plan.add(k.compressed().buffer()),
                    plan.add(k.restored().buffer()),
                )
            }),
            comoe: self
                .comoe
                .as_ref()
                .map(|d| d.plan(&mut plan, dump, options.diagnostics)),
            segmentation: self
                .decoder
                .as_ref()
                .map(|d| d.plan(&mut plan, options.probabilities, dump)),
            timer: self.timer.as_ref().map(|t| plan.add(&t.resolved)),
            bev: plan.add_if(dump && camera, self.raw.buffer()),
            heads: self.detection.as_ref().map(|d| plan.add(d.maps.buffer())),
            pillars: self
                .lidar
                .as_ref()
                .and_then(|l| plan.add_if(dump && camera, l.canvas().buffer())),
        };
        (plan, reads)
    }

    /// The encoder's GPU side for `cameras`' layout: built at the first camera input, rebuilt
    /// only when a later one has another camera count or image size. The model must have an
    /// encoder (the callers check).
    fn build_encoder(&mut self, cameras: &crate::scene::Cameras) -> Result<()> {
        let [_, m, h, w] = cameras.shape;
        if self
            .encoder
            .as_ref()
            .is_none_or(|e| e.cams != m || e.source != (h, w))
        {
            let weights = self.encoder_weights.as_ref().expect("a camera model");
            self.encoder = None; // its buffers go before the new ones are made
            let ctx = &self.ctx;
            let build = || {
                let gpu = EncoderGpu::new(
                    ctx,
                    weights,
                    m,
                    (h, w),
                    self.config.slots(),
                    self.raw.buffer(),
                );
                // Buffers beyond the adapter's limits are the fault to name, whatever else
                // failed.
                ctx.take_capacity()?;
                let gpu = gpu?;
                ctx.take_errors("building the camera encoder")?;
                Ok::<_, Error>(gpu)
            };
            let gpu = build_settled(ctx, build)?;
            // Its pipelines compiled on helper devices, as the engine's own were at the build.
            self.ctx.compile_ahead();
            self.ctx.save_caches();
            self.encoder = Some(gpu);
        }
        Ok(())
    }

    fn encoder_parts(&self) -> (&EncoderWeights, &EncoderGpu) {
        (
            self.encoder_weights.as_ref().expect("a camera model"),
            self.encoder.as_ref().expect("built by build_encoder"),
        )
    }

    /// Validate `scene`, plan its frame and write its inputs to the GPU.
    fn upload(&mut self, scene: &Scene) -> Result<FramePlan> {
        let plan = check_scene(&self.config, scene)?;
        if let (Some(points), Some(gpu), Some(vox)) =
            (&scene.points, &self.lidar, self.voxelizer.as_mut())
        {
            // Each slot's pillars (an empty grid for padded ones): the frame encodes them
            // into `raw` (see `run`).
            for slot in 0..self.config.slots() {
                let pts = plan
                    .selection
                    .kept
                    .get(slot)
                    .map_or(&[][..], |&i| points.agent(i));
                gpu.write(&self.ctx, slot, vox.voxelize(pts));
            }
        } else {
            self.upload_maps(scene, &plan)?;
        }
        self.upload_plan(&plan);
        Ok(plan)
    }

    /// A camera or BEV scene's inputs: the kept agents' cameras, or their maps into `raw`.
    fn upload_maps(&mut self, scene: &Scene, plan: &FramePlan) -> Result<()> {
        let per_map = self.config.channels() * self.config.height() * self.config.width();
        match &scene.cameras {
            // The kept agents' cameras: the frame encodes them into `raw` (see `run`).
            Some(cameras) => {
                self.build_encoder(cameras)?;
                let (weights, gpu) = self.encoder_parts();
                for (slot, &i) in plan.selection.kept.iter().enumerate() {
                    gpu.write(&self.ctx, weights, cameras, i, slot)?;
                }
            }
            None => {
                for (slot, &i) in plan.selection.kept.iter().enumerate() {
                    let bytes =
                        bytemuck::cast_slice(&scene.features[i * per_map..(i + 1) * per_map]);
                    self.ctx.queue.write_buffer(
                        self.raw.buffer(),
                        (slot * per_map * 4) as u64,
                        bytes,
                    );
                }
            }
        }
        Ok(())
    }

    /// The frame plan's sampling maps, cav flags and key slots.
    fn upload_plan(&self, plan: &FramePlan) {
        let q = &self.ctx.queue;
        q.write_buffer(
            self.feature_maps.buffer(),
            0,
            bytemuck::cast_slice(&pack_maps(&plan.feature_maps)),
        );
        q.write_buffer(
            self.roi_maps.buffer(),
            0,
            bytemuck::cast_slice(&pack_maps(&plan.roi_maps)),
        );
        q.write_buffer(self.cav.buffer(), 0, bytemuck::cast_slice(&plan.cav));
        // Slots past the kept agents keep last frame's raw maps: the warp reads none of them.
        self.fusion
            .set_key_slots(&self.ctx, plan.selection.kept.len());
    }

    /// GPU milliseconds of every dispatch of a frame of `scene` (linear CoMoE path), each
    /// recorded in a pass of its own between two timestamps: for benchmarks, not for frames
    /// (one pass per dispatch). `None` where the adapter has no timestamps.
    /// With `warm_up` false and an empty shader cache, the first dispatch of each pipeline
    /// includes its compilation (lavapipe compiles at first launch): the cold-start profile.
    pub fn profile_dispatches(
        &mut self,
        scene: &Scene,
        warm_up: bool,
    ) -> Result<Option<Vec<DispatchTime>>> {
        self.idle("Engine::profile_dispatches")?;
        if !self.ctx.has_timestamps() {
            return Ok(None);
        }
        let used = if warm_up {
            self.run(scene, RunOptions::default())?.kept.len()
        } else {
            self.upload(scene)?.selection.kept.len()
        };
        let frame = FrameSpec {
            used,
            camera: scene.cameras.is_some(),
            lidar: scene.points.is_some(),
            diagnostics: false,
        };
        let stages: Vec<&dyn Stage> = self
            .stages()
            .into_iter()
            .filter(|s| s.runs(&frame))
            .collect();
        let steps: Vec<(&'static str, &crate::gpu::Step)> = stages
            .iter()
            .flat_map(|s| {
                s.steps(&frame)
                    .into_iter()
                    .flat_map(|step| step.parts())
                    .map(|step| (s.name(), step))
            })
            .collect();
        let timer = StageTimer::new(&self.ctx, steps.len()).expect("timestamps checked");
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        for stage in &stages {
            stage.record_inputs(&mut encoder, &frame);
        }
        for (i, (_, step)) in steps.iter().enumerate() {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(&step.label),
                timestamp_writes: Some(timer.writes(i)),
            });
            step.record_alone(&mut pass);
        }
        timer.resolve(&mut encoder, steps.len());
        let staging = self.ctx.staging("profile", timer.resolved.size());
        encoder.copy_buffer_to_buffer(&timer.resolved, 0, &staging, 0, timer.resolved.size());
        self.ctx.submit_and_wait("profile", encoder)?;
        let ms = timer.millis(
            &self.ctx.read_staging(&staging, timer.resolved.size())?,
            steps.len(),
        );
        Ok(Some(
            steps
                .iter()
                .zip(ms)
                .map(|((stage, step), ms)| DispatchTime {
                    stage,
                    label: step.label.clone(),
                    kernel: step.kernel,
                    ms,
                    flops: step.flops,
                })
                .collect(),
        ))
    }
}

/// IoU of the predicted maps against a frame's ground truth (vehicle from the dynamic head,
/// road and lane from the static one).
fn iou_of(truth: &Truth, segmentation: &[Segmentation]) -> Option<Iou> {
    let mut out = Iou::default();
    let mut any = false;
    for (name, gt) in [("dynamic", &truth.dynamic), ("static", &truth.statics)] {
        let Some(gt) = gt else { continue };
        let Some(pred) = segmentation.iter().find(|s| s.name == name) else {
            continue;
        };
        any = true;
        if name == "dynamic" {
            out.vehicle = Some(iou(&pred.map, &gt.classes, 1));
        } else {
            out.road = Some(iou(&pred.map, &gt.classes, 1));
            out.lane = Some(iou(&pred.map, &gt.classes, 2));
        }
    }
    any.then_some(out)
}

/// Everything about `scene` that can be checked against the model without a GPU: its own
/// validity, its frame plan, and ground truth of the size the model predicts. `Engine::run`
/// calls it; a batch tool can call it first, before building an engine.
pub fn check_scene(config: &ModelConfig, scene: &Scene) -> Result<FramePlan> {
    let plan = plan_frame(config, scene)?;
    let size = config.output_size();
    for (name, gt) in [("dynamic", &scene.gt_dynamic), ("static", &scene.gt_static)] {
        let Some(gt) = gt else { continue };
        match size {
            None => {
                return Err(Error::Scene(format!(
                    "'gt_{name}' is given, but the model has no segmentation head"
                )))
            }
            Some(size) if gt.size != [size, size] => {
                return Err(Error::Scene(format!(
                    "'gt_{name}' is {}x{}, the model predicts {size}x{size}",
                    gt.size[0], gt.size[1]
                )));
            }
            Some(_) => {}
        }
    }
    Ok(plan)
}

/// The ego's side of a frame from messages: who it is, where, when, and its own map (or its
/// cameras, encoded first).
#[derive(Clone, Copy, Debug)]
pub struct Ego<'a> {
    pub agent_id: u32,
    /// The scene format's pose `[x, y, z, roll, yaw, pitch]` (metres, degrees, world frame).
    pub pose: [f64; 6],
    /// The frame's time on the clock the vehicles share, microseconds.
    pub time_us: i64,
    pub input: EgoInput<'a>,
}

#[derive(Clone, Copy, Debug)]
pub enum EgoInput<'a> {
    /// The ego's BEV map [C, H, W], as `Engine::encode` made it.
    Map(&'a [f32]),
    /// The ego's cameras (one agent): encoded in a submission of their own before the frame.
    Cameras(&'a crate::scene::Cameras),
}

/// How a frame from messages runs.
#[derive(Clone, Copy, Debug)]
pub struct MessageOptions {
    /// Messages older than this against the ego's frame time (or as far ahead of it) are
    /// dropped; default [`crate::message::DEFAULT_MAX_AGE_US`] (100 ms).
    pub max_age_us: i64,
    pub run: RunOptions,
}

impl Default for MessageOptions {
    fn default() -> Self {
        MessageOptions {
            max_age_us: crate::message::DEFAULT_MAX_AGE_US,
            run: RunOptions::default(),
        }
    }
}

/// What became of one received message.
#[derive(Clone, Debug, PartialEq)]
pub struct Receipt {
    /// The sender, when the message could be read that far.
    pub agent_id: Option<u32>,
    pub outcome: Outcome,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Accepted into the frame's scene as agent `index` (`Engine::receive_messages`; a run turns it
    /// into `Fused` or `Dropped`).
    Accepted { index: usize },
    /// Fused in this slot of the frame.
    Fused { slot: usize },
    /// Refused on receipt: malformed, another model, another shape, stale, a duplicate id.
    Refused(crate::message::Refusal),
    /// Valid, but the frame's selection dropped it (far, tilted, slots taken by nearer ones).
    Dropped(DropReason),
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Outcome::Accepted { index } => write!(f, "accepted as agent {index} of the scene"),
            Outcome::Fused { slot } => write!(f, "fused in slot {slot}"),
            Outcome::Refused(r) => write!(f, "refused: {r}"),
            Outcome::Dropped(d) => write!(f, "dropped: {d}"),
        }
    }
}

impl Engine {
    /// The fingerprint of the weights file this engine runs, as messages carry it.
    pub fn fingerprint(&self) -> u64 {
        // `Weights` writes it as 16 hex digits of FNV-1a 64; a recorder's empty one reads 0.
        u64::from_str_radix(&self.identity.fingerprint, 16).unwrap_or(0)
    }

    /// The map [C, H, W] this model takes and messages must carry.
    pub fn map_shape(&self) -> [usize; 3] {
        [
            self.config.channels(),
            self.config.height(),
            self.config.width(),
        ]
    }

    /// One vehicle's message of its map [C, H, W] (as `encode` made it), with this model's
    /// fingerprint.
    pub fn message(
        &self,
        agent_id: u32,
        pose: [f64; 6],
        timestamp_us: i64,
        map: &[f32],
        encoding: crate::message::Encoding,
    ) -> Result<crate::message::Message> {
        Ok(crate::message::Message::encode(
            agent_id,
            timestamp_us,
            pose,
            self.fingerprint(),
            self.map_shape(),
            map,
            encoding,
        )?)
    }

    /// Each agent of `cameras` encoded (one submission) into its message: agent k gets
    /// `agent_ids[k]` and `poses[k]`, all the same timestamp.
    pub fn encode_messages(
        &mut self,
        cameras: &crate::scene::Cameras,
        agent_ids: &[u32],
        poses: &[[f64; 6]],
        timestamp_us: i64,
        encoding: crate::message::Encoding,
    ) -> Result<Vec<crate::message::Message>> {
        let n = cameras.shape[0];
        if agent_ids.len() != n || poses.len() != n {
            return Err(Error::Input(format!(
                "{n} agents' cameras, {} agent ids and {} poses: one of each an agent",
                agent_ids.len(),
                poses.len()
            )));
        }
        let maps = self.encode(cameras)?;
        let per_map: usize = self.map_shape().iter().product();
        maps.chunks_exact(per_map)
            .zip(agent_ids.iter().zip(poses))
            .map(|(map, (&id, &pose))| self.message(id, pose, timestamp_us, map, encoding))
            .collect()
    }

    /// The frame's scene from the ego's input and the messages received (host checks only,
    /// `crate::message::receive`): the ego is agent 0, each accepted message the next agent in
    /// the order received. Errors only for the ego's own input; each message's fault is its
    /// receipt, and a refused message leaves the scene as if it had never come.
    pub fn receive_messages(
        &mut self,
        ego: &Ego,
        messages: &[&[u8]],
        max_age_us: i64,
    ) -> Result<(Scene, Vec<Receipt>)> {
        if max_age_us < 0 {
            return Err(Error::Input(format!(
                "the age limit is {max_age_us} us: it must be at least 0"
            )));
        }
        let shape = self.map_shape();
        let per_map: usize = shape.iter().product();
        let own = match ego.input {
            EgoInput::Map(m) => m.to_vec(),
            EgoInput::Cameras(c) => {
                if c.shape[0] != 1 {
                    return Err(Error::Input(format!(
                        "the ego's cameras hold {} agents: give the ego's own (one agent)",
                        c.shape[0]
                    )));
                }
                self.encode(c)?
            }
        };
        if own.len() != per_map {
            return Err(Error::Input(format!(
                "the ego's map holds {} values, the model takes {shape:?} = {per_map}",
                own.len()
            )));
        }
        let expect = crate::message::Expect {
            fingerprint: self.fingerprint(),
            shape,
            ego_id: ego.agent_id,
            ego_time_us: ego.time_us,
            max_age_us,
        };
        let mut features = own;
        let mut poses = vec![ego.pose];
        let mut receipts = Vec::with_capacity(messages.len());
        for got in crate::message::receive(messages, &expect) {
            let outcome = match got.result {
                Ok(m) => {
                    features.extend_from_slice(&m.map_f32());
                    poses.push(m.pose);
                    Outcome::Accepted {
                        index: poses.len() - 1,
                    }
                }
                Err(r) => Outcome::Refused(r),
            };
            receipts.push(Receipt {
                agent_id: got.agent_id,
                outcome,
            });
        }
        let n = poses.len();
        let scene = Scene::new(
            features,
            [n, shape[0], shape[1], shape[2]],
            crate::scene::Placement::Poses(poses),
        )?;
        // The ego's map and pose are checked here: a fault of theirs fails the frame.
        scene.check()?;
        Ok((scene, receipts))
    }

    /// One frame from the ego's input and the messages it received: each message checked
    /// (`receive`), the accepted ones fused as a scene's agents are (selected by range, tilt and
    /// slots). Returns the frame and, per message in the order given, what became of it.
    pub fn run_with_messages(
        &mut self,
        ego: &Ego,
        messages: &[&[u8]],
        options: MessageOptions,
    ) -> Result<(Frame, Vec<Receipt>)> {
        let (scene, mut receipts) = self.receive_messages(ego, messages, options.max_age_us)?;
        let frame = self.run(&scene, options.run)?;
        settle(&mut receipts, &frame);
        Ok((frame, receipts))
    }
}

/// Accepted messages become fused (their slot) or dropped (the selection's reason).
pub fn settle(receipts: &mut [Receipt], frame: &Frame) {
    for r in receipts {
        if let Outcome::Accepted { index } = r.outcome {
            if let Some(slot) = frame.kept.iter().position(|&k| k == index) {
                r.outcome = Outcome::Fused { slot };
            } else if let Some((_, why)) = frame.dropped.iter().find(|(k, _)| *k == index) {
                r.outcome = Outcome::Dropped(*why);
            }
        }
    }
}

/// `build()`, and where the tuner measured choices in it that it then moves onto fewer
/// pipelines (`Tuner::settle`), `build()` again on those (the first dropped before): the run
/// then runs what the next start will, and the remembered list (what the next cold start
/// compiles) holds no pipeline only the first build ran.
fn build_settled<T>(ctx: &GpuContext, mut build: impl FnMut() -> Result<T>) -> Result<T> {
    let (notes, before) = (ctx.tuner().used().len(), ctx.pipeline_uses());
    let first = build()?;
    // The steps this build made on each pipeline.
    let uses: std::collections::HashMap<String, usize> = ctx
        .pipeline_uses()
        .into_iter()
        .map(|(key, n)| {
            let was = before.get(&key).copied().unwrap_or(0);
            (key, n - was)
        })
        .filter(|(_, n)| *n > 0)
        .collect();
    let within = crate::ops::kernels::reuse_margin(ctx);
    if !ctx.tuner().settle(notes, &uses, within) {
        return Ok(first);
    }
    drop(first);
    ctx.retract_uses(&uses);
    let settled = ctx.tuner().used().len();
    let again = build()?;
    ctx.tuner().forget_notes_since(settled); // the same choices, noted once
    Ok(again)
}
