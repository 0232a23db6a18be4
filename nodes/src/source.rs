//! The source node: owns the scan schedule and simulated time, and pings. When the
//! schedule is over it says so ([`RunEnd`], repeated until the recorder is gone, so that a
//! recorder that missed one still hears it).
//!
//! It also answers queries on the ping's key with its last ping (the header's scan is the
//! last scan pinged). A rejoining AUV asks with `?for=<id>` before it takes a replica: the
//! query counts as its token being back ([`Schedule::on_back`]), so that from the answer
//! on no scan past the one answered is pinged without it (up to the deadline), and a
//! peer's replica of an earlier scan is known to be stale.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use auvnet_msgs::{AuvMisses, DecodeStats, Nav, NodeName, Pattern, Ping, RunEnd, Topic};

use crate::admission::{Reason, Rejections};
use tokio::sync::watch;
use zenoh::Session;

use crate::convert::position_to_wire;
use crate::net::{
    shutdown_requested, sleep_until, Event, Inbound, Intake, Membership, NodeConfig, NodeError,
    Outbox,
};
use crate::schedule::{Action, Schedule};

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
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<SourceReport, NodeError> {
    let me = NodeName::source();
    let keys = [Pattern::AllNav.key_expr(&config.run)];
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
    let mut due = None;
    let queryable = session
        .declare_queryable(Topic::Ping.key(&config.run))
        .await
        .map_err(crate::net::zerr)?;
    let mut answered = 0u64;
    loop {
        if members.complete() && !report.finished {
            loop {
                match schedule.poll(Instant::now()) {
                    Action::Ping(scan) => {
                        tracing::debug!(scan, "ping");
                        out.put(&Topic::Ping, scan, ping).await?;
                        report.pinged = scan;
                    }
                    Action::Finished => {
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
        if report.finished {
            if !members.is_alive(&NodeName::recorder()) {
                break;
            }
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
            query = queryable.recv_async() => {
                let Ok(query) = query else { continue };
                let asker = query.parameters().get("for").and_then(|a| a.parse::<u32>().ok());
                if let Some(auv) = asker.filter(|_| members.complete() && !report.finished) {
                    if !schedule.live().contains(&auv) {
                        tracing::info!(auv, pinged = report.pinged, "asked by a rejoining AUV: waiting for it again");
                    }
                    schedule.on_back(auv);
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
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node, alive }) => {
                    if !alive {
                        tracing::info!(%node, "gone");
                        if let Some(auv) = node.auv_id() {
                            schedule.on_gone(auv);
                        }
                    } else if let Some(auv) = node.auv_id().filter(|_| members.complete()) {
                        tracing::info!(%node, "back");
                        schedule.on_back(auv);
                    }
                    if members.on_member(node, alive) {
                        tracing::info!("every node is up");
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
