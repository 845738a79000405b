//! MAPPO for the formation policy: shared actor (the follower's [`FormationPolicy`]),
//! centralised critic over the agent's observation plus the global state, GAE, clipped
//! surrogate, value clipping and normalisation, entropy bonus, minibatches, gradient-norm
//! clipping, orthogonal initialisation, and the paper's three training stages.
//!
//! One iteration: every environment plays one episode of `horizon` steps with sampled
//! actions (the time limit is a truncation: the last state's value is bootstrapped), then
//! `epochs` passes over the batch in minibatches update actor and critic.

use super::env::{EpisodeStats, VecEnv, CRITIC_DIM};
use super::hover::HoverLoss;
use crate::ppo::{clip_grads, dual_clipped_surrogate_loss, Gaussian2};
use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{linear, AdamW, Linear, Module, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use follower::observation::OBS_DIM;
use follower::policy::{parts, FormationPolicy};
use ipc_types::config::PhysicsConfig;
use nalgebra::{DMatrix, Vector2};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Hidden width of the critic.
pub const CRITIC_HIDDEN: usize = 128;
const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// The three training stages of the paper's alternating training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Stage {
    /// (a) No obstacles, the obstacle part's output held at zero; trains formation + output.
    Formation,
    /// (b) With obstacles; trains only the obstacle part.
    Obstacle,
    /// (c) With obstacles; fine-tunes everything.
    Joint,
}

impl Stage {
    /// All stages in order.
    pub const ALL: [Stage; 3] = [Stage::Formation, Stage::Obstacle, Stage::Joint];

    /// Short name for files and logs.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Formation => "a-formation",
            Stage::Obstacle => "b-obstacle",
            Stage::Joint => "c-joint",
        }
    }

    /// Whether the obstacle part contributes.
    pub fn obstacles_on(self) -> bool {
        self != Stage::Formation
    }

    /// Whether this stage updates the actor variable `name`.
    pub fn trains(self, name: &str) -> bool {
        let output = parts::OUTPUT.iter().any(|p| name.starts_with(p));
        match self {
            Stage::Formation => name.starts_with(parts::FORMATION) || output,
            Stage::Obstacle => name.starts_with(parts::OBSTACLE),
            Stage::Joint => true,
        }
    }
}

/// PPO hyper-parameters (defaults after the MAPPO reference implementation for MPE).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    /// Actor learning rate.
    pub lr: f64,
    /// Actor learning rate of stage (b): only the obstacle part learns there, from the few
    /// samples near an obstacle, so it needs larger steps than the whole actor.
    pub obstacle_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Discount.
    pub gamma: f64,
    /// GAE lambda.
    pub lambda: f64,
    /// Surrogate and value clip.
    pub clip: f64,
    /// Dual clip: with a negative advantage the surrogate is bounded by this times it
    /// ([`crate::ppo::dual_clipped_surrogate_loss`]).
    #[serde(default = "default_dual_clip")]
    pub dual_clip: f64,
    /// Entropy bonus weight.
    pub entropy: f64,
    /// Passes over each batch.
    pub epochs: usize,
    /// Samples per minibatch.
    pub minibatch: usize,
    /// Gradient-norm clip.
    pub max_grad_norm: f64,
}

fn default_dual_clip() -> f64 {
    3.0
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            lr: 7e-4,
            obstacle_lr: 3e-3,
            critic_lr: 7e-4,
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            dual_clip: 3.0,
            entropy: 0.01,
            epochs: 5,
            minibatch: 4096,
            max_grad_norm: 10.0,
        }
    }
}

/// Running mean and variance of the returns (MAPPO's value normalisation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValueNorm {
    mean: f64,
    var: f64,
    count: f64,
}

impl Default for ValueNorm {
    fn default() -> Self {
        Self {
            mean: 0.0,
            var: 1.0,
            count: 0.0,
        }
    }
}

impl ValueNorm {
    /// Folds a batch in (parallel Welford).
    pub fn update(&mut self, xs: &[f32]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let m = xs.iter().map(|x| *x as f64).sum::<f64>() / n;
        let v = xs.iter().map(|x| (*x as f64 - m).powi(2)).sum::<f64>() / n;
        let total = self.count + n;
        let delta = m - self.mean;
        let var = if self.count == 0.0 {
            v
        } else {
            (self.var * self.count + v * n + delta * delta * self.count * n / total) / total
        };
        self.mean += delta * n / total;
        self.var = var.max(1e-8);
        self.count = total;
    }

    /// Raw -> normalised.
    pub fn normalize(&self, x: f32) -> f32 {
        ((x as f64 - self.mean) / self.var.sqrt()) as f32
    }

    /// Normalised -> raw.
    pub fn denormalize(&self, x: f32) -> f32 {
        (x as f64 * self.var.sqrt() + self.mean) as f32
    }
}

/// Generalised advantage estimation over `t_len` steps of `m` parallel agents (index
/// `t * m + i`). `values` has `t_len + 1` rows (the last is the bootstrap value); no episode
/// ends inside the rollout. Returns (advantages, returns).
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    m: usize,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let t_len = rewards.len() / m;
    assert_eq!(
        values.len(),
        (t_len + 1) * m,
        "values need one bootstrap row"
    );
    let mut adv = vec![0f32; rewards.len()];
    let mut last = vec![0f64; m];
    for t in (0..t_len).rev() {
        for (i, l) in last.iter_mut().enumerate() {
            let k = t * m + i;
            let delta = rewards[k] as f64 + gamma * values[k + m] as f64 - values[k] as f64;
            *l = delta + gamma * lambda * *l;
            adv[k] = *l as f32;
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// The centralised critic: (B, CRITIC_DIM) -> (B,).
pub struct Critic {
    l1: Linear,
    l2: Linear,
    out: Linear,
}

impl Critic {
    /// Builds the critic from `vb` (`l1`, `l2`, `out`).
    pub fn new(vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            l1: linear(CRITIC_DIM, CRITIC_HIDDEN, vb.pp("l1"))?,
            l2: linear(CRITIC_HIDDEN, CRITIC_HIDDEN, vb.pp("l2"))?,
            out: linear(CRITIC_HIDDEN, 1, vb.pp("out"))?,
        })
    }

    /// Normalised values.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = nn::ops::tanh(&self.l2.forward(&nn::ops::tanh(&self.l1.forward(x)?)?)?)?;
        self.out.forward(&h)?.squeeze(1)
    }
}

/// Orthogonal initialisation from a seeded generator (candle's CPU generator cannot be
/// seeded): weights `gain * Q` of a random Gaussian matrix's QR, biases zero. The actor's
/// mean layer uses gain 0.01 so that early actions are small.
pub fn orthogonal_init(vm: &VarMap, rng: &mut ChaCha8Rng) -> candle_core::Result<()> {
    let data = vm.data().lock().expect("var map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        if name.ends_with(".bias") {
            var.set(&var.zeros_like()?)?;
        } else if name.ends_with(".weight") && dims.len() == 2 {
            let (rows, cols) = (dims[0], dims[1]);
            let n = rows.max(cols);
            let g = DMatrix::<f64>::from_fn(n, n, |_, _| rng.sample(StandardNormal));
            let q = g.qr().q();
            // Output layers start near zero (the MAPPO reference's 0.01 gain).
            let gain = if name.starts_with("mean.") || name.starts_with("obstacle.out.") {
                0.01
            } else {
                5.0 / 3.0
            };
            let w: Vec<f32> = (0..rows)
                .flat_map(|r| (0..cols).map(move |c| (r, c)))
                .map(|(r, c)| (gain * q[(r, c)]) as f32)
                .collect();
            var.set(&Tensor::from_vec(w, (rows, cols), &Device::Cpu)?)?;
        }
    }
    Ok(())
}

/// What one update did (CleanRL's standard names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    /// `losses/policy_loss`.
    pub policy_loss: f64,
    /// `losses/value_loss`.
    pub value_loss: f64,
    /// `losses/entropy`.
    pub entropy: f64,
    /// `losses/approx_kl`.
    pub approx_kl: f64,
    /// `losses/clipfrac`.
    pub clipfrac: f64,
    /// `losses/explained_variance`.
    pub explained_variance: f64,
    /// The hover loss ([`super::hover`]) before its weight, over the samples it applies to.
    pub hover_loss: f64,
}

/// One iteration's batch.
pub struct Rollout {
    obs: Vec<f32>,
    critic_in: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values_norm: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    /// Episodes that ended.
    pub episodes: Vec<EpisodeStats>,
    /// Teacher-mean actions, for distillation buffers.
    pub mean_actions: Vec<f32>,
}

impl Rollout {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.logp.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.logp.is_empty()
    }

    /// Observations (len x OBS_DIM) and the policy's mean actions (len x 2).
    pub fn observations_and_means(&self) -> (&[f32], &[f32]) {
        (&self.obs, &self.mean_actions)
    }
}

/// Actor, critic, their optimisers' settings and the value normaliser.
pub struct Learner {
    /// Actor parameters.
    pub actor_vm: VarMap,
    /// The actor.
    pub actor: FormationPolicy,
    /// Critic parameters.
    pub critic_vm: VarMap,
    critic: Critic,
    /// Value normaliser.
    pub vnorm: ValueNorm,
    rng: ChaCha8Rng,
    ppo: PpoConfig,
    /// The optimisers live across iterations (Adam's moment estimates are what smooths the
    /// minibatch noise; a fresh AdamW per iteration takes full-size sign steps every time).
    /// Rebuilt when the stage, and so the trainable set, changes.
    optimisers: Option<(Stage, AdamW, AdamW)>,
    /// The hover loss and the physics its targets follow; `None` trains on PPO alone.
    hover: Option<(HoverLoss, PhysicsConfig)>,
}

fn t2(data: &[f32], rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_slice(data, (rows, cols), &Device::Cpu)
}

impl Learner {
    /// Sets both entries of the actor's log standard deviation.
    pub fn set_log_std(&self, v: f64) -> candle_core::Result<()> {
        let data = self.actor_vm.data().lock().expect("var map lock");
        match data.get("log_std") {
            Some(var) => var.set(&Tensor::from_vec(vec![v as f32; 2], 2, &Device::Cpu)?),
            None => candle_core::bail!("the actor has no log_std"),
        }
    }

    /// A fresh learner with seeded orthogonal initialisation.
    pub fn new(accel_scale: f64, ppo: PpoConfig, seed: u64) -> candle_core::Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor_vm = VarMap::new();
        let actor = FormationPolicy::new(
            VarBuilder::from_varmap(&actor_vm, DType::F32, &Device::Cpu),
            accel_scale,
        )?;
        let critic_vm = VarMap::new();
        let critic = Critic::new(VarBuilder::from_varmap(
            &critic_vm,
            DType::F32,
            &Device::Cpu,
        ))?;
        orthogonal_init(&actor_vm, &mut rng)?;
        orthogonal_init(&critic_vm, &mut rng)?;
        Ok(Self {
            actor_vm,
            actor,
            critic_vm,
            critic,
            vnorm: ValueNorm::default(),
            rng,
            ppo,
            optimisers: None,
            hover: None,
        })
    }

    /// Adds the hover loss to the actor's objective in the stages that train the output part.
    pub fn set_hover(&mut self, hover: HoverLoss, physics: &PhysicsConfig) {
        self.hover = (hover.weight > 0.0).then(|| (hover, physics.clone()));
    }

    /// The hyper-parameters.
    pub fn ppo(&self) -> &PpoConfig {
        &self.ppo
    }

    /// Variables the stage trains.
    pub fn trainable(&self, stage: Stage) -> Vec<Var> {
        let data = self.actor_vm.data().lock().expect("var map lock");
        let mut names: Vec<&String> = data.keys().filter(|n| stage.trains(n)).collect();
        names.sort();
        names.into_iter().map(|n| data[n].clone()).collect()
    }

    /// Plays one episode in every environment and computes advantages.
    pub fn collect(&mut self, env: &mut VecEnv, stage: Stage) -> anyhow::Result<Rollout> {
        let spec = env.spec();
        let m = env.n_envs() * spec.n_agents;
        let steps = spec.horizon as usize;
        let mut r = Rollout {
            obs: Vec::with_capacity(steps * m * OBS_DIM),
            critic_in: Vec::with_capacity(steps * m * CRITIC_DIM),
            actions: Vec::with_capacity(steps * m * 2),
            logp: Vec::with_capacity(steps * m),
            values_norm: Vec::with_capacity((steps + 1) * m),
            adv: Vec::new(),
            ret: Vec::new(),
            episodes: Vec::new(),
            mean_actions: Vec::with_capacity(steps * m * 2),
        };
        let mut rewards = Vec::with_capacity(steps * m);
        let gauss = Gaussian2::new(&self.actor.log_std.to_vec1::<f32>()?);
        for t in 0..=steps {
            let (obs, critic_in) = env.observe();
            let flat_c: Vec<f32> = critic_in.iter().flatten().copied().collect();
            let v: Vec<f32> = self
                .critic
                .forward(&t2(&flat_c, m, CRITIC_DIM)?)?
                .to_vec1()?;
            r.values_norm.extend(&v);
            if t == steps {
                break;
            }
            let flat_o: Vec<f32> = obs.iter().flatten().copied().collect();
            let mean: Vec<f32> = self
                .actor
                .forward(&t2(&flat_o, m, OBS_DIM)?, stage.obstacles_on())?
                .flatten_all()?
                .to_vec1()?;
            let mut accel = Vec::with_capacity(m);
            for i in 0..m {
                let (a, logp) = gauss.sample(&mut self.rng, &mean[2 * i..2 * i + 2]);
                r.logp.push(logp);
                r.actions.extend(a);
                accel.push(Vector2::new(a[0] as f64, a[1] as f64) * self.actor.accel_scale);
            }
            rewards.extend(env.step(&mut accel)?);
            // Shielded rollouts: the learner trains on what was flown. Where the safety
            // layer changed the sampled action, the stored action and its log-probability
            // under the sampling policy are those of the flown one.
            let first = r.actions.len() - 2 * m;
            let first_logp = r.logp.len() - m;
            for (i, flown) in accel.iter().enumerate() {
                let a = [
                    (flown.x / self.actor.accel_scale) as f32,
                    (flown.y / self.actor.accel_scale) as f32,
                ];
                let stored = &mut r.actions[first + 2 * i..first + 2 * i + 2];
                if a[0] != stored[0] || a[1] != stored[1] {
                    r.logp[first_logp + i] = gauss.logp(&a, &mean[2 * i..2 * i + 2]);
                    stored.copy_from_slice(&a);
                }
            }
            r.obs.extend(flat_o);
            r.critic_in.extend(flat_c);
            r.mean_actions.extend(mean);
        }
        r.episodes = env.finish()?;
        let raw_values: Vec<f32> = r
            .values_norm
            .iter()
            .map(|v| self.vnorm.denormalize(*v))
            .collect();
        let (adv, ret) = gae(&rewards, &raw_values, m, self.ppo.gamma, self.ppo.lambda);
        r.values_norm.truncate(steps * m);
        r.adv = adv;
        r.ret = ret;
        Ok(r)
    }

    /// PPO epochs over the batch for `stage`'s variables.
    pub fn update(&mut self, r: &Rollout, stage: Stage) -> candle_core::Result<UpdateStats> {
        let p = self.ppo.clone();
        let n = r.len();
        let vars = self.trainable(stage);
        let cvars = self.critic_vm.all_vars();
        if self.optimisers.as_ref().map(|o| o.0) != Some(stage) {
            let adam = |lr: f64| ParamsAdamW {
                lr,
                weight_decay: 0.0,
                eps: 1e-5,
                ..Default::default()
            };
            self.optimisers = Some((
                stage,
                AdamW::new(
                    vars.clone(),
                    adam(if stage == Stage::Obstacle {
                        p.obstacle_lr
                    } else {
                        p.lr
                    }),
                )?,
                AdamW::new(cvars.clone(), adam(p.critic_lr))?,
            ));
        }
        let (_, opt_a, opt_c) = self.optimisers.as_mut().expect("set above");
        // Normalised advantages; returns normalised with the updated statistics.
        let am = r.adv.iter().map(|a| *a as f64).sum::<f64>() / n as f64;
        let asd =
            (r.adv.iter().map(|a| (*a as f64 - am).powi(2)).sum::<f64>() / n as f64).sqrt() + 1e-8;
        let adv: Vec<f32> = r
            .adv
            .iter()
            .map(|a| ((*a as f64 - am) / asd) as f32)
            .collect();
        // Old predictions in the old normalisation, mapped into the new one.
        let old = self.vnorm;
        self.vnorm.update(&r.ret);
        let ret_n: Vec<f32> = r.ret.iter().map(|x| self.vnorm.normalize(*x)).collect();
        let old_v: Vec<f32> = r
            .values_norm
            .iter()
            .map(|v| self.vnorm.normalize(old.denormalize(*v)))
            .collect();

        let mut idx: Vec<usize> = (0..n).collect();
        let mut stats = UpdateStats::default();
        let mut batches = 0f64;
        for _ in 0..p.epochs {
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks(p.minibatch.max(1)) {
                let b = chunk.len();
                let gather = |src: &[f32], w: usize| -> Vec<f32> {
                    chunk
                        .iter()
                        .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                        .collect()
                };
                let obs_rows = gather(&r.obs, OBS_DIM);
                let obs = t2(&obs_rows, b, OBS_DIM)?;
                let cin = t2(&gather(&r.critic_in, CRITIC_DIM), b, CRITIC_DIM)?;
                let act = t2(&gather(&r.actions, 2), b, 2)?;
                let old_logp = Tensor::from_vec(gather(&r.logp, 1), b, &Device::Cpu)?;
                let a_t = Tensor::from_vec(gather(&adv, 1), b, &Device::Cpu)?;
                let ret_t = Tensor::from_vec(gather(&ret_n, 1), b, &Device::Cpu)?;
                let oldv_t = Tensor::from_vec(gather(&old_v, 1), b, &Device::Cpu)?;

                let mean = self.actor.forward(&obs, stage.obstacles_on())?;
                let log_std = &self.actor.log_std;
                let z = act
                    .broadcast_sub(&mean)?
                    .broadcast_div(&log_std.exp()?.unsqueeze(0)?)?;
                let logp = ((z.sqr()?.sum(D::Minus1)? * -0.5)?
                    .broadcast_sub(&log_std.sum_all()?)?
                    - LN_2PI)?;
                // The log-ratio is clamped before exp: a flown action the safety layer moved
                // far outside a narrow policy's spread can make it exceed f32's exp range,
                // and an infinite ratio turns even the clipped branches' zero gradients into
                // NaN (0 * inf). At +-20 every such sample is clipped anyway, so the clamp
                // changes no finite value of the objective.
                let ratio = (&logp - &old_logp)?.clamp(-20f32, 20f32)?.exp()?;
                let policy_loss = dual_clipped_surrogate_loss(&ratio, &a_t, p.clip, p.dual_clip)?;
                let entropy = (log_std.sum_all()? + (1.0 + LN_2PI))?;
                let mut actor_loss = (&policy_loss - (&entropy * p.entropy)?)?;
                if let (Some((h, physics)), false) = (&self.hover, stage == Stage::Obstacle) {
                    let (targets, mask) = h.targets(&obs_rows, physics);
                    let count: f32 = mask.iter().sum();
                    if count > 0.0 {
                        let loss = hover_mse(&mean, &targets, &mask)?;
                        stats.hover_loss += loss.to_scalar::<f32>()? as f64;
                        actor_loss = (actor_loss + (loss * h.weight)?)?;
                    }
                }
                let mut g = actor_loss.backward()?;
                clip_grads(&mut g, &vars, p.max_grad_norm)?;
                opt_a.step(&g)?;

                let v = self.critic.forward(&cin)?;
                let v_clip = (&oldv_t + (&v - &oldv_t)?.clamp(-p.clip, p.clip)?)?;
                let vl = (&v - &ret_t)?
                    .sqr()?
                    .maximum(&(&v_clip - &ret_t)?.sqr()?)?
                    .mean_all()?;
                let mut gc = vl.backward()?;
                clip_grads(&mut gc, &cvars, p.max_grad_norm)?;
                opt_c.step(&gc)?;

                let lr: Vec<f32> = (&old_logp - &logp)?.to_vec1()?;
                let rv: Vec<f32> = ratio.to_vec1()?;
                stats.approx_kl += lr.iter().map(|x| *x as f64).sum::<f64>() / b as f64;
                stats.clipfrac += rv
                    .iter()
                    .filter(|x| (**x as f64 - 1.0).abs() > p.clip)
                    .count() as f64
                    / b as f64;
                stats.policy_loss += policy_loss.to_scalar::<f32>()? as f64;
                stats.value_loss += vl.to_scalar::<f32>()? as f64;
                stats.entropy += entropy.to_scalar::<f32>()? as f64;
                batches += 1.0;
            }
        }
        for s in [
            &mut stats.policy_loss,
            &mut stats.value_loss,
            &mut stats.entropy,
            &mut stats.approx_kl,
            &mut stats.clipfrac,
            &mut stats.hover_loss,
        ] {
            *s /= batches.max(1.0);
        }
        // Explained variance of the old value predictions.
        let old_raw: Vec<f64> = r
            .values_norm
            .iter()
            .map(|v| old.denormalize(*v) as f64)
            .collect();
        let rm = r.ret.iter().map(|x| *x as f64).sum::<f64>() / n as f64;
        let var_r = r.ret.iter().map(|x| (*x as f64 - rm).powi(2)).sum::<f64>() / n as f64;
        let var_e = r
            .ret
            .iter()
            .zip(&old_raw)
            .map(|(x, v)| (*x as f64 - v).powi(2))
            .sum::<f64>()
            / n as f64;
        stats.explained_variance = if var_r > 0.0 {
            1.0 - var_e / var_r
        } else {
            0.0
        };
        Ok(stats)
    }
}

/// Mean over the masked rows of the squared distance between `mean` (B, 2) and `targets`.
pub fn hover_mse(mean: &Tensor, targets: &[f32], mask: &[f32]) -> candle_core::Result<Tensor> {
    let b = mask.len();
    let count = mask.iter().sum::<f32>().max(1.0);
    let t = t2(targets, b, 2)?;
    let m = Tensor::from_slice(mask, b, &Device::Cpu)?;
    ((mean - t)?.sqr()?.sum(D::Minus1)? * m)?.sum_all()? / count as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_by_hand() {
        // Two steps, one agent, gamma 0.5, lambda 0.5.
        // delta1 = 1 + 0.5*4 - 3 = 0; delta0 = 2 + 0.5*3 - 1 = 2.5; A0 = 2.5 + 0.25*0 = 2.5.
        let (adv, ret) = gae(&[2.0, 1.0], &[1.0, 3.0, 4.0], 1, 0.5, 0.5);
        assert_eq!(adv, vec![2.5, 0.0]);
        assert_eq!(ret, vec![3.5, 3.0]);
        // Two agents interleaved behave independently.
        let (adv2, _) = gae(
            &[2.0, 2.0, 1.0, 1.0],
            &[1.0, 1.0, 3.0, 3.0, 4.0, 4.0],
            2,
            0.5,
            0.5,
        );
        assert_eq!(adv2, vec![2.5, 2.5, 0.0, 0.0]);
    }

    #[test]
    fn a_flown_action_far_outside_a_narrow_policy_leaves_the_update_finite() {
        // What the safety layer does to a sampled action once the policy's spread is small:
        // the stored (flown) action lies thousands of standard deviations from the mean.
        let mut l = Learner::new(
            5.0,
            PpoConfig {
                epochs: 10,
                minibatch: 1,
                ..Default::default()
            },
            7,
        )
        .unwrap();
        l.set_log_std(-6.0).unwrap();
        let n = 4;
        let obs = vec![0.1f32; n * OBS_DIM];
        let mean: Vec<f32> = l
            .actor
            .forward(&t2(&obs, n, OBS_DIM).unwrap(), true)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // Samples 0 and 2 were moved by 1.5 (and turned out well), 1 and 3 flew their mean
        // (and did not): both pull the spread up, so the moved samples' ratios explode.
        let actions: Vec<f32> = mean
            .iter()
            .enumerate()
            .map(|(k, m)| if (k / 2) % 2 == 0 { m + 1.5 } else { *m })
            .collect();
        let std = (-6f64).exp();
        let logp: Vec<f32> = (0..n)
            .map(|i| {
                let z2: f64 = (0..2)
                    .map(|d| ((actions[2 * i + d] - mean[2 * i + d]) as f64 / std).powi(2))
                    .sum();
                (-0.5 * z2 + 12.0 - LN_2PI) as f32
            })
            .collect();
        let r = Rollout {
            obs,
            critic_in: vec![0.0; n * CRITIC_DIM],
            actions,
            logp,
            values_norm: vec![0.0; n],
            adv: vec![1.0, -1.0, 1.0, -1.0],
            ret: vec![0.0; n],
            episodes: vec![],
            mean_actions: mean,
        };
        let stats = l.update(&r, Stage::Joint).unwrap();
        assert!(stats.policy_loss.is_finite(), "{stats:?}");
        for var in l.actor_vm.all_vars() {
            let v: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.is_finite()), "non-finite actor weights");
        }
    }

    #[test]
    fn hover_mse_counts_the_masked_rows_only() {
        let mean = t2(&[1.0, 0.0, 0.0, 2.0, 5.0, 5.0], 3, 2).unwrap();
        // Row 0 off by 1 in x, row 1 off by 2 in y, row 2 masked out.
        let l = hover_mse(&mean, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[1.0, 1.0, 0.0]).unwrap();
        assert!((l.to_scalar::<f32>().unwrap() - 2.5).abs() < 1e-6);
        let none = hover_mse(&mean, &[0.0; 6], &[0.0; 3]).unwrap();
        assert_eq!(none.to_scalar::<f32>().unwrap(), 0.0);
    }

    #[test]
    fn value_norm_matches_batch_statistics() {
        let mut v = ValueNorm::default();
        let xs: Vec<f32> = (0..100).map(|i| i as f32).collect();
        v.update(&xs[..30]);
        v.update(&xs[30..]);
        assert!((v.mean - 49.5).abs() < 1e-9);
        assert!((v.var - 833.25).abs() < 1e-6);
        assert!((v.denormalize(v.normalize(7.0)) - 7.0).abs() < 1e-4);
    }

    #[test]
    fn stages_pick_their_variables() {
        let l = Learner::new(5.0, PpoConfig::default(), 1).unwrap();
        let names = |s: Stage| -> Vec<String> {
            let d = l.actor_vm.data().lock().unwrap();
            let mut n: Vec<String> = d.keys().filter(|k| s.trains(k)).cloned().collect();
            n.sort();
            n
        };
        assert!(names(Stage::Formation)
            .iter()
            .all(|n| !n.starts_with("obstacle.")));
        assert!(names(Stage::Formation).contains(&"log_std".to_string()));
        assert!(names(Stage::Obstacle)
            .iter()
            .all(|n| n.starts_with("obstacle.")));
        assert_eq!(names(Stage::Joint).len(), l.actor_vm.all_vars().len());
    }
}
