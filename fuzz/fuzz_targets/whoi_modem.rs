//! What an emulated Micro-Modem reads from its host: host sentences and the modem side
//! that echoes and runs cycles, its timer included. Never panics.
#![no_main]

use auvnet_modem::emulator::{Faults, ModemSide, SideContext};
use auvnet_modem::whoi::wire::{HostSentence, LineReader, Sentence};
use auvnet_modem::whoi::{EmulatedModem, ModemConfig};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&control, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(control >> 1) % 13 + 1;

    let mut lines = LineReader::default();
    lines.push(stream);
    while let Some(line) = lines.next() {
        if let Ok(line) = line {
            if let Ok(s) = Sentence::parse(&line, false) {
                if let Ok(h) = HostSentence::from_sentence(&s) {
                    let _ = h.to_sentence().encode();
                }
            }
        }
    }

    let mut modem = EmulatedModem::new(1, ModemConfig::default());
    let (mut to_host, mut transmit, mut faults) = (Vec::new(), Vec::new(), Faults::default());
    for (i, part) in stream.chunks(chunk).enumerate() {
        let mut cx = SideContext {
            now_s: i as f64,
            to_host: &mut to_host,
            transmit: &mut transmit,
            faults: &mut faults,
        };
        modem.host_input(part, &mut cx);
        if modem.timer().is_some_and(|t| t <= cx.now_s) {
            modem.on_timer(&mut cx);
        }
    }
});
