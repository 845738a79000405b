//! Which of the leader's broadcast frames reached this follower, and how late (issue 19:
//! across hosts the tunnels add latency and may lose samples; on one host nearly every
//! frame arrives within its tick).
//!
//! The leader numbers its frames 0, 1, 2, ... (`BroadcastHeader::frame_id`), so the frames it
//! sent while this follower listened are the span from the first id seen to the last; a
//! restarted leader counts from 0 again, which starts a new span. Only frames that pass the
//! receiver's checks count (a second publisher's malformed frames are not the leader's).

use ipc_types::BroadcastHeader;
use std::collections::BTreeSet;

/// Frames received at least this many ticks after the tick they were rendered for are late:
/// a frame is rendered from state(t) and normally arrives while the follower answers t or
/// t + 1.
pub const LATE_TICKS: u64 = 2;

/// An id this far below the newest one seen is a restarted leader's, not a late frame
/// (frames are handed out publisher by publisher and may arrive a little out of order).
const RESTART_GAP: u64 = 16;

/// Per-follower delivery counts.
#[derive(Debug, Clone, Default)]
pub struct Delivery {
    /// Frame ids of the current span seen so far (dedup: a frame may be drained twice
    /// when an old sample is handed out again).
    seen: BTreeSet<u64>,
    span_first: Option<u64>,
    span_last: u64,
    /// Frames sent and received in closed spans (before a leader restart).
    closed_sent: u64,
    closed_received: u64,
    late: u64,
}

impl Delivery {
    /// Notes a frame that passed the checks, taken off the bus while answering `tick`.
    pub fn record(&mut self, header: &BroadcastHeader, tick: u64) {
        let id = header.frame_id;
        match self.span_first {
            Some(_) if id + RESTART_GAP < self.span_last => {
                // Far below the span: the leader restarted and counts from 0 again.
                self.close_span();
                self.span_first = Some(id);
                self.span_last = id;
            }
            Some(first) => {
                self.span_first = Some(first.min(id));
                self.span_last = self.span_last.max(id);
            }
            None => {
                self.span_first = Some(id);
                self.span_last = id;
            }
        }
        if self.seen.insert(id) && tick >= header.tick + LATE_TICKS {
            self.late += 1;
        }
    }

    fn close_span(&mut self) {
        self.closed_sent += self.span_sent();
        self.closed_received += self.seen.len() as u64;
        self.seen.clear();
    }

    fn span_sent(&self) -> u64 {
        self.span_first.map_or(0, |f| self.span_last - f + 1)
    }

    /// Frames the leader sent from the first this follower saw to the last (per span).
    pub fn sent(&self) -> u64 {
        self.closed_sent + self.span_sent()
    }

    /// Distinct frames received.
    pub fn received(&self) -> u64 {
        self.closed_received + self.seen.len() as u64
    }

    /// Frames received [`LATE_TICKS`] or more ticks after their tick.
    pub fn late(&self) -> u64 {
        self.late
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(frame_id: u64, tick: u64) -> BroadcastHeader {
        BroadcastHeader {
            frame_id,
            tick,
            ..BroadcastHeader::default()
        }
    }

    #[test]
    fn counts_what_arrived_of_what_was_sent_and_what_was_late() {
        let mut d = Delivery::default();
        // Frames 10..=19 sent for ticks 10..=19; 13 and 17 lost; 15 arrives at tick 18.
        for id in (10..20).filter(|i| ![13, 15, 17].contains(i)) {
            d.record(&header(id, id), id);
        }
        d.record(&header(15, 15), 18);
        d.record(&header(15, 15), 19); // handed out again: counted once
        assert_eq!((d.sent(), d.received(), d.late()), (10, 8, 1));
        // A restarted leader counts from 0: a new span, added to the first.
        for id in 0..20 {
            d.record(&header(id, 100 + id), 100 + id);
        }
        assert_eq!((d.sent(), d.received(), d.late()), (30, 28, 1));
        assert_eq!(Delivery::default().sent(), 0);
    }
}
