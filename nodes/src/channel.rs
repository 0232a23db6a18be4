//! The channel node: carries contact reports from each AUV to every other over a perfect
//! link ([`crate::routing::Router`]), and publishes the links' cumulative counts.

use auvnet_msgs::{ContactReport, DecodeStats, NodeName, Pattern, Topic};
use tokio::sync::watch;
use zenoh::Session;

use crate::net::{
    decode_counted, shutdown_requested, Event, Inbound, Membership, NodeConfig, NodeError, Outbox,
};
use crate::routing::Router;

/// What the channel did.
#[derive(Debug, Clone, Default)]
pub struct ChannelReport {
    pub forwarded: u64,
    pub decode: DecodeStats,
    /// Samples dropped because the node's queue was full.
    pub overflowed: u64,
    pub rejected: u64,
    pub links: auvnet_msgs::LinkStats,
}

/// Runs the channel until the recorder is gone (after the run started), or shutdown.
pub async fn run(
    config: NodeConfig,
    session: Session,
    mut shutdown: watch::Receiver<bool>,
) -> Result<ChannelReport, NodeError> {
    let me = NodeName::channel();
    let keys = [Pattern::AllReports.key_expr(&config.run)];
    let mut inbound = Inbound::declare(&session, &config.run, &keys, &me).await?;
    let mut out = Outbox::new(session.clone(), &config, me);
    let mut members = Membership::new(config.members());
    let mut router = Router::new(config.fleet());
    let mut report = ChannelReport::default();
    loop {
        if members.complete() && !members.is_alive(&NodeName::recorder()) {
            break;
        }
        tokio::select! {
            _ = shutdown_requested(&mut shutdown) => break,
            event = inbound.next() => match event {
                None => break,
                Some(Event::Sample { topic: topic @ Topic::Report { auv }, bytes }) => {
                    let Some(env) = decode_counted::<ContactReport>(&bytes, &topic, &mut report.decode) else {
                        continue;
                    };
                    if env.body.auv != auv {
                        report.rejected += 1;
                        continue;
                    }
                    for d in router.route(auv, &env.body) {
                        let link = Topic::LinkReport { from: d.from, to: d.to };
                        out.put(&link, env.header.scan, d.report).await?;
                        report.forwarded += 1;
                    }
                    out.put(&Topic::LinkStats, env.header.scan, router.stats()).await?;
                }
                Some(Event::Sample { .. }) | Some(Event::BadKey(_)) => report.rejected += 1,
                Some(Event::Member { node, alive }) => {
                    members.on_member(node, alive);
                }
            },
        }
    }
    report.links = router.stats();
    report.overflowed = inbound.overflowed();
    Ok(report)
}
