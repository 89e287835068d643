//! The run folder (`[train] output`): where `train` writes each split's stages and `eval`,
//! `predict` and the demo read them. One place names every file in it.
//!
//! ```text
//! <output>/run.json           every `train` invocation: how it was made and how it ended
//! <output>/split_<N>/<stage>/{best.bpk, epoch_<E>.bpk, epoch_<E>.optim.bpk, state.json,
//!                             metrics.jsonl, metrics.csv,
//!                             epoch_<E>_step_<S>.bpk, epoch_<E>_step_<S>.optim.bpk}
//! <output>/split_<N>/report/  per-split figures
//! <output>/report/            figures over the evaluated splits
//! <output>/eval.{json,md}     the table
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use crate::atomic;
use crate::data::processed::Validation;
use crate::model::Modality;

/// One training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Rgb,
    Depth,
    Fusion,
}

impl Stage {
    pub const ALL: [Stage; 3] = [Stage::Rgb, Stage::Depth, Stage::Fusion];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Rgb => "rgb",
            Stage::Depth => "depth",
            Stage::Fusion => "fusion",
        }
    }

    /// The inputs the stage's network reads.
    pub fn modality(self) -> Modality {
        match self {
            Stage::Rgb => Modality::Rgb,
            Stage::Depth => Modality::Depth,
            Stage::Fusion => Modality::Rgbd,
        }
    }
}

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(output: &Path) -> Self {
        Self {
            root: output.to_path_buf(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn split_dir(&self, split: u32) -> PathBuf {
        self.root.join(format!("split_{split}"))
    }

    /// Where a stage of a split keeps its checkpoints, state and metrics.
    pub fn stage_dir(&self, split: u32, stage: Stage) -> PathBuf {
        self.split_dir(split).join(stage.name())
    }

    /// The checkpoint selected on validation.
    pub fn best_checkpoint(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("best.bpk")
    }

    /// Where the stage stands (`state.json`).
    pub fn state(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("state.json")
    }

    /// The stage's per-epoch figures (`metrics.jsonl`).
    pub fn metrics(&self, split: u32, stage: Stage) -> PathBuf {
        self.stage_dir(split, stage).join("metrics.jsonl")
    }

    /// The record of every `train` invocation on this folder (`run.json`).
    pub fn run_record(&self) -> PathBuf {
        self.root.join("run.json")
    }

    /// A split's figures.
    pub fn split_report_dir(&self, split: u32) -> PathBuf {
        self.split_dir(split).join("report")
    }

    /// The figures over all evaluated splits.
    pub fn report_dir(&self) -> PathBuf {
        self.root.join("report")
    }

    /// The splits with at least one trained stage (a `best.bpk`), in ascending order; none
    /// where the folder does not exist.
    pub fn trained_splits(&self) -> Result<Vec<u32>> {
        let entries = match std::fs::read_dir(&self.root) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => {
                return Err(e).with_context(|| format!("cannot read {}", self.root.display()));
            }
        };
        let mut splits = Vec::new();
        for entry in entries {
            let entry = entry.with_context(|| format!("cannot read {}", self.root.display()))?;
            let name = entry.file_name();
            let Some(split) = name
                .to_str()
                .and_then(|n| n.strip_prefix("split_"))
                .and_then(|n| n.parse::<u32>().ok())
            else {
                continue;
            };
            if Stage::ALL
                .iter()
                .any(|&stage| self.best_checkpoint(split, stage).is_file())
            {
                splits.push(split);
            }
        }
        splits.sort_unstable();
        Ok(splits)
    }
}

/// One epoch's figures, as written to `metrics.jsonl` and `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub learning_rate: f64,
    pub train_loss: f64,
    pub train_accuracy: f64,
    /// None with `validation = "none"`.
    pub validation_accuracy: Option<f64>,
    pub pairs_per_s: f64,
    /// The mean cross-entropy on the validation subset; none with `validation = "none"` (and
    /// in records written before it was measured).
    #[serde(default)]
    pub validation_loss: Option<f64>,
}

/// `metrics.jsonl` and `metrics.csv` in a stage folder from the epochs so far.
pub fn write_metrics(stage_dir: &Path, history: &[EpochMetrics]) -> Result<()> {
    let mut jsonl = String::new();
    let mut csv = String::from(
        "epoch,learning_rate,train_loss,train_accuracy,validation_accuracy,pairs_per_s,validation_loss\n",
    );
    let optional = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    for m in history {
        jsonl.push_str(&serde_json::to_string(m)?);
        jsonl.push('\n');
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            m.epoch,
            m.learning_rate,
            m.train_loss,
            m.train_accuracy,
            optional(m.validation_accuracy),
            m.pairs_per_s,
            optional(m.validation_loss)
        ));
    }
    atomic::write(&stage_dir.join("metrics.jsonl"), jsonl.as_bytes())?;
    atomic::write(&stage_dir.join("metrics.csv"), csv.as_bytes())
}

/// A stage's `metrics.jsonl`, or `None` when it has none.
pub fn read_metrics(path: &Path) -> Result<Option<Vec<EpochMetrics>>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not an epoch record", path.display(), n + 1))
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

/// How a stage's validation subset was chosen, as its `state.json` records it (`instances`
/// for a state written before the setting existed); none when the stage has no state.
pub fn recorded_validation(state: &Path) -> Result<Option<Validation>> {
    #[derive(Deserialize)]
    struct Recorded {
        #[serde(default)]
        validation: Validation,
    }
    if !state.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(state)
        .with_context(|| format!("cannot read {}", state.display()))?;
    let recorded: Recorded = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a training state", state.display()))?;
    Ok(Some(recorded.validation))
}

/// Who holds a split's lock: written into `split_<N>/train.lock`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Holder {
    pid: u32,
    host: String,
}

/// The machine's name, as locks and TensorBoard's file names record it.
pub(crate) fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

/// Whether process `pid` of this machine is still running (where that can be told; otherwise
/// it is taken to be).
fn alive(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.is_dir() || proc.join(pid.to_string()).exists()
}

/// A split held for training by this process: a second `train` of the same split, here or on
/// another machine sharing the folder, is refused while it lives. Removed on drop; one left
/// by a process that died on this machine is taken over.
#[derive(Debug)]
pub struct SplitLock {
    path: PathBuf,
}

impl RunDir {
    /// Takes split `split`'s lock, or says who holds it.
    pub fn lock_split(&self, split: u32) -> Result<SplitLock> {
        let dir = self.split_dir(split);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join("train.lock");
        let me = Holder {
            pid: std::process::id(),
            host: host_name(),
        };
        let text = serde_json::to_string(&me)?;
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut file) => {
                    use std::io::Write;
                    file.write_all(text.as_bytes())
                        .and_then(|()| file.sync_all())
                        .with_context(|| format!("cannot write {}", path.display()))?;
                    return Ok(SplitLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => {
                    return Err(e).with_context(|| format!("cannot create {}", path.display()));
                }
            }
            let held = std::fs::read_to_string(&path).unwrap_or_default();
            let holder: Option<Holder> = serde_json::from_str(&held).ok();
            match holder {
                Some(h) if h.host == me.host && !alive(h.pid) => {
                    eprintln!(
                        "split {split}: taking over {} from process {} on {}, which is no longer running",
                        path.display(),
                        h.pid,
                        h.host
                    );
                    std::fs::remove_file(&path)
                        .with_context(|| format!("cannot remove the stale {}", path.display()))?;
                }
                Some(h) => bail!(
                    "split {split} is being trained by process {} on {} ({} holds it); wait for it, or, if that process is gone (its node died, say), pass --break-lock",
                    h.pid,
                    h.host,
                    path.display()
                ),
                None => bail!(
                    "{} is not a lock this tool wrote; if no `rcfusion train` of split {split} is running, pass --break-lock",
                    path.display()
                ),
            }
        }
        bail!(
            "cannot take {}: another process took it at the same time",
            path.display()
        )
    }
}

impl RunDir {
    /// Removes split `split`'s lock, left by a holder that cannot be checked from here (a
    /// process on another host sharing the folder), saying whose it was. A holder on this host
    /// that is still running keeps it: its training would be corrupted.
    pub fn break_lock(&self, split: u32) -> Result<()> {
        let path = self.split_dir(split).join("train.lock");
        let held = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let holder = match serde_json::from_str::<Holder>(&held) {
            Ok(h) if h.host == host_name() && alive(h.pid) => bail!(
                "split {split}: not breaking {}: process {} on this host holds it and is still running; stop it first",
                path.display(),
                h.pid
            ),
            Ok(h) => format!("process {} on {}", h.pid, h.host),
            Err(_) => "no holder this tool wrote".to_string(),
        };
        eprintln!(
            "split {split}: --break-lock: removing {}, held by {holder}",
            path.display()
        );
        std::fs::remove_file(&path).with_context(|| format!("cannot remove {}", path.display()))
    }
}

impl Drop for SplitLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// One `train` invocation, as `run.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Invocation {
    pub version: String,
    /// The commit the tool was built from ("unknown" outside a checkout).
    pub commit: String,
    /// The command line, as typed.
    pub command: Vec<String>,
    pub splits: Vec<u32>,
    /// The configuration as it was resolved (paths against the config's folder), as TOML.
    pub config: String,
    /// The start of the SHA-256 of `config`, as the checkpoints of the run carry it.
    pub config_digest: String,
    pub backend: String,
    pub devices: Vec<String>,
    /// The CPU (model name and caches) and the threads the run computes on.
    pub cpu: String,
    pub threads: usize,
    pub host: String,
    pub pid: u32,
    /// UTC, RFC 3339.
    pub started: String,
    pub ended: Option<String>,
    /// `running`, then `finished`, `interrupted` (Ctrl-C, or a process found dead) or
    /// `failed: <why>`.
    pub status: String,
}

/// The time now, as `run.json` writes it.
fn now() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

impl Invocation {
    /// An invocation starting now in this process; `config` is the resolved TOML text.
    pub fn starting(
        command: Vec<String>,
        splits: Vec<u32>,
        config: String,
        config_digest: String,
        backend: String,
        devices: Vec<String>,
    ) -> Self {
        Self {
            version: crate::VERSION.into(),
            commit: crate::COMMIT.into(),
            command,
            splits,
            config,
            config_digest,
            backend,
            devices,
            cpu: crate::kernels::machine::Machine::current().cpu.clone(),
            threads: rayon::current_num_threads(),
            host: host_name(),
            pid: std::process::id(),
            started: now(),
            ended: None,
            status: "running".into(),
        }
    }
}

/// Reads `run.json` (empty where there is none).
pub fn read_invocations(path: &Path) -> Result<Vec<Invocation>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "{} is not a run record (a JSON list of invocations)",
            path.display()
        )
    })
}

/// Where [`RunDir::record`] put an invocation, to settle it when it ends.
#[derive(Debug)]
pub struct Recorded {
    path: PathBuf,
    index: usize,
}

impl RunDir {
    /// Changes `run.json` under its lock (several `train`s of other splits may share the
    /// folder), writing it atomically.
    fn edit_record<T>(&self, edit: impl FnOnce(&mut Vec<Invocation>) -> T) -> Result<T> {
        std::fs::create_dir_all(&self.root)
            .with_context(|| format!("cannot create {}", self.root.display()))?;
        let path = self.run_record();
        let lock_path = self.root.join("run.json.lock");
        let lock = std::fs::File::create(&lock_path)
            .with_context(|| format!("cannot create {}", lock_path.display()))?;
        lock.lock()
            .with_context(|| format!("cannot lock {}", lock_path.display()))?;
        let mut entries = read_invocations(&path)?;
        let out = edit(&mut entries);
        atomic::write(&path, serde_json::to_string_pretty(&entries)?.as_bytes())?;
        Ok(out)
    }

    /// Appends an invocation to `run.json`. Earlier ones still `running` whose process on
    /// this machine is gone (killed, or the machine went down) become `interrupted`, and what
    /// killed writers left under temporary names in the run folder goes.
    pub fn record(&self, invocation: Invocation) -> Result<Recorded> {
        atomic::remove_leftovers(&self.root)?;
        let index = self.edit_record(|entries| {
            for e in entries.iter_mut() {
                if e.status == "running" && e.host == invocation.host && !alive(e.pid) {
                    e.status = "interrupted".into();
                }
            }
            entries.push(invocation);
            entries.len() - 1
        })?;
        Ok(Recorded {
            path: self.run_record(),
            index,
        })
    }

    /// Records how an invocation ended: its status and the time.
    pub fn settle(&self, recorded: &Recorded, status: String) -> Result<()> {
        self.edit_record(|entries| {
            if let Some(e) = entries.get_mut(recorded.index) {
                e.ended = Some(now());
                e.status = status;
            }
        })
        .with_context(|| {
            format!(
                "cannot record the end of the run in {}",
                recorded.path.display()
            )
        })
    }

    /// The configuration (TOML) of the latest invocation that trained `split`, if any.
    pub fn recorded_config(&self, split: u32) -> Result<Option<String>> {
        let entries = read_invocations(&self.run_record())?;
        Ok(entries
            .into_iter()
            .rev()
            .find(|e| e.splits.contains(&split))
            .map(|e| e.config))
    }
}

/// Parses `1-10`, `3` or `1,4,7`.
pub fn parse_splits(text: &str) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for part in text.split(',') {
        let part = part.trim();
        let bad = || anyhow::anyhow!("cannot read split list {text:?} (expected 1-10, 3 or 1,4,7)");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u32, u32) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if a == 0 || b < a {
                    return Err(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().ok().filter(|&n| n > 0).ok_or_else(bad)?),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_lists_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_splits("1-3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_splits("2, 5").unwrap(), vec![2, 5]);
        for bad in ["0", "3-1", "a", "1-", ""] {
            assert!(parse_splits(bad).is_err(), "{bad}");
        }
    }
}
