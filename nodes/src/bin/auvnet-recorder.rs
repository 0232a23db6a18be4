//! `auvnet-recorder`: the recorder of auvnet's distributed runtime; writes the same
//! records and summary as `auvnet run`.

use std::path::PathBuf;

use clap::Parser;

use auvnet_nodes::net::{init_tracing, shutdown_on_signal};
use auvnet_nodes::recorder::RecorderConfig;
use auvnet_nodes::{NodeArgs, NodeConfig, ZenohArgs};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "auvnet recorder node: writes summary.json and scans.csv"
)]
struct Args {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    node: NodeArgs,
    /// Folder for the records (created if missing).
    #[arg(long)]
    out: PathBuf,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    init_tracing("recorder");
    let config = RecorderConfig {
        node: NodeConfig::load(&args.node)?,
        out: args.out,
    };
    let session = args.zenoh.open().await?;
    let report = auvnet_nodes::recorder::run(config, session.clone(), shutdown_on_signal()).await?;
    tracing::info!(?report, "stopped");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    anyhow::ensure!(
        report.complete,
        "the run stopped after {} scans; incomplete scans {:?}",
        report.scans,
        report.incomplete_scans
    );
    Ok(())
}
