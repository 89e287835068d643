//! The plan cache file: tuned plans keyed by CPU, thread count, pass, shape and the number of
//! streams they ran among, each with a digest of the candidates it was chosen from, so that a
//! plan chosen from another rcfusion's candidates is timed again. Processes sharing the file
//! take turns writing it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::kernels::geometry::Geometry;
use crate::kernels::machine::Machine;
use crate::kernels::plan::{Pass, Plan};
use crate::kernels::select;

/// One tuned plan as the cache file holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub cpu: String,
    pub threads: usize,
    pub pass: Pass,
    pub shape: Geometry,
    /// How many convolutions ran side by side on the pool: 1 alone, 2 for a stream of an
    /// inference pass.
    pub streams: usize,
    pub plan: Plan,
    /// Its time, and the default plan's, in microseconds (of all `streams` runs at once).
    pub micros: u64,
    pub default_micros: u64,
    /// The digest of the candidates it won among ([`digest`]); an entry without one (written by
    /// hand) is timed again.
    #[serde(default)]
    pub candidates: String,
}

impl Entry {
    pub(super) fn key(&self) -> Key {
        (self.pass, self.shape, self.streams)
    }

    /// How many times faster than the default.
    pub fn speedup(&self) -> f64 {
        self.default_micros as f64 / self.micros.max(1) as f64
    }
}

/// Pass, shape and [`Entry::streams`].
pub(super) type Key = (Pass, Geometry, usize);

/// What the cache file holds.
#[derive(Debug, Serialize, Deserialize)]
struct CacheFile {
    format: u32,
    entries: Vec<Entry>,
}

/// The layout of the file. Which plans an entry may hold is its [`Entry::candidates`]' to
/// say, so a new kernel or candidate needs no new format.
pub const FORMAT: u32 = 8;
const FILE_NAME: &str = "conv-plans.json";

/// The candidates timed for `pass` on `g` among `streams` side by side, on a pool of `threads`
/// threads: each stream is offered its share of them.
pub fn candidates(
    pass: Pass,
    g: &Geometry,
    machine: &Machine,
    threads: usize,
    streams: usize,
) -> Vec<Plan> {
    select::candidates(pass, g, machine, (threads / streams.max(1)).max(1))
}

/// A short digest of a candidate list: an entry chosen from other candidates than this
/// rcfusion offers its shape is another version's, and is timed again.
pub fn digest(plans: &[Plan]) -> String {
    let text = serde_json::to_vec(plans).expect("plans serialise");
    let hash = Sha256::digest(&text);
    hash[..8].iter().map(|b| format!("{b:02x}")).collect()
}

/// The plans a cache file holds for `machine` with `threads` threads, and what to warn of.
pub fn load(path: &Path, machine: &Machine, threads: usize) -> (HashMap<Key, Plan>, Vec<String>) {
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
    let (mut others, mut misfits, mut stale) = (Vec::new(), 0, 0);
    for e in file.entries {
        if e.cpu != machine.cpu || e.threads != threads {
            let other = format!("{} with {} threads", e.cpu, e.threads);
            if !others.contains(&other) {
                others.push(other);
            }
        } else if !e.plan.fits(e.pass, &e.shape) {
            misfits += 1;
        } else if e.candidates != digest(&candidates(e.pass, &e.shape, machine, threads, e.streams))
        {
            stale += 1;
        } else {
            plans.insert(e.key(), e.plan);
        }
    }
    if plans.is_empty() && !others.is_empty() {
        warnings.push(format!(
            "the plan cache {} was tuned on {}, not on {} with {threads} threads; \
             using the default plans until they are tuned here",
            path.display(),
            others.join(", "),
            machine.cpu
        ));
    }
    if misfits > 0 {
        warnings.push(format!(
            "the plan cache {} holds {misfits} plan(s) that do not fit their shape; \
             those shapes use the default plans",
            path.display()
        ));
    }
    if stale > 0 {
        warnings.push(format!(
            "the plan cache {} holds {stale} plan(s) chosen among other candidates than this \
             rcfusion offers; those shapes use the default plans until they are tuned again",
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

/// The cache file this user's runs share, where there is a folder for it:
/// `$RCFUSION_CACHE_DIR`, else `$XDG_CACHE_HOME/rcfusion`, else `~/.cache/rcfusion`.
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
