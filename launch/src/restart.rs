//! When the launcher starts a follower's process again (`--restart-dead`,
//! `launch.restart_dead`): a follower whose process ended abnormally before the episode did
//! (killed, from the launcher's fault injection or from outside; crashed; declared dead and
//! exited) is started again `launch.restart_delay_ms` after its exit, and the world lets it
//! fly its id again under its identity rules (`world::speakers`). The rule is kept apart
//! from the processes so it is tested without them.

use std::time::{Duration, Instant};

/// A restarted process that ends this soon after its start counts as one that cannot run.
const QUICK_EXIT: Duration = Duration::from_secs(2);
/// That many quick exits in a row and the follower is not started again.
const QUICK_EXITS_TO_GIVE_UP: u32 = 3;

/// A follower process the launcher started again.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct FollowerRestart {
    /// Follower id.
    pub id: usize,
    /// World tick the monitor had seen when the new process was started.
    pub tick: u64,
    /// How the process it replaces ended.
    pub previous: String,
}

/// What to do about one follower whose process is not running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Its restart is not due yet.
    Wait,
    /// Start it now.
    Restart,
    /// It ended right after each of its last starts: leave it down (said once).
    GiveUp,
    /// Given up before.
    Down,
}

#[derive(Debug, Clone)]
struct Slot {
    started: Instant,
    ended: Option<Instant>,
    quick_exits: u32,
    given_up: bool,
}

/// The restart state of each follower this launcher runs.
#[derive(Debug, Clone)]
pub struct Restarts {
    delay: Duration,
    slots: Vec<Slot>,
}

impl Restarts {
    /// `n` followers, all started at `now`.
    pub fn new(n: usize, delay: Duration, now: Instant) -> Self {
        Self {
            delay,
            slots: vec![
                Slot {
                    started: now,
                    ended: None,
                    quick_exits: 0,
                    given_up: false,
                };
                n
            ],
        }
    }

    /// Follower slot `i`'s process is not running at `now` (it ended abnormally); what to do.
    pub fn next(&mut self, i: usize, now: Instant) -> Next {
        let s = &mut self.slots[i];
        if s.given_up {
            return Next::Down;
        }
        let ended = match s.ended {
            Some(t) => t,
            None => {
                s.ended = Some(now);
                if now.duration_since(s.started) < QUICK_EXIT {
                    s.quick_exits += 1;
                } else {
                    s.quick_exits = 0;
                }
                if s.quick_exits >= QUICK_EXITS_TO_GIVE_UP {
                    s.given_up = true;
                    return Next::GiveUp;
                }
                now
            }
        };
        if now.duration_since(ended) >= self.delay {
            Next::Restart
        } else {
            Next::Wait
        }
    }

    /// Slot `i`'s new process started at `now`.
    pub fn restarted(&mut self, i: usize, now: Instant) {
        let s = &mut self.slots[i];
        s.started = now;
        s.ended = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dead_follower_restarts_after_the_delay() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut r = Restarts::new(2, ms(500), t0);
        // Killed 10 s in: due 0.5 s later, not before.
        let died = t0 + Duration::from_secs(10);
        assert_eq!(r.next(1, died), Next::Wait);
        assert_eq!(r.next(1, died + ms(499)), Next::Wait);
        assert_eq!(r.next(1, died + ms(500)), Next::Restart);
        r.restarted(1, died + ms(500));
        // The new one runs long enough: its next death starts a fresh count.
        let again = died + Duration::from_secs(30);
        assert_eq!(r.next(1, again), Next::Wait);
        assert_eq!(r.next(1, again + ms(600)), Next::Restart);
    }

    #[test]
    fn a_follower_that_exits_right_after_each_start_is_left_down() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut r = Restarts::new(1, ms(0), t0);
        let mut now = t0 + Duration::from_secs(5);
        // The first death after a long flight is no quick exit.
        assert_eq!(r.next(0, now), Next::Restart);
        for k in 0..QUICK_EXITS_TO_GIVE_UP {
            r.restarted(0, now);
            now += ms(300);
            let next = r.next(0, now);
            if k + 1 < QUICK_EXITS_TO_GIVE_UP {
                assert_eq!(next, Next::Restart, "quick exit {k}");
            } else {
                assert_eq!(next, Next::GiveUp);
            }
        }
        assert_eq!(r.next(0, now + Duration::from_secs(60)), Next::Down);
    }
}
