//! The source node: owns the scan schedule and simulated time, and pings. When the
//! schedule is over it says so ([`RunEnd`], repeated until the recorder is gone, so that a
//! recorder that missed one still hears it).
//!
//! It also answers queries on the ping's key with its last ping (the header's scan is the
//! last scan pinged). A rejoining AUV asks with `?for=<id>` before it takes a replica: the
//! query counts as its token being back ([`Schedule::on_back`]), so that from the answer
//! on no scan past the one answered is pinged without it (up to the deadline), and a
//! peer's replica of an earlier scan is known to be stale.
//!
//! Restarted with `--rejoin --checkpoint DIR` ([`crate::resume`]) it takes up its schedule
//! from `DIR/source.json`, written before each ping and at the end, pings its last scan
//! again (a world that already has it refuses it as a duplicate) and waits, up to a
//! deadline, for the live AUVs' navigation, which they publish again on seeing it back.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use auvnet_msgs::{AuvMisses, DecodeStats, Nav, NodeName, Pattern, Ping, RunEnd, Topic};

use crate::admission::{Reason, Rejections};
use tokio::sync::watch;
use zenoh::Session;

use crate::convert::position_to_wire;
use crate::net::{
    shutdown_requested, sleep_until, Departure, Event, Inbound, Intake, Membership, NodeConfig,
    NodeError, Outbox,
};
use crate::resume::Resume;
use crate::schedule::{Action, RejoinAsks, Schedule, ScheduleState};

/// What the source did.
#[derive(Debug, Clone, Default)]
pub struct SourceReport {
    pub pinged: u64,
    pub finished: bool,
    pub misses: BTreeMap<u32, u64>,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    /// Messages refused, by reason.
    pub rejected: Rejections,
}

/// How often the end of the schedule is repeated while the recorder is still there.
const END_REPEAT: Duration = Duration::from_millis(500);

/// Runs the source until the schedule is finished and the recorder is gone, or shutdown.
pub async fn run(
    config: NodeConfig,
    resume: Resume,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<SourceReport, NodeError> {
    let me = NodeName::source();
    let keys = [
        Pattern::AllNav.key_expr(&config.run),
        Topic::Written.key(&config.run),
    ];
    let mut inbound =
        Inbound::declare(&session, &config.run, &keys, &me, &config.members()).await?;
    let mut out = Outbox::new(session.clone(), &config, me);
    let mut members = Membership::new(config.members());
    let mut intake = Intake::new(&config);
    let mut schedule = if config.realtime {
        Schedule::realtime(config.scenario.scans, config.scan_deadline, config.fleet())
    } else {
        Schedule::new(config.scenario.scans, config.scan_deadline, config.fleet())
    };
    let ping = Ping {
        source: position_to_wire(config.scenario.source_position()),
    };
    let mut report = SourceReport::default();
    // The last ping again, once the world's token is seen: put at start-up, before the
    // peers know this session's routes, it could be lost, and the world takes no ping
    // beyond the one after its last, so the run would wait out every deadline after it.
    let mut reping: Option<u64> = None;
    if let Some(state) = resume.load::<ScheduleState>(&config, "source")? {
        schedule = schedule
            .resumed(state, Instant::now())
            .map_err(|e| NodeError::Output(format!("source checkpoint: {e}")))?;
        members = members.resumed();
        report.pinged = schedule.pinged();
        tracing::info!(pinged = report.pinged, misses = ?schedule.misses(), "resumed from the checkpoint");
        if report.pinged > 0 && schedule.state().finished {
            report.finished = true;
        } else if report.pinged > 0 {
            reping = Some(report.pinged);
        }
    }
    let mut due = None;
    let queryable = session
        .declare_queryable(Topic::Ping.key(&config.run))
        .await
        .map_err(crate::net::zerr)?;
    let mut answered = 0u64;
    let mut departure = Departure::starting(&members, Instant::now());
    let mut asks = RejoinAsks::new(config.scan_deadline);
    loop {
        if departure.should_leave(Instant::now()) {
            break;
        }
        for auv in asks.expired(Instant::now(), report.pinged) {
            tracing::info!(
                auv,
                "asked for it, but its token never came: not waited for"
            );
            schedule.on_gone(auv);
        }
        if let Some(scan) = reping.filter(|_| members.is_alive(&NodeName::world())) {
            out.put(&Topic::Ping, scan, ping).await?;
            reping = None;
        }
        if members.complete() && !report.finished {
            loop {
                match schedule.poll(Instant::now()) {
                    Action::Ping(scan) => {
                        tracing::debug!(scan, "ping");
                        // Written first: killed before the ping is out, it pings it again.
                        resume.save(&config, "source", &schedule.state())?;
                        out.put(&Topic::Ping, scan, ping).await?;
                        report.pinged = scan;
                        // A restarted source's membership is complete on the recorder's
                        // token alone: a ping put before the world's token is seen may reach
                        // no world (no route to it yet), and the world takes no ping beyond
                        // the one after its last, so the run would stall for good. It goes
                        // again once the token is seen (the world drops a duplicate).
                        reping = (!members.is_alive(&NodeName::world())).then_some(scan);
                    }
                    Action::Finished => {
                        resume.save(&config, "source", &schedule.state())?;
                        report.finished = true;
                        tracing::info!(scans = report.pinged, misses = ?schedule.misses(), "schedule finished");
                        due = None;
                        break;
                    }
                    Action::Wait(at) => {
                        due = at;
                        break;
                    }
                }
            }
        }
        if report.finished && members.complete() && !departure.written() {
            // Repeated until the recorder says it has written the run: a recorder killed
            // and restarted meanwhile still hears it.
            let misses = schedule
                .misses()
                .iter()
                .map(|(&auv, &misses)| AuvMisses { auv, misses })
                .collect();
            out.put(&Topic::End, report.pinged, RunEnd { misses })
                .await?;
            due = Some(Instant::now() + END_REPEAT);
        }
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(due) => {}
            _ = sleep_until(departure.due()) => {}
            _ = sleep_until(asks.due()) => {}
            query = queryable.recv_async() => {
                let Ok(query) = query else { continue };
                let asker = query.parameters().get("for").and_then(|a| a.parse::<u32>().ok());
                if let Some(auv) = asker.filter(|_| members.complete() && !report.finished) {
                    if members.is_alive(&NodeName::auv(auv)) {
                        schedule.on_back(auv);
                    } else if asks.on_ask(auv, Instant::now(), report.pinged) {
                        tracing::info!(auv, pinged = report.pinged, "asked by a rejoining AUV: waiting for it again");
                        schedule.on_back(auv);
                    } else {
                        tracing::debug!(auv, pinged = report.pinged, "an ask for an AUV whose asks came to nothing: not heard yet");
                    }
                }
                let header = auvnet_msgs::Header {
                    run: config.run.clone(),
                    sender: NodeName::source(),
                    seq: answered,
                    scan: report.pinged,
                    sim_time_s: config.sim_time_s(report.pinged),
                };
                let bytes = auvnet_msgs::encode(&auvnet_msgs::Envelope::new(header, ping))?;
                if let Err(e) = query.reply(Topic::Ping.key(&config.run), bytes).await {
                    tracing::warn!(error = %e, "could not answer a query for the last ping");
                }
                answered += 1;
            }
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: topic @ Topic::Nav { auv }, bytes }) => {
                    if let Some(nav) = intake.take::<Nav>(&topic, &bytes) {
                        if nav.body.auv != auv {
                            intake.refuse(Reason::WrongId);
                        } else if let Err(reason) = schedule.on_done(auv, nav.header.scan) {
                            tracing::debug!(auv, scan = nav.header.scan, %reason, "refused a navigation");
                            intake.refuse(reason);
                        }
                    }
                }
                Some(Event::Sample { topic: Topic::Written, bytes }) => {
                    if intake.take::<RunEnd>(&Topic::Written, &bytes).is_some() {
                        departure.on_written();
                    }
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node, alive }) => {
                    if let Some(auv) = node.auv_id().filter(|_| alive) {
                        asks.on_token(auv);
                    }
                    if !alive {
                        tracing::info!(%node, "gone");
                        if let Some(auv) = node.auv_id() {
                            schedule.on_gone(auv);
                        }
                    } else if let Some(auv) = node.auv_id().filter(|_| members.complete()) {
                        tracing::info!(%node, "back");
                        schedule.on_back(auv);
                    }
                    let recorder = node == NodeName::recorder();
                    if members.on_member(node, alive) {
                        tracing::info!("every node is up");
                    }
                    if recorder && members.complete() {
                        departure.on_recorder(alive, Instant::now());
                    }
                }
            },
        }
    }
    report.misses = schedule.misses().clone();
    report.overflowed = inbound.overflowed();
    inbound.add_door_counts(&mut intake);
    report.decode = intake.decode;
    report.rejected = intake.rejected;
    Ok(report)
}
