//! auvnet's wire format, shared by every node: the message types and their envelope
//! ([`types`]), the validated run ids and node names ([`names`]), the Zenoh key
//! expressions ([`keys`]), the bincode codec between processes with its limits and
//! counters ([`codec`]), and the bit-packed contact report for acoustic modems
//! ([`compact`]).
//!
//! It depends on neither Zenoh nor the science: the nodes own the sessions and convert
//! between these types and the science's, so either side can change without the other.

pub mod codec;
pub mod compact;
pub mod keys;
pub mod names;
pub mod types;

#[cfg(test)]
mod strategies;

pub use codec::{
    decode, decode_any, encode, encode_any, max_bytes_of, DecodeError, DecodeErrorKind,
    DecodeStats, EncodeError, MAX_CLOUD_POINTS, MAX_CONTACTS, MAX_FLEET, MAX_LINKS, MAX_LOG_LINES,
    MAX_LOG_TEXT, MAX_MESSAGE_BYTES, MAX_PARTICLES, MAX_PLAN_POSES, MAX_REPLAY_SCANS,
    MAX_REPLICA_BYTES, MAX_SNAPSHOT_POSITIONS, SCHEMA_VERSION,
};
pub use keys::{KeyError, Pattern, Topic};
pub use names::{NameError, NodeName, RunId};
pub use types::{
    AuvMisses, BlockCounts, Body, Contact, ContactReport, Contacts, Envelope, FilterState,
    FilterSummary, FusedScan, Header, LinkClosed, LinkCounts, LinkStats, LogRecord, LogSeverity,
    Message, ModemDriverCounts, ModemPeerCounts, ModemStats, MsgKind, Nav, NavFix, NodeLog,
    Particles, Ping, Plan, Pose, Position, ReceiverData, Rejoin, RejoinFrom, Replica, ReportId,
    RunEnd, Snapshot, TargetContact, Truth, WeightedPosition,
};
