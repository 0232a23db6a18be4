//! The per-scan records of a run as CSV text: the one format that `auvnet run` writes and
//! that the distributed recorder must write too, so that the same scripts and figures work
//! on both.

use std::fmt::Write as _;

use crate::engine::ScanRecord;

/// One row per scan per AUV replica.
pub fn scans_csv(records: &[ScanRecord]) -> String {
    let mut csv = String::from(
        "scan,auv,presence,est_x,est_y,auv_x,auv_y,auv_heading,target_present,true_x,true_y,\
         predicted_presence,est_vx,est_vy,est_sd_x,est_sd_y,effective_sample_size,contacts,target_detected,plan_cost,\
         replica_presence_divergence,replica_position_divergence_m,mass_outside_area\n",
    );
    for record in records {
        let truth = record.truth;
        let (presence_divergence, position_divergence) = record.divergence();
        for a in &record.auvs {
            let e = &a.estimate;
            let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
            let _ = writeln!(
                csv,
                "{},{},{:.6},{:.2},{:.2},{:.2},{:.2},{:.2},{},{},{},{:.6},{:.4},{:.4},{:.2},{:.2},{:.1},{},{},{},{:.6},{:.2},{:.6}",
                record.scan,
                a.auv,
                e.presence,
                e.mean[0],
                e.mean[2],
                a.pose.position.x,
                a.pose.position.y,
                a.pose.heading_rad.to_degrees(),
                u8::from(truth.is_some()),
                opt(truth.map(|x| x[0])),
                opt(truth.map(|x| x[2])),
                e.predicted_presence,
                e.mean[1],
                e.mean[3],
                e.covariance[(0, 0)].max(0.0).sqrt(),
                e.covariance[(2, 2)].max(0.0).sqrt(),
                e.effective_sample_size,
                a.contacts.len(),
                u8::from(a.target_contact.is_some()),
                opt(a.plan_cost),
                presence_divergence,
                position_divergence,
                e.mass_outside_area,
            );
        }
    }
    csv
}

/// One row per contact.
pub fn contacts_csv(records: &[ScanRecord]) -> String {
    let mut csv = String::from("scan,auv,range_m,bearing_deg,from_target\n");
    for record in records {
        for a in &record.auvs {
            for (i, c) in a.contacts.iter().enumerate() {
                let _ = writeln!(
                    csv,
                    "{},{},{:.2},{:.3},{}",
                    record.scan,
                    a.auv,
                    c.range_m,
                    c.bearing_rad.to_degrees(),
                    u8::from(a.target_contact == Some(i))
                );
            }
        }
    }
    csv
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::AuvScanRecord;
    use crate::filter::ScanEstimate;
    use crate::geometry::Vec2;
    use crate::planner::Pose;
    use crate::sensor::Contact;
    use crate::target::State;

    #[test]
    fn rows_leave_undefined_truth_empty_and_mark_the_target_contact() {
        let auv = AuvScanRecord {
            auv: 1,
            pose: Pose {
                position: Vec2::new(10.0, 20.0),
                heading_rad: std::f64::consts::FRAC_PI_2,
            },
            contacts: vec![
                Contact {
                    range_m: 100.0,
                    bearing_rad: 0.5,
                },
                Contact {
                    range_m: 200.0,
                    bearing_rad: 1.0,
                },
            ],
            target_contact: Some(1),
            estimate: ScanEstimate {
                scan: 3,
                presence: 0.25,
                predicted_presence: 0.3,
                mean: State::new(1.0, 0.0, 2.0, 0.0),
                covariance: nalgebra::Matrix4::identity() * 4.0,
                effective_sample_size: 10.0,
                log_likelihood_ratio: 0.0,
                mass_outside_area: 0.0,
            },
            plan_cost: None,
            plan_path: Vec::new(),
        };
        let record = ScanRecord {
            scan: 3,
            truth: None,
            auvs: vec![auv],
        };
        let scans = scans_csv(std::slice::from_ref(&record));
        let row = scans.lines().nth(1).unwrap();
        assert!(
            row.starts_with("3,1,0.250000,1.00,2.00,10.00,20.00,90.00,0,,,"),
            "{row}"
        );
        let contacts = contacts_csv(&[record]);
        assert_eq!(contacts.lines().nth(2).unwrap(), "3,1,200.00,57.296,1");
    }
}
