//! The host side of the EvoLogics S2C AT interface: a sans-IO `Driver` that starts the
//! modem (local address, extended notifications, revision, status), sends instant messages
//! (`AT*SENDIM`) one command at a time, matches `DELIVEREDIM`/`FAILEDIM`/`CANCELEDIM` to
//! the oldest acknowledged send to that address, and passes on every received message.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::wire::{
    AckFlag, Command, ModemOutput, Notification, OutputParser, ParseError, Recv, RecvimLayout,
    Reply, SendKind,
};
use super::{BROADCAST, MAX_ADDRESS, MAX_IM_PAYLOAD};
use crate::driver::{
    Address, Counters, Destination, Driver, DriverEvent, FrameRules, Input, LinkQuality, ModemInfo,
    ModemState, Outbox, OutgoingFrame, Protocol, ReceivedFrame, RejectKind, SendError, SendFate,
    SendId, Transmit,
};

/// How the host ends a command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineEnd {
    /// `\n`: TCP.
    Lf,
    /// `\r`: serial.
    Cr,
    CrLf,
}

impl LineEnd {
    pub fn bytes(self) -> &'static [u8] {
        match self {
            LineEnd::Lf => b"\n",
            LineEnd::Cr => b"\r",
            LineEnd::CrLf => b"\r\n",
        }
    }
}

/// Settings of the EvoLogics host driver.
#[derive(Debug, Clone, PartialEq)]
pub struct HostConfig {
    /// Set with `AT!AL` at start, 1..=254.
    pub local_address: Address,
    /// The modem is in data mode: commands go as `+++AT<cmd>` and replies come framed.
    /// EvoLogics modems start in data mode; `false` for one switched to command mode.
    pub data_mode: bool,
    pub line_end: LineEnd,
    /// `None`: tell each `RECVIM`'s layout by where its `\r\n` falls.
    pub recvim_layout: Option<RecvimLayout>,
    /// Ask for `SENDSTART`/`SENDEND`/`RECVSTART`/`RECVEND`/`RECVFAILED` (`AT@ZX1`).
    pub extended_notifications: bool,
    /// How long the modem may take to answer a command.
    pub reply_timeout: Duration,
    /// How long after its `OK` an acknowledged message may wait for its fate.
    pub ack_timeout: Duration,
    /// Start-up commands are tried this many times before the modem is unresponsive.
    pub start_attempts: u32,
    /// Sends waiting to be written.
    pub queue_limit: usize,
}

impl HostConfig {
    pub fn new(local_address: Address) -> Self {
        Self {
            local_address,
            data_mode: true,
            line_end: LineEnd::Lf,
            recvim_layout: None,
            extended_notifications: true,
            reply_timeout: Duration::from_secs(3),
            ack_timeout: Duration::from_secs(30),
            start_attempts: 3,
            queue_limit: 16,
        }
    }

    pub fn rules(&self) -> FrameRules {
        FrameRules {
            max_payload: MAX_IM_PAYLOAD,
            min_address: 1,
            max_address: MAX_ADDRESS,
            ack_supported: true,
        }
    }
}

/// One step of the start-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    SetAddress,
    ReadAddress,
    Extended,
    Revision,
    Status,
}

impl Step {
    fn command(self, address: Address) -> Command {
        let at = |name: &str, params: String| Command::At {
            name: name.to_string(),
            params,
        };
        match self {
            Step::SetAddress => at("!AL", address.to_string()),
            Step::ReadAddress => at("?AL", String::new()),
            Step::Extended => at("@ZX", "1".to_string()),
            Step::Revision => at("I", "0".to_string()),
            Step::Status => at("?S", String::new()),
        }
    }

    /// A failure of this step makes the modem unusable.
    fn required(self) -> bool {
        matches!(self, Step::SetAddress | Step::ReadAddress)
    }
}

#[derive(Debug)]
enum Job {
    Start { step: Step, attempt: u32 },
    Send { id: SendId, frame: OutgoingFrame },
}

#[derive(Debug)]
struct InFlight {
    job: Job,
    /// The name a data-mode reply repeats.
    name: String,
    deadline: Instant,
}

#[derive(Debug)]
struct AckWait {
    id: SendId,
    destination: Address,
    deadline: Instant,
}

/// The EvoLogics S2C host driver.
#[derive(Debug)]
pub struct HostDriver {
    config: HostConfig,
    parser: OutputParser,
    out: Outbox,
    state: ModemState,
    info: ModemInfo,
    queue: VecDeque<Job>,
    in_flight: Option<InFlight>,
    awaiting_ack: VecDeque<AckWait>,
}

impl HostDriver {
    pub fn new(config: HostConfig) -> Self {
        Self {
            parser: OutputParser::new(config.data_mode, config.recvim_layout),
            config,
            out: Outbox::default(),
            state: ModemState::Disconnected,
            info: ModemInfo::default(),
            queue: VecDeque::new(),
            in_flight: None,
            awaiting_ack: VecDeque::new(),
        }
    }

    pub fn config(&self) -> &HostConfig {
        &self.config
    }

    /// The `RECVIM` layout the parser tries first (learned in auto mode).
    pub fn recvim_layout(&self) -> RecvimLayout {
        self.parser.preferred_layout()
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

    /// Writes the next command if none is waiting for its reply.
    fn pump(&mut self, now: Instant) {
        if self.in_flight.is_some()
            || matches!(
                self.state,
                ModemState::Disconnected | ModemState::Unresponsive { .. }
            )
        {
            return;
        }
        let Some(job) = self.queue.pop_front() else {
            return;
        };
        let command = match &job {
            Job::Start { step, .. } => step.command(self.config.local_address),
            Job::Send { frame, .. } => Command::Send {
                kind: SendKind::Im,
                pid: None,
                destination: match frame.destination {
                    Destination::Broadcast => BROADCAST,
                    Destination::Unicast(a) => a,
                },
                flag: Some(if frame.ack {
                    AckFlag::Ack
                } else {
                    AckFlag::Noack
                }),
                timestamp_us: None,
                payload: frame.payload.clone(),
            },
        };
        let bytes = command.to_bytes(self.config.data_mode, self.config.line_end.bytes());
        self.out.write(bytes);
        self.in_flight = Some(InFlight {
            job,
            name: command.name().to_string(),
            deadline: crate::driver::after(now, self.config.reply_timeout),
        });
    }

    fn reply(&mut self, command: Option<String>, reply: Reply, now: Instant) {
        let Some(flight) = self.in_flight.take() else {
            self.out.counters.unexpected += 1;
            return;
        };
        // Firmware may repeat the command's name alone or with its parameters.
        if command
            .as_ref()
            .is_some_and(|c| !(c.starts_with(&flight.name) || flight.name.starts_with(c.as_str())))
        {
            // A framed reply to some other command: not ours.
            self.out.counters.unexpected += 1;
            self.in_flight = Some(flight);
            return;
        }
        match flight.job {
            Job::Start { step, attempt } => self.start_reply(step, attempt, reply, flight.name),
            Job::Send { id, frame } => match reply {
                Reply::Ok => {
                    self.out.accepted(id);
                    if frame.ack {
                        if let Destination::Unicast(destination) = frame.destination {
                            self.awaiting_ack.push_back(AckWait {
                                id,
                                destination,
                                deadline: crate::driver::after(now, self.config.ack_timeout),
                            });
                        }
                    } else {
                        self.out.finish(id, SendFate::Sent);
                    }
                }
                Reply::Error(reason) => self.out.finish(
                    id,
                    SendFate::Rejected {
                        kind: RejectKind::Error,
                        reason,
                    },
                ),
                Reply::Busy(reason) => self.out.finish(
                    id,
                    SendFate::Rejected {
                        kind: RejectKind::Busy,
                        reason,
                    },
                ),
                Reply::Value(_) => {
                    // `AT*SENDIM` answers OK, ERROR or BUSY; anything else is noise.
                    self.out.counters.unexpected += 1;
                    self.in_flight = Some(InFlight {
                        job: Job::Send { id, frame },
                        ..flight
                    });
                }
            },
        }
    }

    fn start_reply(&mut self, step: Step, attempt: u32, reply: Reply, name: String) {
        let value = match reply {
            Reply::Ok => None,
            Reply::Value(v) => Some(v),
            Reply::Error(reason) | Reply::Busy(reason) => {
                self.start_failed(step, attempt, format!("AT{name}: {reason}"));
                return;
            }
        };
        match step {
            Step::SetAddress if value.is_some() => {
                self.out.counters.unexpected += 1;
            }
            Step::ReadAddress => {
                let read = value
                    .as_deref()
                    .and_then(|v| v.trim().parse::<Address>().ok());
                match read {
                    Some(a) if a == self.config.local_address => self.info.address = Some(a),
                    Some(a) => {
                        self.info.address = Some(a);
                        self.set_state(ModemState::Unresponsive {
                            reason: format!(
                                "the modem kept address {a}, not {}",
                                self.config.local_address
                            ),
                        });
                        return;
                    }
                    None => {
                        let got = match &value {
                            None => "OK, with no value".to_string(),
                            Some(v) => format!("{v:?}"),
                        };
                        let reason = format!(
                            "sent AT?AL (read the modem's address), got {got}; expected the \
                             address it was given, {} (a number in 0..=254)",
                            self.config.local_address
                        );
                        self.start_failed(step, attempt, reason);
                        return;
                    }
                }
            }
            Step::Revision => self.info.revision = value,
            Step::Status => self.info.link_status = value,
            Step::SetAddress | Step::Extended => {}
        }
        self.start_step_done();
    }

    fn start_failed(&mut self, step: Step, attempt: u32, reason: String) {
        if attempt + 1 < self.config.start_attempts {
            self.queue.push_front(Job::Start {
                step,
                attempt: attempt + 1,
            });
        } else if step.required() {
            self.set_state(ModemState::Unresponsive { reason });
        } else {
            tracing::debug!("evologics start-up: {reason}; going on without it");
            self.start_step_done();
        }
    }

    fn start_step_done(&mut self) {
        let more = self.queue.iter().any(|j| matches!(j, Job::Start { .. }));
        if !more && self.state == ModemState::Starting {
            self.set_state(ModemState::Ready);
        }
    }

    fn ack_result(&mut self, destination: Address, fate: SendFate) {
        match self
            .awaiting_ack
            .iter()
            .position(|w| w.destination == destination)
        {
            Some(i) => {
                if let Some(wait) = self.awaiting_ack.remove(i) {
                    self.out.finish(wait.id, fate);
                }
            }
            None => self.out.counters.unexpected += 1,
        }
    }

    fn received(&mut self, recv: Recv) {
        let us = |v: Option<u64>| v.map(|t| t as f64 * 1e-6);
        let frame = ReceivedFrame {
            source: recv.source,
            destination: if recv.destination == BROADCAST {
                Destination::Broadcast
            } else {
                Destination::Unicast(recv.destination)
            },
            ack_requested: recv.flag == Some(AckFlag::Ack),
            quality: LinkQuality {
                rssi_db: recv.rssi_db.map(f64::from),
                integrity: recv.integrity.map(f64::from),
                propagation_time_s: us(recv.propagation_time_us),
                relative_velocity_mps: recv.velocity_mps,
                duration_s: us(recv.duration_us),
            },
            payload: recv.payload,
        };
        self.out.received(frame);
    }

    fn handle_output(&mut self, output: ModemOutput, now: Instant) {
        match output {
            ModemOutput::Reply { command, reply } => self.reply(command, reply, now),
            ModemOutput::RawData(bytes) => self.out.counters.raw_bytes += bytes.len() as u64,
            ModemOutput::Notification(n) => match n {
                Notification::Recv(recv) => self.received(recv),
                Notification::DeliveredIm(d) => self.ack_result(d, SendFate::Delivered),
                Notification::FailedIm(d) => self.ack_result(d, SendFate::Failed),
                Notification::CanceledIm(d) => self.ack_result(d, SendFate::Canceled),
                Notification::RecvFailed { .. } => self.out.counters.bad_crc += 1,
                Notification::AsyncError(_) => self.out.counters.modem_errors += 1,
                _ => self.out.counters.notifications += 1,
            },
        }
    }

    fn count_error(&mut self, error: ParseError) {
        tracing::debug!("evologics: dropped input: {error:?}");
        let c = &mut self.out.counters;
        match error {
            ParseError::Garbage(_) => c.garbage += 1,
            ParseError::Malformed(_) => c.malformed += 1,
            ParseError::Overlong(_) => c.overlong += 1,
        }
    }
}

impl Driver for HostDriver {
    fn protocol(&self) -> Protocol {
        Protocol::Evologics
    }

    fn local_address(&self) -> Address {
        self.config.local_address
    }

    fn rules(&self) -> FrameRules {
        self.config.rules()
    }

    fn start(&mut self, now: Instant) {
        self.parser.clear();
        self.in_flight = None;
        self.queue.retain(|j| matches!(j, Job::Send { .. }));
        let mut steps = vec![Step::SetAddress, Step::ReadAddress];
        if self.config.extended_notifications {
            steps.push(Step::Extended);
        }
        steps.extend([Step::Revision, Step::Status]);
        for step in steps.into_iter().rev() {
            self.queue.push_front(Job::Start { step, attempt: 0 });
        }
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
        self.parser.push(bytes);
        while let Some(result) = self.parser.next() {
            match result {
                Ok(output) => self.handle_output(output, now),
                Err(e) => self.count_error(e),
            }
        }
        self.pump(now);
    }

    fn handle_timeout(&mut self, now: Instant) {
        if self.in_flight.as_ref().is_some_and(|f| f.deadline <= now) {
            if let Some(flight) = self.in_flight.take() {
                match flight.job {
                    Job::Start { step, attempt } => {
                        self.start_failed(step, attempt, format!("no reply to AT{}", flight.name))
                    }
                    Job::Send { id, .. } => self.out.finish(id, SendFate::TimedOut),
                }
            }
        }
        while self.awaiting_ack.front().is_some_and(|w| w.deadline <= now) {
            if let Some(wait) = self.awaiting_ack.pop_front() {
                self.out.finish(wait.id, SendFate::TimedOut);
            }
        }
        self.pump(now);
    }

    fn poll_timeout(&self) -> Option<Instant> {
        let flight = self.in_flight.as_ref().map(|f| f.deadline);
        let ack = self.awaiting_ack.iter().map(|w| w.deadline).min();
        flight.into_iter().chain(ack).min()
    }

    fn poll_transmit(&mut self) -> Option<Transmit> {
        self.out.transmits.pop_front()
    }

    fn poll_event(&mut self) -> Option<DriverEvent> {
        self.out.events.pop_front()
    }

    fn link_lost(&mut self, _now: Instant) {
        self.parser.clear();
        let mut lost: Vec<SendId> = Vec::new();
        if let Some(InFlight {
            job: Job::Send { id, .. },
            ..
        }) = self.in_flight.take()
        {
            lost.push(id);
        }
        lost.extend(self.awaiting_ack.drain(..).map(|w| w.id));
        lost.extend(self.queue.drain(..).filter_map(|j| match j {
            Job::Send { id, .. } => Some(id),
            Job::Start { .. } => None,
        }));
        for id in lost {
            self.out.finish(id, SendFate::LinkLost);
        }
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
