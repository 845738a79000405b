//! `leader`: broadcast the semantic image of the arena to the followers.

use anyhow::Result;
use clap::Parser;
use ipc_types::{Instance, SwarmConfig};
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The SemanticBC-DecAF leader: aerial camera and semantic broadcast")]
struct Cli {
    /// Configuration file.
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Swarm instance name.
    #[arg(long, default_value = "default")]
    instance: String,
    /// Directory for leader.log (default: stderr).
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    ipc_types::process::exit_status(run())
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    ipc_types::process::init_logging(cli.log_dir.as_deref(), "leader")?;
    let cfg = SwarmConfig::load(&cli.config)?;
    let instance = Instance::new(&cli.instance)?;
    let stop = ipc_types::process::termination_flag();
    match leader::broadcaster::run(&cfg, &instance, &stop) {
        Ok(s) => {
            tracing::info!(
                frames = s.frames,
                last_tick = s.last_tick,
                frame_bytes = s.frame_bytes,
                mean_frame_us = format!("{:.0}", s.mean_frame_us),
                rejected_states = s.rejected_states,
                "leader summary"
            );
            Ok(())
        }
        Err(e) => {
            tracing::error!(error = %e, "leader failed");
            Err(e.into())
        }
    }
}
