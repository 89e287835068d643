//! Embeds the commit the tool is built from (`RCFUSION_COMMIT`), for the run records and
//! checkpoints to name: the environment's `RCFUSION_COMMIT` where set (a build from a source
//! archive), else git's HEAD, else "unknown".

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    let text = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (out.status.success() && !text.is_empty()).then_some(text)
}

/// HEAD's commit; the files that move when HEAD does are watched, so a new commit rebuilds.
fn head_commit() -> Option<String> {
    let git_dir = git(&["rev-parse", "--absolute-git-dir"])?;
    let mut watched = vec!["HEAD".to_string(), "packed-refs".to_string()];
    watched.extend(git(&["symbolic-ref", "-q", "HEAD"]));
    for file in watched {
        let path = Path::new(&git_dir).join(file);
        // A missing file would make cargo rerun this script on every build.
        if path.is_file() {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    git(&["rev-parse", "HEAD"])
}

fn main() {
    println!("cargo:rerun-if-env-changed=RCFUSION_COMMIT");
    let commit = std::env::var("RCFUSION_COMMIT")
        .ok()
        .filter(|c| !c.trim().is_empty())
        .or_else(head_commit)
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=RCFUSION_COMMIT={commit}");
}
