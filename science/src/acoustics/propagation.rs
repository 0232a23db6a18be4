//! The one interface to the propagation models: one-way intensity (and TL) against range
//! for given source and receiver depths, whichever model the scenario chose.

use serde::{Deserialize, Serialize};

use super::environment::Waveguide;
use super::flux::FluxModel;
use super::modes::PekerisModes;
use super::profile_modes::ProfileModes;
use crate::config::ConfigError;

/// Which propagation model a scenario uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PropagationKind {
    /// Harrison's energy flux: depth-averaged, closed in angle, cheap; the water at the
    /// profile's depth-mean sound speed.
    Flux,
    /// The same flux with Weston's ray invariants through the sound-speed profile (1/c^2
    /// linear between points): for a refracting sea where modes are too many.
    ProfileFlux,
    /// Normal modes, incoherent sum (the coherent one is phase-fragile at kHz): Pekeris
    /// modes when the water is isovelocity, the profile's modes otherwise.
    Modes,
}

/// One-way propagation, intensity re 1 m.
pub trait Propagation: Send + Sync {
    /// Intensity at horizontal `range_m` from a source at `source_depth_m` to a receiver at
    /// `receiver_depth_m` (models that average over depth ignore the depths).
    fn intensity(&self, range_m: f64, source_depth_m: f64, receiver_depth_m: f64) -> f64;

    /// Transmission loss, dB re 1 m.
    fn transmission_loss_db(
        &self,
        range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> f64 {
        -10.0
            * self
                .intensity(range_m, source_depth_m, receiver_depth_m)
                .log10()
    }
}

impl Propagation for FluxModel {
    fn intensity(&self, range_m: f64, _: f64, _: f64) -> f64 {
        FluxModel::intensity(self, range_m)
    }
}

impl Propagation for PekerisModes {
    fn intensity(&self, range_m: f64, source_depth_m: f64, receiver_depth_m: f64) -> f64 {
        self.incoherent_intensity(range_m, source_depth_m, receiver_depth_m)
    }
}

impl Propagation for ProfileModes {
    fn intensity(&self, range_m: f64, source_depth_m: f64, receiver_depth_m: f64) -> f64 {
        self.between(source_depth_m, receiver_depth_m)
            .incoherent_intensity(range_m)
    }
}

/// A propagation model chosen at run time.
#[derive(Debug, Clone, PartialEq)]
pub enum PropagationModel {
    Flux(FluxModel),
    /// The ray-invariant flux of the profile.
    ProfileFlux(FluxModel),
    /// Isovelocity water: the exact Pekeris modes.
    Modes(PekerisModes),
    /// A sound-speed profile: finite-difference modes.
    ProfileModes(ProfileModes),
}

impl PropagationModel {
    pub fn new(kind: PropagationKind, waveguide: &Waveguide) -> Result<Self, ConfigError> {
        Ok(match kind {
            PropagationKind::Flux => Self::Flux(FluxModel::new(waveguide)),
            PropagationKind::ProfileFlux => Self::ProfileFlux(FluxModel::refracting(waveguide)),
            PropagationKind::Modes if waveguide.column.is_isovelocity() => {
                Self::Modes(PekerisModes::new(waveguide)?)
            }
            PropagationKind::Modes => Self::ProfileModes(ProfileModes::new(
                &waveguide.column,
                &waveguide.bottom,
                waveguide.frequency_hz,
                waveguide.absorption_db_per_m,
            )?),
        })
    }

    pub fn kind(&self) -> PropagationKind {
        match self {
            Self::Flux(_) => PropagationKind::Flux,
            Self::ProfileFlux(_) => PropagationKind::ProfileFlux,
            Self::Modes(_) | Self::ProfileModes(_) => PropagationKind::Modes,
        }
    }
}

impl Propagation for PropagationModel {
    fn intensity(&self, range_m: f64, source_depth_m: f64, receiver_depth_m: f64) -> f64 {
        match self {
            Self::Flux(model) | Self::ProfileFlux(model) => {
                Propagation::intensity(model, range_m, source_depth_m, receiver_depth_m)
            }
            Self::Modes(model) => model.intensity(range_m, source_depth_m, receiver_depth_m),
            Self::ProfileModes(model) => {
                Propagation::intensity(model, range_m, source_depth_m, receiver_depth_m)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::shelf_environment;

    #[test]
    fn both_models_agree_on_the_shelf_at_3_khz() {
        // The incoherent mode sum and the flux integral describe the same energy.
        let env = shelf_environment(0.8, false);
        let guide = Waveguide::new(&env, 3000.0).unwrap();
        let flux = PropagationModel::new(PropagationKind::Flux, &guide).unwrap();
        let modes = PropagationModel::new(PropagationKind::Modes, &guide).unwrap();
        assert_eq!(modes.kind(), PropagationKind::Modes);
        for range in [1000.0, 5000.0, 10_000.0] {
            let a = flux.transmission_loss_db(range, 30.0, 50.0);
            let b = modes.transmission_loss_db(range, 30.0, 50.0);
            assert!((a - b).abs() < 0.5, "r {range}: flux {a} modes {b}");
        }
    }
}
