//! Offline evaluations that compose the process crates in memory.
//!
//! - [`formation`]: `swarm eval formation` (the paper's Figures 13 and 14).

pub mod codec;
pub mod detector;
pub mod formation;
