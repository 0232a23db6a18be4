//! Validation of the acoustics of a real sea against `tests/fixtures/ssp/` (a verbatim copy
//! of `shared/reference/ssp/`, see its README): a Mediterranean summer profile at 1 kHz over
//! a flat bottom (KRAKEN) and a sloping one (RAM).

use auvnet_science::acoustics::{
    AdiabaticModes, BottomConfig, DepthAlongRange, ModeSum, ProfileModes, SoundSpeedPoint,
    WaterColumn,
};

const FREQUENCY_HZ: f64 = 1000.0;
const SOURCE_DEPTH_M: f64 = 30.0;

/// The README's profile: 0:1536.0 12:1535.5 20:1528.0 30:1515.0 45:1508.5 120:1507.0.
fn summer_profile() -> Vec<SoundSpeedPoint> {
    [
        (0.0, 1536.0),
        (12.0, 1535.5),
        (20.0, 1528.0),
        (30.0, 1515.0),
        (45.0, 1508.5),
        (120.0, 1507.0),
    ]
    .into_iter()
    .map(|(depth_m, speed_m_s)| SoundSpeedPoint { depth_m, speed_m_s })
    .collect()
}

/// c_b 1600 m/s, 1.8 g/cm^3, 0.5 dB per wavelength.
fn bottom() -> BottomConfig {
    BottomConfig {
        sound_speed_m_s: 1600.0,
        density_g_cm3: 1.8,
        attenuation_db_per_wavelength: 0.5,
    }
}

/// The flat case's averaged TL (README), at 1..10 km.
const KRAKEN_AVERAGED_TL: [f64; 10] = [
    54.74, 56.72, 59.96, 60.37, 62.68, 63.23, 66.05, 65.22, 70.98, 67.74,
];
/// The sloping case's (README), RAM, at 1..10 km.
const RAM_AVERAGED_TL: [f64; 10] = [
    54.99, 55.71, 58.84, 61.49, 64.25, 64.45, 67.55, 67.40, 69.82, 71.92,
];

/// Rows of a two-column CSV with a header.
fn csv(text: &str) -> Vec<(f64, f64)> {
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let (a, b) = l.split_once(',').expect("two columns");
            (a.parse().unwrap(), b.parse().unwrap())
        })
        .collect()
}

/// The intensity average of a TL curve (range km, TL dB) over +-250 m of `range_km`.
fn averaged_reference(rows: &[(f64, f64)], range_km: f64) -> f64 {
    let (sum, n) = rows
        .iter()
        .filter(|(r, _)| (r - range_km).abs() <= 0.25 + 1e-9)
        .fold((0.0, 0usize), |(s, n), (_, tl)| {
            (s + 10f64.powf(-0.1 * tl), n + 1)
        });
    -10.0 * (sum / n as f64).log10()
}

fn flat_modes() -> ProfileModes {
    ProfileModes::new(
        &WaterColumn::new(&summer_profile(), 120.0),
        &bottom(),
        FREQUENCY_HZ,
        0.0,
    )
    .unwrap()
}

#[test]
fn the_readme_averages_are_intensity_averages_over_500_m() {
    // The check that our reading of "averaged in intensity over +-250 m" is the README's.
    for (text, expected) in [
        (
            include_str!("fixtures/ssp/summer_shelf_1khz_tl.csv"),
            KRAKEN_AVERAGED_TL,
        ),
        (
            include_str!("fixtures/ssp/summer_upslope_1khz_tl.csv"),
            RAM_AVERAGED_TL,
        ),
    ] {
        let rows = csv(text);
        for (i, want) in expected.iter().enumerate() {
            let got = averaged_reference(&rows, (i + 1) as f64);
            assert!((got - want).abs() < 0.011, "{} km: {got} vs {want}", i + 1);
        }
    }
}

#[test]
fn summer_modes_match_kraken_wavenumbers() {
    let reference = csv(include_str!("fixtures/ssp/summer_shelf_1khz_modes.csv"));
    assert_eq!(reference.len(), 51);
    let started = std::time::Instant::now();
    let modes = flat_modes();
    println!("solve: {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
    assert_eq!(modes.mode_count(), reference.len());
    let (mut worst, mut worst_imag) = (0.0f64, 0.0f64);
    for (m, (mode, &(re, im))) in modes.modes().iter().zip(&reference).enumerate() {
        let rel = (mode.horizontal_wavenumber / re - 1.0).abs();
        // KRAKEN writes e^(-i k r): its Im k_r is minus our attenuation.
        let rel_imag = (mode.attenuation_np_per_m / -im - 1.0).abs();
        println!(
            "mode {:2}: k_r {:.10} (KRAKEN {re:.10}, rel {rel:.1e}), Im {:.4e} (KRAKEN {:.4e}, rel {rel_imag:.1e})",
            m + 1,
            mode.horizontal_wavenumber,
            mode.attenuation_np_per_m,
            -im
        );
        worst = worst.max(rel);
        worst_imag = worst_imag.max(rel_imag);
    }
    println!("worst relative error: Re k_r {worst:.2e}, Im k_r {worst_imag:.2e}");
    assert!(worst < 1e-5, "worst relative error {worst:e}");
    assert!(
        worst_imag < 0.03,
        "worst relative error of Im k_r {worst_imag:e}"
    );
}

/// Our coherent TL averaged in intensity over +-250 m.
fn averaged_tl(sum: &ModeSum, range_km: f64) -> f64 {
    let r = range_km * 1000.0;
    -10.0 * sum.range_averaged_intensity(r - 250.0, r + 250.0).log10()
}

#[test]
fn summer_flat_averaged_tl_matches_kraken() {
    let modes = flat_modes();
    let sum = modes.between(SOURCE_DEPTH_M, 50.0);
    let mut worst = 0.0f64;
    for (i, want) in KRAKEN_AVERAGED_TL.iter().enumerate() {
        let got = averaged_tl(&sum, (i + 1) as f64);
        println!("flat {} km: ours {got:.2} dB, KRAKEN {want:.2} dB", i + 1);
        worst = worst.max((got - want).abs());
    }
    println!("flat: worst {worst:.3} dB");
    assert!(worst < 0.5, "worst {worst} dB");
}

#[test]
fn summer_upslope_averaged_tl_matches_ram_from_2_km() {
    // 120 m at the source rising linearly to 57 m at 10.5 km; receiver at 40 m.
    let path = DepthAlongRange::new(vec![(0.0, 120.0), (10_500.0, 57.0)]).unwrap();
    let started = std::time::Instant::now();
    let field = AdiabaticModes::new(
        &summer_profile(),
        &bottom(),
        FREQUENCY_HZ,
        0.0,
        &path,
        10_500.0,
        SOURCE_DEPTH_M,
        40.0,
    )
    .unwrap();
    println!(
        "adiabatic solve: {:.0} ms, {} modes at the source, {} at 10 km",
        started.elapsed().as_secs_f64() * 1e3,
        field.source_modes().mode_count(),
        field.modes_alive_at(10_000.0)
    );
    let mut worst = 0.0f64;
    for (i, want) in RAM_AVERAGED_TL.iter().enumerate() {
        let r = (i + 1) as f64 * 1000.0;
        let got = -10.0 * field.range_averaged_intensity(r - 250.0, r + 250.0).log10();
        println!("upslope {} km: ours {got:.2} dB, RAM {want:.2} dB", i + 1);
        if i >= 1 {
            worst = worst.max((got - want).abs());
        }
    }
    println!("upslope from 2 km: worst {worst:.3} dB");
    assert!(worst < 1.0, "worst {worst} dB");
}

#[test]
fn summer_ray_flux_follows_the_depth_averaged_mode_sum() {
    use auvnet_science::acoustics::{EnvironmentConfig, FluxModel, Waveguide};
    let environment = EnvironmentConfig {
        water_depth_m: 120.0,
        sound_speed_profile: summer_profile(),
        bottom: bottom(),
        volume_absorption: false,
    };
    let guide = Waveguide::new(&environment, FREQUENCY_HZ).unwrap();
    let flux = FluxModel::refracting(&guide);
    let mean_speed = FluxModel::new(&guide);
    let modes = flat_modes();
    // (1/H) int psi_m^2 dz per mode, by midpoints.
    let n = 2400;
    let dz = 120.0 / n as f64;
    let weights: Vec<f64> = (0..modes.mode_count())
        .map(|m| {
            (0..n)
                .map(|i| modes.mode_function(m, (i as f64 + 0.5) * dz).powi(2))
                .sum::<f64>()
                * dz
                / 120.0
        })
        .collect();
    let mut worst = 0.0f64;
    for km in [1.0, 2.0, 4.0, 6.0, 8.0, 10.0] {
        let r = km * 1000.0;
        let averaged: f64 = modes
            .modes()
            .iter()
            .zip(&weights)
            .map(|(mode, w)| {
                w * w * (-2.0 * mode.attenuation_np_per_m * r).exp() / mode.horizontal_wavenumber
            })
            .sum::<f64>()
            * std::f64::consts::TAU
            / r;
        let (ours, modal, iso) = (
            flux.transmission_loss_db(r),
            -10.0 * averaged.log10(),
            mean_speed.transmission_loss_db(r),
        );
        println!("{km} km: ray flux {ours:.2} dB, depth-averaged modes {modal:.2} dB, mean-speed flux {iso:.2} dB");
        // Inside ~2 km the flux's missing near-field structure shows (0.4 dB at 1 km).
        assert!((ours - modal).abs() < 0.5, "{km} km");
        if km >= 2.0 {
            worst = worst.max((ours - modal).abs());
        }
    }
    println!("ray flux vs modes from 2 km: worst {worst:.3} dB");
    assert!(worst < 0.2, "worst {worst} dB");
}

#[test]
fn the_summer_scenario_builds_profile_modes_and_pd_depends_on_depth() {
    use auvnet_science::acoustics::PropagationModel;
    use auvnet_science::scenario::{Scenario, ScenarioDetection};
    use auvnet_science::{ArrayKind, DetectionModel, Receiver, State, Vec2};
    let text = include_str!("../../launch/scenarios/collab13_summer.toml");
    let receiver = Receiver {
        position: Vec2::new(6500.0, 6500.0),
        heading_rad: 0.0,
        kind: ArrayKind::TowedLine,
    };
    let source = Vec2::new(7000.0, 6000.0);
    let pd_at = |target_depth: &str| {
        let overrides = [("sonar.target_depth_m".to_string(), target_depth.to_string())];
        let scenario = Scenario::from_toml(text, &overrides).unwrap();
        let ScenarioDetection::Acoustic(model) = scenario.detection_model().unwrap() else {
            panic!("the summer scenario's detection is acoustic");
        };
        assert!(matches!(
            model.exact().propagation(),
            PropagationModel::ProfileModes(_)
        ));
        // A target 3 km out, across the thermocline from the source or under it with it.
        (0..=10)
            .map(|i| {
                let target = State::new(3000.0 + 300.0 * i as f64, 0.0, 3000.0, 0.0);
                model.detection_probability(&target, &receiver, source)
            })
            .collect::<Vec<_>>()
    };
    let (deep, shallow) = (pd_at("60.0"), pd_at("8.0"));
    println!("P_D target at 60 m: {deep:.3?}\nP_D target at 8 m:  {shallow:.3?}");
    let differs = deep.iter().zip(&shallow).any(|(a, b)| (a - b).abs() > 0.05);
    assert!(differs, "P_D does not depend on the target's depth");
}

#[test]
fn the_summer_scenario_hears_along_its_shelf() {
    use auvnet_science::scenario::{Scenario, ScenarioDetection};
    use auvnet_science::{ArrayKind, DetectionModel, Receiver, State, Vec2};
    let text = include_str!("../../launch/scenarios/collab13_summer.toml");
    let scenario = Scenario::from_toml(text, &[]).unwrap();
    let ScenarioDetection::Acoustic(model) = scenario.detection_model().unwrap() else {
        panic!("the summer scenario's detection is acoustic");
    };
    let legs = model
        .bathymetric()
        .expect("modes over a grid follow the grid");
    assert!((legs.source_depth_m() - 101.1).abs() < 1e-9);
    let source = Vec2::new(7000.0, 6000.0);
    let receiver = Receiver {
        position: source,
        heading_rad: 0.0,
        kind: ArrayKind::TowedLine,
    };
    // Targets the same distance west (upslope, shallower) and east (downslope) of a
    // monostatic sonar: the range-only tables cannot tell them apart; the shelf can (which
    // way depends on the range: shallower water concentrates a mode's energy over fewer
    // metres and loses more of it into the bottom per kilometre).
    for d in [2500.0, 3500.0, 5000.0, 6500.0] {
        let west = State::new(source.x - d, 0.0, source.y, 0.0);
        let east = State::new(source.x + d, 0.0, source.y, 0.0);
        let flat = model.tabulated();
        let (fw, fe) = (
            flat.detection_probability(&west, &receiver, source),
            flat.detection_probability(&east, &receiver, source),
        );
        assert!((fw - fe).abs() < 1e-9, "range-only: {fw} vs {fe}");
        let (pw, pe) = (
            model.detection_probability(&west, &receiver, source),
            model.detection_probability(&east, &receiver, source),
        );
        println!("{d} m: west {pw:.3}, east {pe:.3}, range-only {fw:.3}");
        assert!(
            (pw - pe).abs() > 0.005,
            "{d} m: west {pw} and east {pe} alike"
        );
        // The planner and the filter reach P_D through source legs: along the shelf they
        // must see the same bits as the world's direct evaluation, not the range-only table.
        let bistatic = Receiver {
            position: Vec2::new(source.x + 1500.0, source.y - 2000.0),
            ..receiver
        };
        let targets = [west, east];
        let legs = model.source_legs(&targets, source);
        let mut batch = Vec::new();
        model.detection_probabilities(&legs, &bistatic, source, &mut batch);
        for (j, (target, batched)) in targets.iter().zip(&batch).enumerate() {
            let direct = model.detection_probability(target, &bistatic, source);
            let with_leg = model.detection_probability_with_leg(&legs.get(j), &bistatic, source);
            assert_eq!(direct.to_bits(), with_leg.to_bits(), "{d} m: with_leg");
            assert_eq!(direct.to_bits(), batched.to_bits(), "{d} m: batched");
        }
    }
}
