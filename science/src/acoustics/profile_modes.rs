//! Normal modes of a water column with any sound-speed profile over the fluid half-space
//! bottom: every trapped mode (phase speed between the slowest water and the bottom), its
//! horizontal wavenumber with the bottom's attenuation as imaginary part, and its shape.
//!
//! The imaginary part starts as the first-order perturbation (int 2 i delta k_b^2 psi^2 /
//! rho over the bottom) and is refined to the complex root of the same difference
//! equations with the lossy bottom's complex gamma (secant steps from the real root plus
//! the perturbation). Near cutoff Im k_b^2 outgrows gamma^2 and the perturbation is no
//! longer small: on the summer shelf of `shared/reference/ssp` it puts the last mode's
//! Im k_r at 6.6e-4 Np/m and its Re k_r 5e-5 relative above KRAKEN's, where the complex
//! root gives 3.75e-4 (KRAKEN 3.70e-4) and 1e-6. A complex root farther from its start
//! than half the gap to the neighbouring modes would be another mode's: the perturbation
//! is kept there.
//!
//! # Method: finite differences with Richardson extrapolation, as KRAKEN
//! The depth equation rho (psi' / rho)' + (omega^2 / c(z)^2 - k_r^2) psi = 0, with psi = 0
//! at the surface and psi' = -(rho_w / rho_b) gamma psi at the bottom (the half-space's
//! decaying solution, gamma = sqrt(k_r^2 - k_b^2)), is discretised by the three-point
//! difference on a mesh with nodes at every profile point (each layer its own step, lumped
//! masses at the nodes, the bottom condition on a half cell). That gives, for each trial
//! lambda = k_r^2, a symmetric tridiagonal matrix whose inertia counts the modes above
//! lambda (Sturm); the boundary term decreases with lambda, so the count is still monotone
//! and bisection on it brackets every mode exactly once: none is missed, none is found
//! twice, whatever the profile (ducts, several minima). Each bracketed mode is then the
//! one sign change of the shooting residual, found by the Illinois method. The scheme's
//! error in lambda is a series in h^2, so solving on meshes h, h/2, h/4 and extrapolating
//! (Richardson) removes the h^2 and h^4 terms.
//!
//! Why not shooting with an ODE integrator and a root finder: shooting has no Sturm count
//! of its own (zero counting of the shot solution fails where it is evanescent and gets
//! unstable integrating into a decaying region), so completeness would rest on guessing
//! brackets; the difference scheme has exact counting and an error series Richardson can
//! use, and its cost (a few ms at 1 kHz on a 120 m shelf) is spent once per depth.
//!
//! With 1/c^2 linear between the profile's points, omega^2 / c^2 is linear in each layer
//! and is evaluated exactly at the nodes. Mode shapes come from inverse iteration on the
//! finest mesh, normalised to int psi^2 / rho dz = 1 (water and bottom) with psi'(0) > 0
//! (a sign that cannot flip as the depth changes: psi(0) = psi'(0) = 0 would make the mode
//! vanish), and are interpolated linearly between nodes.

use nalgebra::Complex;

use super::column::WaterColumn;
use super::environment::{BottomConfig, WATER_DENSITY_G_CM3};
use super::modes::ModeSum;
use super::reflection::loss_tangent;
use crate::config::ConfigError;

/// Mesh points per vertical wavelength of the steepest trapped mode on the coarsest mesh.
const POINTS_PER_WAVELENGTH: f64 = 10.0;
/// Meshes h, h/2, h/4: two Richardson steps.
const MESHES: usize = 3;
/// Keeps the shooting solution within range: rescaled past this magnitude.
const RESCALE_ABOVE: f64 = 1e150;

/// One trapped mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileMode {
    /// Re k_r, rad/m (extrapolated).
    pub horizontal_wavenumber: f64,
    /// Im k_r from the bottom's attenuation, nepers per metre.
    pub attenuation_np_per_m: f64,
    /// gamma, the decay rate into the bottom, per metre.
    pub bottom_decay_per_m: f64,
    /// |extrapolated k_r - finest mesh's k_r|, rad/m: a bound on the discretisation error.
    pub extrapolation_change: f64,
}

/// The trapped modes of one column at one frequency.
#[derive(Debug, Clone, PartialEq)]
pub struct ProfileModes {
    depth_m: f64,
    absorption_db_per_m: f64,
    modes: Vec<ProfileMode>,
    /// Depths of the finest mesh's nodes, surface to bottom.
    mesh_depths: Vec<f64>,
    /// Per mode, psi at each node of the finest mesh.
    shapes: Vec<Vec<f64>>,
}

/// The discretised problem on one mesh.
struct Mesh {
    depths: Vec<f64>,
    /// omega^2 / c^2 at each node.
    k2: Vec<f64>,
    /// Interval lengths: steps[j] lies between nodes j and j + 1.
    steps: Vec<f64>,
    /// k_b^2 of the bottom and rho_b / rho_w.
    bottom_k2: f64,
    bottom_density: f64,
}

impl Mesh {
    fn new(
        column: &WaterColumn,
        omega: f64,
        bottom_k2: f64,
        bottom_density: f64,
        coarse_step: f64,
        refinement: usize,
    ) -> Self {
        let mut depths = vec![0.0];
        let mut k2 = vec![omega * omega * column.nodes()[0].slowness_sq];
        let mut steps = Vec::new();
        for pair in column.nodes().windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let thickness = b.depth_m - a.depth_m;
            // Each layer's coarse count times the refinement, so that the meshes nest and
            // every step halves exactly from one to the next (what Richardson assumes).
            let n = (thickness / coarse_step).ceil().max(1.0) as usize * refinement;
            let step = thickness / n as f64;
            for i in 1..=n {
                let t = i as f64 / n as f64;
                depths.push(a.depth_m + thickness * t);
                k2.push(omega * omega * (a.slowness_sq + t * (b.slowness_sq - a.slowness_sq)));
                steps.push(step);
            }
        }
        Self {
            depths,
            k2,
            steps,
            bottom_k2,
            bottom_density,
        }
    }

    /// The last node's index (the bottom).
    fn last(&self) -> usize {
        self.depths.len() - 1
    }

    fn gamma(&self, lambda: f64) -> f64 {
        (lambda - self.bottom_k2).max(0.0).sqrt()
    }

    /// The diagonal of S(lambda) at unknown `j` (nodes 1..=N; node 0 is the surface).
    fn diagonal(&self, j: usize, lambda: f64) -> f64 {
        let below = self.steps[j - 1];
        if j == self.last() {
            -1.0 / below + 0.5 * below * (self.k2[j] - lambda)
                - self.gamma(lambda) * WATER_DENSITY_G_CM3 / self.bottom_density
        } else {
            let above = self.steps[j];
            -(1.0 / below + 1.0 / above) + 0.5 * (below + above) * (self.k2[j] - lambda)
        }
    }

    /// Shoots from the surface (psi_0 = 0, psi_1 = 1) through every row but the last and
    /// returns (the number of modes with k_r^2 > lambda, the last row's residual). The
    /// count is the number of positive pivots of S(lambda) = LDL^T: pivot j is
    /// -psi_{j+1} / (h_j psi_j), positive at each sign change of psi, and the last one is
    /// residual / psi_N.
    fn shoot(&self, lambda: f64) -> (usize, f64) {
        let n = self.last();
        let (mut previous, mut current) = (0.0f64, 1.0f64);
        let mut count = 0;
        for j in 1..n {
            let next = -(previous / self.steps[j - 1] + self.diagonal(j, lambda) * current)
                * self.steps[j];
            if (next < 0.0) != (current < 0.0) {
                count += 1;
            }
            previous = current;
            current = next;
            if current.abs() > RESCALE_ABOVE {
                previous /= RESCALE_ABOVE;
                current /= RESCALE_ABOVE;
            }
        }
        let residual = previous / self.steps[n - 1] + self.diagonal(n, lambda) * current;
        if (residual < 0.0) == (current < 0.0) {
            count += 1;
        }
        (count, residual)
    }

    /// The shooting residual at a complex lambda, with the bottom's complex k_b^2 (its
    /// attenuation) in gamma, taken on the branch that decays into the bottom.
    fn residual_complex(&self, lambda: Complex<f64>, bottom_k2: Complex<f64>) -> Complex<f64> {
        let n = self.last();
        let diagonal = |j: usize| -> Complex<f64> {
            let below = self.steps[j - 1];
            if j == n {
                let mut gamma = (lambda - bottom_k2).sqrt();
                if gamma.re < 0.0 {
                    gamma = -gamma;
                }
                Complex::new(-1.0 / below, 0.0)
                    + (Complex::new(self.k2[j], 0.0) - lambda) * (0.5 * below)
                    - gamma * (WATER_DENSITY_G_CM3 / self.bottom_density)
            } else {
                let above = self.steps[j];
                Complex::new(-(1.0 / below + 1.0 / above), 0.0)
                    + (Complex::new(self.k2[j], 0.0) - lambda) * (0.5 * (below + above))
            }
        };
        let (mut previous, mut current) = (Complex::new(0.0, 0.0), Complex::new(1.0, 0.0));
        for j in 1..n {
            let next = -(previous / self.steps[j - 1] + diagonal(j) * current) * self.steps[j];
            previous = current;
            current = next;
            if current.norm() > RESCALE_ABOVE {
                previous /= RESCALE_ABOVE;
                current /= RESCALE_ABOVE;
            }
        }
        previous / self.steps[n - 1] + diagonal(n) * current
    }

    /// The complex eigenvalue near `guess` by the secant method.
    fn complex_root(&self, guess: Complex<f64>, bottom_k2: Complex<f64>) -> Complex<f64> {
        let mut x0 = guess;
        let mut x1 = guess * (1.0 + 1e-9);
        let mut f0 = self.residual_complex(x0, bottom_k2);
        for _ in 0..60 {
            let f1 = self.residual_complex(x1, bottom_k2);
            let denominator = f1 - f0;
            if denominator.norm() == 0.0 {
                break;
            }
            let x2 = x1 - f1 * (x1 - x0) / denominator;
            x0 = x1;
            f0 = f1;
            x1 = x2;
            if (x1 - x0).norm() <= 1e-15 * x1.norm() {
                break;
            }
        }
        x1
    }

    /// Every eigenvalue lambda in (k_b^2, max k^2), largest first.
    fn eigenvalues(&self) -> Vec<f64> {
        let low = self.bottom_k2;
        let high = self.k2.iter().fold(low, |acc, &k| acc.max(k));
        let total = self.shoot(low).0;
        if total == 0 {
            return Vec::new();
        }
        // Mode m + 1 (largest first) lies between lower[m] (count >= m + 1) and upper[m]
        // (count <= m); each keeps the count at its end.
        let mut lower = vec![(low, total); total];
        let mut upper = vec![(high, 0usize); total];
        let mut values = Vec::with_capacity(total);
        for m in 0..total {
            // Bisect on the count until mode m + 1 is alone in its bracket.
            while lower[m].1 != m + 1 || upper[m].1 != m {
                let (a, b) = (lower[m].0, upper[m].0);
                let mid = 0.5 * (a + b);
                if mid <= a || mid >= b {
                    break;
                }
                let (count, _) = self.shoot(mid);
                for bound in lower.iter_mut().take(count.min(total)) {
                    if mid > bound.0 {
                        *bound = (mid, count);
                    }
                }
                for bound in upper.iter_mut().skip(count) {
                    if mid < bound.0 {
                        *bound = (mid, count);
                    }
                }
            }
            values.push(illinois(
                |lambda| self.shoot(lambda).1,
                lower[m].0,
                upper[m].0,
            ));
        }
        values
    }

    /// The eigenvector at `lambda` (an eigenvalue of this mesh) by two steps of inverse
    /// iteration, at nodes 0..=N (psi_0 = 0), scaled to unit maximum.
    fn shape(&self, lambda: f64) -> Vec<f64> {
        let n = self.last();
        let masses: Vec<f64> = (1..=n)
            .map(|j| {
                let below = self.steps[j - 1];
                let above = if j == n { 0.0 } else { self.steps[j] };
                0.5 * (below + above)
            })
            .collect();
        let diagonal: Vec<f64> = (1..=n).map(|j| self.diagonal(j, lambda)).collect();
        let off: Vec<f64> = (1..n).map(|j| 1.0 / self.steps[j]).collect();
        let mut x = vec![1.0; n];
        for _ in 0..2 {
            let rhs: Vec<f64> = x.iter().zip(&masses).map(|(v, m)| v * m).collect();
            x = solve_tridiagonal(&off, &diagonal, &rhs);
            let scale = x.iter().fold(0.0f64, |acc, v| acc.max(v.abs()));
            x.iter_mut().for_each(|v| *v /= scale);
        }
        let mut shape = Vec::with_capacity(n + 1);
        shape.push(0.0);
        shape.extend(x);
        shape
    }
}

/// Solves the symmetric tridiagonal system (off-diagonal `off`, diagonal `diagonal`) by
/// Gaussian elimination with partial pivoting (LAPACK's gtsv scheme): inverse iteration
/// runs it on a matrix singular to rounding, where unpivoted elimination can break down.
fn solve_tridiagonal(off: &[f64], diagonal: &[f64], rhs: &[f64]) -> Vec<f64> {
    let n = diagonal.len();
    let tiny = f64::EPSILON * diagonal.iter().fold(0.0f64, |acc, d| acc.max(d.abs()));
    // Row i of U: u0[i] x_i + u1[i] x_{i+1} + u2[i] x_{i+2}.
    let (mut u0, mut u1, mut u2) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut x = rhs.to_vec();
    // The pending row i: (b, c) at columns i, i + 1.
    let (mut b, mut c) = (diagonal[0], off.first().copied().unwrap_or(0.0));
    for i in 0..n - 1 {
        let a = off[i];
        let (next_b, next_c) = (diagonal[i + 1], off.get(i + 1).copied().unwrap_or(0.0));
        if b.abs() >= a.abs() {
            let pivot = if b == 0.0 { tiny } else { b };
            let f = a / pivot;
            u0[i] = pivot;
            u1[i] = c;
            u2[i] = 0.0;
            x[i + 1] -= f * x[i];
            b = next_b - f * c;
            c = next_c;
        } else {
            let f = b / a;
            u0[i] = a;
            u1[i] = next_b;
            u2[i] = next_c;
            let (xi, xn) = (x[i], x[i + 1]);
            x[i] = xn;
            x[i + 1] = xi - f * xn;
            b = c - f * next_b;
            c = -f * next_c;
        }
    }
    u0[n - 1] = if b == 0.0 { tiny } else { b };
    for i in (0..n).rev() {
        let mut v = x[i];
        if i + 1 < n {
            v -= u1[i] * x[i + 1];
        }
        if i + 2 < n {
            v -= u2[i] * x[i + 2];
        }
        x[i] = v / u0[i];
    }
    x
}

/// The root of `f` in [a, b] (f changes sign there) by the Illinois variant of regula
/// falsi, to the last bits; falls back to bisection if the interpolation stalls.
fn illinois(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> f64 {
    let (mut fa, mut fb) = (f(a), f(b));
    if fa == 0.0 {
        return a;
    }
    if fb == 0.0 || fa.signum() == fb.signum() {
        return 0.5 * (a + b);
    }
    let mut side = 0i8;
    for _ in 0..200 {
        let mut x = (a * fb - b * fa) / (fb - fa);
        if !(x > a.min(b) && x < a.max(b)) {
            x = 0.5 * (a + b);
        }
        let fx = f(x);
        if fx == 0.0 || (b - a).abs() <= 4.0 * f64::EPSILON * x.abs() {
            return x;
        }
        if fx.signum() == fb.signum() {
            b = x;
            fb = fx;
            if side == -1 {
                fa *= 0.5;
            }
            side = -1;
        } else {
            a = x;
            fa = fx;
            if side == 1 {
                fb *= 0.5;
            }
            side = 1;
        }
    }
    0.5 * (a + b)
}

impl ProfileModes {
    /// Solves for every trapped mode of `column` over `bottom` at `frequency_hz`; volume
    /// absorption (dB/m) is carried to the mode sums. Fails (on `frequency_hz`) when no
    /// mode is trapped, and (on `bottom.sound_speed_m_s`) when the bottom is not faster
    /// than the slowest water.
    pub fn new(
        column: &WaterColumn,
        bottom: &BottomConfig,
        frequency_hz: f64,
        absorption_db_per_m: f64,
    ) -> Result<Self, ConfigError> {
        let omega = std::f64::consts::TAU * frequency_hz;
        if bottom.sound_speed_m_s <= column.min_speed() {
            return Err(ConfigError::new(
                "bottom.sound_speed_m_s",
                format!(
                    "must exceed the slowest water sound speed ({:.2} m/s) to trap a mode, got {}",
                    column.min_speed(),
                    bottom.sound_speed_m_s
                ),
            ));
        }
        let delta = loss_tangent(bottom.attenuation_db_per_wavelength);
        let bottom_k = omega / bottom.sound_speed_m_s;
        let bottom_k2 = bottom_k * bottom_k;
        let max_k = omega / column.min_speed();
        let kz_max = ((max_k - bottom_k) * (max_k + bottom_k)).sqrt();
        let coarse = std::f64::consts::TAU / (kz_max * POINTS_PER_WAVELENGTH);
        let rho = bottom.density_g_cm3 / WATER_DENSITY_G_CM3;
        let meshes: Vec<Mesh> = (0..MESHES)
            .map(|i| {
                Mesh::new(
                    column,
                    omega,
                    bottom_k2,
                    bottom.density_g_cm3,
                    coarse,
                    1 << i,
                )
            })
            .collect();
        let eigen: Vec<Vec<f64>> = meshes.iter().map(Mesh::eigenvalues).collect();
        let finest = &meshes[MESHES - 1];
        let fine_values = &eigen[MESHES - 1];
        if fine_values.is_empty() {
            let h = column.depth_m();
            return Err(ConfigError::new(
                "frequency_hz",
                format!(
                    "{frequency_hz} Hz traps no mode in {h} m of water over a {} m/s bottom",
                    bottom.sound_speed_m_s
                ),
            ));
        }
        let lossy_bottom_k2 = Complex::new(bottom_k2, 0.0) * Complex::new(1.0, delta).powi(2);
        let mut modes = Vec::with_capacity(fine_values.len());
        let mut shapes = Vec::with_capacity(fine_values.len());
        for (m, &lambda_fine) in fine_values.iter().enumerate() {
            let mut shape = finest.shape(lambda_fine);
            // The decay into the bottom from the extrapolated real eigenvalue: near cutoff
            // gamma is sensitive to the finest mesh's error.
            let real_values: Vec<f64> = eigen.iter().filter_map(|v| v.get(m).copied()).collect();
            let extrapolated = richardson(&real_values);
            let gamma = finest.gamma(if extrapolated > bottom_k2 {
                extrapolated
            } else {
                lambda_fine
            });
            // Normalise: trapezoids in the water (the lumped masses), psi_N^2 / (2 gamma
            // rho_b) in the bottom.
            let n = finest.last();
            let water: f64 = (1..=n)
                .map(|j| {
                    let above = if j == n { 0.0 } else { finest.steps[j] };
                    0.5 * (finest.steps[j - 1] + above) * shape[j] * shape[j]
                })
                .sum::<f64>()
                / WATER_DENSITY_G_CM3;
            let bottom_part = shape[n] * shape[n] / (2.0 * gamma * bottom.density_g_cm3);
            let sign = if shape[1] < 0.0 { -1.0 } else { 1.0 };
            let scale = sign / (water + bottom_part).sqrt();
            shape.iter_mut().for_each(|v| *v *= scale);
            // First-order perturbation: delta(k_r^2) = int 2 i delta k_b^2 psi^2 / rho over
            // the bottom. It is the starting point of the complex root, and the answer
            // wherever that root cannot be trusted to be this mode's.
            let perturbation = delta * bottom_k2 * shape[n] * shape[n] / (gamma * rho);
            // Each mesh's complex root, then Richardson on the meshes that have this mode
            // (coarse meshes raise lambda, so they have at least as many).
            let roots: Vec<Complex<f64>> = meshes
                .iter()
                .zip(&eigen)
                .filter_map(|(mesh, values)| {
                    let real = *values.get(m)?;
                    // Half the distance to the neighbouring eigenvalues: a root beyond it
                    // belongs to another mode.
                    let gap = [
                        m.checked_sub(1).and_then(|i| values.get(i)),
                        values.get(m + 1),
                    ]
                    .into_iter()
                    .flatten()
                    .map(|&other| 0.5 * (other - real).abs())
                    .fold(f64::INFINITY, f64::min);
                    let guess = Complex::new(real, perturbation);
                    let root = mesh.complex_root(guess, lossy_bottom_k2);
                    let trusted = root.re.is_finite()
                        && root.im >= 0.0
                        && (root - guess).norm() < gap.min(real - bottom_k2).max(0.0);
                    Some(if trusted { root } else { guess })
                })
                .collect();
            let lambda = Complex::new(
                richardson(&roots.iter().map(|c| c.re).collect::<Vec<_>>()),
                richardson(&roots.iter().map(|c| c.im).collect::<Vec<_>>()),
            );
            let kr = lambda.sqrt();
            let fine_kr = roots[roots.len() - 1].sqrt();
            modes.push(ProfileMode {
                horizontal_wavenumber: kr.re,
                attenuation_np_per_m: kr.im.max(0.0),
                bottom_decay_per_m: gamma,
                extrapolation_change: (kr.re - fine_kr.re).abs(),
            });
            shapes.push(shape);
        }
        Ok(Self {
            depth_m: column.depth_m(),
            absorption_db_per_m,
            modes,
            mesh_depths: finest.depths.clone(),
            shapes,
        })
    }

    pub fn modes(&self) -> &[ProfileMode] {
        &self.modes
    }

    pub fn mode_count(&self) -> usize {
        self.modes.len()
    }

    pub fn depth_m(&self) -> f64 {
        self.depth_m
    }

    /// Re k_r of every mode, rad/m, largest first.
    pub fn wavenumbers(&self) -> Vec<f64> {
        self.modes.iter().map(|m| m.horizontal_wavenumber).collect()
    }

    /// psi_m at `depth_m`: linear between the finest mesh's nodes in the water, continued as
    /// psi(H) exp(-gamma (z - H)) into the bottom.
    pub fn mode_function(&self, m: usize, depth_m: f64) -> f64 {
        let shape = &self.shapes[m];
        let n = self.mesh_depths.len() - 1;
        if depth_m >= self.depth_m {
            return shape[n] * (-self.modes[m].bottom_decay_per_m * (depth_m - self.depth_m)).exp();
        }
        if depth_m <= 0.0 {
            return 0.0;
        }
        let j = self
            .mesh_depths
            .partition_point(|&z| z <= depth_m)
            .clamp(1, n);
        let (z0, z1) = (self.mesh_depths[j - 1], self.mesh_depths[j]);
        let t = (depth_m - z0) / (z1 - z0);
        shape[j - 1] + t * (shape[j] - shape[j - 1])
    }

    /// The mode sum between a source and a receiver depth.
    pub fn between(&self, source_depth_m: f64, receiver_depth_m: f64) -> ModeSum {
        ModeSum::from_terms(
            self.modes.iter().enumerate().map(|(m, mode)| {
                (
                    self.mode_function(m, source_depth_m) * self.mode_function(m, receiver_depth_m)
                        / mode.horizontal_wavenumber.sqrt(),
                    mode.horizontal_wavenumber,
                    mode.attenuation_np_per_m,
                )
            }),
            self.absorption_db_per_m,
        )
    }

    /// The complex wavenumbers k_r (Re, Im), as KRAKEN lists them (Im >= 0 here: e^(i k r)).
    pub fn complex_wavenumbers(&self) -> Vec<Complex<f64>> {
        self.modes
            .iter()
            .map(|m| Complex::new(m.horizontal_wavenumber, m.attenuation_np_per_m))
            .collect()
    }
}

/// Richardson extrapolation in h^2 of values on meshes h, h/2, h/4, ... (coarsest first).
fn richardson(values: &[f64]) -> f64 {
    let mut table = values.to_vec();
    let mut factor = 4.0;
    while table.len() > 1 {
        table = table
            .windows(2)
            .map(|w| (factor * w[1] - w[0]) / (factor - 1.0))
            .collect();
        factor *= 4.0;
    }
    table[0]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustics::environment::{EnvironmentConfig, SoundSpeedPoint, Waveguide};
    use crate::acoustics::modes::PekerisModes;

    fn sand(attenuation: f64) -> BottomConfig {
        BottomConfig {
            sound_speed_m_s: 1650.0,
            density_g_cm3: 1.9,
            attenuation_db_per_wavelength: attenuation,
        }
    }

    fn iso_column(depth: f64) -> WaterColumn {
        WaterColumn::new(
            &[SoundSpeedPoint {
                depth_m: 0.0,
                speed_m_s: 1500.0,
            }],
            depth,
        )
    }

    #[test]
    fn isovelocity_column_gives_the_pekeris_modes() {
        let pekeris = PekerisModes::new(
            &Waveguide::new(
                &EnvironmentConfig::isovelocity(100.0, 1500.0, sand(0.8), false),
                300.0,
            )
            .unwrap(),
        )
        .unwrap();
        // Without loss the wavenumbers are the same roots; with it, the perturbation (what
        // Pekeris uses) agrees with the complex root far from cutoff.
        let lossless = ProfileModes::new(&iso_column(100.0), &sand(0.0), 300.0, 0.0).unwrap();
        let profile = ProfileModes::new(&iso_column(100.0), &sand(0.8), 300.0, 0.0).unwrap();
        assert_eq!(profile.mode_count(), pekeris.mode_count());
        assert_eq!(lossless.mode_count(), pekeris.mode_count());
        for (m, (a, b)) in profile.modes().iter().zip(pekeris.modes()).enumerate() {
            let exact = lossless.modes()[m].horizontal_wavenumber;
            let rel = (exact / b.horizontal_wavenumber - 1.0).abs();
            // 1e-9 and better but for the last mode, 8e-5 rad/m from cutoff (5e-7).
            assert!(rel < 1e-6, "mode {m}: {rel:e}");
            assert_eq!(lossless.modes()[m].attenuation_np_per_m, 0.0);
            // The complex root moves Re k_r at second order in the loss, and more near
            // cutoff, where the perturbation stops being small (3e-4 for the last mode).
            let rel = (a.horizontal_wavenumber / b.horizontal_wavenumber - 1.0).abs();
            assert!(
                rel < if m + 1 < pekeris.mode_count() {
                    1e-4
                } else {
                    1e-3
                },
                "mode {m}: {rel:e}"
            );
            if m < 8 {
                let att = (a.attenuation_np_per_m / b.attenuation_np_per_m - 1.0).abs();
                assert!(att < 0.02, "mode {m} attenuation: {att:e}");
            }
            for z in [7.0, 30.0, 50.0, 99.0, 110.0] {
                let (pa, pb) = (profile.mode_function(m, z), pekeris.mode_function(b, z));
                assert!(
                    (pa - pb).abs() < 5e-3 * b.amplitude,
                    "mode {m} z {z}: {pa} vs {pb}"
                );
            }
        }
    }

    #[test]
    fn tridiagonal_solver_pivots() {
        // A matrix whose first pivot is zero without row exchanges.
        let off = [1.0, 2.0];
        let diagonal = [0.0, 3.0, 1.0];
        let x_true = [1.0, -2.0, 0.5];
        let rhs = [
            diagonal[0] * x_true[0] + off[0] * x_true[1],
            off[0] * x_true[0] + diagonal[1] * x_true[1] + off[1] * x_true[2],
            off[1] * x_true[1] + diagonal[2] * x_true[2],
        ];
        let x = solve_tridiagonal(&off, &diagonal, &rhs);
        for (a, b) in x.iter().zip(x_true) {
            assert!((a - b).abs() < 1e-12, "{x:?}");
        }
    }

    #[test]
    fn no_trapped_mode_names_the_frequency() {
        let err = ProfileModes::new(&iso_column(100.0), &sand(0.8), 5.0, 0.0).unwrap_err();
        assert_eq!(err.field, "frequency_hz");
        let slow = BottomConfig {
            sound_speed_m_s: 1400.0,
            ..sand(0.8)
        };
        let err = ProfileModes::new(&iso_column(100.0), &slow, 300.0, 0.0).unwrap_err();
        assert_eq!(err.field, "bottom.sound_speed_m_s");
    }
}
