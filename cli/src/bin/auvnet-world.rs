//! `auvnet-world`: the world node of auvnet's distributed runtime (the ground truth and each AUV's contacts).

use clap::Parser;

use std::process::ExitCode;

use auvnet_nodes::net::node_main;
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet world node: the ground truth and each AUV's contacts"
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
        "world",
        &args.zenoh,
        || Ok(NodeConfig::load(&args.node)?),
        |config, session, shutdown| async move {
            let report =
                auvnet_nodes::world::run(config, args.resume.clone(), session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
