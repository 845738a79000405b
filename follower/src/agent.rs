//! The follower process: for every world state, observe, take the newest broadcast frame
//! through this follower's own channel and decoder, extract obstacles, fuse them with local
//! sensing, and answer with an acceleration for the same tick.
//!
//! Fallback: when the newest frame is older than `broadcast.stale_ticks` ticks and
//! `broadcast.stale_ms` milliseconds (leader dead, or frames lost), obstacles come from local sensing only; the action carries
//! `ActionMode::FALLBACK` and the switch is logged both ways.
//!
//! Malformed states and frames are dropped and counted by kind (`ipc_types::rejections`:
//! each kind is logged once, the counts go into the summary line); every action carries the
//! count of rejected frames so far (`FollowerAction::rejected_frames`) for the run summary.
//!
//! With `record_images`, each reconstruction the decoder produces is appended to an image
//! log (what the follower really had, for the run's MCAP recording).

use crate::channel::Channel;
use crate::controller::ClassicalController;
use crate::delivery::Delivery;
use crate::extract::ObstacleFinder;
use crate::observation::ObstacleSource;
use crate::policy::FormationPolicy;
use crate::safety::SafetyLayer;
use crate::scheme::{FrameReceiver, FrameRejection};
use crate::sensor::{
    fuse, observe, BroadcastTracks, DecodeGate, LocalObservation, ObstacleEstimate, ObstacleMemory,
    SensorError,
};
use crate::timing::{Stage, StageClock, StageTimes};
use ipc_types::config::ChannelKind;
use ipc_types::image_log::{ImageLogError, ImageLogWriter, ImageRecord, LinkSide};
use ipc_types::rejections::Rejections;
use ipc_types::services::{follower_node_name, StateWatch, WatchError};
use ipc_types::stamp::now_ns;
use ipc_types::{
    ActionMode, FollowerAction, Footprint, Instance, IpcError, SchemeId, SwarmConfig, SwarmNode,
};
use nalgebra::Vector2;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tracing::{debug, info, info_span, warn};

/// What one follower process runs.
#[derive(Debug, Clone)]
pub struct FollowerArgs {
    /// Swarm instance.
    pub instance: Instance,
    /// Follower id.
    pub id: usize,
    /// Channel model.
    pub channel: ChannelKind,
    /// SNR of this follower's channel, dB.
    pub snr_db: f64,
    /// Seed of this follower's channel noise.
    pub channel_seed: u64,
    /// Image log to append each decoded reconstruction to (none: no recording).
    pub record_images: Option<PathBuf>,
    /// Fault injection (`follower --fault-panic-at-tick`): panic on the first state of this
    /// tick or later instead of answering it, a real crash for the tests of how the
    /// launcher reports one.
    pub panic_at_tick: Option<u64>,
}

impl FollowerArgs {
    /// Follower `id` with the configured channel (seed `channel.seed + id`).
    pub fn from_config(cfg: &SwarmConfig, instance: Instance, id: usize) -> Self {
        Self {
            instance,
            id,
            channel: cfg.channel.kind,
            snr_db: cfg.channel.snr_db,
            channel_seed: cfg.channel.seed + id as u64,
            record_images: None,
            panic_at_tick: None,
        }
    }
}

/// Why a follower stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum FollowerError {
    /// Shared-memory communication failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// No state arrived for too long: the world is gone.
    #[error(transparent)]
    WorldSilent(#[from] ipc_types::services::WorldSilent),
    /// The world declared this follower dead (it missed too many deadlines).
    #[error("the world declared follower {id} dead at tick {tick}")]
    DeclaredDead { id: usize, tick: u64 },
    /// The learned policy cannot be loaded or failed.
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// The episode has no follower with this id.
    #[error("follower id {id} is outside the episode's {n_followers} followers")]
    UnknownId { id: usize, n_followers: u32 },
    /// The obstacle detector cannot be loaded.
    #[error(transparent)]
    Detector(#[from] crate::detector::DetectorError),
    /// The broadcast scheme's model files are missing or unusable.
    #[error("broadcast scheme {scheme}: {source}")]
    Scheme {
        scheme: &'static str,
        source: crate::scheme::ReceiverError,
    },
    /// The image log asked for cannot be created.
    #[error(transparent)]
    ImageLog(#[from] ImageLogError),
}

impl FollowerError {
    /// The configuration key naming the model file behind a load error (`None`: not a model
    /// file's error).
    pub fn model_key(&self) -> Option<&'static str> {
        match self {
            Self::Scheme {
                source: crate::scheme::ReceiverError::Store(_),
                ..
            } => Some("broadcast.codec"),
            Self::Detector(_) => Some("extraction.detector"),
            Self::Policy(_) => Some("controller.policy"),
            _ => None,
        }
    }
}

/// What a follower loads before it joins the swarm: its scheme's receiver, its controller
/// and its obstacle finder. The launcher loads the same before it starts any process
/// (`launch::preflight`), so a bad weight file is one error naming it, before the run.
pub struct Models {
    receiver: FrameReceiver,
    controller: Controller,
    finder: ObstacleFinder,
}

impl Models {
    /// The models follower `id` uses under `cfg` (decoder `id mod K` of the codec).
    pub fn load(cfg: &SwarmConfig, id: usize) -> Result<Self, FollowerError> {
        let configured = SchemeId::from_name(&cfg.broadcast.scheme).unwrap_or(SchemeId::Raw);
        let receiver = FrameReceiver::new(configured, Path::new(&cfg.broadcast.codec), id, cfg)
            .map_err(|source| FollowerError::Scheme {
                scheme: configured.name(),
                source,
            })?;
        Ok(Self {
            receiver,
            controller: Controller::from_config(cfg)?,
            finder: ObstacleFinder::from_config(cfg)?,
        })
    }
}

/// What the follower did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FollowerSummary {
    /// Ticks answered.
    pub ticks: u64,
    /// Broadcast frames decoded.
    pub frames: u64,
    /// Valid frames left undecoded because the belief had settled (`DecodeGate`).
    pub skipped_frames: u64,
    /// Frames rejected (version, scheme, length, tick, decode errors).
    pub rejected_frames: u64,
    /// The same by kind (`kind: count, ...`).
    pub rejected_frame_kinds: String,
    /// Digital frames dropped on a failed syndrome or CRC (the channel's losses).
    pub dropped_frames: u64,
    /// World states rejected as malformed.
    pub rejected_states: u64,
    /// The same by kind.
    pub rejected_state_kinds: String,
    /// Ticks spent in fallback.
    pub fallback_ticks: u64,
    /// Times the follower entered fallback.
    pub fallback_entries: u64,
    /// Mean decode + extraction time per frame, microseconds.
    pub mean_decode_us: f64,
    /// Mean controller time per tick (decision + safety layer), microseconds.
    pub mean_act_us: f64,
    /// Ticks on which the safety layer changed the action.
    pub safety_changed: u64,
    /// Ticks on which it found no admissible action.
    pub safety_infeasible: u64,
    /// Sum of its corrections |a_safe - a_commanded| (m/s^2), for the mean.
    pub safety_correction_sum: f64,
    /// Largest correction (m/s^2).
    pub safety_correction_max: f64,
    /// Reconstructions appended to the image log.
    pub recorded_images: u64,
    /// The leader's frames sent while this follower listened (first id seen to last),
    /// those of them received, and those received `delivery::LATE_TICKS` or more ticks
    /// after their tick (`crate::delivery`).
    pub broadcast_sent: u64,
    pub broadcast_received: u64,
    pub broadcast_late: u64,
    /// Mean CPU time per answered tick, by stage (`crate::timing`).
    pub cpu_us: StageTimes,
}

/// The decision maker: the classical baseline or the learned policy.
enum Controller {
    Classical(ClassicalController),
    Policy {
        policy: FormationPolicy,
        source: ObstacleSource,
        shape: world::formation::Shape,
    },
}

impl Controller {
    fn from_config(cfg: &SwarmConfig) -> Result<Self, FollowerError> {
        if cfg.controller.kind == "policy" {
            let (policy, manifest, _) = crate::policy::load(Path::new(&cfg.controller.policy))?;
            let source = if cfg.controller.obstacle_source == "local" {
                ObstacleSource::Local
            } else {
                ObstacleSource::Broadcast
            };
            info!(policy = %cfg.controller.policy, kind = %manifest.kind, ?source, "learned policy loaded");
            Ok(Self::Policy {
                policy,
                source,
                shape: world::formation::Shape::of(&cfg.formation),
            })
        } else {
            Ok(Self::Classical(ClassicalController::new(cfg)))
        }
    }

    /// The acceleration and the mode bits saying who decided.
    fn act(
        &self,
        obs: &LocalObservation,
        obstacles: &[ObstacleEstimate],
        memory: &mut ObstacleMemory,
        fusion_distance: f64,
        clock: &mut StageClock,
    ) -> Result<(Vector2<f64>, u32), FollowerError> {
        let local = &obs.local_obstacles;
        match self {
            Self::Classical(c) => {
                let route = memory.route_map(local, obstacles, fusion_distance);
                clock.lap(Stage::Route);
                let a = c.act(obs, obstacles, &route);
                clock.lap(Stage::Policy);
                Ok((a, ActionMode::CLASSICAL))
            }
            Self::Policy {
                policy,
                source,
                shape,
            } => {
                let seen = match source {
                    ObstacleSource::Local => &obs.local_obstacles[..],
                    ObstacleSource::Broadcast => obstacles,
                };
                let route = memory.route_map(local, seen, fusion_distance);
                clock.lap(Stage::Route);
                let v = crate::observation::build(obs, seen, &route, *shape);
                let a = policy.act(&v)?;
                clock.lap(Stage::Policy);
                Ok((a, ActionMode::POLICY))
            }
        }
    }
}

/// The newest decoded broadcast.
struct Belief {
    tick: u64,
    received: Instant,
    obstacles: Vec<ObstacleEstimate>,
}

/// Runs follower `args.id` until the world ends the episode, the world goes silent, the
/// world declares us dead, or `stop` is raised. A write failure of the image log is logged
/// and ends the recording, not the follower.
pub fn run(
    cfg: &SwarmConfig,
    args: &FollowerArgs,
    stop: &AtomicBool,
) -> Result<FollowerSummary, FollowerError> {
    let id = args.id;
    // Loaded before joining the swarm: a bad weight file fails fast and alone.
    let Models {
        mut receiver,
        controller,
        finder,
    } = Models::load(cfg, id)?;
    let mut image_log = args
        .record_images
        .as_deref()
        .map(ImageLogWriter::create)
        .transpose()?;
    let node = SwarmNode::create(&args.instance, &follower_node_name(id))?;
    let mut states = StateWatch::new(
        node.world_state_inbox()?,
        Duration::from_millis(cfg.lockstep.startup_timeout_ms),
        Duration::from_millis(cfg.lockstep.world_timeout_ms),
    );
    let frames = node.frame_inbox()?;
    let actions = node.action_outbox()?;
    let mut channel = Channel::new(args.channel, args.snr_db, args.channel_seed);
    let footprint = Footprint::new(Vector2::zeros(), cfg.arena.half_size);
    let safety = SafetyLayer::from_config(cfg);
    info!(finder = finder.name(), "obstacle finder ready");
    info!(agent = id, instance = args.instance.as_str(), channel = ?args.channel, snr_db = args.snr_db, "follower up");

    let mut s = FollowerSummary::default();
    let mut bad_states = Rejections::new("world state");
    let mut bad_frames = Rejections::new("broadcast frame");
    let mut last: Option<(u64, FollowerAction)> = None;
    let mut belief: Option<Belief> = None;
    let mut last_frame_id: Option<u64> = None;
    let mut in_fallback = false;
    let mut memory = ObstacleMemory::default();
    let mut tracks = BroadcastTracks::default();
    let mut gate = DecodeGate::from_config(cfg, id);
    let mut delivery = Delivery::default();
    let (mut decode_time, mut act_time) = (Duration::ZERO, Duration::ZERO);
    let mut clock = StageClock::new();
    loop {
        if stop.load(Ordering::Relaxed) {
            info!(agent = id, "termination requested");
            break;
        }
        let Some(state) = states.poll().map_err(|e| match e {
            WatchError::Ipc(e) => FollowerError::Ipc(e),
            WatchError::Silent(s) => FollowerError::WorldSilent(s),
        })?
        else {
            continue;
        };
        if let Err(e) = state.validate() {
            bad_states.record(&e);
            continue;
        }
        if state.is_done() {
            info!(agent = id, tick = state.tick, "world finished the episode");
            break;
        }
        if id >= state.n_followers as usize {
            return Err(FollowerError::UnknownId {
                id,
                n_followers: state.n_followers,
            });
        }
        let tick = state.tick;
        if args.panic_at_tick.is_some_and(|t| tick >= t) {
            panic!("fault injection: follower {id} panics at tick {tick} (--fault-panic-at-tick)");
        }
        if let Some((t, action)) = last {
            if t == tick {
                // Heartbeat re-publish of a state we already answered: answer again in case
                // our action was lost (tunnels drop samples).
                actions.send(action)?;
                continue;
            }
        }
        let _span = info_span!("tick", tick, agent = id).entered();
        clock.lap(Stage::Ipc);
        let obs = match observe(cfg, &state, id) {
            Ok(o) => o,
            Err(SensorError::NotAlive { .. }) => {
                return Err(FollowerError::DeclaredDead { id, tick })
            }
            Err(e) => {
                warn!(error = %e, "cannot observe");
                continue;
            }
        };

        clock.lap(Stage::Fuse);
        // The newest broadcast frame that is new and passes every check short of decoding;
        // every frame that fails one is counted, whichever publisher sent it.
        frames.clear_wakeups()?;
        let newest = receiver.pick(
            frames
                .drain()?
                .into_iter()
                .filter(|(h, _)| last_frame_id != Some(h.frame_id)),
            tick,
            |e| {
                bad_frames.record(&e);
            },
            |h| delivery.record(h, tick),
        );
        if let Some((header, _)) = newest.as_ref().filter(|_| !gate.wants(tick)) {
            // Settled: this frame would not change the belief, but it proves the broadcast
            // alive.
            last_frame_id = Some(header.frame_id);
            if let Some(b) = belief.as_mut() {
                b.tick = header.tick;
                b.received = Instant::now();
            }
        } else if let Some((header, payload)) = newest {
            last_frame_id = Some(header.frame_id);
            let t0 = Instant::now();
            let found = receiver
                .decode(&header, &payload, tick, &mut channel, &mut clock)
                .inspect(|decoded| {
                    let Some(log) = image_log.as_mut() else {
                        return;
                    };
                    let image = decoded.to_image();
                    let record = ImageRecord::from_gray(
                        header.tick,
                        header.frame_id,
                        now_ns(),
                        LinkSide::Follower { id: id as u32 },
                        &image,
                    );
                    if let Err(e) = log.append(&record) {
                        warn!(error = %e, "image log failed; recording stops");
                        image_log = None;
                    }
                })
                .and_then(|decoded| {
                    finder
                        .find_decoded(&decoded, &footprint)
                        .map_err(|e| FrameRejection::Finder(e.to_string()))
                });
            clock.lap(Stage::Detect);
            match found {
                Ok(obstacles) => {
                    debug!(
                        frame = header.frame_id,
                        obstacles = obstacles.len(),
                        "frame decoded"
                    );
                    tracks.update(&obstacles, cfg.extraction.fusion_distance);
                    let believed = tracks.confirmed();
                    gate.decoded(tick, &believed);
                    belief = Some(Belief {
                        tick: header.tick,
                        received: Instant::now(),
                        obstacles: believed,
                    });
                    s.frames += 1;
                    decode_time += t0.elapsed();
                }
                Err(FrameRejection::Decode(e)) if e.is_drop() => {
                    // The channel lost it: keep what we believed, as for a lost frame.
                    debug!(frame = header.frame_id, error = %e, "frame dropped");
                    s.dropped_frames += 1;
                }
                Err(e) => {
                    bad_frames.record(&e);
                }
            }
        }
        let stale_after = Duration::from_millis(cfg.broadcast.stale_ms);
        let stale = belief.as_ref().is_none_or(|b| {
            tick > b.tick + cfg.broadcast.stale_ticks && b.received.elapsed() > stale_after
        });
        if stale != in_fallback {
            if stale {
                s.fallback_entries += 1;
                warn!(last_frame_tick = ?belief.as_ref().map(|b| b.tick), "fallback: broadcast stale, using local sensing only");
            } else {
                info!("broadcast back: using fused obstacles");
            }
            in_fallback = stale;
        }
        let obstacles = match (&belief, stale) {
            (Some(b), false) => fuse(
                &obs.local_obstacles,
                &b.obstacles,
                cfg.extraction.fusion_distance,
            ),
            _ => obs.local_obstacles.clone(),
        };
        clock.lap(Stage::Fuse);
        let t0 = Instant::now();
        let (a, mut mode) = controller.act(
            &obs,
            &obstacles,
            &mut memory,
            cfg.extraction.fusion_distance,
            &mut clock,
        )?;
        // Whatever decided, the action passes the safety layer before it leaves.
        let mut correction = 0.0;
        let a = match safety.filter_observed(&obs, a) {
            Ok(safe) => {
                correction = safe.correction;
                if safe.changed {
                    mode |= ActionMode::SAFETY;
                    s.safety_changed += 1;
                    s.safety_correction_sum += safe.correction;
                    s.safety_correction_max = s.safety_correction_max.max(safe.correction);
                }
                if safe.infeasible {
                    mode |= ActionMode::SAFETY_INFEASIBLE;
                    s.safety_infeasible += 1;
                    warn!(
                        correction = safe.correction,
                        "safety: no admissible action; sent the least-violating one"
                    );
                }
                safe.accel
            }
            Err(e) => {
                // Only non-finite input gets here (a controller's NaN): brake instead.
                warn!(error = %e, "safety layer refused the action; braking");
                mode |= ActionMode::SAFETY;
                s.safety_changed += 1;
                safety.brake(obs.vel)
            }
        };
        act_time += t0.elapsed();
        clock.lap(Stage::Safety);
        if stale {
            mode |= ActionMode::FALLBACK;
            s.fallback_ticks += 1;
        }
        let mut action = FollowerAction::new(id as u32, tick, [a.x, a.y], mode);
        action.n_obstacles_seen = obstacles.len() as u32;
        action.safety_correction = correction as f32;
        // Cumulative, so the world's record (and the run summary) has it even when an
        // action is lost; the kinds stay in this process's summary line.
        action.rejected_frames = u32::try_from(bad_frames.total()).unwrap_or(u32::MAX);
        action.dropped_frames = u32::try_from(s.dropped_frames).unwrap_or(u32::MAX);
        actions.send(action)?;
        last = Some((tick, action));
        s.ticks += 1;
    }
    s.mean_decode_us = decode_time.as_secs_f64() * 1e6 / s.frames.max(1) as f64;
    s.mean_act_us = act_time.as_secs_f64() * 1e6 / s.ticks.max(1) as f64;
    s.cpu_us = clock.per_tick(s.ticks);
    s.recorded_images = image_log.map_or(0, |log| log.records());
    s.skipped_frames = gate.skipped();
    s.rejected_frames = bad_frames.total();
    s.rejected_frame_kinds = bad_frames.by_kind();
    s.rejected_states = bad_states.total();
    s.rejected_state_kinds = bad_states.by_kind();
    s.broadcast_sent = delivery.sent();
    s.broadcast_received = delivery.received();
    s.broadcast_late = delivery.late();
    Ok(s)
}
