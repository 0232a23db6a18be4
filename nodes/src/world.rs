//! The world node: the ground truth, and each AUV's contacts at each ping, drawn with
//! `auvnet_science::world::World::contacts` from the pose the AUV reported.

use std::collections::BTreeMap;

use auvnet_msgs::{
    self as wire, DecodeStats, Nav, NodeName, Pattern, Ping, RunEnd, TargetContact, Topic,
};
use auvnet_science::world::World;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{contacts_to_wire, pose_from_wire, state_to_wire};
use crate::net::{
    shutdown_requested, Event, Inbound, Intake, Membership, NodeConfig, NodeError, Outbox,
};
use crate::sensing::{Sensing, WorldTask};

/// What the world did.
#[derive(Debug, Clone, Default)]
pub struct WorldReport {
    pub contacts_sent: u64,
    pub truths_sent: u64,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    /// Messages refused, by reason.
    pub rejected: Rejections,
    /// Contacts drawn that were not finite (a model fault), published as an empty list.
    pub non_finite_contacts: u64,
}

/// Runs the world until the truth of every scan is out and the recorder is gone, or
/// shutdown.
pub async fn run(
    config: NodeConfig,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<WorldReport, NodeError> {
    let me = NodeName::world();
    let mission = config.mission()?;
    let world = World::new(&config.scenario, config.seed);
    let keys = [
        Topic::Ping.key(&config.run),
        Topic::End.key(&config.run),
        Pattern::AllNav.key_expr(&config.run),
    ];
    let mut inbound =
        Inbound::declare(&session, &config.run, &keys, &me, &config.members()).await?;
    let mut out = Outbox::new(session.clone(), &config, me);
    let mut members = Membership::new(config.members());
    let mut intake = Intake::new(&config);
    let mut sensing = Sensing::new(config.scenario.scans, config.fleet());
    let mut hits: BTreeMap<u64, Vec<TargetContact>> = BTreeMap::new();
    let mut report = WorldReport::default();
    loop {
        if members.complete() && !members.is_alive(&NodeName::recorder()) {
            break;
        }
        let tasks = tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: Topic::Ping, bytes }) => {
                    match intake.take::<Ping>(&Topic::Ping, &bytes) {
                        Some(ping) => intake.admit(sensing.on_ping(ping.header.scan)).unwrap_or_default(),
                        None => Vec::new(),
                    }
                }
                Some(Event::Sample { topic: Topic::End, bytes }) => {
                    match intake.take::<RunEnd>(&Topic::End, &bytes) {
                        Some(end) => intake.admit(sensing.on_end(end.header.scan)).unwrap_or_default(),
                        None => Vec::new(),
                    }
                }
                Some(Event::Sample { topic: topic @ Topic::Nav { auv }, bytes }) => {
                    match intake.take::<Nav>(&topic, &bytes) {
                        Some(nav) if nav.body.auv != auv => {
                            intake.refuse(Reason::WrongId);
                            Vec::new()
                        }
                        Some(nav) if intake.admit(intake.plausible.pose(&nav.body.pose)).is_none() => {
                            Vec::new()
                        }
                        Some(nav) => intake
                            .admit(sensing.on_nav(auv, nav.header.scan, pose_from_wire(nav.body.pose)))
                            .unwrap_or_default(),
                        None => Vec::new(),
                    }
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                    Vec::new()
                }
                Some(Event::Member { node, alive }) => {
                    members.on_member(node.clone(), alive);
                    match node.auv_id() {
                        Some(auv) if !alive => sensing.on_gone(auv),
                        _ => Vec::new(),
                    }
                }
            },
        };
        for task in tasks {
            match task {
                WorldTask::Contacts { auv, scan, pose } => {
                    let mut drawn =
                        world.contacts(config.seed, scan, auv, pose, &mission.detection);
                    if drawn
                        .contacts
                        .iter()
                        .any(|c| !(c.range_m.is_finite() && c.bearing_rad.is_finite()))
                    {
                        // The peers would refuse the whole report: say so here, once, and
                        // publish what they can fuse (nothing heard) instead.
                        tracing::error!(auv, scan, "drew non-finite contacts: publishing none");
                        report.non_finite_contacts += 1;
                        drawn.contacts.clear();
                        drawn.target_index = None;
                    }
                    if let Some(index) = drawn.target_index {
                        hits.entry(scan).or_default().push(TargetContact {
                            auv,
                            contact: index as u32,
                        });
                    }
                    let body = wire::Contacts {
                        auv,
                        contacts: contacts_to_wire(&drawn.contacts),
                    };
                    out.put(&Topic::Contacts { auv }, scan, body).await?;
                    report.contacts_sent += 1;
                }
                WorldTask::Truth { scan } => {
                    let body = wire::Truth {
                        target: world.truth(scan).as_ref().map(state_to_wire),
                        // Cumulative: a truth published again carries every hit so far.
                        target_contacts: hits.get(&scan).cloned().unwrap_or_default(),
                    };
                    out.put(&Topic::Truth, scan, body).await?;
                    report.truths_sent += 1;
                }
            }
        }
    }
    report.overflowed = inbound.overflowed();
    inbound.add_door_counts(&mut intake);
    report.decode = intake.decode;
    report.rejected = intake.rejected;
    Ok(report)
}
