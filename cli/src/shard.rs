//! Sweeps beyond one machine: `auvnet sweep --shard I/N` runs part I of N of a sweep's run
//! list and writes it to `shard.json`; `auvnet sweep-merge` checks that the parts are all of
//! one sweep, each once, and writes the sweep's files from them, the same bytes as the
//! unsplit sweep's (its runs are deterministic given their seeds, and the summaries read
//! back to the same bits).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use auvnet_science::engine::RunSummary;
use clap::Args;
use serde::{Deserialize, Serialize};

use crate::run::{write_sweep, Job, ShardTiming, SweepPlan, Timing};

/// What `shard.json` says it is, so that another JSON file is refused as such.
const FORMAT: &str = "auvnet-sweep-shard/1";

/// The name of a shard's file in its folder.
pub const FILE: &str = "shard.json";

/// Part `index` of `count` of a sweep: run k of the run list is in part k mod count, so
/// that each part has its share of every strategy, seed range, twin and --vary point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Part {
    pub index: usize,
    pub count: usize,
}

impl Part {
    /// The positions in a run list of `runs` runs that are this part's.
    pub fn indices(self, runs: usize) -> Vec<usize> {
        (self.index..runs).step_by(self.count).collect()
    }
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// `I/N` of --shard, with 0 <= I < N.
pub fn parse_part(text: &str) -> Result<Part, String> {
    let (i, n) = text
        .split_once('/')
        .ok_or_else(|| format!("{text}: expected I/N, e.g. 0/4"))?;
    let index: usize = i
        .trim()
        .parse()
        .map_err(|e| format!("{text}: the part I ({i}) is not a count: {e}"))?;
    let count: usize = n
        .trim()
        .parse()
        .map_err(|e| format!("{text}: the number of parts N ({n}) is not a count: {e}"))?;
    if count == 0 {
        return Err(format!("{text}: N must be at least 1"));
    }
    if index >= count {
        return Err(format!(
            "{text}: the parts are numbered 0 to {} (I < N)",
            count - 1
        ));
    }
    Ok(Part { index, count })
}

/// One part of a sweep as written by `sweep --shard`.
#[derive(Debug, Serialize, Deserialize)]
struct ShardFile {
    format: String,
    /// A checksum of `plan` (CRC-32 of its JSON), to tell sweeps apart at a glance.
    fingerprint: String,
    part: Part,
    plan: SweepPlan,
    elapsed_s: f64,
    threads: usize,
    /// The part's runs: each one's position in the run list and its summaries, one per
    /// judgement.
    runs: Vec<(usize, Vec<RunSummary>)>,
}

fn fingerprint(plan: &SweepPlan) -> Result<String> {
    let bytes = serde_json::to_vec(plan).context("encoding the sweep's plan")?;
    Ok(format!("{:08x}", crc32fast::hash(&bytes)))
}

/// Writes `shard.json` in `out`; returns its path.
pub fn write(
    out: &Path,
    part: Part,
    plan: &SweepPlan,
    runs: Vec<(usize, Vec<RunSummary>)>,
    elapsed_s: f64,
    threads: usize,
) -> Result<PathBuf> {
    let file = ShardFile {
        format: FORMAT.to_string(),
        fingerprint: fingerprint(plan)?,
        part,
        plan: plan.clone(),
        elapsed_s,
        threads,
        runs,
    };
    let path = out.join(FILE);
    // Compact: a shard of a large sweep holds a summary per run and judgement.
    let text = serde_json::to_string(&file).context("encoding the shard")?;
    std::fs::write(&path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The shards' folders (each with the shard.json of `auvnet sweep --shard`), or their
    /// shard.json files, every part of the sweep once, in any order.
    #[arg(required = true, value_name = "DIR")]
    pub shards: Vec<PathBuf>,
    /// Folder for sweep.json, runs.csv, timing.json and the figures.
    #[arg(long)]
    pub out: PathBuf,
}

fn read(path: &Path) -> Result<ShardFile> {
    let file = if path.is_dir() {
        path.join(FILE)
    } else {
        path.to_owned()
    };
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let shard: ShardFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not a shard of `auvnet sweep --shard` ({FORMAT})",
            file.display()
        )
    })?;
    ensure!(
        shard.format == FORMAT,
        "{}: format {}, expected {FORMAT}",
        file.display(),
        shard.format
    );
    let computed = fingerprint(&shard.plan)?;
    ensure!(
        shard.fingerprint == computed,
        "{}: its plan's fingerprint is {computed}, not the {} it records (edited?)",
        file.display(),
        shard.fingerprint
    );
    ensure!(
        shard.part.count > 0 && shard.part.index < shard.part.count,
        "{}: part {} is not I/N with I < N",
        file.display(),
        shard.part
    );
    shard
        .plan
        .check()
        .with_context(|| format!("{}: plan", file.display()))?;
    Ok(shard)
}

/// The run list of the sweep of `shards` and its summaries, the shards checked to be each
/// one part, once, of one sweep (the first's), holding exactly its runs.
fn assemble(shards: &[(PathBuf, ShardFile)]) -> Result<(Vec<Job>, Vec<Vec<RunSummary>>)> {
    let (first_path, first) = &shards[0];
    let count = first.part.count;
    let mut by_index: BTreeMap<usize, &Path> = BTreeMap::new();
    for (path, shard) in shards {
        ensure!(
            shard.fingerprint == first.fingerprint && shard.plan == first.plan,
            "{} is of another sweep than {} (fingerprint {} against {}): a different \
             scenario, settings, seeds, strategies, judgements or auvnet version",
            path.display(),
            first_path.display(),
            shard.fingerprint,
            first.fingerprint
        );
        ensure!(
            shard.part.count == count,
            "{} is part {} but {} is part {}: the sweep was split two ways",
            path.display(),
            shard.part,
            first_path.display(),
            first.part
        );
        if let Some(other) = by_index.insert(shard.part.index, path) {
            bail!(
                "part {} is given twice: {} and {}",
                shard.part,
                other.display(),
                path.display()
            );
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| !by_index.contains_key(i))
        .map(|i| format!("{i}/{count}"))
        .collect();
    ensure!(
        missing.is_empty(),
        "{} {} of the sweep (fingerprint {}) {} missing",
        if missing.len() == 1 { "part" } else { "parts" },
        missing.join(", "),
        first.fingerprint,
        if missing.len() == 1 { "is" } else { "are" }
    );

    let plan = &first.plan;
    let jobs = plan.jobs();
    let mut summaries: Vec<Option<Vec<RunSummary>>> = vec![None; jobs.len()];
    for (path, shard) in shards {
        let expected = shard.part.indices(jobs.len());
        let held: Vec<usize> = shard.runs.iter().map(|(k, _)| *k).collect();
        ensure!(
            held == expected,
            "{}: part {} should hold runs {:?} of the sweep's {}, holds {:?}",
            path.display(),
            shard.part,
            Abbreviated(&expected),
            jobs.len(),
            Abbreviated(&held)
        );
        for (k, per_judge) in &shard.runs {
            let job = &jobs[*k];
            let judgements = plan.judgements(job)?;
            ensure!(
                per_judge.len() == judgements && per_judge.iter().all(|s| SweepPlan::is_of(job, s)),
                "{}: run {k} should be {} seed {} judged {judgements} ways",
                path.display(),
                job.strategy,
                job.seed
            );
            summaries[*k] = Some(per_judge.clone());
        }
    }
    // Every position is some part's (the parts partition the list), so all are filled.
    let summaries = summaries
        .into_iter()
        .enumerate()
        .map(|(k, s)| s.with_context(|| format!("run {k} is in no shard")))
        .collect::<Result<_>>()?;
    Ok((jobs, summaries))
}

/// A list of run positions, its middle elided when long.
struct Abbreviated<'a>(&'a [usize]);

impl std::fmt::Debug for Abbreviated<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let list = self.0;
        if list.len() <= 8 {
            return write!(f, "{list:?}");
        }
        write!(
            f,
            "[{}, {}, {}, ..., {}] ({} runs)",
            list[0],
            list[1],
            list[2],
            list[list.len() - 1],
            list.len()
        )
    }
}

/// `auvnet sweep-merge`.
pub fn merge(args: &MergeArgs) -> Result<()> {
    let shards = args
        .shards
        .iter()
        .map(|path| read(path).map(|shard| (path.clone(), shard)))
        .collect::<Result<Vec<_>>>()?;
    let (jobs, summaries) = assemble(&shards)?;
    let plan = &shards[0].1.plan;
    let mut timings: Vec<ShardTiming> = shards
        .iter()
        .map(|(_, s)| ShardTiming {
            shard: s.part.index,
            runs: s.runs.len(),
            elapsed_s: s.elapsed_s,
            threads: s.threads,
        })
        .collect();
    timings.sort_by_key(|t| t.shard);
    let timing = Timing {
        elapsed_s: timings.iter().map(|t| t.elapsed_s).sum(),
        threads: timings.iter().map(|t| t.threads).max().unwrap_or(0),
        shards: timings,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    write_sweep(plan, &jobs, &summaries, &timing, &args.out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_are_checked_and_partition_the_run_list() {
        assert_eq!(parse_part("2/3"), Ok(Part { index: 2, count: 3 }));
        assert_eq!(parse_part(" 0 / 1 "), Ok(Part { index: 0, count: 1 }));
        for bad in ["3/3", "4/3", "0/0", "1", "a/3", "1/b", "-1/3", ""] {
            assert!(parse_part(bad).is_err(), "{bad}");
        }
        for count in 1..6 {
            let mut all: Vec<usize> = (0..count)
                .flat_map(|index| Part { index, count }.indices(11))
                .collect();
            all.sort_unstable();
            assert_eq!(all, (0..11).collect::<Vec<_>>(), "{count} parts");
        }
        assert!(Part { index: 4, count: 5 }.indices(3).is_empty());
    }
}
