//! Where an AUV may go: inside the surveillance area, in water deep enough to tow its
//! array. Depth is uniform or given on a regular grid (bathymetry), interpolated bilinearly.

use serde::{Deserialize, Serialize};

use crate::config::{finite, non_negative, positive, ConfigError};
use crate::geometry::{Area, Vec2};

/// Water depth on a regular grid; outside the grid, the nearest edge value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bathymetry {
    /// Position of the first grid node (column 0, row 0), metres.
    pub x0_m: f64,
    pub y0_m: f64,
    /// Node spacing, metres.
    pub dx_m: f64,
    pub dy_m: f64,
    /// Nodes along x.
    pub columns: usize,
    /// Depths in metres, row by row (y outermost), `columns` per row.
    pub depths_m: Vec<f64>,
}

impl Bathymetry {
    pub fn validate(&self) -> Result<(), ConfigError> {
        finite("x0_m", self.x0_m)?;
        finite("y0_m", self.y0_m)?;
        positive("dx_m", self.dx_m)?;
        positive("dy_m", self.dy_m)?;
        if self.columns < 2 {
            return Err(ConfigError::new(
                "columns",
                "a grid needs at least 2 columns",
            ));
        }
        if self.depths_m.len() < 2 * self.columns || self.depths_m.len() % self.columns != 0 {
            return Err(ConfigError::new(
                "depths_m",
                format!(
                    "must hold whole rows of {} values and at least 2 rows, got {} values",
                    self.columns,
                    self.depths_m.len()
                ),
            ));
        }
        for (i, &d) in self.depths_m.iter().enumerate() {
            non_negative(&format!("depths_m[{i}]"), d)?;
        }
        Ok(())
    }

    fn rows(&self) -> usize {
        self.depths_m.len() / self.columns
    }

    /// Bilinear depth at `p`.
    pub fn depth_at(&self, p: Vec2) -> f64 {
        let fx = ((p.x - self.x0_m) / self.dx_m).clamp(0.0, (self.columns - 1) as f64);
        let fy = ((p.y - self.y0_m) / self.dy_m).clamp(0.0, (self.rows() - 1) as f64);
        let (i, j) = (
            (fx as usize).min(self.columns - 2),
            (fy as usize).min(self.rows() - 2),
        );
        let (tx, ty) = (fx - i as f64, fy - j as f64);
        let at = |i: usize, j: usize| self.depths_m[j * self.columns + i];
        let lower = at(i, j) * (1.0 - tx) + at(i + 1, j) * tx;
        let upper = at(i, j + 1) * (1.0 - tx) + at(i + 1, j + 1) * tx;
        lower * (1.0 - ty) + upper * ty
    }
}

/// The admissible region for AUV positions.
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    area: Area,
    depth: Depth,
    min_water_depth_m: f64,
}

#[derive(Debug, Clone, PartialEq)]
enum Depth {
    Uniform(f64),
    Grid(Bathymetry),
}

impl Terrain {
    /// `bathymetry` overrides `uniform_depth_m` where given.
    pub fn new(
        area: Area,
        uniform_depth_m: f64,
        bathymetry: Option<Bathymetry>,
        min_water_depth_m: f64,
    ) -> Self {
        let depth = match bathymetry {
            Some(grid) => Depth::Grid(grid),
            None => Depth::Uniform(uniform_depth_m),
        };
        Self {
            area,
            depth,
            min_water_depth_m,
        }
    }

    pub fn area(&self) -> &Area {
        &self.area
    }

    pub fn depth_at(&self, p: Vec2) -> f64 {
        match &self.depth {
            Depth::Uniform(d) => *d,
            Depth::Grid(grid) => grid.depth_at(p),
        }
    }

    /// How far `p` is outside the area, metres; 0 inside.
    pub fn distance_outside(&self, p: Vec2) -> f64 {
        let a = &self.area;
        let dx = (a.x_min_m - p.x).max(p.x - a.x_max_m).max(0.0);
        let dy = (a.y_min_m - p.y).max(p.y - a.y_max_m).max(0.0);
        dx.hypot(dy)
    }

    /// Inside the area and in water at least the minimum towing depth.
    pub fn admissible(&self, p: Vec2) -> bool {
        self.area.contains(p) && self.depth_at(p) >= self.min_water_depth_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Bathymetry {
        Bathymetry {
            x0_m: 0.0,
            y0_m: 0.0,
            dx_m: 1000.0,
            dy_m: 1000.0,
            columns: 3,
            // Shoaling to the west: 20 m at x = 0, 100 m at x = 2 km.
            depths_m: vec![20.0, 60.0, 100.0, 20.0, 60.0, 100.0],
        }
    }

    #[test]
    fn bilinear_depth_and_edge_clamping() {
        let g = grid();
        g.validate().unwrap();
        assert!((g.depth_at(Vec2::new(500.0, 500.0)) - 40.0).abs() < 1e-12);
        assert!((g.depth_at(Vec2::new(2000.0, 1000.0)) - 100.0).abs() < 1e-12);
        assert!((g.depth_at(Vec2::new(-500.0, 3000.0)) - 20.0).abs() < 1e-12);
    }

    #[test]
    fn shallow_water_and_outside_are_not_admissible() {
        let area = Area::new(0.0, 2000.0, 0.0, 1000.0).unwrap();
        let terrain = Terrain::new(area, 100.0, Some(grid()), 50.0);
        assert!(terrain.admissible(Vec2::new(1500.0, 500.0)));
        assert!(!terrain.admissible(Vec2::new(200.0, 500.0)));
        assert!(!terrain.admissible(Vec2::new(1500.0, 1500.0)));
    }

    #[test]
    fn distance_outside_is_zero_inside_and_euclidean_outside() {
        let terrain = Terrain::new(Area::new(0.0, 10.0, 0.0, 10.0).unwrap(), 100.0, None, 30.0);
        assert_eq!(terrain.distance_outside(Vec2::new(5.0, 5.0)), 0.0);
        assert_eq!(terrain.distance_outside(Vec2::new(-3.0, 5.0)), 3.0);
        assert_eq!(terrain.distance_outside(Vec2::new(13.0, 14.0)), 5.0);
    }

    #[test]
    fn ragged_grid_names_the_field() {
        let mut g = grid();
        g.depths_m.pop();
        assert_eq!(g.validate().unwrap_err().field, "depths_m");
    }
}
