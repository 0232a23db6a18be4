//! Multi-process tests of a fleet fed messages that are forged, replayed, misaddressed or
//! from the future, while it runs (the nodes started by hand on loopback, as in
//! `fleet.rs`): none of them may end the run, move the schedule, shadow the rightful
//! sender's message or grow a node's memory, and the run must come out exactly as the
//! in-process engine's. Each refusal is counted by reason in the node's final report.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use auvnet_msgs::{
    encode, AuvMisses, Contact, ContactReport, Envelope, Header, LinkClosed, LinkCounts, LinkStats,
    Message, Nav, NodeName, ReportId, RunEnd, RunId, Snapshot, Topic,
};
use auvnet_science::agent::Mission;
use auvnet_science::engine;
use auvnet_science::link::links_csv;
use auvnet_science::planner::Strategy;
use auvnet_science::records::{contacts_csv, scans_csv};
use auvnet_science::scenario::Scenario;

use common::*;

const SCANS: u64 = 12;

fn envelope<T: Message>(run: &RunId, sender: NodeName, scan: u64, body: T) -> Vec<u8> {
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

/// The in-process run the fleet must reproduce.
fn expected(strategy: Strategy, sets: &[(&str, String)]) -> engine::RunOutcome {
    let text = std::fs::read_to_string(scenario_path()).unwrap();
    let mut all: Vec<(String, String)> = SETS
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    all.extend(sets.iter().map(|(k, v)| (k.to_string(), v.clone())));
    let scenario = Scenario::from_toml(&text, &all).unwrap();
    let mission = Arc::new(Mission::from_scenario(&scenario).unwrap());
    engine::run(&scenario, mission, strategy, 3, |_| {}).unwrap()
}

/// Every kind of forgery of the hardening issue's findings, sent over and over for the
/// whole run, from the moment the fleet is up: the run is not ended (a `RunEnd` from a
/// stranger, or from the source at the wrong scan), not moved (a navigation claiming scan
/// u64::MAX under each AUV's own name), not shadowed (an empty closing from the world, a
/// report under one AUV's key from another), and not bloated (link counts and snapshots at
/// impossible scans). The files equal the in-process run's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_messages_neither_end_nor_move_nor_shadow_the_run() {
    let strategy = Strategy::Cmnet;
    let dir = scratch("hardening-forged");
    let sets = ["--set".to_owned(), format!("scans={SCANS}")];
    // AUV 1 comes last, so that nothing starts before the forgeries flow.
    let (mut fleet, out, connect) = start(strategy, &dir, &[0], &sets);
    let run = RunId::new(format!("test-{strategy}")).unwrap();
    let session = test_session(&connect).await;
    wait_for_members(
        &session,
        run.as_str(),
        &["source", "world", "channel", "recorder", "auv-0"],
    )
    .await;

    let stranger = NodeName::new("intruder").unwrap();
    let mut forged: Vec<(Topic, Vec<u8>)> = vec![
        (
            Topic::End,
            envelope(&run, stranger.clone(), 3, RunEnd::default()),
        ),
        (
            Topic::End,
            envelope(
                &run,
                NodeName::source(),
                3,
                RunEnd {
                    misses: vec![AuvMisses { auv: 0, misses: 9 }],
                },
            ),
        ),
        (
            Topic::LinkStats,
            envelope(
                &run,
                NodeName::channel(),
                u64::MAX,
                LinkStats {
                    links: vec![LinkCounts::default()],
                },
            ),
        ),
        (
            Topic::LinkStats,
            envelope(&run, stranger.clone(), SCANS, LinkStats::default()),
        ),
        (
            Topic::Snapshot { auv: 0 },
            envelope(
                &run,
                NodeName::auv(0),
                7,
                Snapshot {
                    auv: 0,
                    ..Default::default()
                },
            ),
        ),
    ];
    for auv in 0..2 {
        forged.push((
            Topic::Nav { auv },
            envelope(
                &run,
                NodeName::auv(auv),
                u64::MAX,
                Nav {
                    auv,
                    ..Default::default()
                },
            ),
        ));
    }
    for scan in 1..=SCANS {
        forged.push((
            Topic::LinkClosed { to: 0 },
            envelope(
                &run,
                NodeName::world(),
                scan,
                LinkClosed {
                    to: 0,
                    reports: Vec::new(),
                },
            ),
        ));
        let report = ContactReport {
            scan,
            auv: 1,
            contacts: vec![Contact {
                range_m: 9000.0,
                bearing_rad: 1.0,
            }],
            ..Default::default()
        };
        forged.push((
            Topic::Report { auv: 1 },
            envelope(&run, NodeName::auv(0), scan, report.clone()),
        ));
        forged.push((
            Topic::LinkReport { from: 1, to: 0 },
            envelope(&run, NodeName::auv(1), scan, report),
        ));
    }
    // The largest messages there are, under names not their keys' rightful senders, and
    // bytes of the codec's largest size that decode to nothing: refused at the door, they
    // must not crowd out one rightful message.
    let full = vec![
        Contact {
            range_m: 9000.0,
            bearing_rad: 1.0,
        };
        auvnet_msgs::MAX_CONTACTS
    ];
    for auv in 0..2 {
        forged.push((
            Topic::Contacts { auv },
            envelope(
                &run,
                stranger.clone(),
                2,
                auvnet_msgs::Contacts {
                    auv,
                    contacts: full.clone(),
                },
            ),
        ));
        forged.push((
            Topic::LinkReport {
                from: 1 - auv,
                to: auv,
            },
            envelope(
                &run,
                NodeName::auv(1 - auv),
                2,
                ContactReport {
                    scan: 2,
                    auv: 1 - auv,
                    contacts: full.clone(),
                    ..Default::default()
                },
            ),
        ));
        for topic in [
            Topic::Report { auv },
            Topic::LinkReport {
                from: 1 - auv,
                to: auv,
            },
        ] {
            forged.push((topic, vec![0xA5; auvnet_msgs::MAX_MESSAGE_BYTES]));
        }
    }
    let done = Arc::new(AtomicBool::new(false));
    let pieces = forged
        .iter()
        .map(|(t, b)| (t.key(&run), b.clone()))
        .collect();
    let sender = auvnet_nodes::garbage::spawn_publisher(
        session.clone(),
        pieces,
        Duration::from_millis(5),
        done.clone(),
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    spawn_auv_with(&mut fleet, 1, &connect, strategy, &dir, &sets);
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    done.store(true, Ordering::Relaxed);
    let rounds = sender.await.unwrap();
    session.close().await.unwrap();
    assert!(rounds > 1, "the forgeries were sent {rounds} times");

    let expected = expected(strategy, &[("scans", SCANS.to_string())]);
    let scans = std::fs::read_to_string(out.join("scans.csv")).unwrap();
    assert_eq!(scans, scans_csv(&expected.records), "records differ");
    let contacts = std::fs::read_to_string(out.join("contacts.csv")).unwrap();
    assert_eq!(contacts, contacts_csv(&expected.records));
    // A count stamped u64::MAX did not freeze the link counts at a stale value.
    let links = std::fs::read_to_string(out.join("links.csv")).unwrap();
    assert_eq!(links, links_csv(&expected.links));

    let recorder = final_report(&dir, "recorder");
    assert!(rejected(&recorder, "WrongSender") > 0, "{recorder}");
    assert!(rejected(&recorder, "OutOfWindow") > 0, "{recorder}");
    let source = final_report(&dir, "source");
    assert!(rejected(&source, "OutOfWindow") > 0, "{source}");
    let world = final_report(&dir, "world");
    assert!(
        rejected(&world, "OutOfWindow") > 0 && rejected(&world, "WrongSender") > 0,
        "{world}"
    );
    let channel = final_report(&dir, "channel");
    assert!(rejected(&channel, "WrongSender") > 0, "{channel}");
    let auv = final_report(&dir, "auv-0");
    assert!(rejected(&auv, "WrongSender") > 0, "{auv}");
    // The garbage reached the AUVs' and the channel's doors and was counted there.
    for node in ["auv-0", "auv-1", "channel"] {
        let report = final_report(&dir, node);
        assert!(
            decode_failures(&report) > 0,
            "{node} counted no undecodable message: {report}"
        );
    }
    for node in ["source", "world", "channel", "recorder", "auv-0", "auv-1"] {
        assert!(!log_of(&dir, node).contains("panicked"), "{node} panicked");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// How much a node's resident memory may grow under a flood of messages it refuses or
/// bounds: the sample queue's byte budget is 64 MB, but these messages are small, so the
/// queue holds well under 2 MB of them; the rest is allocator slack.
const FLOOD_GROWTH_KB: u64 = 24 * 1024;

/// Each node flooded with 20,000 messages of every kind it takes, under the rightful
/// sender's name and at scans spread over the whole u64 range (the worst case: they pass
/// the header checks and meet the state machines' windows): every node's memory stays
/// within [`FLOOD_GROWTH_KB`] of where it was, and the run completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_every_message_kind_leaves_memory_flat() {
    let strategy = Strategy::Ncnet;
    let dir = scratch("hardening-flood");
    let sets = ["--set".to_owned(), "scans=40".to_owned()];
    // AUV 1 joins after the flood: until then the fleet waits, with the flood going in.
    let (mut fleet, _out, connect) = start(strategy, &dir, &[0], &sets);
    let run = RunId::new(format!("test-{strategy}")).unwrap();
    let session = test_session(&connect).await;
    let names = ["source", "world", "channel", "recorder", "auv-0"];
    wait_for_members(&session, run.as_str(), &names).await;
    let pids: Vec<(String, u32)> = fleet.0.iter().map(|(n, c)| (n.clone(), c.id())).collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before: Vec<u64> = pids.iter().map(|(_, pid)| rss_kb(*pid).unwrap()).collect();

    let contact = Contact {
        range_m: 5000.0,
        bearing_rad: 1.0,
    };
    let report = |auv: u32, scan: u64| ContactReport {
        scan,
        auv,
        contacts: vec![contact; 8],
        ..Default::default()
    };
    let mut peak = before.clone();
    for i in 0..20_000u64 {
        // Future scans first, then the whole range.
        let scan = if i < 10_000 {
            2 + i
        } else {
            i.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        };
        let puts: Vec<(Topic, Vec<u8>)> = vec![
            (
                Topic::LinkReport { from: 1, to: 0 },
                envelope(
                    &run,
                    NodeName::channel(),
                    scan,
                    report(1, scan.saturating_sub(i % 3)),
                ),
            ),
            (
                Topic::LinkClosed { to: 1 },
                envelope(
                    &run,
                    NodeName::channel(),
                    scan,
                    LinkClosed {
                        to: 1,
                        reports: vec![ReportId { auv: 0, scan }],
                    },
                ),
            ),
            (
                Topic::Report { auv: 0 },
                envelope(&run, NodeName::auv(0), scan, report(0, scan)),
            ),
            (
                Topic::Nav { auv: 1 },
                envelope(
                    &run,
                    NodeName::auv(1),
                    scan,
                    Nav {
                        auv: 1,
                        ..Default::default()
                    },
                ),
            ),
            (
                Topic::Summary { auv: 0 },
                envelope(
                    &run,
                    NodeName::auv(0),
                    scan,
                    auvnet_msgs::FilterSummary {
                        auv: 0,
                        ..Default::default()
                    },
                ),
            ),
            (
                Topic::Contacts { auv: 1 },
                envelope(
                    &run,
                    NodeName::world(),
                    scan,
                    auvnet_msgs::Contacts {
                        auv: 1,
                        contacts: vec![contact; 8],
                    },
                ),
            ),
            (
                Topic::Ping,
                envelope(&run, NodeName::source(), scan, auvnet_msgs::Ping::default()),
            ),
            (
                Topic::LinkStats,
                envelope(&run, NodeName::channel(), scan, LinkStats::default()),
            ),
        ];
        for (topic, bytes) in puts {
            let _ = session.put(topic.key(&run), bytes).await;
        }
        if i % 1000 == 0 {
            for (k, (_, pid)) in pids.iter().enumerate() {
                if let Some(kb) = rss_kb(*pid) {
                    peak[k] = peak[k].max(kb);
                }
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    for (k, (_, pid)) in pids.iter().enumerate() {
        if let Some(kb) = rss_kb(*pid) {
            peak[k] = peak[k].max(kb);
        }
    }
    spawn_auv_with(&mut fleet, 1, &connect, strategy, &dir, &sets);
    let wait_dir = dir.clone();
    tokio::task::spawn_blocking(move || wait(fleet, strategy, &wait_dir))
        .await
        .unwrap();
    session.close().await.unwrap();
    let mut table = String::new();
    for (k, (name, _)) in pids.iter().enumerate() {
        table.push_str(&format!(
            "{name}: {} kB -> peak {} kB\n",
            before[k], peak[k]
        ));
    }
    eprintln!("{table}");
    for (k, (name, _)) in pids.iter().enumerate() {
        let report = final_report(&dir, name);
        let refused = report[report.find("rejected").unwrap()..].to_owned();
        eprintln!("{name}: {refused}");
        // The flood reached the node and was refused there, not lost on the way.
        assert!(
            !refused.starts_with("rejected: Rejections { counts: {} }"),
            "{name}: {report}"
        );
        assert!(
            peak[k] <= before[k] + FLOOD_GROWTH_KB,
            "{name} grew from {} kB to {} kB under the flood:\n{table}",
            before[k],
            peak[k]
        );
        assert!(!log_of(&dir, name).contains("panicked"), "{name} panicked");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
