//! The modem bridge, `auvnet-modem`: one per AUV, beside it on its hull, in place of the
//! channel. It takes its AUV's report of each scan, packs it into the compact frame
//! ([`crate::frame`]), hands it to the modem in the AUV's TDMA slot, and publishes each
//! peer frame the modem hears, decoded, as that peer's report for its AUV.
//!
//! [`Bridge`] is the pure core (time passed in): the slot schedule, the encoding with its
//! cut contacts, the decoding with its refusals, the de-duplication of repeats, and the
//! per-peer counts. The Zenoh and modem shell ([`run`], feature `runtime`) never waits on
//! the modem: a send is handed over and its fate counted when it comes; a modem that is
//! gone is reconnected by `auvnet_modem::Modem` with backoff, its sends ending
//! `NotConnected` meanwhile, and the AUV goes on as under loss.
//!
//! Its window: frames of scans from `depth` before its AUV's latest scan to `SCAN_SLACK`
//! after it, one per peer and scan, so it remembers at most `(depth + SCAN_SLACK + 1) x
//! peers` frames, and queues at most `SCAN_SLACK` reports. `depth` is the AUV's replay
//! depth: its AUV has taken its own report of the latest scan, so it is fusing that scan or
//! a later one, and refuses a frame more than `depth` scans older; such a frame is dropped
//! here and counted `late`, not published for the AUV to refuse.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;

use crate::admission::{Reason, SCAN_SLACK};
use crate::frame::CompactFrame;

/// One peer's counts: the wire's, so that what the bridge counts is what the recorder gets.
/// `sent`, `acknowledged`, `failed` and `cut_contacts` are of its AUV's frames (broadcast:
/// every peer's count); `received`, `duplicate`, `undecodable` and `late` of the peer's.
pub use auvnet_msgs::ModemPeerCounts as PeerCounts;

/// What became of one send, as the bridge counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// On the water, nothing more known (no acknowledgement asked).
    Sent,
    /// On the water and acknowledged.
    Acknowledged,
    /// Never on the water, or not acknowledged.
    Failed,
}

/// A frame for the modem.
#[derive(Debug, Clone, PartialEq)]
pub struct Send {
    pub scan: u64,
    pub frame: Vec<u8>,
    /// Indices of the report's contacts the frame left out.
    pub cut: Vec<usize>,
}

/// The bridge of AUV `own`.
#[derive(Debug, Clone)]
pub struct Bridge {
    own: u32,
    peers: BTreeSet<u32>,
    frame: CompactFrame,
    slot: Duration,
    depth: u64,
    queued: VecDeque<(Instant, ContactReport)>,
    /// The latest scan its AUV reported (0 before the first).
    latest: u64,
    /// (peer, scan) of the frames published, within the window.
    heard: BTreeSet<(u64, u32)>,
    counts: BTreeMap<u32, PeerCounts>,
    /// Reports no frame could hold (a value outside the frame's fields).
    pub unframed: u64,
    /// Reports dropped because SCAN_SLACK were already waiting for their slots.
    pub overflowed: u64,
    /// Frames from an address that is no peer's, or of scans too far ahead.
    pub strangers: u64,
    pub out_of_window: u64,
}

impl Bridge {
    /// The bridge of AUV `own` in `fleet`, sending `slot` after each report (its TDMA
    /// slot after the ping), taking frames up to `depth` scans old (its AUV's replay
    /// depth).
    pub fn new(
        own: u32,
        fleet: impl IntoIterator<Item = u32>,
        frame: CompactFrame,
        slot: Duration,
        depth: u64,
    ) -> Self {
        let peers: BTreeSet<u32> = fleet.into_iter().filter(|&a| a != own).collect();
        Self {
            own,
            counts: peers
                .iter()
                .map(|&peer| {
                    let counts = PeerCounts {
                        peer,
                        ..Default::default()
                    };
                    (peer, counts)
                })
                .collect(),
            peers,
            frame,
            slot,
            depth,
            queued: VecDeque::new(),
            latest: 0,
            heard: BTreeSet::new(),
            unframed: 0,
            overflowed: 0,
            strangers: 0,
            out_of_window: 0,
        }
    }

    /// The acoustic address of AUV `auv` (the emulator's: `auv + 1`).
    pub fn address_of(auv: u32) -> Option<u8> {
        u8::try_from(auv).ok()?.checked_add(1)
    }

    /// Its AUV's report of a new scan, heard at `now` (just after the ping).
    pub fn on_report(&mut self, report: ContactReport, now: Instant) -> Result<(), Reason> {
        if report.auv != self.own {
            return Err(Reason::WrongId);
        }
        if report.scan <= self.latest {
            return Err(if report.scan == self.latest {
                Reason::Duplicate
            } else {
                Reason::OutOfWindow
            });
        }
        if report.scan > self.latest.saturating_add(SCAN_SLACK) && self.latest > 0 {
            return Err(Reason::OutOfWindow);
        }
        self.latest = report.scan;
        if self.queued.len() as u64 >= SCAN_SLACK {
            self.queued.pop_front();
            self.overflowed += 1;
        }
        self.queued.push_back((now + self.slot, report));
        self.heard = self.heard.split_off(&(self.oldest(), 0));
        Ok(())
    }

    /// When the next frame is due.
    pub fn due(&self) -> Option<Instant> {
        self.queued.front().map(|(at, _)| *at)
    }

    /// The frames due at `now`, oldest first.
    pub fn poll(&mut self, now: Instant) -> Vec<Send> {
        let mut out = Vec::new();
        while self.queued.front().is_some_and(|(at, _)| *at <= now) {
            let (_, report) = self.queued.pop_front().expect("looked at above");
            match self.frame.encode(&report) {
                Ok(encoded) => {
                    for c in self.counts.values_mut() {
                        c.cut_contacts += encoded.cut.len() as u64;
                    }
                    if !encoded.cut.is_empty() {
                        tracing::debug!(scan = report.scan, cut = ?encoded.cut, "contacts cut to fit the frame");
                    }
                    out.push(Send {
                        scan: report.scan,
                        frame: encoded.frame,
                        cut: encoded.cut,
                    });
                }
                Err(error) => {
                    self.unframed += 1;
                    tracing::warn!(scan = report.scan, %error, "no frame holds the report");
                }
            }
        }
        out
    }

    /// The fate of a frame sent to every peer.
    pub fn on_outcome(&mut self, outcome: Outcome) {
        for c in self.counts.values_mut() {
            match outcome {
                Outcome::Sent => c.sent += 1,
                Outcome::Acknowledged => {
                    c.sent += 1;
                    c.acknowledged += 1;
                }
                Outcome::Failed => c.failed += 1,
            }
        }
    }

    /// A frame the modem heard from `source`: the peer's report to publish, if it is a
    /// new one.
    pub fn on_frame(&mut self, source: u8, payload: &[u8]) -> Option<ContactReport> {
        let Some(peer) = self
            .peers
            .iter()
            .copied()
            .find(|&p| Self::address_of(p) == Some(source))
        else {
            self.strangers += 1;
            return None;
        };
        let (oldest, newest) = (self.oldest(), self.latest.saturating_add(SCAN_SLACK));
        let counts = self.counts.get_mut(&peer).expect("every peer has counts");
        let report = match self.frame.decode(payload, self.latest) {
            Ok(report) if report.auv == peer => report,
            Ok(report) => {
                tracing::debug!(
                    peer,
                    claimed = report.auv,
                    "a frame whose sender is not its source"
                );
                counts.undecodable += 1;
                return None;
            }
            Err(error) => {
                counts.undecodable += 1;
                if counts.undecodable.is_power_of_two() {
                    tracing::warn!(peer, %error, undecodable = counts.undecodable, "a peer frame that does not decode");
                }
                return None;
            }
        };
        if report.scan < oldest {
            counts.late += 1;
            return None;
        }
        if report.scan > newest {
            self.out_of_window += 1;
            return None;
        }
        if !self.heard.insert((report.scan, peer)) {
            counts.duplicate += 1;
            return None;
        }
        counts.received += 1;
        Some(report)
    }

    /// The oldest scan its AUV may still fold in: `depth` before the latest it reported.
    fn oldest(&self) -> u64 {
        self.latest.saturating_sub(self.depth)
    }

    pub fn counts(&self) -> &BTreeMap<u32, PeerCounts> {
        &self.counts
    }

    /// How many frames it remembers (for the bound on its memory).
    pub fn held(&self) -> usize {
        self.heard.len() + self.queued.len()
    }

    /// The most [`Bridge::held`] can be.
    pub fn capacity(&self) -> usize {
        let scans = (self.depth + SCAN_SLACK + 1) as usize;
        scans * self.peers.len() + SCAN_SLACK as usize
    }
}

/// The bridge's TDMA slot on the wall clock (AUV `i` sends `i` slots after its report):
/// `slot_ms` when given; else the scenario's `link.acoustic.tdma` slot plus guard, scaled
/// as the scan is, by `scan_deadline / scan_period_s` (the ping period over the scan
/// period in real time, the wall-clock budget of a scan in lockstep), so that a slot
/// takes the share of a scan on the wall clock that the scenario gives it; else an
/// eighth of the scan deadline shared by the fleet.
pub fn tdma_slot(
    slot_ms: Option<u64>,
    tdma: Option<auvnet_science::link::Tdma>,
    scan_deadline: Duration,
    scan_period_s: f64,
    fleet: u32,
) -> Result<Duration, String> {
    match (slot_ms, tdma) {
        (Some(ms), _) => Ok(Duration::from_millis(ms)),
        (None, Some(t)) => {
            let scale = scan_deadline.as_secs_f64() / scan_period_s;
            Duration::try_from_secs_f64((t.slot_s + t.guard_s) * scale).map_err(|e| {
                format!(
                    "link.acoustic.tdma: slot {} s + guard {} s, scaled by {scale}: {e}",
                    t.slot_s, t.guard_s
                )
            })
        }
        (None, None) => Ok(scan_deadline / (8 * fleet.max(1))),
    }
}

/// `links.csv` of a run over modems, from every bridge's latest counts: one row per
/// directed link, `from,to,sent,delivered` as with the channel (sent by `from`'s bridge,
/// received and published by `to`'s), then `acknowledged,failed` (of `from`'s sends) and
/// `duplicate,undecodable,late` (of `to`'s receptions) and `cut_contacts` (of `from`'s
/// frames).
pub fn modem_links_csv(fleet: u32, stats: &BTreeMap<u32, auvnet_msgs::ModemStats>) -> String {
    use std::fmt::Write as _;
    let counts = |bridge: u32, peer: u32| {
        stats
            .get(&bridge)
            .and_then(|s| s.peers.iter().find(|p| p.peer == peer))
            .copied()
            .unwrap_or_default()
    };
    let mut csv = String::from(
        "from,to,sent,delivered,acknowledged,failed,duplicate,undecodable,late,cut_contacts\n",
    );
    for from in 0..fleet {
        for to in (0..fleet).filter(|&to| to != from) {
            let (tx, rx) = (counts(from, to), counts(to, from));
            let _ = writeln!(
                csv,
                "{from},{to},{},{},{},{},{},{},{},{}",
                tx.sent,
                rx.received,
                tx.acknowledged,
                tx.failed,
                rx.duplicate,
                rx.undecodable,
                rx.late,
                tx.cut_contacts
            );
        }
    }
    csv
}

/// The header of `modem.csv`: one row per bridge, its modem driver's counts
/// ([`auvnet_msgs::ModemDriverCounts`]), the faults of the line to its modem.
pub const MODEM_CSV_HEADER: &str = "auv,connects,link_lost,not_connected,timed_out,\
rejected_error,rejected_busy,resends,modem_errors,reboots,bad_crc,packet_timeouts,\
bad_checksum,garbage,malformed,overlong,unexpected";

/// `modem.csv` of a run over modems, from every bridge's latest counts (zeros for a bridge
/// never heard from).
pub fn modem_driver_csv(fleet: u32, stats: &BTreeMap<u32, auvnet_msgs::ModemStats>) -> String {
    use std::fmt::Write as _;
    let mut csv = format!("{MODEM_CSV_HEADER}\n");
    for auv in 0..fleet {
        let d = stats.get(&auv).map(|s| s.driver).unwrap_or_default();
        let _ = writeln!(
            csv,
            "{auv},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            d.connects,
            d.link_lost,
            d.not_connected,
            d.timed_out,
            d.rejected_error,
            d.rejected_busy,
            d.resends,
            d.modem_errors,
            d.reboots,
            d.bad_crc,
            d.packet_timeouts,
            d.bad_checksum,
            d.garbage,
            d.malformed,
            d.overlong,
            d.unexpected
        );
    }
    csv
}

#[cfg(feature = "runtime")]
mod node;
#[cfg(feature = "runtime")]
pub use node::{run, BridgeArgs, BridgeConfig, BridgeReport};

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::planner::Pose;
    use auvnet_science::scenario::Scenario;
    use auvnet_science::sensor::Contact;
    use auvnet_science::Vec2;

    const SLOT: Duration = Duration::from_millis(300);

    fn report(auv: u32, scan: u64, contacts: usize) -> ContactReport {
        ContactReport {
            auv,
            scan,
            pose: Pose {
                position: Vec2::new(1000.0 * (auv + 1) as f64, 2000.0),
                heading_rad: 0.5,
            },
            contacts: (0..contacts)
                .map(|i| Contact {
                    range_m: 3000.0 + i as f64,
                    bearing_rad: 1.0,
                })
                .collect(),
        }
    }

    fn frame() -> CompactFrame {
        let s = Scenario::default_collab13(&[]).unwrap();
        CompactFrame::for_scenario(&s, 64).unwrap()
    }

    fn bridge(own: u32) -> Bridge {
        Bridge::new(own, 0..3, frame(), SLOT, 3)
    }

    #[test]
    fn a_report_goes_out_in_its_slot_with_its_cut_contacts_counted() {
        let t = Instant::now();
        let mut b = bridge(1);
        b.on_report(report(1, 1, 20), t).unwrap();
        assert_eq!(b.due(), Some(t + SLOT));
        assert!(b.poll(t + SLOT / 2).is_empty(), "not before its slot");
        let sent = b.poll(t + SLOT);
        assert_eq!(sent.len(), 1);
        assert_eq!(sent[0].cut, vec![17, 18, 19]);
        assert!(sent[0].frame.len() <= 64);
        b.on_outcome(Outcome::Sent);
        b.on_outcome(Outcome::Failed);
        for peer in [0, 2] {
            let c = b.counts()[&peer];
            assert_eq!((c.sent, c.failed, c.cut_contacts), (1, 1, 3));
        }
        assert_eq!(b.on_report(report(1, 1, 0), t), Err(Reason::Duplicate));
        assert_eq!(b.on_report(report(0, 2, 0), t), Err(Reason::WrongId));
    }

    #[test]
    fn a_peer_frame_is_published_once_and_garbage_is_counted() {
        let t = Instant::now();
        let mut sender = bridge(0);
        sender.on_report(report(0, 1, 2), t).unwrap();
        let frame = sender.poll(t + SLOT).remove(0).frame;
        let mut b = bridge(2);
        let got = b
            .on_frame(1, &frame)
            .expect("AUV 0's report, from address 1");
        assert_eq!((got.auv, got.scan, got.contacts.len()), (0, 1, 2));
        assert_eq!(b.on_frame(1, &frame), None);
        assert_eq!(b.counts()[&0].duplicate, 1);
        // From AUV 1's address, but AUV 0's report: not believed.
        assert_eq!(b.on_frame(2, &frame), None);
        assert_eq!(b.counts()[&1].undecodable, 1);
        let mut damaged = frame.clone();
        damaged[0] ^= 0xf0;
        assert_eq!(b.on_frame(1, &damaged), None);
        assert_eq!(b.on_frame(1, &frame[..frame.len() - 1]), None);
        assert_eq!(b.counts()[&0].undecodable, 2);
        assert_eq!(b.counts()[&0].received, 1);
        // Its own address, or nobody's.
        assert_eq!(b.on_frame(3, &frame), None);
        assert_eq!(b.on_frame(9, &frame), None);
        assert_eq!(b.strangers, 2);
    }

    #[test]
    fn the_slot_is_the_scenarios_tdma_scaled_as_the_scan_in_lockstep_and_in_real_time() {
        use auvnet_science::link::Tdma;
        let tdma = Some(Tdma {
            slot_s: 4.0,
            guard_s: 0.5,
        });
        let ms = Duration::from_millis;
        // Lockstep: a 60 s scan in a 3 s deadline, so 4.5 s of slot and guard are 225 ms.
        assert_eq!(tdma_slot(None, tdma, ms(3000), 60.0, 3), Ok(ms(225)));
        // Real time at warp 10: a ping every 6 s, a slot of 450 ms.
        assert_eq!(tdma_slot(None, tdma, ms(6000), 60.0, 3), Ok(ms(450)));
        // --slot-ms wins; without TDMA an eighth of the deadline over the fleet.
        assert_eq!(tdma_slot(Some(100), tdma, ms(3000), 60.0, 3), Ok(ms(100)));
        assert_eq!(tdma_slot(None, None, ms(2400), 60.0, 3), Ok(ms(100)));
        let bad = Some(Tdma {
            slot_s: f64::MAX,
            guard_s: 0.0,
        });
        let err = tdma_slot(None, bad, ms(3000), 1e-3, 3).unwrap_err();
        assert!(err.starts_with("link.acoustic.tdma"), "{err}");
    }

    #[test]
    fn the_links_table_pairs_each_senders_counts_with_its_receivers() {
        let peer = |peer, sent, received, undecodable| auvnet_msgs::ModemPeerCounts {
            peer,
            sent,
            received,
            undecodable,
            late: undecodable * 2,
            cut_contacts: sent * 2,
            ..Default::default()
        };
        let stats: BTreeMap<u32, auvnet_msgs::ModemStats> = [
            (
                0,
                auvnet_msgs::ModemStats {
                    auv: 0,
                    peers: vec![peer(1, 10, 7, 1)],
                    driver: auvnet_msgs::ModemDriverCounts {
                        connects: 2,
                        bad_checksum: 5,
                        resends: 3,
                        overlong: 1,
                        garbage: 4,
                        ..Default::default()
                    },
                },
            ),
            (
                1,
                auvnet_msgs::ModemStats {
                    auv: 1,
                    peers: vec![peer(0, 9, 6, 0)],
                    driver: Default::default(),
                },
            ),
        ]
        .into_iter()
        .collect();
        let csv = modem_links_csv(2, &stats);
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows[1], "0,1,10,6,0,0,0,0,0,20");
        assert_eq!(rows[2], "1,0,9,7,0,0,0,1,2,18");
        // A bridge never heard from: zeros, not a missing row.
        assert_eq!(modem_links_csv(3, &stats).lines().count(), 7);
        // The drivers' counts, one row per bridge.
        let modem = modem_driver_csv(3, &stats);
        let rows: Vec<&str> = modem.lines().collect();
        assert_eq!(rows[0], MODEM_CSV_HEADER);
        assert_eq!(rows[1], "0,2,0,0,0,0,0,3,0,0,0,0,5,4,0,1,0");
        assert_eq!(rows[2], "1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0");
        assert_eq!(rows.len(), 4);
    }

    /// With replay depth 0 (a modem run with no `link.acoustic`) its AUV refuses any frame
    /// of a scan before its latest report's: the bridge drops it and counts it `late`.
    /// With depth 3 the same frame is published, for the AUV to fold in.
    #[test]
    fn frames_older_than_the_auvs_replay_depth_are_dropped_and_counted_late() {
        let t = Instant::now();
        let mut sender = bridge(0);
        let mut frames = Vec::new();
        for scan in 1..=4 {
            sender.on_report(report(0, scan, 1), t).unwrap();
            frames.push(sender.poll(t + SLOT).remove(0).frame);
        }
        for (depth, published) in [(0, vec![4]), (3, vec![1, 2, 3, 4])] {
            let mut b = Bridge::new(2, 0..3, frame(), SLOT, depth);
            for scan in 1..=4 {
                b.on_report(report(2, scan, 0), t).unwrap();
            }
            let got: Vec<u64> = frames
                .iter()
                .filter_map(|f| b.on_frame(1, f))
                .map(|r| r.scan)
                .collect();
            assert_eq!(got, published, "depth {depth}");
            let c = b.counts()[&0];
            assert_eq!(c.late, 4 - published.len() as u64, "depth {depth}");
            assert_eq!((c.received, b.out_of_window), (published.len() as u64, 0));
        }
    }

    #[test]
    fn memory_stays_bounded_over_a_long_run_with_every_frame_repeated() {
        let t = Instant::now();
        let mut senders = [bridge(0), bridge(1)];
        let mut b = bridge(2);
        for scan in 1..=600u64 {
            b.on_report(report(2, scan, 1), t).unwrap();
            b.poll(t + SLOT);
            for (i, s) in senders.iter_mut().enumerate() {
                s.on_report(report(i as u32, scan, 1), t).unwrap();
                let frame = s.poll(t + SLOT).remove(0).frame;
                assert!(b.on_frame(i as u8 + 1, &frame).is_some(), "scan {scan}");
                assert!(b.on_frame(i as u8 + 1, &frame).is_none());
            }
            assert!(b.held() <= b.capacity());
        }
        assert_eq!(b.counts()[&0].received, 600, "scans wrap the 8-bit counter");
        assert_eq!(b.counts()[&1].duplicate, 600);
    }
}
