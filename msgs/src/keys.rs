//! Every Zenoh key expression of auvnet, built and parsed here and nowhere else.
//!
//! ```text
//! auvnet/<run>/ping                      source -> all           Ping
//! auvnet/<run>/auv/<id>/nav              AUV -> world, recorder  Nav
//! auvnet/<run>/auv/<id>/contacts         world -> AUV <id>       Contacts
//! auvnet/<run>/auv/<id>/report           AUV -> channel          ContactReport
//! auvnet/<run>/link/<from>/<to>/report   channel -> AUV <to>     ContactReport
//! auvnet/<run>/truth                     world -> recorder       Truth
//! auvnet/<run>/auv/<id>/summary          AUV -> recorder         FilterSummary
//! auvnet/<run>/auv/<id>/plan             AUV -> recorder         Plan
//! auvnet/<run>/link/<to>/closed          channel -> AUV <to>     LinkClosed
//! auvnet/<run>/link/stats                channel -> recorder     LinkStats
//! auvnet/<run>/auv/<id>/snapshot         AUV -> recorder         Snapshot
//! auvnet/<run>/auv/<id>/particles        AUV -> recorder         Particles
//! auvnet/<run>/end                       source -> all           RunEnd
//! auvnet/<run>/written                   recorder -> all         RunEnd (rows missing)
//! auvnet/<run>/modem/<to>/<from>/report  bridge of <to> -> <to>  ContactReport
//! auvnet/<run>/modem/<id>/stats          bridge of <id> -> rec.  ModemStats
//! auvnet/<run>/auv/<id>/replica          AUV <id>'s queryable    Replica (reply)
//! auvnet/<run>/auv/<id>/rejoin           AUV -> recorder         Rejoin
//! auvnet/<run>/log/<node>                each node -> recorder   NodeLog
//! auvnet/<run>/alive/<node>              liveliness token of each node
//! ```
//!
//! AUV ids are canonical decimal u32 (`7`, never `07`), so a key has one spelling and
//! [`Topic::parse`] inverts [`Topic::key`] exactly. Reports go through the channel on a
//! key per directed link, so that the place where lossy links go in decides per link and
//! each AUV subscribes to its own inbox, `link/*/<id>/report`. With acoustic modems in
//! place of the channel, the modem bridge on AUV `<to>`'s hull publishes each peer frame it
//! decodes on `modem/<to>/<from>/report`, and its counts on `modem/<to>/stats`.

use thiserror::Error;

use crate::names::{NameError, NodeName, RunId};
use crate::types::MsgKind;

/// The first chunk of every key.
pub const ROOT: &str = "auvnet";

/// One concrete key of a run.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Topic {
    Ping,
    Nav {
        auv: u32,
    },
    Contacts {
        auv: u32,
    },
    Report {
        auv: u32,
    },
    LinkReport {
        from: u32,
        to: u32,
    },
    LinkClosed {
        to: u32,
    },
    Truth,
    Summary {
        auv: u32,
    },
    Plan {
        auv: u32,
    },
    LinkStats,
    Snapshot {
        auv: u32,
    },
    /// AUV `auv`'s per-scan particle cloud, for the recording.
    Particles {
        auv: u32,
    },
    End,
    /// The recorder has written the run: the others may leave (its token going away alone
    /// may be a crash it is restarted from).
    Written,
    Alive {
        node: NodeName,
    },
    /// Peer `from`'s report as AUV `to`'s modem received it.
    ModemReport {
        to: u32,
        from: u32,
    },
    ModemStats {
        auv: u32,
    },
    /// AUV `auv`'s replica, which it serves to a rejoining peer (a queryable).
    Replica {
        auv: u32,
    },
    /// AUV `auv` rejoined the run.
    Rejoin {
        auv: u32,
    },
    /// Node `node`'s log lines, for the recording.
    Log {
        node: NodeName,
    },
}

/// Why a key is not one of auvnet's.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KeyError {
    #[error("key {key:?} is not under {ROOT}/")]
    NotAuvnet { key: String },
    #[error("key {key:?}: bad run id")]
    BadRun { key: String, source: NameError },
    #[error("key {key:?}: bad node name")]
    BadNode { key: String, source: NameError },
    #[error("key {key:?}: {chunk:?} is not an AUV id in canonical decimal")]
    BadId { key: String, chunk: String },
    #[error("key {key:?} names no auvnet topic")]
    UnknownTopic { key: String },
}

impl Topic {
    /// The key expression of this topic in run `run`.
    pub fn key(&self, run: &RunId) -> String {
        let rest = match self {
            Topic::Ping => "ping".to_owned(),
            Topic::Nav { auv } => format!("auv/{auv}/nav"),
            Topic::Contacts { auv } => format!("auv/{auv}/contacts"),
            Topic::Report { auv } => format!("auv/{auv}/report"),
            Topic::LinkReport { from, to } => format!("link/{from}/{to}/report"),
            Topic::LinkClosed { to } => format!("link/{to}/closed"),
            Topic::Truth => "truth".to_owned(),
            Topic::Summary { auv } => format!("auv/{auv}/summary"),
            Topic::Plan { auv } => format!("auv/{auv}/plan"),
            Topic::LinkStats => "link/stats".to_owned(),
            Topic::Snapshot { auv } => format!("auv/{auv}/snapshot"),
            Topic::Particles { auv } => format!("auv/{auv}/particles"),
            Topic::End => "end".to_owned(),
            Topic::Written => "written".to_owned(),
            Topic::Alive { node } => format!("alive/{node}"),
            Topic::ModemReport { to, from } => format!("modem/{to}/{from}/report"),
            Topic::ModemStats { auv } => format!("modem/{auv}/stats"),
            Topic::Replica { auv } => format!("auv/{auv}/replica"),
            Topic::Rejoin { auv } => format!("auv/{auv}/rejoin"),
            Topic::Log { node } => format!("log/{node}"),
        };
        format!("{ROOT}/{run}/{rest}")
    }

    /// The run and topic of a concrete key, as a subscriber to a wildcard receives it.
    pub fn parse(key: &str) -> Result<(RunId, Topic), KeyError> {
        let err_key = || key.to_owned();
        let mut chunks = key.split('/');
        if chunks.next() != Some(ROOT) {
            return Err(KeyError::NotAuvnet { key: err_key() });
        }
        let run =
            RunId::new(chunks.next().unwrap_or_default()).map_err(|source| KeyError::BadRun {
                key: err_key(),
                source,
            })?;
        let rest: Vec<&str> = chunks.collect();
        let id = |chunk: &str| -> Result<u32, KeyError> {
            match chunk.parse::<u32>() {
                Ok(id) if id.to_string() == chunk => Ok(id),
                _ => Err(KeyError::BadId {
                    key: err_key(),
                    chunk: chunk.to_owned(),
                }),
            }
        };
        let topic = match rest.as_slice() {
            ["ping"] => Topic::Ping,
            ["truth"] => Topic::Truth,
            ["link", "stats"] => Topic::LinkStats,
            ["end"] => Topic::End,
            ["written"] => Topic::Written,
            ["auv", auv, what] => {
                let auv = id(auv)?;
                match *what {
                    "nav" => Topic::Nav { auv },
                    "contacts" => Topic::Contacts { auv },
                    "report" => Topic::Report { auv },
                    "summary" => Topic::Summary { auv },
                    "plan" => Topic::Plan { auv },
                    "snapshot" => Topic::Snapshot { auv },
                    "particles" => Topic::Particles { auv },
                    "replica" => Topic::Replica { auv },
                    "rejoin" => Topic::Rejoin { auv },
                    _ => return Err(KeyError::UnknownTopic { key: err_key() }),
                }
            }
            ["link", to, "closed"] => Topic::LinkClosed { to: id(to)? },
            ["modem", to, from, "report"] => Topic::ModemReport {
                to: id(to)?,
                from: id(from)?,
            },
            ["modem", auv, "stats"] => Topic::ModemStats { auv: id(auv)? },
            ["link", from, to, "report"] => Topic::LinkReport {
                from: id(from)?,
                to: id(to)?,
            },
            ["alive", node] => Topic::Alive {
                node: NodeName::new(*node).map_err(|source| KeyError::BadNode {
                    key: err_key(),
                    source,
                })?,
            },
            ["log", node] => Topic::Log {
                node: NodeName::new(*node).map_err(|source| KeyError::BadNode {
                    key: err_key(),
                    source,
                })?,
            },
            _ => return Err(KeyError::UnknownTopic { key: err_key() }),
        };
        Ok((run, topic))
    }

    /// The body published on this topic; none for a liveliness token.
    pub fn message_kind(&self) -> Option<MsgKind> {
        match self {
            Topic::Ping => Some(MsgKind::Ping),
            Topic::Nav { .. } => Some(MsgKind::Nav),
            Topic::Contacts { .. } => Some(MsgKind::Contacts),
            Topic::Report { .. } | Topic::LinkReport { .. } | Topic::ModemReport { .. } => {
                Some(MsgKind::ContactReport)
            }
            Topic::ModemStats { .. } => Some(MsgKind::ModemStats),
            Topic::Truth => Some(MsgKind::Truth),
            Topic::Summary { .. } => Some(MsgKind::FilterSummary),
            Topic::Plan { .. } => Some(MsgKind::Plan),
            Topic::LinkStats => Some(MsgKind::LinkStats),
            Topic::Snapshot { .. } => Some(MsgKind::Snapshot),
            Topic::Particles { .. } => Some(MsgKind::Particles),
            Topic::LinkClosed { .. } => Some(MsgKind::LinkClosed),
            Topic::End | Topic::Written => Some(MsgKind::RunEnd),
            Topic::Replica { .. } => Some(MsgKind::Replica),
            Topic::Rejoin { .. } => Some(MsgKind::Rejoin),
            Topic::Log { .. } => Some(MsgKind::NodeLog),
            Topic::Alive { .. } => None,
        }
    }
}

/// A wildcard subscription of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Pattern {
    /// `auv/*/nav`: every AUV's navigation (world, recorder).
    AllNav,
    /// `auv/*/contacts`.
    AllContacts,
    /// `auv/*/report`: every AUV's outgoing report (channel).
    AllReports,
    /// `link/*/<to>/report`: AUV `to`'s inbox.
    LinkReportsTo { to: u32 },
    /// `link/<from>/*/report`.
    LinkReportsFrom { from: u32 },
    /// `link/*/*/report`.
    AllLinkReports,
    /// `auv/*/summary`: every replica's summary (recorder).
    AllSummaries,
    /// `auv/*/plan`.
    AllPlans,
    /// `auv/*/snapshot`.
    AllSnapshots,
    /// `auv/*/particles`.
    AllParticles,
    /// `alive/*`: every node's liveliness token (launcher, membership).
    AllAlive,
    /// `**`: everything of the run.
    Everything,
    /// `modem/<to>/*/report`: what AUV `to`'s modem heard.
    ModemReportsTo { to: u32 },
    /// `modem/*/stats`: every bridge's counts (recorder).
    AllModemStats,
    /// `auv/*/replica`: every AUV's replica (a rejoining AUV's query).
    AllReplicas,
    /// `auv/*/rejoin`: the AUVs that rejoined (recorder).
    AllRejoins,
    /// `log/*`: every node's log lines (recorder).
    AllLogs,
}

impl Pattern {
    pub fn key_expr(&self, run: &RunId) -> String {
        let rest = match self {
            Pattern::AllNav => "auv/*/nav".to_owned(),
            Pattern::AllContacts => "auv/*/contacts".to_owned(),
            Pattern::AllReports => "auv/*/report".to_owned(),
            Pattern::LinkReportsTo { to } => format!("link/*/{to}/report"),
            Pattern::LinkReportsFrom { from } => format!("link/{from}/*/report"),
            Pattern::AllLinkReports => "link/*/*/report".to_owned(),
            Pattern::AllSummaries => "auv/*/summary".to_owned(),
            Pattern::AllPlans => "auv/*/plan".to_owned(),
            Pattern::AllSnapshots => "auv/*/snapshot".to_owned(),
            Pattern::AllParticles => "auv/*/particles".to_owned(),
            Pattern::AllAlive => "alive/*".to_owned(),
            Pattern::Everything => "**".to_owned(),
            Pattern::ModemReportsTo { to } => format!("modem/{to}/*/report"),
            Pattern::AllModemStats => "modem/*/stats".to_owned(),
            Pattern::AllReplicas => "auv/*/replica".to_owned(),
            Pattern::AllRejoins => "auv/*/rejoin".to_owned(),
            Pattern::AllLogs => "log/*".to_owned(),
        };
        format!("{ROOT}/{run}/{rest}")
    }

    /// Whether this pattern's key expression matches `topic`'s key.
    pub fn matches(&self, topic: &Topic) -> bool {
        match (self, topic) {
            (Pattern::AllNav, Topic::Nav { .. })
            | (Pattern::AllContacts, Topic::Contacts { .. })
            | (Pattern::AllReports, Topic::Report { .. })
            | (Pattern::AllLinkReports, Topic::LinkReport { .. })
            | (Pattern::AllSummaries, Topic::Summary { .. })
            | (Pattern::AllPlans, Topic::Plan { .. })
            | (Pattern::AllSnapshots, Topic::Snapshot { .. })
            | (Pattern::AllParticles, Topic::Particles { .. })
            | (Pattern::AllAlive, Topic::Alive { .. })
            | (Pattern::AllModemStats, Topic::ModemStats { .. })
            | (Pattern::AllReplicas, Topic::Replica { .. })
            | (Pattern::AllRejoins, Topic::Rejoin { .. })
            | (Pattern::AllLogs, Topic::Log { .. })
            | (Pattern::Everything, _) => true,
            (Pattern::ModemReportsTo { to }, Topic::ModemReport { to: t, .. }) => to == t,
            (Pattern::LinkReportsTo { to }, Topic::LinkReport { to: t, .. }) => to == t,
            (Pattern::LinkReportsFrom { from }, Topic::LinkReport { from: f, .. }) => from == f,
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn run() -> RunId {
        RunId::new("collab13-cnet-s1").unwrap()
    }

    #[test]
    fn the_documented_keys() {
        let run = run();
        let cases = [
            (Topic::Ping, "auvnet/collab13-cnet-s1/ping"),
            (Topic::Nav { auv: 3 }, "auvnet/collab13-cnet-s1/auv/3/nav"),
            (
                Topic::Contacts { auv: 0 },
                "auvnet/collab13-cnet-s1/auv/0/contacts",
            ),
            (
                Topic::Report { auv: 12 },
                "auvnet/collab13-cnet-s1/auv/12/report",
            ),
            (
                Topic::LinkReport { from: 1, to: 2 },
                "auvnet/collab13-cnet-s1/link/1/2/report",
            ),
            (Topic::Truth, "auvnet/collab13-cnet-s1/truth"),
            (
                Topic::Summary { auv: 1 },
                "auvnet/collab13-cnet-s1/auv/1/summary",
            ),
            (Topic::Plan { auv: 1 }, "auvnet/collab13-cnet-s1/auv/1/plan"),
            (Topic::LinkStats, "auvnet/collab13-cnet-s1/link/stats"),
            (Topic::End, "auvnet/collab13-cnet-s1/end"),
            (
                Topic::ModemReport { to: 2, from: 0 },
                "auvnet/collab13-cnet-s1/modem/2/0/report",
            ),
            (
                Topic::ModemStats { auv: 1 },
                "auvnet/collab13-cnet-s1/modem/1/stats",
            ),
            (
                Topic::LinkClosed { to: 2 },
                "auvnet/collab13-cnet-s1/link/2/closed",
            ),
            (
                Topic::Replica { auv: 5 },
                "auvnet/collab13-cnet-s1/auv/5/replica",
            ),
            (
                Topic::Rejoin { auv: 5 },
                "auvnet/collab13-cnet-s1/auv/5/rejoin",
            ),
            (
                Topic::Snapshot { auv: 3 },
                "auvnet/collab13-cnet-s1/auv/3/snapshot",
            ),
            (
                Topic::Particles { auv: 3 },
                "auvnet/collab13-cnet-s1/auv/3/particles",
            ),
            (
                Topic::Alive {
                    node: NodeName::auv(4),
                },
                "auvnet/collab13-cnet-s1/alive/auv-4",
            ),
            (
                Topic::Log {
                    node: NodeName::auv(4),
                },
                "auvnet/collab13-cnet-s1/log/auv-4",
            ),
        ];
        for (topic, key) in cases {
            assert_eq!(topic.key(&run), key);
            assert_eq!(Topic::parse(key), Ok((run.clone(), topic)));
        }
        assert_eq!(
            Pattern::AllReports.key_expr(&run),
            "auvnet/collab13-cnet-s1/auv/*/report"
        );
        assert_eq!(
            Pattern::LinkReportsTo { to: 5 }.key_expr(&run),
            "auvnet/collab13-cnet-s1/link/*/5/report"
        );
        assert_eq!(
            Pattern::AllAlive.key_expr(&run),
            "auvnet/collab13-cnet-s1/alive/*"
        );
        assert_eq!(
            Pattern::Everything.key_expr(&run),
            "auvnet/collab13-cnet-s1/**"
        );
    }

    #[test]
    fn rejects_foreign_and_malformed_keys() {
        let bad_run = |key: &str| matches!(Topic::parse(key), Err(KeyError::BadRun { .. }));
        let bad_id = |key: &str| matches!(Topic::parse(key), Err(KeyError::BadId { .. }));
        let unknown = |key: &str| matches!(Topic::parse(key), Err(KeyError::UnknownTopic { .. }));
        for key in [
            "",
            "auvnet",
            "other/r/ping",
            "AUVNET/r/ping",
            "/auvnet/r/ping",
        ] {
            assert!(
                matches!(
                    Topic::parse(key),
                    Err(KeyError::NotAuvnet { .. } | KeyError::BadRun { .. })
                ),
                "{key:?}"
            );
        }
        for key in [
            "auvnet//ping",
            "auvnet/r*/ping",
            "auvnet/$r/ping",
            "auvnet/r?/ping",
        ] {
            assert!(bad_run(key), "{key:?}");
        }
        for key in [
            "auvnet/r/auv/07/nav",
            "auvnet/r/auv/+7/nav",
            "auvnet/r/auv/-1/nav",
            "auvnet/r/auv/4294967296/nav",
            "auvnet/r/auv/*/nav",
            "auvnet/r/auv//nav",
            "auvnet/r/link/1/x/report",
        ] {
            assert!(bad_id(key), "{key:?}");
        }
        for key in [
            "auvnet/r",
            "auvnet/r/",
            "auvnet/r/ping/",
            "auvnet/r/pong",
            "auvnet/r/auv/1/sonar",
            "auvnet/r/auv/1",
            "auvnet/r/link/1/2",
            "auvnet/r/link/1/2/report/x",
            "auvnet/r/alive",
            "auvnet/r/alive/a/b",
        ] {
            assert!(unknown(key), "{key:?}");
        }
        for key in [
            "auvnet/r/alive/",
            "auvnet/r/alive/*",
            "auvnet/r/alive/a#b",
            "auvnet/r/log/",
            "auvnet/r/log/a$b",
        ] {
            assert!(
                matches!(Topic::parse(key), Err(KeyError::BadNode { .. })),
                "{key:?}"
            );
        }
    }

    fn topic() -> impl Strategy<Value = Topic> {
        let id = any::<u32>();
        prop_oneof![
            Just(Topic::Ping),
            Just(Topic::Truth),
            Just(Topic::LinkStats),
            Just(Topic::End),
            Just(Topic::Written),
            id.prop_map(|to| Topic::LinkClosed { to }),
            id.prop_map(|auv| Topic::Snapshot { auv }),
            id.prop_map(|auv| Topic::Particles { auv }),
            id.prop_map(|auv| Topic::Nav { auv }),
            id.prop_map(|auv| Topic::Contacts { auv }),
            id.prop_map(|auv| Topic::Report { auv }),
            id.prop_map(|auv| Topic::Summary { auv }),
            id.prop_map(|auv| Topic::Plan { auv }),
            (id, id).prop_map(|(from, to)| Topic::LinkReport { from, to }),
            (id, id).prop_map(|(to, from)| Topic::ModemReport { to, from }),
            id.prop_map(|auv| Topic::ModemStats { auv }),
            id.prop_map(|auv| Topic::Replica { auv }),
            id.prop_map(|auv| Topic::Rejoin { auv }),
            "[A-Za-z0-9_.-]{1,64}".prop_map(|n| Topic::Alive {
                node: NodeName::new(n).unwrap()
            }),
            "[A-Za-z0-9_.-]{1,64}".prop_map(|n| Topic::Log {
                node: NodeName::new(n).unwrap()
            }),
        ]
    }

    fn pattern() -> impl Strategy<Value = Pattern> {
        prop_oneof![
            Just(Pattern::AllNav),
            Just(Pattern::AllContacts),
            Just(Pattern::AllReports),
            Just(Pattern::AllLinkReports),
            Just(Pattern::AllSummaries),
            Just(Pattern::AllPlans),
            Just(Pattern::AllAlive),
            Just(Pattern::AllReplicas),
            Just(Pattern::AllRejoins),
            Just(Pattern::Everything),
            (0u32..4).prop_map(|to| Pattern::LinkReportsTo { to }),
            (0u32..4).prop_map(|from| Pattern::LinkReportsFrom { from }),
            (0u32..4).prop_map(|to| Pattern::ModemReportsTo { to }),
            Just(Pattern::AllModemStats),
        ]
    }

    /// Zenoh's chunk matching for the two wildcards auvnet uses: `*` is one chunk, `**`
    /// any number of them.
    fn glob(pattern: &[&str], key: &[&str]) -> bool {
        match (pattern.first(), key.first()) {
            (None, None) => true,
            (Some(&"**"), _) => {
                glob(&pattern[1..], key) || (!key.is_empty() && glob(pattern, &key[1..]))
            }
            (Some(&"*"), Some(_)) => glob(&pattern[1..], &key[1..]),
            (Some(p), Some(k)) => p == k && glob(&pattern[1..], &key[1..]),
            _ => false,
        }
    }

    proptest! {
        #[test]
        fn keys_round_trip(topic in topic(), run in "[A-Za-z0-9_.-]{1,64}") {
            let run = RunId::new(run).unwrap();
            let key = topic.key(&run);
            prop_assert_eq!(Topic::parse(&key), Ok((run, topic)));
        }

        #[test]
        fn patterns_match_what_they_say(topic in topic(), pattern in pattern(), small in 0u32..4) {
            // Small ids too, so that the per-link patterns do match now and then.
            let topic = match topic {
                Topic::LinkReport { from, .. } => Topic::LinkReport { from: from % 4, to: small },
                other => other,
            };
            let run = run();
            let expr = pattern.key_expr(&run);
            let key = topic.key(&run);
            let expr: Vec<&str> = expr.split('/').collect();
            let key: Vec<&str> = key.split('/').collect();
            prop_assert_eq!(glob(&expr, &key), pattern.matches(&topic));
        }

        #[test]
        fn parse_never_panics(key in "[a-z0-9/*$#?.-]{0,40}") {
            let _ = Topic::parse(&key);
            let _ = Topic::parse(&format!("auvnet/r/{key}"));
        }
    }
}
