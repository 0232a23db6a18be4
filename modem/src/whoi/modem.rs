//! The modem side of the WHOI Micro-Modem NMEA interface, for the emulator: it echoes
//! every host command it takes (`$CCxxx` back as `$CAxxx`), runs the data cycle (`$CCCYC`
//! echoed, a `$CADRQ` per frame answered by `$CCTXD`, then `$CATXP`/`$CATXF`), sends
//! Micro-Modem 2 flexible data packets (`$CCTDP`), and tells its host what it hears:
//! `$CACYC` and a `$CARXD` per frame, `$CARDP`, `$CAMSG,BAD_CRC` for a packet it could not
//! decode, and `$CAACK` per frame when an acknowledgement comes back. Commands it cannot
//! take get `$CAERR,<hhmmss>,NMEA,...`, as Goby's driver expects.

use std::collections::BTreeMap;

use super::wire::{
    hhmmss, rate_frames, FdpFrame, HostSentence, LineReader, ModemSentence, NmeaError, Sentence,
    BROADCAST, FDP_MAX_BYTES, MAX_ADDRESS, MAX_SENTENCE, RATES,
};
use crate::driver::{Address, Destination, RejectKind};
use crate::emulator::{AirPacket, Arrival, ChannelQuality, ModemSide, PacketKind, SideContext};

/// Settings of an emulated Micro-Modem.
#[derive(Debug, Clone, PartialEq)]
pub struct ModemConfig {
    /// What `$CAREV,...,AUV,<version>` says when a host connects.
    pub revision: String,
    /// Emulator seconds the modem waits for each `$CCTXD` before it gives the cycle up.
    pub data_timeout_s: f64,
}

impl Default for ModemConfig {
    fn default() -> Self {
        Self {
            revision: "2.0.26038".to_string(),
            data_timeout_s: 5.0,
        }
    }
}

#[derive(Debug, Clone)]
struct CycleInProgress {
    dst: Address,
    rate: u8,
    ack: bool,
    frames: usize,
    data: Vec<Vec<u8>>,
    deadline_s: f64,
}

/// One emulated Micro-Modem.
#[derive(Debug)]
pub struct EmulatedModem {
    config: ModemConfig,
    address: Address,
    lines: LineReader,
    settings: BTreeMap<String, String>,
    cycle: Option<CycleInProgress>,
}

fn unicast_or_broadcast(address: Address) -> Destination {
    if address == BROADCAST {
        Destination::Broadcast
    } else {
        Destination::Unicast(address)
    }
}

fn address_of(destination: Destination) -> Address {
    match destination {
        Destination::Broadcast => BROADCAST,
        Destination::Unicast(a) => a,
    }
}

impl EmulatedModem {
    pub fn new(address: Address, config: ModemConfig) -> Self {
        Self {
            config,
            address,
            lines: LineReader::default(),
            settings: BTreeMap::new(),
            cycle: None,
        }
    }

    fn say(&self, cx: &mut SideContext<'_>, sentence: &ModemSentence) {
        cx.to_host
            .extend_from_slice(&sentence.to_sentence().encode());
    }

    /// A sentence whose checksum does not match: what line noise does to one.
    fn say_garbled(&self, cx: &mut SideContext<'_>, sentence: &ModemSentence) {
        let mut bytes = sentence.to_sentence().encode();
        let cs = bytes.len() - 3;
        bytes[cs] = if bytes[cs] == b'0' { b'1' } else { b'0' };
        cx.to_host.extend_from_slice(&bytes);
    }

    fn error(&self, cx: &mut SideContext<'_>, module: &str, code: u32, text: &str) {
        let err = ModemSentence::Err {
            time: hhmmss(cx.now_s),
            module: module.to_string(),
            code: code.to_string(),
            text: text.to_string(),
        };
        self.say(cx, &err);
    }

    fn request_frame(&self, cx: &mut SideContext<'_>, frame: usize) {
        let Some(cycle) = &self.cycle else {
            return;
        };
        let (bytes, _) = rate_frames(cycle.rate).unwrap_or((32, 1));
        let drq = ModemSentence::Drq {
            time: hhmmss(cx.now_s),
            src: self.address,
            dst: cycle.dst,
            ack: cycle.ack,
            bytes: bytes as u32,
            frame: frame as u8,
        };
        self.say(cx, &drq);
    }

    fn line(&mut self, line: &[u8], cx: &mut SideContext<'_>) {
        let sentence = match Sentence::parse(line, false) {
            Ok(s) => s,
            Err(NmeaError::BadChecksum { .. }) => {
                self.error(cx, "NMEA", 2, "bad checksum");
                return;
            }
            Err(e) => {
                tracing::debug!("emulated Micro-Modem {}: dropped {e:?}", self.address);
                return;
            }
        };
        let command = match HostSentence::from_sentence(&sentence) {
            Ok(c) => c,
            Err(why) => {
                self.error(cx, "NMEA", 3, &why);
                return;
            }
        };
        let reject = match command {
            HostSentence::Cyc { .. } | HostSentence::Tdp { .. } => cx.faults.take_send_reject(),
            _ => cx.faults.take_reject(),
        };
        match reject {
            Some(RejectKind::Error) => {
                self.error(cx, "NMEA", 1, "command refused");
                return;
            }
            // A busy modem says nothing: its host must write the command again.
            Some(RejectKind::Busy) => return,
            None => {}
        }
        self.command(command, cx);
    }

    fn command(&mut self, command: HostSentence, cx: &mut SideContext<'_>) {
        match command {
            HostSentence::Cfg { param, value } => {
                if param == "SRC" {
                    match value.parse::<Address>() {
                        Ok(a) if (1..=MAX_ADDRESS).contains(&a) => self.address = a,
                        _ => {
                            self.error(cx, "NMEA", 4, "bad SRC");
                            return;
                        }
                    }
                }
                self.settings.insert(param.clone(), value.clone());
                self.say(cx, &ModemSentence::Cfg { param, value });
            }
            HostSentence::Cfq { param } => {
                let value = if param == "SRC" {
                    self.address.to_string()
                } else {
                    self.settings
                        .get(&param)
                        .cloned()
                        .unwrap_or_else(|| "0".into())
                };
                self.say(cx, &ModemSentence::Cfg { param, value });
            }
            HostSentence::Cyc {
                src,
                dst,
                rate,
                ack,
                frames,
            } => {
                let max_frames = rate_frames(rate).map_or(0, |(_, f)| f);
                if src != self.address {
                    self.error(cx, "CYC", 5, "polling a remote modem is not emulated");
                    return;
                }
                if frames == 0 || usize::from(frames) > max_frames || self.cycle.is_some() {
                    self.error(cx, "CYC", 6, "bad frame count or cycle in progress");
                    return;
                }
                if ack && dst == BROADCAST {
                    self.error(cx, "CYC", 7, "no acknowledgement of a broadcast");
                    return;
                }
                self.say(
                    cx,
                    &ModemSentence::Cyc {
                        src,
                        dst,
                        rate,
                        ack,
                        frames,
                    },
                );
                self.cycle = Some(CycleInProgress {
                    dst,
                    rate,
                    ack,
                    frames: usize::from(frames),
                    data: Vec::new(),
                    deadline_s: cx.now_s + self.config.data_timeout_s,
                });
                self.request_frame(cx, 1);
            }
            HostSentence::Txd {
                src,
                dst,
                ack,
                data,
            } => {
                let Some(cycle) = &mut self.cycle else {
                    self.error(cx, "NMEA", 8, "no cycle asked for data");
                    return;
                };
                let (bytes, _) = rate_frames(cycle.rate).unwrap_or((32, 1));
                if data.len() > bytes {
                    self.error(cx, "TXD", 9, "frame longer than the rate's");
                    return;
                }
                cycle.data.push(data.clone());
                let (next, done) = (cycle.data.len() + 1, cycle.data.len() >= cycle.frames);
                cycle.deadline_s = cx.now_s + self.config.data_timeout_s;
                self.say(
                    cx,
                    &ModemSentence::Txd {
                        src,
                        dst,
                        ack,
                        data,
                    },
                );
                if done {
                    if let Some(cycle) = self.cycle.take() {
                        cx.transmit.push(AirPacket {
                            id: 0,
                            source: self.address,
                            destination: unicast_or_broadcast(cycle.dst),
                            ack_requested: cycle.ack,
                            kind: PacketKind::Cycle { rate: cycle.rate },
                            frames: cycle.data,
                            retries: 0,
                        });
                    }
                } else {
                    self.request_frame(cx, next);
                }
            }
            HostSentence::Tdp {
                dst,
                rate,
                ack,
                data,
            } => {
                if data.is_empty() || data.len() > FDP_MAX_BYTES {
                    self.error(cx, "TDP", 10, "bad packet length");
                    return;
                }
                // A rate the modem does not have is refused as its bad length is, not sent
                // (the air time of an unknown rate is no rate's).
                if rate_frames(rate).is_none() {
                    let why = format!("bad rate {rate}, not one of 0..={}", RATES.len() - 1);
                    self.error(cx, "TDP", 13, &why);
                    return;
                }
                self.say(
                    cx,
                    &ModemSentence::Tdp {
                        dst,
                        rate,
                        ack,
                        data: data.clone(),
                    },
                );
                cx.transmit.push(AirPacket {
                    id: 0,
                    source: self.address,
                    destination: unicast_or_broadcast(dst),
                    ack_requested: false,
                    kind: PacketKind::Flexible { rate },
                    frames: vec![data],
                    retries: 0,
                });
            }
            HostSentence::Other(s) => {
                self.error(cx, "NMEA", 11, &format!("${} is not emulated", s.name()));
            }
        }
    }
}

impl ModemSide for EmulatedModem {
    fn address(&self) -> Address {
        self.address
    }

    fn host_connected(&mut self, cx: &mut SideContext<'_>) {
        self.lines.clear();
        let rev = ModemSentence::Rev {
            time: hhmmss(cx.now_s),
            kind: "AUV".to_string(),
            version: self.config.revision.clone(),
        };
        self.say(cx, &rev);
    }

    fn host_input(&mut self, bytes: &[u8], cx: &mut SideContext<'_>) {
        self.lines.push(bytes);
        while let Some(line) = self.lines.next() {
            match line {
                Ok(line) => self.line(&line, cx),
                // The modem refuses a sentence it cannot hold (an oversized `$CCTXD`, ...)
                // as it does any it cannot take, so that its host is not left waiting.
                Err(n) => {
                    tracing::debug!("emulated Micro-Modem: {n}-byte line dropped");
                    let why = format!("sentence too long ({n} bytes, at most {MAX_SENTENCE})");
                    self.error(cx, "NMEA", 14, &why);
                }
            }
        }
    }

    fn timer(&self) -> Option<f64> {
        self.cycle.as_ref().map(|c| c.deadline_s)
    }

    fn on_timer(&mut self, cx: &mut SideContext<'_>) {
        if self
            .cycle
            .as_ref()
            .is_some_and(|c| c.deadline_s <= cx.now_s)
        {
            self.cycle = None;
            self.error(cx, "DRQ", 12, "DATA_TIMEOUT");
        }
    }

    fn transmit_started(&mut self, packet: &AirPacket, _airtime_s: f64, cx: &mut SideContext<'_>) {
        if !matches!(packet.kind, PacketKind::Ack { .. }) {
            self.say(
                cx,
                &ModemSentence::TxStart(vec![packet.bytes().to_string()]),
            );
        }
    }

    fn transmit_ended(&mut self, packet: &AirPacket, cx: &mut SideContext<'_>) {
        if !matches!(packet.kind, PacketKind::Ack { .. }) {
            self.say(cx, &ModemSentence::TxEnd(vec![packet.bytes().to_string()]));
        }
    }

    fn received(&mut self, packet: &AirPacket, _arrival: &Arrival, cx: &mut SideContext<'_>) {
        let garble = cx.faults.take_garble();
        match packet.kind {
            PacketKind::Cycle { rate } => {
                let cyc = ModemSentence::Cyc {
                    src: packet.source,
                    dst: address_of(packet.destination),
                    rate,
                    ack: packet.ack_requested,
                    frames: packet.frames.len() as u8,
                };
                self.say(cx, &cyc);
                for (i, frame) in packet.frames.iter().enumerate() {
                    let rxd = ModemSentence::Rxd {
                        src: packet.source,
                        dst: address_of(packet.destination),
                        ack: packet.ack_requested,
                        frame: (i + 1) as u8,
                        data: frame.clone(),
                    };
                    if garble && i == 0 {
                        self.say_garbled(cx, &rxd);
                    } else {
                        self.say(cx, &rxd);
                    }
                }
            }
            PacketKind::Flexible { rate } => {
                let rdp = ModemSentence::Rdp {
                    src: packet.source,
                    dst: address_of(packet.destination),
                    rate,
                    ack: false,
                    mini: Vec::new(),
                    frames: vec![FdpFrame {
                        crc_ok: true,
                        data: packet.payload(),
                    }],
                };
                if garble {
                    self.say_garbled(cx, &rdp);
                } else {
                    self.say(cx, &rdp);
                }
            }
            PacketKind::Im | PacketKind::Ack { .. } => {}
        }
    }

    fn reception_failed(
        &mut self,
        packet: &AirPacket,
        _quality: Option<&ChannelQuality>,
        cx: &mut SideContext<'_>,
    ) {
        match packet.kind {
            PacketKind::Cycle { rate } => {
                let cyc = ModemSentence::Cyc {
                    src: packet.source,
                    dst: address_of(packet.destination),
                    rate,
                    ack: packet.ack_requested,
                    frames: packet.frames.len() as u8,
                };
                self.say(cx, &cyc);
                for i in 0..packet.frames.len() {
                    let msg = ModemSentence::Msg {
                        kind: "BAD_CRC".to_string(),
                        params: vec![(i + 1).to_string()],
                    };
                    self.say(cx, &msg);
                }
            }
            PacketKind::Flexible { rate } => {
                let rdp = ModemSentence::Rdp {
                    src: packet.source,
                    dst: address_of(packet.destination),
                    rate,
                    ack: false,
                    mini: Vec::new(),
                    frames: vec![FdpFrame {
                        crc_ok: false,
                        data: Vec::new(),
                    }],
                };
                self.say(cx, &rdp);
            }
            PacketKind::Im | PacketKind::Ack { .. } => {}
        }
    }

    fn ack_result(&mut self, packet: &AirPacket, delivered: bool, cx: &mut SideContext<'_>) {
        // A Micro-Modem says nothing of an acknowledgement that never came.
        if !delivered {
            return;
        }
        for frame in 1..=packet.frames.len() {
            let ack = ModemSentence::Ack {
                src: address_of(packet.destination),
                dst: self.address,
                frame: frame as u8,
            };
            self.say(cx, &ack);
        }
    }
}
