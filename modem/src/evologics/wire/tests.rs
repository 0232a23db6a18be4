//! Byte-level tests of the S2C wire format, with vectors from the public drivers (the BIR
//! usbl driver's tests, evins' output formats).

use super::*;
use proptest::prelude::*;

fn parse_all(data_mode: bool, bytes: &[u8]) -> Vec<Result<ModemOutput, ParseError>> {
    let mut p = OutputParser::new(data_mode, None);
    p.push(bytes);
    std::iter::from_fn(|| p.next()).collect()
}

fn ok(data_mode: bool, bytes: &[u8]) -> Vec<ModemOutput> {
    parse_all(data_mode, bytes)
        .into_iter()
        .map(|r| r.unwrap_or_else(|e| panic!("{e:?} in {:?}", show(bytes))))
        .collect()
}

fn one(data_mode: bool, bytes: &[u8]) -> ModemOutput {
    let mut all = ok(data_mode, bytes);
    assert_eq!(all.len(), 1, "{all:?}");
    all.remove(0)
}

fn note(bytes: &[u8]) -> Notification {
    match one(false, bytes) {
        ModemOutput::Notification(n) => n,
        other => panic!("not a notification: {other:?}"),
    }
}

fn reply(command: Option<&str>, reply: Reply) -> ModemOutput {
    ModemOutput::Reply {
        command: command.map(str::to_string),
        reply,
    }
}

fn recv(bytes: &[u8]) -> Recv {
    match note(bytes) {
        Notification::Recv(r) => r,
        other => panic!("not a reception: {other:?}"),
    }
}

/// The BIR driver's binary payload: a NUL and a control byte inside.
const BINARY: [u8; 5] = [0x31, 0x32, 0x01, 0x00, 0x35];

fn with_payload(head: &[u8], payload: &[u8]) -> Vec<u8> {
    [head, payload, b"\r\n"].concat()
}

#[test]
fn command_mode_replies() {
    assert_eq!(one(false, b"OK\r\n"), reply(None, Reply::Ok));
    assert_eq!(
        one(false, b"ERROR WRONG FORMAT\r\n"),
        reply(None, Reply::Error("WRONG FORMAT".into()))
    );
    assert_eq!(
        one(false, b"BUSY BACKOFF STATE\r\n"),
        reply(None, Reply::Busy("BACKOFF STATE".into()))
    );
    assert_eq!(one(false, b"5\r\n"), reply(None, Reply::Value("5".into())));
    assert_eq!(
        one(false, b"INITIATION LISTEN\r\n"),
        reply(None, Reply::Value("INITIATION LISTEN".into()))
    );
    // The modem's own trouble is no reply to a command.
    assert_eq!(
        note(b"ERROR EFAULT\r\n"),
        Notification::AsyncError("EFAULT".into())
    );
}

#[test]
fn delivery_notifications() {
    assert_eq!(note(b"DELIVEREDIM,2\r\n"), Notification::DeliveredIm(2));
    assert_eq!(note(b"FAILEDIM,3\r\n"), Notification::FailedIm(3));
    assert_eq!(note(b"CANCELEDIM,4\r\n"), Notification::CanceledIm(4));
    assert_eq!(
        note(b"DELIVERED,12,2\r\n"),
        Notification::Delivered {
            count: 12,
            destination: 2
        }
    );
    assert_eq!(
        note(b"FAILED,1,7\r\n"),
        Notification::Failed {
            count: 1,
            destination: 7
        }
    );
    assert_eq!(
        note(b"EXPIREDIMS,2\r\n"),
        Notification::Dropped {
            keyword: "EXPIREDIMS".into(),
            destination: 2
        }
    );
}

#[test]
fn extended_notifications() {
    assert_eq!(note(b"RECVSTART\r\n"), Notification::RecvStart);
    let end = Notification::RecvEnd {
        timestamp_us: 3_349_740_869,
        duration_us: 182_272,
        rssi_db: -40,
        integrity: 120,
    };
    assert_eq!(note(b"RECVEND,3349740869,182272,-40,120\r\n"), end);
    // The BIR vector has a fifth field.
    assert_eq!(note(b"RECVEND,3349740869,182272,-40,120,0.1000\r\n"), end);
    assert_eq!(
        note(b"RECVFAILED,-0.12,-61,20\r\n"),
        Notification::RecvFailed {
            velocity_mps: -0.12,
            rssi_db: -61,
            integrity: 20
        }
    );
    assert_eq!(
        note(b"SENDSTART,2,im,180000,0\r\n"),
        Notification::SendStart {
            address: 2,
            kind: "im".into(),
            duration_us: 180_000,
            delay_us: 0
        }
    );
    assert_eq!(
        note(b"SENDEND,2,im,3349740869,182272\r\n"),
        Notification::SendEnd {
            address: 2,
            kind: "im".into(),
            timestamp_us: 3_349_740_869,
            duration_us: 182_272
        }
    );
    let usbllong = b"USBLLONG,455.600823,455.346033,1,1.2601,0.9197,-0.3958,1.2601,0.9197,-0.3958,0.0000,-0.0000,0.0000,1073,-37,146,0.0022\r\n";
    match note(usbllong) {
        Notification::Usbl { keyword, values } => {
            assert_eq!(keyword, "USBLLONG");
            assert_eq!(values.len(), 16);
            assert_eq!(values[13], -37.0);
        }
        other => panic!("{other:?}"),
    }
    let angles = b"USBLANGLES,1.5,1.4,1,0.1,0.2,0.3,0.4,0.5,0.6,0.7,-40,150,0.01\r\n";
    assert!(matches!(note(angles), Notification::Usbl { values, .. } if values.len() == 13));
    assert_eq!(
        note(b"BITRATE,local,976\r\n"),
        Notification::Other {
            keyword: "BITRATE".into(),
            params: "local,976".into()
        }
    );
    assert!(matches!(note(b"PHYON\r\n"), Notification::Other { .. }));
}

#[test]
fn recvim_standard_layout_with_binary_payload() {
    // The BIR driver's command-mode vector.
    let r = recv(&with_payload(b"RECVIM,5,1,2,ack,312,14,11,0.03,", &BINARY));
    assert_eq!(
        (r.source, r.destination, r.flag),
        (1, 2, Some(AckFlag::Ack))
    );
    assert_eq!(
        (r.duration_us, r.rssi_db, r.integrity),
        (Some(312), Some(14), Some(11))
    );
    assert_eq!(r.velocity_mps, Some(0.03));
    assert_eq!(r.propagation_time_us, None);
    assert_eq!(r.payload, BINARY);
    assert_eq!(r.layout(), RecvimLayout::Standard);
}

#[test]
fn recvim_with_propagation_time() {
    let r = recv(b"RECVIM,5,3,1,noack,180000,-52,187,2093,-0.50,hello\r\n");
    assert_eq!(r.propagation_time_us, Some(2093));
    assert_eq!(r.velocity_mps, Some(-0.5));
    assert_eq!(r.payload, b"hello");
    assert_eq!(r.layout(), RecvimLayout::WithPropagationTime);
}

#[test]
fn payloads_with_line_ends_and_commas_in_both_layouts() {
    let payload = b"a,\r\nb,c\r\n,";
    for head in [
        &b"RECVIM,10,1,2,ack,312,-14,110,0.03,"[..],
        &b"RECVIM,10,1,2,ack,312,-14,110,2093,0.03,"[..],
        &b"RECVIM,p7,10,1,2,ack,312,-14,110,0.03,"[..],
    ] {
        let bytes = with_payload(head, payload);
        let r = recv(&bytes);
        assert_eq!(r.payload, payload, "{}", show(&bytes));
        assert_eq!(r.source, 1);
    }
    // Two in a row, the second starting where the first's \r\n would be misread.
    let stream = [
        with_payload(b"RECVIM,10,1,2,ack,312,-14,110,0.03,", payload),
        with_payload(b"RECVIM,2,4,2,noack,312,-14,110,0.03,", b"\r\n"),
    ]
    .concat();
    let all = ok(false, &stream);
    assert_eq!(all.len(), 2);
    assert!(
        matches!(&all[1], ModemOutput::Notification(Notification::Recv(r)) if r.payload == b"\r\n" && r.source == 4)
    );
}

#[test]
fn a_parser_learns_the_older_layout_and_still_reads_the_newer() {
    let mut p = OutputParser::new(false, None);
    assert_eq!(p.preferred_layout(), RecvimLayout::Standard);
    p.push(b"RECVIM,3,1,2,noack,10,-50,100,2000,0.00,abc\r\n");
    assert!(matches!(
        p.next(),
        Some(Ok(ModemOutput::Notification(Notification::Recv(_))))
    ));
    assert_eq!(p.preferred_layout(), RecvimLayout::WithPropagationTime);
    // Standard-layout message, last in the stream, whose payload holds a comma: the older
    // layout would need bytes that never come; the newer one fits now.
    p.push(b"RECVIM,5,1,2,noack,10,-50,100,0.00,ab,cd\r\n");
    match p.next() {
        Some(Ok(ModemOutput::Notification(Notification::Recv(r)))) => {
            assert_eq!(r.payload, b"ab,cd");
            assert_eq!(r.propagation_time_us, None);
        }
        other => panic!("{other:?}"),
    }
    // A fixed layout never changes.
    let mut fixed = OutputParser::new(false, Some(RecvimLayout::Standard));
    fixed.push(b"RECVIM,3,1,2,noack,10,-50,100,2000,0.00,abc\r\n");
    assert!(fixed.next().is_some());
    assert_eq!(fixed.preferred_layout(), RecvimLayout::Standard);
}

#[test]
fn other_counted_receptions() {
    let ims = recv(b"RECVIMS,3,1,2,1234567,3000,-40,150,0.10,x\ny\r\n");
    assert_eq!(
        (ims.kind, ims.timestamp_us),
        (RecvKind::Ims, Some(1_234_567))
    );
    assert_eq!(ims.payload, b"x\ny");
    let pbm = recv(b"RECVPBM,2,1,2,3000,-40,150,0.10,\r\n\r\n");
    assert_eq!(
        (pbm.kind, pbm.payload.as_slice()),
        (RecvKind::Pbm, &b"\r\n"[..])
    );
    let burst = recv(b"RECV,4,1,2,13917,-40,150,2093,0.00,abcd\r\n");
    assert_eq!((burst.kind, burst.bitrate), (RecvKind::Burst, Some(13917)));
}

#[test]
fn data_mode_frames() {
    // The BIR vector: a notification frame of 37 bytes holding a RECVIM with binary data.
    let framed = with_payload(b"+++AT:37:RECVIM,5,1,2,ack,312,14,11,0.03,", &BINARY);
    match one(true, &framed) {
        ModemOutput::Notification(Notification::Recv(r)) => assert_eq!(r.payload, BINARY),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        one(true, b"+++AT*SENDIM:2:OK\r\n"),
        reply(Some("*SENDIM"), Reply::Ok)
    );
    assert_eq!(
        one(true, b"+++AT?AL:1:5\r\n"),
        reply(Some("?AL"), Reply::Value("5".into()))
    );
    assert_eq!(
        one(true, b"+++AT*SENDIM:15:BUSY IM SENDING\r\n"),
        reply(Some("*SENDIM"), Reply::Busy("IM SENDING".into()))
    );
    assert_eq!(
        one(true, b"+++AT:13:DELIVEREDIM,2\r\n"),
        ModemOutput::Notification(Notification::DeliveredIm(2))
    );
    // A multi-line reply is one counted body.
    assert_eq!(
        one(true, b"+++AT&V:10:a: 1\nb: 2\n\r\n"),
        reply(Some("&V"), Reply::Value("a: 1\nb: 2\n".into()))
    );
}

#[test]
fn a_frame_inside_a_payload_is_payload() {
    // The BIR "inception" vector: a RECVIM whose payload is itself a +++AT frame.
    let inner = [b"RECVIM,5,1,2,ack,312,14,11,0.03,".as_slice(), &BINARY].concat();
    let framed_inner = [
        b"+++AT:".as_slice(),
        inner.len().to_string().as_bytes(),
        b":",
        &inner,
        b"\r\n",
    ]
    .concat();
    let outer_body = [
        b"RECVIM,".as_slice(),
        framed_inner.len().to_string().as_bytes(),
        b",1,2,ack,312,14,11,0.03,",
        &framed_inner,
    ]
    .concat();
    let outer = [
        b"+++AT:".as_slice(),
        outer_body.len().to_string().as_bytes(),
        b":",
        &outer_body,
        b"\r\n",
    ]
    .concat();
    match one(true, &outer) {
        ModemOutput::Notification(Notification::Recv(r)) => assert_eq!(r.payload, framed_inner),
        other => panic!("{other:?}"),
    }
}

#[test]
fn raw_data_around_frames() {
    let raw = |b: &[u8]| ModemOutput::RawData(b.to_vec());
    let frame = reply(None, Reply::Value("12345".into()));
    assert_eq!(
        ok(true, b"12345+++AT:5:12345\r\n"),
        [raw(b"12345"), frame.clone()]
    );
    assert_eq!(
        ok(true, b"12345++++AT:5:12345\r\n"),
        [raw(b"12345+"), frame.clone()]
    );
    assert_eq!(
        ok(true, b"+++A+++A++++++AT:5:12345\r\n"),
        [raw(b"+++A+++A+++"), frame]
    );
    // A possible frame start at the end is held back.
    let mut p = OutputParser::new(true, None);
    p.push(b"12345++");
    assert_eq!(p.next(), Some(Ok(raw(b"12345"))));
    assert_eq!(p.next(), None);
    assert_eq!(p.pending(), 2);
    p.push(b"x");
    assert_eq!(p.next(), Some(Ok(raw(b"++x"))));
    assert_eq!(ok(true, b"123++12"), [raw(b"123++12")]);
}

#[test]
fn garbage_truncated_and_overlong_input_is_dropped_and_reading_goes_on() {
    let cases: Vec<Vec<u8>> = vec![
        b"\x00\x01\xFFjunk\r\n".to_vec(),
        b"DELIVEREDIM,abc\r\n".to_vec(),
        b"DELIVEREDIM\r\n".to_vec(),
        b"RECVIM,5,1,2\r\n".to_vec(),
        b"RECVEND,1,2\r\n".to_vec(),
        // The BIR vector with a wrong size: 1 byte announced, 5 sent.
        with_payload(b"RECVIM,1,1,2,ack,312,14,11,0.03,", &BINARY),
        b"RECVIM,5,1,2,ack,312,14,11,0.03,hel\r\n".to_vec(),
        b"RECVIM,2,300,2,ack,312,14,11,0.03,hi\r\n".to_vec(),
        b"RECVIM,2,1,2,maybe,312,14,11,0.03,hi\r\n".to_vec(),
        b"+++AT:x:OK\r\n".to_vec(),
        b"+++AT:5:OK\r\n".to_vec(),
    ];
    for case in cases {
        let stream = [case.as_slice(), b"DELIVEREDIM,9\r\n"].concat();
        let all = parse_all(false, &stream);
        assert!(all.iter().any(|r| r.is_err()), "{}: {all:?}", show(&case));
        assert_eq!(
            all.last(),
            Some(&Ok(ModemOutput::Notification(Notification::DeliveredIm(9)))),
            "{}: {all:?}",
            show(&case)
        );
    }
    let long = vec![b'x'; MAX_LINE + 10];
    let all = parse_all(false, &long);
    assert!(matches!(all[0], Err(ParseError::Overlong(_))), "{all:?}");
    assert!(matches!(
        parse_all(false, b"\x00\x01\xFFjunk\r\n")[0],
        Err(ParseError::Garbage(_))
    ));
}

/// A stream of every kind of message.
fn mixed_stream() -> Vec<u8> {
    [
        b"OK\r\n".as_slice(),
        &with_payload(b"RECVIM,10,1,2,ack,312,-14,110,0.03,", b"a,\r\nb,c\r\n,"),
        b"DELIVEREDIM,2\r\n",
        &with_payload(b"RECVIM,5,1,2,ack,312,14,11,0.03,", &BINARY),
        b"RECVEND,3349740869,182272,-40,120\r\n",
        b"ERROR WRONG FORMAT\r\n",
    ]
    .concat()
}

fn mixed_framed() -> Vec<u8> {
    [
        b"+++AT*SENDIM:2:OK\r\n".as_slice(),
        &with_payload(b"+++AT:37:RECVIM,5,1,2,ack,312,14,11,0.03,", &BINARY),
        b"raw",
        b"+++AT:13:DELIVEREDIM,2\r\n",
        b"+++AT?AL:1:5\r\n",
    ]
    .concat()
}

#[test]
fn a_stream_split_at_every_byte_parses_the_same() {
    for (data_mode, stream) in [(false, mixed_stream()), (true, mixed_framed())] {
        let whole = parse_all(data_mode, &stream);
        assert!(whole.iter().all(Result::is_ok), "{whole:?}");
        for cut in 0..=stream.len() {
            let mut p = OutputParser::new(data_mode, None);
            let mut got = Vec::new();
            for part in [&stream[..cut], &stream[cut..]] {
                p.push(part);
                got.extend(std::iter::from_fn(|| p.next()));
            }
            assert_eq!(merge_raw(got), merge_raw(whole.clone()), "cut at {cut}");
        }
        let mut p = OutputParser::new(data_mode, None);
        let mut got = Vec::new();
        for b in &stream {
            p.push(std::slice::from_ref(b));
            got.extend(std::iter::from_fn(|| p.next()));
        }
        assert_eq!(merge_raw(got), merge_raw(whole), "byte by byte");
    }
}

/// Burst data may come in more pieces when the stream is cut; join neighbours.
fn merge_raw(items: Vec<Result<ModemOutput, ParseError>>) -> Vec<Result<ModemOutput, ParseError>> {
    let mut out: Vec<Result<ModemOutput, ParseError>> = Vec::new();
    for item in items {
        if let (Some(Ok(ModemOutput::RawData(prev))), Ok(ModemOutput::RawData(more))) =
            (out.last_mut(), &item)
        {
            prev.extend_from_slice(more);
            continue;
        }
        out.push(item);
    }
    out
}

fn commands(data_mode: bool, bytes: &[u8]) -> Vec<Result<HostInput, ParseError>> {
    let mut p = CommandParser::new(data_mode);
    p.push(bytes);
    std::iter::from_fn(|| p.next()).collect()
}

fn command(ties: bool, command: Command) -> Result<HostInput, ParseError> {
    Ok(HostInput::Command { ties, command })
}

fn at(name: &str, params: &str) -> Command {
    Command::At {
        name: name.into(),
        params: params.into(),
    }
}

fn sendim(destination: Address, flag: AckFlag, payload: &[u8]) -> Command {
    Command::Send {
        kind: SendKind::Im,
        pid: None,
        destination,
        flag: Some(flag),
        timestamp_us: None,
        payload: payload.to_vec(),
    }
}

#[test]
fn host_commands_in_command_mode() {
    assert_eq!(
        commands(false, b"AT*SENDIM,5,2,ack,hello\n"),
        [command(false, sendim(2, AckFlag::Ack, b"hello"))]
    );
    assert_eq!(
        commands(false, b"AT*SENDIM,6,2,noack,a,\r\nb,\r\n"),
        [command(false, sendim(2, AckFlag::Noack, b"a,\r\nb,"))]
    );
    let mut with_pid = sendim(255, AckFlag::Force, b"x");
    if let Command::Send { pid, .. } = &mut with_pid {
        *pid = Some(3);
    }
    assert_eq!(
        commands(false, b"AT*SENDIM,p3,1,255,force,x\r"),
        [command(false, with_pid)]
    );
    assert_eq!(
        commands(false, b"AT!AL5\rAT?AL\r\nATI0\nAT@ZX1\nAT&V\nATO\n"),
        [
            command(false, at("!AL", "5")),
            command(false, at("?AL", "")),
            command(false, at("I", "0")),
            command(false, at("@ZX", "1")),
            command(false, at("&V", "")),
            command(false, at("O", "")),
        ]
    );
    let ims = commands(false, b"AT*SENDIMS,2,3,,ab\n");
    assert!(matches!(
        &ims[0],
        Ok(HostInput::Command {
            command: Command::Send {
                kind: SendKind::Ims,
                timestamp_us: None,
                ..
            },
            ..
        })
    ));
}

#[test]
fn host_commands_in_data_mode() {
    assert_eq!(
        commands(true, b"+++AT*SENDIM,5,2,ack,hello\n+++AT!AL5\n"),
        [
            command(true, sendim(2, AckFlag::Ack, b"hello")),
            command(true, at("!AL", "5"))
        ]
    );
    assert_eq!(
        commands(true, b"burst+++AT?AL\n"),
        [
            Ok(HostInput::RawData(b"burst".to_vec())),
            command(true, at("?AL", ""))
        ]
    );
}

#[test]
fn bad_host_commands_are_refused_and_reading_goes_on() {
    for bad in [
        &b"AT*SENDIM,x,2,ack,hi\n"[..],
        b"AT*SENDIM,2,2,ack,hello\n",
        b"AT*SENDIM,5,2,maybe,hello\n",
        b"AT*SENDIM,5,999,ack,hello\n",
        b"hello\n",
        b"AT\x01\n",
    ] {
        let all = commands(false, &[bad, b"AT?AL\n"].concat());
        assert!(all[0].is_err(), "{}: {all:?}", show(bad));
        assert_eq!(
            all.last(),
            Some(&command(false, at("?AL", ""))),
            "{}",
            show(bad)
        );
    }
}

#[test]
fn host_commands_split_at_every_byte_parse_the_same() {
    let stream =
        b"AT*SENDIM,6,2,ack,a,\r\nb,\nAT!AL3\r\n+++AT*SENDIM,2,3,noack,\n\n\nAT?S\r".to_vec();
    let whole = commands(false, &stream);
    assert_eq!(whole.len(), 4, "{whole:?}");
    for cut in 0..=stream.len() {
        let mut p = CommandParser::new(false);
        let mut got = Vec::new();
        for part in [&stream[..cut], &stream[cut..]] {
            p.push(part);
            got.extend(std::iter::from_fn(|| p.next()));
        }
        assert_eq!(got, whole, "cut at {cut}");
    }
}

#[test]
fn encoders_write_what_the_parsers_read() {
    let c = sendim(2, AckFlag::Ack, b"a\r\n,");
    assert_eq!(c.to_bytes(false, b"\n"), b"AT*SENDIM,4,2,ack,a\r\n,\n");
    assert_eq!(c.to_bytes(true, b"\n"), b"+++AT*SENDIM,4,2,ack,a\r\n,\n");
    assert_eq!(frame_ties("*SENDIM", b"OK"), b"+++AT*SENDIM:2:OK\r\n");
    assert_eq!(
        Recv::im(1, 2, AckFlag::Ack, BINARY.to_vec()).encode(),
        [b"RECVIM,5,1,2,ack,0,0,0,0.00,".as_slice(), &BINARY].concat()
    );
}

fn any_recv() -> impl Strategy<Value = Recv> {
    (
        prop_oneof![
            Just(RecvKind::Im),
            Just(RecvKind::Ims),
            Just(RecvKind::Pbm),
            Just(RecvKind::Burst)
        ],
        prop::option::of(0u32..100_000),
        any::<u8>(),
        any::<u8>(),
        prop::collection::vec(any::<u8>(), 0..80),
        (
            0u64..10_000_000,
            -120i32..0,
            0i32..255,
            prop::option::of(0u64..10_000_000),
        ),
        (-999i32..999, 0u64..u64::from(u32::MAX), 0u32..20_000),
    )
        .prop_map(
            |(
                kind,
                pid,
                source,
                destination,
                payload,
                (dur, rssi, int, ptime),
                (v, ts, bitrate),
            )| {
                let mut r = Recv {
                    kind,
                    pid,
                    source,
                    destination,
                    flag: None,
                    duration_us: None,
                    rssi_db: Some(rssi),
                    integrity: Some(int),
                    propagation_time_us: None,
                    velocity_mps: Some(f64::from(v) / 100.0),
                    timestamp_us: None,
                    bitrate: None,
                    payload,
                };
                match kind {
                    RecvKind::Im => {
                        r.flag = Some(AckFlag::Noack);
                        r.duration_us = Some(dur);
                        r.propagation_time_us = ptime;
                    }
                    RecvKind::Ims => {
                        r.timestamp_us = Some(ts);
                        r.duration_us = Some(dur);
                    }
                    RecvKind::Pbm => r.duration_us = Some(dur),
                    RecvKind::Burst => {
                        r.bitrate = Some(bitrate);
                        r.propagation_time_us = Some(dur);
                    }
                }
                r
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_bytes_never_panic_either_parser(
        chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..64), 0..16),
        data_mode: bool,
    ) {
        let mut out = OutputParser::new(data_mode, None);
        let mut cmd = CommandParser::new(data_mode);
        for chunk in &chunks {
            out.push(chunk);
            cmd.push(chunk);
            while out.next().is_some() {}
            while cmd.next().is_some() {}
        }
        prop_assert!(out.pending() <= MAX_COUNTED + MAX_LINE + 64);
    }

    #[test]
    fn mutated_real_messages_never_panic(
        at in 0usize..200, byte: u8, framed: bool,
    ) {
        let mut stream = if framed { mixed_framed() } else { mixed_stream() };
        let i = at % stream.len();
        stream[i] = byte;
        let mut p = OutputParser::new(framed, None);
        p.push(&stream);
        while p.next().is_some() {}
    }

    #[test]
    fn received_messages_round_trip(recv in any_recv(), framed: bool) {
        let body = recv.encode();
        let bytes = if framed { frame_ties("", &body) } else { line(&body) };
        let mut p = OutputParser::new(framed, Some(recv.layout()));
        p.push(&bytes);
        let parsed = p.next();
        prop_assert_eq!(parsed, Some(Ok(ModemOutput::Notification(Notification::Recv(recv)))));
        prop_assert_eq!(p.next(), None);
    }

    #[test]
    fn auto_layout_reads_what_either_firmware_wrote(recv in any_recv(), ptime in prop::option::of(0u64..10_000_000)) {
        let recv = Recv {
            kind: RecvKind::Im,
            flag: Some(AckFlag::Ack),
            duration_us: Some(10),
            propagation_time_us: ptime,
            timestamp_us: None,
            bitrate: None,
            ..recv
        };
        let bytes = line(&recv.encode());
        let mut p = OutputParser::new(false, None);
        p.push(&bytes);
        let parsed = p.next();
        if recv.layout() == RecvimLayout::Standard {
            prop_assert_eq!(parsed, Some(Ok(ModemOutput::Notification(Notification::Recv(recv)))));
        } else {
            // An older-layout message is read as such unless its payload happens to hold
            // "\r\n" exactly where the newer layout would end it.
            let misread = match &parsed {
                Some(Ok(ModemOutput::Notification(Notification::Recv(r)))) => r != &recv,
                _ => true,
            };
            let w = format!("{:.2},", recv.velocity_mps.unwrap_or(0.0)).len();
            let n = recv.payload.len();
            let ambiguous = n >= w && recv.payload[n - w..n - w + 2] == *b"\r\n";
            prop_assert!(!misread || ambiguous, "{:?}", parsed);
        }
    }

    #[test]
    fn commands_round_trip(
        destination: u8, ack: bool, payload in prop::collection::vec(any::<u8>(), 1..64),
        ties: bool, end in prop_oneof![Just(&b"\n"[..]), Just(&b"\r"[..]), Just(&b"\r\n"[..])],
    ) {
        let c = sendim(destination, if ack { AckFlag::Ack } else { AckFlag::Noack }, &payload);
        let mut p = CommandParser::new(ties);
        p.push(&c.to_bytes(ties, end));
        prop_assert_eq!(p.next(), Some(Ok(HostInput::Command { ties, command: c })));
        prop_assert_eq!(p.next(), None);
    }

    #[test]
    fn notifications_round_trip(kind in 0usize..6, a: u8, n in 0u64..1_000_000, rssi in -120i32..0, int in 0i32..255) {
        let note = match kind {
            0 => Notification::DeliveredIm(a),
            1 => Notification::FailedIm(a),
            2 => Notification::CanceledIm(a),
            3 => Notification::RecvEnd { timestamp_us: n, duration_us: n / 2, rssi_db: rssi, integrity: int },
            4 => Notification::SendStart { address: a, kind: "im".into(), duration_us: n, delay_us: 0 },
            _ => Notification::RecvFailed { velocity_mps: 0.25, rssi_db: rssi, integrity: int },
        };
        let mut p = OutputParser::new(false, None);
        p.push(&line(&note.encode()));
        prop_assert_eq!(p.next(), Some(Ok(ModemOutput::Notification(note))));
    }
}
