//! One episode in memory: scenario, bodies, who is alive, contact statistics. The world
//! process, the replay tool and offline tools step episodes through [`Sim`].

use crate::formation::{formation_error, pattern, Shape};
use crate::physics::{self, Body, Obstacle};
use crate::reward::{rewards, RewardTerms};
use crate::scenario::Scenario;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use std::collections::HashSet;

/// Contact and separation statistics over an episode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimStats {
    /// Follower pairs that came into contact (counted once per contact onset).
    pub agent_collisions: u64,
    /// Follower-obstacle contacts (counted once per onset).
    pub obstacle_collisions: u64,
    /// Smallest centre distance between two live followers seen so far.
    pub min_separation: f64,
    /// Smallest gap between a follower's edge and an obstacle's edge seen so far.
    pub min_obstacle_gap: f64,
}

/// An episode being simulated.
#[derive(Debug, Clone)]
pub struct Sim {
    cfg: SwarmConfig,
    /// The layout.
    pub scenario: Scenario,
    /// Every follower's body (dead ones keep their last state).
    pub bodies: Vec<Body>,
    /// Whether each follower is alive.
    pub alive: Vec<bool>,
    /// Steps taken.
    pub tick: u64,
    /// Statistics so far.
    pub stats: SimStats,
    agent_contacts: HashSet<(usize, usize)>,
    obstacle_contacts: HashSet<(usize, usize)>,
}

impl Sim {
    /// A fresh episode at the scenario's start positions, at rest.
    pub fn new(cfg: &SwarmConfig, scenario: Scenario) -> Self {
        let bodies = scenario
            .start
            .iter()
            .map(|p| Body {
                pos: Vector2::new(p[0], p[1]),
                vel: Vector2::zeros(),
            })
            .collect::<Vec<_>>();
        let n = bodies.len();
        let mut sim = Self {
            cfg: cfg.clone(),
            scenario,
            bodies,
            alive: vec![true; n],
            tick: 0,
            stats: SimStats {
                agent_collisions: 0,
                obstacle_collisions: 0,
                min_separation: f64::INFINITY,
                min_obstacle_gap: f64::INFINITY,
            },
            agent_contacts: HashSet::new(),
            obstacle_contacts: HashSet::new(),
        };
        sim.update_stats();
        sim
    }

    /// The configuration the episode runs under.
    pub fn config(&self) -> &SwarmConfig {
        &self.cfg
    }

    /// Number of followers the episode started with.
    pub fn n_followers(&self) -> usize {
        self.bodies.len()
    }

    /// Live followers.
    pub fn formation_size(&self) -> usize {
        self.alive.iter().filter(|a| **a).count()
    }

    /// Ids of the live followers.
    pub fn alive_ids(&self) -> Vec<usize> {
        (0..self.bodies.len()).filter(|&i| self.alive[i]).collect()
    }

    /// Positions of the live followers (ascending id).
    pub fn live_positions(&self) -> Vec<Vector2<f64>> {
        self.alive_ids()
            .iter()
            .map(|&i| self.bodies[i].pos)
            .collect()
    }

    /// The obstacles.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.scenario.obstacles
    }

    /// Target pattern for the current formation size.
    pub fn pattern(&self) -> Vec<Vector2<f64>> {
        pattern(
            self.formation_size(),
            self.scenario.target(),
            Shape::of(&self.cfg.formation),
        )
    }

    /// Hausdorff error of the live followers against their pattern.
    pub fn formation_error(&self) -> f64 {
        formation_error(
            &self.live_positions(),
            self.scenario.target(),
            Shape::of(&self.cfg.formation),
        )
    }

    /// Whether the live followers are in formation.
    pub fn formed(&self) -> bool {
        self.formation_size() > 0 && self.formation_error() <= self.cfg.formation.success_error
    }

    /// Removes follower `id` from the episode: it no longer moves, collides or counts.
    pub fn kill(&mut self, id: usize) {
        if id < self.alive.len() {
            self.alive[id] = false;
            self.agent_contacts.retain(|&(a, b)| a != id && b != id);
            self.obstacle_contacts.retain(|&(a, _)| a != id);
        }
    }

    /// Where follower `id` takes off when it returns: at rest in the start box, the spot
    /// nearest its own start that keeps `lockstep.return_clearance` from every live
    /// follower and the scenario's obstacle clearance from every obstacle. `None`: no spot
    /// of the box does (the world then lets it wait).
    pub fn return_spot(&self, id: usize) -> Option<Vector2<f64>> {
        // A 0.1 m grid over the box, nearest the own start first: a take-off spot a
        // vehicle's operator would pick, deterministic for the replay.
        const STEP: f64 = 0.1;
        let s = &self.cfg.scenario;
        let half = match s.layout {
            ipc_types::config::Layout::Scattered => s.start_half_size,
            ipc_types::config::Layout::Wall => s.wall.start_half_size,
        };
        let own = self.scenario.start.get(id).copied().unwrap_or([0.0, 0.0]);
        let own = Vector2::new(own[0], own[1]);
        let k = (half / STEP).floor() as i64;
        let mut spots: Vec<Vector2<f64>> = (-k..=k)
            .flat_map(|i| (-k..=k).map(move |j| Vector2::new(i as f64 * STEP, j as f64 * STEP)))
            .chain(std::iter::once(own))
            .collect();
        spots.sort_by(|a, b| (a - own).norm().total_cmp(&(b - own).norm()));
        let r = self.cfg.physics.agent_radius;
        let live = self.live_positions();
        spots.into_iter().find(|p| {
            live.iter()
                .all(|q| (p - q).norm() >= self.cfg.lockstep.return_clearance)
                && self
                    .scenario
                    .obstacles
                    .iter()
                    .all(|o| (p - o.center()).norm() - o.radius - r >= s.obstacle_clearance)
        })
    }

    /// Brings follower `id` back into the episode at rest at `at` (a [`Self::return_spot`]).
    pub fn revive(&mut self, id: usize, at: Vector2<f64>) {
        if id < self.alive.len() {
            self.bodies[id] = Body {
                pos: at,
                vel: Vector2::zeros(),
            };
            self.alive[id] = true;
            self.update_stats();
        }
    }

    /// Steps the physics with one commanded acceleration per follower (dead ones ignored).
    pub fn step(&mut self, accel: &[Vector2<f64>]) {
        let ids = self.alive_ids();
        let mut live: Vec<Body> = ids.iter().map(|&i| self.bodies[i]).collect();
        let forces: Vec<Vector2<f64>> = ids
            .iter()
            .map(|&i| {
                physics::action_force(&self.cfg.physics, accel.get(i).copied().unwrap_or_default())
            })
            .collect();
        physics::step(
            &self.cfg.physics,
            &mut live,
            &self.scenario.obstacles,
            &forces,
        );
        for (k, &i) in ids.iter().enumerate() {
            self.bodies[i] = live[k];
        }
        self.tick += 1;
        self.update_stats();
    }

    /// Reward terms of the live followers (ascending id).
    pub fn rewards(&self) -> Vec<RewardTerms> {
        rewards(
            &self.cfg,
            &self.live_positions(),
            &self
                .alive_ids()
                .iter()
                .map(|&i| self.bodies[i].vel)
                .collect::<Vec<_>>(),
            &self.scenario.obstacles,
            self.scenario.target(),
        )
    }

    fn update_stats(&mut self) {
        let ids = self.alive_ids();
        let r = self.cfg.physics.agent_radius;
        let mut agent_now = HashSet::new();
        let mut obstacle_now = HashSet::new();
        for (k, &i) in ids.iter().enumerate() {
            let p = self.bodies[i].pos;
            for &j in &ids[k + 1..] {
                let d = (p - self.bodies[j].pos).norm();
                self.stats.min_separation = self.stats.min_separation.min(d);
                if d < 2.0 * r {
                    agent_now.insert((i, j));
                }
            }
            for (o, obs) in self.scenario.obstacles.iter().enumerate() {
                let gap = (p - obs.center()).norm() - obs.radius - r;
                self.stats.min_obstacle_gap = self.stats.min_obstacle_gap.min(gap);
                if gap < 0.0 {
                    obstacle_now.insert((i, o));
                }
            }
        }
        self.stats.agent_collisions += agent_now.difference(&self.agent_contacts).count() as u64;
        self.stats.obstacle_collisions +=
            obstacle_now.difference(&self.obstacle_contacts).count() as u64;
        self.agent_contacts = agent_now;
        self.obstacle_contacts = obstacle_now;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dead_followers_stop_counting() {
        let cfg = SwarmConfig::default_config();
        let sc = Scenario::generate(&cfg, 3, 4).unwrap();
        let mut sim = Sim::new(&cfg, sc);
        sim.kill(2);
        let frozen = sim.bodies[2];
        sim.step(&[Vector2::new(1.0, 0.0); 4]);
        assert_eq!(sim.bodies[2], frozen);
        assert_eq!(sim.formation_size(), 3);
        assert_eq!(sim.live_positions().len(), 3);
        assert_eq!(sim.pattern().len(), 3);
        assert_eq!(sim.tick, 1);
    }

    #[test]
    fn a_returning_follower_takes_off_clear_of_everyone_nearest_its_start() {
        let cfg = SwarmConfig::default_config();
        let sc = Scenario::generate(&cfg, 3, 4).unwrap();
        let mut sim = Sim::new(&cfg, sc.clone());
        sim.kill(2);
        // Nobody moved: its own start is clear.
        let own = Vector2::new(sc.start[2][0], sc.start[2][1]);
        assert_eq!(sim.return_spot(2), Some(own));
        // A live follower parked on its start pushes it to the nearest clear spot.
        sim.bodies[0].pos = own;
        let spot = sim.return_spot(2).unwrap();
        let clearance = cfg.lockstep.return_clearance;
        for &i in &sim.alive_ids() {
            assert!((spot - sim.bodies[i].pos).norm() >= clearance, "{spot}");
        }
        assert!((spot - own).norm() < clearance + 0.1, "nearest: {spot}");
        sim.revive(2, spot);
        assert_eq!(sim.formation_size(), 4);
        assert_eq!(sim.bodies[2].vel, Vector2::zeros());
        sim.step(&[Vector2::zeros(); 4]);
        assert_eq!(sim.pattern().len(), 4);
        // A box full of live followers leaves no spot.
        let crowded = Scenario {
            start: (0..25)
                .map(|i| [(i % 5) as f64 - 2.0, (i / 5) as f64 - 2.0])
                .collect(),
            obstacles: vec![],
            ..sc
        };
        let mut sim = Sim::new(&cfg, crowded);
        sim.kill(12);
        sim.bodies[0].pos = Vector2::new(0.0, 0.0);
        let tight = SwarmConfig {
            lockstep: ipc_types::config::LockstepConfig {
                return_clearance: 1.5,
                ..cfg.lockstep.clone()
            },
            ..cfg
        };
        let sim = Sim { cfg: tight, ..sim };
        assert_eq!(sim.return_spot(12), None);
    }

    #[test]
    fn collisions_count_onsets_once() {
        let cfg = SwarmConfig::default_config();
        let sc = Scenario {
            seed: 0,
            start: vec![[-0.3, 0.0], [0.3, 0.0]],
            obstacles: vec![],
            target: [3.0, 3.0],
        };
        let mut sim = Sim::new(&cfg, sc);
        for _ in 0..20 {
            sim.step(&[Vector2::new(5.0, 0.0), Vector2::new(-5.0, 0.0)]);
        }
        assert_eq!(sim.stats.agent_collisions, 1, "{:?}", sim.stats);
        assert!(sim.stats.min_separation < 2.0 * cfg.physics.agent_radius);
    }
}
