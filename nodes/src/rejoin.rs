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
//! before they get here. With no peer's replica, the checkpoint; without one, the prior.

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
/// mid-scan or stale peer's replica is better than none.
pub fn choose(
    offers: &[Offer],
    checkpoint: Option<(u64, Replica)>,
    fleet_at: Option<u64>,
    last_try: bool,
) -> Choice {
    let best = |idle_only: bool| {
        offers
            .iter()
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
            taken(&choose(&offers, None, None, false)),
            (RejoinFrom::Peer, Some(1), 8)
        );
        // A peer further on but mid-scan is passed over for one between scans.
        let offers = [offer(1, 9, true), offer(2, 8, false)];
        assert_eq!(
            taken(&choose(&offers, None, None, false)),
            (RejoinFrom::Peer, Some(2), 8)
        );
    }

    #[test]
    fn peers_all_mid_scan_are_asked_again_until_the_last_try() {
        let offers = [offer(1, 4, true)];
        let checkpoint = Some((3, Replica::default()));
        assert_eq!(
            choose(&offers, checkpoint.clone(), None, false),
            Choice::AskAgain
        );
        assert_eq!(
            taken(&choose(&offers, checkpoint, None, true)),
            (RejoinFrom::Peer, Some(1), 4)
        );
    }

    #[test]
    fn a_peer_idle_behind_the_fleets_scan_is_asked_again() {
        // Scan 8 is pinged, but the peer has not heard it yet: its replica of 7 is stale.
        let offers = [offer(1, 7, false)];
        assert_eq!(choose(&offers, None, Some(8), false), Choice::AskAgain);
        assert_eq!(
            taken(&choose(&offers, None, Some(8), true)),
            (RejoinFrom::Peer, Some(1), 7)
        );
        let offers = [offer(1, 7, false), offer(2, 8, false)];
        assert_eq!(
            taken(&choose(&offers, None, Some(8), false)),
            (RejoinFrom::Peer, Some(2), 8)
        );
    }

    #[test]
    fn without_peers_the_checkpoint_then_the_prior() {
        let checkpoint = Some((5, Replica::default()));
        assert_eq!(
            taken(&choose(&[], checkpoint, None, false)),
            (RejoinFrom::Checkpoint, None, 5)
        );
        assert_eq!(choose(&[], None, None, true), Choice::Prior);
        assert_eq!(RejoinFrom::Checkpoint.name(), "checkpoint");
    }
}
