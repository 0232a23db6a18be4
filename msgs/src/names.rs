//! Validated names: the run id and node names that become chunks of Zenoh key expressions.
//!
//! A name goes into keys (`auvnet/<run>/alive/<node>`), log prefixes and file names, so the
//! rule is a whitelist rather than a list of Zenoh's reserved characters: 1 to
//! [`MAX_NAME_LEN`] bytes of ASCII letters, digits, `-`, `_` and `.`. That excludes every
//! character Zenoh gives a meaning (`/`, `*`, `$`, `#`, `?`) as well as whitespace and
//! control characters. Both types check the rule when they are built and when they are
//! deserialised, so a value of either type is always a valid key chunk.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The longest run id or node name, in bytes.
pub const MAX_NAME_LEN: usize = 64;

/// Why a string is not a valid run id or node name.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum NameError {
    #[error("a name must not be empty")]
    Empty,
    #[error("name of {len} bytes is longer than {max}")]
    TooLong { len: usize, max: usize },
    #[error(
        "name {name:?} contains {ch:?}; only ASCII letters, digits, '-', '_' and '.' are allowed"
    )]
    BadChar { name: String, ch: char },
}

fn check(name: &str) -> Result<(), NameError> {
    if name.is_empty() {
        return Err(NameError::Empty);
    }
    if name.len() > MAX_NAME_LEN {
        return Err(NameError::TooLong {
            len: name.len(),
            max: MAX_NAME_LEN,
        });
    }
    match name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        Some(ch) => Err(NameError::BadChar {
            name: name.to_owned(),
            ch,
        }),
        None => Ok(()),
    }
}

macro_rules! name_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub struct $name(String);

        impl $name {
            pub fn new(name: impl Into<String>) -> Result<Self, NameError> {
                let name = name.into();
                check(&name)?;
                Ok(Self(name))
            }

            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl TryFrom<String> for $name {
            type Error = NameError;
            fn try_from(name: String) -> Result<Self, NameError> {
                Self::new(name)
            }
        }

        impl From<$name> for String {
            fn from(name: $name) -> String {
                name.0
            }
        }

        impl FromStr for $name {
            type Err = NameError;
            fn from_str(name: &str) -> Result<Self, NameError> {
                Self::new(name)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

name_type!(
    /// The id of one run, the second chunk of every key (`auvnet/<run>/...`).
    ///
    /// A string rather than a u64: it is a key chunk first, and the launcher can name a run
    /// after what it is (`collab13-cnet-s1`), which makes keys, logs and the envelope read
    /// the same. It costs 1 + its length in bytes per message, nothing next to Zenoh's own
    /// framing; the acoustic frames of [`crate::compact`] do not carry it at all. Receivers
    /// compare it with the run they subscribed to, so that two runs sharing a network
    /// cannot mix.
    RunId
);

name_type!(
    /// The name of one node process: `source`, `world`, `channel`, `recorder`, `auv-<id>`,
    /// or any other valid name that later nodes (modem bridges) take.
    NodeName
);

impl NodeName {
    pub const SOURCE: &'static str = "source";
    pub const WORLD: &'static str = "world";
    pub const CHANNEL: &'static str = "channel";
    pub const RECORDER: &'static str = "recorder";
    pub const LAUNCHER: &'static str = "launcher";

    /// The name of one of the fixed nodes; `role` is one of the constants above.
    fn fixed(role: &'static str) -> Self {
        Self(role.to_owned())
    }

    pub fn source() -> Self {
        Self::fixed(Self::SOURCE)
    }

    pub fn world() -> Self {
        Self::fixed(Self::WORLD)
    }

    pub fn channel() -> Self {
        Self::fixed(Self::CHANNEL)
    }

    pub fn recorder() -> Self {
        Self::fixed(Self::RECORDER)
    }

    pub fn launcher() -> Self {
        Self::fixed(Self::LAUNCHER)
    }

    /// The node of AUV `id`: `auv-<id>`.
    pub fn auv(id: u32) -> Self {
        Self(format!("auv-{id}"))
    }

    /// The modem bridge on AUV `id`'s hull: `modem-<id>`.
    pub fn modem(id: u32) -> Self {
        Self(format!("modem-{id}"))
    }

    /// The AUV id of an `auv-<id>` name in canonical decimal, if it is one.
    pub fn auv_id(&self) -> Option<u32> {
        let digits = self.0.strip_prefix("auv-")?;
        let id: u32 = digits.parse().ok()?;
        // "auv-007" and "auv-+7" would parse; only the form `auv(id)` makes is an AUV's.
        (id.to_string() == digits).then_some(id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_whitelist() {
        for name in [
            "a",
            "collab13-cnet-s1",
            "A.b_c-9",
            &"x".repeat(MAX_NAME_LEN),
        ] {
            assert_eq!(RunId::new(name).unwrap().as_str(), name);
            assert_eq!(NodeName::new(name).unwrap().to_string(), name);
        }
    }

    #[test]
    fn rejects_empty_long_and_reserved() {
        assert_eq!(RunId::new(""), Err(NameError::Empty));
        assert_eq!(
            NodeName::new("x".repeat(MAX_NAME_LEN + 1)),
            Err(NameError::TooLong {
                len: MAX_NAME_LEN + 1,
                max: MAX_NAME_LEN
            })
        );
        for ch in ['/', '*', '$', '#', '?', ' ', '\n', '\0', 'é', '@', ':'] {
            let name = format!("a{ch}b");
            assert!(
                matches!(RunId::new(name.as_str()), Err(NameError::BadChar { ch: c, .. }) if c == ch),
                "{name:?}"
            );
            assert!(name.parse::<NodeName>().is_err(), "{name:?}");
        }
    }

    #[test]
    fn auv_names() {
        assert_eq!(NodeName::auv(7).as_str(), "auv-7");
        assert_eq!(NodeName::auv(7).auv_id(), Some(7));
        assert_eq!(NodeName::auv(u32::MAX).auv_id(), Some(u32::MAX));
        for other in ["auv-007", "auv-", "auv-x", "auv-4294967296", "world"] {
            assert_eq!(NodeName::new(other).unwrap().auv_id(), None, "{other}");
        }
        assert_eq!(NodeName::world().as_str(), "world");
    }
}
