use std::f64::consts::{PI, TAU};

use bitstream_io::{BigEndian, BitWrite, BitWriter};
use proptest::collection::vec;
use proptest::prelude::*;

use super::*;

/// The paper's 10 km square with a 2 km margin around it for the AUVs.
fn region() -> Region {
    Region {
        x_min_m: -2000.0,
        x_max_m: 12_000.0,
        y_min_m: -2000.0,
        y_max_m: 12_000.0,
    }
}

fn layout() -> Layout {
    Layout::towed_array(region()).unwrap()
}

fn square(side_m: f64) -> Layout {
    Layout::towed_array(Region {
        x_min_m: 0.0,
        x_max_m: side_m,
        y_min_m: 0.0,
        y_max_m: side_m,
    })
    .unwrap()
}

fn report(contacts: usize) -> ContactReport {
    ContactReport {
        scan: 300,
        auv: 5,
        pose: Pose {
            position: Position {
                x_m: 7012.4,
                y_m: 5990.6,
            },
            heading_rad: 1.0,
        },
        contacts: (0..contacts)
            .map(|i| Contact {
                range_m: 1000.0 + 100.0 * i as f64,
                bearing_rad: 0.02 * i as f64,
            })
            .collect(),
    }
}

#[test]
fn how_many_contacts_fit() {
    for (layout, header) in [
        (square(10_000.0), 62),
        (layout(), 62),
        (square(20_000.0), 64),
        (square(65_535.0), 66),
    ] {
        assert_eq!(layout.header_bits(), header);
        assert_eq!(layout.contact_bits(), 15 + 11);
        assert_eq!(layout.max_contacts(EVOLOGICS_SENDIM_BYTES), 17);
        assert_eq!(layout.max_contacts(WHOI_FRAME_BYTES), 76);
        assert!(layout.frame_bytes(17) <= EVOLOGICS_SENDIM_BYTES);
        assert!(layout.frame_bytes(76) <= WHOI_FRAME_BYTES);
        assert!(layout.frame_bytes(18) > EVOLOGICS_SENDIM_BYTES);
        assert!(layout.frame_bytes(77) > WHOI_FRAME_BYTES);
    }
    let layout = layout();
    assert_eq!(layout.max_contacts(7), 0);
    assert_eq!(layout.max_contacts(8), 0);
    assert_eq!(layout.max_contacts(100_000), MAX_COMPACT_CONTACTS);
    assert_eq!(layout.x.bits(), 14);
    assert_eq!(layout.heading.bits(), 9);
}

fn circular_distance(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d)
}

/// Half a resolution, and a hair for the float arithmetic of quantising.
fn within(a: f64, b: f64, resolution: f64) -> bool {
    (a - b).abs() <= resolution / 2.0 * (1.0 + 1e-9) + 1e-9
}

fn in_range_report(max_contacts: usize) -> impl Strategy<Value = ContactReport> {
    let contact = (0.0..=32_000.0f64, 0.0..=PI).prop_map(|(range_m, bearing_rad)| Contact {
        range_m,
        bearing_rad,
    });
    (
        any::<u64>(),
        0u32..64,
        (
            -2000.0..=12_000.0f64,
            -2000.0..=12_000.0f64,
            -100.0..100.0f64,
        ),
        vec(contact, 0..=max_contacts),
    )
        .prop_map(
            |(scan, auv, (x_m, y_m, heading_rad), contacts)| ContactReport {
                scan,
                auv,
                pose: Pose {
                    position: Position { x_m, y_m },
                    heading_rad,
                },
                contacts,
            },
        )
}

fn check_round_trip(
    report: &ContactReport,
    frame_bytes: usize,
    delta: i64,
) -> Result<(), TestCaseError> {
    let layout = layout();
    let frame = layout.encode(report, frame_bytes).unwrap();
    prop_assert!(frame.len() <= frame_bytes);
    prop_assert_eq!(frame.len(), layout.frame_bytes(report.contacts.len()));
    // The receiver's scan, anywhere that leaves the report within its window.
    let reference = (i128::from(report.scan) + i128::from(delta)).clamp(0, u64::MAX.into()) as u64;
    let decoded = layout.decode(&frame, reference).unwrap();
    prop_assert_eq!(decoded.scan, report.scan);
    prop_assert_eq!(decoded.auv, report.auv);
    let (p, q) = (report.pose.position, decoded.pose.position);
    prop_assert!(within(p.x_m, q.x_m, 1.0), "{} {}", p.x_m, q.x_m);
    prop_assert!(within(p.y_m, q.y_m, 1.0), "{} {}", p.y_m, q.y_m);
    prop_assert!(
        circular_distance(report.pose.heading_rad, decoded.pose.heading_rad)
            <= 0.5f64.to_radians() * (1.0 + 1e-9) + 1e-9
    );
    prop_assert!((0.0..TAU).contains(&decoded.pose.heading_rad));
    prop_assert_eq!(decoded.contacts.len(), report.contacts.len());
    for (c, d) in report.contacts.iter().zip(&decoded.contacts) {
        prop_assert!(
            within(c.range_m, d.range_m, 1.0),
            "{} {}",
            c.range_m,
            d.range_m
        );
        prop_assert!(
            within(c.bearing_rad, d.bearing_rad, 0.1f64.to_radians()),
            "{} {}",
            c.bearing_rad,
            d.bearing_rad
        );
    }
    // A decoded report is on the grid: it re-encodes to the same frame.
    prop_assert_eq!(layout.encode(&decoded, frame_bytes).unwrap(), frame);
    Ok(())
}

proptest! {
    #[test]
    fn sendim_round_trips_within_resolution(report in in_range_report(17), delta in -127i64..=128) {
        check_round_trip(&report, EVOLOGICS_SENDIM_BYTES, delta)?;
    }

    #[test]
    fn whoi_round_trips_within_resolution(report in in_range_report(76), delta in -127i64..=128) {
        check_round_trip(&report, WHOI_FRAME_BYTES, delta)?;
    }

    #[test]
    fn random_frames_never_panic(frame in vec(any::<u8>(), 0..300), reference in any::<u64>()) {
        let _ = layout().decode(&frame, reference);
    }

    #[test]
    fn truncated_and_extended_frames_are_refused(report in in_range_report(76), extra in 1usize..4) {
        let layout = layout();
        let frame = layout.encode(&report, WHOI_FRAME_BYTES).unwrap();
        for cut in 0..frame.len() {
            let outcome = layout.decode(&frame[..cut], report.scan);
            prop_assert!(
                matches!(
                    outcome,
                    Err(CompactDecodeError::Truncated { .. } | CompactDecodeError::WrongLength { .. })
                ),
                "cut at {}: {:?}", cut, outcome
            );
        }
        let mut longer = frame.clone();
        longer.extend(vec![0; extra]);
        let outcome = layout.decode(&longer, report.scan);
        prop_assert!(
            matches!(outcome, Err(CompactDecodeError::WrongLength { .. })),
            "{:?}",
            outcome
        );
    }
}

#[test]
fn out_of_range_values_are_refused() {
    let layout = layout();
    let refused = |change: &dyn Fn(&mut ContactReport)| {
        let mut report = report(3);
        change(&mut report);
        layout.encode(&report, EVOLOGICS_SENDIM_BYTES).unwrap_err()
    };
    assert_eq!(
        refused(&|r| r.pose.position.x_m = -2000.5),
        CompactEncodeError::OutOfRange {
            field: Field::X,
            value: -2000.5,
            min: -2000.0,
            max: 12_000.0
        }
    );
    assert!(matches!(
        refused(&|r| r.pose.position.y_m = 12_000.5),
        CompactEncodeError::OutOfRange {
            field: Field::Y,
            ..
        }
    ));
    assert_eq!(
        refused(&|r| r.pose.heading_rad = f64::NAN),
        CompactEncodeError::NotFinite {
            field: Field::Heading
        }
    );
    assert!(matches!(
        refused(&|r| r.contacts[1].range_m = 32_001.0),
        CompactEncodeError::OutOfRange {
            field: Field::Range,
            ..
        }
    ));
    assert!(matches!(
        refused(&|r| r.contacts[2].range_m = f64::INFINITY),
        CompactEncodeError::NotFinite {
            field: Field::Range
        }
    ));
    for bearing in [-0.001, PI + 1e-9] {
        assert!(matches!(
            refused(&|r| r.contacts[0].bearing_rad = bearing),
            CompactEncodeError::OutOfRange {
                field: Field::Bearing,
                ..
            }
        ));
    }
    assert_eq!(
        refused(&|r| r.auv = 64),
        CompactEncodeError::AuvId { auv: 64, max: 63 }
    );
    assert_eq!(
        layout.encode(&report(18), EVOLOGICS_SENDIM_BYTES),
        Err(CompactEncodeError::FrameTooSmall {
            contacts: 18,
            fit: 17,
            frame_bytes: 64
        })
    );
    assert!(matches!(
        layout.encode(&report(0), 7),
        Err(CompactEncodeError::FrameTooSmall { fit: 0, .. })
    ));
    // The bounds themselves are in range.
    let mut edge = report(2);
    edge.pose.position = Position {
        x_m: -2000.0,
        y_m: 12_000.0,
    };
    edge.contacts[0] = Contact {
        range_m: 0.0,
        bearing_rad: 0.0,
    };
    edge.contacts[1] = Contact {
        range_m: 32_000.0,
        bearing_rad: PI,
    };
    let frame = layout.encode(&edge, EVOLOGICS_SENDIM_BYTES).unwrap();
    let back = layout.decode(&frame, edge.scan).unwrap();
    assert_eq!(back.pose.position, edge.pose.position);
    assert_eq!(back.contacts[1].range_m, 32_000.0);
    assert!((back.contacts[1].bearing_rad - PI).abs() < 1e-12);
}

/// A frame written field by field, bypassing the encoder's checks.
fn raw_frame(fields: &[(u32, u32)]) -> Vec<u8> {
    let mut writer = BitWriter::endian(Vec::new(), BigEndian);
    for &(bits, value) in fields {
        writer.write_unsigned_var(bits, value).unwrap();
    }
    writer.byte_align().unwrap();
    writer.into_writer()
}

/// The fields of a valid two-contact frame in `layout()`, to corrupt one at a time: 114
/// bits, so 6 bits of padding in 15 bytes.
fn valid_fields() -> Vec<(u32, u32)> {
    vec![
        (4, u32::from(COMPACT_FORMAT)),
        (8, 44),
        (6, 5),
        (14, 9012),
        (14, 7990),
        (9, 57),
        (7, 2),
        (15, 1000),
        (11, 900),
        (15, 2000),
        (11, 0),
    ]
}

#[test]
fn invalid_frames_are_named() {
    let layout = layout();
    let decode = |fields: &[(u32, u32)]| layout.decode(&raw_frame(fields), 300);
    let back = decode(&valid_fields()).unwrap();
    assert_eq!(back.scan, 300);
    assert_eq!(back.pose.position.x_m, 7012.0);
    assert_eq!(back.contacts[0].range_m, 1000.0);

    let with = |index: usize, value: u32| {
        let mut fields = valid_fields();
        fields[index].1 = value;
        decode(&fields)
    };
    assert_eq!(
        with(0, 2),
        Err(CompactDecodeError::UnknownFormat { found: 2 })
    );
    assert_eq!(
        with(3, 14_001),
        Err(CompactDecodeError::InvalidCode {
            field: Field::X,
            code: 14_001,
            max: 14_000
        })
    );
    assert_eq!(
        with(5, 360),
        Err(CompactDecodeError::InvalidCode {
            field: Field::Heading,
            code: 360,
            max: 359
        })
    );
    assert_eq!(
        with(7, 32_767),
        Err(CompactDecodeError::InvalidCode {
            field: Field::Range,
            code: 32_767,
            max: 32_000
        })
    );
    assert_eq!(
        with(8, 1801),
        Err(CompactDecodeError::InvalidCode {
            field: Field::Bearing,
            code: 1801,
            max: 1800
        })
    );
    assert_eq!(
        with(6, 3),
        Err(CompactDecodeError::WrongLength {
            len: 15,
            contacts: 3,
            expected: 18
        })
    );
    // The 6 bits of padding must be zero.
    let mut padded = valid_fields();
    padded.push((6, 0b10_0000));
    assert_eq!(
        layout.decode(&raw_frame(&padded), 300),
        Err(CompactDecodeError::NonZeroPadding)
    );
    assert_eq!(
        layout.decode(&[0x10; 7], 0),
        Err(CompactDecodeError::Truncated { len: 7, needed: 8 })
    );
}

#[test]
fn the_scan_counter_unwraps_around_the_reference() {
    assert_eq!(unwrap_scan(44, 300), 300);
    assert_eq!(unwrap_scan(300 - 128, 300), 172);
    assert_eq!(unwrap_scan((300 + 127) % 256, 300), 427);
    assert_eq!(unwrap_scan((300 + 128) % 256, 300), 172);
    // Near zero, the window shifts up rather than going negative.
    assert_eq!(unwrap_scan(250, 0), 250);
    assert_eq!(unwrap_scan(3, 0), 3);
    // Near u64::MAX, it shifts down.
    assert_eq!(unwrap_scan(0, u64::MAX), u64::MAX - 255);
    assert_eq!(unwrap_scan(255, u64::MAX), u64::MAX);
}

#[test]
fn layouts_refuse_bad_fields() {
    assert!(Quantity::new(1.0, 1.0, 0.1).is_err());
    assert!(Quantity::new(0.0, f64::INFINITY, 1.0).is_err());
    assert!(Quantity::new(0.0, 1.0, 0.0).is_err());
    assert!(Quantity::new(0.0, 1.0, f64::NAN).is_err());
    assert!(matches!(
        Quantity::new(0.0, 1e12, 1e-3),
        Err(LayoutError::TooManyBits { .. })
    ));
    assert!(Circle::new(0.0).is_err());
    assert!(Circle::new(7.0).is_err());
    // A span that is not a whole number of resolutions still holds within half of one.
    let odd = Quantity::new(0.0, 10.5, 1.0).unwrap();
    assert_eq!(odd.bits(), 4);
    assert_eq!(odd.code(Field::X, 10.5).unwrap(), 11);
    assert_eq!(odd.value(11), 11.0);
}
