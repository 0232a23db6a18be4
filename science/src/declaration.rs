//! When the fleet declares the target present: the rule shared by every report, a scenario
//! setting (`[declaration]`), judged on every replica's presence series.
//!
//! - `first`: the paper's rule (SPEC section 3), the first scan at which any replica's
//!   presence is above the threshold;
//! - `sustained`: the first scan at which a replica's presence has been above the threshold
//!   for `scans` (M) consecutive scans, that scan included;
//! - `quorum`: the first scan at which at least `replicas` (K) replicas are each above the
//!   threshold, for `scans` consecutive scans (1 by default).
//!
//! All three are one rule, "K replicas above the threshold for M scans", with `first` the
//! case K = M = 1 and `sustained` the case K = 1. The declaring replica is the lowest id
//! among those that make the declaration.

use serde::{Deserialize, Serialize};

use crate::config::{probability, ConfigError};

/// The paper's declaration threshold (SPEC section 3): q > 0.5.
pub const PAPER_DECLARATION_THRESHOLD: f64 = 0.5;

/// Which rule declares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    First,
    Sustained,
    Quorum,
}

impl Rule {
    pub fn name(self) -> &'static str {
        match self {
            Rule::First => "first",
            Rule::Sustained => "sustained",
            Rule::Quorum => "quorum",
        }
    }
}

/// The declaration rule of a scenario. A field left out takes the default's value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeclarationConfig {
    pub rule: Rule,
    /// Presence must be strictly above this.
    pub threshold: f64,
    /// M: consecutive scans above the threshold (`sustained`, `quorum`).
    pub scans: u64,
    /// K: replicas above the threshold at the same scans (`quorum`).
    pub replicas: usize,
}

impl Default for DeclarationConfig {
    /// Sustained: one replica above 0.9 for 3 consecutive scans. Chosen from target-absent
    /// twins (README, "Declaration rules, false declarations and paired statistics"): on
    /// the default scenario (60 seeds) and under 60% loss (40 seeds), for C-NET, CM-NET and
    /// NC-NET, no twin declared under it, while the cognitive networks declared every
    /// present target on the target, 2-3 scans later than the paper's rule at 0.9 (which
    /// 3-7% of the twins trip, and 35-40% at 0.5).
    fn default() -> Self {
        Self {
            rule: Rule::Sustained,
            threshold: 0.9,
            scans: 3,
            replicas: 1,
        }
    }
}

impl DeclarationConfig {
    /// The paper's rule: the first scan with q > 0.5.
    pub const fn paper() -> Self {
        Self {
            rule: Rule::First,
            threshold: PAPER_DECLARATION_THRESHOLD,
            scans: 1,
            replicas: 1,
        }
    }
}

/// A declaration: the scan and the replica that made it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Declaration {
    pub scan: u64,
    pub by: u32,
}

impl DeclarationConfig {
    /// Checks the settings for a fleet of `fleet` AUVs in a run of `run_scans` scans; errors
    /// name `declaration.<field>`. A rule no run could meet is refused: a presence is at
    /// most 1 and must be above the threshold, so a threshold of 1 is never passed, and a
    /// run of `scans` consecutive scans cannot fit in a shorter run.
    pub fn validate(&self, fleet: usize, run_scans: u64) -> Result<(), ConfigError> {
        let within = |e: ConfigError| e.within("declaration");
        probability("threshold", self.threshold).map_err(within)?;
        if self.threshold >= 1.0 {
            return Err(within(ConfigError::new(
                "threshold",
                format!(
                    "must be below 1 (a presence is at most 1 and must be above the threshold), got {}",
                    self.threshold
                ),
            )));
        }
        if self.scans == 0 {
            return Err(within(ConfigError::new("scans", "must be at least 1")));
        }
        // "first" reads no run of scans (the match below says what it takes instead).
        if self.rule != Rule::First && self.scans > run_scans {
            return Err(within(ConfigError::new(
                "scans",
                format!(
                    "{} consecutive scans cannot be met in a run of {run_scans} scans",
                    self.scans
                ),
            )));
        }
        if self.replicas == 0 {
            return Err(within(ConfigError::new("replicas", "must be at least 1")));
        }
        match self.rule {
            Rule::First if self.scans != 1 || self.replicas != 1 => Err(within(ConfigError::new(
                "rule",
                format!(
                    "\"first\" takes scans = 1 and replicas = 1, got {} and {} (set declaration.scans=1, or use \"sustained\" or \"quorum\")",
                    self.scans, self.replicas
                ),
            ))),
            Rule::Sustained if self.replicas != 1 => Err(within(ConfigError::new(
                "replicas",
                "\"sustained\" is one replica's; use \"quorum\" for several",
            ))),
            Rule::Quorum if self.replicas > fleet => Err(within(ConfigError::new(
                "replicas",
                format!(
                    "a quorum of {} in a fleet of {fleet} can never be met",
                    self.replicas
                ),
            ))),
            _ => Ok(()),
        }
    }

    /// The same rule at another threshold.
    pub fn at(&self, threshold: f64) -> Self {
        Self { threshold, ..*self }
    }

    /// A short name for tables and files: `first`, `sustained:3`, `quorum:2` or
    /// `quorum:2x3` (K replicas for M scans).
    pub fn label(&self) -> String {
        match self.rule {
            Rule::First => "first".to_string(),
            Rule::Sustained => format!("sustained:{}", self.scans),
            Rule::Quorum if self.scans == 1 => format!("quorum:{}", self.replicas),
            Rule::Quorum => format!("quorum:{}x{}", self.replicas, self.scans),
        }
    }

    /// [`DeclarationConfig::label`] with the threshold: `sustained:3@0.9`.
    pub fn label_at(&self) -> String {
        format!("{}@{}", self.label(), self.threshold)
    }

    /// Parses [`DeclarationConfig::label`]'s form, at `threshold` unless the text gives its
    /// own (`sustained:3@0.9`).
    pub fn parse(text: &str, threshold: f64) -> Result<Self, String> {
        let number = |s: &str| -> Result<u64, String> {
            s.parse::<u64>()
                .map_err(|_| format!("{text:?}: {s:?} is not a whole number"))
        };
        let (text_rule, threshold) = match text.split_once('@') {
            Some((rule, t)) => match t.parse::<f64>() {
                Ok(t) if (0.0..1.0).contains(&t) => (rule, t),
                _ => return Err(format!("{text:?}: {t:?} is not a threshold in [0, 1)")),
            },
            None => (text, threshold),
        };
        let (name, params) = text_rule.split_once(':').unwrap_or((text_rule, ""));
        let config = match (name, params) {
            ("first", "") => Self::paper().at(threshold),
            ("sustained", m) if !m.is_empty() => Self {
                rule: Rule::Sustained,
                threshold,
                scans: number(m)?,
                replicas: 1,
            },
            ("quorum", k) if !k.is_empty() => {
                let (k, m) = k.split_once('x').unwrap_or((k, "1"));
                Self {
                    rule: Rule::Quorum,
                    threshold,
                    scans: number(m)?,
                    replicas: usize::try_from(number(k)?).map_err(|e| e.to_string())?,
                }
            }
            _ => {
                return Err(format!(
                    "{text:?}: expected first, sustained:M, quorum:K or quorum:KxM"
                ))
            }
        };
        Ok(config)
    }

    /// The declaration over `scans`, each a scan number and the presence of every replica
    /// that reported it, `(auv, presence)`, in scan order. A replica missing from a scan
    /// (a dead node) breaks its run of scans above the threshold.
    pub fn declare<'a, I>(&self, scans: I) -> Option<Declaration>
    where
        I: IntoIterator<Item = (u64, &'a [(u32, f64)])>,
    {
        let mut declarer = Declarer::new(*self);
        scans
            .into_iter()
            .find_map(|(scan, replicas)| declarer.push(scan, replicas))
    }
}

/// [`DeclarationConfig::declare`] one scan at a time, for a run watched while it runs: the
/// rule is causal, so the declaration so far is the first [`Declarer::push`] that returns
/// one.
#[derive(Debug, Clone)]
pub struct Declarer {
    config: DeclarationConfig,
    /// Per replica: the last scan it reported and how many consecutive scans up to it it
    /// has been above the threshold.
    runs: std::collections::BTreeMap<u32, (u64, u64)>,
    declared: Option<Declaration>,
}

impl Declarer {
    pub fn new(config: DeclarationConfig) -> Self {
        Self {
            config,
            runs: Default::default(),
            declared: None,
        }
    }

    /// The next scan, after the earlier ones in scan order: the declaration if the rule is
    /// met at this scan for the first time.
    pub fn push(&mut self, scan: u64, replicas: &[(u32, f64)]) -> Option<Declaration> {
        if self.declared.is_some() {
            return None;
        }
        for &(auv, q) in replicas {
            let entry = self.runs.entry(auv).or_insert((0, 0));
            let consecutive = if entry.0 + 1 == scan { entry.1 } else { 0 };
            *entry = (
                scan,
                if q > self.config.threshold {
                    consecutive + 1
                } else {
                    0
                },
            );
        }
        let mut holding = replicas
            .iter()
            .filter(|(auv, _)| {
                self.runs
                    .get(auv)
                    .is_some_and(|&(at, n)| at == scan && n >= self.config.scans)
            })
            .map(|&(auv, _)| auv);
        let by = holding.next()?;
        if 1 + holding.count() >= self.config.replicas {
            self.declared = Some(Declaration { scan, by });
        }
        self.declared
    }

    /// The declaration so far.
    pub fn declared(&self) -> Option<Declaration> {
        self.declared
    }
}

/// The first scan whose presence probability is strictly above `threshold`, or `None` when
/// no scan is (the paper's rule on one replica). `presence` yields `(scan, presence
/// probability)` in scan order.
pub fn declaration_scan<I>(presence: I, threshold: f64) -> Option<u64>
where
    I: IntoIterator<Item = (u64, f64)>,
{
    presence
        .into_iter()
        .find(|&(_, q)| q > threshold)
        .map(|(scan, _)| scan)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_scan_strictly_above_threshold() {
        let series = [(1, 0.5), (2, 0.3), (3, 0.5), (4, 0.51), (5, 0.9)];
        assert_eq!(declaration_scan(series, 0.5), Some(4));
        assert_eq!(declaration_scan(series, 0.95), None);
        assert_eq!(declaration_scan(series, 0.0), Some(1));
        assert_eq!(declaration_scan(std::iter::empty(), 0.5), None);
    }

    /// Hand-made series of two replicas, one scan per row.
    fn fleet() -> Vec<(u64, Vec<(u32, f64)>)> {
        let a = [0.2, 0.95, 0.3, 0.95, 0.95, 0.95, 0.4, 0.95, 0.95, 0.95];
        let b = [0.2, 0.3, 0.3, 0.3, 0.95, 0.3, 0.95, 0.95, 0.95, 0.95];
        (0..10)
            .map(|i| (i as u64 + 1, vec![(0, a[i]), (1, b[i])]))
            .collect()
    }

    fn declare(config: DeclarationConfig, rows: &[(u64, Vec<(u32, f64)>)]) -> Option<Declaration> {
        config.declare(rows.iter().map(|(k, v)| (*k, v.as_slice())))
    }

    #[test]
    fn each_rule_on_hand_made_series() {
        let rows = fleet();
        let rule = |text: &str| DeclarationConfig::parse(text, 0.9).unwrap();
        assert_eq!(
            declare(rule("first"), &rows),
            Some(Declaration { scan: 2, by: 0 })
        );
        // A's first run of three is scans 4-6.
        assert_eq!(
            declare(rule("sustained:3"), &rows),
            Some(Declaration { scan: 6, by: 0 })
        );
        // A never holds four in a row; B does at 7-10.
        assert_eq!(
            declare(rule("sustained:4"), &rows),
            Some(Declaration { scan: 10, by: 1 })
        );
        // Both above at scan 5, alone at 7 for B.
        assert_eq!(
            declare(rule("quorum:2"), &rows),
            Some(Declaration { scan: 5, by: 0 })
        );
        // Both above for two scans in a row: 8 and 9.
        assert_eq!(
            declare(rule("quorum:2x2"), &rows),
            Some(Declaration { scan: 9, by: 0 })
        );
        assert_eq!(declare(rule("sustained:11"), &rows), None);
        assert_eq!(declare(rule("first").at(0.99), &rows), None);
        // A quorum of one for two scans is sustained:2, first held by A at 5 (4 and 5).
        assert_eq!(
            declare(rule("quorum:1x2"), &rows),
            Some(Declaration { scan: 5, by: 0 })
        );
    }

    /// A replica missing from a scan breaks its run; a scan missing from the series breaks
    /// every run.
    #[test]
    fn gaps_break_a_run_of_scans() {
        let rule = DeclarationConfig::parse("sustained:2", 0.5).unwrap();
        let rows: Vec<(u64, Vec<(u32, f64)>)> = vec![
            (1, vec![(0, 0.9)]),
            (2, vec![(1, 0.9)]),
            (4, vec![(0, 0.9), (1, 0.9)]),
            (5, vec![(0, 0.9), (1, 0.1)]),
        ];
        assert_eq!(declare(rule, &rows), Some(Declaration { scan: 5, by: 0 }));
    }

    #[test]
    fn bad_settings_name_their_field() {
        let bad = |config: DeclarationConfig| config.validate(2, 10).unwrap_err().to_string();
        let base = DeclarationConfig::paper();
        // Rules no run can meet: a threshold a presence never passes, and more consecutive
        // scans than the run has.
        let never = bad(DeclarationConfig {
            threshold: 1.0,
            ..base
        });
        assert!(
            never.starts_with("declaration.threshold: must be below 1"),
            "{never}"
        );
        let long = bad(DeclarationConfig {
            rule: Rule::Sustained,
            scans: 11,
            ..base
        });
        assert!(
            long.starts_with(
                "declaration.scans: 11 consecutive scans cannot be met in a run of 10"
            ),
            "{long}"
        );
        // "first" reads no run of scans: its own rule is what it is told, whatever the run.
        let first = bad(DeclarationConfig {
            rule: Rule::First,
            scans: 11,
            ..base
        });
        assert!(
            first.starts_with("declaration.rule: \"first\" takes scans = 1"),
            "{first}"
        );
        let fits = DeclarationConfig {
            rule: Rule::Sustained,
            scans: 10,
            threshold: 0.999,
            ..base
        };
        assert_eq!(fits.validate(2, 10), Ok(()));
        assert!(bad(DeclarationConfig {
            threshold: 1.5,
            ..base
        })
        .starts_with("declaration.threshold"));
        assert!(bad(DeclarationConfig { scans: 3, ..base }).starts_with("declaration.rule"));
        assert!(bad(DeclarationConfig {
            rule: Rule::Quorum,
            replicas: 3,
            ..base
        })
        .starts_with("declaration.replicas: a quorum of 3 in a fleet of 2"));
        assert!(bad(DeclarationConfig {
            rule: Rule::Sustained,
            scans: 0,
            ..base
        })
        .starts_with("declaration.scans"));
        assert!(DeclarationConfig::parse("quorum", 0.5).is_err());
        assert!(DeclarationConfig::parse("sustained:x", 0.5).is_err());
        assert_eq!(
            DeclarationConfig::parse("quorum:2x3", 0.5).unwrap().label(),
            "quorum:2x3"
        );
        let at = DeclarationConfig::parse("sustained:3@0.9", 0.5).unwrap();
        assert_eq!(
            (at.threshold, at.label_at()),
            (0.9, "sustained:3@0.9".to_string())
        );
        assert!(DeclarationConfig::parse("first@1.5", 0.5).is_err());
    }
}
