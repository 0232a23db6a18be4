//! Harrison's energy-flux propagation (Weston 1971; Harrison, IEEE JOE 30, 2005): the
//! depth-averaged one-way intensity of an isovelocity waveguide as an integral over ray
//! angle of |R(theta)| raised to the number of bottom bounces, with the exact Rayleigh
//! coefficient; the spherical-spreading floor of the near field; the bottom-reverberation
//! kernel K(r) (the same integral weighted by the Lambert factor sin theta); and the
//! small-angle closed forms of both.
//!
//! Intensities are re the intensity at 1 m from the source, so TL = -10 log10 I.

use super::environment::Waveguide;
use super::quadrature::{gauss_legendre, push_panel};
use super::reflection::BottomReflection;

/// Gauss-Legendre points per angle panel.
const NODES_PER_PANEL: usize = 8;
/// Uniform panels on [0, theta_c]: below the critical angle the integrand at range r is
/// close to exp(-alpha r theta^2 / 2H), smooth, and narrower the farther the range.
const PANELS_BELOW_CRITICAL: usize = 64;
/// Panels above the critical angle, in two halves graded geometrically towards their ends:
/// towards theta_c, where |R| has a square-root cusp and, over a lossless bottom, the
/// integrand falls like a step; towards pi/2, where tan(theta) diverges and at short range
/// the integrand falls from 1 to 0 within r |ln R| / H of normal incidence.
const PANELS_PER_GRADED_HALF: usize = 32;
const GRADING_RATIO: f64 = 1.5;

/// One quadrature node of the angle integrals.
#[derive(Debug, Clone, Copy, PartialEq)]
struct AngleNode {
    /// Quadrature weight.
    weight: f64,
    /// Weight times sin(theta): Lambert's factor for the reverberation kernel.
    kernel_weight: f64,
    /// tan(theta) ln|R(theta)| / H, per metre: the integrand is exp(range * decay).
    decay: f64,
}

/// The flux model of one waveguide at one frequency.
#[derive(Debug, Clone, PartialEq)]
pub struct FluxModel {
    depth_m: f64,
    absorption_db_per_m: f64,
    reflection: BottomReflection,
    loss_rate: f64,
    nodes: Vec<AngleNode>,
}

impl FluxModel {
    pub fn new(waveguide: &Waveguide) -> Self {
        let reflection = BottomReflection::new(waveguide.water_speed_m_s, &waveguide.bottom);
        let abscissae = angle_abscissae(reflection.critical_angle_rad());
        let depth = waveguide.depth_m;
        let nodes = abscissae
            .into_iter()
            .map(|(theta, weight)| AngleNode {
                weight,
                kernel_weight: weight * theta.sin(),
                // |R| rounds to just above 1 over a lossless bottom below theta_c; a passive
                // bottom never amplifies, so that is noise to drop.
                decay: (theta.tan() * reflection.magnitude(theta).ln() / depth).min(0.0),
            })
            .collect();
        Self {
            depth_m: depth,
            absorption_db_per_m: waveguide.absorption_db_per_m,
            loss_rate: reflection.small_angle_loss_rate(),
            reflection,
            nodes,
        }
    }

    /// The flux of a refracting water column (Weston's ray invariants): rays are labelled
    /// by their horizontal slowness u = cos(theta(z)) / c(z), the same all along them. For
    /// each, the cycle distance D(u) = 2 int cot(theta) dz over the ray's span, and the
    /// depth averages over source and receiver J1 = int c cot(theta) dz and
    /// J2 = int dz / sin(theta), give the depth-averaged intensity and kernel
    ///
    ///   I(r) = (4 / (r H^2)) int du (J1 J2 / D) |R(theta_b)|^(2 r / D),
    ///   K(r) = (2 / (r H)) int du (J1 / D) |R(theta_b)|^(2 r / D),
    ///
    /// which are the isovelocity formulas when c is constant (D = 2 H cot(theta),
    /// J1 = c H cot(theta), J2 = H / sin(theta)). With 1/c^2 linear in each layer the three
    /// integrals are closed-form, turning points included. The bottom-reaching rays are
    /// integrated over the grazing angle at the bottom theta_b (cos(theta_b) = c(H) u) on the
    /// isovelocity panels; rays that never reach the bottom (u > 1/c(H), ducted where the
    /// water is slower than at the bottom) keep their energy and add to I only.
    pub fn refracting(waveguide: &Waveguide) -> Self {
        let column = &waveguide.column;
        let depth = column.depth_m();
        let c_bottom = column.bottom_speed();
        let reflection = BottomReflection::new(c_bottom, &waveguide.bottom);
        let mut nodes = Vec::new();
        let mut push = |weight: f64, u: f64, bottom_loss: Option<f64>| {
            for span in ray_spans(column, u) {
                let shape = 2.0 * span.j1 / span.cycle_m;
                let (decay, kernel_weight) = match bottom_loss {
                    Some(ln_r) if span.touches_bottom => {
                        ((2.0 * ln_r / span.cycle_m).min(0.0), weight * shape)
                    }
                    _ => (0.0, 0.0),
                };
                nodes.push(AngleNode {
                    weight: weight * shape * span.j2 / depth,
                    kernel_weight,
                    decay,
                });
            }
        };
        for (theta, weight) in angle_abscissae(reflection.critical_angle_rad()) {
            let u = theta.cos() / c_bottom;
            // du = sin(theta_b) d theta_b / c(H).
            let jacobian = theta.sin() / c_bottom;
            push(weight * jacobian, u, Some(reflection.magnitude(theta).ln()));
        }
        let u_max = 1.0 / column.min_speed();
        let u_bottom = 1.0 / c_bottom;
        if u_max > u_bottom * (1.0 + 1e-12) {
            let rule = gauss_legendre(NODES_PER_PANEL);
            let mut abscissae = Vec::new();
            let step = (u_max - u_bottom) / PANELS_BELOW_CRITICAL as f64;
            for i in 0..PANELS_BELOW_CRITICAL {
                let a = u_bottom + i as f64 * step;
                push_panel(&rule, a, a + step, &mut abscissae);
            }
            for (u, weight) in abscissae {
                push(weight, u, None);
            }
        }
        Self {
            depth_m: depth,
            absorption_db_per_m: waveguide.absorption_db_per_m,
            loss_rate: reflection.small_angle_loss_rate(),
            reflection,
            nodes,
        }
    }

    pub fn reflection(&self) -> &BottomReflection {
        &self.reflection
    }

    /// alpha in -ln|R|^2 ~ alpha theta, nepers per radian.
    pub fn small_angle_loss_rate(&self) -> f64 {
        self.loss_rate
    }

    #[inline]
    fn absorption(&self, range_m: f64) -> f64 {
        10f64.powf(-0.1 * self.absorption_db_per_m * range_m)
    }

    /// The two angle integrals at `range_m`: int |R|^(r tan(theta) / H) d theta and the same
    /// weighted by sin(theta).
    pub fn angle_integrals(&self, range_m: f64) -> (f64, f64) {
        let mut flux = 0.0;
        let mut kernel = 0.0;
        for node in &self.nodes {
            let bounces = (range_m * node.decay).exp();
            flux += node.weight * bounces;
            kernel += node.kernel_weight * bounces;
        }
        (flux, kernel)
    }

    /// The flux integral alone, (2 / (r H)) int |R|^(r tan(theta) / H) d theta, with volume
    /// absorption: what the reference calls `flux_exact`. Underestimates inside ~H / pi.
    pub fn flux_intensity(&self, range_m: f64) -> f64 {
        let (flux, _) = self.angle_integrals(range_m);
        2.0 * flux / (range_m * self.depth_m) * self.absorption(range_m)
    }

    /// One-way intensity: the larger of the flux integral and spherical spreading 1 / r^2,
    /// then volume absorption.
    pub fn intensity(&self, range_m: f64) -> f64 {
        self.scaled_intensity(range_m) / (range_m * range_m)
    }

    /// r^2 times [`Self::intensity`], finite at r = 0 (where it is 1): what the tables
    /// interpolate.
    pub fn scaled_intensity(&self, range_m: f64) -> f64 {
        let (flux, _) = self.angle_integrals(range_m);
        self.scaled_intensity_from(range_m, flux)
    }

    fn scaled_intensity_from(&self, range_m: f64, flux: f64) -> f64 {
        (2.0 * range_m * flux / self.depth_m).max(1.0) * self.absorption(range_m)
    }

    /// One-way transmission loss, dB re 1 m.
    pub fn transmission_loss_db(&self, range_m: f64) -> f64 {
        -10.0 * self.intensity(range_m).log10()
    }

    /// The bottom-reverberation kernel K(r) = (1 / (r H)) int sin(theta) |R|^(r tan(theta)
    /// / H) d theta, with volume absorption: the down-going intensity at the bottom at
    /// range r times Lambert's sin(theta), and by reciprocity the same for the way back.
    /// RL = SL + 10 log10(mu A K(r1) K(r2)).
    pub fn reverberation_kernel(&self, range_m: f64) -> f64 {
        self.scaled_kernel(range_m) / range_m
    }

    /// r times [`Self::reverberation_kernel`], finite at r = 0 (where it is 1 / H).
    pub fn scaled_kernel(&self, range_m: f64) -> f64 {
        let (_, kernel) = self.angle_integrals(range_m);
        kernel / self.depth_m * self.absorption(range_m)
    }

    /// Both scaled quantities from one pass over the angle nodes.
    pub(crate) fn scaled_intensity_and_kernel(&self, range_m: f64) -> (f64, f64) {
        let (flux, kernel) = self.angle_integrals(range_m);
        (
            self.scaled_intensity_from(range_m, flux),
            kernel / self.depth_m * self.absorption(range_m),
        )
    }

    /// Harrison's closed form with -ln|R|^2 ~ alpha theta up to theta_c:
    /// (1 / (r H)) sqrt(2 pi H / (alpha r)) erf(theta_c sqrt(alpha r / (2 H))), absorbed.
    pub fn closed_form_intensity(&self, range_m: f64) -> f64 {
        self.closed_form_intensity_with(range_m, self.loss_rate)
    }

    /// The closed form with a given loss rate `alpha` (nepers per radian).
    pub fn closed_form_intensity_with(&self, range_m: f64, alpha: f64) -> f64 {
        let a = alpha * range_m / (2.0 * self.depth_m);
        let theta_c = self.reflection.critical_angle_rad();
        // int_0^theta_c exp(-a theta^2) d theta, with its series where a theta_c^2 is tiny.
        let gaussian = if a * theta_c * theta_c < 1e-8 {
            theta_c * (1.0 - a * theta_c * theta_c / 3.0)
        } else {
            0.5 * (std::f64::consts::PI / a).sqrt() * libm::erf(theta_c * a.sqrt())
        };
        2.0 * gaussian / (range_m * self.depth_m) * self.absorption(range_m)
    }

    /// The closed-form kernel (1 - exp(-alpha r theta_c^2 / (2 H))) / (alpha r^2), absorbed.
    pub fn closed_form_reverberation_kernel(&self, range_m: f64) -> f64 {
        let a = self.loss_rate * range_m / (2.0 * self.depth_m);
        let theta_c = self.reflection.critical_angle_rad();
        // int_0^theta_c theta exp(-a theta^2) d theta.
        let moment = if a * theta_c * theta_c < 1e-12 {
            0.5 * theta_c * theta_c
        } else {
            -(-a * theta_c * theta_c).exp_m1() / (2.0 * a)
        };
        moment / (range_m * self.depth_m) * self.absorption(range_m)
    }
}

/// One connected vertical span of a ray (where it is not evanescent) and its integrals.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RaySpan {
    /// D = 2 int cot(theta) dz, m.
    cycle_m: f64,
    /// int c cot(theta) dz, m^2/s.
    j1: f64,
    /// int dz / sin(theta), m.
    j2: f64,
    touches_bottom: bool,
}

/// The spans of the ray of horizontal slowness `u` in `column`, with the closed-form
/// integrals: with w = 1/c^2 - u^2 linear in z within a layer (slope b),
/// cot(theta) = u / sqrt(w), c cot(theta) = u / (s sqrt(w)), 1 / sin(theta) = s / sqrt(w),
/// s = sqrt(w + u^2), and their antiderivatives in w are 2 u sqrt(w), 2 u ln(sqrt(w) + s)
/// and sqrt(w) s + u^2 ln(sqrt(w) + s), each over b.
fn ray_spans(column: &super::column::WaterColumn, u: f64) -> Vec<RaySpan> {
    let u2 = u * u;
    let mut spans = Vec::new();
    let mut current: Option<RaySpan> = None;
    let nodes = column.nodes();
    let log_term = |w: f64| (w.sqrt() + (w + u2).sqrt()).ln();
    let f_j2 = |w: f64| (w * (w + u2)).sqrt() + u2 * log_term(w);
    for pair in nodes.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let dz = b.depth_m - a.depth_m;
        let (wa, wb) = (a.slowness_sq - u2, b.slowness_sq - u2);
        let slope = (wb - wa) / dz;
        // The part of the layer where the ray propagates (w >= 0), and whether it
        // reaches the layer's ends.
        let (w0, w1, reaches_top, reaches_bottom) = match (wa >= 0.0, wb >= 0.0) {
            (true, true) => (wa, wb, true, true),
            (true, false) => (wa, 0.0, true, false),
            (false, true) => (0.0, wb, false, true),
            (false, false) => {
                if let Some(span) = current.take() {
                    spans.push(span);
                }
                continue;
            }
        };
        let (d, j1, j2) = if (w1 - w0).abs() <= 1e-12 * (w0 + w1 + u2) {
            // Constant w over the layer (part).
            let w = 0.5 * (w0 + w1);
            let length = if reaches_top && reaches_bottom {
                dz
            } else {
                0.0
            };
            let root = w.sqrt();
            (
                2.0 * length * u / root,
                length * u / (root * (w + u2).sqrt()),
                length * (w + u2).sqrt() / root,
            )
        } else {
            (
                2.0 * 2.0 * u * (w1.sqrt() - w0.sqrt()) / slope,
                2.0 * u * (log_term(w1) - log_term(w0)) / slope,
                (f_j2(w1) - f_j2(w0)) / slope,
            )
        };
        if !reaches_top {
            if let Some(span) = current.take() {
                spans.push(span);
            }
        }
        let span = current.get_or_insert(RaySpan {
            cycle_m: 0.0,
            j1: 0.0,
            j2: 0.0,
            touches_bottom: false,
        });
        span.cycle_m += d;
        span.j1 += j1;
        span.j2 += j2;
        if !reaches_bottom {
            if let Some(span) = current.take() {
                spans.push(span);
            }
        }
    }
    if let Some(mut span) = current.take() {
        span.touches_bottom = true;
        spans.push(span);
    }
    spans.retain(|s| s.cycle_m > 0.0 && s.cycle_m.is_finite());
    spans
}

/// Gauss-Legendre nodes (angle, weight) over [0, pi/2] for grazing angles at the bottom:
/// uniform panels below the critical angle, geometrically graded ones above it.
fn angle_abscissae(critical: f64) -> Vec<(f64, f64)> {
    let rule = gauss_legendre(NODES_PER_PANEL);
    let mut abscissae = Vec::new();
    let below = critical / PANELS_BELOW_CRITICAL as f64;
    for i in 0..PANELS_BELOW_CRITICAL {
        push_panel(
            &rule,
            i as f64 * below,
            (i + 1) as f64 * below,
            &mut abscissae,
        );
    }
    let middle = 0.5 * (critical + std::f64::consts::FRAC_PI_2);
    let half = middle - critical;
    // Edges at distance half * ratio^-k from each end, k = n-1 .. 0.
    let graded = |k: usize| half * GRADING_RATIO.powi(-(k as i32));
    let mut edges = vec![critical];
    edges.extend(
        (1..PANELS_PER_GRADED_HALF)
            .rev()
            .map(|k| critical + graded(k)),
    );
    edges.push(middle);
    edges.extend((1..PANELS_PER_GRADED_HALF).map(|k| std::f64::consts::FRAC_PI_2 - graded(k)));
    edges.push(std::f64::consts::FRAC_PI_2);
    for pair in edges.windows(2) {
        push_panel(&rule, pair[0], pair[1], &mut abscissae);
    }
    abscissae
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::shelf_environment;

    fn shelf(attenuation: f64, absorption: bool) -> FluxModel {
        FluxModel::new(
            &Waveguide::new(&shelf_environment(attenuation, absorption), 3000.0).unwrap(),
        )
    }

    /// A brute-force midpoint rule over [0, pi/2], independent of the panel layout.
    fn midpoint(model: &FluxModel, range_m: f64, weight: impl Fn(f64) -> f64) -> f64 {
        let n = 200_000;
        let h = std::f64::consts::FRAC_PI_2 / n as f64;
        (0..n)
            .map(|i| {
                let theta = (i as f64 + 0.5) * h;
                let r = model.reflection().magnitude(theta);
                weight(theta) * r.powf(range_m * theta.tan() / model.depth_m)
            })
            .sum::<f64>()
            * h
    }

    #[test]
    fn panel_quadrature_converges_to_the_integral() {
        for attenuation in [0.8, 0.0] {
            let model = shelf(attenuation, false);
            for range in [1.0, 30.0, 300.0, 3000.0, 30_000.0] {
                let (flux, kernel) = model.angle_integrals(range);
                let flux_ref = midpoint(&model, range, |_| 1.0);
                let kernel_ref = midpoint(&model, range, f64::sin);
                assert!(
                    (flux / flux_ref - 1.0).abs() < 2e-5,
                    "att {attenuation} r {range}: {flux} vs {flux_ref}"
                );
                assert!(
                    (kernel / kernel_ref - 1.0).abs() < 2e-5,
                    "att {attenuation} r {range}: {kernel} vs {kernel_ref}"
                );
            }
        }
    }

    #[test]
    fn refracting_flux_of_isovelocity_water_is_the_isovelocity_flux() {
        for attenuation in [0.8, 0.0] {
            let guide = Waveguide::new(&shelf_environment(attenuation, true), 3000.0).unwrap();
            let (iso, rays) = (FluxModel::new(&guide), FluxModel::refracting(&guide));
            for range in [1.0, 300.0, 3000.0, 30_000.0] {
                let (a, b) = (iso.intensity(range), rays.intensity(range));
                assert!((a / b - 1.0).abs() < 1e-9, "r {range}: {a} vs {b}");
                let (a, b) = (
                    iso.reverberation_kernel(range),
                    rays.reverberation_kernel(range),
                );
                assert!((a / b - 1.0).abs() < 1e-9, "r {range}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn ray_spans_turn_where_the_water_is_too_slow() {
        use crate::acoustics::column::WaterColumn;
        use crate::acoustics::environment::SoundSpeedPoint;
        let point = |depth_m, speed_m_s| SoundSpeedPoint { depth_m, speed_m_s };
        // Downward refracting: a ray with phase speed 1510 m/s turns where c = 1510.
        let column = WaterColumn::new(&[point(0.0, 1530.0), point(100.0, 1500.0)], 100.0);
        let spans = ray_spans(&column, 1.0 / 1510.0);
        assert_eq!(spans.len(), 1);
        assert!(spans[0].touches_bottom);
        // The cycle distance against a fine midpoint sum of 2 cot(theta) dz.
        let n = 2_000_000;
        let u = 1.0 / 1510.0;
        let numeric: f64 = (0..n)
            .map(|i| {
                let z = (i as f64 + 0.5) * 100.0 / n as f64;
                let w = column.slowness_sq(z) - u * u;
                if w > 0.0 {
                    2.0 * u / w.sqrt() * 100.0 / n as f64
                } else {
                    0.0
                }
            })
            .sum();
        assert!(
            (spans[0].cycle_m / numeric - 1.0).abs() < 1e-3,
            "{} vs {numeric}",
            spans[0].cycle_m
        );
        // A sound channel: slow in the middle, a ray slower than both ends is ducted.
        let channel = WaterColumn::new(
            &[
                point(0.0, 1520.0),
                point(50.0, 1500.0),
                point(100.0, 1520.0),
            ],
            100.0,
        );
        let spans = ray_spans(&channel, 1.0 / 1510.0);
        assert_eq!(spans.len(), 1);
        assert!(!spans[0].touches_bottom);
        let model = FluxModel::refracting(
            &Waveguide::new(
                &crate::acoustics::EnvironmentConfig {
                    water_depth_m: 100.0,
                    sound_speed_profile: vec![
                        point(0.0, 1520.0),
                        point(50.0, 1500.0),
                        point(100.0, 1520.0),
                    ],
                    bottom: crate::acoustics::fixtures::sand(0.8),
                    volume_absorption: false,
                },
                3000.0,
            )
            .unwrap(),
        );
        // The ducted energy never meets the bottom: far out it dominates, falling as 1/r.
        let (i1, i2) = (model.intensity(100_000.0), model.intensity(200_000.0));
        assert!((i1 / i2 - 2.0).abs() < 0.05, "{i1} {i2}");
    }

    #[test]
    fn near_field_follows_spherical_spreading() {
        let model = shelf(0.8, false);
        // Well inside H / pi the flux integral falls below 1 / r^2.
        for range in [1.0, 5.0, 10.0] {
            assert!(model.flux_intensity(range) < 1.0 / (range * range));
            assert!((model.intensity(range) * range * range - 1.0).abs() < 1e-12);
        }
        assert_eq!(model.scaled_intensity(0.0), 1.0);
        assert!((model.scaled_kernel(0.0) - 1.0 / 100.0).abs() < 1e-9);
        // Far out the flux wins.
        assert!(model.flux_intensity(1000.0) > 1e-6);
        assert_eq!(model.intensity(1000.0), model.flux_intensity(1000.0));
    }

    #[test]
    fn closed_forms_are_the_small_angle_integrals() {
        // With -ln|R|^2 = alpha theta, tan(theta) = sin(theta) = theta and no reflection
        // above theta_c, the integrals are the closed forms.
        let model = shelf(0.8, false);
        let alpha = model.small_angle_loss_rate();
        let theta_c = model.reflection().critical_angle_rad();
        for range in [300.0, 3000.0, 30_000.0] {
            let n = 100_000;
            let h = theta_c / n as f64;
            let (mut flux, mut kernel) = (0.0, 0.0);
            for i in 0..n {
                let theta = (i as f64 + 0.5) * h;
                let bounces = (-alpha * range * theta * theta / (2.0 * 100.0)).exp();
                flux += bounces * h;
                kernel += theta * bounces * h;
            }
            let scale = 1.0 / (range * 100.0);
            let closed = model.closed_form_intensity(range);
            assert!(
                (closed / (2.0 * flux * scale) - 1.0).abs() < 1e-6,
                "r {range}"
            );
            let k_closed = model.closed_form_reverberation_kernel(range);
            assert!(
                (k_closed / (kernel * scale) - 1.0).abs() < 1e-6,
                "r {range}"
            );
        }
        // Without loss the closed form is the cylindrical 2 theta_c / (r H).
        let lossless = shelf(0.0, false);
        let theta_c = lossless.reflection().critical_angle_rad();
        let r = 5000.0;
        assert!((lossless.closed_form_intensity(r) - 2.0 * theta_c / (r * 100.0)).abs() < 1e-15);
        assert!(
            (lossless.closed_form_reverberation_kernel(r) - 0.5 * theta_c * theta_c / (r * 100.0))
                .abs()
                < 1e-15
        );
    }

    #[test]
    fn volume_absorption_multiplies_every_intensity() {
        let dry = shelf(0.8, false);
        let wet = shelf(0.8, true);
        let r = 10_000.0;
        let factor = 10f64.powf(-0.1 * crate::acoustics::thorp_absorption_db_per_km(3000.0) * 10.0);
        assert!((wet.intensity(r) / dry.intensity(r) - factor).abs() < 1e-12);
        assert!((wet.reverberation_kernel(r) / dry.reverberation_kernel(r) - factor).abs() < 1e-12);
        assert!(
            (wet.closed_form_intensity(r) / dry.closed_form_intensity(r) - factor).abs() < 1e-12
        );
    }
}
