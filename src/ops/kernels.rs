//! Kernel candidates, and the one place a kernel is chosen.
//!
//! Every op lists the kernels that can compute a given problem on a context (its
//! `candidates` function: which shader, compiled for which subgroup size, and how the op's
//! weights are stored for it), portable one last. [`choose_measured`] picks the step an op
//! runs: forced, remembered, or measured at the op's shape (`gpu::tuning`), with [`choose`]'s
//! rule (the context's profile: on `software-subgroup` the first subgroup kernel, elsewhere
//! the portable one) where nothing is measured. No op decides for itself, and weights are
//! stored as the rule's kernel reads them (a measured GEMM chooses among those that can).

use crate::error::{Error, Result};
use crate::gpu::tuning::{Choice, Origin, KERNEL_ENV};
use crate::gpu::{GpuContext, Profile, Step, TuneMode};

/// How a kernel reads the op's weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightStorage {
    /// The file's dtype: f16 kept where the adapter has SHADER_F16, else widened to f32.
    AsStored,
    /// Widened to f32 at load (exact): the software-subgroup GEMM multiplies f32 faster.
    F32,
    /// f16 halves packed in pairs into u32 words (read with unpack2x16float, no SHADER_F16).
    PackedF16,
}

/// One kernel that can compute an op's problem on a context.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Candidate {
    /// The shader's name (`ShaderSource::name`), as `Step::kernel` records it.
    pub kernel: &'static str,
    /// The subgroup size the kernel is compiled for; `None` for a portable kernel.
    pub subgroup: Option<u32>,
    pub weights: WeightStorage,
}

impl Candidate {
    /// A kernel that needs nothing but WGSL compute.
    pub const fn portable(kernel: &'static str) -> Self {
        Candidate {
            kernel,
            subgroup: None,
            weights: WeightStorage::AsStored,
        }
    }

    /// A kernel compiled for subgroups of `size`.
    pub const fn subgroup(kernel: &'static str, size: u32) -> Self {
        Candidate {
            kernel,
            subgroup: Some(size),
            weights: WeightStorage::AsStored,
        }
    }

    pub const fn with_weights(self, weights: WeightStorage) -> Self {
        Candidate { weights, ..self }
    }
}

/// The subgroup size subgroup candidates are compiled for on `ctx`, where they can run.
pub fn subgroup_size(ctx: &GpuContext) -> Option<u32> {
    ctx.fixed_subgroup_size()
}

/// The kernel an op runs, among its candidates (which always end with a portable one).
/// Today's rule: the profile's family, in the op's order of preference.
pub fn choose(ctx: &GpuContext, candidates: &[Candidate]) -> Candidate {
    let subgroups = matches!(ctx.profile(), Profile::SoftwareSubgroup { .. });
    candidates
        .iter()
        .find(|c| c.subgroup.is_some() == subgroups)
        .or_else(|| candidates.iter().find(|c| c.subgroup.is_none()))
        .copied()
        .expect("every op lists a portable kernel")
}

/// The step an op runs for the problem `key` (the op's name and its shape), built by
/// `build(candidate, trial)` for the kernel chosen among `candidates`:
/// * a kernel forced for `op` (`COBEVMOE_KERNEL`), which must be one of the candidates;
/// * with the context measuring, the remembered choice for `key`, or else every candidate
///   built with `trial` true (bindings whose per-frame contents make the kernel do its full
///   work: enabled sets, live keys) and timed at this shape, the fastest kept and remembered;
/// * otherwise [`choose`]'s rule.
///
/// Only the final step is built with `trial` false (the op's real bindings). Measuring never
/// changes what a kernel computes: every candidate is held to the same CPU reference.
pub fn choose_measured(
    ctx: &GpuContext,
    op: &str,
    key: &str,
    candidates: &[Candidate],
    mut build: impl FnMut(Candidate, bool) -> Result<Step>,
) -> Result<Step> {
    let tuner = ctx.tuner();
    let key = format!("{op} {key}");
    if let Some(kernel) = tuner.forced(op) {
        let Some(c) = candidates.iter().find(|c| c.kernel == kernel) else {
            let names: Vec<&str> = candidates.iter().map(|c| c.kernel).collect();
            return Err(Error::Input(format!(
                "{KERNEL_ENV} forces {op}={kernel}, but {key} can run only {}",
                names.join(", ")
            )));
        };
        tuner.note(&key, c.kernel, Origin::Forced);
        return build(*c, false);
    }
    // Measured among the profile's family: on lavapipe the portable kernels are 4-10x slower
    // than the subgroup ones at every shape the kernel tests and benches ran, and timing one
    // at the camera encoder's shapes costs seconds a run (the first camera start took 278 s
    // with them, most of it in the portable convs).
    let rule = choose(ctx, candidates);
    let family: Vec<Candidate> = candidates
        .iter()
        .filter(|c| c.subgroup.is_some() == rule.subgroup.is_some())
        .copied()
        .collect();
    if tuner.mode() == TuneMode::Rule || family.len() < 2 {
        tuner.note(&key, rule.kernel, Origin::Rule);
        return build(rule, false);
    }
    let candidates = &family;
    if let Some(choice) = tuner.cached(&key) {
        if let Some(c) = candidates.iter().find(|c| c.kernel == choice.kernel) {
            tuner.note(&key, c.kernel, Origin::Cached);
            return build(*c, false);
        }
    }
    let mut micros = std::collections::BTreeMap::new();
    let mut best: Option<(f64, Candidate)> = None;
    // The rule's kernel first: the fastest so far bounds how long a loser is timed.
    let order = std::iter::once(rule).chain(candidates.iter().copied().filter(|c| *c != rule));
    for c in order {
        let step = build(c, true)?;
        let t = time_dispatch(ctx, &step, best.map(|b| b.0))?;
        micros.insert(c.kernel.to_string(), (t * 10.0).round() / 10.0);
        if best.is_none_or(|(b, _)| t < b) {
            best = Some((t, c));
        }
    }
    let (_, winner) = best.expect("candidates are not empty");
    tuner.record(
        &key,
        Choice {
            kernel: winner.kernel.to_string(),
            micros,
        },
    );
    tuner.note(&key, winner.kernel, Origin::Measured);
    build(winner, false)
}

/// Microseconds one dispatch of `step` takes: a first run (it compiles the pipeline where the
/// adapter compiles on first use), then the fastest of a few timed runs, each a submission of
/// a few dispatches (fewer where one is long). A candidate whose single timed run is already
/// twice the fastest so far (`best`) is not timed further: it cannot win. (Its first run is
/// not compared: it holds the compilation, paid once.)
fn time_dispatch(ctx: &GpuContext, step: &Step, best: Option<f64>) -> Result<f64> {
    let run = |n: usize| -> Result<f64> {
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            for _ in 0..n {
                step.record(&mut pass);
            }
        }
        let t = std::time::Instant::now();
        ctx.submit_and_wait("measuring kernel candidates", encoder)?;
        Ok(t.elapsed().as_secs_f64() * 1e6 / n as f64)
    };
    run(1)?;
    let once = run(1)?;
    if best.is_some_and(|b| once > 2.0 * b) {
        return Ok(once);
    }
    // About 20 ms of work a timed submission, 1 to 8 dispatches, twice.
    let n = ((20_000.0 / once.max(1.0)) as usize).clamp(1, 8);
    (0..2).try_fold(once, |b, _| run(n).map(|t| b.min(t)))
}
