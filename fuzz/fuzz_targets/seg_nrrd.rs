//! 3D Slicer .seg.nrrd (layered segments, key/value pairs) and segment selection.
#![no_main]
use libfuzzer_sys::fuzz_target;
use safemargin::volume::seg::{SegmentSelector, Segmentation};

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = Segmentation::from_nrrd_bytes(data, std::path::Path::new("fuzz.seg.nrrd")) {
        for sel in ["kidney", "tumor", "1", "Segment_1"] {
            let _ = s.mask(&SegmentSelector::parse(sel));
        }
    }
});
