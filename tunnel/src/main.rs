//! `swarm-tunnel`: carries one host's iceoryx2 publish-subscribe and event services to the
//! other hosts over zenoh, and theirs to this one (issue 19). One process per host; the
//! swarm's own processes do not know it exists.
//!
//! The loop (`serve`): the tunnel moves what arrived (local samples and events out, remote
//! ones in) the moment something arrives (`waking`: a backend of our own that says so),
//! and at the latest every `--propagate-ms`. It tunnels a new service of this host when
//! the service directory changed (looked at every 25 ms), another host's when that host
//! announces it or answers the query sent every `--discover-ms` (`discovery`).

use anyhow::{bail, Context, Result};
use clap::Parser;
use iceoryx2::prelude::*;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tracing::{info, info_span};

mod discovery;
mod serve;
mod waking;

#[derive(Debug, Parser)]
#[command(
    version,
    about = "One host's iceoryx2-over-zenoh tunnel for the SemanticBC-DecAF swarm",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: Option<Args>,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Writes a certificate authority and one certificate per host for the tunnels' mutual
    /// TLS: `ca.pem`, `host-<k>.pem`, `host-<k>.key` (the CA's key is not kept).
    Certs {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Hosts.
        #[arg(long)]
        hosts: usize,
        /// Hosts whose certificate is signed by another authority instead (tests: such a
        /// host must be refused).
        #[arg(long, value_delimiter = ',')]
        rogue: Vec<usize>,
        /// Real machines: host k's addresses (IP or DNS name, comma-separated), once per
        /// host in order; its certificate names them, and its peers verify them. Default:
        /// the simulated hosts' addresses (`launch::hosts`, `launch::link`).
        #[arg(long = "host-addresses")]
        host_addresses: Vec<String>,
    },
}

#[derive(Debug, clap::Args)]
struct Args {
    /// The swarm instance whose services are tunneled (the `--instance` of its processes).
    #[arg(long)]
    instance: String,
    /// This host's name, in every log line.
    #[arg(long)]
    host: String,
    /// A zenoh endpoint this host listens on, e.g. `tcp/10.77.1.2:7447` (repeat for
    /// several).
    #[arg(long)]
    listen: Vec<String>,
    /// Another host's zenoh endpoint (repeat for several).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh's role: `peer` (the default), `router` (also forwards between the hosts
    /// connected to it, a hub) or `client` (reaches the others through its router).
    #[arg(long, default_value = "peer", value_parser = ["peer", "router", "client"])]
    mode: String,
    /// A zenoh configuration file (JSON5) instead of `--listen` / `--connect`.
    #[arg(long, conflicts_with_all = ["listen", "connect"])]
    zenoh_config: Option<PathBuf>,
    /// Mutual TLS: the directory of `swarm-tunnel certs`; this host presents
    /// `<host>.pem` / `<host>.key` and accepts only peers whose certificate `ca.pem` signed.
    /// The endpoints must then be `tls/...`.
    #[arg(long)]
    tls_dir: Option<PathBuf>,
    /// The longest the tunnel goes without propagating (ms). It propagates at once when a
    /// remote sample or event arrives or a local service notifies; this backstop moves what
    /// comes without a notification.
    #[arg(long, default_value_t = 1)]
    propagate_ms: u64,
    /// How often the other hosts are asked for their services (ms); a service they
    /// announce is tunneled at once, this finds the ones whose announcement did not reach
    /// this host (it connected later, or its link was down).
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

/// Zenoh in peer, router or client mode with explicit endpoints: no multicast or gossip scouting
/// (hosts are named, nothing is discovered on the network), no zenoh shared memory (the hosts
/// share none).
fn zenoh_config(args: &Args) -> Result<zenoh::Config> {
    if let Some(path) = &args.zenoh_config {
        return zenoh::Config::from_file(path)
            .map_err(|e| anyhow::anyhow!("zenoh configuration {}: {e}", path.display()));
    }
    if args.listen.is_empty() && args.connect.is_empty() {
        bail!("give --listen and/or --connect (the other hosts), or --zenoh-config");
    }
    let mut cfg = zenoh::Config::default();
    let endpoints = |list: &[String]| serde_json::to_string(list).expect("strings serialise");
    for (key, value) in [
        (
            "mode",
            serde_json::to_string(&args.mode).expect("strings serialise"),
        ),
        ("listen/endpoints", endpoints(&args.listen)),
        ("connect/endpoints", endpoints(&args.connect)),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        // A client (a host behind the hub) waits for its router however long it takes, as a
        // peer does by default: zenoh's client default gives up at once and exits, so a
        // client that started before the hub listened, or was refused, ended its tunnel.
        ("connect/timeout_ms", "-1".into()),
        ("connect/exit_on_failure", "false".into()),
        // A host whose peer's tunnel restarted reconnects within 200 ms: zenoh's default
        // backoff (1 s, doubling to 4 s) outlasts the followers' 1 s world timeout.
        (
            "connect/retry",
            r#"{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2}"#.into(),
        ),
    ] {
        cfg.insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("zenoh configuration {key} = {value}: {e}"))?;
    }
    if let Some(dir) = &args.tls_dir {
        let file = |name: String| -> Result<String> {
            let path = dir.join(&name);
            anyhow::ensure!(path.is_file(), "--tls-dir: no {}", path.display());
            Ok(serde_json::to_string(&path.display().to_string()).expect("strings serialise"))
        };
        let (ca, cert, key) = (
            file("ca.pem".into())?,
            file(format!("{}.pem", args.host))?,
            file(format!("{}.key", args.host))?,
        );
        // The same certificate serves both ways: every host is both a listener and a
        // client of the others. Names are verified (the certificates carry the hosts' IP
        // addresses).
        for (key_name, value) in [
            ("root_ca_certificate", ca),
            ("listen_certificate", cert.clone()),
            ("listen_private_key", key.clone()),
            ("connect_certificate", cert),
            ("connect_private_key", key),
            ("enable_mtls", "true".into()),
            ("verify_name_on_connect", "true".into()),
        ] {
            let full = format!("transport/link/tls/{key_name}");
            cfg.insert_json5(&full, &value)
                .map_err(|e| anyhow::anyhow!("zenoh configuration {full}: {e}"))?;
        }
    }
    Ok(cfg)
}

/// The IP addresses host `k` is reached at, for its certificate: the star of
/// `launch::hosts` (host 0 at `10.77.j.1` for each other host j, host k at `10.77.k.2`) and
/// the impaired links of `launch::link` (`10.78.j.1`, `10.78.k.2`).
fn host_addresses(k: usize, hosts: usize) -> Vec<String> {
    let nets = ["10.77", "10.78"];
    if k == 0 {
        (1..hosts)
            .flat_map(|j| nets.map(|n| format!("{n}.{j}.1")))
            .collect()
    } else {
        nets.map(|n| format!("{n}.{k}.2")).to_vec()
    }
}

fn authority(name: &str) -> Result<(rcgen::CertificateParams, rcgen::KeyPair)> {
    let key = rcgen::KeyPair::generate().context("generating a key")?;
    let mut params = rcgen::CertificateParams::new(Vec::<String>::new())?;
    params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    params.key_usages = vec![
        rcgen::KeyUsagePurpose::KeyCertSign,
        rcgen::KeyUsagePurpose::CrlSign,
    ];
    Ok((params, key))
}

fn write_certs(
    out: &std::path::Path,
    hosts: usize,
    rogue: &[usize],
    given: &[String],
) -> Result<()> {
    if !(1..=16).contains(&hosts) || rogue.iter().any(|&r| r >= hosts) {
        bail!("--hosts 1..16, --rogue within 0..hosts");
    }
    if !given.is_empty() && given.len() != hosts {
        bail!(
            "--host-addresses: {} given, one per host needed ({hosts})",
            given.len()
        );
    }
    let addresses = |k: usize| -> Result<Vec<String>> {
        if given.is_empty() {
            return Ok(host_addresses(k, hosts));
        }
        let list: Vec<String> = given[k].split(',').map(|a| a.trim().to_string()).collect();
        if list.iter().any(|a| a.is_empty()) {
            bail!(
                "--host-addresses {:?} (host {k}): an empty address",
                given[k]
            );
        }
        Ok(list)
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let write = |name: String, text: String| -> Result<()> {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    let (ca_params, ca_key) = authority("SemanticBC-DecAF swarm CA")?;
    let ca = ca_params.self_signed(&ca_key)?;
    write("ca.pem".into(), ca.pem())?;
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let (other_params, other_key) = authority("another CA")?;
    let other = rcgen::Issuer::new(other_params, other_key);
    for k in 0..hosts {
        let key = rcgen::KeyPair::generate()?;
        let addrs = addresses(k)?;
        let mut params = rcgen::CertificateParams::new(addrs.clone())
            .with_context(|| format!("host {k}'s addresses {addrs:?}"))?;
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, format!("host-{k}"));
        params.extended_key_usages = vec![
            rcgen::ExtendedKeyUsagePurpose::ServerAuth,
            rcgen::ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let cert = if rogue.contains(&k) {
            params.signed_by(&key, &other)?
        } else {
            params.signed_by(&key, &issuer)?
        };
        write(format!("host-{k}.pem"), cert.pem())?;
        write(format!("host-{k}.key"), key.serialize_pem())?;
        println!(
            "host-{k}.pem: {}{}",
            addrs.join(", "),
            if rogue.contains(&k) {
                " (signed by another authority)"
            } else {
                ""
            }
        );
    }
    Ok(())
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

/// This process's CPU time (user + system) from `/proc/self/stat`, for the summary line
/// (`swarm bench lockstep --hosts` reports it). Clock ticks of 100 Hz, Linux's USER_HZ on
/// every architecture the swarm runs on.
fn own_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i - 3)?.parse::<f64>().ok();
    Some((ticks(14)? + ticks(15)?) / 100.0)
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
    let periods = serve::Periods {
        backstop: Duration::from_millis(args.propagate_ms),
        discovery: Duration::from_millis(args.discover_ms),
    };
    let mut tunnel = serve::Tunnel::create(&iceoryx, zenoh, periods)?;
    info!(
        instance = args.instance,
        listen = ?args.listen,
        connect = ?args.connect,
        propagate_ms = args.propagate_ms,
        discover_ms = args.discover_ms,
        mode = args.mode.as_str(),
        "tunnel up"
    );
    let started = Instant::now();
    let report = tunnel.serve(&stop)?;
    let seconds = started.elapsed().as_secs_f64();
    let cpu = own_cpu_seconds();
    info!(
        seconds = format!("{seconds:.1}"),
        cpu_s = cpu.map_or("unknown".into(), |c| format!("{c:.2}")),
        cpu_share = cpu.map_or("unknown".into(), |c| format!(
            "{:.3}",
            c / seconds.max(1e-9)
        )),
        wakeups = report.wakeups,
        backstops = report.backstops,
        propagation = %report.propagation,
        local_discovery = %report.local_discovery,
        remote_discovery = %report.remote_discovery,
        propagate_errors = report.propagate_errors,
        discover_errors = report.discover_errors,
        dropped = report.dropped,
        malformed = report.malformed,
        unwoken_services = report.unwoken_services,
        sent = report.sent,
        delivered = report.delivered,
        undelivered = report.undelivered,
        services = report.services,
        "summary: tunnel stopped"
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let args = match (cli.command, cli.run) {
        (
            Some(Command::Certs {
                out,
                hosts,
                rogue,
                host_addresses,
            }),
            _,
        ) => {
            return match write_certs(&out, hosts, &rogue, &host_addresses) {
                Ok(()) => std::process::ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    std::process::ExitCode::FAILURE
                }
            };
        }
        (None, Some(args)) => args,
        (None, None) => {
            eprintln!("error: give the tunnel's options (--instance, --host, ...) or a subcommand; see --help");
            return std::process::ExitCode::from(2);
        }
    };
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
