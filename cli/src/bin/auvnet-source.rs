//! `auvnet-source`: the source node of auvnet's distributed runtime (the ping schedule and simulated time).

use clap::Parser;

use std::process::ExitCode;

use auvnet_nodes::net::node_main;
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet source node: the ping schedule and simulated time"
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
        "source",
        &args.zenoh,
        || Ok(NodeConfig::load(&args.node)?),
        |config, session, shutdown| async move {
            let report =
                auvnet_nodes::source::run(config, args.resume.clone(), session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
