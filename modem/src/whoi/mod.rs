//! WHOI Micro-Modem 1 and 2 over their NMEA 0183 interface: the wire format (`wire`), the
//! host driver (`host`) and the modem side that the emulator speaks (`modem`). Facts from
//! the public host drivers (Goby3's `MMDriver`, the WHOI `acomms` host library,
//! ros_acomms): checksummed sentences, the echo handshake, the `$CCCYC` data cycle and the
//! Micro-Modem 2 flexible data packet, rates 0-6.

pub mod host;
pub mod modem;
pub mod wire;

pub use host::{DataMode, HostConfig, HostDriver};
pub use modem::{EmulatedModem, ModemConfig};
pub use wire::{
    rate_frames, HostSentence, ModemSentence, Sentence, BROADCAST, FDP_MAX_BYTES, MAX_ADDRESS,
    RATES,
};
