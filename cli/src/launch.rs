//! `auvnet launch`: the fleet of processes. Spawns the source, world, channel, recorder and
//! one process per AUV (the node binaries beside this one), in Zenoh peer mode on loopback
//! with multicast scouting off: the launcher's own Zenoh peer listens on a free port, every
//! node listens on any port and connects to it, and gossip makes the full mesh. Each node's log lines
//! reach stderr prefixed with its name. The launch ends when the recorder has written the
//! run (then every other node leaves on its own), on Ctrl-C or SIGTERM (forwarded to every
//! node), or when the source, world, channel or recorder exits before the recorder is done
//! (the run cannot complete without them); it exits non-zero if any node failed.
//!
//! The start is watched: the launcher is a Zenoh peer of the run too, and sees each node's
//! liveliness token, each AUV's "ready" (its first navigation) and the first ping. A node
//! that exits before the run has started, or a run not started within `--start-timeout-s`,
//! stops the launch with the names of the nodes at fault (the first ping waits for the
//! whole fleet, so without this the others would wait forever).
//! Signals go to the nodes with `kill(2)`, and every node gets SIGTERM from the kernel if
//! the launcher dies (Linux's parent-death signal), so none outlives it.
//!
//! With `--restart` every AUV, the source, the world and the channel write a checkpoint
//! (`--checkpoint`, by default `OUT/checkpoints`; an AUV after each scan, the others before
//! each publication) and one that dies once the run has started (a crash, a SIGKILL) is
//! started again at once with `--rejoin`, its log appended to; the launcher says so on
//! stderr and lists the restart in `launch.json`, and the recorder lists an AUV's rejoin in
//! `summary.json` (its rows of the scans it was down are missing there). One that fails by
//! itself [`MAX_RESTARTS_IN_WINDOW`] times within [`RESTART_WINDOW_S`] is left down (a
//! core node left down then ends the launch). The recorder is restarted too: it takes up
//! its journal (`OUT/recorder.journal`), and the rows of the scans it was down are missing.
//! The modem bridges are not restarted: one gone still ends the launch (a bridge keeps no
//! checkpoint of its cumulative link counts, so one started afresh would report counts
//! that went backwards).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use auvnet_modem::Protocol;
use auvnet_science::planner::Strategy;
use clap::Args;
use serde::Serialize;

use crate::run::ScenarioArgs;

#[derive(Debug, Args)]
pub struct LaunchArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// cnet, cmnet, ncnet or coordinated.
    #[arg(long, default_value = "cnet")]
    pub strategy: Strategy,
    /// Seed of the truth, the contacts and every replica.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Folder for the records, figures and node logs (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// The run id in every key (default: launch-<pid>), so that fleets on one network
    /// don't hear each other.
    #[arg(long)]
    pub run: Option<String>,
    /// Wall-clock deadline per scan, milliseconds: an AUV not done by then is charged a
    /// miss and the others go on.
    #[arg(long, default_value_t = 10_000)]
    pub scan_deadline_ms: u64,
    /// Ping in real time (the scenario's scan period, divided by --warp).
    #[arg(long)]
    pub realtime: bool,
    /// With --realtime: how many times faster than the scenario's clock.
    #[arg(long, default_value_t = 1.0, requires = "realtime")]
    pub warp: f64,
    /// Gives up (stopping every node, exit non-zero) after this many seconds.
    #[arg(long)]
    pub timeout_s: Option<f64>,
    /// Gives up if the run has not started (every node up and ready, the first ping out)
    /// within this many seconds, naming the nodes that are missing.
    #[arg(long, default_value_t = DEFAULT_START_TIMEOUT_S)]
    pub start_timeout_s: f64,
    /// Reports cross acoustic modems instead of the channel: one `auvnet-modem` bridge per
    /// AUV, on emulated modems (`auvnet modem-sim`, at --warp) for evologics and whoi, or
    /// on UDP datagrams between the bridges for udp.
    #[arg(long)]
    pub modem: Option<Protocol>,
    /// With --modem: the TDMA slot of the bridges, milliseconds (default: theirs).
    #[arg(long, requires = "modem")]
    pub slot_ms: Option<u64>,
    /// With --modem evologics|whoi: a fault for the emulator, MODEM:KIND:N (as
    /// `auvnet modem-sim --fault`). Repeatable.
    #[arg(long, value_name = "MODEM:KIND:N", requires = "modem", value_parser = crate::modem::parse_fault)]
    pub modem_fault: Vec<(usize, auvnet_modem::emulator::Fault)>,
    /// With --modem evologics|whoi: modems already listening at HOST:PORT0 (AUV i's on
    /// PORT0 + i: an `auvnet modem-sim` of one's own, or real modems behind TCP), instead
    /// of an emulator started by the launch.
    #[arg(
        long,
        value_name = "HOST:PORT0",
        requires = "modem",
        conflicts_with = "modem_fault"
    )]
    pub modem_at: Option<std::net::SocketAddr>,
    /// A credentials folder (`auvnet keys init DIR --auvs N`): every node, the launcher's
    /// own peer and the modem emulator on mutual TLS (tls/127.0.0.1 endpoints) with their
    /// own certificates, the folder's access-control policy enforced by each.
    #[arg(long, value_name = "DIR")]
    pub secure: Option<PathBuf>,
    /// Leave out DIR/run.mcap (the run as Foxglove messages).
    #[arg(long)]
    pub no_mcap: bool,
    /// Serve the run live to the Foxglove app over its WebSocket protocol while the fleet
    /// runs (the recorder serves it; with --realtime --warp X it is watchable).
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765", value_parser = parse_live_address)]
    pub live: Option<std::net::SocketAddr>,
    /// With --secure: serve --live anyway. The live view is plain WebSocket, neither
    /// encrypted nor access-controlled, so a secure launch refuses it without this flag.
    #[arg(long, requires = "live")]
    pub live_plaintext: bool,
    /// An AUV, source, world, channel or recorder that dies mid-run is started again with
    /// `--rejoin`: an AUV takes a peer's replica, or its own checkpoint, or the prior, and
    /// goes on from the fleet's scan; the source, world and channel take up their
    /// checkpoints, the recorder its journal.
    #[arg(long)]
    pub restart: bool,
    /// With --restart: where the nodes write their checkpoints (default: OUT/checkpoints).
    #[arg(long, value_name = "DIR", requires = "restart")]
    pub checkpoint: Option<PathBuf>,
}

/// How long a fleet may take to come up: each node builds its mission (the acoustic tables)
/// before it declares itself, all of them at once on a laptop's cores.
pub const DEFAULT_START_TIMEOUT_S: f64 = 60.0;

/// The --modem flags that cannot go together, refused before anything starts: over UDP
/// there is no emulator to take faults and no modem to reach.
fn check_modem_flags(args: &LaunchArgs) -> Result<()> {
    if args.modem == Some(Protocol::Udp) {
        if args.modem_at.is_some() {
            bail!("--modem-at: a UDP link has no modems to reach");
        }
        if let Some((modem, fault)) = args.modem_fault.first() {
            bail!(
                "--modem-fault {}: --modem udp has no emulator to inject it (faults are the \
                 emulator's, for --modem evologics|whoi)",
                fault_arg(*modem, *fault)
            );
        }
    }
    Ok(())
}

/// What `launch.json` says about one node.
#[derive(Debug, Clone, Serialize)]
pub struct NodeOutcome {
    pub name: String,
    /// Its process id (the last incarnation's).
    pub pid: u32,
    /// The exit code; None if killed by a signal.
    pub exit_code: Option<i32>,
    pub success: bool,
    /// Its peak resident memory, MiB (`ru_maxrss` of wait4(2) when it was reaped; at least
    /// the launcher's own resident memory when it forked the node); None if the launcher
    /// did not reap it itself.
    pub peak_rss_mb: Option<f64>,
    /// The CPU time it used, user and system, seconds (the same wait4(2)).
    pub cpu_s: Option<f64>,
}

/// What a launch did, written to `DIR/launch.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LaunchOutcome {
    pub auvs: usize,
    pub scans: u64,
    pub wall_s: f64,
    pub interrupted: bool,
    /// Why the fleet never started, if it did not.
    pub failed_start: Option<String>,
    /// The last incarnation of each node.
    pub nodes: Vec<NodeOutcome>,
    /// The nodes started again with --restart, in order.
    pub restarts: Vec<Restart>,
}

/// `--restart` gives up on a node that fails by itself (not SIGKILLed) this many times within
/// [`RESTART_WINDOW_S`].
pub const MAX_RESTARTS_IN_WINDOW: usize = 5;
pub const RESTART_WINDOW_S: f64 = 30.0;

/// One restart of a node that died mid-run.
#[derive(Debug, Clone, Serialize)]
pub struct Restart {
    pub name: String,
    /// The last scan pinged when it was started again.
    pub scan: u64,
    /// Seconds since the launch began.
    pub at_s: f64,
    /// How the incarnation before ended: an exit code, or the signal that killed it.
    pub exit_code: Option<i32>,
    pub signal: Option<i32>,
    /// The process ids of the incarnation that died and of the one started.
    pub pid_before: u32,
    pub pid: u32,
}

/// What a launch's observer sees, every turn of the launcher's loop (about every 20 ms):
/// the run, the endpoint every node connects to, the last scan pinged, and each running
/// node's name and process id. `auvnet soak` samples memory and kills nodes with it.
pub struct Observation<'a> {
    pub run: &'a auvnet_msgs::RunId,
    pub endpoint: &'a str,
    pub scan: Option<u64>,
    pub elapsed: Duration,
    pub running: Vec<(&'a str, u32)>,
}

impl LaunchOutcome {
    pub fn failed(&self) -> Vec<&NodeOutcome> {
        self.nodes.iter().filter(|n| !n.success).collect()
    }
}

/// How long the other nodes get to leave after the recorder is done, or after a stop.
const LEAVE_GRACE: Duration = Duration::from_secs(15);

pub fn launch(args: &LaunchArgs) -> Result<()> {
    let outcome = launch_fleet(args, true)?;
    let failed = outcome.failed();
    if outcome.interrupted {
        bail!("interrupted; every node stopped");
    }
    if let Some(problem) = &outcome.failed_start {
        bail!("{problem}; logs in {}", args.out.join("logs").display());
    }
    if !failed.is_empty() {
        let names: Vec<String> = failed
            .iter()
            .map(|n| match n.exit_code {
                Some(code) => format!("{} (exit {code})", n.name),
                None => format!("{} (killed)", n.name),
            })
            .collect();
        bail!(
            "{} failed; logs in {}",
            names.join(", "),
            args.out.join("logs").display()
        );
    }
    eprintln!(
        "{} AUVs, {} scans in {:.1} s -> {}",
        outcome.auvs,
        outcome.scans,
        outcome.wall_s,
        args.out.display()
    );
    Ok(())
}

/// Runs the fleet; `echo` forwards the nodes' logs to stderr (they always go to
/// `DIR/logs/<node>.log`).
pub fn launch_fleet(args: &LaunchArgs, echo: bool) -> Result<LaunchOutcome> {
    launch_fleet_observed(args, echo, &mut |_| {})
}

/// [`launch_fleet`], calling `observe` on every turn of the watch loop.
pub fn launch_fleet_observed(
    args: &LaunchArgs,
    echo: bool,
    observe: &mut dyn FnMut(&Observation<'_>),
) -> Result<LaunchOutcome> {
    // Fails here, with the file and field, rather than in every node.
    let scenario = args.scenario.load()?;
    let seconds = |flag: &str, t: f64| match Duration::try_from_secs_f64(t) {
        Ok(d) if t > 0.0 => Ok(d),
        _ => Err(anyhow::anyhow!(
            "{flag} {t}: must be a positive number of seconds"
        )),
    };
    let timeout = args
        .timeout_s
        .map(|t| seconds("--timeout-s", t))
        .transpose()?;
    let start_timeout = seconds("--start-timeout-s", args.start_timeout_s)?;
    // The same checks as every node's, before any node starts.
    if args.realtime {
        auvnet_nodes::limits::ping_period(scenario.target.scan_period_s, args.warp)
            .map_err(anyhow::Error::msg)?;
    } else {
        auvnet_nodes::limits::scan_deadline(args.scan_deadline_ms).map_err(anyhow::Error::msg)?;
    }
    let live = live_address(args)?;
    if let Some(at) = live {
        eprintln!(
            "[launch] live view at ws://{at}: in the Foxglove app, Open connection, Foxglove \
             WebSocket, ws://{at} (or https://app.foxglove.dev/?ds=foxglove-websocket&ds.url=ws://{at}); \
             layout: {}/foxglove-layout.json",
            args.out.display()
        );
    }
    check_modem_flags(args)?;
    let bin_dir = node_bin_dir()?;
    let logs = args.out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    if live.is_some() {
        // The layout for the live view now; the recorder writes it again with run.mcap.
        auvnet_report::write_file(
            &args.out.join("foxglove-layout.json"),
            &auvnet_report::layout::layout(&scenario)?,
        )?;
    }
    let run = args
        .run
        .clone()
        .unwrap_or_else(|| format!("launch-{}", std::process::id()));
    let run_id = auvnet_msgs::RunId::new(run.clone()).context("--run")?;
    let port = free_port()?;
    // With credentials every link is mutual TLS; the certificates name 127.0.0.1.
    let protocol = if args.secure.is_some() { "tls" } else { "tcp" };
    let seed_endpoint = format!("{protocol}/127.0.0.1:{port}");

    let mut common: Vec<String> = vec![
        "-m".into(),
        "peer".into(),
        "--no-multicast-scouting".into(),
        "--scenario".into(),
        args.scenario.scenario.display().to_string(),
        "--run".into(),
        run,
        "--seed".into(),
        args.seed.to_string(),
        "--strategy".into(),
        args.strategy.to_string(),
        "--scan-deadline-ms".into(),
        args.scan_deadline_ms.to_string(),
    ];
    for set in args.scenario.all_sets() {
        common.push("--set".into());
        common.push(set);
    }
    if args.realtime {
        common.extend(["--realtime".into(), "--warp".into(), args.warp.to_string()]);
    }
    if args.modem.is_some() {
        common.push("--modem".into());
    }
    let secure = secure_args(args.secure.as_deref())?;
    common.extend(secure.iter().cloned());
    let connect = vec![
        "-l".to_owned(),
        format!("{protocol}/127.0.0.1:0"),
        "-e".to_owned(),
        seed_endpoint.clone(),
    ];

    // (name, binary, its own arguments, whether it takes the nodes' common ones).
    let mut specs: Vec<(String, String, Vec<String>, bool)> = vec![(
        "recorder".into(),
        "auvnet-recorder".into(),
        [
            connect.clone(),
            vec!["--out".into(), args.out.display().to_string()],
            if args.no_mcap {
                vec!["--no-mcap".into()]
            } else {
                Vec::new()
            },
            live.map(|at| vec!["--live".into(), at.to_string()])
                .unwrap_or_default(),
        ]
        .concat(),
        true,
    )];
    let links = if args.modem.is_some() {
        &["source", "world"][..]
    } else {
        &["source", "world", "channel"][..]
    };
    for kind in links {
        specs.push((
            kind.to_string(),
            format!("auvnet-{kind}"),
            connect.clone(),
            true,
        ));
    }
    let fleet = scenario.auvs.len();
    if let Some(protocol) = args.modem {
        let (host, base) = match args.modem_at {
            // An IPv6 host in brackets, as the device syntax has it.
            Some(std::net::SocketAddr::V6(at)) => (format!("[{}]", at.ip()), at.port()),
            Some(at) => (at.ip().to_string(), at.port()),
            None => ("127.0.0.1".to_owned(), free_ports(fleet)?),
        };
        let devices: Vec<String> = match protocol {
            Protocol::Udp => (0..fleet)
                .map(|i| {
                    let peers: Vec<String> = (0..fleet)
                        .filter(|&j| j != i)
                        .map(|j| format!("{}=127.0.0.1:{}", j + 1, usize::from(base) + j))
                        .collect();
                    format!(
                        "udp:127.0.0.1:{},{}",
                        usize::from(base) + i,
                        peers.join(",")
                    )
                })
                .collect(),
            _ => (0..fleet)
                .map(|i| format!("tcp:{host}:{}", usize::from(base) + i))
                .collect(),
        };
        if protocol != Protocol::Udp && args.modem_at.is_none() {
            let mut sim: Vec<String> = vec![
                "modem-sim".into(),
                args.scenario.scenario.display().to_string(),
                "--protocol".into(),
                protocol.to_string(),
                "--listen".into(),
                format!("127.0.0.1:{base}"),
                "--warp".into(),
                args.warp.to_string(),
                "--seed".into(),
                args.seed.to_string(),
                "--run".into(),
                run_id.to_string(),
                "-e".into(),
                seed_endpoint.clone(),
                "--no-multicast-scouting".into(),
            ];
            sim.extend(secure.iter().cloned());
            for set in args.scenario.all_sets() {
                sim.push("--set".into());
                sim.push(set);
            }
            for (modem, fault) in &args.modem_fault {
                sim.push("--fault".into());
                sim.push(fault_arg(*modem, *fault));
            }
            specs.push((MODEM_SIM.into(), "auvnet".into(), sim, false));
        }
        for (auv, device) in devices.into_iter().enumerate() {
            let mut bridge = [
                connect.clone(),
                vec![
                    "--auv".into(),
                    auv.to_string(),
                    "--protocol".into(),
                    protocol.to_string(),
                    "--device".into(),
                    device,
                ],
            ]
            .concat();
            if let Some(ms) = args.slot_ms {
                bridge.extend(["--slot-ms".into(), ms.to_string()]);
            }
            specs.push((format!("modem-{auv}"), "auvnet-modem".into(), bridge, true));
        }
    }
    let checkpoints = args
        .restart
        .then(|| {
            args.checkpoint
                .clone()
                .unwrap_or_else(|| args.out.join("checkpoints"))
        })
        .map(|dir| {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            std::fs::canonicalize(&dir).with_context(|| format!("--checkpoint {}", dir.display()))
        })
        .transpose()?;
    // The source, world and channel checkpoint too, to be restarted with --rejoin (the
    // recorder's journal is always in OUT).
    if let Some(dir) = &checkpoints {
        for (name, _, own, _) in specs.iter_mut() {
            if matches!(name.as_str(), "source" | "world" | "channel") {
                own.extend(["--checkpoint".into(), dir.display().to_string()]);
            }
        }
    }
    for auv in 0..fleet {
        let mut own = [connect.clone(), vec!["--auv".into(), auv.to_string()]].concat();
        if let Some(dir) = &checkpoints {
            own.extend(["--checkpoint".into(), dir.display().to_string()]);
        }
        specs.push((format!("auv-{auv}"), "auvnet-auv".into(), own, true));
    }

    let stop = stop_on_signal();
    let started = Instant::now();
    // The emulator is no member of the run: it has no token to wait for.
    let expected: Vec<String> = specs
        .iter()
        .map(|(name, ..)| name.clone())
        .filter(|name| name != MODEM_SIM)
        .collect();
    // Listening before any node starts: every node connects to it, so it hears each one
    // directly, whatever the mesh does.
    if let Some(dir) = &args.secure {
        // Every certificate there before any node starts, or the one missing named.
        for name in expected.iter().map(String::as_str).chain([
            auvnet_msgs::NodeName::LAUNCHER,
            auvnet_nodes::secure::MODEM_SIM,
        ]) {
            auvnet_nodes::secure::Credentials::load(dir, name)?;
        }
    }
    let start = watch_start(&run_id, &seed_endpoint, &expected, args.secure.as_deref())?;
    let mut fleet = Fleet::default();
    for (name, bin, extra, takes_common) in specs {
        let mut argv = if takes_common {
            common.clone()
        } else {
            Vec::new()
        };
        argv.extend(extra);
        let node = Node::spawn(name, bin_dir.join(&bin), argv, &logs, echo, false)?;
        fleet.nodes.push(node);
    }
    let mut restarts: Vec<Restart> = Vec::new();
    let mut given_up: Vec<String> = Vec::new();

    let mut interrupted = false;
    let mut stopping = false;
    let mut leaving_since: Option<Instant> = None;
    let mut started_run = false;
    let mut failed_start: Option<String> = None;
    loop {
        fleet.reap()?;
        let pinged_scan = start.lock().unwrap_or_else(|e| e.into_inner()).last_ping;
        if args.restart
            && started_run
            && leaving_since.is_none()
            && !stopping
            && !stop.load(Ordering::SeqCst)
            && !recorder_succeeded(&fleet)
        {
            for node in fleet.nodes.iter_mut() {
                let Some(status) = node.status.filter(|s| !s.success()) else {
                    continue;
                };
                if !restartable(&node.name) || given_up.contains(&node.name) {
                    continue;
                }
                use std::os::unix::process::ExitStatusExt;
                let scan = pinged_scan.unwrap_or(0);
                // An AUV that fails by itself as soon as it starts (a bad setting, a
                // panic) would otherwise be started again every turn of this loop, for the
                // rest of the run. A SIGKILL comes from outside (an operator, the soak) and
                // says nothing of the next start, so it is not counted.
                let now = started.elapsed().as_secs_f64();
                let killed = |signal: Option<i32>| signal == Some(nix::libc::SIGKILL);
                let recent = restarts
                    .iter()
                    .filter(|r| {
                        r.name == node.name && now - r.at_s < RESTART_WINDOW_S && !killed(r.signal)
                    })
                    .count();
                if !killed(status.signal()) && recent >= MAX_RESTARTS_IN_WINDOW {
                    eprintln!(
                        "[launch] {} exited with {status} at scan {scan}, its {}th failure in \
                         {RESTART_WINDOW_S} s: leaving it down (see its log)",
                        node.name,
                        recent + 1
                    );
                    given_up.push(node.name.clone());
                    continue;
                }
                let pid_before = node.child.id();
                node.restart(&logs, echo)?;
                eprintln!(
                    "[launch] {} (pid {pid_before}) exited with {status} at scan {scan}: \
                     restarted it with --rejoin (pid {})",
                    node.name,
                    node.child.id()
                );
                restarts.push(Restart {
                    name: node.name.clone(),
                    scan,
                    at_s: now,
                    exit_code: status.code(),
                    signal: status.signal(),
                    pid_before,
                    pid: node.child.id(),
                });
            }
        }
        observe(&Observation {
            run: &run_id,
            endpoint: &seed_endpoint,
            scan: pinged_scan,
            elapsed: started.elapsed(),
            running: fleet
                .nodes
                .iter()
                .filter(|n| n.status.is_none())
                .map(|n| (n.name.as_str(), n.child.id()))
                .collect(),
        });
        if fleet.all_exited() {
            break;
        }
        if !started_run && leaving_since.is_none() {
            let missing = start
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .missing(&expected);
            // A recorder that wrote the run saw it start, however fast it went.
            started_run = missing.is_none() || recorder_succeeded(&fleet);
            // A node leaves with success only once the recorder is done (or on a stop), so
            // only a failed or killed one tells of a start gone wrong; the watcher may also
            // join a fast run only after its first ping.
            let exited: Vec<&str> = fleet
                .nodes
                .iter()
                .filter(|n| n.failed())
                .map(|n| n.name.as_str())
                .collect();
            let problem = match missing {
                _ if started_run => None,
                Some(_) if !exited.is_empty() => Some(format!(
                    "{} exited before the run started",
                    exited.join(", ")
                )),
                Some(missing) if started.elapsed() > start_timeout => Some(format!(
                    "the run had not started after {:.0} s (--start-timeout-s): {missing}",
                    start_timeout.as_secs_f64()
                )),
                _ => None,
            };
            if let Some(problem) = problem {
                eprintln!("[launch] {problem}: stopping every node");
                failed_start = Some(problem);
                fleet.terminate();
                leaving_since = Some(Instant::now());
            }
        }
        let recorder_done = fleet.exited("recorder");
        // A core node that failed (and, with --restart, was not started again): the run
        // cannot complete. One that left cleanly did so because the recorder is done (its
        // process may still be exiting), or on a stop.
        let core_failed = fleet.nodes.iter().any(|n| {
            let core = matches!(n.name.as_str(), "source" | "world" | "channel" | "recorder");
            core && n.failed()
        });
        if stop.load(Ordering::SeqCst) && !stopping {
            stopping = true;
            // After the recorder has written the run, a stop only hurries the others out.
            interrupted = !recorder_succeeded(&fleet);
            eprintln!("[launch] stopping every node");
            fleet.terminate();
            leaving_since = Some(Instant::now());
        } else if timeout.is_some_and(|t| started.elapsed() > t) && leaving_since.is_none() {
            eprintln!(
                "[launch] timed out after {:?}: stopping every node",
                timeout.unwrap()
            );
            fleet.terminate();
            leaving_since = Some(Instant::now());
        } else if core_failed && leaving_since.is_none() {
            eprintln!(
                "[launch] a core node (source, world, channel, recorder) is gone: stopping every node"
            );
            fleet.terminate();
            leaving_since = Some(Instant::now());
        } else if recorder_done && leaving_since.is_none() {
            // The others leave when they see the recorder's token go; the emulator runs
            // until it is stopped.
            fleet.terminate_named(MODEM_SIM);
            leaving_since = Some(Instant::now());
        }
        if leaving_since.is_some_and(|t| t.elapsed() > LEAVE_GRACE) {
            for node in fleet
                .nodes
                .iter_mut()
                .filter(|n| n.status.is_none() && !n.killed)
            {
                eprintln!("[launch] {} did not leave: killing it", node.name);
                let _ = node.child.kill();
                node.killed = true;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let wall_s = started.elapsed().as_secs_f64();
    let nodes: Vec<NodeOutcome> = fleet
        .nodes
        .iter_mut()
        .map(|n| {
            for pump in n.pumps.drain(..) {
                let _ = pump.join();
            }
            let status = n.status.expect("every node exited");
            NodeOutcome {
                name: n.name.clone(),
                pid: n.child.id(),
                exit_code: status.code(),
                success: status.success(),
                peak_rss_mb: n.usage.map(|u| u.peak_rss_mb),
                cpu_s: n.usage.map(|u| u.cpu_s),
            }
        })
        .collect();
    let outcome = LaunchOutcome {
        auvs: scenario.auvs.len(),
        scans: scenario.scans,
        wall_s,
        interrupted,
        failed_start,
        nodes,
        restarts,
    };
    auvnet_report::write_json(&args.out.join("launch.json"), &outcome)?;
    Ok(outcome)
}

/// `--live`'s address: an IP address and port, or a host name (`localhost:8765`) resolved
/// to its first address.
fn parse_live_address(text: &str) -> Result<std::net::SocketAddr, String> {
    use std::net::ToSocketAddrs;
    if let Ok(at) = text.parse() {
        return Ok(at);
    }
    text.to_socket_addrs()
        .map_err(|e| format!("{text}: {e} (give HOST:PORT, e.g. 127.0.0.1:8765)"))?
        .next()
        .ok_or_else(|| format!("{text}: the host has no address"))
}

/// Whether `--restart` starts node `name` again when it dies mid-run: the AUVs, the
/// source, world and channel (from their checkpoints) and the recorder (from its journal);
/// not a modem bridge.
fn restartable(name: &str) -> bool {
    name.starts_with("auv-") || matches!(name, "source" | "world" | "channel" | "recorder")
}

fn recorder_succeeded(fleet: &Fleet) -> bool {
    fleet
        .nodes
        .iter()
        .any(|n| n.name == "recorder" && n.status.is_some_and(|s| s.success()))
}

/// Zenoh's threads in each node a launch starts, as `ZENOH_RUNTIME` (when the launcher's
/// own environment does not set it): one receive worker instead of two, and the acceptor's
/// and the network's tasks on the application's thread instead of threads of their own.
/// A fleet runs some twenty processes of about eleven Zenoh threads each on a couple of
/// cores, and most of its Zenoh cost is threads waking each other (context switches), not
/// work. Measured (`auvnet launch collab13 --auvs 16`, user + system time, six times each
/// way, alternated, other sessions' work on the cores): 191.7-201.1 ms of CPU a scan
/// against 202.0-209.4 with Zenoh's defaults, the same wall time (12.6-13.7 s against
/// 12.7-14.1 s) and records. Handing the transmit and receive tasks over too cut a few ms
/// more but was up to 30% slower in wall time with other work on the cores, so they keep
/// their threads.
const NODE_ZENOH_RUNTIME: &str =
    "(rx: (worker_threads: 1), acc: (handover: app), net: (handover: app))";

struct Node {
    name: String,
    /// The program and its arguments, to start it again.
    program: PathBuf,
    argv: Vec<String>,
    child: Child,
    status: Option<ExitStatus>,
    /// What the exited process used, from its reaping.
    usage: Option<Usage>,
    pumps: Vec<std::thread::JoinHandle<()>>,
    killed: bool,
}

impl Node {
    /// Starts node `name`, its output to `logs/<name>.log` (appended to with `append`,
    /// as for a restart) and, with `echo`, to stderr.
    fn spawn(
        name: String,
        program: PathBuf,
        argv: Vec<String>,
        logs: &Path,
        echo: bool,
        append: bool,
    ) -> Result<Node> {
        let log = logs.join(format!("{name}.log"));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(&log)
            .with_context(|| format!("creating {}", log.display()))?;
        let file = Arc::new(std::sync::Mutex::new(file));
        let mut command = Command::new(&program);
        command
            .args(&argv)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if std::env::var_os("ZENOH_RUNTIME").is_none() {
            command.env("ZENOH_RUNTIME", NODE_ZENOH_RUNTIME);
        }
        stop_with_parent(&mut command);
        let mut child = command
            .spawn()
            .with_context(|| format!("starting {}", program.display()))?;
        let mut pumps = Vec::new();
        if let Some(out) = child.stdout.take() {
            pumps.push(pump(name.clone(), out, file.clone(), echo));
        }
        if let Some(err) = child.stderr.take() {
            pumps.push(pump(name.clone(), err, file, echo));
        }
        Ok(Node {
            name,
            program,
            argv,
            child,
            status: None,
            usage: None,
            pumps,
            killed: false,
        })
    }

    /// Starts a node that died again, with `--rejoin` (once on its command line).
    fn restart(&mut self, logs: &Path, echo: bool) -> Result<()> {
        let mut argv = self.argv.clone();
        if !argv.iter().any(|a| a == "--rejoin") {
            argv.push("--rejoin".into());
        }
        let mut again = Node::spawn(
            self.name.clone(),
            self.program.clone(),
            argv,
            logs,
            echo,
            true,
        )?;
        // The old incarnation's output is read to its end before its pumps are dropped.
        for pump in self.pumps.drain(..) {
            let _ = pump.join();
        }
        std::mem::swap(self, &mut again);
        Ok(())
    }

    fn failed(&self) -> bool {
        self.status.is_some_and(|s| !s.success())
    }
}

/// What a node's process used over its life.
#[derive(Debug, Clone, Copy)]
struct Usage {
    peak_rss_mb: f64,
    cpu_s: f64,
}

/// Reaps `child` if it has exited, with its status and what it used (wait4(2) with
/// WNOHANG). std's `try_wait` gives the status only, and a reaped process's peak memory
/// and CPU time are gone with it; `/proc/<pid>/status` has no `VmHWM` left by the time
/// the process can be seen to have exited.
fn try_wait_with_usage(child: &Child) -> std::io::Result<Option<(ExitStatus, Usage)>> {
    use nix::libc;
    use std::os::unix::process::ExitStatusExt;
    let pid = libc::pid_t::try_from(child.id()).map_err(std::io::Error::other)?;
    let mut status: libc::c_int = 0;
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: `status` and `usage` are valid for writes for the call's duration; the pid
    // is our own child's, which std has not reaped (only this function reaps it).
    let reaped = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, usage.as_mut_ptr()) };
    match reaped {
        -1 => Err(std::io::Error::last_os_error()),
        0 => Ok(None),
        _ => {
            // SAFETY: zeroed is a valid rusage, and wait4 filled it in for the reaped child.
            let usage = unsafe { usage.assume_init() };
            let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
            Ok(Some((
                ExitStatus::from_raw(status),
                Usage {
                    // Linux gives ru_maxrss in KiB.
                    peak_rss_mb: usage.ru_maxrss as f64 / 1024.0,
                    cpu_s: seconds(usage.ru_utime) + seconds(usage.ru_stime),
                },
            )))
        }
    }
}

/// The running nodes; whatever is still running when this is dropped (an error of the
/// launcher's own) is killed, so that no node outlives it.
#[derive(Default)]
struct Fleet {
    nodes: Vec<Node>,
}

impl Fleet {
    fn reap(&mut self) -> Result<()> {
        for node in self.nodes.iter_mut().filter(|n| n.status.is_none()) {
            if let Some((status, usage)) = try_wait_with_usage(&node.child)? {
                if !status.success() {
                    eprintln!("[launch] {} exited with {status}", node.name);
                }
                node.status = Some(status);
                node.usage = Some(usage);
            }
        }
        Ok(())
    }

    fn all_exited(&self) -> bool {
        self.nodes.iter().all(|n| n.status.is_some())
    }

    fn exited(&self, name: &str) -> bool {
        self.nodes
            .iter()
            .any(|n| n.name == name && n.status.is_some())
    }

    /// SIGTERM to every running node: each stops cleanly and closes its session.
    fn terminate(&mut self) {
        self.signal(|_| true);
    }

    /// SIGTERM to the running node `name`.
    fn terminate_named(&mut self, name: &str) {
        self.signal(|n| n.name == name);
    }

    fn signal(&mut self, which: impl Fn(&Node) -> bool) {
        for node in self.nodes.iter().filter(|n| n.status.is_none() && which(n)) {
            let Ok(pid) = i32::try_from(node.child.id()) else {
                continue;
            };
            // A node that has just exited (not yet reaped) makes this fail harmlessly.
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for node in self.nodes.iter_mut().filter(|n| n.status.is_none()) {
            let _ = node.child.kill();
            let _ = node.child.wait();
        }
    }
}

/// Copies a node's output to its log file and, with `echo`, to stderr, line by line,
/// adding the node's name to lines that don't start with it (a panic, Zenoh's own output).
/// It reads to the end whatever the bytes (invalid UTF-8 is shown with replacement
/// characters), so that a node is never blocked writing to a pipe nobody reads.
fn pump(
    name: String,
    stream: impl Read + Send + 'static,
    file: Arc<std::sync::Mutex<std::fs::File>>,
    echo: bool,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        use std::io::Write;
        let prefix = format!("[{name}]");
        let mut reader = BufReader::new(stream);
        let mut bytes = Vec::new();
        loop {
            bytes.clear();
            match reader.read_until(b'\n', &mut bytes) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(_) => break,
            }
            let text = String::from_utf8_lossy(&bytes);
            let line = text.trim_end_matches(['\n', '\r']);
            let line = if line.starts_with(&prefix) {
                line.to_owned()
            } else {
                format!("{prefix} {line}")
            };
            if let Ok(mut f) = file.lock() {
                let _ = writeln!(f, "{line}");
            }
            if echo {
                eprintln!("{line}");
            }
        }
    })
}

/// The folder of the node binaries: the one this executable is in.
fn node_bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the auvnet executable")?;
    let dir = exe
        .parent()
        .map(Path::to_path_buf)
        .context("the auvnet executable has no folder")?;
    for bin in [
        "auvnet-source",
        "auvnet-world",
        "auvnet-channel",
        "auvnet-recorder",
        "auvnet-auv",
        "auvnet-modem",
    ] {
        let path = dir.join(format!("{bin}{}", std::env::consts::EXE_SUFFIX));
        if !path.is_file() {
            bail!(
                "{} not found beside {}: build the workspace (cargo build --release)",
                path.display(),
                exe.display()
            );
        }
    }
    Ok(dir)
}

/// What the launcher sees of a fleet's start: the nodes whose liveliness tokens are up,
/// the AUVs that said they are ready (their navigation "done with scan 0"), and whether the
/// first ping went out.
#[derive(Debug, Default, Clone)]
struct StartState {
    up: std::collections::BTreeSet<String>,
    ready: std::collections::BTreeSet<String>,
    pinged: bool,
    /// The last scan the source pinged (from the source's own, decodable pings).
    last_ping: Option<u64>,
}

impl StartState {
    /// What keeps the run from starting, or None once it has (the first ping).
    fn missing(&self, expected: &[String]) -> Option<String> {
        if self.pinged {
            return None;
        }
        let not_up: Vec<&str> = expected
            .iter()
            .filter(|n| !self.up.contains(*n))
            .map(String::as_str)
            .collect();
        if !not_up.is_empty() {
            return Some(format!("{} never came up", not_up.join(", ")));
        }
        let not_ready: Vec<&str> = expected
            .iter()
            .filter(|n| n.starts_with("auv-") && !self.ready.contains(*n))
            .map(String::as_str)
            .collect();
        if !not_ready.is_empty() {
            return Some(format!(
                "{} came up but never reported ready",
                not_ready.join(", ")
            ));
        }
        Some("every node is ready but the source never pinged".to_owned())
    }
}

/// Watches a fleet's start with a Zenoh peer of the launcher's own, listening on `endpoint`
/// (the one every node connects to): liveliness tokens, the AUVs' first navigation, the
/// first ping.
/// `--secure DIR` for every node, DIR made absolute (the nodes may resolve paths
/// elsewhere), or nothing.
fn secure_args(dir: Option<&Path>) -> Result<Vec<String>> {
    let Some(dir) = dir else {
        return Ok(Vec::new());
    };
    let dir = std::fs::canonicalize(dir).with_context(|| format!("--secure {}", dir.display()))?;
    Ok(vec!["--secure".into(), dir.display().to_string()])
}

fn watch_start(
    run: &auvnet_msgs::RunId,
    endpoint: &str,
    expected: &[String],
    secure: Option<&Path>,
) -> Result<Arc<std::sync::Mutex<StartState>>> {
    // Only the run's own nodes are noted, so that strangers cannot grow the sets.
    let expected: Arc<std::collections::BTreeSet<String>> =
        Arc::new(expected.iter().cloned().collect());
    use auvnet_msgs::{Pattern, Topic};
    let state = Arc::new(std::sync::Mutex::new(StartState::default()));
    let zenoh = auvnet_nodes::ZenohArgs {
        mode: Some("peer".into()),
        listen: vec![endpoint.to_owned()],
        no_multicast_scouting: true,
        secure: secure.map(Path::to_path_buf),
        ..Default::default()
    };
    let config = zenoh.to_config(auvnet_msgs::NodeName::LAUNCHER)?;
    let run = run.clone();
    let sink = state.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
    std::thread::spawn(move || {
        let runtime = match tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
        {
            Ok(r) => r,
            Err(e) => {
                let _ = ready_tx.send(Err(e.into()));
                return;
            }
        };
        runtime.block_on(async move {
            let update = move |f: &dyn Fn(&mut StartState)| {
                f(&mut sink.lock().unwrap_or_else(|e| e.into_inner()));
            };
            let watched = async {
                let zerr = |e: zenoh::Error| anyhow::anyhow!("{e}");
                let session = zenoh::open(config).await.map_err(zerr)?;
                let (key_run, up, members) = (run.clone(), update.clone(), expected.clone());
                let tokens = session
                    .liveliness()
                    .declare_subscriber(Pattern::AllAlive.key_expr(&run))
                    .history(true)
                    .callback(move |sample| {
                        if let Ok((r, Topic::Alive { node })) =
                            Topic::parse(sample.key_expr().as_str())
                        {
                            let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                            if r == key_run && members.contains(node.as_str()) {
                                up(&|s: &mut StartState| {
                                    if alive {
                                        s.up.insert(node.to_string());
                                    } else {
                                        s.up.remove(node.as_str());
                                    }
                                });
                            }
                        }
                    })
                    .await
                    .map_err(zerr)?;
                let (ready, nav_run, members) = (update.clone(), run.clone(), expected.clone());
                let navs = session
                    .declare_subscriber(Pattern::AllNav.key_expr(&run))
                    .callback(move |sample| {
                        let Ok((r, Topic::Nav { auv })) = Topic::parse(sample.key_expr().as_str())
                        else {
                            return;
                        };
                        let bytes = sample.payload().to_bytes();
                        let Ok(nav) = auvnet_msgs::decode::<auvnet_msgs::Nav>(&bytes) else {
                            return;
                        };
                        let name = auvnet_msgs::NodeName::auv(auv);
                        let rightful = nav.header.sender == name && nav.header.run == nav_run;
                        if r == nav_run && rightful && nav.header.scan == 0 {
                            let name = name.to_string();
                            if members.contains(&name) {
                                ready(&|s: &mut StartState| {
                                    s.ready.insert(name.clone());
                                });
                            }
                        }
                    })
                    .await
                    .map_err(zerr)?;
                let (pinged, ping_run) = (update.clone(), run.clone());
                let pings = session
                    .declare_subscriber(Topic::Ping.key(&run))
                    .callback(move |sample| {
                        let bytes = sample.payload().to_bytes();
                        let scan = auvnet_msgs::decode::<auvnet_msgs::Ping>(&bytes)
                            .ok()
                            .filter(|m| {
                                m.header.sender == auvnet_msgs::NodeName::source()
                                    && m.header.run == ping_run
                            })
                            .map(|m| m.header.scan);
                        pinged(&|s: &mut StartState| {
                            if !s.pinged {
                                tracing::debug!("the launcher saw the first ping");
                            }
                            s.pinged = true;
                            if let Some(scan) = scan {
                                s.last_ping = s.last_ping.max(Some(scan));
                            }
                        })
                    })
                    .await
                    .map_err(zerr)?;
                anyhow::Ok((session, tokens, navs, pings))
            };
            match watched.await {
                Ok(kept) => {
                    let _ = ready_tx.send(Ok(()));
                    // Kept for the launcher's lifetime: the thread ends with the process.
                    let _kept = kept;
                    std::future::pending::<()>().await;
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        });
    });
    ready_rx
        .recv()
        .context("the start watcher did not start")?
        .context("opening the launcher's Zenoh session")?;
    Ok(state)
}

/// Asks the kernel to send the node SIGTERM when the launcher dies, however it dies.
fn stop_with_parent(command: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: the closure runs in the child between fork and exec and only makes the
        // prctl system call, which is async-signal-safe.
        unsafe {
            command.pre_exec(|| {
                nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM)
                    .map_err(std::io::Error::from)
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = command;
}

/// `MODEM:KIND:N` again, for the emulator's command line.
fn fault_arg(modem: usize, fault: auvnet_modem::emulator::Fault) -> String {
    use auvnet_modem::emulator::Fault;
    let (kind, n) = match fault {
        Fault::Error(n) => ("error", n),
        Fault::Busy(n) => ("busy", n),
        Fault::SendError(n) => ("send-error", n),
        Fault::SendBusy(n) => ("send-busy", n),
        Fault::Duplicate(n) => ("duplicate", n),
        Fault::Corrupt(n) => ("corrupt", n),
        Fault::Garble(n) => ("garble", n),
    };
    format!("{modem}:{kind}:{n}")
}

/// The emulator's name among the launched processes.
const MODEM_SIM: &str = "modem-sim";

/// The first of `n` consecutive ports free on loopback (bound, checked and released, as
/// [`free_port`]).
fn free_ports(n: usize) -> Result<u16> {
    for _ in 0..64 {
        let base = free_port()?;
        let all: Option<Vec<std::net::TcpListener>> = (0..n)
            .map(|i| {
                let port = base.checked_add(u16::try_from(i).ok()?)?;
                std::net::TcpListener::bind(("127.0.0.1", port)).ok()
            })
            .collect();
        let udp_too = (0..n).all(|i| {
            u16::try_from(i)
                .ok()
                .and_then(|i| base.checked_add(i))
                .is_some_and(|port| std::net::UdpSocket::bind(("127.0.0.1", port)).is_ok())
        });
        if all.is_some() && udp_too {
            return Ok(base);
        }
    }
    bail!("no {n} consecutive free ports on 127.0.0.1")
}

/// The address `--live` serves at, checked before any node starts: refused under
/// `--secure` without `--live-plaintext` (and loudly flagged with it), an address in use
/// named, port 0 resolved to the free port the recorder then binds (so that the address
/// printed is the one to connect to).
fn live_address(args: &LaunchArgs) -> Result<Option<std::net::SocketAddr>> {
    let Some(at) = args.live else {
        return Ok(None);
    };
    if args.secure.is_some() {
        ensure!(
            args.live_plaintext,
            "--live with --secure: the live view is plain WebSocket (no TLS, no access control: \
             anyone who reaches {at} sees the run); add --live-plaintext to serve it anyway"
        );
        eprintln!(
            "[launch] WARNING: --live-plaintext: the live view at {at} is neither encrypted nor \
             access-controlled, unlike the fleet's --secure links"
        );
    }
    let listener = std::net::TcpListener::bind(at).map_err(|e| {
        if e.kind() == std::io::ErrorKind::AddrInUse {
            anyhow::anyhow!("--live {at}: the address is already in use (give another HOST:PORT, or port 0 for any free one)")
        } else {
            anyhow::anyhow!("--live {at}: {e}")
        }
    })?;
    // Released for the recorder to bind; another process taking it in between makes the
    // recorder fail naming the address.
    Ok(Some(listener.local_addr()?))
}

fn free_port() -> Result<u16> {
    // Bound and released: the launcher's peer binds it again at once. Another process
    // taking it in between makes that fail, which the launch reports.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(listener.local_addr()?.port())
}

/// A flag that turns true on Ctrl-C or SIGTERM.
fn stop_on_signal() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let set = flag.clone();
    std::thread::spawn(move || {
        let Ok(runtime) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        runtime.block_on(auvnet_nodes::net::stop_signal());
        set.store(true, Ordering::SeqCst);
    });
    flag
}

#[derive(Debug, Args)]
pub struct FleetBenchArgs {
    /// The scenario (default: the built-in collab13's file).
    #[arg(long, default_value = "launch/scenarios/collab13.toml")]
    pub scenario: PathBuf,
    /// Fleet sizes to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16,32")]
    pub auvs: Vec<usize>,
    #[arg(long, default_value = "cnet")]
    pub strategy: Strategy,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// More scenario overrides, as for `auvnet run`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Where the runs are written (default: a folder under the system's temp dir, removed
    /// afterwards).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct FleetTiming {
    auvs: usize,
    scans: u64,
    /// Wall time of `auvnet launch`: processes started, sessions opened, missions built,
    /// every scan, the files and figures written, every node gone.
    launch_s: f64,
    /// Wall time of `auvnet run` of the same scenario and seed, in this process (one
    /// thread), files and figures included.
    run_s: f64,
    ratio: f64,
    launch_per_scan_ms: f64,
    run_per_scan_ms: f64,
    /// Whether the two wrote the same scans.csv.
    identical: bool,
    /// Each node kind's peak resident memory in the launch, MiB: the largest over the
    /// nodes of that kind (`auv` over every AUV), from `ru_maxrss` when each was reaped.
    peak_rss_mb: BTreeMap<String, f64>,
    /// Each node kind's CPU time (user and system) per scan, ms, the mean over the nodes
    /// of that kind: `auv` is one AUV process's cost of a scan, whoever else shares the
    /// cores.
    cpu_ms_per_scan: BTreeMap<String, f64>,
    /// Every node's CPU time per scan, summed, ms: the fleet's cost of a scan over the
    /// cores it has.
    fleet_cpu_ms_per_scan: f64,
    /// The machine's 1-minute load average after the launch (`/proc/loadavg`): the
    /// launch's own processes plus whatever else runs.
    loadavg_1m: Option<f64>,
}

#[derive(Debug, Serialize)]
struct FleetBench {
    strategy: Strategy,
    seed: u64,
    cores: usize,
    fleets: Vec<FleetTiming>,
}

/// `auvnet bench fleet`: the launch and the in-process run of the same scenario for each
/// fleet size, timed end to end.
pub fn bench_fleet(args: &FleetBenchArgs) -> Result<()> {
    let (root, temporary) = match &args.out {
        Some(dir) => (dir.clone(), false),
        None => (
            std::env::temp_dir().join(format!("auvnet-bench-fleet-{}", std::process::id())),
            true,
        ),
    };
    let mut fleets = Vec::new();
    for &auvs in &args.auvs {
        let scenario = ScenarioArgs {
            scenario: args.scenario.clone(),
            sets: args.sets.clone(),
            auvs: Some(auvs),
            threads: None,
        };
        let scans = scenario.load()?.scans;
        let launched = root.join(format!("launch-{auvs}"));
        let outcome = launch_fleet(
            &LaunchArgs {
                scenario: scenario.clone(),
                strategy: args.strategy,
                seed: args.seed,
                out: launched.clone(),
                run: None,
                scan_deadline_ms: 60_000,
                realtime: false,
                warp: 1.0,
                timeout_s: Some(1800.0),
                start_timeout_s: 600.0,
                modem: None,
                slot_ms: None,
                modem_fault: Vec::new(),
                modem_at: None,
                secure: None,
                no_mcap: false,
                live: None,
                live_plaintext: false,
                restart: false,
                checkpoint: None,
            },
            false,
        )?;
        let failed = outcome.failed();
        ensure!(
            failed.is_empty() && !outcome.interrupted,
            "the {auvs}-AUV launch failed ({:?}); logs in {}",
            failed.iter().map(|n| &n.name).collect::<Vec<_>>(),
            launched.join("logs").display()
        );
        let ran = root.join(format!("run-{auvs}"));
        let started = Instant::now();
        crate::run::run(&crate::run::RunArgs {
            scenario,
            strategy: args.strategy,
            seed: args.seed,
            out: ran.clone(),
            no_mcap: false,
        })?;
        let run_s = started.elapsed().as_secs_f64();
        let read = |dir: &Path| std::fs::read(dir.join("scans.csv")).ok();
        let identical = read(&launched).is_some() && read(&launched) == read(&ran);
        let (peak_rss_mb, cpu_ms_per_scan) = usage_by_kind(&outcome.nodes, scans);
        fleets.push(FleetTiming {
            auvs,
            scans,
            launch_s: outcome.wall_s,
            run_s,
            ratio: outcome.wall_s / run_s,
            launch_per_scan_ms: 1e3 * outcome.wall_s / scans as f64,
            run_per_scan_ms: 1e3 * run_s / scans as f64,
            identical,
            peak_rss_mb,
            cpu_ms_per_scan,
            fleet_cpu_ms_per_scan: 1e3 * outcome.nodes.iter().filter_map(|n| n.cpu_s).sum::<f64>()
                / scans.max(1) as f64,
            loadavg_1m: loadavg_1m(),
        });
    }
    if temporary {
        let _ = std::fs::remove_dir_all(&root);
    }
    crate::print_json(&FleetBench {
        strategy: args.strategy,
        seed: args.seed,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        fleets,
    })
}

/// A node's kind: its name without the index (`auv-3` and `modem-3` are `auv` and
/// `modem`; `world` is `world`).
fn node_kind(name: &str) -> &str {
    match name.rsplit_once('-') {
        Some((kind, index)) if !index.is_empty() && index.bytes().all(|b| b.is_ascii_digit()) => {
            kind
        }
        _ => name,
    }
}

/// Per node kind: the largest peak memory (MiB) and the mean CPU time per scan (ms) of the
/// nodes of that kind that the launcher reaped.
fn usage_by_kind(
    nodes: &[NodeOutcome],
    scans: u64,
) -> (BTreeMap<String, f64>, BTreeMap<String, f64>) {
    let mut peak: BTreeMap<String, f64> = BTreeMap::new();
    let mut cpu: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for node in nodes {
        let kind = node_kind(&node.name).to_owned();
        if let Some(mb) = node.peak_rss_mb {
            let max = peak.entry(kind.clone()).or_insert(0.0);
            *max = max.max(mb);
        }
        if let Some(s) = node.cpu_s {
            let (sum, n) = cpu.entry(kind).or_insert((0.0, 0));
            *sum += s;
            *n += 1;
        }
    }
    let per_scan = cpu
        .into_iter()
        .map(|(kind, (sum, n))| (kind, 1e3 * sum / n as f64 / scans.max(1) as f64))
        .collect();
    (peak, per_scan)
}

/// The 1-minute load average, if `/proc/loadavg` says.
fn loadavg_1m() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn live_takes_an_address_or_a_host_name() {
        assert_eq!(parse_live_address("127.0.0.1:0").unwrap().port(), 0);
        assert_eq!(
            parse_live_address("[::1]:8765").unwrap().to_string(),
            "[::1]:8765"
        );
        assert!(parse_live_address("localhost:0")
            .unwrap()
            .ip()
            .is_loopback());
        let e = parse_live_address("localhost").unwrap_err();
        assert!(e.contains("localhost") && e.contains("HOST:PORT"), "{e}");
    }

    #[test]
    fn node_kinds_and_their_usage() {
        assert_eq!(node_kind("auv-12"), "auv");
        assert_eq!(node_kind("modem-0"), "modem");
        assert_eq!(node_kind("world"), "world");
        assert_eq!(node_kind("modem-sim"), "modem-sim");
        let node = |name: &str, mb: Option<f64>, cpu: Option<f64>| NodeOutcome {
            name: name.into(),
            pid: 1,
            exit_code: Some(0),
            success: true,
            peak_rss_mb: mb,
            cpu_s: cpu,
        };
        let nodes = [
            node("auv-0", Some(40.0), Some(1.0)),
            node("auv-1", Some(60.0), Some(3.0)),
            node("world", Some(20.0), Some(0.5)),
            node("channel", None, None),
        ];
        let (peak, cpu) = usage_by_kind(&nodes, 100);
        assert_eq!(peak["auv"], 60.0);
        assert_eq!(peak["world"], 20.0);
        assert!(!peak.contains_key("channel"));
        assert_eq!(cpu["auv"], 20.0);
        assert_eq!(cpu["world"], 5.0);
    }

    /// A node whose output is not UTF-8 keeps being read to its end: every line reaches
    /// the log, the bad bytes shown as replacement characters.
    #[test]
    fn the_log_pump_reads_any_bytes_to_the_end() {
        let dir = std::env::temp_dir().join(format!("auvnet-pump-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("node.log");
        let file = Arc::new(std::sync::Mutex::new(std::fs::File::create(&path).unwrap()));
        let mut bytes: Vec<u8> = b"[node] INFO first\n".to_vec();
        bytes.extend_from_slice(&[0xff, 0xfe, b' ', 0xc3, b'\n']);
        for i in 0..10_000 {
            bytes.extend_from_slice(format!("line {i}\n").as_bytes());
        }
        bytes.extend_from_slice(b"no newline at the end");
        pump("node".into(), std::io::Cursor::new(bytes), file, false)
            .join()
            .unwrap();
        let log = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = log.lines().collect();
        assert_eq!(lines.len(), 1 + 1 + 10_000 + 1);
        assert_eq!(lines[0], "[node] INFO first");
        assert_eq!(lines[1], "[node] \u{fffd}\u{fffd} \u{fffd}");
        assert_eq!(lines[10_001], "[node] line 9999");
        assert_eq!(lines[10_002], "[node] no newline at the end");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
