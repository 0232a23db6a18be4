//! The modem side of the EvoLogics S2C AT interface, for the emulator: it parses what a
//! host writes (command or data mode), answers as the modem would (`OK`, values, `ERROR`,
//! `BUSY`, `+++AT` framing in data mode) and turns the emulator's events into the modem's
//! notifications (`RECVIM` in either firmware layout, `DELIVEREDIM`, `FAILEDIM`, and with
//! `AT@ZX1` the extended `SENDSTART`, `SENDEND`, `RECVSTART`, `RECVEND`, `RECVFAILED`).
//! What it says follows evins' `role_at_impl`, the open model of the modem's output.

use super::wire::{
    frame_ties, line, AckFlag, Command, CommandParser, HostInput, Notification, ParseError, Recv,
    RecvimLayout, Reply, SendKind,
};
use super::{BROADCAST, MAX_ADDRESS, MAX_IM_PAYLOAD};
use crate::driver::{Address, Destination, RejectKind};
use crate::emulator::{AirPacket, Arrival, ChannelQuality, ModemSide, PacketKind, SideContext};

/// Settings of an emulated EvoLogics modem.
#[derive(Debug, Clone, PartialEq)]
pub struct ModemConfig {
    /// The modem starts in data mode (as the modems do); `ATO` enters it, `+++ATC` leaves.
    pub data_mode: bool,
    /// The `RECVIM` layout of the emulated firmware.
    pub recvim_layout: RecvimLayout,
    /// What `ATI0` answers.
    pub revision: String,
}

impl Default for ModemConfig {
    fn default() -> Self {
        Self {
            data_mode: true,
            recvim_layout: RecvimLayout::Standard,
            revision: "auvnet emulated S2C AT 1.0".to_string(),
        }
    }
}

/// `ERROR` and `BUSY` reasons: the modem's own words where the public drivers quote them.
const WRONG_FORMAT: &str = "WRONG FORMAT";
const NOT_SUPPORTED: &str = "NOT SUPPORTED";

/// One emulated EvoLogics modem.
#[derive(Debug)]
pub struct EmulatedModem {
    config: ModemConfig,
    address: Address,
    remote: Address,
    source_level: u8,
    im_retries: u8,
    extended: bool,
    data_mode: bool,
    parser: CommandParser,
    /// One-way propagation time of the last reception, microseconds (`AT?T`).
    last_propagation_us: u64,
    /// Instant messages accepted and not yet off the air or answered.
    ims_in_progress: usize,
}

/// Instant messages the modem holds before it answers `BUSY`.
const IM_QUEUE: usize = 8;

fn micros(seconds: f64) -> u64 {
    if seconds.is_finite() && seconds > 0.0 {
        (seconds * 1e6).round().min(u64::MAX as f64) as u64
    } else {
        0
    }
}

/// The modem's RSSI (dB relative to its full scale) from the received level, and the
/// integrity from the SNR; an emulator's mapping, in the modems' ranges.
fn rssi_and_integrity(quality: Option<&ChannelQuality>) -> (i32, i32) {
    let rssi = quality
        .and_then(|q| q.received_level_db)
        .map_or(-40.0, |rl| (rl - 180.0).clamp(-120.0, 0.0));
    let integrity = quality
        .and_then(|q| q.snr_db)
        .map_or(200.0, |snr| (snr * 10.0).clamp(0.0, 255.0));
    (rssi.round() as i32, integrity.round() as i32)
}

impl EmulatedModem {
    pub fn new(address: Address, config: ModemConfig) -> Self {
        Self {
            parser: CommandParser::new(config.data_mode),
            data_mode: config.data_mode,
            config,
            address,
            remote: 1,
            source_level: 3,
            im_retries: 0,
            extended: false,
            last_propagation_us: 0,
            ims_in_progress: 0,
        }
    }

    pub fn data_mode(&self) -> bool {
        self.data_mode
    }

    fn reply(&self, cx: &mut SideContext<'_>, ties: bool, name: &str, reply: Reply) {
        let body = reply.encode();
        let bytes = if ties {
            frame_ties(name, &body)
        } else {
            line(&body)
        };
        cx.to_host.extend_from_slice(&bytes);
    }

    fn notify_bytes(&self, cx: &mut SideContext<'_>, body: &[u8]) {
        let bytes = if self.data_mode {
            frame_ties("", body)
        } else {
            line(body)
        };
        cx.to_host.extend_from_slice(&bytes);
    }

    fn notify(&self, cx: &mut SideContext<'_>, notification: &Notification) {
        self.notify_bytes(cx, &notification.encode());
    }

    fn set_mode(&mut self, data_mode: bool) {
        self.data_mode = data_mode;
        self.parser.set_data_mode(data_mode);
    }

    fn command(&mut self, ties: bool, command: Command, cx: &mut SideContext<'_>) {
        let name = command.name().to_string();
        let reject = if matches!(command, Command::Send { .. }) {
            cx.faults.take_send_reject()
        } else {
            cx.faults.take_reject()
        };
        if let Some(kind) = reject {
            let reply = match kind {
                RejectKind::Error => Reply::Error("INTERNAL".to_string()),
                RejectKind::Busy => Reply::Busy("BACKOFF STATE".to_string()),
            };
            self.reply(cx, ties, &name, reply);
            return;
        }
        let reply = match command {
            Command::Send {
                kind: SendKind::Im,
                destination,
                flag,
                payload,
                ..
            } => self.send_im(destination, flag.unwrap_or(AckFlag::Noack), payload, cx),
            Command::Send { .. } => Reply::Error(NOT_SUPPORTED.to_string()),
            Command::At { name, params } => match self.setting(&name, &params) {
                Some(reply) => reply,
                None => return,
            },
        };
        self.reply(cx, ties, &name, reply);
    }

    fn send_im(
        &mut self,
        destination: Address,
        flag: AckFlag,
        payload: Vec<u8>,
        cx: &mut SideContext<'_>,
    ) -> Reply {
        if payload.is_empty() || payload.len() > MAX_IM_PAYLOAD {
            return Reply::Error(WRONG_FORMAT.to_string());
        }
        let broadcast = destination == BROADCAST;
        if flag == AckFlag::Ack && broadcast {
            return Reply::Error(WRONG_FORMAT.to_string());
        }
        if self.ims_in_progress >= IM_QUEUE {
            return Reply::Busy("IM BUFFER FULL".to_string());
        }
        self.ims_in_progress += 1;
        cx.transmit.push(AirPacket {
            id: 0,
            source: self.address,
            destination: if broadcast {
                Destination::Broadcast
            } else {
                Destination::Unicast(destination)
            },
            ack_requested: flag == AckFlag::Ack,
            kind: PacketKind::Im,
            frames: vec![payload],
            retries: if flag == AckFlag::Ack {
                self.im_retries
            } else {
                0
            },
        });
        Reply::Ok
    }

    /// The reply to a setting or query; `None` for a command the modem does not answer.
    fn setting(&mut self, name: &str, params: &str) -> Option<Reply> {
        let value = |v: u64| Some(Reply::Value(v.to_string()));
        let number = || params.trim().parse::<u64>().ok();
        let ok_if = |valid: bool| {
            Some(if valid {
                Reply::Ok
            } else {
                Reply::Error(WRONG_FORMAT.to_string())
            })
        };
        match name {
            "!AL" => match number().filter(|&a| (1..=u64::from(MAX_ADDRESS)).contains(&a)) {
                Some(a) => {
                    self.address = a as Address;
                    ok_if(true)
                }
                None => ok_if(false),
            },
            "?AL" => value(u64::from(self.address)),
            "!AR" => match number().filter(|&a| a <= u64::from(BROADCAST)) {
                Some(a) => {
                    self.remote = a as Address;
                    ok_if(true)
                }
                None => ok_if(false),
            },
            "?AR" => value(u64::from(self.remote)),
            "!L" => match number().filter(|&l| l <= 3) {
                Some(l) => {
                    self.source_level = l as u8;
                    ok_if(true)
                }
                None => ok_if(false),
            },
            "?L" => value(u64::from(self.source_level)),
            "!RI" => match number().filter(|&r| r <= 255) {
                Some(r) => {
                    self.im_retries = r as u8;
                    ok_if(true)
                }
                None => ok_if(false),
            },
            "?RI" => value(u64::from(self.im_retries)),
            "@ZX" => match params.trim() {
                "1" => {
                    self.extended = true;
                    ok_if(true)
                }
                "0" => {
                    self.extended = false;
                    ok_if(true)
                }
                _ => ok_if(false),
            },
            "?ZX" => value(u64::from(self.extended)),
            "?S" => Some(Reply::Value(
                if self.ims_in_progress > 0 {
                    "ONLINE"
                } else {
                    "INITIATION LISTEN"
                }
                .to_string(),
            )),
            "?T" => value(self.last_propagation_us),
            "I" => Some(Reply::Value(self.config.revision.clone())),
            "Z" | "H" => ok_if(true),
            "O" => {
                // ATO switches to data mode and says nothing.
                self.set_mode(true);
                None
            }
            "C" => {
                self.set_mode(false);
                ok_if(true)
            }
            _ => Some(Reply::Error(NOT_SUPPORTED.to_string())),
        }
    }

    fn finished_im(&mut self) {
        self.ims_in_progress = self.ims_in_progress.saturating_sub(1);
    }
}

impl ModemSide for EmulatedModem {
    fn address(&self) -> Address {
        self.address
    }

    fn host_connected(&mut self, _cx: &mut SideContext<'_>) {
        self.parser.clear();
    }

    fn host_input(&mut self, bytes: &[u8], cx: &mut SideContext<'_>) {
        self.parser.push(bytes);
        while let Some(input) = self.parser.next() {
            match input {
                Ok(HostInput::Command { ties, command }) => self.command(ties, command, cx),
                Ok(HostInput::RawData(data)) => {
                    tracing::debug!(
                        "emulated S2C {}: {} bytes of burst data ignored",
                        self.address,
                        data.len()
                    );
                }
                Err(ParseError::Malformed(why)) => {
                    tracing::debug!("emulated S2C {}: {why}", self.address);
                    let ties = self.data_mode;
                    self.reply(cx, ties, "", Reply::Error(WRONG_FORMAT.to_string()));
                }
                Err(e) => tracing::debug!("emulated S2C {}: dropped {e:?}", self.address),
            }
        }
    }

    fn transmit_started(&mut self, packet: &AirPacket, airtime_s: f64, cx: &mut SideContext<'_>) {
        if self.extended && packet.kind == PacketKind::Im {
            let n = Notification::SendStart {
                address: destination_address(packet.destination),
                kind: "im".to_string(),
                duration_us: micros(airtime_s),
                delay_us: 0,
            };
            self.notify(cx, &n);
        }
    }

    fn transmit_ended(&mut self, packet: &AirPacket, cx: &mut SideContext<'_>) {
        if packet.kind != PacketKind::Im {
            return;
        }
        if self.extended {
            let n = Notification::SendEnd {
                address: destination_address(packet.destination),
                kind: "im".to_string(),
                timestamp_us: micros(cx.now_s),
                duration_us: 0,
            };
            self.notify(cx, &n);
        }
        if !packet.ack_requested {
            self.finished_im();
        }
    }

    fn received(&mut self, packet: &AirPacket, arrival: &Arrival, cx: &mut SideContext<'_>) {
        if packet.kind != PacketKind::Im {
            return;
        }
        let (rssi, integrity) = rssi_and_integrity(Some(&arrival.quality));
        let duration_us = micros(arrival.quality.duration_s);
        self.last_propagation_us = micros(arrival.quality.propagation_s);
        if self.extended {
            self.notify(cx, &Notification::RecvStart);
            let end = Notification::RecvEnd {
                timestamp_us: micros(arrival.end_s),
                duration_us,
                rssi_db: rssi,
                integrity,
            };
            self.notify(cx, &end);
        }
        let mut recv = Recv::im(
            packet.source,
            destination_address(packet.destination),
            if packet.ack_requested {
                AckFlag::Ack
            } else {
                AckFlag::Noack
            },
            packet.payload(),
        );
        recv.duration_us = Some(duration_us);
        recv.rssi_db = Some(rssi);
        recv.integrity = Some(integrity);
        if self.config.recvim_layout == RecvimLayout::WithPropagationTime {
            recv.propagation_time_us = Some(self.last_propagation_us);
        }
        let mut body = recv.encode();
        if cx.faults.take_garble() {
            // The length field no longer holds: the payload's end is not where it says.
            let wrong = Recv {
                payload: [recv.payload.as_slice(), b"?"].concat(),
                ..recv
            }
            .encode();
            body = wrong[..wrong.len() - 1].to_vec();
        }
        self.notify_bytes(cx, &body);
    }

    fn reception_failed(
        &mut self,
        packet: &AirPacket,
        quality: Option<&ChannelQuality>,
        cx: &mut SideContext<'_>,
    ) {
        if packet.kind != PacketKind::Im || !self.extended {
            return;
        }
        let (rssi, integrity) = rssi_and_integrity(quality);
        self.notify(cx, &Notification::RecvStart);
        let failed = Notification::RecvFailed {
            velocity_mps: 0.0,
            rssi_db: rssi,
            integrity: (integrity / 4).min(50),
        };
        self.notify(cx, &failed);
    }

    fn ack_result(&mut self, packet: &AirPacket, delivered: bool, cx: &mut SideContext<'_>) {
        self.finished_im();
        let d = destination_address(packet.destination);
        let n = if delivered {
            Notification::DeliveredIm(d)
        } else {
            Notification::FailedIm(d)
        };
        self.notify(cx, &n);
    }
}

fn destination_address(destination: Destination) -> Address {
    match destination {
        Destination::Broadcast => BROADCAST,
        Destination::Unicast(a) => a,
    }
}
