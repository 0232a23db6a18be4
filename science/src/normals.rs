//! Standard normal draws in batches, for the filter's prediction (four per particle and
//! scan, the largest single cost of a scan when drawn one at a time through rand_distr).
//!
//! Marsaglia and Tsang's ziggurat with 256 layers, as rand_distr's `StandardNormal` draws
//! it, but run on [`LANES`] interleaved xoshiro256++ streams at once: slot j of a fill comes
//! from lane j mod [`LANES`]. On a CPU with AVX2 (chosen at run time) the generator's steps,
//! the layer lookups and the fast acceptance test (about 99% of draws) run in vector
//! registers, written with `std::arch` intrinsics (the compiler kept the 64-bit rotations
//! scalar). The rest of a rejected draw (the wedge test, the tail, and any redraw) is taken
//! from one scalar fallback stream, slot by slot in order. Rejection sampling stays exact
//! whichever independent stream supplies the redraws, and the draws of a [`LaneNormals`]
//! depend on its key alone: the fast pass is integer arithmetic plus one multiply and one
//! comparison per slot, rounded alike in every build, and the AVX2 build gives the same bits
//! as the baseline one (a test compares them).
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

/// The ziggurat's layer edges x_i (decreasing from the base strip's to 0) and f(x_i).
struct Tables {
    x: [f64; LAYERS + 1],
    f: [f64; LAYERS + 1],
    /// (x_i, x_(i+1)) for each layer i, for the vector pass's lookups.
    pairs: [[f64; 2]; LAYERS],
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
        let mut pairs = [[0.0; 2]; LAYERS];
        for (i, pair) in pairs.iter_mut().enumerate() {
            *pair = [x[i], x[i + 1]];
        }
        Tables { x, f: fx, pairs }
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

    /// The baseline fill, lane by lane: a step of every lane fills [`LANES`] slots (the
    /// last step's unused lanes are dropped), and a slot whose fast test fails is finished
    /// there, from the fallback stream, so the fallback's draws go to the slots in order.
    fn fill_lanes(&mut self, out: &mut [f64]) {
        let t = tables();
        // The lanes' state in a local, so that it stays in registers.
        let mut s = self.s;
        for group in out.chunks_mut(LANES) {
            let bits = step(&mut s);
            for (slot, &b) in group.iter_mut().zip(&bits) {
                let i = (b & 0xff) as usize;
                let x = signed_unit(b) * t.x[i];
                *slot = if x.abs() < t.x[i + 1] {
                    x
                } else {
                    finish(&mut self.fallback, t, b)
                };
            }
        }
        self.s = s;
    }

    /// [`Self::fill_lanes`] with the four lanes in one AVX2 register each state word: the
    /// generator's step (64-bit adds, shifts and xors; a rotation is two shifts and an or),
    /// the layer lookups (two gathers, of x_i and x_(i+1)), the multiply and the fast test
    /// run on all lanes at once. Every operation is the scalar one lane by lane (integer
    /// arithmetic, one IEEE multiply and an ordered comparison), so the bits are the
    /// baseline's.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fill_avx2(&mut self, out: &mut [f64]) {
        use std::arch::x86_64::*;

        /// x rotated left by R (L = 64 - R): AVX2 has no 64-bit rotation.
        #[inline]
        #[target_feature(enable = "avx2")]
        fn rotl<const R: i32, const L: i32>(x: __m256i) -> __m256i {
            _mm256_or_si256(_mm256_slli_epi64::<R>(x), _mm256_srli_epi64::<L>(x))
        }

        let t = tables();
        // SAFETY (the loads and stores below): every pointer is to an array of LANES u64
        // or f64, or to `group`, a slice of exactly LANES slots; unaligned access is used
        // throughout.
        let load = |w: &[u64; LANES]| unsafe { _mm256_loadu_si256(w.as_ptr().cast()) };
        let [mut s0, mut s1, mut s2, mut s3] = [
            load(&self.s[0]),
            load(&self.s[1]),
            load(&self.s[2]),
            load(&self.s[3]),
        ];
        let low_byte = _mm256_set1_epi64x(0xff);
        let exponent = _mm256_set1_epi64x(1024 << 52);
        let three = _mm256_set1_pd(3.0);
        let magnitude = _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX));
        let pairs = t.pairs.as_ptr();
        for group in out.chunks_mut(LANES) {
            // xoshiro256++, as `step`.
            let sum = _mm256_add_epi64(s0, s3);
            let bits = _mm256_add_epi64(rotl::<23, 41>(sum), s0);
            let shifted = _mm256_slli_epi64::<17>(s1);
            s2 = _mm256_xor_si256(s2, s0);
            s3 = _mm256_xor_si256(s3, s1);
            s1 = _mm256_xor_si256(s1, s2);
            s0 = _mm256_xor_si256(s0, s3);
            s2 = _mm256_xor_si256(s2, shifted);
            s3 = rotl::<45, 19>(s3);
            // The ziggurat's fast pass, as `fill_lanes`.
            let layer = _mm256_and_si256(bits, low_byte);
            let unit = _mm256_sub_pd(
                _mm256_castsi256_pd(_mm256_or_si256(_mm256_srli_epi64::<12>(bits), exponent)),
                three,
            );
            // Each lane's (x_i, x_(i+1)) in one 16-byte load: cheaper here than two
            // gathers, which are slow on some CPUs (Zen 2 among them).
            let low = _mm256_castsi256_si128(layer);
            let high = _mm256_extracti128_si256::<1>(layer);
            let (i0, i1) = (
                _mm_cvtsi128_si64(low) as usize,
                _mm_extract_epi64::<1>(low) as usize,
            );
            let (i2, i3) = (
                _mm_cvtsi128_si64(high) as usize,
                _mm_extract_epi64::<1>(high) as usize,
            );
            // SAFETY: a layer is at most 255, and the table has LAYERS pairs.
            let (even, odd) = unsafe {
                let pair = |i: usize| _mm_loadu_pd(pairs.add(i).cast());
                (
                    _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(pair(i0)), pair(i2)),
                    _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(pair(i1)), pair(i3)),
                )
            };
            let edge = _mm256_unpacklo_pd(even, odd);
            let next = _mm256_unpackhi_pd(even, odd);
            let x = _mm256_mul_pd(unit, edge);
            let fast = _mm256_cmp_pd::<_CMP_LT_OQ>(_mm256_and_pd(x, magnitude), next);
            let accepted = _mm256_movemask_pd(fast);
            if accepted == 0b1111 && group.len() == LANES {
                // SAFETY: `group` has LANES slots.
                unsafe { _mm256_storeu_pd(group.as_mut_ptr(), x) };
                continue;
            }
            // A slow draw among the four (about one group in 25), or the fill's last,
            // partial group.
            let mut lanes = [0.0f64; LANES];
            let mut raw = [0u64; LANES];
            // SAFETY: both arrays have LANES elements.
            unsafe {
                _mm256_storeu_pd(lanes.as_mut_ptr(), x);
                _mm256_storeu_si256(raw.as_mut_ptr().cast(), bits);
            }
            for (k, slot) in group.iter_mut().enumerate() {
                *slot = if accepted & (1 << k) != 0 {
                    lanes[k]
                } else {
                    finish(&mut self.fallback, t, raw[k])
                };
            }
        }
        let store = |w: &mut [u64; LANES], v: __m256i| unsafe {
            _mm256_storeu_si256(w.as_mut_ptr().cast(), v)
        };
        store(&mut self.s[0], s0);
        store(&mut self.s[1], s1);
        store(&mut self.s[2], s2);
        store(&mut self.s[3], s3);
    }
}

/// The rest of a ziggurat draw whose fast test failed, from the fallback stream: the wedge
/// test, the tail beyond r for the base strip, and redraws until accepted (rand_distr's
/// `ziggurat` with its normal `zero_case`).
#[cold]
fn finish(fallback: &mut StreamRng, t: &Tables, mut bits: u64) -> f64 {
    loop {
        let i = (bits & 0xff) as usize;
        let u = signed_unit(bits);
        let x = u * t.x[i];
        if x.abs() < t.x[i + 1] {
            return x;
        }
        if i == 0 {
            return tail(fallback, u);
        }
        let wedge = t.f[i + 1] + (t.f[i] - t.f[i + 1]) * fallback.random::<f64>();
        if wedge < (-0.5 * x * x).exp() {
            return x;
        }
        bits = fallback.next_u64();
    }
}

/// A draw beyond r (Marsaglia's tail method), on the side of `u`.
fn tail(fallback: &mut StreamRng, u: f64) -> f64 {
    let (mut x, mut y) = (1.0f64, 0.0f64);
    while -2.0 * y < x * x {
        let a: f64 = fallback.sample(Open01);
        let b: f64 = fallback.sample(Open01);
        x = a.ln() / TAIL_START;
        y = b.ln();
    }
    if u < 0.0 {
        x - TAIL_START
    } else {
        TAIL_START - x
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
        // Fills of every length modulo LANES, so that partial groups are followed by more
        // fills (about 1% of the draws take the slow path, so both see many).
        let mut start = 0;
        for len in (1..=9).cycle() {
            if start + len > x.len() {
                break;
            }
            a.fill(&mut x[start..start + len]);
            b.fill_lanes(&mut y[start..start + len]);
            start += len;
        }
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
