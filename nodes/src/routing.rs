//! The channel's routing of contact reports between AUVs through the science's seeded
//! [`LinkModel`], as a state machine without a clock of its own.
//!
//! The link model decides all of a scan's reports together (collisions need every
//! transmission of the scan), so the router collects the reports of scan k and decides
//! the scan when every live AUV's report is in, or `wait` after the first one arrived. A
//! delivered report goes to its receiver at once, tagged with the scan at which it is to be
//! fused (its own, or later if the link delayed it past the update deadline); then each
//! receiver gets the list of every report it is to fuse at scan k ([`Route::Closed`]), so
//! that it never waits for a report that is not coming. A report reaching the router after
//! its scan was decided (its AUV fell behind) is counted as late on every link.
//!
//! Fed the same reports, the router makes the same decisions as the in-process engine:
//! the same link model, the positions at transmit time taken from the reports.
//!
//! Its window: reports of scans from the next one to decide to [`SCAN_SLACK`] after it, one
//! per AUV and scan (the first stands; a repeat is a duplicate, a different one a
//! conflict), so it collects at most `(SCAN_SLACK + 1) x fleet` reports.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;
use auvnet_science::carrier::ReportCarrier;
use auvnet_science::link::{BlockReason, Fate, LinkCounts, LinkModel, LinkState, Transmission};
use auvnet_science::Vec2;
use serde::{Deserialize, Serialize};

use crate::admission::{Reason, Window, SCAN_SLACK};

/// What the channel must publish.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Route {
    /// `report` (from AUV `report.auv`) to AUV `to`, to be fused at scan `fuse_at`.
    Deliver {
        to: u32,
        fuse_at: u64,
        report: ContactReport,
    },
    /// AUV `to` is to fuse exactly these reports (sender, scan) at `scan`.
    Closed {
        to: u32,
        scan: u64,
        reports: Vec<(u32, u64)>,
    },
}

/// (AUV, scan): a report's sender and scan, or a receiver and the scan it fuses at.
pub type ReportId = (u32, u64);

/// What a restarted channel takes up ([`Router::state`], [`Router::resumed`]): everything
/// decided so far. The reports being collected for the next scan are not in it: each AUV
/// sends its last report again when it sees the channel back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouterState {
    pub link: LinkState,
    pub live: Vec<u32>,
    pub positions: Vec<Vec2>,
    pub next: u64,
    /// (receiver, scan to fuse at) and the (sender, scan) of the reports due there.
    pub due: Vec<(ReportId, Vec<ReportId>)>,
    pub heard: Vec<(u64, Vec<u32>)>,
    pub cut_contacts: Vec<u64>,
}

#[derive(Debug, Clone)]
struct Collecting {
    first_at: Instant,
    reports: BTreeMap<u32, ContactReport>,
}

/// The channel's routing state for one run.
#[derive(Debug, Clone)]
pub struct Router {
    link: LinkModel,
    fleet: u32,
    live: BTreeSet<u32>,
    wait: Duration,
    /// Each AUV's last known position, for receivers that sent nothing this scan.
    positions: Vec<Vec2>,
    collecting: BTreeMap<u64, Collecting>,
    /// The next scan to decide.
    next: u64,
    /// (receiver, scan to fuse at) -> (sender, scan) of the reports delivered for it.
    due: BTreeMap<(u32, u64), Vec<(u32, u64)>>,
    /// The senders of the last [`SCAN_SLACK`] decided scans (in the decision, or counted
    /// late after it): a report of theirs for such a scan again is a duplicate.
    heard: BTreeMap<u64, BTreeSet<u32>>,
    /// The link's encoding when it is not the full report (`link.encoding`).
    carrier: Option<Arc<dyn ReportCarrier>>,
    /// Per sender, the contacts its carried frames left out.
    cut_contacts: Vec<u64>,
    /// The counts after each scan decided and not yet taken ([`Router::take_scan_counts`]):
    /// one poll may decide several scans, each of which has its own counts.
    scan_counts: std::collections::VecDeque<ScanCounts>,
}

/// Every directed link's counts and each sender's cut contacts just after `scan` was
/// decided.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanCounts {
    pub scan: u64,
    pub counts: BTreeMap<(u32, u32), LinkCounts>,
    pub cut_contacts: Vec<u64>,
}

impl Router {
    /// `start` holds every AUV's start position, by id.
    pub fn new(link: LinkModel, start: Vec<Vec2>, wait: Duration) -> Self {
        let fleet = start.len() as u32;
        Self {
            link,
            fleet,
            live: (0..fleet).collect(),
            wait,
            positions: start,
            collecting: BTreeMap::new(),
            next: 1,
            due: BTreeMap::new(),
            heard: BTreeMap::new(),
            carrier: None,
            cut_contacts: vec![0; fleet as usize],
            scan_counts: Default::default(),
        }
    }

    /// The same router, every report it delivers put through `carrier` first (the
    /// mission's, as the in-process engine does).
    pub fn carrying(mut self, carrier: Option<Arc<dyn ReportCarrier>>) -> Self {
        self.carrier = carrier;
        self
    }

    /// What a restarted channel needs of this router.
    pub fn state(&self) -> RouterState {
        RouterState {
            link: self.link.state(),
            live: self.live.iter().copied().collect(),
            positions: self.positions.clone(),
            next: self.next,
            due: self.due.iter().map(|(&k, v)| (k, v.clone())).collect(),
            heard: self
                .heard
                .iter()
                .map(|(&s, h)| (s, h.iter().copied().collect()))
                .collect(),
            cut_contacts: self.cut_contacts.clone(),
        }
    }

    /// This (fresh) router taken up at `state`; refused, naming the field, if `state` is of
    /// another fleet.
    pub fn resumed(mut self, state: RouterState) -> Result<Self, String> {
        let fleet = self.fleet as usize;
        if state.positions.len() != fleet || state.cut_contacts.len() != fleet {
            return Err(format!("positions: not one per AUV of a fleet of {fleet}"));
        }
        let ids =
            state
                .live
                .iter()
                .chain(state.due.iter().flat_map(|((to, _), r)| {
                    std::iter::once(to).chain(r.iter().map(|(from, _)| from))
                }))
                .chain(state.heard.iter().flat_map(|(_, h)| h));
        if let Some(stranger) = ids.into_iter().find(|&&a| a >= self.fleet) {
            return Err(format!("AUV {stranger} is not of this fleet"));
        }
        if state.next == 0 {
            return Err("next: scan 0 is never decided".to_owned());
        }
        self.link.restore(state.link)?;
        self.live = state.live.into_iter().collect();
        self.positions = state.positions;
        self.next = state.next;
        self.due = state.due.into_iter().collect();
        self.heard = state
            .heard
            .into_iter()
            .map(|(s, h)| (s, h.into_iter().collect()))
            .collect();
        self.cut_contacts = state.cut_contacts;
        Ok(self)
    }

    /// AUV `report.auv`'s report of `report.scan`; returns what can be published now.
    pub fn on_report(&mut self, report: ContactReport, now: Instant) -> Result<Vec<Route>, Reason> {
        if report.auv >= self.fleet {
            return Err(Reason::WrongId);
        }
        if report.scan < self.next {
            // Its scan was decided without it: lost to every peer, counted as late, once.
            let heard = self
                .heard
                .get_mut(&report.scan)
                .ok_or(Reason::OutOfWindow)?;
            if !heard.insert(report.auv) {
                return Err(Reason::Duplicate);
            }
            self.link.count_missed(report.auv, BlockReason::Late);
            return Ok(Vec::new());
        }
        Window::ahead(self.next, SCAN_SLACK).check(report.scan)?;
        let scan = self.collecting.entry(report.scan).or_insert(Collecting {
            first_at: now,
            reports: BTreeMap::new(),
        });
        match scan.reports.get(&report.auv) {
            Some(first) if *first == report => return Err(Reason::Duplicate),
            Some(_) => return Err(Reason::Conflict),
            None => {
                scan.reports.insert(report.auv, report.clone());
            }
        }
        self.live.insert(report.auv);
        Ok(self.poll(now))
    }

    /// How many reports the router is collecting (for the bound on its memory).
    pub fn held(&self) -> usize {
        self.collecting.values().map(|c| c.reports.len()).sum()
    }

    /// AUV `auv`'s liveliness token is back (a restarted AUV rejoining): the scans not
    /// decided yet wait for its report again, up to the wait.
    pub fn on_back(&mut self, auv: u32) {
        if auv < self.fleet {
            self.live.insert(auv);
        }
    }

    /// AUV `auv`'s liveliness token went away: no scan waits for it any more.
    pub fn on_gone(&mut self, auv: u32, now: Instant) -> Vec<Route> {
        self.live.remove(&auv);
        self.poll(now)
    }

    /// When the next scan is decided at the latest, if any of its reports is in.
    pub fn due(&self) -> Option<Instant> {
        self.collecting
            .get(&self.next)
            .map(|c| c.first_at + self.wait)
    }

    /// Decides every scan that can be decided at `now`, in order.
    pub fn poll(&mut self, now: Instant) -> Vec<Route> {
        let mut out = Vec::new();
        while let Some(collecting) = self.collecting.get(&self.next) {
            let everybody = self.live.iter().all(|a| collecting.reports.contains_key(a));
            if !everybody && now < collecting.first_at + self.wait {
                break;
            }
            let collecting = self.collecting.remove(&self.next).expect("looked up above");
            self.decide(self.next, collecting.reports, &mut out);
            self.next += 1;
        }
        out
    }

    fn decide(&mut self, scan: u64, reports: BTreeMap<u32, ContactReport>, out: &mut Vec<Route>) {
        for r in reports.values() {
            self.positions[r.auv as usize] = r.pose.position;
        }
        self.heard.insert(scan, reports.keys().copied().collect());
        while self.heard.len() as u64 > SCAN_SLACK {
            self.heard.pop_first();
        }
        // What the peers get of each report, as in the engine: itself, or its frame decoded.
        let mut carried: BTreeMap<u32, ContactReport> = BTreeMap::new();
        let mut transmissions = Vec::with_capacity(reports.len());
        for r in reports.values() {
            let (report, bytes) = match &self.carrier {
                None => (
                    Some(r.clone()),
                    self.link.config().report_bytes(r.contacts.len()),
                ),
                Some(carrier) => {
                    let c = carrier.carry(r);
                    self.cut_contacts[r.auv as usize] += c.cut.len() as u64;
                    (c.report, c.bytes)
                }
            };
            match report {
                Some(report) => {
                    carried.insert(r.auv, report);
                    transmissions.push(Transmission {
                        from: r.auv,
                        bytes,
                        position: r.pose.position,
                    });
                }
                None => self.link.count_missed(r.auv, BlockReason::TooLong),
            }
        }
        for delivery in self.link.scan(scan, &transmissions, &self.positions) {
            if let Fate::Delivered { late_scans, .. } = delivery.fate {
                let fuse_at = scan + late_scans;
                let report = carried[&delivery.from].clone();
                self.due
                    .entry((delivery.to, fuse_at))
                    .or_default()
                    .push((report.auv, report.scan));
                out.push(Route::Deliver {
                    to: delivery.to,
                    fuse_at,
                    report,
                });
            }
        }
        for to in 0..self.fleet {
            out.push(Route::Closed {
                to,
                scan,
                reports: self.due.remove(&(to, scan)).unwrap_or_default(),
            });
        }
        // Kept for the window only: a caller that never takes them holds no more.
        if self.scan_counts.len() as u64 > SCAN_SLACK {
            self.scan_counts.pop_front();
        }
        self.scan_counts.push_back(ScanCounts {
            scan,
            counts: self.link.counts().clone(),
            cut_contacts: self.cut_contacts.clone(),
        });
    }

    /// The counts after each scan decided since the last call, in scan order (the last
    /// [`SCAN_SLACK`] + 1 at most).
    pub fn take_scan_counts(&mut self) -> Vec<ScanCounts> {
        self.scan_counts.drain(..).collect()
    }

    /// The last scan decided (0 before the first).
    pub fn decided(&self) -> u64 {
        self.next - 1
    }

    /// Per sender, the contacts the link's encoding cut from its reports (as the engine's
    /// `RunOutcome::cut_contacts`).
    pub fn cut_contacts(&self) -> &[u64] {
        &self.cut_contacts
    }

    /// Every directed link's counts.
    pub fn counts(&self) -> &BTreeMap<(u32, u32), LinkCounts> {
        self.link.counts()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::link::LinkConfig;
    use auvnet_science::planner::Pose;

    const WAIT: Duration = Duration::from_secs(1);

    fn report(auv: u32, scan: u64) -> ContactReport {
        ContactReport {
            auv,
            scan,
            pose: Pose {
                position: Vec2::new(100.0 * auv as f64, 0.0),
                heading_rad: 0.0,
            },
            contacts: Vec::new(),
        }
    }

    fn router(config: LinkConfig, fleet: u32) -> Router {
        let link = LinkModel::new(config, fleet as usize, 7, 60.0).unwrap();
        Router::new(link, (0..fleet).map(|_| Vec2::zeros()).collect(), WAIT)
    }

    fn closed(out: &[Route], to: u32) -> Vec<(u32, u64)> {
        out.iter()
            .find_map(|r| match r {
                Route::Closed { to: t, reports, .. } if *t == to => Some(reports.clone()),
                _ => None,
            })
            .unwrap()
    }

    #[test]
    fn a_perfect_link_delivers_every_report_to_every_peer_once_the_scan_is_in() {
        let t = Instant::now();
        let mut r = router(LinkConfig::default(), 3);
        assert!(r.on_report(report(2, 1), t).unwrap().is_empty());
        assert!(r.on_report(report(0, 1), t).unwrap().is_empty());
        let out = r.on_report(report(1, 1), t).unwrap();
        let delivered = out
            .iter()
            .filter(|r| matches!(r, Route::Deliver { fuse_at: 1, .. }))
            .count();
        assert_eq!(delivered, 6);
        assert_eq!(closed(&out, 0), vec![(1, 1), (2, 1)]);
        assert_eq!(closed(&out, 2), vec![(0, 1), (1, 1)]);
        let c = r.counts()[&(1, 2)];
        assert_eq!((c.sent, c.delivered), (1, 1));
    }

    #[test]
    fn a_silent_auv_is_waited_for_until_the_deadline_and_then_its_report_is_late() {
        let t = Instant::now();
        let mut r = router(LinkConfig::default(), 2);
        assert!(r.on_report(report(0, 1), t).unwrap().is_empty());
        assert_eq!(r.due(), Some(t + WAIT));
        let out = r.poll(t + WAIT);
        assert_eq!(closed(&out, 1), vec![(0, 1)]);
        assert_eq!(closed(&out, 0), Vec::<(u32, u64)>::new());
        // Its report comes after the decision: lost, counted late on its link.
        assert!(r.on_report(report(1, 1), t + WAIT).unwrap().is_empty());
        let c = r.counts()[&(1, 0)];
        assert_eq!(
            (c.sent, c.delivered, c.blocked(BlockReason::Late)),
            (1, 0, 1)
        );
        // A gone AUV is not waited for.
        r.on_gone(1, t);
        let out = r.on_report(report(0, 2), t).unwrap();
        assert_eq!(closed(&out, 1), vec![(0, 2)]);
    }

    #[test]
    fn a_report_delayed_past_the_deadline_is_delivered_for_a_later_scan() {
        let t = Instant::now();
        // 100 m at 1500 m/s plus an 8-byte frame at 5000 bit/s: 80 ms, past a 10 ms deadline.
        let config = LinkConfig {
            update_deadline_s: Some(0.01),
            acoustic: Some(Default::default()),
            ..LinkConfig::default()
        };
        let mut r = router(config, 2);
        r.on_report(report(0, 1), t).unwrap();
        let out = r.on_report(report(1, 1), t).unwrap();
        assert!(out.iter().any(|r| matches!(
            r,
            Route::Deliver {
                to: 1,
                fuse_at: 2,
                ..
            }
        )));
        assert_eq!(closed(&out, 1), Vec::<(u32, u64)>::new());
        r.on_report(report(0, 2), t).unwrap();
        let out = r.on_report(report(1, 2), t).unwrap();
        assert_eq!(
            closed(&out, 1),
            vec![(0, 1)],
            "the late report is fused at scan 2"
        );
    }

    #[test]
    fn a_sender_outside_the_fleet_is_rejected() {
        let mut r = router(LinkConfig::default(), 2);
        assert_eq!(
            r.on_report(report(5, 1), Instant::now()),
            Err(Reason::WrongId)
        );
    }

    /// The first report of a slot stands: a repeat is a duplicate and a different one a
    /// conflict, and neither replaces it in what is delivered; reports from far ahead are
    /// refused, and the collection never holds more than its window.
    #[test]
    fn the_first_report_of_a_slot_stands_and_the_window_bounds_the_rest() {
        let t = Instant::now();
        let mut r = router(LinkConfig::default(), 2);
        let real = report(0, 1);
        let mut other = report(0, 1);
        other.pose.position.x = 5000.0;
        assert!(r.on_report(real.clone(), t).unwrap().is_empty());
        assert_eq!(r.on_report(real.clone(), t), Err(Reason::Duplicate));
        assert_eq!(r.on_report(other, t), Err(Reason::Conflict));
        for scan in 0..20_000u64 {
            let _ = r.on_report(report(1, 2 + scan), t);
            let _ = r.on_report(report(1, u64::MAX - scan), t);
            assert!(r.held() <= (SCAN_SLACK as usize + 1) * 2, "{}", r.held());
        }
        let out = r.on_report(report(1, 1), t).unwrap();
        let to_1: Vec<&ContactReport> = out
            .iter()
            .filter_map(|route| match route {
                Route::Deliver { to: 1, report, .. } => Some(report),
                _ => None,
            })
            .collect();
        assert_eq!(to_1, vec![&real]);
    }

    /// Scans decided together (the deadline of the first passed with the later ones whole)
    /// each have their own counts, in order, the last of them the router's.
    #[test]
    fn scans_decided_together_each_have_their_counts() {
        let t = Instant::now();
        let mut r = router(LinkConfig::default(), 2);
        // AUV 1 is silent at scan 1, and both report scans 2 and 3: nothing is decided
        // until scan 1's wait is over.
        r.on_report(report(0, 1), t).unwrap();
        for scan in [2, 3] {
            r.on_report(report(0, scan), t).unwrap();
            assert!(r.on_report(report(1, scan), t).unwrap().is_empty());
        }
        assert!(r.take_scan_counts().is_empty());
        let out = r.poll(t + WAIT);
        let closed_scans: Vec<u64> = out
            .iter()
            .filter_map(|route| match route {
                Route::Closed { to: 0, scan, .. } => Some(*scan),
                _ => None,
            })
            .collect();
        assert_eq!(closed_scans, [1, 2, 3]);
        let per_scan = r.take_scan_counts();
        assert_eq!(
            per_scan.iter().map(|c| c.scan).collect::<Vec<_>>(),
            [1, 2, 3]
        );
        let sent = |c: &ScanCounts, link| c.counts.get(&link).map_or(0, |l| l.sent);
        // AUV 0 sent once per scan, AUV 1 from scan 2 on.
        assert_eq!(
            per_scan.iter().map(|c| sent(c, (0, 1))).collect::<Vec<_>>(),
            [1, 2, 3]
        );
        assert_eq!(
            per_scan.iter().map(|c| sent(c, (1, 0))).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert_eq!(&per_scan[2].counts, r.counts());
        assert!(r.take_scan_counts().is_empty(), "taken once");
    }

    /// A stale report replayed is counted late once, not once per replay, and one older
    /// than the window is refused: the link counts stay those of the run.
    #[test]
    fn a_replayed_stale_report_is_counted_late_once() {
        let t = Instant::now();
        let mut r = router(LinkConfig::default(), 2);
        r.on_report(report(0, 1), t).unwrap();
        r.poll(t + WAIT);
        for _ in 0..5 {
            let _ = r.on_report(report(1, 1), t + WAIT);
        }
        assert_eq!(r.on_report(report(1, 1), t), Err(Reason::Duplicate));
        assert_eq!(
            r.on_report(report(0, 1), t),
            Err(Reason::Duplicate),
            "it was decided"
        );
        let c = r.counts()[&(1, 0)];
        assert_eq!((c.sent, c.blocked(BlockReason::Late)), (1, 1));
        for scan in 2..=(SCAN_SLACK + 2) {
            r.on_report(report(0, scan), t).unwrap();
            r.on_report(report(1, scan), t).unwrap();
        }
        assert_eq!(r.on_report(report(1, 1), t), Err(Reason::OutOfWindow));
    }
}
