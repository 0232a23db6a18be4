//! The EvoLogics host driver on bytes: what it writes, what it makes of what it reads.

use super::*;

struct Rig {
    d: HostDriver,
    now: Instant,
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
                Transmit::Datagram { .. } => panic!("the S2C driver writes a stream"),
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

    /// Runs the data-mode start-up the way a modem answers it.
    fn started() -> Self {
        let mut r = Rig::new(HostConfig::new(1));
        for (command, answer) in [
            (&b"+++AT!AL1\n"[..], &b"+++AT!AL:2:OK\r\n"[..]),
            (b"+++AT?AL\n", b"+++AT?AL:1:1\r\n"),
            (b"+++AT@ZX1\n", b"+++AT@ZX:2:OK\r\n"),
            (b"+++ATI0\n", b"+++ATI:11:S2C 1.9 EMU\r\n"),
            (b"+++AT?S\n", b"+++AT?S:17:INITIATION LISTEN\r\n"),
        ] {
            assert_eq!(show(&r.written()), show(command));
            r.feed(answer);
        }
        assert_eq!(r.d.state(), &ModemState::Ready);
        r.events();
        r
    }

    fn send(&mut self, id: u64, to: Address, payload: &[u8], ack: bool) {
        let frame = OutgoingFrame {
            destination: Destination::Unicast(to),
            payload: payload.to_vec(),
            ack,
        };
        self.d.send(SendId(id), frame, self.now).unwrap();
    }
}

fn show(bytes: &[u8]) -> String {
    bytes.escape_ascii().to_string()
}

fn finished(id: u64, fate: SendFate) -> DriverEvent {
    DriverEvent::Finished {
        id: SendId(id),
        fate,
    }
}

#[test]
fn start_up_sets_the_address_and_reads_the_modem() {
    let r = Rig::started();
    assert_eq!(r.d.info().address, Some(1));
    assert_eq!(r.d.info().revision.as_deref(), Some("S2C 1.9 EMU"));
    assert_eq!(r.d.info().link_status.as_deref(), Some("INITIATION LISTEN"));
}

#[test]
fn command_mode_start_up_ends_lines_as_configured() {
    let mut config = HostConfig::new(7);
    config.data_mode = false;
    config.line_end = LineEnd::Cr;
    config.extended_notifications = false;
    let mut r = Rig::new(config);
    for (command, answer) in [
        (&b"AT!AL7\r"[..], &b"OK\r\n"[..]),
        (b"AT?AL\r", b"7\r\n"),
        (b"ATI0\r", b"S2C\r\n"),
        (b"AT?S\r", b"ONLINE\r\n"),
    ] {
        assert_eq!(show(&r.written()), show(command));
        r.feed(answer);
    }
    assert_eq!(r.d.state(), &ModemState::Ready);
    r.send(1, 2, b"a,\r\n", false);
    assert_eq!(show(&r.written()), show(b"AT*SENDIM,4,2,noack,a,\r\n\r"));
    r.feed(b"OK\r\n");
    assert!(r.events().contains(&finished(1, SendFate::Sent)));
}

#[test]
fn an_acknowledged_send_is_delivered() {
    let mut r = Rig::started();
    r.send(1, 2, b"hello", true);
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,5,2,ack,hello\n"));
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    assert_eq!(r.events(), [DriverEvent::Accepted(SendId(1))]);
    r.feed(b"+++AT:23:SENDSTART,2,im,180000,0\r\n");
    r.feed(b"+++AT:13:DELIVEREDIM,2\r\n");
    assert_eq!(r.events(), [finished(1, SendFate::Delivered)]);
    assert_eq!(r.d.counters().delivered, 1);
    assert_eq!(r.d.counters().notifications, 1);
}

#[test]
fn failed_canceled_and_unanswered_acknowledgements() {
    let mut r = Rig::started();
    for id in 1..=3 {
        r.send(id, 2 + id as Address, b"x", true);
    }
    // One command at a time: the second waits for the first's OK.
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,1,3,ack,x\n"));
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,1,4,ack,x\n"));
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,1,5,ack,x\n"));
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    r.feed(b"+++AT:10:FAILEDIM,3\r\n+++AT:12:CANCELEDIM,4\r\n");
    let events = r.events();
    assert!(
        events.contains(&finished(1, SendFate::Failed)),
        "{events:?}"
    );
    assert!(
        events.contains(&finished(2, SendFate::Canceled)),
        "{events:?}"
    );
    r.advance(Duration::from_secs(29));
    let early = r.events();
    assert!(early.is_empty(), "{early:?}");
    r.advance(Duration::from_secs(2));
    assert_eq!(r.events(), [finished(3, SendFate::TimedOut)]);
}

#[test]
fn error_and_busy_replies_reject_the_send() {
    let mut r = Rig::started();
    r.send(1, 2, b"x", true);
    r.send(2, 2, b"y", false);
    r.written();
    r.feed(b"+++AT*SENDIM:18:ERROR WRONG FORMAT\r\n");
    r.feed(b"+++AT*SENDIM:18:BUSY BACKOFF STATE\r\n");
    let rejected = |id, kind, reason: &str| {
        finished(
            id,
            SendFate::Rejected {
                kind,
                reason: reason.into(),
            },
        )
    };
    assert_eq!(
        r.events(),
        [
            rejected(1, RejectKind::Error, "WRONG FORMAT"),
            rejected(2, RejectKind::Busy, "BACKOFF STATE")
        ]
    );
    assert_eq!(
        (r.d.counters().rejected_error, r.d.counters().rejected_busy),
        (1, 1)
    );
}

#[test]
fn a_send_with_no_reply_times_out_and_the_next_goes() {
    let mut r = Rig::started();
    r.send(1, 2, b"x", false);
    r.send(2, 2, b"y", false);
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,1,2,noack,x\n"));
    r.advance(Duration::from_secs(3));
    assert_eq!(r.events(), [finished(1, SendFate::TimedOut)]);
    assert_eq!(show(&r.written()), show(b"+++AT*SENDIM,1,2,noack,y\n"));
    // A late reply to some other command is not taken for this one's.
    r.feed(b"+++AT?AL:1:1\r\n");
    assert_eq!(r.d.counters().unexpected, 1);
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    assert!(r.events().contains(&finished(2, SendFate::Sent)));
}

#[test]
fn an_oversized_send_is_refused_before_anything_is_written() {
    let mut r = Rig::started();
    let frame = |len, destination, ack| OutgoingFrame {
        destination,
        payload: vec![b'x'; len],
        ack,
    };
    assert_eq!(
        r.d.send(SendId(1), frame(65, Destination::Unicast(2), false), r.now),
        Err(SendError::TooLong { len: 65, max: 64 })
    );
    assert_eq!(
        r.d.send(SendId(2), frame(1, Destination::Broadcast, true), r.now),
        Err(SendError::AckToBroadcast)
    );
    assert!(r.written().is_empty());
    assert!(r.events().is_empty());
    assert_eq!(r.d.counters().refused_oversize, 1);
    assert_eq!(r.d.counters().refused_other, 1);
    r.d.send(SendId(3), frame(64, Destination::Broadcast, false), r.now)
        .unwrap();
    assert!(r.written().starts_with(b"+++AT*SENDIM,64,255,noack,xxx"));
}

#[test]
fn a_full_queue_refuses_sends() {
    let mut r = Rig::started();
    for id in 0..17 {
        r.send(id, 2, b"x", false);
    }
    let more = OutgoingFrame {
        destination: Destination::Unicast(2),
        payload: vec![1],
        ack: false,
    };
    assert_eq!(
        r.d.send(SendId(99), more, r.now),
        Err(SendError::QueueFull(16))
    );
}

#[test]
fn received_messages_carry_their_link_quality() {
    let mut r = Rig::started();
    r.feed(b"+++AT:48:RECVIM,5,3,1,ack,180000,-52,187,2093,-0.50,hello\r\n");
    r.feed(b"+++AT:38:RECVIM,3,4,255,noack,1,-40,90,0.00,a\r\n\r\n");
    let frames: Vec<_> = r
        .events()
        .into_iter()
        .filter_map(|e| match e {
            DriverEvent::Received(f) => Some(f),
            _ => None,
        })
        .collect();
    assert_eq!(frames.len(), 2, "{frames:?}");
    let f = &frames[0];
    assert_eq!((f.source, f.destination), (3, Destination::Unicast(1)));
    assert!(f.ack_requested);
    assert_eq!(f.payload, b"hello");
    assert_eq!(f.quality.rssi_db, Some(-52.0));
    assert_eq!(f.quality.integrity, Some(187.0));
    assert_eq!(f.quality.propagation_time_s, Some(0.002093));
    assert_eq!(f.quality.relative_velocity_mps, Some(-0.5));
    assert_eq!(f.quality.duration_s, Some(0.18));
    assert_eq!(frames[1].destination, Destination::Broadcast);
    assert_eq!(frames[1].payload, b"a\r\n");
    assert_eq!(r.d.counters().received, 2);
}

#[test]
fn a_modem_that_refuses_the_address_is_unresponsive() {
    let mut r = Rig::new(HostConfig::new(1));
    for _ in 0..3 {
        assert_eq!(show(&r.written()), show(b"+++AT!AL1\n"));
        r.feed(b"+++AT!AL:18:ERROR WRONG FORMAT\r\n");
    }
    assert!(
        matches!(r.d.state(), ModemState::Unresponsive { reason } if reason.contains("WRONG FORMAT"))
    );
    // A modem that says it kept another address is no better.
    let mut r = Rig::new(HostConfig::new(1));
    r.written();
    r.feed(b"+++AT!AL:2:OK\r\n");
    r.written();
    r.feed(b"+++AT?AL:1:9\r\n");
    assert!(
        matches!(r.d.state(), ModemState::Unresponsive { reason } if reason.contains("address 9"))
    );
    // One that answers the address read with no number: the reason says what was sent,
    // what came back and what was expected.
    for (answer, got) in [
        (&b"+++AT?AL:2:OK\r\n"[..], "got OK, with no value"),
        (b"+++AT?AL:3:abc\r\n", "got \"abc\""),
    ] {
        let mut r = Rig::new(HostConfig::new(1));
        r.written();
        r.feed(b"+++AT!AL:2:OK\r\n");
        for _ in 0..3 {
            r.written();
            r.feed(answer);
        }
        let ModemState::Unresponsive { reason } = r.d.state() else {
            panic!("{:?}", r.d.state());
        };
        assert!(reason.contains("sent AT?AL"), "{reason}");
        assert!(reason.contains(got), "{reason}");
        assert!(
            reason.contains("expected the address it was given, 1"),
            "{reason}"
        );
    }
    // And one that never answers.
    let mut r = Rig::new(HostConfig::new(1));
    for _ in 0..3 {
        assert_eq!(show(&r.written()), show(b"+++AT!AL1\n"));
        r.advance(Duration::from_secs(3));
    }
    assert!(matches!(r.d.state(), ModemState::Unresponsive { .. }));
}

#[test]
fn optional_start_up_steps_may_fail() {
    let mut r = Rig::new(HostConfig::new(1));
    r.written();
    r.feed(b"+++AT!AL:2:OK\r\n");
    r.written();
    r.feed(b"+++AT?AL:1:1\r\n");
    for _ in 0..3 {
        assert_eq!(show(&r.written()), show(b"+++AT@ZX1\n"));
        r.feed(b"+++AT@ZX:19:ERROR NOT SUPPORTED\r\n");
    }
    assert_eq!(show(&r.written()), show(b"+++ATI0\n"));
}

#[test]
fn losing_the_link_ends_every_send_in_progress() {
    let mut r = Rig::started();
    r.send(1, 2, b"a", true);
    r.written();
    r.feed(b"+++AT*SENDIM:2:OK\r\n");
    r.send(2, 2, b"b", false);
    r.send(3, 2, b"c", false);
    r.events();
    r.d.link_lost(r.now);
    let events = r.events();
    for id in 1..=3 {
        assert!(
            events.contains(&finished(id, SendFate::LinkLost)),
            "{events:?}"
        );
    }
    assert_eq!(r.d.state(), &ModemState::Disconnected);
    assert_eq!(r.d.counters().link_lost, 3);
    assert!(r.d.poll_timeout().is_none());
}

#[test]
fn odd_input_is_counted_not_obeyed() {
    let mut r = Rig::started();
    r.feed(b"+++AT:13:DELIVEREDIM,7\r\n");
    r.feed(b"+++AT:23:RECVFAILED,-0.12,-61,20\r\n");
    r.feed(b"+++AT:12:ERROR EFAULT\r\n");
    r.feed(b"burst bytes");
    r.feed(b"+++AT:x:\r\n");
    let c = r.d.counters();
    assert_eq!(c.unexpected, 1);
    assert_eq!(c.bad_crc, 1);
    assert_eq!(c.modem_errors, 1);
    // The bytes after the bad frame header are read on as burst data.
    assert_eq!(c.raw_bytes, 11 + 4);
    assert_eq!(c.malformed, 1);
    assert!(r.events().is_empty());

    let mut config = HostConfig::new(1);
    config.data_mode = false;
    let mut r = Rig::new(config);
    r.feed(b"\x01\x02\x03\r\nDELIVEREDIM,x\r\n");
    assert_eq!((r.d.counters().garbage, r.d.counters().malformed), (1, 1));
}

#[test]
fn the_same_exchange_split_at_every_byte_gives_the_same_events() {
    let modem_says: &[u8] = b"+++AT*SENDIM:2:OK\r\n+++AT:48:RECVIM,5,3,1,ack,180000,-52,187,2093,-0.50,hello\r\n+++AT:13:DELIVEREDIM,2\r\n";
    let run = |cut: usize| {
        let mut r = Rig::started();
        r.send(1, 2, b"hello", true);
        r.written();
        r.feed(&modem_says[..cut]);
        r.feed(&modem_says[cut..]);
        r.events()
    };
    let whole = run(modem_says.len());
    assert_eq!(whole.len(), 3, "{whole:?}");
    for cut in 0..modem_says.len() {
        assert_eq!(run(cut), whole, "cut at {cut}");
    }
}
