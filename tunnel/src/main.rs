//! `swarm-tunnel`: carries one host's iceoryx2 publish-subscribe and event services to the
//! other hosts over zenoh, and theirs to this one (issue 19). One process per host; the
//! swarm's own processes do not know it exists.
//!
//! The loop: every `--propagate-ms` the tunnel moves what arrived (local samples and events
//! out, remote ones in); every `--discover-ms` it looks for new services, locally and over
//! zenoh. Discovery is the expensive part (`../shared/notes/cross-host.md`: with both every
//! millisecond the CLI tunnel took 85 % of a core), so it runs on its own, slower period.

use anyhow::{bail, Context, Result};
use clap::Parser;
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_tunnel_backend::ZenohBackend;
use iceoryx2_services_tunnel::{Config as TunnelConfig, Tunnel};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tracing::{info, info_span, warn};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "One host's iceoryx2-over-zenoh tunnel for the SemanticBC-DecAF swarm"
)]
struct Args {
    /// The swarm instance whose services are tunneled (the `--instance` of its processes).
    #[arg(long)]
    instance: String,
    /// This host's name, in every log line.
    #[arg(long)]
    host: String,
    /// The zenoh endpoint this host listens on, e.g. `tcp/10.77.0.1:7447`.
    #[arg(long)]
    listen: Option<String>,
    /// Another host's zenoh endpoint (repeat for several).
    #[arg(long)]
    connect: Vec<String>,
    /// A zenoh configuration file (JSON5) instead of `--listen` / `--connect`.
    #[arg(long, conflicts_with_all = ["listen", "connect"])]
    zenoh_config: Option<PathBuf>,
    /// Period of propagation (ms).
    #[arg(long, default_value_t = 1)]
    propagate_ms: u64,
    /// Period of service discovery (ms).
    #[arg(long, default_value_t = 500)]
    discover_ms: u64,
    /// Directory of the log file `tunnel-<host>.log` (stderr when not given).
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

/// The iceoryx2 file prefix of a swarm instance. The same formula as
/// `ipc_types::Instance::iceoryx_config` (this crate cannot depend on `ipc-types`, see
/// Cargo.toml); the cross-host end-to-end tests fail if the two ever differ, because then
/// nothing crosses.
fn iceoryx_config(instance: &str) -> Result<iceoryx2::config::Config> {
    let valid = !instance.is_empty()
        && instance.len() <= 24
        && instance
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if !valid {
        bail!("--instance {instance:?}: 1-24 letters, digits, '_' or '-'");
    }
    let mut cfg = iceoryx2::config::Config::default();
    cfg.global.prefix = FileName::new(format!("sbc_{instance}_").as_bytes())
        .map_err(|e| anyhow::anyhow!("--instance {instance:?}: {e:?}"))?;
    Ok(cfg)
}

/// Zenoh in peer mode with explicit endpoints: no multicast or gossip scouting (hosts are
/// named, nothing is discovered on the network), no zenoh shared memory (the hosts share
/// none).
fn zenoh_config(args: &Args) -> Result<zenoh::Config> {
    if let Some(path) = &args.zenoh_config {
        return zenoh::Config::from_file(path)
            .map_err(|e| anyhow::anyhow!("zenoh configuration {}: {e}", path.display()));
    }
    let Some(listen) = &args.listen else {
        bail!("give --listen (and --connect for the other hosts) or --zenoh-config");
    };
    let mut cfg = zenoh::Config::default();
    let endpoints = |list: &[String]| serde_json::to_string(list).expect("strings serialise");
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", endpoints(std::slice::from_ref(listen))),
        ("connect/endpoints", endpoints(&args.connect)),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
    ] {
        cfg.insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("zenoh configuration {key} = {value}: {e}"))?;
    }
    Ok(cfg)
}

fn init_logging(args: &Args) -> Result<Option<PathBuf>> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false);
    match &args.log_dir {
        Some(dir) => {
            let path = dir.join(format!("tunnel-{}.log", args.host));
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            builder.with_ansi(false).with_writer(Arc::new(file)).init();
            Ok(Some(path))
        }
        None => {
            use std::io::IsTerminal;
            let ansi = std::io::stderr().is_terminal();
            builder.with_ansi(ansi).with_writer(std::io::stderr).init();
            Ok(None)
        }
    }
}

fn run(args: &Args) -> Result<()> {
    if args.propagate_ms == 0 || args.discover_ms < args.propagate_ms {
        bail!("--propagate-ms must be >= 1 and --discover-ms >= --propagate-ms");
    }
    // iceoryx2's console logger reports every propagated sample at info level and dumps
    // whole structures in its warnings; errors are what an operator needs (as in the
    // swarm's own processes).
    set_log_level(LogLevel::Error);
    let iceoryx = iceoryx_config(&args.instance)?;
    let zenoh = zenoh_config(args)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("signal handler")?;
    }
    let mut tunnel = Tunnel::<ipc::Service, ZenohBackend<ipc::Service>>::create(
        &TunnelConfig::default(),
        &iceoryx,
        &zenoh,
    )
    .map_err(|e| anyhow::anyhow!("creating the tunnel: {e:?}"))?;
    info!(
        instance = args.instance,
        listen = ?args.listen,
        connect = ?args.connect,
        propagate_ms = args.propagate_ms,
        discover_ms = args.discover_ms,
        "tunnel up"
    );
    let (period, discover_every) = (
        Duration::from_millis(args.propagate_ms),
        Duration::from_millis(args.discover_ms),
    );
    let started = Instant::now();
    let (mut propagations, mut propagate_errors, mut discover_errors) = (0u64, 0u64, 0u64);
    let mut last_discovery: Option<Instant> = None;
    let mut services = 0;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if last_discovery.is_none_or(|t| now - t >= discover_every) {
            last_discovery = Some(now);
            if let Err(e) = tunnel.discover() {
                discover_errors += 1;
                warn!(error = ?e, "discovery failed");
            }
            let tunneled = tunnel.tunneled_services().len();
            if tunneled != services {
                info!(services = tunneled, "tunneled services changed");
                services = tunneled;
            }
        }
        if let Err(e) = tunnel.propagate() {
            propagate_errors += 1;
            warn!(error = ?e, "propagation failed");
        }
        propagations += 1;
        std::thread::sleep(period.saturating_sub(now.elapsed()));
    }
    info!(
        seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
        propagations, propagate_errors, discover_errors, services, "summary: tunnel stopped"
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Err(e) = init_logging(&args) {
        eprintln!("error: {e:#}");
        return std::process::ExitCode::FAILURE;
    }
    let span = info_span!("tunnel", host = %args.host);
    let _entered = span.enter();
    match run(&args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
