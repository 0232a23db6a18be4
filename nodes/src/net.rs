//! What the node shells share: the Zenoh configuration from the command line, the run's
//! arguments, an outbox that stamps envelopes with per-key sequence numbers, an inbox that
//! merges subscriptions and liveliness into one stream of events, decoding with counters,
//! and the wait for the run's membership.

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use auvnet_msgs::{
    encode, DecodeStats, EncodeError, Envelope, Header, KeyError, Message, NameError, NodeName,
    Pattern, RunId, Topic,
};
use auvnet_science::agent::Mission;
use auvnet_science::planner::Strategy;
use auvnet_science::scenario::Scenario;
use auvnet_science::ConfigError;
use tokio::sync::watch;

use crate::admission::{check_header, Reason, Rejections};
use zenoh::sample::SampleKind;
use zenoh::Session;

/// Why a node could not run.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("zenoh configuration {key}: {reason}")]
    ZenohConfig { key: String, reason: String },
    #[error(transparent)]
    Load(#[from] crate::limits::LoadError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("name: {0}")]
    Name(#[from] NameError),
    #[error("key: {0}")]
    Key(#[from] KeyError),
    #[error("encoding: {0}")]
    Encode(#[from] EncodeError),
    #[error("writing {path}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Output(String),
    #[error("writing the run's files")]
    Report(#[from] auvnet_report::ReportError),
}

pub(crate) fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(e.to_string())
}

/// The Zenoh flags every node takes.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// A Zenoh configuration file (JSON5); the flags below override it.
    #[arg(short = 'c', long = "config")]
    pub config: Option<PathBuf>,
    /// peer or client.
    #[arg(short = 'm', long = "mode")]
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. tcp/127.0.0.1:7447.
    #[arg(short = 'e', long = "connect")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:0.
    #[arg(short = 'l', long = "listen")]
    pub listen: Vec<String>,
    /// Turn multicast scouting off (advised on loopback).
    #[arg(long = "no-multicast-scouting")]
    pub no_multicast_scouting: bool,
    /// A credentials folder (`auvnet keys init`): mutual TLS on every link with this
    /// node's certificate, and the folder's access-control policy enforced on what the
    /// node receives. Every endpoint must then be tls/HOST:PORT.
    #[arg(long = "secure", value_name = "DIR")]
    pub secure: Option<PathBuf>,
}

impl ZenohArgs {
    /// The Zenoh configuration of node `node` (whose certificate `--secure` takes).
    pub fn to_config(&self, node: &str) -> Result<zenoh::Config, NodeError> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| NodeError::ZenohConfig {
                key: path.display().to_string(),
                reason: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| NodeError::ZenohConfig {
                    key: key.to_owned(),
                    reason: e.to_string(),
                })
        };
        if let Some(mode) = &self.mode {
            set("mode", json_string(mode))?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", json_list(&self.listen))?;
        }
        if self.no_multicast_scouting {
            set("scouting/multicast/enabled", "false".to_owned())?;
        }
        // No auvnet message is larger than the codec's limit (a replica's, the largest):
        // Zenoh need not reassemble anything larger (its default is 1 GiB) before the
        // codec refuses it.
        set(
            "transport/link/rx/max_message_size",
            (2 * auvnet_msgs::MAX_REPLICA_BYTES).to_string(),
        )?;
        if let Some(dir) = &self.secure {
            for endpoint in &self.connect {
                crate::secure::check_endpoint("--connect", endpoint)?;
            }
            for endpoint in &self.listen {
                crate::secure::check_endpoint("--listen", endpoint)?;
            }
            crate::secure::Credentials::load(dir, node)?
                .apply(&mut config, !self.listen.is_empty())?;
        }
        Ok(config)
    }

    /// Opens a session of node `node` with this configuration.
    pub async fn open(&self, node: &str) -> Result<Session, NodeError> {
        zenoh::open(self.to_config(node)?).await.map_err(zerr)
    }
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

fn json_list(items: &[String]) -> String {
    serde_json::Value::from(items.to_vec()).to_string()
}

/// The run's arguments every node takes.
#[derive(Debug, Clone, clap::Args)]
pub struct NodeArgs {
    /// The scenario file.
    #[arg(long)]
    pub scenario: PathBuf,
    /// Scenario overrides, as for `auvnet run`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// The run id, the second chunk of every key.
    #[arg(long, default_value = "run")]
    pub run: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// cnet, cmnet, ncnet or coordinated.
    #[arg(long, default_value = "cnet")]
    pub strategy: Strategy,
    /// Wall-clock deadline per scan, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub scan_deadline_ms: u64,
    /// Ping in real time: one scan period of the scenario per ping, divided by --warp. A
    /// node that falls behind misses its slot.
    #[arg(long)]
    pub realtime: bool,
    /// With --realtime: how many times faster than the scenario's clock to run.
    #[arg(long, default_value_t = 1.0, requires = "realtime")]
    pub warp: f64,
    /// Overrides the fleet size (`fleet.size`): AUVs beyond the listed ones are placed by
    /// the scenario's [fleet] rule.
    #[arg(long)]
    pub auvs: Option<usize>,
    /// Reports cross acoustic modems, one `auvnet-modem` bridge beside each AUV, instead
    /// of the channel node: every node of the run must be given it.
    #[arg(long)]
    pub modem: bool,
}

impl NodeArgs {
    /// The scenario overrides, `--auvs` included (last, so it wins over a --set).
    pub fn overrides(&self) -> Result<Vec<(String, String)>, NodeError> {
        let mut overrides = crate::limits::parse_sets(&self.sets)?;
        if let Some(n) = self.auvs {
            overrides.push(("fleet.size".to_owned(), n.to_string()));
        }
        Ok(overrides)
    }
}

/// A run as every node sees it.
#[derive(Debug, Clone)]
pub struct NodeConfig {
    pub scenario: Scenario,
    pub run: RunId,
    pub seed: u64,
    pub strategy: Strategy,
    /// The wall-clock deadline of a scan; in real time, the ping period.
    pub scan_deadline: Duration,
    /// Whether pings follow the clock (one `scan_deadline` apart).
    pub realtime: bool,
    /// Reports cross modem bridges (`modem-<i>`), not the channel.
    pub modem: bool,
}

impl NodeConfig {
    pub fn load(args: &NodeArgs) -> Result<Self, NodeError> {
        let overrides = args.overrides()?;
        let scenario = crate::limits::load_scenario(&args.scenario, &overrides)?;
        let scan_deadline = if args.realtime {
            crate::limits::ping_period(scenario.target.scan_period_s, args.warp)
        } else {
            crate::limits::scan_deadline(args.scan_deadline_ms)
        }
        .map_err(NodeError::Output)?;
        Ok(Self {
            run: RunId::new(args.run.clone())?,
            seed: args.seed,
            strategy: args.strategy,
            scan_deadline,
            realtime: args.realtime,
            modem: args.modem,
            scenario,
        })
    }

    pub fn fleet(&self) -> Vec<u32> {
        (0..self.scenario.auvs.len() as u32).collect()
    }

    /// The mission, with its P_D tables: the expensive part of a node's start (logged, so
    /// that a start-up can be timed).
    pub fn mission(&self) -> Result<Arc<Mission>, NodeError> {
        let started = std::time::Instant::now();
        let mission = crate::frame::mission(&self.scenario)?;
        tracing::info!(
            ms = started.elapsed().as_millis() as u64,
            "mission and P_D tables built"
        );
        Ok(Arc::new(mission))
    }

    /// Every node of the run.
    pub fn members(&self) -> BTreeSet<NodeName> {
        let mut all: BTreeSet<NodeName> =
            [NodeName::source(), NodeName::world(), NodeName::recorder()]
                .into_iter()
                .collect();
        all.extend(self.fleet().into_iter().map(NodeName::auv));
        if self.modem {
            all.extend(self.fleet().into_iter().map(NodeName::modem));
        } else {
            all.insert(NodeName::channel());
        }
        all
    }

    pub fn sim_time_s(&self, scan: u64) -> f64 {
        scan as f64 * self.scenario.target.scan_period_s
    }
}

/// Publishes envelopes from one node, numbering them per key.
///
/// Each key is declared to Zenoh once, on its first put (`declare_keyexpr`), and later puts
/// go out on the declared expression, whose route Zenoh caches. A put on an undeclared key
/// has its route computed afresh against the session's resource tree, which holds every
/// AUV's keys: O(N) a put in a fleet of N, so O(N³) a scan for the channel's N(N - 1)
/// deliveries (its CPU time per scan at 16 AUVs halved with the declarations; README,
/// Benchmarks). A node puts on a fixed set of keys (an AUV on a handful, the channel on one
/// per link, N(N - 1)), so the declarations are bounded by the fleet.
pub struct Outbox {
    session: Session,
    run: RunId,
    sender: NodeName,
    /// Per key: its declared expression and the next sequence number.
    keys: HashMap<String, (zenoh::key_expr::KeyExpr<'static>, u64)>,
    sim_period_s: f64,
}

impl Outbox {
    pub fn new(session: Session, config: &NodeConfig, sender: NodeName) -> Self {
        Self {
            session,
            run: config.run.clone(),
            sender,
            keys: HashMap::new(),
            sim_period_s: config.scenario.target.scan_period_s,
        }
    }

    pub async fn put<T: Message>(
        &mut self,
        topic: &Topic,
        scan: u64,
        body: T,
    ) -> Result<(), NodeError> {
        let key = topic.key(&self.run);
        let (expr, seq) = match self.keys.entry(key) {
            std::collections::hash_map::Entry::Occupied(known) => known.into_mut(),
            std::collections::hash_map::Entry::Vacant(new) => {
                let expr = self
                    .session
                    .declare_keyexpr(new.key().clone())
                    .await
                    .map_err(zerr)?;
                new.insert((expr, 0))
            }
        };
        let header = Header {
            run: self.run.clone(),
            sender: self.sender.clone(),
            seq: *seq,
            scan,
            sim_time_s: scan as f64 * self.sim_period_s,
        };
        *seq += 1;
        // The node's simulated clock for its log lines: the scan of what it publishes,
        // but a delivery's, which is the later scan it is to be fused at.
        if !matches!(topic, Topic::LinkReport { .. } | Topic::ModemReport { .. }) {
            crate::nodelog::at_scan(scan);
        }
        let bytes = encode(&Envelope::new(header, body))?;
        self.session.put(&*expr, bytes).await.map_err(zerr)
    }
}

/// One event of a node's loop.
#[derive(Debug)]
pub enum Event {
    /// A message arrived on `topic`, already checked at the door (see [`Inbound`]).
    Sample { topic: Topic, bytes: Vec<u8> },
    /// A node's liveliness token appeared (`alive`) or went away.
    Member { node: NodeName, alive: bool },
    /// Kept for the shells' matches; the door counts bad keys itself and never queues them.
    BadKey(String),
}

/// A node's subscriptions and liveliness, merged into one stream of events.
///
/// Every sample is checked at the door, on Zenoh's receive thread, before it is queued: its
/// key, the bounded decode of the whole message, its kind against the key, and the header
/// against the run ([`crate::admission::check_header`]: the run, the key's rightful sender,
/// the fleet's ids). What fails is counted by reason and never queued, so no flood of
/// refused messages can push out the ones a node needs. What passes waits in a queue of
/// its rightful sender's own, of at most [`SENDER_QUEUE`] samples and
/// [`SENDER_QUEUE_BYTES`] bytes, served round robin: a sender that floods (a buggy peer)
/// loses its own samples, not the others'. A node hears from at most fleet + 4 senders, so
/// the queues hold at most (fleet + 4) x [`SENDER_QUEUE_BYTES`].
///
/// Liveliness is kept as the latest state of each member of the run (tokens of anybody
/// else are counted and ignored), so a flood of token changes can neither grow memory nor
/// starve the samples, and the last word on each member is never lost. Dropping it
/// undeclares everything.
pub struct Inbound {
    queue: Arc<FairQueue>,
    door: Arc<Door>,
    membership: Arc<MembershipChanges>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    /// The keys the subscriptions' wildcards stand for, declared ([`expanded_keys`]).
    _declared: Vec<zenoh::key_expr::KeyExpr<'static>>,
    _members: zenoh::pubsub::Subscriber<()>,
    token: Option<zenoh::liveliness::LivelinessToken>,
}

/// Every key a wildcard subscription `key` stands for in a fleet of `auvs`: each `*` chunk
/// taken over the AUV ids, kept where it is the key of some topic (`auv/*/nav` gives
/// `auv/0/nav`, `auv/1/nav`, ...; `link/*/*/report` every pair). A log or liveliness key's
/// `*` is a node's name, and `**` anything: those are left out.
///
/// Why: Zenoh caches a sample's route on the resource of its key, and a peer's tables hold
/// a resource only for what was declared there. Samples on a key that matches a wildcard
/// subscription but was never declared on the receiving peer are routed from scratch, each
/// (the tree's matches of the key, its subscribers' intersections: a quarter of the
/// receive threads' samples in a `perf record` of a 16-AUV launch). Declared here, they
/// take the cached route; what is delivered does not change.
pub fn expanded_keys(key: &str, auvs: &[u32]) -> Vec<String> {
    let chunks: Vec<&str> = key.split('/').collect();
    if chunks.contains(&"**") || !chunks.contains(&"*") {
        return Vec::new();
    }
    let mut keys = vec![String::new()];
    for (i, chunk) in chunks.iter().enumerate() {
        let sep = if i == 0 { "" } else { "/" };
        keys = if *chunk == "*" {
            keys.iter()
                .flat_map(|k| auvs.iter().map(move |id| format!("{k}{sep}{id}")))
                .collect()
        } else {
            keys.into_iter()
                .map(|k| format!("{k}{sep}{chunk}"))
                .collect()
        };
    }
    keys.retain(|k| {
        matches!(Topic::parse(k), Ok((_, topic)) if !matches!(topic, Topic::Log { .. } | Topic::Alive { .. }) && topic_key_is(k, &topic))
    });
    keys
}

/// Whether `key` is the canonical key of `topic` (the run is the key's own).
fn topic_key_is(key: &str, topic: &Topic) -> bool {
    Topic::parse(key).is_ok_and(|(run, _)| topic.key(&run) == key)
}

/// Samples one sender may have waiting: far more than a lockstep scan produces.
pub const SENDER_QUEUE: usize = 1024;

/// Bytes of samples one sender may have waiting: four of the largest messages.
pub const SENDER_QUEUE_BYTES: usize = 4 * auvnet_msgs::MAX_MESSAGE_BYTES;

/// The counts of what the door refused.
#[derive(Default)]
struct Door {
    counts: std::sync::Mutex<(DecodeStats, Rejections)>,
    overflowed: AtomicU64,
}

impl Door {
    fn refuse(&self, reason: Reason) {
        self.lock().1.count(reason);
    }

    fn undecodable(&self, topic: &Topic, error: &auvnet_msgs::DecodeError) {
        let failures = {
            let mut counts = self.lock();
            counts.0.count_failure(error.kind());
            counts.0.failures()
        };
        // Logged at 1, 2, 4, 8, ... failures: a flood of garbage must not flood the log.
        if failures.is_power_of_two() {
            tracing::warn!(?topic, %error, failures, "dropped an undecodable message");
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (DecodeStats, Rejections)> {
        self.counts.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// One queue per rightful sender, served round robin.
#[derive(Default)]
struct FairQueue {
    state: std::sync::Mutex<FairState>,
    ready: tokio::sync::Notify,
}

#[derive(Default)]
struct FairState {
    senders: std::collections::BTreeMap<NodeName, SenderQueue>,
    /// The senders with samples waiting, in the order they are served: the front one gives
    /// one sample and goes to the back if it has more. A pop is then a lookup, not a pass
    /// over every sender heard (in a fleet of N an AUV hears N + 2 senders and pops O(N)
    /// samples a scan: a pass each would be O(N²) a scan).
    turn: std::collections::VecDeque<NodeName>,
}

#[derive(Default)]
struct SenderQueue {
    items: std::collections::VecDeque<(Topic, Vec<u8>)>,
    bytes: usize,
}

impl FairQueue {
    /// Queues a sample of `sender`'s; false if its queue is full.
    fn push(&self, sender: &NodeName, topic: Topic, bytes: Vec<u8>) -> bool {
        {
            let mut guard = self.state.lock().unwrap_or_else(|e| e.into_inner());
            let state = &mut *guard;
            let queue = state.senders.entry(sender.clone()).or_default();
            if queue.items.len() >= SENDER_QUEUE
                || queue.bytes.saturating_add(bytes.len()) > SENDER_QUEUE_BYTES
            {
                return false;
            }
            if queue.items.is_empty() {
                state.turn.push_back(sender.clone());
            }
            queue.bytes += bytes.len();
            queue.items.push_back((topic, bytes));
        }
        self.ready.notify_one();
        true
    }

    /// The next sample, the senders taking turns.
    fn pop(&self) -> Option<(Topic, Vec<u8>)> {
        let mut guard = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let state = &mut *guard;
        // A sender is in `turn` exactly while its queue has samples; the checks only keep
        // a broken invariant from panicking the node.
        while let Some(name) = state.turn.pop_front() {
            let Some(queue) = state.senders.get_mut(&name) else {
                continue;
            };
            let Some((topic, bytes)) = queue.items.pop_front() else {
                continue;
            };
            queue.bytes -= bytes.len();
            if !queue.items.is_empty() {
                state.turn.push_back(name);
            }
            return Some((topic, bytes));
        }
        None
    }
}

/// The members' liveliness changes not yet handed to the node's loop: at most one per
/// member, the latest.
#[derive(Default)]
struct MembershipChanges {
    pending: std::sync::Mutex<std::collections::BTreeMap<NodeName, bool>>,
    changed: tokio::sync::Notify,
    strangers: AtomicU64,
}

impl MembershipChanges {
    fn take(&self) -> Option<(NodeName, bool)> {
        let mut pending = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        pending.pop_first()
    }
}

fn topic_of(key: &str, run: &RunId) -> Option<Topic> {
    match Topic::parse(key) {
        Ok((r, topic)) if &r == run => Some(topic),
        _ => None,
    }
}

/// The door's check of one sample: Ok with its rightful sender, or why it is refused.
fn at_the_door(
    bytes: &[u8],
    topic: &Topic,
    run: &RunId,
    fleet: u32,
) -> Result<NodeName, Result<auvnet_msgs::DecodeError, Reason>> {
    // The key's kind bounds the size first: a subscriber never takes a replica-sized
    // message (replicas come as query replies), so a key's garbage counts as oversized.
    if let Some(kind) = topic.message_kind() {
        let max = auvnet_msgs::max_bytes_of(kind);
        if bytes.len() > max {
            return Err(Ok(auvnet_msgs::DecodeError::TooLarge {
                len: bytes.len(),
                max,
            }));
        }
    }
    let envelope = auvnet_msgs::decode_any(bytes).map_err(Ok)?;
    if topic.message_kind() != Some(envelope.body.kind()) {
        return Err(Ok(auvnet_msgs::DecodeError::WrongKind {
            found: envelope.body.kind() as u8,
            expected: topic.message_kind().unwrap_or(envelope.body.kind()),
        }));
    }
    check_header(&envelope.header, topic, run, fleet).map_err(Err)?;
    Ok(envelope.header.sender)
}

impl Inbound {
    /// Subscribes to the key expressions `keys` and the liveliness of the run's `members`,
    /// then declares `me`'s token: a peer that sees the token has seen the subscribers
    /// first. `fleet` is the number of AUVs (for the door's id check).
    pub async fn declare(
        session: &Session,
        run: &RunId,
        keys: &[String],
        me: &NodeName,
        members: &BTreeSet<NodeName>,
    ) -> Result<Self, NodeError> {
        let fleet = members.iter().filter(|m| m.auv_id().is_some()).count() as u32;
        let queue = Arc::new(FairQueue::default());
        let door = Arc::new(Door::default());
        let mut subscribers = Vec::new();
        for key in keys {
            let run = run.clone();
            let (queue, door) = (queue.clone(), door.clone());
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let Some(topic) = topic_of(sample.key_expr().as_str(), &run) else {
                        door.refuse(Reason::UnexpectedKey);
                        return;
                    };
                    let bytes = sample.payload().to_bytes();
                    match at_the_door(&bytes, &topic, &run, fleet) {
                        Ok(sender) => {
                            if !queue.push(&sender, topic, bytes.into_owned()) {
                                door.overflowed.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        Err(Ok(error)) => door.undecodable(&topic, &error),
                        Err(Err(reason)) => door.refuse(reason),
                    }
                })
                .await
                .map_err(zerr)?;
            subscribers.push(sub);
        }
        let auvs: Vec<u32> = members.iter().filter_map(NodeName::auv_id).collect();
        let mut declared = Vec::new();
        for key in keys {
            for concrete in expanded_keys(key, &auvs) {
                declared.push(session.declare_keyexpr(concrete).await.map_err(zerr)?);
            }
        }
        let changes = Arc::new(MembershipChanges::default());
        let member_run = run.clone();
        let watched = members.clone();
        let sink = changes.clone();
        let members = session
            .liveliness()
            .declare_subscriber(Pattern::AllAlive.key_expr(run))
            .history(true)
            .callback(
                move |sample| match topic_of(sample.key_expr().as_str(), &member_run) {
                    Some(Topic::Alive { node }) if watched.contains(&node) => {
                        let alive = sample.kind() == SampleKind::Put;
                        sink.pending
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .insert(node, alive);
                        sink.changed.notify_one();
                    }
                    _ => {
                        sink.strangers.fetch_add(1, Ordering::Relaxed);
                    }
                },
            )
            .await
            .map_err(zerr)?;
        let token = session
            .liveliness()
            .declare_token(Topic::Alive { node: me.clone() }.key(run))
            .await
            .map_err(zerr)?;
        Ok(Self {
            queue,
            door,
            membership: changes,
            _subscribers: subscribers,
            _declared: declared,
            _members: members,
            token: Some(token),
        })
    }

    /// The next event, a membership change first. Never ends while the node subscribes.
    pub async fn next(&mut self) -> Option<Event> {
        loop {
            if let Some((node, alive)) = self.membership.take() {
                return Some(Event::Member { node, alive });
            }
            if let Some((topic, bytes)) = self.queue.pop() {
                return Some(Event::Sample { topic, bytes });
            }
            tokio::select! {
                biased;
                _ = self.membership.changed.notified() => {}
                _ = self.queue.ready.notified() => {}
            }
        }
    }

    /// Samples dropped because their sender's queue was full.
    pub fn overflowed(&self) -> u64 {
        self.door.overflowed.load(Ordering::Relaxed)
    }

    /// Liveliness tokens seen of nodes that are not members of the run.
    pub fn strangers(&self) -> u64 {
        self.membership.strangers.load(Ordering::Relaxed)
    }

    /// Adds what the door refused to a node's own counts.
    pub fn add_door_counts(&self, intake: &mut Intake) {
        let counts = self.door.lock();
        intake.decode.merge(&counts.0);
        intake.rejected.absorb(&counts.1);
        intake.rejected.add(Reason::Overflow, self.overflowed());
    }

    /// Takes this node's token down (the others see it gone).
    pub fn withdraw(&mut self) {
        self.token = None;
    }
}

/// What a node takes in: every sample decoded with the bounded codec and admitted
/// against the run ([`crate::admission`]), with the counts of both.
#[derive(Debug, Clone)]
pub struct Intake {
    run: RunId,
    fleet: u32,
    /// What numbers from the network may be.
    pub plausible: crate::admission::Plausible,
    pub decode: DecodeStats,
    pub rejected: Rejections,
}

impl Intake {
    pub fn new(config: &NodeConfig) -> Self {
        Self {
            run: config.run.clone(),
            fleet: config.fleet().len() as u32,
            plausible: crate::admission::Plausible::new(
                &config.scenario.area,
                config.scenario.sensor.clutter.max_range_m,
            ),
            decode: DecodeStats::default(),
            rejected: Rejections::default(),
        }
    }

    /// The envelope of a sample on `topic`, if it decodes and passes the header checks.
    pub fn take<T: Message>(&mut self, topic: &Topic, bytes: &[u8]) -> Option<Envelope<T>> {
        let envelope = decode_counted::<T>(bytes, topic, &mut self.decode)?;
        let admitted = check_header(&envelope.header, topic, &self.run, self.fleet);
        if let Err(reason) = admitted {
            tracing::debug!(?topic, sender = %envelope.header.sender, %reason, "refused a message");
        }
        self.rejected.admit(admitted).then_some(envelope)
    }

    /// Counts a refusal by the node's own checks; returns false, for `if !...` guards.
    pub fn refuse(&mut self, reason: Reason) -> bool {
        self.rejected.count(reason);
        false
    }

    /// Counts `outcome`'s reason if it is a refusal; returns its value if not.
    pub fn admit<T>(&mut self, outcome: Result<T, Reason>) -> Option<T> {
        match outcome {
            Ok(value) => Some(value),
            Err(reason) => {
                self.rejected.count(reason);
                None
            }
        }
    }
}

/// Decodes a sample of `T`, counting the outcome; failures are logged and give `None`.
pub fn decode_counted<T: Message>(
    bytes: &[u8],
    topic: &Topic,
    stats: &mut DecodeStats,
) -> Option<Envelope<T>> {
    let outcome = auvnet_msgs::decode::<T>(bytes);
    stats.record(&outcome);
    match outcome {
        Ok(envelope) => Some(envelope),
        Err(error) => {
            tracing::warn!(?topic, %error, "dropped an undecodable message");
            None
        }
    }
}

/// Tracks which members of the run are alive; `ready` once all have been seen.
#[derive(Debug, Clone)]
pub struct Membership {
    expected: BTreeSet<NodeName>,
    alive: BTreeSet<NodeName>,
    complete: bool,
    resumed: bool,
}

impl Membership {
    pub fn new(expected: BTreeSet<NodeName>) -> Self {
        Self {
            expected,
            alive: BTreeSet::new(),
            complete: false,
            resumed: false,
        }
    }

    /// Records a liveliness change; returns true the first time everybody is there.
    pub fn on_member(&mut self, node: NodeName, alive: bool) -> bool {
        if alive {
            self.alive.insert(node);
        } else {
            self.alive.remove(&node);
        }
        let resumed = self.resumed && self.alive.contains(&NodeName::recorder());
        if !self.complete && (resumed || self.expected.is_subset(&self.alive)) {
            self.complete = true;
            return true;
        }
        false
    }

    pub fn complete(&self) -> bool {
        self.complete
    }

    /// The membership of a node restarted mid-run: the run has started, whoever is up, so
    /// it is complete as soon as the recorder's token is seen (the tokens up come as the
    /// liveliness history, just after the start: until then the recorder would look gone).
    pub fn resumed(mut self) -> Self {
        self.resumed = true;
        self
    }

    pub fn is_alive(&self, node: &NodeName) -> bool {
        self.alive.contains(node)
    }

    /// Whether this is the membership of a node restarted mid-run ([`Membership::resumed`]).
    pub fn is_resumed(&self) -> bool {
        self.resumed
    }
}

/// How long the nodes wait for a recorder whose token went away without its word that the
/// run is written (killed, to be restarted) before they leave all the same.
pub const RECORDER_RETURN: Duration = Duration::from_secs(30);

/// When a node leaves: once the recorder says the run is written ([`Topic::Written`]), or
/// once its token has been gone for [`RECORDER_RETURN`] without that word (a recorder that
/// is not coming back). A recorder restarted meanwhile finds every node still there.
#[derive(Debug, Clone, Default)]
pub struct Departure {
    written: bool,
    recorder_gone_since: Option<std::time::Instant>,
}

impl Departure {
    /// How a node with `members` starts: [`Departure::rejoining`] if it was restarted
    /// mid-run, else waiting for the recorder's word.
    pub fn starting(members: &Membership, now: std::time::Instant) -> Self {
        if members.is_resumed() {
            Self::rejoining(now)
        } else {
            Self::default()
        }
    }

    /// A node restarted mid-run: the recorder counts as gone from `now` until its token is
    /// seen. A node started again into a run that is over, with nobody left to say so,
    /// thus leaves after [`RECORDER_RETURN`] instead of waiting for ever.
    pub fn rejoining(now: std::time::Instant) -> Self {
        Self {
            written: false,
            recorder_gone_since: Some(now),
        }
    }

    /// The recorder said the run is written.
    pub fn on_written(&mut self) {
        self.written = true;
    }

    /// The recorder's token came (`alive`) or went, at `now`; only once the run started.
    pub fn on_recorder(&mut self, alive: bool, now: std::time::Instant) {
        if alive {
            self.recorder_gone_since = None;
        } else {
            self.recorder_gone_since.get_or_insert(now);
        }
    }

    /// When the node leaves unless the recorder comes back.
    pub fn due(&self) -> Option<std::time::Instant> {
        self.recorder_gone_since.map(|t| t + RECORDER_RETURN)
    }

    pub fn should_leave(&self, now: std::time::Instant) -> bool {
        self.written || self.due().is_some_and(|due| now >= due)
    }

    pub fn written(&self) -> bool {
        self.written
    }
}

/// A node's configuration: the run it is part of.
pub trait OfRun {
    fn run_config(&self) -> &NodeConfig;
}

impl OfRun for NodeConfig {
    fn run_config(&self) -> &NodeConfig {
        self
    }
}

/// The body of every node binary: logging under the node's name (and into the recording,
/// [`crate::nodelog`]), the configuration, a Zenoh session from the flags, `run` until it
/// ends or a signal stops it, the last log lines sent, the session closed, and any error
/// printed in full (`{:#}`) with a non-zero exit code.
pub async fn node_main<C, R, Fut>(
    name: &str,
    zenoh: &ZenohArgs,
    config: impl FnOnce() -> anyhow::Result<C>,
    run: impl FnOnce(C, Session, watch::Receiver<bool>) -> Fut,
) -> std::process::ExitCode
where
    C: OfRun,
    Fut: std::future::Future<Output = anyhow::Result<R>>,
    R: std::fmt::Debug,
{
    let queue = init_tracing(name);
    let outcome = async {
        let config = config()?;
        let node = config.run_config().clone();
        queue.set_level(node.scenario.recording.log_level);
        let session = zenoh.open(name).await?;
        let shipper =
            crate::nodelog::ship(queue.clone(), session.clone(), &node, NodeName::new(name)?)
                .await?;
        let result = run(config, session.clone(), shutdown_on_signal()).await;
        if let Err(e) = &result {
            // Into the recording too, if a recorder is still there to take it.
            tracing::error!("{e:#}");
        }
        shipper.finish().await;
        let closed = session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the session: {e}"));
        let report = result?;
        tracing::info!(?report, "stopped");
        closed
    }
    .await;
    match outcome {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("[{name}] error: {error:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Logs to stderr, each line prefixed with the node's name, `RUST_LOG` filtering (default
/// `info`); and, whatever `RUST_LOG` says, auvnet's own lines at the recording's level into
/// the queue returned ([`crate::nodelog`]), INFO until the scenario says otherwise.
pub fn init_tracing(node: &str) -> Arc<crate::nodelog::LogQueue> {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    use tracing_subscriber::Layer;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(false)
        .fmt_fields(tracing_subscriber::fmt::format::DefaultFields::new())
        .event_format(Prefixed(node.to_owned()))
        .with_filter(filter);
    let queue = crate::nodelog::install(Default::default());
    // The layer's own level check is the queue's (it changes once the scenario is loaded);
    // this filter keeps TRACE, which is never recorded, and every other crate's callsites,
    // which the layer drops, from reaching it. Without the target, each of Zenoh's
    // debug-level spans (its routing functions are instrumented) and events would be built
    // and dispatched on every message, only to be dropped: about 1% of a 16-AUV launch's
    // CPU (perf record).
    let recorded = crate::nodelog::RecordLayer::new(queue.clone())
        .with_filter(crate::nodelog::recorded_callsites());
    let _ = tracing_subscriber::registry()
        .with(stderr)
        .with(recorded)
        .try_init();
    queue
}

struct Prefixed(String);

impl<S, N> tracing_subscriber::fmt::FormatEvent<S, N> for Prefixed
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
    N: for<'a> tracing_subscriber::fmt::FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &tracing_subscriber::fmt::FmtContext<'_, S, N>,
        mut writer: tracing_subscriber::fmt::format::Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        write!(writer, "[{}] {} ", self.0, event.metadata().level())?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// Resolves on Ctrl-C, or SIGTERM on Unix.
pub async fn stop_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        let term = async {
            match term.as_mut() {
                Some(t) => {
                    t.recv().await;
                }
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

/// A shutdown signal that turns `true` on Ctrl-C (or SIGTERM on Unix).
pub fn shutdown_on_signal() -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    tokio::spawn(async move {
        stop_signal().await;
        let _ = tx.send(true);
    });
    rx
}

/// Sleeps until `due`, or forever when there is none.
pub async fn sleep_until(due: Option<std::time::Instant>) {
    match due {
        Some(due) => tokio::time::sleep_until(tokio::time::Instant::from_std(due)).await,
        None => std::future::pending().await,
    }
}

/// Waits for the shutdown signal (a `true` on the watch, or the sender dropped).
pub async fn shutdown_requested(shutdown: &mut watch::Receiver<bool>) {
    while !*shutdown.borrow() {
        if shutdown.changed().await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wildcards_expand_over_the_fleet_into_topic_keys() {
        let run = RunId::new("r1").unwrap();
        let auvs = [0, 2];
        assert_eq!(
            expanded_keys(&Pattern::AllNav.key_expr(&run), &auvs),
            ["auvnet/r1/auv/0/nav", "auvnet/r1/auv/2/nav"]
        );
        assert_eq!(
            expanded_keys(&Pattern::LinkReportsTo { to: 2 }.key_expr(&run), &auvs),
            ["auvnet/r1/link/0/2/report", "auvnet/r1/link/2/2/report"]
        );
        let pairs = expanded_keys(&Pattern::AllLinkReports.key_expr(&run), &auvs);
        assert_eq!(pairs.len(), 4);
        assert!(pairs.contains(&"auvnet/r1/link/2/0/report".to_owned()));
        // Every expansion is the key of a topic the pattern matches.
        for key in [Pattern::AllParticles, Pattern::ModemReportsTo { to: 0 }]
            .iter()
            .flat_map(|p| {
                expanded_keys(&p.key_expr(&run), &auvs)
                    .into_iter()
                    .map(move |k| (*p, k))
            })
        {
            let (pattern, key) = key;
            let (_, topic) = Topic::parse(&key).unwrap();
            assert!(pattern.matches(&topic), "{key}");
        }
        // Names, not ids, and anything at all: not expanded; nor a key without a wildcard.
        assert!(expanded_keys(&Pattern::AllLogs.key_expr(&run), &auvs).is_empty());
        assert!(expanded_keys(&Pattern::Everything.key_expr(&run), &auvs).is_empty());
        assert!(expanded_keys(&Topic::Ping.key(&run), &auvs).is_empty());
        assert!(expanded_keys(&Pattern::AllNav.key_expr(&run), &[]).is_empty());
    }

    #[test]
    fn flags_become_zenoh_configuration() {
        let args = ZenohArgs {
            mode: Some("peer".into()),
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec!["tcp/127.0.0.1:0".into()],
            no_multicast_scouting: true,
            ..ZenohArgs::default()
        };
        let config = args.to_config("source").unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"peer\"");
        assert!(config
            .get_json("connect/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:7447"));
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        let bad = ZenohArgs {
            mode: Some("boat".into()),
            ..ZenohArgs::default()
        };
        assert!(bad.to_config("source").is_err());
    }

    #[test]
    fn a_flooding_sender_fills_its_own_queue_and_never_delays_the_others() {
        let queue = FairQueue::default();
        let (flooder, other) = (NodeName::auv(1), NodeName::channel());
        let pushed = (0..3 * SENDER_QUEUE)
            .filter(|_| queue.push(&flooder, Topic::Report { auv: 1 }, vec![0; 16]))
            .count();
        assert_eq!(
            pushed, SENDER_QUEUE,
            "the flooder's queue is bounded in samples"
        );
        assert!(queue.push(&other, Topic::LinkStats, vec![1]));
        // The other sender's sample comes within the first two, not after the flood.
        let first_two: Vec<Topic> = (0..2).map(|_| queue.pop().unwrap().0).collect();
        assert!(first_two.contains(&Topic::LinkStats), "{first_two:?}");
        let rest = std::iter::from_fn(|| queue.pop()).count();
        assert_eq!(rest, SENDER_QUEUE - 1);
        // Senders with samples waiting take turns, one sample each, whoever queued more.
        let (a, b, c) = (NodeName::auv(0), NodeName::auv(2), NodeName::world());
        for _ in 0..3 {
            assert!(queue.push(&a, Topic::Nav { auv: 0 }, vec![0]));
        }
        assert!(queue.push(&b, Topic::Nav { auv: 2 }, vec![0]));
        assert!(queue.push(&c, Topic::Truth, vec![0]));
        let order: Vec<Topic> = std::iter::from_fn(|| queue.pop().map(|(t, _)| t)).collect();
        assert_eq!(
            order,
            [
                Topic::Nav { auv: 0 },
                Topic::Nav { auv: 2 },
                Topic::Truth,
                Topic::Nav { auv: 0 },
                Topic::Nav { auv: 0 },
            ]
        );
        // Bounded in bytes too: four of the largest messages, then no more.
        let big = vec![0; auvnet_msgs::MAX_MESSAGE_BYTES];
        let taken = (0..8)
            .filter(|_| queue.push(&flooder, Topic::Report { auv: 1 }, big.clone()))
            .count();
        assert_eq!(taken, SENDER_QUEUE_BYTES / auvnet_msgs::MAX_MESSAGE_BYTES);
    }

    #[test]
    fn membership_completes_once_with_everybody() {
        let a = NodeName::auv(0);
        let mut m = Membership::new([a.clone(), NodeName::source()].into_iter().collect());
        assert!(!m.on_member(a.clone(), true));
        assert!(m.on_member(NodeName::source(), true));
        assert!(!m.on_member(a.clone(), false));
        assert!(m.complete() && !m.is_alive(&a));
    }

    /// A node started with --rejoin into a run that is over (the recorder gone for good,
    /// nobody left to say the run is written) leaves after RECORDER_RETURN; one whose
    /// recorder is seen waits for its word as a fresh node does.
    #[test]
    fn a_rejoining_node_that_never_sees_the_recorder_leaves_after_the_recorders_return() {
        let t0 = std::time::Instant::now();
        let fresh = Membership::new(BTreeSet::from([NodeName::recorder()]));
        let fresh = Departure::starting(&fresh, t0);
        assert_eq!(fresh.due(), None);
        assert!(!fresh.should_leave(t0 + RECORDER_RETURN * 10));

        let mut members = Membership::new(BTreeSet::from([NodeName::recorder()])).resumed();
        let mut departure = Departure::starting(&members, t0);
        assert_eq!(departure.due(), Some(t0 + RECORDER_RETURN));
        assert!(!departure.should_leave(t0 + RECORDER_RETURN / 2));
        assert!(departure.should_leave(t0 + RECORDER_RETURN));

        assert!(members.on_member(NodeName::recorder(), true));
        departure.on_recorder(true, t0 + RECORDER_RETURN / 2);
        assert_eq!(departure.due(), None);
        assert!(!departure.should_leave(t0 + RECORDER_RETURN * 10));
        departure.on_written();
        assert!(departure.should_leave(t0));
    }
}
