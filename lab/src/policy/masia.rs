//! `swarm train policy --method masia`: the MASIA (MAPPO port) baseline trained by recurrent
//! MAPPO with MASIA's three self-supervised losses (weight 1 each, trained jointly with the
//! PPO loss, whose gradients reach the aggregation encoder, the official `rl_signal: True`).
//!
//! The networks are the follower's ([`follower::masia`]); this file adds what only training
//! needs: the auxiliary heads, the hard-copied target encoder, rollouts over every swarm size
//! at once and the chunked back-propagation through time.
//!
//! - Batch: one VecEnv per size N = 3..8 (`envs_per_size` episodes each), every episode padded
//!   to [`MAX_SLOTS`] message slots with a mask; no follower dies inside a training episode.
//! - Tick t: the aggregator reads the messages of tick t - 1 (none at t = 0: z = 0), or with
//!   `messages = same-tick` those of tick t ([`MessageTiming`]), the actor its own message of
//!   tick t ([`follower::masia`] says why); the safety layer filters every
//!   sampled action and the learner trains on what was flown (as [`super::mappo`]).
//! - Update: chunks of [`CHUNK`] ticks of one episode (all its slots), each replayed from the
//!   recurrent states stored at its first tick (MAPPO's recurrent training); PPO's clipped
//!   surrogate, entropy and the hover loss over the live followers; the project's centralised
//!   critic ([`super::mappo::Critic`], value clipping and normalisation) in place of QMIX.
//! - Auxiliary losses over the same chunks: the global state reconstructed from z by one
//!   Linear (mean squared error); SPR-style latent prediction for k = 0, 1, 2 through the
//!   latent transition model (projection 64 -> 64 -> 32, predictor 32 -> 64 -> 32, targets from
//!   the target encoder and projection, squared error summed over features); the team reward
//!   predicted from z and from the predicted latents (64 -> 64 -> 1). Target networks are
//!   hard-copied every [`TARGET_UPDATE`] gradient steps (the official 200 updates).
//! - Stages: (a) no obstacles, then (c) obstacles with the walls share; MASIA's actor has no
//!   separate obstacle part, so the project's stage (b) (that part alone) does not apply.

use super::env::{global_state_of, EnvSpec, EpisodeStats, VecEnv, CRITIC_DIM, GLOBAL_DIM};
use super::hover::HoverLoss;
use super::mappo::{gae, hover_mse, orthogonal_init, Critic, PpoConfig, ValueNorm};
use crate::csv::append_row;
use crate::ppo::{clip_grads, dual_clipped_surrogate_loss, Gaussian2};
use crate::progress::Progress;
use anyhow::{Context, Result};
use candle_core::{DType, Device, Module, Tensor, Var, D};
use candle_nn::{linear, AdamW, Linear, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use follower::masia::{
    self, Encoder, MasiaPolicy, MessageTiming, ACTOR_HIDDEN, ENC_HIDDEN, MASIA_KIND, MAX_SLOTS,
    MESSAGE_DIM, Z_DIM,
};
use follower::observation::{ObstacleSource, OBS_DIM};
use follower::policy::PolicyManifest;
use ipc_types::config::PhysicsConfig;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Ticks per chunk of the recurrent update (MAPPO's `data_chunk_length`).
pub const CHUNK: usize = 10;
/// Gradient steps between hard copies of the target encoder and projection.
pub const TARGET_UPDATE: usize = 200;
/// Latent prediction depth (the official `pred_len`).
pub const PRED_LEN: usize = 2;
const SPR_DIM: usize = 32;
const MODEL_HIDDEN: usize = 64;
const ACTION_EMBED: usize = 8;
const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Everything `swarm train policy --method masia` needs; dumped into the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MasiaTrainConfig {
    /// Swarm sizes, all trained at once.
    pub sizes: Vec<usize>,
    /// Episodes per size per iteration.
    pub envs_per_size: usize,
    /// Ticks per training episode (a multiple of [`CHUNK`]).
    pub horizon: u64,
    /// Iterations of stage (a) (no obstacles) and stage (c) (obstacles).
    pub iterations: [usize; 2],
    /// PPO settings (the other policies'; `minibatch` counts chunks here).
    pub ppo: PpoConfig,
    /// Share of the obstacle episodes with the wall layout.
    pub wall_fraction: f64,
    /// Weight of each self-supervised loss (the official 1).
    pub aux_weight: f64,
    /// Seed of everything.
    pub seed: u64,
    /// Initial log standard deviation.
    pub initial_log_std: f64,
    /// The hover loss, as for the other policies.
    pub hover: HoverLoss,
    /// Which tick's messages the aggregator reads (the deployed follower reads the same).
    #[serde(default)]
    pub messages: MessageTiming,
}

impl Default for MasiaTrainConfig {
    fn default() -> Self {
        Self {
            sizes: (3..=8).collect(),
            envs_per_size: 8,
            horizon: 150,
            iterations: [50, 200],
            ppo: PpoConfig {
                minibatch: 120,
                ..PpoConfig::default()
            },
            wall_fraction: 0.5,
            aux_weight: 1.0,
            seed: 1,
            initial_log_std: follower::policy::INITIAL_LOG_STD,
            hover: HoverLoss::default(),
            messages: MessageTiming::PreviousTick,
        }
    }
}

/// The auxiliary heads: decoder, projection, predictor, latent transition, reward.
struct AuxHeads {
    decoder: Linear,
    projection: (Linear, Linear),
    predictor: (Linear, Linear),
    action_embed: Linear,
    joint_action: (Linear, Linear),
    z_embed: (Linear, Linear),
    transition: (Linear, Linear),
    reward: (Linear, Linear),
}

fn mlp2(x: &Tensor, l: &(Linear, Linear)) -> candle_core::Result<Tensor> {
    l.1.forward(&nn::ops::relu(&l.0.forward(x)?)?)
}

fn projection(vb: VarBuilder) -> candle_core::Result<(Linear, Linear)> {
    Ok((
        linear(Z_DIM, MODEL_HIDDEN, vb.pp("l1"))?,
        linear(MODEL_HIDDEN, SPR_DIM, vb.pp("l2"))?,
    ))
}

impl AuxHeads {
    fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        let two = |name: &str, i: usize, h: usize, o: usize| -> candle_core::Result<_> {
            Ok((
                linear(i, h, vb.pp(name).pp("l1"))?,
                linear(h, o, vb.pp(name).pp("l2"))?,
            ))
        };
        Ok(Self {
            decoder: linear(Z_DIM, GLOBAL_DIM, vb.pp("decoder"))?,
            projection: projection(vb.pp("projection"))?,
            predictor: two("predictor", SPR_DIM, MODEL_HIDDEN, SPR_DIM)?,
            action_embed: linear(2, ACTION_EMBED, vb.pp("action_embed"))?,
            joint_action: two(
                "joint_action",
                ACTION_EMBED * MAX_SLOTS,
                MODEL_HIDDEN,
                MODEL_HIDDEN,
            )?,
            z_embed: two("z_embed", Z_DIM, MODEL_HIDDEN, MODEL_HIDDEN)?,
            transition: two("transition", 2 * MODEL_HIDDEN, MODEL_HIDDEN, Z_DIM)?,
            reward: two("reward", Z_DIM, MODEL_HIDDEN, 1)?,
        })
    }

    /// z (R, Z_DIM), flown actions (R * MAX_SLOTS, 2) with the slot mask (R * MAX_SLOTS, 1)
    /// -> the next z (residual, as the official `use_residual`).
    fn step(
        &self,
        z: &Tensor,
        actions: &Tensor,
        slot_mask: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let r = z.dim(0)?;
        let a = self
            .action_embed
            .forward(actions)?
            .broadcast_mul(slot_mask)?
            .reshape((r, ACTION_EMBED * MAX_SLOTS))?;
        let ja = mlp2(&nn::ops::relu(&a)?, &self.joint_action)?;
        let ze = mlp2(z, &self.z_embed)?;
        z + mlp2(&Tensor::cat(&[ze, ja], D::Minus1)?, &self.transition)?
    }

    fn predict(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        mlp2(&mlp2(z, &self.projection)?, &self.predictor)
    }
}

/// One iteration's batch, every per-tick array in (tick, episode, slot) order.
struct MasiaRollout {
    episodes: usize,
    ticks: usize,
    /// Messages (ticks, E, S, MESSAGE_DIM).
    msgs: Vec<f32>,
    /// Slot present (E * S).
    present: Vec<f32>,
    critic_in: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values_norm: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    /// Team reward (mean over the episode's followers) per (tick, episode), standardised
    /// over the batch at the end of `collect`.
    team_reward: Vec<f32>,
    /// Global state per (tick, episode).
    global: Vec<f32>,
    /// Recurrent states at the start of each tick: encoder (ticks, E * S, ENC_HIDDEN), actor
    /// (ticks, E * S, ACTOR_HIDDEN).
    enc_h: Vec<f32>,
    act_h: Vec<f32>,
    /// The policy's mean actions (ticks, E * S, 2), before sampling.
    means: Vec<f32>,
    stats: Vec<(usize, EpisodeStats)>,
}

impl MasiaRollout {
    fn rows(&self) -> usize {
        self.episodes * MAX_SLOTS
    }

    fn live_samples(&self) -> usize {
        self.present.iter().filter(|p| **p > 0.0).count() * self.ticks
    }
}

/// What one update did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MasiaUpdateStats {
    /// Clipped surrogate.
    pub policy_loss: f64,
    /// Clipped value loss.
    pub value_loss: f64,
    /// Entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Share of clipped ratios.
    pub clipfrac: f64,
    /// Hover loss.
    pub hover_loss: f64,
    /// Global-state reconstruction from z.
    pub recon_loss: f64,
    /// SPR latent prediction, summed over k = 0..=2.
    pub spr_loss: f64,
    /// Reward prediction, summed over k = 0..=2.
    pub reward_loss: f64,
}

impl MasiaUpdateStats {
    /// Every field, for summing over minibatches and averaging.
    fn fields_mut(&mut self) -> [&mut f64; 9] {
        [
            &mut self.policy_loss,
            &mut self.value_loss,
            &mut self.entropy,
            &mut self.approx_kl,
            &mut self.clipfrac,
            &mut self.hover_loss,
            &mut self.recon_loss,
            &mut self.spr_loss,
            &mut self.reward_loss,
        ]
    }
}

/// Policy, auxiliary heads, target networks, critic and optimisers.
pub struct MasiaLearner {
    /// Encoder and actor parameters (`encoder.*`, `actor.*`): what is shipped.
    pub vm: VarMap,
    /// The networks the followers run.
    pub policy: MasiaPolicy,
    aux_vm: VarMap,
    aux: AuxHeads,
    target_vm: VarMap,
    target_encoder: Encoder,
    target_projection: (Linear, Linear),
    critic_vm: VarMap,
    critic: Critic,
    vnorm: ValueNorm,
    rng: ChaCha8Rng,
    ppo: PpoConfig,
    aux_weight: f64,
    hover: Option<(HoverLoss, PhysicsConfig)>,
    optimisers: Option<(AdamW, AdamW)>,
    gradient_steps: usize,
}

fn t2(data: &[f32], rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_slice(data, (rows, cols), &Device::Cpu)
}

impl MasiaLearner {
    /// A fresh learner with seeded orthogonal initialisation (the action head at gain 0.01).
    pub fn new(tc: &MasiaTrainConfig, physics: &PhysicsConfig) -> candle_core::Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0x3A51A);
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let policy = MasiaPolicy::new(
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
            physics.max_accel,
            tc.messages,
        )?;
        let aux_vm = VarMap::new();
        let aux = AuxHeads::new(VarBuilder::from_varmap(&aux_vm, DType::F32, &dev))?;
        let critic_vm = VarMap::new();
        let critic = Critic::new(VarBuilder::from_varmap(&critic_vm, DType::F32, &dev))?;
        orthogonal_init(&vm, &mut rng)?;
        orthogonal_init(&aux_vm, &mut rng)?;
        orthogonal_init(&critic_vm, &mut rng)?;
        {
            let data = vm.data().lock().expect("var map lock");
            let w = &data["actor.mean.weight"];
            w.set(&(w.as_tensor() * (0.01 / (5.0 / 3.0)))?)?;
            data["actor.log_std"].set(&Tensor::from_vec(
                vec![tc.initial_log_std as f32; 2],
                2,
                &dev,
            )?)?;
        }
        let target_vm = VarMap::new();
        let tvb = VarBuilder::from_varmap(&target_vm, DType::F32, &dev);
        let target_encoder = Encoder::new(tvb.pp("encoder"))?;
        let target_projection = projection(tvb.pp("projection"))?;
        let mut l = Self {
            vm,
            policy,
            aux_vm,
            aux,
            target_vm,
            target_encoder,
            target_projection,
            critic_vm,
            critic,
            vnorm: ValueNorm::default(),
            rng,
            ppo: tc.ppo.clone(),
            aux_weight: tc.aux_weight,
            hover: (tc.hover.weight > 0.0).then(|| (tc.hover, physics.clone())),
            optimisers: None,
            gradient_steps: 0,
        };
        l.copy_targets()?;
        Ok(l)
    }

    /// Hard copy of the encoder and the projection into the target networks.
    fn copy_targets(&mut self) -> candle_core::Result<()> {
        let online = self.vm.data().lock().expect("var map lock");
        let aux = self.aux_vm.data().lock().expect("var map lock");
        let target = self.target_vm.data().lock().expect("var map lock");
        for (name, var) in target.iter() {
            let src = if name.starts_with("encoder.") {
                online.get(name)
            } else {
                aux.get(name)
            };
            match src {
                Some(s) => var.set(&s.as_tensor().copy()?)?,
                None => candle_core::bail!("target variable {name} has no online twin"),
            }
        }
        Ok(())
    }

    /// Plays one episode in every environment (sampled actions) and computes advantages.
    fn collect(&mut self, envs: &mut [VecEnv]) -> Result<MasiaRollout> {
        let dev = Device::Cpu;
        let e_total: usize = envs.iter().map(|v| v.n_envs()).sum();
        let ticks = envs[0].spec().horizon as usize;
        let rows = e_total * MAX_SLOTS;
        let mut present = vec![0f32; rows];
        {
            let mut e0 = 0;
            for v in envs.iter() {
                for e in 0..v.n_envs() {
                    for s in 0..v.spec().n_agents {
                        present[(e0 + e) * MAX_SLOTS + s] = 1.0;
                    }
                }
                e0 += v.n_envs();
            }
        }
        let mut r = MasiaRollout {
            episodes: e_total,
            ticks,
            msgs: Vec::with_capacity(ticks * rows * MESSAGE_DIM),
            present: present.clone(),
            critic_in: Vec::with_capacity(ticks * rows * CRITIC_DIM),
            actions: Vec::with_capacity(ticks * rows * 2),
            logp: Vec::with_capacity(ticks * rows),
            values_norm: Vec::with_capacity((ticks + 1) * rows),
            adv: vec![],
            ret: vec![],
            team_reward: Vec::with_capacity(ticks * e_total),
            global: Vec::with_capacity(ticks * e_total * GLOBAL_DIM),
            enc_h: Vec::with_capacity(ticks * rows * ENC_HIDDEN),
            act_h: Vec::with_capacity(ticks * rows * ACTOR_HIDDEN),
            means: Vec::with_capacity(ticks * rows * 2),
            stats: vec![],
        };
        let mask_t = t2(&present, e_total, MAX_SLOTS)?;
        let mut enc_h = Tensor::zeros((rows, ENC_HIDDEN), DType::F32, &dev)?;
        let mut act_h = Tensor::zeros((rows, ACTOR_HIDDEN), DType::F32, &dev)?;
        let mut rewards = Vec::with_capacity(ticks * rows);
        let gauss = Gaussian2::new(&self.policy.actor.log_std.to_vec1::<f32>()?);
        let scale = self.policy.accel_scale;
        let mut prev_msgs: Option<Tensor> = None;
        for t in 0..=ticks {
            let mut msgs = vec![0f32; rows * MESSAGE_DIM];
            let mut critic = vec![0f32; rows * CRITIC_DIM];
            let mut global = vec![0f32; e_total * GLOBAL_DIM];
            let mut e0 = 0;
            for v in envs.iter_mut() {
                let n = v.spec().n_agents;
                let (obs, cin) = v.observe();
                for e in 0..v.n_envs() {
                    for s in 0..n {
                        let row = (e0 + e) * MAX_SLOTS + s;
                        let m = masia::message(&obs[e * n + s], s);
                        msgs[row * MESSAGE_DIM..(row + 1) * MESSAGE_DIM].copy_from_slice(&m);
                        critic[row * CRITIC_DIM..(row + 1) * CRITIC_DIM]
                            .copy_from_slice(&cin[e * n + s]);
                    }
                    global[(e0 + e) * GLOBAL_DIM..(e0 + e + 1) * GLOBAL_DIM]
                        .copy_from_slice(&global_state_of(&cin[e * n]));
                }
                e0 += v.n_envs();
            }
            let v: Vec<f32> = self
                .critic
                .forward(&t2(&critic, rows, CRITIC_DIM)?)?
                .to_vec1()?;
            r.values_norm.extend(&v);
            if t == ticks {
                break;
            }
            r.enc_h.extend(enc_h.flatten_all()?.to_vec1::<f32>()?);
            r.act_h.extend(act_h.flatten_all()?.to_vec1::<f32>()?);
            if self.policy.timing == MessageTiming::SameTick {
                prev_msgs = Some(Tensor::from_slice(
                    &msgs,
                    (e_total, MAX_SLOTS, MESSAGE_DIM),
                    &dev,
                )?);
            }
            let z = match &prev_msgs {
                None => Tensor::zeros((e_total, Z_DIM), DType::F32, &dev)?,
                Some(p) => {
                    let (z, h) = self.policy.encoder.step(p, &mask_t, &enc_h)?;
                    enc_h = h;
                    z
                }
            };
            let x = t2(&msgs, rows, MESSAGE_DIM)?;
            let z_rows = repeat_per_slot(&z)?;
            let (mean, h) = self.policy.actor.step(&x, &z_rows, &act_h)?;
            act_h = h;
            let mean: Vec<f32> = mean.flatten_all()?.to_vec1()?;
            r.means.extend_from_slice(&mean);
            let first = r.actions.len();
            let mut accel_all = vec![Vector2::zeros(); rows];
            for i in 0..rows {
                let (a, logp) = gauss.sample(&mut self.rng, &mean[2 * i..2 * i + 2]);
                r.logp.push(logp);
                r.actions.extend(a);
                accel_all[i] = Vector2::new(a[0] as f64, a[1] as f64) * scale;
            }
            let first_logp = r.logp.len() - rows;
            let mut step_rewards = vec![0f32; rows];
            let mut e0 = 0;
            let mut team = vec![0f32; e_total];
            for v in envs.iter_mut() {
                let n = v.spec().n_agents;
                let mut accel: Vec<Vector2<f64>> = (0..v.n_envs())
                    .flat_map(|e| (0..n).map(move |s| (e, s)))
                    .map(|(e, s)| accel_all[(e0 + e) * MAX_SLOTS + s])
                    .collect();
                let rw = v.step(&mut accel)?;
                for e in 0..v.n_envs() {
                    for s in 0..n {
                        let row = (e0 + e) * MAX_SLOTS + s;
                        step_rewards[row] = rw[e * n + s];
                        team[e0 + e] += rw[e * n + s] / n as f32;
                        // Shielded rollouts: store what was flown and its log-probability.
                        let flown = accel[e * n + s] / scale;
                        let a = [flown.x as f32, flown.y as f32];
                        let stored = &mut r.actions[first + 2 * row..first + 2 * row + 2];
                        if a[0] != stored[0] || a[1] != stored[1] {
                            r.logp[first_logp + row] = gauss.logp(&a, &mean[2 * row..2 * row + 2]);
                            stored.copy_from_slice(&a);
                        }
                    }
                }
                e0 += v.n_envs();
            }
            rewards.extend(step_rewards);
            r.team_reward.extend(team);
            r.global.extend(global);
            r.critic_in.extend(critic);
            prev_msgs = Some(Tensor::from_slice(
                &msgs,
                (e_total, MAX_SLOTS, MESSAGE_DIM),
                &dev,
            )?);
            r.msgs.extend(msgs);
        }
        for (k, v) in envs.iter_mut().enumerate() {
            let n = v.spec().n_agents;
            r.stats
                .extend(v.finish()?.into_iter().map(|s| (n, s)).collect::<Vec<_>>());
            let _ = k;
        }
        // The reward-prediction target is the team reward standardised over the batch (the
        // official config standardises rewards): raw, at about -28 per tick, its loss starts
        // near 2000 and swamps the PPO loss it is added to.
        let n = r.team_reward.len().max(1) as f64;
        let m = r.team_reward.iter().map(|x| *x as f64).sum::<f64>() / n;
        let sd = (r
            .team_reward
            .iter()
            .map(|x| (*x as f64 - m).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
            .max(1e-6);
        for x in &mut r.team_reward {
            *x = ((*x as f64 - m) / sd) as f32;
        }
        let raw: Vec<f32> = r
            .values_norm
            .iter()
            .map(|v| self.vnorm.denormalize(*v))
            .collect();
        let (adv, ret) = gae(&rewards, &raw, rows, self.ppo.gamma, self.ppo.lambda);
        r.values_norm.truncate(ticks * rows);
        r.adv = adv;
        r.ret = ret;
        Ok(r)
    }

    /// PPO epochs over the chunks of the batch, with the self-supervised losses.
    fn update(&mut self, r: &MasiaRollout) -> Result<MasiaUpdateStats> {
        let p = self.ppo.clone();
        let rows = r.rows();
        let mut vars: Vec<Var> = self.vm.all_vars();
        vars.extend(self.aux_vm.all_vars());
        let cvars = self.critic_vm.all_vars();
        if self.optimisers.is_none() {
            let adam = |lr: f64| ParamsAdamW {
                lr,
                weight_decay: 0.0,
                eps: 1e-5,
                ..Default::default()
            };
            self.optimisers = Some((
                AdamW::new(vars.clone(), adam(p.lr))?,
                AdamW::new(cvars.clone(), adam(p.critic_lr))?,
            ));
        }
        // Advantages normalised over the live samples; returns in the updated normalisation.
        let live: Vec<usize> = (0..r.ticks * rows)
            .filter(|k| r.present[k % rows] > 0.0)
            .collect();
        let n = live.len() as f64;
        let am = live.iter().map(|&k| r.adv[k] as f64).sum::<f64>() / n;
        let asd = (live
            .iter()
            .map(|&k| (r.adv[k] as f64 - am).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
            + 1e-8;
        let adv: Vec<f32> = r
            .adv
            .iter()
            .map(|a| ((*a as f64 - am) / asd) as f32)
            .collect();
        let old = self.vnorm;
        let live_ret: Vec<f32> = live.iter().map(|&k| r.ret[k]).collect();
        self.vnorm.update(&live_ret);
        let ret_n: Vec<f32> = r.ret.iter().map(|x| self.vnorm.normalize(*x)).collect();
        let old_v: Vec<f32> = r
            .values_norm
            .iter()
            .map(|v| self.vnorm.normalize(old.denormalize(*v)))
            .collect();

        let mut chunks: Vec<(usize, usize)> = (0..r.episodes)
            .flat_map(|e| (0..r.ticks / CHUNK).map(move |c| (e, c * CHUNK)))
            .collect();
        let mut stats = MasiaUpdateStats::default();
        let mut batches = 0f64;
        for _ in 0..p.epochs {
            chunks.shuffle(&mut self.rng);
            for mb in chunks.chunks(p.minibatch.max(1)) {
                let mut s = self.minibatch(r, mb, &adv, &ret_n, &old_v, &vars, &cvars)?;
                for (acc, v) in stats.fields_mut().into_iter().zip(s.fields_mut()) {
                    *acc += *v;
                }
                batches += 1.0;
                self.gradient_steps += 1;
                if self.gradient_steps % TARGET_UPDATE == 0 {
                    self.copy_targets()?;
                }
            }
        }
        for v in stats.fields_mut() {
            *v /= batches.max(1.0);
        }
        Ok(stats)
    }

    /// Replays the chunks `mb` from their stored recurrent states: the actor's means, the
    /// online and target latents per tick, and what the losses need beside them.
    fn replay(&self, r: &MasiaRollout, mb: &[(usize, usize)]) -> Result<Replay> {
        let dev = Device::Cpu;
        let c = mb.len();
        let rows = r.rows();
        let slot_rows = c * MAX_SLOTS;
        let gather_rows = |src: &[f32], w: usize, t: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(slot_rows * w);
            for &(e, t0) in mb {
                let at = ((t0 + t) * rows + e * MAX_SLOTS) * w;
                out.extend_from_slice(&src[at..at + MAX_SLOTS * w]);
            }
            out
        };
        let present: Vec<f32> = mb
            .iter()
            .flat_map(|&(e, _)| {
                r.present[e * MAX_SLOTS..(e + 1) * MAX_SLOTS]
                    .iter()
                    .copied()
            })
            .collect();
        let mask = t2(&present, c, MAX_SLOTS)?;
        let slot_mask = t2(&present, slot_rows, 1)?;
        let mut enc_h = t2(&gather_rows(&r.enc_h, ENC_HIDDEN, 0), slot_rows, ENC_HIDDEN)?;
        let mut tgt_h = enc_h.clone();
        let mut act_h = t2(
            &gather_rows(&r.act_h, ACTOR_HIDDEN, 0),
            slot_rows,
            ACTOR_HIDDEN,
        )?;
        let (mut means, mut zs, mut tzs, mut obs_rows) = (vec![], vec![], vec![], vec![]);
        for t in 0..CHUNK {
            // The aggregator of tick t reads the messages of tick t - 1; at an episode's first
            // tick there are none: z = 0 and the hidden states stay zero (as in `collect`).
            // Same-tick timing reads those of tick t, always there.
            let lag = self.policy.timing.lag();
            let mut prev = Vec::with_capacity(slot_rows * MESSAGE_DIM);
            let mut has_prev = Vec::with_capacity(c);
            for &(e, t0) in mb {
                if t0 + t < lag {
                    prev.extend(std::iter::repeat_n(0f32, MAX_SLOTS * MESSAGE_DIM));
                    has_prev.push(0f32);
                } else {
                    let at = ((t0 + t - lag) * rows + e * MAX_SLOTS) * MESSAGE_DIM;
                    prev.extend_from_slice(&r.msgs[at..at + MAX_SLOTS * MESSAGE_DIM]);
                    has_prev.push(1f32);
                }
            }
            let prev = Tensor::from_vec(prev, (c, MAX_SLOTS, MESSAGE_DIM), &dev)?;
            let keep_z = t2(&has_prev, c, 1)?;
            let keep_h = keep_z.repeat((1, MAX_SLOTS))?.reshape((slot_rows, 1))?;
            let (z, h) = self.policy.encoder.step(&prev, &mask, &enc_h)?;
            let z = z.broadcast_mul(&keep_z)?;
            enc_h = h.broadcast_mul(&keep_h)?;
            let (tz, th) = self.target_encoder.step(&prev, &mask, &tgt_h)?;
            let tz = tz.broadcast_mul(&keep_z)?.detach();
            tgt_h = th.broadcast_mul(&keep_h)?.detach();
            let now = gather_rows(&r.msgs, MESSAGE_DIM, t);
            let x = t2(&now, slot_rows, MESSAGE_DIM)?;
            let (mean, h) = self.policy.actor.step(&x, &repeat_per_slot(&z)?, &act_h)?;
            act_h = h;
            means.push(mean);
            zs.push(z);
            tzs.push(tz);
            obs_rows.extend(
                now.chunks_exact(MESSAGE_DIM)
                    .flat_map(|m| m[..OBS_DIM].iter().copied()),
            );
        }
        Ok(Replay {
            means,
            zs,
            tzs,
            obs_rows,
            present,
            slot_mask,
        })
    }

    /// One gradient step on the chunks `mb` ((episode, first tick) each).
    #[allow(clippy::too_many_arguments)]
    fn minibatch(
        &mut self,
        r: &MasiaRollout,
        mb: &[(usize, usize)],
        adv: &[f32],
        ret_n: &[f32],
        old_v: &[f32],
        vars: &[Var],
        cvars: &[Var],
    ) -> Result<MasiaUpdateStats> {
        let p = &self.ppo;
        let dev = Device::Cpu;
        let c = mb.len();
        let rows = r.rows();
        let slot_rows = c * MAX_SLOTS;
        // Gathers, per tick of the chunk, the slot rows of the chosen episodes.
        let gather_rows = |src: &[f32], w: usize, t: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(slot_rows * w);
            for &(e, t0) in mb {
                let at = ((t0 + t) * rows + e * MAX_SLOTS) * w;
                out.extend_from_slice(&src[at..at + MAX_SLOTS * w]);
            }
            out
        };
        let gather_eps = |src: &[f32], w: usize, t: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(c * w);
            for &(e, t0) in mb {
                let at = ((t0 + t) * r.episodes + e) * w;
                out.extend_from_slice(&src[at..at + w]);
            }
            out
        };
        let Replay {
            means,
            zs,
            tzs,
            obs_rows,
            present,
            slot_mask,
        } = self.replay(r, mb)?;
        let mean = Tensor::cat(&means, 0)?; // (CHUNK * slot_rows, 2)
        let live: Vec<u32> = (0..CHUNK * slot_rows)
            .filter(|k| present[k % slot_rows] > 0.0)
            .map(|k| k as u32)
            .collect();
        let b = live.len();
        let idx = Tensor::from_slice(&live, b, &dev)?;
        let per_tick = |src: &[f32], w: usize| -> Vec<f32> {
            (0..CHUNK).flat_map(|t| gather_rows(src, w, t)).collect()
        };
        let pick = |v: Vec<f32>, w: usize| -> Result<Tensor> {
            Ok(t2(&v, CHUNK * slot_rows, w)?.index_select(&idx, 0)?)
        };
        let act = pick(per_tick(&r.actions, 2), 2)?;
        let old_logp = pick(per_tick(&r.logp, 1), 1)?.squeeze(1)?;
        let a_t = pick(per_tick(adv, 1), 1)?.squeeze(1)?;
        let ret_t = pick(per_tick(ret_n, 1), 1)?.squeeze(1)?;
        let oldv_t = pick(per_tick(old_v, 1), 1)?.squeeze(1)?;
        let cin = pick(per_tick(&r.critic_in, CRITIC_DIM), CRITIC_DIM)?;
        let mean_live = mean.index_select(&idx, 0)?;
        let log_std = &self.policy.actor.log_std;
        let zn = act
            .broadcast_sub(&mean_live)?
            .broadcast_div(&log_std.exp()?.unsqueeze(0)?)?;
        let logp =
            ((zn.sqr()?.sum(D::Minus1)? * -0.5)?.broadcast_sub(&log_std.sum_all()?)? - LN_2PI)?;
        let ratio = (&logp - &old_logp)?.clamp(-20f32, 20f32)?.exp()?;
        let policy_loss = dual_clipped_surrogate_loss(&ratio, &a_t, p.clip, p.dual_clip)?;
        let entropy = (log_std.sum_all()? + (1.0 + LN_2PI))?;
        let mut loss = (&policy_loss - (&entropy * p.entropy)?)?;
        let mut out = MasiaUpdateStats::default();
        if let Some((h, physics)) = &self.hover {
            let live_obs: Vec<f32> = live
                .iter()
                .flat_map(|&k| {
                    let k = k as usize;
                    obs_rows[k * OBS_DIM..(k + 1) * OBS_DIM].iter().copied()
                })
                .collect();
            let (targets, hmask) = h.targets(&live_obs, physics);
            if hmask.iter().sum::<f32>() > 0.0 {
                let hl = hover_mse(&mean_live, &targets, &hmask)?;
                out.hover_loss = hl.to_scalar::<f32>()? as f64;
                loss = (loss + (hl * h.weight)?)?;
            }
        }
        // Self-supervised losses over (tick, chunk).
        let z_all = Tensor::stack(&zs, 0)?; // (CHUNK, c, Z)
        let global = Tensor::from_vec(
            (0..CHUNK)
                .flat_map(|t| gather_eps(&r.global, GLOBAL_DIM, t))
                .collect(),
            (CHUNK, c, GLOBAL_DIM),
            &dev,
        )?;
        let team = Tensor::from_vec(
            (0..CHUNK)
                .flat_map(|t| gather_eps(&r.team_reward, 1, t))
                .collect(),
            (CHUNK, c, 1),
            &dev,
        )?;
        let flat = |x: &Tensor, w: usize| x.reshape((x.dim(0)? * c, w));
        let recon = (self.aux.decoder.forward(&flat(&z_all, Z_DIM)?)?
            - flat(&global, GLOBAL_DIM)?)?
        .sqr()?
        .mean_all()?;
        let target_proj = mlp2(
            &flat(&Tensor::stack(&tzs, 0)?, Z_DIM)?,
            &self.target_projection,
        )?
        .detach()
        .reshape((CHUNK, c, SPR_DIM))?;
        let actions_all = Tensor::from_vec(per_tick(&r.actions, 2), (CHUNK, slot_rows, 2), &dev)?;
        let mut spr = Tensor::zeros((), DType::F32, &dev)?;
        let mut rew = Tensor::zeros((), DType::F32, &dev)?;
        let mut cur = z_all.clone();
        for k in 0..=PRED_LEN {
            let len = CHUNK - k;
            if k > 0 {
                let prev = cur.narrow(0, 0, len)?;
                let a = actions_all.narrow(0, k - 1, len)?;
                let sm = slot_mask.unsqueeze(0)?.repeat((len, 1, 1))?;
                cur = self
                    .aux
                    .step(
                        &flat(&prev, Z_DIM)?,
                        &a.reshape((len * slot_rows, 2))?,
                        &sm.reshape((len * slot_rows, 1))?,
                    )?
                    .reshape((len, c, Z_DIM))?;
            }
            let pred = self.aux.predict(&flat(&cur, Z_DIM)?)?;
            let tgt = flat(&target_proj.narrow(0, k, len)?, SPR_DIM)?;
            spr = (spr + (pred - tgt)?.sqr()?.sum(D::Minus1)?.mean_all()?)?;
            let rp = mlp2(&flat(&cur, Z_DIM)?, &self.aux.reward)?;
            let rt = flat(&team.narrow(0, k, len)?, 1)?;
            rew = (rew + (rp - rt)?.sqr()?.mean_all()?)?;
        }
        out.recon_loss = recon.to_scalar::<f32>()? as f64;
        out.spr_loss = spr.to_scalar::<f32>()? as f64;
        out.reward_loss = rew.to_scalar::<f32>()? as f64;
        loss = (loss + ((recon + spr)? + rew)?.affine(self.aux_weight, 0.0)?)?;
        let (opt_a, opt_c) = self.optimisers.as_mut().expect("built in update");
        let mut g = loss.backward()?;
        clip_grads(&mut g, vars, p.max_grad_norm)?;
        opt_a.step(&g)?;

        let v = self.critic.forward(&cin)?;
        let v_clip = (&oldv_t + (&v - &oldv_t)?.clamp(-p.clip, p.clip)?)?;
        let vl = (&v - &ret_t)?
            .sqr()?
            .maximum(&(&v_clip - &ret_t)?.sqr()?)?
            .mean_all()?;
        let mut gc = vl.backward()?;
        clip_grads(&mut gc, cvars, p.max_grad_norm)?;
        opt_c.step(&gc)?;

        let lr: Vec<f32> = (&old_logp - &logp)?.to_vec1()?;
        let rv: Vec<f32> = ratio.to_vec1()?;
        out.approx_kl = lr.iter().map(|x| *x as f64).sum::<f64>() / b as f64;
        out.clipfrac = rv
            .iter()
            .filter(|x| (**x as f64 - 1.0).abs() > p.clip)
            .count() as f64
            / b as f64;
        out.policy_loss = policy_loss.to_scalar::<f32>()? as f64;
        out.value_loss = vl.to_scalar::<f32>()? as f64;
        out.entropy = entropy.to_scalar::<f32>()? as f64;
        Ok(out)
    }
}

/// What [`MasiaLearner::replay`] gives.
struct Replay {
    /// Mean actions per tick (slot rows, 2).
    means: Vec<Tensor>,
    /// Online latents per tick (chunks, Z_DIM).
    zs: Vec<Tensor>,
    /// Target latents per tick (no gradient).
    tzs: Vec<Tensor>,
    /// The observations of every (tick, slot row), OBS_DIM each.
    obs_rows: Vec<f32>,
    /// Slot present per slot row.
    present: Vec<f32>,
    /// The same as a (slot rows, 1) tensor.
    slot_mask: Tensor,
}

/// z (E, Z_DIM) -> one row per slot (E * MAX_SLOTS, Z_DIM).
fn repeat_per_slot(z: &Tensor) -> candle_core::Result<Tensor> {
    let e = z.dim(0)?;
    z.unsqueeze(1)?
        .repeat((1, MAX_SLOTS, 1))?
        .reshape((e * MAX_SLOTS, Z_DIM))
}

/// One CSV row per iteration (results/policy/training/masia/train.csv).
#[derive(Debug, Clone, Serialize)]
pub struct MasiaIterationRow {
    /// `a-formation` or `c-joint`.
    pub stage: String,
    /// Iteration within the stage.
    pub iteration: usize,
    /// Live agent-steps so far.
    pub agent_steps: u64,
    /// Mean over episodes of the per-agent return.
    pub episodic_return: f64,
    /// Episodes that reached the formation.
    pub success_rate: f64,
    /// Mean formation error at the end (m).
    pub final_error: f64,
    /// Episodes with a follower-obstacle contact.
    pub obstacle_collision_rate: f64,
    /// Episodes with a follower-follower contact.
    pub agent_collision_rate: f64,
    /// Live agent-steps per second (rollout + update).
    pub sps: f64,
    /// Clipped surrogate.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Entropy.
    pub entropy: f64,
    /// Approximate KL.
    pub approx_kl: f64,
    /// Clipped share.
    pub clipfrac: f64,
    /// Hover loss.
    pub hover_loss: f64,
    /// Reconstruction loss.
    pub recon_loss: f64,
    /// SPR loss (k = 0..=2 summed).
    pub spr_loss: f64,
    /// Reward-prediction loss (k = 0..=2 summed).
    pub reward_loss: f64,
}

/// The two stages MASIA trains through.
const STAGES: [(&str, bool); 2] = [("a-formation", false), ("c-joint", true)];

fn stage_envs(
    cfg: &SwarmConfig,
    tc: &MasiaTrainConfig,
    obstacles: bool,
    seed: u64,
) -> Result<Vec<VecEnv>> {
    tc.sizes
        .iter()
        .map(|&n| {
            let spec = EnvSpec {
                n_agents: n,
                n_obstacles: if obstacles {
                    cfg.scenario.n_obstacles
                } else {
                    0
                },
                horizon: tc.horizon,
                source: ObstacleSource::Local,
                estimate_noise_m: 0.0,
                wall_fraction: if obstacles { tc.wall_fraction } else { 0.0 },
                estimate_miss: 0.0,
            };
            VecEnv::new(
                cfg,
                spec,
                tc.envs_per_size,
                seed.wrapping_add(n as u64 * 100_003),
            )
        })
        .collect()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct StageDone {
    vnorm: ValueNorm,
    agent_steps: u64,
    gradient_steps: usize,
}

/// Trains (or resumes, stage by stage, from `work`) and writes `out/masia.{safetensors,json}`.
pub fn train(
    cfg: &SwarmConfig,
    tc: &MasiaTrainConfig,
    out: &Path,
    work: &Path,
    csv: &Path,
) -> Result<Vec<MasiaEvalStats>> {
    anyhow::ensure!(
        tc.horizon as usize % CHUNK == 0 && tc.horizon > 0,
        "MASIA's horizon must be a positive multiple of {CHUNK} ticks, got {}",
        tc.horizon
    );
    for &n in &tc.sizes {
        anyhow::ensure!(
            (1..=MAX_SLOTS).contains(&n),
            "--sizes: {n} is outside 1..={MAX_SLOTS} (MASIA's message slots)"
        );
    }
    std::fs::create_dir_all(work)?;
    let mut l = MasiaLearner::new(tc, &cfg.physics)?;
    let progress = Progress::new(tc.iterations.iter().sum::<usize>() as u64);
    let t0 = Instant::now();
    let mut agent_steps = 0u64;
    for (k, (name, obstacles)) in STAGES.into_iter().enumerate() {
        let (vm_p, aux_p, critic_p, state_p) = (
            work.join(format!("{name}-policy.safetensors")),
            work.join(format!("{name}-aux.safetensors")),
            work.join(format!("{name}-critic.safetensors")),
            work.join(format!("{name}.json")),
        );
        if state_p.exists() {
            let st: StageDone = serde_json::from_str(&std::fs::read_to_string(&state_p)?)
                .with_context(|| format!("{}", state_p.display()))?;
            l.vm.load(&vm_p)?;
            l.aux_vm.load(&aux_p)?;
            l.critic_vm.load(&critic_p)?;
            l.vnorm = st.vnorm;
            l.gradient_steps = st.gradient_steps;
            l.copy_targets()?;
            agent_steps = st.agent_steps;
            progress.println(&format!(
                "masia {name}: done, resumed from {}",
                work.display()
            ));
            for _ in 0..tc.iterations[k] {
                progress.tick(&format!("masia {name}: resumed"));
            }
            continue;
        }
        let seed = tc
            .seed
            .wrapping_mul(7919)
            .wrapping_add(k as u64 * 1_000_003)
            .wrapping_add(40_000_000);
        let mut envs = stage_envs(cfg, tc, obstacles, seed)?;
        for it in 0..tc.iterations[k] {
            let t1 = Instant::now();
            let r = l.collect(&mut envs)?;
            let u = l.update(&r)?;
            agent_steps += r.live_samples() as u64;
            let eps = &r.stats;
            let ne = eps.len().max(1) as f64;
            let per_agent =
                |f: &dyn Fn(&EpisodeStats) -> f64| eps.iter().map(|(_, s)| f(s)).sum::<f64>() / ne;
            let row = MasiaIterationRow {
                stage: name.into(),
                iteration: it,
                agent_steps,
                episodic_return: per_agent(&|s| s.ret),
                success_rate: per_agent(&|s| s.formed_at.is_some() as u8 as f64),
                final_error: per_agent(&|s| s.final_error),
                obstacle_collision_rate: per_agent(&|s| (s.obstacle_collisions > 0) as u8 as f64),
                agent_collision_rate: per_agent(&|s| (s.agent_collisions > 0) as u8 as f64),
                sps: r.live_samples() as f64 / t1.elapsed().as_secs_f64(),
                policy_loss: u.policy_loss,
                value_loss: u.value_loss,
                entropy: u.entropy,
                approx_kl: u.approx_kl,
                clipfrac: u.clipfrac,
                hover_loss: u.hover_loss,
                recon_loss: u.recon_loss,
                spr_loss: u.spr_loss,
                reward_loss: u.reward_loss,
            };
            append_row(csv, &row)?;
            progress.tick(&format!(
                "masia {name} it {it}: return {:.2}, success {:.2}, error {:.3} m, recon {:.3}, spr {:.3}, {:.0} sps",
                row.episodic_return, row.success_rate, row.final_error, row.recon_loss, row.spr_loss, row.sps
            ));
        }
        l.vm.save(&vm_p)?;
        l.aux_vm.save(&aux_p)?;
        l.critic_vm.save(&critic_p)?;
        let st = StageDone {
            vnorm: l.vnorm,
            agent_steps,
            gradient_steps: l.gradient_steps,
        };
        std::fs::write(&state_p, serde_json::to_string(&st)?)?;
    }
    progress.finish();
    let training_s = t0.elapsed().as_secs_f64();
    let mut evals = Vec::new();
    for &n in &tc.sizes {
        let e = evaluate(
            cfg,
            &l.policy,
            n,
            20,
            tc.seed.wrapping_add(90_000 + n as u64),
        )?;
        evals.push(e);
    }
    let mut training = serde_json::to_value(tc)?;
    training["seeds"] = serde_json::json!({
        "trained_on": "rollout scenarios from (seed * 7919 + k * 1000003 + 40000000) + N * 100003 \
                       upwards (stage k, size N), all below 100000000",
        "chosen_on": "no checkpoint choice: the last iteration of stage c is shipped",
        "reported": "metrics.evaluation_20_episodes: 20 episodes per size from seed + 90000 + N",
        "scored_on": "`swarm eval formation` (--seed-set test: episode seeds from 2200000000)",
    });
    let manifest = PolicyManifest {
        kind: MASIA_KIND.into(),
        obs_dim: OBS_DIM,
        hidden: ACTOR_HIDDEN,
        accel_scale: cfg.physics.max_accel,
        actor: tc.messages.actor_version().into(),
        training,
        metrics: serde_json::json!({
            "total_training_s": training_s,
            "agent_steps": agent_steps,
            "gradient_steps": l.gradient_steps,
            "evaluation_20_episodes": evals,
        }),
    };
    follower::policy::save(&l.vm, &manifest, &out.join("masia"))?;
    Ok(evals)
}

/// How MASIA did on fresh episodes of one size (deterministic actions, lossless messages).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MasiaEvalStats {
    /// Followers.
    pub n: usize,
    /// Episodes.
    pub episodes: usize,
    /// Share that formed.
    pub success_rate: f64,
    /// Mean ticks to formation over those that formed.
    pub mean_steps: f64,
    /// Share with a follower-obstacle contact.
    pub obstacle_collision_rate: f64,
    /// Share with a follower-follower contact.
    pub agent_collision_rate: f64,
}

/// `episodes` training-style episodes of `n` followers (obstacles on, the training walls
/// share) flown with the mean action.
pub fn evaluate(
    cfg: &SwarmConfig,
    policy: &MasiaPolicy,
    n: usize,
    episodes: usize,
    seed: u64,
) -> Result<MasiaEvalStats> {
    let dev = Device::Cpu;
    let tc = MasiaTrainConfig::default();
    let spec = EnvSpec {
        n_agents: n,
        n_obstacles: cfg.scenario.n_obstacles,
        horizon: cfg.lockstep.max_ticks,
        source: ObstacleSource::Local,
        estimate_noise_m: 0.0,
        wall_fraction: tc.wall_fraction,
        estimate_miss: 0.0,
    };
    let mut env = VecEnv::new(cfg, spec, episodes, seed)?;
    let rows = episodes * MAX_SLOTS;
    let mut present = vec![0f32; rows];
    for e in 0..episodes {
        present[e * MAX_SLOTS..e * MAX_SLOTS + n].fill(1.0);
    }
    let mask = t2(&present, episodes, MAX_SLOTS)?;
    let mut enc_h = Tensor::zeros((rows, ENC_HIDDEN), DType::F32, &dev)?;
    let mut act_h = Tensor::zeros((rows, ACTOR_HIDDEN), DType::F32, &dev)?;
    let mut prev: Option<Tensor> = None;
    for _ in 0..spec.horizon {
        let (obs, _) = env.observe();
        let mut msgs = vec![0f32; rows * MESSAGE_DIM];
        for e in 0..episodes {
            for s in 0..n {
                let row = e * MAX_SLOTS + s;
                msgs[row * MESSAGE_DIM..(row + 1) * MESSAGE_DIM]
                    .copy_from_slice(&masia::message(&obs[e * n + s], s));
            }
        }
        if policy.timing == MessageTiming::SameTick {
            prev = Some(Tensor::from_slice(
                &msgs,
                (episodes, MAX_SLOTS, MESSAGE_DIM),
                &dev,
            )?);
        }
        let z = match &prev {
            None => Tensor::zeros((episodes, Z_DIM), DType::F32, &dev)?,
            Some(p) => {
                let (z, h) = policy.encoder.step(p, &mask, &enc_h)?;
                enc_h = h;
                z
            }
        };
        let (mean, h) = policy.actor.step(
            &t2(&msgs, rows, MESSAGE_DIM)?,
            &repeat_per_slot(&z)?,
            &act_h,
        )?;
        act_h = h;
        let mean: Vec<f32> = mean.flatten_all()?.to_vec1()?;
        let mut accel: Vec<Vector2<f64>> = (0..episodes)
            .flat_map(|e| (0..n).map(move |s| e * MAX_SLOTS + s))
            .map(|row| {
                Vector2::new(mean[2 * row] as f64, mean[2 * row + 1] as f64) * policy.accel_scale
            })
            .collect();
        env.step(&mut accel)?;
        prev = Some(Tensor::from_vec(
            msgs,
            (episodes, MAX_SLOTS, MESSAGE_DIM),
            &dev,
        )?);
    }
    let eps = env.finish()?;
    let ok: Vec<u64> = eps.iter().filter_map(|e| e.formed_at).collect();
    let share = |f: &dyn Fn(&EpisodeStats) -> bool| {
        eps.iter().filter(|e| f(e)).count() as f64 / episodes.max(1) as f64
    };
    Ok(MasiaEvalStats {
        n,
        episodes,
        success_rate: ok.len() as f64 / episodes.max(1) as f64,
        mean_steps: if ok.is_empty() {
            f64::NAN
        } else {
            ok.iter().sum::<u64>() as f64 / ok.len() as f64
        },
        obstacle_collision_rate: share(&|e| e.obstacle_collisions > 0),
        agent_collision_rate: share(&|e| e.agent_collisions > 0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> (SwarmConfig, MasiaTrainConfig) {
        let cfg = SwarmConfig::default_config();
        let tc = MasiaTrainConfig {
            sizes: vec![3, 5],
            envs_per_size: 2,
            horizon: 20,
            iterations: [1, 1],
            ppo: PpoConfig {
                minibatch: 3,
                epochs: 2,
                ..Default::default()
            },
            ..Default::default()
        };
        (cfg, tc)
    }

    #[test]
    fn an_update_moves_every_network_and_the_targets_only_when_copied() {
        let (cfg, tc) = tiny();
        let mut l = MasiaLearner::new(&tc, &cfg.physics).unwrap();
        let mut envs = stage_envs(&cfg, &tc, true, 11).unwrap();
        let r = l.collect(&mut envs).unwrap();
        assert_eq!(r.episodes, 4);
        assert_eq!(r.live_samples(), 20 * (2 * 3 + 2 * 5));
        let before = crate::varmap_values(&l.vm);
        let aux_before = crate::varmap_values(&l.aux_vm);
        let target_before = crate::varmap_values(&l.target_vm);
        let u = l.update(&r).unwrap();
        for v in [
            u.policy_loss,
            u.recon_loss,
            u.spr_loss,
            u.reward_loss,
            u.value_loss,
        ] {
            assert!(v.is_finite(), "{u:?}");
        }
        assert!(u.recon_loss > 0.0 && u.spr_loss > 0.0, "{u:?}");
        let after = crate::varmap_values(&l.vm);
        // The RL and self-supervised gradients reach the encoder and the actor alike.
        for part in [
            "encoder.query",
            "encoder.rnn",
            "actor.gate",
            "actor.rnn",
            "actor.mean",
        ] {
            let changed = before
                .iter()
                .zip(&after)
                .filter(|((n, _), _)| n.starts_with(part))
                .any(|((_, a), (_, b))| a != b);
            assert!(changed, "{part} did not move");
        }
        assert_ne!(aux_before, crate::varmap_values(&l.aux_vm));
        // 2 epochs x 2 minibatches < TARGET_UPDATE: the targets still hold the first copy.
        assert_eq!(target_before, crate::varmap_values(&l.target_vm));
        l.copy_targets().unwrap();
        let enc_now: Vec<_> = after
            .iter()
            .filter(|(n, _)| n.starts_with("encoder."))
            .collect();
        let tgt: Vec<_> = crate::varmap_values(&l.target_vm);
        for (n, v) in enc_now {
            let t = tgt.iter().find(|(m, _)| m == n).expect("target twin");
            assert_eq!(&t.1, v, "{n}");
        }
    }

    #[test]
    fn the_replayed_chunks_give_the_rollout_means() {
        // Replaying from the stored recurrent states must reproduce the rollout's means:
        // otherwise PPO's ratio starts away from 1 (a wrong hidden state or message delay).
        for messages in [MessageTiming::PreviousTick, MessageTiming::SameTick] {
            replay_matches_rollout(messages);
        }
    }

    fn replay_matches_rollout(messages: MessageTiming) {
        let (cfg, mut tc) = tiny();
        tc.messages = messages;
        let mut l = MasiaLearner::new(&tc, &cfg.physics).unwrap();
        // Larger actor outputs than at initialisation, so a wrong replay cannot hide.
        {
            let data = l.vm.data().lock().unwrap();
            let w = &data["actor.mean.weight"];
            w.set(&(w.as_tensor() * 100.0).unwrap()).unwrap();
        }
        let mut envs = stage_envs(&cfg, &tc, false, 5).unwrap();
        let r = l.collect(&mut envs).unwrap();
        let mb: Vec<(usize, usize)> = vec![(0, 0), (3, 10), (1, 10), (2, 0)];
        let replay = l.replay(&r, &mb).unwrap();
        let mut worst = 0f32;
        let mut spread = 0f32;
        for (t, m) in replay.means.iter().enumerate() {
            let m = m.to_vec2::<f32>().unwrap();
            for (k, &(e, t0)) in mb.iter().enumerate() {
                for s in 0..MAX_SLOTS {
                    if r.present[e * MAX_SLOTS + s] == 0.0 {
                        continue;
                    }
                    let at = ((t0 + t) * r.rows() + e * MAX_SLOTS + s) * 2;
                    for (d, got) in m[k * MAX_SLOTS + s].iter().enumerate() {
                        worst = worst.max((got - r.means[at + d]).abs());
                        spread = spread.max(r.means[at + d].abs());
                    }
                }
            }
        }
        assert!(spread > 0.1, "the test's actions are too small: {spread}");
        assert!(
            worst < 1e-5,
            "{messages:?}: replay differs from the rollout by {worst}"
        );
    }
}
