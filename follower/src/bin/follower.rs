//! `follower`: one low-altitude UAV of the swarm.

use anyhow::Result;
use clap::{Parser, ValueEnum};
use follower::agent::FollowerArgs;
use ipc_types::config::ChannelKind;
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
enum ChannelArg {
    Awgn,
    Rayleigh,
}

#[derive(Parser)]
#[command(about = "A SemanticBC-DecAF follower")]
struct Cli {
    #[command(flatten)]
    process: ipc_types::process::ProcessArgs,
    /// Follower id (0-based).
    #[arg(long)]
    id: usize,
    /// Channel model (default: channel.kind).
    #[arg(long, value_enum)]
    channel: Option<ChannelArg>,
    /// SNR in dB (default: channel.snr_db).
    #[arg(long, allow_negative_numbers = true)]
    snr_db: Option<f64>,
    /// Write the exit summary (counts and CPU per tick by stage) to this JSON file.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Fault injection for tests: panic on the state of this tick (0: at start-up, before
    /// the first answer) instead of answering it. `swarm run --panic-follower` passes it.
    #[arg(long, value_name = "TICK")]
    fault_panic_at_tick: Option<u64>,
}

fn main() -> std::process::ExitCode {
    ipc_types::process::exit_status(run())
}

fn run() -> Result<()> {
    // One thread: many followers share two cores, and candle must not probe /proc/cpuinfo
    // on every matmul (see nn::set_threads).
    nn::set_threads(1)?;
    let cli = Cli::parse();
    let (cfg, instance) = cli.process.start(&format!("follower-{}", cli.id))?;
    let mut args = FollowerArgs::from_config(&cfg, instance, cli.id);
    if let Some(c) = cli.channel {
        args.channel = match c {
            ChannelArg::Awgn => ChannelKind::Awgn,
            ChannelArg::Rayleigh => ChannelKind::Rayleigh,
        };
    }
    if let Some(snr) = cli.snr_db {
        anyhow::ensure!(snr.is_finite(), "--snr-db must be finite, got {snr}");
        args.snr_db = snr;
    }
    args.panic_at_tick = cli.fault_panic_at_tick;
    let stop = ipc_types::process::termination_flag();
    // The whole loop runs on the pool's one thread: the models' parallel kernels then run
    // inline instead of being handed to that thread op by op, which left it spinning for
    // work after each op (CPU per decoded frame 1.1 + 4.6 ms in the process vs 0.4 + 1.3
    // ms in the models' benches).
    match nn::install(|| follower::agent::run(&cfg, &args, &stop)) {
        Ok(s) => {
            tracing::info!(
                agent = cli.id,
                ticks = s.ticks,
                frames = s.frames,
                skipped_frames = s.skipped_frames,
                rejected_frames = s.rejected_frames,
                dropped_frames = s.dropped_frames,
                broadcast_received = s.broadcast_received,
                broadcast_sent = s.broadcast_sent,
                broadcast_late = s.broadcast_late,
                rejected_frame_kinds = %s.rejected_frame_kinds,
                rejected_states = s.rejected_states,
                rejected_state_kinds = %s.rejected_state_kinds,
                fallback_ticks = s.fallback_ticks,
                fallback_entries = s.fallback_entries,
                mean_decode_us = format!("{:.0}", s.mean_decode_us),
                mean_act_us = format!("{:.1}", s.mean_act_us),
                safety_changed = s.safety_changed,
                safety_infeasible = s.safety_infeasible,
                safety_mean_correction = format!(
                    "{:.3}",
                    s.safety_correction_sum / s.safety_changed.max(1) as f64
                ),
                safety_max_correction = format!("{:.3}", s.safety_correction_max),
                published_images = s.published_images,
                peer_messages_sent = s.peer_messages_sent,
                peer_messages_used = %s
                    .peer_messages_used
                    .iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(","),
                states_without_wakeup = s.states_without_wakeup,
                peer_messages_missed = s.peer_messages_missed,
                peer_wait_us = format!("{:.0}", s.peer_wait_us),
                rejected_peer_messages = s.rejected_peer_messages,
                rejected_peer_message_kinds = %s.rejected_peer_message_kinds,
                cpu_us_per_tick = format!("{:.0}", s.cpu_us.total()),
                cpu_us = %follower::timing::Stage::ALL
                    .iter()
                    .zip(s.cpu_us.values())
                    .map(|(st, v)| format!("{}={v:.0}", st.name()))
                    .collect::<Vec<_>>()
                    .join(" "),
                "follower summary"
            );
            if let Some(path) = &cli.summary_json {
                let text = serde_json::to_string_pretty(&s)?;
                std::fs::write(path, text)
                    .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
            }
            Ok(())
        }
        Err(e) => {
            tracing::error!(agent = cli.id, error = %e, "follower failed");
            Err(e.into())
        }
    }
}
