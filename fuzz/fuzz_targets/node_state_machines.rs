//! The nodes' state machines (schedule, sensing, inbox, router, recording) driven by any
//! sequence of events a network could deliver: ids, scans and times taken from the input,
//! forged, repeated, out of order or absurd. Never panics, and what each promises about its
//! memory and order holds after every event:
//! - the inbox holds at most its capacity and releases scans in order, each once;
//! - the router collects at most `(SCAN_SLACK + 1) x fleet` reports and decides scans in
//!   order;
//! - the schedule pings in order, never beyond the run, and never a scan more than one
//!   ahead of what the slowest live AUV said it is done with, unless its deadline passed;
//! - the world draws contacts only for a scan pinged and an AUV of the fleet;
//! - the recording releases rows in scan order, one per scan of the run at most (rejoins,
//!   which excuse an AUV's gap, included).
//!
//! The router runs on a lossy, slow acoustic link (late deliveries, drops, collisions); the
//! recording waits for one AUV, so that the events the input holds can complete rows.
#![no_main]

use std::time::{Duration, Instant};

use auvnet_nodes::admission::SCAN_SLACK;
use auvnet_nodes::inbox::Inbox;
use auvnet_nodes::recording::Recording;
use auvnet_nodes::routing::{Route, Router};
use auvnet_nodes::schedule::{Action, Schedule};
use auvnet_nodes::sensing::{Sensing, WorldTask};
use auvnet_science::agent::ContactReport;
use auvnet_science::filter::ScanEstimate;
use auvnet_science::target::State;
use nalgebra::Matrix4;
use auvnet_science::link::{LinkConfig, LinkModel};
use auvnet_science::planner::Pose;
use auvnet_science::sensor::Contact;
use auvnet_science::Vec2;
use libfuzzer_sys::fuzz_target;

const FLEET: u32 = 4;
const SCANS: u64 = 40;
const DEADLINE: Duration = Duration::from_millis(500);

/// The input read as a stream of small numbers; zeros once it runs out.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        let (first, rest) = self.0.split_first().map_or((0, &[][..]), |(f, r)| (*f, r));
        self.0 = rest;
        first
    }
    fn u64(&mut self) -> u64 {
        // Mostly small scans, sometimes anything at all.
        match self.u8() {
            0xFF => u64::from_le_bytes(std::array::from_fn(|_| self.u8())),
            b => u64::from(b % 64),
        }
    }
    fn id(&mut self) -> u32 {
        match self.u8() {
            0xFF => u32::MAX,
            b => u32::from(b % (FLEET as u8 + 2)),
        }
    }
    fn f64(&mut self) -> f64 {
        match self.u8() {
            0xFE => f64::NAN,
            0xFF => f64::from_le_bytes(std::array::from_fn(|_| self.u8())),
            b => f64::from(b) * 40.0,
        }
    }
    fn pose(&mut self) -> Pose {
        Pose {
            position: Vec2::new(self.f64(), self.f64()),
            heading_rad: self.f64(),
        }
    }
    fn report(&mut self) -> ContactReport {
        let auv = self.id();
        let scan = self.u64();
        let pose = self.pose();
        let contacts = (0..self.u8() % 4)
            .map(|_| Contact {
                range_m: self.f64(),
                bearing_rad: self.f64(),
            })
            .collect();
        ContactReport {
            auv,
            scan,
            pose,
            contacts,
        }
    }
    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

fuzz_target!(|data: &[u8]| {
    let mut input = Bytes(data);
    let start = Instant::now();
    let mut now = start;
    let fleet = 0..FLEET;
    let starts = (0..FLEET).map(|a| Vec2::new(f64::from(a) * 100.0, 0.0)).collect();
    let link = LinkModel::new(lossy_link(), FLEET as usize, 1, 60.0).expect("a valid link");
    let mut router = Router::new(link, starts, DEADLINE);
    let depth = 3;
    let mut inbox = Inbox::new(0, fleet.clone(), DEADLINE, depth);
    let mut schedule = Schedule::new(SCANS, DEADLINE, fleet.clone());
    let mut sensing = Sensing::new(SCANS, fleet.clone());
    let mut recording = Recording::new(SCANS, [0], false, &[2]);
    let mut rows = 0usize;

    let mut released = 0u64;
    let mut pinged = 0u64;
    let mut decided = 0u64;
    // What the schedule accepted (each AUV's highest "done", who is live), to check that
    // nothing it is told moves it ahead of the slowest live AUV but its deadline.
    let mut done = std::collections::BTreeMap::<u32, u64>::new();
    let mut live: std::collections::BTreeSet<u32> = fleet.clone().collect();
    let mut pinged_at = start;
    // The highest ping the world took.
    let mut world_pinged = 0u64;

    while !input.is_empty() {
        match input.u8() % 16 {
            0 => now += Duration::from_millis(u64::from(input.u8()) * 10),
            1 => {
                let _ = inbox.on_own(input.report(), now);
            }
            2 => {
                let fuse_at = input.u64();
                let _ = inbox.on_peer(fuse_at, input.report());
            }
            3 => {
                let scan = input.u64();
                let listed = (0..input.u8() % 6).map(|_| (input.id(), input.u64())).collect();
                let _ = inbox.on_closed(scan, listed);
            }
            4 => {
                if let Ok(routes) = router.on_report(input.report(), now) {
                    check_routes(&routes);
                }
            }
            5 => check_routes(&router.on_gone(input.id(), now)),
            6 => {
                let (auv, scan) = (input.id(), input.u64());
                if schedule.on_done(auv, scan).is_ok() {
                    assert!(auv < FLEET && scan <= pinged, "accepted a done it must refuse");
                    let d = done.entry(auv).or_insert(scan);
                    *d = (*d).max(scan);
                    live.insert(auv);
                }
            }
            7 => {
                let auv = input.id();
                schedule.on_gone(auv);
                live.remove(&auv);
            }
            8 => {
                let scan = input.u64();
                let tasks = sensing.on_ping(scan);
                if tasks.is_ok() {
                    assert_eq!(scan, world_pinged + 1, "the world took a ping out of order");
                    world_pinged = scan;
                }
                check_tasks(tasks, world_pinged);
            }
            9 => check_tasks(sensing.on_end(input.u64()), world_pinged),
            10 => {
                let (auv, done, pose) = (input.id(), input.u64(), input.pose());
                check_tasks(sensing.on_nav(auv, done, pose), world_pinged);
            }
            11 => {
                for task in sensing.on_gone(input.id()) {
                    check_task(&task, world_pinged);
                }
            }
            12 => {
                let (auv, done, pose) = (input.id(), input.u64(), input.pose());
                recording.on_nav(auv, done, pose);
            }
            13 => {
                let (auv, scan) = (input.id(), input.u64());
                let contacts = (0..input.u8() % 3)
                    .map(|_| Contact {
                        range_m: input.f64(),
                        bearing_rad: input.f64(),
                    })
                    .collect();
                recording.on_contacts(auv, scan, contacts);
            }
            14 => match input.u8() % 4 {
                0 => {
                    let (auv, scan, cost) = (input.id(), input.u64(), input.f64());
                    let poses = (0..input.u8() % 4).map(|_| input.pose()).collect();
                    recording.on_plan(auv, scan, cost, poses);
                }
                1 => {
                    let scan = input.u64();
                    let target = (input.u8() % 2 == 0)
                        .then(|| State::new(input.f64(), 0.0, input.f64(), 0.0));
                    let hits: Vec<(u32, usize)> = (0..input.u8() % 3)
                        .map(|_| (input.id(), usize::from(input.u8())))
                        .collect();
                    recording.on_truth(scan, target, hits);
                }
                3 => recording.on_rejoin(input.id(), input.u64()),
                _ => {
                    let auv = input.id();
                    let estimate = ScanEstimate {
                        scan: input.u64(),
                        presence: input.f64(),
                        predicted_presence: input.f64(),
                        mean: State::new(input.f64(), 0.0, input.f64(), 0.0),
                        covariance: Matrix4::identity(),
                        effective_sample_size: input.f64(),
                        log_likelihood_ratio: input.f64(),
                        mass_outside_area: 0.0,
                    };
                    recording.on_summary(auv, estimate);
                }
            },
            _ => {
                let (auv, scan, presence) = (input.id(), input.u64(), input.f64());
                let positions = (0..input.u8() % 3)
                    .map(|_| Vec2::new(input.f64(), input.f64()))
                    .collect();
                recording.on_snapshot(auv, scan, presence, positions);
            }
        }

        assert!(inbox.held() <= inbox.capacity(), "inbox over its bound");
        while let Some(ready) = inbox.poll(now) {
            assert_eq!(ready.scan, released + 1, "inbox released out of order");
            released = ready.scan;
        }
        check_routes(&router.poll(now));
        assert!(
            router.held() <= (SCAN_SLACK as usize + 1) * FLEET as usize,
            "router over its bound"
        );
        assert!(router.decided() >= decided, "router went back");
        decided = router.decided();
        match schedule.poll(now) {
            Action::Ping(scan) => {
                assert_eq!(scan, pinged + 1, "pinged out of order");
                assert!(scan <= SCANS, "pinged beyond the run");
                // The first ping waits for the whole fleet; a later one before the
                // deadline means every live AUV was done with the previous scan.
                let waited_for: Vec<u32> = if scan == 1 {
                    fleet.clone().collect()
                } else if now < pinged_at + DEADLINE {
                    live.iter().copied().collect()
                } else {
                    Vec::new()
                };
                assert!(
                    waited_for
                        .iter()
                        .all(|a| done.get(a).is_some_and(|&d| d + 1 >= scan)),
                    "pinged scan {scan} before the fleet was done"
                );
                pinged = scan;
                pinged_at = now;
            }
            Action::Finished | Action::Wait(_) => {}
        }
        assert_eq!(schedule.pinged(), pinged);
        rows = check_rows(&recording, rows);
    }
    let _ = recording.finish();
    check_rows(&recording, rows);
});

/// Rows come out in scan order from scan 1, one per scan, never beyond the run; the rows
/// already out never change. Returns how many there are.
fn check_rows(recording: &Recording, before: usize) -> usize {
    let records = recording.records();
    assert!(records.len() >= before, "a released row went away");
    for (i, record) in records.iter().enumerate() {
        assert_eq!(record.scan, i as u64 + 1, "rows out of order");
    }
    assert!(records.len() as u64 <= SCANS, "rows beyond the run");
    records.len()
}

/// 40% loss, a 1000 bit/s half-duplex modem and a 0.5 s deadline: most reports arrive a
/// scan late, some collide, some are lost.
fn lossy_link() -> LinkConfig {
    let mut link: LinkConfig = toml::from_str(
        r#"
        drop_percentage = 40.0
        update_deadline_s = 0.5
        out_of_sequence_depth = 3
        [acoustic]
        bit_rate_bps = 1000.0
        "#,
    )
    .expect("a valid link table");
    link.comms_range = Some(8_000.0);
    link
}

fn check_routes(routes: &[Route]) {
    for route in routes {
        match route {
            Route::Deliver { to, report, .. } => {
                assert!(*to < FLEET && report.auv < FLEET && *to != report.auv)
            }
            Route::Closed { to, reports, .. } => {
                assert!(*to < FLEET);
                assert!(reports.iter().all(|(from, _)| *from < FLEET && from != to));
            }
        }
    }
}

fn check_tasks(tasks: Result<Vec<WorldTask>, auvnet_nodes::admission::Reason>, pinged: u64) {
    for task in tasks.into_iter().flatten() {
        check_task(&task, pinged);
    }
}

fn check_task(task: &WorldTask, pinged: u64) {
    match task {
        WorldTask::Contacts { auv, scan, .. } => {
            assert!(*auv < FLEET, "contacts for a stranger");
            assert!((1..=pinged).contains(scan), "contacts of a scan not pinged");
        }
        WorldTask::Truth { scan } => {
            assert!((1..=pinged).contains(scan), "truth of a scan not pinged")
        }
    }
}
