//! Ground truth published by the world once per tick (and re-published while it waits for
//! actions, as a heartbeat).

use crate::limits::{FORMAT_VERSION, MAX_FOLLOWERS, MAX_OBSTACLES};
use iceoryx2::prelude::ZeroCopySend;

/// The episode is over: every process exits after seeing this flag.
pub const STATE_FLAG_DONE: u32 = 1;
/// The roll call before the first tick: state 0 as it will be, answered by every follower
/// in mode `ActionMode::READY` once it listens on every service it uses. The world then
/// publishes state 0 unflagged, which every follower receives (a publisher reaches only
/// the subscribers that exist when it sends: without the roll call a follower that started
/// first took state 0 and sent its peer message of tick 0 before its peers could hear it).
pub const STATE_FLAG_ROLL_CALL: u32 = 2;

/// The world's ground truth at the start of tick `tick` (before the actions of that tick).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sbc::WorldState")]
pub struct WorldState {
    /// [`FORMAT_VERSION`] of the sender.
    pub format_version: u32,
    /// Followers this episode started with (ids `0..n_followers`).
    pub n_followers: u32,
    /// Lockstep tick; actions answering this state must carry the same tick.
    pub tick: u64,
    /// Sender's wall clock (ns since the Unix epoch): a heartbeat that still means something
    /// when the peer is behind a tunnel.
    pub stamp_ns: u64,
    /// Seed of the scenario, so every process can name the episode in its logs.
    pub scenario_seed: u64,
    /// Number of live followers: the size of the pattern they must form.
    pub formation_size: u32,
    /// Valid entries in `obstacles`.
    pub n_obstacles: u32,
    /// Bit set of `STATE_FLAG_*`.
    pub flags: u32,
    /// Padding kept explicit so the layout is the same on every target.
    pub reserved: u32,
    /// 1 when follower `i` is alive and observable.
    pub alive: [u8; MAX_FOLLOWERS],
    /// Follower positions in metres (world frame).
    pub pos: [[f64; 2]; MAX_FOLLOWERS],
    /// Follower velocities in m/s.
    pub vel: [[f64; 2]; MAX_FOLLOWERS],
    /// Obstacles as (x, y, radius) in metres.
    pub obstacles: [[f64; 3]; MAX_OBSTACLES],
    /// Centre of the target pattern.
    pub target: [f64; 2],
}

impl Default for WorldState {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            n_followers: 0,
            tick: 0,
            stamp_ns: 0,
            scenario_seed: 0,
            formation_size: 0,
            n_obstacles: 0,
            flags: 0,
            reserved: 0,
            alive: [0; MAX_FOLLOWERS],
            pos: [[0.0; 2]; MAX_FOLLOWERS],
            vel: [[0.0; 2]; MAX_FOLLOWERS],
            obstacles: [[0.0; 3]; MAX_OBSTACLES],
            target: [0.0; 2],
        }
    }
}

/// Why a received state cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    /// The sender speaks another wire format.
    #[error("world state has format version {got}, this build speaks {FORMAT_VERSION}")]
    Version { got: u32 },
    /// Counts exceed the fixed arrays.
    #[error(
        "world state counts out of range: n_followers {n_followers} (limit {MAX_FOLLOWERS}), \
         n_obstacles {n_obstacles} (limit {MAX_OBSTACLES})"
    )]
    Counts { n_followers: u32, n_obstacles: u32 },
    /// The alive mask holds something other than 0 or 1, or marks a follower beyond the
    /// episode's.
    #[error(
        "world state's alive mask holds {value} at index {index} (0 or 1 below n_followers \
         {n_followers}, 0 beyond)"
    )]
    AliveMask {
        index: usize,
        value: u8,
        n_followers: u32,
    },
    /// The formation size is not the number of live followers.
    #[error("world state says formation size {formation_size} but {alive} followers are alive")]
    FormationSize { formation_size: u32, alive: u32 },
    /// A position, velocity, obstacle or target is NaN or infinite.
    #[error("world state for tick {tick} holds a non-finite value in {field}")]
    NonFinite { tick: u64, field: &'static str },
    /// An obstacle with a negative radius.
    #[error("world state for tick {tick}: obstacle {index} has radius {radius} (must be >= 0)")]
    ObstacleRadius {
        tick: u64,
        index: usize,
        radius: f64,
    },
}

impl crate::rejections::RejectionKind for StateError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::Counts { .. } => "counts",
            Self::AliveMask { .. } => "alive mask",
            Self::FormationSize { .. } => "formation size",
            Self::NonFinite { field, .. } => match *field {
                "pos" => "non-finite pos",
                "vel" => "non-finite vel",
                "obstacles" => "non-finite obstacles",
                _ => "non-finite target",
            },
            Self::ObstacleRadius { .. } => "obstacle radius",
        }
    }
}

impl WorldState {
    /// Checks what a receiver must not trust blindly: version, counts, the alive mask and
    /// the formation size it implies, finiteness, obstacle radii.
    pub fn validate(&self) -> Result<(), StateError> {
        if self.format_version != FORMAT_VERSION {
            return Err(StateError::Version {
                got: self.format_version,
            });
        }
        if self.n_followers as usize > MAX_FOLLOWERS || self.n_obstacles as usize > MAX_OBSTACLES {
            return Err(StateError::Counts {
                n_followers: self.n_followers,
                n_obstacles: self.n_obstacles,
            });
        }
        let n = self.n_followers as usize;
        let allowed = |i: usize| if i < n { 1 } else { 0 };
        if let Some((index, &value)) = self
            .alive
            .iter()
            .enumerate()
            .find(|&(i, &v)| v > allowed(i))
        {
            return Err(StateError::AliveMask {
                index,
                value,
                n_followers: self.n_followers,
            });
        }
        let alive = self.alive[..n].iter().filter(|&&v| v == 1).count() as u32;
        if self.formation_size != alive {
            return Err(StateError::FormationSize {
                formation_size: self.formation_size,
                alive,
            });
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let tick = self.tick;
        if !self.pos[..n].iter().all(|p| finite(p)) {
            return Err(StateError::NonFinite { tick, field: "pos" });
        }
        if !self.vel[..n].iter().all(|p| finite(p)) {
            return Err(StateError::NonFinite { tick, field: "vel" });
        }
        let obstacles = &self.obstacles[..self.n_obstacles as usize];
        if !obstacles.iter().all(|o| finite(o)) {
            return Err(StateError::NonFinite {
                tick,
                field: "obstacles",
            });
        }
        if let Some((index, o)) = obstacles.iter().enumerate().find(|(_, o)| o[2] < 0.0) {
            return Err(StateError::ObstacleRadius {
                tick,
                index,
                radius: o[2],
            });
        }
        if !finite(&self.target) {
            return Err(StateError::NonFinite {
                tick,
                field: "target",
            });
        }
        Ok(())
    }

    /// Whether follower `id` is alive in this state.
    pub fn is_alive(&self, id: usize) -> bool {
        id < self.n_followers as usize && self.alive[id] != 0
    }

    /// Ids of the live followers, ascending.
    pub fn alive_ids(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.n_followers as usize).filter(|&i| self.alive[i] != 0)
    }

    /// Whether this is the final state of the episode.
    pub fn is_done(&self) -> bool {
        self.flags & STATE_FLAG_DONE != 0
    }

    /// Whether this is the roll call before the first tick (answered in mode `READY`, not
    /// flown).
    pub fn is_roll_call(&self) -> bool {
        self.flags & STATE_FLAG_ROLL_CALL != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_deliberate() {
        // 8 u32/u64 header words, alive mask, 2x64 f64 pairs, 16 obstacle triples, target.
        assert_eq!(
            core::mem::size_of::<WorldState>(),
            48 + 64 + 2 * 64 * 16 + 16 * 24 + 16
        );
        assert_eq!(core::mem::align_of::<WorldState>(), 8);
    }

    #[test]
    fn validate_rejects_stale_and_garbage() {
        let mut s = WorldState {
            n_followers: 2,
            formation_size: 1,
            ..Default::default()
        };
        s.alive[1] = 1;
        assert!(s.validate().is_ok());
        s.pos[1][0] = f64::NAN;
        assert_eq!(
            s.validate(),
            Err(StateError::NonFinite {
                tick: 0,
                field: "pos"
            })
        );
        s.pos[1][0] = 0.0;
        s.format_version = 0;
        assert!(matches!(s.validate(), Err(StateError::Version { got: 0 })));
        s.format_version = FORMAT_VERSION;
        s.n_obstacles = 99;
        assert!(matches!(s.validate(), Err(StateError::Counts { .. })));
        s.n_obstacles = 1;
        s.obstacles[0][2] = -0.25;
        assert!(matches!(
            s.validate(),
            Err(StateError::ObstacleRadius { index: 0, .. })
        ));
        s.obstacles[0][2] = 0.25;
        s.alive[0] = 2;
        assert_eq!(
            s.validate(),
            Err(StateError::AliveMask {
                index: 0,
                value: 2,
                n_followers: 2
            })
        );
        s.alive[0] = 0;
        s.alive[5] = 1;
        assert!(matches!(
            s.validate(),
            Err(StateError::AliveMask { index: 5, .. })
        ));
        s.alive[5] = 0;
        s.formation_size = 2;
        assert_eq!(
            s.validate(),
            Err(StateError::FormationSize {
                formation_size: 2,
                alive: 1
            })
        );
    }
}
