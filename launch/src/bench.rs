//! `swarm bench lockstep`: real processes, no kill, the world's own timing per swarm size
//! and configuration, and where each follower's CPU went (its exit summary's stages).

use crate::supervisor::{self, follower_summary_path, SwarmSpec};
use anyhow::{Context, Result};
use follower::timing::{Stage, StageTimes};
use ipc_types::Instance;
use std::path::Path;
use world::record::RunRecord;

/// One row of the table.
#[derive(Debug, Clone)]
pub struct BenchRow {
    /// The configuration's label (its file stem).
    pub config: String,
    /// Followers.
    pub followers: usize,
    /// Ticks stepped.
    pub ticks: u64,
    /// Lockstep ticks per second.
    pub ticks_per_s: f64,
    /// Round trip state -> all actions, mean / p50 / p99, microseconds.
    pub rt_us: [f64; 3],
    /// The tail: longest round trip, the share above 50 ms and the actions' own hop (p99),
    /// so that a tail cannot hide behind a percentile.
    pub timing: world::record::LockstepTiming,
    /// Mean CPU microseconds per follower-tick, by stage, over the followers that reported.
    pub cpu_us: StageTimes,
    /// Followers whose exit summary was read.
    pub reported: usize,
    /// Frames each of them decoded per tick answered (mean; the decode gate skips the rest).
    pub decoded_per_tick: f64,
    /// Across hosts: each tunnel's CPU share of one core, host 0 first (from its summary
    /// line); empty on one host.
    pub tunnel_cpu: Vec<f64>,
}

/// The `cpu_share` of `logs/tunnel-host-<k>.log`'s summary line.
fn tunnel_cpu(run_dir: &Path, hosts: usize) -> Vec<f64> {
    (0..hosts)
        .filter_map(|k| {
            let log =
                std::fs::read_to_string(run_dir.join(format!("logs/tunnel-host-{k}.log"))).ok()?;
            let line = log
                .lines()
                .rev()
                .find(|l| l.contains("summary: tunnel stopped"))?;
            let v = line.split("cpu_share=\"").nth(1)?.split('"').next()?;
            v.parse().ok()
        })
        .collect()
}

/// The mean of the followers' stage times in `run_dir` (those that wrote a summary).
fn follower_cpu(run_dir: &Path, followers: usize) -> Result<(StageTimes, usize, f64)> {
    let mut sum = [0.0; 8];
    let mut reported = 0;
    let mut decoded = 0.0;
    for k in 0..followers {
        let path = follower_summary_path(run_dir, k);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let t: StageTimes = serde_json::from_value(v["cpu_us"].clone())
            .with_context(|| format!("reading cpu_us of {}", path.display()))?;
        for (s, x) in sum.iter_mut().zip(t.values()) {
            *s += x;
        }
        let count = |k: &str| v[k].as_f64().unwrap_or(0.0);
        decoded += count("frames") / count("ticks").max(1.0);
        reported += 1;
    }
    Ok((
        StageTimes::from_values(sum.map(|t| t / reported.max(1) as f64)),
        reported,
        decoded / reported.max(1) as f64,
    ))
}

/// Runs the lockstep benchmark for each configuration (`(label, base spec)`) and swarm
/// size; writes `out_dir/lockstep.csv`.
pub async fn lockstep(
    bases: &[(String, SwarmSpec)],
    sizes: &[usize],
    ticks: u64,
    out_dir: &Path,
) -> Result<Vec<BenchRow>> {
    let mut rows = Vec::new();
    for (label, base) in bases {
        for &n in sizes {
            let spec = SwarmSpec {
                instance: Instance::new(&format!("bench-{n}-{}", std::process::id()))?,
                followers: n,
                run_dir: out_dir.join(label).join(format!("n{n}")),
                kill: None,
                max_ticks: Some(ticks),
                progress: false,
                // The benchmark times the lockstep, not the recording.
                record: false,
                ..base.clone()
            };
            eprintln!("bench: {label}, {n} followers, {ticks} ticks ...");
            let outcome = supervisor::run(&spec).await?;
            let failed = crate::report::failure_lines(&outcome.failures);
            anyhow::ensure!(
                failed.is_empty(),
                "{n} followers ({label}): {}",
                failed.join("; ")
            );
            anyhow::ensure!(
                outcome.world.success(),
                "the world failed with {n} followers ({label}): see {}",
                spec.run_dir.join("logs/world.log").display()
            );
            let rec = RunRecord::load(&outcome.record_path).context("reading the bench record")?;
            let s = &rec.summary;
            let (cpu_us, reported, decoded_per_tick) = follower_cpu(&spec.run_dir, n)?;
            rows.push(BenchRow {
                config: label.clone(),
                followers: n,
                ticks: s.ticks,
                ticks_per_s: s.ticks_per_s,
                rt_us: [
                    s.round_trip_us_mean,
                    s.round_trip_us_p50,
                    s.round_trip_us_p99,
                ],
                timing: s.timing,
                cpu_us,
                reported,
                decoded_per_tick,
                tunnel_cpu: tunnel_cpu(
                    &spec.run_dir,
                    spec.hosts.as_ref().map_or(0, |h| h.enter.len()),
                ),
            });
        }
    }
    let csv = out_dir.join("lockstep.csv");
    let mut w =
        csv::Writer::from_path(&csv).with_context(|| format!("creating {}", csv.display()))?;
    let mut header: Vec<String> = [
        "config",
        "followers",
        "ticks",
        "ticks_per_s",
        "rt_mean_us",
        "rt_p50_us",
        "rt_p99_us",
        "rt_max_us",
        "rt_over_50ms",
        "action_hop_p99_us",
        "action_drains_without_wakeup",
        "followers_reported",
        "decoded_per_tick",
    ]
    .map(String::from)
    .to_vec();
    header.extend(Stage::ALL.iter().map(|s| format!("cpu_{}_us", s.name())));
    header.extend(["cpu_total_us".to_string(), "tunnel_cpu_share".to_string()]);
    w.write_record(&header)?;
    for r in &rows {
        let mut row = vec![
            r.config.clone(),
            r.followers.to_string(),
            r.ticks.to_string(),
            format!("{:.1}", r.ticks_per_s),
            format!("{:.1}", r.rt_us[0]),
            format!("{:.1}", r.rt_us[1]),
            format!("{:.1}", r.rt_us[2]),
            format!("{:.1}", r.timing.round_trip_us_max),
            format!("{:.4}", r.timing.over_50ms),
            format!("{:.1}", r.timing.action_hop_us_p99),
            r.timing.action_drains_without_wakeup.to_string(),
            r.reported.to_string(),
            format!("{:.4}", r.decoded_per_tick),
        ];
        row.extend(r.cpu_us.values().iter().map(|v| format!("{v:.1}")));
        row.push(format!("{:.1}", r.cpu_us.total()));
        // One share per host, host 0 first; empty on one host.
        row.push(
            r.tunnel_cpu
                .iter()
                .map(|c| format!("{c:.3}"))
                .collect::<Vec<_>>()
                .join("/"),
        );
        w.write_record(&row)?;
    }
    w.flush()?;
    Ok(rows)
}

/// The tables as Markdown: the lockstep, then each follower's CPU per tick by stage.
pub fn table(rows: &[BenchRow]) -> String {
    let mut s = String::from("| config | followers | ticks | ticks/s | round trip mean (us) | p50 (us) | p99 (us) | max (us) | above 50 ms | action hop p99 (us) | drains without wake-up |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.1}% | {:.0} | {} |\n",
            r.config,
            r.followers,
            r.ticks,
            r.ticks_per_s,
            r.rt_us[0],
            r.rt_us[1],
            r.rt_us[2],
            r.timing.round_trip_us_max,
            r.timing.over_50ms * 100.0,
            r.timing.action_hop_us_p99,
            r.timing.action_drains_without_wakeup
        );
    }
    s += "\nCPU per follower-tick (us, mean over the followers):\n\n| config | followers |";
    for st in Stage::ALL {
        s += &format!(" {} |", st.name());
    }
    s += " total | frames decoded per tick |\n|---|---:|";
    s += &"---:|".repeat(Stage::ALL.len() + 2);
    s += "\n";
    for r in rows {
        s += &format!("| {} | {} |", r.config, r.followers);
        for v in r.cpu_us.values() {
            s += &format!(" {v:.0} |");
        }
        s += &format!(" {:.0} | {:.3} |\n", r.cpu_us.total(), r.decoded_per_tick);
    }
    if rows.iter().any(|r| !r.tunnel_cpu.is_empty()) {
        s += "\nTunnels' CPU (share of one core, host 0 first):\n\n| config | followers | tunnels |\n|---|---:|---|\n";
        for r in rows {
            let t: Vec<String> = r.tunnel_cpu.iter().map(|c| format!("{c:.3}")).collect();
            s += &format!("| {} | {} | {} |\n", r.config, r.followers, t.join(" / "));
        }
    }
    s
}
