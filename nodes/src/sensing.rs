//! The world's pairing of pings with the poses the AUVs report: AUV `a`'s contacts at
//! scan `k` are drawn when both the ping of `k` and `a`'s navigation "done with scan
//! k - 1" (the pose it pings from) have arrived, in whichever order. The truth of scan `k`
//! is published once every live AUV's contacts of `k` have been drawn, because it says
//! which AUVs heard the target; or, if an AUV is behind, when the next ping goes out or the
//! schedule ends without it. Contacts drawn for a scan whose truth is out already publish
//! it again, with the late AUV's hit added, so that the recorder still gets a whole row.

use std::collections::{BTreeMap, BTreeSet};

use auvnet_science::planner::Pose;

/// What the world must do next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WorldTask {
    /// Draw and publish AUV `auv`'s contacts at `scan`, heard from `pose`.
    Contacts { auv: u32, scan: u64, pose: Pose },
    /// Publish the truth of `scan`, with the target contacts drawn for it.
    Truth { scan: u64 },
}

/// The pairing state of a run of `scans` scans.
#[derive(Debug, Clone)]
pub struct Sensing {
    scans: u64,
    fleet: BTreeSet<u32>,
    live: BTreeSet<u32>,
    pinged: BTreeSet<u64>,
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
            poses: BTreeMap::new(),
            drawn: BTreeMap::new(),
            truth_sent: BTreeSet::new(),
        }
    }

    pub fn on_ping(&mut self, scan: u64) -> Vec<WorldTask> {
        if (1..=self.scans).contains(&scan) {
            self.pinged.insert(scan);
        }
        let mut tasks = self.tasks();
        // The schedule moved on: the earlier scans' truths wait for nobody any more.
        tasks.extend(self.flush(|s| s < scan));
        tasks
    }

    /// The schedule is over: every pinged scan's truth goes out.
    pub fn on_end(&mut self) -> Vec<WorldTask> {
        let mut tasks = self.tasks();
        tasks.extend(self.flush(|_| true));
        tasks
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
    /// pose reported for a scan counts.
    pub fn on_nav(&mut self, auv: u32, done: u64, pose: Pose) -> Vec<WorldTask> {
        let scan = done + 1;
        if self.fleet.contains(&auv) && scan <= self.scans {
            self.live.insert(auv);
            self.poses.entry((auv, scan)).or_insert(pose);
        }
        self.tasks()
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
        assert!(s.on_nav(0, 0, pose(1.0)).is_empty());
        assert_eq!(
            s.on_ping(1),
            vec![WorldTask::Contacts {
                auv: 0,
                scan: 1,
                pose: pose(1.0)
            }]
        );
        assert_eq!(
            s.on_nav(1, 0, pose(2.0)),
            vec![
                WorldTask::Contacts {
                    auv: 1,
                    scan: 1,
                    pose: pose(2.0)
                },
                WorldTask::Truth { scan: 1 }
            ]
        );
        // A duplicate pose after the draw does nothing.
        assert!(s.on_nav(1, 0, pose(9.0)).is_empty());
        assert!(s.on_ping(1).is_empty());
    }

    #[test]
    fn the_truth_stops_waiting_for_a_gone_auv_and_out_of_run_input_is_ignored() {
        let mut s = Sensing::new(2, [0, 1]);
        assert!(s.on_ping(1).is_empty());
        assert_eq!(s.on_nav(0, 0, pose(1.0)).len(), 1);
        assert_eq!(s.on_gone(1), vec![WorldTask::Truth { scan: 1 }]);
        assert!(s.on_ping(7).is_empty());
        assert!(s.on_nav(0, 2, pose(1.0)).is_empty());
        assert!(s.on_nav(5, 0, pose(1.0)).is_empty());
    }

    /// AUV 1 is behind: the truth of scan 1 goes out with the next ping, and again when
    /// AUV 1's contacts of scan 1 are drawn at last; the last scan's at the end.
    #[test]
    fn the_truth_does_not_wait_for_an_auv_that_is_behind() {
        let mut s = Sensing::new(2, [0, 1]);
        s.on_ping(1);
        assert_eq!(s.on_nav(0, 0, pose(1.0)).len(), 1);
        s.on_nav(0, 1, pose(1.0));
        let tasks = s.on_ping(2);
        assert!(tasks.contains(&WorldTask::Truth { scan: 1 }), "{tasks:?}");
        let late = s.on_nav(1, 0, pose(2.0));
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
        assert_eq!(s.on_end(), vec![WorldTask::Truth { scan: 2 }]);
        assert!(s.on_end().is_empty());
    }
}
