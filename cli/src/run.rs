//! `auvnet run` and `auvnet sweep`: one in-process run of a scenario with its records and
//! figures, and Monte Carlo runs over seeds and strategies on every core.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use auvnet_science::declaration::DeclarationConfig;
use auvnet_science::engine::{self, RunSummary};
use auvnet_science::planner::Strategy;
use auvnet_science::scenario::Scenario;
use auvnet_science::stats::{self, PairedComparison};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use auvnet_report::{figures, write_file, write_json, RunFiles};

/// A scenario file and the settings that override it.
#[derive(Debug, Clone, Args)]
pub struct ScenarioArgs {
    /// The scenario file (TOML), e.g. launch/scenarios/collab13.toml.
    pub scenario: PathBuf,
    /// Overrides one setting: a dotted key and a TOML value, e.g. filter.particles=5000 or
    /// auv.1.speed_mps=3. Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// The fleet size (the same as --set fleet.size=N): AUVs beyond the listed ones are
    /// placed by the scenario's [fleet] rule.
    #[arg(long)]
    pub auvs: Option<usize>,
    /// Threads each replica's filter splits its particles over (the same as --set
    /// filter.threads=N); the results are the same bits for any N.
    #[arg(long)]
    pub threads: Option<usize>,
}

impl ScenarioArgs {
    pub fn load(&self) -> Result<Scenario> {
        load_scenario(&self.scenario, &self.all_sets())
    }

    /// The --set overrides, with --auvs and --threads last so that they win.
    pub fn all_sets(&self) -> Vec<String> {
        let mut sets = self.sets.clone();
        if let Some(n) = self.auvs {
            sets.push(format!("fleet.size={n}"));
        }
        if let Some(n) = self.threads {
            sets.push(format!("filter.threads={n}"));
        }
        sets
    }
}

/// Reads and validates a scenario, with every check the distributed runtime makes too, so
/// that `run`, `sweep` and `launch` accept and refuse the same scenarios; errors carry the
/// file's path and the field at fault.
pub fn load_scenario(path: &Path, sets: &[String]) -> Result<Scenario> {
    let overrides = auvnet_nodes::limits::parse_sets(sets)?;
    Ok(auvnet_nodes::limits::load_scenario(path, &overrides)?)
}

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// cnet, cmnet, ncnet or coordinated.
    #[arg(long, default_value = "cnet")]
    pub strategy: Strategy,
    /// Seed of the truth, the contacts and every replica.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Folder for the records and figures (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Leave out DIR/run.mcap (the run as Foxglove messages).
    #[arg(long)]
    pub no_mcap: bool,
}

pub fn run(args: &RunArgs) -> Result<()> {
    let scenario = args.scenario.load()?;
    let started = Instant::now();
    let mission =
        Arc::new(auvnet_nodes::frame::mission(&scenario).context("building the mission")?);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    let progress = progress_bar(scenario.scans, "scans");
    // The recording's per-scan clouds, taken from the replicas as the engine goes (the
    // outcome keeps only the snapshots).
    let per_scan = if args.no_mcap {
        0
    } else {
        scenario.recording.particles_per_scan
    };
    let mut clouds = Vec::new();
    let outcome = engine::run_observed(
        &scenario,
        mission.clone(),
        args.strategy,
        args.seed,
        |record, agents| {
            progress.inc(1);
            if per_scan > 0 && !scenario.report.snapshot_scans.contains(&record.scan) {
                clouds.extend(
                    agents
                        .iter()
                        .map(|a| engine::cloud(record.scan, a, per_scan)),
                );
            }
        },
    )?;
    progress.finish_and_clear();
    let scan_links: Vec<_> = outcome
        .scan_links
        .iter()
        .map(|(scan, links)| auvnet_report::view::ScanLinks {
            scan: *scan,
            links: links.clone(),
        })
        .collect();

    auvnet_report::write_run(
        &args.out,
        &RunFiles {
            scenario: &scenario,
            strategy: args.strategy,
            seed: args.seed,
            records: &outcome.records,
            snapshots: &outcome.snapshots,
            clouds: &clouds,
            mission: Some(&mission),
            summary: &outcome.summary,
            links_csv: Some(&links_csv(&scenario, &outcome)),
            scan_links: &scan_links,
            // The engine's own lines are not recorded: it logs nothing per scan.
            logs: &[],
            mcap: !args.no_mcap,
        },
    )?;
    let out = &args.out;
    let s = &outcome.summary;
    eprintln!(
        "{} {} seed {}: declared at scan {}, final presence {:.3}, error after declaration {} ({:.1} s) -> {}",
        scenario.name,
        args.strategy,
        args.seed,
        s.declared_scan.map_or("never".into(), |k| k.to_string()),
        s.final_presence,
        s.position_error_after_declaration_m
            .map_or("-".into(), |e| format!("{e:.0} m")),
        started.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

/// `links.csv`; with the compact frame, each link's row also says how many contacts
/// the sender's frames cut.
fn links_csv(scenario: &Scenario, outcome: &engine::RunOutcome) -> String {
    use auvnet_science::link::{self, Encoding};
    let compact = scenario
        .link
        .as_ref()
        .is_some_and(|l| l.encoding == Encoding::Compact);
    if compact {
        link::links_csv_with_cut(&outcome.links, &outcome.cut_contacts)
    } else {
        link::links_csv(&outcome.links)
    }
}

fn progress_bar(length: u64, unit: &str) -> ProgressBar {
    // indicatif draws only on a terminal: piped output stays clean.
    let bar = ProgressBar::new(length);
    if let Ok(style) =
        ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {unit} {{elapsed}}"))
    {
        bar.set_style(style);
    }
    bar
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Runs per strategy, with seeds seed .. seed + runs - 1 (the same seeds for every strategy).
    #[arg(long, default_value_t = 100)]
    pub runs: u64,
    /// Comma-separated strategies.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cnet,cmnet,ncnet,coordinated"
    )]
    pub strategies: Vec<Strategy>,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Declaration thresholds to report besides the scenario's own, comma-separated (the
    /// scenario's rule, judged on the same runs).
    #[arg(long, value_delimiter = ',')]
    pub thresholds: Vec<f64>,
    /// Declaration rules to report besides the scenario's own, comma-separated: first,
    /// sustained:M, quorum:K or quorum:KxM (K replicas for M scans), at the scenario's
    /// threshold or at their own with @T (sustained:3@0.9).
    #[arg(long, value_delimiter = ',')]
    pub rules: Vec<String>,
    /// Also runs every run's target-absent twin (the same seed, the same clutter, no
    /// target): sweep.json then gives the probability of a false declaration by each scan,
    /// and operating.png the operating characteristic of each strategy.
    #[arg(long)]
    pub absent: bool,
    /// Runs the sweep once per value of one numeric setting, e.g.
    /// link.drop_percentage=0,20,40: sweep.json gets a `points` list and the figures
    /// `vary_*.png` show the statistics against the setting.
    #[arg(long, value_name = "KEY=V1,V2,...")]
    pub vary: Option<String>,
    /// Runs only the I-th of N disjoint parts of the sweep (0 <= I < N; run k of the run
    /// list, see runs.csv's order, is in part k mod N) and writes them to shard.json in
    /// --out; `auvnet sweep-merge` joins the N parts into the sweep's files.
    #[arg(long, value_name = "I/N", value_parser = crate::shard::parse_part)]
    pub shard: Option<crate::shard::Part>,
    /// Folder for sweep.json, runs.csv, timing.json and the figures (with --shard, shard.json).
    #[arg(long)]
    pub out: PathBuf,
}

/// The statistics of one strategy over the runs of a sweep.
#[derive(Debug, Serialize)]
struct StrategyStats {
    /// Runs that declared the target by the last scan, over all runs.
    declared_fraction: f64,
    /// Quartiles of the declaration scan over all runs, a run that never declares counting
    /// as later than any scan; `null` where that quantile falls on such runs.
    declared_scan_median: Option<f64>,
    declared_scan_q1: Option<f64>,
    declared_scan_q3: Option<f64>,
    /// The percentile-bootstrap 95% interval of that median (a bound of `null`: never).
    declared_scan_median_ci95: Option<[Option<f64>; 2]>,
    /// The Wilson 95% interval of `declared_fraction`.
    declared_fraction_ci95: Option<[f64; 2]>,
    /// Median over the declaring runs of their mean position error after declaration.
    position_error_median_m: Option<f64>,
    /// Runs whose declaration was within report.on_target_radius_m of the target, over all
    /// runs (absent without a radius).
    #[serde(skip_serializing_if = "Option::is_none")]
    declared_on_target_fraction: Option<f64>,
    /// The Wilson 95% interval of `declared_on_target_fraction`.
    #[serde(skip_serializing_if = "Option::is_none")]
    declared_on_target_fraction_ci95: Option<[f64; 2]>,
    /// The median over all runs of the scan of a declaration on the target (within the
    /// radius, while present), a run without one counting as later than any scan.
    correct_declaration_scan_median: Option<f64>,
    /// The percentile-bootstrap 95% interval of that median (a bound of `null`: never).
    correct_declaration_scan_median_ci95: Option<[Option<f64>; 2]>,
    /// Median over all runs of the first scan at which any AUV heard the target.
    first_detection_scan_median: Option<f64>,
    /// Mean number of scans at which two or more AUVs heard the target.
    multiple_detection_scans_mean: f64,
    /// Median over all runs of their replica divergence (the largest difference in
    /// presence between two replicas, averaged over the scans).
    replica_divergence_median: Option<f64>,
    /// Median over the runs of their median distance between replicas' posterior means.
    replica_position_divergence_median_m: Option<f64>,
    declared_runs: usize,
    /// Declarations made while the target was absent.
    false_declarations: usize,
    runs: usize,
    /// With --absent: the target-absent twins that declared by the last scan, over all
    /// twins.
    #[serde(skip_serializing_if = "Option::is_none")]
    false_declaration_fraction: Option<f64>,
    /// With --absent: the Wilson 95% interval of `false_declaration_fraction`.
    #[serde(skip_serializing_if = "Option::is_none")]
    false_declaration_fraction_ci95: Option<[f64; 2]>,
    /// With --absent: the twins that declared by each scan 1, 2, ..., over all twins.
    #[serde(skip_serializing_if = "Option::is_none")]
    false_declaration_by_scan: Option<Vec<f64>>,
}

type StatsByStrategy = std::collections::BTreeMap<String, StrategyStats>;

/// One point of a strategy's operating characteristic: a threshold of the scenario's
/// rule, how often its target-absent twins declare, how soon its runs declare correctly.
#[derive(Debug, Serialize)]
struct OperatingPoint {
    threshold: f64,
    false_declaration_fraction: f64,
    correct_declaration_scan_median: Option<f64>,
    declared_on_target_fraction: Option<f64>,
}

#[derive(Debug, Serialize)]
struct SweepReport {
    scenario: String,
    runs: u64,
    first_seed: u64,
    scans: u64,
    /// The scenario's rule, which `strategies` is computed with.
    declaration: DeclarationConfig,
    /// Its threshold (also in `declaration`).
    declaration_threshold: f64,
    /// Whether target-absent twins were run (--absent).
    absent_twins: bool,
    strategies: StatsByStrategy,
    /// The same runs judged with the extra thresholds of --thresholds.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    by_threshold: std::collections::BTreeMap<String, StatsByStrategy>,
    /// The same runs judged with the extra rules of --rules.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    by_rule: std::collections::BTreeMap<String, StatsByStrategy>,
    /// Every pair of strategies on the same seeds, under the scenario's rule.
    paired: Vec<PairedComparison>,
    /// The same under each extra rule of --rules.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    paired_by_rule: std::collections::BTreeMap<String, Vec<PairedComparison>>,
    /// What the paired comparison measures.
    paired_measure: &'static str,
    /// With --absent: each strategy's operating characteristic.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    operating: std::collections::BTreeMap<String, Vec<OperatingPoint>>,
    /// With --vary: the same statistics for each value of the varied setting
    /// (`strategies` above is the scenario as given).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    points: Vec<PointReport>,
}

#[derive(Debug, Serialize)]
struct PointReport {
    key: String,
    /// The value as given: a number when it reads as one.
    value: serde_json::Value,
    strategies: StatsByStrategy,
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    by_threshold: std::collections::BTreeMap<String, StatsByStrategy>,
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    by_rule: std::collections::BTreeMap<String, StatsByStrategy>,
    paired: Vec<PairedComparison>,
}

/// What the paired comparison of two strategies measures, per seed.
const PAIRED_MEASURE: &str = "the scan of a declaration on the target (within report.on_target_radius_m, while present) under the scenario's rule; a run without one is censored: it counts as censored_at_scan (scans + 1), and a_censored, b_censored and censored_pairs say how many runs and pairs were";

/// The most runs per strategy a sweep takes: more than any study on one machine needs,
/// few enough that the list of runs fits in memory.
const MAX_SWEEP_RUNS: u64 = 1_000_000;

/// The thresholds of the operating characteristic (besides --thresholds).
const OPERATING_THRESHOLDS: [f64; 12] = [
    0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999, 0.9999,
];

/// `KEY=V1,V2,...` of --vary.
fn parse_vary(text: &str) -> Result<(String, Vec<String>)> {
    let Some((key, values)) = text.split_once('=') else {
        bail!("--vary {text}: expected KEY=V1,V2,...");
    };
    let key = key.trim();
    let values: Vec<String> = values
        .split(',')
        .map(|v| v.trim().to_string())
        .filter(|v| !v.is_empty())
        .collect();
    if key.is_empty() || values.is_empty() {
        bail!("--vary {text}: expected KEY=V1,V2,...");
    }
    Ok((key.to_string(), values))
}

/// The ways one scenario's runs are judged: its own rule first, then the extra thresholds,
/// the extra rules, and (with twins) the operating characteristic's thresholds.
struct Judges {
    all: Vec<DeclarationConfig>,
    thresholds: Vec<(String, usize)>,
    rules: Vec<(String, usize)>,
    operating: Vec<usize>,
}

impl Judges {
    fn new(scenario: &Scenario, args: &SweepPlan) -> Result<Self> {
        let own = scenario.declaration;
        let mut all = vec![own];
        let mut index_of = |config: DeclarationConfig| match all.iter().position(|c| *c == config) {
            Some(i) => i,
            None => {
                all.push(config);
                all.len() - 1
            }
        };
        let thresholds = args
            .thresholds
            .iter()
            .map(|&t| (t.to_string(), index_of(own.at(t))))
            .collect();
        let mut rules = Vec::new();
        for text in &args.rules {
            let config = DeclarationConfig::parse(text, own.threshold)
                .map_err(|e| anyhow::anyhow!("--rules {e}"))?;
            config
                .validate(scenario.auvs.len(), scenario.scans)
                .map_err(|e| anyhow::anyhow!("--rules {text}: {e}"))?;
            rules.push((config.label_at(), index_of(config)));
        }
        let operating = if args.absent {
            let mut grid: Vec<f64> = OPERATING_THRESHOLDS.to_vec();
            grid.extend(&args.thresholds);
            grid.push(own.threshold);
            grid.sort_by(f64::total_cmp);
            grid.dedup();
            grid.into_iter().map(|t| index_of(own.at(t))).collect()
        } else {
            Vec::new()
        };
        Ok(Self {
            all,
            thresholds,
            rules,
            operating,
        })
    }
}

/// One run of a sweep: its scenario, strategy, seed, and whether it is a target-absent twin.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Job {
    pub scenario: usize,
    pub strategy: Strategy,
    pub seed: u64,
    pub absent: bool,
}

/// Everything a sweep's results depend on, and nothing else: the resolved scenarios (not
/// the file's path or the --set spelling, so that the same sweep launched from two
/// machines' checkouts is the same sweep), the seeds, strategies and judgements. Its shards
/// carry it, and `sweep-merge` works from it alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct SweepPlan {
    /// The auvnet version that ran the sweep: another build may give other bits.
    pub version: String,
    pub runs: u64,
    pub first_seed: u64,
    pub strategies: Vec<Strategy>,
    pub thresholds: Vec<f64>,
    pub rules: Vec<String>,
    pub absent: bool,
    /// The key of --vary.
    pub vary_key: Option<String>,
    /// One scenario per value of --vary, then the scenario as given (value `None`) unless
    /// one of them is it.
    pub scenarios: Vec<(Option<String>, Scenario)>,
    /// Which of `scenarios` is the scenario as given.
    pub base_index: usize,
}

impl SweepPlan {
    /// Checks the arguments and loads every scenario of the sweep, each failing at start
    /// (naming the --vary value) if bad.
    fn from_args(args: &SweepArgs) -> Result<Self> {
        if args.runs == 0 {
            bail!("--runs must be at least 1");
        }
        if args.strategies.is_empty() {
            bail!("--strategies needs at least one strategy");
        }
        // A strategy twice would run the same seeds twice and pair it with itself.
        if let Some((i, s)) = args
            .strategies
            .iter()
            .enumerate()
            .find(|&(i, s)| args.strategies[..i].contains(s))
        {
            bail!(
                "--strategies: {s} is given twice (at positions {} and {})",
                args.strategies
                    .iter()
                    .position(|t| t == s)
                    .map_or(0, |p| p + 1),
                i + 1
            );
        }
        if args.runs > MAX_SWEEP_RUNS {
            bail!(
                "--runs {}: at most {MAX_SWEEP_RUNS} runs per strategy",
                args.runs
            );
        }
        args.seed.checked_add(args.runs - 1).with_context(|| {
            format!(
                "--seed {} --runs {}: the last seed would be past {}",
                args.seed,
                args.runs,
                u64::MAX
            )
        })?;
        for &t in &args.thresholds {
            if !(0.0..1.0).contains(&t) {
                bail!("--thresholds: {t} is not a probability in [0, 1)");
            }
        }
        let base = args.scenario.load()?;
        let vary = args.vary.as_deref().map(parse_vary).transpose()?;
        let mut scenarios: Vec<(Option<String>, Scenario)> = Vec::new();
        if let Some((key, values)) = &vary {
            for value in values {
                let mut sets = args.scenario.all_sets();
                sets.push(format!("{key}={value}"));
                let scenario = load_scenario(&args.scenario.scenario, &sets)
                    .with_context(|| format!("--vary {key}={value}"))?;
                scenarios.push((Some(value.clone()), scenario));
            }
        }
        let base_index = match scenarios.iter().position(|(_, s)| *s == base) {
            Some(i) => i,
            None => {
                scenarios.push((None, base));
                scenarios.len() - 1
            }
        };
        let plan = Self {
            version: env!("CARGO_PKG_VERSION").to_string(),
            runs: args.runs,
            first_seed: args.seed,
            strategies: args.strategies.clone(),
            thresholds: args.thresholds.clone(),
            rules: args.rules.clone(),
            absent: args.absent,
            vary_key: vary.map(|(key, _)| key),
            scenarios,
            base_index,
        };
        plan.judges()?;
        Ok(plan)
    }

    /// What `from_args` checks of the numbers, for a plan read back from a shard.
    pub fn check(&self) -> Result<()> {
        ensure!(
            (1..=MAX_SWEEP_RUNS).contains(&self.runs),
            "runs {} is not in 1..={MAX_SWEEP_RUNS}",
            self.runs
        );
        ensure!(
            self.first_seed.checked_add(self.runs - 1).is_some(),
            "first_seed {} with {} runs goes past {}",
            self.first_seed,
            self.runs,
            u64::MAX
        );
        ensure!(!self.strategies.is_empty(), "strategies is empty");
        ensure!(
            self.base_index < self.scenarios.len(),
            "base_index {} with {} scenarios",
            self.base_index,
            self.scenarios.len()
        );
        self.judges().map(|_| ())
    }

    fn base(&self) -> &Scenario {
        &self.scenarios[self.base_index].1
    }

    fn judges(&self) -> Result<Vec<Judges>> {
        self.scenarios
            .iter()
            .map(|(_, s)| Judges::new(s, self))
            .collect()
    }

    /// The sweep's run list, in the order of runs.csv: by scenario, strategy, seed, and
    /// each run before its twin. Shards split this list.
    pub fn jobs(&self) -> Vec<Job> {
        let last_seed = self.first_seed + (self.runs - 1); // checked in from_args
        (0..self.scenarios.len())
            .flat_map(|scenario| {
                self.strategies.iter().flat_map(move |&strategy| {
                    (self.first_seed..=last_seed).flat_map(move |seed| {
                        [false, true]
                            .into_iter()
                            .filter(|&absent| !absent || self.absent)
                            .map(move |absent| Job {
                                scenario,
                                strategy,
                                seed,
                                absent,
                            })
                    })
                })
            })
            .collect()
    }

    /// How many ways run `job` is judged (one summary each).
    pub fn judgements(&self, job: &Job) -> Result<usize> {
        Ok(Judges::new(&self.scenarios[job.scenario].1, self)?
            .all
            .len())
    }

    /// Whether `summary` is of run `job` (its strategy and seed).
    pub fn is_of(job: &Job, summary: &RunSummary) -> bool {
        summary.strategy == job.strategy && summary.seed == job.seed
    }
}

/// Runs `jobs` of `plan` on every core; for each, one summary per judge, all from the
/// same records.
fn run_jobs(plan: &SweepPlan, jobs: &[Job]) -> Result<Vec<Vec<RunSummary>>> {
    let missions = plan
        .scenarios
        .iter()
        .map(|(_, s)| auvnet_nodes::frame::mission(s).map(Arc::new))
        .collect::<Result<Vec<_>, _>>()
        .context("building the mission")?;
    // Each twin is its scenario with no target: the world draws the same clutter from the
    // same seed, and the mission (what the AUVs know) is the same.
    let twins: Vec<Scenario> = plan
        .scenarios
        .iter()
        .map(|(_, s)| {
            let mut twin = s.clone();
            twin.truth.appears_at_scan = None;
            twin
        })
        .collect();
    let judges = plan.judges()?;
    let progress = progress_bar(jobs.len() as u64, "runs");
    let summaries = jobs
        .par_iter()
        .map(|job| {
            let scenario = if job.absent {
                &twins[job.scenario]
            } else {
                &plan.scenarios[job.scenario].1
            };
            let mission = missions[job.scenario].clone();
            let outcome = engine::run(scenario, mission, job.strategy, job.seed, |_| {});
            progress.inc(1);
            outcome.map(|o| {
                judges[job.scenario]
                    .all
                    .iter()
                    .map(|d| {
                        engine::summarize(
                            &scenario.name,
                            job.strategy,
                            job.seed,
                            d,
                            scenario.auvs.len(),
                            &o.records,
                        )
                    })
                    .collect()
            })
        })
        .collect::<Result<_, _>>()?;
    progress.finish_and_clear();
    Ok(summaries)
}

/// How long a sweep's runs took, on how many threads: `timing.json`, apart from
/// sweep.json so that sweep.json is the same file however and wherever the sweep ran.
#[derive(Debug, Serialize)]
pub(crate) struct Timing {
    /// Wall time of the runs (for a merged sweep, the sum over its shards).
    pub elapsed_s: f64,
    /// Threads of the run pool (for a merged sweep, its shards' largest).
    pub threads: usize,
    /// For a merged sweep, each shard's.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub shards: Vec<ShardTiming>,
}

#[derive(Debug, Serialize)]
pub(crate) struct ShardTiming {
    pub shard: usize,
    pub runs: usize,
    pub elapsed_s: f64,
    pub threads: usize,
}

pub fn sweep(args: &SweepArgs) -> Result<()> {
    let plan = SweepPlan::from_args(args)?;
    let started = Instant::now();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let jobs = plan.jobs();
    if let Some(part) = args.shard {
        let indices = part.indices(jobs.len());
        let mine: Vec<Job> = indices.iter().map(|&k| jobs[k]).collect();
        let summaries = run_jobs(&plan, &mine)?;
        let path = crate::shard::write(
            &args.out,
            part,
            &plan,
            indices.into_iter().zip(summaries).collect(),
            started.elapsed().as_secs_f64(),
            rayon::current_num_threads(),
        )?;
        eprintln!(
            "shard {part}: {} of the sweep's {} runs -> {} (join the shards with auvnet sweep-merge)",
            mine.len(),
            jobs.len(),
            path.display()
        );
        return Ok(());
    }
    let summaries = run_jobs(&plan, &jobs)?;
    let timing = Timing {
        elapsed_s: started.elapsed().as_secs_f64(),
        threads: rayon::current_num_threads(),
        shards: Vec::new(),
    };
    write_sweep(&plan, &jobs, &summaries, &timing, &args.out)
}

/// sweep.json, runs.csv, timing.json and the figures of the runs `jobs` of `plan` (the whole
/// run list, in its order) with their `summaries`; prints the table.
pub(crate) fn write_sweep(
    plan: &SweepPlan,
    jobs: &[Job],
    summaries: &[Vec<RunSummary>],
    timing: &Timing,
    out: &Path,
) -> Result<()> {
    let judges = plan.judges()?;
    let scenarios = &plan.scenarios;
    let base_index = plan.base_index;
    let base = plan.base();
    // The summaries of one scenario's runs of one strategy under judge `j`, seed by seed.
    let runs_of = |index: usize, strategy: Strategy, j: usize, absent: bool| -> Vec<&RunSummary> {
        jobs.iter()
            .zip(summaries)
            .filter(|(job, _)| {
                job.scenario == index && job.strategy == strategy && job.absent == absent
            })
            .map(|(_, per_judge)| &per_judge[j])
            .collect()
    };
    let stats_of = |index: usize, j: usize| -> StatsByStrategy {
        let scenario = &scenarios[index].1;
        plan.strategies
            .iter()
            .map(|&strategy| {
                let present = runs_of(index, strategy, j, false);
                let twins = plan.absent.then(|| runs_of(index, strategy, j, true));
                let stats = strategy_stats(
                    &present,
                    twins.as_deref(),
                    scenario.report.on_target_radius_m,
                    scenario.scans,
                    plan.first_seed,
                );
                (strategy.name().to_string(), stats)
            })
            .collect()
    };
    let named = |index: usize, list: &[(String, usize)]| {
        list.iter()
            .map(|(name, j)| (name.clone(), stats_of(index, *j)))
            .collect()
    };
    let paired_of = |index: usize, j: usize| -> Vec<PairedComparison> {
        let scenario = &scenarios[index].1;
        // A run without a declaration on the target has no scan: the comparison counts it
        // at scans + 1 (later than any) and says how many it so counted.
        let censored_at = scenario.scans as f64 + 1.0;
        let measure = |strategy: Strategy| -> Vec<Option<f64>> {
            runs_of(index, strategy, j, false)
                .iter()
                .map(|r| {
                    let k = correct_declaration_scan(
                        r,
                        scenario.report.on_target_radius_m,
                        scenario.scans,
                    );
                    (k < censored_at).then_some(k)
                })
                .collect()
        };
        let mut paired = Vec::new();
        for (i, &a) in plan.strategies.iter().enumerate() {
            for &b in &plan.strategies[i + 1..] {
                let pairs: Vec<_> = measure(a).into_iter().zip(measure(b)).collect();
                paired.push(stats::compare(
                    a.name(),
                    b.name(),
                    &pairs,
                    censored_at,
                    plan.first_seed,
                ));
            }
        }
        paired
    };

    // The declared fraction by scan, per strategy, for the base scenario and each threshold.
    let base_judges = &judges[base_index];
    let mut figure_judges = vec![(String::new(), 0)];
    figure_judges.extend(
        base_judges
            .thresholds
            .iter()
            .map(|(t, j)| (format!("_q{t}"), *j)),
    );
    for (suffix, j) in &figure_judges {
        let curves: Vec<(String, Vec<f64>)> = plan
            .strategies
            .iter()
            .map(|&strategy| {
                (
                    strategy.name().to_string(),
                    declared_by_scan(&runs_of(base_index, strategy, *j, false), base.scans),
                )
            })
            .collect();
        let title = if suffix.is_empty() {
            String::new()
        } else {
            format!(", declared at q > {}", base_judges.all[*j].threshold)
        };
        figures::declared_fraction(
            &curves,
            base.scans,
            &format!("{}: {} runs per strategy{title}", base.name, plan.runs),
            &out.join(format!("declared_fraction{suffix}.png")),
        )?;
    }

    // The operating characteristic: each strategy's curve over the thresholds.
    let operating: std::collections::BTreeMap<String, Vec<OperatingPoint>> = if plan.absent {
        plan.strategies
            .iter()
            .map(|&strategy| {
                let points = base_judges
                    .operating
                    .iter()
                    .map(|&j| {
                        let present = runs_of(base_index, strategy, j, false);
                        let twins = runs_of(base_index, strategy, j, true);
                        let s = strategy_stats(
                            &present,
                            Some(&twins),
                            base.report.on_target_radius_m,
                            base.scans,
                            plan.first_seed,
                        );
                        OperatingPoint {
                            threshold: base_judges.all[j].threshold,
                            false_declaration_fraction: s.false_declaration_fraction.unwrap_or(0.0),
                            correct_declaration_scan_median: s.correct_declaration_scan_median,
                            declared_on_target_fraction: s.declared_on_target_fraction,
                        }
                    })
                    .collect();
                (strategy.name().to_string(), points)
            })
            .collect()
    } else {
        Default::default()
    };
    if plan.absent {
        let curves: Vec<figures::Curve> = operating
            .iter()
            .map(|(name, points)| {
                (
                    name.clone(),
                    points
                        .iter()
                        .map(|p| {
                            (
                                p.false_declaration_fraction,
                                p.correct_declaration_scan_median,
                            )
                        })
                        .collect(),
                )
            })
            .collect();
        figures::against_setting(
            &curves,
            "probability of a false declaration by the last scan (target-absent twins)",
            "median scan of a correct declaration",
            &format!(
                "{}: {} runs per strategy, rule {}, thresholds {} to {}",
                base.name,
                plan.runs,
                base.declaration.label(),
                OPERATING_THRESHOLDS[0],
                OPERATING_THRESHOLDS[OPERATING_THRESHOLDS.len() - 1]
            ),
            &out.join("operating.png"),
        )?;
    }

    let points: Vec<PointReport> = match &plan.vary_key {
        None => Vec::new(),
        Some(key) => scenarios
            .iter()
            .enumerate()
            .filter_map(|(i, (value, _))| value.as_ref().map(|v| (i, v)))
            .map(|(i, value)| PointReport {
                key: key.clone(),
                value: value
                    .parse::<f64>()
                    .ok()
                    .and_then(|v| serde_json::Number::from_f64(v).map(serde_json::Value::Number))
                    .unwrap_or_else(|| serde_json::Value::String(value.clone())),
                strategies: stats_of(i, 0),
                by_threshold: named(i, &judges[i].thresholds),
                by_rule: named(i, &judges[i].rules),
                paired: paired_of(i, 0),
            })
            .collect(),
    };
    if let Some(key) = &plan.vary_key {
        vary_figures(key, &points, &plan.strategies, &base.name, plan.runs, out)?;
    }
    let report = SweepReport {
        scenario: base.name.clone(),
        runs: plan.runs,
        first_seed: plan.first_seed,
        scans: base.scans,
        declaration: base.declaration,
        declaration_threshold: base.declaration.threshold,
        absent_twins: plan.absent,
        strategies: stats_of(base_index, 0),
        by_threshold: named(base_index, &base_judges.thresholds),
        by_rule: named(base_index, &base_judges.rules),
        paired: paired_of(base_index, 0),
        paired_by_rule: base_judges
            .rules
            .iter()
            .map(|(name, j)| (name.clone(), paired_of(base_index, *j)))
            .collect(),
        paired_measure: PAIRED_MEASURE,
        operating,
        points,
    };
    write_json(&out.join("sweep.json"), &report)?;
    write_json(&out.join("timing.json"), timing)?;
    let values: Vec<Option<&str>> = scenarios.iter().map(|(v, _)| v.as_deref()).collect();
    let mut all: Vec<(Option<&str>, &Job, &RunSummary)> = Vec::new();
    for (job, per_judge) in jobs.iter().zip(summaries) {
        let judged = &judges[job.scenario];
        let listed = std::iter::once(0)
            .chain(judged.thresholds.iter().map(|(_, j)| *j))
            .chain(judged.rules.iter().map(|(_, j)| *j));
        for j in listed {
            all.push((values[job.scenario], job, &per_judge[j]));
        }
    }
    write_file(&out.join("runs.csv"), &runs_csv(&all))?;
    print!("{}", sweep_table(&report, timing));
    Ok(())
}

/// `vary_declared_scan.png`, `vary_position_error.png` and `vary_divergence.png`: the
/// statistics of each point against the varied setting (numeric values only).
fn vary_figures(
    key: &str,
    points: &[PointReport],
    strategies: &[Strategy],
    scenario: &str,
    runs: u64,
    out: &Path,
) -> Result<()> {
    // The scenario's threshold, then each extra one (`_q<threshold>` in the file name).
    let mut judged: Vec<(String, Vec<Option<&StatsByStrategy>>)> = vec![(
        String::new(),
        points.iter().map(|p| Some(&p.strategies)).collect(),
    )];
    let extra: std::collections::BTreeSet<&String> =
        points.iter().flat_map(|p| p.by_threshold.keys()).collect();
    for threshold in extra {
        judged.push((
            format!("_q{threshold}"),
            points
                .iter()
                .map(|p| p.by_threshold.get(threshold))
                .collect(),
        ));
    }
    let numeric: Vec<(usize, f64)> = points
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.value.as_f64().map(|v| (i, v)))
        .collect();
    if numeric.len() < points.len() {
        eprintln!("--vary {key}: values that are not numbers are left out of the figures");
    }
    type Statistic = fn(&StrategyStats) -> Option<f64>;
    let figures: [(&str, &str, Statistic); 3] = [
        ("vary_declared_scan.png", "declaration scan (median)", |s| {
            s.declared_scan_median
        }),
        (
            "vary_position_error.png",
            "position error after declaration (median, m)",
            |s| s.position_error_median_m,
        ),
        (
            "vary_divergence.png",
            "replica divergence in presence (median)",
            |s| s.replica_divergence_median,
        ),
    ];
    for (suffix, stats) in &judged {
        for (file, y_desc, stat) in figures {
            if !suffix.is_empty() && file == "vary_divergence.png" {
                continue; // the same at every threshold
            }
            let series: Vec<figures::Curve> = strategies
                .iter()
                .map(|strategy| {
                    let name = strategy.name().to_string();
                    let curve = numeric
                        .iter()
                        .map(|&(i, v)| (v, stats[i].and_then(|s| s.get(&name)).and_then(stat)))
                        .collect();
                    (name, curve)
                })
                .collect();
            let threshold = suffix
                .strip_prefix("_q")
                .map_or(String::new(), |t| format!(", declared at q > {t}"));
            figures::against_setting(
                &series,
                key,
                y_desc,
                &format!("{scenario}: {runs} runs per strategy and value{threshold}"),
                &out.join(file.replace(".png", &format!("{suffix}.png"))),
            )?;
        }
    }
    Ok(())
}

/// Linear-interpolated quantile of sorted values (`f64::INFINITY` for never).
fn quantile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let position = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    let value = sorted[lo] + (sorted[hi] - sorted[lo]) * (position - lo as f64);
    value.is_finite().then_some(value)
}

/// The scan of `run`'s declaration if it was on the target (within `radius`, while the
/// target was present), else `scans + 1`: later than any scan.
fn correct_declaration_scan(run: &RunSummary, radius: Option<f64>, scans: u64) -> f64 {
    let on_target = run.declaration_correct == Some(true)
        && match radius {
            Some(radius) => run.declaration_error_m.is_some_and(|e| e <= radius),
            None => true,
        };
    match run.declared_scan {
        Some(scan) if on_target => scan as f64,
        _ => scans as f64 + 1.0,
    }
}

fn strategy_stats(
    runs: &[&RunSummary],
    twins: Option<&[&RunSummary]>,
    on_target_radius_m: Option<f64>,
    scans_per_run: u64,
    seed: u64,
) -> StrategyStats {
    let mut scans: Vec<f64> = runs
        .iter()
        .map(|r| r.declared_scan.map_or(f64::INFINITY, |k| k as f64))
        .collect();
    scans.sort_by(f64::total_cmp);
    let mut correct: Vec<f64> = runs
        .iter()
        .map(|r| {
            let k = correct_declaration_scan(r, on_target_radius_m, scans_per_run);
            if k > scans_per_run as f64 {
                f64::INFINITY
            } else {
                k
            }
        })
        .collect();
    correct.sort_by(f64::total_cmp);
    let mut errors: Vec<f64> = runs
        .iter()
        .filter_map(|r| r.position_error_after_declaration_m)
        .collect();
    errors.sort_by(f64::total_cmp);
    let declared = runs.iter().filter(|r| r.declared_scan.is_some()).count();
    let on_target = on_target_radius_m.map(|radius| {
        runs.iter()
            .filter(|r| r.declaration_error_m.is_some_and(|e| e <= radius))
            .count()
    });
    let false_declared = twins.map(|t| {
        (
            t.iter().filter(|r| r.declared_scan.is_some()).count(),
            t.len(),
        )
    });
    StrategyStats {
        declared_fraction: declared as f64 / runs.len().max(1) as f64,
        declared_scan_median: quantile(&scans, 0.5),
        declared_scan_median_ci95: median_interval(&scans, seed),
        declared_fraction_ci95: stats::wilson_interval95(declared, runs.len()),
        declared_scan_q1: quantile(&scans, 0.25),
        declared_scan_q3: quantile(&scans, 0.75),
        position_error_median_m: quantile(&errors, 0.5),
        declared_on_target_fraction: on_target.map(|k| k as f64 / runs.len().max(1) as f64),
        declared_on_target_fraction_ci95: on_target
            .and_then(|k| stats::wilson_interval95(k, runs.len())),
        correct_declaration_scan_median: quantile(&correct, 0.5),
        correct_declaration_scan_median_ci95: median_interval(&correct, seed),
        first_detection_scan_median: {
            let mut first: Vec<f64> = runs
                .iter()
                .map(|r| r.first_detection_scan.map_or(f64::INFINITY, |k| k as f64))
                .collect();
            first.sort_by(f64::total_cmp);
            quantile(&first, 0.5)
        },
        multiple_detection_scans_mean: runs
            .iter()
            .map(|r| r.multiple_detection_scans as f64)
            .sum::<f64>()
            / runs.len().max(1) as f64,
        replica_divergence_median: {
            let mut d: Vec<f64> = runs
                .iter()
                .map(|r| r.replica_presence_divergence_mean)
                .collect();
            d.sort_by(f64::total_cmp);
            quantile(&d, 0.5)
        },
        replica_position_divergence_median_m: {
            let mut d: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.replica_position_divergence_median_m)
                .collect();
            d.sort_by(f64::total_cmp);
            quantile(&d, 0.5)
        },
        declared_runs: declared,
        false_declarations: runs
            .iter()
            .filter(|r| r.declaration_correct == Some(false))
            .count(),
        runs: runs.len(),
        false_declaration_fraction: false_declared.map(|(k, n)| k as f64 / n.max(1) as f64),
        false_declaration_fraction_ci95: false_declared
            .and_then(|(k, n)| stats::wilson_interval95(k, n)),
        false_declaration_by_scan: twins.map(|t| declared_by_scan(t, scans_per_run)),
    }
}

/// The percentile-bootstrap 95% interval of the median of `values` (never as infinity),
/// each bound `None` where it falls on never.
fn median_interval(values: &[f64], seed: u64) -> Option<[Option<f64>; 2]> {
    stats::bootstrap_median_interval(values, 0.95, stats::BOOTSTRAP_RESAMPLES, seed)
        .map(|(lo, hi)| [lo.is_finite().then_some(lo), hi.is_finite().then_some(hi)])
}

/// The fraction of runs declared at or before each scan 1..=scans.
fn declared_by_scan(runs: &[&RunSummary], scans: u64) -> Vec<f64> {
    (1..=scans)
        .map(|k| {
            runs.iter()
                .filter(|r| r.declared_scan.is_some_and(|d| d <= k))
                .count() as f64
                / runs.len().max(1) as f64
        })
        .collect()
}

/// One row per run and judgement (the scenario's rule, each extra threshold and rule);
/// `varied` is the --vary value of the run's point, `target` whether the target was there
/// (`absent` for a twin).
fn runs_csv(summaries: &[(Option<&str>, &Job, &RunSummary)]) -> String {
    let mut csv = String::from(
        "varied,strategy,seed,declaration_threshold,declared_scan,declared_by,declaration_correct,final_presence,\
         position_error_after_declaration_m,declaration_error_m,replica_presence_divergence_mean,\
         declaration_rule,target\n",
    );
    for (varied, job, s) in summaries {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{:.6},{},{},{:.6},{},{}",
            varied.unwrap_or_default(),
            s.strategy,
            s.seed,
            s.declaration_threshold,
            s.declared_scan.map_or(String::new(), |k| k.to_string()),
            s.declared_by.map_or(String::new(), |a| a.to_string()),
            s.declaration_correct
                .map_or(String::new(), |c| c.to_string()),
            s.final_presence,
            s.position_error_after_declaration_m
                .map_or(String::new(), |e| format!("{e:.2}")),
            s.declaration_error_m
                .map_or(String::new(), |e| format!("{e:.2}")),
            s.replica_presence_divergence_mean,
            s.declaration.label(),
            if job.absent { "absent" } else { "present" },
        );
    }
    csv
}

fn sweep_table(report: &SweepReport, timing: &Timing) -> String {
    let shards = match timing.shards.len() {
        0 => String::new(),
        n => format!(" in {n} shards"),
    };
    let mut text = format!(
        "{} runs per strategy of {} ({:.0} s on {} threads{shards})\n",
        report.runs, report.scenario, timing.elapsed_s, timing.threads
    );
    let own = format!(
        "{} at q > {}",
        report.declaration.label(),
        report.declaration.threshold
    );
    let thresholds = std::iter::once((own, &report.strategies))
        .chain(
            report
                .by_threshold
                .iter()
                .map(|(t, s)| (format!("{} at q > {t}", report.declaration.label()), s)),
        )
        .chain(report.by_rule.iter().map(|(rule, s)| (rule.clone(), s)));
    for (judged, strategies) in thresholds {
        text += &stats_table(&judged, strategies);
    }
    if !report.paired.is_empty() {
        text += "paired (a - b, scan of a declaration on the target)\n";
        for p in &report.paired {
            let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:+.1}"));
            let _ = writeln!(
                text,
                "{:>12} - {:<12} median {:>6} ci95 [{}, {}]  a wins {:>3.0}%  b wins {:>3.0}%  wilcoxon p {:.3}  censored pairs {}/{}",
                p.a,
                p.b,
                fmt(p.median_difference_scans),
                fmt(p.ci95.map(|c| c[0])),
                fmt(p.ci95.map(|c| c[1])),
                100.0 * p.a_wins_fraction,
                100.0 * p.b_wins_fraction,
                p.wilcoxon_p,
                p.censored_pairs,
                p.seeds
            );
        }
    }
    for point in &report.points {
        text += &format!("\n{} = {}: ", point.key, point.value);
        text += &stats_table(
            &format!(
                "{} at q > {}",
                report.declaration.label(),
                report.declaration.threshold
            ),
            &point.strategies,
        );
    }
    text
}

fn stats_table(judged: &str, strategies: &StatsByStrategy) -> String {
    let fmt = |v: Option<f64>| v.map_or("never".to_string(), |v| format!("{v:.1}"));
    let mut table = format!(
        "declared by {judged}\n{:<12} {:>9} {:>10} {:>8} {:>8} {:>8} {:>12} {:>7} {:>10}\n",
        "strategy",
        "declared",
        "on target",
        "q1",
        "median",
        "q3",
        "error med m",
        "false",
        "divergence"
    );
    for (name, s) in strategies {
        // With twins, the share of them that declared; without, the count of declarations
        // made while the target was absent.
        let false_declarations = match s.false_declaration_fraction {
            Some(f) => format!("{:.0}%", 100.0 * f),
            None => s.false_declarations.to_string(),
        };
        let _ = writeln!(
            table,
            "{:<12} {:>8.0}% {:>10} {:>8} {:>8} {:>8} {:>12} {:>7} {:>10}",
            name,
            100.0 * s.declared_fraction,
            s.declared_on_target_fraction
                .map_or("-".to_string(), |f| format!("{:.0}%", 100.0 * f)),
            fmt(s.declared_scan_q1),
            fmt(s.declared_scan_median),
            fmt(s.declared_scan_q3),
            s.position_error_median_m
                .map_or("-".to_string(), |e| format!("{e:.0}")),
            false_declarations,
            s.replica_divergence_median
                .map_or("-".to_string(), |d| format!("{d:.3}")),
        );
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_treat_never_as_latest() {
        let sorted = [10.0, 20.0, 30.0, f64::INFINITY, f64::INFINITY];
        assert_eq!(quantile(&sorted, 0.0), Some(10.0));
        assert_eq!(quantile(&sorted, 0.25), Some(20.0));
        assert_eq!(quantile(&sorted, 0.5), Some(30.0));
        assert_eq!(quantile(&sorted, 0.75), None);
        assert_eq!(quantile(&[4.0, 8.0], 0.5), Some(6.0));
        assert_eq!(quantile(&[], 0.5), None);
    }
}
