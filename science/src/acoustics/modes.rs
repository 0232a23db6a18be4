//! Normal modes of the isovelocity Pekeris waveguide (Jensen, Kuperman, Porter, Schmidt,
//! Computational Ocean Acoustics, ch. 5): a water layer over a fluid half-space. Every
//! propagating mode's eigenvalue from the dispersion relation, its normalised mode function,
//! its attenuation from the bottom loss by perturbation theory, and the coherent,
//! incoherent and range-averaged transmission loss of the mode sum.
//!
//! Pressure is re the free-field pressure at 1 m, so TL = -10 log10 |p / p0|^2.

use nalgebra::Complex;

use super::environment::{Waveguide, WATER_DENSITY_G_CM3};
use super::quadrature::beat_resolved_mean;
use super::reflection::loss_tangent;
use crate::config::ConfigError;

/// One propagating mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mode {
    /// k_z, the vertical wavenumber in the water, rad/m.
    pub vertical_wavenumber: f64,
    /// Re k_r, the horizontal wavenumber (eigenvalue), rad/m.
    pub horizontal_wavenumber: f64,
    /// Im k_r from the bottom's attenuation, nepers per metre.
    pub attenuation_np_per_m: f64,
    /// gamma, the decay rate of the mode into the bottom, per metre.
    pub bottom_decay_per_m: f64,
    /// A, with psi(z) = A sin(k_z z) in the water and int psi^2 / rho dz = 1.
    pub amplitude: f64,
}

/// The propagating modes of one waveguide at one frequency.
#[derive(Debug, Clone, PartialEq)]
pub struct PekerisModes {
    depth_m: f64,
    absorption_db_per_m: f64,
    modes: Vec<Mode>,
}

impl PekerisModes {
    /// Solves for every propagating mode. Fails (on `frequency_hz`) below the cutoff of the
    /// first mode, where the field is carried by leaky modes this solver does not model.
    pub fn new(waveguide: &Waveguide) -> Result<Self, ConfigError> {
        let omega = waveguide.angular_frequency();
        let h = waveguide.depth_m;
        let k_water = omega / waveguide.water_speed_m_s;
        let k_bottom = omega / waveguide.bottom.sound_speed_m_s;
        let rho = waveguide.bottom.density_g_cm3 / WATER_DENSITY_G_CM3;
        let delta = loss_tangent(waveguide.bottom.attenuation_db_per_wavelength);
        // k_z ranges over (0, k_z_max): beyond it gamma would be imaginary (leaky modes).
        let kz_max = ((k_water - k_bottom) * (k_water + k_bottom)).sqrt();
        let gamma_of = |kz: f64| ((kz_max - kz) * (kz_max + kz)).max(0.0).sqrt();
        // The dispersion relation tan(k_z H) = -rho k_z / gamma, written without poles.
        let dispersion = |kz: f64| gamma_of(kz) * (kz * h).sin() + rho * kz * (kz * h).cos();

        let mut modes = Vec::new();
        // tan(k_z H) must be negative: the m-th root lies in ((m - 1/2) pi, m pi) / H, where
        // tan rises from -inf to 0 while -rho k_z / gamma falls, so there is exactly one root
        // per interval, the last one cut at k_z_max where -rho k_z / gamma -> -inf. The
        // dispersion function changes sign across each interval, so bisection finds every
        // root and no interval can hide two.
        let mut m = 1usize;
        loop {
            let low = (m as f64 - 0.5) * std::f64::consts::PI / h;
            if low >= kz_max {
                break;
            }
            let high = (m as f64 * std::f64::consts::PI / h).min(kz_max);
            let kz = bisect(&dispersion, low, high);
            let gamma = gamma_of(kz);
            let (sin_h, _) = (kz * h).sin_cos();
            let kr = ((k_water - kz) * (k_water + kz)).sqrt();
            // int_0^H sin^2(k_z z) dz / rho_w + sin^2(k_z H) / (2 gamma rho_b).
            let water_norm = (0.5 * h - (2.0 * kz * h).sin() / (4.0 * kz)) / WATER_DENSITY_G_CM3;
            let bottom_norm = sin_h * sin_h / (2.0 * gamma * waveguide.bottom.density_g_cm3);
            let amplitude_sq = 1.0 / (water_norm + bottom_norm);
            // delta(k_r^2) = int delta(k^2) psi^2 / rho dz with delta(k^2) = 2 i delta k_b^2
            // in the bottom.
            let attenuation = delta * k_bottom * k_bottom * amplitude_sq * bottom_norm / kr;
            modes.push(Mode {
                vertical_wavenumber: kz,
                horizontal_wavenumber: kr,
                attenuation_np_per_m: attenuation,
                bottom_decay_per_m: gamma,
                amplitude: amplitude_sq.sqrt(),
            });
            m += 1;
        }
        if modes.is_empty() {
            let cutoff = 1.0
                / (4.0
                    * h
                    * (waveguide.water_speed_m_s.powi(-2)
                        - waveguide.bottom.sound_speed_m_s.powi(-2))
                    .sqrt());
            return Err(ConfigError::new(
                "frequency_hz",
                format!(
                    "{} Hz is below the first mode's cutoff ({cutoff:.3} Hz): no propagating mode",
                    waveguide.frequency_hz
                ),
            ));
        }
        Ok(Self {
            depth_m: h,
            absorption_db_per_m: waveguide.absorption_db_per_m,
            modes,
        })
    }

    pub fn modes(&self) -> &[Mode] {
        &self.modes
    }

    pub fn mode_count(&self) -> usize {
        self.modes.len()
    }

    /// psi_m(z): A sin(k_z z) in the water, continued as A sin(k_z H) exp(-gamma (z - H))
    /// into the bottom.
    pub fn mode_function(&self, mode: &Mode, depth_m: f64) -> f64 {
        if depth_m <= self.depth_m {
            mode.amplitude * (mode.vertical_wavenumber * depth_m).sin()
        } else {
            mode.amplitude
                * (mode.vertical_wavenumber * self.depth_m).sin()
                * (-mode.bottom_decay_per_m * (depth_m - self.depth_m)).exp()
        }
    }

    /// The mode sum between a source and a receiver depth, ready to evaluate at any range.
    pub fn between(&self, source_depth_m: f64, receiver_depth_m: f64) -> ModeSum {
        let terms = self
            .modes
            .iter()
            .map(|mode| ModeTerm {
                excitation: self.mode_function(mode, source_depth_m)
                    * self.mode_function(mode, receiver_depth_m)
                    / mode.horizontal_wavenumber.sqrt(),
                wavenumber: mode.horizontal_wavenumber,
                attenuation: mode.attenuation_np_per_m,
            })
            .collect();
        ModeSum {
            terms,
            absorption_db_per_m: self.absorption_db_per_m,
        }
    }

    /// |p / p0|^2 of the coherent mode sum.
    pub fn coherent_intensity(
        &self,
        range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> f64 {
        self.between(source_depth_m, receiver_depth_m)
            .coherent_intensity(range_m)
    }

    /// The incoherent mode sum (mode powers added, phases dropped).
    pub fn incoherent_intensity(
        &self,
        range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> f64 {
        self.between(source_depth_m, receiver_depth_m)
            .incoherent_intensity(range_m)
    }

    pub fn coherent_tl_db(&self, range_m: f64, source_depth_m: f64, receiver_depth_m: f64) -> f64 {
        -10.0
            * self
                .coherent_intensity(range_m, source_depth_m, receiver_depth_m)
                .log10()
    }

    pub fn incoherent_tl_db(
        &self,
        range_m: f64,
        source_depth_m: f64,
        receiver_depth_m: f64,
    ) -> f64 {
        -10.0
            * self
                .incoherent_intensity(range_m, source_depth_m, receiver_depth_m)
                .log10()
    }
}

/// Bisection to the last representable bit; `f` changes sign over [low, high].
fn bisect(f: &impl Fn(f64) -> f64, mut low: f64, mut high: f64) -> f64 {
    let low_positive = f(low) > 0.0;
    loop {
        let mid = 0.5 * (low + high);
        if mid <= low || mid >= high {
            return mid;
        }
        if (f(mid) > 0.0) == low_positive {
            low = mid;
        } else {
            high = mid;
        }
    }
}

/// 2 pi / rho_s^2: |p / p0|^2 = (2 pi / (rho_s^2 r)) |sum|^2.
const CYLINDRICAL: f64 = std::f64::consts::TAU / (WATER_DENSITY_G_CM3 * WATER_DENSITY_G_CM3);

#[derive(Debug, Clone, Copy, PartialEq)]
struct ModeTerm {
    /// psi(z_s) psi(z_r) / sqrt(k_r).
    excitation: f64,
    wavenumber: f64,
    attenuation: f64,
}

/// The mode sum for one source and receiver depth.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeSum {
    terms: Vec<ModeTerm>,
    absorption_db_per_m: f64,
}

impl ModeSum {
    /// A mode sum from (psi(z_s) psi(z_r) / sqrt(k_r), Re k_r, Im k_r) per mode and the
    /// volume absorption, dB/m.
    pub(crate) fn from_terms(
        terms: impl Iterator<Item = (f64, f64, f64)>,
        absorption_db_per_m: f64,
    ) -> Self {
        Self {
            terms: terms
                .map(|(excitation, wavenumber, attenuation)| ModeTerm {
                    excitation,
                    wavenumber,
                    attenuation,
                })
                .collect(),
            absorption_db_per_m,
        }
    }

    /// p(r) / p0 = (4 pi i e^(-i pi / 4) / (rho_s sqrt(8 pi r))) sum psi_s psi_r e^(i k_r r) /
    /// sqrt(k_r), with p0 = 1 / (4 pi) the free field at 1 m; the constant phase is dropped.
    pub fn pressure(&self, range_m: f64) -> Complex<f64> {
        let sum: Complex<f64> = self
            .terms
            .iter()
            .map(|t| {
                let (sin, cos) = (t.wavenumber * range_m).sin_cos();
                Complex::new(cos, sin) * (t.excitation * (-t.attenuation * range_m).exp())
            })
            .sum();
        sum * self.scale(range_m).sqrt()
    }

    /// 2 pi / (rho_s^2 r), times volume absorption: |p / p0|^2 per |sum|^2.
    fn scale(&self, range_m: f64) -> f64 {
        CYLINDRICAL / range_m * self.absorption(range_m)
    }

    fn absorption(&self, range_m: f64) -> f64 {
        10f64.powf(-0.1 * self.absorption_db_per_m * range_m)
    }

    pub fn coherent_intensity(&self, range_m: f64) -> f64 {
        self.pressure(range_m).norm_sqr()
    }

    pub fn incoherent_intensity(&self, range_m: f64) -> f64 {
        self.incoherent_sum(range_m) * self.scale(range_m)
    }

    /// r^2 times [`Self::incoherent_intensity`], finite at r = 0: what the tables store.
    pub fn scaled_incoherent_intensity(&self, range_m: f64) -> f64 {
        self.incoherent_sum(range_m) * CYLINDRICAL * range_m * self.absorption(range_m)
    }

    fn incoherent_sum(&self, range_m: f64) -> f64 {
        self.terms
            .iter()
            .map(|t| t.excitation * t.excitation * (-2.0 * t.attenuation * range_m).exp())
            .sum()
    }

    /// The coherent intensity averaged over [from, to]: Gauss-Legendre panels of half the
    /// shortest modal interference length, so every beat is resolved.
    pub fn range_averaged_intensity(&self, from_m: f64, to_m: f64) -> f64 {
        let (min_k, max_k) = self
            .terms
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                (lo.min(t.wavenumber), hi.max(t.wavenumber))
            });
        beat_resolved_mean(from_m, to_m, max_k - min_k, |r| self.coherent_intensity(r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::environment::{BottomConfig, EnvironmentConfig};

    fn guide(f: f64, h: f64, c2: f64, rho: f64, att: f64) -> Waveguide {
        let env = EnvironmentConfig::isovelocity(
            h,
            1500.0,
            BottomConfig {
                sound_speed_m_s: c2,
                density_g_cm3: rho,
                attenuation_db_per_wavelength: att,
            },
            false,
        );
        Waveguide::new(&env, f).unwrap()
    }

    #[test]
    fn eigenvalues_satisfy_the_dispersion_relation_and_are_ordered() {
        let g = guide(300.0, 100.0, 1650.0, 1.9, 0.8);
        let modes = PekerisModes::new(&g).unwrap();
        let k2 = g.angular_frequency() / 1650.0;
        let k1 = g.angular_frequency() / 1500.0;
        for pair in modes.modes().windows(2) {
            assert!(pair[0].horizontal_wavenumber > pair[1].horizontal_wavenumber);
        }
        for mode in modes.modes() {
            let kz = mode.vertical_wavenumber;
            assert!(mode.horizontal_wavenumber > k2 && mode.horizontal_wavenumber < k1);
            let residual = (kz * 100.0).tan() + 1.9 * kz / mode.bottom_decay_per_m;
            assert!(residual.abs() < 1e-8 * (1.0 + 1.9 * kz / mode.bottom_decay_per_m));
            assert!(mode.attenuation_np_per_m > 0.0);
        }
    }

    #[test]
    fn mode_functions_are_normalised() {
        let g = guide(300.0, 100.0, 1650.0, 1.9, 0.8);
        let modes = PekerisModes::new(&g).unwrap();
        for mode in modes.modes() {
            // int psi^2 / rho over water and 40 decay lengths of bottom, by midpoints.
            let n = 20_000;
            let water: f64 = (0..n)
                .map(|i| {
                    modes
                        .mode_function(mode, (i as f64 + 0.5) * 100.0 / n as f64)
                        .powi(2)
                })
                .sum::<f64>()
                * 100.0
                / n as f64;
            let depth = 40.0 / mode.bottom_decay_per_m;
            let bottom: f64 = (0..n)
                .map(|i| {
                    modes
                        .mode_function(mode, 100.0 + (i as f64 + 0.5) * depth / n as f64)
                        .powi(2)
                })
                .sum::<f64>()
                * depth
                / n as f64
                / 1.9;
            assert!((water + bottom - 1.0).abs() < 1e-3, "{}", water + bottom);
        }
    }

    #[test]
    fn mode_counts_follow_the_cutoffs() {
        // k_z,max H / pi + 1/2 rounded down.
        assert_eq!(
            PekerisModes::new(&guide(10.0, 5000.0, 2000.0, 2.0, 0.0))
                .unwrap()
                .mode_count(),
            44
        );
        assert_eq!(
            PekerisModes::new(&guide(300.0, 100.0, 1650.0, 1.9, 0.8))
                .unwrap()
                .mode_count(),
            17
        );
        assert_eq!(
            PekerisModes::new(&guide(3000.0, 100.0, 1650.0, 1.9, 0.8))
                .unwrap()
                .mode_count(),
            167
        );
        // Cutoff of the first mode for 100 m of water over 1650 m/s: about 9 Hz.
        let err = PekerisModes::new(&guide(8.0, 100.0, 1650.0, 1.9, 0.8)).unwrap_err();
        assert_eq!(err.field, "frequency_hz");
        assert_eq!(
            PekerisModes::new(&guide(10.0, 100.0, 1650.0, 1.9, 0.8))
                .unwrap()
                .mode_count(),
            1
        );
    }

    #[test]
    fn incoherent_sum_is_the_range_average_of_the_coherent_one() {
        // Over many beat lengths the cross terms average out.
        let g = guide(300.0, 100.0, 1650.0, 1.9, 0.0);
        let sum = PekerisModes::new(&g).unwrap().between(30.0, 50.0);
        let (from, to) = (10_000.0, 30_000.0);
        let averaged = sum.range_averaged_intensity(from, to);
        let n = 4000;
        let incoherent = (0..n)
            .map(|i| sum.incoherent_intensity(from + (i as f64 + 0.5) * (to - from) / n as f64))
            .sum::<f64>()
            / n as f64;
        assert!((10.0 * (averaged / incoherent).log10()).abs() < 0.3);
    }
}
