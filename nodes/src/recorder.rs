//! The recorder node: collects truth, navigation, contacts, filter summaries, plans and
//! particle snapshots into the engine's per-scan records ([`crate::recording::Recording`])
//! and writes the same files and figures as `auvnet run`, through `auvnet_report`.
//!
//! It writes when every scan is whole, or when the source says the schedule is over
//! ([`wire::RunEnd`]): then, after a short grace for messages still in flight, with the rows
//! the live AUVs sent (a dead AUV's rows are missing from its last scans, and counted).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use auvnet_msgs::{self as wire, DecodeStats, NodeName, Pattern, Topic};
use auvnet_report::{write_run, RunFiles};
use auvnet_science::engine::summarize;
use auvnet_science::link::links_csv;
use tokio::sync::watch;
use zenoh::Session;

use crate::convert::{
    contacts_from_wire, estimate_from_wire, link_stats_from_wire, pose_from_wire,
    position_from_wire, state_from_wire,
};
use crate::net::{
    decode_counted, shutdown_requested, sleep_until, Event, Inbound, Membership, NodeConfig,
    NodeError,
};
use crate::recording::Recording;

/// The recorder's configuration: the run and where to write.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    pub node: NodeConfig,
    pub out: PathBuf,
}

/// What the recorder did.
#[derive(Debug, Clone, Default)]
pub struct RecorderReport {
    /// Whether every scan was recorded and the files written.
    pub complete: bool,
    pub scans: u64,
    pub incomplete_scans: Vec<u64>,
    pub dropped: u64,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    pub rejected: u64,
    /// Per AUV, scans written without its row (it was dead or late at the end).
    pub missing: BTreeMap<u32, u64>,
}

/// How long after the end of the schedule the recorder still takes messages: the AUVs'
/// last summaries are published before the navigation the source waited for, but travel
/// on other links.
const END_GRACE: Duration = Duration::from_millis(300);

/// Runs the recorder until every scan is recorded, or the schedule is over, and then
/// writes the files; at shutdown before either it writes nothing and reports the
/// incomplete scans.
pub async fn run(
    config: RecorderConfig,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RecorderReport, NodeError> {
    let node = &config.node;
    let run = &node.run;
    let me = NodeName::recorder();
    let keys = [
        Topic::Truth.key(run),
        Topic::End.key(run),
        Pattern::AllNav.key_expr(run),
        Pattern::AllContacts.key_expr(run),
        Pattern::AllSummaries.key_expr(run),
        Pattern::AllPlans.key_expr(run),
        Pattern::AllSnapshots.key_expr(run),
        Topic::LinkStats.key(run),
    ];
    let mut inbound = Inbound::declare(&session, run, &keys, &me).await?;
    let mut members = Membership::new(node.members());
    let plans = node.strategy.horizon(&node.scenario.planner).is_some();
    let mut recording = Recording::new(
        node.scenario.scans,
        node.fleet(),
        plans,
        &node.scenario.report.snapshot_scans,
    );
    let mut report = RecorderReport::default();
    let mut decode = DecodeStats::default();
    let stats = &mut decode;
    let mut end_due: Option<Instant> = None;
    // The channel's latest cumulative link counts, with the last scan they include.
    let mut links: Option<(u64, wire::LinkStats)> = None;
    let mut ended = false;
    let scans = node.scenario.scans;
    let links_final = |links: &Option<(u64, wire::LinkStats)>| {
        links.as_ref().is_some_and(|(scan, _)| *scan >= scans)
    };
    while !(recording.is_complete() && links_final(&links)) {
        if end_due.is_some_and(|due| Instant::now() >= due) {
            recording.finish();
            ended = true;
            break;
        }
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(end_due) => {}
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic, bytes }) => match topic {
                    Topic::Truth => {
                        if let Some(m) = decode_counted::<wire::Truth>(&bytes, &topic, stats) {
                            let hits = m.body.target_contacts.iter().map(|t| (t.auv, t.contact as usize));
                            recording.on_truth(m.header.scan, m.body.target.map(state_from_wire), hits);
                        }
                    }
                    Topic::LinkStats => {
                        if let Some(m) = decode_counted::<wire::LinkStats>(&bytes, &topic, stats) {
                            if links.as_ref().is_none_or(|(scan, _)| m.header.scan >= *scan) {
                                links = Some((m.header.scan, m.body));
                            }
                        }
                    }
                    Topic::End => {
                        if decode_counted::<wire::RunEnd>(&bytes, &topic, stats).is_some() && end_due.is_none() {
                            end_due = Some(Instant::now() + END_GRACE);
                        }
                    }
                    Topic::Nav { auv } => {
                        if let Some(m) = decode_counted::<wire::Nav>(&bytes, &topic, stats) {
                            if m.body.auv == auv {
                                recording.on_nav(auv, m.header.scan, pose_from_wire(m.body.pose));
                            } else {
                                report.rejected += 1;
                            }
                        }
                    }
                    Topic::Contacts { auv } => {
                        if let Some(m) = decode_counted::<wire::Contacts>(&bytes, &topic, stats) {
                            if m.body.auv == auv {
                                recording.on_contacts(auv, m.header.scan, contacts_from_wire(&m.body.contacts));
                            } else {
                                report.rejected += 1;
                            }
                        }
                    }
                    Topic::Summary { auv } => {
                        if let Some(m) = decode_counted::<wire::FilterSummary>(&bytes, &topic, stats) {
                            if m.body.auv == auv {
                                recording.on_summary(auv, estimate_from_wire(m.header.scan, &m.body));
                            } else {
                                report.rejected += 1;
                            }
                        }
                    }
                    Topic::Plan { auv } => {
                        if let Some(m) = decode_counted::<wire::Plan>(&bytes, &topic, stats) {
                            if m.body.auv == auv {
                                recording.on_plan(auv, m.header.scan, m.body.expected_cost);
                            } else {
                                report.rejected += 1;
                            }
                        }
                    }
                    Topic::Snapshot { auv } => {
                        if let Some(m) = decode_counted::<wire::Snapshot>(&bytes, &topic, stats) {
                            if m.body.auv == auv {
                                let positions = m.body.positions.iter().map(|&p| position_from_wire(p)).collect();
                                recording.on_snapshot(auv, m.header.scan, m.body.presence, positions);
                            } else {
                                report.rejected += 1;
                            }
                        }
                    }
                    _ => report.rejected += 1,
                },
                Some(Event::BadKey(_)) => report.rejected += 1,
                Some(Event::Member { node, alive }) => {
                    if !alive {
                        tracing::info!(%node, "gone");
                    }
                    members.on_member(node, alive);
                }
            },
        }
    }
    report.decode = decode;
    report.scans = recording.records().len() as u64;
    report.incomplete_scans = recording.incomplete_scans();
    report.dropped = recording.dropped();
    report.missing = recording.missing().clone();
    if recording.is_complete() {
        if links.is_none() {
            tracing::warn!("no link counts from the channel: links.csv has no rows");
        }
        let links = links
            .map(|(_, l)| link_stats_from_wire(&l))
            .unwrap_or_default();
        write_outputs(&config, &recording, &links_csv(&links))?;
        report.complete = true;
        if report.missing.is_empty() {
            tracing::info!(scans = report.scans, out = %config.out.display(), "records written");
        } else {
            tracing::warn!(scans = report.scans, missing = ?report.missing, out = %config.out.display(),
                "records written without the rows of AUVs that were gone or late");
        }
    } else {
        tracing::warn!(
            scans = report.scans,
            ended,
            incomplete = ?report.incomplete_scans,
            "stopped before the run was complete: nothing written"
        );
    }
    inbound.withdraw();
    report.overflowed = inbound.overflowed();
    Ok(report)
}

fn write_outputs(
    config: &RecorderConfig,
    recording: &Recording,
    links_csv: &str,
) -> Result<(), NodeError> {
    let node = &config.node;
    let records = recording.records();
    let summary = summarize(
        &node.scenario.name,
        node.strategy,
        node.seed,
        node.scenario.report.declaration_threshold,
        records,
    );
    write_run(
        &config.out,
        &RunFiles {
            scenario: &node.scenario,
            strategy: node.strategy,
            seed: node.seed,
            records,
            snapshots: recording.snapshots(),
            summary: &summary,
            links_csv: Some(links_csv),
        },
    )?;
    Ok(())
}
