//! What the tool writes survives a power cut, not only a kill: traced by strace (Debian's
//! package; `.ci/run` installs it), every file renamed into place — the processed set,
//! checkpoints (step ones too), optimizer state, state and metrics, `run.json`, the plan cache,
//! `eval`'s table and figures, an export — was fsynced under its temporary name before the
//! rename, and its folder after.

use crate::common;

use std::path::{Path, PathBuf};

/// The tracer, or `None` (a failure in CI) where it is not installed.
fn strace() -> Option<PathBuf> {
    let path = PathBuf::from("/usr/bin/strace");
    if path.is_file() {
        return Some(path);
    }
    common::missing_input("no strace at /usr/bin/strace (run .ci/run to install it)");
    None
}

/// One traced call: its name and arguments as strace writes them.
struct Call {
    name: String,
    args: String,
}

/// The fsync and rename calls of `trace` (strace's `-f -y` output), in order. A call another
/// thread interrupted is written in two parts; its first part has the arguments.
fn calls(trace: &str) -> Vec<Call> {
    trace
        .lines()
        .filter_map(|line| {
            let (_, call) = line.split_once(' ')?;
            let call = call.trim_start();
            if call.starts_with("<...") || call.starts_with("+++") || call.starts_with("---") {
                return None;
            }
            let (name, rest) = call.split_once('(')?;
            // strace pads the result: `fsync(4</x>)      = 0`.
            let ok = rest.contains("<unfinished ...>")
                || rest
                    .rsplit_once(')')
                    .is_some_and(|(_, r)| r.trim() == "= 0");
            ok.then(|| Call {
                name: name.to_string(),
                args: rest.to_string(),
            })
        })
        .collect()
}

/// The path an fsync was given (strace's `-y` writes it after the descriptor).
fn synced_path(args: &str) -> Option<&str> {
    let (_, rest) = args.split_once('<')?;
    rest.split_once(">)")
        .or_else(|| rest.split_once('>'))
        .map(|(p, _)| p)
}

/// The two paths of a `rename("from", "to")`.
fn renamed_paths(args: &str) -> Option<(String, String)> {
    let quoted: Vec<&str> = args.split('"').collect();
    (quoted.len() >= 4).then(|| (quoted[1].to_string(), quoted[3].to_string()))
}

/// Runs `args` in `dir` under strace; checks every rename into a final name there, and returns
/// the names checked.
fn traced(dir: &Path, strace: &Path, cache: &Path, args: &[&str]) -> Vec<String> {
    let trace = dir.join("trace.txt");
    let out = std::process::Command::new(strace)
        .args(["-f", "-y", "-qq", "-o"])
        .arg(&trace)
        .args(["-e", "trace=fsync,fdatasync,rename,renameat,renameat2"])
        .arg(env!("CARGO_BIN_EXE_rcfusion"))
        .args(args)
        .current_dir(dir)
        .env("RCFUSION_TUNE", "on")
        .env("RCFUSION_TUNE_BUDGET_S", "1")
        .env("RCFUSION_CACHE_DIR", cache)
        .output()
        .unwrap();
    common::ok(out);
    let calls = calls(&std::fs::read_to_string(&trace).unwrap());
    let mut checked = Vec::new();
    for (i, call) in calls.iter().enumerate() {
        if !call.name.starts_with("rename") {
            continue;
        }
        let Some((from, to)) = renamed_paths(&call.args) else {
            panic!("unreadable rename: {}", call.args)
        };
        if to.ends_with(".tmp") {
            continue; // a writer's own temporary steps (burn's recorder)
        }
        let (from, to) = (dir.join(from), dir.join(&to));
        let synced = |j: &usize| -> Option<PathBuf> {
            let c = &calls[*j];
            c.name
                .contains("sync")
                .then(|| synced_path(&c.args).map(PathBuf::from))?
        };
        assert!(
            (0..i).any(|j| synced(&j).as_deref() == Some(from.as_path())),
            "{} was renamed to {} without being synced first",
            from.display(),
            to.display()
        );
        let folder = to.parent().unwrap();
        assert!(
            (i + 1..calls.len()).any(|j| synced(&j).as_deref() == Some(folder)),
            "{} was not synced after {} was renamed into it",
            folder.display(),
            to.display()
        );
        checked.push(to.file_name().unwrap().to_string_lossy().into_owned());
    }
    checked
}

#[test]
fn every_file_is_synced_before_it_is_renamed_into_place_and_its_folder_after() {
    let Some(strace) = strace() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().canonicalize().unwrap();
    let cache = dir.join("cache");
    common::synth(&dir.join("raw"), 2, 3, 4);
    std::fs::write(
        dir.join("c.toml"),
        "seed = 3\n[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
         [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
         [train]\nstages = [\"rgb\"]\nepochs = 1\nbatch_size = 2\nmulti_start = 1\nvalidation = \"instances\"\noutput = \"runs\"\n\
         checkpoint_every_steps = 2\n",
    )
    .unwrap();
    let mut checked = Vec::new();
    for args in [
        &["preprocess", "--config", "c.toml"][..],
        &["train", "--config", "c.toml"],
        &["eval", "--config", "c.toml"],
        &[
            "export",
            "--checkpoint",
            "runs/split_1/rgb/best.bpk",
            "--format",
            "onnx",
            "--out",
            "model.onnx",
        ],
    ] {
        checked.extend(traced(&dir, &strace, &cache, args));
    }
    for name in [
        "manifest.json",
        "settings.json",
        "best.bpk",
        "epoch_1.bpk",
        "epoch_1.optim.bpk",
        "epoch_1_step_2.bpk",
        "state.json",
        "metrics.jsonl",
        "run.json",
        "conv-plans.json",
        "eval.json",
        "model.onnx",
    ] {
        assert!(
            checked.iter().any(|c| c == name),
            "{name} was never written: {checked:?}"
        );
    }
    assert!(
        checked.iter().any(|c| c.ends_with("_normals.png")),
        "{checked:?}"
    );
}
