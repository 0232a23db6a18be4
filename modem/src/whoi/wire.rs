//! The WHOI Micro-Modem's NMEA 0183 sentences on the wire: `$<talker><id>,<fields>*<CS>`,
//! CS the XOR of the bytes between `$` and `*` in two upper-case hex digits. A line
//! reader that never holds more than a sentence, the sentence codec (a wrong checksum is
//! refused), and the typed sentences of both directions: what a host writes
//! (`HostSentence`: `$CCCYC`, `$CCTXD`, `$CCTDP`, `$CCCFG`, `$CCCFQ`, ...) and what a
//! modem writes (`ModemSentence`: `$CAREV`, `$CAERR`, `$CAMSG`, `$CACFG`, `$CACYC`,
//! `$CADRQ`, `$CARXD`, `$CAACK`, `$CARDP`, ...).

use std::fmt::Write as _;

use crate::driver::Address;
use crate::text::{hex_decode, hex_encode, is_text, parse_u32, parse_u8, show};

/// No sentence of either side comes near this (a rate-5 `$CARXD` holds 512 hex digits).
pub const MAX_SENTENCE: usize = 2048;

/// A sentence, the talker and id split off: `$CACYC,0,1,2,1,0,3` is talker `CA`, id `CYC`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sentence {
    pub talker: String,
    pub id: String,
    pub fields: Vec<String>,
}

/// Why a line was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NmeaError {
    /// No `$` sentence, or bytes before it.
    Garbage(String),
    /// The checksum did not match (`computed`, `found` as written).
    BadChecksum { computed: u8, found: String },
    /// No `*CS` at all.
    NoChecksum,
    /// A sentence whose fields do not parse.
    Malformed(String),
    /// A line longer than any sentence.
    Overlong(usize),
}

/// The XOR of every byte (those between `$` and `*`).
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |acc, &b| acc ^ b)
}

impl Sentence {
    pub fn new(talker: &str, id: &str, fields: Vec<String>) -> Self {
        Self {
            talker: talker.to_string(),
            id: id.to_string(),
            fields,
        }
    }

    /// `CACYC` for talker `CA` and id `CYC`.
    pub fn name(&self) -> String {
        format!("{}{}", self.talker, self.id)
    }

    /// The text between `$` and `*`.
    pub fn body(&self) -> String {
        let mut body = self.name();
        for f in &self.fields {
            body.push(',');
            body.push_str(f);
        }
        body
    }

    /// `$<body>*<CS>\r\n`.
    pub fn encode(&self) -> Vec<u8> {
        let body = self.body();
        format!("${body}*{:02X}\r\n", checksum(body.as_bytes())).into_bytes()
    }

    /// Parses one line (without its line end). A missing checksum is accepted only when
    /// `checksum_required` is false.
    pub fn parse(line: &[u8], checksum_required: bool) -> Result<Self, NmeaError> {
        if line.len() > MAX_SENTENCE {
            return Err(NmeaError::Overlong(line.len()));
        }
        let Some(rest) = line.strip_prefix(b"$") else {
            return Err(NmeaError::Garbage(show(&line[..line.len().min(40)])));
        };
        let (body, cs) = match rest.iter().position(|&b| b == b'*') {
            Some(star) => (&rest[..star], Some(&rest[star + 1..])),
            None => (rest, None),
        };
        match cs {
            Some(cs) => {
                let computed = checksum(body);
                let found = std::str::from_utf8(cs)
                    .ok()
                    .filter(|c| c.len() == 2)
                    .and_then(|c| u8::from_str_radix(c, 16).ok());
                if found != Some(computed) {
                    return Err(NmeaError::BadChecksum {
                        computed,
                        found: show(cs),
                    });
                }
            }
            None if checksum_required => return Err(NmeaError::NoChecksum),
            None => {}
        }
        if !is_text(body) || body.contains(&b'$') {
            return Err(NmeaError::Garbage(show(&line[..line.len().min(40)])));
        }
        let text = String::from_utf8_lossy(body);
        let mut parts = text.split(',');
        let name = parts.next().unwrap_or_default();
        if name.len() != 5 || !name.bytes().all(|b| b.is_ascii_uppercase()) {
            return Err(NmeaError::Malformed(format!("sentence name {name:?}")));
        }
        Ok(Sentence {
            talker: name[..2].to_string(),
            id: name[2..].to_string(),
            fields: parts.map(str::to_string).collect(),
        })
    }
}

/// Splits a byte stream into lines at `\r` or `\n` (the modem ends lines `\r\n`, hosts
/// `\r\n`, `\r` or `\n`), skipping empty ones; a line longer than `MAX_SENTENCE` is
/// dropped as it grows, never held.
#[derive(Debug, Clone, Default)]
pub struct LineReader {
    buf: Vec<u8>,
    /// The current line has overflowed: drop bytes to its end.
    skipping: bool,
}

impl LineReader {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn clear(&mut self) {
        self.buf.clear();
        self.skipping = false;
    }

    /// The next line, or the length of an overlong one that was dropped.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Result<Vec<u8>, usize>> {
        loop {
            let end = self.buf.iter().position(|&b| b == b'\r' || b == b'\n');
            match end {
                Some(end) => {
                    let line: Vec<u8> = self.buf.drain(..=end).take(end).collect();
                    if std::mem::take(&mut self.skipping) {
                        // The tail of a line already counted as overlong.
                        continue;
                    }
                    if line.is_empty() {
                        continue;
                    }
                    if line.len() > MAX_SENTENCE {
                        return Some(Err(line.len()));
                    }
                    return Some(Ok(line));
                }
                None if self.buf.len() > MAX_SENTENCE => {
                    let n = self.buf.len();
                    self.buf.clear();
                    if !self.skipping {
                        self.skipping = true;
                        return Some(Err(n));
                    }
                    return None;
                }
                None => return None,
            }
        }
    }
}

/// Bytes per frame and frames per packet of each Micro-Modem rate.
pub const RATES: [(usize, usize); 7] = [
    (32, 1),
    (64, 3),
    (64, 3),
    (256, 2),
    (256, 2),
    (256, 8),
    (32, 6),
];

/// `(bytes per frame, frames)` of `rate`.
pub fn rate_frames(rate: u8) -> Option<(usize, usize)> {
    RATES.get(usize::from(rate)).copied()
}

/// The Micro-Modem 2 flexible data packet's largest payload (Goby's default).
pub const FDP_MAX_BYTES: usize = 100;

/// The Micro-Modem's broadcast address.
pub const BROADCAST: Address = 0;
/// Addresses are seven bits.
pub const MAX_ADDRESS: Address = 127;

/// One frame of a `$CARDP`: `crcok;nbytes;hex`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FdpFrame {
    pub crc_ok: bool,
    pub data: Vec<u8>,
}

/// What a host writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostSentence {
    /// `$CCCYC,<cmd>,<src>,<dst>,<rate>,<ack>,<nframes>`: start a data cycle.
    Cyc {
        src: Address,
        dst: Address,
        rate: u8,
        ack: bool,
        frames: u8,
    },
    /// `$CCTXD,<src>,<dst>,<ack>,<hex>`: a frame's data, answering `$CADRQ`.
    Txd {
        src: Address,
        dst: Address,
        ack: bool,
        data: Vec<u8>,
    },
    /// `$CCTDP,<dst>,<rate>,<ack>,<reserved>,<hex>`: a Micro-Modem 2 flexible data packet.
    Tdp {
        dst: Address,
        rate: u8,
        ack: bool,
        data: Vec<u8>,
    },
    /// `$CCCFG,<param>,<value>`: set a setting.
    Cfg { param: String, value: String },
    /// `$CCCFQ,<param>`: ask a setting.
    Cfq { param: String },
    /// Any other `$CC` sentence.
    Other(Sentence),
}

/// What a modem writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModemSentence {
    /// `$CAREV,<hhmmss>,<kind>,<version>`; kind `INIT` means the modem rebooted.
    Rev {
        time: String,
        kind: String,
        version: String,
    },
    /// `$CAERR,<hhmmss>,<module>,<n>,<text>`.
    Err {
        time: String,
        module: String,
        code: String,
        text: String,
    },
    /// `$CAMSG,<kind>,<n>`: `BAD_CRC`, `PACKET_TIMEOUT`, ...
    Msg {
        kind: String,
        params: Vec<String>,
    },
    /// `$CACFG,<param>,<value>`: a setting's echo or value.
    Cfg {
        param: String,
        value: String,
    },
    /// `$CACYC,<cmd>,<src>,<dst>,<rate>,<ack>,<nframes>`: the echo of a cycle, or a
    /// cycle heard from another modem.
    Cyc {
        src: Address,
        dst: Address,
        rate: u8,
        ack: bool,
        frames: u8,
    },
    /// `$CADRQ,<hhmmss>,<src>,<dst>,<ack>,<nbytes>,<frame#>`: the modem asks for a frame.
    Drq {
        time: String,
        src: Address,
        dst: Address,
        ack: bool,
        bytes: u32,
        frame: u8,
    },
    /// `$CATXD,<src>,<dst>,<ack>,<hex>`: the echo of `$CCTXD`.
    Txd {
        src: Address,
        dst: Address,
        ack: bool,
        data: Vec<u8>,
    },
    /// `$CATDP,...`: the echo of `$CCTDP`.
    Tdp {
        dst: Address,
        rate: u8,
        ack: bool,
        data: Vec<u8>,
    },
    /// `$CARXD,<src>,<dst>,<ack>,<frame#>,<hex>`.
    Rxd {
        src: Address,
        dst: Address,
        ack: bool,
        frame: u8,
        data: Vec<u8>,
    },
    /// `$CAACK,<src>,<dst>,<frame#>,<ack>`: `src` acknowledges frame `frame` of `dst`.
    Ack {
        src: Address,
        dst: Address,
        frame: u8,
    },
    /// `$CARDP,<src>,<dst>,<rate>,<ack>,<reserved>,<mini>,<data>`.
    Rdp {
        src: Address,
        dst: Address,
        rate: u8,
        ack: bool,
        mini: Vec<FdpFrame>,
        frames: Vec<FdpFrame>,
    },
    /// `$CATXP`, `$CATXF`: a transmission starts, ends.
    TxStart(Vec<String>),
    TxEnd(Vec<String>),
    /// Any other `$CA` sentence (`$CACST`, `$CAXST`, `$CARXP`, ...).
    Other(Sentence),
}

fn field(s: &Sentence, i: usize) -> Result<&str, String> {
    s.fields
        .get(i)
        .map(String::as_str)
        .ok_or_else(|| format!("${} has no field {}", s.name(), i + 1))
}

fn address(s: &Sentence, i: usize) -> Result<Address, String> {
    let f = field(s, i)?;
    parse_u8(f.as_bytes())
        .filter(|&a| a <= MAX_ADDRESS)
        .ok_or_else(|| format!("${} field {} is no address: {f:?}", s.name(), i + 1))
}

fn small(s: &Sentence, i: usize) -> Result<u8, String> {
    let f = field(s, i)?;
    parse_u8(f.as_bytes()).ok_or_else(|| format!("${} field {}: {f:?}", s.name(), i + 1))
}

fn flag(s: &Sentence, i: usize) -> Result<bool, String> {
    match field(s, i)? {
        "0" => Ok(false),
        "1" => Ok(true),
        f => Err(format!(
            "${} field {} is no 0/1 flag: {f:?}",
            s.name(),
            i + 1
        )),
    }
}

fn hex(s: &Sentence, i: usize) -> Result<Vec<u8>, String> {
    let f = field(s, i)?;
    hex_decode(f.as_bytes()).ok_or_else(|| format!("${} field {} is no hex data", s.name(), i + 1))
}

fn count(s: &Sentence, min: usize) -> Result<(), String> {
    if s.fields.len() < min {
        Err(format!(
            "${} has {} fields, needs {min}",
            s.name(),
            s.fields.len()
        ))
    } else {
        Ok(())
    }
}

fn rate(s: &Sentence, i: usize) -> Result<u8, String> {
    let r = small(s, i)?;
    if rate_frames(r).is_some() {
        Ok(r)
    } else {
        Err(format!("${} rate {r} is not 0-6", s.name()))
    }
}

fn b(v: bool) -> String {
    u8::from(v).to_string()
}

fn fdp_frames(text: &str, name: &str) -> Result<Vec<FdpFrame>, String> {
    if text.is_empty() {
        return Ok(Vec::new());
    }
    let parts: Vec<&str> = text.split(';').collect();
    if parts.len() % 3 != 0 {
        return Err(format!(
            "{name}: {} parts, not crcok;nbytes;hex triples",
            parts.len()
        ));
    }
    parts
        .chunks_exact(3)
        .map(|t| {
            let crc_ok = match t[0] {
                "1" => true,
                "0" => false,
                other => return Err(format!("{name}: crc flag {other:?}")),
            };
            let n = parse_u32(t[1].as_bytes()).ok_or_else(|| format!("{name}: byte count"))?;
            let data = if crc_ok {
                hex_decode(t[2].as_bytes()).ok_or_else(|| format!("{name}: hex data"))?
            } else {
                hex_decode(t[2].as_bytes()).unwrap_or_default()
            };
            if crc_ok && data.len() != n as usize {
                return Err(format!(
                    "{name}: {} bytes where {n} were announced",
                    data.len()
                ));
            }
            Ok(FdpFrame { crc_ok, data })
        })
        .collect()
}

fn fdp_text(frames: &[FdpFrame]) -> String {
    let mut out = String::new();
    for (i, f) in frames.iter().enumerate() {
        if i > 0 {
            out.push(';');
        }
        let _ = write!(
            out,
            "{};{};{}",
            u8::from(f.crc_ok),
            f.data.len(),
            hex_encode(&f.data)
        );
    }
    out
}

impl HostSentence {
    pub fn from_sentence(s: &Sentence) -> Result<Self, String> {
        if s.talker != "CC" {
            return Err(format!("${} is not a host sentence", s.name()));
        }
        Ok(match s.id.as_str() {
            "CYC" => {
                count(s, 6)?;
                HostSentence::Cyc {
                    src: address(s, 1)?,
                    dst: address(s, 2)?,
                    rate: rate(s, 3)?,
                    ack: flag(s, 4)?,
                    frames: small(s, 5)?,
                }
            }
            "TXD" => {
                count(s, 4)?;
                HostSentence::Txd {
                    src: address(s, 0)?,
                    dst: address(s, 1)?,
                    ack: flag(s, 2)?,
                    data: hex(s, 3)?,
                }
            }
            "TDP" => {
                count(s, 5)?;
                HostSentence::Tdp {
                    dst: address(s, 0)?,
                    rate: small(s, 1)?,
                    ack: flag(s, 2)?,
                    data: hex(s, 4)?,
                }
            }
            "CFG" => {
                count(s, 2)?;
                HostSentence::Cfg {
                    param: field(s, 0)?.to_string(),
                    value: field(s, 1)?.to_string(),
                }
            }
            "CFQ" => {
                count(s, 1)?;
                HostSentence::Cfq {
                    param: field(s, 0)?.to_string(),
                }
            }
            _ => HostSentence::Other(s.clone()),
        })
    }

    pub fn to_sentence(&self) -> Sentence {
        let cc = |id: &str, fields: Vec<String>| Sentence::new("CC", id, fields);
        match self {
            HostSentence::Cyc {
                src,
                dst,
                rate,
                ack,
                frames,
            } => cc(
                "CYC",
                vec![
                    "0".into(),
                    src.to_string(),
                    dst.to_string(),
                    rate.to_string(),
                    b(*ack),
                    frames.to_string(),
                ],
            ),
            HostSentence::Txd {
                src,
                dst,
                ack,
                data,
            } => cc(
                "TXD",
                vec![src.to_string(), dst.to_string(), b(*ack), hex_encode(data)],
            ),
            HostSentence::Tdp {
                dst,
                rate,
                ack,
                data,
            } => cc(
                "TDP",
                vec![
                    dst.to_string(),
                    rate.to_string(),
                    b(*ack),
                    "0".into(),
                    hex_encode(data),
                ],
            ),
            HostSentence::Cfg { param, value } => cc("CFG", vec![param.clone(), value.clone()]),
            HostSentence::Cfq { param } => cc("CFQ", vec![param.clone()]),
            HostSentence::Other(s) => s.clone(),
        }
    }
}

impl ModemSentence {
    pub fn from_sentence(s: &Sentence) -> Result<Self, String> {
        if s.talker != "CA" {
            return Err(format!("${} is not a modem sentence", s.name()));
        }
        let rest = |from: usize| s.fields.get(from..).unwrap_or_default().to_vec();
        Ok(match s.id.as_str() {
            "REV" => {
                count(s, 2)?;
                ModemSentence::Rev {
                    time: field(s, 0)?.to_string(),
                    kind: field(s, 1)?.to_string(),
                    version: rest(2).join(","),
                }
            }
            "ERR" => {
                count(s, 2)?;
                ModemSentence::Err {
                    time: field(s, 0)?.to_string(),
                    module: field(s, 1)?.to_string(),
                    code: s.fields.get(2).cloned().unwrap_or_default(),
                    text: rest(3).join(","),
                }
            }
            "MSG" => {
                count(s, 1)?;
                ModemSentence::Msg {
                    kind: field(s, 0)?.to_string(),
                    params: rest(1),
                }
            }
            "CFG" => {
                count(s, 2)?;
                ModemSentence::Cfg {
                    param: field(s, 0)?.to_string(),
                    value: rest(1).join(","),
                }
            }
            "CYC" => {
                count(s, 6)?;
                ModemSentence::Cyc {
                    src: address(s, 1)?,
                    dst: address(s, 2)?,
                    rate: rate(s, 3)?,
                    ack: flag(s, 4)?,
                    frames: small(s, 5)?,
                }
            }
            "DRQ" => {
                count(s, 6)?;
                ModemSentence::Drq {
                    time: field(s, 0)?.to_string(),
                    src: address(s, 1)?,
                    dst: address(s, 2)?,
                    ack: flag(s, 3)?,
                    bytes: parse_u32(field(s, 4)?.as_bytes())
                        .ok_or_else(|| "$CADRQ byte count".to_string())?,
                    frame: small(s, 5)?,
                }
            }
            "TXD" => {
                count(s, 4)?;
                ModemSentence::Txd {
                    src: address(s, 0)?,
                    dst: address(s, 1)?,
                    ack: flag(s, 2)?,
                    data: hex(s, 3)?,
                }
            }
            "TDP" => {
                count(s, 5)?;
                ModemSentence::Tdp {
                    dst: address(s, 0)?,
                    rate: small(s, 1)?,
                    ack: flag(s, 2)?,
                    data: hex(s, 4)?,
                }
            }
            "RXD" => {
                count(s, 5)?;
                ModemSentence::Rxd {
                    src: address(s, 0)?,
                    dst: address(s, 1)?,
                    ack: flag(s, 2)?,
                    frame: small(s, 3)?,
                    data: hex(s, 4)?,
                }
            }
            "ACK" => {
                count(s, 3)?;
                ModemSentence::Ack {
                    src: address(s, 0)?,
                    dst: address(s, 1)?,
                    frame: small(s, 2)?,
                }
            }
            "RDP" => {
                count(s, 7)?;
                ModemSentence::Rdp {
                    src: address(s, 0)?,
                    dst: address(s, 1)?,
                    rate: small(s, 2)?,
                    ack: flag(s, 3)?,
                    mini: fdp_frames(field(s, 5)?, "$CARDP mini")?,
                    frames: fdp_frames(field(s, 6)?, "$CARDP data")?,
                }
            }
            "TXP" => ModemSentence::TxStart(s.fields.clone()),
            "TXF" => ModemSentence::TxEnd(s.fields.clone()),
            _ => ModemSentence::Other(s.clone()),
        })
    }

    pub fn to_sentence(&self) -> Sentence {
        let ca = |id: &str, fields: Vec<String>| Sentence::new("CA", id, fields);
        match self {
            ModemSentence::Rev {
                time,
                kind,
                version,
            } => {
                let mut f = vec![time.clone(), kind.clone()];
                if !version.is_empty() {
                    f.push(version.clone());
                }
                ca("REV", f)
            }
            ModemSentence::Err {
                time,
                module,
                code,
                text,
            } => ca(
                "ERR",
                vec![time.clone(), module.clone(), code.clone(), text.clone()],
            ),
            ModemSentence::Msg { kind, params } => {
                let mut f = vec![kind.clone()];
                f.extend(params.iter().cloned());
                ca("MSG", f)
            }
            ModemSentence::Cfg { param, value } => ca("CFG", vec![param.clone(), value.clone()]),
            ModemSentence::Cyc {
                src,
                dst,
                rate,
                ack,
                frames,
            } => ca(
                "CYC",
                vec![
                    "0".into(),
                    src.to_string(),
                    dst.to_string(),
                    rate.to_string(),
                    b(*ack),
                    frames.to_string(),
                ],
            ),
            ModemSentence::Drq {
                time,
                src,
                dst,
                ack,
                bytes,
                frame,
            } => ca(
                "DRQ",
                vec![
                    time.clone(),
                    src.to_string(),
                    dst.to_string(),
                    b(*ack),
                    bytes.to_string(),
                    frame.to_string(),
                ],
            ),
            ModemSentence::Txd {
                src,
                dst,
                ack,
                data,
            } => ca(
                "TXD",
                vec![src.to_string(), dst.to_string(), b(*ack), hex_encode(data)],
            ),
            ModemSentence::Tdp {
                dst,
                rate,
                ack,
                data,
            } => ca(
                "TDP",
                vec![
                    dst.to_string(),
                    rate.to_string(),
                    b(*ack),
                    "0".into(),
                    hex_encode(data),
                ],
            ),
            ModemSentence::Rxd {
                src,
                dst,
                ack,
                frame,
                data,
            } => ca(
                "RXD",
                vec![
                    src.to_string(),
                    dst.to_string(),
                    b(*ack),
                    frame.to_string(),
                    hex_encode(data),
                ],
            ),
            ModemSentence::Ack { src, dst, frame } => ca(
                "ACK",
                vec![
                    src.to_string(),
                    dst.to_string(),
                    frame.to_string(),
                    "1".into(),
                ],
            ),
            ModemSentence::Rdp {
                src,
                dst,
                rate,
                ack,
                mini,
                frames,
            } => ca(
                "RDP",
                vec![
                    src.to_string(),
                    dst.to_string(),
                    rate.to_string(),
                    b(*ack),
                    "0".into(),
                    fdp_text(mini),
                    fdp_text(frames),
                ],
            ),
            ModemSentence::TxStart(f) => ca("TXP", f.clone()),
            ModemSentence::TxEnd(f) => ca("TXF", f.clone()),
            ModemSentence::Other(s) => s.clone(),
        }
    }
}

/// `hhmmss` of an emulator time in seconds (modulo a day).
pub fn hhmmss(seconds: f64) -> String {
    let s = if seconds.is_finite() && seconds > 0.0 {
        (seconds as u64) % 86_400
    } else {
        0
    };
    format!("{:02}{:02}{:02}", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod tests;
