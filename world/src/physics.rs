//! MPE-style point-mass physics (multi-agent particle environments, MPE2's `core.py`).
//!
//! Per step, in MPE2's phases: (1) action force `F_i = m * clip(a_i, max_accel)`;
//! (2) environment force: every pair of colliding entities (followers first, then obstacles,
//! pairs `a < b`) pushes apart with `F = c * pen * (p_a - p_b) / d`, where
//! `pen = k * softplus(-(d - (r_a + r_b)) / k)` and `k = contact_margin`; obstacles never
//! move; (3) integrate in the configured order (see [`Integration`]); speed clipped to
//! `max_speed`. The arithmetic follows MPE2's operation order so results match it to the
//! last bit (tested against a fixture produced by MPE2 itself).
//!
//! Infallible and I/O-free: the world loop, the replay tool and the (later) vectorised
//! training environment all step through [`step`].

use ipc_types::config::{Integration, PhysicsConfig};
use nalgebra::Vector2;

/// A movable point mass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Body {
    /// Position, metres.
    pub pos: Vector2<f64>,
    /// Velocity, m/s.
    pub vel: Vector2<f64>,
}

/// A static, colliding disc.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Obstacle {
    /// Centre, metres.
    pub pos: [f64; 2],
    /// Radius, metres.
    pub radius: f64,
}

impl Obstacle {
    /// Centre as a vector.
    pub fn center(&self) -> Vector2<f64> {
        Vector2::new(self.pos[0], self.pos[1])
    }
}

/// `log(1 + exp(x))` computed as numpy's `logaddexp(0, x)` does, so contact forces match MPE.
fn softplus(x: f64) -> f64 {
    if x == 0.0 {
        std::f64::consts::LN_2
    } else if x < 0.0 {
        (x.exp()).ln_1p()
    } else {
        x + (-x).exp().ln_1p()
    }
}

/// Contact force on `a` from `b` (the force on `b` is its negative). Coincident centres
/// (d = 0, where MPE divides by zero) push apart along +x so that the result stays finite.
pub fn contact_force(
    cfg: &PhysicsConfig,
    pa: Vector2<f64>,
    ra: f64,
    pb: Vector2<f64>,
    rb: f64,
) -> Vector2<f64> {
    let delta = pa - pb;
    let dist = (delta.x * delta.x + delta.y * delta.y).sqrt();
    let k = cfg.contact_margin;
    let penetration = softplus(-(dist - (ra + rb)) / k) * k;
    if dist == 0.0 {
        return Vector2::new(cfg.contact_force * penetration, 0.0);
    }
    Vector2::new(
        cfg.contact_force * delta.x / dist * penetration,
        cfg.contact_force * delta.y / dist * penetration,
    )
}

/// The commanded acceleration clipped to `max_accel` and turned into a force.
pub fn action_force(cfg: &PhysicsConfig, accel: Vector2<f64>) -> Vector2<f64> {
    let n = accel.norm();
    let a = if n > cfg.max_accel {
        accel * (cfg.max_accel / n)
    } else {
        accel
    };
    a * cfg.mass
}

/// Advances `bodies` one step under external `forces` (one per body, already including the
/// action). All bodies have radius `cfg.agent_radius`.
pub fn step(
    cfg: &PhysicsConfig,
    bodies: &mut [Body],
    obstacles: &[Obstacle],
    forces: &[Vector2<f64>],
) {
    debug_assert_eq!(bodies.len(), forces.len());
    let n = bodies.len();
    let mut f: Vec<Vector2<f64>> = forces.to_vec();
    let r = cfg.agent_radius;
    // Environment force, pairs a < b over [bodies..., obstacles...] as MPE iterates them.
    for a in 0..n {
        for b in (a + 1)..n {
            let fa = contact_force(cfg, bodies[a].pos, r, bodies[b].pos, r);
            f[a] = fa + f[a];
            f[b] = -fa + f[b];
        }
        for o in obstacles {
            let fa = contact_force(cfg, bodies[a].pos, r, o.center(), o.radius);
            f[a] = fa + f[a];
        }
    }
    for (body, force) in bodies.iter_mut().zip(&f) {
        integrate(cfg, body, *force);
    }
}

fn integrate(cfg: &PhysicsConfig, body: &mut Body, force: Vector2<f64>) {
    let old_vel = body.vel;
    let mut v = body.vel * (1.0 - cfg.damping);
    v += (force / cfg.mass) * cfg.dt;
    let speed = (v.x * v.x + v.y * v.y).sqrt();
    if speed > cfg.max_speed {
        v = v / speed * cfg.max_speed;
    }
    body.pos += match cfg.integration {
        Integration::Original => v * cfg.dt,
        Integration::PettingzooV3 => old_vel * cfg.dt,
    };
    body.vel = v;
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::SwarmConfig;

    fn cfg(integration: Integration) -> PhysicsConfig {
        PhysicsConfig {
            integration,
            ..SwarmConfig::default_config().physics
        }
    }

    #[test]
    fn free_step_by_hand_both_orders() {
        // v0 = (0.4, 0), F = (1, 2), m = 1, dt 0.1, damping 0.25, no contact.
        for (mode, expect_pos) in [
            // new velocity: v = 0.3 + 0.1 = 0.4, 0.2 -> p = (0.04, 0.02)
            (Integration::Original, Vector2::new(0.04, 0.02)),
            // old velocity: p = (0.04, 0)
            (Integration::PettingzooV3, Vector2::new(0.04, 0.0)),
        ] {
            let c = cfg(mode);
            let mut b = [Body {
                pos: Vector2::zeros(),
                vel: Vector2::new(0.4, 0.0),
            }];
            step(&c, &mut b, &[], &[Vector2::new(1.0, 2.0)]);
            assert!(
                (b[0].vel - Vector2::new(0.4, 0.2)).norm() < 1e-12,
                "{mode:?}"
            );
            assert!((b[0].pos - expect_pos).norm() < 1e-12, "{mode:?}");
        }
    }

    #[test]
    fn speed_is_clipped() {
        let c = cfg(Integration::Original);
        let mut b = [Body {
            pos: Vector2::zeros(),
            vel: Vector2::new(0.9, 0.9),
        }];
        step(&c, &mut b, &[], &[Vector2::new(5.0, 5.0)]);
        assert!((b[0].vel.norm() - c.max_speed).abs() < 1e-12);
    }

    #[test]
    fn contact_force_by_hand() {
        let c = cfg(Integration::Original);
        // Overlap of 0.01 m between two agents of radius 0.05 at distance 0.09 along x:
        // pen = k * softplus(0.01 / k) = 0.01 + k*ln(1+e^-10), F = 100 * pen.
        let f = contact_force(&c, Vector2::new(0.09, 0.0), 0.05, Vector2::zeros(), 0.05);
        let pen = 0.01 + 1e-3 * (-10f64).exp().ln_1p();
        assert!((f.x - 100.0 * pen).abs() < 1e-9);
        assert_eq!(f.y, 0.0);
        // Far apart: negligible.
        let far = contact_force(&c, Vector2::new(1.0, 0.0), 0.05, Vector2::zeros(), 0.05);
        assert!(far.norm() < 1e-100);
        // Coincident centres stay finite.
        let same = contact_force(&c, Vector2::zeros(), 0.05, Vector2::zeros(), 0.05);
        assert!(same.x.is_finite() && same.x > 0.0);
        // Newton's third law through `step`: equal and opposite velocity changes.
        let mut b = [
            Body {
                pos: Vector2::new(-0.04, 0.0),
                vel: Vector2::zeros(),
            },
            Body {
                pos: Vector2::new(0.04, 0.0),
                vel: Vector2::zeros(),
            },
        ];
        step(&c, &mut b, &[], &[Vector2::zeros(), Vector2::zeros()]);
        assert!(b[0].vel.x < 0.0 && (b[0].vel + b[1].vel).norm() < 1e-12);
    }

    #[test]
    fn action_is_clipped_to_max_accel() {
        let c = cfg(Integration::Original);
        let f = action_force(&c, Vector2::new(30.0, 40.0));
        assert!((f.norm() - c.max_accel * c.mass).abs() < 1e-12);
        assert_eq!(
            action_force(&c, Vector2::new(1.0, 0.0)),
            Vector2::new(1.0, 0.0)
        );
    }
}
