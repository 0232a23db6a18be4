//! The in-process engine: the whole scan loop of a run in one process (world, every AUV's
//! agent, the link model between them), producing the per-scan records and the summary
//! that the distributed runtime must reproduce.
//!
//! Each scan, every AUV's report goes through [`LinkModel::scan`]: a report delivered in
//! time is fused at its own scan, one delivered `n` scans late is handed to the receiver
//! at scan + n (which folds it in out of sequence), and a blocked one never arrives.
//! Each report first passes the link's encoding ([`crate::carrier`]): with the compact
//! modem frame a peer fuses the decoded, quantised report, its cut contacts missing,
//! while the sender fuses its own report as it heard it.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::agent::{AuvAgent, ContactReport, Mission};
use crate::config::ConfigError;
use crate::declaration::DeclarationConfig;
use crate::filter::ScanEstimate;
use crate::geometry::Vec2;
use crate::link::{BlockReason, Fate, LinkCounts, LinkModel, Transmission};
use crate::planner::{Pose, Strategy};
use crate::scenario::Scenario;
use crate::sensor::Contact;
use crate::target::{position, State};
use crate::world::World;

/// One AUV replica at one scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AuvScanRecord {
    pub auv: u32,
    /// Where it was at the ping.
    pub pose: Pose,
    pub contacts: Vec<Contact>,
    /// Which of `contacts` came from the target (ground truth, for the records only).
    pub target_contact: Option<usize>,
    /// Its replica's posterior after fusing the scan.
    pub estimate: ScanEstimate,
    /// The expected cost-to-go of the arc it chose, for planning strategies.
    pub plan_cost: Option<f64>,
    /// The poses at the next scans along that arc (empty without a plan): drawn in the
    /// Foxglove recording, not in the CSVs.
    #[serde(default)]
    pub plan_path: Vec<Pose>,
}

/// Everything that happened at one scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanRecord {
    pub scan: u64,
    pub truth: Option<State>,
    pub auvs: Vec<AuvScanRecord>,
}

/// A replica's particles at one scan, for the posterior figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub scan: u64,
    pub auv: u32,
    pub presence: f64,
    pub positions: Vec<Vec2>,
    pub truth: Option<Vec2>,
}

/// A bounded subsample of a replica's particles at one scan, for the recording: each
/// point's weight is its share of the posterior (the weights sum to 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cloud {
    pub scan: u64,
    pub auv: u32,
    pub points: Vec<(Vec2, f64)>,
}

/// One AUV's rejoin: from `scan` on it fused again, its replica taken `from` a `peer`, its
/// `checkpoint`, or the `prior` (a fresh filter).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejoinRecord {
    pub auv: u32,
    pub scan: u64,
    pub from: String,
}

/// What a run amounts to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub scenario: String,
    pub strategy: Strategy,
    pub seed: u64,
    pub scans: u64,
    /// The fleet's size (every AUV, whether or not it has rows).
    pub auvs: usize,
    /// The first scan at which any AUV's replica declares the target; `None` if never.
    pub declared_scan: Option<u64>,
    /// The replica that declared first (lowest id on a tie).
    pub declared_by: Option<u32>,
    /// Whether the target was present at the declaration scan.
    pub declaration_correct: Option<bool>,
    /// The first scan at which any AUV had a contact from the target.
    pub first_detection_scan: Option<u64>,
    /// Scans at which two or more AUVs had a contact from the target.
    pub multiple_detection_scans: usize,
    /// Scans without a row of an AUV's (it died, or was late past the run's end), per AUV
    /// that has any; empty when every AUV has a row at every scan. `final_presence` and
    /// the divergences are then over the rows there are.
    pub missing_rows: std::collections::BTreeMap<u32, u64>,
    /// AUVs that were restarted and rejoined the run (the distributed runtime only), in
    /// the order the recorder heard them.
    #[serde(default)]
    pub rejoins: Vec<RejoinRecord>,
    /// Presence of the lowest-numbered AUV's replica at the last scan it reported.
    pub final_presence: f64,
    pub final_presence_per_auv: Vec<f64>,
    /// Mean distance from the declaring replica's estimate to the target over the scans
    /// from the declaration on where the target is present.
    pub position_error_after_declaration_m: Option<f64>,
    /// Distance from the declaring replica's estimate to the target at the declaration
    /// scan (`None` if never declared or declared while absent): tells a declaration on the
    /// target from one on clutter or a ghost.
    pub declaration_error_m: Option<f64>,
    /// The rule's threshold (also in `declaration`).
    pub declaration_threshold: f64,
    /// The declaration rule the run was judged by.
    pub declaration: DeclarationConfig,
    /// Replica divergence: per scan the largest difference in presence between two
    /// replicas, averaged over the scans, and its largest value.
    pub replica_presence_divergence_mean: f64,
    pub replica_presence_divergence_max: f64,
    /// Per scan with the target present the largest distance between two replicas'
    /// posterior means; the median over those scans (`None` for a single AUV).
    pub replica_position_divergence_median_m: Option<f64>,
}

/// Every directed link's counts, by (from, to).
pub type LinkTally = BTreeMap<(u32, u32), LinkCounts>;

/// The records and summary of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOutcome {
    pub records: Vec<ScanRecord>,
    pub snapshots: Vec<Snapshot>,
    pub summary: RunSummary,
    /// Every directed link's counts.
    pub links: BTreeMap<(u32, u32), LinkCounts>,
    /// Per AUV, contacts its reports lost because the link's frame held no more
    /// (`link.encoding = "compact"`).
    pub cut_contacts: Vec<u64>,
    /// Every directed link's cumulative counts after each scan, in scan order (the
    /// recording's per-scan link counters).
    pub scan_links: Vec<(u64, LinkTally)>,
}

impl ScanRecord {
    /// How far the replicas of this scan disagree: the largest difference in presence and
    /// the largest distance between posterior means (both 0 for fewer than two).
    pub fn divergence(&self) -> (f64, f64) {
        let mut presence: f64 = 0.0;
        let mut distance: f64 = 0.0;
        for (i, a) in self.auvs.iter().enumerate() {
            for b in &self.auvs[i + 1..] {
                presence = presence.max((a.estimate.presence - b.estimate.presence).abs());
                distance =
                    distance.max((a.estimate.mean_position() - b.estimate.mean_position()).norm());
            }
        }
        (presence, distance)
    }
}

/// Particles kept per snapshot: enough to show the shape of the posterior.
pub const SNAPSHOT_PARTICLES: usize = 2000;

/// Runs `scenario` with `strategy` and `seed`, calling `on_scan` after every scan (for a
/// progress display).
pub fn run(
    scenario: &Scenario,
    mission: Arc<Mission>,
    strategy: Strategy,
    seed: u64,
    mut on_scan: impl FnMut(&ScanRecord),
) -> Result<RunOutcome, ConfigError> {
    run_observed(scenario, mission, strategy, seed, |record, _| {
        on_scan(record)
    })
}

/// [`run`], with every agent as it is after each scan handed to `on_scan` too (its filter's
/// particles, its pose), for recordings and tests that look inside the replicas.
pub fn run_observed(
    scenario: &Scenario,
    mission: Arc<Mission>,
    strategy: Strategy,
    seed: u64,
    mut on_scan: impl FnMut(&ScanRecord, &[AuvAgent]),
) -> Result<RunOutcome, ConfigError> {
    let world = World::new(scenario, seed);
    let fleet = mission.fleet.len();
    let mut agents: Vec<AuvAgent> = (0..fleet as u32)
        .map(|id| AuvAgent::new(id, mission.clone(), strategy, seed))
        .collect::<Result<_, _>>()?;
    mission.check_carrier()?;
    let mut link = LinkModel::new(mission.link.clone(), fleet, seed, mission.period_s())?;
    let mut cut_contacts = vec![0u64; fleet];
    // Per receiver: the scan at which a peer's report is handed over -> the reports.
    let mut in_flight: Vec<BTreeMap<u64, Vec<ContactReport>>> = vec![BTreeMap::new(); fleet];
    let mut records = Vec::with_capacity(scenario.scans as usize);
    let mut scan_links = Vec::with_capacity(scenario.scans as usize);
    let mut snapshots = Vec::new();
    for scan in 1..=scenario.scans {
        let drawn: Vec<_> = agents
            .iter()
            .map(|agent| world.contacts(seed, scan, agent.id(), agent.pose(), &mission.detection))
            .collect();
        let reports: Vec<ContactReport> = agents
            .iter()
            .zip(&drawn)
            .map(|(agent, d)| ContactReport {
                auv: agent.id(),
                scan,
                pose: agent.pose(),
                contacts: d.contacts.clone(),
            })
            .collect();
        // What the peers get of each report: itself, or its compact frame decoded.
        let carried: Vec<_> = reports.iter().map(|r| mission.carry(r)).collect();
        let mut transmissions = Vec::with_capacity(fleet);
        for (r, c) in reports.iter().zip(&carried) {
            cut_contacts[r.auv as usize] += c.cut.len() as u64;
            if c.report.is_some() {
                transmissions.push(Transmission {
                    from: r.auv,
                    bytes: c.bytes,
                    position: r.pose.position,
                });
            } else {
                // No frame holds it: nothing is sent, as for a report over the length.
                link.count_missed(r.auv, BlockReason::TooLong);
            }
        }
        let receivers: Vec<Vec2> = reports.iter().map(|r| r.pose.position).collect();
        for delivery in link.scan(scan, &transmissions, &receivers) {
            if let Fate::Delivered { late_scans, .. } = delivery.fate {
                let sent = carried[delivery.from as usize].report.clone();
                in_flight[delivery.to as usize]
                    .entry(scan + late_scans)
                    .or_default()
                    .extend(sent);
            }
        }
        scan_links.push((scan, link.counts().clone()));
        let truth = world.truth(scan);
        let auvs: Vec<AuvScanRecord> = agents
            .iter_mut()
            .zip(reports.iter().zip(&drawn))
            .zip(&mut in_flight)
            .map(|((agent, (report, d)), inbox)| {
                let mut heard = vec![report.clone()];
                heard.extend(inbox.remove(&scan).unwrap_or_default());
                let step = agent.step(scan, &heard);
                AuvScanRecord {
                    auv: agent.id(),
                    pose: report.pose,
                    contacts: report.contacts.clone(),
                    target_contact: d.target_index,
                    estimate: step.estimate,
                    plan_cost: step.plan.as_ref().map(|p| p.cost),
                    plan_path: step.plan.map(|p| p.poses).unwrap_or_default(),
                }
            })
            .collect();
        if scenario.report.snapshot_scans.contains(&scan) {
            for agent in &agents {
                snapshots.push(snapshot(scan, agent, truth));
            }
        }
        let record = ScanRecord { scan, truth, auvs };
        on_scan(&record, &agents);
        records.push(record);
    }
    let summary = summarize(
        &scenario.name,
        strategy,
        seed,
        &mission.declaration,
        mission.fleet.len(),
        &records,
    );
    Ok(RunOutcome {
        records,
        snapshots,
        summary,
        links: link.counts().clone(),
        cut_contacts,
        scan_links,
    })
}

/// Agent `agent`'s particles at `scan` (a sample of them, every replica sampling the same
/// way), with the truth if known.
pub fn snapshot(scan: u64, agent: &AuvAgent, truth: Option<State>) -> Snapshot {
    let particles = agent.filter().particles();
    let stride = particles.len().div_ceil(SNAPSHOT_PARTICLES).max(1);
    Snapshot {
        scan,
        auv: agent.id(),
        presence: agent.filter().presence(),
        positions: particles.iter().step_by(stride).map(position).collect(),
        truth: truth.as_ref().map(position),
    }
}

/// Agent `agent`'s particles at `scan`, at most `count` of them: a systematic subsample by
/// weight with the offset fixed at half a step (no random draw, so that the engine and an
/// AUV node holding the same replica take the same points). A particle drawn k times is
/// one point of weight k / `count`; so are equal particles next to each other, which the
/// resampler leaves as copies.
pub fn cloud(scan: u64, agent: &AuvAgent, count: usize) -> Cloud {
    let filter = agent.filter();
    Cloud {
        scan,
        auv: agent.id(),
        points: systematic_subsample(filter.particles(), filter.weights(), count),
    }
}

/// The systematic subsample of [`cloud`]: positions and weights summing to 1 (empty for
/// no particles or `count` 0). Weights not finite or negative count as 0; if none is
/// positive the particles count as equally weighted.
pub fn systematic_subsample(
    particles: &[State],
    weights: &[f64],
    count: usize,
) -> Vec<(Vec2, f64)> {
    let n = particles.len().min(weights.len());
    if n == 0 || count == 0 {
        return Vec::new();
    }
    let weight = |i: usize| {
        let w = weights[i];
        if w.is_finite() && w > 0.0 {
            w
        } else {
            0.0
        }
    };
    let total: f64 = (0..n).map(weight).sum();
    let uniform = !(total > 0.0 && total.is_finite());
    let weight = |i: usize| {
        if uniform {
            1.0 / n as f64
        } else {
            weight(i) / total
        }
    };
    let step = 1.0 / count as f64;
    let mut threshold = step / 2.0;
    let mut cumulative = weight(0);
    let mut source = 0usize;
    let mut points: Vec<(Vec2, f64)> = Vec::with_capacity(count.min(n));
    for _ in 0..count {
        while source + 1 < n && cumulative < threshold {
            source += 1;
            cumulative += weight(source);
        }
        let p = position(&particles[source]);
        match points.last_mut() {
            Some((last, w)) if *last == p => *w += step,
            _ => points.push((p, step)),
        }
        threshold += step;
    }
    points
}

/// The summary of a run's records; the distributed recorder computes it the same way.
pub fn summarize(
    scenario: &str,
    strategy: Strategy,
    seed: u64,
    declaration: &DeclarationConfig,
    fleet: usize,
    records: &[ScanRecord],
) -> RunSummary {
    // Replicas are looked up by AUV id, and one may be missing from some scans (a node
    // that died mid-run in the distributed runtime).
    let ids: std::collections::BTreeSet<u32> = records
        .iter()
        .flat_map(|r| r.auvs.iter().map(|a| a.auv))
        .collect();
    fn replica(r: &ScanRecord, id: u32) -> Option<&ScanEstimate> {
        r.auvs.iter().find(|a| a.auv == id).map(|a| &a.estimate)
    }
    let presences: Vec<(u64, Vec<(u32, f64)>)> = records
        .iter()
        .map(|r| {
            let mut replicas: Vec<(u32, f64)> = r
                .auvs
                .iter()
                .map(|a| (a.auv, a.estimate.presence))
                .collect();
            replicas.sort_by_key(|&(auv, _)| auv);
            (r.scan, replicas)
        })
        .collect();
    let first = declaration
        .declare(presences.iter().map(|(k, v)| (*k, v.as_slice())))
        .map(|d| (d.scan, d.by));
    let error_at = |r: &ScanRecord, id: u32| {
        let estimate = replica(r, id)?;
        r.truth
            .map(|x| (estimate.mean_position() - position(&x)).norm())
    };
    let position_error = first.and_then(|(scan, id)| {
        let errors: Vec<f64> = records
            .iter()
            .filter(|r| r.scan >= scan)
            .filter_map(|r| error_at(r, id))
            .collect();
        (!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64)
    });
    let declaration_error = first.and_then(|(scan, id)| {
        records
            .iter()
            .find(|r| r.scan == scan)
            .and_then(|r| error_at(r, id))
    });
    let detections = |r: &ScanRecord| r.auvs.iter().filter(|a| a.target_contact.is_some()).count();
    let first_detection_scan = records.iter().find(|r| detections(r) > 0).map(|r| r.scan);
    let multiple_detection_scans = records.iter().filter(|r| detections(r) > 1).count();
    // Each replica's presence at the last scan it reported.
    let final_presence_per_auv: Vec<f64> = ids
        .iter()
        .filter_map(|&id| {
            records
                .iter()
                .rev()
                .find_map(|r| replica(r, id))
                .map(|e| e.presence)
        })
        .collect();
    let divergence: Vec<(f64, f64)> = records.iter().map(ScanRecord::divergence).collect();
    let presence_divergence = divergence.iter().map(|d| d.0);
    let mut position_divergence: Vec<f64> = records
        .iter()
        .zip(&divergence)
        .filter(|(r, _)| r.truth.is_some() && r.auvs.len() > 1)
        .map(|(_, d)| d.1)
        .collect();
    position_divergence.sort_by(f64::total_cmp);
    let median = |v: &[f64]| match v.len() {
        0 => None,
        n if n % 2 == 1 => Some(v[n / 2]),
        n => Some(0.5 * (v[n / 2 - 1] + v[n / 2])),
    };
    // Over the whole fleet: an AUV that never reported a row is missing from every scan.
    let missing_rows = (0..fleet as u32)
        .chain(ids.iter().copied())
        .collect::<std::collections::BTreeSet<u32>>()
        .into_iter()
        .map(|id| {
            let missing = records.iter().filter(|r| replica(r, id).is_none()).count();
            (id, missing as u64)
        })
        .filter(|&(_, missing)| missing > 0)
        .collect();
    RunSummary {
        missing_rows,
        rejoins: Vec::new(),
        replica_presence_divergence_mean: if records.is_empty() {
            0.0
        } else {
            presence_divergence.clone().sum::<f64>() / records.len() as f64
        },
        replica_presence_divergence_max: presence_divergence.fold(0.0, f64::max),
        replica_position_divergence_median_m: median(&position_divergence),
        scenario: scenario.to_string(),
        strategy,
        seed,
        scans: records.len() as u64,
        auvs: fleet.max(ids.len()),
        declared_scan: first.map(|(s, _)| s),
        declared_by: first.map(|(_, id)| id),
        declaration_correct: first
            .map(|(s, _)| records.iter().any(|r| r.scan == s && r.truth.is_some())),
        first_detection_scan,
        multiple_detection_scans,
        final_presence: final_presence_per_auv.first().copied().unwrap_or(f64::NAN),
        final_presence_per_auv,
        position_error_after_declaration_m: position_error,
        declaration_error_m: declaration_error,
        declaration_threshold: declaration.threshold,
        declaration: *declaration,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::ScanEstimate;
    use nalgebra::Matrix4;

    fn short_scenario(overrides: &[(&str, &str)]) -> Scenario {
        let mut all = vec![
            ("scans", "15"),
            ("filter.particles", "2000"),
            ("filter.births", "300"),
            ("planner.planning_particles", "200"),
        ];
        all.extend_from_slice(overrides);
        Scenario::default_collab13(&all).unwrap()
    }

    #[test]
    fn a_cloud_is_bounded_sums_to_one_and_follows_the_weights() {
        let state = |x: f64| State::new(x, 0.0, 0.0, 0.0);
        // Particle 1 has half the weight: half the picks, merged into one point.
        let particles: Vec<State> = (0..10).map(|i| state(i as f64)).collect();
        let mut weights = vec![0.5 / 9.0; 10];
        weights[1] = 0.5;
        let points = systematic_subsample(&particles, &weights, 4);
        assert!(points.len() <= 4, "{points:?}");
        let total: f64 = points.iter().map(|(_, w)| w).sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        let heavy = points
            .iter()
            .find(|(p, _)| p.x == 1.0)
            .expect("the heavy particle");
        assert!((heavy.1 - 0.5).abs() < 1e-12, "{points:?}");
        // Adjacent copies (what the resampler leaves) are one point; the same input gives
        // the same points; a bound above the particles takes each at most once per pick.
        let copies = vec![state(3.0); 6];
        assert_eq!(
            systematic_subsample(&copies, &[1.0 / 6.0; 6], 3),
            vec![(Vec2::new(3.0, 0.0), 1.0)]
        );
        assert_eq!(points, systematic_subsample(&particles, &weights, 4));
        assert!(systematic_subsample(&particles, &weights, 0).is_empty());
        // Weights that are all unusable count as equal.
        let nan = systematic_subsample(&particles, &[f64::NAN; 10], 10);
        assert_eq!(nan.len(), 10);
    }

    fn run_once(scenario: &Scenario, strategy: Strategy, seed: u64) -> RunOutcome {
        let mission = Arc::new(Mission::from_scenario(scenario).unwrap());
        run(scenario, mission, strategy, seed, |_| {}).unwrap()
    }

    #[test]
    fn same_seed_same_records_and_replicas_agree_on_a_perfect_network() {
        let scenario = short_scenario(&[]);
        for strategy in Strategy::ALL {
            let a = run_once(&scenario, strategy, 4);
            let b = run_once(&scenario, strategy, 4);
            assert_eq!(a.records, b.records, "{strategy}");
            assert_eq!(a.records.len(), 15);
            for record in &a.records {
                let first = &record.auvs[0].estimate;
                for other in &record.auvs[1..] {
                    assert_eq!(
                        other.estimate, *first,
                        "{strategy} scan {}: replicas differ",
                        record.scan
                    );
                }
            }
        }
    }

    #[test]
    fn the_target_sets_no_contact_before_it_appears_and_ncnet_holds_station() {
        let scenario = short_scenario(&[
            ("truth.appears_at_scan", "10"),
            ("detection.model", "constant"),
            ("detection.probability", "1.0"),
        ]);
        let out = run_once(&scenario, Strategy::Ncnet, 2);
        for record in &out.records {
            assert_eq!(record.truth.is_some(), record.scan >= 10);
            for auv in &record.auvs {
                assert_eq!(
                    auv.target_contact.is_some(),
                    record.scan >= 10,
                    "P_D = 1 detects exactly when present"
                );
                assert_eq!(
                    auv.pose.position,
                    scenario.auvs[auv.auv as usize].start(),
                    "NC-NET with no path holds station"
                );
            }
        }
    }

    fn record(scan: u64, truth: Option<State>, presences: &[f64], x: f64) -> ScanRecord {
        ScanRecord {
            scan,
            truth,
            auvs: presences
                .iter()
                .enumerate()
                .map(|(i, &presence)| AuvScanRecord {
                    auv: i as u32,
                    pose: Pose {
                        position: Vec2::zeros(),
                        heading_rad: 0.0,
                    },
                    contacts: Vec::new(),
                    target_contact: None,
                    estimate: ScanEstimate {
                        scan,
                        presence,
                        predicted_presence: presence,
                        mean: State::new(x, 0.0, 0.0, 0.0),
                        covariance: Matrix4::zeros(),
                        effective_sample_size: 1.0,
                        log_likelihood_ratio: 0.0,
                        mass_outside_area: 0.0,
                    },
                    plan_cost: None,
                    plan_path: Vec::new(),
                })
                .collect(),
        }
    }

    #[test]
    fn summary_takes_the_first_replica_to_declare_and_its_error_afterwards() {
        let target = Some(State::new(100.0, 0.0, 0.0, 0.0));
        let mut records = vec![
            record(1, target, &[0.2, 0.3], 0.0),
            record(2, target, &[0.4, 0.6], 40.0),
            record(3, target, &[0.7, 0.9], 80.0),
            record(4, None, &[0.8, 0.9], 500.0),
        ];
        records[1].auvs[1].target_contact = Some(0);
        records[2].auvs[0].target_contact = Some(0);
        records[2].auvs[1].target_contact = Some(0);
        let first = DeclarationConfig::paper();
        let s = summarize("t", Strategy::Cnet, 9, &first, 2, &records);
        assert_eq!(s.declared_scan, Some(2));
        assert_eq!(s.declared_by, Some(1));
        assert_eq!(s.declaration_correct, Some(true));
        // Errors at scans 2 and 3 (the target is absent at 4): 60 and 20 m.
        assert_eq!(s.position_error_after_declaration_m, Some(40.0));
        assert_eq!(s.declaration_error_m, Some(60.0));
        assert_eq!(
            (s.first_detection_scan, s.multiple_detection_scans),
            (Some(2), 1)
        );
        assert_eq!(s.final_presence, 0.8);
        // A replica missing from later scans (its node died) is judged on what it reported.
        assert_eq!(
            summarize("t", Strategy::Cnet, 9, &first, 3, &records).missing_rows,
            [(2, 4)].into_iter().collect(),
            "an AUV with no row at all is missing from every scan"
        );
        let mut partial = records.clone();
        partial[3].auvs.remove(1);
        partial[2].auvs.remove(0);
        let p = summarize("t", Strategy::Cnet, 9, &first, 2, &partial);
        assert_eq!(
            (p.auvs, p.declared_scan, p.declared_by),
            (2, Some(2), Some(1))
        );
        assert_eq!(p.final_presence_per_auv, vec![0.8, 0.9]);
        assert!(s.missing_rows.is_empty());
        assert_eq!(p.missing_rows, [(0, 1), (1, 1)].into_iter().collect());
        let never = summarize("t", Strategy::Ncnet, 9, &first.at(0.95), 2, &records);
        assert_eq!(
            (
                never.declared_scan,
                never.position_error_after_declaration_m
            ),
            (None, None)
        );
    }

    #[test]
    fn a_link_that_drops_nothing_gives_exactly_the_perfect_network() {
        let perfect = short_scenario(&[]);
        let zero = short_scenario(&[("link.drop_percentage", "0"), ("link.comms_range", "1e9")]);
        for strategy in [Strategy::Cnet, Strategy::Coordinated] {
            let a = run_once(&perfect, strategy, 5);
            let b = run_once(&zero, strategy, 5);
            assert_eq!(a.records, b.records, "{strategy}");
            for (&(from, to), c) in &b.links {
                assert_eq!((c.sent, c.delivered), (15, 15), "{from}->{to}");
            }
            assert!(b.records.iter().all(|r| r.divergence() == (0.0, 0.0)));
            assert_eq!(b.summary.replica_presence_divergence_max, 0.0);
        }
    }

    /// Every report dropped: each replica fuses its own contacts only, exactly as a fleet
    /// of one would (NC-NET, so that its path does not depend on what it heard), and the
    /// replicas drift apart.
    #[test]
    fn a_link_that_drops_everything_leaves_each_auv_alone() {
        let lost = short_scenario(&[("link.drop_percentage", "100")]);
        let out = run_once(&lost, Strategy::Ncnet, 6);
        assert_eq!(out.records.len(), 15);
        for c in out.links.values() {
            assert_eq!((c.sent, c.delivered), (15, 0));
            assert_eq!(c.blocked(crate::link::BlockReason::Dropped), 15);
        }
        let alone = run_once(&short_scenario(&[("fleet.size", "1")]), Strategy::Ncnet, 6);
        for (a, b) in out.records.iter().zip(&alone.records) {
            assert_eq!(a.auvs[0], b.auvs[0], "scan {}", a.scan);
        }
        assert!(out.summary.replica_presence_divergence_max > 0.0);
    }

    /// Reports delayed past the update deadline reach the peer a scan late and are folded
    /// in out of sequence; with no depth to fold them in, they are counted late and lost.
    #[test]
    fn late_reports_are_folded_in_out_of_sequence_or_counted_late() {
        let late = [
            ("link.update_deadline_s", "0.5"),
            ("link.acoustic.bit_rate_bps", "1000"),
        ];
        let folded = run_once(&short_scenario(&late), Strategy::Ncnet, 7);
        for c in folded.links.values() {
            assert_eq!((c.sent, c.delivered), (15, 15));
        }
        let mut no_depth = late.to_vec();
        no_depth.push(("link.out_of_sequence_depth", "0"));
        let dropped = run_once(&short_scenario(&no_depth), Strategy::Ncnet, 7);
        for c in dropped.links.values() {
            assert_eq!(c.blocked(crate::link::BlockReason::Late), 15);
        }
        // Folding the late reports in changes the posteriors from scan 2 on, and brings
        // the replicas closer than dropping them does.
        assert_ne!(
            folded.records[5].auvs[0].estimate,
            dropped.records[5].auvs[0].estimate
        );
        assert!(
            folded.summary.replica_presence_divergence_mean
                < dropped.summary.replica_presence_divergence_mean
        );
    }

    /// A carrier that keeps only the first contact of each report and rounds its range
    /// to 100 m: the peers fuse what it carries, the sender what it heard, and every
    /// contact left out is counted.
    #[derive(Debug)]
    struct FirstContactOnly;

    impl crate::carrier::ReportCarrier for FirstContactOnly {
        fn encoding(&self) -> crate::link::Encoding {
            crate::link::Encoding::Compact
        }

        fn carry(&self, report: &ContactReport) -> crate::carrier::Carried {
            let mut kept = report.clone();
            kept.contacts.truncate(1);
            for c in &mut kept.contacts {
                c.range_m = (c.range_m / 100.0).round() * 100.0;
            }
            crate::carrier::Carried {
                report: Some(kept),
                bytes: 10,
                cut: (1..report.contacts.len()).collect(),
            }
        }
    }

    #[test]
    fn the_link_encoding_is_what_the_peers_fuse_and_cut_contacts_are_counted() {
        let scenario = short_scenario(&[("link.encoding", "compact")]);
        let bare = Arc::new(Mission::from_scenario(&scenario).unwrap());
        let refused = run(&scenario, bare, Strategy::Ncnet, 8, |_| {}).unwrap_err();
        assert!(refused.to_string().contains("link.encoding"), "{refused}");

        let mission = Mission::from_scenario(&scenario)
            .unwrap()
            .with_carrier(Arc::new(FirstContactOnly));
        let out = run(&scenario, Arc::new(mission), Strategy::Ncnet, 8, |_| {}).unwrap();
        let full = run_once(&short_scenario(&[]), Strategy::Ncnet, 8);
        for auv in 0..2 {
            let expected: u64 = out
                .records
                .iter()
                .map(|r| r.auvs[auv].contacts.len().saturating_sub(1) as u64)
                .sum();
            assert!(expected > 0, "clutter gives several contacts a scan");
            assert_eq!(out.cut_contacts[auv], expected);
        }
        assert_eq!(full.cut_contacts, vec![0, 0]);
        // The same contacts heard, different data fused: the replicas part from the
        // full-precision run's, and from each other (each fuses its own in full).
        assert_eq!(
            out.records[0].auvs[0].contacts,
            full.records[0].auvs[0].contacts
        );
        assert_ne!(
            out.records[0].auvs[0].estimate,
            full.records[0].auvs[0].estimate
        );
        assert!(out.summary.replica_presence_divergence_max > 0.0);
    }
}
