//! The one interface every modem driver offers, whatever the modem: the `Driver` trait (a
//! sans-IO state machine: bytes in, events out; sends in, bytes out; time passed in) and
//! the types that cross it (frames, fates, link quality, state, counters). `AnyDriver`
//! holds whichever protocol was chosen at run time.
//!
//! Modelled on Goby3's `ModemDriverBase`: a driver never blocks and never reads a clock;
//! its shell (`crate::runner`) feeds it the bytes a transport produced and the time, and
//! writes out what it asks to write.

use std::collections::VecDeque;
use std::fmt;
use std::net::SocketAddr;
use std::str::FromStr;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::device::{Device, DeviceError};
use crate::{evologics, udp, whoi};

/// An acoustic address. EvoLogics uses 1..=254 (255 is broadcast), the WHOI Micro-Modem
/// 1..=127 (0 is broadcast); the emulator gives AUV `i` the address `i + 1`.
pub type Address = u8;

/// Where a frame goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Destination {
    Broadcast,
    Unicast(Address),
}

impl Destination {
    pub fn includes(self, address: Address) -> bool {
        match self {
            Destination::Broadcast => true,
            Destination::Unicast(a) => a == address,
        }
    }
}

impl fmt::Display for Destination {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Destination::Broadcast => f.write_str("broadcast"),
            Destination::Unicast(a) => write!(f, "{a}"),
        }
    }
}

/// A frame to send.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutgoingFrame {
    pub destination: Destination,
    pub payload: Vec<u8>,
    /// Ask the peer's modem to acknowledge (unicast only).
    pub ack: bool,
}

/// The caller's name for one send; every send ends in exactly one `DriverEvent::Finished`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct SendId(pub u64);

/// How a send ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum SendFate {
    /// On the water; no acknowledgement was asked for.
    Sent,
    /// The peer's modem acknowledged it.
    Delivered,
    /// The modem reports the peer never acknowledged it (EvoLogics `FAILEDIM`).
    Failed,
    /// No reply from the modem, or no acknowledgement within the driver's timeout.
    TimedOut,
    /// The modem refused the command (`ERROR ...`, `BUSY ...`, `$CAERR`).
    Rejected { kind: RejectKind, reason: String },
    /// The modem dropped it (EvoLogics `CANCELEDIM`, a WHOI modem that rebooted).
    Canceled,
    /// The link to the modem went away before the fate was known.
    LinkLost,
    /// Refused before anything was written because the modem is not connected.
    NotConnected,
    /// Refused by the driver when it took the send (a full queue).
    Refused(SendError),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RejectKind {
    Error,
    Busy,
}

/// Why a send was refused before anything was written.
#[derive(Debug, Clone, PartialEq, Eq, Error, Serialize)]
pub enum SendError {
    #[error("payload of {len} bytes exceeds the {max}-byte frame limit")]
    TooLong { len: usize, max: usize },
    #[error("empty payload: a modem frame carries at least one byte")]
    Empty,
    #[error("an acknowledgement cannot be asked of a broadcast")]
    AckToBroadcast,
    #[error("this driver cannot ask for acknowledgements in its configured mode")]
    AckUnsupported,
    #[error("address {address} is not a valid destination (valid: {valid})")]
    BadAddress { address: Address, valid: String },
    #[error("the send queue is full ({0} sends waiting)")]
    QueueFull(usize),
    #[error("the driver has stopped")]
    Closed,
}

/// What a driver can say about the frames it may send, without any state: checked by the
/// runner's handle before a send is queued, and by the driver again when it takes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRules {
    pub max_payload: usize,
    pub min_address: Address,
    pub max_address: Address,
    pub ack_supported: bool,
}

impl FrameRules {
    pub fn check(&self, frame: &OutgoingFrame) -> Result<(), SendError> {
        if frame.payload.is_empty() {
            return Err(SendError::Empty);
        }
        if frame.payload.len() > self.max_payload {
            return Err(SendError::TooLong {
                len: frame.payload.len(),
                max: self.max_payload,
            });
        }
        match frame.destination {
            Destination::Broadcast if frame.ack => return Err(SendError::AckToBroadcast),
            Destination::Unicast(a) if a < self.min_address || a > self.max_address => {
                return Err(SendError::BadAddress {
                    address: a,
                    valid: format!("{}..={}", self.min_address, self.max_address),
                })
            }
            _ => {}
        }
        if frame.ack && !self.ack_supported {
            return Err(SendError::AckUnsupported);
        }
        Ok(())
    }
}

/// What a modem reports about a received frame. Fields the protocol does not give are
/// `None` (the WHOI `$CARXD` gives none).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LinkQuality {
    /// Received signal strength, dB (EvoLogics: relative to the modem's full scale).
    pub rssi_db: Option<f64>,
    /// EvoLogics signal integrity (above about 100 is a clean reception).
    pub integrity: Option<f64>,
    /// One-way propagation time (older EvoLogics firmware's `RECVIM`).
    pub propagation_time_s: Option<f64>,
    /// Relative speed of the two modems, m/s.
    pub relative_velocity_mps: Option<f64>,
    /// Airtime of the frame.
    pub duration_s: Option<f64>,
}

/// A frame heard from a peer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReceivedFrame {
    pub source: Address,
    pub destination: Destination,
    pub payload: Vec<u8>,
    pub ack_requested: bool,
    pub quality: LinkQuality,
}

/// The driver's view of its modem.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum ModemState {
    /// No link to the modem (set by the runner).
    Disconnected,
    /// Connected; the start-up commands (address, revision) are under way.
    Starting,
    /// Started; sends go out.
    Ready,
    /// The start-up failed (no answer, or the modem refused the address); the runner drops
    /// the link and reconnects.
    Unresponsive { reason: String },
}

/// What the modem said about itself at start-up.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ModemInfo {
    /// The firmware's revision (EvoLogics `ATI0`, WHOI `$CAREV,...,AUV,<version>`).
    pub revision: Option<String>,
    /// The local address as the modem confirmed it.
    pub address: Option<Address>,
    /// EvoLogics `AT?S`.
    pub link_status: Option<String>,
}

/// What a driver tells its caller.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum DriverEvent {
    Received(ReceivedFrame),
    /// The modem took the frame (EvoLogics `OK`, WHOI echo); its fate follows.
    Accepted(SendId),
    Finished {
        id: SendId,
        fate: SendFate,
    },
    State(ModemState),
    /// The modem announced a reboot (WHOI `$CAREV,...,INIT`): the driver starts it up again.
    Rebooted,
    /// The runner reached the modem.
    Connected,
    /// The runner lost (or could not reach) the modem.
    Disconnected {
        reason: String,
    },
}

/// Bytes for the transport.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transmit {
    /// For a byte-stream link (TCP, serial).
    Stream(Vec<u8>),
    /// For a datagram link (UDP).
    Datagram { to: SocketAddr, bytes: Vec<u8> },
}

/// Bytes from the transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input<'a> {
    Stream(&'a [u8]),
    Datagram { from: SocketAddr, bytes: &'a [u8] },
}

/// Counts per outcome and per reason, for the recorder and `links.csv`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Sends taken by the driver.
    pub sends: u64,
    /// Sends the modem accepted.
    pub accepted: u64,
    pub sent: u64,
    pub delivered: u64,
    pub failed: u64,
    pub timed_out: u64,
    pub rejected_error: u64,
    pub rejected_busy: u64,
    pub canceled: u64,
    pub link_lost: u64,
    pub not_connected: u64,
    /// Sends refused before anything was written: too long, bad address, ...
    pub refused_oversize: u64,
    pub refused_other: u64,
    /// Frames received and passed on.
    pub received: u64,
    /// Frames received again (the UDP driver's sequence numbers; modem drivers cannot tell).
    pub duplicates: u64,
    /// Sentences whose checksum did not match (WHOI).
    pub bad_checksum: u64,
    /// Bytes that are no message at all.
    pub garbage: u64,
    /// Messages that start as a known one but do not parse (missing or bad fields, a
    /// counted payload not followed by its line end).
    pub malformed: u64,
    /// Lines longer than any message, dropped unread.
    pub overlong: u64,
    /// Replies with no command waiting for them, acknowledgements of nothing.
    pub unexpected: u64,
    /// Errors the modem reported on its own (`$CAERR`, EvoLogics `ERROR EFAULT`).
    pub modem_errors: u64,
    /// Frames the modem heard but could not decode (`$CAMSG,BAD_CRC`, `RECVFAILED`).
    pub bad_crc: u64,
    /// `$CAMSG,PACKET_TIMEOUT`: frames of a packet that never came.
    pub packet_timeouts: u64,
    /// Commands written again because the modem did not echo them (WHOI).
    pub resends: u64,
    pub reboots: u64,
    /// Notifications parsed and not otherwise used (`SENDSTART`, `$CATXP`, ...).
    pub notifications: u64,
    /// Burst data bytes in EvoLogics data mode (not used by this driver).
    pub raw_bytes: u64,
    /// Times the runner (re)connected.
    pub connects: u64,
    pub bytes_in: u64,
    pub bytes_out: u64,
}

impl Counters {
    /// Counts a send's fate.
    pub(crate) fn count_fate(&mut self, fate: &SendFate) {
        match fate {
            SendFate::Sent => self.sent += 1,
            SendFate::Delivered => self.delivered += 1,
            SendFate::Failed => self.failed += 1,
            SendFate::TimedOut => self.timed_out += 1,
            SendFate::Rejected {
                kind: RejectKind::Error,
                ..
            } => self.rejected_error += 1,
            SendFate::Rejected {
                kind: RejectKind::Busy,
                ..
            } => self.rejected_busy += 1,
            SendFate::Canceled => self.canceled += 1,
            SendFate::LinkLost => self.link_lost += 1,
            SendFate::NotConnected => self.not_connected += 1,
            SendFate::Refused(e) => self.count_refusal(e),
        }
    }

    pub(crate) fn count_refusal(&mut self, e: &SendError) {
        match e {
            SendError::TooLong { .. } => self.refused_oversize += 1,
            _ => self.refused_other += 1,
        }
    }
}

/// A modem driver as a pure state machine. The caller (the runner, or a test) owns the
/// transport and the clock: it passes every byte read with `handle_input`, calls
/// `handle_timeout` at `poll_timeout`, and drains `poll_transmit` and `poll_event` after
/// every call. No method blocks, reads a clock or panics, whatever the bytes.
pub trait Driver: Send {
    fn protocol(&self) -> Protocol;
    fn local_address(&self) -> Address;
    fn rules(&self) -> FrameRules;
    /// (Re)starts the modem on a fresh link: sets the local address and asks its revision.
    fn start(&mut self, now: Instant);
    /// Queues a frame. Refused (and counted) before anything is written if it breaks the
    /// `rules` or the queue is full; otherwise ends in one `Finished { id, .. }` event.
    fn send(&mut self, id: SendId, frame: OutgoingFrame, now: Instant) -> Result<(), SendError>;
    fn handle_input(&mut self, input: Input<'_>, now: Instant);
    fn handle_timeout(&mut self, now: Instant);
    /// When `handle_timeout` is next due.
    fn poll_timeout(&self) -> Option<Instant>;
    fn poll_transmit(&mut self) -> Option<Transmit>;
    fn poll_event(&mut self) -> Option<DriverEvent>;
    /// The link went away: every send in progress ends `LinkLost`, partial input is dropped.
    fn link_lost(&mut self, now: Instant);
    fn state(&self) -> &ModemState;
    fn info(&self) -> &ModemInfo;
    fn counters(&self) -> &Counters;
}

/// `now + timeout`, never overflowing: a timeout too long to add never comes.
pub(crate) fn after(now: Instant, timeout: std::time::Duration) -> Instant {
    now.checked_add(timeout)
        .or_else(|| now.checked_add(std::time::Duration::from_secs(1 << 32)))
        .unwrap_or(now)
}

/// The common output side of a driver: what it will write, what it will tell, its counts.
#[derive(Debug, Default)]
pub(crate) struct Outbox {
    pub transmits: VecDeque<Transmit>,
    pub events: VecDeque<DriverEvent>,
    pub counters: Counters,
}

impl Outbox {
    pub fn write(&mut self, bytes: Vec<u8>) {
        self.counters.bytes_out += bytes.len() as u64;
        self.transmits.push_back(Transmit::Stream(bytes));
    }

    pub fn finish(&mut self, id: SendId, fate: SendFate) {
        self.counters.count_fate(&fate);
        self.events.push_back(DriverEvent::Finished { id, fate });
    }

    pub fn accepted(&mut self, id: SendId) {
        self.counters.accepted += 1;
        self.events.push_back(DriverEvent::Accepted(id));
    }

    pub fn received(&mut self, frame: ReceivedFrame) {
        self.counters.received += 1;
        self.events.push_back(DriverEvent::Received(frame));
    }

    /// Checks a send against the rules and the queue bound, counting a refusal.
    pub fn admit(
        &mut self,
        rules: &FrameRules,
        frame: &OutgoingFrame,
        queued: usize,
        limit: usize,
    ) -> Result<(), SendError> {
        let verdict = match rules.check(frame) {
            Ok(()) if queued >= limit => Err(SendError::QueueFull(queued)),
            other => other,
        };
        match &verdict {
            Ok(()) => self.counters.sends += 1,
            Err(e) => self.counters.count_refusal(e),
        }
        verdict
    }
}

/// The protocols a driver (and `--protocol`) can speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    Evologics,
    Whoi,
    Udp,
}

impl Protocol {
    pub const ALL: [Protocol; 3] = [Protocol::Evologics, Protocol::Whoi, Protocol::Udp];

    pub fn name(self) -> &'static str {
        match self {
            Protocol::Evologics => "evologics",
            Protocol::Whoi => "whoi",
            Protocol::Udp => "udp",
        }
    }
}

impl fmt::Display for Protocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown protocol {0:?}: expected evologics, whoi or udp")]
pub struct UnknownProtocol(pub String);

impl FromStr for Protocol {
    type Err = UnknownProtocol;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Protocol::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownProtocol(s.to_string()))
    }
}

/// A driver's settings, per protocol.
#[derive(Debug, Clone, PartialEq)]
pub enum DriverConfig {
    Evologics(evologics::HostConfig),
    Whoi(whoi::HostConfig),
    Udp(udp::UdpConfig),
}

impl DriverConfig {
    /// The protocol's defaults with the given local address.
    pub fn new(protocol: Protocol, local_address: Address) -> Self {
        match protocol {
            Protocol::Evologics => {
                DriverConfig::Evologics(evologics::HostConfig::new(local_address))
            }
            Protocol::Whoi => DriverConfig::Whoi(whoi::HostConfig::new(local_address)),
            Protocol::Udp => DriverConfig::Udp(udp::UdpConfig::new(local_address)),
        }
    }

    pub fn protocol(&self) -> Protocol {
        match self {
            DriverConfig::Evologics(_) => Protocol::Evologics,
            DriverConfig::Whoi(_) => Protocol::Whoi,
            DriverConfig::Udp(_) => Protocol::Udp,
        }
    }

    pub fn local_address(&self) -> Address {
        match self {
            DriverConfig::Evologics(c) => c.local_address,
            DriverConfig::Whoi(c) => c.local_address,
            DriverConfig::Udp(c) => c.local_address,
        }
    }

    pub fn rules(&self) -> FrameRules {
        match self {
            DriverConfig::Evologics(c) => c.rules(),
            DriverConfig::Whoi(c) => c.rules(),
            DriverConfig::Udp(c) => c.rules(),
        }
    }

    /// The driver for this configuration on `device`: a UDP driver takes its peers from the
    /// device; a modem protocol needs a byte-stream device (TCP or serial).
    pub fn build(&self, device: &Device) -> Result<AnyDriver, DeviceError> {
        match (self, device) {
            (DriverConfig::Udp(c), Device::Udp(udp)) => Ok(AnyDriver::Udp(udp::UdpDriver::new(
                c.clone(),
                udp.peers.clone(),
            ))),
            (DriverConfig::Udp(_), other) => Err(DeviceError::Mismatch {
                protocol: Protocol::Udp,
                device: other.to_string(),
            }),
            (c, Device::Udp(_)) => Err(DeviceError::Mismatch {
                protocol: c.protocol(),
                device: device.to_string(),
            }),
            (DriverConfig::Evologics(c), _) => {
                Ok(AnyDriver::Evologics(evologics::HostDriver::new(c.clone())))
            }
            (DriverConfig::Whoi(c), _) => Ok(AnyDriver::Whoi(whoi::HostDriver::new(c.clone()))),
        }
    }
}

/// Whichever driver was chosen at run time.
#[derive(Debug)]
pub enum AnyDriver {
    Evologics(evologics::HostDriver),
    Whoi(whoi::HostDriver),
    Udp(udp::UdpDriver),
}

macro_rules! dispatch {
    ($self:ident, $d:ident => $e:expr) => {
        match $self {
            AnyDriver::Evologics($d) => $e,
            AnyDriver::Whoi($d) => $e,
            AnyDriver::Udp($d) => $e,
        }
    };
}

impl Driver for AnyDriver {
    fn protocol(&self) -> Protocol {
        dispatch!(self, d => d.protocol())
    }
    fn local_address(&self) -> Address {
        dispatch!(self, d => d.local_address())
    }
    fn rules(&self) -> FrameRules {
        dispatch!(self, d => d.rules())
    }
    fn start(&mut self, now: Instant) {
        dispatch!(self, d => d.start(now))
    }
    fn send(&mut self, id: SendId, frame: OutgoingFrame, now: Instant) -> Result<(), SendError> {
        dispatch!(self, d => d.send(id, frame, now))
    }
    fn handle_input(&mut self, input: Input<'_>, now: Instant) {
        dispatch!(self, d => d.handle_input(input, now))
    }
    fn handle_timeout(&mut self, now: Instant) {
        dispatch!(self, d => d.handle_timeout(now))
    }
    fn poll_timeout(&self) -> Option<Instant> {
        dispatch!(self, d => d.poll_timeout())
    }
    fn poll_transmit(&mut self) -> Option<Transmit> {
        dispatch!(self, d => d.poll_transmit())
    }
    fn poll_event(&mut self) -> Option<DriverEvent> {
        dispatch!(self, d => d.poll_event())
    }
    fn link_lost(&mut self, now: Instant) {
        dispatch!(self, d => d.link_lost(now))
    }
    fn state(&self) -> &ModemState {
        dispatch!(self, d => d.state())
    }
    fn info(&self) -> &ModemInfo {
        dispatch!(self, d => d.info())
    }
    fn counters(&self) -> &Counters {
        dispatch!(self, d => d.counters())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules() -> FrameRules {
        FrameRules {
            max_payload: 4,
            min_address: 1,
            max_address: 254,
            ack_supported: true,
        }
    }

    fn frame(destination: Destination, len: usize, ack: bool) -> OutgoingFrame {
        OutgoingFrame {
            destination,
            payload: vec![7; len],
            ack,
        }
    }

    #[test]
    fn rules_refuse_with_the_reason() {
        let r = rules();
        assert_eq!(r.check(&frame(Destination::Unicast(2), 4, true)), Ok(()));
        assert_eq!(
            r.check(&frame(Destination::Unicast(2), 5, false)),
            Err(SendError::TooLong { len: 5, max: 4 })
        );
        assert_eq!(
            r.check(&frame(Destination::Unicast(2), 0, false)),
            Err(SendError::Empty)
        );
        assert_eq!(
            r.check(&frame(Destination::Broadcast, 1, true)),
            Err(SendError::AckToBroadcast)
        );
        assert!(matches!(
            r.check(&frame(Destination::Unicast(0), 1, false)),
            Err(SendError::BadAddress { address: 0, .. })
        ));
        let no_ack = FrameRules {
            ack_supported: false,
            ..r
        };
        assert_eq!(
            no_ack.check(&frame(Destination::Unicast(3), 1, true)),
            Err(SendError::AckUnsupported)
        );
    }

    #[test]
    fn protocols_parse_by_name() {
        for p in Protocol::ALL {
            assert_eq!(p.name().parse::<Protocol>(), Ok(p));
        }
        assert_eq!("WHOI".parse::<Protocol>(), Ok(Protocol::Whoi));
        let err = "janus".parse::<Protocol>().unwrap_err();
        assert!(err.to_string().contains("janus"), "{err}");
    }
}
