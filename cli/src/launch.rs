//! `auvnet launch`: the fleet of processes. Spawns the source, world, channel, recorder and
//! one process per AUV (the node binaries beside this one), in Zenoh peer mode on loopback
//! with multicast scouting off: the recorder listens on a free port, everybody else listens
//! on any port and connects to it, and gossip makes the full mesh. Each node's log lines
//! reach stderr prefixed with its name. The launch ends when the recorder has written the
//! run (then every other node leaves on its own), on Ctrl-C or SIGTERM (forwarded to every
//! node), or when the source, world, channel or recorder exits before the recorder is done
//! (the run cannot complete without them); it exits non-zero if any node failed.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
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
}

/// What `launch.json` says about one node.
#[derive(Debug, Clone, Serialize)]
pub struct NodeOutcome {
    pub name: String,
    /// The exit code; None if killed by a signal.
    pub exit_code: Option<i32>,
    pub success: bool,
}

/// What a launch did, written to `DIR/launch.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LaunchOutcome {
    pub auvs: usize,
    pub scans: u64,
    pub wall_s: f64,
    pub interrupted: bool,
    pub nodes: Vec<NodeOutcome>,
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
    // Fails here, with the file and field, rather than in every node.
    let scenario = args.scenario.load()?;
    let timeout = match args.timeout_s {
        Some(t) if !(t.is_finite() && t > 0.0) => {
            bail!("--timeout-s {t}: must be a positive number of seconds")
        }
        t => t.map(Duration::from_secs_f64),
    };
    if args.realtime && !(args.warp.is_finite() && args.warp > 0.0) {
        bail!("--warp {}: must be a positive number", args.warp);
    }
    let bin_dir = node_bin_dir()?;
    let logs = args.out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let run = args
        .run
        .clone()
        .unwrap_or_else(|| format!("launch-{}", std::process::id()));
    let port = free_port()?;
    let seed_endpoint = format!("tcp/127.0.0.1:{port}");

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
    let listen = vec!["-l".to_owned(), seed_endpoint.clone()];
    let connect = vec![
        "-l".to_owned(),
        "tcp/127.0.0.1:0".to_owned(),
        "-e".to_owned(),
        seed_endpoint,
    ];

    let mut specs: Vec<(String, String, Vec<String>)> = vec![(
        "recorder".into(),
        "auvnet-recorder".into(),
        [listen, vec!["--out".into(), args.out.display().to_string()]].concat(),
    )];
    for kind in ["source", "world", "channel"] {
        specs.push((kind.into(), format!("auvnet-{kind}"), connect.clone()));
    }
    for auv in 0..scenario.auvs.len() {
        specs.push((
            format!("auv-{auv}"),
            "auvnet-auv".into(),
            [connect.clone(), vec!["--auv".into(), auv.to_string()]].concat(),
        ));
    }

    let stop = stop_on_signal();
    let started = Instant::now();
    let mut fleet = Fleet::default();
    for (name, bin, extra) in specs {
        let log = logs.join(format!("{name}.log"));
        let file =
            std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let file = Arc::new(std::sync::Mutex::new(file));
        let mut command = Command::new(bin_dir.join(&bin));
        command
            .args(&common)
            .args(&extra)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = command
            .spawn()
            .with_context(|| format!("starting {}", bin_dir.join(&bin).display()))?;
        let mut pumps = Vec::new();
        if let Some(out) = child.stdout.take() {
            pumps.push(pump(name.clone(), out, file.clone(), echo));
        }
        if let Some(err) = child.stderr.take() {
            pumps.push(pump(name.clone(), err, file, echo));
        }
        fleet.nodes.push(Node {
            name,
            child,
            status: None,
            pumps,
            killed: false,
        });
    }

    let mut interrupted = false;
    let mut stopping = false;
    let mut leaving_since: Option<Instant> = None;
    loop {
        fleet.reap()?;
        if fleet.all_exited() {
            break;
        }
        let recorder_done = fleet.exited("recorder");
        let core_failed = fleet.nodes.iter().any(|n| {
            let core = matches!(n.name.as_str(), "source" | "world" | "channel" | "recorder");
            core && (n.failed() || (n.status.is_some() && !recorder_done))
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
            // The others leave when they see the recorder's token go.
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
                exit_code: status.code(),
                success: status.success(),
            }
        })
        .collect();
    let outcome = LaunchOutcome {
        auvs: scenario.auvs.len(),
        scans: scenario.scans,
        wall_s,
        interrupted,
        nodes,
    };
    auvnet_report::write_json(&args.out.join("launch.json"), &outcome)?;
    Ok(outcome)
}

fn recorder_succeeded(fleet: &Fleet) -> bool {
    fleet
        .nodes
        .iter()
        .any(|n| n.name == "recorder" && n.status.is_some_and(|s| s.success()))
}

struct Node {
    name: String,
    child: Child,
    status: Option<ExitStatus>,
    pumps: Vec<std::thread::JoinHandle<()>>,
    killed: bool,
}

impl Node {
    fn failed(&self) -> bool {
        self.status.is_some_and(|s| !s.success())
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
            if let Some(status) = node.child.try_wait()? {
                if !status.success() {
                    eprintln!("[launch] {} exited with {status}", node.name);
                }
                node.status = Some(status);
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
        for node in self.nodes.iter().filter(|n| n.status.is_none()) {
            let _ = Command::new("kill")
                .args(["-TERM", &node.child.id().to_string()])
                .status();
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
fn pump(
    name: String,
    stream: impl Read + Send + 'static,
    file: Arc<std::sync::Mutex<std::fs::File>>,
    echo: bool,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        use std::io::Write;
        let prefix = format!("[{name}]");
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            let line = if line.starts_with(&prefix) {
                line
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

fn free_port() -> Result<u16> {
    // Bound and released: the recorder binds it again at once. Another process taking it
    // in between makes the recorder fail to listen, which the launch reports.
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
    #[arg(long, value_delimiter = ',', default_value = "2,4,8,16")]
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
        })?;
        let run_s = started.elapsed().as_secs_f64();
        let read = |dir: &Path| std::fs::read(dir.join("scans.csv")).ok();
        let identical = read(&launched).is_some() && read(&launched) == read(&ran);
        fleets.push(FleetTiming {
            auvs,
            scans,
            launch_s: outcome.wall_s,
            run_s,
            ratio: outcome.wall_s / run_s,
            launch_per_scan_ms: 1e3 * outcome.wall_s / scans as f64,
            run_per_scan_ms: 1e3 * run_s / scans as f64,
            identical,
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
