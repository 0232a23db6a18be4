//! The scenario file: one TOML document with every setting of a run (area, source, target
//! and truth, sensor, filter, detection model, planner, AUVs), parsed, overridden from the
//! command line (`--set KEY=VALUE`) and validated at load, so that a bad file fails at start
//! with the path of the offending field and the reason.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::acoustics::{AcousticModel, EnvironmentConfig, SonarConfig, DEPTH_CLASS_STEP_M};
use crate::budget::LimitsConfig;
use crate::config::{non_negative, positive, probability, ConfigError};
use crate::declaration::DeclarationConfig;
use crate::detection::{ConstantDetection, DetectionModel, RangeDetection, SourceLeg, SourceLegs};
use crate::filter::FilterConfig;
use crate::geometry::{Area, Vec2};
use crate::link::LinkConfig;
use crate::planner::PlannerConfig;
use crate::sensor::{Receiver, SensorModel};
use crate::target::{State, TargetModel};
use crate::terrain::{Bathymetry, Terrain};

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("not valid TOML: {0}")]
    Syntax(String),
    #[error("{path}: {reason}")]
    Field { path: String, reason: String },
    #[error("--set {setting}: {reason}")]
    Override { setting: String, reason: String },
    #[error(transparent)]
    Invalid(#[from] ConfigError),
}

/// A whole scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    /// Scans in a run.
    pub scans: u64,
    pub area: Area,
    pub source: SourceConfig,
    pub target: TargetModel,
    pub truth: TruthConfig,
    pub sensor: SensorModel,
    pub filter: FilterConfig,
    pub detection: DetectionConfig,
    /// Required by `detection.model = "acoustic"`; its water depth is also the depth of the
    /// area where no bathymetry is given.
    pub environment: Option<EnvironmentConfig>,
    pub sonar: Option<SonarConfig>,
    pub bathymetry: Option<Bathymetry>,
    pub planner: PlannerConfig,
    pub navigation: NavigationConfig,
    #[serde(default)]
    pub report: ReportConfig,
    /// What the Foxglove recording (`run.mcap`) carries.
    #[serde(default)]
    pub recording: RecordingConfig,
    /// When the fleet declares the target ([`crate::declaration`]); absent: the paper's
    /// rule, the first scan with q > 0.5.
    #[serde(default)]
    pub declaration: DeclarationConfig,
    /// The links between the AUVs (SPEC section 7); absent: a perfect network.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub link: Option<LinkConfig>,
    /// How the fleet is resized (`fleet.size`, or `--auvs N`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fleet: Option<FleetConfig>,
    /// The ceilings the run is checked against at load ([`crate::budget`]).
    #[serde(default)]
    pub limits: LimitsConfig,
    #[serde(rename = "auv")]
    pub auvs: Vec<AuvConfig>,
}

/// The fleet's size and the rule that places AUVs beyond the ones listed: extra AUV `j`
/// of `m` starts on a ring of `ring_radius_m` around the source at the angle
/// 2π (j + ½) / m counter-clockwise from east, heading outwards at `speed_mps`; as an
/// NC-NET AUV it holds that station. A size below the listed AUVs keeps the first ones.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FleetConfig {
    /// None: the AUVs listed.
    #[serde(default)]
    pub size: Option<usize>,
    pub ring_radius_m: f64,
    pub speed_mps: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceConfig {
    pub position_m: [f64; 2],
}

/// The true target of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthConfig {
    /// The first scan at which the target is present; absent means no target at all.
    pub appears_at_scan: Option<u64>,
    /// The last scan at which it is present; absent means until the end.
    pub leaves_after_scan: Option<u64>,
    pub track: TrackConfig,
}

/// How the true target moves once it has appeared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TrackConfig {
    /// Along straight legs between waypoints at a constant speed; it stops at the last one.
    Waypoints {
        speed_mps: f64,
        waypoints_m: Vec<[f64; 2]>,
    },
    /// Nearly-constant velocity with the target model's process noise, from
    /// `[x, vx, y, vy]`.
    Ncv { initial_state: [f64; 4] },
}

/// Which P_D model the filter, the planner and the world use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum DetectionConfig {
    Constant {
        probability: f64,
    },
    Range {
        max_probability: f64,
        half_range_m: f64,
        slope: f64,
    },
    /// The acoustic model of the `environment` and `sonar` tables.
    Acoustic,
}

/// What limits where the AUVs go.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavigationConfig {
    /// Shallower water is not admissible (the array must be towed clear of the bottom).
    pub min_water_depth_m: f64,
    /// Water depth where neither bathymetry nor an environment gives one.
    pub default_water_depth_m: f64,
}

/// Settings of the records and figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportConfig {
    /// Scans at which particle snapshots are kept for the figures.
    #[serde(default)]
    pub snapshot_scans: Vec<u64>,
    /// A declaration counts as on the target when the declaring replica's estimate is
    /// within this distance of it; without it, sweeps do not count on-target declarations.
    #[serde(default)]
    pub on_target_radius_m: Option<f64>,
}

/// Settings of the Foxglove recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingConfig {
    /// Particles of each replica's cloud at every scan but the snapshot scans (which carry
    /// the snapshot's sample), drawn systematically by weight ([`crate::engine::cloud`]); 0
    /// records no per-scan clouds. The default, 256, is a proposal: enough to see where a
    /// posterior's mass is, and 3 AUVs' clouds add about 12 KB a scan to the recording.
    #[serde(default = "default_particles_per_scan")]
    pub particles_per_scan: usize,
    /// The most verbose of the nodes' own log lines written to the recording's `/log`
    /// (`launch`): off, error, warn, info (the default) or debug; independent of
    /// `RUST_LOG`, which filters what the nodes print.
    #[serde(default)]
    pub log_level: RecordLogLevel,
}

/// [`RecordingConfig::log_level`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RecordLogLevel {
    Off,
    Error,
    Warn,
    #[default]
    Info,
    Debug,
}

fn default_particles_per_scan() -> usize {
    256
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            particles_per_scan: default_particles_per_scan(),
            log_level: RecordLogLevel::default(),
        }
    }
}

/// One AUV of the fleet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuvConfig {
    pub start_m: [f64; 2],
    pub heading_deg: f64,
    /// Speed of a non-cognitive AUV along its path.
    pub speed_mps: f64,
    /// NC-NET: the waypoints it follows (one waypoint is a station); empty holds the start.
    #[serde(default)]
    pub ncnet_path_m: Vec<[f64; 2]>,
}

impl AuvConfig {
    pub fn start(&self) -> Vec2 {
        Vec2::new(self.start_m[0], self.start_m[1])
    }

    pub fn path(&self) -> Vec<Vec2> {
        self.ncnet_path_m
            .iter()
            .map(|p| Vec2::new(p[0], p[1]))
            .collect()
    }
}

/// The most AUVs a scenario may have: far beyond any fleet studied, small enough that the
/// fleet is made before the memory estimate judges it (the wire carries at most 64).
pub const MAX_FLEET_SIZE: usize = 1024;

/// The default scenario, `launch/scenarios/collab13.toml`, built in so that benchmarks and
/// tests need no file path.
pub const DEFAULT_SCENARIO_TOML: &str = include_str!("../../launch/scenarios/collab13.toml");

impl Scenario {
    /// The built-in default scenario with `overrides` (dotted keys, TOML values) applied.
    pub fn default_collab13(overrides: &[(&str, &str)]) -> Result<Self, ScenarioError> {
        let overrides: Vec<(String, String)> = overrides
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        Self::from_toml(DEFAULT_SCENARIO_TOML, &overrides)
    }

    /// Parses a scenario from TOML text, applies `overrides` (dotted keys such as
    /// `filter.particles` or `auv.1.speed_mps`, values in TOML syntax, bare words as
    /// strings), and validates the result.
    pub fn from_toml(text: &str, overrides: &[(String, String)]) -> Result<Self, ScenarioError> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ScenarioError::Syntax(e.to_string()))?;
        let mut document = toml::Value::Table(table);
        for (key, value) in overrides {
            apply_override(&mut document, key, value)?;
        }
        let mut scenario: Scenario =
            serde_path_to_error::deserialize(document).map_err(|e| ScenarioError::Field {
                path: e.path().to_string(),
                reason: e.into_inner().message().trim().to_string(),
            })?;
        scenario.resize_fleet()?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// Applies `fleet.size`: keeps the first AUVs, or adds AUVs by the fleet's ring rule.
    /// Idempotent, so that the effective scenario written out loads to itself.
    fn resize_fleet(&mut self) -> Result<(), ConfigError> {
        let Some(fleet) = self.fleet else {
            return Ok(());
        };
        let within = |e: ConfigError| e.within("fleet");
        positive("ring_radius_m", fleet.ring_radius_m).map_err(within)?;
        crate::config::positive_at_most(
            "speed_mps",
            fleet.speed_mps,
            crate::config::MAX_SPEED_MPS,
            "faster than any vehicle",
        )
        .map_err(within)?;
        let Some(size) = fleet.size else {
            return Ok(());
        };
        if size == 0 {
            return Err(within(ConfigError::new("size", "needs at least one AUV")));
        }
        if size > MAX_FLEET_SIZE {
            // Refused before the AUVs are made: a billion of them would not fit in memory.
            return Err(within(ConfigError::new(
                "size",
                format!("at most {MAX_FLEET_SIZE} AUVs, got {size}"),
            )));
        }
        let listed = self.auvs.len();
        if size <= listed {
            self.auvs.truncate(size);
            return Ok(());
        }
        let extra = size - listed;
        let source = self.source_position();
        for j in 0..extra {
            let angle = std::f64::consts::TAU * (j as f64 + 0.5) / extra as f64;
            let start = source + Vec2::new(angle.cos(), angle.sin()) * fleet.ring_radius_m;
            self.auvs.push(AuvConfig {
                start_m: [start.x, start.y],
                heading_deg: angle.to_degrees(),
                speed_mps: fleet.speed_mps,
                ncnet_path_m: Vec::new(),
            });
        }
        Ok(())
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.scans == 0 {
            return Err(ConfigError::new("scans", "must be at least 1"));
        }
        self.area.validate().map_err(|e| e.within("area"))?;
        let source = self.source_position();
        if !self.area.contains(source) {
            return Err(ConfigError::new(
                "source.position_m",
                "must lie inside the area",
            ));
        }
        self.target.validate().map_err(|e| e.within("target"))?;
        self.truth.validate().map_err(|e| e.within("truth"))?;
        self.sensor.validate().map_err(|e| e.within("sensor"))?;
        self.filter.validate().map_err(|e| e.within("filter"))?;
        self.planner.validate().map_err(|e| e.within("planner"))?;
        match &self.detection {
            DetectionConfig::Constant { probability: p } => {
                probability("probability", *p).map_err(|e| e.within("detection"))?
            }
            DetectionConfig::Range {
                max_probability,
                half_range_m,
                slope,
            } => RangeDetection {
                max_probability: *max_probability,
                half_range_m: *half_range_m,
                slope: *slope,
            }
            .validate()
            .map_err(|e| e.within("detection"))?,
            DetectionConfig::Acoustic => {
                let environment = self.environment.as_ref().ok_or_else(|| {
                    ConfigError::new("environment", "required by detection.model = \"acoustic\"")
                })?;
                environment
                    .validate()
                    .map_err(|e| e.within("environment"))?;
                let sonar = self.sonar.as_ref().ok_or_else(|| {
                    ConfigError::new("sonar", "required by detection.model = \"acoustic\"")
                })?;
                sonar.validate().map_err(|e| e.within("sonar"))?;
            }
        }
        if let Some(bathymetry) = &self.bathymetry {
            bathymetry.validate().map_err(|e| e.within("bathymetry"))?;
        }
        non_negative("min_water_depth_m", self.navigation.min_water_depth_m)
            .map_err(|e| e.within("navigation"))?;
        positive(
            "default_water_depth_m",
            self.navigation.default_water_depth_m,
        )
        .map_err(|e| e.within("navigation"))?;
        if self.auvs.is_empty() {
            return Err(ConfigError::new("auv", "the fleet needs at least one AUV"));
        }
        if self.auvs.len() > MAX_FLEET_SIZE {
            return Err(ConfigError::new(
                "auv",
                format!("at most {MAX_FLEET_SIZE} AUVs, got {}", self.auvs.len()),
            ));
        }
        if !(self.limits.memory_mb.is_finite() && self.limits.memory_mb > 0.0) {
            return Err(ConfigError::new(
                "limits.memory_mb",
                format!("must be a finite number > 0, got {}", self.limits.memory_mb),
            ));
        }
        if let Some(link) = &self.link {
            // Its errors already name `link.<field>`.
            link.validate(self.auvs.len())?;
        }
        self.declaration.validate(self.auvs.len(), self.scans)?;
        let terrain = self.terrain();
        for (i, auv) in self.auvs.iter().enumerate() {
            let within = |e: ConfigError| e.within(&format!("auv[{i}]"));
            crate::config::positive_at_most(
                "speed_mps",
                auv.speed_mps,
                crate::config::MAX_SPEED_MPS,
                "faster than any vehicle",
            )
            .map_err(within)?;
            if !auv.heading_deg.is_finite() {
                return Err(within(ConfigError::new("heading_deg", "must be finite")));
            }
            if let Some(j) = auv.path().iter().position(|p| !terrain.admissible(*p)) {
                return Err(within(ConfigError::new(
                    format!("ncnet_path_m[{j}]"),
                    "must lie inside the area in water deeper than navigation.min_water_depth_m",
                )));
            }
            if !terrain.admissible(auv.start()) {
                return Err(within(ConfigError::new(
                    "start_m",
                    "must lie inside the area in water deeper than navigation.min_water_depth_m",
                )));
            }
        }
        self.check_memory()
    }

    pub fn source_position(&self) -> Vec2 {
        Vec2::new(self.source.position_m[0], self.source.position_m[1])
    }

    /// The admissible region of the AUVs.
    pub fn terrain(&self) -> Terrain {
        let depth = self
            .environment
            .as_ref()
            .map_or(self.navigation.default_water_depth_m, |e| e.water_depth_m);
        Terrain::new(
            self.area,
            depth,
            self.bathymetry.clone(),
            self.navigation.min_water_depth_m,
        )
    }

    /// The P_D model this scenario's filter, planner and world use. Building the acoustic
    /// tables is the expensive part of loading a scenario: do it once per run.
    pub fn detection_model(&self) -> Result<ScenarioDetection, ConfigError> {
        Ok(match &self.detection {
            DetectionConfig::Constant { probability } => ScenarioDetection::Constant(
                ConstantDetection::new(*probability).map_err(|e| e.within("detection"))?,
            ),
            DetectionConfig::Range {
                max_probability,
                half_range_m,
                slope,
            } => ScenarioDetection::Range(RangeDetection {
                max_probability: *max_probability,
                half_range_m: *half_range_m,
                slope: *slope,
            }),
            DetectionConfig::Acoustic => {
                let environment = self
                    .environment
                    .as_ref()
                    .ok_or_else(|| ConfigError::new("environment", "missing"))?;
                let sonar = self
                    .sonar
                    .as_ref()
                    .ok_or_else(|| ConfigError::new("sonar", "missing"))?;
                ScenarioDetection::Acoustic(Box::new(AcousticModel::for_scenario(
                    environment,
                    sonar,
                    &self.area,
                    self.bathymetry.as_ref(),
                    self.source_position(),
                    DEPTH_CLASS_STEP_M,
                )?))
            }
        })
    }
}

impl TruthConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.appears_at_scan == Some(0) {
            return Err(ConfigError::new("appears_at_scan", "scans count from 1"));
        }
        if let (Some(appears), Some(leaves)) = (self.appears_at_scan, self.leaves_after_scan) {
            if leaves < appears {
                return Err(ConfigError::new(
                    "leaves_after_scan",
                    format!("must not be before appears_at_scan ({leaves} < {appears})"),
                ));
            }
        }
        match &self.track {
            TrackConfig::Waypoints {
                speed_mps,
                waypoints_m,
            } => {
                crate::config::positive_at_most(
                    "speed_mps",
                    *speed_mps,
                    crate::config::MAX_SPEED_MPS,
                    "faster than any vehicle",
                )
                .map_err(|e| e.within("track"))?;
                if waypoints_m.is_empty() {
                    return Err(ConfigError::new(
                        "track.waypoints_m",
                        "needs at least one waypoint",
                    ));
                }
            }
            TrackConfig::Ncv { initial_state } => {
                if initial_state.iter().any(|v| !v.is_finite()) {
                    return Err(ConfigError::new("track.initial_state", "must be finite"));
                }
            }
        }
        Ok(())
    }
}

/// The detection model a scenario chose.
#[derive(Debug, Clone)]
pub enum ScenarioDetection {
    Constant(ConstantDetection),
    Range(RangeDetection),
    Acoustic(Box<AcousticModel>),
}

impl DetectionModel for ScenarioDetection {
    #[inline]
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        match self {
            ScenarioDetection::Constant(m) => m.detection_probability(target, receiver, source),
            ScenarioDetection::Range(m) => m.detection_probability(target, receiver, source),
            ScenarioDetection::Acoustic(m) => m.detection_probability(target, receiver, source),
        }
    }

    fn blanking_m(&self) -> f64 {
        match self {
            ScenarioDetection::Constant(m) => m.blanking_m(),
            ScenarioDetection::Range(m) => m.blanking_m(),
            ScenarioDetection::Acoustic(m) => m.blanking_m(),
        }
    }

    #[inline]
    fn source_leg(&self, target: &State, source: Vec2) -> SourceLeg {
        match self {
            ScenarioDetection::Constant(m) => m.source_leg(target, source),
            ScenarioDetection::Range(m) => m.source_leg(target, source),
            ScenarioDetection::Acoustic(m) => m.source_leg(target, source),
        }
    }

    #[inline]
    fn detection_probability_with_leg(
        &self,
        leg: &SourceLeg,
        receiver: &Receiver,
        source: Vec2,
    ) -> f64 {
        match self {
            ScenarioDetection::Constant(m) => {
                m.detection_probability_with_leg(leg, receiver, source)
            }
            ScenarioDetection::Range(m) => m.detection_probability_with_leg(leg, receiver, source),
            ScenarioDetection::Acoustic(m) => {
                m.detection_probability_with_leg(leg, receiver, source)
            }
        }
    }

    fn constant_probability(&self) -> Option<f64> {
        match self {
            ScenarioDetection::Constant(m) => m.constant_probability(),
            ScenarioDetection::Range(m) => m.constant_probability(),
            ScenarioDetection::Acoustic(m) => m.constant_probability(),
        }
    }

    fn source_legs(&self, targets: &[State], source: Vec2) -> SourceLegs {
        match self {
            ScenarioDetection::Constant(m) => m.source_legs(targets, source),
            ScenarioDetection::Range(m) => m.source_legs(targets, source),
            ScenarioDetection::Acoustic(m) => m.source_legs(targets, source),
        }
    }

    fn detection_probabilities(
        &self,
        legs: &SourceLegs,
        receiver: &Receiver,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        // One dispatch per receiver, not per target.
        match self {
            ScenarioDetection::Constant(m) => {
                m.detection_probabilities(legs, receiver, source, out)
            }
            ScenarioDetection::Range(m) => m.detection_probabilities(legs, receiver, source, out),
            ScenarioDetection::Acoustic(m) => {
                m.detection_probabilities(legs, receiver, source, out)
            }
        }
    }
}

/// Sets `key` (dotted; numeric parts index arrays) to `value` in the document. Missing
/// tables are created; validation then judges whether the key means anything.
fn apply_override(document: &mut toml::Value, key: &str, value: &str) -> Result<(), ScenarioError> {
    let parts: Vec<&str> = key.split('.').collect();
    let result = if parts.iter().any(|p| p.is_empty()) {
        Err("the key has an empty part".to_string())
    } else {
        set_path(document, &parts, parse_value(value), "")
    };
    result.map_err(|reason| ScenarioError::Override {
        setting: format!("{key}={value}"),
        reason,
    })
}

fn set_path(
    node: &mut toml::Value,
    parts: &[&str],
    new: toml::Value,
    walked: &str,
) -> Result<(), String> {
    let (head, rest) = parts.split_first().expect("a key has at least one part");
    let here = if walked.is_empty() {
        head.to_string()
    } else {
        format!("{walked}.{head}")
    };
    let child = match node {
        toml::Value::Table(table) => {
            if rest.is_empty() {
                table.insert(head.to_string(), new);
                return Ok(());
            }
            table
                .entry(head.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        }
        toml::Value::Array(items) => {
            let index: usize = head.parse().map_err(|_| {
                format!("'{walked}' is a list: index it with a number, not '{head}'")
            })?;
            let len = items.len();
            let item = items.get_mut(index).ok_or_else(|| {
                format!("index {index} is past the end of '{walked}' ({len} items)")
            })?;
            if rest.is_empty() {
                *item = new;
                return Ok(());
            }
            item
        }
        _ => return Err(format!("'{walked}' is a value, not a table or a list")),
    };
    set_path(child, rest, new, &here)
}

/// A value in TOML syntax (`50`, `0.5`, `true`, `[1, 2]`, `"text"`), or a bare word as a string.
fn parse_value(value: &str) -> toml::Value {
    format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()))
}

#[cfg(test)]
mod tests;
