//! What a bridge reads off a modem: any frame through the compact decoder of a 10 km
//! area, against any reference scan. Never panics; a frame that decodes is exactly what
//! encoding its report gives, so nothing the decoder takes is read two ways.
#![no_main]

use auvnet_msgs::compact::{Layout, Region};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&reference, frame)) = data.split_first() else {
        return;
    };
    let layout = Layout::towed_array(Region {
        x_min_m: 0.0,
        x_max_m: 10_000.0,
        y_min_m: 0.0,
        y_max_m: 10_000.0,
    })
    .expect("a 10 km layout");
    let reference_scan = u64::from(reference) * 3;
    if let Ok(report) = layout.decode(frame, reference_scan) {
        let bytes = layout
            .encode(&report, frame.len())
            .expect("a decoded report encodes in its own frame size");
        assert_eq!(bytes, frame, "decoded and re-encoded frame differs");
    }
});
