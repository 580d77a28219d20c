//! CDR decoding of every subscribed message and service request; the first byte picks the
//! type.
#![no_main]
use libfuzzer_sys::fuzz_target;
use safemargin::ros::msgs::*;

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else { return };
    match kind % 5 {
        0 => drop(decode_cdr::<PoseStamped>(rest)),
        1 => drop(decode_cdr::<PointStamped>(rest)),
        2 => drop(decode_cdr::<Joy>(rest)),
        3 => drop(decode_cdr::<ComputeMarginRequest>(rest)),
        _ => drop(decode_cdr::<TriggerRequest>(rest)),
    }
});
