//! What the integration test files share.

use std::path::{Path, PathBuf};

/// The folder `name` under Cargo's target folder, emptied: the outputs a test file's tests
/// share. Kept in a static by each file (a static is never dropped, so a `TempDir` there
/// would leak a copy of every output into the system's temporary folder on each run); this
/// one holds at most the last run's outputs.
#[allow(dead_code)] // not every test file shares a folder
pub fn fresh_target_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    if d.exists() {
        std::fs::remove_dir_all(&d).unwrap();
    }
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A temporary folder under Cargo's target folder (removed when dropped), not in a system
/// temporary folder that may be small.
#[allow(dead_code)] // not every test file makes one
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap()
}

/// The interop environment's Python (`target/pyenv`), set up once per test file by
/// `scripts/setup-python.sh` (a no-op when it is ready), so that tests running at once do
/// not race its set-up.
#[allow(dead_code)] // not every test file runs Python
pub fn python() -> &'static Path {
    static P: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    P.get_or_init(|| {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let st = std::process::Command::new(root.join("scripts/setup-python.sh")).status().expect("run scripts/setup-python.sh");
        assert!(st.success(), "scripts/setup-python.sh failed");
        root.join("target/pyenv/bin/python")
    })
}
