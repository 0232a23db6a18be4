//! An AUV's inbox of contact reports: its own report of each scan, the peers' reports the
//! channel delivers (each tagged with the scan at which it is to be fused, later than its
//! own scan if its link delayed it), and the channel's word that a scan is closed (the list
//! of every peer report to fuse at it). A scan is released for fusion when its own report
//! is in and the channel closed it and every listed report arrived, or when the
//! wall-clock deadline after its own report expires (then with what is there). Scans are
//! released in order, each once. Time is passed in.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;

/// The reports to fuse at one scan: its own, and the peers' (of this scan or, late, of
/// earlier ones).
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    pub scan: u64,
    pub reports: Vec<ContactReport>,
}

#[derive(Debug, Clone)]
pub struct Inbox {
    own: u32,
    peers: BTreeSet<u32>,
    deadline: Duration,
    own_reports: BTreeMap<u64, (Instant, ContactReport)>,
    /// (scan to fuse at, sender, its scan) -> report.
    delivered: BTreeMap<(u64, u32, u64), ContactReport>,
    closed: BTreeMap<u64, Vec<(u32, u64)>>,
    next: u64,
    misses: BTreeMap<u32, u64>,
    /// Scans released by the deadline before the channel closed them.
    unclosed: u64,
}

impl Inbox {
    /// The inbox of AUV `own` in `fleet`, releasing scans from 1 on.
    pub fn new(own: u32, fleet: impl IntoIterator<Item = u32>, deadline: Duration) -> Self {
        let peers: BTreeSet<u32> = fleet.into_iter().filter(|&a| a != own).collect();
        Self {
            own,
            misses: peers.iter().map(|&a| (a, 0)).collect(),
            peers,
            deadline,
            own_reports: BTreeMap::new(),
            delivered: BTreeMap::new(),
            closed: BTreeMap::new(),
            next: 1,
            unclosed: 0,
        }
    }

    /// Its own report; a stale or duplicate one is ignored (returns false).
    pub fn on_own(&mut self, report: ContactReport, now: Instant) -> bool {
        if report.auv != self.own || report.scan < self.next {
            return false;
        }
        if self.own_reports.contains_key(&report.scan) {
            return false;
        }
        self.own_reports.insert(report.scan, (now, report));
        true
    }

    /// A peer's report, to be fused at `fuse_at`; stale, foreign and duplicate ones are
    /// ignored (returns false).
    pub fn on_peer(&mut self, fuse_at: u64, report: ContactReport) -> bool {
        if !self.peers.contains(&report.auv) || fuse_at < self.next || report.scan > fuse_at {
            return false;
        }
        let key = (fuse_at, report.auv, report.scan);
        if self.delivered.contains_key(&key) {
            return false;
        }
        self.delivered.insert(key, report);
        true
    }

    /// The channel's word: at `scan`, fuse exactly the peer reports `reports` (sender,
    /// scan).
    pub fn on_closed(&mut self, scan: u64, reports: Vec<(u32, u64)>) {
        if scan >= self.next {
            self.closed.entry(scan).or_insert(reports);
        }
    }

    /// When the next scan's deadline expires, if its own report is in.
    pub fn due(&self) -> Option<Instant> {
        self.own_reports
            .get(&self.next)
            .map(|(at, _)| *at + self.deadline)
    }

    /// The next scan, if it can be fused at `now`.
    pub fn poll(&mut self, now: Instant) -> Option<Ready> {
        let due = self.due()?;
        let scan = self.next;
        let complete = self.closed.get(&scan).is_some_and(|listed| {
            listed
                .iter()
                .all(|&(auv, of)| self.delivered.contains_key(&(scan, auv, of)))
        });
        if !complete && now < due {
            return None;
        }
        if !self.closed.contains_key(&scan) {
            self.unclosed += 1;
        }
        self.closed.remove(&scan);
        let (_, own) = self.own_reports.remove(&scan).expect("due() saw it");
        let mut reports = vec![own];
        let keys: Vec<_> = self
            .delivered
            .range((scan, 0, 0)..(scan + 1, 0, 0))
            .map(|(k, _)| *k)
            .collect();
        for key in keys {
            reports.extend(self.delivered.remove(&key));
        }
        for peer in &self.peers {
            if !reports.iter().any(|r| r.auv == *peer && r.scan == scan) {
                *self.misses.entry(*peer).or_insert(0) += 1;
            }
        }
        reports.sort_by_key(|r| (r.auv, r.scan));
        self.next += 1;
        Some(Ready { scan, reports })
    }

    /// Per peer, scans fused without its report of that scan (lost, late or absent).
    pub fn misses(&self) -> &BTreeMap<u32, u64> {
        &self.misses
    }

    pub fn unclosed(&self) -> u64 {
        self.unclosed
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::planner::Pose;
    use auvnet_science::Vec2;

    const DEADLINE: Duration = Duration::from_secs(1);

    fn report(auv: u32, scan: u64) -> ContactReport {
        ContactReport {
            auv,
            scan,
            pose: Pose {
                position: Vec2::new(auv as f64, 0.0),
                heading_rad: 0.0,
            },
            contacts: Vec::new(),
        }
    }

    #[test]
    fn a_scan_is_released_when_the_channel_closed_it_and_its_reports_are_in() {
        let t = Instant::now();
        let mut inbox = Inbox::new(1, [0, 1, 2], DEADLINE);
        inbox.on_peer(1, report(2, 1));
        assert!(inbox.poll(t).is_none(), "own report missing");
        assert!(inbox.on_own(report(1, 1), t));
        assert!(inbox.poll(t).is_none(), "not closed yet");
        inbox.on_closed(1, vec![(0, 1), (2, 1)]);
        assert!(
            inbox.poll(t).is_none(),
            "AUV 0's report is listed but not in"
        );
        inbox.on_peer(2, report(0, 2));
        inbox.on_peer(1, report(0, 1));
        inbox.on_peer(1, report(0, 1)); // a duplicate changes nothing
        let ready = inbox.poll(t).unwrap();
        assert_eq!(ready.scan, 1);
        assert_eq!(
            ready.reports.iter().map(|r| r.auv).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert!(inbox.poll(t).is_none());
        assert!(!inbox.on_own(report(1, 1), t), "stale");
        assert_eq!(inbox.misses().values().sum::<u64>(), 0);
    }

    #[test]
    fn a_late_report_is_released_with_the_scan_it_is_fused_at() {
        let t = Instant::now();
        let mut inbox = Inbox::new(0, [0, 1], DEADLINE);
        inbox.on_own(report(0, 1), t);
        inbox.on_closed(1, vec![]);
        assert_eq!(inbox.poll(t).unwrap().reports.len(), 1);
        assert_eq!(inbox.misses()[&1], 1, "scan 1 fused without AUV 1");
        inbox.on_own(report(0, 2), t);
        inbox.on_peer(2, report(1, 1));
        inbox.on_closed(2, vec![(1, 1)]);
        let ready = inbox.poll(t).unwrap();
        assert_eq!(ready.scan, 2);
        let got: Vec<(u32, u64)> = ready.reports.iter().map(|r| (r.auv, r.scan)).collect();
        assert_eq!(got, [(0, 2), (1, 1)]);
        assert_eq!(
            inbox.misses()[&1],
            2,
            "scan 2 has no report of AUV 1's scan 2"
        );
    }

    #[test]
    fn the_deadline_releases_a_scan_without_the_channels_word_and_counts_the_misses() {
        let t = Instant::now();
        let mut inbox = Inbox::new(0, [0, 1, 2], DEADLINE);
        inbox.on_own(report(0, 1), t);
        inbox.on_peer(1, report(2, 1));
        assert_eq!(inbox.due(), Some(t + DEADLINE));
        assert!(inbox.poll(t + DEADLINE / 2).is_none());
        let ready = inbox.poll(t + DEADLINE).unwrap();
        assert_eq!(ready.reports.len(), 2);
        assert_eq!((inbox.misses()[&1], inbox.misses()[&2]), (1, 0));
        assert_eq!(inbox.unclosed(), 1);
        inbox.on_peer(1, report(7, 2)); // not in the fleet
        inbox.on_own(report(0, 2), t);
        inbox.on_closed(2, vec![]);
        assert_eq!(inbox.poll(t).unwrap().reports.len(), 1);
    }
}
