//! Which messages a node acts on: every decoded message is checked against the run before
//! its body reaches a state machine, and one that fails is counted by reason and dropped.
//!
//! - **The run**: the header's run id must be the node's (the key's already is).
//! - **The role**: each key has one rightful sender ([`rightful_sender`]): only the source
//!   pings and ends the run, only the world publishes truth and contacts, only the channel
//!   delivers reports, closes links and counts them, and only AUV `i` publishes under
//!   `auv/<i>/`, and only the modem bridge on AUV `i`'s hull under `modem/<i>/`. A message whose header names anybody else is dropped, so a buggy or
//!   misaddressed peer can never take the slot of the rightful sender's message.
//! - **The ids**: an AUV id in a key or body must be in the fleet and agree with the key.
//! - **The scan**: each state machine takes scans only within a window around its own
//!   progress (see each one's docs), so that nothing a peer sends can move a schedule ahead,
//!   end a run early, or make a node keep state for scans that will never come.
//!
//! Header fields cannot be trusted against a peer that lies about who it is: keeping such
//! peers out is the work of authenticated links and access control, not of this check.

use std::collections::BTreeMap;
use std::fmt;

use auvnet_msgs::{Header, NodeName, RunId, Topic};

/// Why a message was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Reason {
    /// The header's run id is another run's.
    WrongRun,
    /// The header's sender is not the one node that may publish on the key.
    WrongSender,
    /// An AUV id outside the fleet, or a body that disagrees with its key.
    WrongId,
    /// A scan outside the window the receiver accepts.
    OutOfWindow,
    /// The same message again (a replay or a repeat): the first is kept.
    Duplicate,
    /// A second, different message for a slot the rightful sender already filled.
    Conflict,
    /// A non-finite number where the models need a finite one.
    NotFinite,
    /// A finite number no run can produce: a pose far outside the area, a contact beyond
    /// the largest range a receiver processes.
    Implausible,
    /// A key the node does not subscribe to, or cannot parse.
    UnexpectedKey,
    /// Dropped because a bounded buffer was full.
    Overflow,
}

impl Reason {
    pub const ALL: [Reason; 10] = [
        Reason::WrongRun,
        Reason::WrongSender,
        Reason::WrongId,
        Reason::OutOfWindow,
        Reason::Duplicate,
        Reason::Conflict,
        Reason::NotFinite,
        Reason::Implausible,
        Reason::UnexpectedKey,
        Reason::Overflow,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Reason::WrongRun => "wrong_run",
            Reason::WrongSender => "wrong_sender",
            Reason::WrongId => "wrong_id",
            Reason::OutOfWindow => "out_of_window",
            Reason::Duplicate => "duplicate",
            Reason::Conflict => "conflict",
            Reason::NotFinite => "not_finite",
            Reason::Implausible => "implausible",
            Reason::UnexpectedKey => "unexpected_key",
            Reason::Overflow => "overflow",
        }
    }
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Dropped messages, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Rejections {
    counts: BTreeMap<Reason, u64>,
}

impl Rejections {
    pub fn count(&mut self, reason: Reason) {
        self.add(reason, 1);
    }

    /// Counts `n` messages refused for `reason`.
    pub fn add(&mut self, reason: Reason, n: u64) {
        if n > 0 {
            let slot = self.counts.entry(reason).or_insert(0);
            *slot = slot.saturating_add(n);
        }
    }

    /// Counts `result`'s reason if it is an error; true if it is Ok.
    pub fn admit(&mut self, result: Result<(), Reason>) -> bool {
        match result {
            Ok(()) => true,
            Err(reason) => {
                self.count(reason);
                false
            }
        }
    }

    pub fn of(&self, reason: Reason) -> u64 {
        self.counts.get(&reason).copied().unwrap_or(0)
    }

    pub fn total(&self) -> u64 {
        self.counts.values().fold(0, |a, &b| a.saturating_add(b))
    }

    /// Adds another node part's counts.
    pub fn absorb(&mut self, other: &Rejections) {
        for (&reason, &n) in &other.counts {
            let slot = self.counts.entry(reason).or_insert(0);
            *slot = slot.saturating_add(n);
        }
    }
}

impl fmt::Display for Rejections {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.counts.is_empty() {
            return f.write_str("none");
        }
        let parts: Vec<String> = self
            .counts
            .iter()
            .map(|(reason, n)| format!("{reason} {n}"))
            .collect();
        f.write_str(&parts.join(", "))
    }
}

/// The one node that may publish on `topic`; `None` for a liveliness token (each node
/// declares its own, and Zenoh, not a header, carries it).
pub fn rightful_sender(topic: &Topic) -> Option<NodeName> {
    Some(match topic {
        Topic::Ping | Topic::End => NodeName::source(),
        Topic::Written => NodeName::recorder(),
        Topic::Contacts { .. } | Topic::Truth => NodeName::world(),
        Topic::LinkReport { .. } | Topic::LinkClosed { .. } | Topic::LinkStats => {
            NodeName::channel()
        }
        Topic::Nav { auv }
        | Topic::Report { auv }
        | Topic::Summary { auv }
        | Topic::Plan { auv }
        | Topic::Snapshot { auv }
        | Topic::Particles { auv }
        | Topic::Replica { auv }
        | Topic::Rejoin { auv } => NodeName::auv(*auv),
        // What a modem heard for AUV `to` comes from the bridge on its hull, nobody else.
        Topic::ModemReport { to: auv, .. } | Topic::ModemStats { auv } => NodeName::modem(*auv),
        // Each node's log lines come from that node alone.
        Topic::Log { node } => node.clone(),
        Topic::Alive { .. } => return None,
    })
}

/// The AUV ids a topic's key names.
fn key_ids(topic: &Topic) -> impl Iterator<Item = u32> {
    let (a, b) = match topic {
        Topic::Nav { auv }
        | Topic::Contacts { auv }
        | Topic::Report { auv }
        | Topic::Summary { auv }
        | Topic::Plan { auv }
        | Topic::Snapshot { auv }
        | Topic::Particles { auv }
        | Topic::Replica { auv }
        | Topic::Rejoin { auv } => (Some(*auv), None),
        Topic::LinkReport { from, to } | Topic::ModemReport { to, from } => {
            (Some(*from), Some(*to))
        }
        Topic::ModemStats { auv } => (Some(*auv), None),
        Topic::LinkClosed { to } => (Some(*to), None),
        Topic::Log { node } => (node_id(node), None),
        Topic::Ping
        | Topic::End
        | Topic::Written
        | Topic::Truth
        | Topic::LinkStats
        | Topic::Alive { .. } => (None, None),
    };
    a.into_iter().chain(b)
}

/// The AUV id of an `auv-<id>` or `modem-<id>` name.
fn node_id(node: &NodeName) -> Option<u32> {
    node.auv_id().or_else(|| {
        let digits = node.as_str().strip_prefix("modem-")?;
        let id: u32 = digits.parse().ok()?;
        (id.to_string() == digits).then_some(id)
    })
}

/// Whether `node` is a name a member of a run has (the source, world, channel, recorder,
/// an AUV or a modem bridge; the ids are checked against the fleet apart).
fn is_member_name(node: &NodeName) -> bool {
    [
        NodeName::SOURCE,
        NodeName::WORLD,
        NodeName::CHANNEL,
        NodeName::RECORDER,
    ]
    .contains(&node.as_str())
        || node_id(node).is_some()
}

/// The checks every message passes whatever its body: the run, the rightful sender, and
/// the key's AUV ids in a fleet of `fleet`.
pub fn check_header(header: &Header, topic: &Topic, run: &RunId, fleet: u32) -> Result<(), Reason> {
    if &header.run != run {
        return Err(Reason::WrongRun);
    }
    if key_ids(topic).any(|id| id >= fleet) {
        return Err(Reason::WrongId);
    }
    // A log key names its node: only a member's, so that the names a receiver keeps a
    // queue for stay the run's.
    if let Topic::Log { node } = topic {
        if !is_member_name(node) {
            return Err(Reason::WrongId);
        }
    }
    match rightful_sender(topic) {
        Some(sender) if sender == header.sender => Ok(()),
        Some(_) => Err(Reason::WrongSender),
        None => Err(Reason::UnexpectedKey),
    }
}

/// The numbers a pose or a contact from the network may hold: finite; a position within
/// the area widened by its diagonal on every side (an AUV heading back in may be a little
/// outside, one 10^30 m away is a bug that would overflow the acoustic tables); a contact
/// within the largest bistatic range a receiver processes, its bearing within [-pi, pi].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plausible {
    x: (f64, f64),
    y: (f64, f64),
    max_range_m: f64,
}

impl Plausible {
    pub fn new(area: &auvnet_science::Area, max_range_m: f64) -> Self {
        let margin = area.width_m().hypot(area.height_m());
        Self {
            x: (area.x_min_m - margin, area.x_max_m + margin),
            y: (area.y_min_m - margin, area.y_max_m + margin),
            max_range_m,
        }
    }

    pub fn pose(&self, pose: &auvnet_msgs::Pose) -> Result<(), Reason> {
        let (x, y) = (pose.position.x_m, pose.position.y_m);
        if !(x.is_finite() && y.is_finite() && pose.heading_rad.is_finite()) {
            return Err(Reason::NotFinite);
        }
        let inside = (self.x.0..=self.x.1).contains(&x) && (self.y.0..=self.y.1).contains(&y);
        if inside {
            Ok(())
        } else {
            Err(Reason::Implausible)
        }
    }

    pub fn contact(&self, contact: &auvnet_msgs::Contact) -> Result<(), Reason> {
        let (range, bearing) = (contact.range_m, contact.bearing_rad);
        if !(range.is_finite() && bearing.is_finite()) {
            return Err(Reason::NotFinite);
        }
        let pi = std::f64::consts::PI;
        if (0.0..=self.max_range_m).contains(&range) && (-pi..=pi).contains(&bearing) {
            Ok(())
        } else {
            Err(Reason::Implausible)
        }
    }

    /// A report: its pose and every contact.
    pub fn report(&self, report: &auvnet_msgs::ContactReport) -> Result<(), Reason> {
        self.pose(&report.pose)?;
        report.contacts.iter().try_for_each(|c| self.contact(c))
    }
}

/// A closed range of scans a state machine accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub first: u64,
    pub last: u64,
}

impl Window {
    /// From `first` to `ahead` scans after it (saturating).
    pub fn ahead(first: u64, ahead: u64) -> Self {
        Self {
            first,
            last: first.saturating_add(ahead),
        }
    }

    pub fn check(&self, scan: u64) -> Result<(), Reason> {
        if (self.first..=self.last).contains(&scan) {
            Ok(())
        } else {
            Err(Reason::OutOfWindow)
        }
    }
}

/// How far ahead of its own progress a node takes messages, beyond the out-of-sequence
/// depth: in lockstep the nodes of a run are within a scan or two of each other, and a
/// node further behind than this loses what is beyond it (it is charged the misses).
pub const SCAN_SLACK: u64 = 8;

#[cfg(test)]
mod tests {
    use super::*;

    fn header(sender: NodeName) -> Header {
        Header {
            run: RunId::new("r").unwrap(),
            sender,
            seq: 0,
            scan: 1,
            sim_time_s: 60.0,
        }
    }

    #[test]
    fn each_key_has_one_rightful_sender() {
        let run = RunId::new("r").unwrap();
        let cases = [
            (Topic::Ping, NodeName::source()),
            (Topic::End, NodeName::source()),
            (Topic::Written, NodeName::recorder()),
            (Topic::Truth, NodeName::world()),
            (Topic::Contacts { auv: 1 }, NodeName::world()),
            (Topic::LinkClosed { to: 1 }, NodeName::channel()),
            (Topic::LinkReport { from: 0, to: 1 }, NodeName::channel()),
            (Topic::LinkStats, NodeName::channel()),
            (Topic::Nav { auv: 1 }, NodeName::auv(1)),
            (Topic::Report { auv: 0 }, NodeName::auv(0)),
            (Topic::Summary { auv: 1 }, NodeName::auv(1)),
            (Topic::Plan { auv: 1 }, NodeName::auv(1)),
            (Topic::Snapshot { auv: 1 }, NodeName::auv(1)),
            (Topic::Particles { auv: 1 }, NodeName::auv(1)),
            (
                Topic::Log {
                    node: NodeName::auv(1),
                },
                NodeName::auv(1),
            ),
            (
                Topic::Log {
                    node: NodeName::world(),
                },
                NodeName::world(),
            ),
        ];
        let everybody = [
            NodeName::source(),
            NodeName::world(),
            NodeName::channel(),
            NodeName::recorder(),
            NodeName::auv(0),
            NodeName::auv(1),
        ];
        for (topic, rightful) in cases {
            for sender in &everybody {
                let expected = if *sender == rightful {
                    Ok(())
                } else {
                    Err(Reason::WrongSender)
                };
                assert_eq!(
                    check_header(&header(sender.clone()), &topic, &run, 2),
                    expected,
                    "{topic:?} from {sender}"
                );
            }
        }
        let other_run = Header {
            run: RunId::new("other").unwrap(),
            ..header(NodeName::source())
        };
        assert_eq!(
            check_header(&other_run, &Topic::Ping, &run, 2),
            Err(Reason::WrongRun)
        );
        assert_eq!(
            check_header(&header(NodeName::auv(5)), &Topic::Nav { auv: 5 }, &run, 2),
            Err(Reason::WrongId)
        );
        assert_eq!(
            check_header(
                &header(NodeName::channel()),
                &Topic::LinkReport { from: 0, to: 9 },
                &run,
                2
            ),
            Err(Reason::WrongId)
        );
        // A log key of a stranger, or of an AUV or bridge beyond the fleet, is refused even
        // from that name: the receiver keeps queues for the run's members only.
        for stranger in [
            NodeName::new("mallory").unwrap(),
            NodeName::auv(2),
            NodeName::modem(7),
            NodeName::launcher(),
        ] {
            let topic = Topic::Log {
                node: stranger.clone(),
            };
            assert_eq!(
                check_header(&header(stranger), &topic, &run, 2),
                Err(Reason::WrongId)
            );
        }
        let modem = Topic::Log {
            node: NodeName::modem(1),
        };
        assert_eq!(
            check_header(&header(NodeName::modem(1)), &modem, &run, 2),
            Ok(())
        );
    }

    #[test]
    fn windows_saturate_and_counts_add_up() {
        let w = Window::ahead(u64::MAX - 1, 10);
        assert_eq!(w.last, u64::MAX);
        assert!(w.check(u64::MAX).is_ok());
        assert_eq!(Window::ahead(3, 2).check(6), Err(Reason::OutOfWindow));
        assert_eq!(Window::ahead(3, 2).check(2), Err(Reason::OutOfWindow));
        let mut r = Rejections::default();
        assert!(r.admit(Ok(())));
        assert!(!r.admit(Err(Reason::Duplicate)));
        r.count(Reason::Duplicate);
        r.count(Reason::WrongSender);
        assert_eq!((r.of(Reason::Duplicate), r.total()), (2, 3));
        assert_eq!(r.to_string(), "wrong_sender 1, duplicate 2");
    }
}
