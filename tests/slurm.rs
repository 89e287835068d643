//! `scripts/slurm/train_splits.sbatch` run by a real Slurm (`common::slurm`): an array of two
//! splits and its eval give the local `train` + `eval`'s result; a task killed mid-epoch
//! (`scancel --signal=KILL`) and resubmitted resumes to the same result, while an eval that
//! cannot be queued leaves the tasks training; a split submitted twice at once is trained once,
//! the second task refused by the split's lock. The array job `sweep --slurm` writes runs
//! there too, its report queued as the eval is.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::slurm::Cluster;
use common::{ok, rcfusion};

const LIMIT: Duration = Duration::from_secs(600);

fn template() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/slurm/train_splits.sbatch")
}

/// A small synthetic set in `dir`, preprocessed, and a config over it training into `output`;
/// step checkpoints after every step give a kill a point inside an epoch.
fn prepare(dir: &Path) {
    common::synth(&dir.join("raw"), 2, 4, 6);
    for output in ["local", "array", "killed", "twice"] {
        std::fs::write(
            dir.join(format!("{output}.toml")),
            format!(
                "seed = 3\n[model]\nimage_size = 32\nprojection_dim = 8\nmemory = 4\nfrom_scratch = true\n\
                 [data]\nroot = \"raw\"\nprocessed = \"processed\"\n\
                 [train]\nstages = [\"rgb\", \"depth\"]\nepochs = 2\nbatch_size = 4\n\
                 checkpoint_every_steps = 1\noutput = \"{output}\"\n{}",
                common::in_tuned_regime("")
            ),
        )
        .unwrap();
    }
    ok(rcfusion(&[
        "preprocess",
        "--config",
        dir.join("local.toml").to_str().unwrap(),
    ]));
}

/// What an `eval.json` says of the trials (the checkpoints' paths aside).
fn results(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut report: serde_json::Value = serde_json::from_str(&text).unwrap();
    report.as_object_mut().unwrap().remove("checkpoints");
    report
}

/// The output files Slurm wrote for job `name` in `dir`, concatenated.
fn outputs(dir: &Path, name: &str) -> String {
    let mut text = String::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        if file.starts_with(&format!("slurm-{name}-")) {
            text += &format!("--- {file}\n{}", std::fs::read_to_string(&path).unwrap());
        }
    }
    text
}

/// The scontrol lines of job `id`'s tasks (or of the one job).
fn job(cluster: &Cluster, id: u64) -> Vec<String> {
    cluster
        .jobs()
        .into_iter()
        .filter(|j| {
            Cluster::field(j, "JobId") == id.to_string()
                || Cluster::field(j, "ArrayJobId") == id.to_string()
        })
        .collect()
}

/// The job that task `task` of array job `array` (named `name`, in `dir`) says it queued as
/// `queued`.
fn queued_after(
    cluster: &Cluster,
    dir: &Path,
    (name, array, task): (&str, u64, u32),
    queued: &str,
) -> String {
    let output = dir.join(format!("slurm-{name}-{array}_{task}.out"));
    let text = std::fs::read_to_string(&output).unwrap();
    let id = text
        .lines()
        .find_map(|l| l.strip_prefix(&format!("queued {queued} (job ")))
        .and_then(|l| l.split(')').next())
        .unwrap_or_else(|| panic!("{} says no {queued} was queued:\n{text}", output.display()));
    cluster
        .jobs()
        .into_iter()
        .find(|j| Cluster::field(j, "JobId") == id)
        .unwrap_or_else(|| panic!("no job {id}: {:#?}", cluster.jobs()))
}

/// The eval job that task 1 of train array `array` queued.
fn eval_after(cluster: &Cluster, dir: &Path, array: u64) -> String {
    queued_after(cluster, dir, ("rcfusion-train", array, 1), "rcfusion-eval")
}

/// A stage's `state.json`, where there is one.
fn read(state: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(state).ok()?).ok()
}

fn finished(state: &Path) -> bool {
    read(state).is_some_and(|v| v["finished"] == true)
}

#[test]
fn the_train_template_runs_on_a_real_slurm_resumes_and_refuses_a_second_holder() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    prepare(d);
    let binary = env!("CARGO_BIN_EXE_rcfusion");
    let config = |name: &str| d.join(format!("{name}.toml")).display().to_string();
    let env = |name: &str| {
        vec![
            ("CONFIG", config(name)),
            ("RCFUSION", binary.to_string()),
            ("RCFUSION_TUNE", "off".to_string()),
        ]
    };
    let submit = |args: &[&str], env: &[(&str, String)]| {
        let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
        cluster.sbatch(d, args, &env, &template())
    };
    // Resources of a small node, given on the command line as a cluster user would; the
    // template's own (16 CPUs, 24 GB) would not fit it.
    let resources = ["--cpus-per-task=1", "--mem=1500M", "--time=20"];

    // The local run every cluster run must reproduce.
    let local = config("local");
    ok(rcfusion(&["train", "--config", &local, "--splits", "1-2"]));
    ok(rcfusion(&["eval", "--config", &local, "--splits", "1-2"]));
    let expected = results(&d.join("local/eval.json"));

    // 1. Two tasks, then the eval, which asks for what the array was given.
    let array = submit(&[&["--array=1-2"], &resources[..]].concat(), &env("array"));
    cluster.wait_until_empty(LIMIT);
    for task in job(&cluster, array) {
        assert_eq!(Cluster::field(&task, "JobState"), "COMPLETED", "{task}");
    }
    let eval = eval_after(&cluster, d, array);
    assert_eq!(Cluster::field(&eval, "JobState"), "COMPLETED", "{eval}");
    assert_eq!(Cluster::field(&eval, "NumCPUs"), "1", "{eval}");
    assert_eq!(Cluster::field(&eval, "MinMemoryNode"), "1500M", "{eval}");
    assert_eq!(Cluster::field(&eval, "TimeLimit"), "00:20:00", "{eval}");
    assert_eq!(Cluster::field(&eval, "Partition"), "test", "{eval}");
    assert_eq!(results(&d.join("array/eval.json")), expected);

    // The sweep's array job: a point a task, then the report, queued by the same function.
    let sweep = [
        "sweep",
        "--config",
        &config("array"),
        "--grid",
        "model.memory=4,6",
    ];
    ok(rcfusion(&[&sweep[..], &["--slurm"]].concat()));
    let script = d.join("array/sweep/sweep.sbatch");
    let points = cluster.sbatch(d, &resources, &[("RCFUSION_TUNE", "off")], &script);
    cluster.wait_until_empty(LIMIT);
    let report = queued_after(
        &cluster,
        d,
        ("rcfusion-sweep", points, 1),
        "rcfusion-sweep-report",
    );
    assert_eq!(Cluster::field(&report, "JobState"), "COMPLETED", "{report}");
    assert_eq!(
        Cluster::field(&report, "MinMemoryNode"),
        "1500M",
        "{report}"
    );
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("array/sweep/sweep.json")).unwrap())
            .unwrap();
    assert_eq!(written["points"].as_array().unwrap().len(), 2, "{written}");

    // 2. An eval that cannot be queued (more memory than the node has) is reported and the
    // tasks train on; task 1, killed inside an epoch, is resubmitted and resumes, and queues the
    // eval of both splits.
    let mut refused = env("killed");
    refused.push(("EVAL_MEM", "900G".to_string()));
    let killed = submit(&[&["--array=1-2"], &resources[..]].concat(), &refused);
    let state = d.join("killed/split_1/rgb/state.json");
    let start = Instant::now();
    while !read(&state).is_some_and(|v| v["within"].is_object()) {
        assert!(
            !finished(&state) && start.elapsed() < LIMIT,
            "task 1 never reached a step checkpoint inside an epoch:\n{}",
            outputs(d, "rcfusion-train")
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    ok(cluster
        .command("scancel")
        .args(["--signal=KILL", &format!("{killed}_1")])
        .output()
        .unwrap());
    cluster.wait_until_empty(LIMIT);
    assert!(!finished(&state), "task 1 finished before it was killed");
    let tasks = job(&cluster, killed);
    let state_of = |task: &str| {
        tasks
            .iter()
            .find(|t| Cluster::field(t, "ArrayTaskId") == task)
            .map(|t| Cluster::field(t, "JobState").to_string())
    };
    assert_ne!(state_of("1").as_deref(), Some("COMPLETED"), "{tasks:#?}");
    assert_eq!(state_of("2").as_deref(), Some("COMPLETED"), "{tasks:#?}");
    let log = outputs(d, "rcfusion-train");
    assert!(
        log.contains("could not queue rcfusion-eval") && log.contains("queue it by hand"),
        "{log}"
    );
    assert!(!d.join("killed/eval.json").exists());
    let mut again = env("killed");
    again.push(("SPLITS", "1-2".to_string()));
    let resumed = submit(&[&["--array=1"], &resources[..]].concat(), &again);
    cluster.wait_until_empty(LIMIT);
    let eval = eval_after(&cluster, d, resumed);
    assert_eq!(Cluster::field(&eval, "JobState"), "COMPLETED", "{eval}");
    assert_eq!(results(&d.join("killed/eval.json")), expected);

    // 3. The same split submitted twice at once: one task trains it, the other is refused by
    // its lock with a message naming the holder; the one that trained gives the local result.
    let twice: Vec<u64> = (0..2)
        .map(|_| submit(&[&["--array=1"], &resources[..]].concat(), &env("twice")))
        .collect();
    cluster.wait_until_empty(LIMIT);
    let states: Vec<String> = twice
        .iter()
        .map(|&id| Cluster::field(&job(&cluster, id)[0], "JobState").to_string())
        .collect();
    let log = outputs(d, "rcfusion-train");
    assert_eq!(
        states.iter().filter(|s| *s == "COMPLETED").count(),
        1,
        "{states:?}\n{log}"
    );
    assert!(
        log.contains("split 1 is being trained by process") && log.contains("train.lock"),
        "{log}"
    );
    assert!(!d.join("twice/split_1/train.lock").exists());
    assert_eq!(
        results(&d.join("twice/eval.json"))["splits"][0],
        expected["splits"][0]
    );
}
