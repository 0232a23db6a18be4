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
    /// A folder where its replica is written after every scan (DIR/auv-<id>.replica), and
    /// read from on a --rejoin where no peer answers.
    #[arg(long, value_name = "DIR")]
    checkpoint: Option<std::path::PathBuf>,
    /// It was restarted mid-run: it asks a peer for its replica (or takes its checkpoint,
    /// or the prior) and goes on from the scan the fleet is at.
    #[arg(long)]
    rejoin: bool,
    /// Do not answer rejoining peers' queries for this AUV's replica.
    #[arg(long)]
    no_serve_replica: bool,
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
                checkpoint: args.checkpoint.clone(),
                rejoin: args.rejoin,
                serve_replica: !args.no_serve_replica,
            })
        },
        |config, session, shutdown| async move {
            let report = auvnet_nodes::auv::run(config, session, shutdown).await?;
            Ok(report)
        },
    )
    .await
}
