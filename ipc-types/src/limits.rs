//! Fixed sizes of the wire types. Changing one changes the memory layout: bump
//! [`FORMAT_VERSION`] so that old and new processes refuse each other's frames.

/// Wire format version carried in every message; a mismatch is a stale peer. 3: the
/// follower action's last field (format 2's zero `reserved`) is its count of rejected
/// broadcast frames; 4: digital schemes (scheme ids 3, 4) and the follower action's count of
/// dropped digital frames; 5: the follower action's last word (format 4's zero `reserved`)
/// is the sender's incarnation, and its mode may ask to rejoin; 6: the roll call (a state
/// flagged `STATE_FLAG_ROLL_CALL`, answered in mode `READY`) before the first tick.
pub const FORMAT_VERSION: u32 = 6;

/// Largest swarm a world can host (followers, not counting the leader).
pub const MAX_FOLLOWERS: usize = 64;

/// Largest number of obstacles in a scenario.
pub const MAX_OBSTACLES: usize = 16;

/// Side of the leader's square aerial image in pixels.
pub const IMAGE_SIDE: usize = 64;

/// Largest broadcast payload in bytes. The raw scheme needs 64*64/8 = 512 bytes; the learned
/// schemes send far less. Room is left for schemes that send more (e.g. f32 symbols).
pub const MAX_BROADCAST_BYTES: usize = 64 * 1024;

/// Extra ports and nodes every service admits beyond the swarm's own: on each host the
/// zenoh tunnel's and its backend's (which delivers remote samples and events with ports of
/// its own, see ARCHITECTURE.md, "Spanning hosts"), plus the launcher's monitor.
pub const SPARE_PORTS: usize = 4;

/// Features of a MASIA peer message: the follower policy's observation length (the
/// follower crate checks its `OBS_DIM` against this at compile time).
pub const PEER_MESSAGE_FEATURES: usize = 68;
