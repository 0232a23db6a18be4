//! `auvnet-world`: the world node of auvnet's distributed runtime (the ground truth and each AUV's contacts).

use clap::Parser;

use auvnet_nodes::net::{init_tracing, shutdown_on_signal};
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
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    init_tracing("world");
    let config = NodeConfig::load(&args.node)?;
    let session = args.zenoh.open().await?;
    let report = auvnet_nodes::world::run(config, session.clone(), shutdown_on_signal()).await?;
    tracing::info!(?report, "stopped");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
