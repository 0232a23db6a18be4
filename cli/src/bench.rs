//! `auvnet bench filter`: the Bernoulli filter on the workload that
//! `shared/peers/stonesoup_bench.py --mode bernoulli` runs in Stone Soup, timed over
//! predict + update + resample only, printed as JSON.

use std::time::Instant;

use anyhow::{ensure, Context, Result};
use auvnet_science::rng::{stream, Purpose};
use auvnet_science::target::position;
use auvnet_science::{
    declaration, Area, ArrayKind, BernoulliFilter, ClutterModel, ConstantDetection, DetectionModel,
    FilterConfig, Receiver, ReceiverScan, SensorModel, SensorNoise, State, TargetModel, Vec2,
};
use clap::Args;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::Serialize;

#[derive(Debug, Args)]
pub struct FilterBenchArgs {
    /// N, particles kept after each resampling.
    #[arg(long, default_value_t = 10_000)]
    pub particles: usize,
    /// B, measurement-driven birth particles per scan.
    #[arg(long, default_value_t = 1_000)]
    pub births: usize,
    /// Scans per run.
    #[arg(long, default_value_t = 100)]
    pub scans: u64,
    /// Seed of the truth, the contacts and the filter.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Timed runs of the same workload; the median throughput is reported.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Threads the particles are split over (filter.threads): the same results for any.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

/// The Stone Soup workload in auvnet's terms. Stone Soup's sensor measures one-way range r
/// (sigma 5 m, clutter on [0, 2000] m); auvnet's measures the bistatic range, which for a
/// monostatic sensor is b = 2 r. Doubling the range noise and the clutter window poses the
/// same problem: the likelihood ratio f_t / (lambda c) is unchanged by the scaling.
struct Workload {
    target: TargetModel,
    sensor: SensorModel,
    config: FilterConfig,
    /// Where births go when the previous scan had no contact (Stone Soup's backup sampler).
    area: Area,
    receiver: Receiver,
    detection: ConstantDetection,
    initial_truth: State,
}

const ONE_WAY_RANGE_SIGMA_M: f64 = 5.0;
const ONE_WAY_MAX_RANGE_M: f64 = 2000.0;

impl Workload {
    fn new(args: &FilterBenchArgs) -> Result<Self> {
        ensure!(args.particles > 0, "--particles must be at least 1");
        ensure!(
            args.scans >= 50,
            "--scans must be at least 50 (the metrics cover the last 50)"
        );
        ensure!(args.repeat > 0, "--repeat must be at least 1");
        Ok(Self {
            target: TargetModel {
                scan_period_s: 1.0,
                process_noise: 0.05,
                birth_probability: 0.01,
                survival_probability: 0.99,
                initial_presence: 0.5,
            },
            sensor: SensorModel {
                noise: SensorNoise {
                    sigma_range_m: 2.0 * ONE_WAY_RANGE_SIGMA_M,
                    sigma_bearing_deg: 1.0,
                },
                clutter: ClutterModel {
                    mean_count: 5.0,
                    max_range_m: 2.0 * ONE_WAY_MAX_RANGE_M,
                },
            },
            config: FilterConfig {
                particles: args.particles,
                births: args.births,
                uniform_birth_fraction: 0.0,
                birth_velocity_std_mps: 2.0,
                resample_jitter: 0.2,
                gate_sigmas: 6.0,
                threads: args.threads,
            },
            area: Area::new(
                -ONE_WAY_MAX_RANGE_M,
                ONE_WAY_MAX_RANGE_M,
                -ONE_WAY_MAX_RANGE_M,
                ONE_WAY_MAX_RANGE_M,
            )?,
            receiver: Receiver {
                position: Vec2::zeros(),
                heading_rad: 0.0,
                kind: ArrayKind::RangeBearing,
            },
            detection: ConstantDetection::new(0.9)?,
            initial_truth: State::new(500.0, 5.0, 800.0, -3.0),
        })
    }

    /// The true track and every scan's contacts, simulated before any timing.
    fn simulate(&self, seed: u64, scans: u64) -> (Vec<State>, Vec<Vec<ReceiverScan>>) {
        let motion = self.target.sampler();
        let mut truth = Vec::with_capacity(scans as usize);
        let mut x = self.initial_truth;
        let mut data = Vec::with_capacity(scans as usize);
        for scan in 1..=scans {
            x = motion.sample(&x, &mut stream(seed, scan, Purpose::TruthMotion));
            let mut rng = stream(seed, scan, Purpose::Contacts { receiver: 0 });
            let mut target_rng = stream(seed, scan, Purpose::TargetContact { receiver: 0 });
            let drawn = self.receiver.draw_contacts(
                self.receiver.position,
                Some((&x, self.detection.probability)),
                &self.sensor,
                self.detection.blanking_m(),
                &mut target_rng,
                &mut rng,
            );
            truth.push(x);
            data.push(vec![ReceiverScan {
                receiver: self.receiver,
                source: self.receiver.position,
                contacts: drawn.contacts,
            }]);
        }
        (truth, data)
    }

    /// The initial cloud: Gaussian around the true start, std (50 m, 2 m/s) per axis.
    fn initial_particles(&self, seed: u64) -> Vec<State> {
        let mut rng = stream(seed, 0, Purpose::FilterInit);
        let spread = State::new(50.0, 2.0, 50.0, 2.0);
        (0..self.config.particles)
            .map(|_| {
                let n = State::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal));
                self.initial_truth + spread.component_mul(&n)
            })
            .collect()
    }
}

#[derive(Debug, Serialize)]
struct FilterBenchReport {
    particle_scans_per_s: f64,
    /// Counting the birth particles too: (N + B) x scans per second.
    processed_particle_scans_per_s: f64,
    ms_per_scan: f64,
    pos_rmse_last50_m: f64,
    presence_mean_last50: f64,
    declared_scan: Option<u64>,
    particles: usize,
    births: usize,
    scans: u64,
    seed: u64,
    threads: usize,
    repeats: usize,
    elapsed_s_per_run: Vec<f64>,
}

pub fn filter(args: &FilterBenchArgs) -> Result<()> {
    let workload = Workload::new(args)?;
    let (truth, data) = workload.simulate(args.seed, args.scans);
    let mut elapsed = Vec::with_capacity(args.repeat);
    let mut last_run = None;
    for _ in 0..args.repeat {
        let mut filter = BernoulliFilter::from_particles(
            workload.target,
            workload.sensor,
            workload.config,
            workload.area,
            args.seed,
            workload.initial_particles(args.seed),
        )
        .context("building the benchmark filter")?;
        let mut estimates = Vec::with_capacity(data.len());
        let start = Instant::now();
        for (k, scan_data) in data.iter().enumerate() {
            estimates.push(filter.step(k as u64 + 1, scan_data, &workload.detection));
        }
        elapsed.push(start.elapsed().as_secs_f64());
        last_run = Some(estimates);
    }
    let estimates = last_run.expect("at least one repeat");

    let tail = estimates.len() - 50;
    let squared: f64 = estimates[tail..]
        .iter()
        .zip(&truth[tail..])
        .map(|(e, x)| (e.mean_position() - position(x)).norm_squared())
        .sum();
    let presence: f64 = estimates[tail..].iter().map(|e| e.presence).sum();
    let mut sorted = elapsed.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let scans = args.scans as f64;
    let report = FilterBenchReport {
        particle_scans_per_s: args.particles as f64 * scans / median,
        processed_particle_scans_per_s: (args.particles + args.births) as f64 * scans / median,
        ms_per_scan: 1e3 * median / scans,
        pos_rmse_last50_m: (squared / 50.0).sqrt(),
        presence_mean_last50: presence / 50.0,
        declared_scan: declaration::declaration_scan(
            estimates.iter().map(|e| (e.scan, e.presence)),
            declaration::PAPER_DECLARATION_THRESHOLD,
        ),
        particles: args.particles,
        births: args.births,
        scans: args.scans,
        seed: args.seed,
        threads: args.threads,
        repeats: args.repeat,
        elapsed_s_per_run: elapsed,
    };
    crate::print_json(&report)?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct PlannerBenchArgs {
    /// Scenario file; the built-in collab13 when absent.
    #[arg(long)]
    pub scenario: Option<std::path::PathBuf>,
    /// Particles of the posterior the decision is made from.
    #[arg(long, default_value_t = 10_000)]
    pub particles: usize,
    /// Posterior subsample that scores the arcs; the scenario's planner.planning_particles
    /// when absent.
    #[arg(long)]
    pub planning_particles: Option<usize>,
    /// Scans run before timing, so that the posterior has taken shape.
    #[arg(long, default_value_t = 10)]
    pub warmup_scans: u64,
    /// Timed decisions; the median is reported.
    #[arg(long, default_value_t = 20)]
    pub repeat: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(Debug, Serialize)]
struct PlannerBenchReport {
    /// One decision (drawing and predicting the planning subsample, then scoring every
    /// arc), median of --repeat.
    decision_ms: f64,
    decision_ms_min: f64,
    particles: usize,
    planning_particles: usize,
    speeds: usize,
    heading_changes: usize,
    horizon_scans: usize,
    pd_evaluations: usize,
    ns_per_pd_evaluation: f64,
    detection_model: String,
    threads: usize,
}

pub fn planner(args: &PlannerBenchArgs) -> Result<()> {
    use auvnet_science::agent::{AuvAgent, ContactReport, Mission};
    use auvnet_science::planner::Strategy;
    use auvnet_science::scenario::Scenario;
    use auvnet_science::world::World;
    use std::sync::Arc;

    ensure!(args.repeat > 0, "--repeat must be at least 1");
    let mut overrides = vec![("filter.particles".to_string(), args.particles.to_string())];
    if let Some(m) = args.planning_particles {
        overrides.push(("planner.planning_particles".to_string(), m.to_string()));
    }
    let scenario = match &args.scenario {
        Some(path) => crate::run::load_scenario(
            path,
            &overrides
                .iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>(),
        )?,
        None => Scenario::from_toml(auvnet_science::scenario::DEFAULT_SCENARIO_TOML, &overrides)
            .context("the built-in collab13 scenario")?,
    };
    let mission = Arc::new(Mission::from_scenario(&scenario)?);
    let world = World::new(&scenario, args.seed);
    let mut agent = AuvAgent::new(0, mission.clone(), Strategy::Cnet, args.seed)?;
    for scan in 1..=args.warmup_scans {
        let drawn = world.contacts(args.seed, scan, 0, agent.pose(), &mission.detection);
        let report = ContactReport {
            auv: 0,
            scan,
            pose: agent.pose(),
            contacts: drawn.contacts,
        };
        agent.step(scan, &[report]);
    }

    let horizon = mission.planner.cnet_horizon_scans;
    let scan = args.warmup_scans + 1;
    let mut decisions = Vec::with_capacity(args.repeat);
    for _ in 0..args.repeat {
        let start = Instant::now();
        std::hint::black_box(agent.plan(scan, horizon, &[]));
        decisions.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let decision_ms = median(&mut decisions);
    let pd_evaluations = mission.arcs.len() * horizon * mission.planner.planning_particles;
    let report = PlannerBenchReport {
        decision_ms,
        decision_ms_min: decisions[0],
        particles: agent.filter().particles().len(),
        planning_particles: mission.planner.planning_particles,
        speeds: mission.planner.speeds_mps.len(),
        heading_changes: mission.planner.heading_changes_deg.len(),
        horizon_scans: horizon,
        pd_evaluations,
        ns_per_pd_evaluation: decision_ms * 1e6 / pd_evaluations as f64,
        detection_model: format!("{:?}", scenario.detection),
        threads: 1,
    };
    crate::print_json(&report)?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct ModemBenchArgs {
    /// Unacknowledged frames timed for throughput, per driver.
    #[arg(long, default_value_t = 2000)]
    pub frames: usize,
    /// Acknowledged frames timed one at a time for latency, per driver.
    #[arg(long, default_value_t = 200)]
    pub latency_frames: usize,
    /// Payload of each frame, bytes (the compact report of a 64-byte SENDIM at most).
    #[arg(long, default_value_t = 32)]
    pub payload_bytes: usize,
    /// Frames in flight at most in the throughput run.
    #[arg(long, default_value_t = 8)]
    pub window: usize,
    /// Reports put through the bridge's core (encode in its slot, decode at the peer).
    #[arg(long, default_value_t = 100_000)]
    pub bridge_frames: usize,
}

/// What the bridge itself costs a frame, outside the modem: its core's encode, slot and
/// decode of a full 64-byte report.
#[derive(Debug, Serialize)]
struct BridgeCoreBench {
    frames: usize,
    frame_bytes: usize,
    contacts: usize,
    ns_per_frame: f64,
    frames_per_second: f64,
}

#[derive(Debug, Serialize)]
struct ModemBench {
    drivers: auvnet_modem::bench::BenchReport,
    bridge_core: BridgeCoreBench,
}

/// `auvnet bench modem`: frames per second and added latency through each driver (and the
/// emulator) on loopback, and the bridge core's cost per frame.
pub fn modem(args: &ModemBenchArgs) -> Result<()> {
    use auvnet_nodes::bridge::Bridge;
    use auvnet_nodes::frame::CompactFrame;
    use auvnet_science::agent::ContactReport;
    use auvnet_science::scenario::Scenario;
    use std::time::{Duration, Instant};

    let config = auvnet_modem::bench::BenchConfig {
        frames: args.frames,
        latency_frames: args.latency_frames,
        payload_bytes: args.payload_bytes,
        window: args.window,
        ..Default::default()
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the runtime")?;
    let drivers = runtime.block_on(auvnet_modem::bench::bench_modems(&config))?;

    let scenario = Scenario::from_toml(auvnet_science::scenario::DEFAULT_SCENARIO_TOML, &[])
        .context("the built-in collab13 scenario")?;
    let frame = CompactFrame::for_scenario(&scenario, usize::MAX)?;
    let contacts = frame.max_contacts();
    let mut sender = Bridge::new(0, 0..2, frame.clone(), Duration::ZERO, 3);
    let mut receiver = Bridge::new(1, 0..2, frame.clone(), Duration::ZERO, 3);
    let report = |scan: u64, auv: u32| ContactReport {
        auv,
        scan,
        pose: auvnet_science::planner::Pose {
            position: auvnet_science::Vec2::new(4321.4, 5678.9),
            heading_rad: 1.0,
        },
        contacts: (0..contacts)
            .map(|i| auvnet_science::Contact {
                range_m: 5000.0 + 31.7 * i as f64,
                bearing_rad: 0.1 * i as f64,
            })
            .collect(),
    };
    let now = Instant::now();
    let started = Instant::now();
    let mut heard = 0usize;
    for scan in 1..=args.bridge_frames as u64 {
        sender
            .on_report(report(scan, 0), now)
            .map_err(|r| anyhow::anyhow!("{r}"))?;
        receiver
            .on_report(report(scan, 1), now)
            .map_err(|r| anyhow::anyhow!("{r}"))?;
        receiver.poll(now);
        for send in sender.poll(now) {
            heard += usize::from(receiver.on_frame(1, &send.frame).is_some());
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    ensure!(
        heard == args.bridge_frames,
        "the bridge core lost frames: {heard} of {}",
        args.bridge_frames
    );
    let n = args.bridge_frames.max(1) as f64;
    crate::print_json(&ModemBench {
        drivers,
        bridge_core: BridgeCoreBench {
            frames: args.bridge_frames,
            frame_bytes: frame.frame_bytes(),
            contacts,
            // Two reports encoded (sender's and receiver's own) and one decoded per frame.
            ns_per_frame: seconds * 1e9 / n,
            frames_per_second: n / seconds,
        },
    })
}
