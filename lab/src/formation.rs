//! `swarm eval formation`: DecAF vs SemanticBC-DecAF (vs the classical controller) on seeded
//! episodes through the real pipeline, in memory: the world's physics, the leader's camera,
//! mask extraction and broadcast encoder, each follower's own channel, decoder and obstacle
//! extraction, the sensor model, and the policy.
//!
//! Figure 13: ticks to formation vs swarm size, per method and SNR, mean with 95% CI.
//! Figure 14: total formation reward over time while a random follower is removed every
//! `removal_every` ticks, for several starting sizes, with and without Gaussian noise on the
//! obstacle position estimates, and the classical controller for reference.

use crate::plot::{register_font, Curve};
use crate::progress::Progress;
use crate::stats::mean_ci;
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use follower::channel::Channel;
use follower::controller::ClassicalController;
use follower::extract::ObstacleFinder;
use follower::masia::{self, MasiaMemory, MasiaPolicy, MessageTiming, MAX_SLOTS, MESSAGE_DIM};
use follower::observation::{self, OBS_DIM};
use follower::policy::FormationPolicy;
use follower::safety::SafetyLayer;
use follower::scheme::{decoder, ReceiveScheme};
use follower::sensor::{
    fuse, observe, BroadcastTracks, DecodeGate, ObstacleEstimate, ObstacleMemory,
};
use ipc_types::config::{ChannelKind, Layout};
use ipc_types::{SchemeId, SwarmConfig};
use leader::broadcaster::camera;
use leader::preprocess::semantic_image;
use leader::render::Disc;
use leader::scheme::encoder;
use nalgebra::Vector2;
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use world::formation::Shape;
use world::lockstep::wire_state;
use world::{Scenario, Sim};

/// How followers decide and what they know of the obstacles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// Learned policy, local obstacles only.
    DecAf,
    /// Learned policy, broadcast obstacles at this SNR (dB).
    SemanticBc(f64),
    /// The classical controller with broadcast obstacles at this SNR.
    Classical(f64),
    /// The classical controller with local obstacles only (the stress runs beyond the
    /// paper's sizes, where decoding for every follower would dominate the cost).
    ClassicalLocal,
    /// MASIA (MAPPO port): local obstacles, peer messages over this radio.
    Masia(Radio),
}

/// The peer-message link MASIA flies with in an evaluation: the training's (and the
/// official code's) is [`Radio::IDEAL`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radio {
    /// Probability that one message does not reach one receiver (independent per sender,
    /// receiver and tick).
    pub loss: f64,
    /// Largest sender-receiver distance (m) a message crosses; infinity: unlimited.
    pub range_m: f64,
}

impl Radio {
    /// Every message arrives.
    pub const IDEAL: Radio = Radio {
        loss: 0.0,
        range_m: f64::INFINITY,
    };

    /// "loss 10%, range 2 m" (empty for the ideal link).
    pub fn label(self) -> String {
        let mut parts = Vec::new();
        if self.loss > 0.0 {
            parts.push(format!("loss {:.0}%", 100.0 * self.loss));
        }
        if self.range_m.is_finite() {
            parts.push(format!("range {} m", self.range_m));
        }
        parts.join(", ")
    }
}

/// Where `swarm train policy --method masia` writes the MASIA policy.
pub const DEFAULT_MASIA: &str = "models/policy/masia/masia";

/// MASIA's name in every table and figure.
pub const MASIA_NAME: &str = "MASIA (MAPPO port)";

impl Method {
    /// Name in CSVs and legends.
    pub fn name(self) -> String {
        match self {
            Method::DecAf => "DecAF".into(),
            Method::SemanticBc(_) => "SemanticBC-DecAF".into(),
            Method::Classical(_) => "classical".into(),
            Method::ClassicalLocal => "classical (local)".into(),
            Method::Masia(radio) if radio == Radio::IDEAL => MASIA_NAME.into(),
            Method::Masia(radio) => format!("{MASIA_NAME}, {}", radio.label()),
        }
    }

    /// SNR of the broadcast, if used.
    pub fn snr(self) -> Option<f64> {
        match self {
            Method::DecAf | Method::ClassicalLocal | Method::Masia(_) => None,
            Method::SemanticBc(s) | Method::Classical(s) => Some(s),
        }
    }
}

/// One episode's outcome: everything that happened, contacts of both kinds included.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// First tick in formation.
    pub formed_at: Option<u64>,
    /// Follower-follower contact onsets.
    pub agent_contacts: u64,
    /// Follower-obstacle contact onsets.
    pub obstacle_contacts: u64,
    /// Smallest centre distance between two live followers (m).
    pub min_separation: f64,
    /// Smallest gap between a follower's and an obstacle's edge (m).
    pub min_obstacle_gap: f64,
    /// Mean speed of the live followers over the held ticks after the formation was first
    /// reached (m/s); `None` if it was not reached or nothing was held.
    pub hover_speed: Option<f64>,
    /// Mean formation error over the same ticks (m).
    pub hover_error: Option<f64>,
    /// Mean |a| of the published accelerations over every live follower-tick (m/s^2).
    pub effort: f64,
    /// Share of follower-ticks on which the safety layer changed the action.
    pub safety_changed: f64,
    /// Mean |a_safe - a_commanded| where it did (m/s^2).
    pub safety_correction: f64,
    /// Follower-ticks on which it found no admissible action.
    pub safety_infeasible: u64,
    /// Digital frames the followers dropped on a failed CRC (0 for the other schemes).
    pub dropped_frames: u64,
    /// Frames the followers decoded.
    pub decoded_frames: u64,
    /// With removals: per removal, the ticks until the smaller swarm was in formation again
    /// (`None`: not before the next removal or the end).
    pub reform_ticks: Vec<Option<u64>>,
    /// MASIA: peer messages sent (one per live follower and tick) and received (over every
    /// receiver; a receiver's own message not counted).
    pub messages_sent: u64,
    /// See `messages_sent`.
    pub messages_received: u64,
}
/// The deciders, shared across episodes.
pub struct Deciders<'a> {
    /// Policy for DecAF.
    pub decaf: &'a FormationPolicy,
    /// Policy for SemanticBC-DecAF.
    pub semantic: &'a FormationPolicy,
    /// The classical baseline.
    pub classical: ClassicalController,
    /// MASIA (MAPPO port), when evaluated.
    pub masia: Option<&'a MasiaPolicy>,
}

/// Runs one episode. `removal_every` > 0 removes a random live follower every so many ticks
/// (down to two); `estimate_noise_m` adds Gaussian noise to the obstacle positions the
/// method works from (the decoded ones, or DecAF's local ones).
/// Returns the outcome and the total reward per tick.
/// Without removals, the episode goes on for `hold_ticks` after the formation is first
/// reached, to measure how steadily it is held. Every action passes the follower's own
/// safety layer (`safety.kind`), as in the processes.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    cfg: &SwarmConfig,
    d: &Deciders,
    method: Method,
    n: usize,
    seed: u64,
    max_ticks: u64,
    removal_every: u64,
    estimate_noise_m: f64,
    hold_ticks: u64,
) -> Result<(Episode, Vec<f64>)> {
    let sc = Scenario::generate(cfg, seed, n)?;
    let mut sim = Sim::new(cfg, sc);
    // Removals draw from `rng`, the estimate noise from its own generator: the removal
    // sequence of a seed is then the same for every method, so the re-form ticks pair.
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xE7A1);
    let mut noise_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0015_E000);
    let noise = Normal::new(0.0, estimate_noise_m.max(1e-12))?;
    // The leader's frame: obstacles are static, so one rendering per episode is what every
    // tick would show (the follower markers are removed by the mask extraction anyway).
    let cam = camera(cfg);
    let footprint = *cam.footprint();
    let discs: Vec<Disc> = sim
        .obstacles()
        .iter()
        .map(|o| Disc {
            center: o.center(),
            radius: o.radius,
        })
        .collect();
    let scheme = SchemeId::from_name(&cfg.broadcast.scheme).unwrap_or(SchemeId::Raw);
    let codec_dir = std::path::Path::new(&cfg.broadcast.codec);
    // Only the methods that use the broadcast encode and decode it.
    let decodes = method.snr().is_some();
    let payload = if decodes {
        encoder(scheme, codec_dir, cfg)?.encode(&semantic_image(&cam.render(&discs, &[])))?
    } else {
        Vec::new()
    };
    let mut channels = follower_channels(cfg, method, n, seed);
    // Each follower decodes with its own receiver (decoder id mod K of the codec).
    let mut decoders: Vec<Box<dyn ReceiveScheme>> = if decodes {
        (0..n)
            .map(|id| decoder(scheme, codec_dir, id, cfg))
            .collect::<Result<_, _>>()?
    } else {
        Vec::new()
    };
    let finder = ObstacleFinder::from_config(cfg)?;
    let mut rewards = Vec::with_capacity(max_ticks as usize);
    let mut formed_at = None;
    let mut memories = vec![ObstacleMemory::default(); n];
    let mut tracks = vec![BroadcastTracks::default(); n];
    let mut gates: Vec<DecodeGate> = (0..n).map(|id| DecodeGate::from_config(cfg, id)).collect();
    let safety = SafetyLayer::from_config(cfg);
    let (mut effort_sum, mut follower_ticks) = (0.0, 0u64);
    let (mut changed, mut correction_sum, mut infeasible) = (0u64, 0.0, 0u64);
    let (mut dropped_frames, mut decoded_frames) = (0u64, 0u64);
    let (mut hover_speed_sum, mut hover_error_sum, mut held) = (0.0, 0.0, 0u64);
    let mut masia = MasiaSquad::new(d, method, n, seed)?;
    let (mut reform_ticks, mut removed_at) = (Vec::new(), None::<u64>);
    for tick in 0..max_ticks {
        if removal_every > 0 && tick > 0 && tick % removal_every == 0 && sim.formation_size() > 2 {
            let ids = sim.alive_ids();
            let victim = ids[rng.random_range(0..ids.len())];
            sim.kill(victim);
            if removed_at.is_some() {
                reform_ticks.push(None);
            }
            removed_at = Some(tick);
            if let Some(m) = masia.as_mut() {
                m.remove(victim);
            }
        }
        let state = wire_state(&sim, 0);
        let ids = sim.alive_ids();
        let mut obs_rows: Vec<[f32; OBS_DIM]> = Vec::with_capacity(ids.len());
        let mut accel = vec![Vector2::zeros(); n];
        let mut seen = Vec::with_capacity(ids.len());
        for &id in &ids {
            let o = observe(cfg, &state, id)?;
            let mut perturb = |est: &mut Vec<ObstacleEstimate>| {
                if estimate_noise_m > 0.0 {
                    for e in est {
                        e.center += Vector2::new(
                            noise.sample(&mut noise_rng),
                            noise.sample(&mut noise_rng),
                        );
                    }
                }
            };
            let obstacles: Vec<ObstacleEstimate> = match method.snr() {
                None => {
                    let mut local = o.local_obstacles.clone();
                    perturb(&mut local);
                    local
                }
                Some(_) => {
                    // The same decode gate as the processes: a settled belief decodes one
                    // frame in `broadcast.settled_decode_every`.
                    if gates[id].wants(tick) {
                        match decoders[id].decode(&payload, &mut channels[id]) {
                            Ok(decoded) => {
                                decoded_frames += 1;
                                let mut est = finder.find_decoded(&decoded, &footprint)?;
                                perturb(&mut est);
                                tracks[id].update(&est, cfg.extraction.fusion_distance);
                                gates[id].decoded(tick, &tracks[id].confirmed());
                            }
                            // A digital frame lost to the channel: the belief stays, as in
                            // the follower process.
                            Err(e) if e.is_drop() => dropped_frames += 1,
                            Err(e) => return Err(e.into()),
                        }
                    }
                    fuse(
                        &o.local_obstacles,
                        &tracks[id].confirmed(),
                        cfg.extraction.fusion_distance,
                    )
                }
            };
            let fd = cfg.extraction.fusion_distance;
            let route = memories[id].route_map(&o.local_obstacles, &obstacles, fd);
            match method {
                Method::Classical(_) | Method::ClassicalLocal => {
                    accel[id] = d.classical.act(&o, &obstacles, &route)
                }
                _ => obs_rows.push(observation::build(
                    &o,
                    &obstacles,
                    &route,
                    Shape::of(&cfg.formation),
                )),
            }
            seen.push(o);
        }
        if let Some(m) = masia.as_mut() {
            m.act(&ids, &obs_rows, &sim, &mut accel)?;
        }
        let learned = !matches!(
            method,
            Method::Classical(_) | Method::ClassicalLocal | Method::Masia(_)
        );
        if learned && !ids.is_empty() {
            let policy = if method == Method::DecAf {
                d.decaf
            } else {
                d.semantic
            };
            let flat: Vec<f32> = obs_rows.iter().flatten().copied().collect();
            let mean: Vec<f32> = policy
                .forward(
                    &Tensor::from_vec(flat, (ids.len(), OBS_DIM), &Device::Cpu)?,
                    true,
                )?
                .flatten_all()?
                .to_vec1()?;
            for (k, &id) in ids.iter().enumerate() {
                accel[id] =
                    Vector2::new(mean[2 * k] as f64, mean[2 * k + 1] as f64) * policy.accel_scale;
            }
        }
        for o in &seen {
            let safe = safety.filter_observed(o, accel[o.id])?;
            if safe.changed {
                changed += 1;
                correction_sum += safe.correction;
            }
            infeasible += safe.infeasible as u64;
            accel[o.id] = safe.accel;
            effort_sum += safe.accel.norm().min(cfg.physics.max_accel);
            follower_ticks += 1;
        }
        sim.step(&accel);
        if let (Some(t_r), true) = (removed_at, sim.formed()) {
            reform_ticks.push(Some(sim.tick - t_r));
            removed_at = None;
        }
        if formed_at.is_some() {
            let live = sim.alive_ids();
            hover_speed_sum += live.iter().map(|&i| sim.bodies[i].vel.norm()).sum::<f64>()
                / live.len().max(1) as f64;
            hover_error_sum += sim.formation_error();
            held += 1;
            if held >= hold_ticks {
                break;
            }
        }
        rewards.push(
            sim.rewards()
                .iter()
                .map(|r| r.formation + r.navigation)
                .sum(),
        );
        if formed_at.is_none() && removal_every == 0 && sim.formed() {
            formed_at = Some(sim.tick);
            if hold_ticks == 0 {
                break;
            }
        }
    }
    if removed_at.is_some() {
        reform_ticks.push(None);
    }
    let (messages_sent, messages_received) = masia.map_or((0, 0), |m| (m.sent, m.received));
    let s = sim.stats;
    let per_held = |sum: f64| (held > 0).then(|| sum / held as f64);
    Ok((
        Episode {
            formed_at,
            agent_contacts: s.agent_collisions,
            obstacle_contacts: s.obstacle_collisions,
            min_separation: s.min_separation,
            min_obstacle_gap: s.min_obstacle_gap,
            hover_speed: per_held(hover_speed_sum),
            hover_error: per_held(hover_error_sum),
            effort: effort_sum / follower_ticks.max(1) as f64,
            safety_changed: changed as f64 / follower_ticks.max(1) as f64,
            safety_correction: correction_sum / changed.max(1) as f64,
            safety_infeasible: infeasible,
            dropped_frames,
            decoded_frames,
            reform_ticks,
            messages_sent,
            messages_received,
        },
        rewards,
    ))
}

/// The MASIA followers of one episode: their recurrent states and the messages of the
/// previous tick, delivered over the evaluation's [`Radio`]. The aggregator of tick t reads
/// the messages of tick t - 1 (or, for a policy trained so, those of tick t: a two-phase
/// tick), as in training and in the processes.
struct MasiaSquad<'a> {
    policy: &'a MasiaPolicy,
    radio: Radio,
    memories: Vec<MasiaMemory>,
    /// Per sender id: its message of the last tick and where it was when it sent it.
    last: Vec<Option<([f32; MESSAGE_DIM], Vector2<f64>)>>,
    /// Its own generator, so message losses leave the removal draws (and with them the
    /// pairing across methods) unchanged.
    rng: ChaCha8Rng,
    sent: u64,
    received: u64,
}

impl<'a> MasiaSquad<'a> {
    fn new(d: &Deciders<'a>, method: Method, n: usize, seed: u64) -> Result<Option<Self>> {
        let Method::Masia(radio) = method else {
            return Ok(None);
        };
        let policy = d
            .masia
            .context("MASIA is evaluated without its policy (--masia-policy)")?;
        anyhow::ensure!(
            n <= MAX_SLOTS,
            "MASIA has {MAX_SLOTS} message slots; {n} followers do not fit"
        );
        Ok(Some(Self {
            policy,
            radio,
            memories: (0..n)
                .map(|_| MasiaMemory::new())
                .collect::<Result<_, _>>()?,
            last: vec![None; n],
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7AD1_0000),
            sent: 0,
            received: 0,
        }))
    }

    /// A removed follower sends nothing more, and what it sent last is void.
    fn remove(&mut self, id: usize) {
        self.last[id] = None;
    }

    /// Actions of the live followers `ids` (their observations `obs`, in that order).
    fn act(
        &mut self,
        ids: &[usize],
        obs: &[[f32; follower::observation::OBS_DIM]],
        sim: &Sim,
        accel: &mut [Vector2<f64>],
    ) -> Result<()> {
        let mut sent = vec![None; self.last.len()];
        for (k, &id) in ids.iter().enumerate() {
            sent[id] = Some((masia::message(&obs[k], id), sim.bodies[id].pos));
        }
        let heard = match self.policy.timing {
            MessageTiming::PreviousTick => &self.last,
            MessageTiming::SameTick => &sent,
        };
        for &id in ids {
            let Some((own, here)) = sent[id] else {
                continue;
            };
            let mut inbox = [None; MAX_SLOTS];
            for (s, msg) in heard.iter().enumerate() {
                let Some((m, at)) = msg else { continue };
                if s != id {
                    if (at - here).norm() > self.radio.range_m
                        || (self.radio.loss > 0.0 && self.rng.random::<f64>() < self.radio.loss)
                    {
                        continue;
                    }
                    self.received += 1;
                }
                inbox[s] = Some(*m);
            }
            accel[id] = self.policy.act(&mut self.memories[id], &own, &inbox)?;
        }
        self.sent += ids.len() as u64;
        self.last = sent;
        Ok(())
    }
}

/// Each follower's broadcast channel in an episode of `seed`: the configured kind
/// (`channel.kind`) at the method's SNR (none: a channel that is never used).
pub fn follower_channels(cfg: &SwarmConfig, method: Method, n: usize, seed: u64) -> Vec<Channel> {
    (0..n)
        .map(|k| {
            Channel::new(
                cfg.channel.kind,
                method.snr().unwrap_or(99.0),
                seed.wrapping_mul(1009).wrapping_add(k as u64),
            )
        })
        .collect()
}

/// The evaluation's settings.
#[derive(Debug, Clone)]
pub struct FormationEval {
    /// Swarm sizes.
    pub sizes: Vec<usize>,
    /// SNRs of the broadcast (dB).
    pub snrs: Vec<f64>,
    /// Episodes per point (paired seeds across methods).
    pub episodes: usize,
    /// First seed (far from training seeds).
    pub seed: u64,
    /// Figure 14: starting sizes.
    pub removal_sizes: Vec<usize>,
    /// Figure 14: remove a follower every this many ticks.
    pub removal_every: u64,
    /// Figure 14: episodes per curve.
    pub removal_episodes: usize,
    /// Figure 14: noise (m) on position estimates for the "with noise" curves.
    pub removal_noise_m: f64,
    /// Ticks each episode goes on after the formation is first reached (hover statistics).
    pub hold_ticks: u64,
    /// MASIA's radios for the `masia-radio.csv` table (empty: no table).
    pub masia_radios: Vec<Radio>,
    /// The sizes of that table.
    pub masia_radio_sizes: Vec<usize>,
}

/// Runs everything on `cfg`'s obstacle layout and writes `out/episodes.csv`,
/// `out/summary.csv`, `out/fig13-steps.png`, `out/paired.csv` and, unless `removal_sizes`
/// is empty, `out/fig14-reward.csv` and `out/fig14-reward.png`.
pub fn evaluate_layout(
    cfg: &SwarmConfig,
    d: &Deciders,
    e: &FormationEval,
    out: &Path,
    progress: &crate::progress::Progress,
) -> Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut methods = vec![Method::DecAf];
    methods.extend(e.snrs.iter().map(|s| Method::SemanticBc(*s)));
    methods.push(Method::Classical(
        e.snrs.iter().copied().fold(f64::NAN, f64::max),
    ));
    if d.masia.is_some() {
        methods.push(Method::Masia(Radio::IDEAL));
    }
    let mut ep_csv = csv::Writer::from_path(out.join("episodes.csv"))?;
    ep_csv.write_record([
        "method",
        "n",
        "snr_db",
        "seed",
        "success",
        "steps",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
        "min_obstacle_gap",
        "hover_speed",
        "hover_error",
        "effort",
        "safety_changed",
        "safety_correction",
        "safety_infeasible",
    ])?;
    // (method index, n) -> per-seed steps (None: not formed) and outcomes
    let mut steps: Vec<Vec<Vec<Option<u64>>>> =
        vec![vec![Vec::new(); e.sizes.len()]; methods.len()];
    let mut episodes: Vec<Vec<Vec<Episode>>> = vec![vec![Vec::new(); e.sizes.len()]; methods.len()];
    let cap = cfg.lockstep.max_ticks;
    let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.5}"));
    for (mi, m) in methods.iter().enumerate() {
        for (ni, &n) in e.sizes.iter().enumerate() {
            // Episodes are independent: run them in parallel, write them in seed order.
            let outcomes: Vec<Episode> = (0..e.episodes)
                .into_par_iter()
                .map(|k| {
                    let seed = e.seed + k as u64;
                    Ok(run_episode(cfg, d, *m, n, seed, cap, 0, 0.0, e.hold_ticks)?.0)
                })
                .collect::<Result<_>>()?;
            for (k, ep) in outcomes.into_iter().enumerate() {
                let seed = e.seed + k as u64;
                ep_csv.write_record([
                    m.name(),
                    n.to_string(),
                    m.snr().map_or(String::new(), |s| s.to_string()),
                    seed.to_string(),
                    (ep.formed_at.is_some() as u8).to_string(),
                    ep.formed_at.unwrap_or(cap).to_string(),
                    ep.agent_contacts.to_string(),
                    ep.obstacle_contacts.to_string(),
                    format!("{:.5}", ep.min_separation),
                    format!("{:.5}", ep.min_obstacle_gap),
                    opt(ep.hover_speed),
                    opt(ep.hover_error),
                    format!("{:.4}", ep.effort),
                    format!("{:.5}", ep.safety_changed),
                    format!("{:.4}", ep.safety_correction),
                    ep.safety_infeasible.to_string(),
                ])?;
                steps[mi][ni].push(ep.formed_at);
                episodes[mi][ni].push(ep);
            }
            progress.tick(&format!("{} N={n}: done", m.name()));
        }
    }
    let mut lines = Vec::new();
    ep_csv.flush()?;
    let mut summary = csv::Writer::from_path(out.join("summary.csv"))?;
    summary.write_record([
        "method",
        "snr_db",
        "n",
        "episodes",
        "success_rate",
        "mean_steps",
        "ci95_steps",
        "obstacle_collision_rate",
        "agent_contacts",
        "obstacle_contacts",
        "episodes_with_agent_contact",
        "min_separation",
        "hover_speed",
        "hover_error",
        "effort",
        "safety_changed",
        "safety_correction",
        "safety_infeasible",
    ])?;
    for (mi, m) in methods.iter().enumerate() {
        for (ni, &n) in e.sizes.iter().enumerate() {
            let eps = &episodes[mi][ni];
            let ok: Vec<f64> = steps[mi][ni].iter().flatten().map(|s| *s as f64).collect();
            let (mean, ci) = mean_ci(&ok);
            let k = e.episodes as f64;
            let sr = ok.len() as f64 / k;
            let cr = eps.iter().filter(|x| x.obstacle_contacts > 0).count() as f64 / k;
            let agent: u64 = eps.iter().map(|x| x.agent_contacts).sum();
            let obstacle: u64 = eps.iter().map(|x| x.obstacle_contacts).sum();
            let with_agent = eps.iter().filter(|x| x.agent_contacts > 0).count();
            let min_sep = eps
                .iter()
                .map(|x| x.min_separation)
                .fold(f64::INFINITY, f64::min);
            let mean_of = |f: &dyn Fn(&Episode) -> Option<f64>| {
                let v: Vec<f64> = eps.iter().filter_map(f).collect();
                (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
            };
            let hover = mean_of(&|x| x.hover_speed);
            let hover_err = mean_of(&|x| x.hover_error);
            let effort = mean_of(&|x| Some(x.effort)).unwrap_or(f64::NAN);
            let changed = mean_of(&|x| Some(x.safety_changed)).unwrap_or(f64::NAN);
            let corr = mean_of(&|x| (x.safety_changed > 0.0).then_some(x.safety_correction));
            let infeasible: u64 = eps.iter().map(|x| x.safety_infeasible).sum();
            summary.write_record([
                m.name(),
                m.snr().map_or(String::new(), |s| s.to_string()),
                n.to_string(),
                e.episodes.to_string(),
                format!("{sr:.3}"),
                format!("{mean:.1}"),
                format!("{ci:.1}"),
                format!("{cr:.3}"),
                agent.to_string(),
                obstacle.to_string(),
                with_agent.to_string(),
                format!("{min_sep:.4}"),
                opt(hover),
                opt(hover_err),
                format!("{effort:.3}"),
                format!("{changed:.4}"),
                opt(corr),
                infeasible.to_string(),
            ])?;
            lines.push(format!(
                "| {} | {} | {n} | {sr:.2} | {mean:.1} ± {ci:.1} | {agent} | {obstacle} | \
                 {min_sep:.3} | {} | {:.1}% |",
                m.name(),
                m.snr().map_or("-".into(), |s| format!("{s} dB")),
                hover.map_or("-".into(), |h| format!("{h:.3}")),
                100.0 * changed,
            ));
        }
    }
    // Paired comparison SemanticBC (each SNR) vs DecAF: steps with the cap for failures.
    summary.flush()?;
    let mut paired = csv::Writer::from_path(out.join("paired.csv"))?;
    paired.write_record(["snr_db", "n", "episodes", "mean_diff_steps", "ci95"])?;
    for (mi, m) in methods.iter().enumerate() {
        if let Method::SemanticBc(snr) = m {
            for (ni, &n) in e.sizes.iter().enumerate() {
                let diffs: Vec<f64> = steps[mi][ni]
                    .iter()
                    .zip(&steps[0][ni])
                    .map(|(s, dcf)| s.unwrap_or(cap) as f64 - dcf.unwrap_or(cap) as f64)
                    .collect();
                let (md, ci) = mean_ci(&diffs);
                paired.write_record([
                    snr.to_string(),
                    n.to_string(),
                    e.episodes.to_string(),
                    format!("{md:.2}"),
                    format!("{ci:.2}"),
                ])?;
            }
        }
    }
    paired.flush()?;
    if let Some(mi) = methods.iter().position(|m| matches!(m, Method::Masia(_))) {
        write_masia_paired(&methods, mi, &e.sizes, &steps, e.episodes, cap, out)?;
        if !e.masia_radios.is_empty() {
            masia_radio_table(cfg, d, e, out, progress)?;
        }
    }
    plot_steps(
        cfg,
        &methods,
        &e.sizes,
        &steps,
        &out.join("fig13-steps.png"),
    )?;
    if e.removal_sizes.is_empty() {
        return Ok(lines);
    }

    // Figure 14.
    let mut curves: Vec<(usize, String, Vec<f64>)> = Vec::new();
    let mut reforms: Vec<ReformCurve> = Vec::new();
    let snr = e.snrs.iter().copied().find(|s| *s >= 5.0).unwrap_or(5.0);
    for &n0 in &e.removal_sizes {
        let mut runs_of = vec![
            (Method::DecAf, 0.0),
            (Method::DecAf, e.removal_noise_m),
            (Method::SemanticBc(snr), 0.0),
            (Method::SemanticBc(snr), e.removal_noise_m),
            (Method::Classical(snr), 0.0),
        ];
        if d.masia.is_some() {
            runs_of.push((Method::Masia(Radio::IDEAL), 0.0));
            runs_of.push((Method::Masia(Radio::IDEAL), e.removal_noise_m));
        }
        for (m, noise) in runs_of {
            let mut acc = vec![0.0; cap as usize];
            let runs: Vec<(Episode, Vec<f64>)> = (0..e.removal_episodes)
                .into_par_iter()
                .map(|k| {
                    let seed = e.seed + 10_000 + k as u64;
                    run_episode(cfg, d, m, n0, seed, cap, e.removal_every, noise, 0)
                })
                .collect::<Result<_>>()?;
            let mut reform = Vec::with_capacity(runs.len());
            for (ep, r) in runs {
                for (a, v) in acc.iter_mut().zip(r) {
                    *a += v / e.removal_episodes as f64;
                }
                reform.push(ep);
            }
            let label = if noise > 0.0 {
                format!("{}, noise {noise} m", m.name())
            } else {
                m.name()
            };
            progress.tick(&format!("figure 14: N0 = {n0}, {label}"));
            reforms.push(ReformCurve {
                n0,
                method: m,
                noise,
                label: label.clone(),
                episodes: reform,
            });
            curves.push((n0, label, acc));
        }
    }
    write_reforms(&reforms, e.seed + 10_000, out)?;
    // The csv crate quotes the curve labels, which hold commas ("..., noise 0.1 m").
    let mut f14 = csv::Writer::from_path(out.join("fig14-reward.csv"))?;
    f14.write_record(["n0", "curve", "tick", "total_formation_reward"])?;
    for (n0, label, c) in &curves {
        for (t, v) in c.iter().enumerate() {
            f14.write_record([
                n0.to_string(),
                label.clone(),
                t.to_string(),
                format!("{v:.4}"),
            ])?;
        }
    }
    f14.flush()?;
    plot_rewards(&curves, e.removal_every, &out.join("fig14-reward.png"))?;
    Ok(lines)
}

/// Figure 14's episodes of one curve, for the re-form statistics.
struct ReformCurve {
    n0: usize,
    method: Method,
    noise: f64,
    label: String,
    episodes: Vec<Episode>,
}

/// Figure 14 removes a follower every so many ticks; a swarm that did not re-form before the
/// next removal counts this whole interval.
pub const REMOVAL_EVERY: u64 = 80;

/// Re-form ticks of episode `ep` after removal `k`, censored at the removal interval when the
/// swarm did not re-form before the next removal.
pub(crate) fn reform_or_censored(ep: &Episode, k: usize, censor: u64) -> Option<f64> {
    ep.reform_ticks.get(k).map(|r| r.unwrap_or(censor) as f64)
}

/// `fig14-reform.csv` (per curve and removal: how many re-formed, mean ticks ± 95% CI over
/// those) and `fig14-reform-paired.csv` (MASIA minus SemanticBC-DecAF and minus DecAF at the
/// same noise, paired by seed, every removal and all removals pooled; a swarm that did not
/// re-form counts the whole removal interval).
fn write_reforms(curves: &[ReformCurve], first_seed: u64, out: &Path) -> Result<()> {
    let _ = first_seed;
    let censor = REMOVAL_EVERY;
    let mut w = csv::Writer::from_path(out.join("fig14-reform.csv"))?;
    w.write_record([
        "n0",
        "curve",
        "removal",
        "size_after",
        "episodes",
        "reformed",
        "mean_ticks",
        "ci95_ticks",
    ])?;
    for c in curves {
        let removals = c
            .episodes
            .iter()
            .map(|e| e.reform_ticks.len())
            .max()
            .unwrap_or(0);
        for k in 0..removals {
            let done: Vec<f64> = c
                .episodes
                .iter()
                .filter_map(|e| e.reform_ticks.get(k).copied().flatten())
                .map(|t| t as f64)
                .collect();
            let with = c
                .episodes
                .iter()
                .filter(|e| e.reform_ticks.len() > k)
                .count();
            let (m, ci) = mean_ci(&done);
            w.write_record([
                c.n0.to_string(),
                c.label.clone(),
                (k + 1).to_string(),
                (c.n0 - k - 1).to_string(),
                with.to_string(),
                done.len().to_string(),
                format!("{m:.2}"),
                format!("{ci:.2}"),
            ])?;
        }
    }
    w.flush()?;
    let mut p = csv::Writer::from_path(out.join("fig14-reform-paired.csv"))?;
    p.write_record([
        "n0",
        "noise_m",
        "versus",
        "removal",
        "pairs",
        "mean_diff_ticks",
        "ci95",
    ])?;
    for m in curves
        .iter()
        .filter(|c| matches!(c.method, Method::Masia(_)))
    {
        for other in curves.iter().filter(|c| {
            c.n0 == m.n0
                && c.noise == m.noise
                && matches!(c.method, Method::DecAf | Method::SemanticBc(_))
        }) {
            let removals = m
                .episodes
                .iter()
                .map(|e| e.reform_ticks.len())
                .max()
                .unwrap_or(0);
            let mut pooled = Vec::new();
            for k in 0..removals {
                let diffs: Vec<f64> = m
                    .episodes
                    .iter()
                    .zip(&other.episodes)
                    .filter_map(|(a, b)| {
                        Some(reform_or_censored(a, k, censor)? - reform_or_censored(b, k, censor)?)
                    })
                    .collect();
                pooled.extend(&diffs);
                let (md, ci) = mean_ci(&diffs);
                p.write_record([
                    m.n0.to_string(),
                    m.noise.to_string(),
                    other.method.name(),
                    (k + 1).to_string(),
                    diffs.len().to_string(),
                    format!("{md:.2}"),
                    format!("{ci:.2}"),
                ])?;
            }
            let (md, ci) = mean_ci(&pooled);
            p.write_record([
                m.n0.to_string(),
                m.noise.to_string(),
                other.method.name(),
                "all".to_string(),
                pooled.len().to_string(),
                format!("{md:.2}"),
                format!("{ci:.2}"),
            ])?;
        }
    }
    p.flush()?;
    Ok(())
}

/// `paired-masia.csv`: MASIA's ticks to formation minus DecAF's and minus SemanticBC-DecAF's
/// at each SNR, paired by seed (the cap for an episode that did not form).
fn write_masia_paired(
    methods: &[Method],
    masia: usize,
    sizes: &[usize],
    steps: &[Vec<Vec<Option<u64>>>],
    episodes: usize,
    cap: u64,
    out: &Path,
) -> Result<()> {
    let mut w = csv::Writer::from_path(out.join("paired-masia.csv"))?;
    w.write_record([
        "versus",
        "snr_db",
        "n",
        "episodes",
        "mean_diff_steps",
        "ci95",
    ])?;
    for (mi, m) in methods.iter().enumerate() {
        if !matches!(m, Method::DecAf | Method::SemanticBc(_)) {
            continue;
        }
        for (ni, n) in sizes.iter().enumerate() {
            let diffs: Vec<f64> = steps[masia][ni]
                .iter()
                .zip(&steps[mi][ni])
                .map(|(a, b)| a.unwrap_or(cap) as f64 - b.unwrap_or(cap) as f64)
                .collect();
            let (md, ci) = mean_ci(&diffs);
            w.write_record([
                m.name(),
                m.snr().map_or(String::new(), |s| s.to_string()),
                n.to_string(),
                episodes.to_string(),
                format!("{md:.2}"),
                format!("{ci:.2}"),
            ])?;
        }
    }
    w.flush()?;
    Ok(())
}

/// `masia-radio.csv`: MASIA (trained once, on the ideal link) under each radio of
/// `e.masia_radios`, every size, the Figure 13 seeds; with the message cost beside it.
fn masia_radio_table(
    cfg: &SwarmConfig,
    d: &Deciders,
    e: &FormationEval,
    out: &Path,
    progress: &crate::progress::Progress,
) -> Result<()> {
    let cap = cfg.lockstep.max_ticks;
    let mut w = csv::Writer::from_path(out.join("masia-radio.csv"))?;
    w.write_record([
        "loss",
        "range_m",
        "n",
        "episodes",
        "success_rate",
        "mean_steps",
        "ci95_steps",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
        "delivered_share",
        "message_bytes",
        "bytes_per_follower_tick",
        "bytes_per_swarm_tick",
    ])?;
    for &radio in &e.masia_radios {
        for &n in &e.masia_radio_sizes {
            let eps: Vec<Episode> = (0..e.episodes)
                .into_par_iter()
                .map(|k| {
                    let seed = e.seed + k as u64;
                    Ok(run_episode(
                        cfg,
                        d,
                        Method::Masia(radio),
                        n,
                        seed,
                        cap,
                        0,
                        0.0,
                        e.hold_ticks,
                    )?
                    .0)
                })
                .collect::<Result<_>>()?;
            let ok: Vec<f64> = eps
                .iter()
                .filter_map(|x| x.formed_at)
                .map(|t| t as f64)
                .collect();
            let (mean, ci) = mean_ci(&ok);
            let sent: u64 = eps.iter().map(|x| x.messages_sent).sum();
            let received: u64 = eps.iter().map(|x| x.messages_received).sum();
            // Every message could reach the n - 1 others.
            let share = received as f64 / (sent as f64 * (n as f64 - 1.0)).max(1.0);
            let bytes = masia::MESSAGE_BYTES;
            w.write_record([
                radio.loss.to_string(),
                radio.range_m.to_string(),
                n.to_string(),
                e.episodes.to_string(),
                format!("{:.3}", ok.len() as f64 / e.episodes as f64),
                format!("{mean:.1}"),
                format!("{ci:.1}"),
                eps.iter()
                    .map(|x| x.agent_contacts)
                    .sum::<u64>()
                    .to_string(),
                eps.iter()
                    .map(|x| x.obstacle_contacts)
                    .sum::<u64>()
                    .to_string(),
                format!(
                    "{:.4}",
                    eps.iter()
                        .map(|x| x.min_separation)
                        .fold(f64::INFINITY, f64::min)
                ),
                format!("{share:.3}"),
                bytes.to_string(),
                bytes.to_string(),
                (bytes * n).to_string(),
            ])?;
            progress.tick(&format!("{} N={n}: done", Method::Masia(radio).name()));
        }
    }
    w.flush()?;
    Ok(())
}

fn plot_steps(
    cfg: &SwarmConfig,
    methods: &[Method],
    sizes: &[usize],
    steps: &[Vec<Vec<Option<u64>>>],
    path: &Path,
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let ymax = steps
        .iter()
        .flatten()
        .flatten()
        .flatten()
        .copied()
        .max()
        .unwrap_or(100) as f64
        * 1.1;
    let (x0, x1) = (
        *sizes.first().unwrap_or(&3) as f64 - 0.5,
        *sizes.last().unwrap_or(&8) as f64 + 0.5,
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Ticks to formation vs swarm size (mean, 95% CI), {} obstacles",
                cfg.scenario.layout.name()
            ),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, 0.0..ymax)?;
    chart
        .configure_mesh()
        .x_desc("followers N")
        .y_desc("ticks to formation")
        .draw()?;
    for (mi, m) in methods.iter().enumerate() {
        let color = Palette99::pick(mi).to_rgba();
        let off = (mi as f64 - methods.len() as f64 / 2.0) * 0.06;
        let pts: Vec<(f64, f64, f64)> = sizes
            .iter()
            .enumerate()
            .map(|(ni, &n)| {
                let ok: Vec<f64> = steps[mi][ni].iter().flatten().map(|s| *s as f64).collect();
                let (mu, ci) = mean_ci(&ok);
                (n as f64 + off, mu, ci)
            })
            .filter(|p| p.1.is_finite())
            .collect();
        let label = match m.snr() {
            Some(s) => format!("{} {s} dB", m.name()),
            None => m.name(),
        };
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(pts.iter().map(|p| {
                ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, color.filled(), 6)
            }))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    root.present()?;
    Ok(())
}

/// One panel per starting size, one line per method (noisy estimates dashed-looking: thin).
fn plot_rewards(curves: &[(usize, String, Vec<f64>)], every: u64, path: &Path) -> Result<()> {
    register_font();
    let mut sizes: Vec<usize> = curves.iter().map(|c| c.0).collect();
    sizes.dedup();
    let root = BitMapBackend::new(path, (420 * sizes.len().max(1) as u32, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    title.draw(&Text::new(
        format!("Total formation reward, one follower removed every {every} ticks"),
        (20, 10),
        ("sans-serif", 22),
    ))?;
    for (panel, &n0) in body
        .split_evenly((1, sizes.len().max(1)))
        .iter()
        .zip(&sizes)
    {
        let mine: Vec<&(usize, String, Vec<f64>)> = curves.iter().filter(|c| c.0 == n0).collect();
        let len = mine.iter().map(|c| c.2.len()).max().unwrap_or(1) as f64;
        let values = || mine.iter().flat_map(|c| c.2.iter().copied());
        let lo = values().fold(f64::INFINITY, f64::min);
        let hi = values().fold(f64::NEG_INFINITY, f64::max);
        let pad = (hi - lo).abs().max(1e-6) * 0.05;
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("N0 = {n0}"), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..len, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("tick")
            .y_desc("formation + navigation reward")
            .draw()?;
        for (k, (_, label, c)) in mine.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let width = if label.contains("noise") { 1 } else { 2 };
            chart
                .draw_series(LineSeries::new(
                    c.iter().enumerate().map(|(t, v)| (t as f64, *v)),
                    color.stroke_width(width),
                ))?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(width))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// The command line of `swarm eval formation`.
#[derive(Debug, Clone, clap::Args)]
pub struct FormationEvalArgs {
    /// SemanticBC-DecAF policy stem.
    #[arg(long, default_value = "models/policy/semantic/hybrid")]
    pub semantic_policy: PathBuf,
    /// DecAF policy stem.
    #[arg(long, default_value = "models/policy/decaf/hybrid")]
    pub decaf_policy: PathBuf,
    /// MASIA (MAPPO port) policy stem (`swarm train policy --method masia` writes it).
    #[arg(long, default_value = DEFAULT_MASIA)]
    pub masia_policy: PathBuf,
    /// Leave MASIA out (Figures 13 and 14 and the tables without it).
    #[arg(long)]
    pub no_masia: bool,
    /// MASIA under a real radio (the table `masia-radio.csv`): message loss rates.
    #[arg(long, value_delimiter = ',', default_value = "0,0.1,0.3")]
    pub masia_loss: Vec<f64>,
    /// MASIA under a real radio: communication ranges (m; `inf`: unlimited).
    #[arg(long, value_delimiter = ',', default_value = "1,2,inf")]
    pub masia_range: Vec<f64>,
    /// MASIA under a real radio: the swarm sizes (the smallest and the largest of the
    /// paper's by default, the README's columns).
    #[arg(long, value_delimiter = ',', default_value = "3,8")]
    pub masia_radio_sizes: Vec<usize>,
    /// Swarm sizes.
    #[arg(long, value_delimiter = ',', default_value = "3,4,5,6,7,8")]
    pub sizes: Vec<usize>,
    /// Broadcast SNRs (dB).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "-2,5,10",
        allow_negative_numbers = true
    )]
    pub snr_db: Vec<f64>,
    /// Episodes per point (paired seeds).
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Figure 14: starting sizes.
    #[arg(long, value_delimiter = ',', default_value = "8,6,4")]
    pub removal_sizes: Vec<usize>,
    /// Figure 14: episodes per curve.
    #[arg(long, default_value_t = 10)]
    pub removal_episodes: usize,
    /// Figure 14: noise (m) on position estimates for the noisy curves.
    #[arg(long, default_value_t = 0.1)]
    pub removal_noise: f64,
    /// Ticks each episode goes on after the formation is first reached, to measure the
    /// hover (`hover_speed`, `hover_error`).
    #[arg(long, default_value_t = 50)]
    pub hold_ticks: u64,
    /// Obstacle layouts: the first writes into `--out` (with Figure 14), each other into
    /// `--out/<layout>` (Figure 13 and the tables only).
    #[arg(long, value_delimiter = ',', default_value = "wall,scattered")]
    pub layouts: Vec<String>,
    /// Broadcast channels (awgn, rayleigh; default: the configuration's `channel.kind`):
    /// the first writes into each layout's directory, each other into `<that>/<channel>`
    /// (Figure 13 and the tables; Figure 14 under the first channel only).
    #[arg(long, value_delimiter = ',')]
    pub channels: Vec<String>,
    /// Which seeded episodes: `test` (the shipped figures and tables; no choice was made on
    /// them) or `development` (for trials of a recipe; docs/experiments).
    #[arg(long = "seed-set", value_enum, default_value_t = SeedSet::Test)]
    pub seed_set: SeedSet,
    /// Output directory.
    #[arg(long, default_value = "results/formation")]
    pub out: PathBuf,
    /// Episodes run in parallel (one thread each).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Instead of the paper's evaluation: time to formation vs SNR of the
    /// SemanticBC-DecAF policy over each of these broadcast schemes (issue 18), with DecAF
    /// as the reference, into `--out/schemes.{csv,png}` per layout. A scheme is `semantic`,
    /// `raw`, `digital-list`, `digital` (the chain of `broadcast.digital`),
    /// `digital:<source>` (`bpg` or `webp`) or `digital:<qam>:<rate>:<budget>[:<source>]`
    /// (e.g. `digital:4:1/3:paper:bpg`).
    #[arg(long, value_delimiter = ',')]
    pub schemes: Vec<String>,
}

/// A broadcast scheme of `--schemes` applied to a configuration: the scheme and, for
/// `digital:<qam>:<rate>:<budget>[:<source>]` or `digital:<source>`, its chain and source
/// coder (one this build lacks is an error that names the feature).
pub fn scheme_config(cfg: &SwarmConfig, spec: &str) -> Result<SwarmConfig> {
    let mut c = cfg.clone();
    let mut parts = spec.split(':');
    let name = parts.next().unwrap_or_default();
    c.broadcast.scheme = name.to_string();
    let rest: Vec<&str> = parts.collect();
    let source = |s: &str| {
        ipc_types::config::DigitalSource::from_name(s)
            .with_context(|| format!("--schemes {spec:?}: source coder {s:?} (known: bpg, webp)"))
    };
    if !rest.is_empty() {
        anyhow::ensure!(
            name == "digital" && matches!(rest.len(), 1 | 3 | 4),
            "--schemes {spec:?}: only digital takes a chain, as \
             digital:<qam>:<rate>:<budget>[:<source>] or digital:<source>"
        );
        if rest.len() == 1 {
            c.broadcast.digital.source = source(rest[0])?.name().to_string();
        } else {
            c.broadcast.digital.qam = rest[0]
                .parse()
                .with_context(|| format!("--schemes {spec:?}: QAM order {:?}", rest[0]))?;
            c.broadcast.digital.rate = rest[1].to_string();
            c.broadcast.digital.budget = rest[2].to_string();
            if let Some(s) = rest.get(3) {
                c.broadcast.digital.source = source(s)?.name().to_string();
            }
        }
    }
    c.validate()
        .with_context(|| format!("--schemes {spec:?}"))?;
    if name == "digital" {
        leader::digital::configured_source(&c).with_context(|| format!("--schemes {spec:?}"))?;
    }
    Ok(c)
}

/// Time to formation vs SNR per broadcast scheme at each size of `e.sizes` (the
/// SemanticBC-DecAF policy on every scheme's obstacles; DecAF, which uses none, as the
/// reference): `out/schemes.csv` and `out/schemes.png`. Returns table lines.
pub fn evaluate_schemes(
    cfg: &SwarmConfig,
    d: &Deciders,
    schemes: &[String],
    e: &FormationEval,
    out: &Path,
    progress: &crate::progress::Progress,
) -> Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cap = cfg.lockstep.max_ticks;
    let p = out.join("schemes.csv");
    let mut csv = csv::Writer::from_path(&p)?;
    csv.write_record([
        "scheme",
        "snr_db",
        "n",
        "episodes",
        "success_rate",
        "mean_steps",
        "ci95_steps",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
        "decoded_frames",
        "dropped_frames",
        "frame_loss",
    ])?;
    let mut lines = Vec::new();
    let mut curves = Vec::new();
    let run = |c: &SwarmConfig, m: Method, n: usize| -> Result<Vec<Episode>> {
        (0..e.episodes)
            .into_par_iter()
            .map(|k| Ok(run_episode(c, d, m, n, e.seed + k as u64, cap, 0, 0.0, e.hold_ticks)?.0))
            .collect()
    };
    let mut row =
        |label: &str, snr: Option<f64>, n: usize, eps: &[Episode]| -> Result<(f64, f64)> {
            let ok: Vec<f64> = eps
                .iter()
                .filter_map(|x| x.formed_at)
                .map(|s| s as f64)
                .collect();
            let (mean, ci) = mean_ci(&ok);
            let agent: u64 = eps.iter().map(|x| x.agent_contacts).sum();
            let obstacle: u64 = eps.iter().map(|x| x.obstacle_contacts).sum();
            let min_sep = eps
                .iter()
                .map(|x| x.min_separation)
                .fold(f64::INFINITY, f64::min);
            let decoded: u64 = eps.iter().map(|x| x.decoded_frames).sum();
            let dropped: u64 = eps.iter().map(|x| x.dropped_frames).sum();
            let loss = dropped as f64 / (decoded + dropped).max(1) as f64;
            let sr = ok.len() as f64 / eps.len().max(1) as f64;
            let snr_s = snr.map_or(String::new(), |s| s.to_string());
            csv.write_record([
                label.to_string(),
                snr_s.clone(),
                n.to_string(),
                eps.len().to_string(),
                format!("{sr:.3}"),
                format!("{mean:.1}"),
                format!("{ci:.1}"),
                agent.to_string(),
                obstacle.to_string(),
                format!("{min_sep:.4}"),
                decoded.to_string(),
                dropped.to_string(),
                format!("{loss:.4}"),
            ])?;
            lines.push(format!(
            "| {label} | {snr_s} | {n} | {sr:.2} | {mean:.1} ± {ci:.1} | {agent} | {obstacle} | \
             {min_sep:.3} | {loss:.2} |"
        ));
            Ok((mean, ci))
        };
    for &n in &e.sizes {
        let reference = run(cfg, Method::DecAf, n)?;
        let (mean, ci) = row("DecAF (no broadcast)", None, n, &reference)?;
        progress.tick(&format!("DecAF N={n}: done"));
        let mut points_of = Vec::new();
        for spec in schemes {
            let c = scheme_config(cfg, spec)?;
            let mut points = Vec::new();
            for &snr in &e.snrs {
                let eps = run(&c, Method::SemanticBc(snr), n)?;
                let (m, ci) = row(spec, Some(snr), n, &eps)?;
                points.push((snr, m, ci));
                progress.tick(&format!("{spec} {snr} dB N={n}: done"));
            }
            points_of.push(Curve {
                label: format!("SemanticBC-DecAF policy over {spec}, N = {n}"),
                points,
            });
        }
        let (lo, hi) = e
            .snrs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| {
                (a.min(*s), b.max(*s))
            });
        points_of.push(Curve {
            label: format!("DecAF (local sensing only), N = {n}"),
            points: vec![(lo, mean, ci), (hi, mean, ci)],
        });
        curves.extend(points_of);
    }
    csv.flush()?;
    let png = out.join("schemes.png");
    let root = BitMapBackend::new(&png, (1000, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    crate::plot::line_chart(
        &root,
        &crate::plot::ChartSpec {
            title: &format!(
                "Ticks to formation vs broadcast SNR ({} obstacles, {})",
                cfg.scenario.layout.name(),
                channel_label(cfg.channel.kind)
            ),
            x_desc: "SNR (dB)",
            y_desc: "ticks to formation (mean, 95% CI)",
            y_range: None,
        },
        &curves,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(lines)
}

/// `swarm eval formation`: every layout of `--layouts`, printing a table per layout.
pub fn run(cfg: &SwarmConfig, args: &FormationEvalArgs) -> Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be >= 1");
    for &n in args
        .sizes
        .iter()
        .chain(&args.removal_sizes)
        .chain(&args.masia_radio_sizes)
    {
        anyhow::ensure!((2..=8).contains(&n), "swarm size {n} is outside 2..=8");
    }
    anyhow::ensure!(
        args.snr_db.iter().all(|s| s.is_finite()),
        "--snr-db values must be finite"
    );
    let (semantic, _, _) = follower::policy::load(&args.semantic_policy)?;
    let (decaf, _, _) = follower::policy::load(&args.decaf_policy)?;
    let masia_manifest = args.masia_policy.with_extension("json");
    let masia = if args.no_masia {
        None
    } else if !masia_manifest.exists() && args.masia_policy == Path::new(DEFAULT_MASIA) {
        // Said on stdout beside the tables, so a table without MASIA says why.
        println!(
            "MASIA left out: {} not found (train it with `swarm train policy --method masia`)",
            masia_manifest.display()
        );
        None
    } else {
        Some(follower::masia::load(&args.masia_policy)?.0)
    };
    for &l in &args.masia_loss {
        anyhow::ensure!(
            (0.0..1.0).contains(&l),
            "--masia-loss: {l} is outside [0, 1)"
        );
    }
    for &r in &args.masia_range {
        anyhow::ensure!(r > 0.0, "--masia-range: {r} m is not a positive range");
    }
    let radios: Vec<Radio> = args
        .masia_loss
        .iter()
        .flat_map(|&loss| {
            args.masia_range
                .iter()
                .map(move |&range_m| Radio { loss, range_m })
        })
        .collect();
    let d = Deciders {
        decaf: &decaf,
        semantic: &semantic,
        classical: ClassicalController::new(cfg),
        masia: masia.as_ref(),
    };
    let layouts = parse_layouts(&args.layouts)?;
    let channels: Vec<ChannelKind> = if args.channels.is_empty() {
        vec![cfg.channel.kind]
    } else {
        args.channels
            .iter()
            .map(|c| parse_channel(c))
            .collect::<Result<_>>()?
    };
    let progress = Progress::new(0);
    for (k, &layout) in layouts.iter().enumerate() {
        for (c, &channel) in channels.iter().enumerate() {
            let mut cfg = cfg.clone();
            cfg.scenario.layout = layout;
            cfg.channel.kind = channel;
            let e = FormationEval {
                sizes: args.sizes.clone(),
                snrs: args.snr_db.clone(),
                episodes: args.episodes,
                seed: args.seed_set.formation_first(),
                removal_sizes: if k == 0 && c == 0 {
                    args.removal_sizes.clone()
                } else {
                    Vec::new()
                },
                removal_every: REMOVAL_EVERY,
                removal_episodes: args.removal_episodes,
                removal_noise_m: args.removal_noise,
                hold_ticks: args.hold_ticks,
                masia_radios: if k == 0 && c == 0 && masia.is_some() {
                    radios.clone()
                } else {
                    Vec::new()
                },
                masia_radio_sizes: args.masia_radio_sizes.clone(),
            };
            let mut dir = if k == 0 {
                args.out.clone()
            } else {
                args.out.join(layout.name())
            };
            if c > 0 {
                dir = dir.join(channel_label(channel).to_lowercase());
            }
            let what = format!("{} obstacles, {}", layout.name(), channel_label(channel));
            if !args.schemes.is_empty() {
                let lines = evaluate_schemes(&cfg, &d, &args.schemes, &e, &dir, &progress)?;
                progress.println(&format!("{what}, by broadcast scheme:"));
                println!("| scheme | SNR | N | success | ticks to formation (mean ± 95% CI) | follower-follower contacts | follower-obstacle contacts | min separation (m) | frames lost |\n|---|---|---:|---:|---:|---:|---:|---:|---:|");
                for l in lines {
                    println!("{l}");
                }
                println!("files: {}", dir.display());
                continue;
            }
            let lines = evaluate_layout(&cfg, &d, &e, &dir, &progress)?;
            progress.println(&format!("{what}:"));
            println!("| method | SNR | N | success | ticks to formation (mean ± 95% CI) | follower-follower contacts | follower-obstacle contacts | min separation (m) | hover speed (m/s) | actions changed by the safety layer |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
            for l in lines {
                println!("{l}");
            }
            println!("files: {}", dir.display());
        }
    }
    progress.finish();
    Ok(())
}

/// Which seeded episodes an evaluation flies. Until issue 37 every recipe trial of the
/// policies and the safety layer (docs/experiments/formation.md) compared on the same seeds
/// the shipped figures then reported; now trials use the development seeds and the shipped
/// numbers the test seeds, which nothing was chosen on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SeedSet {
    /// The seeds of every trial, before and after issue 37.
    Development,
    /// Seeds no choice was made on: the shipped figures and tables.
    Test,
}

impl SeedSet {
    /// First episode seed of `swarm eval formation` (Figure 14's removal runs add 10 000).
    pub fn formation_first(self) -> u64 {
        match self {
            SeedSet::Development => 2_000_000_000,
            SeedSet::Test => 2_200_000_000,
        }
    }

    /// First episode seed of `swarm eval stress`.
    pub fn stress_first(self) -> u64 {
        match self {
            SeedSet::Development => 3_000_000_000,
            SeedSet::Test => 3_200_000_000,
        }
    }
}

/// The layouts of `--layouts`, at least one.
pub fn parse_layouts(names: &[String]) -> Result<Vec<Layout>> {
    let layouts: Vec<Layout> = names
        .iter()
        .map(|l| {
            Layout::from_name(l)
                .with_context(|| format!("--layouts: unknown layout {l:?} (scattered, wall)"))
        })
        .collect::<Result<_>>()?;
    anyhow::ensure!(!layouts.is_empty(), "--layouts needs at least one layout");
    Ok(layouts)
}

/// A channel of `--channels`.
fn parse_channel(name: &str) -> Result<ChannelKind> {
    match name {
        "awgn" => Ok(ChannelKind::Awgn),
        "rayleigh" => Ok(ChannelKind::Rayleigh),
        _ => anyhow::bail!("--channels: unknown channel {name:?} (awgn, rayleigh)"),
    }
}

/// A channel's name in directories and titles.
pub fn channel_label(kind: ChannelKind) -> &'static str {
    match kind {
        ChannelKind::Awgn => "AWGN",
        ChannelKind::Rayleigh => "Rayleigh",
    }
}

/// The command line of `swarm eval stress`: swarms beyond the paper's sizes.
#[derive(Debug, Clone, clap::Args)]
pub struct StressEvalArgs {
    /// Swarm sizes.
    #[arg(long, value_delimiter = ',', default_value = "16,32,64")]
    pub sizes: Vec<usize>,
    /// Seeds per size (the same for every controller).
    #[arg(long, default_value_t = 20)]
    pub seeds: usize,
    /// The learned hybrid flown (with local sensing: decoding for every follower of 64
    /// would dominate the run time, and the scattered obstacles lie off the paths).
    #[arg(long, default_value = "models/policy/decaf/hybrid")]
    pub policy: PathBuf,
    /// Episode cap (ticks).
    #[arg(long, default_value_t = 600)]
    pub max_ticks: u64,
    /// Ticks each episode goes on after forming (hover statistics).
    #[arg(long, default_value_t = 50)]
    pub hold_ticks: u64,
    /// Output directory.
    #[arg(long, default_value = "results/stress")]
    pub out: PathBuf,
    /// Episodes run in parallel (one thread each).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Which seeded episodes: `test` (the shipped table) or `development` (trials).
    #[arg(long = "seed-set", value_enum, default_value_t = SeedSet::Test)]
    pub seed_set: SeedSet,
}

/// `swarm eval stress`: every size of `--sizes` from the default start box to the target
/// and its (ring) pattern, under the classical controller and the learned hybrid, through
/// the same safety layer as the processes. Writes `episodes.csv` and `summary.csv`; prints
/// a table.
pub fn run_stress(cfg: &SwarmConfig, args: &StressEvalArgs) -> Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be >= 1");
    for &n in &args.sizes {
        cfg.check_followers(n)?;
    }
    let (hybrid, _, _) = follower::policy::load(&args.policy)?;
    let d = Deciders {
        decaf: &hybrid,
        semantic: &hybrid,
        classical: ClassicalController::new(cfg),
        masia: None,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let ep_path = args.out.join("episodes.csv");
    let mut ep_csv = csv::Writer::from_path(&ep_path)
        .with_context(|| format!("creating {}", ep_path.display()))?;
    ep_csv.write_record([
        "controller",
        "n",
        "seed",
        "success",
        "steps",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
        "hover_speed",
        "hover_error",
        "safety_changed",
        "safety_infeasible",
    ])?;
    let mut summary = csv::Writer::from_path(args.out.join("summary.csv"))?;
    summary.write_record([
        "controller",
        "n",
        "episodes",
        "formed",
        "mean_steps",
        "agent_contacts",
        "obstacle_contacts",
        "min_separation",
        "hover_speed",
        "safety_changed",
        "safety_infeasible",
    ])?;
    let progress = Progress::new((args.sizes.len() * 2) as u64);
    let opt = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.4}"));
    println!("| controller | N | formed | mean ticks | follower-follower contacts | follower-obstacle contacts | min separation (m) | hover speed (m/s) | actions changed by the safety layer |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (method, label) in [
        (Method::ClassicalLocal, "classical"),
        (Method::DecAf, "learned hybrid"),
    ] {
        for &n in &args.sizes {
            let eps: Vec<Episode> = (0..args.seeds)
                .into_par_iter()
                .map(|k| {
                    let seed = args.seed_set.stress_first() + k as u64;
                    Ok(run_episode(
                        cfg,
                        &d,
                        method,
                        n,
                        seed,
                        args.max_ticks,
                        0,
                        0.0,
                        args.hold_ticks,
                    )?
                    .0)
                })
                .collect::<Result<_>>()?;
            for (k, ep) in eps.iter().enumerate() {
                ep_csv.write_record([
                    label.to_string(),
                    n.to_string(),
                    (args.seed_set.stress_first() + k as u64).to_string(),
                    (ep.formed_at.is_some() as u8).to_string(),
                    ep.formed_at.unwrap_or(args.max_ticks).to_string(),
                    ep.agent_contacts.to_string(),
                    ep.obstacle_contacts.to_string(),
                    format!("{:.5}", ep.min_separation),
                    opt(ep.hover_speed),
                    opt(ep.hover_error),
                    format!("{:.5}", ep.safety_changed),
                    ep.safety_infeasible.to_string(),
                ])?;
            }
            let formed: Vec<f64> = eps
                .iter()
                .filter_map(|e| e.formed_at.map(|t| t as f64))
                .collect();
            let mean_steps = if formed.is_empty() {
                f64::NAN
            } else {
                formed.iter().sum::<f64>() / formed.len() as f64
            };
            let agent: u64 = eps.iter().map(|e| e.agent_contacts).sum();
            let obstacle: u64 = eps.iter().map(|e| e.obstacle_contacts).sum();
            let min_sep = eps
                .iter()
                .map(|e| e.min_separation)
                .fold(f64::INFINITY, f64::min);
            let hovers: Vec<f64> = eps.iter().filter_map(|e| e.hover_speed).collect();
            let hover =
                (!hovers.is_empty()).then(|| hovers.iter().sum::<f64>() / hovers.len() as f64);
            let changed = eps.iter().map(|e| e.safety_changed).sum::<f64>() / eps.len() as f64;
            let infeasible: u64 = eps.iter().map(|e| e.safety_infeasible).sum();
            summary.write_record([
                label.to_string(),
                n.to_string(),
                eps.len().to_string(),
                formed.len().to_string(),
                format!("{mean_steps:.1}"),
                agent.to_string(),
                obstacle.to_string(),
                format!("{min_sep:.4}"),
                opt(hover),
                format!("{changed:.4}"),
                infeasible.to_string(),
            ])?;
            println!(
                "| {label} | {n} | {}/{} | {mean_steps:.1} | {agent} | {obstacle} | {min_sep:.3} | {} | {:.1}% |",
                formed.len(),
                eps.len(),
                hover.map_or("-".into(), |h| format!("{h:.3}")),
                100.0 * changed
            );
            progress.tick(&format!("stress: {label} N={n} done"));
        }
    }
    ep_csv.flush()?;
    summary.flush()?;
    progress.finish();
    println!("files: {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};

    #[test]
    fn episodes_fly_the_configured_channel_and_channels_are_named() {
        let mut cfg = SwarmConfig::default_config();
        for kind in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
            cfg.channel.kind = kind;
            let chans = follower_channels(&cfg, Method::SemanticBc(5.0), 3, 7);
            assert_eq!(chans.len(), 3);
            assert!(chans.iter().all(|c| c.kind() == kind && c.snr_db() == 5.0));
        }
        assert_eq!(parse_channel("rayleigh").unwrap(), ChannelKind::Rayleigh);
        let err = parse_channel("fading").unwrap_err().to_string();
        assert!(
            err.contains("--channels") && err.contains("fading"),
            "{err}"
        );
    }

    #[test]
    fn test_seeds_are_not_the_development_seeds() {
        // Every episode of a test run (50 per point, Figure 14's at +10 000) lies outside
        // the development range and its removal runs, and the same for the stress runs.
        let span = 1_000_000;
        for (dev, test) in [
            (
                SeedSet::Development.formation_first(),
                SeedSet::Test.formation_first(),
            ),
            (
                SeedSet::Development.stress_first(),
                SeedSet::Test.stress_first(),
            ),
        ] {
            assert!(dev + span <= test || test + span <= dev, "{dev} vs {test}");
        }
    }

    #[test]
    fn episodes_run_through_the_pipeline_and_removals_shrink_the_swarm() {
        // Unit tests run in the crate's directory: point at the shipped models by path.
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut cfg = SwarmConfig::default_config();
        cfg.broadcast.codec = root.join(&cfg.broadcast.codec).display().to_string();
        cfg.extraction.detector = root.join(&cfg.extraction.detector).display().to_string();
        let vm = VarMap::new();
        let p = FormationPolicy::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 5.0)
            .unwrap();
        let d = Deciders {
            decaf: &p,
            semantic: &p,
            classical: ClassicalController::new(&cfg),
            masia: None,
        };
        // The classical controller forms a triangle through the real broadcast at 10 dB.
        // It then holds the pattern for 30 ticks: the hover statistics cover them, and the
        // safety layer kept every pair apart.
        let (ep, _) =
            run_episode(&cfg, &d, Method::Classical(10.0), 3, 5, 600, 0, 0.0, 30).unwrap();
        assert!(ep.formed_at.is_some(), "{ep:?}");
        assert!(ep.hover_speed.is_some_and(|v| v < 0.05), "{ep:?}");
        assert!(
            ep.hover_error
                .is_some_and(|e| e <= cfg.formation.success_error),
            "{ep:?}"
        );
        assert_eq!((ep.agent_contacts, ep.obstacle_contacts), (0, 0), "{ep:?}");
        assert!(ep.min_separation >= 2.0 * cfg.physics.agent_radius + cfg.safety.margin - 1e-9);
        // Removal every 20 ticks: the reward trace covers every tick.
        let (ep, r) = run_episode(&cfg, &d, Method::SemanticBc(5.0), 4, 6, 60, 20, 0.1, 0).unwrap();
        assert_eq!(r.len(), 60);
        assert!(r.iter().all(|v| v.is_finite()));
        // Removals at ticks 20 and 40 (down to two): one re-form entry each.
        assert_eq!(ep.reform_ticks.len(), 2, "{ep:?}");
    }

    #[test]
    fn masia_messages_arrive_as_the_radio_lets_them() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut cfg = SwarmConfig::default_config();
        cfg.extraction.detector = root.join(&cfg.extraction.detector).display().to_string();
        let vm = VarMap::new();
        let p = FormationPolicy::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 5.0)
            .unwrap();
        let mvm = VarMap::new();
        let m = MasiaPolicy::new(
            VarBuilder::from_varmap(&mvm, DType::F32, &Device::Cpu),
            5.0,
            MessageTiming::PreviousTick,
        )
        .unwrap();
        let d = Deciders {
            decaf: &p,
            semantic: &p,
            classical: ClassicalController::new(&cfg),
            masia: Some(&m),
        };
        let (n, ticks) = (4u64, 30u64);
        let run = |radio: Radio, removal_every: u64| {
            run_episode(
                &cfg,
                &d,
                Method::Masia(radio),
                n as usize,
                9,
                ticks,
                removal_every,
                0.0,
                0,
            )
            .unwrap()
            .0
        };
        // The ideal link: every message of tick t - 1 reaches the n - 1 others at tick t.
        let ideal = run(Radio::IDEAL, 0);
        assert_eq!(ideal.messages_sent, n * ticks);
        assert_eq!(ideal.messages_received, (ticks - 1) * n * (n - 1));
        // Nothing crosses a 1 mm range (the followers start farther apart).
        let none = run(
            Radio {
                loss: 0.0,
                range_m: 1e-3,
            },
            0,
        );
        assert_eq!(none.messages_received, 0);
        // A 30% loss delivers about 70%.
        let lossy = run(
            Radio {
                loss: 0.3,
                range_m: f64::INFINITY,
            },
            0,
        );
        let share = lossy.messages_received as f64 / ideal.messages_received as f64;
        assert!((0.6..0.8).contains(&share), "{share}");
        // A removed follower sends no more, and its last message is not delivered.
        let removed = run(Radio::IDEAL, 10);
        assert_eq!(removed.messages_sent, 10 * 4 + 10 * 3 + 10 * 2);
        // Ticks 1-9: 4 x 3 deliveries; 10-19: 3 x 2; 20-29: 2 x 1.
        assert_eq!(removed.messages_received, 9 * 12 + 10 * 6 + 10 * 2);
        assert_eq!(removed.reform_ticks.len(), 2);
        assert_eq!((ideal.agent_contacts, ideal.obstacle_contacts), (0, 0));
        // Same-tick messages (a two-phase tick): every tick's messages are heard that tick,
        // the first's too.
        let same = MasiaPolicy::new(
            VarBuilder::from_varmap(&mvm, DType::F32, &Device::Cpu),
            5.0,
            MessageTiming::SameTick,
        )
        .unwrap();
        let d = Deciders {
            masia: Some(&same),
            ..d
        };
        let (same_tick, _) = run_episode(
            &cfg,
            &d,
            Method::Masia(Radio::IDEAL),
            n as usize,
            9,
            ticks,
            0,
            0.0,
            0,
        )
        .unwrap();
        assert_eq!(same_tick.messages_received, ticks * n * (n - 1));
    }
}
