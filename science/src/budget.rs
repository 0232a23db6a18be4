//! What a run of a scenario will cost before it starts: an estimate of the peak memory of
//! the process that holds the most of it (the in-process engine, which holds every replica;
//! an AUV node holds one), checked at load against the scenario's ceiling
//! (`limits.memory_mb`), so that an absurd setting is refused with the setting to lower
//! instead of aborting the process on an allocation it cannot make.
//!
//! The estimate counts what grows with the settings (particles, births, replicas and their
//! out-of-sequence copies, the planner's predicted density and arcs, the precomputed truth,
//! the records, contacts and snapshots) in f64, which cannot overflow: a value too large to
//! count comes out as infinity and is refused like any other. Fixed costs (the acoustic
//! tables, at most a few tens of MB; code, runtime) are left out, so the estimate is a lower
//! bound of the real peak to within them.

use serde::{Deserialize, Serialize};

use crate::config::ConfigError;
use crate::scenario::Scenario;

/// The ceilings a scenario is checked against at load.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// The largest estimated peak memory of a run, MB (10^6 bytes).
    #[serde(default = "default_memory_mb")]
    pub memory_mb: f64,
}

/// 8 GB: a laptop's worth, far above what the default scenario needs (about 60 MB).
fn default_memory_mb() -> f64 {
    8000.0
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            memory_mb: default_memory_mb(),
        }
    }
}

/// Bytes of one particle's state (four f64).
const STATE_BYTES: f64 = 32.0;
/// Bytes per particle of a filter beyond its state: weight (8), likelihood ratio (16), and
/// the resampler's buffer (32, for the N survivors).
const FILTER_EXTRA_BYTES: f64 = 24.0;
/// Bytes of one contact (range and bearing) in memory, and in the records and CSV text.
const CONTACT_BYTES: f64 = 16.0 + 40.0;
/// Bytes of one AUV's row of one scan in the records (estimate, covariance, pose) and in the
/// CSV text.
const ROW_BYTES: f64 = 400.0 + 250.0;
/// Bytes of one scan of truth.
const TRUTH_BYTES: f64 = 40.0;
/// Bytes of one pose (x, y, heading).
const POSE_BYTES: f64 = 24.0;
/// Particle positions kept per snapshot (see `engine::snapshot`), 16 bytes each.
const SNAPSHOT_BYTES: f64 = 2000.0 * 16.0;

/// One part of the estimate: what it is, the settings that make it, and its bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Cost {
    pub what: &'static str,
    /// The settings to lower to shrink it.
    pub settings: &'static str,
    pub bytes: f64,
}

/// The estimated peak memory of a run, by part.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryEstimate {
    pub parts: Vec<Cost>,
}

impl MemoryEstimate {
    pub fn total_bytes(&self) -> f64 {
        self.parts.iter().map(|c| c.bytes).sum()
    }

    /// The largest part.
    pub fn largest(&self) -> Option<&Cost> {
        self.parts.iter().max_by(|a, b| a.bytes.total_cmp(&b.bytes))
    }
}

impl Scenario {
    /// The estimated peak memory of running this scenario in one process.
    pub fn memory_estimate(&self) -> MemoryEstimate {
        let fleet = self.auvs.len() as f64;
        let n = self.filter.particles as f64;
        let b = self.filter.births as f64;
        let depth = self
            .link
            .as_ref()
            .map_or(0, |l| l.replay_depth())
            .min(u32::MAX as u64) as f64;
        let scans = self.scans as f64;
        let filter_bytes = (n + b) * (STATE_BYTES + FILTER_EXTRA_BYTES) + n * STATE_BYTES;
        let horizon = self
            .planner
            .cnet_horizon_scans
            .max(self.planner.cmnet_horizon_scans) as f64;
        let planning = self.planner.planning_particles as f64;
        let arcs = (self.planner.speeds_mps.len() * self.planner.heading_changes_deg.len()) as f64;
        let window = self.planner.admissible_scans() as f64;
        // Contacts per receiver and scan: the clutter's mean, its spread, and the target's.
        let lambda = self.sensor.clutter.mean_count;
        let contacts = lambda + 6.0 * lambda.sqrt() + 1.0;
        let parts = vec![
            Cost {
                what: "the replicas' particle filters",
                settings: "filter.particles, filter.births or fleet.size",
                bytes: fleet * filter_bytes,
            },
            Cost {
                what: "the copies kept for out-of-sequence re-runs",
                settings: "link.out_of_sequence_depth, filter.particles or fleet.size",
                bytes: fleet * depth * filter_bytes,
            },
            Cost {
                what: "the planner's predicted density",
                settings: "planner.planning_particles or planner.cnet_horizon_scans",
                // States, and the others' miss probabilities of coordinated planning.
                bytes: horizon * planning * (STATE_BYTES + 8.0),
            },
            Cost {
                what: "the planner's candidate arcs",
                settings: "planner.heading_changes_deg, planner.speeds_mps or planner.admissible_window_scans",
                bytes: arcs * window * POSE_BYTES,
            },
            Cost {
                what: "the precomputed truth",
                settings: "scans",
                bytes: scans * TRUTH_BYTES,
            },
            Cost {
                what: "the per-scan records",
                settings: "scans or fleet.size",
                bytes: scans * fleet * ROW_BYTES,
            },
            Cost {
                what: "the contacts of the whole run",
                settings: "sensor.clutter.mean_count, scans or fleet.size",
                bytes: scans * fleet * contacts * CONTACT_BYTES,
            },
            Cost {
                what: "the particle snapshots",
                settings: "report.snapshot_scans",
                bytes: self.report.snapshot_scans.len() as f64 * fleet * SNAPSHOT_BYTES,
            },
        ];
        MemoryEstimate { parts }
    }

    /// Refuses a scenario whose estimated peak memory is above `limits.memory_mb`, naming
    /// the settings behind its largest part.
    pub fn check_memory(&self) -> Result<(), ConfigError> {
        let estimate = self.memory_estimate();
        let total = estimate.total_bytes();
        let limit = self.limits.memory_mb * 1e6;
        if total <= limit {
            return Ok(());
        }
        let largest = estimate.largest().expect("the estimate has parts").clone();
        Err(ConfigError::new(
            "limits.memory_mb",
            format!(
                "the run needs about {} (the limit is {} MB): {} take {}; lower {}, or raise limits.memory_mb",
                megabytes(total),
                self.limits.memory_mb,
                largest.what,
                megabytes(largest.bytes),
                largest.settings
            ),
        ))
    }
}

fn megabytes(bytes: f64) -> String {
    if bytes.is_finite() {
        format!("{:.0} MB", bytes / 1e6)
    } else {
        "more memory than can be counted".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(overrides: &[(&str, &str)]) -> Result<Scenario, String> {
        Scenario::default_collab13(overrides).map_err(|e| e.to_string())
    }

    #[test]
    fn the_default_scenario_fits_in_well_under_a_hundred_megabytes() {
        let s = scenario(&[]).unwrap();
        let total = s.memory_estimate().total_bytes();
        assert!(total > 1e6 && total < 1e8, "{total} bytes");
    }

    #[test]
    fn the_estimate_grows_with_what_it_counts() {
        let base = scenario(&[]).unwrap().memory_estimate().total_bytes();
        for (key, value) in [
            ("filter.particles", "20000"),
            ("filter.births", "5000"),
            ("fleet.size", "8"),
            ("scans", "1000"),
            ("planner.planning_particles", "5000"),
            ("sensor.clutter.mean_count", "100"),
        ] {
            let more = scenario(&[(key, value)]).unwrap();
            assert!(
                more.memory_estimate().total_bytes() > base,
                "{key}={value} does not grow the estimate"
            );
        }
    }

    #[test]
    fn absurd_settings_are_refused_naming_the_setting_to_lower() {
        for (key, value, named) in [
            ("filter.particles", "1000000000000", "filter.particles"),
            ("filter.births", "1000000000000", "filter.births"),
            (
                "planner.planning_particles",
                "1000000000000",
                "planner.planning_particles",
            ),
            (
                "planner.cnet_horizon_scans",
                "1000000000",
                "planner.cnet_horizon_scans",
            ),
            ("scans", "9223372036854775807", "scans"),
            (
                "sensor.clutter.mean_count",
                "1e12",
                "sensor.clutter.mean_count",
            ),
        ] {
            let message = match scenario(&[(key, value)]) {
                Ok(_) => panic!("{key}={value} was accepted"),
                Err(e) => e,
            };
            assert!(
                message.contains("limits.memory_mb") && message.contains(named),
                "{key}={value}: {message}"
            );
        }
        // A ceiling below the default scenario's needs names its largest part.
        let err = scenario(&[("limits.memory_mb", "1")]).unwrap_err();
        assert!(err.contains("filter.particles"), "{err}");
        assert!(scenario(&[("limits.memory_mb", "1e9")]).is_ok());
    }
}
