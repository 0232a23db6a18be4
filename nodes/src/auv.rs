//! The AUV node: one AUV's `auvnet_science::agent::AuvAgent`, unchanged, fed by Zenoh.
//! It reports its pose, receives its contacts from the world, shares them through the
//! channel, fuses its own report of each scan and the peers' reports the channel delivers
//! for it ([`crate::inbox::Inbox`]; a late one is folded in out of sequence by the agent),
//! plans, and publishes its filter summary, plan and next pose. It waits for the channel's
//! word on a scan at most half the scan deadline after its own report.
//!
//! Beside a modem bridge (`--modem`) there is no channel: its peers' reports come from the
//! bridge on its hull (`modem/<id>/*/report`) when its modem hears them, and it fuses a
//! scan as soon as every peer's report of it is in, or at the deadline with what arrived
//! (`link.update_deadline_s`, scaled to the wall clock in real time, at most half the
//! scan deadline); a later one is folded in out of sequence, within the replay depth
//! (`link.out_of_sequence_depth` with `link.acoustic`, else 0), and past it refused and
//! counted (`late_refused`).

use std::collections::BTreeMap;
use std::time::Instant;

use auvnet_msgs::{self as wire, DecodeStats, NodeName, Pattern, Topic};
use auvnet_science::agent::{AuvAgent, ContactReport};
use auvnet_science::engine;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{
    contacts_from_wire, estimate_to_wire, plan_to_wire, pose_to_wire, position_to_wire,
    report_from_wire, report_to_wire,
};
use crate::inbox::Inbox;
use crate::net::{
    shutdown_requested, sleep_until, Event, Inbound, Intake, Membership, NodeConfig, NodeError,
    Outbox,
};

/// The AUV node's configuration: the run and which AUV it is.
#[derive(Debug, Clone)]
pub struct AuvConfig {
    pub node: NodeConfig,
    pub auv: u32,
}

/// What the AUV did.
#[derive(Debug, Clone, Default)]
pub struct AuvReport {
    /// The last scan fused.
    pub scans: u64,
    /// Scans fused without a peer's report of that scan, per peer.
    pub misses: BTreeMap<u32, u64>,
    /// Late reports folded in out of sequence.
    pub replayed: u64,
    /// Beside a modem: peer frames that came after their scan was fused and could not be
    /// folded in (later than the replay depth; with no `link.acoustic` that depth is 0,
    /// so every late frame). Each is also counted `out_of_window` in `rejected`.
    pub late_refused: u64,
    /// Reports the agent could not use (older than its stored scans).
    pub unusable: u64,
    /// Scans fused at the deadline, before the channel's word.
    pub unclosed: u64,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    /// Messages refused, by reason.
    pub rejected: Rejections,
    /// Contacts left out of the world's lists (not the whole list) as not finite or not
    /// plausible; each also counted `implausible` in `rejected`.
    pub implausible_contacts: u64,
}

/// Runs AUV `config.auv` until it has fused the last scan and the recorder is gone, or
/// shutdown.
pub async fn run(
    config: AuvConfig,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<AuvReport, NodeError> {
    let node = &config.node;
    let id = config.auv;
    let run = &node.run;
    let me = NodeName::auv(id);
    let mission = node.mission()?;
    let mut agent = AuvAgent::new(id, mission.clone(), node.strategy, node.seed)?;
    let speed = mission.fleet[id as usize].speed_mps;
    let keys = if node.modem {
        vec![
            Topic::Contacts { auv: id }.key(run),
            Pattern::ModemReportsTo { to: id }.key_expr(run),
        ]
    } else {
        vec![
            Topic::Contacts { auv: id }.key(run),
            Pattern::LinkReportsTo { to: id }.key_expr(run),
            Topic::LinkClosed { to: id }.key(run),
        ]
    };
    let mut inbound = Inbound::declare(&session, run, &keys, &me, &node.members()).await?;
    let mut out = Outbox::new(session.clone(), node, me);
    let mut members = Membership::new(node.members());
    let mut intake = Intake::new(node);
    // Half the source's deadline: an AUV waiting for a silent peer must still be done
    // before the source gives up on the scan, or it would be charged a miss itself.
    let half = node.scan_deadline / 2;
    let depth = mission.link.replay_depth();
    let mut inbox = if node.modem {
        let update = mission
            .link
            .update_deadline_s
            .filter(|_| node.realtime)
            .map(|s| s * node.scan_deadline.as_secs_f64() / mission.period_s())
            .and_then(|s| std::time::Duration::try_from_secs_f64(s).ok())
            .unwrap_or(half);
        Inbox::without_channel(id, node.fleet(), update.min(half), depth)
    } else {
        Inbox::new(id, node.fleet(), half, depth)
    };
    let mut report = AuvReport::default();
    let scans = node.scenario.scans;
    loop {
        while let Some(ready) = inbox.poll(Instant::now()) {
            let step = agent.step(ready.scan, &ready.reports);
            report.replayed += step.replayed as u64;
            report.unusable += step.unusable as u64;
            out.put(
                &Topic::Summary { auv: id },
                ready.scan,
                estimate_to_wire(id, &step.estimate),
            )
            .await?;
            let mut next_speed = speed;
            if let Some(plan) = &step.plan {
                next_speed = plan.arc.speed_mps;
                out.put(&Topic::Plan { auv: id }, ready.scan, plan_to_wire(id, plan))
                    .await?;
            }
            let nav = wire::Nav {
                auv: id,
                pose: pose_to_wire(step.next_pose),
                speed_mps: next_speed,
            };
            if node.scenario.report.snapshot_scans.contains(&ready.scan) {
                // Taken after the move: the particles are those of the fused scan, which
                // planning and moving do not touch.
                let snap = engine::snapshot(ready.scan, &agent, None);
                let body = wire::Snapshot {
                    auv: id,
                    presence: snap.presence,
                    positions: snap
                        .positions
                        .iter()
                        .map(|&p| position_to_wire(p))
                        .collect(),
                };
                out.put(&Topic::Snapshot { auv: id }, ready.scan, body)
                    .await?;
            }
            out.put(&Topic::Nav { auv: id }, ready.scan, nav).await?;
            report.scans = ready.scan;
            tracing::debug!(
                scan = ready.scan,
                presence = step.estimate.presence,
                "fused"
            );
        }
        // Done with the last scan, or behind when the recorder has written the run.
        if members.complete() && !members.is_alive(&NodeName::recorder()) {
            if report.scans < scans {
                tracing::warn!(
                    scans = report.scans,
                    "the run was written before this AUV caught up"
                );
            }
            break;
        }
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(inbox.due()) => {}
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: topic @ Topic::Contacts { .. }, bytes }) => {
                    let Some(m) = intake.take::<wire::Contacts>(&topic, &bytes) else {
                        continue;
                    };
                    let scan = m.header.scan;
                    if m.body.auv != id {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    if scan != report.scans + 1 {
                        intake.refuse(Reason::OutOfWindow);
                        continue;
                    }
                    // One bad number must not cost the scan: it is left out, and counted.
                    let heard = m.body.contacts.len();
                    let finite: Vec<wire::Contact> = m
                        .body
                        .contacts
                        .into_iter()
                        .filter(|c| intake.plausible.contact(c).is_ok())
                        .collect();
                    let left_out = (heard - finite.len()) as u64;
                    report.implausible_contacts += left_out;
                    intake.rejected.add(Reason::Implausible, left_out);
                    let own = ContactReport {
                        auv: id,
                        scan,
                        pose: agent.pose(),
                        contacts: contacts_from_wire(&finite),
                    };
                    if intake.admit(inbox.on_own(own.clone(), Instant::now())).is_some() {
                        out.put(&Topic::Report { auv: id }, scan, report_to_wire(&own)).await?;
                    }
                }
                Some(Event::Sample { topic: topic @ Topic::LinkReport { from, to }, bytes }) => {
                    let Some(m) = intake.take::<wire::ContactReport>(&topic, &bytes) else {
                        continue;
                    };
                    if m.body.auv != from || from == id || to != id {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    if intake.admit(intake.plausible.report(&m.body)).is_none() {
                        continue;
                    }
                    intake.admit(inbox.on_peer(m.header.scan, report_from_wire(&m.body)));
                }
                Some(Event::Sample { topic: topic @ Topic::ModemReport { to, from }, bytes }) => {
                    let Some(m) = intake.take::<wire::ContactReport>(&topic, &bytes) else {
                        continue;
                    };
                    if m.body.auv != from || from == id || to != id {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    if intake.admit(intake.plausible.report(&m.body)).is_none() {
                        continue;
                    }
                    let peer = report_from_wire(&m.body);
                    let late = peer.scan < inbox.next_scan();
                    let (from, scan) = (peer.auv, peer.scan);
                    let taken = inbox.on_arrival(peer);
                    if late && taken == Err(Reason::OutOfWindow) {
                        report.late_refused += 1;
                        tracing::debug!(from, scan, late_refused = report.late_refused,
                            "a peer frame too late to fold in");
                    }
                    intake.admit(taken);
                }
                Some(Event::Sample { topic: topic @ Topic::LinkClosed { to }, bytes }) => {
                    let Some(m) = intake.take::<wire::LinkClosed>(&topic, &bytes) else {
                        continue;
                    };
                    if m.body.to != to || to != id {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    let listed = m.body.reports.iter().map(|r| (r.auv, r.scan)).collect();
                    intake.admit(inbox.on_closed(m.header.scan, listed));
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node: who, alive }) => {
                    if !alive {
                        tracing::info!(node = %who, "gone");

                    }
                    if members.on_member(who, alive) {
                        let nav = wire::Nav { auv: id, pose: pose_to_wire(agent.pose()), speed_mps: speed };
                        out.put(&Topic::Nav { auv: id }, 0, nav).await?;
                        tracing::info!("every node is up: ready");
                    }
                }
            },
        }
    }
    report.misses = inbox.misses().clone();
    report.unclosed = inbox.unclosed();
    report.overflowed = inbound.overflowed();
    inbound.add_door_counts(&mut intake);
    report.decode = intake.decode;
    report.rejected = intake.rejected;
    Ok(report)
}
