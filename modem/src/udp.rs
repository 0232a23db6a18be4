//! A driver with no modem behind it, as Goby's `UDPDriver`: each frame is one UDP datagram
//! to the peer that holds the destination address (to every peer for a broadcast), behind
//! an 8-byte header so that the receiver knows who sent it to whom, and can acknowledge
//! it and tell a repeat from a new frame. For tests, and for hosts that have a network but
//! no modem.
//!
//! Header: `0xA5`, kind (`0` data, `1` data to acknowledge, `2` acknowledgement), source,
//! destination (`255` broadcast), the sender's epoch (u16, big-endian: a new one each time
//! a driver is made, so a restarted sender is not taken for a repeat), sequence (u16).

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU16, Ordering};
use std::time::{Duration, Instant};

use crate::driver::{
    Address, Counters, Destination, Driver, DriverEvent, FrameRules, Input, LinkQuality, ModemInfo,
    ModemState, Outbox, OutgoingFrame, Protocol, ReceivedFrame, SendError, SendFate, SendId,
    Transmit,
};

pub const MAGIC: u8 = 0xA5;
pub const HEADER_BYTES: usize = 8;
pub const BROADCAST: Address = 255;
/// A UDP datagram's payload can hold no more (IPv4), less the header.
pub const MAX_PAYLOAD: usize = 65_507 - HEADER_BYTES;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Data,
    DataAck,
    Ack,
}

/// The header of a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    pub source: Address,
    pub destination: Address,
    pub epoch: u16,
    pub sequence: u16,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HeaderError {
    Short(usize),
    Magic(u8),
    Kind(u8),
    /// An acknowledgement with a payload.
    AckPayload(usize),
}

impl Header {
    pub fn encode(&self, payload: &[u8]) -> Vec<u8> {
        let kind = match self.kind {
            Kind::Data => 0,
            Kind::DataAck => 1,
            Kind::Ack => 2,
        };
        let mut out = Vec::with_capacity(HEADER_BYTES + payload.len());
        out.extend_from_slice(&[MAGIC, kind, self.source, self.destination]);
        out.extend_from_slice(&self.epoch.to_be_bytes());
        out.extend_from_slice(&self.sequence.to_be_bytes());
        out.extend_from_slice(payload);
        out
    }

    /// The header and the payload of a datagram.
    pub fn decode(datagram: &[u8]) -> Result<(Header, &[u8]), HeaderError> {
        if datagram.len() < HEADER_BYTES {
            return Err(HeaderError::Short(datagram.len()));
        }
        if datagram[0] != MAGIC {
            return Err(HeaderError::Magic(datagram[0]));
        }
        let kind = match datagram[1] {
            0 => Kind::Data,
            1 => Kind::DataAck,
            2 => Kind::Ack,
            k => return Err(HeaderError::Kind(k)),
        };
        let payload = &datagram[HEADER_BYTES..];
        if kind == Kind::Ack && !payload.is_empty() {
            return Err(HeaderError::AckPayload(payload.len()));
        }
        let header = Header {
            kind,
            source: datagram[2],
            destination: datagram[3],
            epoch: u16::from_be_bytes([datagram[4], datagram[5]]),
            sequence: u16::from_be_bytes([datagram[6], datagram[7]]),
        };
        Ok((header, payload))
    }
}

static EPOCHS: AtomicU16 = AtomicU16::new(0);

/// A new epoch for each driver made in this process, apart from other processes' by the
/// process id.
fn fresh_epoch() -> u16 {
    let n = EPOCHS.fetch_add(1, Ordering::Relaxed);
    (std::process::id() as u16) ^ n.wrapping_mul(0x9E37)
}

/// Settings of the UDP driver.
#[derive(Debug, Clone, PartialEq)]
pub struct UdpConfig {
    pub local_address: Address,
    pub max_payload: usize,
    /// How long an acknowledged frame waits for its acknowledgement before it is sent again.
    pub ack_timeout: Duration,
    /// Times a frame is sent again before it times out.
    pub retries: u32,
    /// The header's epoch; fresh for each configuration made by `new`.
    pub epoch: u16,
}

impl UdpConfig {
    pub fn new(local_address: Address) -> Self {
        Self {
            local_address,
            max_payload: 1024,
            ack_timeout: Duration::from_secs(1),
            retries: 2,
            epoch: fresh_epoch(),
        }
    }

    pub fn rules(&self) -> FrameRules {
        FrameRules {
            max_payload: self.max_payload.min(MAX_PAYLOAD),
            min_address: 0,
            max_address: BROADCAST - 1,
            ack_supported: true,
        }
    }
}

#[derive(Debug)]
struct AwaitingAck {
    id: SendId,
    destination: Address,
    sequence: u16,
    to: SocketAddr,
    datagram: Vec<u8>,
    deadline: Instant,
    sends: u32,
}

/// Sequence numbers remembered per (source, epoch) to spot repeats.
const REMEMBERED: usize = 256;

/// The UDP stand-in driver.
#[derive(Debug)]
pub struct UdpDriver {
    config: UdpConfig,
    peers: BTreeMap<Address, SocketAddr>,
    out: Outbox,
    state: ModemState,
    info: ModemInfo,
    sequence: u16,
    awaiting: Vec<AwaitingAck>,
    seen: HashMap<(Address, u16), VecDeque<u16>>,
}

impl UdpDriver {
    pub fn new(config: UdpConfig, peers: BTreeMap<Address, SocketAddr>) -> Self {
        Self {
            info: ModemInfo {
                revision: Some("udp".to_string()),
                address: Some(config.local_address),
                link_status: None,
            },
            config,
            peers,
            out: Outbox::default(),
            state: ModemState::Disconnected,
            sequence: 0,
            awaiting: Vec::new(),
            seen: HashMap::new(),
        }
    }

    pub fn peers(&self) -> &BTreeMap<Address, SocketAddr> {
        &self.peers
    }

    fn datagram(&mut self, to: SocketAddr, bytes: Vec<u8>) {
        self.out.counters.bytes_out += bytes.len() as u64;
        self.out
            .transmits
            .push_back(Transmit::Datagram { to, bytes });
    }

    /// True if `(source, epoch, sequence)` was seen before; remembers it.
    fn repeat(&mut self, header: &Header) -> bool {
        let seen = self.seen.entry((header.source, header.epoch)).or_default();
        if seen.contains(&header.sequence) {
            return true;
        }
        if seen.len() >= REMEMBERED {
            seen.pop_front();
        }
        seen.push_back(header.sequence);
        false
    }

    fn datagram_in(&mut self, from: SocketAddr, bytes: &[u8]) {
        let (header, payload) = match Header::decode(bytes) {
            Ok(d) => d,
            Err(e) => {
                tracing::debug!("udp: dropped datagram from {from}: {e:?}");
                self.out.counters.garbage += 1;
                return;
            }
        };
        let me = self.config.local_address;
        match header.kind {
            Kind::Ack => {
                let found = self
                    .awaiting
                    .iter()
                    .position(|w| w.destination == header.source && w.sequence == header.sequence);
                match (header.destination == me, found) {
                    (true, Some(i)) => {
                        let wait = self.awaiting.swap_remove(i);
                        self.out.finish(wait.id, SendFate::Delivered);
                    }
                    _ => self.out.counters.unexpected += 1,
                }
            }
            Kind::Data | Kind::DataAck => {
                if header.destination != me && header.destination != BROADCAST {
                    self.out.counters.unexpected += 1;
                    return;
                }
                if header.kind == Kind::DataAck && header.destination == me {
                    let ack = Header {
                        kind: Kind::Ack,
                        source: me,
                        destination: header.source,
                        epoch: self.config.epoch,
                        sequence: header.sequence,
                    };
                    self.datagram(from, ack.encode(&[]));
                }
                if payload.is_empty() {
                    self.out.counters.malformed += 1;
                    return;
                }
                if self.repeat(&header) {
                    self.out.counters.duplicates += 1;
                    return;
                }
                self.out.received(ReceivedFrame {
                    source: header.source,
                    destination: if header.destination == BROADCAST {
                        Destination::Broadcast
                    } else {
                        Destination::Unicast(header.destination)
                    },
                    payload: payload.to_vec(),
                    ack_requested: header.kind == Kind::DataAck,
                    quality: LinkQuality::default(),
                });
            }
        }
    }
}

impl Driver for UdpDriver {
    fn protocol(&self) -> Protocol {
        Protocol::Udp
    }

    fn local_address(&self) -> Address {
        self.config.local_address
    }

    fn rules(&self) -> FrameRules {
        self.config.rules()
    }

    fn start(&mut self, _now: Instant) {
        // No modem to start: ready at once.
        self.state = ModemState::Ready;
        self.out
            .events
            .push_back(DriverEvent::State(ModemState::Ready));
    }

    fn send(&mut self, id: SendId, frame: OutgoingFrame, now: Instant) -> Result<(), SendError> {
        let targets: Vec<(Address, SocketAddr)> = match frame.destination {
            Destination::Broadcast => self.peers.iter().map(|(&a, &s)| (a, s)).collect(),
            Destination::Unicast(a) => match self.peers.get(&a) {
                Some(&s) => vec![(a, s)],
                None => {
                    let e = SendError::BadAddress {
                        address: a,
                        valid: format!("a peer: {:?}", self.peers.keys().collect::<Vec<_>>()),
                    };
                    self.out.counters.count_refusal(&e);
                    return Err(e);
                }
            },
        };
        self.out.admit(&self.config.rules(), &frame, 0, 1)?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = Header {
            kind: if frame.ack { Kind::DataAck } else { Kind::Data },
            source: self.config.local_address,
            destination: match frame.destination {
                Destination::Broadcast => BROADCAST,
                Destination::Unicast(a) => a,
            },
            epoch: self.config.epoch,
            sequence: self.sequence,
        };
        let datagram = header.encode(&frame.payload);
        for &(_, to) in &targets {
            self.datagram(to, datagram.clone());
        }
        self.out.accepted(id);
        match (frame.ack, targets.first()) {
            (true, Some(&(destination, to))) => self.awaiting.push(AwaitingAck {
                id,
                destination,
                sequence: self.sequence,
                to,
                datagram,
                deadline: crate::driver::after(now, self.config.ack_timeout),
                sends: 1,
            }),
            _ => self.out.finish(id, SendFate::Sent),
        }
        Ok(())
    }

    fn handle_input(&mut self, input: Input<'_>, _now: Instant) {
        match input {
            Input::Datagram { from, bytes } => {
                self.out.counters.bytes_in += bytes.len() as u64;
                self.datagram_in(from, bytes);
            }
            Input::Stream(_) => self.out.counters.garbage += 1,
        }
    }

    fn handle_timeout(&mut self, now: Instant) {
        let mut i = 0;
        while i < self.awaiting.len() {
            if self.awaiting[i].deadline > now {
                i += 1;
                continue;
            }
            if self.awaiting[i].sends <= self.config.retries {
                let w = &mut self.awaiting[i];
                w.sends += 1;
                w.deadline = crate::driver::after(now, self.config.ack_timeout);
                let (to, bytes) = (w.to, w.datagram.clone());
                self.out.counters.resends += 1;
                self.datagram(to, bytes);
                i += 1;
            } else {
                let wait = self.awaiting.swap_remove(i);
                self.out.finish(wait.id, SendFate::TimedOut);
            }
        }
    }

    fn poll_timeout(&self) -> Option<Instant> {
        self.awaiting.iter().map(|w| w.deadline).min()
    }

    fn poll_transmit(&mut self) -> Option<Transmit> {
        self.out.transmits.pop_front()
    }

    fn poll_event(&mut self) -> Option<DriverEvent> {
        self.out.events.pop_front()
    }

    fn link_lost(&mut self, _now: Instant) {
        for wait in std::mem::take(&mut self.awaiting) {
            self.out.finish(wait.id, SendFate::LinkLost);
        }
        self.out.transmits.clear();
        self.state = ModemState::Disconnected;
        self.out
            .events
            .push_back(DriverEvent::State(ModemState::Disconnected));
    }

    fn state(&self) -> &ModemState {
        &self.state
    }

    fn info(&self) -> &ModemInfo {
        &self.info
    }

    fn counters(&self) -> &Counters {
        &self.out.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peer(port: u16) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], port))
    }

    fn driver(address: Address, peers: &[(Address, u16)]) -> UdpDriver {
        let mut config = UdpConfig::new(address);
        config.epoch = 7;
        let peers = peers.iter().map(|&(a, p)| (a, peer(p))).collect();
        let mut d = UdpDriver::new(config, peers);
        d.start(Instant::now());
        while d.poll_event().is_some() {}
        d
    }

    fn datagrams(d: &mut UdpDriver) -> Vec<(SocketAddr, Vec<u8>)> {
        std::iter::from_fn(|| d.poll_transmit())
            .map(|t| match t {
                Transmit::Datagram { to, bytes } => (to, bytes),
                Transmit::Stream(_) => panic!("a UDP driver writes datagrams"),
            })
            .collect()
    }

    fn events(d: &mut UdpDriver) -> Vec<DriverEvent> {
        std::iter::from_fn(|| d.poll_event()).collect()
    }

    #[test]
    fn header_round_trips_and_refuses_bad_datagrams() {
        let h = Header {
            kind: Kind::DataAck,
            source: 3,
            destination: 255,
            epoch: 0xBEEF,
            sequence: 513,
        };
        let bytes = h.encode(b"hi");
        assert_eq!(bytes, [0xA5, 1, 3, 255, 0xBE, 0xEF, 2, 1, b'h', b'i']);
        assert_eq!(Header::decode(&bytes), Ok((h, &b"hi"[..])));
        assert_eq!(Header::decode(&bytes[..7]), Err(HeaderError::Short(7)));
        assert_eq!(Header::decode(&[0; 8]), Err(HeaderError::Magic(0)));
        let mut bad_kind = bytes.clone();
        bad_kind[1] = 9;
        assert_eq!(Header::decode(&bad_kind), Err(HeaderError::Kind(9)));
    }

    #[test]
    fn acknowledged_send_is_delivered_and_repeats_are_counted() {
        let now = Instant::now();
        let mut a = driver(1, &[(2, 4002)]);
        let mut b = driver(2, &[(1, 4001)]);
        let frame = OutgoingFrame {
            destination: Destination::Unicast(2),
            payload: b"report".to_vec(),
            ack: true,
        };
        a.send(SendId(1), frame, now).unwrap();
        let out = datagrams(&mut a);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].0, peer(4002));
        for _ in 0..2 {
            b.handle_input(
                Input::Datagram {
                    from: peer(4001),
                    bytes: &out[0].1,
                },
                now,
            );
        }
        let received: Vec<_> = events(&mut b)
            .into_iter()
            .filter(|e| matches!(e, DriverEvent::Received(_)))
            .collect();
        assert_eq!(received.len(), 1, "the repeat is not passed on");
        assert_eq!(b.counters().duplicates, 1);
        let acks = datagrams(&mut b);
        assert_eq!(acks.len(), 2, "each copy is acknowledged");
        a.handle_input(
            Input::Datagram {
                from: peer(4002),
                bytes: &acks[0].1,
            },
            now,
        );
        assert!(events(&mut a).contains(&DriverEvent::Finished {
            id: SendId(1),
            fate: SendFate::Delivered
        }));
    }

    #[test]
    fn an_unanswered_send_is_resent_then_times_out() {
        let now = Instant::now();
        let mut a = driver(1, &[(2, 4002)]);
        let frame = OutgoingFrame {
            destination: Destination::Unicast(2),
            payload: vec![1],
            ack: true,
        };
        a.send(SendId(9), frame, now).unwrap();
        let mut t = now;
        for _ in 0..3 {
            t = a.poll_timeout().unwrap();
            a.handle_timeout(t);
        }
        assert_eq!(a.counters().resends, 2);
        assert_eq!(datagrams(&mut a).len(), 3);
        assert!(events(&mut a).contains(&DriverEvent::Finished {
            id: SendId(9),
            fate: SendFate::TimedOut
        }));
        assert!(a.poll_timeout().is_none(), "{t:?}");
    }

    #[test]
    fn unknown_peers_and_garbage_are_refused() {
        let now = Instant::now();
        let mut a = driver(1, &[(2, 4002), (3, 4003)]);
        let to_nobody = OutgoingFrame {
            destination: Destination::Unicast(9),
            payload: vec![1],
            ack: false,
        };
        assert!(matches!(
            a.send(SendId(1), to_nobody, now),
            Err(SendError::BadAddress { address: 9, .. })
        ));
        let broadcast = OutgoingFrame {
            destination: Destination::Broadcast,
            payload: vec![1],
            ack: false,
        };
        a.send(SendId(2), broadcast, now).unwrap();
        assert_eq!(datagrams(&mut a).len(), 2, "one datagram per peer");
        a.handle_input(
            Input::Datagram {
                from: peer(9),
                bytes: b"not a frame",
            },
            now,
        );
        assert_eq!(a.counters().garbage, 1);
    }
}
