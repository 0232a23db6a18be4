//! What a node reads off Zenoh: any bytes through the one codec's bounded decoder. Never
//! panics, and whatever decodes encodes back to a message that decodes to the same thing
//! (floats compared bitwise, so that NaNs compare too).
#![no_main]

use auvnet_msgs::{decode_any, encode_any};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(envelope) = decode_any(data) {
        let bytes = encode_any(&envelope).expect("a decoded message encodes");
        let again = decode_any(&bytes).expect("a re-encoded message decodes");
        assert_eq!(
            format!("{:?}", again),
            format!("{:?}", envelope),
            "round trip changed the message"
        );
    }
});
