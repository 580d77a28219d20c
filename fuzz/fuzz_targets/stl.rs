//! STL surfaces (binary and ASCII).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = safemargin::mesh::io::parse_stl(data, std::path::Path::new("fuzz.stl"));
});
