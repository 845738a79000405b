//! The launcher's view of the run: a read-only subscriber to the world state, on a blocking
//! thread (iceoryx2 ports are not `Send`), forwarding progress through a watch channel.

use ipc_types::rejections::Rejections;
use ipc_types::{Instance, SwarmNode};
use nalgebra::Vector2;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// What the launcher knows of the running episode.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Progress {
    /// Latest world tick seen.
    pub tick: u64,
    /// Live followers.
    pub formation_size: usize,
    /// Hausdorff error of the live followers.
    pub formation_error: f64,
    /// The world announced the end of the episode.
    pub done: bool,
    /// At least one state was seen.
    pub started: bool,
    /// Bit k: follower k is alive in the newest state (the world's view, so a restart
    /// waits until the world has declared the old process dead).
    pub alive: u64,
}

/// Starts the monitor; it ends when the episode is done or `stop` is raised, with the number
/// of states it refused as malformed.
pub fn spawn(
    instance: Instance,
    shape: world::formation::Shape,
    stop: Arc<AtomicBool>,
) -> (
    watch::Receiver<Progress>,
    tokio::task::JoinHandle<Result<u64, ipc_types::IpcError>>,
) {
    let (tx, rx) = watch::channel(Progress::default());
    let handle = tokio::task::spawn_blocking(move || {
        let node = SwarmNode::create(&instance, "monitor")?;
        let states = node.world_state_inbox()?;
        let mut bad_states = Rejections::new("world state");
        while !stop.load(Ordering::Relaxed) {
            states.wait(Duration::from_millis(50))?;
            let Some(s) = states.drain()?.into_iter().last() else {
                continue;
            };
            if let Err(e) = s.validate() {
                bad_states.record(&e);
                continue;
            }
            let live: Vec<Vector2<f64>> = s
                .alive_ids()
                .map(|i| Vector2::new(s.pos[i][0], s.pos[i][1]))
                .collect();
            let target = Vector2::new(s.target[0], s.target[1]);
            let p = Progress {
                tick: s.tick,
                formation_size: s.formation_size as usize,
                formation_error: world::formation::formation_error(&live, target, shape),
                done: s.is_done(),
                started: true,
                alive: s.alive_ids().fold(0u64, |m, i| m | 1u64 << i),
            };
            let _ = tx.send(p);
            if p.done {
                break;
            }
        }
        Ok(bad_states.total())
    });
    (rx, handle)
}
