//! The acoustic tools of the command line: `auvnet tl` (transmission loss by the flux or
//! the normal-mode model, isovelocity or through a sound-speed profile, over a flat bottom
//! or along a bathymetry by adiabatic modes, as JSON), `auvnet bench pd` (cost and
//! accuracy of the tabulated detection probability, as JSON), and the renderer behind
//! `auvnet pdmap` (a P_D heat map as PNG with a CSV of the same grid beside it).

use std::fmt::Write as _;
use std::hint::black_box;
use std::path::{Path, PathBuf};

use std::time::Instant;

use anyhow::{anyhow, bail, ensure, Context, Result};
use auvnet_science::acoustics::{
    AcousticModel, AdiabaticModes, BottomConfig, DepthAlongRange, EnvironmentConfig, FluxModel,
    LegReference, PekerisModes, ProfileModes, PropagationKind, SonarConfig, SoundSpeedPoint,
    Waveguide, DEPTH_CLASS_STEP_M,
};
use auvnet_science::terrain::Bathymetry;
use auvnet_science::{Area, ArrayKind, ConfigError, DetectionModel, Receiver, State, Vec2};
use clap::{Args, ValueEnum};
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use auvnet_report::figures::register_font;

// ---------------------------------------------------------------------------------------
// auvnet tl

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TlModel {
    /// Harrison's energy-flux integral with the exact bottom reflection coefficient.
    Flux,
    /// Normal modes (Pekeris when isovelocity, the profile's otherwise, adiabatic along a
    /// bathymetry): coherent TL, with the incoherent sum alongside.
    Modes,
}

/// Pairs `A:B,...` of finite numbers (a sound-speed profile, a bathymetry).
fn parse_pairs(text: &str, what: &str) -> Result<Vec<(f64, f64)>, String> {
    let number = |s: &str| {
        let v = s
            .trim()
            .parse::<f64>()
            .map_err(|e| format!("{s:?} is not a number: {e}"))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{s:?} is not finite"))
        }
    };
    let pairs = text
        .split(',')
        .map(|item| {
            let (a, b) = item
                .split_once(':')
                .ok_or_else(|| format!("expected {what} pairs, got {item:?}"))?;
            Ok((number(a)?, number(b)?))
        })
        .collect::<Result<Vec<_>, String>>()?;
    if pairs.is_empty() {
        return Err(format!("no {what} pairs given"));
    }
    Ok(pairs)
}

/// A sound-speed profile: `Z:C,...` (depth m, speed m/s).
#[derive(Debug, Clone, PartialEq)]
pub struct SspArg(pub Vec<SoundSpeedPoint>);

pub fn parse_ssp(text: &str) -> Result<SspArg, String> {
    Ok(SspArg(
        parse_pairs(text, "DEPTH_M:SPEED_M_S")?
            .into_iter()
            .map(|(depth_m, speed_m_s)| SoundSpeedPoint { depth_m, speed_m_s })
            .collect(),
    ))
}

/// Depth along the range: `R_KM:D_M,...`.
#[derive(Debug, Clone, PartialEq)]
pub struct BathymetryArg(pub Vec<(f64, f64)>);

pub fn parse_bathymetry(text: &str) -> Result<BathymetryArg, String> {
    parse_pairs(text, "RANGE_KM:DEPTH_M").map(BathymetryArg)
}

/// Ranges in km: a comma-separated list, or START:STOP:STEP (STOP included).
#[derive(Debug, Clone, PartialEq)]
pub struct RangesKm(pub Vec<f64>);

/// Ranges beyond this many are a typo, not a request.
const MAX_RANGES: usize = 1_000_000;

pub fn parse_ranges_km(text: &str) -> Result<RangesKm, String> {
    let number = |s: &str| {
        s.trim()
            .parse::<f64>()
            .map_err(|e| format!("{s:?} is not a number: {e}"))
    };
    let ranges = if text.contains(':') {
        let parts: Vec<&str> = text.split(':').collect();
        let [start, stop, step] = parts[..] else {
            return Err(format!("expected START:STOP:STEP, got {text:?}"));
        };
        let (start, stop, step) = (number(start)?, number(stop)?, number(step)?);
        if !(step > 0.0 && step.is_finite()) {
            return Err(format!("STEP must be > 0, got {step}"));
        }
        if !(start.is_finite() && stop.is_finite()) || stop < start {
            return Err(format!("need finite START <= STOP, got {start}:{stop}"));
        }
        // STOP is included when the steps land on it up to rounding.
        let count = ((stop - start) / step + 1e-9).floor() as usize + 1;
        if count > MAX_RANGES {
            return Err(format!("{count} ranges requested, at most {MAX_RANGES}"));
        }
        (0..count).map(|i| start + i as f64 * step).collect()
    } else {
        text.split(',').map(number).collect::<Result<Vec<_>, _>>()?
    };
    if ranges.is_empty() {
        return Err("no ranges given".into());
    }
    if let Some(bad) = ranges.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
        return Err(format!("ranges must be finite and > 0 km, got {bad}"));
    }
    Ok(RangesKm(ranges))
}

#[derive(Debug, Args)]
pub struct TlArgs {
    /// Propagation model.
    #[arg(long, value_enum, default_value_t = TlModel::Flux)]
    pub model: TlModel,
    /// Frequency, Hz.
    #[arg(long, value_name = "HZ")]
    pub frequency: f64,
    /// Water depth, m (at the source when --bathymetry is given).
    #[arg(long, value_name = "M")]
    pub depth: f64,
    /// Water sound speed, m/s (isovelocity).
    #[arg(
        long,
        value_name = "M_PER_S",
        required_unless_present = "ssp",
        conflicts_with = "ssp"
    )]
    pub sound_speed: Option<f64>,
    /// Sound-speed profile, depth m : speed m/s pairs (1/c^2 linear between points,
    /// constant beyond): `--ssp 0:1536,20:1528,120:1507`.
    #[arg(long, value_name = "Z:C,...", value_parser = parse_ssp)]
    pub ssp: Option<SspArg>,
    /// Depth along the range, km : m pairs, linear between points and constant beyond
    /// (`--model modes`: adiabatic modes); `--depth` is the depth at the source.
    #[arg(long, value_name = "R_KM:D_M,...", value_parser = parse_bathymetry)]
    pub bathymetry: Option<BathymetryArg>,
    /// Bottom sound speed, m/s.
    #[arg(long, value_name = "M_PER_S")]
    pub bottom_speed: f64,
    /// Bottom density, g/cm^3.
    #[arg(long, value_name = "G_PER_CM3")]
    pub bottom_density: f64,
    /// Bottom attenuation, dB per wavelength.
    #[arg(long, value_name = "DB_PER_WAVELENGTH")]
    pub bottom_attenuation: f64,
    /// Source depth, m (used by `modes`; the flux model is depth-averaged).
    #[arg(long, value_name = "M")]
    pub source_depth: Option<f64>,
    /// Receiver depth, m (used by `modes`).
    #[arg(long, value_name = "M")]
    pub receiver_depth: Option<f64>,
    /// Ranges, km: comma-separated, or START:STOP:STEP.
    #[arg(long, value_name = "LIST", value_parser = parse_ranges_km)]
    pub ranges_km: RangesKm,
    /// Include Thorp's volume absorption (left out by default, like the reference numbers).
    #[arg(long)]
    pub volume_absorption: bool,
}

#[derive(Debug, Serialize)]
pub struct TlOutput {
    pub model: &'static str,
    pub range_km: Vec<f64>,
    /// Coherent for `modes`.
    pub tl_db: Vec<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tl_incoherent_db: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub modes: Option<usize>,
    /// Re k_r of the modes at the source, rad/m, largest first.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wavenumbers: Option<Vec<f64>>,
}

/// The command-line flag behind a field of the environment, for error messages.
fn flag_for(field: &str) -> &'static str {
    match field {
        "water_depth_m" => "--depth",
        "sound_speed_profile[0].speed_m_s" => "--sound-speed",
        f if f.starts_with("sound_speed_profile") => "--ssp",
        f if f.starts_with("bathymetry") => "--bathymetry",
        "bottom.sound_speed_m_s" => "--bottom-speed",
        "bottom.density_g_cm3" => "--bottom-density",
        "bottom.attenuation_db_per_wavelength" => "--bottom-attenuation",
        "frequency_hz" => "--frequency",
        _ => "arguments",
    }
}

fn flag_error(error: ConfigError) -> anyhow::Error {
    anyhow!("invalid {}: {}", flag_for(&error.field), error.reason)
}

pub fn transmission_loss(args: &TlArgs) -> Result<TlOutput> {
    let bottom = BottomConfig {
        sound_speed_m_s: args.bottom_speed,
        density_g_cm3: args.bottom_density,
        attenuation_db_per_wavelength: args.bottom_attenuation,
    };
    let profile = match (&args.ssp, args.sound_speed) {
        (Some(ssp), _) => ssp.0.clone(),
        (None, Some(c)) => vec![SoundSpeedPoint {
            depth_m: 0.0,
            speed_m_s: c,
        }],
        (None, None) => bail!("give --sound-speed or --ssp"),
    };
    let path = match &args.bathymetry {
        Some(points) => Some(bathymetry_path(args.depth, &points.0)?),
        None => None,
    };
    // The profile is checked over the deepest water of the path (it may reach below the
    // source's depth when the bottom deepens).
    let deepest = path.as_ref().map_or(args.depth, |p| {
        p.points()
            .iter()
            .fold(args.depth, |acc, &(_, d)| acc.max(d))
    });
    let environment = EnvironmentConfig {
        water_depth_m: deepest,
        sound_speed_profile: profile.clone(),
        bottom,
        volume_absorption: args.volume_absorption,
    };
    environment.validate().map_err(flag_error)?;
    let at_source = EnvironmentConfig {
        water_depth_m: args.depth,
        sound_speed_profile: profile
            .iter()
            .copied()
            .filter(|p| p.depth_m <= args.depth)
            .collect(),
        ..environment.clone()
    };
    let at_source = if at_source.sound_speed_profile.is_empty() {
        // Every point below the source's bottom: the water there is the first point's.
        EnvironmentConfig {
            sound_speed_profile: vec![SoundSpeedPoint {
                depth_m: 0.0,
                speed_m_s: profile[0].speed_m_s,
            }],
            ..at_source
        }
    } else {
        at_source
    };
    let waveguide = Waveguide::new(&at_source, args.frequency).map_err(flag_error)?;
    let ranges_m = args.ranges_km.0.iter().map(|r| r * 1000.0);
    let tl = |i: f64| -10.0 * i.log10();
    Ok(match args.model {
        TlModel::Flux => {
            ensure!(
                path.is_none(),
                "--bathymetry needs --model modes (the flux model is range-independent)"
            );
            // Through the profile when one is given, as today at one speed otherwise.
            let flux = if args.ssp.is_some() {
                FluxModel::refracting(&waveguide)
            } else {
                FluxModel::new(&waveguide)
            };
            TlOutput {
                model: "flux",
                range_km: args.ranges_km.0.clone(),
                tl_db: ranges_m.map(|r| flux.transmission_loss_db(r)).collect(),
                tl_incoherent_db: None,
                modes: None,
                wavenumbers: None,
            }
        }
        TlModel::Modes => {
            let depth = |value: Option<f64>, flag: &str| -> Result<f64> {
                let z = value.with_context(|| format!("--model modes needs {flag}"))?;
                ensure!(
                    z > 0.0 && z <= args.depth,
                    "{flag} must lie in (0, --depth = {}] m, got {z}",
                    args.depth
                );
                Ok(z)
            };
            let zs = depth(args.source_depth, "--source-depth")?;
            let zr = value_positive(args.receiver_depth, "--receiver-depth")?;
            if path.is_none() {
                depth(Some(zr), "--receiver-depth")?;
            }
            let output = |coherent: Vec<f64>, incoherent: Vec<f64>, count, wavenumbers| TlOutput {
                model: "modes",
                range_km: args.ranges_km.0.clone(),
                tl_db: coherent,
                tl_incoherent_db: Some(incoherent),
                modes: Some(count),
                wavenumbers: Some(wavenumbers),
            };
            match path {
                Some(path) => {
                    let max_range = args.ranges_km.0.iter().fold(0.0f64, |a, &r| a.max(r)) * 1000.0;
                    let field = AdiabaticModes::new(
                        &profile,
                        &bottom,
                        args.frequency,
                        waveguide.absorption_db_per_m,
                        &path,
                        max_range,
                        zs,
                        zr,
                    )
                    .map_err(flag_error)?;
                    let source = field.source_modes();
                    output(
                        ranges_m
                            .clone()
                            .map(|r| tl(field.coherent_intensity(r)))
                            .collect(),
                        ranges_m
                            .map(|r| tl(field.incoherent_intensity(r)))
                            .collect(),
                        source.mode_count(),
                        source.wavenumbers(),
                    )
                }
                None if waveguide.column.is_isovelocity() => {
                    let modes = PekerisModes::new(&waveguide).map_err(flag_error)?;
                    let sum = modes.between(zs, zr);
                    output(
                        ranges_m
                            .clone()
                            .map(|r| tl(sum.coherent_intensity(r)))
                            .collect(),
                        ranges_m.map(|r| tl(sum.incoherent_intensity(r))).collect(),
                        modes.mode_count(),
                        modes
                            .modes()
                            .iter()
                            .map(|m| m.horizontal_wavenumber)
                            .collect(),
                    )
                }
                None => {
                    let modes = ProfileModes::new(
                        &waveguide.column,
                        &bottom,
                        args.frequency,
                        waveguide.absorption_db_per_m,
                    )
                    .map_err(flag_error)?;
                    let sum = modes.between(zs, zr);
                    output(
                        ranges_m
                            .clone()
                            .map(|r| tl(sum.coherent_intensity(r)))
                            .collect(),
                        ranges_m.map(|r| tl(sum.incoherent_intensity(r))).collect(),
                        modes.mode_count(),
                        modes.wavenumbers(),
                    )
                }
            }
        }
    })
}

/// A depth flag that must be given and positive.
fn value_positive(value: Option<f64>, flag: &str) -> Result<f64> {
    let z = value.with_context(|| format!("--model modes needs {flag}"))?;
    ensure!(z.is_finite() && z > 0.0, "{flag} must be > 0 m, got {z}");
    Ok(z)
}

/// The path of `--bathymetry` (km, m) from the source at `depth_m`: a point at range 0 must
/// agree with --depth, and one is added there if absent.
fn bathymetry_path(depth_m: f64, points_km: &[(f64, f64)]) -> Result<DepthAlongRange> {
    let mut points: Vec<(f64, f64)> = points_km.iter().map(|&(r, d)| (r * 1000.0, d)).collect();
    match points.first() {
        Some(&(0.0, d)) => ensure!(
            d == depth_m,
            "--bathymetry starts at 0 km with {d} m but --depth is {depth_m} m"
        ),
        _ => points.insert(0, (0.0, depth_m)),
    }
    DepthAlongRange::new(points).map_err(flag_error)
}

/// `auvnet tl`: prints one JSON object.
pub fn tl(args: &TlArgs) -> Result<()> {
    let output = transmission_loss(args)?;
    crate::print_json(&output)?;
    Ok(())
}

// ---------------------------------------------------------------------------------------
// auvnet bench pd

/// The built-in workload of `auvnet bench pd`: the SPEC's Ligurian-shelf proposal (3 kHz,
/// sand, flux propagation, Swerling I) in the paper's 10 x 10 km area with the source at
/// (7, 6) km, and three receivers for the accuracy grid: near the source, on it, and far.
const BUILT_IN_PD_WORKLOAD: &str = r#"
area = { x_min_m = 0.0, x_max_m = 10000.0, y_min_m = 0.0, y_max_m = 10000.0 }
source_m = [7000.0, 6000.0]
receivers_m = [[6500.0, 5500.0], [7000.0, 6000.0], [2000.0, 9000.0]]

[environment]
water_depth_m = 100.0
sound_speed_profile = [{ depth_m = 0.0, speed_m_s = 1500.0 }]
bottom = { sound_speed_m_s = 1650.0, density_g_cm3 = 1.9, attenuation_db_per_wavelength = 0.8 }
volume_absorption = true

[sonar]
frequency_hz = 3000.0
source_level_db = 205.0
bandwidth_hz = 500.0
pulse_length_s = 1.0
target_strength_db = 15.0
lambert_db = -27.0
noise_level_db = 55.0
array_gain_db = 10.0
receiver_beam_width_deg = 6.0
false_alarm_probability = 1e-4
direct_blast_guard_s = 0.2
detector = "swerling1"
propagation = "flux"
"#;

/// A P_D benchmark workload: the acoustics and the geometry they are evaluated over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdWorkload {
    pub area: Area,
    pub source_m: [f64; 2],
    /// Receivers of the accuracy grid.
    pub receivers_m: Vec<[f64; 2]>,
    pub environment: EnvironmentConfig,
    pub sonar: SonarConfig,
    /// The scenario's `[bathymetry]` grid: with `propagation = "modes"` both legs follow it.
    #[serde(default)]
    pub bathymetry: Option<Bathymetry>,
}

#[derive(Debug, Args)]
pub struct BenchPdArgs {
    /// A TOML workload (area, source_m, receivers_m, [environment], [sonar]); the built-in
    /// 3 kHz shelf workload when absent.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Timed evaluations per run.
    #[arg(long, default_value_t = 20_000_000)]
    pub evaluations: usize,
    /// Distinct random geometries the timed loop cycles through (a power of two).
    #[arg(long, default_value_t = 4096)]
    pub geometries: usize,
    /// Seed of the random geometries.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Points per side of the accuracy grid over the area.
    #[arg(long, default_value_t = 101)]
    pub grid: usize,
    /// Timed runs; the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Spacing of the depth classes of the bathymetric tables, m (the scenarios use the
    /// built-in default).
    #[arg(long, value_name = "M", default_value_t = DEPTH_CLASS_STEP_M)]
    pub depth_class_m: f64,
    /// Random targets (uniform over the area) at which, for every receiver, the
    /// bathymetric tables are compared with the exact per-leg evaluation (a few local-mode
    /// solves each: slow).
    #[arg(long, default_value_t = 40)]
    pub reference_targets: usize,
}

/// The bathymetric tables against the exact per-leg evaluation (adiabatic modes along
/// the grid's depth under each leg).
#[derive(Debug, Serialize)]
pub struct PdBathymetryReport {
    pub depth_class_m: f64,
    pub classes: usize,
    /// Trapped modes in the shallowest and the deepest class.
    pub modes_shallowest: usize,
    pub modes_deepest: usize,
    pub table_entries: usize,
    pub reference_targets: usize,
    /// Legs compared (source legs and receiver legs).
    pub reference_legs: usize,
    pub reference_solves: usize,
    pub reference_ms: f64,
    /// |P_D(tables) - P_D(exact legs)| over the targets and receivers.
    pub max_abs_error: f64,
    pub mean_abs_error: f64,
    /// |TL(tables) - TL(exact leg)|, dB, over every leg compared.
    pub max_leg_error_db: f64,
    pub mean_leg_error_db: f64,
    /// What ignoring the grid costs: |P_D(range-only at the source's depth) - P_D(exact
    /// legs)| at the same points.
    pub range_only_max_abs_error: f64,
    pub range_only_mean_abs_error: f64,
}

#[derive(Debug, Serialize)]
pub struct PdGridReport {
    pub nx: usize,
    pub ny: usize,
    pub area: Area,
    pub source_m: [f64; 2],
    pub receivers_m: Vec<[f64; 2]>,
    pub points: usize,
    /// Grid points outside the direct-blast zone with exact P_D above 0.01.
    pub points_detectable: usize,
}

#[derive(Debug, Serialize)]
pub struct PdBenchReport {
    pub benchmark: &'static str,
    pub ns_per_eval: f64,
    pub max_abs_error: f64,
    pub mean_abs_error: f64,
    pub grid: PdGridReport,
    pub evaluations: usize,
    pub repeat: usize,
    pub geometries: usize,
    pub seed: u64,
    /// Share of the timed geometries inside the direct-blast zone (answered early).
    pub blanked_fraction: f64,
    pub propagation: PropagationKind,
    pub table_step_m: f64,
    pub table_max_range_m: f64,
    pub table_build_ms: f64,
    /// With a bathymetry grid and modes: the legs along it (the timed loop and the
    /// grid above then use them; the grid's "exact" is the range-only exact path).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bathymetry: Option<PdBathymetryReport>,
}

fn load_workload(path: Option<&Path>) -> Result<PdWorkload> {
    let text = match path {
        Some(path) => {
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?
        }
        None => BUILT_IN_PD_WORKLOAD.to_string(),
    };
    let workload: PdWorkload = toml::from_str(&text).context("parsing the P_D workload")?;
    workload.area.validate().map_err(|e| anyhow!("area.{e}"))?;
    Ok(workload)
}

pub fn benchmark_pd(args: &BenchPdArgs) -> Result<PdBenchReport> {
    ensure!(args.evaluations > 0, "--evaluations must be at least 1");
    ensure!(
        args.geometries.is_power_of_two(),
        "--geometries must be a power of two"
    );
    ensure!(args.grid >= 2, "--grid must be at least 2");
    ensure!(args.repeat > 0, "--repeat must be at least 1");
    let workload = load_workload(args.config.as_deref())?;
    let area = workload.area;
    let source = Vec2::new(workload.source_m[0], workload.source_m[1]);

    let started = Instant::now();
    let model = AcousticModel::for_scenario(
        &workload.environment,
        &workload.sonar,
        &area,
        workload.bathymetry.as_ref(),
        source,
        args.depth_class_m,
    )?;
    let table_build_ms = started.elapsed().as_secs_f64() * 1e3;
    let bathymetry = match (&workload.bathymetry, model.bathymetric()) {
        (Some(grid), Some(_)) => Some(bathymetric_accuracy(&workload, grid, &model, args, source)?),
        _ => None,
    };

    // Accuracy: the tabulated path against the exact one over a grid per receiver.
    let (mut worst, mut total, mut points, mut detectable) = (0.0f64, 0.0, 0usize, 0usize);
    for rx in &workload.receivers_m {
        let receiver = receiver_at(Vec2::new(rx[0], rx[1]), 0.0);
        for (x, y) in grid_points(&area, args.grid, args.grid) {
            let target = State::new(x, 0.0, y, 0.0);
            // The range-only table against its exact path (the bathymetric legs are
            // measured against theirs below).
            let fast = model
                .tabulated()
                .detection_probability(&target, &receiver, source);
            let exact = model
                .exact()
                .detection_probability(&target, &receiver, source);
            let error = (fast - exact).abs();
            worst = worst.max(error);
            total += error;
            points += 1;
            detectable += usize::from(exact > 0.01);
        }
    }

    // Cost: random targets and receivers over the area, one fixed source.
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(args.seed);
    let geometries: Vec<(State, Receiver)> = (0..args.geometries)
        .map(|_| {
            let target = area.sample_uniform(&mut rng);
            let receiver = area.sample_uniform(&mut rng);
            let heading = rng.random::<f64>() * std::f64::consts::TAU;
            (
                State::new(target.x, 0.0, target.y, 0.0),
                receiver_at(receiver, heading),
            )
        })
        .collect();
    let blanked = geometries
        .iter()
        .filter(|(target, receiver)| {
            let x = Vec2::new(target[0], target[2]);
            (x - source).norm() + (x - receiver.position).norm()
                < (receiver.position - source).norm() + model.exact().blanking_distance_m()
        })
        .count();
    let mask = args.geometries - 1;
    let mut timings = Vec::with_capacity(args.repeat);
    for _ in 0..args.repeat {
        let started = Instant::now();
        let mut sum = 0.0;
        for k in 0..args.evaluations {
            let (target, receiver) = &geometries[k & mask];
            sum += model.detection_probability(
                black_box(target),
                black_box(receiver),
                black_box(source),
            );
        }
        black_box(sum);
        timings.push(started.elapsed().as_secs_f64() * 1e9 / args.evaluations as f64);
    }
    timings.sort_by(f64::total_cmp);

    Ok(PdBenchReport {
        benchmark: "pd",
        ns_per_eval: timings[timings.len() / 2],
        max_abs_error: worst,
        mean_abs_error: total / points as f64,
        grid: PdGridReport {
            nx: args.grid,
            ny: args.grid,
            area,
            source_m: workload.source_m,
            receivers_m: workload.receivers_m.clone(),
            points,
            points_detectable: detectable,
        },
        evaluations: args.evaluations,
        repeat: args.repeat,
        geometries: args.geometries,
        seed: args.seed,
        blanked_fraction: blanked as f64 / args.geometries as f64,
        propagation: workload.sonar.propagation,
        table_step_m: model.tabulated().step_m(),
        table_max_range_m: model.tabulated().max_range_m(),
        table_build_ms,
        bathymetry,
    })
}

/// The bathymetric tables of `model` against [`LegReference`] at random targets.
fn bathymetric_accuracy(
    workload: &PdWorkload,
    grid: &Bathymetry,
    model: &AcousticModel,
    args: &BenchPdArgs,
    source: Vec2,
) -> Result<PdBathymetryReport> {
    let legs = model
        .bathymetric()
        .expect("called with a bathymetric model");
    let sonar = &workload.sonar;
    let depth = |d: Option<f64>| d.unwrap_or_default();
    let (zs, zr, zt) = (
        depth(sonar.source_depth_m),
        depth(sonar.receiver_depth_m),
        depth(sonar.target_depth_m),
    );
    let exact = model.exact();
    let mut reference = LegReference::new(
        &workload.environment.sound_speed_profile,
        workload.environment.bottom,
        sonar.frequency_hz,
        exact.waveguide().absorption_db_per_m,
        grid,
    );
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(args.seed.wrapping_add(0x5eed));
    let started = Instant::now();
    let (mut worst, mut total, mut worst_flat, mut total_flat) = (0.0f64, 0.0, 0.0f64, 0.0);
    let (mut leg_worst, mut leg_total, mut leg_count, mut points) = (0.0f64, 0.0, 0usize, 0usize);
    let db = |a: f64, b: f64| (10.0 * (a / b).log10()).abs();
    for _ in 0..args.reference_targets {
        let target = workload.area.sample_uniform(&mut rng);
        let state = State::new(target.x, 0.0, target.y, 0.0);
        let source_leg = reference.scaled_intensity(source, zs, target, zt)?;
        for rx in &workload.receivers_m {
            let receiver = Vec2::new(rx[0], rx[1]);
            let receiver_leg = reference.scaled_intensity(receiver, zr, target, zt)?;
            let (r1, r2) = ((target - source).norm(), (target - receiver).norm());
            if let Some((t1, t2)) = legs.scaled_intensities(target, receiver, r1, r2) {
                for (t, e) in [(t1, source_leg), (t2, receiver_leg)] {
                    let error = db(t, e);
                    leg_worst = leg_worst.max(error);
                    leg_total += error;
                    leg_count += 1;
                }
            }
            let truth = exact.detection_probability_with(
                target,
                receiver,
                source,
                source_leg,
                receiver_leg,
            );
            let at = receiver_at(receiver, 0.0);
            let fast = model.detection_probability(&state, &at, source);
            let flat = model.tabulated().detection_probability(&state, &at, source);
            worst = worst.max((fast - truth).abs());
            total += (fast - truth).abs();
            worst_flat = worst_flat.max((flat - truth).abs());
            total_flat += (flat - truth).abs();
            points += 1;
        }
    }
    let counts = legs.mode_counts();
    let n = points.max(1) as f64;
    Ok(PdBathymetryReport {
        depth_class_m: args.depth_class_m,
        classes: legs.classes(),
        modes_shallowest: counts[0],
        modes_deepest: counts[counts.len() - 1],
        table_entries: legs.entries(),
        reference_targets: args.reference_targets,
        reference_legs: leg_count,
        reference_solves: reference.solves,
        reference_ms: started.elapsed().as_secs_f64() * 1e3,
        max_abs_error: worst,
        mean_abs_error: total / n,
        max_leg_error_db: leg_worst,
        mean_leg_error_db: leg_total / leg_count.max(1) as f64,
        range_only_max_abs_error: worst_flat,
        range_only_mean_abs_error: total_flat / n,
    })
}

/// `auvnet bench pd`: prints one JSON object.
pub fn bench_pd(args: &BenchPdArgs) -> Result<()> {
    let report = benchmark_pd(args)?;
    crate::print_json(&report)?;
    Ok(())
}

fn receiver_at(position: Vec2, heading_rad: f64) -> Receiver {
    Receiver {
        position,
        heading_rad,
        kind: ArrayKind::TowedLine,
    }
}

/// `nx` x `ny` points spanning `area`, edges included, row by row from the south-west.
fn grid_points(area: &Area, nx: usize, ny: usize) -> impl Iterator<Item = (f64, f64)> + '_ {
    (0..ny).flat_map(move |j| {
        (0..nx).map(move |i| {
            (
                area.x_min_m + area.width_m() * i as f64 / (nx - 1) as f64,
                area.y_min_m + area.height_m() * j as f64 / (ny - 1) as f64,
            )
        })
    })
}

// ---------------------------------------------------------------------------------------
// The P_D map

/// Cells along the longer side of the map.
const MAP_CELLS: usize = 200;
/// Width of the map's plotting area, pixels; the height follows the area's aspect.
const MAP_PLOT_WIDTH_PX: u32 = 760;
const COLOUR_BAR_WIDTH_PX: u32 = 130;

/// P_D at the cell centres of a grid over `area`: (x_m, y_m, pd), row by row from the
/// south-west, with the number of cells along x and y.
fn pd_cells(
    model: &dyn DetectionModel,
    area: &Area,
    source: Vec2,
    receiver: &Receiver,
) -> (usize, usize, Vec<(f64, f64, f64)>) {
    let longer = area.width_m().max(area.height_m());
    let cell = longer / MAP_CELLS as f64;
    let nx = ((area.width_m() / cell).round() as usize).max(1);
    let ny = ((area.height_m() / cell).round() as usize).max(1);
    let (dx, dy) = (area.width_m() / nx as f64, area.height_m() / ny as f64);
    let mut cells = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            let x = area.x_min_m + (i as f64 + 0.5) * dx;
            let y = area.y_min_m + (j as f64 + 0.5) * dy;
            let pd = model.detection_probability(&State::new(x, 0.0, y, 0.0), receiver, source);
            cells.push((x, y, pd));
        }
    }
    (nx, ny, cells)
}

fn drawing_error<E: std::error::Error + Send + Sync>(
    error: DrawingAreaErrorKind<E>,
) -> anyhow::Error {
    anyhow!("drawing the P_D map: {error}")
}

/// Writes the P_D map of `model` over `area` for one receiver as a PNG heat map (source,
/// receiver with its heading, and `track` if given, marked; colour bar; axes in km: the
/// paper's Fig. 3), and as CSV (`x_m,y_m,pd` at the cell centres) beside it with the same
/// stem.
pub fn write_pd_map(
    model: &dyn DetectionModel,
    area: Area,
    source: Vec2,
    receiver: Receiver,
    track: Option<&[Vec2]>,
    png_path: &Path,
) -> Result<()> {
    area.validate().map_err(|e| anyhow!("area.{e}"))?;
    register_font()?;
    let (nx, ny, cells) = pd_cells(model, &area, source, &receiver);
    if let Some(bad) = cells.iter().find(|c| !(0.0..=1.0).contains(&c.2)) {
        bail!(
            "the detection model gave P_D = {} at ({}, {}) m",
            bad.2,
            bad.0,
            bad.1
        );
    }

    let csv_path = png_path.with_extension("csv");
    let mut csv = String::with_capacity(cells.len() * 32);
    csv.push_str("x_m,y_m,pd\n");
    for (x, y, pd) in &cells {
        writeln!(csv, "{x:.1},{y:.1},{pd:.6}")?;
    }
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;

    let plot_height = ((MAP_PLOT_WIDTH_PX as f64 * area.height_m() / area.width_m()).round()
        as u32)
        .clamp(240, 1400);
    // Room around the plot for the caption, the axes and their labels.
    let width = MAP_PLOT_WIDTH_PX + 110 + COLOUR_BAR_WIDTH_PX;
    let height = plot_height + 120;
    let root = BitMapBackend::new(png_path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing_error)?;
    let (map_area, bar_area) = root.split_horizontally(width - COLOUR_BAR_WIDTH_PX);

    let km = |m: f64| m / 1000.0;
    let (x0, x1) = (km(area.x_min_m), km(area.x_max_m));
    let (y0, y1) = (km(area.y_min_m), km(area.y_max_m));
    let caption = format!(
        "P_D, receiver at ({:.2}, {:.2}) km heading {:.0} deg",
        km(receiver.position.x),
        km(receiver.position.y),
        receiver.heading_rad.to_degrees()
    );
    let mut chart = ChartBuilder::on(&map_area)
        .caption(caption, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(drawing_error)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (km)")
        .y_desc("y (km)")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(drawing_error)?;

    let (dx, dy) = (
        km(area.width_m()) / nx as f64,
        km(area.height_m()) / ny as f64,
    );
    chart
        .draw_series(cells.iter().map(|&(x, y, pd)| {
            let (cx, cy) = (km(x), km(y));
            Rectangle::new(
                [
                    (cx - 0.5 * dx, cy - 0.5 * dy),
                    (cx + 0.5 * dx, cy + 0.5 * dy),
                ],
                ViridisRGB::get_color(pd).filled(),
            )
        }))
        .map_err(drawing_error)?;

    let marker = (km(area.width_m().max(area.height_m())) / 40.0).max(1e-9);
    if let Some(track) = track.filter(|t| !t.is_empty()) {
        let points: Vec<(f64, f64)> = track.iter().map(|p| (km(p.x), km(p.y))).collect();
        chart
            .draw_series(LineSeries::new(points.iter().copied(), RED.stroke_width(3)))
            .map_err(drawing_error)?
            .label("target track")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
        chart
            .draw_series(std::iter::once(Cross::new(
                points[0],
                7,
                RED.stroke_width(3),
            )))
            .map_err(drawing_error)?;
    }
    // Markers white on a black rim, to stand out on every colour of the map.
    let (sx, sy) = (km(source.x), km(source.y));
    chart
        .draw_series(std::iter::once(TriangleMarker::new(
            (sx, sy),
            14,
            BLACK.filled(),
        )))
        .map_err(drawing_error)?;
    chart
        .draw_series(std::iter::once(TriangleMarker::new(
            (sx, sy),
            10,
            WHITE.filled(),
        )))
        .map_err(drawing_error)?
        .label("source")
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 7, WHITE.filled()));
    let (rx, ry) = (km(receiver.position.x), km(receiver.position.y));
    // The array's axis: a line from the receiver along its heading.
    let (hx, hy) = (
        rx + 2.0 * marker * receiver.heading_rad.cos(),
        ry + 2.0 * marker * receiver.heading_rad.sin(),
    );
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(rx, ry), (hx, hy)],
            BLACK.stroke_width(5),
        )))
        .map_err(drawing_error)?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(rx, ry), (hx, hy)],
            WHITE.stroke_width(3),
        )))
        .map_err(drawing_error)?;
    chart
        .draw_series(std::iter::once(Circle::new((rx, ry), 9, BLACK.filled())))
        .map_err(drawing_error)?;
    chart
        .draw_series(std::iter::once(Circle::new((rx, ry), 7, WHITE.filled())))
        .map_err(drawing_error)?
        .label("receiver (line: heading)")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, WHITE.filled()));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(BLACK.mix(0.55))
        .border_style(WHITE)
        .label_font(("sans-serif", 15).into_font().color(&WHITE))
        .draw()
        .map_err(drawing_error)?;

    // The colour bar: P_D from 0 to 1 on the same scale as the map.
    let mut bar = ChartBuilder::on(&bar_area)
        .margin_top(46)
        .margin_bottom(62)
        .margin_right(10)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0f64..1.0f64, 0.0f64..1.0f64)
        .map_err(drawing_error)?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_desc("P_D")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .y_label_formatter(&|v| format!("{v:.1}"))
        .draw()
        .map_err(drawing_error)?;
    const BAR_STEPS: usize = 256;
    bar.draw_series((0..BAR_STEPS).map(|i| {
        let (a, b) = (
            i as f64 / BAR_STEPS as f64,
            (i + 1) as f64 / BAR_STEPS as f64,
        );
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            ViridisRGB::get_color(0.5 * (a + b)).filled(),
        )
    }))
    .map_err(drawing_error)?;

    root.present().map_err(drawing_error)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse_as_lists_and_steps() {
        assert_eq!(parse_ranges_km("1,2.5, 4").unwrap().0, vec![1.0, 2.5, 4.0]);
        assert_eq!(parse_ranges_km("1:10:1").unwrap().0.len(), 10);
        let r = parse_ranges_km("0.5:1.0:0.1").unwrap().0;
        assert_eq!(r.len(), 6);
        assert!((r[5] - 1.0).abs() < 1e-12);
        for bad in [
            "", "1:2", "1:0:1", "1:2:0", "0,1", "a", "1:2:-1", "-1", "1:NaN:1", "1:inf:1",
        ] {
            assert!(parse_ranges_km(bad).is_err(), "{bad:?} parsed");
        }
    }

    fn shelf_args(model: TlModel) -> TlArgs {
        TlArgs {
            model,
            frequency: 3000.0,
            depth: 100.0,
            sound_speed: Some(1500.0),
            ssp: None,
            bathymetry: None,
            bottom_speed: 1650.0,
            bottom_density: 1.9,
            bottom_attenuation: 0.8,
            source_depth: Some(30.0),
            receiver_depth: Some(50.0),
            ranges_km: parse_ranges_km("1,5,10").unwrap(),
            volume_absorption: false,
        }
    }

    #[test]
    fn tl_reports_the_reference_numbers() {
        // shared/reference: flux_exact 51.58, 61.31, 65.98 dB; incoh_analytic 51.81, 61.35, 66.02.
        let flux = transmission_loss(&shelf_args(TlModel::Flux)).unwrap();
        for (got, want) in flux.tl_db.iter().zip([51.58, 61.31, 65.98]) {
            assert!((got - want).abs() < 0.02, "{got} vs {want}");
        }
        let json = serde_json::to_value(&flux).unwrap();
        assert_eq!(json["model"], "flux");
        assert!(json.get("modes").is_none() && json.get("tl_incoherent_db").is_none());

        let modes = transmission_loss(&shelf_args(TlModel::Modes)).unwrap();
        assert_eq!(modes.modes, Some(167));
        let incoherent = modes.tl_incoherent_db.as_ref().unwrap();
        for (got, want) in incoherent.iter().zip([51.81, 61.35, 66.02]) {
            assert!((got - want).abs() < 0.02, "{got} vs {want}");
        }
        let json = serde_json::to_value(&modes).unwrap();
        assert_eq!(json["range_km"], serde_json::json!([1.0, 5.0, 10.0]));
        assert_eq!(json["tl_db"].as_array().unwrap().len(), 3);

        let mut absorbing = shelf_args(TlModel::Flux);
        absorbing.volume_absorption = true;
        let wet = transmission_loss(&absorbing).unwrap();
        assert!((wet.tl_db[2] - flux.tl_db[2] - 2.009).abs() < 0.01);
    }

    fn summer_args() -> TlArgs {
        TlArgs {
            frequency: 1000.0,
            depth: 120.0,
            sound_speed: None,
            ssp: Some(parse_ssp("0:1536,12:1535.5,20:1528,30:1515,45:1508.5,120:1507").unwrap()),
            bottom_speed: 1600.0,
            bottom_density: 1.8,
            bottom_attenuation: 0.5,
            source_depth: Some(30.0),
            receiver_depth: Some(50.0),
            ranges_km: parse_ranges_km("1,5").unwrap(),
            ..shelf_args(TlModel::Modes)
        }
    }

    #[test]
    fn tl_follows_a_profile_and_a_bathymetry() {
        // reference/ssp: KRAKEN's first and last of 51 wavenumbers.
        let flat = transmission_loss(&summer_args()).unwrap();
        assert_eq!(flat.modes, Some(51));
        let k = flat.wavenumbers.as_ref().unwrap();
        assert!((k[0] / 4.1677308802 - 1.0).abs() < 1e-5, "{}", k[0]);
        assert!((k[50] / 3.9332511957 - 1.0).abs() < 1e-5, "{}", k[50]);
        assert!(k.windows(2).all(|w| w[0] > w[1]));
        let json = serde_json::to_value(&flat).unwrap();
        for key in [
            "model",
            "range_km",
            "tl_db",
            "tl_incoherent_db",
            "modes",
            "wavenumbers",
        ] {
            assert!(json.get(key).is_some(), "{key} missing");
        }
        // A bathymetry that stays at 120 m is the flat case; one rising to 57 m loses modes
        // and energy.
        let mut level = summer_args();
        level.bathymetry = Some(parse_bathymetry("10.5:120").unwrap());
        let same = transmission_loss(&level).unwrap();
        for (a, b) in same.tl_db.iter().zip(&flat.tl_db) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let mut upslope = summer_args();
        upslope.receiver_depth = Some(40.0);
        upslope.bathymetry = Some(parse_bathymetry("0:120,10.5:57").unwrap());
        let slope = transmission_loss(&upslope).unwrap();
        assert_eq!(slope.modes, Some(51));
        // The flux model through the profile.
        let mut flux = summer_args();
        flux.model = TlModel::Flux;
        let rays = transmission_loss(&flux).unwrap();
        assert!(rays.wavenumbers.is_none() && rays.tl_db[1] > rays.tl_db[0]);
        flux.bathymetry = Some(parse_bathymetry("10:60").unwrap());
        assert!(transmission_loss(&flux)
            .unwrap_err()
            .to_string()
            .contains("--model modes"));
        let mut bad = summer_args();
        bad.bathymetry = Some(parse_bathymetry("0:100,5:60").unwrap());
        assert!(transmission_loss(&bad)
            .unwrap_err()
            .to_string()
            .contains("--depth"));
        bad.bathymetry = Some(parse_bathymetry("5:60,4:50").unwrap());
        let err = transmission_loss(&bad).unwrap_err().to_string();
        assert!(err.contains("--bathymetry"), "{err}");
        for text in ["", "1", "1:2:3", "a:1", "1:inf"] {
            assert!(parse_ssp(text).is_err(), "{text:?} parsed");
        }
    }

    #[test]
    fn tl_rejects_bad_inputs_by_flag() {
        let mut args = shelf_args(TlModel::Flux);
        args.bottom_speed = 1400.0;
        let err = transmission_loss(&args).unwrap_err().to_string();
        assert!(err.contains("--bottom-speed"), "{err}");
        let mut args = shelf_args(TlModel::Modes);
        args.receiver_depth = None;
        let err = transmission_loss(&args).unwrap_err().to_string();
        assert!(err.contains("--receiver-depth"), "{err}");
        let mut args = shelf_args(TlModel::Modes);
        args.source_depth = Some(120.0);
        assert!(transmission_loss(&args).is_err());
    }

    #[test]
    fn bench_reports_cost_and_accuracy() {
        let args = BenchPdArgs {
            config: None,
            evaluations: 20_000,
            geometries: 1024,
            seed: 3,
            grid: 21,
            repeat: 1,
            depth_class_m: DEPTH_CLASS_STEP_M,
            reference_targets: 0,
        };
        let report = benchmark_pd(&args).unwrap();
        assert!(report.ns_per_eval > 0.0);
        assert!(report.max_abs_error < 0.01, "{report:?}");
        assert_eq!(report.grid.points, 3 * 21 * 21);
        assert!(report.grid.points_detectable > 100);
        assert!(report.blanked_fraction > 0.0 && report.blanked_fraction < 0.5);
        let json = serde_json::to_value(&report).unwrap();
        assert!(json["ns_per_eval"].is_number() && json["max_abs_error"].is_number());
    }

    #[test]
    fn pd_map_writes_a_png_and_its_csv() {
        let workload = load_workload(None).unwrap();
        let model = AcousticModel::for_area(&workload.environment, &workload.sonar, &workload.area)
            .unwrap();
        let dir = std::env::temp_dir().join(format!("auvnet-pdmap-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("map.png");
        let track: Vec<Vec2> = (0..20)
            .map(|k| Vec2::new(1000.0, 500.0 + 300.0 * k as f64))
            .collect();
        let receiver = receiver_at(Vec2::new(6500.0, 5500.0), 0.5);
        write_pd_map(
            &model,
            workload.area,
            Vec2::new(7000.0, 6000.0),
            receiver,
            Some(&track),
            &png,
        )
        .unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let csv = std::fs::read_to_string(dir.join("map.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some("x_m,y_m,pd"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), MAP_CELLS * MAP_CELLS);
        assert!(rows
            .iter()
            .all(|r| r.len() == 3 && (0.0..=1.0).contains(&r[2])));
        assert!(rows.iter().any(|r| r[2] == 0.0) && rows.iter().any(|r| r[2] > 0.9));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
