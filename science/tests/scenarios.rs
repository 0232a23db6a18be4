//! Every scenario in launch/scenarios loads and passes validation, its AUVs start where
//! they may be, and the headland's land lies where its comments say: between the AUVs'
//! start and the target's route, with a way round its tip.

use std::path::{Path, PathBuf};

use auvnet_science::scenario::Scenario;
use auvnet_science::Vec2;

fn scenarios_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/scenarios")
}

fn load(path: &Path) -> Scenario {
    let text = std::fs::read_to_string(path).unwrap();
    Scenario::from_toml(&text, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn every_scenario_loads_and_its_auvs_start_admissible() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(scenarios_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let scenario = load(&path);
        let terrain = scenario.terrain();
        for (i, auv) in scenario.auvs.iter().enumerate() {
            assert!(
                terrain.admissible(auv.start()),
                "{}: AUV {i} starts where it may not be",
                path.display()
            );
        }
        names.push(scenario.name.clone());
    }
    names.sort();
    for expected in ["collab13", "collab13_summer", "headland"] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} not found in {names:?}"
        );
    }
}

/// Points every `step_m` along the segment from `a` to `b`.
fn along(a: Vec2, b: Vec2, step_m: f64) -> impl Iterator<Item = Vec2> {
    let n = ((b - a).norm() / step_m).ceil().max(1.0) as usize;
    (0..=n).map(move |i| a + (b - a) * (i as f64 / n as f64))
}

#[test]
fn the_headland_lies_between_the_start_and_the_route_with_a_way_round() {
    let scenario = load(&scenarios_dir().join("headland.toml"));
    let terrain = scenario.terrain();
    let route: Vec<Vec2> = match &scenario.truth.track {
        auvnet_science::scenario::TrackConfig::Waypoints { waypoints_m, .. } => {
            waypoints_m.iter().map(|p| Vec2::new(p[0], p[1])).collect()
        }
        other => panic!("the headland's target follows waypoints, not {other:?}"),
    };
    // The route is water (it is the channel west of the headland) and stays in the area.
    for pair in route.windows(2) {
        for p in along(pair[0], pair[1], 50.0) {
            assert!(terrain.admissible(p), "the route crosses land at {p:?}");
        }
    }
    // The straight way from every AUV to the target's start, and to the route's points
    // below the tip, crosses land.
    for auv in &scenario.auvs {
        for target in [
            route[0],
            Vec2::new(1000.0, 3000.0),
            Vec2::new(1000.0, 6000.0),
        ] {
            assert!(
                along(auv.start(), target, 50.0).any(|p| !terrain.admissible(p)),
                "from {:?} to {target:?} there is no land",
                auv.start()
            );
        }
    }
    // The coast where the comments put it: land at the grid's land nodes, water 150 m
    // beyond the 30 m contour, and round the tip a way through.
    for p in [
        Vec2::new(3750.0, 3000.0),
        Vec2::new(2500.0, 500.0),
        Vec2::new(5000.0, 6000.0),
    ] {
        assert!(!terrain.admissible(p), "{p:?} should be land");
    }
    for p in [
        Vec2::new(2300.0, 3000.0),
        Vec2::new(5200.0, 3000.0),
        Vec2::new(3750.0, 7200.0),
    ] {
        assert!(terrain.admissible(p), "{p:?} should be water");
    }
    let round_the_tip = [
        scenario.auvs[0].start(),
        Vec2::new(5500.0, 7800.0),
        Vec2::new(2000.0, 7800.0),
        Vec2::new(1500.0, 1000.0),
    ];
    for pair in round_the_tip.windows(2) {
        for p in along(pair[0], pair[1], 50.0) {
            assert!(
                terrain.admissible(p),
                "the way round the tip is blocked at {p:?}"
            );
        }
    }
}
