//! The safety layer: the last step before a follower publishes its acceleration, applied
//! after whichever controller decided (learned policy, classical controller, local-only
//! fallback). It returns the admissible acceleration closest to the commanded one such that,
//! under the world's own discrete dynamics, no two followers come closer than
//! `2 * agent_radius + safety.margin` and no follower comes closer to an obstacle's edge than
//! `safety.margin`.
//!
//! # Method: a reciprocal discrete-time barrier on the next velocity
//! The decision variable is the follower's next velocity `u`. Under MPE's step (damping `d`,
//! `|a| <= max_accel`, speed clipped to `max_speed`, `p' = p + u dt` in the `original`
//! integration), the reachable next velocities are the disc `B((1 - d) v, max_accel dt)`
//! intersected with the speed disc; inside both, the world reproduces `u` exactly.
//!
//! For a neighbour `j` at relative position `p` (unit `n = p / |p|`, gap
//! `g = |p| - 2r - margin`), the pair keeps `n . (u_j - u_i) >= -s_max(g)`: the closing speed
//! after this step is at most the largest speed from which the pair can still stop within the
//! gap, braking by `delta` per tick on top of the damping (`s <- (1 - d) s - delta`). Since
//! `s_max(g) <= g / dt` and `|p'| >= n . p'`, the next separation is at least
//! `2r + margin`, whatever the tangential motion. The constraint is shared reciprocally, as
//! ORCA shares a velocity obstacle: each side takes half of the required change relative to
//! its own zero-acceleration velocity `(1 - d) v`, so follower `i` keeps
//! `n . (u_i - (1 - d) v_i) <= (s_max(g) + (1 - d) n . (v_j - v_i)) / 2`, a half-plane both
//! sides compute identically from what each senses of the other. Obstacles are static: the
//! follower takes the whole constraint `n_o . u <= s_max_o(g_o)` itself.
//!
//! The closest admissible velocity to the commanded one is a 2-D quadratic program over a
//! handful of half-planes inside a disc, solved exactly by the incremental algorithm RVO2
//! uses (each violated constraint moves the optimum onto its line; a 1-D problem there). The
//! speed disc enters as the sides of an inscribed 32-gon near the reachable disc (at most
//! 0.5% of `max_speed` lost in the worst direction). Written by hand: the crates that exist
//! solve velocity-level ORCA without MPE's damping and acceleration limit (`dodgy_2d`), or are
//! general QP solvers at 50-70 us per call (`clarabel`), against about a microsecond here.
//!
//! # Guarantee and its assumptions
//! If every follower runs this layer with the same configuration, the world steps with the
//! `original` integration, each follower senses its neighbours' positions and velocities
//! exactly, and each follower's constraints are jointly feasible, then after the step every
//! pair within sensing range is at least `2r + margin` apart and every follower at least
//! `margin` from the edge of every obstacle it senses. `delta` is `brake_share` of what the
//! two can brake together (`2 max_accel dt`), so a lone pair can always satisfy its
//! constraint again next tick; with several neighbours the braking left over is what keeps
//! the constraints jointly feasible in practice (measured by the property test, the swap
//! test and in the swarm). When they are not, the layer falls back to the velocity that minimises the
//! largest violation (RVO2's third program), inside the reachable disc: it never chooses an
//! action that violates some constraint by more than it must.
//!
//! # Symmetric deadlocks
//! A head-on pair (or followers swapping across a circle) commanded straight at each other
//! would both stop on the line of centres: the closest admissible velocity has no sideways
//! part. A follower that a neighbour stops (less than a tenth of the commanded progress)
//! aims instead at `sidestep` m/s to the right of where it was commanded to go, still inside
//! every constraint; all followers apply the same rule, so a head-on pair passes on the left
//! shoulders and a ring of swapping followers turns into a roundabout (eight on a circle of
//! 0.8 m swap in 48 ticks).

use crate::sensor::{LocalObservation, ObstacleEstimate};
use ipc_types::config::{Integration, SafetyConfig, SafetyKind, SwarmConfig};
use nalgebra::Vector2;

/// Sides of the polygon inscribed in the speed disc.
const SPEED_SIDES: usize = 32;
/// Slack for floating-point comparisons, in m/s.
const EPS: f64 = 1e-9;

/// Why the layer refused its input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SafetyError {
    /// An input was NaN or infinite.
    #[error("safety layer: {what} is not finite")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
}

/// A neighbour as the follower senses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensedNeighbour {
    /// Its position minus ours.
    pub rel_pos: Vector2<f64>,
    /// Its velocity minus ours.
    pub rel_vel: Vector2<f64>,
}

impl SensedNeighbour {
    /// The neighbours of an observation as the layer reads them.
    pub fn all_of(obs: &LocalObservation) -> Vec<Self> {
        obs.neighbours
            .iter()
            .map(|n| Self {
                rel_pos: n.rel_pos,
                rel_vel: n.rel_vel,
            })
            .collect()
    }
}

/// What the layer did to one action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeAction {
    /// The acceleration to publish.
    pub accel: Vector2<f64>,
    /// Whether it differs from the commanded one.
    pub changed: bool,
    /// `|accel - commanded|` (m/s^2), with the commanded one clipped to `max_accel`.
    pub correction: f64,
    /// No admissible action existed: `accel` minimises the largest violation.
    pub infeasible: bool,
}

/// A half-plane `n . x <= b` in the shifted velocity space `x = u - (1 - d) v`.
#[derive(Debug, Clone, Copy)]
struct HalfPlane {
    n: Vector2<f64>,
    b: f64,
}

impl HalfPlane {
    fn violation(&self, x: Vector2<f64>) -> f64 {
        self.n.dot(&x) - self.b
    }
}

/// The layer, configured once per follower.
#[derive(Debug, Clone)]
pub struct SafetyLayer {
    cfg: SafetyConfig,
    dt: f64,
    damping: f64,
    max_speed: f64,
    max_accel: f64,
    agent_radius: f64,
    integration: Integration,
}

impl SafetyLayer {
    /// The layer of `cfg.safety` under `cfg.physics`.
    pub fn from_config(cfg: &SwarmConfig) -> Self {
        let p = &cfg.physics;
        Self {
            cfg: cfg.safety.clone(),
            dt: p.dt,
            damping: p.damping,
            max_speed: p.max_speed,
            max_accel: p.max_accel,
            agent_radius: p.agent_radius,
            integration: p.integration,
        }
    }

    /// Whether the layer does anything.
    pub fn enabled(&self) -> bool {
        self.cfg.kind != SafetyKind::None
    }

    /// The hardest braking the physics allows from velocity `vel`: the acceleration that
    /// brings the next velocity closest to rest.
    pub fn brake(&self, vel: Vector2<f64>) -> Vector2<f64> {
        if !(vel.x.is_finite() && vel.y.is_finite()) {
            return Vector2::zeros();
        }
        clip_norm(-vel * (1.0 - self.damping) / self.dt, self.max_accel)
    }

    /// The closest centre distance the layer keeps between two followers.
    pub fn min_separation(&self) -> f64 {
        2.0 * self.agent_radius + self.cfg.margin
    }

    /// The largest closing speed after this step from which braking by `delta` per tick (on
    /// top of the damping) stops within `gap`, counting this step's own travel. Negative for
    /// a negative gap: the pair must open it within the step.
    pub fn max_closing_speed(&self, gap: f64, delta: f64) -> f64 {
        if gap <= 0.0 {
            return gap / self.dt;
        }
        let travel = |s0: f64| {
            let (mut s, mut d) = (s0, 0.0);
            // At most a few dozen ticks: speeds are bounded and each tick removes delta.
            for _ in 0..200 {
                if s <= 0.0 {
                    break;
                }
                d += s * self.dt;
                s = (1.0 - self.damping) * s - delta;
            }
            d
        };
        // travel(s) >= s dt, so the answer lies in [0, gap / dt]. Beyond `cap` no half-plane
        // built from it can bind (every bound exceeds the reachable disc's radius), so the
        // usual far neighbour costs one braking simulation, not a search.
        let cap = 2.0 * (self.max_speed + self.max_accel * self.dt);
        let mut hi = gap / self.dt;
        if hi > cap {
            if travel(cap) <= gap {
                return cap;
            }
            hi = cap;
        }
        // Bisection (40 halvings: below 1e-11 m/s); take the safe end.
        let mut lo = 0.0;
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if travel(mid) <= gap {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// [`Self::filter`] on what the follower observed: its own state, its neighbours and
    /// the obstacles it senses locally (exact, and all that can matter within its braking
    /// distance).
    pub fn filter_observed(
        &self,
        obs: &LocalObservation,
        commanded: Vector2<f64>,
    ) -> Result<SafeAction, SafetyError> {
        let nbs = SensedNeighbour::all_of(obs);
        self.filter(obs.pos, obs.vel, &nbs, &obs.local_obstacles, commanded)
    }

    /// Filters the commanded acceleration of a follower at velocity `vel` with these
    /// neighbours (relative, as sensed) and obstacles (relative to `pos`, the follower's own
    /// position).
    pub fn filter(
        &self,
        pos: Vector2<f64>,
        vel: Vector2<f64>,
        neighbours: &[SensedNeighbour],
        obstacles: &[ObstacleEstimate],
        commanded: Vector2<f64>,
    ) -> Result<SafeAction, SafetyError> {
        let finite = |v: &Vector2<f64>| v.x.is_finite() && v.y.is_finite();
        if !finite(&pos) {
            return Err(SafetyError::NonFinite { what: "position" });
        }
        if !finite(&vel) {
            return Err(SafetyError::NonFinite { what: "velocity" });
        }
        if !finite(&commanded) {
            return Err(SafetyError::NonFinite {
                what: "commanded acceleration",
            });
        }
        if neighbours
            .iter()
            .any(|n| !finite(&n.rel_pos) || !finite(&n.rel_vel))
        {
            return Err(SafetyError::NonFinite {
                what: "a neighbour's relative state",
            });
        }
        if obstacles
            .iter()
            .any(|o| !finite(&o.center) || !o.radius.is_finite())
        {
            return Err(SafetyError::NonFinite {
                what: "an obstacle estimate",
            });
        }
        let clipped = clip_norm(commanded, self.max_accel);
        let unchanged = SafeAction {
            accel: commanded,
            changed: false,
            correction: 0.0,
            infeasible: false,
        };
        if !self.enabled() {
            return Ok(unchanged);
        }
        let keep = 1.0 - self.damping;
        let drift = vel * keep;
        let radius = self.max_accel * self.dt * (1.0 - 1e-9);
        // What the world makes of the commanded action, in shifted coordinates.
        let nominal = clip_norm(drift + clipped * self.dt, self.max_speed) - drift;

        let mut planes: Vec<HalfPlane> = Vec::with_capacity(neighbours.len() + obstacles.len());
        // Whether a neighbour blocks the commanded velocity (then the objective sidesteps).
        let mut blocked = false;
        let lookahead = match self.integration {
            Integration::Original => 0.0,
            // The position moves with the old velocity first; this step's choice acts after.
            Integration::PettingzooV3 => self.dt,
        };
        let pair_delta = self.cfg.brake_share * 2.0 * self.max_accel * self.dt;
        for nb in neighbours {
            let p = nb.rel_pos + nb.rel_vel * lookahead;
            let dist = p.norm();
            let n = if dist > 1e-12 {
                p / dist
            } else {
                // Coincident centres: any fixed direction, the same one the physics uses.
                Vector2::new(-1.0, 0.0)
            };
            let gap = dist - self.min_separation();
            let s_max = self.max_closing_speed(gap, pair_delta);
            let plane = HalfPlane {
                n,
                b: 0.5 * (s_max + keep * n.dot(&nb.rel_vel)) - EPS,
            };
            blocked |= plane.violation(nominal) > 0.0;
            planes.push(plane);
        }
        let obstacle_delta = self.cfg.brake_share * self.max_accel * self.dt;
        for o in obstacles {
            let p = o.center - (pos + vel * lookahead);
            let dist = p.norm();
            if dist <= 1e-12 {
                continue;
            }
            let n = p / dist;
            let gap = dist - o.radius - self.agent_radius - self.cfg.margin;
            let s_max = self.max_closing_speed(gap, obstacle_delta);
            planes.push(HalfPlane {
                n,
                b: s_max - n.dot(&drift) - EPS,
            });
        }
        if planes.iter().all(|h| h.violation(nominal) <= 0.0) {
            return Ok(unchanged);
        }
        // The speed polygon's sides that can cut the reachable disc come first: they are the
        // hard constraints of the fallback.
        let mut hard: Vec<HalfPlane> = Vec::with_capacity(8);
        let apothem = self.max_speed * (std::f64::consts::PI / SPEED_SIDES as f64).cos();
        for k in 0..SPEED_SIDES {
            let a = 2.0 * std::f64::consts::PI * k as f64 / SPEED_SIDES as f64;
            let n = Vector2::new(a.cos(), a.sin());
            let b = apothem - n.dot(&drift);
            if b < radius {
                hard.push(HalfPlane { n, b });
            }
        }
        let n_hard = hard.len();
        hard.extend(planes);
        let all = hard;
        let (mut x, infeasible) = match solve(&all, radius, Objective::Closest(nominal)) {
            Ok(x) => (x, false),
            Err((failed, x)) => (least_violation(&all, n_hard, failed, radius, x), true),
        };
        // The right-hand rule against symmetric stalls: a follower that a neighbour stops
        // (less than a tenth of the commanded progress) aims sideways instead, `sidestep` m/s
        // to the right of where it was commanded to go. Every follower turns the same way,
        // so a head-on pair passes on the left shoulders and a ring of swapping followers
        // turns into a roundabout.
        let wanted = nominal + drift;
        let speed = wanted.norm();
        if blocked && !infeasible && speed > 0.05 {
            let w = wanted / speed;
            if (x + drift).dot(&w) < 0.1 * speed {
                let aside = clip_norm(Vector2::new(w.y, -w.x) * self.cfg.sidestep - drift, radius);
                if let Ok(y) = solve(&all, radius, Objective::Closest(aside)) {
                    x = y;
                }
            }
        }
        let accel = x / self.dt;
        Ok(SafeAction {
            accel,
            changed: true,
            correction: (accel - clipped).norm(),
            infeasible,
        })
    }
}

fn clip_norm(v: Vector2<f64>, max: f64) -> Vector2<f64> {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

/// What the 2-D program optimises inside the disc.
#[derive(Debug, Clone, Copy)]
enum Objective {
    /// The point closest to this one.
    Closest(Vector2<f64>),
    /// The point farthest along this unit direction.
    Direction(Vector2<f64>),
}

/// The optimum on the line of `planes[line]`, subject to `planes[..line]` and the disc.
fn on_line(
    planes: &[HalfPlane],
    line: usize,
    radius: f64,
    objective: Objective,
) -> Option<Vector2<f64>> {
    let h = planes[line];
    // Points on the line: base + t * dir, with base the point nearest the origin.
    let base = h.n * h.b;
    let dir = Vector2::new(-h.n.y, h.n.x);
    let disc = radius * radius - h.b * h.b;
    if disc < 0.0 {
        return None;
    }
    let (mut lo, mut hi) = (-disc.sqrt(), disc.sqrt());
    for g in &planes[..line] {
        let along = g.n.dot(&dir);
        let room = g.b - g.n.dot(&base);
        if along.abs() <= 1e-12 {
            if room < -EPS {
                return None;
            }
            continue;
        }
        let t = room / along;
        if along > 0.0 {
            hi = hi.min(t);
        } else {
            lo = lo.max(t);
        }
        if lo > hi + EPS {
            return None;
        }
    }
    let t = match objective {
        Objective::Closest(p) => dir.dot(&(p - base)).clamp(lo, hi.max(lo)),
        Objective::Direction(d) => {
            if dir.dot(&d) > 0.0 {
                hi.max(lo)
            } else {
                lo
            }
        }
    };
    Some(base + dir * t)
}

/// The optimum over all `planes` inside the disc, or the index of the first plane that made
/// the program infeasible together with the optimum of the planes before it.
fn solve(
    planes: &[HalfPlane],
    radius: f64,
    objective: Objective,
) -> Result<Vector2<f64>, (usize, Vector2<f64>)> {
    let mut x = match objective {
        Objective::Closest(p) => clip_norm(p, radius),
        Objective::Direction(d) => d * radius,
    };
    for k in 0..planes.len() {
        if planes[k].violation(x) > EPS {
            match on_line(planes, k, radius, objective) {
                Some(y) => x = y,
                None => return Err((k, x)),
            }
        }
    }
    Ok(x)
}

/// RVO2's third program: the point of the disc (and of the first `n_hard` planes) that
/// minimises the largest violation of the other planes, starting from `x`, the optimum of
/// the planes before `failed`.
fn least_violation(
    planes: &[HalfPlane],
    n_hard: usize,
    failed: usize,
    radius: f64,
    mut x: Vector2<f64>,
) -> Vector2<f64> {
    let mut worst = 0.0;
    let mut projected: Vec<HalfPlane> = Vec::with_capacity(planes.len());
    for i in failed.max(n_hard)..planes.len() {
        let hi = planes[i];
        if hi.violation(x) <= worst {
            continue;
        }
        // Points where plane j is violated no more than plane i.
        projected.clear();
        projected.extend_from_slice(&planes[..n_hard]);
        for hj in &planes[n_hard..i] {
            let dn = hj.n - hi.n;
            let len = dn.norm();
            if len <= 1e-12 {
                // Parallel, same side: the one with the larger violation is plane i's twin.
                continue;
            }
            projected.push(HalfPlane {
                n: dn / len,
                b: (hj.b - hi.b) / len,
            });
        }
        if let Ok(y) = solve(&projected, radius, Objective::Direction(-hi.n)) {
            x = y;
        }
        worst = hi.violation(x);
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn layer() -> SafetyLayer {
        SafetyLayer::from_config(&SwarmConfig::default_config())
    }

    /// Two followers (or more) stepped by the world's own physics, each filtering its
    /// commanded acceleration through the layer.
    fn step_all(
        cfg: &SwarmConfig,
        l: &SafetyLayer,
        bodies: &mut [world::physics::Body],
        obstacles: &[ObstacleEstimate],
        commands: &[Vector2<f64>],
    ) -> Vec<SafeAction> {
        let r_obs = cfg.sensor.observation_radius;
        let actions: Vec<SafeAction> = (0..bodies.len())
            .map(|i| {
                let me = bodies[i];
                let nbs: Vec<SensedNeighbour> = (0..bodies.len())
                    .filter(|&j| j != i && (bodies[j].pos - me.pos).norm() <= r_obs)
                    .map(|j| SensedNeighbour {
                        rel_pos: bodies[j].pos - me.pos,
                        rel_vel: bodies[j].vel - me.vel,
                    })
                    .collect();
                let obs: Vec<ObstacleEstimate> = obstacles
                    .iter()
                    .copied()
                    .filter(|o| (o.center - me.pos).norm() - o.radius <= r_obs)
                    .collect();
                l.filter(me.pos, me.vel, &nbs, &obs, commands[i]).unwrap()
            })
            .collect();
        let forces: Vec<Vector2<f64>> = actions
            .iter()
            .map(|a| world::physics::action_force(&cfg.physics, a.accel))
            .collect();
        let world_obstacles: Vec<world::physics::Obstacle> = obstacles
            .iter()
            .map(|o| world::physics::Obstacle {
                pos: [o.center.x, o.center.y],
                radius: o.radius,
            })
            .collect();
        world::physics::step(&cfg.physics, bodies, &world_obstacles, &forces);
        actions
    }

    fn body(x: f64, y: f64, vx: f64, vy: f64) -> world::physics::Body {
        world::physics::Body {
            pos: Vector2::new(x, y),
            vel: Vector2::new(vx, vy),
        }
    }

    fn min_pair_distance(bodies: &[world::physics::Body]) -> f64 {
        let mut m = f64::INFINITY;
        for i in 0..bodies.len() {
            for j in i + 1..bodies.len() {
                m = m.min((bodies[i].pos - bodies[j].pos).norm());
            }
        }
        m
    }

    /// Commands full thrust toward each goal (the kind of command that causes contacts).
    fn seek(bodies: &[world::physics::Body], goals: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
        bodies
            .iter()
            .zip(goals)
            .map(|(b, g)| {
                let to = g - b.pos;
                // Velocity wanted: toward the goal, slowing near it; as acceleration.
                let want = clip_norm(to * 2.0, 1.0);
                (want - b.vel * 0.75) / 0.1
            })
            .collect()
    }

    #[test]
    fn free_space_leaves_the_command_untouched() {
        let l = layer();
        let a = l
            .filter(
                Vector2::zeros(),
                Vector2::new(0.3, 0.0),
                &[],
                &[],
                Vector2::new(40.0, 3.0),
            )
            .unwrap();
        assert_eq!(a.accel, Vector2::new(40.0, 3.0));
        assert!(!a.changed && !a.infeasible);
        assert_eq!(a.correction, 0.0);
    }

    #[test]
    fn closing_speed_bound_is_exact_on_the_braking_model() {
        let l = layer();
        // Zero gap: no closing. The bound never exceeds gap / dt (one step's travel).
        assert_eq!(l.max_closing_speed(0.0, 0.5), 0.0);
        for g in [0.001, 0.01, 0.05, 0.2, 0.8] {
            let s = l.max_closing_speed(g, 0.5);
            assert!(s * 0.1 <= g + 1e-12, "gap {g}: {s}");
            // Braking from s stops within the gap, from a bit more it does not.
            let travel = |s0: f64| {
                let (mut s, mut d) = (s0, 0.0);
                while s > 0.0 {
                    d += s * 0.1;
                    s = 0.75 * s - 0.5;
                }
                d
            };
            assert!(travel(s) <= g + 1e-9, "{g}");
            // Exact unless capped at the speed no half-plane can bind beyond (3 m/s here).
            assert!(s >= 3.0 - 1e-9 || travel(s + 1e-6) > g - 1e-9, "{g}: {s}");
        }
        assert!(l.max_closing_speed(-0.01, 0.5) < 0.0);
    }

    /// Flies `bodies` toward `goals` for `ticks` through the layer; the closest any pair came.
    fn fly(
        l: &SafetyLayer,
        bodies: &mut [world::physics::Body],
        goals: &[Vector2<f64>],
        ticks: usize,
    ) -> f64 {
        let cfg = SwarmConfig::default_config();
        let mut closest = f64::INFINITY;
        for _ in 0..ticks {
            let c = seek(bodies, goals);
            step_all(&cfg, l, bodies, &[], &c);
            closest = closest.min(min_pair_distance(bodies));
        }
        closest
    }

    #[test]
    fn head_on_at_full_speed_keeps_the_separation_and_passes() {
        let l = layer();
        let mut b = vec![body(-1.0, 0.0, 1.0, 0.0), body(1.0, 0.0, -1.0, 0.0)];
        let goals = [Vector2::new(1.5, 0.0), Vector2::new(-1.5, 0.0)];
        let closest = fly(&l, &mut b, &goals, 80);
        assert!(closest >= l.min_separation() - 1e-9, "{closest}");
        // No deadlock: both reach their goals.
        for (bi, g) in b.iter().zip(&goals) {
            assert!((bi.pos - g).norm() < 0.05, "{:?}", bi.pos);
        }
    }

    #[test]
    fn crossing_and_overtaking_keep_the_separation() {
        let cfg = SwarmConfig::default_config();
        let l = layer();
        // Crossing at right angles, timed to meet at the origin.
        let mut b = vec![body(-1.0, 0.0, 1.0, 0.0), body(0.0, -1.0, 0.0, 1.0)];
        let goals = [Vector2::new(1.5, 0.0), Vector2::new(0.0, 1.5)];
        // Overtaking: a fast follower behind a slow one on the same line.
        let mut o = vec![body(-1.0, 0.0, 1.0, 0.0), body(-0.6, 0.0, 0.2, 0.0)];
        let o_goals = [Vector2::new(2.0, 0.0), Vector2::new(2.0, 0.0)];
        let c1 = fly(&l, &mut b, &goals, 80);
        let mut c2 = f64::INFINITY;
        for _ in 0..80 {
            let mut c = seek(&o, &o_goals);
            c[1] = Vector2::new(0.05, 0.0); // the slow one keeps crawling
            step_all(&cfg, &l, &mut o, &[], &c);
            c2 = c2.min(min_pair_distance(&o));
        }
        assert!(c1 >= l.min_separation() - 1e-9, "crossing {c1}");
        assert!(c2 >= l.min_separation() - 1e-9, "overtaking {c2}");
        assert!((b[0].pos - goals[0]).norm() < 0.05 && (b[1].pos - goals[1]).norm() < 0.05);
    }

    #[test]
    fn a_neighbour_entering_at_the_sensing_edge_at_the_speed_limit() {
        // Both at full speed straight at each other, first sensed at 1 m apart.
        let cfg = SwarmConfig::default_config();
        let l = layer();
        let mut b = vec![body(-0.5, 0.0, 1.0, 0.0), body(0.5, 0.0, -1.0, 0.0)];
        let full = [Vector2::new(5.0, 0.0), Vector2::new(-5.0, 0.0)];
        let mut closest = f64::INFINITY;
        for _ in 0..30 {
            step_all(&cfg, &l, &mut b, &[], &full);
            closest = closest.min(min_pair_distance(&b));
        }
        assert!(closest >= l.min_separation() - 1e-9, "{closest}");
    }

    #[test]
    fn an_obstacle_beside_a_neighbour() {
        // A follower flies between an obstacle and a neighbour that drifts toward it.
        let cfg = SwarmConfig::default_config();
        let l = layer();
        let obstacle = ObstacleEstimate {
            center: Vector2::new(0.0, 0.45),
            radius: 0.25,
        };
        let mut b = vec![body(-1.0, 0.0, 1.0, 0.0), body(0.0, -0.2, 0.0, 0.3)];
        let goals = [Vector2::new(1.5, 0.0), Vector2::new(0.0, 0.5)];
        let (mut pair, mut gap) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..60 {
            let c = seek(&b, &goals);
            step_all(&cfg, &l, &mut b, &[obstacle], &c);
            pair = pair.min(min_pair_distance(&b));
            for bi in &b {
                gap = gap.min((bi.pos - obstacle.center).norm() - obstacle.radius - 0.05);
            }
        }
        assert!(pair >= l.min_separation() - 1e-9, "pair {pair}");
        assert!(gap >= cfg.safety.margin - 1e-9, "obstacle gap {gap}");
    }

    /// A neighbour already inside the bound (0.11 m) and closing at 2 m/s.
    fn closing_fast() -> [SensedNeighbour; 1] {
        [SensedNeighbour {
            rel_pos: Vector2::new(0.11, 0.0),
            rel_vel: Vector2::new(-2.0, 0.0),
        }]
    }

    #[test]
    fn no_admissible_action_falls_back_to_the_least_violation() {
        // A neighbour already closer than allowed and closing fast: no reachable velocity
        // satisfies the constraint. The layer brakes and backs off as hard as it can, and
        // does not end up closer than the command would have.
        let cfg = SwarmConfig::default_config();
        let l = layer();
        let nb = closing_fast();
        let a = l
            .filter(
                Vector2::zeros(),
                Vector2::new(1.0, 0.0),
                &nb,
                &[],
                Vector2::new(5.0, 0.0),
            )
            .unwrap();
        assert!(a.infeasible && a.changed);
        // Maximal braking away from the neighbour, within the acceleration limit.
        assert!(a.accel.norm() <= cfg.physics.max_accel + 1e-9);
        assert!(a.accel.x < -cfg.physics.max_accel * 0.99, "{:?}", a.accel);
    }

    #[test]
    fn non_finite_input_is_a_named_error() {
        let l = layer();
        let z = Vector2::zeros();
        let nan = Vector2::new(f64::NAN, 0.0);
        let e = l.filter(z, z, &[], &[], nan).unwrap_err();
        assert!(e.to_string().contains("commanded acceleration"), "{e}");
        let e = l.filter(z, nan, &[], &[], z).unwrap_err();
        assert!(e.to_string().contains("velocity"), "{e}");
        let bad = [SensedNeighbour {
            rel_pos: Vector2::new(f64::INFINITY, 0.0),
            rel_vel: z,
        }];
        let e = l.filter(z, z, &bad, &[], z).unwrap_err();
        assert!(e.to_string().contains("neighbour"), "{e}");
    }

    #[test]
    fn kind_none_passes_everything_through() {
        let mut cfg = SwarmConfig::default_config();
        cfg.safety.kind = SafetyKind::None;
        let l = SafetyLayer::from_config(&cfg);
        let nb = closing_fast();
        let a = l
            .filter(
                Vector2::zeros(),
                Vector2::zeros(),
                &nb,
                &[],
                Vector2::new(5.0, 0.0),
            )
            .unwrap();
        assert!(!a.changed);
        assert_eq!(a.accel, Vector2::new(5.0, 0.0));
    }

    #[test]
    fn eight_followers_swap_across_a_circle() {
        let cfg = SwarmConfig::default_config();
        let l = layer();
        let n = 8;
        let start: Vec<Vector2<f64>> = (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                Vector2::new(a.cos(), a.sin()) * 0.8
            })
            .collect();
        let goals: Vec<Vector2<f64>> = start.iter().map(|p| -p).collect();
        let mut b: Vec<world::physics::Body> =
            start.iter().map(|p| body(p.x, p.y, 0.0, 0.0)).collect();
        let mut closest = f64::INFINITY;
        let mut arrived_at = None;
        for t in 0..300 {
            let c = seek(&b, &goals);
            step_all(&cfg, &l, &mut b, &[], &c);
            closest = closest.min(min_pair_distance(&b));
            if arrived_at.is_none()
                && b.iter()
                    .zip(&goals)
                    .all(|(bi, g)| (bi.pos - g).norm() < 0.05)
            {
                arrived_at = Some(t);
            }
        }
        assert!(closest >= l.min_separation() - 1e-9, "{closest}");
        let t = arrived_at.expect("every follower reaches the opposite point");
        // Measured: 48 ticks (a straight flight would take about 20).
        assert!(t < 100, "took {t} ticks");
    }

    #[test]
    fn random_configurations_never_end_below_the_bound_when_satisfiable() {
        // Many random pairs and triples with random velocities and commands: whenever every
        // follower's program was feasible, the world's step leaves every pair at least the
        // bound apart.
        let cfg = SwarmConfig::default_config();
        let l = layer();
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (mut checked, mut infeasible) = (0, 0);
        for _ in 0..3000 {
            let k = rng.random_range(2..=5);
            let mut b: Vec<world::physics::Body> = Vec::new();
            while b.len() < k {
                let p = Vector2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
                if b.iter()
                    .all(|o| (o.pos - p).norm() >= l.min_separation() + 0.01)
                {
                    let v = clip_norm(
                        Vector2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)),
                        1.0,
                    );
                    b.push(world::physics::Body { pos: p, vel: v });
                }
            }
            // Start where each pair alone could still stop in time (closing speed within what
            // braking with the pair's whole capability, 1 m/s per tick, allows after the
            // damping); from anywhere else nothing prevents the contact.
            let ok = (0..k).all(|i| {
                (i + 1..k).all(|j| {
                    let p = b[j].pos - b[i].pos;
                    let n = p / p.norm();
                    let closing = -n.dot(&(b[j].vel - b[i].vel));
                    closing <= l.max_closing_speed(p.norm() - l.min_separation(), 1.0) / 0.75
                })
            });
            if !ok {
                continue;
            }
            let c: Vec<Vector2<f64>> = (0..k)
                .map(|_| Vector2::new(rng.random_range(-8.0..8.0), rng.random_range(-8.0..8.0)))
                .collect();
            let acts = step_all(&cfg, &l, &mut b, &[], &c);
            if acts.iter().any(|a| a.infeasible) {
                infeasible += 1;
                continue;
            }
            checked += 1;
            let d = min_pair_distance(&b);
            assert!(d >= l.min_separation() - 1e-9, "{d} after {acts:?}");
        }
        assert!(checked > 1000, "checked {checked}, infeasible {infeasible}");
    }
}
