//! End-to-end across simulated hosts (issue 19): `swarm run --hosts 3`, each host its own
//! network and mount namespace, one zenoh tunnel per host. These need root and a kernel
//! with network namespaces; where either is missing each test says why and returns without
//! running, except under CI (`CI=true`), where that is a failure ([`skip_unless_ci`]).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use swarm_tests::*;

/// Why the simulated hosts cannot be made here, if they cannot. Probed once per test
/// process: the tests' threads probing at once under one name made `ip netns add` fail for
/// all but one of them ("File exists"), which read as "no network namespaces" and skipped
/// tests that could have run.
fn hosts_unavailable() -> Option<String> {
    static PROBED: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    PROBED.get_or_init(probe_hosts).clone()
}

fn probe_hosts() -> Option<String> {
    if !nix::unistd::geteuid().is_root() {
        return Some("not root".into());
    }
    let probe = format!("sbcprobe{}", std::process::id());
    let made = Command::new("ip").args(["netns", "add", &probe]).output();
    match made {
        Ok(o) if o.status.success() => {
            let _ = Command::new("ip")
                .args(["netns", "delete", &probe])
                .status();
            None
        }
        Ok(o) => Some(format!(
            "`ip netns add` failed ({}): no network namespaces here",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Err(e) => Some(format!("no `ip` (iproute2): {e}")),
    }
}

macro_rules! need_hosts {
    () => {
        if let Some(why) = hosts_unavailable() {
            skip_unless_ci(&format!("simulated hosts unavailable ({why})"));
            return;
        }
        if launch_tunnel().is_none() {
            panic!(
                "the tunnel binary is missing: cargo build --release --manifest-path \
                 tunnel/Cargo.toml --target-dir target/tunnel (launch/test.sh does it)"
            );
        }
    };
}

/// The tunnel binary where `launch/test.sh` builds it.
fn launch_tunnel() -> Option<std::path::PathBuf> {
    let p = bin_dir().parent()?.join("tunnel/release/swarm-tunnel");
    p.is_file().then_some(p)
}

/// A host-name prefix of this test process's own.
fn prefix(tag: &str) -> String {
    format!("{tag}{}", std::process::id() % 100_000)
}

/// The network namespaces named `<prefix>-<k>` that exist.
fn namespaces(prefix: &str) -> Vec<String> {
    let out = Command::new("ip").args(["netns", "list"]).output().unwrap();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|n| n.starts_with(&format!("{prefix}-")))
        .map(str::to_string)
        .collect()
}

/// `swarm run` over 3 simulated hosts named `<pre>-k`, `followers` followers, no follower
/// killed, `max_ticks` ticks, in `dir`; `extra` adds options.
fn run_hosts(
    dir: &std::path::Path,
    pre: &str,
    name: &str,
    followers: usize,
    max_ticks: u64,
    extra: &[&str],
) -> (std::process::ExitStatus, String) {
    let (followers, max_ticks) = (followers.to_string(), max_ticks.to_string());
    let mut args = vec![
        "--followers",
        &followers,
        "--hosts",
        "3",
        "--host-prefix",
        pre,
        "--no-kill",
        "--max-ticks",
        &max_ticks,
        "--instance",
        name,
        "--run-dir",
        dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_launcher(&args)
}

fn summary(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).unwrap()
}

fn log(dir: &std::path::Path, name: &str) -> String {
    std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).unwrap_or_default()
}

#[test]
fn three_hosts_form_lose_a_host_and_the_rest_reform() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-kill");
    let pre = prefix("hk");
    let (status, out) = run_hosts(
        &dir,
        &pre,
        &instance("hk"),
        6,
        350,
        &["--kill-host", "2", "--kill-host-at-tick", "150"],
    );
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["unexpected_deaths"], 0, "{out}");
    assert_eq!(s["host_lost"]["host"], 2, "{out}");
    // Followers 1, 3, 5 ran on host 2 (follower k on host 1 + k mod 2): each declared dead
    // by missed deadlines (across hosts the world cannot see a node die), by the launcher.
    let deaths = s["deaths"].as_array().unwrap();
    let mut dead: Vec<u64> = deaths.iter().map(|d| d["id"].as_u64().unwrap()).collect();
    dead.sort_unstable();
    assert_eq!(dead, [1, 3, 5], "{out}");
    let last_tick = deaths
        .iter()
        .map(|d| d["tick"].as_u64().unwrap())
        .max()
        .unwrap();
    for d in deaths {
        assert_eq!(d["cause"], "launcher", "{d}");
        assert!(d["reason"].as_str().unwrap().contains("missed"), "{d}");
        // Re-formed, or replaced by the next death within a few ticks (the report's rule).
        let superseded = last_tick - d["tick"].as_u64().unwrap() < 3;
        assert!(
            d["ticks_to_reform"].is_u64() || superseded,
            "re-formed: {d}"
        );
    }
    assert!(s["ticks_to_formation"].as_u64().unwrap() < 150, "{out}");
    assert_eq!(s["agent_collisions"], 0);
    assert_eq!(s["obstacle_collisions"], 0);
    // One log per process and per tunnel, the host in the tunnel's lines.
    for k in [0, 1] {
        let t = log(&dir, &format!("tunnel-host-{k}"));
        assert!(
            t.contains("summary: tunnel stopped"),
            "tunnel-host-{k}:\n{t}"
        );
        assert!(
            t.contains(&format!("host=host-{k}")),
            "tunnel-host-{k}:\n{t}"
        );
    }
    for name in ["world", "leader", "follower-0", "follower-2", "follower-4"] {
        assert!(
            log(&dir, name).contains("summary"),
            "{name}.log has no summary"
        );
    }
    assert!(
        namespaces(&pre).is_empty(),
        "hosts left behind: {:?}",
        namespaces(&pre)
    );
}

/// A lost host comes back (`--restart-dead`): its tunnel, then its followers are started
/// again, and the world lets the new processes, heard through host 0's tunnel as the dead
/// ones were, fly their ids again; the pattern grows back to the full size.
#[test]
fn a_lost_host_returns_and_its_followers_fly_again() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-return");
    let pre = prefix("hr");
    let cfg = config_with(&dir, &[("pace_hz = 0.0", "pace_hz = 100.0")]);
    let (status, out) = run_hosts(
        &dir,
        &pre,
        &instance("hr"),
        4,
        800,
        &[
            "--kill-host",
            "2",
            "--kill-host-at-tick",
            "150",
            "--restart-dead",
            "--restart-delay-ms",
            "1000",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["host_returns"][0]["host"], 2, "{out}");
    // Followers 1 and 3 ran on host 2: dead by missed deadlines, restarted, back.
    let ids = |key: &str| {
        let mut v: Vec<u64> = s[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["id"].as_u64().unwrap())
            .collect();
        v.sort_unstable();
        v
    };
    assert_eq!(ids("deaths"), [1, 3], "{out}");
    assert_eq!(ids("restarts"), [1, 3], "{out}");
    assert_eq!(ids("returns"), [1, 3], "{out}");
    let returns = s["returns"].as_array().unwrap();
    let last = returns.iter().max_by_key(|r| r["tick"].as_u64()).unwrap();
    assert_eq!(last["formation_size_after"], 4, "{out}");
    assert!(last["ticks_to_reform"].is_u64(), "{out}");
    for r in returns {
        assert!(r["restarted_at_tick"].is_u64(), "{r}");
    }
    assert!(out.contains("host 2 returned"), "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    assert!(namespaces(&pre).is_empty(), "hosts left behind");
}

/// MASIA across hosts: followers 0, 2 on host 1 and 1, 3 on host 2 hear each other through
/// host 0's tunnel (the hub routes), not only their same-host peers.
#[test]
fn masia_followers_on_different_hosts_hear_each_other_through_the_hub() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-masia");
    let pre = prefix("hm");
    let (n, ticks) = (4usize, 300u64);
    let (status, out) = run_hosts(
        &dir,
        &pre,
        &instance("hm"),
        n,
        ticks,
        &["--controller", "masia"],
    );
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["unexpected_deaths"], 0, "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    // Where each process ran: in the first lines and in the summary.
    let placement = [
        "host-0: world, leader, tunnel",
        "host-1: 2 followers 0, 2, tunnel",
        "host-2: 2 followers 1, 3, tunnel",
    ];
    assert_eq!(s["placement"], serde_json::json!(placement), "{out}");
    for line in placement {
        assert!(out.contains(line), "{out}");
    }
    for id in 0..n {
        let PeerCounts {
            line,
            ticks: answered,
            used,
            rejected,
            ..
        } = peer_counts(&dir, id);
        assert!(answered + 5 >= ticks, "{line}");
        // A message that crosses a tunnel tick late is stale: dropped and counted (seen once
        // in CI on a loaded machine); nothing else is refused.
        assert!(
            rejected == 0
                || (line.contains(&format!("rejected_peer_message_kinds=stale: {rejected}"))
                    && rejected * 100 <= answered),
            "{line}"
        );
        // Same-host and other-host peers alike, on nearly every tick (a tunnel tick late
        // now and then: the message arrives after the aggregator read).
        for peer in (0..n).filter(|p| *p != id) {
            assert!(
                used[peer] * 10 >= answered * 9,
                "follower {id} (host {}) heard follower {peer} (host {}) on {} of {answered} \
                 ticks: {line}",
                1 + id % 2,
                1 + peer % 2,
                used[peer]
            );
        }
    }
    assert!(
        namespaces(&pre).is_empty(),
        "hosts left behind: {:?}",
        namespaces(&pre)
    );
}

/// Host 1's tunnel (its followers' only way to the world) and host 0's (the world's: every
/// remote follower's actions then come from a new publisher, which the world must rebind).
#[test]
fn a_killed_tunnel_is_restarted_and_its_followers_stay_alive() {
    need_hosts!();
    let _g = serial();
    for host in [1, 0] {
        let dir = scratch(&format!("hosts-tunnel-{host}"));
        let pre = prefix("ht");
        let (status, out) = run_hosts(
            &dir,
            &pre,
            &instance("ht"),
            4,
            350,
            &[
                "--kill-tunnel",
                &host.to_string(),
                "--kill-tunnel-at-tick",
                "150",
            ],
        );
        assert!(status.success(), "host {host}: {out}");
        let s = summary(&dir);
        assert_eq!(s["success"], true, "host {host}: {out}");
        let restarts = s["tunnel_restarts"].as_array().expect("tunnel_restarts");
        assert_eq!(restarts.len(), 1, "host {host}: {out}");
        assert_eq!(restarts[0]["host"], host);
        // Back before the death deadline: nobody died.
        assert!(
            s["deaths"].as_array().unwrap().is_empty(),
            "host {host}: {out}"
        );
        // Every follower reports what reached it across the tunnels.
        let delivery = s["broadcast_delivery"].as_array().unwrap();
        assert_eq!(delivery.len(), 4, "{out}");
        for d in delivery {
            let (sent, received) = (d["sent"].as_u64().unwrap(), d["received"].as_u64().unwrap());
            assert!(sent > 100 && received <= sent, "{d}");
            assert!(received as f64 >= 0.9 * sent as f64, "{d}");
        }
        assert!(out.contains("frames delivered"), "{out}");
        if host == 0 {
            let world = log(&dir, "world");
            assert!(
                world.contains("the publisher bound to this follower is gone"),
                "no rebinding in the world's log:\n{world}"
            );
        }
        assert!(namespaces(&pre).is_empty());
    }
}

#[test]
fn a_sigkilled_launcher_leaves_hosts_the_next_run_removes() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-relaunch");
    let pre = prefix("hr");
    let name = instance("hr");
    let mut launcher = Command::new(bin_dir().join("swarm"))
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args([
            "--followers",
            "2",
            "--hosts",
            "3",
            "--host-prefix",
            &pre,
            "--no-kill",
        ])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .current_dir(workspace_root())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !log(&dir, "world").contains("lockstep starts") && t0.elapsed() < Duration::from_secs(60)
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    launcher.kill().unwrap();
    launcher.wait().unwrap();
    assert_eq!(
        namespaces(&pre).len(),
        3,
        "a SIGKILLed launcher cannot clean up"
    );
    let dir2 = scratch("hosts-relaunch2");
    let (status, out) = run_hosts(&dir2, &pre, &name, 2, 250, &[]);
    assert!(status.success(), "{out}");
    assert_eq!(summary(&dir2)["success"], true, "{out}");
    assert!(namespaces(&pre).is_empty());
}

#[test]
fn without_root_hosts_are_refused_naming_what_is_missing() {
    need_hosts!();
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(bin_dir().join("swarm"))
        .args([
            "run",
            "--followers",
            "2",
            "--hosts",
            "3",
            "--host-prefix",
            "nr",
        ])
        .current_dir(workspace_root())
        .output();
    let Ok(out) = out else {
        skip_unless_ci("no setpriv (util-linux) to drop privileges");
        return;
    };
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("needs root"), "{err}");
    assert!(err.contains("CAP_NET_ADMIN"), "{err}");
}

#[test]
fn tls_between_hosts_forms_and_a_host_without_the_runs_certificate_is_refused() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-tls");
    let pre = prefix("hs");
    let (status, out) = run_hosts(&dir, &pre, &instance("hs"), 4, 250, &["--tls"]);
    assert!(status.success(), "{out}");
    assert_eq!(summary(&dir)["success"], true, "{out}");
    assert!(
        log(&dir, "tunnel-host-1").contains("connect=[\"tls/10.77.1.1:7447\"]"),
        "{}",
        log(&dir, "tunnel-host-1")
    );
    // Host 2's certificate comes from another authority: host 0 refuses it, so its
    // followers (1 and 3) never reach the world. Whichever start-up timeout (shortened
    // here) runs out first names them: the world's ("did not answer"), or a refused
    // follower's own (it never heard the world), which makes the launcher stop the run as
    // failed at start-up. Host 1's followers (0 and 2) are never the ones named.
    let dir = scratch("hosts-tls-rogue");
    let cfg = config_with(
        &dir,
        &[("startup_timeout_ms = 60000", "startup_timeout_ms = 8000")],
    );
    let (status, out) = run_hosts(
        &dir,
        &pre,
        &instance("hs2"),
        4,
        250,
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--tls",
            "--tls-rogue-host",
            "2",
        ],
    );
    assert!(!status.success(), "{out}");
    let world = log(&dir, "world");
    let by_world = world.contains("followers [1, 3] did not answer");
    let by_follower = [
        "follower 1 failed at start-up",
        "follower 3 failed at start-up",
    ]
    .iter()
    .any(|l| out.contains(l));
    assert!(by_world || by_follower, "{world}\n{out}");
    for id in [0, 2] {
        assert!(
            !out.contains(&format!("follower {id} failed")),
            "follower {id} is on the accepted host:\n{out}"
        );
    }
    assert!(namespaces(&pre).is_empty());
}

#[test]
fn twenty_ms_and_five_percent_loss_between_hosts_the_swarm_still_forms() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-lossy");
    let pre = prefix("hd");
    let (status, out) = run_hosts(
        &dir,
        &pre,
        &instance("hd"),
        4,
        200,
        &["--link-delay-ms", "20", "--link-loss", "0.05"],
    );
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert!(s["deaths"].as_array().unwrap().is_empty(), "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    // Every round trip crosses a link twice: 2 x 20 ms at least.
    assert!(s["round_trip_us_p50"].as_f64().unwrap() > 40_000.0, "{out}");
    for k in [1, 2] {
        let link = log(&dir, &format!("link-{k}"));
        assert!(link.contains("link summary"), "link-{k}:\n{link}");
        // Packets really were lost, both ways.
        for way in ["up_dropped", "down_dropped"] {
            let dropped: u64 = link
                .split(&format!("{way}="))
                .nth(1)
                .and_then(|r| r.split_whitespace().next())
                .and_then(|n| n.parse().ok())
                .unwrap_or(0);
            assert!(dropped > 0, "link-{k} {way}:\n{link}");
        }
    }
    assert!(namespaces(&pre).is_empty());
}

/// Writes a host file for `swarm host`.
fn host_file(dir: &std::path::Path, name: &str, body: &str) -> std::path::PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, format!("name = \"{name}\"\n{body}")).unwrap();
    path
}

#[test]
fn two_host_files_run_one_swarm_with_swarm_host() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("host-files");
    let pre = prefix("hf");
    let name = instance("hf");
    // Two simulated computers; on each, `swarm host` with its own file, as on real ones.
    let mut sim = Command::new(bin_dir().join("swarm"))
        .args(["sim-hosts", "--hosts", "2", "--host-prefix", &pre])
        .current_dir(workspace_root())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(sim.stdout.take().unwrap()));
    let mut enter: Vec<Vec<String>> = Vec::new();
    for line in lines.by_ref() {
        let line = line.unwrap();
        if line.starts_with("ready") {
            break;
        }
        let (_, cmd) = line.split_once("run there: nsenter ").expect(&line);
        enter.push(cmd.split(' ').map(str::to_string).collect());
    }
    assert_eq!(enter.len(), 2);
    // Mutual TLS, with certificates naming exactly the addresses the files use, as one
    // would make them for two real computers.
    let certs = dir.join("certs");
    let made = Command::new(launch_tunnel().unwrap())
        .args(["certs", "--hosts", "2", "--out"])
        .arg(&certs)
        .args([
            "--host-addresses",
            "10.77.1.1",
            "--host-addresses",
            "10.77.1.2",
        ])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&made.stdout).to_string();
    assert!(made.status.success(), "{said}");
    assert_eq!(said, "host-0.pem: 10.77.1.1\nhost-1.pem: 10.77.1.2\n");
    let common = format!(
        "instance = \"{name}\"\nfollowers = 4\n[tunnel]\npropagate_ms = 1\ntls_dir = {:?}\n",
        certs.display().to_string()
    );
    // 600 ticks: the woken tunnels fly 250 ticks in about a second, and the broadcast must
    // cross for most of the run whatever its start-up costs.
    let world_host = host_file(
        &dir,
        "host-0",
        &format!(
            "world = true\nfollower_ids = [0, 1]\nmax_ticks = 600\nrun_dir = {:?}\n{common}listen = [\"tls/10.77.1.1:7447\"]\n",
            dir.join("h0").display().to_string()
        ),
    );
    let follower_host = host_file(
        &dir,
        "host-1",
        &format!(
            "follower_ids = [2, 3]\nrun_dir = {:?}\n{common}listen = [\"tls/10.77.1.2:7447\"]\nconnect = [\"tls/10.77.1.1:7447\"]\n",
            dir.join("h1").display().to_string()
        ),
    );
    let start = |k: usize, file: &std::path::Path| {
        Command::new("nsenter")
            .args(&enter[k])
            .arg(bin_dir().join("swarm"))
            .args(["host", "--bin-dir", bin_dir().to_str().unwrap(), "--config"])
            .arg(file)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    // The followers' host first: either order must work.
    let b = start(1, &follower_host);
    std::thread::sleep(Duration::from_millis(500));
    let a = start(0, &world_host);
    let a = a.wait_with_output().unwrap();
    let b = b.wait_with_output().unwrap();
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(sim.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let said = |o: &std::process::Output| {
        String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr)
    };
    let (out_a, out_b) = (said(&a), said(&b));
    assert!(sim.wait().unwrap().success());
    assert!(namespaces(&pre).is_empty(), "hosts left behind");
    assert!(
        a.status.success(),
        "world host:\n{out_a}\nfollower host:\n{out_b}"
    );
    assert!(
        b.status.success(),
        "follower host:\n{out_b}\nworld host:\n{out_a}"
    );
    // The world's host reports the whole swarm: formed, nobody dead, no contact; followers
    // 2 and 3 ran on the other host and are reported as such.
    let s = summary(&dir.join("h0"));
    assert_eq!(s["success"], true, "{out_a}");
    assert!(s["ticks_to_formation"].is_u64(), "{out_a}");
    assert!(s["deaths"].as_array().unwrap().is_empty(), "{out_a}");
    assert_eq!(s["agent_collisions"], 0);
    assert_eq!(s["obstacle_collisions"], 0);
    assert_eq!(
        s["followers_elsewhere"],
        serde_json::json!([2, 3]),
        "{out_a}"
    );
    assert!(out_a.contains("ran on other hosts"), "{out_a}");
    // The followers' host: its two followers exited 0 on the world's final state, and the
    // broadcast reached them across the tunnel.
    let f = summary(&dir.join("h1"));
    assert_eq!(f["success"], true, "{out_b}");
    let here = f["followers"].as_array().unwrap();
    assert_eq!(here.len(), 2, "{out_b}");
    for entry in here {
        assert!(entry[1].as_str().unwrap().contains("status 0"), "{entry}");
        let d = &entry[2];
        assert!(
            d["received"].as_u64().unwrap() as f64 >= 0.9 * d["sent"].as_u64().unwrap() as f64
                && d["sent"].as_u64().unwrap() > 100,
            "{d}"
        );
    }
    let tunnel = log(&dir.join("h1"), "tunnel-host-1");
    assert!(tunnel.contains("summary: tunnel stopped"), "{tunnel}");
    assert!(tunnel.contains("tls/10.77.1.1:7447"), "{tunnel}");
    assert!(log(&dir.join("h0"), "world").contains("summary"));
}

/// A tunnel that exits at every start ends the run with an error naming it, and the launcher
/// exits (it once hung in its shutdown, waiting for the monitor it had not stopped).
#[test]
fn a_tunnel_that_cannot_start_ends_the_run_and_the_launcher_exits() {
    need_hosts!();
    let _g = serial();
    let dir = scratch("hosts-bad-tunnel");
    let bins = dir.join("bin");
    std::fs::create_dir_all(&bins).unwrap();
    for b in ["world", "leader", "follower", "recorder"] {
        let link = bins.join(b);
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink(bin_dir().join(b), &link).unwrap();
    }
    let tunnel = bins.join("swarm-tunnel");
    std::fs::write(
        &tunnel,
        "#!/bin/sh\necho 'this tunnel cannot start' >&2\nexit 3\n",
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&tunnel, std::fs::Permissions::from_mode(0o755)).unwrap();
    let pre = prefix("hb");
    let mut child = Command::new(bin_dir().join("swarm"))
        .args(["run", "--bin-dir", bins.to_str().unwrap()])
        .args([
            "--followers",
            "2",
            "--hosts",
            "3",
            "--host-prefix",
            &pre,
            "--no-kill",
        ])
        .args(["--max-ticks", "100", "--instance", &instance("hb")])
        .args(["--run-dir", dir.join("run").to_str().unwrap()])
        .current_dir(workspace_root())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the launcher did not exit within 90 s of a tunnel that cannot start");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = child.wait_with_output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(!status.success(), "{text}");
    assert!(
        text.contains("tunnel exits right after every start"),
        "{text}"
    );
    assert!(
        namespaces(&pre).is_empty(),
        "hosts left behind: {:?}",
        namespaces(&pre)
    );
}
