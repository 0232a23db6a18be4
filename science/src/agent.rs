//! One AUV's brain: its replica of the filter and its planner, as a state machine driven by
//! contact reports (its own and its peers'), giving out its estimate, its plan and its next
//! pose. The in-process engine and the distributed AUV node run this same code.
//!
//! Late reports (a peer's report of an earlier scan, delayed on an acoustic link) are
//! folded in by out-of-sequence processing: the replica keeps, for the last
//! `link.out_of_sequence_depth` scans, its filter as it was before each update and the
//! reports it fused then; a late report is added to its scan and the filter re-run from
//! there. Every filter draw is seeded by (seed, scan, purpose), so the re-run posterior is
//! exactly the one an on-time delivery would have given. Older reports are counted and
//! left out. What the replica said and did at the scans in between stays as it was.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::ConfigError;
use crate::declaration::DeclarationConfig;
use crate::filter::{BernoulliFilter, FilterConfig, FilterState, ReceiverScan, ScanEstimate};
use crate::geometry::{Area, Vec2};
use crate::link::LinkConfig;
use crate::planner::{
    follow_path, ArcChoice, Plan, PlannerConfig, PlanningContext, Pose, PredictedDensity, Strategy,
};
use crate::scenario::{AuvConfig, Scenario, ScenarioDetection};
use crate::sensor::{Contact, SensorModel};
use crate::target::TargetModel;
use crate::terrain::Terrain;

/// What one AUV heard at one ping, with where it was: what it shares with its peers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContactReport {
    pub auv: u32,
    pub scan: u64,
    pub pose: Pose,
    pub contacts: Vec<Contact>,
}

/// Everything about a run that every agent shares and nobody changes.
#[derive(Debug)]
pub struct Mission {
    pub target: TargetModel,
    pub sensor: SensorModel,
    pub filter: FilterConfig,
    pub area: Area,
    pub source: Vec2,
    pub planner: PlannerConfig,
    pub arcs: Vec<ArcChoice>,
    pub terrain: Terrain,
    pub fleet: Vec<AuvConfig>,
    pub declaration: DeclarationConfig,
    pub detection: ScenarioDetection,
    /// The links between the AUVs (a perfect network by default).
    pub link: LinkConfig,
    /// How reports cross the link when `link.encoding` is not `full`
    /// ([`crate::carrier`]); `None` from [`Mission::from_scenario`].
    pub carrier: Option<std::sync::Arc<dyn crate::carrier::ReportCarrier>>,
}

impl Mission {
    /// Builds the mission of a validated scenario (including its acoustic tables).
    pub fn from_scenario(scenario: &Scenario) -> Result<Self, ConfigError> {
        scenario.validate()?;
        Ok(Self {
            target: scenario.target,
            sensor: scenario.sensor,
            filter: scenario.filter,
            area: scenario.area,
            source: scenario.source_position(),
            planner: scenario.planner.clone(),
            arcs: scenario.planner.arcs(),
            terrain: scenario.terrain(),
            fleet: scenario.auvs.clone(),
            declaration: scenario.declaration,
            detection: scenario.detection_model()?,
            link: scenario.link.clone().unwrap_or_default(),
            carrier: None,
        })
    }

    pub fn period_s(&self) -> f64 {
        self.target.scan_period_s
    }

    /// Where AUV `auv` starts.
    pub fn start_pose(&self, auv: u32) -> Pose {
        let config = &self.fleet[auv as usize];
        Pose {
            position: config.start(),
            heading_rad: config.heading_deg.to_radians(),
        }
    }
}

/// The outcome of one scan for one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentStep {
    pub estimate: ScanEstimate,
    /// The plan it chose (cognitive strategies only).
    pub plan: Option<Plan>,
    /// Where it will be at the next ping.
    pub next_pose: Pose,
    /// Late reports folded in by re-running the filter from an earlier scan.
    pub replayed: usize,
    /// Reports it could not use: late beyond the stored scans, duplicates, or for a scan
    /// still to come.
    pub unusable: usize,
}

/// One fused scan, kept for out-of-sequence processing.
#[derive(Debug, Clone)]
struct Fused {
    scan: u64,
    /// The filter before this scan's update.
    before: BernoulliFilter,
    /// The reports fused at this scan, in AUV order.
    reports: Vec<ContactReport>,
}

/// One stored scan of a replica, as [`ReplicaState`] carries it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusedState {
    pub scan: u64,
    pub before: FilterState,
    pub reports: Vec<ContactReport>,
}

/// A replica as it stands after fusing `scan`: its filter and the scans it keeps for
/// out-of-sequence work. Every replica of a run fed the same reports holds the same one,
/// so a peer's is what an AUV that missed the scans since would have had; with the run's
/// seed it is all the randomness there is (draws are keyed by seed, scan and purpose).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplicaState {
    pub scan: u64,
    pub filter: FilterState,
    pub history: Vec<FusedState>,
}

/// Where an AUV is after fusing `scan`: the pose it pings scan + 1 from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NavState {
    pub scan: u64,
    pub pose: Pose,
}

/// One AUV: filter replica, planner, pose.
#[derive(Debug, Clone)]
pub struct AuvAgent {
    id: u32,
    strategy: Strategy,
    seed: u64,
    mission: Arc<Mission>,
    filter: BernoulliFilter,
    pose: Pose,
    /// NC-NET: the waypoint it heads for.
    path_next: usize,
    /// The last scans fused, oldest first, at most the replay depth.
    history: std::collections::VecDeque<Fused>,
}

impl AuvAgent {
    /// The agent of AUV `id`, at its start pose, with a fresh filter. Every replica of a run
    /// uses the run's `seed`, so replicas fed the same reports stay identical.
    pub fn new(
        id: u32,
        mission: Arc<Mission>,
        strategy: Strategy,
        seed: u64,
    ) -> Result<Self, ConfigError> {
        if id as usize >= mission.fleet.len() {
            return Err(ConfigError::new(
                "auv",
                format!("AUV {id} is not in a fleet of {}", mission.fleet.len()),
            ));
        }
        let filter = BernoulliFilter::new(
            mission.target,
            mission.sensor,
            mission.filter,
            mission.area,
            seed,
        )?;
        Ok(Self {
            pose: mission.start_pose(id),
            id,
            strategy,
            seed,
            mission,
            filter,
            path_next: 0,
            history: std::collections::VecDeque::new(),
        })
    }

    pub fn id(&self) -> u32 {
        self.id
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    pub fn filter(&self) -> &BernoulliFilter {
        &self.filter
    }

    /// This replica's state after fusing `scan` (the caller counts the scans).
    pub fn replica(&self, scan: u64) -> ReplicaState {
        ReplicaState {
            scan,
            filter: self.filter.state(),
            history: self
                .history
                .iter()
                .map(|f| FusedState {
                    scan: f.scan,
                    before: f.before.state(),
                    reports: f.reports.clone(),
                })
                .collect(),
        }
    }

    /// AUV `id` rejoining a run: its replica is `replica` (a peer's, or its own from a
    /// checkpoint) and it stands where `nav` says (none: at its start). Refused, naming the
    /// field, if the state could not come from a replica of this run: a scan stored after
    /// the replica's own or out of order, more stored scans than the replay depth, a filter
    /// that does not fit ([`BernoulliFilter::restored`]).
    ///
    /// NC-NET's waypoint index is not part of the state: its paths do not depend on the
    /// data, so it is found by following the path from the start for `nav.scan` scans.
    pub fn rejoin(
        id: u32,
        mission: Arc<Mission>,
        strategy: Strategy,
        seed: u64,
        replica: ReplicaState,
        nav: Option<NavState>,
    ) -> Result<Self, ConfigError> {
        let mut agent = Self::new(id, mission, strategy, seed)?;
        let depth = agent.mission.link.replay_depth() as usize;
        if replica.history.len() > depth {
            return Err(ConfigError::new(
                "history",
                format!(
                    "{} stored scans, the replay depth is {depth}",
                    replica.history.len()
                ),
            ));
        }
        let mut last = None;
        for (i, fused) in replica.history.iter().enumerate() {
            if fused.scan > replica.scan || last.is_some_and(|l| fused.scan <= l) {
                return Err(ConfigError::new(
                    format!("history[{i}].scan"),
                    format!(
                        "{} is out of order or after the replica's scan {}",
                        fused.scan, replica.scan
                    ),
                ));
            }
            last = Some(fused.scan);
        }
        let fresh = agent.filter.clone();
        agent.filter = fresh
            .restored(replica.filter)
            .map_err(|e| e.within("filter"))?;
        agent.history = replica
            .history
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                Ok(Fused {
                    scan: f.scan,
                    before: fresh
                        .restored(f.before)
                        .map_err(|e| e.within(&format!("history[{i}].before")))?,
                    reports: f.reports,
                })
            })
            .collect::<Result<_, ConfigError>>()?;
        if let Some(nav) = nav {
            if agent.strategy.horizon(&agent.mission.planner).is_none() {
                let config = &agent.mission.fleet[id as usize];
                let path = config.path();
                for _ in 0..nav.scan {
                    let (pose, next) = follow_path(
                        agent.pose,
                        &path,
                        agent.path_next,
                        config.speed_mps,
                        agent.mission.period_s(),
                    );
                    agent.pose = pose;
                    agent.path_next = next;
                }
            }
            agent.pose = nav.pose;
        }
        Ok(agent)
    }

    fn data(&self, reports: &[&ContactReport]) -> Vec<ReceiverScan> {
        reports
            .iter()
            .map(|r| ReceiverScan {
                receiver: r.pose.receiver(),
                source: self.mission.source,
                contacts: r.contacts.clone(),
            })
            .collect()
    }

    /// Adds late reports (of earlier scans) to the scans they belong to and re-runs the
    /// filter from the earliest one. Returns (folded in, unusable).
    fn fold_late(&mut self, late: &[&ContactReport]) -> (usize, usize) {
        let (mut folded, mut unusable) = (0, 0);
        let mut earliest: Option<usize> = None;
        for report in late {
            let Some(i) = self.history.iter().position(|f| f.scan == report.scan) else {
                unusable += 1;
                continue;
            };
            let fused = &mut self.history[i].reports;
            match fused.binary_search_by_key(&report.auv, |r| r.auv) {
                Ok(_) => unusable += 1,
                Err(at) => {
                    fused.insert(at, (*report).clone());
                    folded += 1;
                    earliest = Some(earliest.map_or(i, |e: usize| e.min(i)));
                }
            }
        }
        if let Some(start) = earliest {
            let mut filter = self.history[start].before.clone();
            for i in start..self.history.len() {
                if i > start {
                    self.history[i].before = filter.clone();
                }
                let reports: Vec<&ContactReport> = self.history[i].reports.iter().collect();
                let data = self.data(&reports);
                filter.step(self.history[i].scan, &data, &self.mission.detection);
            }
            self.filter = filter;
        }
        (folded, unusable)
    }

    /// One scan: fold in any late reports of earlier scans, fuse the reports of `scan`
    /// (in AUV order, whatever order they came in), then choose the next pose and move
    /// there.
    pub fn step(&mut self, scan: u64, reports: &[ContactReport]) -> AgentStep {
        let mut late: Vec<&ContactReport> = reports.iter().filter(|r| r.scan < scan).collect();
        late.sort_by_key(|r| (r.scan, r.auv));
        let early = reports.iter().filter(|r| r.scan > scan).count();
        let (replayed, unusable) = self.fold_late(&late);
        let mut ordered: Vec<&ContactReport> = reports.iter().filter(|r| r.scan == scan).collect();
        // One report per AUV (the first of any duplicates): a report fused twice would
        // count its likelihood twice.
        ordered.sort_by_key(|r| r.auv);
        let before_dedup = ordered.len();
        ordered.dedup_by_key(|r| r.auv);
        let duplicates = before_dedup - ordered.len();
        let data = self.data(&ordered);
        let depth = self.mission.link.replay_depth() as usize;
        if depth > 0 {
            self.history.push_back(Fused {
                scan,
                before: self.filter.clone(),
                reports: ordered.iter().map(|r| (*r).clone()).collect(),
            });
            while self.history.len() > depth {
                self.history.pop_front();
            }
        }
        let estimate = self.filter.step(scan, &data, &self.mission.detection);

        let (plan, next_pose) = match self.strategy.horizon(&self.mission.planner) {
            None => {
                let path = self.mission.fleet[self.id as usize].path();
                let speed = self.mission.fleet[self.id as usize].speed_mps;
                let (pose, next) = follow_path(
                    self.pose,
                    &path,
                    self.path_next,
                    speed,
                    self.mission.period_s(),
                );
                self.path_next = next;
                (None, pose)
            }
            Some(horizon) => {
                let plan = self.plan(scan, horizon, &ordered);
                let next = plan.poses[0];
                (Some(plan), next)
            }
        };
        self.pose = next_pose;
        AgentStep {
            estimate,
            plan,
            next_pose,
            replayed,
            unusable: unusable + early + duplicates,
        }
    }

    /// A scan this AUV was not there for (it was down): its filter predicts and takes an
    /// update without data, as a replica that heard nothing would, and it stays where it
    /// is. The stored scans are dropped: no late report can be folded in across the gap.
    pub fn coast(&mut self, scan: u64) -> ScanEstimate {
        self.history.clear();
        self.filter.step(scan, &[], &self.mission.detection)
    }

    /// The plan this AUV would choose at `scan` over `horizon` scans from its current
    /// posterior and pose; `reports` (in AUV order) give the poses of the AUVs planned
    /// before it under coordinated planning.
    pub fn plan(&self, scan: u64, horizon: usize, reports: &[&ContactReport]) -> Plan {
        let mission = &*self.mission;
        let density = PredictedDensity::new(
            self.filter.posterior(),
            &mission.target,
            &mission.area,
            mission.planner.planning_particles,
            horizon,
            self.seed,
            scan,
        );
        let context = PlanningContext {
            config: &mission.planner,
            arcs: &mission.arcs,
            density: &density,
            detection: &mission.detection,
            source: mission.source,
            terrain: &mission.terrain,
            period_s: mission.period_s(),
        };
        if self.strategy != Strategy::Coordinated {
            return context.plan(self.pose, &[]);
        }
        // Plan every AUV before this one, in order, from the poses they reported, each
        // given the plans before it: the same computation in every replica, no messages.
        let mut earlier: Vec<Plan> = Vec::new();
        for report in reports.iter().filter(|r| r.auv < self.id) {
            let others: Vec<&[Pose]> = earlier.iter().map(|p| p.poses.as_slice()).collect();
            let plan = context.plan(report.pose, &others);
            earlier.push(plan);
        }
        // From its own report's pose, as every other replica plans it.
        let own = reports
            .iter()
            .find(|r| r.auv == self.id)
            .map_or(self.pose, |r| r.pose);
        let others: Vec<&[Pose]> = earlier.iter().map(|p| p.poses.as_slice()).collect();
        context.plan(own, &others)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;

    /// The default scenario, small, with an acoustic link so that replicas keep scans to
    /// re-run (the link itself is not used here: the tests hand reports over directly).
    fn mission() -> (Scenario, Arc<Mission>) {
        let scenario = Scenario::default_collab13(&[
            ("scans", "8"),
            ("filter.particles", "1000"),
            ("filter.births", "200"),
            ("link.acoustic.bit_rate_bps", "5000"),
            ("link.out_of_sequence_depth", "2"),
        ])
        .unwrap();
        let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
        (scenario, mission)
    }

    /// Both AUVs' reports of every scan, NC-NET (their paths do not depend on the data).
    fn reports(scenario: &Scenario, mission: &Arc<Mission>, seed: u64) -> Vec<[ContactReport; 2]> {
        let world = World::new(scenario, seed);
        let mut movers: Vec<AuvAgent> = (0..2)
            .map(|id| AuvAgent::new(id, mission.clone(), Strategy::Ncnet, seed).unwrap())
            .collect();
        (1..=scenario.scans)
            .map(|scan| {
                let pair = [0, 1].map(|i| {
                    let agent = &movers[i];
                    let drawn =
                        world.contacts(seed, scan, agent.id(), agent.pose(), &mission.detection);
                    ContactReport {
                        auv: agent.id(),
                        scan,
                        pose: agent.pose(),
                        contacts: drawn.contacts,
                    }
                });
                for m in &mut movers {
                    m.step(scan, &pair);
                }
                pair
            })
            .collect()
    }

    /// AUV 1's report of scan 3 reaches AUV 0 at scan 5: folded in by re-running scans 3
    /// and 4, the replica's posterior at scan 5 is exactly the one of an on-time delivery.
    #[test]
    fn a_late_report_folded_in_out_of_sequence_equals_its_on_time_delivery() {
        let (scenario, mission) = mission();
        let all = reports(&scenario, &mission, 11);
        let mut on_time = AuvAgent::new(0, mission.clone(), Strategy::Ncnet, 11).unwrap();
        let mut late = on_time.clone();
        for (i, pair) in all.iter().enumerate() {
            let scan = i as u64 + 1;
            let a = on_time.step(scan, pair);
            let heard: Vec<ContactReport> = match scan {
                3 => vec![pair[0].clone()],
                5 => vec![pair[0].clone(), pair[1].clone(), all[2][1].clone()],
                _ => pair.to_vec(),
            };
            let b = late.step(scan, &heard);
            match scan {
                3 | 4 => assert_ne!(a.estimate, b.estimate, "scan {scan}: it is missing"),
                _ => assert_eq!(a.estimate, b.estimate, "scan {scan}"),
            }
            assert_eq!(b.replayed, usize::from(scan == 5));
            assert_eq!(b.unusable, 0);
        }
    }

    /// A report older than the stored scans is left out and counted; a duplicate too.
    #[test]
    fn reports_older_than_the_replay_depth_are_unusable() {
        let (scenario, mission) = mission();
        let all = reports(&scenario, &mission, 12);
        let mut agent = AuvAgent::new(0, mission.clone(), Strategy::Ncnet, 12).unwrap();
        for (i, pair) in all.iter().enumerate().take(5) {
            let scan = i as u64 + 1;
            let mut heard = vec![pair[0].clone()];
            if scan == 5 {
                // Scan 2 is three scans back, beyond a depth of 2; scan 4's own report is
                // already fused.
                heard.push(all[1][1].clone());
                heard.push(all[3][0].clone());
            }
            let step = agent.step(scan, &heard);
            assert_eq!(step.unusable, if scan == 5 { 2 } else { 0 });
            assert_eq!(step.replayed, 0);
        }
    }

    /// AUV 1 dies after scan 3; AUV 0 goes on to scan 5. AUV 1 rejoined from AUV 0's
    /// replica and the pose it would be at is the AUV that never died, bit for bit, over
    /// the scans that follow: estimates, poses, particles, and the stored scans that
    /// out-of-sequence work re-runs.
    #[test]
    fn a_replica_rejoined_from_a_peers_state_goes_on_bit_identical() {
        let (scenario, mission) = mission();
        let all = reports(&scenario, &mission, 13);
        let mut peer = AuvAgent::new(0, mission.clone(), Strategy::Ncnet, 13).unwrap();
        let mut never_died = AuvAgent::new(1, mission.clone(), Strategy::Ncnet, 13).unwrap();
        for (i, pair) in all.iter().enumerate().take(5) {
            peer.step(i as u64 + 1, pair);
            never_died.step(i as u64 + 1, pair);
        }
        let state = peer.replica(5);
        assert_eq!(
            state.history.len(),
            2,
            "the replay depth's scans are carried"
        );
        let nav = NavState {
            scan: 5,
            pose: never_died.pose(),
        };
        let mut rejoined =
            AuvAgent::rejoin(1, mission.clone(), Strategy::Ncnet, 13, state, Some(nav)).unwrap();
        assert_eq!(rejoined.path_next, never_died.path_next);
        assert_eq!(rejoined.replica(5), never_died.replica(5));
        for (i, pair) in all.iter().enumerate().skip(5) {
            let scan = i as u64 + 1;
            // A late report at scan 7 exercises the stored scans too.
            let heard: Vec<ContactReport> = if scan == 6 {
                vec![pair[1].clone()]
            } else if scan == 7 {
                vec![pair[0].clone(), pair[1].clone(), all[5][0].clone()]
            } else {
                pair.to_vec()
            };
            let a = never_died.step(scan, &heard);
            let b = rejoined.step(scan, &heard);
            assert_eq!(a, b, "scan {scan}");
            assert_eq!(
                never_died.replica(scan),
                rejoined.replica(scan),
                "scan {scan}"
            );
        }
    }

    /// A state that could not come from this run's replicas is refused with its field.
    #[test]
    fn a_state_that_does_not_fit_the_run_is_refused() {
        let (scenario, mission) = mission();
        let all = reports(&scenario, &mission, 14);
        let mut agent = AuvAgent::new(0, mission.clone(), Strategy::Ncnet, 14).unwrap();
        for (i, pair) in all.iter().enumerate().take(4) {
            agent.step(i as u64 + 1, pair);
        }
        let rejoin = |state: ReplicaState| {
            AuvAgent::rejoin(0, mission.clone(), Strategy::Ncnet, 14, state, None)
                .unwrap_err()
                .to_string()
        };
        let mut short = agent.replica(4);
        short.filter.weights.pop();
        assert!(rejoin(short).contains("filter.particles"));
        let mut nan = agent.replica(4);
        nan.filter.particles[3][1] = f64::NAN;
        assert!(rejoin(nan).contains("filter.particles[3]"));
        let mut deep = agent.replica(4);
        deep.history.push(deep.history[0].clone());
        assert!(rejoin(deep).contains("history"));
        let mut ahead = agent.replica(4);
        ahead.scan = 2;
        assert!(rejoin(ahead).contains("history[0].scan"));
        // From the prior: the fresh agent.
        let prior = AuvAgent::new(0, mission.clone(), Strategy::Ncnet, 14).unwrap();
        let again = AuvAgent::rejoin(
            0,
            mission.clone(),
            Strategy::Ncnet,
            14,
            prior.replica(0),
            None,
        )
        .unwrap();
        assert_eq!(again.replica(0), prior.replica(0));
        assert_eq!(again.pose(), prior.pose());
    }
}
