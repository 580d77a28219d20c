//! rosbag2 MCAP reading, metadata.yaml included: the input is split at the first
//! "\n---mcap---\n" into metadata.yaml and phantom_swab_0.mcap (the name the shipped bag's metadata lists) (no separator: MCAP only).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(dir) = tempfile::tempdir() else { return };
    let sep = b"\n---mcap---\n";
    let (meta, mcap) = match data.windows(sep.len()).position(|w| w == sep) {
        Some(i) => (Some(&data[..i]), &data[i + sep.len()..]),
        None => (None, data),
    };
    if let Some(m) = meta {
        if std::fs::write(dir.path().join("metadata.yaml"), m).is_err() {
            return;
        }
    }
    if std::fs::write(dir.path().join("phantom_swab_0.mcap"), mcap).is_ok() {
        let _ = safemargin::bag::read_bag(dir.path());
    }
});
