//! An AUV's inbox of contact reports: its own report of a scan and its peers', released
//! for fusion when every live peer's report of the scan is in, or when the wall-clock
//! deadline after its own report expires (each absent peer is then charged a miss).
//! Scans are released in order, each once. Time is passed in.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;

/// The reports of one scan, ready to fuse.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    pub scan: u64,
    pub reports: Vec<ContactReport>,
}

#[derive(Debug, Clone)]
pub struct Inbox {
    own: u32,
    peers: BTreeSet<u32>,
    live: BTreeSet<u32>,
    deadline: Duration,
    reports: BTreeMap<u64, BTreeMap<u32, ContactReport>>,
    own_at: BTreeMap<u64, Instant>,
    next: u64,
    misses: BTreeMap<u32, u64>,
}

impl Inbox {
    /// The inbox of AUV `own` in `fleet`, releasing scans from 1 on.
    pub fn new(own: u32, fleet: impl IntoIterator<Item = u32>, deadline: Duration) -> Self {
        let peers: BTreeSet<u32> = fleet.into_iter().filter(|&a| a != own).collect();
        Self {
            own,
            live: peers.clone(),
            misses: peers.iter().map(|&a| (a, 0)).collect(),
            peers,
            deadline,
            reports: BTreeMap::new(),
            own_at: BTreeMap::new(),
            next: 1,
        }
    }

    /// A report, own or a peer's; stale, duplicate and foreign ones are ignored (returns
    /// false).
    pub fn on_report(&mut self, report: ContactReport, now: Instant) -> bool {
        let known = report.auv == self.own || self.peers.contains(&report.auv);
        if !known || report.scan < self.next {
            return false;
        }
        if report.auv == self.own {
            self.own_at.entry(report.scan).or_insert(now);
        } else {
            self.live.insert(report.auv);
        }
        let scan = self.reports.entry(report.scan).or_default();
        if scan.contains_key(&report.auv) {
            return false;
        }
        scan.insert(report.auv, report);
        true
    }

    pub fn on_gone(&mut self, auv: u32) {
        self.live.remove(&auv);
    }

    /// When the next scan's deadline expires, if its own report is in.
    pub fn due(&self) -> Option<Instant> {
        self.own_at.get(&self.next).map(|&at| at + self.deadline)
    }

    /// The next scan, if it can be fused at `now`.
    pub fn poll(&mut self, now: Instant) -> Option<Ready> {
        let due = self.due()?;
        let have = self.reports.get(&self.next)?;
        let all = self.live.iter().all(|a| have.contains_key(a));
        if !all && now < due {
            return None;
        }
        for peer in &self.peers {
            if !have.contains_key(peer) {
                *self.misses.entry(*peer).or_insert(0) += 1;
            }
        }
        let scan = self.next;
        let reports = self
            .reports
            .remove(&scan)
            .map(|m| m.into_values().collect())
            .unwrap_or_default();
        self.own_at.remove(&scan);
        self.next += 1;
        Some(Ready { scan, reports })
    }

    /// Scans at which each peer's report was missing when fused.
    pub fn misses(&self) -> &BTreeMap<u32, u64> {
        &self.misses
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
    fn a_scan_is_released_when_every_peer_reported_in_auv_order() {
        let t = Instant::now();
        let mut inbox = Inbox::new(1, [0, 1, 2], DEADLINE);
        assert!(inbox.on_report(report(2, 1), t));
        assert!(inbox.poll(t).is_none(), "own report missing");
        assert!(inbox.on_report(report(1, 1), t));
        assert!(inbox.poll(t).is_none());
        assert!(!inbox.on_report(report(2, 1), t), "duplicate");
        inbox.on_report(report(0, 2), t);
        inbox.on_report(report(0, 1), t);
        let ready = inbox.poll(t).unwrap();
        assert_eq!(ready.scan, 1);
        assert_eq!(
            ready.reports.iter().map(|r| r.auv).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert!(inbox.poll(t).is_none());
        assert!(!inbox.on_report(report(2, 1), t), "stale");
        assert_eq!(inbox.misses().values().sum::<u64>(), 0);
    }

    #[test]
    fn the_deadline_releases_a_scan_without_a_silent_peer_and_counts_the_miss() {
        let t = Instant::now();
        let mut inbox = Inbox::new(0, [0, 1, 2], DEADLINE);
        inbox.on_report(report(0, 1), t);
        inbox.on_report(report(2, 1), t);
        assert_eq!(inbox.due(), Some(t + DEADLINE));
        assert!(inbox.poll(t + DEADLINE / 2).is_none());
        let ready = inbox.poll(t + DEADLINE).unwrap();
        assert_eq!(ready.reports.len(), 2);
        assert_eq!(inbox.misses()[&1], 1);
        // Seen as gone: not waited for, still counted as missing from the fusion.
        inbox.on_gone(1);
        inbox.on_report(report(0, 2), t);
        inbox.on_report(report(2, 2), t);
        assert_eq!(inbox.poll(t).unwrap().scan, 2);
        assert_eq!(inbox.misses()[&1], 2);
        assert!(!inbox.on_report(report(7, 3), t), "not in the fleet");
    }
}
