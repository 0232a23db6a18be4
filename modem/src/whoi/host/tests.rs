//! The WHOI host driver on bytes. Sentences the driver must write are spelled out with
//! checksums worked out by hand; the modem's side of the exchange is written with the
//! (separately tested) encoder.

use super::*;
use crate::text::hex_encode;

struct Rig {
    d: HostDriver,
    now: Instant,
}

fn show(bytes: &[u8]) -> String {
    bytes.escape_ascii().to_string()
}

fn say(m: ModemSentence) -> Vec<u8> {
    m.to_sentence().encode()
}

fn finished(id: u64, fate: SendFate) -> DriverEvent {
    DriverEvent::Finished {
        id: SendId(id),
        fate,
    }
}

impl Rig {
    fn new(config: HostConfig) -> Self {
        let now = Instant::now();
        let mut d = HostDriver::new(config);
        d.start(now);
        Self { d, now }
    }

    fn written(&mut self) -> Vec<u8> {
        let mut out = Vec::new();
        while let Some(t) = self.d.poll_transmit() {
            match t {
                Transmit::Stream(b) => out.extend(b),
                Transmit::Datagram { .. } => panic!("the Micro-Modem driver writes a stream"),
            }
        }
        out
    }

    fn feed(&mut self, bytes: &[u8]) {
        self.d.handle_input(Input::Stream(bytes), self.now);
    }

    fn events(&mut self) -> Vec<DriverEvent> {
        std::iter::from_fn(|| self.d.poll_event()).collect()
    }

    fn advance(&mut self, by: Duration) {
        self.now += by;
        self.d.handle_timeout(self.now);
    }

    fn started_with(config: HostConfig) -> Self {
        let mut r = Rig::new(config);
        assert_eq!(show(&r.written()), show(b"$CCCFG,SRC,1*31\r\n"));
        r.feed(b"$CACFG,SRC,1*33\r\n");
        assert_eq!(show(&r.written()), show(b"$CCCFQ,SRC*3A\r\n"));
        r.feed(b"$CACFG,SRC,1*33\r\n");
        assert_eq!(r.d.state(), &ModemState::Ready);
        r.events();
        r
    }

    fn started() -> Self {
        Self::started_with(HostConfig::new(1))
    }

    fn send(&mut self, id: u64, payload: &[u8], ack: bool) -> Result<(), SendError> {
        let frame = OutgoingFrame {
            destination: Destination::Unicast(2),
            payload: payload.to_vec(),
            ack,
        };
        self.d.send(SendId(id), frame, self.now)
    }

    /// Answers the modem's data requests for a cycle of `frames` frames to 2, then reports
    /// the transmission.
    fn run_cycle(&mut self, payload: &[u8], ack: bool, rate_bytes: usize) {
        let frames: Vec<&[u8]> = payload.chunks(rate_bytes).collect();
        let echo = say(ModemSentence::Cyc {
            src: 1,
            dst: 2,
            rate: self.d.config().rate,
            ack,
            frames: frames.len() as u8,
        });
        self.feed(&echo);
        for (i, frame) in frames.iter().enumerate() {
            self.feed(&say(ModemSentence::Drq {
                time: "000013".into(),
                src: 1,
                dst: 2,
                ack,
                bytes: rate_bytes as u32,
                frame: (i + 1) as u8,
            }));
            let txd = format!("CCTXD,1,2,{},{}", u8::from(ack), hex_encode(frame));
            let written = self.written();
            assert_eq!(
                show(&written),
                show(
                    &Sentence::parse(format!("${txd}").as_bytes(), false)
                        .unwrap()
                        .encode()
                ),
            );
            self.feed(&say(ModemSentence::Txd {
                src: 1,
                dst: 2,
                ack,
                data: frame.to_vec(),
            }));
        }
        let n = payload.len().to_string();
        self.feed(&say(ModemSentence::TxStart(vec![n.clone()])));
        self.feed(&say(ModemSentence::TxEnd(vec![n])));
    }
}

#[test]
fn start_up_sets_and_reads_the_address() {
    let mut r = Rig::started();
    assert_eq!(r.d.info().address, Some(1));
    r.feed(b"$CAREV,000012,AUV,2.0.26038*13\r\n");
    assert_eq!(r.d.info().revision.as_deref(), Some("2.0.26038"));
}

#[test]
fn a_command_without_echo_is_written_again_then_given_up() {
    let mut r = Rig::new(HostConfig::new(1));
    for _ in 0..3 {
        assert_eq!(show(&r.written()), show(b"$CCCFG,SRC,1*31\r\n"));
        r.advance(Duration::from_secs(3));
    }
    assert_eq!(r.d.counters().resends, 2);
    assert!(
        matches!(r.d.state(), ModemState::Unresponsive { reason } if reason.contains("no echo"))
    );
}

#[test]
fn a_busy_modem_that_echoes_the_second_write_is_fine() {
    let mut r = Rig::started();
    r.send(1, b"Hello", false).unwrap();
    assert_eq!(show(&r.written()), show(b"$CCCYC,0,1,2,1,0,1*5A\r\n"));
    r.advance(Duration::from_secs(3));
    assert_eq!(show(&r.written()), show(b"$CCCYC,0,1,2,1,0,1*5A\r\n"));
    r.run_cycle(b"Hello", false, 64);
    assert!(r.events().contains(&finished(1, SendFate::Sent)));
    assert_eq!(r.d.counters().resends, 1);
}

#[test]
fn an_acknowledged_two_frame_cycle_is_delivered() {
    let mut r = Rig::started();
    let payload: Vec<u8> = (0..100).collect();
    r.send(1, &payload, true).unwrap();
    assert_eq!(show(&r.written()), show(b"$CCCYC,0,1,2,1,1,2*58\r\n"));
    r.run_cycle(&payload, true, 64);
    assert_eq!(r.events(), [DriverEvent::Accepted(SendId(1))]);
    r.feed(b"$CAACK,2,1,1,1*48\r\n");
    assert!(r.events().is_empty(), "one frame of two");
    r.feed(b"$CAACK,2,1,2,1*4B\r\n");
    assert_eq!(r.events(), [finished(1, SendFate::Delivered)]);
    // An acknowledgement of nothing.
    r.feed(b"$CAACK,2,1,1,1*48\r\n");
    assert_eq!(r.d.counters().unexpected, 1);
}

#[test]
fn the_next_cycle_waits_for_the_one_before() {
    let mut r = Rig::started();
    r.send(1, b"Hello", true).unwrap();
    r.send(2, b"Hello", false).unwrap();
    r.written();
    r.run_cycle(b"Hello", true, 64);
    assert!(r.written().is_empty(), "waiting for the acknowledgement");
    r.advance(Duration::from_secs(30));
    assert!(r.events().contains(&finished(1, SendFate::TimedOut)));
    assert_eq!(show(&r.written()), show(b"$CCCYC,0,1,2,1,0,1*5A\r\n"));
}

#[test]
fn a_data_request_of_no_cycle_of_ours_is_answered_blank() {
    let mut r = Rig::started();
    r.feed(b"$CADRQ,000013,1,2,1,64,1*46\r\n");
    assert_eq!(show(&r.written()), show(b"$CCTXD,1,2,1,*7A\r\n"));
    assert_eq!(r.d.counters().unexpected, 1);
}

#[test]
fn a_refused_cycle_is_rejected() {
    let mut r = Rig::started();
    r.send(1, b"Hello", false).unwrap();
    r.written();
    r.feed(b"$CAERR,000014,NMEA,1,bad command*54\r\n");
    assert_eq!(
        r.events(),
        [finished(
            1,
            SendFate::Rejected {
                kind: RejectKind::Error,
                reason: "bad command".into()
            }
        )]
    );
    assert_eq!(r.d.counters().modem_errors, 1);
}

#[test]
fn a_cycle_the_modem_gives_up_fails() {
    let mut r = Rig::started();
    r.send(1, b"Hello", false).unwrap();
    r.written();
    r.feed(&say(ModemSentence::Cyc {
        src: 1,
        dst: 2,
        rate: 1,
        ack: false,
        frames: 1,
    }));
    r.feed(&say(ModemSentence::Err {
        time: "000020".into(),
        module: "DRQ".into(),
        code: "12".into(),
        text: "DATA_TIMEOUT".into(),
    }));
    assert!(r.events().iter().any(|e| matches!(e,
        DriverEvent::Finished { id: SendId(1), fate: SendFate::Rejected { reason, .. } } if reason.contains("DATA_TIMEOUT"))));
}

#[test]
fn a_wrong_checksum_is_refused_and_counted() {
    let mut r = Rig::started();
    r.feed(b"$CACYC,0,3,1,1,0,1*00\r\n$CARXD,3,1,0,1,4142*61\r\n");
    assert_eq!(r.d.counters().bad_checksum, 2);
    assert!(r.events().is_empty());
    // Line noise before a good sentence is counted, and the sentence read.
    r.feed(b"\x00\x13$CARXD,3,1,0,1,4142*60\r\n");
    assert_eq!(r.d.counters().garbage, 1);
    assert!(matches!(&r.events()[..], [DriverEvent::Received(f)] if f.payload == b"AB"));
}

#[test]
fn packets_are_put_together_from_their_frames() {
    let mut r = Rig::started();
    r.feed(b"$CACYC,0,3,1,1,0,2*5A\r\n$CARXD,3,1,0,1,4142*60\r\n");
    assert!(r.events().is_empty());
    r.feed(b"$CARXD,3,1,0,2,4344*67\r\n");
    match &r.events()[..] {
        [DriverEvent::Received(f)] => {
            assert_eq!((f.source, f.destination), (3, Destination::Unicast(1)));
            assert_eq!(f.payload, b"ABCD");
            assert!(!f.ack_requested);
        }
        other => panic!("{other:?}"),
    }
    // A bad frame spoils its packet.
    r.feed(b"$CACYC,0,3,1,1,0,2*5A\r\n$CAMSG,BAD_CRC,1*20\r\n$CARXD,3,1,0,2,4344*67\r\n");
    assert!(r.events().is_empty());
    assert_eq!(r.d.counters().bad_crc, 1);
    // A packet whose frames stop coming is dropped after the receive timeout.
    r.feed(b"$CACYC,0,3,1,1,0,2*5A\r\n$CARXD,3,1,0,1,4142*60\r\n");
    r.advance(Duration::from_secs(30));
    assert_eq!(r.d.counters().packet_timeouts, 1);
    r.feed(&say(ModemSentence::Msg {
        kind: "PACKET_TIMEOUT".into(),
        params: vec!["1".into()],
    }));
    assert_eq!(r.d.counters().packet_timeouts, 2);
    assert!(r.events().is_empty());
}

#[test]
fn flexible_data_packets() {
    let mut config = HostConfig::new(1);
    config.data_mode = DataMode::Flexible;
    let mut r = Rig::started_with(config);
    assert_eq!(r.send(1, b"Hello", true), Err(SendError::AckUnsupported));
    assert_eq!(
        r.send(2, &[0; 101], false),
        Err(SendError::TooLong { len: 101, max: 100 })
    );
    assert!(r.written().is_empty());
    r.send(3, b"Hello", false).unwrap();
    assert_eq!(
        show(&r.written()),
        show(b"$CCTDP,2,1,0,0,48656C6C6F*10\r\n")
    );
    r.feed(&say(ModemSentence::Tdp {
        dst: 2,
        rate: 1,
        ack: false,
        data: b"Hello".to_vec(),
    }));
    r.feed(&say(ModemSentence::TxEnd(vec!["5".into()])));
    assert_eq!(
        r.events(),
        [
            DriverEvent::Accepted(SendId(3)),
            finished(3, SendFate::Sent)
        ]
    );
    r.feed(b"$CARDP,3,1,1,0,0,,1;5;48656C6C6F*20\r\n");
    assert!(
        matches!(&r.events()[..], [DriverEvent::Received(f)] if f.payload == b"Hello" && f.source == 3)
    );
    r.feed(&say(ModemSentence::Rdp {
        src: 3,
        dst: 1,
        rate: 1,
        ack: false,
        mini: Vec::new(),
        frames: vec![super::super::wire::FdpFrame {
            crc_ok: false,
            data: Vec::new(),
        }],
    }));
    assert_eq!(r.d.counters().bad_crc, 1);
}

#[test]
fn an_oversized_send_is_refused_before_anything_is_written() {
    let mut config = HostConfig::new(1);
    config.rate = 0;
    let mut r = Rig::started_with(config);
    assert_eq!(
        r.send(1, &[0; 33], false),
        Err(SendError::TooLong { len: 33, max: 32 })
    );
    assert!(r.written().is_empty());
    assert_eq!(r.d.counters().refused_oversize, 1);
    r.send(2, &[0; 32], false).unwrap();
    assert_eq!(show(&r.written()), show(b"$CCCYC,0,1,2,0,0,1*5B\r\n"));
    for rate in 0..=6u8 {
        let mut c = HostConfig::new(1);
        c.rate = rate;
        let (bytes, frames) = rate_frames(rate).unwrap();
        assert_eq!(c.max_payload(), bytes * frames, "rate {rate}");
    }
}

#[test]
fn a_reboot_cancels_the_cycle_and_starts_again() {
    let mut r = Rig::started();
    r.send(1, b"Hello", true).unwrap();
    r.written();
    r.run_cycle(b"Hello", true, 64);
    r.events();
    r.feed(b"$CAREV,000100,INIT,MM2*46\r\n");
    let events = r.events();
    assert!(events.contains(&DriverEvent::Rebooted), "{events:?}");
    assert!(
        events.contains(&finished(1, SendFate::Canceled)),
        "{events:?}"
    );
    assert_eq!(r.d.state(), &ModemState::Starting);
    assert_eq!(show(&r.written()), show(b"$CCCFG,SRC,1*31\r\n"));
    assert_eq!(r.d.counters().reboots, 1);
}

#[test]
fn losing_the_link_ends_every_send_in_progress() {
    let mut r = Rig::started();
    r.send(1, b"a", true).unwrap();
    r.send(2, b"b", false).unwrap();
    r.written();
    r.d.link_lost(r.now);
    let events = r.events();
    assert!(events.contains(&finished(1, SendFate::LinkLost)));
    assert!(events.contains(&finished(2, SendFate::LinkLost)));
    assert_eq!(r.d.state(), &ModemState::Disconnected);
}

#[test]
fn the_same_exchange_split_at_every_byte_gives_the_same_events() {
    let modem_says = [
        say(ModemSentence::Cyc {
            src: 1,
            dst: 2,
            rate: 1,
            ack: true,
            frames: 1,
        }),
        b"$CACYC,0,3,1,1,0,2*5A\r\n$CARXD,3,1,0,1,4142*60\r\n$CARXD,3,1,0,2,4344*67\r\n".to_vec(),
    ]
    .concat();
    let run = |cut: usize| {
        let mut r = Rig::started();
        r.send(1, b"Hello", true).unwrap();
        r.written();
        r.feed(&modem_says[..cut]);
        r.feed(&modem_says[cut..]);
        r.events()
    };
    let whole = run(modem_says.len());
    assert_eq!(whole.len(), 2, "{whole:?}");
    for cut in 0..modem_says.len() {
        assert_eq!(run(cut), whole, "cut at {cut}");
    }
}

/// An address read that is no number: the reason says what was sent, what came back and
/// what was expected.
#[test]
fn an_address_read_that_is_no_number_says_what_was_sent_and_expected() {
    let mut r = Rig::new(HostConfig::new(1));
    r.written();
    r.feed(b"$CACFG,SRC,1*33\r\n");
    assert_eq!(show(&r.written()), show(b"$CCCFQ,SRC*3A\r\n"));
    let answer = crate::whoi::Sentence::new("CA", "CFG", vec!["SRC".into(), "x".into()]);
    r.feed(&answer.encode());
    let ModemState::Unresponsive { reason } = r.d.state() else {
        panic!("{:?}", r.d.state());
    };
    assert!(reason.contains("sent $CCCFQ,SRC"), "{reason}");
    assert!(reason.contains("got $CACFG,SRC with \"x\""), "{reason}");
    assert!(
        reason.contains("expected the address it was given, 1"),
        "{reason}"
    );
}
