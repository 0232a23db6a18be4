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
//!
//! # A bridge's view
//!
//! One `Modem` per AUV. `send` never blocks and refuses at once (nothing written) what
//! the protocol cannot carry; `max_payload` says how much fits. Every send ends in one
//! `DriverEvent::Finished` with its fate; received frames come as `DriverEvent::Received`
//! with their source, destination and link quality. A modem that goes away is reconnected
//! with backoff; meanwhile sends end `NotConnected`. `status()` has the counters.
//!
//! ```no_run
//! use auvnet_modem::{Destination, DriverConfig, DriverEvent, Modem, OutgoingFrame, Protocol, Reconnect};
//! # async fn bridge(auv: u8) -> Result<(), Box<dyn std::error::Error>> {
//! let protocol: Protocol = "evologics".parse()?;
//! let device = "tcp:127.0.0.1:9200".parse()?;
//! let mut modem = Modem::spawn(DriverConfig::new(protocol, auv + 1), device, Reconnect::default())?;
//! let report = vec![0u8; modem.max_payload().min(40)];
//! modem.send(OutgoingFrame { destination: Destination::Broadcast, payload: report, ack: false })?;
//! while let Some(event) = modem.next_event().await {
//!     match event {
//!         DriverEvent::Received(frame) => { /* the peer `frame.source - 1`'s report */ }
//!         DriverEvent::Finished { id, fate } => { /* count `fate` for this send */ }
//!         _ => {}
//!     }
//! }
//! # Ok(()) }
//! ```
//!
//! # The emulator
//!
//! ```no_run
//! use auvnet_modem::emulator::Emulator;
//! use auvnet_modem::Protocol;
//! # async fn sim(scenario: auvnet_science::scenario::Scenario) -> Result<(), Box<dyn std::error::Error>> {
//! let listen = "127.0.0.1:9200".parse()?;
//! let emulator = Emulator::start_for_scenario(&scenario, Protocol::Whoi, listen, 10.0, 1).await?;
//! for (i, addr) in emulator.local_addrs().iter().enumerate() {
//!     println!("modem of AUV {i} (address {}) listening on {addr}", emulator.addresses()[i]);
//! }
//! // As the fleet moves: emulator.positions().set(i, position);
//! # Ok(()) }
//! ```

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
