//! Drivers and the emulator on loopback TCP (and UDP drivers on loopback UDP), through the
//! runner that the bridge uses. Each test runs on tokio's paused clock, so emulator time
//! and the drivers' timeouts pass as fast as the events come, under a hard wall-clock
//! deadline.

use std::future::Future;
use std::net::{SocketAddr, TcpListener as StdTcpListener, UdpSocket as StdUdpSocket};
use std::time::Duration;

use auvnet_modem::emulator::server::EmulatedProtocol;
use auvnet_modem::emulator::{
    Emulator, EmulatorConfig, EmulatorHandle, Fault, LinkMedium, Medium, PerfectMedium, Positions,
    SimClock,
};
use auvnet_modem::{
    evologics, whoi, Destination, Device, DriverConfig, DriverEvent, Modem, ModemState,
    OutgoingFrame, Protocol, ReceivedFrame, Reconnect, RejectKind, SendError, SendFate, SendId,
    UdpDevice,
};
use auvnet_science::link::{AcousticLink, LinkConfig};
use auvnet_science::Vec2;

/// Runs `test` on a paused current-thread runtime in its own thread; fails the test if it
/// has not finished after `seconds` of wall-clock time.
fn with_deadline<F, Fut>(seconds: u64, test: F)
where
    F: FnOnce() -> Fut + Send + 'static,
    Fut: Future<Output = ()>,
{
    let (done, finished) = std::sync::mpsc::channel();
    let thread = std::thread::spawn(move || {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build()
            .unwrap();
        runtime.block_on(test());
        let _ = done.send(());
    });
    match finished.recv_timeout(Duration::from_secs(seconds)) {
        Ok(()) => thread.join().unwrap(),
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
            if let Err(panic) = thread.join() {
                std::panic::resume_unwind(panic);
            }
        }
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            panic!("the test did not finish within its hard timeout of {seconds} s")
        }
    }
}

const PROTOCOLS: [Protocol; 2] = [Protocol::Evologics, Protocol::Whoi];

fn emulated(protocol: Protocol) -> EmulatedProtocol {
    match protocol {
        Protocol::Evologics => EmulatedProtocol::Evologics(evologics::ModemConfig::default()),
        Protocol::Whoi => EmulatedProtocol::Whoi(whoi::ModemConfig::default()),
        Protocol::Udp => panic!("no emulated UDP modem"),
    }
}

fn positions(n: usize) -> Positions {
    Positions::new((0..n).map(|i| Vec2::new(1500.0 * i as f64, 0.0)).collect())
}

async fn emulator_at(
    protocol: Protocol,
    medium: Box<dyn Medium>,
    n: usize,
    listen: SocketAddr,
) -> EmulatorHandle {
    let config = EmulatorConfig::new(emulated(protocol), n, listen);
    Emulator::start(config, medium, positions(n), SimClock::start(1.0).unwrap())
        .await
        .unwrap()
}

async fn emulator(protocol: Protocol, medium: Box<dyn Medium>, n: usize) -> EmulatorHandle {
    emulator_at(protocol, medium, n, SocketAddr::from(([127, 0, 0, 1], 0))).await
}

fn sonar(drop_percentage: f64) -> Box<dyn Medium> {
    let config = LinkConfig {
        drop_percentage,
        acoustic: Some(AcousticLink::default()),
        ..LinkConfig::default()
    };
    Box::new(LinkMedium::new(config, 2, 21).unwrap())
}

fn reconnect() -> Reconnect {
    Reconnect {
        initial: Duration::from_millis(100),
        max: Duration::from_secs(1),
        ..Reconnect::default()
    }
}

fn device_of(addr: SocketAddr) -> Device {
    Device::Tcp {
        host: addr.ip().to_string(),
        port: addr.port(),
    }
}

fn modem_at(protocol: Protocol, address: u8, addr: SocketAddr) -> Modem {
    Modem::spawn(
        DriverConfig::new(protocol, address),
        device_of(addr),
        reconnect(),
    )
    .unwrap()
}

fn modems(protocol: Protocol, emulator: &EmulatorHandle) -> (Modem, Modem) {
    let addrs = emulator.local_addrs();
    (
        modem_at(protocol, 1, addrs[0]),
        modem_at(protocol, 2, addrs[1]),
    )
}

async fn ready(modem: &Modem) {
    let mut watch = modem.status_watch();
    while watch.borrow_and_update().state != ModemState::Ready {
        watch.changed().await.unwrap();
    }
}

async fn fate(modem: &mut Modem, id: SendId) -> SendFate {
    loop {
        match modem.next_event().await {
            Some(DriverEvent::Finished { id: done, fate }) if done == id => return fate,
            Some(_) => {}
            None => panic!("the runner stopped"),
        }
    }
}

async fn received(modem: &mut Modem) -> ReceivedFrame {
    loop {
        match modem.next_event().await {
            Some(DriverEvent::Received(f)) => return f,
            Some(_) => {}
            None => panic!("the runner stopped"),
        }
    }
}

/// The frames `modem` receives within `window` of emulator (paused tokio) time.
async fn received_within(modem: &mut Modem, window: Duration) -> Vec<ReceivedFrame> {
    let mut frames = Vec::new();
    let _ = tokio::time::timeout(window, async {
        loop {
            frames.push(received(modem).await);
        }
    })
    .await;
    frames
}

fn to(address: u8, payload: &[u8], ack: bool) -> OutgoingFrame {
    OutgoingFrame {
        destination: Destination::Unicast(address),
        payload: payload.to_vec(),
        ack,
    }
}

#[test]
fn an_acknowledged_frame_is_delivered_over_tcp() {
    for protocol in PROTOCOLS {
        with_deadline(30, move || async move {
            let emulator = emulator(protocol, sonar(0.0), 2).await;
            let (mut a, mut b) = modems(protocol, &emulator);
            ready(&a).await;
            ready(&b).await;
            let payload = b"scan 7: 3 contacts,\r\n";
            let id = a.send(to(2, payload, true)).unwrap();
            assert_eq!(fate(&mut a, id).await, SendFate::Delivered, "{protocol}");
            let got = received(&mut b).await;
            assert_eq!((got.source, got.payload.as_slice()), (1, &payload[..]));
            let status = a.status();
            assert!(status.connected);
            assert_eq!((status.counters.sends, status.counters.delivered), (1, 1));
            assert_eq!(status.info.address, Some(1));
            let stats = emulator.stats().await.unwrap();
            assert_eq!(stats.links[&(0, 1)].delivered, 1);
            assert_eq!(stats.acks_delivered, 1);
        });
    }
}

#[test]
fn through_a_lossy_medium_a_send_fails_or_times_out() {
    for protocol in PROTOCOLS {
        with_deadline(30, move || async move {
            let emulator = emulator(protocol, sonar(100.0), 2).await;
            let (mut a, mut b) = modems(protocol, &emulator);
            ready(&a).await;
            ready(&b).await;
            let id = a.send(to(2, b"lost", true)).unwrap();
            let expected = match protocol {
                Protocol::Evologics => SendFate::Failed,
                _ => SendFate::TimedOut,
            };
            assert_eq!(fate(&mut a, id).await, expected, "{protocol}");
            assert!(received_within(&mut b, Duration::from_secs(5))
                .await
                .is_empty());
        });
    }
}

#[test]
fn refused_busy_duplicated_and_undecodable_frames_are_told_and_counted() {
    for protocol in PROTOCOLS {
        with_deadline(60, move || async move {
            let emulator = emulator(protocol, Box::new(PerfectMedium::new(0.3)), 2).await;
            let (mut a, mut b) = modems(protocol, &emulator);
            ready(&a).await;
            ready(&b).await;

            emulator.inject(0, Fault::Error(1));
            let id = a.send(to(2, b"refused", true)).unwrap();
            assert!(
                matches!(
                    fate(&mut a, id).await,
                    SendFate::Rejected {
                        kind: RejectKind::Error,
                        ..
                    }
                ),
                "{protocol}"
            );

            emulator.inject(0, Fault::Busy(1));
            let id = a.send(to(2, b"busy", true)).unwrap();
            let busy = fate(&mut a, id).await;
            match protocol {
                Protocol::Evologics => {
                    assert!(matches!(
                        busy,
                        SendFate::Rejected {
                            kind: RejectKind::Busy,
                            ..
                        }
                    ))
                }
                _ => {
                    assert_eq!(busy, SendFate::Delivered);
                    assert_eq!(a.status().counters.resends, 1);
                    assert_eq!(received(&mut b).await.payload, b"busy");
                }
            }

            emulator.inject(1, Fault::Duplicate(1));
            let id = a.send(to(2, b"twice", false)).unwrap();
            assert_eq!(fate(&mut a, id).await, SendFate::Sent);
            let twice = received_within(&mut b, Duration::from_secs(5)).await;
            assert_eq!(twice.len(), 2, "{protocol}");
            assert_eq!(twice[0], twice[1]);

            emulator.inject(1, Fault::Corrupt(1));
            a.send(to(2, &[0x12, 0x34], false)).unwrap();
            assert_eq!(received(&mut b).await.payload, [0xED, 0xCB], "{protocol}");

            emulator.inject(1, Fault::Garble(1));
            a.send(to(2, b"garbled", false)).unwrap();
            assert!(received_within(&mut b, Duration::from_secs(5))
                .await
                .is_empty());
            let counters = b.status().counters;
            match protocol {
                Protocol::Evologics => assert_eq!(counters.malformed, 1),
                _ => assert_eq!(counters.bad_checksum, 1),
            }
            // Evologics refused "busy"; a Micro-Modem took it after a resend.
            let expected = if protocol == Protocol::Evologics {
                3
            } else {
                4
            };
            assert_eq!(counters.received, expected);
            assert_eq!(emulator.faults(1).await.unwrap(), Default::default());
        });
    }
}

/// `n` consecutive free TCP ports on loopback (bound and released: free a moment later).
fn free_ports(n: u16) -> u16 {
    for _ in 0..100 {
        let first = StdTcpListener::bind("127.0.0.1:0").unwrap();
        let base = first.local_addr().unwrap().port();
        if base.checked_add(n).is_none() {
            continue;
        }
        let rest: Result<Vec<_>, _> = (1..n)
            .map(|i| StdTcpListener::bind(("127.0.0.1", base + i)))
            .collect();
        if rest.is_ok() {
            return base;
        }
    }
    panic!("no {n} consecutive free ports")
}

#[test]
fn drivers_reconnect_when_the_emulator_goes_away_and_comes_back() {
    for protocol in PROTOCOLS {
        with_deadline(60, move || async move {
            let listen = SocketAddr::from(([127, 0, 0, 1], free_ports(2)));
            let first = emulator_at(protocol, Box::new(PerfectMedium::new(0.1)), 2, listen).await;
            let (mut a, mut b) = modems(protocol, &first);
            ready(&a).await;
            ready(&b).await;
            first.shutdown().await;
            for m in [&mut a, &mut b] {
                loop {
                    if let Some(DriverEvent::Disconnected { .. }) = m.next_event().await {
                        break;
                    }
                }
            }
            // While the modem is gone a send is never blocked: it ends at once.
            let id = a.send(to(2, b"nobody there", true)).unwrap();
            assert_eq!(fate(&mut a, id).await, SendFate::NotConnected);

            let second = emulator_at(protocol, Box::new(PerfectMedium::new(0.1)), 2, listen).await;
            ready(&a).await;
            ready(&b).await;
            let id = a.send(to(2, b"back", true)).unwrap();
            assert_eq!(fate(&mut a, id).await, SendFate::Delivered, "{protocol}");
            assert_eq!(received(&mut b).await.payload, b"back");
            let counters = a.status().counters;
            assert!(counters.connects >= 2, "{counters:?}");
            assert_eq!(counters.not_connected, 1);

            // A modem that drops its host in the middle of things.
            second.disconnect(0);
            loop {
                if let Some(DriverEvent::Disconnected { .. }) = a.next_event().await {
                    break;
                }
            }
            ready(&a).await;
            let id = a.send(to(2, b"again", true)).unwrap();
            assert_eq!(fate(&mut a, id).await, SendFate::Delivered);
            a.shutdown().await;
            b.shutdown().await;
        });
    }
}

#[test]
fn a_runner_with_no_modem_never_blocks_its_caller() {
    with_deadline(30, || async {
        let port = free_ports(1);
        let device = Device::Tcp {
            host: "127.0.0.1".into(),
            port,
        };
        let mut modem = Modem::spawn(
            DriverConfig::new(Protocol::Evologics, 1),
            device,
            reconnect(),
        )
        .unwrap();
        assert!(matches!(
            modem.next_event().await,
            Some(DriverEvent::Disconnected { .. })
        ));
        let sender = modem.sender();
        for _ in 0..5 {
            let id = sender.send(to(2, b"x", false)).unwrap();
            assert_eq!(fate(&mut modem, id).await, SendFate::NotConnected);
        }
        assert_eq!(
            sender.send(to(2, &[0; 65], false)),
            Err(SendError::TooLong { len: 65, max: 64 })
        );
        assert_eq!(modem.status().state, ModemState::Disconnected);
        assert_eq!(modem.status().counters.not_connected, 5);
        modem.shutdown().await;
    });
}

#[test]
fn udp_drivers_carry_and_acknowledge_frames() {
    with_deadline(30, || async {
        let sockets: Vec<SocketAddr> = (0..3)
            .map(|_| {
                StdUdpSocket::bind("127.0.0.1:0")
                    .unwrap()
                    .local_addr()
                    .unwrap()
            })
            .collect();
        let spawn = |i: usize| {
            let peers = (0..3)
                .filter(|&j| j != i)
                .map(|j| ((j + 1) as u8, sockets[j]))
                .collect();
            let device = Device::Udp(UdpDevice {
                bind: sockets[i],
                peers,
            });
            Modem::spawn(
                DriverConfig::new(Protocol::Udp, (i + 1) as u8),
                device,
                reconnect(),
            )
            .unwrap()
        };
        let mut m: Vec<Modem> = (0..3).map(spawn).collect();
        for modem in &m {
            ready(modem).await;
        }
        let id = m[0].send(to(2, b"to two", true)).unwrap();
        assert_eq!(fate(&mut m[0], id).await, SendFate::Delivered);
        let got = received(&mut m[1]).await;
        assert_eq!((got.source, got.payload.as_slice()), (1, &b"to two"[..]));
        let id = m[2].send(OutgoingFrame {
            destination: Destination::Broadcast,
            payload: b"all".to_vec(),
            ack: false,
        });
        assert_eq!(fate(&mut m[2], id.unwrap()).await, SendFate::Sent);
        for i in [0, 1] {
            let got = received(&mut m[i]).await;
            assert_eq!((got.source, got.destination), (3, Destination::Broadcast));
        }
        // A peer that is not there: the acknowledgement never comes.
        drop(m.remove(1));
        let id = m[0].send(to(2, b"gone", true)).unwrap();
        assert_eq!(fate(&mut m[0], id).await, SendFate::TimedOut);
        assert_eq!(m[0].status().counters.resends, 2);
    });
}

#[test]
fn the_emulator_of_a_scenario_loses_what_the_link_model_loses() {
    with_deadline(60, || async {
        use auvnet_science::link::{LinkModel, Transmission};
        use auvnet_science::scenario::Scenario;
        let scenario = Scenario::default_collab13(&[("link.drop_percentage", "40")]).unwrap();
        let seed = 13;
        let listen = SocketAddr::from(([127, 0, 0, 1], 0));
        let emulator =
            Emulator::start_for_scenario(&scenario, Protocol::Evologics, listen, 1.0, seed)
                .await
                .unwrap();
        assert_eq!(emulator.local_addrs().len(), scenario.auvs.len());
        assert_eq!(emulator.addresses(), &[1, 2]);
        let (mut a, mut b) = modems(Protocol::Evologics, &emulator);
        ready(&a).await;
        ready(&b).await;
        let frames = 120u64;
        for k in 0..frames {
            let id = a.send(OutgoingFrame {
                destination: Destination::Broadcast,
                payload: k.to_be_bytes().to_vec(),
                ack: false,
            });
            assert_eq!(fate(&mut a, id.unwrap()).await, SendFate::Sent);
        }
        let got: Vec<u64> = received_within(&mut b, Duration::from_secs(5))
            .await
            .iter()
            .map(|f| u64::from_be_bytes(f.payload[..8].try_into().unwrap()))
            .collect();
        // The k-th frame meets the draws of scan k + 1 of the in-process link model.
        let mut model = LinkModel::new(scenario.link.clone().unwrap(), 2, seed, 10.0).unwrap();
        let at: Vec<Vec2> = scenario.auvs.iter().map(|a| a.start()).collect();
        let expected: Vec<u64> = (0..frames)
            .filter(|&k| {
                let tx = Transmission {
                    from: 0,
                    bytes: 8,
                    position: at[0],
                };
                model.scan(k + 1, &[tx], &at)[0].fate.is_delivered()
            })
            .collect();
        assert_eq!(got, expected);
        let fraction = got.len() as f64 / frames as f64;
        assert!((0.45..0.75).contains(&fraction), "{fraction}");
        let stats = emulator.stats().await.unwrap();
        let tally = &stats.links[&(0, 1)];
        assert_eq!(tally.delivered as usize, got.len());
        assert_eq!(tally.sent, frames);
    });
}
