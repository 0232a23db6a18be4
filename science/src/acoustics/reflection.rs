//! Plane-wave reflection from the bottom: the exact Rayleigh coefficient of a lossy fluid
//! half-space under an isovelocity water column, its critical angle, and the small-angle
//! loss rate alpha in -ln|R|^2 ~ alpha theta that Harrison's closed forms are built on.

use nalgebra::Complex;

use super::environment::{BottomConfig, WATER_DENSITY_G_CM3};

/// The loss tangent delta of a medium with `db_per_wavelength` attenuation: its wavenumber
/// is k (1 + i delta). An amplitude falling by A dB over one wavelength has
/// Im k / k = A / (20 log10(e) 2 pi).
pub fn loss_tangent(db_per_wavelength: f64) -> f64 {
    db_per_wavelength / (40.0 * std::f64::consts::PI * std::f64::consts::LOG10_E)
}

/// Reflection at the water-bottom interface, for grazing angles in the water.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BottomReflection {
    /// rho_bottom / rho_water.
    density_ratio: f64,
    /// (k_bottom / k_water)^2, complex when the bottom attenuates.
    index_squared: Complex<f64>,
    critical_angle_rad: f64,
}

impl BottomReflection {
    /// The bottom under water of sound speed `water_speed_m_s`. The bottom must be faster
    /// than the water (the environment's validation guarantees it).
    pub fn new(water_speed_m_s: f64, bottom: &BottomConfig) -> Self {
        let delta = loss_tangent(bottom.attenuation_db_per_wavelength);
        let index = Complex::new(1.0, delta) * (water_speed_m_s / bottom.sound_speed_m_s);
        Self {
            density_ratio: bottom.density_g_cm3 / WATER_DENSITY_G_CM3,
            index_squared: index * index,
            critical_angle_rad: (water_speed_m_s / bottom.sound_speed_m_s).acos(),
        }
    }

    /// The grazing angle below which a lossless bottom reflects totally, radians.
    pub fn critical_angle_rad(&self) -> f64 {
        self.critical_angle_rad
    }

    /// The vertical wavenumber in the bottom over the water wavenumber, on the branch that
    /// decays into the bottom (Im >= 0).
    fn bottom_vertical(&self, cos_grazing: f64) -> Complex<f64> {
        let s = (self.index_squared - cos_grazing * cos_grazing).sqrt();
        if s.im < 0.0 {
            -s
        } else {
            s
        }
    }

    /// R(theta) = (rho2 k1z - rho1 k2z) / (rho2 k1z + rho1 k2z) at grazing angle `theta`.
    pub fn coefficient(&self, theta: f64) -> Complex<f64> {
        let (sin, cos) = theta.sin_cos();
        let water = Complex::new(self.density_ratio * sin, 0.0);
        let bottom = self.bottom_vertical(cos);
        (water - bottom) / (water + bottom)
    }

    /// |R(theta)|.
    pub fn magnitude(&self, theta: f64) -> f64 {
        self.coefficient(theta).norm()
    }

    /// The limit of -ln|R|^2 / theta as theta -> 0, nepers per radian: from
    /// R = -(1 - x) / (1 + x) with x = rho theta / s0, -ln|R|^2 -> 4 Re(x).
    pub fn small_angle_loss_rate(&self) -> f64 {
        4.0 * self.density_ratio * self.bottom_vertical(1.0).inv().re
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sand() -> BottomReflection {
        BottomReflection::new(
            1500.0,
            &BottomConfig {
                sound_speed_m_s: 1650.0,
                density_g_cm3: 1.9,
                attenuation_db_per_wavelength: 0.8,
            },
        )
    }

    #[test]
    fn critical_angle_of_sand_is_24_62_degrees() {
        assert!((sand().critical_angle_rad().to_degrees() - 24.62).abs() < 0.005);
    }

    #[test]
    fn normal_incidence_is_the_impedance_contrast() {
        let lossless = BottomReflection::new(
            1500.0,
            &BottomConfig {
                sound_speed_m_s: 1650.0,
                density_g_cm3: 1.9,
                attenuation_db_per_wavelength: 0.0,
            },
        );
        let z = 1.9 * 1650.0 / 1500.0;
        let r = lossless.coefficient(std::f64::consts::FRAC_PI_2);
        assert!((r.re - (z - 1.0) / (z + 1.0)).abs() < 1e-12 && r.im.abs() < 1e-12);
        // Total reflection below the critical angle when nothing is lost.
        for theta in [0.01, 0.2, 0.4] {
            assert!((lossless.magnitude(theta) - 1.0).abs() < 1e-12);
        }
        assert!(lossless.magnitude(0.5) < 1.0);
        assert_eq!(lossless.small_angle_loss_rate(), 0.0);
    }

    #[test]
    fn loss_per_radian_matches_the_reference() {
        // shared/reference/README.md: -ln|R|^2/theta = 1.2547, 1.2502, 1.2197 Np/rad.
        let bottom = sand();
        for (theta, expected) in [(0.01, 1.2547), (0.02, 1.2502), (0.05, 1.2197)] {
            let rate = -bottom.magnitude(theta).powi(2).ln() / theta;
            assert!((rate - expected).abs() < 5e-5, "theta {theta}: {rate}");
        }
        let limit = -bottom.magnitude(1e-6).powi(2).ln() / 1e-6;
        assert!((bottom.small_angle_loss_rate() - limit).abs() < 1e-5);
    }

    #[test]
    fn a_passive_bottom_never_amplifies() {
        let bottom = sand();
        for i in 0..=1000 {
            let theta = i as f64 * std::f64::consts::FRAC_PI_2 / 1000.0;
            assert!(bottom.magnitude(theta) <= 1.0 + 1e-15);
        }
    }
}
