//! End-to-end: the real binaries as separate processes over iceoryx2.

use ipc_types::ActionMode;
use std::time::{Duration, Instant};
use swarm_tests::*;

/// A paced world (100 ticks/s) so that faults land mid-run and wall-clock timeouts matter.
const PACED: &[(&str, &str)] = &[("pace_hz = 0.0", "pace_hz = 100.0")];

fn summary(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).unwrap()
}

#[test]
fn three_followers_reach_the_formation() {
    let _g = serial();
    let dir = scratch("three");
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--no-kill",
        "--max-ticks",
        "400",
        "--instance",
        &instance("three"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert!(s["ticks_to_formation"].as_u64().unwrap() < 300);
    assert_eq!(s["obstacle_collisions"], 0);
    assert!(dir.join("trajectory.png").metadata().unwrap().len() > 10_000);
    assert!(
        std::fs::read_to_string(dir.join("trajectory.csv"))
            .unwrap()
            .lines()
            .count()
            > 3 * 300
    );
    // One log per process, each with its summary line.
    for (name, line) in [
        ("world", "world summary"),
        ("leader", "leader summary"),
        ("follower-0", "follower summary"),
        ("follower-2", "follower summary"),
        ("swarm", "run summary"),
    ] {
        let log = std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).unwrap();
        assert!(log.contains(line), "{name}.log lacks {line:?}:\n{log}");
    }
}

#[test]
fn sigkilled_follower_leads_to_the_formation_for_two() {
    let _g = serial();
    let dir = scratch("kill1");
    // The classical controller (the default is the learned policy): still selectable.
    let (status, out) = run_launcher(&[
        "--controller",
        "classical",
        "--followers",
        "3",
        "--kill-at-tick",
        "200",
        "--kill-id",
        "1",
        "--max-ticks",
        "500",
        "--instance",
        &instance("kill1"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["fault_injection"]["id"], 1);
    let deaths = s["deaths"].as_array().unwrap();
    assert_eq!(deaths.len(), 1, "{out}");
    assert_eq!(deaths[0]["id"], 1);
    assert_eq!(deaths[0]["cause"], "launcher");
    assert!(deaths[0]["tick"].as_u64().unwrap() >= 200);
    assert_eq!(deaths[0]["formation_size_after"], 2);
    let reform = deaths[0]["ticks_to_reform"].as_u64().expect("re-formed");
    assert!(reform <= 150, "re-forming for 2 took {reform} ticks");
    let world = std::fs::read_to_string(dir.join("logs/world.log")).unwrap();
    assert!(world.contains("follower declared dead"), "{world}");
    assert!(
        world.contains("agent=1"),
        "span/event fields name the agent: {world}"
    );
}

#[test]
fn a_follower_killed_from_outside_is_an_unexpected_death_in_summary_and_exit_code() {
    let _g = serial();
    let dir = scratch("outside");
    let cfg = config_with(&dir, PACED);
    let name = instance("outside");
    let mut launcher = command("swarm")
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args([
            "--followers",
            "3",
            "--kill-at-tick",
            "150",
            "--kill-id",
            "0",
        ])
        .args(["--max-ticks", "400", "--config", cfg.to_str().unwrap()])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(dir.join("launcher.out")).unwrap())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // After the launcher's own kill, someone else SIGKILLs follower 2.
    let watch =
        ipc_types::SwarmNode::create(&ipc_types::Instance::new(&name).unwrap(), "e2e").unwrap();
    let states = watch.world_state_inbox().unwrap();
    let t0 = Instant::now();
    while !states.drain().unwrap().iter().any(|s| s.tick >= 250) {
        assert!(t0.elapsed() < Duration::from_secs(60), "no tick 250");
        states.wait(Duration::from_millis(20)).unwrap();
    }
    let pid = follower_pid(&name, 2).expect("follower 2 running");
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    let status = loop {
        if let Some(s) = launcher.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "launcher did not end"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = std::fs::read_to_string(dir.join("launcher.out")).unwrap();
    let s = summary(&dir);
    let deaths = s["deaths"].as_array().unwrap();
    let of = |id: u64| {
        deaths
            .iter()
            .find(|d| d["id"] == id)
            .unwrap_or_else(|| panic!("follower {id} not among the deaths: {out}"))
    };
    assert_eq!(of(0)["cause"], "launcher", "{out}");
    assert_eq!(of(2)["cause"], "unexpected", "{out}");
    assert_eq!(of(2)["formation_size_after"], 1);
    let process = of(2)["process"].as_str().unwrap();
    assert!(
        process.contains("killed by SIGKILL from outside the launcher"),
        "{process}"
    );
    assert_eq!(s["unexpected_deaths"], 1, "{out}");
    assert!(out.contains("UNEXPECTED"), "{out}");
    // 4: every formation reached despite the unexpected death; 5: one was missed as well.
    let expected = if s["success"] == true { 4 } else { 5 };
    assert_eq!(status.code(), Some(expected), "{out}");
    assert_eq!(s["exit_code"], expected);
}

#[test]
fn killed_leader_makes_followers_fall_back_and_still_form() {
    let _g = serial();
    let dir = scratch("leader");
    let cfg = config_with(&dir, PACED);
    let mut swarm = Swarm::start(
        &instance("leader"),
        &dir,
        &cfg,
        3,
        2,
        400,
        true,
        Duration::ZERO,
    );
    swarm.wait_tick(20, Duration::from_secs(30));
    Swarm::sigkill(&mut swarm.leader);
    let (w, _, f) = swarm.wait_all(Duration::from_secs(30));
    assert!(w.expect("world exited").success(), "{}", swarm.log("world"));
    assert!(
        f.iter().all(|s| s.is_some_and(|s| s.success())),
        "followers: {f:?}"
    );
    let rec = swarm.record();
    // Before the kill the followers used the broadcast; after it they fell back.
    let fallback = |f: &world::record::Frame| {
        f.modes
            .iter()
            .all(|m| ActionMode(*m).has(ActionMode::FALLBACK))
    };
    assert!(rec
        .frames
        .iter()
        .filter(|f| f.tick > 5 && f.tick < 20)
        .all(|f| !fallback(f)));
    assert!(rec
        .frames
        .iter()
        .filter(|f| f.tick > 150 && f.tick < 399)
        .all(fallback));
    let phases = rec.phases();
    assert!(
        phases[0].formed_tick.is_some(),
        "formation reached on local sensing"
    );
    let log = swarm.log("follower-0");
    assert!(log.contains("fallback: broadcast stale"), "{log}");
    // The world saw the leader come and die.
    let changes: Vec<_> = rec.leader_events.iter().map(|e| e.change).collect();
    use world::record::LeaderChange;
    assert_eq!(
        changes,
        [LeaderChange::Joined, LeaderChange::Died],
        "{:?}",
        rec.leader_events
    );
    assert!(rec.leader_events[1].tick >= 20);
}

#[test]
fn killed_world_makes_every_other_process_exit_nonzero_within_two_seconds() {
    let _g = serial();
    let dir = scratch("world");
    let cfg = config_with(&dir, PACED);
    let mut swarm = Swarm::start(
        &instance("world"),
        &dir,
        &cfg,
        3,
        3,
        2000,
        true,
        Duration::ZERO,
    );
    swarm.wait_tick(20, Duration::from_secs(30));
    let t0 = Instant::now();
    Swarm::sigkill(&mut swarm.world);
    let l = Swarm::wait(&mut swarm.leader, Duration::from_secs(5)).expect("leader exited");
    let f: Vec<_> = swarm
        .followers
        .iter_mut()
        .map(|c| Swarm::wait(c, Duration::from_secs(5)).expect("follower exited"))
        .collect();
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(2), "took {took:?}");
    assert!(!l.success() && f.iter().all(|s| !s.success()));
    for name in ["leader", "follower-0", "follower-1", "follower-2"] {
        let log = swarm.log(name);
        assert!(log.contains("the world is gone"), "{name}: {log}");
    }
}

#[test]
fn two_swarms_with_different_instances_run_at_once() {
    let _g = serial();
    let (a, b) = (scratch("twoa"), scratch("twob"));
    let (ia, ib) = (instance("twoa"), instance("twob"));
    let (da, db) = (
        a.to_str().unwrap().to_string(),
        b.to_str().unwrap().to_string(),
    );
    let ta = std::thread::spawn(move || {
        run_launcher(&[
            "--followers",
            "2",
            "--no-kill",
            "--max-ticks",
            "400",
            "--seed",
            "4",
            "--instance",
            &ia,
            "--run-dir",
            &da,
        ])
    });
    let tb = std::thread::spawn(move || {
        run_launcher(&[
            "--followers",
            "3",
            "--no-kill",
            "--max-ticks",
            "400",
            "--seed",
            "5",
            "--instance",
            &ib,
            "--run-dir",
            &db,
        ])
    });
    let (ra, rb) = (ta.join().unwrap(), tb.join().unwrap());
    assert!(ra.0.success(), "{}", ra.1);
    assert!(rb.0.success(), "{}", rb.1);
    let (sa, sb) = (summary(&a), summary(&b));
    assert_eq!(
        (sa["followers"].as_u64(), sb["followers"].as_u64()),
        (Some(2), Some(3))
    );
    assert_eq!(
        (sa["seed"].as_u64(), sb["seed"].as_u64()),
        (Some(4), Some(5))
    );
}

#[test]
fn relaunch_after_everything_was_sigkilled_works() {
    let _g = serial();
    let dir = scratch("relaunch");
    let cfg = config_with(&dir, PACED);
    let name = instance("relaunch");
    let swarm = Swarm::start(&name, &dir, &cfg, 3, 6, 2000, true, Duration::ZERO);
    swarm.wait_tick(20, Duration::from_secs(30));
    swarm.abandon();
    // Every process died without cleaning up: its node is left behind as dead.
    let inst = ipc_types::Instance::new(&name).unwrap();
    let stale = ipc_types::services::list_nodes(&inst).unwrap();
    for n in ["world", "leader", "follower-0", "follower-2"] {
        assert!(
            stale.dead.contains(&n.to_string()),
            "{n} not left dead: {stale:?}"
        );
    }
    let dir2 = scratch("relaunch2");
    let mut swarm = Swarm::start(&name, &dir2, &cfg, 3, 6, 300, true, Duration::ZERO);
    let (w, l, f) = swarm.wait_all(Duration::from_secs(60));
    assert!(w.expect("world exited").success(), "{}", swarm.log("world"));
    assert!(l.is_some_and(|s| s.success()));
    assert!(f.iter().all(|s| s.is_some_and(|s| s.success())));
    assert!(swarm.record().phases()[0].formed_tick.is_some());
    assert!(
        swarm.monitor().dead_node_names().unwrap().is_empty(),
        "stale nodes were cleaned up"
    );
}

/// Runs `cmd` and asserts that it fails with `needle` in its standard error.
fn fails_naming(cmd: &mut std::process::Command, needle: &str) {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains(needle),
        "{cmd:?} should fail naming {needle:?}: {err}"
    );
}

#[test]
fn bad_cli_and_config_values_are_clear_errors() {
    let _g = serial();
    let dir = scratch("badcfg");
    let bad = dir.join("bad.toml");
    let text = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    std::fs::write(&bad, text.replace("dt = 0.1", "dt = -1.0")).unwrap();
    for (bin, args) in [
        (
            "world",
            vec!["run", "--followers", "3", "--config", bad.to_str().unwrap()],
        ),
        ("leader", vec!["--config", bad.to_str().unwrap()]),
        (
            "follower",
            vec!["--id", "0", "--config", bad.to_str().unwrap()],
        ),
    ] {
        fails_naming(command(bin).args(&args), "physics.dt");
    }
    let cfg = workspace_root().join("config/default.toml");
    for (args, needle) in [
        (vec!["run", "--followers", "0"], "followers"),
        (vec!["run", "--followers", "65"], "followers"),
        (
            vec!["run", "--followers", "3", "--instance", "bad name"],
            "instance",
        ),
    ] {
        fails_naming(
            command("world")
                .args(&args)
                .args(["--config", cfg.to_str().unwrap()]),
            needle,
        );
    }
    // A learned controller whose weights are missing is a start-up error naming the file.
    let nopolicy = config_with(
        &dir,
        &[(
            "policy = \"models/policy/semantic/hybrid\"",
            "policy = \"/nonexistent/hybrid\"",
        )],
    );
    fails_naming(
        command("follower").args([
            "--id",
            "0",
            "--instance",
            &instance("nopol"),
            "--config",
            nopolicy.to_str().unwrap(),
        ]),
        "/nonexistent/hybrid",
    );
    // The semantic codec's files: missing for leader and follower, corrupt for a follower.
    let nocodec = config_with(
        &dir,
        &[(
            "codec = \"models/codec/semantic\"",
            "codec = \"/nonexistent/codec\"",
        )],
    );
    for (bin, id) in [("leader", None), ("follower", Some("0"))] {
        let mut cmd = command(bin);
        if let Some(id) = id {
            cmd.args(["--id", id]);
        }
        fails_naming(
            cmd.args(["--instance", &instance("nocodec"), "--config"])
                .arg(&nocodec),
            "/nonexistent/codec/",
        );
    }
    let broken = dir.join("broken-codec");
    std::fs::create_dir_all(&broken).unwrap();
    for f in std::fs::read_dir(workspace_root().join("models/codec/semantic")).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, broken.join(f.file_name().unwrap())).unwrap();
    }
    let weights = broken.join("decoder-0.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    let corrupt = config_with(
        &dir,
        &[(
            "codec = \"models/codec/semantic\"",
            &format!("codec = {:?}", broken.to_str().unwrap()),
        )],
    );
    fails_naming(
        command("follower")
            .args(["--id", "0", "--instance", &instance("badcodec"), "--config"])
            .arg(&corrupt),
        "decoder-0.safetensors",
    );
    fails_naming(
        command("world").args(["run", "--followers", "3", "--config", "/nonexistent.toml"]),
        "/nonexistent.toml",
    );
    // The digital chain's settings, from the command line and from a file.
    fails_naming(
        command("swarm").args([
            "run",
            "--followers",
            "3",
            "--scheme",
            "digital",
            "--digital-qam",
            "8",
            "--run-dir",
            dir.join("badqam").to_str().unwrap(),
        ]),
        "broadcast.digital.qam",
    );
    let badbudget = dir.join("bad-budget.toml");
    std::fs::write(
        &badbudget,
        text.replace("budget = \"equal-bandwidth\"", "budget = \"whatever\""),
    )
    .unwrap();
    fails_naming(
        command("leader").args(["--config", badbudget.to_str().unwrap()]),
        "broadcast.digital.budget",
    );
}

#[test]
fn sigint_to_the_launcher_stops_every_process() {
    let _g = serial();
    let dir = scratch("sigint");
    let cfg = config_with(&dir, PACED);
    let name = instance("sigint");
    let mut launcher = command("swarm")
        .args([
            "run",
            "--bin-dir",
            bin_dir().to_str().unwrap(),
            "--followers",
            "3",
            "--no-kill",
        ])
        .args(["--max-ticks", "100000", "--config", cfg.to_str().unwrap()])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(dir.join("launcher.err")).unwrap())
        .spawn()
        .unwrap();
    // Wait until the swarm is running: world, leader, three followers, the launcher's
    // monitor and the recorder alive.
    let inst = ipc_types::Instance::new(&name).unwrap();
    let t0 = Instant::now();
    while ipc_types::services::list_nodes(&inst).unwrap().alive.len() < 7 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "swarm did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(processes_with_arg(&name).len(), 7, "launcher + 6 children");
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(launcher.id() as i32),
        nix::sys::signal::Signal::SIGINT,
    )
    .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = launcher.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "launcher did not stop"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let err = std::fs::read_to_string(dir.join("launcher.err")).unwrap();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(
        processes_with_arg(&name).is_empty(),
        "processes left behind: {:?}",
        processes_with_arg(&name)
    );
    let nodes = ipc_types::services::list_nodes(&inst).unwrap();
    assert!(nodes.alive.is_empty() && nodes.dead.is_empty(), "{nodes:?}");
    // The world stopped cleanly and still left its record.
    let rec = world::RunRecord::load(&dir.join("trajectory.bin")).unwrap();
    assert_eq!(rec.summary.end, world::record::EndReason::Stopped);
}

#[test]
fn shipped_policy_drives_the_followers() {
    let _g = serial();
    let dir = scratch("policy");
    assert!(
        workspace_root()
            .join("models/policy/semantic/hybrid.safetensors")
            .is_file(),
        "the shipped hybrid policy is missing: run `swarm train policy`"
    );
    // The default controller.
    let cfg = config_with(&dir, &[]);
    // Whether the swarm forms is the evaluation's business (swarm eval policy / formation);
    // here: the real processes load the shipped weights, decide with them, and the policy
    // brings the swarm towards its pattern.
    let (_, out) = run_launcher(&[
        "--followers",
        "4",
        "--no-kill",
        "--max-ticks",
        "300",
        "--config",
        cfg.to_str().unwrap(),
        "--instance",
        &instance("policy"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let rec = world::RunRecord::load(&dir.join("trajectory.bin"))
        .unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(rec.summary.ticks, 300, "{out}");
    let policy_ticks = rec
        .frames
        .iter()
        .filter(|f| {
            f.modes
                .iter()
                .all(|m| ActionMode(*m).has(ActionMode::POLICY))
        })
        .count();
    assert!(
        policy_ticks >= 299,
        "every follower decided with the learned policy: {policy_ticks} ticks"
    );
    let (first, last) = (
        rec.frames[0].formation_error,
        rec.frames.last().unwrap().formation_error,
    );
    assert!(
        last < 0.25 * first,
        "the policy closes in on the pattern: {first:.2} m -> {last:.2} m"
    );
}

/// Runs 3 followers for 300 ticks in instance `name` beside a rogue process `exe args...`
/// (its output in `dir/<tag>.out` and `.err`) and waits for the rogue to stop after the
/// run. Returns the launcher's status and output and how many messages the rogue says it
/// sent ("sent N").
fn run_beside_rogue(
    dir: &std::path::Path,
    name: &str,
    tag: &str,
    exe: &str,
    args: &[&str],
) -> (std::process::ExitStatus, String, u64) {
    let mut rogue = std::process::Command::new(exe)
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(dir.join(format!("{tag}.out"))).unwrap())
        .stderr(std::fs::File::create(dir.join(format!("{tag}.err"))).unwrap())
        .spawn()
        .unwrap();
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--no-kill",
        "--max-ticks",
        "300",
        "--instance",
        name,
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let t0 = Instant::now();
    let rogue_status = loop {
        if let Some(s) = rogue.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(5) {
            let _ = rogue.kill();
            panic!("{tag} did not stop after the run: {out}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let said = std::fs::read_to_string(dir.join(format!("{tag}.out"))).unwrap()
        + &std::fs::read_to_string(dir.join(format!("{tag}.err"))).unwrap();
    assert!(rogue_status.success(), "{said}");
    let sent: u64 = said
        .split("sent ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{said}"));
    (status, out, sent)
}

#[test]
fn malformed_broadcast_frames_are_refused_counted_and_the_swarm_still_forms() {
    let _g = serial();
    let dir = scratch("garbage");
    let name = instance("garbage");
    // A second publisher on the broadcast service, beside the leader, sending a malformed
    // frame every 2 ms from the world's start to its final state (300 ticks take well under
    // a second since the decode gate, so 10 ms gave fewer than 50 frames).
    let (status, out, sent) = run_beside_rogue(
        &dir,
        &name,
        "bad-broadcaster",
        env!("CARGO_BIN_EXE_bad-broadcaster"),
        &[
            "--instance",
            &name,
            "--period-ms",
            "2",
            "--startup-ms",
            "30000",
        ],
    );
    assert!(sent > 50, "{sent} frames sent");

    // The swarm formed and nobody died or crashed.
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["deaths"].as_array().unwrap().len(), 0, "{out}");
    assert_eq!(s["unexpected_deaths"], 0, "{out}");
    assert!(s["ticks_to_formation"].as_u64().is_some(), "{out}");

    // The followers' rejections reached the summary, each as its follower counted it.
    let total = s["follower_rejected_frames_total"].as_u64().unwrap();
    assert!(total > 0, "{out}");
    assert!(
        out.contains(&format!("the followers {total} malformed broadcast frames")),
        "{out}"
    );
    let per: Vec<u64> = s["follower_rejected_frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(per.len(), 3);
    assert_eq!(per.iter().sum::<u64>(), total);
    for (id, &n) in per.iter().enumerate() {
        let log = std::fs::read_to_string(dir.join(format!("logs/follower-{id}.log"))).unwrap();
        let summary_line = log
            .lines()
            .find(|l| l.contains("follower summary"))
            .unwrap_or_else(|| panic!("follower {id} did not exit cleanly:\n{log}"));
        assert_eq!(
            log_field(summary_line, "rejected_frames"),
            Some(n.to_string().as_str()),
            "follower {id}: {summary_line}"
        );
        assert!(n > 0, "follower {id} refused nothing: {summary_line}");
        // Each kind was logged once, however often it came.
        let kinds: Vec<&str> = log
            .lines()
            .filter(|l| l.contains("rejected broadcast frame"))
            .map(|l| log_field(l, "kind").unwrap_or_else(|| panic!("{l}")))
            .collect();
        let distinct: std::collections::BTreeSet<&str> = kinds.iter().copied().collect();
        assert_eq!(kinds.len(), distinct.len(), "follower {id}: {kinds:?}");
        assert!(distinct.len() >= 3, "follower {id}: {kinds:?}");
        // `rejected_frame_kinds=version: 5, length: 3 rejected_states=...`
        let by_kind = summary_line
            .split(" rejected_frame_kinds=")
            .nth(1)
            .and_then(|r| r.split(" rejected_states=").next())
            .unwrap_or_else(|| panic!("follower {id}: {summary_line}"));
        for k in &distinct {
            assert!(
                by_kind.contains(&format!("{k}: ")),
                "follower {id}: {k} not in {by_kind:?}"
            );
        }
    }
    for name in ["world", "leader"] {
        let log = std::fs::read_to_string(dir.join(format!("logs/{name}.log"))).unwrap();
        assert!(log.contains(&format!("{name} summary")), "{name}:\n{log}");
    }
}

/// Runs `followers` followers on `scheme` at `snr_db` (AWGN) for `ticks` ticks; returns the
/// run's summary and the launcher's output.
fn run_scheme(
    tag: &str,
    scheme: &str,
    snr_db: &str,
    followers: &str,
    ticks: &str,
) -> (serde_json::Value, String, std::path::PathBuf) {
    let dir = scratch(tag);
    let cfg = config_with(&dir, &[("snr_db = 5.0", &format!("snr_db = {snr_db}"))]);
    let args = scheme_args(tag, scheme, followers, ticks, &cfg, &dir);
    let (status, out) = run_launcher(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(status.success(), "{out}");
    (summary(&dir), out, dir)
}

/// The launcher's arguments for `scheme` (its name, then any options of its own, e.g.
/// `digital --digital-source webp`).
fn scheme_args(
    tag: &str,
    scheme: &str,
    followers: &str,
    ticks: &str,
    cfg: &std::path::Path,
    dir: &std::path::Path,
) -> Vec<String> {
    let mut args: Vec<String> = [
        "--followers",
        followers,
        "--no-kill",
        "--max-ticks",
        ticks,
        "--config",
        cfg.to_str().unwrap(),
        "--instance",
        &instance(tag),
        "--run-dir",
        dir.to_str().unwrap(),
        "--scheme",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(scheme.split_whitespace().map(str::to_string));
    args
}

/// The source coder the leader said it flies (`leader up ... source=`).
fn leader_source(dir: &std::path::Path) -> String {
    let log = std::fs::read_to_string(dir.join("logs/leader.log")).unwrap();
    let line = log
        .lines()
        .find(|l| l.contains("leader up"))
        .unwrap_or_else(|| panic!("no `leader up` line:\n{log}"));
    log_field(line, "source")
        .unwrap_or_else(|| panic!("no source in {line}"))
        .to_string()
}

/// The followers' summary lines' `field`, per follower.
fn follower_counts(dir: &std::path::Path, n: usize, field: &str) -> Vec<u64> {
    (0..n)
        .map(|id| {
            let log = std::fs::read_to_string(dir.join(format!("logs/follower-{id}.log"))).unwrap();
            let line = log
                .lines()
                .find(|l| l.contains("follower summary"))
                .unwrap_or_else(|| panic!("follower {id} did not exit cleanly:\n{log}"));
            log_field(line, field)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("no {field} in {line}"))
        })
        .collect()
}

#[test]
fn the_digital_schemes_run_end_to_end_and_count_what_the_channel_drops() {
    let _g = serial();
    // The obstacle list at 5 dB (4-QAM 1/3): every frame decodes, no image, no detector.
    let (s, out, dir) = run_scheme("dlist", "digital-list", "5.0", "3", "300");
    assert_eq!(s["scheme"], "digital-list", "{out}");
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["follower_dropped_frames_total"], 0, "{out}");
    assert_eq!(s["follower_rejected_frames_total"], 0, "{out}");
    assert!(
        follower_counts(&dir, 3, "frames").iter().all(|&f| f > 0),
        "{out}"
    );

    // The paper's baseline (16-QAM 2/3 at the semantic scheme's bandwidth) at 20 dB, with
    // the build's source coder (BPG in a build with the `bpg` feature, as CI's) and with
    // WebP: above its cliff, frames decode and none is dropped.
    let (s, out, dir) = run_scheme("dclear", "digital", "20.0", "3", "300");
    let auto = leader_source(&dir);
    if std::env::var_os("CI").is_some() {
        assert_eq!(auto, "bpg", "CI builds with the bpg feature: {out}");
    }
    for (tag, scheme, want) in [
        ("dclear", "digital", auto.as_str()),
        ("dwebp", "digital --digital-source webp", "webp"),
    ] {
        let (s, out, dir) = if tag == "dclear" {
            (s.clone(), out.clone(), dir.clone())
        } else {
            run_scheme(tag, scheme, "20.0", "3", "300")
        };
        assert_eq!(leader_source(&dir), want, "{out}");
        assert_eq!(s["success"], true, "{out}");
        assert_eq!(s["follower_dropped_frames_total"], 0, "{out}");
        assert_eq!(s["follower_rejected_frames_total"], 0, "{out}");
        assert!(
            follower_counts(&dir, 3, "frames").iter().all(|&f| f > 0),
            "{scheme}: {out}"
        );
    }
    if auto == "webp" {
        // A build without the feature refuses BPG before any process starts, naming it.
        let dir = scratch("dnobpg");
        let cfg = config_with(&dir, &[]);
        let args = scheme_args(
            "dnobpg",
            "digital --digital-source bpg",
            "3",
            "100",
            &cfg,
            &dir,
        );
        let (status, out) = run_launcher(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(!status.success(), "{out}");
        assert!(out.contains("feature `bpg`"), "{out}");
    }

    // At 3 dB, below it: every frame fails its CRC, is dropped and counted as a drop (not as
    // a malformed frame), the followers fall back to local sensing, and the swarm still forms.
    let (s, out, dir) = run_scheme("dcliff", "digital", "3.0", "3", "300");
    assert_eq!(s["success"], true, "{out}");
    let dropped = s["follower_dropped_frames_total"].as_u64().unwrap();
    assert!(dropped > 0, "{out}");
    assert_eq!(s["follower_rejected_frames_total"], 0, "{out}");
    assert!(
        out.contains(&format!("dropped {dropped} digital frames")),
        "{out}"
    );
    assert_eq!(follower_counts(&dir, 3, "frames"), [0, 0, 0], "{out}");
    assert_eq!(
        follower_counts(&dir, 3, "dropped_frames")
            .iter()
            .sum::<u64>(),
        dropped,
        "{out}"
    );
    assert!(s["fallback_ticks"].as_u64().unwrap() > 0, "{out}");
}

#[test]
fn a_process_speaking_for_another_follower_is_ignored_and_the_swarm_forms() {
    let _g = serial();
    let dir = scratch("impostor");
    let name = instance("impostor");
    // Once follower 1 has answered (and is bound), a second process answers every state
    // for it, at full throttle towards the arena's corner.
    let (status, out, sent) = run_beside_rogue(
        &dir,
        &name,
        "impostor",
        env!("CARGO_BIN_EXE_impostor"),
        &[
            "--instance",
            &name,
            "--id",
            "1",
            "--after-tick",
            "3",
            "--push",
            "5,5",
        ],
    );
    assert!(sent > 50, "{sent} actions sent");

    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    // Every impostor action that reached the world was refused and counted by kind.
    let refused = s["rejected_actions"].as_u64().unwrap();
    assert!(
        refused > 0 && refused <= sent,
        "refused {refused} of {sent}: {out}"
    );
    let world = std::fs::read_to_string(dir.join("logs/world.log")).unwrap();
    assert!(
        world.contains("impostor") && world.contains("answers for that follower"),
        "{world}"
    );
    // Follower 1 flew on its own actions: no acceleration the world stepped it with is the
    // impostor's (the record keeps them as commanded).
    let rec = world::RunRecord::load(&dir.join("trajectory.bin")).unwrap();
    let pushed = rec
        .frames
        .iter()
        .filter(|f| f.accel[1] == [5.0, 5.0])
        .count();
    assert_eq!(pushed, 0, "follower 1 was steered by the impostor");
}

/// A MASIA policy trained on same-tick messages runs a two-phase tick: every follower sends
/// its message of tick t and waits for the others' of the same tick before it acts, so the
/// first tick's messages are heard too and none goes missing on one host.
#[test]
fn masia_same_tick_followers_hear_this_ticks_messages() {
    let _g = serial();
    let dir = scratch("masia-same-tick");
    let stem = workspace_root().join("models/policy/masia-same-tick/masia");
    assert!(
        stem.with_extension("safetensors").is_file(),
        "the shipped same-tick MASIA policy is missing: run `swarm train policy --method \
         masia --masia-messages same-tick`"
    );
    let (n, ticks) = (3usize, 200u64);
    let (status, out) = run_launcher(&[
        "--controller",
        "masia",
        "--set",
        &format!("controller.masia_policy={}", stem.display()),
        "--followers",
        &n.to_string(),
        "--no-kill",
        "--max-ticks",
        &ticks.to_string(),
        "--instance",
        &instance("masia2"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    for id in 0..n {
        let log = std::fs::read_to_string(dir.join(format!("logs/follower-{id}.log"))).unwrap();
        assert!(
            log.contains("same-tick"),
            "follower {id} did not load the same-tick policy"
        );
        let c = peer_counts(&dir, id);
        let line = &c.line;
        assert_eq!(c.ticks, ticks, "{line}");
        assert_eq!(c.rejected, 0, "{line}");
        // Every peer's message of every tick, the first included (previous-tick timing
        // has none at tick 0), within the wait.
        for peer in (0..n).filter(|p| *p != id) {
            assert_eq!(c.used[peer], c.ticks, "follower {id}, peer {peer}: {line}");
        }
        assert_eq!(c.missed, 0, "{line}");
    }
}

#[test]
fn masia_same_tick_first_tick_heard_when_one_follower_starts_early() {
    // Follower 0 up 1.5 s before its peers: without the world's roll call it took state 0
    // alone and sent its message of tick 0 before the others could hear it (the flake
    // this test makes certain).
    let _g = serial();
    let dir = scratch("masia-early");
    // The shipped same-tick configuration, merged over the defaults as every process does.
    let cfg = workspace_root().join("config/masia-same-tick.toml");
    let (n, ticks) = (3usize, 60u64);
    let mut swarm = Swarm::start(
        &instance("masia-early"),
        &dir,
        &cfg,
        n,
        4,
        ticks,
        true,
        Duration::from_millis(1500),
    );
    let (world, _, followers) = swarm.wait_all(Duration::from_secs(90));
    assert!(world.is_some_and(|s| s.success()), "{}", swarm.log("world"));
    for (id, status) in followers.iter().enumerate() {
        assert!(
            status.is_some_and(|s| s.success()),
            "follower {id}: {}",
            swarm.log(&format!("follower-{id}"))
        );
        let c = peer_counts(&dir, id);
        let line = &c.line;
        assert_eq!(c.ticks, ticks, "{line}");
        for peer in (0..n).filter(|p| *p != id) {
            assert_eq!(c.used[peer], ticks, "follower {id}, peer {peer}: {line}");
        }
        assert_eq!(c.missed, 0, "{line}");
    }
    let world_log = swarm.log("world");
    assert!(
        world_log.contains("every follower answered the roll call"),
        "{world_log}"
    );
}

#[test]
fn masia_followers_hear_every_live_peer_and_reform_after_a_kill() {
    let _g = serial();
    let dir = scratch("masia");
    assert!(
        workspace_root()
            .join("models/policy/masia/masia.safetensors")
            .is_file(),
        "the shipped MASIA policy is missing: run `swarm train policy --method masia`"
    );
    let (n, kill_at, ticks) = (4usize, 120u64, 400u64);
    let (status, out) = run_launcher(&[
        "--controller",
        "masia",
        "--followers",
        &n.to_string(),
        "--kill-at-tick",
        &kill_at.to_string(),
        "--kill-id",
        "1",
        "--max-ticks",
        &ticks.to_string(),
        "--instance",
        &instance("masia"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(status.success(), "{out}");
    let s = summary(&dir);
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(
        s["placement"],
        serde_json::json!(["here: world, leader, 4 followers 0, 1, 2, 3"])
    );
    let rec = world::RunRecord::load(&dir.join("trajectory.bin")).unwrap();
    // Every live follower decided with MASIA on every tick (follower 1 until it was
    // killed: until the world declares it dead, it records what it flew for it; the last
    // frame is the final state, which nobody answers).
    let not_masia: Vec<(u64, usize, u32)> = rec
        .frames
        .iter()
        .flat_map(|f| {
            f.modes
                .iter()
                .zip(&f.alive)
                .enumerate()
                .filter(move |(id, (m, alive))| {
                    **alive
                        && f.tick < ticks
                        && (*id != 1 || f.tick < kill_at)
                        && !ActionMode(**m).has(ActionMode::MASIA)
                })
                .map(move |(id, (m, _))| (f.tick, id, *m))
        })
        .collect();
    assert!(
        not_masia.is_empty(),
        "(tick, follower, mode) not decided by MASIA: {not_masia:?}"
    );
    assert!(
        s["deaths"][0]["ticks_to_reform"].as_u64().is_some(),
        "{out}"
    );
    let died = s["deaths"][0]["tick"].as_u64().unwrap();
    assert!((kill_at..kill_at + 60).contains(&died), "{out}");
    // Every survivor used a message of every other survivor on (nearly) every tick it
    // answered, and follower 1's only until it was killed; none was refused.
    for id in [0usize, 2, 3] {
        let PeerCounts {
            line,
            ticks: answered,
            used,
            rejected,
            ..
        } = peer_counts(&dir, id);
        assert!(answered >= ticks - 5, "{line}");
        assert_eq!(rejected, 0, "{line}");
        for peer in (0..n).filter(|p| *p != id) {
            if peer == 1 {
                // Until the tick it was killed at (the monitor sees tick 120 some ticks
                // late at a few hundred ticks per second; the summary has the tick).
                assert!(
                    (died - 10..=died + 1).contains(&used[1]),
                    "follower {id} heard the follower killed at tick {died} {} times: {line}",
                    used[1]
                );
            } else {
                assert!(
                    used[peer] + 5 >= answered,
                    "follower {id} heard follower {peer} on {} of {answered} ticks: {line}",
                    used[peer]
                );
            }
        }
    }
}
