//! Hand-made planning cases where the right answer is obvious.

use super::*;
use crate::detection::RangeDetection;
use crate::geometry::Area;
use std::f64::consts::{FRAC_PI_2, PI};

fn config() -> PlannerConfig {
    PlannerConfig {
        speeds_mps: vec![1.0, 2.0, 3.0, 4.0, 5.0],
        heading_changes_deg: vec![0.0, 10.0, -10.0, 20.0, -20.0, 30.0, -30.0],
        cnet_horizon_scans: 15,
        cmnet_horizon_scans: 1,
        planning_particles: 400,
        admissible_window_scans: None,
        turn_then_straight_scans: Vec::new(),
    }
}

fn target_model() -> TargetModel {
    crate::target::spec_proposal_model()
}

fn detection() -> RangeDetection {
    RangeDetection {
        max_probability: 0.9,
        half_range_m: 1500.0,
        slope: 4.0,
    }
}

fn open_sea() -> Terrain {
    Terrain::new(
        Area::new(-20_000.0, 20_000.0, -20_000.0, 20_000.0).unwrap(),
        100.0,
        None,
        30.0,
    )
}

fn posterior<'a>(particles: &'a [State], weights: &'a [f64]) -> Posterior<'a> {
    Posterior {
        presence: 0.9,
        particles,
        weights,
    }
}

/// All the posterior mass in a tight cloud at `at`, motionless.
fn cloud(at: Vec2, horizon: usize) -> PredictedDensity {
    let particles: Vec<State> = (0..100)
        .map(|i| {
            State::new(
                at.x + (i % 10) as f64 * 20.0,
                0.0,
                at.y + (i / 10) as f64 * 20.0,
                0.0,
            )
        })
        .collect();
    let weights = vec![0.01; 100];
    PredictedDensity::new(
        posterior(&particles, &weights),
        &target_model(),
        open_sea().area(),
        400,
        horizon,
        1,
        1,
    )
}

fn plan_with(density: &PredictedDensity, terrain: &Terrain, from: Pose, source: Vec2) -> Plan {
    plan_with_config(&config(), density, terrain, from, source)
}

fn plan_with_config(
    config: &PlannerConfig,
    density: &PredictedDensity,
    terrain: &Terrain,
    from: Pose,
    source: Vec2,
) -> Plan {
    let arcs = config.arcs();
    let detection = detection();
    PlanningContext {
        config,
        arcs: &arcs,
        density,
        detection: &detection,
        source,
        terrain,
        period_s: 60.0,
    }
    .plan(from, &[])
}

#[test]
fn arcs_follow_the_kinematics() {
    let arc = ArcChoice {
        speed_mps: 2.0,
        heading_change_rad: 10f64.to_radians(),
        turn_scans: None,
    };
    let from = Pose {
        position: Vec2::new(100.0, -50.0),
        heading_rad: 0.3,
    };
    let poses = arc.poses(from, 60.0, 15);
    assert_eq!(poses.len(), 15);
    let mut previous = from;
    for (n, pose) in poses.iter().enumerate() {
        let expected_heading = wrap_angle(0.3 + (n + 1) as f64 * 10f64.to_radians());
        assert!((pose.heading_rad - expected_heading).abs() < 1e-12);
        let step = pose.position - previous.position;
        assert!((step.norm() - 120.0).abs() < 1e-9, "each step covers v T");
        assert!(
            (step.y.atan2(step.x) - expected_heading).abs() < 1e-9,
            "along the new heading"
        );
        previous = *pose;
    }
}

#[test]
fn with_all_the_mass_to_the_east_it_heads_east() {
    let density = cloud(Vec2::new(8000.0, 0.0), 15);
    let from = Pose {
        position: Vec2::zeros(),
        heading_rad: FRAC_PI_2,
    };
    let plan = plan_with(&density, &open_sea(), from, Vec2::new(0.0, 0.0));
    assert!(plan.admissible);
    // A right turn towards the east at full speed, ending closer to the mass than any other arc.
    assert!(plan.arc.heading_change_rad < 0.0, "{:?}", plan.arc);
    assert_eq!(plan.arc.speed_mps, 5.0);
    let end = plan.poses.last().unwrap().position;
    for arc in config().arcs() {
        let other = arc.poses(from, 60.0, 15).last().unwrap().position;
        assert!(
            (end - Vec2::new(8000.0, 0.0)).norm() <= (other - Vec2::new(8000.0, 0.0)).norm() + 1e-6
        );
    }
}

#[test]
fn a_turn_that_pays_off_only_later_separates_l1_from_l15() {
    // The mass is behind the AUV: any first step moves it away, so the myopic planner
    // crawls; the long horizon turns round at speed and gets there.
    let mass = Vec2::new(-500.0, -5000.0);
    let from = Pose {
        position: Vec2::zeros(),
        heading_rad: FRAC_PI_2,
    };
    let terrain = open_sea();
    let myopic = plan_with(&cloud(mass, 1), &terrain, from, Vec2::zeros());
    let long = plan_with(&cloud(mass, 15), &terrain, from, Vec2::zeros());
    assert_ne!(myopic.arc, long.arc);
    assert_eq!(myopic.arc.speed_mps, 1.0, "{:?}", myopic.arc);
    let end_of = |arc: ArcChoice| arc.poses(from, 60.0, 15).last().unwrap().position;
    assert!((end_of(long.arc) - mass).norm() < (end_of(myopic.arc) - mass).norm());
}

#[test]
fn turn_then_straight_arcs_turn_for_their_scans_then_hold_the_heading() {
    let arc = ArcChoice {
        speed_mps: 3.0,
        heading_change_rad: (-20f64).to_radians(),
        turn_scans: Some(4),
    };
    let from = Pose {
        position: Vec2::new(-40.0, 70.0),
        heading_rad: 1.0,
    };
    let poses = arc.poses(from, 60.0, 15);
    let plain = ArcChoice {
        turn_scans: None,
        ..arc
    }
    .poses(from, 60.0, 15);
    assert_eq!(
        poses[..4],
        plain[..4],
        "the same as the plain arc while it turns"
    );
    let held = wrap_angle(1.0 - 4.0 * 20f64.to_radians());
    for (n, pose) in poses.iter().enumerate().skip(4) {
        assert!((pose.heading_rad - held).abs() < 1e-12, "scan {n}");
        let step = pose.position - poses[n - 1].position;
        assert!((step - 180.0 * Vec2::new(held.cos(), held.sin())).norm() < 1e-9);
    }
    // The family: 5 x 7 plain arcs, then 5 speeds x 6 turns per entry (no straight twin).
    let mut c = config();
    c.turn_then_straight_scans = vec![3, 6];
    c.validate().unwrap();
    let arcs = c.arcs();
    assert_eq!(arcs.len(), 35 + 2 * 30);
    assert_eq!(arcs[..35], config().arcs()[..]);
    assert!(arcs[35..].iter().all(|a| a.heading_change_rad != 0.0));
    for bad in [0, 15, 40] {
        let mut c = config();
        c.turn_then_straight_scans = vec![3, bad];
        assert_eq!(
            c.validate().unwrap_err().field,
            "turn_then_straight_scans[1]"
        );
    }
}

#[test]
fn mass_off_abeam_is_reached_only_by_a_turn_then_a_straight_leg() {
    // Heading north with the mass 4 km due west: a constant turn that points the AUV west
    // keeps turning and curls back south within the horizon, so no plain arc ends near the
    // mass; a quarter turn and then a straight leg runs onto it.
    let mass = Vec2::new(-4000.0, 600.0);
    let from = Pose {
        position: Vec2::zeros(),
        heading_rad: FRAC_PI_2,
    };
    let terrain = open_sea();
    let density = cloud(mass, 15);
    let plain = plan_with(&density, &terrain, from, Vec2::zeros());
    let mut bent_config = config();
    bent_config.turn_then_straight_scans = vec![3, 6];
    let bent = plan_with_config(&bent_config, &density, &terrain, from, Vec2::zeros());
    assert!(bent.admissible && plain.admissible);
    assert!(bent.arc.turn_scans.is_some(), "{:?}", bent.arc);
    assert!(
        bent.arc.heading_change_rad > 0.0,
        "a left turn: {:?}",
        bent.arc
    );
    assert!(
        bent.cost < plain.cost,
        "{} against {}",
        bent.cost,
        plain.cost
    );
    let end = |p: &Plan| (p.poses.last().unwrap().position - mass).norm();
    // Closer by more than a scan's run at full speed (300 m).
    assert!(
        end(&bent) + 300.0 < end(&plain),
        "{} against {}",
        end(&bent),
        end(&plain)
    );
    // Over one scan the bent arcs add nothing: their first pose is their plain twin's.
    let myopic =
        |c: &PlannerConfig| plan_with_config(c, &cloud(mass, 1), &terrain, from, Vec2::zeros()).arc;
    assert_eq!(myopic(&bent_config), myopic(&config()));
}

#[test]
fn inadmissible_arcs_are_never_chosen() {
    // Heading east 300 m from the east edge, with the mass beyond it: every arc that would
    // reach the mass leaves the area.
    let area = Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    let terrain = Terrain::new(area, 100.0, None, 30.0);
    let density = cloud(Vec2::new(12_000.0, 5000.0), 15);
    let from = Pose {
        position: Vec2::new(9700.0, 5000.0),
        heading_rad: 0.0,
    };
    let plan = plan_with(&density, &terrain, from, Vec2::new(7000.0, 6000.0));
    let chosen_ok = plan.poses.iter().all(|p| terrain.admissible(p.position));
    assert_eq!(plan.admissible, chosen_ok);
    assert!(
        !chosen_ok || plan.poses.iter().all(|p| area.contains(p.position)),
        "an admissible plan stays inside"
    );
    // Some arc is admissible here (a slow hard turn), so the plan must be one.
    assert!(plan.admissible, "{:?}", plan.arc);
}

#[test]
fn coordinated_planning_spreads_the_fleet() {
    // Two clouds of equal mass east and west. The first AUV takes one; given its plan, the
    // second gains nothing there and takes the other.
    let particles: Vec<State> = (0..200)
        .map(|i| {
            let x = if i % 2 == 0 { 6000.0 } else { -6000.0 };
            State::new(x + (i % 7) as f64 * 10.0, 0.0, (i % 5) as f64 * 10.0, 0.0)
        })
        .collect();
    let weights = vec![1.0 / 200.0; 200];
    let density = PredictedDensity::new(
        posterior(&particles, &weights),
        &target_model(),
        open_sea().area(),
        400,
        15,
        1,
        1,
    );
    let config = config();
    let arcs = config.arcs();
    // Long enough reach that the first AUV's coverage of its cloud leaves little to gain there.
    let detection = RangeDetection {
        max_probability: 0.9,
        half_range_m: 4000.0,
        slope: 4.0,
    };
    let terrain = open_sea();
    let context = PlanningContext {
        config: &config,
        arcs: &arcs,
        density: &density,
        detection: &detection,
        source: Vec2::zeros(),
        terrain: &terrain,
        period_s: 60.0,
    };
    let north = Pose {
        position: Vec2::new(0.0, 500.0),
        heading_rad: FRAC_PI_2,
    };
    let first = context.plan(north, &[]);
    let second = context.plan(north, &[&first.poses]);
    let east_side = |plan: &Plan| plan.poses.last().unwrap().position.x > 0.0;
    // A replica that predicts the density itself, from the same posterior and seed, makes
    // the same plan: what lets every replica compute the others' plans.
    let again = PredictedDensity::new(
        posterior(&particles, &weights),
        &target_model(),
        open_sea().area(),
        400,
        15,
        1,
        1,
    );
    let replica = PlanningContext {
        density: &again,
        ..context
    };
    assert_eq!(replica.plan(north, &[]), first);
    assert_ne!(
        east_side(&first),
        east_side(&second),
        "the second AUV goes the other way"
    );
}

#[test]
fn a_myopic_planner_pulled_outwards_never_leaves_the_area() {
    // The mass lies beyond the west edge. With L = 1 only the next pose is scored, so the
    // planner would sail to the edge and find every arc leaving; arcs must stay admissible
    // for a whole turning circle, so it turns in time, for as long as it is pulled.
    let area = Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    let terrain = Terrain::new(area, 100.0, None, 30.0);
    let density = cloud(Vec2::new(-6000.0, 5000.0), 1);
    let mut pose = Pose {
        position: Vec2::new(1500.0, 5000.0),
        heading_rad: PI,
    };
    for scan in 0..80 {
        let plan = plan_with(&density, &terrain, pose, Vec2::new(7000.0, 6000.0));
        assert!(
            plan.admissible,
            "scan {scan}: no admissible arc at {:?}",
            pose
        );
        pose = plan.poses[0];
        assert!(
            area.contains(pose.position),
            "scan {scan}: left the area at {:?}",
            pose.position
        );
    }
}

#[test]
fn an_auv_outside_the_area_heads_back_in() {
    let area = Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    let terrain = Terrain::new(area, 100.0, None, 30.0);
    let density = cloud(Vec2::new(5000.0, 5000.0), 15);
    let mut pose = Pose {
        position: Vec2::new(-800.0, 5000.0),
        heading_rad: PI,
    };
    for _ in 0..40 {
        pose = plan_with(&density, &terrain, pose, Vec2::new(7000.0, 6000.0)).poses[0];
    }
    assert!(
        area.contains(pose.position),
        "still outside at {:?}",
        pose.position
    );
}

#[test]
fn path_following_reaches_waypoints_and_holds_station() {
    let waypoints = [Vec2::new(300.0, 0.0), Vec2::new(300.0, 300.0)];
    let mut pose = Pose {
        position: Vec2::zeros(),
        heading_rad: PI,
    };
    let mut next = 0;
    let mut visited = Vec::new();
    for _ in 0..6 {
        (pose, next) = follow_path(pose, &waypoints, next, 2.0, 60.0);
        visited.push(pose.position);
    }
    assert!((visited[0] - Vec2::new(120.0, 0.0)).norm() < 1e-9);
    assert!(
        (visited[2] - Vec2::new(300.0, 60.0)).norm() < 1e-9,
        "turns the corner within a scan"
    );
    assert!(
        (visited[5] - Vec2::new(300.0, 300.0)).norm() < 1e-9,
        "holds the last waypoint"
    );
    assert_eq!(next, 2);
}

#[test]
fn bad_planner_settings_name_the_field() {
    let mut c = config();
    c.speeds_mps[2] = -1.0;
    assert_eq!(c.validate().unwrap_err().field, "speeds_mps[2]");
    let mut c = config();
    c.heading_changes_deg.clear();
    assert_eq!(c.validate().unwrap_err().field, "heading_changes_deg");
}

/// The surveillance area is the target's support in the prediction too: particles at the
/// east edge sailing east leave it within a few scans, and every one that leaves is gone
/// from then on, so that what is left stands for the mass still inside (each survivor one
/// `drawn`-th of the density, the leavers an absent target).
#[test]
fn predicted_particles_that_leave_the_area_are_dropped_for_good() {
    let area = Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    // A cloud 100-280 m inside the east edge, heading east at 5 m/s (300 m a scan).
    let particles: Vec<State> = (0..100)
        .map(|i| State::new(9_720.0 + (i % 10) as f64 * 20.0, 5.0, 5_000.0, 0.0))
        .collect();
    let weights = vec![0.01; 100];
    let horizon = 10;
    let density = PredictedDensity::new(
        posterior(&particles, &weights),
        &target_model(),
        &area,
        400,
        horizon,
        1,
        1,
    );
    assert_eq!(density.drawn(), 400);
    let survivors: Vec<usize> = (0..horizon).map(|n| density.states(n).len()).collect();
    assert!(
        survivors.windows(2).all(|w| w[1] <= w[0]),
        "a leaver came back: {survivors:?}"
    );
    assert!(
        survivors[0] < 400 && survivors[horizon - 1] < 40,
        "{survivors:?}"
    );
    for n in 0..horizon {
        assert!(density
            .states(n)
            .iter()
            .all(|x| area.contains(crate::target::position(x))));
    }
    // The same cloud in the middle of the area keeps (nearly) all of it.
    let inside: Vec<State> = particles
        .iter()
        .map(|x| State::new(x[0] - 5_000.0, 0.0, x[2], 0.0))
        .collect();
    let kept = PredictedDensity::new(
        posterior(&inside, &weights),
        &target_model(),
        &area,
        400,
        horizon,
        1,
        1,
    );
    assert_eq!(kept.states(horizon - 1).len(), 400);
}

/// The planner as it was before it scored only admissible arcs: every arc scored, the
/// first admissible one of least cost, else the one admissible longest and nearest.
fn plan_scoring_every_arc<D: DetectionModel>(
    context: &PlanningContext<'_, D>,
    from: Pose,
    others: &[&[Pose]],
) -> Plan {
    let horizon = context.density.horizon();
    let legs: Vec<SourceLegs> = (0..horizon)
        .map(|n| {
            context
                .detection
                .source_legs(context.density.states(n), context.source)
        })
        .collect();
    let mut scratch = Vec::new();
    let others_miss: Vec<Vec<f64>> = legs
        .iter()
        .enumerate()
        .map(|(n, legs)| {
            let mut miss = vec![1.0; legs.len()];
            for poses in others {
                let pose = poses[n.min(poses.len() - 1)];
                context.detection.detection_probabilities(
                    legs,
                    &pose.receiver(),
                    context.source,
                    &mut scratch,
                );
                for (miss, &pd) in miss.iter_mut().zip(&scratch) {
                    *miss *= 1.0 - sanitized_probability(pd);
                }
            }
            miss
        })
        .collect();
    let mut scored = HashMap::new();
    let safety = context.config.admissible_scans().max(horizon);
    let mut best: Option<Plan> = None;
    let mut fallback: Option<((usize, f64), Plan)> = None;
    for arc in context.arcs {
        let mut poses = arc.poses(from, context.period_s, safety);
        let steps = poses
            .iter()
            .take_while(|p| context.terrain.admissible(p.position))
            .count();
        let outside_m = context.terrain.distance_outside(poses[0].position);
        poses.truncate(horizon);
        let cost = Some(context.cost(&poses, &legs, &others_miss, &mut scored, &mut scratch))
            .filter(|c| !c.is_nan())
            .unwrap_or(f64::INFINITY);
        let admissible = steps == safety;
        let plan = Plan {
            arc: *arc,
            poses,
            cost,
            admissible,
        };
        if admissible {
            if best.as_ref().is_none_or(|b| cost < b.cost) {
                best = Some(plan);
            }
        } else if best.is_none() {
            let better = fallback
                .as_ref()
                .is_none_or(|((s, d), _)| steps > *s || (steps == *s && outside_m < *d));
            if better {
                fallback = Some(((steps, outside_m), plan));
            }
        }
    }
    best.or(fallback.map(|(_, plan)| plan)).unwrap()
}

#[test]
fn scoring_only_admissible_arcs_chooses_as_scoring_every_arc() {
    let area = Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    let terrain = Terrain::new(area, 100.0, None, 30.0);
    let config = config();
    let arcs = config.arcs();
    let detection = detection();
    let source = Vec2::new(7000.0, 6000.0);
    let mut inadmissible_seen = 0;
    let mut none_admissible_seen = 0;
    for (mass, from) in [
        // Near the east edge heading out, the mass beyond it: many arcs leave.
        (Vec2::new(12_000.0, 5000.0), (9700.0, 5000.0, 0.0)),
        // In the middle: every arc stays in.
        (Vec2::new(3000.0, 3000.0), (5000.0, 5000.0, 1.0)),
        // In a corner heading out.
        (Vec2::new(9000.0, 9000.0), (9900.0, 9800.0, 0.8)),
        // Outside the area: no arc is admissible (the fallback heads back in).
        (Vec2::new(5000.0, 5000.0), (11_000.0, 12_000.0, 2.0)),
    ] {
        let density = cloud(mass, 15);
        let context = PlanningContext {
            config: &config,
            arcs: &arcs,
            density: &density,
            detection: &detection,
            source,
            terrain: &terrain,
            period_s: 60.0,
        };
        let from = Pose {
            position: Vec2::new(from.0, from.1),
            heading_rad: from.2,
        };
        let other: Vec<Pose> = ArcChoice {
            speed_mps: 2.0,
            heading_change_rad: 0.1,
            turn_scans: None,
        }
        .poses(
            Pose {
                position: Vec2::new(6000.0, 4000.0),
                heading_rad: 0.5,
            },
            60.0,
            15,
        );
        for others in [&[][..], &[other.as_slice()][..]] {
            let plan = context.plan(from, others);
            let reference = plan_scoring_every_arc(&context, from, others);
            assert_eq!(plan, reference, "from {from:?}");
            assert_eq!(plan.cost.to_bits(), reference.cost.to_bits());
        }
        let safety = config.admissible_scans();
        let admissible = arcs
            .iter()
            .filter(|arc| {
                arc.poses(from, 60.0, safety)
                    .iter()
                    .all(|p| terrain.admissible(p.position))
            })
            .count();
        inadmissible_seen += usize::from(admissible < arcs.len());
        none_admissible_seen += usize::from(admissible == 0);
    }
    // The cases cover arcs left unscored and the fallback.
    assert!(inadmissible_seen >= 2 && none_admissible_seen == 1);
}
