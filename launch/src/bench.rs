//! `swarm bench lockstep`: real processes, no kill, the world's own timing per swarm size.

use crate::supervisor::{self, SwarmSpec};
use anyhow::{Context, Result};
use ipc_types::Instance;
use std::io::Write;
use std::path::Path;
use world::record::RunRecord;

/// One row of the table.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// Followers.
    pub followers: usize,
    /// Ticks stepped.
    pub ticks: u64,
    /// Lockstep ticks per second.
    pub ticks_per_s: f64,
    /// Round trip state -> all actions, mean / p50 / p99, microseconds.
    pub rt_us: [f64; 3],
}

/// Runs the lockstep benchmark for each swarm size; `base` provides binaries and config.
pub async fn lockstep(
    base: &SwarmSpec,
    sizes: &[usize],
    ticks: u64,
    out_dir: &Path,
) -> Result<Vec<BenchRow>> {
    let mut rows = Vec::new();
    for &n in sizes {
        let spec = SwarmSpec {
            instance: Instance::new(&format!("bench-{n}-{}", std::process::id()))?,
            followers: n,
            run_dir: out_dir.join(format!("n{n}")),
            kill: None,
            max_ticks: Some(ticks),
            progress: false,
            ..base.clone()
        };
        eprintln!("bench: {n} followers, {ticks} ticks ...");
        let outcome = supervisor::run(&spec).await?;
        anyhow::ensure!(
            outcome.world.is_some_and(|s| s.success()),
            "the world failed with {n} followers: see {}",
            spec.run_dir.join("logs/world.log").display()
        );
        let rec = RunRecord::load(&outcome.record_path).context("reading the bench record")?;
        let s = &rec.summary;
        rows.push(BenchRow {
            followers: n,
            ticks: s.ticks,
            ticks_per_s: s.ticks_per_s,
            rt_us: [
                s.round_trip_us_mean,
                s.round_trip_us_p50,
                s.round_trip_us_p99,
            ],
        });
    }
    let csv = out_dir.join("lockstep.csv");
    let mut w =
        std::fs::File::create(&csv).with_context(|| format!("creating {}", csv.display()))?;
    writeln!(
        w,
        "followers,ticks,ticks_per_s,rt_mean_us,rt_p50_us,rt_p99_us"
    )?;
    for r in &rows {
        writeln!(
            w,
            "{},{},{:.1},{:.1},{:.1},{:.1}",
            r.followers, r.ticks, r.ticks_per_s, r.rt_us[0], r.rt_us[1], r.rt_us[2]
        )?;
    }
    Ok(rows)
}

/// The table as Markdown.
pub fn table(rows: &[BenchRow]) -> String {
    let mut s = String::from("| followers | ticks | ticks/s | round trip mean (us) | p50 (us) | p99 (us) |\n|---:|---:|---:|---:|---:|---:|\n");
    for r in rows {
        s += &format!(
            "| {} | {} | {:.0} | {:.0} | {:.0} | {:.0} |\n",
            r.followers, r.ticks, r.ticks_per_s, r.rt_us[0], r.rt_us[1], r.rt_us[2]
        );
    }
    s
}

/// Per-frame cost of the semantic codec as the processes run it, on one thread at batch 1:
/// the leader's encode (network + quantiser + packing) and a follower's decode (unpacking,
/// power normalisation, its channel, network), plus the raw scheme for reference.
pub fn codec(cfg: &ipc_types::SwarmConfig, codec_dir: &Path, frames: usize) -> Result<String> {
    use follower::channel::Channel;
    use follower::scheme::ReceiveScheme;
    use ipc_types::config::ChannelKind;
    use leader::scheme::BroadcastScheme;
    use std::time::Instant;
    anyhow::ensure!(frames >= 1, "--frames must be >= 1");
    let images: Vec<ipc_types::GrayImage> = (0..16)
        .map(|s| crate::train::codec::dataset_image(cfg, 900_000 + s))
        .collect::<Result<_>>()?;
    let mut enc = leader::codec::SemanticScheme::load(codec_dir)?;
    let mut dec = follower::codec::SemanticReceiver::load(codec_dir, 0)?;
    let mut ch = Channel::new(ChannelKind::Awgn, 5.0, 1);
    let time = |f: &mut dyn FnMut(usize) -> Result<()>| -> Result<[f64; 3]> {
        for i in 0..frames.min(20) {
            f(i)?;
        }
        let mut us: Vec<f64> = (0..frames)
            .map(|i| {
                let t = Instant::now();
                f(i).map(|_| t.elapsed().as_secs_f64() * 1e6)
            })
            .collect::<Result<_>>()?;
        us.sort_by(f64::total_cmp);
        let mean = us.iter().sum::<f64>() / us.len() as f64;
        Ok([
            mean,
            us[us.len() / 2],
            us[(us.len() * 99 / 100).min(us.len() - 1)],
        ])
    };
    let payloads: Vec<Vec<u8>> = images
        .iter()
        .map(|i| enc.encode(i))
        .collect::<candle_core::Result<_>>()?;
    let raw_payloads: Vec<Vec<u8>> = images
        .iter()
        .map(|i| leader::scheme::RawScheme.encode(i))
        .collect::<candle_core::Result<_>>()?;
    let rows = [
        (
            "semantic encode (leader)",
            time(&mut |i| {
                enc.encode(&images[i % 16])?;
                Ok(())
            })?,
        ),
        (
            "semantic decode (follower)",
            time(&mut |i| {
                dec.decode(&payloads[i % 16], &mut ch)?;
                Ok(())
            })?,
        ),
        (
            "raw decode (follower)",
            time(&mut |i| {
                follower::scheme::RawReceiver.decode(&raw_payloads[i % 16], &mut ch)?;
                Ok(())
            })?,
        ),
    ];
    let mut t = String::from(
        "| per frame, batch 1, 1 thread | mean us | p50 us | p99 us |\n|---|---|---|---|\n",
    );
    for (name, [m, p50, p99]) in rows {
        t += &format!("| {name} | {m:.0} | {p50:.0} | {p99:.0} |\n");
    }
    t += &format!(
        "\nframe: {} bytes semantic, {} bytes raw ({frames} frames each)\n",
        payloads[0].len(),
        raw_payloads[0].len()
    );
    Ok(t)
}

/// `swarm bench policy`: MAPPO training throughput per swarm size and stage, distillation
/// cost, the whole training's projected wall time, and the policy's inference per follower
/// tick at batch 1.
pub fn policy(
    cfg: &ipc_types::SwarmConfig,
    tc: &crate::train::PolicyTrainConfig,
    iterations: usize,
) -> Result<String> {
    use crate::train::env::VecEnv;
    use crate::train::mappo::{Learner, Stage};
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
            let spec = crate::train::stage_spec(cfg, tc, n, source, stage);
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
    crate::train::distill(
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
