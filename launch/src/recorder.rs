//! The recorder process (`recorder`, started by the launcher like the others): it
//! subscribes to what flows on the bus (world states, the followers' actions, the leader's
//! semantic images, the reconstructions of the followers that publish them) and follows the
//! run's log files, and logs all of it through [`crate::recording::Channels`]: into
//! `run.mcap` while the run goes (zstd chunks, the chunk finished and flushed every
//! `recording.flush_ms`, so a SIGKILL loses at most that), and with `--live` also to the
//! Foxglove WebSocket server (its own threads; a slow client loses messages, nobody waits
//! for it: the recorder only reads the bus, and the server drops a client's oldest
//! messages when its queue is full).
//!
//! It ends on SIGTERM (the launcher's, once every other process has ended, so the final
//! summaries are in), or by itself when the world has announced the end and then been
//! silent for `lockstep.world_timeout_ms`, or never appeared within
//! `lockstep.startup_timeout_ms` (the launcher was killed).

use crate::recording::export::{write_options, McapExport};
use crate::recording::logs::LogTail;
use crate::recording::{Channels, Snapshot, MCAP_FILE};
use foxglove::Context;
use ipc_types::rejections::Rejections;
use ipc_types::stamp::now_ns;
use ipc_types::{ActionMode, Instance, IpcError, SwarmConfig, SwarmNode};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// What the recorder is asked to do.
#[derive(Debug, Clone)]
pub struct RecorderArgs {
    /// Swarm instance.
    pub instance: Instance,
    /// The run directory: `run.mcap` goes here, the logs are read from `logs/`.
    pub run_dir: PathBuf,
    /// Serve live at this address (`None`: the file only).
    pub live: Option<SocketAddr>,
}

/// Why the recorder stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// Shared-memory communication failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// `run.mcap` could not be created or written.
    #[error("cannot write {path}: {source}")]
    Mcap {
        path: String,
        source: foxglove::FoxgloveError,
    },
    /// The live server could not start (the address is taken, say).
    #[error("cannot serve the run live at {addr}: {source}")]
    Live {
        addr: SocketAddr,
        source: foxglove::FoxgloveError,
    },
}

/// How often the log files are read.
const LOG_POLL: Duration = Duration::from_millis(100);
/// How long one wait for the next state lasts.
const WAIT: Duration = Duration::from_millis(20);

/// What the recorder wrote, and what it lost.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The file and its messages per topic.
    pub file: McapExport,
    /// Ticks whose state was overwritten in the recorder's subscriber buffer before it read
    /// them (it fell more than 8 states behind); every other tick is in the file once.
    pub missed_states: u64,
}

/// Records until SIGTERM (`stop`) or the end of the run; returns what it wrote.
pub fn run(
    cfg: &SwarmConfig,
    args: &RecorderArgs,
    stop: &AtomicBool,
) -> Result<Recorded, RecorderError> {
    let path = args.run_dir.join(MCAP_FILE);
    let mcap_error = |source| RecorderError::Mcap {
        path: path.display().to_string(),
        source,
    };
    let ctx = Context::new();
    let writer = ctx
        .mcap_writer_with_options(write_options())
        .create_new_buffered_file(&path)
        .map_err(mcap_error)?;
    let server = match args.live {
        Some(addr) => Some(
            ctx.websocket_server()
                .name("semanticbc-decaf swarm")
                .bind(addr.ip().to_string(), addr.port())
                .start_blocking()
                .map_err(|source| RecorderError::Live { addr, source })?,
        ),
        None => None,
    };
    if let Some(s) = &server {
        info!(
            port = s.port(),
            "serving the run live (Foxglove: Open connection, ws://<host>:{})",
            s.port()
        );
    }
    let mut channels = Channels::new(&ctx, cfg);
    let node = SwarmNode::create(&args.instance, "recorder")?;
    let states = node.world_state_inbox()?;
    let actions = node.action_inbox()?;
    let leader_images = node.leader_image_inbox()?;
    let follower_images = node.follower_image_inbox()?;
    let mut logs = LogTail::new(&args.run_dir.join("logs"));
    info!(file = %path.display(), "recorder up");

    let mut bad = Rejections::new("bus message");
    let mut last_tick: Option<u64> = None;
    // Each follower's newest answered tick: a heartbeat re-send is recorded once.
    let mut answered: Vec<Option<u64>> = vec![None; ipc_types::MAX_FOLLOWERS];
    let (mut last_flush, mut last_logs) = (Instant::now(), Instant::now());
    let started = Instant::now();
    let mut last_state: Option<Instant> = None;
    let mut done = false;
    let mut missed_states = 0u64;
    let flush_every = Duration::from_millis(cfg.recording.flush_ms);
    let silence = Duration::from_millis(cfg.lockstep.world_timeout_ms);
    let startup = Duration::from_millis(cfg.lockstep.startup_timeout_ms);
    while !stop.load(Ordering::Relaxed) {
        states.wait(WAIT)?;
        for s in states.drain()? {
            if let Err(e) = s.validate() {
                bad.record(&e);
                continue;
            }
            last_state = Some(Instant::now());
            done |= s.is_done();
            // The roll call comes before the first tick: not part of the run.
            if s.is_roll_call() {
                continue;
            }
            // The heartbeat re-publishes a tick: once in the recording.
            if last_tick == Some(s.tick) && !s.is_done() {
                continue;
            }
            // A recorder that fell more than a subscriber buffer behind (a loaded machine)
            // lost the oldest states: counted, never waited for.
            if let Some(p) = last_tick {
                missed_states += s.tick.saturating_sub(p + 1);
            }
            last_tick = Some(s.tick);
            channels.tick(&Snapshot::of_state(&s), now_ns());
        }
        for a in actions.drain()? {
            if let Err(e) = a.validate(ipc_types::MAX_FOLLOWERS as u32) {
                bad.record(&e);
                continue;
            }
            if ActionMode(a.mode).has(ActionMode::READY) {
                continue;
            }
            let seen = &mut answered[a.id as usize];
            if seen.is_some_and(|t| t >= a.tick) {
                continue;
            }
            *seen = Some(a.tick);
            channels.action(&a, now_ns());
        }
        for f in leader_images
            .drain()?
            .into_iter()
            .chain(follower_images.drain()?)
        {
            match f.validate() {
                Ok(()) => channels.image(&f, now_ns()),
                Err(e) => {
                    bad.record(&e);
                }
            }
        }
        if last_logs.elapsed() >= LOG_POLL {
            last_logs = Instant::now();
            for e in logs.poll(false) {
                channels.log(&e, now_ns());
            }
        }
        if last_flush.elapsed() >= flush_every {
            last_flush = Instant::now();
            if let Err(e) = writer.flush() {
                warn!(error = %e, "run.mcap: flush failed");
            }
        }
        // Without the launcher's SIGTERM: the world ended, or never came.
        let world_gone = match last_state {
            Some(t) => done && t.elapsed() > silence,
            None => started.elapsed() > startup,
        };
        if world_gone {
            info!(done, "the world is gone: recording ends");
            break;
        }
    }
    for e in logs.poll(true) {
        channels.log(&e, now_ns());
    }
    let topics = channels.counts();
    if let Some(s) = server {
        s.stop().wait_blocking();
    }
    writer.close().map_err(mcap_error)?;
    if bad.total() > 0 {
        info!(by_kind = %bad.by_kind(), "refused bus messages");
    }
    if missed_states > 0 {
        warn!(
            missed_states,
            "world states overwritten before the recorder read them (it fell behind)"
        );
    }
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    Ok(Recorded {
        file: McapExport {
            path,
            bytes,
            topics,
            notes: Vec::new(),
        },
        missed_states,
    })
}
