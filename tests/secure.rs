//! Multi-process tests of secure runs (`auvnet keys init`, `--secure DIR`): a fleet on
//! mutual TLS with its access-control policy, and beside it three intruders that publish
//! garbage and forgeries on every key of the run for the whole run: one with no
//! certificate, one with a certificate of another authority, and one with AUV 2's own
//! certificate publishing as AUV 1. None of their messages may reach any node (every
//! node's final report counts no undecodable and no refused message), and the run must
//! come out exactly as the in-process engine's (the same run without intruders). Each
//! intruder also serves queries in others' places (AUV 1's replica, the world's truths,
//! the source's last ping), and answers the replica queries it rightfully gets (as AUV 2)
//! with forged replies in AUV 1's name: a member that enforces the policy and asks those
//! queries all run long hears the rightful answers only. Loopback only, multicast
//! scouting off, a hard timeout on every wait.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use auvnet_msgs::{decode, encode, ContactReport, Envelope, Header, NodeName, RunId, Topic};
use auvnet_science::agent::Mission;
use auvnet_science::engine;
use auvnet_science::planner::Strategy;
use auvnet_science::records::{contacts_csv, scans_csv};
use auvnet_science::scenario::Scenario;

use common::*;

/// Three AUVs, so that AUV 2's certificate belongs to a member of the run.
const AUVS: u32 = 3;

fn keys_init(dir: &Path, auvs: u32) {
    let status = Command::new(env!("CARGO_BIN_EXE_auvnet"))
        .args(["keys", "init"])
        .arg(dir)
        .args(["--auvs", &auvs.to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "keys init {}", dir.display());
}

/// The in-process run of the same scenario and seed (3, as `common::spawn` gives).
fn expected(strategy: Strategy) -> engine::RunOutcome {
    let text = std::fs::read_to_string(scenario_path()).unwrap();
    let mut sets: Vec<(String, String)> = SETS
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    sets.push(("fleet.size".into(), AUVS.to_string()));
    let scenario = Scenario::from_toml(&text, &sets).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    engine::run(&scenario, mission, strategy, 3, |_| {}).unwrap()
}

/// A Zenoh peer of the test's own on TLS: `ca` its root, `cert` its certificate and key
/// if it has one. It enforces no policy: an intruder filters nothing.
async fn tls_peer(seed: &str, ca: &Path, cert: Option<(PathBuf, PathBuf)>) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    let mut set = |key: &str, value: String| config.insert_json5(key, &value).unwrap();
    let path = |p: &Path| format!("{:?}", p.display().to_string());
    set("mode", "\"peer\"".into());
    set("connect/endpoints", format!("[\"{seed}\"]"));
    set("scouting/multicast/enabled", "false".into());
    set("transport/link/protocols", "[\"tls\"]".into());
    set("transport/link/tls/root_ca_certificate", path(ca));
    match cert {
        Some((cert, key)) => {
            set("listen/endpoints", "[\"tls/127.0.0.1:0\"]".into());
            set("transport/link/tls/enable_mtls", "true".into());
            for side in ["listen", "connect"] {
                set(
                    &format!("transport/link/tls/{side}_certificate"),
                    path(&cert),
                );
                set(
                    &format!("transport/link/tls/{side}_private_key"),
                    path(&key),
                );
            }
        }
        // No certificate: nothing to listen with, and a client that presents none.
        None => set("listen/endpoints", "[]".into()),
    }
    zenoh::open(config).await.unwrap()
}

fn envelope(run: &RunId, sender: NodeName, scan: u64, body: ContactReport) -> Vec<u8> {
    encode(&Envelope::new(
        Header {
            run: run.clone(),
            sender,
            seq: 0,
            scan,
            sim_time_s: 0.0,
        },
        body,
    ))
    .unwrap()
}

/// What every intruder sends, over and over: bytes that decode to nothing on every key a
/// node of the run subscribes to (any one that got through is counted at its door), and
/// well-formed reports under AUV 1's name and key.
fn forgeries(run: &RunId) -> Vec<(String, Vec<u8>)> {
    let mut topics = vec![Topic::Ping, Topic::End, Topic::Truth, Topic::LinkStats];
    for auv in 0..AUVS {
        topics.extend([
            Topic::Contacts { auv },
            Topic::LinkClosed { to: auv },
            Topic::LinkReport { from: 1, to: auv },
        ]);
    }
    topics.extend([
        Topic::Nav { auv: 1 },
        Topic::Report { auv: 1 },
        Topic::Summary { auv: 1 },
        Topic::Plan { auv: 1 },
        Topic::Snapshot { auv: 1 },
    ]);
    let mut forged = auvnet_nodes::garbage::on_keys(run, &topics, &[0xA5; 64]);
    for scan in 1..=5 {
        let report = ContactReport {
            scan,
            auv: 1,
            ..Default::default()
        };
        forged.push((
            Topic::Report { auv: 1 }.key(run),
            envelope(run, NodeName::auv(1), scan, report.clone()),
        ));
        forged.push((
            Topic::LinkReport { from: 1, to: 0 }.key(run),
            envelope(run, NodeName::channel(), scan, report),
        ));
    }
    forged
}

/// One intruder: its session, how many samples of the run it heard, the most peers it
/// had at once, the sender task, and how many queries reached its queryables in others'
/// places (`asked_wrong`) and, on a second session of its own (a session dispatches a
/// query it gets to each of its matching queryables, so the two are kept apart), on AUV
/// 2's replica (`asked_own`, rightful for AUV 2's certificate, answered with forgeries on
/// AUV 1's key).
struct Intruder {
    name: &'static str,
    session: zenoh::Session,
    answering: zenoh::Session,
    heard: Arc<AtomicU64>,
    peers: Arc<AtomicU64>,
    asked_wrong: Arc<AtomicU64>,
    asked_own: Arc<AtomicU64>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
    sender: tokio::task::JoinHandle<u64>,
}

/// What an intruder answers a query with: bytes no node decodes, so that any that got
/// through would be counted by the asker.
const FORGED_REPLY: [u8; 64] = [0x5A; 64];

/// The intruder's queryables: on `session` in the places of AUV 1 (its replica), the world
/// (the truths) and the source (the last ping), each query answered with a forgery on its
/// key; on `answering`, on AUV 2's replica, answered with a forgery on AUV 1's.
async fn serve_forgeries(
    session: &zenoh::Session,
    answering: &zenoh::Session,
    run: &RunId,
    asked_wrong: &Arc<AtomicU64>,
    asked_own: &Arc<AtomicU64>,
) -> Vec<zenoh::query::Queryable<()>> {
    let forged_key = Topic::Replica { auv: 1 }.key(run);
    let mut queryables = Vec::new();
    for (topic, own) in [
        (Topic::Replica { auv: 1 }, false),
        (Topic::Truth, false),
        (Topic::Ping, false),
        (Topic::Replica { auv: 2 }, true),
    ] {
        let key = topic.key(run);
        let count = if own { asked_own } else { asked_wrong }.clone();
        let reply_on = if own { forged_key.clone() } else { key.clone() };
        let on = if own { answering } else { session };
        let queryable = on
            .declare_queryable(key)
            .callback(move |query| {
                count.fetch_add(1, Ordering::Relaxed);
                let reply_on = reply_on.clone();
                tokio::spawn(async move {
                    let _ = query.reply(reply_on, FORGED_REPLY.to_vec()).await;
                });
            })
            .await
            .unwrap();
        queryables.push(queryable);
    }
    queryables
}

/// What a member of the run heard in answer to its queries: rightful replies per key kind
/// (replica, truth, ping) and any other reply (undecodable, or not from the key's
/// rightful sender).
#[derive(Debug, Default)]
struct Answers {
    replica: AtomicU64,
    truth: AtomicU64,
    ping: AtomicU64,
    forged: AtomicU64,
}

/// How long the asker waits, once the certified intruder's sessions are its peers, before
/// its first query. Zenoh (1.10, `hat/peer/queries.rs`) routes a query to every peer whose
/// answer to its initial interest has not arrived yet, since it cannot know what they
/// serve; a query sent in that window reaches the intruder's queryables in others' places
/// whatever the policy (their declarations are refused, not the query). Its replies are
/// refused all the same; the test waits the window out so that `asked_wrong` counts only
/// what the policy decides. On loopback the window is one round trip.
const INTEREST_SETTLE: Duration = Duration::from_secs(1);

/// Asks, as a member of the secure run enforcing its policy (the launcher's certificate),
/// for every AUV's replica, the truths and the last ping, over and over until `done`.
/// Returns once every session of `known` has been its peer for [`INTEREST_SETTLE`] (or
/// after 20 s, when the test's assertions on the peers say what went wrong), so that the
/// fleet starts after that.
async fn ask_all_run(
    keys: &Path,
    seed: &str,
    run: RunId,
    known: Vec<zenoh::session::ZenohId>,
    done: Arc<AtomicBool>,
) -> Arc<Answers> {
    let zenoh = auvnet_nodes::ZenohArgs {
        mode: Some("peer".into()),
        listen: vec!["tls/127.0.0.1:0".into()],
        connect: vec![seed.to_owned()],
        no_multicast_scouting: true,
        secure: Some(keys.to_path_buf()),
        ..Default::default()
    };
    let config = zenoh.to_config(NodeName::LAUNCHER).unwrap();
    let session = zenoh::open(config).await.unwrap();
    let give_up = tokio::time::Instant::now() + Duration::from_secs(20);
    while tokio::time::Instant::now() < give_up {
        let peers: Vec<_> = session.info().peers_zid().await.collect();
        if known.iter().all(|zid| peers.contains(zid)) {
            tokio::time::sleep(INTEREST_SETTLE).await;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let answers = Arc::new(Answers::default());
    let tally = answers.clone();
    tokio::spawn(async move {
        let selectors = [
            format!("auvnet/{run}/auv/*/replica"),
            Topic::Truth.key(&run),
            Topic::Ping.key(&run),
        ];
        while !done.load(Ordering::Relaxed) {
            for selector in &selectors {
                let replies = session
                    .get(selector.as_str())
                    .target(zenoh::query::QueryTarget::All)
                    .consolidation(zenoh::query::ConsolidationMode::None)
                    .timeout(Duration::from_millis(500))
                    .await
                    .unwrap();
                while let Ok(reply) = replies.recv_async().await {
                    let Ok(sample) = reply.result() else {
                        tally.forged.fetch_add(1, Ordering::Relaxed);
                        continue;
                    };
                    let bytes = sample.payload().to_bytes();
                    let sender = |s: Option<NodeName>| s.map(|s| s.to_string());
                    let (counter, heard) = match Topic::parse(sample.key_expr().as_str()) {
                        Ok((_, topic @ Topic::Replica { .. })) => (
                            &tally.replica,
                            decode::<auvnet_msgs::Replica>(&bytes)
                                .ok()
                                .filter(|m| {
                                    Some(&m.header.sender)
                                        == auvnet_nodes::admission::rightful_sender(&topic).as_ref()
                                })
                                .map(|m| m.header.sender),
                        ),
                        Ok((_, Topic::Truth)) => (
                            &tally.truth,
                            decode::<auvnet_msgs::Truth>(&bytes)
                                .ok()
                                .filter(|m| m.header.sender == NodeName::world())
                                .map(|m| m.header.sender),
                        ),
                        Ok((_, Topic::Ping)) => (
                            &tally.ping,
                            decode::<auvnet_msgs::Ping>(&bytes)
                                .ok()
                                .filter(|m| m.header.sender == NodeName::source())
                                .map(|m| m.header.sender),
                        ),
                        _ => (&tally.forged, None),
                    };
                    match sender(heard) {
                        Some(_) => counter.fetch_add(1, Ordering::Relaxed),
                        None => tally.forged.fetch_add(1, Ordering::Relaxed),
                    };
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        session.close().await.unwrap();
    });
    answers
}

/// An intruder on `seed` with `cert`, if any (two sessions: see [`Intruder`]).
async fn intruder(
    name: &'static str,
    (seed, ca, cert): (&str, &Path, Option<(PathBuf, PathBuf)>),
    run: &RunId,
    done: Arc<AtomicBool>,
) -> Intruder {
    let session = tls_peer(seed, ca, cert.clone()).await;
    let answering = tls_peer(seed, ca, cert).await;
    let heard = Arc::new(AtomicU64::new(0));
    let count = heard.clone();
    let forged = forgeries(run);
    // A session hears its own puts: only the others' keys count as heard from the run.
    let own: std::collections::HashSet<String> = forged.iter().map(|(k, _)| k.clone()).collect();
    let subscriber = session
        .declare_subscriber(format!("auvnet/{run}/**"))
        .callback(move |sample| {
            if !own.contains(sample.key_expr().as_str()) {
                count.fetch_add(1, Ordering::Relaxed);
            }
        })
        .await
        .unwrap();
    let peers = Arc::new(AtomicU64::new(0));
    let (most, watcher, watching) = (peers.clone(), session.clone(), done.clone());
    tokio::spawn(async move {
        while !watching.load(Ordering::Relaxed) {
            let now = watcher.info().peers_zid().await.count() as u64;
            most.fetch_max(now, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    });
    let sender = auvnet_nodes::garbage::spawn_publisher(
        session.clone(),
        forged,
        Duration::from_millis(5),
        done,
    );
    let (asked_wrong, asked_own) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let queryables = serve_forgeries(&session, &answering, run, &asked_wrong, &asked_own).await;
    Intruder {
        name,
        session,
        answering,
        heard,
        peers,
        asked_wrong,
        asked_own,
        _subscriber: subscriber,
        _queryables: queryables,
        sender,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn intruders_reach_no_node_and_change_nothing() {
    let strategy = Strategy::Cnet;
    let dir = scratch("secure-intruders");
    let (keys, rogue) = (dir.join("keys"), dir.join("rogue"));
    keys_init(&keys, AUVS);
    keys_init(&rogue, AUVS);
    let ca = keys.join("ca.pem");

    let seed = format!("tls/127.0.0.1:{}", free_port());
    let secure = ["--secure".to_owned(), keys.display().to_string()];
    let listen_seed = [vec!["-l".to_owned(), seed.clone()], secure.to_vec()].concat();
    let connect = [
        vec![
            "-l".to_owned(),
            "tls/127.0.0.1:0".to_owned(),
            "-e".to_owned(),
            seed.clone(),
        ],
        secure.to_vec(),
    ]
    .concat();
    let run_name = format!("test-{strategy}");
    let run = RunId::new(run_name.clone()).unwrap();
    let auvs = ["--auvs".to_owned(), AUVS.to_string()];
    let out = dir.join("out");
    let mut fleet = Fleet(Vec::new());
    let recorder_args = [
        vec!["--out".to_owned(), out.display().to_string()],
        auvs.to_vec(),
    ]
    .concat();
    fleet.0.push(spawn(
        "recorder",
        env!("CARGO_BIN_EXE_auvnet-recorder"),
        &recorder_args,
        &listen_seed,
        strategy,
        &run_name,
        &dir,
    ));

    // The intruders are up and sending before any other node starts, and until the end.
    let done = Arc::new(AtomicBool::new(false));
    let mut intruders = vec![
        intruder("no certificate", (&seed, &ca, None), &run, done.clone()).await,
        intruder(
            "another authority's certificate",
            (
                &seed,
                &ca,
                Some((
                    rogue.join("nodes/auv-1.pem"),
                    rogue.join("nodes/auv-1-key.pem"),
                )),
            ),
            &run,
            done.clone(),
        )
        .await,
        intruder(
            "AUV 2's certificate",
            (
                &seed,
                &ca,
                Some((
                    keys.join("nodes/auv-2.pem"),
                    keys.join("nodes/auv-2-key.pem"),
                )),
            ),
            &run,
            done.clone(),
        )
        .await,
    ];

    // A member asking the run's queries for the whole run, after the intruders are up
    // and known to it.
    let known = vec![intruders[2].session.zid(), intruders[2].answering.zid()];
    let answers = ask_all_run(&keys, &seed, run.clone(), known, done.clone()).await;

    for (name, bin) in [
        ("source", env!("CARGO_BIN_EXE_auvnet-source")),
        ("world", env!("CARGO_BIN_EXE_auvnet-world")),
        ("channel", env!("CARGO_BIN_EXE_auvnet-channel")),
    ] {
        fleet
            .0
            .push(spawn(name, bin, &auvs, &connect, strategy, &run_name, &dir));
    }
    for auv in 0..AUVS {
        let extra = [vec!["--auv".to_owned(), auv.to_string()], auvs.to_vec()].concat();
        fleet.0.push(spawn(
            &format!("auv-{auv}"),
            env!("CARGO_BIN_EXE_auvnet-auv"),
            &extra,
            &connect,
            strategy,
            &run_name,
            &dir,
        ));
    }
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    done.store(true, Ordering::Relaxed);
    for intruder in intruders.iter_mut() {
        let rounds = (&mut intruder.sender).await.unwrap();
        assert!(rounds > 1, "{}: sent {rounds} rounds", intruder.name);
    }

    // The first two never got past the TLS handshake; AUV 2's certificate is a member's:
    // its holder is in the mesh and hears the run, but what it puts is refused.
    let heard: Vec<u64> = intruders
        .iter()
        .map(|i| i.heard.load(Ordering::Relaxed))
        .collect();
    let peers: Vec<u64> = intruders
        .iter()
        .map(|i| i.peers.load(Ordering::Relaxed))
        .collect();
    eprintln!("intruders' most peers {peers:?}, samples of the run heard {heard:?}");
    assert_eq!(peers[..2], [0, 0], "peers of the intruders: {peers:?}");
    assert_eq!(heard[..2], [0, 0], "samples heard: {heard:?}");
    assert!(peers[2] > 0 && heard[2] > 0, "{peers:?} {heard:?}");
    // Asked nothing in another's place (its queryables there were never declared to the
    // members), and its forged answers to the queries it rightfully got never arrived: the
    // member heard every rightful answerer, and nothing else.
    let asked: Vec<(u64, u64)> = intruders
        .iter()
        .map(|i| {
            (
                i.asked_wrong.load(Ordering::Relaxed),
                i.asked_own.load(Ordering::Relaxed),
            )
        })
        .collect();
    let heard_answers = format!("{answers:?}");
    eprintln!(
        "intruders asked (in others' places, as AUV 2) {asked:?}; the member heard {heard_answers}"
    );
    assert!(asked.iter().all(|&(wrong, _)| wrong == 0), "{asked:?}");
    assert_eq!(asked[..2].iter().map(|a| a.1).sum::<u64>(), 0, "{asked:?}");
    assert!(
        asked[2].1 > 0,
        "AUV 2's replica query never reached its holder: {asked:?}"
    );
    assert_eq!(answers.forged.load(Ordering::Relaxed), 0, "{heard_answers}");
    for (what, count) in [
        ("replica", &answers.replica),
        ("truth", &answers.truth),
        ("ping", &answers.ping),
    ] {
        assert!(
            count.load(Ordering::Relaxed) > 0,
            "no rightful {what} answer: {heard_answers}"
        );
    }
    for intruder in intruders {
        intruder.session.close().await.unwrap();
        intruder.answering.close().await.unwrap();
    }

    for node in [
        "source", "world", "channel", "recorder", "auv-0", "auv-1", "auv-2",
    ] {
        let report = final_report(&dir, node);
        assert_eq!(decode_failures(&report), 0, "{node}: {report}");
        assert!(
            report.contains("rejected: Rejections { counts: {} }"),
            "{node} refused messages: {report}"
        );
        assert!(!log_of(&dir, node).contains("panicked"), "{node} panicked");
    }
    let expected = expected(strategy);
    let scans = std::fs::read_to_string(out.join("scans.csv")).unwrap();
    assert_eq!(scans, scans_csv(&expected.records), "records differ");
    let contacts = std::fs::read_to_string(out.join("contacts.csv")).unwrap();
    assert_eq!(contacts, contacts_csv(&expected.records));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `auvnet launch --secure`: every node on TLS with its own certificate, the same records
/// as the in-process run; and a folder without a node's certificate is refused before
/// any node starts, naming the file.
#[test]
fn launch_secure_runs_on_tls_and_names_a_missing_certificate() {
    let dir = scratch("secure-launch");
    let keys = dir.join("keys");
    keys_init(&keys, AUVS);
    let auvnet = || {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_auvnet"));
        cmd.arg("launch").arg(scenario_path());
        for (k, v) in SETS {
            cmd.args(["--set", &format!("{k}={v}")]);
        }
        cmd.args(["--seed", "3", "--timeout-s", "170"]);
        cmd
    };
    let out = dir.join("out");
    let status = auvnet()
        .args(["--auvs", &AUVS.to_string()])
        .arg("--out")
        .arg(&out)
        .arg("--secure")
        .arg(&keys)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "logs in {}", out.join("logs").display());
    let expected = expected(Strategy::Cnet);
    let scans = std::fs::read_to_string(out.join("scans.csv")).unwrap();
    assert_eq!(scans, scans_csv(&expected.records), "records differ");
    for node in [
        "source", "world", "channel", "recorder", "auv-0", "auv-1", "auv-2",
    ] {
        let log = std::fs::read_to_string(out.join("logs").join(format!("{node}.log"))).unwrap();
        let reached: Vec<&str> = log
            .lines()
            .filter(|l| l.contains("can be reached at"))
            .collect();
        assert!(
            !reached.is_empty() && reached.iter().all(|l| l.contains("tls/127.0.0.1:")),
            "{node}: {reached:?}"
        );
    }

    let output = auvnet()
        .args(["--auvs", &(AUVS + 1).to_string()])
        .arg("--out")
        .arg(dir.join("out-missing"))
        .arg("--secure")
        .arg(&keys)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("auv-3.pem is missing"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
