//! `auvnet-recorder`: the recorder of auvnet's distributed runtime; writes the same
//! records and summary as `auvnet run`.

use std::path::PathBuf;

use clap::Parser;

use std::process::ExitCode;

use auvnet_nodes::net::node_main;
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
    /// Leave out DIR/run.mcap.
    #[arg(long)]
    no_mcap: bool,
    /// Serve the run to the Foxglove app over its WebSocket protocol at HOST:PORT.
    #[arg(long, value_name = "HOST:PORT")]
    live: Option<std::net::SocketAddr>,
    /// It was restarted mid-run: it goes on from its journal (OUT/recorder.journal).
    #[arg(long)]
    rejoin: bool,
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    node_main(
        "recorder",
        &args.zenoh,
        || {
            Ok(RecorderConfig {
                node: NodeConfig::load(&args.node)?,
                out: args.out.clone(),
                mcap: !args.no_mcap,
                live: args.live,
                rejoin: args.rejoin,
            })
        },
        |config, session, shutdown| async move {
            let report = auvnet_nodes::recorder::run(config, session, shutdown).await?;
            anyhow::ensure!(
                report.complete,
                "the run stopped after {} scans; incomplete scans {:?}",
                report.scans,
                report.incomplete_scans
            );
            Ok(report)
        },
    )
    .await
}
