//! The physics against MPE2 itself: a fixture produced once by
//! `world/tests/fixtures/gen_mpe2_golden.py` (mpe2 1.1.1), both integration orders.

use ipc_types::config::Integration;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use serde_json::Value;
use world::physics::{step, Body, Obstacle};

fn v2(v: &Value) -> Vector2<f64> {
    Vector2::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
}

#[test]
fn matches_mpe2_in_both_integration_orders() {
    let text = include_str!("fixtures/mpe2_golden.json");
    let fx: Value = serde_json::from_str(text).unwrap();
    let p = &fx["params"];
    let mut cfg = SwarmConfig::default_config().physics;
    cfg.dt = p["dt"].as_f64().unwrap();
    cfg.damping = p["damping"].as_f64().unwrap();
    cfg.contact_force = p["contact_force"].as_f64().unwrap();
    cfg.contact_margin = p["contact_margin"].as_f64().unwrap();
    cfg.mass = p["mass"].as_f64().unwrap();
    cfg.max_speed = p["max_speed"].as_f64().unwrap();
    cfg.agent_radius = p["agent_size"].as_f64().unwrap();
    let obstacles: Vec<Obstacle> = fx["obstacles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| Obstacle {
            pos: [o[0].as_f64().unwrap(), o[1].as_f64().unwrap()],
            radius: p["obstacle_size"].as_f64().unwrap(),
        })
        .collect();
    for (mode, integration) in [
        ("pettingzoo_v3", Integration::PettingzooV3),
        ("original", Integration::Original),
    ] {
        cfg.integration = integration;
        let mut bodies: Vec<Body> = fx["init_pos"]
            .as_array()
            .unwrap()
            .iter()
            .zip(fx["init_vel"].as_array().unwrap())
            .map(|(p, v)| Body {
                pos: v2(p),
                vel: v2(v),
            })
            .collect();
        let expect = &fx["modes"][mode];
        let mut worst = 0.0f64;
        for (k, forces) in fx["forces"].as_array().unwrap().iter().enumerate() {
            let f: Vec<Vector2<f64>> = forces.as_array().unwrap().iter().map(v2).collect();
            step(&cfg, &mut bodies, &obstacles, &f);
            for (i, b) in bodies.iter().enumerate() {
                let ep = v2(&expect["pos"][k][i]);
                let ev = v2(&expect["vel"][k][i]);
                worst = worst.max((b.pos - ep).norm()).max((b.vel - ev).norm());
            }
        }
        assert!(worst < 1e-12, "{mode}: worst deviation from MPE2 {worst:e}");
    }
}
