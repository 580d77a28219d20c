//! NRRD header and payload (raw and gzip): `volume::nrrd::parse`.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = safemargin::volume::nrrd::parse(data, std::path::Path::new("fuzz.nrrd"));
});
