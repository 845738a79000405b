//! The leader process: the high-altitude UAV that photographs the arena and broadcasts its
//! semantic image to the followers.
//!
//! Layout:
//! - [`render`]: the aerial camera (textured ground, roofs, shadows, follower markers).
//! - [`preprocess`]: mask extraction into the sparse semantic image (obstacles dark on white).
//! - [`scheme`]: the [`scheme::BroadcastScheme`] encoders (`raw` for now).
//! - [`broadcaster`]: the leader's loop over iceoryx2.
//!
//! Invariant: the leader never talks to a follower directly and never reads follower
//! actions; what it knows of the world is the published ground truth.

pub mod broadcaster;
pub mod preprocess;
pub mod render;
pub mod scheme;
