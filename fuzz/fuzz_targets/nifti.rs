//! NIfTI-1 labelmaps (`.nii` through the nifti crate, behind our header checks).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(dir) = tempfile::tempdir() else { return };
    let p = dir.path().join("fuzz.nii");
    if std::fs::write(&p, data).is_ok() {
        let _ = safemargin::volume::nifti_io::read(&p);
    }
});
