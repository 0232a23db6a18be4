//! Seeded behaviour tests of the Bernoulli filter on small synthetic scenarios.

use super::*;
use crate::detection::{ConstantDetection, RangeDetection};
use crate::rng::{stream, Purpose};
use crate::sensor::{ClutterModel, SensorNoise};
use std::f64::consts::FRAC_PI_2;

fn target_model() -> TargetModel {
    crate::target::spec_proposal_model()
}

fn sensor(clutter: f64) -> SensorModel {
    SensorModel {
        noise: SensorNoise {
            sigma_range_m: 15.0,
            sigma_bearing_deg: 2.0,
        },
        clutter: ClutterModel {
            mean_count: clutter,
            max_range_m: 20_000.0,
        },
    }
}

fn config() -> FilterConfig {
    FilterConfig {
        particles: 10_000,
        births: 1_000,
        uniform_birth_fraction: 0.1,
        birth_velocity_std_mps: 1.5,
        resample_jitter: 0.2,
        gate_sigmas: 6.0,
        threads: 1,
    }
}

fn area() -> Area {
    Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap()
}

/// A receiver's track: where it starts, its constant velocity, its heading.
#[derive(Clone, Copy)]
struct Track {
    start: Vec2,
    velocity: Vec2,
    heading: f64,
}

impl Track {
    fn fixed(x: f64, y: f64, heading: f64) -> Self {
        Self {
            start: Vec2::new(x, y),
            velocity: Vec2::zeros(),
            heading,
        }
    }

    fn at(&self, scan: u64, period: f64) -> Receiver {
        Receiver {
            position: self.start + self.velocity * (scan as f64 * period),
            heading_rad: self.heading,
            kind: ArrayKind::TowedLine,
        }
    }
}

struct Scenario {
    sensor: SensorModel,
    source: Vec2,
    receivers: Vec<Track>,
    /// The target at scan 0 moving at constant velocity, or no target.
    target: Option<State>,
    detection: ConstantDetection,
}

struct Outcome {
    estimates: Vec<ScanEstimate>,
    truth: Vec<Option<State>>,
    filter: BernoulliFilter,
}

impl Scenario {
    fn truth_at(&self, scan: u64) -> Option<State> {
        let period = target_model().scan_period_s;
        self.target.map(|x0| {
            let t = scan as f64 * period;
            State::new(x0[0] + x0[1] * t, x0[1], x0[2] + x0[3] * t, x0[3])
        })
    }

    fn data(&self, seed: u64, scan: u64) -> Vec<ReceiverScan> {
        self.drawn(seed, scan).into_iter().map(|(d, _)| d).collect()
    }

    /// Which receivers heard the target at `scan` (the truth behind [`Self::data`]).
    fn detected(&self, seed: u64, scan: u64) -> Vec<bool> {
        self.drawn(seed, scan)
            .into_iter()
            .map(|(_, hit)| hit)
            .collect()
    }

    fn drawn(&self, seed: u64, scan: u64) -> Vec<(ReceiverScan, bool)> {
        let period = target_model().scan_period_s;
        let truth = self.truth_at(scan);
        self.receivers
            .iter()
            .enumerate()
            .map(|(i, track)| {
                let receiver = track.at(scan, period);
                let receiver_id = i as u32;
                let mut rng = stream(
                    seed,
                    scan,
                    Purpose::Contacts {
                        receiver: receiver_id,
                    },
                );
                let mut target_rng = stream(
                    seed,
                    scan,
                    Purpose::TargetContact {
                        receiver: receiver_id,
                    },
                );
                let pd = self.detection.probability;
                let drawn = receiver.draw_contacts(
                    self.source,
                    truth.as_ref().map(|x| (x, pd)),
                    &self.sensor,
                    0.0,
                    &mut target_rng,
                    &mut rng,
                );
                (
                    ReceiverScan {
                        receiver,
                        source: self.source,
                        contacts: drawn.contacts,
                    },
                    drawn.target_index.is_some(),
                )
            })
            .collect()
    }

    fn run(&self, seed: u64, scans: u64) -> Outcome {
        self.run_with(target_model(), seed, scans)
    }

    fn run_with(&self, model: TargetModel, seed: u64, scans: u64) -> Outcome {
        let mut filter = BernoulliFilter::new(model, self.sensor, config(), area(), seed).unwrap();
        let mut estimates = Vec::new();
        let mut truth = Vec::new();
        for scan in 1..=scans {
            let data = self.data(seed, scan);
            estimates.push(filter.step(scan, &data, &self.detection));
            truth.push(self.truth_at(scan));
        }
        Outcome {
            estimates,
            truth,
            filter,
        }
    }
}

/// Two line arrays whose lines of sight to the target cross at about a right angle, each
/// seeing it near broadside from about 3 km, with the source between them.
fn crossing_pair(target: Option<State>, pd: f64, clutter: f64) -> Scenario {
    Scenario {
        sensor: sensor(clutter),
        source: Vec2::new(6500.0, 6500.0),
        receivers: vec![
            Track::fixed(7500.0, 4000.0, FRAC_PI_2),
            Track::fixed(4500.0, 7500.0, 0.0),
        ],
        target,
        detection: ConstantDetection::new(pd).unwrap(),
    }
}

fn walking_target() -> State {
    // From (5 km, 3 km), north-west at 1.25 m/s.
    State::new(5000.0, -0.5, 3000.0, 1.15)
}

/// Posterior mass of the particles within `radius` of `point`.
fn mass_near(filter: &BernoulliFilter, point: Vec2, radius: f64) -> f64 {
    filter
        .particles()
        .iter()
        .zip(filter.weights())
        .filter(|(x, _)| (position(x) - point).norm() < radius)
        .map(|(_, w)| w)
        .sum()
}

#[test]
fn without_a_target_presence_falls_below_005_within_20_scans_and_stays_low() {
    // With no target, I is a likelihood ratio with expectation 1 under the data, so a
    // correct filter has rare upward excursions: measured 12 scans in 1,000 above 0.05
    // (10 seeds x 100 scans, this geometry). Allow at most 5% per run. A rare excursion
    // can pass 0.5, when clutter lines up with births from the last scan's clutter: 2 of
    // 12 runs did (data seeds 3 and 7, filter seeds 3 to 5003 and 7 to 5007), both before
    // and after the batched normal draws of the prediction and the births, each time for
    // other filter seeds (it is the births' Monte Carlo luck, not the data). Allow 3 of 12.
    let scenario = crossing_pair(None, 0.9, 10.0);
    let mut declared = Vec::new();
    for seed in 1..=12 {
        let out = scenario.run(seed, 60);
        let first_low = out
            .estimates
            .iter()
            .position(|e| e.presence < 0.05)
            .map(|i| i + 1);
        assert!(
            matches!(first_low, Some(k) if k <= 20),
            "seed {seed}: first scan below 0.05: {first_low:?}"
        );
        let after = &out.estimates[first_low.unwrap()..];
        let excursions = after.iter().filter(|e| e.presence >= 0.05).count();
        assert!(
            excursions * 20 <= after.len(),
            "seed {seed}: {excursions} scans of {} at or above 0.05",
            after.len()
        );
        let worst = after.iter().map(|e| e.presence).fold(0.0, f64::max);
        if worst >= 0.5 {
            declared.push((seed, worst));
        }
    }
    assert!(declared.len() <= 3, "false declarations: {declared:?}");
}

#[test]
fn with_a_target_presence_exceeds_095_within_10_scans_and_the_estimate_converges() {
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    for seed in [1, 2, 3] {
        let out = scenario.run(seed, 40);
        let first_high = out
            .estimates
            .iter()
            .position(|e| e.presence > 0.95)
            .map(|i| i + 1);
        assert!(
            matches!(first_high, Some(k) if k <= 10),
            "seed {seed}: first scan above 0.95: {first_high:?}"
        );

        // Bound: with the lines of sight crossing at about 90 degrees, each axis is fixed by
        // one receiver's bistatic range. A range error sigma_b moves the position by
        // sigma_b / |grad b| along the ellipse normal, |grad b| = 2 cos(beta / 2) >= 1.4 here,
        // so a single scan's fix has at most 15 m per axis, 21 m radial RMS. Every scan after
        // convergence where both receivers heard the target must be within 3.5 times that
        // (75 m); the mean over all scans, within 25 m. A scan where one misses (P_D = 0.9
        // each) holds that axis only by the prediction and the other's bearing.
        let mut errors = Vec::new();
        for (e, truth) in out.estimates[15..].iter().zip(&out.truth[15..]) {
            let error = (e.mean_position() - position(truth.as_ref().unwrap())).norm();
            let heard = scenario.detected(seed, e.scan);
            if heard.iter().all(|&h| h) {
                assert!(
                    error < 75.0,
                    "seed {seed} scan {}: error {error:.1} m",
                    e.scan
                );
            }
            // Presence stays high whenever anybody heard the target; a scan where both
            // missed (1 in 100) may halve it, and the next detection restores it.
            if heard.iter().any(|&h| h) {
                assert!(
                    e.presence > 0.95,
                    "seed {seed} scan {}: presence {} with a detection",
                    e.scan,
                    e.presence
                );
            }
            errors.push(error);
        }
        let mean_error = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(
            mean_error < 25.0,
            "seed {seed}: mean error {mean_error:.1} m"
        );
    }
}

/// A filter of `n` motionless particles at `at` with no births, for tests of the prediction.
fn still_cloud(model: TargetModel, at: Vec2, n: usize, births: usize) -> BernoulliFilter {
    let config = FilterConfig {
        particles: n,
        births,
        uniform_birth_fraction: 0.0,
        birth_velocity_std_mps: 0.0,
        ..config()
    };
    let particles = vec![state(at, Vec2::zeros()); n];
    BernoulliFilter::from_particles(model, sensor(10.0), config, area(), 1, particles).unwrap()
}

#[test]
fn with_zero_detection_probability_only_the_markov_chain_moves_presence() {
    // Not SPEC's p_b + p_s = 1 with q_0 = 0.5: that q_0 is the chain's fixed point, and a
    // swapped p_b and p_s or a missing prediction would pass unseen. The motion is slow and
    // the cloud central, so no particle leaves the area and the chain is the plain one.
    let model = TargetModel {
        birth_probability: 0.05,
        survival_probability: 0.9,
        initial_presence: 0.2,
        process_noise: 1e-9,
        ..target_model()
    };
    let with_target = crossing_pair(Some(walking_target()), 0.0, 10.0);
    let without_target = crossing_pair(None, 0.0, 10.0);
    let mut a = still_cloud(model, Vec2::new(5000.0, 5000.0), 2000, 0);
    let mut b = a.clone();
    let mut q = model.initial_presence;
    for scan in 1..=300 {
        let ea = a.step(scan, &with_target.data(5, scan), &with_target.detection);
        let eb = b.step(
            scan,
            &without_target.data(6, scan),
            &without_target.detection,
        );
        q = model.predict_presence(q);
        if scan == 1 {
            assert!((ea.presence - (0.05 * 0.8 + 0.9 * 0.2)).abs() < 1e-15);
        }
        assert!(
            (ea.presence - q).abs() < 1e-12,
            "scan {scan}: {} vs chain {q}",
            ea.presence
        );
        assert_eq!(ea.presence.to_bits(), eb.presence.to_bits(), "scan {scan}");
        assert_eq!(ea.log_likelihood_ratio, 0.0);
        assert_eq!(ea.mass_outside_area, 0.0);
    }
    assert!(
        (q - model.stationary_presence()).abs() < 1e-3,
        "presence {q} vs {}",
        model.stationary_presence()
    );
}

/// The area is the target's support: a density that sails out of it does not survive, so
/// presence falls to what births alone give, p_b (1 - q), and the density starts again from
/// the prior inside the area.
#[test]
fn a_density_that_leaves_the_area_does_not_survive() {
    let model = TargetModel {
        birth_probability: 0.05,
        survival_probability: 0.9,
        initial_presence: 0.2,
        ..target_model()
    };
    let config = FilterConfig {
        particles: 500,
        births: 0,
        ..config()
    };
    // At the west edge, heading west at 5 m/s: 300 m out after one 60 s scan.
    let particles = vec![State::new(10.0, -5.0, 5000.0, 0.0); 500];
    let mut filter =
        BernoulliFilter::from_particles(model, sensor(10.0), config, area(), 3, particles).unwrap();
    let predicted = filter.predict(1);
    assert_eq!(predicted, 0.05 * 0.8);
    assert_eq!(filter.particles().len(), 500, "refilled from the prior");
    assert!(filter
        .particles()
        .iter()
        .all(|x| area().contains(position(x))));
    // Half of them leaving takes half of the survivors' mass with it.
    let mut half: Vec<State> = vec![State::new(10.0, -5.0, 5000.0, 0.0); 250];
    half.extend(vec![State::new(5000.0, 0.0, 5000.0, 0.0); 250]);
    let mut filter =
        BernoulliFilter::from_particles(model, sensor(10.0), config, area(), 3, half).unwrap();
    let predicted = filter.predict(1);
    assert!((predicted - (0.05 * 0.8 + 0.9 * 0.2 * 0.5)).abs() < 1e-15);
    assert_eq!(filter.particles().len(), 250);
    // Particles outside the area cannot be a starting point.
    let outside = vec![State::new(-1.0, 0.0, 5000.0, 0.0)];
    let err = BernoulliFilter::from_particles(model, sensor(10.0), config, area(), 3, outside)
        .unwrap_err();
    assert!(err.to_string().contains("filter.particles[0]"), "{err}");
}

/// The births of the scan after `contact` was heard by a monostatic receiver at
/// `receiver` heading east, and the predicted presence. The survivors are a motionless
/// cloud in the middle of the area, so the particles past the first 1000 are the births.
fn births_after(receiver: Vec2, contact: Contact) -> (Vec<State>, Vec<f64>, f64) {
    let model = target_model();
    let mut filter = still_cloud(model, Vec2::new(5000.0, 5000.0), 1000, 1000);
    let data = vec![ReceiverScan {
        receiver: Receiver {
            position: receiver,
            heading_rad: 0.0,
            kind: ArrayKind::RangeBearing,
        },
        source: receiver,
        contacts: vec![contact],
    }];
    // As if the previous scan had heard it.
    filter.previous = data;
    let q = filter.presence();
    let predicted = filter.predict(1);
    assert!(
        (predicted - model.predict_presence(q)).abs() < 1e-15,
        "no survivor left the area"
    );
    let births = filter.particles()[1000..].to_vec();
    let weights = filter.weights()[1000..].to_vec();
    (births, weights, q)
}

#[test]
fn a_contact_whose_ellipse_misses_the_area_gives_no_birth_near_it() {
    // A 20 km monostatic range from the middle: the circle of radius 10 km lies wholly
    // outside the 10 km square. With no uniform part, no draw of the birth density lands
    // inside: a target can still appear, so the births fall back to uniform over the area,
    // none of them near that contact's circle.
    let (births, weights, q) = births_after(
        Vec2::new(5000.0, 5000.0),
        Contact {
            range_m: 20_000.0,
            bearing_rad: 0.7,
        },
    );
    assert_eq!(births.len(), 1000);
    assert!(births.iter().all(|x| area().contains(position(x))));
    // Uniform over the 10 km square: a mean near its middle and a spread of about
    // 10 km / sqrt(12) = 2.9 km per axis.
    let n = births.len() as f64;
    let mean = births.iter().map(position).sum::<Vec2>() / n;
    let sd_x = (births.iter().map(|x| (x[0] - mean.x).powi(2)).sum::<f64>() / n).sqrt();
    assert!(
        (mean - Vec2::new(5000.0, 5000.0)).norm() < 300.0,
        "{mean:?}"
    );
    assert!((sd_x - 2887.0).abs() < 200.0, "{sd_x}");
    let model = target_model();
    let birth_mass = model.birth_probability * (1.0 - q);
    let expected = birth_mass / (birth_mass + model.survival_probability * q);
    assert!((weights.iter().sum::<f64>() - expected).abs() < 1e-12);
}

#[test]
fn a_contact_on_the_edge_gives_births_only_inside_with_the_birth_mass() {
    // 1 km due east of a receiver 1 km from the east edge: the point is on the edge, and
    // the range and bearing noise put about half of the draws outside.
    let (births, weights, q) = births_after(
        Vec2::new(9000.0, 5000.0),
        Contact {
            range_m: 2000.0,
            bearing_rad: 0.0,
        },
    );
    assert!(
        (300..700).contains(&births.len()),
        "{} of 1000 draws kept",
        births.len()
    );
    assert!(births.iter().all(|x| area().contains(position(x))));
    assert!(births.iter().all(|x| x[0] > 9900.0), "born at the contact");
    // The kept births carry the whole birth mass p_b (1 - q), renormalised over what
    // stayed inside.
    let model = target_model();
    let birth_mass = model.birth_probability * (1.0 - q);
    let expected = birth_mass / (birth_mass + model.survival_probability * q);
    let total: f64 = weights.iter().sum();
    assert!((total - expected).abs() < 1e-12, "{total} vs {expected}");
    assert!(weights.iter().all(|&w| w == weights[0]));
}

/// One line array on an eastbound leg, with the source on its track line: the ghost is the
/// mirror image of the target across that line.
fn straight_leg(extra_receiver: bool) -> Scenario {
    let mut receivers = vec![Track {
        start: Vec2::new(2000.0, 5000.0),
        velocity: Vec2::new(2.0, 0.0),
        heading: 0.0,
    }];
    if extra_receiver {
        receivers.push(Track::fixed(6000.0, 4000.0, FRAC_PI_2));
    }
    Scenario {
        sensor: sensor(10.0),
        source: Vec2::new(1000.0, 5000.0),
        receivers,
        target: Some(State::new(4000.0, 0.6, 7000.0, 0.8)),
        detection: ConstantDetection::new(0.9).unwrap(),
    }
}

/// Runs the straight-leg scenario and returns the posterior mass near the target and near
/// its ghost (the mirror image across the track line) after `scans`.
fn mode_masses(scenario: &Scenario, seed: u64, scans: u64, births: usize) -> (f64, f64) {
    let mut cfg = config();
    cfg.births = births;
    let mut filter =
        BernoulliFilter::new(target_model(), scenario.sensor, cfg, area(), seed).unwrap();
    for scan in 1..=scans {
        filter.step(scan, &scenario.data(seed, scan), &scenario.detection);
    }
    let truth = position(&scenario.truth_at(scans).unwrap());
    let ghost = Vec2::new(truth.x, 2.0 * 5000.0 - truth.y);
    (
        mass_near(&filter, truth, 400.0),
        mass_near(&filter, ghost, 400.0),
    )
}

#[test]
fn the_update_cannot_tell_a_line_array_ghost_from_the_target() {
    let scenario = straight_leg(false);
    let mirror = |x: &State| State::new(x[0], x[1], 2.0 * 5000.0 - x[2], -x[3]);
    let mut filter =
        BernoulliFilter::new(target_model(), scenario.sensor, config(), area(), 3).unwrap();
    let mut informative = 0;
    for scan in 1..=12 {
        let data = scenario.data(3, scan);
        let terms = contact_terms(&data, &scenario.sensor, 6.0, 0.0);
        for x in filter.particles() {
            let a = likelihood_ratio(x, &data, &terms, &scenario.detection).ln();
            let b = likelihood_ratio(&mirror(x), &data, &terms, &scenario.detection).ln();
            assert!(
                (a - b).abs() < 1e-9 * (1.0 + a.abs()),
                "{x:?}: {a} vs mirror {b}"
            );
            informative += usize::from(a > 0.0);
        }
        filter.step(scan, &data, &scenario.detection);
    }
    assert!(
        informative > 50,
        "only {informative} particles near a contact"
    );
}

#[test]
fn one_line_array_on_a_straight_leg_keeps_target_and_ghost() {
    // The exact posterior is mirror-symmetric, so the ghost holds half the mass. A particle
    // filter's split between two separated modes drifts from run to run (each mode's cloud
    // starts from the few births near one contact, and a cloud with a worse velocity sample
    // keeps losing), so the claim is tested over seeds: the mass sits on the two modes in
    // every run, and the ghost keeps a real share in most. 5,000 births give each mode
    // hundreds of starting particles.
    let scenario = straight_leg(false);
    let seeds = 1..=12u64;
    let mut both_kept = 0;
    for seed in seeds.clone() {
        let (target, ghost) = mode_masses(&scenario, seed, 20, 5_000);
        assert!(
            target + ghost > 0.9,
            "seed {seed}: target {target:.3} + ghost {ghost:.3}"
        );
        both_kept += usize::from(target > 0.1 && ghost > 0.1);
    }
    assert!(
        both_kept * 2 >= seeds.count(),
        "both modes kept in only {both_kept} of 12 runs"
    );
}

#[test]
fn a_second_heading_collapses_the_ghost() {
    let scenario = straight_leg(true);
    for seed in 1..=4 {
        let (target, ghost) = mode_masses(&scenario, seed, 20, 5_000);
        assert!(
            target > 0.9 && ghost < 0.02,
            "seed {seed}: target {target:.3}, ghost {ghost:.3}"
        );
    }
}

#[test]
fn same_seed_same_bits_different_seed_different_posterior() {
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let a = scenario.run(11, 8);
    let b = scenario.run(11, 8);
    let c = scenario.run(12, 8);
    for (x, y) in a.estimates.iter().zip(&b.estimates) {
        assert_eq!(x.presence.to_bits(), y.presence.to_bits());
    }
    assert_eq!(a.filter.particles(), b.filter.particles());
    assert_eq!(a.filter.weights(), b.filter.weights());
    assert_ne!(a.filter.particles(), c.filter.particles());
    assert!(a
        .estimates
        .iter()
        .zip(&c.estimates)
        .any(|(x, y)| x.presence != y.presence));
}

#[test]
fn same_data_different_filter_seed_gives_the_same_presence_trend() {
    // Replicas differ only by their filter seed here; the data are the same. Presence must
    // agree closely: the Monte Carlo error of I with 11,000 particles is small, except for
    // a replica whose cloud has drifted from the target for a scan or two (measured: one of
    // six filter seeds, 100 to 600, at scans 13 and 14, 0.88 against 1.00). So at every
    // scan at least four of five replicas are within 0.02 of the median, and all of them
    // within 0.2.
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let data: Vec<_> = (1..=20).map(|k| scenario.data(3, k)).collect();
    let run = |seed| {
        let mut f =
            BernoulliFilter::new(target_model(), scenario.sensor, config(), area(), seed).unwrap();
        data.iter()
            .enumerate()
            .map(|(k, d)| f.step(k as u64 + 1, d, &scenario.detection).presence)
            .collect::<Vec<_>>()
    };
    let runs: Vec<Vec<f64>> = [100, 200, 300, 400, 500].into_iter().map(run).collect();
    for k in 10..20 {
        let mut at: Vec<f64> = runs.iter().map(|r| r[k]).collect();
        at.sort_by(f64::total_cmp);
        let median = at[2];
        let close = at.iter().filter(|p| (*p - median).abs() < 0.02).count();
        assert!(close >= 4, "scan {}: {at:?}", k + 1);
        assert!(
            at.iter().all(|p| (p - median).abs() < 0.2),
            "scan {}: {at:?}",
            k + 1
        );
    }
}

#[test]
fn resampling_keeps_n_particles_and_the_weighted_mean() {
    let mut filter =
        BernoulliFilter::new(target_model(), sensor(10.0), config(), area(), 9).unwrap();
    let q_pred = filter.predict(1);
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let estimate = filter.update(1, q_pred, &scenario.data(9, 1), &scenario.detection);
    // The survivors that stayed inside the area, and the births.
    let predicted = filter.particles().len();
    assert!((10_000..=11_000).contains(&predicted), "{predicted}");
    filter.resample(1);
    assert_eq!(filter.particles().len(), 10_000);
    assert!(filter.weights().iter().all(|&w| w == 1e-4));
    let (mean, _) = weighted_moments(filter.particles(), filter.weights());
    let spread = estimate.covariance[(0, 0)].sqrt();
    assert!((mean[0] - estimate.mean[0]).abs() < 0.05 * spread.max(1.0));
}

#[test]
fn the_chunked_systematic_resampler_copies_each_particle_floor_or_ceil_of_n_w_times() {
    // 5,000 particles over five chunks (the last one partial), with uneven weights: runs of
    // zeros (one covering a whole chunk), one particle of a fifth of the mass, and the rest
    // from a stream. Systematic resampling copies particle i floor(N w_i) or ceil(N w_i)
    // times; splitting its draws by chunk must not change that, for any thread count.
    let n_in = 5_000;
    let mut rng = stream(4, 0, Purpose::Statistics);
    let mut weights: Vec<f64> = (0..n_in)
        .map(|i| match i {
            1_024..=2_047 | 3_000..=3_010 => 0.0,
            2_500 => 0.0,
            _ => rng.random::<f64>(),
        })
        .collect();
    let rest: f64 = weights.iter().sum();
    for w in &mut weights {
        *w *= 0.8 / rest;
    }
    weights[2_500] = 0.2;
    let particles: Vec<State> = (0..n_in)
        .map(|i| state(Vec2::new(1.0 + i as f64, 1.0), Vec2::zeros()))
        .collect();
    for threads in [1, 2, 3] {
        let n = 3_000;
        let cfg = FilterConfig {
            particles: n,
            threads,
            ..config()
        };
        let filter = BernoulliFilter::from_particles(
            target_model(),
            sensor(10.0),
            cfg,
            area(),
            1,
            particles.clone(),
        )
        .unwrap();
        let mut filter = filter
            .restored(FilterState {
                weights: weights.clone(),
                ..filter.state()
            })
            .unwrap();
        filter.resample(7);
        assert_eq!(filter.particles().len(), n);
        let mut copies = vec![0usize; n_in];
        for x in filter.particles() {
            copies[x[0] as usize - 1] += 1;
        }
        for (i, (&count, &w)) in copies.iter().zip(&weights).enumerate() {
            let expected = n as f64 * w;
            assert!(
                (count as f64 - expected).abs() < 1.0 + 1e-9,
                "{threads} threads: particle {i} copied {count} times for N w = {expected}"
            );
        }
        assert!(copies[1_024..2_048].iter().all(|&c| c == 0));
    }
}

#[test]
fn the_resampler_after_an_update_chooses_as_with_sums_of_its_own() {
    // The update leaves its chunks' weight sums for the resampler; a filter that lost them
    // (as after any other change of the weights) sums again, and must choose the same.
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let mut filter =
        BernoulliFilter::new(target_model(), scenario.sensor, config(), area(), 9).unwrap();
    let mut reused = 0;
    for scan in 1..=6 {
        let data = scenario.data(9, scan);
        let predicted = filter.predict(scan);
        filter.update(scan, predicted, &data, &scenario.detection);
        assert!(filter.chunk_weights.is_some());
        let mut summing = filter.clone();
        summing.chunk_weights = None;
        filter.resample(scan);
        summing.resample(scan);
        assert!(filter.chunk_weights.is_none());
        assert_eq!(filter.particles(), summing.particles(), "scan {scan}");
        assert_eq!(filter.weights(), summing.weights());
        reused += 1;
        filter.previous = data;
    }
    assert_eq!(reused, 6);
}

#[test]
fn the_resampler_without_the_merge_chooses_as_the_sequential_merge() {
    // Chunks of uneven weights (zeros, runs of zeros, one heavy particle, equal weights
    // whose sums land exactly on the draws), with the draw ranges and prefixes a chunk of
    // the real resampler sees, and ranges that start before or end past the chunk's weight.
    let mut rng = stream(5, 0, Purpose::Statistics);
    let xs = numbered_chunk();
    let mut cases = 0;
    for trial in 0..400 {
        let len = [1, 2, 3, 4, 5, 17, 512, CHUNK][trial % 8];
        let n = [1, 7, 1_000, 3_000, 10_000][(trial / 8) % 5];
        let ws: Vec<f64> = (0..len)
            .map(|i| match trial % 4 {
                0 => rng.random::<f64>(),
                1 if i % 3 == 0 => 0.0,
                1 => rng.random::<f64>() * 1e-3,
                2 => 1.0 / n as f64,
                _ if i == len / 2 => 0.3,
                _ => rng.random::<f64>() * 1e-5,
            })
            .collect();
        let total: f64 = ws.iter().sum();
        let prefix = if trial % 5 == 0 {
            0.0
        } else {
            rng.random::<f64>() * 0.5
        };
        let offset = if trial % 7 == 0 {
            0.0
        } else {
            rng.random::<f64>()
        };
        let draws = SystematicDraws {
            offset,
            step: 1.0 / n as f64,
            n,
        };
        // The chunk's own range as the resampler computes it, and others around it.
        let first = ((prefix * n as f64 - offset).ceil().clamp(0.0, n as f64)) as usize;
        let end = (((prefix + total) * n as f64 - offset)
            .ceil()
            .clamp(0.0, n as f64)) as usize;
        for (from, to) in [
            (first, end.max(first)),
            (first.saturating_sub(2), end + 2),
            (first, first),
            (first, end.max(first) + 5),
        ] {
            let mut fast = vec![State::zeros(); to - from];
            let mut merged = fast.clone();
            draws.place(prefix, from, &xs[..len], &ws, &mut fast);
            draws.place_by_merge(prefix, from, &xs[..len], &ws, &mut merged);
            assert_eq!(fast, merged, "trial {trial}, draws {from}..{to}");
            // The marks of the build chosen at run time (AVX2 here) against the baseline's.
            assert!(
                marks_as_the_scalar_path(&draws, prefix, from, to - from, &ws),
                "trial {trial}, draws {from}..{to}"
            );
            cases += 1;
        }
        // The counts by the guess against the search, at and around the draws.
        let m = end.max(first) - first;
        for k in [first, end, first + m / 2] {
            for c in [draws.threshold(k), prefix + total, prefix] {
                for c in [c, c.next_down(), c.next_up()] {
                    assert_eq!(
                        draws.at_or_below(c, first, m),
                        draws.at_or_below_by_search(c, first, m),
                        "trial {trial}, c = {c}"
                    );
                }
            }
        }
    }
    assert_eq!(cases, 1_600);
}

/// A chunk of particles that tell which one a draw took: particle i sits at x = i.
fn numbered_chunk() -> Vec<State> {
    (0..CHUNK)
        .map(|i| state(Vec2::new(i as f64, 0.0), Vec2::zeros()))
        .collect()
}

/// The marks of the build chosen at run time against the scalar path's, or the same panic.
fn marks_as_the_scalar_path(
    draws: &SystematicDraws,
    prefix: f64,
    first: usize,
    m: usize,
    ws: &[f64],
) -> bool {
    use std::panic::{catch_unwind, AssertUnwindSafe};
    let chosen = catch_unwind(AssertUnwindSafe(|| {
        let mut marks = vec![0u32; m + 1];
        draws.mark(prefix, first, ws, &mut marks);
        marks
    }));
    let baseline = catch_unwind(AssertUnwindSafe(|| {
        let mut marks = vec![0u32; m + 1];
        draws.mark_from(0, prefix, 0, first, ws, &mut marks);
        marks
    }));
    match (&chosen, &baseline) {
        (Ok(a), Ok(b)) => assert_eq!(
            a, b,
            "n {} offset {:e} prefix {prefix:e} draws {first}+{m} ws {ws:?}",
            draws.n, draws.offset
        ),
        (Err(_), Err(_)) => {}
        _ => panic!(
            "one path panicked: chosen ok {} baseline ok {}; n {} offset {:e} prefix {prefix:e} \
             draws {first}+{m} ws {ws:?}",
            chosen.is_ok(),
            baseline.is_ok(),
            draws.n,
            draws.offset
        ),
    }
    baseline.is_ok()
}

#[test]
fn the_resampler_marks_as_the_scalar_path_on_sums_at_the_draws_and_odd_weights() {
    // Sums exactly at, just below and just above the draws (where the guess's rounding
    // decides), zeros, denormals, NaN, infinities, negative weights, prefixes and offsets at
    // 0 and near 1, chunk lengths 1..=9 and 1024, and ranges past the chunk's weight.
    let mut rng = stream(11, 0, Purpose::Statistics);
    let xs = numbered_chunk();
    let (mut agreed, mut merged) = (0, 0);
    let near_one = 1.0f64.next_down();
    for &n in &[1usize, 2, 3, 7, 10, 1_000, 3_000, 10_007, 1_000_000] {
        for &offset in &[0.0, 0.5, near_one, 1e-300] {
            let draws = SystematicDraws {
                offset,
                step: 1.0 / n as f64,
                n,
            };
            for len in (1..=9).chain([16, 1_024]) {
                for family in 0..10 {
                    // Targets for the cumulative sums: draws' thresholds and their neighbours.
                    let start = rng.random_range(0..n);
                    let mut ws = Vec::with_capacity(len);
                    let mut s = 0.0f64;
                    for i in 0..len {
                        let k = (start + i * rng.random_range(0..3usize)).min(n - 1);
                        let t = draws.threshold(k);
                        let target = match family {
                            0 => t,
                            1 => t.next_down(),
                            2 => t.next_up(),
                            3 => [t, t.next_down(), t.next_up()][rng.random_range(0..3usize)],
                            _ => 0.0,
                        };
                        let w = match family {
                            0..=3 => (target - s).max(0.0),
                            4 => 0.0,
                            5 => f64::from_bits(rng.random_range(1..1u64 << 52)), // denormal
                            6 => draws.step,
                            7 => [0.0, draws.step, 5e-324, 0.5 * draws.step][i % 4],
                            8 => rng.random::<f64>() * 2.0 * draws.step,
                            _ => rng.random::<f64>(),
                        };
                        s += w;
                        ws.push(w);
                    }
                    let total: f64 = ws.iter().sum();
                    for prefix in [0.0, near_one, rng.random::<f64>(), draws.threshold(start)] {
                        let first =
                            ((prefix * n as f64 - offset).ceil().clamp(0.0, n as f64)) as usize;
                        let end = (((prefix + total) * n as f64 - offset)
                            .ceil()
                            .clamp(0.0, n as f64)) as usize;
                        let end = end.max(first);
                        for (from, to) in [
                            (first, end),
                            (first.saturating_sub(3), end + 3),
                            (0, n.min(4_096)),
                            (first, first),
                        ] {
                            let to = to.max(from);
                            if marks_as_the_scalar_path(&draws, prefix, from, to - from, &ws) {
                                agreed += 1;
                            }
                            let mut fast = vec![State::zeros(); to - from];
                            let mut merge = fast.clone();
                            draws.place(prefix, from, &xs[..len], &ws, &mut fast);
                            draws.place_by_merge(prefix, from, &xs[..len], &ws, &mut merge);
                            assert_eq!(fast, merge, "n {n} offset {offset:e} prefix {prefix:e} draws {from}..{to} ws {ws:?}");
                            merged += 1;
                        }
                    }
                }
            }
        }
    }
    // Odd weights: NaN, infinities, negatives, in every lane, prefixes NaN and infinite.
    let odd = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        -1e-3,
        -0.0,
        f64::MAX,
        1e308,
    ];
    for &n in &[1usize, 5, 1_000] {
        let draws = SystematicDraws {
            offset: 0.25,
            step: 1.0 / n as f64,
            n,
        };
        for len in 1..=9 {
            for &bad in &odd {
                for at in 0..len {
                    let mut ws = vec![0.5 / len as f64; len];
                    ws[at] = bad;
                    for prefix in [0.0, 0.3, f64::NAN, f64::INFINITY, -0.5] {
                        for (from, m) in [(0, n), (0, 0), (n / 2, n - n / 2), (1, n - 1)] {
                            if marks_as_the_scalar_path(&draws, prefix, from, m, &ws) {
                                agreed += 1;
                            }
                        }
                    }
                }
            }
        }
    }
    // The lanes' 32-bit bound: first + m at i32::MAX (the lanes) and just past it (scalar).
    let big = i32::MAX as usize;
    for &n in &[big + 1, big + 10, 1usize << 40] {
        for &offset in &[0.0, 0.5] {
            let draws = SystematicDraws {
                offset,
                step: 1.0 / n as f64,
                n,
            };
            for (first, m) in [
                (big - 8, 8),
                (big - 7, 8),
                (big - 9, 8),
                (big - 1, 1),
                (big, 1),
                (big - 1_000, 1_000),
            ] {
                let prefix = draws.threshold(first).next_down();
                for len in 1..=9 {
                    for scale in [0.5, 1.0, 2.0] {
                        let ws = vec![scale * draws.step; len];
                        if marks_as_the_scalar_path(&draws, prefix, first, m, &ws) {
                            agreed += 1;
                        }
                        if marks_as_the_scalar_path(&draws, draws.threshold(first), first, m, &ws) {
                            agreed += 1;
                        }
                    }
                }
            }
        }
    }
    assert!(agreed > 10_000 && merged > 10_000, "{agreed} {merged}");
}

#[test]
fn the_scatter_by_rows_gives_the_bits_of_the_upper_triangle_both_builds() {
    // The covariance pass's reference: the ten distinct entries, each summed in order.
    let mut rng = stream(6, 0, Purpose::Statistics);
    let xs: Vec<State> = (0..CHUNK - 3)
        .map(|_| {
            State::new(
                5_000.0 + 300.0 * rng.random::<f64>(),
                rng.random::<f64>() - 0.5,
                -2_000.0 + 50.0 * rng.random::<f64>(),
                0.1 * rng.random::<f64>(),
            )
        })
        .collect();
    let ws: Vec<f64> = xs
        .iter()
        .map(|_| rng.random::<f64>() / CHUNK as f64)
        .collect();
    let mean = State::new(5_150.0, 0.01, -1_975.0, 0.05);
    let mut upper = [0.0; 10];
    for (x, &w) in xs.iter().zip(&ws) {
        let d = x - mean;
        let mut k = 0;
        for i in 0..4 {
            let wd = w * d[i];
            for j in i..4 {
                upper[k] += wd * d[j];
                k += 1;
            }
        }
    }
    let baseline = chunk_scatter_rows(&xs, &ws, &mean);
    let dispatched = chunk_scatter(&xs, &ws, &mean);
    let in_rows: Vec<f64> = (0..4)
        .flat_map(|i| (i..4).map(move |j| (i, j)))
        .map(|(i, j)| baseline[i][j])
        .collect();
    assert_eq!(
        in_rows.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        upper.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let bits = |rows: &[[f64; 4]; 4]| rows.map(|r| r.map(f64::to_bits));
    assert_eq!(bits(&dispatched), bits(&baseline));
}

#[test]
fn a_bad_config_names_its_field() {
    let mut cfg = config();
    cfg.uniform_birth_fraction = 2.0;
    let err = BernoulliFilter::new(target_model(), sensor(10.0), cfg, area(), 1).unwrap_err();
    assert_eq!(err.field, "filter.uniform_birth_fraction");
    let err = BernoulliFilter::new(target_model(), sensor(0.0), config(), area(), 1).unwrap_err();
    assert_eq!(err.field, "sensor.clutter.mean_count");
    assert_eq!(
        err.to_string(),
        "sensor.clutter.mean_count: must be a finite number > 0, got 0"
    );
}

#[test]
fn threads_1_2_and_3_give_the_same_posterior_bit_for_bit() {
    // 10,000 particles and 1,000 births: eleven chunks, the last one partial, shared
    // unevenly by 2 and 3 threads.
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let run = |threads| {
        let cfg = FilterConfig {
            threads,
            ..config()
        };
        let mut filter =
            BernoulliFilter::new(target_model(), scenario.sensor, cfg, area(), 21).unwrap();
        let estimates: Vec<ScanEstimate> = (1..=6)
            .map(|k| filter.step(k, &scenario.data(21, k), &scenario.detection))
            .collect();
        (estimates, filter)
    };
    let (one, f1) = run(1);
    assert!(
        one.last().unwrap().presence > 0.5,
        "the filter saw the target"
    );
    for threads in [2, 3] {
        let (many, f) = run(threads);
        for (a, b) in one.iter().zip(&many) {
            assert_eq!(
                a.presence.to_bits(),
                b.presence.to_bits(),
                "{threads} threads"
            );
            assert_eq!(a.mean, b.mean, "{threads} threads, scan {}", a.scan);
            assert_eq!(a.covariance, b.covariance);
            assert_eq!(
                a.log_likelihood_ratio.to_bits(),
                b.log_likelihood_ratio.to_bits()
            );
        }
        assert_eq!(f1.particles(), f.particles(), "{threads} threads");
        assert_eq!(f1.weights(), f.weights(), "{threads} threads");
    }
}

#[test]
fn threads_out_of_range_are_refused_naming_the_field() {
    for threads in [0, MAX_FILTER_THREADS + 1] {
        let cfg = FilterConfig {
            threads,
            ..config()
        };
        let err = BernoulliFilter::new(target_model(), sensor(10.0), cfg, area(), 1).unwrap_err();
        assert_eq!(err.field, "filter.threads");
    }
}

/// The chunked likelihood (columns, blocks, the AVX2 build where the CPU has it) against
/// the per-particle scalar reference, bit for bit: line arrays with clutter, one of them
/// bistatic, a monostatic range-bearing sensor, a receiver with no contact, a constant and
/// a range-dependent P_D (the batched P_D path), for a spread and a converged cloud.
#[test]
fn the_chunked_likelihood_gives_the_bits_of_the_scalar_reference() {
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let mut filter =
        BernoulliFilter::new(target_model(), scenario.sensor, config(), area(), 5).unwrap();
    let ranged = RangeDetection {
        max_probability: 0.95,
        half_range_m: 4000.0,
        slope: 3.0,
    };
    let mut compared = 0;
    for scan in 1..=8 {
        let mut data = scenario.data(5, scan);
        let monostatic = Receiver {
            position: Vec2::new(5200.0, 2500.0),
            heading_rad: 0.3,
            kind: ArrayKind::RangeBearing,
        };
        let truth = scenario.truth_at(scan).unwrap();
        data.push(ReceiverScan {
            receiver: monostatic,
            source: monostatic.position,
            contacts: vec![
                monostatic.observe(position(&truth), monostatic.position),
                Contact {
                    range_m: 3000.0,
                    bearing_rad: -2.0,
                },
            ],
        });
        data.push(ReceiverScan {
            receiver: Track::fixed(3000.0, 3000.0, 1.0).at(scan, 60.0),
            source: scenario.source,
            contacts: Vec::new(),
        });
        let terms = contact_terms(&data, &scenario.sensor, 6.0, 0.0);
        let xs = filter.particles().to_vec();
        for detection in [
            &scenario.detection as &dyn DetectionModel,
            &ranged as &dyn DetectionModel,
        ] {
            for chunk in xs.chunks(CHUNK) {
                let mut chunked = vec![
                    ScaledRatio {
                        product: f64::NAN,
                        log_scale: f64::NAN,
                    };
                    chunk.len()
                ];
                let ws = vec![1.0; chunk.len()];
                chunk_likelihood_ratios(chunk, &ws, &data, &terms, detection, &mut chunked);
                // The baseline build of the same passes, whatever the CPU.
                let mut baseline = chunked.clone();
                chunk_likelihood_ratios_columns(
                    chunk,
                    &ws,
                    &data,
                    &terms,
                    detection,
                    &mut baseline,
                );
                assert_eq!(baseline, chunked);
                for (x, r) in chunk.iter().zip(&chunked) {
                    let reference = likelihood_ratio(x, &data, &terms, detection);
                    assert_eq!(r.product.to_bits(), reference.product.to_bits(), "{x:?}");
                    assert_eq!(r.log_scale.to_bits(), reference.log_scale.to_bits());
                    compared += usize::from(reference.product != 1.0);
                }
            }
        }
        filter.step(scan, &data, &scenario.detection);
    }
    assert!(compared > 10_000, "only {compared} informative particles");
}

/// P_D that depends on the particle through the non-constant (source legs) path: 0, 1,
/// a subnormal and ordinary values, and in release builds (where debug builds would stop
/// on them instead) NaN and values outside [0, 1], which the likelihood sanitizes.
struct PatchyDetection;

impl DetectionModel for PatchyDetection {
    fn detection_probability(&self, target: &State, _: &Receiver, _: Vec2) -> f64 {
        let patches: &[f64] = if cfg!(debug_assertions) {
            &[0.0, 1.0, 0.7, 5e-324, 1.0 - 1e-6]
        } else {
            &[0.0, 1.0, 0.7, 5e-324, 1.0 - 1e-6, f64::NAN, 1.5, -0.25]
        };
        patches[((target[0].to_bits() >> 7) % patches.len() as u64) as usize]
    }
}

/// The chunked likelihood against the scalar reference, bit for bit (products and log
/// scales), on chunks of every awkward length (1, 15, 16, 17, ... so the last block is
/// partly padding) cut at shifting offsets from a cloud around the target, with particles
/// at the range gate's edge of a monostatic sensor, NaN and infinite positions; towed and
/// range-bearing arrays, monostatic and bistatic, a receiver with no contact; P_D constant
/// (0, 1, 1 - 1e-6, 0.9), range-dependent and patchy (0, NaN, out of range); and with a
/// clutter so thin that the ratios are huge (products past 1e200, many log-scale folds) or,
/// with P_D near 1 and no contact near, tiny (products below 1e-200, and exactly 0).
#[test]
fn the_chunked_likelihood_gives_the_reference_bits_on_ragged_chunks_and_extreme_products() {
    let truth = Vec2::new(5000.0, 5000.0);
    let source = Vec2::new(4000.0, 6000.0);
    let mut rng = stream(21, 0, Purpose::FilterInit);
    let mut xs: Vec<State> = (0..400)
        .map(|i| {
            let spread = [3.0, 30.0, 300.0, 3000.0][i % 4];
            let p = truth
                + Vec2::new(
                    spread * (rng.random::<f64>() - 0.5),
                    spread * (rng.random::<f64>() - 0.5),
                );
            State::new(p.x, 1.0, p.y, -1.0)
        })
        .collect();
    // A monostatic range-bearing sensor at `edge` with heading 0: a particle r m east of
    // it has b = 2 r exactly, so contacts at 2 r +- the gate (90 m) sit on its edge.
    let edge = Vec2::new(2000.0, 3000.0);
    for (i, r) in [500.0, 1000.0, 1500.0].into_iter().enumerate() {
        xs.insert(7 + 16 * i, State::new(edge.x + r, 0.0, edge.y, 0.0));
    }
    // NaN positions give a NaN P_D from the range model, which debug builds stop on.
    let nan = if cfg!(debug_assertions) {
        0.0
    } else {
        f64::NAN
    };
    for (i, (x, y)) in [
        (nan, 5000.0),
        (5000.0, nan),
        (nan, nan),
        (f64::INFINITY, 5000.0),
        (5000.0, f64::NEG_INFINITY),
        (f64::INFINITY, f64::INFINITY),
        (1e300, -1e300),
    ]
    .into_iter()
    .enumerate()
    {
        xs.insert(15 + 23 * i, State::new(x, 0.0, y, 0.0));
    }
    let edge_receiver = Receiver {
        position: edge,
        heading_rad: 0.0,
        kind: ArrayKind::RangeBearing,
    };
    let edge_contacts = [1000.0, 2000.0, 3000.0]
        .into_iter()
        .flat_map(|b| {
            [b - 90.0, b + 90.0, (b + 90.0f64).next_up(), b + 89.0].map(|range_m| Contact {
                range_m,
                bearing_rad: 0.0,
            })
        })
        .collect::<Vec<_>>();
    let mut data = vec![ReceiverScan {
        receiver: edge_receiver,
        source: edge,
        contacts: edge_contacts,
    }];
    // Many receivers that all hear the target, of both kinds, monostatic and bistatic.
    for k in 0..24 {
        let angle = k as f64 * 0.7;
        let kind = if k % 2 == 0 {
            ArrayKind::TowedLine
        } else {
            ArrayKind::RangeBearing
        };
        let receiver = Receiver {
            position: truth + 2500.0 * Vec2::new(angle.cos(), angle.sin()),
            heading_rad: angle * 1.3,
            kind,
        };
        let ping = if k % 3 == 0 {
            receiver.position
        } else {
            source
        };
        let mut contacts = vec![receiver.observe(truth, ping)];
        contacts.push(Contact {
            range_m: contacts[0].range_m + 40.0,
            bearing_rad: contacts[0].bearing_rad - 0.05,
        });
        data.push(ReceiverScan {
            receiver,
            source: ping,
            contacts,
        });
    }
    data.insert(
        5,
        ReceiverScan {
            receiver: Track::fixed(3000.0, 3000.0, 1.0).at(1, 60.0),
            source,
            contacts: Vec::new(),
        },
    );
    let constants = [0.0, 1.0, 1.0 - 1e-6, 0.9].map(|p| ConstantDetection { probability: p });
    let ranged = RangeDetection {
        max_probability: 0.95,
        half_range_m: 4000.0,
        slope: 3.0,
    };
    let mut detections: Vec<&dyn DetectionModel> = vec![&ranged, &PatchyDetection];
    detections.extend(constants.iter().map(|d| d as &dyn DetectionModel));
    let (mut compared, mut folded_up, mut folded_down) = (0, 0, 0);
    for clutter in [10.0, 1e-9] {
        let sensor = sensor(clutter);
        // Every receiver, and the no-contact receivers only (tiny products with P_D ~ 1).
        let quiet: Vec<ReceiverScan> = data
            .iter()
            .map(|d| ReceiverScan {
                contacts: Vec::new(),
                ..d.clone()
            })
            .collect();
        for data in [&data, &quiet] {
            let terms = contact_terms(data, &sensor, 6.0, 0.0);
            for &detection in &detections {
                for len in [1, 2, 15, 16, 17, 31, 32, 33, 47, 63, 64, 65, 100] {
                    for start in [0, 1, 5, 14, 16, 29, 40, 77] {
                        let chunk = &xs[start..start + len];
                        let nan = ScaledRatio {
                            product: f64::NAN,
                            log_scale: f64::NAN,
                        };
                        let mut chunked = vec![nan; len];
                        let ws: Vec<f64> = (0..len).map(|i| 1.0 / (i + start + 1) as f64).collect();
                        let sums = chunk_likelihood_ratios(
                            chunk,
                            &ws,
                            data,
                            &terms,
                            detection,
                            &mut chunked,
                        );
                        let mut baseline = vec![nan; len];
                        let baseline_sums = chunk_likelihood_ratios_columns(
                            chunk,
                            &ws,
                            data,
                            &terms,
                            detection,
                            &mut baseline,
                        );
                        // The update's sums, as a pass over the ratios in order takes them.
                        let (mut prior, mut posterior) = (0.0f64, 0.0f64);
                        for (w, r) in ws.iter().zip(&chunked) {
                            prior += w;
                            posterior += w * r.product;
                        }
                        let needs_logs = chunked.iter().any(|r| r.log_scale != 0.0);
                        for got in [&sums, &baseline_sums] {
                            assert_eq!(
                                (got.prior.to_bits(), got.posterior.to_bits(), got.needs_logs),
                                (prior.to_bits(), posterior.to_bits(), needs_logs),
                                "len {len}, start {start}"
                            );
                        }
                        for ((x, r), b) in chunk.iter().zip(&chunked).zip(&baseline) {
                            let reference = likelihood_ratio(x, data, &terms, detection);
                            for got in [r, b] {
                                assert_eq!(
                                    (got.product.to_bits(), got.log_scale.to_bits()),
                                    (reference.product.to_bits(), reference.log_scale.to_bits()),
                                    "clutter {clutter}, len {len}, start {start}, {x:?}: \
                                     {got:?} against {reference:?}"
                                );
                            }
                            compared += 1;
                            folded_up += usize::from(reference.log_scale > 0.0);
                            folded_down += usize::from(reference.log_scale < 0.0);
                        }
                    }
                }
            }
        }
    }
    assert!(compared > 50_000, "{compared}");
    assert!(
        folded_up > 1_000 && folded_down > 1_000,
        "{folded_up} {folded_down}"
    );
}

/// A filter that has just updated (its chunk sums kept for the resampler) and is then
/// given another state by `restored` must resample that state's weights, as a filter that
/// never updated does.
#[test]
fn a_restored_filter_resamples_its_new_weights_not_the_last_updates_sums() {
    let scenario = crossing_pair(Some(walking_target()), 0.9, 10.0);
    let mut filter =
        BernoulliFilter::new(target_model(), scenario.sensor, config(), area(), 9).unwrap();
    let fresh = filter.clone();
    let predicted = filter.predict(1);
    filter.update(1, predicted, &scenario.data(9, 1), &scenario.detection);
    // Another state with as many chunks: this one with its weights moved to the front.
    let mut other = filter.state();
    let n = other.weights.len();
    for (i, w) in other.weights.iter_mut().enumerate() {
        *w = if i < n / 4 { 4.0 / n as f64 } else { 0.0 };
    }
    let mut from_updated = filter.restored(other.clone()).unwrap();
    let mut from_fresh = fresh.restored(other).unwrap();
    from_updated.resample(1);
    from_fresh.resample(1);
    let differing = (from_updated.particles().iter())
        .zip(from_fresh.particles())
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(
        differing,
        0,
        "of {} resampled particles",
        config().particles
    );
}
