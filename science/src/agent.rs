//! One AUV's brain: its replica of the filter and its planner, as a state machine driven by
//! contact reports (its own and its peers'), giving out its estimate, its plan and its next
//! pose. The in-process engine and the distributed AUV node run this same code.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::ConfigError;
use crate::filter::{BernoulliFilter, FilterConfig, ReceiverScan, ScanEstimate};
use crate::geometry::{Area, Vec2};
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
    pub declaration_threshold: f64,
    pub detection: ScenarioDetection,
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
            declaration_threshold: scenario.report.declaration_threshold,
            detection: scenario.detection_model()?,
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

    /// One scan: fuse the reports of `scan` (in AUV order, whatever order they came in),
    /// then choose the next pose and move there.
    pub fn step(&mut self, scan: u64, reports: &[ContactReport]) -> AgentStep {
        let mut ordered: Vec<&ContactReport> = reports.iter().filter(|r| r.scan == scan).collect();
        // One report per AUV (the first of any duplicates): a report fused twice would
        // count its likelihood twice.
        ordered.sort_by_key(|r| r.auv);
        ordered.dedup_by_key(|r| r.auv);
        let data: Vec<ReceiverScan> = ordered
            .iter()
            .map(|r| ReceiverScan {
                receiver: r.pose.receiver(),
                source: self.mission.source,
                contacts: r.contacts.clone(),
            })
            .collect();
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
        }
    }

    /// The plan this AUV would choose at `scan` over `horizon` scans from its current
    /// posterior and pose; `reports` (in AUV order) give the poses of the AUVs planned
    /// before it under coordinated planning.
    pub fn plan(&self, scan: u64, horizon: usize, reports: &[&ContactReport]) -> Plan {
        let mission = &*self.mission;
        let density = PredictedDensity::new(
            self.filter.posterior(),
            &mission.target,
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
