//! `world run` drives a swarm over iceoryx2; `world replay` replays an action log headless.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use tracing::info;

#[derive(Parser)]
#[command(about = "The SemanticBC-DecAF world: physics and ground truth")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the lockstep world for a swarm.
    Run {
        #[command(flatten)]
        process: ipc_types::process::ProcessArgs,
        /// Followers in the episode.
        #[arg(long)]
        followers: usize,
        /// Scenario seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Episode cap (default: lockstep.max_ticks).
        #[arg(long)]
        max_ticks: Option<u64>,
        /// Where to write the recorded run (bincode).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Replay a JSON-lines action log and write JSON-lines states.
    Replay {
        /// The configuration: `--config FILE` (repeatable) and `--set KEY=VALUE` over the
        /// built-in defaults.
        #[command(flatten)]
        config: ipc_types::config::ConfigArgs,
        /// Scenario seed.
        #[arg(long)]
        seed: u64,
        /// Input: one `{"tick":t,"accel":[[ax,ay],...]}` per line.
        #[arg(long)]
        actions: PathBuf,
        /// Output: the scenario line, then one state per tick.
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> std::process::ExitCode {
    ipc_types::process::exit_status(run())
}

fn run() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Run {
            process,
            followers,
            seed,
            max_ticks,
            record,
        } => {
            let (cfg, instance) = process.start("world")?;
            cfg.check_followers(followers)?;
            let args = world::WorldArgs {
                instance,
                followers,
                seed,
                max_ticks,
            };
            let stop = ipc_types::process::termination_flag();
            let rec = match world::run(&cfg, &args, &stop) {
                Ok(r) => r,
                Err(e) => {
                    tracing::error!(error = %e, "world failed");
                    return Err(e.into());
                }
            };
            if let Some(path) = &record {
                rec.save(path)
                    .with_context(|| format!("writing the record {}", path.display()))?;
            }
            let s = &rec.summary;
            let phases: Vec<String> = rec
                .phases()
                .iter()
                .map(|p| match p.ticks_to_form() {
                    Some(t) => format!("N={} formed after {t} ticks", p.size),
                    None => format!("N={} not formed", p.size),
                })
                .collect();
            info!(
                ticks = s.ticks,
                end = ?s.end,
                alive = s.alive_at_end,
                deaths = rec.deaths.len(),
                returns = rec.returns.len(),
                leader_events = ?rec
                    .leader_events
                    .iter()
                    .map(|e| format!("{:?}@{}", e.change, e.tick))
                    .collect::<Vec<_>>(),
                rejected_actions = s.rejected_actions,
                follower_rejected_frames = s.follower_rejected_frames.iter().sum::<u64>(),
                follower_dropped_frames = s.follower_dropped_frames.iter().sum::<u64>(),
                ticks_per_s = format!("{:.0}", s.ticks_per_s),
                rt_p50_us = format!("{:.0}", s.round_trip_us_p50),
                rt_p99_us = format!("{:.0}", s.round_trip_us_p99),
                agent_collisions = s.stats.agent_collisions,
                obstacle_collisions = s.stats.obstacle_collisions,
                min_separation = format!("{:.3}", s.stats.min_separation),
                fallback_ticks = s.fallback_ticks,
                phases = phases.join("; "),
                "world summary"
            );
            Ok(())
        }
        Cmd::Replay {
            config,
            seed,
            actions,
            out,
        } => {
            let cfg = config.load()?;
            let input = std::fs::File::open(&actions)
                .with_context(|| format!("opening the action log {}", actions.display()))?;
            let output = std::fs::File::create(&out)
                .with_context(|| format!("creating {}", out.display()))?;
            let ticks = world::replay::replay(
                &cfg,
                seed,
                std::io::BufReader::new(input),
                std::io::BufWriter::new(output),
            )?;
            eprintln!("replayed {ticks} ticks into {}", out.display());
            Ok(())
        }
    }
}
