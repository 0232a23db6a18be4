//! The wire types: every message body the nodes exchange, and the envelope each travels in.
//!
//! These are plain old data, independent of `auvnet-science` on purpose: the wire format
//! must not change when the science's internals do, so the nodes convert at the edge. The
//! conventions are the science's all the same (metres, seconds, radians, headings
//! counter-clockwise from +x, target states `[x, vx, y, vy]`, bistatic ranges), so that the
//! conversion is field by field and exact: every float is an f64 and bincode carries its
//! bits unchanged, which the multi-process run needs to reproduce the in-process run.
//!
//! The scan and the simulated time of a message live in its [`Header`], once for every
//! message type, so that deadline and recording logic can read them without knowing the
//! body. Only [`ContactReport`] also carries a scan of its own: it is the unit that crosses
//! acoustic links in a frame without an envelope (see [`crate::compact`]), and a relay may
//! forward it at a later scan than the one its contacts belong to.
//!
//! Every variable-length field has a bound (see [`crate::codec`]), checked on encode and on
//! decode before anything is allocated for it.

use serde::{Deserialize, Serialize};

use crate::codec::bounded;
use crate::names::{NodeName, RunId};

/// A point in the horizontal plane, metres east (x) and north (y).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Position {
    pub x_m: f64,
    pub y_m: f64,
}

/// Where an AUV is and where its array points.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Position,
    /// Radians counter-clockwise from +x.
    pub heading_rad: f64,
}

/// One sonar contact: bistatic range (source to target to receiver) and bearing relative
/// to the array axis ([0, pi] for a towed line array).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Contact {
    pub range_m: f64,
    pub bearing_rad: f64,
}

/// The source pinged (source -> everybody). The header's scan and simulated time are the
/// ping's.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Ping {
    pub source: Position,
}

/// An AUV's navigation at the header's time (AUV -> world, recorder).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Nav {
    pub auv: u32,
    pub pose: Pose,
    pub speed_mps: f64,
}

/// What AUV `auv`'s array heard at the header's ping (world -> that AUV).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Contacts {
    pub auv: u32,
    #[serde(with = "bounded::contacts")]
    pub contacts: Vec<Contact>,
}

/// What an AUV shares with its peers (AUV -> channel -> AUVs): its contacts at scan `scan`
/// and the pose it heard them from, which the peers' likelihood needs.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ContactReport {
    /// The scan the contacts belong to (the header's scan is when the message was sent).
    pub scan: u64,
    /// The sending AUV.
    pub auv: u32,
    pub pose: Pose,
    #[serde(with = "bounded::contacts")]
    pub contacts: Vec<Contact>,
}

/// Which of an AUV's contacts came from the target (ground truth, for the records only).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TargetContact {
    pub auv: u32,
    /// Index into that AUV's [`Contacts::contacts`] of the same scan.
    pub contact: u32,
}

/// The ground truth at the header's scan (world -> recorder).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Truth {
    /// `[x, vx, y, vy]` when the target is present, `None` when it is not.
    pub target: Option<[f64; 4]>,
    /// The AUVs that have a contact from the target this scan; the others have none. The
    /// recorder needs it for the records' `target_detected` and contacts' `from_target`.
    #[serde(with = "bounded::target_contacts")]
    pub target_contacts: Vec<TargetContact>,
}

/// One replica's filter output after fusing the header's scan (AUV -> recorder).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FilterSummary {
    pub auv: u32,
    /// q_k, the posterior probability that the target is present.
    pub presence: f64,
    /// The predicted presence before this scan's data.
    pub predicted_presence: f64,
    /// Posterior mean `[x, vx, y, vy]` given presence.
    pub mean: [f64; 4],
    /// Posterior covariance given presence, `covariance[row][column]`. All 16 entries
    /// rather than the 10 of the upper triangle: the wire then carries exactly what the
    /// filter computed, symmetric to the bit or not, for the equivalence test; the 48
    /// bytes it costs per scan and AUV go to the recorder over loopback.
    pub covariance: [[f64; 4]; 4],
    /// 1 / sum w^2 after the update, before resampling.
    pub effective_sample_size: f64,
    /// ln I, the log of the measurement likelihood ratio of presence against absence.
    pub log_likelihood_ratio: f64,
    /// The posterior weight given presence outside the surveillance area (0 by construction).
    pub mass_outside_area: f64,
}

/// An AUV's planning decision at the header's scan (AUV -> recorder).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Plan {
    pub auv: u32,
    /// The chosen arc: a speed and a heading change per scan.
    pub speed_mps: f64,
    pub heading_change_rad: f64,
    /// The poses at the next scans along the arc.
    #[serde(with = "bounded::plan_poses")]
    pub poses: Vec<Pose>,
    /// The expected cost-to-go of the arc.
    pub expected_cost: f64,
    /// Whether every pose of the arc is admissible (false only when none was).
    pub admissible: bool,
}

/// Messages the link model blocked, by reason (MOOS-IvP uFldNodeComms's where they mean
/// the same).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct BlockCounts {
    /// Beyond `comms_range`.
    pub too_far: u64,
    /// Lost to `drop_percentage` or the frame error rate.
    pub dropped: u64,
    /// Longer than `max_msg_length`.
    pub too_long: u64,
    /// Sooner than `min_msg_interval` after the previous one.
    pub too_soon: u64,
    /// Collided with another transmission (half-duplex, TDMA).
    pub collided: u64,
    /// Arrived after its scan's update and could not be used.
    pub late: u64,
}

impl BlockCounts {
    pub fn total(&self) -> u64 {
        self.too_far + self.dropped + self.too_long + self.too_soon + self.collided + self.late
    }
}

/// The counts of one directed link, since the start of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkCounts {
    pub from: u32,
    pub to: u32,
    pub sent: u64,
    pub delivered: u64,
    pub blocked: BlockCounts,
    /// Contacts the sender's frames left out (`link.encoding = "compact"`): every frame
    /// goes to every peer, so each of a sender's links carries its total.
    pub cut_contacts: u64,
}

/// Every link's counts (channel -> recorder). Cumulative since the start of the run, so a
/// lost or late stats message loses nothing: the next one has it all.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkStats {
    #[serde(with = "bounded::links")]
    pub links: Vec<LinkCounts>,
}

/// A sample of one replica's particle positions at the header's scan, for the posterior
/// figures (AUV -> recorder, at the scenario's snapshot scans only).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Snapshot {
    pub auv: u32,
    pub presence: f64,
    #[serde(with = "bounded::snapshot_positions")]
    pub positions: Vec<Position>,
}

/// One particle of a [`Particles`] cloud: where it is and its share of the posterior.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct WeightedPosition {
    pub position: Position,
    pub weight: f64,
}

/// A bounded subsample of one replica's particles at the header's scan, drawn
/// systematically by weight, for the recording (AUV -> recorder, every scan but the
/// snapshot scans, which carry the [`Snapshot`] instead).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Particles {
    pub auv: u32,
    #[serde(with = "bounded::cloud_points")]
    pub points: Vec<WeightedPosition>,
}

/// One report a receiver is to fuse: its sender and the scan its contacts belong to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ReportId {
    pub auv: u32,
    pub scan: u64,
}

/// The channel has decided the header's scan for AUV `to` (channel -> that AUV): these
/// are every peer report it is to fuse at that scan, on time or late, each published on
/// its link before this. A report not listed is not coming.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkClosed {
    pub to: u32,
    #[serde(with = "bounded::report_ids")]
    pub reports: Vec<ReportId>,
}

/// One modem bridge's counts for one peer: frames of its own AUV's reports sent to the
/// peer (broadcast, so one per report for every peer), their fates, and the peer's frames
/// it heard. Cumulative since the start of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ModemPeerCounts {
    pub peer: u32,
    pub sent: u64,
    pub acknowledged: u64,
    pub failed: u64,
    pub received: u64,
    pub duplicate: u64,
    pub undecodable: u64,
    /// The peer's frames of scans its AUV would refuse, older than its replay depth,
    /// dropped at the bridge.
    pub late: u64,
    /// Contacts left out of the frames sent to the peer, the frame holding no more.
    pub cut_contacts: u64,
}

/// What a bridge's modem driver saw on its line, whatever the peer: the faults of the
/// link to the modem itself (not of the acoustic links), cumulative since the start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ModemDriverCounts {
    /// Times the bridge (re)connected to its modem, and lost it.
    pub connects: u64,
    pub link_lost: u64,
    /// Sends ended with no modem connected.
    pub not_connected: u64,
    /// Sends the modem never answered, refused (`ERROR`, `$CAERR`) or was busy for.
    pub timed_out: u64,
    pub rejected_error: u64,
    pub rejected_busy: u64,
    /// Commands written again because the modem did not echo them (WHOI).
    pub resends: u64,
    /// Errors the modem reported on its own, and its reboots.
    pub modem_errors: u64,
    pub reboots: u64,
    /// Frames the modem heard but could not decode, and packets that never came whole.
    pub bad_crc: u64,
    pub packet_timeouts: u64,
    /// Lines from the modem with a bad checksum (WHOI), bytes that are no message, messages
    /// that do not parse, lines longer than any message, replies to nothing.
    pub bad_checksum: u64,
    pub garbage: u64,
    pub malformed: u64,
    pub overlong: u64,
    pub unexpected: u64,
}

/// A modem bridge's counts per peer and its driver's (bridge of `auv` -> recorder).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ModemStats {
    pub auv: u32,
    #[serde(with = "bounded::modem_peers")]
    pub peers: Vec<ModemPeerCounts>,
    pub driver: ModemDriverCounts,
}

/// One AUV's missed scans.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AuvMisses {
    pub auv: u32,
    pub misses: u64,
}

/// The schedule is over (source -> everybody): the header's scan is the last one pinged.
/// The recorder then completes the records with the AUVs that took part, so that a dead
/// AUV does not keep the run from being written.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RunEnd {
    #[serde(with = "bounded::auv_misses")]
    pub misses: Vec<AuvMisses>,
}

/// One receiver's data of a scan as a replica's filter keeps it (for its next births):
/// the array's pose and kind, the source, the contacts.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ReceiverData {
    pub pose: Pose,
    /// A towed line array (port bearing only) or, if false, a full-circle sensor.
    pub towed_line: bool,
    pub source: Position,
    #[serde(with = "bounded::contacts")]
    pub contacts: Vec<Contact>,
}

/// A replica's particle filter between two scans, every bit of it: particles `[x, vx,
/// y, vy]` with their weights, the presence, whether they have been resampled, and the
/// last scan's data.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FilterState {
    pub presence: f64,
    pub resampled: bool,
    #[serde(with = "bounded::particles")]
    pub particles: Vec<[f64; 4]>,
    #[serde(with = "bounded::weights")]
    pub weights: Vec<f64>,
    #[serde(with = "bounded::receivers")]
    pub previous: Vec<ReceiverData>,
}

/// One scan a replica keeps for out-of-sequence work: its filter before the scan's
/// update and the reports fused then.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FusedScan {
    pub scan: u64,
    pub before: FilterState,
    #[serde(with = "bounded::fused_reports")]
    pub reports: Vec<ContactReport>,
}

/// Where an AUV was after fusing `scan`, as its last navigation said.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct NavFix {
    pub scan: u64,
    pub nav: Nav,
}

/// AUV `auv`'s replica after fusing the header's scan (AUV -> a rejoining AUV, as the
/// reply to its query on `auv/<auv>/replica`; and an AUV's own checkpoint file). With the
/// run's `seed` it is the whole of the replica's randomness: every draw is keyed by (seed,
/// scan, purpose). `busy`: the replica holds its own contacts of a later scan not fused
/// yet, so that the fleet is mid-scan and a rejoining AUV should ask again. `nav` is the
/// asker's last navigation as `auv` heard it (in a checkpoint, the AUV's own).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Replica {
    pub auv: u32,
    pub seed: u64,
    pub busy: bool,
    pub filter: FilterState,
    #[serde(with = "bounded::history")]
    pub history: Vec<FusedScan>,
    pub nav: Option<NavFix>,
}

/// Where a rejoining AUV's replica came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RejoinFrom {
    /// A peer's replica, by query.
    Peer,
    /// Its own last checkpoint.
    Checkpoint,
    /// Nothing: a fresh filter, the prior.
    #[default]
    Prior,
}

impl RejoinFrom {
    /// The name `summary.json` and the logs use.
    pub fn name(self) -> &'static str {
        match self {
            RejoinFrom::Peer => "peer",
            RejoinFrom::Checkpoint => "checkpoint",
            RejoinFrom::Prior => "prior",
        }
    }
}

/// AUV `auv` restarted and rejoined the run (AUV -> recorder): its first scan fused after
/// rejoining is the header's scan; its replica came `from` there (`peer`: which one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Rejoin {
    pub auv: u32,
    pub from: RejoinFrom,
    pub peer: Option<u32>,
    /// The scan its replica had fused when restored.
    pub replica_scan: u64,
}

/// How severe a [`LogRecord`] is (tracing's levels but TRACE, which is never recorded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum LogSeverity {
    Debug,
    #[default]
    Info,
    Warn,
    Error,
}

/// One line of a node's log for the recording: the scan the node was at when it logged
/// (its time in the run), the level, the message with its fields, and where in the source
/// it was logged (empty and 0 when unknown). `message` and `file` are at most
/// [`crate::codec::MAX_LOG_TEXT`] bytes each (the node truncates longer ones).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LogRecord {
    pub scan: u64,
    pub level: LogSeverity,
    #[serde(with = "bounded::log_text")]
    pub message: String,
    #[serde(with = "bounded::log_text")]
    pub file: String,
    pub line: u32,
}

/// A batch of the sending node's log lines, in the order logged (node -> recorder, on
/// `log/<node>`). `dropped` counts, since the node started, the lines its bounded queue
/// dropped because the node logged faster than it could send: cumulative, so a lost batch
/// loses nothing of the count.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NodeLog {
    #[serde(with = "bounded::log_lines")]
    pub lines: Vec<LogRecord>,
    pub dropped: u64,
}

/// Which body an envelope carries: the second field on the wire, after the schema
/// version, so that a message published on the wrong key is recognised as such instead of
/// being decoded as something it is not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MsgKind {
    Ping = 1,
    Nav = 2,
    Contacts = 3,
    ContactReport = 4,
    Truth = 5,
    FilterSummary = 6,
    Plan = 7,
    LinkStats = 8,
    Snapshot = 9,
    RunEnd = 10,
    LinkClosed = 11,
    ModemStats = 12,
    Replica = 13,
    Rejoin = 14,
    Particles = 15,
    NodeLog = 16,
}

impl MsgKind {
    pub const ALL: [MsgKind; 16] = [
        MsgKind::Ping,
        MsgKind::Nav,
        MsgKind::Contacts,
        MsgKind::ContactReport,
        MsgKind::Truth,
        MsgKind::FilterSummary,
        MsgKind::Plan,
        MsgKind::LinkStats,
        MsgKind::Snapshot,
        MsgKind::RunEnd,
        MsgKind::LinkClosed,
        MsgKind::ModemStats,
        MsgKind::Replica,
        MsgKind::Rejoin,
        MsgKind::Particles,
        MsgKind::NodeLog,
    ];

    /// The kind of wire tag `tag`, if it is one.
    pub fn from_tag(tag: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|kind| *kind as u8 == tag)
    }
}

/// A message body: a wire type with its kind tag.
pub trait Message: Serialize + serde::de::DeserializeOwned {
    const KIND: MsgKind;
    /// Whether messages of this kind may be up to [`crate::codec::MAX_REPLICA_BYTES`]
    /// rather than [`crate::codec::MAX_MESSAGE_BYTES`] (a whole replica).
    const LARGE: bool = false;
}

macro_rules! messages {
    ($($ty:ident),* $(,)?) => {
        $(impl Message for $ty {
            const KIND: MsgKind = MsgKind::$ty;
            const LARGE: bool = matches!(MsgKind::$ty, MsgKind::Replica);
        })*

        /// Any message body, for a subscriber that takes several kinds on one key
        /// expression (see [`crate::codec::decode_any`]).
        #[derive(Debug, Clone, PartialEq)]
        pub enum Body {
            $($ty($ty),)*
        }

        impl Body {
            pub fn kind(&self) -> MsgKind {
                match self {
                    $(Body::$ty(_) => MsgKind::$ty,)*
                }
            }
        }

        $(impl From<$ty> for Body {
            fn from(body: $ty) -> Self {
                Body::$ty(body)
            }
        })*
    };
}

messages!(
    Ping,
    Nav,
    Contacts,
    ContactReport,
    Truth,
    FilterSummary,
    Plan,
    LinkStats,
    Snapshot,
    RunEnd,
    LinkClosed,
    ModemStats,
    Replica,
    Rejoin,
    Particles,
    NodeLog
);

/// What every message carries besides its body.
///
/// On the wire a message is `schema version (u16) | kind (u8) | header | body`; the
/// version and kind are the codec's (a decoded envelope always has the current version and
/// the kind of its body type), so they are not fields here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub run: RunId,
    /// The node that published this message (a relay names itself, not the origin).
    pub sender: NodeName,
    /// Counts from 0 per sender per key, so receivers can see gaps and duplicates.
    pub seq: u64,
    /// The scan at which the message was published.
    pub scan: u64,
    /// Simulated time of publication, seconds since the start of the run.
    pub sim_time_s: f64,
}

/// A message: header and body.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope<T> {
    pub header: Header,
    pub body: T,
}

impl<T> Envelope<T> {
    pub fn new(header: Header, body: T) -> Self {
        Self { header, body }
    }
}
