//! The water between the emulated modems: a `Medium` decides, for each transmission, when
//! and how well every other modem hears it, or why it does not. `LinkMedium` is the
//! scenario's link model (auvnet-science `link`: range, drop, Thorp loss and frame error,
//! delay, half duplex, collisions), decided one transmission at a time and seeded, so that
//! the same seed and the same sequence of transmissions give the same fates. `Positions`
//! is where the vehicles are, updated by whoever knows (the running fleet, or the
//! scenario's start positions).

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use auvnet_science::link::{link_draws, windows_overlap, LinkConfig, PathBlock};
use auvnet_science::scenario::Scenario;
use auvnet_science::{ConfigError, Vec2};
use serde::Serialize;

/// Where each modem is, by modem index; shared between the emulator and whoever updates it.
#[derive(Debug, Clone, Default)]
pub struct Positions(Arc<RwLock<Vec<Vec2>>>);

impl Positions {
    pub fn new(positions: Vec<Vec2>) -> Self {
        Self(Arc::new(RwLock::new(positions)))
    }

    /// The scenario's AUVs at their start positions.
    pub fn from_scenario(scenario: &Scenario) -> Self {
        Self::new(scenario.auvs.iter().map(|a| a.start()).collect())
    }

    /// Moves modem `index`; an index beyond the table grows it (new modems at the origin).
    pub fn set(&self, index: usize, position: Vec2) {
        let mut table = self.0.write().unwrap_or_else(|e| e.into_inner());
        if table.len() <= index {
            table.resize(index + 1, Vec2::zeros());
        }
        table[index] = position;
    }

    pub fn snapshot(&self) -> Vec<Vec2> {
        self.0.read().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// Data, or a modem's automatic acknowledgement of data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum TransmissionKind {
    Data,
    Ack,
}

/// One modem starting to transmit.
#[derive(Debug, Clone, PartialEq)]
pub struct Transmission {
    /// Modem index of the sender.
    pub from: usize,
    /// Modem index of the addressee; `None` for a broadcast.
    pub to: Option<usize>,
    pub bytes: u64,
    /// Emulator seconds.
    pub start_s: f64,
    pub kind: TransmissionKind,
}

/// How a reception sounded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ChannelQuality {
    pub range_m: f64,
    pub propagation_s: f64,
    pub duration_s: f64,
    /// dB re 1 uPa; `None` without an acoustic layer.
    pub received_level_db: Option<f64>,
    pub snr_db: Option<f64>,
}

/// Why a modem did not get a transmission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum LossReason {
    /// Longer than the link's `max_msg_length`: never sent.
    TooLong,
    /// Sooner than the link's `min_msg_interval` after the sender's last: never sent.
    TooSoon,
    TooFar,
    /// The link's drop percentage.
    Dropped,
    /// Heard, and not decoded (the SNR's frame error rate).
    FrameError,
    /// Overlapped another reception at the receiver, or the receiver's own transmission.
    Collided,
}

impl LossReason {
    pub const ALL: [LossReason; 6] = [
        LossReason::TooLong,
        LossReason::TooSoon,
        LossReason::TooFar,
        LossReason::Dropped,
        LossReason::FrameError,
        LossReason::Collided,
    ];

    /// The receiving modem noticed a signal it could not decode.
    pub fn heard(self) -> bool {
        matches!(self, LossReason::FrameError | LossReason::Collided)
    }

    pub fn name(self) -> &'static str {
        match self {
            LossReason::TooLong => "too_long",
            LossReason::TooSoon => "too_soon",
            LossReason::TooFar => "too_far",
            LossReason::Dropped => "dropped",
            LossReason::FrameError => "frame_error",
            LossReason::Collided => "collided",
        }
    }
}

/// The fate of one transmission at one receiver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Outcome {
    /// Heard from `start_s` to `end_s` (emulator seconds), unless `Medium::settle` says
    /// otherwise at `end_s`.
    Arrives {
        start_s: f64,
        end_s: f64,
        quality: ChannelQuality,
    },
    /// Lost; a receiver that `heard` it knows at `at_s`.
    Lost {
        reason: LossReason,
        at_s: f64,
        quality: Option<ChannelQuality>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reception {
    /// The medium's name for this reception, for `settle`.
    pub id: u64,
    pub from: usize,
    pub to: usize,
    pub outcome: Outcome,
}

/// What a medium decided about one transmission.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// How long the sender is on the air.
    pub airtime_s: f64,
    /// One per other modem.
    pub receptions: Vec<Reception>,
}

/// The water. `transmit` is called when a modem starts a transmission, with every modem's
/// position; `settle` when a reception that `transmit` let through ends, before the
/// receiving modem is told, so that transmissions which began later can still spoil it.
pub trait Medium: Send {
    fn transmit(&mut self, tx: &Transmission, positions: &[Vec2]) -> Decision;
    fn settle(&mut self, reception: &Reception) -> Option<LossReason>;
}

/// Every transmission reaches every modem `delay_s` after it starts, with no airtime: for
/// benchmarks and protocol tests.
#[derive(Debug, Clone, Default)]
pub struct PerfectMedium {
    pub delay_s: f64,
    next_id: u64,
}

impl PerfectMedium {
    pub fn new(delay_s: f64) -> Self {
        Self {
            delay_s: delay_s.max(0.0),
            next_id: 0,
        }
    }
}

impl Medium for PerfectMedium {
    fn transmit(&mut self, tx: &Transmission, positions: &[Vec2]) -> Decision {
        let receptions = (0..positions.len())
            .filter(|&to| to != tx.from)
            .map(|to| {
                self.next_id += 1;
                Reception {
                    id: self.next_id,
                    from: tx.from,
                    to,
                    outcome: Outcome::Arrives {
                        start_s: tx.start_s + self.delay_s,
                        end_s: tx.start_s + self.delay_s,
                        quality: ChannelQuality {
                            range_m: (positions[tx.from] - positions[to]).norm(),
                            propagation_s: self.delay_s,
                            duration_s: 0.0,
                            received_level_db: None,
                            snr_db: None,
                        },
                    },
                }
            })
            .collect();
        Decision {
            airtime_s: 0.0,
            receptions,
        }
    }

    fn settle(&mut self, _reception: &Reception) -> Option<LossReason> {
        None
    }
}

/// The stream keys of acknowledgements, apart from those of data (a sender's count).
const ACK_KEY: u64 = 1 << 62;
/// Transmissions that ended this long ago can no longer overlap anything new.
const ON_AIR_HORIZON_S: f64 = 600.0;

#[derive(Debug, Clone, Copy)]
struct OnAir {
    from: usize,
    start_s: f64,
    duration_s: f64,
    position: Vec2,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    window: (f64, f64),
    receiver: Vec2,
    from: usize,
    to: usize,
}

/// The scenario's link model, one transmission at a time. The random draws of the k-th
/// data transmission of a sender (k = 1, 2, ...) on each link are those `LinkModel::scan`
/// uses for scan k: a fleet that sends one report per scan in order meets the drops and
/// frame errors of the in-process run. Acknowledgements are transmissions like any other
/// (range, drop, frame error, collisions) but skip the sender's length and interval rules.
#[derive(Debug, Clone)]
pub struct LinkMedium {
    config: LinkConfig,
    seed: u64,
    data_sent: Vec<u64>,
    acks_sent: Vec<u64>,
    last_sent_s: Vec<Option<f64>>,
    on_air: Vec<OnAir>,
    pending: HashMap<u64, Pending>,
    next_id: u64,
}

impl LinkMedium {
    pub fn new(config: LinkConfig, fleet: usize, seed: u64) -> Result<Self, ConfigError> {
        config.validate(fleet)?;
        Ok(Self {
            config,
            seed,
            data_sent: vec![0; fleet],
            acks_sent: vec![0; fleet],
            last_sent_s: vec![None; fleet],
            on_air: Vec::new(),
            pending: HashMap::new(),
            next_id: 0,
        })
    }

    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    fn airtime_s(&self, bytes: u64) -> f64 {
        self.config
            .acoustic
            .as_ref()
            .map_or(0.0, |a| a.transmit_time_s(bytes))
    }

    fn quality(&self, range_m: f64, duration_s: f64) -> ChannelQuality {
        let acoustic = self.config.acoustic.as_ref();
        ChannelQuality {
            range_m,
            propagation_s: acoustic.map_or(0.0, |a| range_m / a.sound_speed_mps),
            duration_s,
            received_level_db: acoustic.map(|a| a.source_level_db - a.path_loss_db(range_m)),
            snr_db: acoustic.map(|a| a.snr_db(range_m)),
        }
    }

    fn window(&self, start_s: f64, duration_s: f64, range_m: f64) -> (f64, f64) {
        match &self.config.acoustic {
            Some(a) => a.arrival_window(start_s, duration_s, range_m),
            None => (start_s, start_s + duration_s),
        }
    }
}

impl Medium for LinkMedium {
    fn transmit(&mut self, tx: &Transmission, positions: &[Vec2]) -> Decision {
        // Every modem the positions name takes part, whatever fleet the medium was made for.
        let fleet = positions.len().max(tx.from + 1).max(self.data_sent.len());
        for list in [&mut self.data_sent, &mut self.acks_sent] {
            list.resize(fleet, 0);
        }
        self.last_sent_s.resize(fleet, None);
        let from = tx.from;
        let position = |i: usize| positions.get(i).copied().unwrap_or_else(Vec2::zeros);
        let airtime_s = self.airtime_s(tx.bytes);
        let key = match tx.kind {
            TransmissionKind::Data => {
                self.data_sent[from] += 1;
                self.data_sent[from]
            }
            TransmissionKind::Ack => {
                self.acks_sent[from] += 1;
                ACK_KEY | self.acks_sent[from]
            }
        };
        let gate = match tx.kind {
            TransmissionKind::Data => {
                let since = self.last_sent_s[from].map(|last| tx.start_s - last);
                self.config.sender_gate(tx.bytes, since)
            }
            TransmissionKind::Ack => None,
        };
        let mut receptions = Vec::with_capacity(fleet.saturating_sub(1));
        if gate.is_none() {
            if tx.kind == TransmissionKind::Data {
                self.last_sent_s[from] = Some(tx.start_s);
            }
            self.on_air
                .retain(|o| o.start_s + o.duration_s + ON_AIR_HORIZON_S >= tx.start_s);
            self.on_air.push(OnAir {
                from,
                start_s: tx.start_s,
                duration_s: airtime_s,
                position: position(from),
            });
        }
        for to in (0..fleet).filter(|&to| to != from) {
            self.next_id += 1;
            let id = self.next_id;
            let range_m = (position(from) - position(to)).norm();
            let quality = self.quality(range_m, airtime_s);
            let window = self.window(tx.start_s, airtime_s, range_m);
            // Both draws always, so that one rule's outcome never shifts another's draws.
            let (u_drop, u_fer) = link_draws(self.seed, key, from as u32, to as u32);
            let outcome = if let Some(reason) = gate {
                let reason = match reason {
                    auvnet_science::link::BlockReason::TooLong => LossReason::TooLong,
                    _ => LossReason::TooSoon,
                };
                Outcome::Lost {
                    reason,
                    at_s: tx.start_s,
                    quality: None,
                }
            } else {
                match self
                    .config
                    .path_rule(from as u32, to as u32, range_m, u_drop, u_fer)
                {
                    Some(block) => Outcome::Lost {
                        reason: match block {
                            PathBlock::TooFar => LossReason::TooFar,
                            PathBlock::Dropped => LossReason::Dropped,
                            PathBlock::FrameError => LossReason::FrameError,
                        },
                        at_s: window.1,
                        quality: Some(quality),
                    },
                    None => {
                        self.pending.insert(
                            id,
                            Pending {
                                window,
                                receiver: position(to),
                                from,
                                to,
                            },
                        );
                        Outcome::Arrives {
                            start_s: window.0,
                            end_s: window.1,
                            quality,
                        }
                    }
                }
            };
            receptions.push(Reception {
                id,
                from,
                to,
                outcome,
            });
        }
        Decision {
            airtime_s,
            receptions,
        }
    }

    fn settle(&mut self, reception: &Reception) -> Option<LossReason> {
        let pending = self.pending.remove(&reception.id)?;
        let acoustic = self.config.acoustic.as_ref()?;
        let collided = self.on_air.iter().any(|o| {
            if o.from == pending.from {
                false
            } else if o.from == pending.to {
                acoustic.half_duplex
                    && windows_overlap(pending.window, (o.start_s, o.start_s + o.duration_s))
            } else {
                let range = (o.position - pending.receiver).norm();
                windows_overlap(
                    pending.window,
                    acoustic.arrival_window(o.start_s, o.duration_s, range),
                )
            }
        });
        collided.then_some(LossReason::Collided)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::link::{AcousticLink, LinkModel, Transmission as ScanTransmission};

    fn p(x: f64) -> Vec2 {
        Vec2::new(x, 0.0)
    }

    fn data(from: usize, bytes: u64, start_s: f64) -> Transmission {
        Transmission {
            from,
            to: None,
            bytes,
            start_s,
            kind: TransmissionKind::Data,
        }
    }

    fn sonar() -> LinkConfig {
        LinkConfig {
            acoustic: Some(AcousticLink::default()),
            ..LinkConfig::default()
        }
    }

    fn arrives(outcome: &Outcome) -> Option<(f64, f64)> {
        match outcome {
            Outcome::Arrives { start_s, end_s, .. } => Some((*start_s, *end_s)),
            Outcome::Lost { .. } => None,
        }
    }

    #[test]
    fn delay_is_propagation_plus_airtime() {
        let mut m = LinkMedium::new(sonar(), 2, 1).unwrap();
        let d = m.transmit(&data(0, 64, 10.0), &[p(0.0), p(1500.0)]);
        let airtime = 64.0 * 8.0 / 5000.0;
        assert_eq!(d.airtime_s, airtime);
        assert_eq!(d.receptions.len(), 1);
        let (start, end) = arrives(&d.receptions[0].outcome).unwrap();
        assert!((start - 11.0).abs() < 1e-12 && (end - 11.0 - airtime).abs() < 1e-12);
        assert_eq!(m.settle(&d.receptions[0]), None);
    }

    #[test]
    fn a_later_transmission_collides_at_settle() {
        // 0 and 1 are 1500 m either side of 2; 1 starts 0.05 s after 0, inside 0's reception.
        let at = [p(0.0), p(3000.0), p(1500.0)];
        let mut m = LinkMedium::new(sonar(), 3, 1).unwrap();
        let first = m.transmit(&data(0, 100, 0.0), &at);
        let second = m.transmit(&data(1, 100, 0.05), &at);
        let at_2 = |d: &Decision| *d.receptions.iter().find(|r| r.to == 2).unwrap();
        assert_eq!(m.settle(&at_2(&first)), Some(LossReason::Collided));
        assert_eq!(m.settle(&at_2(&second)), Some(LossReason::Collided));
        // 1 hears 0 at 2 s, after its own 0.16 s transmission: no collision there.
        let at_1 = *first.receptions.iter().find(|r| r.to == 1).unwrap();
        assert_eq!(m.settle(&at_1), None);
    }

    #[test]
    fn half_duplex_spoils_a_reception_during_the_own_transmission() {
        let at = [p(0.0), p(150.0)];
        for half_duplex in [true, false] {
            let mut config = sonar();
            config.acoustic.as_mut().unwrap().half_duplex = half_duplex;
            let mut m = LinkMedium::new(config, 2, 1).unwrap();
            let a = m.transmit(&data(0, 100, 0.0), &at);
            m.transmit(&data(1, 100, 0.0), &at);
            let expected = half_duplex.then_some(LossReason::Collided);
            assert_eq!(m.settle(&a.receptions[0]), expected);
        }
    }

    #[test]
    fn the_kth_transmission_meets_the_drops_of_scan_k() {
        let config = LinkConfig {
            drop_percentage: 40.0,
            ..LinkConfig::default()
        };
        let at = [p(0.0), p(100.0), p(200.0)];
        let mut model = LinkModel::new(config.clone(), 3, 9, 10.0).unwrap();
        let mut medium = LinkMedium::new(config, 3, 9).unwrap();
        let (mut delivered, mut total) = (0, 0);
        for scan in 1..=200u64 {
            let tx: Vec<_> = (0..3u32)
                .map(|from| ScanTransmission {
                    from,
                    bytes: 20,
                    position: at[from as usize],
                })
                .collect();
            let decided = model.scan(scan, &tx, &at);
            for from in 0..3 {
                let d = medium.transmit(&data(from, 20, scan as f64 * 10.0), &at);
                for r in &d.receptions {
                    let expected = decided
                        .iter()
                        .find(|x| (x.from, x.to) == (from as u32, r.to as u32))
                        .unwrap();
                    assert_eq!(
                        arrives(&r.outcome).is_some(),
                        expected.fate.is_delivered(),
                        "scan {scan} {from}->{}",
                        r.to
                    );
                    delivered += usize::from(arrives(&r.outcome).is_some());
                    total += 1;
                }
            }
        }
        let fraction = delivered as f64 / total as f64;
        assert!((fraction - 0.6).abs() < 0.05, "{fraction}");
    }

    #[test]
    fn range_length_and_interval_rules() {
        let config = LinkConfig {
            comms_range: Some(1000.0),
            max_msg_length: Some(64),
            min_msg_interval: 5.0,
            ..LinkConfig::default()
        };
        let mut m = LinkMedium::new(config, 3, 2).unwrap();
        let at = [p(0.0), p(500.0), p(2000.0)];
        let reasons = |d: &Decision| -> Vec<Option<LossReason>> {
            d.receptions
                .iter()
                .map(|r| match r.outcome {
                    Outcome::Lost { reason, .. } => Some(reason),
                    Outcome::Arrives { .. } => None,
                })
                .collect()
        };
        let d = m.transmit(&data(0, 64, 0.0), &at);
        assert_eq!(reasons(&d), [None, Some(LossReason::TooFar)]);
        let d = m.transmit(&data(0, 64, 1.0), &at);
        assert_eq!(reasons(&d), [Some(LossReason::TooSoon); 2]);
        let d = m.transmit(&data(0, 65, 10.0), &at);
        assert_eq!(reasons(&d), [Some(LossReason::TooLong); 2]);
        // An acknowledgement skips the sender's rules.
        let ack = Transmission {
            kind: TransmissionKind::Ack,
            ..data(0, 2, 10.5)
        };
        assert_eq!(reasons(&m.transmit(&ack, &at))[0], None);
    }

    #[test]
    fn same_seed_same_fates() {
        let config = LinkConfig {
            drop_percentage: 50.0,
            ..sonar()
        };
        let run = |seed| {
            let mut m = LinkMedium::new(config.clone(), 2, seed).unwrap();
            (0..100)
                .map(|k| {
                    let d = m.transmit(&data(0, 20, f64::from(k) * 5.0), &[p(0.0), p(900.0)]);
                    arrives(&d.receptions[0].outcome).is_some()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }

    #[test]
    fn positions_are_shared_and_grow() {
        let positions = Positions::new(vec![p(1.0)]);
        let other = positions.clone();
        other.set(2, p(5.0));
        assert_eq!(positions.snapshot(), vec![p(1.0), Vec2::zeros(), p(5.0)]);
    }
}
