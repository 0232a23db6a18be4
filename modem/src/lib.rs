//! Acoustic modems for auvnet: drivers that put frames on a real modem's serial or TCP
//! line and learn their fate, and an emulator that speaks the modems' side of the same
//! protocols over the scenario's link model, so that nothing above a driver can tell the
//! emulator from hardware.
//!
//! - `driver`: the one `Driver` trait (sans-IO: bytes and time in, bytes and events out),
//!   its frames, fates, link quality, state and counters; `AnyDriver` for a protocol chosen
//!   at run time (`--protocol evologics|whoi|udp`).
//! - `evologics`, `whoi`: each protocol's wire format, host driver and emulated modem side.
//! - `udp`: a driver with no modem behind it, frames as UDP datagrams.
//! - `device`: `tcp:HOST:PORT`, `serial:PATH[:BAUD]`, `udp:BIND[,ADDR=HOST:PORT]...`.
//! - `runner`: `Modem`, a driver on its device in a tokio task that reconnects with
//!   backoff and never blocks its caller.
//! - `emulator`: one emulated modem per AUV on TCP, a pluggable `Medium` (the science link
//!   model's `LinkMedium`), positions, a warped clock, fault knobs.
//! - `bench`: frames per second and added latency through each driver.

pub mod bench;
pub mod device;
pub mod driver;
pub mod emulator;
pub mod evologics;
pub mod runner;
pub(crate) mod text;
pub mod udp;
pub mod whoi;

pub use device::{Device, DeviceError, UdpDevice};
pub use driver::{
    Address, AnyDriver, Counters, Destination, Driver, DriverConfig, DriverEvent, FrameRules,
    Input, LinkQuality, ModemInfo, ModemState, OutgoingFrame, Protocol, ReceivedFrame, RejectKind,
    SendError, SendFate, SendId, Transmit,
};
pub use runner::{Modem, ModemSender, ModemStatus, Reconnect};
