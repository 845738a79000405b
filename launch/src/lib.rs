//! The launcher: supervises the swarm's processes and hosts the offline commands.
//!
//! Layout:
//! - [`supervisor`]: spawn, watch, fault-inject, stop and reap world, leader, followers.
//! - [`monitor`]: the launcher's read-only view of the world state over iceoryx2.
//! - [`report`]: the run summary.
//! - [`plot`]: `trajectory.png` and its CSV.
//! - [`bench`]: the lockstep benchmark.
//! - [`eval`]: offline evaluations (`swarm eval formation`).
//! - [`train`]: `swarm train policy` (MAPPO teachers and distillation).
//! - [`progress`]: progress lines for long jobs.
//! - [`render`]: pictures of what the leader sees and the followers reconstruct.
//!
//! Invariant: only this crate uses tokio; it composes the other crates and never steps the
//! physics or decides an action itself.

pub mod bench;
pub mod eval;
pub mod monitor;
pub mod plot;
pub mod progress;
pub mod render;
pub mod report;
pub mod supervisor;
pub mod train;
