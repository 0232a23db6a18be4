//! Paired comparisons of two strategies run on the same seeds: the median of the per-seed
//! differences with a percentile-bootstrap 95% interval, the share of seeds each one wins,
//! and the Wilcoxon signed-rank test. Deterministic: the bootstrap draws from a seeded
//! stream, so a sweep gives the same interval every time.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::rng::{stream, Purpose};

/// The median of `values` (the mean of the middle two for an even count); `None` if empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some(0.5 * (sorted[n / 2 - 1] + sorted[n / 2])),
    }
}

/// The percentile-bootstrap interval at `level` (e.g. 0.95) of the median of `values`, from
/// `resamples` resamples drawn with replacement from the stream seeded by `seed`.
pub fn bootstrap_median_interval(
    values: &[f64],
    level: f64,
    resamples: usize,
    seed: u64,
) -> Option<(f64, f64)> {
    if values.is_empty() || resamples == 0 {
        return None;
    }
    let mut rng = stream(seed, 0, Purpose::Statistics);
    let n = values.len();
    let mut sample = vec![0.0; n];
    let mut medians: Vec<f64> = (0..resamples)
        .map(|_| {
            for slot in sample.iter_mut() {
                *slot = values[rng.random_range(0..n)];
            }
            median(&sample).expect("not empty")
        })
        .collect();
    medians.sort_by(f64::total_cmp);
    let tail = 0.5 * (1.0 - level);
    let at = |p: f64| {
        let i = (p * (resamples - 1) as f64).round() as usize;
        medians[i.min(resamples - 1)]
    };
    Some((at(tail), at(1.0 - tail)))
}

/// The Wilson score interval at 95% of a proportion of `successes` in `trials`: unlike the
/// normal approximation or a percentile bootstrap, it does not collapse to a point at 0 or
/// 1 of 200 runs. `None` without trials.
pub fn wilson_interval95(successes: usize, trials: usize) -> Option<[f64; 2]> {
    if trials == 0 {
        return None;
    }
    // The 97.5% quantile of the standard normal.
    const Z: f64 = 1.959_963_984_540_054;
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = Z * Z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some([(centre - half).max(0.0), (centre + half).min(1.0)])
}

/// The two-sided p-value of the Wilcoxon signed-rank test that `differences` are
/// symmetric about 0. Zero differences are dropped (Wilcoxon's treatment), tied absolute
/// values share their mean rank, and the p-value is exact: the distribution of the sum of
/// positive ranks over every sign assignment, conditional on the ranks (so it is exact
/// with ties too), computed by dynamic programming on doubled ranks. 1 when nothing is left.
pub fn wilcoxon_signed_rank(differences: &[f64]) -> f64 {
    let mut nonzero: Vec<f64> = differences
        .iter()
        .copied()
        .filter(|d| *d != 0.0 && d.is_finite())
        .collect();
    let n = nonzero.len();
    if n == 0 {
        return 1.0;
    }
    nonzero.sort_by(|a, b| a.abs().total_cmp(&b.abs()));
    // Doubled mid-ranks: integers even with ties.
    let mut doubled = vec![0usize; n];
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && nonzero[j + 1].abs() == nonzero[i].abs() {
            j += 1;
        }
        // Ranks i + 1 ..= j + 1 share (i + 1 + j + 1) / 2; doubled: i + j + 2.
        for rank in &mut doubled[i..=j] {
            *rank = i + j + 2;
        }
        i = j + 1;
    }
    let total: usize = doubled.iter().sum();
    let observed: usize = nonzero
        .iter()
        .zip(&doubled)
        .filter(|(d, _)| **d > 0.0)
        .map(|(_, r)| r)
        .sum();
    // P(T = t) for T the doubled sum of positive ranks, each sign +/- with probability 1/2.
    let mut p = vec![0.0f64; total + 1];
    p[0] = 1.0;
    let mut reach = 0;
    for &r in &doubled {
        for t in (0..=reach).rev() {
            let here = p[t] * 0.5;
            p[t] = here;
            p[t + r] += here;
        }
        reach += r;
    }
    let below: f64 = p[..=observed].iter().sum();
    let above: f64 = p[observed..].iter().sum();
    (2.0 * below.min(above)).min(1.0)
}

/// Strategy `a` against strategy `b` on the same seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedComparison {
    pub a: String,
    pub b: String,
    /// Seeds compared.
    pub seeds: usize,
    /// The median over seeds of (a's scan - b's scan): negative when a is earlier.
    pub median_difference_scans: Option<f64>,
    /// The percentile-bootstrap 95% interval of that median.
    pub ci95: Option<[f64; 2]>,
    /// Seeds where a is strictly earlier, and where b is.
    pub a_wins_fraction: f64,
    pub b_wins_fraction: f64,
    /// The Wilcoxon signed-rank test's two-sided p-value.
    pub wilcoxon_p: f64,
    /// A run with no scan to compare (no declaration on the target) counts as this scan,
    /// the run's scans + 1: later than any. Its time is right-censored, so a difference
    /// against it is a bound (the true one is at least as large) and two of them tie at 0.
    pub censored_at_scan: f64,
    /// Runs of `a`, and of `b`, counted at `censored_at_scan`.
    pub a_censored: usize,
    pub b_censored: usize,
    /// Seeds where either run (or both) was censored: the pairs whose difference is not
    /// measured but bounded.
    pub censored_pairs: usize,
}

/// Bootstrap resamples of a paired comparison.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;

/// Compares `a`'s and `b`'s scans, one pair per seed (the same seed at the same index); a
/// run with none (`None`) counts as `censored_at_scan`, and is counted as censored.
pub fn compare(
    a: &str,
    b: &str,
    pairs: &[(Option<f64>, Option<f64>)],
    censored_at_scan: f64,
    seed: u64,
) -> PairedComparison {
    let at = |x: Option<f64>| x.unwrap_or(censored_at_scan);
    let differences: Vec<f64> = pairs.iter().map(|&(x, y)| at(x) - at(y)).collect();
    let n = differences.len().max(1) as f64;
    PairedComparison {
        a: a.to_string(),
        b: b.to_string(),
        seeds: differences.len(),
        median_difference_scans: median(&differences),
        ci95: bootstrap_median_interval(&differences, 0.95, BOOTSTRAP_RESAMPLES, seed)
            .map(|(lo, hi)| [lo, hi]),
        a_wins_fraction: differences.iter().filter(|d| **d < 0.0).count() as f64 / n,
        b_wins_fraction: differences.iter().filter(|d| **d > 0.0).count() as f64 / n,
        wilcoxon_p: wilcoxon_signed_rank(&differences),
        censored_at_scan,
        a_censored: pairs.iter().filter(|(x, _)| x.is_none()).count(),
        b_censored: pairs.iter().filter(|(_, y)| y.is_none()).count(),
        censored_pairs: pairs
            .iter()
            .filter(|(x, y)| x.is_none() || y.is_none())
            .count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, Normal};

    /// Against Newcombe (1998), "Two-sided confidence intervals for the single proportion",
    /// Table I, method 3 (the score interval without continuity correction), to 4 decimals.
    #[test]
    fn wilson_intervals_match_newcombes_table() {
        for (k, n, lo, hi) in [
            (81, 263, 0.2553, 0.3662),
            (15, 148, 0.0624, 0.1605),
            (0, 20, 0.0, 0.1611),
            (1, 29, 0.0061, 0.1718),
        ] {
            let [l, h] = wilson_interval95(k, n).unwrap();
            assert!(
                (l - lo).abs() < 5e-5 && (h - hi).abs() < 5e-5,
                "{k}/{n}: [{l}, {h}]"
            );
        }
        assert_eq!(wilson_interval95(20, 20).unwrap()[1], 1.0);
        assert_eq!(wilson_interval95(0, 0), None);
    }

    #[test]
    fn medians_of_odd_even_and_empty_lists() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }

    /// Against scipy 1.16's `wilcoxon(x, method="exact")` on samples without ties.
    #[test]
    fn wilcoxon_matches_scipys_exact_test() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, -10.0];
        assert!((wilcoxon_signed_rank(&x) - 0.083984375).abs() < 1e-12);
        let y = [0.5, 1.5, -0.7, 2.1, 3.3, -0.2, 1.1, 0.9];
        assert!((wilcoxon_signed_rank(&y) - 0.0546875).abs() < 1e-12);
        assert_eq!(wilcoxon_signed_rank(&[0.0, 0.0]), 1.0);
    }

    /// With ties and zeros, against a brute-force count over every sign assignment.
    #[test]
    fn wilcoxon_with_ties_equals_the_enumerated_distribution() {
        let x = [
            3.0, -1.0, 2.0, 2.0, 5.0, 0.0, 4.0, -2.0, 3.0, 1.0, 1.0, 6.0, -3.0, 2.0, 4.0,
        ];
        let nonzero: Vec<f64> = x.iter().copied().filter(|d| *d != 0.0).collect();
        let abs: Vec<f64> = nonzero.iter().map(|d| d.abs()).collect();
        let rank = |v: f64| {
            let below = abs.iter().filter(|a| **a < v).count() as f64;
            let equal = abs.iter().filter(|a| **a == v).count() as f64;
            below + (equal + 1.0) / 2.0
        };
        let ranks: Vec<f64> = abs.iter().map(|&a| rank(a)).collect();
        let observed: f64 = nonzero
            .iter()
            .zip(&ranks)
            .filter(|(d, _)| **d > 0.0)
            .map(|(_, r)| r)
            .sum();
        let n = ranks.len();
        let (mut below, mut above) = (0u64, 0u64);
        for signs in 0u64..(1 << n) {
            let t: f64 = (0..n)
                .filter(|i| signs >> i & 1 == 1)
                .map(|i| ranks[i])
                .sum();
            below += u64::from(t <= observed + 1e-9);
            above += u64::from(t >= observed - 1e-9);
        }
        let total = (1u64 << n) as f64;
        let expected = (2.0 * (below.min(above) as f64) / total).min(1.0);
        assert!((wilcoxon_signed_rank(&x) - expected).abs() < 1e-12);
    }

    /// The bootstrap interval of the median of n = 100 draws of N(2, 5) covers the true
    /// median, 2, in about 95% of repetitions.
    #[test]
    fn the_bootstrap_interval_covers_the_true_median_about_95_percent_of_the_time() {
        let normal = Normal::new(2.0, 5.0).unwrap();
        let repetitions = 400;
        let covered = (0..repetitions)
            .filter(|&rep| {
                let mut rng = stream(rep, 1, Purpose::Statistics);
                let draws: Vec<f64> = (0..100).map(|_| normal.sample(&mut rng)).collect();
                let (lo, hi) = bootstrap_median_interval(&draws, 0.95, 2000, rep).unwrap();
                lo <= 2.0 && 2.0 <= hi
            })
            .count();
        let rate = covered as f64 / repetitions as f64;
        // Binomial standard error over 400 repetitions: 1.1%.
        assert!((0.91..=0.985).contains(&rate), "coverage {rate}");
    }

    #[test]
    fn a_comparison_counts_wins_and_signs_the_difference_a_minus_b() {
        let pairs = [
            (Some(10.0), Some(12.0)),
            (Some(11.0), Some(11.0)),
            (Some(9.0), Some(15.0)),
            (Some(20.0), Some(14.0)),
            (Some(8.0), Some(10.0)),
        ];
        let c = compare("cnet", "cmnet", &pairs, 101.0, 1);
        assert_eq!(c.median_difference_scans, Some(-2.0));
        assert_eq!((c.a_wins_fraction, c.b_wins_fraction), (0.6, 0.2));
        let [lo, hi] = c.ci95.unwrap();
        assert!(lo <= -2.0 && -2.0 <= hi);
        assert_eq!((c.a_censored, c.b_censored, c.censored_pairs), (0, 0, 0));
        assert_eq!(
            compare("a", "b", &pairs, 101.0, 1),
            c.clone().with_names("a", "b")
        );
    }

    /// A run with no declaration counts at the censoring scan, and the comparison says how
    /// many runs and pairs were so counted: their differences are bounds, not measures.
    #[test]
    fn a_comparison_counts_its_censored_runs_and_pairs() {
        let pairs = [
            (Some(10.0), None),
            (None, None),
            (Some(9.0), Some(15.0)),
            (None, Some(14.0)),
        ];
        let c = compare("a", "b", &pairs, 21.0, 1);
        assert_eq!(c.censored_at_scan, 21.0);
        assert_eq!((c.a_censored, c.b_censored, c.censored_pairs), (2, 2, 3));
        // Differences -11, 0, -6, +7: the censored ones as if at scan 21.
        assert_eq!(c.median_difference_scans, Some(-3.0));
        assert_eq!((c.a_wins_fraction, c.b_wins_fraction), (0.5, 0.25));
    }

    impl PairedComparison {
        fn with_names(mut self, a: &str, b: &str) -> Self {
            self.a = a.into();
            self.b = b.into();
            self
        }
    }
}
