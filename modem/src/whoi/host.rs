//! The host side of the WHOI Micro-Modem NMEA interface: a sans-IO `Driver` that writes
//! one command at a time and waits for its echo (resending after a timeout, as Goby's
//! `MMDriver`), sets the modem's address at start (`$CCCFG,SRC` and `$CCCFQ,SRC`), sends
//! data by the Micro-Modem 1 cycle (`$CCCYC`, answering each `$CADRQ` with `$CCTXD`,
//! frames of the configured rate) or the Micro-Modem 2 flexible data packet (`$CCTDP`),
//! collects `$CAACK`s, and reassembles received packets (`$CACYC` then `$CARXD` per frame,
//! or `$CARDP`), dropping those with a bad frame (`$CAMSG,BAD_CRC`).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::wire::{
    rate_frames, HostSentence, LineReader, ModemSentence, NmeaError, Sentence, BROADCAST,
    FDP_MAX_BYTES, MAX_ADDRESS,
};
use crate::driver::{
    Address, Counters, Destination, Driver, DriverEvent, FrameRules, Input, LinkQuality, ModemInfo,
    ModemState, Outbox, OutgoingFrame, Protocol, ReceivedFrame, RejectKind, SendError, SendFate,
    SendId, Transmit,
};

/// How data goes on the water.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataMode {
    /// Micro-Modem 1 cycle: `$CCCYC`, `$CADRQ`, `$CCTXD`; acknowledged per frame.
    Cycle,
    /// Micro-Modem 2 flexible data packet: `$CCTDP`; the firmware does not acknowledge.
    Flexible,
}

/// Settings of the WHOI host driver.
#[derive(Debug, Clone, PartialEq)]
pub struct HostConfig {
    /// Set with `$CCCFG,SRC` at start, 1..=127.
    pub local_address: Address,
    /// Micro-Modem rate 0-6 (bytes per frame x frames: 32x1, 64x3, 64x3, 256x2, 256x2,
    /// 256x8, 32x6).
    pub rate: u8,
    pub data_mode: DataMode,
    /// How long a command waits for its echo before it is written again.
    pub echo_timeout: Duration,
    /// Writes of one command before it is given up.
    pub attempts: u32,
    /// How long a cycle may take from its echo to the end of its transmission.
    pub transmit_timeout: Duration,
    /// How long after its transmission an acknowledged packet may wait for its `$CAACK`s.
    pub ack_timeout: Duration,
    /// How long a received packet may wait for its next frame.
    pub receive_timeout: Duration,
    pub queue_limit: usize,
}

impl HostConfig {
    pub fn new(local_address: Address) -> Self {
        Self {
            local_address,
            rate: 1,
            data_mode: DataMode::Cycle,
            echo_timeout: Duration::from_secs(3),
            attempts: 3,
            transmit_timeout: Duration::from_secs(60),
            ack_timeout: Duration::from_secs(30),
            receive_timeout: Duration::from_secs(30),
            queue_limit: 16,
        }
    }

    /// The largest payload: all frames of the rate, or a flexible data packet.
    pub fn max_payload(&self) -> usize {
        match self.data_mode {
            DataMode::Cycle => rate_frames(self.rate).map_or(0, |(bytes, frames)| bytes * frames),
            DataMode::Flexible => FDP_MAX_BYTES,
        }
    }

    pub fn rules(&self) -> FrameRules {
        FrameRules {
            max_payload: self.max_payload(),
            min_address: 1,
            max_address: MAX_ADDRESS,
            ack_supported: self.data_mode == DataMode::Cycle,
        }
    }
}

/// What the command in flight waits for.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Echo {
    /// The same sentence id from the modem.
    Id(String),
    /// `$CACFG,<param>,<value>` (the echo of `$CCCFG`).
    Cfg { param: String, value: String },
    /// `$CACFG,<param>,...` (the answer to `$CCCFQ`).
    CfgOf(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    SetAddress,
    ReadAddress,
}

#[derive(Debug)]
enum Job {
    Start(Step),
    Send {
        id: SendId,
        frame: OutgoingFrame,
    },
    /// The data of frame `frame` (1-based) of the cycle, answering `$CADRQ`.
    Data {
        frame: u8,
    },
    /// No data, answering a `$CADRQ` of no cycle of ours (so that the modem stops asking).
    Blank {
        src: Address,
        dst: Address,
        ack: bool,
    },
}

#[derive(Debug)]
struct InFlight {
    job: Job,
    bytes: Vec<u8>,
    echo: Echo,
    deadline: Instant,
    writes: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// The cycle's echo came; the modem asks for frames and transmits.
    Transmitting,
    /// Transmitted; waiting for `$CAACK` of every frame.
    AwaitingAck,
}

#[derive(Debug)]
struct Cycle {
    id: SendId,
    destination: Address,
    ack: bool,
    frames: Vec<Vec<u8>>,
    acked: Vec<bool>,
    stage: Stage,
    deadline: Instant,
}

#[derive(Debug)]
struct Reassembly {
    src: Address,
    dst: Address,
    ack: bool,
    frames: Vec<Option<Vec<u8>>>,
    failed: bool,
    deadline: Instant,
}

/// The WHOI Micro-Modem host driver.
#[derive(Debug)]
pub struct HostDriver {
    config: HostConfig,
    lines: LineReader,
    out: Outbox,
    state: ModemState,
    info: ModemInfo,
    queue: VecDeque<Job>,
    in_flight: Option<InFlight>,
    cycle: Option<Cycle>,
    rx: Option<Reassembly>,
}

fn destination(address: Address) -> Destination {
    if address == BROADCAST {
        Destination::Broadcast
    } else {
        Destination::Unicast(address)
    }
}

impl HostDriver {
    pub fn new(config: HostConfig) -> Self {
        Self {
            config,
            lines: LineReader::default(),
            out: Outbox::default(),
            state: ModemState::Disconnected,
            info: ModemInfo::default(),
            queue: VecDeque::new(),
            in_flight: None,
            cycle: None,
            rx: None,
        }
    }

    pub fn config(&self) -> &HostConfig {
        &self.config
    }

    fn set_state(&mut self, state: ModemState) {
        if self.state != state {
            self.state = state.clone();
            self.out.events.push_back(DriverEvent::State(state));
        }
    }

    fn sends_queued(&self) -> usize {
        self.queue
            .iter()
            .filter(|j| matches!(j, Job::Send { .. }))
            .count()
    }

    fn me(&self) -> Address {
        self.config.local_address
    }

    /// Writes the next command when none waits for its echo. A new data packet waits for
    /// the one before it to be done (frame numbers restart with every cycle).
    fn pump(&mut self, now: Instant) {
        if self.in_flight.is_some()
            || matches!(
                self.state,
                ModemState::Disconnected | ModemState::Unresponsive { .. }
            )
        {
            return;
        }
        let next = match self.queue.front() {
            Some(Job::Send { .. }) if self.cycle.is_some() => {
                // Frames of the cycle in progress go first; sends wait.
                self.queue
                    .iter()
                    .position(|j| matches!(j, Job::Data { .. }))
            }
            Some(_) => Some(0),
            None => None,
        };
        let Some(job) = next.and_then(|i| self.queue.remove(i)) else {
            return;
        };
        let (sentence, echo) = match &job {
            Job::Start(Step::SetAddress) => {
                let value = self.me().to_string();
                (
                    HostSentence::Cfg {
                        param: "SRC".into(),
                        value: value.clone(),
                    },
                    Echo::Cfg {
                        param: "SRC".into(),
                        value,
                    },
                )
            }
            Job::Start(Step::ReadAddress) => (
                HostSentence::Cfq {
                    param: "SRC".into(),
                },
                Echo::CfgOf("SRC".into()),
            ),
            Job::Send { frame, .. } => {
                let dst = match frame.destination {
                    Destination::Broadcast => BROADCAST,
                    Destination::Unicast(a) => a,
                };
                match self.config.data_mode {
                    DataMode::Cycle => {
                        let frames = self.split(&frame.payload).len();
                        (
                            HostSentence::Cyc {
                                src: self.me(),
                                dst,
                                rate: self.config.rate,
                                ack: frame.ack,
                                frames: u8::try_from(frames).unwrap_or(u8::MAX),
                            },
                            Echo::Id("CYC".into()),
                        )
                    }
                    DataMode::Flexible => (
                        HostSentence::Tdp {
                            dst,
                            rate: self.config.rate,
                            ack: false,
                            data: frame.payload.clone(),
                        },
                        Echo::Id("TDP".into()),
                    ),
                }
            }
            Job::Blank { src, dst, ack } => (
                HostSentence::Txd {
                    src: *src,
                    dst: *dst,
                    ack: *ack,
                    data: Vec::new(),
                },
                Echo::Id("TXD".into()),
            ),
            Job::Data { frame } => {
                let Some(cycle) = &self.cycle else {
                    return;
                };
                let data = cycle
                    .frames
                    .get(usize::from(*frame).wrapping_sub(1))
                    .cloned()
                    .unwrap_or_default();
                (
                    HostSentence::Txd {
                        src: self.me(),
                        dst: cycle.destination,
                        ack: cycle.ack,
                        data,
                    },
                    Echo::Id("TXD".into()),
                )
            }
        };
        let bytes = sentence.to_sentence().encode();
        self.out.write(bytes.clone());
        self.in_flight = Some(InFlight {
            job,
            bytes,
            echo,
            deadline: crate::driver::after(now, self.config.echo_timeout),
            writes: 1,
        });
    }

    fn split(&self, payload: &[u8]) -> Vec<Vec<u8>> {
        let (bytes, _) = rate_frames(self.config.rate).unwrap_or((32, 1));
        payload.chunks(bytes.max(1)).map(<[u8]>::to_vec).collect()
    }

    /// The command in flight got its echo (or its answer).
    fn echoed(&mut self, answer: Option<&str>, now: Instant) {
        let Some(flight) = self.in_flight.take() else {
            return;
        };
        match flight.job {
            Job::Start(Step::SetAddress) => self.start_step_done(),
            Job::Start(Step::ReadAddress) => {
                match answer.and_then(|v| v.trim().parse::<Address>().ok()) {
                    Some(a) if a == self.me() => {
                        self.info.address = Some(a);
                        self.start_step_done();
                    }
                    Some(a) => {
                        self.info.address = Some(a);
                        let reason = format!("the modem kept address {a}, not {}", self.me());
                        self.set_state(ModemState::Unresponsive { reason });
                    }
                    None => {
                        let got = match &answer {
                            None => "no value".to_string(),
                            Some(v) => format!("{v:?}"),
                        };
                        let reason = format!(
                            "sent $CCCFQ,SRC (read the modem's address), got $CACFG,SRC with \
                             {got}; expected the address it was given, {} (0..={MAX_ADDRESS})",
                            self.me()
                        );
                        self.set_state(ModemState::Unresponsive { reason });
                    }
                }
            }
            Job::Send { id, frame } => {
                self.out.accepted(id);
                match self.config.data_mode {
                    DataMode::Cycle => {
                        let frames = self.split(&frame.payload);
                        let destination = match frame.destination {
                            Destination::Broadcast => BROADCAST,
                            Destination::Unicast(a) => a,
                        };
                        self.cycle = Some(Cycle {
                            id,
                            destination,
                            ack: frame.ack,
                            acked: vec![false; frames.len()],
                            frames,
                            stage: Stage::Transmitting,
                            deadline: crate::driver::after(now, self.config.transmit_timeout),
                        });
                    }
                    DataMode::Flexible => {
                        // Done when the modem reports the transmission's end.
                        self.cycle = Some(Cycle {
                            id,
                            destination: 0,
                            ack: false,
                            frames: vec![frame.payload],
                            acked: Vec::new(),
                            stage: Stage::Transmitting,
                            deadline: crate::driver::after(now, self.config.transmit_timeout),
                        });
                    }
                }
            }
            Job::Data { .. } | Job::Blank { .. } => {}
        }
    }

    fn start_step_done(&mut self) {
        let more = self.queue.iter().any(|j| matches!(j, Job::Start(_)));
        if !more && self.state == ModemState::Starting {
            self.set_state(ModemState::Ready);
        }
    }

    /// The command in flight failed for good.
    fn command_failed(&mut self, flight: InFlight, fate: SendFate, reason: String) {
        match flight.job {
            Job::Start(_) => self.set_state(ModemState::Unresponsive { reason }),
            Job::Send { id, .. } => self.out.finish(id, fate),
            Job::Data { .. } => {
                if let Some(cycle) = self.cycle.take() {
                    self.out.finish(cycle.id, fate);
                }
            }
            Job::Blank { .. } => {}
        }
    }

    fn enqueue_start(&mut self) {
        self.queue
            .retain(|j| !matches!(j, Job::Start(_) | Job::Data { .. } | Job::Blank { .. }));
        self.queue.push_front(Job::Start(Step::ReadAddress));
        self.queue.push_front(Job::Start(Step::SetAddress));
    }

    fn sentence(&mut self, sentence: Sentence, now: Instant) {
        let parsed = match ModemSentence::from_sentence(&sentence) {
            Ok(p) => p,
            Err(why) => {
                tracing::debug!("whoi: {why}");
                self.out.counters.malformed += 1;
                return;
            }
        };
        // Echo matching first: any sentence may be the answer to the command in flight.
        if let Some(flight) = &self.in_flight {
            let matches = match (&flight.echo, &parsed) {
                (Echo::Cfg { param, value }, ModemSentence::Cfg { param: p, value: v }) => {
                    p == param && v == value
                }
                (Echo::CfgOf(param), ModemSentence::Cfg { param: p, .. }) => p == param,
                // A cycle heard from another modem is no echo of ours.
                (Echo::Id(id), ModemSentence::Cyc { src, .. }) => id == "CYC" && *src == self.me(),
                (Echo::Id(id), _) => *id == sentence.id,
                _ => false,
            };
            if matches {
                let answer = match &parsed {
                    ModemSentence::Cfg { value, .. } => Some(value.clone()),
                    _ => None,
                };
                self.echoed(answer.as_deref(), now);
                return;
            }
        }
        match parsed {
            ModemSentence::Rev { kind, version, .. } => {
                if kind == "INIT" {
                    self.rebooted();
                } else if kind == "AUV" && !version.is_empty() {
                    self.info.revision = Some(version);
                    self.out.counters.notifications += 1;
                } else {
                    self.out.counters.notifications += 1;
                }
            }
            ModemSentence::Err { module, text, .. } => {
                self.out.counters.modem_errors += 1;
                if module == "NMEA" {
                    // The modem refused the command in flight (as Goby reads it).
                    if let Some(flight) = self.in_flight.take() {
                        let fate = SendFate::Rejected {
                            kind: RejectKind::Error,
                            reason: text.clone(),
                        };
                        self.command_failed(flight, fate, format!("$CAERR: {text}"));
                    }
                } else if self
                    .cycle
                    .as_ref()
                    .is_some_and(|c| c.stage == Stage::Transmitting)
                {
                    if let Some(cycle) = self.cycle.take() {
                        let fate = SendFate::Rejected {
                            kind: RejectKind::Error,
                            reason: format!("{module}: {text}"),
                        };
                        self.out.finish(cycle.id, fate);
                    }
                }
            }
            ModemSentence::Msg { kind, .. } => match kind.as_str() {
                "BAD_CRC" | "Bad CRC" => {
                    self.out.counters.bad_crc += 1;
                    if let Some(rx) = &mut self.rx {
                        rx.failed = true;
                        if let Some(slot) = rx.frames.iter_mut().find(|f| f.is_none()) {
                            *slot = Some(Vec::new());
                        }
                    }
                    self.finish_rx();
                }
                "PACKET_TIMEOUT" => {
                    self.out.counters.packet_timeouts += 1;
                    self.rx = None;
                }
                _ => self.out.counters.notifications += 1,
            },
            ModemSentence::Drq {
                src,
                dst,
                ack,
                frame,
                ..
            } => {
                if self.cycle.is_some() {
                    self.queue.push_front(Job::Data { frame });
                } else {
                    // A request for data we do not have: answer blank, as Goby does.
                    self.out.counters.unexpected += 1;
                    self.queue.push_front(Job::Blank { src, dst, ack });
                }
            }
            ModemSentence::TxEnd(_) => self.transmitted(now),
            ModemSentence::Cyc {
                src,
                dst,
                ack,
                frames,
                ..
            } if src != self.me() => {
                if self.rx.is_some() {
                    self.out.counters.packet_timeouts += 1;
                }
                self.rx = Some(Reassembly {
                    src,
                    dst,
                    ack,
                    frames: vec![None; usize::from(frames.max(1))],
                    failed: false,
                    deadline: crate::driver::after(now, self.config.receive_timeout),
                });
            }
            ModemSentence::Rxd {
                src,
                dst,
                ack,
                frame,
                data,
            } => self.rxd(src, dst, ack, frame, data, now),
            ModemSentence::Ack { src, dst, frame } => self.ack(src, dst, frame),
            ModemSentence::Rdp {
                src,
                dst,
                ack,
                frames,
                ..
            } => {
                if frames.is_empty() || frames.iter().any(|f| !f.crc_ok) {
                    self.out.counters.bad_crc += 1;
                } else {
                    let payload = frames.into_iter().flat_map(|f| f.data).collect();
                    self.out.received(ReceivedFrame {
                        source: src,
                        destination: destination(dst),
                        payload,
                        ack_requested: ack,
                        quality: LinkQuality::default(),
                    });
                }
            }
            _ => self.out.counters.notifications += 1,
        }
    }

    fn rxd(
        &mut self,
        src: Address,
        dst: Address,
        ack: bool,
        frame: u8,
        data: Vec<u8>,
        now: Instant,
    ) {
        let rx = self.rx.get_or_insert_with(|| Reassembly {
            // No $CACYC announced it: a packet of as many frames as this one's number.
            src,
            dst,
            ack,
            frames: vec![None; usize::from(frame.max(1))],
            failed: false,
            deadline: crate::driver::after(now, self.config.receive_timeout),
        });
        let index = usize::from(frame).wrapping_sub(1);
        if rx.src != src || index >= rx.frames.len() {
            self.out.counters.unexpected += 1;
            return;
        }
        rx.frames[index] = Some(data);
        self.finish_rx();
    }

    /// Passes on a packet whose frames are all in, or drops one with a bad frame.
    fn finish_rx(&mut self) {
        let Some(rx) = &self.rx else {
            return;
        };
        if rx.frames.iter().any(Option::is_none) {
            return;
        }
        let Some(rx) = self.rx.take() else {
            return;
        };
        if rx.failed {
            return;
        }
        let payload: Vec<u8> = rx.frames.into_iter().flatten().flatten().collect();
        if payload.is_empty() {
            // Blank frames only: a cycle with no data.
            self.out.counters.notifications += 1;
            return;
        }
        self.out.received(ReceivedFrame {
            source: rx.src,
            destination: destination(rx.dst),
            payload,
            ack_requested: rx.ack,
            quality: LinkQuality::default(),
        });
    }

    fn transmitted(&mut self, now: Instant) {
        let Some(cycle) = &mut self.cycle else {
            self.out.counters.notifications += 1;
            return;
        };
        if cycle.stage != Stage::Transmitting {
            return;
        }
        if cycle.ack {
            cycle.stage = Stage::AwaitingAck;
            cycle.deadline = crate::driver::after(now, self.config.ack_timeout);
        } else if let Some(cycle) = self.cycle.take() {
            self.out.finish(cycle.id, SendFate::Sent);
        }
    }

    fn ack(&mut self, src: Address, dst: Address, frame: u8) {
        let me = self.me();
        let Some(cycle) = &mut self.cycle else {
            self.out.counters.unexpected += 1;
            return;
        };
        let index = usize::from(frame).wrapping_sub(1);
        if dst != me || src != cycle.destination || index >= cycle.acked.len() {
            self.out.counters.unexpected += 1;
            return;
        }
        cycle.acked[index] = true;
        if cycle.acked.iter().all(|&a| a) {
            if let Some(cycle) = self.cycle.take() {
                self.out.finish(cycle.id, SendFate::Delivered);
            }
        }
    }

    fn rebooted(&mut self) {
        self.out.counters.reboots += 1;
        self.out.events.push_back(DriverEvent::Rebooted);
        self.lines.clear();
        if let Some(cycle) = self.cycle.take() {
            self.out.finish(cycle.id, SendFate::Canceled);
        }
        if let Some(flight) = self.in_flight.take() {
            match flight.job {
                // Written again after the start-up.
                Job::Send { id, frame } => self.queue.push_front(Job::Send { id, frame }),
                Job::Start(_) | Job::Data { .. } | Job::Blank { .. } => {}
            }
        }
        self.rx = None;
        self.enqueue_start();
        self.state = ModemState::Disconnected;
        self.set_state(ModemState::Starting);
    }

    fn line(&mut self, line: Vec<u8>, now: Instant) {
        // Line noise before the '$' is dropped and counted; the sentence is still read.
        let start = match line.iter().position(|&b| b == b'$') {
            Some(0) => 0,
            Some(i) => {
                self.out.counters.garbage += 1;
                i
            }
            None => {
                self.out.counters.garbage += 1;
                return;
            }
        };
        match Sentence::parse(&line[start..], true) {
            Ok(sentence) => self.sentence(sentence, now),
            Err(e) => {
                tracing::debug!("whoi: dropped {e:?}");
                let c = &mut self.out.counters;
                match e {
                    NmeaError::BadChecksum { .. } | NmeaError::NoChecksum => c.bad_checksum += 1,
                    NmeaError::Garbage(_) => c.garbage += 1,
                    NmeaError::Malformed(_) => c.malformed += 1,
                    NmeaError::Overlong(_) => c.overlong += 1,
                }
            }
        }
    }
}

impl Driver for HostDriver {
    fn protocol(&self) -> Protocol {
        Protocol::Whoi
    }

    fn local_address(&self) -> Address {
        self.config.local_address
    }

    fn rules(&self) -> FrameRules {
        self.config.rules()
    }

    fn start(&mut self, now: Instant) {
        self.lines.clear();
        self.in_flight = None;
        self.rx = None;
        if let Some(cycle) = self.cycle.take() {
            self.out.finish(cycle.id, SendFate::Canceled);
        }
        self.enqueue_start();
        self.state = ModemState::Disconnected;
        self.set_state(ModemState::Starting);
        self.pump(now);
    }

    fn send(&mut self, id: SendId, frame: OutgoingFrame, now: Instant) -> Result<(), SendError> {
        let queued = self.sends_queued();
        self.out.admit(
            &self.config.rules(),
            &frame,
            queued,
            self.config.queue_limit,
        )?;
        self.queue.push_back(Job::Send { id, frame });
        self.pump(now);
        Ok(())
    }

    fn handle_input(&mut self, input: Input<'_>, now: Instant) {
        let Input::Stream(bytes) = input else {
            self.out.counters.garbage += 1;
            return;
        };
        self.out.counters.bytes_in += bytes.len() as u64;
        self.lines.push(bytes);
        while let Some(line) = self.lines.next() {
            match line {
                Ok(line) => self.line(line, now),
                Err(_) => self.out.counters.overlong += 1,
            }
        }
        self.pump(now);
    }

    fn handle_timeout(&mut self, now: Instant) {
        if self.in_flight.as_ref().is_some_and(|f| f.deadline <= now) {
            if let Some(mut flight) = self.in_flight.take() {
                if flight.writes < self.config.attempts {
                    self.out.counters.resends += 1;
                    flight.writes += 1;
                    flight.deadline = crate::driver::after(now, self.config.echo_timeout);
                    self.out.write(flight.bytes.clone());
                    self.in_flight = Some(flight);
                } else {
                    let reason = format!(
                        "no echo of {} after {} writes",
                        String::from_utf8_lossy(&flight.bytes).trim_end(),
                        flight.writes
                    );
                    self.command_failed(flight, SendFate::TimedOut, reason);
                }
            }
        }
        if self.cycle.as_ref().is_some_and(|c| c.deadline <= now) {
            if let Some(cycle) = self.cycle.take() {
                self.queue.retain(|j| !matches!(j, Job::Data { .. }));
                self.out.finish(cycle.id, SendFate::TimedOut);
            }
        }
        if self.rx.as_ref().is_some_and(|r| r.deadline <= now) {
            self.rx = None;
            self.out.counters.packet_timeouts += 1;
        }
        self.pump(now);
    }

    fn poll_timeout(&self) -> Option<Instant> {
        [
            self.in_flight.as_ref().map(|f| f.deadline),
            self.cycle.as_ref().map(|c| c.deadline),
            self.rx.as_ref().map(|r| r.deadline),
        ]
        .into_iter()
        .flatten()
        .min()
    }

    fn poll_transmit(&mut self) -> Option<Transmit> {
        self.out.transmits.pop_front()
    }

    fn poll_event(&mut self) -> Option<DriverEvent> {
        self.out.events.pop_front()
    }

    fn link_lost(&mut self, _now: Instant) {
        self.lines.clear();
        let mut lost = Vec::new();
        if let Some(InFlight {
            job: Job::Send { id, .. },
            ..
        }) = self.in_flight.take()
        {
            lost.push(id);
        }
        if let Some(cycle) = self.cycle.take() {
            lost.push(cycle.id);
        }
        lost.extend(self.queue.drain(..).filter_map(|j| match j {
            Job::Send { id, .. } => Some(id),
            _ => None,
        }));
        for id in lost {
            self.out.finish(id, SendFate::LinkLost);
        }
        self.rx = None;
        self.out.transmits.clear();
        self.set_state(ModemState::Disconnected);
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
mod tests;
