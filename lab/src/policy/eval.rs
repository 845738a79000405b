//! `swarm eval policy`: a policy's success rate and steps to formation on fresh seeded
//! in-process episodes, deterministic actions.

use super::env::{EnvSpec, VecEnv};
use super::source_from_name;
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use follower::observation::OBS_DIM;
use follower::policy::FormationPolicy;
use ipc_types::config::Layout;
use ipc_types::SwarmConfig;
use serde::Serialize;
use std::path::PathBuf;

/// How a policy did on fresh seeded episodes (deterministic actions).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EvalStats {
    /// Followers.
    pub n: usize,
    /// Episodes.
    pub episodes: usize,
    /// Fraction that reached the formation within the cap.
    pub success_rate: f64,
    /// Mean ticks to formation over the successful episodes.
    pub mean_steps: f64,
    /// Fraction with a follower-obstacle contact.
    pub obstacle_collision_rate: f64,
    /// Mean per-agent return.
    pub mean_return: f64,
}

/// Runs `episodes` episodes of `spec` with the policy's mean action.
pub fn evaluate(
    cfg: &SwarmConfig,
    policy: &FormationPolicy,
    spec: EnvSpec,
    episodes: usize,
    seed: u64,
) -> Result<EvalStats> {
    let (n, horizon) = (spec.n_agents, spec.horizon);
    let mut env = VecEnv::new(cfg, spec, episodes, seed)?;
    let m = episodes * n;
    for _ in 0..horizon {
        let (obs, _) = env.observe();
        let flat: Vec<f32> = obs.iter().flatten().copied().collect();
        let mean: Vec<f32> = policy
            .forward(&Tensor::from_vec(flat, (m, OBS_DIM), &Device::Cpu)?, true)?
            .flatten_all()?
            .to_vec1()?;
        let mut accel: Vec<nalgebra::Vector2<f64>> = mean
            .chunks(2)
            .map(|a| nalgebra::Vector2::new(a[0] as f64, a[1] as f64) * policy.accel_scale)
            .collect();
        env.step(&mut accel)?;
    }
    let eps = env.finish()?;
    let ok: Vec<u64> = eps.iter().filter_map(|e| e.formed_at).collect();
    Ok(EvalStats {
        n,
        episodes,
        success_rate: ok.len() as f64 / episodes as f64,
        mean_steps: ok.iter().sum::<u64>() as f64 / ok.len().max(1) as f64,
        obstacle_collision_rate: eps.iter().filter(|e| e.obstacle_collisions > 0).count() as f64
            / episodes as f64,
        mean_return: eps.iter().map(|e| e.ret).sum::<f64>() / episodes as f64,
    })
}

/// The command line of `swarm eval policy`.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyEvalArgs {
    /// Policy stem (`<stem>.safetensors` + `<stem>.json`).
    #[arg(long, default_value = "models/policy/semantic/hybrid")]
    pub policy: PathBuf,
    /// Obstacle source: semantic or decaf.
    #[arg(long, default_value = "semantic")]
    pub source: String,
    /// Swarm sizes.
    #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
    pub sizes: Vec<usize>,
    /// Episodes per size.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Noise (m) on broadcast estimates.
    #[arg(long, default_value_t = 0.05)]
    pub noise: f64,
    /// First scenario seed (training uses seeds far below 1e9).
    #[arg(long, default_value_t = 1_000_000_000)]
    pub seed: u64,
    /// Obstacle layout: scattered or wall (default: the config's).
    #[arg(long)]
    pub layout: Option<String>,
    /// Probability that a broadcast estimate misses an obstacle for a whole episode.
    #[arg(long, default_value_t = 0.0)]
    pub miss: f64,
}

/// `swarm eval policy`: prints a table of success rate, mean steps and obstacle contacts
/// per swarm size.
pub fn run(cfg: &SwarmConfig, args: &PolicyEvalArgs) -> Result<()> {
    let miss = args.miss;
    anyhow::ensure!(
        (0.0..=1.0).contains(&miss),
        "--miss must be in [0, 1], got {miss}"
    );
    let mut cfg = cfg.clone();
    if let Some(l) = &args.layout {
        cfg.scenario.layout = Layout::from_name(l)
            .with_context(|| format!("--layout: unknown layout {l:?} (scattered, wall)"))?;
    }
    let source = source_from_name(&args.source).with_context(|| {
        format!(
            "--source: unknown source {:?} (semantic, decaf)",
            args.source
        )
    })?;
    anyhow::ensure!(args.episodes > 0, "--episodes must be >= 1");
    let (p, manifest, _) = follower::policy::load(&args.policy)?;
    println!("policy {} ({})", args.policy.display(), manifest.kind);
    println!("| N | episodes | success | mean steps | episodes with obstacle contacts |\n|---:|---:|---:|---:|---:|");
    for &n in &args.sizes {
        anyhow::ensure!((1..=8).contains(&n), "--sizes: {n} is outside 1..=8");
        let spec = EnvSpec {
            n_agents: n,
            n_obstacles: cfg.scenario.n_obstacles,
            horizon: cfg.lockstep.max_ticks,
            source,
            estimate_noise_m: args.noise,
            wall_fraction: 0.0,
            estimate_miss: miss,
        };
        let e = evaluate(&cfg, &p, spec, args.episodes, args.seed)?;
        println!(
            "| {n} | {} | {:.2} | {:.1} | {:.3} |",
            args.episodes, e.success_rate, e.mean_steps, e.obstacle_collision_rate
        );
    }
    Ok(())
}
