//! The water column of a sound-speed profile at one water depth, as the refracting models
//! (profile normal modes, the ray-invariant flux) see it: nodes from the surface to the
//! bottom between which the squared slowness 1/c^2 is linear in depth (KRAKEN's `N`
//! option), constant above the profile's first point and below its last. One profile
//! serves every depth of a sloping bottom: the column is cut (or extended) at the local
//! depth.

use super::environment::SoundSpeedPoint;

/// One node of the column: depth, m, and squared slowness 1/c^2, s^2/m^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColumnNode {
    pub depth_m: f64,
    pub slowness_sq: f64,
}

/// The water column from the surface to the bottom at `depth_m`.
#[derive(Debug, Clone, PartialEq)]
pub struct WaterColumn {
    nodes: Vec<ColumnNode>,
}

impl WaterColumn {
    /// The column of `profile` (validated: depths increasing, speeds positive, at least one
    /// point) over water `depth_m` deep. Nodes lie at 0, at every profile point strictly
    /// between the surface and the bottom, and at the bottom.
    pub fn new(profile: &[SoundSpeedPoint], depth_m: f64) -> Self {
        let at = |z: f64| ColumnNode {
            depth_m: z,
            slowness_sq: slowness_sq_of(profile, z),
        };
        let mut nodes = vec![at(0.0)];
        nodes.extend(
            profile
                .iter()
                .filter(|p| p.depth_m > 0.0 && p.depth_m < depth_m)
                .map(|p| at(p.depth_m)),
        );
        nodes.push(at(depth_m));
        Self { nodes }
    }

    pub fn nodes(&self) -> &[ColumnNode] {
        &self.nodes
    }

    /// The water depth, m.
    pub fn depth_m(&self) -> f64 {
        self.nodes[self.nodes.len() - 1].depth_m
    }

    /// 1/c^2 at `depth_m`, linear between nodes, constant beyond the ends.
    pub fn slowness_sq(&self, depth_m: f64) -> f64 {
        interpolate(
            self.nodes.iter().map(|n| (n.depth_m, n.slowness_sq)),
            depth_m,
        )
    }

    /// c at `depth_m`, m/s.
    pub fn sound_speed(&self, depth_m: f64) -> f64 {
        self.slowness_sq(depth_m).sqrt().recip()
    }

    /// The slowest speed of the column, m/s (at a node: 1/c^2 is linear between them).
    pub fn min_speed(&self) -> f64 {
        let max_s2 = self
            .nodes
            .iter()
            .fold(0.0f64, |acc, n| acc.max(n.slowness_sq));
        max_s2.sqrt().recip()
    }

    /// The speed at the bottom, m/s.
    pub fn bottom_speed(&self) -> f64 {
        self.sound_speed(self.depth_m())
    }

    /// Whether the speed is one and the same everywhere (the Pekeris case).
    pub fn is_isovelocity(&self) -> bool {
        let first = self.nodes[0].slowness_sq;
        self.nodes.iter().all(|n| n.slowness_sq == first)
    }
}

/// 1/c^2 of a profile at `depth_m`: linear in 1/c^2 between points, constant beyond.
fn slowness_sq_of(profile: &[SoundSpeedPoint], depth_m: f64) -> f64 {
    interpolate(
        profile
            .iter()
            .map(|p| (p.depth_m, 1.0 / (p.speed_m_s * p.speed_m_s))),
        depth_m,
    )
}

/// Piecewise-linear interpolation of (x, y) points (x increasing) at `x`, constant beyond.
fn interpolate(points: impl Iterator<Item = (f64, f64)> + Clone, x: f64) -> f64 {
    let mut previous: Option<(f64, f64)> = None;
    for (xi, yi) in points {
        if x <= xi {
            return match previous {
                Some((x0, y0)) if xi > x0 => y0 + (yi - y0) * (x - x0) / (xi - x0),
                _ => yi,
            };
        }
        previous = Some((xi, yi));
    }
    previous.map_or(f64::NAN, |(_, y)| y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::fixtures::summer;

    #[test]
    fn columns_are_cut_and_extended_at_the_local_depth() {
        let full = WaterColumn::new(&summer(), 120.0);
        assert_eq!(full.nodes().len(), 6);
        assert_eq!(full.depth_m(), 120.0);
        assert!((full.sound_speed(30.0) - 1515.0).abs() < 1e-9);
        // Halfway between 20 and 30 m, 1/c^2 is the mean of the ends' (not c).
        let s2 = 0.5 * (1528f64.powi(-2) + 1515f64.powi(-2));
        assert!((full.slowness_sq(25.0) - s2).abs() < 1e-20);
        let cut = WaterColumn::new(&summer(), 57.0);
        assert_eq!(cut.nodes().len(), 6);
        assert_eq!(cut.depth_m(), 57.0);
        let expected = 1508.5f64.powi(-2) + (1507f64.powi(-2) - 1508.5f64.powi(-2)) * 12.0 / 75.0;
        assert!((cut.slowness_sq(57.0) - expected).abs() < 1e-20);
        let deep = WaterColumn::new(&summer(), 200.0);
        assert_eq!(deep.bottom_speed(), 1507.0);
        assert!((deep.min_speed() - 1507.0).abs() < 1e-9);
        assert!(!deep.is_isovelocity());
        let iso = WaterColumn::new(&summer()[..1], 100.0);
        assert!(iso.is_isovelocity() && iso.nodes().len() == 2);
    }
}
