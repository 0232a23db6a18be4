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
//!
//! Rejoining: every AUV serves its replica on `auv/<id>/replica` (a queryable; the reply
//! carries the asker's last navigation, which it hears on `auv/*/nav`) and, with
//! `--checkpoint DIR`, writes it after every scan to `DIR/auv-<id>.replica` (a temporary
//! file renamed over the last). Started with `--rejoin`, an AUV comes up in a running
//! fleet: its token is up at once (the source then waits for it), it asks its peers for
//! their replicas ([`crate::rejoin::choose`] picks one), takes its own checkpoint where
//! no peer answers or the prior without one, says which on `auv/<id>/rejoin`, and goes on
//! from the scan after its replica's. A checkpoint older than the fleet is brought to the
//! fleet's scan (the last its peers' navigation named) by coasting over the gap.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use auvnet_msgs::{self as wire, DecodeStats, NodeName, Pattern, Topic};
use auvnet_science::agent::{AuvAgent, ContactReport, Mission, NavState};
use auvnet_science::engine;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{
    cloud_to_wire, contacts_from_wire, estimate_to_wire, plan_to_wire, pose_from_wire,
    pose_to_wire, position_to_wire, replica_from_wire, replica_to_wire, report_from_wire,
    report_to_wire,
};
use crate::inbox::Inbox;
use crate::net::{
    shutdown_requested, sleep_until, Departure, Event, Inbound, Intake, Membership, NodeConfig,
    NodeError, Outbox,
};
use crate::rejoin::{choose, Choice, Offer};

/// The AUV node's configuration: the run and which AUV it is.
#[derive(Debug, Clone)]
pub struct AuvConfig {
    pub node: NodeConfig,
    pub auv: u32,
    /// Where its replica is written after every scan (and read from on a rejoin).
    pub checkpoint: Option<PathBuf>,
    /// It was restarted: it joins the fleet where it is instead of at scan 0.
    pub rejoin: bool,
    /// Whether it answers a rejoining peer's query for its replica.
    pub serve_replica: bool,
}

impl crate::net::OfRun for AuvConfig {
    fn run_config(&self) -> &NodeConfig {
        &self.node
    }
}

/// How long a rejoining AUV waits for its peers' replicas per query, and how many times
/// it asks while they are all mid-scan.
const REPLICA_WAIT: Duration = Duration::from_millis(1500);
const REPLICA_TRIES: u32 = 20;

/// How long a rejoining AUV from a checkpoint listens for its peers' navigation to learn
/// the fleet's scan.
const FLEET_SCAN_WAIT: Duration = Duration::from_secs(3);

/// The checkpoint file of AUV `auv` in `dir`.
pub fn checkpoint_path(dir: &std::path::Path, auv: u32) -> PathBuf {
    dir.join(format!("auv-{auv}.replica"))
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
    /// Where its replica came from, if it rejoined.
    pub rejoined: Option<wire::RejoinFrom>,
    /// Replica queries it answered.
    pub served: u64,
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
    // The last navigation of every AUV, as heard: what a rejoining peer is told of its own.
    let mut navs: BTreeMap<u32, wire::NavFix> = BTreeMap::new();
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
    let mut keys = keys;
    keys.push(Pattern::AllNav.key_expr(run));
    keys.push(Topic::Written.key(run));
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
    let mut departure = Departure::default();
    let scans = node.scenario.scans;
    let mut deferred: VecDeque<Event> = VecDeque::new();
    // The last navigation and own report this AUV published: again when a source, world,
    // channel or recorder comes back (restarted), which missed them.
    let mut last_nav: Option<(u64, wire::Nav)> = None;
    let mut last_report: Option<wire::ContactReport> = None;
    if config.rejoin {
        let rejoined = rejoin(
            &config,
            &session,
            &mission,
            &mut inbound,
            &mut intake,
            &mut navs,
            &mut deferred,
        )
        .await?;
        agent = rejoined.agent;
        report.scans = rejoined.scan;
        report.rejoined = Some(rejoined.from);
        inbox = inbox.resuming_at(rejoined.scan + 1);
        // Complete once the recorder's token is seen: whoever else is up, the run is on.
        members = Membership::new(node.members()).resumed();
        departure = Departure::rejoining(Instant::now());
        let body = wire::Rejoin {
            auv: id,
            from: rejoined.from,
            peer: rejoined.peer,
            replica_scan: rejoined.replica_scan,
        };
        out.put(&Topic::Rejoin { auv: id }, rejoined.scan + 1, body)
            .await?;
        let nav = wire::Nav {
            auv: id,
            pose: pose_to_wire(agent.pose()),
            speed_mps: speed,
        };
        out.put(&Topic::Nav { auv: id }, rejoined.scan, nav).await?;
        last_nav = Some((rejoined.scan, nav));
        tracing::info!(from = rejoined.from.name(), peer = ?rejoined.peer, scan = rejoined.scan,
            replica_scan = rejoined.replica_scan, "rejoined");
    }
    let queryable = if config.serve_replica {
        Some(
            session
                .declare_queryable(Topic::Replica { auv: id }.key(run))
                .await
                .map_err(crate::net::zerr)?,
        )
    } else {
        None
    };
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
            let per_scan = node.scenario.recording.particles_per_scan;
            if per_scan > 0 && !node.scenario.report.snapshot_scans.contains(&ready.scan) {
                // The recording's cloud, drawn as the engine draws it (see `engine::cloud`).
                let cloud = engine::cloud(ready.scan, &agent, per_scan);
                out.put(
                    &Topic::Particles { auv: id },
                    ready.scan,
                    cloud_to_wire(id, &cloud.points),
                )
                .await?;
            }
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
            last_nav = Some((ready.scan, nav));
            report.scans = ready.scan;
            if let Some(dir) = &config.checkpoint {
                let fix = wire::NavFix {
                    scan: ready.scan,
                    nav,
                };
                let body =
                    replica_to_wire(id, node.seed, false, &agent.replica(ready.scan), Some(fix));
                write_checkpoint(&checkpoint_path(dir, id), node, id, ready.scan, body)?;
            }
            tracing::debug!(
                scan = ready.scan,
                presence = step.estimate.presence,
                "fused"
            );
        }
        // Done with the last scan, or behind when the recorder has written the run.
        if departure.should_leave(Instant::now()) {
            if !departure.written() {
                tracing::warn!(
                    scans = report.scans,
                    "no recorder for {} s (the run is over, or was never there): leaving",
                    crate::net::RECORDER_RETURN.as_secs()
                );
            } else if report.scans < scans {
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
            _ = sleep_until(departure.due()) => {}
            query = next_query(queryable.as_ref()) => {
                let Some(query) = query else { continue };
                let asker = query
                    .parameters()
                    .get("for")
                    .and_then(|a| a.parse::<u32>().ok());
                let nav = asker.and_then(|a| navs.get(&a).copied());
                let body = replica_to_wire(id, node.seed, inbox.busy(), &agent.replica(report.scans), nav);
                let header = wire::Header {
                    run: run.clone(),
                    sender: NodeName::auv(id),
                    seq: report.served,
                    scan: report.scans,
                    sim_time_s: node.sim_time_s(report.scans),
                };
                let bytes = wire::encode(&wire::Envelope::new(header, body))?;
                if let Err(e) = query.reply(Topic::Replica { auv: id }.key(run), bytes).await {
                    tracing::warn!(error = %e, "could not answer a replica query");
                }
                report.served += 1;
            }
            event = next_event(&mut deferred, &mut inbound) => match event {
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
                        let body = report_to_wire(&own);
                        out.put(&Topic::Report { auv: id }, scan, body.clone()).await?;
                        last_report = Some(body);
                    }
                }
                Some(Event::Sample { topic: topic @ Topic::LinkReport { from, to }, bytes }) => {
                    let Some((delivered, peer)) = take_peer_report(&mut intake, &topic, &bytes, from, to, id) else {
                        continue;
                    };
                    intake.admit(inbox.on_peer(delivered, peer));
                }
                Some(Event::Sample { topic: topic @ Topic::ModemReport { to, from }, bytes }) => {
                    let Some((_, peer)) = take_peer_report(&mut intake, &topic, &bytes, from, to, id) else {
                        continue;
                    };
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
                Some(Event::Sample { topic: topic @ Topic::Nav { auv }, bytes }) => {
                    take_nav(&mut intake, &mut navs, &topic, auv, &bytes);
                }
                Some(Event::Sample { topic: Topic::Written, bytes }) => {
                    if intake.take::<wire::RunEnd>(&Topic::Written, &bytes).is_some() {
                        departure.on_written();
                    }
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node: who, alive }) => {
                    if !alive {
                        tracing::info!(node = %who, "gone");

                    }
                    let back = alive
                        && members.complete()
                        && [NodeName::source(), NodeName::world(), NodeName::channel(), NodeName::recorder()]
                            .contains(&who);
                    let channel = who == NodeName::channel();
                    if members.on_member(who.clone(), alive) && !config.rejoin {
                        let nav = wire::Nav { auv: id, pose: pose_to_wire(agent.pose()), speed_mps: speed };
                        out.put(&Topic::Nav { auv: id }, 0, nav).await?;
                        last_nav = Some((0, nav));
                        tracing::info!("every node is up: ready");
                    }
                    if who == NodeName::recorder() && members.complete() {
                        departure.on_recorder(alive, Instant::now());
                    }
                    if back {
                        tracing::info!(node = %who, "back: publishing the last navigation and report again");
                        if let Some((scan, nav)) = last_nav {
                            out.put(&Topic::Nav { auv: id }, scan, nav).await?;
                        }
                        if let Some(body) = last_report.as_ref().filter(|_| channel) {
                            out.put(&Topic::Report { auv: id }, body.scan, body.clone()).await?;
                        }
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

/// The next event: one put aside while rejoining first.
async fn next_event(deferred: &mut VecDeque<Event>, inbound: &mut Inbound) -> Option<Event> {
    match deferred.pop_front() {
        Some(event) => Some(event),
        None => inbound.next().await,
    }
}

/// The next replica query, or never without a queryable.
async fn next_query(
    queryable: Option<
        &zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    >,
) -> Option<zenoh::query::Query> {
    match queryable {
        Some(q) => q.recv_async().await.ok(),
        None => std::future::pending().await,
    }
}

/// A peer's report delivered to AUV `id` on a link or modem key from `from` to `to`:
/// decoded, its ids against the key's, its numbers plausible; with the header's scan.
fn take_peer_report(
    intake: &mut Intake,
    topic: &Topic,
    bytes: &[u8],
    from: u32,
    to: u32,
    id: u32,
) -> Option<(u64, ContactReport)> {
    let m = intake.take::<wire::ContactReport>(topic, bytes)?;
    if m.body.auv != from || from == id || to != id {
        intake.refuse(Reason::WrongId);
        return None;
    }
    intake.admit(intake.plausible.report(&m.body))?;
    Some((m.header.scan, report_from_wire(&m.body)))
}

/// A peer's navigation, kept as the last heard of it (checked and counted like the rest).
fn take_nav(
    intake: &mut Intake,
    navs: &mut BTreeMap<u32, wire::NavFix>,
    topic: &Topic,
    auv: u32,
    bytes: &[u8],
) {
    let Some(m) = intake.take::<wire::Nav>(topic, bytes) else {
        return;
    };
    if m.body.auv != auv {
        intake.refuse(Reason::WrongId);
        return;
    }
    if intake.admit(intake.plausible.pose(&m.body.pose)).is_none() {
        return;
    }
    let fix = wire::NavFix {
        scan: m.header.scan,
        nav: m.body,
    };
    let newer = navs.get(&auv).is_none_or(|n| n.scan <= fix.scan);
    if newer {
        navs.insert(auv, fix);
    }
}

/// Writes AUV `auv`'s replica after `scan` to `path`: a temporary file beside it, then a
/// rename over the last, so that a crash leaves the old checkpoint or the new, never half.
fn write_checkpoint(
    path: &std::path::Path,
    node: &NodeConfig,
    auv: u32,
    scan: u64,
    body: wire::Replica,
) -> Result<(), NodeError> {
    let header = wire::Header {
        run: node.run.clone(),
        sender: NodeName::auv(auv),
        seq: scan,
        scan,
        sim_time_s: node.sim_time_s(scan),
    };
    let bytes = wire::encode(&wire::Envelope::new(header, body))?;
    let err = |source| NodeError::Write {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let tmp = path.with_extension("replica.tmp");
    std::fs::write(&tmp, &bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// AUV `auv`'s checkpoint in `path`, if there is one of this run: (scan, replica). A file
/// that is not one (undecodable, another run's, another AUV's, another seed's) is logged
/// and left aside.
fn read_checkpoint(
    path: &std::path::Path,
    node: &NodeConfig,
    auv: u32,
) -> Option<(u64, wire::Replica)> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "checkpoint unreadable");
            return None;
        }
    };
    match wire::decode::<wire::Replica>(&bytes) {
        Ok(m)
            if m.header.run == node.run
                && m.header.sender == NodeName::auv(auv)
                && m.body.auv == auv
                && m.body.seed == node.seed =>
        {
            Some((m.header.scan, m.body))
        }
        Ok(m) => {
            tracing::warn!(path = %path.display(), sender = %m.header.sender, "a checkpoint of another run or AUV: left aside");
            None
        }
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "checkpoint undecodable: left aside");
            None
        }
    }
}

/// What a rejoin came to.
struct Rejoined {
    agent: AuvAgent,
    /// The scan its replica stands at now (it fuses the next).
    scan: u64,
    replica_scan: u64,
    from: wire::RejoinFrom,
    peer: Option<u32>,
}

/// Asks the peers for their replicas and makes this AUV's agent from the best answer, its
/// checkpoint, or the prior ([`crate::rejoin::choose`]). Events that arrive meanwhile are
/// put aside for the main loop, the navigation taken in.
async fn rejoin(
    config: &AuvConfig,
    session: &Session,
    mission: &std::sync::Arc<Mission>,
    inbound: &mut Inbound,
    intake: &mut Intake,
    navs: &mut BTreeMap<u32, wire::NavFix>,
    deferred: &mut VecDeque<Event>,
) -> Result<Rejoined, NodeError> {
    let node = &config.node;
    let id = config.auv;
    let run = &node.run;
    let checkpoint = config
        .checkpoint
        .as_ref()
        .and_then(|dir| read_checkpoint(&checkpoint_path(dir, id), node, id));
    let fleet_at = fleet_pinged(session, node, id, intake).await?;
    tracing::debug!(?fleet_at, "the source's last ping");
    let selector = format!("{}?for={id}", Pattern::AllReplicas.key_expr(run));
    let mut tries = 0;
    let choice = loop {
        tries += 1;
        let replies = session
            .get(selector.as_str())
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(REPLICA_WAIT)
            .await
            .map_err(crate::net::zerr)?;
        let mut offers = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let topic = match Topic::parse(sample.key_expr().as_str()) {
                Ok((r, topic @ Topic::Replica { .. })) if &r == run => topic,
                _ => {
                    intake.refuse(Reason::UnexpectedKey);
                    continue;
                }
            };
            let Topic::Replica { auv: peer } = topic else {
                continue;
            };
            let bytes = sample.payload().to_bytes();
            let Some(m) = intake.take::<wire::Replica>(&topic, &bytes) else {
                continue;
            };
            if m.body.auv != peer || peer == id || m.body.seed != node.seed {
                intake.refuse(Reason::WrongId);
                continue;
            }
            // As for the ping: a replica past the run's end would have this AUV go on from
            // a scan that never comes (u64::MAX: the next scan overflows).
            if m.header.scan > node.scenario.scans {
                intake.refuse(Reason::OutOfWindow);
                continue;
            }
            offers.push(Offer {
                peer,
                scan: m.header.scan,
                replica: m.body,
            });
        }
        match choose(
            &offers,
            checkpoint.clone(),
            fleet_at,
            node.scenario.scans,
            tries >= REPLICA_TRIES,
        ) {
            Choice::AskAgain => {
                tracing::debug!(offers = offers.len(), "peers mid-scan: asking again");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            other => break other,
        }
    };
    let (from, peer, replica_scan, agent, nav) = match choice {
        Choice::Take {
            from,
            peer,
            scan,
            replica,
        } => {
            let state = replica_from_wire(scan, &replica);
            // The navigation: the peer's word of it, else the checkpoint's.
            let fix = replica
                .nav
                .filter(|n| n.nav.auv == id)
                .or_else(|| checkpoint.as_ref().and_then(|(_, c)| c.nav));
            let nav = fix.map(|f| NavState {
                scan: f.scan,
                pose: pose_from_wire(f.nav.pose),
            });
            match AuvAgent::rejoin(id, mission.clone(), node.strategy, node.seed, state, nav) {
                Ok(agent) => (from, peer, scan, agent, nav),
                Err(error) => {
                    tracing::warn!(%error, from = from.name(), "a replica that does not fit: from the prior");
                    let agent = AuvAgent::new(id, mission.clone(), node.strategy, node.seed)?;
                    (wire::RejoinFrom::Prior, None, 0, agent, None)
                }
            }
        }
        Choice::AskAgain | Choice::Prior => {
            let agent = AuvAgent::new(id, mission.clone(), node.strategy, node.seed)?;
            (wire::RejoinFrom::Prior, None, 0, agent, None)
        }
    };
    let _ = nav;
    let mut agent = agent;
    let mut scan = replica_scan;
    if from != wire::RejoinFrom::Peer {
        // The fleet went on meanwhile: its scan is the source's last ping, or else the last
        // its peers' navigation names.
        let fleet = match fleet_at {
            Some(at) => Some(at),
            None => fleet_scan(node, id, inbound, intake, navs, deferred).await,
        };
        if let Some(fleet) = fleet
            .map(|f| f.min(node.scenario.scans))
            .filter(|&f| f > scan)
        {
            for gap in scan + 1..=fleet {
                agent.coast(gap);
            }
            tracing::info!(
                from = scan,
                to = fleet,
                "coasted over the scans it was down"
            );
            scan = fleet;
        }
    }
    Ok(Rejoined {
        agent,
        scan,
        replica_scan,
        from,
        peer,
    })
}

/// The last scan the source pinged, from its answer to a query on the ping's key (which
/// also makes it wait for this AUV again); None if no source answers.
async fn fleet_pinged(
    session: &Session,
    node: &NodeConfig,
    id: u32,
    intake: &mut Intake,
) -> Result<Option<u64>, NodeError> {
    let selector = format!("{}?for={id}", Topic::Ping.key(&node.run));
    for _ in 0..3 {
        let replies = session
            .get(selector.as_str())
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(REPLICA_WAIT)
            .await
            .map_err(crate::net::zerr)?;
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let bytes = sample.payload().to_bytes();
            let Some(m) = intake.take::<wire::Ping>(&Topic::Ping, &bytes) else {
                continue;
            };
            if m.header.sender != NodeName::source() {
                intake.refuse(Reason::WrongSender);
                continue;
            }
            // A scan past the run's end would have the rejoin coast through scans that never
            // come (u64::MAX: for ever); the sender field is only the answerer's word.
            if m.header.scan > node.scenario.scans {
                intake.refuse(Reason::OutOfWindow);
                continue;
            }
            return Ok(Some(m.header.scan));
        }
    }
    Ok(None)
}

/// The last scan a peer's navigation says it is done with, heard within
/// [`FLEET_SCAN_WAIT`] (none in a fleet of one, or if nobody moves).
async fn fleet_scan(
    node: &NodeConfig,
    id: u32,
    inbound: &mut Inbound,
    intake: &mut Intake,
    navs: &mut BTreeMap<u32, wire::NavFix>,
    deferred: &mut VecDeque<Event>,
) -> Option<u64> {
    let peers = |navs: &BTreeMap<u32, wire::NavFix>| {
        navs.iter()
            .filter(|(&a, _)| a != id)
            .map(|(_, n)| n.scan)
            .max()
    };
    // A peer is quiet while the source waits (up to a scan deadline) for this AUV, so
    // the wait covers two deadlines; the world's next contacts for this AUV also name
    // the fleet's scan (the one before theirs), and are kept for the scan loop.
    let until = tokio::time::Instant::now() + FLEET_SCAN_WAIT.max(2 * node.scan_deadline);
    let mut own_contacts: Option<u64> = None;
    while peers(navs).is_none() && own_contacts.is_none() && node.fleet().len() > 1 {
        let event = match tokio::time::timeout_at(until, inbound.next()).await {
            Ok(Some(event)) => event,
            _ => break,
        };
        match event {
            Event::Sample {
                topic: topic @ Topic::Nav { auv },
                bytes,
            } => take_nav(intake, navs, &topic, auv, &bytes),
            Event::Sample {
                topic: topic @ Topic::Contacts { auv },
                bytes,
            } if auv == id => {
                if let Ok(m) = auvnet_msgs::decode::<wire::Contacts>(&bytes) {
                    own_contacts = m.header.scan.checked_sub(1);
                }
                deferred.push_back(Event::Sample { topic, bytes });
            }
            other => deferred.push_back(other),
        }
    }
    peers(navs).max(own_contacts)
}
