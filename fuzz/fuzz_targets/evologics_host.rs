//! What a host reads from an S2C modem: the incremental output parser in command and data
//! mode, and the whole host driver, fed in chunks, with its timers run. Never panics.
#![no_main]

use std::time::{Duration, Instant};

use auvnet_modem::evologics::wire::OutputParser;
use auvnet_modem::evologics::{HostConfig, HostDriver};
use auvnet_modem::{Destination, Driver, Input, OutgoingFrame, SendId};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&control, stream)) = data.split_first() else {
        return;
    };
    let data_mode = control & 1 == 1;
    let chunk = usize::from(control >> 1) % 13 + 1;

    let mut parser = OutputParser::new(data_mode, None);
    for part in stream.chunks(chunk) {
        parser.push(part);
        while parser.next().is_some() {}
    }

    let now = Instant::now();
    let mut config = HostConfig::new(1);
    config.data_mode = data_mode;
    let mut driver = HostDriver::new(config);
    driver.start(now);
    let frame = OutgoingFrame {
        destination: Destination::Unicast(2),
        payload: b"hi".to_vec(),
        ack: true,
    };
    let _ = driver.send(SendId(1), frame, now);
    for (i, part) in stream.chunks(chunk).enumerate() {
        driver.handle_input(Input::Stream(part), now + Duration::from_millis(i as u64));
        while driver.poll_transmit().is_some() {}
        while driver.poll_event().is_some() {}
    }
    driver.handle_timeout(now + Duration::from_secs(60));
    while driver.poll_event().is_some() {}
});
