//! The surveillance area is the target's support (issue: the posterior leaking out of the
//! area): on the default scenario, for every strategy and ten seeds, no particle of any
//! replica lies outside the area at any scan, and the posterior spread stays within what a
//! density on the area can have. The same under a lossy, slow link, where late reports
//! are folded in by re-running the filter from a stored past scan (out-of-sequence
//! processing): the re-runs keep the support too.

use std::sync::Arc;

use auvnet_science::agent::Mission;
use auvnet_science::engine::run_observed;
use auvnet_science::planner::Strategy;
use auvnet_science::scenario::Scenario;
use auvnet_science::target::position;

fn no_mass_leaves_the_area(strategy: Strategy) {
    no_mass_leaves_the_area_of(strategy, &[], 1..=10);
}

fn no_mass_leaves_the_area_of(
    strategy: Strategy,
    overrides: &[(&str, &str)],
    seeds: std::ops::RangeInclusive<u64>,
) {
    let scenario = Scenario::default_collab13(overrides).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    let area = scenario.area;
    // The largest standard deviation of any distribution on an interval of length w is
    // w / 2 (half the mass at each end).
    let (sd_x_max, sd_y_max) = (area.width_m() / 2.0, area.height_m() / 2.0);
    for seed in seeds {
        let mut scans = 0;
        run_observed(
            &scenario,
            mission.clone(),
            strategy,
            seed,
            |record, agents| {
                scans += 1;
                for agent in agents {
                    let outside = agent
                        .filter()
                        .particles()
                        .iter()
                        .filter(|x| !area.contains(position(x)))
                        .count();
                    assert_eq!(
                        outside,
                        0,
                        "{strategy} seed {seed} scan {}: AUV {} has {outside} particles outside",
                        record.scan,
                        agent.id()
                    );
                }
                for auv in &record.auvs {
                    let e = &auv.estimate;
                    assert_eq!(e.mass_outside_area, 0.0);
                    let (sd_x, sd_y) = (e.covariance[(0, 0)].sqrt(), e.covariance[(2, 2)].sqrt());
                    assert!(
                        sd_x <= sd_x_max && sd_y <= sd_y_max,
                        "{strategy} seed {seed} scan {}: AUV {} spread {sd_x:.0} m x {sd_y:.0} m",
                        record.scan,
                        auv.auv
                    );
                    assert!(area.contains(e.mean_position()));
                }
            },
        )
        .unwrap();
        assert_eq!(scans, scenario.scans);
    }
}

#[test]
fn cnet_keeps_every_particle_inside_the_area() {
    no_mass_leaves_the_area(Strategy::Cnet);
}

#[test]
fn cmnet_keeps_every_particle_inside_the_area() {
    no_mass_leaves_the_area(Strategy::Cmnet);
}

#[test]
fn ncnet_keeps_every_particle_inside_the_area() {
    no_mass_leaves_the_area(Strategy::Ncnet);
}

#[test]
fn coordinated_keeps_every_particle_inside_the_area() {
    no_mass_leaves_the_area(Strategy::Coordinated);
}

/// 40% loss, and every report that gets through a scan late (1000 bit/s, 0.5 s deadline):
/// the out-of-sequence re-runs of every replica.
#[test]
fn out_of_sequence_re_runs_keep_every_particle_inside_the_area() {
    let lossy = [
        ("link.drop_percentage", "40"),
        ("link.update_deadline_s", "0.5"),
        ("link.acoustic.bit_rate_bps", "1000"),
        ("link.out_of_sequence_depth", "3"),
    ];
    no_mass_leaves_the_area_of(Strategy::Cmnet, &lossy, 1..=3);
    no_mass_leaves_the_area_of(Strategy::Ncnet, &lossy, 1..=3);
}
