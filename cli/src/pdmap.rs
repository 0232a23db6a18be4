//! `auvnet pdmap`: the P_D map of a scenario for one receiver pose (the paper's Fig. 3).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use auvnet_science::target::position;
use auvnet_science::world::World;
use auvnet_science::{ArrayKind, Receiver, Vec2};
use clap::Args;

use crate::acoustic::write_pd_map;
use crate::run::ScenarioArgs;

#[derive(Debug, Args)]
pub struct PdmapArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Receiver position, metres: X_M,Y_M.
    #[arg(long, value_name = "X_M,Y_M")]
    pub receiver: String,
    /// Heading of the receiver's array, degrees counter-clockwise from east.
    #[arg(long, default_value_t = 0.0)]
    pub heading: f64,
    /// Mark the scenario's true target track.
    #[arg(long)]
    pub track: bool,
    /// The PNG to write; the CSV goes beside it with the same stem.
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_position(text: &str) -> Result<Vec2> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y] = parts.as_slice() else {
        bail!("--receiver {text}: expected X_M,Y_M");
    };
    let parse = |v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .with_context(|| format!("--receiver {text}: '{v}' is not a number"))
    };
    Ok(Vec2::new(parse(x)?, parse(y)?))
}

pub fn pdmap(args: &PdmapArgs) -> Result<()> {
    let scenario = args.scenario.load()?;
    let receiver = Receiver {
        position: parse_position(&args.receiver)?,
        heading_rad: args.heading.to_radians(),
        kind: ArrayKind::TowedLine,
    };
    let detection = scenario
        .detection_model()
        .context("building the detection model")?;
    let track: Vec<Vec2> = if args.track {
        let world = World::new(&scenario, 1);
        (1..=scenario.scans)
            .filter_map(|k| world.truth(k))
            .map(|x| position(&x))
            .collect()
    } else {
        Vec::new()
    };
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    write_pd_map(
        &detection,
        scenario.area,
        scenario.source_position(),
        receiver,
        (!track.is_empty()).then_some(track.as_slice()),
        &args.out,
    )
}
