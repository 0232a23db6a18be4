//! The bistatic sonar equation (SPEC section 4): echo level, Lambert bottom reverberation
//! in the beam-limited bistatic resolution cell, band noise, the signal-to-reverberation-
//! plus-noise ratio, and the detection probability at a fixed false-alarm probability
//! (Swerling I, or Albersheim's equation), zero inside the direct-blast ellipse. This is
//! the exact path: every evaluation integrates the propagation afresh. The tables of
//! `table.rs` interpolate the same range functions for the filter's hot loop.

use serde::{Deserialize, Serialize};

use super::environment::{EnvironmentConfig, Waveguide};
use super::flux::FluxModel;
use super::modes::ModeSum;
use super::propagation::{PropagationKind, PropagationModel};
use crate::config::{finite, non_negative, positive, ConfigError};
use crate::detection::DetectionModel;
use crate::geometry::Vec2;
use crate::sensor::Receiver;
use crate::target::{position, State};

/// How the detection probability follows from the SRNR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Detector {
    /// A Rayleigh-fluctuating (Swerling I) target: P_D = P_FA^(1 / (1 + SRNR)).
    Swerling1,
    /// Albersheim's equation for one pulse on a steady target (fitted for
    /// 0.1 <= P_D <= 0.9 and 1e-7 <= P_FA <= 1e-3; extrapolated outside).
    Albersheim,
}

/// The sonar of a scenario: one source, receivers with line arrays, the target's echo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SonarConfig {
    /// Centre frequency, Hz.
    pub frequency_hz: f64,
    /// SL, dB re 1 uPa at 1 m.
    pub source_level_db: f64,
    /// B, Hz. The range resolution is c / (2 B) and the noise band B.
    pub bandwidth_hz: f64,
    /// Pulse length, s: the receiver is blanked while the direct blast lasts.
    pub pulse_length_s: f64,
    /// TS, dB.
    pub target_strength_db: f64,
    /// 10 log10 mu, Lambert's bottom scattering coefficient, dB.
    pub lambert_db: f64,
    /// NL, dB re 1 uPa^2 / Hz.
    pub noise_level_db: f64,
    /// AG, dB: the array's gain against isotropic noise.
    pub array_gain_db: f64,
    /// Phi_R, the receiver's beam width, degrees.
    pub receiver_beam_width_deg: f64,
    /// P_FA, in (0, 1).
    pub false_alarm_probability: f64,
    /// Extra blanking after the direct blast, s: no detection where the echo arrives
    /// within pulse_length_s + direct_blast_guard_s of the direct blast.
    pub direct_blast_guard_s: f64,
    pub detector: Detector,
    pub propagation: PropagationKind,
    /// Depths, metres, used by `propagation = "modes"` (required there, ignored by flux).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_depth_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub receiver_depth_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_depth_m: Option<f64>,
}

/// Lambert scattering cannot send back more than it receives: the power scattered into the
/// upper half-space is pi mu times the incident, so mu <= 1 / pi.
const LAMBERT_MAX_DB: f64 = -4.971_498_726_941_338;

impl SonarConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("frequency_hz", self.frequency_hz)?;
        finite("source_level_db", self.source_level_db)?;
        positive("bandwidth_hz", self.bandwidth_hz)?;
        positive("pulse_length_s", self.pulse_length_s)?;
        finite("target_strength_db", self.target_strength_db)?;
        finite("lambert_db", self.lambert_db)?;
        if self.lambert_db > LAMBERT_MAX_DB {
            return Err(ConfigError::new(
                "lambert_db",
                format!(
                    "must be at most 10 log10(1/pi) = {LAMBERT_MAX_DB:.2} dB (energy conservation), got {}",
                    self.lambert_db
                ),
            ));
        }
        finite("noise_level_db", self.noise_level_db)?;
        finite("array_gain_db", self.array_gain_db)?;
        positive("receiver_beam_width_deg", self.receiver_beam_width_deg)?;
        if self.receiver_beam_width_deg > 360.0 {
            return Err(ConfigError::new(
                "receiver_beam_width_deg",
                format!(
                    "must be at most 360 degrees, got {}",
                    self.receiver_beam_width_deg
                ),
            ));
        }
        let pfa = self.false_alarm_probability;
        if !(pfa > 0.0 && pfa < 1.0) {
            return Err(ConfigError::new(
                "false_alarm_probability",
                format!("must lie in the open interval (0, 1), got {pfa}"),
            ));
        }
        non_negative("direct_blast_guard_s", self.direct_blast_guard_s)?;
        for (field, depth) in self.depths() {
            match depth {
                Some(z) => positive(field, z)?,
                None if self.propagation == PropagationKind::Modes => {
                    return Err(ConfigError::new(
                        field,
                        "required when propagation = \"modes\"",
                    ))
                }
                None => {}
            }
        }
        Ok(())
    }

    fn depths(&self) -> [(&'static str, Option<f64>); 3] {
        [
            ("source_depth_m", self.source_depth_m),
            ("receiver_depth_m", self.receiver_depth_m),
            ("target_depth_m", self.target_depth_m),
        ]
    }
}

/// P_D = P_FA^(1 / (1 + SRNR)) for a Swerling I target and a square-law detector.
pub fn swerling1_detection_probability(false_alarm_probability: f64, srnr: f64) -> f64 {
    false_alarm_probability.powf(1.0 / (1.0 + srnr))
}

/// Albersheim's equation for one pulse, solved for P_D:
/// SNR_dB = 9.983 log10(A + 0.12 A B + 1.7 B), A = ln(0.62 / P_FA), B = ln(P_D / (1 - P_D)).
pub fn albersheim_detection_probability(false_alarm_probability: f64, srnr: f64) -> f64 {
    // 6.2 + 4.54 / sqrt(N + 0.44) with N = 1 pulse.
    let slope_db = 6.2 + 4.54 / 1.44f64.sqrt();
    let a = (0.62 / false_alarm_probability).ln();
    let z = srnr.max(0.0).powf(10.0 / slope_db);
    let b = (z - a) / (1.7 + 0.12 * a);
    1.0 / (1.0 + (-b).exp())
}

impl Detector {
    /// P_D from w = 1 / (1 + SRNR), the form in which the tables store it: w lies in [0, 1]
    /// whatever the SRNR.
    pub fn probability_from_weight(self, false_alarm_probability: f64, weight: f64) -> f64 {
        match self {
            Detector::Swerling1 => false_alarm_probability.powf(weight),
            Detector::Albersheim => {
                if weight <= 0.0 {
                    1.0
                } else {
                    albersheim_detection_probability(
                        false_alarm_probability,
                        (1.0 - weight) / weight,
                    )
                }
            }
        }
    }

    pub fn probability(self, false_alarm_probability: f64, srnr: f64) -> f64 {
        match self {
            Detector::Swerling1 => swerling1_detection_probability(false_alarm_probability, srnr),
            Detector::Albersheim => albersheim_detection_probability(false_alarm_probability, srnr),
        }
    }
}

/// The linear constants of the sonar equation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Levels {
    /// 10^((SL + TS) / 10).
    pub signal: f64,
    /// 2 * 10^((SL + 10 log mu) / 10) * (c / (2 B)) * Phi_R: the reverberation per unit
    /// of R_R K(r1) K(r2) / cos^2(beta / 2), doubled for the form of `inverse_snr_weight`.
    pub reverberation: f64,
    /// 10^((NL + 10 log B - AG) / 10).
    pub noise: f64,
}

/// w = 1 / (1 + SRNR) from the range functions of the two legs (t = r^2 I, kappa = r K, at
/// r1 = |x - s| and r2 = |x - p|) and dot = (s - x).(p - x). With
/// cos^2(beta / 2) = (r1 r2 + dot) / (2 r1 r2) and A = (c / 2B) r2 Phi_R / cos^2(beta / 2):
/// S = signal t1 t2 / (r1 r2)^2, R = reverberation r2 kappa1 kappa2 / (r1 r2 + dot), and
/// w = (R + N) / (R + N + S), here multiplied through to a single division.
#[inline(always)]
pub(crate) fn inverse_snr_weight(
    levels: &Levels,
    leg_source: (f64, f64),
    leg_receiver: (f64, f64),
    r1: f64,
    r2: f64,
    dot: f64,
) -> f64 {
    let (t1, k1) = leg_source;
    let (t2, k2) = leg_receiver;
    let p = r1 * r2;
    let d = p + dot;
    let interference = p * p * (levels.reverberation * r2 * k1 * k2 + levels.noise * d);
    interference / (interference + levels.signal * t1 * t2 * d)
}

/// Whether the echo from the target arrives while the receiver is blanked by the direct
/// blast: |x - s| + |x - p| < |p - s| + blanking, without the square root of the baseline.
#[inline(always)]
pub(crate) fn in_direct_blast(r1: f64, r2: f64, baseline_sq: f64, blanking_m: f64) -> bool {
    let excess = r1 + r2 - blanking_m;
    excess <= 0.0 || excess * excess < baseline_sq
}

/// Range functions of one leg, r^2 I(r) for the signal.
#[derive(Debug, Clone, PartialEq)]
enum LegModel {
    Flux,
    Modes {
        source_leg: ModeSum,
        receiver_leg: ModeSum,
    },
}

/// The two legs' mode sums: source to target and target to receiver (validate() made the
/// depths present for modes).
fn mode_legs(sonar: &SonarConfig, between: impl Fn(f64, f64) -> ModeSum) -> LegModel {
    let zs = sonar.source_depth_m.unwrap_or_default();
    let zr = sonar.receiver_depth_m.unwrap_or_default();
    let zt = sonar.target_depth_m.unwrap_or_default();
    LegModel::Modes {
        source_leg: between(zs, zt),
        receiver_leg: between(zt, zr),
    }
}

/// Every term of the sonar equation for one geometry, dB (linear where named).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SonarBudget {
    /// |x - s|, m.
    pub source_range_m: f64,
    /// |x - p|, m.
    pub receiver_range_m: f64,
    /// beta, the angle at the target between the source and the receiver, rad.
    pub bistatic_angle_rad: f64,
    pub transmission_loss_source_db: f64,
    pub transmission_loss_receiver_db: f64,
    /// EL = SL - TL1 - TL2 + TS.
    pub echo_level_db: f64,
    /// RL = SL + 10 log10(mu A K(r1) K(r2)).
    pub reverberation_level_db: f64,
    /// NL + 10 log10 B - AG.
    pub noise_db: f64,
    /// EL - 10 log10(10^(RL/10) + 10^(N/10)).
    pub srnr_db: f64,
    pub in_direct_blast: bool,
    pub detection_probability: f64,
}

/// The exact sonar model of one environment and sonar.
#[derive(Debug, Clone, PartialEq)]
pub struct SonarModel {
    config: SonarConfig,
    waveguide: Waveguide,
    propagation: PropagationModel,
    /// The reverberation kernel comes from the flux model whichever model carries the
    /// signal: it is an integral over bottom grazing angle, which the flux model has.
    flux: FluxModel,
    legs: LegModel,
    levels: Levels,
    blanking_m: f64,
}

impl SonarModel {
    /// Validates both tables; errors name `environment.<field>` or `sonar.<field>`.
    pub fn new(environment: &EnvironmentConfig, sonar: &SonarConfig) -> Result<Self, ConfigError> {
        sonar.validate().map_err(|e| e.within("sonar"))?;
        let waveguide =
            Waveguide::new(environment, sonar.frequency_hz).map_err(|e| e.within("environment"))?;
        for (field, depth) in sonar.depths() {
            if let Some(z) = depth {
                if z > waveguide.depth_m {
                    return Err(ConfigError::new(
                        field,
                        format!("{z} m is below the water depth ({} m)", waveguide.depth_m),
                    )
                    .within("sonar"));
                }
            }
        }
        let propagation =
            PropagationModel::new(sonar.propagation, &waveguide).map_err(|e| e.within("sonar"))?;
        let flux = match &propagation {
            PropagationModel::Flux(model) | PropagationModel::ProfileFlux(model) => model.clone(),
            PropagationModel::Modes(_) => FluxModel::new(&waveguide),
            // Through the same profile as the signal.
            PropagationModel::ProfileModes(_) => FluxModel::refracting(&waveguide),
        };
        let legs = match &propagation {
            PropagationModel::Flux(_) | PropagationModel::ProfileFlux(_) => LegModel::Flux,
            PropagationModel::Modes(modes) => mode_legs(sonar, |a, b| modes.between(a, b)),
            PropagationModel::ProfileModes(modes) => mode_legs(sonar, |a, b| modes.between(a, b)),
        };
        let db = |x: f64| 10f64.powf(0.1 * x);
        let c = waveguide.water_speed_m_s;
        let levels = Levels {
            signal: db(sonar.source_level_db + sonar.target_strength_db),
            reverberation: 2.0
                * db(sonar.source_level_db + sonar.lambert_db)
                * (c / (2.0 * sonar.bandwidth_hz))
                * sonar.receiver_beam_width_deg.to_radians(),
            noise: db(
                sonar.noise_level_db + 10.0 * sonar.bandwidth_hz.log10() - sonar.array_gain_db
            ),
        };
        Ok(Self {
            blanking_m: c * (sonar.pulse_length_s + sonar.direct_blast_guard_s),
            config: sonar.clone(),
            waveguide,
            propagation,
            flux,
            legs,
            levels,
        })
    }

    pub fn config(&self) -> &SonarConfig {
        &self.config
    }

    pub fn waveguide(&self) -> &Waveguide {
        &self.waveguide
    }

    pub fn propagation(&self) -> &PropagationModel {
        &self.propagation
    }

    pub fn flux(&self) -> &FluxModel {
        &self.flux
    }

    /// c (pulse length + guard): how much longer than the baseline the bistatic path must
    /// be for the echo to clear the direct blast, m.
    pub fn blanking_distance_m(&self) -> f64 {
        self.blanking_m
    }

    pub(crate) fn levels(&self) -> &Levels {
        &self.levels
    }

    /// (t, kappa) of the source leg at `range_m`: r^2 times the one-way intensity (the
    /// larger of the model's and spherical spreading) and r times K(r).
    pub(crate) fn source_leg(&self, range_m: f64) -> (f64, f64) {
        self.leg(range_m, true)
    }

    /// (t, kappa) of the receiver leg.
    pub(crate) fn receiver_leg(&self, range_m: f64) -> (f64, f64) {
        self.leg(range_m, false)
    }

    /// (t of the source leg, t of the receiver leg, kappa) at one range, for the tables.
    pub(crate) fn legs_at(&self, range_m: f64) -> (f64, f64, f64) {
        match &self.legs {
            LegModel::Flux => {
                let (t, kappa) = self.flux.scaled_intensity_and_kernel(range_m);
                (t, t, kappa)
            }
            LegModel::Modes { .. } => {
                let (t_source, kappa) = self.leg(range_m, true);
                (t_source, self.leg(range_m, false).0, kappa)
            }
        }
    }

    fn leg(&self, range_m: f64, source_side: bool) -> (f64, f64) {
        match &self.legs {
            LegModel::Flux => self.flux.scaled_intensity_and_kernel(range_m),
            LegModel::Modes {
                source_leg,
                receiver_leg,
            } => {
                let sum = if source_side {
                    source_leg
                } else {
                    receiver_leg
                };
                let spherical = self.waveguide.absorption_factor(range_m);
                let t = sum.scaled_incoherent_intensity(range_m).max(spherical);
                (t, self.flux.scaled_kernel(range_m))
            }
        }
    }

    /// The detection probability of a target at `target` for a receiver at `receiver` and
    /// the source at `source`.
    pub fn detection_probability_at(&self, target: Vec2, receiver: Vec2, source: Vec2) -> f64 {
        let u = source - target;
        let v = receiver - target;
        let (r1, r2) = (u.norm(), v.norm());
        if in_direct_blast(r1, r2, (receiver - source).norm_squared(), self.blanking_m) {
            return 0.0;
        }
        let w = inverse_snr_weight(
            &self.levels,
            self.source_leg(r1),
            self.receiver_leg(r2),
            r1,
            r2,
            u.dot(&v),
        );
        self.config
            .detector
            .probability_from_weight(self.config.false_alarm_probability, w)
    }

    /// P_D with the legs' r^2 I given (`source_intensity` at |x - s|, `receiver_intensity`
    /// at |x - p|), the reverberation kernel this model's: how an exact per-leg evaluation
    /// along a bathymetry becomes a P_D.
    pub fn detection_probability_with(
        &self,
        target: Vec2,
        receiver: Vec2,
        source: Vec2,
        source_intensity: f64,
        receiver_intensity: f64,
    ) -> f64 {
        let u = source - target;
        let v = receiver - target;
        let (r1, r2) = (u.norm(), v.norm());
        if in_direct_blast(r1, r2, (receiver - source).norm_squared(), self.blanking_m) {
            return 0.0;
        }
        let w = inverse_snr_weight(
            &self.levels,
            (source_intensity, self.flux.scaled_kernel(r1)),
            (receiver_intensity, self.flux.scaled_kernel(r2)),
            r1,
            r2,
            u.dot(&v),
        );
        self.config
            .detector
            .probability_from_weight(self.config.false_alarm_probability, w)
    }

    /// The bistatic reverberation level, dB re 1 uPa^2, for a cell at `source_range_m` from
    /// the source and `receiver_range_m` from the receiver, seen under bistatic angle
    /// `bistatic_angle_rad`; the cell's cross-range extent is the receiver's beam at the
    /// receiver range.
    pub fn reverberation_level_db(
        &self,
        source_range_m: f64,
        receiver_range_m: f64,
        bistatic_angle_rad: f64,
    ) -> f64 {
        let c = self.waveguide.water_speed_m_s;
        let cell = (c / (2.0 * self.config.bandwidth_hz))
            * receiver_range_m
            * self.config.receiver_beam_width_deg.to_radians()
            / (0.5 * bistatic_angle_rad).cos().powi(2);
        self.config.source_level_db
            + self.config.lambert_db
            + 10.0 * cell.log10()
            + self.reverberation_kernel_db(source_range_m, receiver_range_m)
    }

    /// 10 log10(K(r1) K(r2)): the two-way propagation of bottom reverberation, symmetric in
    /// its legs by reciprocity.
    pub fn reverberation_kernel_db(&self, source_range_m: f64, receiver_range_m: f64) -> f64 {
        10.0 * (self.flux.reverberation_kernel(source_range_m)
            * self.flux.reverberation_kernel(receiver_range_m))
        .log10()
    }

    /// Every term of the sonar equation, dB, at one geometry.
    pub fn budget(&self, target: Vec2, receiver: Vec2, source: Vec2) -> SonarBudget {
        let u = source - target;
        let v = receiver - target;
        let (r1, r2) = (u.norm(), v.norm());
        let beta = (u.dot(&v) / (r1 * r2)).clamp(-1.0, 1.0).acos();
        let tl = |t: f64, r: f64| -10.0 * (t / (r * r)).log10();
        let tl1 = tl(self.source_leg(r1).0, r1);
        let tl2 = tl(self.receiver_leg(r2).0, r2);
        let sonar = &self.config;
        let echo = sonar.source_level_db - tl1 - tl2 + sonar.target_strength_db;
        let reverberation = self.reverberation_level_db(r1, r2, beta);
        let noise = sonar.noise_level_db + 10.0 * sonar.bandwidth_hz.log10() - sonar.array_gain_db;
        let interference =
            10.0 * (10f64.powf(0.1 * reverberation) + 10f64.powf(0.1 * noise)).log10();
        let srnr_db = echo - interference;
        let blast = in_direct_blast(r1, r2, (receiver - source).norm_squared(), self.blanking_m);
        SonarBudget {
            source_range_m: r1,
            receiver_range_m: r2,
            bistatic_angle_rad: beta,
            transmission_loss_source_db: tl1,
            transmission_loss_receiver_db: tl2,
            echo_level_db: echo,
            reverberation_level_db: reverberation,
            noise_db: noise,
            srnr_db,
            in_direct_blast: blast,
            detection_probability: if blast {
                0.0
            } else {
                sonar
                    .detector
                    .probability(sonar.false_alarm_probability, 10f64.powf(0.1 * srnr_db))
            },
        }
    }
}

impl DetectionModel for SonarModel {
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        self.detection_probability_at(position(target), receiver.position, source)
    }

    fn blanking_m(&self) -> f64 {
        self.blanking_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::{shelf_environment, shelf_sonar};
    use proptest::prelude::*;

    fn environment() -> EnvironmentConfig {
        shelf_environment(0.8, true)
    }

    fn sonar() -> SonarConfig {
        shelf_sonar(PropagationKind::Flux, Detector::Swerling1)
    }

    fn modes_sonar() -> SonarConfig {
        SonarConfig {
            propagation: PropagationKind::Modes,
            source_depth_m: Some(30.0),
            receiver_depth_m: Some(50.0),
            target_depth_m: Some(40.0),
            ..sonar()
        }
    }

    #[test]
    fn invalid_sonars_name_the_field() {
        let env = environment();
        let check = |edit: &dyn Fn(&mut SonarConfig), field: &str| {
            let mut s = sonar();
            edit(&mut s);
            let err = SonarModel::new(&env, &s).unwrap_err();
            assert_eq!(err.field, field, "{err}");
        };
        check(
            &|s| s.false_alarm_probability = 1.0,
            "sonar.false_alarm_probability",
        );
        check(
            &|s| s.false_alarm_probability = 0.0,
            "sonar.false_alarm_probability",
        );
        check(&|s| s.bandwidth_hz = -1.0, "sonar.bandwidth_hz");
        check(&|s| s.pulse_length_s = 0.0, "sonar.pulse_length_s");
        check(&|s| s.lambert_db = -3.0, "sonar.lambert_db");
        check(
            &|s| s.receiver_beam_width_deg = 400.0,
            "sonar.receiver_beam_width_deg",
        );
        check(
            &|s| s.direct_blast_guard_s = -0.1,
            "sonar.direct_blast_guard_s",
        );
        check(&|s| s.source_level_db = f64::NAN, "sonar.source_level_db");
        check(
            &|s| {
                *s = modes_sonar();
                s.target_depth_m = None;
            },
            "sonar.target_depth_m",
        );
        check(
            &|s| {
                *s = modes_sonar();
                s.receiver_depth_m = Some(150.0);
            },
            "sonar.receiver_depth_m",
        );
        check(
            &|s| {
                *s = modes_sonar();
                s.source_depth_m = Some(-1.0);
            },
            "sonar.source_depth_m",
        );
        let mut shallow = environment();
        shallow.water_depth_m = -1.0;
        assert_eq!(
            SonarModel::new(&shallow, &sonar()).unwrap_err().field,
            "environment.water_depth_m"
        );
    }

    #[test]
    fn detectors_meet_their_definitions() {
        let pfa = 1e-4;
        assert!((swerling1_detection_probability(pfa, 0.0) - pfa).abs() < 1e-18);
        assert!((swerling1_detection_probability(pfa, 1e9) - 1.0).abs() < 1e-8);
        // Albersheim: 13.1 dB for P_D = 0.9 at P_FA = 1e-6 (one pulse, the textbook case).
        let snr = 10f64.powf(1.31);
        assert!((albersheim_detection_probability(1e-6, snr) - 0.9).abs() < 0.01);
        for detector in [Detector::Swerling1, Detector::Albersheim] {
            for srnr in [0.0, 0.3, 3.0, 30.0, 300.0] {
                let w = 1.0 / (1.0 + srnr);
                let a = detector.probability(pfa, srnr);
                let b = detector.probability_from_weight(pfa, w);
                assert!((a - b).abs() < 1e-12);
            }
            assert_eq!(detector.probability_from_weight(pfa, 0.0), 1.0);
        }
    }

    #[test]
    fn budget_agrees_with_the_fast_formula() {
        for config in [sonar(), modes_sonar()] {
            let model = SonarModel::new(&environment(), &config).unwrap();
            let source = Vec2::new(0.0, 0.0);
            let receiver = Vec2::new(1500.0, 800.0);
            for target in [
                Vec2::new(3000.0, -2000.0),
                Vec2::new(-800.0, 400.0),
                Vec2::new(9000.0, 7000.0),
            ] {
                let budget = model.budget(target, receiver, source);
                let p = model.detection_probability_at(target, receiver, source);
                assert!(!budget.in_direct_blast);
                assert!(
                    (budget.detection_probability - p).abs() < 1e-9,
                    "{budget:?} vs {p}"
                );
            }
        }
    }

    #[test]
    fn direct_blast_zone_is_the_blanked_ellipse() {
        let model = SonarModel::new(&environment(), &sonar()).unwrap();
        let blank = model.blanking_distance_m();
        assert!((blank - 1500.0 * 0.6).abs() < 1e-9);
        let source = Vec2::new(0.0, 0.0);
        let receiver = Vec2::new(4000.0, 0.0);
        // On the baseline, and just inside the ellipse's minor semi-axis.
        let b_minor = ((0.5 * (4000.0 + blank)).powi(2) - 2000.0f64.powi(2)).sqrt();
        for target in [
            Vec2::new(2000.0, 0.0),
            Vec2::new(2000.0, 0.99 * b_minor),
            source,
            receiver,
        ] {
            assert_eq!(
                model.detection_probability_at(target, receiver, source),
                0.0
            );
            assert!(model.budget(target, receiver, source).in_direct_blast);
        }
        assert!(
            model.detection_probability_at(Vec2::new(2000.0, 1.01 * b_minor), receiver, source)
                > 0.0
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn pd_is_a_probability_monotone_in_noise_and_source_level(
            tx in -12_000.0..12_000.0f64, ty in -12_000.0..12_000.0f64,
            px in -3000.0..3000.0f64, py in -3000.0..3000.0f64,
            d_noise in 0.0..20.0f64, d_source in 0.0..20.0f64,
            albersheim in any::<bool>(),
        ) {
            let env = environment();
            let mut base = sonar();
            if albersheim {
                base.detector = Detector::Albersheim;
            }
            let target = Vec2::new(tx, ty);
            let receiver = Vec2::new(px, py);
            let source = Vec2::new(0.0, 0.0);
            let pd = |s: &SonarConfig| SonarModel::new(&env, s).unwrap().detection_probability_at(target, receiver, source);
            let p0 = pd(&base);
            prop_assert!((0.0..=1.0).contains(&p0));
            let noisier = SonarConfig { noise_level_db: base.noise_level_db + d_noise, ..base.clone() };
            let louder = SonarConfig { source_level_db: base.source_level_db + d_source, ..base.clone() };
            let p_noisy = pd(&noisier);
            let p_loud = pd(&louder);
            prop_assert!((0.0..=1.0).contains(&p_noisy) && (0.0..=1.0).contains(&p_loud));
            prop_assert!(p_noisy <= p0 + 1e-12, "noise +{} dB: {} -> {}", d_noise, p0, p_noisy);
            prop_assert!(p_loud >= p0 - 1e-12, "source +{} dB: {} -> {}", d_source, p0, p_loud);
        }

        #[test]
        fn reverberation_is_reciprocal(
            r1 in 50.0..20_000.0f64, r2 in 50.0..20_000.0f64, beta in 0.0..3.0f64,
        ) {
            let model = SonarModel::new(&environment(), &sonar()).unwrap();
            // Swapping source and receiver leaves the two-way propagation unchanged...
            let k = model.reverberation_kernel_db(r1, r2);
            prop_assert!((k - model.reverberation_kernel_db(r2, r1)).abs() < 1e-9);
            // ...and the whole level too once the beam goes with the element that has it:
            // the cell is set by the beamed element's range.
            let forward = model.reverberation_level_db(r1, r2, beta);
            let swapped = model.reverberation_level_db(r2, r1, beta) - 10.0 * (r1 / r2).log10();
            prop_assert!((forward - swapped).abs() < 1e-9);
        }

        #[test]
        fn pd_vanishes_in_the_direct_blast_zone(
            sx in -5000.0..5000.0f64, sy in -5000.0..5000.0f64,
            px in -5000.0..5000.0f64, py in -5000.0..5000.0f64,
            along in 0.0..1.0f64, across in -1.0..1.0f64,
        ) {
            let model = SonarModel::new(&environment(), &sonar()).unwrap();
            let source = Vec2::new(sx, sy);
            let receiver = Vec2::new(px, py);
            // A point of the ellipse |x-s| + |x-p| = L + blank, pulled inside.
            let baseline = receiver - source;
            let l = baseline.norm();
            let a = 0.5 * (l + model.blanking_distance_m());
            let b = (a * a - 0.25 * l * l).sqrt();
            let axis = if l > 0.0 { baseline / l } else { Vec2::new(1.0, 0.0) };
            let normal = Vec2::new(-axis.y, axis.x);
            let centre = 0.5 * (source + receiver);
            let u = 2.0 * along - 1.0;
            let v = across * (1.0 - u * u).sqrt();
            let target = centre + axis * (0.999 * a * u) + normal * (0.999 * b * v);
            prop_assert_eq!(model.detection_probability_at(target, receiver, source), 0.0);
        }
    }
}
