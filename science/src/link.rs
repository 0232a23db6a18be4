//! The link model between AUVs: which contact report reaches which AUV, how long after the
//! ping, and if not, why. uFldNodeComms-style range, drop, length and rate rules, with an
//! optional acoustic layer (propagation and transmission time, Thorp path loss to frame
//! error, half duplex, TDMA collisions), and the per-link counts of every delivery and
//! block. Pure and seeded, so the in-process engine and the channel node, fed the same
//! reports, decide the same fates.

use std::collections::BTreeMap;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{finite, non_negative, positive, probability, ConfigError};
use crate::geometry::Vec2;
use crate::rng::{stream, Purpose};

/// uFldNodeComms-style link settings (names as MOOS-IvP's uFldNodeComms), plus an optional
/// acoustic layer. Per-AUV lists are indexed by AUV id; a missing entry means 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// Metres; absent means unlimited.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub comms_range: Option<f64>,
    /// Metres. Inside it a message skips the range, drop and frame-error checks.
    pub critical_range: f64,
    /// Percent of messages lost per link, 0 to 100.
    pub drop_percentage: f64,
    /// Bytes; absent means unlimited.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_msg_length: Option<u64>,
    /// Seconds a sender must wait after its previous sent message.
    pub min_msg_interval: f64,
    /// The sender's range multiplier, in (0, 1].
    pub stealth: Vec<f64>,
    /// The receiver's range multiplier, > 0.
    pub earange: Vec<f64>,
    /// Seconds after the ping by which a report must arrive to be fused in its own scan;
    /// absent means the scan period.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub update_deadline_s: Option<f64>,
    /// A report up to this many scans late is still fused (out-of-sequence processing).
    pub out_of_sequence_depth: u64,
    /// The size of a contact report on the link: a header and a size per contact. The
    /// defaults are those of the compact modem frame (`auvnet_msgs::compact`) on a region
    /// up to 16 km square; a test in the nodes crate checks that they agree.
    pub report_header_bits: u64,
    pub report_contact_bits: u64,
    /// What a report is on the link: `full` (every contact, sized by the two settings
    /// above) or `compact` (the bit-packed modem frame, quantised, at most `frame_bytes`
    /// long, contacts that do not fit cut), see [`crate::carrier`].
    pub encoding: Encoding,
    /// The modem's frame, bytes, with `encoding = "compact"`: 64 is an EvoLogics S2C
    /// `AT*SENDIM` instant message, 256 a WHOI Micro-Modem rate 2-5 frame.
    pub frame_bytes: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acoustic: Option<AcousticLink>,
}

/// How a contact report crosses the link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// Every contact at full precision: what the Zenoh wire carries.
    #[default]
    Full,
    /// The compact modem frame: what an acoustic modem carries.
    Compact,
}

/// The largest `frame_bytes`: more than any acoustic modem's frame.
pub const MAX_FRAME_BYTES: u64 = 4096;

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            comms_range: None,
            critical_range: 0.0,
            drop_percentage: 0.0,
            max_msg_length: None,
            min_msg_interval: 0.0,
            stealth: Vec::new(),
            earange: Vec::new(),
            update_deadline_s: None,
            out_of_sequence_depth: 3,
            report_header_bits: 62,
            report_contact_bits: 26,
            encoding: Encoding::Full,
            frame_bytes: 64,
            acoustic: None,
        }
    }
}

/// An acoustic modem channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AcousticLink {
    pub sound_speed_mps: f64,
    pub bit_rate_bps: f64,
    /// Carrier frequency, for Thorp absorption.
    pub frequency_khz: f64,
    /// k in the spreading loss k * 10 log10(d).
    pub spreading_exponent: f64,
    /// Modem source level, dB re 1 uPa at 1 m.
    pub source_level_db: f64,
    /// In-band noise level, dB.
    pub noise_level_db: f64,
    /// `[snr_db, frame_error_rate]` rows, strictly increasing in SNR; interpolated linearly
    /// and clamped at the ends.
    pub frame_error: Vec<[f64; 2]>,
    /// A modem cannot receive while it transmits.
    pub half_duplex: bool,
    /// Absent: every AUV transmits at the ping.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tdma: Option<Tdma>,
}

impl Default for AcousticLink {
    fn default() -> Self {
        Self {
            sound_speed_mps: 1500.0,
            bit_rate_bps: 5000.0,
            frequency_khz: 25.0,
            spreading_exponent: 1.5,
            source_level_db: 185.0,
            noise_level_db: 70.0,
            frame_error: vec![[0.0, 1.0], [5.0, 0.5], [10.0, 0.05], [15.0, 0.0]],
            half_duplex: true,
            tdma: None,
        }
    }
}

/// A TDMA schedule: AUV i transmits at the ping plus (i mod fleet) * (slot_s + guard_s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tdma {
    pub slot_s: f64,
    pub guard_s: f64,
}

impl LinkConfig {
    pub fn validate(&self, fleet: usize) -> Result<(), ConfigError> {
        self.validate_fields(fleet).map_err(|e| e.within("link"))
    }

    fn validate_fields(&self, fleet: usize) -> Result<(), ConfigError> {
        if fleet == 0 {
            return Err(ConfigError::new("fleet", "needs at least one AUV"));
        }
        if let Some(range) = self.comms_range {
            // Infinity is allowed: TOML can write `inf`, and it means what absence means.
            if range.is_nan() || range < 0.0 {
                return Err(ConfigError::new(
                    "comms_range",
                    format!("must be >= 0, got {range}"),
                ));
            }
        }
        non_negative("critical_range", self.critical_range)?;
        if !(0.0..=100.0).contains(&self.drop_percentage) {
            let reason = format!("must be in [0, 100], got {}", self.drop_percentage);
            return Err(ConfigError::new("drop_percentage", reason));
        }
        non_negative("min_msg_interval", self.min_msg_interval)?;
        for (i, &s) in self.stealth.iter().enumerate() {
            if !(s > 0.0 && s <= 1.0) {
                return Err(ConfigError::new(
                    format!("stealth[{i}]"),
                    format!("must be in (0, 1], got {s}"),
                ));
            }
        }
        for (i, &e) in self.earange.iter().enumerate() {
            positive(&format!("earange[{i}]"), e)?;
        }
        if let Some(deadline) = self.update_deadline_s {
            non_negative("update_deadline_s", deadline)?;
        }
        if !(1..=MAX_FRAME_BYTES).contains(&self.frame_bytes) {
            return Err(ConfigError::new(
                "frame_bytes",
                format!(
                    "must be in [1, {MAX_FRAME_BYTES}], got {}",
                    self.frame_bytes
                ),
            ));
        }
        if let Some(acoustic) = &self.acoustic {
            acoustic.validate().map_err(|e| e.within("acoustic"))?;
        }
        Ok(())
    }

    /// Bytes of a report of `contacts` contacts, whole bytes.
    pub fn report_bytes(&self, contacts: usize) -> u64 {
        (self.report_header_bits + self.report_contact_bits * contacts as u64).div_ceil(8)
    }

    /// How many scans back a replica must be able to re-run its filter: the depth when
    /// reports can arrive late at all (only the acoustic layer delays them), else 0.
    pub fn replay_depth(&self) -> u64 {
        if self.acoustic.is_some() {
            self.out_of_sequence_depth
        } else {
            0
        }
    }

    /// True when no rule can ever block or delay a message, so that callers can skip the
    /// model altogether.
    pub fn is_perfect(&self) -> bool {
        self.comms_range.is_none_or(|r| r == f64::INFINITY)
            && self.drop_percentage == 0.0
            && self.max_msg_length.is_none()
            && self.min_msg_interval == 0.0
            && self.acoustic.is_none()
    }
}

/// `links.csv`: one row per directed link, `from,to,sent,delivered` and a column per
/// block reason.
pub fn links_csv(counts: &BTreeMap<(u32, u32), LinkCounts>) -> String {
    use std::fmt::Write as _;
    let mut csv = String::from("from,to,sent,delivered");
    for reason in BlockReason::ALL {
        csv.push(',');
        csv.push_str(reason.name());
    }
    csv.push('\n');
    for (&(from, to), c) in counts {
        let _ = write!(csv, "{from},{to},{},{}", c.sent, c.delivered);
        for reason in BlockReason::ALL {
            let _ = write!(csv, ",{}", c.blocked(reason));
        }
        csv.push('\n');
    }
    csv
}

/// `links.csv` of a run with the compact frame: [`links_csv`]'s rows, each followed by
/// `cut_contacts`, the contacts its sender's frames left out (`cut_contacts[from]`; every
/// peer of a sender gets the same frames). The in-process run and the channel's recorder
/// both write it.
pub fn links_csv_with_cut(
    counts: &BTreeMap<(u32, u32), LinkCounts>,
    cut_contacts: &[u64],
) -> String {
    use std::fmt::Write as _;
    let plain = links_csv(counts);
    let mut rows = plain.lines();
    let mut csv = format!("{},cut_contacts\n", rows.next().unwrap_or_default());
    for (row, &(from, _)) in rows.zip(counts.keys()) {
        let cut = cut_contacts.get(from as usize).copied().unwrap_or(0);
        let _ = writeln!(csv, "{row},{cut}");
    }
    csv
}

/// Thorp's absorption, dB/km, at `frequency_khz`.
pub fn thorp_absorption_db_per_km(frequency_khz: f64) -> f64 {
    let f2 = frequency_khz * frequency_khz;
    0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003
}

/// Whether two time windows `(start, end)` share any instant (touching ends do not).
pub fn windows_overlap((s0, e0): (f64, f64), (s1, e1): (f64, f64)) -> bool {
    s0 < e1 && s1 < e0
}

/// The two uniform draws of one directed link for one message, `(u_drop, u_fer)`, from the
/// stream keyed by (`seed`, `key`, link). `LinkModel::scan` keys by the scan; a caller that
/// decides one transmission at a time (the modem emulator) keys by its own count. Both
/// draws always, in this order, so one rule's outcome never shifts another's randomness.
pub fn link_draws(seed: u64, key: u64, from: u32, to: u32) -> (f64, f64) {
    let mut rng = stream(seed, key, Purpose::Link { from, to });
    let u_drop: f64 = rng.random();
    let u_fer: f64 = rng.random();
    (u_drop, u_fer)
}

/// Why a message did not cross the water on one link, by the range, drop and frame-error
/// rules (`LinkConfig::path_rule`). Finer than `BlockReason`, which counts a frame error
/// as `dropped`: a modem that heard a frame it could not decode says so (a bad CRC), one
/// that heard nothing says nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PathBlock {
    TooFar,
    Dropped,
    FrameError,
}

impl PathBlock {
    pub fn block_reason(self) -> BlockReason {
        match self {
            PathBlock::TooFar => BlockReason::TooFar,
            PathBlock::Dropped | PathBlock::FrameError => BlockReason::Dropped,
        }
    }
}

impl LinkConfig {
    /// The sender-level rules of `LinkModel::scan` (1 and 2) for a message of `bytes`
    /// sent `since_last_sent_s` seconds after the sender's previous sent message (`None`:
    /// its first).
    pub fn sender_gate(&self, bytes: u64, since_last_sent_s: Option<f64>) -> Option<BlockReason> {
        if self.max_msg_length.is_some_and(|max| bytes > max) {
            return Some(BlockReason::TooLong);
        }
        if since_last_sent_s
            .is_some_and(|since| since < self.min_msg_interval - INTERVAL_TOLERANCE_S)
        {
            return Some(BlockReason::TooSoon);
        }
        None
    }

    /// Rules 3 to 6 of `LinkModel::scan` for one link `from -> to` at `range_m`, with the
    /// link's draws (`link_draws`).
    pub fn path_rule(
        &self,
        from: u32,
        to: u32,
        range_m: f64,
        u_drop: f64,
        u_fer: f64,
    ) -> Option<PathBlock> {
        if range_m <= self.critical_range {
            return None;
        }
        let multiplier = |list: &[f64], id: u32| list.get(id as usize).copied().unwrap_or(1.0);
        if let Some(comms) = self.comms_range {
            if range_m > comms * multiplier(&self.stealth, from) * multiplier(&self.earange, to) {
                return Some(PathBlock::TooFar);
            }
        }
        if u_drop * 100.0 < self.drop_percentage {
            return Some(PathBlock::Dropped);
        }
        if let Some(a) = &self.acoustic {
            if u_fer < a.frame_error_rate(a.snr_db(range_m)) {
                return Some(PathBlock::FrameError);
            }
        }
        None
    }
}

impl AcousticLink {
    /// When a transmission that starts at `start_s` and lasts `duration_s` is heard
    /// `range_m` away: `(start, end)` of its reception, seconds.
    pub fn arrival_window(&self, start_s: f64, duration_s: f64, range_m: f64) -> (f64, f64) {
        let start = start_s + range_m / self.sound_speed_mps;
        (start, start + duration_s)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("sound_speed_mps", self.sound_speed_mps)?;
        positive("bit_rate_bps", self.bit_rate_bps)?;
        positive("frequency_khz", self.frequency_khz)?;
        non_negative("spreading_exponent", self.spreading_exponent)?;
        finite("source_level_db", self.source_level_db)?;
        finite("noise_level_db", self.noise_level_db)?;
        if self.frame_error.is_empty() {
            return Err(ConfigError::new("frame_error", "needs at least one row"));
        }
        for (i, &[snr, fer]) in self.frame_error.iter().enumerate() {
            let field = format!("frame_error[{i}]");
            finite(&field, snr)?;
            probability(&field, fer)?;
            if i > 0 && snr <= self.frame_error[i - 1][0] {
                return Err(ConfigError::new(
                    field,
                    format!(
                        "SNRs must increase strictly, got {snr} after {}",
                        self.frame_error[i - 1][0]
                    ),
                ));
            }
        }
        if let Some(tdma) = &self.tdma {
            positive("slot_s", tdma.slot_s).map_err(|e| e.within("tdma"))?;
            non_negative("guard_s", tdma.guard_s).map_err(|e| e.within("tdma"))?;
        }
        Ok(())
    }

    /// TL(d) = k * 10 log10(d) + alpha(f) * d / 1000, with d clamped to at least 1 m.
    pub fn path_loss_db(&self, range_m: f64) -> f64 {
        let d = range_m.max(1.0);
        // libm rather than the platform's log10: the same bits, hence the same fates, on
        // every machine of a distributed run.
        self.spreading_exponent * 10.0 * libm::log10(d)
            + thorp_absorption_db_per_km(self.frequency_khz) * d / 1000.0
    }

    pub fn snr_db(&self, range_m: f64) -> f64 {
        self.source_level_db - self.path_loss_db(range_m) - self.noise_level_db
    }

    /// The frame error rate at `snr_db` from the (validated, non-empty) table.
    pub fn frame_error_rate(&self, snr_db: f64) -> f64 {
        let table = &self.frame_error;
        let (first, last) = (table[0], table[table.len() - 1]);
        if snr_db <= first[0] {
            return first[1];
        }
        if snr_db >= last[0] {
            return last[1];
        }
        let i = table.partition_point(|row| row[0] <= snr_db);
        let ([x0, y0], [x1, y1]) = (table[i - 1], table[i]);
        y0 + (y1 - y0) * (snr_db - x0) / (x1 - x0)
    }

    pub fn transmit_time_s(&self, bytes: u64) -> f64 {
        bytes as f64 * 8.0 / self.bit_rate_bps
    }
}

/// One AUV's report of a scan, sent at the ping.
#[derive(Debug, Clone, PartialEq)]
pub struct Transmission {
    pub from: u32,
    pub bytes: u64,
    /// The sender at transmit time.
    pub position: Vec2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BlockReason {
    TooFar = 0,
    Dropped = 1,
    TooLong = 2,
    TooSoon = 3,
    Collided = 4,
    Late = 5,
}

impl BlockReason {
    pub const ALL: [BlockReason; 6] = [
        BlockReason::TooFar,
        BlockReason::Dropped,
        BlockReason::TooLong,
        BlockReason::TooSoon,
        BlockReason::Collided,
        BlockReason::Late,
    ];

    pub fn name(self) -> &'static str {
        match self {
            BlockReason::TooFar => "too_far",
            BlockReason::Dropped => "dropped",
            BlockReason::TooLong => "too_long",
            BlockReason::TooSoon => "too_soon",
            BlockReason::Collided => "collided",
            BlockReason::Late => "late",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fate {
    Delivered {
        /// Seconds after the ping.
        delay_s: f64,
        /// 0: in time for its own scan's update; n: fused n scans later, out of sequence.
        late_scans: u64,
    },
    Blocked(BlockReason),
}

impl Fate {
    pub fn is_delivered(&self) -> bool {
        matches!(self, Fate::Delivered { .. })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Delivery {
    pub from: u32,
    pub to: u32,
    pub fate: Fate,
}

/// One directed link's tally: `sent == delivered + blocked_total()` always.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinkCounts {
    pub sent: u64,
    pub delivered: u64,
    /// Indexed by `BlockReason as usize`.
    pub blocked: [u64; 6],
}

impl LinkCounts {
    pub fn blocked(&self, reason: BlockReason) -> u64 {
        self.blocked[reason as usize]
    }

    pub fn blocked_total(&self) -> u64 {
        self.blocked.iter().sum()
    }
}

/// Ping times are products of scan and period, so an interval equal to the period must not
/// turn into a block by rounding.
const INTERVAL_TOLERANCE_S: f64 = 1e-9;

/// A transmission that put energy in the water.
struct OnAir {
    from: u32,
    start_s: f64,
    duration_s: f64,
    position: Vec2,
}

/// What a [`LinkModel`] carries from one scan to the next: each sender's last sent ping
/// time and every link's counts. Its draws are keyed by (seed, scan, link), so with this a
/// model made again (a restarted channel) decides the next scans as the first would have.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkState {
    pub last_sent: Vec<Option<f64>>,
    pub counts: Vec<((u32, u32), LinkCounts)>,
}

/// The link model of a fleet for one run.
#[derive(Debug, Clone)]
pub struct LinkModel {
    config: LinkConfig,
    fleet: usize,
    seed: u64,
    period_s: f64,
    /// Ping time of each sender's last sent message.
    last_sent: Vec<Option<f64>>,
    counts: BTreeMap<(u32, u32), LinkCounts>,
}

impl LinkModel {
    pub fn new(
        config: LinkConfig,
        fleet: usize,
        seed: u64,
        scan_period_s: f64,
    ) -> Result<Self, ConfigError> {
        config.validate(fleet)?;
        positive("scan_period_s", scan_period_s)?;
        let ids = 0..fleet as u32;
        let counts = ids
            .clone()
            .flat_map(|from| {
                ids.clone()
                    .filter(move |&to| to != from)
                    .map(move |to| (from, to))
            })
            .map(|link| (link, LinkCounts::default()))
            .collect();
        Ok(Self {
            config,
            fleet,
            seed,
            period_s: scan_period_s,
            last_sent: vec![None; fleet],
            counts,
        })
    }

    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    /// What the model carries between scans (see [`LinkState`]).
    pub fn state(&self) -> LinkState {
        LinkState {
            last_sent: self.last_sent.clone(),
            counts: self.counts.iter().map(|(&l, &c)| (l, c)).collect(),
        }
    }

    /// Takes up `state` (of a model of the same fleet); refused, naming what does not fit,
    /// if it is another fleet's.
    pub fn restore(&mut self, state: LinkState) -> Result<(), String> {
        if state.last_sent.len() != self.fleet {
            return Err(format!(
                "last_sent: {} senders, the fleet has {}",
                state.last_sent.len(),
                self.fleet
            ));
        }
        let mut counts = self.counts.clone();
        for (link, c) in state.counts {
            match counts.get_mut(&link) {
                Some(slot) => *slot = c,
                None => return Err(format!("counts: link {link:?} is not of this fleet")),
            }
        }
        self.last_sent = state.last_sent;
        self.counts = counts;
        Ok(())
    }

    pub fn is_perfect(&self) -> bool {
        self.config.is_perfect()
    }

    /// Every directed link of the fleet, zero counts included.
    pub fn counts(&self) -> &BTreeMap<(u32, u32), LinkCounts> {
        &self.counts
    }

    /// Counts a report of `from` that never took part in its scan's decision (it reached
    /// the channel after the scan was decided) as sent and blocked for every receiver.
    pub fn count_missed(&mut self, from: u32, reason: BlockReason) {
        for to in (0..self.fleet as u32).filter(|&to| to != from) {
            let counts = self.counts.entry((from, to)).or_default();
            counts.sent += 1;
            counts.blocked[reason as usize] += 1;
        }
    }

    /// Decides the fate of every report of scan `scan`, pinged at `scan * period`.
    /// `receivers[i]` is AUV i at the ping. Returns one delivery per (sender, other AUV), in
    /// sender order (ascending id; one sender's reports as given) then receiver order.
    ///
    /// Checks, first failure wins:
    /// 1. `too_long`: bytes > `max_msg_length`;
    /// 2. `too_soon`: the ping is less than `min_msg_interval` after the sender's last sent
    ///    message (blocks every receiver; neither 1 nor 2 counts as sent or transmits);
    /// 3. within `critical_range`, skip 4 to 6;
    /// 4. `too_far`: range > comms_range * stealth[from] * earange[to];
    /// 5. `dropped`: u_drop * 100 < `drop_percentage`;
    /// 6. acoustic: `dropped` if u_fer < FER(SNR(range));
    /// 7. acoustic: `collided` if the reception at `to` overlaps that of any other
    ///    transmitter (whatever its own fate at `to`), or, half-duplex, `to`'s own transmission;
    /// 8. `late` when the delay puts it more than `out_of_sequence_depth` scans late.
    ///
    /// Panics unless `receivers` has one position per AUV and every sender is in the fleet.
    pub fn scan(
        &mut self,
        scan: u64,
        transmissions: &[Transmission],
        receivers: &[Vec2],
    ) -> Vec<Delivery> {
        assert_eq!(receivers.len(), self.fleet, "one receiver position per AUV");
        let ping_s = scan as f64 * self.period_s;
        let mut order: Vec<&Transmission> = transmissions.iter().collect();
        order.sort_by_key(|t| t.from);

        // Sender-level rules first: they decide who puts energy in the water this scan.
        let mut gates = Vec::with_capacity(order.len());
        let mut on_air = Vec::new();
        for t in &order {
            assert!(
                (t.from as usize) < self.fleet,
                "sender {} is not in the fleet",
                t.from
            );
            let gate = self.gate(t, ping_s);
            if gate.is_none() {
                self.last_sent[t.from as usize] = Some(ping_s);
                on_air.push(OnAir {
                    from: t.from,
                    start_s: self.offset_s(t.from),
                    duration_s: self
                        .config
                        .acoustic
                        .as_ref()
                        .map_or(0.0, |a| a.transmit_time_s(t.bytes)),
                    position: t.position,
                });
            }
            gates.push(gate);
        }

        let mut deliveries = Vec::with_capacity(order.len() * self.fleet.saturating_sub(1));
        for (t, gate) in order.iter().zip(gates) {
            for to in (0..self.fleet as u32).filter(|&to| to != t.from) {
                let (u_drop, u_fer) = link_draws(self.seed, scan, t.from, to);
                let fate = match gate {
                    Some(reason) => Fate::Blocked(reason),
                    None => self.link_fate(t, to, receivers[to as usize], u_drop, u_fer, &on_air),
                };
                let counts = self.counts.entry((t.from, to)).or_default();
                counts.sent += 1;
                match fate {
                    Fate::Delivered { .. } => counts.delivered += 1,
                    Fate::Blocked(reason) => counts.blocked[reason as usize] += 1,
                }
                deliveries.push(Delivery {
                    from: t.from,
                    to,
                    fate,
                });
            }
        }
        deliveries
    }

    fn gate(&self, t: &Transmission, ping_s: f64) -> Option<BlockReason> {
        let since_last = self.last_sent[t.from as usize].map(|last| ping_s - last);
        self.config.sender_gate(t.bytes, since_last)
    }

    /// Seconds after the ping at which `id` starts transmitting.
    fn offset_s(&self, id: u32) -> f64 {
        let tdma = self.config.acoustic.as_ref().and_then(|a| a.tdma);
        tdma.map_or(0.0, |s| {
            (id as usize % self.fleet) as f64 * (s.slot_s + s.guard_s)
        })
    }

    fn link_fate(
        &self,
        t: &Transmission,
        to: u32,
        receiver: Vec2,
        u_drop: f64,
        u_fer: f64,
        on_air: &[OnAir],
    ) -> Fate {
        let c = &self.config;
        let range = (t.position - receiver).norm();
        if let Some(block) = c.path_rule(t.from, to, range, u_drop, u_fer) {
            return Fate::Blocked(block.block_reason());
        }
        let delay_s = match &c.acoustic {
            None => 0.0,
            Some(a) => {
                let arrival = |o: &OnAir| {
                    a.arrival_window(o.start_s, o.duration_s, (o.position - receiver).norm())
                };
                let overlaps = windows_overlap;
                let reception = arrival(&OnAir {
                    from: t.from,
                    start_s: self.offset_s(t.from),
                    duration_s: a.transmit_time_s(t.bytes),
                    position: t.position,
                });
                let collided = on_air.iter().any(|o| {
                    if o.from == t.from {
                        false
                    } else if o.from == to {
                        a.half_duplex && overlaps(reception, (o.start_s, o.start_s + o.duration_s))
                    } else {
                        overlaps(reception, arrival(o))
                    }
                });
                if collided {
                    return Fate::Blocked(BlockReason::Collided);
                }
                reception.1
            }
        };
        let deadline_s = c.update_deadline_s.unwrap_or(self.period_s);
        let late_scans = if delay_s <= deadline_s {
            0
        } else {
            ((delay_s - deadline_s) / self.period_s).ceil() as u64
        };
        if late_scans > c.out_of_sequence_depth {
            Fate::Blocked(BlockReason::Late)
        } else {
            Fate::Delivered {
                delay_s,
                late_scans,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use BlockReason::*;

    const PERIOD: f64 = 10.0;

    fn model(config: LinkConfig, fleet: usize) -> LinkModel {
        LinkModel::new(config, fleet, 7, PERIOD).unwrap()
    }

    fn with(f: impl FnOnce(&mut LinkConfig)) -> LinkConfig {
        let mut c = LinkConfig::default();
        f(&mut c);
        c
    }

    /// The default acoustic layer, changed by `f`.
    fn sonar(f: impl FnOnce(&mut AcousticLink)) -> LinkConfig {
        let mut a = AcousticLink::default();
        f(&mut a);
        with(|c| c.acoustic = Some(a))
    }

    fn tdma(slot_s: f64, guard_s: f64) -> LinkConfig {
        sonar(|a| a.tdma = Some(Tdma { slot_s, guard_s }))
    }

    fn p(x: f64) -> Vec2 {
        Vec2::new(x, 0.0)
    }

    /// Each `(from, bytes)` sender transmits from its place in `positions`.
    fn run(m: &mut LinkModel, scan: u64, senders: &[(u32, u64)], at: &[Vec2]) -> Vec<Delivery> {
        let tx: Vec<_> = senders
            .iter()
            .map(|&(from, bytes)| Transmission {
                from,
                bytes,
                position: at[from as usize],
            })
            .collect();
        m.scan(scan, &tx, at)
    }

    fn fate(deliveries: &[Delivery], from: u32, to: u32) -> Fate {
        let d = deliveries.iter().find(|d| (d.from, d.to) == (from, to));
        d.unwrap().fate
    }

    fn delay(f: Fate) -> f64 {
        match f {
            Fate::Delivered { delay_s, .. } => delay_s,
            other => panic!("expected a delivery, got {other:?}"),
        }
    }

    fn all(d: &[Delivery], fate: Fate) -> bool {
        d.iter().all(|d| d.fate == fate)
    }

    // Three AUVs in a line: 0 and 1 are 1500 m either side of 2.
    fn line() -> Vec<Vec2> {
        vec![p(0.0), p(3000.0), p(1500.0)]
    }

    #[test]
    fn default_config_is_perfect_and_delivers_at_once() {
        let mut m = model(LinkConfig::default(), 3);
        assert!(m.is_perfect());
        let d = run(&mut m, 1, &[(2, 9999), (0, 10), (1, 10)], &line());
        let order: Vec<_> = d.iter().map(|d| (d.from, d.to)).collect();
        assert_eq!(order, [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]);
        let at_once = Fate::Delivered {
            delay_s: 0.0,
            late_scans: 0,
        };
        assert!(all(&d, at_once));
        assert!(!model(sonar(|_| ()), 2).is_perfect());
    }

    #[test]
    fn drop_zero_delivers_all_and_hundred_blocks_all() {
        let at = [p(0.0), p(100.0), p(700.0), p(-50.0)];
        let senders: Vec<_> = (0..4).map(|i| (i, 32)).collect();
        for percentage in [0.0, 100.0] {
            let mut m = model(with(|c| c.drop_percentage = percentage), 4);
            for scan in 1..=20 {
                let d = run(&mut m, scan, &senders, &at);
                let dropped = d
                    .iter()
                    .filter(|d| d.fate == Fate::Blocked(Dropped))
                    .count();
                assert_eq!(dropped, if percentage > 0.0 { 12 } else { 0 });
                assert_eq!(
                    d.iter().filter(|d| d.fate.is_delivered()).count(),
                    12 - dropped
                );
            }
        }
    }

    #[test]
    fn critical_range_overrides_drop_and_range() {
        let config = with(|c| {
            (c.drop_percentage, c.critical_range) = (100.0, 500.0);
            c.comms_range = Some(100.0);
        });
        let mut m = model(config.clone(), 2);
        assert!(run(&mut m, 1, &[(0, 32)], &[p(0.0), p(400.0)])[0]
            .fate
            .is_delivered());
        let far = run(&mut m, 2, &[(0, 32)], &[p(0.0), p(600.0)]);
        assert_eq!(far[0].fate, Fate::Blocked(TooFar));
        let mut m = model(
            LinkConfig {
                comms_range: None,
                ..config
            },
            2,
        );
        let far = run(&mut m, 2, &[(0, 32)], &[p(0.0), p(600.0)]);
        assert_eq!(far[0].fate, Fate::Blocked(Dropped));
    }

    #[test]
    fn comms_range_scales_with_stealth_and_earange() {
        let both = [(0, 32), (1, 32)];
        let plain = with(|c| c.comms_range = Some(1000.0));
        let mut m = model(plain.clone(), 2);
        let d = run(&mut m, 1, &both, &[p(0.0), p(1000.0)]);
        assert!(d.iter().all(|d| d.fate.is_delivered()));
        assert!(all(
            &run(&mut m, 2, &both, &[p(0.0), p(1200.0)]),
            Fate::Blocked(TooFar)
        ));
        // 0 -> 1: 1000 * 0.5 * 3 = 1500 m; 1 -> 0: missing entries are 1, so 1000 m.
        let scaled = LinkConfig {
            stealth: vec![0.5],
            earange: vec![1.0, 3.0],
            ..plain
        };
        let d = run(&mut model(scaled, 2), 1, &both, &[p(0.0), p(1200.0)]);
        assert!(fate(&d, 0, 1).is_delivered());
        assert_eq!(fate(&d, 1, 0), Fate::Blocked(TooFar));
    }

    #[test]
    fn too_long_blocks_every_receiver() {
        let mut m = model(with(|c| c.max_msg_length = Some(64)), 3);
        let d = run(&mut m, 1, &[(0, 65), (1, 64)], &line());
        assert_eq!(fate(&d, 0, 1), Fate::Blocked(TooLong));
        assert_eq!(fate(&d, 0, 2), Fate::Blocked(TooLong));
        assert!(fate(&d, 1, 0).is_delivered());
    }

    #[test]
    fn min_msg_interval_longer_than_the_period_blocks_every_other_scan() {
        let mut m = model(with(|c| c.min_msg_interval = 1.5 * PERIOD), 2);
        for scan in 1..=6 {
            let d = run(&mut m, scan, &[(0, 32)], &[p(0.0), p(1.0)]);
            assert_eq!(
                d[0].fate == Fate::Blocked(TooSoon),
                scan % 2 == 0,
                "scan {scan}"
            );
        }
        // An interval equal to the period never blocks, whatever the rounding of the pings.
        let config = with(|c| c.min_msg_interval = 0.1);
        let mut m = LinkModel::new(config, 2, 1, 0.1).unwrap();
        for scan in 1..=1000 {
            run(&mut m, scan, &[(0, 32)], &[p(0.0), p(1.0)]);
        }
        assert_eq!(m.counts()[&(0, 1)].delivered, 1000);
    }

    #[test]
    fn tdma_slots_long_enough_never_collide() {
        // Longest reception: 3000 m / 1500 m/s + 100 B at 5000 bit/s = 2.16 s < 2.5 s.
        let mut m = model(tdma(2.5, 0.1), 3);
        let d = run(&mut m, 1, &[(0, 100), (1, 100), (2, 100)], &line());
        assert!(d.iter().all(|d| d.fate.is_delivered()), "{d:?}");
    }

    #[test]
    fn tdma_slots_too_short_collide_at_the_receiver() {
        let mut m = model(tdma(0.05, 0.0), 3);
        let d = run(&mut m, 1, &[(0, 100), (1, 100)], &line());
        assert_eq!(fate(&d, 0, 2), Fate::Blocked(Collided));
        assert_eq!(fate(&d, 1, 2), Fate::Blocked(Collided));
    }

    #[test]
    fn without_tdma_two_senders_collide_at_a_third() {
        let config = LinkConfig {
            max_msg_length: Some(150),
            ..sonar(|_| ())
        };
        let mut m = model(config, 3);
        let d = run(&mut m, 1, &[(0, 100), (1, 100)], &line());
        assert_eq!(fate(&d, 0, 2), Fate::Blocked(Collided));
        assert_eq!(fate(&d, 1, 2), Fate::Blocked(Collided));
        assert!((delay(fate(&d, 0, 1)) - 2.16).abs() < 1e-12);
        // A message too long never leaves the modem, so it collides with nothing.
        let d = run(&mut m, 2, &[(0, 100), (1, 200)], &line());
        assert!((delay(fate(&d, 0, 2)) - 1.16).abs() < 1e-12);
    }

    #[test]
    fn half_duplex_blocks_a_reception_during_the_own_transmission() {
        // 150 m apart: the other's message arrives at 0.1 s, during the own 0.16 s.
        let (at, both) = ([p(0.0), p(150.0)], [(0, 100), (1, 100)]);
        let d = run(&mut model(sonar(|_| ()), 2), 1, &both, &at);
        assert!(all(&d, Fate::Blocked(Collided)));
        let d = run(
            &mut model(sonar(|a| a.half_duplex = false), 2),
            1,
            &both,
            &at,
        );
        assert!(d.iter().all(|d| (delay(d.fate) - 0.26).abs() < 1e-12));
    }

    #[test]
    fn delay_is_propagation_plus_transmission_plus_slot_offset() {
        let mut at = vec![p(0.0), Vec2::new(3000.0, 4000.0)];
        let d = run(&mut model(tdma(1.0, 0.5), 2), 1, &[(0, 64), (1, 64)], &at);
        let tx = 64.0 * 8.0 / 5000.0;
        assert!((delay(fate(&d, 0, 1)) - (5000.0 / 1500.0 + tx)).abs() < 1e-12);
        assert!((delay(fate(&d, 1, 0)) - (1.5 + 5000.0 / 1500.0 + tx)).abs() < 1e-12);
        // The positions at transmit time are the caller's data: moving the receiver after
        // the call changes nothing decided; only a call with the moved position does.
        let before = d.clone();
        at[1] = p(1500.0);
        assert_eq!(d, before);
        let moved = run(&mut model(tdma(1.0, 0.5), 2), 1, &[(0, 64)], &at);
        assert!((delay(moved[0].fate) - (1.0 + tx)).abs() < 1e-12);
    }

    #[test]
    fn late_reports_fuse_out_of_sequence_until_the_depth() {
        // Delay 1.16 s against a 0.5 s deadline: late by 1 scan of 10 s, 4 scans of 0.2 s.
        let at = [p(0.0), p(1500.0)];
        let config = LinkConfig {
            update_deadline_s: Some(0.5),
            ..sonar(|_| ())
        };
        let fate_at = |config: LinkConfig, period| {
            let mut m = LinkModel::new(config, 2, 7, period).unwrap();
            run(&mut m, 1, &[(0, 100)], &at)[0].fate
        };
        let late_scans = |f| match f {
            Fate::Delivered { late_scans, .. } => late_scans,
            other => panic!("expected a delivery, got {other:?}"),
        };
        assert_eq!(late_scans(fate_at(config.clone(), PERIOD)), 1);
        assert_eq!(fate_at(config.clone(), 0.2), Fate::Blocked(Late), "depth 3");
        let deeper = LinkConfig {
            out_of_sequence_depth: 4,
            ..config
        };
        assert_eq!(late_scans(fate_at(deeper, 0.2)), 4);
    }

    #[test]
    fn per_message_helpers_tell_a_frame_error_from_a_drop() {
        let config = sonar(|_| ());
        let far = 20_000.0;
        assert_eq!(config.path_rule(0, 1, 10.0, 0.0, 0.0), None);
        assert_eq!(
            config.path_rule(0, 1, far, 0.5, 0.5),
            Some(PathBlock::FrameError)
        );
        let dropping = LinkConfig {
            drop_percentage: 60.0,
            ..config.clone()
        };
        assert_eq!(
            dropping.path_rule(0, 1, 10.0, 0.5, 0.99),
            Some(PathBlock::Dropped)
        );
        assert_eq!(PathBlock::FrameError.block_reason(), Dropped);
        let gated = with(|c| (c.max_msg_length, c.min_msg_interval) = (Some(64), 2.0));
        assert_eq!(gated.sender_gate(65, None), Some(TooLong));
        assert_eq!(gated.sender_gate(64, Some(1.0)), Some(TooSoon));
        assert_eq!(gated.sender_gate(64, Some(2.0)), None);
        // The per-message draws are the scan's: key 1 is scan 1.
        let (u_drop, _) = link_draws(7, 1, 0, 1);
        let mut m = model(with(|c| c.drop_percentage = 100.0 * u_drop + 1e-9), 2);
        assert_eq!(
            run(&mut m, 1, &[(0, 32)], &[p(0.0), p(10.0)])[0].fate,
            Fate::Blocked(Dropped)
        );
        let mut m = model(with(|c| c.drop_percentage = 100.0 * u_drop - 1e-9), 2);
        assert!(run(&mut m, 1, &[(0, 32)], &[p(0.0), p(10.0)])[0]
            .fate
            .is_delivered());
        let a = AcousticLink::default();
        assert_eq!(a.arrival_window(1.0, 0.5, 1500.0), (2.0, 2.5));
        assert!(windows_overlap((0.0, 1.0), (0.5, 2.0)));
        assert!(!windows_overlap((0.0, 1.0), (1.0, 2.0)));
    }

    fn drop_pattern(seed: u64, percentage: f64, scans: u64) -> Vec<Fate> {
        let config = with(|c| c.drop_percentage = percentage);
        let mut m = LinkModel::new(config, 2, seed, PERIOD).unwrap();
        (1..=scans)
            .flat_map(|scan| run(&mut m, scan, &[(0, 32), (1, 32)], &[p(0.0), p(10.0)]))
            .map(|d| d.fate)
            .collect()
    }

    #[test]
    fn same_seed_same_outcomes_different_seed_different_drops() {
        assert_eq!(drop_pattern(1, 50.0, 200), drop_pattern(1, 50.0, 200));
        assert_ne!(drop_pattern(1, 50.0, 200), drop_pattern(2, 50.0, 200));
    }

    #[test]
    fn drop_rate_matches_the_percentage() {
        let fates = drop_pattern(3, 30.0, 5000);
        assert_eq!(fates.len(), 10_000);
        let dropped = fates
            .iter()
            .filter(|f| **f == Fate::Blocked(Dropped))
            .count();
        let fraction = dropped as f64 / 10_000.0;
        assert!((fraction - 0.3).abs() < 0.02, "{fraction}");
    }

    #[test]
    fn thorp_absorption_and_path_loss() {
        // 0.11*100/101 + 44*100/4200 + 2.75e-4*100 + 0.003 = 1.18703 dB/km.
        let alpha = thorp_absorption_db_per_km(10.0);
        assert!((alpha - 1.187_03).abs() < 1e-5, "{alpha}");
        let a = AcousticLink {
            frequency_khz: 10.0,
            ..AcousticLink::default()
        };
        assert!((a.path_loss_db(1000.0) - (45.0 + alpha)).abs() < 1e-9);
        assert_eq!(a.path_loss_db(0.2), a.path_loss_db(1.0));
        assert!((a.snr_db(1000.0) - (185.0 - 45.0 - alpha - 70.0)).abs() < 1e-9);
    }

    #[test]
    fn frame_error_table_interpolates_and_clamps() {
        let a = AcousticLink::default();
        let expected = [
            (-3.0, 1.0),
            (0.0, 1.0),
            (2.5, 0.75),
            (7.5, 0.275),
            (10.0, 0.05),
            (20.0, 0.0),
        ];
        for (snr, fer) in expected {
            assert!((a.frame_error_rate(snr) - fer).abs() < 1e-12, "{snr}");
        }
        // Far enough that the SNR is below the table: every frame lost.
        let d = run(
            &mut model(sonar(|_| ()), 2),
            1,
            &[(0, 32)],
            &[p(0.0), p(20_000.0)],
        );
        assert_eq!(d[0].fate, Fate::Blocked(Dropped));
    }

    #[test]
    fn toml_fills_defaults_and_rejects_unknown_fields() {
        let text = "drop_percentage = 30\n[acoustic]\nbit_rate_bps = 80\n\
                    [acoustic.tdma]\nslot_s = 1\nguard_s = 0.1\n";
        let config: LinkConfig = toml::from_str(text).unwrap();
        assert_eq!(config.out_of_sequence_depth, 3);
        assert_eq!(config.acoustic.as_ref().unwrap().sound_speed_mps, 1500.0);
        let again: LinkConfig = toml::from_str(&toml::to_string(&config).unwrap()).unwrap();
        assert_eq!(again, config);
        assert!(toml::from_str::<LinkConfig>("drop_percent = 30").is_err());
    }

    #[test]
    fn validation_errors_name_the_field() {
        type Edit = fn(&mut LinkConfig);
        let cases: [(Edit, &str); 14] = [
            (|c| c.drop_percentage = 101.0, "drop_percentage"),
            (|c| c.comms_range = Some(-1.0), "comms_range"),
            (|c| c.critical_range = -1.0, "critical_range"),
            (|c| c.min_msg_interval = f64::NAN, "min_msg_interval"),
            (|c| c.stealth = vec![1.0, 0.0], "stealth[1]"),
            (|c| c.earange = vec![-1.0], "earange[0]"),
            (|c| c.update_deadline_s = Some(-1.0), "update_deadline_s"),
            (|c| acoustic(c).bit_rate_bps = 0.0, "acoustic.bit_rate_bps"),
            (
                |c| acoustic(c).sound_speed_mps = -1.0,
                "acoustic.sound_speed_mps",
            ),
            (|c| acoustic(c).frame_error.clear(), "acoustic.frame_error"),
            (
                |c| acoustic(c).frame_error[1][0] = 0.0,
                "acoustic.frame_error[1]",
            ),
            (
                |c| acoustic(c).frame_error[0][1] = 1.5,
                "acoustic.frame_error[0]",
            ),
            (|c| tdma_of(c).slot_s = 0.0, "acoustic.tdma.slot_s"),
            (|c| tdma_of(c).guard_s = -1.0, "acoustic.tdma.guard_s"),
        ];
        fn acoustic(c: &mut LinkConfig) -> &mut AcousticLink {
            c.acoustic.as_mut().unwrap()
        }
        fn tdma_of(c: &mut LinkConfig) -> &mut Tdma {
            acoustic(c).tdma.as_mut().unwrap()
        }
        assert!(tdma(1.0, 0.0).validate(2).is_ok());
        for (edit, field) in cases {
            let mut config = tdma(1.0, 0.0);
            edit(&mut config);
            assert_eq!(
                config.validate(2).unwrap_err().field,
                format!("link.{field}")
            );
        }
        let no_fleet = LinkConfig::default().validate(0);
        assert_eq!(no_fleet.unwrap_err().field, "link.fleet");
        let no_period = LinkModel::new(LinkConfig::default(), 2, 1, 0.0);
        assert_eq!(no_period.unwrap_err().field, "scan_period_s");
    }

    fn any_config() -> impl Strategy<Value = LinkConfig> {
        let tdma = prop::option::of((0.01f64..3.0, 0.0f64..0.5));
        (
            prop::option::of(0.0f64..5000.0),
            0.0f64..1000.0,
            0.0f64..=100.0,
            prop::option::of(0u64..300),
            0.0f64..30.0,
            prop::collection::vec(0.1f64..=1.0, 0..5),
            prop::collection::vec(0.5f64..3.0, 0..5),
            prop::option::of(0.0f64..20.0),
            0u64..5,
            prop::option::of((any::<bool>(), tdma)),
        )
            .prop_map(
                |(
                    comms,
                    critical,
                    drop,
                    length,
                    interval,
                    stealth,
                    earange,
                    deadline,
                    depth,
                    acoustic,
                )| LinkConfig {
                    comms_range: comms,
                    critical_range: critical,
                    drop_percentage: drop,
                    max_msg_length: length,
                    min_msg_interval: interval,
                    stealth,
                    earange,
                    update_deadline_s: deadline,
                    out_of_sequence_depth: depth,
                    acoustic: acoustic.map(|(half_duplex, tdma)| AcousticLink {
                        half_duplex,
                        tdma: tdma.map(|(slot_s, guard_s)| Tdma { slot_s, guard_s }),
                        ..AcousticLink::default()
                    }),
                    ..LinkConfig::default()
                },
            )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn counts_add_up(
            config in any_config(),
            seed in any::<u64>(),
            scans in prop::collection::vec(
                prop::collection::vec((-3000.0f64..3000.0, -3000.0f64..3000.0, prop::option::of(1u64..300)), 4),
                1..8,
            ),
        ) {
            let mut m = LinkModel::new(config, 4, seed, 2.0).unwrap();
            let (mut sent, mut delivered) = (0, 0);
            for (k, auvs) in scans.iter().enumerate() {
                let at: Vec<_> = auvs.iter().map(|&(x, y, _)| Vec2::new(x, y)).collect();
                let senders: Vec<_> = (0..4u32).zip(auvs).filter_map(|(i, a)| Some((i, a.2?))).collect();
                let d = run(&mut m, k as u64 + 1, &senders, &at);
                prop_assert_eq!(d.len(), senders.len() * 3);
                prop_assert!(d.iter().all(|d| d.from != d.to));
                sent += d.len() as u64;
                delivered += d.iter().filter(|d| d.fate.is_delivered()).count() as u64;
            }
            prop_assert_eq!(m.counts().len(), 12);
            for c in m.counts().values() {
                prop_assert_eq!(c.sent, c.delivered + c.blocked_total());
                let by_reason: u64 = BlockReason::ALL.iter().map(|&r| c.blocked(r)).sum();
                prop_assert_eq!(by_reason, c.blocked_total());
            }
            prop_assert_eq!(m.counts().values().map(|c| c.sent).sum::<u64>(), sent);
            prop_assert_eq!(m.counts().values().map(|c| c.delivered).sum::<u64>(), delivered);
        }
    }
}
