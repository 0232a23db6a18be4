//! Loading, overriding and rejecting scenario files.

use super::*;

fn load(overrides: &[(&str, &str)]) -> Result<Scenario, ScenarioError> {
    Scenario::default_collab13(overrides)
}

#[test]
fn the_default_scenario_loads_with_the_spec_values() {
    let s = load(&[]).unwrap();
    assert_eq!(s.name, "collab13");
    assert_eq!(s.auvs.len(), 2);
    assert_eq!(s.source_position(), Vec2::new(7000.0, 6000.0));
    assert_eq!(s.target.scan_period_s, 60.0);
    assert_eq!(s.detection, DetectionConfig::Acoustic);
    assert!(s.environment.is_some() && s.sonar.is_some());
    for auv in &s.auvs {
        assert!(
            (auv.start() - s.source_position()).norm() <= 1000.0,
            "AUVs start within 1 km of the source"
        );
    }
}

#[test]
fn overrides_reach_tables_lists_and_new_keys() {
    let s = load(&[
        ("filter.particles", "2000"),
        ("auv.1.speed_mps", "3.5"),
        ("truth.track.speed_mps", "2"),
        ("detection.model", "constant"),
        ("detection.probability", "0.8"),
    ])
    .unwrap();
    assert_eq!(s.filter.particles, 2000);
    assert_eq!(s.auvs[1].speed_mps, 3.5);
    assert!(matches!(s.truth.track, TrackConfig::Waypoints { speed_mps, .. } if speed_mps == 2.0));
    assert_eq!(s.detection, DetectionConfig::Constant { probability: 0.8 });
}

#[test]
fn errors_name_the_field_at_fault() {
    let message = |overrides: &[(&str, &str)]| load(overrides).unwrap_err().to_string();
    assert_eq!(
        message(&[("target.survival_probability", "1.5")]),
        "target.survival_probability: must be a probability in [0, 1], got 1.5"
    );
    assert!(message(&[("filter.particels", "5")])
        .starts_with("filter.particels: unknown field `particels`, expected one of `particles`"));
    assert!(
        message(&[("filter.particles", "\"many\"")]).starts_with("filter.particles: invalid type")
    );
    assert!(
        message(&[("auv.5.speed_mps", "1")]).contains("index 5 is past the end of 'auv' (2 items)")
    );
    assert_eq!(
        message(&[("auv.0.start_m", "[-50.0, 100.0]")]),
        "auv[0].start_m: must lie inside the area in water deeper than navigation.min_water_depth_m"
    );
    assert!(
        message(&[("environment.water_depth_m", "-3")]).starts_with("environment.water_depth_m")
    );
    assert!(message(&[("sonar.false_alarm_probability", "1.5")])
        .starts_with("sonar.false_alarm_probability"));
}

#[test]
fn broken_toml_is_a_syntax_error() {
    let err = Scenario::from_toml("name = \"x\"\nscans = [", &[]).unwrap_err();
    assert!(matches!(err, ScenarioError::Syntax(_)), "{err}");
}

#[test]
fn override_values_parse_as_toml_or_as_words() {
    assert_eq!(parse_value("50"), toml::Value::Integer(50));
    assert_eq!(parse_value("true"), toml::Value::Boolean(true));
    assert_eq!(parse_value("flux"), toml::Value::String("flux".into()));
    assert_eq!(
        parse_value("[1.0, 2.0]").as_array().map(|a| a.len()),
        Some(2)
    );
}

#[test]
fn fleet_size_keeps_the_listed_auvs_and_rings_the_extras_around_the_source() {
    let listed = load(&[]).unwrap();
    let one = load(&[("fleet.size", "1")]).unwrap();
    assert_eq!(one.auvs, listed.auvs[..1]);
    let six = load(&[("fleet.size", "6")]).unwrap();
    assert_eq!(six.auvs.len(), 6);
    assert_eq!(six.auvs[..2], listed.auvs[..]);
    let source = six.source_position();
    for (j, auv) in six.auvs[2..].iter().enumerate() {
        let offset = auv.start() - source;
        assert!((offset.norm() - 1000.0).abs() < 1e-9);
        let angle = std::f64::consts::TAU * (j as f64 + 0.5) / 4.0;
        assert!((offset.y.atan2(offset.x).rem_euclid(std::f64::consts::TAU) - angle).abs() < 1e-9);
        assert!((auv.heading_deg - angle.to_degrees()).abs() < 1e-9);
        assert_eq!(auv.speed_mps, 2.0);
    }
    // The effective scenario, written out and read back, is the same fleet.
    let text = toml::to_string(&six).unwrap();
    assert_eq!(Scenario::from_toml(&text, &[]).unwrap(), six);
    let err = load(&[("fleet.size", "0")]).unwrap_err().to_string();
    assert_eq!(err, "fleet.size: needs at least one AUV");
}

/// Values that used to abort the process on an allocation or saturate an integer are
/// refused at load, naming the field.
#[test]
fn absurd_sizes_are_refused_before_anything_is_allocated() {
    let message = |overrides: &[(&str, &str)]| load(overrides).unwrap_err().to_string();
    assert_eq!(
        message(&[("fleet.size", "1000000000")]),
        "fleet.size: at most 1024 AUVs, got 1000000000"
    );
    let turn = message(&[("planner.heading_changes_deg", "[1e-300]")]);
    assert!(
        turn.starts_with("planner.heading_changes_deg[0]: must be 0 or at least 0.1 degrees"),
        "{turn}"
    );
    assert!(load(&[("planner.heading_changes_deg", "[0.0, 0.1, -0.1]")]).is_ok());
    let window = message(&[("planner.admissible_window_scans", "0")]);
    assert!(
        window.starts_with("planner.admissible_window_scans: must be at least 1"),
        "{window}"
    );
    assert!(message(&[("limits.memory_mb", "-1")]).starts_with("limits.memory_mb: must be"));
}
