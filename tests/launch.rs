//! Multi-process tests of `auvnet launch`, the fleet launcher: the same files as the
//! in-process `auvnet run` (records, summary and figures, for every replica of a 3-AUV
//! fleet), real time, a killed AUV, Ctrl-C, a bad scenario, and a fleet split over two
//! network namespaces joined by a veth pair. Every launch runs on loopback (or the veth)
//! with a hard timeout, so a wedged node fails the test instead of hanging it.

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{
    auvnet, run_in_process, scenario_path, scratch, spawn_launch, wait_with_timeout, with_sets,
};

fn read(dir: &Path, file: &str) -> Vec<u8> {
    std::fs::read(dir.join(file)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

fn assert_same_files(launched: &Path, ran: &Path, what: &str) {
    for file in [
        "scans.csv",
        "contacts.csv",
        "summary.json",
        "scenario.toml",
        "presence.png",
        "trajectories.png",
        "posterior_k004.png",
    ] {
        assert!(
            read(launched, file) == read(ran, file),
            "{what}: {file} differs between launch ({}) and run ({})",
            launched.display(),
            ran.display()
        );
    }
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// A fleet of 3 (one AUV placed by the scenario's ring rule) completes a short run, and
/// every replica's per-scan presence and estimate, the summary and the figures are
/// byte-identical to the in-process run's.
#[test]
fn a_launched_fleet_of_three_writes_the_same_files_as_the_in_process_run() {
    let dir = scratch("equivalence");
    for strategy in ["cnet", "coordinated"] {
        let args = ["--strategy", strategy, "--seed", "3", "--auvs", "3"];
        let launched = dir.join(format!("launch-{strategy}"));
        let output = wait_with_timeout(spawn_launch(&launched, 6, &args), "launch");
        assert!(output.status.success(), "{strategy}: {}", stderr(&output));
        let ran = dir.join(format!("run-{strategy}"));
        run_in_process(&ran, 6, &args);
        assert_same_files(&launched, &ran, strategy);
        let scans = String::from_utf8(read(&launched, "scans.csv")).unwrap();
        assert_eq!(scans.lines().count(), 1 + 6 * 3, "a row per scan and AUV");
        let launch: serde_json::Value =
            serde_json::from_slice(&read(&launched, "launch.json")).unwrap();
        let nodes = launch["nodes"].as_array().unwrap();
        assert_eq!(nodes.len(), 4 + 3);
        assert!(nodes.iter().all(|n| n["success"] == true), "{launch}");
        // Every node's lines reach the launcher's stderr under its name.
        let log = stderr(&output);
        for node in [
            "source", "world", "channel", "recorder", "auv-0", "auv-1", "auv-2",
        ] {
            assert!(log.contains(&format!("[{node}] ")), "no [{node}] lines");
            assert!(launched.join("logs").join(format!("{node}.log")).is_file());
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Lossy and slow links (30% drops, an acoustic channel whose delay puts every report a
/// scan late, folded in out of sequence): the launch and the in-process run still agree,
/// records and link counts alike.
#[test]
fn a_launched_fleet_under_loss_and_delay_writes_the_same_files_as_the_in_process_run() {
    let dir = scratch("lossy");
    let args = [
        "--strategy",
        "coordinated",
        "--auvs",
        "3",
        "--set",
        "link.drop_percentage=30",
        "--set",
        "link.update_deadline_s=0.5",
        "--set",
        "link.acoustic.bit_rate_bps=1000",
    ];
    let launched = dir.join("launch");
    let output = wait_with_timeout(spawn_launch(&launched, 8, &args), "launch");
    assert!(output.status.success(), "{}", stderr(&output));
    let ran = dir.join("run");
    run_in_process(&ran, 8, &args);
    for file in ["scans.csv", "summary.json", "links.csv"] {
        assert!(read(&launched, file) == read(&ran, file), "{file} differs");
    }
    let links = String::from_utf8(read(&ran, "links.csv")).unwrap();
    assert_eq!(links.lines().count(), 1 + 6, "a row per directed link");
    let dropped: u64 = links
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(5).unwrap().parse::<u64>().unwrap())
        .sum();
    assert!(dropped > 0, "{links}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--realtime --warp X` paces the pings by the clock (60 s scans at warp 60: 1 s apart,
/// room enough for a loaded CI machine), and a fleet that keeps up computes exactly what
/// lockstep computes.
#[test]
fn realtime_pings_follow_the_clock_and_give_the_lockstep_result() {
    let dir = scratch("realtime");
    let scans = 6;
    let launched = dir.join("launch");
    let output = wait_with_timeout(
        spawn_launch(&launched, scans, &["--realtime", "--warp", "60"]),
        "launch",
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let launch: serde_json::Value =
        serde_json::from_slice(&read(&launched, "launch.json")).unwrap();
    let wall = launch["wall_s"].as_f64().unwrap();
    let period = 60.0 / 60.0;
    assert!(
        wall >= (scans - 1) as f64 * period,
        "{scans} pings {period} s apart took {wall} s"
    );
    let ran = dir.join("run");
    run_in_process(&ran, scans, &[]);
    let log = stderr(&output);
    let finished = log
        .lines()
        .find(|l| l.contains("schedule finished"))
        .expect("the source's last line");
    assert!(finished.contains("misses={0: 0, 1: 0}"), "{finished}");
    assert_eq!(read(&launched, "scans.csv"), read(&ran, "scans.csv"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The pid of the process whose command line has every one of `needles`, from /proc.
fn find_process(needles: &[&str]) -> Option<u32> {
    common::processes().into_iter().find_map(|(pid, args)| {
        needles
            .iter()
            .all(|n| args.windows(2).any(|w| format!("{} {}", w[0], w[1]) == *n))
            .then_some(pid)
    })
}

fn wait_for(dir: &Path, node: &str, needle: &str) {
    let log = dir.join("logs").join(format!("{node}.log"));
    let started = Instant::now();
    loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if text.contains(needle) {
            return;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "{node} never logged {needle:?}: {text}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// SIGKILL of one AUV mid-run: the others finish every scan with its misses counted, the
/// recorder still writes the run (without the dead AUV's last rows), and the launch exits
/// non-zero naming the dead node.
#[test]
fn a_killed_auv_leaves_the_run_written_without_it_and_the_launch_failing() {
    let dir = scratch("kill");
    let scans = 30;
    let run_id = format!("kill-{}", std::process::id());
    let out = dir.join("out");
    // Paced (60 s scans at warp 600: a scan every 100 ms) so that the kill lands mid-run:
    // unpaced, a fast build can finish all 30 scans before it (the test failed so).
    let child = spawn_launch(
        &out,
        scans,
        &[
            "--run",
            &run_id,
            "--scan-deadline-ms",
            "2000",
            "--realtime",
            "--warp",
            "600",
        ],
    );
    // Killed once the recorder has journaled a scan's record (every AUV fused it): after
    // its own "every node is up" alone, the source might not have its ready word yet,
    // and the run would never start (the fleet tests failed so under load).
    let journal = out.join("recorder.journal");
    let started = Instant::now();
    while !std::fs::read_to_string(&journal)
        .unwrap_or_default()
        .contains("{\"Record\":")
    {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no scan journaled in 60 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let victim = find_process(&[&format!("--run {run_id}"), "--auv 1"]).expect("auv-1's process");
    assert!(Command::new("kill")
        .args(["-KILL", &victim.to_string()])
        .status()
        .unwrap()
        .success());
    let output = wait_with_timeout(child, "launch");
    let log = stderr(&output);
    assert!(!output.status.success(), "a dead node must fail the launch");
    assert!(log.contains("auv-1 (killed)"), "{log}");
    let finished = log
        .lines()
        .find(|l| l.contains("schedule finished"))
        .unwrap();
    assert!(finished.contains(&format!("scans={scans}")), "{finished}");
    assert!(!finished.contains("1: 0}"), "auv 1's misses: {finished}");
    let rows = String::from_utf8(read(&out, "scans.csv")).unwrap();
    let count = |auv: &str| {
        rows.lines()
            .skip(1)
            .filter(|l| l.split(',').nth(1) == Some(auv))
            .count()
    };
    assert_eq!(count("0"), scans as usize, "auv 0 has every scan");
    assert!(count("1") < scans as usize, "auv 1 died: {}", count("1"));
    let summary: serde_json::Value = serde_json::from_slice(&read(&out, "summary.json")).unwrap();
    assert_eq!(summary["scans"], scans);
    for figure in ["presence.png", "trajectories.png", "posterior_k004.png"] {
        assert!(out.join(figure).is_file(), "{figure} not drawn");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGTERM (what Ctrl-C sends the whole group) to the launcher mid-run: every node stops
/// cleanly, nothing is left running, and the launch exits non-zero.
#[test]
fn stopping_the_launcher_stops_every_node() {
    let dir = scratch("stop");
    let run_id = format!("stop-{}", std::process::id());
    let out = dir.join("out");
    let child = spawn_launch(&out, 100, &["--run", &run_id]);
    wait_for(&out, "auv-0", "every node is up");
    assert!(Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success());
    let started = Instant::now();
    let output = wait_with_timeout(child, "launch");
    assert!(started.elapsed() < Duration::from_secs(30));
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("interrupted"),
        "{}",
        stderr(&output)
    );
    assert_eq!(find_process(&[&format!("--run {run_id}")]), None);
    assert!(
        !out.join("summary.json").exists(),
        "an interrupted run writes no summary"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGTERM to the launcher with no `PATH` (no `kill` program to be found): the nodes are
/// stopped with the system call all the same.
#[test]
fn stopping_a_launcher_without_path_stops_every_node() {
    let dir = scratch("stop-nopath");
    let run_id = format!("stop-nopath-{}", std::process::id());
    let out = dir.join("out");
    let mut cmd = auvnet();
    cmd.arg("launch");
    let child = with_sets(&mut cmd, 100)
        .arg("--out")
        .arg(&out)
        .args(["--run", &run_id, "--timeout-s", "170"])
        .env("PATH", "")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&out, "auv-0", "every node is up");
    signal(child.id(), nix::sys::signal::Signal::SIGTERM);
    let started = Instant::now();
    let output = wait_with_timeout(child, "launch");
    // Well inside the launcher's 15 s grace before it kills what did not leave.
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "{:?}",
        started.elapsed()
    );
    assert!(
        stderr(&output).contains("interrupted"),
        "{}",
        stderr(&output)
    );
    assert!(
        !stderr(&output).contains("did not leave"),
        "{}",
        stderr(&output)
    );
    assert_eq!(find_process(&[&format!("--run {run_id}")]), None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGKILL of the launcher itself mid-run: the kernel's parent-death signal stops every
/// node it started, and none is left after 5 s.
#[test]
fn killing_the_launcher_leaves_no_node_behind() {
    let dir = scratch("kill-launcher");
    let run_id = format!("kill-launcher-{}", std::process::id());
    let out = dir.join("out");
    let mut child = spawn_launch(&out, 100, &["--run", &run_id]);
    wait_for(&out, "auv-0", "every node is up");
    assert!(find_process(&[&format!("--run {run_id}")]).is_some());
    child.kill().unwrap();
    child.wait().unwrap();
    let started = Instant::now();
    while find_process(&[&format!("--run {run_id}")]).is_some() {
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "nodes still running 5 s after the launcher was killed"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn signal(pid: u32, signal: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), signal).unwrap();
}

/// Waits for the process of AUV `auv` of run `run_id` to exist.
fn wait_for_process(run_id: &str, auv: u32) -> u32 {
    let started = Instant::now();
    loop {
        if let Some(pid) = find_process(&[&format!("--run {run_id}"), &format!("--auv {auv}")]) {
            return pid;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "auv-{auv} never started"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// An AUV that dies right after it is spawned, before the first ping: the launch stops the
/// fleet at once and fails naming it, instead of every node waiting forever for it.
#[test]
fn an_auv_dying_at_start_fails_the_launch_naming_it() {
    let dir = scratch("dead-at-start");
    let run_id = format!("dead-at-start-{}", std::process::id());
    let out = dir.join("out");
    let child = spawn_launch(&out, 20, &["--run", &run_id]);
    let victim = wait_for_process(&run_id, 1);
    signal(victim, nix::sys::signal::Signal::SIGKILL);
    let started = Instant::now();
    let output = wait_with_timeout(child, "launch");
    let log = stderr(&output);
    assert!(!output.status.success(), "{log}");
    assert!(log.contains("auv-1 exited before the run started"), "{log}");
    assert!(
        started.elapsed() < Duration::from_secs(30),
        "{:?}",
        started.elapsed()
    );
    assert_eq!(find_process(&[&format!("--run {run_id}")]), None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// An AUV stopped (SIGSTOP) right after it is spawned never comes up: past the start
/// timeout the launch stops the fleet and fails naming it.
#[test]
fn a_fleet_that_does_not_start_in_time_fails_naming_the_missing_node() {
    let dir = scratch("slow-start");
    let run_id = format!("slow-start-{}", std::process::id());
    let out = dir.join("out");
    let child = spawn_launch(&out, 20, &["--run", &run_id, "--start-timeout-s", "4"]);
    let victim = wait_for_process(&run_id, 1);
    signal(victim, nix::sys::signal::Signal::SIGSTOP);
    let started = Instant::now();
    // Continued once the launch has given up, so that it takes the launcher's SIGTERM.
    let log_file = out.join("logs").join("auv-0.log");
    while started.elapsed() < Duration::from_secs(4) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    signal(victim, nix::sys::signal::Signal::SIGCONT);
    let output = wait_with_timeout(child, "launch");
    let log = stderr(&output);
    assert!(!output.status.success(), "{log}");
    assert!(
        log.contains("the run had not started after 4 s (--start-timeout-s): auv-1"),
        "{log}"
    );
    assert!(log_file.is_file());
    assert_eq!(find_process(&[&format!("--run {run_id}")]), None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the distributed runtime cannot carry is refused by `run` and by `launch` alike,
/// before anything runs: the fleet beyond the wire's 64 AUVs, and a clutter rate whose
/// contact lists would overflow a message.
#[test]
fn run_and_launch_refuse_the_same_scenarios() {
    let dir = scratch("limits");
    for (extra, field) in [
        (vec!["--auvs", "65"], "fleet.size"),
        (
            vec!["--set", "sensor.clutter.mean_count=3000"],
            "sensor.clutter.mean_count",
        ),
        (
            vec!["--set", "filter.particles=1000000000000"],
            "filter.particles",
        ),
    ] {
        for command in ["run", "launch"] {
            let out = dir.join(command);
            let mut cmd = auvnet();
            cmd.arg(command);
            let output = with_sets(&mut cmd, 5)
                .arg("--out")
                .arg(&out)
                .args(&extra)
                .output()
                .unwrap();
            let log = stderr(&output);
            assert!(!output.status.success(), "{command} {extra:?} was accepted");
            assert!(
                log.contains(field) && log.contains("collab13.toml"),
                "{command} {extra:?}: {log}"
            );
            assert!(!out.join("logs").exists() && !out.join("scans.csv").exists());
        }
    }
    // The clock cannot wait a ping period of 6e301 s.
    let output = auvnet()
        .arg("launch")
        .arg(scenario_path())
        .args(["--out"])
        .arg(dir.join("warp"))
        .args(["--realtime", "--warp", "1e-300"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("--warp 1e-300"),
        "{}",
        stderr(&output)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A bad setting fails at start, naming the file and the field, and starts no node.
#[test]
fn a_bad_scenario_fails_the_launch_before_any_node_starts() {
    let dir = scratch("bad");
    let out = dir.join("out");
    let output = wait_with_timeout(
        spawn_launch(&out, 5, &["--set", "target.survival_probability=2"]),
        "launch",
    );
    assert!(!output.status.success());
    let log = stderr(&output);
    assert!(
        log.contains("collab13.toml") && log.contains("target.survival_probability"),
        "{log}"
    );
    assert!(!out.join("logs").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Deployment beyond one machine: `tests/netns.sh` puts the source, world, channel and
/// recorder in one network namespace and the AUVs in another, joined by a veth pair, with
/// Zenoh over TCP between them; the run must equal the in-process one. Skips (saying so)
/// where unprivileged user and network namespaces cannot be made (the script exits 77).
#[test]
fn a_fleet_split_over_two_network_namespaces_completes_the_run() {
    let dir = scratch("netns");
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_auvnet")).parent().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/netns.sh");
    let out = dir.join("out");
    let mut cmd = Command::new("bash");
    cmd.arg(&script).arg(bin_dir).arg(&out).arg(scenario_path());
    for set in common::SMALL_SETS {
        cmd.args(["--set", set]);
    }
    let child = cmd
        .args(["--set", "scans=5"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let output = wait_with_timeout(child, "netns.sh");
    if output.status.code() == Some(77) {
        // The script's own probe failed; it says why.
        eprintln!(
            "{}the two-namespace deployment was not tested",
            stderr(&output)
        );
        return;
    }
    assert!(output.status.success(), "{}", stderr(&output));
    let ran = dir.join("run");
    run_in_process(&ran, 5, &[]);
    assert_eq!(read(&out, "scans.csv"), read(&ran, "scans.csv"));
    assert_eq!(read(&out, "summary.json"), read(&ran, "summary.json"));
    let _ = std::fs::remove_dir_all(&dir);
}
