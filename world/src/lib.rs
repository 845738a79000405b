//! The world process: MPE-style physics, scenarios, formation patterns and error, rewards,
//! and the lockstep loop that drives the swarm over iceoryx2.
//!
//! Layout:
//! - [`physics`]: point-mass integration and contact forces (infallible, no I/O).
//! - [`scenario`]: the seeded generator of start positions, obstacles and target.
//! - [`formation`]: patterns for any N and the Hausdorff formation error.
//! - [`reward`]: per-agent reward terms for the MAPPO training.
//! - [`sim`]: one episode in memory (bodies, liveness, contact statistics).
//! - [`lockstep`]: the world process's loop over iceoryx2.
//! - [`leader_watch`]: whether the leader is up, from the instance's node listing.
//! - [`speakers`]: each follower id bound to the publisher and process that answer for it,
//!   and who may fly a dead id again.
//! - [`record`]: the recorded run the launcher turns into a summary and a picture.
//! - [`replay`]: headless JSON-lines replay for tests and cross-checks.
//!
//! Invariant: the world knows nothing of images, channels, neural networks or controllers;
//! it only sees accelerations come in and ground truth go out.

pub mod formation;
pub mod leader_watch;
pub mod lockstep;
pub mod physics;
pub mod record;
pub mod replay;
pub mod reward;
pub mod scenario;
pub mod sim;
pub mod speakers;

pub use lockstep::{run, WorldArgs, WorldError};
pub use record::RunRecord;
pub use scenario::Scenario;
pub use sim::Sim;
