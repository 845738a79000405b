//! Who may speak for a follower: each follower id is bound to the publisher and the process
//! (its incarnation) that first answered for it, and actions for that id from anyone else
//! are refused. A dead id may be flown again by a new process (a restarted or replacement
//! vehicle) under the rules of [`Speakers::admit`].
//!
//! The publisher id comes from iceoryx2's sample header (the sender's port, not something
//! a sender writes), so a process that publishes actions with another follower's id is an
//! impostor the world ignores. Across hosts every remote follower speaks through host 0's
//! tunnel publisher, so there the incarnation (drawn by the follower at its start, written
//! by the sender) is what tells a restarted process from the one it replaces. Generic over
//! the publisher type so the rules are tested without shared memory.

use ipc_types::follower_action::ActionError;
use std::fmt::Display;

/// One process answering for an id: the publisher its actions arrive through, and its
/// incarnation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Speaker<O> {
    /// The publisher (the follower's own, or a tunnel's that relays it).
    pub origin: O,
    /// The sending process's incarnation.
    pub incarnation: u32,
}

impl<O: Display> Display for Speaker<O> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "publisher {} (process {:08x})",
            self.origin, self.incarnation
        )
    }
}

#[derive(Debug, Clone)]
enum Seat<O> {
    /// Nobody answered yet, or the bound publisher is gone (`process`: the incarnation
    /// that answered through it, the only one that may bind again while the id lives).
    Free { process: Option<u32> },
    /// Answered for by this speaker.
    Bound(Speaker<O>),
    /// Declared dead: `last` spoke for it, `present` were the action service's publishers
    /// at that moment.
    Dead {
        last: Option<Speaker<O>>,
        present: Vec<O>,
    },
}

/// What an action's sender is to the id it names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It answers for the live id.
    Speaks,
    /// A new process may fly the dead id again; [`Speakers::returned`] binds it once the
    /// world lets it fly.
    MayReturn,
    /// The dead process itself, late: ignored (it exits when it sees itself dead).
    Late,
}

/// The speaker bound to each follower id.
#[derive(Debug, Clone)]
pub struct Speakers<O> {
    seats: Vec<Seat<O>>,
}

impl<O: Copy + Eq + Display> Speakers<O> {
    /// No follower of `n` bound yet.
    pub fn new(n: usize) -> Self {
        Self {
            seats: vec![Seat::Free { process: None }; n],
        }
    }

    /// Judges an action for `id` (of `tick`) from `origin`, sent by process `incarnation`.
    /// `id` must be in range (validated before).
    ///
    /// A live id is bound to its first speaker; a free one binds the next (after its
    /// publisher is gone, only the same process: a restarted tunnel relays the same
    /// followers). A dead id may be flown again by a process that is not the dead one,
    /// through a publisher that is new since the death or the one that relayed the dead
    /// process (a tunnel): a publisher that was there and answered for somebody else (an
    /// impostor) never may.
    pub fn admit(
        &mut self,
        id: usize,
        tick: u64,
        origin: O,
        incarnation: u32,
    ) -> Result<Verdict, ActionError> {
        let from = Speaker {
            origin,
            incarnation,
        };
        match &self.seats[id] {
            Seat::Free { process } if process.is_none_or(|p| p == incarnation) => {
                self.seats[id] = Seat::Bound(from);
                Ok(Verdict::Speaks)
            }
            Seat::Free { process } => Err(ActionError::Impostor {
                id: id as u32,
                tick,
                from: from.to_string(),
                bound: format!(
                    "process {:08x} (its publisher is gone)",
                    process.unwrap_or_default()
                ),
            }),
            Seat::Bound(b) if *b == from => Ok(Verdict::Speaks),
            Seat::Bound(b) => Err(ActionError::Impostor {
                id: id as u32,
                tick,
                from: from.to_string(),
                bound: b.to_string(),
            }),
            Seat::Dead { last, .. } if last.is_some_and(|l| l.incarnation == incarnation) => {
                Ok(Verdict::Late)
            }
            Seat::Dead { last, present }
                if present.contains(&origin) && last.is_none_or(|l| l.origin != origin) =>
            {
                Err(ActionError::ReturnRefused {
                    id: id as u32,
                    tick,
                    why: format!(
                        "{from} was on the action service when it died and did not answer \
                         for it"
                    ),
                })
            }
            Seat::Dead { .. } => Ok(Verdict::MayReturn),
        }
    }

    /// Binds a returned id to the speaker [`Self::admit`] judged [`Verdict::MayReturn`].
    pub fn returned(&mut self, id: usize, origin: O, incarnation: u32) {
        self.seats[id] = Seat::Bound(Speaker {
            origin,
            incarnation,
        });
    }

    /// Records that `id` was declared dead while `present` were the action service's
    /// publishers.
    pub fn died(&mut self, id: usize, present: Vec<O>) {
        let last = match &self.seats[id] {
            Seat::Bound(b) => Some(*b),
            _ => None,
        };
        self.seats[id] = Seat::Dead { last, present };
    }

    /// Frees the live ids bound to a publisher that no longer exists (`exists` says which
    /// do): the same process may bind them again through the next publisher. This is how a
    /// restart of host 0's tunnel (a new publisher for every remote follower) is survived;
    /// an impostor gains nothing while the bound publisher lives. Returns the freed ids.
    pub fn release_gone(&mut self, exists: impl Fn(&O) -> bool) -> Vec<usize> {
        let mut freed = Vec::new();
        for (id, seat) in self.seats.iter_mut().enumerate() {
            if let Seat::Bound(b) = seat {
                if !exists(&b.origin) {
                    *seat = Seat::Free {
                        process: Some(b.incarnation),
                    };
                    freed.push(id);
                }
            }
        }
        freed
    }

    /// The speaker bound to `id`, if any.
    pub fn bound(&self, id: usize) -> Option<Speaker<O>> {
        match &self.seats[id] {
            Seat::Bound(b) => Some(*b),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn speaker(origin: u32, incarnation: u32) -> Option<Speaker<u32>> {
        Some(Speaker {
            origin,
            incarnation,
        })
    }

    #[test]
    fn the_first_publisher_binds_and_any_other_is_refused() {
        let mut s = Speakers::<u32>::new(3);
        assert_eq!(s.admit(1, 0, 7, 70), Ok(Verdict::Speaks));
        assert_eq!(s.admit(1, 1, 7, 70), Ok(Verdict::Speaks));
        let e = s.admit(1, 2, 9, 90).unwrap_err();
        assert!(matches!(e, ActionError::Impostor { id: 1, tick: 2, .. }));
        assert!(
            e.to_string().contains("publisher 9") && e.to_string().contains("publisher 7"),
            "{e}"
        );
        // Another process through the bound publisher (behind the same tunnel) is refused.
        assert!(s.admit(1, 2, 7, 71).is_err());
        // The bound one still speaks; other ids bind on their own.
        assert_eq!(s.admit(1, 3, 7, 70), Ok(Verdict::Speaks));
        assert_eq!(s.admit(2, 3, 9, 90), Ok(Verdict::Speaks));
        assert_eq!(s.bound(0), None);
        assert_eq!(s.bound(2), speaker(9, 90));
    }

    #[test]
    fn a_gone_publishers_ids_are_freed_for_the_same_processes_only() {
        let mut s = Speakers::<u32>::new(4);
        for id in 0..3 {
            let origin = if id == 2 { 5 } else { 7 };
            s.admit(id, 0, origin, 10 + id as u32).unwrap();
        }
        // Publisher 7 (say, host 0's tunnel) is gone; 5 still exists.
        assert_eq!(s.release_gone(|o| *o != 7), vec![0, 1]);
        assert_eq!(s.bound(2), speaker(5, 12));
        // The new tunnel (8) relays the same processes: they bind again; anyone else not.
        assert!(s.admit(0, 1, 8, 10).is_ok() && s.admit(1, 1, 8, 11).is_ok());
        assert!(s.admit(2, 1, 8, 12).is_err(), "5 still exists");
        assert!(
            s.admit(0, 2, 7, 10).is_err(),
            "the old one does not come back"
        );
        s.release_gone(|o| *o != 8);
        assert!(
            s.admit(0, 3, 9, 99).is_err(),
            "another process may not take a live id"
        );
        assert!(s.release_gone(|_| true).is_empty());
    }

    #[test]
    fn a_dead_id_returns_only_with_a_new_process_and_never_through_an_impostor() {
        let mut s = Speakers::<u32>::new(3);
        s.admit(1, 0, 7, 70).unwrap();
        // An impostor (publisher 9) is refused while 1 lives.
        assert!(s.admit(1, 5, 9, 90).is_err());
        // 1 dies while 7 and 9 are on the service.
        s.died(1, vec![7, 9]);
        assert_eq!(s.bound(1), None);
        // Its own late actions are ignored, the impostor still refused, naming why.
        assert_eq!(s.admit(1, 6, 7, 70), Ok(Verdict::Late));
        let e = s.admit(1, 6, 9, 90).unwrap_err();
        assert!(matches!(e, ActionError::ReturnRefused { id: 1, .. }), "{e}");
        assert!(e.to_string().contains("did not answer for it"), "{e}");
        assert!(
            s.admit(1, 6, 9, 91).is_err(),
            "a new incarnation changes nothing"
        );
        // A restarted process on a new publisher may return; it is bound once it flies.
        assert_eq!(s.admit(1, 7, 11, 110), Ok(Verdict::MayReturn));
        s.returned(1, 11, 110);
        assert_eq!(s.bound(1), speaker(11, 110));
        assert!(s.admit(1, 8, 9, 90).is_err());
        assert!(s.admit(1, 8, 12, 120).is_err(), "the id lives again: bound");
    }

    #[test]
    fn a_remote_follower_returns_through_the_tunnel_that_relayed_it() {
        // Followers 0 and 2 speak through host 0's tunnel (publisher 7).
        let mut s = Speakers::<u32>::new(3);
        s.admit(0, 0, 7, 10).unwrap();
        s.admit(2, 0, 7, 12).unwrap();
        s.died(0, vec![7]);
        // Its restarted process comes through the same tunnel with a new incarnation.
        assert_eq!(s.admit(0, 40, 7, 20), Ok(Verdict::MayReturn));
        assert_eq!(s.admit(0, 40, 7, 10), Ok(Verdict::Late));
        s.returned(0, 7, 20);
        assert_eq!(s.admit(0, 41, 7, 20), Ok(Verdict::Speaks));
        assert!(
            s.admit(0, 41, 7, 10).is_err(),
            "the old process is gone for good"
        );
    }
}
