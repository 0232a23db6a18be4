//! Restarting the source, the world and the channel mid-run: their checkpoints and the
//! flags that ask for them.
//!
//! With `--checkpoint DIR` each writes its state to `DIR/<node>.json` (a temporary file
//! renamed over the last, so a kill leaves the old state or the new, never half) before it
//! publishes what the state change asks for, together with those publications: write-ahead,
//! so that a node killed between the two publishes them again when it comes back (every
//! receiver refuses a repeat as a duplicate). Started again with `--rejoin`, the node takes
//! up its checkpoint ([`crate::schedule::Schedule::resumed`],
//! [`crate::sensing::Sensing::resumed`], [`crate::routing::Router::resumed`]), republishes
//! the pending publications, and counts the run as started (it does not wait for every
//! member's token again: an AUV may be down). What it missed while it was down comes back
//! from the AUVs, which publish their last navigation and their last report again when
//! they see a source, world or channel token come back, and, for the world, from the
//! source's answer on the ping's key (the last ping). Without a checkpoint file (killed
//! before its first), a node starts as at the beginning, which is where it was.
//!
//! The state is JSON (`serde_json`, floats round-tripping), tagged with the run, seed and
//! node: a file of another run is logged and left aside.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::net::{NodeConfig, NodeError};

/// How a source, world or channel starts: where it checkpoints, and whether it is
/// restarted mid-run.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Resume {
    /// A folder where the node writes its state before each publication
    /// (DIR/<node>.json), read on a --rejoin.
    #[arg(long, value_name = "DIR")]
    pub checkpoint: Option<PathBuf>,
    /// It was restarted mid-run: it takes up its checkpoint (with --checkpoint) and goes on.
    #[arg(long, requires = "checkpoint")]
    pub rejoin: bool,
}

/// A checkpoint file's contents.
#[derive(Debug, Serialize, Deserialize)]
struct Tagged<T> {
    run: String,
    seed: u64,
    node: String,
    state: T,
}

/// The checkpoint file of node `node` in `dir`.
pub fn path(dir: &Path, node: &str) -> PathBuf {
    dir.join(format!("{node}.json"))
}

/// Writes `bytes` to `path` through a temporary file beside it renamed over it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), NodeError> {
    let err = |source| NodeError::Write {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

impl Resume {
    /// Writes node `node`'s `state`, if the node checkpoints.
    pub fn save<T: Serialize>(
        &self,
        config: &NodeConfig,
        node: &str,
        state: &T,
    ) -> Result<(), NodeError> {
        let Some(dir) = &self.checkpoint else {
            return Ok(());
        };
        let file = Tagged {
            run: config.run.to_string(),
            seed: config.seed,
            node: node.to_owned(),
            state,
        };
        let bytes = serde_json::to_vec(&file).map_err(|e| NodeError::Output(e.to_string()))?;
        write_atomic(&path(dir, node), &bytes)
    }

    /// Node `node`'s state to take up: its checkpoint, on a `--rejoin`, if there is one of
    /// this run. A file that cannot be read, does not decode or is another run's or node's
    /// is an error naming it.
    pub fn load<T: DeserializeOwned>(
        &self,
        config: &NodeConfig,
        node: &str,
    ) -> Result<Option<T>, NodeError> {
        let Some(dir) = self.checkpoint.as_ref().filter(|_| self.rejoin) else {
            return Ok(None);
        };
        let path = path(dir, node);
        // A missing file is a node that died before its first publication (it writes the
        // checkpoint first): it has nothing to take up. A file that is there but cannot be
        // used is refused: starting afresh mid-run would republish scans the fleet has
        // left, and the run would go on with wrong records and a clean exit.
        let refuse = |why: String| {
            NodeError::Output(format!(
                "{node} checkpoint {}: {why} (remove it to start this node afresh)",
                path.display()
            ))
        };
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                tracing::warn!(path = %path.display(), "no checkpoint: starting from the beginning");
                return Ok(None);
            }
            Err(e) => return Err(refuse(format!("unreadable: {e}"))),
        };
        match serde_json::from_slice::<Tagged<T>>(&bytes) {
            Ok(f) if f.run == config.run.as_str() && f.seed == config.seed && f.node == node => {
                Ok(Some(f.state))
            }
            Ok(f) => Err(refuse(format!(
                "written by {} of run {} seed {}, not {node} of run {} seed {}",
                f.node, f.run, f.seed, config.run, config.seed
            ))),
            Err(e) => Err(refuse(format!("undecodable: {e}"))),
        }
    }
}

/// The last scan the source pinged, from its answer to a plain query on the ping's key
/// (no `for`: it waits for nobody); None if no source answers within `wait`.
pub async fn last_ping(
    session: &zenoh::Session,
    config: &NodeConfig,
    intake: &mut crate::net::Intake,
    wait: std::time::Duration,
) -> Result<Option<u64>, NodeError> {
    use auvnet_msgs::{NodeName, Ping, Topic};
    let replies = session
        .get(Topic::Ping.key(&config.run))
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(wait)
        .await
        .map_err(crate::net::zerr)?;
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes();
        let Some(m) = intake.take::<Ping>(&Topic::Ping, &bytes) else {
            continue;
        };
        if m.header.sender != NodeName::source() {
            intake.refuse(crate::admission::Reason::WrongSender);
            continue;
        }
        if m.header.scan > config.scenario.scans {
            intake.refuse(crate::admission::Reason::OutOfWindow);
            continue;
        }
        return Ok(Some(m.header.scan));
    }
    Ok(None)
}
