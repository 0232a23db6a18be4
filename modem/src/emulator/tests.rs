//! The emulator without sockets: the modem sides on bytes, and host drivers wired to the
//! emulator core byte for byte in emulator time, so that every exchange is deterministic.

use std::time::{Duration, Instant};

use auvnet_science::link::{AcousticLink, LinkConfig};
use auvnet_science::Vec2;

use super::*;
use crate::driver::{
    AnyDriver, Driver, DriverConfig, DriverEvent, Input, OutgoingFrame, Protocol, ReceivedFrame,
    SendFate, SendId, Transmit,
};
use crate::{evologics, whoi};

fn sides(protocol: Protocol, n: usize) -> Vec<Box<dyn ModemSide>> {
    (1..=n as u8)
        .map(|a| -> Box<dyn ModemSide> {
            match protocol {
                Protocol::Evologics => Box::new(evologics::EmulatedModem::new(
                    a,
                    evologics::ModemConfig::default(),
                )),
                Protocol::Whoi => {
                    Box::new(whoi::EmulatedModem::new(a, whoi::ModemConfig::default()))
                }
                Protocol::Udp => panic!("no emulated UDP modem"),
            }
        })
        .collect()
}

fn line(n: usize, spacing_m: f64) -> Positions {
    Positions::new(
        (0..n)
            .map(|i| Vec2::new(i as f64 * spacing_m, 0.0))
            .collect(),
    )
}

fn core(protocol: Protocol, medium: Box<dyn Medium>, n: usize) -> EmulatorCore {
    let mut c = EmulatorCore::new(
        sides(protocol, n),
        medium,
        line(n, 1500.0),
        WorldConfig::default(),
    );
    for i in 0..n {
        c.host_connected(i, 0.0);
        c.take_output(i);
    }
    c
}

fn show(bytes: &[u8]) -> String {
    bytes.escape_ascii().to_string()
}

#[test]
fn an_emulated_s2c_answers_and_notifies_in_data_mode() {
    let mut c = core(Protocol::Evologics, Box::new(PerfectMedium::new(0.5)), 2);
    c.host_input(0, b"+++AT@ZX1\n+++AT*SENDIM,5,2,ack,hello\n", 0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(b"+++AT@ZX:2:OK\r\n+++AT*SENDIM:2:OK\r\n+++AT:18:SENDSTART,2,im,0,0\r\n")
    );
    assert_eq!(c.poll_timeout(), Some(0.0));
    c.handle_timeout(0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(b"+++AT:16:SENDEND,2,im,0,0\r\n")
    );
    c.handle_timeout(0.5);
    assert_eq!(
        show(&c.take_output(1)),
        show(b"+++AT:37:RECVIM,5,1,2,ack,0,-40,200,0.00,hello\r\n")
    );
    c.handle_timeout(1.0);
    assert_eq!(show(&c.take_output(0)), show(b"+++AT:13:DELIVEREDIM,2\r\n"));
    assert_eq!(c.stats().acks_delivered, 1);
}

#[test]
fn an_emulated_s2c_in_command_mode_and_its_settings() {
    let mut c = core(Protocol::Evologics, Box::new(PerfectMedium::new(0.0)), 2);
    c.host_input(
        0,
        b"+++ATC\nAT!AL9\rAT?AL\rATI0\rAT!XYZ\rAT*SENDIM,65,2,noack,",
        0.0,
    );
    c.host_input(0, &[b'x'; 65], 0.0);
    c.host_input(0, b"\r", 0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(b"+++ATC:2:OK\r\nOK\r\n9\r\nauvnet emulated S2C AT 1.0\r\nERROR NOT SUPPORTED\r\nERROR WRONG FORMAT\r\n")
    );
    assert_eq!(c.address(0), Some(9));
}

#[test]
fn an_emulated_s2c_answers_error_and_busy_when_told() {
    let mut c = core(Protocol::Evologics, Box::new(PerfectMedium::new(0.0)), 2);
    c.inject(0, Fault::Error(1));
    c.inject(0, Fault::Busy(1));
    for _ in 0..3 {
        c.host_input(0, b"+++AT?AL\n", 0.0);
    }
    assert_eq!(
        show(&c.take_output(0)),
        show(b"+++AT?AL:14:ERROR INTERNAL\r\n+++AT?AL:18:BUSY BACKOFF STATE\r\n+++AT?AL:1:1\r\n")
    );
}

/// Send-only faults pass the settings a host gives at start and refuse the data after.
#[test]
fn send_faults_refuse_sends_and_leave_other_commands_alone() {
    let mut c = core(Protocol::Evologics, Box::new(PerfectMedium::new(0.0)), 2);
    c.inject(0, Fault::SendError(1));
    c.inject(0, Fault::SendBusy(1));
    c.host_input(
        0,
        b"+++AT!AL1\n+++AT*SENDIM,1,2,noack,a\n+++AT*SENDIM,1,2,noack,b\n+++AT?AL\n",
        0.0,
    );
    c.host_input(0, b"+++AT*SENDIM,1,2,noack,c\n", 0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(
            b"+++AT!AL:2:OK\r\n+++AT*SENDIM:14:ERROR INTERNAL\r\n\
              +++AT*SENDIM:18:BUSY BACKOFF STATE\r\n+++AT?AL:1:1\r\n\
              +++AT*SENDIM:2:OK\r\n"
        )
    );
    let mut w = core(Protocol::Whoi, Box::new(PerfectMedium::new(0.0)), 2);
    w.inject(0, Fault::SendError(1));
    w.host_input(0, b"$CCCFQ,SRC*3A\r\n$CCCYC,0,1,2,1,0,1*5A\r\n", 0.0);
    let out = show(&w.take_output(0));
    assert!(
        out.starts_with("$CACFG,SRC,1*33\\r\\n$CAERR,000000,NMEA,1,command refused*"),
        "{out}"
    );
    w.host_input(0, b"$CCCYC,0,1,2,1,0,1*5A\r\n", 0.0);
    assert!(show(&w.take_output(0)).starts_with("$CACYC,0,1,2,1,0,1*58"));
    assert_eq!(w.faults(0), Some(Faults::default()));
}

#[test]
fn an_emulated_micro_modem_runs_the_cycle() {
    let mut c = core(Protocol::Whoi, Box::new(PerfectMedium::new(0.0)), 2);
    c.host_input(0, b"$CCCYC,0,1,2,1,0,1*5A\r\n", 0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(b"$CACYC,0,1,2,1,0,1*58\r\n$CADRQ,000000,1,2,0,64,1*45\r\n")
    );
    c.host_input(0, b"$CCTXD,1,2,0,48656C6C6F*04\r\n", 0.0);
    assert_eq!(
        show(&c.take_output(0)),
        show(b"$CATXD,1,2,0,48656C6C6F*06\r\n$CATXP,5*47\r\n")
    );
    c.handle_timeout(0.0);
    assert_eq!(
        show(&c.take_output(1)),
        show(b"$CACYC,0,1,2,1,0,1*58\r\n$CARXD,1,2,0,1,48656C6C6F*1D\r\n")
    );
    // A busy modem stays silent; one told to refuse says so.
    c.inject(0, Fault::Busy(1));
    c.inject(0, Fault::Error(1));
    c.host_input(0, b"$CCCFQ,SRC*3A\r\n$CCCFQ,SRC*3A\r\n", 1.0);
    c.take_output(0);
    c.host_input(0, b"$CCCFQ,SRC*3A\r\n", 0.0);
    assert_eq!(show(&c.take_output(0)), show(b"$CACFG,SRC,1*33\r\n"));
    // A host's bad checksum is refused.
    c.host_input(0, b"$CCCFQ,SRC*3B\r\n", 0.0);
    assert!(c
        .take_output(0)
        .starts_with(b"$CAERR,000000,NMEA,2,bad checksum*"));
}

/// Commands the real modem refuses get its `$CAERR`, never silence nor a send: a flexible
/// data packet at a rate it does not have, and a `$CCTXD` too long for any sentence.
#[test]
fn an_emulated_micro_modem_refuses_a_bad_rate_and_an_oversized_sentence() {
    use whoi::HostSentence;
    let mut c = core(Protocol::Whoi, Box::new(PerfectMedium::new(0.0)), 2);
    let tdp = |rate| {
        HostSentence::Tdp {
            dst: 2,
            rate,
            ack: false,
            data: b"hi".to_vec(),
        }
        .to_sentence()
        .encode()
    };
    c.host_input(0, &tdp(9), 0.0);
    let out = show(&c.take_output(0));
    assert!(
        out.starts_with("$CAERR,000000,TDP,13,bad rate 9, not one of 0..=6*"),
        "{out}"
    );
    c.handle_timeout(0.0);
    assert!(c.take_output(1).is_empty(), "a bad rate sends nothing");
    c.host_input(0, &tdp(1), 0.0);
    assert!(show(&c.take_output(0)).starts_with("$CATDP,2,1,0,"));
    // A cycle asks for a frame; the host answers with far more than a sentence holds.
    c.host_input(0, b"$CCCYC,0,1,2,1,0,1*5A\r\n", 0.0);
    c.take_output(0);
    let txd = HostSentence::Txd {
        src: 1,
        dst: 2,
        ack: false,
        data: vec![0xab; 1500],
    }
    .to_sentence()
    .encode();
    c.host_input(0, &txd, 0.0);
    let out = show(&c.take_output(0));
    assert!(
        out.starts_with("$CAERR,000000,NMEA,14,sentence too long ("),
        "{out}"
    );
    assert_eq!(
        out.matches("$CAERR").count(),
        1,
        "one refusal per line: {out}"
    );
}

#[test]
fn an_emulated_micro_modem_gives_up_a_cycle_with_no_data() {
    let mut c = core(Protocol::Whoi, Box::new(PerfectMedium::new(0.0)), 2);
    c.host_input(0, b"$CCCYC,0,1,2,1,0,1*5A\r\n", 0.0);
    c.take_output(0);
    assert_eq!(c.poll_timeout(), Some(5.0));
    c.handle_timeout(5.0);
    let out = c.take_output(0);
    assert!(
        out.starts_with(b"$CAERR,000005,DRQ,12,DATA_TIMEOUT*"),
        "{}",
        show(&out)
    );
}

#[test]
fn a_modem_with_no_host_writes_into_the_void() {
    let mut c = core(Protocol::Evologics, Box::new(PerfectMedium::new(0.0)), 2);
    c.host_disconnected(1);
    c.host_input(0, b"+++AT*SENDIM,2,2,noack,hi\n", 0.0);
    c.handle_timeout(0.0);
    assert!(c.take_output(1).is_empty());
    assert_eq!(c.stats().links[&(0, 1)].delivered, 1);
}

/// Host drivers wired to an emulator core, byte for byte, in emulator time.
struct Net {
    core: EmulatorCore,
    drivers: Vec<AnyDriver>,
    base: Instant,
    now_s: f64,
    events: Vec<Vec<DriverEvent>>,
    /// Hand every byte over on its own.
    bytewise: bool,
    next_id: u64,
}

impl Net {
    fn new(protocol: Protocol, core: EmulatorCore, configure: impl Fn(&mut DriverConfig)) -> Self {
        let n = core.modems();
        let base = Instant::now();
        let drivers = (0..n)
            .map(|i| {
                let mut config = DriverConfig::new(protocol, (i + 1) as u8);
                configure(&mut config);
                let device = crate::device::Device::Tcp {
                    host: "emulator".into(),
                    port: 9200,
                };
                let mut d = config.build(&device).unwrap();
                d.start(base);
                d
            })
            .collect();
        let mut net = Self {
            core,
            drivers,
            base,
            now_s: 0.0,
            events: vec![Vec::new(); n],
            bytewise: false,
            next_id: 0,
        };
        net.run_until(1.0);
        for d in &net.drivers {
            assert_eq!(
                d.state(),
                &crate::driver::ModemState::Ready,
                "{:?}",
                d.counters()
            );
        }
        net
    }

    fn now(&self) -> Instant {
        self.base + Duration::from_secs_f64(self.now_s)
    }

    /// Moves bytes until nobody has anything to say.
    fn settle(&mut self) {
        loop {
            let mut moved = false;
            for i in 0..self.drivers.len() {
                while let Some(t) = self.drivers[i].poll_transmit() {
                    let Transmit::Stream(bytes) = t else {
                        panic!("a modem driver writes a stream")
                    };
                    moved = true;
                    if self.bytewise {
                        for b in &bytes {
                            self.core.host_input(i, std::slice::from_ref(b), self.now_s);
                        }
                    } else {
                        self.core.host_input(i, &bytes, self.now_s);
                    }
                }
                let out = self.core.take_output(i);
                if !out.is_empty() {
                    moved = true;
                    let now = self.now();
                    if self.bytewise {
                        for b in &out {
                            self.drivers[i]
                                .handle_input(Input::Stream(std::slice::from_ref(b)), now);
                        }
                    } else {
                        self.drivers[i].handle_input(Input::Stream(&out), now);
                    }
                }
                while let Some(e) = self.drivers[i].poll_event() {
                    self.events[i].push(e);
                }
            }
            if !moved {
                return;
            }
        }
    }

    fn run_until(&mut self, until_s: f64) {
        loop {
            self.settle();
            let driver_next = self
                .drivers
                .iter()
                .filter_map(|d| d.poll_timeout())
                .map(|t| t.saturating_duration_since(self.base).as_secs_f64())
                .min_by(f64::total_cmp);
            let next = self
                .core
                .poll_timeout()
                .into_iter()
                .chain(driver_next)
                .min_by(f64::total_cmp);
            match next {
                Some(t) if t <= until_s => {
                    self.now_s = self.now_s.max(t);
                    self.core.handle_timeout(self.now_s);
                    let now = self.now();
                    for d in &mut self.drivers {
                        d.handle_timeout(now);
                    }
                }
                _ => {
                    self.now_s = self.now_s.max(until_s);
                    return;
                }
            }
        }
    }

    fn send(&mut self, from: usize, destination: Destination, payload: &[u8], ack: bool) -> SendId {
        self.next_id += 1;
        let id = SendId(self.next_id);
        let frame = OutgoingFrame {
            destination,
            payload: payload.to_vec(),
            ack,
        };
        let now = self.now();
        self.drivers[from].send(id, frame, now).unwrap();
        id
    }

    fn fate(&self, modem: usize, id: SendId) -> Option<SendFate> {
        self.events[modem].iter().find_map(|e| match e {
            DriverEvent::Finished { id: i, fate } if *i == id => Some(fate.clone()),
            _ => None,
        })
    }

    fn received(&self, modem: usize) -> Vec<ReceivedFrame> {
        self.events[modem]
            .iter()
            .filter_map(|e| match e {
                DriverEvent::Received(f) => Some(f.clone()),
                _ => None,
            })
            .collect()
    }
}

const PROTOCOLS: [Protocol; 2] = [Protocol::Evologics, Protocol::Whoi];

fn sonar() -> LinkConfig {
    LinkConfig {
        acoustic: Some(AcousticLink::default()),
        ..LinkConfig::default()
    }
}

fn link_net(protocol: Protocol, config: LinkConfig, n: usize) -> Net {
    let medium = LinkMedium::new(config, n, 11).unwrap();
    Net::new(protocol, core(protocol, Box::new(medium), n), |_| {})
}

#[test]
fn an_acknowledged_frame_crosses_the_link_model_and_is_delivered() {
    for protocol in PROTOCOLS {
        let mut net = link_net(protocol, sonar(), 2);
        let id = net.send(0, Destination::Unicast(2), b"contact report", true);
        net.run_until(20.0);
        assert_eq!(net.fate(0, id), Some(SendFate::Delivered), "{protocol}");
        let got = net.received(1);
        assert_eq!(got.len(), 1, "{protocol}");
        assert_eq!(
            (got[0].source, got[0].payload.as_slice()),
            (1, &b"contact report"[..])
        );
        assert!(got[0].ack_requested);
        if protocol == Protocol::Evologics {
            // 1500 m at 1500 m/s: the receiver hears it a second and an airtime later.
            let q = &got[0].quality;
            assert_eq!(q.duration_s, Some(0.0224));
            assert!(
                q.rssi_db.unwrap() < 0.0 && q.integrity.unwrap() > 100.0,
                "{q:?}"
            );
        }
    }
}

#[test]
fn through_a_lossy_medium_sends_fail_or_time_out() {
    for protocol in PROTOCOLS {
        let config = LinkConfig {
            drop_percentage: 100.0,
            ..sonar()
        };
        let mut net = link_net(protocol, config, 2);
        let id = net.send(0, Destination::Unicast(2), b"lost", true);
        net.run_until(60.0);
        let expected = match protocol {
            Protocol::Evologics => SendFate::Failed,
            _ => SendFate::TimedOut,
        };
        assert_eq!(net.fate(0, id), Some(expected), "{protocol}");
        assert!(net.received(1).is_empty());
        let tally = &net.core.stats().links[&(0, 1)];
        assert_eq!((tally.sent, tally.delivered), (1, 0));
        assert_eq!(tally.lost.get(&LossReason::Dropped), Some(&1));
    }
}

#[test]
fn frames_out_of_range_and_in_collision_are_lost() {
    // Modems 0 and 2 are 3000 m apart, 1 in the middle: 0 and 2 send at once, and their
    // frames collide at 1.
    for protocol in PROTOCOLS {
        let mut net = link_net(protocol, sonar(), 3);
        let a = net.send(0, Destination::Unicast(2), b"from zero", false);
        let b = net.send(2, Destination::Unicast(2), b"from two", false);
        net.run_until(30.0);
        assert_eq!(net.fate(0, a), Some(SendFate::Sent));
        assert_eq!(net.fate(2, b), Some(SendFate::Sent));
        assert!(
            net.received(1).is_empty(),
            "{protocol}: {:?}",
            net.received(1)
        );
        let lost = &net.core.stats().links[&(0, 1)].lost;
        assert_eq!(
            lost.get(&LossReason::Collided),
            Some(&1),
            "{protocol}: {lost:?}"
        );
        assert!(
            net.drivers[1].counters().bad_crc >= 1,
            "{protocol}: the modem heard noise"
        );
    }
    let far = LinkConfig {
        comms_range: Some(1000.0),
        ..sonar()
    };
    let mut net = link_net(Protocol::Evologics, far, 2);
    let id = net.send(0, Destination::Unicast(2), b"too far", true);
    net.run_until(30.0);
    assert_eq!(net.fate(0, id), Some(SendFate::Failed));
    assert_eq!(
        net.core.stats().links[&(0, 1)]
            .lost
            .get(&LossReason::TooFar),
        Some(&1)
    );
}

#[test]
fn a_broadcast_reaches_every_other_modem() {
    for protocol in PROTOCOLS {
        let mut net = Net::new(
            protocol,
            core(protocol, Box::new(PerfectMedium::new(0.2)), 4),
            |_| {},
        );
        let id = net.send(1, Destination::Broadcast, b"all", false);
        net.run_until(5.0);
        assert_eq!(net.fate(1, id), Some(SendFate::Sent));
        for m in [0, 2, 3] {
            let got = net.received(m);
            assert_eq!(got.len(), 1, "{protocol} modem {m}");
            assert_eq!(got[0].destination, Destination::Broadcast);
        }
        assert!(net.received(1).is_empty(), "no modem hears itself");
    }
}

#[test]
fn refused_and_busy_commands() {
    for protocol in PROTOCOLS {
        let mut net = Net::new(
            protocol,
            core(protocol, Box::new(PerfectMedium::new(0.0)), 2),
            |_| {},
        );
        net.core.inject(0, Fault::Error(1));
        let refused = net.send(0, Destination::Unicast(2), b"a", true);
        net.run_until(2.0);
        assert!(
            matches!(
                net.fate(0, refused),
                Some(SendFate::Rejected {
                    kind: RejectKind::Error,
                    ..
                })
            ),
            "{protocol}: {:?}",
            net.fate(0, refused)
        );
        net.core.inject(0, Fault::Busy(1));
        let busy = net.send(0, Destination::Unicast(2), b"b", true);
        net.run_until(30.0);
        match protocol {
            Protocol::Evologics => assert!(matches!(
                net.fate(0, busy),
                Some(SendFate::Rejected {
                    kind: RejectKind::Busy,
                    ..
                })
            )),
            // A busy Micro-Modem stays silent; the host writes the command again.
            _ => {
                assert_eq!(net.fate(0, busy), Some(SendFate::Delivered));
                assert_eq!(net.drivers[0].counters().resends, 1);
            }
        }
    }
}

#[test]
fn duplicated_corrupted_and_garbled_frames() {
    for protocol in PROTOCOLS {
        let mut net = Net::new(
            protocol,
            core(protocol, Box::new(PerfectMedium::new(0.0)), 2),
            |_| {},
        );
        net.core.inject(1, Fault::Duplicate(1));
        net.send(0, Destination::Unicast(2), b"twice", false);
        net.run_until(2.0);
        assert_eq!(net.received(1).len(), 2, "{protocol}");
        assert_eq!(net.received(1)[0], net.received(1)[1]);

        net.core.inject(1, Fault::Corrupt(1));
        net.send(0, Destination::Unicast(2), &[0x0F, 0xF0], false);
        net.run_until(4.0);
        assert_eq!(net.received(1)[2].payload, [0xF0, 0x0F], "{protocol}");

        net.core.inject(1, Fault::Garble(1));
        let garbled = net.send(0, Destination::Unicast(2), b"noise", true);
        net.run_until(8.0);
        assert_eq!(
            net.received(1).len(),
            3,
            "{protocol}: the garbled frame is dropped"
        );
        let c = net.drivers[1].counters();
        match protocol {
            Protocol::Evologics => assert_eq!(c.malformed, 1),
            _ => assert_eq!(c.bad_checksum, 1),
        }
        // The modem itself got the frame fine and acknowledged it.
        assert_eq!(net.fate(0, garbled), Some(SendFate::Delivered));
        assert_eq!(net.core.stats().duplicated, 1);
        assert_eq!(net.core.stats().corrupted, 1);
    }
}

#[test]
fn every_byte_handed_over_alone_changes_nothing() {
    for protocol in PROTOCOLS {
        let mut net = Net::new(
            protocol,
            core(protocol, Box::new(PerfectMedium::new(0.1)), 2),
            |_| {},
        );
        net.bytewise = true;
        let payload: Vec<u8> = (0..60)
            .map(|i| [b'\r', b'\n', b',', b'+', i][usize::from(i % 5)])
            .collect();
        let id = net.send(0, Destination::Unicast(2), &payload, true);
        net.run_until(10.0);
        assert_eq!(net.fate(0, id), Some(SendFate::Delivered), "{protocol}");
        assert_eq!(net.received(1)[0].payload, payload, "{protocol}");
    }
}

#[test]
fn a_multi_frame_micro_modem_packet() {
    let mut net = Net::new(
        Protocol::Whoi,
        core(Protocol::Whoi, Box::new(PerfectMedium::new(0.1)), 2),
        |_| {},
    );
    let payload: Vec<u8> = (0..=191).collect();
    let id = net.send(0, Destination::Unicast(2), &payload, true);
    net.run_until(10.0);
    assert_eq!(net.fate(0, id), Some(SendFate::Delivered));
    assert_eq!(net.received(1)[0].payload, payload);
}

#[test]
fn older_firmware_and_command_mode_are_read_as_well() {
    let sides: Vec<Box<dyn ModemSide>> = (1..=2)
        .map(|a| -> Box<dyn ModemSide> {
            Box::new(evologics::EmulatedModem::new(
                a,
                evologics::ModemConfig {
                    data_mode: false,
                    recvim_layout: evologics::RecvimLayout::WithPropagationTime,
                    ..evologics::ModemConfig::default()
                },
            ))
        })
        .collect();
    let medium = LinkMedium::new(sonar(), 2, 3).unwrap();
    let mut c = EmulatorCore::new(
        sides,
        Box::new(medium),
        line(2, 1500.0),
        WorldConfig::default(),
    );
    for i in 0..2 {
        c.host_connected(i, 0.0);
    }
    let mut net = Net::new(Protocol::Evologics, c, |config| {
        if let DriverConfig::Evologics(e) = config {
            e.data_mode = false;
        }
    });
    let payload = b"x,\r\ny";
    let id = net.send(0, Destination::Unicast(2), payload, true);
    net.run_until(20.0);
    assert_eq!(net.fate(0, id), Some(SendFate::Delivered));
    let got = net.received(1);
    assert_eq!(got[0].payload, payload);
    assert_eq!(got[0].quality.propagation_time_s, Some(1.0));
}

#[test]
fn the_same_seed_and_sends_give_the_same_fates() {
    let run = |seed| {
        let config = LinkConfig {
            drop_percentage: 50.0,
            ..sonar()
        };
        let medium = LinkMedium::new(config, 2, seed).unwrap();
        let mut net = Net::new(
            Protocol::Evologics,
            core(Protocol::Evologics, Box::new(medium), 2),
            |_| {},
        );
        let ids: Vec<SendId> = (0..20u8)
            .map(|k| {
                let id = net.send(0, Destination::Unicast(2), &[k], true);
                net.run_until(f64::from(k + 1) * 10.0);
                id
            })
            .collect();
        ids.into_iter()
            .map(|id| net.fate(0, id))
            .collect::<Vec<_>>()
    };
    let a = run(5);
    assert_eq!(a, run(5));
    assert_ne!(a, run(6));
    assert!(
        a.contains(&Some(SendFate::Delivered)) && a.contains(&Some(SendFate::Failed)),
        "{a:?}"
    );
}

/// The medium reads where the vehicles are at each transmission from the shared
/// `Positions` (which `auvnet modem-sim` moves with the fleet's navigation): a frame
/// crosses 1500 m within a 2000 m range, is lost as too far once the receiver has moved
/// 5 km off, and crosses again when it comes back.
#[test]
fn range_dependent_loss_follows_the_vehicles_as_they_move() {
    let positions = line(2, 1500.0);
    let config = LinkConfig {
        comms_range: Some(2000.0),
        ..sonar()
    };
    let medium = LinkMedium::new(config, 2, 11).unwrap();
    let mut c = EmulatorCore::new(
        sides(Protocol::Evologics, 2),
        Box::new(medium),
        positions.clone(),
        WorldConfig::default(),
    );
    for i in 0..2 {
        c.host_connected(i, 0.0);
        c.take_output(i);
    }
    let mut net = Net::new(Protocol::Evologics, c, |_| {});
    let too_far = |net: &Net| {
        net.core.stats().links[&(0, 1)]
            .lost
            .get(&LossReason::TooFar)
            .copied()
            .unwrap_or(0)
    };
    let first = net.send(0, Destination::Unicast(2), b"near", true);
    net.run_until(20.0);
    assert_eq!(net.fate(0, first), Some(SendFate::Delivered));
    positions.set(1, Vec2::new(5000.0, 0.0));
    let second = net.send(0, Destination::Unicast(2), b"far", true);
    net.run_until(40.0);
    assert_eq!(net.fate(0, second), Some(SendFate::Failed));
    assert_eq!(too_far(&net), 1);
    positions.set(1, Vec2::new(0.0, 1000.0));
    let third = net.send(0, Destination::Unicast(2), b"back", true);
    net.run_until(60.0);
    assert_eq!(net.fate(0, third), Some(SendFate::Delivered));
    assert_eq!(too_far(&net), 1);
    assert_eq!(net.received(1).len(), 2);
}
