//! Seeded random streams. Every random draw in the science comes from a stream named by
//! (run seed, scan, purpose), so that the same inputs give the same bits on every machine,
//! in every process, whatever else was drawn before: two replicas fed the same data hold
//! the same posterior, and a multi-process run reproduces the in-process run exactly.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The generator behind every stream: small, fast, and with a documented, stable output.
pub type StreamRng = Xoshiro256PlusPlus;

/// What a stream is used for. Each purpose has a fixed code that is part of the seed, so
/// adding a purpose never changes the draws of another.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Purpose {
    /// The filter's initial particle cloud.
    FilterInit,
    /// Process noise of the surviving particles.
    FilterPredict,
    /// Birth particles (measurement-driven and uniform).
    FilterBirth,
    /// The systematic resampler's offset.
    FilterResample,
    /// A fresh uniform density when nothing of the old one is left inside the area.
    FilterRefill,
    /// The planner's subsample of the posterior and its prediction along the horizon.
    PlannerPrediction,
    /// The true target's motion.
    TruthMotion,
    /// One receiver's clutter.
    Contacts { receiver: u32 },
    /// One receiver's contact from the target (the detection draw, its noise, its place in
    /// the list): apart from the clutter, so that a run without a target has the same
    /// clutter as its twin with one.
    TargetContact { receiver: u32 },
    /// One directed link's delivery draws (drop, frame error).
    Link { from: u32, to: u32 },
    /// Resampling of results (bootstrap intervals).
    Statistics,
}

impl Purpose {
    fn code(self) -> u64 {
        match self {
            Purpose::FilterInit => 1,
            Purpose::FilterPredict => 2,
            Purpose::FilterBirth => 3,
            Purpose::FilterResample => 4,
            Purpose::FilterRefill => 5,
            Purpose::PlannerPrediction => 8,
            Purpose::TruthMotion => 16,
            Purpose::Contacts { receiver } => (1 << 32) | u64::from(receiver),
            Purpose::Link { from, to } => (2 << 32) | (u64::from(from) << 16) | u64::from(to),
            Purpose::TargetContact { receiver } => (3 << 32) | u64::from(receiver),
            Purpose::Statistics => 32,
        }
    }
}

/// SplitMix64's finaliser: a bijective mix whose outputs for nearby inputs are unrelated.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random stream for `purpose` at `scan` of the run seeded with `seed`.
pub fn stream(seed: u64, scan: u64, purpose: Purpose) -> StreamRng {
    let key = mix(mix(mix(seed) ^ scan) ^ purpose.code());
    StreamRng::seed_from_u64(key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    const PINNED: u64 = 1_576_708_490_020_556_456;

    fn first(seed: u64, scan: u64, purpose: Purpose) -> u64 {
        stream(seed, scan, purpose).random()
    }

    #[test]
    fn same_key_same_bits() {
        let draw = || {
            let mut rng = stream(7, 3, Purpose::FilterBirth);
            (0..8).map(|_| rng.random::<u64>()).collect::<Vec<_>>()
        };
        assert_eq!(draw(), draw());
    }

    #[test]
    fn each_part_of_the_key_changes_the_stream() {
        let base = first(7, 3, Purpose::FilterBirth);
        assert_ne!(base, first(8, 3, Purpose::FilterBirth));
        assert_ne!(base, first(7, 4, Purpose::FilterBirth));
        assert_ne!(base, first(7, 3, Purpose::FilterPredict));
        assert_ne!(
            first(7, 3, Purpose::Contacts { receiver: 0 }),
            first(7, 3, Purpose::Contacts { receiver: 1 })
        );
    }

    #[test]
    fn streams_are_stable_across_releases() {
        // Pinned so that a dependency upgrade that changes the generator or the seeding
        // cannot silently change every recorded run.
        assert_eq!(first(1, 2, Purpose::FilterPredict), PINNED);
    }
}
