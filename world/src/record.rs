//! The recorded run: what the world writes at exit (bincode) and the launcher reads to make
//! the summary and `trajectory.png`.

use crate::scenario::Scenario;
use crate::sim::SimStats;
use ipc_types::SwarmConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of the record layout; readers refuse other versions.
pub const RECORD_FORMAT: u32 = 1;

/// The world's state at the start of one tick, and what the followers answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Tick.
    pub tick: u64,
    /// Every follower's position (dead ones frozen where they died).
    pub pos: Vec<[f64; 2]>,
    /// Every follower's velocity.
    pub vel: Vec<[f64; 2]>,
    /// Who was alive.
    pub alive: Vec<bool>,
    /// Hausdorff error of the live followers.
    pub formation_error: f64,
    /// `ActionMode` bits each follower reported for this tick (0 for dead or silent ones).
    pub modes: Vec<u32>,
    /// Sum over live followers of the reward terms.
    pub reward: f64,
}

/// How the world decided a follower was gone.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum DeathReason {
    /// iceoryx2 reported its node dead (its process is gone).
    NodeDead,
    /// It missed this many action deadlines in a row.
    MissedDeadlines(u32),
}

/// A follower leaving the swarm.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Death {
    /// Follower id.
    pub id: usize,
    /// First tick at which it no longer counts.
    pub tick: u64,
    /// Why.
    pub reason: DeathReason,
}

/// Why the episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EndReason {
    /// The episode cap was reached.
    MaxTicks,
    /// No follower is left.
    AllDead,
    /// SIGINT or SIGTERM.
    Stopped,
}

/// Timing and outcome of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldSummary {
    /// Ticks stepped.
    pub ticks: u64,
    /// Followers at the start.
    pub n_followers: usize,
    /// Followers alive at the end.
    pub alive_at_end: usize,
    /// Why it ended.
    pub end: EndReason,
    /// Wall time of the lockstep loop, seconds.
    pub wall_s: f64,
    /// Lockstep ticks per second.
    pub ticks_per_s: f64,
    /// State published -> every live follower's action received, microseconds.
    pub round_trip_us_mean: f64,
    /// Median of the same.
    pub round_trip_us_p50: f64,
    /// 99th percentile of the same.
    pub round_trip_us_p99: f64,
    /// Contact and separation statistics.
    pub stats: SimStats,
    /// Follower-ticks spent in broadcast fallback.
    pub fallback_ticks: u64,
}

/// One stretch of the run with a constant formation size.
#[derive(Debug, Clone, PartialEq)]
pub struct Phase {
    /// Live followers during the phase.
    pub size: usize,
    /// First tick of the phase.
    pub start_tick: u64,
    /// First tick in the phase at which the formation was reached, if any.
    pub formed_tick: Option<u64>,
    /// Last tick of the phase.
    pub end_tick: u64,
}

impl Phase {
    /// Ticks from the start of the phase to formation.
    pub fn ticks_to_form(&self) -> Option<u64> {
        self.formed_tick.map(|t| t - self.start_tick)
    }
}

/// The whole recorded run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// [`RECORD_FORMAT`].
    pub format: u32,
    /// Swarm instance name.
    pub instance: String,
    /// The configuration used.
    pub config: SwarmConfig,
    /// The layout.
    pub scenario: Scenario,
    /// One frame per tick.
    pub frames: Vec<Frame>,
    /// Followers that left, in order.
    pub deaths: Vec<Death>,
    /// Outcome and timing.
    pub summary: WorldSummary,
}

/// Reading or writing a record failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// File system error.
    #[error("record {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// Not a record of this format.
    #[error("record {path} is corrupt or of another version: {detail}")]
    Decode { path: String, detail: String },
}

impl RunRecord {
    /// Writes the record as bincode.
    pub fn save(&self, path: &Path) -> Result<(), RecordError> {
        let io = |source| RecordError::Io {
            path: path.display().to_string(),
            source,
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
        bincode::serde::encode_into_std_write(self, &mut w, bincode::config::standard()).map_err(
            |e| RecordError::Decode {
                path: path.display().to_string(),
                detail: e.to_string(),
            },
        )?;
        std::io::Write::flush(&mut w).map_err(io)?;
        Ok(())
    }

    /// Reads a record and checks its format version.
    pub fn load(path: &Path) -> Result<Self, RecordError> {
        let p = path.display().to_string();
        let f = std::fs::File::open(path).map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?;
        let rec: RunRecord = bincode::serde::decode_from_std_read(
            &mut std::io::BufReader::new(f),
            bincode::config::standard(),
        )
        .map_err(|e| RecordError::Decode {
            path: p.clone(),
            detail: e.to_string(),
        })?;
        if rec.format != RECORD_FORMAT {
            return Err(RecordError::Decode {
                path: p,
                detail: format!("format {} (expected {RECORD_FORMAT})", rec.format),
            });
        }
        Ok(rec)
    }

    /// Splits the run into stretches of constant formation size, with the first formed tick
    /// of each.
    pub fn phases(&self) -> Vec<Phase> {
        let ok = self.config.formation.success_error;
        let mut phases: Vec<Phase> = Vec::new();
        for f in &self.frames {
            let size = f.alive.iter().filter(|a| **a).count();
            match phases.last_mut() {
                Some(p) if p.size == size => p.end_tick = f.tick,
                _ => phases.push(Phase {
                    size,
                    start_tick: f.tick,
                    formed_tick: None,
                    end_tick: f.tick,
                }),
            }
            let p = phases.last_mut().expect("pushed above");
            if p.formed_tick.is_none() && size > 0 && f.formation_error <= ok {
                p.formed_tick = Some(f.tick);
            }
        }
        phases
    }
}
