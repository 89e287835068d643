//! A real one-node Slurm cluster (Debian's `slurm-wlm` and `munge`, which `.ci/run` installs)
//! in a temporary folder: munged on a socket and key of its own, slurmctld and slurmd on
//! loopback ports of their own, a `slurm.conf` sized from this machine's cores and memory.
//! Every daemon is stopped when the cluster is dropped.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

pub struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
    socket: PathBuf,
}

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port()
}

/// The program's output, which must have succeeded (both streams shown where it did not).
fn run(command: &mut Command) -> String {
    let out = command
        .output()
        .unwrap_or_else(|e| panic!("cannot run {command:?}: {e}"));
    assert!(
        out.status.success(),
        "{command:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The machine's memory in MiB.
fn memory_mib() -> u64 {
    let info = std::fs::read_to_string("/proc/meminfo").expect("/proc/meminfo");
    let kib: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|l| l.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("MemTotal in /proc/meminfo");
    kib / 1024
}

impl Cluster {
    /// Starts the cluster and waits for its node to be idle; none where Slurm or munge is not
    /// installed or this is not root, a named skip outside CI and a failure under `CI=true`.
    /// A cluster that is installed but does not come up fails the test, with its logs.
    pub fn start() -> Option<Cluster> {
        let installed = ["munged", "slurmctld", "slurmd", "sbatch"].iter().all(|p| {
            Command::new("sh")
                .args(["-c", &format!("command -v {p}")])
                .output()
                .is_ok_and(|o| o.status.success())
        });
        if !installed {
            super::missing_input("Slurm (Debian's slurm-wlm and munge) is not installed");
            return None;
        }
        if run(Command::new("id").arg("-u")).trim() != "0" {
            super::missing_input("a Slurm cluster is started as root, and this is not root");
            return None;
        }
        let dir = tempfile::Builder::new()
            .prefix("rcfusion-slurm")
            .tempdir()
            .unwrap();
        let root = dir.path();
        let munge = root.join("munge");
        let key_dir = munge.join("key");
        for d in ["state", "spool", "log"] {
            std::fs::create_dir_all(root.join(d)).unwrap();
        }
        std::fs::create_dir_all(&key_dir).unwrap();
        // munged checks that its key is the munge user's alone and its socket folder open.
        let key: Vec<u8> = (0..1024).map(|_| rand::random::<u8>()).collect();
        std::fs::write(key_dir.join("munge.key"), key).unwrap();
        run(Command::new("chown")
            .args(["-R", "munge:munge"])
            .arg(&munge));
        run(Command::new("chmod").arg("755").arg(root).arg(&munge));
        run(Command::new("chmod").arg("700").arg(&key_dir));
        run(Command::new("chmod")
            .arg("400")
            .arg(key_dir.join("munge.key")));
        let socket = munge.join("munge.socket");
        run(Command::new("runuser")
            .args(["-u", "munge", "--", "munged"])
            .arg(format!(
                "--key-file={}",
                key_dir.join("munge.key").display()
            ))
            .arg(format!("--socket={}", socket.display()))
            .arg(format!("--pid-file={}", munge.join("munged.pid").display()))
            .arg(format!("--log-file={}", munge.join("munged.log").display()))
            .arg(format!(
                "--seed-file={}",
                key_dir.join("munged.seed").display()
            )));

        // slurmd knows itself by the short host name.
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .expect("the host name")
            .trim()
            .split('.')
            .next()
            .unwrap()
            .to_string();
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        // What the daemons and the system keep for themselves is left out of the node's memory.
        let memory = memory_mib().saturating_sub(2048).max(1024);
        let p = |name: &str| root.join(name).display().to_string();
        let conf = root.join("slurm.conf");
        std::fs::write(
            &conf,
            format!(
                "ClusterName=rcfusion-test\n\
                 SlurmctldHost={host}(127.0.0.1)\n\
                 SlurmctldPort={ctld}\n\
                 SlurmdPort={slurmd}\n\
                 CommunicationParameters=NoInAddrAny,NoCtldInAddrAny\n\
                 SlurmUser=root\n\
                 SlurmdUser=root\n\
                 AuthType=auth/munge\n\
                 CredType=cred/munge\n\
                 AuthInfo=socket={socket}\n\
                 StateSaveLocation={state}\n\
                 SlurmdSpoolDir={spool}\n\
                 SlurmctldPidFile={ctld_pid}\n\
                 SlurmdPidFile={slurmd_pid}\n\
                 SlurmctldLogFile={ctld_log}\n\
                 SlurmdLogFile={slurmd_log}\n\
                 ProctrackType=proctrack/linuxproc\n\
                 TaskPlugin=task/none\n\
                 SelectType=select/cons_tres\n\
                 SelectTypeParameters=CR_Core_Memory\n\
                 SchedulerType=sched/backfill\n\
                 MpiDefault=none\n\
                 ReturnToService=2\n\
                 JobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\n\
                 MinJobAge=3600\n\
                 NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory} State=UNKNOWN\n\
                 PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
                ctld = free_port(),
                slurmd = free_port(),
                socket = socket.display(),
                state = p("state"),
                spool = p("spool"),
                ctld_pid = p("slurmctld.pid"),
                slurmd_pid = p("slurmd.pid"),
                ctld_log = p("log/slurmctld.log"),
                slurmd_log = p("log/slurmd.log"),
            ),
        )
        .unwrap();
        let cluster = Cluster { dir, conf, socket };
        run(&mut cluster.command("slurmctld"));
        run(&mut cluster.command("slurmd"));
        let start = Instant::now();
        loop {
            let state = cluster.command("sinfo").args(["-h", "-o", "%T"]).output();
            if state.is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "idle") {
                return Some(cluster);
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the Slurm node did not become idle:\n{}",
                cluster.logs()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// `program` (a Slurm command or daemon) pointed at this cluster.
    pub fn command(&self, program: &str) -> Command {
        let mut command = Command::new(program);
        command.env("SLURM_CONF", &self.conf);
        command
    }

    /// Submits `script` from `dir` with `args` (sbatch's options) and `env`; returns the job id.
    pub fn sbatch(&self, dir: &Path, args: &[&str], env: &[(&str, &str)], script: &Path) -> u64 {
        let mut command = self.command("sbatch");
        command.current_dir(dir).arg("--parsable").args(args);
        for (k, v) in env {
            command.env(k, v);
        }
        let id = run(command.arg(script));
        id.trim()
            .split(';')
            .next()
            .and_then(|id| id.parse().ok())
            .unwrap_or_else(|| panic!("sbatch answered {id:?}"))
    }

    /// Waits until no job is queued or running (every dependency settled).
    pub fn wait_until_empty(&self, limit: Duration) {
        let start = Instant::now();
        loop {
            let queued = run(self.command("squeue").args(["-h", "-o", "%i %T %r"]));
            if queued.trim().is_empty() {
                return;
            }
            assert!(
                start.elapsed() < limit,
                "jobs still queued after {limit:?}:\n{queued}\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// Every job the controller still knows (array tasks one by one), as `scontrol show job
    /// --oneliner` has them: one line a job of `Key=Value` fields.
    pub fn jobs(&self) -> Vec<String> {
        run(self.command("scontrol").args(["show", "job", "--oneliner"]))
            .lines()
            .filter(|l| l.starts_with("JobId="))
            .map(str::to_string)
            .collect()
    }

    /// The `Key=` field of a `scontrol show job` line.
    pub fn field<'a>(job: &'a str, key: &str) -> &'a str {
        job.split_whitespace()
            .find_map(|f| f.strip_prefix(&format!("{key}=")))
            .unwrap_or("")
    }

    /// The daemons' logs, for a failure's message.
    pub fn logs(&self) -> String {
        ["log/slurmctld.log", "log/slurmd.log", "munge/munged.log"]
            .iter()
            .map(|name| {
                let text = std::fs::read_to_string(self.dir.path().join(name)).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(30).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                format!("--- {name}\n{}", tail.join("\n"))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.command("scontrol").arg("shutdown").output();
        let _ = Command::new("runuser")
            .args(["-u", "munge", "--", "munged", "--stop"])
            .arg(format!("--socket={}", self.socket.display()))
            .output();
        // slurmd can outlive `scontrol shutdown` by a moment; its pid file says which it is.
        let start = Instant::now();
        for pid_file in ["slurmd.pid", "slurmctld.pid"] {
            let path = self.dir.path().join(pid_file);
            while path.exists() && start.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(100));
            }
            if let Ok(pid) = std::fs::read_to_string(&path) {
                let _ = Command::new("kill").arg(pid.trim()).output();
            }
        }
    }
}
