//! The world process: publish state(t), collect the actions of tick t from every live
//! follower with a deadline, declare followers dead, step, record.
//!
//! Liveness: a follower is dead when iceoryx2 lists its node as dead (same host: its process
//! is gone) or when it misses `missed_deadlines_to_dead` deadlines in a row (any host, e.g.
//! behind a tunnel). On every missed deadline the world re-publishes state(t): a heartbeat
//! that keeps the others from timing out and lets a late joiner catch up. A dead id flies
//! again when a new process asks to (`ActionMode::JOIN`) and the identity rules
//! (`crate::speakers`) admit it: it takes off at rest at its return spot at the end of the
//! tick, and the pattern grows for the larger size.

use crate::formation::formation_error;
use crate::leader_watch::LeaderMonitor;
use crate::record::{
    Death, DeathReason, EndReason, Frame, LeaderChange, LeaderEvent, LockstepTiming, Return,
    RunRecord, WorldSummary, RECORD_FORMAT,
};
use crate::scenario::{Scenario, ScenarioError};
use crate::sim::Sim;
use crate::speakers::{Speaker, Speakers, Verdict};
use ipc_types::rejections::Rejections;
use ipc_types::services::{follower_node_name, list_nodes, PublisherId};
use ipc_types::stamp::now_ns;
use ipc_types::world_state::{STATE_FLAG_DONE, STATE_FLAG_ROLL_CALL};
use ipc_types::{
    ActionMode, FollowerAction, Instance, IpcError, SwarmConfig, SwarmNode, WorldState,
    FORMAT_VERSION, MAX_FOLLOWERS, MAX_OBSTACLES,
};
use nalgebra::Vector2;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tracing::{debug, info, info_span, warn};

/// What the world process is asked to run.
#[derive(Debug, Clone)]
pub struct WorldArgs {
    /// Swarm instance.
    pub instance: Instance,
    /// Followers in the episode (ids `0..followers`).
    pub followers: usize,
    /// Scenario seed.
    pub seed: u64,
    /// Episode cap override (default `lockstep.max_ticks`).
    pub max_ticks: Option<u64>,
}

/// Why the world could not run.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// Shared-memory communication failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The scenario could not be drawn.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Some followers never answered the first state.
    #[error("followers {missing:?} did not answer within the start-up timeout of {timeout_ms} ms")]
    Startup {
        missing: Vec<usize>,
        timeout_ms: u64,
    },
    /// The request exceeds the wire limits.
    #[error("{what}: {got} exceeds the wire limit of {limit}")]
    Limit {
        what: &'static str,
        got: usize,
        limit: usize,
    },
}

/// Builds the wire state of the episode at its current tick.
pub fn wire_state(sim: &Sim, flags: u32) -> WorldState {
    let mut s = WorldState {
        format_version: FORMAT_VERSION,
        n_followers: sim.n_followers() as u32,
        tick: sim.tick,
        stamp_ns: now_ns(),
        scenario_seed: sim.scenario.seed,
        formation_size: sim.formation_size() as u32,
        n_obstacles: sim.obstacles().len() as u32,
        flags,
        target: sim.scenario.target,
        ..Default::default()
    };
    for (i, b) in sim.bodies.iter().enumerate() {
        s.alive[i] = sim.alive[i] as u8;
        s.pos[i] = [b.pos.x, b.pos.y];
        s.vel[i] = [b.vel.x, b.vel.y];
    }
    for (k, o) in sim.obstacles().iter().enumerate() {
        s.obstacles[k] = [o.pos[0], o.pos[1], o.radius];
    }
    s
}

/// The record of the current tick: the state published at `stamp_ns`, what the followers
/// answered (`modes`) and the accelerations the world steps with.
fn frame(
    sim: &Sim,
    stamp_ns: u64,
    modes: &[u32],
    accel: &[Vector2<f64>],
    corrections: &[f32],
) -> Frame {
    let live = sim.live_positions();
    Frame {
        tick: sim.tick,
        stamp_ns,
        pos: sim.bodies.iter().map(|b| [b.pos.x, b.pos.y]).collect(),
        vel: sim.bodies.iter().map(|b| [b.vel.x, b.vel.y]).collect(),
        alive: sim.alive.clone(),
        formation_error: formation_error(
            &live,
            sim.scenario.target(),
            crate::formation::Shape::of(&sim.config().formation),
        ),
        modes: modes.to_vec(),
        reward: sim.rewards().iter().map(|r| r.total()).sum(),
        accel: accel.iter().map(|a| [a.x, a.y]).collect(),
        corrections: corrections.to_vec(),
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// Stamps the leader changes seen since the last call with `tick`, logs and records them.
fn stamp_leader_changes(leader: &LeaderMonitor, tick: u64, events: &mut Vec<LeaderEvent>) {
    for change in leader.take() {
        match change {
            LeaderChange::Joined => info!("leader up"),
            LeaderChange::Returned => info!("leader back"),
            LeaderChange::Died => warn!("leader died (its node is dead)"),
            LeaderChange::Exited => warn!("leader exited while the episode ran"),
        }
        events.push(LeaderEvent { tick, change });
    }
}

/// Ticks within which a request to return still counts: a joiner answers the state it saw,
/// and a fast world may have stepped a few times before the request arrives.
const RETURN_WINDOW_TICKS: u64 = 20;

/// The actions of one tick as they come in.
struct TickActions {
    pending: BTreeSet<usize>,
    accel: Vec<Vector2<f64>>,
    modes: Vec<u32>,
    corrections: Vec<f32>,
}

/// Everything the world keeps about the followers over the episode, beside the physics.
struct Bookkeeping {
    n: usize,
    misses: Vec<u32>,
    deaths: Vec<Death>,
    returns: Vec<Return>,
    /// Dead ids a new process asked to fly again, with its speaker (admitted at the end of
    /// the tick if a clear spot exists).
    joiners: Vec<(usize, Speaker<PublisherId>)>,
    speakers: Speakers<PublisherId>,
    bad_actions: Rejections,
    follower_rejected_frames: Vec<u64>,
    follower_dropped_frames: Vec<u64>,
    /// Every action that completed its tick: its publish -> the world's drain (the action's
    /// own stamp; one clock on one machine, simulated hosts included).
    action_hops_us: Vec<f64>,
}

impl Bookkeeping {
    fn new(n: usize, max_ticks: u64) -> Self {
        Self {
            n,
            misses: vec![0; n],
            deaths: Vec::new(),
            returns: Vec::new(),
            joiners: Vec::new(),
            speakers: Speakers::new(n),
            bad_actions: Rejections::new("action"),
            follower_rejected_frames: vec![0; n],
            follower_dropped_frames: vec![0; n],
            action_hops_us: Vec::with_capacity(max_ticks as usize * n),
        }
    }

    /// Takes one action off the bus for the tick being collected: validated, its speaker
    /// judged, its counts kept; a live follower's answer completes its part of the tick
    /// (during the roll call its `READY`, after it only a real answer), a dead id's request
    /// to return is noted.
    fn take(
        &mut self,
        origin: PublisherId,
        a: FollowerAction,
        tick: u64,
        roll_call: bool,
        now: &mut TickActions,
    ) {
        if let Err(e) = a.validate(self.n as u32) {
            self.bad_actions.record(&e);
            return;
        }
        let id = a.id as usize;
        // Only the process that answers for a follower speaks for it.
        let verdict = match self.speakers.admit(id, a.tick, origin, a.incarnation) {
            Ok(v) => v,
            Err(e) => {
                self.bad_actions.record(&e);
                return;
            }
        };
        match verdict {
            Verdict::Late => {
                debug!(
                    agent = id,
                    got = a.tick,
                    "late action of a dead follower ignored"
                );
                return;
            }
            Verdict::MayReturn => {
                let recent = a.tick <= tick && tick - a.tick <= RETURN_WINDOW_TICKS;
                if ActionMode(a.mode).has(ActionMode::JOIN)
                    && recent
                    && !self.joiners.iter().any(|(j, _)| *j == id)
                {
                    self.joiners.push((
                        id,
                        Speaker {
                            origin,
                            incarnation: a.incarnation,
                        },
                    ));
                }
                return;
            }
            Verdict::Speaks => {}
        }
        // Cumulative on the follower's side: the largest is the newest, whatever order
        // actions (and heartbeat re-sends) arrive in.
        self.follower_rejected_frames[id] =
            self.follower_rejected_frames[id].max(u64::from(a.rejected_frames));
        self.follower_dropped_frames[id] =
            self.follower_dropped_frames[id].max(u64::from(a.dropped_frames));
        if a.tick != tick {
            debug!(agent = id, got = a.tick, "stale action ignored");
            return;
        }
        if ActionMode(a.mode).has(ActionMode::READY) != roll_call {
            // A roll-call answer re-sent after the roll call ended, or an action before it.
            debug!(agent = id, roll_call, "answer of the other phase ignored");
            return;
        }
        if roll_call {
            now.pending.remove(&id);
            return;
        }
        if now.pending.remove(&id) {
            self.action_hops_us
                .push(now_ns().saturating_sub(a.stamp_ns) as f64 / 1e3);
            now.accel[id] = Vector2::new(a.accel[0], a.accel[1]);
            now.modes[id] = a.mode;
            now.corrections[id] = a.safety_correction;
            self.misses[id] = 0;
        }
    }

    /// After a missed deadline: which of the still pending followers are dead (their node
    /// is, or they missed `k_dead` deadlines in a row; at start-up only the first counts).
    fn declare_dead(
        &mut self,
        sim: &mut Sim,
        now: &mut TickActions,
        dead_nodes: &[String],
        present: &[PublisherId],
        k_dead: u32,
    ) {
        let tick = sim.tick;
        let in_startup = tick == 0;
        let mut declared = Vec::new();
        for &id in &now.pending {
            let reason = if dead_nodes.contains(&follower_node_name(id)) {
                Some(DeathReason::NodeDead)
            } else if !in_startup {
                self.misses[id] += 1;
                (self.misses[id] >= k_dead).then_some(DeathReason::MissedDeadlines(self.misses[id]))
            } else {
                None
            };
            if let Some(reason) = reason {
                declared.push((id, reason));
            }
        }
        for (id, reason) in declared {
            warn!(
                agent = id,
                ?reason,
                formation_size = sim.formation_size() - 1,
                "follower declared dead"
            );
            now.pending.remove(&id);
            sim.kill(id);
            self.speakers.died(id, present.to_vec());
            self.deaths.push(Death { id, tick, reason });
        }
    }

    /// Lets the dead ids that asked to fly again take off, each at its return spot; one
    /// with no clear spot keeps asking.
    fn admit_returns(&mut self, sim: &mut Sim) {
        for (id, who) in std::mem::take(&mut self.joiners) {
            if sim.alive[id] {
                continue;
            }
            let Some(at) = sim.return_spot(id) else {
                warn!(
                    agent = id,
                    "no clear spot to take off from: the return waits"
                );
                continue;
            };
            sim.revive(id, at);
            self.speakers.returned(id, who.origin, who.incarnation);
            self.misses[id] = 0;
            info!(
                agent = id,
                process = format_args!("{:08x}", who.incarnation),
                at = ?[at.x, at.y],
                formation_size = sim.formation_size(),
                "follower returned"
            );
            self.returns.push(Return {
                id,
                tick: sim.tick,
                incarnation: who.incarnation,
                at: [at.x, at.y],
            });
        }
    }
}

/// Runs one episode over iceoryx2 until the cap, until every follower is gone, or until
/// `stop` is raised. Returns the recorded run.
pub fn run(
    cfg: &SwarmConfig,
    args: &WorldArgs,
    stop: &AtomicBool,
) -> Result<RunRecord, WorldError> {
    let n = args.followers;
    if n > MAX_FOLLOWERS {
        return Err(WorldError::Limit {
            what: "followers",
            got: n,
            limit: MAX_FOLLOWERS,
        });
    }
    if cfg.scenario.n_obstacles > MAX_OBSTACLES {
        return Err(WorldError::Limit {
            what: "obstacles",
            got: cfg.scenario.n_obstacles,
            limit: MAX_OBSTACLES,
        });
    }
    let max_ticks = args.max_ticks.unwrap_or(cfg.lockstep.max_ticks);
    let scenario = Scenario::generate(cfg, args.seed, n)?;
    let mut sim = Sim::new(cfg, scenario.clone());
    let node = SwarmNode::create(&args.instance, "world")?;
    let states = node.world_state_outbox()?;
    let actions = node.action_inbox()?;
    let leader = LeaderMonitor::start(&args.instance);
    let mut leader_events: Vec<LeaderEvent> = Vec::new();
    info!(
        instance = args.instance.as_str(),
        followers = n,
        seed = args.seed,
        target = ?scenario.target,
        obstacles = scenario.obstacles.len(),
        max_ticks,
        "world up; waiting for followers"
    );

    let deadline = Duration::from_millis(cfg.lockstep.action_deadline_ms);
    let startup_timeout = Duration::from_millis(cfg.lockstep.startup_timeout_ms);
    let k_dead = cfg.lockstep.missed_deadlines_to_dead;
    let pace =
        (cfg.lockstep.pace_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / cfg.lockstep.pace_hz));
    let mut frames: Vec<Frame> = Vec::with_capacity(max_ticks as usize + 1);
    let mut round_trips_us: Vec<f64> = Vec::with_capacity(max_ticks as usize);
    let mut fallback_ticks = 0u64;
    let mut book = Bookkeeping::new(n, max_ticks);
    let started = Instant::now();
    let mut loop_start = None;
    let end;
    // State 0 goes out twice: first as the roll call, then, once every follower answered
    // it, as the first tick (see `STATE_FLAG_ROLL_CALL`).
    let mut roll_call = true;

    'episode: loop {
        let tick = sim.tick;
        let _span = info_span!("tick", tick, roll_call).entered();
        let published = Instant::now();
        let flags = if roll_call { STATE_FLAG_ROLL_CALL } else { 0 };
        let state = wire_state(&sim, flags);
        let stamp_ns = state.stamp_ns;
        states.send(state)?;
        let mut now = TickActions {
            pending: sim.alive_ids().into_iter().collect(),
            accel: vec![Vector2::zeros(); n],
            modes: vec![0; n],
            corrections: vec![0.0; n],
        };
        let mut window = Instant::now();
        while !now.pending.is_empty() {
            if stop.load(Ordering::Relaxed) {
                end = EndReason::Stopped;
                break 'episode;
            }
            let left = deadline.saturating_sub(window.elapsed());
            // (The inbox never hands the listener a zero timeout.)
            actions.wait(left)?;
            for (origin, a) in actions.drain_with_origin()? {
                book.take(origin, a, tick, roll_call, &mut now);
            }
            if now.pending.is_empty() || window.elapsed() < deadline {
                continue;
            }
            // Deadline missed: liveness check, then heartbeat.
            let nodes = list_nodes(&args.instance).unwrap_or_else(|e| {
                warn!(error = %e, "cannot list nodes");
                Default::default()
            });
            // Before the clean-up below removes a dead leader's node.
            leader.observe(&nodes);
            let present = actions.publishers();
            book.declare_dead(&mut sim, &mut now, &nodes.dead, &present, k_dead);
            if tick == 0 && !now.pending.is_empty() && started.elapsed() > startup_timeout {
                return Err(WorldError::Startup {
                    missing: now.pending.into_iter().collect(),
                    timeout_ms: cfg.lockstep.startup_timeout_ms,
                });
            }
            // Any dead node, also an unnamed one (a SIGKILLed tunnel): its clean-up removes
            // its publishers.
            if !nodes.dead.is_empty() {
                let cleaned = node.cleanup_dead_nodes();
                debug!(cleaned, "cleaned up dead nodes");
            }
            // The ids bound to a publisher that is gone (cleaned up above, or by any node
            // created since, e.g. the restarted tunnel's) are free for their process's next
            // publisher.
            let present = actions.publishers();
            for id in book.speakers.release_gone(|o| present.contains(o)) {
                warn!(
                    agent = id,
                    "the publisher bound to this follower is gone: its process may bind the next"
                );
            }
            if !now.pending.is_empty() {
                debug!(waiting_for = ?now.pending, "deadline missed; re-publishing state");
                states.send(wire_state(&sim, flags))?;
            }
            window = Instant::now();
        }
        if roll_call {
            info!(
                elapsed_ms = started.elapsed().as_millis() as u64,
                "every follower answered the roll call; state 0 follows"
            );
            roll_call = false;
            continue;
        }
        if tick == 0 {
            info!(
                elapsed_ms = started.elapsed().as_millis() as u64,
                "every follower answered; lockstep starts"
            );
            loop_start = Some(Instant::now());
        } else {
            round_trips_us.push(published.elapsed().as_secs_f64() * 1e6);
        }
        // Those that asked in time for this tick fly from the next state on; their frame
        // shows them at rest where they take off.
        book.admit_returns(&mut sim);
        fallback_ticks += now
            .modes
            .iter()
            .filter(|m| ActionMode(**m).has(ActionMode::FALLBACK))
            .count() as u64;
        stamp_leader_changes(&leader, tick, &mut leader_events);
        frames.push(frame(
            &sim,
            stamp_ns,
            &now.modes,
            &now.accel,
            &now.corrections,
        ));
        if sim.formation_size() == 0 {
            end = EndReason::AllDead;
            break;
        }
        sim.step(&now.accel);
        if sim.tick >= max_ticks {
            end = EndReason::MaxTicks;
            break;
        }
        if let Some(p) = pace {
            std::thread::sleep(p.saturating_sub(published.elapsed()));
        }
    }

    // What changed since the last tick's stamp still belongs to the episode; what happens
    // after the final state (the leader exiting on it) does not.
    stamp_leader_changes(&leader, sim.tick, &mut leader_events);
    drop(leader);
    // The final state tells everyone to exit; history 1 keeps it for late readers.
    let done = wire_state(&sim, STATE_FLAG_DONE);
    let last = frame(
        &sim,
        done.stamp_ns,
        &vec![0; n],
        &vec![Vector2::zeros(); n],
        &vec![0.0; n],
    );
    if frames.last().map(|f| f.tick) != Some(last.tick) {
        frames.push(last);
    }
    if let Err(e) = states.send(done) {
        warn!(error = %e, "could not publish the final state");
    }

    let wall_s = loop_start.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
    let mut sorted = round_trips_us.clone();
    sorted.sort_by(f64::total_cmp);
    book.action_hops_us.sort_by(f64::total_cmp);
    let timing = LockstepTiming {
        round_trip_us_max: sorted.last().copied().unwrap_or(0.0),
        over_50ms: sorted.iter().filter(|&&r| r > 50e3).count() as f64 / sorted.len().max(1) as f64,
        action_hop_us_p50: percentile(&book.action_hops_us, 0.5),
        action_hop_us_p99: percentile(&book.action_hops_us, 0.99),
        action_drains_without_wakeup: actions.found_without_wakeup(),
    };
    info!(?timing, "lockstep timing");
    let summary = WorldSummary {
        ticks: sim.tick,
        n_followers: n,
        alive_at_end: sim.formation_size(),
        end,
        wall_s,
        ticks_per_s: if wall_s > 0.0 {
            sim.tick as f64 / wall_s
        } else {
            0.0
        },
        round_trip_us_mean: sorted.iter().sum::<f64>() / sorted.len().max(1) as f64,
        round_trip_us_p50: percentile(&sorted, 0.5),
        round_trip_us_p99: percentile(&sorted, 0.99),
        timing,
        stats: sim.stats,
        fallback_ticks,
        rejected_actions: book.bad_actions.total(),
        follower_rejected_frames: book.follower_rejected_frames,
        follower_dropped_frames: book.follower_dropped_frames,
    };
    if book.bad_actions.total() > 0 {
        info!(by_kind = %book.bad_actions.by_kind(), "rejected actions");
    }
    Ok(RunRecord {
        format: RECORD_FORMAT,
        instance: args.instance.as_str().to_string(),
        config: cfg.clone(),
        scenario,
        frames,
        deaths: book.deaths,
        returns: book.returns,
        leader_events,
        summary,
    })
}
