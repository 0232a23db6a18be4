//! The channel's routing of contact reports between AUVs: for now a perfect link that
//! forwards each AUV's report to every other AUV of the fleet, counting what was sent and
//! delivered on every directed link. [`Router::route`] is where lossy links and modem
//! bridges will decide, per link, what is blocked and why.

use std::collections::BTreeMap;

use auvnet_msgs::{LinkCounts, LinkStats};

/// One delivery the channel must make: `report` from AUV `from` to AUV `to`.
#[derive(Debug, Clone, PartialEq)]
pub struct Delivery<R> {
    pub from: u32,
    pub to: u32,
    pub report: R,
}

/// The perfect network between the AUVs of a fleet.
#[derive(Debug, Clone)]
pub struct Router {
    fleet: Vec<u32>,
    links: BTreeMap<(u32, u32), LinkCounts>,
    /// Reports from senders outside the fleet, dropped.
    unknown_senders: u64,
}

impl Router {
    pub fn new(fleet: impl IntoIterator<Item = u32>) -> Self {
        let mut fleet: Vec<u32> = fleet.into_iter().collect();
        fleet.sort_unstable();
        fleet.dedup();
        let links = fleet
            .iter()
            .flat_map(|&from| {
                fleet.iter().filter(move |&&to| to != from).map(move |&to| {
                    (
                        (from, to),
                        LinkCounts {
                            from,
                            to,
                            ..LinkCounts::default()
                        },
                    )
                })
            })
            .collect();
        Self {
            fleet,
            links,
            unknown_senders: 0,
        }
    }

    /// Routes AUV `from`'s report to every other AUV, in AUV order.
    pub fn route<R: Clone>(&mut self, from: u32, report: &R) -> Vec<Delivery<R>> {
        if self.fleet.binary_search(&from).is_err() {
            self.unknown_senders += 1;
            return Vec::new();
        }
        let mut out = Vec::with_capacity(self.fleet.len().saturating_sub(1));
        for &to in &self.fleet {
            if to == from {
                continue;
            }
            let counts = self
                .links
                .get_mut(&(from, to))
                .expect("every directed link of the fleet has counts");
            counts.sent += 1;
            // The perfect link delivers everything it is given.
            counts.delivered += 1;
            out.push(Delivery {
                from,
                to,
                report: report.clone(),
            });
        }
        out
    }

    /// The cumulative counts of every directed link, in (from, to) order.
    pub fn stats(&self) -> LinkStats {
        LinkStats {
            links: self.links.values().copied().collect(),
        }
    }

    pub fn unknown_senders(&self) -> u64 {
        self.unknown_senders
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_reaches_every_other_auv_and_is_counted_per_directed_link() {
        let mut router = Router::new([2, 0, 1]);
        let out = router.route(1, &"r1");
        assert_eq!(
            out,
            vec![
                Delivery {
                    from: 1,
                    to: 0,
                    report: "r1"
                },
                Delivery {
                    from: 1,
                    to: 2,
                    report: "r1"
                },
            ]
        );
        router.route(1, &"again");
        router.route(0, &"r0");
        let stats = router.stats();
        assert_eq!(stats.links.len(), 6);
        let get = |from, to| {
            *stats
                .links
                .iter()
                .find(|l| l.from == from && l.to == to)
                .unwrap()
        };
        assert_eq!((get(1, 0).sent, get(1, 0).delivered), (2, 2));
        assert_eq!((get(1, 2).sent, get(1, 2).delivered), (2, 2));
        assert_eq!((get(0, 1).sent, get(0, 2).sent), (1, 1));
        assert_eq!((get(2, 0).sent, get(2, 1).sent), (0, 0));
        assert_eq!(get(1, 0).blocked.total(), 0);
    }

    #[test]
    fn a_sender_outside_the_fleet_is_dropped_and_counted() {
        let mut router = Router::new([0, 1]);
        assert!(router.route(5, &()).is_empty());
        assert_eq!(router.unknown_senders(), 1);
        assert!(router.stats().links.iter().all(|l| l.sent == 0));
    }

    #[test]
    fn a_fleet_of_one_has_no_links() {
        let mut router = Router::new([0]);
        assert!(router.route(0, &()).is_empty());
        assert!(router.stats().links.is_empty());
    }
}
