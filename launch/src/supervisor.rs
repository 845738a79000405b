//! Spawns, watches and reaps the processes of one swarm: world, leader, followers.
//!
//! Before it spawns anything it loads every model the processes will load
//! ([`crate::preflight`]) and writes the effective configuration to `<run>/config.toml`,
//! the one file every process reads. Children get the run's log directory and instance;
//! their stderr is appended to their own log file so that even a panic is kept. The
//! supervisor SIGKILLs one follower at the planned tick (fault injection), forwards
//! Ctrl-C/SIGTERM as SIGTERM, stops the run when a process fails during start-up (the world
//! would wait for it until its start-up timeout), SIGKILLs whatever is still running a
//! grace period later, and reaps every child so no process is left behind. Every process
//! that failed is reported with the last `error:` line of its log.

use crate::monitor::{self, Progress};
use ipc_types::config::LayeredConfig;
use ipc_types::Instance;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::process::{Child, Command};
use tracing::{info, warn};

/// Grace period between SIGTERM and SIGKILL, and after the world's exit for the others.
const GRACE: Duration = Duration::from_secs(3);

/// A fault for one follower when the world reaches a tick (a SIGKILL for
/// [`SwarmSpec::kill`], a panic for [`SwarmSpec::panic`]).
#[derive(Debug, Clone, Copy)]
pub struct KillPlan {
    /// World tick of the fault.
    pub tick: u64,
    /// Follower id.
    pub id: usize,
}

/// What to run.
#[derive(Debug, Clone)]
pub struct SwarmSpec {
    /// Directory holding the `world`, `leader` and `follower` binaries.
    pub bin_dir: PathBuf,
    /// The effective configuration, with where each key came from; written to
    /// `<run_dir>/config.toml` ([`config_path`]) and passed to every process as that file.
    pub config: LayeredConfig,
    /// Swarm instance.
    pub instance: Instance,
    /// Followers.
    pub followers: usize,
    /// Scenario seed.
    pub seed: u64,
    /// Run directory: `logs/`, `trajectory.bin`, figures.
    pub run_dir: PathBuf,
    /// Fault injection: SIGKILL one follower.
    pub kill: Option<KillPlan>,
    /// Fault injection: one follower panics on the state of a tick (its
    /// `--fault-panic-at-tick`), a crash the launcher did not cause.
    pub panic: Option<KillPlan>,
    /// Episode cap override.
    pub max_ticks: Option<u64>,
    /// Whether to start the leader.
    pub leader: bool,
    /// Print progress lines to stdout.
    pub progress: bool,
    /// Printed to stdout once every model has loaded, before the first process starts.
    pub announce: Option<String>,
    /// Start the recorder (`run.mcap` while the run goes; live with `recording.live`)
    /// where the world runs.
    pub record: bool,
    /// Simulated hosts (issue 19); `None`: every process on this machine's shared memory,
    /// no tunnel.
    pub hosts: Option<HostsSpec>,
    /// This machine's share of a swarm that spans real hosts (`swarm host`); `None`: the
    /// whole swarm is started here.
    pub part: Option<HostPart>,
}

/// One real host's share of a swarm (`swarm host --config host.toml`, [`crate::host`]):
/// which processes start here, and this host's tunnel.
#[derive(Debug, Clone)]
pub struct HostPart {
    /// The world and (with [`SwarmSpec::leader`]) the leader run here.
    pub world: bool,
    /// The followers that run here.
    pub followers: Vec<usize>,
    /// This host's tunnel.
    pub tunnel: TunnelLaunch,
}

/// A tunnel exit this soon after its start counts as a failure to start.
const TUNNEL_QUICK_EXIT: Duration = Duration::from_secs(2);

/// How to start one host's `swarm-tunnel`.
#[derive(Debug, Clone)]
pub struct TunnelLaunch {
    /// The binary.
    pub bin: PathBuf,
    /// The host's name (its log lines, its log file `tunnel-<name>.log`, its certificate).
    pub host: String,
    /// Zenoh endpoints to listen on and to connect to.
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Mutual TLS: the certificate directory (`swarm-tunnel certs`).
    pub tls_dir: Option<PathBuf>,
    /// Propagation and discovery periods (ms).
    pub propagate_ms: u64,
    pub discover_ms: u64,
    /// Zenoh's role on this host.
    pub mode: ZenohMode,
}

/// Raises a stop flag when dropped.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A tunnel's zenoh role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks to the hosts it is connected to.
    #[default]
    Peer,
    /// Also forwards between the hosts connected to it: a hub, through which hosts that
    /// reach only the hub hear each other (the followers' peer messages).
    Router,
    /// Reaches the others only through the router it connects to.
    Client,
}

impl ZenohMode {
    /// The tunnel's `--mode`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Router => "router",
            Self::Client => "client",
        }
    }
}

/// The swarm over simulated hosts: world and leader on host 0 (where the supervisor itself
/// runs), follower k on host `1 + k mod (hosts - 1)`, one tunnel per host.
#[derive(Debug, Clone)]
pub struct HostsSpec {
    /// Per host, the `nsenter` arguments that start a program there
    /// ([`crate::hosts::HostSet::enter_args`]).
    pub enter: Vec<Vec<String>>,
    /// The `swarm-tunnel` binary.
    pub tunnel_bin: PathBuf,
    /// The tunnels' propagation and discovery periods (ms).
    pub propagate_ms: u64,
    pub discover_ms: u64,
    /// SIGKILL every process of one host at a tick (the host's loss).
    pub kill_host: Option<HostKillPlan>,
    /// SIGKILL one host's tunnel at a tick; the supervisor restarts it.
    pub kill_tunnel: Option<HostKillPlan>,
    /// Zenoh over mutual TLS: certificates made for the run (`<run>/tls/`, by
    /// `swarm-tunnel certs`), the hosts listed here signed by another authority (tests:
    /// they must be refused). `None`: plain TCP.
    pub tls: Option<Vec<usize>>,
    /// Delay and loss between host 0 and every other host: an impaired IP link per host
    /// (`crate::link`, `swarm link`), the tunnels' TCP across it. `None`: the plain veth.
    pub link: Option<crate::link::Impairment>,
    /// How the links are impaired (netem where the kernel has it).
    pub link_kind: crate::link::LinkKind,
    /// Per host, its network namespace's name.
    pub netns: Vec<String>,
}

impl HostsSpec {
    /// The host follower `k` runs on.
    pub fn host_of_follower(&self, k: usize) -> usize {
        1 + k % (self.enter.len() - 1).max(1)
    }

    /// The zenoh endpoints of host `k`'s tunnel: (listen, connect).
    pub fn endpoints(&self, k: usize) -> (Vec<String>, Vec<String>) {
        use crate::hosts::{HostSet, TUNNEL_PORT};
        let proto = if self.tls.is_some() { "tls" } else { "tcp" };
        // Impaired: host k reaches host 0 only across its link's addresses.
        let (near, far) = match (self.link, self.link_kind) {
            (Some(_), crate::link::LinkKind::Tun) => (
                crate::link::link_address(k, 0),
                crate::link::link_address(k, 1),
            ),
            _ => (HostSet::address(0, k), HostSet::address(k, 0)),
        };
        match k {
            0 => (vec![format!("{proto}/0.0.0.0:{TUNNEL_PORT}")], Vec::new()),
            _ => (
                vec![format!("{proto}/{far}:{TUNNEL_PORT}")],
                vec![format!("{proto}/{near}:{TUNNEL_PORT}")],
            ),
        }
    }
}

/// Something done to one host at a world tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct HostKillPlan {
    /// World tick.
    pub tick: u64,
    /// Host index (>= 1: host 0 holds the world).
    pub host: usize,
}

/// A follower the supervisor killed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct KillEvent {
    /// Follower id.
    pub id: usize,
    /// World tick the monitor had seen when the signal was sent.
    pub tick: u64,
}

/// Why the launcher signalled one of its processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LauncherSignal {
    /// The planned fault: SIGKILL to one follower.
    FaultInjection,
    /// Ctrl-C or SIGTERM to the launcher, forwarded as SIGTERM.
    Interrupt,
    /// Still running a grace period after the world's exit (or the SIGTERM): SIGKILL.
    GraceExpired,
    /// Another process failed during start-up: SIGTERM to the rest.
    StartupFailure,
}

/// Which of the swarm's processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    World,
    Leader,
    Follower(usize),
}

/// A process that ended with an error: a non-zero exit status, or a crash signal (the
/// launcher sent it none).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ProcessFailure {
    /// Which process.
    pub role: Role,
    /// It ended before the lockstep's first step (while the world waited for every
    /// follower's first action).
    pub at_startup: bool,
    /// The world tick the launcher had seen when it noticed the exit (`None`: it was reaped
    /// after the episode).
    pub tick: Option<u64>,
    /// How it ended (`exited with status 101`, `killed by SIGSEGV`).
    pub status: String,
    /// What it said: the last `error: ...` line of its log (the binaries print their
    /// error, and a panic, as one; see `ipc_types::process`); else how it ended.
    pub error: String,
}

/// The signals that mean the process crashed (rather than was stopped).
const CRASH_SIGNALS: [Signal; 7] = [
    Signal::SIGSEGV,
    Signal::SIGBUS,
    Signal::SIGILL,
    Signal::SIGFPE,
    Signal::SIGABRT,
    Signal::SIGSYS,
    Signal::SIGTRAP,
];

/// The last `error: ` line of a log (read from its last 64 KiB), without the prefix.
pub fn last_error_line(log: &Path) -> Option<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(log).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(64 * 1024)))
        .ok()?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes).ok()?;
    String::from_utf8_lossy(&bytes)
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("error: "))
        .map(|l| l.trim().to_string())
}

/// How one process ended, as the launcher saw it.
#[derive(Debug, Clone, Copy, Default)]
pub struct ProcessEnd {
    /// Its exit status (None: it could not be reaped).
    pub status: Option<ExitStatus>,
    /// The world tick the monitor had seen when the launcher noticed the exit during the
    /// run (None: it exited during the shutdown, or was never noticed).
    pub exited_at_tick: Option<u64>,
    /// The first signal the launcher itself sent it, if any.
    pub signalled: Option<LauncherSignal>,
    /// It ran on another host (`swarm host`): this launcher knows nothing of its process.
    pub elsewhere: bool,
}

impl ProcessEnd {
    /// It exited with status 0.
    pub fn success(&self) -> bool {
        self.status.is_some_and(|s| s.success())
    }
}

/// How the run went, process by process.
#[derive(Debug)]
pub struct SwarmOutcome {
    /// Every process that failed, in the order the launcher noticed (the first is the
    /// likeliest cause of the rest).
    pub failures: Vec<ProcessFailure>,
    /// The world stepped at least once (the monitor saw tick 1).
    pub lockstep_started: bool,
    /// The launcher stopped the run because a process failed during start-up.
    pub stopped_at_startup: bool,
    /// How the world ended.
    pub world: ProcessEnd,
    /// How the leader ended (None if not started).
    pub leader: Option<ProcessEnd>,
    /// How each follower ended.
    pub followers: Vec<ProcessEnd>,
    /// The injected fault, if it happened.
    pub killed: Option<KillEvent>,
    /// Ctrl-C or SIGTERM stopped the run.
    pub interrupted: bool,
    /// Where the world wrote its record.
    pub record_path: PathBuf,
    /// World states the launcher's monitor refused as malformed.
    pub monitor_rejected_states: u64,
    /// The host whose processes were all SIGKILLed, and when.
    pub host_killed: Option<HostKillPlan>,
    /// Tunnels that exited during the run and were restarted: (host, world tick).
    pub tunnel_restarts: Vec<HostKillPlan>,
    /// Lost hosts that returned (`--restart-dead`): their tunnel restarted at the tick.
    pub host_returns: Vec<HostKillPlan>,
    /// Follower processes started again (`--restart-dead`), in order.
    pub restarts: Vec<crate::restart::FollowerRestart>,
    /// By follower id: how each process that a restart replaced ended, in order (the last
    /// process's end is in `followers`).
    pub earlier_ends: Vec<Vec<ProcessEnd>>,
    /// The recorder's `run.mcap`, if a recorder ran here.
    pub recording: Option<PathBuf>,
    /// Why the recorder failed, if it did (the run's result stands: the recording is a view).
    pub recording_error: Option<String>,
    /// Where each process ran ([`SwarmSpec::placement`]).
    pub placement: Vec<String>,
}

impl SwarmSpec {
    /// Where each process runs, a line per host: `host-0: world, leader, tunnel`,
    /// `host-1: followers 0, 2, tunnel`. One host: `here: ...`; a real host's share
    /// (`swarm host`) lists its own processes only.
    pub fn placement(&self) -> Vec<String> {
        let line = |name: &str, world: bool, followers: &[usize], tunnel: bool| {
            let mut parts = Vec::new();
            if world {
                parts.push("world".to_string());
                if self.leader {
                    parts.push("leader".to_string());
                }
            }
            if !followers.is_empty() {
                let ids: Vec<String> = followers.iter().map(usize::to_string).collect();
                parts.push(format!(
                    "{} follower{} {}",
                    followers.len(),
                    if followers.len() == 1 { "" } else { "s" },
                    ids.join(", ")
                ));
            }
            if tunnel {
                parts.push("tunnel".to_string());
            }
            format!("{name}: {}", parts.join(", "))
        };
        match (&self.hosts, &self.part) {
            (_, Some(part)) => vec![line(&part.tunnel.host, part.world, &part.followers, true)],
            (Some(h), None) => (0..h.enter.len())
                .map(|k| {
                    let ids: Vec<usize> = (0..self.followers)
                        .filter(|&f| k > 0 && h.host_of_follower(f) == k)
                        .collect();
                    line(&format!("host-{k}"), k == 0, &ids, true)
                })
                .collect(),
            (None, None) => {
                let ids: Vec<usize> = (0..self.followers).collect();
                vec![line("here", true, &ids, false)]
            }
        }
    }
}

/// Why the run could not be started.
#[derive(Debug, thiserror::Error)]
pub enum SuperviseError {
    /// A binary is missing.
    #[error("binary {0} not found: build the workspace first (cargo build --release)")]
    MissingBinary(PathBuf),
    /// A model the configuration names does not load; nothing was started.
    #[error(transparent)]
    Models(#[from] crate::preflight::PreflightError),
    /// The run directory could not be created.
    #[error("cannot prepare the run directory {path}: {source}")]
    RunDir {
        path: String,
        source: std::io::Error,
    },
    /// A process could not be spawned.
    #[error("cannot start {name}: {source}")]
    Spawn {
        name: String,
        source: std::io::Error,
    },
    /// A tunnel exited three times in a row right after its start.
    #[error("{host}'s tunnel exits right after every start (see {log})")]
    TunnelFails { host: String, log: String },
    /// An impaired link between simulated hosts did not come up.
    #[error("the link to host {host} did not come up within {secs} s (see {log})")]
    LinkNotUp { host: usize, secs: u64, log: String },
}

struct Proc {
    name: String,
    child: Child,
    end: ProcessEnd,
    /// Its log file (stderr appended).
    log: PathBuf,
}

impl Proc {
    fn pid(&self) -> Option<Pid> {
        self.child.id().map(|p| Pid::from_raw(p as i32))
    }

    fn running(&self) -> bool {
        self.end.status.is_none()
    }

    fn signal(&mut self, sig: Signal, why: LauncherSignal) {
        if self.running() {
            if let Some(pid) = self.pid() {
                let _ = kill(pid, sig);
                self.end.signalled.get_or_insert(why);
            }
        }
    }

    /// The failure its end shows, if it failed on its own (not after a signal of the
    /// launcher's); `lockstep_started`: whether the world had stepped by then.
    fn failure(&self, role: Role, lockstep_started: bool) -> Option<ProcessFailure> {
        use std::os::unix::process::ExitStatusExt;
        let status = self.end.status?;
        if self.end.signalled.is_some() {
            return None;
        }
        let how = match (status.code(), status.signal()) {
            (Some(0), _) => return None,
            (Some(c), _) => format!("exited with status {c}"),
            (None, Some(sig)) => match Signal::try_from(sig) {
                Ok(s) if CRASH_SIGNALS.contains(&s) => format!("killed by {}", s.as_str()),
                // SIGKILL or SIGTERM from outside: a death the report already names.
                _ => return None,
            },
            (None, None) => return None,
        };
        Some(ProcessFailure {
            role,
            at_startup: !lockstep_started || self.end.exited_at_tick == Some(0),
            tick: self.end.exited_at_tick,
            error: last_error_line(&self.log)
                .unwrap_or_else(|| format!("{how}, no error line in {}", self.log.display())),
            status: how,
        })
    }

    /// Notes an exit that happened while the world was at `tick`.
    fn poll(&mut self, tick: u64) {
        if self.running() {
            if let Ok(Some(s)) = self.child.try_wait() {
                info!(process = %self.name, status = %s, tick, "process exited");
                self.end.status = Some(s);
                self.end.exited_at_tick = Some(tick);
            }
        }
    }
}

/// Starts `path` with `args` on host `host` (`None`: here), its stderr appended to
/// `<logs>/<name>.log`.
fn spawn_at(
    spec: &SwarmSpec,
    logs: &Path,
    name: &str,
    path: &Path,
    args: &[String],
    host: Option<usize>,
) -> Result<Proc, SuperviseError> {
    if !path.is_file() {
        return Err(SuperviseError::MissingBinary(path.to_path_buf()));
    }
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(logs.join(format!("{name}.log")))
        .map_err(|source| SuperviseError::RunDir {
            path: logs.display().to_string(),
            source,
        })?;
    // Host 0 is where the supervisor runs: no nsenter needed there.
    let enter = match (&spec.hosts, host) {
        (Some(h), Some(k)) if k > 0 => Some(&h.enter[k]),
        _ => None,
    };
    let mut command = match enter {
        Some(e) => {
            let mut c = Command::new("nsenter");
            c.args(e).arg(path);
            c
        }
        None => Command::new(path),
    };
    let child = command
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(log))
        .kill_on_drop(true)
        .spawn()
        .map_err(|source| SuperviseError::Spawn {
            name: name.to_string(),
            source,
        })?;
    info!(process = name, pid = child.id(), host = ?host, "spawned");
    Ok(Proc {
        name: name.to_string(),
        child,
        end: ProcessEnd::default(),
        log: logs.join(format!("{name}.log")),
    })
}

fn spawn(
    spec: &SwarmSpec,
    logs: &Path,
    name: &str,
    binary: &str,
    args: &[String],
    host: Option<usize>,
) -> Result<Proc, SuperviseError> {
    spawn_at(spec, logs, name, &spec.bin_dir.join(binary), args, host)
}

/// Starts host `k`'s impaired link on host 0 (`swarm link`).
fn spawn_link(
    spec: &SwarmSpec,
    hosts: &HostsSpec,
    logs: &Path,
    k: usize,
    imp: crate::link::Impairment,
) -> Result<Proc, SuperviseError> {
    let args = vec![
        "link".into(),
        "--netns".into(),
        hosts.netns[k].clone(),
        "--host".into(),
        k.to_string(),
        "--delay-ms".into(),
        imp.delay.as_millis().to_string(),
        "--loss".into(),
        imp.loss.to_string(),
        "--seed".into(),
        (spec.seed.wrapping_mul(31) + k as u64).to_string(),
    ];
    spawn(spec, logs, &format!("link-{k}"), "swarm", &args, Some(0))
}

/// Where a run keeps its tunnels' certificates.
fn tls_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("tls")
}

/// Makes the run's certificate authority and host certificates (`swarm-tunnel certs`).
fn make_certs(
    tunnel: &Path,
    dir: &Path,
    hosts: usize,
    rogue: &[usize],
) -> Result<(), SuperviseError> {
    let mut c = std::process::Command::new(tunnel);
    c.args(["certs", "--out"])
        .arg(dir)
        .args(["--hosts", &hosts.to_string()]);
    if !rogue.is_empty() {
        let list: Vec<String> = rogue.iter().map(|r| r.to_string()).collect();
        c.args(["--rogue", &list.join(",")]);
    }
    let out = c.output().map_err(|source| SuperviseError::Spawn {
        name: "swarm-tunnel certs".into(),
        source,
    })?;
    if !out.status.success() {
        return Err(SuperviseError::Spawn {
            name: "swarm-tunnel certs".into(),
            source: std::io::Error::other(String::from_utf8_lossy(&out.stderr).trim().to_string()),
        });
    }
    Ok(())
}

/// Simulated host `k`'s tunnel.
fn simulated_tunnel(spec: &SwarmSpec, hosts: &HostsSpec, k: usize) -> TunnelLaunch {
    let (listen, connect) = hosts.endpoints(k);
    TunnelLaunch {
        bin: hosts.tunnel_bin.clone(),
        host: format!("host-{k}"),
        listen,
        connect,
        tls_dir: hosts.tls.is_some().then(|| tls_dir(&spec.run_dir)),
        propagate_ms: hosts.propagate_ms,
        discover_ms: hosts.discover_ms,
        // Host 0 is the star's hub: the only host every other reaches, so it routes (a
        // follower's peer messages reach the followers of the other hosts through it).
        mode: if k == 0 {
            ZenohMode::Router
        } else {
            ZenohMode::Client
        },
    }
}

/// Starts a tunnel on simulated host `host` (`None`: here).
fn spawn_tunnel(
    spec: &SwarmSpec,
    t: &TunnelLaunch,
    logs: &Path,
    host: Option<usize>,
) -> Result<Proc, SuperviseError> {
    let mut args = vec![
        "--instance".into(),
        spec.instance.as_str().to_string(),
        "--host".into(),
        t.host.clone(),
        "--propagate-ms".into(),
        t.propagate_ms.to_string(),
        "--discover-ms".into(),
        t.discover_ms.to_string(),
        "--mode".into(),
        t.mode.as_str().into(),
    ];
    for l in &t.listen {
        args.extend(["--listen".into(), l.clone()]);
    }
    for c in &t.connect {
        args.extend(["--connect".into(), c.clone()]);
    }
    if let Some(dir) = &t.tls_dir {
        args.extend(["--tls-dir".into(), dir.display().to_string()]);
    }
    // Its tracing lines and iceoryx2's own (the tunnel has the console logger, see
    // tunnel/Cargo.toml) both go to stderr: one log file, `tunnel-<host>.log`.
    spawn_at(
        spec,
        logs,
        &format!("tunnel-{}", t.host),
        &t.bin,
        &args,
        host,
    )
}

async fn recv(s: &mut Option<tokio::signal::unix::Signal>) {
    match s.as_mut() {
        Some(s) => {
            s.recv().await;
        }
        None => std::future::pending().await,
    }
}

/// Where follower `k` of a run writes its exit summary (`follower::agent::FollowerSummary`).
pub fn follower_summary_path(run_dir: &Path, k: usize) -> PathBuf {
    run_dir.join("followers").join(format!("follower-{k}.json"))
}

/// Where a run's effective configuration is written: the one file its processes read.
pub fn config_path(run_dir: &Path) -> PathBuf {
    run_dir.join("config.toml")
}

/// Runs the swarm to the end of its episode.
pub async fn run(spec: &SwarmSpec) -> Result<SwarmOutcome, SuperviseError> {
    let runs_world = spec.part.as_ref().is_none_or(|p| p.world);
    let local_ids: Vec<usize> = match &spec.part {
        Some(p) => p.followers.clone(),
        None => (0..spec.followers).collect(),
    };
    crate::preflight::check(&spec.config, spec.leader && runs_world, &local_ids)?;
    if let Some(line) = &spec.announce {
        println!("{line}");
    }
    let logs = spec.run_dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(|source| SuperviseError::RunDir {
        path: logs.display().to_string(),
        source,
    })?;
    // Every process reads this one file, so none can see another configuration.
    let config_file = config_path(&spec.run_dir);
    let config_text = format!(
        "# Written by the launcher; every process of this run read this file.\n{}",
        spec.config.show()
    );
    std::fs::write(&config_file, config_text).map_err(|source| SuperviseError::RunDir {
        path: config_file.display().to_string(),
        source,
    })?;
    let record_path = spec.run_dir.join("trajectory.bin");
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend([
            "--config".into(),
            config_file.display().to_string(),
            "--instance".into(),
            spec.instance.as_str().into(),
            "--log-dir".into(),
            logs.display().to_string(),
        ]);
        v
    };
    let stop = Arc::new(AtomicBool::new(false));
    // However this ends, an early error return included, the monitor stops: the runtime's
    // shutdown waits for its blocking thread (a tunnel that kept failing once hung the
    // launcher there, its processes dead).
    let _stop_monitor = StopOnDrop(Arc::clone(&stop));
    let (mut progress, monitor) = monitor::spawn(
        spec.instance.clone(),
        world::formation::Shape::of(&spec.config.formation),
        Arc::clone(&stop),
    );

    let mut world_args = common(&["run"]);
    world_args.extend([
        "--followers".into(),
        spec.followers.to_string(),
        "--seed".into(),
        spec.seed.to_string(),
        "--record".into(),
        record_path.display().to_string(),
    ]);
    if let Some(t) = spec.max_ticks {
        world_args.extend(["--max-ticks".into(), t.to_string()]);
    }
    // Tunnels first: a tunnel discovers services every `discover_ms`, and a frame sent
    // before the far side's tunnel has opened its service is lost.
    let mut tunnels = Vec::new();
    if let Some(rogue) = spec.hosts.as_ref().and_then(|h| h.tls.as_ref()) {
        let h = spec.hosts.as_ref().expect("tls implies hosts");
        make_certs(&h.tunnel_bin, &tls_dir(&spec.run_dir), h.enter.len(), rogue)?;
    }
    // (launch, simulated host) of every tunnel this launcher runs; the index is the
    // simulated host's.
    let tunnel_launches: Vec<(TunnelLaunch, Option<usize>)> = match (&spec.hosts, &spec.part) {
        (Some(h), _) => (0..h.enter.len())
            .map(|k| (simulated_tunnel(spec, h, k), Some(k)))
            .collect(),
        (None, Some(part)) => vec![(part.tunnel.clone(), None)],
        (None, None) => Vec::new(),
    };
    // The links first: a tunnel that finds no route retries only after a while.
    let mut links = Vec::new();
    if let Some(h) = &spec.hosts {
        if let (Some(imp), crate::link::LinkKind::Netem) = (h.link, h.link_kind) {
            for k in 1..h.enter.len() {
                crate::link::apply_netem(
                    &h.netns[0],
                    &crate::hosts::HostSet::hub_device(k),
                    &h.netns[k],
                    "eth0",
                    k,
                    imp,
                )
                .map_err(|source| SuperviseError::Spawn {
                    name: format!("netem on the link to host {k}"),
                    source,
                })?;
            }
            info!(
                delay_ms = imp.delay.as_millis() as u64,
                loss = imp.loss,
                "links impaired by netem"
            );
        }
        if let (Some(imp), crate::link::LinkKind::Tun) = (h.link, h.link_kind) {
            for k in 1..h.enter.len() {
                links.push(spawn_link(spec, h, &logs, k, imp)?);
            }
            // A tunnel cannot listen on an address its link has not made yet.
            const LINK_UP: Duration = Duration::from_secs(10);
            let since = std::time::Instant::now();
            for (i, l) in links.iter_mut().enumerate() {
                let k = i + 1;
                while !crate::link::far_end_is_up(&h.netns[k], k) {
                    let exited = l.child.try_wait().ok().flatten().is_some();
                    if exited || since.elapsed() > LINK_UP {
                        return Err(SuperviseError::LinkNotUp {
                            host: k,
                            secs: LINK_UP.as_secs(),
                            log: logs.join(format!("link-{k}.log")).display().to_string(),
                        });
                    }
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            }
        }
    }
    for (t, host) in &tunnel_launches {
        tunnels.push(spawn_tunnel(spec, t, &logs, *host)?);
    }
    let mut tunnels = Tunnels::new(tunnels, tunnel_launches);
    // The recorder before the world, so that it sees tick 0; beside the world, whose host
    // has the run directory's logs.
    let mut recorder = if spec.record && runs_world {
        let mut a = common(&[]);
        a.extend(["--run-dir".into(), spec.run_dir.display().to_string()]);
        Some(spawn(spec, &logs, "recorder", "recorder", &a, Some(0))?)
    } else {
        None
    };
    let mut world = if runs_world {
        Some(spawn(spec, &logs, "world", "world", &world_args, Some(0))?)
    } else {
        None
    };
    let mut leader = if spec.leader && runs_world {
        Some(spawn(
            spec,
            &logs,
            "leader",
            "leader",
            &common(&[]),
            Some(0),
        )?)
    } else {
        None
    };
    let summaries = spec.run_dir.join("followers");
    std::fs::create_dir_all(&summaries).map_err(|source| SuperviseError::RunDir {
        path: summaries.display().to_string(),
        source,
    })?;
    // A restarted follower does not repeat the first one's planned panic.
    let follower_args = |k: usize, first: bool| -> Vec<String> {
        let mut a = common(&[]);
        a.extend([
            "--id".into(),
            k.to_string(),
            "--summary-json".into(),
            follower_summary_path(&spec.run_dir, k)
                .display()
                .to_string(),
        ]);
        if let Some(p) = spec.panic.filter(|p| p.id == k && first) {
            a.extend(["--fault-panic-at-tick".into(), p.tick.to_string()]);
        }
        a
    };
    let follower_host = |k: usize| spec.hosts.as_ref().map(|h| h.host_of_follower(k));
    let mut followers = Vec::with_capacity(local_ids.len());
    for &k in &local_ids {
        followers.push(spawn(
            spec,
            &logs,
            &format!("follower-{k}"),
            "follower",
            &follower_args(k, true),
            follower_host(k),
        )?);
    }
    let mut comebacks = spec
        .config
        .launch
        .restart_dead
        .then(|| Comebacks::new(spec, local_ids.len()));
    // When the world last moved on (without the world here, its silence ends restarts).
    let (mut seen_tick, mut tick_moved) = (0u64, std::time::Instant::now());
    let world_gone_after = Duration::from_millis(2 * spec.config.lockstep.world_timeout_ms);

    // Created once, before the loop: a signal stream only sees signals sent after it exists.
    use tokio::signal::unix::{signal, SignalKind};
    let mut sigint = signal(SignalKind::interrupt()).ok();
    let mut sigterm = signal(SignalKind::terminate()).ok();
    let mut faults = Faults::default();
    let mut interrupted = false;
    let (mut failures, mut lockstep_started, mut stopped_at_startup) = (Vec::new(), false, false);
    let mut last_report = 0u64;
    let mut ticker = tokio::time::interval(Duration::from_millis(20));
    loop {
        tokio::select! {
            _ = recv(&mut sigint) => { interrupted = true; }
            _ = recv(&mut sigterm) => { interrupted = true; }
            _ = ticker.tick() => {}
        }
        if interrupted {
            warn!("interrupted: stopping every process");
            break;
        }
        let p: Progress = *progress.borrow_and_update();
        lockstep_started |= p.started && p.tick >= 1;
        faults.inject(spec, &p, &local_ids, &mut followers, &mut tunnels.procs);
        if spec.progress && p.started && p.tick >= last_report + 50 {
            last_report = p.tick - p.tick % 50;
            println!(
                "tick {:>4}: {} followers alive, formation error {:.3} m",
                p.tick, p.formation_size, p.formation_error
            );
        }
        tunnels
            .keep(spec, &logs, &p, &faults, comebacks.is_some())
            .await?;
        if let Some(w) = world.as_mut() {
            w.poll(p.tick);
        }
        for f in followers.iter_mut() {
            f.poll(p.tick);
        }
        if let Some(l) = leader.as_mut() {
            l.poll(p.tick);
        }
        note_failures(
            world.as_ref(),
            leader.as_ref(),
            &local_ids,
            &followers,
            lockstep_started,
            &mut failures,
        );
        // The world waits for every follower's first action until its start-up timeout
        // (60 s by default): a process that failed before then ends the run now.
        if !lockstep_started && !failures.is_empty() {
            let first: &ProcessFailure = &failures[0];
            warn!(process = ?first.role, error = %first.error, "a process failed during start-up: stopping the run");
            stopped_at_startup = true;
            break;
        }
        if p.tick != seen_tick {
            (seen_tick, tick_moved) = (p.tick, std::time::Instant::now());
        }
        let world_flies = !p.done
            && match &world {
                Some(w) => w.running(),
                None => tick_moved.elapsed() < world_gone_after,
            };
        if let (Some(c), true) = (comebacks.as_mut(), lockstep_started && world_flies) {
            let host_down = |k: usize| {
                follower_host(k).is_some_and(|h| faults.host_lost(h) && !tunnels.returned(h))
            };
            c.restart_due(
                spec,
                &logs,
                &p,
                &local_ids,
                &mut followers,
                &follower_args,
                host_down,
            )?;
        }
        // The episode ends with the world; on a host without it, when the followers here
        // have all exited (on the world's final state or its silence).
        let over = match &world {
            Some(w) => !w.running(),
            None => followers.iter().all(|f| !f.running()),
        };
        if over {
            break;
        }
    }

    // Shutdown: SIGTERM to whoever is left (all of them when interrupted), then reap with a
    // grace period, then SIGKILL.
    // Tunnels last: a follower's final summary still crosses while they run.
    let mut procs: Vec<&mut Proc> = world
        .as_mut()
        .into_iter()
        .chain(leader.as_mut())
        .chain(followers.iter_mut())
        .collect();
    if interrupted {
        for p in procs.iter_mut() {
            p.signal(Signal::SIGTERM, LauncherSignal::Interrupt);
        }
    }
    if stopped_at_startup {
        for p in procs.iter_mut() {
            p.signal(Signal::SIGTERM, LauncherSignal::StartupFailure);
        }
    }
    let deadline = tokio::time::Instant::now() + GRACE;
    for p in procs.iter_mut() {
        if p.running() {
            match tokio::time::timeout_at(deadline, p.child.wait()).await {
                Ok(Ok(s)) => p.end.status = Some(s),
                _ => {
                    warn!(process = %p.name, "still running after the grace period: SIGKILL");
                    p.end.signalled.get_or_insert(LauncherSignal::GraceExpired);
                    let _ = p.child.kill().await;
                    p.end.status = p.child.wait().await.ok();
                }
            }
        }
    }
    // Those that failed after the episode, in the order reaped.
    note_failures(
        world.as_ref(),
        leader.as_ref(),
        &local_ids,
        &followers,
        lockstep_started,
        &mut failures,
    );
    // The recorder after everyone else: their last log lines are in the recording.
    let recording_error = match recorder.as_mut() {
        Some(r) => stop_recorder(r).await,
        None => None,
    };
    for t in tunnels.procs.iter_mut().chain(links.iter_mut()) {
        t.signal(Signal::SIGTERM, LauncherSignal::Interrupt);
        let _ = tokio::time::timeout(GRACE, t.child.wait()).await;
        let _ = t.child.kill().await;
    }
    stop.store(true, Ordering::Relaxed);
    let monitor_rejected_states = match monitor.await {
        Ok(Ok(n)) => n,
        Ok(Err(e)) => {
            warn!(error = %e, "the run monitor failed");
            0
        }
        Err(e) => {
            warn!(error = %e, "the run monitor did not finish");
            0
        }
    };
    let elsewhere = ProcessEnd {
        elsewhere: true,
        ..Default::default()
    };
    let mut follower_ends = vec![elsewhere; spec.followers];
    for (&k, f) in local_ids.iter().zip(&followers) {
        follower_ends[k] = f.end;
    }
    Ok(SwarmOutcome {
        failures,
        lockstep_started,
        stopped_at_startup,
        world: world.map_or(elsewhere, |w| w.end),
        leader: leader.map(|l| l.end),
        followers: follower_ends,
        killed: faults.killed,
        interrupted,
        record_path,
        monitor_rejected_states,
        host_killed: faults.host_killed,
        tunnel_restarts: tunnels.restarts,
        host_returns: tunnels.host_returns,
        restarts: comebacks
            .as_ref()
            .map_or_else(Vec::new, |c| c.restarted.clone()),
        earlier_ends: comebacks
            .map_or_else(|| vec![Vec::new(); spec.followers], |c| c.earlier_ends),
        recording: recorder
            .is_some()
            .then(|| spec.run_dir.join(crate::recording::MCAP_FILE)),
        recording_error,
        placement: spec.placement(),
    })
}

/// The launcher's own faults (`SwarmSpec::kill`, `HostsSpec::kill_host`, `kill_tunnel`) and
/// what it has done of them.
#[derive(Debug, Default)]
struct Faults {
    killed: Option<KillEvent>,
    host_killed: Option<HostKillPlan>,
    host_lost_at: Option<std::time::Instant>,
    tunnel_killed: bool,
}

impl Faults {
    /// Sends every fault that is due at the world's tick `p.tick`: the follower's SIGKILL, a
    /// host's (its tunnel and followers), a tunnel's.
    fn inject(
        &mut self,
        spec: &SwarmSpec,
        p: &Progress,
        local_ids: &[usize],
        followers: &mut [Proc],
        tunnels: &mut [Proc],
    ) {
        let due = |tick: u64| p.started && p.tick >= tick;
        if let (Some(plan), None) = (spec.kill, self.killed) {
            if due(plan.tick) {
                if let Some(f) = local_ids
                    .iter()
                    .position(|&k| k == plan.id)
                    .map(|i| &mut followers[i])
                {
                    f.signal(Signal::SIGKILL, LauncherSignal::FaultInjection);
                    warn!(
                        agent = plan.id,
                        tick = p.tick,
                        "fault injection: SIGKILL sent to follower"
                    );
                    if spec.progress {
                        println!("tick {:>4}: SIGKILL follower {}", p.tick, plan.id);
                    }
                    self.killed = Some(KillEvent {
                        id: plan.id,
                        tick: p.tick,
                    });
                }
            }
        }
        let Some(h) = &spec.hosts else {
            return;
        };
        if let (Some(plan), None) = (h.kill_host, self.host_killed) {
            if due(plan.tick) {
                warn!(
                    host = plan.host,
                    tick = p.tick,
                    "fault injection: SIGKILL to every process of the host"
                );
                if spec.progress {
                    println!(
                        "tick {:>4}: SIGKILL host {} (its tunnel and followers)",
                        p.tick, plan.host
                    );
                }
                if let Some(t) = tunnels.get_mut(plan.host) {
                    t.signal(Signal::SIGKILL, LauncherSignal::FaultInjection);
                }
                for (&k, f) in local_ids.iter().zip(followers.iter_mut()) {
                    if h.host_of_follower(k) == plan.host {
                        f.signal(Signal::SIGKILL, LauncherSignal::FaultInjection);
                    }
                }
                self.host_killed = Some(HostKillPlan {
                    tick: p.tick,
                    host: plan.host,
                });
                self.host_lost_at = Some(std::time::Instant::now());
            }
        }
        if let (Some(plan), false) = (h.kill_tunnel, self.tunnel_killed) {
            if due(plan.tick) {
                warn!(
                    host = plan.host,
                    tick = p.tick,
                    "fault injection: SIGKILL to the host's tunnel"
                );
                if spec.progress {
                    println!("tick {:>4}: SIGKILL host {}'s tunnel", p.tick, plan.host);
                }
                if let Some(t) = tunnels.get_mut(plan.host) {
                    t.signal(Signal::SIGKILL, LauncherSignal::FaultInjection);
                }
                self.tunnel_killed = true;
            }
        }
    }

    /// Whether host `h` was lost to the fault injection.
    fn host_lost(&self, h: usize) -> bool {
        self.host_killed.is_some_and(|d| d.host == h)
    }
}

/// Every tunnel this launcher runs (the index is the simulated host's), restarted when it
/// exits, given up after three exits right after their starts; a lost host's tunnel comes
/// back only when followers do (`launch.restart_dead`), a restart delay after the loss.
struct Tunnels {
    procs: Vec<Proc>,
    launches: Vec<(TunnelLaunch, Option<usize>)>,
    started: Vec<std::time::Instant>,
    quick_exits: Vec<u32>,
    restarts: Vec<HostKillPlan>,
    host_returns: Vec<HostKillPlan>,
}

impl Tunnels {
    fn new(procs: Vec<Proc>, launches: Vec<(TunnelLaunch, Option<usize>)>) -> Self {
        let n = procs.len();
        Self {
            procs,
            launches,
            started: vec![std::time::Instant::now(); n],
            quick_exits: vec![0; n],
            restarts: Vec::new(),
            host_returns: Vec::new(),
        }
    }

    /// Whether lost host `h` has returned.
    fn returned(&self, h: usize) -> bool {
        self.host_returns.iter().any(|r| r.host == h)
    }

    /// Notes exits at `p.tick` and restarts what is due.
    async fn keep(
        &mut self,
        spec: &SwarmSpec,
        logs: &Path,
        p: &Progress,
        faults: &Faults,
        hosts_return: bool,
    ) -> Result<(), SuperviseError> {
        let delay = Duration::from_millis(spec.config.launch.restart_delay_ms);
        for k in 0..self.procs.len() {
            let t = &mut self.procs[k];
            t.poll(p.tick);
            if t.running() {
                continue;
            }
            let (launch, host) = &self.launches[k];
            // Once returned, a lost host's tunnel is one like any other.
            let returning = faults.host_lost(k) && !self.host_returns.iter().any(|r| r.host == k);
            if returning
                && !(hosts_return && faults.host_lost_at.is_some_and(|at| at.elapsed() >= delay))
            {
                continue;
            }
            // Reaped: wait on it so the restart below does not leave a zombie.
            let _ = t.child.wait().await;
            let done = if returning {
                warn!(host = %launch.host, tick = p.tick, "the lost host returns: restarting its tunnel");
                if spec.progress {
                    println!(
                        "tick {:>4}: {} returns (tunnel restarted)",
                        p.tick, launch.host
                    );
                }
                &mut self.host_returns
            } else {
                // A tunnel that cannot start (bad endpoint, certificate, configuration)
                // would be restarted for ever: the third exit in a row within its first
                // seconds ends the run.
                if self.started[k].elapsed() < TUNNEL_QUICK_EXIT {
                    self.quick_exits[k] += 1;
                } else {
                    self.quick_exits[k] = 0;
                }
                if self.quick_exits[k] >= 3 {
                    return Err(SuperviseError::TunnelFails {
                        host: launch.host.clone(),
                        log: logs
                            .join(format!("tunnel-{}.log", launch.host))
                            .display()
                            .to_string(),
                    });
                }
                warn!(host = %launch.host, tick = p.tick, status = ?t.end.status, "tunnel exited: restarting it");
                if spec.progress {
                    println!(
                        "tick {:>4}: {}'s tunnel exited, restarted",
                        p.tick, launch.host
                    );
                }
                &mut self.restarts
            };
            *t = spawn_tunnel(spec, launch, logs, *host)?;
            self.started[k] = std::time::Instant::now();
            done.push(HostKillPlan {
                tick: p.tick,
                host: k,
            });
        }
        Ok(())
    }
}

/// Followers that come back (`launch.restart_dead`): when each is due
/// ([`crate::restart::Restarts`]), every restart, and how each replaced process ended.
struct Comebacks {
    rule: crate::restart::Restarts,
    restarted: Vec<crate::restart::FollowerRestart>,
    /// By follower id.
    earlier_ends: Vec<Vec<ProcessEnd>>,
}

impl Comebacks {
    fn new(spec: &SwarmSpec, local_followers: usize) -> Self {
        Self {
            rule: crate::restart::Restarts::new(
                local_followers,
                Duration::from_millis(spec.config.launch.restart_delay_ms),
                std::time::Instant::now(),
            ),
            restarted: Vec::new(),
            earlier_ends: vec![Vec::new(); spec.followers],
        }
    }

    /// Starts again every follower whose process ended abnormally and whose restart is due
    /// (one that finished its episode exits 0; a lost host's followers wait for their host,
    /// `host_down`), with `args_of(k, false)`.
    #[allow(clippy::too_many_arguments)]
    fn restart_due(
        &mut self,
        spec: &SwarmSpec,
        logs: &Path,
        p: &Progress,
        local_ids: &[usize],
        followers: &mut [Proc],
        args_of: &dyn Fn(usize, bool) -> Vec<String>,
        host_down: impl Fn(usize) -> bool,
    ) -> Result<(), SuperviseError> {
        use crate::restart::Next;
        for (i, f) in followers.iter_mut().enumerate() {
            let k = local_ids[i];
            if f.running() || f.end.success() {
                continue;
            }
            // (Asked even while the host is down: the delay runs from the exit.) A new
            // process for an id the world still counts alive would find itself flying and
            // be refused as another process than the bound one: it starts only once the
            // world has declared the old one dead (across hosts a death takes 1 s of missed
            // deadlines; on one host a node that iceoryx2 has not yet seen die takes as
            // long).
            let world_counts_it_alive = p.alive & (1u64 << k) != 0;
            match self.rule.next(i, std::time::Instant::now()) {
                _ if host_down(k) || world_counts_it_alive => continue,
                Next::Wait | Next::Down => continue,
                Next::GiveUp => {
                    warn!(
                        agent = k,
                        "follower ends right after every start: not restarting it again"
                    );
                    if spec.progress {
                        println!(
                            "tick {:>4}: follower {k} ends at every start, left down",
                            p.tick
                        );
                    }
                    continue;
                }
                Next::Restart => {}
            }
            let previous = crate::report::describe_end(&f.end, &format!("follower-{k}"));
            self.earlier_ends[k].push(f.end);
            let host = spec.hosts.as_ref().map(|h| h.host_of_follower(k));
            *f = spawn(
                spec,
                logs,
                &format!("follower-{k}"),
                "follower",
                &args_of(k, false),
                host,
            )?;
            self.rule.restarted(i, std::time::Instant::now());
            warn!(agent = k, tick = p.tick, %previous, "follower restarted");
            if spec.progress {
                println!("tick {:>4}: follower {k} restarted", p.tick);
            }
            self.restarted.push(crate::restart::FollowerRestart {
                id: k,
                tick: p.tick,
                previous,
            });
        }
        Ok(())
    }
}

/// Stops the recorder (SIGTERM: it finishes `run.mcap`), SIGKILL after the grace period;
/// its error line if it failed.
async fn stop_recorder(r: &mut Proc) -> Option<String> {
    r.poll(0);
    let ran_to_the_end = r.running();
    r.signal(Signal::SIGTERM, LauncherSignal::Interrupt);
    let status = match tokio::time::timeout(GRACE, r.child.wait()).await {
        Ok(Ok(s)) => Some(s),
        _ => {
            warn!("the recorder did not stop within the grace period: SIGKILL");
            let _ = r.child.kill().await;
            r.child.wait().await.ok()
        }
    };
    let ok = status.is_some_and(|s| s.success());
    if ok {
        return None;
    }
    let why = last_error_line(&r.log).unwrap_or_else(|| {
        format!(
            "the recorder {} ({})",
            if ran_to_the_end {
                "failed to stop"
            } else {
                "ended during the run"
            },
            r.log.display()
        )
    });
    warn!(error = %why, "the recording failed");
    Some(why)
}

/// Appends the failure of every process that has ended and is not yet listed.
fn note_failures(
    world: Option<&Proc>,
    leader: Option<&Proc>,
    follower_ids: &[usize],
    followers: &[Proc],
    lockstep_started: bool,
    failures: &mut Vec<ProcessFailure>,
) {
    let procs = world
        .map(|w| (Role::World, w))
        .into_iter()
        .chain(leader.map(|l| (Role::Leader, l)))
        .chain(
            follower_ids
                .iter()
                .zip(followers)
                .map(|(&k, f)| (Role::Follower(k), f)),
        );
    for (role, proc) in procs {
        if failures.iter().any(|f| f.role == role) {
            continue;
        }
        if let Some(f) = proc.failure(role, lockstep_started) {
            failures.push(f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_error_line_of_a_log_is_its_final_word() {
        let dir = std::env::temp_dir().join(format!("supervisor-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("follower-0.log");
        std::fs::write(
            &log,
            "2026-01-01T00:00:00Z ERROR follower failed error=first\n\
             error: an earlier error\n\
             thread 'main' panicked at follower/src/agent.rs:9:5:\n\
             boom\n\
             error: panicked at follower/src/agent.rs:9: boom\n\
             note: run with `RUST_BACKTRACE=1`\n",
        )
        .unwrap();
        assert_eq!(
            last_error_line(&log).as_deref(),
            Some("panicked at follower/src/agent.rs:9: boom")
        );
        std::fs::write(&log, "2026-01-01T00:00:00Z INFO up\n").unwrap();
        assert_eq!(last_error_line(&log), None);
        assert_eq!(last_error_line(&dir.join("absent.log")), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
