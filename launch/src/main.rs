//! `swarm`: run the swarm as real processes, benchmark its lockstep, export a run's
//! recording; and dispatch the offline commands into `lab`.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use ipc_types::config::{ConfigArgs, LayeredConfig, Origin};
use ipc_types::Instance;
use launch::report::RunReport;
use launch::supervisor::{self, HostKillPlan, KillPlan, SwarmSpec};
use std::path::{Path, PathBuf};
use world::record::RunRecord;

#[derive(Parser)]
#[command(about = "SemanticBC-DecAF: launch the swarm, benchmark it")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct Common {
    /// The configuration: `--config FILE` (repeatable, later files win) and `--set
    /// KEY=VALUE` (repeatable) over the built-in defaults; `swarm config show` prints it.
    #[command(flatten)]
    config: ConfigArgs,
    /// Directory with the world, leader and follower binaries (default: next to `swarm`).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

// Parsed once per process: the size of its largest variant (`run`'s options) costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Start world, leader and followers; kill one follower mid-run; summarise and plot.
    #[command(after_help = launch::report::EXIT_CODES_HELP)]
    Run {
        #[command(flatten)]
        common: Common,
        /// Number of followers.
        #[arg(long, default_value_t = 8)]
        followers: usize,
        /// Scenario seed (default: launch.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// World tick at which one follower is SIGKILLed (default: launch.kill_at_tick).
        #[arg(long)]
        kill_at_tick: Option<u64>,
        /// Which follower to kill (default: the middle id).
        #[arg(long)]
        kill_id: Option<usize>,
        /// Do not kill anyone.
        #[arg(long)]
        no_kill: bool,
        /// Run without a leader (followers on local sensing only).
        #[arg(long)]
        no_leader: bool,
        /// Episode cap (default: lockstep.max_ticks).
        #[arg(long)]
        max_ticks: Option<u64>,
        /// Swarm instance name: swarms with different names never see each other.
        #[arg(long, default_value = "swarm")]
        instance: String,
        /// Run directory (default: runs/<run-id>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Run id used for the default run directory (default: `<date>-<time>-n<N>`, UTC).
        #[arg(long)]
        run_id: Option<String>,
        /// Broadcast scheme, overriding `broadcast.scheme`: semantic, raw, digital or
        /// digital-list.
        #[arg(long)]
        scheme: Option<String>,
        /// QAM order of the digital scheme, overriding `broadcast.digital.qam`: 4 or 16.
        #[arg(long)]
        digital_qam: Option<u32>,
        /// LDPC code rate of the digital scheme, overriding `broadcast.digital.rate`: 1/3 or 2/3.
        #[arg(long)]
        digital_rate: Option<String>,
        /// Budget of the digital scheme, overriding `broadcast.digital.budget`:
        /// equal-bandwidth or paper.
        #[arg(long)]
        digital_budget: Option<String>,
        /// Source coder of the digital scheme, overriding `broadcast.digital.source`: bpg
        /// (the paper's; needs a build with the cargo feature `bpg`) or webp.
        #[arg(long)]
        digital_source: Option<String>,
        /// How followers find obstacles, overriding `extraction.method`: detector or
        /// components.
        #[arg(long)]
        extraction: Option<String>,
        /// Follower controller, overriding `controller.kind`: classical, policy or masia.
        #[arg(long)]
        controller: Option<String>,
        /// Fault injection (tests): this follower panics on the state of --panic-at-tick, a
        /// crash the launcher does not count as its own (an unexpected death, exit 4; at
        /// tick 0, a failure at start-up, exit 6).
        #[arg(long, requires = "panic_at_tick")]
        panic_follower: Option<usize>,
        /// The world tick of --panic-follower's panic.
        #[arg(long, requires = "panic_follower")]
        panic_at_tick: Option<u64>,
        #[command(flatten)]
        restart: RestartArgs,
        #[command(flatten)]
        record: RecordArgs,
        #[command(flatten)]
        hosts: HostArgs,
    },
    /// This machine's share of a swarm spanning real hosts (world and leader, followers, or
    /// both) and its zenoh tunnel, as a host file says (`config/host-world.toml`,
    /// `config/host-followers.toml`): one command per computer.
    #[command(after_help = launch::report::EXIT_CODES_HELP)]
    Host {
        /// The host file. Its `swarm_config` lists the swarm configuration files merged over
        /// the built-in defaults (none: the defaults).
        #[arg(long)]
        config: PathBuf,
        /// One swarm configuration key over the host file's `swarm_config` files, e.g.
        /// `--set lockstep.max_ticks=1000` (repeatable; give every host the same).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Directory with the world, leader and follower binaries (default: next to `swarm`).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
        #[command(flatten)]
        restart: RestartArgs,
        #[command(flatten)]
        record: RecordArgs,
    },
    /// Make simulated hosts (network + mount namespaces, as `run --hosts`; root) and keep
    /// them until Ctrl-C: prints per host its address and the `nsenter` prefix that runs a
    /// command there, e.g. `swarm host` to try a multi-host setup on one machine.
    SimHosts {
        /// Hosts (2..16): host 0 linked to each other one.
        #[arg(long, default_value_t = 2)]
        hosts: usize,
        /// Name prefix of the hosts' network namespaces.
        #[arg(long, default_value = "sbcsim")]
        host_prefix: String,
    },
    /// Rewrite README.md's result tables from the results files (`--check`: only compare).
    Readme(lab::readme::ReadmeArgs),
    /// Pictures of the leader's aerial and semantic image and the raw scheme's reconstructions.
    Render {
        #[command(flatten)]
        common: Common,
        /// Scenario seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Followers drawn at their start positions.
        #[arg(long, default_value_t = 8)]
        followers: usize,
        /// SNRs (dB) of the AWGN reconstructions, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "0,5,10",
            allow_negative_numbers = true
        )]
        snr_db: Vec<f64>,
        /// Output directory.
        #[arg(long, default_value = "results/render")]
        out: PathBuf,
    },
    /// Train learned models.
    Train {
        #[command(subcommand)]
        which: TrainCmd,
    },
    /// Evaluate learned models.
    Eval {
        #[command(subcommand)]
        which: EvalCmd,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
    /// An impaired IP link from this host (host 0 of `run --hosts`) to another simulated
    /// host: two TUN devices and every packet delayed and dropped between them (the links of
    /// --link-delay-ms / --link-loss; root).
    Link {
        /// The other host's network namespace.
        #[arg(long)]
        netns: String,
        /// The other host's index k (the link's addresses are 10.78.k.1 and 10.78.k.2).
        #[arg(long)]
        host: usize,
        /// One-way delay (ms).
        #[arg(long, default_value_t = 20)]
        delay_ms: u64,
        /// Share of packets dropped, each way.
        #[arg(long, default_value_t = 0.0)]
        loss: f64,
        /// Seed of the drops.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Export a recorded run.
    Export {
        #[command(subcommand)]
        which: ExportCmd,
    },
    /// The swarm configuration.
    Config {
        #[command(subcommand)]
        which: ConfigCmd,
    },
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Print the effective configuration (the defaults, each --config file over them, then
    /// each --set), every key with where its value came from: default, a file, or --set.
    /// The output is TOML that gives the same configuration read back.
    Show {
        #[command(flatten)]
        config: ConfigArgs,
    },
}

#[derive(Subcommand)]
enum ExportCmd {
    /// Rebuild a recording (Foxglove) from a run's record and logs, beside the recorder's
    /// `run.mcap` (which it never replaces): `<run-dir>/export.mcap` unless --out says.
    Mcap {
        /// The run directory (`runs/<run-id>`).
        run_dir: PathBuf,
        /// Where to write it.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum TrainCmd {
    /// The YOLOv5-style obstacle detector on reconstructed images.
    Detector {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::detector::train::DetectorTrainArgs,
    },
    /// The semantic codec: PPO-trained encoder + K decoders, and the w/t MSE baseline.
    Codec {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::codec::train::CodecTrainArgs,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// MAPPO teachers per swarm size (stages a, b, c) and the distilled hybrid policy.
    Policy {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::policy::train::PolicyTrainArgs,
    },
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Detector mAP, precision/recall, confusion matrix, position error: Figures 10-12.
    Detector {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::detector::eval::DetectorEvalArgs,
    },
    /// A follower's obstacle belief after K broadcast frames (BroadcastTracks): recall,
    /// precision and centre error per layout, channel and SNR: results/detector/belief.*.
    Belief {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::detector::belief::BeliefEvalArgs,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 1)]
        threads: usize,
    },
    /// SSIM/PSNR vs SNR of the codecs over AWGN and Rayleigh: Figures 6-9, grid, export.
    Codec {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::codec::eval::CodecEvalArgs,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// BER and BLER vs SNR of the digital baseline's CRC + 5G NR LDPC + QAM over AWGN, four
    /// pairs, two budgets: results/codec/phy-ber.{csv,png}.
    Phy {
        #[command(flatten)]
        args: lab::codec::phy_curves::PhyCurvesArgs,
    },
    /// DecAF vs SemanticBC-DecAF vs classical through the real pipeline: Figures 13 and 14.
    Formation {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::formation::FormationEvalArgs,
    },
    /// MASIA (MAPPO port) with messages of the previous tick against a policy trained on
    /// messages of the same tick (a two-phase tick): ticks to formation and to re-form,
    /// paired by seed (results/formation/masia-timing*.csv).
    MasiaTiming {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::masia_timing::MasiaTimingArgs,
    },
    /// Swarms beyond the paper's sizes (16, 32, 64) from the start box to their ring
    /// patterns: classical controller and learned hybrid, contacts and hover.
    Stress {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::formation::StressEvalArgs,
    },
    /// Success rate and steps to formation of a policy on fresh seeded episodes (in-process,
    /// broadcast estimates modelled as Gaussian noise on the true obstacle positions).
    Policy {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        args: lab::policy::eval::PolicyEvalArgs,
    },
}

// Parsed once at start-up: the size of the largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum BenchCmd {
    /// Semantic encoder and decoder per frame at batch 1 on one thread (shipped weights).
    Codec {
        #[command(flatten)]
        common: Common,
        /// Frames to time per row.
        #[arg(long, default_value_t = 500)]
        frames: usize,
    },
    /// MAPPO training throughput per swarm size and stage, the projected wall time of the
    /// whole training (all teachers and distillation, both sources), policy inference.
    Policy {
        #[command(flatten)]
        common: Common,
        /// Iterations timed per size and stage.
        #[arg(long, default_value_t = 2)]
        iterations: usize,
        /// Threads for candle and the kernels.
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Lockstep ticks per second and state->action round trip per swarm size.
    Lockstep {
        /// Configuration files, each merged over the built-in defaults and benchmarked in
        /// turn, labelled by its file stem (repeat or comma-separate:
        /// `--config config/default.toml,config/raw-classical.toml`); none: the defaults,
        /// labelled `default`.
        #[arg(long, value_delimiter = ',')]
        config: Vec<PathBuf>,
        /// One key over every file's configuration, e.g. `--set channel.snr_db=0`
        /// (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Directory with the world, leader and follower binaries (default: next to `swarm`).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
        /// Swarm sizes, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
        followers: Vec<usize>,
        /// Ticks per size.
        #[arg(long, default_value_t = 1000)]
        ticks: u64,
        /// Output directory for logs and lockstep.csv.
        #[arg(long, default_value = "runs/bench-lockstep")]
        out: PathBuf,
        /// Across simulated hosts (as `swarm run --hosts`; root): adds each tunnel's CPU.
        #[command(flatten)]
        hosts: HostArgs,
    },
}

fn bin_dir(common: &Common) -> Result<PathBuf> {
    match &common.bin_dir {
        Some(d) => Ok(d.clone()),
        None => Ok(std::env::current_exe()?
            .parent()
            .context("the swarm binary has no parent directory")?
            .to_path_buf()),
    }
}

/// The run id every run gets unless `--run-id` names one: `<date>-<time>-n<N>` in UTC
/// (`20261217-143325-n8`), with `-2`, `-3`, ... appended when that directory already exists
/// (two runs started in the same second).
fn default_run_id(followers: usize) -> String {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string();
    // "2026-12-17T14:33:25Z" -> "20261217-143325"
    let digits: String = stamp.chars().filter(|c| c.is_ascii_digit()).collect();
    let base = format!("{}-{}-n{followers}", &digits[..8], &digits[8..14]);
    let taken = |id: &str| Path::new("runs").join(id).exists();
    if !taken(&base) {
        return base;
    }
    (2..)
        .map(|k| format!("{base}-{k}"))
        .find(|id| !taken(id))
        .unwrap_or(base)
}

fn base_spec(
    config: LayeredConfig,
    bin_dir: PathBuf,
    followers: usize,
    run_dir: PathBuf,
) -> Result<SwarmSpec> {
    config.check_followers(followers)?;
    // A source coder this build lacks is refused here, before any process starts.
    if config.broadcast.scheme == "digital" {
        leader::digital::configured_source(&config).context("broadcast.digital.source")?;
    }
    Ok(SwarmSpec {
        bin_dir,
        seed: config.launch.seed,
        config,
        instance: Instance::new("swarm")?,
        followers,
        run_dir,
        kill: None,
        panic: None,
        announce: None,
        max_ticks: None,
        leader: true,
        progress: true,
        record: false,
        hosts: None,
        part: None,
    })
}

fn write_figures(rec: &RunRecord, run_dir: &Path) -> Result<()> {
    launch::trajectory::draw_trajectory(rec, &run_dir.join("trajectory.png"))?;
    launch::trajectory::write_csv(rec, &run_dir.join("trajectory.csv"))?;
    Ok(())
}

/// After the world's exit: figures, the recording, `summary.json`, the summary printed; exits
/// with the report's code.
fn finish_run(
    spec: &SwarmSpec,
    outcome: &supervisor::SwarmOutcome,
    host_set: Option<&launch::hosts::HostSet>,
) -> Result<()> {
    let (run_dir, followers) = (spec.run_dir.as_path(), spec.followers);
    // Nothing flew: what failed is the whole story (the record, if any, holds no frame).
    if !outcome.lockstep_started && !outcome.failures.is_empty() {
        let report =
            launch::report::StartupReport::new(&spec.config, followers, spec.seed, outcome);
        std::fs::write(
            run_dir.join("summary.json"),
            serde_json::to_string_pretty(&report)?,
        )?;
        let text = report.text();
        tracing::info!(success = false, "run summary\n{text}");
        println!("{text}\n  logs: {}", run_dir.join("logs").display());
        return exit_with(report.exit_code, host_set);
    }
    let rec = RunRecord::load(&outcome.record_path).with_context(|| {
        format!(
            "the world left no record; see {}",
            run_dir.join("logs/world.log").display()
        )
    })?;
    write_figures(&rec, run_dir)?;
    let mut report = RunReport::new(&rec, outcome);
    report.broadcast_delivery = launch::report::read_delivery(run_dir, followers);
    // The recording is a view of the run: its failure is reported, not fatal.
    report.recording_error = outcome.recording_error.clone();
    std::fs::write(
        run_dir.join("summary.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    let text = report.text();
    tracing::info!(success = report.success, "run summary\n{text}");
    println!("{text}");
    println!(
        "  trajectory: {}\n  logs: {}",
        run_dir.join("trajectory.png").display(),
        run_dir.join("logs").display()
    );
    match (&outcome.recording, &outcome.recording_error) {
        (Some(path), None) => {
            let mb = std::fs::metadata(path).map_or(0.0, |m| m.len() as f64 / 1e6);
            println!(
                "  recording: {} ({mb:.1} MB, written while the run flew; open it in Foxglove)",
                path.display()
            );
        }
        (Some(path), Some(e)) => println!("  recording: {} FAILED: {e}", path.display()),
        (None, _) => {}
    }
    exit_with(report.exit_code(outcome.interrupted), host_set)
}

/// Ends `swarm run` with `code` (0: returns).
fn exit_with(code: u8, host_set: Option<&launch::hosts::HostSet>) -> Result<()> {
    if code == 0 {
        return Ok(());
    }
    // process::exit skips destructors: remove the hosts first.
    if let Some(set) = host_set {
        set.remove();
    }
    std::process::exit(code.into())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // The simulated hosts are made, and this process moved into host 0, before the runtime
    // starts any thread: only a single-threaded process may change its mount namespace.
    let hosts = match &cli.cmd {
        Cmd::Run { hosts, .. }
        | Cmd::Bench {
            which: BenchCmd::Lockstep { hosts, .. },
        } if hosts.hosts.is_some() => match make_hosts(hosts) {
            Ok(set) => Some(set),
            Err(e) => return ipc_types::process::exit_status(Err(e)),
        },
        _ => None,
    };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build();
    let status = match runtime {
        Ok(rt) => ipc_types::process::exit_status(rt.block_on(run(cli, hosts.as_ref()))),
        Err(e) => ipc_types::process::exit_status(Err(e)),
    };
    // Dropping the set removes the hosts (also after an error).
    drop(hosts);
    status
}

/// `swarm run --hosts`: the simulated hosts (issue 19, `launch::hosts`).
#[derive(Debug, Clone, clap::Args)]
struct HostArgs {
    /// Run over this many simulated hosts (network + mount namespaces, needs root): world
    /// and leader on host 0, the followers spread over the others, one zenoh tunnel per
    /// host. Without it everything shares this machine's shared memory, with no tunnel.
    #[arg(long)]
    hosts: Option<usize>,
    /// Name prefix of the hosts' network namespaces.
    #[arg(long, default_value = "sbc")]
    host_prefix: String,
    /// SIGKILL every process of this host (its tunnel and followers) at --kill-host-at-tick.
    #[arg(long, requires = "kill_host_at_tick")]
    kill_host: Option<usize>,
    #[arg(long, requires = "kill_host")]
    kill_host_at_tick: Option<u64>,
    /// SIGKILL this host's tunnel at --kill-tunnel-at-tick; the launcher restarts it.
    #[arg(long, requires = "kill_tunnel_at_tick")]
    kill_tunnel: Option<usize>,
    #[arg(long, requires = "kill_tunnel")]
    kill_tunnel_at_tick: Option<u64>,
    /// Zenoh between the hosts over mutual TLS, with certificates made for the run
    /// (`<run>/tls/`): a host without a certificate of the run's authority cannot join.
    #[arg(long)]
    tls: bool,
    /// With --tls: give these hosts a certificate of another authority (to see them
    /// refused).
    #[arg(long, value_delimiter = ',', requires = "tls")]
    tls_rogue_host: Vec<usize>,
    /// Delay (ms, one way) between host 0 and every other host: each link an IP link of
    /// the project's own that delays and drops packets (`swarm link`; this kernel has no
    /// netem), the tunnels' TCP across it.
    #[arg(long)]
    link_delay_ms: Option<u64>,
    /// Share of IP packets lost on those links, each way (with or without --link-delay-ms).
    #[arg(long)]
    link_loss: Option<f64>,
    /// The longest a tunnel goes without propagating (ms); it propagates at once when a
    /// sample or event arrives.
    #[arg(long, default_value_t = 1)]
    tunnel_propagate_ms: u64,
    /// The tunnels' service discovery period (ms).
    #[arg(long, default_value_t = 500)]
    tunnel_discover_ms: u64,
}

fn make_hosts(args: &HostArgs) -> Result<launch::hosts::HostSet> {
    let n = args.hosts.unwrap_or(0);
    let set = launch::hosts::HostSet::create(&args.host_prefix, n)?;
    set.enter_host0()?;
    Ok(set)
}

fn hosts_spec(
    args: &HostArgs,
    set: &launch::hosts::HostSet,
    bin_dir: &Path,
) -> Result<launch::supervisor::HostsSpec> {
    let tunnel_bin = launch::hosts::tunnel_binary(bin_dir).with_context(|| {
        format!(
            "--hosts needs the tunnel binary swarm-tunnel beside {} or in target/tunnel/release              (cargo build --release --manifest-path tunnel/Cargo.toml --target-dir target/tunnel;              launch/swarm.sh does it)",
            bin_dir.display()
        )
    })?;
    let plan = |host: Option<usize>,
                tick: Option<u64>,
                what: &str,
                first: usize|
     -> Result<Option<HostKillPlan>> {
        match (host, tick) {
            (Some(host), Some(tick)) => {
                anyhow::ensure!(
                    (first..set.len()).contains(&host),
                    "--{what} {host}: a host {first}..{}",
                    set.len() - 1
                );
                Ok(Some(HostKillPlan { tick, host }))
            }
            _ => Ok(None),
        }
    };
    anyhow::ensure!(
        args.tls_rogue_host.iter().all(|&h| h < set.len()),
        "--tls-rogue-host: hosts are 0..{}",
        set.len() - 1
    );
    anyhow::ensure!(
        args.tunnel_propagate_ms >= 1 && args.tunnel_discover_ms >= args.tunnel_propagate_ms,
        "--tunnel-propagate-ms must be >= 1 and --tunnel-discover-ms >= it"
    );
    let cwd = std::env::current_dir().context("the working directory")?;
    Ok(launch::supervisor::HostsSpec {
        enter: (0..set.len()).map(|k| set.enter_args(k, &cwd)).collect(),
        netns: (0..set.len()).map(|k| set.netns(k)).collect(),
        tunnel_bin,
        propagate_ms: args.tunnel_propagate_ms,
        discover_ms: args.tunnel_discover_ms,
        // Host 0 is the world's: it can lose its tunnel, not the whole host.
        kill_host: plan(args.kill_host, args.kill_host_at_tick, "kill-host", 1)?,
        kill_tunnel: plan(args.kill_tunnel, args.kill_tunnel_at_tick, "kill-tunnel", 0)?,
        tls: args.tls.then(|| args.tls_rogue_host.clone()),
        link_kind: if (args.link_delay_ms.is_some() || args.link_loss.is_some())
            && launch::link::netem_available(&set.netns(0))
        {
            launch::link::LinkKind::Netem
        } else {
            launch::link::LinkKind::Tun
        },
        link: match (args.link_delay_ms, args.link_loss) {
            (None, None) => None,
            (d, l) => Some(
                launch::link::Impairment::new(d.unwrap_or(0), l.unwrap_or(0.0))
                    .map_err(|e| anyhow::anyhow!("--link-delay-ms / --link-loss: {e}"))?,
            ),
        },
    })
}

/// Where to watch a live run, for the first lines (empty without `recording.live`).
fn live_line(cfg: &ipc_types::SwarmConfig) -> String {
    if cfg.recording.live {
        format!(
            "\n  live: in Foxglove, Open connection > ws://{} (docs/recording.md)",
            cfg.recording.live_address
        )
    } else {
        String::new()
    }
}

/// Followers that come back: `launch.restart_dead` and `launch.restart_delay_ms` from the
/// command line.
#[derive(Args)]
struct RestartArgs {
    /// Restart a follower's process that ends before the episode does (killed, crashed,
    /// declared dead); the world lets it fly its id again and the pattern grows back
    /// (`launch.restart_dead`). After `--kill-host` the lost host returns too.
    #[arg(long)]
    restart_dead: bool,
    /// How long after the exit the restart comes, ms (`launch.restart_delay_ms`).
    #[arg(long, requires = "restart_dead")]
    restart_delay_ms: Option<u64>,
}

impl RestartArgs {
    /// Their keys, as options over the configuration's layers.
    fn apply(&self, layers: &mut ipc_types::config::layers::Layers) -> Result<()> {
        if self.restart_dead {
            layers.value(
                "launch.restart_dead",
                toml::Value::Boolean(true),
                Origin::Option("--restart-dead".into()),
            )?;
        }
        if let Some(ms) = self.restart_delay_ms {
            let v = i64::try_from(ms)
                .map_err(|_| anyhow::anyhow!("--restart-delay-ms {ms} is too large"))?;
            layers.value(
                "launch.restart_delay_ms",
                toml::Value::Integer(v),
                Origin::Option(format!("--restart-delay-ms {ms}")),
            )?;
        }
        Ok(())
    }
}

/// What the recorder takes and serves: the `recording` keys from the command line.
#[derive(Args)]
struct RecordArgs {
    /// Watch the run live in Foxglove ("Open connection", ws://localhost:8765): the
    /// recorder serves it over the Foxglove WebSocket protocol at ADDR (default
    /// `recording.live_address`, 127.0.0.1:8765); `recording.live`. Unless a file or
    /// --set paces the world, it then flies at real time (`lockstep.pace_hz` = 1 /
    /// `physics.dt`), so there is something to watch.
    #[arg(long, value_name = "ADDR")]
    live: Option<Option<String>>,
    /// This follower publishes its reconstructions for the recording (repeatable; default
    /// `recording.follower_images`, follower 0).
    #[arg(long = "record-follower", value_name = "K")]
    record_followers: Vec<usize>,
}

impl RecordArgs {
    /// Their keys, as options over the configuration's layers.
    fn apply(&self, layers: &mut ipc_types::config::Layers) -> Result<()> {
        if let Some(addr) = &self.live {
            layers.value(
                "recording.live",
                toml::Value::Boolean(true),
                Origin::Option("--live".into()),
            )?;
            if let Some(a) = addr {
                layers.value(
                    "recording.live_address",
                    toml::Value::String(a.clone()),
                    Origin::Option(format!("--live {a}")),
                )?;
            }
            let probe = layers.clone().finish()?;
            if probe.origin("lockstep.pace_hz") == Some(&Origin::Default) {
                layers.value(
                    "lockstep.pace_hz",
                    toml::Value::Float(1.0 / probe.physics.dt),
                    Origin::Option("--live (real time: 1 / physics.dt)".into()),
                )?;
            }
        }
        if !self.record_followers.is_empty() {
            let ids: Vec<String> = self.record_followers.iter().map(usize::to_string).collect();
            layers.value(
                "recording.follower_images",
                toml::Value::Array(
                    self.record_followers
                        .iter()
                        .map(|&k| toml::Value::Integer(k as i64))
                        .collect(),
                ),
                Origin::Option(format!("--record-follower {}", ids.join(","))),
            )?;
        }
        Ok(())
    }
}

async fn run(cli: Cli, host_set: Option<&launch::hosts::HostSet>) -> Result<()> {
    match cli.cmd {
        Cmd::Run {
            common,
            followers,
            seed,
            kill_at_tick,
            kill_id,
            no_kill,
            no_leader,
            max_ticks,
            instance,
            run_dir,
            run_id,
            scheme,
            digital_qam,
            digital_rate,
            digital_budget,
            digital_source,
            extraction,
            controller,
            panic_follower,
            panic_at_tick,
            restart,
            record,
            hosts,
        } => {
            let run_dir = run_dir.unwrap_or_else(|| {
                PathBuf::from("runs").join(run_id.unwrap_or_else(|| default_run_id(followers)))
            });
            // This command's own options are the last layer: each stands for one key.
            let mut layers = common.config.layers()?;
            let string = |v: Option<String>| v.map(toml::Value::String);
            for (option, key, value) in [
                ("--scheme", "broadcast.scheme", string(scheme)),
                (
                    "--digital-qam",
                    "broadcast.digital.qam",
                    digital_qam.map(|q| toml::Value::Integer(q.into())),
                ),
                (
                    "--digital-rate",
                    "broadcast.digital.rate",
                    string(digital_rate),
                ),
                (
                    "--digital-budget",
                    "broadcast.digital.budget",
                    string(digital_budget),
                ),
                (
                    "--digital-source",
                    "broadcast.digital.source",
                    string(digital_source),
                ),
                ("--extraction", "extraction.method", string(extraction)),
                ("--controller", "controller.kind", string(controller)),
            ] {
                if let Some(v) = value {
                    let shown = v.as_str().map_or(v.to_string(), str::to_string);
                    layers.value(key, v, Origin::Option(format!("{option} {shown}")))?;
                }
            }
            restart.apply(&mut layers)?;
            record.apply(&mut layers)?;
            let mut spec = base_spec(
                layers.finish()?,
                bin_dir(&common)?,
                followers,
                run_dir.clone(),
            )?;
            ipc_types::process::init_logging(Some(&run_dir.join("logs")), "swarm")?;
            spec.instance = Instance::new(&instance)?;
            spec.seed = seed.unwrap_or(spec.seed);
            spec.max_ticks = max_ticks;
            spec.leader = !no_leader;
            spec.record = true;
            if let Some(set) = host_set {
                let h = hosts_spec(&hosts, set, &spec.bin_dir)?;
                anyhow::ensure!(
                    followers >= set.len() - 1,
                    "--hosts {}: at least one follower per follower host ({followers} followers)",
                    set.len()
                );
                spec.hosts = Some(h);
            }
            let tick = kill_at_tick.unwrap_or(spec.config.launch.kill_at_tick);
            if !no_kill && tick > 0 {
                let id = kill_id.unwrap_or(followers / 2);
                anyhow::ensure!(
                    id < followers,
                    "--kill-id {id} is not a follower (0..{followers})"
                );
                anyhow::ensure!(
                    followers >= 2,
                    "killing the only follower leaves no swarm: use --no-kill"
                );
                spec.kill = Some(KillPlan { tick, id });
            }
            if let (Some(id), Some(tick)) = (panic_follower, panic_at_tick) {
                anyhow::ensure!(
                    id < followers,
                    "--panic-follower {id} is not a follower (0..{followers})"
                );
                spec.panic = Some(KillPlan { tick, id });
            }
            let placement = spec.placement();
            spec.announce = Some(
                format!(
                    "starting world, leader and {followers} followers (instance {}, logs in {}){}",
                    spec.instance.as_str(),
                    run_dir.join("logs").display(),
                    if placement.len() > 1 {
                        format!("\n  {}", placement.join("\n  "))
                    } else {
                        String::new()
                    }
                ) + &live_line(&spec.config),
            );
            let outcome = supervisor::run(&spec).await?;
            finish_run(&spec, &outcome, host_set)
        }
        Cmd::Host {
            config,
            sets,
            bin_dir: bin,
            restart,
            record,
        } => {
            let host = launch::host::HostConfig::load(&config)?;
            let run_dir = host.run_dir();
            ipc_types::process::init_logging(Some(&run_dir.join("logs")), "swarm")?;
            let common = Common {
                config: ConfigArgs {
                    files: host.swarm_config.clone(),
                    sets,
                },
                bin_dir: bin,
            };
            let mut layers = common.config.layers()?;
            restart.apply(&mut layers)?;
            record.apply(&mut layers)?;
            let mut spec = base_spec(
                layers.finish()?,
                bin_dir(&common)?,
                host.followers,
                run_dir.clone(),
            )?;
            spec.instance = Instance::new(&host.instance)?;
            spec.seed = host.seed.unwrap_or(spec.seed);
            spec.max_ticks = host.max_ticks;
            spec.leader = host.leader;
            spec.record = true;
            spec.part = Some(
                host.part(&spec.bin_dir)
                    .map_err(|e| anyhow::anyhow!("host file {}: {e}", config.display()))?,
            );
            let ids: Vec<String> = host.follower_ids.iter().map(|k| k.to_string()).collect();
            spec.announce = Some(
                format!(
                    "host {}: {}followers [{}] of {} (instance {}, logs in {})",
                    host.name,
                    if host.world { "world, leader, " } else { "" },
                    ids.join(", "),
                    host.followers,
                    spec.instance.as_str(),
                    run_dir.join("logs").display()
                ) + &if host.world {
                    live_line(&spec.config)
                } else {
                    String::new()
                },
            );
            let outcome = supervisor::run(&spec).await?;
            if host.world {
                return finish_run(&spec, &outcome, None);
            }
            let summary = launch::host::HostSummary::new(&host.name, &outcome, &run_dir);
            std::fs::write(
                run_dir.join("summary.json"),
                serde_json::to_string_pretty(&summary)?,
            )?;
            let text = summary.text();
            tracing::info!(success = summary.success, "host summary\n{text}");
            print!("{text}");
            use launch::report::exit_code;
            let code = match (outcome.interrupted, summary.success) {
                (true, _) => exit_code::INTERRUPTED,
                (false, true) => exit_code::OK,
                _ if !outcome.lockstep_started && !outcome.failures.is_empty() => {
                    exit_code::STARTUP_FAILED
                }
                (false, false) => exit_code::UNEXPECTED_DEATH,
            };
            exit_with(code, None)
        }
        Cmd::SimHosts { hosts, host_prefix } => {
            let set = launch::hosts::HostSet::create(&host_prefix, hosts)?;
            let cwd = std::env::current_dir().context("the working directory")?;
            for k in 0..set.len() {
                let addr = match k {
                    0 => (1..set.len())
                        .map(|j| {
                            format!("{} (from host {j})", launch::hosts::HostSet::address(0, j))
                        })
                        .collect::<Vec<_>>()
                        .join(", "),
                    _ => launch::hosts::HostSet::address(k, 0),
                };
                println!(
                    "host {k}: address {addr}; run there: nsenter {}",
                    set.enter_args(k, &cwd).join(" ")
                );
            }
            println!("ready: Ctrl-C or SIGTERM removes the hosts and everything in them");
            use tokio::signal::unix::{signal, SignalKind};
            let mut term = signal(SignalKind::terminate())?;
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            drop(set);
            println!("hosts removed");
            Ok(())
        }
        Cmd::Link {
            netns,
            host,
            delay_ms,
            loss,
            seed,
        } => {
            ipc_types::process::init_logging(None, "link")?;
            let imp = launch::link::Impairment::new(delay_ms, loss).map_err(anyhow::Error::msg)?;
            anyhow::ensure!((1..=16).contains(&host), "--host {host}: 1..16");
            let stop = ipc_types::process::termination_flag();
            let st = launch::link::run(&netns, host, imp, seed, stop)
                .await
                .with_context(|| format!("the link to {netns}"))?;
            let us = |d: std::time::Duration| d.as_micros() as u64;
            tracing::info!(
                up_forwarded = st.up_forwarded,
                up_dropped = st.up_dropped,
                down_forwarded = st.down_forwarded,
                down_dropped = st.down_dropped,
                up_late_us_p50 = us(st.up_late.quantile(0.5)),
                up_late_us_p99 = us(st.up_late.quantile(0.99)),
                up_late_us_max = us(st.up_late.max()),
                down_late_us_p50 = us(st.down_late.quantile(0.5)),
                down_late_us_p99 = us(st.down_late.quantile(0.99)),
                down_late_us_max = us(st.down_late.max()),
                "link summary"
            );
            Ok(())
        }
        Cmd::Config {
            which: ConfigCmd::Show { config },
        } => {
            print!("{}", config.load()?.show());
            Ok(())
        }
        Cmd::Export {
            which: ExportCmd::Mcap { run_dir, out },
        } => {
            let export = launch::recording::export_mcap(&run_dir, out.as_deref())?;
            println!("{}", export.text());
            Ok(())
        }
        Cmd::Readme(args) => lab::readme::run(&args),
        Cmd::Render {
            common,
            seed,
            followers,
            snr_db,
            out,
        } => {
            let cfg = common.config.load()?;
            cfg.check_followers(followers)?;
            anyhow::ensure!(
                snr_db.iter().all(|s| s.is_finite()),
                "--snr-db values must be finite"
            );
            for f in lab::render::render(&cfg, seed, followers, &snr_db, &out)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Train {
            which: TrainCmd::Detector { common, args },
        } => {
            ipc_types::process::init_logging(Some(&args.work), "train-detector")?;
            let cfg = common.config.load()?;
            lab::detector::train::run(&args, &cfg)
        }
        Cmd::Eval {
            which: EvalCmd::Detector { common, args },
        } => {
            ipc_types::process::init_logging(Some(&args.out), "eval-detector")?;
            let cfg = common.config.load()?;
            lab::detector::eval::run(&args, &cfg)
        }
        Cmd::Eval {
            which:
                EvalCmd::Belief {
                    common,
                    args,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-belief")?;
            let cfg = common.config.load()?;
            lab::detector::belief::run(&cfg, &args)
        }
        Cmd::Train {
            which:
                TrainCmd::Codec {
                    common,
                    args,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&args.work), "train-codec")?;
            let cfg = common.config.load()?;
            nn::install(|| lab::codec::train::run(&cfg, &args))
        }
        Cmd::Train {
            which: TrainCmd::Policy { common, args },
        } => {
            nn::set_threads(args.threads)?;
            ipc_types::process::init_logging(Some(&args.work), "train-policy")?;
            let cfg = common.config.load()?;
            lab::policy::train::run(&cfg, &args)
        }
        Cmd::Eval {
            which:
                EvalCmd::Codec {
                    common,
                    args,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-codec")?;
            let cfg = common.config.load()?;
            for f in nn::install(|| lab::codec::eval::run(&cfg, &args))? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Eval {
            which: EvalCmd::Phy { args },
        } => {
            ipc_types::process::init_logging(Some(&args.out), "eval-phy")?;
            for f in lab::codec::phy_curves::run(&args)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Eval {
            which: EvalCmd::Formation { common, args },
        } => {
            // One rayon worker per episode; the decoders inside each stay single-threaded
            // (nested rayon calls run on the calling worker).
            nn::set_threads(args.threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-formation")?;
            let cfg = common.config.load()?;
            lab::formation::run(&cfg, &args)
        }
        Cmd::Eval {
            which: EvalCmd::MasiaTiming { common, args },
        } => {
            nn::set_threads(args.threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-masia-timing")?;
            let cfg = common.config.load()?;
            lab::masia_timing::run(&cfg, &args)
        }
        Cmd::Eval {
            which: EvalCmd::Stress { common, args },
        } => {
            nn::set_threads(args.threads)?;
            ipc_types::process::init_logging(Some(&args.out), "eval-stress")?;
            let cfg = common.config.load()?;
            lab::formation::run_stress(&cfg, &args)
        }
        Cmd::Eval {
            which: EvalCmd::Policy { common, args },
        } => {
            nn::set_threads(2)?;
            let cfg = common.config.load()?;
            lab::policy::eval::run(&cfg, &args)
        }
        Cmd::Bench {
            which:
                BenchCmd::Policy {
                    common,
                    iterations,
                    threads,
                },
        } => {
            nn::set_threads(threads)?;
            let cfg = common.config.load()?;
            let tc = lab::policy::train::PolicyTrainConfig::default();
            println!("{}", lab::policy::bench::policy(&cfg, &tc, iterations)?);
            Ok(())
        }
        Cmd::Bench {
            which: BenchCmd::Codec { common, frames },
        } => {
            nn::set_threads(1)?;
            let cfg = common.config.load()?;
            let codec_dir = PathBuf::from(&cfg.broadcast.codec);
            println!("{}", lab::codec::bench::codec(&cfg, &codec_dir, frames)?);
            Ok(())
        }
        Cmd::Bench {
            which:
                BenchCmd::Lockstep {
                    config,
                    sets,
                    bin_dir,
                    followers,
                    ticks,
                    out,
                    hosts,
                },
        } => {
            ipc_types::process::init_logging(Some(&out), "bench")?;
            let max = followers.iter().copied().max().unwrap_or(1);
            let mut bases = Vec::new();
            // One run per file, each over the defaults alone (not over the file before it).
            let runs: Vec<(String, Vec<PathBuf>)> = if config.is_empty() {
                vec![("default".into(), Vec::new())]
            } else {
                config
                    .iter()
                    .map(|path| {
                        let label = path
                            .file_stem()
                            .map(|s| s.to_string_lossy().into_owned())
                            .with_context(|| {
                                format!("--config {}: no file name", path.display())
                            })?;
                        Ok((label, vec![path.clone()]))
                    })
                    .collect::<Result<_>>()?
            };
            for (label, files) in runs {
                anyhow::ensure!(
                    bases.iter().all(|(l, _)| l != &label),
                    "--config: two files named {label}"
                );
                let common = Common {
                    config: ConfigArgs {
                        files,
                        sets: sets.clone(),
                    },
                    bin_dir: bin_dir.clone(),
                };
                let mut base = base_spec(
                    common.config.load()?,
                    crate::bin_dir(&common)?,
                    max,
                    out.clone(),
                )?;
                if let Some(set) = host_set {
                    anyhow::ensure!(
                        hosts.kill_host.is_none() && hosts.kill_tunnel.is_none(),
                        "bench lockstep injects no faults"
                    );
                    base.hosts = Some(hosts_spec(&hosts, set, &base.bin_dir)?);
                }
                bases.push((label, base));
            }
            let rows = launch::bench::lockstep(&bases, &followers, ticks, &out).await?;
            println!("{}", launch::bench::table(&rows));
            println!("csv: {}", out.join("lockstep.csv").display());
            Ok(())
        }
    }
}
