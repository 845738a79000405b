//! The acceleration a follower sends back for one tick.

use crate::limits::{FORMAT_VERSION, MAX_FOLLOWERS};
use iceoryx2::prelude::ZeroCopySend;

/// How the follower produced its action (bit set, carried in [`FollowerAction::mode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActionMode(pub u32);

impl ActionMode {
    /// Broadcast frames were stale or missing: obstacles came from local sensing only.
    pub const FALLBACK: u32 = 1;
    /// The classical (non-learned) controller produced the action.
    pub const CLASSICAL: u32 = 2;
    /// The learned formation policy produced the action.
    pub const POLICY: u32 = 4;
    /// The safety layer changed the controller's action.
    pub const SAFETY: u32 = 8;
    /// The safety layer found no admissible action and sent its least-violating one.
    pub const SAFETY_INFEASIBLE: u32 = 16;
    /// The policy was MASIA (MAPPO port), reading its peers' messages.
    pub const MASIA: u32 = 32;
    /// A follower process that has never flown asks to fly a dead id again (a restarted
    /// or replacement vehicle); the world admits it under its identity rules
    /// (`world::speakers`). The acceleration is not stepped with.
    pub const JOIN: u32 = 64;
    /// The answer to the world's roll call (a state flagged `STATE_FLAG_ROLL_CALL`): this
    /// process listens on every service it will use. Not an action of any tick.
    pub const READY: u32 = 128;

    /// Every flag with its name in recordings.
    pub const NAMED: [(u32, &'static str); 8] = [
        (Self::FALLBACK, "fallback"),
        (Self::CLASSICAL, "classical"),
        (Self::POLICY, "policy"),
        (Self::SAFETY, "safety"),
        (Self::SAFETY_INFEASIBLE, "safety_infeasible"),
        (Self::MASIA, "masia"),
        (Self::JOIN, "join"),
        (Self::READY, "ready"),
    ];

    /// Whether `flag` is set.
    pub fn has(self, flag: u32) -> bool {
        self.0 & flag != 0
    }

    /// The names of the set flags, lowest bit first; a bit this build does not know is
    /// named `bit<k>` (a newer peer's flag, kept visible rather than dropped).
    pub fn names(self) -> Vec<String> {
        (0..u32::BITS)
            .map(|k| 1u32 << k)
            .filter(|bit| self.0 & bit != 0)
            .map(
                |bit| match Self::NAMED.iter().find(|(flag, _)| *flag == bit) {
                    Some((_, name)) => name.to_string(),
                    None => format!("bit{}", bit.trailing_zeros()),
                },
            )
            .collect()
    }
}

/// One follower's answer to the world state of `tick`.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("sbc::FollowerAction")]
pub struct FollowerAction {
    /// [`FORMAT_VERSION`] of the sender.
    pub format_version: u32,
    /// Follower id, `0..MAX_FOLLOWERS`.
    pub id: u32,
    /// The world tick this action answers.
    pub tick: u64,
    /// Sender's wall clock (ns since the Unix epoch).
    pub stamp_ns: u64,
    /// Commanded acceleration in m/s^2 (the world clips its norm to `physics.max_accel`).
    pub accel: [f64; 2],
    /// [`ActionMode`] bits.
    pub mode: u32,
    /// Obstacles the follower currently believes in (for logs and evaluation).
    pub n_obstacles_seen: u32,
    /// How much the safety layer changed the controller's action, `|a_sent - a_commanded|`
    /// in m/s^2 (0 when it did not).
    pub safety_correction: f32,
    /// Broadcast frames this follower has refused since it started (every kind: version,
    /// scheme, length, tick, decode; see `follower::scheme::FrameRejection`), saturating at
    /// `u32::MAX`. Cumulative, so a lost action loses nothing: the world keeps the largest
    /// count each follower reported and the run summary shows it. The counts by kind stay
    /// in the follower's summary line (its log). (Format 2 had a zero `reserved` here.)
    pub rejected_frames: u32,
    /// Digital frames this follower dropped because a code block failed its syndrome or
    /// CRC (the channel's losses, not malformed input), cumulative like `rejected_frames`.
    pub dropped_frames: u32,
    /// The sending process's incarnation: a random non-zero number drawn at its start, so
    /// the world can tell a restarted follower (same id, maybe the same relaying
    /// publisher) from the process it replaces. (Format 4 had a zero `reserved` here.)
    pub incarnation: u32,
}

/// Why a received action cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActionError {
    /// The sender speaks another wire format.
    #[error(
        "action from follower {id} has format version {got}, this build speaks {FORMAT_VERSION}"
    )]
    Version { id: u32, got: u32 },
    /// The id is outside this episode's followers.
    #[error("action carries follower id {id}, but the episode has {n_followers} followers")]
    Id { id: u32, n_followers: u32 },
    /// The acceleration or the safety correction is NaN or infinite.
    #[error(
        "action from follower {id} for tick {tick} has a non-finite acceleration or safety \
         correction"
    )]
    NonFinite { id: u32, tick: u64 },
    /// Another publisher or process than the one that answers for this follower id (a
    /// process speaking for a follower it is not).
    #[error(
        "action for follower {id} (tick {tick}) from {from}, but {bound} answers for that \
         follower"
    )]
    Impostor {
        id: u32,
        tick: u64,
        from: String,
        bound: String,
    },
    /// A request to fly a dead id again that the identity rules refuse: it comes from a
    /// publisher that was there when the id died without answering for it, or from the
    /// dead process itself.
    #[error("follower {id} may not return (tick {tick}): {why}")]
    ReturnRefused { id: u32, tick: u64, why: String },
}

impl crate::rejections::RejectionKind for ActionError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::Id { .. } => "id",
            Self::NonFinite { .. } => "non-finite",
            Self::Impostor { .. } => "impostor",
            Self::ReturnRefused { .. } => "return refused",
        }
    }
}

impl FollowerAction {
    /// A fresh action in the current wire format.
    pub fn new(id: u32, tick: u64, accel: [f64; 2], mode: u32) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            id,
            tick,
            stamp_ns: crate::stamp::now_ns(),
            accel,
            mode,
            n_obstacles_seen: 0,
            safety_correction: 0.0,
            rejected_frames: 0,
            dropped_frames: 0,
            incarnation: 0,
        }
    }

    /// Checks version, id range and finiteness against an episode of `n_followers`.
    pub fn validate(&self, n_followers: u32) -> Result<(), ActionError> {
        if self.format_version != FORMAT_VERSION {
            return Err(ActionError::Version {
                id: self.id,
                got: self.format_version,
            });
        }
        if self.id >= n_followers || self.id as usize >= MAX_FOLLOWERS {
            return Err(ActionError::Id {
                id: self.id,
                n_followers,
            });
        }
        if !self.accel.iter().all(|a| a.is_finite()) || !self.safety_correction.is_finite() {
            return Err(ActionError::NonFinite {
                id: self.id,
                tick: self.tick,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_deliberate() {
        assert_eq!(core::mem::size_of::<FollowerAction>(), 64);
        // The count sits where format 2 had its zero padding word: no implicit padding.
        assert_eq!(core::mem::offset_of!(FollowerAction, rejected_frames), 52);
    }

    #[test]
    fn mode_names_decode_every_bit() {
        assert!(ActionMode(0).names().is_empty());
        let m = ActionMode(ActionMode::POLICY | ActionMode::FALLBACK | 1 << 9);
        assert_eq!(m.names(), ["fallback", "policy", "bit9"]);
        assert_eq!(ActionMode(ActionMode::CLASSICAL).names(), ["classical"]);
    }

    #[test]
    fn validate_names_the_problem() {
        let a = FollowerAction::new(3, 7, [1.0, 2.0], ActionMode::CLASSICAL);
        assert!(a.validate(4).is_ok());
        assert_eq!(
            a.validate(3),
            Err(ActionError::Id {
                id: 3,
                n_followers: 3
            })
        );
        let nan = FollowerAction::new(1, 7, [f64::NAN, 0.0], 0);
        assert_eq!(
            nan.validate(4),
            Err(ActionError::NonFinite { id: 1, tick: 7 })
        );
        let old = FollowerAction {
            format_version: 0,
            ..a
        };
        assert!(matches!(old.validate(4), Err(ActionError::Version { .. })));
    }
}
