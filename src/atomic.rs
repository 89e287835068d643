//! Writing files so that nothing is ever half-written or lost: write under a temporary name in
//! the same folder, sync it, rename it into place, then sync the folder. A kill leaves the old
//! file or the new one; the syncs make that true after a power cut too, where ext4 and xfs may
//! otherwise commit the rename before the data and leave an empty or partial file.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// The temporary name `path` is written under before it is renamed into place.
pub fn temporary_name(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(format!(".{}.tmp", std::process::id()));
    PathBuf::from(name)
}

/// Writes `path` by handing its temporary name to `write`, then syncing and renaming.
pub fn write_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temporary_name(path);
    if let Err(e) = write(&tmp).and_then(|()| sync_file(&tmp)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} into place", path.display()))?;
    sync_folder_of(path)
}

/// Flushes a written file's data to the disk.
fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("cannot sync {} to disk", path.display()))
}

/// Flushes the folder holding `path`, so that a rename into it survives a power cut. (Only
/// Unix opens a folder as a file; elsewhere the rename's durability is the system's.)
fn sync_folder_of(path: &Path) -> Result<()> {
    if cfg!(unix) {
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("cannot sync folder {} to disk", dir.display()))?;
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    write_with(path, |tmp| {
        std::fs::write(tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))
    })
}

/// The id of the process that was writing `path`, when it is a temporary name: ours
/// (`X.<pid>.tmp`) or the one burn's recorder writes through (`X.<pid>-<n>.tmp`).
fn writer_of(path: &Path) -> Option<u32> {
    let name = path.file_name()?.to_str()?.strip_suffix(".tmp")?;
    let (_, tag) = name.rsplit_once('.')?;
    let pid = tag.split_once('-').map_or(tag, |(pid, n)| {
        if n.bytes().all(|b| b.is_ascii_digit()) {
            pid
        } else {
            ""
        }
    });
    pid.parse().ok()
}

/// Whether process `pid` is running (on systems without `/proc`, only this process is known
/// to be).
fn running(pid: u32) -> bool {
    pid == std::process::id() || Path::new("/proc").join(pid.to_string()).exists()
}

/// Removes, under `dir`, the temporary files of writers that were killed before renaming
/// them into place; returns how many. A missing `dir` has none.
pub fn remove_leftovers(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for entry in entries {
            let path = entry
                .with_context(|| format!("cannot list {}", d.display()))?
                .path();
            if path.is_dir() {
                pending.push(path);
            } else if writer_of(&path).is_some_and(|pid| !running(pid)) {
                std::fs::remove_file(&path)
                    .with_context(|| format!("cannot remove the leftover {}", path.display()))?;
                removed += 1;
            }
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leftovers_of_dead_writers_go_and_live_ones_stay() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("images");
        std::fs::create_dir(&sub).unwrap();
        // No process has pid u32::MAX - 1 (Linux caps pids far lower).
        let dead = sub.join(format!("a.png.{}.tmp", u32::MAX - 1));
        let dead_burn = sub.join(format!("d.bpk.{0}.tmp.{0}-3.tmp", u32::MAX - 1));
        let ours = temporary_name(&sub.join("b.png"));
        let kept = sub.join("c.tmp");
        for f in [&dead, &dead_burn, &ours, &kept] {
            std::fs::write(f, b"x").unwrap();
        }
        assert_eq!(remove_leftovers(dir.path()).unwrap(), 2);
        assert!(!dead.exists() && !dead_burn.exists() && ours.exists() && kept.exists());
        assert_eq!(remove_leftovers(&dir.path().join("absent")).unwrap(), 0);
    }
}
