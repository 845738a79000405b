//! The launcher: runs a swarm as real processes and reports what happened.
//!
//! Layout:
//! - [`preflight`]: every model the run's processes will load, loaded before any starts.
//! - [`supervisor`]: spawn, watch, fault-inject, stop and reap world, leader, followers;
//!   the effective configuration written once for all of them; who failed and why.
//! - [`monitor`]: the launcher's read-only view of the world state over iceoryx2.
//! - [`report`]: the run summary.
//! - [`restart`]: when a follower whose process ended is started again (`--restart-dead`).
//! - [`trajectory`]: `trajectory.png` and its CSV.
//! - [`hosts`]: simulated hosts (network + mount namespaces) for `swarm run --hosts`.
//! - [`host`]: one real machine's share of a swarm spanning hosts (`swarm host`).
//! - [`link`]: the delaying and dropping IP link between simulated hosts.
//! - [`bench`]: the lockstep benchmark (real processes per swarm size).
//! - [`recording`]: the run's messages for Foxglove (the recorder's and `swarm export mcap`'s).
//! - [`recorder`]: the recorder process: the bus into `run.mcap` and the live server.
//!
//! The offline commands (`swarm train`, `swarm eval`, `swarm bench codec|policy`,
//! `swarm render`) live in the `lab` crate; the binary only dispatches into it.
//!
//! Invariant: only this crate uses tokio; it composes the other crates and never steps the
//! physics or decides an action itself; it holds no training or evaluation code.

pub mod bench;
pub mod host;
pub mod hosts;
pub mod link;
pub mod monitor;
pub mod preflight;
pub mod recorder;
pub mod recording;
pub mod report;
pub mod restart;
pub mod supervisor;
pub mod trajectory;
