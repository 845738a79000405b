//! The recorded run: what the world writes at exit (bincode) and the launcher reads to make
//! the summary and `trajectory.png` (and `swarm export mcap` a recording).

use crate::scenario::Scenario;
use crate::sim::SimStats;
use ipc_types::SwarmConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of the record layout; readers refuse other versions. 2: frames carry the
/// state's wall-clock stamp and the commanded accelerations; 3: the safety corrections;
/// 4: the leader's comings and goings and the count of refused actions; 5: the broadcast
/// frames each follower refused; 6: the digital frames each follower dropped; 7: the
/// lockstep's timing tail; 8: the followers that came back.
pub const RECORD_FORMAT: u32 = 8;

/// The world's state at the start of one tick, and what the followers answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Tick.
    pub tick: u64,
    /// Wall clock (ns since the Unix epoch) the world put on its first publication of
    /// state(t); heartbeat re-publications of the same tick carry later stamps.
    pub stamp_ns: u64,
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
    /// The acceleration (m/s^2) each follower commanded for this tick, as the world stepped
    /// with it (the physics clips its norm to `physics.max_accel`); zeros for dead or silent
    /// ones, and in the final frame, after which nothing was stepped.
    pub accel: Vec<[f64; 2]>,
    /// How much each follower's safety layer changed its action (m/s^2, as it reported;
    /// 0 for unchanged, dead or silent ones).
    pub corrections: Vec<f32>,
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

/// A follower flying again: a new process for a dead id, admitted under the identity
/// rules (`world::speakers`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Return {
    /// Follower id.
    pub id: usize,
    /// First tick at which it counts again (its frame shows it alive at `at`, at rest).
    pub tick: u64,
    /// The new process's incarnation (`FollowerAction::incarnation`).
    pub incarnation: u32,
    /// Where it took off (`Sim::return_spot`).
    pub at: [f64; 2],
}

/// What the world noticed about the leader, from the node listing of its instance. The
/// leader is not in lockstep, so no deadline tells when it dies; its iceoryx2 node does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LeaderChange {
    /// Its node was listed alive for the first time.
    Joined,
    /// Its node is listed dead: the process died without cleaning up (killed or crashed).
    Died,
    /// Its node disappeared: the process exited (and cleaned up) while the episode ran.
    Exited,
    /// Its node is listed alive again after the leader was gone (a new leader process).
    Returned,
}

impl LeaderChange {
    /// Whether the leader is gone after this change.
    pub fn is_loss(self) -> bool {
        matches!(self, Self::Died | Self::Exited)
    }
}

/// A change of the leader's presence, stamped with the tick at which the world noticed it
/// (within about 100 ms of it: the listing is polled, see `world::leader_watch`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaderEvent {
    /// Tick during which the world noticed the change.
    pub tick: u64,
    /// What changed.
    pub change: LeaderChange,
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
    /// The tail of the same and where its time went.
    pub timing: LockstepTiming,
    /// Contact and separation statistics.
    pub stats: SimStats,
    /// Follower-ticks spent in broadcast fallback.
    pub fallback_ticks: u64,
    /// Actions refused as malformed (version, id, non-finite values).
    pub rejected_actions: u64,
    /// Broadcast frames each follower refused, by id: the largest of the cumulative counts
    /// it reported in its accepted actions (`FollowerAction::rejected_frames`), so for a
    /// follower that died, its count up to its last action. Each follower counts the frames
    /// it took off the bus itself: one bad frame seen by every follower counts once per
    /// follower. The kinds are in each follower's log.
    pub follower_rejected_frames: Vec<u64>,
    /// Digital frames each follower dropped on a failed CRC or syndrome, by id, counted as
    /// `follower_rejected_frames` is (`FollowerAction::dropped_frames`).
    pub follower_dropped_frames: Vec<u64>,
}

/// The round trips' tail, and the two hops' share of it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LockstepTiming {
    /// Longest round trip, microseconds.
    pub round_trip_us_max: f64,
    /// Share of the round trips above 50 ms (half the default action deadline).
    pub over_50ms: f64,
    /// An action's hop: its publish (the follower's stamp) -> the world's drain, median
    /// and 99th percentile over every action that completed its tick (one clock: one
    /// machine, simulated hosts included).
    pub action_hop_us_p50: f64,
    pub action_hop_us_p99: f64,
    /// Drains of the action inbox that found actions after a wait no wake-up ended
    /// (samples behind their wake-up, across a tunnel: `ipc_types::services::Inbox`).
    pub action_drains_without_wakeup: u64,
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
    /// Followers that came back, in order.
    pub returns: Vec<Return>,
    /// The leader's comings and goings, in order (none without a leader, or with one on
    /// another host).
    pub leader_events: Vec<LeaderEvent>,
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
    /// Not a record, or a damaged one.
    #[error("record {path} is corrupt: {detail}")]
    Decode { path: String, detail: String },
    /// A record of another layout version.
    #[error("record {path} has format {found}, this build reads format {expected} (or the file is not a run record)")]
    Version {
        path: String,
        found: u32,
        expected: u32,
    },
    /// The record could not be encoded.
    #[error("record {path}: cannot encode: {detail}")]
    Encode { path: String, detail: String },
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
            |e| RecordError::Encode {
                path: path.display().to_string(),
                detail: e.to_string(),
            },
        )?;
        std::io::Write::flush(&mut w).map_err(io)?;
        Ok(())
    }

    /// Reads a record. The format version (the first field) is checked before the rest is
    /// decoded, so a record of another version is refused as such, naming both versions.
    pub fn load(path: &Path) -> Result<Self, RecordError> {
        let p = || path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| RecordError::Io { path: p(), source })?;
        let corrupt = |detail: String| RecordError::Decode { path: p(), detail };
        let config = bincode::config::standard();
        let (found, _): (u32, usize) = bincode::serde::decode_from_slice(&bytes, config)
            .map_err(|e| corrupt(e.to_string()))?;
        if found != RECORD_FORMAT {
            return Err(RecordError::Version {
                path: p(),
                found,
                expected: RECORD_FORMAT,
            });
        }
        let (rec, used): (RunRecord, usize) = bincode::serde::decode_from_slice(&bytes, config)
            .map_err(|e| corrupt(e.to_string()))?;
        if used != bytes.len() {
            return Err(corrupt(format!(
                "{} bytes follow the record",
                bytes.len() - used
            )));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::Sim;

    fn small_record() -> RunRecord {
        let config = SwarmConfig::default_config();
        let scenario = Scenario::generate(&config, 4, 2).unwrap();
        let sim = Sim::new(&config, scenario.clone());
        let frames = (0..3)
            .map(|t| Frame {
                tick: t,
                stamp_ns: 1_700_000_000_000_000_000 + t * 10_000_000,
                pos: scenario.start.clone(),
                vel: vec![[0.0, 0.0]; 2],
                alive: vec![true, t < 2],
                formation_error: 1.5,
                modes: vec![4, if t < 2 { 5 } else { 0 }],
                reward: -3.0,
                accel: vec![[1.0, -0.5], if t < 2 { [0.25, 2.0] } else { [0.0, 0.0] }],
                corrections: vec![0.0, if t == 1 { 0.5 } else { 0.0 }],
            })
            .collect();
        RunRecord {
            format: RECORD_FORMAT,
            instance: "test".into(),
            config,
            scenario,
            frames,
            deaths: vec![Death {
                id: 1,
                tick: 2,
                reason: DeathReason::NodeDead,
            }],
            returns: vec![],
            leader_events: vec![
                LeaderEvent {
                    tick: 0,
                    change: LeaderChange::Joined,
                },
                LeaderEvent {
                    tick: 1,
                    change: LeaderChange::Died,
                },
            ],
            summary: WorldSummary {
                ticks: 2,
                n_followers: 2,
                alive_at_end: 1,
                end: EndReason::MaxTicks,
                wall_s: 0.02,
                ticks_per_s: 100.0,
                round_trip_us_mean: 10.0,
                round_trip_us_p50: 9.0,
                round_trip_us_p99: 20.0,
                timing: LockstepTiming::default(),
                stats: sim.stats,
                fallback_ticks: 2,
                rejected_actions: 3,
                follower_rejected_frames: vec![0, 7],
                follower_dropped_frames: vec![0, 0],
            },
        }
    }

    fn scratch(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("record-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_record_reads_back_as_written() {
        let dir = scratch("round");
        let path = dir.join("trajectory.bin");
        let rec = small_record();
        rec.save(&path).unwrap();
        assert_eq!(RunRecord::load(&path).unwrap(), rec);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn another_version_is_refused_naming_the_file_and_both_versions() {
        let dir = scratch("version");
        let path = dir.join("trajectory.bin");
        // Format 1, and the one just before this build's (a run recorded before the
        // followers' frame rejections were carried).
        for format in [1, RECORD_FORMAT - 1] {
            let old = RunRecord {
                format,
                ..small_record()
            };
            old.save(&path).unwrap();
            let e = RunRecord::load(&path).unwrap_err().to_string();
            assert!(
                e.contains(&path.display().to_string())
                    && e.contains(&format!("format {format},"))
                    && e.contains(&format!("reads format {RECORD_FORMAT}")),
                "{e}"
            );
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn damaged_records_are_errors_naming_the_file() {
        let dir = scratch("damaged");
        let path = dir.join("trajectory.bin");
        small_record().save(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let mut trailing = good.clone();
        trailing.extend_from_slice(b"junk");
        for bytes in [&good[..good.len() / 2], &good[..1], &[][..], &trailing[..]] {
            std::fs::write(&path, bytes).unwrap();
            let e = RunRecord::load(&path).unwrap_err().to_string();
            assert!(e.contains(&path.display().to_string()), "{e}");
        }
        let e = RunRecord::load(&dir.join("missing.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.bin"), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
