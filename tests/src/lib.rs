//! Harness for the end-to-end tests: starts the real binaries (built by
//! `cargo build --workspace --bins`) as separate processes in a swarm instance of their own,
//! watches the world state over iceoryx2, injects faults, and cleans up on drop.
//!
//! Layout: this file is the harness ([`Swarm`] starts world, leader and followers with a
//! config of the test's own, [`run_launcher`] runs the `swarm` binary, [`serial`] keeps the
//! tests one at a time, [`config_with`] writes an edited config); `tests/e2e.rs` holds the
//! tests themselves.
//!
//! Invariant: the tests observe the processes only as a user could (iceoryx2 services, exit
//! statuses, the files a run leaves); they never link the processes' loops in-process.

use ipc_types::{Instance, SwarmConfig, SwarmNode, WorldState};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

/// Runs end-to-end tests one at a time: they share two cores and real deadlines.
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The directory of the workspace binaries (next to `deps/` of this test executable).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>/deps/<test>")
        .to_path_buf();
    for b in ["world", "leader", "follower", "recorder", "swarm"] {
        assert!(
            dir.join(b).is_file(),
            "{} is missing: run `cargo build --workspace --bins` before the tests",
            dir.join(b).display()
        );
    }
    dir
}

/// The workspace root (for `config/default.toml`).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ is inside the workspace")
        .to_path_buf()
}

/// A fresh scratch directory under the target directory.
pub fn scratch(tag: &str) -> PathBuf {
    let d = bin_dir()
        .join("e2e-scratch")
        .join(format!("{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// A unique instance name for this test process.
pub fn instance(tag: &str) -> String {
    format!("e2e-{tag}-{}", std::process::id())
}

/// Writes the default config with `edits` (`(old, new)` text replacements) applied.
pub fn config_with(dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(workspace_root().join("config/default.toml"))
        .expect("config/default.toml");
    for (old, new) in edits {
        assert!(text.contains(old), "config has no {old:?}");
        text = text.replace(old, new);
    }
    SwarmConfig::from_toml_str(&text, "test config").expect("edited config is valid");
    let p = dir.join("config.toml");
    std::fs::write(&p, text).expect("write config");
    p
}

/// A swarm started process by process.
pub struct Swarm {
    /// Instance name.
    pub instance: String,
    /// Scratch directory (logs, record).
    pub dir: PathBuf,
    /// The world.
    pub world: Option<Child>,
    /// The leader.
    pub leader: Option<Child>,
    /// The followers.
    pub followers: Vec<Option<Child>>,
    // Declared before `monitor` so it drops first.
    inbox: Option<ipc_types::services::Inbox<WorldState>>,
    monitor: Option<SwarmNode>,
}

/// A command for one of the workspace's binaries, run from the workspace root (where the
/// configuration's relative model paths point).
pub fn command(bin: &str) -> Command {
    let mut c = Command::new(bin_dir().join(bin));
    c.current_dir(workspace_root());
    c
}

fn spawn(bin: &str, args: &[String], log: &Path) -> Child {
    let err = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .expect("log file");
    command(bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(err))
        .spawn()
        .unwrap_or_else(|e| panic!("spawning {bin}: {e}"))
}

impl Swarm {
    /// Starts world, leader (optional) and `n` followers with `config`, follower 0
    /// `ahead` before the others (zero, or a start-up race made wide).
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        instance: &str,
        dir: &Path,
        config: &Path,
        n: usize,
        seed: u64,
        max_ticks: u64,
        leader: bool,
        ahead: Duration,
    ) -> Self {
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).unwrap();
        let common = |extra: Vec<String>| -> Vec<String> {
            let mut v = extra;
            v.extend(
                [
                    "--config",
                    config.to_str().unwrap(),
                    "--instance",
                    instance,
                    "--log-dir",
                    logs.to_str().unwrap(),
                ]
                .map(String::from),
            );
            v
        };
        let inst = Instance::new(instance).expect("instance name");
        let monitor = SwarmNode::create(&inst, "monitor").expect("monitor node");
        let inbox = monitor.world_state_inbox().expect("monitor inbox");
        let world = spawn(
            "world",
            &common(
                [
                    "run".to_string(),
                    "--followers".into(),
                    n.to_string(),
                    "--seed".into(),
                    seed.to_string(),
                    "--max-ticks".into(),
                    max_ticks.to_string(),
                    "--record".into(),
                    dir.join("trajectory.bin").display().to_string(),
                ]
                .to_vec(),
            ),
            &logs.join("world.log"),
        );
        let leader = leader.then(|| spawn("leader", &common(vec![]), &logs.join("leader.log")));
        let followers = (0..n)
            .map(|k| {
                if k == 1 {
                    std::thread::sleep(ahead);
                }
                Some(spawn(
                    "follower",
                    &common(vec!["--id".into(), k.to_string()]),
                    &logs.join(format!("follower-{k}.log")),
                ))
            })
            .collect();
        Self {
            instance: instance.to_string(),
            dir: dir.to_path_buf(),
            world: Some(world),
            leader,
            followers,
            inbox: Some(inbox),
            monitor: Some(monitor),
        }
    }

    /// Waits until the world publishes a state of at least `tick`; returns it.
    pub fn wait_tick(&self, tick: u64, timeout: Duration) -> WorldState {
        let t0 = Instant::now();
        loop {
            let inbox = self.inbox.as_ref().expect("monitor present");
            inbox.wait(Duration::from_millis(20)).expect("wait");
            if let Some(s) = inbox.drain().expect("drain").into_iter().last() {
                if s.tick >= tick {
                    return s;
                }
            }
            assert!(
                t0.elapsed() < timeout,
                "world did not reach tick {tick} within {timeout:?}"
            );
        }
    }

    /// The monitor node (for listing nodes).
    pub fn monitor(&self) -> &SwarmNode {
        self.monitor.as_ref().expect("monitor present")
    }

    /// SIGKILLs every process and leaks the test's own monitor node, so that nothing cleans
    /// up gracefully: the state a machine is in after `kill -9` of a whole swarm.
    pub fn abandon(mut self) {
        std::mem::forget(self.inbox.take());
        std::mem::forget(self.monitor.take());
        // Drop SIGKILLs and reaps the children.
    }

    /// SIGKILLs a child.
    pub fn sigkill(child: &mut Option<Child>) {
        if let Some(c) = child.as_mut() {
            let _ = kill(Pid::from_raw(c.id() as i32), Signal::SIGKILL);
            let _ = c.wait();
        }
    }

    /// Waits for a child to exit.
    pub fn wait(child: &mut Option<Child>, timeout: Duration) -> Option<ExitStatus> {
        let c = child.as_mut()?;
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Ok(Some(s)) = c.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    /// Waits for every process to exit; returns (world, leader, followers) statuses.
    pub fn wait_all(
        &mut self,
        timeout: Duration,
    ) -> (
        Option<ExitStatus>,
        Option<ExitStatus>,
        Vec<Option<ExitStatus>>,
    ) {
        let w = Self::wait(&mut self.world, timeout);
        let l = Self::wait(&mut self.leader, Duration::from_secs(3));
        let f = self
            .followers
            .iter_mut()
            .map(|c| Self::wait(c, Duration::from_secs(3)))
            .collect();
        (w, l, f)
    }

    /// A process's log.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join("logs").join(format!("{name}.log")))
            .unwrap_or_default()
    }

    /// The world's record.
    pub fn record(&self) -> world::RunRecord {
        world::RunRecord::load(&self.dir.join("trajectory.bin")).expect("world record")
    }
}

impl Drop for Swarm {
    fn drop(&mut self) {
        let all = std::iter::once(&mut self.world)
            .chain(std::iter::once(&mut self.leader))
            .chain(self.followers.iter_mut());
        for c in all {
            Self::sigkill(c);
        }
    }
}

/// Runs the `swarm` launcher to completion; returns its exit status and stdout.
pub fn run_launcher(args: &[&str]) -> (ExitStatus, String) {
    let out = Command::new(bin_dir().join("swarm"))
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args(args)
        .current_dir(workspace_root())
        .stdin(Stdio::null())
        .output()
        .expect("run swarm");
    (
        out.status,
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr),
    )
}

/// The pid of follower `id` of `instance` (a `follower` binary with `--id <id>` and
/// `--instance <instance>` on its command line).
pub fn follower_pid(instance: &str, id: usize) -> Option<u32> {
    let id = id.to_string();
    processes_with_arg(instance).into_iter().find(|pid| {
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            return false;
        };
        let args: Vec<&[u8]> = cmd.split(|b| *b == 0).collect();
        args.first().is_some_and(|a| a.ends_with(b"/follower"))
            && args
                .windows(2)
                .any(|w| w[0] == b"--id" && w[1] == id.as_bytes())
    })
}

/// Pids of processes whose command line contains `needle` as one argument.
pub fn processes_with_arg(needle: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return pids;
    };
    for entry in dir.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) {
            if cmd.split(|b| *b == 0).any(|a| a == needle.as_bytes()) {
                pids.push(pid);
            }
        }
    }
    pids
}

/// Skips the calling test because `why` (what the machine lacks), or fails it under CI.
///
/// On a developer's machine the test returns without running and says so; with
/// `SBC_SKIP_LOG` set (`launch/test.sh` sets it) the skip is also appended there, one line
/// per test, so the run's summary lists every test that did not run. Under CI (`CI=true`,
/// which `.ci/run` sets) a skip panics instead: there every test is meant to run, and a
/// test that passes without testing would hide exactly what it guards.
pub fn skip_unless_ci(why: &str) {
    let test = std::thread::current()
        .name()
        .unwrap_or("<unnamed test>")
        .to_string();
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!("{test}: cannot run under CI: {why}");
    }
    eprintln!("skipped: {test}: {why}");
    if let Some(log) = std::env::var_os("SBC_SKIP_LOG") {
        use std::io::Write;
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
        {
            let _ = writeln!(f, "{test}: {why}");
        }
    }
}

/// The value of `field=` in a tracing line (quoted strings unquoted).
pub fn log_field<'a>(line: &'a str, field: &str) -> Option<&'a str> {
    let rest = &line[line.find(&format!(" {field}="))? + field.len() + 2..];
    match rest.strip_prefix('"') {
        Some(quoted) => quoted.split('"').next(),
        None => rest.split_whitespace().next(),
    }
}

/// What a MASIA follower's exit summary says of its peer link.
pub struct PeerCounts {
    /// The summary line itself (for messages).
    pub line: String,
    /// Ticks it answered.
    pub ticks: u64,
    /// Messages used, per sender id.
    pub used: Vec<u64>,
    /// Messages refused.
    pub rejected: u64,
    /// Live peers' messages it went without.
    pub missed: u64,
}

/// Follower `id`'s exit summary in `run_dir/logs/follower-<id>.log`, read as its peer
/// link's counts (panics naming the follower if it left none).
pub fn peer_counts(run_dir: &Path, id: usize) -> PeerCounts {
    let path = run_dir.join(format!("logs/follower-{id}.log"));
    let log = std::fs::read_to_string(&path).unwrap_or_default();
    let line = log
        .lines()
        .find(|l| l.contains("follower summary"))
        .unwrap_or_else(|| panic!("follower {id} did not exit cleanly:\n{log}"))
        .to_string();
    let field = |f: &str| {
        log_field(&line, f)
            .unwrap_or_else(|| panic!("no {f} in {line}"))
            .to_string()
    };
    let number = |f: &str| -> u64 { field(f).parse().unwrap() };
    PeerCounts {
        ticks: number("ticks"),
        used: field("peer_messages_used")
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect(),
        rejected: number("rejected_peer_messages"),
        missed: number("peer_messages_missed"),
        line,
    }
}
