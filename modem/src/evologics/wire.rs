//! The EvoLogics S2C AT interface on the wire, both directions: the messages, their
//! encoders, and two incremental parsers that never split input into lines before a
//! counted payload has been read: `OutputParser` reads what a modem writes (replies,
//! notifications, `+++AT` frames, burst data), `CommandParser` what a host writes
//! (`AT` commands, `+++AT` commands, `AT*SENDIM` with its binary payload).

use std::fmt::Write as _;

use crate::driver::Address;
use crate::text::{find, is_text, parse_f64, parse_i32, parse_u32, parse_u64, parse_u8, show};

/// The TIES prefix: in data mode every command is `+++AT<cmd>` and every reply and
/// notification is framed `+++AT<cmd>:<len>:<body>\r\n`.
pub const TIES: &[u8] = b"+++AT";
/// A line of a reply or notification never comes near this; a longer run without `\r\n`
/// is garbage.
pub const MAX_LINE: usize = 1024;
/// The largest counted payload either parser reads (burst data goes up to 1 kB).
pub const MAX_COUNTED: usize = 4096;
/// A field of a counted message's header (`RECVIM,<len>,<src>,...`) is a number or a flag.
const MAX_FIELD: usize = 24;

/// `ack`, `noack` or `force` in `AT*SENDIM` and `RECVIM`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AckFlag {
    Ack,
    Noack,
    Force,
}

impl AckFlag {
    pub fn as_str(self) -> &'static str {
        match self {
            AckFlag::Ack => "ack",
            AckFlag::Noack => "noack",
            AckFlag::Force => "force",
        }
    }

    pub fn parse(field: &[u8]) -> Option<Self> {
        match field {
            b"ack" => Some(AckFlag::Ack),
            b"noack" => Some(AckFlag::Noack),
            b"force" => Some(AckFlag::Force),
            _ => None,
        }
    }
}

/// Which received-message notification.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RecvKind {
    /// `RECVIM`: an instant message.
    Im,
    /// `RECVIMS`: a synchronous instant message.
    Ims,
    /// `RECVPBM`: a piggy-backed message.
    Pbm,
    /// `RECV`: burst data.
    Burst,
}

impl RecvKind {
    pub fn keyword(self) -> &'static str {
        match self {
            RecvKind::Im => "RECVIM",
            RecvKind::Ims => "RECVIMS",
            RecvKind::Pbm => "RECVPBM",
            RecvKind::Burst => "RECV",
        }
    }
}

/// The two `RECVIM` field orders of the firmware versions in the field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RecvimLayout {
    /// `RECVIM,<len>,<src>,<dst>,<flag>,<duration>,<rssi>,<integrity>,<velocity>,<data>`.
    Standard,
    /// Older firmware: a propagation time before the velocity.
    WithPropagationTime,
}

/// A received frame as the modem reports it. Fields a kind does not carry are `None`.
#[derive(Debug, Clone, PartialEq)]
pub struct Recv {
    pub kind: RecvKind,
    /// The extended-networking packet id (`p<pid>,` before the length).
    pub pid: Option<u32>,
    pub source: Address,
    pub destination: Address,
    /// `RECVIM` only.
    pub flag: Option<AckFlag>,
    /// Microseconds of airtime (`RECVIM`, `RECVIMS`, `RECVPBM`).
    pub duration_us: Option<u64>,
    pub rssi_db: Option<i32>,
    pub integrity: Option<i32>,
    /// Microseconds (`RECV`, and `RECVIM` of older firmware).
    pub propagation_time_us: Option<u64>,
    pub velocity_mps: Option<f64>,
    /// `RECVIMS` only: the sender's timestamp, microseconds.
    pub timestamp_us: Option<u64>,
    /// `RECV` only, bits per second.
    pub bitrate: Option<u32>,
    pub payload: Vec<u8>,
}

impl Recv {
    /// A `RECVIM` in the standard layout with the given link figures.
    pub fn im(source: Address, destination: Address, flag: AckFlag, payload: Vec<u8>) -> Self {
        Recv {
            kind: RecvKind::Im,
            pid: None,
            source,
            destination,
            flag: Some(flag),
            duration_us: Some(0),
            rssi_db: Some(0),
            integrity: Some(0),
            propagation_time_us: None,
            velocity_mps: Some(0.0),
            timestamp_us: None,
            bitrate: None,
            payload,
        }
    }

    pub fn layout(&self) -> RecvimLayout {
        if self.kind == RecvKind::Im && self.propagation_time_us.is_some() {
            RecvimLayout::WithPropagationTime
        } else {
            RecvimLayout::Standard
        }
    }

    /// The notification's bytes, without framing or line end.
    pub fn encode(&self) -> Vec<u8> {
        let mut head = String::from(self.kind.keyword());
        if let Some(pid) = self.pid {
            let _ = write!(head, ",p{pid}");
        }
        let _ = write!(
            head,
            ",{},{},{}",
            self.payload.len(),
            self.source,
            self.destination
        );
        let num = |v: Option<u64>| v.unwrap_or(0);
        let int = |v: Option<i32>| v.unwrap_or(0);
        let velocity = self.velocity_mps.unwrap_or(0.0);
        match self.kind {
            RecvKind::Im => {
                let flag = self.flag.unwrap_or(AckFlag::Noack).as_str();
                let _ = write!(
                    head,
                    ",{flag},{},{},{}",
                    num(self.duration_us),
                    int(self.rssi_db),
                    int(self.integrity)
                );
                if let Some(ptime) = self.propagation_time_us {
                    let _ = write!(head, ",{ptime}");
                }
            }
            RecvKind::Ims => {
                let _ = write!(
                    head,
                    ",{},{},{},{}",
                    num(self.timestamp_us),
                    num(self.duration_us),
                    int(self.rssi_db),
                    int(self.integrity)
                );
            }
            RecvKind::Pbm => {
                let _ = write!(
                    head,
                    ",{},{},{}",
                    num(self.duration_us),
                    int(self.rssi_db),
                    int(self.integrity)
                );
            }
            RecvKind::Burst => {
                let _ = write!(
                    head,
                    ",{},{},{},{}",
                    self.bitrate.unwrap_or(0),
                    int(self.rssi_db),
                    int(self.integrity),
                    num(self.propagation_time_us)
                );
            }
        }
        let _ = write!(head, ",{velocity:.2},");
        let mut bytes = head.into_bytes();
        bytes.extend_from_slice(&self.payload);
        bytes
    }
}

/// A synchronous reply to the command in flight.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reply {
    Ok,
    Error(String),
    Busy(String),
    /// A value (`AT?AL` gives `5`, `ATI0` a version string).
    Value(String),
}

impl Reply {
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Reply::Ok => b"OK".to_vec(),
            Reply::Error(reason) => format!("ERROR {reason}").into_bytes(),
            Reply::Busy(reason) => format!("BUSY {reason}").into_bytes(),
            Reply::Value(v) => v.clone().into_bytes(),
        }
    }
}

/// An asynchronous notification.
#[derive(Debug, Clone, PartialEq)]
pub enum Notification {
    Recv(Recv),
    DeliveredIm(Address),
    FailedIm(Address),
    CanceledIm(Address),
    /// Burst data delivery (`DELIVERED,<cnt>,<dst>`).
    Delivered {
        count: u64,
        destination: Address,
    },
    Failed {
        count: u64,
        destination: Address,
    },
    /// `CANCELEDIMS`, `CANCELEDPBM`, `EXPIREDIMS`.
    Dropped {
        keyword: String,
        destination: Address,
    },
    RecvStart,
    RecvEnd {
        timestamp_us: u64,
        duration_us: u64,
        rssi_db: i32,
        integrity: i32,
    },
    RecvFailed {
        velocity_mps: f64,
        rssi_db: i32,
        integrity: i32,
    },
    SendStart {
        address: Address,
        kind: String,
        duration_us: u64,
        delay_us: u64,
    },
    SendEnd {
        address: Address,
        kind: String,
        timestamp_us: u64,
        duration_us: u64,
    },
    /// `USBLLONG` (16 fields), `USBLANGLES` (13), `USBLPHYD`, `USBLPHYP`.
    Usbl {
        keyword: String,
        values: Vec<f64>,
    },
    /// `ERROR EFAULT`, `ERROR OVERLOAD`: the modem's own trouble, no reply to anything.
    AsyncError(String),
    /// `BITRATE`, `RADDR`, `SRCLEVEL`, `PHYON`, `PHYOFF`, `DROPCNT`, `ECLK`, `RTO`, `STATUS`.
    Other {
        keyword: String,
        params: String,
    },
}

impl Notification {
    /// The notification's bytes, without framing or line end.
    pub fn encode(&self) -> Vec<u8> {
        let text = match self {
            Notification::Recv(r) => return r.encode(),
            Notification::DeliveredIm(d) => format!("DELIVEREDIM,{d}"),
            Notification::FailedIm(d) => format!("FAILEDIM,{d}"),
            Notification::CanceledIm(d) => format!("CANCELEDIM,{d}"),
            Notification::Delivered { count, destination } => {
                format!("DELIVERED,{count},{destination}")
            }
            Notification::Failed { count, destination } => format!("FAILED,{count},{destination}"),
            Notification::Dropped {
                keyword,
                destination,
            } => format!("{keyword},{destination}"),
            Notification::RecvStart => "RECVSTART".to_string(),
            Notification::RecvEnd {
                timestamp_us,
                duration_us,
                rssi_db,
                integrity,
            } => format!("RECVEND,{timestamp_us},{duration_us},{rssi_db},{integrity}"),
            Notification::RecvFailed {
                velocity_mps,
                rssi_db,
                integrity,
            } => format!("RECVFAILED,{velocity_mps:.2},{rssi_db},{integrity}"),
            Notification::SendStart {
                address,
                kind,
                duration_us,
                delay_us,
            } => format!("SENDSTART,{address},{kind},{duration_us},{delay_us}"),
            Notification::SendEnd {
                address,
                kind,
                timestamp_us,
                duration_us,
            } => format!("SENDEND,{address},{kind},{timestamp_us},{duration_us}"),
            Notification::Usbl { keyword, values } => {
                let mut s = keyword.clone();
                for v in values {
                    let _ = write!(s, ",{v}");
                }
                s
            }
            Notification::AsyncError(reason) => format!("ERROR {reason}"),
            Notification::Other { keyword, params } if params.is_empty() => keyword.clone(),
            Notification::Other { keyword, params } => format!("{keyword},{params}"),
        };
        text.into_bytes()
    }
}

/// `+++AT<cmd>:<len>:<body>\r\n`; `cmd` is empty for a notification.
pub fn frame_ties(cmd: &str, body: &[u8]) -> Vec<u8> {
    let mut out = format!("+++AT{cmd}:{}:", body.len()).into_bytes();
    out.extend_from_slice(body);
    out.extend_from_slice(b"\r\n");
    out
}

/// A body as a command-mode line.
pub fn line(body: &[u8]) -> Vec<u8> {
    let mut out = body.to_vec();
    out.extend_from_slice(b"\r\n");
    out
}

/// One message from the modem.
#[derive(Debug, Clone, PartialEq)]
pub enum ModemOutput {
    /// `command` is the name in a `+++AT<cmd>:` frame; `None` in command mode.
    Reply {
        command: Option<String>,
        reply: Reply,
    },
    Notification(Notification),
    /// Data-mode bytes outside any `+++AT` frame: burst data from the remote.
    RawData(Vec<u8>),
}

/// Why input was dropped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParseError {
    /// Bytes that are no message at all.
    Garbage(String),
    /// A message that starts as a known one and does not parse.
    Malformed(String),
    /// A run of bytes longer than any message without its end.
    Overlong(usize),
}

/// Where a counted payload must end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    /// `\r\n` right after it.
    Line,
    /// At the end of a `+++AT` frame's body.
    Exact,
}

enum Counted<T> {
    NeedMore,
    /// The message and the bytes it used.
    Done(T, usize),
    /// Not a valid message; drop this many bytes.
    Bad(String, usize),
}

/// Header fields of a counted message: their byte ranges, and where the payload starts.
struct Fields {
    ranges: Vec<(usize, usize)>,
    data_start: usize,
}

enum Scan {
    NeedMore,
    Ok(Fields),
    Bad(String),
}

/// Scans `count` comma-terminated header fields of at most `MAX_FIELD` bytes from `pos`.
fn scan_fields(buf: &[u8], mut pos: usize, count: usize) -> Scan {
    let mut ranges = Vec::with_capacity(count);
    for _ in 0..count {
        let rest = buf.get(pos..).unwrap_or_default();
        let window = &rest[..rest.len().min(MAX_FIELD + 1)];
        match window.iter().position(|&b| b == b',') {
            Some(len) => {
                let field = &window[..len];
                if field.contains(&b'\r') || field.contains(&b'\n') {
                    return Scan::Bad(format!("line end inside field {}", ranges.len() + 1));
                }
                ranges.push((pos, pos + len));
                pos += len + 1;
            }
            None if window.len() > MAX_FIELD => {
                return Scan::Bad(format!(
                    "field {} longer than {MAX_FIELD} bytes",
                    ranges.len() + 1
                ))
            }
            None if window.contains(&b'\r') || window.contains(&b'\n') => {
                return Scan::Bad(format!("line end inside field {}", ranges.len() + 1))
            }
            None => return Scan::NeedMore,
        }
    }
    Scan::Ok(Fields {
        ranges,
        data_start: pos,
    })
}

/// Whether a payload of `len` bytes from `start` ends as `end` requires.
enum Fit {
    Yes(usize),
    No,
    NeedMore,
}

fn payload_fits(buf: &[u8], start: usize, len: usize, end: End) -> Fit {
    let Some(stop) = start.checked_add(len) else {
        return Fit::No;
    };
    match end {
        End::Exact if stop == buf.len() => Fit::Yes(stop),
        End::Exact => Fit::No,
        End::Line => match buf.get(stop..stop + 2) {
            Some(b"\r\n") => Fit::Yes(stop + 2),
            Some(_) => Fit::No,
            None if stop + 2 > buf.len() => Fit::NeedMore,
            None => Fit::No,
        },
    }
}

/// Reads the fields of a received-message notification into a `Recv`.
fn build_recv(
    buf: &[u8],
    kind: RecvKind,
    pid: Option<u32>,
    fields: &Fields,
    layout: RecvimLayout,
    payload: Vec<u8>,
) -> Result<Recv, String> {
    let f = |i: usize| {
        let (a, b) = fields.ranges[i];
        &buf[a..b]
    };
    let named = |i: usize, what: &str| format!("{} {what} {:?}", kind.keyword(), show(f(i)));
    let address = |i: usize, what: &str| parse_u8(f(i)).ok_or_else(|| named(i, what));
    let unsigned = |i: usize, what: &str| parse_u64(f(i)).ok_or_else(|| named(i, what));
    let signed = |i: usize, what: &str| parse_i32(f(i)).ok_or_else(|| named(i, what));
    let real = |i: usize, what: &str| parse_f64(f(i)).ok_or_else(|| named(i, what));
    let mut recv = Recv {
        kind,
        pid,
        source: address(1, "source")?,
        destination: address(2, "destination")?,
        flag: None,
        duration_us: None,
        rssi_db: None,
        integrity: None,
        propagation_time_us: None,
        velocity_mps: None,
        timestamp_us: None,
        bitrate: None,
        payload,
    };
    match kind {
        RecvKind::Im => {
            recv.flag = Some(AckFlag::parse(f(3)).ok_or_else(|| named(3, "flag"))?);
            recv.duration_us = Some(unsigned(4, "duration")?);
            recv.rssi_db = Some(signed(5, "rssi")?);
            recv.integrity = Some(signed(6, "integrity")?);
            match layout {
                RecvimLayout::Standard => recv.velocity_mps = Some(real(7, "velocity")?),
                RecvimLayout::WithPropagationTime => {
                    recv.propagation_time_us = Some(unsigned(7, "propagation time")?);
                    recv.velocity_mps = Some(real(8, "velocity")?);
                }
            }
        }
        RecvKind::Ims => {
            recv.timestamp_us = Some(unsigned(3, "timestamp")?);
            recv.duration_us = Some(unsigned(4, "duration")?);
            recv.rssi_db = Some(signed(5, "rssi")?);
            recv.integrity = Some(signed(6, "integrity")?);
            recv.velocity_mps = Some(real(7, "velocity")?);
        }
        RecvKind::Pbm => {
            recv.duration_us = Some(unsigned(3, "duration")?);
            recv.rssi_db = Some(signed(4, "rssi")?);
            recv.integrity = Some(signed(5, "integrity")?);
            recv.velocity_mps = Some(real(6, "velocity")?);
        }
        RecvKind::Burst => {
            recv.bitrate = Some(parse_u32(f(3)).ok_or_else(|| named(3, "bitrate"))?);
            recv.rssi_db = Some(signed(4, "rssi")?);
            recv.integrity = Some(signed(5, "integrity")?);
            recv.propagation_time_us = Some(unsigned(6, "propagation time")?);
            recv.velocity_mps = Some(real(7, "velocity")?);
        }
    }
    Ok(recv)
}

/// Header fields before the payload, length included.
fn field_count(kind: RecvKind, layout: RecvimLayout) -> usize {
    match (kind, layout) {
        (RecvKind::Im, RecvimLayout::Standard) => 8,
        (RecvKind::Im, RecvimLayout::WithPropagationTime) => 9,
        (RecvKind::Ims, _) | (RecvKind::Burst, _) => 8,
        (RecvKind::Pbm, _) => 7,
    }
}

/// The keyword of a counted notification at the start of `buf` and the bytes after its
/// comma, or `None` if `buf` does not start with one.
fn recv_keyword(buf: &[u8]) -> Option<(RecvKind, usize)> {
    [RecvKind::Ims, RecvKind::Im, RecvKind::Pbm, RecvKind::Burst]
        .into_iter()
        .find_map(|k| {
            let kw = k.keyword().as_bytes();
            (buf.len() > kw.len() && buf.starts_with(kw) && buf[kw.len()] == b',')
                .then_some((k, kw.len() + 1))
        })
}

/// Parses a counted notification (`RECVIM`, ...) at the start of `buf`. `preferred` is the
/// `RECVIM` layout to try first; the other is tried if the payload does not end where the
/// first one puts its end. Returns the layout that matched when the other one did not.
fn parse_recv(
    buf: &[u8],
    end: End,
    preferred: RecvimLayout,
) -> Counted<(Recv, Option<RecvimLayout>)> {
    let Some((kind, mut pos)) = recv_keyword(buf) else {
        return Counted::Bad("not a received message".into(), 1);
    };
    let skip_bad = |why: String| {
        let skip = match end {
            End::Exact => buf.len(),
            End::Line => find(buf, b"\r\n").map_or(buf.len(), |i| i + 2),
        };
        Counted::Bad(why, skip)
    };
    let mut pid = None;
    if buf.get(pos) == Some(&b'p') {
        match scan_fields(buf, pos, 1) {
            Scan::NeedMore => return Counted::NeedMore,
            Scan::Bad(why) => return skip_bad(why),
            Scan::Ok(f) => {
                let (a, b) = f.ranges[0];
                match parse_u32(&buf[a + 1..b]) {
                    Some(p) => pid = Some(p),
                    None => return skip_bad(format!("bad packet id {:?}", show(&buf[a..b]))),
                }
                pos = f.data_start;
            }
        }
    }
    enum Try {
        Yes(Recv, usize),
        No(String),
        NeedMore,
    }
    let attempt = |layout: RecvimLayout| {
        let fields = match scan_fields(buf, pos, field_count(kind, layout)) {
            Scan::NeedMore => return Try::NeedMore,
            Scan::Bad(why) => return Try::No(why),
            Scan::Ok(f) => f,
        };
        let (a, b) = fields.ranges[0];
        let Some(len) = parse_u64(&buf[a..b])
            .and_then(|l| usize::try_from(l).ok())
            .filter(|&l| l <= MAX_COUNTED)
        else {
            return Try::No(format!("{} length {:?}", kind.keyword(), show(&buf[a..b])));
        };
        match payload_fits(buf, fields.data_start, len, end) {
            Fit::NeedMore => Try::NeedMore,
            Fit::No => Try::No(format!(
                "{} payload of {len} bytes not followed by its end",
                kind.keyword()
            )),
            Fit::Yes(used) => {
                let payload = buf[fields.data_start..fields.data_start + len].to_vec();
                match build_recv(buf, kind, pid, &fields, layout, payload) {
                    Ok(recv) => Try::Yes(recv, used),
                    Err(why) => Try::No(why),
                }
            }
        }
    };
    let other = match preferred {
        RecvimLayout::Standard => RecvimLayout::WithPropagationTime,
        RecvimLayout::WithPropagationTime => RecvimLayout::Standard,
    };
    let first = if kind == RecvKind::Im {
        preferred
    } else {
        RecvimLayout::Standard
    };
    let first_try = attempt(first);
    if kind != RecvKind::Im {
        return match first_try {
            Try::Yes(recv, used) => Counted::Done((recv, None), used),
            Try::NeedMore => Counted::NeedMore,
            Try::No(why) => skip_bad(why),
        };
    }
    match first_try {
        Try::Yes(recv, used) => Counted::Done((recv, None), used),
        // The first layout's payload end proved wrong: the other one, if it fits, is the
        // firmware's.
        Try::No(why) => match attempt(other) {
            Try::Yes(recv, used) => Counted::Done((recv, Some(other)), used),
            Try::NeedMore => Counted::NeedMore,
            Try::No(_) => skip_bad(why),
        },
        // Not all bytes of the first layout's message are here; take the other if its
        // payload already ends where it should (it cannot if the first is `Standard`,
        // whose message is the shorter).
        Try::NeedMore => match attempt(other) {
            Try::Yes(recv, used) => Counted::Done((recv, None), used),
            _ => Counted::NeedMore,
        },
    }
}

fn parse_address(field: &[u8], what: &str) -> Result<Address, String> {
    parse_u8(field).ok_or_else(|| format!("{what} address {:?}", show(field)))
}

/// A complete reply or notification line (no line end).
fn parse_line(line: &[u8]) -> Result<ModemOutput, ParseError> {
    let malformed = |why: String| ParseError::Malformed(why);
    if !is_text(line) {
        return Err(ParseError::Garbage(show(line)));
    }
    // Text, hence UTF-8.
    let text = String::from_utf8_lossy(line).into_owned();
    let reply = |reply| {
        Ok(ModemOutput::Reply {
            command: None,
            reply,
        })
    };
    if text == "OK" {
        return reply(Reply::Ok);
    }
    for (word, is_error) in [("ERROR", true), ("BUSY", false)] {
        if let Some(rest) = text.strip_prefix(word) {
            if rest.is_empty() || rest.starts_with(' ') {
                let reason = rest.trim().to_string();
                if is_error && (reason == "EFAULT" || reason == "OVERLOAD") {
                    return Ok(ModemOutput::Notification(Notification::AsyncError(reason)));
                }
                return reply(if is_error {
                    Reply::Error(reason)
                } else {
                    Reply::Busy(reason)
                });
            }
        }
    }
    let (keyword, params) = match text.split_once(',') {
        Some((k, p)) => (k, p),
        None => (text.as_str(), ""),
    };
    let fields: Vec<&[u8]> = if params.is_empty() {
        Vec::new()
    } else {
        params.split(',').map(str::as_bytes).collect()
    };
    let want = |n: usize| {
        if fields.len() == n {
            Ok(())
        } else {
            Err(malformed(format!(
                "{keyword} has {} fields, expected {n}",
                fields.len()
            )))
        }
    };
    let address = |i: usize, what: &str| parse_address(fields[i], what).map_err(malformed);
    let unsigned = |i: usize, what: &str| {
        parse_u64(fields[i])
            .ok_or_else(|| malformed(format!("{keyword} {what} {:?}", show(fields[i]))))
    };
    let signed = |i: usize, what: &str| {
        parse_i32(fields[i])
            .ok_or_else(|| malformed(format!("{keyword} {what} {:?}", show(fields[i]))))
    };
    let notification = match keyword {
        "DELIVEREDIM" | "FAILEDIM" | "CANCELEDIM" | "CANCELEDIMS" | "CANCELEDPBM"
        | "EXPIREDIMS" => {
            want(1)?;
            let d = address(0, "destination")?;
            match keyword {
                "DELIVEREDIM" => Notification::DeliveredIm(d),
                "FAILEDIM" => Notification::FailedIm(d),
                "CANCELEDIM" => Notification::CanceledIm(d),
                _ => Notification::Dropped {
                    keyword: keyword.to_string(),
                    destination: d,
                },
            }
        }
        "DELIVERED" | "FAILED" => {
            want(2)?;
            let (count, destination) = (unsigned(0, "count")?, address(1, "destination")?);
            if keyword == "DELIVERED" {
                Notification::Delivered { count, destination }
            } else {
                Notification::Failed { count, destination }
            }
        }
        "RECVSTART" => {
            want(0)?;
            Notification::RecvStart
        }
        "RECVEND" => {
            // Some firmware adds a fifth field; the first four are the same.
            if fields.len() < 4 {
                return Err(malformed(format!("RECVEND has {} fields", fields.len())));
            }
            Notification::RecvEnd {
                timestamp_us: unsigned(0, "timestamp")?,
                duration_us: unsigned(1, "duration")?,
                rssi_db: signed(2, "rssi")?,
                integrity: signed(3, "integrity")?,
            }
        }
        "RECVFAILED" => {
            want(3)?;
            Notification::RecvFailed {
                velocity_mps: parse_f64(fields[0]).ok_or_else(|| {
                    malformed(format!("RECVFAILED velocity {:?}", show(fields[0])))
                })?,
                rssi_db: signed(1, "rssi")?,
                integrity: signed(2, "integrity")?,
            }
        }
        "SENDSTART" | "SENDEND" => {
            want(4)?;
            let address = address(0, "address")?;
            let kind = String::from_utf8_lossy(fields[1]).into_owned();
            let (a, b) = (unsigned(2, "time")?, unsigned(3, "time")?);
            if keyword == "SENDSTART" {
                Notification::SendStart {
                    address,
                    kind,
                    duration_us: a,
                    delay_us: b,
                }
            } else {
                Notification::SendEnd {
                    address,
                    kind,
                    timestamp_us: a,
                    duration_us: b,
                }
            }
        }
        "USBLLONG" | "USBLANGLES" | "USBLPHYD" | "USBLPHYP" => {
            let expected = match keyword {
                "USBLLONG" => Some(16),
                "USBLANGLES" => Some(13),
                _ => None,
            };
            if let Some(n) = expected {
                want(n)?;
            }
            let values = fields
                .iter()
                .map(|f| parse_f64(f))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| malformed(format!("{keyword} has a non-numeric field")))?;
            Notification::Usbl {
                keyword: keyword.to_string(),
                values,
            }
        }
        "BITRATE" | "RADDR" | "SRCLEVEL" | "PHYON" | "PHYOFF" | "DROPCNT" | "ECLK" | "RTO"
        | "STATUS" | "RECVSRV" | "RECVPROBE" => Notification::Other {
            keyword: keyword.to_string(),
            params: params.to_string(),
        },
        "RECVIM" | "RECVIMS" | "RECVPBM" | "RECV" => {
            return Err(malformed(format!("{keyword} without its counted payload")))
        }
        _ => return reply(Reply::Value(text)),
    };
    Ok(ModemOutput::Notification(notification))
}

/// A `+++AT` frame's body: a reply to `command`, or a notification when it is empty.
fn parse_body(
    command: &str,
    body: &[u8],
    preferred: RecvimLayout,
) -> Result<(ModemOutput, Option<RecvimLayout>), ParseError> {
    if command.is_empty() && recv_keyword(body).is_some() {
        return match parse_recv(body, End::Exact, preferred) {
            Counted::Done((recv, learned), _) => {
                Ok((ModemOutput::Notification(Notification::Recv(recv)), learned))
            }
            Counted::Bad(why, _) => Err(ParseError::Malformed(why)),
            Counted::NeedMore => Err(ParseError::Malformed("truncated body".into())),
        };
    }
    // A multi-line reply (AT&V) holds line ends inside its counted body.
    if !command.is_empty()
        && body.contains(&b'\n')
        && body
            .iter()
            .all(|&b| b == b'\r' || b == b'\n' || is_text(&[b]))
    {
        return Ok((
            ModemOutput::Reply {
                command: Some(command.to_string()),
                reply: Reply::Value(String::from_utf8_lossy(body).into_owned()),
            },
            None,
        ));
    }
    let output = parse_line(body)?;
    let output = match output {
        ModemOutput::Reply { reply, .. } if !command.is_empty() => ModemOutput::Reply {
            command: Some(command.to_string()),
            reply,
        },
        ModemOutput::Reply { reply, .. } => {
            // A notification frame that holds a reply: keep it as a reply with no command.
            ModemOutput::Reply {
                command: None,
                reply,
            }
        }
        other => other,
    };
    Ok((output, None))
}

/// Incremental reader of a modem's output. Push bytes as they arrive; pull messages.
#[derive(Debug, Clone)]
pub struct OutputParser {
    buf: Vec<u8>,
    /// Data mode: bytes outside `+++AT` frames are burst data.
    data_mode: bool,
    /// The `RECVIM` layout to try first: the configured one, or the last one that a
    /// message proved (its payload did not fit the other).
    preferred: RecvimLayout,
    /// Configured and never changed by what arrives.
    fixed: bool,
}

impl OutputParser {
    /// `layout`: `None` tells the layout of each `RecvIM` by where its `\r\n` falls.
    pub fn new(data_mode: bool, layout: Option<RecvimLayout>) -> Self {
        Self {
            buf: Vec::new(),
            data_mode,
            preferred: layout.unwrap_or(RecvimLayout::Standard),
            fixed: layout.is_some(),
        }
    }

    pub fn set_data_mode(&mut self, data_mode: bool) {
        self.data_mode = data_mode;
    }

    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// Bytes held for a message not yet complete.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// The `RECVIM` layout tried first.
    pub fn preferred_layout(&self) -> RecvimLayout {
        self.preferred
    }

    fn consume(&mut self, n: usize) {
        let n = n.min(self.buf.len());
        self.buf.drain(..n);
    }

    fn learn(&mut self, layout: Option<RecvimLayout>) {
        if let (Some(layout), false) = (layout, self.fixed) {
            self.preferred = layout;
        }
    }

    /// The next complete message, or an error for dropped bytes; `None` until more bytes.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Result<ModemOutput, ParseError>> {
        if self.buf.is_empty() {
            return None;
        }
        if self.buf.starts_with(TIES) {
            return self.next_framed();
        }
        if TIES.starts_with(&self.buf) {
            // "+", "++", ...: wait to see whether a frame starts.
            return None;
        }
        if self.data_mode {
            return self.next_raw();
        }
        self.next_command_mode()
    }

    fn next_raw(&mut self) -> Option<Result<ModemOutput, ParseError>> {
        // Burst data runs to the next possible frame start; a trailing "+", "++", "+++",
        // "+++A" is held until it is known not to start one.
        let buf = &self.buf;
        let mut stop = buf.len();
        for i in 0..buf.len() {
            if buf[i] != b'+' {
                continue;
            }
            let rest = &buf[i..];
            if rest.starts_with(TIES) || TIES.starts_with(rest) {
                stop = i;
                break;
            }
        }
        if stop == 0 {
            return None;
        }
        let data = buf[..stop].to_vec();
        self.consume(stop);
        Some(Ok(ModemOutput::RawData(data)))
    }

    fn next_framed(&mut self) -> Option<Result<ModemOutput, ParseError>> {
        enum Step {
            Wait,
            Drop(usize, String),
            Body {
                command: String,
                start: usize,
                end: usize,
            },
        }
        let step = {
            let buf = &self.buf;
            let after = &buf[TIES.len()..];
            match after.iter().take(17).position(|&b| b == b':') {
                None if after.len() > 16 || after.iter().any(|&b| b == b'\r' || b == b'\n') => {
                    let skip = find(buf, b"\r\n").map_or(buf.len().min(TIES.len() + 17), |i| i + 2);
                    let what = show(&buf[..skip.min(40)]);
                    Step::Drop(
                        skip,
                        format!("+++AT frame without its command's colon: {what}"),
                    )
                }
                None => Step::Wait,
                Some(colon) if !is_text(&after[..colon]) => {
                    Step::Drop(TIES.len(), "+++AT frame command is not text".into())
                }
                Some(colon) => {
                    let len_start = TIES.len() + colon + 1;
                    let len_field = &buf[len_start..];
                    match len_field.iter().take(6).position(|&b| b == b':') {
                        None if len_field.len() >= 6
                            || len_field.iter().any(|b| !b.is_ascii_digit()) =>
                        {
                            Step::Drop(len_start, "+++AT frame length".into())
                        }
                        None => Step::Wait,
                        Some(len_colon) => {
                            let len = parse_u64(&len_field[..len_colon])
                                .and_then(|l| usize::try_from(l).ok())
                                .filter(|&l| l <= MAX_COUNTED);
                            match len {
                                None => Step::Drop(
                                    len_start,
                                    format!(
                                        "+++AT frame length {:?}",
                                        show(&len_field[..len_colon])
                                    ),
                                ),
                                Some(len) => {
                                    let start = len_start + len_colon + 1;
                                    let end = start + len;
                                    match buf.get(end..end + 2) {
                                        None => Step::Wait,
                                        Some(b"\r\n") => Step::Body {
                                            command: String::from_utf8_lossy(&after[..colon])
                                                .into_owned(),
                                            start,
                                            end,
                                        },
                                        // The length does not hold: drop the header and
                                        // read on from there.
                                        Some(_) => Step::Drop(
                                            start,
                                            format!(
                                                "+++AT frame of {len} bytes not followed by \\r\\n"
                                            ),
                                        ),
                                    }
                                }
                            }
                        }
                    }
                }
            }
        };
        match step {
            Step::Wait => None,
            Step::Drop(n, why) => {
                self.consume(n.max(1));
                Some(Err(ParseError::Malformed(why)))
            }
            Step::Body {
                command,
                start,
                end,
            } => {
                let result = parse_body(&command, &self.buf[start..end], self.preferred);
                self.consume(end + 2);
                Some(result.map(|(output, learned)| {
                    self.learn(learned);
                    output
                }))
            }
        }
    }

    fn next_command_mode(&mut self) -> Option<Result<ModemOutput, ParseError>> {
        if recv_keyword(&self.buf).is_some() {
            return match parse_recv(&self.buf, End::Line, self.preferred) {
                Counted::NeedMore if self.buf.len() > MAX_COUNTED + MAX_LINE => {
                    let n = self.buf.len();
                    self.clear();
                    Some(Err(ParseError::Overlong(n)))
                }
                Counted::NeedMore => None,
                Counted::Done((recv, learned), used) => {
                    self.consume(used);
                    self.learn(learned);
                    Some(Ok(ModemOutput::Notification(Notification::Recv(recv))))
                }
                Counted::Bad(why, skip) => {
                    self.consume(skip.max(1));
                    Some(Err(ParseError::Malformed(why)))
                }
            };
        }
        match find(&self.buf, b"\r\n") {
            Some(end) if end > MAX_LINE => {
                self.consume(end + 2);
                Some(Err(ParseError::Overlong(end)))
            }
            Some(end) => {
                let result = parse_line(&self.buf[..end]);
                self.consume(end + 2);
                Some(result)
            }
            None if self.buf.len() > MAX_LINE => {
                // Keep a trailing '\r' that may start the line end.
                let keep = usize::from(self.buf.last() == Some(&b'\r'));
                let n = self.buf.len() - keep;
                self.consume(n);
                Some(Err(ParseError::Overlong(n)))
            }
            None => None,
        }
    }
}

/// The kinds of counted send commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SendKind {
    /// `AT*SENDIM,[p<pid>,]<len>,<dst>,<flag>,<data>`.
    Im,
    /// `AT*SENDIMS,[p<pid>,]<len>,<dst>,<usec>,<data>`.
    Ims,
    /// `AT*SENDPBM,[p<pid>,]<len>,<dst>,<data>`.
    Pbm,
    /// `AT*SEND,[p<pid>,]<len>,<dst>,<data>` (burst).
    Burst,
}

impl SendKind {
    pub fn name(self) -> &'static str {
        match self {
            SendKind::Im => "*SENDIM",
            SendKind::Ims => "*SENDIMS",
            SendKind::Pbm => "*SENDPBM",
            SendKind::Burst => "*SEND",
        }
    }

    fn header_fields(self) -> usize {
        match self {
            SendKind::Im | SendKind::Ims => 3,
            SendKind::Pbm | SendKind::Burst => 2,
        }
    }
}

/// A command from the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// A counted send with its payload.
    Send {
        kind: SendKind,
        pid: Option<u32>,
        destination: Address,
        /// `*SENDIM` only.
        flag: Option<AckFlag>,
        /// `*SENDIMS` only (empty: none).
        timestamp_us: Option<u64>,
        payload: Vec<u8>,
    },
    /// Any other command: `AT!AL5` is `{ name: "!AL", params: "5" }`, `ATI0` is
    /// `{ name: "I", params: "0" }`.
    At { name: String, params: String },
}

impl Command {
    /// The command name that a data-mode reply frame repeats (`+++AT<name>:...`).
    pub fn name(&self) -> &str {
        match self {
            Command::Send { kind, .. } => kind.name(),
            Command::At { name, .. } => name,
        }
    }

    /// The command's bytes after `AT` (or `+++AT`), without a line end.
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Command::Send {
                kind,
                pid,
                destination,
                flag,
                timestamp_us,
                payload,
            } => {
                let mut head = kind.name().to_string();
                if let Some(pid) = pid {
                    let _ = write!(head, ",p{pid}");
                }
                let _ = write!(head, ",{},{destination}", payload.len());
                match kind {
                    SendKind::Im => {
                        let _ = write!(head, ",{}", flag.unwrap_or(AckFlag::Noack).as_str());
                    }
                    SendKind::Ims => match timestamp_us {
                        Some(t) => {
                            let _ = write!(head, ",{t}");
                        }
                        None => head.push(','),
                    },
                    SendKind::Pbm | SendKind::Burst => {}
                }
                head.push(',');
                let mut bytes = head.into_bytes();
                bytes.extend_from_slice(payload);
                bytes
            }
            Command::At { name, params } => format!("{name}{params}").into_bytes(),
        }
    }

    /// The full command as a host writes it: `AT...` or `+++AT...`, then `line_end`.
    pub fn to_bytes(&self, ties: bool, line_end: &[u8]) -> Vec<u8> {
        let mut out = if ties { TIES.to_vec() } else { b"AT".to_vec() };
        out.extend_from_slice(&self.encode());
        out.extend_from_slice(line_end);
        out
    }
}

/// One message from the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostInput {
    /// `ties`: it came as `+++AT...` (its reply is framed).
    Command { ties: bool, command: Command },
    /// Data-mode bytes outside any `+++AT` command: burst data for the remote.
    RawData(Vec<u8>),
}

/// Splits `AT` command text (after `AT`) into name and parameters.
fn split_at_command(text: &[u8]) -> (String, String) {
    let name_len = match text.first() {
        Some(b'?' | b'!' | b'@' | b'&' | b'*' | b'%') => {
            1 + text[1..]
                .iter()
                .take_while(|b| b.is_ascii_uppercase())
                .count()
        }
        Some(b) if b.is_ascii_alphabetic() => 1,
        _ => 0,
    };
    let (name, params) = text.split_at(name_len);
    (
        String::from_utf8_lossy(name).to_ascii_uppercase(),
        String::from_utf8_lossy(params).into_owned(),
    )
}

/// Incremental reader of a host's commands, for the modem side. Host lines end `\n` on
/// TCP, `\r` or `\r\n` on serial; all three are accepted, and empty lines are skipped.
#[derive(Debug, Clone, Default)]
pub struct CommandParser {
    buf: Vec<u8>,
    data_mode: bool,
}

impl CommandParser {
    pub fn new(data_mode: bool) -> Self {
        Self {
            buf: Vec::new(),
            data_mode,
        }
    }

    pub fn set_data_mode(&mut self, data_mode: bool) {
        self.data_mode = data_mode;
    }

    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn clear(&mut self) {
        self.buf.clear();
    }

    fn consume(&mut self, n: usize) {
        let n = n.min(self.buf.len());
        self.buf.drain(..n);
    }

    /// The next complete command, or an error for dropped bytes; `None` until more bytes.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Result<HostInput, ParseError>> {
        // Line ends between commands (the "\n" of a "\r\n" read apart) are no command.
        let skip = self
            .buf
            .iter()
            .take_while(|&&b| b == b'\r' || b == b'\n')
            .count();
        self.consume(skip);
        if self.buf.is_empty() {
            return None;
        }
        let (ties, start) = if self.buf.starts_with(TIES) {
            (true, TIES.len())
        } else if self.data_mode {
            if TIES.starts_with(&self.buf) {
                return None;
            }
            return self.next_raw();
        } else if self.buf.starts_with(b"AT") || self.buf.starts_with(b"at") {
            (false, 2)
        } else if b"AT".starts_with(&self.buf) || TIES.starts_with(&self.buf) {
            return None;
        } else {
            let end = self.buf.iter().position(|&b| b == b'\r' || b == b'\n');
            return match end {
                Some(end) => {
                    let what = show(&self.buf[..end.min(40)]);
                    self.consume(end + 1);
                    Some(Err(ParseError::Garbage(what)))
                }
                None if self.buf.len() > MAX_LINE => {
                    let n = self.buf.len();
                    self.clear();
                    Some(Err(ParseError::Overlong(n)))
                }
                None => None,
            };
        };
        let rest = &self.buf[start..];
        for kind in [SendKind::Ims, SendKind::Im, SendKind::Pbm, SendKind::Burst] {
            let name = kind.name().as_bytes();
            if rest.len() > name.len() && rest.starts_with(name) && rest[name.len()] == b',' {
                return self.next_send(ties, start + name.len() + 1, kind);
            }
            if name.starts_with(rest) || (rest.len() == name.len() && rest == name) {
                // "*SEND" could still become "*SENDIM,": wait.
                if !rest.contains(&b'\r') && !rest.contains(&b'\n') {
                    return None;
                }
            }
        }
        let Some(end) = rest.iter().position(|&b| b == b'\r' || b == b'\n') else {
            if rest.len() > MAX_LINE {
                let n = self.buf.len();
                self.clear();
                return Some(Err(ParseError::Overlong(n)));
            }
            return None;
        };
        let text = &rest[..end];
        let used = start + end + 1;
        if !is_text(text) {
            let what = show(text);
            self.consume(used);
            return Some(Err(ParseError::Malformed(format!(
                "command is not text: {what}"
            ))));
        }
        let (name, params) = split_at_command(text);
        self.consume(used);
        if name.is_empty() && !params.is_empty() {
            return Some(Err(ParseError::Malformed(format!("command {params:?}"))));
        }
        Some(Ok(HostInput::Command {
            ties,
            command: Command::At { name, params },
        }))
    }

    fn next_raw(&mut self) -> Option<Result<HostInput, ParseError>> {
        let buf = &self.buf;
        let mut stop = buf.len();
        for i in 0..buf.len() {
            if buf[i] == b'+' {
                let rest = &buf[i..];
                if rest.starts_with(TIES) || TIES.starts_with(rest) {
                    stop = i;
                    break;
                }
            }
        }
        if stop == 0 {
            return None;
        }
        let data = buf[..stop].to_vec();
        self.consume(stop);
        Some(Ok(HostInput::RawData(data)))
    }

    fn next_send(
        &mut self,
        ties: bool,
        fields_start: usize,
        kind: SendKind,
    ) -> Option<Result<HostInput, ParseError>> {
        let buf = &self.buf;
        let line_end_after = |from: usize| {
            buf.get(from..)
                .and_then(|r| r.iter().position(|&b| b == b'\r' || b == b'\n'))
                .map_or(buf.len(), |i| from + i + 1)
        };
        let bad = |this: &mut Self, why: String, skip: usize| {
            this.consume(skip.max(1));
            Some(Err(ParseError::Malformed(why)))
        };
        let mut pos = fields_start;
        let mut pid = None;
        if buf.get(pos) == Some(&b'p') {
            match scan_fields(buf, pos, 1) {
                Scan::NeedMore => return None,
                Scan::Bad(why) => {
                    let skip = line_end_after(pos);
                    return bad(self, why, skip);
                }
                Scan::Ok(f) => {
                    let (a, b) = f.ranges[0];
                    match parse_u32(&buf[a + 1..b]) {
                        Some(p) => pid = Some(p),
                        None => {
                            let skip = line_end_after(pos);
                            return bad(self, format!("{} packet id", kind.name()), skip);
                        }
                    }
                    pos = f.data_start;
                }
            }
        }
        let fields = match scan_fields(buf, pos, kind.header_fields()) {
            Scan::NeedMore if buf.len() > MAX_LINE => {
                let n = buf.len();
                self.clear();
                return Some(Err(ParseError::Overlong(n)));
            }
            Scan::NeedMore => return None,
            Scan::Bad(why) => {
                let skip = line_end_after(pos);
                return bad(self, format!("{}: {why}", kind.name()), skip);
            }
            Scan::Ok(f) => f,
        };
        let field = |i: usize| {
            let (a, b) = fields.ranges[i];
            &buf[a..b]
        };
        let header_skip = line_end_after(fields.data_start);
        let Some(len) = parse_u64(field(0))
            .and_then(|l| usize::try_from(l).ok())
            .filter(|&l| l <= MAX_COUNTED)
        else {
            let why = format!("{} length {:?}", kind.name(), show(field(0)));
            return bad(self, why, header_skip);
        };
        let Some(destination) = parse_u8(field(1)) else {
            let why = format!("{} destination {:?}", kind.name(), show(field(1)));
            return bad(self, why, header_skip);
        };
        let mut flag = None;
        let mut timestamp_us = None;
        match kind {
            SendKind::Im => match AckFlag::parse(field(2)) {
                Some(f) => flag = Some(f),
                None => {
                    let why = format!("{} flag {:?}", kind.name(), show(field(2)));
                    return bad(self, why, header_skip);
                }
            },
            SendKind::Ims if field(2).is_empty() => {}
            SendKind::Ims => match parse_u64(field(2)) {
                Some(t) => timestamp_us = Some(t),
                None => {
                    let why = format!("{} timestamp {:?}", kind.name(), show(field(2)));
                    return bad(self, why, header_skip);
                }
            },
            SendKind::Pbm | SendKind::Burst => {}
        }
        let stop = fields.data_start + len;
        match buf.get(stop) {
            None => return None,
            Some(b'\r' | b'\n') => {}
            Some(_) => {
                let why = format!(
                    "{} payload of {len} bytes not followed by a line end",
                    kind.name()
                );
                return bad(self, why, header_skip);
            }
        }
        let payload = buf[fields.data_start..stop].to_vec();
        let mut used = stop + 1;
        // "\r\n" after the payload is one line end.
        if buf.get(stop) == Some(&b'\r') && buf.get(stop + 1) == Some(&b'\n') {
            used += 1;
        }
        self.consume(used);
        Some(Ok(HostInput::Command {
            ties,
            command: Command::Send {
                kind,
                pid,
                destination,
                flag,
                timestamp_us,
                payload,
            },
        }))
    }
}

#[cfg(test)]
mod tests;
