//! A run as Foxglove messages: what `DIR/run.mcap` holds and what `launch --live` serves.
//!
//! [`View`] turns one scan's record at a time into messages on a set of channels of a
//! [`foxglove::Context`]; whatever sinks the context has (an MCAP file, WebSocket clients)
//! get them. [`write_mcap`] replays a whole run's records into a file, which is how both
//! `auvnet run` and the recorder of `auvnet launch` write `run.mcap`, so the two files carry
//! the same messages for the same records. Everything is in one `world` frame in metres, and
//! stamped with simulated time: scan k at k times the scan period after the epoch.
//!
//! Channels (one set per run, every AUV's made up front so that the channel list does not
//! depend on which AUVs were alive):
//! - `/scene` (`SceneUpdate`): the area, the source, the true target when known, each AUV
//!   with a heading arrow and a label;
//! - `/auv{i}/track`, `/auv{i}/plan` (`PosesInFrame`): the last [`TRACK_TAIL_POSES`] poses; the planned arc
//!   (planning strategies only);
//! - `/auv{i}/particles` (`PointCloud`, fields x, y, z, weight): the replica's particles
//!   at every scan: its cloud of `recording.particles_per_scan` points drawn by weight
//!   ([`auvnet_science::engine::cloud`]), and at the snapshot scans the snapshot's larger
//!   sample instead;
//! - `/estimates` (`SceneUpdate`): each replica's posterior mean and 2-sigma ellipse;
//! - `/contacts` (`SceneUpdate`): each AUV's contacts as arcs of their bistatic ellipses,
//!   port and starboard, red from the target and grey for clutter;
//! - `/presence`, `/declaration` (JSON): per scan, each replica's q_k, and whether and by
//!   whom the target is declared; `/links` (JSON): the link counters at the end of the run;
//! - `/link_counts` (JSON): per scan, the links' cumulative counters (sent, delivered,
//!   blocked for any reason, of which dropped by the link model's loss) in total and per directed link `"{from}-{to}"`, numbers a Plot panel draws;
//! - `/auv0/pd_map` (`Grid`, field pd): AUV 0's P_D map at the snapshot scans;
//! - `/log` (`Log`): the run's events (the declaration, rejoins, rows left out) and, in
//!   `launch`, the nodes' own log lines (named after the node, with file and line), each at
//!   the simulated time of the scan its node was at when it logged it (see
//!   `auvnet_nodes::nodelog`).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use auvnet_science::agent::Mission;
use auvnet_science::detection::DetectionModel;
use auvnet_science::engine::{Cloud, ScanRecord, Snapshot};
use auvnet_science::link::{BlockReason, LinkCounts};
use auvnet_science::planner::Pose as AuvPose;
use auvnet_science::scenario::Scenario;
use auvnet_science::sensor::{Contact, Side};
use auvnet_science::target::{position, State};
use auvnet_science::Vec2;
use foxglove::bytes::Bytes;
use foxglove::messages::{
    log::Level, packed_element_field::NumericType, ArrowPrimitive, Color, Grid, LinePrimitive, Log,
    PackedElementField, PointCloud, Pose, PosesInFrame, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, TextPrimitive, Timestamp, Vector2, Vector3,
};
use foxglove::{Channel, Context, RawChannel, Schema};
use serde_json::{json, Value};

use crate::{ReportError, Result};

/// The frame every message is in.
pub const FRAME: &str = "world";

/// Cells of the P_D map along the longer side of the area: enough to see the blind
/// zones, few enough that a snapshot scan costs little (each cell is one P_D evaluation).
const PD_MAP_CELLS: usize = 48;

/// Points per contact arc and its half-width in bearing standard deviations.
const ARC_POINTS: usize = 9;
const ARC_HALF_WIDTH_SIGMAS: f64 = 3.0;

/// One line of a node's log, for the `/log` channel.
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    /// Simulated time, nanoseconds.
    pub time_ns: u64,
    pub level: LogLevel,
    /// The node (`auv-3`, `recorder`, ...) or the event (`declaration`, `auv3` for its
    /// rejoin, `missing-rows`).
    pub name: String,
    pub message: String,
    /// Where in the source it was logged: empty and 0 for the run's events.
    pub file: String,
    pub line: u32,
}

/// The levels of [`LogLine`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    Debug,
    Info,
    Warning,
    Error,
}

impl LogLevel {
    /// The level a tracing line names (`INFO`, `WARN`, ...), if any.
    pub fn from_tracing(word: &str) -> Option<Self> {
        Some(match word {
            "TRACE" | "DEBUG" => LogLevel::Debug,
            "INFO" => LogLevel::Info,
            "WARN" => LogLevel::Warning,
            "ERROR" => LogLevel::Error,
            _ => return None,
        })
    }

    fn level(self) -> Level {
        match self {
            LogLevel::Debug => Level::Debug,
            LogLevel::Info => Level::Info,
            LogLevel::Warning => Level::Warning,
            LogLevel::Error => Level::Error,
        }
    }
}

/// The first line of every run's `/log`, at time 0: what runs (so that the channel is
/// there from the start, in the file and the live view).
pub fn start_line(
    scenario: &Scenario,
    strategy: auvnet_science::planner::Strategy,
    seed: u64,
) -> LogLine {
    LogLine {
        time_ns: 0,
        level: LogLevel::Info,
        name: "run".into(),
        message: format!(
            "{} {strategy} seed {seed}: {} AUVs, {} scans of {} s",
            scenario.name,
            scenario.auvs.len(),
            scenario.scans,
            scenario.target.scan_period_s
        ),
        file: String::new(),
        line: 0,
    }
}

/// Whether and by whom the target is declared at a scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Declared {
    pub scan: Option<u64>,
    pub by: Option<u32>,
}

/// The channels of a run on one context, and what the messages of a scan need from the
/// earlier ones (the tracks so far).
pub struct View {
    scenario: Scenario,
    /// The run's mission, for its detection model (AUV 0's P_D map); none: no map.
    mission: Option<Arc<Mission>>,
    scene: Channel<SceneUpdate>,
    estimates: Channel<SceneUpdate>,
    contacts: Channel<SceneUpdate>,
    tracks: Vec<Channel<PosesInFrame>>,
    plans: Vec<Channel<PosesInFrame>>,
    particles: Vec<Channel<PointCloud>>,
    presence: Arc<RawChannel>,
    declaration: Arc<RawChannel>,
    links: Arc<RawChannel>,
    link_counts: Arc<RawChannel>,
    pd_map: Channel<Grid>,
    log: Channel<Log>,
    track_so_far: Vec<Vec<Pose>>,
    announced: Option<u64>,
}

/// Poses of a track message: the trail of the last so many scans. The whole track in every
/// message would make a recording grow as the square of the run's length (a 1000-scan run
/// of 16 AUVs: about half a gigabyte of tracks alone); a trail keeps it linear, and
/// scrubbing in time still shows where each AUV went.
pub const TRACK_TAIL_POSES: usize = 200;

fn json_schema(name: &str, schema: Value) -> Schema {
    Schema::new(name, "jsonschema", schema.to_string().into_bytes())
}

fn json_channel(ctx: &Arc<Context>, topic: &str, schema: Schema) -> Result<Arc<RawChannel>> {
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(schema)
        .build_raw()
        .map_err(|e| ReportError::Serialise {
            what: "an MCAP channel",
            message: format!("{topic}: {e}"),
        })
}

fn number_properties(names: impl Iterator<Item = String>) -> Value {
    Value::Object(
        names
            .map(|n| (n, json!({"type": "number"})))
            .collect::<serde_json::Map<_, _>>(),
    )
}

impl View {
    /// The channels of a run of `scenario` on `ctx`; `mission` (the run's, already built:
    /// its P_D tables are the costly part) gives the P_D map, which is left out without it.
    pub fn new(
        ctx: &Arc<Context>,
        scenario: &Scenario,
        mission: Option<Arc<Mission>>,
    ) -> Result<Self> {
        let fleet = scenario.auvs.len();
        let per_auv =
            |what: &str| -> Vec<String> { (0..fleet).map(|i| format!("/auv{i}/{what}")).collect() };
        let replicas = (0..fleet).map(|i| format!("auv{i}"));
        let presence = json_channel(
            ctx,
            "/presence",
            json_schema(
                "auvnet.Presence",
                json!({
                    "type": "object",
                    "properties": {
                        "scan": {"type": "integer"},
                        "replicas": {"type": "object", "properties": number_properties(replicas)},
                    },
                }),
            ),
        )?;
        let declaration = json_channel(
            ctx,
            "/declaration",
            json_schema(
                "auvnet.Declaration",
                json!({
                    "type": "object",
                    "properties": {
                        "scan": {"type": "integer"},
                        "declared": {"type": "integer", "description": "1 once declared"},
                        "by": {"type": "integer", "description": "the declaring AUV, -1 before"},
                    },
                }),
            ),
        )?;
        let links = json_channel(
            ctx,
            "/links",
            json_schema(
                "auvnet.Links",
                json!({
                    "type": "object",
                    "properties": {
                        "scan": {"type": "integer"},
                        "links": {"type": "array", "items": {"type": "object"}},
                    },
                }),
            ),
        )?;
        let counters = || {
            json!({"type": "object", "properties": number_properties(
                ["sent", "delivered", "blocked", "dropped"].into_iter().map(String::from))})
        };
        let link_counts = json_channel(
            ctx,
            "/link_counts",
            json_schema(
                "auvnet.LinkCounts",
                json!({
                    "type": "object",
                    "properties": {
                        "scan": {"type": "integer"},
                        "total": counters(),
                        "links": {"type": "object", "additionalProperties": counters()},
                    },
                }),
            ),
        )?;
        Ok(Self {
            scenario: scenario.clone(),
            mission,
            scene: ctx.channel_builder("/scene").build(),
            estimates: ctx.channel_builder("/estimates").build(),
            contacts: ctx.channel_builder("/contacts").build(),
            tracks: per_auv("track")
                .into_iter()
                .map(|t| ctx.channel_builder(t).build())
                .collect(),
            plans: per_auv("plan")
                .into_iter()
                .map(|t| ctx.channel_builder(t).build())
                .collect(),
            particles: per_auv("particles")
                .into_iter()
                .map(|t| ctx.channel_builder(t).build())
                .collect(),
            presence,
            declaration,
            links,
            link_counts,
            pd_map: ctx.channel_builder("/auv0/pd_map").build(),
            log: ctx.channel_builder("/log").build(),
            track_so_far: vec![Vec::new(); fleet],
            announced: None,
        })
    }

    /// Simulated time of `scan`, nanoseconds.
    pub fn scan_time_ns(&self, scan: u64) -> u64 {
        (scan as f64 * self.scenario.target.scan_period_s * 1e9).round() as u64
    }

    /// Logs the messages of one scan: `snapshots` are the replicas' particle samples of
    /// this scan (empty off the snapshot scans), `clouds` their per-scan clouds (a replica
    /// with a snapshot shows that instead), `declared` the declaration so far.
    pub fn scan(
        &mut self,
        record: &ScanRecord,
        snapshots: &[&Snapshot],
        clouds: &[&Cloud],
        declared: Declared,
    ) {
        let t = self.scan_time_ns(record.scan);
        let stamp = timestamp(t);
        self.scene
            .log_with_time(&self.scene_update(record, stamp), t);
        self.estimates
            .log_with_time(&self.estimate_update(record, stamp), t);
        self.contacts
            .log_with_time(&self.contact_update(record, stamp), t);
        for a in &record.auvs {
            let i = a.auv as usize;
            let (Some(track), Some(channel)) = (self.track_so_far.get_mut(i), self.tracks.get(i))
            else {
                continue;
            };
            track.push(pose(&a.pose));
            channel.log_with_time(
                &PosesInFrame {
                    timestamp: Some(stamp),
                    frame_id: FRAME.into(),
                    poses: track[track.len().saturating_sub(TRACK_TAIL_POSES)..].to_vec(),
                },
                t,
            );
            if !a.plan_path.is_empty() {
                self.plans[i].log_with_time(
                    &PosesInFrame {
                        timestamp: Some(stamp),
                        frame_id: FRAME.into(),
                        poses: a.plan_path.iter().map(pose).collect(),
                    },
                    t,
                );
            }
        }
        for s in snapshots {
            if let Some(channel) = self.particles.get(s.auv as usize) {
                channel.log_with_time(&point_cloud(s, stamp), t);
            }
        }
        for c in clouds {
            if snapshots.iter().any(|s| s.auv == c.auv) {
                continue;
            }
            if let Some(channel) = self.particles.get(c.auv as usize) {
                channel.log_with_time(&weighted_cloud(&c.points, stamp), t);
            }
        }
        let replicas: serde_json::Map<String, Value> = record
            .auvs
            .iter()
            .map(|a| (format!("auv{}", a.auv), json!(a.estimate.presence)))
            .collect();
        let presence = json!({"scan": record.scan, "replicas": replicas});
        self.presence.log_with_meta(
            presence.to_string().as_bytes(),
            foxglove::PartialMetadata::with_log_time(t),
        );
        let is_declared = declared.scan.is_some_and(|s| s <= record.scan);
        let by = declared.by.filter(|_| is_declared).map_or(-1, i64::from);
        let declaration = json!({"scan": record.scan, "declared": u8::from(is_declared), "by": by});
        self.declaration.log_with_meta(
            declaration.to_string().as_bytes(),
            foxglove::PartialMetadata::with_log_time(t),
        );
        if is_declared && self.announced.is_none() {
            self.announced = declared.scan;
            let by = declared
                .by
                .map_or("the fleet".into(), |a| format!("AUV {a}"));
            self.log_line(&LogLine {
                time_ns: t,
                level: LogLevel::Info,
                name: "declaration".into(),
                message: format!("target declared by {by} at scan {}", record.scan),
                file: String::new(),
                line: 0,
            });
        }
        if self.scenario.report.snapshot_scans.contains(&record.scan) {
            if let Some(auv0) = record.auvs.iter().find(|a| a.auv == 0) {
                if let Some(grid) = self.pd_grid(&auv0.pose, stamp) {
                    self.pd_map.log_with_time(&grid, t);
                }
            }
        }
    }

    /// Logs the link counters of the run (`links.csv`'s rows, as JSON) at `scan`.
    pub fn links(&self, scan: u64, links_csv: &str) {
        let t = self.scan_time_ns(scan);
        let mut lines = links_csv.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let rows: Vec<Value> = lines
            .map(|line| {
                Value::Object(
                    header
                        .iter()
                        .zip(line.split(','))
                        .map(|(k, v)| {
                            let value = v.parse::<f64>().map_or_else(|_| json!(v), |n| json!(n));
                            ((*k).to_owned(), value)
                        })
                        .collect(),
                )
            })
            .collect();
        let message = json!({"scan": scan, "links": rows});
        self.links.log_with_meta(
            message.to_string().as_bytes(),
            foxglove::PartialMetadata::with_log_time(t),
        );
    }

    /// Logs every link's cumulative counters after `counts.scan`, at that scan's time.
    pub fn link_counts(&self, counts: &ScanLinks) {
        let t = self.scan_time_ns(counts.scan);
        let counters = |c: &LinkCounts| {
            json!({
                "sent": c.sent,
                "delivered": c.delivered,
                "blocked": c.blocked_total(),
                "dropped": c.blocked(BlockReason::Dropped),
            })
        };
        let mut total = LinkCounts::default();
        let links: serde_json::Map<String, Value> = counts
            .links
            .iter()
            .map(|(&(from, to), c)| {
                total.sent += c.sent;
                total.delivered += c.delivered;
                for (sum, n) in total.blocked.iter_mut().zip(c.blocked) {
                    *sum += n;
                }
                (format!("{from}-{to}"), counters(c))
            })
            .collect();
        let message = json!({"scan": counts.scan, "total": counters(&total), "links": links});
        self.link_counts.log_with_meta(
            message.to_string().as_bytes(),
            foxglove::PartialMetadata::with_log_time(t),
        );
    }

    /// Logs one log line.
    pub fn log_line(&self, line: &LogLine) {
        self.log.log_with_time(
            &Log {
                timestamp: Some(timestamp(line.time_ns)),
                level: line.level.level() as i32,
                message: line.message.clone(),
                name: line.name.clone(),
                file: line.file.clone(),
                line: line.line,
            },
            line.time_ns,
        );
    }

    fn scene_update(&self, record: &ScanRecord, stamp: Timestamp) -> SceneUpdate {
        let entity = |id: &str| SceneEntity {
            timestamp: Some(stamp),
            frame_id: FRAME.into(),
            id: id.into(),
            ..Default::default()
        };
        let area = self.scenario.area;
        let mut area_entity = entity("area");
        area_entity.lines.push(LinePrimitive {
            r#type: foxglove::messages::line_primitive::Type::LineLoop as i32,
            pose: Some(identity()),
            thickness: 2.0,
            scale_invariant: true,
            points: [
                (area.x_min_m, area.y_min_m),
                (area.x_max_m, area.y_min_m),
                (area.x_max_m, area.y_max_m),
                (area.x_min_m, area.y_max_m),
            ]
            .iter()
            .map(|&(x, y)| point(Vec2::new(x, y)))
            .collect(),
            color: Some(rgba(0.4, 0.4, 0.4, 1.0)),
            ..Default::default()
        });
        let marker = self.marker_size();
        let mut source = entity("source");
        let s = self.scenario.source_position();
        source
            .spheres
            .push(sphere(s, marker, rgba(1.0, 0.8, 0.0, 1.0)));
        source.texts.push(label(s, marker, "source"));
        let mut entities = vec![area_entity, source];
        if let Some(truth) = record.truth {
            let p = position(&truth);
            let mut target = entity("target");
            target
                .spheres
                .push(sphere(p, marker, rgba(0.9, 0.1, 0.1, 1.0)));
            target.arrows.push(arrow(
                &AuvPose {
                    position: p,
                    heading_rad: truth[3].atan2(truth[1]),
                },
                marker,
                rgba(0.9, 0.1, 0.1, 1.0),
            ));
            target.texts.push(label(p, marker, "target (truth)"));
            entities.push(target);
        }
        for a in &record.auvs {
            let mut auv = entity(&format!("auv{}", a.auv));
            auv.spheres.push(sphere(
                a.pose.position,
                marker * 0.6,
                rgba(0.1, 0.4, 0.9, 1.0),
            ));
            auv.arrows
                .push(arrow(&a.pose, marker, rgba(0.1, 0.4, 0.9, 1.0)));
            auv.texts.push(label(
                a.pose.position,
                marker,
                &format!("AUV {} q={:.2}", a.auv, a.estimate.presence),
            ));
            entities.push(auv);
        }
        SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }

    fn estimate_update(&self, record: &ScanRecord, stamp: Timestamp) -> SceneUpdate {
        let marker = self.marker_size();
        let entities = record
            .auvs
            .iter()
            .map(|a| {
                let mean = a.estimate.mean_position();
                let c = &a.estimate.covariance;
                let ellipse = ellipse_points(mean, [c[(0, 0)], c[(0, 2)], c[(2, 2)]], 2.0);
                let alpha = a.estimate.presence.clamp(0.15, 1.0);
                SceneEntity {
                    timestamp: Some(stamp),
                    frame_id: FRAME.into(),
                    id: format!("auv{}", a.auv),
                    spheres: vec![sphere(mean, marker * 0.5, rgba(0.0, 0.7, 0.3, alpha))],
                    lines: vec![LinePrimitive {
                        r#type: foxglove::messages::line_primitive::Type::LineLoop as i32,
                        pose: Some(identity()),
                        thickness: 2.0,
                        scale_invariant: true,
                        points: ellipse.into_iter().map(point).collect(),
                        color: Some(rgba(0.0, 0.7, 0.3, alpha)),
                        ..Default::default()
                    }],
                    ..Default::default()
                }
            })
            .collect();
        SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }

    fn contact_update(&self, record: &ScanRecord, stamp: Timestamp) -> SceneUpdate {
        let source = self.scenario.source_position();
        let sigma = self.scenario.sensor.noise.sigma_bearing_rad();
        let entities = record
            .auvs
            .iter()
            .map(|a| {
                let receiver = a.pose.receiver();
                let mut lines = Vec::new();
                for (index, contact) in a.contacts.iter().enumerate() {
                    let from_target = a.target_contact == Some(index);
                    let color = if from_target {
                        rgba(0.9, 0.1, 0.1, 1.0)
                    } else {
                        rgba(0.6, 0.6, 0.6, 0.7)
                    };
                    for side in [Side::Port, Side::Starboard] {
                        let points: Vec<_> = (0..ARC_POINTS)
                            .filter_map(|j| {
                                let f = j as f64 / (ARC_POINTS - 1) as f64 * 2.0 - 1.0;
                                let c = Contact {
                                    range_m: contact.range_m,
                                    bearing_rad: contact.bearing_rad
                                        + f * ARC_HALF_WIDTH_SIGMAS * sigma,
                                };
                                receiver.invert(&c, side, source).map(point)
                            })
                            .collect();
                        if points.len() >= 2 {
                            lines.push(LinePrimitive {
                                r#type: foxglove::messages::line_primitive::Type::LineStrip as i32,
                                pose: Some(identity()),
                                thickness: if from_target { 3.0 } else { 1.5 },
                                scale_invariant: true,
                                points,
                                color: Some(color),
                                ..Default::default()
                            });
                        }
                    }
                }
                SceneEntity {
                    timestamp: Some(stamp),
                    frame_id: FRAME.into(),
                    id: format!("auv{}", a.auv),
                    lines,
                    metadata: vec![foxglove::messages::KeyValuePair {
                        key: "target_contact".into(),
                        value: a
                            .target_contact
                            .map_or("none".into(), |index| index.to_string()),
                    }],
                    ..Default::default()
                }
            })
            .collect();
        SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }

    fn pd_grid(&self, auv: &AuvPose, stamp: Timestamp) -> Option<Grid> {
        let detection = &self.mission.as_ref()?.detection;
        let area = self.scenario.area;
        let longer = area.width_m().max(area.height_m());
        let cell = longer / PD_MAP_CELLS as f64;
        let nx = ((area.width_m() / cell).round() as usize).max(1);
        let ny = ((area.height_m() / cell).round() as usize).max(1);
        let (dx, dy) = (area.width_m() / nx as f64, area.height_m() / ny as f64);
        let receiver = auv.receiver();
        let source = self.scenario.source_position();
        let mut data = Vec::with_capacity(nx * ny * 4);
        for j in 0..ny {
            for i in 0..nx {
                let x = area.x_min_m + (i as f64 + 0.5) * dx;
                let y = area.y_min_m + (j as f64 + 0.5) * dy;
                let pd =
                    detection.detection_probability(&State::new(x, 0.0, y, 0.0), &receiver, source);
                // A model that gives NaN somewhere (a table edge, a degenerate geometry)
                // would leave a hole in the colour map: it counts as no detection.
                let pd = if pd.is_finite() {
                    pd.clamp(0.0, 1.0)
                } else {
                    0.0
                };
                data.extend_from_slice(&(pd as f32).to_le_bytes());
            }
        }
        Some(Grid {
            timestamp: Some(stamp),
            frame_id: FRAME.into(),
            pose: Some(Pose {
                position: Some(Vector3 {
                    x: area.x_min_m,
                    y: area.y_min_m,
                    z: -1.0,
                }),
                orientation: Some(quaternion(0.0)),
            }),
            column_count: nx as u32,
            cell_size: Some(Vector2 { x: dx, y: dy }),
            row_stride: (nx * 4) as u32,
            cell_stride: 4,
            fields: vec![PackedElementField {
                name: "pd".into(),
                offset: 0,
                r#type: NumericType::Float32 as i32,
            }],
            data: Bytes::from(data),
        })
    }

    /// Markers a fiftieth of the area's longer side: visible at any zoom that shows it.
    fn marker_size(&self) -> f64 {
        self.scenario
            .area
            .width_m()
            .max(self.scenario.area.height_m())
            / 50.0
    }
}

/// What [`write_mcap`] writes besides the records.
#[derive(Debug, Clone, Copy, Default)]
pub struct Extras<'a> {
    pub declared: Declared,
    pub links_csv: Option<&'a str>,
    /// Every link's cumulative counts after each scan, logged with that scan's record.
    pub scan_links: &'a [ScanLinks],
    pub logs: &'a [LogLine],
}

/// Every directed link's cumulative counts after one scan (`/link_counts`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScanLinks {
    pub scan: u64,
    pub links: BTreeMap<(u32, u32), LinkCounts>,
}

/// Logs a whole run's records on `view`, in scan order, with its logs at their times.
pub fn replay(
    view: &mut View,
    records: &[ScanRecord],
    snapshots: &[Snapshot],
    clouds: &[Cloud],
    extras: Extras,
) {
    let mut clouds_of: std::collections::BTreeMap<u64, Vec<&Cloud>> = Default::default();
    for c in clouds {
        clouds_of.entry(c.scan).or_default().push(c);
    }
    let mut logs: Vec<&LogLine> = extras.logs.iter().collect();
    logs.sort_by_key(|l| l.time_ns);
    let mut logs = logs.into_iter().peekable();
    for record in records {
        let t = view.scan_time_ns(record.scan);
        while let Some(line) = logs.next_if(|l| l.time_ns <= t) {
            view.log_line(line);
        }
        let mut of_scan: Vec<&Snapshot> =
            snapshots.iter().filter(|s| s.scan == record.scan).collect();
        of_scan.sort_by_key(|s| s.auv);
        let mut of_clouds = clouds_of.remove(&record.scan).unwrap_or_default();
        of_clouds.sort_by_key(|c| c.auv);
        view.scan(record, &of_scan, &of_clouds, extras.declared);
        // A scan the channel's counts never came for (a lost message) has none.
        for counts in extras.scan_links.iter().filter(|c| c.scan == record.scan) {
            view.link_counts(counts);
        }
    }
    for line in logs {
        view.log_line(line);
    }
    if let (Some(csv), Some(last)) = (extras.links_csv, records.last()) {
        view.links(last.scan, csv);
    }
}

/// A run's records and what goes with them, for [`write_mcap`].
#[derive(Debug, Clone, Copy)]
pub struct Run<'a> {
    pub scenario: &'a Scenario,
    /// The run's mission (for the P_D map), if built.
    pub mission: Option<&'a Arc<Mission>>,
    pub records: &'a [ScanRecord],
    pub snapshots: &'a [Snapshot],
    pub clouds: &'a [Cloud],
}

/// Writes `path` (an MCAP file) with the messages of a run's records.
pub fn write_mcap(path: &Path, run: Run, extras: Extras) -> Result<()> {
    let failed = |e: foxglove::FoxgloveError| ReportError::Serialise {
        what: "the MCAP recording",
        message: format!("{}: {e}", path.display()),
    };
    // A file left by an earlier run into the same folder is replaced, like the CSVs.
    if path.exists() {
        std::fs::remove_file(path).map_err(|source| ReportError::Write {
            path: path.to_owned(),
            source,
        })?;
    }
    let ctx = Context::new();
    let mcap = ctx
        .mcap_writer()
        .create_new_buffered_file(path)
        .map_err(failed)?;
    let mut view = View::new(&ctx, run.scenario, run.mission.cloned())?;
    replay(&mut view, run.records, run.snapshots, run.clouds, extras);
    mcap.close().map_err(failed)?;
    Ok(())
}

/// The run served live over Foxglove's WebSocket protocol: each scan's messages go to the
/// connected clients as the records come (a client gets what is logged after it
/// subscribes).
pub struct Live {
    view: View,
    server: foxglove::WebSocketServerHandle,
    bound: std::net::SocketAddr,
    // The channels belong to the context; it lives as long as the server.
    _ctx: Arc<Context>,
}

impl Live {
    /// Starts serving at `at` (port 0: any free one) on the current tokio runtime; a port
    /// already taken is an error naming the address.
    pub async fn start(
        at: std::net::SocketAddr,
        scenario: &Scenario,
        mission: Option<Arc<Mission>>,
    ) -> Result<Self> {
        let ctx = Context::new();
        let view = View::new(&ctx, scenario, mission)?;
        // The server binds "{host}:{port}": an IPv6 host needs its brackets.
        let host = match at.ip() {
            std::net::IpAddr::V4(ip) => ip.to_string(),
            std::net::IpAddr::V6(ip) => format!("[{ip}]"),
        };
        let server = ctx
            .websocket_server()
            .name(format!("auvnet {}", scenario.name))
            // The clients' clock follows the run's simulated time (see `clock`), as the
            // recording's timestamps do, not the wall clock at which messages arrive.
            .capabilities([foxglove::websocket::Capability::Time])
            .bind(host, at.port())
            .start()
            .await
            .map_err(|e| ReportError::Serialise {
                what: "the live view",
                message: match e {
                    foxglove::FoxgloveError::Bind(io)
                        if io.kind() == std::io::ErrorKind::AddrInUse =>
                    {
                        format!("{at} is already in use (give --live another HOST:PORT, or port 0 for any free one)")
                    }
                    e => format!("serving at {at}: {e}"),
                },
            })?;
        let bound = std::net::SocketAddr::new(at.ip(), server.port());
        Ok(Self {
            view,
            server,
            bound,
            _ctx: ctx,
        })
    }

    /// The address it listens on (the port chosen if it was asked for port 0).
    pub fn bound(&self) -> std::net::SocketAddr {
        self.bound
    }

    /// The WebSocket url to give the Foxglove app (an IPv6 address in brackets).
    pub fn url(&self) -> String {
        format!("ws://{}", self.bound)
    }

    /// The Foxglove app's address that opens this connection.
    pub fn app_url(&self) -> String {
        foxglove::AppUrl::new()
            .with_websocket(self.url())
            .to_string()
    }

    pub fn view(&mut self) -> &mut View {
        &mut self.view
    }

    /// Tells the clients the run's simulated time has reached `scan`'s (the time its
    /// messages are stamped with).
    pub fn clock(&self, scan: u64) {
        self.server.broadcast_time(self.view.scan_time_ns(scan));
    }

    /// Stops serving, waiting for the clients to be told.
    pub async fn stop(self) {
        self.server.stop().wait().await;
    }
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new(
        u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        (ns % 1_000_000_000) as u32,
    )
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn point(p: Vec2) -> foxglove::messages::Point3 {
    foxglove::messages::Point3 {
        x: p.x,
        y: p.y,
        z: 0.0,
    }
}

/// The rotation about +z by `heading` (counter-clockwise from +x, like the AUVs').
fn quaternion(heading: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: (heading / 2.0).sin(),
        w: (heading / 2.0).cos(),
    }
}

fn identity() -> Pose {
    Pose {
        position: Some(Vector3::default()),
        orientation: Some(quaternion(0.0)),
    }
}

fn pose(p: &AuvPose) -> Pose {
    Pose {
        position: Some(Vector3 {
            x: p.position.x,
            y: p.position.y,
            z: 0.0,
        }),
        orientation: Some(quaternion(p.heading_rad)),
    }
}

fn sphere(p: Vec2, size: f64, color: Color) -> SpherePrimitive {
    SpherePrimitive {
        pose: Some(pose(&AuvPose {
            position: p,
            heading_rad: 0.0,
        })),
        size: Some(Vector3 {
            x: size,
            y: size,
            z: size,
        }),
        color: Some(color),
    }
}

fn arrow(p: &AuvPose, size: f64, color: Color) -> ArrowPrimitive {
    ArrowPrimitive {
        pose: Some(pose(p)),
        shaft_length: size * 2.0,
        shaft_diameter: size * 0.25,
        head_length: size * 0.8,
        head_diameter: size * 0.6,
        color: Some(color),
    }
}

fn label(p: Vec2, size: f64, text: &str) -> TextPrimitive {
    TextPrimitive {
        pose: Some(pose(&AuvPose {
            position: p + Vec2::new(0.0, size * 1.5),
            heading_rad: 0.0,
        })),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(rgba(1.0, 1.0, 1.0, 1.0)),
        text: text.into(),
    }
}

/// The `k`-sigma ellipse of the 2x2 covariance `[xx, xy, yy]` about `centre`.
fn ellipse_points(centre: Vec2, [xx, xy, yy]: [f64; 3], k: f64) -> Vec<Vec2> {
    // Eigen-decomposition of a symmetric 2x2 matrix in closed form.
    let half_trace = (xx + yy) / 2.0;
    let spread = (((xx - yy) / 2.0).powi(2) + xy * xy).sqrt();
    let (l1, l2) = (
        (half_trace + spread).max(0.0),
        (half_trace - spread).max(0.0),
    );
    let angle = 0.5 * (2.0 * xy).atan2(xx - yy);
    let (a, b) = (k * l1.sqrt(), k * l2.sqrt());
    (0..36)
        .map(|i| {
            let t = i as f64 / 36.0 * std::f64::consts::TAU;
            let (u, v) = (a * t.cos(), b * t.sin());
            centre
                + Vec2::new(
                    u * angle.cos() - v * angle.sin(),
                    u * angle.sin() + v * angle.cos(),
                )
        })
        .filter(|p| p.x.is_finite() && p.y.is_finite())
        .collect()
}

/// A replica's cloud: x, y, z and weight (its share of the posterior) as little-endian f32.
fn weighted_cloud(points: &[(Vec2, f64)], stamp: Timestamp) -> PointCloud {
    let mut data = Vec::with_capacity(points.len() * 16);
    for (p, w) in points {
        for v in [p.x as f32, p.y as f32, 0.0, *w as f32] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud_message(data, stamp)
}

/// A replica's particle sample: x, y, z and weight as little-endian f32 (the sample is
/// of the resampled particles, so every weight is 1 / the sample's size).
fn point_cloud(s: &Snapshot, stamp: Timestamp) -> PointCloud {
    let weight = 1.0 / s.positions.len().max(1) as f32;
    let mut data = Vec::with_capacity(s.positions.len() * 16);
    for p in &s.positions {
        for v in [p.x as f32, p.y as f32, 0.0, weight] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud_message(data, stamp)
}

/// A point cloud of x, y, z, weight (f32 each) in the world frame.
fn cloud_message(data: Vec<u8>, stamp: Timestamp) -> PointCloud {
    let field = |name: &str, offset| PackedElementField {
        name: name.into(),
        offset,
        r#type: NumericType::Float32 as i32,
    };
    PointCloud {
        timestamp: Some(stamp),
        frame_id: FRAME.into(),
        pose: Some(identity()),
        point_stride: 16,
        fields: vec![
            field("x", 0),
            field("y", 4),
            field("z", 8),
            field("weight", 12),
        ],
        data: Bytes::from(data),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ellipse_of_a_diagonal_covariance_has_its_axes_along_x_and_y() {
        let points = ellipse_points(Vec2::new(10.0, 20.0), [4.0, 0.0, 1.0], 2.0);
        let max_x = points.iter().map(|p| p.x - 10.0).fold(f64::MIN, f64::max);
        let max_y = points.iter().map(|p| p.y - 20.0).fold(f64::MIN, f64::max);
        assert!((max_x - 4.0).abs() < 1e-9, "{max_x}");
        assert!((max_y - 2.0).abs() < 0.01, "{max_y}");
    }

    #[test]
    fn a_heading_turns_about_z() {
        let q = quaternion(std::f64::consts::FRAC_PI_2);
        // Rotating +x by q gives +y: x' = 1 - 2(y^2 + z^2), y' = 2(xy + wz).
        assert!((1.0 - 2.0 * q.z * q.z).abs() < 1e-12);
        assert!((2.0 * q.w * q.z - 1.0).abs() < 1e-12);
    }
}
