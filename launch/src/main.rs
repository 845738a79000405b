//! `swarm`: run the swarm as real processes, or benchmark its lockstep.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use ipc_types::config::Layout;
use ipc_types::{Instance, SwarmConfig};
use launch::report::RunReport;
use launch::supervisor::{self, KillPlan, SwarmSpec};
use std::path::{Path, PathBuf};
use world::record::RunRecord;

#[derive(Parser)]
#[command(about = "SemanticBC-DecAF: launch the swarm, benchmark it")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct Common {
    /// Configuration file passed to every process.
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Directory with the world, leader and follower binaries (default: next to `swarm`).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start world, leader and followers; kill one follower mid-run; summarise and plot.
    Run {
        #[command(flatten)]
        common: Common,
        /// Number of followers.
        #[arg(long, default_value_t = 8)]
        followers: usize,
        /// Scenario seed (default: launch.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// World tick at which one follower is SIGKILLed (default: launch.kill_at_tick).
        #[arg(long)]
        kill_at_tick: Option<u64>,
        /// Which follower to kill (default: the middle id).
        #[arg(long)]
        kill_id: Option<usize>,
        /// Do not kill anyone.
        #[arg(long)]
        no_kill: bool,
        /// Run without a leader (followers on local sensing only).
        #[arg(long)]
        no_leader: bool,
        /// Episode cap (default: lockstep.max_ticks).
        #[arg(long)]
        max_ticks: Option<u64>,
        /// Swarm instance name: swarms with different names never see each other.
        #[arg(long, default_value = "swarm")]
        instance: String,
        /// Run directory (default: runs/<run-id>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Run id used for the default run directory.
        #[arg(long)]
        run_id: Option<String>,
        /// Broadcast scheme, overriding `broadcast.scheme`: semantic or raw.
        #[arg(long)]
        scheme: Option<String>,
        /// How followers find obstacles, overriding `extraction.method`: detector or
        /// components.
        #[arg(long)]
        extraction: Option<String>,
        /// Follower controller, overriding `controller.kind`: classical or policy.
        #[arg(long)]
        controller: Option<String>,
    },
    /// Pictures of the leader's aerial and semantic image and the raw scheme's reconstructions.
    Render {
        #[command(flatten)]
        common: Common,
        /// Scenario seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Followers drawn at their start positions.
        #[arg(long, default_value_t = 8)]
        followers: usize,
        /// SNRs (dB) of the AWGN reconstructions, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "0,5,10",
            allow_negative_numbers = true
        )]
        snr_db: Vec<f64>,
        /// Output directory.
        #[arg(long, default_value = "results/render")]
        out: PathBuf,
    },
    /// Train learned models.
    Train {
        #[command(subcommand)]
        which: TrainCmd,
    },
    /// Evaluate learned models.
    Eval {
        #[command(subcommand)]
        which: EvalCmd,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
}

#[derive(Subcommand)]
enum TrainCmd {
    /// The YOLOv5-style obstacle detector on reconstructed images.
    Detector {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: launch::train::detector::DetectorTrainArgs,
    },
    /// The semantic codec: PPO-trained encoder + K decoders, and the w/t MSE baseline.
    Codec {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: launch::train::codec::CodecTrainArgs,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// MAPPO teachers per swarm size (stages a, b, c) and the distilled hybrid policy.
    Policy {
        #[command(flatten)]
        common: Common,
        /// Swarm sizes with a teacher each.
        #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
        sizes: Vec<usize>,
        /// Obstacle sources to train: semantic (broadcast estimates) and/or decaf (local).
        #[arg(long, value_delimiter = ',', default_value = "semantic,decaf")]
        sources: Vec<String>,
        /// Iterations of stages a, b, c.
        #[arg(long, value_delimiter = ',')]
        iterations: Option<Vec<usize>>,
        /// Parallel episodes per iteration.
        #[arg(long)]
        n_envs: Option<usize>,
        /// Steps per training episode.
        #[arg(long)]
        horizon: Option<u64>,
        /// Seed of scenarios, initialisation and sampling.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Entropy bonus coefficient.
        #[arg(long)]
        entropy: Option<f64>,
        /// PPO minibatch size (samples).
        #[arg(long)]
        minibatch: Option<usize>,
        /// PPO epochs per iteration.
        #[arg(long)]
        ppo_epochs: Option<usize>,
        /// Initial log standard deviation of the actor's Gaussian.
        #[arg(long)]
        initial_log_std: Option<f64>,
        /// Actor learning rate of stage (b) (the obstacle part alone).
        #[arg(long)]
        obstacle_lr: Option<f64>,
        /// Share of obstacle episodes (stages b, c, distillation) with the wall layout.
        #[arg(long)]
        wall_fraction: Option<f64>,
        /// Train every size's stage (a) from scratch instead of from the next smaller size.
        #[arg(long)]
        no_warm_start: bool,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Where the shipped weights go.
        #[arg(long, default_value = "models/policy")]
        out: PathBuf,
        /// Checkpoints (resume by running the same command again).
        #[arg(long, default_value = "runs/train-policy")]
        work: PathBuf,
        /// Per-iteration CSVs.
        #[arg(long, default_value = "results/policy/training")]
        results: PathBuf,
    },
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Detector mAP, precision/recall, confusion matrix, position error: Figures 10-12.
    Detector {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: launch::eval::detector::DetectorEvalArgs,
    },
    /// SSIM/PSNR vs SNR of the codecs over AWGN and Rayleigh: Figures 6-9, grid, export.
    Codec {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: launch::eval::codec::CodecEvalArgs,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// DecAF vs SemanticBC-DecAF vs classical through the real pipeline: Figures 13 and 14.
    Formation {
        #[command(flatten)]
        common: Common,
        /// SemanticBC-DecAF policy stem.
        #[arg(long, default_value = "models/policy/semantic/hybrid")]
        semantic_policy: PathBuf,
        /// DecAF policy stem.
        #[arg(long, default_value = "models/policy/decaf/hybrid")]
        decaf_policy: PathBuf,
        /// Swarm sizes.
        #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
        sizes: Vec<usize>,
        /// Broadcast SNRs (dB).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "-2,5,10",
            allow_negative_numbers = true
        )]
        snr_db: Vec<f64>,
        /// Episodes per point (paired seeds).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Figure 14: starting sizes.
        #[arg(long, value_delimiter = ',', default_value = "8,6,4")]
        removal_sizes: Vec<usize>,
        /// Figure 14: episodes per curve.
        #[arg(long, default_value_t = 10)]
        removal_episodes: usize,
        /// Figure 14: noise (m) on position estimates for the noisy curves.
        #[arg(long, default_value_t = 0.1)]
        removal_noise: f64,
        /// Obstacle layouts: the first writes into `--out` (with Figure 14), each other into
        /// `--out/<layout>` (Figure 13 and the tables only).
        #[arg(long, value_delimiter = ',', default_value = "wall,scattered")]
        layouts: Vec<String>,
        /// Output directory.
        #[arg(long, default_value = "results/formation")]
        out: PathBuf,
        /// Episodes run in parallel (one thread each).
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Success rate and steps to formation of a policy on fresh seeded episodes (in-process,
    /// broadcast estimates modelled as Gaussian noise on the true obstacle positions).
    Policy {
        #[command(flatten)]
        common: Common,
        /// Policy stem (`<stem>.safetensors` + `<stem>.json`).
        #[arg(long, default_value = "models/policy/semantic/hybrid")]
        policy: PathBuf,
        /// Obstacle source: semantic or decaf.
        #[arg(long, default_value = "semantic")]
        source: String,
        /// Swarm sizes.
        #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
        sizes: Vec<usize>,
        /// Episodes per size.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Noise (m) on broadcast estimates.
        #[arg(long, default_value_t = 0.05)]
        noise: f64,
        /// First scenario seed (training uses seeds far below 1e9).
        #[arg(long, default_value_t = 1_000_000_000)]
        seed: u64,
        /// Obstacle layout: scattered or wall (default: the config's).
        #[arg(long)]
        layout: Option<String>,
        /// Probability that a broadcast estimate misses an obstacle for a whole episode.
        #[arg(long, default_value_t = 0.0)]
        miss: f64,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Semantic encoder and decoder per frame at batch 1 on one thread (shipped weights).
    Codec {
        #[command(flatten)]
        common: Common,
        /// Frames to time per row.
        #[arg(long, default_value_t = 500)]
        frames: usize,
    },
    /// MAPPO training throughput per swarm size and stage, the projected wall time of the
    /// whole training (all teachers and distillation, both sources), policy inference.
    Policy {
        #[command(flatten)]
        common: Common,
        /// Iterations timed per size and stage.
        #[arg(long, default_value_t = 2)]
        iterations: usize,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Lockstep ticks per second and state->action round trip per swarm size.
    Lockstep {
        #[command(flatten)]
        common: Common,
        /// Swarm sizes, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
        followers: Vec<usize>,
        /// Ticks per size.
        #[arg(long, default_value_t = 1000)]
        ticks: u64,
        /// Output directory for logs and lockstep.csv.
        #[arg(long, default_value = "runs/bench-lockstep")]
        out: PathBuf,
    },
}

fn bin_dir(common: &Common) -> Result<PathBuf> {
    match &common.bin_dir {
        Some(d) => Ok(d.clone()),
        None => Ok(std::env::current_exe()?
            .parent()
            .context("the swarm binary has no parent directory")?
            .to_path_buf()),
    }
}

fn default_run_id() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format!("run-{secs}")
}

fn base_spec(common: &Common, followers: usize, run_dir: PathBuf) -> Result<SwarmSpec> {
    let config = SwarmConfig::load(&common.config)?;
    config.check_followers(followers)?;
    Ok(SwarmSpec {
        bin_dir: bin_dir(common)?,
        config_path: common.config.clone(),
        seed: config.launch.seed,
        config,
        instance: Instance::new("swarm")?,
        followers,
        run_dir,
        kill: None,
        max_ticks: None,
        leader: true,
        progress: true,
    })
}

fn write_figures(rec: &RunRecord, run_dir: &Path) -> Result<()> {
    launch::plot::draw_trajectory(rec, &run_dir.join("trajectory.png"))?;
    launch::plot::write_csv(rec, &run_dir.join("trajectory.csv"))?;
    Ok(())
}

fn main() -> std::process::ExitCode {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build();
    match runtime {
        Ok(rt) => ipc_types::process::exit_status(rt.block_on(run())),
        Err(e) => ipc_types::process::exit_status(Err(e)),
    }
}

async fn run() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Run {
            common,
            followers,
            seed,
            kill_at_tick,
            kill_id,
            no_kill,
            no_leader,
            max_ticks,
            instance,
            run_dir,
            run_id,
            scheme,
            extraction,
            controller,
        } => {
            let run_dir = run_dir.unwrap_or_else(|| {
                PathBuf::from("runs").join(run_id.unwrap_or_else(default_run_id))
            });
            let mut spec = base_spec(&common, followers, run_dir.clone())?;
            if scheme.is_some() || extraction.is_some() || controller.is_some() {
                // Every process reads one file: write the overridden configuration into the
                // run directory and hand that to them.
                let mut cfg = spec.config.clone();
                if let Some(s) = scheme {
                    cfg.broadcast.scheme = s;
                }
                if let Some(e) = extraction {
                    cfg.extraction.method = e;
                }
                if let Some(c) = controller {
                    cfg.controller.kind = c;
                }
                cfg.validate()?;
                std::fs::create_dir_all(&run_dir)
                    .with_context(|| format!("creating {}", run_dir.display()))?;
                let path = run_dir.join("config.toml");
                std::fs::write(&path, toml::to_string(&cfg)?)
                    .with_context(|| format!("writing {}", path.display()))?;
                spec.config = cfg;
                spec.config_path = path;
            }
            ipc_types::process::init_logging(Some(&run_dir.join("logs")), "swarm")?;
            spec.instance = Instance::new(&instance)?;
            spec.seed = seed.unwrap_or(spec.seed);
            spec.max_ticks = max_ticks;
            spec.leader = !no_leader;
            let tick = kill_at_tick.unwrap_or(spec.config.launch.kill_at_tick);
            if !no_kill && tick > 0 {
                let id = kill_id.unwrap_or(followers / 2);
                anyhow::ensure!(
                    id < followers,
                    "--kill-id {id} is not a follower (0..{followers})"
                );
                anyhow::ensure!(
                    followers >= 2,
                    "killing the only follower leaves no swarm: use --no-kill"
                );
                spec.kill = Some(KillPlan { tick, id });
            }
            println!(
                "starting world, leader and {followers} followers (instance {}, logs in {})",
                spec.instance.as_str(),
                run_dir.join("logs").display()
            );
            let outcome = supervisor::run(&spec).await?;
            let rec = RunRecord::load(&outcome.record_path).with_context(|| {
                format!(
                    "the world left no record; see {}",
                    run_dir.join("logs/world.log").display()
                )
            })?;
            write_figures(&rec, &run_dir)?;
            let report = RunReport::new(&rec, &outcome);
            std::fs::write(
                run_dir.join("summary.json"),
                serde_json::to_string_pretty(&report)?,
            )?;
            let text = report.text();
            tracing::info!(success = report.success, "run summary\n{text}");
            println!("{text}");
            println!(
                "  trajectory: {}\n  logs: {}",
                run_dir.join("trajectory.png").display(),
                run_dir.join("logs").display()
            );
            if outcome.interrupted {
                // The conventional status of a command stopped by SIGINT.
                std::process::exit(130);
            }
            if !report.success {
                std::process::exit(1);
            }
            Ok(())
        }
        Cmd::Render {
            common,
            seed,
            followers,
            snr_db,
            out,
        } => {
            let cfg = SwarmConfig::load(&common.config)?;
            cfg.check_followers(followers)?;
            anyhow::ensure!(
                snr_db.iter().all(|s| s.is_finite()),
                "--snr-db values must be finite"
            );
            for f in launch::render::render(&cfg, seed, followers, &snr_db, &out)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Train {
            which: TrainCmd::Detector { common, args },
        } => {
            ipc_types::process::init_logging(Some(&args.work), "train-detector")?;
            let cfg = SwarmConfig::load(&common.config)?;
            launch::train::detector::run(&args, &cfg)
        }
        Cmd::Eval {
            which: EvalCmd::Detector { common, args },
        } => {
            ipc_types::process::init_logging(Some(&args.out), "eval-detector")?;
            let cfg = SwarmConfig::load(&common.config)?;
            launch::eval::detector::run(&args, &cfg)
        }
        Cmd::Train {
            which:
                TrainCmd::Codec {
                    common,
                    args,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&args.work), "train-codec")?;
            let cfg = SwarmConfig::load(&common.config)?;
            nn::install(|| launch::train::codec::run(&cfg, &args))
        }
        Cmd::Train {
            which:
                TrainCmd::Policy {
                    common,
                    sizes,
                    sources,
                    iterations,
                    n_envs,
                    horizon,
                    seed,
                    entropy,
                    minibatch,
                    ppo_epochs,
                    initial_log_std,
                    obstacle_lr,
                    wall_fraction,
                    no_warm_start,
                    threads,
                    out,
                    work,
                    results,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&work), "train-policy")?;
            let cfg = SwarmConfig::load(&common.config)?;
            let mut tc = launch::train::PolicyTrainConfig {
                sizes,
                seed,
                ..Default::default()
            };
            for &n in &tc.sizes {
                anyhow::ensure!(
                    (1..=8).contains(&n),
                    "--sizes: {n} is outside 1..=8 (the observation holds 7 neighbours)"
                );
            }
            if let Some(it) = iterations {
                anyhow::ensure!(
                    it.len() == 3,
                    "--iterations takes three counts (stages a,b,c), got {it:?}"
                );
                tc.iterations = [it[0], it[1], it[2]];
            }
            if let Some(w) = wall_fraction {
                anyhow::ensure!(
                    (0.0..=1.0).contains(&w),
                    "--wall-fraction must be in [0, 1], got {w}"
                );
                tc.wall_fraction = w;
            }
            if let Some(e) = n_envs {
                anyhow::ensure!(e > 0, "--n-envs must be >= 1");
                tc.n_envs = e;
            }
            if let Some(h) = horizon {
                anyhow::ensure!(h > 0, "--horizon must be >= 1");
                tc.horizon = h;
            }
            if let Some(e) = entropy {
                anyhow::ensure!(
                    e.is_finite() && e >= 0.0,
                    "--entropy must be a finite number >= 0, got {e}"
                );
                tc.ppo.entropy = e;
            }
            if let Some(m) = minibatch {
                anyhow::ensure!(m >= 2, "--minibatch must be >= 2, got {m}");
                tc.ppo.minibatch = m;
            }
            if let Some(e) = ppo_epochs {
                anyhow::ensure!(e >= 1, "--ppo-epochs must be >= 1, got {e}");
                tc.ppo.epochs = e;
            }
            if let Some(l) = initial_log_std {
                anyhow::ensure!(
                    l.is_finite() && (-5.0..=1.0).contains(&l),
                    "--initial-log-std must be in [-5, 1], got {l}"
                );
                tc.initial_log_std = l;
            }
            if let Some(l) = obstacle_lr {
                anyhow::ensure!(
                    l.is_finite() && l > 0.0 && l < 1.0,
                    "--obstacle-lr must be in (0, 1), got {l}"
                );
                tc.ppo.obstacle_lr = l;
            }
            tc.warm_start = !no_warm_start;
            for s in &sources {
                let source = launch::train::source_from_name(s).with_context(|| {
                    format!("--sources: unknown source {s:?} (semantic, decaf)")
                })?;
                let evals = launch::train::train_source(&cfg, &tc, source, &out, &work, &results)?;
                for e in evals {
                    println!(
                        "{s} hybrid N={}: success {:.2}, mean steps {:.0}, obstacle collisions {:.2}",
                        e.n, e.success_rate, e.mean_steps, e.obstacle_collision_rate
                    );
                }
            }
            Ok(())
        }
        Cmd::Eval {
            which:
                EvalCmd::Codec {
                    common,
                    args,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-codec")?;
            let cfg = SwarmConfig::load(&common.config)?;
            for f in nn::install(|| launch::eval::codec::run(&cfg, &args))? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Eval {
            which:
                EvalCmd::Formation {
                    common,
                    semantic_policy,
                    decaf_policy,
                    sizes,
                    snr_db,
                    episodes,
                    removal_sizes,
                    removal_episodes,
                    removal_noise,
                    layouts,
                    out,
                    threads,
                },
        } => {
            // One rayon worker per episode; the decoders inside each stay single-threaded
            // (nested rayon calls run on the calling worker).
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&out), "eval-formation")?;
            let cfg = SwarmConfig::load(&common.config)?;
            anyhow::ensure!(episodes > 0, "--episodes must be >= 1");
            for &n in sizes.iter().chain(&removal_sizes) {
                anyhow::ensure!((2..=8).contains(&n), "swarm size {n} is outside 2..=8");
            }
            anyhow::ensure!(
                snr_db.iter().all(|s| s.is_finite()),
                "--snr-db values must be finite"
            );
            let (semantic, _, _) = follower::policy::load(&semantic_policy)?;
            let (decaf, _, _) = follower::policy::load(&decaf_policy)?;
            let d = launch::eval::formation::Deciders {
                decaf: &decaf,
                semantic: &semantic,
                classical: follower::controller::ClassicalController::new(&cfg),
            };
            let layouts: Vec<Layout> = layouts
                .iter()
                .map(|l| {
                    Layout::from_name(l).with_context(|| {
                        format!("--layouts: unknown layout {l:?} (scattered, wall)")
                    })
                })
                .collect::<Result<_>>()?;
            anyhow::ensure!(!layouts.is_empty(), "--layouts needs at least one layout");
            let progress = launch::progress::Progress::new(0);
            for (k, &layout) in layouts.iter().enumerate() {
                let mut cfg = cfg.clone();
                cfg.scenario.layout = layout;
                let e = launch::eval::formation::FormationEval {
                    sizes: sizes.clone(),
                    snrs: snr_db.clone(),
                    episodes,
                    seed: 2_000_000_000,
                    removal_sizes: if k == 0 {
                        removal_sizes.clone()
                    } else {
                        Vec::new()
                    },
                    removal_every: 80,
                    removal_episodes,
                    removal_noise_m: removal_noise,
                };
                let dir = if k == 0 {
                    out.clone()
                } else {
                    out.join(layout.name())
                };
                let lines = launch::eval::formation::run(&cfg, &d, &e, &dir, &progress)?;
                progress.println(&format!("{} obstacles:", layout.name()));
                println!("| method | SNR | N | success | ticks to formation (mean ± 95% CI) | obstacle collisions |\n|---|---|---:|---:|---:|---:|");
                for l in lines {
                    println!("{l}");
                }
                println!("files: {}", dir.display());
            }
            progress.finish();
            Ok(())
        }
        Cmd::Eval {
            which:
                EvalCmd::Policy {
                    common,
                    policy,
                    source,
                    sizes,
                    episodes,
                    noise,
                    seed,
                    layout,
                    miss,
                },
        } => {
            anyhow::ensure!(
                (0.0..=1.0).contains(&miss),
                "--miss must be in [0, 1], got {miss}"
            );
            nn::set_threads(2)?;
            let mut cfg = SwarmConfig::load(&common.config)?;
            if let Some(l) = layout {
                cfg.scenario.layout = Layout::from_name(&l)
                    .with_context(|| format!("--layout: unknown layout {l:?} (scattered, wall)"))?;
            }
            let source = launch::train::source_from_name(&source).with_context(|| {
                format!("--source: unknown source {source:?} (semantic, decaf)")
            })?;
            anyhow::ensure!(episodes > 0, "--episodes must be >= 1");
            let (p, manifest, _) = follower::policy::load(&policy)?;
            println!("policy {} ({})", policy.display(), manifest.kind);
            println!("| N | episodes | success | mean steps | episodes with obstacle contacts |\n|---:|---:|---:|---:|---:|");
            for n in sizes {
                anyhow::ensure!((1..=8).contains(&n), "--sizes: {n} is outside 1..=8");
                let spec = launch::train::env::EnvSpec {
                    n_agents: n,
                    n_obstacles: cfg.scenario.n_obstacles,
                    horizon: cfg.lockstep.max_ticks,
                    source,
                    estimate_noise_m: noise,
                    wall_fraction: 0.0,
                    estimate_miss: miss,
                };
                let e = launch::train::evaluate(&cfg, &p, spec, episodes, seed)?;
                println!(
                    "| {n} | {episodes} | {:.2} | {:.1} | {:.3} |",
                    e.success_rate, e.mean_steps, e.obstacle_collision_rate
                );
            }
            Ok(())
        }
        Cmd::Bench {
            which:
                BenchCmd::Policy {
                    common,
                    iterations,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            let cfg = SwarmConfig::load(&common.config)?;
            let tc = launch::train::PolicyTrainConfig::default();
            println!("{}", launch::bench::policy(&cfg, &tc, iterations)?);
            Ok(())
        }
        Cmd::Bench {
            which: BenchCmd::Codec { common, frames },
        } => {
            nn::set_threads(1)?;
            let cfg = SwarmConfig::load(&common.config)?;
            let codec_dir = PathBuf::from(&cfg.broadcast.codec);
            println!("{}", launch::bench::codec(&cfg, &codec_dir, frames)?);
            Ok(())
        }
        Cmd::Bench {
            which:
                BenchCmd::Lockstep {
                    common,
                    followers,
                    ticks,
                    out,
                },
        } => {
            ipc_types::process::init_logging(Some(&out), "bench")?;
            let max = followers.iter().copied().max().unwrap_or(1);
            let base = base_spec(&common, max, out.clone())?;
            let rows = launch::bench::lockstep(&base, &followers, ticks, &out).await?;
            println!("{}", launch::bench::table(&rows));
            println!("csv: {}", out.join("lockstep.csv").display());
            Ok(())
        }
    }
}
