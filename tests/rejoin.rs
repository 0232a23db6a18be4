//! Multi-process tests of an AUV killed mid-run and started again with `--rejoin`: from
//! a peer's replica it is bit-identical to its peer again (a perfect network); with no
//! peer answering it resumes from its own checkpoint; either way the run completes and
//! `summary.json` lists the rejoin.

mod common;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use auvnet_msgs::{decode, FilterSummary};
use auvnet_science::planner::Strategy;
use common::*;

const SCANS: u64 = 60;
const KILL_AT: u64 = 6;
/// How many scans the fleet goes on without the killed AUV before it is back.
const GAP: u64 = 3;

type Summaries = Arc<Mutex<BTreeMap<(u32, u64), FilterSummary>>>;

/// Runs a 2-AUV fleet, kills AUV 1 after it fused scan `KILL_AT` and restarts it with
/// `--rejoin`; `peer_args` go to AUV 0. Returns every summary heard (AUV, scan) and
/// `summary.json`.
async fn kill_and_rejoin(
    name: &str,
    peer_args: &[String],
) -> (Summaries, serde_json::Value, std::path::PathBuf) {
    let strategy = Strategy::Ncnet;
    let dir = scratch(name);
    let checkpoints = dir.join("checkpoints");
    let mut sets = vec!["--set".to_owned(), format!("scans={SCANS}")];
    sets.extend(["--scan-deadline-ms".to_owned(), "8000".to_owned()]);
    let (mut fleet, out, connect) = start(strategy, &dir, &[], &sets);
    // The test's subscriber is in the mesh before any AUV starts, so that it hears every
    // summary from the first scan on (the run does not wait for it).
    let session = test_session(&connect).await;
    let heard: Summaries = Arc::default();
    let sink = heard.clone();
    let _sub = session
        .declare_subscriber(format!("auvnet/test-{strategy}/auv/*/summary"))
        .callback(move |sample| {
            if let Ok(m) = decode::<FilterSummary>(&sample.payload().to_bytes()) {
                let mut map = sink.lock().unwrap();
                map.insert((m.body.auv, m.header.scan), m.body);
            }
        })
        .await
        .unwrap();
    wait_for_members(
        &session,
        &format!("test-{strategy}"),
        &["source", "world", "channel", "recorder"],
    )
    .await;
    let alive = session
        .liveliness()
        .declare_subscriber(format!("auvnet/test-{strategy}/alive/auv-1"))
        .await
        .unwrap();
    let mut auv0 = sets.clone();
    auv0.extend_from_slice(peer_args);
    spawn_auv_with(&mut fleet, 0, &connect, strategy, &dir, &auv0);
    let mut auv1 = sets.clone();
    auv1.extend(["--checkpoint".to_owned(), checkpoints.display().to_string()]);
    spawn_auv_with(&mut fleet, 1, &connect, strategy, &dir, &auv1);

    // AUV 1 is SIGKILLed on its summary of KILL_AT, and the source SIGSTOPped with it, the
    // moment the test's session hears it: in lockstep the fleet does not wait for a dead
    // AUV, and AUV 0 alone runs the 50-odd scans left in well under a second, before a
    // restarted process is up (at sea the pings keep their period and the AUV comes back
    // mid-run; CI once failed so). The source then goes on GAP scans without it (a gap to
    // coast over) and is stopped again on the ping of the scan after them, the moment the
    // test hears it: between two scans, so that the AUV comes back before the next ping,
    // whatever the machine's load. (Stopped on AUV 0's summary instead, the next ping may
    // be out already: AUV 0 then fused that scan without the rejoining AUV's report, which
    // missed its, and the two replicas differed from the first scan back.) The source is
    // continued once the restarted AUV's token is up: it hears the new token and waits for
    // it.
    let source = fleet.pid("source");
    let kill = on_scan::<FilterSummary>(
        &session,
        format!("auvnet/test-{strategy}/auv/1/summary"),
        KILL_AT,
        vec![
            (source, nix::sys::signal::Signal::SIGSTOP),
            (fleet.pid("auv-1"), nix::sys::signal::Signal::SIGKILL),
        ],
    )
    .await;
    let killed_at = kill.fired().await;
    fleet.take("auv-1").wait().unwrap();
    std::fs::rename(dir.join("auv-1.log"), dir.join("auv-1-first.log")).unwrap();
    wait_for_token(&alive, "auv-1", false).await;
    // A ping out before the stop is of scan killed_at + 2 at most (AUV 1 had not reported
    // killed_at + 1 when it published its summary of killed_at).
    let pause = on_scan::<auvnet_msgs::Ping>(
        &session,
        format!("auvnet/test-{strategy}/ping"),
        killed_at + 2 + GAP,
        vec![(source, nix::sys::signal::Signal::SIGSTOP)],
    )
    .await;
    signal(source, "-CONT");
    let back_at = pause.fired().await;
    // AUV 0 fuses that scan alone: its replica of it is what the rejoining AUV takes up.
    // Not waited for without end: stopped the moment the test heard the ping, the source
    // may not have sent it to the world yet (CI met it), and then it goes on the source's
    // continuing; the rejoining AUV asks again while AUV 0 is mid-scan or behind.
    let started = Instant::now();
    while !heard.lock().unwrap().contains_key(&(0, back_at))
        && started.elapsed() < Duration::from_secs(2)
    {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let mut again = auv1.clone();
    again.push("--rejoin".to_owned());
    spawn_auv_with(&mut fleet, 1, &connect, strategy, &dir, &again);
    wait_for_token(&alive, "auv-1", true).await;
    signal(source, "-CONT");
    wait(fleet, strategy, &dir);
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    (heard, summary, dir)
}

/// Waits until AUV token `node` is seen to come (`up`) or go, as the test's session hears it.
async fn wait_for_token(
    alive: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    node: &str,
    up: bool,
) {
    let kind = if up {
        zenoh::sample::SampleKind::Put
    } else {
        zenoh::sample::SampleKind::Delete
    };
    loop {
        let sample = tokio::time::timeout(Duration::from_secs(60), alive.recv_async())
            .await
            .unwrap_or_else(|_| panic!("{node}'s token never {}", if up { "came" } else { "went" }))
            .unwrap();
        if sample.kind() == kind {
            return;
        }
    }
}

/// Sends `signal` (as `kill` spells it) to process `pid`.
fn signal(pid: u32, signal: &str) {
    let sent = std::process::Command::new("kill")
        .args([signal, &pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success(), "kill {signal} {pid}");
}

fn rejoin_scan(summary: &serde_json::Value, from: &str) -> u64 {
    let rejoins = summary["rejoins"].as_array().expect("rejoins listed");
    assert_eq!(rejoins.len(), 1, "{summary}");
    assert_eq!(rejoins[0]["auv"], 1, "{summary}");
    assert_eq!(rejoins[0]["from"], from, "{summary}");
    rejoins[0]["scan"].as_u64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_auv_killed_mid_run_rejoins_from_a_peer_bit_identical() {
    let (heard, summary, dir) = kill_and_rejoin("rejoin-peer", &[]).await;
    let first = rejoin_scan(&summary, "peer");
    assert!(first > KILL_AT && first <= SCANS, "{summary}");
    let heard = heard.lock().unwrap();
    // From its first scan after rejoining to the end, its replica's summary is its peer's,
    // bit for bit.
    for scan in first..=SCANS {
        let (a, b) = (&heard[&(0, scan)], &heard[&(1, scan)]);
        assert_eq!(a.presence.to_bits(), b.presence.to_bits(), "scan {scan}");
        let (mut a, mut b) = (*a, *b);
        a.auv = 1;
        b.auv = 1;
        assert_eq!(a, b, "scan {scan}");
    }
    // The gap: no rows for the scans it was down, and only those. The kill comes when the
    // test has heard its summary of KILL_AT, by when it may have fused a scan or two more:
    // the last it fused is the last summary heard before the rejoin. That summary reached
    // the test, but SIGKILL may have come before it left for the recorder (a put returns
    // once queued): that row may be missing too.
    let last = (KILL_AT..first)
        .rev()
        .find(|&s| heard.contains_key(&(1, s)))
        .unwrap();
    let missing = summary["missing_rows"]["1"].as_u64().unwrap_or(0);
    let gap = first - last - 1;
    assert!(missing == gap || missing == gap + 1, "gap {gap}: {summary}");
    assert_eq!(summary["scans"], SCANS, "{summary}");
    // Kept for a look when an assert above fails; gone when the test passes.
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_no_peer_answering_it_resumes_from_its_checkpoint() {
    let (heard, summary, dir) =
        kill_and_rejoin("rejoin-checkpoint", &["--no-serve-replica".to_owned()]).await;
    let first = rejoin_scan(&summary, "checkpoint");
    assert!(first > KILL_AT && first <= SCANS, "{summary}");
    let heard = heard.lock().unwrap();
    for scan in first..=SCANS {
        assert!(
            heard.contains_key(&(1, scan)),
            "scan {scan}: no summary of AUV 1"
        );
    }
    // Its replica went on from its own scan-KILL_AT filter, coasting over the gap: not its
    // peer's any more (which the peer case shows the comparison would catch).
    let differs = (first..=SCANS).any(|s| heard[&(0, s)].presence != heard[&(1, s)].presence);
    assert!(
        differs,
        "the checkpointed replica equals the peer's: the test would not tell"
    );
    assert_eq!(summary["scans"], SCANS, "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A peer asks `ping?for=1` every 10 ms for AUV 1, killed at scan `KILL_AT` and never
/// back, and `ping?for=0` for AUV 0, alive (any member may ask: a query names no asker).
/// The source hears an ask for the dead AUV only after backing off 2, 4, 8, ... scans
/// (each costs the run one deadline), never the alive one's, and the run completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_asks_every_10_ms_cost_a_few_deadlines_not_one_a_scan() {
    const FLOOD_SCANS: u64 = 40;
    let strategy = Strategy::Ncnet;
    let dir = scratch("rejoin-forged-asks");
    let sets = vec![
        "--set".to_owned(),
        format!("scans={FLOOD_SCANS}"),
        "--scan-deadline-ms".to_owned(),
        "500".to_owned(),
    ];
    let (mut fleet, out, connect) = start(strategy, &dir, &[], &sets);
    let session = test_session(&connect).await;
    let run = format!("test-{strategy}");
    wait_for_members(&session, &run, &["source", "world", "channel", "recorder"]).await;
    spawn_auv_with(&mut fleet, 0, &connect, strategy, &dir, &sets);
    spawn_auv_with(&mut fleet, 1, &connect, strategy, &dir, &sets);
    // Killed on its summary of KILL_AT the moment the test hears it: a poll lets the
    // lockstep fleet run on, to the end on a loaded machine.
    let kill = signal_at_scan(
        &session,
        &run,
        1,
        KILL_AT,
        fleet.pid("auv-1"),
        nix::sys::signal::Signal::SIGKILL,
    )
    .await;
    kill.fired().await;
    fleet.take("auv-1").wait().unwrap();
    let killed = Instant::now();
    let flooder = session.clone();
    let flood = tokio::spawn(async move {
        loop {
            for auv in [1, 0] {
                let selector = format!("auvnet/{run}/ping?for={auv}");
                // The replies are not awaited: an asker need not listen.
                let _ = flooder
                    .get(selector.as_str())
                    .timeout(Duration::from_millis(200))
                    .await;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    wait(fleet, strategy, &dir);
    let took = killed.elapsed();
    flood.abort();
    let source = log_of(&dir, "source");
    // Each ask heard ends in this line a deadline later (the AUV's token never comes).
    let heard = source.matches("its token never came").count() as u64;
    eprintln!("from the kill to the end: {took:?}; asks heard: {heard}");
    // Heard at most once per doubling of the scans left, and at least once (the test
    // would not tell otherwise).
    assert!(
        (1..=2 + FLOOD_SCANS.ilog2() as u64).contains(&heard),
        "{heard} asks heard:\n{source}"
    );
    // Before the backoff every ask extended the pending one, which then held every scan
    // to its deadline: 34 deadlines, 17 s from the kill to the end (2 to 2.5 s with it).
    assert!(
        took < Duration::from_secs(15),
        "{took:?} from the kill to the end"
    );
    assert!(
        !source.contains("auv=0 pinged"),
        "an alive AUV's ask was heard"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["scans"], FLOOD_SCANS, "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}
