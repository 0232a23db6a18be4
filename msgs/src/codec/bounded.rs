//! Serde adapters for the bounded sequences of the wire types.
//!
//! bincode's serde path hands a sequence's length prefix to the visitor without checking
//! it against the limit, and serde's own `Vec` visitor would pre-allocate up to 1 MiB for
//! any claimed length. This visitor refuses a length above the field's bound before it
//! allocates anything, and never allocates more than the bound. The serialiser checks the
//! same bound, so that nothing is sent that the receiver would refuse.
//!
//! Serde errors reach bincode only as strings, so both directions prefix their message
//! with [`MARKER`]; the codec turns a marked message into its length-limit variant.

use std::fmt;
use std::marker::PhantomData;

use serde::de::{Deserializer, SeqAccess, Visitor};
use serde::ser::{Error as _, Serializer};
use serde::{Deserialize, Serialize};

use super::{
    MAX_CLOUD_POINTS, MAX_CONTACTS, MAX_FLEET, MAX_LINKS, MAX_LOG_LINES, MAX_LOG_TEXT,
    MAX_PARTICLES, MAX_PLAN_POSES, MAX_REPLAY_SCANS, MAX_SNAPSHOT_POSITIONS,
};
use crate::types::{
    AuvMisses, Contact, ContactReport, FusedScan, LinkCounts, LogRecord, ModemPeerCounts, Pose,
    Position, ReceiverData, ReportId, TargetContact, WeightedPosition,
};

/// Elements reserved ahead of a sequence at most; it grows with what is really there.
const PREALLOCATE: usize = 1024;

pub(crate) const MARKER: &str = "auvnet-msgs bound: ";

fn too_many(what: &str, len: usize, max: usize) -> String {
    format!("{MARKER}{what}: {len} elements, at most {max}")
}

fn serialize<S: Serializer, T: Serialize>(
    items: &[T],
    max: usize,
    what: &'static str,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    if items.len() > max {
        return Err(S::Error::custom(too_many(what, items.len(), max)));
    }
    serializer.collect_seq(items)
}

fn deserialize<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    deserializer: D,
    max: usize,
    what: &'static str,
) -> Result<Vec<T>, D::Error> {
    struct Bounded<T> {
        max: usize,
        what: &'static str,
        item: PhantomData<T>,
    }

    impl<'de, T: Deserialize<'de>> Visitor<'de> for Bounded<T> {
        type Value = Vec<T>;

        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "a sequence of at most {} {}", self.max, self.what)
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            use serde::de::Error as _;
            let claimed = seq.size_hint().unwrap_or(0);
            if claimed > self.max {
                return Err(A::Error::custom(too_many(self.what, claimed, self.max)));
            }
            // Room for what the bytes can hold, not what the prefix claims: a few bytes
            // claiming a million particles must not allocate for them.
            let mut items = Vec::with_capacity(claimed.min(PREALLOCATE));
            while let Some(item) = seq.next_element()? {
                // Formats without a length prefix give no hint; the bound holds anyway.
                if items.len() == self.max {
                    return Err(A::Error::custom(too_many(
                        self.what,
                        self.max + 1,
                        self.max,
                    )));
                }
                items.push(item);
            }
            Ok(items)
        }
    }

    deserializer.deserialize_seq(Bounded {
        max,
        what,
        item: PhantomData,
    })
}

macro_rules! bound {
    ($name:ident, $item:ty, $max:expr) => {
        pub(crate) mod $name {
            use super::*;

            pub(crate) fn serialize<S: Serializer>(
                items: &[$item],
                serializer: S,
            ) -> Result<S::Ok, S::Error> {
                super::serialize(items, $max, stringify!($name), serializer)
            }

            pub(crate) fn deserialize<'de, D: Deserializer<'de>>(
                deserializer: D,
            ) -> Result<Vec<$item>, D::Error> {
                super::deserialize(deserializer, $max, stringify!($name))
            }
        }
    };
}

bound!(contacts, Contact, MAX_CONTACTS);
bound!(target_contacts, TargetContact, MAX_FLEET);
bound!(plan_poses, Pose, MAX_PLAN_POSES);
bound!(links, LinkCounts, MAX_LINKS);
bound!(snapshot_positions, Position, MAX_SNAPSHOT_POSITIONS);
bound!(cloud_points, WeightedPosition, MAX_CLOUD_POINTS);
bound!(auv_misses, AuvMisses, MAX_FLEET);
// A receiver fuses at most one report per peer and scan, over a few scans of lateness.
bound!(report_ids, ReportId, MAX_FLEET * 16);

bound!(modem_peers, ModemPeerCounts, MAX_FLEET);
bound!(log_lines, LogRecord, MAX_LOG_LINES);

bound!(particles, [f64; 4], MAX_PARTICLES);
bound!(weights, f64, MAX_PARTICLES);
bound!(receivers, ReceiverData, MAX_FLEET);
bound!(fused_reports, ContactReport, MAX_FLEET);
bound!(history, FusedScan, MAX_REPLAY_SCANS);

/// A string of at most [`MAX_LOG_TEXT`] bytes (a log line's message or file). The decode's
/// size limit already bounds what the string allocates; this bound is the field's own.
pub(crate) mod log_text {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(text: &str, serializer: S) -> Result<S::Ok, S::Error> {
        if text.len() > MAX_LOG_TEXT {
            return Err(S::Error::custom(format!(
                "{MARKER}log text: {} bytes, at most {MAX_LOG_TEXT}",
                text.len()
            )));
        }
        serializer.serialize_str(text)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<String, D::Error> {
        use serde::de::Error as _;
        let text = String::deserialize(deserializer)?;
        if text.len() > MAX_LOG_TEXT {
            return Err(D::Error::custom(format!(
                "{MARKER}log text: {} bytes, at most {MAX_LOG_TEXT}",
                text.len()
            )));
        }
        Ok(text)
    }
}
