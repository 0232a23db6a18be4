use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use proptest::collection::vec;
use proptest::prelude::*;
use serde::Serialize;

use super::*;
use crate::names::{NodeName, RunId, MAX_NAME_LEN};
use crate::strategies::*;
use crate::types::*;

/// Counts the bytes each thread allocates, so that a test can bound what one decode asks
/// for (tests run on parallel threads; a global count would mix them).
struct CountingAllocator;

thread_local! {
    static ALLOCATED: Cell<usize> = const { Cell::new(0) };
}

fn count(bytes: usize) {
    // try_with: the allocator also runs while a thread's locals are being torn down.
    let _ = ALLOCATED.try_with(|total| total.set(total.get().saturating_add(bytes)));
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// The result of `f` and the bytes it allocated (an upper bound of its peak).
fn allocated_by<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCATED.with(Cell::get);
    let result = f();
    (result, ALLOCATED.with(Cell::get) - before)
}

#[test]
fn the_allocation_counter_counts() {
    // Otherwise the allocation bounds below would hold vacuously.
    let (buffer, allocated) = allocated_by(|| vec![1u8; 100_000]);
    assert!(allocated >= 100_000, "{allocated}");
    drop(buffer);
}

fn header() -> Header {
    Header {
        run: RunId::new("collab13-cnet-s1").unwrap(),
        sender: NodeName::auv(1),
        seq: 41,
        scan: 17,
        sim_time_s: 1020.5,
    }
}

/// Decodes `bytes` as every type and as any, which must not panic whatever the bytes.
fn decode_everything(bytes: &[u8], stats: &mut DecodeStats) {
    stats.record(&decode::<Ping>(bytes));
    stats.record(&decode::<Nav>(bytes));
    stats.record(&decode::<Contacts>(bytes));
    stats.record(&decode::<ContactReport>(bytes));
    stats.record(&decode::<Truth>(bytes));
    stats.record(&decode::<FilterSummary>(bytes));
    stats.record(&decode::<Plan>(bytes));
    stats.record(&decode::<LinkStats>(bytes));
    stats.record(&decode::<Snapshot>(bytes));
    stats.record(&decode::<Particles>(bytes));
    stats.record(&decode::<RunEnd>(bytes));
    stats.record(&decode::<LinkClosed>(bytes));
    stats.record(&decode::<Replica>(bytes));
    stats.record(&decode::<Rejoin>(bytes));
    stats.record(&decode::<NodeLog>(bytes));
    stats.record(&decode_any(bytes));
}

macro_rules! round_trips {
    ($($test:ident: $ty:ident from $strategy:ident),* $(,)?) => {
        proptest! {
            $(
                #[test]
                fn $test(header in crate::strategies::header(), body in $strategy()) {
                    let envelope = Envelope::new(header, body);
                    let bytes = encode(&envelope).unwrap();
                    prop_assert_eq!(&bytes[..2], &[SCHEMA_VERSION as u8, $ty::KIND as u8]);
                    prop_assert_eq!(decode::<$ty>(&bytes), Ok(envelope.clone()));
                    let any = decode_any(&bytes).unwrap();
                    prop_assert_eq!(&any.header, &envelope.header);
                    prop_assert_eq!(any.body, Body::$ty(envelope.body));
                }
            )*
        }
    };
}

round_trips!(
    ping_round_trips: Ping from ping,
    nav_round_trips: Nav from nav,
    contacts_round_trip: Contacts from contacts,
    contact_report_round_trips: ContactReport from contact_report,
    truth_round_trips: Truth from truth,
    filter_summary_round_trips: FilterSummary from filter_summary,
    plan_round_trips: Plan from plan,
    link_stats_round_trip: LinkStats from link_stats,
    snapshot_round_trips: Snapshot from snapshot,
    particles_round_trip: Particles from particles,
    run_end_round_trips: RunEnd from run_end,
    link_closed_round_trips: LinkClosed from link_closed,
    replica_round_trips: Replica from replica,
    rejoin_round_trips: Rejoin from rejoin,
    node_log_round_trips: NodeLog from node_log,
);

proptest! {
    #[test]
    fn any_round_trips(header in crate::strategies::header(), body in body()) {
        let envelope = Envelope::new(header, body);
        let bytes = encode_any(&envelope).unwrap();
        prop_assert_eq!(decode_any(&bytes), Ok(envelope));
    }

    #[test]
    fn random_bytes_never_panic_nor_allocate_much(bytes in vec(any::<u8>(), 0..4096)) {
        let mut stats = DecodeStats::default();
        let ((), allocated) = allocated_by(|| decode_everything(&bytes, &mut stats));
        prop_assert_eq!(stats.decoded + stats.failures(), 16);
        prop_assert!(allocated <= 2 * MAX_MESSAGE_BYTES, "{allocated} bytes");
    }

    /// Random bytes behind a valid version and kind, so that the header and body decoders
    /// see them rather than the version check.
    #[test]
    fn random_bodies_never_panic(kind in 0u8..=16, rest in vec(any::<u8>(), 0..4096)) {
        let mut bytes = vec![SCHEMA_VERSION as u8, kind];
        bytes.extend(rest);
        let mut stats = DecodeStats::default();
        let ((), allocated) = allocated_by(|| decode_everything(&bytes, &mut stats));
        prop_assert_eq!(stats.decoded + stats.failures(), 16);
        prop_assert!(allocated <= 2 * MAX_MESSAGE_BYTES, "{allocated} bytes");
    }

    /// A valid message with bytes overwritten: decodes or fails, never panics.
    #[test]
    fn damaged_messages_never_panic(
        header in crate::strategies::header(),
        body in body(),
        damage in vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let mut bytes = encode_any(&Envelope::new(header, body)).unwrap();
        for (at, byte) in damage {
            let at = at.index(bytes.len());
            bytes[at] = byte;
        }
        decode_everything(&bytes, &mut DecodeStats::default());
    }

    #[test]
    fn every_truncation_is_truncated(header in crate::strategies::header(), body in body()) {
        let bytes = encode_any(&Envelope::new(header, body)).unwrap();
        for cut in 0..bytes.len() {
            prop_assert_eq!(decode_any(&bytes[..cut]), Err(DecodeError::Truncated), "cut at {}", cut);
        }
    }

    #[test]
    fn trailing_bytes_are_refused(
        header in crate::strategies::header(),
        body in body(),
        extra in vec(any::<u8>(), 1..16),
    ) {
        let mut bytes = encode_any(&Envelope::new(header, body)).unwrap();
        let used = bytes.len();
        bytes.extend(&extra);
        prop_assert_eq!(
            decode_any(&bytes),
            Err(DecodeError::TrailingBytes { used, extra: extra.len() })
        );
    }
}

/// Raw bincode of anything under the codec's configuration, to craft bad messages.
fn raw(value: impl Serialize) -> Vec<u8> {
    bincode::serde::encode_to_vec(value, WIRE).unwrap()
}

#[test]
fn wrong_version_is_named() {
    let body = Ping {
        source: Position {
            x_m: 7000.0,
            y_m: 6000.0,
        },
    };
    for found in [0u16, 1, 2, 250, 251, 300, u16::MAX] {
        let bytes = raw((found, MsgKind::Ping as u8, header(), body));
        let expected = DecodeError::WrongVersion {
            found,
            expected: SCHEMA_VERSION,
        };
        assert_eq!(decode::<Ping>(&bytes).unwrap_err(), expected);
        assert_eq!(decode_any(&bytes).unwrap_err(), expected);
        // Just the version is enough to know.
        assert_eq!(decode::<Nav>(&raw(found)).unwrap_err(), expected);
    }
}

#[test]
fn wrong_and_unknown_kinds() {
    let ping = encode(&Envelope::new(header(), Ping::default())).unwrap();
    assert_eq!(
        decode::<Nav>(&ping),
        Err(DecodeError::WrongKind {
            found: MsgKind::Ping as u8,
            expected: MsgKind::Nav
        })
    );
    for tag in [0u8, 17, 200, 255] {
        let bytes = raw((SCHEMA_VERSION, tag, header(), Ping::default()));
        assert_eq!(decode_any(&bytes), Err(DecodeError::UnknownKind(tag)));
        assert_eq!(
            decode::<Ping>(&bytes).unwrap_err().kind(),
            DecodeErrorKind::WrongKind
        );
    }
}

#[test]
fn names_are_validated_on_decode() {
    for (run, sender) in [
        ("a/b", "world"),
        ("run", "auv*"),
        ("", "world"),
        ("run", ""),
    ] {
        let bytes = raw((
            SCHEMA_VERSION,
            MsgKind::Ping as u8,
            (run, sender, 0u64, 0u64, 0f64),
            Ping::default(),
        ));
        assert!(
            matches!(decode::<Ping>(&bytes), Err(DecodeError::Malformed(_))),
            "{run:?} {sender:?}"
        );
    }
}

#[test]
fn oversized_input_is_refused_unread() {
    let bytes = vec![0u8; MAX_MESSAGE_BYTES + 1];
    let expected = DecodeError::TooLarge {
        len: MAX_MESSAGE_BYTES + 1,
        max: MAX_MESSAGE_BYTES,
    };
    assert_eq!(decode::<Ping>(&bytes).unwrap_err(), expected);
    // Any kind may be a replica, up to its own limit.
    let bytes = vec![0u8; MAX_REPLICA_BYTES + 1];
    let expected = DecodeError::TooLarge {
        len: MAX_REPLICA_BYTES + 1,
        max: MAX_REPLICA_BYTES,
    };
    assert_eq!(decode_any(&bytes).unwrap_err(), expected);
    assert_eq!(decode::<Replica>(&bytes).unwrap_err(), expected);
}

/// `prefix` (everything before a length-prefixed field), then a length prefix of `len`
/// and a few bytes of content.
fn with_length(prefix: impl Serialize, len: u64) -> Vec<u8> {
    let mut bytes = raw(prefix);
    bytes.extend(raw(len));
    bytes.extend([0u8; 32]);
    bytes
}

fn assert_length_limit<T: Message + std::fmt::Debug>(bytes: &[u8], what: &str) {
    let (outcome, allocated) = allocated_by(|| decode::<T>(bytes));
    match outcome {
        Err(DecodeError::LengthLimit(message)) => {
            assert!(message.contains(what), "{what}: {message}")
        }
        other => panic!("{what}: expected a length-limit error, got {other:?}"),
    }
    // The error's message is most of it; nothing near the claimed length.
    assert!(allocated < 4096, "{what}: {allocated} bytes allocated");
}

#[test]
fn a_huge_string_length_is_refused_without_allocating() {
    let version_kind = (SCHEMA_VERSION, MsgKind::Ping as u8);
    for len in [u64::MAX, 1 << 62, MAX_MESSAGE_BYTES as u64 + 1] {
        // The run id's length.
        assert_length_limit::<Ping>(&with_length(version_kind, len), "limit");
        // The sender's.
        assert_length_limit::<Ping>(&with_length((version_kind, "run"), len), "limit");
    }
}

#[test]
fn a_huge_sequence_length_is_refused_without_allocating() {
    let start = |kind: MsgKind| (SCHEMA_VERSION, kind as u8, header());
    for len in [u64::MAX, 1 << 40, MAX_LINKS as u64 + 1] {
        let pose = Pose::default();
        assert_length_limit::<Contacts>(
            &with_length((start(MsgKind::Contacts), 3u32), len),
            "contacts",
        );
        assert_length_limit::<ContactReport>(
            &with_length((start(MsgKind::ContactReport), 9u64, 3u32, pose), len),
            "contacts",
        );
        assert_length_limit::<Truth>(
            &with_length((start(MsgKind::Truth), None::<[f64; 4]>), len),
            "target_contacts",
        );
        assert_length_limit::<Plan>(
            &with_length((start(MsgKind::Plan), 3u32, 2.0f64, 0.1f64), len),
            "plan_poses",
        );
        assert_length_limit::<LinkStats>(&with_length(start(MsgKind::LinkStats), len), "links");
    }
    // One past each bound is refused too, not only absurd lengths.
    let one_over = |max: usize| max as u64 + 1;
    assert_length_limit::<Contacts>(
        &with_length((start(MsgKind::Contacts), 3u32), one_over(MAX_CONTACTS)),
        "contacts",
    );
    assert_length_limit::<Plan>(
        &with_length(
            (start(MsgKind::Plan), 3u32, 2.0f64, 0.1f64),
            one_over(MAX_PLAN_POSES),
        ),
        "plan_poses",
    );
    assert_length_limit::<Truth>(
        &with_length(
            (start(MsgKind::Truth), None::<[f64; 4]>),
            one_over(MAX_FLEET),
        ),
        "target_contacts",
    );
}

/// The largest legitimate message of each bounded type: longest names, every bound
/// reached, every integer at its widest varint.
fn worst_cases() -> Vec<Envelope<Body>> {
    let name = "n".repeat(MAX_NAME_LEN);
    let header = Header {
        run: RunId::new(name.as_str()).unwrap(),
        sender: NodeName::new(name.as_str()).unwrap(),
        seq: u64::MAX,
        scan: u64::MAX,
        sim_time_s: f64::MAX,
    };
    let contact = Contact {
        range_m: 1.0,
        bearing_rad: 1.0,
    };
    let counts = LinkCounts {
        from: u32::MAX,
        to: u32::MAX,
        sent: u64::MAX,
        delivered: u64::MAX,
        blocked: BlockCounts {
            too_far: u64::MAX,
            dropped: u64::MAX,
            too_long: u64::MAX,
            too_soon: u64::MAX,
            collided: u64::MAX,
            late: u64::MAX,
        },
        cut_contacts: u64::MAX,
    };
    let bodies: Vec<Body> = vec![
        Contacts {
            auv: u32::MAX,
            contacts: vec![contact; MAX_CONTACTS],
        }
        .into(),
        ContactReport {
            scan: u64::MAX,
            auv: u32::MAX,
            pose: Pose::default(),
            contacts: vec![contact; MAX_CONTACTS],
        }
        .into(),
        Truth {
            target: Some([1.0; 4]),
            target_contacts: vec![
                TargetContact {
                    auv: u32::MAX,
                    contact: u32::MAX
                };
                MAX_FLEET
            ],
        }
        .into(),
        Plan {
            auv: u32::MAX,
            poses: vec![Pose::default(); MAX_PLAN_POSES],
            ..Plan::default()
        }
        .into(),
        LinkStats {
            links: vec![counts; MAX_LINKS],
        }
        .into(),
        Particles {
            auv: u32::MAX,
            points: vec![
                WeightedPosition {
                    position: Position { x_m: 1.0, y_m: 1.0 },
                    weight: 1.0
                };
                MAX_CLOUD_POINTS
            ],
        }
        .into(),
        NodeLog {
            lines: vec![
                LogRecord {
                    scan: u64::MAX,
                    level: LogSeverity::Error,
                    message: "m".repeat(MAX_LOG_TEXT),
                    file: "f".repeat(MAX_LOG_TEXT),
                    line: u32::MAX,
                };
                MAX_LOG_LINES
            ],
            dropped: u64::MAX,
        }
        .into(),
        FilterSummary::default().into(),
    ];
    bodies
        .into_iter()
        .map(|body| Envelope::new(header.clone(), body))
        .collect()
}

#[test]
fn the_largest_messages_fit_the_limit() {
    for envelope in worst_cases() {
        let bytes = encode_any(&envelope).unwrap();
        eprintln!("largest {:?}: {} bytes", envelope.body.kind(), bytes.len());
        assert!(bytes.len() <= MAX_MESSAGE_BYTES);
        assert_eq!(decode_any(&bytes), Ok(envelope));
    }
}

#[test]
fn encode_refuses_what_decode_would() {
    let too_many = |body: Body| {
        let outcome = encode_any(&Envelope::new(header(), body));
        assert!(
            matches!(outcome, Err(EncodeError::TooManyElements(_))),
            "{outcome:?}"
        );
    };
    too_many(
        Contacts {
            auv: 0,
            contacts: vec![Contact::default(); MAX_CONTACTS + 1],
        }
        .into(),
    );
    too_many(
        ContactReport {
            contacts: vec![Contact::default(); MAX_CONTACTS + 1],
            ..ContactReport::default()
        }
        .into(),
    );
    too_many(
        Truth {
            target: None,
            target_contacts: vec![TargetContact::default(); MAX_FLEET + 1],
        }
        .into(),
    );
    too_many(
        Plan {
            poses: vec![Pose::default(); MAX_PLAN_POSES + 1],
            ..Plan::default()
        }
        .into(),
    );
    too_many(
        LinkStats {
            links: vec![LinkCounts::default(); MAX_LINKS + 1],
        }
        .into(),
    );
    too_many(
        NodeLog {
            lines: vec![LogRecord::default(); MAX_LOG_LINES + 1],
            dropped: 0,
        }
        .into(),
    );
    // A log line's text beyond its bound is refused both ways too.
    let long = LogRecord {
        message: "x".repeat(MAX_LOG_TEXT + 1),
        ..LogRecord::default()
    };
    too_many(
        NodeLog {
            lines: vec![long.clone()],
            dropped: 0,
        }
        .into(),
    );
    let mut forged = encode(&Envelope::new(
        header(),
        NodeLog {
            lines: vec![LogRecord {
                message: "x".repeat(MAX_LOG_TEXT),
                ..LogRecord::default()
            }],
            dropped: 0,
        },
    ))
    .unwrap();
    // The message's varint length (1024: two bytes, 0xfb then u16) patched to 1025, and
    // one more byte of text: a well-formed message whose line is one byte too long.
    let at = forged
        .windows(3)
        .position(|w| w == [0xfb, 0x00, 0x04])
        .expect("the message's length prefix");
    forged[at + 1] = 0x01;
    forged.insert(at + 3, b'x');
    assert!(matches!(
        decode::<NodeLog>(&forged),
        Err(DecodeError::LengthLimit(_))
    ));
}

#[test]
fn stats_count_by_kind() {
    let good = encode(&Envelope::new(header(), Ping::default())).unwrap();
    let mut trailing = good.clone();
    trailing.push(0);
    let mut stats = DecodeStats::default();
    for bytes in [
        &good[..],
        &good[..],
        &good[..3],
        &trailing[..],
        &raw(9u16)[..],
        &[SCHEMA_VERSION as u8, 99][..],
        &vec![0; MAX_MESSAGE_BYTES + 1][..],
        &[SCHEMA_VERSION as u8, MsgKind::Ping as u8, 0][..],
    ] {
        stats.record(&decode::<Ping>(bytes));
    }
    // The run id of length 0 is a bad name.
    assert_eq!(
        stats,
        DecodeStats {
            decoded: 2,
            oversized: 1,
            truncated: 1,
            trailing_bytes: 1,
            wrong_version: 1,
            wrong_kind: 1,
            malformed: 1,
        }
    );
    assert_eq!(stats.failures(), 6);
    assert_eq!(
        stats.to_string(),
        "decoded 2, failed 6 (oversized 1, truncated 1, trailing_bytes 1, wrong_version 1, \
         wrong_kind 1, malformed 1)"
    );
    let mut total = DecodeStats::default();
    assert_eq!(total.to_string(), "decoded 0, failed 0");
    total.merge(&stats);
    total.merge(&stats);
    assert_eq!(total.decoded, 4);
    assert_eq!(total.failures_of(DecodeErrorKind::Malformed), 2);
}

/// A replica of the default scenario (10,000 particles and 1,000 births, 3 stored scans)
/// goes through the codec, above the ordinary message limit and within its own.
#[test]
fn a_default_scenarios_replica_fits_its_limit() {
    let filter = FilterState {
        presence: 0.5,
        resampled: true,
        particles: vec![[1.0e5, -3.2, 2.0e4, 1.1]; 11_000],
        weights: vec![1.0 / 11_000.0; 11_000],
        previous: Vec::new(),
    };
    let replica = Replica {
        auv: 3,
        seed: 1,
        busy: false,
        filter: filter.clone(),
        history: (0..3)
            .map(|scan| FusedScan {
                scan,
                before: filter.clone(),
                reports: Vec::new(),
            })
            .collect(),
        nav: None,
    };
    let envelope = Envelope::new(header(), replica);
    let bytes = encode(&envelope).unwrap();
    assert!(bytes.len() > MAX_MESSAGE_BYTES && bytes.len() < MAX_REPLICA_BYTES);
    assert_eq!(decode::<Replica>(&bytes).unwrap(), envelope);
}

/// A few bytes claiming the most particles there may be allocate for what is there, not
/// for the claim.
#[test]
fn a_replica_claiming_many_particles_allocates_little() {
    let mut bytes = encode(&Envelope::new(header(), Replica::default())).unwrap();
    // The body ends with the particles', weights', previous data's and history's length
    // prefixes (0 each) and the absent navigation: the particles' is 5 bytes from the end.
    let at = bytes.len() - 5;
    assert_eq!(bytes[at], 0);
    bytes.splice(at..=at, [0xFC, 0x00, 0x00, 0x04, 0x00]); // varint u32 2^18
    let (result, allocated) = allocated_by(|| decode::<Replica>(&bytes));
    assert!(result.is_err());
    assert!(allocated < 256 * 1024, "{allocated} bytes");
}
