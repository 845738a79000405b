//! The classical formation + obstacle-avoidance controller: the non-learned baseline.
//!
//! Slot assignment: the live followers take the pattern's slots in ascending id order
//! (rank r -> vertex r), which every follower can compute alone from the membership.
//! Guidance in velocity space:
//! 1. towards the slot at `kp * distance`, capped at `cruise_speed`, along the shortest way
//!    round the obstacles it knows ([`crate::route::navigation_offset`], the same route input
//!    the learned policy gets);
//! 2. near an obstacle (edge gap < `obstacle_influence`) the part of the desired velocity
//!    that points into it is turned along its tangent (so the follower slides around instead
//!    of stopping), and very close it is pushed out with `obstacle_gain`;
//! 3. neighbours closer than `separation` push apart with `separation_gain`, with a small
//!    right-hand turn so that two followers meeting head-on pass instead of deadlocking.
//!
//! The desired velocity becomes an acceleration that corrects `velocity_gain` of the velocity
//! error per tick under the MPE dynamics (`v' = (1 - damping) v + a dt`).

use crate::route::navigation_offset;
use crate::sensor::{LocalObservation, ObstacleEstimate};
use ipc_types::config::{ControllerConfig, SwarmConfig};
use nalgebra::Vector2;
use world::formation::{slot, Shape};

/// The classical controller.
#[derive(Debug, Clone)]
pub struct ClassicalController {
    c: ControllerConfig,
    shape: Shape,
    agent_radius: f64,
    dt: f64,
    damping: f64,
    max_speed: f64,
    max_accel: f64,
}

fn perp(v: Vector2<f64>) -> Vector2<f64> {
    Vector2::new(-v.y, v.x)
}

impl ClassicalController {
    /// A controller for the configured dynamics.
    pub fn new(cfg: &SwarmConfig) -> Self {
        Self {
            c: cfg.controller.clone(),
            shape: Shape::of(&cfg.formation),
            agent_radius: cfg.physics.agent_radius,
            dt: cfg.physics.dt,
            damping: cfg.physics.damping,
            max_speed: cfg.physics.max_speed,
            max_accel: cfg.physics.max_accel,
        }
    }

    /// This follower's slot in the current pattern.
    pub fn slot(&self, obs: &LocalObservation) -> Vector2<f64> {
        slot(
            obs.formation_size,
            obs.rank,
            obs.pos + obs.target_rel,
            self.shape,
        )
    }

    /// The desired velocity before it is turned into an acceleration: `obstacles` are
    /// avoided, `route_obstacles` planned around.
    pub fn desired_velocity(
        &self,
        obs: &LocalObservation,
        obstacles: &[ObstacleEstimate],
        route_obstacles: &[ObstacleEstimate],
    ) -> Vector2<f64> {
        let c = &self.c;
        let to_slot = navigation_offset(obs.pos, self.slot(obs), route_obstacles);
        let dist = to_slot.norm();
        let mut v = if dist > 1e-9 {
            to_slot * (c.kp.min(c.cruise_speed / dist))
        } else {
            Vector2::zeros()
        };
        for o in obstacles {
            let rel = obs.pos - o.center;
            let d = rel.norm();
            if d < 1e-9 {
                continue;
            }
            let gap = d - o.radius - self.agent_radius;
            if gap >= c.obstacle_influence {
                continue;
            }
            let n = rel / d;
            let w = ((c.obstacle_influence - gap) / c.obstacle_influence).clamp(0.0, 1.0);
            let inward = v.dot(&n);
            if inward < 0.0 {
                // Turn the inward part along the tangent on the side v already leans to.
                let t = perp(n);
                let side = if v.dot(&t) >= 0.0 { t } else { -t };
                v += w * (-inward) * (n + side);
            }
            let close = c.obstacle_influence * 0.5 - gap;
            if close > 0.0 {
                v += n * c.obstacle_gain * close;
            }
        }
        for nb in &obs.neighbours {
            let d = nb.rel_pos.norm();
            if d < 1e-9 || d >= c.separation {
                continue;
            }
            let away = -nb.rel_pos / d;
            let push = c.separation_gain * (c.separation - d);
            v += push * (away + 0.5 * perp(away));
        }
        let speed = v.norm();
        if speed > self.max_speed {
            v *= self.max_speed / speed;
        }
        v
    }

    /// The commanded acceleration.
    pub fn act(
        &self,
        obs: &LocalObservation,
        obstacles: &[ObstacleEstimate],
        route_obstacles: &[ObstacleEstimate],
    ) -> Vector2<f64> {
        let v_des = self.desired_velocity(obs, obstacles, route_obstacles);
        let mut a = self.c.velocity_gain * (v_des - (1.0 - self.damping) * obs.vel) / self.dt;
        let n = a.norm();
        if n > self.max_accel {
            a *= self.max_accel / n;
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::Neighbour;

    fn obs(pos: Vector2<f64>, target: Vector2<f64>) -> LocalObservation {
        LocalObservation {
            id: 0,
            tick: 0,
            pos,
            vel: Vector2::zeros(),
            neighbours: vec![],
            local_obstacles: vec![],
            target_rel: target - pos,
            formation_size: 1,
            rank: 0,
        }
    }

    #[test]
    fn heads_for_its_slot_and_stops_there() {
        let cfg = SwarmConfig::default_config();
        let c = ClassicalController::new(&cfg);
        let o = obs(Vector2::zeros(), Vector2::new(3.0, 0.0));
        let a = c.act(&o, &[], &[]);
        assert!(a.x > 0.0 && a.y.abs() < 1e-12);
        assert!(c.desired_velocity(&o, &[], &[]).norm() <= cfg.controller.cruise_speed + 1e-12);
        let at = obs(Vector2::new(3.0, 0.0), Vector2::new(3.0, 0.0));
        assert!(c.act(&at, &[], &[]).norm() < 1e-12);
    }

    #[test]
    fn slides_around_an_obstacle_in_the_way() {
        let cfg = SwarmConfig::default_config();
        let c = ClassicalController::new(&cfg);
        let o = obs(Vector2::zeros(), Vector2::new(3.0, 0.0));
        let blocker = ObstacleEstimate {
            center: Vector2::new(0.35, 0.01),
            radius: 0.25,
        };
        let v = c.desired_velocity(&o, &[blocker], &[]);
        let n = (o.pos - blocker.center).normalize();
        assert!(
            v.dot(&-n) < 0.05,
            "no longer heads into the obstacle: {v:?}"
        );
        assert!(v.norm() > 0.2, "keeps moving: {v:?}");
    }

    #[test]
    fn simulated_follower_reaches_its_slot_around_an_obstacle() {
        // Closed loop through the real physics.
        let cfg = SwarmConfig::default_config();
        let c = ClassicalController::new(&cfg);
        let target = Vector2::new(3.0, 0.0);
        let blocker = ObstacleEstimate {
            center: Vector2::new(1.5, 0.0),
            radius: 0.25,
        };
        let obstacle = world::physics::Obstacle {
            pos: [1.5, 0.0],
            radius: 0.25,
        };
        let mut body = [world::physics::Body {
            pos: Vector2::zeros(),
            vel: Vector2::zeros(),
        }];
        let mut min_gap = f64::INFINITY;
        for _ in 0..200 {
            let mut o = obs(body[0].pos, target);
            o.vel = body[0].vel;
            let a = c.act(&o, &[blocker], &[]);
            let f = world::physics::action_force(&cfg.physics, a);
            world::physics::step(&cfg.physics, &mut body, &[obstacle], &[f]);
            min_gap = min_gap.min((body[0].pos - blocker.center).norm() - 0.3);
        }
        assert!(
            (body[0].pos - target).norm() < 0.05,
            "ended at {:?}",
            body[0].pos
        );
        assert!(min_gap > 0.0, "touched the obstacle: gap {min_gap}");
    }

    #[test]
    fn with_the_route_it_goes_round_a_wall_without_it_it_stalls() {
        // A row of six obstacles 0.05 m apart across the way, shifted up: the way is below.
        let cfg = SwarmConfig::default_config();
        let c = ClassicalController::new(&cfg);
        let target = Vector2::new(3.0, 0.0);
        let row: Vec<ObstacleEstimate> = (0..6)
            .map(|i| ObstacleEstimate {
                center: Vector2::new(1.5, 0.3 + (i as f64 - 2.5) * 0.55),
                radius: 0.25,
            })
            .collect();
        let physical: Vec<world::physics::Obstacle> = row
            .iter()
            .map(|o| world::physics::Obstacle {
                pos: [o.center.x, o.center.y],
                radius: o.radius,
            })
            .collect();
        let fly = |routed: bool| {
            let mut body = [world::physics::Body {
                pos: Vector2::zeros(),
                vel: Vector2::zeros(),
            }];
            for tick in 0..300 {
                let mut o = obs(body[0].pos, target);
                o.vel = body[0].vel;
                let route = if routed { &row[..] } else { &[][..] };
                let a = c.act(&o, &row, route);
                let f = world::physics::action_force(&cfg.physics, a);
                world::physics::step(&cfg.physics, &mut body, &physical, &[f]);
                if (body[0].pos - target).norm() < 0.05 {
                    return Some(tick);
                }
            }
            None
        };
        let routed = fly(true).expect("the routed controller reaches its slot");
        assert!(
            fly(false).is_none_or(|t| t > routed + 10),
            "{:?} vs {routed}",
            fly(false)
        );
    }

    #[test]
    fn neighbours_closer_than_separation_push_apart() {
        let cfg = SwarmConfig::default_config();
        let c = ClassicalController::new(&cfg);
        let mut o = obs(Vector2::new(3.0, 0.0), Vector2::new(3.0, 0.0));
        o.neighbours = vec![Neighbour {
            id: 1,
            rel_pos: Vector2::new(0.1, 0.0),
            rel_vel: Vector2::zeros(),
        }];
        let v = c.desired_velocity(&o, &[], &[]);
        assert!(v.x < 0.0);
    }
}
