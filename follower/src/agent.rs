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
//! A follower that `recording.follower_images` names publishes each reconstruction its
//! decoder produces on `followers/image` (what it really had, for the run's recording).

use crate::channel::Channel;
use crate::controller::ClassicalController;
use crate::delivery::Delivery;
use crate::extract::ObstacleFinder;
use crate::masia::{MasiaMemory, MasiaPolicy};
use crate::observation::ObstacleSource;
use crate::peers::{Inbound, PeerLink};
use crate::policy::FormationPolicy;
use crate::safety::SafetyLayer;
use crate::scheme::{FrameReceiver, FrameRejection};
use crate::sensor::{
    fuse, observe, BroadcastTracks, DecodeGate, LocalObservation, ObstacleEstimate, ObstacleMemory,
    SensorError,
};
use crate::timing::{Stage, StageClock, StageTimes};
use ipc_types::config::ChannelKind;
use ipc_types::image_frame::{ImageFrame, LinkSide};
use ipc_types::rejections::Rejections;
use ipc_types::services::{follower_node_name, FrameInbox, StateWatch, WatchError};
use ipc_types::stamp::now_ns;
use ipc_types::{
    ActionMode, FollowerAction, Footprint, Instance, IpcError, SchemeId, SwarmConfig, SwarmNode,
    WorldState,
};
use nalgebra::Vector2;
use std::path::Path;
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
    /// A returning follower asked to fly its dead id again and the world never let it.
    #[error(
        "follower {id} asked to fly again for {waited_ms} ms and the world did not let it \
         (see the world's log for why)"
    )]
    NotAdmitted { id: usize, waited_ms: u64 },
    /// The learned policy cannot be loaded or failed.
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    /// The MASIA policy cannot be loaded or failed.
    #[error("MASIA policy: {0}")]
    MasiaPolicy(crate::policy::PolicyError),
    /// MASIA has a fixed number of message slots.
    #[error("follower {id} has no MASIA message slot: MASIA has {slots} (followers 0-{last})", last = slots - 1)]
    NoMasiaSlot { id: usize, slots: usize },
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
            Self::MasiaPolicy(_) => Some("controller.masia_policy"),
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
    /// Reconstructions published on `followers/image` (`recording.follower_images`).
    pub published_images: u64,
    /// The leader's frames sent while this follower listened (first id seen to last),
    /// those of them received, and those received `delivery::LATE_TICKS` or more ticks
    /// after their tick (`crate::delivery`).
    pub broadcast_sent: u64,
    pub broadcast_received: u64,
    pub broadcast_late: u64,
    /// Mean CPU time per answered tick, by stage (`crate::timing`).
    pub cpu_us: StageTimes,
    /// MASIA: peer messages sent, those of each sender id the aggregator used, and those
    /// refused (malformed, stale, foreign), in total and by kind.
    pub peer_messages_sent: u64,
    pub peer_messages_used: Vec<u64>,
    /// Live peers' messages the aggregator went without (lost or late).
    pub peer_messages_missed: u64,
    /// Mean wait per tick for same-tick peer messages (µs).
    pub peer_wait_us: f64,
    pub rejected_peer_messages: u64,
    pub rejected_peer_message_kinds: String,
    /// World states found by a wait that no wake-up ended (behind their wake-up, across a
    /// tunnel: `ipc_types::services::Inbox::wait`).
    pub states_without_wakeup: u64,
}

/// The decision maker: the classical baseline, the learned policy or MASIA.
enum Controller {
    Classical(ClassicalController),
    Policy {
        policy: FormationPolicy,
        source: ObstacleSource,
        shape: world::formation::Shape,
    },
    /// MASIA (MAPPO port): local sensing plus the peers' messages (`crate::masia`).
    Masia {
        policy: Box<MasiaPolicy>,
        memory: MasiaMemory,
        shape: world::formation::Shape,
    },
}

/// What a controller decided: the acceleration and the mode bits saying who decided.
struct Decision {
    accel: Vector2<f64>,
    mode: u32,
}

/// A MASIA follower's exchange with its peers this tick: its link and the state it answers.
struct PeerTurn<'a> {
    link: &'a mut PeerLink,
    state: &'a WorldState,
}

impl Controller {
    fn from_config(cfg: &SwarmConfig) -> Result<Self, FollowerError> {
        let shape = world::formation::Shape::of(&cfg.formation);
        match cfg.controller.kind.as_str() {
            "policy" => {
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
                    shape,
                })
            }
            "masia" => {
                let path = Path::new(&cfg.controller.masia_policy);
                let (policy, _, _) =
                    crate::masia::load(path).map_err(FollowerError::MasiaPolicy)?;
                info!(
                    policy = %cfg.controller.masia_policy,
                    messages = policy.timing.name(),
                    "MASIA (MAPPO port) policy loaded"
                );
                Ok(Self::Masia {
                    policy: Box::new(policy),
                    memory: MasiaMemory::new().map_err(|e| FollowerError::MasiaPolicy(e.into()))?,
                    shape,
                })
            }
            _ => Ok(Self::Classical(ClassicalController::new(cfg))),
        }
    }

    fn is_masia(&self) -> bool {
        matches!(self, Self::Masia { .. })
    }

    /// Decides; MASIA sends its message and reads the peers' through `peers` (without a
    /// link it hears nobody).
    fn act(
        &mut self,
        obs: &LocalObservation,
        obstacles: &[ObstacleEstimate],
        peers: Option<PeerTurn>,
        memory: &mut ObstacleMemory,
        fusion_distance: f64,
        clock: &mut StageClock,
    ) -> Result<Decision, FollowerError> {
        let local = &obs.local_obstacles;
        let decision = |accel, mode| Decision { accel, mode };
        match self {
            Self::Classical(c) => {
                let route = memory.route_map(local, obstacles, fusion_distance);
                clock.lap(Stage::Route);
                let a = c.act(obs, obstacles, &route);
                clock.lap(Stage::Policy);
                Ok(decision(a, ActionMode::CLASSICAL))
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
                Ok(decision(a, ActionMode::POLICY))
            }
            Self::Masia {
                policy,
                memory: recurrent,
                shape,
            } => {
                // MASIA's followers sense locally (its o_i is DecAF's observation).
                let route = memory.route_map(local, local, fusion_distance);
                clock.lap(Stage::Route);
                let v = crate::observation::build(obs, local, &route, *shape);
                let own = crate::masia::message(&v, obs.id);
                clock.lap(Stage::Policy);
                let inbound: Inbound = match peers {
                    Some(t) => t.link.exchange(t.state, &own, policy.timing)?,
                    None => [None; crate::masia::MAX_SLOTS],
                };
                clock.lap(Stage::Ipc);
                let a = policy
                    .act(recurrent, &own, &inbound)
                    .map_err(FollowerError::MasiaPolicy)?;
                clock.lap(Stage::Policy);
                Ok(decision(a, ActionMode::POLICY | ActionMode::MASIA))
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

/// The receive side of the leader's broadcast: frames in, the believed obstacles out.
struct BroadcastSide {
    receiver: FrameReceiver,
    finder: ObstacleFinder,
    frames: FrameInbox,
    channel: Channel,
    footprint: Footprint,
    /// Where this follower's reconstructions go for the recorder (`None`: it publishes
    /// none, the configuration does not name it).
    images: Option<ipc_types::services::Outbox<ImageFrame>>,
    published_images: u64,
    bad_frames: Rejections,
    belief: Option<Belief>,
    last_frame_id: Option<u64>,
    in_fallback: bool,
    tracks: BroadcastTracks,
    gate: DecodeGate,
    delivery: Delivery,
    decode_time: Duration,
    /// Whether the frames are decoded: not for MASIA, whose followers sense locally and
    /// talk (the frames are still taken off the bus and counted, so delivery is reported).
    decodes: bool,
}

impl BroadcastSide {
    /// Takes the newest new frame that passes every check short of decoding (counting every
    /// one that fails), decodes it unless the belief has settled, and updates the belief.
    fn listen(
        &mut self,
        cfg: &SwarmConfig,
        id: usize,
        tick: u64,
        s: &mut FollowerSummary,
        clock: &mut StageClock,
    ) -> Result<(), FollowerError> {
        self.frames.clear_wakeups()?;
        let (last_frame_id, bad_frames, delivery) =
            (self.last_frame_id, &mut self.bad_frames, &mut self.delivery);
        let newest = self.receiver.pick(
            self.frames
                .drain()?
                .into_iter()
                .filter(|(h, _)| last_frame_id != Some(h.frame_id)),
            tick,
            |e| {
                bad_frames.record(&e);
            },
            |h| delivery.record(h, tick),
        );
        let Some((header, payload)) = newest else {
            return Ok(());
        };
        self.last_frame_id = Some(header.frame_id);
        if !self.decodes {
            return Ok(());
        }
        if !self.gate.wants(tick) {
            // Settled: this frame would not change the belief, but it proves the broadcast
            // alive.
            if let Some(b) = self.belief.as_mut() {
                b.tick = header.tick;
                b.received = Instant::now();
            }
            return Ok(());
        }
        let t0 = Instant::now();
        let (images, published) = (&self.images, &mut self.published_images);
        let found = self
            .receiver
            .decode(&header, &payload, tick, &mut self.channel, clock)
            .inspect(|decoded| {
                if let Some(out) = images {
                    let image = ImageFrame::from_gray(
                        header.tick,
                        header.frame_id,
                        now_ns(),
                        LinkSide::Follower { id: id as u32 },
                        &decoded.to_image(),
                    );
                    // The recording's loss, never the follower's: logged, flying on.
                    match image.map(|i| out.send(i)) {
                        Some(Ok(())) => *published += 1,
                        Some(Err(e)) => warn!(error = %e, "reconstruction not published"),
                        None => {}
                    }
                }
            })
            .and_then(|decoded| {
                self.finder
                    .find_decoded(&decoded, &self.footprint)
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
                self.tracks
                    .update(&obstacles, cfg.extraction.fusion_distance);
                let believed = self.tracks.confirmed();
                self.gate.decoded(tick, &believed);
                self.belief = Some(Belief {
                    tick: header.tick,
                    received: Instant::now(),
                    obstacles: believed,
                });
                s.frames += 1;
                self.decode_time += t0.elapsed();
            }
            Err(FrameRejection::Decode(e)) if e.is_drop() => {
                // The channel lost it: keep what we believed, as for a lost frame.
                debug!(frame = header.frame_id, error = %e, "frame dropped");
                s.dropped_frames += 1;
            }
            Err(e) => {
                self.bad_frames.record(&e);
            }
        }
        Ok(())
    }

    /// The obstacles to decide on (the belief fused with local sensing, or local sensing
    /// alone when the broadcast is stale) and whether it is; logs each switch. Without
    /// decoding (MASIA, which decides on local sensing and messages) there is no belief,
    /// so none and no fallback.
    fn obstacles(
        &mut self,
        cfg: &SwarmConfig,
        obs: &LocalObservation,
        tick: u64,
        s: &mut FollowerSummary,
    ) -> (Vec<ObstacleEstimate>, bool) {
        if !self.decodes {
            return (Vec::new(), false);
        }
        let stale_after = Duration::from_millis(cfg.broadcast.stale_ms);
        let stale = self.belief.as_ref().is_none_or(|b| {
            tick > b.tick + cfg.broadcast.stale_ticks && b.received.elapsed() > stale_after
        });
        if stale != self.in_fallback {
            if stale {
                s.fallback_entries += 1;
                warn!(last_frame_tick = ?self.belief.as_ref().map(|b| b.tick), "fallback: broadcast stale, using local sensing only");
            } else {
                info!("broadcast back: using fused obstacles");
            }
            self.in_fallback = stale;
        }
        let obstacles = match (&self.belief, stale) {
            (Some(b), false) => fuse(
                &obs.local_obstacles,
                &b.obstacles,
                cfg.extraction.fusion_distance,
            ),
            _ => obs.local_obstacles.clone(),
        };
        (obstacles, stale)
    }

    /// Its counts into the summary.
    fn summarise(self, s: &mut FollowerSummary) {
        s.mean_decode_us = self.decode_time.as_secs_f64() * 1e6 / s.frames.max(1) as f64;
        s.published_images = self.published_images;
        s.skipped_frames = self.gate.skipped();
        s.rejected_frames = self.bad_frames.total();
        s.rejected_frame_kinds = self.bad_frames.by_kind();
        s.broadcast_sent = self.delivery.sent();
        s.broadcast_received = self.delivery.received();
        s.broadcast_late = self.delivery.late();
    }
}

/// Whether this process has flown its id yet. One that has not and finds its id dead is a
/// returning follower (a restarted process, a replacement vehicle): it asks the world to
/// fly again (`ActionMode::JOIN`) until the world lets it or `timeout` passes. One that
/// has flown and finds its id dead was declared dead and exits.
struct Admission {
    flown: bool,
    asking_since: Option<Instant>,
    timeout: Duration,
}

impl Admission {
    /// The request to send for the state of `tick`, in which our id is dead.
    fn request(
        &mut self,
        id: usize,
        tick: u64,
        incarnation: u32,
    ) -> Result<FollowerAction, FollowerError> {
        if self.flown {
            return Err(FollowerError::DeclaredDead { id, tick });
        }
        let since = *self.asking_since.get_or_insert_with(|| {
            info!(
                agent = id,
                tick, "follower {id} is dead in the world: asking to fly again"
            );
            Instant::now()
        });
        if since.elapsed() > self.timeout {
            return Err(FollowerError::NotAdmitted {
                id,
                waited_ms: since.elapsed().as_millis() as u64,
            });
        }
        let mut request = FollowerAction::new(id as u32, tick, [0.0, 0.0], ActionMode::JOIN);
        request.incarnation = incarnation;
        Ok(request)
    }

    /// Our id is alive in the state: we fly.
    fn flying(&mut self, id: usize, tick: u64) {
        if !self.flown && self.asking_since.is_some() {
            info!(agent = id, tick, "the world let follower {id} fly again");
        }
        self.flown = true;
    }
}

/// A random non-zero number naming this process to the world
/// (`FollowerAction::incarnation`).
fn draw_incarnation() -> u32 {
    loop {
        let x: u32 = rand::random();
        if x != 0 {
            return x;
        }
    }
}

/// The safety layer's verdict on `a`: the action to send, with the mode bits and the
/// summary's counts updated, and the size of the correction.
fn make_safe(
    safety: &SafetyLayer,
    obs: &LocalObservation,
    a: Vector2<f64>,
    mode: &mut u32,
    s: &mut FollowerSummary,
) -> (Vector2<f64>, f64) {
    match safety.filter_observed(obs, a) {
        Ok(safe) => {
            if safe.changed {
                *mode |= ActionMode::SAFETY;
                s.safety_changed += 1;
                s.safety_correction_sum += safe.correction;
                s.safety_correction_max = s.safety_correction_max.max(safe.correction);
            }
            if safe.infeasible {
                *mode |= ActionMode::SAFETY_INFEASIBLE;
                s.safety_infeasible += 1;
                warn!(
                    correction = safe.correction,
                    "safety: no admissible action; sent the least-violating one"
                );
            }
            (safe.accel, safe.correction)
        }
        Err(e) => {
            // Only non-finite input gets here (a controller's NaN): brake instead.
            warn!(error = %e, "safety layer refused the action; braking");
            *mode |= ActionMode::SAFETY;
            s.safety_changed += 1;
            (safety.brake(obs.vel), 0.0)
        }
    }
}

/// Runs follower `args.id` until the world ends the episode, the world goes silent, the
/// world declares us dead, or `stop` is raised. A write failure of the image log is logged
/// and ends the recording, not the follower. Each tick: the state, the broadcast, the
/// obstacles, the decision (with the peers' messages under MASIA), the safety layer, the
/// action.
pub fn run(
    cfg: &SwarmConfig,
    args: &FollowerArgs,
    stop: &AtomicBool,
) -> Result<FollowerSummary, FollowerError> {
    let mut flight = Flight::start(cfg, args)?;
    loop {
        if stop.load(Ordering::Relaxed) {
            info!(agent = args.id, "termination requested");
            break;
        }
        let Some(state) = flight.next_state()? else {
            continue;
        };
        if state.is_done() {
            info!(
                agent = args.id,
                tick = state.tick,
                "world finished the episode"
            );
            break;
        }
        flight.check(&state, args)?;
        if state.is_roll_call() {
            flight.ready(&state)?;
        } else if !flight.answered_again(&state)? {
            flight.answer(cfg, &state)?;
        }
    }
    Ok(flight.finish())
}

/// A follower in the air: its ports, models and what it has counted so far. The ports come
/// before the node so that they are dropped first.
struct Flight {
    id: usize,
    states: StateWatch,
    actions: ipc_types::services::Outbox<FollowerAction>,
    peers: Option<PeerLink>,
    broadcast: BroadcastSide,
    _node: SwarmNode,
    controller: Controller,
    safety: SafetyLayer,
    incarnation: u32,
    admission: Admission,
    summary: FollowerSummary,
    bad_states: Rejections,
    /// The last tick answered and the answer (sent again for a re-published state).
    last: Option<(u64, FollowerAction)>,
    memory: ObstacleMemory,
    act_time: Duration,
    clock: StageClock,
}

impl Flight {
    /// Loads the models (a bad weight file fails fast and alone, before joining the swarm),
    /// then opens the ports.
    fn start(cfg: &SwarmConfig, args: &FollowerArgs) -> Result<Self, FollowerError> {
        let id = args.id;
        let Models {
            receiver,
            controller,
            finder,
        } = Models::load(cfg, id)?;
        let node = SwarmNode::create(&args.instance, &follower_node_name(id))?;
        let states = StateWatch::new(
            node.world_state_inbox()?,
            Duration::from_millis(cfg.lockstep.startup_timeout_ms),
            Duration::from_millis(cfg.lockstep.world_timeout_ms),
        );
        let peers = if controller.is_masia() {
            if id >= crate::masia::MAX_SLOTS {
                return Err(FollowerError::NoMasiaSlot {
                    id,
                    slots: crate::masia::MAX_SLOTS,
                });
            }
            let wait = Duration::from_millis(cfg.controller.masia_peer_wait_ms);
            Some(PeerLink::open(&node, id, wait)?)
        } else {
            None
        };
        info!(finder = finder.name(), "obstacle finder ready");
        let broadcast = BroadcastSide {
            receiver,
            finder,
            frames: node.frame_inbox()?,
            channel: Channel::new(args.channel, args.snr_db, args.channel_seed),
            footprint: Footprint::new(Vector2::zeros(), cfg.arena.half_size),
            images: if cfg.recording.follower_images.contains(&id) {
                Some(node.follower_image_outbox()?)
            } else {
                None
            },
            published_images: 0,
            bad_frames: Rejections::new("broadcast frame"),
            belief: None,
            last_frame_id: None,
            in_fallback: false,
            tracks: BroadcastTracks::default(),
            gate: DecodeGate::from_config(cfg, id),
            delivery: Delivery::default(),
            decode_time: Duration::ZERO,
            decodes: !controller.is_masia(),
        };
        // Opened last: the world hears this follower's roll-call answer only once every
        // subscriber above exists.
        let actions = node.action_outbox()?;
        let incarnation = draw_incarnation();
        info!(agent = id, instance = args.instance.as_str(), channel = ?args.channel, snr_db = args.snr_db, process = format_args!("{incarnation:08x}"), "follower up");
        Ok(Self {
            id,
            states,
            actions,
            peers,
            broadcast,
            _node: node,
            controller,
            safety: SafetyLayer::from_config(cfg),
            incarnation,
            admission: Admission {
                flown: false,
                asking_since: None,
                timeout: Duration::from_millis(cfg.lockstep.startup_timeout_ms),
            },
            summary: FollowerSummary::default(),
            bad_states: Rejections::new("world state"),
            last: None,
            memory: ObstacleMemory::default(),
            act_time: Duration::ZERO,
            clock: StageClock::new(),
        })
    }

    /// The newest world state that passes validation; `None` when none came within the
    /// poll (or it was malformed: counted by kind).
    fn next_state(&mut self) -> Result<Option<WorldState>, FollowerError> {
        let state = self.states.poll().map_err(|e| match e {
            WatchError::Ipc(e) => FollowerError::Ipc(e),
            WatchError::Silent(s) => FollowerError::WorldSilent(s),
        })?;
        Ok(state.filter(|state| match state.validate() {
            Ok(()) => true,
            Err(e) => {
                self.bad_states.record(&e);
                false
            }
        }))
    }

    /// A state this follower cannot fly in is an error (its id beyond the swarm's size);
    /// the fault injection of `--fault-panic-at-tick` fires here.
    fn check(&self, state: &WorldState, args: &FollowerArgs) -> Result<(), FollowerError> {
        if self.id >= state.n_followers as usize {
            return Err(FollowerError::UnknownId {
                id: self.id,
                n_followers: state.n_followers,
            });
        }
        if args.panic_at_tick.is_some_and(|t| state.tick >= t) {
            panic!(
                "fault injection: follower {} panics at tick {} (--fault-panic-at-tick)",
                self.id, state.tick
            );
        }
        Ok(())
    }

    /// Answers the roll call: every port is open (the action outbox last). Not remembered
    /// as an answer: the first real state 0 follows.
    fn ready(&self, state: &WorldState) -> Result<(), FollowerError> {
        let mut ready =
            FollowerAction::new(self.id as u32, state.tick, [0.0, 0.0], ActionMode::READY);
        ready.incarnation = self.incarnation;
        self.actions.send(ready)?;
        Ok(())
    }

    /// A heartbeat re-publish of a state already answered: answers again in case the action
    /// was lost (tunnels drop samples). True when it did.
    fn answered_again(&self, state: &WorldState) -> Result<bool, FollowerError> {
        match self.last {
            Some((tick, action)) if tick == state.tick => {
                self.actions.send(action)?;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// Answers the state of a new tick: a request to fly again while our id is dead in the
    /// world, else observe, take the broadcast, decide, pass the safety layer and send.
    fn answer(&mut self, cfg: &SwarmConfig, state: &WorldState) -> Result<(), FollowerError> {
        let (id, tick) = (self.id, state.tick);
        let _span = info_span!("tick", tick, agent = id).entered();
        self.clock.lap(Stage::Ipc);
        let obs = match observe(cfg, state, id) {
            Ok(o) => o,
            Err(SensorError::NotAlive { .. }) => {
                let request = self.admission.request(id, tick, self.incarnation)?;
                self.actions.send(request)?;
                self.last = Some((tick, request));
                return Ok(());
            }
            Err(e) => {
                warn!(error = %e, "cannot observe");
                return Ok(());
            }
        };
        self.admission.flying(id, tick);
        self.clock.lap(Stage::Fuse);
        let s = &mut self.summary;
        self.broadcast.listen(cfg, id, tick, s, &mut self.clock)?;
        let (obstacles, stale) = self.broadcast.obstacles(cfg, &obs, tick, s);
        self.clock.lap(Stage::Fuse);
        let t0 = Instant::now();
        let turn = self.peers.as_mut().map(|link| PeerTurn { link, state });
        let Decision { accel, mut mode } = self.controller.act(
            &obs,
            &obstacles,
            turn,
            &mut self.memory,
            cfg.extraction.fusion_distance,
            &mut self.clock,
        )?;
        // Whatever decided, the action passes the safety layer before it leaves.
        let (a, correction) = make_safe(&self.safety, &obs, accel, &mut mode, s);
        self.act_time += t0.elapsed();
        self.clock.lap(Stage::Safety);
        if stale {
            mode |= ActionMode::FALLBACK;
            s.fallback_ticks += 1;
        }
        let mut action = FollowerAction::new(id as u32, tick, [a.x, a.y], mode);
        action.n_obstacles_seen = obstacles.len() as u32;
        action.safety_correction = correction as f32;
        // Cumulative, so the world's record (and the run summary) has it even when an
        // action is lost; the kinds stay in this process's summary line.
        action.rejected_frames =
            u32::try_from(self.broadcast.bad_frames.total()).unwrap_or(u32::MAX);
        action.dropped_frames = u32::try_from(s.dropped_frames).unwrap_or(u32::MAX);
        action.incarnation = self.incarnation;
        self.actions.send(action)?;
        self.last = Some((tick, action));
        s.ticks += 1;
        Ok(())
    }

    /// The summary line's numbers.
    fn finish(self) -> FollowerSummary {
        let mut s = self.summary;
        s.mean_act_us = self.act_time.as_secs_f64() * 1e6 / s.ticks.max(1) as f64;
        s.cpu_us = self.clock.per_tick(s.ticks);
        self.broadcast.summarise(&mut s);
        s.rejected_states = self.bad_states.total();
        s.states_without_wakeup = self.states.found_without_wakeup();
        s.rejected_state_kinds = self.bad_states.by_kind();
        if let Some(p) = self.peers {
            s.peer_messages_sent = p.sent();
            s.peer_messages_used = p.used();
            s.peer_messages_missed = p.missed();
            s.peer_wait_us = p.mean_wait_us();
            (s.rejected_peer_messages, s.rejected_peer_message_kinds) = p.rejected();
        }
        s
    }
}
