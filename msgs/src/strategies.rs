//! proptest strategies for every wire type, shared by the codec's and the compact
//! encoding's tests. Floats are anything but NaN (NaN != NaN would fail an exact round
//! trip for no fault of the codec); infinities and subnormals are in.

use proptest::collection::vec;
use proptest::num::f64 as f;
use proptest::prelude::*;

use crate::names::{NodeName, RunId};
use crate::types::*;

pub fn float() -> impl Strategy<Value = f64> {
    f::POSITIVE | f::NEGATIVE | f::NORMAL | f::SUBNORMAL | f::ZERO | f::INFINITE
}

pub fn name() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_.-]{1,64}"
}

pub fn header() -> impl Strategy<Value = Header> {
    (name(), name(), any::<u64>(), any::<u64>(), float()).prop_map(
        |(run, sender, seq, scan, sim_time_s)| Header {
            run: RunId::new(run).unwrap(),
            sender: NodeName::new(sender).unwrap(),
            seq,
            scan,
            sim_time_s,
        },
    )
}

pub fn position() -> impl Strategy<Value = Position> {
    (float(), float()).prop_map(|(x_m, y_m)| Position { x_m, y_m })
}

pub fn pose() -> impl Strategy<Value = Pose> {
    (position(), float()).prop_map(|(position, heading_rad)| Pose {
        position,
        heading_rad,
    })
}

pub fn contact() -> impl Strategy<Value = Contact> {
    (float(), float()).prop_map(|(range_m, bearing_rad)| Contact {
        range_m,
        bearing_rad,
    })
}

pub fn ping() -> impl Strategy<Value = Ping> {
    position().prop_map(|source| Ping { source })
}

pub fn nav() -> impl Strategy<Value = Nav> {
    (any::<u32>(), pose(), float()).prop_map(|(auv, pose, speed_mps)| Nav {
        auv,
        pose,
        speed_mps,
    })
}

pub fn contacts() -> impl Strategy<Value = Contacts> {
    (any::<u32>(), vec(contact(), 0..40)).prop_map(|(auv, contacts)| Contacts { auv, contacts })
}

pub fn contact_report() -> impl Strategy<Value = ContactReport> {
    (any::<u64>(), any::<u32>(), pose(), vec(contact(), 0..40)).prop_map(
        |(scan, auv, pose, contacts)| ContactReport {
            scan,
            auv,
            pose,
            contacts,
        },
    )
}

pub fn truth() -> impl Strategy<Value = Truth> {
    let target_contact =
        (any::<u32>(), any::<u32>()).prop_map(|(auv, contact)| TargetContact { auv, contact });
    (
        proptest::option::of(proptest::array::uniform4(float())),
        vec(target_contact, 0..8),
    )
        .prop_map(|(target, target_contacts)| Truth {
            target,
            target_contacts,
        })
}

pub fn filter_summary() -> impl Strategy<Value = FilterSummary> {
    let row = || proptest::array::uniform4(float());
    (
        any::<u32>(),
        (float(), float()),
        row(),
        proptest::array::uniform4(row()),
        (float(), float(), float()),
    )
        .prop_map(
            |(auv, (presence, predicted_presence), mean, covariance, (ess, llr, outside))| {
                FilterSummary {
                    auv,
                    presence,
                    predicted_presence,
                    mean,
                    covariance,
                    effective_sample_size: ess,
                    log_likelihood_ratio: llr,
                    mass_outside_area: outside,
                }
            },
        )
}

pub fn plan() -> impl Strategy<Value = Plan> {
    (
        any::<u32>(),
        (float(), float()),
        vec(pose(), 0..12),
        float(),
        any::<bool>(),
    )
        .prop_map(
            |(auv, (speed_mps, heading_change_rad), poses, expected_cost, admissible)| Plan {
                auv,
                speed_mps,
                heading_change_rad,
                poses,
                expected_cost,
                admissible,
            },
        )
}

pub fn link_stats() -> impl Strategy<Value = LinkStats> {
    let blocked = proptest::array::uniform6(any::<u64>()).prop_map(|c| BlockCounts {
        too_far: c[0],
        dropped: c[1],
        too_long: c[2],
        too_soon: c[3],
        collided: c[4],
        late: c[5],
    });
    let link = (
        any::<u32>(),
        any::<u32>(),
        any::<u64>(),
        any::<u64>(),
        blocked,
        any::<u64>(),
    )
        .prop_map(
            |(from, to, sent, delivered, blocked, cut_contacts)| LinkCounts {
                from,
                to,
                sent,
                delivered,
                blocked,
                cut_contacts,
            },
        );
    vec(link, 0..30).prop_map(|links| LinkStats { links })
}

pub fn snapshot() -> impl Strategy<Value = Snapshot> {
    (any::<u32>(), float(), vec(position(), 0..40)).prop_map(|(auv, presence, positions)| {
        Snapshot {
            auv,
            presence,
            positions,
        }
    })
}

pub fn particles() -> impl Strategy<Value = Particles> {
    let point =
        (position(), float()).prop_map(|(position, weight)| WeightedPosition { position, weight });
    (any::<u32>(), vec(point, 0..40)).prop_map(|(auv, points)| Particles { auv, points })
}

pub fn run_end() -> impl Strategy<Value = RunEnd> {
    let miss = (any::<u32>(), any::<u64>()).prop_map(|(auv, misses)| AuvMisses { auv, misses });
    vec(miss, 0..20).prop_map(|misses| RunEnd { misses })
}

pub fn link_closed() -> impl Strategy<Value = LinkClosed> {
    let id = (any::<u32>(), any::<u64>()).prop_map(|(auv, scan)| ReportId { auv, scan });
    (any::<u32>(), vec(id, 0..20)).prop_map(|(to, reports)| LinkClosed { to, reports })
}

pub fn filter_state() -> impl Strategy<Value = FilterState> {
    let receiver = (pose(), any::<bool>(), position(), vec(contact(), 0..4)).prop_map(
        |(pose, towed_line, source, contacts)| ReceiverData {
            pose,
            towed_line,
            source,
            contacts,
        },
    );
    (
        float(),
        any::<bool>(),
        vec([float(), float(), float(), float()], 1..20),
        vec(float(), 0..20),
        vec(receiver, 0..3),
    )
        .prop_map(
            |(presence, resampled, particles, weights, previous)| FilterState {
                presence,
                resampled,
                particles,
                weights,
                previous,
            },
        )
}

pub fn replica() -> impl Strategy<Value = Replica> {
    let fused = (any::<u64>(), filter_state(), vec(contact_report(), 0..3)).prop_map(
        |(scan, before, reports)| FusedScan {
            scan,
            before,
            reports,
        },
    );
    let fix = (any::<u64>(), nav()).prop_map(|(scan, nav)| NavFix { scan, nav });
    (
        any::<u32>(),
        any::<u64>(),
        any::<bool>(),
        filter_state(),
        vec(fused, 0..3),
        proptest::option::of(fix),
    )
        .prop_map(|(auv, seed, busy, filter, history, nav)| Replica {
            auv,
            seed,
            busy,
            filter,
            history,
            nav,
        })
}

pub fn rejoin() -> impl Strategy<Value = Rejoin> {
    let from = prop_oneof![
        Just(RejoinFrom::Peer),
        Just(RejoinFrom::Checkpoint),
        Just(RejoinFrom::Prior)
    ];
    (
        any::<u32>(),
        from,
        proptest::option::of(any::<u32>()),
        any::<u64>(),
    )
        .prop_map(|(auv, from, peer, replica_scan)| Rejoin {
            auv,
            from,
            peer,
            replica_scan,
        })
}

pub fn node_log() -> impl Strategy<Value = NodeLog> {
    let level = prop_oneof![
        Just(LogSeverity::Debug),
        Just(LogSeverity::Info),
        Just(LogSeverity::Warn),
        Just(LogSeverity::Error)
    ];
    let line = (any::<u64>(), level, ".{0,60}", ".{0,30}", any::<u32>()).prop_map(
        |(scan, level, message, file, line)| LogRecord {
            scan,
            level,
            message,
            file,
            line,
        },
    );
    (vec(line, 0..10), any::<u64>()).prop_map(|(lines, dropped)| NodeLog { lines, dropped })
}

pub fn body() -> impl Strategy<Value = Body> {
    prop_oneof![
        ping().prop_map(Body::from),
        nav().prop_map(Body::from),
        contacts().prop_map(Body::from),
        contact_report().prop_map(Body::from),
        truth().prop_map(Body::from),
        filter_summary().prop_map(Body::from),
        plan().prop_map(Body::from),
        link_stats().prop_map(Body::from),
        snapshot().prop_map(Body::from),
        particles().prop_map(Body::from),
        run_end().prop_map(Body::from),
        link_closed().prop_map(Body::from),
        replica().prop_map(Body::from),
        rejoin().prop_map(Body::from),
        node_log().prop_map(Body::from),
    ]
}
