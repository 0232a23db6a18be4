//! Runs the modem benchmark (what `auvnet bench modem` prints) and prints its JSON:
//! `cargo run --release -p auvnet-modem --example bench_modem [FRAMES [LATENCY_FRAMES [PAYLOAD]]]`.

use auvnet_modem::bench::{bench_modems, BenchConfig};

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let mut config = BenchConfig::default();
    if let Some(&n) = args.first() {
        config.frames = n;
    }
    if let Some(&n) = args.get(1) {
        config.latency_frames = n;
    }
    if let Some(&n) = args.get(2) {
        config.payload_bytes = n;
    }
    let report = bench_modems(&config).await?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
