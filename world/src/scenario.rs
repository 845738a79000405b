//! The seeded scenario generator: start positions, obstacles, target.
//!
//! Followers start uniformly in the start box with a minimum separation (rejection
//! sampling). The target is drawn from the configured set. Obstacles, by [`Layout`]:
//! - `scattered`: centres uniform in the obstacle square, rejected when closer than
//!   `radius + clearance` to the start box, `pattern radius + radius + clearance` to the
//!   target, or `2 * radius + clearance` to another obstacle;
//! - `wall`: a row across the line from the arena centre to the target, `wall.distance`
//!   out, `wall.gap` between neighbours, shifted sideways uniformly within `wall.max_shift`
//!   (redrawn while a piece would leave the obstacle square or come within
//!   `radius + clearance` of the start box or the pattern's keep-out).
//!
//! ChaCha8 keeps a seed's scenario identical across platforms and versions.

use crate::formation::Shape;
use crate::physics::Obstacle;
use ipc_types::config::Layout;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Attempts per sample before the generator gives up (the config is then too crowded).
const MAX_ATTEMPTS: usize = 100_000;

/// One episode's layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// The seed it was drawn from.
    pub seed: u64,
    /// Follower start positions.
    pub start: Vec<[f64; 2]>,
    /// Static obstacles.
    pub obstacles: Vec<Obstacle>,
    /// Centre of the target pattern.
    pub target: [f64; 2],
}

/// The configuration leaves no room for the requested layout.
#[derive(Debug, thiserror::Error)]
#[error("cannot place {what} for seed {seed} after {MAX_ATTEMPTS} attempts: the configured area is too crowded")]
pub struct ScenarioError {
    /// What could not be placed.
    pub what: String,
    /// The seed.
    pub seed: u64,
}

/// Distance from a point to the axis-aligned square `[-h, h]^2` (0 inside).
fn distance_to_square(p: Vector2<f64>, h: f64) -> f64 {
    let dx = (p.x.abs() - h).max(0.0);
    let dy = (p.y.abs() - h).max(0.0);
    (dx * dx + dy * dy).sqrt()
}

impl Scenario {
    /// Draws the scenario of `seed` for `n_followers` followers.
    pub fn generate(
        cfg: &SwarmConfig,
        seed: u64,
        n_followers: usize,
    ) -> Result<Self, ScenarioError> {
        Self::generate_with(cfg, seed, n_followers, cfg.scenario.n_obstacles)
    }

    /// As [`Self::generate`] with another obstacle count (e.g. 0 for obstacle-free training).
    pub fn generate_with(
        cfg: &SwarmConfig,
        seed: u64,
        n_followers: usize,
        n_obstacles: usize,
    ) -> Result<Self, ScenarioError> {
        Self::generate_layout(cfg, seed, n_followers, n_obstacles, cfg.scenario.layout)
    }

    /// As [`Self::generate_with`] with another layout.
    pub fn generate_layout(
        cfg: &SwarmConfig,
        seed: u64,
        n_followers: usize,
        n_obstacles: usize,
        layout: Layout,
    ) -> Result<Self, ScenarioError> {
        let s = &cfg.scenario;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let fail = |what: String| ScenarioError { what, seed };

        let t = s.targets[rng.random_range(0..s.targets.len())];
        let target = Vector2::new(t[0], t[1]);
        let start_half_size = match layout {
            Layout::Scattered => s.start_half_size,
            Layout::Wall => s.wall.start_half_size,
        };

        let mut start: Vec<Vector2<f64>> = Vec::with_capacity(n_followers);
        for i in 0..n_followers {
            let mut placed = false;
            for _ in 0..MAX_ATTEMPTS {
                let h = start_half_size;
                let p = Vector2::new(rng.random_range(-h..=h), rng.random_range(-h..=h));
                if start
                    .iter()
                    .all(|q| (p - q).norm() >= s.min_start_separation)
                {
                    start.push(p);
                    placed = true;
                    break;
                }
            }
            if !placed {
                return Err(fail(format!("follower {i} of {n_followers}")));
            }
        }

        let r = s.obstacle_radius;
        // The pattern's outermost ring (the configured radius up to 10 followers).
        let pattern_radius = crate::formation::outer_radius(n_followers, Shape::of(&cfg.formation))
            .max(cfg.formation.radius);
        let keep_out_target = pattern_radius + cfg.physics.agent_radius + r + s.obstacle_clearance;
        let mut obstacles: Vec<Obstacle> = Vec::with_capacity(n_obstacles);
        if layout == Layout::Wall {
            let w = &s.wall;
            let along = target.normalize();
            let across = Vector2::new(-along.y, along.x);
            let pitch = 2.0 * r + w.gap;
            let centre_offset = (n_obstacles as f64 - 1.0) / 2.0;
            for _ in 0..MAX_ATTEMPTS {
                let shift = rng.random_range(-w.max_shift..=w.max_shift);
                let row: Vec<Vector2<f64>> = (0..n_obstacles)
                    .map(|i| {
                        along * w.distance + across * (shift + (i as f64 - centre_offset) * pitch)
                    })
                    .collect();
                let ok = row.iter().all(|p| {
                    p.x.abs().max(p.y.abs()) <= s.obstacle_half_size
                        && distance_to_square(*p, start_half_size) >= r + s.obstacle_clearance
                        && (p - target).norm() >= keep_out_target
                });
                if ok {
                    obstacles.extend(row.iter().map(|p| Obstacle {
                        pos: [p.x, p.y],
                        radius: r,
                    }));
                    break;
                }
            }
            if obstacles.len() != n_obstacles {
                return Err(fail(format!("a wall of {n_obstacles} obstacles")));
            }
        }
        for i in obstacles.len()..n_obstacles {
            let mut placed = false;
            for _ in 0..MAX_ATTEMPTS {
                let h = s.obstacle_half_size;
                let p = Vector2::new(rng.random_range(-h..=h), rng.random_range(-h..=h));
                let ok = distance_to_square(p, s.start_half_size) >= r + s.obstacle_clearance
                    && (p - target).norm() >= keep_out_target
                    && obstacles
                        .iter()
                        .all(|o| (p - o.center()).norm() >= 2.0 * r + s.obstacle_clearance);
                if ok {
                    obstacles.push(Obstacle {
                        pos: [p.x, p.y],
                        radius: r,
                    });
                    placed = true;
                    break;
                }
            }
            if !placed {
                return Err(fail(format!("obstacle {i} of {n_obstacles}")));
            }
        }

        Ok(Self {
            seed,
            start: start.iter().map(|p| [p.x, p.y]).collect(),
            obstacles,
            target: [target.x, target.y],
        })
    }

    /// The target as a vector.
    pub fn target(&self) -> Vector2<f64> {
        Vector2::new(self.target[0], self.target[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formation::pattern;

    #[test]
    fn same_seed_same_scenario_other_seed_other() {
        let cfg = SwarmConfig::default_config();
        let a = Scenario::generate(&cfg, 11, 8).unwrap();
        let b = Scenario::generate(&cfg, 11, 8).unwrap();
        let c = Scenario::generate(&cfg, 12, 8).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.start, c.start);
    }

    /// Every rule the generator enforces, checked on its output (both layouts, 200 seeds,
    /// 1 to 64 followers, walls up to 8): starts in their box and apart, no start inside an obstacle, the
    /// target from the set, obstacles in their square, `radius + clearance` from the start
    /// box, `pattern radius + agent radius + radius + clearance` from the target, and
    /// `2 radius + clearance` from each other (a wall's neighbours exactly `2 radius + gap`).
    #[test]
    fn scenarios_are_valid() {
        let cfg = SwarmConfig::default_config();
        let s = &cfg.scenario;
        let r_agent = cfg.physics.agent_radius;
        for layout in [Layout::Scattered, Layout::Wall] {
            let start_half = match layout {
                Layout::Scattered => s.start_half_size,
                Layout::Wall => s.wall.start_half_size,
            };
            // A wall cannot keep clear of a 64-follower ring pattern (the generator says
            // so): walls are the paper's sizes' layout.
            let sizes: &[usize] = match layout {
                Layout::Scattered => &[1, 3, 8, 64],
                Layout::Wall => &[1, 3, 8],
            };
            for seed in 0..200 {
                for &n in sizes {
                    let sc =
                        Scenario::generate_layout(&cfg, seed, n, s.n_obstacles, layout).unwrap();
                    let at = format!("{layout:?} seed {seed} n {n}");
                    assert_eq!(sc.start.len(), n);
                    assert_eq!(sc.obstacles.len(), s.n_obstacles);
                    assert!(s.targets.contains(&sc.target));
                    for (i, p) in sc.start.iter().enumerate() {
                        assert!(p[0].abs() <= start_half && p[1].abs() <= start_half, "{at}");
                        for q in &sc.start[i + 1..] {
                            let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                            assert!(d >= s.min_start_separation, "{at}");
                        }
                        for o in &sc.obstacles {
                            let d = (Vector2::new(p[0], p[1]) - o.center()).norm();
                            assert!(d > o.radius + r_agent, "{at}: start inside obstacle");
                        }
                    }
                    let pattern_radius =
                        crate::formation::outer_radius(n, Shape::of(&cfg.formation))
                            .max(cfg.formation.radius);
                    for (i, o) in sc.obstacles.iter().enumerate() {
                        let c = o.center();
                        let clear = o.radius + s.obstacle_clearance;
                        assert!(
                            c.x.abs() <= s.obstacle_half_size && c.y.abs() <= s.obstacle_half_size,
                            "{at}: obstacle {i} outside its square"
                        );
                        let to_start = distance_to_square(c, start_half);
                        assert!(
                            to_start >= clear - 1e-12,
                            "{at}: obstacle {i} {to_start} m from the start box"
                        );
                        let to_target = (c - sc.target()).norm();
                        assert!(
                            to_target >= pattern_radius + r_agent + clear - 1e-12,
                            "{at}: obstacle {i} {to_target} m from the target"
                        );
                        for p in &sc.obstacles[i + 1..] {
                            let d = (p.center() - c).norm();
                            match layout {
                                Layout::Scattered => assert!(
                                    d >= 2.0 * o.radius + s.obstacle_clearance - 1e-12,
                                    "{at}: obstacles {d} m apart"
                                ),
                                Layout::Wall => assert!(
                                    d >= 2.0 * o.radius + s.wall.gap - 1e-9,
                                    "{at}: wall pieces {d} m apart"
                                ),
                            }
                        }
                    }
                }
            }
        }
    }

    /// The clearance check above is not vacuous: a scenario with two obstacles closer than
    /// `2 radius + clearance` is one it would reject.
    #[test]
    fn obstacle_clearance_is_what_the_generator_keeps() {
        let cfg = SwarmConfig::default_config();
        let s = &cfg.scenario;
        let mut closest = f64::INFINITY;
        for seed in 0..200 {
            let sc = Scenario::generate(&cfg, seed, 8).unwrap();
            for (i, o) in sc.obstacles.iter().enumerate() {
                for p in &sc.obstacles[i + 1..] {
                    closest = closest.min((p.center() - o.center()).norm());
                }
            }
        }
        let bound = 2.0 * s.obstacle_radius + s.obstacle_clearance;
        // Rejection sampling packs obstacles up to the bound: the closest pair of 200 seeds
        // is within 10% of it, so a generator that ignored the clearance would be caught.
        assert!(
            closest >= bound - 1e-12 && closest < bound * 1.1,
            "{closest} vs {bound}"
        );
    }

    #[test]
    fn walls_block_the_way_and_keep_clear_of_start_and_pattern() {
        let mut cfg = SwarmConfig::default_config();
        cfg.scenario.layout = Layout::Wall;
        let s = &cfg.scenario;
        let mut shifts = Vec::new();
        for seed in 0..200 {
            let sc = Scenario::generate(&cfg, seed, 8).unwrap();
            assert_eq!(sc.obstacles.len(), s.n_obstacles);
            for p in &sc.start {
                assert!(p[0].abs().max(p[1].abs()) <= s.wall.start_half_size);
            }
            let slots = pattern(8, sc.target(), Shape::of(&cfg.formation));
            for (i, o) in sc.obstacles.iter().enumerate() {
                assert!(o.pos[0].abs().max(o.pos[1].abs()) <= s.obstacle_half_size);
                assert!(
                    distance_to_square(o.center(), s.wall.start_half_size)
                        >= o.radius + s.obstacle_clearance
                );
                for q in &slots {
                    assert!((q - o.center()).norm() > o.radius + cfg.physics.agent_radius);
                }
                // Neighbours too close for a follower to pass between.
                if let Some(n) = sc.obstacles.get(i + 1) {
                    let gap = (n.center() - o.center()).norm() - 2.0 * o.radius;
                    assert!(gap < 2.0 * cfg.physics.agent_radius, "gap {gap}");
                }
            }
            // The row crosses the line from the arena centre to the target, offset sideways.
            let t = sc.target().normalize();
            let mid = (sc.obstacles[0].center() + sc.obstacles[5].center()) / 2.0;
            assert!((mid.dot(&t) - s.wall.distance).abs() < 1e-9);
            shifts.push(mid.perp(&t));
        }
        let max = shifts.iter().cloned().fold(0.0f64, |a, b| a.max(b.abs()));
        assert!(max <= s.wall.max_shift + 1e-9 && max > 0.5 * s.wall.max_shift);
        // The scattered layout (codec and detector datasets) is unchanged by the option.
        let scattered = SwarmConfig::default_config();
        let a = Scenario::generate(&scattered, 3, 8).unwrap();
        let b = Scenario::generate_layout(&cfg, 3, 8, 6, Layout::Scattered).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn impossible_layouts_are_errors() {
        let mut cfg = SwarmConfig::default_config();
        cfg.scenario.min_start_separation = 3.0;
        let err = Scenario::generate(&cfg, 1, 8).unwrap_err();
        assert!(err.to_string().contains("follower"));
    }
}
