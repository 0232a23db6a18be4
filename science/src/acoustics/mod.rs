//! The acoustic model of SPEC section 4: P_D(target, receiver, source) from the bistatic
//! signal-to-reverberation-plus-noise ratio of a sonar in a shallow-water waveguide.
//!
//! - [`environment`]: the scenario's environment table and the waveguide derived from it;
//! - [`reflection`]: the Rayleigh coefficient of the fluid half-space bottom;
//! - [`flux`]: Harrison's energy-flux propagation and reverberation kernel (the default),
//!   at the mean sound speed or through the profile by Weston's ray invariants;
//! - [`modes`]: Pekeris normal modes, validated against KRAKEN;
//! - [`adiabatic`]: range dependence by adiabatic modes along a bathymetry;
//! - [`bathymetric`]: both legs of P_D along the scenario's bathymetry grid by adiabatic
//!   modes, tabulated by depth class;
//! - [`column`] and [`profile_modes`]: the water column of a sound-speed profile and its
//!   normal modes (finite differences with Richardson extrapolation, as KRAKEN);
//! - [`propagation`]: the one interface over both;
//! - [`sonar`]: the sonar equation and P_D, evaluated exactly;
//! - [`table`]: the same P_D tabulated for the hot loops.
//!
//! [`AcousticModel`] is what a scenario builds: the exact model and its table, used as a
//! [`DetectionModel`] through the table, and with `propagation = "modes"` over a
//! bathymetry grid the legs' intensities along that grid.

pub mod adiabatic;
pub mod bathymetric;
pub mod column;
pub mod environment;
pub mod flux;
pub mod modes;
pub mod profile_modes;
pub mod propagation;
mod quadrature;
pub mod reflection;
pub mod sonar;
pub mod table;

pub use adiabatic::{AdiabaticModes, DepthAlongRange};
pub use bathymetric::{BathymetricLegs, LegDepths, LegReference, DEPTH_CLASS_STEP_M};
pub use column::WaterColumn;
pub use environment::{
    thorp_absorption_db_per_km, BottomConfig, EnvironmentConfig, SoundSpeedPoint, Waveguide,
};
pub use flux::FluxModel;
pub use modes::{Mode, ModeSum, PekerisModes};
pub use profile_modes::{ProfileMode, ProfileModes};
pub use propagation::{Propagation, PropagationKind, PropagationModel};
pub use reflection::BottomReflection;
pub use sonar::{
    albersheim_detection_probability, swerling1_detection_probability, Detector, SonarBudget,
    SonarConfig, SonarModel,
};
pub use table::TabulatedDetection;

use crate::config::ConfigError;
use crate::detection::{DetectionModel, SourceLeg, SourceLegs};
use crate::geometry::{Area, Vec2};
use crate::sensor::Receiver;
use crate::target::State;
use crate::terrain::Bathymetry;

/// How far beyond the area's diagonal [`AcousticModel::for_area`] tabulates.
const AREA_RANGE_MARGIN: f64 = 1.25;

/// The acoustic P_D of one scenario: the exact sonar model and its tables.
#[derive(Debug, Clone, PartialEq)]
pub struct AcousticModel {
    table: TabulatedDetection,
    /// The legs along the bathymetry (modes over a grid), None for a range-only model.
    legs: Option<BathymetricLegs>,
}

impl AcousticModel {
    /// Builds the range-only model for legs up to `max_range_m`. Errors name
    /// `environment.<field>`, `sonar.<field>` or `max_range_m`.
    pub fn new(
        environment: &EnvironmentConfig,
        sonar: &SonarConfig,
        max_range_m: f64,
    ) -> Result<Self, ConfigError> {
        let exact = SonarModel::new(environment, sonar)?;
        Ok(Self {
            table: TabulatedDetection::new(exact, max_range_m)?,
            legs: None,
        })
    }

    /// The model for a scenario whose source, receivers and target stay inside `area`: no
    /// leg is longer than its diagonal. The table reaches a quarter beyond it, because the
    /// filter's predicted particles drift out of the area and legs past the table are
    /// computed exactly, a thousand times slower.
    pub fn for_area(
        environment: &EnvironmentConfig,
        sonar: &SonarConfig,
        area: &Area,
    ) -> Result<Self, ConfigError> {
        Self::new(environment, sonar, area_reach(area))
    }

    /// As [`Self::for_area`], and with `propagation = "modes"` over a `bathymetry` grid
    /// both legs follow the grid by adiabatic modes ([`bathymetric`]), depth classes every
    /// `class_step_m`; the flux models stay range-only (errors name `bathymetry.<field>`).
    pub fn for_scenario(
        environment: &EnvironmentConfig,
        sonar: &SonarConfig,
        area: &Area,
        bathymetry: Option<&Bathymetry>,
        source: Vec2,
        class_step_m: f64,
    ) -> Result<Self, ConfigError> {
        let mut model = Self::for_area(environment, sonar, area)?;
        if let (Some(grid), PropagationKind::Modes) = (bathymetry, sonar.propagation) {
            let guide = model.exact().waveguide();
            // validate() made the depths present for modes.
            let depths = LegDepths {
                source_m: sonar.source_depth_m.unwrap_or_default(),
                receiver_m: sonar.receiver_depth_m.unwrap_or_default(),
                target_m: sonar.target_depth_m.unwrap_or_default(),
            };
            let legs = BathymetricLegs::new(
                &environment.sound_speed_profile,
                &environment.bottom,
                sonar.frequency_hz,
                guide.absorption_db_per_m,
                depths,
                grid,
                source,
                model.table.max_range_m(),
                class_step_m,
            )
            .map_err(|e| e.within("bathymetry"))?;
            model.legs = Some(legs);
        }
        Ok(model)
    }

    /// The exact path: integrals evaluated at every call (range-only: the exact per-leg
    /// evaluation along a bathymetry is [`LegReference`]).
    pub fn exact(&self) -> &SonarModel {
        self.table.exact()
    }

    /// The tabulated path (what [`DetectionModel`] uses without a bathymetry).
    pub fn tabulated(&self) -> &TabulatedDetection {
        &self.table
    }

    /// The legs along the bathymetry, when the model has them.
    pub fn bathymetric(&self) -> Option<&BathymetricLegs> {
        self.legs.as_ref()
    }
}

/// How far the tables reach for an area: a quarter beyond its diagonal.
fn area_reach(area: &Area) -> f64 {
    AREA_RANGE_MARGIN * area.width_m().hypot(area.height_m())
}

impl DetectionModel for AcousticModel {
    #[inline]
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        let target = Vec2::new(target[0], target[2]);
        match &self.legs {
            None => self
                .table
                .detection_probability_at(target, receiver.position, source),
            Some(legs) => {
                self.table
                    .detection_probability_along(target, receiver.position, source, legs)
            }
        }
    }

    fn blanking_m(&self) -> f64 {
        self.table.blanking_m()
    }

    // Along a bathymetry the source leg's intensity depends on the grid under the leg, not
    // on its range alone, so the table's range-keyed source terms are not kept: each leg
    // goes back to the full evaluation and the planner and filter see the same P_D as the
    // world.
    #[inline]
    fn source_leg(&self, target: &State, source: Vec2) -> SourceLeg {
        match &self.legs {
            None => self.table.source_leg(target, source),
            Some(_) => SourceLeg::new(target, source),
        }
    }

    fn source_legs(&self, targets: &[State], source: Vec2) -> SourceLegs {
        match &self.legs {
            None => self.table.source_legs(targets, source),
            Some(_) => SourceLegs::from_targets(targets, source, |_| None),
        }
    }

    #[inline]
    fn detection_probability_with_leg(
        &self,
        leg: &SourceLeg,
        receiver: &Receiver,
        source: Vec2,
    ) -> f64 {
        match &self.legs {
            None => self
                .table
                .detection_probability_with_leg(leg, receiver, source),
            Some(_) => self.detection_probability(&leg.target, receiver, source),
        }
    }

    fn detection_probabilities(
        &self,
        legs: &SourceLegs,
        receiver: &Receiver,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        match &self.legs {
            None => self
                .table
                .detection_probabilities(legs, receiver, source, out),
            Some(_) => {
                out.clear();
                out.extend(
                    legs.targets()
                        .iter()
                        .map(|target| self.detection_probability(target, receiver, source)),
                );
            }
        }
    }
}

/// The shelf of SPEC section 4 (100 m of 1500 m/s water over sand, a 3 kHz sonar), shared
/// by the acoustic tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;

    /// The summer profile of `shared/reference/ssp/README.md`: a warm mixed layer over a
    /// thermocline.
    pub fn summer() -> Vec<SoundSpeedPoint> {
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

    /// The summer case's silty bottom.
    pub fn silt() -> BottomConfig {
        BottomConfig {
            sound_speed_m_s: 1600.0,
            density_g_cm3: 1.8,
            attenuation_db_per_wavelength: 0.5,
        }
    }

    pub fn sand(attenuation_db_per_wavelength: f64) -> BottomConfig {
        BottomConfig {
            sound_speed_m_s: 1650.0,
            density_g_cm3: 1.9,
            attenuation_db_per_wavelength,
        }
    }

    pub fn shelf_environment(
        attenuation_db_per_wavelength: f64,
        volume_absorption: bool,
    ) -> EnvironmentConfig {
        EnvironmentConfig::isovelocity(
            100.0,
            1500.0,
            sand(attenuation_db_per_wavelength),
            volume_absorption,
        )
    }

    /// Depths for the modes model (source 30 m, receiver 50 m, target 40 m); none for flux,
    /// which does not use them.
    pub fn shelf_sonar(propagation: PropagationKind, detector: Detector) -> SonarConfig {
        let depth = |d: f64| (propagation == PropagationKind::Modes).then_some(d);
        SonarConfig {
            frequency_hz: 3000.0,
            source_level_db: 205.0,
            bandwidth_hz: 500.0,
            pulse_length_s: 0.5,
            target_strength_db: 15.0,
            lambert_db: -27.0,
            noise_level_db: 55.0,
            array_gain_db: 10.0,
            receiver_beam_width_deg: 5.0,
            false_alarm_probability: 1e-4,
            direct_blast_guard_s: 0.1,
            detector,
            propagation,
            source_depth_m: depth(30.0),
            receiver_depth_m: depth(50.0),
            target_depth_m: depth(40.0),
        }
    }
}
