//! Multi-process tests of the source, the world and the channel SIGKILLed mid-run and
//! started again with `--rejoin --checkpoint DIR`: in a perfect network the run completes
//! and its records (scans.csv, contacts.csv, summary.json) equal the in-process run's, as
//! an uninterrupted fleet's do (`fleet.rs`). And of the recorder killed and started again
//! with `--rejoin`: the run completes, every scan has its record, the rows it has equal
//! the in-process run's, and the rows of the scans it was down are the only ones missing.
//! And of `auvnet launch --restart` bringing back each of the four, SIGKILLed one after
//! the other in one run.

mod common;

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use auvnet_msgs::{decode, FilterSummary};
use auvnet_science::agent::Mission;
use auvnet_science::engine;
use auvnet_science::planner::Strategy;
use auvnet_science::records::{contacts_csv, scans_csv};
use auvnet_science::scenario::Scenario;
use common::*;

const SCANS: u64 = 16;
const KILL_AT: u64 = 5;

fn bin(node: &str) -> &'static str {
    match node {
        "recorder" => env!("CARGO_BIN_EXE_auvnet-recorder"),
        "source" => env!("CARGO_BIN_EXE_auvnet-source"),
        "world" => env!("CARGO_BIN_EXE_auvnet-world"),
        "channel" => env!("CARGO_BIN_EXE_auvnet-channel"),
        other => panic!("{other}"),
    }
}

/// Runs a 2-AUV fleet whose source, world and channel checkpoint, SIGKILLs `victim` once
/// AUV 0 has fused scan `KILL_AT`, starts it again with `--rejoin`, and returns the
/// scratch folder and the output folder once every node has exited cleanly. With
/// `world_away`, the world is stopped (SIGSTOP) from the kill until the restarted victim
/// has written its checkpoint of the next ping: the restarted node meets no world.
async fn kill_and_restart(victim: &str, world_away: bool) -> (PathBuf, PathBuf) {
    let strategy = Strategy::Cnet;
    let run = format!("test-{strategy}");
    let name = if world_away {
        format!("restart-{victim}-world-away")
    } else {
        format!("restart-{victim}")
    };
    let dir = scratch(&name);
    let checkpoints = dir.join("checkpoints");
    let sets = vec!["--set".to_owned(), format!("scans={SCANS}")];
    let mut core = sets.clone();
    core.extend(["--checkpoint".to_owned(), checkpoints.display().to_string()]);
    let port = free_port();
    let seed = format!("tcp/127.0.0.1:{port}");
    let connect = vec![
        "-l".to_owned(),
        "tcp/127.0.0.1:0".to_owned(),
        "-e".to_owned(),
        seed.clone(),
    ];
    let out = dir.join("out");
    let mut recorder = vec!["--out".to_owned(), out.display().to_string()];
    recorder.extend(sets.clone());
    // The seed every node connects to is not the victim's: it listens again elsewhere.
    let hub = if victim == "recorder" {
        "source"
    } else {
        "recorder"
    };
    let args = |node: &str| -> Vec<String> {
        if node == "recorder" {
            recorder.clone()
        } else {
            core.clone()
        }
    };
    let zenoh = |node: &str| -> Vec<String> {
        if node == hub {
            vec!["-l".to_owned(), seed.clone()]
        } else {
            connect.clone()
        }
    };
    let mut fleet = Fleet(Vec::new());
    for node in ["recorder", "source", "world", "channel"] {
        fleet.0.push(spawn(
            node,
            bin(node),
            &args(node),
            &zenoh(node),
            strategy,
            &run,
            &dir,
        ));
    }
    let session = test_session(&connect).await;
    // The last scan each AUV fused, as the test heard it.
    let fused_by: Arc<[AtomicU64; 2]> = Arc::default();
    let sink = fused_by.clone();
    let _sub = session
        .declare_subscriber(format!("auvnet/{run}/auv/*/summary"))
        .callback(move |sample| {
            if let Ok(m) = decode::<FilterSummary>(&sample.payload().to_bytes()) {
                if let Some(at) = sink.get(m.body.auv as usize) {
                    at.fetch_max(m.header.scan, Ordering::SeqCst);
                }
            }
        })
        .await
        .unwrap();
    // The last ping the test heard: the dead source may have checkpointed a ping it never
    // put (it writes first, then puts).
    let heard_ping = Arc::new(AtomicU64::new(0));
    let ping_sink = heard_ping.clone();
    let _pings = session
        .declare_subscriber(format!("auvnet/{run}/ping"))
        .callback(move |sample| {
            if let Ok(m) = decode::<auvnet_msgs::Ping>(&sample.payload().to_bytes()) {
                ping_sink.fetch_max(m.header.scan, Ordering::SeqCst);
            }
        })
        .await
        .unwrap();
    let fused = &fused_by[0];
    let both = || {
        fused_by
            .iter()
            .map(|a| a.load(Ordering::SeqCst))
            .min()
            .unwrap()
    };
    wait_for_members(&session, &run, &["source", "world", "channel", "recorder"]).await;
    for auv in [0, 1] {
        spawn_auv_with(&mut fleet, auv, &connect, strategy, &dir, &sets);
    }
    let started = Instant::now();
    while fused.load(Ordering::SeqCst) < KILL_AT {
        assert!(
            started.elapsed() < HARD_TIMEOUT,
            "AUV 0 never fused scan {KILL_AT}; logs in {}",
            dir.display()
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    fleet.sigkill(victim);
    let down_at = fused.load(Ordering::SeqCst);
    let pinged = || -> u64 {
        std::fs::read(checkpoints.join(format!("{victim}.json")))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v["state"]["pinged"].as_u64())
            .unwrap_or(0)
    };
    let pinged_before = pinged();
    let mut world = world_away.then(|| fleet.pid("world"));
    if world.is_some() {
        // A ping put just before the kill may still be on its way to the test.
        let started = Instant::now();
        while heard_ping.load(Ordering::SeqCst) < pinged_before
            && started.elapsed() < Duration::from_millis(500)
        {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        if heard_ping.load(Ordering::SeqCst) < pinged_before {
            // Killed between its checkpoint and its put: the restarted source pings that
            // scan again itself, and the world cannot be stopped before a ping it never
            // had (the AUVs would wait for its contacts). The restart is tested as the
            // plain one is.
            eprintln!(
                "the dead source never put its ping {pinged_before}: the world is not stopped"
            );
            world = None;
        }
    }
    if let Some(world) = world {
        // Once both AUVs fused the dead source's last ping (the world has done its part
        // of it), so that the restarted source's next ping is the first the world misses.
        let started = Instant::now();
        while both() < pinged_before {
            assert!(
                started.elapsed() < HARD_TIMEOUT,
                "the AUVs never fused scan {pinged_before}; logs in {}",
                dir.display()
            );
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        signal(world, nix::sys::signal::Signal::SIGSTOP);
    }
    eprintln!("{victim} SIGKILLed with AUV 0 at scan {down_at} of {SCANS}");
    std::fs::rename(
        dir.join(format!("{victim}.log")),
        dir.join(format!("{victim}-first.log")),
    )
    .unwrap();
    let mut again = args(victim);
    again.push("--rejoin".to_owned());
    fleet.0.push(spawn(
        victim,
        bin(victim),
        &again,
        &connect,
        strategy,
        &run,
        &dir,
    ));
    if let Some(world) = world {
        // The source writes its checkpoint before it puts the ping: the ping is put with
        // the world still stopped (the 200 ms are for the put to be out, not for a pass).
        let started = Instant::now();
        while pinged() <= pinged_before {
            assert!(
                started.elapsed() < HARD_TIMEOUT,
                "the restarted {victim} never pinged; logs in {}",
                dir.display()
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        signal(world, nix::sys::signal::Signal::SIGCONT);
    }
    wait(fleet, strategy, &dir);
    assert!(
        down_at < SCANS,
        "{victim} was killed after the last scan: the test would not tell"
    );
    let resumed = if victim == "recorder" {
        "resumed from the journal"
    } else {
        "resumed from the checkpoint"
    };
    assert!(
        log_of(&dir, victim).contains(resumed),
        "{victim} did not resume:\n{}",
        log_of(&dir, victim)
    );
    (dir, out)
}

/// The in-process run of the tests' scenario.
fn in_process() -> engine::RunOutcome {
    in_process_of(SCANS)
}

/// The in-process run of the tests' scenario with `scans` scans.
fn in_process_of(scans: u64) -> engine::RunOutcome {
    let mut sets: Vec<(String, String)> = SETS
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    sets.push(("scans".to_owned(), scans.to_string()));
    let text = std::fs::read_to_string(scenario_path()).unwrap();
    let scenario = Scenario::from_toml(&text, &sets).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    engine::run(&scenario, mission, Strategy::Cnet, 3, |_| {}).unwrap()
}

/// The files of the run equal the in-process run's.
fn assert_same_as_in_process(dir: &std::path::Path, out: &std::path::Path) {
    assert_same_as(&in_process(), dir, out);
}

/// The files of the run in `out` equal those of `expected`.
fn assert_same_as(expected: &engine::RunOutcome, dir: &std::path::Path, out: &std::path::Path) {
    let read = |f: &str| read_text(out, f);
    let logs = dir.display();
    assert_eq!(
        read("scans.csv"),
        scans_csv(&expected.records),
        "logs in {logs}"
    );
    assert_eq!(
        read("contacts.csv"),
        contacts_csv(&expected.records),
        "logs in {logs}"
    );
    let summary = serde_json::to_string_pretty(&expected.summary).unwrap() + "\n";
    assert_eq!(read("summary.json"), summary, "logs in {logs}");
}

async fn restart_test(victim: &str) {
    let (dir, out) = kill_and_restart(victim, false).await;
    assert_same_as_in_process(&dir, &out);
    // Kept for a look on failure (the asserts above panic first); gone on success.
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_killed_mid_run_takes_up_its_checkpoint_and_the_records_are_unchanged() {
    restart_test("source").await;
}

/// A source restarted while the world is away (stopped, its token still up: the new
/// source is linked to it only once it runs again) pings the next scan before it sees the
/// world's token, and again once it sees it: the world takes the ping and the run goes on,
/// records unchanged. (Its membership is complete on the recorder's token alone; with the
/// ping put once, to no world, the run stalled for good: under CI-like load the restart
/// test met it by chance, 1 run in 8.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_restarted_while_the_world_is_away_pings_it_again_once_it_is_back() {
    let (dir, out) = kill_and_restart("source", true).await;
    assert_same_as_in_process(&dir, &out);
    let _ = std::fs::remove_dir_all(&dir);
}

fn signal(pid: u32, signal: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), signal).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_world_killed_mid_run_takes_up_its_checkpoint_and_the_records_are_unchanged() {
    restart_test("world").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_channel_killed_mid_run_takes_up_its_checkpoint_and_the_records_are_unchanged() {
    restart_test("channel").await;
}

/// The recorder SIGKILLed mid-run and started again with `--rejoin`: it takes up its
/// journal, gets the truths it missed from the world, and writes the run at the end. The
/// rows of the scans it was down (the AUVs' summaries and contacts nobody keeps) are
/// missing, and only those: every row it wrote is the in-process run's (with a row of the
/// scan missing, the replica-divergence columns of the others differ, as they must).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_killed_mid_run_goes_on_from_its_journal_with_the_gap_noted() {
    let (dir, out) = kill_and_restart("recorder", false).await;
    let lacking = assert_same_but_the_recorders_gap(&in_process(), SCANS, KILL_AT, &dir, &out);
    eprintln!("the recorder's gap: scans {lacking:?}");
    assert!(
        !out.join("recorder.journal").exists(),
        "the journal is removed once the run is written"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The run in `out` (of a 2-AUV fleet, `scans` scans) equals `expected` but for the rows
/// of the scans a recorder killed at scan `kill_at` was down: `summary.json` counts them in
/// `missing_rows`, they are one stretch from the kill on, and every row written is
/// `expected`'s (with a row of the scan missing, the replica-divergence columns of the
/// others differ, as they must). Returns the scans lacking rows.
fn assert_same_but_the_recorders_gap(
    expected: &engine::RunOutcome,
    scans: u64,
    kill_at: u64,
    dir: &std::path::Path,
    out: &std::path::Path,
) -> Vec<u64> {
    let logs = dir.display();
    let rows = |csv: &str| -> std::collections::BTreeMap<(u64, u32), Vec<String>> {
        csv.lines()
            .skip(1)
            .map(|l| {
                let fields: Vec<String> = l.split(',').map(str::to_owned).collect();
                (
                    (fields[0].parse().unwrap(), fields[1].parse().unwrap()),
                    fields,
                )
            })
            .collect()
    };
    let want = rows(&scans_csv(&expected.records));
    let got = rows(&read_text(out, "scans.csv"));
    let summary: serde_json::Value = serde_json::from_str(&read_text(out, "summary.json")).unwrap();
    assert_eq!(summary["scans"], scans, "logs in {logs}");
    let missing: u64 = summary["missing_rows"]
        .as_object()
        .map_or(0, |m| m.values().map(|v| v.as_u64().unwrap()).sum());
    assert_eq!(
        got.len() as u64 + missing,
        want.len() as u64,
        "logs in {logs}"
    );
    for (key, fields) in &got {
        let whole = (0..2).all(|a| got.contains_key(&(key.0, a)));
        let cut = if whole { fields.len() } else { 20 };
        assert_eq!(
            fields[..cut],
            want[key][..cut],
            "row {key:?}; logs in {logs}"
        );
    }
    // The scans lacking rows are one stretch (the scans it was down), after the kill.
    let lacking: Vec<u64> = (1..=scans)
        .filter(|&s| (0..2).any(|a| !got.contains_key(&(s, a))))
        .collect();
    if let (Some(first), Some(last)) = (lacking.first(), lacking.last()) {
        assert_eq!(
            (last - first + 1) as usize,
            lacking.len(),
            "{lacking:?}; logs in {logs}"
        );
        assert!(*first >= kill_at, "{lacking:?}; logs in {logs}");
    }
    lacking
}

/// The scans in a `launch --restart` run: room for four kills, each a scan or two after
/// the last node killed was back.
const LAUNCH_SCANS: u64 = 14;
/// Its pace: 60 s scans at warp 20, a ping every 3 s, so that a node killed just after
/// both AUVs fused a scan is back (its mission built, its session open) before the next
/// ping, and the fleet keeps up, computing what lockstep computes.
const LAUNCH_WARP: &str = "20";

/// The pid and command line of the running process of run `run` whose program is
/// `auvnet-<node>`, from /proc (a zombie, killed but not reaped yet, is not running).
fn process_of(run: &str, node: &str) -> Option<(u32, Vec<String>)> {
    let program = format!("auvnet-{node}");
    processes().into_iter().find(|(pid, args)| {
        let ours = args
            .first()
            .is_some_and(|a| a.rsplit('/').next() == Some(program.as_str()));
        let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
            s.rsplit(')')
                .next()
                .is_some_and(|r| r.trim_start().starts_with('Z'))
        });
        ours && !zombie && args.windows(2).any(|w| w[0] == "--run" && w[1] == run)
    })
}

/// `auvnet launch --restart` of a 2-AUV run paced by the clock: the source, the world,
/// the channel and the recorder are SIGKILLed one after the other mid-run (each once the
/// one before is back and the fleet has fused a scan with it). The launcher starts each
/// again with `--rejoin`, says so on stderr and in `launch.json`, the run completes with
/// exit 0, and its records equal the uninterrupted (in-process) run's but for the rows
/// of the scans the recorder was down.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn launch_restart_brings_back_each_core_node_killed_mid_run() {
    let dir = scratch("launch-restart");
    let out = dir.join("out");
    let run = format!("launch-restart-{}", std::process::id());
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_auvnet"));
    cmd.arg("launch").arg(scenario_path());
    for (k, v) in SETS {
        cmd.args(["--set", &format!("{k}={v}")]);
    }
    let launcher = cmd
        .args(["--set", &format!("scans={LAUNCH_SCANS}")])
        .args(["--seed", "3", "--strategy", "cnet", "--run", &run])
        .args(["--restart", "--realtime", "--warp", LAUNCH_WARP])
        .args(["--timeout-s", "170", "--out"])
        .arg(&out)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(dir.join("launch.stderr")).unwrap())
        .spawn()
        .unwrap();
    // Killed if the test fails; its nodes then die with it (their parent-death signal).
    let mut fleet = Fleet(vec![("launch".to_owned(), launcher)]);
    let started = Instant::now();
    let logs = out.join("logs");
    let within = |what: &str| {
        assert!(
            started.elapsed() < HARD_TIMEOUT,
            "{what}: not within {HARD_TIMEOUT:?}; logs in {}",
            logs.display()
        );
    };
    // The endpoint every node connects to, from an AUV's command line.
    let endpoint = loop {
        if let Some((_, args)) = process_of(&run, "auv") {
            let at = args.iter().position(|a| a == "-e").unwrap();
            break args[at + 1].clone();
        }
        within("an AUV started");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let session = test_session(&[String::new(), String::new(), String::new(), endpoint]).await;
    let fused: Arc<std::sync::Mutex<[u64; 2]>> = Arc::default();
    let sink = fused.clone();
    let _sub = session
        .declare_subscriber(format!("auvnet/{run}/auv/*/summary"))
        .callback(move |sample| {
            if let Ok(m) = decode::<FilterSummary>(&sample.payload().to_bytes()) {
                if let Some(at) = sink.lock().unwrap().get_mut(m.body.auv as usize) {
                    *at = (*at).max(m.header.scan);
                }
            }
        })
        .await
        .unwrap();
    // The scan both AUVs have fused.
    let both = || *fused.lock().unwrap().iter().min().unwrap();
    let mut kills: Vec<(&str, u32, u64)> = Vec::new();
    let mut next = 2;
    for victim in ["source", "world", "channel", "recorder"] {
        while both() < next {
            within(&format!("both AUVs fused scan {next}"));
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        let (pid, _) = process_of(&run, victim).expect("the victim's process");
        let scan = both();
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid as i32),
            nix::sys::signal::Signal::SIGKILL,
        )
        .unwrap();
        eprintln!("{victim} (pid {pid}) SIGKILLed with both AUVs at scan {scan} of {LAUNCH_SCANS}");
        assert!(
            scan + 2 < LAUNCH_SCANS,
            "{victim} killed at scan {scan}: too late to tell"
        );
        kills.push((victim, pid, scan));
        // Back (another process of it, with --rejoin), and then a scan fused with it.
        let args = loop {
            match process_of(&run, victim) {
                Some((p, args)) if p != pid => break args,
                _ => within(&format!("{victim} restarted")),
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        };
        assert!(args.iter().any(|a| a == "--rejoin"), "{victim}: {args:?}");
        next = scan + 2;
    }
    let (_, launcher) = fleet.0.pop().unwrap();
    let output = wait_with_timeout(launcher, "auvnet launch --restart");
    let stderr = read_text(&dir, "launch.stderr");
    assert!(
        output.status.success(),
        "the launch failed ({}): {stderr}",
        output.status
    );
    let launch: serde_json::Value = serde_json::from_str(&read_text(&out, "launch.json")).unwrap();
    let restarts = launch["restarts"].as_array().unwrap();
    assert_eq!(restarts.len(), kills.len(), "{launch}");
    for ((victim, pid, _), restart) in kills.iter().zip(restarts) {
        assert_eq!(restart["name"], *victim, "{restart}");
        assert_eq!(restart["signal"], 9, "{restart}");
        assert_eq!(restart["pid_before"], *pid, "{restart}");
        let said = format!("[launch] {victim} (pid {pid}) exited with signal: 9");
        assert!(stderr.contains(&said), "{said:?} not in: {stderr}");
        let log = read_text(&logs, &format!("{victim}.log"));
        let resumed = if *victim == "recorder" {
            "resumed from the journal"
        } else {
            "resumed from the checkpoint"
        };
        assert!(log.contains(resumed), "{victim} did not resume: {log}");
    }
    let nodes = launch["nodes"].as_array().unwrap();
    assert!(nodes.iter().all(|n| n["success"] == true), "{launch}");
    let expected = in_process_of(LAUNCH_SCANS);
    let recorder_at = kills.last().unwrap().2;
    let lacking =
        assert_same_but_the_recorders_gap(&expected, LAUNCH_SCANS, recorder_at, &logs, &out);
    eprintln!("the recorder's gap: scans {lacking:?}");
    if lacking.is_empty() {
        assert_same_as(&expected, &logs, &out);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
