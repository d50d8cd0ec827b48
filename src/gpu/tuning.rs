//! Kernel choices by measurement, remembered on disk per adapter and driver.
//!
//! An op with several candidate kernels (`ops::kernels`) asks the context's [`Tuner`] which one
//! runs a given problem (the op's name and its shape, flags included, as one key). In
//! [`TuneMode::Measure`] an unknown key is answered by timing every candidate at that shape,
//! once; the winner is kept in memory and written to a JSON file named after the adapter's
//! identity (its name, backend, driver and driver version, vendor and device ids, the features
//! the context runs with and the engine's version), so that the next start measures nothing.
//! A file that cannot be read, does not parse, or belongs to another identity is ignored with
//! one warning (`Tuner::warning`) and rewritten. [`TuneMode::Rule`] keeps the profile's fixed
//! preference and touches no file. A forced kernel (`COBEVMOE_KERNEL=op=kernel`) wins over
//! both, for tests and benchmarks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// `measure` (the default) or `rule`.
pub const TUNE_ENV: &str = "COBEVMOE_TUNE";
/// The folder of the choice files, or `none` to keep choices in memory only.
pub const TUNE_CACHE_ENV: &str = "COBEVMOE_TUNE_CACHE";

/// How `ops::kernels::choose_measured` measures, part of a choice file's identity: choices an
/// earlier way made are measured again (2: candidates timed in turns, made pipelines reused
/// within 5 %; 3: within 15 %, else the rule's kernel within 15 %, close calls timed over more
/// rounds, only pipelines frames run counted as made; 4: choices settled onto fewer pipelines,
/// and the implicit-GEMM and Winograd convs' tiles spanning images, which changes their
/// times at small maps; 5: the attention's and the GEMMs' texel-copy candidates; 6: the
/// register tiles read at run-time indices by the epilogues instead of staged through workgroup
/// memory; since then a change of the kernels' text alone needs no bump: the choice file's
/// identity holds their fingerprint, `ShaderSource::fingerprint`); 7: settled shapes move onto
/// the fastest of the pipelines kept; 8: settling counts a shape once for every step that runs
/// it; 9: no settling move makes a shape half again slower, `NOT_NOISE`).
pub const TUNER_REVISION: u32 = 9;
/// Forced kernels: `op=kernel[,op=kernel...]` (op names as `--info` lists them).
pub const KERNEL_ENV: &str = "COBEVMOE_KERNEL";

const FORMAT: u32 = 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TuneMode {
    /// Time the candidates of a shape the first time it is seen; keep and remember the fastest.
    Measure,
    /// The profile's order of preference (`ops::kernels::choose`), nothing measured.
    Rule,
    /// Measured as `Measure` is, the fastest kept at every shape: no margin for a pipeline
    /// frames already run, no choices moved onto fewer pipelines. For a long-running process,
    /// where a cold start is rare and every frame counts (`COBEVMOE_TUNE=fastest`; its own
    /// choice file).
    Fastest,
}

impl TuneMode {
    /// Whether kernels are timed at first use of a shape.
    pub fn measures(self) -> bool {
        self != TuneMode::Rule
    }
}

/// How a context picks among candidate kernels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TuningOptions {
    pub mode: TuneMode,
    /// The folder of the choice files; `None`: in memory only.
    pub cache_dir: Option<PathBuf>,
    /// (op, kernel) pairs that override every other rule.
    pub force: Vec<(String, String)>,
}

impl TuningOptions {
    /// The fixed preference, no file, nothing forced: what the test suite runs.
    pub fn rule() -> Self {
        TuningOptions {
            mode: TuneMode::Rule,
            cache_dir: None,
            force: Vec::new(),
        }
    }

    /// Measured choices cached in `dir` (`None`: in memory only).
    pub fn measure(dir: Option<PathBuf>) -> Self {
        TuningOptions {
            mode: TuneMode::Measure,
            cache_dir: dir,
            force: Vec::new(),
        }
    }

    /// From the environment: `COBEVMOE_TUNE` (default `measure`), `COBEVMOE_TUNE_CACHE`
    /// (default `$XDG_CACHE_HOME/cobevmoe`, else `$HOME/.cache/cobevmoe`), `COBEVMOE_KERNEL`.
    pub fn from_env() -> Result<Self, String> {
        let mode = match std::env::var(TUNE_ENV).ok().as_deref().map(str::trim) {
            None | Some("") | Some("measure") => TuneMode::Measure,
            Some("fastest") => TuneMode::Fastest,
            Some("rule") => TuneMode::Rule,
            Some(other) => {
                return Err(format!(
                    "{TUNE_ENV}='{other}': expected 'measure', 'fastest' or 'rule'"
                ))
            }
        };
        let cache_dir = match std::env::var_os(TUNE_CACHE_ENV) {
            Some(v) if v == "none" => None,
            Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
            _ => default_cache_dir(),
        };
        let force = match std::env::var(KERNEL_ENV) {
            Ok(text) => parse_force(&text)?,
            Err(_) => Vec::new(),
        };
        Ok(TuningOptions {
            mode,
            cache_dir,
            force,
        })
    }
}

/// `op=kernel[,op=kernel...]` (an op named again: the kernels its problems try in turn).
pub fn parse_force(text: &str) -> Result<Vec<(String, String)>, String> {
    text.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|pair| {
            let (op, kernel) = pair.split_once('=').ok_or_else(|| {
                format!("{KERNEL_ENV}: '{pair}' is not op=kernel (e.g. conv3x3=conv3x3_rows)")
            })?;
            Ok((op.trim().to_string(), kernel.trim().to_string()))
        })
        .collect()
}

fn default_cache_dir() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|v| !v.is_empty())
                .map(|h| PathBuf::from(h).join(".cache"))
        })?;
    Some(base.join("cobevmoe"))
}

/// One measured choice: the kernel kept and every candidate's time (microseconds a dispatch).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Choice {
    pub kernel: String,
    pub micros: BTreeMap<String, f64>,
    /// Each candidate's pipeline at this shape (kernel -> [`PipelineRecord::key`]), for
    /// [`fewer_pipelines`] (absent in older files).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub pipelines: BTreeMap<String, String>,
}

impl Choice {
    /// The pipeline the kept kernel runs at this shape, where it was noted.
    fn pipeline(&self) -> Option<&str> {
        self.pipelines.get(&self.kernel).map(String::as_str)
    }
}

/// One choice of a build, for [`fewer_pipelines`]: its key (the op's name, a space, its
/// shape), the choice, and whether it may move (measured by the build; a remembered one stays).
pub struct Settling {
    pub key: String,
    pub choice: Choice,
    pub movable: bool,
    /// Steps of the build that run this shape (ResNet's layer3 runs one conv shape eleven
    /// times a camera): its time counts that often in the op's time and in a move's cost.
    pub steps: usize,
}

impl Settling {
    /// How often this shape's time counts (at least once).
    fn weight(&self) -> f64 {
        self.steps.max(1) as f64
    }

    /// The pipelines `members` run now, with `pinned`.
    fn kept(
        entries: &[Settling],
        members: &[usize],
        pinned: &std::collections::BTreeSet<String>,
    ) -> std::collections::BTreeSet<String> {
        members
            .iter()
            .filter_map(|&i| entries[i].choice.pipeline().map(str::to_string))
            .chain(pinned.iter().cloned())
            .collect()
    }
}

/// How much slower than a shape's own kernel a move may make it ([`fewer_pipelines`]).
pub const NOT_NOISE: f64 = 1.3;

/// Moves measured choices of one op onto fewer pipelines where that costs little: while a
/// pipeline's shapes can all run, at most `within` of the op's measured time a frame slower in
/// all (summed over its steps, added up over the moves), on pipelines the op keeps anyway, they
/// move there, the cheapest move first. A pipeline is a second or more of a cold start on
/// lavapipe, where a shape's candidates are often within the host's noise of each other: one
/// GEMM shape of five measured 15 % ahead on the unpacked kernel (its others 15-19 % behind)
/// cost every later cold start the unpacked kernel's compile. Returns the indices moved.
///
/// No shape moves onto a kernel [`NOT_NOISE`] times as slow as its own or slower: that is no
/// longer the host's noise (single shapes of a first start moved 20-30 %) but a kernel that
/// wins there (the decoder's 128 -> 128 and 128 -> 64 convs by Winograd's F(4x4), measured
/// 1.46-2.2x faster than their direct kernels in first starts, 8-9 ms of a 3-agent frame
/// together), where the budget of a large op (conv3x3's nine shapes) would spend itself on it.
///
/// Then every movable shape goes onto the fastest of the pipelines kept (its op's and the
/// pinned ones), which saves and adds no compile.
///
/// `pinned` are pipelines something else of the build runs as well (an op the rule or a
/// remembered choice put there): never emptied, but shapes may move onto them.
pub fn fewer_pipelines(
    entries: &mut [Settling],
    pinned: &std::collections::BTreeSet<String>,
    within: f64,
) -> Vec<usize> {
    let op = |e: &Settling| e.key.split(' ').next().unwrap_or("").to_string();
    let ops: std::collections::BTreeSet<String> = entries.iter().map(op).collect();
    let mut moved = Vec::new();
    for name in ops {
        let members: Vec<usize> = (0..entries.len())
            .filter(|&i| op(&entries[i]) == name)
            .collect();
        let time = |e: &Settling| Some(e.choice.micros.get(&e.choice.kernel)? * e.weight());
        let Some(base) = members
            .iter()
            .map(|&i| time(&entries[i]))
            .sum::<Option<f64>>()
        else {
            continue;
        };
        let mut spent = 0.0;
        loop {
            let kept = Settling::kept(entries, &members, pinned);
            // The cheapest pipeline to empty: (added time, its shapes' new kernels).
            let mut best: Option<(f64, Vec<(usize, String)>)> = None;
            for p in kept.difference(pinned) {
                let users: Vec<usize> = members
                    .iter()
                    .copied()
                    .filter(|&i| entries[i].choice.pipeline() == Some(p.as_str()))
                    .collect();
                if users.iter().any(|&i| !entries[i].movable) {
                    continue;
                }
                let mut moves = Vec::new();
                let mut added = 0.0;
                for &i in &users {
                    let c = &entries[i].choice;
                    let now = c.micros[&c.kernel];
                    let alternative = c
                        .micros
                        .iter()
                        .filter(|(k, _)| {
                            c.pipelines
                                .get(*k)
                                .is_some_and(|q| q != p && kept.contains(q))
                        })
                        .min_by(|a, b| a.1.total_cmp(b.1));
                    let Some((k, us)) = alternative.filter(|(_, us)| **us < now * NOT_NOISE) else {
                        moves.clear();
                        break;
                    };
                    added += (us - now) * entries[i].weight();
                    moves.push((i, k.clone()));
                }
                if !moves.is_empty() && best.as_ref().is_none_or(|b| added < b.0) {
                    best = Some((added, moves));
                }
            }
            match best {
                Some((added, moves)) if spent + added <= within * base => {
                    spent += added;
                    for (i, kernel) in moves {
                        entries[i].choice.kernel = kernel;
                        moved.push(i);
                    }
                }
                _ => break,
            }
        }
        // Then each shape onto the fastest of the pipelines kept: no compile saved or added
        // (a shape measured before a faster kernel's pipeline came into use took the one
        // there was).
        let kept = Settling::kept(entries, &members, pinned);
        for &i in &members {
            let c = &entries[i].choice;
            if !entries[i].movable {
                continue;
            }
            let now = c.micros.get(&c.kernel).copied().unwrap_or(f64::INFINITY);
            let fastest = c
                .micros
                .iter()
                .filter(|(k, _)| c.pipelines.get(*k).is_some_and(|q| kept.contains(q)))
                .min_by(|a, b| a.1.total_cmp(b.1));
            if let Some((k, &us)) = fastest {
                if us < now {
                    let k = k.clone();
                    entries[i].choice.kernel = k;
                    moved.push(i);
                }
            }
        }
    }
    moved.sort_unstable();
    moved.dedup();
    moved
}

/// A pipeline a run asked for: its kernel and defines (the text is always this engine's own).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PipelineRecord {
    pub shader: String,
    pub defines: BTreeMap<String, String>,
}

impl PipelineRecord {
    /// The pipeline's cache key, as the context's table has it (`Defines::key`): the choice
    /// file's key for its compile time.
    pub fn key(&self) -> String {
        super::shader::Defines::key_of(&self.shader, &self.defines)
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct ChoiceFile {
    format: u32,
    identity: String,
    choices: BTreeMap<String, Choice>,
    /// The pipelines the last run asked for, in order: the next start creates them on a
    /// thread of their own while it reads the weights (absent in older files).
    #[serde(default)]
    pipelines: Vec<PipelineRecord>,
    /// Milliseconds a compile-ahead helper took to compile each pipeline (by
    /// [`PipelineRecord::key`]), for giving the longest compiles out first where the driver's
    /// cache is cold again (absent in older files).
    #[serde(default)]
    compile_ms: BTreeMap<String, f64>,
}

/// Where a choice of this run came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    Measured,
    Cached,
    Forced,
    Rule,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Origin::Measured => "measured",
            Origin::Cached => "from the cache",
            Origin::Forced => "forced",
            Origin::Rule => "by rule",
        })
    }
}

#[derive(Default)]
struct State {
    choices: BTreeMap<String, Choice>,
    pipelines: Vec<PipelineRecord>,
    compile_ms: BTreeMap<String, f64>,
    /// This run's answers, in the order asked: (key, kernel, origin).
    used: Vec<(String, String, Origin)>,
    dirty: bool,
    warning: Option<String>,
}

pub struct Tuner {
    options: TuningOptions,
    identity: String,
    path: Option<PathBuf>,
    state: Mutex<State>,
}

impl Tuner {
    /// A tuner for the adapter named by `identity`; reads its choice file when it measures
    /// (`Fastest` keeps a file of its own).
    pub fn new(options: TuningOptions, identity: String) -> Self {
        let identity = match options.mode {
            TuneMode::Fastest => format!("{identity} | fastest"),
            _ => identity,
        };
        let path = options
            .cache_dir
            .as_ref()
            .filter(|_| options.mode.measures())
            .map(|d| {
                d.join(format!(
                    "kernels-{:016x}.json",
                    crate::tensor_file::fnv1a64(identity.as_bytes())
                ))
            });
        let mut state = State::default();
        if let Some(p) = &path {
            match read_choices(p, &identity) {
                Ok(file) => {
                    state.choices = file.choices;
                    state.pipelines = file.pipelines;
                    state.compile_ms = file.compile_ms;
                }
                Err(Some(why)) => {
                    state.warning = Some(format!(
                        "ignored the kernel choices in {}: {why}; they are measured again and \
                         the file rewritten",
                        p.display()
                    ));
                    state.dirty = true;
                }
                Err(None) => {} // no file yet
            }
        }
        Tuner {
            options,
            identity,
            path,
            state: Mutex::new(state),
        }
    }

    pub fn mode(&self) -> TuneMode {
        self.options.mode
    }

    /// The choice file (measured choices only).
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// The kernels forced for `op`, in the order given (empty where none is): a problem runs
    /// the first of them it can (`ops::kernels::choose_measured`), so that one op's shapes
    /// that differ in what they can run are all forced (the decoder's plain convs onto
    /// Winograd, its upsampled ones onto row strips).
    pub fn forced(&self, op: &str) -> Vec<&str> {
        self.options
            .force
            .iter()
            .filter(|(o, _)| o == op)
            .map(|(_, k)| k.as_str())
            .collect()
    }

    /// The remembered choice for `key`.
    pub fn cached(&self, key: &str) -> Option<Choice> {
        self.lock().choices.get(key).cloned()
    }

    /// The pipelines the last run asked for (empty without a file).
    pub fn remembered_pipelines(&self) -> Vec<PipelineRecord> {
        self.lock().pipelines.clone()
    }

    /// This run's pipelines, written by [`Tuner::save`] when they differ from the file's.
    pub fn record_pipelines(&self, list: Vec<PipelineRecord>) {
        let mut s = self.lock();
        if !list.is_empty() && list != s.pipelines {
            s.pipelines = list;
            s.dirty = true;
        }
    }

    /// The compile times remembered for pipelines (see [`PipelineRecord::key`]), in ms.
    pub fn compile_costs(&self) -> BTreeMap<String, f64> {
        self.lock().compile_ms.clone()
    }

    /// Keep compile times measured this run (written by [`Tuner::save`]); a change within
    /// 20 % of the remembered time is not worth rewriting the file for.
    pub fn record_compile_costs(&self, measured: &[(String, f64)]) {
        let mut s = self.lock();
        for (key, ms) in measured {
            let old = s.compile_ms.get(key).copied();
            if old.is_none_or(|old| (ms - old).abs() > 0.2 * old) {
                s.compile_ms.insert(key.clone(), (ms * 10.0).round() / 10.0);
                s.dirty = true;
            }
        }
    }

    /// Keep a new measurement (written by [`Tuner::save`]).
    pub fn record(&self, key: &str, choice: Choice) {
        let mut s = self.lock();
        s.choices.insert(key.to_string(), choice);
        s.dirty = true;
    }

    /// Note which kernel answered `key` this run, and how it was chosen.
    pub fn note(&self, key: &str, kernel: &str, origin: Origin) {
        self.lock()
            .used
            .push((key.to_string(), kernel.to_string(), origin));
    }

    /// Moves the choices made since the `since`-th ([`Tuner::used`]'s length then) onto fewer
    /// pipelines where that costs at most `within` of each op's measured time
    /// ([`fewer_pipelines`]: only those measured since then move), in the file and in this
    /// run's notes. Returns whether any moved: the caller builds again with them.
    ///
    /// `uses` are the steps the build made on each pipeline (by key): one that more steps run
    /// than this build's measured choices put there runs something else too, and stays.
    pub fn settle(
        &self,
        since: usize,
        uses: &std::collections::HashMap<String, usize>,
        within: f64,
    ) -> bool {
        let mut s = self.lock();
        let notes = &s.used[since.min(s.used.len())..];
        // A note a step: a shape that several steps run (SwapFusion's three layers, ResNet's
        // blocks) is noted for each.
        let mut steps: BTreeMap<&str, usize> = BTreeMap::new();
        for (key, ..) in notes {
            *steps.entry(key).or_default() += 1;
        }
        let mut seen = std::collections::BTreeSet::new();
        let mut entries: Vec<Settling> = notes
            .iter()
            .filter(|(key, ..)| seen.insert(key.clone()))
            .filter_map(|(key, _, origin)| {
                Some(Settling {
                    key: key.clone(),
                    choice: s.choices.get(key)?.clone(),
                    movable: *origin == Origin::Measured,
                    steps: steps[key.as_str()],
                })
            })
            .collect();
        drop(steps);
        // The steps this build's movable choices put on each pipeline.
        let mut chosen: BTreeMap<&str, usize> = BTreeMap::new();
        for e in entries.iter().filter(|e| e.movable) {
            if let Some(p) = e.choice.pipeline() {
                *chosen.entry(p).or_default() += e.steps;
            }
        }
        let pinned = uses
            .iter()
            .filter(|(key, n)| **n > chosen.get(key.as_str()).copied().unwrap_or(0))
            .map(|(key, _)| key.clone())
            .collect();
        drop(chosen);
        let moved = fewer_pipelines(&mut entries, &pinned, within);
        for &i in &moved {
            let e = &entries[i];
            s.choices.insert(e.key.clone(), e.choice.clone());
            for note in s.used.iter_mut().filter(|n| n.0 == e.key) {
                note.1 = e.choice.kernel.clone();
            }
        }
        if !moved.is_empty() {
            s.dirty = true;
        }
        !moved.is_empty()
    }

    /// Forget the notes from the `n`-th on (a build made again notes its choices again).
    pub fn forget_notes_since(&self, n: usize) {
        self.lock().used.truncate(n);
    }

    /// This run's choices: (key, kernel, origin), in the order they were made.
    pub fn used(&self) -> Vec<(String, String, Origin)> {
        self.lock().used.clone()
    }

    /// How many choices this run measured.
    pub fn measured(&self) -> usize {
        self.lock()
            .used
            .iter()
            .filter(|u| u.2 == Origin::Measured)
            .count()
    }

    /// The warning about a choice file that was ignored, once (taken).
    pub fn take_warning(&self) -> Option<String> {
        self.lock().warning.take()
    }

    /// Write the choices when new ones were measured (atomically: a temporary file renamed).
    /// A folder that cannot be written leaves the choices in memory; the error says why.
    pub fn save(&self) -> Result<(), String> {
        let Some(path) = &self.path else {
            return Ok(());
        };
        let mut s = self.lock();
        if !s.dirty {
            return Ok(());
        }
        let file = ChoiceFile {
            format: FORMAT,
            identity: self.identity.clone(),
            choices: s.choices.clone(),
            pipelines: s.pipelines.clone(),
            compile_ms: s.compile_ms.clone(),
        };
        let text = serde_json::to_string_pretty(&file).map_err(|e| e.to_string())?;
        write_atomically(path, text.as_bytes())?;
        s.dirty = false;
        Ok(())
    }

    /// [`Tuner::save`], a failure kept as the warning (the choices still hold for this run).
    pub fn save_or_warn(&self) {
        if let Err(why) = self.save() {
            self.lock().warning = Some(format!(
                "could not write the kernel choices ({why}): they hold for this run only"
            ));
        }
    }

    /// Keep a warning for the caller to print (the last one wins).
    pub fn warn(&self, text: String) {
        self.lock().warning = Some(text);
    }

    /// Every remembered choice (from the file and this run), by key.
    pub fn remembered(&self) -> Vec<(String, Choice)> {
        self.lock()
            .choices
            .iter()
            .map(|(k, c)| (k.clone(), c.clone()))
            .collect()
    }

    /// One paragraph for `--info`: how kernels are chosen here, and the remembered choices.
    pub fn report(&self) -> String {
        let mut out = match (self.options.mode, &self.path) {
            (TuneMode::Rule, _) => format!(
                "kernel choice: by rule (the profile's order; {TUNE_ENV}=rule), nothing measured"
            ),
            (mode, path) => {
                let how = match mode {
                    TuneMode::Fastest => format!(
                        "the fastest at every shape ({TUNE_ENV}=fastest: no margin for fewer \
                         pipelines)"
                    ),
                    _ => "within 15 % of the fastest on as few pipelines as that allows".into(),
                };
                match path {
                    Some(p) => format!(
                        "kernel choice: measured at first use of each shape, {how}, remembered \
                         in {}",
                        p.display()
                    ),
                    None => format!(
                        "kernel choice: measured at first use of each shape, {how}, remembered \
                         for this run only (no cache folder)"
                    ),
                }
            }
        };
        for (op, kernel) in &self.options.force {
            out += &format!("\n  forced ({KERNEL_ENV}): {op} = {kernel}");
        }
        let remembered = self.remembered();
        if self.options.mode.measures() {
            out += &format!("\n  {} remembered choices", remembered.len());
        }
        for (key, c) in remembered {
            let times: Vec<String> = c
                .micros
                .iter()
                .map(|(k, us)| format!("{k} {us:.0} us"))
                .collect();
            out += &format!("\n  {key}: {} ({})", c.kernel, times.join(", "));
        }
        out
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The file's choices and pipelines; `Err(None)` when there is no file, `Err(Some(why))` when it
/// is unusable.
#[allow(clippy::type_complexity)]
fn read_choices(path: &Path, identity: &str) -> Result<ChoiceFile, Option<String>> {
    // Bounded: a choice file holds a few hundred entries.
    let text = read_cache_file(path, 16 << 20)?.ok_or(None)?;
    let file: ChoiceFile = serde_json::from_slice(&text).map_err(|e| Some(format!("{e}")))?;
    if file.format != FORMAT {
        return Err(Some(format!(
            "format {}, this engine writes {FORMAT}",
            file.format
        )));
    }
    if file.identity != identity {
        return Err(Some(format!(
            "made for '{}', not this adapter ('{identity}')",
            file.identity
        )));
    }
    Ok(file)
}

/// The bytes of a cache file: `Ok(None)` when there is none; `Err` (why) for anything else that
/// is not a regular file of at most `max_bytes` (a folder, a FIFO, a huge file), unread.
pub(crate) fn read_cache_file(path: &Path, max_bytes: u64) -> Result<Option<Vec<u8>>, String> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.to_string()),
    };
    if !meta.is_file() {
        return Err("not a regular file".into());
    }
    if meta.len() > max_bytes {
        return Err(format!(
            "{} bytes, beyond the {max_bytes} accepted",
            meta.len()
        ));
    }
    std::fs::read(path).map(Some).map_err(|e| e.to_string())
}

/// Write `bytes` to `path` whole or not at all: a temporary file in the same folder (made if
/// missing), renamed over it.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.tmp", std::process::id()));
    let tmp = dir.join(name);
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            format!("{}: {e}", path.display())
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cobevmoe-tuner-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn choice(k: &str) -> Choice {
        Choice {
            pipelines: BTreeMap::new(),
            kernel: k.into(),
            micros: [(k.to_string(), 1.5), ("other".to_string(), 3.0)].into(),
        }
    }

    #[test]
    fn choices_round_trip_through_the_file() {
        let d = dir("round");
        let t = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        assert!(t.take_warning().is_none());
        t.record("conv3x3 a", choice("conv3x3_rows"));
        t.save().unwrap();
        let again = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        assert_eq!(again.cached("conv3x3 a"), Some(choice("conv3x3_rows")));
        // another adapter's identity: another file, nothing cached
        let other = Tuner::new(TuningOptions::measure(Some(d.clone())), "gpu".into());
        assert_eq!(other.cached("conv3x3 a"), None);
        assert_ne!(other.path(), again.path());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_corrupt_or_foreign_file_is_ignored_once_and_rewritten() {
        let d = dir("corrupt");
        let t = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp".into());
        let path = t.path().unwrap().to_path_buf();
        std::fs::create_dir_all(&d).unwrap();
        for bad in [
            "{not json".to_string(),
            serde_json::json!({"format": 1, "identity": "someone else", "choices": {}}).to_string(),
            serde_json::json!({"format": 99, "identity": "lvp", "choices": {}}).to_string(),
        ] {
            std::fs::write(&path, &bad).unwrap();
            let t = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp".into());
            let w = t.take_warning().expect("a warning");
            assert!(w.contains("ignored the kernel choices"), "{w}");
            assert!(t.take_warning().is_none(), "one warning");
            t.record("k", choice("x"));
            t.save().unwrap();
            let fresh = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp".into());
            assert!(fresh.take_warning().is_none());
            assert_eq!(fresh.cached("k"), Some(choice("x")));
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_rule_touches_no_file_and_force_parses() {
        let t = Tuner::new(TuningOptions::rule(), "lvp".into());
        assert!(t.path().is_none());
        t.record("k", choice("x"));
        t.save().unwrap();
        assert_eq!(
            parse_force(" conv3x3=conv3x3_rows, attention=attention ").unwrap(),
            vec![
                ("conv3x3".to_string(), "conv3x3_rows".to_string()),
                ("attention".to_string(), "attention".to_string())
            ]
        );
        assert!(parse_force("conv3x3").unwrap_err().contains("op=kernel"));
    }

    /// A choice between kernels `p` and `u` with these times, each kernel on the pipeline of
    /// its own name (the GEMMs: one pipeline a kernel whatever the shape).
    fn timed(kernel: &str, p_us: f64, u_us: f64) -> Choice {
        Choice {
            kernel: kernel.into(),
            micros: [("p".to_string(), p_us), ("u".to_string(), u_us)].into(),
            pipelines: [("p".into(), "P".into()), ("u".into(), "U".into())].into(),
        }
    }

    fn settling(key: &str, choice: Choice, movable: bool) -> Settling {
        Settling {
            key: key.into(),
            choice,
            movable,
            steps: 1,
        }
    }

    /// Shapes `op 0`, `op 1`, ... of `op`, each measured this run.
    fn movable(op: &str, choices: impl IntoIterator<Item = Choice>) -> Vec<Settling> {
        choices
            .into_iter()
            .enumerate()
            .map(|(i, c)| settling(&format!("{op} {i}"), c, true))
            .collect()
    }

    #[test]
    fn a_pipeline_that_saves_little_is_left_for_those_kept() {
        let none = std::collections::BTreeSet::new();
        // SwapFusion's five GEMM shapes as one first start measured them: one on the unpacked
        // kernel by 15 %, the others 15-19 % faster packed. All packed: 3 % slower in all.
        let shapes = [
            timed("p", 681.9, 784.0),
            timed("p", 3418.0, 3968.0),
            timed("u", 5153.0, 4478.8),
            timed("p", 6925.7, 8002.3),
            timed("p", 5984.7, 7095.5),
        ];
        let mut e: Vec<Settling> = shapes
            .iter()
            .enumerate()
            .map(|(i, c)| settling(&format!("gemm {i}"), c.clone(), true))
            .collect();
        assert_eq!(fewer_pipelines(&mut e, &none, 0.15), vec![2]);
        assert!(e.iter().all(|s| s.choice.kernel == "p"));
        // Within 2 % of the op's time it stays split (the move costs 3 %).
        let mut e: Vec<Settling> = shapes
            .iter()
            .enumerate()
            .map(|(i, c)| settling(&format!("gemm {i}"), c.clone(), true))
            .collect();
        assert!(fewer_pipelines(&mut e, &none, 0.02).is_empty());
        assert_eq!(e[2].choice.kernel, "u");
        // A remembered choice keeps its pipeline; the measured one may still move onto it.
        let mut e = vec![
            settling("gemm a", timed("u", 110.0, 100.0), false),
            settling("gemm b", timed("p", 100.0, 105.0), true),
        ];
        assert_eq!(fewer_pipelines(&mut e, &none, 0.15), vec![1]);
        assert_eq!(e[1].choice.kernel, "u");
        // Other ops are others' business: a transpose's pipeline does not count for a GEMM.
        let mut e = vec![
            settling("transpose a", timed("u", 200.0, 100.0), true),
            settling("gemm b", timed("p", 100.0, 105.0), true),
        ];
        assert!(fewer_pipelines(&mut e, &none, 0.15).is_empty());
    }

    #[test]
    fn moves_add_up_against_the_ops_time_and_need_a_pipeline_kept() {
        let none = std::collections::BTreeSet::new();
        // Three pipelines A, B, C at three shapes; emptying C costs 10 of 300 (the third shape
        // onto B), then B 30 more (the second and third onto A): at 5 % only C goes, at 15 %
        // both.
        let c = |kernel: &str, a: f64, b: f64, cc: f64| Choice {
            kernel: kernel.into(),
            micros: [("a".into(), a), ("b".into(), b), ("c".into(), cc)].into(),
            pipelines: [
                ("a".into(), "A".into()),
                ("b".into(), "B".into()),
                ("c".into(), "C".into()),
            ]
            .into(),
        };
        let shapes = [
            c("a", 100.0, 200.0, 300.0),
            c("b", 125.0, 100.0, 300.0),
            c("c", 115.0, 110.0, 100.0),
        ];
        let run = |within: f64| {
            let mut e: Vec<Settling> = shapes
                .iter()
                .enumerate()
                .map(|(i, c)| settling(&format!("conv3x3 {i}"), c.clone(), true))
                .collect();
            let moved = fewer_pipelines(&mut e, &none, within);
            (
                moved,
                e.iter()
                    .map(|s| s.choice.kernel.clone())
                    .collect::<Vec<_>>(),
            )
        };
        assert_eq!(
            run(0.05),
            (vec![2], vec!["a".into(), "b".into(), "b".into()])
        );
        assert_eq!(
            run(0.15),
            (vec![1, 2], vec!["a".into(), "a".into(), "a".into()])
        );
        // Shapes whose candidates share no pipeline (the convs' defines follow the shape) stay.
        let own = |kernel: &str, i: usize| Choice {
            kernel: kernel.into(),
            micros: [("a".into(), 100.0), ("b".into(), 101.0)].into(),
            pipelines: [("a".into(), format!("A{i}")), ("b".into(), format!("B{i}"))].into(),
        };
        let mut e = vec![
            settling("conv3x3 0", own("a", 0), true),
            settling("conv3x3 1", own("b", 1), true),
        ];
        assert!(fewer_pipelines(&mut e, &none, 0.15).is_empty());
        // A pipeline another op runs too is never emptied (its shapes stay), and others may
        // move onto it: ResNet's layer4 convs had left the implicit GEMM that its stride-2
        // conv (no other candidate) runs anyway.
        let mut e = movable(
            "conv2d",
            [
                timed("u", 165.0, 143.0),
                timed("u", 165.0, 143.0),
                timed("p", 50.0, 120.0),
            ],
        );
        let pinned = ["U".to_string()].into();
        assert!(fewer_pipelines(&mut e, &pinned, 0.15).is_empty());
        assert_eq!(fewer_pipelines(&mut e, &none, 0.15), vec![0, 1]);
    }

    #[test]
    fn a_move_costs_its_shape_once_for_every_step_that_runs_it() {
        let none = std::collections::BTreeSet::new();
        // Emptying U moves the first shape from 10 to 12 us: 2 of 30 us measured, within 15 %
        // counted once, but that shape is ten steps of the frame (ResNet's blocks): 20 of 120.
        let shapes = || movable("conv2d", [timed("u", 12.0, 10.0), timed("p", 20.0, 40.0)]);
        let mut once = shapes();
        assert_eq!(fewer_pipelines(&mut once, &none, 0.15), vec![0]);
        let mut counted = shapes();
        counted[0].steps = 10;
        assert!(fewer_pipelines(&mut counted, &none, 0.15).is_empty());
        assert_eq!(counted[0].choice.kernel, "u");
    }

    #[test]
    fn no_shape_moves_onto_a_kernel_far_slower_than_its_own() {
        let none = std::collections::BTreeSet::new();
        // Emptying U (as the decoder's Winograd conv) costs 2.0 of 97 us, within the op's 15 %,
        // but makes its shape 1.3x slower: it stays. 1.2x slower, it moves.
        let shapes = |w: f64| {
            movable(
                "conv3x3",
                [
                    timed("u", w * 1.3, w),
                    timed("p", 40.0, 80.0),
                    timed("p", 50.0, 90.0),
                ],
            )
        };
        let mut e = shapes(6.8);
        assert!(fewer_pipelines(&mut e, &none, 0.15).is_empty());
        assert_eq!(e[0].choice.kernel, "u");
        let mut e = movable("conv3x3", [timed("u", 8.16, 6.8), timed("p", 40.0, 80.0)]);
        assert_eq!(fewer_pipelines(&mut e, &none, 0.15), vec![0]);
    }

    #[test]
    fn a_shape_moves_onto_the_fastest_pipeline_kept() {
        let none = std::collections::BTreeSet::new();
        // Both pipelines stay (each the fastest by far somewhere); the third shape took U,
        // measured before P was in use, and moves to P, which is faster there.
        let mut e = movable(
            "gemm",
            [
                timed("p", 100.0, 200.0),
                timed("u", 300.0, 100.0),
                timed("u", 100.0, 120.0),
            ],
        );
        assert_eq!(fewer_pipelines(&mut e, &none, 0.0), vec![2]);
        assert_eq!(e[2].choice.kernel, "p");
        // A remembered choice stays where it is; a pinned pipeline counts as kept.
        let mut e = vec![
            settling("gemm a", timed("u", 100.0, 120.0), false),
            settling("gemm b", timed("u", 100.0, 120.0), true),
        ];
        assert!(fewer_pipelines(&mut e, &none, 0.0).is_empty());
        let pinned = ["P".to_string()].into();
        assert_eq!(fewer_pipelines(&mut e, &pinned, 0.0), vec![1]);
        assert_eq!(
            (e[0].choice.kernel.as_str(), e[1].choice.kernel.as_str()),
            ("u", "p")
        );
    }

    #[test]
    fn settling_moves_this_builds_choices_in_the_file_and_the_notes() {
        let d = dir("settle");
        let t = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        t.record("gemm old", timed("u", 50.0, 40.0));
        t.note("gemm old", "u", Origin::Cached);
        let since = t.used().len();
        t.record("gemm a", timed("p", 100.0, 120.0));
        t.note("gemm a", "p", Origin::Measured);
        t.record("gemm b", timed("u", 106.0, 100.0));
        t.note("gemm b", "u", Origin::Measured);
        // Only this build's: the remembered "old" (before `since`) neither moves nor keeps U.
        let uses = [("P".to_string(), 1), ("U".to_string(), 1)].into();
        assert!(t.settle(since, &uses, 0.15));
        assert_eq!(t.cached("gemm b").unwrap().kernel, "p");
        assert_eq!(t.cached("gemm old").unwrap().kernel, "u");
        assert_eq!(t.used()[2], ("gemm b".into(), "p".into(), Origin::Measured));
        let after = [("P".to_string(), 2)].into();
        assert!(!t.settle(since, &after, 0.15), "settled once");
        // Where another step of the build runs U too (a rule's op), U stays, and "a" moves
        // onto it (20 of the op's 200 us).
        t.record("gemm a", timed("p", 100.0, 120.0));
        t.record("gemm b", timed("u", 106.0, 100.0));
        t.forget_notes_since(since);
        t.note("gemm a", "p", Origin::Measured);
        t.note("gemm b", "u", Origin::Measured);
        let uses = [("P".to_string(), 1), ("U".to_string(), 2)].into();
        assert!(t.settle(since, &uses, 0.15));
        assert_eq!(t.cached("gemm a").unwrap().kernel, "u");
        assert_eq!(t.cached("gemm b").unwrap().kernel, "u");
        t.save().unwrap();
        let again = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        assert_eq!(again.cached("gemm b"), t.cached("gemm b"));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_shape_several_steps_run_still_moves() {
        // SwapFusion's three layers: each shape measured once, noted for each of its steps.
        let t = Tuner::new(TuningOptions::measure(None), "lvp 25".into());
        t.record("gemm a", timed("p", 100.0, 120.0));
        t.record("gemm b", timed("u", 106.0, 100.0));
        for (key, kernel) in [("gemm a", "p"), ("gemm b", "u")] {
            t.note(key, kernel, Origin::Measured);
            t.note(key, kernel, Origin::Cached);
            t.note(key, kernel, Origin::Cached);
        }
        let uses = [("P".to_string(), 3), ("U".to_string(), 3)].into();
        assert!(t.settle(0, &uses, 0.15));
        assert_eq!(t.cached("gemm b").unwrap().kernel, "p");
        // A fourth step on U that no measured choice put there pins it.
        t.record("gemm b", timed("u", 106.0, 100.0));
        let uses = [("P".to_string(), 3), ("U".to_string(), 4)].into();
        t.forget_notes_since(0);
        for (key, kernel) in [("gemm a", "p"), ("gemm b", "u")] {
            t.note(key, kernel, Origin::Measured);
            t.note(key, kernel, Origin::Cached);
            t.note(key, kernel, Origin::Cached);
        }
        assert!(t.settle(0, &uses, 0.15));
        assert_eq!(t.cached("gemm b").unwrap().kernel, "u");
        assert_eq!(t.cached("gemm a").unwrap().kernel, "u");
    }

    #[test]
    fn settling_counts_a_shape_for_every_step_noted() {
        // One shape noted for ten steps (ResNet's blocks): moving it costs ten times its
        // difference, past 15 %; noted for one step, the same move is within.
        let run = |steps: usize| {
            let t = Tuner::new(TuningOptions::measure(None), "lvp 25".into());
            t.record("conv2d a", timed("u", 12.0, 10.0));
            t.record("conv2d b", timed("p", 20.0, 40.0));
            t.note("conv2d a", "u", Origin::Measured);
            for _ in 1..steps {
                t.note("conv2d a", "u", Origin::Cached);
            }
            t.note("conv2d b", "p", Origin::Measured);
            let uses = [("U".to_string(), steps), ("P".to_string(), 1)].into();
            (
                t.settle(0, &uses, 0.15),
                t.cached("conv2d a").unwrap().kernel,
            )
        };
        assert_eq!(run(1), (true, "p".to_string()));
        assert_eq!(run(10), (false, "u".to_string()));
    }

    #[test]
    fn the_fastest_mode_measures_into_a_file_of_its_own() {
        let d = dir("fastest");
        let measure = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        let fastest = Tuner::new(
            TuningOptions {
                mode: TuneMode::Fastest,
                ..TuningOptions::measure(Some(d.clone()))
            },
            "lvp 25".into(),
        );
        assert!(TuneMode::Fastest.measures() && !TuneMode::Rule.measures());
        let (a, b) = (measure.path().unwrap(), fastest.path().unwrap());
        assert_ne!(
            a, b,
            "choices made with a margin are not the fastest mode's"
        );
        fastest.record("gemm a", timed("u", 106.0, 100.0));
        fastest.save().unwrap();
        let again = Tuner::new(TuningOptions::measure(Some(d.clone())), "lvp 25".into());
        assert_eq!(again.cached("gemm a"), None);
        assert!(
            fastest.report().contains("fastest at every shape"),
            "{}",
            fastest.report()
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}
