//! Where a restarted AUV's replica comes from, decided without I/O: the replicas its
//! peers served in answer to its query, its own last checkpoint, or the prior.
//!
//! A peer's replica is taken when the peer was between scans (`busy` false) and at the
//! fleet's scan (the last the source pinged, when known): one caught in the middle of a
//! scan, or idle at an earlier scan because the next ping had not reached it yet, is asked
//! again, because the fleet is about to move past it. Of the
//! peers between scans the one furthest on wins (lowest id on a tie: every replica of a
//! perfect network is the same). Replies that could not come from this run (another seed,
//! a replica of the asker itself, a state the science refuses) are the shell's to drop
//! before they get here; a replica (a peer's or the checkpoint's) past the run's last scan
//! is never taken: the AUV would go on from a scan that never comes (from `u64::MAX`, the
//! scan after it overflows), and a scan number is only the answerer's word. With no peer's
//! replica, the checkpoint; without one, the prior.

use auvnet_msgs::{RejoinFrom, Replica};

/// One peer's answer: its id, the scan its replica has fused, and the replica.
#[derive(Debug, Clone, PartialEq)]
pub struct Offer {
    pub peer: u32,
    pub scan: u64,
    pub replica: Replica,
}

/// What the rejoining AUV does with the answers it has.
#[derive(Debug, Clone, PartialEq)]
pub enum Choice {
    /// Take this replica (a peer's or its checkpoint's), fused up to `scan`.
    Take {
        from: RejoinFrom,
        peer: Option<u32>,
        scan: u64,
        replica: Box<Replica>,
    },
    /// Every peer that answered was mid-scan: ask again.
    AskAgain,
    /// Start from a fresh filter.
    Prior,
}

/// The choice from the peers' `offers` and the AUV's own `checkpoint` (scan, replica).
/// `fleet_at`: the last scan pinged, if the source said. `last_try`: no more asking, so a
/// mid-scan or stale peer's replica is better than none. `scans`: the run's last scan.
pub fn choose(
    offers: &[Offer],
    checkpoint: Option<(u64, Replica)>,
    fleet_at: Option<u64>,
    scans: u64,
    last_try: bool,
) -> Choice {
    let offers: Vec<&Offer> = offers.iter().filter(|o| o.scan <= scans).collect();
    let checkpoint = checkpoint.filter(|&(scan, _)| scan <= scans);
    let best = |idle_only: bool| {
        offers
            .iter()
            .copied()
            .filter(|o| !idle_only || (!o.replica.busy && fleet_at.is_none_or(|f| o.scan >= f)))
            .max_by(|a, b| a.scan.cmp(&b.scan).then(b.peer.cmp(&a.peer)))
    };
    let offer = match best(true) {
        Some(o) => Some(o),
        None if !offers.is_empty() && !last_try => return Choice::AskAgain,
        None => best(false),
    };
    if let Some(o) = offer {
        return Choice::Take {
            from: RejoinFrom::Peer,
            peer: Some(o.peer),
            scan: o.scan,
            replica: Box::new(o.replica.clone()),
        };
    }
    match checkpoint {
        Some((scan, replica)) => Choice::Take {
            from: RejoinFrom::Checkpoint,
            peer: None,
            scan,
            replica: Box::new(replica),
        },
        None => Choice::Prior,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn offer(peer: u32, scan: u64, busy: bool) -> Offer {
        Offer {
            peer,
            scan,
            replica: Replica {
                auv: peer,
                busy,
                ..Replica::default()
            },
        }
    }

    fn taken(choice: &Choice) -> (RejoinFrom, Option<u32>, u64) {
        match choice {
            Choice::Take {
                from, peer, scan, ..
            } => (*from, *peer, *scan),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_peer_furthest_on_between_scans_wins() {
        let offers = [offer(3, 7, false), offer(1, 8, false), offer(2, 8, false)];
        assert_eq!(
            taken(&choose(&offers, None, None, 100, false)),
            (RejoinFrom::Peer, Some(1), 8)
        );
        // A peer further on but mid-scan is passed over for one between scans.
        let offers = [offer(1, 9, true), offer(2, 8, false)];
        assert_eq!(
            taken(&choose(&offers, None, None, 100, false)),
            (RejoinFrom::Peer, Some(2), 8)
        );
    }

    #[test]
    fn peers_all_mid_scan_are_asked_again_until_the_last_try() {
        let offers = [offer(1, 4, true)];
        let checkpoint = Some((3, Replica::default()));
        assert_eq!(
            choose(&offers, checkpoint.clone(), None, 100, false),
            Choice::AskAgain
        );
        assert_eq!(
            taken(&choose(&offers, checkpoint, None, 100, true)),
            (RejoinFrom::Peer, Some(1), 4)
        );
    }

    #[test]
    fn a_peer_idle_behind_the_fleets_scan_is_asked_again() {
        // Scan 8 is pinged, but the peer has not heard it yet: its replica of 7 is stale.
        let offers = [offer(1, 7, false)];
        assert_eq!(choose(&offers, None, Some(8), 100, false), Choice::AskAgain);
        assert_eq!(
            taken(&choose(&offers, None, Some(8), 100, true)),
            (RejoinFrom::Peer, Some(1), 7)
        );
        let offers = [offer(1, 7, false), offer(2, 8, false)];
        assert_eq!(
            taken(&choose(&offers, None, Some(8), 100, false)),
            (RejoinFrom::Peer, Some(2), 8)
        );
    }

    /// A peer's replica or a checkpoint past the run's last scan (100 here) is never taken:
    /// the AUV would wait for scans that never come, and from u64::MAX the scan after it
    /// overflows.
    #[test]
    fn a_replica_past_the_runs_end_is_never_taken() {
        let offers = [
            offer(1, u64::MAX, false),
            offer(2, 101, false),
            offer(3, 9, false),
        ];
        assert_eq!(
            taken(&choose(&offers, None, None, 100, false)),
            (RejoinFrom::Peer, Some(3), 9)
        );
        assert_eq!(
            taken(&choose(
                &offers[..2],
                Some((5, Replica::default())),
                None,
                100,
                true
            )),
            (RejoinFrom::Checkpoint, None, 5)
        );
        let at_end = [offer(1, 100, false)];
        assert_eq!(
            taken(&choose(&at_end, None, Some(100), 100, false)),
            (RejoinFrom::Peer, Some(1), 100)
        );
        assert_eq!(
            choose(&[], Some((u64::MAX, Replica::default())), None, 100, true),
            Choice::Prior
        );
    }

    #[test]
    fn without_peers_the_checkpoint_then_the_prior() {
        let checkpoint = Some((5, Replica::default()));
        assert_eq!(
            taken(&choose(&[], checkpoint, None, 100, false)),
            (RejoinFrom::Checkpoint, None, 5)
        );
        assert_eq!(choose(&[], None, None, 100, true), Choice::Prior);
        assert_eq!(RejoinFrom::Checkpoint.name(), "checkpoint");
    }
}
