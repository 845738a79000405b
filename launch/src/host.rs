//! One real machine of a swarm that spans hosts (issue 19): `swarm host --config host.toml`
//! starts this machine's share of the processes (the world and the leader, some followers,
//! or both) and its zenoh tunnel with the endpoints the file names. Every host runs the same
//! binaries with the same swarm configuration and instance; only this file differs. The
//! swarm configuration is layered like every binary's: the file's `swarm_config` files over
//! the built-in defaults, then `swarm host --set`. `config/host-world.toml` and
//! `config/host-followers.toml` are a commented pair.

use crate::supervisor::{HostPart, TunnelLaunch};
use ipc_types::MAX_FOLLOWERS;
use serde::{Deserialize, Deserializer};
use std::path::{Path, PathBuf};

/// A host file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostConfig {
    /// This host's name: its log lines and run directory; with TLS, its certificate is
    /// `<tls_dir>/<name>.pem` and `.key`.
    pub name: String,
    /// The swarm instance; the same on every host.
    #[serde(default = "default_instance")]
    pub instance: String,
    /// The swarm configuration files, merged in order over the built-in defaults (one
    /// path or a list; none: the defaults); the same content on every host.
    #[serde(default, deserialize_with = "one_or_more_paths")]
    pub swarm_config: Vec<PathBuf>,
    /// Followers in the whole swarm (every host together), ids `0..followers`.
    pub followers: usize,
    /// The world and the leader run on this host (exactly one host of the swarm).
    #[serde(default)]
    pub world: bool,
    /// With `world`: start the leader too.
    #[serde(default = "yes")]
    pub leader: bool,
    /// The followers that run on this host.
    #[serde(default)]
    pub follower_ids: Vec<usize>,
    /// Scenario seed (world host; default `launch.seed`).
    pub seed: Option<u64>,
    /// Episode cap (world host; default `lockstep.max_ticks`).
    pub max_ticks: Option<u64>,
    /// Run directory (default `runs/<name>`).
    pub run_dir: Option<PathBuf>,
    /// This host's tunnel.
    pub tunnel: HostTunnel,
}

/// The `[tunnel]` table of a host file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostTunnel {
    /// Zenoh endpoints this host listens on (`tcp/<own address>:7447`).
    #[serde(default)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of the other hosts.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Mutual TLS: the directory `swarm-tunnel certs` wrote (`ca.pem`, `<name>.pem`,
    /// `<name>.key`); the endpoints must then be `tls/...`.
    pub tls_dir: Option<PathBuf>,
    /// The longest the tunnel goes without propagating (ms); it propagates at once when a
    /// sample or event arrives.
    #[serde(default = "default_propagate_ms")]
    pub propagate_ms: u64,
    /// Service discovery period (ms).
    #[serde(default = "default_discover_ms")]
    pub discover_ms: u64,
    /// The `swarm-tunnel` binary (default: beside `swarm`, or `target/tunnel/release/`).
    pub binary: Option<PathBuf>,
    /// Zenoh's role: `peer` (default), `router` (a hub that forwards between the hosts
    /// connected to it) or `client` (reaches the others through its router). Two hosts need
    /// nothing else; with more, either connect every host to every other as peers, or make
    /// the host every other connects to the `router` and the others `client`s, so that
    /// MASIA's followers on different hosts hear each other.
    #[serde(default)]
    pub mode: crate::supervisor::ZenohMode,
}

fn default_instance() -> String {
    "swarm".into()
}
/// `swarm_config = "a.toml"` (as host files had it before layering) or a list of files.
fn one_or_more_paths<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<PathBuf>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Paths {
        One(PathBuf),
        More(Vec<PathBuf>),
    }
    Ok(match Paths::deserialize(d)? {
        Paths::One(p) => vec![p],
        Paths::More(v) => v,
    })
}
fn yes() -> bool {
    true
}
fn default_propagate_ms() -> u64 {
    1
}
fn default_discover_ms() -> u64 {
    500
}

/// Why a host file cannot be used; every message names the file and the key.
#[derive(Debug, thiserror::Error)]
#[error("host file {path}: {what}")]
pub struct HostConfigError {
    path: String,
    what: String,
}

impl HostConfig {
    /// Reads and checks a host file (the swarm configuration it names is loaded apart).
    pub fn load(path: &Path) -> Result<Self, HostConfigError> {
        let err = |what: String| HostConfigError {
            path: path.display().to_string(),
            what,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let cfg: Self = toml::from_str(&text).map_err(|e| err(e.to_string()))?;
        cfg.check().map_err(err)?;
        Ok(cfg)
    }

    /// The checks that need no other file.
    pub fn check(&self) -> Result<(), String> {
        let name_ok = !self.name.is_empty()
            && self.name.len() <= 32
            && self
                .name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !name_ok {
            return Err(format!(
                "name {:?}: 1-32 letters, digits, '-' or '_'",
                self.name
            ));
        }
        if !(1..=MAX_FOLLOWERS).contains(&self.followers) {
            return Err(format!("followers {}: 1..={MAX_FOLLOWERS}", self.followers));
        }
        let mut seen = vec![false; self.followers];
        for &id in &self.follower_ids {
            match seen.get_mut(id) {
                None => {
                    return Err(format!(
                        "follower_ids: {id} is not a follower of a swarm of {} (0..{})",
                        self.followers, self.followers
                    ))
                }
                Some(true) => return Err(format!("follower_ids: {id} twice")),
                Some(s) => *s = true,
            }
        }
        if !self.world && self.follower_ids.is_empty() {
            return Err("nothing runs here: set world = true or list follower_ids".into());
        }
        if !self.world && (self.seed.is_some() || self.max_ticks.is_some()) {
            return Err("seed and max_ticks belong to the world's host (world = true)".into());
        }
        let t = &self.tunnel;
        if t.listen.is_empty() && t.connect.is_empty() {
            return Err(
                "[tunnel]: give listen and/or connect endpoints (e.g. listen = \
                 [\"tcp/192.168.1.10:7447\"])"
                    .into(),
            );
        }
        let want = if t.tls_dir.is_some() {
            &["tls/"][..]
        } else {
            &["tcp/", "udp/"][..]
        };
        for e in t.listen.iter().chain(&t.connect) {
            let (proto, addr) = e.split_at(e.find('/').map_or(0, |i| i + 1));
            if !want.contains(&proto) || addr.parse::<std::net::SocketAddr>().is_err() {
                return Err(format!(
                    "[tunnel] endpoint {e:?}: expected {}<ip>:<port>{}",
                    want.join(" or "),
                    if t.tls_dir.is_some() {
                        " (tls_dir is set)"
                    } else {
                        ""
                    }
                ));
            }
        }
        if let Some(dir) = &t.tls_dir {
            for file in [
                "ca.pem".to_string(),
                format!("{}.pem", self.name),
                format!("{}.key", self.name),
            ] {
                if !dir.join(&file).is_file() {
                    return Err(format!(
                        "[tunnel] tls_dir {}: no {file} (swarm-tunnel certs --out {} --hosts N \
                         writes host-0.pem ...; name this host after its certificate)",
                        dir.display(),
                        dir.display()
                    ));
                }
            }
        }
        if t.propagate_ms < 1 || t.discover_ms < t.propagate_ms {
            return Err("[tunnel]: propagate_ms must be >= 1 and discover_ms >= it".into());
        }
        Ok(())
    }

    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.run_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }

    /// This host's share, with the tunnel binary found in `bin_dir` unless the file names it.
    pub fn part(&self, bin_dir: &Path) -> Result<HostPart, String> {
        let bin = match &self.tunnel.binary {
            Some(b) if b.is_file() => b.clone(),
            Some(b) => return Err(format!("[tunnel] binary {}: no such file", b.display())),
            None => crate::hosts::tunnel_binary(bin_dir).ok_or_else(|| {
                format!(
                    "no swarm-tunnel beside {} or in target/tunnel/release (cargo build \
                     --release --manifest-path tunnel/Cargo.toml --target-dir target/tunnel), \
                     and [tunnel] binary is not set",
                    bin_dir.display()
                )
            })?,
        };
        let t = &self.tunnel;
        Ok(HostPart {
            world: self.world,
            followers: self.follower_ids.clone(),
            tunnel: TunnelLaunch {
                bin,
                host: self.name.clone(),
                listen: t.listen.clone(),
                connect: t.connect.clone(),
                tls_dir: t.tls_dir.clone(),
                propagate_ms: t.propagate_ms,
                discover_ms: t.discover_ms,
                mode: t.mode,
            },
        })
    }
}

/// What a host without the world reports at exit: how each of its followers ended and what
/// reached it of the broadcast (the world's host reports the swarm as a whole).
#[derive(Debug, serde::Serialize)]
pub struct HostSummary {
    /// The host's name.
    pub host: String,
    /// Per follower here: id, how its process ended, its broadcast delivery (None: it left
    /// no exit summary).
    pub followers: Vec<(usize, String, Option<crate::report::BroadcastDelivery>)>,
    /// Times this host's tunnel exited and was restarted, at the world tick seen then.
    pub tunnel_restarts: Vec<u64>,
    /// The processes here that failed, one line per group with the error (the first is the
    /// likeliest cause).
    pub failures: Vec<String>,
    /// Every follower here exited with status 0.
    pub success: bool,
}

impl HostSummary {
    /// From the supervisor's outcome and the followers' exit summaries in `run_dir`.
    pub fn new(name: &str, outcome: &crate::supervisor::SwarmOutcome, run_dir: &Path) -> Self {
        let delivery = crate::report::read_delivery(run_dir, outcome.followers.len());
        let here: Vec<usize> = (0..outcome.followers.len())
            .filter(|&k| !outcome.followers[k].elsewhere)
            .collect();
        Self {
            host: name.to_string(),
            followers: here
                .iter()
                .map(|&k| {
                    let end = &outcome.followers[k];
                    (
                        k,
                        crate::report::describe_end(end, &format!("follower-{k}")),
                        delivery.iter().find(|d| d.id == k).copied(),
                    )
                })
                .collect(),
            tunnel_restarts: outcome.tunnel_restarts.iter().map(|r| r.tick).collect(),
            failures: crate::report::failure_lines(&outcome.failures),
            success: here.iter().all(|&k| outcome.followers[k].success()),
        }
    }

    /// The lines printed at exit.
    pub fn text(&self) -> String {
        let mut out = format!("host {}: {} followers\n", self.host, self.followers.len());
        for line in &self.failures {
            out += &format!("  {line}\n");
        }
        for (k, end, d) in &self.followers {
            let got = d.map_or("no exit summary".to_string(), |d| {
                format!(
                    "broadcast {} of {} frames ({:.1}%), {} late",
                    d.received,
                    d.sent,
                    100.0 * d.received as f64 / d.sent.max(1) as f64,
                    d.late
                )
            });
            out += &format!("  follower {k}: {end}; {got}\n");
        }
        out += &match self.tunnel_restarts.as_slice() {
            [] => "  tunnel: ran throughout\n".to_string(),
            t => format!("  tunnel: restarted {} times (ticks {t:?})\n", t.len()),
        };
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<HostConfig, String> {
        let c: HostConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        c.check().map(|_| c)
    }

    const WORLD: &str = r#"
        name = "ground"
        followers = 4
        world = true
        follower_ids = [0, 1]
        [tunnel]
        listen = ["tcp/10.0.0.1:7447"]
    "#;

    #[test]
    fn the_shipped_pair_parses_and_splits_the_swarm() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
        let a = HostConfig::load(&dir.join("host-world.toml")).unwrap();
        let b = HostConfig::load(&dir.join("host-followers.toml")).unwrap();
        assert_eq!(a.followers, b.followers);
        assert!(a.world && !b.world);
        let mut ids: Vec<usize> = a
            .follower_ids
            .iter()
            .chain(&b.follower_ids)
            .copied()
            .collect();
        ids.sort();
        assert_eq!(
            ids,
            (0..a.followers).collect::<Vec<_>>(),
            "every follower exactly once"
        );
        // Each connects to what the other listens on.
        assert!(b.tunnel.connect.iter().all(|c| a.tunnel.listen.contains(c)));
    }

    #[test]
    fn a_valid_file_passes_and_defaults_apply() {
        let c = parse(WORLD).unwrap();
        assert_eq!(c.instance, "swarm");
        assert!(c.leader);
        assert_eq!(c.tunnel.propagate_ms, 1);
        assert_eq!(c.run_dir(), PathBuf::from("runs/ground"));
    }

    #[test]
    fn bad_files_name_their_problem() {
        let cases = [
            (WORLD.replace("[0, 1]", "[0, 4]"), "4 is not a follower"),
            (WORLD.replace("[0, 1]", "[1, 1]"), "1 twice"),
            (
                WORLD
                    .replace("world = true", "world = false")
                    .replace("[0, 1]", "[]"),
                "nothing runs here",
            ),
            (
                WORLD.replace("tcp/10.0.0.1:7447", "10.0.0.1:7447"),
                "endpoint",
            ),
            (
                WORLD.replace("tcp/10.0.0.1:7447", "tcp/host:7447"),
                "endpoint",
            ),
            (WORLD.replace("ground", "a b"), "name"),
            (
                WORLD.replace("followers = 4", "followers = 0"),
                "followers 0",
            ),
            (
                WORLD.replace("[tunnel]", "[tunnel]\ntls_dir = \"/nonexistent\""),
                "endpoint",
            ),
            (
                WORLD.replace("world = true", "wrld = true"),
                "unknown field",
            ),
            (
                WORLD.replace("listen = [\"tcp/10.0.0.1:7447\"]", ""),
                "listen and/or connect",
            ),
        ];
        for (text, want) in cases {
            let e = parse(&text).unwrap_err();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }

    #[test]
    fn tls_needs_this_hosts_certificate() {
        let dir = std::env::temp_dir().join(format!("host-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("ca.pem"), "x").unwrap();
        let text = WORLD.replace("tcp/", "tls/").replace(
            "[tunnel]",
            &format!("[tunnel]\ntls_dir = {:?}", dir.display().to_string()),
        );
        let e = parse(&text).unwrap_err();
        assert!(e.contains("no ground.pem"), "{e}");
        std::fs::write(dir.join("ground.pem"), "x").unwrap();
        std::fs::write(dir.join("ground.key"), "x").unwrap();
        parse(&text).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
