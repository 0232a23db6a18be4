//! `auvnet-channel`: the channel node of auvnet's distributed runtime (the perfect link carrying contact reports between AUVs).

use clap::Parser;

use auvnet_nodes::net::{init_tracing, shutdown_on_signal};
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet channel node: the perfect link carrying contact reports between AUVs"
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
    init_tracing("channel");
    let config = NodeConfig::load(&args.node)?;
    let session = args.zenoh.open().await?;
    let report = auvnet_nodes::channel::run(config, session.clone(), shutdown_on_signal()).await?;
    tracing::info!(?report, "stopped");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
