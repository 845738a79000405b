//! `recorder`: writes the run to `run.mcap` while it flies and, live, serves it to Foxglove
//! (`launch::recorder`). The launcher starts it; docs/recording.md says how to watch.

use anyhow::{Context as _, Result};
use clap::Parser;
use launch::recorder::RecorderArgs;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "Records a SemanticBC-DecAF run to MCAP and serves it live to Foxglove")]
struct Cli {
    #[command(flatten)]
    process: ipc_types::process::ProcessArgs,
    /// The run directory (`run.mcap` is written here, the logs read from its `logs/`).
    #[arg(long)]
    run_dir: PathBuf,
    /// Serve the run live over the Foxglove WebSocket protocol at this address (default:
    /// `recording.live_address` when `recording.live` is set, else not at all).
    #[arg(long)]
    live: Option<SocketAddr>,
}

fn main() -> std::process::ExitCode {
    ipc_types::process::exit_status(run())
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    let (cfg, instance) = cli.process.start("recorder")?;
    let live = match cli.live {
        Some(a) => Some(a),
        None if cfg.recording.live => Some(
            cfg.recording
                .live_address
                .parse()
                .context("recording.live_address")?,
        ),
        None => None,
    };
    let args = RecorderArgs {
        instance,
        run_dir: cli.run_dir,
        live,
    };
    let stop = ipc_types::process::termination_flag();
    let recorded = launch::recorder::run(&cfg, &args, &stop)?;
    let written = &recorded.file;
    tracing::info!(
        file = %written.path.display(),
        bytes = written.bytes,
        messages = written.topics.iter().map(|t| t.2).sum::<u64>(),
        topics = written.topics.len(),
        missed_states = recorded.missed_states,
        "recorder summary"
    );
    Ok(())
}
