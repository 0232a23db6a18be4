//! EvoLogics S2C modems over their AT interface: the wire format (`wire`), the host driver
//! (`host`) and the modem side that the emulator speaks (`modem`). Facts from the public
//! host drivers (evins, dmac, the BIR usbl driver): TCP port 9200, instant messages of at
//! most 64 bytes, `+++AT` framing in data mode, counted binary payloads.

pub mod host;
pub mod modem;
pub mod wire;

pub use host::{HostConfig, HostDriver, LineEnd};
pub use modem::{EmulatedModem, ModemConfig};
pub use wire::{AckFlag, Command, ModemOutput, Notification, Recv, RecvKind, RecvimLayout, Reply};

use crate::driver::Address;

/// The modems' TCP port.
pub const DEFAULT_TCP_PORT: u16 = 9200;
/// `AT*SENDIM` carries at most this many bytes.
pub const MAX_IM_PAYLOAD: usize = 64;
/// The broadcast address.
pub const BROADCAST: Address = 255;
/// The highest unicast address.
pub const MAX_ADDRESS: Address = 254;
