//! Who may speak for a follower: each follower id is bound to the publisher that first
//! answered for it, and actions for that id from any other publisher are refused.
//!
//! The publisher id comes from iceoryx2's sample header (the sender's port, not something
//! a sender writes), so a process that publishes actions with another follower's id is an
//! impostor the world ignores. Generic over the id type so the rule is tested without
//! shared memory.

use ipc_types::follower_action::ActionError;
use std::fmt::Display;

/// The publisher bound to each follower id.
#[derive(Debug, Clone)]
pub struct Speakers<O> {
    bound: Vec<Option<O>>,
}

impl<O: Copy + Eq + Display> Speakers<O> {
    /// No follower of `n` bound yet.
    pub fn new(n: usize) -> Self {
        Self {
            bound: vec![None; n],
        }
    }

    /// Accepts an action for `id` (of `tick`) from `origin` if `origin` answers for `id`,
    /// binding it if nobody does yet. `id` must be in range (validated before).
    pub fn admit(&mut self, id: usize, tick: u64, origin: O) -> Result<(), ActionError> {
        match self.bound[id] {
            None => {
                self.bound[id] = Some(origin);
                Ok(())
            }
            Some(b) if b == origin => Ok(()),
            Some(b) => Err(ActionError::Impostor {
                id: id as u32,
                tick,
                from: origin.to_string(),
                bound: b.to_string(),
            }),
        }
    }

    /// Frees the ids bound to a publisher that no longer exists (`exists` says which do):
    /// the next publisher to answer for them binds them. This is how a restart of host 0's
    /// tunnel (a new publisher for every remote follower) is survived; an impostor gains
    /// nothing while the bound publisher lives. Returns the freed ids.
    pub fn release_gone(&mut self, exists: impl Fn(&O) -> bool) -> Vec<usize> {
        let mut freed = Vec::new();
        for (id, b) in self.bound.iter_mut().enumerate() {
            if b.as_ref().is_some_and(|o| !exists(o)) {
                *b = None;
                freed.push(id);
            }
        }
        freed
    }

    /// The publisher bound to `id`, if any.
    pub fn bound(&self, id: usize) -> Option<O> {
        self.bound[id]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_publisher_binds_and_any_other_is_refused() {
        let mut s = Speakers::<u32>::new(3);
        assert!(s.admit(1, 0, 7).is_ok());
        assert!(s.admit(1, 1, 7).is_ok());
        let e = s.admit(1, 2, 9).unwrap_err();
        assert!(matches!(e, ActionError::Impostor { id: 1, tick: 2, .. }));
        assert!(
            e.to_string().contains("publisher 9") && e.to_string().contains("7"),
            "{e}"
        );
        // The bound one still speaks; other ids bind on their own.
        assert!(s.admit(1, 3, 7).is_ok());
        assert!(s.admit(2, 3, 9).is_ok());
        assert_eq!(s.bound(0), None);
        assert_eq!(s.bound(2), Some(9));
    }

    #[test]
    fn a_gone_publishers_ids_are_freed_for_the_next_one_only() {
        let mut s = Speakers::<u32>::new(4);
        for id in 0..3 {
            s.admit(id, 0, if id == 2 { 5 } else { 7 }).unwrap();
        }
        // Publisher 7 (say, host 0's tunnel) is gone; 5 still exists.
        assert_eq!(s.release_gone(|o| *o != 7), vec![0, 1]);
        assert_eq!(s.bound(2), Some(5));
        // The new tunnel (8) binds 0 and 1; the bound 5 keeps 2 against it.
        assert!(s.admit(0, 1, 8).is_ok() && s.admit(1, 1, 8).is_ok());
        assert!(s.admit(2, 1, 8).is_err());
        assert!(s.admit(0, 2, 7).is_err(), "the old one does not come back");
        assert!(s.release_gone(|_| true).is_empty());
    }
}
