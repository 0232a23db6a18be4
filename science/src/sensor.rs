//! The multistatic sonar (SPEC section 2): bistatic range and array-relative bearing of a
//! target from one source and one receiver, the two kinds of receiver (a towed line array
//! that cannot tell port from starboard, and an unambiguous range-bearing sensor), the
//! target-originated measurement density, its inverse onto the bistatic ellipse, and
//! Poisson clutter uniform over the receiver's measurement space.

use std::f64::consts::{PI, TAU};

use rand::Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::config::{positive, ConfigError};
use crate::fastmath::exp_neg;
use crate::geometry::{fast_atan2, wrap_angle, wrap_difference, Vec2};
use crate::target::{position, State};

/// What a receiver can tell about the bearing of a contact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArrayKind {
    /// A towed line array: it reports only the port bearing theta_P in [0, pi]; the
    /// starboard mirror is equally likely.
    TowedLine,
    /// A sensor that measures the bearing over the full circle, (-pi, pi].
    RangeBearing,
}

/// Which side of the array axis a bearing lies on. Port is counter-clockwise from the
/// heading (positive relative bearing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Port,
    Starboard,
}

impl Side {
    pub fn sign(self) -> f64 {
        match self {
            Side::Port => 1.0,
            Side::Starboard => -1.0,
        }
    }

    pub fn mirror(self) -> Side {
        match self {
            Side::Port => Side::Starboard,
            Side::Starboard => Side::Port,
        }
    }

    /// The side a signed relative bearing lies on (zero counts as port).
    pub fn of(relative_bearing: f64) -> Side {
        if relative_bearing >= 0.0 {
            Side::Port
        } else {
            Side::Starboard
        }
    }
}

/// A receiver at one scan: where it is, where its array points, and what it can measure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Receiver {
    pub position: Vec2,
    /// Heading of the array axis, radians counter-clockwise from +x.
    pub heading_rad: f64,
    pub kind: ArrayKind,
}

/// One contact: bistatic range (source to target to receiver) and bearing relative to the
/// array axis, in [0, pi] for a towed line array and (-pi, pi] for a range-bearing sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    pub range_m: f64,
    pub bearing_rad: f64,
}

/// Measurement noise of every receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorNoise {
    /// sigma_b, standard deviation of the bistatic range, metres.
    pub sigma_range_m: f64,
    /// sigma_theta, standard deviation of the bearing, degrees.
    pub sigma_bearing_deg: f64,
}

impl SensorNoise {
    pub fn sigma_bearing_rad(&self) -> f64 {
        self.sigma_bearing_deg.to_radians()
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("sigma_range_m", self.sigma_range_m)?;
        positive("sigma_bearing_deg", self.sigma_bearing_deg)?;
        if self.sigma_bearing_deg > 30.0 {
            // The folded density drops the far images of the wrapped normal, which is exact
            // only for bearing noise small against pi.
            return Err(ConfigError::new(
                "sigma_bearing_deg",
                format!("must be at most 30 degrees, got {}", self.sigma_bearing_deg),
            ));
        }
        Ok(())
    }
}

/// Poisson clutter, uniform over the measurement space of each receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClutterModel {
    /// lambda, mean number of clutter contacts per receiver per scan. Must be positive: the
    /// likelihood ratio divides by the clutter intensity.
    pub mean_count: f64,
    /// b_max, the largest bistatic range a receiver processes, metres.
    pub max_range_m: f64,
}

impl ClutterModel {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("mean_count", self.mean_count)?;
        positive("max_range_m", self.max_range_m)?;
        Ok(())
    }
}

/// Everything about the sonar that is the same for every receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorModel {
    pub noise: SensorNoise,
    pub clutter: ClutterModel,
}

impl SensorModel {
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.noise.validate().map_err(|e| e.within("noise"))?;
        self.clutter.validate().map_err(|e| e.within("clutter"))?;
        Ok(())
    }
}

/// The box of (bistatic range, bearing) a receiver can report, over which clutter is uniform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasurementSpace {
    pub range_min_m: f64,
    pub range_max_m: f64,
    pub bearing_min_rad: f64,
    pub bearing_max_rad: f64,
}

impl MeasurementSpace {
    /// Its volume in metre-radians; zero when the receiver is farther from the source than
    /// the largest range it processes.
    pub fn volume(&self) -> f64 {
        (self.range_max_m - self.range_min_m).max(0.0)
            * (self.bearing_max_rad - self.bearing_min_rad)
    }

    /// The clutter density c(z) = 1 / volume.
    pub fn clutter_density(&self) -> f64 {
        1.0 / self.volume()
    }
}

/// b = |x - p| + |x - s|.
#[inline]
pub fn bistatic_range(target: Vec2, receiver: Vec2, source: Vec2) -> f64 {
    (target - receiver).norm() + (target - source).norm()
}

/// The target's bearing from the receiver relative to the array axis, (-pi, pi].
#[inline]
pub fn relative_bearing(target: Vec2, receiver: Vec2, heading_rad: f64) -> f64 {
    let d = target - receiver;
    wrap_angle(d.y.atan2(d.x) - heading_rad)
}

/// The normal density with standard deviation sigma at a deviation d.
fn normal_pdf(d: f64, sigma: f64) -> f64 {
    (-0.5 * (d / sigma).powi(2)).exp() / ((TAU).sqrt() * sigma)
}

impl Receiver {
    /// The measurement space for contacts from this receiver with `source` pinging: the
    /// bistatic ranges it can hear, from the end of the direct blast (`blanking_m` beyond
    /// the direct path, see [`crate::detection::DetectionModel::blanking_m`]) to b_max.
    pub fn measurement_space(
        &self,
        source: Vec2,
        clutter: &ClutterModel,
        blanking_m: f64,
    ) -> MeasurementSpace {
        let (bearing_min_rad, bearing_max_rad) = match self.kind {
            ArrayKind::TowedLine => (0.0, PI),
            ArrayKind::RangeBearing => (-PI, PI),
        };
        MeasurementSpace {
            range_min_m: (self.position - source).norm() + blanking_m,
            range_max_m: clutter.max_range_m,
            bearing_min_rad,
            bearing_max_rad,
        }
    }

    /// What this receiver reports for a bearing relative to its axis: the port bearing
    /// |theta| for a line array, theta itself otherwise.
    #[inline]
    pub fn reported_bearing(&self, relative_bearing: f64) -> f64 {
        match self.kind {
            ArrayKind::TowedLine => relative_bearing.abs(),
            ArrayKind::RangeBearing => relative_bearing,
        }
    }

    /// The noise-free contact a target at `target` would give.
    pub fn observe(&self, target: Vec2, source: Vec2) -> Contact {
        Contact {
            range_m: bistatic_range(target, self.position, source),
            bearing_rad: self.reported_bearing(relative_bearing(
                target,
                self.position,
                self.heading_rad,
            )),
        }
    }

    /// The position on the bistatic ellipse of `contact` along its bearing ray, on `side`
    /// of the array (ignored by an unambiguous sensor). `None` when the range is not longer
    /// than the direct path from source to receiver, where no ellipse exists.
    pub fn invert(&self, contact: &Contact, side: Side, source: Vec2) -> Option<Vec2> {
        let relative = match self.kind {
            ArrayKind::TowedLine => side.sign() * contact.bearing_rad,
            ArrayKind::RangeBearing => contact.bearing_rad,
        };
        let direction = self.heading_rad + relative;
        let u = Vec2::new(direction.cos(), direction.sin());
        let d = source - self.position;
        let b = contact.range_m;
        let direct_sq = d.norm_squared();
        // |r u - d| = b - r  =>  r = (b^2 - |d|^2) / (2 (b - u.d)).
        if b.is_nan() || b <= 0.0 || b * b <= direct_sq {
            return None;
        }
        let r = (b * b - direct_sq) / (2.0 * (b - u.dot(&d)));
        (r.is_finite() && r >= 0.0).then(|| self.position + r * u)
    }

    /// The mirror image of `target` for a line array: the other point with the same contact.
    /// For an unambiguous sensor the target itself.
    pub fn ghost(&self, target: Vec2, source: Vec2) -> Vec2 {
        match self.kind {
            ArrayKind::RangeBearing => target,
            ArrayKind::TowedLine => {
                let side = Side::of(relative_bearing(target, self.position, self.heading_rad));
                self.invert(&self.observe(target, source), side.mirror(), source)
                    .unwrap_or(target)
            }
        }
    }

    /// f_t(z | x): the density of a target-originated contact `contact` given a target at
    /// `target`. For a line array the folded two-hypothesis mixture
    /// N(b; b(x), s_b^2) [N(theta_P; theta(x), s_t^2) + N(theta_P; -theta(x), s_t^2)], with
    /// bearing differences taken on the circle so that it stays a density at endfire.
    pub fn target_density(
        &self,
        contact: &Contact,
        target: Vec2,
        source: Vec2,
        noise: &SensorNoise,
    ) -> f64 {
        let sigma_t = noise.sigma_bearing_rad();
        let predicted = bistatic_range(target, self.position, source);
        let theta = relative_bearing(target, self.position, self.heading_rad);
        let range_term = normal_pdf(contact.range_m - predicted, noise.sigma_range_m);
        let bearing_term = match self.kind {
            ArrayKind::TowedLine => {
                normal_pdf(wrap_difference(contact.bearing_rad - theta), sigma_t)
                    + normal_pdf(wrap_difference(contact.bearing_rad + theta), sigma_t)
            }
            ArrayKind::RangeBearing => {
                normal_pdf(wrap_difference(contact.bearing_rad - theta), sigma_t)
            }
        };
        range_term * bearing_term
    }

    /// Draws one scan of contacts: the target's (if `target` is given, detected with
    /// probability `detection_probability`, with Gaussian noise, from `target_rng`) and
    /// Poisson clutter over the ranges the receiver hears (beyond `blanking_m` past the
    /// direct path, from `clutter_rng`), in a random order. The clutter's draws do not
    /// depend on the target's, so a run without a target has its twin's clutter.
    pub fn draw_contacts<R: Rng + ?Sized, T: Rng + ?Sized>(
        &self,
        source: Vec2,
        target: Option<(&State, f64)>,
        sensor: &SensorModel,
        blanking_m: f64,
        target_rng: &mut T,
        clutter_rng: &mut R,
    ) -> DrawnContacts {
        let rng = clutter_rng;
        let space = self.measurement_space(source, &sensor.clutter, blanking_m);
        let mut contacts = Vec::new();
        let mut target_contact = None;
        if let Some((state, pd)) = target {
            if target_rng.random::<f64>() < pd {
                let p = position(state);
                let noise_b: f64 = target_rng.sample(StandardNormal);
                let noise_t: f64 = target_rng.sample(StandardNormal);
                let range =
                    bistatic_range(p, self.position, source) + sensor.noise.sigma_range_m * noise_b;
                let theta = relative_bearing(p, self.position, self.heading_rad)
                    + sensor.noise.sigma_bearing_rad() * noise_t;
                if range <= space.range_max_m {
                    target_contact = Some(Contact {
                        range_m: range,
                        bearing_rad: self.reported_bearing(wrap_angle(theta)),
                    });
                }
            }
        }
        if space.volume() > 0.0 {
            let count = Poisson::new(sensor.clutter.mean_count)
                .map(|d| d.sample(rng) as usize)
                .unwrap_or(0);
            for _ in 0..count {
                contacts.push(Contact {
                    range_m: space.range_min_m
                        + (space.range_max_m - space.range_min_m) * rng.random::<f64>(),
                    bearing_rad: space.bearing_min_rad
                        + (space.bearing_max_rad - space.bearing_min_rad) * rng.random::<f64>(),
                });
            }
        }
        // The target's contact must not be recognisable by its place in the list.
        let target_index = target_contact.map(|contact| {
            let i = target_rng.random_range(0..=contacts.len());
            contacts.insert(i, contact);
            i
        });
        DrawnContacts {
            contacts,
            target_index,
        }
    }
}

/// One receiver's contacts of one scan, with the truth of which one came from the target.
#[derive(Debug, Clone, PartialEq)]
pub struct DrawnContacts {
    pub contacts: Vec<Contact>,
    pub target_index: Option<usize>,
}

/// The sum over one receiver's contacts of f_t(z_j | x) / (lambda c(z_j)), prepared once
/// per scan so that the filter's inner loop evaluates it with a gate and no allocation.
#[derive(Debug, Clone)]
pub struct ContactLikelihood {
    receiver: Vec2,
    heading_rad: f64,
    source: Vec2,
    /// Source and receiver coincide: b = 2 |x - p|, one square root instead of two.
    monostatic: bool,
    folded: bool,
    ranges: Vec<f64>,
    bearings: Vec<f64>,
    half_inv_var_range: f64,
    half_inv_var_bearing: f64,
    range_gate_m: f64,
    max_exponent: f64,
    scale: f64,
    /// b_max: a target farther than this (bistatic) cannot give a contact at all.
    range_max_m: f64,
}

impl ContactLikelihood {
    /// `gate_sigmas`: contacts farther than this many standard deviations in range or
    /// bearing contribute at most exp(-gate^2 / 2) of their peak and are skipped.
    /// `blanking_m`: the detection model's direct-blast window, where no clutter falls.
    pub fn new(
        receiver: &Receiver,
        source: Vec2,
        contacts: &[Contact],
        sensor: &SensorModel,
        gate_sigmas: f64,
        blanking_m: f64,
    ) -> Self {
        let sigma_b = sensor.noise.sigma_range_m;
        let sigma_t = sensor.noise.sigma_bearing_rad();
        let space = receiver.measurement_space(source, &sensor.clutter, blanking_m);
        // f_t / (lambda c) = V / lambda * N N; with no measurement space there can be no
        // contacts, and the sum is empty.
        let scale = space.volume() / sensor.clutter.mean_count / (TAU * sigma_b * sigma_t);
        Self {
            receiver: receiver.position,
            // Wrapped once here so that the inner loop's bearing needs one conditional.
            heading_rad: wrap_angle(receiver.heading_rad),
            source,
            monostatic: source == receiver.position,
            folded: receiver.kind == ArrayKind::TowedLine,
            ranges: contacts.iter().map(|c| c.range_m).collect(),
            bearings: contacts.iter().map(|c| c.bearing_rad).collect(),
            half_inv_var_range: 0.5 / (sigma_b * sigma_b),
            half_inv_var_bearing: 0.5 / (sigma_t * sigma_t),
            range_gate_m: gate_sigmas * sigma_b,
            max_exponent: 0.5 * gate_sigmas * gate_sigmas,
            scale,
            range_max_m: space.range_max_m,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.ranges.is_empty()
    }

    /// l_s(x) = 1 - P_D + P_D sum_j f_t(z_j | x) / (lambda c), for a target at `target` with
    /// detection probability `pd`. Beyond b_max the receiver processes nothing, so such a
    /// target can give no contact: P_D is 0 there, as in [`Receiver::draw_contacts`].
    #[inline]
    pub fn likelihood_ratio(&self, target: Vec2, pd: f64) -> f64 {
        let (b, d) = self.bistatic(target);
        if b > self.range_max_m {
            return 1.0;
        }
        1.0 - pd + pd * self.sum_at(b, d)
    }

    /// sum_j f_t(z_j | x) / (lambda c(z_j)) for a target at `target`.
    #[inline]
    pub fn ratio_sum(&self, target: Vec2) -> f64 {
        let (b, d) = self.bistatic(target);
        self.sum_at(b, d)
    }

    /// The bistatic range of `target` and its offset from the receiver.
    #[inline]
    fn bistatic(&self, target: Vec2) -> (f64, Vec2) {
        let d = target - self.receiver;
        let to_receiver = d.norm();
        let b = if self.monostatic {
            2.0 * to_receiver
        } else {
            to_receiver + (target - self.source).norm()
        };
        (b, d)
    }

    #[inline]
    fn sum_at(&self, b: f64, d: Vec2) -> f64 {
        if self.ranges.is_empty() {
            return 0.0;
        }
        let mut theta = f64::NAN;
        let mut sum = 0.0;
        for (&range, &bearing) in self.ranges.iter().zip(&self.bearings) {
            let db = range - b;
            if db.abs() > self.range_gate_m {
                continue;
            }
            if theta.is_nan() {
                theta = wrap_difference(fast_atan2(d.y, d.x) - self.heading_rad);
            }
            let range_exponent = db * db * self.half_inv_var_range;
            let dt = wrap_difference(bearing - theta);
            let e = range_exponent + dt * dt * self.half_inv_var_bearing;
            if e < self.max_exponent {
                sum += exp_neg(e);
            }
            if self.folded {
                let dm = wrap_difference(bearing + theta);
                let e = range_exponent + dm * dm * self.half_inv_var_bearing;
                if e < self.max_exponent {
                    sum += exp_neg(e);
                }
            }
        }
        sum * self.scale
    }

    /// [`Self::likelihood_ratio`] of each of the first `m` targets of a block (positions
    /// `x[i]`, `y[i]`, detection probability `pd[i]`) into `out[i]`: the same bits, in passes
    /// over the whole block that the compiler vectorises and interleaves (a fixed length, with
    /// selects instead of branches, so that the four register-wide chains of a polynomial
    /// overlap instead of each waiting on its own latency). The lanes from `m` on may hold
    /// anything; their results are meaningless and the caller drops them. First the bistatic
    /// range of every target; then, for each contact within the gate of some target of the
    /// block, the gated exponents and, only where one of them is inside the gate, the
    /// exponentials. A contact whose range is farther than the gate from every target of the
    /// block is skipped for the block (its terms would all be 0), which is how the clutter
    /// far from the particles costs a test, not an exp, per block; the bearings are taken
    /// only for a block that some contact reaches.
    #[inline(always)]
    pub(crate) fn block_ratios(
        &self,
        x: &[f64; LIKELIHOOD_BLOCK],
        y: &[f64; LIKELIHOOD_BLOCK],
        m: usize,
        pd: &[f64; LIKELIHOOD_BLOCK],
        out: &mut [f64; LIKELIHOOD_BLOCK],
    ) {
        debug_assert!(m <= LIKELIHOOD_BLOCK);
        let mut b = [0.0f64; LIKELIHOOD_BLOCK];
        let mut sum = [0.0f64; LIKELIHOOD_BLOCK];
        let (rx, ry) = (self.receiver.x, self.receiver.y);
        let (sx, sy) = (self.source.x, self.source.y);
        // Written as `bistatic` computes them (nalgebra's norm is sqrt(x x + y y)). Lanes
        // past m get an infinite range, which no gate admits.
        for i in 0..LIKELIHOOD_BLOCK {
            let (dx, dy) = (x[i] - rx, y[i] - ry);
            let to_receiver = (dx * dx + dy * dy).sqrt();
            let v = if self.monostatic {
                2.0 * to_receiver
            } else {
                let (ux, uy) = (x[i] - sx, y[i] - sy);
                to_receiver + (ux * ux + uy * uy).sqrt()
            };
            b[i] = if i < m { v } else { f64::INFINITY };
        }
        if !self.ranges.is_empty() {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (i, &v) in b.iter().enumerate() {
                lo = if v < lo { v } else { lo };
                hi = if i < m && v > hi { v } else { hi };
            }
            let gate = self.range_gate_m;
            // Plain loops and no helper closures from here on: whatever is not inlined is
            // compiled without the caller's AVX2 (a measured 15% of the filter's time, when
            // an `Option::get_or_insert_with` held the bearings).
            let mut theta = [0.0f64; LIKELIHOOD_BLOCK];
            let mut have_theta = false;
            for (&range, &bearing) in self.ranges.iter().zip(&self.bearings) {
                // Rounding is monotonic, so range - b >= range - hi and b - range >=
                // lo - range for every target: each has |range - b| > gate, and the
                // per-target test would skip it.
                if range - hi > gate || lo - range > gate {
                    continue;
                }
                if !have_theta {
                    for i in 0..LIKELIHOOD_BLOCK {
                        theta[i] =
                            wrap_difference(fast_atan2(y[i] - ry, x[i] - rx) - self.heading_rad);
                    }
                    have_theta = true;
                }
                self.add_terms(range, bearing, &b, &theta, &mut sum);
            }
            for s in sum.iter_mut() {
                *s *= self.scale;
            }
        }
        // l = 1 - P_D + P_D sum, 1 beyond b_max.
        for i in 0..LIKELIHOOD_BLOCK {
            let l = 1.0 - pd[i] + pd[i] * sum[i];
            out[i] = if b[i] > self.range_max_m { 1.0 } else { l };
        }
    }

    /// Adds one contact's term at each target of a block (bistatic ranges `b`, bearings
    /// `theta`) and, for a folded array, its mirror image's, to `sum`: each exactly what
    /// [`Self::sum_at`] adds. Each test only where the one before passed for some lane of
    /// the block: the range gate, then the gated exponents, then the exponentials, since
    /// most contacts are far from most particles. A lane outside the gate gets 0, and
    /// adding 0 leaves the sum's bits as the scalar path's skip does (the sum is never -0).
    #[inline(always)]
    fn add_terms(
        &self,
        range: f64,
        bearing: f64,
        b: &[f64; LIKELIHOOD_BLOCK],
        theta: &[f64; LIKELIHOOD_BLOCK],
        sum: &mut [f64; LIKELIHOOD_BLOCK],
    ) {
        let mut db = [0.0f64; LIKELIHOOD_BLOCK];
        let mut near = [false; LIKELIHOOD_BLOCK];
        for l in 0..LIKELIHOOD_BLOCK {
            db[l] = range - b[l];
            // `<=` where the scalar path skips on `>`: they differ only for a NaN, whose
            // exponent is NaN too and fails the exponent's test either way.
            near[l] = db[l].abs() <= self.range_gate_m;
        }
        if !any(&near) {
            return;
        }
        let mut range_exponent = [0.0f64; LIKELIHOOD_BLOCK];
        for l in 0..LIKELIHOOD_BLOCK {
            range_exponent[l] = db[l] * db[l] * self.half_inv_var_range;
        }
        let mut e = [0.0f64; LIKELIHOOD_BLOCK];
        for l in 0..LIKELIHOOD_BLOCK {
            let d = wrap_difference(bearing - theta[l]);
            e[l] = range_exponent[l] + d * d * self.half_inv_var_bearing;
        }
        self.add_exponentials(sum, &near, &e);
        if self.folded {
            for l in 0..LIKELIHOOD_BLOCK {
                let d = wrap_difference(bearing + theta[l]);
                e[l] = range_exponent[l] + d * d * self.half_inv_var_bearing;
            }
            self.add_exponentials(sum, &near, &e);
        }
    }

    /// Adds e^-e of the lanes of a block whose exponent `e` is inside the gate (and that are
    /// `near` in range) to `sum`, 0 to the others; nothing if none is inside.
    #[inline(always)]
    fn add_exponentials(
        &self,
        sum: &mut [f64; LIKELIHOOD_BLOCK],
        near: &[bool; LIKELIHOOD_BLOCK],
        e: &[f64; LIKELIHOOD_BLOCK],
    ) {
        let mut inside = [false; LIKELIHOOD_BLOCK];
        for l in 0..LIKELIHOOD_BLOCK {
            inside[l] = near[l] & (e[l] < self.max_exponent);
        }
        if any(&inside) {
            for l in 0..LIKELIHOOD_BLOCK {
                let t = exp_neg(e[l]);
                sum[l] += if inside[l] { t } else { 0.0 };
            }
        }
    }
}

/// Whether any lane is set, folded without a branch per lane.
#[inline(always)]
fn any(lanes: &[bool; LIKELIHOOD_BLOCK]) -> bool {
    lanes.iter().fold(false, |any, &x| any | x)
}

/// Targets per block of [`ContactLikelihood::block_ratios`]: its columns (three of them) sit
/// on the stack and in the L1 cache.
pub(crate) const LIKELIHOOD_BLOCK: usize = 16;

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sensor() -> SensorModel {
        SensorModel {
            noise: SensorNoise {
                sigma_range_m: 15.0,
                sigma_bearing_deg: 2.0,
            },
            clutter: ClutterModel {
                mean_count: 10.0,
                max_range_m: 20_000.0,
            },
        }
    }

    fn line(x: f64, y: f64, heading: f64) -> Receiver {
        Receiver {
            position: Vec2::new(x, y),
            heading_rad: heading,
            kind: ArrayKind::TowedLine,
        }
    }

    /// The case proptest found: a target 50 m from the receiver on its baseline to the
    /// source. The target comes back; its ghost is the receiver itself.
    #[test]
    fn a_target_on_the_baseline_has_its_ghost_at_the_receiver() {
        let receiver = line(-297.869, -1633.556, -1.35438);
        let source = Vec2::new(-2260.005, -1329.696);
        let bearing = -1.94113;
        let direction = receiver.heading_rad + bearing;
        let target = receiver.position + 50.0 * Vec2::new(direction.cos(), direction.sin());
        let contact = receiver.observe(target, source);
        let side = Side::of(bearing);
        let back = receiver.invert(&contact, side, source).unwrap();
        assert!((back - target).norm() < 1e-4, "{back:?} vs {target:?}");
        let ghost = receiver.invert(&contact, side.mirror(), source).unwrap();
        assert!((ghost - receiver.position).norm() < 1e-3, "{ghost:?}");
    }

    proptest! {
        #[test]
        fn inverse_of_forward_is_identity_on_both_sides(
            rx in -3000.0f64..3000.0, ry in -3000.0f64..3000.0, heading in -PI..PI,
            sx in -3000.0f64..3000.0, sy in -3000.0f64..3000.0,
            range in 50.0f64..8000.0, bearing in -3.1f64..3.1,
        ) {
            let receiver = line(rx, ry, heading);
            let source = Vec2::new(sx, sy);
            let direction = heading + bearing;
            let target = receiver.position + range * Vec2::new(direction.cos(), direction.sin());
            let contact = receiver.observe(target, source);
            let side = Side::of(bearing);
            let back = receiver.invert(&contact, side, source).expect("a target is on its own ellipse");
            prop_assert!((back - target).norm() < 1e-6 * (1.0 + range), "{back:?} vs {target:?}");
            // The other side gives the ghost: a different point with the very same contact.
            let ghost = receiver.invert(&contact, side.mirror(), source).unwrap();
            let again = receiver.observe(ghost, source);
            prop_assert!((again.range_m - contact.range_m).abs() < 1e-6 * contact.range_m);
            // A target on the segment from the receiver to the source has a bistatic range
            // equal to the baseline: its ellipse collapses onto the segment and the ghost
            // onto the receiver, where a bearing means nothing (a case proptest found: the
            // ghost 1e-6 m from the receiver, its bearing 5e-8 rad off). Elsewhere the
            // ghost's bearing is the contact's to 1e-9 rad.
            if (ghost - receiver.position).norm() >= 1.0 {
                prop_assert!((again.bearing_rad - contact.bearing_rad).abs() < 1e-9);
            }
        }

        #[test]
        fn unambiguous_inverse_ignores_the_side(
            heading in -PI..PI, range in 10.0f64..5000.0, bearing in -3.1f64..3.1,
        ) {
            let receiver = Receiver { position: Vec2::new(10.0, -20.0), heading_rad: heading, kind: ArrayKind::RangeBearing };
            let source = receiver.position; // monostatic
            let direction = heading + bearing;
            let target = receiver.position + range * Vec2::new(direction.cos(), direction.sin());
            let contact = receiver.observe(target, source);
            prop_assert!((contact.range_m - 2.0 * range).abs() < 1e-9 * range);
            for side in [Side::Port, Side::Starboard] {
                let back = receiver.invert(&contact, side, source).unwrap();
                prop_assert!((back - target).norm() < 1e-6 * (1.0 + range));
            }
        }

        #[test]
        fn folded_density_is_symmetric_in_the_mirror_bearing(
            heading in -PI..PI, range in 200.0f64..6000.0, bearing in 0.0f64..PI,
            contact_range in 0.0f64..100.0, contact_bearing in 0.0f64..PI,
        ) {
            let receiver = line(0.0, 0.0, heading);
            let source = Vec2::new(-400.0, 300.0);
            let dir = |b: f64| Vec2::new((heading + b).cos(), (heading + b).sin());
            let target = receiver.position + range * dir(bearing);
            let ghost = receiver.ghost(target, source);
            let b = receiver.observe(target, source).range_m;
            let z = Contact { range_m: b + contact_range - 50.0, bearing_rad: contact_bearing };
            let noise = sensor().noise;
            let f_target = receiver.target_density(&z, target, source, &noise);
            let f_ghost = receiver.target_density(&z, ghost, source, &noise);
            prop_assert!((f_target - f_ghost).abs() <= 1e-9 * f_target.max(1e-300));
        }

        #[test]
        fn gated_ratio_sum_matches_the_exact_density(
            x in -5000.0f64..5000.0, y in -5000.0f64..5000.0, heading in -PI..PI,
            db in -60.0f64..60.0, dtheta in -0.15f64..0.15, towed in proptest::bool::ANY,
            blanking in 0.0f64..1000.0,
        ) {
            let sensor = sensor();
            let kind = if towed { ArrayKind::TowedLine } else { ArrayKind::RangeBearing };
            let receiver = Receiver { position: Vec2::new(100.0, 200.0), heading_rad: heading, kind };
            let source = Vec2::new(-1000.0, 0.0);
            let target = Vec2::new(x, y);
            let truth = receiver.observe(target, source);
            let contacts = [
                Contact { range_m: truth.range_m + db, bearing_rad: receiver.reported_bearing(wrap_angle(relative_bearing(target, receiver.position, heading) + dtheta)) },
                Contact { range_m: truth.range_m + 3000.0, bearing_rad: 0.3 },
            ];
            let fast = ContactLikelihood::new(&receiver, source, &contacts, &sensor, 8.0, blanking).ratio_sum(target);
            let space = receiver.measurement_space(source, &sensor.clutter, blanking);
            let intensity = sensor.clutter.mean_count * space.clutter_density();
            let exact: f64 = contacts.iter().map(|c| receiver.target_density(c, target, source, &sensor.noise) / intensity).sum();
            // fast_atan2 is within 1e-8 rad: at 0.15 rad off a 2 degree sigma that moves the
            // term by d * 1e-8 / sigma^2, about 1e-6 of it.
            prop_assert!((fast - exact).abs() <= 1e-5 * exact + 1e-12, "fast {fast} exact {exact}");
        }
    }

    /// Midpoint-rule integral of the target density over range and bearing.
    fn integrate(receiver: &Receiver, target: Vec2, source: Vec2) -> f64 {
        let noise = sensor().noise;
        let b0 = receiver.observe(target, source).range_m;
        let (lo, hi) = match receiver.kind {
            ArrayKind::TowedLine => (0.0, PI),
            ArrayKind::RangeBearing => (-PI, PI),
        };
        let (nb, nt) = (400, 20_000);
        let (b_lo, b_hi) = (
            b0 - 10.0 * noise.sigma_range_m,
            b0 + 10.0 * noise.sigma_range_m,
        );
        let (db, dt) = ((b_hi - b_lo) / nb as f64, (hi - lo) / nt as f64);
        let mut total = 0.0;
        for i in 0..nb {
            let range_m = b_lo + (i as f64 + 0.5) * db;
            for j in 0..nt {
                let bearing_rad = lo + (j as f64 + 0.5) * dt;
                total += receiver.target_density(
                    &Contact {
                        range_m,
                        bearing_rad,
                    },
                    target,
                    source,
                    &noise,
                );
            }
        }
        total * db * dt
    }

    #[test]
    fn target_density_integrates_to_one_over_the_measurement_space() {
        let source = Vec2::new(-500.0, 250.0);
        // Broadside, near endfire forward, near endfire aft, and off the axis on starboard.
        for bearing_deg in [70.0f64, 1.0, 179.0, -120.0] {
            for kind in [ArrayKind::TowedLine, ArrayKind::RangeBearing] {
                let receiver = Receiver {
                    position: Vec2::new(0.0, 0.0),
                    heading_rad: 0.4,
                    kind,
                };
                let direction = 0.4 + bearing_deg.to_radians();
                let target = 3000.0 * Vec2::new(direction.cos(), direction.sin());
                let integral = integrate(&receiver, target, source);
                assert!(
                    (integral - 1.0).abs() < 1e-3,
                    "{kind:?} at {bearing_deg} deg: {integral}"
                );
            }
        }
    }

    #[test]
    fn no_ellipse_inside_the_direct_path() {
        let receiver = line(0.0, 0.0, 0.0);
        let source = Vec2::new(1000.0, 0.0);
        let contact = Contact {
            range_m: 999.0,
            bearing_rad: 1.0,
        };
        assert_eq!(receiver.invert(&contact, Side::Port, source), None);
    }

    #[test]
    fn clutter_fills_the_measurement_space_at_the_mean_rate() {
        let sensor = sensor();
        let receiver = line(0.0, 0.0, 0.0);
        let source = Vec2::new(2000.0, 0.0);
        for blanking in [0.0, 900.0] {
            let mut rng = crate::rng::stream(3, 0, crate::rng::Purpose::Contacts { receiver: 0 });
            let scans = 4000;
            let mut count = 0usize;
            let mut lowest = f64::INFINITY;
            for _ in 0..scans {
                let drawn = receiver.draw_contacts(
                    source,
                    None,
                    &sensor,
                    blanking,
                    &mut rng.clone(),
                    &mut rng,
                );
                assert_eq!(drawn.target_index, None);
                for c in &drawn.contacts {
                    assert!(c.range_m >= 2000.0 + blanking && c.range_m <= 20_000.0);
                    assert!((0.0..=PI).contains(&c.bearing_rad));
                    lowest = lowest.min(c.range_m);
                }
                count += drawn.contacts.len();
            }
            let mean = count as f64 / scans as f64;
            // Poisson(10) over 4000 scans: standard error 0.05.
            assert!((mean - 10.0).abs() < 0.25, "mean clutter count {mean}");
            // 40,000 uniform draws over 18 km reach within a few metres of the window's start:
            // the blanked window is empty and nothing beyond it is.
            assert!(
                lowest - (2000.0 + blanking) < 20.0,
                "lowest clutter range {lowest}"
            );
        }
    }

    /// The direct-blast window holds no clutter, so the clutter density is taken over the
    /// ranges the receiver hears: c(z) = 1 / ((b_max - |p - s| - blanking) V_theta).
    #[test]
    fn the_clutter_density_leaves_out_the_blanked_window() {
        let sensor = sensor();
        let receiver = line(0.0, 0.0, 0.0);
        let source = Vec2::new(2000.0, 0.0);
        let open = receiver.measurement_space(source, &sensor.clutter, 0.0);
        let blanked = receiver.measurement_space(source, &sensor.clutter, 900.0);
        assert_eq!(open.range_min_m, 2000.0);
        assert_eq!(blanked.range_min_m, 2900.0);
        assert!(
            (blanked.clutter_density() * (20_000.0 - 2900.0) * PI - 1.0).abs() < 1e-12,
            "{}",
            blanked.clutter_density()
        );
    }

    #[test]
    fn detections_happen_at_the_detection_probability() {
        let mut sensor = sensor();
        sensor.clutter.mean_count = 1e-9;
        let receiver = line(0.0, 0.0, 0.0);
        let source = Vec2::new(0.0, 0.0);
        let target = State::new(1000.0, 0.0, 1000.0, 0.0);
        let mut rng = crate::rng::stream(4, 0, crate::rng::Purpose::Contacts { receiver: 0 });
        let mut clutter = crate::rng::stream(4, 1, crate::rng::Purpose::Contacts { receiver: 0 });
        let scans = 10_000;
        let detected = (0..scans)
            .filter(|_| {
                receiver
                    .draw_contacts(
                        source,
                        Some((&target, 0.7)),
                        &sensor,
                        0.0,
                        &mut rng,
                        &mut clutter,
                    )
                    .target_index
                    .is_some()
            })
            .count();
        let rate = detected as f64 / scans as f64;
        assert!((rate - 0.7).abs() < 0.02, "detection rate {rate}");
    }
}
