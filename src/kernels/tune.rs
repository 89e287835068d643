//! Which plan runs each convolution: timed on this machine the first time a shape is seen, and
//! kept in a per-user cache file keyed by CPU, thread count, pass, shape and the number of
//! streams it runs among (as burn's autotune and oneDNN's dispatch keep theirs), so that later
//! runs start with the winners.
//!
//! A convolution of one of the two streams of an inference pass ([`beside`]) shares the pool
//! with the other stream's, and is timed that way: each candidate runs beside a copy of itself.
//! The plans rank differently there: on a 2-core Xeon at batch 32, F(4×4) wins layer 3 beside
//! the other stream where F(2×2) wins alone (docs/performance.md, "Plans timed as the streams
//! run").
//!
//! Set by the environment, read once by [`configure_from_env`]:
//! - `RCFUSION_TUNE`: `on` (time what the cache lacks, within a budget), `off` (the default
//!   plans, bit for bit the same from run to run), `winograd` (Winograd F(4×4, 3×3) wherever
//!   it applies) or `winograd-2x2` (F(2×2, 3×3) wherever it applies).
//!   A program that never calls [`configure_from_env`] runs `off`.
//! - `RCFUSION_TUNE_BUDGET_S`: seconds a process may spend timing (default 5); what is left
//!   runs on the defaults and is tuned by a later run or by `rcfusion bench --mode tune`.
//! - `RCFUSION_CACHE_DIR`: the cache folder (else `$XDG_CACHE_HOME/rcfusion`, else
//!   `~/.cache/rcfusion`); the file is `conv-plans.json`.
//!
//! A missing, stale or corrupt cache, or one tuned on another CPU, falls back to the defaults
//! with a warning and is rewritten by the next tuning; it is never an error.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

use super::conv::{Geometry, Im2col};
use super::direct::{self, Along, Direct};
use super::dots::{self, Dots};
use super::machine::Machine;
use super::winograd::{self, Form, Product, Tiling};

/// Which of a convolution's three products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pass {
    Forward,
    InputGrad,
    WeightGrad,
}

impl Pass {
    /// 0, 1 and 2, in the order above.
    fn index(self) -> usize {
        self as usize
    }
}

/// How one convolution runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "algorithm", rename_all = "kebab-case")]
pub enum Plan {
    Im2col(Im2col),
    Winograd(Tiling),
    Dots(Dots),
    Direct(Direct),
}

impl Plan {
    /// Whether it reads the weight packed or transformed (Winograd's forward), so that a
    /// caller keeping the weight's packs has them made at its first call.
    pub fn reads_packed_weight(&self) -> bool {
        match self {
            Plan::Direct(d) => d.reads_packed_weight(),
            Plan::Winograd(_) => true,
            Plan::Im2col(_) | Plan::Dots(_) => false,
        }
    }

    /// The plan used where nothing was tuned: dot products for a forward pass with few
    /// output columns and a weight that streams from memory, a direct convolution for the
    /// other strided forward passes on AVX-512, else im2col.
    pub fn default_for(pass: Pass, g: &Geometry, machine: &Machine) -> Plan {
        if pass == Pass::Forward && dots::streams(g, machine) {
            return Plan::Dots(Dots::default_for(g, rayon::current_num_threads()));
        }
        if pass == Pass::Forward && direct::by_default(g) {
            return Plan::Direct(Direct::default_for(g));
        }
        Plan::Im2col(Im2col::default_for(pass, g, machine))
    }

    /// Whether the plan can run `pass` on `g` (a cache entry may have been edited by hand).
    pub fn fits(&self, pass: Pass, g: &Geometry) -> bool {
        match self {
            Plan::Im2col(cuts) => cuts.fits(pass, g),
            Plan::Winograd(tiling) => {
                let pass_ok = match tiling.product {
                    Product::Gemm => true,
                    // As `candidates` offers it: its packed transform is kept with an
                    // inference weight.
                    Product::AlongChannels => pass == Pass::Forward,
                };
                pass_ok && tiling.fits(g)
            }
            Plan::Dots(cuts) => pass == Pass::Forward && cuts.fits(),
            Plan::Direct(cut) => pass == Pass::Forward && cut.fits(),
        }
    }
}

impl std::fmt::Display for Plan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Plan::Im2col(c) => {
                write!(f, "im2col {} cols × {} rows", c.columns, c.block_rows)?;
                if c.out_blocks > 1 {
                    write!(f, " × {} output groups", c.out_blocks)?;
                }
                Ok(())
            }
            Plan::Winograd(t) => match t.product {
                Product::Gemm => write!(
                    f,
                    "winograd {} {} tiles × {} channels",
                    t.form, t.tiles, t.channels
                ),
                Product::AlongChannels => write!(
                    f,
                    "winograd {} {} tiles along output channels",
                    t.form, t.tiles
                ),
            },
            Plan::Dots(d) => write!(f, "dot products, {} output channels a task", d.rows),
            Plan::Direct(d) => match d.along {
                Along::Positions => write!(
                    f,
                    "direct {}×{} tiles × {} channels",
                    d.rows,
                    d.vectors * 16,
                    d.channels
                ),
                Along::Channels => write!(
                    f,
                    "direct {}×{} tiles along output channels × {} channels",
                    d.vectors * 16,
                    d.rows,
                    d.channels
                ),
            },
        }
    }
}

/// `channels×height×width → out_channels, k×k/stride pad p, batch n`.
pub fn describe(g: &Geometry) -> String {
    format!(
        "{}×{}×{} → {}, {}×{}/{} pad {}, batch {}",
        g.channels,
        g.height,
        g.width,
        g.out_channels,
        g.kernel[0],
        g.kernel[1],
        g.stride[0],
        g.padding[0],
        g.batch
    )
}

/// The candidates timed for `pass` on `g`, the default first: im2col's default with its
/// chunk and block halved and doubled, the output channels split over the threads where the
/// batch is too small to split the columns, dot products in bands of three sizes where the
/// output has few columns, and both Winograd forms where they apply.
pub fn candidates(pass: Pass, g: &Geometry, machine: &Machine, threads: usize) -> Vec<Plan> {
    let dot_products = || {
        let d = Dots::default_for(g, threads);
        [d.rows, d.rows / 2, d.rows * 2].map(|rows| Plan::Dots(Dots { rows: rows.max(1) }))
    };
    let d = Im2col::default_for(pass, g, machine);
    let mut im2col = vec![
        d,
        Im2col {
            columns: d.columns * 2,
            ..d
        },
        Im2col {
            columns: (d.columns / 2).max(64),
            ..d
        },
        Im2col {
            block_rows: d.block_rows * 2,
            ..d
        },
        Im2col {
            block_rows: (d.block_rows / 2).max(32),
            ..d
        },
    ];
    if pass == Pass::Forward && g.batch < 2 * threads && threads > 1 {
        for groups in [threads, 2 * threads] {
            im2col.push(Im2col {
                out_blocks: groups.min(g.out_channels),
                ..d
            });
        }
    }
    let mut plans = vec![Plan::default_for(pass, g, machine)];
    plans.extend(im2col.into_iter().map(Plan::Im2col));
    if pass == Pass::Forward && dots::eligible(g) {
        plans.extend(dot_products());
    }
    if pass == Pass::Forward {
        // Each register tile, with blocks of input channels whose reads for a tile fill half
        // of L1, and with them all in one block; along output channels, with blocks whose
        // packed weight fills a quarter of L2, and all in one, except for a k×k stride-k
        // projection: its packed weight (up to 51 MB) comes from memory at each call in the
        // network, but stays in L3 while the tuner times it, which made the 256@14² one look
        // faster than the dot products that ran it faster in the network (batch 1 on a Zen 3:
        // 3.3 against 2.5 ms a call).
        let along_channels = !g.is_patchify();
        for &(rows, vectors) in direct::tiles() {
            let l1 = direct::block_channels(g, vectors, machine.l1d_bytes / 2);
            let l2 = direct::packed_block_channels(g, vectors, machine.l2_bytes / 4);
            let cuts = [(Along::Positions, l1), (Along::Channels, l2)];
            let cuts = cuts
                .into_iter()
                .filter(|c| along_channels || c.0 != Along::Channels);
            for (along, block) in cuts {
                for channels in [block, g.channels] {
                    plans.push(Plan::Direct(Direct {
                        rows,
                        vectors,
                        channels,
                        along,
                    }));
                }
            }
        }
    }
    if winograd::eligible(g) {
        // A chunk's transformed input and products (ξ × (channels + out_channels) × tiles
        // floats, ξ the form's 16 or 36 positions) about the size of L2, and twice and four
        // times that (wider products).
        for form in Form::ALL {
            for channels in [g.channels.min(64), g.channels.min(128)] {
                let bytes = 4 * form.positions() * (channels + g.out_channels);
                let tiles = (machine.l2_bytes / bytes).max(16);
                let sizes: &[usize] = if channels == g.channels.min(64) {
                    &[1, 2, 4]
                } else {
                    &[2]
                };
                for &times in sizes {
                    plans.push(Plan::Winograd(Tiling {
                        form,
                        tiles: tiles * times,
                        channels,
                        product: Product::Gemm,
                    }));
                }
            }
            // Along output channels, forward only (its packed transform is kept with an
            // inference weight): chunks whose transformed input, at each position ξ, fills half
            // of L2, and a quarter of that.
            if pass == Pass::Forward {
                let tiles = machine.l2_bytes / (8 * g.channels.max(1));
                for tiles in [tiles / 4, tiles] {
                    plans.push(Plan::Winograd(Tiling {
                        form,
                        tiles: tiles.max(16),
                        channels: g.channels,
                        product: Product::AlongChannels,
                    }));
                }
            }
        }
    }
    let mut unique = Vec::with_capacity(plans.len());
    for p in plans {
        if p.fits(pass, g) && !unique.contains(&p) {
            unique.push(p);
        }
    }
    unique
}

/// What a process does with a shape it has no plan for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// The default plans.
    Off,
    /// The cached plan, else time the candidates within the budget.
    On,
    /// Time every shape once in this process, whatever the cache holds, with no budget.
    Retune,
    /// Winograd in this form wherever it applies, else the default.
    Winograd(Form),
}

impl Policy {
    fn from_env(value: Option<&str>) -> Result<Policy, String> {
        match value.map(str::trim) {
            None | Some("" | "on" | "1") => Ok(Policy::On),
            Some("off" | "0") => Ok(Policy::Off),
            Some("winograd" | "winograd-4x4") => Ok(Policy::Winograd(Form::F4x4)),
            Some("winograd-2x2") => Ok(Policy::Winograd(Form::F2x2)),
            Some(other) => Err(format!(
                "RCFUSION_TUNE={other:?} is not one of on, off, winograd, winograd-4x4, winograd-2x2; tuning is on"
            )),
        }
    }
}

/// One tuned plan as the cache file holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub cpu: String,
    pub threads: usize,
    pub pass: Pass,
    pub shape: Geometry,
    /// How many convolutions ran side by side on the pool: 1 alone, 2 for a stream of an
    /// inference pass ([`beside`]).
    pub streams: usize,
    pub plan: Plan,
    /// Its time, and the default plan's, in microseconds (of all `streams` runs at once).
    pub micros: u64,
    pub default_micros: u64,
}

impl Entry {
    fn key(&self) -> Key {
        (self.pass, self.shape, self.streams)
    }

    /// How many times faster than the default.
    pub fn speedup(&self) -> f64 {
        self.default_micros as f64 / self.micros.max(1) as f64
    }
}

/// What the cache file holds.
#[derive(Debug, Serialize, Deserialize)]
struct CacheFile {
    format: u32,
    entries: Vec<Entry>,
}

/// Bumped whenever a plan's meaning or the set of candidates changes, so an older file is
/// not read as this one and its shapes are timed again against the new candidates
/// (format 2: dot products; 3: direct convolutions; 4: Winograd F(4×4, 3×3); 5: streams;
/// 6: Winograd products along output channels; 7: Winograd weight gradients).
pub const FORMAT: u32 = 7;
const FILE_NAME: &str = "conv-plans.json";

/// Pass, shape and [`Entry::streams`].
type Key = (Pass, Geometry, usize);

/// The plans a cache file holds for `cpu` with `threads` threads, and what to warn of.
pub fn load(path: &Path, cpu: &str, threads: usize) -> (HashMap<Key, Plan>, Vec<String>) {
    let mut warnings = Vec::new();
    let file = match read_file(path) {
        Ok(Some(file)) => file,
        Ok(None) => return (HashMap::new(), warnings),
        Err(why) => {
            warnings.push(format!(
                "the plan cache {} {why}; using the default plans until they are tuned again",
                path.display()
            ));
            return (HashMap::new(), warnings);
        }
    };
    let mut plans = HashMap::new();
    let (mut others, mut misfits) = (Vec::new(), 0);
    for e in file.entries {
        if e.cpu != cpu || e.threads != threads {
            let machine = format!("{} with {} threads", e.cpu, e.threads);
            if !others.contains(&machine) {
                others.push(machine);
            }
        } else if e.plan.fits(e.pass, &e.shape) {
            plans.insert(e.key(), e.plan);
        } else {
            misfits += 1;
        }
    }
    if plans.is_empty() && !others.is_empty() {
        warnings.push(format!(
            "the plan cache {} was tuned on {}, not on {cpu} with {threads} threads; \
             using the default plans until they are tuned here",
            path.display(),
            others.join(", ")
        ));
    }
    if misfits > 0 {
        warnings.push(format!(
            "the plan cache {} holds {misfits} plan(s) that do not fit their shape; \
             those shapes use the default plans",
            path.display()
        ));
    }
    (plans, warnings)
}

/// The file's contents, `None` where there is none, or why it cannot be used.
fn read_file(path: &Path) -> Result<Option<CacheFile>, String> {
    let text = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("cannot be read ({e})")),
    };
    let file: CacheFile =
        serde_json::from_slice(&text).map_err(|e| format!("is not a plan cache ({e})"))?;
    if file.format != FORMAT {
        return Err(format!(
            "is in format {} of another rcfusion version (this one reads {FORMAT})",
            file.format
        ));
    }
    Ok(Some(file))
}

/// Writes `entry` into the cache file, keeping every other entry it holds (other machines'
/// among them) and dropping an unreadable file's contents. Processes sharing the file (two
/// trainings tuning at once) take turns through a lock beside it: each reads the file, adds
/// its entry and renames the new file into place, and unlocked, one would rename over an
/// entry the other had just added.
pub fn store(path: &Path, entry: &Entry) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut lock_path = path.as_os_str().to_owned();
    lock_path.push(".lock");
    let lock = std::fs::File::create(&lock_path)
        .with_context(|| format!("cannot open {}", Path::new(&lock_path).display()))?;
    // Released when `lock` is closed, returned or unwound.
    lock.lock()
        .with_context(|| format!("cannot lock {}", Path::new(&lock_path).display()))?;
    let mut entries = match read_file(path) {
        Ok(Some(file)) => file.entries,
        _ => Vec::new(),
    };
    entries
        .retain(|e| !(e.cpu == entry.cpu && e.threads == entry.threads && e.key() == entry.key()));
    entries.push(entry.clone());
    let file = CacheFile {
        format: FORMAT,
        entries,
    };
    crate::atomic::write(path, &serde_json::to_vec_pretty(&file)?)
}

/// The cache file this user's runs share, where there is a folder for it.
pub fn cache_path() -> Option<PathBuf> {
    let var = |name: &str| {
        std::env::var_os(name)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    let dir = var("RCFUSION_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("rcfusion")))
        .or_else(|| var("HOME").map(|d| d.join(".cache/rcfusion")))?;
    Some(dir.join(FILE_NAME))
}

/// The process's tuning state.
struct Tuner {
    policy: Policy,
    budget: Duration,
    spent: Duration,
    path: Option<PathBuf>,
    plans: HashMap<Key, Plan>,
    /// What this process timed, in order.
    tuned: Vec<Entry>,
    announced: bool,
    progress_shown: bool,
    budget_told: bool,
    store_failed: bool,
    /// No more timing: see [`close`].
    closed: bool,
    /// A thread is timing a shape's candidates; other threads that meet a shape wait for it
    /// to end ([`choose`]).
    timing: bool,
}

static TUNER: OnceLock<Mutex<Tuner>> = OnceLock::new();
/// Winograd runs of the forward, the input gradient and the weight gradient.
static WINOGRAD_RUNS: [AtomicUsize; 3] = [const { AtomicUsize::new(0) }; 3];

/// What one [`profiled`] stretch of work has run so far. The calls are one element per pass,
/// shape, streams and plan (a few dozen for the network, so a search is as quick as a hash),
/// with their wall times summed whole: microseconds truncated call by call would undercount
/// the short ones.
#[derive(Default)]
struct Recording {
    calls: Vec<(Calls, Duration)>,
    stream_ends: Vec<[Duration; 2]>,
}

/// A [`profiled`] stretch's recording, shared by every thread its work runs on.
type Recorder = Arc<Mutex<Recording>>;

/// What a [`profiled`] stretch of work ran.
#[derive(Debug, Default)]
pub struct Profile {
    /// The convolutions it ran on plans already chosen (those the tuner timed while it ran are
    /// its own), the longest first.
    pub calls: Vec<Calls>,
    /// For each pass of two streams side by side ([`streams_ended`]), when its first and its
    /// second stream ended, from the pass's start.
    pub stream_ends: Vec<[Duration; 2]>,
}

/// One pass, shape and plan's calls in a [`profiled`] stretch of work.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calls {
    pub pass: Pass,
    pub shape: Geometry,
    /// See [`Entry::streams`]: 2 for a stream of an inference pass, whose calls run beside the
    /// other stream's, so that two calls' wall times overlap.
    pub streams: usize,
    pub plan: Plan,
    pub calls: u64,
    /// The calls' wall times, summed, in microseconds.
    pub micros: u64,
}

fn recording(recorder: &Recorder) -> std::sync::MutexGuard<'_, Recording> {
    recorder
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// `f`'s result, and what it ran: each convolution with its calls and their summed wall time,
/// and when the streams of its side-by-side passes ended. That is where a pass's time goes, in
/// its place in the network rather than alone as in `cargo bench --bench conv`. The recording
/// follows the work onto the threads it is [`carried`] to; a profile inside `f` keeps what
/// runs under it to itself, and profiles on other threads are each their own.
pub fn profiled<T>(f: impl FnOnce() -> T) -> (T, Profile) {
    let recorder = Recorder::default();
    let out = within(
        Context {
            profile: Some(recorder.clone()),
            ..context()
        },
        f,
    );
    let Recording { calls, stream_ends } = std::mem::take(&mut *recording(&recorder));
    let mut calls: Vec<Calls> = calls
        .into_iter()
        .map(|(calls, time)| Calls {
            micros: time.as_micros() as u64,
            ..calls
        })
        .collect();
    calls.sort_by_key(|c| std::cmp::Reverse(c.micros));
    (out, Profile { calls, stream_ends })
}

/// Keeps, for the calling thread's [`profiled`] stretch if any, when the two streams of a pass
/// run side by side ended, from the pass's start: a pair waits for the later one, and a thread
/// slowed by the host shows as one stream ending well after the other.
pub fn streams_ended(ends: [Duration; 2]) {
    if let Some(recorder) = &context().profile {
        recording(recorder).stream_ends.push(ends);
    }
}

/// `run(plan)`, counted where the calling thread is [`profiled`].
fn counted(
    pass: Pass,
    g: &Geometry,
    context: &Context,
    plan: Plan,
    run: impl FnOnce(Plan) -> Vec<f32>,
) -> Vec<f32> {
    let Some(recorder) = &context.profile else {
        return run(plan);
    };
    let started = Instant::now();
    let output = run(plan);
    let elapsed = started.elapsed();
    let mut recording = recording(recorder);
    let same = |(c, _): &&mut (Calls, Duration)| {
        c.pass == pass && c.shape == *g && c.streams == context.streams && c.plan == plan
    };
    match recording.calls.iter_mut().find(same) {
        Some((c, time)) => {
            c.calls += 1;
            *time += elapsed;
        }
        None => recording.calls.push((
            Calls {
                pass,
                shape: *g,
                streams: context.streams,
                plan,
                calls: 1,
                micros: 0,
            },
            elapsed,
        )),
    }
    output
}

/// What the convolutions called from a thread run under.
#[derive(Clone)]
struct Context {
    /// A policy over the process's.
    policy: Option<Policy>,
    /// See [`Entry::streams`].
    streams: usize,
    /// Where its calls are counted, under [`profiled`].
    profile: Option<Recorder>,
}

thread_local! {
    static CONTEXT: RefCell<Context> = const {
        RefCell::new(Context {
            policy: None,
            streams: 1,
            profile: None,
        })
    };
}

/// The calling thread's context.
fn context() -> Context {
    CONTEXT.with(|c| c.borrow().clone())
}

/// Runs `f` under `context`, the thread's own restored after it, returned or unwound.
fn within<T>(context: Context, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<Context>);
    impl Drop for Restore {
        fn drop(&mut self) {
            if let Some(own) = self.0.take() {
                CONTEXT.with(|c| c.replace(own));
            }
        }
    }
    let _restore = Restore(Some(CONTEXT.with(|c| c.replace(context))));
    f()
}

fn tuner() -> &'static Mutex<Tuner> {
    TUNER.get_or_init(|| Mutex::new(Tuner::new(Policy::Off, Duration::from_secs(5), None)))
}

fn lock() -> std::sync::MutexGuard<'static, Tuner> {
    tuner()
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Tuner {
    fn new(policy: Policy, budget: Duration, path: Option<PathBuf>) -> Self {
        Tuner {
            policy,
            budget,
            spent: Duration::ZERO,
            path,
            plans: HashMap::new(),
            tuned: Vec::new(),
            announced: false,
            progress_shown: false,
            budget_told: false,
            store_failed: false,
            closed: false,
            timing: false,
        }
    }

    /// Says once that the budget is spent and the shapes left run on the defaults.
    fn tell_budget_spent(&mut self) {
        if self.budget_told {
            return;
        }
        self.budget_told = true;
        if self.progress_shown {
            eprintln!();
        }
        eprintln!(
            "tuning: the {:.1} s budget is spent; shapes not yet tuned run on the default plans \
             (a later run goes on, `rcfusion bench --mode tune` tunes all)",
            self.budget.as_secs_f64()
        );
    }

    /// Says once, before the first shape is timed, what is tuned and where it is kept.
    fn announce(&mut self, policy: Policy, machine: &Machine) {
        if self.announced {
            return;
        }
        self.announced = true;
        let budget = match policy {
            Policy::On => format!("at most {:.1} s this run", self.budget.as_secs_f64()),
            _ => "every shape".into(),
        };
        eprintln!(
            "tuning convolution plans for {} with {} threads ({budget}{})",
            machine.cpu,
            threads(),
            self.path
                .as_ref()
                .map(|p| format!("; kept in {}", p.display()))
                .unwrap_or_default()
        );
    }
}

/// Sets the policy, the budget and the cache from the environment (the module's head says
/// which variables), loads the cache, and prints its warnings. The binary calls this first.
pub fn configure_from_env() {
    let policy =
        Policy::from_env(std::env::var("RCFUSION_TUNE").ok().as_deref()).unwrap_or_else(|why| {
            eprintln!("warning: {why}");
            Policy::On
        });
    let budget = match std::env::var("RCFUSION_TUNE_BUDGET_S") {
        Err(_) => Duration::from_secs(5),
        Ok(text) => match text.trim().parse::<f64>() {
            Ok(s) if s.is_finite() && s >= 0.0 => Duration::from_secs_f64(s),
            _ => {
                eprintln!(
                    "warning: RCFUSION_TUNE_BUDGET_S={text:?} is not a number of seconds; 5 s"
                );
                Duration::from_secs(5)
            }
        },
    };
    configure(policy, budget, cache_path());
}

/// Sets the policy, the timing budget and the cache file (loaded now, its warnings printed).
pub fn configure(policy: Policy, budget: Duration, path: Option<PathBuf>) {
    let mut t = lock();
    *t = Tuner::new(policy, budget, path);
    if let Some(path) = &t.path {
        let (plans, warnings) = load(path, &Machine::current().cpu, threads());
        for w in warnings {
            eprintln!("warning: {w}");
        }
        t.plans = plans;
    }
}

/// Changes the policy only, keeping what was loaded and tuned.
pub fn set_policy(policy: Policy) {
    lock().policy = policy;
}

/// The policy of the convolutions called from this thread: its own ([`with_policy`]), else
/// the process's ([`set_policy`]).
fn policy() -> Policy {
    let own = CONTEXT.with(|c| c.borrow().policy);
    own.unwrap_or_else(|| lock().policy)
}

/// Whether the convolutions called from this thread are tuned afresh ([`Policy::Retune`]).
pub fn retuning() -> bool {
    policy() == Policy::Retune
}

/// Runs `f` with the convolutions called from this thread under `policy`.
pub fn with_policy<T>(policy: Policy, f: impl FnOnce() -> T) -> T {
    within(
        Context {
            policy: Some(policy),
            ..context()
        },
        f,
    )
}

/// `f`, to be run on another thread under this one's policy ([`with_policy`]) and streams
/// (the work a forward pass hands to rayon's threads).
pub fn carried<T>(f: impl FnOnce() -> T + Send) -> impl FnOnce() -> T + Send {
    let context = context();
    move || within(context, f)
}

/// [`carried`], for work that runs beside one other of its kind (one of the two streams of an
/// inference pass): its convolutions use the plans timed among twice this thread's streams.
pub fn beside<T>(f: impl FnOnce() -> T + Send) -> impl FnOnce() -> T + Send {
    let context = context();
    let streams = 2 * context.streams;
    move || within(Context { streams, ..context }, f)
}

/// The pool's threads a convolution gets among `streams` run side by side: what its
/// candidates are offered for.
pub fn threads_per_stream(streams: usize) -> usize {
    (threads() / streams.max(1)).max(1)
}

/// `f` run `streams` times at once on the pool, as side-by-side streams run one convolution
/// each; the first run's result. On fewer threads than runs, some run one after another.
pub fn run_as_streams<T: Send>(streams: usize, f: &(impl Fn() -> T + Sync)) -> T {
    if streams <= 1 {
        return f();
    }
    rayon::join(f, || run_as_streams(streams - 1, f)).0
}

/// Ends timing in this process: shapes the cache lacks run on the default plans from now on.
/// A server calls it once warmed up, so that no request waits while a new batch size is timed.
pub fn close() {
    lock().closed = true;
}

/// What this process has timed so far.
pub fn tuned() -> Vec<Entry> {
    lock().tuned.clone()
}

/// How many convolutions' `pass` has run as Winograd in this process.
pub fn winograd_runs(pass: Pass) -> usize {
    WINOGRAD_RUNS[pass.index()].load(Ordering::Relaxed)
}

fn threads() -> usize {
    rayon::current_num_threads()
}

/// Runs one convolution `pass` on `g` by the plan this process holds for it (`run` computes
/// the result by a given plan), timing the candidates first where the policy asks.
pub fn choose(pass: Pass, g: &Geometry, run: impl Fn(Plan) -> Vec<f32> + Sync) -> Vec<f32> {
    let run = |plan: Plan| {
        if matches!(plan, Plan::Winograd(_)) {
            WINOGRAD_RUNS[pass.index()].fetch_add(1, Ordering::Relaxed);
        }
        run(plan)
    };
    let machine = Machine::current();
    let default = Plan::default_for(pass, g, machine);
    let context = context();
    let policy = policy();
    match policy {
        Policy::Off => return counted(pass, g, &context, default, run),
        Policy::Winograd(form) => {
            let winograd = candidates(pass, g, machine, threads())
                .into_iter()
                .find(|p| matches!(p, Plan::Winograd(t) if t.form == form));
            return counted(pass, g, &context, winograd.unwrap_or(default), run);
        }
        Policy::On | Policy::Retune => {}
    }
    let key = (pass, *g, context.streams);
    let (_inside, nested) = Convolution::enter();
    // Decided under the lock, run after it is released: a thread waiting inside a
    // convolution's parallel loop may take up another convolution (the other stream's, or
    // another request's) and would block on the lock it holds itself. One thread times at
    // a time.
    let (decided, cached) = loop {
        let mut t = lock();
        let tuned_here = t.tuned.iter().any(|e| e.key() == key);
        let cached = t.plans.get(&key).copied();
        let decided = match (policy, cached) {
            (Policy::On, Some(plan)) => Some(plan),
            (Policy::Retune, Some(plan)) if tuned_here => Some(plan),
            _ if t.closed => Some(default),
            _ if policy == Policy::On && t.spent >= t.budget => {
                t.tell_budget_spent();
                Some(default)
            }
            // A shape met while another thread is timing waits for that timing to end,
            // helping with its runs: run beside it, it would be timed as part of the
            // candidates' times (the other stream's layers ran beside each of them). Where
            // this thread is already inside a convolution (the timing's own, or one whose
            // parallel loop it waits on), waiting could block the timing itself, and the
            // shape runs on what is held for it, to be timed at a later call.
            _ if t.timing && !nested => {
                drop(t);
                help_until_timed();
                continue;
            }
            _ if t.timing => Some(cached.unwrap_or(default)),
            _ => {
                t.announce(policy, machine);
                t.timing = true;
                None
            }
        };
        break (decided, cached);
    };
    if let Some(plan) = decided {
        return counted(pass, g, &context, plan, run);
    }
    let started = Instant::now();
    let timing = Timing;
    // Retuned, a shape has the plan its cache held, if any, to beat.
    let (entry, output) = time_candidates(pass, g, machine, context.streams, cached, run);
    drop(timing);
    let mut t = lock();
    t.spent += started.elapsed();
    t.plans.insert(key, entry.plan);
    if let Some(path) = t.path.clone()
        && let Err(e) = store(&path, &entry)
        && !t.store_failed
    {
        t.store_failed = true;
        eprintln!(
            "warning: cannot keep tuned plans in {}: {e:#}",
            path.display()
        );
    }
    t.tuned.push(entry);
    // A line that counts on in place, where someone is watching.
    if std::io::stderr().is_terminal() {
        eprint!(
            "\rtuning: {} shapes in {:.1} s ",
            t.tuned.len(),
            t.spent.as_secs_f64()
        );
        t.progress_shown = true;
    }
    output
}

/// Runs the pool's waiting work (the timing's runs among them) until no thread is timing.
fn help_until_timed() {
    while lock().timing {
        if rayon::yield_now() != Some(rayon::Yield::Executed) {
            std::thread::yield_now();
        }
    }
}

thread_local! {
    /// How many convolutions this thread is inside ([`choose`]), counting those it took up
    /// while waiting within one.
    static CONVOLUTIONS: Cell<usize> = const { Cell::new(0) };
}

/// This thread's place inside a convolution, left when dropped (returned or unwound).
struct Convolution;

impl Convolution {
    /// Enters one; says whether the thread was already inside another.
    fn enter() -> (Self, bool) {
        let depth = CONVOLUTIONS.with(|c| c.replace(c.get() + 1));
        (Convolution, depth > 0)
    }
}

impl Drop for Convolution {
    fn drop(&mut self) {
        CONVOLUTIONS.with(|c| c.set(c.get() - 1));
    }
}

/// Clears [`Tuner::timing`] when a timing ends, returned or unwound: a candidate that panicked
/// (in a server, which lives on) must not leave every later shape untimed.
struct Timing;

impl Drop for Timing {
    fn drop(&mut self) {
        lock().timing = false;
    }
}

/// Candidates timed again after the first round: those within this factor of the fastest...
const CLOSE_TO_FASTEST: f64 = 1.3;
/// ...at most this many of them (the default is timed again besides)...
const FINALISTS: usize = 4;
/// ...this many times more each, keeping each one's fastest time.
const RETIMES: usize = 2;
/// A plan the cache held for a shape tuned again stays unless a candidate is this many times
/// faster: the best few plans of a shape lie within a few per cent of each other, and a
/// retune in a noisy sitting would otherwise trade them by chance (docs/performance.md).
const BEATS_HELD: f64 = 1.1;

/// Times every candidate once, then the fastest few, the default and the `held` plan (the
/// cache's, where a shape is tuned again) [`RETIMES`] more times each, and returns the
/// winner's entry and the result of a run of it; `held` wins unless beaten by [`BEATS_HELD`].
/// One timing is not enough where calls vary from run to run: on a 2-core Xeon the mean of a
/// batch-1 layer is 15–40 % above its fastest run, more than the gaps between the best plans.
/// Among `streams`, each candidate runs beside copies of itself ([`run_as_streams`]) and is
/// offered as for the pool's share of one stream.
fn time_candidates(
    pass: Pass,
    g: &Geometry,
    machine: &Machine,
    streams: usize,
    held: Option<Plan>,
    run: impl Fn(Plan) -> Vec<f32> + Sync,
) -> (Entry, Vec<f32>) {
    let plans = candidates(pass, g, machine, threads_per_stream(streams));
    let held = held.and_then(|plan| plans.iter().position(|&p| p == plan));
    let timed = |plan: Plan| {
        let start = Instant::now();
        let out = run_as_streams(streams, &|| run(plan));
        (start.elapsed(), out)
    };
    // A plan that reads the weight packed (or transformed) packs it at its first run, once
    // for all later calls where the caller keeps the packs (inference): timed from its second
    // run, as the calls after the first take. Timed on its first, the packing (up to 3 ms on
    // top of layer 4.0's 1.6 ms at batch 1 on a Zen 3) would leave it out of the finalists.
    // Where the packs are not kept, every run packs and every time counts it.
    let mut times: Vec<Duration> = plans
        .iter()
        .map(|&plan| {
            if plan.reads_packed_weight() {
                timed(plan);
            }
            timed(plan).0
        })
        .collect();
    let mut by_time: Vec<usize> = (0..plans.len()).collect();
    by_time.sort_by_key(|&i| times[i]);
    let close = times[by_time[0]].mul_f64(CLOSE_TO_FASTEST);
    let mut finalists: Vec<usize> = by_time
        .into_iter()
        .filter(|&i| times[i] <= close)
        .take(FINALISTS)
        .collect();
    for i in std::iter::once(0).chain(held) {
        if !finalists.contains(&i) {
            finalists.push(i);
        }
    }
    // The fastest so far (a tie keeps the default), and the output of its latest run.
    let leader = |times: &[Duration]| {
        (0..times.len())
            .min_by_key(|&i| (times[i], i != 0))
            .unwrap_or(0)
    };
    let mut kept: Option<(usize, Vec<f32>)> = None;
    for _ in 0..RETIMES {
        for &i in &finalists {
            let (time, out) = timed(plans[i]);
            times[i] = times[i].min(time);
            if leader(&times) == i {
                kept = Some((i, out));
            }
        }
    }
    let winner = match held {
        Some(h) if times[leader(&times)].mul_f64(BEATS_HELD) > times[h] => h,
        _ => leader(&times),
    };
    let output = match kept {
        Some((i, out)) if i == winner => out,
        _ => run(plans[winner]),
    };
    let micros = |d: Duration| d.as_micros().min(u64::MAX as u128) as u64;
    let entry = Entry {
        cpu: machine.cpu.clone(),
        threads: threads(),
        pass,
        shape: *g,
        streams,
        plan: plans[winner],
        micros: micros(times[winner]),
        default_micros: micros(times[0]),
    };
    (entry, output)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2 MiB-L2 core, whatever this one is.
    fn test_machine() -> Machine {
        Machine {
            cpu: "test".into(),
            l1d_bytes: 48 << 10,
            l2_bytes: 2 << 20,
            l3_bytes: 32 << 20,
        }
    }

    fn shape(batch: usize) -> Geometry {
        Geometry {
            batch,
            channels: 8,
            height: 10,
            width: 10,
            out_channels: 6,
            kernel: [3, 3],
            stride: [1, 1],
            padding: [1, 1],
        }
    }

    fn entry(cpu: &str, threads: usize, pass: Pass, g: Geometry, plan: Plan) -> Entry {
        Entry {
            cpu: cpu.into(),
            threads,
            pass,
            shape: g,
            streams: 1,
            plan,
            micros: 10,
            default_micros: 20,
        }
    }

    const WINOGRAD: Plan = Plan::Winograd(Tiling {
        form: Form::F4x4,
        tiles: 64,
        channels: 8,
        product: Product::Gemm,
    });

    #[test]
    fn a_missing_cache_is_empty_and_quiet() {
        let dir = tempfile::tempdir().unwrap();
        let (plans, warnings) = load(&dir.path().join("none.json"), "cpu", 2);
        assert!(plans.is_empty() && warnings.is_empty());
    }

    #[test]
    fn stored_plans_load_for_their_machine_only() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/conv-plans.json");
        let g = shape(4);
        store(&path, &entry("A", 2, Pass::Forward, g, WINOGRAD)).unwrap();
        store(&path, &entry("B", 2, Pass::Forward, g, WINOGRAD)).unwrap();
        let cuts = Plan::Im2col(Im2col {
            columns: 100,
            block_rows: 40,
            out_blocks: 2,
        });
        // A second store for the same key replaces the first.
        store(&path, &entry("A", 2, Pass::Forward, g, cuts)).unwrap();
        store(&path, &entry("A", 2, Pass::InputGrad, g, WINOGRAD)).unwrap();
        // The same shape timed beside another stream is a plan of its own.
        let beside = Entry {
            streams: 2,
            ..entry("A", 2, Pass::Forward, g, WINOGRAD)
        };
        store(&path, &beside).unwrap();
        let (plans, warnings) = load(&path, "A", 2);
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(plans.len(), 3);
        assert_eq!(plans[&(Pass::Forward, g, 1)], cuts);
        assert_eq!(plans[&(Pass::InputGrad, g, 1)], WINOGRAD);
        assert_eq!(plans[&(Pass::Forward, g, 2)], WINOGRAD);
        assert_eq!(load(&path, "B", 2).0.len(), 1);
    }

    /// Writers storing at once each keep their entries: without the lock, one writer's rename
    /// drops what another added since it read the file (and two threads of one process share
    /// a temporary name).
    #[test]
    fn writers_storing_at_once_lose_no_entry() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("conv-plans.json");
        let (writers, each) = (4, 12);
        std::thread::scope(|s| {
            for w in 0..writers {
                let path = &path;
                s.spawn(move || {
                    for i in 0..each {
                        let g = shape(1 + w * each + i);
                        store(path, &entry("cpu", 2, Pass::Forward, g, WINOGRAD)).unwrap();
                    }
                });
            }
        });
        let (plans, warnings) = load(&path, "cpu", 2);
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(plans.len(), writers * each);
    }

    #[test]
    fn a_cache_from_another_cpu_or_thread_count_warns_and_gives_no_plans() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("conv-plans.json");
        store(
            &path,
            &entry("Other CPU", 2, Pass::Forward, shape(4), WINOGRAD),
        )
        .unwrap();
        for (cpu, threads) in [("This CPU", 2), ("Other CPU", 8)] {
            let (plans, warnings) = load(&path, cpu, threads);
            assert!(plans.is_empty());
            assert_eq!(warnings.len(), 1, "{warnings:?}");
            assert!(
                warnings[0].contains("tuned on Other CPU with 2 threads"),
                "{warnings:?}"
            );
            assert!(warnings[0].contains("default plans"), "{warnings:?}");
        }
    }

    #[test]
    fn a_corrupt_or_stale_cache_warns_and_gives_no_plans() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("conv-plans.json");
        let stale = serde_json::json!({"format": FORMAT + 1, "entries": []}).to_string();
        let stale_says = format!("in format {} of another rcfusion version", FORMAT + 1);
        for (bytes, says) in [
            (
                &b"{\"format\": 1, \"entries\": [{\"cpu\": "[..],
                "is not a plan cache",
            ),
            (&b"\xff\xfe garbage"[..], "is not a plan cache"),
            (&b"[1, 2, 3]"[..], "is not a plan cache"),
            (stale.as_bytes(), &stale_says[..]),
        ] {
            std::fs::write(&path, bytes).unwrap();
            let (plans, warnings) = load(&path, "cpu", 2);
            assert!(plans.is_empty());
            assert_eq!(warnings.len(), 1, "{warnings:?}");
            assert!(warnings[0].contains(says), "{warnings:?}");
            assert!(warnings[0].contains(&path.display().to_string()));
        }
        // Storing over a corrupt file starts it afresh.
        std::fs::write(&path, b"not json").unwrap();
        store(&path, &entry("cpu", 2, Pass::Forward, shape(4), WINOGRAD)).unwrap();
        let (plans, warnings) = load(&path, "cpu", 2);
        assert!(warnings.is_empty() && plans.len() == 1);
    }

    #[test]
    fn plans_that_do_not_fit_their_shape_are_dropped_with_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("conv-plans.json");
        let strided = Geometry {
            stride: [2, 2],
            ..shape(4)
        };
        let zero = Plan::Im2col(Im2col {
            columns: 0,
            block_rows: 8,
            out_blocks: 1,
        });
        store(&path, &entry("cpu", 2, Pass::Forward, strided, WINOGRAD)).unwrap();
        // Dot products compute the forward pass only.
        let dots = Plan::Dots(Dots { rows: 4 });
        store(&path, &entry("cpu", 2, Pass::WeightGrad, shape(4), dots)).unwrap();
        store(&path, &entry("cpu", 2, Pass::InputGrad, shape(4), zero)).unwrap();
        // Products along output channels are a forward plan only.
        let along = |pass| {
            let tiling = Tiling {
                form: Form::F4x4,
                tiles: 16,
                channels: shape(2).channels,
                product: Product::AlongChannels,
            };
            entry("cpu", 2, pass, shape(2), Plan::Winograd(tiling))
        };
        store(&path, &along(Pass::InputGrad)).unwrap();
        store(&path, &along(Pass::Forward)).unwrap();
        store(&path, &entry("cpu", 2, Pass::Forward, shape(4), WINOGRAD)).unwrap();
        let (plans, warnings) = load(&path, "cpu", 2);
        assert_eq!(plans.len(), 2);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].contains("4 plan(s) that do not fit"),
            "{warnings:?}"
        );
    }

    #[test]
    fn candidates_start_with_the_default_and_all_fit() {
        let machine = test_machine();
        for g in [
            shape(1),
            shape(32),
            Geometry {
                stride: [2, 2],
                ..shape(4)
            },
        ] {
            for pass in [Pass::Forward, Pass::InputGrad, Pass::WeightGrad] {
                let plans = candidates(pass, &g, &machine, 2);
                assert_eq!(plans[0], Plan::default_for(pass, &g, &machine));
                assert!(plans.iter().all(|p| p.fits(pass, &g)));
                let winograd = plans.iter().any(|p| matches!(p, Plan::Winograd(_)));
                let eligible = g.stride == [1, 1];
                assert_eq!(winograd, eligible, "{pass:?} {g:?}");
                let along = plans
                    .iter()
                    .any(|p| matches!(p, Plan::Winograd(t) if t.product == Product::AlongChannels));
                assert_eq!(along, eligible && pass == Pass::Forward, "{pass:?} {g:?}");
                let groups = plans
                    .iter()
                    .any(|p| matches!(p, Plan::Im2col(c) if c.out_blocks > 1));
                assert_eq!(
                    groups,
                    pass == Pass::Forward && g.batch < 4,
                    "{pass:?} {g:?}"
                );
            }
        }
    }

    #[test]
    fn dot_products_are_offered_for_few_columns_and_the_default_where_the_weight_streams() {
        let machine = test_machine();
        let is_dots = |p: &Plan| matches!(p, Plan::Dots(_));
        // 16 columns and a 192-byte weight: offered beside im2col, which stays the default.
        let small = Geometry {
            height: 4,
            width: 4,
            kernel: [1, 1],
            padding: [0, 0],
            ..shape(1)
        };
        // The deepest projection: one column and a 51 MB weight.
        let deep = Geometry::square(1, 512, 7, 512, [7, 7, 0]);
        let forward = candidates(Pass::Forward, &small, &machine, 2);
        assert!(
            forward.iter().any(is_dots) && !is_dots(&forward[0]),
            "{forward:?}"
        );
        let forward = candidates(Pass::Forward, &deep, &machine, 2);
        assert!(is_dots(&forward[0]), "{forward:?}");
        assert!(
            forward.iter().any(|p| matches!(p, Plan::Im2col(_))),
            "{forward:?}"
        );
        for pass in [Pass::InputGrad, Pass::WeightGrad] {
            for g in [small, deep] {
                let plans = candidates(pass, &g, &machine, 2);
                assert!(!plans.iter().any(is_dots), "{pass:?} {plans:?}");
                assert!(!is_dots(&Plan::default_for(pass, &g, &machine)));
            }
        }
        // Many columns: not offered.
        assert!(
            !candidates(Pass::Forward, &shape(1), &machine, 2)
                .iter()
                .any(is_dots)
        );
    }

    #[test]
    fn direct_convolutions_are_offered_forward_and_the_default_for_strided_layers() {
        let machine = test_machine();
        let is_direct = |p: &Plan| matches!(p, Plan::Direct(_));
        let stem = Geometry::square(2, 3, 32, 8, [7, 2, 3]);
        let shortcut = Geometry::square(2, 8, 16, 16, [1, 2, 0]);
        let same = Geometry::square(2, 8, 16, 8, [3, 1, 1]);
        let patchify = Geometry::square(2, 8, 14, 16, [7, 7, 0]);
        for g in [stem, shortcut, same, patchify] {
            let forward = candidates(Pass::Forward, &g, &machine, 2);
            let tiles: Vec<(usize, usize, Along)> = forward
                .iter()
                .filter_map(|p| match p {
                    Plan::Direct(d) => Some((d.rows, d.vectors, d.along)),
                    _ => None,
                })
                .collect();
            // Every tile along positions, and along output channels except for a projection.
            let offered = |along| {
                direct::tiles()
                    .iter()
                    .filter(|&&(rows, vectors)| tiles.contains(&(rows, vectors, along)))
                    .count()
            };
            assert_eq!(offered(Along::Positions), direct::tiles().len(), "{g:?}");
            let along_channels = if g == patchify {
                0
            } else {
                direct::tiles().len()
            };
            assert_eq!(offered(Along::Channels), along_channels, "{g:?}");
            for pass in [Pass::InputGrad, Pass::WeightGrad] {
                let plans = candidates(pass, &g, &machine, 2);
                assert!(!plans.iter().any(is_direct), "{pass:?} {plans:?}");
                assert!(!is_direct(&Plan::default_for(pass, &g, &machine)));
            }
        }
        // The default for a strided kernel that is not a patchify projection, where the CPU
        // runs the AVX-512 kernels; im2col's elsewhere.
        for g in [stem, shortcut] {
            let default = Plan::default_for(Pass::Forward, &g, &machine);
            let avx512 = super::super::lanes::Isa::best() == super::super::lanes::Isa::Avx512;
            assert_eq!(is_direct(&default), avx512, "{g:?}");
        }
        for g in [same, patchify] {
            let default = Plan::default_for(Pass::Forward, &g, &machine);
            assert!(matches!(default, Plan::Im2col(_)), "{g:?}: {default:?}");
        }
    }

    /// `plan`'s place among `plans`, and how many times it has run, this run counted.
    fn tally_run(plans: &[Plan], runs: &Mutex<Vec<usize>>, plan: Plan) -> (usize, usize) {
        let i = plans.iter().position(|&p| p == plan).expect("a candidate");
        let mut runs = runs.lock().unwrap();
        runs[i] += 1;
        (i, runs[i])
    }

    #[test]
    fn the_closest_candidates_are_timed_again_and_the_fastest_of_them_wins() {
        // The second candidate is the fastest, but its first run is slow; the third's first
        // run is its fastest. One timing each would keep the third.
        let machine = test_machine();
        let g = Geometry::square(1, 16, 28, 16, [3, 1, 1]);
        let plans = candidates(Pass::Forward, &g, &machine, threads());
        assert!(plans.len() >= 3, "{plans:?}");
        let runs = Mutex::new(vec![0usize; plans.len()]);
        let run = |plan: Plan| {
            let (i, n) = tally_run(&plans, &runs, plan);
            // Margins of 10 ms and more, as a sleep on a busy machine runs over: the second
            // is within 30% of the third's first run, the others far outside it.
            let ms = match (i, n) {
                (1, 1) => 42,
                (1, _) => 20,
                (2, 1) => 40,
                (2, _) => 60,
                _ => 100,
            };
            std::thread::sleep(Duration::from_millis(ms));
            vec![i as f32]
        };
        let (entry, output) = time_candidates(Pass::Forward, &g, &machine, 1, None, run);
        assert_eq!(entry.plan, plans[1]);
        assert_eq!(output, [1.0], "the output is the winner's");
        assert!(entry.micros < 40_000, "{}", entry.micros);
        assert!(entry.default_micros >= 100_000, "{}", entry.default_micros);
        // The distant candidates ran once (twice, those that pack their weight); the two
        // close ones and the default three times.
        let runs = runs.into_inner().unwrap();
        assert_eq!(&runs[..3], [3, 3, 3]);
        let once = |i: usize| 1 + usize::from(plans[i].reads_packed_weight());
        assert!((3..plans.len()).all(|i| runs[i] == once(i)), "{runs:?}");
    }

    #[test]
    fn a_plan_the_cache_held_stays_unless_clearly_beaten() {
        // The third candidate is held, and timed again though far from the fastest first
        // timing: a second within 10% of it leaves it, one twice as fast takes its place.
        let machine = test_machine();
        let g = Geometry::square(1, 16, 28, 16, [3, 1, 1]);
        let plans = candidates(Pass::Forward, &g, &machine, threads());
        assert!(plans.len() >= 3, "{plans:?}");
        for (held_first_ms, challenger_ms, winner) in [(80, 39, 2), (40, 20, 1)] {
            let runs = Mutex::new(vec![0usize; plans.len()]);
            let run = |plan: Plan| {
                let (i, n) = tally_run(&plans, &runs, plan);
                let ms = match (i, n) {
                    (1, _) => challenger_ms,
                    (2, 1) => held_first_ms,
                    (2, _) => 40,
                    _ => 100,
                };
                std::thread::sleep(Duration::from_millis(ms));
                vec![i as f32]
            };
            let (entry, output) =
                time_candidates(Pass::Forward, &g, &machine, 1, Some(plans[2]), run);
            assert_eq!(entry.plan, plans[winner], "{challenger_ms} ms");
            assert_eq!(output, [winner as f32], "the output is the winner's");
            let runs = runs.into_inner().unwrap();
            assert!(runs[2] >= 3, "the held plan is timed again: {runs:?}");
        }
    }

    #[test]
    fn a_plan_that_packs_its_weight_is_timed_after_its_packing_run() {
        // Every plan that reads the weight packed is the fastest once it is packed, but its
        // first run packs it and is the slowest of all; timed on it, none would be timed again.
        let machine = test_machine();
        let g = Geometry::square(1, 16, 28, 16, [3, 2, 1]);
        let plans = candidates(Pass::Forward, &g, &machine, threads());
        assert!(plans.iter().any(Plan::reads_packed_weight), "{plans:?}");
        let runs = Mutex::new(vec![0usize; plans.len()]);
        let run = |plan: Plan| {
            let (i, n) = tally_run(&plans, &runs, plan);
            let ms = match (plan.reads_packed_weight(), n) {
                (true, 1) => 120,
                (true, _) => 10,
                (false, _) => 40,
            };
            std::thread::sleep(Duration::from_millis(ms));
            vec![i as f32]
        };
        let (entry, _) = time_candidates(Pass::Forward, &g, &machine, 1, None, run);
        assert!(entry.plan.reads_packed_weight(), "{}", entry.plan);
        assert!(entry.micros < 40_000, "{}", entry.micros);
    }

    #[test]
    fn the_environment_names_the_policy() {
        assert_eq!(Policy::from_env(None), Ok(Policy::On));
        assert_eq!(Policy::from_env(Some("off")), Ok(Policy::Off));
        assert_eq!(
            Policy::from_env(Some(" winograd ")),
            Ok(Policy::Winograd(Form::F4x4))
        );
        assert_eq!(
            Policy::from_env(Some("winograd-4x4")),
            Ok(Policy::Winograd(Form::F4x4))
        );
        assert_eq!(
            Policy::from_env(Some("winograd-2x2")),
            Ok(Policy::Winograd(Form::F2x2))
        );
        assert!(
            Policy::from_env(Some("fast"))
                .unwrap_err()
                .contains("\"fast\"")
        );
    }

    #[test]
    fn a_profile_counts_the_calls_it_ran_on_every_thread_and_only_those() {
        let (alone, beside_it) = (
            Geometry::square(1, 4, 6, 5, [3, 1, 1]),
            Geometry::square(1, 5, 6, 4, [1, 1, 0]),
        );
        let run = |g: &Geometry| {
            choose(Pass::Forward, g, |_| {
                std::thread::sleep(Duration::from_millis(2));
                vec![1.0]
            })
        };
        // Not profiled: not counted.
        run(&alone);
        let (output, Profile { calls, stream_ends }) = profiled(|| {
            with_policy(Policy::Off, || {
                run(&alone);
                run(&alone);
                // A stream on another of the pool's threads, as an inference pass runs one.
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(2)
                    .build()
                    .unwrap();
                let streams = (beside(|| run(&alone)), beside(|| run(&beside_it)));
                pool.install(|| rayon::join(streams.0, streams.1))
            })
        });
        assert_eq!(output, (vec![1.0], vec![1.0]));
        run(&alone);
        let default = |g: &Geometry| Plan::default_for(Pass::Forward, g, Machine::current());
        let of = |g: &Geometry, streams: usize| {
            calls
                .iter()
                .find(|c| c.shape == *g && c.streams == streams)
                .unwrap_or_else(|| panic!("{g:?} in {streams} streams is missing from {calls:?}"))
        };
        assert_eq!(calls.len(), 3, "{calls:?}");
        for (g, streams, count) in [(alone, 1, 2), (alone, 2, 1), (beside_it, 2, 1)] {
            let c = of(&g, streams);
            assert_eq!(
                (c.pass, c.plan, c.calls),
                (Pass::Forward, default(&g), count)
            );
            assert!(c.micros >= 2_000 * count, "{c:?}");
        }
        assert!(
            calls.windows(2).all(|w| w[0].micros >= w[1].micros),
            "the longest first: {calls:?}"
        );
        assert!(stream_ends.is_empty(), "no pass reported its streams");
    }

    #[test]
    fn profiles_at_once_and_within_one_another_each_keep_their_own() {
        let (outer_shape, inner_shape, other_shape) = (
            Geometry::square(1, 3, 5, 2, [1, 1, 0]),
            Geometry::square(1, 2, 5, 3, [1, 1, 0]),
            Geometry::square(1, 2, 3, 3, [1, 1, 0]),
        );
        let run = |g: &Geometry| with_policy(Policy::Off, || choose(Pass::Forward, g, |_| vec![]));
        let shapes = |profile: &Profile| -> Vec<(Geometry, u64)> {
            profile.calls.iter().map(|c| (c.shape, c.calls)).collect()
        };
        let ((inner, other), outer) = profiled(|| {
            run(&outer_shape);
            // Another thread's profile, running while this one does.
            let other = std::thread::scope(|s| {
                s.spawn(|| {
                    profiled(|| {
                        run(&other_shape);
                        streams_ended([Duration::from_millis(3), Duration::from_millis(4)]);
                    })
                    .1
                })
                .join()
                .unwrap()
            });
            let ((), inner) = profiled(|| {
                run(&inner_shape);
                run(&inner_shape);
            });
            streams_ended([Duration::from_millis(1), Duration::from_millis(2)]);
            run(&outer_shape);
            (inner, other)
        });
        assert_eq!(shapes(&outer), [(outer_shape, 2)]);
        assert_eq!(
            outer.stream_ends,
            [[Duration::from_millis(1), Duration::from_millis(2)]]
        );
        assert_eq!(shapes(&inner), [(inner_shape, 2)]);
        assert!(inner.stream_ends.is_empty());
        assert_eq!(shapes(&other), [(other_shape, 1)]);
        assert_eq!(
            other.stream_ends,
            [[Duration::from_millis(3), Duration::from_millis(4)]]
        );
        // Outside every profile, nothing is kept, for the next profile or any other.
        streams_ended([Duration::ZERO; 2]);
        run(&outer_shape);
        let ((), next) = profiled(|| ());
        assert!(
            next.calls.is_empty() && next.stream_ends.is_empty(),
            "{next:?}"
        );
    }

    /// Held by the tests that time: the process's policy stays off, so the flag that one
    /// thread is timing is theirs alone, one at a time.
    static TIMING_TESTS: Mutex<()> = Mutex::new(());

    fn timing_test() -> std::sync::MutexGuard<'static, ()> {
        TIMING_TESTS
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    #[test]
    fn a_candidate_that_panics_leaves_later_shapes_to_be_timed() {
        let _alone = timing_test();
        with_policy(Policy::Retune, || {
            let failed = Geometry::square(1, 5, 9, 7, [3, 1, 1]);
            let panicked = std::panic::catch_unwind(|| {
                choose(Pass::Forward, &failed, |_| panic!("a candidate failed"))
            });
            assert!(panicked.is_err());
            let runs = AtomicUsize::new(0);
            choose(Pass::Forward, &shape(3), |_| {
                runs.fetch_add(1, Ordering::Relaxed);
                Vec::new()
            });
            assert!(runs.into_inner() > 1, "the next shape ran once, untimed");
        });
    }

    /// A run of 4 ms that counts how many runs are under way at once, and the most so far.
    fn counted_run(running: &AtomicUsize, most: &AtomicUsize) -> Vec<f32> {
        let now = running.fetch_add(1, Ordering::SeqCst) + 1;
        most.fetch_max(now, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(4));
        running.fetch_sub(1, Ordering::SeqCst);
        Vec::new()
    }

    #[test]
    fn a_shape_met_while_another_thread_times_it_waits_for_the_plan() {
        let _alone = timing_test();
        let g = Geometry::square(1, 7, 11, 5, [3, 1, 1]);
        let (running, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let meet = || choose(Pass::Forward, &g, |_| counted_run(&running, &most));
        // Three threads: two for the timer's candidate and its copy, one for the other
        // stream, which without waiting ran its call beside them.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| with_policy(Policy::Retune, || rayon::join(beside(meet), beside(meet))));
        assert_eq!(
            most.into_inner(),
            2,
            "a call ran beside the candidates' timing"
        );
        let timed = tuned().iter().filter(|e| e.shape == g).count();
        assert_eq!(timed, 1);
    }

    #[test]
    fn a_convolution_met_inside_a_timing_runs_without_waiting_for_it() {
        let _alone = timing_test();
        let (outer, inner) = (
            Geometry::square(1, 9, 7, 3, [3, 1, 1]),
            Geometry::square(1, 3, 7, 9, [3, 1, 1]),
        );
        // Each candidate of the outer shape meets the inner one while its own timing is
        // under way, as a thread does that takes up another stream's work while it waits on
        // a timed run: waiting there for the timing to end would wait forever.
        let (done, finished) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            with_policy(Policy::Retune, || {
                choose(Pass::Forward, &outer, |_| {
                    choose(Pass::Forward, &inner, |_| Vec::new());
                    Vec::new()
                })
            });
            done.send(()).unwrap();
        });
        let ended = finished.recv_timeout(Duration::from_secs(30));
        assert!(
            ended.is_ok(),
            "the inner convolution waited on the timing around it"
        );
        assert!(tuned().iter().any(|e| e.shape == outer));
    }

    #[test]
    fn a_shape_met_beside_another_stream_is_timed_beside_a_copy_of_itself() {
        let _alone = timing_test();
        let g = Geometry::square(1, 6, 10, 6, [3, 1, 1]);
        // The most runs of a candidate at once while `g` is met beside another stream or
        // alone (each run long enough for the pool's other thread to take up a copy).
        let most_at_once = |is_beside: bool| {
            let (running, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
            let meet = || choose(Pass::Forward, &g, |_| counted_run(&running, &most));
            if is_beside {
                beside(meet)()
            } else {
                meet()
            };
            most.into_inner()
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            with_policy(Policy::Retune, || {
                assert_eq!(most_at_once(false), 1);
                assert_eq!(most_at_once(true), 2);
            })
        });
        let timed: Vec<usize> = tuned()
            .iter()
            .filter(|e| e.shape == g)
            .map(|e| e.streams)
            .collect();
        assert_eq!(timed, [1, 2]);
    }

    #[test]
    fn a_thread_override_picks_winograd_where_it_applies() {
        let g = shape(2);
        let seen = |policy| {
            let picked = Mutex::new(Vec::new());
            with_policy(policy, || {
                choose(Pass::Forward, &g, |plan| {
                    picked.lock().unwrap().push(plan);
                    Vec::new()
                })
            });
            picked.into_inner().unwrap()
        };
        for form in Form::ALL {
            let winograd = seen(Policy::Winograd(form));
            assert!(
                matches!(winograd[..], [Plan::Winograd(t)] if t.form == form),
                "{winograd:?}"
            );
        }
        let off = seen(Policy::Off);
        assert_eq!(
            off,
            [Plan::default_for(Pass::Forward, &g, Machine::current())]
        );
    }
}
