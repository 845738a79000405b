//! Headless replay: a JSON-lines action log in, JSON-lines states out, no IPC. For tests and
//! cross-checks against other simulators.
//!
//! Input: one line per tick, `{"tick":t,"accel":[[ax,ay],...]}` with one pair per follower,
//! ticks 0, 1, 2, ... in order. Output: first `{"scenario":{...}}` (seed, start, obstacles,
//! target), then `{"tick":0,...}` for the initial state and `{"tick":t+1,...}` after the
//! actions of tick t: `{"tick":t,"pos":[[x,y],...],"vel":[[vx,vy],...]}`.

use crate::scenario::{Scenario, ScenarioError};
use crate::sim::Sim;
use ipc_types::SwarmConfig;
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};

/// One input line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionLine {
    /// Tick the actions belong to.
    pub tick: u64,
    /// One commanded acceleration per follower.
    pub accel: Vec<[f64; 2]>,
}

/// One output state line.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct StateLine {
    /// Tick of the state.
    pub tick: u64,
    /// Follower positions.
    pub pos: Vec<[f64; 2]>,
    /// Follower velocities.
    pub vel: Vec<[f64; 2]>,
}

/// The header line.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct ScenarioLine {
    /// The scenario of the seed.
    pub scenario: Scenario,
}

/// A replay that cannot proceed; names the input line.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Reading or writing failed.
    #[error("replay i/o: {0}")]
    Io(#[from] std::io::Error),
    /// A line is not valid JSON for the action schema.
    #[error("actions line {line}: {detail}")]
    Parse { line: usize, detail: String },
    /// Ticks must be 0, 1, 2, ...
    #[error("actions line {line}: expected tick {expected}, got {got}")]
    Tick {
        line: usize,
        expected: u64,
        got: u64,
    },
    /// Every line needs one pair per follower, as many as in the first line.
    #[error("actions line {line}: {got} accelerations, expected {expected}")]
    Count {
        line: usize,
        expected: usize,
        got: usize,
    },
    /// NaN or infinity in an acceleration.
    #[error("actions line {line}: non-finite acceleration")]
    NonFinite { line: usize },
    /// No action lines at all.
    #[error("the action log is empty: the follower count comes from its first line")]
    Empty,
    /// The scenario could not be drawn.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
}

fn state_line(sim: &Sim) -> StateLine {
    StateLine {
        tick: sim.tick,
        pos: sim.bodies.iter().map(|b| [b.pos.x, b.pos.y]).collect(),
        vel: sim.bodies.iter().map(|b| [b.vel.x, b.vel.y]).collect(),
    }
}

fn write_json(out: &mut impl Write, v: &impl Serialize) -> Result<(), ReplayError> {
    serde_json::to_writer(&mut *out, v).map_err(|e| ReplayError::Io(e.into()))?;
    out.write_all(b"\n")?;
    Ok(())
}

/// Replays `actions` on the scenario of `seed`; returns the ticks stepped.
pub fn replay(
    cfg: &SwarmConfig,
    seed: u64,
    actions: impl BufRead,
    mut out: impl Write,
) -> Result<u64, ReplayError> {
    let mut sim: Option<Sim> = None;
    for (i, line) in actions.lines().enumerate() {
        let line_no = i + 1;
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let a: ActionLine = serde_json::from_str(&line).map_err(|e| ReplayError::Parse {
            line: line_no,
            detail: e.to_string(),
        })?;
        if sim.is_none() {
            let sc = Scenario::generate(cfg, seed, a.accel.len())?;
            write_json(
                &mut out,
                &ScenarioLine {
                    scenario: sc.clone(),
                },
            )?;
            let s = Sim::new(cfg, sc);
            write_json(&mut out, &state_line(&s))?;
            sim = Some(s);
        }
        let s = sim.as_mut().expect("set above");
        if a.tick != s.tick {
            return Err(ReplayError::Tick {
                line: line_no,
                expected: s.tick,
                got: a.tick,
            });
        }
        if a.accel.len() != s.n_followers() {
            return Err(ReplayError::Count {
                line: line_no,
                expected: s.n_followers(),
                got: a.accel.len(),
            });
        }
        if !a.accel.iter().flatten().all(|x| x.is_finite()) {
            return Err(ReplayError::NonFinite { line: line_no });
        }
        let accel: Vec<Vector2<f64>> = a.accel.iter().map(|p| Vector2::new(p[0], p[1])).collect();
        s.step(&accel);
        write_json(&mut out, &state_line(s))?;
    }
    out.flush()?;
    sim.map(|s| s.tick).ok_or(ReplayError::Empty)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replay_writes_scenario_then_states() {
        let cfg = SwarmConfig::default_config();
        let input = "{\"tick\":0,\"accel\":[[1,0],[0,1]]}\n{\"tick\":1,\"accel\":[[1,0],[0,1]]}\n";
        let mut out = Vec::new();
        let ticks = replay(&cfg, 5, input.as_bytes(), &mut out).unwrap();
        assert_eq!(ticks, 2);
        let lines: Vec<&str> = std::str::from_utf8(&out).unwrap().lines().collect();
        assert_eq!(lines.len(), 4);
        let sc: ScenarioLine = serde_json::from_str(lines[0]).unwrap();
        assert_eq!(sc.scenario, Scenario::generate(&cfg, 5, 2).unwrap());
        let s2: StateLine = serde_json::from_str(lines[3]).unwrap();
        assert_eq!(s2.tick, 2);
        assert!(s2.vel[0][0] > 0.0 && s2.vel[1][1] > 0.0);
    }

    #[test]
    fn bad_lines_are_named() {
        let cfg = SwarmConfig::default_config();
        let run = |s: &str| {
            replay(&cfg, 1, s.as_bytes(), Vec::new())
                .unwrap_err()
                .to_string()
        };
        assert!(
            run("{\"tick\":0,\"accel\":[[1,0]]}\n{\"tick\":5,\"accel\":[[1,0]]}")
                .contains("line 2")
        );
        assert!(
            run("{\"tick\":0,\"accel\":[[1,0]]}\n{\"tick\":1,\"accel\":[]}").contains("expected 1")
        );
        assert!(run("not json").contains("line 1"));
        assert!(run("").contains("empty"));
    }
}
