//! The simulated world (no network): the true target, present or absent and moving along its
//! track, and each AUV's contacts at each ping, drawn from the P_D at the true target and
//! Poisson clutter. Every draw is seeded from (run seed, scan, purpose), so the in-process
//! engine and a distributed world node produce the same contacts from the same poses.

use crate::detection::DetectionModel;
use crate::geometry::Vec2;
use crate::planner::Pose;
use crate::rng::{stream, Purpose};
use crate::scenario::{Scenario, TrackConfig};
use crate::sensor::{DrawnContacts, SensorModel};
use crate::target::{state, State, TargetModel};

/// The ground truth of one run and the contact generator.
#[derive(Debug, Clone)]
pub struct World {
    /// The target at scans 1..=scans (index scan - 1), `None` where absent.
    truth: Vec<Option<State>>,
    sensor: SensorModel,
    source: Vec2,
}

impl World {
    pub fn new(scenario: &Scenario, seed: u64) -> Self {
        Self {
            truth: true_track(scenario, seed),
            sensor: scenario.sensor,
            source: scenario.source_position(),
        }
    }

    pub fn scans(&self) -> u64 {
        self.truth.len() as u64
    }

    pub fn source(&self) -> Vec2 {
        self.source
    }

    /// The true target at `scan` (1-based), `None` when absent or out of the run.
    pub fn truth(&self, scan: u64) -> Option<State> {
        scan.checked_sub(1)
            .and_then(|i| self.truth.get(i as usize))
            .copied()
            .flatten()
    }

    /// AUV `auv`'s contacts when the source pings at `scan` and the AUV is at `pose`.
    pub fn contacts<D: DetectionModel + ?Sized>(
        &self,
        seed: u64,
        scan: u64,
        auv: u32,
        pose: Pose,
        detection: &D,
    ) -> DrawnContacts {
        let receiver = pose.receiver();
        let truth = self.truth(scan);
        let target = truth.as_ref().map(|x| {
            (
                x,
                detection.detection_probability(x, &receiver, self.source),
            )
        });
        let mut clutter = stream(seed, scan, Purpose::Contacts { receiver: auv });
        let mut from_target = stream(seed, scan, Purpose::TargetContact { receiver: auv });
        receiver.draw_contacts(
            self.source,
            target,
            &self.sensor,
            detection.blanking_m(),
            &mut from_target,
            &mut clutter,
        )
    }
}

/// The target's state at every scan of the run.
fn true_track(scenario: &Scenario, seed: u64) -> Vec<Option<State>> {
    let truth = &scenario.truth;
    let period = scenario.target.scan_period_s;
    let present = |scan: u64| {
        truth.appears_at_scan.is_some_and(|first| scan >= first)
            && truth.leaves_after_scan.is_none_or(|last| scan <= last)
    };
    let mut ncv_state: Option<State> = None;
    (1..=scenario.scans)
        .map(|scan| {
            if !present(scan) {
                return None;
            }
            let since = scan
                - truth
                    .appears_at_scan
                    .expect("present implies an appearance");
            Some(match &truth.track {
                TrackConfig::Waypoints {
                    speed_mps,
                    waypoints_m,
                } => {
                    let waypoints: Vec<Vec2> =
                        waypoints_m.iter().map(|p| Vec2::new(p[0], p[1])).collect();
                    along_waypoints(&waypoints, *speed_mps, since as f64 * period)
                }
                TrackConfig::Ncv { initial_state } => {
                    let next = match ncv_state {
                        None => State::from_row_slice(initial_state),
                        Some(previous) => ncv_step(&scenario.target, &previous, seed, scan),
                    };
                    ncv_state = Some(next);
                    next
                }
            })
        })
        .collect()
}

fn ncv_step(model: &TargetModel, previous: &State, seed: u64, scan: u64) -> State {
    model
        .sampler()
        .sample(previous, &mut stream(seed, scan, Purpose::TruthMotion))
}

/// The state `elapsed_s` seconds along a polyline at constant speed; at rest at the end.
fn along_waypoints(waypoints: &[Vec2], speed_mps: f64, elapsed_s: f64) -> State {
    let mut remaining = speed_mps * elapsed_s;
    for leg in waypoints.windows(2) {
        let d = leg[1] - leg[0];
        let length = d.norm();
        if length == 0.0 {
            continue;
        }
        let direction = d / length;
        if remaining <= length {
            return state(leg[0] + direction * remaining, direction * speed_mps);
        }
        remaining -= length;
    }
    state(
        *waypoints.last().expect("validated: at least one waypoint"),
        Vec2::zeros(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::target::position;

    fn scenario(overrides: &[(&str, &str)]) -> Scenario {
        Scenario::default_collab13(overrides).unwrap()
    }

    #[test]
    fn an_ncv_target_appears_and_leaves_on_its_scans_the_same_for_the_same_seed() {
        let s = scenario(&[
            ("truth.appears_at_scan", "5"),
            ("truth.leaves_after_scan", "40"),
            (
                "truth.track",
                "{ kind = \"ncv\", initial_state = [2000.0, 1.0, 3000.0, 0.5] }",
            ),
        ]);
        let (a, b, c) = (World::new(&s, 7), World::new(&s, 7), World::new(&s, 8));
        for scan in 1..=s.scans {
            assert_eq!(
                a.truth(scan).is_some(),
                (5..=40).contains(&scan),
                "scan {scan}"
            );
            assert_eq!(a.truth(scan), b.truth(scan));
        }
        assert_eq!(
            a.truth(5),
            Some(State::new(2000.0, 1.0, 3000.0, 0.5)),
            "starts at the initial state"
        );
        assert_ne!(
            a.truth(20),
            c.truth(20),
            "the motion noise follows the seed"
        );
        let drift = (position(&a.truth(40).unwrap())
            - Vec2::new(2000.0 + 35.0 * 60.0, 3000.0 + 35.0 * 30.0))
        .norm();
        // 35 scans of q = 5e-4, T = 60 s: position noise std sqrt(q T^3 n^3 / 3) ~ 1.4 km per axis.
        assert!(drift < 8000.0, "drift {drift}");
        assert_eq!(a.truth(0), None);
        assert_eq!(a.truth(s.scans + 1), None);
    }

    #[test]
    fn contacts_depend_on_the_pose_and_the_seed_only() {
        let s = scenario(&[]);
        let world = World::new(&s, 3);
        let detection = s.detection_model().unwrap();
        let pose = Pose {
            position: Vec2::new(6500.0, 6500.0),
            heading_rad: 1.0,
        };
        let first = world.contacts(3, 10, 1, pose, &detection);
        assert_eq!(first, world.contacts(3, 10, 1, pose, &detection));
        assert_ne!(
            first,
            world.contacts(3, 10, 0, pose, &detection),
            "each AUV has its own stream"
        );
        assert!(first
            .contacts
            .iter()
            .all(|c| (0.0..=std::f64::consts::PI).contains(&c.bearing_rad)));
    }

    /// A run without a target has the same clutter as its twin with one: the target's
    /// contact comes from a stream of its own.
    #[test]
    fn a_twin_without_the_target_hears_the_same_clutter() {
        let with = scenario(&[
            ("detection.model", "constant"),
            ("detection.probability", "1"),
        ]);
        let without = scenario(&[
            ("detection.model", "constant"),
            ("detection.probability", "1"),
            ("truth.appears_at_scan", "1000"),
        ]);
        let detection = with.detection_model().unwrap();
        let (a, b) = (World::new(&with, 5), World::new(&without, 5));
        let pose = Pose {
            position: Vec2::new(6500.0, 6500.0),
            heading_rad: 1.0,
        };
        for scan in 1..=20 {
            let heard = a.contacts(5, scan, 0, pose, &detection);
            let quiet = b.contacts(5, scan, 0, pose, &detection);
            let target = heard.target_index.expect("P_D = 1 detects");
            let mut clutter = heard.contacts.clone();
            clutter.remove(target);
            assert_eq!(clutter, quiet.contacts, "scan {scan}");
            assert_eq!(quiet.target_index, None);
        }
    }

    #[test]
    fn waypoint_track_moves_at_its_speed_and_stops_at_the_end() {
        let w = [
            Vec2::new(0.0, 0.0),
            Vec2::new(0.0, 1000.0),
            Vec2::new(500.0, 1000.0),
        ];
        let at = |t: f64| along_waypoints(&w, 2.0, t);
        assert_eq!(at(0.0), State::new(0.0, 0.0, 0.0, 2.0));
        assert_eq!(at(250.0), State::new(0.0, 0.0, 500.0, 2.0));
        let corner = at(600.0);
        assert!((corner[0] - 200.0).abs() < 1e-9 && (corner[2] - 1000.0).abs() < 1e-9);
        assert_eq!((corner[1], corner[3]), (2.0, 0.0));
        assert_eq!(at(10_000.0), State::new(500.0, 0.0, 1000.0, 0.0));
    }
}
