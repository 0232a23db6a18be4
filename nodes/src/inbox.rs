//! An AUV's inbox of contact reports: its own report of each scan, the peers' reports the
//! channel delivers (each tagged with the scan at which it is to be fused, later than its
//! own scan if its link delayed it), and the channel's word that a scan is closed (the list
//! of every peer report to fuse at it). A scan is released for fusion when its own report
//! is in and the channel closed it and every listed report arrived, or when the
//! wall-clock deadline after its own report expires (then with what is there). Scans are
//! released in order, each once. Time is passed in.
//!
//! Its window: a delivery or a closing is taken for a scan from the next one to fuse to
//! `depth + SCAN_SLACK` after it, and a delivered report must be of a scan at most `depth`
//! (the out-of-sequence depth) before the one it is fused at; its own report only for the
//! next scan. The first closing of a scan stands (a different one is a conflict). So the
//! inbox holds at most `(depth + SCAN_SLACK + 1) x peers x (depth + 1)` reports, whatever
//! the network sends.
//!
//! Without a channel ([`Inbox::without_channel`], the AUV beside a modem bridge) nobody
//! closes a scan: it is released when every peer's report of that very scan is in, or at
//! the deadline with what arrived; a frame of a scan already released is fused at the
//! next one, out of sequence, within the same depth.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;

use crate::admission::{Reason, Window, SCAN_SLACK};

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
    /// The out-of-sequence depth: how many scans late a delivered report may be.
    depth: u64,
    own_reports: BTreeMap<u64, (Instant, ContactReport)>,
    /// (scan to fuse at, sender, its scan) -> report.
    delivered: BTreeMap<(u64, u32, u64), ContactReport>,
    closed: BTreeMap<u64, Vec<(u32, u64)>>,
    next: u64,
    misses: BTreeMap<u32, u64>,
    /// Scans released by the deadline before the channel closed them.
    unclosed: u64,
    /// Whether a channel closes the scans.
    channel: bool,
    /// How far the next scan's completeness check got: the listed reports (with a
    /// channel) or the peers (without) before this one are known to be in. A report is
    /// only removed when its scan is released, so what was in stays in, and the check,
    /// run after every message, resumes here: O(N) a scan in all, not O(N) a message.
    checked: Checked,
}

/// Where the next scan's completeness check resumes (see [`Inbox::poll`]).
#[derive(Debug, Clone, Copy, Default)]
enum Checked {
    #[default]
    Nothing,
    /// With a channel: the first this many of the scan's listed reports are in.
    Listed(usize),
    /// Without: every peer's report before this peer's is in.
    PeersBefore(u32),
    /// Every one is in.
    All,
}

impl Inbox {
    /// The inbox of AUV `own` in `fleet`, releasing scans from 1 on, taking reports up to
    /// `depth` scans late.
    pub fn new(
        own: u32,
        fleet: impl IntoIterator<Item = u32>,
        deadline: Duration,
        depth: u64,
    ) -> Self {
        let peers: BTreeSet<u32> = fleet.into_iter().filter(|&a| a != own).collect();
        Self {
            own,
            misses: peers.iter().map(|&a| (a, 0)).collect(),
            peers,
            deadline,
            depth,
            own_reports: BTreeMap::new(),
            delivered: BTreeMap::new(),
            closed: BTreeMap::new(),
            next: 1,
            unclosed: 0,
            channel: true,
            checked: Checked::Nothing,
        }
    }

    /// The inbox of an AUV with no channel: scans are released when every peer's report
    /// of the scan is in, or at the deadline.
    pub fn without_channel(
        own: u32,
        fleet: impl IntoIterator<Item = u32>,
        deadline: Duration,
        depth: u64,
    ) -> Self {
        Self {
            channel: false,
            ..Self::new(own, fleet, deadline, depth)
        }
    }

    /// The same inbox releasing scans from `next` on: an AUV that rejoined a run with a
    /// replica fused up to `next - 1`.
    pub fn resuming_at(mut self, next: u64) -> Self {
        self.next = next.max(1);
        self.checked = Checked::Nothing;
        self
    }

    /// Whether its own report of a scan is in and the scan not released yet: the fleet is
    /// in the middle of a scan.
    pub fn busy(&self) -> bool {
        !self.own_reports.is_empty()
    }

    /// The next scan to be released.
    pub fn next_scan(&self) -> u64 {
        self.next
    }

    /// Without a channel: a peer's report as it arrives, fused at its own scan, or at the
    /// next one to release if its own was released already.
    pub fn on_arrival(&mut self, report: ContactReport) -> Result<(), Reason> {
        let fuse_at = report.scan.max(self.next);
        self.on_peer(fuse_at, report)
    }

    /// The scans for which deliveries and closings are taken.
    fn window(&self) -> Window {
        Window::ahead(self.next, self.depth.saturating_add(SCAN_SLACK))
    }

    /// Whether a report of scan `of` may be fused at `at`.
    fn lateness_ok(&self, at: u64, of: u64) -> bool {
        of <= at && at - of <= self.depth
    }

    /// Its own report of the next scan; any other, or a second one, is refused.
    pub fn on_own(&mut self, report: ContactReport, now: Instant) -> Result<(), Reason> {
        if report.auv != self.own {
            return Err(Reason::WrongId);
        }
        if report.scan != self.next {
            return Err(Reason::OutOfWindow);
        }
        if self.own_reports.contains_key(&report.scan) {
            return Err(Reason::Duplicate);
        }
        self.own_reports.insert(report.scan, (now, report));
        Ok(())
    }

    /// A peer's report, to be fused at `fuse_at`.
    pub fn on_peer(&mut self, fuse_at: u64, report: ContactReport) -> Result<(), Reason> {
        if !self.peers.contains(&report.auv) {
            return Err(Reason::WrongId);
        }
        self.window().check(fuse_at)?;
        if !self.lateness_ok(fuse_at, report.scan) {
            return Err(Reason::OutOfWindow);
        }
        let key = (fuse_at, report.auv, report.scan);
        if self.delivered.contains_key(&key) {
            return Err(Reason::Duplicate);
        }
        self.delivered.insert(key, report);
        Ok(())
    }

    /// The channel's word: at `scan`, fuse exactly the peer reports `reports` (sender,
    /// scan). The first word on a scan stands.
    pub fn on_closed(&mut self, scan: u64, mut reports: Vec<(u32, u64)>) -> Result<(), Reason> {
        if !self.channel {
            return Err(Reason::UnexpectedKey);
        }
        self.window().check(scan)?;
        reports.sort_unstable();
        reports.dedup();
        for &(auv, of) in &reports {
            if !self.peers.contains(&auv) {
                return Err(Reason::WrongId);
            }
            if !self.lateness_ok(scan, of) {
                return Err(Reason::OutOfWindow);
            }
        }
        match self.closed.get(&scan) {
            Some(first) if *first == reports => Err(Reason::Duplicate),
            Some(_) => Err(Reason::Conflict),
            None => {
                self.closed.insert(scan, reports);
                Ok(())
            }
        }
    }

    /// How many reports and closings the inbox holds (for the bound on its memory).
    pub fn held(&self) -> usize {
        self.own_reports.len() + self.delivered.len() + self.closed.len()
    }

    /// The most [`Inbox::held`] can be.
    pub fn capacity(&self) -> usize {
        let scans = self.depth.saturating_add(SCAN_SLACK).saturating_add(1) as usize;
        let per_scan = self.peers.len() * (self.depth as usize).saturating_add(1);
        1 + scans * per_scan.saturating_add(1)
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
        let complete = self.complete(scan);
        if !complete && now < due {
            return None;
        }
        if self.channel && !self.closed.contains_key(&scan) {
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
        let heard: BTreeSet<u32> = reports
            .iter()
            .filter(|r| r.scan == scan)
            .map(|r| r.auv)
            .collect();
        for peer in self.peers.difference(&heard) {
            *self.misses.entry(*peer).or_insert(0) += 1;
        }
        reports.sort_by_key(|r| (r.auv, r.scan));
        self.next += 1;
        self.checked = Checked::Nothing;
        Some(Ready { scan, reports })
    }

    /// Whether every report `scan` waits for is in: the channel's list with a channel,
    /// every peer's report of the scan without. Resumes where the last check stopped.
    fn complete(&mut self, scan: u64) -> bool {
        let delivered = &self.delivered;
        self.checked = match self.checked {
            Checked::All => Checked::All,
            _ if self.channel => match self.closed.get(&scan) {
                None => Checked::Nothing,
                Some(listed) => {
                    let mut i = match self.checked {
                        Checked::Listed(i) => i,
                        _ => 0,
                    };
                    while listed
                        .get(i)
                        .is_some_and(|&(auv, of)| delivered.contains_key(&(scan, auv, of)))
                    {
                        i += 1;
                    }
                    if i == listed.len() {
                        Checked::All
                    } else {
                        Checked::Listed(i)
                    }
                }
            },
            checked => {
                let from = match checked {
                    Checked::PeersBefore(peer) => peer,
                    _ => 0,
                };
                match self
                    .peers
                    .range(from..)
                    .find(|&&peer| !delivered.contains_key(&(scan, peer, scan)))
                {
                    Some(&missing) => Checked::PeersBefore(missing),
                    None => Checked::All,
                }
            }
        };
        matches!(self.checked, Checked::All)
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
        let mut inbox = Inbox::new(1, [0, 1, 2], DEADLINE, 3);
        inbox.on_peer(1, report(2, 1)).unwrap();
        assert!(inbox.poll(t).is_none(), "own report missing");
        inbox.on_own(report(1, 1), t).unwrap();
        assert!(inbox.poll(t).is_none(), "not closed yet");
        inbox.on_closed(1, vec![(0, 1), (2, 1)]).unwrap();
        assert!(
            inbox.poll(t).is_none(),
            "AUV 0's report is listed but not in"
        );
        inbox.on_peer(2, report(0, 2)).unwrap();
        inbox.on_peer(1, report(0, 1)).unwrap();
        // A duplicate changes nothing.
        assert_eq!(inbox.on_peer(1, report(0, 1)), Err(Reason::Duplicate));
        let ready = inbox.poll(t).unwrap();
        assert_eq!(ready.scan, 1);
        assert_eq!(
            ready.reports.iter().map(|r| r.auv).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert!(inbox.poll(t).is_none());
        assert_eq!(
            inbox.on_own(report(1, 1), t),
            Err(Reason::OutOfWindow),
            "stale"
        );
        assert_eq!(inbox.misses().values().sum::<u64>(), 0);
    }

    #[test]
    fn a_late_report_is_released_with_the_scan_it_is_fused_at() {
        let t = Instant::now();
        let mut inbox = Inbox::new(0, [0, 1], DEADLINE, 3);
        inbox.on_own(report(0, 1), t).unwrap();
        inbox.on_closed(1, vec![]).unwrap();
        assert_eq!(inbox.poll(t).unwrap().reports.len(), 1);
        assert_eq!(inbox.misses()[&1], 1, "scan 1 fused without AUV 1");
        inbox.on_own(report(0, 2), t).unwrap();
        inbox.on_peer(2, report(1, 1)).unwrap();
        inbox.on_closed(2, vec![(1, 1)]).unwrap();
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
        let mut inbox = Inbox::new(0, [0, 1, 2], DEADLINE, 3);
        inbox.on_own(report(0, 1), t).unwrap();
        inbox.on_peer(1, report(2, 1)).unwrap();
        assert_eq!(inbox.due(), Some(t + DEADLINE));
        assert!(inbox.poll(t + DEADLINE / 2).is_none());
        let ready = inbox.poll(t + DEADLINE).unwrap();
        assert_eq!(ready.reports.len(), 2);
        assert_eq!((inbox.misses()[&1], inbox.misses()[&2]), (1, 0));
        assert_eq!(inbox.unclosed(), 1);
        assert_eq!(inbox.on_peer(1, report(7, 2)), Err(Reason::WrongId));
        inbox.on_own(report(0, 2), t).unwrap();
        inbox.on_closed(2, vec![]).unwrap();
        assert_eq!(inbox.poll(t).unwrap().reports.len(), 1);
    }

    /// A flood of deliveries for future scans (distinct `fuse_at`, each a new key) and of
    /// closings: everything beyond the window is refused, and what is held never exceeds
    /// the stated capacity.
    #[test]
    fn a_flood_of_future_scans_is_refused_and_memory_stays_bounded() {
        let t = Instant::now();
        let mut inbox = Inbox::new(0, [0, 1, 2], DEADLINE, 3);
        let mut taken = 0;
        for i in 0..20_000u64 {
            let fuse_at = 1 + i;
            if inbox
                .on_peer(
                    fuse_at,
                    report(1 + (i % 2) as u32, fuse_at.saturating_sub(i % 4)),
                )
                .is_ok()
            {
                taken += 1;
            }
            let _ = inbox.on_closed(fuse_at, vec![(1, fuse_at)]);
            let _ = inbox.on_closed(u64::MAX - i, vec![]);
            assert!(
                inbox.held() <= inbox.capacity(),
                "{} > {}",
                inbox.held(),
                inbox.capacity()
            );
        }
        // Scans 1..=12 are in the window (depth 3 + slack 8).
        assert_eq!(taken, 12);
        assert_eq!(inbox.on_peer(13, report(1, 13)), Err(Reason::OutOfWindow));
        assert_eq!(
            inbox.on_peer(5, report(1, 1)),
            Err(Reason::OutOfWindow),
            "4 scans late"
        );
        assert_eq!(
            inbox.on_peer(5, report(1, 6)),
            Err(Reason::OutOfWindow),
            "from the future"
        );
        assert_eq!(
            inbox.on_closed(1, vec![(1, 1), (2, 1)]),
            Err(Reason::Conflict)
        );
        assert_eq!(inbox.on_closed(1, vec![(1, 1)]), Err(Reason::Duplicate));
        assert_eq!(
            inbox.on_closed(2, vec![(0, 2)]),
            Err(Reason::WrongId),
            "its own report"
        );
        assert_eq!(inbox.on_own(report(0, 2), t), Err(Reason::OutOfWindow));
        assert_eq!(inbox.on_own(report(1, 1), t), Err(Reason::WrongId));
        assert!(inbox.capacity() < 200, "{}", inbox.capacity());
    }

    /// Replay depth 0 (a modem run with no `link.acoustic`): a frame that comes after its
    /// scan was fused cannot be folded in. It is refused as out of the window, holds no
    /// memory, and the next scan is fused without it; an on-time one still goes in.
    #[test]
    fn without_a_channel_and_no_replay_a_late_frame_is_refused() {
        let t = Instant::now();
        let mut inbox = Inbox::without_channel(0, [0, 1], DEADLINE, 0);
        inbox.on_own(report(0, 1), t).unwrap();
        let ready = inbox
            .poll(t + DEADLINE)
            .expect("the deadline releases scan 1");
        assert_eq!(ready.reports.len(), 1);
        assert_eq!(inbox.misses()[&1], 1);
        let held = inbox.held();
        assert_eq!(inbox.on_arrival(report(1, 1)), Err(Reason::OutOfWindow));
        assert_eq!(inbox.held(), held, "nothing kept of it");
        inbox.on_own(report(0, 2), t).unwrap();
        inbox.on_arrival(report(1, 2)).unwrap();
        let ready = inbox.poll(t).expect("every peer's scan 2 in: at once");
        let got: Vec<(u32, u64)> = ready.reports.iter().map(|r| (r.auv, r.scan)).collect();
        assert_eq!(got, [(0, 2), (1, 2)]);
        assert_eq!(inbox.misses()[&1], 1);
    }

    #[test]
    fn without_a_channel_a_scan_goes_when_every_peer_is_in_or_at_the_deadline() {
        let t = Instant::now();
        let mut inbox = Inbox::without_channel(0, [0, 1, 2], DEADLINE, 2);
        inbox.on_own(report(0, 1), t).unwrap();
        inbox.on_arrival(report(1, 1)).unwrap();
        assert!(inbox.poll(t).is_none(), "AUV 2 not in yet");
        inbox.on_arrival(report(2, 1)).unwrap();
        let ready = inbox.poll(t).expect("everybody in: at once");
        assert_eq!(ready.reports.len(), 3);
        // Scan 2: AUV 2 is late; the deadline releases the scan without it.
        inbox.on_own(report(0, 2), t).unwrap();
        inbox.on_arrival(report(1, 2)).unwrap();
        assert!(inbox.poll(t + DEADLINE / 2).is_none());
        assert_eq!(inbox.poll(t + DEADLINE).unwrap().reports.len(), 2);
        assert_eq!(inbox.misses()[&2], 1);
        // Its report of scan 2 arrives now: fused at scan 3, out of sequence.
        inbox.on_arrival(report(2, 2)).unwrap();
        inbox.on_arrival(report(1, 3)).unwrap();
        inbox.on_arrival(report(2, 3)).unwrap();
        inbox.on_own(report(0, 3), t).unwrap();
        let ready = inbox.poll(t).unwrap();
        let got: Vec<(u32, u64)> = ready.reports.iter().map(|r| (r.auv, r.scan)).collect();
        assert_eq!(got, [(0, 3), (1, 3), (2, 2), (2, 3)]);
        // No channel: no closings, and nothing counted unclosed.
        assert_eq!(inbox.on_closed(4, vec![]), Err(Reason::UnexpectedKey));
        assert_eq!(inbox.unclosed(), 0);
        // A peer ahead of it: held for its scan; one too old: refused; a repeat: duplicate.
        inbox.on_arrival(report(1, 5)).unwrap();
        assert_eq!(inbox.on_arrival(report(1, 5)), Err(Reason::Duplicate));
        assert_eq!(inbox.on_arrival(report(2, 1)), Err(Reason::OutOfWindow));
        assert!(inbox.held() <= inbox.capacity());
    }

    /// The completeness check resumes where it stopped (a report in stays in): polled
    /// after every arrival, in any order, a scan is released exactly when the last of
    /// its reports is in, and the next scan's check starts afresh.
    #[test]
    fn a_scan_polled_after_every_arrival_is_released_with_the_last_one() {
        let t = Instant::now();
        for channel in [true, false] {
            let fleet = 0..6u32;
            let mut inbox = if channel {
                Inbox::new(0, fleet.clone(), DEADLINE, 0)
            } else {
                Inbox::without_channel(0, fleet.clone(), DEADLINE, 0)
            };
            for scan in 1..=3u64 {
                inbox.on_own(report(0, scan), t).unwrap();
                if channel {
                    let listed = (1..6).map(|a| (a, scan)).collect();
                    inbox.on_closed(scan, listed).unwrap();
                }
                // A different order each scan, the first-listed peer among the last.
                let order: Vec<u32> = match scan {
                    1 => vec![3, 4, 1, 5, 2],
                    2 => vec![5, 4, 3, 2, 1],
                    _ => vec![1, 2, 3, 4, 5],
                };
                for (k, &peer) in order.iter().enumerate() {
                    assert!(inbox.poll(t).is_none(), "scan {scan}, {k} of 5 in");
                    inbox.on_peer(scan, report(peer, scan)).unwrap();
                }
                let ready = inbox.poll(t).expect("all five in");
                assert_eq!((ready.scan, ready.reports.len()), (scan, 6));
                assert!(inbox.poll(t).is_none());
            }
            assert_eq!(inbox.misses().values().sum::<u64>(), 0);
        }
    }
}
