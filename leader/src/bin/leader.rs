//! `leader`: broadcast the semantic image of the arena to the followers.

use anyhow::Result;
use clap::Parser;

#[derive(Parser)]
#[command(about = "The SemanticBC-DecAF leader: aerial camera and semantic broadcast")]
struct Cli {
    #[command(flatten)]
    process: ipc_types::process::ProcessArgs,
}

fn main() -> std::process::ExitCode {
    ipc_types::process::exit_status(run())
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    let (cfg, instance) = cli.process.start("leader")?;
    // The encoder runs on one thread: the leader shares two cores with the followers.
    nn::set_threads(1)?;
    let stop = ipc_types::process::termination_flag();
    // On the pool's one thread, so the encoder's kernels run inline (see the follower).
    match nn::install(|| leader::broadcaster::run(&cfg, &instance, &stop)) {
        Ok(s) => {
            tracing::info!(
                frames = s.frames,
                last_tick = s.last_tick,
                frame_bytes = s.frame_bytes,
                mean_frame_us = format!("{:.0}", s.mean_frame_us),
                rejected_states = s.rejected_states,
                rejected_state_kinds = %s.rejected_state_kinds,
                failed_frames = s.failed_frames,
                published_images = s.published_images,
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
