//! A run directory written atomically: everything goes into a hidden temporary directory
//! next to the destination, renamed into place only when complete. A failed run leaves no
//! half-written directory that looks complete.

use std::path::{Path, PathBuf};

use crate::error::OutputError;

pub struct OutputDir {
    tmp: tempfile::TempDir,
    target: PathBuf,
    overwrite: bool,
}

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
        let tmp = tempfile::Builder::new().prefix(".safemargin-partial-").tempdir_in(&parent).map_err(|e| OutputError::io(&parent, e))?;
        Ok(Self { tmp, target: target.to_path_buf(), overwrite })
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

    #[test]
    fn unwritable_parent_is_an_error() {
        let base = tempfile::tempdir().unwrap();
        let file = base.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let e = OutputDir::create(&file.join("run"), false).err().unwrap().to_string();
        assert!(e.contains("file"), "{e}");
    }
}
