//! The modem emulator: one emulated modem per AUV, each speaking the modem side of a host
//! protocol (`ModemSide`, implemented by `evologics::EmulatedModem` and
//! `whoi::EmulatedModem`), carrying packets between them through a pluggable `Medium`.
//!
//! `EmulatorCore` is the whole emulator as a sans-IO state machine in emulator seconds:
//! host bytes in, host bytes out, time passed in. `server` runs it on TCP listeners in
//! real time scaled by a warp factor (`SimClock`, on tokio's clock, so tests can pause it).
//! Acknowledged packets are answered by the receiving modem with an acknowledgement that
//! crosses the medium like any packet; its arrival (or a timeout) is what the sending
//! modem tells its host (`DELIVEREDIM`/`FAILEDIM`, `$CAACK`).

pub mod medium;
pub mod server;

use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap, HashMap, VecDeque};

use serde::Serialize;

pub use medium::{
    ChannelQuality, Decision, LinkMedium, LossReason, Medium, Outcome, PerfectMedium, Positions,
    Reception, Transmission, TransmissionKind,
};
pub use server::{Emulator, EmulatorConfig, EmulatorHandle, SimClock};

use crate::driver::{Address, Destination, RejectKind};

/// What a packet on the water is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum PacketKind {
    /// An EvoLogics instant message.
    Im,
    /// A WHOI Micro-Modem data packet (`$CCCYC` cycle) at a rate.
    Cycle { rate: u8 },
    /// A WHOI Micro-Modem 2 flexible data packet (`$CCTDP`).
    Flexible { rate: u8 },
    /// The modem's acknowledgement of packet `of`, which had `frames` frames.
    Ack { of: u64, frames: usize },
}

/// A packet on the water.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct AirPacket {
    /// Set by the emulator when the packet is queued.
    pub id: u64,
    pub source: Address,
    pub destination: Destination,
    pub ack_requested: bool,
    pub kind: PacketKind,
    /// The payload, in the modem's frames (one for an instant message).
    pub frames: Vec<Vec<u8>>,
    /// Times to send again if no acknowledgement comes (EvoLogics `AT!RI`).
    pub retries: u8,
}

/// Bytes an acknowledgement puts on the water.
pub const ACK_BYTES: u64 = 2;

impl AirPacket {
    pub fn bytes(&self) -> u64 {
        match self.kind {
            PacketKind::Ack { .. } => ACK_BYTES,
            _ => self.frames.iter().map(|f| f.len() as u64).sum(),
        }
    }

    pub fn payload(&self) -> Vec<u8> {
        self.frames.concat()
    }
}

/// A reception as the receiving modem learns it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Arrival {
    pub start_s: f64,
    pub end_s: f64,
    pub quality: ChannelQuality,
}

/// Faults to inject into one emulated modem, each counting down as it is used.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Faults {
    /// Answer the next N host commands with an error (EvoLogics `ERROR`, WHOI `$CAERR`).
    pub error: u32,
    /// Answer the next N host commands as busy (EvoLogics `BUSY`; a WHOI modem stays
    /// silent, so its host must resend).
    pub busy: u32,
    /// Answer the next N sends (EvoLogics `AT*SENDIM`, WHOI `$CCCYC` or `$CCTDP`) with an
    /// error, other commands untouched: a modem that takes its settings at start and then
    /// refuses data.
    pub send_error: u32,
    /// Answer the next N sends as busy (as `busy`, for sends only).
    pub send_busy: u32,
    /// Tell the host each of the next N received frames twice.
    pub duplicate: u32,
    /// Flip every bit of the payload of the next N received frames.
    pub corrupt: u32,
    /// Garble the next N received frames on the serial line (a WHOI sentence with a wrong
    /// checksum, an EvoLogics `RECVIM` whose length does not hold).
    pub garble: u32,
}

/// One fault knob.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    Error(u32),
    Busy(u32),
    SendError(u32),
    SendBusy(u32),
    Duplicate(u32),
    Corrupt(u32),
    Garble(u32),
}

impl Faults {
    pub fn add(&mut self, fault: Fault) {
        let (slot, n) = match fault {
            Fault::Error(n) => (&mut self.error, n),
            Fault::Busy(n) => (&mut self.busy, n),
            Fault::SendError(n) => (&mut self.send_error, n),
            Fault::SendBusy(n) => (&mut self.send_busy, n),
            Fault::Duplicate(n) => (&mut self.duplicate, n),
            Fault::Corrupt(n) => (&mut self.corrupt, n),
            Fault::Garble(n) => (&mut self.garble, n),
        };
        *slot = slot.saturating_add(n);
    }

    /// Uses one error or busy answer, if any is due (errors first).
    pub fn take_reject(&mut self) -> Option<RejectKind> {
        if take(&mut self.error) {
            Some(RejectKind::Error)
        } else if take(&mut self.busy) {
            Some(RejectKind::Busy)
        } else {
            None
        }
    }

    /// For a send: uses one send-only error or busy answer if any is due (errors first),
    /// else one of any command's.
    pub fn take_send_reject(&mut self) -> Option<RejectKind> {
        if take(&mut self.send_error) {
            Some(RejectKind::Error)
        } else if take(&mut self.send_busy) {
            Some(RejectKind::Busy)
        } else {
            self.take_reject()
        }
    }

    pub fn take_garble(&mut self) -> bool {
        take(&mut self.garble)
    }
}

fn take(counter: &mut u32) -> bool {
    if *counter > 0 {
        *counter -= 1;
        true
    } else {
        false
    }
}

/// What a modem side may do in response to anything: write to its host, put packets on
/// the water, use up faults.
pub struct SideContext<'a> {
    /// Emulator seconds.
    pub now_s: f64,
    pub to_host: &'a mut Vec<u8>,
    pub transmit: &'a mut Vec<AirPacket>,
    pub faults: &'a mut Faults,
}

/// The modem side of one host protocol, for one emulated modem.
pub trait ModemSide: Send {
    /// The modem's current acoustic address (the host may change it).
    fn address(&self) -> Address;
    fn host_input(&mut self, bytes: &[u8], cx: &mut SideContext<'_>);
    /// A new host connected (after none or another one).
    fn host_connected(&mut self, _cx: &mut SideContext<'_>) {}
    /// When `on_timer` is next due, emulator seconds.
    fn timer(&self) -> Option<f64> {
        None
    }
    fn on_timer(&mut self, _cx: &mut SideContext<'_>) {}
    fn transmit_started(
        &mut self,
        _packet: &AirPacket,
        _airtime_s: f64,
        _cx: &mut SideContext<'_>,
    ) {
    }
    fn transmit_ended(&mut self, _packet: &AirPacket, _cx: &mut SideContext<'_>) {}
    /// A packet for this modem (addressed to it, or broadcast) was received.
    fn received(&mut self, packet: &AirPacket, arrival: &Arrival, cx: &mut SideContext<'_>);
    /// A packet for this modem was heard and not decoded.
    fn reception_failed(
        &mut self,
        _packet: &AirPacket,
        _quality: Option<&ChannelQuality>,
        _cx: &mut SideContext<'_>,
    ) {
    }
    /// The fate of an acknowledged packet this modem sent.
    fn ack_result(&mut self, packet: &AirPacket, delivered: bool, cx: &mut SideContext<'_>);
}

/// Settings of the emulated world.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldConfig {
    /// How long after the end of a transmission its acknowledgement may arrive (emulator
    /// seconds): long enough for the round trip at the longest range.
    pub ack_wait_s: f64,
    /// Packets a modem may hold waiting for the water.
    pub queue_limit: usize,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            ack_wait_s: 6.0,
            queue_limit: 16,
        }
    }
}

/// Counts of one directed link's data packets, for the addressed receivers.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct LinkTally {
    pub sent: u64,
    pub delivered: u64,
    pub lost: BTreeMap<LossReason, u64>,
}

/// What the emulator did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct EmulatorStats {
    /// Packets put on the water per modem (acknowledgements and retries included).
    pub transmitted: Vec<u64>,
    pub acks_sent: u64,
    pub acks_delivered: u64,
    pub ack_timeouts: u64,
    pub retries: u64,
    pub duplicated: u64,
    pub corrupted: u64,
    /// Host connections accepted per modem.
    pub connections: Vec<u64>,
    /// Per (sender, receiver) modem index.
    pub links: BTreeMap<(usize, usize), LinkTally>,
}

/// An emulator time with a total order (times are finite by construction).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Time(f64);

impl Eq for Time {}
impl PartialOrd for Time {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Time {
    fn cmp(&self, other: &Self) -> Ordering {
        self.0.total_cmp(&other.0)
    }
}

#[derive(Debug, Clone)]
enum Event {
    TransmitEnd {
        modem: usize,
        packet: AirPacket,
    },
    ReceptionEnd {
        reception: Reception,
        arrival: Arrival,
        packet: AirPacket,
    },
    HeardLost {
        to: usize,
        quality: Option<ChannelQuality>,
        packet: AirPacket,
    },
    AckDeadline {
        modem: usize,
        packet: u64,
    },
}

#[derive(Debug)]
struct Scheduled {
    at: Time,
    seq: u64,
    event: Event,
}

impl PartialEq for Scheduled {
    fn eq(&self, other: &Self) -> bool {
        (self.at, self.seq) == (other.at, other.seq)
    }
}
impl Eq for Scheduled {}
impl PartialOrd for Scheduled {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Scheduled {
    // Earliest first out of the max-heap; ties in the order scheduled.
    fn cmp(&self, other: &Self) -> Ordering {
        (other.at, other.seq).cmp(&(self.at, self.seq))
    }
}

struct Slot {
    side: Box<dyn ModemSide>,
    queue: VecDeque<AirPacket>,
    on_air: bool,
    faults: Faults,
    host_connected: bool,
    to_host: Vec<u8>,
    awaiting_ack: HashMap<u64, AirPacket>,
}

/// The emulator without I/O: modems, medium, and a schedule of events in emulator seconds.
pub struct EmulatorCore {
    slots: Vec<Slot>,
    medium: Box<dyn Medium>,
    positions: Positions,
    schedule: BinaryHeap<Scheduled>,
    seq: u64,
    next_packet: u64,
    config: WorldConfig,
    stats: EmulatorStats,
}

impl EmulatorCore {
    /// One modem per side, modem `i` at `positions[i]`.
    pub fn new(
        sides: Vec<Box<dyn ModemSide>>,
        medium: Box<dyn Medium>,
        positions: Positions,
        config: WorldConfig,
    ) -> Self {
        let n = sides.len();
        let slots = sides
            .into_iter()
            .map(|side| Slot {
                side,
                queue: VecDeque::new(),
                on_air: false,
                faults: Faults::default(),
                host_connected: false,
                to_host: Vec::new(),
                awaiting_ack: HashMap::new(),
            })
            .collect();
        Self {
            slots,
            medium,
            positions,
            schedule: BinaryHeap::new(),
            seq: 0,
            next_packet: 0,
            config,
            stats: EmulatorStats {
                transmitted: vec![0; n],
                connections: vec![0; n],
                ..EmulatorStats::default()
            },
        }
    }

    pub fn modems(&self) -> usize {
        self.slots.len()
    }

    pub fn address(&self, modem: usize) -> Option<Address> {
        self.slots.get(modem).map(|s| s.side.address())
    }

    pub fn stats(&self) -> &EmulatorStats {
        &self.stats
    }

    pub fn inject(&mut self, modem: usize, fault: Fault) {
        if let Some(slot) = self.slots.get_mut(modem) {
            slot.faults.add(fault);
        }
    }

    pub fn faults(&self, modem: usize) -> Option<Faults> {
        self.slots.get(modem).map(|s| s.faults)
    }

    /// Runs `f` on modem `modem`'s side with a context, then starts what it queued.
    fn with_side(
        &mut self,
        modem: usize,
        now_s: f64,
        f: impl FnOnce(&mut dyn ModemSide, &mut SideContext<'_>),
    ) {
        let Some(slot) = self.slots.get_mut(modem) else {
            return;
        };
        let mut transmit = Vec::new();
        let mut cx = SideContext {
            now_s,
            to_host: &mut slot.to_host,
            transmit: &mut transmit,
            faults: &mut slot.faults,
        };
        f(slot.side.as_mut(), &mut cx);
        if !slot.host_connected {
            // No host to hear it: a modem with no client writes into the void.
            slot.to_host.clear();
        }
        for mut packet in transmit {
            if slot.queue.len() >= self.config.queue_limit {
                tracing::debug!("emulated modem {modem}: queue full, packet dropped");
                continue;
            }
            self.next_packet += 1;
            packet.id = self.next_packet;
            slot.queue.push_back(packet);
        }
        self.try_transmit(modem, now_s);
    }

    pub fn host_connected(&mut self, modem: usize, now_s: f64) {
        if let Some(slot) = self.slots.get_mut(modem) {
            slot.host_connected = true;
            slot.to_host.clear();
            self.stats.connections[modem] += 1;
        }
        self.with_side(modem, now_s, |side, cx| side.host_connected(cx));
    }

    pub fn host_disconnected(&mut self, modem: usize) {
        if let Some(slot) = self.slots.get_mut(modem) {
            slot.host_connected = false;
            slot.to_host.clear();
        }
    }

    pub fn host_input(&mut self, modem: usize, bytes: &[u8], now_s: f64) {
        self.with_side(modem, now_s, |side, cx| side.host_input(bytes, cx));
    }

    /// Bytes for modem `modem`'s host since the last call.
    pub fn take_output(&mut self, modem: usize) -> Vec<u8> {
        self.slots
            .get_mut(modem)
            .map(|s| std::mem::take(&mut s.to_host))
            .unwrap_or_default()
    }

    /// When `handle_timeout` is next due, emulator seconds.
    pub fn poll_timeout(&self) -> Option<f64> {
        let event = self.schedule.peek().map(|s| s.at.0);
        let timers = self.slots.iter().filter_map(|s| s.side.timer());
        event.into_iter().chain(timers).min_by(f64::total_cmp)
    }

    /// Runs everything due at or before `now_s`, in time order.
    pub fn handle_timeout(&mut self, now_s: f64) {
        loop {
            let next_event = self.schedule.peek().map(|s| s.at.0);
            let next_timer = (0..self.slots.len())
                .filter_map(|m| self.slots[m].side.timer().map(|t| (t, m)))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            match (next_event, next_timer) {
                (Some(e), timer) if e <= now_s && timer.is_none_or(|(t, _)| e <= t) => {
                    if let Some(s) = self.schedule.pop() {
                        self.run(s.at.0, s.event);
                    }
                }
                (_, Some((t, modem))) if t <= now_s => {
                    self.with_side(modem, t, |side, cx| side.on_timer(cx));
                }
                _ => break,
            }
        }
    }

    fn schedule(&mut self, at_s: f64, event: Event) {
        self.seq += 1;
        self.schedule.push(Scheduled {
            at: Time(at_s),
            seq: self.seq,
            event,
        });
    }

    fn index_of(&self, address: Address) -> Option<usize> {
        self.slots.iter().position(|s| s.side.address() == address)
    }

    fn try_transmit(&mut self, modem: usize, now_s: f64) {
        let Some(slot) = self.slots.get_mut(modem) else {
            return;
        };
        if slot.on_air {
            return;
        }
        let Some(packet) = slot.queue.pop_front() else {
            return;
        };
        slot.on_air = true;
        self.stats.transmitted[modem] += 1;
        let to = match packet.destination {
            Destination::Broadcast => None,
            Destination::Unicast(a) => self.index_of(a),
        };
        let kind = match packet.kind {
            PacketKind::Ack { .. } => TransmissionKind::Ack,
            _ => TransmissionKind::Data,
        };
        let tx = Transmission {
            from: modem,
            to,
            bytes: packet.bytes(),
            start_s: now_s,
            kind,
        };
        let decision = self.medium.transmit(&tx, &self.positions.snapshot());
        let airtime_s = decision.airtime_s.max(0.0);
        let mut started = Vec::new();
        {
            let slot = &mut self.slots[modem];
            let mut cx = SideContext {
                now_s,
                to_host: &mut slot.to_host,
                transmit: &mut started,
                faults: &mut slot.faults,
            };
            slot.side.transmit_started(&packet, airtime_s, &mut cx);
        }
        for reception in decision.receptions {
            let Some(receiver) = self.slots.get(reception.to) else {
                continue;
            };
            let addressed = packet.destination.includes(receiver.side.address());
            let counted = addressed && kind == TransmissionKind::Data;
            if counted {
                self.stats
                    .links
                    .entry((modem, reception.to))
                    .or_default()
                    .sent += 1;
            }
            match reception.outcome {
                Outcome::Arrives {
                    start_s,
                    end_s,
                    quality,
                } => {
                    let arrival = Arrival {
                        start_s,
                        end_s,
                        quality,
                    };
                    self.schedule(
                        end_s.max(now_s),
                        Event::ReceptionEnd {
                            reception,
                            arrival,
                            packet: packet.clone(),
                        },
                    );
                }
                Outcome::Lost {
                    reason,
                    at_s,
                    quality,
                } => {
                    if counted {
                        self.count_loss(modem, reception.to, reason);
                    }
                    if addressed && reason.heard() {
                        self.schedule(
                            at_s.max(now_s),
                            Event::HeardLost {
                                to: reception.to,
                                quality,
                                packet: packet.clone(),
                            },
                        );
                    }
                }
            }
        }
        self.schedule(now_s + airtime_s, Event::TransmitEnd { modem, packet });
    }

    fn count_loss(&mut self, from: usize, to: usize, reason: LossReason) {
        *self
            .stats
            .links
            .entry((from, to))
            .or_default()
            .lost
            .entry(reason)
            .or_default() += 1;
    }

    fn run(&mut self, now_s: f64, event: Event) {
        match event {
            Event::TransmitEnd { modem, packet } => {
                self.slots[modem].on_air = false;
                if packet.ack_requested && !matches!(packet.kind, PacketKind::Ack { .. }) {
                    let id = packet.id;
                    self.slots[modem].awaiting_ack.insert(id, packet.clone());
                    self.schedule(
                        now_s + self.config.ack_wait_s,
                        Event::AckDeadline { modem, packet: id },
                    );
                }
                self.with_side(modem, now_s, |side, cx| side.transmit_ended(&packet, cx));
            }
            Event::ReceptionEnd {
                reception,
                arrival,
                packet,
            } => self.reception_end(now_s, reception, arrival, packet),
            Event::HeardLost {
                to,
                quality,
                packet,
            } => {
                self.with_side(to, now_s, |side, cx| {
                    side.reception_failed(&packet, quality.as_ref(), cx)
                });
            }
            Event::AckDeadline { modem, packet } => {
                let Some(original) = self.slots[modem].awaiting_ack.remove(&packet) else {
                    return;
                };
                if original.retries > 0 {
                    self.stats.retries += 1;
                    let mut again = original;
                    again.retries -= 1;
                    self.slots[modem].queue.push_front(again);
                    self.try_transmit(modem, now_s);
                } else {
                    self.stats.ack_timeouts += 1;
                    self.with_side(modem, now_s, |side, cx| {
                        side.ack_result(&original, false, cx)
                    });
                }
            }
        }
    }

    fn reception_end(
        &mut self,
        now_s: f64,
        reception: Reception,
        arrival: Arrival,
        packet: AirPacket,
    ) {
        let to = reception.to;
        let Some(receiver) = self.slots.get(to) else {
            return;
        };
        let addressed = packet.destination.includes(receiver.side.address());
        let is_ack = matches!(packet.kind, PacketKind::Ack { .. });
        if let Some(reason) = self.medium.settle(&reception) {
            if addressed && !is_ack {
                self.count_loss(reception.from, to, reason);
            }
            if addressed && reason.heard() && !is_ack {
                self.with_side(to, now_s, |side, cx| {
                    side.reception_failed(&packet, Some(&arrival.quality), cx)
                });
            }
            return;
        }
        if !addressed {
            return;
        }
        if let PacketKind::Ack { of, .. } = packet.kind {
            if let Some(original) = self.slots[to].awaiting_ack.remove(&of) {
                self.stats.acks_delivered += 1;
                self.with_side(to, now_s, |side, cx| side.ack_result(&original, true, cx));
            }
            return;
        }
        self.stats
            .links
            .entry((reception.from, to))
            .or_default()
            .delivered += 1;
        let mut delivered = packet.clone();
        if take(&mut self.slots[to].faults.corrupt) {
            self.stats.corrupted += 1;
            for frame in &mut delivered.frames {
                for b in frame.iter_mut() {
                    *b = !*b;
                }
            }
        }
        let twice = take(&mut self.slots[to].faults.duplicate);
        self.with_side(to, now_s, |side, cx| {
            side.received(&delivered, &arrival, cx);
            if twice {
                side.received(&delivered, &arrival, cx);
            }
        });
        if twice {
            self.stats.duplicated += 1;
        }
        if packet.ack_requested {
            if let Destination::Unicast(_) = packet.destination {
                self.next_packet += 1;
                let ack = AirPacket {
                    id: self.next_packet,
                    source: self.slots[to].side.address(),
                    destination: Destination::Unicast(packet.source),
                    ack_requested: false,
                    kind: PacketKind::Ack {
                        of: packet.id,
                        frames: packet.frames.len(),
                    },
                    frames: Vec::new(),
                    retries: 0,
                };
                self.stats.acks_sent += 1;
                self.slots[to].queue.push_front(ack);
                self.try_transmit(to, now_s);
            }
        }
    }
}

#[cfg(test)]
mod tests;
