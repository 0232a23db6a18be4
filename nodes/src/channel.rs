//! The channel node: carries contact reports between the AUVs through the scenario's link
//! model ([`crate::routing::Router`]): each delivered report on its directed link's key,
//! then each receiver's list of what to fuse at the scan, and the links' cumulative counts
//! for the recorder.
//!
//! Its link model's draws are keyed by (seed, scan, link), so a restarted channel
//! (`--rejoin --checkpoint DIR`, [`crate::resume`]) decides the next scans as the first
//! would have from its router's state, which it writes to `DIR/channel.json` with each
//! scan's routes before it publishes them. Back, it publishes the last routes again (a
//! receiver refuses what it has as a duplicate) and collects the reports of the next scan,
//! which every AUV publishes again on seeing it back.

use std::time::Instant;

use auvnet_msgs::{self as wire, ContactReport, DecodeStats, NodeName, Pattern, Topic};
use auvnet_science::link::LinkModel;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{link_stats_to_wire, report_from_wire, report_to_wire};
use crate::net::{
    shutdown_requested, sleep_until, Departure, Event, Inbound, Intake, Membership, NodeConfig,
    NodeError, Outbox,
};
use crate::resume::Resume;
use crate::routing::{Route, Router, RouterState};

/// A channel's checkpoint: the router's state after its last decision, and that decision's
/// routes (which may not all be out).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ChannelState {
    router: RouterState,
    pending: Vec<Route>,
}

/// What the channel did.
#[derive(Debug, Clone, Default)]
pub struct ChannelReport {
    pub forwarded: u64,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    /// Messages refused, by reason.
    pub rejected: Rejections,
    pub links: wire::LinkStats,
}

/// Runs the channel until the recorder is gone (after the run started), or shutdown.
pub async fn run(
    config: NodeConfig,
    resume: Resume,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<ChannelReport, NodeError> {
    let me = NodeName::channel();
    let keys = [
        Pattern::AllReports.key_expr(&config.run),
        Topic::Written.key(&config.run),
    ];
    let mut inbound =
        Inbound::declare(&session, &config.run, &keys, &me, &config.members()).await?;
    let mut out = Outbox::new(session.clone(), &config, me);
    let mut members = Membership::new(config.members());
    let mut intake = Intake::new(&config);
    let mission = config.mission()?;
    let fleet = mission.fleet.len();
    let link = LinkModel::new(mission.link.clone(), fleet, config.seed, mission.period_s())?;
    let start = (0..fleet as u32)
        .map(|a| mission.start_pose(a).position)
        .collect();
    // Less than the AUVs wait for the channel's word (half the source's deadline).
    let mut router =
        Router::new(link, start, config.scan_deadline * 2 / 5).carrying(mission.carrier.clone());
    let mut report = ChannelReport::default();
    let mut resumed: Vec<Route> = Vec::new();
    if let Some(state) = resume.load::<ChannelState>(&config, "channel")? {
        router = router
            .resumed(state.router)
            .map_err(|e| NodeError::Output(format!("channel checkpoint: {e}")))?;
        members = members.resumed();
        resumed = state.pending;
        tracing::info!(
            decided = router.decided(),
            pending = resumed.len(),
            "resumed from the checkpoint"
        );
    }
    let mut departure = Departure::starting(&members, Instant::now());
    loop {
        if departure.should_leave(Instant::now()) {
            break;
        }
        let routes = if !resumed.is_empty() {
            std::mem::take(&mut resumed)
        } else {
            let routes = tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(router.due()) => router.poll(Instant::now()),
            _ = sleep_until(departure.due()) => continue,
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: topic @ Topic::Report { auv }, bytes }) => {
                    let Some(env) = intake.take::<ContactReport>(&topic, &bytes) else {
                        continue;
                    };
                    if env.body.auv != auv {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    if intake.admit(intake.plausible.report(&env.body)).is_none() {
                        continue;
                    }
                    match intake.admit(router.on_report(report_from_wire(&env.body), Instant::now())) {
                        Some(routes) => routes,
                        None => continue,
                    }
                }
                Some(Event::Sample { topic: Topic::Written, bytes }) => {
                    if intake.take::<wire::RunEnd>(&Topic::Written, &bytes).is_some() {
                        departure.on_written();
                    }
                    continue;
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                    continue;
                }
                Some(Event::Member { node, alive }) => {
                    let gone = (!alive).then(|| node.auv_id()).flatten();
                    // A token back after the start: a restarted AUV rejoining, whose next
                    // report the scans wait for again.
                    if let Some(auv) = node.auv_id().filter(|_| alive && members.complete()) {
                        router.on_back(auv);
                    }
                    let recorder = node == NodeName::recorder();
                    members.on_member(node, alive);
                    if recorder && members.complete() {
                        departure.on_recorder(alive, Instant::now());
                        if alive && router.decided() > 0 {
                            // A recorder back (restarted) gets the latest counts at once.
                            let stats = link_stats_to_wire(router.counts(), router.cut_contacts());
                            out.put(&Topic::LinkStats, router.decided(), stats).await?;
                        }
                    }
                    match gone {
                        Some(auv) => router.on_gone(auv, Instant::now()),
                        None => continue,
                    }
                }
            },
            };
            if routes.is_empty() {
                continue;
            }
            // Written first: killed while publishing, it publishes these again.
            let state = ChannelState {
                router: router.state(),
                pending: routes,
            };
            resume.save(&config, "channel", &state)?;
            state.pending
        };
        let mut decided = false;
        for route in routes {
            match route {
                Route::Deliver {
                    to,
                    fuse_at,
                    report: r,
                } => {
                    let key = Topic::LinkReport { from: r.auv, to };
                    out.put(&key, fuse_at, report_to_wire(&r)).await?;
                    report.forwarded += 1;
                }
                Route::Closed { to, scan, reports } => {
                    let body = wire::LinkClosed {
                        to,
                        reports: reports
                            .into_iter()
                            .map(|(auv, scan)| wire::ReportId { auv, scan })
                            .collect(),
                    };
                    out.put(&Topic::LinkClosed { to }, scan, body).await?;
                    decided = true;
                }
            }
        }
        // Each scan decided gets its own counts, also when several were decided at once
        // (the recorder's `/link_counts` has one message per scan); the last is stamped
        // with the last scan decided, which the recorder waits for.
        let per_scan = router.take_scan_counts();
        for counts in &per_scan {
            let stats = link_stats_to_wire(&counts.counts, &counts.cut_contacts);
            out.put(&Topic::LinkStats, counts.scan, stats).await?;
        }
        if decided && per_scan.is_empty() {
            // Routes of a checkpoint, published again: the counts are the router's now.
            let stats = link_stats_to_wire(router.counts(), router.cut_contacts());
            out.put(&Topic::LinkStats, router.decided(), stats).await?;
        }
    }
    report.links = link_stats_to_wire(router.counts(), router.cut_contacts());
    report.overflowed = inbound.overflowed();
    inbound.add_door_counts(&mut intake);
    report.decode = intake.decode;
    report.rejected = intake.rejected;
    Ok(report)
}
