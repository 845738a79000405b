//! `swarm bench policy`: training throughput, projected training time, inference cost.

use anyhow::Result;

/// `swarm bench policy`: MAPPO training throughput per swarm size and stage, distillation
/// cost, the whole training's projected wall time, and the policy's inference per follower
/// tick at batch 1.
pub fn policy(
    cfg: &ipc_types::SwarmConfig,
    tc: &crate::policy::train::PolicyTrainConfig,
    iterations: usize,
) -> Result<String> {
    use crate::policy::env::VecEnv;
    use crate::policy::mappo::{Learner, Stage};
    use follower::observation::{ObstacleSource, OBS_DIM};
    use std::time::Instant;
    anyhow::ensure!(iterations >= 1, "--iterations must be >= 1");
    let source = ObstacleSource::Broadcast;
    let mut out =
        String::from("| N | stage | agent-steps/s | s per iteration |\n|---:|---|---:|---:|\n");
    // Stage a is trained once (shared by both sources); b and c once per source.
    let mut projected_s = 0.0;
    for &n in &tc.sizes {
        let mut learner = Learner::new(cfg.physics.max_accel, tc.ppo.clone(), n as u64)?;
        for (k, stage) in Stage::ALL.into_iter().enumerate() {
            let spec = crate::policy::train::stage_spec(cfg, tc, n, source, stage);
            let mut env = VecEnv::new(cfg, spec, tc.n_envs, 77 + n as u64)?;
            let t = Instant::now();
            let mut steps = 0usize;
            for _ in 0..iterations {
                let r = learner.collect(&mut env, stage)?;
                learner.update(&r, stage)?;
                steps += r.len();
            }
            let per_it = t.elapsed().as_secs_f64() / iterations as f64;
            let copies = if stage == Stage::Formation { 1.0 } else { 2.0 };
            projected_s += copies * per_it * tc.iterations[k] as f64;
            out += &format!(
                "| {n} | {} | {:.0} | {per_it:.2} |\n",
                stage.name(),
                steps as f64 / (per_it * iterations as f64)
            );
        }
    }
    // Distillation: its experience collection and epochs, timed on fresh teachers (the cost
    // does not depend on the weights), once per source.
    let mut teachers: Vec<(usize, Learner)> = tc
        .sizes
        .iter()
        .map(|&n| {
            Ok((
                n,
                Learner::new(cfg.physics.max_accel, tc.ppo.clone(), n as u64)?,
            ))
        })
        .collect::<Result<_>>()?;
    let csv = std::env::temp_dir().join(format!("bench-distill-{}.csv", std::process::id()));
    let t = Instant::now();
    crate::policy::train::distill(
        cfg,
        tc,
        &mut teachers,
        source,
        &csv,
        &crate::progress::Progress::new(0),
    )?;
    let distill_s = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&csv);
    projected_s += 2.0 * distill_s;
    // Inference at batch 1, as the follower runs it each tick.
    let policy = &teachers[0].1.actor;
    let mut obs = [0f32; OBS_DIM];
    for (i, v) in obs.iter_mut().enumerate() {
        *v = ((i * 37 % 11) as f32 - 5.0) / 5.0;
    }
    for _ in 0..100 {
        policy.act(&obs)?;
    }
    let mut us: Vec<f64> = (0..2000)
        .map(|_| {
            let t = Instant::now();
            policy.act(&obs).map(|_| t.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<Result<_, _>>()?;
    us.sort_by(f64::total_cmp);
    let mean = us.iter().sum::<f64>() / us.len() as f64;
    out += &format!(
        "\ndistillation ({} sizes, {} epochs): {distill_s:.1} s per source\n\
         projected training (iterations {:?}, stage a shared, b + c + distillation for both \
         sources): {:.1} min\n\
         policy inference per follower tick (batch 1): mean {mean:.1} us, p50 {:.1} us, \
         p99 {:.1} us\n",
        tc.sizes.len(),
        tc.distill_epochs,
        tc.iterations,
        projected_s / 60.0,
        us[us.len() / 2],
        us[us.len() * 99 / 100],
    );
    Ok(out)
}
