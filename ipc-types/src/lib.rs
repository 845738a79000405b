//! The contract every swarm process shares: wire types, service names and limits,
//! the leader's camera footprint and the swarm configuration.
//!
//! Layout:
//! - [`limits`]: the fixed sizes (followers, obstacles, image side, frame bytes) and the
//!   wire format version.
//! - [`world_state`], [`follower_action`], [`broadcast`], [`peer_message`]: one file per
//!   message on the wire.
//! - [`services`]: instance names, service names, and the one place that creates or opens
//!   every iceoryx2 service with the same limits.
//! - [`rejections`]: what a receiver refused from shared memory, counted by kind, each kind
//!   logged once.
//! - [`stamp`]: the wall-clock stamp on every message.
//! - [`footprint`]: the leader's camera footprint (pixel <-> world) and the grayscale image
//!   type that crosses from the leader's renderer to the followers' decoders.
//! - [`config`]: `config/default.toml` as typed, validated structs.
//! - [`process`]: the arguments every process takes, one log file per process, the
//!   termination flag and the exit status.
//! - [`bpg`]: BPG's container, the `digital` scheme's BPG bitstream on the link, with the
//!   bit-level tools for HEVC headers.
//! - [`image_frame`]: the images the leader encoded and a follower decoded, on the bus for
//!   the recorder.
//!
//! Invariant: nothing here knows about physics, rendering or control; it only fixes what
//! two processes must agree on.

pub mod bpg;
pub mod broadcast;
pub mod config;
pub mod digital;
pub mod follower_action;
pub mod footprint;
pub mod image_frame;
pub mod limits;
pub mod peer_message;
pub mod process;
pub mod rejections;
pub mod services;
pub mod stamp;
pub mod world_state;

pub use broadcast::{BroadcastHeader, SchemeId};
pub use config::{ConfigError, SwarmConfig};
pub use follower_action::{ActionMode, FollowerAction};
pub use footprint::{Footprint, GrayImage};
pub use limits::*;
pub use peer_message::PeerMessage;
pub use services::{Instance, IpcError, SwarmNode};
pub use world_state::WorldState;
