//! The YAML configuration: parse, then validate.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(c) = safemargin::config::Config::from_yaml(text, std::path::Path::new("fuzz.yaml")) {
            let _ = c.validate();
        }
    }
});
