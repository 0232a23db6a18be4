//! What a contact report becomes on its way to the peers: the link's encoding
//! (`link.encoding`), as a hook the engine and the nodes call for every report they send.
//!
//! The science knows no wire format, so the compact modem frame (`auvnet_msgs::compact`)
//! is not here: it plugs in as a [`ReportCarrier`] on the [`crate::agent::Mission`]
//! (`auvnet_nodes::frame::CompactCarrier`, attached by `auvnet_nodes::frame::mission`).
//! With `encoding = "full"` no carrier is needed: the report crosses as it is, sized by
//! the link's report bits. A mission whose scenario asks for `compact` and has no carrier
//! is refused rather than silently run at full precision.

use std::fmt;

use crate::agent::{ContactReport, Mission};
use crate::config::ConfigError;
use crate::link::Encoding;

/// A report as a peer gets it.
#[derive(Debug, Clone, PartialEq)]
pub struct Carried {
    /// What the peer decodes; `None` when no frame can be made of the report (a value
    /// outside the frame's fields): nothing is sent.
    pub report: Option<ContactReport>,
    /// The frame's length on the link, bytes (what the link model times and limits).
    pub bytes: u64,
    /// Indices, into the sender's contacts, of those left out because the frame holds
    /// no more.
    pub cut: Vec<usize>,
}

/// One encoding of contact reports: encode, then decode as the receiver would.
pub trait ReportCarrier: Send + Sync + fmt::Debug {
    /// The encoding it implements (checked against the scenario's).
    fn encoding(&self) -> Encoding;
    /// `report` through the encoder and the decoder.
    fn carry(&self, report: &ContactReport) -> Carried;
}

impl Mission {
    /// The same mission, its reports carried by `carrier`.
    pub fn with_carrier(mut self, carrier: std::sync::Arc<dyn ReportCarrier>) -> Self {
        self.carrier = Some(carrier);
        self
    }

    /// Refuses a mission whose encoding has no carrier (or the carrier of another).
    pub fn check_carrier(&self) -> Result<(), ConfigError> {
        match (self.link.encoding, &self.carrier) {
            (Encoding::Full, None) => Ok(()),
            (wanted, Some(c)) if c.encoding() == wanted => Ok(()),
            (wanted, got) => Err(ConfigError::new(
                "link.encoding",
                format!(
                    "{wanted:?} needs its report carrier, the mission has {}",
                    got.as_ref()
                        .map_or("none".to_owned(), |c| format!("{:?}'s", c.encoding()))
                ),
            )),
        }
    }

    /// `report` as the peers get it (call [`Mission::check_carrier`] first).
    pub fn carry(&self, report: &ContactReport) -> Carried {
        match &self.carrier {
            Some(carrier) => carrier.carry(report),
            None => Carried {
                report: Some(report.clone()),
                bytes: self.link.report_bytes(report.contacts.len()),
                cut: Vec::new(),
            },
        }
    }
}
