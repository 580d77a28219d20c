//! A run directory written atomically: everything goes into a hidden temporary directory
//! next to the destination, renamed into place only when complete. A failed run leaves no
//! half-written directory that looks complete.

use std::path::{Path, PathBuf};

use crate::error::OutputError;

pub struct OutputDir {
    tmp: tempfile::TempDir,
    target: PathBuf,
    overwrite: bool,
    /// The partial directory, held open with an exclusive `flock` while this run writes it:
    /// how another run tells a live partial directory from one a killed run left behind.
    _lock: Option<std::fs::File>,
}

/// Hidden partial run directories are named with this prefix.
const PARTIAL_PREFIX: &str = ".safemargin-partial-";

/// A partial directory this much older than now, and locked by no process, was left by a
/// killed run (a live run locks its directory right after creating it).
const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(60);

impl OutputDir {
    /// Prepare `target`. Fails if it exists (unless `overwrite`) or its parent is not a
    /// writable directory.
    pub fn create(target: &Path, overwrite: bool) -> Result<Self, OutputError> {
        if target.exists() && !overwrite {
            return Err(OutputError::Other { path: target.to_path_buf(), msg: "output directory already exists (choose another --out or pass --overwrite)".into() });
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !parent.exists() {
            std::fs::create_dir_all(&parent).map_err(|e| OutputError::io(&parent, e))?;
        }
        remove_stale_partials(&parent);
        let tmp = tempfile::Builder::new().prefix(PARTIAL_PREFIX).tempdir_in(&parent).map_err(|e| OutputError::io(&parent, e))?;
        let lock = lock_dir(tmp.path()).ok();
        Ok(Self { tmp, target: target.to_path_buf(), overwrite, _lock: lock })
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.tmp.path().join(name)
    }

    /// Move the finished directory into place.
    pub fn commit(self) -> Result<PathBuf, OutputError> {
        let tmp_path = self.tmp.keep();
        if self.target.exists() {
            if !self.overwrite {
                let _ = std::fs::remove_dir_all(&tmp_path);
                return Err(OutputError::Other { path: self.target.clone(), msg: "output directory appeared while running".into() });
            }
            // Swap in one step where the kernel can: at every instant `target` is the old run
            // or the new one, even under SIGKILL. The old run then sits at the hidden path.
            if exchange(&tmp_path, &self.target).is_ok() {
                let _ = std::fs::remove_dir_all(&tmp_path);
                return Ok(self.target);
            }
            let old = tmp_path.with_extension("old");
            std::fs::rename(&self.target, &old).map_err(|e| OutputError::io(&self.target, e))?;
            if let Err(e) = std::fs::rename(&tmp_path, &self.target) {
                let _ = std::fs::rename(&old, &self.target);
                return Err(OutputError::io(&self.target, e));
            }
            let _ = std::fs::remove_dir_all(&old);
        } else if let Err(e) = std::fs::rename(&tmp_path, &self.target) {
            let _ = std::fs::remove_dir_all(&tmp_path);
            return Err(OutputError::io(&self.target, e));
        }
        Ok(self.target)
    }
}

/// Open directory `dir` and take an exclusive `flock` on it without waiting (Linux; an error
/// elsewhere, where nothing is ever treated as stale).
#[cfg(target_os = "linux")]
fn lock_dir(dir: &Path) -> std::io::Result<std::fs::File> {
    let f = std::fs::File::open(dir)?;
    rustix::fs::flock(&f, rustix::fs::FlockOperation::NonBlockingLockExclusive).map_err(std::io::Error::from)?;
    Ok(f)
}

#[cfg(not(target_os = "linux"))]
fn lock_dir(_: &Path) -> std::io::Result<std::fs::File> {
    Err(std::io::ErrorKind::Unsupported.into())
}

/// Remove the partial directories in `parent` that a killed run left behind: older than
/// [`STALE_AFTER`] and locked by no process. Best effort: nothing here fails the new run.
fn remove_stale_partials(parent: &Path) {
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    for e in entries.flatten() {
        if !e.file_name().to_string_lossy().starts_with(PARTIAL_PREFIX) {
            continue;
        }
        let path = e.path();
        let old = e.metadata().ok().filter(|m| m.is_dir()).and_then(|m| m.modified().ok()).and_then(|t| t.elapsed().ok()).is_some_and(|age| age > STALE_AFTER);
        if old {
            if let Ok(lock) = lock_dir(&path) {
                match std::fs::remove_dir_all(&path) {
                    Ok(()) => tracing::info!("removed {} (left by a killed run)", path.display()),
                    Err(err) => tracing::debug!("could not remove {}: {err}", path.display()),
                }
                drop(lock);
            }
        }
    }
}

/// Atomically exchange two paths (Linux `renameat2(RENAME_EXCHANGE)`).
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use rustix::fs::{renameat_with, RenameFlags, CWD};
    renameat_with(CWD, a, CWD, b, RenameFlags::EXCHANGE).map_err(std::io::Error::from)
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<()> {
    Err(std::io::ErrorKind::Unsupported.into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncommitted_output_leaves_nothing_and_commit_moves_into_place() {
        let base = tempfile::tempdir().unwrap();
        let target = base.path().join("run");
        {
            let d = OutputDir::create(&target, false).unwrap();
            std::fs::write(d.path("a.txt"), "x").unwrap();
            // dropped without commit
        }
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(base.path()).unwrap().count(), 0, "temporary directory removed");
        let d = OutputDir::create(&target, false).unwrap();
        std::fs::write(d.path("a.txt"), "y").unwrap();
        d.commit().unwrap();
        assert_eq!(std::fs::read_to_string(target.join("a.txt")).unwrap(), "y");
        assert!(OutputDir::create(&target, false).is_err());
        let d = OutputDir::create(&target, true).unwrap();
        std::fs::write(d.path("b.txt"), "z").unwrap();
        d.commit().unwrap();
        assert!(target.join("b.txt").exists() && !target.join("a.txt").exists());
        let left: Vec<_> = std::fs::read_dir(base.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("run")], "the replaced run is removed");
    }

    /// A new run removes the partial directories killed runs left behind, and only those:
    /// not one a live run holds locked, not a young one, not anything else.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_new_run_removes_the_partial_directories_of_killed_runs_only() {
        let base = tempfile::tempdir().unwrap();
        let old = std::time::SystemTime::now() - std::time::Duration::from_secs(600);
        let make = |name: &str, age: Option<std::time::SystemTime>| {
            let d = base.path().join(name);
            std::fs::create_dir(&d).unwrap();
            std::fs::write(d.join("report.json"), "{}").unwrap();
            if let Some(t) = age {
                std::fs::File::open(&d).unwrap().set_modified(t).unwrap();
            }
            d
        };
        let dead = make(".safemargin-partial-dead", Some(old));
        let live = make(".safemargin-partial-live", Some(old));
        let young = make(".safemargin-partial-young", None);
        let other = make(".other-old", Some(old));
        let held = lock_dir(&live).unwrap();
        let d = OutputDir::create(&base.path().join("run"), false).unwrap();
        assert!(!dead.exists(), "a killed run's partial directory is removed");
        assert!(live.exists() && young.exists() && other.exists());
        // Our own partial directory is locked while we write it.
        assert!(lock_dir(d.tmp.path()).is_err());
        drop(held);
        d.commit().unwrap();
        assert!(base.path().join("run").is_dir());
        // Its lock released (its run died), the old directory goes with the next run; the
        // young one stays.
        drop(OutputDir::create(&base.path().join("run2"), false).unwrap());
        assert!(!live.exists() && young.exists() && other.exists());
    }

    #[test]
    fn unwritable_parent_is_an_error() {
        let base = tempfile::tempdir().unwrap();
        let file = base.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let e = OutputDir::create(&file.join("run"), false).err().unwrap().to_string();
        assert!(e.contains("file"), "{e}");
    }
}
