//! A stage of the frame (camera encoder, warp, SwapFusion, CoMoE + FusionModule, decoder and
//! heads; later the LiDAR track's pillars, backbone and detection head): built from the
//! weights at load, it lists the dispatches a frame runs and records them into the frame's one
//! command encoder with its own timestamps. The engine keeps one ordered list of them, and the
//! dispatch count, the GPU time per stage and the per-dispatch profile all come from it.

use crate::gpu::Step;

/// What one frame asks of the stages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameSpec {
    /// Slots that hold agents (the rest are padding).
    pub used: usize,
    /// The frame encodes camera input into the slots first.
    pub camera: bool,
    /// The frame encodes LiDAR points into the slots first.
    pub lidar: bool,
    /// CoMoE runs its per-expert path (the experts come back) instead of the linear one.
    pub diagnostics: bool,
}

/// Where a stage's passes write their timestamps: the first pass's beginning and the last
/// pass's end, in `set`.
#[derive(Clone, Copy)]
pub struct Stamps<'a> {
    pub set: &'a wgpu::QuerySet,
    pub begin: u32,
    pub end: u32,
}

pub trait Stage {
    /// The stage's name in timings, counts and profiles.
    fn name(&self) -> &'static str;

    /// Whether a frame runs this stage (the camera encoder runs on camera frames only).
    fn runs(&self, _frame: &FrameSpec) -> bool {
        true
    }

    /// The dispatches of one frame, in the order they run (a step run once per agent is
    /// listed once per agent).
    fn steps(&self, frame: &FrameSpec) -> Vec<&Step>;

    /// Record the frame's work of this stage: by default one compute pass of `steps`.
    fn record(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        frame: &FrameSpec,
        stamps: Option<Stamps<'_>>,
    ) {
        one_pass(encoder, self.name(), &self.steps(frame), stamps);
    }

    /// Record whatever the stage's dispatches need before they run (inputs copied in place),
    /// for a profile that times each dispatch in a pass of its own. Nothing by default.
    fn record_inputs(&self, _encoder: &mut wgpu::CommandEncoder, _frame: &FrameSpec) {}
}

/// One compute pass of `steps`, stamped at its beginning and end.
pub fn one_pass(
    encoder: &mut wgpu::CommandEncoder,
    label: &str,
    steps: &[&Step],
    stamps: Option<Stamps<'_>>,
) {
    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some(label),
        timestamp_writes: stamps.map(|s| wgpu::ComputePassTimestampWrites {
            query_set: s.set,
            beginning_of_pass_write_index: Some(s.begin),
            end_of_pass_write_index: Some(s.end),
        }),
    });
    for s in steps {
        s.record(&mut pass);
    }
}

/// The timestamp writes of the `i`-th of `n` passes of a stage: the first stamps the stage's
/// beginning, the last its end.
pub fn pass_stamps<'a>(
    stamps: Option<Stamps<'a>>,
    i: usize,
    n: usize,
) -> Option<wgpu::ComputePassTimestampWrites<'a>> {
    let s = stamps?;
    let begin = (i == 0).then_some(s.begin);
    let end = (i + 1 == n).then_some(s.end);
    (begin.is_some() || end.is_some()).then_some(wgpu::ComputePassTimestampWrites {
        query_set: s.set,
        beginning_of_pass_write_index: begin,
        end_of_pass_write_index: end,
    })
}
