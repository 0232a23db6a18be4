//! A node's own log lines for the recording: a [`tracing_subscriber::Layer`] that copies
//! every event of auvnet's code at the recording's level (`recording.log_level`, INFO by
//! default, whatever `RUST_LOG` lets through to stderr) into a bounded queue, and the
//! shipper that drains the queue onto the node's log key (`log/<node>`, [`wire::NodeLog`])
//! for the recorder to write to `/log`.
//!
//! Logging must never wait on the network: the layer only pushes onto the queue, which
//! drops a line when it is full and counts it ([`LogQueue::dropped`]; each batch carries
//! the count, and the recording says how many were lost). Each line is stamped with the
//! scan the node is at when it logs it ([`LogQueue::at_scan`]): the highest scan of the
//! messages it has published (a delivery tagged with a later scan to fuse at excepted),
//! which is what its simulated clock reads; the recorder turns it into simulated time.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use auvnet_msgs::{self as wire, LogRecord, LogSeverity, NodeName, Topic, MAX_LOG_LINES};
use auvnet_science::scenario::RecordLogLevel;
use tokio::sync::{watch, Notify};
use zenoh::Session;

use crate::net::{NodeConfig, NodeError, Outbox};

/// Lines a node's queue holds before it drops: many times what a node logs while one batch
/// is being sent.
pub const QUEUE_LINES: usize = 4096;

/// The bounded queue between the layer and the shipper, with the node's scan.
pub struct LogQueue {
    lines: Mutex<VecDeque<LogRecord>>,
    capacity: usize,
    dropped: AtomicU64,
    scan: AtomicU64,
    /// The most verbose level recorded, as [`level_rank`] (0: nothing).
    level: AtomicU8,
    ready: Notify,
}

/// 0 records nothing, 1 errors, 2 warnings too, 3 info too, 4 debug too.
fn level_rank(level: &tracing::Level) -> u8 {
    match *level {
        tracing::Level::ERROR => 1,
        tracing::Level::WARN => 2,
        tracing::Level::INFO => 3,
        tracing::Level::DEBUG => 4,
        tracing::Level::TRACE => 5,
    }
}

fn setting_rank(level: RecordLogLevel) -> u8 {
    match level {
        RecordLogLevel::Off => 0,
        RecordLogLevel::Error => 1,
        RecordLogLevel::Warn => 2,
        RecordLogLevel::Info => 3,
        RecordLogLevel::Debug => 4,
    }
}

impl LogQueue {
    /// An empty queue of at most `capacity` lines, recording at `level`.
    pub fn new(capacity: usize, level: RecordLogLevel) -> Self {
        Self {
            lines: Mutex::new(VecDeque::new()),
            capacity,
            dropped: AtomicU64::new(0),
            scan: AtomicU64::new(0),
            level: AtomicU8::new(setting_rank(level)),
            ready: Notify::new(),
        }
    }

    /// Records at `level` from now on (the scenario's, once it is loaded).
    pub fn set_level(&self, level: RecordLogLevel) {
        self.level.store(setting_rank(level), Ordering::Relaxed);
    }

    fn records(&self, level: &tracing::Level) -> bool {
        level_rank(level) <= self.level.load(Ordering::Relaxed)
    }

    /// Queues a line; false, and counted, when the queue is full (the line is dropped).
    pub fn push(&self, line: LogRecord) -> bool {
        {
            let mut lines = self.lines.lock().unwrap_or_else(|e| e.into_inner());
            if lines.len() >= self.capacity {
                drop(lines);
                self.dropped.fetch_add(1, Ordering::Relaxed);
                return false;
            }
            lines.push_back(line);
        }
        self.ready.notify_one();
        true
    }

    /// Takes up to `max` lines, oldest first.
    pub fn drain(&self, max: usize) -> Vec<LogRecord> {
        let mut lines = self.lines.lock().unwrap_or_else(|e| e.into_inner());
        let n = lines.len().min(max);
        lines.drain(..n).collect()
    }

    /// Lines dropped because the queue was full, since the start.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// The node has reached `scan` (it published a message of it): later lines are
    /// stamped with it. The scan never goes back.
    pub fn at_scan(&self, scan: u64) {
        self.scan.fetch_max(scan, Ordering::Relaxed);
    }

    /// The scan lines are stamped with now.
    pub fn scan(&self) -> u64 {
        self.scan.load(Ordering::Relaxed)
    }
}

/// The process's queue, once [`install`] made it (one node per process).
static QUEUE: OnceLock<Arc<LogQueue>> = OnceLock::new();

/// Makes the process's queue; the layer that fills it is [`RecordLayer`]. A second call
/// returns the first queue.
pub fn install(level: RecordLogLevel) -> Arc<LogQueue> {
    QUEUE
        .get_or_init(|| Arc::new(LogQueue::new(QUEUE_LINES, level)))
        .clone()
}

/// The process's queue, if a node installed one.
pub fn queue() -> Option<&'static Arc<LogQueue>> {
    QUEUE.get()
}

/// The process's node has reached `scan` (nothing without a queue).
pub fn at_scan(scan: u64) {
    if let Some(queue) = QUEUE.get() {
        queue.at_scan(scan);
    }
}

/// Copies auvnet's own events (targets `auvnet*`: the nodes, the science, the binaries;
/// not Zenoh's) at the queue's level into the queue.
pub struct RecordLayer {
    queue: Arc<LogQueue>,
}

impl RecordLayer {
    pub fn new(queue: Arc<LogQueue>) -> Self {
        Self { queue }
    }
}

/// The prefix of auvnet's own targets (its crates' module paths).
pub const AUVNET_TARGET: &str = "auvnet";

/// The callsites [`RecordLayer`] may record, as its per-layer filter: auvnet's own, DEBUG
/// and above. The layer drops everything else anyway; the filter keeps the rest from being
/// built and dispatched at all.
pub fn recorded_callsites() -> tracing_subscriber::filter::Targets {
    tracing_subscriber::filter::Targets::new().with_target(AUVNET_TARGET, tracing::Level::DEBUG)
}

/// Whether a target is auvnet's own code.
fn is_auvnet(target: &str) -> bool {
    target.starts_with(AUVNET_TARGET)
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for RecordLayer {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let meta = event.metadata();
        if !is_auvnet(meta.target()) || !self.queue.records(meta.level()) {
            return;
        }
        let mut text = Text::default();
        event.record(&mut text);
        self.queue.push(LogRecord {
            scan: self.queue.scan(),
            level: severity(meta.level()),
            message: truncated(text.0),
            file: truncated(meta.file().unwrap_or_default().to_owned()),
            line: meta.line().unwrap_or(0),
        });
    }
}

fn severity(level: &tracing::Level) -> LogSeverity {
    match *level {
        tracing::Level::ERROR => LogSeverity::Error,
        tracing::Level::WARN => LogSeverity::Warn,
        tracing::Level::INFO => LogSeverity::Info,
        tracing::Level::DEBUG | tracing::Level::TRACE => LogSeverity::Debug,
    }
}

/// `text` cut to [`wire::MAX_LOG_TEXT`] bytes at a character boundary (what the codec takes).
fn truncated(mut text: String) -> String {
    if text.len() > wire::MAX_LOG_TEXT {
        let mut end = wire::MAX_LOG_TEXT;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
    }
    text
}

/// An event's message, then its other fields as ` name=value`, as the stderr log has them.
#[derive(Default)]
struct Text(String);

impl tracing::field::Visit for Text {
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            let _ = write!(self.0, " {}={value}", field.name());
        }
    }

    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            let _ = write!(self.0, " {}={value:?}", field.name());
        }
    }
}

/// The task that sends a node's queued lines; [`Shipper::finish`] sends what is left.
pub struct Shipper {
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

/// Starts sending `queue`'s lines as `me`'s as they come, in batches of what is queued (at
/// most [`MAX_LOG_LINES`] each: a burst logged while one is sent goes in the next), while
/// the recorder is there: Zenoh drops what nobody
/// subscribes to, so lines logged before the recorder is up (or while it is restarting)
/// wait in the queue, and the recorder's token comes after its subscriptions.
pub async fn ship(
    queue: Arc<LogQueue>,
    session: Session,
    config: &NodeConfig,
    me: NodeName,
) -> Result<Shipper, NodeError> {
    let (stop, mut stopped) = watch::channel(false);
    let topic = Topic::Log { node: me.clone() };
    let recorder = Arc::new((AtomicBool::new(false), Notify::new()));
    let seen = recorder.clone();
    let watch = session
        .liveliness()
        .declare_subscriber(
            Topic::Alive {
                node: NodeName::recorder(),
            }
            .key(&config.run),
        )
        .history(true)
        .callback(move |sample| {
            let alive = sample.kind() == zenoh::sample::SampleKind::Put;
            seen.0.store(alive, Ordering::Relaxed);
            seen.1.notify_one();
        })
        .await
        .map_err(|e| NodeError::Zenoh(e.to_string()))?;
    let mut out = Outbox::new(session, config, me);
    let task = tokio::spawn(async move {
        let _watch = watch;
        let mut failed = false;
        loop {
            let last = tokio::select! {
                _ = queue.ready.notified() => false,
                _ = recorder.1.notified() => false,
                _ = crate::net::shutdown_requested(&mut stopped) => true,
            };
            while recorder.0.load(Ordering::Relaxed) {
                let lines = queue.drain(MAX_LOG_LINES);
                if lines.is_empty() {
                    break;
                }
                let more = lines.len() == MAX_LOG_LINES;
                let body = wire::NodeLog {
                    lines,
                    dropped: queue.dropped(),
                };
                if let Err(e) = out.put(&topic, queue.scan(), body).await {
                    // Not under an auvnet target: this line must not be shipped again.
                    if !std::mem::replace(&mut failed, true) {
                        tracing::warn!(target: "log_shipper", error = %e,
                            "could not send log lines to the recorder");
                    }
                }
                if !more {
                    break;
                }
            }
            if last {
                break;
            }
        }
    });
    Ok(Shipper { stop, task })
}

impl Shipper {
    /// Sends what is queued and stops.
    pub async fn finish(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt;

    fn line(message: &str) -> LogRecord {
        LogRecord {
            message: message.into(),
            ..LogRecord::default()
        }
    }

    #[test]
    fn a_full_queue_drops_and_counts_and_never_blocks() {
        let queue = LogQueue::new(3, RecordLogLevel::Info);
        for i in 0..5 {
            let queued = queue.push(line(&i.to_string()));
            assert_eq!(queued, i < 3, "line {i}");
        }
        assert_eq!(queue.dropped(), 2);
        let first = queue.drain(2);
        assert_eq!(
            first.iter().map(|l| l.message.as_str()).collect::<Vec<_>>(),
            ["0", "1"]
        );
        // Room again: queued after the one left, the count of the dropped unchanged.
        assert!(queue.push(line("5")));
        let rest: Vec<String> = queue.drain(10).into_iter().map(|l| l.message).collect();
        assert_eq!(rest, ["2", "5"]);
        assert_eq!(queue.dropped(), 2);
    }

    #[test]
    fn the_layer_records_auvnet_events_at_its_level_stamped_with_the_scan() {
        let queue = Arc::new(LogQueue::new(16, RecordLogLevel::Info));
        let subscriber = tracing_subscriber::registry().with(RecordLayer::new(queue.clone()));
        tracing::subscriber::with_default(subscriber, || {
            tracing::info!(auv = 3, "started");
            queue.at_scan(7);
            queue.at_scan(5); // never back
            tracing::warn!(target: "auvnet_nodes::auv", late = "yes", "a report came late");
            tracing::debug!("below the level");
            tracing::error!(target: "zenoh::net", "not ours");
            queue.set_level(RecordLogLevel::Off);
            tracing::error!("recording is off");
        });
        let lines = queue.drain(10);
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(lines[0].message, "started auv=3");
        assert_eq!((lines[0].scan, lines[0].level), (0, LogSeverity::Info));
        assert!(lines[0].file.ends_with("nodelog.rs"), "{}", lines[0].file);
        assert!(lines[0].line > 0);
        assert_eq!(lines[1].message, "a report came late late=yes");
        assert_eq!((lines[1].scan, lines[1].level), (7, LogSeverity::Warn));
    }

    /// Through its filter, the layer is asked about auvnet's callsites down to DEBUG and
    /// about no other crate's: Zenoh's debug spans and events are never built.
    #[test]
    fn the_filter_enables_only_auvnet_callsites() {
        use tracing_subscriber::Layer;
        let queue = Arc::new(LogQueue::new(16, RecordLogLevel::Debug));
        let subscriber = tracing_subscriber::registry()
            .with(RecordLayer::new(queue.clone()).with_filter(recorded_callsites()));
        tracing::subscriber::with_default(subscriber, || {
            assert!(tracing::enabled!(target: "auvnet_nodes::auv", tracing::Level::DEBUG));
            assert!(tracing::enabled!(target: "auvnet", tracing::Level::INFO));
            assert!(!tracing::enabled!(target: "auvnet_nodes::auv", tracing::Level::TRACE));
            assert!(!tracing::enabled!(target: "zenoh::net::routing", tracing::Level::DEBUG));
            assert!(!tracing::enabled!(target: "zenoh", tracing::Level::ERROR));
            assert!(
                tracing::span!(target: "zenoh::net", tracing::Level::DEBUG, "route").is_disabled()
            );
            tracing::debug!(target: "auvnet_nodes::auv", "ours");
            tracing::error!(target: "zenoh::net", "not ours");
        });
        let lines = queue.drain(10);
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert_eq!(lines[0].message, "ours");
    }

    #[test]
    fn long_text_is_cut_at_a_character_boundary() {
        let text = "é".repeat(wire::MAX_LOG_TEXT);
        let cut = truncated(text);
        assert!(cut.len() <= wire::MAX_LOG_TEXT && cut.len() > wire::MAX_LOG_TEXT - 2);
        assert!(cut.chars().all(|c| c == 'é'));
    }
}
