//! Swab point CSV.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = safemargin::registration::io::parse_swab_csv(text, std::path::Path::new("fuzz.csv"));
    }
});
