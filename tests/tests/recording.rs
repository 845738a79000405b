//! The recorder: `run.mcap` written while the run flies (every topic, protobuf messages
//! that decode, log times in order), the live Foxglove WebSocket server, and the recording
//! a SIGKILLed run leaves.

use prost::Message;
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};
use swarm_tests::*;

/// A paced world (100 ticks/s) so that a live client and a kill land mid-run.
const PACED: &[(&str, &str)] = &[("pace_hz = 0.0", "pace_hz = 100.0")];

/// Every topic of the recording with its schema name and encoding.
const TOPICS: [(&str, &str); 8] = [
    ("/world/scene", "foxglove.SceneUpdate"),
    ("/world/poses", "foxglove.PosesInFrame"),
    ("/tf", "foxglove.FrameTransforms"),
    ("/world/state", "sbcworldstate.SbcWorldState"),
    ("/followers/action", "sbcfolloweraction.SbcFollowerAction"),
    ("/leader/semantic_image", "foxglove.RawImage"),
    ("/follower/0/reconstruction", "foxglove.RawImage"),
    ("/log", "foxglove.Log"),
];

/// `SbcWorldState` as the recorder's derived schema lays it out (fields numbered in
/// order), decoded independently of the writer's code.
#[derive(Clone, PartialEq, prost::Message)]
struct WorldState {
    #[prost(uint64, tag = "1")]
    stamp_ns: u64,
    #[prost(uint64, tag = "2")]
    tick: u64,
    #[prost(uint32, tag = "3")]
    formation_size: u32,
    #[prost(double, tag = "4")]
    formation_error: f64,
    #[prost(double, tag = "5")]
    reward: f64,
    #[prost(double, tag = "6")]
    target_x: f64,
    #[prost(double, tag = "7")]
    target_y: f64,
    #[prost(bool, repeated, tag = "8")]
    alive: Vec<bool>,
    #[prost(double, repeated, tag = "9")]
    x: Vec<f64>,
}

/// The messages of a recording: (topic, schema name, encoding, log time, payload); reads a
/// file cut short (a killed writer) up to its last whole chunk.
fn read_mcap(path: &std::path::Path) -> Vec<(String, String, String, u64, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .unwrap();
    stream
        .map_while(|m| {
            m.inspect_err(|e| eprintln!("{}: reading stopped: {e}", path.display()))
                .ok()
        })
        .map(|m| {
            let schema = m
                .channel
                .schema
                .as_ref()
                .expect("every channel has a schema");
            (
                m.channel.topic.clone(),
                schema.name.clone(),
                m.channel.message_encoding.clone(),
                m.log_time,
                m.data.to_vec(),
            )
        })
        .collect()
}

/// Entities of live followers in a scene (`follower-<k>`; a dead one is `fallen-<k>`).
fn live_followers(scene: &foxglove::messages::SceneUpdate) -> usize {
    scene
        .entities
        .iter()
        .filter(|e| e.id.starts_with("follower-"))
        .count()
}

#[test]
fn a_run_is_recorded_while_it_flies_and_every_message_decodes() {
    let _g = serial();
    let dir = scratch("recording");
    let (status, out) = run_launcher(&[
        "--followers",
        "3",
        "--no-kill",
        "--max-ticks",
        "200",
        "--instance",
        &instance("recording"),
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert!(status.success(), "{out}");
    let path = dir.join("run.mcap");
    assert!(out.contains(&path.display().to_string()), "{out}");
    let msgs = read_mcap(&path);
    let mut counts = BTreeMap::<&str, usize>::new();
    let mut log_names = BTreeSet::new();
    let mut last_time = 0;
    for (topic, schema, encoding, time, data) in &msgs {
        let (t, s) = TOPICS
            .iter()
            .find(|(t, _)| t == topic)
            .unwrap_or_else(|| panic!("unexpected topic {topic}"));
        assert_eq!(
            (schema.as_str(), encoding.as_str()),
            (*s, "protobuf"),
            "{t}"
        );
        assert!(*time >= last_time, "log times go back at {t}");
        last_time = *time;
        *counts.entry(t).or_default() += 1;
        match *t {
            "/world/scene" => {
                let scene = foxglove::messages::SceneUpdate::decode(data.as_slice()).unwrap();
                assert_eq!(live_followers(&scene), 3);
            }
            "/world/state" => {
                let s = WorldState::decode(data.as_slice()).unwrap();
                assert_eq!((s.alive.len(), s.x.len()), (3, 3), "{s:?}");
            }
            "/leader/semantic_image" | "/follower/0/reconstruction" => {
                let img = foxglove::messages::RawImage::decode(data.as_slice()).unwrap();
                assert_eq!(img.data.len() as u32, img.width * img.height, "{t}");
            }
            "/log" => {
                let log = foxglove::messages::Log::decode(data.as_slice()).unwrap();
                log_names.insert(log.name);
            }
            _ => {}
        }
    }
    let rec = world::RunRecord::load(&dir.join("trajectory.bin")).unwrap();
    // Every tick's state once (the heartbeats' repeats are not), the final one included,
    // but for those a recorder that fell behind lost and counted (the swarm never waits).
    let recorder = std::fs::read_to_string(dir.join("logs/recorder.log")).unwrap();
    let summary = recorder
        .lines()
        .find(|l| l.contains("recorder summary"))
        .unwrap();
    let missed: usize = log_field(summary, "missed_states")
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(
        counts["/world/state"] + missed,
        rec.frames.len(),
        "{counts:?}"
    );
    assert!(
        missed < rec.frames.len() / 4,
        "{missed} of {} states lost",
        rec.frames.len()
    );
    assert_eq!(counts["/world/scene"], counts["/world/state"]);
    // About one action per follower and tick (the recorder may fall behind too).
    assert!(
        counts["/followers/action"] >= 2 * rec.frames.len(),
        "{counts:?}"
    );
    assert!(counts["/leader/semantic_image"] > 10, "{counts:?}");
    assert!(counts["/follower/0/reconstruction"] >= 1, "{counts:?}");
    assert_eq!(counts["/tf"], counts["/world/state"]);
    assert_eq!(counts.len(), 8, "{counts:?}");
    for name in ["world", "leader", "follower-0", "follower-2", "recorder"] {
        assert!(
            log_names.contains(name),
            "no /log lines of {name}: {log_names:?}"
        );
    }
    // The schemas are FileDescriptorSets naming the message.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished file has a summary");
    let state = summary
        .schemas
        .values()
        .find(|s| s.name == "sbcworldstate.SbcWorldState")
        .unwrap();
    assert_eq!(state.encoding, "protobuf");
    let fds = prost_types::FileDescriptorSet::decode(&state.data[..]).unwrap();
    assert!(fds.file.iter().any(|f| f
        .message_type
        .iter()
        .any(|m| m.name.as_deref() == Some("SbcWorldState"))));
    // `swarm export mcap` rebuilds one from the record and the logs, through the same code.
    let export = command("swarm")
        .args(["export", "mcap", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(export.status.success(), "{:?}", export);
    let rebuilt = read_mcap(&dir.join("export.mcap"));
    let states = rebuilt.iter().filter(|m| m.0 == "/world/state").count();
    assert_eq!(states, rec.frames.len());
    assert!(rebuilt.iter().any(|m| m.0 == "/log"));
}

#[test]
fn a_sigkilled_run_leaves_a_recording_that_reads_back() {
    let _g = serial();
    let dir = scratch("recording-kill");
    let cfg = config_with(&dir, PACED);
    let name = instance("recording-kill");
    let mut launcher = command("swarm")
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args(["--followers", "3", "--no-kill", "--max-ticks", "2000"])
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--set",
            "recording.flush_ms=200",
        ])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let watch =
        ipc_types::SwarmNode::create(&ipc_types::Instance::new(&name).unwrap(), "e2e").unwrap();
    let states = watch.world_state_inbox().unwrap();
    let t0 = Instant::now();
    while !states.drain().unwrap().iter().any(|s| s.tick >= 150) {
        assert!(t0.elapsed() < Duration::from_secs(60), "no tick 150");
        states.wait(Duration::from_millis(20)).unwrap();
    }
    // Everything dies at once: the launcher and the recorder first, then the rest.
    let kill = |pid: u32| {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid as i32),
            nix::sys::signal::Signal::SIGKILL,
        );
    };
    kill(launcher.id());
    for pid in processes_with_arg(&name) {
        kill(pid);
    }
    let _ = launcher.wait();
    drop(states);
    drop(watch);
    let msgs = read_mcap(&dir.join("run.mcap"));
    let states: Vec<u64> = msgs
        .iter()
        .filter(|m| m.0 == "/world/state")
        .map(|m| WorldState::decode(m.4.as_slice()).unwrap().tick)
        .collect();
    // Up to the last flushed chunk: at 100 ticks/s and a flush every 200 ms, past tick 100.
    assert!(
        states.last().is_some_and(|&t| t >= 100),
        "last recorded tick {:?} of {} states",
        states.last(),
        states.len()
    );
    assert!(states.windows(2).all(|w| w[1] > w[0]), "ticks in order");
}

#[test]
fn a_live_run_is_served_to_foxglove_clients_and_the_killed_follower_leaves_the_scene() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message as Ws};
    let _g = serial();
    let dir = scratch("live");
    let cfg = config_with(&dir, PACED);
    let name = instance("live");
    // A port of this test's own (the default 8765 may be in use on a developer's machine).
    let port = 18_000 + (std::process::id() % 2000) as u16;
    let addr = format!("127.0.0.1:{port}");
    let mut launcher = command("swarm")
        .args(["run", "--bin-dir", bin_dir().to_str().unwrap()])
        .args([
            "--followers",
            "3",
            "--kill-at-tick",
            "250",
            "--kill-id",
            "1",
        ])
        .args(["--max-ticks", "600", "--live", &addr])
        .args(["--config", cfg.to_str().unwrap()])
        .args(["--instance", &name, "--run-dir", dir.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::fs::File::create(dir.join("launcher.out")).unwrap())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let seen = rt.block_on(async {
        // The server comes up with the recorder, before the world.
        let t0 = Instant::now();
        let mut ws = loop {
            let mut req = format!("ws://{addr}").into_client_request().unwrap();
            req.headers_mut()
                .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
            match tokio_tungstenite::connect_async(req).await {
                Ok((ws, resp)) => {
                    let proto = resp.headers().get("Sec-WebSocket-Protocol").cloned();
                    assert_eq!(proto.unwrap().to_str().unwrap(), "foxglove.sdk.v1");
                    break ws;
                }
                Err(_) if t0.elapsed() < Duration::from_secs(30) => {
                    tokio::time::sleep(Duration::from_millis(50)).await
                }
                Err(e) => panic!("no live server at {addr}: {e}"),
            }
        };
        let (mut info, mut channels) = (None, BTreeMap::<String, u64>::new());
        let mut subscribed = false;
        // Live followers in every scene received.
        let mut scenes: Vec<usize> = Vec::new();
        while t0.elapsed() < Duration::from_secs(60) {
            let msg = match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
                Ok(Some(Ok(m))) => m,
                _ => break,
            };
            match msg {
                Ws::Text(text) => {
                    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
                    match v["op"].as_str() {
                        Some("serverInfo") => info = Some(v),
                        Some("advertise") => {
                            for c in v["channels"].as_array().unwrap() {
                                assert_eq!(c["encoding"], "protobuf", "{c}");
                                channels.insert(
                                    c["topic"].as_str().unwrap().to_string(),
                                    c["id"].as_u64().unwrap(),
                                );
                            }
                        }
                        _ => {}
                    }
                }
                Ws::Binary(data) if data.first() == Some(&1) => {
                    let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
                    let payload = &data[13..];
                    if sub == 1 {
                        let scene = foxglove::messages::SceneUpdate::decode(payload).unwrap();
                        let pattern = scene.entities.iter().find(|e| e.id == "pattern").unwrap();
                        // The pattern is always the live followers'.
                        assert_eq!(pattern.cubes.len(), live_followers(&scene));
                        scenes.push(live_followers(&scene));
                    }
                }
                _ => {}
            }
            if !subscribed && channels.contains_key("/world/scene") {
                let sub = serde_json::json!({"op": "subscribe", "subscriptions": [
                    {"id": 1, "channelId": channels["/world/scene"]},
                ]});
                ws.send(Ws::Text(sub.to_string().into())).await.unwrap();
                subscribed = true;
            }
            // Enough seen: the killed follower has left the pattern.
            if scenes.contains(&2) && scenes.len() > 50 {
                break;
            }
        }
        (info, channels, scenes)
    });
    let (info, channels, scenes) = seen;
    let _ = launcher.wait();
    let out = std::fs::read_to_string(dir.join("launcher.out")).unwrap_or_default();
    let info = info.unwrap_or_else(|| panic!("no serverInfo: {out}"));
    assert!(info["name"].as_str().unwrap().contains("swarm"), "{info}");
    for (topic, _) in TOPICS
        .iter()
        .filter(|t| t.0 != "/follower/0/reconstruction")
    {
        assert!(
            channels.contains_key(*topic),
            "{topic} not advertised: {channels:?}"
        );
    }
    // One entity per live follower: three, then the killed one leaves for good.
    assert!(scenes.contains(&3), "{scenes:?}");
    let first_two = scenes
        .iter()
        .position(|&n| n == 2)
        .expect("the killed follower never left");
    assert!(scenes[first_two..].iter().all(|&n| n == 2), "{scenes:?}");
}
