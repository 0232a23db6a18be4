//! Conversions between the science's types and the wire types of `auvnet-msgs`, field by
//! field and exact (every float crosses as the same f64), so that a replica fed over the
//! network computes what it computes in process.

use std::collections::BTreeMap;

use auvnet_msgs as wire;
use auvnet_science::agent::{ContactReport, FusedState, ReplicaState};
use auvnet_science::filter::{FilterState, ReceiverScan, ScanEstimate};
use auvnet_science::geometry::Vec2;
use auvnet_science::link::{BlockReason, LinkCounts};
use auvnet_science::planner::{Plan, Pose};
use auvnet_science::sensor::{ArrayKind, Contact, Receiver};
use auvnet_science::target::State;
use nalgebra::Matrix4;

pub fn position_to_wire(p: Vec2) -> wire::Position {
    wire::Position { x_m: p.x, y_m: p.y }
}

pub fn position_from_wire(p: wire::Position) -> Vec2 {
    Vec2::new(p.x_m, p.y_m)
}

/// A replica's per-scan cloud on the wire.
pub fn cloud_to_wire(auv: u32, points: &[(Vec2, f64)]) -> wire::Particles {
    wire::Particles {
        auv,
        points: points
            .iter()
            .map(|&(p, weight)| wire::WeightedPosition {
                position: position_to_wire(p),
                weight,
            })
            .collect(),
    }
}

pub fn cloud_from_wire(particles: &wire::Particles) -> Vec<(Vec2, f64)> {
    particles
        .points
        .iter()
        .map(|p| (position_from_wire(p.position), p.weight))
        .collect()
}

pub fn pose_to_wire(pose: Pose) -> wire::Pose {
    wire::Pose {
        position: position_to_wire(pose.position),
        heading_rad: pose.heading_rad,
    }
}

pub fn pose_from_wire(pose: wire::Pose) -> Pose {
    Pose {
        position: position_from_wire(pose.position),
        heading_rad: pose.heading_rad,
    }
}

pub fn contact_to_wire(c: Contact) -> wire::Contact {
    wire::Contact {
        range_m: c.range_m,
        bearing_rad: c.bearing_rad,
    }
}

pub fn contact_from_wire(c: wire::Contact) -> Contact {
    Contact {
        range_m: c.range_m,
        bearing_rad: c.bearing_rad,
    }
}

pub fn contacts_to_wire(contacts: &[Contact]) -> Vec<wire::Contact> {
    contacts.iter().copied().map(contact_to_wire).collect()
}

pub fn contacts_from_wire(contacts: &[wire::Contact]) -> Vec<Contact> {
    contacts.iter().copied().map(contact_from_wire).collect()
}

pub fn state_to_wire(x: &State) -> [f64; 4] {
    [x[0], x[1], x[2], x[3]]
}

pub fn state_from_wire(x: [f64; 4]) -> State {
    State::new(x[0], x[1], x[2], x[3])
}

pub fn report_to_wire(report: &ContactReport) -> wire::ContactReport {
    wire::ContactReport {
        scan: report.scan,
        auv: report.auv,
        pose: pose_to_wire(report.pose),
        contacts: contacts_to_wire(&report.contacts),
    }
}

pub fn report_from_wire(report: &wire::ContactReport) -> ContactReport {
    ContactReport {
        auv: report.auv,
        scan: report.scan,
        pose: pose_from_wire(report.pose),
        contacts: contacts_from_wire(&report.contacts),
    }
}

/// The summary of AUV `auv`'s replica; its scan travels in the envelope's header.
pub fn estimate_to_wire(auv: u32, e: &ScanEstimate) -> wire::FilterSummary {
    let mut covariance = [[0.0; 4]; 4];
    for (row, line) in covariance.iter_mut().enumerate() {
        for (column, value) in line.iter_mut().enumerate() {
            *value = e.covariance[(row, column)];
        }
    }
    wire::FilterSummary {
        auv,
        presence: e.presence,
        predicted_presence: e.predicted_presence,
        mean: state_to_wire(&e.mean),
        covariance,
        effective_sample_size: e.effective_sample_size,
        log_likelihood_ratio: e.log_likelihood_ratio,
        mass_outside_area: e.mass_outside_area,
    }
}

/// The estimate of a summary of scan `scan` (the header's).
pub fn estimate_from_wire(scan: u64, s: &wire::FilterSummary) -> ScanEstimate {
    ScanEstimate {
        scan,
        presence: s.presence,
        predicted_presence: s.predicted_presence,
        mean: state_from_wire(s.mean),
        covariance: Matrix4::from_fn(|row, column| s.covariance[row][column]),
        effective_sample_size: s.effective_sample_size,
        log_likelihood_ratio: s.log_likelihood_ratio,
        mass_outside_area: s.mass_outside_area,
    }
}

/// AUV `auv`'s plan on the wire (one way: the recorder needs only its cost).
pub fn plan_to_wire(auv: u32, plan: &Plan) -> wire::Plan {
    wire::Plan {
        auv,
        speed_mps: plan.arc.speed_mps,
        heading_change_rad: plan.arc.heading_change_rad,
        poses: plan.poses.iter().copied().map(pose_to_wire).collect(),
        expected_cost: plan.cost,
        admissible: plan.admissible,
    }
}

/// Every directed link's counts on the wire, in (from, to) order, each with the contacts
/// its sender's frames cut (`cut_contacts[from]`, 0 for a sender not in it).
pub fn link_stats_to_wire(
    counts: &BTreeMap<(u32, u32), LinkCounts>,
    cut_contacts: &[u64],
) -> wire::LinkStats {
    let links = counts
        .iter()
        .map(|(&(from, to), c)| wire::LinkCounts {
            cut_contacts: cut_contacts.get(from as usize).copied().unwrap_or(0),
            from,
            to,
            sent: c.sent,
            delivered: c.delivered,
            blocked: wire::BlockCounts {
                too_far: c.blocked(BlockReason::TooFar),
                dropped: c.blocked(BlockReason::Dropped),
                too_long: c.blocked(BlockReason::TooLong),
                too_soon: c.blocked(BlockReason::TooSoon),
                collided: c.blocked(BlockReason::Collided),
                late: c.blocked(BlockReason::Late),
            },
        })
        .collect();
    wire::LinkStats { links }
}

pub fn link_stats_from_wire(stats: &wire::LinkStats) -> BTreeMap<(u32, u32), LinkCounts> {
    stats
        .links
        .iter()
        .map(|l| {
            let b = &l.blocked;
            let mut blocked = [0; 6];
            for (reason, n) in [
                (BlockReason::TooFar, b.too_far),
                (BlockReason::Dropped, b.dropped),
                (BlockReason::TooLong, b.too_long),
                (BlockReason::TooSoon, b.too_soon),
                (BlockReason::Collided, b.collided),
                (BlockReason::Late, b.late),
            ] {
                blocked[reason as usize] = n;
            }
            let counts = LinkCounts {
                sent: l.sent,
                delivered: l.delivered,
                blocked,
            };
            ((l.from, l.to), counts)
        })
        .collect()
}

/// Per sender of a fleet of `fleet`, the contacts its frames cut, as its links on the
/// wire say (the largest, should they disagree; a sender beyond the fleet is ignored).
pub fn cut_contacts_from_wire(stats: &wire::LinkStats, fleet: usize) -> Vec<u64> {
    let mut cut = vec![0; fleet];
    for l in &stats.links {
        if let Some(c) = cut.get_mut(l.from as usize) {
            *c = (*c).max(l.cut_contacts);
        }
    }
    cut
}

fn receiver_to_wire(r: &ReceiverScan) -> wire::ReceiverData {
    wire::ReceiverData {
        pose: pose_to_wire(Pose {
            position: r.receiver.position,
            heading_rad: r.receiver.heading_rad,
        }),
        towed_line: r.receiver.kind == ArrayKind::TowedLine,
        source: position_to_wire(r.source),
        contacts: contacts_to_wire(&r.contacts),
    }
}

fn receiver_from_wire(r: &wire::ReceiverData) -> ReceiverScan {
    ReceiverScan {
        receiver: Receiver {
            position: position_from_wire(r.pose.position),
            heading_rad: r.pose.heading_rad,
            kind: if r.towed_line {
                ArrayKind::TowedLine
            } else {
                ArrayKind::RangeBearing
            },
        },
        source: position_from_wire(r.source),
        contacts: contacts_from_wire(&r.contacts),
    }
}

pub fn filter_state_to_wire(f: &FilterState) -> wire::FilterState {
    wire::FilterState {
        presence: f.presence,
        resampled: f.resampled,
        particles: f.particles.iter().map(state_to_wire).collect(),
        weights: f.weights.clone(),
        previous: f.previous.iter().map(receiver_to_wire).collect(),
    }
}

pub fn filter_state_from_wire(f: &wire::FilterState) -> FilterState {
    FilterState {
        presence: f.presence,
        resampled: f.resampled,
        particles: f.particles.iter().map(|&x| state_from_wire(x)).collect(),
        weights: f.weights.clone(),
        previous: f.previous.iter().map(receiver_from_wire).collect(),
    }
}

/// A replica's state as AUV `auv` serves it (`nav`: the asker's last navigation).
pub fn replica_to_wire(
    auv: u32,
    seed: u64,
    busy: bool,
    state: &ReplicaState,
    nav: Option<wire::NavFix>,
) -> wire::Replica {
    wire::Replica {
        auv,
        seed,
        busy,
        filter: filter_state_to_wire(&state.filter),
        history: state
            .history
            .iter()
            .map(|f| wire::FusedScan {
                scan: f.scan,
                before: filter_state_to_wire(&f.before),
                reports: f.reports.iter().map(report_to_wire).collect(),
            })
            .collect(),
        nav,
    }
}

/// The science's replica state of a wire replica fused up to `scan` (its header's).
pub fn replica_from_wire(scan: u64, r: &wire::Replica) -> ReplicaState {
    ReplicaState {
        scan,
        filter: filter_state_from_wire(&r.filter),
        history: r
            .history
            .iter()
            .map(|f| FusedState {
                scan: f.scan,
                before: filter_state_from_wire(&f.before),
                reports: f.reports.iter().map(report_from_wire).collect(),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn awkward() -> [f64; 6] {
        [
            0.1 + 0.2,
            -0.0,
            f64::MIN_POSITIVE,
            1e300,
            std::f64::consts::PI,
            -12345.678901234567,
        ]
    }

    #[test]
    fn reports_round_trip_bit_for_bit() {
        let v = awkward();
        let report = ContactReport {
            auv: 7,
            scan: 42,
            pose: Pose {
                position: Vec2::new(v[0], v[5]),
                heading_rad: v[4],
            },
            contacts: vec![
                Contact {
                    range_m: v[3],
                    bearing_rad: v[1],
                },
                Contact {
                    range_m: v[2],
                    bearing_rad: v[0],
                },
            ],
        };
        let wire = report_to_wire(&report);
        assert_eq!(report_from_wire(&wire), report);
        assert_eq!(wire.contacts[0].bearing_rad.to_bits(), (-0.0f64).to_bits());
        // Through the codec as well.
        let header = wire::Header {
            run: wire::RunId::new("t").unwrap(),
            sender: wire::NodeName::channel(),
            seq: 0,
            scan: 42,
            sim_time_s: 0.0,
        };
        let bytes = wire::encode(&wire::Envelope::new(header, wire.clone())).unwrap();
        let back: wire::Envelope<wire::ContactReport> = wire::decode(&bytes).unwrap();
        assert_eq!(report_from_wire(&back.body), report);
    }

    #[test]
    fn estimates_round_trip_with_an_asymmetric_covariance() {
        let v = awkward();
        let estimate = ScanEstimate {
            scan: 3,
            presence: v[0],
            predicted_presence: v[2],
            mean: State::new(v[0], v[1], v[4], v[5]),
            covariance: Matrix4::from_fn(|r, c| (r * 4 + c) as f64 * v[0]),
            effective_sample_size: v[3],
            log_likelihood_ratio: v[5],
            mass_outside_area: v[1],
        };
        let wire = estimate_to_wire(2, &estimate);
        assert_eq!(wire.auv, 2);
        assert_eq!(wire.covariance[0][1], estimate.covariance[(0, 1)]);
        assert_ne!(wire.covariance[0][1], wire.covariance[1][0]);
        assert_eq!(estimate_from_wire(3, &wire), estimate);
    }

    #[test]
    fn states_poses_and_contacts_round_trip() {
        let v = awkward();
        let x = State::new(v[3], v[2], v[1], v[0]);
        assert_eq!(state_from_wire(state_to_wire(&x)), x);
        let pose = Pose {
            position: Vec2::new(v[4], v[3]),
            heading_rad: v[1],
        };
        assert_eq!(pose_from_wire(pose_to_wire(pose)), pose);
        let c = Contact {
            range_m: v[5],
            bearing_rad: v[4],
        };
        assert_eq!(contact_from_wire(contact_to_wire(c)), c);
    }

    /// The link model's report size (header and per-contact bits) is the compact modem
    /// frame's on the default scenario's region.
    #[test]
    fn the_link_report_size_is_the_compact_frames() {
        use auvnet_msgs::compact::{Layout, Region};
        use auvnet_science::link::LinkConfig;
        let scenario = auvnet_science::scenario::Scenario::default_collab13(&[]).unwrap();
        let a = scenario.area;
        let layout = Layout::towed_array(Region {
            x_min_m: a.x_min_m,
            x_max_m: a.x_max_m,
            y_min_m: a.y_min_m,
            y_max_m: a.y_max_m,
        })
        .unwrap();
        let link = LinkConfig::default();
        for n in [0, 1, 5, 17, 40] {
            let report = wire::ContactReport {
                scan: 3,
                auv: 1,
                pose: wire::Pose::default(),
                contacts: vec![
                    wire::Contact {
                        range_m: 1000.0,
                        bearing_rad: 1.0
                    };
                    n
                ],
            };
            let frame = layout.encode(&report, 4096).unwrap();
            assert_eq!(frame.len() as u64, link.report_bytes(n), "{n} contacts");
            assert_eq!(layout.frame_bytes(n) as u64, link.report_bytes(n));
        }
    }
}
