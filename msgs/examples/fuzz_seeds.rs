//! Writes the seed corpora of the `wire` and `compact` fuzz targets (`fuzz/corpus/`): one
//! valid message of every kind, and compact frames of a few reports, so that mutation
//! starts from the real formats. `cargo run -p auvnet-msgs --example fuzz_seeds -- fuzz/corpus`

use std::path::PathBuf;

use auvnet_msgs::compact::{Layout, Region, EVOLOGICS_SENDIM_BYTES, WHOI_FRAME_BYTES};
use auvnet_msgs::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or("usage: fuzz_seeds CORPUS_DIR")?,
    );
    let header = |sender: NodeName, scan| Header {
        run: RunId::new("seed").expect("a valid run id"),
        sender,
        seq: scan,
        scan,
        sim_time_s: scan as f64 * 60.0,
    };
    let pose = Pose {
        position: Position {
            x_m: 4000.0,
            y_m: 2500.0,
        },
        heading_rad: 1.0,
    };
    let contacts = vec![
        Contact {
            range_m: 5200.0,
            bearing_rad: 0.7,
        },
        Contact {
            range_m: 9100.0,
            bearing_rad: 2.9,
        },
    ];
    let report = ContactReport {
        scan: 7,
        auv: 1,
        pose,
        contacts: contacts.clone(),
    };
    let bodies: Vec<(NodeName, Body)> = vec![
        (NodeName::source(), Ping::default().into()),
        (
            NodeName::auv(1),
            Nav {
                auv: 1,
                pose,
                speed_mps: 2.0,
            }
            .into(),
        ),
        (
            NodeName::world(),
            Contacts {
                auv: 1,
                contacts: contacts.clone(),
            }
            .into(),
        ),
        (NodeName::auv(1), report.clone().into()),
        (NodeName::world(), Truth::default().into()),
        (NodeName::auv(1), FilterSummary::default().into()),
        (NodeName::auv(1), Plan::default().into()),
        (NodeName::channel(), LinkStats::default().into()),
        (NodeName::auv(1), Snapshot::default().into()),
        (NodeName::source(), RunEnd::default().into()),
        (NodeName::channel(), LinkClosed::default().into()),
        (
            NodeName::modem(1),
            ModemStats {
                auv: 1,
                peers: vec![ModemPeerCounts {
                    peer: 0,
                    sent: 7,
                    received: 6,
                    late: 1,
                    ..Default::default()
                }],
                driver: ModemDriverCounts {
                    connects: 1,
                    bad_checksum: 2,
                    ..Default::default()
                },
            }
            .into(),
        ),
        (
            NodeName::auv(1),
            NodeLog {
                lines: vec![LogRecord {
                    scan: 7,
                    level: LogSeverity::Warn,
                    message: "a report came late scan=6".into(),
                    file: "nodes/src/auv.rs".into(),
                    line: 120,
                }],
                dropped: 2,
            }
            .into(),
        ),
    ];
    let wire = root.join("wire");
    std::fs::create_dir_all(&wire)?;
    for (i, (sender, body)) in bodies.into_iter().enumerate() {
        let bytes = encode_any(&Envelope::new(header(sender, 7), body))?;
        std::fs::write(wire.join(format!("seed-{i:02}")), bytes)?;
    }
    let layout = Layout::towed_array(Region {
        x_min_m: 0.0,
        x_max_m: 10_000.0,
        y_min_m: 0.0,
        y_max_m: 10_000.0,
    })?;
    let compact = root.join("compact");
    std::fs::create_dir_all(&compact)?;
    let empty = ContactReport {
        contacts: Vec::new(),
        ..report.clone()
    };
    for (i, (report, frame)) in [
        (&empty, EVOLOGICS_SENDIM_BYTES),
        (&report, EVOLOGICS_SENDIM_BYTES),
        (&report, WHOI_FRAME_BYTES),
    ]
    .into_iter()
    .enumerate()
    {
        let mut seed = vec![2u8]; // the reference scan byte: scan 6
        seed.extend(layout.encode(report, layout.frame_bytes(report.contacts.len()).min(frame))?);
        std::fs::write(compact.join(format!("seed-{i:02}")), seed)?;
    }
    Ok(())
}
