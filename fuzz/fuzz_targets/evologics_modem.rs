//! What an emulated S2C modem reads from its host: the command parser in both modes, and
//! the modem side that answers. Never panics.
#![no_main]

use auvnet_modem::emulator::{Faults, ModemSide, SideContext};
use auvnet_modem::evologics::wire::CommandParser;
use auvnet_modem::evologics::{EmulatedModem, ModemConfig};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&control, stream)) = data.split_first() else {
        return;
    };
    let data_mode = control & 1 == 1;
    let chunk = usize::from(control >> 1) % 13 + 1;

    let mut parser = CommandParser::new(data_mode);
    for part in stream.chunks(chunk) {
        parser.push(part);
        while parser.next().is_some() {}
    }

    let config = ModemConfig {
        data_mode,
        ..ModemConfig::default()
    };
    let mut modem = EmulatedModem::new(1, config);
    let (mut to_host, mut transmit, mut faults) = (Vec::new(), Vec::new(), Faults::default());
    for part in stream.chunks(chunk) {
        let mut cx = SideContext {
            now_s: 1.0,
            to_host: &mut to_host,
            transmit: &mut transmit,
            faults: &mut faults,
        };
        modem.host_input(part, &mut cx);
    }
});
