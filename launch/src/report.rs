//! The run's summary: what `swarm run` prints and writes to `summary.json`.
//!
//! Every death comes from the world's record (the one place that knows when a follower
//! stopped counting); who caused it comes from the launcher (which processes it signalled,
//! and how each ended). A death the launcher did not cause is *unexpected*, whatever the
//! formations did, and [`RunReport::exit_code`] says so. A process that failed (exited
//! with an error or crashed) is listed first, with its error line, and the result names
//! the first such failure as the cause; a run that never started flying gets the short
//! [`StartupReport`] instead.

use crate::restart::FollowerRestart;
use crate::supervisor::{
    HostKillPlan, KillEvent, LauncherSignal, ProcessEnd, ProcessFailure, Role, SwarmOutcome,
};
use ipc_types::ActionMode;
use serde::Serialize;
use std::os::unix::process::ExitStatusExt;
use world::record::{DeathReason, LeaderChange, Phase, RunRecord};

/// The exit codes of `swarm run` (also in its `--help` and ARCHITECTURE.md).
pub mod exit_code {
    /// Every formation after every death was reached and nobody died unexpectedly.
    pub const OK: u8 = 0;
    /// The swarm could not be run or left no record (bad value, missing binary, the world
    /// failed); the error is printed.
    pub const ERROR: u8 = 1;
    /// The command line could not be parsed (clap's code).
    pub const USAGE: u8 = 2;
    /// A formation was not reached (or the world exited non-zero), and every death was the
    /// launcher's.
    pub const FORMATION_MISSED: u8 = 3;
    /// Every formation was reached, but a follower or the leader died without the launcher
    /// causing it (killed from outside, crashed, hung).
    pub const UNEXPECTED_DEATH: u8 = 4;
    /// Both: a formation was missed and someone died unexpectedly.
    pub const FORMATION_MISSED_AND_UNEXPECTED_DEATH: u8 = 5;
    /// A process failed during start-up (before the world's first step): the summary names
    /// it and its error; the launcher stopped the others.
    pub const STARTUP_FAILED: u8 = 6;
    /// Ctrl-C or SIGTERM stopped the run (the shell's convention, 128 + SIGINT).
    pub const INTERRUPTED: u8 = 130;
}

/// The help text that lists the exit codes.
pub const EXIT_CODES_HELP: &str = "Exit codes:
  0    every formation after every death was reached; nobody died unexpectedly
  1    the swarm could not be run or left no record (the error is printed)
  2    the command line could not be parsed
  3    a formation was not reached (or the world failed); every death was the launcher's
  4    every formation was reached, but a follower or the leader died unexpectedly
       (killed from outside the launcher, crashed, or hung)
  5    a formation was not reached, and someone died unexpectedly
  6    a process failed at start-up (the summary names it and its error line);
       the launcher stopped the rest before the swarm flew
  130  interrupted (Ctrl-C or SIGTERM)
A process that fails (exits with an error or crashes) is listed first in the summary with
the last `error:` line of its log, and the result line names the first failure as the
cause. A model file the configuration names that does not load stops the launch before
anything starts (exit 1, naming the file and the configuration key).";

/// Who caused a death.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DeathCause {
    /// The launcher: its fault injection, or its forwarding of Ctrl-C.
    Launcher,
    /// Not the launcher: killed from outside, crashed, or hung.
    Unexpected,
}

/// What reached one follower of the leader's broadcast.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BroadcastDelivery {
    /// Follower id.
    pub id: usize,
    /// Frames the leader sent while it listened (its first frame id seen to its last).
    pub sent: u64,
    /// Of those, received (distinct, passing the checks).
    pub received: u64,
    /// Received two or more ticks after the tick they were rendered for.
    pub late: u64,
}

/// Reads each follower's delivery counts from its exit summary; followers without one
/// (killed, crashed) are left out.
pub fn read_delivery(run_dir: &std::path::Path, followers: usize) -> Vec<BroadcastDelivery> {
    (0..followers)
        .filter_map(|id| {
            let path = crate::supervisor::follower_summary_path(run_dir, id);
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
            Some(BroadcastDelivery {
                id,
                sent: v["broadcast_sent"].as_u64()?,
                received: v["broadcast_received"].as_u64()?,
                late: v["broadcast_late"].as_u64()?,
            })
        })
        .collect()
}

/// A follower the world declared dead.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FollowerDeath {
    /// Follower id.
    pub id: usize,
    /// First tick at which it no longer counted.
    pub tick: u64,
    /// How the world knew: `node dead` (its process is gone) or `missed <k> deadlines`.
    pub reason: String,
    /// Who caused it.
    pub cause: DeathCause,
    /// How its process ended, as the launcher saw it.
    pub process: String,
    /// Live followers after it (and after every other death of the same tick).
    pub formation_size_after: usize,
    /// Ticks from the death until the survivors formed their pattern; `None`: not re-formed
    /// (before the next death or the end of the run).
    pub ticks_to_reform: Option<u64>,
}

/// A follower that flew again: a new process for a dead id, admitted by the world.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FollowerReturn {
    /// Follower id.
    pub id: usize,
    /// First tick at which it counted again.
    pub tick: u64,
    /// The new process's incarnation, as its log and the world's name it.
    pub process: String,
    /// Where it took off (m).
    pub at: [f64; 2],
    /// The tick the launcher restarted it at (`None`: somebody else started it).
    pub restarted_at_tick: Option<u64>,
    /// Live followers after it (and after every other return of the same tick).
    pub formation_size_after: usize,
    /// Ticks from the return until the swarm formed the pattern for the new size; `None`:
    /// not formed (before the next change or the end of the run).
    pub ticks_to_reform: Option<u64>,
}

/// A change of the leader's presence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LeaderReport {
    /// Tick at which the world noticed it (for `never joined`: when the launcher saw the
    /// process exit).
    pub tick: u64,
    /// `joined`, `died` (its node is dead: killed or crashed), `exited` (it left while the
    /// episode ran), `returned`, or `never joined` (the process ended before the world saw it).
    pub event: String,
    /// For a loss: who caused it.
    pub cause: Option<DeathCause>,
    /// For a loss of the leader the launcher started: how its process ended.
    pub process: Option<String>,
}

/// The numbers a user looks at after a run.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunReport {
    /// Followers at the start.
    pub followers: usize,
    /// Scenario seed.
    pub seed: u64,
    /// Broadcast scheme.
    pub scheme: String,
    /// Channel model and SNR.
    pub channel: String,
    /// Ticks from the start until the first formation of all followers.
    pub ticks_to_formation: Option<u64>,
    /// The launcher's own fault, if it happened.
    pub fault_injection: Option<KillEvent>,
    /// Across hosts (issue 19): the host whose tunnel and followers the launcher SIGKILLed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_lost: Option<HostKillPlan>,
    /// Across hosts: tunnels that exited and were restarted (host, tick).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tunnel_restarts: Vec<HostKillPlan>,
    /// Where each process ran, a line per host.
    pub placement: Vec<String>,
    /// Every follower death the world recorded, in order.
    pub deaths: Vec<FollowerDeath>,
    /// Follower processes the launcher started again (`--restart-dead`), in order.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub restarts: Vec<FollowerRestart>,
    /// Every follower that came back, in order.
    pub returns: Vec<FollowerReturn>,
    /// Across hosts: lost hosts that returned (their tunnel restarted at the tick).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub host_returns: Vec<HostKillPlan>,
    /// Whether the launcher started a leader.
    pub leader_started: bool,
    /// The leader's comings and goings, in order.
    pub leader: Vec<LeaderReport>,
    /// Deaths of followers and losses of the leader the launcher did not cause.
    pub unexpected_deaths: usize,
    /// Every process that failed (exited with an error or crashed), in the order the
    /// launcher noticed, each with its error line.
    pub process_failures: Vec<ProcessFailure>,
    /// Follower-follower contact onsets.
    pub agent_collisions: u64,
    /// Follower-obstacle contact onsets.
    pub obstacle_collisions: u64,
    /// Smallest centre distance between two live followers, metres.
    pub min_separation: f64,
    /// Smallest follower-obstacle edge gap, metres (negative: contact).
    pub min_obstacle_gap: f64,
    /// Mean speed of the live followers over the ticks after each formation was first
    /// reached, until the next death or the end (m/s); `None` if no formation was reached.
    pub hover_speed: Option<f64>,
    /// Mean formation error over the same ticks (m).
    pub hover_error: Option<f64>,
    /// Mean |a| of the accelerations the world stepped with, over live follower-ticks.
    pub effort: f64,
    /// Live follower-ticks whose action the safety layer changed.
    pub safety_changed: u64,
    /// Live follower-ticks on which it found no admissible action.
    pub safety_infeasible: u64,
    /// Mean |a_sent - a_commanded| over the changed actions (m/s^2).
    pub safety_mean_correction: f64,
    /// Largest such change (m/s^2).
    pub safety_max_correction: f64,
    /// Live follower-ticks in all.
    pub follower_ticks: u64,
    /// Follower-ticks in broadcast fallback.
    pub fallback_ticks: u64,
    /// The leader's broadcast frames each follower received, from its exit summary
    /// (`followers/follower-<k>.json`; a killed follower leaves none). Across hosts this is
    /// what the tunnels delivered.
    pub broadcast_delivery: Vec<BroadcastDelivery>,
    /// Followers that ran on other hosts (`swarm host`): their processes and delivery are
    /// in those hosts' summaries.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub followers_elsewhere: Vec<usize>,
    /// Actions the world refused as malformed.
    pub rejected_actions: u64,
    /// World states the launcher's monitor refused as malformed.
    pub monitor_rejected_states: u64,
    /// Broadcast frames each follower refused as malformed, by id (what each last reported
    /// to the world; each follower counts the frames it took off the bus itself). The kinds
    /// are in the follower's summary line, `logs/follower-<id>.log`.
    pub follower_rejected_frames: Vec<u64>,
    /// Their sum over the followers.
    pub follower_rejected_frames_total: u64,
    /// Digital frames each follower dropped on a failed CRC (the channel's losses; a
    /// dropped frame leaves the follower with what it knew), by id.
    pub follower_dropped_frames: Vec<u64>,
    /// Their sum over the followers.
    pub follower_dropped_frames_total: u64,
    /// Ticks stepped.
    pub ticks: u64,
    /// Lockstep ticks per second.
    pub ticks_per_s: f64,
    /// Round trip state -> all actions, median, microseconds.
    pub round_trip_us_p50: f64,
    /// Round trip, 99th percentile, microseconds.
    pub round_trip_us_p99: f64,
    /// Round trip, longest, microseconds.
    pub round_trip_us_max: f64,
    /// Share of the round trips above 50 ms.
    pub round_trips_over_50ms: f64,
    /// Every formation (the first, and the one after every death) was reached, the world
    /// exited cleanly and the run was not interrupted.
    pub success: bool,
    /// Why `success` is false, one reason each.
    pub failures: Vec<String>,
    /// The code `swarm run` exits with ([`exit_code`]).
    pub exit_code: u8,
    /// Why `run.mcap` could not be written, if it could not (the run's result stands).
    pub recording_error: Option<String>,
}

/// How a process ended, in words (`name`: its log file's stem).
pub(crate) fn describe_end(end: &ProcessEnd, name: &str) -> String {
    if end.elsewhere {
        return "ran on another host (see that host's summary)".to_string();
    }
    let at = end
        .exited_at_tick
        .map_or(String::new(), |t| format!(" at tick {t}"));
    let by_launcher = match end.signalled {
        Some(LauncherSignal::FaultInjection) => {
            return format!("SIGKILL of the fault injection{at}")
        }
        Some(LauncherSignal::Interrupt) => " after the launcher forwarded Ctrl-C as SIGTERM",
        Some(LauncherSignal::GraceExpired) => {
            return "still running after the episode (hung?): SIGKILLed by the launcher's shutdown"
                .to_string()
        }
        Some(LauncherSignal::StartupFailure) => {
            " after the launcher stopped the run (another process failed at start-up)"
        }
        None => "",
    };
    match end.status {
        None => format!("not reaped by the launcher{by_launcher}"),
        Some(s) => match (s.code(), s.signal()) {
            (_, Some(sig)) => {
                let name = nix::sys::signal::Signal::try_from(sig)
                    .map_or(format!("signal {sig}"), |s| s.as_str().to_string());
                let from = if by_launcher.is_empty() {
                    " from outside the launcher"
                } else {
                    by_launcher
                };
                format!("killed by {name}{from}{at}")
            }
            (Some(0), _) => format!("exited with status 0{at}{by_launcher}"),
            (Some(c), _) => {
                format!("exited with status {c}{at}{by_launcher} (see logs/{name}.log)")
            }
            (None, None) => format!("ended{at}{by_launcher}"),
        },
    }
}

/// Ticks within which a formation size replaced by the next death is not required to form.
const SUPERSEDED_WITHIN_TICKS: u64 = 3;

/// Ticks within which a size that a return ends is not required to form: the swarm was
/// re-forming (3-10 ticks after a death at the measured rates) when the missing vehicle
/// came back, and the larger size must form instead.
const RETURN_SUPERSEDES_WITHIN_TICKS: u64 = 20;

/// The phase a death at `tick` started (deaths of one tick share it).
fn phase_after(phases: &[Phase], tick: u64) -> Option<&Phase> {
    phases.iter().find(|p| p.start_tick == tick)
}

impl RunReport {
    /// Builds the report from the world's record and the supervisor's outcome.
    pub fn new(rec: &RunRecord, outcome: &SwarmOutcome) -> Self {
        let phases = rec.phases();
        let n = rec.summary.n_followers;
        let ticks_to_formation = phases.first().and_then(|p| p.ticks_to_form());
        let deaths: Vec<FollowerDeath> = rec
            .deaths
            .iter()
            .enumerate()
            .map(|(k, d)| {
                // The id's nth death is its nth process's (each return is a new process).
                let nth = rec.deaths[..k].iter().filter(|e| e.id == d.id).count();
                let end = outcome
                    .earlier_ends
                    .get(d.id)
                    .and_then(|ends| ends.get(nth))
                    .or_else(|| outcome.followers.get(d.id))
                    .copied()
                    .unwrap_or_default();
                let by_fault = outcome
                    .killed
                    .is_some_and(|kill| kill.id == d.id && d.tick >= kill.tick)
                    || (end.signalled == Some(LauncherSignal::FaultInjection)
                        && outcome.host_killed.is_some_and(|h| d.tick >= h.tick));
                let cause = if by_fault || end.signalled == Some(LauncherSignal::Interrupt) {
                    DeathCause::Launcher
                } else {
                    DeathCause::Unexpected
                };
                let phase = phase_after(&phases, d.tick);
                FollowerDeath {
                    id: d.id,
                    tick: d.tick,
                    reason: match &d.reason {
                        DeathReason::NodeDead => "node dead".to_string(),
                        DeathReason::MissedDeadlines(k) => format!("missed {k} deadlines"),
                    },
                    cause,
                    process: describe_end(&end, &format!("follower-{}", d.id)),
                    formation_size_after: phase.map_or(n.saturating_sub(k + 1), |p| p.size),
                    ticks_to_reform: phase.and_then(|p| p.ticks_to_form()),
                }
            })
            .collect();
        let returns: Vec<FollowerReturn> = rec
            .returns
            .iter()
            .map(|r| {
                let phase = phase_after(&phases, r.tick);
                FollowerReturn {
                    id: r.id,
                    tick: r.tick,
                    process: format!("{:08x}", r.incarnation),
                    at: r.at,
                    restarted_at_tick: outcome
                        .restarts
                        .iter()
                        .rfind(|x| x.id == r.id && x.tick <= r.tick)
                        .map(|x| x.tick),
                    formation_size_after: phase.map_or(0, |p| p.size),
                    ticks_to_reform: phase.and_then(|p| p.ticks_to_form()),
                }
            })
            .collect();
        let leader = Self::leader_reports(rec, outcome);
        let unexpected_deaths = deaths
            .iter()
            .map(|d| d.cause)
            .chain(leader.iter().filter_map(|l| l.cause))
            .filter(|c| *c == DeathCause::Unexpected)
            .count();

        // A failed world, or any process failed at start-up, fails the run, first: the
        // likeliest cause of everything after. A follower or the leader that failed mid-run
        // is an unexpected death (the swarm may re-form without it); the result names it.
        let fatal: Vec<ProcessFailure> = outcome
            .failures
            .iter()
            .filter(|f| f.role == Role::World || f.at_startup)
            .cloned()
            .collect();
        let mut failures = failure_lines(&fatal);
        if !outcome.world.success() && !fatal.iter().any(|f| f.role == Role::World) {
            failures.push(format!(
                "the world {}",
                describe_end(&outcome.world, "world")
            ));
        }
        if outcome.interrupted {
            failures.push("interrupted".to_string());
        }
        // A size that lasted under SUPERSEDED_WITHIN_TICKS before the next death had no time
        // to form (a lost host's followers reach their missed-deadline count a tick apart):
        // the size after the last of those deaths is the one that must form.
        let last = phases.len().saturating_sub(1);
        for (_, p) in phases.iter().enumerate().filter(|&(i, p)| {
            let lasted = p.end_tick.saturating_sub(p.start_tick);
            let ended_by_return = phases.get(i + 1).is_some_and(|next| next.size > p.size);
            let superseded = i < last
                && (lasted < SUPERSEDED_WITHIN_TICKS
                    || (ended_by_return && lasted < RETURN_SUPERSEDES_WITHIN_TICKS));
            p.formed_tick.is_none() && !superseded
        }) {
            failures.push(match p.size {
                0 => format!("no follower left from tick {}", p.start_tick),
                k => format!("formation for {k} not reached"),
            });
        }
        if phases.is_empty() {
            failures.push("the record holds no frame".to_string());
        }
        if let Some(k) = outcome.killed {
            if !rec.deaths.iter().any(|d| d.id == k.id) {
                failures.push(format!(
                    "the launcher SIGKILLed follower {} at tick {}, but the world never declared it dead",
                    k.id, k.tick
                ));
            }
        }
        let success = failures.is_empty();
        let code = match (success, unexpected_deaths > 0) {
            _ if outcome.interrupted => exit_code::INTERRUPTED,
            (true, false) => exit_code::OK,
            (false, false) => exit_code::FORMATION_MISSED,
            (true, true) => exit_code::UNEXPECTED_DEATH,
            (false, true) => exit_code::FORMATION_MISSED_AND_UNEXPECTED_DEATH,
        };

        // Hover: the ticks of each phase after its formation was first reached.
        let (mut speed_sum, mut error_sum, mut held) = (0.0, 0.0, 0u64);
        for p in &phases {
            let Some(formed) = p.formed_tick else {
                continue;
            };
            for f in rec
                .frames
                .iter()
                .filter(|f| f.tick > formed && f.tick <= p.end_tick)
            {
                let live: Vec<usize> = (0..f.alive.len()).filter(|&i| f.alive[i]).collect();
                if live.is_empty() {
                    continue;
                }
                speed_sum += live
                    .iter()
                    .map(|&i| (f.vel[i][0].powi(2) + f.vel[i][1].powi(2)).sqrt())
                    .sum::<f64>()
                    / live.len() as f64;
                error_sum += f.formation_error;
                held += 1;
            }
        }
        let per_held = |x: f64| (held > 0).then(|| x / held as f64);
        let (mut effort_sum, mut follower_ticks, mut changed, mut infeasible) = (0.0, 0u64, 0, 0);
        let (mut correction_sum, mut correction_max) = (0.0f64, 0.0f64);
        for f in &rec.frames {
            for i in (0..f.alive.len()).filter(|&i| f.alive[i]) {
                let a = f.accel.get(i).copied().unwrap_or_default();
                effort_sum += (a[0].powi(2) + a[1].powi(2))
                    .sqrt()
                    .min(rec.config.physics.max_accel);
                let mode = ActionMode(f.modes.get(i).copied().unwrap_or(0));
                changed += mode.has(ActionMode::SAFETY) as u64;
                let c = f.corrections.get(i).copied().unwrap_or(0.0) as f64;
                correction_sum += c;
                correction_max = correction_max.max(c);
                infeasible += mode.has(ActionMode::SAFETY_INFEASIBLE) as u64;
                follower_ticks += 1;
            }
        }
        let s = &rec.summary;
        let c = &rec.config;
        Self {
            followers: s.n_followers,
            seed: rec.scenario.seed,
            scheme: c.broadcast.scheme.clone(),
            channel: format!("{:?} {} dB", c.channel.kind, c.channel.snr_db),
            ticks_to_formation,
            fault_injection: outcome.killed,
            host_lost: outcome.host_killed,
            tunnel_restarts: outcome.tunnel_restarts.clone(),
            placement: outcome.placement.clone(),
            deaths,
            restarts: outcome.restarts.clone(),
            returns,
            host_returns: outcome.host_returns.clone(),
            leader_started: outcome.leader.is_some(),
            leader,
            unexpected_deaths,
            process_failures: outcome.failures.clone(),
            agent_collisions: s.stats.agent_collisions,
            obstacle_collisions: s.stats.obstacle_collisions,
            min_separation: s.stats.min_separation,
            min_obstacle_gap: s.stats.min_obstacle_gap,
            hover_speed: per_held(speed_sum),
            hover_error: per_held(error_sum),
            effort: effort_sum / follower_ticks.max(1) as f64,
            safety_changed: changed,
            safety_infeasible: infeasible,
            safety_mean_correction: correction_sum / changed.max(1) as f64,
            safety_max_correction: correction_max,
            follower_ticks,
            fallback_ticks: s.fallback_ticks,
            broadcast_delivery: Vec::new(),
            followers_elsewhere: (0..outcome.followers.len())
                .filter(|&k| outcome.followers[k].elsewhere)
                .collect(),
            rejected_actions: s.rejected_actions,
            monitor_rejected_states: outcome.monitor_rejected_states,
            follower_rejected_frames: s.follower_rejected_frames.clone(),
            follower_rejected_frames_total: s.follower_rejected_frames.iter().sum(),
            follower_dropped_frames: s.follower_dropped_frames.clone(),
            follower_dropped_frames_total: s.follower_dropped_frames.iter().sum(),
            ticks: s.ticks,
            ticks_per_s: s.ticks_per_s,
            round_trip_us_p50: s.round_trip_us_p50,
            round_trip_us_p99: s.round_trip_us_p99,
            round_trip_us_max: s.timing.round_trip_us_max,
            round_trips_over_50ms: s.timing.over_50ms,
            success,
            failures,
            exit_code: code,
            recording_error: None,
        }
    }

    /// The leader's events from the record, with the cause of each loss. The launcher signals
    /// its leader only when it forwards Ctrl-C, so any other loss is unexpected; a leader the
    /// launcher started that ended before the world ever saw it is one too.
    fn leader_reports(rec: &RunRecord, outcome: &SwarmOutcome) -> Vec<LeaderReport> {
        let mut out = Vec::new();
        let mut first_loss = true;
        for e in &rec.leader_events {
            let (event, loss) = match e.change {
                LeaderChange::Joined => ("joined", false),
                LeaderChange::Returned => ("returned", false),
                LeaderChange::Died => ("died", true),
                LeaderChange::Exited => ("exited", true),
            };
            let (cause, process) = if loss {
                // The first loss is the launcher's leader process; later ones are leaders
                // someone else started.
                let end = outcome.leader.filter(|_| first_loss);
                first_loss = false;
                let cause = match end {
                    Some(end) if end.signalled == Some(LauncherSignal::Interrupt) => {
                        DeathCause::Launcher
                    }
                    _ => DeathCause::Unexpected,
                };
                (Some(cause), end.map(|end| describe_end(&end, "leader")))
            } else {
                (None, None)
            };
            out.push(LeaderReport {
                tick: e.tick,
                event: event.to_string(),
                cause,
                process,
            });
        }
        let joined = rec
            .leader_events
            .iter()
            .any(|e| e.change == LeaderChange::Joined);
        if let Some(end) = outcome.leader.filter(|_| !joined) {
            if let Some(tick) = end.exited_at_tick {
                out.push(LeaderReport {
                    tick,
                    event: "never joined".to_string(),
                    cause: Some(DeathCause::Unexpected),
                    process: Some(describe_end(&end, "leader")),
                });
            }
        }
        out
    }

    /// The code `swarm run` exits with: [`exit_code::INTERRUPTED`] when interrupted, else
    /// the report's own.
    pub fn exit_code(&self, interrupted: bool) -> u8 {
        if interrupted {
            exit_code::INTERRUPTED
        } else {
            self.exit_code
        }
    }

    /// The broadcast delivery line: frames received of those sent, over all followers with
    /// a summary and the lowest follower's share, frames late, followers without a summary.
    fn delivery_text(&self) -> String {
        let d = &self.broadcast_delivery;
        if d.is_empty() {
            return String::new();
        }
        let share = |r: u64, s: u64| 100.0 * r as f64 / s.max(1) as f64;
        let (sent, received, late) = d.iter().fold((0, 0, 0), |(s, r, l), x| {
            (s + x.sent, r + x.received, l + x.late)
        });
        let worst = d
            .iter()
            .min_by(|a, b| share(a.received, a.sent).total_cmp(&share(b.received, b.sent)))
            .expect("not empty");
        let missing: Vec<String> = (0..self.followers)
            .filter(|k| !d.iter().any(|x| x.id == *k) && !self.followers_elsewhere.contains(k))
            .map(|k| k.to_string())
            .collect();
        let mut line = format!(
            "  broadcast: {received} of {sent} frames delivered ({:.1}%; lowest follower {} {:.1}%), {late} late\n",
            share(received, sent),
            worst.id,
            share(worst.received, worst.sent)
        );
        if !missing.is_empty() {
            line.insert_str(
                line.len() - 1,
                &format!("; no summary from followers {}", missing.join(", ")),
            );
        }
        if !self.followers_elsewhere.is_empty() {
            let ids: Vec<String> = self
                .followers_elsewhere
                .iter()
                .map(|k| k.to_string())
                .collect();
            line.insert_str(
                line.len() - 1,
                &format!(
                    "; followers {} ran on other hosts (their hosts' summaries count them)",
                    ids.join(", ")
                ),
            );
        }
        line
    }

    /// The human-readable summary.
    pub fn text(&self) -> String {
        let n = self.followers;
        let ticks = |t: Option<u64>| t.map_or("NOT reached".to_string(), |t| format!("{t} ticks"));
        let mut out = format!(
            "swarm: {n} followers, seed {}, scheme {}, channel {}\n",
            self.seed, self.scheme, self.channel
        );
        if self.placement.len() > 1 {
            out += &format!("  placement: {}\n", self.placement.join("; "));
        }
        for line in failure_lines(&self.process_failures) {
            out += &format!("  {line}\n");
        }
        out += &format!("  formation for {n}: {}\n", ticks(self.ticks_to_formation));
        for d in &self.deaths {
            let cause = match d.cause {
                DeathCause::Launcher => "by the launcher",
                DeathCause::Unexpected => "UNEXPECTED",
            };
            let reform = match d.ticks_to_reform {
                Some(t) => format!("re-formed for {} in {t} ticks", d.formation_size_after),
                None => format!("NOT re-formed for {}", d.formation_size_after),
            };
            out += &format!(
                "  tick {}: follower {} dead ({}), {cause}: {}; {reform}\n",
                d.tick, d.id, d.reason, d.process
            );
        }
        if let Some(k) = self.fault_injection {
            if !self.deaths.iter().any(|d| d.id == k.id) {
                out += &format!(
                    "  SIGKILL follower {} at tick {}; the world never declared it dead\n",
                    k.id, k.tick
                );
            }
        }
        if let Some(h) = self.host_lost {
            out += &format!(
                "  tick {}: host {} lost (the launcher SIGKILLed its tunnel and followers)\n",
                h.tick, h.host
            );
        }
        for t in &self.tunnel_restarts {
            out += &format!(
                "  tick {}: host {}'s tunnel exited and was restarted\n",
                t.tick, t.host
            );
        }
        for h in &self.host_returns {
            out += &format!(
                "  tick {}: host {} returned (its tunnel and followers restarted)\n",
                h.tick, h.host
            );
        }
        for r in &self.restarts {
            out += &format!(
                "  tick {}: follower {} restarted by the launcher (the process before: {})\n",
                r.tick, r.id, r.previous
            );
        }
        for r in &self.returns {
            let reform = match r.ticks_to_reform {
                Some(t) => format!("formed for {} in {t} ticks", r.formation_size_after),
                None => format!("NOT formed for {}", r.formation_size_after),
            };
            out += &format!(
                "  tick {}: follower {} returned (process {}, took off at ({:.1}, {:.1})); {reform}\n",
                r.tick, r.id, r.process, r.at[0], r.at[1]
            );
        }
        out += &self.leader_text();
        out += &format!(
            "  collisions: {} follower-follower, {} follower-obstacle; min separation {:.3} m, min obstacle gap {:.3} m\n",
            self.agent_collisions, self.obstacle_collisions, self.min_separation, self.min_obstacle_gap
        );
        match (self.hover_speed, self.hover_error) {
            (Some(v), Some(e)) => {
                out += &format!(
                    "  hover once formed: mean speed {v:.3} m/s, formation error {e:.3} m; effort {:.2} m/s^2\n",
                    self.effort
                )
            }
            _ => out += &format!("  hover: never formed; effort {:.2} m/s^2\n", self.effort),
        }
        out += &format!(
            "  safety layer: changed {} of {} actions ({:.1}%) by {:.2} m/s^2 on average (at most {:.2}), {} without an admissible action\n",
            self.safety_changed,
            self.follower_ticks,
            100.0 * self.safety_changed as f64 / self.follower_ticks.max(1) as f64,
            self.safety_mean_correction,
            self.safety_max_correction,
            self.safety_infeasible
        );
        out += &format!(
            "  fallbacks: {} follower-ticks without fresh broadcast\n",
            self.fallback_ticks
        );
        out += &self.delivery_text();
        out += &format!(
            "  lockstep: {} ticks at {:.0} ticks/s, round trip p50 {:.0} us, p99 {:.0} us, max {:.0} us ({:.1}% above 50 ms)\n",
            self.ticks,
            self.ticks_per_s,
            self.round_trip_us_p50,
            self.round_trip_us_p99,
            self.round_trip_us_max,
            self.round_trips_over_50ms * 100.0
        );
        if let Some(e) = &self.recording_error {
            out += &format!("  recording: run.mcap NOT written: {e}\n");
        }
        out += &self.bus_text();
        out += &self.dropped_text();
        out += &self.result_line();
        out
    }

    /// `result: ...`: OK, or what went wrong, the processes that failed first.
    fn result_line(&self) -> String {
        let mut why = failure_lines(&self.process_failures);
        for f in &self.failures {
            if !why.contains(f) {
                why.push(f.clone());
            }
        }
        // A crash is named by its failure line; the count only when no process said why.
        let crashed = self
            .process_failures
            .iter()
            .any(|f| f.role != Role::World && !f.at_startup);
        match self.unexpected_deaths {
            _ if crashed => {}
            0 => {}
            1 => why.push("1 unexpected death".to_string()),
            k => why.push(format!("{k} unexpected deaths")),
        }
        let why = why.join("; ");
        match self.exit_code {
            exit_code::OK => "  result: OK".to_string(),
            exit_code::UNEXPECTED_DEATH => format!(
                "  result: UNEXPECTED DEATH: {why}, every formation reached (exit {})",
                self.exit_code
            ),
            code => format!("  result: FAILED: {why} (exit {code})"),
        }
    }

    /// The line on malformed input (none when nothing was refused): what the world, the
    /// launcher's monitor and the followers refused, the followers' counts by id.
    fn bus_text(&self) -> String {
        let frames = self.follower_rejected_frames_total;
        if self.rejected_actions + self.monitor_rejected_states + frames == 0 {
            return String::new();
        }
        let mut line = format!(
            "  bus: the world refused {} malformed actions, the launcher {} malformed states, \
             the followers {frames} malformed broadcast frames",
            self.rejected_actions, self.monitor_rejected_states
        );
        if frames > 0 {
            line += &format!(
                " (by follower {}; the kinds are in logs/follower-<id>.log)",
                nonzero_by_id(&self.follower_rejected_frames)
            );
        }
        line + "\n"
    }

    /// The line on digital frames lost to the channel (none when no follower dropped one).
    fn dropped_text(&self) -> String {
        let total = self.follower_dropped_frames_total;
        if total == 0 {
            return String::new();
        }
        format!(
            "  channel: the followers dropped {total} digital frames on a failed CRC (by \
             follower {})\n",
            nonzero_by_id(&self.follower_dropped_frames)
        )
    }

    /// The leader's line: what happened to it, in order.
    fn leader_text(&self) -> String {
        if !self.leader_started && self.leader.is_empty() {
            return "  leader: none\n".to_string();
        }
        if self.leader.is_empty() {
            return "  leader: never seen by the world\n".to_string();
        }
        let events: Vec<String> = self
            .leader
            .iter()
            .map(|e| {
                let mut s = format!("{} at tick {}", e.event, e.tick);
                match (e.cause, &e.process) {
                    (Some(DeathCause::Unexpected), Some(p)) => s += &format!(" (UNEXPECTED: {p})"),
                    (Some(DeathCause::Unexpected), None) => s += " (UNEXPECTED)",
                    (Some(DeathCause::Launcher), Some(p)) => {
                        s += &format!(" (by the launcher: {p})")
                    }
                    (Some(DeathCause::Launcher), None) => s += " (by the launcher)",
                    (None, _) => {}
                }
                s
            })
            .collect();
        let mut line = format!("  leader: {}", events.join("; "));
        if self.leader.last().is_some_and(|e| e.cause.is_none()) {
            line += ", up to the end";
        }
        line + "\n"
    }
}

/// The summary of a run that stopped before the swarm flew, because a process failed at
/// start-up: what failed and why; there is no flight to report.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StartupReport {
    /// Followers asked for.
    pub followers: usize,
    /// Scenario seed.
    pub seed: u64,
    /// Broadcast scheme.
    pub scheme: String,
    /// Channel model and SNR.
    pub channel: String,
    /// Every process that failed, in the order the launcher noticed.
    pub process_failures: Vec<ProcessFailure>,
    /// The launcher stopped the other processes when the first failed.
    pub stopped_by_launcher: bool,
    /// Always false: the swarm never flew.
    pub success: bool,
    /// Why, one line per group of failed processes (the first is the cause).
    pub failures: Vec<String>,
    /// [`exit_code::STARTUP_FAILED`], or [`exit_code::INTERRUPTED`] after a Ctrl-C.
    pub exit_code: u8,
}

impl StartupReport {
    /// From the configuration the run used and the supervisor's outcome.
    pub fn new(
        cfg: &ipc_types::SwarmConfig,
        followers: usize,
        seed: u64,
        outcome: &SwarmOutcome,
    ) -> Self {
        Self {
            followers,
            seed,
            scheme: cfg.broadcast.scheme.clone(),
            channel: format!("{:?} {} dB", cfg.channel.kind, cfg.channel.snr_db),
            process_failures: outcome.failures.clone(),
            stopped_by_launcher: outcome.stopped_at_startup,
            success: false,
            failures: failure_lines(&outcome.failures),
            exit_code: if outcome.interrupted {
                exit_code::INTERRUPTED
            } else {
                exit_code::STARTUP_FAILED
            },
        }
    }

    /// The human-readable summary.
    pub fn text(&self) -> String {
        let mut out = format!(
            "swarm: {} followers, seed {}, scheme {}, channel {}\n",
            self.followers, self.seed, self.scheme, self.channel
        );
        for line in &self.failures {
            out += &format!("  {line}\n");
        }
        if self.stopped_by_launcher {
            out += "  stopped at start-up: the launcher stopped the other processes; the swarm never flew\n";
        }
        out += &format!(
            "  result: FAILED: {} (exit {})",
            self.failures.join("; "),
            self.exit_code
        );
        out
    }
}

/// `follower 3`, `followers 0-2, 5`: ids as ranges.
pub fn followers_named(ids: &[usize]) -> String {
    let mut ids = ids.to_vec();
    ids.sort_unstable();
    ids.dedup();
    let mut ranges: Vec<(usize, usize)> = Vec::new();
    for id in ids.iter().copied() {
        match ranges.last_mut() {
            Some((_, end)) if *end + 1 == id => *end = id,
            _ => ranges.push((id, id)),
        }
    }
    let text: Vec<String> = ranges
        .iter()
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}-{b}")
            }
        })
        .collect();
    let noun = if ids.len() == 1 {
        "follower"
    } else {
        "followers"
    };
    format!("{noun} {}", text.join(", "))
}

/// One line per group of failed processes: the same kind of process, failed at the same
/// stage with the same error (`followers 0-2 failed at start-up: detector weights ...`), in
/// the order the first of each group failed.
pub fn failure_lines(failures: &[ProcessFailure]) -> Vec<String> {
    /// The failures of one kind of process at one stage with one error.
    struct Group<'a> {
        kind: &'static str,
        at_startup: bool,
        error: &'a str,
        follower_ids: Vec<usize>,
        ticks: Vec<u64>,
    }
    let mut groups: Vec<Group> = Vec::new();
    for f in failures {
        let (kind, id) = match f.role {
            Role::World => ("the world", None),
            Role::Leader => ("the leader", None),
            Role::Follower(k) => ("follower", Some(k)),
        };
        let same = |g: &Group| g.kind == kind && g.at_startup == f.at_startup && g.error == f.error;
        let at = match groups.iter().position(same) {
            Some(at) => at,
            None => {
                groups.push(Group {
                    kind,
                    at_startup: f.at_startup,
                    error: &f.error,
                    follower_ids: Vec::new(),
                    ticks: Vec::new(),
                });
                groups.len() - 1
            }
        };
        let group = &mut groups[at];
        group.follower_ids.extend(id);
        group.ticks.extend(f.tick);
    }
    groups
        .into_iter()
        .map(|g| {
            let who = match g.kind {
                "follower" => followers_named(&g.follower_ids),
                other => other.to_string(),
            };
            let when = match (g.ticks.iter().min(), g.ticks.iter().max()) {
                _ if g.at_startup => "at start-up".to_string(),
                (Some(a), Some(b)) if a == b => format!("at tick {a}"),
                (Some(a), Some(b)) => format!("at ticks {a}-{b}"),
                _ => "after the episode".to_string(),
            };
            format!("{who} failed {when}: {}", g.error)
        })
        .collect()
}

/// `id: count` of every follower with a non-zero count, comma-separated.
fn nonzero_by_id(counts: &[u64]) -> String {
    counts
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(id, n)| format!("{id}: {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::SwarmConfig;
    use std::process::ExitStatus;
    use world::record::{Death, EndReason, Frame, LeaderEvent, WorldSummary, RECORD_FORMAT};
    use world::sim::SimStats;
    use world::Scenario;

    fn summary(ticks: u64, n_followers: usize, alive_at_end: usize) -> WorldSummary {
        WorldSummary {
            ticks,
            n_followers,
            alive_at_end,
            end: EndReason::MaxTicks,
            wall_s: 1.0,
            ticks_per_s: ticks as f64,
            round_trip_us_mean: 1.0,
            round_trip_us_p50: 1.0,
            round_trip_us_p99: 1.0,
            timing: Default::default(),
            stats: SimStats {
                agent_collisions: 0,
                obstacle_collisions: 0,
                min_separation: 0.2,
                min_obstacle_gap: 1.0,
            },
            fallback_ticks: 0,
            rejected_actions: 0,
            follower_rejected_frames: vec![0; n_followers],
            follower_dropped_frames: vec![0; n_followers],
        }
    }

    /// Two followers: forming at tick 2, then holding still-ish; one safety correction.
    fn record() -> RunRecord {
        let config = SwarmConfig::default_config();
        let scenario = Scenario::generate(&config, 1, 2).unwrap();
        let frames = (0..5u64)
            .map(|t| Frame {
                tick: t,
                stamp_ns: t,
                pos: vec![[0.0, 0.0]; 2],
                vel: vec![[0.3, 0.4], [0.0, if t > 2 { 0.1 } else { 1.0 }]],
                alive: vec![true, true],
                formation_error: if t >= 2 { 0.05 } else { 1.0 },
                modes: vec![
                    ActionMode::POLICY | if t == 1 { ActionMode::SAFETY } else { 0 },
                    ActionMode::POLICY,
                ],
                accel: vec![[3.0, 4.0], [0.0, 0.0]],
                corrections: vec![if t == 1 { 2.5 } else { 0.0 }, 0.0],
                reward: 0.0,
            })
            .collect();
        RunRecord {
            format: RECORD_FORMAT,
            instance: "t".into(),
            config,
            scenario,
            frames,
            deaths: vec![],
            returns: vec![],
            leader_events: vec![],
            summary: summary(5, 2, 2),
        }
    }

    /// The wait status of a process that exited with `code`, or was killed by `signal`.
    fn exited(code: i32) -> Option<ExitStatus> {
        Some(ExitStatus::from_raw(code << 8))
    }
    fn killed_by(signal: i32) -> Option<ExitStatus> {
        Some(ExitStatus::from_raw(signal))
    }

    /// `n` followers over `ticks` ticks with these deaths and leader events; each phase forms
    /// `form_after` ticks after it starts (`None`: a phase starting at that tick never forms).
    fn run(
        n: usize,
        ticks: u64,
        deaths: Vec<Death>,
        leader_events: Vec<LeaderEvent>,
        form_after: u64,
        never_forms_from: Option<u64>,
    ) -> RunRecord {
        let mut rec = record();
        let config = SwarmConfig::default_config();
        rec.scenario = Scenario::generate(&config, 1, n).unwrap();
        rec.frames = (0..=ticks)
            .map(|t| {
                let alive: Vec<bool> = (0..n)
                    .map(|i| !deaths.iter().any(|d| d.id == i && d.tick <= t))
                    .collect();
                let phase_start = deaths
                    .iter()
                    .map(|d| d.tick)
                    .filter(|&d| d <= t)
                    .max()
                    .unwrap_or(0);
                let formed = t >= phase_start + form_after && never_forms_from != Some(phase_start);
                Frame {
                    tick: t,
                    stamp_ns: t,
                    pos: vec![[0.0, 0.0]; n],
                    vel: vec![[0.0, 0.0]; n],
                    formation_error: if formed { 0.05 } else { 1.0 },
                    modes: vec![ActionMode::POLICY; n],
                    accel: vec![[0.0, 0.0]; n],
                    corrections: vec![0.0; n],
                    alive,
                    reward: 0.0,
                }
            })
            .collect();
        rec.summary = summary(ticks, n, n - deaths.len());
        rec.deaths = deaths;
        rec.leader_events = leader_events;
        rec
    }

    /// The outcome of a clean run of `n` followers with a leader: everyone exited 0 at the
    /// end, after the world.
    fn clean_outcome(n: usize) -> SwarmOutcome {
        let ok = ProcessEnd {
            status: exited(0),
            exited_at_tick: None,
            signalled: None,
            elsewhere: false,
        };
        SwarmOutcome {
            failures: Vec::new(),
            lockstep_started: true,
            stopped_at_startup: false,
            world: ok,
            leader: Some(ok),
            followers: vec![ok; n],
            killed: None,
            interrupted: false,
            record_path: "unused".into(),
            monitor_rejected_states: 0,
            host_killed: None,
            tunnel_restarts: Vec::new(),
            host_returns: Vec::new(),
            restarts: Vec::new(),
            earlier_ends: vec![Vec::new(); n],
            recording: None,
            recording_error: None,
            placement: vec!["here: world, leader, 3 followers 0, 1, 2".into()],
        }
    }

    /// The launcher's fault: follower `id` SIGKILLed at `tick`.
    fn with_fault(mut o: SwarmOutcome, id: usize, tick: u64) -> SwarmOutcome {
        o.killed = Some(KillEvent { id, tick });
        o.followers[id] = ProcessEnd {
            status: killed_by(9),
            exited_at_tick: Some(tick),
            signalled: Some(LauncherSignal::FaultInjection),
            elsewhere: false,
        };
        o
    }

    #[test]
    fn a_return_is_reported_with_its_restart_and_the_formation_for_the_new_size() {
        // Follower 1 SIGKILLed at tick 10 (3 -> 2), restarted at 13, flying from 16 (-> 3).
        let mut rec = run(3, 40, vec![death(1, 10)], leader_joined(), 5, None);
        rec.returns = vec![world::record::Return {
            id: 1,
            tick: 16,
            incarnation: 0xab12,
            at: [0.5, -0.5],
        }];
        for f in rec.frames.iter_mut().filter(|f| f.tick >= 16) {
            f.alive[1] = true;
            f.formation_error = if f.tick >= 16 + 7 { 0.05 } else { 1.0 };
        }
        let mut outcome = with_fault(clean_outcome(3), 1, 10);
        // The killed process's end is the first; the restarted one ended cleanly.
        outcome.earlier_ends[1] = vec![outcome.followers[1]];
        outcome.followers[1] = clean_outcome(1).followers[0];
        outcome.restarts = vec![FollowerRestart {
            id: 1,
            tick: 13,
            previous: "SIGKILL of the fault injection at tick 10".into(),
        }];
        let r = RunReport::new(&rec, &outcome);
        assert_eq!(r.deaths[0].cause, DeathCause::Launcher, "{:?}", r.deaths);
        assert!(
            r.deaths[0].process.contains("fault injection"),
            "{:?}",
            r.deaths
        );
        assert_eq!(
            r.returns,
            vec![FollowerReturn {
                id: 1,
                tick: 16,
                process: "0000ab12".into(),
                at: [0.5, -0.5],
                restarted_at_tick: Some(13),
                formation_size_after: 3,
                ticks_to_reform: Some(7),
            }]
        );
        assert!(r.success, "{:?}", r.failures);
        let text = r.text();
        assert!(
            text.contains("tick 13: follower 1 restarted by the launcher")
                && text.contains("tick 16: follower 1 returned (process 0000ab12")
                && text.contains("formed for 3 in 7 ticks"),
            "{text}"
        );
        // A size the return ended 5 ticks after the death had no time to form: no failure.
        let mut quick = run(3, 40, vec![death(1, 10)], leader_joined(), 5, Some(10));
        for f in quick.frames.iter_mut().filter(|f| f.tick >= 15) {
            f.alive[1] = true;
            f.formation_error = if f.tick >= 25 { 0.05 } else { 1.0 };
        }
        let r = RunReport::new(&quick, &outcome);
        assert!(r.success, "{:?}", r.failures);
        assert_eq!(r.deaths[0].ticks_to_reform, None);
        // A return whose pattern never forms fails the run, naming the size.
        for f in rec.frames.iter_mut().filter(|f| f.tick >= 16) {
            f.formation_error = 1.0;
        }
        let r = RunReport::new(&rec, &outcome);
        assert_eq!(r.returns[0].ticks_to_reform, None);
        assert!(
            r.failures.iter().any(|f| f.contains("formation for 3")),
            "{:?}",
            r.failures
        );
    }

    fn death(id: usize, tick: u64) -> Death {
        Death {
            id,
            tick,
            reason: DeathReason::NodeDead,
        }
    }

    fn leader_joined() -> Vec<LeaderEvent> {
        vec![LeaderEvent {
            tick: 0,
            change: LeaderChange::Joined,
        }]
    }

    #[test]
    fn hover_effort_and_safety_come_from_the_record() {
        let mut outcome = clean_outcome(2);
        outcome.world.status = None;
        let r = RunReport::new(&record(), &outcome);
        assert_eq!(r.ticks_to_formation, Some(2));
        // Held ticks 3 and 4: speeds 0.5 and 0.1, mean 0.3; error 0.05.
        assert!((r.hover_speed.unwrap() - 0.3).abs() < 1e-12, "{r:?}");
        assert!((r.hover_error.unwrap() - 0.05).abs() < 1e-12);
        // |a| = 5 for one follower, 0 for the other.
        assert!((r.effort - 2.5).abs() < 1e-12);
        assert_eq!((r.safety_changed, r.follower_ticks), (1, 10));
        assert!((r.safety_mean_correction - 2.5).abs() < 1e-6);
        let text = r.text();
        assert!(text.contains("changed 1 of 10 actions (10.0%)"), "{text}");
        assert!(text.contains("mean speed 0.300 m/s"), "{text}");
        // The world's exit status is unknown here: not a success.
        assert!(!r.success);
        assert_eq!(r.exit_code, exit_code::FORMATION_MISSED);
        assert!(
            text.contains("result: FAILED: the world not reaped"),
            "{text}"
        );
    }

    #[test]
    fn only_the_launchers_kill_is_a_launcher_death_and_ok() {
        let rec = run(3, 40, vec![death(1, 10)], leader_joined(), 5, None);
        let r = RunReport::new(&rec, &with_fault(clean_outcome(3), 1, 10));
        assert_eq!(r.ticks_to_formation, Some(5));
        assert_eq!(
            r.deaths,
            [FollowerDeath {
                id: 1,
                tick: 10,
                reason: "node dead".into(),
                cause: DeathCause::Launcher,
                process: "SIGKILL of the fault injection at tick 10".into(),
                formation_size_after: 2,
                ticks_to_reform: Some(5),
            }]
        );
        assert_eq!((r.unexpected_deaths, r.success), (0, true));
        assert_eq!(r.exit_code(false), exit_code::OK);
        assert_eq!(r.exit_code(true), exit_code::INTERRUPTED);
        let text = r.text();
        for line in [
            "formation for 3: 5 ticks",
            "tick 10: follower 1 dead (node dead), by the launcher: SIGKILL of the fault \
             injection at tick 10; re-formed for 2 in 5 ticks",
            "leader: joined at tick 0, up to the end",
            "result: OK",
        ] {
            assert!(text.contains(line), "{line:?} not in\n{text}");
        }
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["deaths"][0]["cause"], "launcher");
        assert_eq!(json["exit_code"], 0);
    }

    #[test]
    fn a_size_replaced_by_the_next_death_a_tick_later_need_not_form() {
        // A lost host's followers reach their missed-deadline count a tick apart (10, 11):
        // the size in between cannot form in one tick; the size after the last must.
        let deaths = vec![death(1, 10), death(3, 11)];
        let rec = run(4, 40, deaths.clone(), leader_joined(), 5, None);
        let r = RunReport::new(&rec, &clean_outcome(4));
        assert_eq!(r.deaths[0].ticks_to_reform, None);
        assert!(r.failures.is_empty(), "{:?}", r.failures);
        let rec = run(4, 40, deaths, leader_joined(), 5, Some(11));
        let r = RunReport::new(&rec, &clean_outcome(4));
        assert_eq!(r.failures, ["formation for 2 not reached"]);
    }

    #[test]
    fn a_follower_killed_from_outside_is_unexpected_and_changes_the_exit_code() {
        // The launcher kills 1 at tick 10; someone else SIGKILLs 2 at tick 20.
        let deaths = vec![death(1, 10), death(2, 20)];
        let mut outcome = with_fault(clean_outcome(4), 1, 10);
        outcome.followers[2] = ProcessEnd {
            status: killed_by(9),
            exited_at_tick: Some(20),
            signalled: None,
            elsewhere: false,
        };
        let rec = run(4, 40, deaths.clone(), leader_joined(), 5, None);
        let r = RunReport::new(&rec, &outcome);
        assert_eq!(r.deaths.len(), 2);
        assert_eq!(r.deaths[0].cause, DeathCause::Launcher);
        let d = &r.deaths[1];
        assert_eq!(
            (
                d.id,
                d.tick,
                d.cause,
                d.formation_size_after,
                d.ticks_to_reform
            ),
            (2, 20, DeathCause::Unexpected, 2, Some(5))
        );
        assert_eq!(
            d.process,
            "killed by SIGKILL from outside the launcher at tick 20"
        );
        // Every formation was reached, but the death was not the launcher's.
        assert!(r.success);
        assert_eq!(r.unexpected_deaths, 1);
        assert_eq!(r.exit_code, exit_code::UNEXPECTED_DEATH);
        let text = r.text();
        for line in [
            "tick 20: follower 2 dead (node dead), UNEXPECTED: killed by SIGKILL from outside \
             the launcher at tick 20; re-formed for 2 in 5 ticks",
            "result: UNEXPECTED DEATH: 1 unexpected death, every formation reached (exit 4)",
        ] {
            assert!(text.contains(line), "{line:?} not in\n{text}");
        }
        assert_eq!(
            serde_json::to_value(&r).unwrap()["deaths"][1]["cause"],
            "unexpected"
        );

        // The same death before the survivors of the first had re-formed: that formation
        // was never reached, and the code says both.
        let rec = run(4, 40, deaths, leader_joined(), 5, Some(10));
        let r = RunReport::new(&rec, &outcome);
        assert_eq!(r.deaths[0].ticks_to_reform, None);
        assert!(!r.success);
        assert_eq!(r.failures, ["formation for 3 not reached"]);
        assert_eq!(
            r.exit_code,
            exit_code::FORMATION_MISSED_AND_UNEXPECTED_DEATH
        );
        let text = r.text();
        assert!(text.contains("NOT re-formed for 3"), "{text}");
        assert!(
            text.contains(
                "result: FAILED: formation for 3 not reached; 1 unexpected death (exit 5)"
            ),
            "{text}"
        );
    }

    #[test]
    fn a_hung_or_crashed_follower_is_unexpected() {
        let deaths = vec![
            Death {
                id: 0,
                tick: 12,
                reason: DeathReason::MissedDeadlines(10),
            },
            death(1, 15),
        ];
        let mut outcome = clean_outcome(3);
        outcome.followers[0] = ProcessEnd {
            status: killed_by(9),
            exited_at_tick: None,
            signalled: Some(LauncherSignal::GraceExpired),
            elsewhere: false,
        };
        outcome.followers[1] = ProcessEnd {
            status: exited(101),
            exited_at_tick: Some(15),
            signalled: None,
            elsewhere: false,
        };
        let r = RunReport::new(&run(3, 40, deaths, leader_joined(), 5, None), &outcome);
        assert_eq!(r.unexpected_deaths, 2);
        assert_eq!(r.deaths[0].reason, "missed 10 deadlines");
        assert!(r.deaths[0].process.contains("hung"), "{:?}", r.deaths[0]);
        assert_eq!(
            r.deaths[1].process,
            "exited with status 101 at tick 15 (see logs/follower-1.log)"
        );
    }

    #[test]
    fn a_leader_death_and_return_are_listed_and_the_death_is_unexpected() {
        let events = vec![
            LeaderEvent {
                tick: 0,
                change: LeaderChange::Joined,
            },
            LeaderEvent {
                tick: 12,
                change: LeaderChange::Died,
            },
            LeaderEvent {
                tick: 30,
                change: LeaderChange::Returned,
            },
        ];
        let mut outcome = clean_outcome(3);
        outcome.leader = Some(ProcessEnd {
            status: killed_by(9),
            exited_at_tick: Some(12),
            signalled: None,
            elsewhere: false,
        });
        let r = RunReport::new(&run(3, 40, vec![], events, 5, None), &outcome);
        assert!(r.deaths.is_empty());
        let what: Vec<(u64, &str, Option<DeathCause>)> = r
            .leader
            .iter()
            .map(|e| (e.tick, e.event.as_str(), e.cause))
            .collect();
        assert_eq!(
            what,
            [
                (0, "joined", None),
                (12, "died", Some(DeathCause::Unexpected)),
                (30, "returned", None)
            ]
        );
        assert!(r.success);
        assert_eq!(r.unexpected_deaths, 1);
        assert_eq!(r.exit_code, exit_code::UNEXPECTED_DEATH);
        let text = r.text();
        assert!(
            text.contains(
                "leader: joined at tick 0; died at tick 12 (UNEXPECTED: killed by SIGKILL from \
                 outside the launcher at tick 12); returned at tick 30, up to the end"
            ),
            "{text}"
        );
        assert_eq!(
            serde_json::to_value(&r).unwrap()["leader"][1]["event"],
            "died"
        );
    }

    #[test]
    fn a_leader_that_never_joined_or_was_stopped_by_ctrl_c() {
        let mut outcome = clean_outcome(2);
        outcome.leader = Some(ProcessEnd {
            status: exited(1),
            exited_at_tick: Some(0),
            signalled: None,
            elsewhere: false,
        });
        let r = RunReport::new(&run(2, 20, vec![], vec![], 5, None), &outcome);
        assert_eq!(r.unexpected_deaths, 1);
        assert!(r.text().contains(
            "leader: never joined at tick 0 (UNEXPECTED: exited with status 1 at tick 0 (see \
             logs/leader.log))"
        ));
        // Ctrl-C: the launcher's SIGTERM made the leader exit; not unexpected.
        let mut outcome = clean_outcome(2);
        outcome.interrupted = true;
        outcome.leader = Some(ProcessEnd {
            status: exited(0),
            exited_at_tick: None,
            signalled: Some(LauncherSignal::Interrupt),
            elsewhere: false,
        });
        let mut events = leader_joined();
        events.push(LeaderEvent {
            tick: 15,
            change: LeaderChange::Exited,
        });
        let r = RunReport::new(&run(2, 20, vec![], events, 5, None), &outcome);
        assert_eq!(r.leader[1].cause, Some(DeathCause::Launcher));
        assert_eq!(r.unexpected_deaths, 0);
        assert_eq!(r.exit_code(true), exit_code::INTERRUPTED);
        // Without a leader there is nothing to say but that.
        let mut outcome = clean_outcome(2);
        outcome.leader = None;
        let r = RunReport::new(&run(2, 20, vec![], vec![], 5, None), &outcome);
        assert!(r.text().contains("  leader: none\n"));
        assert_eq!(r.exit_code, exit_code::OK);
    }

    #[test]
    fn a_swarm_that_never_forms_fails() {
        let rec = run(3, 20, vec![], leader_joined(), 5, Some(0));
        let r = RunReport::new(&rec, &clean_outcome(3));
        assert_eq!(r.failures, ["formation for 3 not reached"]);
        assert_eq!(r.exit_code, exit_code::FORMATION_MISSED);
    }

    #[test]
    fn broadcast_delivery_is_summed_with_the_lowest_follower_and_the_missing_named() {
        let mut r = RunReport::new(
            &run(3, 20, vec![], leader_joined(), 5, None),
            &clean_outcome(3),
        );
        assert!(!r.text().contains("broadcast:"), "no counts, no line");
        r.broadcast_delivery = vec![
            BroadcastDelivery {
                id: 0,
                sent: 10,
                received: 10,
                late: 0,
            },
            BroadcastDelivery {
                id: 1,
                sent: 10,
                received: 8,
                late: 1,
            },
        ];
        let text = r.text();
        assert!(
            text.contains(
                "  broadcast: 18 of 20 frames delivered (90.0%; lowest follower 1 80.0%), 1 late; \
                 no summary from followers 2\n"
            ),
            "{text}"
        );
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["broadcast_delivery"][1]["received"], 8);
        // Read back from the followers' exit summaries; a missing one is left out.
        let dir = std::env::temp_dir().join(format!("sbc-delivery-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("followers")).unwrap();
        std::fs::write(
            crate::supervisor::follower_summary_path(&dir, 1),
            r#"{"broadcast_sent": 7, "broadcast_received": 6, "broadcast_late": 2}"#,
        )
        .unwrap();
        assert_eq!(
            read_delivery(&dir, 3),
            [BroadcastDelivery {
                id: 1,
                sent: 7,
                received: 6,
                late: 2
            }]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_followers_rejected_frames_are_counted_per_follower_and_in_total() {
        let clean = RunReport::new(
            &run(3, 20, vec![], leader_joined(), 5, None),
            &clean_outcome(3),
        );
        assert!(!clean.text().contains("bus:"), "{}", clean.text());
        let mut rec = run(3, 20, vec![], leader_joined(), 5, None);
        rec.summary.follower_rejected_frames = vec![4, 0, 6];
        rec.summary.rejected_actions = 1;
        let r = RunReport::new(&rec, &clean_outcome(3));
        assert_eq!(r.follower_rejected_frames, [4, 0, 6]);
        assert_eq!(r.follower_rejected_frames_total, 10);
        let text = r.text();
        assert!(
            text.contains(
                "  bus: the world refused 1 malformed actions, the launcher 0 malformed states, \
                 the followers 10 malformed broadcast frames (by follower 0: 4, 2: 6; the kinds \
                 are in logs/follower-<id>.log)\n"
            ),
            "{text}"
        );
        // Refused input is reported, not a failure: the receivers kept running.
        assert_eq!((r.success, r.exit_code), (true, exit_code::OK));
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["follower_rejected_frames_total"], 10);
        assert_eq!(
            json["follower_rejected_frames"],
            serde_json::json!([4, 0, 6])
        );
    }

    fn failure(role: Role, at_startup: bool, tick: Option<u64>, error: &str) -> ProcessFailure {
        ProcessFailure {
            role,
            at_startup,
            tick,
            status: "exited with status 1".into(),
            error: error.into(),
        }
    }

    #[test]
    fn followers_are_named_by_ranges() {
        assert_eq!(followers_named(&[3]), "follower 3");
        assert_eq!(followers_named(&[2, 0, 1, 5, 7, 6]), "followers 0-2, 5-7");
    }

    #[test]
    fn identical_failures_are_grouped_in_the_order_they_came() {
        let weights = "detector weights m/d.safetensors: invalid header length";
        let lines = failure_lines(&[
            failure(Role::Follower(1), true, Some(0), weights),
            failure(
                Role::Leader,
                true,
                Some(0),
                "broadcast scheme semantic: gone",
            ),
            failure(Role::Follower(0), true, Some(0), weights),
            failure(Role::Follower(2), true, None, weights),
            failure(Role::Follower(3), false, Some(40), "the world is gone"),
            failure(Role::Follower(4), false, Some(42), "the world is gone"),
            failure(Role::World, false, None, "cannot write the record"),
        ]);
        assert_eq!(
            lines,
            [
                format!("followers 0-2 failed at start-up: {weights}"),
                "the leader failed at start-up: broadcast scheme semantic: gone".to_string(),
                "followers 3-4 failed at ticks 40-42: the world is gone".to_string(),
                "the world failed after the episode: cannot write the record".to_string(),
            ]
        );
    }

    #[test]
    fn a_follower_that_crashed_mid_run_is_listed_first_and_named_as_the_cause() {
        let mut outcome = clean_outcome(3);
        outcome.followers[1] = ProcessEnd {
            status: exited(101),
            exited_at_tick: Some(15),
            signalled: None,
            elsewhere: false,
        };
        let panic = "panicked at follower/src/agent.rs:9: boom";
        outcome.failures = vec![failure(Role::Follower(1), false, Some(15), panic)];
        let rec = run(3, 40, vec![death(1, 15)], leader_joined(), 5, None);
        let r = RunReport::new(&rec, &outcome);
        // The swarm re-formed without it: not a failed run, but an unexpected death.
        assert!(r.success, "{:?}", r.failures);
        assert_eq!(r.exit_code, exit_code::UNEXPECTED_DEATH);
        let text = r.text();
        let line = format!("  follower 1 failed at tick 15: {panic}\n");
        let at = text
            .find(&line)
            .unwrap_or_else(|| panic!("{line:?} not in\n{text}"));
        assert!(at < text.find("formation for 3").unwrap(), "{text}");
        assert!(
            text.ends_with(&format!(
                "result: UNEXPECTED DEATH: follower 1 failed at tick 15: {panic}, every \
                 formation reached (exit 4)"
            )),
            "{text}"
        );
        // Had the survivors not re-formed, the crash would still come first.
        let rec = run(3, 40, vec![death(1, 15)], leader_joined(), 5, Some(15));
        let r = RunReport::new(&rec, &outcome);
        assert_eq!(
            r.exit_code,
            exit_code::FORMATION_MISSED_AND_UNEXPECTED_DEATH
        );
        assert!(
            r.text().ends_with(&format!(
                "result: FAILED: follower 1 failed at tick 15: {panic}; formation for 2 not \
                 reached (exit 5)"
            )),
            "{}",
            r.text()
        );
    }

    #[test]
    fn a_failed_world_is_named_once_with_its_error() {
        let mut outcome = clean_outcome(2);
        outcome.world = ProcessEnd {
            status: exited(1),
            exited_at_tick: Some(3),
            signalled: None,
            elsewhere: false,
        };
        outcome.failures = vec![failure(Role::World, false, Some(3), "iceoryx2: no memory")];
        let r = RunReport::new(&record(), &outcome);
        assert_eq!(
            r.failures,
            ["the world failed at tick 3: iceoryx2: no memory"]
        );
        assert_eq!(r.exit_code, exit_code::FORMATION_MISSED);
    }

    #[test]
    fn an_interrupted_run_says_exit_130_in_its_result() {
        let mut outcome = clean_outcome(2);
        outcome.interrupted = true;
        let r = RunReport::new(&record(), &outcome);
        assert_eq!(r.exit_code, exit_code::INTERRUPTED);
        assert!(r.text().ends_with("interrupted (exit 130)"), "{}", r.text());
    }

    #[test]
    fn a_run_stopped_at_start_up_reports_only_what_failed() {
        let mut outcome = clean_outcome(3);
        outcome.lockstep_started = false;
        outcome.stopped_at_startup = true;
        let weights = "detector weights m/d.safetensors: invalid header length";
        outcome.failures = (0..3)
            .map(|k| failure(Role::Follower(k), true, Some(0), weights))
            .collect();
        let r = StartupReport::new(&SwarmConfig::default_config(), 3, 1, &outcome);
        assert_eq!(r.exit_code, exit_code::STARTUP_FAILED);
        assert_eq!(
            r.text(),
            format!(
                "swarm: 3 followers, seed 1, scheme semantic, channel Awgn 5 dB\n  \
                 followers 0-2 failed at start-up: {weights}\n  stopped at start-up: the \
                 launcher stopped the other processes; the swarm never flew\n  result: FAILED: \
                 followers 0-2 failed at start-up: {weights} (exit 6)"
            )
        );
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["process_failures"][2]["role"]["follower"], 2);
        assert_eq!(json["success"], false);
    }
}
