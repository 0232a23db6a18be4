//! Cognitive path planning (SPEC section 5): smooth arcs (a speed and a heading change held
//! over the horizon), their cost-to-go under the posterior predicted along the horizon, and
//! the choice of the cheapest admissible arc, replanned every scan (receding horizon).
//! Independent planning scores one AUV (C = 1 - P_D); coordinated planning scores the
//! network (C = prod_s (1 - P_D,s)) given the plans of the AUVs before it. Optionally
//! (`turn_then_straight_scans`) the family also holds arcs that turn for a few scans and
//! then go straight, so that a long horizon can score "round the headland, then down the
//! channel", which no arc of one constant turn is.

use std::collections::HashMap;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::ConfigError;
use crate::detection::{sanitized_probability, DetectionModel, SourceLegs};
use crate::filter::Posterior;
use crate::geometry::{wrap_angle, Area, Vec2};
use crate::rng::{stream, Purpose};
use crate::sensor::{ArrayKind, Receiver};
use crate::target::{position, State, TargetModel};
use crate::terrain::Terrain;

/// The slowest turn an arc may hold, degrees per scan.
pub const MIN_HEADING_CHANGE_DEG: f64 = 0.1;

/// Settings of the planner, from the scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    /// V, the speeds an arc may hold, m/s.
    pub speeds_mps: Vec<f64>,
    /// H, the heading changes per scan an arc may hold, degrees.
    pub heading_changes_deg: Vec<f64>,
    /// L for C-NET and coordinated planning, scans.
    pub cnet_horizon_scans: usize,
    /// L for CM-NET (myopic), scans.
    pub cmnet_horizon_scans: usize,
    /// Particles drawn (systematically, by weight) from the posterior to score arcs.
    pub planning_particles: usize,
    /// Scans over which an arc must stay admissible, for every strategy alike; absent: the
    /// longest horizon and at least a full turning circle ([`Self::admissible_scans`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub admissible_window_scans: Option<usize>,
    /// Besides the arcs that hold their turn over the whole horizon: for each entry m, an
    /// arc per speed and non-zero heading change that turns for m scans and then holds its
    /// heading. Empty (the default): only constant-turn arcs, as the paper's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub turn_then_straight_scans: Vec<usize>,
}

impl PlannerConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.speeds_mps.is_empty() {
            return Err(ConfigError::new("speeds_mps", "needs at least one speed"));
        }
        for (i, &v) in self.speeds_mps.iter().enumerate() {
            crate::config::positive_at_most(
                &format!("speeds_mps[{i}]"),
                v,
                crate::config::MAX_SPEED_MPS,
                "faster than any vehicle",
            )?;
        }
        if self.heading_changes_deg.is_empty() {
            return Err(ConfigError::new(
                "heading_changes_deg",
                "needs at least one heading change",
            ));
        }
        for (i, &dh) in self.heading_changes_deg.iter().enumerate() {
            if !dh.is_finite() || dh.abs() >= 180.0 {
                return Err(ConfigError::new(
                    format!("heading_changes_deg[{i}]"),
                    format!("must be finite and within (-180, 180), got {dh}"),
                ));
            }
            if dh != 0.0 && dh.abs() < MIN_HEADING_CHANGE_DEG {
                // A turn this slow never closes its circle within any run, and the window
                // over which arcs must stay admissible would be the length of that circle.
                return Err(ConfigError::new(
                    format!("heading_changes_deg[{i}]"),
                    format!(
                        "must be 0 or at least {MIN_HEADING_CHANGE_DEG} degrees a scan (a full turn in at most 3600 scans), got {dh}"
                    ),
                ));
            }
        }
        if self.cnet_horizon_scans == 0 {
            return Err(ConfigError::new("cnet_horizon_scans", "must be at least 1"));
        }
        if self.cmnet_horizon_scans == 0 {
            return Err(ConfigError::new(
                "cmnet_horizon_scans",
                "must be at least 1",
            ));
        }
        if self.planning_particles == 0 {
            return Err(ConfigError::new("planning_particles", "must be at least 1"));
        }
        for (i, &m) in self.turn_then_straight_scans.iter().enumerate() {
            if m == 0 || m >= self.cnet_horizon_scans.max(self.cmnet_horizon_scans) {
                // 0 is the straight arc, and a turn held to the horizon is the plain arc.
                return Err(ConfigError::new(
                    format!("turn_then_straight_scans[{i}]"),
                    format!(
                        "must be at least 1 and shorter than the longest horizon ({}), got {m}",
                        self.cnet_horizon_scans.max(self.cmnet_horizon_scans)
                    ),
                ));
            }
        }
        if self.admissible_window_scans == Some(0) {
            return Err(ConfigError::new(
                "admissible_window_scans",
                "must be at least 1",
            ));
        }
        Ok(())
    }

    /// Scans to close a full circle at the largest heading change; 1 when no arc turns.
    pub fn turn_circle_scans(&self) -> usize {
        let max_turn = self
            .heading_changes_deg
            .iter()
            .fold(0.0f64, |m, dh| m.max(dh.abs()));
        if max_turn > 0.0 {
            // Saturating: validate() bounds the turn from below, so this is at most 36,000.
            (360.0 / max_turn).ceil().min(usize::MAX as f64) as usize
        } else {
            1
        }
    }

    /// The scans over which an arc must stay admissible to be chosen, the same for every
    /// strategy: the longest horizon any strategy plans over, and at least a full turning
    /// circle (so that an AUV can always loop where it is). A window that followed each
    /// strategy's own horizon would let the myopic planner see 12 scans ahead at the
    /// boundary while planning over 1, and the long-horizon one no further than it plans.
    pub fn admissible_scans(&self) -> usize {
        self.admissible_window_scans.unwrap_or_else(|| {
            self.cnet_horizon_scans
                .max(self.cmnet_horizon_scans)
                .max(self.turn_circle_scans())
        })
    }

    /// Every arc of V x H, speeds outermost, in the order of the scenario lists, then the
    /// turn-then-straight arcs (by m, speed, heading change): the order in which ties are
    /// broken (the first arc of equal cost wins), so that an arc whose plain twin scores the
    /// same, as over a horizon of one scan, loses to it.
    pub fn arcs(&self) -> Vec<ArcChoice> {
        let plain = self.speeds_mps.iter().flat_map(|&speed_mps| {
            self.heading_changes_deg.iter().map(move |&dh| ArcChoice {
                speed_mps,
                heading_change_rad: dh.to_radians(),
                turn_scans: None,
            })
        });
        let bent = self.turn_then_straight_scans.iter().flat_map(|&m| {
            self.speeds_mps.iter().flat_map(move |&speed_mps| {
                self.heading_changes_deg
                    .iter()
                    .filter(|dh| **dh != 0.0)
                    .map(move |&dh| ArcChoice {
                        speed_mps,
                        heading_change_rad: dh.to_radians(),
                        turn_scans: Some(m),
                    })
            })
        });
        plain.chain(bent).collect()
    }
}

/// Where an AUV is and where it points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vec2,
    pub heading_rad: f64,
}

impl Pose {
    /// The receiver this pose makes of a towed line array.
    pub fn receiver(&self) -> Receiver {
        Receiver {
            position: self.position,
            heading_rad: self.heading_rad,
            kind: ArrayKind::TowedLine,
        }
    }
}

/// A smooth arc: a speed and a heading change per scan, held over the horizon, or for
/// `turn_scans` scans and then straight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArcChoice {
    pub speed_mps: f64,
    pub heading_change_rad: f64,
    /// Scans the turn lasts before the arc goes straight; `None`: the whole horizon.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turn_scans: Option<usize>,
}

impl ArcChoice {
    /// The poses at the next `horizon` scans: h_{n+1} = h_n + dh (dh = 0 from scan
    /// `turn_scans` on), p_{n+1} = p_n + v T [cos h_{n+1}, sin h_{n+1}].
    pub fn poses(&self, from: Pose, period_s: f64, horizon: usize) -> Vec<Pose> {
        let step = self.speed_mps * period_s;
        let turning = self.turn_scans.unwrap_or(usize::MAX);
        let mut pose = from;
        (0..horizon)
            .map(|n| {
                let dh = if n < turning {
                    self.heading_change_rad
                } else {
                    0.0
                };
                let heading_rad = wrap_angle(pose.heading_rad + dh);
                let position =
                    pose.position + step * Vec2::new(heading_rad.cos(), heading_rad.sin());
                pose = Pose {
                    position,
                    heading_rad,
                };
                pose
            })
            .collect()
    }
}

/// How an AUV chooses where to go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// Cognitive, independent, L = cnet_horizon_scans.
    Cnet,
    /// Cognitive, independent, myopic: L = cmnet_horizon_scans.
    Cmnet,
    /// Not cognitive: predefined stations or paths.
    Ncnet,
    /// Cognitive, scoring the network's probability of missing the target, planned in AUV order.
    Coordinated,
}

impl Strategy {
    pub const ALL: [Strategy; 4] = [
        Strategy::Cnet,
        Strategy::Cmnet,
        Strategy::Ncnet,
        Strategy::Coordinated,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Strategy::Cnet => "cnet",
            Strategy::Cmnet => "cmnet",
            Strategy::Ncnet => "ncnet",
            Strategy::Coordinated => "coordinated",
        }
    }

    /// The horizon this strategy plans over, `None` when it does not plan.
    pub fn horizon(self, config: &PlannerConfig) -> Option<usize> {
        match self {
            Strategy::Cnet | Strategy::Coordinated => Some(config.cnet_horizon_scans),
            Strategy::Cmnet => Some(config.cmnet_horizon_scans),
            Strategy::Ncnet => None,
        }
    }
}

impl std::str::FromStr for Strategy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Strategy::ALL
            .into_iter()
            .find(|strategy| strategy.name() == s)
            .ok_or_else(|| {
                format!("unknown strategy '{s}' (expected one of cnet, cmnet, ncnet, coordinated)")
            })
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The posterior predicted 1..L scans ahead, on a weighted subsample of particles: drawn
/// once per scan and shared by every arc and every AUV a replica plans for. As in the
/// filter, the surveillance area is the target's support: a predicted particle that leaves
/// it does not survive, and counts from then on as an absent target (cost 0).
#[derive(Debug, Clone)]
pub struct PredictedDensity {
    /// `states[n]`: the subsample's survivors n + 1 scans ahead, each of weight 1 / `drawn`.
    states: Vec<Vec<State>>,
    /// The size of the subsample drawn from the posterior.
    drawn: usize,
    /// The presence probability n + 1 scans ahead, carried along the Markov chain.
    presence: Vec<f64>,
}

impl PredictedDensity {
    /// Draws `count` particles from the weighted posterior (systematic resampling) and
    /// propagates them `horizon` scans with the motion model, dropping those that leave
    /// `area`. Seeded from (seed, scan), not from the AUV, so every replica holding the same
    /// posterior predicts the same.
    pub fn new(
        posterior: Posterior<'_>,
        target: &TargetModel,
        area: &Area,
        count: usize,
        horizon: usize,
        seed: u64,
        scan: u64,
    ) -> Self {
        let Posterior {
            presence,
            particles,
            weights,
        } = posterior;
        let mut rng = stream(seed, scan, Purpose::PlannerPrediction);
        let step = 1.0 / count as f64;
        let mut threshold = step * rng.random::<f64>();
        let mut cumulative = 0.0;
        let mut source = 0usize;
        let last = particles.len().saturating_sub(1);
        let mut current = Vec::with_capacity(count);
        for _ in 0..count {
            while source < last && cumulative + weights[source] < threshold {
                cumulative += weights[source];
                source += 1;
            }
            current.push(particles[source]);
            threshold += step;
        }
        let motion = target.sampler();
        let mut states = Vec::with_capacity(horizon);
        let mut presence_ahead = Vec::with_capacity(horizon);
        let mut q = presence;
        for _ in 0..horizon {
            for x in &mut current {
                *x = motion.sample(x, &mut rng);
            }
            current.retain(|x| area.contains(position(x)));
            q = target.predict_presence(q);
            states.push(current.clone());
            presence_ahead.push(q);
        }
        Self {
            states,
            drawn: count,
            presence: presence_ahead,
        }
    }

    pub fn horizon(&self) -> usize {
        self.states.len()
    }

    /// The survivors `ahead + 1` scans ahead, each standing for 1 / [`Self::drawn`] of the
    /// density.
    pub fn states(&self, ahead: usize) -> &[State] {
        &self.states[ahead]
    }

    /// How many particles were drawn from the posterior.
    pub fn drawn(&self) -> usize {
        self.drawn
    }

    pub fn presence(&self, ahead: usize) -> f64 {
        self.presence[ahead]
    }
}

/// One AUV's chosen arc and what it expects of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub arc: ArcChoice,
    /// The poses at the next L scans along the arc.
    pub poses: Vec<Pose>,
    /// rho, the expected cost-to-go of the arc.
    pub cost: f64,
    /// Whether every pose of the arc is admissible; false only when no arc was, and the
    /// planner took the one that stays admissible longest.
    pub admissible: bool,
}

/// An arc of a decision before it is scored: its poses over the horizon and how long it
/// stays admissible.
struct Candidate {
    arc: ArcChoice,
    poses: Vec<Pose>,
    admissible_steps: usize,
    outside_m: f64,
}

/// Everything a planning decision reads besides the AUV's own pose.
pub struct PlanningContext<'a, D: DetectionModel + ?Sized> {
    pub config: &'a PlannerConfig,
    pub arcs: &'a [ArcChoice],
    pub density: &'a PredictedDensity,
    pub detection: &'a D,
    pub source: Vec2,
    pub terrain: &'a Terrain,
    pub period_s: f64,
}

impl<D: DetectionModel + ?Sized> PlanningContext<'_, D> {
    /// Chooses the arc of least expected cost. `others` holds the planned poses of the AUVs
    /// planned before this one (coordinated planning); empty for independent planning.
    pub fn plan(&self, from: Pose, others: &[&[Pose]]) -> Plan {
        let horizon = self.density.horizon();
        // The source leg of P_D depends on the predicted particle and the step, not on the
        // receiver: taken once here for every arc and every other AUV's pose, as columns
        // over the particles so that each pose's P_D is one batched call.
        let legs: Vec<SourceLegs> = (0..horizon)
            .map(|n| {
                self.detection
                    .source_legs(self.density.states(n), self.source)
            })
            .collect();
        let mut scratch = Vec::with_capacity(self.density.drawn());
        // The others' joint miss probability for each predicted particle and step does not
        // depend on this AUV's arc: compute it once (the product over the others in their
        // order, from 1, as `Iterator::product`).
        let others_miss: Vec<Vec<f64>> = legs
            .iter()
            .enumerate()
            .map(|(n, legs)| {
                let mut miss = vec![1.0; legs.len()];
                for poses in others {
                    let pose = poses[n.min(poses.len() - 1)];
                    self.detection.detection_probabilities(
                        legs,
                        &pose.receiver(),
                        self.source,
                        &mut scratch,
                    );
                    for (miss, &pd) in miss.iter_mut().zip(&scratch) {
                        *miss *= 1.0 - sanitized_probability(pd);
                    }
                }
                miss
            })
            .collect();
        // Arcs share poses (a turn-then-straight arc turns as its plain twin for its first
        // scans): each step's expected miss is scored once per distinct pose.
        let mut scored = HashMap::new();

        // An arc counts as admissible only if it stays so over the planner's admissibility
        // window (the same for every strategy, at least the horizon): then the AUV can
        // always loop where it is, and no strategy is steered into a corner with no way out.
        let safety = self.config.admissible_scans().max(horizon);
        let candidates: Vec<Candidate> = self
            .arcs
            .iter()
            .map(|arc| {
                let mut poses = arc.poses(from, self.period_s, safety);
                let admissible_steps = poses
                    .iter()
                    .take_while(|p| self.terrain.admissible(p.position))
                    .count();
                let outside_m = self.terrain.distance_outside(poses[0].position);
                poses.truncate(horizon);
                Candidate {
                    arc: *arc,
                    poses,
                    admissible_steps,
                    outside_m,
                }
            })
            .collect();
        // A model that gives NaN must not make its arc win every comparison.
        let mut cost = |poses: &[Pose]| {
            Some(self.cost(poses, &legs, &others_miss, &mut scored, &mut scratch))
                .filter(|c| !c.is_nan())
                .unwrap_or(f64::INFINITY)
        };
        let plan = |candidate: Candidate, cost: f64| Plan {
            arc: candidate.arc,
            admissible: candidate.admissible_steps == safety,
            poses: candidate.poses,
            cost,
        };
        // Only an admissible arc can be chosen while there is one, so only those are
        // scored (the P_D of an arc is most of a decision; near the area's edge many arcs
        // leave it): the first of least cost, in arc order.
        let mut best: Option<Plan> = None;
        let mut fallback: Option<Candidate> = None;
        for candidate in candidates {
            if candidate.admissible_steps == safety {
                let cost = cost(&candidate.poses);
                if best.as_ref().is_none_or(|b| cost < b.cost) {
                    best = Some(plan(candidate, cost));
                }
            } else if best.is_none() {
                // Without an admissible arc: the one admissible longest, then the one whose
                // first pose is nearest the area (an AUV outside heads back in).
                let better = fallback.as_ref().is_none_or(|f| {
                    candidate.admissible_steps > f.admissible_steps
                        || (candidate.admissible_steps == f.admissible_steps
                            && candidate.outside_m < f.outside_m)
                });
                if better {
                    fallback = Some(candidate);
                }
            }
        }
        best.unwrap_or_else(|| {
            let candidate = fallback.expect("the planner config has at least one arc");
            let cost = cost(&candidate.poses);
            plan(candidate, cost)
        })
    }

    /// rho(tau) = sum_n q_n E[C(X_n, p_n)], C = (1 - P_D(x, p_n)) prod_others (1 - P_D).
    /// `legs[n]` are the source legs of the particles n + 1 scans ahead; `scored` holds
    /// the expected miss of every (step, pose) scored so far; `scratch` one step's P_D.
    fn cost(
        &self,
        poses: &[Pose],
        legs: &[SourceLegs],
        others_miss: &[Vec<f64>],
        scored: &mut HashMap<(usize, [u64; 3]), f64>,
        scratch: &mut Vec<f64>,
    ) -> f64 {
        poses
            .iter()
            .enumerate()
            .map(|(n, pose)| {
                let key = (
                    n,
                    [
                        pose.position.x.to_bits(),
                        pose.position.y.to_bits(),
                        pose.heading_rad.to_bits(),
                    ],
                );
                let miss = *scored.entry(key).or_insert_with(|| {
                    self.detection.detection_probabilities(
                        &legs[n],
                        &pose.receiver(),
                        self.source,
                        scratch,
                    );
                    // In particle order: the sum is the same bits however P_D was batched.
                    scratch
                        .iter()
                        .zip(&others_miss[n])
                        .map(|(&pd, others)| (1.0 - sanitized_probability(pd)) * others)
                        .sum::<f64>()
                });
                self.density.presence(n) * miss / self.density.drawn() as f64
            })
            .sum()
    }
}

/// Follows a predefined path (NC-NET): heads for the next waypoint at `speed_mps` and holds
/// station at the last one. Returns the next pose and the index of the waypoint it heads for.
pub fn follow_path(
    from: Pose,
    waypoints: &[Vec2],
    next: usize,
    speed_mps: f64,
    period_s: f64,
) -> (Pose, usize) {
    let mut next = next;
    let mut pose = from;
    let mut budget = speed_mps * period_s;
    while next < waypoints.len() && budget > 0.0 {
        let to = waypoints[next] - pose.position;
        let distance = to.norm();
        if distance <= budget {
            pose.position = waypoints[next];
            if distance > 0.0 {
                pose.heading_rad = to.y.atan2(to.x);
            }
            budget -= distance;
            next += 1;
        } else {
            pose.heading_rad = to.y.atan2(to.x);
            pose.position += to * (budget / distance);
            budget = 0.0;
        }
    }
    (pose, next)
}

#[cfg(test)]
mod tests;
