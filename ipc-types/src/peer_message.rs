//! What a MASIA follower tells the others each tick: its policy input (the MASIA
//! baseline's message, `follower::masia`). Every follower publishes one per tick on the
//! peer-message service and subscribes to all the others'.

use crate::limits::{FORMAT_VERSION, MAX_FOLLOWERS, PEER_MESSAGE_FEATURES};
use iceoryx2::prelude::ZeroCopySend;

/// One follower's message for the world tick `tick`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sbc::PeerMessage")]
pub struct PeerMessage {
    /// [`FORMAT_VERSION`] of the sender.
    pub format_version: u32,
    /// Sender's follower id (its message slot).
    pub id: u32,
    /// The world tick whose observation this is.
    pub tick: u64,
    /// Sender's wall clock (ns since the Unix epoch).
    pub stamp_ns: u64,
    /// The sender's policy observation (`follower::observation`'s layout).
    pub features: [f32; PEER_MESSAGE_FEATURES],
}

/// Why a received peer message is dropped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PeerMessageError {
    /// The sender speaks another wire format.
    #[error("peer message from follower {id} has format version {got}, this build speaks {FORMAT_VERSION}")]
    Version { id: u32, got: u32 },
    /// The id is outside this episode's followers, or is the receiver's own.
    #[error("peer message carries follower id {id}, which is not a peer in an episode of {n_followers} followers (receiver {receiver})")]
    Id {
        id: u32,
        n_followers: u32,
        receiver: u32,
    },
    /// A feature is NaN or infinite.
    #[error("peer message from follower {id} for tick {tick} has a non-finite feature")]
    NonFinite { id: u32, tick: u64 },
    /// Older than the tick the receiver's aggregator reads (the previous one): late.
    #[error("peer message from follower {id} is for tick {tick}; at tick {now} the aggregator reads tick {wanted}")]
    Stale {
        id: u32,
        tick: u64,
        now: u64,
        wanted: u64,
    },
    /// For a tick the world the receiver has seen has not reached.
    #[error("peer message from follower {id} is for tick {tick}, ahead of the world's tick {now}")]
    Ahead { id: u32, tick: u64, now: u64 },
}

impl crate::rejections::RejectionKind for PeerMessageError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::Id { .. } => "id",
            Self::NonFinite { .. } => "non-finite",
            Self::Stale { .. } => "stale",
            Self::Ahead { .. } => "ahead",
        }
    }
}

impl PeerMessage {
    /// A fresh message in the current wire format.
    pub fn new(id: u32, tick: u64, features: [f32; PEER_MESSAGE_FEATURES]) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            id,
            tick,
            stamp_ns: crate::stamp::now_ns(),
            features,
        }
    }

    /// Checks version, sender id (a peer of `receiver` among `n_followers`), finiteness and
    /// the tick against the receiver's world tick `now`: a message of `now - 1` is what the
    /// aggregator reads now, one of `now` (a peer quicker than the receiver) is held for the
    /// next tick; older ones are stale, newer ones ahead of the world.
    pub fn validate(
        &self,
        receiver: u32,
        n_followers: u32,
        now: u64,
    ) -> Result<(), PeerMessageError> {
        if self.format_version != FORMAT_VERSION {
            return Err(PeerMessageError::Version {
                id: self.id,
                got: self.format_version,
            });
        }
        if self.id >= n_followers || self.id as usize >= MAX_FOLLOWERS || self.id == receiver {
            return Err(PeerMessageError::Id {
                id: self.id,
                n_followers,
                receiver,
            });
        }
        if !self.features.iter().all(|f| f.is_finite()) {
            return Err(PeerMessageError::NonFinite {
                id: self.id,
                tick: self.tick,
            });
        }
        if self.tick > now {
            return Err(PeerMessageError::Ahead {
                id: self.id,
                tick: self.tick,
                now,
            });
        }
        if self.tick + 1 < now {
            return Err(PeerMessageError::Stale {
                id: self.id,
                tick: self.tick,
                now,
                wanted: now - 1,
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
        // 24 bytes of header, then the features: no implicit padding.
        assert_eq!(
            core::mem::size_of::<PeerMessage>(),
            24 + 4 * PEER_MESSAGE_FEATURES
        );
        assert_eq!(core::mem::offset_of!(PeerMessage, features), 24);
    }

    #[test]
    fn validate_names_the_problem() {
        let m = PeerMessage::new(2, 9, [0.5; PEER_MESSAGE_FEATURES]);
        assert!(m.validate(0, 4, 10).is_ok());
        // Its own id, or one outside the episode.
        assert!(matches!(
            m.validate(2, 4, 10),
            Err(PeerMessageError::Id { .. })
        ));
        assert!(matches!(
            m.validate(0, 2, 10),
            Err(PeerMessageError::Id { .. })
        ));
        // The current tick's message is held for the next; older than the previous tick is
        // stale, beyond the world's tick ahead.
        assert!(m.validate(0, 4, 9).is_ok());
        assert!(matches!(
            m.validate(0, 4, 11),
            Err(PeerMessageError::Stale { wanted: 10, .. })
        ));
        for now in [8, 0] {
            assert!(
                matches!(m.validate(0, 4, now), Err(PeerMessageError::Ahead { .. })),
                "{now}"
            );
        }
        let mut nan = m;
        nan.features[7] = f32::NAN;
        assert_eq!(
            nan.validate(0, 4, 10),
            Err(PeerMessageError::NonFinite { id: 2, tick: 9 })
        );
        let old = PeerMessage {
            format_version: 3,
            ..m
        };
        let err = old.validate(0, 4, 10).unwrap_err();
        assert!(err.to_string().contains("format version 3"), "{err}");
    }
}
