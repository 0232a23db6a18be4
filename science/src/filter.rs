//! The Bernoulli particle filter (SPEC section 3): the presence probability of a single
//! target and its spatial density given presence, carried by weighted particles through
//! prediction with births, the multi-receiver update, and systematic resampling.
//!
//! Every random draw comes from a stream keyed by (seed, scan, purpose), so a replica fed
//! the same data produces the same bits, wherever it runs.
//!
//! **Threads.** With `filter.threads` above 1 every pass over the particles (the motion
//! draws and the area test, the likelihood, the normalisation with the moments, the
//! resampler) runs over chunks of [`CHUNK`] particles on that many threads. The chunks,
//! not the threads, are the unit: each chunk's motion draws come from its own stream,
//! seeded from the scan's prediction stream; each sum over particles is a sum per chunk,
//! and the chunks' sums are added in chunk order on the calling thread; the resampler
//! gives each chunk the systematic draws that fall within its weight and its own range of
//! the output. So the posterior is the same bits for any number of threads (threads = 1
//! runs the same chunks one after the other). Only the births, the chunks' sums, the closing
//! up of the kept particles and the rare weighting in log space stay on the calling thread.
//!
//! **The surveillance area is the target's support.** SPEC section 1's Bernoulli model is
//! read with a state-dependent survival: p_s(x) = p_s inside the area and 0 outside, so a
//! target that leaves the area is no longer "present" (it is not the target being searched
//! for), and q- = p_b (1 - q) + p_s q S, where S is the predicted share of the density still
//! inside. The birth density of SPEC section 3 (the previous scan's contacts inverted onto
//! their bistatic ellipses, plus a uniform part) is truncated to the area and renormalised:
//! births that land outside are dropped and the others share p_b (1 - q), so a contact
//! whose ellipse misses the area gives no birth. Should no draw land inside at all (no
//! uniform part, and every contact's ellipse outside or missed by chance), the births are
//! drawn uniformly over the area instead: a target must still be able to appear. Without this, mass pushed out of the area
//! by the motion model or born on far ellipses would sit where P_D is about 0, where no
//! missed detection ever takes it away, and the reported presence would be mostly that of
//! a target outside the area. The planner's prediction ([`crate::planner`]) uses the same
//! support, and out-of-sequence re-runs repeat these same steps.

use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::Matrix4;
use rand::{Rng, RngCore};
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{non_negative, positive, probability, ConfigError};
use crate::detection::{sanitized_probability, DetectionModel, SourceLegs};
use crate::geometry::{Area, Vec2};
use crate::normals::LaneNormals;
use crate::rng::{stream, Purpose, StreamRng};
use crate::sensor::{
    ArrayKind, Contact, ContactLikelihood, Receiver, SensorModel, Side, LIKELIHOOD_BLOCK,
};
use crate::target::{position, state, MotionSampler, State, TargetModel};

/// Settings of the particle machinery (the models themselves are in [`TargetModel`] and
/// [`SensorModel`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterConfig {
    /// N, particles kept after resampling.
    pub particles: usize,
    /// B, birth particles added at every prediction.
    pub births: usize,
    /// Share of the births drawn uniformly over the surveillance area when the previous
    /// scan had contacts (with none, every birth is uniform).
    pub uniform_birth_fraction: f64,
    /// Standard deviation of each velocity component of a birth or initial particle, m/s.
    pub birth_velocity_std_mps: f64,
    /// Regularising jitter of the resampled particles, as a multiple of one scan's process
    /// noise: jitter ~ N(0, jitter^2 Q). Scaled by Q, not by the posterior covariance, so that
    /// the two modes of a line array's ambiguity are never smeared into each other. It is
    /// drawn together with the next prediction's process noise (the same distribution, half
    /// the draws), so the resampled set itself holds exact copies.
    pub resample_jitter: f64,
    /// Contacts farther than this many standard deviations from a particle's predicted
    /// measurement are skipped in the likelihood (their term is below exp(-gate^2/2)).
    pub gate_sigmas: f64,
    /// Threads the particles are split over (see the module's docs): the same posterior,
    /// bit for bit, for any number. 1 (the default) keeps the filter on the calling thread.
    #[serde(default = "one_thread")]
    pub threads: usize,
}

fn one_thread() -> usize {
    1
}

/// The most threads a filter takes: far more than the particles of one scan can use.
pub const MAX_FILTER_THREADS: usize = 256;

/// Particles per chunk of the parallel passes, whatever the number of threads: small
/// enough to share 10,000 particles fairly between a few threads, large enough that a
/// chunk's own random stream and its scheduling cost nothing against its work.
pub const CHUNK: usize = 1024;

impl FilterConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.particles == 0 {
            return Err(ConfigError::new("particles", "must be at least 1"));
        }
        probability("uniform_birth_fraction", self.uniform_birth_fraction)?;
        non_negative("birth_velocity_std_mps", self.birth_velocity_std_mps)?;
        non_negative("resample_jitter", self.resample_jitter)?;
        positive("gate_sigmas", self.gate_sigmas)?;
        if !(1..=MAX_FILTER_THREADS).contains(&self.threads) {
            return Err(ConfigError::new(
                "threads",
                format!("must be 1 to {MAX_FILTER_THREADS}, got {}", self.threads),
            ));
        }
        if self.gate_sigmas < 3.0 {
            return Err(ConfigError::new(
                "gate_sigmas",
                format!(
                    "must be at least 3 to keep the likelihood faithful, got {}",
                    self.gate_sigmas
                ),
            ));
        }
        Ok(())
    }
}

/// One receiver's data at one scan: where it was, which source pinged, what it heard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReceiverScan {
    pub receiver: Receiver,
    pub source: Vec2,
    pub contacts: Vec<Contact>,
}

/// The filter's output at one scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanEstimate {
    pub scan: u64,
    /// q_k, the posterior probability that the target is present.
    pub presence: f64,
    /// q-, the predicted presence before this scan's data.
    pub predicted_presence: f64,
    /// Posterior mean of the state given presence.
    pub mean: State,
    /// Posterior covariance of the state given presence.
    pub covariance: Matrix4<f64>,
    /// 1 / sum w^2 after the update, before resampling, out of N + B particles.
    pub effective_sample_size: f64,
    /// ln I, the log of the measurement likelihood ratio of presence against absence.
    pub log_likelihood_ratio: f64,
    /// The posterior weight (given presence) of particles outside the surveillance area: 0,
    /// since the area is the target's support; recorded so that a regression shows.
    pub mass_outside_area: f64,
}

impl ScanEstimate {
    pub fn mean_position(&self) -> Vec2 {
        position(&self.mean)
    }
}

/// A borrowed view of a posterior: presence and the weighted particles given presence.
#[derive(Debug, Clone, Copy)]
pub struct Posterior<'a> {
    pub presence: f64,
    pub particles: &'a [State],
    /// Normalised.
    pub weights: &'a [f64],
}

/// The Bernoulli particle filter of one replica.
#[derive(Debug, Clone)]
pub struct BernoulliFilter {
    target: TargetModel,
    sensor: SensorModel,
    config: FilterConfig,
    area: Area,
    seed: u64,
    /// Births and never-resampled particles move with `motion`; resampled ones with
    /// `jittered_motion`, which carries the resampling jitter.
    motion: MotionSampler,
    jittered_motion: MotionSampler,
    resampled: bool,
    presence: f64,
    particles: Vec<State>,
    weights: Vec<f64>,
    /// The data of the last processed scan, from which the next births are drawn.
    previous: Vec<ReceiverScan>,
    /// Per-particle likelihood ratio of the last update, kept to avoid reallocating.
    ratio: Vec<ScaledRatio>,
    /// The resampler's output buffer, swapped with `particles`: a fresh allocation of this
    /// size every scan costs page faults that showed in the profile.
    resampled_buffer: Vec<State>,
    /// The chunks' sums of the weights, left by the update for the resampler that follows
    /// it (the same sums, in the same order, that the resampler would take again): `None`
    /// once anything else has touched the weights.
    chunk_weights: Option<Vec<f64>>,
}

/// What a replica's filter holds between scans, all of it: with the run's seed (every draw
/// is keyed by (seed, scan, purpose), so the generators have no other state) a filter
/// restored from it goes on bit for bit as the one it was taken from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterState {
    pub presence: f64,
    /// Whether the particles have been resampled (they then move with the jitter).
    pub resampled: bool,
    pub particles: Vec<State>,
    pub weights: Vec<f64>,
    /// The data of the last processed scan, from which the next births are drawn.
    pub previous: Vec<ReceiverScan>,
}

/// How the config pieces failed validation, with the table they belong to.
fn validated(
    target: &TargetModel,
    sensor: &SensorModel,
    config: &FilterConfig,
    area: &Area,
) -> Result<(), ConfigError> {
    target.validate().map_err(|e| e.within("target"))?;
    sensor.validate().map_err(|e| e.within("sensor"))?;
    config.validate().map_err(|e| e.within("filter"))?;
    area.validate().map_err(|e| e.within("area"))?;
    Ok(())
}

impl BernoulliFilter {
    /// A filter whose initial density is uniform over `area` with presence q_0.
    pub fn new(
        target: TargetModel,
        sensor: SensorModel,
        config: FilterConfig,
        area: Area,
        seed: u64,
    ) -> Result<Self, ConfigError> {
        validated(&target, &sensor, &config, &area)?;
        let mut rng = stream(seed, 0, Purpose::FilterInit);
        let particles = (0..config.particles)
            .map(|_| {
                state(
                    area.sample_uniform(&mut rng),
                    birth_velocity(&config, &mut rng),
                )
            })
            .collect();
        Ok(Self::assemble(
            target, sensor, config, area, seed, particles,
        ))
    }

    /// A filter that starts from the given particles (equally weighted, all inside `area`)
    /// and q_0.
    pub fn from_particles(
        target: TargetModel,
        sensor: SensorModel,
        config: FilterConfig,
        area: Area,
        seed: u64,
        particles: Vec<State>,
    ) -> Result<Self, ConfigError> {
        validated(&target, &sensor, &config, &area)?;
        if particles.is_empty() {
            return Err(ConfigError::new(
                "filter.particles",
                "the initial particle set is empty",
            ));
        }
        if let Some(i) = particles.iter().position(|x| !area.contains(position(x))) {
            return Err(ConfigError::new(
                format!("filter.particles[{i}]"),
                "lies outside the area, the target's support",
            ));
        }
        Ok(Self::assemble(
            target, sensor, config, area, seed, particles,
        ))
    }

    fn assemble(
        target: TargetModel,
        sensor: SensorModel,
        config: FilterConfig,
        area: Area,
        seed: u64,
        particles: Vec<State>,
    ) -> Self {
        let n = particles.len();
        Self {
            motion: target.sampler(),
            jittered_motion: target.jittered_sampler(config.resample_jitter),
            resampled: false,
            presence: target.initial_presence,
            target,
            sensor,
            config,
            area,
            seed,
            particles,
            weights: vec![1.0 / n as f64; n],
            previous: Vec::new(),
            ratio: Vec::new(),
            resampled_buffer: Vec::new(),
            chunk_weights: None,
        }
    }

    /// Everything that decides the next scans' outcome ([`FilterState`]).
    pub fn state(&self) -> FilterState {
        FilterState {
            presence: self.presence,
            resampled: self.resampled,
            particles: self.particles.clone(),
            weights: self.weights.clone(),
            previous: self.previous.clone(),
        }
    }

    /// This filter (its models, configuration and seed) holding `state` instead: refused,
    /// naming the field, if the state could not come from a filter of this run (empty or
    /// mismatched particles and weights, a presence outside [0, 1], a number not finite).
    pub fn restored(&self, state: FilterState) -> Result<Self, ConfigError> {
        if !(0.0..=1.0).contains(&state.presence) {
            return Err(ConfigError::new("presence", "outside [0, 1]"));
        }
        if state.particles.is_empty() || state.particles.len() != state.weights.len() {
            return Err(ConfigError::new(
                "particles",
                format!(
                    "{} particles and {} weights",
                    state.particles.len(),
                    state.weights.len()
                ),
            ));
        }
        if let Some(i) = state
            .particles
            .iter()
            .position(|x| !x.iter().all(|v| v.is_finite()))
        {
            return Err(ConfigError::new(format!("particles[{i}]"), "not finite"));
        }
        if let Some(i) = state
            .weights
            .iter()
            .position(|w| !(w.is_finite() && *w >= 0.0))
        {
            return Err(ConfigError::new(format!("weights[{i}]"), "not a weight"));
        }
        let mut filter = self.clone();
        filter.presence = state.presence;
        filter.resampled = state.resampled;
        filter.particles = state.particles;
        filter.weights = state.weights;
        filter.previous = state.previous;
        // The update's chunk sums were of this filter's weights, not the state's.
        filter.chunk_weights = None;
        Ok(filter)
    }

    pub fn presence(&self) -> f64 {
        self.presence
    }

    pub fn particles(&self) -> &[State] {
        &self.particles
    }

    /// Normalised weights of the particles given presence.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    pub fn posterior(&self) -> Posterior<'_> {
        Posterior {
            presence: self.presence,
            particles: &self.particles,
            weights: &self.weights,
        }
    }

    pub fn target_model(&self) -> &TargetModel {
        &self.target
    }

    pub fn sensor_model(&self) -> &SensorModel {
        &self.sensor
    }

    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// One full scan: predict (with births from the previous scan's contacts), update with
    /// every receiver's contacts of `scan`, resample.
    pub fn step<D: DetectionModel + ?Sized>(
        &mut self,
        scan: u64,
        data: &[ReceiverScan],
        detection: &D,
    ) -> ScanEstimate {
        // With threads, the whole scan runs on one of the pool's threads: each pass then
        // hands its chunks to the pool from inside it, rather than this thread queueing
        // every pass from outside and sleeping until it is done (a wake-up per pass).
        on_pool(self.config.threads, || {
            let predicted_presence = self.predict(scan);
            let estimate = self.update(scan, predicted_presence, data, detection);
            self.resample(scan);
            self.previous.clear();
            self.previous.extend_from_slice(data);
            estimate
        })
    }

    /// Step 1, with the surveillance area as the target's support: survivors move with the
    /// motion model, and one that leaves the area does not survive (p_s(x) = 0 outside), so
    /// q- = p_b (1 - q) + p_s q S with S the share of the density still inside. Survivors keep
    /// weight p_s q w_i; the B births, drawn from the birth density truncated to the area,
    /// share p_b (1 - q). Returns q-.
    pub fn predict(&mut self, scan: u64) -> f64 {
        self.chunk_weights = None;
        let q = self.presence;
        let motion = if self.resampled {
            self.jittered_motion
        } else {
            self.motion
        };
        // One stream per chunk, seeded from successive draws of the scan's prediction
        // stream: the draws of a particle depend on its chunk, not on the thread count.
        let mut rng = stream(self.seed, scan, Purpose::FilterPredict);
        let keys: Vec<u64> = (0..self.particles.len().div_ceil(CHUNK))
            .map(|_| rng.next_u64())
            .collect();
        // Each chunk moves its particles and keeps, packed at its front, those still
        // inside; the chunks' kept runs are then closed up in order.
        let area = self.area;
        let jobs = self
            .particles
            .chunks_mut(CHUNK)
            .zip(self.weights.chunks_mut(CHUNK))
            .collect();
        let moved = map_chunks(self.config.threads, jobs, |c, (xs, ws)| {
            motion.sample_all(xs, &mut LaneNormals::seed_from_u64(keys[c]));
            let mut kept = ChunkKept::default();
            for i in 0..xs.len() {
                let x = xs[i];
                let w = ws[i];
                kept.before += w;
                if area.contains(position(&x)) {
                    xs[kept.count] = x;
                    ws[kept.count] = w;
                    kept.inside += w;
                    kept.count += 1;
                }
            }
            kept
        });
        let (mut total_before, mut inside, mut packed) = (0.0, 0.0, 0);
        for (c, kept) in moved.iter().enumerate() {
            total_before += kept.before;
            inside += kept.inside;
            let from = c * CHUNK;
            if from != packed {
                self.particles.copy_within(from..from + kept.count, packed);
                self.weights.copy_within(from..from + kept.count, packed);
            }
            packed += kept.count;
        }
        self.particles.truncate(packed);
        self.weights.truncate(packed);
        let staying = if total_before > 0.0 {
            inside / total_before
        } else {
            0.0
        };
        let survivor_mass = self.target.survival_probability * q * staying;
        let predicted = (self.target.birth_probability * (1.0 - q) + survivor_mass).clamp(0.0, 1.0);
        let mut births = if self.config.births > 0 {
            self.draw_births(scan)
        } else {
            Vec::new()
        };
        if self.config.births > 0 && births.is_empty() {
            // No draw of the birth density landed inside (no uniform part, every contact's
            // ellipse outside): a target can still appear, anywhere in the area.
            births = self.uniform_states(scan, self.config.births);
        }
        // Births carry p_b (1 - q) when there are any; without them the survivors carry the
        // whole density, as they would with a birth density equal to theirs.
        let birth_mass = if births.is_empty() {
            0.0
        } else {
            self.target.birth_probability * (1.0 - q)
        };
        let total = survivor_mass + birth_mass;
        if self.particles.is_empty() && births.is_empty() {
            // Nothing left inside to carry a density (every survivor left, and there are
            // no births): start again from the prior, uniform over the area.
            let n = self.config.particles;
            self.particles = self.uniform_states(scan, n);
            self.weights = vec![1.0 / n as f64; n];
            return predicted;
        }
        let (survivor_share, birth_share) = if total > 0.0 && !self.particles.is_empty() {
            (survivor_mass / total, birth_mass / total)
        } else if births.is_empty() {
            (1.0, 0.0)
        } else {
            // No survivor left (or none had mass): the births are the density.
            (0.0, 1.0)
        };
        let survivor_scale = if inside > 0.0 {
            survivor_share / inside
        } else {
            0.0
        };
        for w in &mut self.weights {
            *w *= survivor_scale;
        }
        if !births.is_empty() {
            let w = birth_share / births.len() as f64;
            self.particles.extend(births);
            self.weights.resize(self.particles.len(), w);
        }
        predicted
    }

    /// `count` states uniform over the area with birth velocities, from the stream kept for
    /// the cases where nothing else can carry the density.
    fn uniform_states(&self, scan: u64, count: usize) -> Vec<State> {
        let mut rng = stream(self.seed, scan, Purpose::FilterRefill);
        (0..count)
            .map(|_| {
                state(
                    self.area.sample_uniform(&mut rng),
                    birth_velocity(&self.config, &mut rng),
                )
            })
            .collect()
    }

    /// The birth particles of `scan`: drawn at the previous scan from its contacts (both
    /// sides of a line array) or uniformly over the area, then moved one scan. The birth
    /// density is truncated to the area: draws that land outside it are dropped, which
    /// leaves the kept ones equally weighted samples of the truncated, renormalised density
    /// (a contact whose ellipse misses the area gives no birth at all; see the module docs
    /// for when no draw lands inside).
    fn draw_births(&self, scan: u64) -> Vec<State> {
        let mut rng = stream(self.seed, scan, Purpose::FilterBirth);
        let sources: Vec<(&ReceiverScan, &Contact)> = self
            .previous
            .iter()
            .flat_map(|d| d.contacts.iter().map(move |c| (d, c)))
            .collect();
        let births = self.config.births;
        let uniform = if sources.is_empty() {
            births
        } else {
            (births as f64 * self.config.uniform_birth_fraction).round() as usize
        };
        let noise = &self.sensor.noise;
        // Every birth's eight normal draws (the contact's range and bearing noise, the
        // velocity, the move) are drawn in one batch, in that order per birth, from lanes
        // keyed by the scan's birth stream; the sides and the uniform places come from the
        // stream itself.
        let mut normals = vec![0.0; 8 * births];
        LaneNormals::seed_from_u64(rng.next_u64()).fill(&mut normals);
        let velocity_std = self.config.birth_velocity_std_mps;
        // The contact of birth i is sources[i mod |sources|], taken by a wrapping index
        // rather than a division per birth.
        let mut born = Vec::with_capacity(births);
        let mut next_source = 0;
        for (i, n) in normals.chunks_exact(8).enumerate() {
            let place = if i < births - uniform {
                let (data, contact) = sources[next_source];
                next_source += 1;
                if next_source == sources.len() {
                    next_source = 0;
                }
                let sampled = Contact {
                    range_m: contact.range_m + noise.sigma_range_m * n[0],
                    bearing_rad: contact.bearing_rad + noise.sigma_bearing_rad() * n[1],
                };
                let side = match data.receiver.kind {
                    ArrayKind::TowedLine if rng.random::<bool>() => Side::Starboard,
                    _ => Side::Port,
                };
                // None when there is no ellipse for this draw (a range inside the direct
                // path): no birth.
                data.receiver.invert(&sampled, side, data.source)
            } else {
                Some(self.area.sample_uniform(&mut rng))
            };
            let Some(place) = place.filter(|p| self.area.contains(*p)) else {
                continue;
            };
            let x = state(place, Vec2::new(velocity_std * n[2], velocity_std * n[3]));
            let moved = self.motion.apply(&x, &[n[4], n[5], n[6], n[7]]);
            if self.area.contains(position(&moved)) {
                born.push(moved);
            }
        }
        born
    }

    /// Step 2: l(x) = prod_s [1 - P_D,s(x) + P_D,s(x) sum_j f_t(z_sj | x) / (lambda c)],
    /// I = sum_i w_i l(x_i), q = q- I / (1 - q- + q- I), w_i <- w_i l(x_i) / I.
    pub fn update<D: DetectionModel + ?Sized>(
        &mut self,
        scan: u64,
        predicted_presence: f64,
        data: &[ReceiverScan],
        detection: &D,
    ) -> ScanEstimate {
        let terms = contact_terms(
            data,
            &self.sensor,
            self.config.gate_sigmas,
            detection.blanking_m(),
        );
        // Every chunk's pass writes all of its ratios, so the buffer keeps last scan's values
        // and only a longer cloud's new tail is written here: a pass over all the ratios on
        // one thread fewer (with threads, a tenth of a scan at 100,000 particles).
        self.ratio.resize(
            self.particles.len(),
            ScaledRatio {
                product: 1.0,
                log_scale: 0.0,
            },
        );
        let threads = self.config.threads;
        let jobs = self
            .ratio
            .chunks_mut(CHUNK)
            .zip(self.particles.chunks(CHUNK).zip(self.weights.chunks(CHUNK)))
            .collect();
        let likelihoods = map_chunks(threads, jobs, |_, (ratios, (xs, ws))| {
            chunk_likelihood_ratios(xs, ws, data, &terms, detection, ratios)
        });
        // Sums over particles are taken per chunk and added in chunk order: the same bits
        // for any number of threads.
        let prior_total: f64 = likelihoods.iter().map(|l| l.prior).sum();
        let needs_logs = likelihoods.iter().any(|l| l.needs_logs);

        // I is taken relative to the predicted weights' own total, so that data carrying no
        // information (l = 1 everywhere) give I = 1 exactly, not 1 plus rounding.
        let (log_integral, total, scaling) = if needs_logs {
            // Some l(x) left the range where plain products are safe: weigh in log space,
            // relative to the largest (rare, so on the calling thread).
            let max_log = self
                .ratio
                .iter()
                .map(ScaledRatio::ln)
                .fold(f64::NEG_INFINITY, f64::max);
            let mut scaled = 0.0;
            if max_log > f64::NEG_INFINITY {
                for (w, r) in self.weights.iter_mut().zip(&self.ratio) {
                    *w *= (r.ln() - max_log).exp();
                    scaled += *w;
                }
            }
            let log_integral = if scaled > 0.0 {
                (scaled / prior_total).ln() + max_log
            } else {
                f64::NEG_INFINITY
            };
            (log_integral, scaled, Scaling::Plain)
        } else {
            // Every l(x) is within [1e-200, 1e200] and the heaviest weights are at least
            // 1 / (N + B), so the plain products can neither overflow nor lose the total to
            // underflow, and no logarithm is needed. The weights take their product in the
            // normalising pass below.
            let total: f64 = likelihoods.iter().map(|l| l.posterior).sum();
            let log_integral = if total > 0.0 {
                (total / prior_total).ln()
            } else {
                f64::NEG_INFINITY
            };
            (log_integral, total, Scaling::Product)
        };
        let (scaling, factor) = if log_integral > f64::NEG_INFINITY && total > 0.0 {
            (scaling, 1.0 / total)
        } else {
            // The data rule out every particle: presence goes to 0, and the spatial density
            // (which then carries no weight into the next prediction) is reset to uniform.
            (Scaling::Uniform, 1.0 / self.weights.len() as f64)
        };
        self.presence = posterior_presence(predicted_presence, log_integral);

        let jobs = self
            .weights
            .chunks_mut(CHUNK)
            .zip(self.particles.chunks(CHUNK).zip(self.ratio.chunks(CHUNK)))
            .collect();
        let area = self.area;
        let firsts = map_chunks(threads, jobs, |_, (ws, (xs, ratios))| {
            let mut sums = ChunkFirstMoments::default();
            for ((w, x), r) in ws.iter_mut().zip(xs).zip(ratios) {
                *w = match scaling {
                    Scaling::Product => *w * r.product * factor,
                    Scaling::Plain => *w * factor,
                    Scaling::Uniform => factor,
                };
                sums.add(x, *w);
                if !area.contains(position(x)) {
                    sums.outside += *w;
                }
            }
            sums
        });
        let (mean, covariance, first) =
            moments_from_chunks(threads, &self.particles, &self.weights, &firsts);
        self.chunk_weights = Some(firsts.iter().map(|f| f.weight).collect());
        ScanEstimate {
            scan,
            presence: self.presence,
            predicted_presence,
            mean,
            covariance,
            effective_sample_size: 1.0 / first.squares,
            log_likelihood_ratio: log_integral,
            mass_outside_area: first.outside,
        }
    }

    /// Step 3: systematic resampling back to N equally weighted particles. The regularising
    /// jitter is drawn with the next prediction.
    ///
    /// Draw k sits at u_k = (k + u) / N on the weights' cumulative sum. The chunks' weight
    /// sums, added in chunk order, say which draws fall in which chunk, and each chunk then
    /// places its own draws into its own range of the output: the same bits for any number
    /// of threads, with no pass over all the particles on one thread.
    pub fn resample(&mut self, scan: u64) {
        let n = self.config.particles;
        let threads = self.config.threads;
        let mut rng = stream(self.seed, scan, Purpose::FilterResample);
        let step = 1.0 / n as f64;
        let offset = rng.random::<f64>();
        // The update's sums when it came just before (each chunk's weights added in order
        // from 0, as here): a pass over the weights fewer.
        let chunks = self.weights.len().div_ceil(CHUNK);
        let sums = match self.chunk_weights.take() {
            Some(sums) if sums.len() == chunks => sums,
            _ => map_chunks(threads, self.weights.chunks(CHUNK).collect(), |_, ws| {
                ws.iter().fold(0.0, |total, w| total + w)
            }),
        };
        // Chunk c takes the draws from the first at or past the weight before it, up to
        // the next chunk's first (the last chunk takes every draw left).
        let mut prefixes = Vec::with_capacity(sums.len());
        let mut starts = Vec::with_capacity(sums.len() + 1);
        let mut prefix = 0.0;
        for s in &sums {
            prefixes.push(prefix);
            starts.push((prefix * n as f64 - offset).ceil().clamp(0.0, n as f64) as usize);
            prefix += s;
        }
        starts.push(n);
        let mut chosen = std::mem::take(&mut self.resampled_buffer);
        // Usually a truncation: the buffer holds the previous scan's N + B particles.
        chosen.resize(n, State::zeros());
        let mut outputs = Vec::with_capacity(sums.len());
        let mut rest = chosen.as_mut_slice();
        for c in 0..sums.len() {
            let (head, tail) = rest.split_at_mut(starts[c + 1] - starts[c]);
            outputs.push(head);
            rest = tail;
        }
        let jobs = outputs
            .into_iter()
            .zip(self.particles.chunks(CHUNK).zip(self.weights.chunks(CHUNK)))
            .collect();
        map_chunks(threads, jobs, |c, (out, (xs, ws))| {
            let draws = SystematicDraws { offset, step, n };
            draws.place(prefixes[c], starts[c], xs, ws, out);
        });
        self.resampled_buffer = std::mem::replace(&mut self.particles, chosen);
        // Equal weights, set chunk by chunk on the threads (the buffer holds N + B, so the
        // resize is usually a truncation).
        self.weights.resize(n, step);
        map_chunks(
            threads,
            self.weights.chunks_mut(CHUNK).collect(),
            |_, ws| ws.fill(step),
        );
        self.resampled = true;
    }
}

/// The systematic resampler's draws u_k = (k + offset) step, k = 0..n, on the weights'
/// cumulative sum.
#[derive(Debug, Clone, Copy)]
struct SystematicDraws {
    offset: f64,
    step: f64,
    n: usize,
}

impl SystematicDraws {
    #[inline]
    fn threshold(&self, k: usize) -> f64 {
        // Through i64, whose conversion is one instruction (usize's is several without
        // AVX-512): the same value for any k below 2^63.
        (k as i64 as f64 + self.offset) * self.step
    }

    /// How many of the draws first..first + m have u_k <= c (the draws increase with k, so
    /// they are the first ones): a guess from c / step, which the rounding of u_k and of
    /// the guess leave off by at most one for any n below about 10^15, checked and moved
    /// by the draws' own formula; a guess still off falls back to a search, so the count
    /// is exact whatever the rounding.
    #[inline]
    fn at_or_below(&self, c: f64, first: usize, m: usize) -> usize {
        let end = first + m;
        let guess = (c * self.n as f64 - self.offset + 1.0).clamp(first as f64, end as f64);
        let mut count = guess as i64 as usize;
        // Each branch checks the one bound it has not already shown.
        if count < end && self.threshold(count) <= c {
            count += 1;
            if count < end && self.threshold(count) <= c {
                return self.at_or_below_by_search(c, first, m);
            }
        } else if count > first && self.threshold(count - 1) > c {
            count -= 1;
            if count > first && self.threshold(count - 1) > c {
                return self.at_or_below_by_search(c, first, m);
            }
        }
        count - first
    }

    /// How many of the draws first..first + m have u_k <= c, by bisection over the draws.
    #[cold]
    #[inline(never)]
    fn at_or_below_by_search(&self, c: f64, first: usize, m: usize) -> usize {
        let (mut below, mut above) = (first, first + m);
        while below < above {
            let mid = below + (above - below) / 2;
            if self.threshold(mid) <= c {
                below = mid + 1;
            } else {
                above = mid;
            }
        }
        below - first
    }

    /// Places the draws first..first + out.len() among one chunk's particles `xs` (weights
    /// `ws`, the weight before them `prefix`): draw k takes the first particle whose
    /// cumulative weight reaches u_k, or the chunk's last. Without the sequential merge of
    /// draws and particles (a branch per step that the CPU cannot predict): the running
    /// sum gives each particle i the count E_i of the chunk's draws at or below its
    /// cumulative weight; slot E_(i-1) (E_(-1) = 0) is marked with i, in order so that the
    /// last mark wins, and the slots' marks' running maximum is then each slot's source
    /// (the sources increase along the slots). The same choice, bit for bit, as the
    /// sequential merge ([`Self::place_by_merge`], the test's reference).
    fn place(&self, prefix: f64, first: usize, xs: &[State], ws: &[f64], out: &mut [State]) {
        let m = out.len();
        debug_assert_eq!(xs.len(), ws.len());
        // One slot more, for the marks of particles after the chunk's last draw.
        let mut marks = vec![0u32; m + 1];
        self.mark(prefix, first, ws, &mut marks);
        let mut source = 0;
        for (slot, &mark) in out.iter_mut().zip(&marks) {
            source = source.max(mark as usize);
            *slot = xs[source];
        }
    }

    /// The marks of [`Self::place`]: slot E_(i-1) of `marks` (m + 1 slots for m draws) is
    /// set to i for each particle i in order, E_i being the count of the draws first..
    /// first + m at or below the particle's cumulative weight (the last particle's is m).
    fn mark(&self, prefix: f64, first: usize, ws: &[f64], marks: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.mark_avx2(prefix, first, ws, marks) };
            return;
        }
        self.mark_from(0, prefix, 0, first, ws, marks);
    }

    /// [`Self::mark`] from particle `from` on, the weight before it being `cumulative` and
    /// the count of the particle before it `before`, one particle at a time.
    #[inline(always)]
    fn mark_from(
        &self,
        from: usize,
        mut cumulative: f64,
        mut before: usize,
        first: usize,
        ws: &[f64],
        marks: &mut [u32],
    ) {
        let m = marks.len() - 1;
        let last = ws.len() - 1;
        for (i, &w) in ws.iter().enumerate().skip(from) {
            marks[before] = i as u32;
            cumulative += w;
            before = if i == last {
                m
            } else {
                self.at_or_below(cumulative, first, m)
            };
        }
    }

    /// [`Self::mark`] with the counts of four particles at a time in AVX registers: the
    /// running sum is still taken particle by particle (the same additions in the same
    /// order), and then the guess, its clamp, and the checks of the draws on either side of
    /// it run on four lanes, each operation the one [`Self::at_or_below`] does, lane by lane
    /// (IEEE arithmetic, no fused multiply-add, a truncation where it converts to an integer
    /// and back), so a guess that passes both checks is its count. Four lanes of which any
    /// guess fails a check, or any sum is a NaN, are counted by [`Self::at_or_below`]
    /// itself.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn mark_avx2(&self, prefix: f64, first: usize, ws: &[f64], marks: &mut [u32]) {
        use std::arch::x86_64::*;

        const L: usize = 4;
        let m = marks.len() - 1;
        let last = ws.len() - 1;
        if first + m > i32::MAX as usize {
            // Past the lanes' 32-bit conversion of the counts (never in practice).
            self.mark_from(0, prefix, 0, first, ws, marks);
            return;
        }
        let n = _mm256_set1_pd(self.n as f64);
        let offset = _mm256_set1_pd(self.offset);
        let step = _mm256_set1_pd(self.step);
        let one = _mm256_set1_pd(1.0);
        let (low, high) = (
            _mm256_set1_pd(first as f64),
            _mm256_set1_pd((first + m) as f64),
        );
        let threshold = |k: __m256d| _mm256_mul_pd(_mm256_add_pd(k, offset), step);
        let mut cumulative = prefix;
        let mut before = 0;
        let mut i = 0;
        // Whole blocks of particles before the last, whose count is m whatever its sum.
        while i + L <= last {
            let w: &[f64; L] = ws[i..i + L].try_into().expect("a whole block");
            let s0 = cumulative + w[0];
            let s1 = s0 + w[1];
            let s2 = s1 + w[2];
            let s3 = s2 + w[3];
            cumulative = s3;
            let sums = [s0, s1, s2, s3];
            // From registers: four stores read back as one vector would wait on the stores.
            let c = _mm256_set_pd(s3, s2, s1, s0);
            let guess = _mm256_add_pd(_mm256_sub_pd(_mm256_mul_pd(c, n), offset), one);
            let clamped = _mm256_min_pd(_mm256_max_pd(guess, low), high);
            let count = _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(clamped);
            // The guess is the count unless rounding put a draw on its wrong side, which
            // the draws on either side of it tell (rare: those four are counted again).
            let up = _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_LT_OQ>(count, high),
                _mm256_cmp_pd::<_CMP_LE_OQ>(threshold(count), c),
            );
            let down = _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GT_OQ>(count, low),
                _mm256_cmp_pd::<_CMP_GT_OQ>(threshold(_mm256_sub_pd(count, one)), c),
            );
            let nan = _mm256_cmp_pd::<_CMP_UNORD_Q>(c, c);
            let unsure = _mm256_or_pd(_mm256_or_pd(up, down), nan);
            if _mm256_movemask_pd(unsure) == 0 {
                // Exact integers in [first, first + m], below 2^31: truncation is exact.
                let mut counts = [0i32; L];
                // SAFETY: `counts` has L elements of 32 bits.
                unsafe { _mm_storeu_si128(counts.as_mut_ptr().cast(), _mm256_cvttpd_epi32(count)) };
                for (l, &count) in counts.iter().enumerate() {
                    marks[before] = (i + l) as u32;
                    before = count as usize - first;
                }
            } else {
                for (l, &sum) in sums.iter().enumerate() {
                    marks[before] = (i + l) as u32;
                    before = self.at_or_below(sum, first, m);
                }
            }
            i += L;
        }
        self.mark_from(i, cumulative, before, first, ws, marks);
    }

    /// The sequential merge that [`Self::place`] replaces, kept as its reference.
    #[cfg(test)]
    fn place_by_merge(
        &self,
        prefix: f64,
        first: usize,
        xs: &[State],
        ws: &[f64],
        out: &mut [State],
    ) {
        let mut cumulative = prefix;
        let mut source = 0usize;
        let last = xs.len() - 1;
        for (k, slot) in (first..).zip(out.iter_mut()) {
            let threshold = self.threshold(k);
            while source < last && cumulative + ws[source] < threshold {
                cumulative += ws[source];
                source += 1;
            }
            *slot = xs[source];
        }
    }
}

/// What one chunk of the prediction kept inside the area.
#[derive(Debug, Default)]
struct ChunkKept {
    /// The chunk's weight before the move.
    before: f64,
    /// The weight of the particles still inside.
    inside: f64,
    /// How many are still inside (now packed at the chunk's front).
    count: usize,
}

/// One chunk's sums of the update's likelihood pass.
#[derive(Debug, Default)]
struct ChunkLikelihood {
    /// sum w, the predicted weights.
    prior: f64,
    /// sum w l, with l's plain product.
    posterior: f64,
    /// Some l left the range of plain products.
    needs_logs: bool,
}

/// How the normalising pass sets each weight w (the factor being 1 / total or 1 / n).
#[derive(Debug, Clone, Copy)]
enum Scaling {
    /// w l factor, with l's plain product.
    Product,
    /// w factor.
    Plain,
    /// factor.
    Uniform,
}

/// One chunk's sums over its normalised weights.
#[derive(Debug, Clone, Copy, Default)]
struct ChunkFirstMoments {
    /// sum w.
    weight: f64,
    /// sum w^2.
    squares: f64,
    /// sum w x.
    weighted: [f64; 4],
    /// sum w outside the area.
    outside: f64,
}

impl ChunkFirstMoments {
    #[inline]
    fn add(&mut self, x: &State, w: f64) {
        self.weight += w;
        self.squares += w * w;
        for (m, v) in self.weighted.iter_mut().zip(x.iter()) {
            *m += w * v;
        }
    }

    fn combine(&mut self, other: &Self) {
        self.weight += other.weight;
        self.squares += other.squares;
        for (m, v) in self.weighted.iter_mut().zip(&other.weighted) {
            *m += v;
        }
        self.outside += other.outside;
    }
}

/// The weighted mean and covariance of normalised particles from their chunks' first
/// moments (in chunk order), with the covariance's own pass over the chunks; and the
/// chunks' first moments combined.
fn moments_from_chunks(
    threads: usize,
    particles: &[State],
    weights: &[f64],
    firsts: &[ChunkFirstMoments],
) -> (State, Matrix4<f64>, ChunkFirstMoments) {
    let mut first = ChunkFirstMoments::default();
    for f in firsts {
        first.combine(f);
    }
    let mean = State::from(first.weighted);
    // Two passes, for accuracy when the spread is small against the coordinates; the
    // covariance's ten distinct entries only.
    let jobs = particles.chunks(CHUNK).zip(weights.chunks(CHUNK)).collect();
    let scatters = map_chunks(threads, jobs, |_, (xs, ws)| chunk_scatter(xs, ws, &mean));
    let mut covariance = Matrix4::zeros();
    for rows in &scatters {
        for i in 0..4 {
            for j in i..4 {
                covariance[(i, j)] += rows[i][j];
            }
        }
    }
    for i in 0..4 {
        for j in 0..i {
            covariance[(i, j)] = covariance[(j, i)];
        }
    }
    (mean, covariance, first)
}

/// sum w (x - mean)(x - mean)^T over one chunk, row i being the sum of (w d_i) d: the
/// upper triangle is the covariance's (each entry summed in particle order, so the same
/// bits however the rows are computed). All four columns of a row are formed, so that a
/// row is one vector operation; compiled for the baseline and for AVX2 (chosen at run
/// time), with the same bits (no multiply-add is fused).
fn chunk_scatter(xs: &[State], ws: &[f64], mean: &State) -> [[f64; 4]; 4] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { chunk_scatter_avx2(xs, ws, mean) };
    }
    chunk_scatter_rows(xs, ws, mean)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn chunk_scatter_avx2(xs: &[State], ws: &[f64], mean: &State) -> [[f64; 4]; 4] {
    chunk_scatter_rows(xs, ws, mean)
}

#[inline(always)]
fn chunk_scatter_rows(xs: &[State], ws: &[f64], mean: &State) -> [[f64; 4]; 4] {
    let m = [mean[0], mean[1], mean[2], mean[3]];
    let mut rows = [[0.0; 4]; 4];
    for (x, &w) in xs.iter().zip(ws) {
        let d = [x[0] - m[0], x[1] - m[1], x[2] - m[2], x[3] - m[3]];
        for (row, &di) in rows.iter_mut().zip(&d) {
            let wd = w * di;
            for (r, &dj) in row.iter_mut().zip(&d) {
                *r += wd * dj;
            }
        }
    }
    rows
}

/// Runs `work(c, job)` on every job (the c-th chunk's slices) on `threads` threads (the
/// caller's alone for 1) and returns the results in chunk order. Each job is worked on by
/// one thread, which must not depend on which; so the results are the same for any
/// `threads`.
fn map_chunks<J: Send, R: Send>(
    threads: usize,
    jobs: Vec<J>,
    work: impl Fn(usize, J) -> R + Sync,
) -> Vec<R> {
    let pool = if threads > 1 && jobs.len() > 1 {
        pool(threads)
    } else {
        None
    };
    match pool {
        Some(pool) => pool.install(|| {
            jobs.into_par_iter()
                .enumerate()
                .map(|(c, job)| work(c, job))
                .collect()
        }),
        None => jobs
            .into_iter()
            .enumerate()
            .map(|(c, job)| work(c, job))
            .collect(),
    }
}

/// Runs `work` on the pool of `threads` threads (on the caller for 1, or without a pool):
/// the passes inside then run their chunks from within the pool. The same results either
/// way, as for [`map_chunks`].
fn on_pool<R: Send>(threads: usize, work: impl FnOnce() -> R + Send) -> R {
    match (threads > 1).then(|| pool(threads)).flatten() {
        Some(pool) => pool.install(work),
        None => work(),
    }
}

/// The process's pool of `threads` threads, built at first use and shared by every filter
/// (the replicas of a fleet in one process take turns on it rather than each starting its
/// own). `None` if the threads cannot be started: the chunks then run on the caller, with
/// the same results.
fn pool(threads: usize) -> Option<Arc<rayon::ThreadPool>> {
    /// The pools built so far, by thread count.
    type Pools = Vec<(usize, Arc<rayon::ThreadPool>)>;
    static POOLS: OnceLock<Mutex<Pools>> = OnceLock::new();
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((_, pool)) = pools.iter().find(|(n, _)| *n == threads) {
        return Some(pool.clone());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("auvnet-filter-{i}"))
        .build()
        .ok()
        .map(Arc::new)?;
    pools.push((threads, pool.clone()));
    Some(pool)
}

/// The weight of the particles outside `area`.
pub fn mass_outside(area: &Area, particles: &[State], weights: &[f64]) -> f64 {
    particles
        .iter()
        .zip(weights)
        .filter(|(x, _)| !area.contains(position(x)))
        .fold(0.0, |total, (_, w)| total + w)
}

fn birth_velocity(config: &FilterConfig, rng: &mut StreamRng) -> Vec2 {
    Vec2::new(
        config.birth_velocity_std_mps * rng.sample::<f64, _>(StandardNormal),
        config.birth_velocity_std_mps * rng.sample::<f64, _>(StandardNormal),
    )
}

/// A likelihood ratio l = product * exp(log_scale): the product over receivers is formed
/// directly and folded into `log_scale` only when it leaves a safe range, so the common case
/// costs no logarithm at all.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ScaledRatio {
    product: f64,
    log_scale: f64,
}

impl ScaledRatio {
    fn ln(&self) -> f64 {
        self.log_scale + self.product.ln()
    }
}

/// [`likelihood_ratio`] of every particle of a chunk into `ratios`, the same bits, by
/// columns: each receiver's P_D for the whole chunk at once (the model's batched P_D, with
/// the source legs taken once per source), then its l_s block by block
/// ([`ContactLikelihood::block_ratios`]), folded into each particle's product in receiver
/// order as [`likelihood_ratio`] does. The arithmetic is compiled twice, for the baseline
/// and for AVX2 (chosen at run time), and gives the same bits both ways: every operation
/// rounds as in scalar code (no multiply-add is fused; Rust never contracts).
fn chunk_likelihood_ratios<D: DetectionModel + ?Sized>(
    xs: &[State],
    ws: &[f64],
    data: &[ReceiverScan],
    terms: &[ContactLikelihood],
    detection: &D,
    ratios: &mut [ScaledRatio],
) -> ChunkLikelihood {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { chunk_likelihood_ratios_avx2(xs, ws, data, terms, detection, ratios) };
    }
    chunk_likelihood_ratios_columns(xs, ws, data, terms, detection, ratios)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn chunk_likelihood_ratios_avx2<D: DetectionModel + ?Sized>(
    xs: &[State],
    ws: &[f64],
    data: &[ReceiverScan],
    terms: &[ContactLikelihood],
    detection: &D,
    ratios: &mut [ScaledRatio],
) -> ChunkLikelihood {
    chunk_likelihood_ratios_columns(xs, ws, data, terms, detection, ratios)
}

#[inline(always)]
fn chunk_likelihood_ratios_columns<D: DetectionModel + ?Sized>(
    xs: &[State],
    ws: &[f64],
    data: &[ReceiverScan],
    terms: &[ContactLikelihood],
    detection: &D,
    ratios: &mut [ScaledRatio],
) -> ChunkLikelihood {
    const B: usize = LIKELIHOOD_BLOCK;
    let n = xs.len();
    debug_assert_eq!(ratios.len(), n);
    debug_assert_eq!(ws.len(), n);
    // The columns are padded to whole blocks, so that every block is a fixed-length array
    // (the padding's lanes are computed and dropped). They are the thread's own buffers,
    // kept from one chunk to the next.
    let padded = n.div_ceil(B) * B;
    let mut columns = LIKELIHOOD_COLUMNS.take();
    let LikelihoodColumns {
        px,
        py,
        product,
        log_scale,
        pd,
    } = &mut columns;
    for c in [&mut *px, &mut *py, &mut *log_scale] {
        c.clear();
        c.resize(padded, 0.0);
    }
    for ((x, y), state) in px.iter_mut().zip(py.iter_mut()).zip(xs) {
        *x = state[0];
        *y = state[2];
    }
    product.clear();
    product.resize(padded, 1.0);
    let mut legs: Option<SourceLegs> = None;
    let constant = detection.constant_probability();
    for (d, term) in data.iter().zip(terms) {
        match constant {
            Some(p) => {
                pd.clear();
                pd.resize(n, p);
            }
            None => {
                if legs.as_ref().is_none_or(|l| l.source != d.source) {
                    legs = Some(detection.source_legs(xs, d.source));
                }
                let legs = legs.as_ref().expect("just set");
                detection.detection_probabilities(legs, &d.receiver, d.source, pd);
            }
        }
        for p in pd.iter_mut() {
            *p = sanitized_probability(*p);
        }
        // A model that gave too few or too many would otherwise be padded or cut unseen.
        debug_assert_eq!(pd.len(), n, "one P_D per particle");
        pd.resize(padded, 0.0);
        let blocks = px
            .chunks_exact(B)
            .zip(py.chunks_exact(B))
            .zip(pd.chunks_exact(B))
            .zip(
                product
                    .chunks_exact_mut(B)
                    .zip(log_scale.chunks_exact_mut(B)),
            );
        for (k, (((x, y), pd), (product, log_scale))) in blocks.enumerate() {
            let block = |c: &[f64]| -> [f64; B] { c.try_into().expect("a whole block") };
            let (x, y, pd) = (block(x), block(y), block(pd));
            let product: &mut [f64; B] = product.try_into().expect("a whole block");
            let mut ls = [0.0f64; B];
            term.block_ratios(&x, &y, (n - k * B).min(B), &pd, &mut ls);
            // A receiver that cannot detect the particle leaves its product alone (times
            // 1, exactly), as the scalar loop's `continue` does.
            let mut escaped = false;
            for l in 0..B {
                product[l] *= if pd[l] <= 0.0 { 1.0 } else { ls[l] };
                escaped |= !(1e-200..=1e200).contains(&product[l]);
            }
            if escaped {
                for (p, s) in product.iter_mut().zip(log_scale.iter_mut()) {
                    if !(1e-200..=1e200).contains(p) {
                        *s += p.ln();
                        *p = 1.0;
                    }
                }
            }
        }
    }
    // The chunk's sums of the update, in particle order, as the ratios are written.
    let mut sums = ChunkLikelihood::default();
    for (((r, &p), &s), &w) in ratios.iter_mut().zip(&*product).zip(&*log_scale).zip(ws) {
        *r = ScaledRatio {
            product: p,
            log_scale: s,
        };
        sums.prior += w;
        sums.posterior += w * p;
        sums.needs_logs |= s != 0.0;
    }
    LIKELIHOOD_COLUMNS.set(columns);
    sums
}

/// The columns of [`chunk_likelihood_ratios`], each padded to whole blocks.
#[derive(Debug, Default)]
struct LikelihoodColumns {
    px: Vec<f64>,
    py: Vec<f64>,
    product: Vec<f64>,
    log_scale: Vec<f64>,
    pd: Vec<f64>,
}

thread_local! {
    /// Each thread's [`LikelihoodColumns`], taken for a chunk and put back after it: five
    /// allocations a chunk fewer.
    static LIKELIHOOD_COLUMNS: std::cell::Cell<LikelihoodColumns> = Default::default();
}

/// l(x) = prod_s [1 - P_D,s(x) + P_D,s(x) sum_j f_t(z_sj | x) / (lambda c)] for one particle:
/// the scalar reference of [`chunk_likelihood_ratios`].
#[cfg(test)]
#[inline]
fn likelihood_ratio<D: DetectionModel + ?Sized>(
    x: &State,
    data: &[ReceiverScan],
    terms: &[ContactLikelihood],
    detection: &D,
) -> ScaledRatio {
    let p = position(x);
    let mut product = 1.0;
    let mut log_scale = 0.0;
    // Every receiver of a scan hears the same source: the particle's source leg is taken
    // once, not once per receiver (the same bits, see `crate::detection`).
    let mut kept: Option<crate::detection::SourceLeg> = None;
    for (d, term) in data.iter().zip(terms) {
        let leg = match kept.filter(|leg| leg.source == d.source) {
            Some(leg) => leg,
            None => {
                let leg = detection.source_leg(x, d.source);
                kept = Some(leg);
                leg
            }
        };
        let pd = sanitized_probability(detection.detection_probability_with_leg(
            &leg,
            &d.receiver,
            d.source,
        ));
        if pd <= 0.0 {
            continue;
        }
        product *= term.likelihood_ratio(p, pd);
        if !(1e-200..=1e200).contains(&product) {
            log_scale += product.ln();
            product = 1.0;
        }
    }
    ScaledRatio { product, log_scale }
}

/// q = q- I / (1 - q- + q- I), evaluated from ln I without overflow.
fn posterior_presence(predicted: f64, log_integral: f64) -> f64 {
    if log_integral == f64::NEG_INFINITY || predicted <= 0.0 {
        return 0.0;
    }
    if predicted >= 1.0 {
        return 1.0;
    }
    if log_integral == 0.0 {
        // No information: the posterior is the prior, bit for bit.
        return predicted;
    }
    // q = 1 / (1 + (1 - q-) / (q- I)).
    let log_odds = predicted.ln() + log_integral - (1.0 - predicted).ln();
    1.0 / (1.0 + (-log_odds).exp())
}

/// Weighted mean and covariance of normalised particles, as the filter takes them (two
/// passes, by chunks).
pub fn weighted_moments(particles: &[State], weights: &[f64]) -> (State, Matrix4<f64>) {
    let jobs = particles.chunks(CHUNK).zip(weights.chunks(CHUNK)).collect();
    let firsts = map_chunks(1, jobs, |_, (xs, ws)| {
        let mut sums = ChunkFirstMoments::default();
        for (x, &w) in xs.iter().zip(ws) {
            sums.add(x, w);
        }
        sums
    });
    let (mean, covariance, _) = moments_from_chunks(1, particles, weights, &firsts);
    (mean, covariance)
}

/// Each receiver's contacts of a scan, prepared for the likelihood (gated at
/// `gate_sigmas`, blanked within `blanking_m` of the direct blast).
pub(crate) fn contact_terms(
    data: &[ReceiverScan],
    sensor: &SensorModel,
    gate_sigmas: f64,
    blanking_m: f64,
) -> Vec<ContactLikelihood> {
    data.iter()
        .map(|d| {
            ContactLikelihood::new(
                &d.receiver,
                d.source,
                &d.contacts,
                sensor,
                gate_sigmas,
                blanking_m,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests;
