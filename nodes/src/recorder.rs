//! The recorder node: collects truth, navigation, contacts, filter summaries, plans and
//! particle snapshots into the engine's per-scan records ([`crate::recording::Recording`])
//! and writes the same files and figures as `auvnet run`, through `auvnet_report`.
//!
//! It writes when every scan is whole, or when the source says the schedule is over
//! ([`wire::RunEnd`]): then, after a short grace for messages still in flight, with the rows
//! the live AUVs sent (a dead AUV's rows are missing from its last scans, and counted).
//! Then it says so on [`Topic::Written`], on which the other nodes leave.
//!
//! It journals what it releases ([`crate::journal`]), so that one killed mid-run and
//! started again with `--rejoin` goes on from its journal.
//!
//! It also takes every node's log lines (`log/<node>`, [`crate::nodelog`]) for the
//! recording's `/log`, at most [`MAX_RECORDED_LOG_LINES`] of them (the rest counted), each
//! at the simulated time of the scan its node was at. Lines that come after the files are
//! written (the nodes' last words) are only in `DIR/logs/`; a restarted recorder has only
//! the lines that came after its restart.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use auvnet_msgs::{self as wire, DecodeStats, NodeName, Pattern, Topic};
use auvnet_report::view::{LogLevel, LogLine, ScanLinks};
use auvnet_report::{write_run, RunFiles};
use auvnet_science::engine::summarize;
use auvnet_science::link::{links_csv, links_csv_with_cut, Encoding};
use tokio::sync::watch;
use zenoh::Session;

use crate::admission::{Reason, Rejections};
use crate::convert::{
    cloud_from_wire, contacts_from_wire, cut_contacts_from_wire, estimate_from_wire,
    link_stats_from_wire, pose_from_wire, position_from_wire, state_from_wire,
};
use crate::net::{
    shutdown_requested, sleep_until, Event, Inbound, Intake, Membership, NodeConfig, NodeError,
};
use crate::recording::Recording;

/// The recorder's configuration: the run and where to write.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    pub node: NodeConfig,
    pub out: PathBuf,
    /// Whether to write `run.mcap`.
    pub mcap: bool,
    /// Where to serve the run live to the Foxglove app, if anywhere.
    pub live: Option<std::net::SocketAddr>,
    /// It was restarted mid-run: it goes on from its journal in `out`.
    pub rejoin: bool,
}

impl crate::net::OfRun for RecorderConfig {
    fn run_config(&self) -> &NodeConfig {
        &self.node
    }
}

/// What the recorder did.
#[derive(Debug, Clone, Default)]
pub struct RecorderReport {
    /// Whether every scan was recorded and the files written.
    pub complete: bool,
    pub scans: u64,
    pub incomplete_scans: Vec<u64>,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    /// Messages refused, by reason (the recording's own refusals included).
    pub rejected: Rejections,
    /// Per AUV, scans written without its row (it was dead or late at the end).
    pub missing: BTreeMap<u32, u64>,
    /// The AUVs that rejoined, as `summary.json` lists them.
    pub rejoins: Vec<auvnet_science::engine::RejoinRecord>,
    /// The nodes' log lines recorded, and those left out (over the recorder's bound, or
    /// dropped at their node for its queue was full).
    pub log_lines: u64,
    pub log_lines_lost: u64,
}

/// The nodes' log lines a recording holds at most (about 200 bytes each in memory): far
/// more than a run logs at INFO (a few per node and scan); beyond it they are counted.
pub const MAX_RECORDED_LOG_LINES: usize = 200_000;

/// How long after the end of the schedule the recorder still takes messages: the AUVs'
/// last summaries are published before the navigation the source waited for, but travel
/// on other links.
const END_GRACE: Duration = Duration::from_millis(300);

/// How long after the last records the recorder waits for the bridges' last counts.
const MODEM_STATS_GRACE: Duration = Duration::from_millis(500);

/// How long after the last records and counts the recorder still takes the nodes' log
/// lines in flight (a node sends each line as soon as it is logged) before it writes.
const LOG_GRACE: Duration = Duration::from_millis(100);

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
        Pattern::AllParticles.key_expr(run),
        Pattern::AllRejoins.key_expr(run),
        Pattern::AllLogs.key_expr(run),
        if node.modem {
            Pattern::AllModemStats.key_expr(run)
        } else {
            Topic::LinkStats.key(run)
        },
    ];
    let mut inbound = Inbound::declare(&session, run, &keys, &me, &node.members()).await?;
    let mut members = Membership::new(node.members());
    let plans = node.strategy.horizon(&node.scenario.planner).is_some();
    let mut recording = Recording::new(
        node.scenario.scans,
        node.fleet(),
        plans,
        &node.scenario.report.snapshot_scans,
    )
    .with_clouds(config.records_clouds());
    let mut report = RecorderReport::default();
    let mut intake = Intake::new(node);
    let mut end_due: Option<Instant> = None;
    let (mut journal, mut journaled) = crate::journal::take_up(
        &config.out,
        node,
        config.rejoin,
        &session,
        &mut recording,
        &mut report.rejoins,
        &mut intake,
    )
    .await?;
    if journaled.ended {
        end_due = Some(Instant::now() + END_GRACE);
    }
    // The channel's latest cumulative link counts, with the last scan they include.
    let mut links: Option<(u64, wire::LinkStats)> = None;
    // Every scan's counts, for the recording's per-scan link counters.
    let mut scan_links: BTreeMap<u64, wire::LinkStats> = BTreeMap::new();
    let mut ended = false;
    let scans = node.scenario.scans;
    let fleet = node.fleet().len() as u32;
    let links_final = |links: &Option<(u64, wire::LinkStats)>| {
        links.as_ref().is_some_and(|(scan, _)| *scan >= scans)
    };
    // Over modems: every bridge's latest counts, and when the records were complete (the
    // last fates and frames come a little after the last summaries).
    let mut modem_stats: BTreeMap<u32, wire::ModemStats> = BTreeMap::new();
    let mut complete_at: Option<Instant> = None;
    let mut logs = NodeLogs::default();
    let mut logs_until: Option<Instant> = None;
    // The mission (its P_D tables) for the recording's P_D map, built once for the live
    // view and the file.
    let mut mission = None;
    let mut live = match config.live {
        None => None,
        Some(at) => {
            Some(crate::live::LiveView::start(at, node, view_mission(&mut mission, &config)).await?)
        }
    };
    loop {
        // The recorder's own lines are at the scan it has recorded.
        crate::nodelog::at_scan(recording.next_scan().saturating_sub(1));
        crate::journal::sync(&mut journal, &recording, &mut journaled.written)?;
        if let Some(live) = &mut live {
            live.show(&recording);
        }
        if recording.is_complete() {
            let done = if node.modem {
                let at = *complete_at.get_or_insert_with(|| Instant::now() + MODEM_STATS_GRACE);
                Instant::now() >= at
            } else {
                links_final(&links)
            };
            if done {
                let at = *logs_until.get_or_insert_with(|| Instant::now() + LOG_GRACE);
                if Instant::now() >= at {
                    break;
                }
            }
        }
        if end_due.is_some_and(|due| Instant::now() >= due) {
            crate::journal::fetch_truths(
                &mut journaled,
                &session,
                node,
                &mut recording,
                &mut intake,
            )
            .await?;
            recording.finish();
            ended = true;
            break;
        }
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(end_due) => {}
            _ = sleep_until(complete_at) => {}
            _ = sleep_until(logs_until) => {}
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic, bytes }) => match topic {
                    Topic::Rejoin { auv } => {
                        if let Some(m) = intake.take::<wire::Rejoin>(&topic, &bytes) {
                            if m.body.auv != auv {
                                intake.refuse(Reason::WrongId);
                            } else if m.header.scan > scans + 1 {
                                intake.refuse(Reason::OutOfWindow);
                            } else {
                                tracing::info!(auv, scan = m.header.scan, from = m.body.from.name(),
                                    peer = ?m.body.peer, "an AUV rejoined");
                                if let Some(live) = &mut live {
                                    live.rejoined(auv, m.header.scan, m.body.from.name());
                                }
                                let rejoin = auvnet_science::engine::RejoinRecord {
                                    auv,
                                    scan: m.header.scan,
                                    from: m.body.from.name().to_owned(),
                                };
                                journal.append(&[crate::journal::Entry::Rejoin(rejoin.clone())])?;
                                report.rejoins.push(rejoin);
                                // Its gap holds back no release (journaled at the loop's top).
                                recording.on_rejoin(auv, m.header.scan);
                            }
                        }
                    }
                    Topic::Truth => {
                        if let Some(m) = intake.take::<wire::Truth>(&topic, &bytes) {
                            let hits = m.body.target_contacts.iter().map(|t| (t.auv, t.contact as usize));
                            recording.on_truth(m.header.scan, m.body.target.map(state_from_wire), hits);
                        }
                    }
                    Topic::LinkStats => {
                        if let Some(m) = intake.take::<wire::LinkStats>(&topic, &bytes) {
                            // Cumulative counts, stamped with the last scan decided: the
                            // latest within the run stands.
                            let scan = m.header.scan;
                            if scan > scans {
                                intake.refuse(Reason::OutOfWindow);
                            } else {
                                let first = keep_scan_links(&mut scan_links, scan, &m.body);
                                if let (Some(live), Some(counts)) = (&mut live, first) {
                                    live.link_counts(&counts);
                                }
                                if links.as_ref().is_none_or(|(latest, _)| scan >= *latest) {
                                    links = Some((scan, m.body));
                                }
                            }
                        }
                    }
                    Topic::Log { node: ref who } => {
                        if let Some(m) = intake.take::<wire::NodeLog>(&topic, &bytes) {
                            let period = node.scenario.target.scan_period_s;
                            for line in logs.take(who, m.body, scans, period, &mut intake) {
                                if let Some(live) = &mut live {
                                    live.node_log(line);
                                }
                            }
                        }
                    }
                    Topic::ModemStats { auv } => {
                        if let Some(m) = intake.take::<wire::ModemStats>(&topic, &bytes) {
                            if m.body.auv != auv || m.body.peers.iter().any(|p| p.peer >= fleet || p.peer == auv) {
                                intake.refuse(Reason::WrongId);
                            } else {
                                // Cumulative: the latest stands.
                                modem_stats.insert(auv, m.body);
                            }
                        }
                    }
                    Topic::End => {
                        if let Some(m) = intake.take::<wire::RunEnd>(&topic, &bytes) {
                            // The source ends the run after its last scan, and only then.
                            if m.header.scan != scans {
                                intake.refuse(Reason::OutOfWindow);
                            } else if end_due.is_none() {
                                // The records released so far go in first, so that the
                                // end names the last of them (checked on reading).
                                crate::journal::sync(&mut journal, &recording, &mut journaled.written)?;
                                let journaled_to = recording.records().last().map_or(0, |r| r.scan);
                                journal.append(&[crate::journal::Entry::End { scan: m.header.scan, journaled: journaled_to }])?;
                                end_due = Some(Instant::now() + END_GRACE);
                            }
                        }
                    }
                    Topic::Nav { auv } => {
                        if let Some(m) = intake.take::<wire::Nav>(&topic, &bytes) {
                            let plausible = intake.plausible.pose(&m.body.pose);
                            if m.body.auv != auv {
                                intake.refuse(Reason::WrongId);
                            } else if intake.admit(plausible).is_some() {
                                recording.on_nav(auv, m.header.scan, pose_from_wire(m.body.pose));
                            }
                        }
                    }
                    Topic::Contacts { auv } => {
                        if let Some(m) = intake.take::<wire::Contacts>(&topic, &bytes) {
                            if m.body.auv == auv {
                                recording.on_contacts(auv, m.header.scan, contacts_from_wire(&m.body.contacts));
                            } else {
                                intake.refuse(Reason::WrongId);
                            }
                        }
                    }
                    Topic::Summary { auv } => {
                        if let Some(m) = intake.take::<wire::FilterSummary>(&topic, &bytes) {
                            if m.body.auv == auv {
                                recording.on_summary(auv, estimate_from_wire(m.header.scan, &m.body));
                            } else {
                                intake.refuse(Reason::WrongId);
                            }
                        }
                    }
                    Topic::Plan { auv } => {
                        if let Some(m) = intake.take::<wire::Plan>(&topic, &bytes) {
                            if m.body.auv == auv {
                                recording.on_plan(auv, m.header.scan, m.body.expected_cost,
                                    m.body.poses.iter().map(|&p| pose_from_wire(p)).collect());
                            } else {
                                intake.refuse(Reason::WrongId);
                            }
                        }
                    }
                    Topic::Particles { auv } => {
                        if let Some(m) = intake.take::<wire::Particles>(&topic, &bytes) {
                            if m.body.auv == auv {
                                recording.on_cloud(auv, m.header.scan, cloud_from_wire(&m.body));
                            } else {
                                intake.refuse(Reason::WrongId);
                            }
                        }
                    }
                    Topic::Snapshot { auv } => {
                        if let Some(m) = intake.take::<wire::Snapshot>(&topic, &bytes) {
                            if m.body.auv == auv {
                                let positions = m.body.positions.iter().map(|&p| position_from_wire(p)).collect();
                                recording.on_snapshot(auv, m.header.scan, m.body.presence, positions);
                            } else {
                                intake.refuse(Reason::WrongId);
                            }
                        }
                    }
                    _ => {
                        intake.refuse(Reason::UnexpectedKey);
                    }
                },
                Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node: who, alive }) => {
                    if !alive {
                        tracing::info!(node = %who, "gone");
                    }
                    if alive && who == NodeName::world() {
                        crate::journal::fetch_truths(&mut journaled, &session, node, &mut recording, &mut intake)
                            .await?;
                    }
                    if members.on_member(who, alive) {
                        tracing::info!(scans, fleet, "every node is up: recording");
                    }
                }
            },
        }
    }
    intake.rejected.absorb(recording.rejected());
    inbound.add_door_counts(&mut intake);
    report.decode = intake.decode;
    report.rejected = intake.rejected;
    report.scans = recording.records().len() as u64;
    report.incomplete_scans = recording.incomplete_scans();
    report.missing = recording.missing().clone();
    if recording.is_complete() {
        let compact = node
            .scenario
            .link
            .as_ref()
            .is_some_and(|l| l.encoding == Encoding::Compact);
        let csv = if node.modem {
            crate::bridge::modem_links_csv(fleet, &modem_stats)
        } else {
            if links.is_none() {
                tracing::warn!("no link counts from the channel: links.csv has no rows");
            }
            match links {
                // With the compact frame the channel also says what its frames cut.
                Some((_, l)) if compact => links_csv_with_cut(
                    &link_stats_from_wire(&l),
                    &cut_contacts_from_wire(&l, fleet as usize),
                ),
                Some((_, l)) => links_csv(&link_stats_from_wire(&l)),
                None if compact => links_csv_with_cut(&Default::default(), &[]),
                None => links_csv(&Default::default()),
            }
        };
        let mission = if config.mcap {
            view_mission(&mut mission, &config)
        } else {
            None
        };
        if let Some(live) = &mut live {
            live.finish(&recording, Some(&csv));
        }
        let scan_links = scan_links_of(&scan_links);
        let last = recording.records().last().map_or(0, |r| r.scan);
        let node_logs = logs.finish(last, node.scenario.target.scan_period_s);
        if let Some(live) = &mut live {
            for line in &node_logs[logs.lines.len()..] {
                live.node_log(line);
            }
        }
        write_outputs(
            &config,
            &recording,
            &csv,
            &scan_links,
            &node_logs,
            &report.rejoins,
            mission.as_ref(),
        )?;
        if node.modem {
            // The faults of each bridge's line to its modem (not of the acoustic links,
            // which links.csv counts): checksums, garbage, overlong lines, resends.
            let path = config.out.join("modem.csv");
            auvnet_report::write_file(
                &path,
                &crate::bridge::modem_driver_csv(fleet, &modem_stats),
            )?;
        }
        report.complete = true;
        journal.remove();
        // The others leave on this (the token going alone may be a crash).
        let misses = report
            .missing
            .iter()
            .map(|(&auv, &misses)| wire::AuvMisses { auv, misses })
            .collect();
        let mut out = crate::net::Outbox::new(session.clone(), node, me.clone());
        out.put(&Topic::Written, scans, wire::RunEnd { misses })
            .await?;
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
            undecodable = report.decode.failures(),
            rejected = ?report.rejected,
            overflowed = inbound.overflowed(),
            "stopped before the run was complete: nothing written"
        );
    }
    if let Some(mut live) = live {
        // Whatever was released, also when the run did not complete.
        live.finish(&recording, None);
        live.stop().await;
    }
    inbound.withdraw();
    report.overflowed = inbound.overflowed();
    report.log_lines = logs.lines.len() as u64;
    report.log_lines_lost = logs.lost();
    Ok(report)
}

/// The nodes' log lines taken so far, and what was lost of them.
#[derive(Debug, Default)]
struct NodeLogs {
    lines: Vec<LogLine>,
    /// Lines over [`MAX_RECORDED_LOG_LINES`].
    over: u64,
    /// Per node, the lines its queue dropped (cumulative: the latest count stands).
    dropped: BTreeMap<NodeName, u64>,
}

impl NodeLogs {
    /// Takes `who`'s batch: its lines at their scans' times, a line of a scan beyond the
    /// run refused (counted out of window); returns the lines kept.
    fn take(
        &mut self,
        who: &NodeName,
        batch: wire::NodeLog,
        scans: u64,
        period_s: f64,
        intake: &mut Intake,
    ) -> &[LogLine] {
        let first = self.lines.len();
        let dropped = self.dropped.entry(who.clone()).or_insert(0);
        *dropped = (*dropped).max(batch.dropped);
        for line in batch.lines {
            if line.scan > scans {
                intake.refuse(Reason::OutOfWindow);
                continue;
            }
            if self.lines.len() >= MAX_RECORDED_LOG_LINES {
                self.over += 1;
                continue;
            }
            self.lines.push(LogLine {
                time_ns: scan_time_ns(line.scan, period_s),
                level: match line.level {
                    wire::LogSeverity::Debug => LogLevel::Debug,
                    wire::LogSeverity::Info => LogLevel::Info,
                    wire::LogSeverity::Warn => LogLevel::Warning,
                    wire::LogSeverity::Error => LogLevel::Error,
                },
                name: who.to_string(),
                message: line.message,
                file: line.file,
                line: line.line,
            });
        }
        &self.lines[first..]
    }

    fn lost(&self) -> u64 {
        self.over + self.dropped.values().sum::<u64>()
    }

    /// The lines for the recording, with a warning at the last scan for each node that
    /// lost some and for the recorder's bound.
    fn finish(&self, last: u64, period_s: f64) -> Vec<LogLine> {
        let mut lines = self.lines.clone();
        let warning = |name: &str, message: String| LogLine {
            time_ns: scan_time_ns(last, period_s),
            level: LogLevel::Warning,
            name: name.to_owned(),
            message,
            file: String::new(),
            line: 0,
        };
        for (who, &n) in self.dropped.iter().filter(|(_, &n)| n > 0) {
            lines.push(warning(
                who.as_str(),
                format!("{n} log lines dropped at the node (its queue was full)"),
            ));
        }
        if self.over > 0 {
            lines.push(warning(
                NodeName::RECORDER,
                format!(
                    "{} log lines left out of the recording (more than {MAX_RECORDED_LOG_LINES})",
                    self.over
                ),
            ));
        }
        lines
    }
}

/// Simulated time of `scan`, nanoseconds (as `auvnet_report::view::View::scan_time_ns`).
fn scan_time_ns(scan: u64, period_s: f64) -> u64 {
    (scan as f64 * period_s * 1e9).round() as u64
}

impl RecorderConfig {
    /// Whether the recording awaits each AUV's per-scan cloud: whenever the AUVs publish
    /// one (`recording.particles_per_scan` > 0), so that what they send is never refused
    /// as unexpected, with or without a file to put it in.
    fn records_clouds(&self) -> bool {
        self.node.scenario.recording.particles_per_scan > 0
    }
}

/// Keeps the channel's cumulative counts stamped `scan` (the scan it last decided), the
/// first that came for that scan (a resent one holds the same counts); that first, for
/// the live view, or none.
fn keep_scan_links(
    kept: &mut BTreeMap<u64, wire::LinkStats>,
    scan: u64,
    stats: &wire::LinkStats,
) -> Option<ScanLinks> {
    match kept.entry(scan) {
        std::collections::btree_map::Entry::Occupied(_) => None,
        std::collections::btree_map::Entry::Vacant(e) => Some(ScanLinks {
            scan,
            links: link_stats_from_wire(e.insert(stats.clone())),
        }),
    }
}

/// The kept counts as the recording's per-scan link counters, in scan order.
fn scan_links_of(kept: &BTreeMap<u64, wire::LinkStats>) -> Vec<ScanLinks> {
    kept.iter()
        .map(|(&scan, stats)| ScanLinks {
            scan,
            links: link_stats_from_wire(stats),
        })
        .collect()
}

/// The run's mission for the recording's P_D map, built at the first call; a scenario
/// whose model does not build leaves the map out (logged), not the recording.
fn view_mission(
    built: &mut Option<Option<std::sync::Arc<auvnet_science::agent::Mission>>>,
    config: &RecorderConfig,
) -> Option<std::sync::Arc<auvnet_science::agent::Mission>> {
    if built.is_none() {
        let mission = match config.node.mission() {
            Ok(m) => Some(m),
            Err(e) => {
                tracing::warn!(error = %e, "no P_D map in the recording: the mission did not build");
                None
            }
        };
        *built = Some(mission);
    }
    built.clone().flatten()
}

fn write_outputs(
    config: &RecorderConfig,
    recording: &Recording,
    links_csv: &str,
    scan_links: &[ScanLinks],
    logs: &[LogLine],
    rejoins: &[auvnet_science::engine::RejoinRecord],
    mission: Option<&std::sync::Arc<auvnet_science::agent::Mission>>,
) -> Result<(), NodeError> {
    let node = &config.node;
    let records = recording.records();
    let mut summary = summarize(
        &node.scenario.name,
        node.strategy,
        node.seed,
        &node.scenario.declaration,
        node.scenario.auvs.len(),
        records,
    );
    summary.rejoins = rejoins.to_vec();
    write_run(
        &config.out,
        &RunFiles {
            scenario: &node.scenario,
            strategy: node.strategy,
            seed: node.seed,
            records,
            snapshots: recording.snapshots(),
            clouds: recording.clouds(),
            mission,
            summary: &summary,
            links_csv: Some(links_csv),
            scan_links,
            logs,
            mcap: config.mcap,
        },
    )?;
    Ok(())
}
