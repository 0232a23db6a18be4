//! The acoustic model of SPEC section 4: P_D(target, receiver, source) from the bistatic
//! signal-to-reverberation-plus-noise ratio of a sonar in a shallow-water waveguide.
//!
//! - [`environment`]: the scenario's environment table and the waveguide derived from it;
//! - [`reflection`]: the Rayleigh coefficient of the fluid half-space bottom;
//! - [`flux`]: Harrison's energy-flux propagation and reverberation kernel (the default);
//! - [`modes`]: Pekeris normal modes, validated against KRAKEN;
//! - [`propagation`]: the one interface over both;
//! - [`sonar`]: the sonar equation and P_D, evaluated exactly;
//! - [`table`]: the same P_D tabulated for the hot loops.
//!
//! [`AcousticModel`] is what a scenario builds: the exact model and its table, used as a
//! [`DetectionModel`] through the table.

pub mod environment;
pub mod flux;
pub mod modes;
pub mod propagation;
mod quadrature;
pub mod reflection;
pub mod sonar;
pub mod table;

pub use environment::{
    thorp_absorption_db_per_km, BottomConfig, EnvironmentConfig, SoundSpeedPoint, Waveguide,
};
pub use flux::FluxModel;
pub use modes::{Mode, ModeSum, PekerisModes};
pub use propagation::{Propagation, PropagationKind, PropagationModel};
pub use reflection::BottomReflection;
pub use sonar::{
    albersheim_detection_probability, swerling1_detection_probability, Detector, SonarBudget,
    SonarConfig, SonarModel,
};
pub use table::TabulatedDetection;

use crate::config::ConfigError;
use crate::detection::DetectionModel;
use crate::geometry::{Area, Vec2};
use crate::sensor::Receiver;
use crate::target::State;

/// How far beyond the area's diagonal [`AcousticModel::for_area`] tabulates.
const AREA_RANGE_MARGIN: f64 = 1.25;

/// The acoustic P_D of one scenario: the exact sonar model and its tables.
#[derive(Debug, Clone, PartialEq)]
pub struct AcousticModel {
    table: TabulatedDetection,
}

impl AcousticModel {
    /// Builds the model for legs up to `max_range_m`. Errors name `environment.<field>`,
    /// `sonar.<field>` or `max_range_m`.
    pub fn new(
        environment: &EnvironmentConfig,
        sonar: &SonarConfig,
        max_range_m: f64,
    ) -> Result<Self, ConfigError> {
        let exact = SonarModel::new(environment, sonar)?;
        Ok(Self {
            table: TabulatedDetection::new(exact, max_range_m)?,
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
        Self::new(
            environment,
            sonar,
            AREA_RANGE_MARGIN * area.width_m().hypot(area.height_m()),
        )
    }

    /// The exact path: integrals evaluated at every call.
    pub fn exact(&self) -> &SonarModel {
        self.table.exact()
    }

    /// The tabulated path (what [`DetectionModel`] uses).
    pub fn tabulated(&self) -> &TabulatedDetection {
        &self.table
    }
}

impl DetectionModel for AcousticModel {
    #[inline]
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        self.table.detection_probability_at(
            Vec2::new(target[0], target[2]),
            receiver.position,
            source,
        )
    }
}
