//! The recorder's accumulation of what the nodes publish into the in-process engine's
//! [`ScanRecord`]s, so that `records::scans_csv`, `records::contacts_csv` and
//! `engine::summarize` give the same files as `auvnet run`.
//!
//! A scan's record is complete when it has the truth and, for every AUV of the fleet, the
//! pose it pinged from (its navigation "done with scan k - 1"), its contacts, its replica's
//! summary, for planning strategies its plan, at snapshot scans its particles, and at the
//! other scans its particle cloud when the recording asks for clouds
//! ([`Recording::with_clouds`]).
//! Complete records are released in scan order; messages for released scans, scans beyond
//! the run, or unknown AUVs are counted and dropped.
//!
//! When the schedule is over ([`Recording::finish`]) nothing more will come: every scan
//! still pending is released with the AUVs whose part of it is whole, so that an AUV that
//! died or fell behind leaves a gap in its own rows instead of keeping the run from being
//! written. An AUV that rejoined at scan r ([`Recording::on_rejoin`]) will never send its
//! missing parts of the scans before r (the incarnation that would have is gone): those
//! scans are released at once without its rows, not held to the finish, so that the
//! journal of a recorder killed later holds them. The same goes for a row that is
//! overtaken, the AUV's row two scans later being whole: its missing pieces were lost
//! (see [`Recording::overtaken`]).

use std::collections::BTreeMap;

use auvnet_science::engine::{AuvScanRecord, Cloud, ScanRecord, Snapshot};
use auvnet_science::filter::ScanEstimate;
use auvnet_science::geometry::Vec2;
use auvnet_science::planner::Pose;
use auvnet_science::sensor::Contact;
use auvnet_science::target::{position, State};

use crate::admission::{Reason, Rejections};

/// How many scans later a whole row of an AUV must be for its incomplete row to be left
/// out ([`Recording::overtaken`]): one would do by the order of delivery; two leave a
/// scan's margin.
const OVERTAKEN_AFTER: u64 = 2;

#[derive(Debug, Clone, Default)]
struct AuvPart {
    pose: Option<Pose>,
    contacts: Option<Vec<Contact>>,
    estimate: Option<ScanEstimate>,
    /// The expected cost and the poses of the chosen arc.
    plan: Option<(f64, Vec<Pose>)>,
    /// Presence and particle positions, at snapshot scans.
    snapshot: Option<(f64, Vec<Vec2>)>,
    /// The particle cloud (positions and weights), at the other scans.
    cloud: Option<Vec<(Vec2, f64)>>,
}

#[derive(Debug, Clone, Default)]
struct ScanPart {
    /// The truth and which contact of each AUV came from the target.
    truth: Option<(Option<State>, BTreeMap<u32, usize>)>,
    auvs: BTreeMap<u32, AuvPart>,
}

/// Accumulates the records of a run of `scans` scans.
#[derive(Debug, Clone)]
pub struct Recording {
    scans: u64,
    fleet: Vec<u32>,
    plans: bool,
    snapshot_scans: Vec<u64>,
    pending: BTreeMap<u64, ScanPart>,
    /// The next scan to release.
    next: u64,
    records: Vec<ScanRecord>,
    snapshots: Vec<Snapshot>,
    /// Whether a cloud per AUV is awaited at every scan but the snapshot scans.
    clouds_awaited: bool,
    clouds: Vec<Cloud>,
    /// Messages refused: for released scans, scans beyond the run, unknown AUVs, repeats.
    rejected: Rejections,
    /// AUV rows left out of released scans because they were incomplete at the finish, or
    /// excused by a rejoin.
    missing: BTreeMap<u32, u64>,
    /// Per AUV that rejoined, the scan it rejoined at: its rows of the scans before that
    /// hold back no release.
    excused: BTreeMap<u32, u64>,
}

impl Recording {
    /// `plans`: whether the strategy plans (then a plan per AUV and scan is awaited);
    /// `snapshot_scans`: where particles are awaited too.
    pub fn new(
        scans: u64,
        fleet: impl IntoIterator<Item = u32>,
        plans: bool,
        snapshot_scans: &[u64],
    ) -> Self {
        let mut fleet: Vec<u32> = fleet.into_iter().collect();
        fleet.sort_unstable();
        fleet.dedup();
        Self {
            scans,
            fleet,
            plans,
            snapshot_scans: snapshot_scans.to_vec(),
            pending: BTreeMap::new(),
            next: 1,
            records: Vec::new(),
            snapshots: Vec::new(),
            clouds_awaited: false,
            clouds: Vec::new(),
            rejected: Rejections::default(),
            missing: BTreeMap::new(),
            excused: BTreeMap::new(),
        }
    }

    /// Awaits each AUV's particle cloud at every scan but the snapshot scans, as the
    /// recording's `/auv{i}/particles` (`recording.particles_per_scan` > 0).
    pub fn with_clouds(mut self, awaited: bool) -> Self {
        self.clouds_awaited = awaited;
        self
    }

    fn part(&mut self, scan: u64, auv: Option<u32>) -> Option<&mut ScanPart> {
        let known = auv.is_none_or(|a| self.fleet.binary_search(&a).is_ok());
        let reason = if !known {
            Some(Reason::WrongId)
        } else if scan < self.next || scan > self.scans {
            Some(Reason::OutOfWindow)
        } else {
            None
        };
        if let Some(reason) = reason {
            self.rejected.count(reason);
            return None;
        }
        Some(self.pending.entry(scan).or_default())
    }

    /// Fills one piece of AUV `auv`'s row of `scan`, the first message of each slot
    /// standing: a repeat is a duplicate and a different one a conflict.
    fn fill<T: PartialEq>(
        &mut self,
        scan: u64,
        auv: u32,
        slot: impl FnOnce(&mut AuvPart) -> &mut Option<T>,
        value: T,
    ) {
        let outcome = match self.part(scan, Some(auv)) {
            None => return,
            Some(part) => {
                let slot = slot(part.auvs.entry(auv).or_default());
                match slot {
                    Some(first) if *first == value => Err(Reason::Duplicate),
                    Some(_) => Err(Reason::Conflict),
                    None => {
                        *slot = Some(value);
                        Ok(())
                    }
                }
            }
        };
        if self.rejected.admit(outcome) {
            self.release();
        }
    }

    /// The truth at `scan`; `target_contacts` are (AUV, index of its contact). The world
    /// publishes a scan's truth again when a late AUV's contacts are drawn, with every hit
    /// so far: the latest stands.
    pub fn on_truth(
        &mut self,
        scan: u64,
        target: Option<State>,
        target_contacts: impl IntoIterator<Item = (u32, usize)>,
    ) {
        if let Some(part) = self.part(scan, None) {
            part.truth = Some((target, target_contacts.into_iter().collect()));
        }
        self.release();
    }

    /// AUV `auv` is done with scan `done` and will ping scan `done + 1` from `pose`.
    pub fn on_nav(&mut self, auv: u32, done: u64, pose: Pose) {
        if done == self.scans {
            // The pose after the last scan belongs to no record; not an error.
            return;
        }
        match done.checked_add(1) {
            Some(scan) => self.fill(scan, auv, |a| &mut a.pose, pose),
            None => self.rejected.count(Reason::OutOfWindow),
        }
    }

    pub fn on_contacts(&mut self, auv: u32, scan: u64, contacts: Vec<Contact>) {
        self.fill(scan, auv, |a| &mut a.contacts, contacts);
    }

    pub fn on_summary(&mut self, auv: u32, estimate: ScanEstimate) {
        self.fill(estimate.scan, auv, |a| &mut a.estimate, estimate);
    }

    pub fn on_plan(&mut self, auv: u32, scan: u64, cost: f64, poses: Vec<Pose>) {
        self.fill(scan, auv, |a| &mut a.plan, (cost, poses));
    }

    /// A sample of AUV `auv`'s particles after fusing `scan`, one of the snapshot scans.
    pub fn on_snapshot(&mut self, auv: u32, scan: u64, presence: f64, positions: Vec<Vec2>) {
        if !self.snapshot_scans.contains(&scan) {
            self.rejected.count(Reason::OutOfWindow);
            return;
        }
        self.fill(scan, auv, |a| &mut a.snapshot, (presence, positions));
    }

    /// AUV `auv`'s particle cloud after fusing `scan`, one of the scans that are not
    /// snapshot scans; refused (and counted) when no cloud is awaited there.
    pub fn on_cloud(&mut self, auv: u32, scan: u64, points: Vec<(Vec2, f64)>) {
        if !self.clouds_awaited || self.snapshot_scans.contains(&scan) {
            self.rejected.count(Reason::OutOfWindow);
            return;
        }
        self.fill(scan, auv, |a| &mut a.cloud, points);
    }

    /// AUV `auv` rejoined the run at `scan`, the first scan it fuses again: its rows of
    /// the earlier scans that are not whole yet never will be, so they hold back no release
    /// (they are left out, and counted in [`Recording::missing`]).
    pub fn on_rejoin(&mut self, auv: u32, scan: u64) {
        if self.fleet.binary_search(&auv).is_err() {
            self.rejected.count(Reason::WrongId);
            return;
        }
        let until = self.excused.entry(auv).or_insert(0);
        *until = (*until).max(scan.min(self.scans + 1));
        self.release();
    }

    fn release(&mut self) {
        while let Some(part) = self.pending.get(&self.next) {
            let scan = self.next;
            let mut auvs = Vec::new();
            let mut left_out = Vec::new();
            for &auv in &self.fleet {
                match self.row(scan, part, auv) {
                    Some(row) => auvs.push(row),
                    // Excused only once the world's truth is in: the scan is then whole
                    // but for the parts that will never come.
                    None if part.truth.is_some()
                        && (self.excused.get(&auv).is_some_and(|&until| scan < until)
                            || self.overtaken(scan, auv)) =>
                    {
                        left_out.push(auv)
                    }
                    None => return,
                }
            }
            for auv in left_out {
                *self.missing.entry(auv).or_insert(0) += 1;
            }
            let part = self.pending.remove(&scan).expect("looked up above");
            self.push(scan, part, auvs);
        }
    }

    /// The schedule is over: releases every pending scan that has its truth, with the AUV
    /// rows that are whole; the others are counted in [`Recording::missing`]. Returns
    /// whether every scan of the run now has a record.
    pub fn finish(&mut self) -> bool {
        self.release();
        while let Some(part) = self.pending.remove(&self.next) {
            if part.truth.is_none() {
                // The world never got this far: the run ends here.
                self.pending.insert(self.next, part);
                break;
            }
            let mut auvs = Vec::new();
            for &auv in &self.fleet {
                match self.row(self.next, &part, auv) {
                    Some(row) => auvs.push(row),
                    None => *self.missing.entry(auv).or_insert(0) += 1,
                }
            }
            self.push(self.next, part, auvs);
        }
        self.is_complete()
    }

    fn push(&mut self, scan: u64, mut part: ScanPart, auvs: Vec<AuvScanRecord>) {
        let truth = part.truth.as_ref().and_then(|(t, _)| *t);
        for row in &auvs {
            if let Some((presence, positions)) =
                part.auvs.get_mut(&row.auv).and_then(|a| a.snapshot.take())
            {
                self.snapshots.push(Snapshot {
                    scan,
                    auv: row.auv,
                    presence,
                    positions,
                    truth: truth.as_ref().map(position),
                });
            }
            if let Some(points) = part.auvs.get_mut(&row.auv).and_then(|a| a.cloud.take()) {
                self.clouds.push(Cloud {
                    scan,
                    auv: row.auv,
                    points,
                });
            }
        }
        self.records.push(ScanRecord { scan, truth, auvs });
        self.next = scan + 1;
    }

    /// Whether AUV `auv`'s row of `scan` is overtaken: its row of a scan at least
    /// [`OVERTAKEN_AFTER`] later is whole. A row's pieces come from the AUV's session (its
    /// navigation, summary, plan and cloud) and the world's (truth and contacts), each of
    /// which puts its scans in order on one reliable lane, and Zenoh delivers one
    /// session's puts in order: once a later row is whole, what is missing of this one was
    /// lost (published while the recorder was down, or a put dropped under congestion) and
    /// will not come. Left out then, instead of at the finish, the scan holding it holds
    /// back no release: a restarted recorder journals again, and one killed later loses
    /// nothing it had (the soak found a restarted recorder journaling nothing to its next
    /// kill, 183 scans of every AUV lost).
    fn overtaken(&self, scan: u64, auv: u32) -> bool {
        self.pending
            .range(scan.saturating_add(OVERTAKEN_AFTER)..)
            .any(|(&later, part)| self.whole(later, part, auv).is_some())
    }

    /// AUV `auv`'s part of `scan`, if every piece of its row is there, with the scan's
    /// target contacts.
    fn whole<'a>(
        &self,
        scan: u64,
        part: &'a ScanPart,
        auv: u32,
    ) -> Option<(&'a AuvPart, &'a BTreeMap<u32, usize>)> {
        let (_, target_contacts) = part.truth.as_ref()?;
        let a = part.auvs.get(&auv)?;
        let awaited = if self.snapshot_scans.contains(&scan) {
            a.snapshot.is_some()
        } else {
            !self.clouds_awaited || a.cloud.is_some()
        };
        let whole = awaited
            && (!self.plans || a.plan.is_some())
            && a.pose.is_some()
            && a.contacts.is_some()
            && a.estimate.is_some();
        whole.then_some((a, target_contacts))
    }

    /// AUV `auv`'s row of `scan`, if every piece of it is there.
    fn row(&self, scan: u64, part: &ScanPart, auv: u32) -> Option<AuvScanRecord> {
        let (a, target_contacts) = self.whole(scan, part, auv)?;
        Some(AuvScanRecord {
            auv,
            pose: a.pose?,
            contacts: a.contacts.clone()?,
            target_contact: target_contacts.get(&auv).copied(),
            estimate: a.estimate.clone()?,
            plan_cost: a.plan.as_ref().map(|(cost, _)| *cost),
            plan_path: a
                .plan
                .as_ref()
                .map(|(_, poses)| poses.clone())
                .unwrap_or_default(),
        })
    }

    /// Takes up the records and snapshots a restarted recorder's journal holds (released in
    /// scan order from scan 1): the next scan to release is the one after the last.
    pub fn resume(&mut self, records: Vec<ScanRecord>, snapshots: Vec<Snapshot>) {
        self.next = records.last().map_or(1, |r| r.scan + 1);
        self.records = records;
        self.snapshots = snapshots;
        let next = self.next;
        self.pending.retain(|&scan, _| scan >= next);
    }

    /// The next scan to release.
    pub fn next_scan(&self) -> u64 {
        self.next
    }

    /// The particle snapshots of the released scans.
    pub fn snapshots(&self) -> &[Snapshot] {
        &self.snapshots
    }

    /// The particle clouds of the released scans, in scan order.
    pub fn clouds(&self) -> &[Cloud] {
        &self.clouds
    }

    /// Per AUV, the released scans that lack its row.
    pub fn missing(&self) -> &BTreeMap<u32, u64> {
        &self.missing
    }

    /// The records released so far, in scan order.
    pub fn records(&self) -> &[ScanRecord] {
        &self.records
    }

    /// Whether every scan of the run has been released.
    pub fn is_complete(&self) -> bool {
        self.records.len() as u64 == self.scans
    }

    /// Scans that have data but are not complete (for the log at shutdown).
    pub fn incomplete_scans(&self) -> Vec<u64> {
        self.pending.keys().copied().collect()
    }

    /// Messages refused as out of the run, already released, from unknown AUVs, or repeats.
    pub fn rejected(&self) -> &Rejections {
        &self.rejected
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use auvnet_science::agent::Mission;
    use auvnet_science::engine;
    use auvnet_science::planner::Strategy;
    use auvnet_science::records::{contacts_csv, scans_csv};
    use auvnet_science::scenario::Scenario;

    fn scenario() -> Scenario {
        Scenario::default_collab13(&[
            ("scans", "6"),
            ("filter.particles", "500"),
            ("filter.births", "100"),
            ("planner.planning_particles", "100"),
        ])
        .unwrap()
    }

    /// Feeds an engine run's records to a recording piece by piece, in a scrambled order,
    /// and checks that the same files come out.
    #[test]
    fn records_fed_piecewise_and_out_of_order_give_the_engines_files() {
        let scenario = scenario();
        let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
        for strategy in [Strategy::Cnet, Strategy::Ncnet] {
            let out = engine::run(&scenario, mission.clone(), strategy, 3, |_| {}).unwrap();
            let fleet: Vec<u32> = (0..scenario.auvs.len() as u32).collect();
            let plans = strategy.horizon(&scenario.planner).is_some();
            let mut rec = Recording::new(scenario.scans, fleet, plans, &[]);
            // Latest scans first, and within a scan the truth last.
            for r in out.records.iter().rev() {
                for a in r.auvs.iter().rev() {
                    rec.on_summary(a.auv, a.estimate.clone());
                    if let Some(cost) = a.plan_cost {
                        rec.on_plan(a.auv, r.scan, cost, a.plan_path.clone());
                    }
                    rec.on_contacts(a.auv, r.scan, a.contacts.clone());
                    rec.on_nav(a.auv, r.scan - 1, a.pose);
                }
                assert!(rec.records().is_empty() || r.scan == 1);
                let hits = r
                    .auvs
                    .iter()
                    .filter_map(|a| a.target_contact.map(|i| (a.auv, i)));
                rec.on_truth(r.scan, r.truth, hits.collect::<Vec<_>>());
            }
            assert!(rec.is_complete());
            assert_eq!(rec.records(), out.records.as_slice());
            assert_eq!(scans_csv(rec.records()), scans_csv(&out.records));
            assert_eq!(contacts_csv(rec.records()), contacts_csv(&out.records));
            let summary = engine::summarize(
                &scenario.name,
                strategy,
                3,
                &mission.declaration,
                mission.fleet.len(),
                rec.records(),
            );
            assert_eq!(summary, out.summary);
            assert_eq!(rec.rejected().total(), 0);
        }
    }

    fn some_pose() -> Pose {
        Pose {
            position: auvnet_science::Vec2::new(1.0, 2.0),
            heading_rad: 0.5,
        }
    }

    fn estimate(scan: u64) -> ScanEstimate {
        ScanEstimate {
            scan,
            presence: 0.5,
            predicted_presence: 0.5,
            mean: State::zeros(),
            covariance: nalgebra::Matrix4::zeros(),
            effective_sample_size: 1.0,
            log_likelihood_ratio: 0.0,
            mass_outside_area: 0.0,
        }
    }

    #[test]
    fn a_scan_waits_for_every_piece_and_stale_or_foreign_pieces_are_dropped() {
        let pose = some_pose();
        let mut rec = Recording::new(2, [0], true, &[]);
        rec.on_truth(1, None, []);
        rec.on_nav(0, 0, pose);
        rec.on_contacts(0, 1, Vec::new());
        rec.on_summary(0, estimate(1));
        assert!(rec.records().is_empty(), "the plan is still missing");
        rec.on_plan(0, 1, 7.0, Vec::new());
        assert_eq!(rec.records().len(), 1);
        assert_eq!(rec.records()[0].auvs[0].plan_cost, Some(7.0));
        rec.on_summary(0, estimate(1)); // already released
        rec.on_contacts(3, 2, Vec::new()); // not in the fleet
        rec.on_contacts(0, 9, Vec::new()); // beyond the run
        assert_eq!(rec.rejected().total(), 3);
        assert_eq!(rec.incomplete_scans(), Vec::<u64>::new());
        rec.on_contacts(0, 2, Vec::new());
        assert_eq!(rec.incomplete_scans(), vec![2]);
        rec.on_nav(0, 2, pose); // after the last scan: ignored, not counted
        assert_eq!(rec.rejected().total(), 3);
    }

    /// With clouds awaited, a scan off the snapshot scans waits for each AUV's cloud; a
    /// cloud at a snapshot scan, or when none is awaited, is refused.
    #[test]
    fn clouds_are_awaited_off_the_snapshot_scans_and_refused_elsewhere() {
        let pose = some_pose();
        let points = vec![(auvnet_science::Vec2::new(3.0, 4.0), 1.0)];
        let mut rec = Recording::new(2, [0], false, &[2]).with_clouds(true);
        for scan in 1..=2 {
            rec.on_truth(scan, None, []);
            rec.on_nav(0, scan - 1, pose);
            rec.on_contacts(0, scan, Vec::new());
            rec.on_summary(0, estimate(scan));
        }
        assert!(rec.records().is_empty(), "scan 1 waits for its cloud");
        rec.on_cloud(0, 2, points.clone()); // a snapshot scan
        assert_eq!(rec.rejected().total(), 1);
        rec.on_cloud(0, 1, points.clone());
        assert_eq!(rec.records().len(), 1);
        assert_eq!(
            rec.clouds(),
            &[Cloud {
                scan: 1,
                auv: 0,
                points: points.clone()
            }]
        );
        rec.on_snapshot(0, 2, 0.5, vec![auvnet_science::Vec2::new(5.0, 6.0)]);
        assert!(rec.is_complete());
        assert_eq!(rec.clouds().len(), 1);
        let mut without = Recording::new(2, [0], false, &[]);
        without.on_cloud(0, 1, points);
        assert_eq!(without.rejected().total(), 1);
    }

    /// AUV 1 dies after its summary of scan 2: at the finish, scans 1 and 2 are whole, scan 3
    /// is released with AUV 0's row only, and its snapshot of scan 3 comes with it.
    #[test]
    fn finish_releases_what_the_live_auvs_sent_and_counts_the_rest() {
        let pose = Pose {
            position: auvnet_science::Vec2::new(1.0, 2.0),
            heading_rad: 0.5,
        };
        let estimate = |scan| ScanEstimate {
            scan,
            presence: 0.25,
            predicted_presence: 0.5,
            mean: State::zeros(),
            covariance: nalgebra::Matrix4::zeros(),
            effective_sample_size: 1.0,
            log_likelihood_ratio: 0.0,
            mass_outside_area: 0.0,
        };
        let mut rec = Recording::new(3, [0, 1], false, &[3]);
        for scan in 1..=3 {
            rec.on_truth(scan, None, []);
            for auv in [0, 1] {
                if auv == 1 && scan == 3 {
                    continue;
                }
                rec.on_nav(auv, scan - 1, pose);
                rec.on_contacts(auv, scan, Vec::new());
                rec.on_summary(auv, estimate(scan));
            }
        }
        rec.on_snapshot(0, 3, 0.25, vec![auvnet_science::Vec2::new(5.0, 6.0)]);
        assert_eq!(rec.records().len(), 2, "scan 3 waits for AUV 1");
        assert!(rec.finish());
        assert_eq!(rec.records().len(), 3);
        assert_eq!(rec.records()[2].auvs.len(), 1);
        assert_eq!(rec.records()[2].auvs[0].auv, 0);
        assert_eq!(rec.missing().get(&1), Some(&1));
        assert_eq!(rec.snapshots().len(), 1);
        assert_eq!(rec.snapshots()[0].scan, 3);
        // A scan the world never got to stays unreleased: the run is not complete.
        let mut short = Recording::new(2, [0], false, &[]);
        short.on_truth(1, None, []);
        short.on_nav(0, 0, pose);
        short.on_contacts(0, 1, Vec::new());
        short.on_summary(0, estimate(1));
        short.on_nav(0, 1, pose);
        assert!(!short.finish());
        assert_eq!(short.records().len(), 1);
    }

    /// AUV 1 is killed after its summary of scan 1 and rejoins at scan 3: scan 2 waits
    /// for it until the rejoin, is then released without its row (counted missing), and
    /// scan 3 waits for its row again.
    #[test]
    fn a_rejoin_releases_the_scans_before_it_without_the_rejoined_auvs_gap() {
        let pose = some_pose();
        let mut rec = Recording::new(4, [0, 1], false, &[]);
        for scan in 1..=3 {
            rec.on_truth(scan, None, []);
            for auv in [0, 1] {
                if auv == 1 && scan == 2 {
                    continue;
                }
                rec.on_nav(auv, scan - 1, pose);
                rec.on_contacts(auv, scan, Vec::new());
                if auv == 0 || scan != 3 {
                    rec.on_summary(auv, estimate(scan));
                }
            }
        }
        assert_eq!(rec.records().len(), 1, "scan 2 waits for AUV 1");
        rec.on_rejoin(7, 3); // not in the fleet
        assert_eq!(rec.rejected().total(), 1);
        rec.on_rejoin(1, 3);
        assert_eq!(rec.records().len(), 2, "scan 3 still waits for AUV 1");
        assert_eq!(rec.records()[1].auvs.len(), 1);
        assert_eq!(rec.records()[1].auvs[0].auv, 0);
        assert_eq!(rec.missing().get(&1), Some(&1));
        rec.on_summary(1, estimate(3));
        assert_eq!(rec.records().len(), 3);
        assert_eq!(rec.records()[2].auvs.len(), 2);
        // A scan the world has not drawn yet is not excused: it waits for the truth.
        rec.on_nav(0, 3, pose);
        rec.on_contacts(0, 4, Vec::new());
        rec.on_summary(0, estimate(4));
        rec.on_rejoin(1, 5);
        assert_eq!(rec.records().len(), 3);
        rec.on_truth(4, None, []);
        assert!(rec.is_complete());
        assert_eq!(rec.missing().get(&1), Some(&2));
    }
    /// AUV 1's summary of scan 2 is lost (a dropped put, or published while a restarted
    /// recorder was down): scan 2 is held while AUV 1's row of scan 3 is whole, and
    /// released without that row once its row of scan 4 is, with AUV 0's rows whole.
    #[test]
    fn a_row_overtaken_two_scans_later_is_left_out_instead_of_holding_the_run() {
        let pose = some_pose();
        let mut rec = Recording::new(6, [0, 1], false, &[]);
        let feed = |rec: &mut Recording, scan: u64, auvs: &[u32]| {
            rec.on_truth(scan, None, []);
            for &auv in auvs {
                rec.on_nav(auv, scan - 1, pose);
                rec.on_contacts(auv, scan, Vec::new());
                if !(auv == 1 && scan == 2) {
                    rec.on_summary(auv, estimate(scan));
                }
            }
        };
        feed(&mut rec, 1, &[0, 1]);
        feed(&mut rec, 2, &[0, 1]);
        feed(&mut rec, 3, &[0, 1]);
        assert_eq!(rec.records().len(), 1, "one scan later is not enough");
        // Scan 4 whole for AUV 0 only: AUV 1's row of scan 2 is not overtaken yet.
        feed(&mut rec, 4, &[0]);
        assert_eq!(rec.records().len(), 1);
        feed(&mut rec, 4, &[1]);
        assert_eq!(rec.records().len(), 4, "scans 2 and 3 released, 4 too");
        assert_eq!(rec.records()[1].auvs.len(), 1);
        assert_eq!(rec.records()[1].auvs[0].auv, 0);
        assert_eq!(rec.records()[2].auvs.len(), 2);
        assert_eq!(rec.missing().get(&1), Some(&1));
        assert!(rec.missing().get(&0).is_none());
        // The lost summary coming after all is refused: its scan is out.
        rec.on_summary(1, estimate(2));
        assert_eq!(rec.rejected().total(), 1);
        // No truth, no leaving out: scan 5 waits for the world even when overtaken.
        rec.on_nav(0, 4, pose);
        rec.on_contacts(0, 5, Vec::new());
        rec.on_summary(0, estimate(5));
        feed(&mut rec, 6, &[0, 1]);
        assert_eq!(rec.records().len(), 4);
    }
}
