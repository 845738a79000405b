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
