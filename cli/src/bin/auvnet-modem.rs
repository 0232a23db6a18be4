//! `auvnet-modem`: the modem bridge of one AUV. It sends its AUV's report of each scan
//! through an acoustic modem (EvoLogics S2C, WHOI Micro-Modem, or UDP) in the compact
//! frame, and publishes the peers' frames it hears as their reports for its AUV.

use std::process::ExitCode;

use clap::Parser;

use auvnet_nodes::bridge::{BridgeArgs, BridgeConfig};
use auvnet_nodes::net::node_main;
use auvnet_nodes::{NodeArgs, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet modem bridge: an AUV's reports through its acoustic modem, in place of the channel"
)]
struct Args {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    bridge: BridgeArgs,
    #[command(flatten)]
    node: NodeArgs,
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    let name = format!("modem-{}", args.bridge.auv);
    node_main(
        &name,
        &args.zenoh,
        || Ok(BridgeConfig::load(&args.node, &args.bridge)?),
        |config, session, shutdown| async move {
            let report = auvnet_nodes::bridge::run(config, session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
