//! A MASIA follower's peer link over the `followers/message` service: it publishes its
//! message every tick and, at tick t, hands its aggregator the messages of tick t - 1 that
//! arrived (its own kept locally; a dead sender's slot masked; malformed, stale and foreign
//! messages dropped and counted like frames). Lost or late messages are simply missing:
//! the aggregator masks their slots, as in training under loss.

use crate::masia::{self, MAX_SLOTS, MESSAGE_DIM};
use crate::observation::OBS_DIM;
use ipc_types::peer_message::PeerMessage;
use ipc_types::rejections::Rejections;
use ipc_types::services::{Inbox, Outbox};
use ipc_types::{IpcError, SwarmNode, WorldState, PEER_MESSAGE_FEATURES};

// The wire carries the policy observation as it is.
const _: () = assert!(OBS_DIM == PEER_MESSAGE_FEATURES);

/// The aggregator's view of one tick: a message per slot, or none.
pub type Inbound = [Option<[f32; MESSAGE_DIM]>; MAX_SLOTS];

/// One follower's end of the peer-message service.
pub struct PeerLink {
    id: usize,
    outbox: Outbox<PeerMessage>,
    inbox: Inbox<PeerMessage>,
    /// This follower's own message of the tick it last answered.
    own_last: Option<(u64, [f32; MESSAGE_DIM])>,
    /// Per peer, its messages of the last tick and of this one (validated: no other
    /// arrives), the latter kept for the next tick.
    held: [[Option<PeerMessage>; 2]; MAX_SLOTS],
    rejected: Rejections,
    /// Messages used, per sender id (the summary's proof that every peer was heard).
    used: [u64; MAX_SLOTS],
    sent: u64,
}

impl PeerLink {
    /// Opens follower `id`'s publisher and subscriber.
    pub fn open(node: &SwarmNode, id: usize) -> Result<Self, IpcError> {
        Ok(Self {
            id,
            outbox: node.peer_message_outbox()?,
            inbox: node.peer_message_inbox()?,
            own_last: None,
            held: [[None; 2]; MAX_SLOTS],
            rejected: Rejections::new("peer message"),
            used: [0; MAX_SLOTS],
            sent: 0,
        })
    }

    /// The messages of tick `state.tick - 1` for the aggregator of tick `state.tick`: the
    /// newest valid one per live peer, and this follower's own. A peer's message of this
    /// tick (it was quicker) is kept for the next.
    pub fn inbound(&mut self, state: &WorldState) -> Result<Inbound, IpcError> {
        let now = state.tick;
        for m in self.inbox.drain()? {
            if m.id as usize == self.id && m.format_version == ipc_types::FORMAT_VERSION {
                // Our own, echoed back by the service: we keep it ourselves.
                continue;
            }
            if let Err(e) = m.validate(self.id as u32, state.n_followers, now) {
                self.rejected.record(&e);
                continue;
            }
            let slot = m.id as usize;
            if slot < MAX_SLOTS {
                // Of tick now - 1 (read now) or of tick now (read at the next tick).
                self.held[slot][(m.tick + 1 - now) as usize] = Some(m);
            }
        }
        let mut out: Inbound = [None; MAX_SLOTS];
        for (slot, held) in self.held.iter_mut().enumerate() {
            // A sender the world has declared dead is masked, whatever it still sent.
            if let Some(m) = held[0].filter(|m| m.tick + 1 == now && state.is_alive(slot)) {
                out[slot] = Some(masia::message(&m.features, slot));
                self.used[slot] += 1;
            }
            *held = [held[1], None];
        }
        if let Some((t, own)) = self.own_last {
            if t + 1 == now && self.id < MAX_SLOTS {
                out[self.id] = Some(own);
            }
        }
        Ok(out)
    }

    /// Publishes this follower's message of `tick` (before its action, so that on one host
    /// every message of a tick is out before the world can publish the next state).
    pub fn send(&mut self, tick: u64, own: &[f32; MESSAGE_DIM]) -> Result<(), IpcError> {
        let mut features = [0f32; PEER_MESSAGE_FEATURES];
        features.copy_from_slice(&own[..OBS_DIM]);
        self.outbox
            .send(PeerMessage::new(self.id as u32, tick, features))?;
        self.own_last = Some((tick, *own));
        self.sent += 1;
        Ok(())
    }

    /// Messages sent.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Messages used, per sender id (own id: 0).
    pub fn used(&self) -> Vec<u64> {
        self.used.to_vec()
    }

    /// Rejected messages, total and by kind.
    pub fn rejected(&self) -> (u64, String) {
        (self.rejected.total(), self.rejected.by_kind())
    }
}
