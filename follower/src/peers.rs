//! A MASIA follower's peer link over the `followers/message` service: it publishes its
//! message every tick and, at tick t, hands its aggregator the messages of tick t - 1 that
//! arrived (its own kept locally; a dead sender's slot masked; malformed, stale and foreign
//! messages dropped and counted like frames). Lost or late messages are simply missing:
//! the aggregator masks their slots, as in training under loss.
//!
//! A policy trained on same-tick messages gets a two-phase tick instead: the follower sends
//! its message of tick t, then waits (at most `controller.masia_peer_wait_ms`) for every
//! live peer's message of tick t before it acts.

use crate::masia::{self, MessageTiming, MAX_SLOTS, MESSAGE_DIM};
use crate::observation::OBS_DIM;
use ipc_types::peer_message::PeerMessage;
use ipc_types::rejections::Rejections;
use ipc_types::services::{Inbox, Outbox};
use ipc_types::{IpcError, SwarmNode, WorldState, PEER_MESSAGE_FEATURES};
use std::time::{Duration, Instant};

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
    /// Live peers' messages the aggregator went without (lost, or later than it read).
    missed: u64,
    /// Time spent waiting for same-tick messages.
    waited: Duration,
    /// How long a same-tick exchange waits for the live peers' messages at most.
    wait: Duration,
    sent: u64,
}

impl PeerLink {
    /// Opens follower `id`'s publisher and subscriber.
    pub fn open(node: &SwarmNode, id: usize, wait: Duration) -> Result<Self, IpcError> {
        Ok(Self {
            id,
            outbox: node.peer_message_outbox()?,
            inbox: node.peer_message_inbox()?,
            own_last: None,
            held: [[None; 2]; MAX_SLOTS],
            rejected: Rejections::new("peer message"),
            used: [0; MAX_SLOTS],
            missed: 0,
            waited: Duration::ZERO,
            wait,
            sent: 0,
        })
    }

    /// This tick's exchange: publishes `own` (this follower's message of `state.tick`) and
    /// returns what the aggregator reads under `timing`: the messages of the previous tick
    /// (at once), or those of this tick (after waiting up to the link's wait for every live
    /// peer's).
    pub fn exchange(
        &mut self,
        state: &WorldState,
        own: &[f32; MESSAGE_DIM],
        timing: MessageTiming,
    ) -> Result<Inbound, IpcError> {
        match timing {
            MessageTiming::PreviousTick => {
                let inbound = self.inbound(state)?;
                self.send(state.tick, own)?;
                Ok(inbound)
            }
            MessageTiming::SameTick => {
                self.send(state.tick, own)?;
                self.same_tick(state)
            }
        }
    }

    /// Moves the arrived messages into `held`, validated.
    fn ingest(&mut self, state: &WorldState) -> Result<(), IpcError> {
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
        Ok(())
    }

    /// The live peers (the world's word), this follower excluded.
    fn live_peers(&self, state: &WorldState) -> Vec<usize> {
        state
            .alive_ids()
            .filter(|&s| s != self.id && s < MAX_SLOTS)
            .collect()
    }

    /// The held messages of tick `of` (`state.tick - 1` or `state.tick`) from the live
    /// peers, counted; then `held` moves on a tick.
    fn take(&mut self, state: &WorldState, of: u64) -> Inbound {
        let which = (of + 1 - state.tick) as usize;
        let mut out: Inbound = [None; MAX_SLOTS];
        for slot in self.live_peers(state) {
            // A sender the world has declared dead is masked, whatever it still sent.
            match self.held[slot][which].filter(|m| m.tick == of) {
                Some(m) => {
                    out[slot] = Some(masia::message(&m.features, slot));
                    self.used[slot] += 1;
                }
                None => self.missed += 1,
            }
        }
        self.advance();
        out
    }

    /// The messages held for this tick become last tick's.
    fn advance(&mut self) {
        for held in self.held.iter_mut() {
            *held = [held[1], None];
        }
    }

    /// The messages of tick `state.tick - 1` for the aggregator of tick `state.tick`: the
    /// newest valid one per live peer, and this follower's own. A peer's message of this
    /// tick (it was quicker) is kept for the next.
    fn inbound(&mut self, state: &WorldState) -> Result<Inbound, IpcError> {
        let now = state.tick;
        self.ingest(state)?;
        if now == 0 {
            // The first tick: nobody has sent anything yet (no message is missed).
            self.advance();
            return Ok([None; MAX_SLOTS]);
        }
        let mut out = self.take(state, now - 1);
        if let Some((t, own)) = self.own_last {
            if t + 1 == now && self.id < MAX_SLOTS {
                out[self.id] = Some(own);
            }
        }
        Ok(out)
    }

    /// The messages of tick `state.tick` (this follower's own, sent already, included),
    /// after waiting up to the link's wait for every live peer's.
    fn same_tick(&mut self, state: &WorldState) -> Result<Inbound, IpcError> {
        let now = state.tick;
        let start = Instant::now();
        let live = self.live_peers(state);
        loop {
            self.ingest(state)?;
            let complete = live
                .iter()
                .all(|&s| self.held[s][1].is_some_and(|m| m.tick == now));
            let left = self.wait.saturating_sub(start.elapsed());
            if complete || left.is_zero() {
                break;
            }
            self.inbox.wait(left)?;
        }
        self.waited += start.elapsed();
        let mut out = self.take(state, now);
        if self.id < MAX_SLOTS {
            out[self.id] = self.own_last.filter(|(t, _)| *t == now).map(|(_, m)| m);
        }
        Ok(out)
    }

    /// Publishes this follower's message of `tick` (before its action, so that on one host
    /// every message of a tick is out before the world can publish the next state).
    fn send(&mut self, tick: u64, own: &[f32; MESSAGE_DIM]) -> Result<(), IpcError> {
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

    /// Live peers' messages the aggregator went without.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// Mean wait per tick for same-tick messages (µs; 0 under previous-tick timing).
    pub fn mean_wait_us(&self) -> f64 {
        self.waited.as_secs_f64() * 1e6 / self.sent.max(1) as f64
    }

    /// Rejected messages, total and by kind.
    pub fn rejected(&self) -> (u64, String) {
        (self.rejected.total(), self.rejected.by_kind())
    }
}
