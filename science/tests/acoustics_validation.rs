//! Validation of the acoustic model against the reference transmission loss of
//! `tests/fixtures/transmission_loss.csv` (KRAKEN and exact Pekeris numbers, see the
//! fixture's README), and the properties the sonar equation must have whatever the inputs.

use std::collections::BTreeMap;

use auvnet_science::acoustics::{
    AcousticModel, BottomConfig, BottomReflection, Detector, EnvironmentConfig, FluxModel,
    PekerisModes, Propagation, PropagationKind, PropagationModel, SonarConfig, SonarModel,
    Waveguide,
};
use auvnet_science::{ArrayKind, DetectionModel, Receiver, State, Vec2};
use proptest::prelude::*;

/// One case of the reference: its waveguide and depths.
struct Case {
    name: &'static str,
    frequency_hz: f64,
    depth_m: f64,
    bottom_speed: f64,
    bottom_density: f64,
    attenuation: f64,
    source_depth_m: f64,
    receiver_depth_m: f64,
}

const DEEP: Case = Case {
    name: "pekeris_deep",
    frequency_hz: 10.0,
    depth_m: 5000.0,
    bottom_speed: 2000.0,
    bottom_density: 2.0,
    attenuation: 0.0,
    source_depth_m: 500.0,
    receiver_depth_m: 2500.0,
};

const SHELF_300: Case = Case {
    name: "pekeris_shelf_300hz",
    frequency_hz: 300.0,
    depth_m: 100.0,
    bottom_speed: 1650.0,
    bottom_density: 1.9,
    attenuation: 0.8,
    source_depth_m: 30.0,
    receiver_depth_m: 50.0,
};

const SHELF_3K: Case = Case {
    frequency_hz: 3000.0,
    name: "pekeris_shelf_3khz",
    ..SHELF_300
};

impl Case {
    fn environment(&self) -> EnvironmentConfig {
        EnvironmentConfig::isovelocity(
            self.depth_m,
            1500.0,
            BottomConfig {
                sound_speed_m_s: self.bottom_speed,
                density_g_cm3: self.bottom_density,
                attenuation_db_per_wavelength: self.attenuation,
            },
            false,
        )
    }

    fn waveguide(&self) -> Waveguide {
        Waveguide::new(&self.environment(), self.frequency_hz).unwrap()
    }

    /// (range km, TL dB) of one kind of reference number for this case, by range.
    fn reference(&self, kind: &str) -> Vec<(f64, f64)> {
        let rows = reference().remove(&(self.name.to_string(), kind.to_string()));
        let rows = rows.unwrap_or_else(|| panic!("no {kind} rows for {}", self.name));
        assert!(!rows.is_empty());
        rows
    }
}

/// The fixture, keyed by (case, kind).
fn reference() -> BTreeMap<(String, String), Vec<(f64, f64)>> {
    let text = include_str!("fixtures/transmission_loss.csv");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("case,kind,range_km,tl_db"));
    let mut table: BTreeMap<_, Vec<_>> = BTreeMap::new();
    for line in lines.filter(|l| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').collect();
        assert_eq!(fields.len(), 4, "bad row {line}");
        let range: f64 = fields[2].parse().unwrap();
        let tl: f64 = fields[3].parse().unwrap();
        table
            .entry((fields[0].to_string(), fields[1].to_string()))
            .or_default()
            .push((range, tl));
    }
    for rows in table.values_mut() {
        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    table
}

/// Largest |ours - reference| over the rows, printed for the record.
fn worst_error(label: &str, rows: &[(f64, f64)], ours: impl Fn(f64) -> f64) -> f64 {
    let mut worst: f64 = 0.0;
    for &(range_km, expected) in rows {
        let got = ours(range_km * 1000.0);
        println!("{label} {range_km:>6} km: ours {got:8.3} dB, reference {expected:8.3} dB");
        worst = worst.max((got - expected).abs());
    }
    println!("{label}: worst error {worst:.3} dB");
    worst
}

#[test]
fn deep_pekeris_modes_match_kraken_coherently() {
    let modes = PekerisModes::new(&DEEP.waveguide()).unwrap();
    assert_eq!(modes.mode_count(), 44);
    let k = |m: usize| modes.modes()[m].horizontal_wavenumber;
    assert!((k(0) - 0.04188332).abs() < 1e-8, "k_r1 = {}", k(0));
    assert!((k(43) - 0.03172823).abs() < 1e-8, "k_r44 = {}", k(43));
    let sum = modes.between(DEEP.source_depth_m, DEEP.receiver_depth_m);
    let worst = worst_error("deep coherent", &DEEP.reference("coh_kraken"), |r| {
        -10.0 * sum.coherent_intensity(r).log10()
    });
    assert!(worst < 0.1, "worst {worst} dB");
}

/// The reference's range average: the coherent intensity over +-250 m, with the window cut
/// at the end of the range grid KRAKEN computed (the case's last reference range), as the
/// fixture's README explains.
fn range_averaged_tl(case: &Case, sum: &auvnet_science::acoustics::ModeSum, range_m: f64) -> f64 {
    let grid_end_m = 1000.0 * case.reference("avg500_kraken").last().unwrap().0;
    let from = range_m - 250.0;
    let to = (range_m + 250.0).min(grid_end_m);
    -10.0 * sum.range_averaged_intensity(from, to).log10()
}

#[test]
fn shelf_modes_match_kraken_range_averaged_and_the_incoherent_sum() {
    for (case, count) in [(&SHELF_300, 17), (&SHELF_3K, 167)] {
        let modes = PekerisModes::new(&case.waveguide()).unwrap();
        assert_eq!(modes.mode_count(), count, "{}", case.name);
        let sum = modes.between(case.source_depth_m, case.receiver_depth_m);
        let label = format!("{} avg500", case.name);
        let worst = worst_error(&label, &case.reference("avg500_kraken"), |r| {
            range_averaged_tl(case, &sum, r)
        });
        assert!(worst < 0.5, "{label}: worst {worst} dB");
        let label = format!("{} incoherent", case.name);
        let worst = worst_error(&label, &case.reference("incoh_analytic"), |r| {
            -10.0 * sum.incoherent_intensity(r).log10()
        });
        assert!(worst < 0.5, "{label}: worst {worst} dB");
        // The same mode sum as the reference's, so it should agree to its rounding.
        assert!(worst < 0.02, "{label}: worst {worst} dB");
        let label = format!("{} coherent (not a criterion: phase-fragile)", case.name);
        worst_error(&label, &case.reference("coh_kraken"), |r| {
            -10.0 * sum.coherent_intensity(r).log10()
        });
    }
}

#[test]
fn the_full_window_is_what_misses_the_last_average() {
    // Without the cut at the grid's end the 10 km average differs by more than 0.5 dB:
    // the evidence that the reference cut it.
    let modes = PekerisModes::new(&SHELF_300.waveguide()).unwrap();
    let sum = modes.between(SHELF_300.source_depth_m, SHELF_300.receiver_depth_m);
    let full = -10.0 * sum.range_averaged_intensity(9750.0, 10_250.0).log10();
    let cut = range_averaged_tl(&SHELF_300, &sum, 10_000.0);
    let reference = SHELF_300.reference("avg500_kraken").last().unwrap().1;
    assert!((cut - reference).abs() < 0.1, "cut {cut} vs {reference}");
    assert!((full - reference).abs() > 0.5, "full {full} vs {reference}");
}

#[test]
fn flux_matches_the_exact_flux_integral_and_the_mode_sum_at_3_khz() {
    let flux = FluxModel::new(&SHELF_3K.waveguide());
    let worst = worst_error(
        "3 kHz flux vs flux_exact",
        &SHELF_3K.reference("flux_exact"),
        |r| flux.transmission_loss_db(r),
    );
    assert!(worst < 0.3, "worst {worst} dB");
    let worst = worst_error(
        "3 kHz flux vs incoh_analytic",
        &SHELF_3K.reference("incoh_analytic"),
        |r| flux.transmission_loss_db(r),
    );
    assert!(worst < 0.5, "worst {worst} dB");
    // The propagation interface gives the same numbers.
    let model = PropagationModel::new(PropagationKind::Flux, &SHELF_3K.waveguide()).unwrap();
    assert_eq!(
        model.transmission_loss_db(4000.0, 1.0, 2.0),
        flux.transmission_loss_db(4000.0)
    );
}

#[test]
fn closed_form_matches_harrison_closed() {
    let flux = FluxModel::new(&SHELF_3K.waveguide());
    let rows = SHELF_3K.reference("harrison_closed");
    // With the theta -> 0 loss rate.
    let limit = worst_error("closed form (alpha at theta -> 0)", &rows, |r| {
        -10.0 * flux.closed_form_intensity(r).log10()
    });
    assert!(limit < 0.05, "worst {limit} dB");
    // With the reference's alpha, the mean of its three tabulated loss rates.
    let bottom = flux.reflection();
    let alpha = [0.01, 0.02, 0.05]
        .iter()
        .map(|&theta| -bottom.magnitude(theta).powi(2).ln() / theta)
        .sum::<f64>()
        / 3.0;
    let mean = worst_error("closed form (reference alpha)", &rows, |r| {
        -10.0 * flux.closed_form_intensity_with(r, alpha).log10()
    });
    assert!(mean < 0.01, "worst {mean} dB");
}

#[test]
fn bottom_loss_and_critical_angle_match_the_readme() {
    let bottom = BottomReflection::new(1500.0, &SHELF_3K.environment().bottom);
    assert!((bottom.critical_angle_rad().to_degrees() - 24.62).abs() < 0.005);
    for (theta, expected) in [(0.01, 1.2547), (0.02, 1.2502), (0.05, 1.2197)] {
        let rate = -bottom.magnitude(theta).powi(2).ln() / theta;
        assert!(
            (rate - expected).abs() < 5e-5,
            "theta {theta}: {rate} vs {expected}"
        );
    }
}

/// A shelf sonar like the SPEC's proposal, built here (the numbers are a scenario's).
fn shelf_sonar(
    propagation: PropagationKind,
    detector: Detector,
) -> (EnvironmentConfig, SonarConfig) {
    let mut environment = SHELF_3K.environment();
    environment.volume_absorption = true;
    let sonar = SonarConfig {
        frequency_hz: 3000.0,
        source_level_db: 205.0,
        bandwidth_hz: 500.0,
        pulse_length_s: 1.0,
        target_strength_db: 15.0,
        lambert_db: -27.0,
        noise_level_db: 55.0,
        array_gain_db: 10.0,
        receiver_beam_width_deg: 6.0,
        false_alarm_probability: 1e-4,
        direct_blast_guard_s: 0.2,
        detector,
        propagation,
        source_depth_m: Some(30.0),
        receiver_depth_m: Some(50.0),
        target_depth_m: Some(40.0),
    };
    (environment, sonar)
}

fn receiver(x: f64, y: f64) -> Receiver {
    Receiver {
        position: Vec2::new(x, y),
        heading_rad: 0.0,
        kind: ArrayKind::TowedLine,
    }
}

#[test]
fn tabulated_pd_is_within_0_01_of_the_exact_path_over_the_area() {
    // The paper's 10 x 10 km area with the source at (7, 6) km and receivers near it and
    // far from it.
    let area = auvnet_science::Area::new(0.0, 10_000.0, 0.0, 10_000.0).unwrap();
    let source = Vec2::new(7000.0, 6000.0);
    for (propagation, detector) in [
        (PropagationKind::Flux, Detector::Swerling1),
        (PropagationKind::Flux, Detector::Albersheim),
        (PropagationKind::Modes, Detector::Swerling1),
    ] {
        let (environment, sonar) = shelf_sonar(propagation, detector);
        let model = AcousticModel::for_area(&environment, &sonar, &area).unwrap();
        let mut worst: f64 = 0.0;
        for rx in [
            receiver(6500.0, 5500.0),
            receiver(7000.0, 6000.0),
            receiver(2000.0, 9000.0),
        ] {
            for i in 0..=50 {
                for j in 0..=50 {
                    let target = State::new(200.0 * i as f64, 0.0, 200.0 * j as f64, 0.0);
                    let fast = model.detection_probability(&target, &rx, source);
                    let exact = model.exact().detection_probability(&target, &rx, source);
                    assert!((0.0..=1.0).contains(&fast));
                    worst = worst.max((fast - exact).abs());
                }
            }
        }
        println!("{propagation:?} {detector:?}: worst |P_D fast - exact| = {worst:.2e}");
        assert!(worst < 0.01, "{propagation:?} {detector:?}: {worst}");
    }
}

#[test]
fn pd_falls_from_near_the_sonar_to_the_far_corner() {
    let (environment, mut sonar) = shelf_sonar(PropagationKind::Flux, Detector::Swerling1);
    let source = Vec2::new(7000.0, 6000.0);
    let rx = Vec2::new(6500.0, 5500.0);
    let near_target = Vec2::new(7000.0, 7500.0);
    let far_target = Vec2::new(1000.0, 500.0);
    let at = |sonar: &SonarConfig, target: Vec2| {
        let model = SonarModel::new(&environment, sonar).unwrap();
        let budget = model.budget(target, rx, source);
        println!("NL {} dB at {target:?}: {budget:?}", sonar.noise_level_db);
        budget.detection_probability
    };
    // At NL = 55 dB re 1 uPa^2/Hz the 3 kHz shelf sonar is noise-limited and still sees the
    // far corner (SRNR ~ 16 dB at 8 km); 15 dB more noise hides it.
    let (near, far) = (at(&sonar, near_target), at(&sonar, far_target));
    assert!(
        near > 0.99 && far > 0.5 && far < near,
        "near {near}, far {far}"
    );
    sonar.noise_level_db = 70.0;
    let (near, far) = (at(&sonar, near_target), at(&sonar, far_target));
    assert!(near > 0.9 && far < 0.1, "near {near}, far {far}");
}

proptest! {
    // No regression files: proptest looks for them beside a lib.rs or main.rs, which an
    // integration test does not have.
    #![proptest_config(ProptestConfig {
        failure_persistence: None,
        ..ProptestConfig::with_cases(64)
    })]

    #[test]
    fn tl_increases_with_range_beyond_the_near_field(
        near in 40.0..20_000.0f64, extra in 1.0..20_000.0f64,
        zs in 5.0..95.0f64, zr in 5.0..95.0f64,
        absorption in any::<bool>(),
    ) {
        let mut environment = SHELF_3K.environment();
        environment.volume_absorption = absorption;
        let guide = Waveguide::new(&environment, 3000.0).unwrap();
        // Beyond H / pi, where spherical spreading gives way to the flux integral.
        let r1 = near.max(100.0 / std::f64::consts::PI);
        let r2 = r1 + extra;
        for kind in [PropagationKind::Flux, PropagationKind::Modes] {
            let model = PropagationModel::new(kind, &guide).unwrap();
            let a = model.transmission_loss_db(r1, zs, zr);
            let b = model.transmission_loss_db(r2, zs, zr);
            prop_assert!(b > a, "{:?}: TL({}) = {} >= TL({}) = {}", kind, r1, a, r2, b);
        }
    }

    #[test]
    fn tabulated_pd_is_a_probability_and_zero_in_the_blast(
        tx in -2000.0..12_000.0f64, ty in -2000.0..12_000.0f64,
        px in 0.0..10_000.0f64, py in 0.0..10_000.0f64,
        modes in any::<bool>(),
    ) {
        let kind = if modes { PropagationKind::Modes } else { PropagationKind::Flux };
        let (environment, sonar) = shelf_sonar(kind, Detector::Swerling1);
        let model = model_for(kind, &environment, &sonar);
        let source = Vec2::new(7000.0, 6000.0);
        let target = Vec2::new(tx, ty);
        let rx = receiver(px, py);
        let p = model.detection_probability(&State::new(tx, 0.0, ty, 0.0), &rx, source);
        prop_assert!((0.0..=1.0).contains(&p));
        let blanked = (target - source).norm() + (target - rx.position).norm()
            < (rx.position - source).norm() + model.exact().blanking_distance_m();
        if blanked {
            prop_assert_eq!(p, 0.0);
        }
    }
}

/// One table per propagation kind for all proptest cases: building it is the expensive part.
fn model_for(
    kind: PropagationKind,
    environment: &EnvironmentConfig,
    sonar: &SonarConfig,
) -> &'static AcousticModel {
    use std::sync::OnceLock;
    static FLUX: OnceLock<AcousticModel> = OnceLock::new();
    static MODES: OnceLock<AcousticModel> = OnceLock::new();
    static PROFILE_FLUX: OnceLock<AcousticModel> = OnceLock::new();
    let cell = match kind {
        PropagationKind::Flux => &FLUX,
        PropagationKind::Modes => &MODES,
        PropagationKind::ProfileFlux => &PROFILE_FLUX,
    };
    cell.get_or_init(|| AcousticModel::new(environment, sonar, 20_000.0).unwrap())
}
