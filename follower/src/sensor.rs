//! The follower's sensor model: the only code that reads ground truth.
//!
//! From the world state it keeps what a low-altitude UAV can know by itself: its own
//! position and velocity (GNSS/IMU), the neighbours and obstacles within the observation
//! radius (relative, as an onboard sensor measures them), the target's relative position
//! (mission data), and the swarm membership (formation size and its own rank among the live
//! ids: the swarm's membership service).

use ipc_types::world_state::StateError;
use ipc_types::{SwarmConfig, WorldState};
use nalgebra::Vector2;

/// An obstacle as a follower believes it: centre and radius in world metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleEstimate {
    /// Centre, world metres.
    pub center: Vector2<f64>,
    /// Radius, metres.
    pub radius: f64,
}

/// A neighbour within the observation radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Its id.
    pub id: usize,
    /// Its position minus ours.
    pub rel_pos: Vector2<f64>,
    /// Its velocity minus ours.
    pub rel_vel: Vector2<f64>,
}

/// What one follower observes at one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalObservation {
    /// Our id.
    pub id: usize,
    /// World tick.
    pub tick: u64,
    /// Own position.
    pub pos: Vector2<f64>,
    /// Own velocity.
    pub vel: Vector2<f64>,
    /// Neighbours within the observation radius, nearest first.
    pub neighbours: Vec<Neighbour>,
    /// Obstacles whose edge lies within the observation radius (exact: local sensing).
    pub local_obstacles: Vec<ObstacleEstimate>,
    /// Target minus own position.
    pub target_rel: Vector2<f64>,
    /// Live followers (the pattern to form).
    pub formation_size: usize,
    /// Our index among the live ids in ascending order: our slot in the pattern.
    pub rank: usize,
}

/// Why no observation could be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorError {
    /// The state is malformed.
    #[error(transparent)]
    State(#[from] StateError),
    /// We are not (or no longer) alive in this state.
    #[error("follower {id} is not alive in the world state of tick {tick}")]
    NotAlive { id: usize, tick: u64 },
}

/// Builds follower `id`'s observation from ground truth.
pub fn observe(
    cfg: &SwarmConfig,
    state: &WorldState,
    id: usize,
) -> Result<LocalObservation, SensorError> {
    state.validate()?;
    if !state.is_alive(id) {
        return Err(SensorError::NotAlive {
            id,
            tick: state.tick,
        });
    }
    let v2 = |a: [f64; 2]| Vector2::new(a[0], a[1]);
    let pos = v2(state.pos[id]);
    let vel = v2(state.vel[id]);
    let r_obs = cfg.sensor.observation_radius;
    let mut neighbours: Vec<Neighbour> = state
        .alive_ids()
        .filter(|&j| j != id)
        .map(|j| Neighbour {
            id: j,
            rel_pos: v2(state.pos[j]) - pos,
            rel_vel: v2(state.vel[j]) - vel,
        })
        .filter(|n| n.rel_pos.norm() <= r_obs)
        .collect();
    neighbours.sort_by(|a, b| a.rel_pos.norm().total_cmp(&b.rel_pos.norm()));
    let local_obstacles = state.obstacles[..state.n_obstacles as usize]
        .iter()
        .map(|o| ObstacleEstimate {
            center: Vector2::new(o[0], o[1]),
            radius: o[2],
        })
        .filter(|o| (o.center - pos).norm() - o.radius <= r_obs)
        .collect();
    let rank = state.alive_ids().take_while(|&j| j < id).count();
    Ok(LocalObservation {
        id,
        tick: state.tick,
        pos,
        vel,
        neighbours,
        local_obstacles,
        target_rel: v2(state.target) - pos,
        formation_size: state.formation_size as usize,
        rank,
    })
}

/// Local obstacles plus the broadcast ones not already seen locally (within
/// `fusion_distance` of a local one). Local sensing is exact, so it wins.
pub fn fuse(
    local: &[ObstacleEstimate],
    broadcast: &[ObstacleEstimate],
    fusion_distance: f64,
) -> Vec<ObstacleEstimate> {
    let mut out = local.to_vec();
    for b in broadcast {
        if local
            .iter()
            .all(|l| (l.center - b.center).norm() > fusion_distance)
        {
            out.push(*b);
        }
    }
    out
}

/// The obstacles a follower has sensed locally since the episode began. Obstacles are
/// static and local sensing is exact, so what was seen stays true; the route planner needs
/// it (a follower that forgets a wall once it is out of range turns back toward it: measured
/// with the local-only view, no wall episode reached the formation).
#[derive(Debug, Clone, Default)]
pub struct ObstacleMemory {
    known: Vec<ObstacleEstimate>,
}

impl ObstacleMemory {
    /// At most this many remembered obstacles (the oldest go first): bounds the planner's work.
    pub const CAPACITY: usize = 32;

    /// Adds this tick's local obstacles; one within `fusion_distance` of a remembered one
    /// replaces it.
    pub fn remember(&mut self, local: &[ObstacleEstimate], fusion_distance: f64) {
        for l in local {
            match self
                .known
                .iter_mut()
                .find(|k| (k.center - l.center).norm() <= fusion_distance)
            {
                Some(k) => *k = *l,
                None => {
                    if self.known.len() == Self::CAPACITY {
                        self.known.remove(0);
                    }
                    self.known.push(*l);
                }
            }
        }
    }

    /// What the route is planned around: the remembered obstacles plus those of `current`
    /// (this tick's view) that none of them explains. Sensed positions win over broadcast
    /// ones: a decoded wall piece 0.2 m off its sensed position opened a gap between it and
    /// its neighbour whenever the follower moved out of sensing range, and the route flipped
    /// between the wall's two ends every few ticks (three SemanticBC wall episodes at 10 dB
    /// never formed, `swarm eval formation`, before this order).
    pub fn with(
        &self,
        current: &[ObstacleEstimate],
        fusion_distance: f64,
    ) -> Vec<ObstacleEstimate> {
        fuse(&self.known, current, fusion_distance)
    }

    /// One tick of the route's map: remembers this tick's `local` obstacles, then returns
    /// [`Self::with`] `current`. Every caller does both in this order (a map planned before
    /// remembering would miss what was sensed this tick).
    pub fn route_map(
        &mut self,
        local: &[ObstacleEstimate],
        current: &[ObstacleEstimate],
        fusion_distance: f64,
    ) -> Vec<ObstacleEstimate> {
        self.remember(local, fusion_distance);
        self.with(current, fusion_distance)
    }

    /// The remembered obstacles.
    pub fn known(&self) -> &[ObstacleEstimate] {
        &self.known
    }
}

/// The broadcast's obstacles accumulated over frames. Each frame comes through fresh channel
/// noise, so a single frame's detections flicker (a wall piece found in one frame, merged
/// with its neighbour in the next); steering by the newest frame alone made the route jump
/// between a wall's ends, and the SemanticBC followers hit walls in 26-44% of the wall
/// episodes (`swarm eval formation`, before this filter) while the same policy on
/// steady estimates did not. Obstacles are static, so a detection is believed once it has
/// been seen in recent frames, and its position is the running mean of its sightings.
/// Measured (wall layout, N = 6, 5 dB, 20 episodes, the retrained-before-misses policy):
/// episodes with a contact 35% with the newest frame alone, 25% with a three-frame
/// confirmation, 10% with two frames and kept tracks.
///
/// The fusion rule (issue 21), each part for a failure `swarm eval belief` showed on walls:
/// - **contradicted tracks are dropped**: a believed track loses weight in every frame that
///   finds obstacles but none near it, and goes once its weight falls below
///   [`Self::DROP`] (about ten such frames in a row for an obstacle seen in most frames; a
///   box that merged two wall pieces in a few frames is not believed for ever). A frame
///   that finds nothing at all contradicts nothing: it says more about the channel (a deep
///   fade) than about the scene, so it leaves every weight as it was;
/// - **duplicates are merged**: two tracks closer than half their radii's sum cannot be
///   two obstacles (obstacles do not overlap), so they become one, at the mean of their
///   sightings;
/// - **a believed track too close to another to be a second obstacle goes**: two
///   non-overlapping obstacles are at least their radii's sum apart, and a detection's
///   centre is off by 0.09 m at p95, so two believed tracks closer than
///   [`Self::EXCLUSION_SHARE`] of that sum (0.375 m for two 0.25 m obstacles) are one
///   obstacle and a misplaced second box; the track with less weight (seen less often) is
///   dropped. On walls the detector puts such a second box 0.31-0.40 m from a real piece in
///   two or three frames of five (after 5 frames at AWGN 0 dB: precision 0.987 -> 0.995,
///   `swarm eval belief`, docs/experiments/detector.md);
/// - a moving estimate converges: a track's position is the running mean of its last
///   [`Self::MEAN_WINDOW`] sightings, so it follows a detection that moves within the
///   fusion distance.
#[derive(Debug, Clone, Default)]
pub struct BroadcastTracks {
    tracks: Vec<Track>,
}

#[derive(Debug, Clone)]
struct Track {
    estimate: ObstacleEstimate,
    /// Believed (weight reached [`BroadcastTracks::CONFIRM`] and has not fallen below
    /// [`BroadcastTracks::DROP`] since).
    confirmed: bool,
    /// Sightings, each frame's weight decayed by [`BroadcastTracks::DECAY`].
    weight: f64,
    /// Sightings averaged into the position (capped: a slow drift still follows).
    sightings: f64,
}

impl BroadcastTracks {
    /// Per-frame decay of a track's weight: an obstacle seen in every frame settles at 5.
    pub const DECAY: f64 = 0.8;
    /// Weight from which a track is believed: two frames in a row (0.8 + 1), or e.g. three
    /// of five.
    pub const CONFIRM: f64 = 1.5;
    /// A believed track whose weight falls below this is dropped: from the 5 of an
    /// obstacle seen in every frame that takes 11 contradicting frames in a row, from a
    /// fresh confirmation (1.8) 6.
    pub const DROP: f64 = 0.5;
    /// Unbelieved tracks below this weight are dropped.
    const FORGET: f64 = 0.05;
    /// At most this many tracks (the weakest go first).
    pub const CAPACITY: usize = 64;
    /// The running mean weighs a new sighting at least 1 / this.
    pub const MEAN_WINDOW: f64 = 10.0;
    /// Two tracks closer than this share of their radii's sum are one obstacle.
    pub const MERGE_SHARE: f64 = 0.5;
    /// Two believed tracks closer than this share of their radii's sum cannot both be
    /// obstacles: the one with less weight is dropped. Above [`Self::MERGE_SHARE`] (those
    /// are one obstacle seen twice, averaged) and below 1 less two p95 centre errors of a
    /// wall piece's neighbours (0.4 m of the 0.5 m sum measured between real neighbours).
    pub const EXCLUSION_SHARE: f64 = 0.75;

    /// Takes one frame's detections; each joins the nearest unmatched track within
    /// `fusion_distance` or starts one; then contradicted tracks go and duplicates merge.
    pub fn update(&mut self, detections: &[ObstacleEstimate], fusion_distance: f64) {
        if detections.is_empty() {
            return;
        }
        for t in &mut self.tracks {
            t.weight *= Self::DECAY;
        }
        let mut matched = vec![false; self.tracks.len()];
        for d in detections {
            let nearest = self
                .tracks
                .iter()
                .enumerate()
                .filter(|(i, t)| {
                    !matched[*i] && (t.estimate.center - d.center).norm() <= fusion_distance
                })
                .min_by(|a, b| {
                    let da = (a.1.estimate.center - d.center).norm();
                    let db = (b.1.estimate.center - d.center).norm();
                    da.total_cmp(&db)
                })
                .map(|(i, _)| i);
            match nearest {
                Some(i) => {
                    let t = &mut self.tracks[i];
                    t.sightings = (t.sightings + 1.0).min(Self::MEAN_WINDOW);
                    let k = 1.0 / t.sightings;
                    t.estimate.center += (d.center - t.estimate.center) * k;
                    t.estimate.radius += (d.radius - t.estimate.radius) * k;
                    t.weight += 1.0;
                    t.confirmed |= t.weight >= Self::CONFIRM;
                    matched[i] = true;
                }
                None => {
                    self.tracks.push(Track {
                        estimate: *d,
                        confirmed: false,
                        weight: 1.0,
                        sightings: 1.0,
                    });
                    matched.push(true);
                }
            }
        }
        self.tracks.retain(|t| {
            let floor = if t.confirmed {
                Self::DROP
            } else {
                Self::FORGET
            };
            t.weight >= floor
        });
        self.merge_duplicates();
        self.drop_excluded();
        if self.tracks.len() > Self::CAPACITY {
            self.tracks.sort_by(|a, b| {
                (b.confirmed, b.weight)
                    .partial_cmp(&(a.confirmed, a.weight))
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            self.tracks.truncate(Self::CAPACITY);
        }
    }

    /// Merges every pair of tracks closer than [`Self::MERGE_SHARE`] of their radii's sum
    /// into one: position and radius weighted by sightings, weights added, believed if
    /// either was.
    fn merge_duplicates(&mut self) {
        let mut i = 0;
        while i < self.tracks.len() {
            let mut j = i + 1;
            while j < self.tracks.len() {
                let (a, b) = (&self.tracks[i], &self.tracks[j]);
                let limit = Self::MERGE_SHARE * (a.estimate.radius + b.estimate.radius);
                if (a.estimate.center - b.estimate.center).norm() < limit {
                    let b = self.tracks.swap_remove(j);
                    let a = &mut self.tracks[i];
                    let share = b.sightings / (a.sightings + b.sightings);
                    a.estimate.center += (b.estimate.center - a.estimate.center) * share;
                    a.estimate.radius += (b.estimate.radius - a.estimate.radius) * share;
                    a.sightings = (a.sightings + b.sightings).min(Self::MEAN_WINDOW);
                    a.weight += b.weight;
                    a.confirmed |= b.confirmed || a.weight >= Self::CONFIRM;
                    // The merged track may now be near one already passed over.
                    j = i + 1;
                } else {
                    j += 1;
                }
            }
            i += 1;
        }
    }

    /// Of every two believed tracks closer than [`Self::EXCLUSION_SHARE`] of their radii's
    /// sum, drops the one with less weight (on a tie the later one).
    fn drop_excluded(&mut self) {
        let mut gone = vec![false; self.tracks.len()];
        for i in 0..self.tracks.len() {
            for j in i + 1..self.tracks.len() {
                let (a, b) = (&self.tracks[i], &self.tracks[j]);
                if gone[i] || gone[j] || !(a.confirmed && b.confirmed) {
                    continue;
                }
                let limit = Self::EXCLUSION_SHARE * (a.estimate.radius + b.estimate.radius);
                if (a.estimate.center - b.estimate.center).norm() < limit {
                    gone[if a.weight >= b.weight { j } else { i }] = true;
                }
            }
        }
        let mut k = 0;
        self.tracks.retain(|_| {
            k += 1;
            !gone[k - 1]
        });
    }

    /// The believed obstacles.
    pub fn confirmed(&self) -> Vec<ObstacleEstimate> {
        self.tracks
            .iter()
            .filter(|t| t.confirmed)
            .map(|t| t.estimate)
            .collect()
    }
}

/// Which broadcast frames a follower decodes. Decoding and detecting is almost all of a
/// follower's CPU per tick (`swarm bench lockstep`), and the obstacles are static: once
/// the believed obstacles have stopped changing, a frame every few ticks keeps them as
/// current as every frame would. So while the belief is unsettled every new frame is
/// decoded; once `settle_frames` decoded frames in a row left it unchanged (the same
/// number of believed obstacles, none moved more than `settle_distance`), only one frame
/// in `settled_decode_every` ticks is; any change of the belief makes it unsettled again.
/// `settled_decode_every = 1` decodes every frame (the behaviour before the gate).
/// Followers settle at about the same tick; each one's first settled decode is put off by
/// its own phase (`id mod settled_decode_every` ticks) so that they do not all decode on
/// the same tick ever after (at 64 followers that tick took 64 decodes: the round trip's
/// p99).
/// A frame that is skipped still proves the broadcast alive (it passed every check short
/// of decoding), so skipping never sends a follower into the fallback.
#[derive(Debug, Clone)]
pub struct DecodeGate {
    settle_frames: u32,
    settle_distance: f64,
    settled_every: u64,
    phase: u64,
    /// Decoded frames in a row that left the belief unchanged.
    unchanged: u32,
    /// The tick from which a settled gate decodes the next frame.
    next_due: u64,
    last_belief: Vec<ObstacleEstimate>,
    skipped: u64,
}

impl DecodeGate {
    /// The gate `broadcast` configures for follower `id`.
    pub fn from_config(cfg: &SwarmConfig, id: usize) -> Self {
        let b = &cfg.broadcast;
        Self::new(
            b.settle_frames,
            b.settle_distance,
            b.settled_decode_every,
            id as u64,
        )
    }

    /// A gate settling after `settle_frames` unchanged frames (tolerance `settle_distance`
    /// metres), then decoding every `settled_every` ticks, the first time `phase mod
    /// settled_every` ticks later.
    pub fn new(settle_frames: u32, settle_distance: f64, settled_every: u64, phase: u64) -> Self {
        let settled_every = settled_every.max(1);
        Self {
            settle_frames,
            settle_distance,
            settled_every,
            phase: phase % settled_every,
            unchanged: 0,
            next_due: 0,
            last_belief: Vec::new(),
            skipped: 0,
        }
    }

    /// Whether the belief has settled.
    pub fn settled(&self) -> bool {
        self.unchanged >= self.settle_frames
    }

    /// Whether a new frame arriving at `tick` is worth decoding; a `false` is counted.
    pub fn wants(&mut self, tick: u64) -> bool {
        let due = !self.settled() || tick >= self.next_due;
        if !due {
            self.skipped += 1;
        }
        due
    }

    /// Frames not decoded so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Records a decoded frame of `tick` and the belief after it.
    pub fn decoded(&mut self, tick: u64, belief: &[ObstacleEstimate]) {
        let same = belief.len() == self.last_belief.len()
            && belief.iter().all(|b| {
                self.last_belief
                    .iter()
                    .any(|o| (o.center - b.center).norm() <= self.settle_distance)
            });
        let was_settled = self.settled();
        self.unchanged = if same {
            self.unchanged.saturating_add(1)
        } else {
            0
        };
        self.next_due = tick + self.settled_every;
        if self.settled() && !was_settled {
            self.next_due += self.phase;
        }
        self.last_belief.clear();
        self.last_belief.extend_from_slice(belief);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An obstacle of radius 0.25 m at (x, 0).
    fn at(x: f64) -> ObstacleEstimate {
        ObstacleEstimate {
            center: Vector2::new(x, 0.0),
            radius: 0.25,
        }
    }

    #[test]
    fn tracks_confirm_steady_detections_and_ignore_flicker() {
        let mut t = BroadcastTracks::default();
        // A steady obstacle at 0 seen with +-0.05 m jitter, a one-frame ghost at 5.
        t.update(&[at(0.05), at(5.0)], 0.3);
        assert!(t.confirmed().is_empty(), "one frame is not enough");
        t.update(&[at(-0.05)], 0.3);
        let c = t.confirmed();
        assert_eq!(c.len(), 1, "confirmed on the second frame, the ghost never");
        assert!(
            c[0].center.x.abs() < 0.05,
            "running mean: {:?}",
            c[0].center
        );
        // A detection seen in alternate frames only gets there too.
        for k in 0..6 {
            let seen = if k % 2 == 0 {
                vec![at(0.0), at(2.0)]
            } else {
                vec![at(0.0)]
            };
            t.update(&seen, 0.3);
        }
        assert_eq!(t.confirmed().len(), 2);
        for _ in 0..10 {
            t.update(&[at(0.0), at(2.0)], 0.3);
        }
        assert_eq!(t.tracks.len(), 2, "the unconfirmed ghost was forgotten");
        // Frames that find nothing at all (a deep fade) contradict nothing.
        for _ in 0..30 {
            t.update(&[], 0.3);
        }
        assert_eq!(t.confirmed().len(), 2);
        // Two detections near one track, a piece of a wall apart: the second starts its
        // own, and both stay.
        let mut u = BroadcastTracks::default();
        for _ in 0..3 {
            u.update(&[at(0.0), at(0.55)], 0.6);
        }
        assert_eq!(u.confirmed().len(), 2);
    }

    #[test]
    fn a_contradicted_track_is_dropped() {
        let mut t = BroadcastTracks::default();
        for _ in 0..5 {
            t.update(&[at(0.0), at(3.0)], 0.3);
        }
        assert_eq!(t.confirmed().len(), 2);
        // Frames keep finding the obstacle at 3 and nothing at 0. Weight 3.36 after five
        // sightings, 0.8 per contradicting frame: above 0.5 for 8 frames, below after 9.
        for _ in 0..8 {
            t.update(&[at(3.0)], 0.3);
        }
        assert_eq!(t.confirmed().len(), 2, "not dropped on a few misses");
        t.update(&[at(3.0)], 0.3);
        let left = t.confirmed();
        assert_eq!(left.len(), 1, "dropped once contradicted for long");
        assert!((left[0].center.x - 3.0).abs() < 1e-9);
        // A piece seen in every other frame is kept (its weight stays near 2.5).
        let mut u = BroadcastTracks::default();
        for k in 0..40 {
            let seen = if k % 2 == 0 {
                vec![at(0.0), at(3.0)]
            } else {
                vec![at(3.0)]
            };
            u.update(&seen, 0.3);
        }
        assert_eq!(u.confirmed().len(), 2);
    }

    #[test]
    fn a_believed_track_too_close_to_another_to_be_an_obstacle_is_dropped() {
        // Two boxes 0.33 m apart (farther than the merge distance, 0.25 m, closer than two
        // obstacles can be) in the same two frames: equal weight, the earlier track is kept.
        let mut t = BroadcastTracks::default();
        t.update(&[at(0.0), at(0.33)], 0.3);
        t.update(&[at(0.0), at(0.33)], 0.3);
        let c = t.confirmed();
        assert_eq!(c.len(), 1, "{c:?}");
        assert!(c[0].center.x.abs() < 1e-9, "{c:?}");
        // A wall piece seen from the first frame, the misplaced box from the second: the
        // piece has more weight and stays where it was seen.
        let mut u = BroadcastTracks::default();
        u.update(&[at(0.0)], 0.3);
        u.update(&[at(0.0), at(0.33)], 0.3);
        u.update(&[at(0.0), at(0.33)], 0.3);
        let c = u.confirmed();
        assert_eq!(c.len(), 1, "{c:?}");
        assert!(
            c[0].center.x.abs() < 1e-9,
            "the better-seen track stays: {c:?}"
        );
        // Real neighbours of a wall, 0.55 m apart, measured as close as 0.4 m: both stay.
        let mut w = BroadcastTracks::default();
        for _ in 0..5 {
            w.update(&[at(0.0), at(0.4), at(0.95)], 0.3);
        }
        assert_eq!(w.confirmed().len(), 3);
    }

    #[test]
    fn a_moving_estimate_converges() {
        let mut t = BroadcastTracks::default();
        for _ in 0..10 {
            t.update(&[at(0.0)], 0.3);
        }
        // The detections move 0.2 m (within the fusion distance) and stay there: the
        // running mean follows, its error shrinking by 0.9 a frame.
        let mut errors = Vec::new();
        for _ in 0..30 {
            t.update(&[at(0.2)], 0.3);
            let c = t.confirmed();
            assert_eq!(c.len(), 1);
            errors.push((c[0].center.x - 0.2).abs());
        }
        assert!(errors.windows(2).all(|w| w[1] < w[0]), "{errors:?}");
        assert!(errors[29] < 0.01, "{errors:?}");
    }

    #[test]
    fn a_duplicate_is_merged() {
        // Every frame finds one obstacle twice, 0.2 m apart (closer than half its
        // diameter): one track, between the two.
        let mut t = BroadcastTracks::default();
        for _ in 0..4 {
            t.update(&[at(0.0), at(0.2)], 0.3);
        }
        let c = t.confirmed();
        assert_eq!(c.len(), 1, "{c:?}");
        assert!((c[0].center.x - 0.1).abs() < 0.06, "{:?}", c[0].center);
        assert_eq!(t.tracks.len(), 1);
        // Two believed tracks that drift together merge too: weights add, still believed.
        let mut u = BroadcastTracks::default();
        for _ in 0..3 {
            u.update(&[at(0.0), at(0.4)], 0.3);
        }
        assert_eq!(u.confirmed().len(), 2);
        for _ in 0..10 {
            u.update(&[at(0.1), at(0.25)], 0.3);
        }
        let c = u.confirmed();
        assert_eq!(c.len(), 1, "{c:?}");
        assert!((0.1..0.25).contains(&c[0].center.x), "{:?}", c[0].center);
    }

    #[test]
    fn the_gate_skips_frames_only_while_the_belief_is_settled() {
        let mut g = DecodeGate::new(3, 0.02, 10, 0);
        // Unsettled: every frame. The first decoded belief differs from the empty start.
        for tick in 0..4 {
            assert!(g.wants(tick), "tick {tick} is decoded while unsettled");
            g.decoded(tick, &[at(1.0 + 0.005 * tick as f64)]);
        }
        assert!(g.settled(), "three unchanged frames after the first");
        // Settled: one frame in ten.
        let mut wanted = Vec::new();
        for tick in 4..30 {
            if g.wants(tick) {
                wanted.push(tick);
                g.decoded(tick, &[at(1.015)]);
            }
        }
        assert_eq!(wanted, [13, 23], "decoded 10 ticks after the last decode");
        assert_eq!(g.skipped(), 24);
        assert!(g.settled());
        // A new obstacle in the belief: every frame again.
        g.decoded(30, &[at(1.015), at(3.0)]);
        assert!(!g.settled());
        assert!(g.wants(31) && g.wants(32));
        // A moved obstacle counts as a change too.
        let mut h = DecodeGate::new(1, 0.02, 5, 0);
        h.decoded(0, &[at(1.0)]);
        h.decoded(1, &[at(1.0)]);
        assert!(h.settled());
        h.decoded(6, &[at(1.05)]);
        assert!(!h.settled());
        // settled_decode_every = 1: every frame, always.
        let mut every = DecodeGate::new(1, 0.02, 1, 7);
        for tick in 0..20 {
            assert!(every.wants(tick));
            every.decoded(tick, &[at(1.0)]);
        }
        assert_eq!(every.skipped(), 0);
        // Followers settling on the same tick decode on different ticks after it.
        let mut first_settled_decode = Vec::new();
        for id in 0..10u64 {
            let mut g = DecodeGate::new(1, 0.02, 10, id);
            g.decoded(0, &[at(1.0)]);
            g.decoded(1, &[at(1.0)]);
            let t = (2..40).find(|&t| g.wants(t)).unwrap();
            first_settled_decode.push(t);
        }
        assert_eq!(first_settled_decode, (11..21).collect::<Vec<u64>>());
    }

    #[test]
    fn memory_keeps_what_was_sensed_once() {
        let a = ObstacleEstimate {
            center: Vector2::new(1.0, 0.0),
            radius: 0.25,
        };
        let b = ObstacleEstimate {
            center: Vector2::new(3.0, 0.0),
            radius: 0.25,
        };
        let mut m = ObstacleMemory::default();
        m.remember(&[a], 0.3);
        m.remember(&[a, b], 0.3);
        m.remember(&[], 0.3);
        assert_eq!(m.known().len(), 2);
        // A re-sighting within the fusion distance updates instead of adding.
        let a2 = ObstacleEstimate {
            center: Vector2::new(1.1, 0.0),
            ..a
        };
        m.remember(&[a2], 0.3);
        assert_eq!(m.known(), &[a2, b]);
        // The route's view: the remembered obstacles, then the current ones they do not
        // explain; a broadcast estimate 0.2 m off a sensed piece gives way to the sensed one.
        let far = ObstacleEstimate {
            center: Vector2::new(6.0, 0.0),
            radius: 0.25,
        };
        let b_decoded = ObstacleEstimate {
            center: Vector2::new(3.2, 0.0),
            ..b
        };
        assert_eq!(m.with(&[b_decoded, far], 0.3), vec![a2, b, far]);
        for i in 0..2 * ObstacleMemory::CAPACITY {
            let c = ObstacleEstimate {
                center: Vector2::new(10.0 + i as f64, 0.0),
                radius: 0.25,
            };
            m.remember(&[c], 0.3);
        }
        assert_eq!(m.known().len(), ObstacleMemory::CAPACITY);
    }

    fn state() -> WorldState {
        let mut s = WorldState {
            n_followers: 4,
            formation_size: 3,
            n_obstacles: 2,
            tick: 9,
            target: [3.0, 3.0],
            ..Default::default()
        };
        s.alive[..4].copy_from_slice(&[1, 0, 1, 1]);
        s.pos[0] = [0.0, 0.0];
        s.pos[1] = [0.1, 0.0];
        s.pos[2] = [0.5, 0.0];
        s.pos[3] = [2.0, 0.0];
        s.vel[2] = [1.0, 0.0];
        s.obstacles[0] = [1.1, 0.0, 0.25];
        s.obstacles[1] = [-3.0, 0.0, 0.25];
        s
    }

    #[test]
    fn sees_only_what_is_near_and_alive() {
        let cfg = SwarmConfig::default_config();
        let o = observe(&cfg, &state(), 0).unwrap();
        assert_eq!(
            o.neighbours.len(),
            1,
            "dead follower 1 and far follower 3 are unseen"
        );
        assert_eq!(o.neighbours[0].id, 2);
        assert_eq!(o.neighbours[0].rel_vel, Vector2::new(1.0, 0.0));
        assert_eq!(
            o.local_obstacles.len(),
            1,
            "edge of obstacle 0 is 0.85 m away"
        );
        assert_eq!(o.target_rel, Vector2::new(3.0, 3.0));
        assert_eq!((o.formation_size, o.rank), (3, 0));
        assert_eq!(observe(&cfg, &state(), 3).unwrap().rank, 2);
        assert_eq!(
            observe(&cfg, &state(), 1),
            Err(SensorError::NotAlive { id: 1, tick: 9 })
        );
        let mut bad = state();
        bad.vel[0][1] = f64::INFINITY;
        assert!(matches!(observe(&cfg, &bad, 0), Err(SensorError::State(_))));
    }

    #[test]
    fn fusion_prefers_local_and_adds_the_rest() {
        let l = [ObstacleEstimate {
            center: Vector2::new(1.0, 0.0),
            radius: 0.25,
        }];
        let b = [
            ObstacleEstimate {
                center: Vector2::new(1.05, 0.02),
                radius: 0.2,
            },
            ObstacleEstimate {
                center: Vector2::new(-2.0, 1.0),
                radius: 0.25,
            },
        ];
        let f = fuse(&l, &b, 0.3);
        assert_eq!(f.len(), 2);
        assert_eq!(f[0], l[0]);
        assert_eq!(f[1], b[1]);
    }
}
