//! What a host reads from a Micro-Modem: lines, sentences, typed sentences, and the whole
//! host driver fed in chunks with its timers run. Never panics.
#![no_main]

use std::time::{Duration, Instant};

use auvnet_modem::whoi::wire::{LineReader, ModemSentence, Sentence};
use auvnet_modem::whoi::{DataMode, HostConfig, HostDriver};
use auvnet_modem::{Destination, Driver, Input, OutgoingFrame, SendId};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&control, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(control >> 1) % 13 + 1;

    let mut lines = LineReader::default();
    for part in stream.chunks(chunk) {
        lines.push(part);
        while let Some(line) = lines.next() {
            if let Ok(line) = line {
                if let Ok(s) = Sentence::parse(&line, control & 2 == 0) {
                    if let Ok(m) = ModemSentence::from_sentence(&s) {
                        let _ = m.to_sentence().encode();
                    }
                }
            }
        }
    }

    let now = Instant::now();
    let mut config = HostConfig::new(1);
    config.rate = control % 7;
    if control & 1 == 1 {
        config.data_mode = DataMode::Flexible;
    }
    let mut driver = HostDriver::new(config);
    driver.start(now);
    let frame = OutgoingFrame {
        destination: Destination::Unicast(2),
        payload: vec![7; 20],
        ack: control & 1 == 0,
    };
    let _ = driver.send(SendId(1), frame, now);
    for (i, part) in stream.chunks(chunk).enumerate() {
        driver.handle_input(Input::Stream(part), now + Duration::from_millis(i as u64));
        while driver.poll_transmit().is_some() {}
        while driver.poll_event().is_some() {}
    }
    driver.handle_timeout(now + Duration::from_secs(120));
    while driver.poll_event().is_some() {}
});
