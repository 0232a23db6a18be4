//! The recorder node: collects truth, navigation, contacts, filter summaries and plans into
//! the engine's per-scan records ([`crate::recording::Recording`]) and writes the same
//! `summary.json`, `scans.csv`, `contacts.csv` and `scenario.toml` as `auvnet run`.

use std::path::{Path, PathBuf};

use auvnet_msgs::{self as wire, DecodeStats, NodeName, Pattern, Topic};
use auvnet_science::engine::summarize;
use auvnet_science::records::{contacts_csv, scans_csv};
use tokio::sync::watch;
use zenoh::Session;

use crate::convert::{contacts_from_wire, estimate_from_wire, pose_from_wire, state_from_wire};
use crate::net::{
    decode_counted, shutdown_requested, Event, Inbound, Membership, NodeConfig, NodeError,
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
}

/// Runs the recorder until every scan is recorded (then writes the files) or shutdown
/// (then writes nothing and reports the incomplete scans).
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
        Pattern::AllNav.key_expr(run),
        Pattern::AllContacts.key_expr(run),
        Pattern::AllSummaries.key_expr(run),
        Pattern::AllPlans.key_expr(run),
    ];
    let mut inbound = Inbound::declare(&session, run, &keys, &me).await?;
    let mut members = Membership::new(node.members());
    let plans = node.strategy.horizon(&node.scenario.planner).is_some();
    let mut recording = Recording::new(node.scenario.scans, node.fleet(), plans);
    let mut report = RecorderReport::default();
    let mut decode = DecodeStats::default();
    let stats = &mut decode;
    while !recording.is_complete() {
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic, bytes }) => match topic {
                    Topic::Truth => {
                        if let Some(m) = decode_counted::<wire::Truth>(&bytes, &topic, stats) {
                            let hits = m.body.target_contacts.iter().map(|t| (t.auv, t.contact as usize));
                            recording.on_truth(m.header.scan, m.body.target.map(state_from_wire), hits);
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
    if recording.is_complete() {
        write_outputs(&config, &recording)?;
        report.complete = true;
        tracing::info!(scans = report.scans, out = %config.out.display(), "records written");
    } else {
        tracing::warn!(
            scans = report.scans,
            incomplete = ?report.incomplete_scans,
            "stopped before the run was complete: nothing written"
        );
    }
    inbound.withdraw();
    report.overflowed = inbound.overflowed();
    Ok(report)
}

fn write(path: &Path, text: &str) -> Result<(), NodeError> {
    std::fs::write(path, text).map_err(|source| NodeError::Write {
        path: path.to_owned(),
        source,
    })
}

fn write_outputs(config: &RecorderConfig, recording: &Recording) -> Result<(), NodeError> {
    let node = &config.node;
    let out = &config.out;
    std::fs::create_dir_all(out).map_err(|source| NodeError::Write {
        path: out.clone(),
        source,
    })?;
    let records = recording.records();
    let threshold = node.scenario.report.declaration_threshold;
    let summary = summarize(
        &node.scenario.name,
        node.strategy,
        node.seed,
        threshold,
        records,
    );
    let json =
        serde_json::to_string_pretty(&summary).map_err(|e| NodeError::Output(e.to_string()))?;
    write(&out.join("summary.json"), &(json + "\n"))?;
    write(&out.join("scans.csv"), &scans_csv(records))?;
    write(&out.join("contacts.csv"), &contacts_csv(records))?;
    let toml = toml::to_string(&node.scenario).map_err(|e| NodeError::Output(e.to_string()))?;
    write(&out.join("scenario.toml"), &toml)?;
    Ok(())
}
