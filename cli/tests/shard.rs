//! `auvnet sweep --shard I/N` and `auvnet sweep-merge`: a sweep split in parts and joined
//! again is the unsplit sweep, byte for byte; parts that do not make one sweep are refused.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../launch/scenarios/collab13.toml")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("auvnet-shard-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A small sweep with everything a run list can hold: two strategies, two seeds, the
/// target-absent twins, two --vary points (the base scenario among them) and an extra
/// threshold and rule.
fn sweep(extra: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_auvnet"))
        .arg("sweep")
        .arg(scenario())
        .args(["--set", "scans=12", "--set", "filter.particles=2000"])
        .args(["--set", "planner.planning_particles=200"])
        .args(["--runs", "2", "--seed", "5", "--strategies", "cnet,ncnet"])
        .args(["--absent", "--thresholds", "0.9", "--rules", "sustained:2"])
        .args(["--vary", "link.drop_percentage=0,100"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn merge(shards: &[&Path], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_auvnet"))
        .arg("sweep-merge")
        .args(shards)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn ok(output: &Output) {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

fn refused(output: &Output, says: &str) {
    assert!(!output.status.success(), "accepted, expected: {says}");
    let message = String::from_utf8_lossy(&output.stderr);
    assert!(message.contains(says), "expected {says:?} in: {message}");
}

#[test]
fn a_sweep_split_in_three_and_merged_is_the_unsplit_sweep_byte_for_byte() {
    let root = scratch("three");
    let whole = root.join("whole");
    ok(&sweep(&[], &whole));
    let parts: Vec<PathBuf> = (0..3).map(|i| root.join(format!("part{i}"))).collect();
    for (i, dir) in parts.iter().enumerate() {
        ok(&sweep(&["--shard", &format!("{i}/3")], dir));
        assert!(dir.join("shard.json").is_file());
        assert!(!dir.join("sweep.json").exists(), "a part is not a sweep");
    }
    let merged = root.join("merged");
    // In any order.
    ok(&merge(&[&parts[2], &parts[0], &parts[1]], &merged));

    let runs = std::fs::read_to_string(whole.join("runs.csv")).unwrap();
    // 2 points x 2 strategies x 2 seeds x (run, twin), each under 3 judgements.
    assert_eq!(runs.lines().count(), 1 + 2 * 2 * 2 * 2 * 3);
    for file in ["sweep.json", "runs.csv"] {
        let a = std::fs::read(whole.join(file)).unwrap();
        let b = std::fs::read(merged.join(file)).unwrap();
        assert!(
            a == b,
            "{file} of the merged sweep differs from the unsplit one"
        );
    }
    let mut figures = 0;
    for entry in std::fs::read_dir(&whole).unwrap() {
        let name = entry.unwrap().file_name();
        if Path::new(&name).extension().is_some_and(|e| e == "png") {
            figures += 1;
            let bytes = std::fs::read(merged.join(&name)).unwrap();
            assert!(bytes.starts_with(b"\x89PNG"), "{name:?}");
        }
    }
    assert!(figures >= 5, "{figures} figures");
    let timing: serde_json::Value =
        serde_json::from_slice(&std::fs::read(merged.join("timing.json")).unwrap()).unwrap();
    assert_eq!(timing["shards"].as_array().unwrap().len(), 3);

    // A missing part, a part twice, and a part of another sweep are refused.
    let bad = root.join("bad");
    refused(&merge(&[&parts[0], &parts[2]], &bad), "part 1/3");
    refused(
        &merge(&[&parts[0], &parts[1], &parts[1], &parts[2]], &bad),
        "given twice",
    );
    let other = root.join("other");
    ok(&sweep(
        &["--shard", "1/3", "--set", "filter.particles=1000"],
        &other,
    ));
    refused(
        &merge(&[&parts[0], &other, &parts[2]], &bad),
        "another sweep",
    );
    let split_other_way = root.join("two");
    ok(&sweep(&["--shard", "1/2"], &split_other_way));
    refused(
        &merge(&[&parts[0], &split_other_way, &parts[2]], &bad),
        "split two ways",
    );
    assert!(!bad.exists(), "a refused merge writes nothing");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_part_out_of_range_is_refused() {
    let out = scratch("range");
    for (shard, says) in [
        ("3/3", "I < N"),
        ("0/0", "at least 1"),
        ("1", "expected I/N"),
    ] {
        refused(&sweep(&["--shard", shard], &out), says);
    }
    assert!(!out.exists());
}
