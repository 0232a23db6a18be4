//! End-to-end runs of the `auvnet` binary on the default scenario, shortened.

use std::path::{Path, PathBuf};
use std::process::Command;

fn auvnet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_auvnet"))
}

fn scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/scenarios/collab13.toml")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("auvnet-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A short, light version of the default scenario.
const SHORT: [&str; 6] = [
    "--set",
    "scans=12",
    "--set",
    "filter.particles=2000",
    "--set",
    "planner.planning_particles=200",
];

#[test]
fn run_writes_the_summary_the_records_and_the_figures() {
    let out = scratch("run");
    let status = auvnet()
        .arg("run")
        .arg(scenario())
        .args(SHORT)
        .args(["--strategy", "cnet", "--seed", "3", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for key in [
        "strategy",
        "seed",
        "declared_scan",
        "final_presence",
        "position_error_after_declaration_m",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["strategy"], "cnet");
    assert_eq!(summary["seed"], 3);
    let scans = std::fs::read_to_string(out.join("scans.csv")).unwrap();
    let header = scans.lines().next().unwrap();
    assert!(header.starts_with(
        "scan,auv,presence,est_x,est_y,auv_x,auv_y,auv_heading,target_present,true_x,true_y"
    ));
    assert_eq!(
        scans.lines().count(),
        1 + 12 * 2,
        "one row per scan per AUV"
    );
    for figure in ["presence.png", "trajectories.png", "posterior_k001.png"] {
        let bytes = std::fs::read(out.join(figure)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 5000,
            "{figure}"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `--vary`: a point per value, each with the statistics of every strategy and the replica
/// divergence; a perfect network has none, a network that drops everything does; the base
/// scenario (drop 0) is one of the points and its runs are reused for `strategies`.
#[test]
fn sweep_vary_writes_a_point_per_value_with_the_replica_divergence() {
    let out = scratch("sweep-vary");
    let output = auvnet()
        .arg("sweep")
        .arg(scenario())
        .args(SHORT)
        .args(["--runs", "2", "--strategies", "cnet", "--thresholds", "0.9"])
        .args(["--vary", "link.drop_percentage=0,100", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let sweep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    let points = sweep["points"].as_array().unwrap();
    assert_eq!(points.len(), 2);
    assert_eq!(points[0]["key"], "link.drop_percentage");
    assert_eq!(points[0]["value"], 0.0);
    assert_eq!(points[1]["value"], 100.0);
    let divergence = |p: &serde_json::Value| {
        p["strategies"]["cnet"]["replica_divergence_median"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(divergence(&points[0]), 0.0);
    assert!(divergence(&points[1]) > 0.0);
    assert_eq!(sweep["strategies"], points[0]["strategies"]);
    assert!(points[1]["by_threshold"]["0.9"]["cnet"].is_object());
    for figure in [
        "vary_declared_scan.png",
        "vary_position_error.png",
        "vary_divergence.png",
        "vary_declared_scan_q0.9.png",
    ] {
        assert!(out.join(figure).exists(), "{figure}");
    }
    let runs = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    assert!(runs.starts_with("varied,"));
    assert!(runs
        .lines()
        .skip(1)
        .all(|l| l.starts_with("0,") || l.starts_with("100,")));
    let bad = auvnet()
        .arg("sweep")
        .arg(scenario())
        .args(["--runs", "1", "--vary", "link.drop_percentage=150", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let message = String::from_utf8_lossy(&bad.stderr);
    assert!(message.contains("link.drop_percentage"), "{message}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn sweep_writes_sweep_json_with_every_strategy() {
    let out = scratch("sweep");
    let output = auvnet()
        .arg("sweep")
        .arg(scenario())
        .args(SHORT)
        .args(["--runs", "2", "--strategies", "cmnet,ncnet", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let sweep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(sweep["runs"], 2);
    for strategy in ["cmnet", "ncnet"] {
        let stats = &sweep["strategies"][strategy];
        for key in [
            "declared_fraction",
            "declared_scan_median",
            "declared_scan_q1",
            "declared_scan_q3",
            "position_error_median_m",
        ] {
            assert!(stats.get(key).is_some(), "{strategy} lacks {key}");
        }
    }
    let table = String::from_utf8_lossy(&output.stdout);
    assert!(
        table.contains("cmnet") && table.contains("ncnet"),
        "{table}"
    );
    assert!(out.join("declared_fraction.png").exists());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_bad_scenario_setting_fails_at_start_with_the_path_and_the_field() {
    let output = auvnet()
        .arg("run")
        .arg(scenario())
        .args(["--set", "target.survival_probability=2", "--out"])
        .arg(scratch("bad"))
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("collab13.toml"), "{stderr}");
    assert!(
        stderr.contains("target.survival_probability: must be a probability in [0, 1], got 2"),
        "{stderr}"
    );
}

#[test]
fn benchmarks_print_the_keys_scripts_read() {
    let run = |args: &[&str]| -> serde_json::Value {
        let output = auvnet().args(args).output().unwrap();
        assert!(
            output.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        serde_json::from_slice(&output.stdout).unwrap()
    };
    // 3,000 particles: three chunks, which 2 threads share unevenly.
    let filter_on = |threads: &str| {
        run(&[
            "bench",
            "filter",
            "--particles",
            "3000",
            "--births",
            "100",
            "--scans",
            "60",
            "--repeat",
            "1",
            "--threads",
            threads,
        ])
    };
    let filter = filter_on("1");
    let threaded = filter_on("2");
    assert_eq!(threaded["threads"], 2);
    for key in ["pos_rmse_last50_m", "presence_mean_last50", "declared_scan"] {
        assert_eq!(filter[key], threaded[key], "{key} with 2 threads");
    }
    for key in [
        "particle_scans_per_s",
        "pos_rmse_last50_m",
        "presence_mean_last50",
        "particles",
        "births",
        "scans",
        "threads",
    ] {
        assert!(filter.get(key).is_some(), "bench filter lacks {key}");
    }
    assert!(
        filter["pos_rmse_last50_m"].as_f64().unwrap() < 50.0,
        "{filter}"
    );
    let planner = run(&[
        "bench",
        "planner",
        "--particles",
        "2000",
        "--planning-particles",
        "100",
        "--repeat",
        "2",
        "--warmup-scans",
        "2",
    ]);
    assert!(planner["decision_ms"].as_f64().unwrap() > 0.0);
}

#[test]
fn pdmap_writes_png_and_csv() {
    let out = scratch("pdmap");
    let png = out.join("map.png");
    let status = auvnet()
        .arg("pdmap")
        .arg(scenario())
        .args([
            "--receiver",
            "6500,6500",
            "--heading",
            "180",
            "--track",
            "--out",
        ])
        .arg(&png)
        .status()
        .unwrap();
    assert!(status.success());
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let csv = std::fs::read_to_string(out.join("map.csv")).unwrap();
    assert!(csv.starts_with("x_m,y_m,pd\n"));
    let _ = std::fs::remove_dir_all(&out);
}

/// Every scenario value that used to abort the process on an allocation it could not make,
/// saturate an integer or panic on a duration is refused at start, naming its field, and
/// nothing is written.
#[test]
fn absurd_scenario_values_are_refused_naming_their_field() {
    let out = scratch("absurd");
    for (args, field) in [
        (
            vec!["--set", "filter.particles=1000000000000"],
            "filter.particles",
        ),
        (
            vec!["--set", "filter.births=1000000000000"],
            "filter.births",
        ),
        (
            vec!["--set", "planner.planning_particles=1000000000000"],
            "planner.planning_particles",
        ),
        (
            vec!["--set", "planner.cnet_horizon_scans=1000000000"],
            "planner.cnet_horizon_scans",
        ),
        (vec!["--auvs", "1000000000"], "fleet.size"),
        (
            vec!["--set", "sensor.clutter.mean_count=1e12"],
            "sensor.clutter.mean_count",
        ),
        (vec!["--set", "scans=9223372036854775807"], "scans"),
        (
            vec!["--set", "planner.heading_changes_deg=[1e-300]"],
            "planner.heading_changes_deg[0]",
        ),
        (vec!["--set", "area.x_max_m=1e300"], "area.x_max_m"),
        (vec!["--set", "area.y_max_m=1e9"], "area.y_max_m"),
        // Declaration rules no run can meet.
        (
            vec!["--set", "declaration.threshold=1.0"],
            "declaration.threshold",
        ),
        (
            vec!["--set", "scans=5", "--set", "declaration.scans=6"],
            "declaration.scans",
        ),
    ] {
        let output = auvnet()
            .arg("run")
            .arg(scenario())
            .args(&args)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} was accepted");
        assert!(
            stderr.contains(field) && stderr.contains("collab13.toml"),
            "{args:?}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}

/// The paper's rule at a threshold below q_0 = 0.5, so that some twins declare within a
/// short run.
const LOW_THRESHOLD: [&str; 6] = [
    "--set",
    "declaration.rule=first",
    "--set",
    "declaration.scans=1",
    "--set",
    "declaration.threshold=0.4",
];

/// With no target and fixed seeds, the false declarations `sweep --absent` reports equal a
/// count made directly from each twin run's scans.csv (the first scan at which any replica's
/// presence is above the threshold).
#[test]
fn false_declarations_of_a_sweep_equal_a_direct_count_from_the_records() {
    let out = scratch("absent-sweep");
    let seeds = 6u64;
    let status = auvnet()
        .arg("sweep")
        .arg(scenario())
        .args(SHORT)
        .args(LOW_THRESHOLD)
        .args(["--runs", &seeds.to_string(), "--strategies", "ncnet,cnet"])
        .args(["--absent", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let sweep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("sweep.json")).unwrap()).unwrap();
    // The twin: the same scenario with no appearance, hence no target.
    let text = std::fs::read_to_string(scenario()).unwrap();
    let absent: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("appears_at_scan"))
        .collect::<Vec<_>>()
        .join("\n");
    let twin = out.join("twin.toml");
    std::fs::write(&twin, absent).unwrap();
    let threshold = sweep["declaration"]["threshold"].as_f64().unwrap();
    let mut total = 0;
    for strategy in ["ncnet", "cnet"] {
        let mut declared = 0;
        for seed in 1..=seeds {
            let run = out.join(format!("{strategy}-{seed}"));
            let status = auvnet()
                .arg("run")
                .arg(&twin)
                .args(SHORT)
                .args(LOW_THRESHOLD)
                .args(["--strategy", strategy, "--seed", &seed.to_string(), "--out"])
                .arg(&run)
                .status()
                .unwrap();
            assert!(status.success());
            let scans = std::fs::read_to_string(run.join("scans.csv")).unwrap();
            let mut lines = scans.lines();
            let header: Vec<&str> = lines.next().unwrap().split(',').collect();
            let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
            let (presence, present) = (column("presence"), column("target_present"));
            let any_above = lines.any(|l| {
                let fields: Vec<&str> = l.split(',').collect();
                assert_eq!(fields[present], "0", "the twin has no target");
                fields[presence].parse::<f64>().unwrap() > threshold
            });
            declared += u64::from(any_above);
        }
        let reported = sweep["strategies"][strategy]["false_declaration_fraction"]
            .as_f64()
            .unwrap();
        assert_eq!(
            (reported * seeds as f64).round() as u64,
            declared,
            "{strategy}: sweep {reported} of {seeds}, counted {declared}"
        );
        total += declared;
    }
    // Below q_0 = 0.5, clutter keeps some twins over the threshold: both outcomes occur.
    assert!(
        total > 0 && total < 2 * seeds,
        "{total} of {} twins declared: the check would be empty",
        2 * seeds
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// `--set link.encoding=compact`: every report crosses as the compact modem frame; a
/// 32-byte frame holds 7 contacts, so with the default clutter contacts are cut and
/// links.csv says how many; the peers' replicas fuse less than at full precision. A frame
/// that cannot hold the header is refused, naming the setting.
#[test]
fn run_with_the_compact_frame_counts_cut_contacts_and_refuses_a_frame_too_small() {
    let run = |name: &str, sets: &[&str]| {
        let out = scratch(name);
        let mut command = auvnet();
        command.arg("run").arg(scenario()).args(SHORT);
        for set in sets {
            command.args(["--set", set]);
        }
        let output = command
            .args(["--strategy", "ncnet", "--seed", "5", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        (out, output)
    };
    let (full, status) = run("full", &[]);
    assert!(status.status.success());
    let (compact, status) = run("compact", &["link.encoding=compact", "link.frame_bytes=32"]);
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let links = std::fs::read_to_string(compact.join("links.csv")).unwrap();
    let mut rows = links.lines();
    assert!(rows.next().unwrap().ends_with(",cut_contacts"));
    let cut: u64 = rows
        .map(|row| row.rsplit(',').next().unwrap().parse::<u64>().unwrap())
        .sum();
    assert!(cut > 0, "{links}");
    let plain = std::fs::read_to_string(full.join("links.csv")).unwrap();
    assert!(!plain.contains("cut_contacts"));
    let scans = |dir: &Path| std::fs::read_to_string(dir.join("scans.csv")).unwrap();
    assert_ne!(scans(&full), scans(&compact));

    let (tiny, refused) = run("tiny", &["link.encoding=compact", "link.frame_bytes=7"]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("link.frame_bytes"), "{stderr}");
    for dir in [full, compact, tiny] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// `auvnet bench modem`: one JSON object with every driver's throughput and latency on
/// loopback and the bridge core's cost per frame; a sweep takes the compact frame too.
#[test]
fn bench_modem_reports_every_driver_and_a_sweep_takes_the_compact_frame() {
    let output = auvnet()
        .args([
            "bench",
            "modem",
            "--frames",
            "200",
            "--latency-frames",
            "20",
        ])
        .args(["--bridge-frames", "1000"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let bench: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let drivers = bench["drivers"]["results"].as_array().unwrap();
    let names: Vec<&str> = drivers
        .iter()
        .map(|d| d["protocol"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["evologics", "whoi", "udp"]);
    for d in drivers {
        assert_eq!(d["received"], 200, "{d}");
        assert!(d["frames_per_second"].as_f64().unwrap() > 0.0);
        assert!(d["latency"]["p50_us"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(bench["bridge_core"]["frames"], 1000);
    assert_eq!(bench["bridge_core"]["contacts"], 17);

    let out = scratch("sweep-compact");
    let status = auvnet()
        .arg("sweep")
        .arg(scenario())
        .args(SHORT)
        .args([
            "--set",
            "link.encoding=compact",
            "--set",
            "link.frame_bytes=32",
        ])
        .args(["--runs", "2", "--strategies", "ncnet", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    assert!(out.join("sweep.json").is_file());
    let _ = std::fs::remove_dir_all(&out);
}

/// Flags that contradict each other are refused at start, naming the one at fault, before
/// anything runs or is written.
#[test]
fn contradictory_flags_are_refused_naming_them() {
    let out = scratch("contradictory");
    for (args, says) in [
        (
            vec!["sweep", "--runs", "1", "--strategies", "cnet,cmnet,cmnet"],
            "--strategies: cmnet is given twice (at positions 2 and 3)",
        ),
        (
            vec!["launch", "--modem", "udp", "--modem-fault", "0:error:1"],
            "--modem-fault 0:error:1: --modem udp has no emulator",
        ),
    ] {
        let output = auvnet()
            .arg(args[0])
            .arg(scenario())
            .args(&args[1..])
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} was accepted");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}
