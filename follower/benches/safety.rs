//! Safety layer cost per call (what a follower runs every tick), one thread:
//! `cargo bench -p follower --bench safety`. Prints a table per case: 7 neighbours and 6
//! obstacles with nothing binding (the usual tick), with constraints binding (the program is
//! solved), and with no admissible action (the least-violation fallback).

use follower::safety::{SafetyLayer, SensedNeighbour};
use follower::sensor::ObstacleEstimate;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use std::hint::black_box;
use std::time::Instant;

/// Seven neighbours on a ring of `ring` m around the follower, closing at `closing` m/s,
/// and six obstacles of 0.25 m just beyond them.
fn case(ring: f64, closing: f64) -> (Vec<SensedNeighbour>, Vec<ObstacleEstimate>) {
    let neighbours = (0..7)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / 7.0 + 0.3;
            let u = Vector2::new(a.cos(), a.sin());
            SensedNeighbour {
                rel_pos: u * ring,
                rel_vel: -u * closing,
            }
        })
        .collect();
    let obstacles = (0..6)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / 6.0;
            ObstacleEstimate {
                center: Vector2::new(a.cos(), a.sin()) * (ring + 0.4),
                radius: 0.25,
            }
        })
        .collect();
    (neighbours, obstacles)
}

fn main() -> anyhow::Result<()> {
    let layer = SafetyLayer::from_config(&SwarmConfig::default_config());
    let vel = Vector2::new(0.6, 0.2);
    let command = Vector2::new(4.0, 1.0);
    println!("| case | changed | infeasible | mean (us) | p50 (us) | p99 (us) |");
    println!("|---|---|---|---:|---:|---:|");
    for (name, ring, closing) in [
        ("7 neighbours + 6 obstacles, none binding", 0.9, 0.0),
        ("7 neighbours + 6 obstacles, binding", 0.2, 0.4),
        (
            "7 neighbours + 6 obstacles, no admissible action",
            0.125,
            1.5,
        ),
    ] {
        let (nbs, obs) = case(ring, closing);
        let first = layer.filter(Vector2::zeros(), vel, &nbs, &obs, command)?;
        let mut us = Vec::with_capacity(20_000);
        for _ in 0..20_000 {
            let t = Instant::now();
            let a = layer.filter(
                black_box(Vector2::zeros()),
                black_box(vel),
                black_box(&nbs),
                black_box(&obs),
                black_box(command),
            )?;
            us.push(t.elapsed().as_secs_f64() * 1e6);
            black_box(a);
        }
        us.sort_by(f64::total_cmp);
        let mean = us.iter().sum::<f64>() / us.len() as f64;
        println!(
            "| {name} | {} | {} | {mean:.2} | {:.2} | {:.2} |",
            first.changed,
            first.infeasible,
            us[us.len() / 2],
            us[us.len() * 99 / 100]
        );
    }
    Ok(())
}
