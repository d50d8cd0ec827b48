//! The GPU context: one adapter, one device, one queue and the cache of compiled pipelines.
//!
//! Built once per process (or per engine) and shared: lavapipe compiles a pipeline on its first
//! dispatch, so pipelines are keyed by shader and defines and never built twice.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use super::shader::{Defines, ShaderInterface, ShaderSource};
use super::tuning::{Tuner, TuningOptions};
use crate::error::{Error, Result};

/// Environment variable that forces an adapter: `software`, `gpu`, or part of an adapter's name.
pub const ADAPTER_ENV: &str = "COBEVMOE_ADAPTER";
/// Seconds a submission may run before the wait for it gives up (0 or unset: no limit).
pub const WAIT_LIMIT_ENV: &str = "COBEVMOE_WAIT_LIMIT";

/// `COBEVMOE_WAIT_LIMIT` as a limit: unset, empty or 0 for none, else positive seconds.
pub fn wait_limit_from_env() -> Result<Option<std::time::Duration>> {
    match std::env::var(WAIT_LIMIT_ENV) {
        Err(_) => Ok(None),
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => parse_wait_limit(&v)
            .map_err(|why| Error::Input(format!("{WAIT_LIMIT_ENV}={v:?}: {why}"))),
    }
}

/// Seconds as a wait limit: 0 is none; negative, NaN or absurd values are refused.
pub fn parse_wait_limit(text: &str) -> std::result::Result<Option<std::time::Duration>, String> {
    match text.trim().parse::<f64>() {
        Ok(0.0) => Ok(None),
        Ok(s) if s.is_finite() && s > 0.0 && s <= 1e7 => {
            Ok(Some(std::time::Duration::from_secs_f64(s)))
        }
        _ => Err("give the wait limit in seconds, a number > 0 (0: no limit)".into()),
    }
}

/// Which adapter to open.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A real GPU when one exists, else the software adapter; `COBEVMOE_ADAPTER` overrides.
    #[default]
    Auto,
    /// The CPU (software) adapter, Mesa's lavapipe on Linux.
    Software,
    /// A hardware GPU; an error when there is none.
    Gpu,
    /// The first adapter whose name contains this text (case-insensitive).
    Named(String),
}

impl AdapterChoice {
    /// Parse the values accepted by `--adapter` and `COBEVMOE_ADAPTER`.
    pub fn parse(text: &str) -> Self {
        match text.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => AdapterChoice::Auto,
            "software" | "cpu" | "lavapipe" | "llvmpipe" => AdapterChoice::Software,
            "gpu" | "hardware" => AdapterChoice::Gpu,
            _ => AdapterChoice::Named(text.trim().to_string()),
        }
    }
}

/// What to ask of the adapter. The switches turn features off even where the adapter has them,
/// so the fallback kernels can be tested on any machine.
#[derive(Clone, Debug)]
pub struct ContextOptions {
    pub adapter: AdapterChoice,
    /// Use f16 weights natively when the adapter has SHADER_F16 (else they are widened to f32).
    pub allow_f16: bool,
    /// Use subgroup operations when the adapter has them.
    pub allow_subgroups: bool,
    /// How long a submission may run before the wait for it fails (None: as long as it
    /// takes; a frame on a loaded software adapter can take minutes, which is not an error).
    /// `GpuContext::set_wait_limit` changes it later.
    pub wait_limit: Option<std::time::Duration>,
    /// How kernels are chosen among candidates (`None`: from the environment, see
    /// [`TuningOptions::from_env`]: measured, cached under the user's cache folder).
    pub tuning: Option<TuningOptions>,
    /// Helper devices that compile an engine's pipelines ahead of its first frame, on
    /// adapters that compile at first dispatch (lavapipe); `None`: from `COBEVMOE_COMPILE_AHEAD`,
    /// else one per core (at most 4). See [`GpuContext::compile_ahead`].
    pub compile_helpers: Option<usize>,
}

impl Default for ContextOptions {
    fn default() -> Self {
        Self {
            adapter: AdapterChoice::Auto,
            allow_f16: true,
            allow_subgroups: true,
            wait_limit: None,
            tuning: None,
            compile_helpers: None,
        }
    }
}

/// Which family of kernels this context runs, and how weights are stored for them: chosen once
/// when the context opens (`GpuContext::profile`, printed by `--info`), never per kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Profile {
    /// Kernels that need nothing but WGSL compute: any adapter, and every GPU until a GPU tier
    /// (shared-memory tiling) is added.
    Portable,
    /// A software adapter with one fixed subgroup size (lavapipe: 8): one subgroup per
    /// workgroup, register tiles, operands shared by `subgroupShuffle` (there every storage
    /// load is a per-lane loop and a shuffle a register move); linear layers' f16 weights are
    /// widened to f32 at load (faster there, exact).
    SoftwareSubgroup { size: u32 },
}

impl std::fmt::Display for Profile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Profile::Portable => write!(f, "portable"),
            Profile::SoftwareSubgroup { size } => {
                write!(f, "software-subgroup (subgroups of {size})")
            }
        }
    }
}

/// The largest pipeline-cache file read back (drivers write a few MiB).
const PIPELINE_CACHE_MAX: u64 = 256 << 20;

/// A compiled pipeline, the interface its source declares, and whether a pass has recorded
/// it yet (set by `Step::record`; what the compile-ahead helpers skip).
type CompiledShader = (
    Arc<wgpu::ComputePipeline>,
    Arc<ShaderInterface>,
    Arc<std::sync::atomic::AtomicBool>,
);

type EarlyHelpers = (
    Vec<std::thread::JoinHandle<()>>,
    std::collections::HashSet<String>,
);

/// The pipelines made, those a thread is making (the others wait for it rather than make it
/// twice), and what this run's callers asked for, in order (remembered for the next start).
#[derive(Default)]
struct PipelineTable {
    done: HashMap<String, CompiledShader>,
    in_flight: std::collections::HashSet<String>,
    asked: Vec<(String, super::tuning::PipelineRecord)>,
    /// Steps built on each pipeline, the tuner's trials left out (less those of a build made
    /// again, see `retract_uses`): one without any is measured only, not run by a frame.
    uses: HashMap<String, usize>,
}

impl PipelineTable {
    /// Whether a step other than a tuner's trial runs pipeline `key`.
    fn runs(&self, key: &str) -> bool {
        self.uses.get(key).is_some_and(|&n| n > 0)
    }
}

pub struct GpuContext {
    /// Kept for the compile-ahead helpers' devices.
    adapter: wgpu::Adapter,
    compile_helpers: usize,
    compiled_ahead: Arc<super::compile_ahead::Progress>,
    /// Helpers started on the last run's pipelines (see
    /// [`GpuContext::compile_remembered_ahead`]) and the pipelines given to them.
    early_helpers: Mutex<Option<EarlyHelpers>>,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    profile: Profile,
    fixed_subgroup: Option<u32>,
    pipelines: Mutex<PipelineTable>,
    /// Signalled when a pipeline another thread was creating is done.
    pipeline_done: std::sync::Condvar,
    /// Errors wgpu reports outside an error scope (validation of a submit, a lost device).
    uncaptured: Arc<Mutex<Vec<String>>>,
    wait_limit: Mutex<Option<std::time::Duration>>,
    /// One word bound where a kernel's optional input is switched off (a bias not read).
    unused: std::sync::OnceLock<wgpu::Buffer>,
    /// Time spent creating pipelines (compiling shaders), in nanoseconds.
    compile_nanos: std::sync::atomic::AtomicU64,
    /// Kernel choices among candidates: measured once per shape, remembered on disk.
    tuner: Tuner,
    /// Scratch shared by the steps that use it within their own dispatches only (see
    /// [`GpuContext::scratch`]): per kind, the largest buffer asked for so far.
    pub(super) scratch: Mutex<std::collections::HashMap<&'static str, super::Tensor>>,
    /// The driver's pipeline cache and its file, where the adapter has one and a cache folder
    /// is set (what it holds is the driver's business: lavapipe keeps nothing in it).
    pipeline_cache: Option<(wgpu::PipelineCache, std::path::PathBuf)>,
}

thread_local! {
    /// Buffers this thread asked for beyond an adapter's limits (label, bytes), made as
    /// placeholders and reported by `take_errors` as `Error::Capacity` before wgpu ever sees
    /// them. Per thread: an engine is built on one thread, and engines built at once on other
    /// threads (sharing the context) must not see each other's.
    static OVERSIZED: std::cell::RefCell<Vec<(String, u64)>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Whether this thread is building a tuner's trial step (see [`GpuContext::as_trial`]).
    static IN_TRIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Mesa's Vulkan loader prints "error: XDG_RUNTIME_DIR is invalid or not set in the
/// environment" on every device open without one, which a new user reads as a failure. Give the
/// process a private one (mode 700 under the temporary folder, one per user) when none is set. Once, before
/// the first instance: the variable is set while no other thread of ours reads the environment.
fn ensure_runtime_dir() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|v| !v.is_empty()) {
            return;
        }
        // One folder per user, reused by every run (not one left behind per process).
        #[cfg(unix)]
        let owner = {
            use std::os::unix::fs::MetadataExt;
            std::fs::metadata("/proc/self").map_or(std::process::id(), |m| m.uid())
        };
        #[cfg(not(unix))]
        let owner = std::process::id();
        let dir = std::env::temp_dir().join(format!("cobevmoe-runtime-{owner}"));
        if std::fs::create_dir_all(&dir).is_err() {
            return;
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    });
}

fn device_type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

impl GpuContext {
    /// Open the adapter `choice` asks for, with every other option at its default.
    pub fn new(choice: AdapterChoice) -> Result<Self> {
        Self::with_options(ContextOptions {
            adapter: choice,
            ..ContextOptions::default()
        })
    }

    pub fn with_options(options: ContextOptions) -> Result<Self> {
        ensure_runtime_dir();
        // An explicit limit wins; else the environment's, else none.
        let mut options = options;
        if options.wait_limit.is_none() {
            options.wait_limit = wait_limit_from_env()?;
        }
        if options.tuning.is_none() {
            options.tuning = Some(TuningOptions::from_env().map_err(Error::Input)?);
        }
        let mut choice = options.adapter.clone();
        if choice == AdapterChoice::Auto {
            if let Ok(value) = std::env::var(ADAPTER_ENV) {
                choice = AdapterChoice::parse(&value);
            }
        }
        // Compute needs Vulkan, Metal or DX12; the GL backend lacks storage-buffer guarantees.
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        adapters.sort_by_key(|a| device_type_rank(a.get_info().device_type));
        let listed: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let found = match &choice {
            AdapterChoice::Auto => adapters.into_iter().next(),
            AdapterChoice::Software => adapters
                .into_iter()
                .find(|a| a.get_info().device_type == wgpu::DeviceType::Cpu),
            AdapterChoice::Gpu => adapters.into_iter().find(|a| {
                let t = a.get_info().device_type;
                t != wgpu::DeviceType::Cpu && t != wgpu::DeviceType::Other
            }),
            AdapterChoice::Named(name) => {
                let name = name.to_ascii_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_ascii_lowercase().contains(&name))
            }
        };
        let Some(adapter) = found else {
            let wanted = match &choice {
                AdapterChoice::Auto => String::new(),
                AdapterChoice::Software => " of the software kind".to_string(),
                AdapterChoice::Gpu => " of the hardware kind".to_string(),
                AdapterChoice::Named(n) => format!(" named like '{n}'"),
            };
            let seen = if listed.is_empty() {
                "none".to_string()
            } else {
                listed.join("; ")
            };
            const INSTALL: &str = "On Linux install the software adapter with \
                `apt-get install -y mesa-vulkan-drivers` (lavapipe)";
            let hint = match (&choice, listed.is_empty()) {
                (_, true) => INSTALL.to_string(),
                (AdapterChoice::Gpu, false) => "This machine has only the adapters listed, none \
                    a hardware GPU: run on the software adapter with --adapter software (or \
                    auto, or COBEVMOE_ADAPTER=software), or install the GPU's Vulkan driver"
                    .to_string(),
                (AdapterChoice::Software, false) => {
                    format!("{INSTALL}, or use one of the adapters listed")
                }
                _ => "Name one of the adapters listed (part of its name is enough), or use \
                    auto"
                    .to_string(),
            };
            return Err(Error::NoAdapter {
                detail: format!("{wanted} (adapters seen: {seen})"),
                hint,
            });
        };
        Self::open(adapter, &options)
    }

    fn open(adapter: wgpu::Adapter, options: &ContextOptions) -> Result<Self> {
        let info = adapter.get_info();
        let mut wanted = wgpu::Features::TIMESTAMP_QUERY;
        if options.allow_f16 {
            wanted |= wgpu::Features::SHADER_F16;
        }
        if options.allow_subgroups {
            wanted |= wgpu::Features::SUBGROUP;
        }
        let tuning = options.tuning.clone().unwrap_or_else(TuningOptions::rule);
        // The driver's pipeline cache on disk, beside the kernel choices (Vulkan only).
        let pipeline_cache_file = tuning
            .cache_dir
            .as_ref()
            .zip(wgpu::util::pipeline_cache_key(&info))
            .map(|(dir, key)| dir.join(format!("{key}.bin")));
        if pipeline_cache_file.is_some() {
            wanted |= wgpu::Features::PIPELINE_CACHE;
        }
        let features = adapter.features() & wanted;
        // Ask for everything the adapter offers: CoMoE's kernel generator needs large
        // storage bindings, and the adapter's own limits are always grantable.
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("cobevmoe"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::DeviceRequest {
            adapter: describe(&info),
            reason: e.to_string(),
        })?;
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut list) = sink.lock() {
                list.push(e.to_string());
            }
        }));
        let (lo, hi) = (info.subgroup_min_size, info.subgroup_max_size);
        let software = info.device_type == wgpu::DeviceType::Cpu;
        // The subgroup kernels are compiled for one subgroup size: they can run where the
        // adapter has a single fixed size they tile (4 to 32, dividing 32).
        let fixed_subgroup =
            (features.contains(wgpu::Features::SUBGROUP) && lo == hi && lo >= 4 && 32 % lo == 0)
                .then_some(lo);
        let profile = match fixed_subgroup {
            Some(size) if software => Profile::SoftwareSubgroup { size },
            _ => Profile::Portable,
        };
        // Choices hold for this adapter, driver, feature set, engine version and kernels only.
        let identity = format!(
            "{} | {:?} | {} {} | vendor {:#x} device {:#x} | features {:?} | subgroup {:?} | cobevmoe {} | tuner {} | kernels {:016x}",
            info.name,
            info.backend,
            info.driver,
            info.driver_info,
            info.vendor,
            info.device,
            features,
            fixed_subgroup,
            env!("CARGO_PKG_VERSION"),
            super::tuning::TUNER_REVISION,
            ShaderSource::fingerprint()
        );
        let tuner = Tuner::new(tuning, identity);
        let pipeline_cache = pipeline_cache_file
            .filter(|_| features.contains(wgpu::Features::PIPELINE_CACHE))
            .map(|path| {
                // A file we wrote from `get_data` for this adapter's key; wgpu checks its
                // header (version, backend, adapter) and falls back to an empty cache on any
                // mismatch, and so does the driver.
                let data = super::tuning::read_cache_file(&path, PIPELINE_CACHE_MAX)
                    .ok()
                    .flatten();
                // SAFETY: `data` is what `PipelineCache::get_data` returned on a device with
                // this `pipeline_cache_key` (the file is named after it), and `fallback` lets
                // wgpu ignore data it cannot use.
                let cache = unsafe {
                    device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                        label: Some("cobevmoe"),
                        data: data.as_deref(),
                        fallback: true,
                    })
                };
                (cache, path)
            });
        let compile_helpers = super::compile_ahead::helpers(software, options.compile_helpers);
        Ok(Self {
            adapter,
            compile_helpers,
            compiled_ahead: Default::default(),
            early_helpers: Mutex::new(None),
            pipeline_cache,
            tuner,
            scratch: Mutex::new(Default::default()),
            device,
            queue,
            info,
            limits,
            features,
            profile,
            fixed_subgroup,
            pipelines: Mutex::new(PipelineTable::default()),
            pipeline_done: std::sync::Condvar::new(),
            uncaptured,
            wait_limit: Mutex::new(options.wait_limit),
            unused: std::sync::OnceLock::new(),
            compile_nanos: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// How kernels are chosen among candidates on this context, and the choices made.
    pub fn tuner(&self) -> &Tuner {
        &self.tuner
    }

    /// The pipeline cache's file, where this context keeps one.
    pub fn pipeline_cache_file(&self) -> Option<&std::path::Path> {
        self.pipeline_cache.as_ref().map(|(_, p)| p.as_path())
    }

    /// Write what this run learned to disk: new kernel choices and the driver's pipeline cache
    /// (atomically; a folder that cannot be written leaves a warning in the tuner). Called
    /// when an engine is built and by the command line at its end (drivers that compile at
    /// first dispatch fill their cache only then).
    pub fn save_caches(&self) {
        let asked = {
            let t = self.table();
            t.asked
                .iter()
                .filter(|(key, _)| t.runs(key))
                .map(|(_, r)| r.clone())
                .collect()
        };
        self.tuner.record_pipelines(asked);
        self.tuner.save_or_warn();
        let Some((cache, path)) = &self.pipeline_cache else {
            return;
        };
        let Some(data) = cache.get_data() else {
            return;
        };
        if super::tuning::read_cache_file(path, PIPELINE_CACHE_MAX)
            .is_ok_and(|old| old.as_deref() == Some(&data[..]))
        {
            return;
        }
        if let Err(why) = super::tuning::write_atomically(path, &data) {
            self.tuner.warn(format!(
                "could not write the pipeline cache {}: {why}",
                path.display()
            ));
        }
    }

    /// The buffer bound for an optional input a kernel is told not to read (a bias off): one
    /// shared word, so that no op is handed an unrelated buffer as a stand-in.
    pub fn unused(&self) -> &wgpu::Buffer {
        self.unused.get_or_init(|| self.storage("unused", 16))
    }

    /// The adapter's name, backend and kind, for logs and the CLI.
    pub fn adapter_description(&self) -> String {
        describe(&self.info)
    }

    /// A few lines on what this context got: adapter, driver, features and the limits that
    /// shape kernel choice.
    pub fn report(&self) -> String {
        let l = &self.limits;
        let yes = |b: bool| if b { "yes" } else { "no" };
        format!(
            "adapter: {}\nkernel profile: {}\ndriver: {} {}\nfeatures: shader-f16 {}, subgroups {} (size {}..{}), timestamps {}\n\
             limits: storage binding {} MiB, buffer {} MiB, {} storage buffers per stage, {} invocations per workgroup\n\
             compile-ahead helpers: {}",
            self.adapter_description(),
            self.profile,
            self.info.driver,
            self.info.driver_info,
            yes(self.has_f16()),
            yes(self.has_subgroups()),
            self.info.subgroup_min_size,
            self.info.subgroup_max_size,
            yes(self.has_timestamps()),
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_storage_buffers_per_shader_stage,
            l.max_compute_invocations_per_workgroup,
            match self.compile_helpers {
                0 => format!(
                    "none (the driver compiles when a pipeline is made, Mesa's shader cache is \
                     off, or {} is 0)",
                    super::compile_ahead::COMPILE_AHEAD_ENV
                ),
                n => format!(
                    "{n} (devices that compile an engine's kernels into Mesa's shader cache \
                     before its first frame dispatches them; {} sets how many)",
                    super::compile_ahead::COMPILE_AHEAD_ENV
                ),
            }
        )
    }

    /// Live GPU buffers and their bytes, as wgpu's own counters see them: a long run's
    /// memory must stay flat.
    pub fn buffer_usage(&self) -> (isize, isize) {
        let c = self.device.get_internal_counters();
        (c.hal.buffers.read(), c.hal.buffer_memory.read())
    }

    /// Live textures (the texel copies) and their bytes, as wgpu's counters see them.
    pub fn texture_usage(&self) -> (isize, isize) {
        let c = self.device.get_internal_counters();
        (c.hal.textures.read(), c.hal.texture_memory.read())
    }

    pub fn has_f16(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_F16)
    }

    pub fn has_subgroups(&self) -> bool {
        self.features.contains(wgpu::Features::SUBGROUP)
    }

    /// The kernel profile chosen at start-up (see [`Profile`]).
    pub fn profile(&self) -> Profile {
        self.profile
    }

    /// The one subgroup size the subgroup kernels can be compiled for on this adapter (a
    /// capability: whether they are chosen is `ops::kernels::choose`'s business).
    pub fn fixed_subgroup_size(&self) -> Option<u32> {
        self.fixed_subgroup
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// A compiled pipeline for `source` with `defines`, from the cache when it was built before.
    pub fn pipeline(&self, source: &ShaderSource, defines: &Defines) -> Result<CompiledShader> {
        let key = defines.key(source);
        {
            let mut t = self.table();
            if !IN_TRIAL.with(|c| c.get()) {
                *t.uses.entry(key.clone()).or_default() += 1;
            }
            if !t.asked.iter().any(|(k, _)| *k == key) {
                let record = super::tuning::PipelineRecord {
                    shader: source.name.to_string(),
                    defines: defines.values().clone(),
                };
                t.asked.push((key.clone(), record));
            }
        }
        self.get_or_create(source, defines, key)
    }

    /// Create, on a thread of their own, the pipelines the last run on this adapter asked for
    /// (remembered in the kernel-choice file), so that an engine being built finds them made:
    /// creating them is a good part of a warm start on lavapipe, and the build meanwhile reads
    /// the weights. Names or defines this engine does not know are skipped.
    pub fn create_remembered_pipelines(self: &Arc<Self>) -> Option<std::thread::JoinHandle<()>> {
        let list = self.tuner.remembered_pipelines();
        if list.is_empty() {
            return None;
        }
        let ctx = Arc::clone(self);
        std::thread::Builder::new()
            .name("cobevmoe-pipelines".into())
            .spawn(move || {
                for record in list {
                    if let Some(source) = ShaderSource::by_name(&record.shader) {
                        let defines = Defines::from_values(record.defines);
                        let key = defines.key(source);
                        let _ = ctx.get_or_create(source, &defines, key);
                    }
                }
            })
            .ok()
    }

    fn table(&self) -> std::sync::MutexGuard<'_, PipelineTable> {
        self.pipelines.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The pipeline of `key`: made, being made by another thread (waited for), or made here.
    fn get_or_create(
        &self,
        source: &ShaderSource,
        defines: &Defines,
        key: String,
    ) -> Result<CompiledShader> {
        {
            let mut t = self.table();
            loop {
                if let Some(p) = t.done.get(&key) {
                    return Ok(p.clone());
                }
                if !t.in_flight.contains(&key) {
                    break;
                }
                t = self
                    .pipeline_done
                    .wait(t)
                    .unwrap_or_else(|e| e.into_inner());
            }
            t.in_flight.insert(key.clone());
        }
        // Whatever happens while it is made (a panic included), the key leaves the in-flight
        // set and the waiters wake: none waits for ever.
        struct Landing<'a> {
            ctx: &'a GpuContext,
            key: String,
            made: Option<CompiledShader>,
        }
        impl Drop for Landing<'_> {
            fn drop(&mut self) {
                let mut t = self.ctx.table();
                t.in_flight.remove(&self.key);
                if let Some(p) = self.made.take() {
                    t.done.insert(std::mem::take(&mut self.key), p);
                }
                self.ctx.pipeline_done.notify_all();
            }
        }
        let mut landing = Landing {
            ctx: self,
            key,
            made: None,
        };
        let made = self.create(source, defines, &landing.key);
        if let Ok(p) = &made {
            landing.made = Some(p.clone());
        }
        made
    }

    fn create(
        &self,
        source: &ShaderSource,
        defines: &Defines,
        key: &str,
    ) -> Result<CompiledShader> {
        let text = defines.apply(source).map_err(|reason| Error::Gpu {
            what: key.to_string(),
            reason,
        })?;
        let started = std::time::Instant::now();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(source.name),
                source: wgpu::ShaderSource::Wgsl(text.as_str().into()),
            });
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(key),
                layout: None,
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: self.pipeline_cache.as_ref().map(|(c, _)| c),
            });
        let error = pollster::block_on(scope.pop());
        self.compile_nanos.fetch_add(
            started.elapsed().as_nanos() as u64,
            std::sync::atomic::Ordering::Relaxed,
        );
        if let Some(e) = error {
            return Err(Error::Gpu {
                what: format!("compiling {key}"),
                reason: e.to_string(),
            });
        }
        Ok((
            Arc::new(pipeline),
            Arc::new(ShaderInterface::parse(&text)),
            Default::default(),
        ))
    }

    /// The time this context has spent creating pipelines (compiling their shaders; a warm
    /// driver shader cache makes it small).
    pub fn compile_time(&self) -> std::time::Duration {
        std::time::Duration::from_nanos(
            self.compile_nanos
                .load(std::sync::atomic::Ordering::Relaxed),
        )
    }

    /// How many of the pipelines made have been recorded into a pass (dispatched, or about to
    /// be: a static operand's texel copy runs at build), which helpers are then not given.
    pub fn pipelines_recorded(&self) -> usize {
        self.table()
            .done
            .values()
            .filter(|p| p.2.load(std::sync::atomic::Ordering::Relaxed))
            .count()
    }

    /// How many distinct pipelines have been compiled (tests use it to show reuse).
    pub fn pipeline_count(&self) -> usize {
        self.table().done.len()
    }

    /// Compile, on helper devices of this adapter, the pipelines asked for that no pass has
    /// recorded yet (an engine's, once it is built), and wait for them: lavapipe compiles a
    /// pipeline at its first dispatch, on its one queue thread, and the helpers' compiles reach
    /// the frame through Mesa's shader cache, so the first frame compiles nothing. The longest
    /// compiles (as remembered) go first, those never timed before them, so that no helper is
    /// left alone with a long one at the end; a helper stops at two pipelines in a row the
    /// cache already holds (it was warm). Those given to the helpers of
    /// [`GpuContext::compile_remembered_ahead`] are waited for, not given out again (where those
    /// stopped at cache hits, the cache was warm). A no-op where there are no helpers.
    pub fn compile_ahead(&self) {
        if self.compile_helpers == 0 {
            return;
        }
        let until = std::time::Instant::now() + super::compile_ahead::WAIT_LIMIT;
        let early = self
            .early_helpers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take();
        let given = early.map_or_else(Default::default, |(handles, given)| {
            super::compile_ahead::wait(handles, until);
            given
        });
        let mut list: Vec<super::tuning::PipelineRecord> = {
            let t = self.table();
            t.asked
                .iter()
                .filter(|(key, _)| {
                    !given.contains(key)
                        && t.runs(key)
                        && t.done
                            .get(key)
                            .is_some_and(|p| !p.2.load(std::sync::atomic::Ordering::Relaxed))
                })
                .map(|(_, r)| r.clone())
                .collect()
        };
        super::compile_ahead::longest_first(&mut list, &self.tuner.compile_costs());
        let handles = self.start_helpers(list, true);
        super::compile_ahead::wait(handles, until);
        self.tuner
            .record_compile_costs(&self.compiled_ahead.take_costs());
    }

    /// Start compiling, on helper devices, the pipelines the last run on this adapter asked
    /// for (remembered in the kernel-choice file), longest first, while an engine reads its
    /// weights and builds; [`GpuContext::compile_ahead`] waits for them. One set at a time; a
    /// no-op without helpers or a remembered list.
    pub fn compile_remembered_ahead(&self) {
        let mut early = self.early_helpers.lock().unwrap_or_else(|e| e.into_inner());
        if self.compile_helpers == 0 || early.is_some() {
            return;
        }
        let mut list = self.tuner.remembered_pipelines();
        super::compile_ahead::longest_first(&mut list, &self.tuner.compile_costs());
        let given = list.iter().map(|r| r.key()).collect();
        self.compiled_ahead.given_remembered(list.len());
        *early = Some((self.start_helpers(list, true), given));
    }

    /// The context's helpers on `list`, in its order, each stopping at two cache hits in a row
    /// where `until_hit`.
    fn start_helpers(
        &self,
        list: Vec<super::tuning::PipelineRecord>,
        until_hit: bool,
    ) -> Vec<std::thread::JoinHandle<()>> {
        super::compile_ahead::start(
            &self.adapter,
            (self.features, &self.limits),
            list,
            (self.compile_helpers, until_hit),
            &self.compiled_ahead,
        )
    }

    /// Compile the pipelines asked for since the `from`-th (see [`GpuContext::pipelines_asked`])
    /// on helper devices, as [`GpuContext::compile_ahead`] does, and wait for them: the tuner's
    /// candidates, so that the second compiles while this thread's dispatch compiles the first.
    /// Where there are no helpers, returns at once.
    pub fn compile_asked_since(&self, from: usize) -> impl FnOnce() + use<> {
        let list: Vec<super::tuning::PipelineRecord> = if self.compile_helpers == 0 {
            Vec::new()
        } else {
            let t = self.table();
            t.asked.iter().skip(from).map(|(_, r)| r.clone()).collect()
        };
        let handles = self.start_helpers(list, false);
        move || {
            for h in handles {
                let _ = h.join();
            }
        }
    }

    /// Whether pipeline `key` is one that something other than a tuner's trial asked for (an
    /// op's chosen kernel): one a frame runs.
    pub fn runs_pipeline(&self, key: &str) -> bool {
        self.table().runs(key)
    }

    /// The cache key of `step`'s pipeline ([`super::tuning::PipelineRecord::key`]).
    pub fn pipeline_key(&self, step: &super::schedule::Step) -> Option<String> {
        self.table()
            .done
            .iter()
            .find(|(_, p)| Arc::ptr_eq(&p.0, step.pipeline()))
            .map(|(key, _)| key.clone())
    }

    /// How many steps (trials left out) each pipeline has been asked for so far, by key: the
    /// difference over a build is what the build runs on each.
    pub fn pipeline_uses(&self) -> HashMap<String, usize> {
        self.table().uses.clone()
    }

    /// Take back `uses` steps (by pipeline key) of a build that is made again on settled
    /// choices ([`super::tuning::Tuner::settle`]): a pipeline only it ran is then neither
    /// remembered for the next start nor compiled ahead, unless the new build asks for it.
    pub fn retract_uses(&self, uses: &HashMap<String, usize>) {
        let mut t = self.table();
        for (key, n) in uses {
            if let Some(u) = t.uses.get_mut(key) {
                *u = u.saturating_sub(*n);
            }
        }
    }

    /// Build steps that only some frames run (the diagnostics' per-expert CoMoE path): their
    /// pipelines are made, but unless a frame's own steps ask for them too, they are neither
    /// remembered for the next start nor compiled ahead; the first frame that runs them
    /// compiles them. On lavapipe the per-expert conv's kernel alone compiled in 1.7-2.0 s of
    /// every cold start that never ran it (Zen 5 EPYC, Mesa 25).
    pub fn as_optional<T>(&self, build: impl FnOnce() -> T) -> T {
        self.as_trial(build)
    }

    /// Run `build` as a tuner's trial: the pipelines it asks for that nothing else asks for are
    /// measured, not run by frames, so they are neither remembered for the next start nor
    /// compiled ahead.
    pub fn as_trial<T>(&self, build: impl FnOnce() -> T) -> T {
        // Restored however `build` ends (a panic included).
        struct Restore(bool);
        impl Drop for Restore {
            fn drop(&mut self) {
                IN_TRIAL.with(|c| c.set(self.0));
            }
        }
        let _restore = Restore(IN_TRIAL.with(|c| c.replace(true)));
        build()
    }

    /// What the compile-ahead helpers have done so far (see [`GpuContext::compile_ahead`]).
    pub fn compiled_ahead(&self) -> super::compile_ahead::Report {
        self.compiled_ahead.report()
    }

    /// How many distinct pipelines this context's users have asked for. Unlike
    /// [`GpuContext::pipeline_count`] it leaves out what the remembered-pipeline thread makes
    /// on its own, so it shows whether running frames asks for anything new.
    pub fn pipelines_asked(&self) -> usize {
        self.table().asked.len()
    }

    /// The largest buffer this adapter binds: the smaller of its buffer and storage-binding
    /// limits.
    pub fn max_buffer_bytes(&self) -> u64 {
        self.limits
            .max_buffer_size
            .min(self.limits.max_storage_buffer_binding_size)
    }

    /// Whether a buffer of `bytes` fits the adapter; one that does not is recorded (reported by
    /// `take_errors` as `Error::Capacity`, naming it) and made as a placeholder of one word, so
    /// that no oversized request reaches wgpu.
    fn fits(&self, label: &str, bytes: u64) -> bool {
        if bytes <= self.max_buffer_bytes() {
            return true;
        }
        OVERSIZED.with(|l| l.borrow_mut().push((label.to_string(), bytes)));
        false
    }

    /// `Error::Capacity` for the buffers this thread asked for beyond the adapter's limits
    /// since the last call, if any (the list is cleared).
    pub fn take_capacity(&self) -> Result<()> {
        let list = OVERSIZED.with(|l| std::mem::take(&mut *l.borrow_mut()));
        if list.is_empty() {
            return Ok(());
        }
        let limit = self.max_buffer_bytes();
        let mut names: Vec<String> = list
            .iter()
            .take(3)
            .map(|(l, b)| format!("{l} ({} MiB)", b.div_ceil(1 << 20)))
            .collect();
        if list.len() > 3 {
            names.push(format!("{} more", list.len() - 3));
        }
        Err(Error::Capacity(format!(
            "this adapter holds at most {} MiB in one buffer; the input needs more for {}",
            limit >> 20,
            names.join(", ")
        )))
    }

    /// A storage buffer holding `data`.
    pub fn storage_from<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if !self.fits(label, bytes.len() as u64) {
            return self.storage(label, 4);
        }
        // wgpu rejects zero-sized bindings; keep at least one word.
        let padded;
        let contents = if bytes.len() < 4 {
            padded = [0u8; 4];
            &padded[..]
        } else {
            bytes
        };
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_DST
                    | wgpu::BufferUsages::COPY_SRC,
            })
    }

    /// A zeroed storage buffer of `bytes` bytes (a placeholder, and a recorded capacity error,
    /// when the adapter cannot hold that many).
    pub fn storage(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        let bytes = if self.fits(label, bytes) { bytes } else { 4 };
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    /// Three u32s for an indirect dispatch's grid, written per frame.
    pub fn indirect_args(&self, label: &str) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: 12,
            usage: wgpu::BufferUsages::INDIRECT | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A uniform buffer holding one parameter block.
    pub fn uniform<T: bytemuck::Pod>(&self, label: &str, params: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::bytes_of(params),
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// A buffer the host can map for reading results back.
    pub fn staging(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        // Never bound as storage: the buffer limit alone applies.
        let bytes = if bytes <= self.limits.max_buffer_size {
            bytes
        } else {
            OVERSIZED.with(|l| l.borrow_mut().push((label.to_string(), bytes)));
            4
        };
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).next_multiple_of(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// The longest a submission may run before its wait fails (None: no limit).
    pub fn wait_limit(&self) -> Option<std::time::Duration> {
        *self.wait_limit.lock().expect("wait limit")
    }

    /// Change the wait limit (None: wait as long as the work takes). A submission past the
    /// limit fails with `Error::WaitLimit`; its work still finishes on the GPU, and the next
    /// submission, queued behind it, runs as usual.
    pub fn set_wait_limit(&self, limit: Option<std::time::Duration>) {
        *self.wait_limit.lock().expect("wait limit") = limit;
    }

    /// Submit `encoder` and wait for the GPU, turning any error wgpu raised into ours.
    pub fn submit_and_wait(&self, what: &str, encoder: wgpu::CommandEncoder) -> Result<()> {
        let index = self.submit(what, encoder)?;
        self.wait(what, &index)
    }

    /// Submit `encoder` without waiting (a validation error of the submission is returned
    /// here); [`GpuContext::wait`] waits for it.
    pub fn submit(
        &self,
        what: &str,
        encoder: wgpu::CommandEncoder,
    ) -> Result<wgpu::SubmissionIndex> {
        // A scope of our own: a validation error here is this caller's, never another thread's.
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let index = self.queue.submit([encoder.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu {
                what: what.to_string(),
                reason: e.to_string(),
            });
        }
        Ok(index)
    }

    /// Wait for submission `index` alone (later submissions may still run), at most the wait
    /// limit from now, turning any error wgpu raised into ours.
    pub fn wait(&self, what: &str, index: &wgpu::SubmissionIndex) -> Result<()> {
        let limit = self.wait_limit();
        let start = std::time::Instant::now();
        match self.device.poll(wgpu::PollType::Wait {
            submission_index: Some(index.clone()),
            timeout: limit,
        }) {
            Ok(_) => {}
            Err(wgpu::PollError::Timeout) => {
                return Err(Error::WaitLimit {
                    what: what.to_string(),
                    limit_s: limit.map_or(0.0, |l| l.as_secs_f64()),
                    waited_s: start.elapsed().as_secs_f64(),
                })
            }
            Err(e) => {
                return Err(Error::Gpu {
                    what: what.to_string(),
                    reason: e.to_string(),
                })
            }
        }
        self.take_errors(what)
    }

    /// Report (and clear) errors wgpu raised outside any scope; buffers beyond the adapter's
    /// limits first, as the cause of whatever wgpu said about their placeholders.
    pub fn take_errors(&self, what: &str) -> Result<()> {
        if let Err(e) = self.take_capacity() {
            self.uncaptured.lock().expect("error list").clear();
            return Err(e);
        }
        let mut list = self.uncaptured.lock().expect("error list");
        if list.is_empty() {
            return Ok(());
        }
        let reason = list.join("; ");
        list.clear();
        Err(Error::Gpu {
            what: what.to_string(),
            reason,
        })
    }

    /// Map `staging` (already filled by a submitted copy) and return its first `bytes` bytes.
    pub fn read_staging(&self, staging: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        Ok(self.read_staging_parts(staging, &[bytes])?.remove(0))
    }

    /// Map `staging` and copy out consecutive parts of the given sizes, each once.
    pub fn read_staging_parts(
        &self,
        staging: &wgpu::Buffer,
        sizes: &[u64],
    ) -> Result<Vec<Vec<u8>>> {
        self.map_parts(staging, sizes, None)
    }

    /// [`GpuContext::read_staging_parts`] for a staging buffer that submission `index` (already
    /// waited for) filled: it waits for nothing later, so frames behind it keep running.
    pub fn read_submitted_parts(
        &self,
        staging: &wgpu::Buffer,
        sizes: &[u64],
        index: &wgpu::SubmissionIndex,
    ) -> Result<Vec<Vec<u8>>> {
        self.map_parts(staging, sizes, Some(index))
    }

    fn map_parts(
        &self,
        staging: &wgpu::Buffer,
        sizes: &[u64],
        after: Option<&wgpu::SubmissionIndex>,
    ) -> Result<Vec<Vec<u8>>> {
        let failed = |e: &dyn std::fmt::Display| Error::Gpu {
            what: "reading back a frame".into(),
            reason: e.to_string(),
        };
        let total: u64 = sizes.iter().sum::<u64>().max(4);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, ..total, move |r| {
            let _ = tx.send(r);
        });
        // The poll runs the map's callback once the buffer's last submission is done.
        let poll = match after {
            Some(index) => wgpu::PollType::Wait {
                submission_index: Some(index.clone()),
                timeout: None,
            },
            None => wgpu::PollType::wait_indefinitely(),
        };
        self.device.poll(poll).map_err(|e| failed(&e))?;
        let mapped = match rx.try_recv() {
            Ok(r) => r,
            // Still pending after its own submission is done: another thread sharing the
            // context was polling the device at that moment (its poll then fires this map's
            // callback), or a later submission uses the buffer too. Wait for the whole queue,
            // then for the callback: never an error for the first, which is legitimate (the
            // tests share one context across threads); the second is a readback slot shared by
            // two frames in flight, which the stream's ring rules out and its tests would see as
            // another frame's outputs.
            Err(std::sync::mpsc::TryRecvError::Empty) => {
                self.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| failed(&e))?;
                rx.recv().map_err(|e| failed(&e))?
            }
            Err(e) => return Err(failed(&e)),
        };
        mapped.map_err(|e| failed(&e))?;
        let parts = {
            let view = staging.get_mapped_range(..total).map_err(|e| failed(&e))?;
            let mut start = 0usize;
            sizes
                .iter()
                .map(|&n| {
                    let part = view[start..start + n as usize].to_vec();
                    start += n as usize;
                    part
                })
                .collect()
        };
        staging.unmap();
        Ok(parts)
    }

    /// Copy `buffer` to the host as f32s. One submit: for tests and one-off reads, not frames.
    pub fn read_f32(&self, buffer: &wgpu::Buffer, count: usize) -> Result<Vec<f32>> {
        let bytes = (count * 4) as u64;
        let staging = self.staging("readback", bytes);
        let mut encoder = self.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, bytes.max(4));
        self.submit_and_wait("readback", encoder)?;
        let data = self.read_staging(&staging, bytes)?;
        Ok(bytemuck::pod_collect_to_vec(&data))
    }
}
