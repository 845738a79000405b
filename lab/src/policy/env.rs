//! The vectorised training environment: many episodes in memory, no IPC. Observations are
//! built exactly as the follower process builds them (world state -> sensor model ->
//! observation vector), so a policy trained here sees the same inputs when deployed, and
//! every action passes the follower's own safety layer before the physics steps (shielded
//! rollouts: [`VecEnv::step`] returns what was flown, which the learner trains on).

use follower::observation::{self, ObstacleSource, OBS_DIM};
use follower::safety::SafetyLayer;
use follower::sensor::{fuse, observe, LocalObservation, ObstacleEstimate, ObstacleMemory};
use ipc_types::config::Layout;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use world::lockstep::wire_state;
use world::{Scenario, Sim};

/// Features of the centralised critic's global state: 8 agents x (pos - target, vel, mask)
/// and 6 obstacles x (pos - target, radius, mask).
pub const GLOBAL_DIM: usize = 8 * 5 + observation::MAX_OBSTACLES * 4;
/// The critic reads the agent's own observation and the global state.
pub const CRITIC_DIM: usize = OBS_DIM + GLOBAL_DIM;

/// One environment family.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvSpec {
    /// Followers per episode.
    pub n_agents: usize,
    /// Obstacles per episode (0 in stage a).
    pub n_obstacles: usize,
    /// Steps per episode.
    pub horizon: u64,
    /// Which obstacles the policy sees.
    pub source: ObstacleSource,
    /// Standard deviation (m) of the noise on broadcast obstacle estimates: the training
    /// stand-in for the real decode + extraction pipeline.
    pub estimate_noise_m: f64,
    /// Share of episodes with the `wall` layout; the others use the config's layout.
    pub wall_fraction: f64,
    /// Probability that the broadcast misses an obstacle for a whole episode (drawn per
    /// episode and obstacle): the decoded map's missing wall pieces, so the SemanticBC
    /// policy also meets obstacles it only discovers by sensing them.
    pub estimate_miss: f64,
}

/// Outcome of a finished episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    /// Sum over steps of the mean reward per agent.
    pub ret: f64,
    /// First step at which the formation was reached, if it was.
    pub formed_at: Option<u64>,
    /// Formation error at the end.
    pub final_error: f64,
    /// Follower-obstacle contacts.
    pub obstacle_collisions: u64,
    /// Follower-follower contacts.
    pub agent_collisions: u64,
}

/// `n_envs` episodes stepped in lockstep.
pub struct VecEnv {
    cfg: SwarmConfig,
    spec: EnvSpec,
    sims: Vec<Sim>,
    rng: ChaCha8Rng,
    next_seed: u64,
    returns: Vec<f64>,
    formed_at: Vec<Option<u64>>,
    /// What each follower has sensed so far (env-major, agent-minor), as in the follower.
    memories: Vec<ObstacleMemory>,
    /// Per episode, per obstacle: missing from the broadcast estimates.
    missed: Vec<Vec<bool>>,
    /// The follower's safety layer, applied to every action in [`Self::step`].
    safety: SafetyLayer,
    /// What each agent observed at the last [`Self::observe`] (env-major): the safety
    /// layer's input, exactly as the follower process has it.
    observed: Vec<LocalObservation>,
}

impl VecEnv {
    /// Fresh episodes with scenario seeds `seed, seed + 1, ...`.
    pub fn new(cfg: &SwarmConfig, spec: EnvSpec, n_envs: usize, seed: u64) -> anyhow::Result<Self> {
        let mut env = Self {
            cfg: cfg.clone(),
            spec,
            sims: Vec::with_capacity(n_envs),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5EED),
            next_seed: seed,
            returns: vec![0.0; n_envs],
            formed_at: vec![None; n_envs],
            memories: vec![ObstacleMemory::default(); n_envs * spec.n_agents],
            missed: Vec::with_capacity(n_envs),
            safety: SafetyLayer::from_config(cfg),
            observed: Vec::with_capacity(n_envs * spec.n_agents),
        };
        for _ in 0..n_envs {
            let sim = env.fresh()?;
            let m = env.draw_misses(sim.obstacles().len());
            env.missed.push(m);
            env.sims.push(sim);
        }
        Ok(env)
    }

    fn fresh(&mut self) -> anyhow::Result<Sim> {
        let layout = if self.spec.wall_fraction > 0.0
            && self.rng.random::<f64>() < self.spec.wall_fraction
        {
            Layout::Wall
        } else {
            self.cfg.scenario.layout
        };
        let sc = Scenario::generate_layout(
            &self.cfg,
            self.next_seed,
            self.spec.n_agents,
            self.spec.n_obstacles,
            layout,
        )?;
        self.next_seed += 1;
        Ok(Sim::new(&self.cfg, sc))
    }

    fn draw_misses(&mut self, n_obstacles: usize) -> Vec<bool> {
        let p = self.spec.estimate_miss;
        (0..n_obstacles)
            .map(|_| p > 0.0 && self.rng.random::<f64>() < p)
            .collect()
    }

    /// Episodes in parallel.
    pub fn n_envs(&self) -> usize {
        self.sims.len()
    }

    /// The family.
    pub fn spec(&self) -> EnvSpec {
        self.spec
    }

    /// Policy observations (env-major, agent-minor) and critic inputs of the current step.
    pub fn observe(&mut self) -> (Vec<[f32; OBS_DIM]>, Vec<[f32; CRITIC_DIM]>) {
        let n = self.spec.n_agents;
        let mut obs = Vec::with_capacity(self.sims.len() * n);
        self.observed.clear();
        let mut critic = Vec::with_capacity(self.sims.len() * n);
        let noise = Normal::new(0.0, self.spec.estimate_noise_m.max(1e-12)).expect("finite sigma");
        let fd = self.cfg.extraction.fusion_distance;
        for (e, sim) in self.sims.iter().enumerate() {
            let state = wire_state(sim, 0);
            let global = global_state(sim);
            for id in 0..n {
                // Every agent is alive during training episodes.
                let o = observe(&self.cfg, &state, id).expect("training states are valid");
                let obstacles: Vec<ObstacleEstimate> = match self.spec.source {
                    ObstacleSource::Local => o.local_obstacles.clone(),
                    ObstacleSource::Broadcast => {
                        let missed = &self.missed[e];
                        let est: Vec<ObstacleEstimate> = sim
                            .obstacles()
                            .iter()
                            .zip(missed)
                            .filter(|(_, m)| !**m)
                            .map(|(ob, _)| ObstacleEstimate {
                                center: ob.center()
                                    + Vector2::new(
                                        noise.sample(&mut self.rng),
                                        noise.sample(&mut self.rng),
                                    ),
                                radius: ob.radius,
                            })
                            .collect();
                        fuse(
                            &o.local_obstacles,
                            &est,
                            self.cfg.extraction.fusion_distance,
                        )
                    }
                };
                let route = self.memories[e * n + id].route_map(&o.local_obstacles, &obstacles, fd);
                let v = observation::build(
                    &o,
                    &obstacles,
                    &route,
                    world::formation::Shape::of(&self.cfg.formation),
                );
                let mut c = [0f32; CRITIC_DIM];
                c[..OBS_DIM].copy_from_slice(&v);
                c[OBS_DIM..].copy_from_slice(&global);
                obs.push(v);
                critic.push(c);
                self.observed.push(o);
            }
        }
        (obs, critic)
    }

    /// Steps every episode with one acceleration per agent (env-major), after the safety
    /// layer has filtered each against what that agent sensed at the last
    /// [`Self::observe`]; `accel` is overwritten with what was flown. Returns every agent's
    /// reward. Episodes run until [`Self::finish`].
    pub fn step(&mut self, accel: &mut [Vector2<f64>]) -> anyhow::Result<Vec<f32>> {
        let n = self.spec.n_agents;
        anyhow::ensure!(
            accel.len() == self.sims.len() * n,
            "one acceleration per agent"
        );
        anyhow::ensure!(
            self.observed.len() == accel.len(),
            "step without a preceding observe"
        );
        for (a, o) in accel.iter_mut().zip(&self.observed) {
            *a = self.safety.filter_observed(o, *a)?.accel;
        }
        let mut rewards = Vec::with_capacity(accel.len());
        for (e, sim) in self.sims.iter_mut().enumerate() {
            sim.step(&accel[e * n..(e + 1) * n]);
            let r = sim.rewards();
            self.returns[e] += r.iter().map(|t| t.total()).sum::<f64>() / n as f64;
            rewards.extend(r.iter().map(|t| t.total() as f32));
            if self.formed_at[e].is_none() && sim.formed() {
                self.formed_at[e] = Some(sim.tick);
            }
        }
        Ok(rewards)
    }

    /// Ends every episode: returns their statistics and starts new ones (new seeds).
    pub fn finish(&mut self) -> anyhow::Result<Vec<EpisodeStats>> {
        let mut stats = Vec::with_capacity(self.sims.len());
        for e in 0..self.sims.len() {
            let sim = &self.sims[e];
            stats.push(EpisodeStats {
                ret: self.returns[e],
                formed_at: self.formed_at[e],
                final_error: sim.formation_error(),
                obstacle_collisions: sim.stats.obstacle_collisions,
                agent_collisions: sim.stats.agent_collisions,
            });
            self.sims[e] = self.fresh()?;
            let k = self.sims[e].obstacles().len();
            self.missed[e] = self.draw_misses(k);
            let n = self.spec.n_agents;
            self.memories[e * n..(e + 1) * n].fill(ObstacleMemory::default());
            self.returns[e] = 0.0;
            self.formed_at[e] = None;
        }
        Ok(stats)
    }
}

/// The critic's view of the whole episode, relative to the target.
fn global_state(sim: &Sim) -> [f32; GLOBAL_DIM] {
    let mut g = [0f32; GLOBAL_DIM];
    let t = sim.scenario.target();
    for (k, &i) in sim.alive_ids().iter().take(8).enumerate() {
        let b = sim.bodies[i];
        let p = (b.pos - t) / 4.0;
        g[k * 5..k * 5 + 5].copy_from_slice(&[
            p.x as f32,
            p.y as f32,
            b.vel.x as f32,
            b.vel.y as f32,
            1.0,
        ]);
    }
    for (k, o) in sim
        .obstacles()
        .iter()
        .take(observation::MAX_OBSTACLES)
        .enumerate()
    {
        let p = (o.center() - t) / 4.0;
        let at = 40 + k * 4;
        g[at..at + 4].copy_from_slice(&[p.x as f32, p.y as f32, o.radius as f32, 1.0]);
    }
    g
}

/// The global-state part of a critic input.
pub fn global_state_of(critic_in: &[f32; CRITIC_DIM]) -> [f32; GLOBAL_DIM] {
    let mut g = [0f32; GLOBAL_DIM];
    g.copy_from_slice(&critic_in[OBS_DIM..]);
    g
}
