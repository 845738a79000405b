//! Where a follower's CPU goes, stage by stage: the process's CPU time (every thread of it,
//! so the model's pool thread counts too) charged to the stage that ran since the last lap.
//! Waiting for the bus costs no CPU, so it adds nothing to any stage; what the wait itself
//! burns (a spinning poll) shows up under `ipc`.

use nix::time::{clock_gettime, ClockId};
use serde::{Deserialize, Serialize};

/// The stages of one follower tick, in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Taking the world state and the frames off the bus, checking them, sending the action.
    Ipc,
    /// The frame's symbols through this follower's channel.
    Channel,
    /// The decoder's reconstruction.
    Decode,
    /// The obstacle finder on the reconstruction.
    Detect,
    /// The observation, the broadcast tracks and the fusion with local sensing.
    Fuse,
    /// The route around the known obstacles.
    Route,
    /// The controller (learned policy or classical) on the observation.
    Policy,
    /// The safety layer.
    Safety,
}

impl Stage {
    /// Every stage, in tick order.
    pub const ALL: [Stage; 8] = [
        Stage::Ipc,
        Stage::Channel,
        Stage::Decode,
        Stage::Detect,
        Stage::Fuse,
        Stage::Route,
        Stage::Policy,
        Stage::Safety,
    ];

    /// Its name in tables and logs.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Ipc => "ipc",
            Stage::Channel => "channel",
            Stage::Decode => "decode",
            Stage::Detect => "detect",
            Stage::Fuse => "fuse",
            Stage::Route => "route",
            Stage::Policy => "policy",
            Stage::Safety => "safety",
        }
    }
}

/// CPU seconds of this process so far (0 if the clock cannot be read: the breakdown is
/// then empty, the follower unaffected).
fn process_cpu_ns() -> u64 {
    clock_gettime(ClockId::CLOCK_PROCESS_CPUTIME_ID)
        .map(|t| t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
        .unwrap_or(0)
}

/// Accumulates CPU time per stage.
#[derive(Debug, Clone)]
pub struct StageClock {
    totals_ns: [u64; 8],
    mark_ns: u64,
    now_ns: fn() -> u64,
}

impl Default for StageClock {
    fn default() -> Self {
        Self::new()
    }
}

impl StageClock {
    /// A clock of this process's CPU time whose first lap starts now.
    pub fn new() -> Self {
        Self::with_source(process_cpu_ns)
    }

    /// A clock reading `now_ns` (nanoseconds, non-decreasing) instead.
    pub fn with_source(now_ns: fn() -> u64) -> Self {
        Self {
            totals_ns: [0; 8],
            mark_ns: now_ns(),
            now_ns,
        }
    }

    /// Charges the time since the previous lap to `stage`.
    pub fn lap(&mut self, stage: Stage) {
        let now = (self.now_ns)();
        self.totals_ns[stage as usize] += now.saturating_sub(self.mark_ns);
        self.mark_ns = now;
    }

    /// Mean CPU microseconds per tick of each stage over `ticks` ticks.
    pub fn per_tick(&self, ticks: u64) -> StageTimes {
        StageTimes::from_values(
            self.totals_ns
                .map(|ns| ns as f64 / 1e3 / ticks.max(1) as f64),
        )
    }
}

/// Mean CPU microseconds per tick, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// See [`Stage::Ipc`].
    pub ipc: f64,
    /// See [`Stage::Channel`].
    pub channel: f64,
    /// See [`Stage::Decode`].
    pub decode: f64,
    /// See [`Stage::Detect`].
    pub detect: f64,
    /// See [`Stage::Fuse`].
    pub fuse: f64,
    /// See [`Stage::Route`].
    pub route: f64,
    /// See [`Stage::Policy`].
    pub policy: f64,
    /// See [`Stage::Safety`].
    pub safety: f64,
}

impl StageTimes {
    /// From every stage's time, in [`Stage::ALL`] order.
    pub fn from_values(v: [f64; 8]) -> Self {
        let [ipc, channel, decode, detect, fuse, route, policy, safety] = v;
        Self {
            ipc,
            channel,
            decode,
            detect,
            fuse,
            route,
            policy,
            safety,
        }
    }

    /// Every stage's time, in [`Stage::ALL`] order.
    pub fn values(&self) -> [f64; 8] {
        [
            self.ipc,
            self.channel,
            self.decode,
            self.detect,
            self.fuse,
            self.route,
            self.policy,
            self.safety,
        ]
    }

    /// The sum over stages.
    pub fn total(&self) -> f64 {
        self.values().iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    static FAKE_NS: AtomicU64 = AtomicU64::new(0);
    fn fake() -> u64 {
        FAKE_NS.load(Ordering::SeqCst)
    }

    #[test]
    fn time_is_charged_to_the_stage_that_ran_since_the_last_lap() {
        FAKE_NS.store(1_000, Ordering::SeqCst);
        let mut c = StageClock::with_source(fake);
        FAKE_NS.store(3_000, Ordering::SeqCst);
        c.lap(Stage::Ipc);
        FAKE_NS.store(23_000, Ordering::SeqCst);
        c.lap(Stage::Decode);
        c.lap(Stage::Detect);
        FAKE_NS.store(27_000, Ordering::SeqCst);
        c.lap(Stage::Safety);
        FAKE_NS.store(31_000, Ordering::SeqCst);
        c.lap(Stage::Decode);
        let t = c.per_tick(2);
        assert_eq!(t.ipc, 1.0, "2 us over 2 ticks");
        assert_eq!(t.decode, 12.0, "20 + 4 us over 2 ticks");
        assert_eq!(t.detect, 0.0);
        assert_eq!(t.safety, 2.0);
        assert_eq!(t.total(), 15.0);
        assert_eq!(c.per_tick(0).total(), 30.0, "no ticks: the totals");
    }

    #[test]
    fn the_process_clock_counts_work() {
        // Other tests' threads add to the process's CPU time too, so the bound is this
        // thread's own CPU time over the same work.
        let thread_ns = || {
            let t = clock_gettime(ClockId::CLOCK_THREAD_CPUTIME_ID).unwrap();
            t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
        };
        let (p0, t0) = (process_cpu_ns(), thread_ns());
        let mut x = 0u64;
        for _ in 0..20_000_000u64 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let (thread, process) = (thread_ns() - t0, process_cpu_ns() - p0);
        assert!(thread > 1_000_000, "the loop took {thread} ns of CPU");
        assert!(
            process >= thread,
            "process {process} ns < thread {thread} ns"
        );
    }
}
