//! Validation errors for configuration structs: every error names the field at fault (a
//! dotted path such as `target.survival_probability`) and the reason, so that a bad scenario
//! file fails at start with a message a user can act on.

use thiserror::Error;

/// A configuration value that the models cannot work with.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the offending field, e.g. `sensor.noise.sigma_range_m`.
    pub field: String,
    /// Why the value is rejected, with the value itself where it helps.
    pub reason: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Prefixes the field path with the name of the enclosing table.
    pub fn within(mut self, parent: &str) -> Self {
        self.field = format!("{parent}.{}", self.field);
        self
    }
}

/// Checks shared by the config structs. Each returns the error for `field` when the check fails.
pub(crate) fn positive(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be a finite number > 0, got {value}"),
        ))
    }
}

/// A positive number no larger than `max`: the bound keeps the clock, the figures and the
/// acoustic tables' arithmetic within range (`what` says what the bound means).
pub(crate) fn positive_at_most(
    field: &str,
    value: f64,
    max: f64,
    what: &str,
) -> Result<(), ConfigError> {
    positive(field, value)?;
    if value > max {
        return Err(ConfigError::new(
            field,
            format!("must be at most {max} ({what}), got {value}"),
        ));
    }
    Ok(())
}

/// The fastest any vehicle of a scenario may go, m/s.
pub const MAX_SPEED_MPS: f64 = 50.0;

/// The longest scan period, s.
pub const MAX_SCAN_PERIOD_S: f64 = 86_400.0;

pub(crate) fn non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be a finite number >= 0, got {value}"),
        ))
    }
}

pub(crate) fn probability(field: &str, value: f64) -> Result<(), ConfigError> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be a probability in [0, 1], got {value}"),
        ))
    }
}

pub(crate) fn finite(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be finite, got {value}"),
        ))
    }
}
