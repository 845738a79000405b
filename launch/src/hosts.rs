//! Simulated hosts on one machine (issue 19): each host is a Linux network namespace and a
//! mount namespace with private `/dev/shm` and `/tmp/iceoryx2`, so no shared memory crosses
//! between hosts and only the zenoh tunnels (`swarm-tunnel`, one per host) connect them.
//!
//! Network: a star around host 0 (world and leader); host k >= 1 is joined to it by a veth
//! pair, `10.77.k.1` on host 0's side and `10.77.k.2` on host k's. No interface is in the
//! machine's own namespace, so no traffic leaves the namespaces made here.
//!
//! Each host's mount namespace is held by one sleeping process inside it (and inside the
//! host's network namespace); processes are started on a host by `nsenter` through that
//! holder. The named network namespaces are all created before any mount namespace, so each
//! host's copy of `/run/netns` shows every host. Everything is removed when the set is
//! dropped; a set a SIGKILLed launcher left behind is removed by the next [`HostSet::create`]
//! with the same prefix (every process inside is killed first: they keep the namespaces).
//!
//! The commands (`ip`, `unshare`, `nsenter`, `mount`) are iproute2's and util-linux's own:
//! what a user would type, and nothing a crate does better.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Why the hosts could not be made.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// Not root.
    #[error(
        "--hosts needs root: creating network and mount namespaces takes CAP_SYS_ADMIN and \
         CAP_NET_ADMIN (run as root, e.g. with sudo)"
    )]
    NotRoot,
    /// A tool is missing.
    #[error("--hosts needs `{0}` ({1})")]
    MissingTool(&'static str, &'static str),
    /// A command failed.
    #[error("{what}: `{command}` failed: {detail}")]
    Command {
        what: String,
        command: String,
        detail: String,
    },
    /// Bad prefix or count.
    #[error("{0}")]
    Invalid(String),
    /// Entering host 0 failed.
    #[error("entering host 0's namespaces: {0}")]
    Enter(String),
}

/// The zenoh port every tunnel listens on.
pub const TUNNEL_PORT: u16 = 7447;

/// A set of simulated hosts.
#[derive(Debug)]
pub struct HostSet {
    prefix: String,
    holders: Vec<u32>,
}

pub(crate) fn run(what: &str, program: &str, args: &[&str]) -> Result<String, HostError> {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| HostError::Command {
            what: what.to_string(),
            command: format!("{program} {}", args.join(" ")),
            detail: e.to_string(),
        })?;
    if !out.status.success() {
        return Err(HostError::Command {
            what: what.to_string(),
            command: format!("{program} {}", args.join(" ")),
            detail: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn have(tool: &str) -> bool {
    Command::new(tool)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

impl HostSet {
    /// The network namespace name of host `k`.
    pub fn netns(&self, k: usize) -> String {
        format!("{}-{k}", self.prefix)
    }

    /// Hosts in the set.
    pub fn len(&self) -> usize {
        self.holders.len()
    }

    /// Whether the set is empty (never, once created).
    pub fn is_empty(&self) -> bool {
        self.holders.is_empty()
    }

    /// Host 0's end of the veth to host k (host k's end is `eth0`).
    pub fn hub_device(k: usize) -> String {
        format!("sbc{k}")
    }

    /// Host k's address as the other hosts reach it (host 0: as host `from` reaches it).
    pub fn address(k: usize, from: usize) -> String {
        if k == 0 {
            format!("10.77.{from}.1")
        } else {
            format!("10.77.{k}.2")
        }
    }

    /// Makes `count` hosts named `<prefix>-0 ..`, removing first whatever an earlier run
    /// with the same prefix left.
    pub fn create(prefix: &str, count: usize) -> Result<Self, HostError> {
        let valid = !prefix.is_empty()
            && prefix.len() <= 10
            && prefix.starts_with(|c: char| c.is_ascii_lowercase())
            && prefix
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-');
        if !valid {
            return Err(HostError::Invalid(format!(
                "host prefix {prefix:?}: 1-10 of a-z, 0-9, '-', starting with a letter"
            )));
        }
        if !(2..=16).contains(&count) {
            return Err(HostError::Invalid(format!("--hosts {count}: 2..16")));
        }
        if !nix::unistd::geteuid().is_root() {
            return Err(HostError::NotRoot);
        }
        for (tool, from) in [
            ("ip", "iproute2"),
            ("unshare", "util-linux"),
            ("nsenter", "util-linux"),
        ] {
            if !have(tool) {
                return Err(HostError::MissingTool(tool, from));
            }
        }
        remove_leftovers(prefix);
        let mut set = Self {
            prefix: prefix.to_string(),
            holders: Vec::new(),
        };
        for k in 0..count {
            let ns = set.netns(k);
            run(&format!("creating host {k}"), "ip", &["netns", "add", &ns])?;
            run("lo up", "ip", &["-n", &ns, "link", "set", "lo", "up"])?;
        }
        let hub = set.netns(0);
        for k in 1..count {
            let (ns, link) = (set.netns(k), Self::hub_device(k));
            let what = format!("linking host {k} to host 0");
            run(
                &what,
                "ip",
                &[
                    "link", "add", &link, "netns", &hub, "type", "veth", "peer", "name", "eth0",
                    "netns", &ns,
                ],
            )?;
            let hub_addr = format!("{}/24", Self::address(0, k));
            let addr = format!("{}/24", Self::address(k, 0));
            run(
                &what,
                "ip",
                &["-n", &hub, "addr", "add", &hub_addr, "dev", &link],
            )?;
            run(&what, "ip", &["-n", &hub, "link", "set", &link, "up"])?;
            run(
                &what,
                "ip",
                &["-n", &ns, "addr", "add", &addr, "dev", "eth0"],
            )?;
            run(&what, "ip", &["-n", &ns, "link", "set", "eth0", "up"])?;
            // Each end's route to the other: a clean link until netem says otherwise.
            let (near, far) = (Self::address(0, k), Self::address(k, 0));
            set_link_route(Some(&hub), &link, &far, &near, 0.0, &[])?;
            set_link_route(Some(&ns), "eth0", &near, &far, 0.0, &[])?;
        }
        for k in 0..count {
            let ns = set.netns(k);
            // `ip netns exec` and `unshare` exec in turn: the pid started is the holder's.
            let child = Command::new("ip")
                .args([
                    "netns",
                    "exec",
                    &ns,
                    "unshare",
                    "--mount",
                    "--propagation",
                    "private",
                ])
                .args([
                    "sh",
                    "-c",
                    "mount -t tmpfs -o mode=1777 sbc-shm /dev/shm && mkdir -p /tmp/iceoryx2 \
                     && mount -t tmpfs -o mode=1777 sbc-iox /tmp/iceoryx2 && exec sleep infinity",
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .map_err(|e| HostError::Command {
                    what: format!("host {k}'s mount namespace"),
                    command: "ip netns exec ... unshare --mount".into(),
                    detail: e.to_string(),
                })?;
            set.holders.push(child.id());
            // The holder is reaped with the namespace (remove kills it); the handle is not
            // needed.
            std::mem::forget(child);
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        for (k, pid) in set.holders.iter().enumerate() {
            let mounts = PathBuf::from(format!("/proc/{pid}/mounts"));
            while !std::fs::read_to_string(&mounts).is_ok_and(|m| m.contains("sbc-iox")) {
                if Instant::now() > deadline {
                    return Err(HostError::Command {
                        what: format!("host {k}'s private /dev/shm and /tmp/iceoryx2"),
                        command: "mount -t tmpfs".into(),
                        detail: "not mounted within 5 s".into(),
                    });
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(set)
    }

    /// `nsenter` arguments that run a program on host `k` in working directory `cwd` (a
    /// process entering a mount namespace starts at its root).
    pub fn enter_args(&self, k: usize, cwd: &Path) -> Vec<String> {
        vec![
            "--target".into(),
            self.holders[k].to_string(),
            "--net".into(),
            "--mount".into(),
            format!("--wd={}", cwd.display()),
            "--".into(),
        ]
    }

    /// Moves this process into host 0's network and mount namespaces, keeping its working
    /// directory. Only a single-threaded process may change its mount namespace: call it
    /// before any thread is started.
    pub fn enter_host0(&self) -> Result<(), HostError> {
        use nix::sched::{setns, CloneFlags};
        let cwd = std::env::current_dir().map_err(|e| HostError::Enter(e.to_string()))?;
        let pid = self.holders[0];
        for (ns, flag) in [
            ("net", CloneFlags::CLONE_NEWNET),
            ("mnt", CloneFlags::CLONE_NEWNS),
        ] {
            let path = format!("/proc/{pid}/ns/{ns}");
            let file =
                std::fs::File::open(&path).map_err(|e| HostError::Enter(format!("{path}: {e}")))?;
            setns(&file, flag).map_err(|e| HostError::Enter(format!("setns {path}: {e}")))?;
        }
        // A new mount namespace starts at its root.
        std::env::set_current_dir(&cwd)
            .map_err(|e| HostError::Enter(format!("{}: {e}", cwd.display())))
    }

    /// Removes the hosts: every process in them (but this one), the namespaces, the links.
    /// Idempotent; dropping the set does it too.
    pub fn remove(&self) {
        remove_leftovers(&self.prefix);
    }
}

impl Drop for HostSet {
    fn drop(&mut self) {
        self.remove();
    }
}

/// Kills every process in the network namespaces `<prefix>-<k>` and deletes them.
fn remove_leftovers(prefix: &str) {
    let Ok(list) = run("listing hosts", "ip", &["netns", "list"]) else {
        return;
    };
    let ours = |name: &str| {
        name.strip_prefix(prefix)
            .and_then(|rest| rest.strip_prefix('-'))
            .is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()))
    };
    for ns in list
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|n| ours(n))
    {
        if let Ok(pids) = run("listing a host's processes", "ip", &["netns", "pids", ns]) {
            // Not this process: after `enter_host0` it is in host 0 itself.
            let me = std::process::id() as i32;
            for pid in pids
                .split_whitespace()
                .filter_map(|p| p.parse::<i32>().ok())
                .filter(|&p| p != me)
            {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid),
                    nix::sys::signal::Signal::SIGKILL,
                );
            }
        }
        let _ = run("removing a host", "ip", &["netns", "delete", ns]);
    }
}

/// The TCP congestion control on the routes between the hosts (their tunnels' zenoh
/// sessions), chosen by the link's loss, as a deployment would choose it for its link.
///
/// Loss-free: CUBIC. A new network namespace takes the machine's default, here BBR, and BBR
/// suits the swarm's clean-link traffic badly: a few kB per tick is an application-limited
/// flow, so BBR's bandwidth estimate is low and it paces each tick's burst at it (about 3 ms
/// for the 5 kB of a tick's state and broadcast over a 20 ms link), and every 10 s its
/// PROBE_RTT phase cuts the window to 4 segments for 200 ms, holding those ticks' states one
/// or two round trips. `swarm bench lockstep --hosts 3 --followers 8 --link-delay-ms 20`:
/// p99 51-55 ms with BBR, 46.6-47.8 ms with CUBIC.
///
/// Lossy: BBR. CUBIC reads every lost packet as congestion and halves its window: with 5%
/// loss and 20 ms (`--followers 4 --link-loss 0.05`, 300 ticks) CUBIC gave 6 ticks/s, p50
/// 148-149 ms, p99 471-579 ms; BBR 8-9 ticks/s, p50 100-103 ms, p99 279-428 ms.
///
/// `None` when the kernel lacks the choice (`tcp_available_congestion_control`): the route
/// keeps the default and the swarm still flies. Set per route (`congctl`): a namespace's own
/// default cannot be written outside the first namespace (EIO).
pub fn congestion_control(loss: f64) -> Option<&'static str> {
    let wanted = if loss > 0.0 { "bbr" } else { "cubic" };
    let available =
        std::fs::read_to_string("/proc/sys/net/ipv4/tcp_available_congestion_control").ok()?;
    available
        .split_whitespace()
        .any(|cc| cc == wanted)
        .then_some(wanted)
}

/// Sets the route from `netns` (this process's own namespace when `None`; device `dev`,
/// address `from`) to the far end `to` with the congestion control for `loss` and any
/// further route options (e.g. `rto_min`).
pub fn set_link_route(
    netns: Option<&str>,
    dev: &str,
    to: &str,
    from: &str,
    loss: f64,
    extra: &[&str],
) -> Result<(), HostError> {
    let mut args = netns.map_or(vec![], |ns| vec!["-n", ns]);
    args.extend(["route", "replace", to, "dev", dev, "src", from]);
    args.extend(extra);
    match congestion_control(loss) {
        Some(cc) => args.extend(["congctl", cc]),
        None => tracing::warn!(
            netns = netns.unwrap_or("this one"),
            "the kernel lacks the links' congestion control; keeping its default"
        ),
    }
    run("a route between hosts", "ip", &args).map(drop)
}

/// Where the tunnel binary is: next to the other binaries, or where `launch/swarm.sh`
/// builds it (`target/tunnel/release/`, the tunnel's own workspace, see tunnel/Cargo.toml).
pub fn tunnel_binary(bin_dir: &Path) -> Option<PathBuf> {
    let beside = bin_dir.join("swarm-tunnel");
    let own = bin_dir
        .parent()
        .map(|target| target.join("tunnel/release/swarm-tunnel"));
    std::iter::once(beside).chain(own).find(|p| p.is_file())
}
