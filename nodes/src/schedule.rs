//! The source's lockstep scan schedule, as a state machine without a clock of its own.
//!
//! An AUV reports "done with scan k" (its navigation for the next ping; scan 0 means ready
//! before the first ping). The source pings scan k + 1 as soon as every live AUV is done
//! with scan k, or when the per-scan wall-clock deadline after ping k expires. Every AUV
//! of the fleet not done with scan k when scan k + 1 is pinged is charged a miss, live and
//! late or gone (an AUV whose liveliness token went away is no longer waited for). The first ping waits, without a deadline, for
//! every AUV of the fleet to be ready: the membership at start is the whole fleet. After
//! the last scan the schedule finishes the same way (all done or the deadline).
//!
//! In real time ([`Schedule::realtime`]) the pings follow the clock instead: ping k + 1 goes
//! out one period after ping k whoever is done, and an AUV not done by then misses its slot
//! (it is charged the miss and catches up with the data as it comes). The last scan ends
//! when everybody is done with it or its period is over.
//!
//! Time is passed in by the caller as an [`Instant`], so tests drive it by hand.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::admission::Reason;

/// What the source should do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Nothing yet; poll again at the given instant at the latest (None: only on an event).
    Wait(Option<Instant>),
    /// Ping this scan now.
    Ping(u64),
    /// The last scan is done (or its deadline passed): the run is over.
    Finished,
}

/// When the next ping goes out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pacing {
    /// When every live AUV is done, or at the deadline after the ping.
    Lockstep { deadline: Duration },
    /// A fixed wall-clock period from the first ping.
    Realtime { period: Duration },
}

/// What a restarted source takes up ([`Schedule::state`], [`Schedule::resumed`]): the last
/// scan pinged, who is done with what and live, the misses so far, and whether the run is
/// over. The clock is not in it: a resumed schedule counts its deadline from its restart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScheduleState {
    pub pinged: u64,
    pub done: Vec<(u32, u64)>,
    pub live: Vec<u32>,
    pub misses: Vec<(u32, u64)>,
    pub finished: bool,
}

/// The scan schedule of a run of `scans` scans.
#[derive(Debug, Clone)]
pub struct Schedule {
    scans: u64,
    pacing: Pacing,
    first_ping_at: Option<Instant>,
    fleet: BTreeSet<u32>,
    live: BTreeSet<u32>,
    /// The highest scan each AUV has reported done.
    done: BTreeMap<u32, u64>,
    /// The last scan pinged (0 before the first ping), and when.
    pinged: u64,
    pinged_at: Option<Instant>,
    misses: BTreeMap<u32, u64>,
    finished: bool,
}

impl Schedule {
    /// Lockstep: each ping as soon as every live AUV is done, or `deadline` after the last.
    pub fn new(scans: u64, deadline: Duration, fleet: impl IntoIterator<Item = u32>) -> Self {
        Self::paced(scans, Pacing::Lockstep { deadline }, fleet)
    }

    /// Real time: a ping every `period` of wall-clock time from the first.
    pub fn realtime(scans: u64, period: Duration, fleet: impl IntoIterator<Item = u32>) -> Self {
        Self::paced(scans, Pacing::Realtime { period }, fleet)
    }

    fn paced(scans: u64, pacing: Pacing, fleet: impl IntoIterator<Item = u32>) -> Self {
        let fleet: BTreeSet<u32> = fleet.into_iter().collect();
        Self {
            scans,
            pacing,
            first_ping_at: None,
            live: fleet.clone(),
            misses: fleet.iter().map(|&a| (a, 0)).collect(),
            fleet,
            done: BTreeMap::new(),
            pinged: 0,
            pinged_at: None,
            finished: false,
        }
    }

    /// What a restarted source needs of this schedule.
    pub fn state(&self) -> ScheduleState {
        ScheduleState {
            pinged: self.pinged,
            done: self.done.iter().map(|(&a, &d)| (a, d)).collect(),
            live: self.live.iter().copied().collect(),
            misses: self.misses.iter().map(|(&a, &m)| (a, m)).collect(),
            finished: self.finished,
        }
    }

    /// This (fresh) schedule taken up at `state`, at `now`: the next ping waits for the
    /// live AUVs to be done with the last one, up to a whole deadline from `now` (in real
    /// time, the next slot is a period from `now`). Refused, naming the field, if `state`
    /// is not of this run (a scan past its end, an AUV outside its fleet).
    pub fn resumed(mut self, state: ScheduleState, now: Instant) -> Result<Self, String> {
        if state.pinged > self.scans {
            return Err(format!(
                "pinged: scan {} of a run of {}",
                state.pinged, self.scans
            ));
        }
        let ids = state
            .done
            .iter()
            .map(|(a, _)| a)
            .chain(&state.live)
            .chain(state.misses.iter().map(|(a, _)| a));
        if let Some(stranger) = ids.into_iter().find(|a| !self.fleet.contains(a)) {
            return Err(format!("AUV {stranger} is not of this fleet"));
        }
        if let Some((auv, d)) = state.done.iter().find(|(_, d)| *d > state.pinged) {
            return Err(format!(
                "done: AUV {auv} done with scan {d}, past the last ping"
            ));
        }
        self.pinged = state.pinged;
        self.done = state.done.into_iter().collect();
        self.live = state.live.into_iter().collect();
        for (auv, misses) in state.misses {
            self.misses.insert(auv, misses);
        }
        self.finished = state.finished;
        if self.pinged > 0 {
            self.pinged_at = Some(now);
            self.first_ping_at = Some(match self.pacing {
                // The slot of ping k + 1 is a period from now.
                Pacing::Realtime { period } => u32::try_from(self.pinged - 1)
                    .ok()
                    .and_then(|k| period.checked_mul(k))
                    .and_then(|back| now.checked_sub(back))
                    .unwrap_or(now),
                Pacing::Lockstep { .. } => now,
            });
        }
        Ok(self)
    }

    /// AUV `auv` has finished scan `scan` (0: ready for the first ping); a report of an AUV
    /// seen as gone brings it back. An AUV outside the fleet, or one claiming to be done with
    /// a scan not pinged yet, is refused: nothing an AUV says can move the schedule ahead.
    pub fn on_done(&mut self, auv: u32, scan: u64) -> Result<(), Reason> {
        if !self.fleet.contains(&auv) {
            return Err(Reason::WrongId);
        }
        if scan > self.pinged {
            return Err(Reason::OutOfWindow);
        }
        self.live.insert(auv);
        let entry = self.done.entry(auv).or_insert(scan);
        *entry = (*entry).max(scan);
        Ok(())
    }

    /// AUV `auv`'s liveliness token went away: nobody waits for it any more.
    pub fn on_gone(&mut self, auv: u32) {
        self.live.remove(&auv);
    }

    /// AUV `auv`'s token is back (it was restarted and is rejoining): the next ping waits
    /// for it again, up to the deadline, so that it can take a peer's replica between scans.
    pub fn on_back(&mut self, auv: u32) {
        if self.fleet.contains(&auv) {
            self.live.insert(auv);
        }
    }

    /// The last scan pinged, 0 before the first.
    pub fn pinged(&self) -> u64 {
        self.pinged
    }

    /// Misses per AUV: scans whose deadline passed before it reported done.
    pub fn misses(&self) -> &BTreeMap<u32, u64> {
        &self.misses
    }

    pub fn live(&self) -> &BTreeSet<u32> {
        &self.live
    }

    fn all_done(&self, set: &BTreeSet<u32>, scan: u64) -> bool {
        set.iter()
            .all(|a| self.done.get(a).is_some_and(|&d| d >= scan))
    }

    /// What to do at `now`. A `Ping` or `Finished` is returned once: the schedule records
    /// that it happened.
    pub fn poll(&mut self, now: Instant) -> Action {
        if self.finished {
            return Action::Finished;
        }
        let k = self.pinged;
        let ready = if k == 0 {
            // Before the first ping, the whole fleet must be there.
            self.all_done(&self.fleet.clone(), 0)
        } else {
            let everybody = self.all_done(&self.live.clone(), k);
            match self.pacing {
                Pacing::Lockstep { .. } => everybody,
                Pacing::Realtime { .. } => everybody && k >= self.scans,
            }
        };
        // Checked: a deadline or period too long to add to the clock means no deadline.
        let due = match self.pacing {
            Pacing::Lockstep { deadline } => self.pinged_at.and_then(|at| at.checked_add(deadline)),
            Pacing::Realtime { period } => self.first_ping_at.and_then(|at| {
                u32::try_from(k)
                    .ok()
                    .and_then(|k| period.checked_mul(k))
                    .and_then(|offset| at.checked_add(offset))
            }),
        };
        let expired = due.is_some_and(|due| now >= due);
        if !ready && !expired {
            return Action::Wait(due);
        }
        // Every AUV of the fleet not done with scan k missed it, whether it was late or
        // is gone (a dead AUV misses every scan after its death).
        if k > 0 {
            for &auv in &self.fleet {
                if self.done.get(&auv).is_none_or(|&d| d < k) {
                    *self.misses.entry(auv).or_insert(0) += 1;
                }
            }
        }
        if k >= self.scans {
            self.finished = true;
            return Action::Finished;
        }
        self.pinged = k + 1;
        self.pinged_at = Some(now);
        self.first_ping_at.get_or_insert(now);
        Action::Ping(k + 1)
    }
}

/// The longest an AUV's asks go unheard after asks for it that came to nothing, in scans.
const MAX_ASK_BACKOFF_SCANS: u64 = 64;

/// The source's record of rejoin asks: queries `ping?for=<auv>` for an AUV whose
/// liveliness token is not up. An ask makes the schedule wait for that AUV again, up to
/// the deadline, so that a restarted AUV is in the next ping before its token has spread.
/// Any member may ask (Zenoh does not say who asked a query), so an ask is taken at its
/// word once, but one whose deadline passes without the AUV's token is a strike: that
/// AUV's next ask is heard only 2, 4, 8, ... scans later (at most
/// [`MAX_ASK_BACKOFF_SCANS`]), and its token clears the strikes. Asks repeated without end
/// (forged, or an AUV that dies at every start) thus cost a run a number of deadlines
/// logarithmic in its scans, not one a scan. An AUV whose ask is not heard still joins when
/// its token comes, a scan or so later.
#[derive(Debug, Clone)]
pub struct RejoinAsks {
    deadline: Duration,
    /// AUVs waited for on an ask alone, with when they were asked for.
    waiting: BTreeMap<u32, Instant>,
    /// Per AUV, its strikes and the first scan from which an ask is heard again.
    strikes: BTreeMap<u32, (u32, u64)>,
}

impl RejoinAsks {
    pub fn new(deadline: Duration) -> Self {
        Self {
            deadline,
            waiting: BTreeMap::new(),
            strikes: BTreeMap::new(),
        }
    }

    /// An ask for `auv` (its token not up) at `now`, the last scan pinged being `pinged`:
    /// true if the schedule should wait for it again. An ask while one is pending does not
    /// extend it.
    pub fn on_ask(&mut self, auv: u32, now: Instant, pinged: u64) -> bool {
        if self.waiting.contains_key(&auv) {
            return false;
        }
        if self
            .strikes
            .get(&auv)
            .is_some_and(|&(_, heard_from)| pinged < heard_from)
        {
            return false;
        }
        self.waiting.insert(auv, now);
        true
    }

    /// `auv`'s token is up: it was a real rejoin; nothing pending, no strikes.
    pub fn on_token(&mut self, auv: u32) {
        self.waiting.remove(&auv);
        self.strikes.remove(&auv);
    }

    /// The AUVs whose ask's deadline passed by `now` with no token (each a strike): no
    /// longer to be waited for.
    pub fn expired(&mut self, now: Instant, pinged: u64) -> Vec<u32> {
        let deadline = self.deadline;
        let gone: Vec<u32> = self
            .waiting
            .iter()
            .filter(|&(_, &at)| now.saturating_duration_since(at) >= deadline)
            .map(|(&auv, _)| auv)
            .collect();
        for auv in &gone {
            self.waiting.remove(auv);
            let strikes = self.strikes.get(auv).map_or(0, |s| s.0).saturating_add(1);
            let backoff = 1u64
                .checked_shl(strikes)
                .unwrap_or(u64::MAX)
                .min(MAX_ASK_BACKOFF_SCANS);
            self.strikes
                .insert(*auv, (strikes, pinged.saturating_add(backoff)));
        }
        gone
    }

    /// When the first pending ask expires, if any is pending.
    pub fn due(&self) -> Option<Instant> {
        self.waiting.values().min().map(|&at| at + self.deadline)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEADLINE: Duration = Duration::from_secs(2);

    #[test]
    fn an_auv_back_after_it_was_gone_is_waited_for_again() {
        let t0 = Instant::now();
        let mut s = Schedule::new(5, DEADLINE, [0, 1]);
        s.on_done(0, 0).unwrap();
        s.on_done(1, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        s.on_gone(1);
        s.on_done(0, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(2));
        s.on_back(1);
        s.on_done(0, 2).unwrap();
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + DEADLINE)));
        s.on_done(1, 2).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(3));
        s.on_back(9);
        assert!(!s.live().contains(&9));
    }

    #[test]
    fn the_first_ping_waits_for_the_whole_fleet_without_a_deadline() {
        let t0 = Instant::now();
        let mut s = Schedule::new(3, DEADLINE, [0, 1]);
        assert_eq!(s.poll(t0), Action::Wait(None));
        s.on_done(0, 0).unwrap();
        assert_eq!(s.poll(t0 + Duration::from_secs(100)), Action::Wait(None));
        s.on_done(1, 0).unwrap();
        assert_eq!(s.poll(t0 + Duration::from_secs(101)), Action::Ping(1));
        assert_eq!(s.misses().values().sum::<u64>(), 0);
    }

    #[test]
    fn lockstep_pings_the_next_scan_when_everybody_is_done_then_finishes() {
        let t0 = Instant::now();
        let mut s = Schedule::new(2, DEADLINE, [0, 1]);
        s.on_done(1, 0).unwrap();
        s.on_done(0, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + DEADLINE)));
        s.on_done(0, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + DEADLINE)));
        // A stale or duplicate report changes nothing.
        s.on_done(1, 0).unwrap();
        s.on_done(0, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + DEADLINE)));
        s.on_done(1, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(2));
        s.on_done(0, 2).unwrap();
        s.on_done(1, 2).unwrap();
        assert_eq!(s.poll(t0), Action::Finished);
        assert_eq!(s.poll(t0), Action::Finished);
        assert_eq!(s.misses().values().sum::<u64>(), 0);
    }

    #[test]
    fn a_silent_auv_is_charged_a_miss_per_expired_deadline_and_the_others_proceed() {
        let t0 = Instant::now();
        let mut s = Schedule::new(3, DEADLINE, [0, 1, 2]);
        for a in 0..3 {
            s.on_done(a, 0).unwrap();
        }
        assert_eq!(s.poll(t0), Action::Ping(1));
        s.on_done(0, 1).unwrap();
        s.on_done(2, 1).unwrap();
        let just_before = t0 + DEADLINE - Duration::from_millis(1);
        assert_eq!(s.poll(just_before), Action::Wait(Some(t0 + DEADLINE)));
        let t1 = t0 + DEADLINE;
        assert_eq!(s.poll(t1), Action::Ping(2));
        assert_eq!(s.misses()[&1], 1);
        s.on_done(0, 2).unwrap();
        s.on_done(2, 2).unwrap();
        let t2 = t1 + DEADLINE;
        assert_eq!(s.poll(t2), Action::Ping(3));
        assert_eq!(s.misses()[&1], 2);
        assert_eq!((s.misses()[&0], s.misses()[&2]), (0, 0));
    }

    #[test]
    fn a_gone_auv_is_not_waited_for_but_charged_until_it_comes_back() {
        let t0 = Instant::now();
        let mut s = Schedule::new(4, DEADLINE, [0, 1]);
        s.on_done(0, 0).unwrap();
        s.on_done(1, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        s.on_gone(1);
        s.on_done(0, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(2));
        assert_eq!(s.misses()[&1], 1);
        s.on_done(0, 2).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(3));
        assert_eq!(s.misses()[&1], 2);
        // It comes back late: it is waited for again.
        s.on_done(1, 2).unwrap();
        s.on_done(0, 3).unwrap();
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + DEADLINE)));
        s.on_done(1, 3).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(4));
        assert_eq!((s.misses()[&0], s.misses()[&1]), (0, 2));
    }

    #[test]
    fn realtime_pings_follow_the_clock_and_a_slow_auv_misses_its_slot() {
        const PERIOD: Duration = Duration::from_millis(500);
        let t0 = Instant::now();
        let mut s = Schedule::realtime(3, PERIOD, [0, 1]);
        s.on_done(0, 0).unwrap();
        assert_eq!(
            s.poll(t0),
            Action::Wait(None),
            "the first ping waits for everybody"
        );
        s.on_done(1, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        // Everybody done early: the next ping still waits for its slot.
        s.on_done(0, 1).unwrap();
        s.on_done(1, 1).unwrap();
        assert_eq!(s.poll(t0 + PERIOD / 2), Action::Wait(Some(t0 + PERIOD)));
        assert_eq!(s.poll(t0 + PERIOD), Action::Ping(2));
        // AUV 1 is slow with scan 2: ping 3 goes out on time and it is charged.
        s.on_done(0, 2).unwrap();
        // Polled late: the slot is still counted from the first ping, not the last.
        assert_eq!(s.poll(t0 + PERIOD * 2 + PERIOD / 4), Action::Ping(3));
        assert_eq!(s.misses()[&1], 1);
        s.on_done(1, 2).unwrap();
        s.on_done(0, 3).unwrap();
        s.on_done(1, 3).unwrap();
        assert_eq!(s.poll(t0 + PERIOD * 2 + PERIOD / 2), Action::Finished);
        assert_eq!((s.misses()[&0], s.misses()[&1]), (0, 1));
    }

    #[test]
    fn unknown_auvs_are_ignored() {
        let t0 = Instant::now();
        let mut s = Schedule::new(1, DEADLINE, [0]);
        assert_eq!(s.on_done(9, 0), Err(Reason::WrongId));
        assert_eq!(s.poll(t0), Action::Wait(None));
        s.on_done(0, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
    }

    #[test]
    fn repeated_asks_for_an_auv_that_never_comes_are_heard_less_and_less() {
        let t0 = Instant::now();
        let mut asks = RejoinAsks::new(DEADLINE);
        let mut heard = Vec::new();
        let mut now = t0;
        // Asked for AUV 3 at every scan of a 200-scan run; it never comes.
        for pinged in 1..=200u64 {
            if asks.on_ask(3, now, pinged) {
                heard.push(pinged);
            }
            // A second ask in the same scan does not extend the wait.
            assert!(!asks.on_ask(3, now + Duration::from_millis(500), pinged));
            assert_eq!(
                asks.expired(now + Duration::from_millis(1999), pinged),
                Vec::<u32>::new()
            );
            now += DEADLINE;
            let gone = asks.expired(now, pinged);
            assert_eq!(gone.is_empty(), heard.last() != Some(&pinged));
        }
        // Heard at 1, then 2, 4, 8, 16, 32 and 64 scans after each strike, then every 64.
        assert_eq!(heard, vec![1, 3, 7, 15, 31, 63, 127, 191]);
        assert_eq!(asks.due(), None);
    }

    #[test]
    fn a_token_clears_the_strikes_and_the_pending_ask() {
        let t0 = Instant::now();
        let mut asks = RejoinAsks::new(DEADLINE);
        assert!(asks.on_ask(1, t0, 5));
        assert_eq!(asks.due(), Some(t0 + DEADLINE));
        assert_eq!(asks.expired(t0 + DEADLINE, 5), vec![1]);
        assert!(!asks.on_ask(1, t0 + DEADLINE, 6));
        assert!(asks.on_ask(2, t0 + DEADLINE, 6), "strikes are per AUV");
        asks.on_token(1);
        asks.on_token(2);
        assert_eq!(asks.due(), None);
        assert!(
            asks.on_ask(1, t0 + DEADLINE, 6),
            "heard again once its token came"
        );
        asks.on_token(1);
        assert_eq!(asks.expired(t0 + DEADLINE * 10, 20), Vec::<u32>::new());
    }
}

#[cfg(test)]
mod window_tests {
    use super::*;

    /// A navigation claiming a scan not pinged yet (u64::MAX, say) is refused and moves
    /// nothing: the schedule still waits for the real reports, and charges the misses.
    #[test]
    fn a_done_report_from_the_future_cannot_move_the_schedule() {
        let t0 = Instant::now();
        let deadline = Duration::from_secs(2);
        let mut s = Schedule::new(1000, deadline, [0, 1]);
        assert_eq!(s.on_done(0, u64::MAX), Err(Reason::OutOfWindow));
        assert_eq!(s.on_done(0, 1), Err(Reason::OutOfWindow));
        s.on_done(0, 0).unwrap();
        s.on_done(1, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        assert_eq!(s.on_done(0, u64::MAX), Err(Reason::OutOfWindow));
        assert_eq!(s.on_done(1, 2), Err(Reason::OutOfWindow));
        assert_eq!(s.poll(t0), Action::Wait(Some(t0 + deadline)));
        assert_eq!(s.pinged(), 1);
        s.on_done(0, 1).unwrap();
        s.on_done(1, 1).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(2));
        assert_eq!(s.misses().values().sum::<u64>(), 0);
    }

    /// Deadlines and periods too long to add to the clock do not panic: the schedule then
    /// waits for the reports alone.
    #[test]
    fn a_huge_deadline_or_period_never_overflows_the_clock() {
        let t0 = Instant::now();
        let mut s = Schedule::new(3, Duration::MAX, [0]);
        s.on_done(0, 0).unwrap();
        assert_eq!(s.poll(t0), Action::Ping(1));
        assert_eq!(s.poll(t0), Action::Wait(None));
        let mut r = Schedule::realtime(3, Duration::MAX / 2, [0]);
        r.on_done(0, 0).unwrap();
        assert_eq!(r.poll(t0), Action::Ping(1));
        r.on_done(0, 1).unwrap();
        assert_eq!(r.poll(t0), Action::Wait(None));
    }
}
