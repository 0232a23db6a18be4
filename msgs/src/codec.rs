//! The one codec between processes: bincode 2 through serde, with a size limit on every
//! decode, and the counters of what was decoded and what was refused.
//!
//! Layout of a message: `schema version (u16) | kind (u8) | header | body`, in bincode's
//! standard configuration (little-endian, variable-length integers, f64 as its 8 bytes).
//! The version is decoded and checked before anything else, so that a message of another
//! schema is named as such rather than misread; the kind is checked next, so that a body
//! of the wrong type is never decoded at all.
//!
//! Nothing a peer sends can make a decode panic or allocate without bound: input longer
//! than [`MAX_MESSAGE_BYTES`] is refused unread; every decode runs under bincode's limit of
//! the same size, which refuses any string or byte length prefix claiming more; and every
//! sequence has an element bound (the `MAX_*` constants) checked before its vector is
//! allocated. A decode therefore allocates at most about [`MAX_MESSAGE_BYTES`] besides the
//! decoded value, whatever the bytes. The bounds are sized so that the largest legitimate
//! message of each type fits the limit; the tests encode each at its worst case.

pub(crate) mod bounded;
#[cfg(test)]
mod tests;

use std::fmt;

use bincode::config::{Configuration, Limit, LittleEndian, Varint};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::types::{
    Body, ContactReport, Contacts, Envelope, FilterSummary, Header, LinkClosed, LinkStats, Message,
    ModemStats, MsgKind, Nav, NodeLog, Particles, Ping, Plan, Rejoin, Replica, RunEnd, Snapshot,
    Truth,
};

/// The schema version every message starts with. Bump it on any change to a wire type.
pub const SCHEMA_VERSION: u16 = 7;

/// The largest message, in bytes, that is encoded or decoded: 512 KiB. The largest
/// legitimate message is a [`LinkStats`] of [`MAX_LINKS`] links with every counter at
/// u64::MAX, about 370 KB; everything else is far smaller (a contact report of
/// [`MAX_CONTACTS`] contacts is about 16.5 KB).
pub const MAX_MESSAGE_BYTES: usize = 512 * 1024;

/// Contacts in one [`Contacts`] or [`ContactReport`]: far above what a ping produces
/// (clutter is a few tens per scan), small enough to bound what a decode allocates.
pub const MAX_CONTACTS: usize = 1024;

/// AUVs in one fleet; the largest fleet is 16. Bounds [`crate::types::Truth`]'s
/// target contacts and the link table, and matches the 6-bit AUV id of [`crate::compact`].
pub const MAX_FLEET: usize = 64;

/// Poses in one [`Plan`]: the planning horizon, a handful of scans in practice.
pub const MAX_PLAN_POSES: usize = 256;

/// Particle positions in one [`Snapshot`]: enough to show the shape of a posterior (64 KiB).
pub const MAX_SNAPSHOT_POSITIONS: usize = 4096;

/// Points in one [`Particles`] cloud: the most `recording.particles_per_scan` may ask for
/// (24 bytes each: about 96 KiB at the bound).
pub const MAX_CLOUD_POINTS: usize = 4096;

/// The largest [`Replica`], in bytes: 32 MiB. A replica of the default scenario (10,000
/// particles, 1,000 births, 3 stored scans) is about 2 MB; only this kind may exceed
/// [`MAX_MESSAGE_BYTES`].
pub const MAX_REPLICA_BYTES: usize = 32 * 1024 * 1024;

/// Particles (and weights) in one filter of a [`Replica`]: the particles and births of
/// any scenario the nodes accept.
pub const MAX_PARTICLES: usize = 1 << 18;

/// Stored scans in one [`Replica`]: the deepest out-of-sequence processing.
pub const MAX_REPLAY_SCANS: usize = 32;

/// Lines in one [`NodeLog`] batch: what a node logs between two sends many times over.
pub const MAX_LOG_LINES: usize = 128;

/// Bytes of a [`crate::types::LogRecord`]'s message, and of its file: a line with its
/// fields, a path in the source tree (a node truncates longer ones). A batch at every
/// bound, 128 lines of two 1 KiB strings, is about 264 KB: within [`MAX_MESSAGE_BYTES`].
pub const MAX_LOG_TEXT: usize = 1024;

/// Directed links in one [`LinkStats`]: every ordered pair of a full fleet.
pub const MAX_LINKS: usize = MAX_FLEET * (MAX_FLEET - 1);

type Wire = Configuration<LittleEndian, Varint, Limit<MAX_MESSAGE_BYTES>>;

/// The bincode configuration of every encode and decode. The limit matters to decoding
/// (bincode's standard configuration has none: a length prefix of 2^62 would abort the
/// process); encoding checks the size itself.
const WIRE: Wire = bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>();

/// The configuration of [`Message::LARGE`] kinds.
const WIRE_LARGE: Configuration<LittleEndian, Varint, Limit<MAX_REPLICA_BYTES>> =
    bincode::config::standard().with_limit::<MAX_REPLICA_BYTES>();

/// The size limit of kind `T`.
fn max_bytes<T: Message>() -> usize {
    if T::LARGE {
        MAX_REPLICA_BYTES
    } else {
        MAX_MESSAGE_BYTES
    }
}

/// The size limit of a message of `kind` (what its decode allows).
pub fn max_bytes_of(kind: MsgKind) -> usize {
    if kind == MsgKind::Replica {
        MAX_REPLICA_BYTES
    } else {
        MAX_MESSAGE_BYTES
    }
}

/// Why a message could not be encoded.
#[derive(Debug, Error)]
pub enum EncodeError {
    #[error("encoded message of {len} bytes exceeds the limit of {max}")]
    TooLarge { len: usize, max: usize },
    #[error("too many elements: {0}")]
    TooManyElements(String),
    #[error("bincode: {0}")]
    Bincode(bincode::error::EncodeError),
}

impl From<bincode::error::EncodeError> for EncodeError {
    fn from(error: bincode::error::EncodeError) -> Self {
        match error {
            bincode::error::EncodeError::OtherString(message)
                if message.starts_with(bounded::MARKER) =>
            {
                EncodeError::TooManyElements(message[bounded::MARKER.len()..].to_owned())
            }
            other => EncodeError::Bincode(other),
        }
    }
}

/// Why bytes are not a message. Every variant is a message to count and drop.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("message of {len} bytes exceeds the limit of {max}")]
    TooLarge { len: usize, max: usize },
    #[error("length prefix beyond the limit: {0}")]
    LengthLimit(String),
    #[error("message ends early")]
    Truncated,
    #[error("{extra} bytes after a message of {used}")]
    TrailingBytes { used: usize, extra: usize },
    #[error("schema version {found}, expected {expected}")]
    WrongVersion { found: u16, expected: u16 },
    #[error("message kind tag {found}, expected {expected:?}")]
    WrongKind { found: u8, expected: MsgKind },
    #[error("unknown message kind tag {0}")]
    UnknownKind(u8),
    #[error("malformed message: {0}")]
    Malformed(String),
}

/// The classes of [`DecodeError`] that [`DecodeStats`] counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DecodeErrorKind {
    /// Too large, or a length prefix beyond a limit.
    Oversized,
    Truncated,
    TrailingBytes,
    WrongVersion,
    /// The wrong kind for the key, or no kind at all.
    WrongKind,
    /// Anything else that is not valid bincode of the type: bad tags, bools, UTF-8, names.
    Malformed,
}

impl DecodeErrorKind {
    pub const ALL: [DecodeErrorKind; 6] = [
        DecodeErrorKind::Oversized,
        DecodeErrorKind::Truncated,
        DecodeErrorKind::TrailingBytes,
        DecodeErrorKind::WrongVersion,
        DecodeErrorKind::WrongKind,
        DecodeErrorKind::Malformed,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DecodeErrorKind::Oversized => "oversized",
            DecodeErrorKind::Truncated => "truncated",
            DecodeErrorKind::TrailingBytes => "trailing_bytes",
            DecodeErrorKind::WrongVersion => "wrong_version",
            DecodeErrorKind::WrongKind => "wrong_kind",
            DecodeErrorKind::Malformed => "malformed",
        }
    }
}

impl DecodeError {
    pub fn kind(&self) -> DecodeErrorKind {
        match self {
            DecodeError::TooLarge { .. } | DecodeError::LengthLimit(_) => {
                DecodeErrorKind::Oversized
            }
            DecodeError::Truncated => DecodeErrorKind::Truncated,
            DecodeError::TrailingBytes { .. } => DecodeErrorKind::TrailingBytes,
            DecodeError::WrongVersion { .. } => DecodeErrorKind::WrongVersion,
            DecodeError::WrongKind { .. } | DecodeError::UnknownKind(_) => {
                DecodeErrorKind::WrongKind
            }
            DecodeError::Malformed(_) => DecodeErrorKind::Malformed,
        }
    }
}

impl From<bincode::error::DecodeError> for DecodeError {
    fn from(error: bincode::error::DecodeError) -> Self {
        use bincode::error::DecodeError as B;
        match error {
            B::UnexpectedEnd { .. } => DecodeError::Truncated,
            // The input is within the limit, so only a claimed length can pass it.
            B::LimitExceeded => DecodeError::LengthLimit(
                "a length prefix claims more than the message's size limit".to_owned(),
            ),
            B::OutsideUsizeRange(len) => {
                DecodeError::LengthLimit(format!("a length prefix of {len} exceeds usize"))
            }
            B::OtherString(message) if message.starts_with(bounded::MARKER) => {
                DecodeError::LengthLimit(message[bounded::MARKER.len()..].to_owned())
            }
            other => DecodeError::Malformed(other.to_string()),
        }
    }
}

/// Encodes a message, refusing one that a receiver would refuse for its size.
pub fn encode<T: Message>(envelope: &Envelope<T>) -> Result<Vec<u8>, EncodeError> {
    encode_parts(&envelope.header, &envelope.body)
}

fn encode_parts<T: Message>(header: &Header, body: &T) -> Result<Vec<u8>, EncodeError> {
    let parts = (SCHEMA_VERSION, T::KIND as u8, header, body);
    let bytes = if T::LARGE {
        bincode::serde::encode_to_vec(parts, WIRE_LARGE)?
    } else {
        bincode::serde::encode_to_vec(parts, WIRE)?
    };
    if bytes.len() > max_bytes::<T>() {
        return Err(EncodeError::TooLarge {
            len: bytes.len(),
            max: max_bytes::<T>(),
        });
    }
    Ok(bytes)
}

/// Decodes a message of type `T`, with every check of the module's doc.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<Envelope<T>, DecodeError> {
    let tag = kind_tag(bytes, max_bytes::<T>())?;
    if tag != T::KIND as u8 {
        return Err(DecodeError::WrongKind {
            found: tag,
            expected: T::KIND,
        });
    }
    type Parts<T> = (u16, u8, Header, T);
    let ((_, _, header, body), used): (Parts<T>, usize) = if T::LARGE {
        bincode::serde::decode_from_slice(bytes, WIRE_LARGE)?
    } else {
        bincode::serde::decode_from_slice(bytes, WIRE)?
    };
    if used != bytes.len() {
        return Err(DecodeError::TrailingBytes {
            used,
            extra: bytes.len() - used,
        });
    }
    Ok(Envelope { header, body })
}

/// Decodes a message of whatever kind its tag says.
pub fn decode_any(bytes: &[u8]) -> Result<Envelope<Body>, DecodeError> {
    fn wrap<T: Message + Into<Body>>(bytes: &[u8]) -> Result<Envelope<Body>, DecodeError> {
        let Envelope { header, body } = decode::<T>(bytes)?;
        Ok(Envelope {
            header,
            body: body.into(),
        })
    }
    // The largest limit first; each kind's own is checked by `decode`.
    let tag = kind_tag(bytes, MAX_REPLICA_BYTES)?;
    match MsgKind::from_tag(tag).ok_or(DecodeError::UnknownKind(tag))? {
        MsgKind::Ping => wrap::<Ping>(bytes),
        MsgKind::Nav => wrap::<Nav>(bytes),
        MsgKind::Contacts => wrap::<Contacts>(bytes),
        MsgKind::ContactReport => wrap::<ContactReport>(bytes),
        MsgKind::Truth => wrap::<Truth>(bytes),
        MsgKind::FilterSummary => wrap::<FilterSummary>(bytes),
        MsgKind::Plan => wrap::<Plan>(bytes),
        MsgKind::LinkStats => wrap::<LinkStats>(bytes),
        MsgKind::Snapshot => wrap::<Snapshot>(bytes),
        MsgKind::RunEnd => wrap::<RunEnd>(bytes),
        MsgKind::LinkClosed => wrap::<LinkClosed>(bytes),
        MsgKind::ModemStats => wrap::<ModemStats>(bytes),
        MsgKind::Replica => wrap::<Replica>(bytes),
        MsgKind::Rejoin => wrap::<Rejoin>(bytes),
        MsgKind::Particles => wrap::<Particles>(bytes),
        MsgKind::NodeLog => wrap::<NodeLog>(bytes),
    }
}

/// Encodes a message of whatever kind its body is.
pub fn encode_any(envelope: &Envelope<Body>) -> Result<Vec<u8>, EncodeError> {
    let header = &envelope.header;
    match &envelope.body {
        Body::Ping(body) => encode_parts(header, body),
        Body::Nav(body) => encode_parts(header, body),
        Body::Contacts(body) => encode_parts(header, body),
        Body::ContactReport(body) => encode_parts(header, body),
        Body::Truth(body) => encode_parts(header, body),
        Body::FilterSummary(body) => encode_parts(header, body),
        Body::Plan(body) => encode_parts(header, body),
        Body::LinkStats(body) => encode_parts(header, body),
        Body::Snapshot(body) => encode_parts(header, body),
        Body::RunEnd(body) => encode_parts(header, body),
        Body::LinkClosed(body) => encode_parts(header, body),
        Body::ModemStats(body) => encode_parts(header, body),
        Body::Replica(body) => encode_parts(header, body),
        Body::Rejoin(body) => encode_parts(header, body),
        Body::Particles(body) => encode_parts(header, body),
        Body::NodeLog(body) => encode_parts(header, body),
    }
}

/// Checks the size and the schema version, and returns the kind tag that follows.
fn kind_tag(bytes: &[u8], max: usize) -> Result<u8, DecodeError> {
    if bytes.len() > max {
        return Err(DecodeError::TooLarge {
            len: bytes.len(),
            max,
        });
    }
    let (found, used): (u16, usize) = bincode::serde::decode_from_slice(bytes, WIRE)?;
    if found != SCHEMA_VERSION {
        return Err(DecodeError::WrongVersion {
            found,
            expected: SCHEMA_VERSION,
        });
    }
    let (tag, _): (u8, usize) = bincode::serde::decode_from_slice(&bytes[used..], WIRE)?;
    Ok(tag)
}

/// Counts of decoded messages and of refused ones by [`DecodeErrorKind`], for a node to
/// log and publish: a malformed message is counted and dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecodeStats {
    pub decoded: u64,
    pub oversized: u64,
    pub truncated: u64,
    pub trailing_bytes: u64,
    pub wrong_version: u64,
    pub wrong_kind: u64,
    pub malformed: u64,
}

impl DecodeStats {
    /// Counts the outcome of one decode.
    pub fn record<T>(&mut self, outcome: &Result<T, DecodeError>) {
        match outcome {
            Ok(_) => self.decoded = self.decoded.saturating_add(1),
            Err(error) => self.count_failure(error.kind()),
        }
    }

    pub fn count_failure(&mut self, kind: DecodeErrorKind) {
        let count = self.slot(kind);
        *count = count.saturating_add(1);
    }

    pub fn failures_of(&self, kind: DecodeErrorKind) -> u64 {
        match kind {
            DecodeErrorKind::Oversized => self.oversized,
            DecodeErrorKind::Truncated => self.truncated,
            DecodeErrorKind::TrailingBytes => self.trailing_bytes,
            DecodeErrorKind::WrongVersion => self.wrong_version,
            DecodeErrorKind::WrongKind => self.wrong_kind,
            DecodeErrorKind::Malformed => self.malformed,
        }
    }

    pub fn failures(&self) -> u64 {
        DecodeErrorKind::ALL
            .into_iter()
            .map(|kind| self.failures_of(kind))
            .fold(0, u64::saturating_add)
    }

    /// Adds another node's or subscriber's counts to these.
    pub fn merge(&mut self, other: &DecodeStats) {
        self.decoded = self.decoded.saturating_add(other.decoded);
        for kind in DecodeErrorKind::ALL {
            let count = self.slot(kind);
            *count = count.saturating_add(other.failures_of(kind));
        }
    }

    fn slot(&mut self, kind: DecodeErrorKind) -> &mut u64 {
        match kind {
            DecodeErrorKind::Oversized => &mut self.oversized,
            DecodeErrorKind::Truncated => &mut self.truncated,
            DecodeErrorKind::TrailingBytes => &mut self.trailing_bytes,
            DecodeErrorKind::WrongVersion => &mut self.wrong_version,
            DecodeErrorKind::WrongKind => &mut self.wrong_kind,
            DecodeErrorKind::Malformed => &mut self.malformed,
        }
    }
}

/// `decoded 10, failed 2 (truncated 1, malformed 1)`: one log line.
impl fmt::Display for DecodeStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "decoded {}, failed {}", self.decoded, self.failures())?;
        let mut parts = DecodeErrorKind::ALL
            .into_iter()
            .filter(|kind| self.failures_of(*kind) > 0)
            .map(|kind| format!("{} {}", kind.name(), self.failures_of(kind)))
            .peekable();
        if parts.peek().is_some() {
            write!(f, " ({})", parts.collect::<Vec<_>>().join(", "))?;
        }
        Ok(())
    }
}
