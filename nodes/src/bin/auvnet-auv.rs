//! `auvnet-auv`: one AUV of auvnet's distributed runtime (filter replica and planner).

use clap::Parser;

use auvnet_nodes::auv::AuvConfig;
use auvnet_nodes::net::{init_tracing, shutdown_on_signal};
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
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    init_tracing(&format!("auv-{}", args.auv));
    let config = AuvConfig {
        node: NodeConfig::load(&args.node)?,
        auv: args.auv,
    };
    let session = args.zenoh.open().await?;
    let report = auvnet_nodes::auv::run(config, session.clone(), shutdown_on_signal()).await?;
    tracing::info!(?report, "stopped");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
