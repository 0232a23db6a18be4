//! The target (SPEC section 1): a Bernoulli random finite set, absent or present with a
//! nearly-constant-velocity state `[x, vx, y, vy]`, appearing with the birth probability
//! and staying with the survival probability.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::{positive, probability, ConfigError};
use crate::geometry::Vec2;
use crate::normals::LaneNormals;

/// A target state `[x, vx, y, vy]`: metres and metres per second.
pub type State = nalgebra::Vector4<f64>;

/// The position part of a state.
#[inline]
pub fn position(state: &State) -> Vec2 {
    Vec2::new(state[0], state[2])
}

/// The velocity part of a state.
#[inline]
pub fn velocity(state: &State) -> Vec2 {
    Vec2::new(state[1], state[3])
}

/// Builds a state from a position and a velocity.
pub fn state(position: Vec2, velocity: Vec2) -> State {
    State::new(position.x, velocity.x, position.y, velocity.y)
}

/// Dynamics and the presence Markov chain of the target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetModel {
    /// T, the time between scans, seconds.
    pub scan_period_s: f64,
    /// q, the power spectral density of the white acceleration noise, m^2/s^3.
    pub process_noise: f64,
    /// p_b, the probability that an absent target appears at the next scan.
    pub birth_probability: f64,
    /// p_s, the probability that a present target is still present at the next scan.
    pub survival_probability: f64,
    /// q_0, the presence probability before the first scan.
    pub initial_presence: f64,
}

impl TargetModel {
    pub fn validate(&self) -> Result<(), ConfigError> {
        crate::config::positive_at_most(
            "scan_period_s",
            self.scan_period_s,
            crate::config::MAX_SCAN_PERIOD_S,
            "a day between pings",
        )?;
        positive("process_noise", self.process_noise)?;
        probability("birth_probability", self.birth_probability)?;
        probability("survival_probability", self.survival_probability)?;
        probability("initial_presence", self.initial_presence)?;
        Ok(())
    }

    /// The state transition F.
    pub fn transition(&self) -> nalgebra::Matrix4<f64> {
        let t = self.scan_period_s;
        nalgebra::Matrix4::new(
            1.0, t, 0.0, 0.0, //
            0.0, 1.0, 0.0, 0.0, //
            0.0, 0.0, 1.0, t, //
            0.0, 0.0, 0.0, 1.0,
        )
    }

    /// The process noise covariance Q.
    pub fn process_covariance(&self) -> nalgebra::Matrix4<f64> {
        let (a, b, c) = self.axis_covariance();
        nalgebra::Matrix4::new(
            a, b, 0.0, 0.0, //
            b, c, 0.0, 0.0, //
            0.0, 0.0, a, b, //
            0.0, 0.0, b, c,
        )
    }

    /// Per-axis Q entries: (q T^3/3, q T^2/2, q T).
    fn axis_covariance(&self) -> (f64, f64, f64) {
        let (t, q) = (self.scan_period_s, self.process_noise);
        (q * t.powi(3) / 3.0, q * t * t / 2.0, q * t)
    }

    /// The noise-free one-scan prediction F x.
    #[inline]
    pub fn propagate(&self, x: &State) -> State {
        let t = self.scan_period_s;
        State::new(x[0] + t * x[1], x[1], x[2] + t * x[3], x[3])
    }

    /// A sampler of F x + v with v ~ N(0, Q), its Cholesky factor computed once.
    pub fn sampler(&self) -> MotionSampler {
        self.jittered_sampler(0.0)
    }

    /// A sampler of F (x + e) + v with e ~ N(0, jitter^2 Q) and v ~ N(0, Q): the prediction of
    /// a particle that was jittered after resampling, drawn in one step as
    /// F x + N(0, Q + jitter^2 F Q F^T), which is the same distribution at half the draws.
    pub fn jittered_sampler(&self, jitter: f64) -> MotionSampler {
        let (a, b, c) = self.axis_covariance();
        let (t, j2) = (self.scan_period_s, jitter * jitter);
        // Per axis, F Q F^T = [[a + 2 b T + c T^2, b + c T], [b + c T, c]].
        let a = a + j2 * (a + 2.0 * b * t + c * t * t);
        let b = b + j2 * (b + c * t);
        let c = c * (1.0 + j2);
        let l11 = a.sqrt();
        let l21 = b / l11;
        let l22 = (c - l21 * l21).max(0.0).sqrt();
        MotionSampler {
            model: *self,
            noise: ProcessNoise { l11, l21, l22 },
        }
    }

    /// The presence probability one scan later: q- = p_b (1 - q) + p_s q.
    pub fn predict_presence(&self, q: f64) -> f64 {
        self.birth_probability * (1.0 - q) + self.survival_probability * q
    }

    /// The presence probability that the Markov chain tends to without data:
    /// p_b / (1 - p_s + p_b).
    pub fn stationary_presence(&self) -> f64 {
        let denominator = 1.0 - self.survival_probability + self.birth_probability;
        if denominator > 0.0 {
            self.birth_probability / denominator
        } else {
            self.initial_presence
        }
    }
}

/// Draws noisy one-scan predictions for the nearly-constant-velocity model.
#[derive(Debug, Clone, Copy)]
pub struct MotionSampler {
    model: TargetModel,
    noise: ProcessNoise,
}

/// States moved per batch of [`MotionSampler::sample_all`]: its draws (4 per state) fit in
/// 8 KiB on the stack.
const BATCH: usize = 256;

impl MotionSampler {
    #[inline]
    pub fn sample<R: Rng + ?Sized>(&self, x: &State, rng: &mut R) -> State {
        self.model.propagate(x) + self.noise.draw(rng)
    }

    /// F x + v for the four standard normal draws `n` of v (as [`ProcessNoise::apply`]
    /// takes them).
    #[inline]
    pub fn apply(&self, x: &State, n: &[f64; 4]) -> State {
        self.model.propagate(x) + self.noise.apply(n)
    }

    /// Moves every state of `states` one scan, F x + v with v ~ N(0, Q) as [`Self::sample`]
    /// draws it, but with the standard normals drawn a batch at a time by [`LaneNormals`]
    /// (four per state, in the order of [`ProcessNoise::apply`]), which is several times
    /// cheaper than one at a time through rand_distr.
    pub fn sample_all(&self, states: &mut [State], normals: &mut LaneNormals) {
        let mut draws = [0.0; 4 * BATCH];
        for batch in states.chunks_mut(BATCH) {
            let draws = &mut draws[..4 * batch.len()];
            normals.fill(draws);
            for (x, n) in batch.iter_mut().zip(draws.chunks_exact(4)) {
                *x = self.apply(x, &[n[0], n[1], n[2], n[3]]);
            }
        }
    }
}

/// Zero-mean Gaussian noise with the block structure of Q, drawn through its Cholesky factor.
#[derive(Debug, Clone, Copy)]
pub struct ProcessNoise {
    l11: f64,
    l21: f64,
    l22: f64,
}

impl ProcessNoise {
    #[inline]
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> State {
        let n: [f64; 4] = [
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        ];
        self.apply(&n)
    }

    /// The noise for four standard normal draws.
    #[inline]
    pub fn apply(&self, n: &[f64; 4]) -> State {
        State::new(
            self.l11 * n[0],
            self.l21 * n[0] + self.l22 * n[1],
            self.l11 * n[2],
            self.l21 * n[2] + self.l22 * n[3],
        )
    }
}

/// The target model of SPEC.md's proposals, for tests across the crate.
#[cfg(test)]
pub(crate) fn spec_proposal_model() -> TargetModel {
    TargetModel {
        scan_period_s: 60.0,
        process_noise: 5e-4,
        birth_probability: 0.01,
        survival_probability: 0.99,
        initial_presence: 0.5,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{stream, Purpose};

    fn model() -> TargetModel {
        spec_proposal_model()
    }

    /// Checks that `sampler` draws around F x with covariance `expected`, from 200k draws,
    /// one at a time and in batches.
    fn assert_sampled_covariance(
        m: &TargetModel,
        sampler: &MotionSampler,
        seed: u64,
        expected: nalgebra::Matrix4<f64>,
    ) {
        let mut rng = stream(seed, 0, Purpose::FilterPredict);
        let x = State::new(100.0, 1.0, -50.0, 0.5);
        let n = 200_000;
        let one_by_one: Vec<State> = (0..n).map(|_| sampler.sample(&x, &mut rng)).collect();
        let mut batched = vec![x; n];
        // Batches of uneven lengths, as the prediction's chunks end.
        let mut normals = LaneNormals::seed_from_u64(seed);
        for part in batched.chunks_mut(1_021) {
            sampler.sample_all(part, &mut normals);
        }
        let mean = m.propagate(&x);
        for draws in [one_by_one, batched] {
            let mut cov = nalgebra::Matrix4::zeros();
            for d in &draws {
                let d = d - mean;
                cov += d * d.transpose();
            }
            cov /= n as f64;
            for i in 0..4 {
                for j in 0..4 {
                    let scale = (expected[(i, i)] * expected[(j, j)]).sqrt();
                    // 200k samples: the standard error of a covariance entry is about
                    // scale * sqrt(2 / n) = 0.3% of scale; allow 2%.
                    assert!(
                        (cov[(i, j)] - expected[(i, j)]).abs() < 0.02 * scale,
                        "entry ({i},{j}): sampled {} vs {}",
                        cov[(i, j)],
                        expected[(i, j)]
                    );
                }
            }
        }
    }

    #[test]
    fn sampled_noise_has_the_covariance_q() {
        let m = model();
        assert_sampled_covariance(&m, &m.sampler(), 1, m.process_covariance());
    }

    #[test]
    fn jittered_sampler_adds_the_propagated_jitter_covariance() {
        let m = model();
        let jitter = 0.5;
        let (f, q) = (m.transition(), m.process_covariance());
        let expected = q + jitter * jitter * f * q * f.transpose();
        assert_sampled_covariance(&m, &m.jittered_sampler(jitter), 2, expected);
    }

    #[test]
    fn sample_all_depends_on_the_key_alone() {
        let sampler = model().jittered_sampler(0.3);
        // More than one batch, the last one partial.
        let states: Vec<State> = (0..600)
            .map(|i| State::new(i as f64, 0.5, -(i as f64), -0.25))
            .collect();
        let run = |key: u64| {
            let mut all = states.clone();
            sampler.sample_all(&mut all, &mut LaneNormals::seed_from_u64(key));
            all
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
        assert_ne!(run(3), states);
    }

    #[test]
    fn transition_matches_propagate() {
        let m = model();
        let x = State::new(1.0, 2.0, 3.0, -4.0);
        assert_eq!(m.transition() * x, m.propagate(&x));
    }

    #[test]
    fn presence_chain_reaches_its_stationary_value() {
        let m = TargetModel {
            birth_probability: 0.05,
            survival_probability: 0.9,
            ..model()
        };
        assert!((m.predict_presence(0.2) - (0.05 * 0.8 + 0.9 * 0.2)).abs() < 1e-15);
        let mut q = 0.9;
        for _ in 0..5000 {
            q = m.predict_presence(q);
        }
        // p_b / (1 - p_s + p_b) = 0.05 / 0.15.
        assert!((m.stationary_presence() - 1.0 / 3.0).abs() < 1e-12);
        assert!((q - m.stationary_presence()).abs() < 1e-12);
    }

    #[test]
    fn invalid_probability_names_the_field() {
        let mut m = model();
        m.survival_probability = 1.5;
        assert_eq!(m.validate().unwrap_err().field, "survival_probability");
    }
}
