//! Standard normal draws in batches, for the filter's prediction (four per particle and
//! scan, the largest single cost of a scan when drawn one at a time through rand_distr).
//!
//! Marsaglia and Tsang's ziggurat with 256 layers, as rand_distr's `StandardNormal` draws
//! it, but run on [`LANES`] interleaved xoshiro256++ streams at once: slot j of a fill comes
//! from lane j mod [`LANES`], so the generator's steps, the layer lookups and the fast
//! acceptance test (about 99% of draws) run in vector registers. The rest of a rejected
//! draw (the wedge test, the tail, and any redraw) is taken afterwards, slot by slot in
//! order, from one scalar fallback stream. Rejection sampling stays exact whichever
//! independent stream supplies the redraws, and the draws of a [`LaneNormals`] depend on
//! its key alone, not on the vector width: the fast pass is integer arithmetic plus one
//! multiply and one comparison per slot, rounded alike in every build, and the AVX2 build
//! (chosen at run time) gives the same bits as the baseline one.
//!
//! rand_distr keeps its tables private, so the layers are computed here, once, by the
//! same recurrence.

use std::sync::OnceLock;

use rand::distr::Open01;
use rand::{Rng, RngCore, SeedableRng};
use rand_xoshiro::SplitMix64;

use crate::rng::StreamRng;

/// Streams drawn side by side: four 64-bit lanes fill one AVX2 register.
pub const LANES: usize = 4;

const LAYERS: usize = 256;
/// Where the tail begins, x_1 of the 256-layer ziggurat (Marsaglia and Tsang, 2000).
const TAIL_START: f64 = 3.654_152_885_361_009;
/// The area of each layer under f(x) = exp(-x^2 / 2): r f(r) + sqrt(pi / 2) erfc(r / sqrt 2)
/// at r = [`TAIL_START`] (evaluated with an erfc accurate to 1e-16).
const LAYER_AREA: f64 = 4.928_673_233_974_658e-3;
/// Slots per pass of a fill: the fast pass's raw bits and verdicts stay on the stack.
const PASS: usize = 256;

/// The ziggurat's layer edges x_i (decreasing from the base strip's to 0) and f(x_i).
struct Tables {
    x: [f64; LAYERS + 1],
    f: [f64; LAYERS + 1],
}

fn tables() -> &'static Tables {
    static TABLES: OnceLock<Tables> = OnceLock::new();
    TABLES.get_or_init(|| {
        let f = |x: f64| (-0.5 * x * x).exp();
        let mut x = [0.0; LAYERS + 1];
        // The base strip: a rectangle of the layer area under f(r), with the tail beyond.
        x[0] = LAYER_AREA / f(TAIL_START);
        x[1] = TAIL_START;
        for i in 1..LAYERS - 1 {
            x[i + 1] = (-2.0 * (LAYER_AREA / x[i] + f(x[i])).ln()).sqrt();
        }
        x[LAYERS] = 0.0;
        let mut fx = [0.0; LAYERS + 1];
        for (v, &xi) in fx.iter_mut().zip(&x) {
            *v = f(xi);
        }
        Tables { x, f: fx }
    })
}

/// A uniform in [-1, 1) from the top 52 bits, as rand_distr's ziggurat takes it.
#[inline(always)]
fn signed_unit(bits: u64) -> f64 {
    f64::from_bits((bits >> 12) | (1024u64 << 52)) - 3.0
}

/// One step of every lane: xoshiro256++ (Blackman and Vigna), lane by lane.
#[inline(always)]
fn step(s: &mut [[u64; LANES]; 4]) -> [u64; LANES] {
    let [s0, s1, s2, s3] = s;
    let mut out = [0; LANES];
    for k in 0..LANES {
        out[k] = s0[k]
            .wrapping_add(s3[k])
            .rotate_left(23)
            .wrapping_add(s0[k]);
        let t = s1[k] << 17;
        s2[k] ^= s0[k];
        s3[k] ^= s1[k];
        s1[k] ^= s2[k];
        s0[k] ^= s3[k];
        s2[k] ^= t;
        s3[k] = s3[k].rotate_left(45);
    }
    out
}

/// [`LANES`] xoshiro256++ streams, state word by state word, and the fallback stream.
#[derive(Debug, Clone)]
pub struct LaneNormals {
    s: [[u64; LANES]; 4],
    fallback: StreamRng,
}

impl LaneNormals {
    /// The lanes seeded from one key: SplitMix64's outputs, four words per lane (as
    /// xoshiro's own seeding from a u64 does for one stream), then the fallback's seed.
    pub fn seed_from_u64(key: u64) -> Self {
        let mut seeder = SplitMix64::seed_from_u64(key);
        let mut s = [[0; LANES]; 4];
        for lane in 0..LANES {
            for word in s.iter_mut() {
                word[lane] = seeder.next_u64();
            }
        }
        Self {
            s,
            fallback: StreamRng::seed_from_u64(seeder.next_u64()),
        }
    }

    #[cfg(test)]
    fn next(&mut self) -> [u64; LANES] {
        step(&mut self.s)
    }

    /// Fills `out` with independent standard normal draws (the same bits on every build
    /// for the same key and the same sequence of fills).
    pub fn fill(&mut self, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.fill_avx2(out) };
            return;
        }
        self.fill_lanes(out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fill_avx2(&mut self, out: &mut [f64]) {
        self.fill_lanes(out);
    }

    #[inline(always)]
    fn fill_lanes(&mut self, out: &mut [f64]) {
        let t = tables();
        let mut raw = [0u64; PASS];
        let mut accepted = [false; PASS];
        // The lanes' state in locals for the fast passes (written back before any return).
        let mut s = self.s;
        for pass in out.chunks_mut(PASS) {
            let m = pass.len();
            // The fast pass: a step of every lane fills LANES slots, as fixed-size arrays so
            // that the lanes stay in registers (the last step's unused lanes are dropped).
            let full = m - m % LANES;
            let (steps, rest) = pass.split_at_mut(full);
            let (raw_steps, raw_rest) = raw[..m].split_at_mut(full);
            let (fast_steps, fast_rest) = accepted[..m].split_at_mut(full);
            for ((x, r), a) in steps
                .chunks_exact_mut(LANES)
                .zip(raw_steps.chunks_exact_mut(LANES))
                .zip(fast_steps.chunks_exact_mut(LANES))
            {
                let bits = step(&mut s);
                for k in 0..LANES {
                    let i = (bits[k] & 0xff) as usize;
                    x[k] = signed_unit(bits[k]) * t.x[i];
                    r[k] = bits[k];
                    a[k] = x[k].abs() < t.x[i + 1];
                }
            }
            if !rest.is_empty() {
                let bits = step(&mut s);
                for k in 0..rest.len() {
                    let i = (bits[k] & 0xff) as usize;
                    rest[k] = signed_unit(bits[k]) * t.x[i];
                    raw_rest[k] = bits[k];
                    fast_rest[k] = rest[k].abs() < t.x[i + 1];
                }
            }
            for j in 0..m {
                if !accepted[j] {
                    pass[j] = self.finish(t, raw[j]);
                }
            }
        }
        self.s = s;
    }

    /// The rest of a ziggurat draw whose fast test failed, from the fallback stream:
    /// the wedge test, the tail beyond r for the base strip, and redraws until accepted
    /// (rand_distr's `ziggurat` with its normal `zero_case`).
    #[cold]
    fn finish(&mut self, t: &Tables, mut bits: u64) -> f64 {
        loop {
            let i = (bits & 0xff) as usize;
            let u = signed_unit(bits);
            let x = u * t.x[i];
            if x.abs() < t.x[i + 1] {
                return x;
            }
            if i == 0 {
                return self.tail(u);
            }
            let wedge = t.f[i + 1] + (t.f[i] - t.f[i + 1]) * self.fallback.random::<f64>();
            if wedge < (-0.5 * x * x).exp() {
                return x;
            }
            bits = self.fallback.next_u64();
        }
    }

    /// A draw beyond r (Marsaglia's tail method), on the side of `u`.
    fn tail(&mut self, u: f64) -> f64 {
        let (mut x, mut y) = (1.0f64, 0.0f64);
        while -2.0 * y < x * x {
            let a: f64 = self.fallback.sample(Open01);
            let b: f64 = self.fallback.sample(Open01);
            x = a.ln() / TAIL_START;
            y = b.ln();
        }
        if u < 0.0 {
            x - TAIL_START
        } else {
            TAIL_START - x
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn each_lane_is_xoshiro256_plus_plus() {
        let mut lanes = LaneNormals::seed_from_u64(42);
        let mut reference: Vec<Xoshiro256PlusPlus> = (0..LANES)
            .map(|k| {
                let mut seed = [0u8; 32];
                for w in 0..4 {
                    seed[8 * w..8 * w + 8].copy_from_slice(&lanes.s[w][k].to_le_bytes());
                }
                Xoshiro256PlusPlus::from_seed(seed)
            })
            .collect();
        for _ in 0..1000 {
            let bits = lanes.next();
            for (k, r) in reference.iter_mut().enumerate() {
                assert_eq!(bits[k], r.next_u64());
            }
        }
    }

    #[test]
    fn the_layers_have_equal_areas_and_close_at_zero() {
        let t = tables();
        let f = |x: f64| (-0.5 * x * x).exp();
        assert_eq!(t.x[1], TAIL_START);
        assert!((t.x[0] * f(TAIL_START) - LAYER_AREA).abs() < 1e-15);
        for i in 1..LAYERS - 1 {
            let area = t.x[i] * (f(t.x[i + 1]) - f(t.x[i]));
            assert!((area / LAYER_AREA - 1.0).abs() < 1e-9, "layer {i}: {area}");
        }
        // The top layer's recurrence lands on f(0) = 1.
        let top = LAYER_AREA / t.x[LAYERS - 1] + f(t.x[LAYERS - 1]);
        assert!((top - 1.0).abs() < 1e-12, "{top}");
        // rand_distr's published edges, to their printed precision.
        assert!((t.x[0] - 3.910_757_959_537_09).abs() < 1e-10);
        assert!((t.x[255] - 0.215_241_895_913_273_8).abs() < 1e-10);
    }

    /// P(|X| > a) for a standard normal, by Simpson's rule on [a, 12].
    fn two_sided_tail(a: f64) -> f64 {
        let n = 20_000;
        let h = (12.0 - a) / n as f64;
        let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
        let mut s = pdf(a) + pdf(12.0);
        for k in 1..n {
            s += pdf(a + k as f64 * h) * if k % 2 == 1 { 4.0 } else { 2.0 };
        }
        2.0 * s * h / 3.0
    }

    #[test]
    fn the_draws_are_standard_normal() {
        let n = 4_000_000;
        let mut draws = vec![0.0; n];
        let mut lanes = LaneNormals::seed_from_u64(7);
        // Fills of uneven lengths, as the prediction's last batch is.
        for part in draws.chunks_mut(1_003) {
            lanes.fill(part);
        }
        let mean = draws.iter().sum::<f64>() / n as f64;
        let var = draws.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 5.0 / (n as f64).sqrt(), "mean {mean}");
        assert!(
            (var - 1.0).abs() < 5.0 * (2.0 / n as f64).sqrt(),
            "variance {var}"
        );
        // Two-sided tails across the layers, the base strip and the tail beyond r.
        for a in [0.1, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, TAIL_START, 4.0, 4.5] {
            let p = two_sided_tail(a);
            let count = draws.iter().filter(|x| x.abs() > a).count() as f64;
            let sd = (n as f64 * p * (1.0 - p)).sqrt();
            assert!(
                (count - n as f64 * p).abs() < 5.0 * sd + 1.0,
                "P(|X| > {a}): {count} draws, expected {}",
                n as f64 * p
            );
        }
        // The sign is fair.
        let positive = draws.iter().filter(|x| **x > 0.0).count() as f64;
        assert!((positive - 0.5 * n as f64).abs() < 5.0 * (0.25 * n as f64).sqrt());
    }

    #[test]
    fn the_baseline_and_the_dispatched_build_give_the_same_bits() {
        let mut a = LaneNormals::seed_from_u64(11);
        let mut b = a.clone();
        let mut x = vec![0.0; 10_007];
        let mut y = vec![0.0; 10_007];
        a.fill(&mut x);
        b.fill_lanes(&mut y);
        assert_eq!(
            x.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        // And a different key, different draws.
        let mut c = LaneNormals::seed_from_u64(12);
        c.fill(&mut y);
        assert_ne!(x, y);
    }
}
