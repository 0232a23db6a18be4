//! Gauss-Legendre quadrature: the fixed rules behind the flux integrals over ray angle and
//! the range averages of the mode sum. Fixed nodes rather than adaptive subdivision so that
//! an integral is a smooth function of its parameters (range) and the tables built from it
//! interpolate cleanly.

/// Nodes and weights of the `n`-point Gauss-Legendre rule on [-1, 1], nodes ascending.
pub(crate) fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    assert!(n > 0, "a quadrature rule needs at least one node");
    let mut rule = vec![(0.0, 0.0); n];
    let nf = n as f64;
    for i in 0..n.div_ceil(2) {
        // Tricomi's approximation of the i-th root, then Newton on P_n.
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (nf + 0.5)).cos();
        for _ in 0..100 {
            let (p, dp) = legendre_with_derivative(n, x);
            let step = p / dp;
            x -= step;
            if step.abs() < 1e-16 {
                break;
            }
        }
        let (_, derivative) = legendre_with_derivative(n, x);
        let weight = 2.0 / ((1.0 - x * x) * derivative * derivative);
        rule[i] = (-x, weight);
        rule[n - 1 - i] = (x, weight);
    }
    rule
}

/// P_n(x) and P_n'(x) by the three-term recurrence, n >= 1.
fn legendre_with_derivative(n: usize, x: f64) -> (f64, f64) {
    let (mut p0, mut p1) = (1.0, x);
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    (p1, n as f64 * (x * p1 - p0) / (x * x - 1.0))
}

/// Appends the nodes (abscissa, weight) of `rule` mapped onto [a, b].
pub(crate) fn push_panel(rule: &[(f64, f64)], a: f64, b: f64, out: &mut Vec<(f64, f64)>) {
    let half = 0.5 * (b - a);
    let mid = 0.5 * (a + b);
    out.extend(rule.iter().map(|&(x, w)| (mid + half * x, half * w)));
}

/// The mean of `intensity` over [from, to] for a mode sum whose wavenumbers span
/// `spread` rad/m: 8-point Gauss-Legendre panels of half the shortest modal beat length, so
/// every beat is resolved.
pub(crate) fn beat_resolved_mean(
    from_m: f64,
    to_m: f64,
    spread: f64,
    intensity: impl Fn(f64) -> f64,
) -> f64 {
    let half_beat = std::f64::consts::PI / spread.max(f64::MIN_POSITIVE);
    let panels = ((to_m - from_m) / half_beat).ceil().clamp(4.0, 1e6) as usize;
    let rule = gauss_legendre(8);
    let width = (to_m - from_m) / panels as f64;
    let mut nodes = Vec::with_capacity(8);
    let mut total = 0.0;
    for p in 0..panels {
        nodes.clear();
        let a = from_m + p as f64 * width;
        push_panel(&rule, a, a + width, &mut nodes);
        total += nodes.iter().map(|&(r, w)| w * intensity(r)).sum::<f64>();
    }
    total / (to_m - from_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_integrate_polynomials_exactly() {
        for n in [1, 2, 5, 8, 12] {
            let rule = gauss_legendre(n);
            let total: f64 = rule.iter().map(|&(_, w)| w).sum();
            assert!(
                (total - 2.0).abs() < 1e-14,
                "n = {n}: weights sum to {total}"
            );
            // Exact up to degree 2n - 1.
            let degree = 2 * n - 1;
            let integral: f64 = rule
                .iter()
                .map(|&(x, w)| w * x.powi(degree as i32 - 1))
                .sum();
            let exact = if (degree - 1) % 2 == 0 {
                2.0 / degree as f64
            } else {
                0.0
            };
            assert!(
                (integral - exact).abs() < 1e-13,
                "n = {n}: {integral} vs {exact}"
            );
            assert!(rule.windows(2).all(|p| p[0].0 < p[1].0));
        }
    }

    #[test]
    fn panels_map_onto_the_interval() {
        let rule = gauss_legendre(8);
        let mut nodes = Vec::new();
        push_panel(&rule, 0.0, 1.0, &mut nodes);
        push_panel(&rule, 1.0, 3.0, &mut nodes);
        let integral: f64 = nodes.iter().map(|&(x, w)| w * x.exp()).sum();
        assert!((integral - (3.0f64.exp() - 1.0)).abs() < 1e-12);
    }
}
