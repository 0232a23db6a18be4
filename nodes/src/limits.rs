//! What the distributed runtime can carry of a scenario, checked when the scenario is
//! loaded, by `auvnet run`, `sweep` and `launch` alike and by every node, so that a scenario
//! is accepted everywhere or refused everywhere before any node starts: the wire's bounds
//! (the largest fleet, contact list, plan, closing list, snapshot and particle cloud a
//! message may hold),
//! and the clock arithmetic of the schedule (a ping period and a scan deadline that the
//! clock can add).
//!
//! Loading itself (the file, the `--set` overrides, the science's own validation and memory
//! estimate) is [`load_scenario`], the one place every command and node goes through.

use std::path::Path;
use std::time::Duration;

use auvnet_msgs::{
    MAX_CLOUD_POINTS, MAX_CONTACTS, MAX_FLEET, MAX_PLAN_POSES, MAX_SNAPSHOT_POSITIONS,
};
use auvnet_science::engine::SNAPSHOT_PARTICLES;
use auvnet_science::scenario::{Scenario, ScenarioError};
use auvnet_science::ConfigError;

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("reading scenario {path}")]
    Read {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("scenario {path}")]
    Invalid {
        path: std::path::PathBuf,
        source: ScenarioError,
    },
    #[error("--set {0}: expected KEY=VALUE")]
    BadSet(String),
}

// The snapshot an AUV takes must fit in one message.
const _: () = assert!(SNAPSHOT_PARTICLES <= MAX_SNAPSHOT_POSITIONS);

/// The most report ids one closing lists (see `auvnet_msgs::codec`'s bounds).
const MAX_REPORT_IDS: usize = MAX_FLEET * 16;

/// How far above its mean a receiver's clutter count must be for a contact list to
/// overflow, in standard deviations: a Poisson count beyond 10 sigma has a probability
/// below 1e-20 per draw.
const CLUTTER_SIGMAS: f64 = 10.0;

/// The shortest and longest wall-clock period between pings in real time.
pub const MIN_PING_PERIOD: Duration = Duration::from_millis(1);
pub const MAX_PING_PERIOD: Duration = Duration::from_secs(7 * 24 * 3600);

/// The longest per-scan deadline, milliseconds (a week).
pub const MAX_SCAN_DEADLINE_MS: u64 = 7 * 24 * 3600 * 1000;

/// The largest clutter mean whose worst scan (the mean, [`CLUTTER_SIGMAS`] standard
/// deviations and the target's contact) fits a contact message: the root of
/// lambda + s sqrt(lambda) + 1 = MAX_CONTACTS.
pub fn max_clutter_mean() -> f64 {
    let s = CLUTTER_SIGMAS;
    let root = (-s + (s * s + 4.0 * (MAX_CONTACTS as f64 - 1.0)).sqrt()) / 2.0;
    root * root
}

/// Refuses a scenario whose messages the wire cannot carry, naming the setting.
pub fn check_wire_limits(scenario: &Scenario) -> Result<(), ConfigError> {
    let fleet = scenario.auvs.len();
    if fleet > MAX_FLEET {
        return Err(ConfigError::new(
            "fleet.size",
            format!(
                "the distributed runtime carries at most {MAX_FLEET} AUVs (every directed link's counts in one message), got {fleet}"
            ),
        ));
    }
    for (field, horizon) in [
        (
            "planner.cnet_horizon_scans",
            scenario.planner.cnet_horizon_scans,
        ),
        (
            "planner.cmnet_horizon_scans",
            scenario.planner.cmnet_horizon_scans,
        ),
    ] {
        if horizon > MAX_PLAN_POSES {
            return Err(ConfigError::new(
                field,
                format!("a plan message carries at most {MAX_PLAN_POSES} poses, got {horizon}"),
            ));
        }
    }
    let cloud = scenario.recording.particles_per_scan;
    if cloud > MAX_CLOUD_POINTS {
        return Err(ConfigError::new(
            "recording.particles_per_scan",
            format!(
                "a particle cloud message carries at most {MAX_CLOUD_POINTS} points, got {cloud}"
            ),
        ));
    }
    let lambda = scenario.sensor.clutter.mean_count;
    let worst = lambda + CLUTTER_SIGMAS * lambda.sqrt() + 1.0;
    if worst.is_nan() || worst > MAX_CONTACTS as f64 {
        return Err(ConfigError::new(
            "sensor.clutter.mean_count",
            format!(
                "a contact message carries at most {MAX_CONTACTS} contacts, and a mean of {lambda} clutter contacts a scan would overflow it (at most {:.2})",
                max_clutter_mean()
            ),
        ));
    }
    let depth = scenario
        .link
        .as_ref()
        .map_or(0, |l| l.replay_depth())
        .min(MAX_REPORT_IDS as u64) as usize;
    let listed = fleet.saturating_sub(1).saturating_mul(depth + 1);
    if listed > MAX_REPORT_IDS {
        return Err(ConfigError::new(
            "link.out_of_sequence_depth",
            format!(
                "a closing lists at most {MAX_REPORT_IDS} reports, and {} peers over {} scans of lateness make {listed}",
                fleet - 1,
                depth + 1
            ),
        ));
    }
    Ok(())
}

/// Reads `path`, applies the `--set` overrides and validates the scenario (the science's
/// checks and memory estimate, then the wire's): what `auvnet run`, `sweep`, `launch` and
/// every node load.
pub fn load_scenario(path: &Path, overrides: &[(String, String)]) -> Result<Scenario, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let invalid = |source: ScenarioError| LoadError::Invalid {
        path: path.to_path_buf(),
        source,
    };
    let scenario = Scenario::from_toml(&text, overrides).map_err(invalid)?;
    check_wire_limits(&scenario).map_err(|e| invalid(ScenarioError::Invalid(e)))?;
    Ok(scenario)
}

/// Splits `KEY=VALUE` overrides.
pub fn parse_sets(sets: &[String]) -> Result<Vec<(String, String)>, LoadError> {
    sets.iter()
        .map(|s| match s.split_once('=') {
            Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_owned(), v.trim().to_owned())),
            _ => Err(LoadError::BadSet(s.clone())),
        })
        .collect()
}

/// The wall-clock period between pings of a real-time run: the scenario's scan period
/// divided by `warp`, refused unless it is between [`MIN_PING_PERIOD`] and
/// [`MAX_PING_PERIOD`].
pub fn ping_period(scan_period_s: f64, warp: f64) -> Result<Duration, String> {
    if !(warp.is_finite() && warp > 0.0) {
        return Err(format!("--warp {warp:?}: must be a positive number"));
    }
    let seconds = scan_period_s / warp;
    match Duration::try_from_secs_f64(seconds) {
        Ok(period) if (MIN_PING_PERIOD..=MAX_PING_PERIOD).contains(&period) => Ok(period),
        _ => Err(format!(
            "--warp {warp:?}: a ping every {seconds:e} s (the scan period {scan_period_s} s divided by the warp) is outside {} ms to {} days",
            MIN_PING_PERIOD.as_millis(),
            MAX_PING_PERIOD.as_secs() / 86_400
        )),
    }
}

/// The per-scan deadline, refused above [`MAX_SCAN_DEADLINE_MS`] or at 0.
pub fn scan_deadline(ms: u64) -> Result<Duration, String> {
    if ms == 0 || ms > MAX_SCAN_DEADLINE_MS {
        return Err(format!(
            "--scan-deadline-ms {ms}: must be between 1 and {MAX_SCAN_DEADLINE_MS} (a week)"
        ));
    }
    Ok(Duration::from_millis(ms))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(overrides: &[(&str, &str)]) -> Result<(), String> {
        let scenario = Scenario::default_collab13(overrides).map_err(|e| e.to_string())?;
        check_wire_limits(&scenario).map_err(|e| e.to_string())
    }

    #[test]
    fn what_the_wire_cannot_carry_is_refused_naming_the_setting() {
        assert_eq!(with(&[]), Ok(()));
        assert_eq!(with(&[("fleet.size", "64")]), Ok(()));
        let fleet = with(&[("fleet.size", "65")]).unwrap_err();
        assert!(
            fleet.starts_with("fleet.size: the distributed runtime carries at most 64 AUVs"),
            "{fleet}"
        );
        let clutter = with(&[("sensor.clutter.mean_count", "3000")]).unwrap_err();
        assert!(
            clutter
                .starts_with("sensor.clutter.mean_count: a contact message carries at most 1024"),
            "{clutter}"
        );
        assert_eq!(with(&[("sensor.clutter.mean_count", "700")]), Ok(()));
        // The limit the message states is the one applied.
        let limit = max_clutter_mean();
        assert!((749.0..750.0).contains(&limit), "{limit}");
        assert_eq!(
            with(&[("sensor.clutter.mean_count", &format!("{}", limit - 1e-6))]),
            Ok(())
        );
        let over =
            with(&[("sensor.clutter.mean_count", &format!("{}", limit + 1e-6))]).unwrap_err();
        assert!(over.ends_with("(at most 749.27)"), "{over}");
        let horizon = with(&[("planner.cnet_horizon_scans", "300")]).unwrap_err();
        assert!(
            horizon.starts_with("planner.cnet_horizon_scans: a plan message"),
            "{horizon}"
        );
        assert_eq!(with(&[("recording.particles_per_scan", "4096")]), Ok(()));
        let cloud = with(&[("recording.particles_per_scan", "4097")]).unwrap_err();
        assert!(
            cloud.starts_with(
                "recording.particles_per_scan: a particle cloud message carries at most 4096"
            ),
            "{cloud}"
        );
        let depth = with(&[
            ("fleet.size", "64"),
            ("link.acoustic.bit_rate_bps", "5000"),
            ("link.out_of_sequence_depth", "20"),
        ])
        .unwrap_err();
        assert!(
            depth.starts_with("link.out_of_sequence_depth: a closing lists at most"),
            "{depth}"
        );
    }

    #[test]
    fn ping_periods_and_deadlines_the_clock_cannot_add_are_refused() {
        assert_eq!(ping_period(60.0, 60.0), Ok(Duration::from_secs(1)));
        for warp in [1e-300, 0.0, -1.0, f64::NAN, f64::INFINITY, 1e9] {
            let err = ping_period(60.0, warp).unwrap_err();
            assert!(err.starts_with(&format!("--warp {warp:?}")), "{err}");
        }
        assert_eq!(scan_deadline(10_000), Ok(Duration::from_secs(10)));
        assert!(scan_deadline(0).is_err());
        assert!(scan_deadline(u64::MAX).is_err());
    }
}
