//! `swarm train policy`: one MAPPO teacher per swarm size through the paper's three stages,
//! then policy distillation into one hybrid policy that serves every size, for each obstacle
//! source (DecAF: local sensing only; SemanticBC-DecAF: broadcast estimates).
//!
//! This file: stages, teachers, distillation, files, CSVs; the episodes are
//! [`super::env`], the learner [`super::mappo`].

use super::env::{self, EnvSpec, VecEnv};
use super::eval::{evaluate, EvalStats};
use super::hover::HoverLoss;
use super::mappo::{self, Learner, PpoConfig, Stage, UpdateStats};
use super::{source_from_name, source_name};
use crate::csv::{append_row, Fixed};
use crate::progress::Progress;
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use follower::observation::{ObstacleSource, OBS_DIM};
use follower::policy::{self, FormationPolicy, PolicyManifest};
use ipc_types::SwarmConfig;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything `swarm train policy` needs; dumped into every manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyTrainConfig {
    /// Swarm sizes with a teacher each.
    pub sizes: Vec<usize>,
    /// Parallel episodes per iteration.
    pub n_envs: usize,
    /// Steps per training episode.
    pub horizon: u64,
    /// Iterations of stages a, b, c.
    pub iterations: [usize; 3],
    /// PPO settings.
    pub ppo: PpoConfig,
    /// Noise (m) on broadcast obstacle estimates during training.
    pub estimate_noise_m: f64,
    /// Share of the obstacle episodes (stages b, c, distillation) with the `wall` layout:
    /// the scattered layout alone never makes the route matter.
    #[serde(default)]
    pub wall_fraction: f64,
    /// Probability that the broadcast misses an obstacle for a whole training episode.
    #[serde(default)]
    pub estimate_miss: f64,
    /// Distillation: teacher iterations of experience per size.
    pub distill_iterations: usize,
    /// Distillation: passes over the buffer.
    pub distill_epochs: usize,
    /// Distillation learning rate.
    pub distill_lr: f64,
    /// Seed of everything (scenarios, initialisation, sampling).
    pub seed: u64,
    /// Initial log standard deviation of the actor's Gaussian (pre-`accel_scale` units).
    pub initial_log_std: f64,
    /// Curriculum: stage (a) of the teacher for N starts from the trained stage (a) of the
    /// teacher for N - 1 (when that size is trained in the same run) instead of from scratch.
    pub warm_start: bool,
    /// The hover loss of stages a and c and of the distillation ([`super::hover`]).
    #[serde(default)]
    pub hover: HoverLoss,
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        Self {
            sizes: (3..=8).collect(),
            n_envs: 32,
            horizon: 150,
            iterations: [30, 30, 120],
            ppo: PpoConfig::default(),
            estimate_noise_m: 0.05,
            wall_fraction: 0.5,
            estimate_miss: 0.2,
            distill_iterations: 4,
            distill_epochs: 30,
            distill_lr: 1e-3,
            seed: 1,
            initial_log_std: follower::policy::INITIAL_LOG_STD,
            warm_start: true,
            hover: HoverLoss::default(),
        }
    }
}

/// One CSV row per iteration.
#[derive(Debug, Clone, Serialize)]
pub struct IterationRow {
    /// Stage name.
    pub stage: String,
    /// Iteration within the stage.
    pub iteration: usize,
    /// Agent-steps so far in this teacher's training.
    pub agent_steps: u64,
    /// `charts/episodic_return`: mean over episodes of the per-agent return.
    pub episodic_return: f64,
    /// Episodes that reached the formation.
    pub success_rate: f64,
    /// Mean formation error at the end of the episodes (m).
    pub final_error: f64,
    /// Episodes with a follower-obstacle contact.
    pub obstacle_collision_rate: f64,
    /// `charts/SPS` in agent-steps per second (rollout + update).
    pub sps: f64,
    /// Update statistics.
    #[serde(flatten)]
    pub update: UpdateStats,
}

fn episode_row(
    stage: Stage,
    iteration: usize,
    agent_steps: u64,
    eps: &[env::EpisodeStats],
    secs: f64,
    samples: usize,
    u: UpdateStats,
) -> IterationRow {
    let n = eps.len().max(1) as f64;
    IterationRow {
        stage: stage.name().into(),
        iteration,
        agent_steps,
        episodic_return: eps.iter().map(|e| e.ret).sum::<f64>() / n,
        success_rate: eps.iter().filter(|e| e.formed_at.is_some()).count() as f64 / n,
        final_error: eps.iter().map(|e| e.final_error).sum::<f64>() / n,
        obstacle_collision_rate: eps.iter().filter(|e| e.obstacle_collisions > 0).count() as f64
            / n,
        sps: samples as f64 / secs.max(1e-9),
        update: u,
    }
}

/// An [`IterationRow`] as the teachers' `train.csv` writes it (its update statistics
/// inline, each column at its own precision).
#[derive(Debug, Default, Serialize)]
struct IterationCsvRow<'a> {
    stage: &'a str,
    iteration: usize,
    agent_steps: u64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    episodic_return: f64,
    #[serde(serialize_with = "Fixed::<3>::serialize")]
    success_rate: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    final_error: f64,
    #[serde(serialize_with = "Fixed::<3>::serialize")]
    obstacle_collision_rate: f64,
    #[serde(serialize_with = "Fixed::<0>::serialize")]
    sps: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    policy_loss: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    value_loss: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    entropy: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    approx_kl: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    clipfrac: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    explained_variance: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    hover_loss: f64,
}

impl<'a> From<&'a IterationRow> for IterationCsvRow<'a> {
    fn from(r: &'a IterationRow) -> Self {
        let u = &r.update;
        Self {
            stage: &r.stage,
            iteration: r.iteration,
            agent_steps: r.agent_steps,
            episodic_return: r.episodic_return,
            success_rate: r.success_rate,
            final_error: r.final_error,
            obstacle_collision_rate: r.obstacle_collision_rate,
            sps: r.sps,
            policy_loss: u.policy_loss,
            value_loss: u.value_loss,
            entropy: u.entropy,
            approx_kl: u.approx_kl,
            clipfrac: u.clipfrac,
            explained_variance: u.explained_variance,
            hover_loss: u.hover_loss,
        }
    }
}

/// A row of the distillation's CSV: one epoch's action MSE (6 decimals).
#[derive(Debug, Default, Serialize)]
struct DistillCsvRow {
    epoch: usize,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    action_mse: f64,
}

/// Checkpoint files of a stage. Stage a has no obstacles, so it is the same for both
/// sources: its checkpoint lives one level up and is trained once per swarm size.
fn stage_paths(work: &Path, stage: Stage) -> (PathBuf, PathBuf, PathBuf) {
    let work = match (
        stage,
        work.parent().and_then(|p| p.parent()),
        work.file_name(),
    ) {
        (Stage::Formation, Some(root), Some(teacher)) => root.join("shared").join(teacher),
        _ => work.to_path_buf(),
    };
    std::fs::create_dir_all(&work).ok();
    (
        work.join(format!("{}-actor.safetensors", stage.name())),
        work.join(format!("{}-critic.safetensors", stage.name())),
        work.join(format!("{}-state.json", stage.name())),
    )
}

#[derive(Serialize, Deserialize)]
struct StageState {
    vnorm: mappo::ValueNorm,
    agent_steps: u64,
    last: Option<f64>,
}

/// Loads the checkpoint of `stage` under `work` into `learner` (actor, critic, value
/// normalisation) if it is complete; returns its state.
fn load_stage(learner: &mut Learner, work: &Path, stage: Stage) -> Result<Option<StageState>> {
    let (actor_p, critic_p, state_p) = stage_paths(work, stage);
    if !(actor_p.exists() && critic_p.exists() && state_p.exists()) {
        return Ok(None);
    }
    learner
        .actor_vm
        .load(&actor_p)
        .with_context(|| format!("loading {}", actor_p.display()))?;
    learner
        .critic_vm
        .load(&critic_p)
        .with_context(|| format!("loading {}", critic_p.display()))?;
    let text = std::fs::read_to_string(&state_p)
        .with_context(|| format!("reading {}", state_p.display()))?;
    let st: StageState =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", state_p.display()))?;
    learner.vnorm = st.vnorm;
    Ok(Some(st))
}

/// The training episodes of `stage` for `n` followers: no obstacles in stage (a).
pub fn stage_spec(
    cfg: &SwarmConfig,
    tc: &PolicyTrainConfig,
    n: usize,
    source: ObstacleSource,
    stage: Stage,
) -> EnvSpec {
    EnvSpec {
        n_agents: n,
        n_obstacles: if stage.obstacles_on() {
            cfg.scenario.n_obstacles
        } else {
            0
        },
        horizon: tc.horizon,
        source,
        estimate_noise_m: tc.estimate_noise_m,
        wall_fraction: if stage.obstacles_on() {
            tc.wall_fraction
        } else {
            0.0
        },
        estimate_miss: tc.estimate_miss,
    }
}

/// Trains (or resumes) the teacher for `n` followers and `source`; returns its learner and
/// the final iteration row.
pub fn train_teacher(
    cfg: &SwarmConfig,
    tc: &PolicyTrainConfig,
    n: usize,
    source: ObstacleSource,
    work: &Path,
    csv: &Path,
    progress: &Progress,
) -> Result<(Learner, Option<IterationRow>)> {
    let seed = tc.seed.wrapping_mul(1000).wrapping_add(n as u64);
    let mut learner = Learner::new(cfg.physics.max_accel, tc.ppo.clone(), seed)?;
    learner.set_log_std(tc.initial_log_std)?;
    learner.set_hover(tc.hover, &cfg.physics);
    let mut agent_steps = 0u64;
    let mut last_row = None;
    std::fs::create_dir_all(work)?;
    for (k, stage) in Stage::ALL.into_iter().enumerate() {
        let (actor_p, critic_p, state_p) = stage_paths(work, stage);
        if let Some(st) = load_stage(&mut learner, work, stage)? {
            agent_steps = st.agent_steps;
            progress.println(&format!(
                "teacher {n} ({}): {} done, resumed",
                source_name(source),
                stage.name()
            ));
            continue;
        }
        if stage == Stage::Formation && tc.warm_start {
            if let Some(prev) = tc.sizes.iter().copied().filter(|&m| m < n).max() {
                let prev_work = work.with_file_name(format!("teacher-{prev}"));
                if load_stage(&mut learner, &prev_work, Stage::Formation)?.is_some() {
                    progress.println(&format!(
                        "teacher {n}: stage a starts from teacher {prev}'s stage a"
                    ));
                }
            }
        }
        let spec = stage_spec(cfg, tc, n, source, stage);
        let env_seed = seed.wrapping_mul(7919).wrapping_add(k as u64 * 1_000_003);
        let mut env = VecEnv::new(cfg, spec, tc.n_envs, env_seed)?;
        for it in 0..tc.iterations[k] {
            let t0 = Instant::now();
            let r = learner.collect(&mut env, stage)?;
            let u = learner.update(&r, stage)?;
            agent_steps += r.len() as u64;
            let row = episode_row(
                stage,
                it,
                agent_steps,
                &r.episodes,
                t0.elapsed().as_secs_f64(),
                r.len(),
                u,
            );
            append_row(csv, &IterationCsvRow::from(&row))?;
            progress.tick(&format!(
                "teacher {n} {} {} it {it}: return {:.2}, success {:.2}, error {:.3} m, {:.0} sps",
                source_name(source),
                stage.name(),
                row.episodic_return,
                row.success_rate,
                row.final_error,
                row.sps
            ));
            last_row = Some(row);
        }
        learner.actor_vm.save(&actor_p)?;
        learner.critic_vm.save(&critic_p)?;
        let st = StageState {
            vnorm: learner.vnorm,
            agent_steps,
            last: last_row.as_ref().map(|r| r.success_rate),
        };
        std::fs::write(&state_p, serde_json::to_string(&st)?)?;
    }
    Ok((learner, last_row))
}

/// Distils the teachers into one hybrid policy by MSE on their mean actions over their own
/// experience. Returns the hybrid's parameters and the per-epoch loss.
pub fn distill(
    cfg: &SwarmConfig,
    tc: &PolicyTrainConfig,
    teachers: &mut [(usize, Learner)],
    source: ObstacleSource,
    csv: &Path,
    progress: &Progress,
) -> Result<(VarMap, Vec<f64>)> {
    // Experience buffers: the teachers act (sampled actions, for state coverage) in
    // obstacle environments; the labels are their mean actions.
    let mut obs: Vec<f32> = Vec::new();
    let mut labels: Vec<f32> = Vec::new();
    for (n, teacher) in teachers.iter_mut() {
        let spec = EnvSpec {
            n_agents: *n,
            n_obstacles: cfg.scenario.n_obstacles,
            horizon: tc.horizon,
            source,
            estimate_noise_m: tc.estimate_noise_m,
            wall_fraction: tc.wall_fraction,
            estimate_miss: tc.estimate_miss,
        };
        let mut env = VecEnv::new(
            cfg,
            spec,
            tc.n_envs,
            tc.seed.wrapping_mul(31).wrapping_add(*n as u64 + 500),
        )?;
        for _ in 0..tc.distill_iterations {
            let r = teacher.collect(&mut env, Stage::Joint)?;
            let (o, m) = r.observations_and_means();
            obs.extend_from_slice(o);
            labels.extend_from_slice(m);
        }
        progress.println(&format!(
            "distill {}: buffer of teacher {n} collected ({} samples so far)",
            source_name(source),
            labels.len() / 2
        ));
    }
    let vm = VarMap::new();
    let hybrid = FormationPolicy::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        cfg.physics.max_accel,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0xD157);
    mappo::orthogonal_init(&vm, &mut rng)?;
    let mut opt = AdamW::new(
        vm.all_vars(),
        ParamsAdamW {
            lr: tc.distill_lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let n = labels.len() / 2;
    let mut idx: Vec<usize> = (0..n).collect();
    let mut losses = Vec::new();
    for epoch in 0..tc.distill_epochs {
        idx.shuffle(&mut rng);
        let (mut sum, mut batches) = (0f64, 0f64);
        for chunk in idx.chunks(4096) {
            let b = chunk.len();
            let x: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| obs[i * OBS_DIM..(i + 1) * OBS_DIM].iter().copied())
                .collect();
            let y: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| labels[i * 2..i * 2 + 2].iter().copied())
                .collect();
            // The hover targets read the same rows the network does.
            let hover = (tc.hover.weight > 0.0).then(|| tc.hover.targets(&x, &cfg.physics));
            let x = Tensor::from_vec(x, (b, OBS_DIM), &Device::Cpu)?;
            let y = Tensor::from_vec(y, (b, 2), &Device::Cpu)?;
            let mean = hybrid.forward(&x, true)?;
            let mut loss = (&mean - y)?.sqr()?.mean_all()?;
            if let Some((targets, mask)) = hover {
                let hover = mappo::hover_mse(&mean, &targets, &mask)?;
                loss = (loss + (hover * tc.hover.weight)?)?;
            }
            opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? as f64;
            batches += 1.0;
        }
        let l = sum / batches.max(1.0);
        losses.push(l);
        append_row(
            csv,
            &DistillCsvRow {
                epoch,
                action_mse: l,
            },
        )?;
        progress.tick(&format!(
            "distill {} epoch {epoch}: action MSE {l:.5}",
            source_name(source)
        ));
    }
    // The hybrid's exploration noise is irrelevant when deployed; keep the teachers' mean.
    let mean_log_std: Vec<f32> = {
        let mut acc = vec![0f32; 2];
        for (_, t) in teachers.iter() {
            for (a, v) in acc.iter_mut().zip(t.actor.log_std.to_vec1::<f32>()?) {
                *a += v / teachers.len() as f32;
            }
        }
        acc
    };
    if let Some(var) = vm.data().lock().expect("var map lock").get("log_std") {
        var.set(&Tensor::from_vec(mean_log_std, 2, &Device::Cpu)?)?;
    }
    Ok((vm, losses))
}

/// Writes a policy with its manifest.
pub fn save_policy(
    vm: &VarMap,
    stem: &Path,
    kind: &str,
    tc: &PolicyTrainConfig,
    accel_scale: f64,
    metrics: serde_json::Value,
) -> Result<()> {
    let manifest = PolicyManifest {
        kind: kind.into(),
        obs_dim: OBS_DIM,
        hidden: follower::policy::HIDDEN,
        accel_scale,
        actor: follower::policy::ACTOR_VERSION.into(),
        training: training_record(tc)?,
        metrics,
    };
    policy::save(vm, &manifest, stem)?;
    Ok(())
}

/// What a policy manifest records of its training: the configuration and which scenario
/// seeds trained, chose and scored (`seeds`).
pub fn training_record(tc: &PolicyTrainConfig) -> Result<serde_json::Value> {
    let mut t = serde_json::to_value(tc)?;
    t["seeds"] = serde_json::json!({
        "trained_on": "rollout scenarios from (seed * 1000 + N) * 7919 + k * 1000003 upwards \
                       (teacher size N, stage k) and distillation's from seed * 31 + N + 500 \
                       upwards, all below 100000000",
        "chosen_on": "no checkpoint choice: each stage's last iteration and the last \
                      distillation epoch are shipped; the recipe (docs/experiments/formation.md) \
                      was chosen with `swarm eval formation --seed-set development` (episode \
                      seeds from 2000000000) and `swarm eval stress --seed-set development` \
                      (from 3000000000)",
        "reported": "metrics.evaluation_20_episodes: 20 episodes per size from seed + 90000 + N \
                     (nothing is chosen on them)",
        "scored_on": "`swarm eval formation` (--seed-set test: episode seeds from 2200000000) \
                      and `swarm eval stress` (--seed-set test: from 3200000000)",
    });
    Ok(t)
}

/// Trains every teacher and the hybrid for `source`; writes them under `out/<source>/`.
pub fn train_source(
    cfg: &SwarmConfig,
    tc: &PolicyTrainConfig,
    source: ObstacleSource,
    out: &Path,
    work: &Path,
    results: &Path,
) -> Result<Vec<EvalStats>> {
    let name = source_name(source);
    let total = tc.sizes.len() as u64 * tc.iterations.iter().sum::<usize>() as u64
        + tc.distill_epochs as u64;
    let progress = Progress::new(total);
    let t0 = Instant::now();
    let mut teachers = Vec::new();
    for &n in &tc.sizes {
        let (learner, last) = train_teacher(
            cfg,
            tc,
            n,
            source,
            &work.join(name).join(format!("teacher-{n}")),
            &results.join(name).join(format!("teacher-{n}.csv")),
            &progress,
        )?;
        let metrics = serde_json::json!({ "final_iteration": last.map(|r| serde_json::json!({
            "episodic_return": r.episodic_return, "success_rate": r.success_rate, "final_error": r.final_error,
        })) });
        save_policy(
            &learner.actor_vm,
            &out.join(name).join(format!("teacher-{n}")),
            &format!("teacher-{n}"),
            tc,
            cfg.physics.max_accel,
            metrics,
        )?;
        teachers.push((n, learner));
    }
    let teacher_s = t0.elapsed().as_secs_f64();
    let (vm, losses) = distill(
        cfg,
        tc,
        &mut teachers,
        source,
        &results.join(name).join("distill.csv"),
        &progress,
    )?;
    progress.finish();
    let hybrid = FormationPolicy::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        cfg.physics.max_accel,
    )?;
    let mut evals = Vec::new();
    for &n in &tc.sizes {
        let spec = EnvSpec {
            n_agents: n,
            n_obstacles: cfg.scenario.n_obstacles,
            horizon: cfg.lockstep.max_ticks,
            source,
            estimate_noise_m: tc.estimate_noise_m,
            wall_fraction: tc.wall_fraction,
            estimate_miss: tc.estimate_miss,
        };
        let e = evaluate(
            cfg,
            &hybrid,
            spec,
            20,
            tc.seed.wrapping_add(90_000 + n as u64),
        )?;
        progress.println(&format!(
            "hybrid {name} N={n}: success {:.2}, mean steps {:.0}, obstacle collisions {:.2}",
            e.success_rate, e.mean_steps, e.obstacle_collision_rate
        ));
        evals.push(e);
    }
    let metrics = serde_json::json!({
        "distill_final_action_mse": losses.last(),
        "teacher_training_s": teacher_s,
        "total_training_s": t0.elapsed().as_secs_f64(),
        "evaluation_20_episodes": evals,
    });
    save_policy(
        &vm,
        &out.join(name).join("hybrid"),
        "hybrid",
        tc,
        cfg.physics.max_accel,
        metrics,
    )?;
    Ok(evals)
}

/// The command line of `swarm train policy`.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyTrainArgs {
    /// mappo (the project's policies: teachers per size distilled into a hybrid, for each
    /// source) or masia (the MASIA (MAPPO port) baseline, one policy for every size).
    #[arg(long, default_value = "mappo")]
    pub method: String,
    /// Swarm sizes with a teacher each.
    #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
    pub sizes: Vec<usize>,
    /// Obstacle sources to train: semantic (broadcast estimates) and/or decaf (local).
    #[arg(long, value_delimiter = ',', default_value = "semantic,decaf")]
    pub sources: Vec<String>,
    /// Iterations of stages a, b, c.
    #[arg(long, value_delimiter = ',')]
    pub iterations: Option<Vec<usize>>,
    /// Parallel episodes per iteration.
    #[arg(long)]
    pub n_envs: Option<usize>,
    /// Steps per training episode.
    #[arg(long)]
    pub horizon: Option<u64>,
    /// Seed of scenarios, initialisation and sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Entropy bonus coefficient.
    #[arg(long)]
    pub entropy: Option<f64>,
    /// PPO minibatch size (samples).
    #[arg(long)]
    pub minibatch: Option<usize>,
    /// PPO epochs per iteration.
    #[arg(long)]
    pub ppo_epochs: Option<usize>,
    /// Initial log standard deviation of the actor's Gaussian.
    #[arg(long)]
    pub initial_log_std: Option<f64>,
    /// Actor learning rate of stage (b) (the obstacle part alone).
    #[arg(long)]
    pub obstacle_lr: Option<f64>,
    /// Share of obstacle episodes (stages b, c, distillation) with the wall layout.
    #[arg(long)]
    pub wall_fraction: Option<f64>,
    /// Train every size's stage (a) from scratch instead of from the next smaller size.
    #[arg(long)]
    pub no_warm_start: bool,
    /// Weight of the hover loss (0 trains on PPO alone, as before the safety layer).
    #[arg(long)]
    pub hover_weight: Option<f64>,
    /// Threads for candle and the kernels.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Where the shipped weights go.
    #[arg(long, default_value = "models/policy")]
    pub out: PathBuf,
    /// Checkpoints (resume by running the same command again).
    #[arg(long, default_value = "runs/train-policy")]
    pub work: PathBuf,
    /// Per-iteration CSVs.
    #[arg(long, default_value = "results/policy/training")]
    pub results: PathBuf,
    /// MASIA only: which tick's messages the aggregator reads, `previous-tick` (the shipped
    /// `masia/`) or `same-tick` (a two-phase tick; written to `masia-same-tick/`).
    #[arg(long, default_value = "previous-tick")]
    pub masia_messages: follower::masia::MessageTiming,
}

/// What the options both methods share set.
struct Shared<'a> {
    ppo: &'a mut PpoConfig,
    hover: &'a mut HoverLoss,
    initial_log_std: &'a mut f64,
    wall_fraction: &'a mut f64,
}

impl PolicyTrainArgs {
    /// Checks the options both methods share and writes those given into `to`; a minibatch
    /// counts samples (mappo, at least 2) or chunks (masia, at least 1).
    fn apply_shared(&self, min_minibatch: usize, to: Shared) -> Result<()> {
        if let Some(w) = self.wall_fraction {
            anyhow::ensure!(
                (0.0..=1.0).contains(&w),
                "--wall-fraction must be in [0, 1], got {w}"
            );
            *to.wall_fraction = w;
        }
        if let Some(e) = self.entropy {
            anyhow::ensure!(
                e.is_finite() && e >= 0.0,
                "--entropy must be a finite number >= 0, got {e}"
            );
            to.ppo.entropy = e;
        }
        if let Some(m) = self.minibatch {
            anyhow::ensure!(
                m >= min_minibatch,
                "--minibatch must be >= {min_minibatch}, got {m}"
            );
            to.ppo.minibatch = m;
        }
        if let Some(e) = self.ppo_epochs {
            anyhow::ensure!(e >= 1, "--ppo-epochs must be >= 1, got {e}");
            to.ppo.epochs = e;
        }
        if let Some(l) = self.initial_log_std {
            anyhow::ensure!(
                l.is_finite() && (-5.0..=1.0).contains(&l),
                "--initial-log-std must be in [-5, 1], got {l}"
            );
            *to.initial_log_std = l;
        }
        if let Some(w) = self.hover_weight {
            anyhow::ensure!(
                w.is_finite() && w >= 0.0,
                "--hover-weight must be a finite number >= 0, got {w}"
            );
            to.hover.weight = w;
        }
        Ok(())
    }
}

/// `swarm train policy`: validates the options, then trains each source's teachers and
/// hybrid (or, with `--method masia`, the MASIA policy) and prints their evaluation.
pub fn run(cfg: &SwarmConfig, args: &PolicyTrainArgs) -> Result<()> {
    match args.method.as_str() {
        "mappo" => {}
        "masia" => return run_masia(cfg, args),
        other => anyhow::bail!("--method: unknown method {other:?} (mappo, masia)"),
    }
    let mut tc = PolicyTrainConfig {
        sizes: args.sizes.clone(),
        seed: args.seed,
        ..Default::default()
    };
    for &n in &tc.sizes {
        anyhow::ensure!(
            (1..=8).contains(&n),
            "--sizes: {n} is outside 1..=8 (the observation holds 7 neighbours)"
        );
    }
    if let Some(it) = &args.iterations {
        anyhow::ensure!(
            it.len() == 3,
            "--iterations takes three counts (stages a,b,c), got {it:?}"
        );
        tc.iterations = [it[0], it[1], it[2]];
    }
    if let Some(e) = args.n_envs {
        anyhow::ensure!(e > 0, "--n-envs must be >= 1");
        tc.n_envs = e;
    }
    if let Some(h) = args.horizon {
        anyhow::ensure!(h > 0, "--horizon must be >= 1");
        tc.horizon = h;
    }
    args.apply_shared(
        2,
        Shared {
            ppo: &mut tc.ppo,
            hover: &mut tc.hover,
            initial_log_std: &mut tc.initial_log_std,
            wall_fraction: &mut tc.wall_fraction,
        },
    )?;
    if let Some(l) = args.obstacle_lr {
        anyhow::ensure!(
            l.is_finite() && l > 0.0 && l < 1.0,
            "--obstacle-lr must be in (0, 1), got {l}"
        );
        tc.ppo.obstacle_lr = l;
    }
    tc.warm_start = !args.no_warm_start;
    for s in &args.sources {
        let source = source_from_name(s)
            .with_context(|| format!("--sources: unknown source {s:?} (semantic, decaf)"))?;
        let evals = train_source(cfg, &tc, source, &args.out, &args.work, &args.results)?;
        for e in evals {
            println!(
                "{s} hybrid N={}: success {:.2}, mean steps {:.0}, obstacle collisions {:.2}",
                e.n, e.success_rate, e.mean_steps, e.obstacle_collision_rate
            );
        }
    }
    Ok(())
}

/// `swarm train policy --method masia`: the options that apply, then [`super::masia::train`]
/// into `<out>/masia/`.
fn run_masia(cfg: &SwarmConfig, args: &PolicyTrainArgs) -> Result<()> {
    use super::masia::{train, MasiaTrainConfig};
    let mut tc = MasiaTrainConfig {
        sizes: args.sizes.clone(),
        seed: args.seed,
        ..Default::default()
    };
    anyhow::ensure!(
        args.sources == ["semantic", "decaf"] || args.sources == ["decaf"],
        "--sources does not apply to --method masia (its followers sense locally and talk)"
    );
    if let Some(it) = &args.iterations {
        anyhow::ensure!(
            it.len() == 2,
            "--iterations takes two counts for --method masia (stages a,c), got {it:?}"
        );
        tc.iterations = [it[0], it[1]];
    }
    if let Some(e) = args.n_envs {
        anyhow::ensure!(e > 0, "--n-envs (episodes per size for masia) must be >= 1");
        tc.envs_per_size = e;
    }
    if let Some(h) = args.horizon {
        tc.horizon = h;
    }
    args.apply_shared(
        1,
        Shared {
            ppo: &mut tc.ppo,
            hover: &mut tc.hover,
            initial_log_std: &mut tc.initial_log_std,
            wall_fraction: &mut tc.wall_fraction,
        },
    )?;
    tc.messages = args.masia_messages;
    let dir = match tc.messages {
        follower::masia::MessageTiming::PreviousTick => "masia",
        follower::masia::MessageTiming::SameTick => "masia-same-tick",
    };
    let evals = train(
        cfg,
        &tc,
        &args.out.join(dir),
        &args.work.join(dir),
        &args.results.join(dir).join("train.csv"),
    )?;
    for e in evals {
        println!(
            "masia N={}: success {:.2}, mean steps {:.0}, obstacle contacts {:.2}, follower contacts {:.2}",
            e.n, e.success_rate, e.mean_steps, e.obstacle_collision_rate, e.agent_collision_rate
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    const AWKWARD: [f64; 8] = [
        -0.0,
        1.0 / 3.0,
        -2.0 / 3.0,
        1e-7,
        0.49999,
        2.5,
        12345.6789,
        f64::NAN,
    ];

    /// The teachers' `train.csv` through `append_row` reads as the hand-made header and
    /// lines did.
    #[test]
    fn iteration_csv_is_byte_identical_to_the_hand_made_lines() {
        let path = std::env::temp_dir().join(format!("policy-iter-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let mut expected = String::from("stage,iteration,agent_steps,episodic_return,success_rate,final_error,obstacle_collision_rate,sps,policy_loss,value_loss,entropy,approx_kl,clipfrac,explained_variance,hover_loss\n");
        for i in 0..AWKWARD.len() {
            let at = |j: usize| AWKWARD[(i + j) % AWKWARD.len()];
            let r = IterationRow {
                stage: Stage::Formation.name().into(),
                iteration: i,
                agent_steps: 1_000_000 * i as u64,
                episodic_return: at(0),
                success_rate: at(1),
                final_error: at(2),
                obstacle_collision_rate: at(3),
                sps: at(4),
                update: UpdateStats {
                    policy_loss: at(5),
                    value_loss: at(6),
                    entropy: at(7),
                    approx_kl: at(8),
                    clipfrac: at(9),
                    explained_variance: at(10),
                    hover_loss: at(11),
                },
            };
            append_row(&path, &IterationCsvRow::from(&r)).unwrap();
            // The old writer, verbatim.
            let u = &r.update;
            expected += &format!(
                "{},{},{},{:.4},{:.3},{:.4},{:.3},{:.0},{:.5},{:.5},{:.4},{:.5},{:.4},{:.4},{:.5}\n",
                r.stage,
                r.iteration,
                r.agent_steps,
                r.episodic_return,
                r.success_rate,
                r.final_error,
                r.obstacle_collision_rate,
                r.sps,
                u.policy_loss,
                u.value_loss,
                u.entropy,
                u.approx_kl,
                u.clipfrac,
                u.explained_variance,
                u.hover_loss
            );
        }
        let written = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(written, expected);
    }

    /// The distillation's CSV likewise.
    #[test]
    fn distill_csv_is_byte_identical_to_the_hand_made_lines() {
        let path = std::env::temp_dir().join(format!("policy-distill-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let mut expected = String::from("epoch,action_mse\n");
        for (epoch, &l) in AWKWARD.iter().enumerate() {
            append_row(
                &path,
                &DistillCsvRow {
                    epoch,
                    action_mse: l,
                },
            )
            .unwrap();
            expected += &format!("{epoch},{l:.6}\n");
        }
        let written = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(written, expected);
    }

    fn args_of(line: &[&str]) -> PolicyTrainArgs {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: PolicyTrainArgs,
        }
        use clap::Parser;
        let mut argv = vec!["train"];
        argv.extend_from_slice(line);
        Cli::try_parse_from(argv).unwrap().args
    }

    #[test]
    fn the_shared_options_land_where_given_and_bad_ones_are_named() {
        let (mut ppo, mut hover, mut log_std, mut walls) =
            (PpoConfig::default(), HoverLoss::default(), -0.5, 0.5);
        let mut apply = |line: &[&str], min: usize| {
            args_of(line).apply_shared(
                min,
                Shared {
                    ppo: &mut ppo,
                    hover: &mut hover,
                    initial_log_std: &mut log_std,
                    wall_fraction: &mut walls,
                },
            )
        };
        apply(
            &[
                "--entropy",
                "0.02",
                "--minibatch",
                "1",
                "--wall-fraction",
                "0.25",
            ],
            1,
        )
        .unwrap();
        let err = apply(&["--minibatch", "1"], 2).unwrap_err().to_string();
        assert!(err.contains("--minibatch must be >= 2"), "{err}");
        let err = apply(&["--initial-log-std", "3"], 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("--initial-log-std"), "{err}");
        let err = apply(&["--wall-fraction", "1.5"], 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("--wall-fraction"), "{err}");
        assert_eq!((ppo.entropy, ppo.minibatch, walls), (0.02, 1, 0.25));
        assert_eq!(log_std, -0.5);
    }

    /// The actor's parameters by name.
    fn actor_weights(l: &Learner) -> Vec<(String, Vec<f32>)> {
        crate::varmap_values(&l.actor_vm)
    }

    fn tiny() -> (SwarmConfig, PolicyTrainConfig) {
        let cfg = SwarmConfig::default_config();
        let tc = PolicyTrainConfig {
            sizes: vec![3],
            n_envs: 16,
            horizon: 50,
            iterations: [25, 1, 1],
            ppo: PpoConfig {
                minibatch: 1024,
                epochs: 4,
                ..Default::default()
            },
            distill_iterations: 1,
            distill_epochs: 15,
            ..Default::default()
        };
        (cfg, tc)
    }

    #[test]
    fn clipped_surrogate_on_a_toy_case() {
        let ratio = Var::new(&[1.5f32, 0.5, 1.1], &Device::Cpu).unwrap();
        let adv = Tensor::new(&[1.0f32, -1.0, 2.0], &Device::Cpu).unwrap();
        let loss = crate::ppo::clipped_surrogate_loss(ratio.as_tensor(), &adv, 0.2).unwrap();
        // min(1.5, 1.2) = 1.2; min(-0.5, -0.8) = -0.8; min(2.2, 2.2) = 2.2 -> loss -(2.6)/3.
        assert!((loss.to_scalar::<f32>().unwrap() + 2.6 / 3.0).abs() < 1e-6);
        let g = loss.backward().unwrap();
        let g: Vec<f32> = g.get(ratio.as_tensor()).unwrap().to_vec1().unwrap();
        // Clipped entries carry no gradient; the unclipped one gets -A/3.
        assert_eq!(g[0], 0.0);
        assert_eq!(g[1], 0.0);
        assert!((g[2] + 2.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn dual_clip_bounds_huge_ratios_with_negative_advantages_only() {
        let ratio = Var::new(&[1000f32, 1000.0, 0.9], &Device::Cpu).unwrap();
        let adv = Tensor::new(&[-1.0f32, 1.0, -1.0], &Device::Cpu).unwrap();
        let loss =
            crate::ppo::dual_clipped_surrogate_loss(ratio.as_tensor(), &adv, 0.2, 3.0).unwrap();
        // max(min(-1000, -1.2), -3) = -3; min(1000, 1.2) = 1.2; min(-0.9, -0.9) = -0.9.
        assert!((loss.to_scalar::<f32>().unwrap() - (3.0 - 1.2 + 0.9) / 3.0).abs() < 1e-5);
        let g = loss.backward().unwrap();
        let g: Vec<f32> = g.get(ratio.as_tensor()).unwrap().to_vec1().unwrap();
        // The bounded and the clipped entries carry no gradient; the plain one gets -A/3.
        assert_eq!(&g[..2], &[0.0, 0.0]);
        assert!((g[2] - 1.0 / 3.0).abs() < 1e-6);
        // Within the bound it is the plain clipped surrogate.
        let r = Tensor::new(&[1.5f32, 0.5, 1.1], &Device::Cpu).unwrap();
        let a = Tensor::new(&[1.0f32, -1.0, 2.0], &Device::Cpu).unwrap();
        let plain = crate::ppo::clipped_surrogate_loss(&r, &a, 0.2).unwrap();
        let dual = crate::ppo::dual_clipped_surrogate_loss(&r, &a, 0.2, 3.0).unwrap();
        assert_eq!(
            plain.to_scalar::<f32>().unwrap(),
            dual.to_scalar::<f32>().unwrap()
        );
    }

    #[test]
    fn stage_b_updates_only_the_obstacle_part() {
        let (cfg, tc) = tiny();
        let mut l = Learner::new(5.0, tc.ppo.clone(), 3).unwrap();
        let spec = EnvSpec {
            n_agents: 3,
            n_obstacles: 6,
            horizon: 10,
            source: ObstacleSource::Broadcast,
            estimate_noise_m: 0.05,
            wall_fraction: 0.5,
            estimate_miss: 0.2,
        };
        let mut env = VecEnv::new(&cfg, spec, 4, 5).unwrap();
        let before = actor_weights(&l);
        let r = l.collect(&mut env, Stage::Obstacle).unwrap();
        l.update(&r, Stage::Obstacle).unwrap();
        for ((name, a), (_, b)) in before.iter().zip(actor_weights(&l)) {
            if name.starts_with("obstacle.") {
                assert_ne!(a, &b, "{name} was trained");
            } else {
                assert_eq!(a, &b, "{name} is frozen in stage b");
            }
        }
    }

    #[test]
    fn stage_a_of_a_larger_swarm_starts_from_the_smaller_one() {
        let (cfg, mut tc) = tiny();
        tc.sizes = vec![3, 4];
        tc.n_envs = 2;
        tc.horizon = 10;
        tc.iterations = [1, 0, 0];
        let dir = std::env::temp_dir().join(format!("warm-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let progress = Progress::new(0);
        let teacher = |n: usize, tc: &PolicyTrainConfig| {
            train_teacher(
                &cfg,
                tc,
                n,
                ObstacleSource::Broadcast,
                &dir.join(format!("work/semantic/teacher-{n}")),
                &dir.join(format!("t{n}.csv")),
                &progress,
            )
            .unwrap()
            .0
        };
        let small = teacher(3, &tc);
        // No iterations of its own: the teacher for 4 is exactly where the one for 3 ended.
        let no_training = PolicyTrainConfig {
            iterations: [0, 0, 0],
            ..tc.clone()
        };
        assert_eq!(
            actor_weights(&teacher(4, &no_training)),
            actor_weights(&small)
        );
        // Without the curriculum it starts from its own initialisation.
        for d in ["work/shared/teacher-4", "work/semantic/teacher-4"] {
            let _ = std::fs::remove_dir_all(dir.join(d));
        }
        let cold = PolicyTrainConfig {
            warm_start: false,
            ..no_training
        };
        assert_ne!(actor_weights(&teacher(4, &cold)), actor_weights(&small));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn short_training_improves_return_and_distillation_lowers_the_mse() {
        let (cfg, tc) = tiny();
        let dir = std::env::temp_dir().join(format!("train-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let progress = Progress::new(0);
        let work = dir.join("work/decaf/teacher-3");
        let (learner, _) = train_teacher(
            &cfg,
            &tc,
            3,
            ObstacleSource::Local,
            &work,
            &dir.join("t.csv"),
            &progress,
        )
        .unwrap();
        // Same seeded episodes, deterministic actions: before (a fresh learner with the same
        // seed) and after training.
        let fresh = Learner::new(
            5.0,
            tc.ppo.clone(),
            tc.seed.wrapping_mul(1000).wrapping_add(3),
        )
        .unwrap();
        let eval = |p: &FormationPolicy| {
            let spec = EnvSpec {
                n_agents: 3,
                n_obstacles: 6,
                horizon: 50,
                source: ObstacleSource::Local,
                estimate_noise_m: 0.0,
                wall_fraction: 0.0,
                estimate_miss: 0.0,
            };
            evaluate(&cfg, p, spec, 8, 77).unwrap().mean_return
        };
        let (before, after) = (eval(&fresh.actor), eval(&learner.actor));
        assert!(
            after > before + 10.0,
            "return should improve: before {before:.2}, after {after:.2}"
        );
        let mut teachers = vec![(3usize, learner)];
        let (_, losses) = distill(
            &cfg,
            &tc,
            &mut teachers,
            ObstacleSource::Local,
            &dir.join("d.csv"),
            &progress,
        )
        .unwrap();
        assert!(losses.last().unwrap() < &(losses[0] * 0.5), "{losses:?}");
        // Resume: a second call finds every stage done and trains nothing.
        let lines = std::fs::read_to_string(dir.join("t.csv"))
            .unwrap()
            .lines()
            .count();
        train_teacher(
            &cfg,
            &tc,
            3,
            ObstacleSource::Local,
            &work,
            &dir.join("t.csv"),
            &progress,
        )
        .unwrap();
        assert!(
            dir.join("work/shared/teacher-3/a-formation-actor.safetensors")
                .exists(),
            "stage a is shared"
        );
        assert_eq!(
            std::fs::read_to_string(dir.join("t.csv"))
                .unwrap()
                .lines()
                .count(),
            lines
        );
    }

    /// Every shipped policy manifest says which seeds trained, chose and scored, as
    /// `save_policy` writes it.
    #[test]
    fn shipped_manifests_say_which_seeds_chose_and_which_scored() {
        let want = training_record(&PolicyTrainConfig::default()).unwrap()["seeds"].clone();
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/policy");
        let mut seen = 0;
        for source in ["semantic", "decaf"] {
            for kind in [
                "hybrid",
                "teacher-3",
                "teacher-4",
                "teacher-5",
                "teacher-6",
                "teacher-7",
                "teacher-8",
            ] {
                let path = root.join(source).join(format!("{kind}.json"));
                let m: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
                assert_eq!(m["training"]["seeds"], want, "{path:?}");
                seen += 1;
            }
        }
        assert_eq!(seen, 14);
    }
}
