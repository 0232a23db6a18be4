//! `auvnet`: the command line of the project. Parses arguments and hands over to the
//! subcommand modules; everything scientific lives in `auvnet-science`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod acoustic;
mod bench;
mod keys;
mod launch;
mod modem;
mod pdmap;
mod run;
mod shard;
mod soak;

#[derive(Debug, Parser)]
#[command(
    name = "auvnet",
    version,
    about = "Cognitive multistatic AUV networks: tracking, acoustics, planning"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Benchmarks; each prints one JSON object on stdout.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Transmission loss (flux or normal modes; isovelocity or a profile; flat or along a bathymetry), as JSON.
    Tl(acoustic::TlArgs),
    /// One in-process run of a scenario: records, summary and figures in a folder.
    Run(run::RunArgs),
    /// The same run as a fleet of processes over Zenoh (source, world, channel, recorder,
    /// one per AUV) on this machine: the same records, summary and figures, plus node logs.
    Launch(launch::LaunchArgs),
    /// Monte Carlo runs over seeds and strategies on every core, with a table and a figure.
    Sweep(run::SweepArgs),
    /// Joins the shards of `sweep --shard I/N` (every part once, of one sweep) into the
    /// same sweep.json, runs.csv and figures as the unsplit sweep.
    SweepMerge(shard::MergeArgs),
    /// The P_D map of a scenario for one receiver pose, as PNG and CSV.
    Pdmap(pdmap::PdmapArgs),
    /// Emulated acoustic modems (EvoLogics or WHOI) for a scenario's fleet, one per AUV on
    /// consecutive TCP ports, carrying frames through the scenario's link model; runs until
    /// killed.
    ModemSim(modem::ModemSimArgs),
    /// Credentials for secure runs (`--secure DIR`): a certificate authority, one
    /// certificate per node, and the access-control policy.
    #[command(subcommand)]
    Keys(keys::KeysCommand),
    /// A fleet run under faults (lossy links, AUVs SIGKILLed and restarted, garbage on
    /// every key), checked: it completes, the records are whole, memory stays flat. JSON.
    Soak(soak::SoakArgs),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Bernoulli particle filter throughput on the Stone Soup comparison workload.
    Filter(bench::FilterBenchArgs),
    /// One C-NET planning decision for one AUV.
    Planner(bench::PlannerBenchArgs),
    /// Tabulated detection probability: nanoseconds per evaluation and error against the exact path.
    Pd(acoustic::BenchPdArgs),
    /// `auvnet launch` against `auvnet run` for fleets of 2, 4, 8, 16 and 32 AUVs (`--auvs`),
    /// with each node kind's peak memory and CPU time per scan.
    Fleet(launch::FleetBenchArgs),
    /// Frames per second and added latency through each modem driver and the emulator on
    /// loopback, and the bridge core's cost per frame.
    Modem(bench::ModemBenchArgs),
}

/// Prints one JSON object on stdout. A reader that closes the pipe early (`| head`) is not
/// an error of ours.
pub fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    use std::io::Write;
    let text = serde_json::to_string_pretty(value)?;
    match writeln!(std::io::stdout().lock(), "{text}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => Ok(other?),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,zenoh=error".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Bench(BenchCommand::Filter(args)) => bench::filter(&args),
        Command::Bench(BenchCommand::Planner(args)) => bench::planner(&args),
        Command::Bench(BenchCommand::Pd(args)) => acoustic::bench_pd(&args),
        Command::Bench(BenchCommand::Fleet(args)) => launch::bench_fleet(&args),
        Command::Bench(BenchCommand::Modem(args)) => bench::modem(&args),
        Command::Tl(args) => acoustic::tl(&args),
        Command::Run(args) => run::run(&args),
        Command::Launch(args) => launch::launch(&args),
        Command::Sweep(args) => run::sweep(&args),
        Command::SweepMerge(args) => shard::merge(&args),
        Command::Pdmap(args) => pdmap::pdmap(&args),
        Command::ModemSim(args) => modem::modem_sim(&args),
        Command::Keys(command) => keys::keys(&command),
        Command::Soak(args) => soak::soak(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
