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

#[cfg(test)]
mod tests {
    use super::*;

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
