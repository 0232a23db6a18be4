//! `auvnet-auv`: one AUV of auvnet's distributed runtime (filter replica and planner).

use clap::Parser;

use auvnet_nodes::auv::AuvConfig;
use std::process::ExitCode;

use auvnet_nodes::net::node_main;
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet AUV node: one AUV's filter replica and planner"
)]
struct Args {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    node: NodeArgs,
    /// Which AUV of the scenario's fleet this is.
    #[arg(long)]
    auv: u32,
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    node_main(
        &format!("auv-{}", args.auv),
        &args.zenoh,
        || {
            Ok(AuvConfig {
                node: NodeConfig::load(&args.node)?,
                auv: args.auv,
            })
        },
        |config, session, shutdown| async move {
            let report = auvnet_nodes::auv::run(config, session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
