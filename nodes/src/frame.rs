//! The compact modem frame (`auvnet_msgs::compact`) for a scenario: its layout over the
//! scenario's area, the choice of which contacts a frame keeps, and the science's
//! [`ReportCarrier`] built on it, so that the in-process engine, the channel and the
//! modem bridge put a report through exactly the same encoder and decoder.
//!
//! It lives here, not in the science (which knows no wire format) nor in msgs (which
//! knows no science): the nodes crate already maps the science's reports to the wire's.

use std::sync::Arc;

use auvnet_msgs::compact::{CompactDecodeError, CompactEncodeError, Layout, LayoutError, Region};
use auvnet_science::agent::{ContactReport, Mission};
use auvnet_science::carrier::{Carried, ReportCarrier};
use auvnet_science::geometry::Area;
use auvnet_science::link::Encoding;
use auvnet_science::scenario::Scenario;
use auvnet_science::ConfigError;

use crate::convert::{report_from_wire, report_to_wire};

/// How far outside the area the position fields reach: an AUV turning back at the edge
/// may be a little out, and a frame must still hold it. 1 km keeps a 10 km area's
/// position fields at 14 bits.
pub const REGION_MARGIN_M: f64 = 1000.0;

/// The region of the position fields for `area`.
pub fn region(area: &Area) -> Region {
    Region {
        x_min_m: area.x_min_m - REGION_MARGIN_M,
        x_max_m: area.x_max_m + REGION_MARGIN_M,
        y_min_m: area.y_min_m - REGION_MARGIN_M,
        y_max_m: area.y_max_m + REGION_MARGIN_M,
    }
}

/// Why a scenario has no compact frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("link.frame_bytes: {frame_bytes} bytes cannot hold the {header_bits}-bit header of a report")]
    TooSmall {
        frame_bytes: usize,
        header_bits: u32,
    },
    #[error("the area cannot be a frame's region: {0}")]
    Layout(#[from] LayoutError),
}

/// A report packed into a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub frame: Vec<u8>,
    /// Indices of the contacts left out (the frame holds the first ones, in order).
    pub cut: Vec<usize>,
}

/// The compact frame of a scenario, at most `frame_bytes` long.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactFrame {
    layout: Layout,
    frame_bytes: usize,
}

impl CompactFrame {
    pub fn new(area: &Area, frame_bytes: usize) -> Result<Self, FrameError> {
        let layout = Layout::towed_array(region(area))?;
        if layout.frame_bytes(0) > frame_bytes {
            return Err(FrameError::TooSmall {
                frame_bytes,
                header_bits: layout.header_bits(),
            });
        }
        Ok(Self {
            layout,
            frame_bytes,
        })
    }

    /// The scenario's frame (`link.frame_bytes`), capped at `max_payload` (what the
    /// modem at hand carries).
    pub fn for_scenario(scenario: &Scenario, max_payload: usize) -> Result<Self, FrameError> {
        let link = scenario.link.clone().unwrap_or_default();
        let frame_bytes = usize::try_from(link.frame_bytes).unwrap_or(usize::MAX);
        Self::new(&scenario.area, frame_bytes.min(max_payload))
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn frame_bytes(&self) -> usize {
        self.frame_bytes
    }

    /// How many contacts a frame keeps.
    pub fn max_contacts(&self) -> usize {
        self.layout.max_contacts(self.frame_bytes)
    }

    /// Packs `report`, keeping the contacts that fit and naming the others.
    pub fn encode(&self, report: &ContactReport) -> Result<Encoded, CompactEncodeError> {
        let keep = self.max_contacts().min(report.contacts.len());
        let mut wire = report_to_wire(report);
        wire.contacts.truncate(keep);
        let frame = self.layout.encode(&wire, self.frame_bytes)?;
        Ok(Encoded {
            frame,
            cut: (keep..report.contacts.len()).collect(),
        })
    }

    /// Unpacks a frame received at `reference_scan` (the receiver's scan).
    pub fn decode(
        &self,
        frame: &[u8],
        reference_scan: u64,
    ) -> Result<ContactReport, CompactDecodeError> {
        Ok(report_from_wire(
            &self.layout.decode(frame, reference_scan)?,
        ))
    }
}

/// The science's hook for `link.encoding = "compact"`: encode, then decode at the
/// report's own scan (what a peer in step with the sender does).
#[derive(Debug, Clone)]
pub struct CompactCarrier(pub CompactFrame);

impl ReportCarrier for CompactCarrier {
    fn encoding(&self) -> Encoding {
        Encoding::Compact
    }

    fn carry(&self, report: &ContactReport) -> Carried {
        let bytes = self
            .0
            .layout
            .frame_bytes(self.0.max_contacts().min(report.contacts.len()));
        match self.0.encode(report) {
            Ok(encoded) => Carried {
                // A frame this encoder made always decodes; were it not to, nothing
                // arrives, as with a frame a modem could not read.
                report: self.0.decode(&encoded.frame, report.scan).ok(),
                bytes: encoded.frame.len() as u64,
                cut: encoded.cut,
            },
            Err(error) => {
                tracing::warn!(auv = report.auv, scan = report.scan, %error, "no frame holds the report");
                Carried {
                    report: None,
                    bytes: bytes as u64,
                    cut: Vec::new(),
                }
            }
        }
    }
}

/// The mission of a scenario with its link's encoding attached.
pub fn mission(scenario: &Scenario) -> Result<Mission, ConfigError> {
    let mission = Mission::from_scenario(scenario)?;
    match mission.link.encoding {
        Encoding::Full => Ok(mission),
        Encoding::Compact => {
            let frame = CompactFrame::for_scenario(scenario, usize::MAX)
                .map_err(|e| ConfigError::new("link.frame_bytes", e.to_string()))?;
            Ok(mission.with_carrier(Arc::new(CompactCarrier(frame))))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::planner::Pose;
    use auvnet_science::sensor::Contact;
    use auvnet_science::Vec2;

    fn report(contacts: usize) -> ContactReport {
        ContactReport {
            auv: 2,
            scan: 300,
            pose: Pose {
                position: Vec2::new(-400.2, 10_600.7),
                heading_rad: 1.0,
            },
            contacts: (0..contacts)
                .map(|i| Contact {
                    range_m: 1000.0 + 17.3 * i as f64,
                    bearing_rad: 0.01 * i as f64,
                })
                .collect(),
        }
    }

    fn scenario(sets: &[(&str, &str)]) -> Scenario {
        Scenario::default_collab13(sets).unwrap()
    }

    #[test]
    fn a_sendim_frame_keeps_the_first_contacts_and_names_the_cut_ones() {
        let s = scenario(&[]);
        let frame = CompactFrame::for_scenario(&s, usize::MAX).unwrap();
        assert_eq!(frame.frame_bytes(), 64);
        let fit = frame.max_contacts();
        assert_eq!(fit, 17, "the notes' figure for a 64-byte frame");
        let r = report(fit + 3);
        let encoded = frame.encode(&r).unwrap();
        assert!(encoded.frame.len() <= 64);
        assert_eq!(encoded.cut, vec![fit, fit + 1, fit + 2]);
        let back = frame.decode(&encoded.frame, 299).unwrap();
        assert_eq!((back.auv, back.scan, back.contacts.len()), (2, 300, fit));
        // Quantised to 1 m and 0.1 degree, outside the area within the margin.
        assert!((back.pose.position.x - r.pose.position.x).abs() <= 0.5);
        assert!((back.pose.position.y - r.pose.position.y).abs() <= 0.5);
        for (a, b) in back.contacts.iter().zip(&r.contacts) {
            assert!((a.range_m - b.range_m).abs() <= 0.5);
            assert!((a.bearing_rad - b.bearing_rad).abs() <= 0.05f64.to_radians() + 1e-12);
        }
        // A WHOI frame of 256 bytes keeps them all; a modem with less caps the frame.
        let whoi = CompactFrame::for_scenario(&scenario(&[("link.frame_bytes", "256")]), 4096);
        assert!(whoi.unwrap().encode(&r).unwrap().cut.is_empty());
        let capped = CompactFrame::for_scenario(&scenario(&[("link.frame_bytes", "256")]), 32);
        assert_eq!(capped.unwrap().frame_bytes(), 32);
    }

    #[test]
    fn a_frame_too_small_for_the_header_or_a_pose_off_the_region_is_refused() {
        let s = scenario(&[]);
        let err = CompactFrame::new(&s.area, 7).unwrap_err();
        assert!(err.to_string().contains("link.frame_bytes"), "{err}");
        let frame = CompactFrame::new(&s.area, 64).unwrap();
        let mut far = report(1);
        far.pose.position.x = s.area.x_max_m + 2.0 * REGION_MARGIN_M;
        assert!(frame.encode(&far).is_err());
        let carried = CompactCarrier(frame).carry(&far);
        assert_eq!(carried.report, None);
    }

    #[test]
    fn the_mission_carries_compact_reports_only_when_asked() {
        let full = mission(&scenario(&[])).unwrap();
        assert!(full.carrier.is_none());
        full.check_carrier().unwrap();
        let compact = mission(&scenario(&[("link.encoding", "compact")])).unwrap();
        compact.check_carrier().unwrap();
        let carried = compact.carry(&report(20));
        assert_eq!(carried.cut.len(), 3);
        assert_eq!(carried.report.unwrap().contacts.len(), 17);
        // The scenario alone, without the hook, is refused.
        let bare = Mission::from_scenario(&scenario(&[("link.encoding", "compact")]));
        let err = bare.unwrap().check_carrier().unwrap_err();
        assert!(err.to_string().contains("link.encoding"), "{err}");
    }
}
