//! The recorder's live view (`launch --live`): the records as they are released, served
//! to the Foxglove app through [`auvnet_report::view::Live`], with what `run.mcap` has
//! besides them (the declaration so far, each replica's particles, the rejoins, and at
//! the end the link counters and the rows left out).
//!
//! Each call of [`LiveView::show`] serves only the records released since the last, and the
//! declaration goes one scan at a time ([`Declarer`]), so that a long run costs linear time.

use std::sync::Arc;

use auvnet_report::view::{Declared, Live, LogLevel, LogLine};
use auvnet_science::agent::Mission;
use auvnet_science::declaration::Declarer;

use crate::net::{NodeConfig, NodeError};
use crate::recording::Recording;

/// The live view and how far it has served the recording.
pub struct LiveView {
    live: Live,
    /// Records, snapshots and clouds served.
    shown: usize,
    snapshots_shown: usize,
    clouds_shown: usize,
    declarer: Declarer,
    finished: bool,
}

impl LiveView {
    /// Starts serving at `at`, saying where (the port bound, an IPv6 address in brackets)
    /// and warning that the view is plaintext when the fleet runs under `--secure`.
    pub async fn start(
        at: std::net::SocketAddr,
        node: &NodeConfig,
        mission: Option<Arc<Mission>>,
    ) -> Result<Self, NodeError> {
        let mut live = Live::start(at, &node.scenario, mission).await?;
        let start = auvnet_report::view::start_line(&node.scenario, node.strategy, node.seed);
        live.view().log_line(&start);
        tracing::info!(url = %live.url(), app = %live.app_url(),
            "live view: in the Foxglove app, Open connection, Foxglove WebSocket, this url");
        Ok(Self {
            live,
            shown: 0,
            snapshots_shown: 0,
            clouds_shown: 0,
            declarer: Declarer::new(node.scenario.declaration),
            finished: false,
        })
    }

    /// Serves the records released since the last call.
    pub fn show(&mut self, recording: &Recording) {
        let records = recording.records();
        let (snapshots, clouds) = (recording.snapshots(), recording.clouds());
        while self.shown < records.len() {
            let record = &records[self.shown];
            self.shown += 1;
            let mut replicas: Vec<(u32, f64)> = record
                .auvs
                .iter()
                .map(|a| (a.auv, a.estimate.presence))
                .collect();
            replicas.sort_by_key(|&(auv, _)| auv);
            self.declarer.push(record.scan, &replicas);
            let so_far = self.declarer.declared();
            let declared = Declared {
                scan: so_far.map(|d| d.scan),
                by: so_far.map(|d| d.by),
            };
            // Both are pushed in scan order as their records are released.
            let mut of_scan = Vec::new();
            while let Some(s) = snapshots
                .get(self.snapshots_shown)
                .filter(|s| s.scan == record.scan)
            {
                of_scan.push(s);
                self.snapshots_shown += 1;
            }
            let mut of_clouds = Vec::new();
            while let Some(c) = clouds
                .get(self.clouds_shown)
                .filter(|c| c.scan == record.scan)
            {
                of_clouds.push(c);
                self.clouds_shown += 1;
            }
            of_scan.sort_by_key(|s| s.auv);
            of_clouds.sort_by_key(|c| c.auv);
            self.live
                .view()
                .scan(record, &of_scan, &of_clouds, declared);
            self.live.clock(record.scan);
        }
    }

    /// An AUV rejoined at `scan`, its replica taken `from` a peer, its checkpoint or the
    /// prior: logged as the file logs it.
    pub fn rejoined(&mut self, auv: u32, scan: u64, from: &str) {
        let time_ns = self.live.view().scan_time_ns(scan);
        self.live.view().log_line(&LogLine {
            time_ns,
            level: LogLevel::Info,
            name: format!("auv{auv}"),
            message: format!("AUV {auv} rejoined at scan {scan} from {from}"),
            file: String::new(),
            line: 0,
        });
    }

    /// One of a node's log lines, as it comes (the file has them all at the end).
    pub fn node_log(&mut self, line: &LogLine) {
        self.live.view().log_line(line);
    }

    /// The links' cumulative counters after a scan, as the file logs them.
    pub fn link_counts(&mut self, counts: &auvnet_report::view::ScanLinks) {
        self.live.view().link_counts(counts);
    }

    /// The end of the run: the link counters (`links.csv`) and the rows left out, at the
    /// last scan served, as in the file; only the first call does anything.
    pub fn finish(&mut self, recording: &Recording, links_csv: Option<&str>) {
        self.show(recording);
        if std::mem::replace(&mut self.finished, true) {
            return;
        }
        let Some(last) = recording.records().last().map(|r| r.scan) else {
            return;
        };
        let time_ns = self.live.view().scan_time_ns(last);
        for (auv, rows) in recording.missing() {
            self.live.view().log_line(&LogLine {
                time_ns,
                level: LogLevel::Warning,
                name: "missing-rows".into(),
                message: format!("AUV {auv}: {rows} scans recorded without its row"),
                file: String::new(),
                line: 0,
            });
        }
        if let Some(csv) = links_csv {
            self.live.view().links(last, csv);
        }
    }

    /// Stops serving, waiting for the clients to be told.
    pub async fn stop(self) {
        self.live.stop().await;
    }
}
