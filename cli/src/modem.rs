//! `auvnet modem-sim`: the modem emulator of a scenario's fleet (`auvnet_modem::emulator`),
//! one emulated EvoLogics or WHOI modem per AUV on consecutive TCP ports, carrying frames
//! through the scenario's link model. The vehicles are where the running fleet's
//! navigation says (over Zenoh, with `--run`), else at the scenario's start positions.

use std::net::SocketAddr;

use anyhow::{bail, Context, Result};
use auvnet_modem::emulator::{Emulator, Fault, Positions};
use auvnet_modem::Protocol;
use auvnet_msgs::{self as wire, Pattern, RunId, Topic};
use auvnet_nodes::ZenohArgs;
use auvnet_science::Vec2;
use clap::Args;

use crate::run::ScenarioArgs;

#[derive(Debug, Args)]
pub struct ModemSimArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// evologics or whoi.
    #[arg(long)]
    pub protocol: Protocol,
    /// HOST:PORT0: the modem of AUV i listens on PORT0 + i (address i + 1).
    #[arg(long)]
    pub listen: SocketAddr,
    /// How many times faster than real time the water is.
    #[arg(long, default_value_t = 1.0)]
    pub warp: f64,
    /// Seed of the link model's draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The run whose AUVs' navigation moves the modems (auvnet/<run>/auv/*/nav).
    #[arg(long)]
    pub run: Option<String>,
    /// Zenoh endpoints to connect to for --run, e.g. tcp/127.0.0.1:7447.
    #[arg(short = 'e', long = "connect")]
    pub connect: Vec<String>,
    /// Turn Zenoh's multicast scouting off (advised on loopback).
    #[arg(long = "no-multicast-scouting")]
    pub no_multicast_scouting: bool,
    /// With --run: a credentials folder (`auvnet keys init`) to join a secure run with
    /// (mutual TLS as `modem-sim`; every -e must be tls/HOST:PORT).
    #[arg(long, value_name = "DIR", requires = "run")]
    pub secure: Option<std::path::PathBuf>,
    /// A fault to inject at start, MODEM:KIND:N with KIND error, busy (the next N
    /// commands), send-error, send-busy (the next N sends), duplicate, corrupt or garble
    /// (see the emulator's `Faults`), e.g. 1:corrupt:2. Repeatable.
    #[arg(long = "fault", value_name = "MODEM:KIND:N", value_parser = parse_fault)]
    pub faults: Vec<(usize, Fault)>,
}

/// `MODEM:KIND:N`.
pub fn parse_fault(text: &str) -> Result<(usize, Fault), String> {
    let parts: Vec<&str> = text.split(':').collect();
    let [modem, kind, n] = parts[..] else {
        return Err(format!("{text:?}: expected MODEM:KIND:N"));
    };
    let modem: usize = modem
        .parse()
        .map_err(|_| format!("{text:?}: modem {modem:?} is not an index"))?;
    let n: u32 = n
        .parse()
        .map_err(|_| format!("{text:?}: count {n:?} is not a number"))?;
    let fault = match kind {
        "error" => Fault::Error(n),
        "busy" => Fault::Busy(n),
        "send-error" => Fault::SendError(n),
        "send-busy" => Fault::SendBusy(n),
        "duplicate" => Fault::Duplicate(n),
        "corrupt" => Fault::Corrupt(n),
        "garble" => Fault::Garble(n),
        other => {
            return Err(format!(
                "{text:?}: kind {other:?} is none of error, busy, send-error, send-busy, duplicate, corrupt, garble"
            ))
        }
    };
    Ok((modem, fault))
}

/// One navigation sample of the fleet (key `key`, payload `bytes`): moves AUV `i`'s
/// modem to where its `Nav` says it is, if the sample is run `run`'s, names an AUV of the
/// `fleet` under its own key, and holds a finite position. Anything else (a malformed,
/// foreign or mislabelled sample) moves nothing; returns whether it moved a modem.
pub fn follow_nav(
    positions: &Positions,
    run: &RunId,
    fleet: usize,
    key: &str,
    bytes: &[u8],
) -> bool {
    let Ok((r, Topic::Nav { auv })) = Topic::parse(key) else {
        return false;
    };
    let Ok(m) = wire::decode::<wire::Nav>(bytes) else {
        return false;
    };
    let p = m.body.pose.position;
    let ok = r == *run
        && m.body.auv == auv
        && (auv as usize) < fleet
        && p.x_m.is_finite()
        && p.y_m.is_finite();
    if ok {
        positions.set(auv as usize, Vec2::new(p.x_m, p.y_m));
    }
    ok
}

pub fn modem_sim(args: &ModemSimArgs) -> Result<()> {
    if args.protocol == Protocol::Udp {
        bail!("--protocol udp: a UDP link has no modem to emulate (use evologics or whoi)");
    }
    let scenario = args.scenario.load()?;
    let runtime = tokio::runtime::Runtime::new().context("starting the runtime")?;
    runtime.block_on(async {
        let emulator = Emulator::start_for_scenario(
            &scenario,
            args.protocol,
            args.listen,
            args.warp,
            args.seed,
        )
        .await
        .with_context(|| format!("starting the emulator on {}", args.listen))?;
        let modems = emulator.local_addrs().len();
        for &(modem, fault) in &args.faults {
            if modem >= modems {
                bail!("--fault {modem}:...: the fleet has {modems} modems");
            }
            emulator.inject(modem, fault);
        }
        for (i, at) in emulator.local_addrs().iter().enumerate() {
            println!(
                "modem of AUV {i} (address {}, {}) listening on {at}",
                emulator.addresses()[i],
                args.protocol
            );
        }
        // Zenoh only to follow a fleet: its session lives as long as the emulator.
        let mut _session = None;
        if let Some(run) = &args.run {
            let run = RunId::new(run.clone()).context("--run")?;
            let zenoh = ZenohArgs {
                mode: Some("peer".into()),
                connect: args.connect.clone(),
                no_multicast_scouting: args.no_multicast_scouting,
                secure: args.secure.clone(),
                ..ZenohArgs::default()
            };
            let session = zenoh.open(auvnet_nodes::secure::MODEM_SIM).await?;
            let positions = emulator.positions().clone();
            let fleet = scenario.auvs.len();
            let key_run = run.clone();
            let subscriber = session
                .declare_subscriber(Pattern::AllNav.key_expr(&run))
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    follow_nav(
                        &positions,
                        &key_run,
                        fleet,
                        sample.key_expr().as_str(),
                        &bytes,
                    );
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to the fleet's navigation: {e}"))?;
            _session = Some((session, subscriber));
        }
        auvnet_nodes::net::stop_signal().await;
        emulator.shutdown().await;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_msgs::{Envelope, Header, NodeName};
    use auvnet_science::scenario::Scenario;

    fn nav(run: &RunId, auv: u32, x_m: f64, y_m: f64) -> Vec<u8> {
        let header = Header {
            run: run.clone(),
            sender: NodeName::auv(auv),
            seq: 0,
            scan: 1,
            sim_time_s: 60.0,
        };
        let body = wire::Nav {
            auv,
            pose: wire::Pose {
                position: wire::Position { x_m, y_m },
                heading_rad: 0.0,
            },
            speed_mps: 2.0,
        };
        wire::encode(&Envelope::new(header, body)).unwrap()
    }

    /// With no fleet the modems are at the scenario's start positions; each AUV's
    /// navigation then moves its own modem, and nothing else does.
    #[test]
    fn the_modems_start_where_the_scenario_puts_the_auvs_and_follow_their_navigation() {
        let scenario = Scenario::default_collab13(&[("fleet.size", "3")]).unwrap();
        let positions = Positions::from_scenario(&scenario);
        let start: Vec<Vec2> = scenario.auvs.iter().map(|a| a.start()).collect();
        assert_eq!(positions.snapshot(), start);
        let run = RunId::new("r1").unwrap();
        let key = |auv: u32| Topic::Nav { auv }.key(&run);
        assert!(follow_nav(
            &positions,
            &run,
            3,
            &key(1),
            &nav(&run, 1, 100.0, -50.0)
        ));
        let mut expected = start.clone();
        expected[1] = Vec2::new(100.0, -50.0);
        assert_eq!(positions.snapshot(), expected);
        // Another run's, under another AUV's key, beyond the fleet, not finite, garbage,
        // or not navigation at all: nothing moves.
        let other = RunId::new("r2").unwrap();
        for (k, bytes) in [
            (Topic::Nav { auv: 1 }.key(&other), nav(&other, 1, 1.0, 1.0)),
            (key(2), nav(&run, 1, 1.0, 1.0)),
            (key(3), nav(&run, 3, 1.0, 1.0)),
            (key(0), nav(&run, 0, f64::NAN, 1.0)),
            (key(0), vec![0xff; 7]),
            (Topic::Report { auv: 0 }.key(&run), nav(&run, 0, 1.0, 1.0)),
        ] {
            assert!(!follow_nav(&positions, &run, 3, &k, &bytes), "{k}");
        }
        assert_eq!(positions.snapshot(), expected);
    }
}
