//! `auvnet soak`: a fleet run under faults, checked. It launches the fleet with `--restart`
//! over lossy links, SIGKILLs an AUV every few scans and, every [`SoakArgs::core_every`]th
//! kill, the source, world, channel or recorder in their turn instead (which AUV and when
//! drawn from the seed; one node down at a time, an AUV until its rejoin is heard (and
//! [`SETTLE_SCANS`] more), a core node until its liveliness token is back; none in the last
//! scans, so that each has time to come back), feeds every node's keys seeded garbage for the whole run
//! (`auvnet_nodes::garbage`) and samples every node's resident memory from `/proc`. It
//! then checks, and prints as JSON:
//!
//! - the run completed: the recorder wrote it, every node's last incarnation exited
//!   cleanly, each kill was restarted, each AUV's is listed once among the rejoins;
//! - the records are whole: each AUV has a row in `scans.csv` at every scan it was alive
//!   and the recorder was up, that is every scan but those from the one pinged when the
//!   AUV was killed to the one before it fused again (its rejoin's scan, from
//!   `summary.json`), and those of the recorder's gaps (from the scan before the one
//!   pinged at its kill to two after the one pinged when its token was back: what was
//!   published while it was down, or before its subscriptions reached the publishers);
//!   and `summary.json`'s `missing_rows` counts every row missing, AUV by AUV;
//! - memory stayed flat: for every process sampled at least [`MIN_SAMPLES`] times, the
//!   peak of the last third of its samples is at most the peak of its first third plus
//!   [`GROWTH_FRACTION`] of it, or plus [`GROWTH_FLOOR_KB`] if that is more (allocator
//!   slack on a small process); the recorder, which holds every record until it writes
//!   the run, [`RECORDER_KB_PER_ROW`] more per row.
//!
//! It exits non-zero if any check fails. `--short` is the form `.ci/run` runs.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use auvnet_science::planner::Strategy;
use clap::Args;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::launch::{LaunchArgs, Observation};
use crate::run::ScenarioArgs;

/// A process with fewer memory samples than this is not judged (it lived too briefly).
pub const MIN_SAMPLES: usize = 9;
/// The AUV the soak never kills (the memory check's witness of a whole run).
pub const WITNESS_AUV: u32 = 0;
/// How much the last third's peak may exceed the first third's, as a fraction of it.
pub const GROWTH_FRACTION: f64 = 0.10;
/// The least growth allowed, kB.
pub const GROWTH_FLOOR_KB: u64 = 8 * 1024;
/// The recorder holds every record until it writes the run, so its memory grows with the
/// rows by design (about 2.2 kB per row of `scans.csv` measured, 6 AUVs x 400 scans): it is
/// allowed this much more per row recorded, which a leak per message would still exceed.
pub const RECORDER_KB_PER_ROW: u64 = 4;

#[derive(Debug, Args)]
pub struct SoakArgs {
    /// The scenario.
    #[arg(long, default_value = "launch/scenarios/collab13.toml")]
    pub scenario: PathBuf,
    /// The fleet size (default 16; 6 with --short).
    #[arg(long)]
    pub auvs: Option<usize>,
    /// Scans of the run (default 1000; 400 with --short).
    #[arg(long)]
    pub scans: Option<u64>,
    /// Particles per replica (default 2000).
    #[arg(long)]
    pub particles: Option<usize>,
    /// Percent of reports lost on every link.
    #[arg(long, default_value_t = 50.0)]
    pub drop_percentage: f64,
    /// An AUV is killed every MIN to MAX scans (default 3-8; 2-4 with --short).
    #[arg(long, value_name = "MIN-MAX", value_parser = parse_range)]
    pub kill_every: Option<(u64, u64)>,
    /// Every Nth kill is of a core node instead of an AUV: the source, world, channel and
    /// recorder in turn (default 8; 12 with --short). 0: AUVs only.
    #[arg(long, value_name = "N")]
    pub core_every: Option<usize>,
    /// Seed of the run and of the kills and the garbage.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "ncnet")]
    pub strategy: Strategy,
    /// Garbage pieces per key per round (each of 0 to 512 bytes).
    #[arg(long, default_value_t = 4)]
    pub garbage_per_key: usize,
    /// Milliseconds between rounds of garbage.
    #[arg(long, default_value_t = 20)]
    pub garbage_period_ms: u64,
    /// Milliseconds between memory samples.
    #[arg(long, default_value_t = 100)]
    pub rss_period_ms: u64,
    /// Wall-clock deadline per scan, milliseconds (as `auvnet launch`).
    #[arg(long, default_value_t = 10_000)]
    pub scan_deadline_ms: u64,
    /// Gives up after this many seconds.
    #[arg(long, default_value_t = 7200.0)]
    pub timeout_s: f64,
    /// The short form for CI: 6 AUVs, 400 scans, a kill every 2-4 scans, every 12th of a
    /// core node.
    #[arg(long)]
    pub short: bool,
    /// Where the run is written (default: a folder under the system's temp dir, removed
    /// when every check passed).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// More scenario overrides, as for `auvnet run` (after the soak's own).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

fn parse_range(text: &str) -> Result<(u64, u64), String> {
    let (a, b) = text
        .split_once('-')
        .ok_or_else(|| format!("{text:?}: expected MIN-MAX, e.g. 3-8"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|e| format!("{s:?} in {text:?}: {e}"))
    };
    let (a, b) = (parse(a)?, parse(b)?);
    if a == 0 || a > b {
        return Err(format!("{text:?}: need 1 <= MIN <= MAX"));
    }
    Ok((a, b))
}

#[derive(Debug, Clone, Serialize)]
pub struct Kill {
    /// The node killed: `auv-<id>`, `source`, `world`, `channel` or `recorder`.
    pub node: String,
    /// Its AUV id, for an AUV.
    pub auv: Option<u32>,
    /// The last scan pinged when it was killed.
    pub scan: u64,
    pub at_s: f64,
    /// For a core node: the last scan pinged when its token was seen back (None if never).
    pub back_scan: Option<u64>,
}

/// The core nodes the soak kills, in turn.
pub const CORE_NODES: [&str; 4] = ["source", "world", "channel", "recorder"];

#[derive(Debug, Clone, Serialize)]
pub struct ProcessMemory {
    pub node: String,
    pub pid: u32,
    pub samples: usize,
    pub first_third_peak_kb: u64,
    pub last_third_peak_kb: u64,
    pub growth_kb: i64,
    pub allowed_kb: u64,
    pub flat: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Memory {
    pub criterion: String,
    /// Processes judged (sampled at least MIN_SAMPLES times).
    pub judged: usize,
    /// Processes that lived too briefly to judge.
    pub unjudged: usize,
    pub flat: bool,
    /// The largest growth of any judged process, kB.
    pub worst_growth_kb: i64,
    pub processes: Vec<ProcessMemory>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Records {
    /// Rows of scans.csv.
    pub rows: usize,
    /// Rows allowed to be missing (the scans an AUV was down, and the recorder's gaps).
    pub allowed_gaps: u64,
    /// Of those, the (AUV, scan) rows of the scans the recorder was down.
    pub recorder_gaps: u64,
    /// (AUV, scan) rows missing at a scan the AUV was alive (and the recorder up).
    pub missing_while_alive: Vec<(u32, u64)>,
    /// (AUV, rows missing from scans.csv, rows summary.json's missing_rows counts) where the
    /// two differ.
    pub unaccounted: Vec<(u32, u64, u64)>,
    pub whole: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub auvs: usize,
    pub scans: u64,
    pub particles: usize,
    pub drop_percentage: f64,
    pub strategy: Strategy,
    pub seed: u64,
    pub wall_s: f64,
    pub completed: bool,
    /// Why the run did not complete, if it did not.
    pub problems: Vec<String>,
    pub kills: Vec<Kill>,
    pub restarts: usize,
    pub rejoins: Vec<auvnet_science::engine::RejoinRecord>,
    pub garbage_rounds: u64,
    pub garbage_pieces_per_round: usize,
    pub records: Records,
    pub memory: Memory,
    pub passed: bool,
    pub out: PathBuf,
}

/// What the observer gathers while the fleet runs.
#[derive(Default)]
struct Watch {
    rss: BTreeMap<(String, u32), Vec<u64>>,
    last_sample: Option<Instant>,
    kills: Vec<Kill>,
    next_kill: Option<u64>,
    /// Rejoins heard per AUV (from their own `auv/<id>/rejoin`).
    rejoined: Arc<Mutex<BTreeMap<u32, usize>>>,
    /// How many times each node's liveliness token has come up.
    tokens: Arc<Mutex<BTreeMap<String, u64>>>,
    /// The core node down: its kill's index and its token count at the kill.
    core_down: Option<(usize, u64)>,
    /// The scan at which every AUV killed so far was first seen back (rejoins heard).
    all_back_at: Option<u64>,
}

/// Scans to wait, once every killed AUV's rejoin is heard, before the next kill: the
/// recorder takes a rejoin in (journals it and releases the scans it held for the AUV) when
/// it receives it, about when the soak hears it, and a recorder killed in that moment loses
/// both (the scans' rows from its journal, the rejoin from `summary.json`).
const SETTLE_SCANS: u64 = 2;

pub fn soak(args: &SoakArgs) -> Result<()> {
    let report = run_soak(args)?;
    crate::print_json(&report)?;
    if !report.passed {
        bail!(
            "the soak failed its checks ({}); the run is in {}",
            failing(&report).join(", "),
            report.out.display()
        );
    }
    if args.out.is_none() {
        let _ = std::fs::remove_dir_all(&report.out);
    }
    Ok(())
}

fn failing(report: &SoakReport) -> Vec<&'static str> {
    let mut failed = Vec::new();
    if !report.completed {
        failed.push("the run did not complete");
    }
    if !report.records.whole {
        failed.push("rows missing at scans an AUV was alive");
    }
    if !report.memory.flat {
        failed.push("memory grew");
    }
    failed
}

pub fn run_soak(args: &SoakArgs) -> Result<SoakReport> {
    let short = args.short;
    let auvs = args.auvs.unwrap_or(if short { 6 } else { 16 });
    let scans = args.scans.unwrap_or(if short { 400 } else { 1000 });
    let particles = args.particles.unwrap_or(2000);
    let (kill_min, kill_max) = args
        .kill_every
        .unwrap_or(if short { (2, 4) } else { (3, 8) });
    let core_every = args.core_every.unwrap_or(if short { 12 } else { 8 });
    if auvs < 2 {
        bail!("--auvs {auvs}: a soak needs two AUVs at least (a peer to rejoin from)");
    }
    if scans < kill_max + 4 {
        bail!("--scans {scans}: too few for a kill every {kill_min}-{kill_max} scans");
    }
    let out = args.out.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("auvnet-soak-{}", std::process::id()))
    });
    let mut sets = vec![
        format!("scans={scans}"),
        format!("filter.particles={particles}"),
        format!("link.drop_percentage={}", args.drop_percentage),
    ];
    sets.extend(args.sets.iter().cloned());
    let launch = LaunchArgs {
        scenario: ScenarioArgs {
            scenario: args.scenario.clone(),
            sets,
            auvs: Some(auvs),
            threads: None,
        },
        strategy: args.strategy,
        seed: args.seed,
        out: out.clone(),
        run: Some(format!("soak-{}", std::process::id())),
        scan_deadline_ms: args.scan_deadline_ms,
        realtime: false,
        warp: 1.0,
        timeout_s: Some(args.timeout_s),
        start_timeout_s: crate::launch::DEFAULT_START_TIMEOUT_S,
        modem: None,
        slot_ms: None,
        modem_fault: Vec::new(),
        modem_at: None,
        secure: None,
        restart: true,
        checkpoint: None,
        // The soak judges records and memory; a recording of a long run only costs disk.
        no_mcap: true,
        live: None,
        live_plaintext: false,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let done = Arc::new(AtomicBool::new(false));
    let mut garbage: Option<(zenoh::Session, tokio::task::JoinHandle<u64>, usize)> = None;
    // The soak's subscribers to the rejoins and to the tokens.
    type Subscribers = (zenoh::pubsub::Subscriber<()>, zenoh::pubsub::Subscriber<()>);
    let mut rejoin_sub: Option<Subscribers> = None;
    let mut watch = Watch::default();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(args.seed ^ 0x50a6);
    let rss_period = Duration::from_millis(args.rss_period_ms.max(1));
    let mut setup_error: Option<anyhow::Error> = None;
    let started = Instant::now();
    let outcome = crate::launch::launch_fleet_observed(&launch, false, &mut |seen| {
        if garbage.is_none() && setup_error.is_none() {
            let opened = runtime.block_on(feed(
                seen,
                args,
                auvs,
                &done,
                &watch.rejoined,
                &watch.tokens,
            ));
            match opened {
                Ok((session, task, pieces, subs)) => {
                    garbage = Some((session, task, pieces));
                    rejoin_sub = Some(subs);
                }
                Err(e) => setup_error = Some(e),
            }
        }
        observe(
            seen,
            &mut watch,
            &mut rng,
            (kill_min, kill_max, core_every),
            scans,
            rss_period,
        );
    })?;
    done.store(true, Ordering::Relaxed);
    if let Some(e) = setup_error {
        return Err(e.context("starting the garbage publisher"));
    }
    let (garbage_rounds, pieces) = match garbage {
        Some((session, task, pieces)) => {
            let rounds = runtime.block_on(task).unwrap_or(0);
            drop(rejoin_sub);
            let _ = runtime.block_on(async { session.close().await });
            (rounds, pieces)
        }
        None => (0, 0),
    };
    let wall_s = started.elapsed().as_secs_f64();

    let mut problems = Vec::new();
    if outcome.interrupted {
        problems.push("interrupted".to_owned());
    }
    if let Some(p) = &outcome.failed_start {
        problems.push(p.clone());
    }
    for node in outcome.failed() {
        problems.push(format!("{} exited with {:?}", node.name, node.exit_code));
    }
    let summary: Option<auvnet_science::engine::RunSummary> =
        std::fs::read(out.join("summary.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
    let rejoins = summary
        .as_ref()
        .map(|s| s.rejoins.clone())
        .unwrap_or_default();
    match &summary {
        None => problems.push("no summary.json".to_owned()),
        Some(s) if s.scans != scans => problems.push(format!("{} scans of {scans}", s.scans)),
        Some(_) => {}
    }
    // Kills stop while a rejoin is pending (one down at a time), so fewer than one per
    // kill_max scans is normal; far fewer means the killing stopped (pings not read, a
    // rejoin never heard), and equal counts of nothing would prove nothing.
    let kills_floor = scans / (8 * kill_max);
    if (watch.kills.len() as u64) < kills_floor.max(1) {
        problems.push(format!(
            "{} kills in {scans} scans, fewer than the {} expected at least",
            watch.kills.len(),
            kills_floor.max(1)
        ));
    }
    if !watch
        .rss
        .keys()
        .any(|(name, _)| name == &format!("auv-{WITNESS_AUV}"))
    {
        problems.push(format!("auv-{WITNESS_AUV}'s memory was never sampled"));
    }
    if outcome.restarts.len() != watch.kills.len() {
        problems.push(format!(
            "{} kills but {} restarts",
            watch.kills.len(),
            outcome.restarts.len()
        ));
    }
    let auv_kills = watch.kills.iter().filter(|k| k.auv.is_some()).count();
    if rejoins.len() != auv_kills {
        problems.push(format!(
            "{auv_kills} AUV kills but {} rejoins in summary.json",
            rejoins.len()
        ));
    }
    for kill in watch.kills.iter().filter(|k| k.auv.is_none()) {
        if kill.back_scan.is_none() {
            problems.push(format!(
                "{} killed at scan {} never came back",
                kill.node, kill.scan
            ));
        }
    }
    if core_every > 0 && watch.kills.len() >= core_every && auv_kills == watch.kills.len() {
        problems.push(format!(
            "{} kills and none of a core node",
            watch.kills.len()
        ));
    }
    if garbage_rounds == 0 {
        problems.push("no garbage was sent".to_owned());
    }
    for (name, log) in logs(&out.join("logs"))? {
        if log.contains("panicked") {
            problems.push(format!("{name} panicked"));
        }
    }
    let missing_rows = summary
        .as_ref()
        .map(|s| s.missing_rows.clone())
        .unwrap_or_default();
    let records = check_records(
        &out,
        auvs as u32,
        scans,
        &watch.kills,
        &rejoins,
        &missing_rows,
    )?;
    let memory = judge_memory(&watch.rss, records.rows as u64);
    let completed = problems.is_empty();
    let passed = completed && records.whole && memory.flat;
    Ok(SoakReport {
        auvs,
        scans,
        particles,
        drop_percentage: args.drop_percentage,
        strategy: args.strategy,
        seed: args.seed,
        wall_s,
        completed,
        problems,
        kills: watch.kills,
        restarts: outcome.restarts.len(),
        rejoins,
        garbage_rounds,
        garbage_pieces_per_round: pieces,
        records,
        memory,
        passed,
        out,
    })
}

/// Joins the run with a Zenoh session of the soak's own, starts the garbage publisher on
/// every key of the fleet, and listens for rejoins and for the nodes' liveliness tokens.
async fn feed(
    seen: &Observation<'_>,
    args: &SoakArgs,
    auvs: usize,
    done: &Arc<AtomicBool>,
    rejoined: &Arc<Mutex<BTreeMap<u32, usize>>>,
    tokens: &Arc<Mutex<BTreeMap<String, u64>>>,
) -> Result<(
    zenoh::Session,
    tokio::task::JoinHandle<u64>,
    usize,
    (zenoh::pubsub::Subscriber<()>, zenoh::pubsub::Subscriber<()>),
)> {
    let zenoh = auvnet_nodes::ZenohArgs {
        mode: Some("peer".into()),
        listen: vec!["tcp/127.0.0.1:0".into()],
        connect: vec![seen.endpoint.to_owned()],
        no_multicast_scouting: true,
        ..Default::default()
    };
    let config = zenoh.to_config("soak-garbage")?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let topics = auvnet_nodes::garbage::every_key(auvs as u32);
    let pieces =
        auvnet_nodes::garbage::seeded(seen.run, &topics, args.seed, args.garbage_per_key, 512);
    let count = pieces.len();
    let task = auvnet_nodes::garbage::spawn_publisher(
        session.clone(),
        pieces,
        Duration::from_millis(args.garbage_period_ms),
        done.clone(),
    );
    let (run, sink) = (seen.run.clone(), rejoined.clone());
    let sub = session
        .declare_subscriber(auvnet_msgs::Pattern::AllRejoins.key_expr(seen.run))
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let Ok(m) = auvnet_msgs::decode::<auvnet_msgs::Rejoin>(&bytes) else {
                return;
            };
            let rightful =
                m.header.run == run && m.header.sender == auvnet_msgs::NodeName::auv(m.body.auv);
            if rightful {
                *sink
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .entry(m.body.auv)
                    .or_default() += 1;
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (run, sink) = (seen.run.clone(), tokens.clone());
    let alive = session
        .liveliness()
        .declare_subscriber(auvnet_msgs::Pattern::AllAlive.key_expr(seen.run))
        .history(true)
        .callback(move |sample| {
            let up = sample.kind() == zenoh::sample::SampleKind::Put;
            if let Ok((r, auvnet_msgs::Topic::Alive { node })) =
                auvnet_msgs::Topic::parse(sample.key_expr().as_str())
            {
                if up && r == run {
                    *sink
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .entry(node.to_string())
                        .or_default() += 1;
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((session, task, count, (sub, alive)))
}

/// One turn of the launcher's loop: memory samples when due, a core node's return noted,
/// and a kill when due.
fn observe(
    seen: &Observation<'_>,
    watch: &mut Watch,
    rng: &mut impl Rng,
    (kill_min, kill_max, core_every): (u64, u64, usize),
    scans: u64,
    rss_period: Duration,
) {
    if watch.last_sample.is_none_or(|t| t.elapsed() >= rss_period) {
        watch.last_sample = Some(Instant::now());
        for &(name, pid) in &seen.running {
            if let Some(kb) = rss_kb(pid) {
                watch
                    .rss
                    .entry((name.to_owned(), pid))
                    .or_default()
                    .push(kb);
            }
        }
    }
    let Some(scan) = seen.scan else { return };
    let tokens = |watch: &Watch, node: &str| {
        watch
            .tokens
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(node)
            .copied()
            .unwrap_or(0)
    };
    if let Some((at, before)) = watch.core_down {
        if tokens(watch, &watch.kills[at].node) > before {
            watch.kills[at].back_scan = Some(scan);
            watch.core_down = None;
        } else {
            return;
        }
    }
    let next = *watch
        .next_kill
        .get_or_insert_with(|| scan.max(2) + rng.random_range(kill_min..=kill_max));
    // None in the last scans: a killed AUV needs time to rejoin before the run ends.
    if scan < next || scan + kill_max + 2 > scans {
        return;
    }
    // One down at a time: every AUV killed so far has rejoined.
    let rejoined = watch
        .rejoined
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .clone();
    let pending = watch
        .kills
        .iter()
        .filter_map(|k| k.auv)
        .fold(BTreeMap::<u32, usize>::new(), |mut m, auv| {
            *m.entry(auv).or_default() += 1;
            m
        })
        .into_iter()
        .any(|(auv, n)| rejoined.get(&auv).copied().unwrap_or(0) < n);
    if pending {
        watch.all_back_at = None;
        return;
    }
    let back_at = *watch.all_back_at.get_or_insert(scan);
    if scan < back_at + SETTLE_SCANS {
        return;
    }
    watch.all_back_at = None;
    // Every core_every-th kill is of a core node, the four in turn.
    let core = (core_every > 0 && (watch.kills.len() + 1) % core_every == 0).then(|| {
        let turn = (watch.kills.len() + 1) / core_every - 1;
        CORE_NODES[turn % CORE_NODES.len()]
    });
    if let Some(node) = core {
        let Some(&(_, pid)) = seen.running.iter().find(|(n, _)| *n == node) else {
            return;
        };
        let before = tokens(watch, node);
        if kill(pid) {
            watch.core_down = Some((watch.kills.len(), before));
            watch.kills.push(Kill {
                node: node.to_owned(),
                auv: None,
                scan,
                at_s: seen.elapsed.as_secs_f64(),
                back_scan: None,
            });
        }
        watch.next_kill = Some(scan + rng.random_range(kill_min..=kill_max));
        return;
    }
    // AUV 0 is never killed: its one process lives the whole run, so the memory check
    // sees an AUV's growth over all of it, not over one incarnation's few scans.
    let alive: Vec<(u32, u32)> = seen
        .running
        .iter()
        .filter_map(|&(name, pid)| Some((name.strip_prefix("auv-")?.parse().ok()?, pid)))
        .filter(|&(auv, _)| auv != WITNESS_AUV)
        .collect();
    if alive.is_empty() {
        return;
    }
    let (auv, pid) = alive[rng.random_range(0..alive.len())];
    if kill(pid) {
        watch.kills.push(Kill {
            node: format!("auv-{auv}"),
            auv: Some(auv),
            scan,
            at_s: seen.elapsed.as_secs_f64(),
            back_scan: None,
        });
    }
    watch.next_kill = Some(scan + rng.random_range(kill_min..=kill_max));
}

/// SIGKILL to process `pid`; whether it was sent.
fn kill(pid: u32) -> bool {
    let Ok(raw) = i32::try_from(pid) else {
        return false;
    };
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(raw),
        nix::sys::signal::Signal::SIGKILL,
    )
    .is_ok()
}

fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|kb| kb.parse().ok())
}

fn logs(dir: &Path) -> Result<Vec<(String, String)>> {
    let mut all = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let text = String::from_utf8_lossy(&std::fs::read(&path)?).into_owned();
        all.push((path.display().to_string(), text));
    }
    Ok(all)
}

/// The scans each AUV may lack a row at: from the scan pinged when it was killed to the
/// one before its rejoin's (to the end of the run if it never rejoined).
pub fn allowed_gaps(
    kills: &[Kill],
    rejoins: &[auvnet_science::engine::RejoinRecord],
    scans: u64,
) -> BTreeSet<(u32, u64)> {
    let mut gaps = BTreeSet::new();
    let mut used: BTreeMap<u32, usize> = BTreeMap::new();
    for (kill, auv) in kills.iter().filter_map(|k| Some((k, k.auv?))) {
        let n = used.entry(auv).or_default();
        let back = rejoins
            .iter()
            .filter(|r| r.auv == auv)
            .nth(*n)
            .map_or(scans + 1, |r| r.scan);
        *n += 1;
        for scan in kill.scan.max(1)..back {
            gaps.insert((auv, scan));
        }
    }
    gaps
}

/// The scans every AUV may lack a row at because the recorder was down: from the one
/// before the scan pinged at its kill (that scan's summaries may not all have been in) to
/// two after the one pinged when its token was back (the publishers may not have had its
/// subscriptions yet), to the end if it never came back.
pub fn recorder_gaps(kills: &[Kill], auvs: u32, scans: u64) -> BTreeSet<(u32, u64)> {
    let mut gaps = BTreeSet::new();
    for kill in kills.iter().filter(|k| k.node == "recorder") {
        let back = kill.back_scan.map_or(scans, |b| (b + 2).min(scans));
        for scan in kill.scan.saturating_sub(1).max(1)..=back {
            gaps.extend((0..auvs).map(|auv| (auv, scan)));
        }
    }
    gaps
}

fn check_records(
    out: &Path,
    auvs: u32,
    scans: u64,
    kills: &[Kill],
    rejoins: &[auvnet_science::engine::RejoinRecord],
    missing_rows: &BTreeMap<u32, u64>,
) -> Result<Records> {
    let path = out.join("scans.csv");
    let text = std::fs::read_to_string(&path).unwrap_or_default();
    let mut rows = BTreeSet::new();
    for line in text.lines().skip(1) {
        let mut fields = line.split(',');
        let scan = fields.next().and_then(|s| s.parse::<u64>().ok());
        let auv = fields.next().and_then(|s| s.parse::<u32>().ok());
        if let (Some(scan), Some(auv)) = (scan, auv) {
            rows.insert((auv, scan));
        }
    }
    let recorder = recorder_gaps(kills, auvs, scans);
    let mut gaps = allowed_gaps(kills, rejoins, scans);
    gaps.extend(recorder.iter().copied());
    let missing_while_alive: Vec<(u32, u64)> = (0..auvs)
        .flat_map(|auv| (1..=scans).map(move |scan| (auv, scan)))
        .filter(|key| !rows.contains(key) && !gaps.contains(key))
        .collect();
    let unaccounted: Vec<(u32, u64, u64)> = (0..auvs)
        .map(|auv| {
            let absent = (1..=scans).filter(|&s| !rows.contains(&(auv, s))).count() as u64;
            (auv, absent, missing_rows.get(&auv).copied().unwrap_or(0))
        })
        .filter(|(_, absent, counted)| absent != counted)
        .collect();
    Ok(Records {
        rows: rows.len(),
        allowed_gaps: gaps.len() as u64,
        recorder_gaps: recorder.len() as u64,
        whole: missing_while_alive.is_empty() && unaccounted.is_empty() && !rows.is_empty(),
        missing_while_alive,
        unaccounted,
    })
}

/// The flatness of each process's memory ([`MIN_SAMPLES`], [`GROWTH_FRACTION`],
/// [`GROWTH_FLOOR_KB`]).
pub fn judge_memory(rss: &BTreeMap<(String, u32), Vec<u64>>, rows: u64) -> Memory {
    let mut processes = Vec::new();
    let mut unjudged = 0;
    for ((node, pid), samples) in rss {
        if samples.len() < MIN_SAMPLES {
            unjudged += 1;
            continue;
        }
        let third = samples.len() / 3;
        let first = samples[..third].iter().copied().max().unwrap_or(0);
        let last = samples[samples.len() - third..]
            .iter()
            .copied()
            .max()
            .unwrap_or(0);
        let mut allowed = ((first as f64 * GROWTH_FRACTION) as u64).max(GROWTH_FLOOR_KB);
        if node == "recorder" {
            allowed += RECORDER_KB_PER_ROW * rows;
        }
        processes.push(ProcessMemory {
            node: node.clone(),
            pid: *pid,
            samples: samples.len(),
            first_third_peak_kb: first,
            last_third_peak_kb: last,
            growth_kb: last as i64 - first as i64,
            allowed_kb: allowed,
            flat: last <= first + allowed,
        });
    }
    Memory {
        criterion: format!(
            "per process sampled >= {MIN_SAMPLES} times: peak RSS of the last third of its \
             samples <= peak of the first third + max({:.0}% of it, {} MiB) (the recorder: \
             + {} kB per row it holds)",
            GROWTH_FRACTION * 100.0,
            GROWTH_FLOOR_KB / 1024,
            RECORDER_KB_PER_ROW
        ),
        judged: processes.len(),
        unjudged,
        flat: !processes.is_empty() && processes.iter().all(|p| p.flat),
        worst_growth_kb: processes.iter().map(|p| p.growth_kb).max().unwrap_or(0),
        processes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gap_runs_from_the_kill_to_the_scan_before_the_rejoin() {
        let kill = |auv: u32, scan| Kill {
            node: format!("auv-{auv}"),
            auv: Some(auv),
            scan,
            at_s: 0.0,
            back_scan: None,
        };
        let rejoin = |auv, scan| auvnet_science::engine::RejoinRecord {
            auv,
            scan,
            from: "peer".into(),
        };
        let gaps = allowed_gaps(
            &[kill(1, 5), kill(2, 9), kill(1, 12)],
            &[rejoin(1, 7), rejoin(2, 10)],
            15,
        );
        let expect: BTreeSet<(u32, u64)> =
            [(1, 5), (1, 6), (2, 9), (1, 12), (1, 13), (1, 14), (1, 15)]
                .into_iter()
                .collect();
        assert_eq!(gaps, expect);
        // A core node's kill is no AUV's gap; the recorder's is every AUV's.
        let recorder = Kill {
            node: "recorder".into(),
            auv: None,
            scan: 6,
            at_s: 0.0,
            back_scan: Some(8),
        };
        let world = Kill {
            node: "world".into(),
            ..recorder.clone()
        };
        let kills = [kill(1, 5), recorder.clone(), world];
        assert_eq!(allowed_gaps(&kills, &[rejoin(1, 7)], 15).len(), 2);
        let gaps = recorder_gaps(&kills, 2, 15);
        let expect: BTreeSet<(u32, u64)> = (5..=10).flat_map(|s| [(0, s), (1, s)]).collect();
        assert_eq!(gaps, expect);
        // Never back: to the end of the run.
        let lost = Kill {
            back_scan: None,
            ..recorder
        };
        assert_eq!(recorder_gaps(&[lost], 1, 15).len(), 11);
    }

    #[test]
    fn memory_that_grows_in_the_last_third_is_not_flat() {
        let mut rss = BTreeMap::new();
        rss.insert(("a".to_owned(), 1), vec![100_000; 12]);
        let mut growing = vec![100_000; 8];
        growing.extend([100_000, 112_000, 130_000, 150_000]);
        rss.insert(("b".to_owned(), 2), growing);
        rss.insert(("c".to_owned(), 3), vec![1; 3]);
        let m = judge_memory(&rss, 0);
        assert_eq!((m.judged, m.unjudged), (2, 1));
        assert!(m.processes[0].flat);
        assert!(!m.processes[1].flat, "{:?}", m.processes[1]);
        assert!(!m.flat);
        assert_eq!(m.worst_growth_kb, 50_000);
    }
}
