//! The world node: the ground truth, and each AUV's contacts at each ping, drawn with
//! `auvnet_science::world::World::contacts` from the pose the AUV reported.
//!
//! Every draw is keyed by (seed, scan, AUV) and the target's track is made from the seed,
//! so a restarted world (`--rejoin --checkpoint DIR`, [`crate::resume`]) needs only its
//! pairing state and the target contacts so far, which it writes to `DIR/world.json`
//! after each change and before it publishes, with what it is about to publish. Back, it
//! publishes those again, asks the source for its last ping (to pair any ping it missed)
//! and takes the poses the AUVs publish again on seeing it back.
//!
//! It answers queries on the truth's key, `truth?from=<scan>`, with every truth out from
//! that scan on (one reply each, as published): a restarted recorder's way to the truths
//! it missed.

use std::collections::BTreeMap;
use std::time::Duration;

use auvnet_msgs::{
    self as wire, DecodeStats, Nav, NodeName, Pattern, Ping, RunEnd, TargetContact, Topic,
};
use auvnet_science::world::World;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{contacts_to_wire, pose_from_wire, state_to_wire};
use crate::net::{
    shutdown_requested, sleep_until, Departure, Event, Inbound, Intake, Membership, NodeConfig,
    NodeError, Outbox,
};
use crate::resume::Resume;
use crate::sensing::{Sensing, SensingState, WorldTask};

/// A world's checkpoint: its pairing, the target contacts drawn per scan, and the tasks
/// whose publications may not all be out.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct WorldState {
    sensing: SensingState,
    hits: Vec<(u64, Vec<(u32, u32)>)>,
    pending: Vec<WorldTask>,
}

/// How long a restarted world waits for the source's last ping.
const LAST_PING_WAIT: Duration = Duration::from_millis(1500);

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
    resume: Resume,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<WorldReport, NodeError> {
    let me = NodeName::world();
    let mission = config.mission()?;
    let world = World::new(&config.scenario, config.seed);
    let keys = [
        Topic::Ping.key(&config.run),
        Topic::End.key(&config.run),
        Topic::Written.key(&config.run),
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
    // What a restarted world publishes first: its checkpoint's pending tasks, then those
    // of the pings it missed.
    let mut resumed: Vec<WorldTask> = Vec::new();
    if let Some(state) = resume.load::<WorldState>(&config, "world")? {
        sensing = sensing
            .resumed(state.sensing)
            .map_err(|e| NodeError::Output(format!("world checkpoint: {e}")))?;
        hits = state
            .hits
            .into_iter()
            .map(|(scan, h)| {
                let h = h
                    .into_iter()
                    .map(|(auv, contact)| TargetContact { auv, contact })
                    .collect();
                (scan, h)
            })
            .collect();
        members = members.resumed();
        resumed = state.pending;
        let pinged =
            crate::resume::last_ping(&session, &config, &mut intake, LAST_PING_WAIT).await?;
        tracing::info!(last_ping = sensing.last_ping(), source = ?pinged, pending = resumed.len(),
            "resumed from the checkpoint");
        for scan in sensing.last_ping() + 1..=pinged.unwrap_or(0) {
            let tasks = intake.admit(sensing.on_ping(scan)).unwrap_or_default();
            resumed.extend(tasks);
        }
    }
    let mut saved: Option<(SensingState, usize)> = None;
    let truths = session
        .declare_queryable(Topic::Truth.key(&config.run))
        .await
        .map_err(crate::net::zerr)?;
    let mut answered = 0u64;
    let mut departure = Departure::starting(&members, std::time::Instant::now());
    loop {
        if departure.should_leave(std::time::Instant::now()) {
            break;
        }
        let tasks = if !resumed.is_empty() {
            std::mem::take(&mut resumed)
        } else {
            tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(departure.due()) => Vec::new(),
            query = truths.recv_async() => {
                let Ok(query) = query else { continue };
                let from = query.parameters().get("from").and_then(|s| s.parse::<u64>().ok()).unwrap_or(1);
                for scan in sensing.truths_out().filter(|&s| s >= from) {
                    let body = wire::Truth {
                        target: world.truth(scan).as_ref().map(state_to_wire),
                        target_contacts: hits.get(&scan).cloned().unwrap_or_default(),
                    };
                    let header = wire::Header {
                        run: config.run.clone(),
                        sender: NodeName::world(),
                        seq: answered,
                        scan,
                        sim_time_s: config.sim_time_s(scan),
                    };
                    answered += 1;
                    let bytes = wire::encode(&wire::Envelope::new(header, body))?;
                    if let Err(e) = query.reply(Topic::Truth.key(&config.run), bytes).await {
                        tracing::warn!(error = %e, "could not answer a query for the truths");
                        break;
                    }
                }
                Vec::new()
            }
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: Topic::Written, bytes }) => {
                    if intake.take::<RunEnd>(&Topic::Written, &bytes).is_some() {
                        departure.on_written();
                    }
                    Vec::new()
                }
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
                    if node == NodeName::recorder() && members.complete() {
                        departure.on_recorder(alive, std::time::Instant::now());
                    }
                    match node.auv_id() {
                        Some(auv) if !alive => sensing.on_gone(auv),
                        _ => Vec::new(),
                    }
                }
            },
            }
        };
        // The target contacts first, then the checkpoint with the tasks, then the
        // publications: killed anywhere, the world comes back with all it had said.
        let draws: Vec<Option<Drawn>> = tasks
            .iter()
            .map(|task| match *task {
                WorldTask::Contacts { auv, scan, pose } => {
                    Some(draw(&world, &config, &mission, auv, scan, pose))
                }
                WorldTask::Truth { .. } => None,
            })
            .collect();
        for (task, drawn) in tasks.iter().zip(&draws) {
            if let (&WorldTask::Contacts { auv, scan, .. }, Some(drawn)) = (task, drawn) {
                if let Some(index) = drawn.target_index {
                    let scan_hits = hits.entry(scan).or_default();
                    if !scan_hits.iter().any(|h| h.auv == auv) {
                        scan_hits.push(TargetContact {
                            auv,
                            contact: index as u32,
                        });
                    }
                }
            }
        }
        if resume.checkpoint.is_some() {
            let state = sensing.state();
            let hit_count = hits.values().map(Vec::len).sum();
            if !tasks.is_empty() || saved.as_ref() != Some(&(state.clone(), hit_count)) {
                let file = WorldState {
                    sensing: state.clone(),
                    hits: hits
                        .iter()
                        .map(|(&s, h)| (s, h.iter().map(|t| (t.auv, t.contact)).collect()))
                        .collect(),
                    pending: tasks.clone(),
                };
                resume.save(&config, "world", &file)?;
                saved = Some((state, hit_count));
            }
        }
        for (task, drawn) in tasks.into_iter().zip(draws) {
            match (task, drawn) {
                (WorldTask::Contacts { auv, scan, .. }, Some(drawn)) => {
                    if drawn.non_finite {
                        // The peers would refuse the whole report: say so here, once, and
                        // publish what they can fuse (nothing heard) instead.
                        tracing::error!(auv, scan, "drew non-finite contacts: publishing none");
                        report.non_finite_contacts += 1;
                    }
                    let body = wire::Contacts {
                        auv,
                        contacts: contacts_to_wire(&drawn.contacts),
                    };
                    out.put(&Topic::Contacts { auv }, scan, body).await?;
                    report.contacts_sent += 1;
                }
                (WorldTask::Contacts { .. }, None) => {}
                (WorldTask::Truth { scan }, _) => {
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

/// AUV `auv`'s contacts at `scan` heard from `pose`: the same draw every time it is made.
/// Contacts that are not finite (a model fault) are all left out, the target's with them.
fn draw(
    world: &World,
    config: &NodeConfig,
    mission: &auvnet_science::agent::Mission,
    auv: u32,
    scan: u64,
    pose: auvnet_science::planner::Pose,
) -> Drawn {
    let drawn = world.contacts(config.seed, scan, auv, pose, &mission.detection);
    let non_finite = drawn
        .contacts
        .iter()
        .any(|c| !(c.range_m.is_finite() && c.bearing_rad.is_finite()));
    if non_finite {
        return Drawn {
            contacts: Vec::new(),
            target_index: None,
            non_finite,
        };
    }
    Drawn {
        contacts: drawn.contacts,
        target_index: drawn.target_index,
        non_finite,
    }
}

/// A draw as the world publishes it.
struct Drawn {
    contacts: Vec<auvnet_science::sensor::Contact>,
    target_index: Option<usize>,
    /// Some contacts were not finite: none are published.
    non_finite: bool,
}
