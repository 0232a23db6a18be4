//! Multi-process tests of the acoustic modem path: `auvnet launch --modem` (the emulator,
//! `auvnet modem-sim`, and one `auvnet-modem` bridge per AUV in place of the channel)
//! against the in-process `auvnet run --set link.encoding=compact`. Every launch runs on
//! loopback with a hard timeout, so a wedged node fails the test instead of hanging it.

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{auvnet, read_text as read, scenario_path, scratch, wait_with_timeout, HARD_TIMEOUT};

/// Small, fast runs of three AUVs, the compact frame cut to 32 bytes (7 contacts) so that
/// the default clutter makes frames cut contacts.
const SETS: [&str; 6] = [
    "filter.particles=1000",
    "filter.births=200",
    "planner.planning_particles=200",
    "fleet.size=3",
    "link.encoding=compact",
    "link.frame_bytes=32",
];

fn command(verb: &str, out: &Path, scans: u64, sets: &[&str], extra: &[&str]) -> Command {
    let mut cmd = auvnet();
    cmd.arg(verb).arg(scenario_path());
    for set in SETS.iter().chain(sets) {
        cmd.args(["--set", set]);
    }
    cmd.args(["--set", &format!("scans={scans}")])
        .args(["--seed", "3", "--strategy", "cnet", "--out"])
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

/// Runs `cmd` within the hard timeout, killing it (and failing) past it, and fails if it
/// failed.
fn finish(mut cmd: Command, what: &str) -> Output {
    let output = wait_with_timeout(cmd.spawn().unwrap(), what);
    assert!(
        output.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn launch(out: &Path, scans: u64, sets: &[&str], extra: &[&str]) -> Output {
    let mut base = vec!["--timeout-s", "170"];
    if !extra.contains(&"--scan-deadline-ms") {
        base.extend(["--scan-deadline-ms", "3000"]);
    }
    base.extend_from_slice(extra);
    let mut cmd = command("launch", out, scans, sets, &base);
    // The nodes' logs are in DIR/logs; stderr could fill its pipe on a long run.
    cmd.stderr(Stdio::null());
    finish(cmd, &format!("launch {extra:?}"))
}

fn run(out: &Path, scans: u64, sets: &[&str]) {
    finish(command("run", out, scans, sets, &[]), "run");
}

/// links.csv as (from, to) -> column -> value.
fn links(
    dir: &Path,
) -> std::collections::BTreeMap<(u32, u32), std::collections::BTreeMap<String, u64>> {
    let text = read(dir, "links.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    lines
        .map(|line| {
            let values: Vec<u64> = line.split(',').map(|v| v.parse().unwrap()).collect();
            let row = header.iter().cloned().zip(values.iter().copied()).collect();
            ((values[0] as u32, values[1] as u32), row)
        })
        .collect()
}

/// At drop 0, with a deadline every frame meets, the fleet over emulated EvoLogics and
/// WHOI modems (and over the channel) fuses exactly what the in-process run with the
/// compact frame fuses: the same per-scan presence and estimates, and the same contacts
/// cut, link by link (over the channel, the run's very links.csv).
#[test]
fn modem_launches_give_the_records_of_the_compact_run() {
    let dir = scratch("same");
    let scans = 6;
    run(&dir.join("run"), scans, &[]);
    run(&dir.join("full"), scans, &["link.encoding=full"]);
    let expected = links(&dir.join("run"));
    assert!(
        expected.values().map(|r| r["cut_contacts"]).sum::<u64>() > 0,
        "a 32-byte frame cuts contacts"
    );
    assert_ne!(
        read(&dir.join("run"), "scans.csv"),
        read(&dir.join("full"), "scans.csv"),
        "the compact frame changes what the peers fuse"
    );
    for (name, extra) in [
        (
            "evologics",
            &["--modem", "evologics", "--slot-ms", "100"][..],
        ),
        ("whoi", &["--modem", "whoi", "--slot-ms", "100"][..]),
        ("channel", &[][..]),
    ] {
        let out = dir.join(name);
        launch(&out, scans, &[], extra);
        for file in ["scans.csv", "contacts.csv", "summary.json"] {
            assert!(
                read(&out, file) == read(&dir.join("run"), file),
                "{name}: {file} differs from the run's ({})",
                out.display()
            );
        }
        if name == "channel" {
            // The channel's recorder writes the run's links.csv, cut contacts included.
            assert_eq!(read(&out, "links.csv"), read(&dir.join("run"), "links.csv"));
            continue;
        }
        let got = links(&out);
        assert_eq!(got.len(), 6);
        for (link, row) in &got {
            let want = &expected[link];
            assert_eq!(row["sent"], scans, "{name} {link:?}");
            assert_eq!(row["delivered"], want["delivered"], "{name} {link:?}");
            assert_eq!(row["cut_contacts"], want["cut_contacts"], "{name} {link:?}");
            assert_eq!(row["undecodable"] + row["duplicate"] + row["failed"], 0);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// 40% of frames lost on every link in the emulator: the run completes (every AUV fuses
/// every scan at its deadline with what came), and the frames delivered agree with the
/// link model's probability, and with the in-process run's count, within binomial error.
#[test]
fn under_forty_percent_drops_deliveries_agree_with_the_link_model_and_nothing_deadlocks() {
    let dir = scratch("drop");
    let scans = 20;
    let drop = ["link.drop_percentage=40"];
    run(&dir.join("run"), scans, &drop);
    let out = dir.join("launch");
    launch(
        &out,
        scans,
        &drop,
        &[
            "--modem",
            "evologics",
            "--slot-ms",
            "50",
            "--scan-deadline-ms",
            "1200",
        ],
    );
    assert_eq!(
        read(&out, "scans.csv").lines().count(),
        1 + 3 * scans as usize
    );
    let total = |l: &std::collections::BTreeMap<_, std::collections::BTreeMap<String, u64>>,
                 column: &str| l.values().map(|r| r[column]).sum::<u64>();
    let (launched, ran) = (links(&out), links(&dir.join("run")));
    let sent = total(&launched, "sent");
    assert_eq!(sent, 6 * scans, "every frame on the water");
    let n = sent as f64;
    let (mean, sd) = (0.6 * n, (n * 0.6 * 0.4).sqrt());
    let delivered = total(&launched, "delivered") as f64;
    assert!(
        (delivered - mean).abs() <= 3.5 * sd,
        "{delivered} delivered of {n}: expected {mean} +- {sd}"
    );
    let in_process = total(&ran, "delivered") as f64;
    eprintln!(
        "40% drop: {delivered} of {n} frames delivered over the modems, {in_process} in process"
    );
    assert!(
        (delivered - in_process).abs() <= 3.5 * sd * 2f64.sqrt(),
        "{delivered} delivered against the run's {in_process}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Faults in the emulator: the first two frames AUV 1's modem hears reach its bridge with
/// every bit flipped (they do not decode), and AUV 0's modem tells its host the first two
/// frames it hears twice. The run completes and every case is counted where it happened.
#[test]
fn undecodable_and_repeated_frames_are_counted_and_the_run_completes() {
    let dir = scratch("faults");
    let scans = 6;
    let out = dir.join("launch");
    launch(
        &out,
        scans,
        &[],
        &[
            "--modem",
            "evologics",
            "--slot-ms",
            "100",
            "--modem-fault",
            "1:corrupt:2",
            "--modem-fault",
            "0:duplicate:2",
        ],
    );
    assert_eq!(
        read(&out, "scans.csv").lines().count(),
        1 + 3 * scans as usize
    );
    let l = links(&out);
    // Modem 1 hears AUVs 0 and 2: the next two frames it hears, from either.
    let sum =
        |links: &[(u32, u32)], column: &str| -> u64 { links.iter().map(|k| l[k][column]).sum() };
    let into_1 = [(0, 1), (2, 1)];
    assert_eq!(sum(&into_1, "undecodable"), 2);
    assert_eq!(sum(&into_1, "delivered"), 2 * scans - 2);
    assert_eq!(sum(&[(0, 2), (1, 0), (1, 2), (2, 0)], "undecodable"), 0);
    assert_eq!(sum(&[(1, 0), (2, 0)], "duplicate"), 2);
    for row in l.values() {
        assert_eq!(row["sent"], scans);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A line from the modem that its driver throws away (a `$CARXD` whose checksum does not
/// match: the emulator garbles the next two frames AUV 1's Micro-Modem hears) is counted
/// in the run's `modem.csv`, not only seen as a frame sent and never delivered.
#[test]
fn lines_the_driver_drops_reach_modem_csv() {
    let dir = scratch("garble");
    let scans = 6;
    let out = dir.join("launch");
    launch(
        &out,
        scans,
        &[],
        &[
            "--modem",
            "whoi",
            "--slot-ms",
            "100",
            "--modem-fault",
            "1:garble:2",
        ],
    );
    let text = read(&out, "modem.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<std::collections::BTreeMap<&str, u64>> = lines
        .map(|line| {
            let values = line.split(',').map(|v| v.parse().unwrap());
            header.iter().copied().zip(values).collect()
        })
        .collect();
    assert_eq!(rows.len(), 3, "{text}");
    for (auv, row) in rows.iter().enumerate() {
        assert_eq!(row["auv"], auv as u64);
        assert!(row["connects"] >= 1, "{text}");
        let garbled = if auv == 1 { 2 } else { 0 };
        assert_eq!(row["bad_checksum"], garbled, "AUV {auv}: {text}");
    }
    let l = links(&out);
    let into_1 = |column: &str| l[&(0, 1)][column] + l[&(2, 1)][column];
    assert_eq!(into_1("delivered") + into_1("late"), 2 * scans - 2);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Modems that refuse sends: AUV 0's answers its next two sends with an error
/// (EvoLogics `ERROR`, WHOI `$CAERR`), AUV 1's its next one as busy (EvoLogics `BUSY`; a
/// busy Micro-Modem says nothing, and its host writes the command again), both after
/// taking their settings at start. The run completes; each refused frame is counted
/// failed on every link of its sender, and nothing else is lost (a frame resent too late
/// for its receiver is dropped there, counted late).
#[test]
fn sends_refused_with_error_or_busy_are_counted_failed_and_the_run_completes() {
    let dir = scratch("refused");
    let scans = 6;
    for protocol in ["evologics", "whoi"] {
        let out = dir.join(protocol);
        launch(
            &out,
            scans,
            &[],
            &[
                "--modem",
                protocol,
                "--slot-ms",
                "100",
                "--modem-fault",
                "0:send-error:2",
                "--modem-fault",
                "1:send-busy:1",
            ],
        );
        assert_eq!(
            read(&out, "scans.csv").lines().count(),
            1 + 3 * scans as usize,
            "{protocol}"
        );
        // A WHOI host resends what a busy modem ignored: nothing refused for AUV 1.
        let busy_refused = if protocol == "evologics" { 1 } else { 0 };
        let refused = [2, busy_refused, 0];
        for ((from, to), row) in &links(&out) {
            let failed = refused[*from as usize];
            assert_eq!(row["failed"], failed, "{protocol} {from}->{to}");
            assert_eq!(row["sent"], scans - failed, "{protocol} {from}->{to}");
            // A frame a resend made later than its receiver's next report is dropped at
            // the receiving bridge as late (replay depth 0), not lost.
            assert_eq!(
                row["delivered"] + row["late"],
                row["sent"],
                "{protocol} {from}->{to}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The number after `name: ` in the AUV's closing report (its log's `stopped` line).
fn reported(log: &str, name: &str) -> u64 {
    let line = log
        .lines()
        .rev()
        .find(|l| l.contains("stopped"))
        .unwrap_or_else(|| panic!("no closing report in {log}"));
    let at = line.find(&format!("{name}: ")).expect(name) + name.len() + 2;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{name} in {line}"))
}

/// Frames later than their scan with no replay: the scenario has no `link.acoustic`, so
/// the AUVs' replay depth is 0, and with 1 s TDMA slots against a 600 ms update deadline
/// (half the 1.2 s scan deadline) AUVs 1 and 2's frames come after their scan was fused.
/// None is folded in; the run completes. A frame of a scan before the receiving AUV's
/// latest report is dropped at its bridge (`late` in links.csv); one of the scan the AUV
/// has just fused reaches the AUV, which refuses it (`late_refused`).
#[test]
fn late_frames_with_no_replay_depth_are_refused_and_counted() {
    let dir = scratch("late");
    let scans = 6;
    let out = dir.join("launch");
    launch(
        &out,
        scans,
        &[],
        &[
            "--modem",
            "evologics",
            "--slot-ms",
            "1000",
            "--scan-deadline-ms",
            "1200",
        ],
    );
    assert_eq!(
        read(&out, "scans.csv").lines().count(),
        1 + 3 * scans as usize
    );
    let l = links(&out);
    let mut refused = 0;
    let mut dropped = 0;
    for ((from, to), row) in &l {
        assert!(
            row["delivered"] + row["late"] <= row["sent"],
            "{from}->{to}: {row:?}"
        );
        dropped += row["late"];
    }
    for auv in 0..3u32 {
        let log = read(&out.join("logs"), &format!("auv-{auv}.log"));
        assert_eq!(
            reported(&log, "replayed"),
            0,
            "AUV {auv}: depth 0 replays nothing"
        );
        let late = reported(&log, "late_refused");
        let delivered: u64 = (0..3)
            .filter(|&from| from != auv)
            .map(|from| l[&(from, auv)]["delivered"])
            .sum();
        assert!(late <= delivered, "AUV {auv}: {late} late of {delivered}");
        refused += late;
    }
    eprintln!("late frames dropped at the bridges: {dropped}, refused by the AUVs: {refused}");
    assert!(
        dropped + refused >= scans,
        "AUV 2's frames, 2 s after its report, are all late"
    );
    assert!(
        dropped > 0,
        "AUV 2's frames come after the next report: dropped at the bridge"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The emulator killed mid-run and started again on the same ports: the bridges lose their
/// modems, count the frames that could not go, reconnect with backoff, and the run
/// completes with every scan of every AUV (those in between fused as under loss).
#[test]
fn the_emulator_killed_and_restarted_mid_run_costs_frames_not_the_run() {
    let dir = scratch("restart");
    let scans = 20;
    let port = {
        // Three consecutive free ports on loopback.
        let mut base = 0;
        for _ in 0..64 {
            let first = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let p = first.local_addr().unwrap().port();
            let rest = (1..3).all(|i| {
                p.checked_add(i)
                    .is_some_and(|q| std::net::TcpListener::bind(("127.0.0.1", q)).is_ok())
            });
            if rest {
                base = p;
                break;
            }
        }
        assert_ne!(base, 0, "three consecutive free ports");
        base
    };
    let sim = |log: &str| {
        let mut cmd = auvnet();
        cmd.arg("modem-sim").arg(scenario_path());
        for set in SETS {
            cmd.args(["--set", set]);
        }
        cmd.args([
            "--protocol",
            "evologics",
            "--listen",
            &format!("127.0.0.1:{port}"),
        ])
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(dir.join(log)).unwrap())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
    };
    let wait_listening = |log: &str| {
        let started = Instant::now();
        while read(&dir, log).lines().count() < 3 {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "{log}: not listening"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let mut first = sim("sim1.log");
    wait_listening("sim1.log");
    let out = dir.join("launch");
    let mut cmd = command(
        "launch",
        &out,
        scans,
        &[],
        &[
            "--timeout-s",
            "170",
            "--scan-deadline-ms",
            "800",
            "--modem",
            "evologics",
            "--modem-at",
            &format!("127.0.0.1:{port}"),
            "--slot-ms",
            "50",
        ],
    );
    cmd.stderr(Stdio::null());
    let mut launch = cmd.spawn().unwrap();
    // Kill it once the fleet is a few scans in, and bring it back a second later.
    let up = |dir: &Path| {
        std::fs::read_to_string(dir.join("logs/source.log"))
            .unwrap_or_default()
            .contains("every node is up")
    };
    let started = Instant::now();
    while !up(&out) {
        assert!(
            started.elapsed() < HARD_TIMEOUT,
            "the fleet never got going"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(700));
    first.kill().unwrap();
    first.wait().unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let mut second = sim("sim2.log");
    wait_listening("sim2.log");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = launch.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > HARD_TIMEOUT {
            let _ = launch.kill();
            let _ = second.kill();
            panic!("launch still running after {HARD_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let _ = second.kill();
    let _ = second.wait();
    assert!(
        status.success(),
        "the launch failed; logs in {}",
        out.display()
    );
    assert_eq!(
        read(&out, "scans.csv").lines().count(),
        1 + 3 * scans as usize
    );
    let l = links(&out);
    let total = |column: &str| l.values().map(|r| r[column]).sum::<u64>();
    eprintln!(
        "emulator restarted: sent {}, failed {}, delivered {} of {} reports",
        total("sent"),
        total("failed"),
        total("delivered"),
        6 * scans
    );
    assert!(total("failed") > 0, "frames sent while the modem was gone");
    // Every report is accounted for, on the water or failed, and at drop 0 whatever went
    // on the water arrived: before the kill and after the restart alike.
    assert_eq!(total("sent") + total("failed"), 6 * scans);
    assert_eq!(total("delivered"), total("sent"));
    assert!(total("sent") > 6 * 3, "frames went again after the restart");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The UDP driver across hosts: `tests/netns.sh --modem udp` puts the source, world and
/// recorder in one network namespace and the AUVs, each with its `auvnet-modem` bridge on
/// the UDP driver, in another, joined by a veth pair, with no channel node. At drop 0 it
/// must give the records of the in-process compact run, every frame counted sent and
/// delivered. Skips (saying so) where the namespaces cannot be made (the script exits 77).
#[test]
fn a_udp_fleet_split_over_two_network_namespaces_gives_the_compact_run() {
    let dir = scratch("netns-udp");
    let scans = 5;
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_auvnet")).parent().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/netns.sh");
    let out = dir.join("out");
    let mut cmd = Command::new("bash");
    cmd.arg(&script)
        .arg(bin_dir)
        .arg(&out)
        .arg(scenario_path())
        .args(["--modem", "udp", "--slot-ms", "100"]);
    for set in SETS {
        cmd.args(["--set", set]);
    }
    cmd.args(["--set", &format!("scans={scans}")])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > HARD_TIMEOUT {
            let _ = child.kill();
            panic!("netns.sh: still running after {HARD_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let output = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&output.stderr);
    if output.status.code() == Some(77) {
        eprintln!("{log}the UDP fleet over two namespaces was not tested");
        return;
    }
    assert!(output.status.success(), "netns.sh --modem udp: {log}");
    // The same sets and the script's seed, in process.
    let ran = dir.join("run");
    let mut run = auvnet();
    run.arg("run").arg(scenario_path());
    for set in SETS {
        run.args(["--set", set]);
    }
    run.args(["--set", &format!("scans={scans}")])
        .args(["--seed", "1", "--strategy", "cnet", "--out"])
        .arg(&ran)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    finish(run, "run");
    for file in ["scans.csv", "contacts.csv", "summary.json"] {
        assert!(
            read(&out, file) == read(&ran, file),
            "{file} differs from the run's ({})",
            out.display()
        );
    }
    let (got, want) = (links(&out), links(&ran));
    assert_eq!(got.len(), 6);
    for (link, row) in &got {
        assert_eq!(row["sent"], scans, "{link:?}");
        assert_eq!(row["delivered"], scans, "{link:?}");
        assert_eq!(row["cut_contacts"], want[link]["cut_contacts"], "{link:?}");
        assert_eq!(row["undecodable"] + row["duplicate"] + row["failed"], 0);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
