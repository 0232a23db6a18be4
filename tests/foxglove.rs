//! The Foxglove side of a run: `DIR/run.mcap` read back by the official Python `mcap`
//! reader (tests/read_mcap.py: channels, schemas, counts per scan, AUV positions against
//! scans.csv), the same messages from `run` and `launch`, `--no-mcap`, and `launch --live`
//! serving the scene to a WebSocket client that speaks Foxglove's protocol. Every launch
//! runs on loopback with a hard timeout.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::{free_port, launch, run_in_process as run, scratch, spawn_launch, wait_with_timeout};
use foxglove::messages::SceneUpdate;
use foxglove::Decode;
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

/// tests/read_mcap.py's summary of `dir`'s recording, after its checks passed.
fn read_mcap(dir: &Path) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/read_mcap.py");
    let output = Command::new("python3")
        .arg(&script)
        .arg(dir)
        .output()
        .unwrap_or_else(|e| {
            panic!("running python3 {}: {e} (python3 with the mcap package is needed; .ci/run installs it)", script.display())
        });
    assert!(
        output.status.success(),
        "{} {} failed ({}): {}",
        script.display(),
        dir.display(),
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).expect("read_mcap.py prints JSON")
}

#[test]
fn run_and_launch_record_the_same_messages_and_the_python_reader_checks_them() {
    let dir = scratch("foxglove-same");
    let (ran, launched) = (dir.join("run"), dir.join("launch"));
    let scans = 6;
    run(&ran, scans, &[]);
    launch(&launched, scans, &[]);
    let (a, b) = (read_mcap(&ran), read_mcap(&launched));
    assert_eq!(a["channels"], b["channels"], "channels differ");
    assert_eq!(a["counts"], b["counts"], "message counts per scan differ");
    // Every replica's particles at every scan, the same bytes from both.
    assert_eq!(a["clouds"], rows(&ran) as u64);
    assert_eq!(
        a["particle_digests"], b["particle_digests"],
        "the particle clouds differ"
    );
    // Every AUV row of scans.csv had its position checked in the scene.
    assert_eq!(a["scene_auv_positions"], rows(&ran) as u64);
    assert_same_link_counts(&a, &b, scans);
    assert_node_logs(&a, &b, &launched, scans);
    // The same scene, byte for byte, at every scan: the records are the same.
    assert_eq!(
        std::fs::read(ran.join("scans.csv")).unwrap(),
        std::fs::read(launched.join("scans.csv")).unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `/log`: the same events from `run` and `launch`; the nodes' own lines in the launch's
/// alone, from every node of it (read_mcap.py checked each line's stamp, within the run),
/// the source's at its last scan too.
fn assert_node_logs(ran: &Value, launched: &Value, dir: &Path, scans: u64) {
    let (a, b) = (&ran["log"], &launched["log"]);
    assert_eq!(a["events"], b["events"], "the run's events differ");
    assert_eq!(
        a["events_digest"], b["events_digest"],
        "the run's events differ"
    );
    assert_eq!(
        a["node_lines"],
        serde_json::json!({}),
        "node lines from run"
    );
    let fleet = rows(dir) as u64 / scans;
    let mut nodes: Vec<String> = ["source", "world", "channel", "recorder"]
        .map(String::from)
        .to_vec();
    nodes.extend((0..fleet).map(|i| format!("auv-{i}")));
    for node in &nodes {
        let lines = b["node_lines"][node].as_u64().unwrap_or(0);
        assert!(lines > 0, "no /log lines of {node}: {b}");
    }
    let source_scans: Vec<u64> = b["node_scans"]["source"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    assert!(
        source_scans.contains(&scans),
        "the source's end of the schedule is not at scan {scans}: {source_scans:?}"
    );
}

/// One `/link_counts` message per scan in both recordings, the same bytes.
fn assert_same_link_counts(a: &Value, b: &Value, scans: u64) {
    assert_eq!(
        a["link_counts"], scans,
        "one /link_counts message per scan from run"
    );
    assert_eq!(
        a["link_counts_digest"], b["link_counts_digest"],
        "the link counters differ"
    );
}

/// Lossy links (30% drops; as tests/launch.rs's lossy run): the launch's channel counts
/// the same drops at the same scans as the engine, so `/link_counts` is the same.
#[test]
fn under_loss_run_and_launch_record_the_same_link_counters() {
    let dir = scratch("foxglove-lossy");
    let (ran, launched) = (dir.join("run"), dir.join("launch"));
    let scans = 6;
    let args = ["--auvs", "3", "--set", "link.drop_percentage=30"];
    run(&ran, scans, &args);
    launch(&launched, scans, &args);
    let (a, b) = (read_mcap(&ran), read_mcap(&launched));
    assert_same_link_counts(&a, &b, scans);
    assert_eq!(a["counts"], b["counts"], "message counts per scan differ");
    // Some reports were dropped by the loss, every one counted by the end.
    let total = &a["link_counts_last_total"];
    assert!(total["dropped"].as_u64().unwrap() > 0, "{total}");
    assert_eq!(
        total["sent"],
        total["delivered"].as_u64().unwrap() + total["blocked"].as_u64().unwrap()
    );
    let links = std::fs::read_to_string(ran.join("links.csv")).unwrap();
    assert_eq!(
        links,
        std::fs::read_to_string(launched.join("links.csv")).unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn no_mcap_leaves_no_recording_in_run_or_launch() {
    let dir = scratch("foxglove-none");
    let (ran, launched) = (dir.join("run"), dir.join("launch"));
    run(&ran, 3, &["--no-mcap"]);
    launch(&launched, 3, &["--no-mcap"]);
    for d in [&ran, &launched] {
        assert!(
            d.join("scans.csv").exists(),
            "{} has no scans.csv",
            d.display()
        );
        assert!(!d.join("run.mcap").exists(), "{} has run.mcap", d.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The rows of `dir`'s scans.csv: one per AUV and scan.
fn rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("scans.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .count()
}

/// Connects to Foxglove's WebSocket server at `url`, retrying while the fleet comes up.
async fn connect(
    url: &str,
    deadline: Instant,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    loop {
        let mut request = url.into_client_request().unwrap();
        // The server refuses a client that offers none of its subprotocols.
        request
            .headers_mut()
            .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        match tokio_tungstenite::connect_async(request).await {
            Ok((ws, _)) => return ws,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => panic!("connecting to {url}: {e}"),
        }
    }
}

#[test]
fn the_live_view_serves_the_scene_with_every_auv() {
    let dir = scratch("foxglove-live");
    let port = free_port();
    let at = format!("127.0.0.1:{port}");
    // 60 s scans at warp 60: a scan a second, time to subscribe before the end.
    let child = spawn_launch(
        &dir.join("out"),
        12,
        &["--realtime", "--warp", "60", "--live", &at],
    );
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (ids, clock_ns) = runtime.block_on(async {
        let deadline = Instant::now() + Duration::from_secs(90);
        let mut ws = connect(&format!("ws://{at}"), deadline).await;
        let mut subscribed = false;
        // The clock and the data travel on separate queues of the server, so a scan's Time
        // may come before or after its scene: pair them by time.
        let mut ids: Option<Vec<String>> = None;
        let (mut scene_times, mut clocks) = (Vec::new(), Vec::new());
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            let message = tokio::time::timeout(remaining, ws.next())
                .await
                .expect("no scene from the live view in time")
                .expect("the live view closed before a scene")
                .expect("reading the live view");
            match message {
                Message::Text(text) => {
                    let body: Value = serde_json::from_str(&text).unwrap();
                    if body["op"] == "serverInfo" {
                        let capabilities = body["capabilities"].as_array().unwrap();
                        assert!(
                            capabilities.iter().any(|c| c == "time"),
                            "the live view does not serve its clock: {body}"
                        );
                    }
                    if body["op"] != "advertise" || subscribed {
                        continue;
                    }
                    let Some(scene) = body["channels"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .find(|c| c["topic"] == "/scene")
                    else {
                        continue;
                    };
                    assert_eq!(scene["schemaName"], "foxglove.SceneUpdate");
                    let subscribe = serde_json::json!({
                        "op": "subscribe",
                        "subscriptions": [{"id": 7, "channelId": scene["id"]}],
                    });
                    ws.send(Message::text(subscribe.to_string())).await.unwrap();
                    subscribed = true;
                }
                // Message data: opcode 1, subscription id (u32), log time (u64), payload.
                Message::Binary(bytes) if bytes.first() == Some(&1) && bytes.len() > 13 => {
                    assert_eq!(u32::from_le_bytes(bytes[1..5].try_into().unwrap()), 7);
                    let log_time = u64::from_le_bytes(bytes[5..13].try_into().unwrap());
                    let update = SceneUpdate::decode(&bytes[13..]).expect("a SceneUpdate");
                    ids.get_or_insert_with(|| {
                        update.entities.iter().map(|e| e.id.clone()).collect()
                    });
                    scene_times.push(log_time);
                }
                // Time: opcode 2, the server's clock (u64 ns), sent with each scan: the
                // simulated time its messages are stamped with.
                Message::Binary(bytes) if bytes.first() == Some(&2) && bytes.len() == 9 => {
                    clocks.push(u64::from_le_bytes(bytes[1..9].try_into().unwrap()));
                }
                _ => {}
            }
            if let (Some(found), Some(&clock)) =
                (&ids, clocks.iter().find(|c| scene_times.contains(c)))
            {
                break (found.clone(), clock);
            }
        }
    });
    let output = wait_with_timeout(child, "auvnet launch --live");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "launch --live failed: {stderr}");
    let fleet = rows(&dir.join("out")) / 12;
    assert!(fleet >= 2, "{fleet} AUVs");
    for auv in 0..fleet {
        let id = format!("auv{auv}");
        assert!(ids.contains(&id), "{id} not in {ids:?}");
    }
    assert!(ids.iter().any(|id| id == "source"), "no source in {ids:?}");
    // Simulated time: a whole number of the scenario's 60 s scans, not the wall clock.
    assert_eq!(clock_ns % 60_000_000_000, 0, "clock at {clock_ns} ns");
    assert!(
        stderr.contains(&format!("ws://{at}")),
        "launch did not say where to connect: {stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--live` at an address in use fails before any node starts, naming the address; under
/// `--secure` it is refused without `--live-plaintext` (the view is plain WebSocket).
#[test]
fn live_refuses_an_address_in_use_and_a_secure_launch_without_the_plaintext_flag() {
    let dir = scratch("foxglove-live-errors");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let at = taken.local_addr().unwrap().to_string();
    let output = wait_with_timeout(
        spawn_launch(&dir.join("taken"), 3, &["--live", &at]),
        "auvnet launch --live (in use)",
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "launch at a taken address succeeded"
    );
    assert!(
        stderr.contains(&format!("--live {at}: the address is already in use")),
        "{stderr}"
    );
    let output = wait_with_timeout(
        spawn_launch(
            &dir.join("secure"),
            3,
            &["--live", "127.0.0.1:0", "--secure", dir.to_str().unwrap()],
        ),
        "auvnet launch --live --secure",
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "--live --secure succeeded");
    assert!(stderr.contains("add --live-plaintext"), "{stderr}");
    drop(taken);
    let _ = std::fs::remove_dir_all(&dir);
}
