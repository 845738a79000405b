//! Followers that come back (`swarm run --restart-dead`) on one host: a dead follower's
//! process is started again, the world lets the new process fly the dead id (never an
//! impostor), the pattern grows back, and the summary lists each return. The across-hosts
//! case (a lost host that returns) is in `hosts.rs`.

use std::time::{Duration, Instant};
use swarm_tests::*;

/// A paced world (100 ticks/s): the restart delay is wall-clock time, and an unpaced world
/// can end its episode before it passes.
const PACED: &[(&str, &str)] = &[("pace_hz = 0.0", "pace_hz = 100.0")];

fn summary(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).unwrap()
}

/// The incarnations follower `id`'s processes announced in its log, in order.
fn incarnations(dir: &std::path::Path, id: usize) -> Vec<String> {
    let log = std::fs::read_to_string(dir.join(format!("logs/follower-{id}.log"))).unwrap();
    log.lines()
        .filter(|l| l.contains("follower up"))
        .filter_map(|l| log_field(l, "process"))
        .map(str::to_string)
        .collect()
}

/// What every rejoin run must show: `id` returned once, as the restarted process, after the
/// launcher restarted it; the pattern for the full size formed again; no contact.
fn assert_returned(dir: &std::path::Path, out: &str, id: u64, n: u64) -> serde_json::Value {
    let s = summary(dir);
    let returns = s["returns"].as_array().unwrap();
    assert_eq!(returns.len(), 1, "{out}");
    let r = &returns[0];
    assert_eq!(r["id"], id, "{out}");
    let restarts = s["restarts"].as_array().unwrap();
    assert_eq!(restarts.len(), 1, "{out}");
    assert_eq!(restarts[0]["id"], id);
    let restarted_at = restarts[0]["tick"].as_u64().unwrap();
    assert_eq!(r["restarted_at_tick"], restarted_at, "{out}");
    let death = s["deaths"].as_array().unwrap()[0]["tick"].as_u64().unwrap();
    assert!(
        death <= restarted_at && restarted_at <= r["tick"].as_u64().unwrap(),
        "{out}"
    );
    // The process that flew again is the second one the log announced.
    let procs = incarnations(dir, id as usize);
    assert_eq!(procs.len(), 2, "{procs:?}");
    assert_eq!(r["process"], procs[1].as_str(), "{out}");
    assert_ne!(procs[0], procs[1]);
    assert_eq!(r["formation_size_after"], n, "{out}");
    assert!(r["ticks_to_reform"].as_u64().is_some(), "{out}");
    assert!(out.contains(&format!("follower {id} returned")), "{out}");
    assert_eq!(s["agent_collisions"], 0, "{out}");
    assert_eq!(s["obstacle_collisions"], 0, "{out}");
    s
}

#[test]
fn a_killed_follower_restarts_and_flies_again_never_an_impostor_in_its_place() {
    let _g = serial();
    let dir = scratch("rejoin");
    let name = instance("rejoin");
    let cfg = config_with(&dir, PACED);
    // An impostor answers for follower 1 from tick 3 on, before and after its death: it
    // was on the action service when 1 died, so it may never fly it.
    let mut rogue = std::process::Command::new(env!("CARGO_BIN_EXE_impostor"))
        .args(["--instance", &name, "--id", "1", "--after-tick", "3"])
        .args(["--push", "5,5"])
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(dir.join("impostor.out")).unwrap())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let (status, out) = run_launcher(&[
        "--followers",
        "4",
        "--kill-at-tick",
        "120",
        "--kill-id",
        "1",
        "--restart-dead",
        "--restart-delay-ms",
        "300",
        "--max-ticks",
        "500",
        "--config",
        cfg.to_str().unwrap(),
        "--instance",
        &name,
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let t0 = Instant::now();
    while rogue.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "impostor still runs");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(status.success(), "{out}");
    let s = assert_returned(&dir, &out, 1, 4);
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(s["deaths"][0]["cause"], "launcher", "{out}");
    // The impostor was refused while 1 lived and when it asked for the dead id.
    let world = std::fs::read_to_string(dir.join("logs/world.log")).unwrap();
    assert!(world.contains("answers for that follower"), "{world}");
    assert!(
        world.contains("may not return") && world.contains("did not answer for it"),
        "{world}"
    );
    // Follower 1 never flew on the impostor's push, before its death or after its return.
    let rec = world::RunRecord::load(&dir.join("trajectory.bin")).unwrap();
    assert!(rec.frames.iter().all(|f| f.accel[1] != [5.0, 5.0]));
    // It took off at rest, clear of every live follower by the configured distance.
    let r = &rec.returns[0];
    let f = rec.frames.iter().find(|f| f.tick == r.tick).unwrap();
    assert!(f.alive[1] && f.vel[1] == [0.0, 0.0] && f.pos[1] == r.at);
    for k in (0..4).filter(|&k| k != 1 && f.alive[k]) {
        let d = ((f.pos[k][0] - r.at[0]).powi(2) + (f.pos[k][1] - r.at[1]).powi(2)).sqrt();
        assert!(d >= rec.config.lockstep.return_clearance, "{d} from {k}");
    }
    // Before the death and after the return all four fly; between them three.
    let death = rec.deaths[0].tick;
    for f in &rec.frames {
        let live = f.alive.iter().filter(|a| **a).count();
        let expect = if f.tick >= death && f.tick < r.tick {
            3
        } else {
            4
        };
        assert_eq!(live, expect, "tick {}", f.tick);
    }
}

/// The hidden fault: a follower SIGKILLed by somebody else, which the launcher did not
/// plan, is restarted all the same.
#[test]
fn a_follower_killed_from_outside_is_restarted_and_returns() {
    let _g = serial();
    let dir = scratch("rejoin-outside");
    let name = instance("rejoin-outside");
    let cfg = config_with(&dir, PACED);
    let mut launcher = command("swarm")
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args(["--followers", "3", "--no-kill", "--restart-dead"])
        .args(["--max-ticks", "500", "--config", cfg.to_str().unwrap()])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(dir.join("launcher.out")).unwrap())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let watch =
        ipc_types::SwarmNode::create(&ipc_types::Instance::new(&name).unwrap(), "e2e").unwrap();
    let states = watch.world_state_inbox().unwrap();
    let t0 = Instant::now();
    while !states.drain().unwrap().iter().any(|s| s.tick >= 100) {
        assert!(t0.elapsed() < Duration::from_secs(60), "no tick 100");
        states.wait(Duration::from_millis(20)).unwrap();
    }
    let pid = follower_pid(&name, 2).expect("follower 2 running");
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    drop(states);
    drop(watch);
    let status = loop {
        if let Some(s) = launcher.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "launcher did not end"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = std::fs::read_to_string(dir.join("launcher.out")).unwrap();
    let s = assert_returned(&dir, &out, 2, 3);
    assert_eq!(s["deaths"][0]["cause"], "unexpected", "{out}");
    let previous = s["restarts"][0]["previous"].as_str().unwrap();
    assert!(
        previous.contains("killed by SIGKILL from outside the launcher"),
        "{previous}"
    );
    // Every formation reached, the unexpected death reported: exit 4.
    assert_eq!(s["success"], true, "{out}");
    assert_eq!(status.code(), Some(4), "{out}");
}
