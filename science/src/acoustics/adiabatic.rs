//! Range dependence by adiabatic normal modes (as ARTEMIS; Jensen, Kuperman, Porter,
//! Schmidt, Computational Ocean Acoustics, sec. 5.10): along the path from a source to a
//! receiver the water depth follows a bathymetry, the local modes follow the depth, and
//! each mode keeps its energy, accumulating phase int k_m dr and attenuation int Im k_m dr:
//!
//!   p(r, z) / p0 = sqrt(2 pi / r) sum_m psi_m(z_s; 0) psi_m(z; r) e^(i int_0^r k_m) / sqrt(kbar_m),
//!
//! kbar_m the range mean of k_m. The local modes are solved at range nodes no more than
//! [`DEPTH_STEP_M`] of depth apart; between nodes k_m, Im k_m and psi_m(z) are linear in
//! range, so the phase integral is exact for them.
//!
//! # Where the approximation stops holding, and what the model does there
//! Adiabatic modes neglect the coupling between modes, B_mn = int psi_n d psi_m / dr dz,
//! against their wavenumber difference: the approximation holds while the waveguide
//! changes little over a mode's beat length 2 pi / (k_m - k_n) for its neighbours, i.e. on
//! gentle slopes (the tenths of a degree of a shelf; validated against RAM on a 0.34 degree
//! upslope) and fails on steep ones (a few degrees, escarpments, seamounts), where energy
//! moves between modes. It also fails for a mode approaching cutoff upslope: there it
//! couples to the bottom's continuum and its energy leaves the water. The model does the
//! physical limit of that: a mode that stops being trapped at the next node fades out
//! (its shape goes linearly to zero across the interval) and is gone beyond, its energy
//! counted as lost into the bottom; modes born downslope are never excited by the source
//! and are not summed. No coupling is carried anywhere.

use nalgebra::Complex;

use super::column::WaterColumn;
use super::environment::{BottomConfig, SoundSpeedPoint, WATER_DENSITY_G_CM3};
use super::profile_modes::ProfileModes;
use super::quadrature::beat_resolved_mean;
use crate::config::ConfigError;

/// Largest change of depth between two range nodes, m: kr depends smoothly on depth, and
/// half a metre keeps the phase error of its linear interpolation well below a radian over
/// 10 km of the 1 kHz shelf.
pub const DEPTH_STEP_M: f64 = 0.5;

/// Water depth along the range from the source: (range m, depth m) points, linear between,
/// constant beyond the last; the first is at range 0 (the source).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthAlongRange {
    points: Vec<(f64, f64)>,
}

impl DepthAlongRange {
    /// Errors name `bathymetry[i]`: ranges must start at 0 and increase, depths be > 0.
    pub fn new(points: Vec<(f64, f64)>) -> Result<Self, ConfigError> {
        if points.is_empty() {
            return Err(ConfigError::new(
                "bathymetry",
                "needs at least one (range, depth) point",
            ));
        }
        let mut previous = -1.0;
        for (i, &(r, d)) in points.iter().enumerate() {
            let field = format!("bathymetry[{i}]");
            if !(r.is_finite() && d.is_finite() && d > 0.0) {
                return Err(ConfigError::new(
                    field,
                    format!("range and depth must be finite, depth > 0, got {r} m, {d} m"),
                ));
            }
            if i == 0 && r != 0.0 {
                return Err(ConfigError::new(
                    field,
                    format!("the first point must be at the source (range 0), got {r} m"),
                ));
            }
            if r <= previous {
                return Err(ConfigError::new(
                    field,
                    format!("ranges must increase ({r} m follows {previous} m)"),
                ));
            }
            previous = r;
        }
        Ok(Self { points })
    }

    pub fn flat(depth_m: f64) -> Self {
        Self {
            points: vec![(0.0, depth_m)],
        }
    }

    pub fn points(&self) -> &[(f64, f64)] {
        &self.points
    }

    /// The depth at `range_m`.
    pub fn depth_at(&self, range_m: f64) -> f64 {
        let i = self.points.partition_point(|&(r, _)| r <= range_m);
        if i == 0 {
            return self.points[0].1;
        }
        if i == self.points.len() {
            return self.points[i - 1].1;
        }
        let ((r0, d0), (r1, d1)) = (self.points[i - 1], self.points[i]);
        d0 + (d1 - d0) * (range_m - r0) / (r1 - r0)
    }

    /// Range nodes from 0 to `max_range_m`: every bathymetry point, and enough between them
    /// that the depth changes by at most [`DEPTH_STEP_M`] from one to the next.
    fn nodes(&self, max_range_m: f64) -> Vec<f64> {
        let mut nodes = vec![0.0];
        let mut corners: Vec<(f64, f64)> = self
            .points
            .iter()
            .copied()
            .take_while(|&(r, _)| r < max_range_m)
            .collect();
        corners.push((max_range_m, self.depth_at(max_range_m)));
        for pair in corners.windows(2) {
            let ((r0, d0), (r1, d1)) = (pair[0], pair[1]);
            let n = ((d1 - d0).abs() / DEPTH_STEP_M).ceil().max(1.0) as usize;
            nodes.extend((1..=n).map(|i| r0 + (r1 - r0) * i as f64 / n as f64));
        }
        nodes
    }
}

/// The modes of one range node, with the shapes at the receiver depth only.
#[derive(Debug, Clone, PartialEq)]
struct RangeNode {
    range_m: f64,
    wavenumbers: Vec<f64>,
    attenuations: Vec<f64>,
    receiver_shapes: Vec<f64>,
}

/// The adiabatic mode field from one source depth to one receiver depth along a path.
#[derive(Debug, Clone, PartialEq)]
pub struct AdiabaticModes {
    source: ProfileModes,
    source_shapes: Vec<f64>,
    nodes: Vec<RangeNode>,
    /// Per node, per mode alive there: int_0^r_j k_m dr and int_0^r_j Im k_m dr.
    phases: Vec<Vec<(f64, f64)>>,
    absorption_db_per_m: f64,
}

/// One mode's state at a range: (psi at the receiver, phase, attenuation, mean k).
type ModeAt = (f64, f64, f64, f64);

impl AdiabaticModes {
    /// Solves the local modes of `profile` over `bottom` along `path` up to `max_range_m`.
    /// Errors name `frequency_hz` (no trapped mode at the source), `max_range_m`, or the
    /// source and receiver depths.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        profile: &[SoundSpeedPoint],
        bottom: &BottomConfig,
        frequency_hz: f64,
        absorption_db_per_m: f64,
        path: &DepthAlongRange,
        max_range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> Result<Self, ConfigError> {
        let mut solve = |depth: f64, _: bool| {
            ProfileModes::new(
                &WaterColumn::new(profile, depth),
                bottom,
                frequency_hz,
                absorption_db_per_m,
            )
        };
        Self::with_solver(
            &mut solve,
            absorption_db_per_m,
            path,
            max_range_m,
            source_depth_m,
            receiver_depth_m,
        )
    }

    /// As [`Self::new`], with the local modes at each range node from `solve(depth, end)`
    /// (`end` true at the first and last node): a caller that evaluates many paths over
    /// one profile can reuse the solutions of the nodes between the ends.
    pub fn with_solver(
        solve: &mut dyn FnMut(f64, bool) -> Result<ProfileModes, ConfigError>,
        absorption_db_per_m: f64,
        path: &DepthAlongRange,
        max_range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> Result<Self, ConfigError> {
        crate::config::positive("max_range_m", max_range_m)?;
        crate::config::positive("source_depth_m", source_depth_m)?;
        crate::config::positive("receiver_depth_m", receiver_depth_m)?;
        let source = solve(path.depth_at(0.0), true)?;
        if source_depth_m > source.depth_m() {
            return Err(ConfigError::new(
                "source_depth_m",
                format!(
                    "{source_depth_m} m is below the water depth at the source ({} m)",
                    source.depth_m()
                ),
            ));
        }
        let source_shapes: Vec<f64> = (0..source.mode_count())
            .map(|m| source.mode_function(m, source_depth_m))
            .collect();
        let mut nodes = Vec::new();
        let ranges = path.nodes(max_range_m);
        let last = ranges.len() - 1;
        for (j, &range_m) in ranges.iter().enumerate() {
            let depth = path.depth_at(range_m);
            let local = if range_m == 0.0 {
                Ok(source.clone())
            } else {
                solve(depth, j == last)
            };
            // A depth that traps nothing has lost every mode: an empty node.
            let node = match local {
                Ok(modes) => RangeNode {
                    range_m,
                    wavenumbers: modes.wavenumbers(),
                    attenuations: modes
                        .modes()
                        .iter()
                        .map(|m| m.attenuation_np_per_m)
                        .collect(),
                    receiver_shapes: (0..modes.mode_count())
                        .map(|m| modes.mode_function(m, receiver_depth_m))
                        .collect(),
                },
                Err(e) if e.field == "frequency_hz" => RangeNode {
                    range_m,
                    wavenumbers: Vec::new(),
                    attenuations: Vec::new(),
                    receiver_shapes: Vec::new(),
                },
                Err(e) => return Err(e),
            };
            nodes.push(node);
        }
        // A mode alive at node j + 1 must have been alive at j: modes cut off are gone.
        for j in 1..nodes.len() {
            let alive = nodes[j - 1].wavenumbers.len().min(source.mode_count());
            let node = &mut nodes[j];
            node.wavenumbers.truncate(alive);
            node.attenuations.truncate(alive);
            node.receiver_shapes.truncate(alive);
        }
        let mut phases = vec![vec![(0.0, 0.0); nodes[0].wavenumbers.len()]];
        for j in 1..nodes.len() {
            let (a, b) = (&nodes[j - 1], &nodes[j]);
            let dr = b.range_m - a.range_m;
            let next = (0..b.wavenumbers.len())
                .map(|m| {
                    let (phase, loss) = phases[j - 1][m];
                    (
                        phase + 0.5 * dr * (a.wavenumbers[m] + b.wavenumbers[m]),
                        loss + 0.5 * dr * (a.attenuations[m] + b.attenuations[m]),
                    )
                })
                .collect();
            phases.push(next);
        }
        Ok(Self {
            source,
            source_shapes,
            nodes,
            phases,
            absorption_db_per_m,
        })
    }

    /// The modes at the source.
    pub fn source_modes(&self) -> &ProfileModes {
        &self.source
    }

    /// How many of the source's modes are still trapped at `range_m`.
    pub fn modes_alive_at(&self, range_m: f64) -> usize {
        let j = self.segment(range_m);
        self.nodes[j].wavenumbers.len()
    }

    /// The node interval holding `range_m`: nodes[j] <= r < nodes[j + 1], the last node
    /// beyond the path's end.
    fn segment(&self, range_m: f64) -> usize {
        self.nodes
            .partition_point(|n| n.range_m <= range_m)
            .saturating_sub(1)
    }

    /// Calls `each` with every live mode's state at `range_m`.
    fn for_each_mode(&self, range_m: f64, mut each: impl FnMut(usize, ModeAt)) {
        let j = self.segment(range_m);
        let a = &self.nodes[j];
        let next = self.nodes.get(j + 1);
        let dr = range_m - a.range_m;
        let t = next.map_or(0.0, |b| dr / (b.range_m - a.range_m));
        for m in 0..a.wavenumbers.len() {
            // Beyond the last node, or fading out towards a node where the mode is gone.
            let (k1, att1, psi1) = match next {
                Some(b) if m < b.wavenumbers.len() => {
                    (b.wavenumbers[m], b.attenuations[m], b.receiver_shapes[m])
                }
                Some(_) => (a.wavenumbers[m], a.attenuations[m], 0.0),
                None => (a.wavenumbers[m], a.attenuations[m], a.receiver_shapes[m]),
            };
            let k = a.wavenumbers[m] + t * (k1 - a.wavenumbers[m]);
            let att = a.attenuations[m] + t * (att1 - a.attenuations[m]);
            let psi = a.receiver_shapes[m] + t * (psi1 - a.receiver_shapes[m]);
            let (phase0, loss0) = self.phases[j][m];
            let phase = phase0 + 0.5 * dr * (a.wavenumbers[m] + k);
            let loss = loss0 + 0.5 * dr * (a.attenuations[m] + att);
            let mean_k = if range_m > 0.0 {
                phase / range_m
            } else {
                a.wavenumbers[m]
            };
            each(m, (psi, phase, loss, mean_k));
        }
    }

    /// 2 pi / (rho_s^2 r) times volume absorption.
    fn scale(&self, range_m: f64) -> f64 {
        std::f64::consts::TAU / (WATER_DENSITY_G_CM3 * WATER_DENSITY_G_CM3) / range_m
            * 10f64.powf(-0.1 * self.absorption_db_per_m * range_m)
    }

    /// p / p0 at `range_m` (the constant phase dropped).
    pub fn pressure(&self, range_m: f64) -> Complex<f64> {
        let mut sum = Complex::new(0.0, 0.0);
        self.for_each_mode(range_m, |m, (psi, phase, loss, mean_k)| {
            let amplitude = self.source_shapes[m] * psi * (-loss).exp() / mean_k.sqrt();
            let (sin, cos) = phase.sin_cos();
            sum += Complex::new(cos, sin) * amplitude;
        });
        sum * self.scale(range_m).sqrt()
    }

    pub fn coherent_intensity(&self, range_m: f64) -> f64 {
        self.pressure(range_m).norm_sqr()
    }

    /// Mode powers added, phases dropped.
    pub fn incoherent_intensity(&self, range_m: f64) -> f64 {
        let mut sum = 0.0;
        self.for_each_mode(range_m, |m, (psi, _, loss, mean_k)| {
            let a = self.source_shapes[m] * psi;
            sum += a * a * (-2.0 * loss).exp() / mean_k;
        });
        sum * self.scale(range_m)
    }

    /// The coherent intensity averaged over [from, to]: Gauss-Legendre panels of half the
    /// shortest modal beat length at the source.
    pub fn range_averaged_intensity(&self, from_m: f64, to_m: f64) -> f64 {
        let k = self.source.wavenumbers();
        beat_resolved_mean(from_m, to_m, k[0] - k[k.len() - 1], |r| {
            self.coherent_intensity(r)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::silt as bottom;

    fn summer() -> Vec<SoundSpeedPoint> {
        [
            (0.0, 1536.0),
            (20.0, 1528.0),
            (45.0, 1508.5),
            (120.0, 1507.0),
        ]
        .into_iter()
        .map(|(depth_m, speed_m_s)| SoundSpeedPoint { depth_m, speed_m_s })
        .collect()
    }

    #[test]
    fn a_flat_path_is_the_range_independent_mode_sum() {
        let flat = AdiabaticModes::new(
            &summer(),
            &bottom(),
            500.0,
            0.0,
            &DepthAlongRange::new(vec![(0.0, 100.0), (3000.0, 100.0)]).unwrap(),
            6000.0,
            30.0,
            50.0,
        )
        .unwrap();
        let sum = flat.source_modes().between(30.0, 50.0);
        for r in [500.0, 2999.0, 3000.0, 4321.0, 6000.0, 8000.0] {
            let (a, b) = (flat.pressure(r), sum.pressure(r));
            assert!(
                (a - b).norm() < 1e-9 * b.norm().max(1e-6),
                "r {r}: {a} vs {b}"
            );
            let (a, b) = (flat.incoherent_intensity(r), sum.incoherent_intensity(r));
            assert!((a / b - 1.0).abs() < 1e-9, "r {r}");
        }
    }

    #[test]
    fn modes_cut_off_upslope_are_gone() {
        let path = DepthAlongRange::new(vec![(0.0, 100.0), (5000.0, 20.0)]).unwrap();
        let field =
            AdiabaticModes::new(&summer(), &bottom(), 500.0, 0.0, &path, 6000.0, 30.0, 10.0)
                .unwrap();
        let at_source = field.source_modes().mode_count();
        let mut previous = at_source;
        for r in [0.0, 1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 5500.0] {
            let alive = field.modes_alive_at(r);
            assert!(alive <= previous, "r {r}: {alive} after {previous}");
            previous = alive;
        }
        assert!(previous < at_source / 3, "{previous} of {at_source} left");
        assert!(field.incoherent_intensity(5500.0).is_finite());
    }

    #[test]
    fn bad_paths_name_the_point() {
        let err = DepthAlongRange::new(vec![(100.0, 50.0)]).unwrap_err();
        assert_eq!(err.field, "bathymetry[0]");
        let err = DepthAlongRange::new(vec![(0.0, 50.0), (0.0, 40.0)]).unwrap_err();
        assert_eq!(err.field, "bathymetry[1]");
        let err = DepthAlongRange::new(vec![(0.0, 50.0), (10.0, -4.0)]).unwrap_err();
        assert_eq!(err.field, "bathymetry[1]");
        assert_eq!(
            DepthAlongRange::new(vec![]).unwrap_err().field,
            "bathymetry"
        );
        let path = DepthAlongRange::new(vec![(0.0, 120.0), (10_500.0, 57.0)]).unwrap();
        assert!((path.depth_at(5250.0) - 88.5).abs() < 1e-12);
        assert_eq!(path.depth_at(20_000.0), 57.0);
    }
}
