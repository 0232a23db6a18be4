//! Byte-level tests of the Micro-Modem's NMEA sentences. Checksums below were worked out
//! by hand (XOR of the bytes between `$` and `*`), not by the code under test.

use super::*;
use proptest::prelude::*;

fn modem(line: &[u8]) -> ModemSentence {
    let s = Sentence::parse(line, true).unwrap_or_else(|e| panic!("{e:?}: {}", show(line)));
    ModemSentence::from_sentence(&s).unwrap()
}

fn host(line: &[u8]) -> HostSentence {
    let s = Sentence::parse(line, true).unwrap_or_else(|e| panic!("{e:?}: {}", show(line)));
    HostSentence::from_sentence(&s).unwrap()
}

#[test]
fn checksums_are_the_xor_between_dollar_and_star() {
    assert_eq!(checksum(b"CCCFQ,SRC"), 0x3A);
    let s = Sentence::new("CC", "CFQ", vec!["SRC".into()]);
    assert_eq!(s.encode(), b"$CCCFQ,SRC*3A\r\n");
    assert_eq!(
        Sentence::parse(b"$CACFG,SRC,1*33", true).unwrap(),
        Sentence::new("CA", "CFG", vec!["SRC".into(), "1".into()])
    );
    // Lower-case hex is read too.
    assert!(Sentence::parse(b"$CACYC,0,1,2,1,1,2*5a", true).is_ok());
}

#[test]
fn a_wrong_or_missing_checksum_is_refused() {
    assert_eq!(
        Sentence::parse(b"$CACFG,SRC,1*34", true),
        Err(NmeaError::BadChecksum {
            computed: 0x33,
            found: "34".into()
        })
    );
    // One flipped bit in the body.
    assert!(matches!(
        Sentence::parse(b"$CACFG,SRC,3*33", true),
        Err(NmeaError::BadChecksum { .. })
    ));
    assert!(matches!(
        Sentence::parse(b"$CACFG,SRC,1*3", true),
        Err(NmeaError::BadChecksum { .. })
    ));
    assert!(matches!(
        Sentence::parse(b"$CACFG,SRC,1*XY", true),
        Err(NmeaError::BadChecksum { .. })
    ));
    assert_eq!(
        Sentence::parse(b"$CACFG,SRC,1", true),
        Err(NmeaError::NoChecksum)
    );
    assert!(Sentence::parse(b"$CACFG,SRC,1", false).is_ok());
}

#[test]
fn garbage_and_malformed_lines_are_refused() {
    assert!(matches!(
        Sentence::parse(b"CACFG,SRC,1*33", true),
        Err(NmeaError::Garbage(_))
    ));
    assert!(matches!(
        Sentence::parse(b"$\x01\x02*03", true),
        Err(NmeaError::Garbage(_))
    ));
    assert!(matches!(
        Sentence::parse(b"$CA", false),
        Err(NmeaError::Malformed(_))
    ));
    // Known sentences with fields missing or wrong.
    for line in [
        &b"$CACYC,0,1,2"[..],
        b"$CACYC,0,1,2,9,1,2",
        b"$CACYC,0,1,200,1,1,2",
        b"$CARXD,3,1,1,1,4865X",
        b"$CADRQ,000013,1,2,1,sixty,1",
        b"$CARDP,3,1,1,0,0,,1;5",
        b"$CARDP,3,1,1,0,0,,1;9;48656C6C6F",
    ] {
        let s = Sentence::parse(line, false).unwrap();
        assert!(ModemSentence::from_sentence(&s).is_err(), "{}", show(line));
    }
    assert!(Sentence::parse(&[b'$'; MAX_SENTENCE + 1], false).is_err());
}

#[test]
fn modem_sentences() {
    assert_eq!(
        modem(b"$CAREV,000012,AUV,2.0.26038*13"),
        ModemSentence::Rev {
            time: "000012".into(),
            kind: "AUV".into(),
            version: "2.0.26038".into()
        }
    );
    assert!(matches!(
        modem(b"$CAREV,000012,INIT,MM2*44"),
        ModemSentence::Rev { kind, .. } if kind == "INIT"
    ));
    assert_eq!(
        modem(b"$CACYC,0,1,2,1,1,2*5A"),
        ModemSentence::Cyc {
            src: 1,
            dst: 2,
            rate: 1,
            ack: true,
            frames: 2
        }
    );
    assert_eq!(
        modem(b"$CADRQ,000013,1,2,1,64,1*46"),
        ModemSentence::Drq {
            time: "000013".into(),
            src: 1,
            dst: 2,
            ack: true,
            bytes: 64,
            frame: 1
        }
    );
    assert_eq!(
        modem(b"$CARXD,3,1,1,1,48656C6C6F*1D"),
        ModemSentence::Rxd {
            src: 3,
            dst: 1,
            ack: true,
            frame: 1,
            data: b"Hello".to_vec()
        }
    );
    assert_eq!(
        modem(b"$CAACK,2,1,1,1*48"),
        ModemSentence::Ack {
            src: 2,
            dst: 1,
            frame: 1
        }
    );
    assert_eq!(
        modem(b"$CAMSG,BAD_CRC,1*20"),
        ModemSentence::Msg {
            kind: "BAD_CRC".into(),
            params: vec!["1".into()]
        }
    );
    assert!(matches!(
        modem(b"$CAMSG,PACKET_TIMEOUT,2*65"),
        ModemSentence::Msg { kind, .. } if kind == "PACKET_TIMEOUT"
    ));
    assert_eq!(
        modem(b"$CAERR,000014,NMEA,1,bad command*54"),
        ModemSentence::Err {
            time: "000014".into(),
            module: "NMEA".into(),
            code: "1".into(),
            text: "bad command".into()
        }
    );
    assert_eq!(
        modem(b"$CACFG,SRC,1*33"),
        ModemSentence::Cfg {
            param: "SRC".into(),
            value: "1".into()
        }
    );
    assert_eq!(
        modem(b"$CARDP,3,1,1,0,0,,1;5;48656C6C6F*20"),
        ModemSentence::Rdp {
            src: 3,
            dst: 1,
            rate: 1,
            ack: false,
            mini: Vec::new(),
            frames: vec![FdpFrame {
                crc_ok: true,
                data: b"Hello".to_vec()
            }]
        }
    );
    assert_eq!(
        modem(b"$CATXF,5*51"),
        ModemSentence::TxEnd(vec!["5".into()])
    );
}

#[test]
fn host_sentences() {
    assert_eq!(
        host(b"$CCCYC,0,1,2,1,1,2*58"),
        HostSentence::Cyc {
            src: 1,
            dst: 2,
            rate: 1,
            ack: true,
            frames: 2
        }
    );
    assert_eq!(
        host(b"$CCTXD,1,2,1,48656C6C6F*05"),
        HostSentence::Txd {
            src: 1,
            dst: 2,
            ack: true,
            data: b"Hello".to_vec()
        }
    );
    assert_eq!(
        host(b"$CCTDP,2,1,0,0,48656C6C6F*10"),
        HostSentence::Tdp {
            dst: 2,
            rate: 1,
            ack: false,
            data: b"Hello".to_vec()
        }
    );
    assert_eq!(
        host(b"$CCCFG,SRC,1*31"),
        HostSentence::Cfg {
            param: "SRC".into(),
            value: "1".into()
        }
    );
    assert_eq!(
        host(b"$CCCFQ,SRC*3A"),
        HostSentence::Cfq {
            param: "SRC".into()
        }
    );
    // The encoders write these very bytes.
    let cyc = HostSentence::Cyc {
        src: 1,
        dst: 2,
        rate: 1,
        ack: true,
        frames: 2,
    };
    assert_eq!(cyc.to_sentence().encode(), b"$CCCYC,0,1,2,1,1,2*58\r\n");
}

#[test]
fn rates_and_their_frames() {
    let expected = [
        (32, 1),
        (64, 3),
        (64, 3),
        (256, 2),
        (256, 2),
        (256, 8),
        (32, 6),
    ];
    for (rate, frames) in expected.iter().enumerate() {
        assert_eq!(rate_frames(rate as u8), Some(*frames));
    }
    assert_eq!(rate_frames(7), None);
    assert_eq!(hhmmss(3_725.9), "010205");
    assert_eq!(hhmmss(86_400.0 + 61.0), "000101");
}

#[test]
fn lines_split_at_every_byte_read_the_same() {
    let stream = b"$CACYC,0,1,2,1,1,2*5A\r\n\r\n$CARXD,3,1,1,1,48656C6C6F*1D\r\n$CCCFQ,SRC*3A\r$CACFG,SRC,1*33\n";
    let read = |parts: &[&[u8]]| {
        let mut r = LineReader::default();
        let mut lines = Vec::new();
        for p in parts {
            r.push(p);
            lines.extend(std::iter::from_fn(|| r.next()));
        }
        lines
    };
    let whole = read(&[stream]);
    assert_eq!(whole.len(), 4);
    for cut in 0..=stream.len() {
        assert_eq!(
            read(&[&stream[..cut], &stream[cut..]]),
            whole,
            "cut at {cut}"
        );
    }
}

#[test]
fn an_overlong_line_is_dropped_once_and_reading_goes_on() {
    let mut r = LineReader::default();
    r.push(&vec![b'x'; MAX_SENTENCE + 5]);
    assert!(matches!(r.next(), Some(Err(_))));
    r.push(b"yyyy\r\n$CATXF,5*51\r\n");
    assert_eq!(r.next(), Some(Ok(b"$CATXF,5*51".to_vec())));
    assert_eq!(r.next(), None);
}

fn any_modem_sentence() -> impl Strategy<Value = ModemSentence> {
    let addr = 0u8..=MAX_ADDRESS;
    let data = prop::collection::vec(any::<u8>(), 0..64);
    prop_oneof![
        (addr.clone(), addr.clone(), 0u8..7, any::<bool>(), 1u8..9).prop_map(
            |(src, dst, rate, ack, frames)| {
                ModemSentence::Cyc {
                    src,
                    dst,
                    rate,
                    ack,
                    frames,
                }
            }
        ),
        (
            addr.clone(),
            addr.clone(),
            any::<bool>(),
            1u8..9,
            data.clone()
        )
            .prop_map(|(src, dst, ack, frame, data)| {
                ModemSentence::Rxd {
                    src,
                    dst,
                    ack,
                    frame,
                    data,
                }
            }),
        (addr.clone(), addr.clone(), 1u8..9).prop_map(|(src, dst, frame)| ModemSentence::Ack {
            src,
            dst,
            frame
        }),
        (addr.clone(), addr.clone(), any::<bool>(), 0u32..300, 1u8..9).prop_map(
            |(src, dst, ack, bytes, frame)| {
                ModemSentence::Drq {
                    time: "120000".into(),
                    src,
                    dst,
                    ack,
                    bytes,
                    frame,
                }
            }
        ),
        (
            addr.clone(),
            addr,
            0u8..7,
            prop::collection::vec((any::<bool>(), data), 1..4)
        )
            .prop_map(|(src, dst, rate, frames)| {
                ModemSentence::Rdp {
                    src,
                    dst,
                    rate,
                    ack: false,
                    mini: Vec::new(),
                    frames: frames
                        .into_iter()
                        .map(|(crc_ok, data)| FdpFrame {
                            crc_ok,
                            data: if crc_ok { data } else { Vec::new() },
                        })
                        .collect(),
                }
            }),
        "[A-Z_]{1,12}".prop_map(|kind| ModemSentence::Msg {
            kind,
            params: vec!["1".into()]
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_lines_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300), required: bool) {
        let mut r = LineReader::default();
        r.push(&bytes);
        while let Some(line) = r.next() {
            if let Ok(line) = line {
                if let Ok(s) = Sentence::parse(&line, required) {
                    let _ = ModemSentence::from_sentence(&s);
                    let _ = HostSentence::from_sentence(&s);
                }
            }
        }
    }

    #[test]
    fn dollar_lines_never_panic(body in "[A-Z]{5}(,[0-9A-F;]{0,12}){0,8}", star: bool, cs: u8) {
        let line = if star { format!("${body}*{cs:02X}") } else { format!("${body}") };
        if let Ok(s) = Sentence::parse(line.as_bytes(), false) {
            let _ = ModemSentence::from_sentence(&s);
            let _ = HostSentence::from_sentence(&s);
        }
    }

    #[test]
    fn modem_sentences_round_trip(m in any_modem_sentence()) {
        let bytes = m.to_sentence().encode();
        prop_assert!(bytes.ends_with(b"\r\n"));
        let s = Sentence::parse(&bytes[..bytes.len() - 2], true).unwrap();
        prop_assert_eq!(ModemSentence::from_sentence(&s), Ok(m));
    }

    #[test]
    fn host_sentences_round_trip(
        src in 0u8..=MAX_ADDRESS, dst in 0u8..=MAX_ADDRESS, ack: bool,
        data in prop::collection::vec(any::<u8>(), 0..100), which in 0usize..3,
    ) {
        let h = match which {
            0 => HostSentence::Txd { src, dst, ack, data },
            1 => HostSentence::Tdp { dst, rate: 1, ack, data },
            _ => HostSentence::Cyc { src, dst, rate: 3, ack, frames: 2 },
        };
        let bytes = h.to_sentence().encode();
        let s = Sentence::parse(&bytes[..bytes.len() - 2], true).unwrap();
        prop_assert_eq!(HostSentence::from_sentence(&s), Ok(h));
    }
}
