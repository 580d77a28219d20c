//! What the integration test files share.

use std::path::{Path, PathBuf};

/// The folder `name` under Cargo's target folder, emptied: the outputs a test file's tests
/// share. Kept in a static by each file (a static is never dropped, so a `TempDir` there
/// would leak a copy of every output into the system's temporary folder on each run); this
/// one holds at most the last run's outputs.
pub fn fresh_target_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    if d.exists() {
        std::fs::remove_dir_all(&d).unwrap();
    }
    std::fs::create_dir_all(&d).unwrap();
    d
}
