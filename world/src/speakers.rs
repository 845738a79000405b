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
}
