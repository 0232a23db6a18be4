//! The modem benchmark behind `auvnet bench modem`: for each protocol, two drivers on
//! loopback (EvoLogics and WHOI through the emulator over a medium with no delay, UDP
//! directly), timed end to end. `latency` is from `send` to the frame's arrival at the
//! peer, one frame at a time, and `ack_latency` to its `Delivered`: with a medium that
//! adds nothing, both are what the drivers, the emulator and loopback add per frame.
//! `frames_per_second` is unacknowledged frames with up to `window` in flight.

use std::collections::HashMap;
use std::net::{SocketAddr, UdpSocket as StdUdpSocket};
use std::time::Duration;

use serde::Serialize;
use thiserror::Error;
use tokio::time::Instant;

use crate::device::{Device, DeviceError, UdpDevice};
use crate::driver::{
    Destination, DriverConfig, DriverEvent, ModemState, OutgoingFrame, Protocol, SendError,
    SendFate,
};
use crate::emulator::server::EmulatedProtocol;
use crate::emulator::{
    Emulator, EmulatorConfig, EmulatorHandle, PerfectMedium, Positions, SimClock,
};
use crate::runner::{Modem, Reconnect};
use crate::{evologics, whoi};

/// What to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchConfig {
    /// Unacknowledged frames timed for throughput.
    pub frames: usize,
    /// Acknowledged frames timed one at a time for latency.
    pub latency_frames: usize,
    pub payload_bytes: usize,
    /// Frames in flight at most in the throughput run.
    pub window: usize,
    /// Every phase of every protocol must end within this.
    pub timeout: Duration,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            frames: 2000,
            latency_frames: 200,
            payload_bytes: 32,
            window: 8,
            timeout: Duration::from_secs(60),
        }
    }
}

/// Microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Latency {
    pub mean_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Latency {
    fn of(mut samples: Vec<f64>) -> Self {
        if samples.is_empty() {
            return Self::default();
        }
        samples.sort_by(f64::total_cmp);
        let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
        Self {
            mean_us: samples.iter().sum::<f64>() / samples.len() as f64,
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us: samples[samples.len() - 1],
        }
    }
}

/// One protocol's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PathBench {
    pub protocol: Protocol,
    /// What the frames went through.
    pub path: &'static str,
    pub payload_bytes: usize,
    pub frames: usize,
    pub received: usize,
    pub seconds: f64,
    pub frames_per_second: f64,
    pub latency_frames: usize,
    pub delivered: usize,
    pub latency: Latency,
    pub ack_latency: Latency,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    pub results: Vec<PathBench>,
}

#[derive(Debug, Error)]
pub enum BenchError {
    #[error("bench setup: {0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("{protocol}: {what} did not finish within {timeout:?}")]
    Timeout {
        protocol: Protocol,
        what: &'static str,
        timeout: Duration,
    },
    #[error("{protocol}: send refused: {error}")]
    Refused {
        protocol: Protocol,
        error: SendError,
    },
    #[error("{protocol}: frame {seq} ended {fate:?}")]
    Lost {
        protocol: Protocol,
        seq: u64,
        fate: SendFate,
    },
    #[error("bench config: {0}")]
    Config(String),
}

/// Every protocol in turn.
pub async fn bench_modems(config: &BenchConfig) -> Result<BenchReport, BenchError> {
    let mut results = Vec::new();
    for protocol in Protocol::ALL {
        results.push(bench_protocol(protocol, config).await?);
    }
    Ok(BenchReport { results })
}

struct Pair {
    a: Modem,
    b: Modem,
    _emulator: Option<EmulatorHandle>,
}

fn free_udp_ports() -> std::io::Result<[SocketAddr; 2]> {
    // Bound and released at once: the ports are free for the drivers a moment later.
    let a = StdUdpSocket::bind("127.0.0.1:0")?;
    let b = StdUdpSocket::bind("127.0.0.1:0")?;
    Ok([a.local_addr()?, b.local_addr()?])
}

async fn pair(protocol: Protocol, config: &BenchConfig) -> Result<Pair, BenchError> {
    let reconnect = Reconnect::default();
    let loopback = SocketAddr::from(([127, 0, 0, 1], 0));
    let emulated = match protocol {
        Protocol::Evologics => Some(EmulatedProtocol::Evologics(
            evologics::ModemConfig::default(),
        )),
        Protocol::Whoi => Some(EmulatedProtocol::Whoi(whoi::ModemConfig::default())),
        Protocol::Udp => None,
    };
    if let Some(emulated) = emulated {
        let emulator = Emulator::start(
            EmulatorConfig::new(emulated, 2, loopback),
            Box::new(PerfectMedium::new(0.0)),
            Positions::new(vec![auvnet_science::Vec2::zeros(); 2]),
            SimClock::start(1.0).map_err(BenchError::Config)?,
        )
        .await?;
        let modem = |i: usize| -> Result<Modem, BenchError> {
            let mut driver = DriverConfig::new(protocol, emulator.addresses()[i]);
            if let DriverConfig::Whoi(c) = &mut driver {
                c.rate = whoi::RATES
                    .iter()
                    .position(|&(bytes, frames)| bytes * frames >= config.payload_bytes)
                    .and_then(|r| u8::try_from(r).ok())
                    .unwrap_or(5);
            }
            let addr = emulator.local_addrs()[i];
            let device = Device::Tcp {
                host: addr.ip().to_string(),
                port: addr.port(),
            };
            Ok(Modem::spawn(driver, device, reconnect)?)
        };
        let (a, b) = (modem(0)?, modem(1)?);
        return Ok(Pair {
            a,
            b,
            _emulator: Some(emulator),
        });
    }
    let [sa, sb] = free_udp_ports()?;
    let device = |bind, peer_address, peer| {
        Device::Udp(UdpDevice {
            bind,
            peers: [(peer_address, peer)].into_iter().collect(),
        })
    };
    let a = Modem::spawn(DriverConfig::new(protocol, 1), device(sa, 2, sb), reconnect)?;
    let b = Modem::spawn(DriverConfig::new(protocol, 2), device(sb, 1, sa), reconnect)?;
    Ok(Pair {
        a,
        b,
        _emulator: None,
    })
}

async fn ready(modem: &Modem) {
    let mut watch = modem.status_watch();
    while watch.borrow_and_update().state != ModemState::Ready {
        if watch.changed().await.is_err() {
            return;
        }
    }
}

fn payload(seq: u64, len: usize) -> Vec<u8> {
    let mut p = seq.to_be_bytes().to_vec();
    p.resize(len.max(8), 0x5A);
    p
}

fn seq_of(payload: &[u8]) -> Option<u64> {
    Some(u64::from_be_bytes(payload.get(..8)?.try_into().ok()?))
}

/// One protocol: latency one frame at a time, then throughput.
pub async fn bench_protocol(
    protocol: Protocol,
    config: &BenchConfig,
) -> Result<PathBench, BenchError> {
    if config.payload_bytes < 8 {
        return Err(BenchError::Config(
            "payload_bytes must be at least 8".into(),
        ));
    }
    let timeout = |what| BenchError::Timeout {
        protocol,
        what,
        timeout: config.timeout,
    };
    let mut p = pair(protocol, config).await?;
    tokio::time::timeout(config.timeout, async {
        ready(&p.a).await;
        ready(&p.b).await;
    })
    .await
    .map_err(|_| timeout("start-up"))?;
    let to_b = |seq, ack| OutgoingFrame {
        destination: Destination::Unicast(2),
        payload: payload(seq, config.payload_bytes),
        ack,
    };

    let (mut latency, mut ack_latency) = (Vec::new(), Vec::new());
    let phase = tokio::time::timeout(config.timeout, async {
        for seq in 0..config.latency_frames as u64 {
            let t0 = Instant::now();
            let id = p.a.send(to_b(seq, true)).map_err(|error| BenchError::Refused { protocol, error })?;
            let (mut arrived, mut acked) = (false, false);
            while !(arrived && acked) {
                tokio::select! {
                    Some(e) = p.a.next_event() => if let DriverEvent::Finished { id: done, fate } = e {
                        if done == id {
                            if fate != SendFate::Delivered {
                                return Err(BenchError::Lost { protocol, seq, fate });
                            }
                            ack_latency.push(t0.elapsed().as_secs_f64() * 1e6);
                            acked = true;
                        }
                    },
                    Some(e) = p.b.next_event() => if let DriverEvent::Received(f) = e {
                        if seq_of(&f.payload) == Some(seq) && !arrived {
                            latency.push(t0.elapsed().as_secs_f64() * 1e6);
                            arrived = true;
                        }
                    },
                }
            }
        }
        Ok(())
    })
    .await;
    phase.map_err(|_| timeout("the latency run"))??;

    let t0 = Instant::now();
    let mut in_flight: HashMap<crate::driver::SendId, u64> = HashMap::new();
    let (mut next, mut received) = (0u64, 0usize);
    let frames = config.frames as u64;
    let phase = tokio::time::timeout(config.timeout, async {
        while received < config.frames {
            while next < frames && in_flight.len() < config.window.max(1) {
                match p.a.send(to_b(next, false)) {
                    Ok(id) => {
                        in_flight.insert(id, next);
                        next += 1;
                    }
                    Err(SendError::QueueFull(_)) => break,
                    Err(error) => return Err(BenchError::Refused { protocol, error }),
                }
            }
            tokio::select! {
                Some(e) = p.a.next_event() => if let DriverEvent::Finished { id, fate } = e {
                    if let Some(seq) = in_flight.remove(&id) {
                        if fate != SendFate::Sent {
                            return Err(BenchError::Lost { protocol, seq, fate });
                        }
                    }
                },
                Some(e) = p.b.next_event() => if let DriverEvent::Received(_) = e {
                    received += 1;
                },
            }
        }
        Ok(())
    })
    .await;
    phase.map_err(|_| timeout("the throughput run"))??;
    let seconds = t0.elapsed().as_secs_f64();
    let result = PathBench {
        protocol,
        path: match protocol {
            Protocol::Udp => "driver -> UDP loopback -> driver",
            _ => "driver -> TCP -> emulator (no delay) -> TCP -> driver",
        },
        payload_bytes: config.payload_bytes,
        frames: config.frames,
        received,
        seconds,
        frames_per_second: if seconds > 0.0 {
            received as f64 / seconds
        } else {
            0.0
        },
        latency_frames: config.latency_frames,
        delivered: ack_latency.len(),
        latency: Latency::of(latency),
        ack_latency: Latency::of(ack_latency),
    };
    p.a.shutdown().await;
    p.b.shutdown().await;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_statistics() {
        let l = Latency::of(vec![5.0, 1.0, 3.0, 2.0, 4.0]);
        assert_eq!((l.mean_us, l.p50_us, l.max_us), (3.0, 3.0, 5.0));
        assert_eq!(Latency::of(Vec::new()), Latency::default());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_short_run_of_every_protocol_measures_every_frame() {
        let config = BenchConfig {
            frames: 40,
            latency_frames: 10,
            payload_bytes: 24,
            window: 4,
            timeout: Duration::from_secs(20),
        };
        let report = bench_modems(&config).await.unwrap();
        assert_eq!(report.results.len(), 3);
        for r in &report.results {
            assert_eq!(r.received, 40, "{r:?}");
            assert_eq!(r.delivered, 10, "{r:?}");
            assert!(r.frames_per_second > 0.0 && r.seconds > 0.0, "{r:?}");
            assert!(
                r.latency.p50_us > 0.0 && r.latency.max_us >= r.latency.p99_us,
                "{r:?}"
            );
            assert!(r.ack_latency.mean_us >= r.latency.mean_us * 0.5, "{r:?}");
        }
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["results"][1]["protocol"], "whoi");
    }
}
