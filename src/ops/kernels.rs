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
use crate::gpu::{GpuContext, Profile, ShaderSource, Step, TuneMode};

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

    /// The kernel's source: every candidate names one of [`ShaderSource::ALL`].
    pub fn source(&self) -> &'static ShaderSource {
        ShaderSource::by_name(self.kernel).expect("a candidate names a kernel of ShaderSource::ALL")
    }

    /// Whether it reads its read-only operands from texel copies.
    pub fn reads_texels(&self) -> bool {
        self.source().reads_texels()
    }

    /// The same kernel reading from texel copies, if it has such a twin.
    pub fn texel_twin(self) -> Option<Candidate> {
        ShaderSource::texel_twin(self.kernel).map(|s| Candidate {
            kernel: s.name,
            ..self
        })
    }
}

/// Push `kernel`, first its texel twin where it has one and the copies `fit`: on lavapipe a
/// texture fetch compiles into one call where a storage load is a branch per lane and
/// component, so the twins compile faster and mostly run faster (BENCHMARKS.md).
pub fn push_with_texel_twin(list: &mut Vec<Candidate>, kernel: Candidate, fit: bool) {
    list.extend(kernel.texel_twin().filter(|_| fit));
    list.push(kernel);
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
/// * a kernel forced for `op` (`COBEVMOE_KERNEL`): the first of those forced that is one of
///   the candidates (none is an error);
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
    build: impl FnMut(Candidate, bool) -> Result<Step>,
) -> Result<Step> {
    choose_measured_kernel(ctx, op, key, candidates, build).map(|(step, _)| step)
}

/// [`choose_measured`], and the kernel it chose (for what a frame computes around its
/// dispatch: the per-frame grid of the k, v projections).
pub fn choose_measured_kernel(
    ctx: &GpuContext,
    op: &str,
    key: &str,
    candidates: &[Candidate],
    mut build: impl FnMut(Candidate, bool) -> Result<Step>,
) -> Result<(Step, Candidate)> {
    let tuner = ctx.tuner();
    let key = format!("{op} {key}");
    let forced = tuner.forced(op);
    if !forced.is_empty() {
        let listed = |k: &&str| candidates.iter().find(|c| c.kernel == *k);
        let Some(c) = forced.iter().find_map(listed) else {
            let names: Vec<&str> = candidates.iter().map(|c| c.kernel).collect();
            return Err(Error::Input(format!(
                "{KERNEL_ENV} forces {op}={}, but {key} can run only {}",
                forced.join(" or "),
                names.join(", ")
            )));
        };
        tuner.note(&key, c.kernel, Origin::Forced);
        return Ok((build(*c, false)?, *c));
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
        return Ok((build(rule, false)?, rule));
    }
    let candidates = &family;
    // A remembered choice holds while it was made among every kernel listed now: a candidate
    // added since (a build that lists more for the shape) is measured against it.
    if let Some(choice) = tuner.cached(&key) {
        let among_all = candidates
            .iter()
            .all(|c| choice.micros.contains_key(c.kernel));
        let kept = candidates.iter().find(|c| c.kernel == choice.kernel);
        if let Some(c) = kept.filter(|_| among_all) {
            tuner.note(&key, c.kernel, Origin::Cached);
            return Ok((build(*c, false)?, *c));
        }
    }
    // Every candidate built (compiling it: lavapipe does at the first dispatch) and timed in
    // turns, round by round, the fastest of its rounds kept: on a shared host a slow spell
    // then falls on all of them, not on whichever ran during it.
    let mut trials = Vec::new();
    // The rule's kernel first (ties go to it).
    let order = std::iter::once(rule).chain(candidates.iter().copied().filter(|c| *c != rule));
    let mut first_made = None;
    for c in order {
        let step = ctx.as_trial(|| build(c, true))?;
        let pipeline = ctx.pipeline_key(&step);
        // Made for a kernel another op runs (not only measured there).
        let existed = pipeline.as_deref().is_some_and(|k| ctx.runs_pipeline(k));
        first_made.get_or_insert(ctx.pipelines_asked());
        trials.push(Trial {
            candidate: c,
            step,
            pipeline,
            existed,
            micros: f64::INFINITY,
            dispatches: 0,
        });
    }
    // The first candidate compiles at its first dispatch here while helper devices (where
    // the context has them) compile the others into the driver's shader cache.
    let others = ctx.compile_asked_since(first_made.unwrap_or(0));
    if let Some(t) = trials.first() {
        warm_up(ctx, &t.step)?;
    }
    others();
    for t in trials.iter().skip(1) {
        warm_up(ctx, &t.step)?;
    }
    let mut rounds = ROUNDS;
    let mut round = 0;
    while round < rounds {
        let best = trials
            .iter()
            .map(|t| t.micros)
            .fold(f64::INFINITY, f64::min);
        // Every other round in the opposite order: what one candidate's dispatch leaves (in
        // the caches, the lavapipe threads' state) the next meets, so neither always goes first.
        let mut turn: Vec<&mut Trial> = trials.iter_mut().collect();
        if round % 2 == 1 {
            turn.reverse();
        }
        for t in turn {
            // A candidate twice the fastest after the first round cannot win.
            if round > 0 && t.micros > 2.0 * best {
                continue;
            }
            if round == 0 {
                // One dispatch sizes the later rounds' submissions: about 20 ms of work each,
                // 1 to 8 dispatches.
                t.micros = time_dispatches(ctx, &t.step, 1)?;
                t.dispatches = ((20_000.0 / t.micros.max(1.0)) as usize).clamp(1, 8);
            } else {
                t.micros = t.micros.min(time_dispatches(ctx, &t.step, t.dispatches)?);
            }
        }
        round += 1;
        // A close call gets more rounds: one slow spell of the host in three short rounds
        // moved single kernels by 20-30 % on a 2-core Zen 5 EPYC, enough to flip a choice (and
        // with it which pipelines a cold start compiles).
        if round == ROUNDS && close_call(&trials) {
            rounds += CLOSE_ROUNDS;
        }
    }
    let micros = trials
        .iter()
        .map(|t| {
            (
                t.candidate.kernel.to_string(),
                (t.micros * 10.0).round() / 10.0,
            )
        })
        .collect();
    // Each candidate's pipeline, for moving choices onto fewer of them (`Tuner::settle`).
    let pipelines = trials
        .iter()
        .filter_map(|t| Some((t.candidate.kernel.to_string(), t.pipeline.clone()?)))
        .collect();
    let timed: Vec<(Candidate, f64, bool)> = trials
        .iter()
        .map(|t| (t.candidate, t.micros, t.existed))
        .collect();
    let winner = pick(&timed, reuse_margin(ctx));
    tuner.record(
        &key,
        Choice {
            kernel: winner.kernel.to_string(),
            micros,
            pipelines,
        },
    );
    tuner.note(&key, winner.kernel, Origin::Measured);
    Ok((build(winner, false)?, winner))
}

/// Rounds of timing each candidate gets, the first of one dispatch (its fastest kept).
const ROUNDS: usize = 3;

/// More rounds where the two fastest are within [`CLOSE`] of each other after [`ROUNDS`].
const CLOSE_ROUNDS: usize = 6;
const CLOSE: f64 = 0.25;

/// Whether the two fastest of `trials` are within [`CLOSE`] of each other.
fn close_call(trials: &[Trial]) -> bool {
    let mut times: Vec<f64> = trials.iter().map(|t| t.micros).collect();
    times.sort_by(f64::total_cmp);
    times.len() >= 2 && times[1] <= times[0] * (1.0 + CLOSE)
}

/// A candidate within this fraction of the fastest whose pipeline a frame already runs wins
/// over a faster one it does not (and else the rule's kernel): every distinct pipeline is a
/// second or more of a cold start on lavapipe, and on a 2-core Zen 5 EPYC single GEMM shapes
/// measured the unpacked kernel 9-18 % ahead in some first starts and the packed one as far
/// ahead in others (SwapFusion's 5120 x 128 x 128 product: 5251 against 5724 us, 3777 against
/// 4448, then 6801 against 4985), where timed side by side in one process the packed one was
/// never slower (`examples/compile_time ab`).
pub const REUSE_WITHIN: f64 = 0.15;

/// How far behind the fastest a kernel may be and still be kept for fewer pipelines on `ctx`:
/// [`REUSE_WITHIN`], or none where the context measures for the fastest (`TuneMode::Fastest`).
pub fn reuse_margin(ctx: &GpuContext) -> f64 {
    match ctx.tuner().mode() {
        TuneMode::Fastest => 0.0,
        _ => REUSE_WITHIN,
    }
}

/// One candidate being measured.
struct Trial {
    candidate: Candidate,
    step: Step,
    /// Its pipeline's key ([`GpuContext::pipeline_key`]).
    pipeline: Option<String>,
    /// Its pipeline runs in frames already (another op's chosen kernel).
    existed: bool,
    micros: f64,
    /// Dispatches per timed submission.
    dispatches: usize,
}

/// The winner among timed candidates `(candidate, microseconds, pipeline made before)`, in
/// the order they were timed (the rule's kernel first): the fastest, unless one whose
/// pipeline already existed is within `within` of it (then the fastest of those), or else the
/// first timed is (the rule's kernel: what the op's other shapes tend to run, so that they
/// share one pipeline where a few percent of noise would have split them). Ties go to the
/// earlier.
pub fn pick(timed: &[(Candidate, f64, bool)], within: f64) -> Candidate {
    // The first of the smallest time among `timed[i]` for which `keep` holds.
    let fastest = |keep: fn(&(Candidate, f64, bool)) -> bool| {
        timed
            .iter()
            .filter(|t| keep(t))
            .fold(None, |b: Option<&(Candidate, f64, bool)>, t| match b {
                Some(b) if b.1 <= t.1 => Some(b),
                _ => Some(t),
            })
    };
    let best = fastest(|_| true).expect("candidates are not empty");
    let near = |t: &(Candidate, f64, bool)| t.1 <= best.1 * (1.0 + within);
    match (fastest(|t| t.2), &timed[0]) {
        _ if best.2 => best.0,
        (Some(reused), _) if near(reused) => reused.0,
        (_, first) if near(first) => first.0,
        _ => best.0,
    }
}

/// The first dispatch of a step, waited for: it compiles the pipeline where the adapter
/// compiles on first use (paid once, never compared).
fn warm_up(ctx: &GpuContext, step: &Step) -> Result<()> {
    time_dispatches(ctx, step, 1).map(|_| ())
}

/// Microseconds per dispatch of one submission of `n` dispatches of `step`, waited for.
fn time_dispatches(ctx: &GpuContext, step: &Step, n: usize) -> Result<f64> {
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
}

#[cfg(test)]
mod tests {
    use super::{pick, Candidate};

    const A: Candidate = Candidate::subgroup("a", 8);
    const B: Candidate = Candidate::subgroup("b", 8);
    const C: Candidate = Candidate::subgroup("c", 8);

    #[test]
    fn the_fastest_wins_unless_a_kernel_already_made_is_within_reach() {
        // Nothing made before: the fastest, ties to the first timed.
        assert_eq!(pick(&[(A, 10.0, false), (B, 9.0, false)], 0.05), B);
        assert_eq!(pick(&[(A, 9.0, false), (B, 9.0, false)], 0.05), A);
        // A made one within 5 % beats a faster new one; beyond 5 % it does not.
        assert_eq!(pick(&[(A, 10.4, true), (B, 10.0, false)], 0.05), A);
        assert_eq!(pick(&[(A, 10.6, true), (B, 10.0, false)], 0.05), B);
        // The fastest already made is the one taken among several.
        assert_eq!(
            pick(&[(A, 10.3, true), (B, 10.0, false), (C, 10.1, true)], 0.05),
            C
        );
        // A made one that is fastest anyway.
        assert_eq!(pick(&[(A, 11.0, false), (B, 10.0, true)], 0.05), B);
        // Nothing made: the first timed (the rule's) within 5 % beats a faster one.
        assert_eq!(pick(&[(A, 10.4, false), (B, 10.0, false)], 0.05), A);
        assert_eq!(pick(&[(A, 10.6, false), (B, 10.0, false)], 0.05), B);
        // No margin (the fastest mode): the fastest, whatever was made before.
        assert_eq!(pick(&[(A, 10.4, true), (B, 10.0, false)], 0.0), B);
        assert_eq!(pick(&[(A, 10.0, true), (B, 10.0, false)], 0.0), A);
        // A made one within reach still comes before the rule's.
        assert_eq!(
            pick(&[(A, 10.2, false), (B, 10.0, false), (C, 10.4, true)], 0.05),
            C
        );
    }
}
