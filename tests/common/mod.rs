//! What the multi-process tests share: the nodes started by hand on loopback (the recorder
//! listening on a free port, the others connecting to it, multicast scouting off), waiting
//! for them within a hard timeout, their logs, and a Zenoh session of the test's own that
//! joins the run to watch it or to send it messages; and for the tests of the `auvnet`
//! binary (`launch.rs`, `modem.rs`, `foxglove.rs`), the binary itself, small runs of it
//! (`run` and `launch` with the same settings) and a wait on it within the timeout.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use auvnet_science::planner::Strategy;

pub const HARD_TIMEOUT: Duration = Duration::from_secs(180);

pub const SETS: [(&str, &str); 2] = [("scans", "5"), ("filter.particles", "1000")];

pub fn scenario_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/scenarios/collab13.toml")
}

/// The `auvnet` binary.
pub fn auvnet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_auvnet"))
}

/// Waits for `child` within the hard timeout, killing it (and failing) past it. Its pipes
/// are read after the exit.
pub fn wait_with_timeout(mut child: Child, what: &str) -> Output {
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > HARD_TIMEOUT {
            let _ = child.kill();
            panic!("{what}: still running after {HARD_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

/// Settings of the small runs of `auvnet run` and `launch`: 1000 particles, and a snapshot
/// scan inside the run.
pub const SMALL_SETS: [&str; 4] = [
    "filter.particles=1000",
    "filter.births=200",
    "planner.planning_particles=200",
    "report.snapshot_scans=[4]",
];

/// `cmd` on the 3-AUV scenario with [`SMALL_SETS`] and `scans` scans.
pub fn with_sets(cmd: &mut Command, scans: u64) -> &mut Command {
    cmd.arg(scenario_path());
    for set in SMALL_SETS {
        cmd.args(["--set", set]);
    }
    cmd.args(["--set", &format!("scans={scans}")])
}

/// `auvnet launch` of a small run into `out` (its own timeout inside the hard one), its
/// pipes captured.
pub fn spawn_launch(out: &Path, scans: u64, extra: &[&str]) -> Child {
    let mut cmd = auvnet();
    cmd.arg("launch");
    with_sets(&mut cmd, scans)
        .arg("--out")
        .arg(out)
        .args(["--timeout-s", "170"])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// [`spawn_launch`], waited for; fails the test naming its stderr unless it succeeded.
pub fn launch(out: &Path, scans: u64, extra: &[&str]) {
    let output = wait_with_timeout(spawn_launch(out, scans, extra), "auvnet launch");
    assert!(
        output.status.success(),
        "auvnet launch failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// `auvnet run` of the same small run into `out`; fails the test naming its stderr unless
/// it succeeded.
pub fn run_in_process(out: &Path, scans: u64, extra: &[&str]) {
    let mut cmd = auvnet();
    cmd.arg("run");
    let child = with_sets(&mut cmd, scans)
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let output = wait_with_timeout(child, "auvnet run");
    assert!(
        output.status.success(),
        "auvnet run {extra:?} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// A file of a run's folder, as text, naming it if it cannot be read.
pub fn read_text(dir: &Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file))
        .unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Kills every child still running when dropped, so a failing test leaves no process.
pub struct Fleet(pub Vec<(String, Child)>);

impl Fleet {
    /// The process id of node `name`.
    pub fn pid(&self, name: &str) -> u32 {
        let (_, child) = self
            .0
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no {name} in the fleet"));
        child.id()
    }

    /// Node `name`'s process, no longer in the fleet (so no longer killed on drop).
    pub fn take(&mut self, name: &str) -> Child {
        let at = self
            .0
            .iter()
            .position(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no {name} in the fleet"));
        self.0.remove(at).1
    }

    /// SIGKILLs the node `name` and reaps it; it is no longer in the fleet.
    pub fn sigkill(&mut self, name: &str) {
        let at = self
            .0
            .iter()
            .position(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no {name} in the fleet"));
        let (_, mut victim) = self.0.remove(at);
        victim.kill().unwrap(); // SIGKILL: its token goes with its session
        victim.wait().unwrap();
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            if child.try_wait().ok().flatten().is_none() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}

pub fn spawn(
    name: &str,
    bin: &str,
    extra: &[String],
    zenoh: &[String],
    strategy: Strategy,
    run: &str,
    logs: &Path,
) -> (String, Child) {
    let mut cmd = Command::new(bin);
    cmd.args(zenoh)
        .arg("--no-multicast-scouting")
        .args(["-m", "peer"])
        .arg("--scenario")
        .arg(scenario_path())
        .args(["--run", run, "--seed", "3", "--strategy"])
        .arg(strategy.to_string());
    if !extra.iter().any(|a| a == "--scan-deadline-ms") {
        cmd.args(["--scan-deadline-ms", "30000"]);
    }
    for (k, v) in SETS {
        cmd.arg("--set").arg(format!("{k}={v}"));
    }
    cmd.args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(logs.join(format!("{name}.log"))).unwrap());
    (name.to_owned(), cmd.spawn().unwrap())
}

/// The recorder (listening), source, world and channel, and the AUVs `auvs`; returns the
/// fleet, the output folder and the arguments to start more AUVs with. `sets` are more
/// scenario overrides, after (so over) the common ones.
pub fn start(
    strategy: Strategy,
    dir: &Path,
    auvs: &[u32],
    sets: &[String],
) -> (Fleet, PathBuf, Vec<String>) {
    let port = free_port();
    let seed_endpoint = format!("tcp/127.0.0.1:{port}");
    let listen_seed = vec!["-l".to_owned(), seed_endpoint.clone()];
    let connect = vec![
        "-l".to_owned(),
        "tcp/127.0.0.1:0".to_owned(),
        "-e".to_owned(),
        seed_endpoint,
    ];
    let run = format!("test-{strategy}");
    let out = dir.join("out");
    let mut out_arg = vec!["--out".to_owned(), out.display().to_string()];
    out_arg.extend_from_slice(sets);
    let mut fleet = Fleet(Vec::new());
    fleet.0.push(spawn(
        "recorder",
        env!("CARGO_BIN_EXE_auvnet-recorder"),
        &out_arg,
        &listen_seed,
        strategy,
        &run,
        dir,
    ));
    for (name, bin) in [
        ("source", env!("CARGO_BIN_EXE_auvnet-source")),
        ("world", env!("CARGO_BIN_EXE_auvnet-world")),
        ("channel", env!("CARGO_BIN_EXE_auvnet-channel")),
    ] {
        fleet
            .0
            .push(spawn(name, bin, sets, &connect, strategy, &run, dir));
    }
    for &auv in auvs {
        let mut extra = vec!["--auv".to_owned(), auv.to_string()];
        extra.extend_from_slice(sets);
        fleet.0.push(spawn(
            &format!("auv-{auv}"),
            env!("CARGO_BIN_EXE_auvnet-auv"),
            &extra,
            &connect,
            strategy,
            &run,
            dir,
        ));
    }
    (fleet, out, connect)
}

pub fn spawn_auv(fleet: &mut Fleet, auv: u32, connect: &[String], strategy: Strategy, dir: &Path) {
    spawn_auv_with(fleet, auv, connect, strategy, dir, &[]);
}

/// [`spawn_auv`] with more arguments (`--set`s as [`start`] took them).
pub fn spawn_auv_with(
    fleet: &mut Fleet,
    auv: u32,
    connect: &[String],
    strategy: Strategy,
    dir: &Path,
    extra: &[String],
) {
    let mut args = vec!["--auv".to_owned(), auv.to_string()];
    args.extend_from_slice(extra);
    fleet.0.push(spawn(
        &format!("auv-{auv}"),
        env!("CARGO_BIN_EXE_auvnet-auv"),
        &args,
        connect,
        strategy,
        &format!("test-{strategy}"),
        dir,
    ));
}

/// Waits for every node to exit successfully, within the hard timeout.
pub fn wait(mut fleet: Fleet, strategy: Strategy, dir: &Path) {
    let started = Instant::now();
    let mut pending: Vec<usize> = (0..fleet.0.len()).collect();
    while !pending.is_empty() {
        assert!(
            started.elapsed() < HARD_TIMEOUT,
            "{strategy}: nodes still running after {HARD_TIMEOUT:?}; logs in {}",
            dir.display()
        );
        pending.retain(|&i| {
            let (name, child) = &mut fleet.0[i];
            match child.try_wait().unwrap() {
                Some(status) => {
                    assert!(
                        status.success(),
                        "{strategy}: {name} exited with {status}; logs in {}",
                        dir.display()
                    );
                    false
                }
                None => true,
            }
        });
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn log_of(dir: &Path, node: &str) -> String {
    std::fs::read_to_string(dir.join(format!("{node}.log"))).unwrap_or_default()
}

pub fn wait_for_log(dir: &Path, node: &str, needle: &str, timeout: Duration) {
    let started = Instant::now();
    while !log_of(dir, node).contains(needle) {
        assert!(
            started.elapsed() < timeout,
            "{node} never logged {needle:?}:\n{}",
            log_of(dir, node)
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A peer session of the test's own, connected to the fleet's seed endpoint (`connect`
/// as [`start`] returns it).
pub async fn test_session(connect: &[String]) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[\"{}\"]", connect[3]))
        .unwrap();
    config
        .insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]")
        .unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    zenoh::open(config).await.unwrap()
}

/// Waits until the liveliness tokens of `nodes` of run `run` are all up.
pub async fn wait_for_members(session: &zenoh::Session, run: &str, nodes: &[&str]) {
    let alive = session
        .liveliness()
        .declare_subscriber(format!("auvnet/{run}/alive/**"))
        .history(true)
        .await
        .unwrap();
    let mut seen = std::collections::BTreeSet::new();
    while !nodes.iter().all(|n| seen.contains(*n)) {
        let sample = tokio::time::timeout(Duration::from_secs(60), alive.recv_async())
            .await
            .expect("the nodes came up")
            .unwrap();
        let key = sample.key_expr().as_str().to_owned();
        seen.insert(key.rsplit('/').next().unwrap().to_owned());
    }
}

/// Signals sent to nodes the moment the test's session hears a message of a given scan:
/// see [`on_scan`].
pub struct Trigger {
    /// The scan from which it fires; `u64::MAX`: disarmed.
    at: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// The scan of the message it fired on; 0 until then.
    fired: std::sync::Arc<std::sync::atomic::AtomicU64>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Trigger {
    /// Fires (once more) on the first message heard of scan `at` or later.
    pub fn arm(&self, at: u64) {
        use std::sync::atomic::Ordering::SeqCst;
        self.at.store(u64::MAX, SeqCst);
        self.fired.store(0, SeqCst);
        self.at.store(at, SeqCst);
    }

    /// Waits (within the hard timeout) until it fires; returns the scan of the message it
    /// fired on.
    pub async fn fired(&self) -> u64 {
        let started = Instant::now();
        loop {
            let scan = self.fired.load(std::sync::atomic::Ordering::SeqCst);
            if scan > 0 {
                return scan;
            }
            assert!(
                started.elapsed() < HARD_TIMEOUT,
                "nothing to fire on within {HARD_TIMEOUT:?}"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

/// Sends `signals` (each to its process, in order) once, on the test session's receive
/// thread, as soon as it hears a `T` on `key` of scan `at` or later (`u64::MAX`: not
/// before [`Trigger::arm`]). In lockstep the fleet runs a scan in milliseconds: a poll, a
/// wait for a log line or a sleep before a signal lets it run ahead, on a loaded machine to
/// the end of the run, before the signal lands (and a node's "every node is up" says it
/// saw the others, not that they saw it).
pub async fn on_scan<T: auvnet_msgs::Message>(
    session: &zenoh::Session,
    key: String,
    at: u64,
    signals: Vec<(u32, nix::sys::signal::Signal)>,
) -> Trigger {
    use std::sync::atomic::Ordering::SeqCst;
    let at = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(at));
    let fired = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (from, sink) = (at.clone(), fired.clone());
    let subscriber = session
        .declare_subscriber(key)
        .callback(move |sample| {
            let Ok(m) = auvnet_msgs::decode::<T>(&sample.payload().to_bytes()) else {
                return;
            };
            let scan = m.header.scan;
            if scan >= from.load(SeqCst) && sink.compare_exchange(0, scan, SeqCst, SeqCst).is_ok() {
                for &(pid, signal) in &signals {
                    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), signal).unwrap();
                }
            }
        })
        .await
        .unwrap();
    Trigger {
        at,
        fired,
        _subscriber: subscriber,
    }
}

/// [`on_scan`] of AUV `auv`'s summaries in run `run` (its summary of scan `at` says the
/// run is under way with it in it), one signal to process `pid`: with the test's session
/// in the mesh before the AUV starts, it hears the AUV's first summaries (one it misses
/// fires it a scan later).
pub async fn signal_at_scan(
    session: &zenoh::Session,
    run: &str,
    auv: u32,
    at: u64,
    pid: u32,
    signal: nix::sys::signal::Signal,
) -> Trigger {
    on_scan::<auvnet_msgs::FilterSummary>(
        session,
        format!("auvnet/{run}/auv/{auv}/summary"),
        at,
        vec![(pid, signal)],
    )
    .await
}

/// The resident memory of process `pid`, kB (Linux).
pub fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse().ok())
}

/// A node's final report (its "stopped" line), from its log.
pub fn final_report(dir: &Path, node: &str) -> String {
    let log = log_of(dir, node);
    log.lines()
        .find(|l| l.contains("stopped"))
        .unwrap_or_else(|| panic!("{node} has no final report:\n{log}"))
        .to_owned()
}

/// The count of `reason` (a `Reason` variant's name, e.g. `WrongSender`) in a node's final
/// report, 0 if absent.
pub fn rejected(report: &str, reason: &str) -> u64 {
    let Some(at) = report.find(&format!("{reason}: ")) else {
        return 0;
    };
    report[at + reason.len() + 2..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect::<String>()
        .parse()
        .unwrap()
}

/// A scratch folder for one test, emptied.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("auvnet-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// SIGTERM to every node still running, and waits for all of them to exit.
pub fn stop_all(fleet: &mut Fleet) {
    for (_, child) in &fleet.0 {
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
    }
    let started = Instant::now();
    for (name, child) in &mut fleet.0 {
        while child.try_wait().unwrap().is_none() {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "{name} ignored SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// The undecodable messages a node's final report counts (every `DecodeStats` field but
/// `decoded`).
pub fn decode_failures(report: &str) -> u64 {
    let Some(start) = report.find("DecodeStats {") else {
        return 0;
    };
    let stats = &report[start..];
    let stats = &stats[..stats.find('}').unwrap_or(stats.len())];
    stats
        .trim_start_matches("DecodeStats {")
        .split(',')
        .filter_map(|field| field.split_once(':'))
        .filter(|(name, _)| name.trim() != "decoded")
        .filter_map(|(_, n)| n.trim().parse::<u64>().ok())
        .sum()
}

/// Every process's pid and command line, from /proc (processes that end meanwhile are
/// skipped).
pub fn processes() -> Vec<(u32, Vec<String>)> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|entry| {
            let pid = entry.file_name().to_string_lossy().parse::<u32>().ok()?;
            let cmdline = std::fs::read(entry.path().join("cmdline")).ok()?;
            let args = cmdline
                .split(|&b| b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            Some((pid, args))
        })
        .collect()
}
