//! `auvnet-channel`: the channel node of auvnet's distributed runtime. It carries contact
//! reports between AUVs through the scenario's link model.

use clap::Parser;

use std::process::ExitCode;

use auvnet_nodes::net::node_main;
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet channel node: carries contact reports between AUVs through the link model"
)]
struct Args {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    node: NodeArgs,
    #[command(flatten)]
    resume: auvnet_nodes::resume::Resume,
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    node_main(
        "channel",
        &args.zenoh,
        || Ok(NodeConfig::load(&args.node)?),
        |config, session, shutdown| async move {
            let report =
                auvnet_nodes::channel::run(config, args.resume.clone(), session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
