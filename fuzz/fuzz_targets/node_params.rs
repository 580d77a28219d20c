//! The node's ROS parameter file (ros__parameters YAML) and `--ros-args` parsing.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let args: Vec<String> = text.split_whitespace().map(str::to_string).collect();
    let _ = safemargin::ros::params::parse_ros_args(&args);
    let Ok(dir) = tempfile::tempdir() else { return };
    let p = dir.path().join("params.yaml");
    if std::fs::write(&p, text).is_ok() {
        if let Ok(params) = safemargin::ros::params::load_params(&[p], &[], "safemargin") {
            let _ = params.validate();
        }
    }
});
