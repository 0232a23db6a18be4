//! `auvnet-source`: the source node of auvnet's distributed runtime (the ping schedule and simulated time).

use clap::Parser;

use auvnet_nodes::net::{init_tracing, shutdown_on_signal};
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
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    init_tracing("source");
    let config = NodeConfig::load(&args.node)?;
    let session = args.zenoh.open().await?;
    let report = auvnet_nodes::source::run(config, session.clone(), shutdown_on_signal()).await?;
    tracing::info!(?report, "stopped");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
