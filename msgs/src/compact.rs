//! The bit-packed contact report for acoustic modems, DCCL-style: every field has a
//! minimum, a maximum and a resolution, and takes the fewest bits that hold its range.
//!
//! Acoustic modems carry frames of 32-256 bytes (SPEC section 7), where the bincode
//! report of [`crate::codec`] (8 bytes a float) would not fit a handful of contacts. Frame
//! layout, most significant bit first, zero-padded to a whole byte:
//!
//! ```text
//! format      4 bits   COMPACT_FORMAT
//! scan        8 bits   scan mod 256, unwrapped by the receiver against its own scan
//! auv         6 bits   0..=63, the sender (MAX_FLEET)
//! x, y        region at 1 m: 14 bits each for a 10 km square, 16 for 65 km
//! heading     9 bits   1 degree, [0, 360)
//! count       7 bits   contacts that follow, at most MAX_COMPACT_CONTACTS
//! contacts    count x (range 15 bits: 1 m up to 32 km; bearing 11 bits: 0.1 degree on [0, 180])
//! ```
//!
//! With [`Layout::towed_array`] on any region up to 65 km square, a header takes at most 66
//! bits and a contact 26, so an EvoLogics `AT*SENDIM` frame of 64 bytes holds 17 contacts
//! and a WHOI Micro-Modem frame of 256 bytes 76. The encoder refuses a report that does
//! not fit the frame or has a value outside its field rather than clipping it silently;
//! [`Layout::max_contacts`] tells the sender how many to keep. The decoder checks the
//! format, the exact length, every code against its field's range and the padding, so
//! that a frame damaged in a way the modem's CRC missed is refused rather than misread.
//!
//! There is no run id, sequence number or time: the modem link is point to point within
//! one run, and the scan is the report's time.

#[cfg(test)]
mod tests;

use std::f64::consts::TAU;
use std::fmt;

use bitstream_io::{BigEndian, BitRead, BitReader, BitWrite, BitWriter};
use thiserror::Error;

use crate::codec::MAX_FLEET;
use crate::types::{Contact, ContactReport, Pose, Position};

/// Payload of one EvoLogics S2C `AT*SENDIM` instant message.
pub const EVOLOGICS_SENDIM_BYTES: usize = 64;
/// One WHOI Micro-Modem PSK data frame (rates 2 to 5).
pub const WHOI_FRAME_BYTES: usize = 256;

/// The value of the 4-bit format field; bump it on any change of the layout.
pub const COMPACT_FORMAT: u8 = 1;
const FORMAT_BITS: u32 = 4;
/// Bits of the wrapping scan counter: a receiver unwraps it correctly for reports from
/// 128 scans before its own scan to 127 after.
pub const SCAN_BITS: u32 = 8;
const AUV_BITS: u32 = MAX_FLEET.trailing_zeros();
const COUNT_BITS: u32 = 7;
/// The most contacts the count field can say.
pub const MAX_COMPACT_CONTACTS: usize = (1 << COUNT_BITS) - 1;

/// A field of the frame, for errors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    X,
    Y,
    Heading,
    Range,
    Bearing,
}

impl fmt::Display for Field {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Field::X => "x",
            Field::Y => "y",
            Field::Heading => "heading",
            Field::Range => "range",
            Field::Bearing => "bearing",
        })
    }
}

/// Why a layout cannot be made.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LayoutError {
    #[error("a field needs finite min < max and a positive resolution, not [{min}, {max}] by {resolution}")]
    Bounds { min: f64, max: f64, resolution: f64 },
    #[error("[{min}, {max}] by {resolution} needs more than 32 bits")]
    TooManyBits { min: f64, max: f64, resolution: f64 },
}

/// Why a report cannot be encoded.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CompactEncodeError {
    #[error("{field} {value} is outside [{min}, {max}]")]
    OutOfRange {
        field: Field,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("{field} is not finite")]
    NotFinite { field: Field },
    #[error("AUV id {auv} is above the frame's maximum {max}")]
    AuvId { auv: u32, max: u32 },
    #[error("{contacts} contacts do not fit a {frame_bytes}-byte frame, which holds {fit}")]
    FrameTooSmall {
        contacts: usize,
        fit: usize,
        frame_bytes: usize,
    },
}

/// Why a frame is not a report.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CompactDecodeError {
    #[error("frame of {len} bytes is shorter than the {needed}-byte header")]
    Truncated { len: usize, needed: usize },
    #[error("frame format {found}, expected {COMPACT_FORMAT}")]
    UnknownFormat { found: u8 },
    #[error("frame of {len} bytes, but a report of {contacts} contacts takes {expected}")]
    WrongLength {
        len: usize,
        contacts: usize,
        expected: usize,
    },
    #[error("{field} code {code} is above its maximum {max}")]
    InvalidCode { field: Field, code: u32, max: u32 },
    #[error("the padding bits are not zero")]
    NonZeroPadding,
}

/// Bits that hold the codes `0..=max_code`.
fn bits_for(max_code: u64) -> u32 {
    u64::BITS - max_code.leading_zeros()
}

/// A bounded field: `min + code * resolution` for `code` in `0..=max_code`.
///
/// `max_code` is the least that covers `max`, so a span that is not a whole number of
/// resolutions still quantises every value of `[min, max]` to within half a resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quantity {
    min: f64,
    max: f64,
    resolution: f64,
    max_code: u32,
}

impl Quantity {
    pub fn new(min: f64, max: f64, resolution: f64) -> Result<Self, LayoutError> {
        let bounds = LayoutError::Bounds {
            min,
            max,
            resolution,
        };
        let valid = min.is_finite()
            && max.is_finite()
            && min < max
            && resolution.is_finite()
            && resolution > 0.0;
        if !valid {
            return Err(bounds);
        }
        // The tolerance keeps a span that is a whole number of resolutions up to rounding
        // (180 degrees by 0.1 degree in radians is 1800.0000000000002) from a spare code.
        let max_code = ((max - min) / resolution - 1e-9).ceil().max(1.0);
        if max_code > f64::from(u32::MAX) {
            return Err(LayoutError::TooManyBits {
                min,
                max,
                resolution,
            });
        }
        Ok(Self {
            min,
            max,
            resolution,
            max_code: max_code as u32,
        })
    }

    pub fn min(&self) -> f64 {
        self.min
    }

    pub fn max(&self) -> f64 {
        self.max
    }

    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    pub fn bits(&self) -> u32 {
        bits_for(self.max_code.into())
    }

    fn code(&self, field: Field, value: f64) -> Result<u32, CompactEncodeError> {
        if !value.is_finite() {
            return Err(CompactEncodeError::NotFinite { field });
        }
        if value < self.min || value > self.max {
            return Err(CompactEncodeError::OutOfRange {
                field,
                value,
                min: self.min,
                max: self.max,
            });
        }
        // In range, so the rounded quotient is within 0..=max_code; min() guards rounding.
        Ok((((value - self.min) / self.resolution).round() as u32).min(self.max_code))
    }

    fn check(&self, field: Field, code: u32) -> Result<u32, CompactDecodeError> {
        if code > self.max_code {
            return Err(CompactDecodeError::InvalidCode {
                field,
                code,
                max: self.max_code,
            });
        }
        Ok(code)
    }

    fn value(&self, code: u32) -> f64 {
        self.min + f64::from(code) * self.resolution
    }
}

/// An angle field that wraps: codes `0..codes` for `[0, 2 pi)`; every finite angle fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    resolution: f64,
    codes: u32,
}

impl Circle {
    /// `resolution_rad` should divide the circle (1 degree does); otherwise the last code
    /// covers a shorter arc, still within half a resolution.
    pub fn new(resolution_rad: f64) -> Result<Self, LayoutError> {
        let bounds = LayoutError::Bounds {
            min: 0.0,
            max: TAU,
            resolution: resolution_rad,
        };
        if !(resolution_rad.is_finite() && resolution_rad > 0.0 && resolution_rad <= TAU) {
            return Err(bounds);
        }
        let codes = (TAU / resolution_rad - 1e-9).ceil().max(1.0);
        if codes > f64::from(u32::MAX) {
            return Err(LayoutError::TooManyBits {
                min: 0.0,
                max: TAU,
                resolution: resolution_rad,
            });
        }
        Ok(Self {
            resolution: resolution_rad,
            codes: codes as u32,
        })
    }

    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    pub fn bits(&self) -> u32 {
        bits_for(u64::from(self.codes) - 1)
    }

    fn code(&self, field: Field, angle: f64) -> Result<u32, CompactEncodeError> {
        if !angle.is_finite() {
            return Err(CompactEncodeError::NotFinite { field });
        }
        let turns = angle.rem_euclid(TAU) / self.resolution;
        // A value just below 2 pi rounds to `codes`, which is the code of 0.
        Ok((turns.round() as u64 % u64::from(self.codes)) as u32)
    }

    fn check(&self, field: Field, code: u32) -> Result<u32, CompactDecodeError> {
        if code >= self.codes {
            return Err(CompactDecodeError::InvalidCode {
                field,
                code,
                max: self.codes - 1,
            });
        }
        Ok(code)
    }

    fn value(&self, code: u32) -> f64 {
        f64::from(code) * self.resolution
    }
}

/// Where AUVs can be, for the position fields: the scenario area and whatever margin the
/// AUVs may leave it by.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
}

/// The fields of a frame. Sender and receiver must build the same layout (both from the
/// scenario), as with any DCCL message definition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    pub x: Quantity,
    pub y: Quantity,
    pub heading: Circle,
    pub range: Quantity,
    pub bearing: Quantity,
}

impl Layout {
    /// SPEC section 7's resolutions for a towed line array: position to 1 m within
    /// `region`, heading to 1 degree, range to 1 m up to 32 km, bearing to 0.1 degree on
    /// [0, 180] degrees.
    pub fn towed_array(region: Region) -> Result<Self, LayoutError> {
        Ok(Self {
            x: Quantity::new(region.x_min_m, region.x_max_m, 1.0)?,
            y: Quantity::new(region.y_min_m, region.y_max_m, 1.0)?,
            heading: Circle::new(1f64.to_radians())?,
            range: Quantity::new(0.0, 32_000.0, 1.0)?,
            bearing: Quantity::new(0.0, std::f64::consts::PI, 0.1f64.to_radians())?,
        })
    }

    pub fn header_bits(&self) -> u32 {
        FORMAT_BITS
            + SCAN_BITS
            + AUV_BITS
            + self.x.bits()
            + self.y.bits()
            + self.heading.bits()
            + COUNT_BITS
    }

    pub fn contact_bits(&self) -> u32 {
        self.range.bits() + self.bearing.bits()
    }

    /// The length of the frame of a report with `contacts` contacts.
    pub fn frame_bytes(&self, contacts: usize) -> usize {
        let bits = self.header_bits() as usize + contacts * self.contact_bits() as usize;
        bits.div_ceil(8)
    }

    /// How many contacts a frame of `frame_bytes` holds (0 if not even the header fits).
    pub fn max_contacts(&self, frame_bytes: usize) -> usize {
        match (frame_bytes * 8).checked_sub(self.header_bits() as usize) {
            Some(room) => (room / self.contact_bits() as usize).min(MAX_COMPACT_CONTACTS),
            None => 0,
        }
    }

    /// Packs `report` into a frame of at most `frame_bytes` bytes (exactly
    /// [`Layout::frame_bytes`] of its contacts).
    pub fn encode(
        &self,
        report: &ContactReport,
        frame_bytes: usize,
    ) -> Result<Vec<u8>, CompactEncodeError> {
        let fit = self.max_contacts(frame_bytes);
        if report.contacts.len() > fit || frame_bytes * 8 < self.header_bits() as usize {
            return Err(CompactEncodeError::FrameTooSmall {
                contacts: report.contacts.len(),
                fit,
                frame_bytes,
            });
        }
        let max_auv = (1u32 << AUV_BITS) - 1;
        if report.auv > max_auv {
            return Err(CompactEncodeError::AuvId {
                auv: report.auv,
                max: max_auv,
            });
        }
        // Every code is checked before a bit is written, so a refused report costs nothing.
        let position = report.pose.position;
        let x = self.x.code(Field::X, position.x_m)?;
        let y = self.y.code(Field::Y, position.y_m)?;
        let heading = self.heading.code(Field::Heading, report.pose.heading_rad)?;
        let contacts = report
            .contacts
            .iter()
            .map(|c| {
                Ok((
                    self.range.code(Field::Range, c.range_m)?,
                    self.bearing.code(Field::Bearing, c.bearing_rad)?,
                ))
            })
            .collect::<Result<Vec<_>, CompactEncodeError>>()?;

        let mut fields = vec![
            (FORMAT_BITS, u32::from(COMPACT_FORMAT)),
            (SCAN_BITS, (report.scan % (1 << SCAN_BITS)) as u32),
            (AUV_BITS, report.auv),
            (self.x.bits(), x),
            (self.y.bits(), y),
            (self.heading.bits(), heading),
            (COUNT_BITS, contacts.len() as u32),
        ];
        for (range, bearing) in contacts {
            fields.push((self.range.bits(), range));
            fields.push((self.bearing.bits(), bearing));
        }
        let mut writer = BitWriter::endian(
            Vec::with_capacity(self.frame_bytes(report.contacts.len())),
            BigEndian,
        );
        // A field of one code (a circle at a resolution of 2 pi) takes no bits.
        for (bits, code) in fields.into_iter().filter(|(bits, _)| *bits > 0) {
            // Each code is below 2^bits by construction and a Vec grows without failing,
            // so the writer has nothing to refuse.
            writer
                .write_unsigned_var(bits, code)
                .expect("a checked code always fits its field");
        }
        writer
            .byte_align()
            .expect("padding a Vec-backed writer cannot fail");
        Ok(writer.into_writer())
    }

    /// Unpacks and validates a frame. The scan is the one congruent to the frame's counter
    /// nearest `reference_scan` (the receiver's current scan), from 128 before it to 127
    /// after.
    pub fn decode(
        &self,
        frame: &[u8],
        reference_scan: u64,
    ) -> Result<ContactReport, CompactDecodeError> {
        let truncated = CompactDecodeError::Truncated {
            len: frame.len(),
            needed: self.frame_bytes(0),
        };
        if frame.len() * 8 < self.header_bits() as usize {
            return Err(truncated);
        }
        let mut reader = BitReader::endian(frame, BigEndian);
        // The length was checked against what is read, so a read cannot run out; should it,
        // the frame is short.
        let mut read = |bits: u32| -> Result<u32, CompactDecodeError> {
            if bits == 0 {
                return Ok(0);
            }
            reader
                .read_unsigned_var::<u32>(bits)
                .map_err(|_| truncated.clone())
        };
        let format = read(FORMAT_BITS)? as u8;
        if format != COMPACT_FORMAT {
            return Err(CompactDecodeError::UnknownFormat { found: format });
        }
        let scan = unwrap_scan(read(SCAN_BITS)?, reference_scan);
        let auv = read(AUV_BITS)?;
        let x = self.x.check(Field::X, read(self.x.bits())?)?;
        let y = self.y.check(Field::Y, read(self.y.bits())?)?;
        let heading = self
            .heading
            .check(Field::Heading, read(self.heading.bits())?)?;
        let count = read(COUNT_BITS)? as usize;
        let expected = self.frame_bytes(count);
        if frame.len() != expected {
            return Err(CompactDecodeError::WrongLength {
                len: frame.len(),
                contacts: count,
                expected,
            });
        }
        let mut contacts = Vec::with_capacity(count);
        for _ in 0..count {
            let range = self.range.check(Field::Range, read(self.range.bits())?)?;
            let bearing = self
                .bearing
                .check(Field::Bearing, read(self.bearing.bits())?)?;
            contacts.push(Contact {
                range_m: self.range.value(range),
                bearing_rad: self.bearing.value(bearing),
            });
        }
        let used = self.header_bits() as usize + count * self.contact_bits() as usize;
        let padding = (expected * 8 - used) as u32;
        if read(padding)? != 0 {
            return Err(CompactDecodeError::NonZeroPadding);
        }
        Ok(ContactReport {
            scan,
            auv,
            pose: Pose {
                position: Position {
                    x_m: self.x.value(x),
                    y_m: self.y.value(y),
                },
                heading_rad: self.heading.value(heading),
            },
            contacts,
        })
    }
}

/// The scan congruent to `counter` modulo 2^SCAN_BITS nearest `reference`, within
/// [reference - 128, reference + 127], shifted by a period where that leaves the u64 range.
fn unwrap_scan(counter: u32, reference: u64) -> u64 {
    let period = 1i128 << SCAN_BITS;
    let half = period / 2;
    let offset = (i128::from(counter) - i128::from(reference)).rem_euclid(period);
    let offset = if offset >= half {
        offset - period
    } else {
        offset
    };
    let scan = i128::from(reference) + offset;
    let scan = if scan < 0 {
        scan + period
    } else if scan > i128::from(u64::MAX) {
        scan - period
    } else {
        scan
    };
    scan as u64
}
