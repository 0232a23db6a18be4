//! Garbage for a run's doors: byte strings that are no message, put on the keys the run's
//! nodes subscribe to, over and over until told to stop. The multi-process tests
//! (`tests/hardening.rs`, `tests/secure.rs`) and `auvnet soak` feed a fleet with it; every
//! piece must be counted and dropped at the door it reaches, never crash or move a node.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use auvnet_msgs::{RunId, Topic};
use rand::{Rng, SeedableRng};
use zenoh::Session;

/// Every key a node of a run of `auvs` AUVs subscribes to or serves: the source's, the
/// world's, the channel's and the recorder's, and each AUV's (its link inbox from the
/// next AUV round the fleet).
pub fn every_key(auvs: u32) -> Vec<Topic> {
    let mut topics = vec![Topic::Ping, Topic::End, Topic::Truth, Topic::LinkStats];
    for auv in 0..auvs {
        topics.extend([
            Topic::Nav { auv },
            Topic::Contacts { auv },
            Topic::Report { auv },
            Topic::Summary { auv },
            Topic::Plan { auv },
            Topic::Snapshot { auv },
            Topic::Particles { auv },
            Topic::Rejoin { auv },
            Topic::LinkClosed { to: auv },
            Topic::LinkReport {
                from: (auv + 1) % auvs.max(1),
                to: auv,
            },
        ]);
    }
    topics
}

/// The same `bytes` on each of `topics`.
pub fn on_keys(run: &RunId, topics: &[Topic], bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    topics
        .iter()
        .map(|t| (t.key(run), bytes.to_vec()))
        .collect()
}

/// `per_key` random byte strings on each of `topics`, of 0 to `max_len` bytes each, drawn
/// from `seed`. Half start with a codec version and kind byte taken from the first bytes
/// of the alphabet of tags (0 to 31), so that they get past the first checks of the
/// decoder and fail further in.
pub fn seeded(
    run: &RunId,
    topics: &[Topic],
    seed: u64,
    per_key: usize,
    max_len: usize,
) -> Vec<(String, Vec<u8>)> {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut out = Vec::with_capacity(topics.len() * per_key);
    for topic in topics {
        for k in 0..per_key {
            let len = rng.random_range(0..=max_len);
            let mut bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            if k % 2 == 1 {
                for b in bytes.iter_mut().take(2) {
                    *b %= 32;
                }
            }
            out.push((topic.key(run), bytes));
        }
    }
    out
}

/// Puts every `(key, bytes)` of `pieces` on `session`, then sleeps `period`, round after
/// round until `done`; the task's result is the number of rounds sent. A put that fails
/// (the fleet gone, a policy refusing it) is not the sender's concern.
pub fn spawn_publisher(
    session: Session,
    pieces: Vec<(String, Vec<u8>)>,
    period: Duration,
    done: Arc<AtomicBool>,
) -> tokio::task::JoinHandle<u64> {
    tokio::spawn(async move {
        let mut rounds = 0u64;
        while !done.load(Ordering::Relaxed) {
            for (key, bytes) in &pieces {
                let _ = session.put(key.clone(), bytes.clone()).await;
            }
            rounds += 1;
            tokio::time::sleep(period).await;
        }
        rounds
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_garbage_is_the_seeds_and_never_a_message() {
        let run = RunId::new("t".to_owned()).unwrap();
        let topics = every_key(3);
        assert_eq!(topics.len(), 4 + 3 * 10);
        let a = seeded(&run, &topics, 7, 4, 200);
        assert_eq!(a, seeded(&run, &topics, 7, 4, 200));
        assert_ne!(a, seeded(&run, &topics, 8, 4, 200));
        assert_eq!(a.len(), topics.len() * 4);
        // Whatever the decoder makes of them, it says so without a panic, and none is a
        // navigation message.
        for (_, bytes) in &a {
            assert!(bytes.len() <= 200);
            assert!(auvnet_msgs::decode::<auvnet_msgs::Nav>(bytes).is_err());
        }
    }
}
