//! Multi-process test: the five node kinds as real processes on loopback (the recorder
//! listens on a free port, the others connect to it, multicast scouting off) run a 2-AUV,
//! 5-scan, 1000-particle version of collab13, and the recorder's files must be identical
//! to an in-process `engine::run` of the same scenario and seed.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;

use auvnet_science::agent::Mission;
use auvnet_science::engine;
use auvnet_science::planner::Strategy;
use auvnet_science::records::{contacts_csv, scans_csv};
use auvnet_science::scenario::Scenario;

fn run_fleet(strategy: Strategy, dir: &Path) -> PathBuf {
    let (fleet, out, _) = start(strategy, dir, &[0, 1], &[]);
    wait(fleet, strategy, dir);
    out
}

#[test]
fn a_fleet_of_processes_writes_the_same_files_as_the_in_process_run() {
    let sets: Vec<(String, String)> = SETS
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let text = std::fs::read_to_string(scenario_path()).unwrap();
    let scenario = Scenario::from_toml(&text, &sets).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    for strategy in [Strategy::Cnet, Strategy::Ncnet] {
        let dir = std::env::temp_dir().join(format!(
            "auvnet-nodes-fleet-{}-{strategy}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let out = run_fleet(strategy, &dir);
        let expected = engine::run(&scenario, mission.clone(), strategy, 3, |_| {}).unwrap();
        let read = |f: &str| std::fs::read_to_string(out.join(f)).unwrap();
        assert_eq!(
            read("scans.csv"),
            scans_csv(&expected.records),
            "{strategy}"
        );
        assert_eq!(
            read("contacts.csv"),
            contacts_csv(&expected.records),
            "{strategy}"
        );
        let summary = serde_json::to_string_pretty(&expected.summary).unwrap() + "\n";
        assert_eq!(read("summary.json"), summary, "{strategy}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Garbage on every key a node subscribes to, published while the nodes wait for the last
/// AUV: every node logs and counts it, and the run still comes out identical.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_fed_garbage_keep_running_and_count_it() {
    use auvnet_msgs::{encode, Envelope, Header, NodeName, Ping, Position, RunId, Topic};
    use zenoh::qos::CongestionControl;

    let strategy = Strategy::Cmnet;
    let dir = std::env::temp_dir().join(format!("auvnet-nodes-garbage-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (mut fleet, out, connect) = start(strategy, &dir, &[0], &[]);

    let run = RunId::new(format!("test-{strategy}")).unwrap();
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
    let session = zenoh::open(config).await.unwrap();
    let alive = session
        .liveliness()
        .declare_subscriber(format!("auvnet/{run}/alive/**"))
        .history(true)
        .await
        .unwrap();
    let mut seen = std::collections::BTreeSet::new();
    let waiting = ["source", "world", "channel", "recorder", "auv-0"];
    while !waiting.iter().all(|n| seen.contains(*n)) {
        let sample = tokio::time::timeout(Duration::from_secs(60), alive.recv_async())
            .await
            .expect("the nodes came up")
            .unwrap();
        let key = sample.key_expr().as_str().to_owned();
        seen.insert(key.rsplit('/').next().unwrap().to_owned());
    }

    let header = Header {
        run: run.clone(),
        sender: NodeName::launcher(),
        seq: 0,
        scan: 0,
        sim_time_s: 0.0,
    };
    let ping = encode(&Envelope::new(
        header.clone(),
        Ping {
            source: Position::default(),
        },
    ))
    .unwrap();
    let mut wrong_version = ping.clone();
    wrong_version[0] = 99;
    let nav = encode(&Envelope::new(
        header,
        auvnet_msgs::Nav {
            auv: 0,
            ..Default::default()
        },
    ))
    .unwrap();
    let garbage: Vec<Vec<u8>> = vec![
        vec![0xde, 0xad, 0xbe, 0xef, 0xff, 0xff, 0xff, 0xff, 0xff],
        Vec::new(),
        vec![0; auvnet_msgs::MAX_MESSAGE_BYTES + 1],
        wrong_version,
        ping[..ping.len() - 1].to_vec(),
    ];
    let topics = [
        Topic::Nav { auv: 0 },
        Topic::Ping,
        Topic::Report { auv: 0 },
        Topic::LinkReport { from: 1, to: 0 },
        Topic::Contacts { auv: 0 },
        Topic::Truth,
        Topic::Summary { auv: 0 },
        Topic::End,
        Topic::LinkClosed { to: 0 },
        Topic::LinkStats,
        Topic::Snapshot { auv: 0 },
    ];
    // Every piece is counted by the test, so none may be lost on the way. A put is droppable
    // by default (`CongestionControl::Drop`): it is dropped when the link's queue (two 64 KiB
    // batches) has no room within 1 ms, and every droppable put after it is dropped until
    // the queue drains. The oversized piece takes 9 batches, so on a loaded machine the
    // puts right after it could go nowhere (CI once counted 39 of 42 at the recorder: the
    // 3 after one key's oversized piece). Block waits for room instead.
    for topic in &topics {
        for bytes in &garbage {
            session
                .put(topic.key(&run), bytes.clone())
                .congestion_control(CongestionControl::Block)
                .await
                .unwrap();
        }
        // A well-formed message of the wrong kind for the key.
        let wrong_kind = if *topic == Topic::Ping { &nav } else { &ping };
        session
            .put(topic.key(&run), wrong_kind.clone())
            .congestion_control(CongestionControl::Block)
            .await
            .unwrap();
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    spawn_auv(&mut fleet, 1, &connect, strategy, &dir);
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    session.close().await.unwrap();

    // Topics each node subscribes to among those fed: each got one of every garbage.
    for (node, topics) in [
        ("source", 1),
        ("world", 3),
        ("channel", 1),
        ("recorder", 7),
        ("auv-0", 4),
    ] {
        let log = std::fs::read_to_string(dir.join(format!("{node}.log"))).unwrap();
        assert!(
            log.contains("dropped an undecodable message"),
            "{node} did not log the garbage:\n{log}"
        );
        let stopped = log
            .lines()
            .find(|l| l.contains("stopped"))
            .unwrap_or_else(|| panic!("{node} has no final report:\n{log}"));
        let count = |counter: &str| -> u64 {
            let at = stopped.find(&format!("{counter}: ")).unwrap() + counter.len() + 2;
            let digits: String = stopped[at..]
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            digits.parse().unwrap()
        };
        let failures: u64 = [
            "oversized",
            "truncated",
            "trailing_bytes",
            "wrong_version",
            "wrong_kind",
            "malformed",
        ]
        .into_iter()
        .map(count)
        .sum();
        // Six bad messages per topic, each refused once.
        assert_eq!(failures, 6 * topics, "{node}: {stopped}");
        assert_eq!(count("oversized"), topics, "{node}: {stopped}");
        assert!(count("wrong_kind") >= topics, "{node}: {stopped}");
        assert!(!log.contains("panicked"), "{node}:\n{log}");
    }
    let text = std::fs::read_to_string(scenario_path()).unwrap();
    let sets: Vec<(String, String)> = SETS
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let scenario = Scenario::from_toml(&text, &sets).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    let expected = engine::run(&scenario, mission, strategy, 3, |_| {}).unwrap();
    let scans = std::fs::read_to_string(out.join("scans.csv")).unwrap();
    assert_eq!(scans, scans_csv(&expected.records));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Long enough that the kill lands mid-run.
const KILL_SCANS: u64 = 40;

/// SIGKILL of one AUV mid-run: the source and the other AUV finish every scan without it,
/// each counting its misses; at the end of the schedule the recorder writes the run
/// without the dead AUV's missing rows, saying so, and every live node exits cleanly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_an_auv_mid_run_leaves_the_others_finishing_with_the_misses_counted() {
    let strategy = Strategy::Coordinated;
    let dir = std::env::temp_dir().join(format!("auvnet-nodes-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let sets = ["--set".to_owned(), format!("scans={KILL_SCANS}")];
    // AUV 1 last, once the test's session is in the mesh: it is killed on its summary of
    // scan 2, the moment the session hears it (a sleep after its "every node is up" let the
    // fleet start without it, or run to the end first).
    let (mut fleet, out, connect) = start(strategy, &dir, &[0], &sets);
    let (run, session) = join_auv_1(&mut fleet, strategy, &dir, &connect, &sets).await;
    let kill = signal_at_scan(
        &session,
        &run,
        1,
        2,
        fleet.pid("auv-1"),
        nix::sys::signal::Signal::SIGKILL,
    )
    .await;
    let killed_at = kill.fired().await;
    fleet.take("auv-1").wait().unwrap();
    // The others finish the schedule and leave on their own once the recorder has written.
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    session.close().await.unwrap();
    assert!(killed_at < KILL_SCANS, "killed at scan {killed_at}");
    let source = log_of(&dir, "source");
    let finished = source
        .lines()
        .find(|l| l.contains("schedule finished"))
        .unwrap();
    assert!(
        finished.contains(&format!("scans={KILL_SCANS}")),
        "{finished}"
    );
    assert!(
        !finished.contains("1: 0}"),
        "auv 1's misses not counted: {finished}"
    );
    let auv0 = log_of(&dir, "auv-0");
    let stopped = auv0.lines().find(|l| l.contains("stopped")).unwrap();
    assert!(
        stopped.contains(&format!("scans: {KILL_SCANS},")),
        "{stopped}"
    );
    assert!(!stopped.contains("misses: {1: 0}"), "{stopped}");
    let recorder = log_of(&dir, "recorder");
    assert!(recorder.contains("without the rows"), "{recorder}");
    // The summary says so too: AUV 1's rows are missing from the scans after its death.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    let missing = summary["missing_rows"]["1"].as_u64().unwrap_or(0);
    assert!(missing > 0, "{summary}");
    assert!(summary["missing_rows"].get("0").is_none(), "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGSTOP of one AUV mid-run (its liveliness token stays up for Zenoh's 10 s lease): the
/// wall-clock deadline per scan lets the source and the other AUV go on without it, each
/// counting its misses, and nothing stalls.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_auv_does_not_stall_the_fleet_past_the_scan_deadline() {
    const SCANS: u64 = 8;
    const DEADLINE_MS: u64 = 600;
    let strategy = Strategy::Cmnet;
    let dir = std::env::temp_dir().join(format!("auvnet-nodes-stall-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // Later flags win: a short deadline, and more scans.
    let sets = [
        "--set".to_owned(),
        format!("scans={SCANS}"),
        "--scan-deadline-ms".to_owned(),
        DEADLINE_MS.to_string(),
    ];
    // AUV 1 last, stopped on its summary of scan 1 the moment the test's session hears it:
    // stopped after its own "every node is up", it could be before the source saw its
    // token (the run then never started: CI-like load, 1 of 15), and a sleep lets 8
    // lockstep scans finish first.
    let (mut fleet, _out, connect) = start(strategy, &dir, &[0], &sets);
    let (run, session) = join_auv_1(&mut fleet, strategy, &dir, &connect, &sets).await;
    let victim = fleet.pid("auv-1");
    let stop = signal_at_scan(
        &session,
        &run,
        1,
        1,
        victim,
        nix::sys::signal::Signal::SIGSTOP,
    )
    .await;
    let stopped_at = stop.fired().await;
    let stalled = Instant::now();
    // Its own fleet: killed (stopped or not) if the test fails.
    let stalled_auv = Fleet(vec![("auv-1".to_owned(), fleet.take("auv-1"))]);
    wait_for_log(&dir, "source", "schedule finished", Duration::from_secs(30));
    // At most one deadline per scan, well inside the 10 s lease.
    assert!(stalled.elapsed() < Duration::from_millis(DEADLINE_MS * SCANS + 3000));
    // The others leave on their own once the recorder has written, AUV 1 still stopped.
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    session.close().await.unwrap();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(victim as i32),
        nix::sys::signal::Signal::SIGCONT,
    )
    .unwrap();
    let mut stalled_auv = stalled_auv;
    stop_all(&mut stalled_auv);
    assert!(stopped_at < SCANS, "stopped at scan {stopped_at}");
    let source = log_of(&dir, "source");
    let finished = source
        .lines()
        .find(|l| l.contains("schedule finished"))
        .unwrap();
    assert!(finished.contains(&format!("scans={SCANS}")), "{finished}");
    assert!(finished.contains("0: 0,"), "{finished}");
    assert!(
        !finished.contains("1: 0}"),
        "auv 1's misses not counted: {finished}"
    );
    let auv0 = log_of(&dir, "auv-0");
    let stopped = auv0.lines().find(|l| l.contains("stopped")).unwrap();
    assert!(stopped.contains(&format!("scans: {SCANS},")), "{stopped}");
    assert!(!stopped.contains("misses: {1: 0}"), "{stopped}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The test's session in the mesh with the core nodes and AUV 0, then AUV 1 started
/// (`sets` as for the others): the run's name and the session, which hears AUV 1 from its
/// first scan.
async fn join_auv_1(
    fleet: &mut Fleet,
    strategy: Strategy,
    dir: &std::path::Path,
    connect: &[String],
    sets: &[String],
) -> (String, zenoh::Session) {
    let run = format!("test-{strategy}");
    let session = test_session(connect).await;
    wait_for_members(
        &session,
        &run,
        &["source", "world", "channel", "recorder", "auv-0"],
    )
    .await;
    spawn_auv_with(fleet, 1, connect, strategy, dir, sets);
    (run, session)
}
