//! The two legs of P_D (source to target, target to receiver) along the scenario's
//! bathymetry grid, the one navigation uses, by adiabatic modes ([`super::adiabatic`]),
//! tabulated so that the filter's and the planner's loops stay on a fast path.
//!
//! # The tables, and why these
//! A leg's incoherent adiabatic intensity is
//!
//!   r^2 I = 2 pi r sum_m psi_m(z_a; D_a)^2 psi_m(z_b; D_b)^2 e^(-2 int Im k_m) / kbar_m,
//!
//! set by the water depths D_a, D_b at its ends (through the mode shapes there) and by the
//! depths in between (through the path integrals). The tables take the depth **linear
//! along the leg between its ends**: then the path integrals are r times the mean of
//! Im k_m and k_m over [D_a, D_b], and a leg is three numbers, (D_a, D_b, r). Local modes
//! are solved once per **depth class** (every [`DEPTH_CLASS_STEP_M`] from the grid's
//! shallowest to its deepest water, the lattice anchored at the source's depth so that
//! the source sits on a class), Im k_m and k_m linear in depth between classes; the source
//! leg is a table over (target class, range), the receiver leg over (receiver class, target
//! class, range), interpolated linearly in all three. Why not the alternatives:
//! - polar tables per bearing from the source would follow any grid along the source leg,
//!   but the receiver leg's near end moves with the AUV and the planner scores hundreds of
//!   candidate positions per decision: a polar table per receiver (or per quantised
//!   receiver cell) costs a radial march per bearing each, and a lazily filled cache in
//!   the hot loop. The depth-class tables are built once, fit in a few MB, and cost two
//!   bilinear depth look-ups and two (bi/tri)linear interpolations per evaluation.
//! - exact per-leg evaluation ([`LegReference`]) solves the local modes every half metre
//!   of depth along the leg: seconds per leg, the yardstick the tables are measured
//!   against (`auvnet bench pd`, README).
//!
//! The linear-depth assumption is exact on a planar slope (the summer scenario's shelf)
//! and errs where the grid bends between a leg's ends (a bank, a channel, a headland):
//! there the leg sees the mean of its ends, not the ridge in between.
//!
//! # Where the adiabatic approximation stops holding
//! As [`super::adiabatic`] says: on gentle slopes it holds (validated against RAM on the
//! reference's 0.34 degree upslope); on steep ones (degrees: escarpments, seamounts) the
//! modes couple, which no part of this model carries. Modes trapped at one end but not at
//! the other are cut off along the leg: a leg sums only the modes trapped in its shallower
//! end's water (their energy otherwise lost into the bottom), by reciprocity the same in
//! both directions. Water that traps nothing (a class too shallow for the frequency) has
//! no modes and the leg falls to spherical spreading. The reverberation kernel stays the
//! flux model's at the source's depth, and legs longer than the tables (beyond the area's
//! reach) take the range-only model at the source's depth.

use std::collections::HashMap;

use super::adiabatic::{AdiabaticModes, DepthAlongRange};
use super::column::WaterColumn;
use super::environment::{BottomConfig, SoundSpeedPoint, WATER_DENSITY_G_CM3};
use super::profile_modes::ProfileModes;
use crate::config::{positive, ConfigError};
use crate::geometry::Vec2;
use crate::terrain::Bathymetry;

/// Spacing of the depth classes, m. Chosen from `auvnet bench pd --depth-class-m` on the
/// summer scenario (README): 4 m keeps the tables within a few hundredths of P_D of the
/// exact per-leg evaluation at a start-up of a few seconds (a local-mode solve at 3 kHz
/// takes about 0.4 s here).
pub const DEPTH_CLASS_STEP_M: f64 = 4.0;
/// Range step of the tables, m: the incoherent sum varies on the scale of the modes'
/// attenuation lengths (hundreds of metres and more), not of their beats.
pub const RANGE_STEP_M: f64 = 50.0;
/// Water shallower than this traps nothing worth solving for.
const MIN_CLASS_DEPTH_M: f64 = 1.0;
/// Above this many entries the receiver table would take seconds and tens of MB.
const MAX_ENTRIES: usize = 1 << 24;
/// Depth quantum of [`LegReference`]'s memo for the nodes between a leg's ends, m: half of
/// the adiabatic march's own node spacing, so a node's modes are those at most 0.25 m off.
const REFERENCE_QUANTUM_M: f64 = 0.5;

/// The sonar depths the legs join: source, towed array, target, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegDepths {
    pub source_m: f64,
    pub receiver_m: f64,
    pub target_m: f64,
}

/// The local modes of one depth class, reduced to what the legs use.
#[derive(Debug, Clone, PartialEq, Default)]
struct ClassModes {
    wavenumbers: Vec<f64>,
    attenuations: Vec<f64>,
    psi_source: Vec<f64>,
    psi_receiver: Vec<f64>,
    psi_target: Vec<f64>,
}

/// The tabulated legs along one bathymetry from one source.
#[derive(Debug, Clone, PartialEq)]
pub struct BathymetricLegs {
    grid: Bathymetry,
    lowest_m: f64,
    class_step_m: f64,
    classes: usize,
    inv_range_step: f64,
    ranges: usize,
    max_range_m: f64,
    /// r^2 I of the source leg: [target class][range].
    source_leg: Vec<f32>,
    /// r^2 I of the receiver leg: [receiver class][target class][range].
    receiver_leg: Vec<f32>,
    mode_counts: Vec<usize>,
    source_depth_m: f64,
}

impl BathymetricLegs {
    /// Solves the depth classes of `grid` (in parallel over the available cores: each
    /// solve is a pure function of its depth, so the tables are the same bits whatever the
    /// thread count) and tabulates both legs up to `max_range_m`. Errors name
    /// `max_range_m`, `class_step_m`, or the modes' own fields.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        profile: &[SoundSpeedPoint],
        bottom: &BottomConfig,
        frequency_hz: f64,
        absorption_db_per_m: f64,
        depths: LegDepths,
        grid: &Bathymetry,
        source: Vec2,
        max_range_m: f64,
        class_step_m: f64,
    ) -> Result<Self, ConfigError> {
        positive("max_range_m", max_range_m)?;
        positive("class_step_m", class_step_m)?;
        let source_depth_m = grid.depth_at(source);
        let (shallowest, deepest) = grid
            .depths_m
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &d| {
                (lo.min(d), hi.max(d))
            });
        let below = ((source_depth_m - shallowest) / class_step_m)
            .ceil()
            .max(0.0) as usize;
        let above = ((deepest - source_depth_m) / class_step_m).ceil().max(1.0) as usize;
        let lowest_m = source_depth_m - below as f64 * class_step_m;
        let classes = below + above + 1;
        let ranges = (max_range_m / RANGE_STEP_M).ceil() as usize + 2;
        let entries = classes * classes * ranges;
        if entries > MAX_ENTRIES {
            return Err(ConfigError::new(
                "class_step_m",
                format!(
                    "{classes} depth classes over {shallowest}-{deepest} m and {ranges} ranges need {entries} entries (at most {MAX_ENTRIES})"
                ),
            ));
        }
        let class_depths: Vec<f64> = (0..classes)
            .map(|c| lowest_m + c as f64 * class_step_m)
            .collect();
        let modes = solve_classes(
            &class_depths,
            |depth| {
                if depth < MIN_CLASS_DEPTH_M {
                    return Ok(None);
                }
                match ProfileModes::new(
                    &WaterColumn::new(profile, depth),
                    bottom,
                    frequency_hz,
                    absorption_db_per_m,
                ) {
                    Ok(modes) => Ok(Some(modes)),
                    // Water too shallow to trap a mode at this frequency.
                    Err(e) if e.field == "frequency_hz" => Ok(None),
                    Err(e) => Err(e),
                }
            },
            depths,
        )?;
        let mode_counts: Vec<usize> = modes.iter().map(|m| m.wavenumbers.len()).collect();
        let absorption = |r: f64| 10f64.powf(-0.1 * absorption_db_per_m * r);
        let cylindrical = std::f64::consts::TAU / (WATER_DENSITY_G_CM3 * WATER_DENSITY_G_CM3);
        // One leg's entries over range, from its near end's class and shapes and its far
        // (target) end's class.
        let leg = |near: usize, near_psi: &dyn Fn(&ClassModes) -> &[f64], far: usize| {
            let (lo, hi) = (near.min(far), near.max(far));
            let alive = mode_counts[lo..=hi].iter().copied().min().unwrap_or(0);
            // Means over [D_lo, D_hi] of Im k_m and k_m, linear between classes.
            let terms: Vec<(f64, f64)> = (0..alive)
                .map(|m| {
                    let (mut att, mut k) = (modes[lo].attenuations[m], modes[lo].wavenumbers[m]);
                    if hi > lo {
                        let (mut a_sum, mut k_sum) = (0.0, 0.0);
                        for c in lo..hi {
                            a_sum +=
                                0.5 * (modes[c].attenuations[m] + modes[c + 1].attenuations[m]);
                            k_sum += 0.5 * (modes[c].wavenumbers[m] + modes[c + 1].wavenumbers[m]);
                        }
                        att = a_sum / (hi - lo) as f64;
                        k = k_sum / (hi - lo) as f64;
                    }
                    let a = near_psi(&modes[near])[m] * modes[far].psi_target[m];
                    (a * a / k, att)
                })
                .collect();
            (0..ranges).map(move |n| {
                let r = n as f64 * RANGE_STEP_M;
                let sum: f64 = terms
                    .iter()
                    .map(|&(weight, att)| weight * (-2.0 * att * r).exp())
                    .sum();
                // Never below spherical spreading, as the range-only model.
                (sum * cylindrical * r * absorption(r)).max(absorption(r)) as f32
            })
        };
        let source_class = below;
        let source_leg: Vec<f32> = (0..classes)
            .flat_map(|far| leg(source_class, &|m: &ClassModes| &m.psi_source, far))
            .collect();
        let receiver_leg: Vec<f32> = (0..classes)
            .flat_map(|near| {
                let leg = &leg;
                (0..classes).flat_map(move |far| leg(near, &|m: &ClassModes| &m.psi_receiver, far))
            })
            .collect();
        Ok(Self {
            grid: grid.clone(),
            lowest_m,
            class_step_m,
            classes,
            inv_range_step: 1.0 / RANGE_STEP_M,
            ranges,
            max_range_m: (ranges - 2) as f64 * RANGE_STEP_M,
            source_leg,
            receiver_leg,
            mode_counts,
            source_depth_m,
        })
    }

    /// Depth classes solved.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The classes' depths, shallowest first, m.
    pub fn class_depths(&self) -> Vec<f64> {
        (0..self.classes)
            .map(|c| self.lowest_m + c as f64 * self.class_step_m)
            .collect()
    }

    /// Trapped modes per class.
    pub fn mode_counts(&self) -> &[usize] {
        &self.mode_counts
    }

    /// The grid's depth at the source, m (a class depth).
    pub fn source_depth_m(&self) -> f64 {
        self.source_depth_m
    }

    /// Legs up to this range are tabulated.
    pub fn max_range_m(&self) -> f64 {
        self.max_range_m
    }

    pub fn grid(&self) -> &Bathymetry {
        &self.grid
    }

    /// Table entries (both legs).
    pub fn entries(&self) -> usize {
        self.source_leg.len() + self.receiver_leg.len()
    }

    #[inline(always)]
    fn class_of(&self, position: Vec2) -> (usize, f64) {
        let u = ((self.grid.depth_at(position) - self.lowest_m) / self.class_step_m)
            .clamp(0.0, (self.classes - 1) as f64);
        let i = (u as usize).min(self.classes - 2);
        (i, u - i as f64)
    }

    /// r^2 I of the source leg (range r1, the target at `target`) and of the receiver leg
    /// (range r2, the receiver at `receiver`); None when either leg is beyond the tables.
    #[inline]
    pub fn scaled_intensities(
        &self,
        target: Vec2,
        receiver: Vec2,
        r1: f64,
        r2: f64,
    ) -> Option<(f64, f64)> {
        let (x1, x2) = (r1 * self.inv_range_step, r2 * self.inv_range_step);
        // `as usize` saturates; the comparison refuses NaN too.
        if !(x1 < (self.ranges - 1) as f64 && x2 < (self.ranges - 1) as f64) {
            return None;
        }
        let (j, fj) = self.class_of(target);
        let (i, fi) = self.class_of(receiver);
        let n1 = x1 as usize;
        let n2 = x2 as usize;
        let (f1, f2) = (x1 - n1 as f64, x2 - n2 as f64);
        let r = self.ranges;
        let along = |table: &[f32], row: usize, n: usize, f: f64| {
            let a = f64::from(table[row * r + n]);
            a + f * (f64::from(table[row * r + n + 1]) - a)
        };
        let lerp = |a: f64, b: f64, t: f64| a + t * (b - a);
        let t1 = lerp(
            along(&self.source_leg, j, n1, f1),
            along(&self.source_leg, j + 1, n1, f1),
            fj,
        );
        let c = self.classes;
        let t2 = lerp(
            lerp(
                along(&self.receiver_leg, i * c + j, n2, f2),
                along(&self.receiver_leg, i * c + j + 1, n2, f2),
                fj,
            ),
            lerp(
                along(&self.receiver_leg, (i + 1) * c + j, n2, f2),
                along(&self.receiver_leg, (i + 1) * c + j + 1, n2, f2),
                fj,
            ),
            fi,
        );
        Some((t1, t2))
    }
}

/// Solves every class depth with `solve`, spread over the available cores.
fn solve_classes(
    depths: &[f64],
    solve: impl Fn(f64) -> Result<Option<ProfileModes>, ConfigError> + Sync,
    leg_depths: LegDepths,
) -> Result<Vec<ClassModes>, ConfigError> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(depths.len())
        .max(1);
    let solve = &solve;
    let mut results: Vec<(usize, Result<ClassModes, ConfigError>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                scope.spawn(move || {
                    (t..depths.len())
                        .step_by(threads)
                        .map(|c| {
                            let class = solve(depths[c]).map(|modes| {
                                modes.map_or_else(ClassModes::default, |m| reduce(&m, leg_depths))
                            });
                            (c, class)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a depth-class solve panicked"))
            .collect()
    });
    results.sort_by_key(|(c, _)| *c);
    results.into_iter().map(|(_, r)| r).collect()
}

fn reduce(modes: &ProfileModes, depths: LegDepths) -> ClassModes {
    let shapes = |z: f64| -> Vec<f64> {
        (0..modes.mode_count())
            .map(|m| modes.mode_function(m, z))
            .collect()
    };
    ClassModes {
        wavenumbers: modes.wavenumbers(),
        attenuations: modes
            .modes()
            .iter()
            .map(|m| m.attenuation_np_per_m)
            .collect(),
        psi_source: shapes(depths.source_m),
        psi_receiver: shapes(depths.receiver_m),
        psi_target: shapes(depths.target_m),
    }
}

/// The exact per-leg evaluation the tables are measured against: the adiabatic mode sum
/// ([`AdiabaticModes`]) along the grid's own depth under the leg (sampled every
/// `sample_m`), the local modes solved exactly at both ends and, between them, at depths
/// rounded to [`REFERENCE_QUANTUM_M`] (memoised: legs over one shelf share them).
pub struct LegReference<'a> {
    profile: &'a [SoundSpeedPoint],
    bottom: BottomConfig,
    frequency_hz: f64,
    absorption_db_per_m: f64,
    grid: &'a Bathymetry,
    sample_m: f64,
    memo: HashMap<i64, ProfileModes>,
    /// Local-mode solves done so far.
    pub solves: usize,
}

impl<'a> LegReference<'a> {
    pub fn new(
        profile: &'a [SoundSpeedPoint],
        bottom: BottomConfig,
        frequency_hz: f64,
        absorption_db_per_m: f64,
        grid: &'a Bathymetry,
    ) -> Self {
        Self {
            profile,
            bottom,
            frequency_hz,
            absorption_db_per_m,
            grid,
            sample_m: 100.0,
            memo: HashMap::new(),
            solves: 0,
        }
    }

    /// r^2 I of the leg from `from` (at depth `from_depth_m`) to `to` (at `to_depth_m`),
    /// never below spherical spreading.
    pub fn scaled_intensity(
        &mut self,
        from: Vec2,
        from_depth_m: f64,
        to: Vec2,
        to_depth_m: f64,
    ) -> Result<f64, ConfigError> {
        let range = (to - from).norm();
        let absorption = 10f64.powf(-0.1 * self.absorption_db_per_m * range);
        if range <= 0.0 {
            return Ok(absorption);
        }
        let samples = (range / self.sample_m).ceil().max(1.0) as usize;
        let points: Vec<(f64, f64)> = (0..=samples)
            .map(|i| {
                let t = i as f64 / samples as f64;
                (range * t, self.grid.depth_at(from + (to - from) * t))
            })
            .collect();
        let path = DepthAlongRange::new(points)?;
        let (profile, bottom, f, a) = (
            self.profile,
            self.bottom,
            self.frequency_hz,
            self.absorption_db_per_m,
        );
        let memo = &mut self.memo;
        let solves = &mut self.solves;
        let mut solve = |depth: f64, end: bool| {
            let exact = |d: f64| ProfileModes::new(&WaterColumn::new(profile, d), &bottom, f, a);
            if end {
                *solves += 1;
                return exact(depth);
            }
            let key = (depth / REFERENCE_QUANTUM_M).round() as i64;
            if let Some(modes) = memo.get(&key) {
                return Ok(modes.clone());
            }
            *solves += 1;
            let modes = exact(key as f64 * REFERENCE_QUANTUM_M)?;
            memo.insert(key, modes.clone());
            Ok(modes)
        };
        let field =
            AdiabaticModes::with_solver(&mut solve, a, &path, range, from_depth_m, to_depth_m)?;
        Ok((field.incoherent_intensity(range) * range * range).max(absorption))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::{silt as bottom, summer};

    /// A shelf shoaling westwards, 60 m at x = 0 to 100 m at x = 8 km, at 1 kHz (fewer
    /// modes than the scenario's 3 kHz, so that the test is quick).
    fn shelf() -> Bathymetry {
        Bathymetry {
            x0_m: 0.0,
            y0_m: 0.0,
            dx_m: 8000.0,
            dy_m: 8000.0,
            columns: 2,
            depths_m: vec![60.0, 100.0, 60.0, 100.0],
        }
    }

    const DEPTHS: LegDepths = LegDepths {
        source_m: 30.0,
        receiver_m: 50.0,
        target_m: 40.0,
    };

    fn legs(grid: &Bathymetry, step: f64) -> BathymetricLegs {
        BathymetricLegs::new(
            &summer(),
            &bottom(),
            1000.0,
            0.0,
            DEPTHS,
            grid,
            Vec2::new(6000.0, 4000.0),
            10_000.0,
            step,
        )
        .unwrap()
    }

    #[test]
    fn a_flat_grid_gives_the_range_independent_mode_sum() {
        let flat = Bathymetry {
            depths_m: vec![90.0; 4],
            ..shelf()
        };
        let legs = legs(&flat, 4.0);
        let modes =
            ProfileModes::new(&WaterColumn::new(&summer(), 90.0), &bottom(), 1000.0, 0.0).unwrap();
        let (source_sum, receiver_sum) = (modes.between(30.0, 40.0), modes.between(50.0, 40.0));
        let target = Vec2::new(2000.0, 3000.0);
        for r in [500.0, 1234.0, 5000.0, 9000.0] {
            let (t1, t2) = legs.scaled_intensities(target, target, r, r).unwrap();
            // The tables are f32 and linear in range over 50 m.
            for (t, sum) in [(t1, &source_sum), (t2, &receiver_sum)] {
                let exact = sum.scaled_incoherent_intensity(r).max(1.0);
                assert!((t / exact - 1.0).abs() < 2e-3, "r {r}: {t} vs {exact}");
            }
        }
    }

    #[test]
    fn the_tables_follow_the_exact_legs_upslope_and_down() {
        let grid = shelf();
        let legs = legs(&grid, 4.0);
        let profile = summer();
        let mut reference = LegReference::new(&profile, bottom(), 1000.0, 0.0, &grid);
        let source = Vec2::new(6000.0, 4000.0);
        let receiver = Vec2::new(5000.0, 4500.0);
        let mut worst: f64 = 0.0;
        for target in [Vec2::new(1000.0, 4000.0), Vec2::new(7500.0, 1000.0)] {
            let (r1, r2) = ((target - source).norm(), (target - receiver).norm());
            let (t1, t2) = legs.scaled_intensities(target, receiver, r1, r2).unwrap();
            let e1 = reference
                .scaled_intensity(source, 30.0, target, 40.0)
                .unwrap();
            let e2 = reference
                .scaled_intensity(receiver, 50.0, target, 40.0)
                .unwrap();
            for (t, e) in [(t1, e1), (t2, e2)] {
                worst = worst.max((10.0 * (t / e).log10()).abs());
            }
        }
        assert!(worst < 1.0, "worst leg error {worst} dB");
        // Shallower water loses more: upslope the legs are weaker than at the source depth.
        let modes = ProfileModes::new(
            &WaterColumn::new(&profile, legs.source_depth_m()),
            &bottom(),
            1000.0,
            0.0,
        )
        .unwrap();
        let west = Vec2::new(1000.0, 4000.0);
        let r = (west - source).norm();
        let (upslope, _) = legs.scaled_intensities(west, receiver, r, 1.0).unwrap();
        let flat = modes.between(30.0, 40.0).scaled_incoherent_intensity(r);
        assert!(upslope < flat, "{upslope} vs flat {flat}");
    }

    #[test]
    fn legs_beyond_the_tables_are_refused_and_bad_steps_named() {
        let legs = legs(&shelf(), 8.0);
        let p = Vec2::new(1000.0, 1000.0);
        assert!(legs.scaled_intensities(p, p, 1e6, 10.0).is_none());
        assert!(legs.scaled_intensities(p, p, f64::NAN, 10.0).is_none());
        let err = BathymetricLegs::new(
            &summer(),
            &bottom(),
            1000.0,
            0.0,
            DEPTHS,
            &shelf(),
            p,
            10_000.0,
            0.0,
        )
        .unwrap_err();
        assert_eq!(err.field, "class_step_m");
    }
}
