//! auvnet's distributed runtime: one process per node over Zenoh.
//!
//! Every node is a deterministic core (a state machine driven by decoded messages and a
//! clock passed in) inside a thin Zenoh shell that subscribes, decodes with the `msgs`
//! codec, feeds the core and publishes what it asks for:
//!
//! | node | core | shell |
//! |---|---|---|
//! | source | [`schedule`]: lockstep pings with a per-scan deadline | [`source`] |
//! | world | [`sensing`]: pairs pings with reported poses | [`world`] |
//! | auv | [`inbox`] + `auvnet_science::agent::AuvAgent` | [`auv`] |
//! | channel | [`routing`]: the scenario's link model, decided scan by scan | [`channel`] |
//! | recorder | [`recording`]: the engine's `ScanRecord`s | [`recorder`] |
//! | modem bridge | [`bridge::Bridge`]: slots, compact frames, de-duplication, counts | `bridge::run` |
//!
//! [`convert`] maps the science's types to the wire's and back, [`frame`] puts a report
//! through the compact modem frame (the science's `ReportCarrier` for
//! `link.encoding = "compact"`); `net` holds what the
//! shells share (Zenoh configuration from the command line, the scenario arguments,
//! publishing with sequence numbers, decoding with counters, membership by liveliness);
//! [`nodelog`] copies each node's own log lines into the recording;
//! [`admission`] is what every message is checked against before a core sees it, and
//! [`limits`] what a scenario is checked against before any node starts; `resume` the
//! checkpoints with which a source, world or channel is restarted mid-run, `journal` the
//! recorder's; `secure` the
//! credentials, access-control policy and mutual TLS of `--secure` runs. The shells are
//! behind the default `runtime` feature: without it the crate is the cores alone.
//!
//! The scan protocol: every node declares its subscribers, then its liveliness token, and
//! waits until it sees the tokens of the whole run (source, world, channel, recorder and
//! every AUV). Each AUV then publishes its navigation "done with scan 0" (its start pose).
//! The source pings scan k when every live AUV is done with scan k - 1 (or the deadline
//! passed); the world draws each AUV's contacts of scan k from the pose it reported; each
//! AUV sends its report to the channel, which decides the scan's deliveries with the link
//! model and tells each AUV which reports to fuse at k; each AUV fuses its own and those,
//! plans, and publishes its summary, plan and navigation "done with scan k". The recorder
//! writes the files when every scan is complete (or, with an AUV dead or behind, when the
//! source announces the end of the schedule), and the other nodes stop when its token goes.
//! With `--modem` a bridge per AUV (`modem-<i>`) takes the channel's place: each AUV's
//! report goes out through its own modem, and each AUV fuses a scan when every peer's
//! report of it came through its modem, or at its deadline.

pub mod admission;
#[cfg(feature = "runtime")]
pub mod auv;
pub mod bridge;
#[cfg(feature = "runtime")]
pub mod channel;
pub mod convert;
pub mod frame;
#[cfg(feature = "runtime")]
pub mod garbage;
pub mod inbox;
#[cfg(feature = "runtime")]
pub mod journal;
pub mod limits;
#[cfg(feature = "runtime")]
pub mod live;
#[cfg(feature = "runtime")]
pub mod net;
#[cfg(feature = "runtime")]
pub mod nodelog;
#[cfg(feature = "runtime")]
pub mod recorder;
pub mod recording;
pub mod rejoin;
#[cfg(feature = "runtime")]
pub mod resume;
pub mod routing;
pub mod schedule;
#[cfg(feature = "runtime")]
pub mod secure;
pub mod sensing;
#[cfg(feature = "runtime")]
pub mod source;
#[cfg(feature = "runtime")]
pub mod world;

#[cfg(feature = "runtime")]
pub use net::{NodeArgs, NodeConfig, NodeError, ZenohArgs};
