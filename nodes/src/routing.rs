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

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use auvnet_science::agent::ContactReport;
use auvnet_science::link::{BlockReason, Fate, LinkCounts, LinkModel, Transmission};
use auvnet_science::Vec2;

/// What the channel must publish.
#[derive(Debug, Clone, PartialEq)]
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
    /// Reports from outside the fleet, or malformed for the link model.
    rejected: u64,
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
            rejected: 0,
        }
    }

    /// AUV `report.auv`'s report of `report.scan`; returns what can be published now.
    pub fn on_report(&mut self, report: ContactReport, now: Instant) -> Vec<Route> {
        if report.auv >= self.fleet {
            self.rejected += 1;
            return Vec::new();
        }
        if report.scan < self.next {
            // Its scan was decided without it: lost to every peer, counted as late.
            self.link.count_missed(report.auv, BlockReason::Late);
            return Vec::new();
        }
        self.live.insert(report.auv);
        let scan = self.collecting.entry(report.scan).or_insert(Collecting {
            first_at: now,
            reports: BTreeMap::new(),
        });
        scan.reports.entry(report.auv).or_insert(report);
        self.poll(now)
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
        let transmissions: Vec<Transmission> = reports
            .values()
            .map(|r| Transmission {
                from: r.auv,
                bytes: self.link.config().report_bytes(r.contacts.len()),
                position: r.pose.position,
            })
            .collect();
        for delivery in self.link.scan(scan, &transmissions, &self.positions) {
            if let Fate::Delivered { late_scans, .. } = delivery.fate {
                let fuse_at = scan + late_scans;
                let report = reports[&delivery.from].clone();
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
    }

    /// The last scan decided (0 before the first).
    pub fn decided(&self) -> u64 {
        self.next - 1
    }

    /// Every directed link's counts.
    pub fn counts(&self) -> &BTreeMap<(u32, u32), LinkCounts> {
        self.link.counts()
    }

    pub fn rejected(&self) -> u64 {
        self.rejected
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
        assert!(r.on_report(report(2, 1), t).is_empty());
        assert!(r.on_report(report(0, 1), t).is_empty());
        let out = r.on_report(report(1, 1), t);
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
        assert!(r.on_report(report(0, 1), t).is_empty());
        assert_eq!(r.due(), Some(t + WAIT));
        let out = r.poll(t + WAIT);
        assert_eq!(closed(&out, 1), vec![(0, 1)]);
        assert_eq!(closed(&out, 0), Vec::<(u32, u64)>::new());
        // Its report comes after the decision: lost, counted late on its link.
        assert!(r.on_report(report(1, 1), t + WAIT).is_empty());
        let c = r.counts()[&(1, 0)];
        assert_eq!(
            (c.sent, c.delivered, c.blocked(BlockReason::Late)),
            (1, 0, 1)
        );
        // A gone AUV is not waited for.
        r.on_gone(1, t);
        let out = r.on_report(report(0, 2), t);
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
        r.on_report(report(0, 1), t);
        let out = r.on_report(report(1, 1), t);
        assert!(out.iter().any(|r| matches!(
            r,
            Route::Deliver {
                to: 1,
                fuse_at: 2,
                ..
            }
        )));
        assert_eq!(closed(&out, 1), Vec::<(u32, u64)>::new());
        r.on_report(report(0, 2), t);
        let out = r.on_report(report(1, 2), t);
        assert_eq!(
            closed(&out, 1),
            vec![(0, 1)],
            "the late report is fused at scan 2"
        );
    }

    #[test]
    fn a_sender_outside_the_fleet_is_rejected() {
        let mut r = router(LinkConfig::default(), 2);
        assert!(r.on_report(report(5, 1), Instant::now()).is_empty());
        assert_eq!(r.rejected(), 1);
    }
}
