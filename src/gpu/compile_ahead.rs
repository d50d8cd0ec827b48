//! Compiling an engine's pipelines ahead of its first frame, on helper devices.
//!
//! lavapipe compiles a pipeline's machine code at its first dispatch, on the device's one
//! queue thread: a cold first frame compiles every kernel one after the other on one core
//! (Mesa 25 on the 2-core EPYC: 30-40 s for the features sample). Another device of the same
//! adapter has a queue thread of its own, and what it compiles lands in Mesa's shader cache,
//! where the frame's device finds it. So before the first frame, helpers (one per core) take
//! the engine's pipelines from a shared queue, each on its own device, dispatching one
//! workgroup of zeros (the kernels' loops run no steps on zeroed parameters), the longest
//! compiles first (as the last cold start measured them): the frame then compiles nothing.
//! Racing the frame instead (helpers from the back, the frame from the front) wasted a
//! kernel's compile where they met, both compiling it. A helper stops at two pipelines in a
//! row that the cache already holds (it was warm); where it may be, its first two are the
//! cheapest of the queue, so that a warm start parses little. Without Mesa's cache
//! (`MESA_SHADER_CACHE_DISABLE`) there is nothing to share and no helper starts.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::shader::{BindingKind, Defines, ShaderSource};
use super::tuning::PipelineRecord;

/// The environment variable that sets the number of helpers (0: none).
pub const COMPILE_AHEAD_ENV: &str = "COBEVMOE_COMPILE_AHEAD";

/// A first dispatch faster than this found its pipeline in the shader cache (a hit takes 2-8
/// ms on lavapipe; compiling even a one-load kernel 60 ms or more on the 2-core EPYC).
const CACHE_HIT: Duration = Duration::from_millis(20);

/// Hits in a row that stop a helper: one small kernel compiling fast on a fast machine is not
/// taken for the frame's arrival.
const HITS_TO_STOP: usize = 2;

/// How long a build waits for its helpers at most: past it (a driver that never returns
/// from a dispatch), it goes on and the frame compiles what they did not; the camera model's
/// cold compile took its two helpers 28-31 s on the Zen 5 EPYC.
pub const WAIT_LIMIT: Duration = Duration::from_secs(300);

/// Wait for `handles` until `until`; those still running then are left to end by themselves.
pub fn wait(handles: Vec<std::thread::JoinHandle<()>>, until: Instant) {
    let mut left = handles;
    while !left.is_empty() && Instant::now() < until {
        let (done, running): (Vec<_>, Vec<_>) = left.into_iter().partition(|h| h.is_finished());
        for h in done {
            let _ = h.join();
        }
        left = running;
        if !left.is_empty() {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// More bindings than any kernel declares.
const MAX_BINDINGS: usize = 16;

/// How many helpers a context gets: none on adapters that compile when a pipeline is made (a
/// GPU's driver does), none without Mesa's shader cache; else `asked`, the environment's
/// number, or one per core (the caller waits for them), at most 4.
pub fn helpers(software: bool, asked: Option<usize>) -> usize {
    let cache_off = std::env::var("MESA_SHADER_CACHE_DISABLE").is_ok_and(|v| {
        matches!(
            v.trim().to_ascii_lowercase().as_str(),
            "1" | "true" | "yes" | "y"
        )
    });
    if !software || cache_off {
        return 0;
    }
    let from_env = std::env::var(COMPILE_AHEAD_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok());
    asked.or(from_env).unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
    })
}

/// What the helpers did: pipelines dispatched, those of them compiled (not found in the
/// cache), the time they spent on those, how many helpers are still at work, and how many
/// pipelines were given to helpers from the last run's list before an engine asked for them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Report {
    pub dispatched: usize,
    pub compiled: usize,
    pub seconds: f64,
    pub running: usize,
    pub remembered: usize,
}

/// The helpers' shared counters.
#[derive(Default)]
pub struct Progress {
    dispatched: AtomicUsize,
    compiled: AtomicUsize,
    nanos: AtomicU64,
    running: AtomicUsize,
    remembered: AtomicUsize,
    /// Each compiled pipeline's time (by [`PipelineRecord::key`]), in ms, until taken.
    costs: Mutex<Vec<(String, f64)>>,
}

impl Progress {
    pub fn report(&self) -> Report {
        Report {
            dispatched: self.dispatched.load(Ordering::Relaxed),
            compiled: self.compiled.load(Ordering::Relaxed),
            seconds: self.nanos.load(Ordering::Relaxed) as f64 * 1e-9,
            running: self.running.load(Ordering::Relaxed),
            remembered: self.remembered.load(Ordering::Relaxed),
        }
    }

    /// Count `n` pipelines given out from the last run's list.
    pub fn given_remembered(&self, n: usize) {
        self.remembered.fetch_add(n, Ordering::Relaxed);
    }

    /// The compile times measured since the last call: (pipeline key, ms) of each pipeline a
    /// helper compiled.
    pub fn take_costs(&self) -> Vec<(String, f64)> {
        std::mem::take(&mut *self.costs.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// Start `helpers` threads on `list` (taken from the front), each stopping at two cache hits
/// in a row where `until_hit`; their handles.
pub fn start(
    adapter: &wgpu::Adapter,
    (features, limits): (wgpu::Features, &wgpu::Limits),
    list: Vec<PipelineRecord>,
    (helpers, until_hit): (usize, bool),
    progress: &Arc<Progress>,
) -> Vec<std::thread::JoinHandle<()>> {
    let mut handles = Vec::new();
    if list.is_empty() {
        return handles;
    }
    let helpers = helpers.min(list.len());
    let queue = Arc::new(Mutex::new(std::collections::VecDeque::from(list)));
    for i in 0..helpers {
        let (adapter, limits, queue, mine) = (
            adapter.clone(),
            limits.clone(),
            queue.clone(),
            progress.clone(),
        );
        progress.running.fetch_add(1, Ordering::Relaxed);
        let spawned = std::thread::Builder::new()
            .name(format!("cobevmoe-compile-{i}"))
            .spawn(move || {
                helper(&adapter, (features, limits), &queue, until_hit, &mine);
                mine.running.fetch_sub(1, Ordering::Relaxed);
            });
        match spawned {
            Ok(h) => handles.push(h),
            Err(_) => {
                progress.running.fetch_sub(1, Ordering::Relaxed);
            }
        }
    }
    handles
}

/// One helper: its own device (the context's features, so that the shaders' code and hence
/// the cache's keys are the frame's), then pipelines from the front of `queue` until none is
/// left or (`until_hit`) two in a row are found in the cache. Any failure ends the helper
/// quietly: the frame compiles whatever it did not.
fn helper(
    adapter: &wgpu::Adapter,
    (features, limits): (wgpu::Features, wgpu::Limits),
    queue: &Mutex<std::collections::VecDeque<PipelineRecord>>,
    until_hit: bool,
    progress: &Progress,
) {
    let Ok((device, dqueue)) =
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("cobevmoe compile-ahead"),
            required_features: features,
            required_limits: limits,
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
        }))
    else {
        return;
    };
    // Errors are caught by scopes; nothing uncaptured may panic on this thread.
    device.on_uncaptured_error(Arc::new(|_| {}));
    // Zeros for every binding: parameters (loop bounds) and data alike; a buffer per binding,
    // since one written and read in the same dispatch is refused.
    let uniform = zeros(&device, wgpu::BufferUsages::UNIFORM, 1 << 12);
    let storage: Vec<wgpu::Buffer> = (0..MAX_BINDINGS)
        .map(|_| zeros(&device, wgpu::BufferUsages::STORAGE, 1 << 16))
        .collect();
    let mut hits = 0;
    let mut probes = 0;
    loop {
        let probe = until_hit && probes < HITS_TO_STOP;
        probes += 1;
        let Some(record) = queue.lock().ok().and_then(|mut q| next(&mut q, probe)) else {
            return;
        };
        let Some(source) = ShaderSource::by_name(&record.shader) else {
            continue;
        };
        let key = record.key();
        let Ok(text) = Defines::from_values(record.defines).apply(source) else {
            continue;
        };
        let started = Instant::now();
        let Some(first_dispatch) = compile(&device, &dqueue, &text, (&uniform, &storage)) else {
            return;
        };
        progress.dispatched.fetch_add(1, Ordering::Relaxed);
        if first_dispatch < CACHE_HIT {
            hits += 1;
            if until_hit && hits >= HITS_TO_STOP {
                return;
            }
            continue;
        }
        hits = 0;
        progress.compiled.fetch_add(1, Ordering::Relaxed);
        progress
            .nanos
            .fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        if let Ok(mut costs) = progress.costs.lock() {
            costs.push((key, first_dispatch.as_secs_f64() * 1e3));
        }
    }
}

/// The next pipeline a helper takes from `queue` (longest compile first): from the front, or
/// the cheapest, from the back, for a `probe` of whether the cache is warm (a helper's first
/// tries where it may be): a hit there costs a few ms of parsing, where the longest kernel's
/// front end alone (naga and NIR, before the cache is asked) took 0.2-0.3 s of a warm start,
/// and on a cold cache the cheap ones are compiled all the same.
fn next(
    queue: &mut std::collections::VecDeque<PipelineRecord>,
    probe: bool,
) -> Option<PipelineRecord> {
    if probe {
        queue.pop_back()
    } else {
        queue.pop_front()
    }
}

/// Order `list` for the helpers: the longest compiles of `costs` (ms by
/// [`PipelineRecord::key`]) first, those never timed before all of them (they may be long);
/// equal ones keep their order (the frame's).
pub fn longest_first(list: &mut [PipelineRecord], costs: &std::collections::BTreeMap<String, f64>) {
    let cost = |r: &PipelineRecord| costs.get(&r.key()).copied().unwrap_or(f64::INFINITY);
    list.sort_by(|a, b| cost(b).total_cmp(&cost(a)));
}

fn zeros(device: &wgpu::Device, usage: wgpu::BufferUsages, bytes: u64) -> wgpu::Buffer {
    // Buffers start zeroed (wgpu clears them before first use).
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("compile-ahead zeros"),
        size: bytes,
        usage,
        mapped_at_creation: false,
    })
}

/// Make `text`'s pipeline and dispatch one workgroup of it on zeros, waited for; how long the
/// dispatch took (the compile, on lavapipe), or None where anything failed.
fn compile(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    text: &str,
    (uniform, storage): (&wgpu::Buffer, &[wgpu::Buffer]),
) -> Option<Duration> {
    let bindings = super::shader::shader_binding_kinds(text);
    if bindings.len() > storage.len() {
        return None;
    }
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: None,
        source: wgpu::ShaderSource::Wgsl(text.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: None,
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    // A texel copy's place: a one-texel texture of its format (the kernel's code does not
    // depend on it: lavapipe fetches through functions made per format).
    let views: Vec<Option<wgpu::TextureView>> = bindings
        .iter()
        .map(|(_, _, kind)| {
            kind.placeholder_texture(device, (1, 1), wgpu::TextureUsages::empty())
                .map(|t| t.create_view(&Default::default()))
        })
        .collect();
    let entries: Vec<wgpu::BindGroupEntry> = bindings
        .iter()
        .zip(storage)
        .zip(&views)
        .map(
            |(((binding, _, kind), buffer), view)| wgpu::BindGroupEntry {
                binding: *binding,
                resource: match (kind, view) {
                    (_, Some(v)) => wgpu::BindingResource::TextureView(v),
                    (BindingKind::Uniform, _) => uniform.as_entire_binding(),
                    _ => buffer.as_entire_binding(),
                },
            },
        )
        .collect();
    let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    });
    if pollster::block_on(scope.pop()).is_some() {
        return None;
    }
    let mut encoder = device.create_command_encoder(&Default::default());
    {
        let mut pass = encoder.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &group, &[]);
        pass.dispatch_workgroups(1, 1, 1);
    }
    let started = Instant::now();
    queue.submit([encoder.finish()]);
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .ok()
        .map(|_| started.elapsed())
}

#[cfg(test)]
mod tests {
    use super::{longest_first, next, wait, PipelineRecord};
    use std::time::{Duration, Instant};

    #[test]
    fn a_build_waits_for_its_helpers_but_not_past_the_limit() {
        let sleeper =
            |ms| std::thread::spawn(move || std::thread::sleep(Duration::from_millis(ms)));
        let t = Instant::now();
        wait(vec![sleeper(60), sleeper(10)], t + Duration::from_secs(60));
        assert!(
            t.elapsed() >= Duration::from_millis(60),
            "{:?}",
            t.elapsed()
        );
        let t = Instant::now();
        wait(vec![sleeper(2000)], t + Duration::from_millis(30));
        let waited = t.elapsed();
        assert!(
            waited < Duration::from_millis(1000),
            "waited {waited:?} past the limit"
        );
    }

    fn record(shader: &str, rows: &str) -> PipelineRecord {
        PipelineRecord {
            shader: shader.into(),
            defines: [("ROWS".to_string(), rows.to_string())].into(),
        }
    }

    #[test]
    fn the_longest_compiles_go_first_and_untimed_ones_before_them() {
        let (a, b, c, d) = (
            record("gemm", "32"),
            record("gemm", "1"),
            record("attention", "8"),
            record("layer_norm", "4"),
        );
        assert_eq!(a.key(), "gemm;ROWS=32");
        let costs = [(a.key(), 900.0), (b.key(), 200.0), (d.key(), 1200.0)].into();
        let mut list = vec![a.clone(), b.clone(), c.clone(), d.clone()];
        longest_first(&mut list, &costs);
        assert_eq!(list, [c, d, a, b]);
    }

    #[test]
    fn a_helper_probes_the_cache_with_the_cheapest_then_takes_the_longest() {
        let costs: std::collections::BTreeMap<String, f64> =
            [("a", 2000.0), ("b", 900.0), ("c", 40.0), ("d", 30.0)]
                .into_iter()
                .map(|(s, ms)| (record(s, "1").key(), ms))
                .collect();
        let mut list: Vec<_> = ["c", "a", "d", "b"]
            .iter()
            .map(|s| record(s, "1"))
            .collect();
        longest_first(&mut list, &costs);
        let mut queue = std::collections::VecDeque::from(list);
        let order: Vec<String> = [true, true, false, false]
            .into_iter()
            .filter_map(|probe| next(&mut queue, probe))
            .map(|r| r.shader)
            .collect();
        assert_eq!(order, ["d", "c", "a", "b"]);
    }
}
