//! The channel node: carries contact reports between the AUVs through the scenario's link
//! model ([`crate::routing::Router`]): each delivered report on its directed link's key,
//! then each receiver's list of what to fuse at the scan, and the links' cumulative counts
//! for the recorder.

use std::time::Instant;

use auvnet_msgs::{self as wire, ContactReport, DecodeStats, NodeName, Pattern, Topic};
use auvnet_science::link::LinkModel;
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{link_stats_to_wire, report_from_wire, report_to_wire};
use crate::net::{
    shutdown_requested, sleep_until, Event, Inbound, Intake, Membership, NodeConfig, NodeError,
    Outbox,
};
use crate::routing::{Route, Router};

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
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<ChannelReport, NodeError> {
    let me = NodeName::channel();
    let keys = [Pattern::AllReports.key_expr(&config.run)];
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
    loop {
        if members.complete() && !members.is_alive(&NodeName::recorder()) {
            break;
        }
        let routes = tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(router.due()) => router.poll(Instant::now()),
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
                    members.on_member(node, alive);
                    match gone {
                        Some(auv) => router.on_gone(auv, Instant::now()),
                        None => continue,
                    }
                }
            },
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
        if decided {
            let stats = link_stats_to_wire(router.counts(), router.cut_contacts());
            // Stamped with the last scan decided: the recorder waits for the last one.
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
