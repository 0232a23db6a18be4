//! The bridge's shell: Zenoh on one side (its AUV's reports in; the peers' reports and
//! the counts out), an `auvnet_modem::Modem` on the other. Nothing here waits on the
//! modem: sends are handed over, fates and frames come back as events.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use auvnet_modem::{
    Counters, Destination, Device, DriverConfig, DriverEvent, Modem, OutgoingFrame, Protocol,
    Reconnect, SendFate,
};
use auvnet_msgs::{self as wire, DecodeStats, NodeName, Topic};
use tokio::sync::watch;
use zenoh::Session;

use super::{Bridge, Outcome, PeerCounts};
use crate::admission::{Reason, Rejections};
use crate::convert::{report_from_wire, report_to_wire};
use crate::frame::CompactFrame;
use crate::net::{
    shutdown_requested, sleep_until, Event, Inbound, Intake, Membership, NodeArgs, NodeConfig,
    NodeError, Outbox,
};

/// `auvnet-modem`'s own flags (besides the Zenoh flags and the run's).
#[derive(Debug, Clone, clap::Args)]
pub struct BridgeArgs {
    /// The AUV on whose hull this modem is.
    #[arg(long)]
    pub auv: u32,
    /// evologics, whoi or udp.
    #[arg(long)]
    pub protocol: Protocol,
    /// `tcp:HOST:PORT`, `serial:PATH[:BAUD]` or `udp:BIND[,ADDR=HOST:PORT]...`.
    #[arg(long)]
    pub device: Device,
    /// The TDMA slot, milliseconds: AUV i sends i slots after its report of the scan.
    /// Default: the scenario's `link.acoustic.tdma` slot and guard, scaled as the scan is
    /// to the wall clock (divided by --warp in real time; by the scan period over
    /// --scan-deadline-ms in lockstep), else an eighth of the scan deadline shared by the
    /// fleet.
    #[arg(long)]
    pub slot_ms: Option<u64>,
}

#[derive(Debug, Clone)]
pub struct BridgeConfig {
    pub node: NodeConfig,
    pub auv: u32,
    pub protocol: Protocol,
    pub device: Device,
    /// Its send offset after its AUV's report: `auv` slots.
    pub offset: Duration,
}

impl crate::net::OfRun for BridgeConfig {
    fn run_config(&self) -> &NodeConfig {
        &self.node
    }
}

impl BridgeConfig {
    pub fn load(node: &NodeArgs, args: &BridgeArgs) -> Result<Self, NodeError> {
        let mut node_args = node.clone();
        node_args.modem = true;
        let node = NodeConfig::load(&node_args)?;
        let fleet = node.fleet().len() as u32;
        if args.auv >= fleet {
            return Err(NodeError::Output(format!(
                "--auv {}: the fleet has {fleet} AUVs",
                args.auv
            )));
        }
        let tdma = node
            .scenario
            .link
            .as_ref()
            .and_then(|l| l.acoustic.as_ref())
            .and_then(|a| a.tdma);
        let slot = super::tdma_slot(
            args.slot_ms,
            tdma,
            node.scan_deadline,
            node.scenario.target.scan_period_s,
            fleet,
        )
        .map_err(NodeError::Output)?;
        let offset = slot.checked_mul(args.auv).ok_or_else(|| {
            NodeError::Output(format!(
                "link.acoustic.tdma / --slot-ms: a slot of {slot:?} times --auv {} overflows",
                args.auv
            ))
        })?;
        Ok(Self {
            offset,
            auv: args.auv,
            protocol: args.protocol,
            device: args.device.clone(),
            node,
        })
    }
}

/// What the bridge did.
#[derive(Debug, Clone, Default)]
pub struct BridgeReport {
    pub counts: BTreeMap<u32, PeerCounts>,
    /// Its modem driver's counts (the line to the modem: checksums, garbage, resends, ...).
    pub driver: wire::ModemDriverCounts,
    pub unframed: u64,
    pub strangers: u64,
    pub out_of_window: u64,
    pub decode: DecodeStats,
    pub rejected: Rejections,
    pub overflowed: u64,
}

/// The driver's counts the recorder gets, from the runner's status.
fn driver_counts(c: &Counters) -> wire::ModemDriverCounts {
    wire::ModemDriverCounts {
        connects: c.connects,
        link_lost: c.link_lost,
        not_connected: c.not_connected,
        timed_out: c.timed_out,
        rejected_error: c.rejected_error,
        rejected_busy: c.rejected_busy,
        resends: c.resends,
        modem_errors: c.modem_errors,
        reboots: c.reboots,
        bad_crc: c.bad_crc,
        packet_timeouts: c.packet_timeouts,
        bad_checksum: c.bad_checksum,
        garbage: c.garbage,
        malformed: c.malformed,
        overlong: c.overlong,
        unexpected: c.unexpected,
    }
}

fn stats(auv: u32, bridge: &Bridge, modem: &Modem) -> wire::ModemStats {
    wire::ModemStats {
        auv,
        peers: bridge.counts().values().copied().collect(),
        driver: driver_counts(&modem.status().counters),
    }
}

fn outcome(fate: &SendFate) -> Outcome {
    match fate {
        SendFate::Sent => Outcome::Sent,
        SendFate::Delivered => Outcome::Acknowledged,
        _ => Outcome::Failed,
    }
}

/// Runs the bridge of AUV `config.auv` until the recorder is gone, or shutdown.
pub async fn run(
    config: BridgeConfig,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<BridgeReport, NodeError> {
    let node = &config.node;
    let id = config.auv;
    let me = NodeName::modem(id);
    let address = Bridge::address_of(id)
        .ok_or_else(|| NodeError::Output(format!("AUV {id} has no acoustic address")))?;
    let mut modem = Modem::spawn(
        DriverConfig::new(config.protocol, address),
        config.device.clone(),
        Reconnect::default(),
    )
    .map_err(|e| NodeError::Output(format!("--device {}: {e}", config.device)))?;
    let frame = CompactFrame::for_scenario(&node.scenario, modem.max_payload())
        .map_err(|e| NodeError::Output(e.to_string()))?;
    tracing::info!(
        protocol = %config.protocol,
        device = %config.device,
        frame_bytes = frame.frame_bytes(),
        max_contacts = frame.max_contacts(),
        offset_ms = config.offset.as_millis() as u64,
        "modem bridge"
    );
    // Its AUV's replay depth (0 without `link.acoustic`), so that the bridge drops what the
    // AUV would refuse.
    let depth = node.mission()?.link.replay_depth();
    let mut bridge = Bridge::new(id, node.fleet(), frame, config.offset, depth);
    let keys = [Topic::Report { auv: id }.key(&node.run)];
    let mut inbound = Inbound::declare(&session, &node.run, &keys, &me, &node.members()).await?;
    let mut out = Outbox::new(session.clone(), node, me);
    let mut members = Membership::new(node.members());
    let mut intake = Intake::new(node);
    let mut modem_open = true;
    // The driver's counts change without an event (a garbled line, a resend): the recorder
    // gets them when they do, not only with the next frame.
    let mut status = modem.status_watch();
    let mut status_open = true;
    let mut driver_published = wire::ModemDriverCounts::default();
    loop {
        if members.complete() && !members.is_alive(&NodeName::recorder()) {
            break;
        }
        let mut changed = false;
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            _ = sleep_until(bridge.due()) => {
                for send in bridge.poll(Instant::now()) {
                    let frame = OutgoingFrame {
                        destination: Destination::Broadcast,
                        payload: send.frame,
                        ack: false,
                    };
                    if let Err(error) = modem.send(frame) {
                        tracing::warn!(scan = send.scan, %error, "the modem refused the frame");
                        bridge.on_outcome(Outcome::Failed);
                    }
                    changed = true;
                }
            }
            event = modem.next_event(), if modem_open => match event {
                None => {
                    tracing::warn!("the modem runner stopped");
                    modem_open = false;
                }
                Some(DriverEvent::Received(frame)) => {
                    if let Some(report) = bridge.on_frame(frame.source, &frame.payload) {
                        let topic = Topic::ModemReport { to: id, from: report.auv };
                        out.put(&topic, report.scan, report_to_wire(&report)).await?;
                    }
                    changed = true;
                }
                Some(DriverEvent::Finished { fate, .. }) => {
                    if !matches!(fate, SendFate::Sent | SendFate::Delivered) {
                        tracing::debug!(?fate, "a frame not sent");
                    }
                    bridge.on_outcome(outcome(&fate));
                    changed = true;
                }
                Some(DriverEvent::Disconnected { reason }) => {
                    tracing::warn!(%reason, "modem link lost; reconnecting");
                }
                Some(DriverEvent::Connected) => tracing::info!("modem connected"),
                Some(_) => {}
            },
            seen = status.changed(), if status_open => match seen {
                Ok(()) => {
                    let driver = driver_counts(&status.borrow_and_update().counters);
                    changed = driver != driver_published;
                }
                Err(_) => status_open = false,
            },
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: topic @ Topic::Report { auv }, bytes }) => {
                    let Some(m) = intake.take::<wire::ContactReport>(&topic, &bytes) else {
                        continue;
                    };
                    if m.body.auv != auv || auv != id {
                        intake.refuse(Reason::WrongId);
                        continue;
                    }
                    if intake.admit(intake.plausible.report(&m.body)).is_none() {
                        continue;
                    }
                    intake.admit(bridge.on_report(report_from_wire(&m.body), Instant::now()));
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => {
                    intake.refuse(Reason::UnexpectedKey);
                }
                Some(Event::Member { node: who, alive }) => {
                    if members.on_member(who, alive) {
                        tracing::info!("every node is up: ready");
                        changed = true;
                    }
                }
            },
        }
        if changed && members.complete() {
            // Cumulative, so the latest one the recorder has is all it needs.
            let stats = stats(id, &bridge, &modem);
            driver_published = stats.driver;
            out.put(&Topic::ModemStats { auv: id }, 0, stats).await?;
        }
    }
    let driver = driver_counts(&modem.status().counters);
    modem.shutdown().await;
    inbound.add_door_counts(&mut intake);
    Ok(BridgeReport {
        counts: bridge.counts().clone(),
        driver,
        unframed: bridge.unframed,
        strangers: bridge.strangers,
        out_of_window: bridge.out_of_window,
        decode: intake.decode,
        rejected: intake.rejected,
        overflowed: inbound.overflowed(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Flags {
        #[command(flatten)]
        node: NodeArgs,
        #[command(flatten)]
        bridge: BridgeArgs,
    }

    fn offset(extra: &[&str]) -> Duration {
        let scenario = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../launch/scenarios/collab13.toml"
        );
        let mut argv = vec![
            "auvnet-modem",
            "--scenario",
            scenario,
            "--auv",
            "2",
            "--protocol",
            "udp",
            "--device",
            "udp:127.0.0.1:1",
            "--set",
            "fleet.size=3",
        ];
        argv.extend_from_slice(extra);
        let flags = Flags::try_parse_from(argv).unwrap();
        BridgeConfig::load(&flags.node, &flags.bridge)
            .unwrap()
            .offset
    }

    /// The scenario's `link.acoustic.tdma` sets AUV 2's send offset, two slots, in
    /// lockstep (the 60 s scan in --scan-deadline-ms) and in real time (over --warp).
    #[test]
    fn the_send_offset_comes_from_the_scenarios_tdma_in_lockstep_and_real_time() {
        let tdma = [
            "--set",
            "link.acoustic.tdma.slot_s=4.0",
            "--set",
            "link.acoustic.tdma.guard_s=0.5",
        ];
        let lockstep = [&tdma[..], &["--scan-deadline-ms", "3000"]].concat();
        assert_eq!(offset(&lockstep), Duration::from_millis(2 * 225));
        let realtime = [&tdma[..], &["--realtime", "--warp", "10"]].concat();
        assert_eq!(offset(&realtime), Duration::from_millis(2 * 450));
        let given = [&lockstep[..], &["--slot-ms", "100"]].concat();
        assert_eq!(offset(&given), Duration::from_millis(200));
        // No TDMA: an eighth of the 2.4 s deadline over three AUVs, twice.
        assert_eq!(
            offset(&["--scan-deadline-ms", "2400"]),
            Duration::from_millis(200)
        );
    }
}
