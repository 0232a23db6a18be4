//! The world's pairing of pings with the poses the AUVs report: AUV `a`'s contacts at
//! scan `k` are drawn when both the ping of `k` and `a`'s navigation "done with scan
//! k - 1" (the pose it pings from) have arrived, in whichever order. The truth of scan `k`
//! is published once every live AUV's contacts of `k` have been drawn, because it says
//! which AUVs heard the target; or, if an AUV is behind, when the next ping goes out or the
//! schedule ends without it. Contacts drawn for a scan whose truth is out already publish
//! it again, with the late AUV's hit added, so that the recorder still gets a whole row.
//!
//! Its window: pings come in order (scan k + 1 only after k, never beyond the run); a pose
//! is taken only from an AUV of the fleet done with a scan already pinged; the end is the
//! run's last scan. Anything else is refused with its [`Reason`], so the world keeps state
//! for at most the scans pinged and one pose per AUV ahead.

use std::collections::{BTreeMap, BTreeSet};

use auvnet_science::planner::Pose;
use serde::{Deserialize, Serialize};

use crate::admission::Reason;

/// What the world must do next.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum WorldTask {
    /// Draw and publish AUV `auv`'s contacts at `scan`, heard from `pose`.
    Contacts { auv: u32, scan: u64, pose: Pose },
    /// Publish the truth of `scan`, with the target contacts drawn for it.
    Truth { scan: u64 },
}

/// What a restarted world takes up ([`Sensing::state`], [`Sensing::resumed`]), kept small:
/// pings come in order, so the scans pinged are `1..=last_ping`; only the scans whose truth
/// is not out yet, and those not drawn for the whole fleet, are listed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensingState {
    pub last_ping: u64,
    pub ended: bool,
    pub live: Vec<u32>,
    pub poses: Vec<(u32, u64, Pose)>,
    /// Scans pinged whose truth is not out yet.
    pub truth_pending: Vec<u64>,
    /// Scans pinged not drawn for every AUV of the fleet, with the AUVs drawn.
    pub partly_drawn: Vec<(u64, Vec<u32>)>,
}

/// The pairing state of a run of `scans` scans.
#[derive(Debug, Clone)]
pub struct Sensing {
    scans: u64,
    fleet: BTreeSet<u32>,
    live: BTreeSet<u32>,
    pinged: BTreeSet<u64>,
    /// The highest scan pinged, 0 before the first.
    last_ping: u64,
    ended: bool,
    /// (AUV, scan it pings at) -> pose.
    poses: BTreeMap<(u32, u64), Pose>,
    drawn: BTreeMap<u64, BTreeSet<u32>>,
    truth_sent: BTreeSet<u64>,
}

impl Sensing {
    pub fn new(scans: u64, fleet: impl IntoIterator<Item = u32>) -> Self {
        let fleet: BTreeSet<u32> = fleet.into_iter().collect();
        Self {
            scans,
            live: fleet.clone(),
            fleet,
            pinged: BTreeSet::new(),
            last_ping: 0,
            ended: false,
            poses: BTreeMap::new(),
            drawn: BTreeMap::new(),
            truth_sent: BTreeSet::new(),
        }
    }

    /// What a restarted world needs of this pairing.
    pub fn state(&self) -> SensingState {
        SensingState {
            last_ping: self.last_ping,
            ended: self.ended,
            live: self.live.iter().copied().collect(),
            poses: self.poses.iter().map(|(&(a, s), &p)| (a, s, p)).collect(),
            truth_pending: self
                .pinged
                .iter()
                .copied()
                .filter(|s| !self.truth_sent.contains(s))
                .collect(),
            partly_drawn: self
                .pinged
                .iter()
                .filter_map(|s| {
                    let drawn = self.drawn.get(s).cloned().unwrap_or_default();
                    (drawn != self.fleet).then(|| (*s, drawn.into_iter().collect()))
                })
                .collect(),
        }
    }

    /// The scans whose truth is out, in order.
    pub fn truths_out(&self) -> impl Iterator<Item = u64> + '_ {
        self.truth_sent.iter().copied()
    }

    /// The last scan pinged (0 before the first).
    pub fn last_ping(&self) -> u64 {
        self.last_ping
    }

    /// This (fresh) pairing taken up at `state`; refused, naming the field, if `state` is
    /// not of this run.
    pub fn resumed(mut self, state: SensingState) -> Result<Self, String> {
        if state.last_ping > self.scans {
            return Err(format!(
                "last_ping: scan {} of a run of {}",
                state.last_ping, self.scans
            ));
        }
        let ids = state
            .live
            .iter()
            .chain(state.poses.iter().map(|(a, _, _)| a))
            .chain(state.partly_drawn.iter().flat_map(|(_, d)| d));
        if let Some(stranger) = ids.into_iter().find(|a| !self.fleet.contains(a)) {
            return Err(format!("AUV {stranger} is not of this fleet"));
        }
        let in_run = |s: &u64| (1..=state.last_ping).contains(s);
        if let Some(s) = state
            .truth_pending
            .iter()
            .chain(state.partly_drawn.iter().map(|(s, _)| s))
            .find(|s| !in_run(s))
        {
            return Err(format!("scan {s} was not pinged"));
        }
        self.last_ping = state.last_ping;
        self.ended = state.ended;
        self.live = state.live.into_iter().collect();
        self.poses = state
            .poses
            .into_iter()
            .map(|(a, s, p)| ((a, s), p))
            .collect();
        self.pinged = (1..=state.last_ping).collect();
        self.truth_sent = self
            .pinged
            .iter()
            .copied()
            .filter(|s| !state.truth_pending.contains(s))
            .collect();
        let partly: BTreeMap<u64, BTreeSet<u32>> = state
            .partly_drawn
            .into_iter()
            .map(|(s, d)| (s, d.into_iter().collect()))
            .collect();
        self.drawn = self
            .pinged
            .iter()
            .map(|&s| {
                (
                    s,
                    partly
                        .get(&s)
                        .cloned()
                        .unwrap_or_else(|| self.fleet.clone()),
                )
            })
            .collect();
        Ok(self)
    }

    /// The ping of `scan`: the next one, within the run.
    pub fn on_ping(&mut self, scan: u64) -> Result<Vec<WorldTask>, Reason> {
        if self.pinged.contains(&scan) {
            return Err(Reason::Duplicate);
        }
        if scan == 0 || scan > self.scans || scan > self.last_ping.saturating_add(1) {
            return Err(Reason::OutOfWindow);
        }
        self.pinged.insert(scan);
        self.last_ping = scan;
        let mut tasks = self.tasks();
        // The schedule moved on: the earlier scans' truths wait for nobody any more.
        tasks.extend(self.flush(|s| s < scan));
        Ok(tasks)
    }

    /// The schedule is over after `scan`, which must be the run's last: every pinged
    /// scan's truth goes out (once; the source repeats the end).
    pub fn on_end(&mut self, scan: u64) -> Result<Vec<WorldTask>, Reason> {
        if scan != self.scans {
            return Err(Reason::OutOfWindow);
        }
        if self.ended {
            return Ok(Vec::new());
        }
        self.ended = true;
        let mut tasks = self.tasks();
        tasks.extend(self.flush(|_| true));
        Ok(tasks)
    }

    fn flush(&mut self, due: impl Fn(u64) -> bool) -> Vec<WorldTask> {
        let scans: Vec<u64> = self
            .pinged
            .iter()
            .copied()
            .filter(|&s| due(s) && !self.truth_sent.contains(&s))
            .collect();
        scans
            .into_iter()
            .map(|scan| {
                self.truth_sent.insert(scan);
                WorldTask::Truth { scan }
            })
            .collect()
    }

    /// AUV `auv` is done with scan `done` and pings scan `done + 1` from `pose`; the first
    /// pose reported for a scan counts. The pose after the last scan belongs to no ping.
    pub fn on_nav(&mut self, auv: u32, done: u64, pose: Pose) -> Result<Vec<WorldTask>, Reason> {
        if !self.fleet.contains(&auv) {
            return Err(Reason::WrongId);
        }
        if done > self.last_ping {
            return Err(Reason::OutOfWindow);
        }
        if done >= self.scans {
            return Ok(Vec::new());
        }
        self.live.insert(auv);
        self.poses.entry((auv, done + 1)).or_insert(pose);
        Ok(self.tasks())
    }

    /// AUV `auv`'s liveliness token went away: the truth no longer waits for it.
    pub fn on_gone(&mut self, auv: u32) -> Vec<WorldTask> {
        self.live.remove(&auv);
        self.tasks()
    }

    fn tasks(&mut self) -> Vec<WorldTask> {
        let mut tasks = Vec::new();
        let ready: Vec<(u32, u64)> = self
            .poses
            .keys()
            .filter(|(_, scan)| self.pinged.contains(scan))
            .copied()
            .collect();
        for (auv, scan) in ready {
            let pose = self.poses.remove(&(auv, scan)).expect("listed above");
            if self.drawn.entry(scan).or_default().insert(auv) {
                tasks.push(WorldTask::Contacts { auv, scan, pose });
                if self.truth_sent.contains(&scan) {
                    tasks.push(WorldTask::Truth { scan });
                }
            }
        }
        for &scan in &self.pinged {
            if self.truth_sent.contains(&scan) {
                continue;
            }
            let drawn = self.drawn.get(&scan);
            let all = self
                .live
                .iter()
                .all(|a| drawn.is_some_and(|d| d.contains(a)));
            if all {
                self.truth_sent.insert(scan);
                tasks.push(WorldTask::Truth { scan });
            }
        }
        tasks
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvnet_science::Vec2;

    fn pose(x: f64) -> Pose {
        Pose {
            position: Vec2::new(x, 0.0),
            heading_rad: 0.0,
        }
    }

    #[test]
    fn contacts_wait_for_both_the_ping_and_the_pose_in_either_order() {
        let mut s = Sensing::new(3, [0, 1]);
        assert!(s.on_nav(0, 0, pose(1.0)).unwrap().is_empty());
        assert_eq!(
            s.on_ping(1).unwrap(),
            vec![WorldTask::Contacts {
                auv: 0,
                scan: 1,
                pose: pose(1.0)
            }]
        );
        assert_eq!(
            s.on_nav(1, 0, pose(2.0)).unwrap(),
            vec![
                WorldTask::Contacts {
                    auv: 1,
                    scan: 1,
                    pose: pose(2.0)
                },
                WorldTask::Truth { scan: 1 }
            ]
        );
        // A duplicate pose after the draw does nothing; a repeated ping is refused.
        assert!(s.on_nav(1, 0, pose(9.0)).unwrap().is_empty());
        assert_eq!(s.on_ping(1), Err(Reason::Duplicate));
    }

    #[test]
    fn the_truth_stops_waiting_for_a_gone_auv_and_out_of_run_input_is_ignored() {
        let mut s = Sensing::new(2, [0, 1]);
        assert!(s.on_ping(1).unwrap().is_empty());
        assert_eq!(s.on_nav(0, 0, pose(1.0)).unwrap().len(), 1);
        assert_eq!(s.on_gone(1), vec![WorldTask::Truth { scan: 1 }]);
        assert_eq!(s.on_ping(7), Err(Reason::OutOfWindow), "beyond the run");
        assert_eq!(
            s.on_nav(0, 2, pose(1.0)),
            Err(Reason::OutOfWindow),
            "not pinged"
        );
        assert_eq!(s.on_nav(5, 0, pose(1.0)), Err(Reason::WrongId));
    }

    /// Pings out of order, navigation from the future (u64::MAX, whose "done + 1" used to
    /// overflow) and an end that is not the run's last scan are refused and change nothing.
    #[test]
    fn nothing_outside_the_window_is_taken() {
        let mut s = Sensing::new(3, [0]);
        assert_eq!(s.on_ping(2), Err(Reason::OutOfWindow), "skips scan 1");
        assert_eq!(s.on_ping(0), Err(Reason::OutOfWindow));
        assert_eq!(s.on_nav(0, u64::MAX, pose(1.0)), Err(Reason::OutOfWindow));
        assert_eq!(s.on_end(1), Err(Reason::OutOfWindow));
        assert_eq!(s.on_end(u64::MAX), Err(Reason::OutOfWindow));
        assert_eq!(s.on_ping(1).unwrap(), vec![]);
        assert_eq!(s.on_nav(0, 0, pose(1.0)).unwrap().len(), 2);
        assert_eq!(s.on_nav(0, u64::MAX, pose(1.0)), Err(Reason::OutOfWindow));
        assert_eq!(s.on_end(3).unwrap(), vec![]);
        assert!(s.poses.is_empty());
    }

    /// AUV 1 is behind: the truth of scan 1 goes out with the next ping, and again when
    /// AUV 1's contacts of scan 1 are drawn at last; the last scan's at the end.
    #[test]
    fn the_truth_does_not_wait_for_an_auv_that_is_behind() {
        let mut s = Sensing::new(2, [0, 1]);
        s.on_ping(1).unwrap();
        assert_eq!(s.on_nav(0, 0, pose(1.0)).unwrap().len(), 1);
        s.on_nav(0, 1, pose(1.0)).unwrap();
        let tasks = s.on_ping(2).unwrap();
        assert!(tasks.contains(&WorldTask::Truth { scan: 1 }), "{tasks:?}");
        let late = s.on_nav(1, 0, pose(2.0)).unwrap();
        assert_eq!(
            late,
            vec![
                WorldTask::Contacts {
                    auv: 1,
                    scan: 1,
                    pose: pose(2.0)
                },
                WorldTask::Truth { scan: 1 }
            ]
        );
        assert_eq!(s.on_end(2).unwrap(), vec![WorldTask::Truth { scan: 2 }]);
        assert!(s.on_end(2).unwrap().is_empty());
    }
}
