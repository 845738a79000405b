//! A process that speaks for a follower it is not, for the end-to-end test of the world's
//! identity binding: it joins instance `--instance` once the world is up, waits until the
//! world has stepped past tick `--after-tick` (so the real follower has answered first and
//! is bound), then answers every state it sees for follower `--id` with a full-throttle
//! acceleration towards `--push x,y`, as the real follower would answer (same tick, current
//! format). It exits 0 when the world publishes its final state (or falls silent for 2 s),
//! printing how many actions it sent.
//!
//! Usage: `impostor --instance <name> --id <k> [--after-tick 5] [--push 5,5]`

use ipc_types::services::list_nodes;
use ipc_types::{ActionMode, FollowerAction, Instance, SwarmNode};
use std::time::{Duration, Instant};

struct Args {
    instance: Instance,
    id: u32,
    after_tick: u64,
    push: [f64; 2],
}

fn parse() -> Result<Args, String> {
    let (mut instance, mut id, mut after_tick, mut push) = (None, None, 5, [5.0, 5.0]);
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let value = it.next().ok_or(format!("{flag} needs a value"))?;
        let bad = |e: String| format!("{flag} {value:?}: {e}");
        match flag.as_str() {
            "--instance" => instance = Some(Instance::new(&value).map_err(|e| bad(e.to_string()))?),
            "--id" => {
                id = Some(
                    value
                        .parse()
                        .map_err(|e: std::num::ParseIntError| bad(e.to_string()))?,
                )
            }
            "--after-tick" => {
                after_tick = value
                    .parse()
                    .map_err(|e: std::num::ParseIntError| bad(e.to_string()))?
            }
            "--push" => {
                let v: Vec<f64> = value
                    .split(',')
                    .map(|x| {
                        x.parse()
                            .map_err(|e: std::num::ParseFloatError| bad(e.to_string()))
                    })
                    .collect::<Result<_, _>>()?;
                if v.len() != 2 {
                    return Err(bad("needs x,y".into()));
                }
                push = [v[0], v[1]];
            }
            _ => return Err(format!("unknown argument {flag:?}")),
        }
    }
    Ok(Args {
        instance: instance.ok_or("--instance is required")?,
        id: id.ok_or("--id is required")?,
        after_tick,
        push,
    })
}

fn run(args: &Args) -> Result<u64, String> {
    let t0 = Instant::now();
    while !list_nodes(&args.instance)
        .map_err(|e| e.to_string())?
        .alive
        .iter()
        .any(|n| n == "world")
    {
        if t0.elapsed() > Duration::from_secs(60) {
            return Err("no world within 60 s".into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let node = SwarmNode::create(&args.instance, "impostor").map_err(|e| e.to_string())?;
    let actions = node.action_outbox().map_err(|e| e.to_string())?;
    let states = node.world_state_inbox().map_err(|e| e.to_string())?;
    let (mut sent, mut heard, mut seen) = (0u64, Instant::now(), false);
    loop {
        states
            .wait(Duration::from_millis(5))
            .map_err(|e| e.to_string())?;
        let newest = states
            .drain()
            .map_err(|e| e.to_string())?
            .into_iter()
            .last();
        let Some(s) = newest else {
            if seen && heard.elapsed() > Duration::from_secs(2) {
                return Ok(sent);
            }
            continue;
        };
        (heard, seen) = (Instant::now(), true);
        if s.is_done() {
            return Ok(sent);
        }
        if s.tick <= args.after_tick {
            continue;
        }
        actions
            .send(FollowerAction::new(
                args.id,
                s.tick,
                args.push,
                ActionMode::POLICY,
            ))
            .map_err(|e| e.to_string())?;
        sent += 1;
    }
}

fn main() -> std::process::ExitCode {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("impostor: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    match run(&args) {
        Ok(sent) => {
            println!("impostor: sent {sent} actions for follower {}", args.id);
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("impostor: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
