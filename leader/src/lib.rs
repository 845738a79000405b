//! The leader process: the high-altitude UAV that photographs the arena and broadcasts its
//! semantic image to the followers.
//!
//! Layout:
//! - [`render`]: the aerial camera (textured ground, roofs, shadows, follower markers).
//! - [`preprocess`]: mask extraction into the sparse semantic image (obstacles dark on white).
//! - [`codec`]: the semantic encoder with its PPO heads, the quantiser and power
//!   normalisation (shared with training).
//! - [`digital`]: the digital schemes' transmitter (BPG or WebP source coding with a byte
//!   budget, the obstacle list, CRC + 5G NR LDPC + QAM through `phy`).
//! - [`bpg`]: the BPG source coder (x265 with bpgenc's settings, BPG's container; x265 only
//!   with the cargo feature `bpg`).
//! - [`scheme`]: the [`scheme::BroadcastScheme`] encoders (`semantic`, `raw`, `digital`,
//!   `digital-list`).
//! - [`broadcaster`]: the leader's loop over iceoryx2.
//!
//! Invariant: the leader never talks to a follower directly and never reads follower
//! actions; what it knows of the world is the published ground truth.

pub mod bpg;
pub mod broadcaster;
pub mod codec;
pub mod digital;
pub mod preprocess;
pub mod render;
pub mod scheme;
