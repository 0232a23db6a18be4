//! Plane geometry shared by the models: positions, angle wrapping, and the rectangular
//! surveillance area.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{finite, ConfigError};

/// A position or displacement in the horizontal plane, metres.
pub type Vec2 = nalgebra::Vector2<f64>;

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(angle: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let wrapped = (angle + PI).rem_euclid(TAU) - PI;
    if wrapped <= -PI {
        wrapped + TAU
    } else {
        wrapped
    }
}

/// Wraps a difference of two angles that are each in [-pi, pi] to (-pi, pi]; a single
/// conditional instead of a division, for the filter's inner loop.
#[inline(always)]
pub(crate) fn wrap_difference(d: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if d > PI {
        d - TAU
    } else if d <= -PI {
        d + TAU
    } else {
        d
    }
}

/// atan2(y, x) to within 1e-8 rad, by an odd polynomial fitted to atan on [0, 1] (degree 17,
/// least squares at Chebyshev nodes) and octant reduction. The filter's inner loop needs a
/// bearing per particle, and libm's atan2 dominated its profile; the error is 1e-6 of the
/// smallest bearing noise anyone configures. Pure arithmetic, so it gives the same bits on
/// every platform; the octant is chosen by selects, not branches, so that a loop over
/// particles vectorises with the same bits per lane.
#[inline(always)]
pub fn fast_atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    const C: [f64; 9] = [
        0.999_999_905_545_710_2,
        -0.333_326_578_525_957_15,
        0.199_865_374_891_382_15,
        -0.141_643_333_750_839_23,
        0.105_073_197_869_089_81,
        -0.072_479_506_620_822_7,
        0.039_899_560_038_549_84,
        -0.014_458_697_067_175_99,
        0.002_468_246_624_644_273,
    ];
    let (ax, ay) = (x.abs(), y.abs());
    let steep = ay > ax;
    let (num, den) = if steep { (ax, ay) } else { (ay, ax) };
    // At the origin a = 0 / 0: the lane is computed anyway and its result replaced by 0.
    let a = num / den;
    let s = a * a;
    let mut p = C[8];
    for &c in C[..8].iter().rev() {
        p = p * s + c;
    }
    let r = a * p;
    let r = if steep { FRAC_PI_2 - r } else { r };
    let r = if x < 0.0 { PI - r } else { r };
    let r = if y < 0.0 { -r } else { r };
    if den == 0.0 {
        0.0
    } else {
        r
    }
}

/// The longest side a surveillance area may have: 1000 km, far beyond any sonar's reach
/// and any modem's, and small enough that every table over its diagonal fits in memory.
pub const MAX_AREA_SIDE_M: f64 = 1.0e6;

/// An axis-aligned rectangle: where the target is searched for and uniform births land.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Area {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
}

impl Area {
    pub fn new(
        x_min_m: f64,
        x_max_m: f64,
        y_min_m: f64,
        y_max_m: f64,
    ) -> Result<Self, ConfigError> {
        let area = Self {
            x_min_m,
            x_max_m,
            y_min_m,
            y_max_m,
        };
        area.validate()?;
        Ok(area)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        finite("x_min_m", self.x_min_m)?;
        finite("x_max_m", self.x_max_m)?;
        finite("y_min_m", self.y_min_m)?;
        finite("y_max_m", self.y_max_m)?;
        if self.x_max_m <= self.x_min_m {
            return Err(ConfigError::new(
                "x_max_m",
                format!("must exceed x_min_m ({} <= {})", self.x_max_m, self.x_min_m),
            ));
        }
        if self.y_max_m <= self.y_min_m {
            return Err(ConfigError::new(
                "y_max_m",
                format!("must exceed y_min_m ({} <= {})", self.y_max_m, self.y_min_m),
            ));
        }
        for (field, side) in [("x_max_m", self.width_m()), ("y_max_m", self.height_m())] {
            if side.is_nan() || side > MAX_AREA_SIDE_M {
                return Err(ConfigError::new(
                    field,
                    format!(
                        "the area's side is {side} m, at most {MAX_AREA_SIDE_M} m (the acoustic tables and the link cover the area's diagonal)"
                    ),
                ));
            }
        }
        Ok(())
    }

    #[inline]
    pub fn contains(&self, p: Vec2) -> bool {
        (self.x_min_m..=self.x_max_m).contains(&p.x) && (self.y_min_m..=self.y_max_m).contains(&p.y)
    }

    pub fn width_m(&self) -> f64 {
        self.x_max_m - self.x_min_m
    }

    pub fn height_m(&self) -> f64 {
        self.y_max_m - self.y_min_m
    }

    /// A point drawn uniformly over the rectangle.
    pub fn sample_uniform<R: Rng + ?Sized>(&self, rng: &mut R) -> Vec2 {
        Vec2::new(
            self.x_min_m + self.width_m() * rng.random::<f64>(),
            self.y_min_m + self.height_m() * rng.random::<f64>(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    #[test]
    fn wrap_angle_lands_in_half_open_interval() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn wrap_angle_preserves_direction(a in -100.0f64..100.0) {
            let w = wrap_angle(a);
            prop_assert!(w > -PI && w <= PI);
            prop_assert!((w.cos() - a.cos()).abs() < 1e-9 && (w.sin() - a.sin()).abs() < 1e-9);
        }

        #[test]
        fn fast_atan2_matches_libm(y in -1e4f64..1e4, x in -1e4f64..1e4) {
            prop_assert!((fast_atan2(y, x) - y.atan2(x)).abs() < 1e-8);
        }

        #[test]
        fn wrap_difference_matches_wrap_angle(a in -PI..PI, b in -PI..PI) {
            prop_assert!((wrap_difference(a - b) - wrap_angle(a - b)).abs() < 1e-12);
        }
    }

    #[test]
    fn fast_atan2_on_the_axes_and_diagonals() {
        for (y, x) in [
            (0.0, 1.0),
            (1.0, 0.0),
            (0.0, -1.0),
            (-1.0, 0.0),
            (1.0, 1.0),
            (-1.0, -1.0),
            (2.0, -2.0),
        ] {
            assert!(
                (fast_atan2(y, x) - f64::atan2(y, x)).abs() < 1e-8,
                "({y}, {x})"
            );
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn degenerate_area_names_the_field() {
        let err = Area::new(0.0, 0.0, 0.0, 1.0).unwrap_err();
        assert_eq!(err.field, "x_max_m");
    }
}
