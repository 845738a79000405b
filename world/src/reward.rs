//! Per-agent reward terms (the paper's Eq. 5: formation + navigation + obstacle avoidance,
//! plus a collision penalty). The weights live in `[reward]` of the config; the MAPPO
//! training sums `total()`.

use crate::formation::{pattern, Shape};
use crate::physics::Obstacle;
use ipc_types::config::{RewardConfig, SwarmConfig};
use nalgebra::Vector2;

/// The reward of one agent at one step, by term (already weighted).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RewardTerms {
    /// `-w_f * H`: shared by all agents, the Hausdorff formation error.
    pub formation: f64,
    /// `-w_n * d(agent, its slot)`: the slot by rank among the live ids
    /// ([`crate::formation::slot`]), the same rule the followers use.
    pub navigation: f64,
    /// `-w_a * sum_o max(0, 1 - gap_o / margin)`: grows as the agent nears an obstacle edge.
    pub avoidance: f64,
    /// `-w_v * sum_o max(0, 1 - gap_o / margin) * max(0, v . u_o) / max_speed`, with `u_o`
    /// the unit vector to the obstacle: heading into a near obstacle costs at once, so the
    /// action that turns away is told apart from the one that does not in the same step.
    pub approach: f64,
    /// `-w_c * contacts`: agents or obstacles overlapping this agent.
    pub collision: f64,
    /// `+b` while the swarm is in formation (shared).
    pub formed: f64,
    /// `-w_h * |v| / max_speed` while the agent is within `formation.success_error` of its
    /// slot: a follower on its slot should hold still, not dither around it.
    pub hover: f64,
}

impl RewardTerms {
    /// Sum of the terms.
    pub fn total(&self) -> f64 {
        self.formation
            + self.navigation
            + self.avoidance
            + self.approach
            + self.collision
            + self.formed
            + self.hover
    }
}

/// Rewards of the live agents at `positions` moving at `velocities` (ascending id, so
/// index = rank).
pub fn rewards(
    cfg: &SwarmConfig,
    positions: &[Vector2<f64>],
    velocities: &[Vector2<f64>],
    obstacles: &[Obstacle],
    target: Vector2<f64>,
) -> Vec<RewardTerms> {
    let w: &RewardConfig = &cfg.reward;
    let r = cfg.physics.agent_radius;
    let max_speed = cfg.physics.max_speed.max(1e-9);
    let slots = pattern(positions.len(), target, Shape::of(&cfg.formation));
    let h = crate::formation::hausdorff(positions, &slots);
    let formed = if !positions.is_empty() && h <= cfg.formation.success_error {
        w.formed_bonus
    } else {
        0.0
    };
    positions
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let to_slot = (p - slots[i]).norm();
            let mut proximity = 0.0;
            let mut closing = 0.0;
            let mut contacts = 0usize;
            let v = velocities.get(i).copied().unwrap_or_default();
            for o in obstacles {
                let to = o.center() - p;
                let gap = to.norm() - o.radius - r;
                if w.avoidance_margin > 0.0 && gap < w.avoidance_margin {
                    let near = 1.0 - gap.max(0.0) / w.avoidance_margin;
                    proximity += near;
                    if to.norm() > 0.0 {
                        closing += near * (v.dot(&to) / to.norm()).max(0.0) / max_speed;
                    }
                }
                if gap < 0.0 {
                    contacts += 1;
                }
            }
            for (j, q) in positions.iter().enumerate() {
                if j != i && (p - q).norm() < 2.0 * r {
                    contacts += 1;
                }
            }
            RewardTerms {
                formation: -w.formation * h,
                navigation: -w.navigation * to_slot,
                avoidance: -w.avoidance * proximity,
                approach: -w.approach * closing,
                collision: -w.collision * contacts as f64,
                formed,
                hover: if to_slot <= cfg.formation.success_error {
                    -w.hover * v.norm() / max_speed
                } else {
                    0.0
                },
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terms_by_hand() {
        let cfg = SwarmConfig::default_config();
        let t = Vector2::new(3.0, 3.0);
        let mut pos = pattern(3, t, Shape::of(&cfg.formation));
        // In formation, far from obstacles: only the formed bonus.
        let far = [Obstacle {
            pos: [-3.0, -3.0],
            radius: 0.25,
        }];
        let still = vec![Vector2::zeros(); 3];
        for r in rewards(&cfg, &pos, &still, &far, t) {
            assert!((r.total() - cfg.reward.formed_bonus).abs() < 1e-12);
        }
        // Agent 0 moved 0.2 m off its slot, touching an obstacle.
        pos[0] += Vector2::new(0.2, 0.0);
        let touch = [Obstacle {
            pos: [pos[0].x + 0.29, pos[0].y],
            radius: 0.25,
        }];
        let r = rewards(&cfg, &pos, &still, &touch, t);
        assert!((r[0].navigation + cfg.reward.navigation * 0.2).abs() < 1e-9);
        assert!((r[0].formation + cfg.reward.formation * 0.2).abs() < 1e-9);
        assert_eq!(r[0].collision, -cfg.reward.collision);
        assert!(
            (r[0].avoidance + cfg.reward.avoidance).abs() < 1e-12,
            "{:?}",
            r[0]
        );
        assert_eq!(r[1].collision, 0.0);
        assert_eq!(r[1].formation, r[0].formation, "formation term is shared");
        assert_eq!(r[0].formed, 0.0, "0.2 m off is not formed");
        assert_eq!(r[0].approach, 0.0, "at rest nothing closes in");
        // Moving at half the top speed, 60 degrees off the line to the obstacle (touching it:
        // proximity 1): closing speed 0.25 max_speed. Moving away costs nothing.
        let v = cfg.physics.max_speed * 0.5;
        let mut vel = still.clone();
        vel[0] = Vector2::new(v * 0.5, v * 0.75f64.sqrt());
        let r = rewards(&cfg, &pos, &vel, &touch, t);
        assert!(
            (r[0].approach + cfg.reward.approach * 0.25).abs() < 1e-9,
            "{:?}",
            r[0]
        );
        vel[0] = Vector2::new(-v, 0.0);
        assert_eq!(rewards(&cfg, &pos, &vel, &touch, t)[0].approach, 0.0);
    }
}
