//! The fast path of the detection probability, for the filter's and the planner's inner
//! loops: everything of the sonar equation that depends on one leg's range alone (r^2 I(r)
//! of each leg, r K(r) of the reverberation kernel) is tabulated once per environment on a
//! uniform range grid, and P_D on a uniform grid of w = 1 / (1 + SRNR); an evaluation is
//! then two square roots, two interpolations, one division and a third interpolation.
//! Past the fine table a coarse one reaches ten times as far: particles that wander far
//! outside the area (where P_D is nearly zero, so nothing stops them) stay on the fast path.
//! Legs beyond both fall back to the exact path, so a too-short table is slow, never wrong.

use super::bathymetric::BathymetricLegs;
use super::sonar::{in_direct_blast, inverse_snr_weight, Levels, SonarModel};
use crate::config::{positive, ConfigError};
use crate::detection::{DetectionModel, SourceLeg, SourceLegs};
use crate::geometry::Vec2;
use crate::sensor::Receiver;
use crate::target::{position, State};

/// Range steps per water depth: the near-field structure of the flux integral and the
/// kernel scales with H / pi, so a step of H / 10 resolves it whatever the depth (on the
/// shelf its interpolation error in P_D is a few 1e-6, below that of the P_D table).
const STEPS_PER_DEPTH: f64 = 10.0;
const MIN_STEP_M: f64 = 1.0;
const MAX_STEP_M: f64 = 10.0;
/// Above this many entries the table would no longer sit in cache and could take seconds
/// to build: a sign that the maximum range is wrong.
const MAX_ENTRIES: usize = 1 << 22;
/// Intervals of the P_D(w) table on [0, 1]: P_FA^w has second derivative ln(P_FA)^2 P_FA^w,
/// so linear interpolation errs by at most ln(P_FA)^2 / (8 * 1024^2), 1e-5 at P_FA = 1e-4.
const PD_INTERVALS: usize = 1024;
/// The coarse table's step in fine steps, and its reach in multiples of the fine table's.
/// Far out the range functions vary on the scale of the range itself, so a step of 20 fine
/// steps (200 m on the shelf) interpolates them to well below the P_D table's error.
const FAR_STEP_FACTOR: f64 = 20.0;
const FAR_REACH_FACTOR: f64 = 10.0;
/// Legs per batch of [`TabulatedDetection::detection_probabilities_at`]: its passes keep
/// their columns on the stack (a few kilobytes, in L1) and are long enough to vectorise.
const BATCH: usize = 64;

/// The range functions at one range, in single precision: their relative rounding (6e-8)
/// is far below the interpolation error, and 16-byte entries keep the table of a 10 km
/// area in L1 cache with an entry and its neighbour usually in one line.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
struct Entry {
    /// r^2 I(r) of the source-to-target leg.
    source_intensity: f32,
    /// r^2 I(r) of the target-to-receiver leg (differs from the source leg only when the
    /// model depends on depth).
    receiver_intensity: f32,
    /// r K(r), the reverberation kernel.
    kernel: f32,
}

/// One interval of the receiver leg's range functions: r^2 I(r) and its rise to the next
/// entry, r K(r) and its rise, as [`interpolate`] takes them.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(32))]
struct ReceiverRow([f64; 4]);

/// One interval of the P_D table: its start and its rise.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
struct PdRow([f64; 2]);

/// An entry interpolated to one range.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Interpolated {
    source_intensity: f64,
    receiver_intensity: f64,
    kernel: f64,
}

/// Tabulated P_D: a [`DetectionModel`] within interpolation error of the exact
/// [`SonarModel`] it was built from.
#[derive(Debug, Clone, PartialEq)]
pub struct TabulatedDetection {
    inv_step: f64,
    blanking_m: f64,
    levels: Levels,
    entries: Vec<Entry>,
    far_inv_step: f64,
    far_entries: Vec<Entry>,
    pd: Vec<f64>,
    /// The AVX2 kernel's copies of the receiver leg's columns of `entries` and of `pd`,
    /// each row an interval's start and its rise, in f64: one aligned load a lane where
    /// the f32 entries need four gathers (slow on some CPUs: Zen 2's microcode them). The
    /// rise is the difference the interpolation takes, so the same bits.
    receiver_rows: Vec<ReceiverRow>,
    pd_rows: Vec<PdRow>,
    step_m: f64,
    max_range_m: f64,
    exact: SonarModel,
}

impl TabulatedDetection {
    /// Tabulates `exact` for legs up to `max_range_m` (the longest source-target or
    /// target-receiver distance the scenario can produce).
    pub fn new(exact: SonarModel, max_range_m: f64) -> Result<Self, ConfigError> {
        positive("max_range_m", max_range_m)?;
        let step_m = (exact.waveguide().depth_m / STEPS_PER_DEPTH).clamp(MIN_STEP_M, MAX_STEP_M);
        // One entry beyond max_range_m so that its interpolation interval exists.
        // Compared before the cast: a huge range must be refused, not saturate and wrap.
        let entries = (max_range_m / step_m).ceil() + 2.0;
        if entries.is_nan() || entries > MAX_ENTRIES as f64 {
            return Err(ConfigError::new(
                "max_range_m",
                format!(
                    "{max_range_m} m needs {entries} table entries at {step_m} m steps (at most {MAX_ENTRIES})"
                ),
            ));
        }
        let count = entries as usize;
        if count > MAX_ENTRIES {
            return Err(ConfigError::new(
                "max_range_m",
                format!(
                    "{max_range_m} m needs {count} table entries at {step_m} m steps (at most {MAX_ENTRIES})"
                ),
            ));
        }
        let entry_at = |range_m: f64| {
            let (source_intensity, receiver_intensity, kernel) = exact.legs_at(range_m);
            Entry {
                source_intensity: source_intensity as f32,
                receiver_intensity: receiver_intensity as f32,
                kernel: kernel as f32,
            }
        };
        let entries: Vec<Entry> = (0..count).map(|i| entry_at(i as f64 * step_m)).collect();
        let far_step_m = FAR_STEP_FACTOR * step_m;
        let far_count = (FAR_REACH_FACTOR * max_range_m / far_step_m).ceil() as usize + 2;
        let far_entries = (0..far_count)
            .map(|i| entry_at(i as f64 * far_step_m))
            .collect();
        let sonar = exact.config();
        let pd = (0..=PD_INTERVALS)
            .map(|i| {
                sonar.detector.probability_from_weight(
                    sonar.false_alarm_probability,
                    i as f64 / PD_INTERVALS as f64,
                )
            })
            .collect::<Vec<f64>>();
        let receiver_rows = entries
            .windows(2)
            .map(|pair: &[Entry]| {
                let (a, b) = (pair[0], pair[1]);
                let (t, k) = (f64::from(a.receiver_intensity), f64::from(a.kernel));
                ReceiverRow([
                    t,
                    f64::from(b.receiver_intensity) - t,
                    k,
                    f64::from(b.kernel) - k,
                ])
            })
            .collect();
        let pd_rows = pd.windows(2).map(|p| PdRow([p[0], p[1] - p[0]])).collect();
        Ok(Self {
            inv_step: 1.0 / step_m,
            blanking_m: exact.blanking_distance_m(),
            levels: *exact.levels(),
            entries,
            far_inv_step: 1.0 / far_step_m,
            far_entries,
            pd,
            receiver_rows,
            pd_rows,
            step_m,
            max_range_m: (count - 2) as f64 * step_m,
            exact,
        })
    }

    /// The exact model behind the table.
    pub fn exact(&self) -> &SonarModel {
        &self.exact
    }

    /// The range grid's step, m.
    pub fn step_m(&self) -> f64 {
        self.step_m
    }

    /// Legs up to this range are interpolated on the fine grid; longer ones on the coarse
    /// grid up to ten times as far, and computed exactly beyond.
    pub fn max_range_m(&self) -> f64 {
        self.max_range_m
    }

    /// The interpolated entry at `range_m`, None beyond both tables.
    #[inline(always)]
    fn lookup(&self, range_m: f64) -> Option<Interpolated> {
        interpolate(&self.entries, range_m * self.inv_step).or_else(|| self.lookup_far(range_m))
    }

    #[cold]
    #[inline(never)]
    fn lookup_far(&self, range_m: f64) -> Option<Interpolated> {
        interpolate(&self.far_entries, range_m * self.far_inv_step)
    }

    #[inline(always)]
    fn probability_from_weight(&self, w: f64) -> f64 {
        let x = w * PD_INTERVALS as f64;
        let i = (x as usize).min(PD_INTERVALS - 1);
        let f = x - i as f64;
        self.pd[i] + f * (self.pd[i + 1] - self.pd[i])
    }

    /// P_D of a target at `target` for a receiver at `receiver` and the source at `source`.
    #[inline]
    pub fn detection_probability_at(&self, target: Vec2, receiver: Vec2, source: Vec2) -> f64 {
        let to_source = source - target;
        let range_m = to_source.norm();
        self.with_source_leg(
            target,
            to_source,
            range_m,
            self.source_terms(range_m),
            receiver,
            (receiver - source).norm_squared(),
            source,
        )
    }

    /// The source leg's range functions, r^2 I(r) and r K(r), None beyond both tables.
    #[inline(always)]
    fn source_terms(&self, range_m: f64) -> Option<(f64, f64)> {
        self.lookup(range_m).map(|a| (a.source_intensity, a.kernel))
    }

    /// P_D given the source leg (`u` = source - target, `r1` = |u|, its `terms`) and the
    /// squared source-receiver baseline: the one computation behind every path, so a leg
    /// kept for many receivers gives the bits of a fresh evaluation.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn with_source_leg(
        &self,
        target: Vec2,
        u: Vec2,
        r1: f64,
        terms: Option<(f64, f64)>,
        receiver: Vec2,
        baseline_sq: f64,
        source: Vec2,
    ) -> f64 {
        let v = receiver - target;
        let r2 = v.norm();
        if in_direct_blast(r1, r2, baseline_sq, self.blanking_m) {
            return 0.0;
        }
        match (terms, self.lookup(r2)) {
            (Some(a), Some(b)) => {
                let w = inverse_snr_weight(
                    &self.levels,
                    a,
                    (b.receiver_intensity, b.kernel),
                    r1,
                    r2,
                    u.dot(&v),
                );
                self.probability_from_weight(w)
            }
            _ => self.beyond_table(target, receiver, source),
        }
    }

    /// P_D of every leg's target for a receiver at `receiver`, into `out` (cleared first):
    /// the same bits as [`Self::detection_probability_at`] of each target.
    ///
    /// Batched over [`BATCH`] legs at a time in passes that each do one kind of work: the
    /// arithmetic passes (the receiver leg's square root, the weight's division) run down
    /// the columns in loops the compiler vectorises, the table reads are gathers of their
    /// own, and the legs off the fine table (or without the source leg's terms) are redone
    /// one by one through [`Self::with_source_leg`], which is what every other path runs.
    pub fn detection_probabilities_at(
        &self,
        legs: &SourceLegs,
        receiver: Vec2,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.detection_probabilities_avx2(legs, receiver, source, out) };
            return;
        }
        self.detection_probabilities_batched(legs, receiver, source, out);
    }

    /// The batch in AVX2, four legs a register in one pass: the receiver leg, the blast,
    /// the table's index, its row (a load a lane and a transpose), the weight, the P_D
    /// table's row (likewise) and the interpolation, with the legs off the table (or without
    /// the source leg's terms) and the last `n % 4` redone one by one through
    /// [`Self::with_source_leg`]. The same bits as the baseline's passes: every lane runs
    /// the same IEEE operations in the same order (no multiply-add is fused), and the
    /// index clamps are those of the scalar casts (see below). The baseline's passes keep
    /// their columns on the stack and read the tables one element at a time; here nothing
    /// leaves the registers but the result.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn detection_probabilities_avx2(
        &self,
        legs: &SourceLegs,
        receiver: Vec2,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        use std::arch::x86_64::*;
        let n = legs.len();
        out.clear();
        out.reserve(n);
        let baseline_sq = (receiver - source).norm_squared();
        let reach = (self.entries.len() - 1) as f64;
        let last = (self.entries.len() - 2) as f64;
        let pd_last = (PD_INTERVALS - 1) as f64;
        let levels = self.levels;
        let rows = self.receiver_rows.as_ptr();
        let pd_rows = self.pd_rows.as_ptr();
        let whole = n - n % 4;
        // SAFETY: AVX2 is enabled on this function; every column load reads lanes j..j + 4
        // of columns of length n >= whole >= j + 4; every row index is clamped into its
        // table (receiver rows: 0..=len - 2 of len - 1; P_D rows: 0..=1023 of 1024), whose
        // rows are aligned for the aligned loads; `out` has capacity n and its first
        // `whole` lanes are written before its length is set.
        unsafe {
            let (rx, ry) = (_mm256_set1_pd(receiver.x), _mm256_set1_pd(receiver.y));
            let zero = _mm256_setzero_pd();
            let out_ptr = out.as_mut_ptr();
            // Each batch of BATCH legs in two passes: the receiver leg up to the weight,
            // then the P_D table's rows. One pass of both was bound by one lane group's
            // chain of dependent steps (the square root, the rows, the division, the P_D
            // row: about 110 cycles), of which the reorder window held about two; split,
            // each pass's chain is shorter and more groups are in flight. The same
            // operations on the same lanes, so the same bits.
            let mut weights = [0.0f64; BATCH];
            let mut blanked_lanes = [0.0f64; BATCH];
            let mut redo_lanes = [0u8; BATCH / 4];
            let every_lane = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
            // Macros, not closures, so that the intrinsics stay in this AVX2 function.
            // Each lane's row of a table (`$load` of row `index[lane]`), one load a
            // lane. The indices are in 0..=last and 0..=1023, the tables' rows.
            macro_rules! rows {
                ($load:ident, $table:expr, $index:expr) => {
                    [
                        $load($table.add(_mm_cvtsi128_si32($index) as usize).cast()),
                        $load($table.add(_mm_extract_epi32::<1>($index) as usize).cast()),
                        $load($table.add(_mm_extract_epi32::<2>($index) as usize).cast()),
                        $load($table.add(_mm_extract_epi32::<3>($index) as usize).cast()),
                    ]
                };
            }
            // A table position's row and its fraction past it: the position clamped
            // in f64 to 0..=$last and truncated. maxpd returns its second operand (0)
            // for a NaN, as f64::max does, and the clamped value truncates exactly,
            // so this is the scalar paths' `at.max(0.0).min(last) as i32` and, for
            // the P_D table, `(at as i32).clamp(0, 1023)` (that cast takes NaN to 0
            // and saturates).
            macro_rules! row_and_fraction {
                ($at:expr, $last:expr) => {{
                    let at = $at;
                    let row = _mm256_cvttpd_epi32(_mm256_min_pd(
                        _mm256_max_pd(at, zero),
                        _mm256_set1_pd($last),
                    ));
                    (row, _mm256_sub_pd(at, _mm256_cvtepi32_pd(row)))
                }};
            }
            let mut start = 0;
            while start < whole {
                let end = (start + BATCH).min(whole);
                let mut j = start;
                while j < end {
                    macro_rules! load {
                        ($column:expr) => {
                            _mm256_loadu_pd($column.as_ptr().add(j))
                        };
                    }
                    let r1 = load!(legs.range_m);
                    // As nalgebra's norm and dot of v = receiver - target.
                    let vx = _mm256_sub_pd(rx, load!(legs.x));
                    let vy = _mm256_sub_pd(ry, load!(legs.y));
                    let r2 =
                        _mm256_sqrt_pd(_mm256_add_pd(_mm256_mul_pd(vx, vx), _mm256_mul_pd(vy, vy)));
                    let dot = _mm256_add_pd(
                        _mm256_mul_pd(load!(legs.to_source_x), vx),
                        _mm256_mul_pd(load!(legs.to_source_y), vy),
                    );
                    let excess =
                        _mm256_sub_pd(_mm256_add_pd(r1, r2), _mm256_set1_pd(self.blanking_m));
                    let blanked = _mm256_or_pd(
                        _mm256_cmp_pd::<_CMP_LE_OQ>(excess, zero),
                        _mm256_cmp_pd::<_CMP_LT_OQ>(
                            _mm256_mul_pd(excess, excess),
                            _mm256_set1_pd(baseline_sq),
                        ),
                    );
                    let at = _mm256_mul_pd(r2, _mm256_set1_pd(self.inv_step));
                    // NaN fails the ordered comparison, so it is off the table too.
                    let on_table = _mm256_cmp_pd::<_CMP_LT_OQ>(at, _mm256_set1_pd(reach));
                    let t = legs.tabulated.as_ptr().add(j);
                    let tabulated = _mm256_castsi256_pd(_mm256_cmpgt_epi64(
                        _mm256_set_epi64x(
                            i64::from(*t.add(3)),
                            i64::from(*t.add(2)),
                            i64::from(*t.add(1)),
                            i64::from(*t),
                        ),
                        _mm256_setzero_si256(),
                    ));
                    let usable = _mm256_and_pd(on_table, tabulated);
                    let (index, frac) = row_and_fraction!(at, last);
                    // The receiver leg's range functions: each lane's row (start and rise of
                    // r^2 I and of r K), transposed into four columns.
                    let [a, b, c, e] = rows!(_mm256_load_pd, rows, index);
                    let (ab_lo, ab_hi) = (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b));
                    let (ce_lo, ce_hi) = (_mm256_unpacklo_pd(c, e), _mm256_unpackhi_pd(c, e));
                    let t2_lo = _mm256_permute2f128_pd::<0x20>(ab_lo, ce_lo);
                    let t2_rise = _mm256_permute2f128_pd::<0x20>(ab_hi, ce_hi);
                    let k2_lo = _mm256_permute2f128_pd::<0x31>(ab_lo, ce_lo);
                    let k2_rise = _mm256_permute2f128_pd::<0x31>(ab_hi, ce_hi);
                    let t2 = _mm256_add_pd(t2_lo, _mm256_mul_pd(frac, t2_rise));
                    let k2 = _mm256_add_pd(k2_lo, _mm256_mul_pd(frac, k2_rise));
                    // `inverse_snr_weight`, operation for operation.
                    let p = _mm256_mul_pd(r1, r2);
                    let d = _mm256_add_pd(p, dot);
                    let reverberation = _mm256_mul_pd(
                        _mm256_mul_pd(
                            _mm256_mul_pd(_mm256_set1_pd(levels.reverberation), r2),
                            load!(legs.kernel),
                        ),
                        k2,
                    );
                    let interference = _mm256_mul_pd(
                        _mm256_mul_pd(p, p),
                        _mm256_add_pd(
                            reverberation,
                            _mm256_mul_pd(_mm256_set1_pd(levels.noise), d),
                        ),
                    );
                    let signal = _mm256_mul_pd(
                        _mm256_mul_pd(
                            _mm256_mul_pd(_mm256_set1_pd(levels.signal), load!(legs.intensity)),
                            t2,
                        ),
                        d,
                    );
                    let w = _mm256_div_pd(interference, _mm256_add_pd(interference, signal));
                    let lane = j - start;
                    _mm256_storeu_pd(weights.as_mut_ptr().add(lane), w);
                    _mm256_storeu_pd(blanked_lanes.as_mut_ptr().add(lane), blanked);
                    redo_lanes[lane / 4] = _mm256_movemask_pd(_mm256_andnot_pd(
                        blanked,
                        _mm256_andnot_pd(usable, every_lane),
                    )) as u8;
                    j += 4;
                }
                let mut j = start;
                while j < end {
                    let lane = j - start;
                    let w = _mm256_loadu_pd(weights.as_ptr().add(lane));
                    let blanked = _mm256_loadu_pd(blanked_lanes.as_ptr().add(lane));
                    let at = _mm256_mul_pd(w, _mm256_set1_pd(PD_INTERVALS as f64));
                    let (k, pd_frac) = row_and_fraction!(at, pd_last);
                    let [a, b, c, e] = rows!(_mm_load_pd, pd_rows, k);
                    let (ac, be) = (_mm256_set_m128d(c, a), _mm256_set_m128d(e, b));
                    let (pd_lo, pd_rise) = (_mm256_unpacklo_pd(ac, be), _mm256_unpackhi_pd(ac, be));
                    let value = _mm256_add_pd(pd_lo, _mm256_mul_pd(pd_frac, pd_rise));
                    let value = _mm256_andnot_pd(blanked, value);
                    _mm256_storeu_pd(out_ptr.add(j), value);
                    let redo = redo_lanes[lane / 4];
                    if redo != 0 {
                        for slot in 0..4 {
                            if redo & (1 << slot) != 0 {
                                *out_ptr.add(j + slot) = self.with_source_leg_of(
                                    legs,
                                    j + slot,
                                    receiver,
                                    baseline_sq,
                                    source,
                                );
                            }
                        }
                    }
                    j += 4;
                }
                start = end;
            }
            out.set_len(whole);
        }
        for j in whole..n {
            out.push(self.with_source_leg_of(legs, j, receiver, baseline_sq, source));
        }
    }

    #[inline(always)]
    fn detection_probabilities_batched(
        &self,
        legs: &SourceLegs,
        receiver: Vec2,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        let n = legs.len();
        out.clear();
        out.resize(n, 0.0);
        let baseline_sq = (receiver - source).norm_squared();
        // x < reach <=> the interval [floor(x), floor(x) + 1] is in the table, as in
        // `interpolate`; `last` is where lanes off the table read (their P_D is redone).
        let reach = (self.entries.len() - 1) as f64;
        let last = (self.entries.len() - 2) as f64;
        let pd_last = (PD_INTERVALS - 1) as i32;
        let levels = self.levels;
        // The batch's columns, on the stack; each pass takes them cut to the batch's length
        // so that the compiler sees every index in bounds and vectorises.
        let mut r2 = [0.0f64; BATCH];
        let mut dot = [0.0f64; BATCH];
        let mut frac = [0.0f64; BATCH];
        let mut index = [0i32; BATCH];
        let mut blanked = [false; BATCH];
        let mut off_table = [false; BATCH];
        let mut lo = [(0.0f64, 0.0f64); BATCH];
        let mut hi = [(0.0f64, 0.0f64); BATCH];
        let mut pd_index = [0i32; BATCH];
        let mut pd_frac = [0.0f64; BATCH];
        let mut start = 0;
        while start < n {
            let end = (start + BATCH).min(n);
            let m = end - start;
            let x = &legs.x[start..end];
            let y = &legs.y[start..end];
            let ux = &legs.to_source_x[start..end];
            let uy = &legs.to_source_y[start..end];
            let r1 = &legs.range_m[start..end];
            let t1 = &legs.intensity[start..end];
            let k1 = &legs.kernel[start..end];
            let tabulated = &legs.tabulated[start..end];
            let out = &mut out[start..end];
            let r2 = &mut r2[..m];
            let dot = &mut dot[..m];
            let frac = &mut frac[..m];
            let index = &mut index[..m];
            let blanked = &mut blanked[..m];
            let off_table = &mut off_table[..m];
            let lo = &mut lo[..m];
            let hi = &mut hi[..m];
            let pd_index = &mut pd_index[..m];
            let pd_frac = &mut pd_frac[..m];

            // Pass 1: the receiver leg, the blast, the fine table's index (vectorised; `|`,
            // not `||`, so that no lane branches).
            for j in 0..m {
                // As nalgebra's norm and dot of v = receiver - target.
                let vx = receiver.x - x[j];
                let vy = receiver.y - y[j];
                let r = (vx * vx + vy * vy).sqrt();
                r2[j] = r;
                dot[j] = ux[j] * vx + uy[j] * vy;
                let excess = r1[j] + r - self.blanking_m;
                blanked[j] = (excess <= 0.0) | (excess * excess < baseline_sq);
                let at = r * self.inv_step;
                // NaN fails the comparison, so it is off the table too.
                let on_table = at < reach;
                off_table[j] = !on_table | !tabulated[j];
                let i = at.max(0.0).min(last) as i32;
                index[j] = i;
                frac[j] = at - f64::from(i);
            }
            // Pass 2: the receiver leg's range functions (a gather).
            for j in 0..m {
                let i = index[j] as usize;
                let (a, b) = (self.entries[i], self.entries[i + 1]);
                lo[j] = (f64::from(a.receiver_intensity), f64::from(a.kernel));
                hi[j] = (f64::from(b.receiver_intensity), f64::from(b.kernel));
            }
            // Pass 3: the weight w = 1 / (1 + SRNR) and its place in the P_D table
            // (vectorised; the arithmetic of `interpolate` and `inverse_snr_weight`).
            for j in 0..m {
                let f = frac[j];
                let t2 = lo[j].0 + f * (hi[j].0 - lo[j].0);
                let k2 = lo[j].1 + f * (hi[j].1 - lo[j].1);
                let w = inverse_snr_weight(&levels, (t1[j], k1[j]), (t2, k2), r1[j], r2[j], dot[j]);
                let at = w * PD_INTERVALS as f64;
                // `as` saturates and takes NaN to 0, as `probability_from_weight`'s.
                let k = (at as i32).clamp(0, pd_last);
                pd_index[j] = k;
                pd_frac[j] = at - f64::from(k);
            }
            // Pass 4: P_D from its table (a gather), and the legs that need the full path.
            for j in 0..m {
                out[j] = if blanked[j] {
                    0.0
                } else if off_table[j] {
                    self.with_source_leg_of(legs, start + j, receiver, baseline_sq, source)
                } else {
                    let k = pd_index[j] as usize;
                    self.pd[k] + pd_frac[j] * (self.pd[k + 1] - self.pd[k])
                };
            }
            start = end;
        }
    }

    /// [`Self::with_source_leg`] of the `j`-th of `legs`, off the batched path.
    #[cold]
    #[inline(never)]
    fn with_source_leg_of(
        &self,
        legs: &SourceLegs,
        j: usize,
        receiver: Vec2,
        baseline_sq: f64,
        source: Vec2,
    ) -> f64 {
        let leg = legs.get(j);
        self.with_source_leg(
            position(&leg.target),
            leg.to_source,
            leg.range_m,
            leg.terms,
            receiver,
            baseline_sq,
            source,
        )
    }

    /// P_D with the legs' intensities from `legs` (the bathymetry along each leg) and the
    /// reverberation kernel from this table; legs beyond `legs`' reach keep this table's
    /// range-only intensities.
    #[inline]
    pub(crate) fn detection_probability_along(
        &self,
        target: Vec2,
        receiver: Vec2,
        source: Vec2,
        legs: &BathymetricLegs,
    ) -> f64 {
        let u = source - target;
        let v = receiver - target;
        let r1 = u.norm();
        let r2 = v.norm();
        if in_direct_blast(r1, r2, (receiver - source).norm_squared(), self.blanking_m) {
            return 0.0;
        }
        match (self.lookup(r1), self.lookup(r2)) {
            (Some(a), Some(b)) => {
                let (t1, t2) = legs
                    .scaled_intensities(target, receiver, r1, r2)
                    .unwrap_or((a.source_intensity, b.receiver_intensity));
                let w = inverse_snr_weight(
                    &self.levels,
                    (t1, a.kernel),
                    (t2, b.kernel),
                    r1,
                    r2,
                    u.dot(&v),
                );
                self.probability_from_weight(w)
            }
            _ => self.beyond_table(target, receiver, source),
        }
    }

    #[cold]
    #[inline(never)]
    fn beyond_table(&self, target: Vec2, receiver: Vec2, source: Vec2) -> f64 {
        self.exact
            .detection_probability_at(target, receiver, source)
    }
}

/// Linear interpolation in `entries` at fractional index `x`, None past the end.
#[inline(always)]
fn interpolate(entries: &[Entry], x: f64) -> Option<Interpolated> {
    // `x as usize` saturates, and i + 2 must not overflow: a leg of 1e30 m (a bogus pose)
    // is past the end like any other.
    let i = x as usize;
    let pair = entries.get(i..i.checked_add(2)?)?;
    let f = x - i as f64;
    let lerp = |a: f32, b: f32| f64::from(a) + f * (f64::from(b) - f64::from(a));
    let (a, b) = (pair[0], pair[1]);
    Some(Interpolated {
        source_intensity: lerp(a.source_intensity, b.source_intensity),
        receiver_intensity: lerp(a.receiver_intensity, b.receiver_intensity),
        kernel: lerp(a.kernel, b.kernel),
    })
}

impl DetectionModel for TabulatedDetection {
    #[inline]
    fn detection_probability(&self, target: &State, receiver: &Receiver, source: Vec2) -> f64 {
        self.detection_probability_at(Vec2::new(target[0], target[2]), receiver.position, source)
    }

    #[inline]
    fn source_leg(&self, target: &State, source: Vec2) -> SourceLeg {
        let leg = SourceLeg::new(target, source);
        SourceLeg {
            terms: self.source_terms(leg.range_m),
            ..leg
        }
    }

    fn source_legs(&self, targets: &[State], source: Vec2) -> SourceLegs {
        SourceLegs::from_targets(targets, source, |range_m| self.source_terms(range_m))
    }

    #[inline]
    fn detection_probability_with_leg(
        &self,
        leg: &SourceLeg,
        receiver: &Receiver,
        source: Vec2,
    ) -> f64 {
        self.with_source_leg(
            position(&leg.target),
            leg.to_source,
            leg.range_m,
            leg.terms,
            receiver.position,
            (receiver.position - source).norm_squared(),
            source,
        )
    }

    fn detection_probabilities(
        &self,
        legs: &SourceLegs,
        receiver: &Receiver,
        source: Vec2,
        out: &mut Vec<f64>,
    ) {
        self.detection_probabilities_at(legs, receiver.position, source, out)
    }

    fn blanking_m(&self) -> f64 {
        self.blanking_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::{shelf_environment, shelf_sonar};
    use crate::acoustics::propagation::PropagationKind;
    use crate::acoustics::sonar::Detector;

    fn exact(propagation: PropagationKind, detector: Detector) -> SonarModel {
        SonarModel::new(
            &shelf_environment(0.8, true),
            &shelf_sonar(propagation, detector),
        )
        .unwrap()
    }

    #[test]
    fn table_follows_the_exact_path_over_a_grid() {
        for (propagation, detector) in [
            (PropagationKind::Flux, Detector::Swerling1),
            (PropagationKind::Modes, Detector::Albersheim),
        ] {
            let table = TabulatedDetection::new(exact(propagation, detector), 15_000.0).unwrap();
            let source = Vec2::new(7000.0, 6000.0);
            let receiver = Vec2::new(6500.0, 5200.0);
            let mut worst: f64 = 0.0;
            let mut positive = 0;
            for i in 0..=40 {
                for j in 0..=40 {
                    let target = Vec2::new(250.0 * i as f64, 250.0 * j as f64);
                    let fast = table.detection_probability_at(target, receiver, source);
                    let slow = table
                        .exact()
                        .detection_probability_at(target, receiver, source);
                    worst = worst.max((fast - slow).abs());
                    positive += usize::from(slow > 0.01);
                }
            }
            assert!(worst < 1e-3, "{propagation:?}: worst |dP_D| = {worst}");
            assert!(positive > 100, "a grid with little to compare: {positive}");
        }
    }

    #[test]
    fn batched_probabilities_are_the_bits_of_one_at_a_time() {
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 3000.0)
                .unwrap();
        let source = Vec2::new(0.0, 0.0);
        // Targets on the fine table, in the direct blast, on the coarse table (past 3 km)
        // and beyond both (past 30 km), in a count that is not a whole number of batches.
        let targets: Vec<State> = (0..203)
            .map(|i| {
                let r = match i % 4 {
                    0 => 37.0 * i as f64,
                    1 => 1.0 + 0.5 * i as f64,
                    2 => 3000.0 + 90.0 * i as f64,
                    _ => 31_000.0 + i as f64,
                };
                let a = 0.7 * i as f64;
                State::new(r * a.cos(), 0.0, r * a.sin(), 0.0)
            })
            .collect();
        let legs = table.source_legs(&targets, source);
        let mut batch = Vec::new();
        let mut blanked = 0;
        for receiver in [Vec2::new(300.0, -40.0), Vec2::new(-2500.0, 1800.0)] {
            let receiver = Receiver {
                position: receiver,
                heading_rad: 0.0,
                kind: crate::sensor::ArrayKind::TowedLine,
            };
            table.detection_probabilities(&legs, &receiver, source, &mut batch);
            assert_eq!(batch.len(), targets.len());
            for (j, (target, batched)) in targets.iter().zip(&batch).enumerate() {
                let one = table.detection_probability(target, &receiver, source);
                assert_eq!(
                    one.to_bits(),
                    batched.to_bits(),
                    "target {j}: {one} vs {batched}"
                );
                let with_leg =
                    table.detection_probability_with_leg(&legs.get(j), &receiver, source);
                assert_eq!(
                    one.to_bits(),
                    with_leg.to_bits(),
                    "target {j}: with its leg"
                );
                blanked += usize::from(one == 0.0);
            }
        }
        assert!(blanked > 0 && blanked < targets.len(), "{blanked} blanked");
    }

    /// The AVX2 kernel against the baseline's passes, bit for bit, on legs spread over the
    /// fine table, the blast, the coarse table and beyond, with some legs lacking their
    /// source terms, for batch lengths that are and are not multiples of four.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_kernel_gives_the_bits_of_the_baseline_passes() {
        use rand::{Rng, SeedableRng};
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 3000.0)
                .unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        let source = Vec2::new(100.0, -200.0);
        for n in [0usize, 1, 3, 4, 5, 64, 1001] {
            let targets: Vec<State> = (0..n)
                .map(|_| {
                    let r = match rng.random_range(0..4) {
                        0 => rng.random_range(0.0..3000.0),
                        1 => rng.random_range(0.0..60.0),
                        2 => rng.random_range(3000.0..30_000.0),
                        _ => rng.random_range(30_000.0..40_000.0),
                    };
                    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    State::new(source.x + r * a.cos(), 0.0, source.y + r * a.sin(), 0.0)
                })
                .collect();
            let mut legs = table.source_legs(&targets, source);
            for j in (0..n).step_by(7) {
                legs.tabulated[j] = false;
            }
            let (mut fast, mut slow) = (Vec::new(), Vec::new());
            let mut zeros = 0;
            for _ in 0..8 {
                let receiver = Vec2::new(
                    rng.random_range(-2000.0..2000.0),
                    rng.random_range(-2000.0..2000.0),
                );
                // SAFETY: the CPU has AVX2, checked above.
                unsafe { table.detection_probabilities_avx2(&legs, receiver, source, &mut fast) };
                table.detection_probabilities_batched(&legs, receiver, source, &mut slow);
                assert_eq!(fast.len(), n);
                for (j, (a, b)) in fast.iter().zip(&slow).enumerate() {
                    assert_eq!(a.to_bits(), b.to_bits(), "n {n}, leg {j}: {a} vs {b}");
                }
                zeros += fast.iter().filter(|&&p| p == 0.0).count();
            }
            assert!(
                n < 64 || (zeros > 0 && zeros < 8 * n),
                "{zeros} zeros of {n}"
            );
        }
    }

    #[test]
    fn the_avx2_kernel_gives_the_baseline_bits_on_hostile_positions() {
        // NaN, infinite, huge, zero and denormal coordinates, for the targets and the
        // receiver, on counts around the kernel's lane groups and its batches of 64.
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 3000.0)
                .unwrap();
        let source = Vec2::new(100.0, -200.0);
        let odd = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
            -1e300,
            0.0,
            -0.0,
            5e-324,
            100.0,
            -200.0,
        ];
        for n in [2usize, 4, 7, 63, 64, 65, 128, 129, 300] {
            let targets: Vec<State> = (0..n)
                .map(|j| State::new(odd[j % odd.len()], 0.0, odd[(j * 7 + 3) % odd.len()], 0.0))
                .collect();
            let legs = table.source_legs(&targets, source);
            for receiver in [
                Vec2::new(0.0, 0.0),
                Vec2::new(f64::NAN, 1.0),
                Vec2::new(1e300, -1e300),
                source,
            ] {
                let (mut fast, mut slow) = (Vec::new(), Vec::new());
                // SAFETY: the CPU has AVX2, checked above.
                unsafe { table.detection_probabilities_avx2(&legs, receiver, source, &mut fast) };
                table.detection_probabilities_batched(&legs, receiver, source, &mut slow);
                assert_eq!(fast.len(), n);
                for (a, b) in fast.iter().zip(&slow) {
                    assert_eq!(a.to_bits(), b.to_bits(), "n {n}, receiver {receiver:?}");
                }
            }
        }
    }

    #[test]
    fn source_legs_a_column_at_a_time_are_the_legs_pushed_one_by_one() {
        use rand::{Rng, SeedableRng};
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 3000.0)
                .unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let source = Vec2::new(-300.0, 450.0);
        for n in [1usize, 5, 257] {
            // Legs on the fine table, in the blast, on the coarse table and beyond both.
            let targets: Vec<State> = (0..n)
                .map(|_| {
                    let r = match rng.random_range(0..4) {
                        0 => rng.random_range(0.0..3000.0),
                        1 => rng.random_range(0.0..60.0),
                        2 => rng.random_range(3000.0..30_000.0),
                        _ => rng.random_range(30_000.0..40_000.0),
                    };
                    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    State::new(source.x + r * a.cos(), 0.0, source.y + r * a.sin(), 0.0)
                })
                .collect();
            let columns = table.source_legs(&targets, source);
            let mut pushed = SourceLegs::with_capacity(n);
            for target in &targets {
                pushed.push(table.source_leg(target, source));
            }
            assert_eq!(columns, pushed, "n {n}");
            for (a, b) in columns.range_m.iter().zip(&pushed.range_m) {
                assert_eq!(a.to_bits(), b.to_bits());
            }
            // Legs with and without the table's terms, so that both ways are compared.
            assert!(
                n < 257
                    || (columns.tabulated.contains(&true) && columns.tabulated.contains(&false))
            );
        }
    }

    #[test]
    fn the_coarse_table_covers_ten_times_the_range() {
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 2000.0)
                .unwrap();
        assert!(table.max_range_m() >= 2000.0);
        let source = Vec2::new(0.0, 0.0);
        let receiver = Vec2::new(300.0, 0.0);
        let mut worst: f64 = 0.0;
        let mut positive = 0;
        for i in 0..60 {
            // From just past the fine table to 9 times its reach.
            let far = Vec2::new(0.0, 2100.0 + 300.0 * i as f64);
            let fast = table.detection_probability_at(far, receiver, source);
            let slow = table
                .exact()
                .detection_probability_at(far, receiver, source);
            worst = worst.max((fast - slow).abs());
            positive += usize::from(slow > 0.01);
        }
        assert!(worst < 1e-3, "worst |dP_D| = {worst}");
        assert!(positive > 20, "a range with little to compare: {positive}");
    }

    #[test]
    fn legs_beyond_both_tables_fall_back_to_the_exact_path() {
        let table =
            TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 2000.0)
                .unwrap();
        let source = Vec2::new(0.0, 0.0);
        let receiver = Vec2::new(300.0, 0.0);
        let far = Vec2::new(0.0, 25_000.0);
        assert_eq!(
            table.detection_probability_at(far, receiver, source),
            table
                .exact()
                .detection_probability_at(far, receiver, source)
        );
        let err = TabulatedDetection::new(exact(PropagationKind::Flux, Detector::Swerling1), 0.0)
            .unwrap_err();
        assert_eq!(err.field, "max_range_m");
    }
}
