//! What a run leaves in its output folder: `summary.json`, `scans.csv`, `contacts.csv`,
//! the effective `scenario.toml`, the figures, `run.mcap` (the run as Foxglove
//! messages, [`view`]) and `foxglove-layout.json` (a layout for the run's fleet,
//! [`layout`]). `auvnet run` (one process) and the
//! distributed recorder both write through [`write_run`], so that the two give the same
//! files for the same records.

use std::path::{Path, PathBuf};

use std::sync::Arc;

use auvnet_science::agent::Mission;
use auvnet_science::engine::{Cloud, RunSummary, ScanRecord, Snapshot};
use auvnet_science::planner::Strategy;
use auvnet_science::records;
use auvnet_science::scenario::Scenario;
use serde::Serialize;

pub mod figures;
pub mod layout;
pub mod view;

/// Why a run's files could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("writing {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("drawing {figure}: {message}")]
    Drawing { figure: String, message: String },
    #[error("{0}")]
    Font(String),
    #[error("serialising {what}: {message}")]
    Serialise { what: &'static str, message: String },
}

pub type Result<T, E = ReportError> = std::result::Result<T, E>;

/// Everything a run's output folder is made of.
#[derive(Debug, Clone, Copy)]
pub struct RunFiles<'a> {
    pub scenario: &'a Scenario,
    pub strategy: Strategy,
    pub seed: u64,
    pub records: &'a [ScanRecord],
    pub snapshots: &'a [Snapshot],
    /// Each replica's per-scan particle cloud (the recording's, off the snapshot scans).
    pub clouds: &'a [Cloud],
    /// The run's mission, already built, for the recording's P_D map (none: no map).
    pub mission: Option<&'a Arc<Mission>>,
    pub summary: &'a RunSummary,
    /// `links.csv`, when the run had a link model to count.
    pub links_csv: Option<&'a str>,
    /// Every link's cumulative counts after each scan (`/link_counts`); empty: none.
    pub scan_links: &'a [view::ScanLinks],
    /// The nodes' own log lines for `/log` (the recorder's, of `launch`); empty: none.
    pub logs: &'a [view::LogLine],
    /// Whether to write `run.mcap` (`--no-mcap` turns it off).
    pub mcap: bool,
}

/// Writes `text` to `path`, naming the path on failure.
pub fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|source| ReportError::Write {
        path: path.to_owned(),
        source,
    })
}

/// Writes `value` as pretty JSON with a final newline.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| ReportError::Serialise {
        what: "JSON",
        message: e.to_string(),
    })?;
    write_file(path, &(text + "\n"))
}

/// Writes every file of a run into `out` (created if missing).
pub fn write_run(out: &Path, run: &RunFiles) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|source| ReportError::Write {
        path: out.to_owned(),
        source,
    })?;
    let scenario = run.scenario;
    write_json(&out.join("summary.json"), run.summary)?;
    write_file(&out.join("scans.csv"), &records::scans_csv(run.records))?;
    write_file(
        &out.join("contacts.csv"),
        &records::contacts_csv(run.records),
    )?;
    if let Some(links) = run.links_csv {
        write_file(&out.join("links.csv"), links)?;
    }
    let toml = toml::to_string(scenario).map_err(|e| ReportError::Serialise {
        what: "the effective scenario",
        message: e.to_string(),
    })?;
    write_file(&out.join("scenario.toml"), &toml)?;
    if run.mcap {
        write_run_mcap(&out.join("run.mcap"), run)?;
        write_file(
            &out.join("foxglove-layout.json"),
            &layout::layout(scenario)?,
        )?;
    }
    let title = |what: &str| {
        format!(
            "{what}: {} {}, seed {}",
            scenario.name, run.strategy, run.seed
        )
    };
    let source = scenario.source_position();
    let terrain = scenario.terrain();
    figures::presence(
        run.records,
        scenario.declaration.threshold,
        &title("Presence"),
        &out.join("presence.png"),
    )?;
    figures::trajectories(
        run.records,
        &terrain,
        source,
        &title("Trajectories"),
        &out.join("trajectories.png"),
    )?;
    // One replica's posterior per snapshot scan: the lowest-numbered one that has it (a
    // dead AUV leaves none).
    let mut drawn = std::collections::BTreeSet::new();
    let mut snapshots: Vec<&Snapshot> = run.snapshots.iter().collect();
    snapshots.sort_by_key(|s| (s.scan, s.auv));
    for snapshot in snapshots {
        if !drawn.insert(snapshot.scan) {
            continue;
        }
        let record = run.records.iter().find(|r| r.scan == snapshot.scan);
        let path = out.join(format!("posterior_k{:03}.png", snapshot.scan));
        figures::snapshot(snapshot, record, &terrain, source, &path)?;
    }
    Ok(())
}

/// The run's events for the recording's `/log`: its start, rejoins and rows left out
/// (named so that no node's name is one of theirs).
fn run_events(run: &RunFiles, view_time: impl Fn(u64) -> u64) -> Vec<view::LogLine> {
    let mut lines = vec![view::start_line(run.scenario, run.strategy, run.seed)];
    lines.extend(run.summary.rejoins.iter().map(|r| view::LogLine {
        time_ns: view_time(r.scan),
        level: view::LogLevel::Info,
        name: format!("auv{}", r.auv),
        message: format!("AUV {} rejoined at scan {} from {}", r.auv, r.scan, r.from),
        file: String::new(),
        line: 0,
    }));
    let last = run.records.last().map_or(0, |r| r.scan);
    for (auv, rows) in &run.summary.missing_rows {
        lines.push(view::LogLine {
            time_ns: view_time(last),
            level: view::LogLevel::Warning,
            name: "missing-rows".into(),
            message: format!("AUV {auv}: {rows} scans recorded without its row"),
            file: String::new(),
            line: 0,
        });
    }
    lines
}

/// Writes `run.mcap` with the run's records, declaration, link counters, events and the
/// nodes' log lines.
pub fn write_run_mcap(path: &Path, run: &RunFiles) -> Result<()> {
    let period = run.scenario.target.scan_period_s;
    let mut logs = run_events(run, |scan| (scan as f64 * period * 1e9).round() as u64);
    logs.extend(run.logs.iter().cloned());
    view::write_mcap(
        path,
        view::Run {
            scenario: run.scenario,
            mission: run.mission,
            records: run.records,
            snapshots: run.snapshots,
            clouds: run.clouds,
        },
        view::Extras {
            declared: view::Declared {
                scan: run.summary.declared_scan,
                by: run.summary.declared_by,
            },
            links_csv: run.links_csv,
            scan_links: run.scan_links,
            logs: &logs,
        },
    )
}
