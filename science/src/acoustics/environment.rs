//! The ocean as the acoustic models see it: the scenario's environment table (water depth,
//! sound-speed profile, a fluid half-space bottom, whether sea water absorbs), its
//! validation, and the [`Waveguide`] derived from it at one frequency: an isovelocity
//! layer at the depth-mean sound speed over the bottom, with Thorp's volume absorption.

use serde::{Deserialize, Serialize};

use super::column::WaterColumn;
use crate::config::{non_negative, positive, ConfigError};

/// Density of the water column, g/cm^3. The bottom density is given relative to it, as in
/// KRAKEN and the Pekeris reference numbers: only the ratio enters the reflection
/// coefficient and the mode functions.
pub const WATER_DENSITY_G_CM3: f64 = 1.0;

/// One point of a sound-speed profile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SoundSpeedPoint {
    pub depth_m: f64,
    pub speed_m_s: f64,
}

/// A fluid half-space bottom.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BottomConfig {
    /// Compressional sound speed, m/s.
    pub sound_speed_m_s: f64,
    /// Density, g/cm^3 (water is 1).
    pub density_g_cm3: f64,
    /// Compressional attenuation, dB per wavelength.
    pub attenuation_db_per_wavelength: f64,
}

impl BottomConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("sound_speed_m_s", self.sound_speed_m_s)?;
        positive("density_g_cm3", self.density_g_cm3)?;
        non_negative(
            "attenuation_db_per_wavelength",
            self.attenuation_db_per_wavelength,
        )?;
        Ok(())
    }
}

/// The acoustic environment of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvironmentConfig {
    /// Water depth H, metres.
    pub water_depth_m: f64,
    /// Sound speed against depth, depths increasing, constant above the first point and
    /// below the last. The flux model over a flat bottom uses its depth mean over [0, H]
    /// (c linear between points); the profile normal modes use it with 1/c^2 linear
    /// between points, as KRAKEN's `N` option.
    pub sound_speed_profile: Vec<SoundSpeedPoint>,
    pub bottom: BottomConfig,
    /// Whether sea water absorbs (Thorp's formula at the sonar frequency).
    pub volume_absorption: bool,
}

impl EnvironmentConfig {
    /// An isovelocity environment: one sound speed over the whole water column.
    pub fn isovelocity(
        water_depth_m: f64,
        sound_speed_m_s: f64,
        bottom: BottomConfig,
        volume_absorption: bool,
    ) -> Self {
        Self {
            water_depth_m,
            sound_speed_profile: vec![SoundSpeedPoint {
                depth_m: 0.0,
                speed_m_s: sound_speed_m_s,
            }],
            bottom,
            volume_absorption,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("water_depth_m", self.water_depth_m)?;
        if self.sound_speed_profile.is_empty() {
            return Err(ConfigError::new(
                "sound_speed_profile",
                "needs at least one (depth_m, speed_m_s) point",
            ));
        }
        let mut previous_depth = f64::NEG_INFINITY;
        for (i, point) in self.sound_speed_profile.iter().enumerate() {
            let within = |e: ConfigError| e.within(&format!("sound_speed_profile[{i}]"));
            non_negative("depth_m", point.depth_m).map_err(within)?;
            positive("speed_m_s", point.speed_m_s).map_err(within)?;
            if point.depth_m > self.water_depth_m {
                return Err(within(ConfigError::new(
                    "depth_m",
                    format!(
                        "{} m is below the water depth ({} m)",
                        point.depth_m, self.water_depth_m
                    ),
                )));
            }
            if point.depth_m <= previous_depth {
                return Err(within(ConfigError::new(
                    "depth_m",
                    format!(
                        "depths must increase down the profile ({} m follows {} m)",
                        point.depth_m, previous_depth
                    ),
                )));
            }
            previous_depth = point.depth_m;
        }
        self.bottom.validate().map_err(|e| e.within("bottom"))?;
        let water = self.mean_sound_speed_m_s();
        if self.bottom.sound_speed_m_s <= water {
            return Err(ConfigError::new(
                "bottom.sound_speed_m_s",
                format!(
                    "must exceed the depth-mean water sound speed ({water:.2} m/s) for the \
                     bottom to have a critical angle, got {}",
                    self.bottom.sound_speed_m_s
                ),
            ));
        }
        Ok(())
    }

    /// The depth mean of the profile over [0, H] (trapezoids between the points, constant
    /// beyond the ends). Assumes a validated profile.
    pub fn mean_sound_speed_m_s(&self) -> f64 {
        let h = self.water_depth_m;
        let points = &self.sound_speed_profile;
        let first = points[0];
        let last = points[points.len() - 1];
        let mut integral = first.speed_m_s * first.depth_m;
        for pair in points.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            integral += 0.5 * (a.speed_m_s + b.speed_m_s) * (b.depth_m - a.depth_m);
        }
        integral += last.speed_m_s * (h - last.depth_m);
        integral / h
    }
}

/// Thorp's volume absorption of sea water, dB/km, for a frequency in Hz (the formula
/// takes kHz): boric-acid and magnesium-sulphate relaxations, viscosity, and a floor.
pub fn thorp_absorption_db_per_km(frequency_hz: f64) -> f64 {
    let f2 = (frequency_hz * 1e-3).powi(2);
    0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003
}

/// The environment at one frequency, as the propagation models use it.
#[derive(Debug, Clone, PartialEq)]
pub struct Waveguide {
    pub depth_m: f64,
    /// The depth-mean water sound speed, m/s.
    pub water_speed_m_s: f64,
    pub bottom: BottomConfig,
    pub frequency_hz: f64,
    /// Volume absorption, dB/m (zero when the environment turns it off).
    pub absorption_db_per_m: f64,
    /// The profile's water column (1/c^2 linear between points) for the refracting models.
    pub column: WaterColumn,
}

impl Waveguide {
    /// Validates `environment` and `frequency_hz` (error paths relative to the environment
    /// table, and `frequency_hz` for the frequency).
    pub fn new(environment: &EnvironmentConfig, frequency_hz: f64) -> Result<Self, ConfigError> {
        environment.validate()?;
        positive("frequency_hz", frequency_hz)?;
        let absorption_db_per_m = if environment.volume_absorption {
            thorp_absorption_db_per_km(frequency_hz) * 1e-3
        } else {
            0.0
        };
        Ok(Self {
            depth_m: environment.water_depth_m,
            water_speed_m_s: environment.mean_sound_speed_m_s(),
            bottom: environment.bottom,
            frequency_hz,
            absorption_db_per_m,
            column: WaterColumn::new(&environment.sound_speed_profile, environment.water_depth_m),
        })
    }

    /// The factor by which volume absorption reduces intensity over `range_m`.
    #[inline]
    pub fn absorption_factor(&self, range_m: f64) -> f64 {
        10f64.powf(-0.1 * self.absorption_db_per_m * range_m)
    }

    /// Angular frequency, rad/s.
    pub fn angular_frequency(&self) -> f64 {
        std::f64::consts::TAU * self.frequency_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sand() -> BottomConfig {
        BottomConfig {
            sound_speed_m_s: 1650.0,
            density_g_cm3: 1.9,
            attenuation_db_per_wavelength: 0.8,
        }
    }

    #[test]
    fn mean_of_a_profile_weights_by_depth() {
        let env = EnvironmentConfig {
            water_depth_m: 100.0,
            sound_speed_profile: vec![
                SoundSpeedPoint {
                    depth_m: 10.0,
                    speed_m_s: 1520.0,
                },
                SoundSpeedPoint {
                    depth_m: 50.0,
                    speed_m_s: 1500.0,
                },
            ],
            bottom: sand(),
            volume_absorption: false,
        };
        env.validate().unwrap();
        // 10 m at 1520, 40 m averaging 1510, 50 m at 1500.
        let expected = (10.0 * 1520.0 + 40.0 * 1510.0 + 50.0 * 1500.0) / 100.0;
        assert!((env.mean_sound_speed_m_s() - expected).abs() < 1e-9);
        let iso = EnvironmentConfig::isovelocity(80.0, 1490.0, sand(), false);
        assert_eq!(iso.mean_sound_speed_m_s(), 1490.0);
    }

    #[test]
    fn invalid_environments_name_the_field() {
        let mut env = EnvironmentConfig::isovelocity(-5.0, 1500.0, sand(), false);
        assert_eq!(env.validate().unwrap_err().field, "water_depth_m");
        env.water_depth_m = 100.0;
        env.bottom.sound_speed_m_s = 1450.0;
        let err = env.validate().unwrap_err();
        assert_eq!(err.field, "bottom.sound_speed_m_s");
        assert!(err.reason.contains("critical angle"), "{err}");
        env.bottom = sand();
        env.bottom.density_g_cm3 = 0.0;
        assert_eq!(env.validate().unwrap_err().field, "bottom.density_g_cm3");
        env.bottom = sand();
        env.bottom.attenuation_db_per_wavelength = -0.1;
        assert_eq!(
            env.validate().unwrap_err().field,
            "bottom.attenuation_db_per_wavelength"
        );
        env.bottom = sand();
        env.sound_speed_profile.push(SoundSpeedPoint {
            depth_m: 0.0,
            speed_m_s: 1500.0,
        });
        assert_eq!(
            env.validate().unwrap_err().field,
            "sound_speed_profile[1].depth_m"
        );
        env.sound_speed_profile[1].depth_m = 120.0;
        assert_eq!(
            env.validate().unwrap_err().field,
            "sound_speed_profile[1].depth_m"
        );
        env.sound_speed_profile[1] = SoundSpeedPoint {
            depth_m: 50.0,
            speed_m_s: -1.0,
        };
        assert_eq!(
            env.validate().unwrap_err().field,
            "sound_speed_profile[1].speed_m_s"
        );
        env.sound_speed_profile.clear();
        assert_eq!(env.validate().unwrap_err().field, "sound_speed_profile");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let text = r#"{"water_depth_m": 100, "sound_speed_profile": [{"depth_m": 0, "speed_m_s": 1500}],
            "bottom": {"sound_speed_m_s": 1650, "density_g_cm3": 1.9, "attenuation_db_per_wavelength": 0.8},
            "volume_absorption": true, "salinity": 38}"#;
        let err = serde_json::from_str::<EnvironmentConfig>(text).unwrap_err();
        assert!(err.to_string().contains("salinity"), "{err}");
    }

    #[test]
    fn thorp_matches_textbook_values() {
        // About 0.2 dB/km at 3 kHz and 1 dB/km near 10 kHz.
        assert!((thorp_absorption_db_per_km(3000.0) - 0.2009).abs() < 1e-3);
        assert!((thorp_absorption_db_per_km(10_000.0) - 1.18).abs() < 0.02);
        let guide = Waveguide::new(
            &EnvironmentConfig::isovelocity(100.0, 1500.0, sand(), true),
            3000.0,
        )
        .unwrap();
        assert!((guide.absorption_factor(10_000.0) - 10f64.powf(-0.2009)).abs() < 1e-3);
        let err = Waveguide::new(
            &EnvironmentConfig::isovelocity(100.0, 1500.0, sand(), true),
            0.0,
        )
        .unwrap_err();
        assert_eq!(err.field, "frequency_hz");
    }
}
