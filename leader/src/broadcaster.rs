//! The leader process: watch ground truth, photograph the arena, extract the semantic
//! image, encode and broadcast it every `broadcast.every_ticks` ticks, and publish each
//! semantic image it encoded on `leader/image` for the recorder.

use crate::preprocess::semantic_image;
use crate::render::{AerialCamera, Disc};
use crate::scheme::{encoder, BroadcastScheme};
use ipc_types::image_frame::{ImageFrame, LinkSide};
use ipc_types::rejections::Rejections;
use ipc_types::services::{StateWatch, WatchError};
use ipc_types::stamp::now_ns;
use ipc_types::{
    BroadcastHeader, Footprint, Instance, IpcError, SchemeId, SwarmConfig, SwarmNode, WorldState,
    FORMAT_VERSION,
};
use nalgebra::Vector2;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tracing::{info, info_span, warn};

/// Why the leader stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum LeaderError {
    /// Shared-memory communication failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// No state arrived for too long: the world is gone.
    #[error(transparent)]
    WorldSilent(#[from] ipc_types::services::WorldSilent),
    /// The scheme's model files are missing or unusable.
    #[error("broadcast scheme {scheme}: {source}")]
    Scheme {
        scheme: &'static str,
        source: crate::scheme::SchemeError,
    },
}

/// What the leader did.
#[derive(Debug, Clone, Default)]
pub struct LeaderSummary {
    /// Frames sent.
    pub frames: u64,
    /// Last world tick seen.
    pub last_tick: u64,
    /// Mean time to render + preprocess + encode a frame, microseconds.
    pub mean_frame_us: f64,
    /// Bytes per frame of the last frame.
    pub frame_bytes: usize,
    /// States rejected as malformed.
    pub rejected_states: u64,
    /// The same by kind (`kind: count, ...`).
    pub rejected_state_kinds: String,
    /// Frames the encoder failed on (skipped).
    pub failed_frames: u64,
    /// Semantic images published on `leader/image`.
    pub published_images: u64,
}

/// The camera over the configured arena.
pub fn camera(cfg: &SwarmConfig) -> AerialCamera {
    AerialCamera::new(
        Footprint::new(Vector2::zeros(), cfg.arena.half_size),
        cfg.broadcast.texture_seed,
    )
}

/// What the camera sees in a world state.
pub fn scene(cfg: &SwarmConfig, s: &WorldState) -> (Vec<Disc>, Vec<Disc>) {
    let obstacles = s.obstacles[..s.n_obstacles as usize]
        .iter()
        .map(|o| Disc {
            center: Vector2::new(o[0], o[1]),
            radius: o[2],
        })
        .collect();
    let followers = s
        .alive_ids()
        .map(|i| Disc {
            center: Vector2::new(s.pos[i][0], s.pos[i][1]),
            radius: cfg.physics.agent_radius,
        })
        .collect();
    (obstacles, followers)
}

/// Runs the leader until the world says the episode is done, the world goes silent, or
/// `stop` is raised. Each semantic image it encodes goes out on `leader/image` too, for the
/// recorder.
pub fn run(
    cfg: &SwarmConfig,
    instance: &Instance,
    stop: &AtomicBool,
) -> Result<LeaderSummary, LeaderError> {
    let scheme_id = SchemeId::from_name(&cfg.broadcast.scheme).unwrap_or(SchemeId::Raw);
    // Load the model before joining the swarm: a bad weight file fails fast and alone.
    let mut scheme: Box<dyn BroadcastScheme> =
        encoder(scheme_id, Path::new(&cfg.broadcast.codec), cfg).map_err(|source| {
            LeaderError::Scheme {
                scheme: scheme_id.name(),
                source,
            }
        })?;
    let node = SwarmNode::create(instance, "leader")?;
    let mut states = StateWatch::new(
        node.world_state_inbox()?,
        Duration::from_millis(cfg.lockstep.startup_timeout_ms),
        Duration::from_millis(cfg.lockstep.world_timeout_ms),
    );
    let frames = node.frame_outbox()?;
    let images = node.leader_image_outbox()?;
    let cam = camera(cfg);
    // The digital scheme's source coder is part of what was flown (BPG or WebP).
    let source = match scheme_id {
        SchemeId::Digital => crate::digital::configured_source(cfg)
            .map(|s| s.name())
            .unwrap_or("none"),
        _ => "-",
    };
    info!(
        instance = instance.as_str(),
        scheme = scheme_id.name(),
        source,
        "leader up"
    );

    let mut summary = LeaderSummary::default();
    let mut bad_states = Rejections::new("world state");
    let mut last_tick: Option<u64> = None;
    let mut frame_time = Duration::ZERO;
    loop {
        if stop.load(Ordering::Relaxed) {
            info!("termination requested");
            break;
        }
        let Some(state) = states.poll().map_err(|e| match e {
            WatchError::Ipc(e) => LeaderError::Ipc(e),
            WatchError::Silent(s) => LeaderError::WorldSilent(s),
        })?
        else {
            continue;
        };
        if let Err(e) = state.validate() {
            bad_states.record(&e);
            continue;
        }
        if state.is_done() {
            info!(tick = state.tick, "world finished the episode");
            break;
        }
        // The roll call is not a tick: frame 0 goes out with state 0 itself, when every
        // follower listens.
        if state.is_roll_call() {
            continue;
        }
        if last_tick == Some(state.tick) || state.tick % cfg.broadcast.every_ticks != 0 {
            last_tick = Some(state.tick);
            continue;
        }
        last_tick = Some(state.tick);
        let _span = info_span!("tick", tick = state.tick).entered();
        let t0 = Instant::now();
        let (obstacles, followers) = scene(cfg, &state);
        let sem = semantic_image(&cam.render(&obstacles, &followers));
        let bytes = match scheme.encode(&sem) {
            Ok(b) => b,
            Err(e) => {
                summary.failed_frames += 1;
                warn!(error = %e, "encoder failed; frame skipped");
                continue;
            }
        };
        frame_time += t0.elapsed();
        let header = BroadcastHeader {
            format_version: FORMAT_VERSION,
            scheme_id: scheme.id() as u32,
            tick: state.tick,
            frame_id: summary.frames,
            stamp_ns: now_ns(),
            len: 0,
            reserved: 0,
        };
        frames.send(header, &bytes)?;
        if let Some(image) = ImageFrame::from_gray(
            header.tick,
            header.frame_id,
            header.stamp_ns,
            LinkSide::Leader,
            &sem,
        ) {
            images.send(image)?;
            summary.published_images += 1;
        }
        summary.frames += 1;
        summary.frame_bytes = bytes.len();
        summary.last_tick = state.tick;
        if summary.frames == 1 {
            info!(bytes = bytes.len(), "first frame broadcast");
        }
    }
    summary.mean_frame_us = frame_time.as_secs_f64() * 1e6 / summary.frames.max(1) as f64;
    summary.rejected_states = bad_states.total();
    summary.rejected_state_kinds = bad_states.by_kind();
    Ok(summary)
}
