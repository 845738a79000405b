//! `swarm export mcap`: a recording rebuilt after the run from its `trajectory.bin` (one
//! scene, poses and state message per tick, one action message per live follower and tick,
//! at the state's stamp) and its `logs/*.log`, through the same channels as the recorder.
//! The images are only in the recorder's `run.mcap` (they never reach the record).

use super::logs::read_logs;
use super::{Channels, Snapshot};
use foxglove::{Context, McapWriteOptions};
use ipc_types::FollowerAction;
use std::path::{Path, PathBuf};
use world::record::{RecordError, RunRecord};

/// The file `swarm export mcap` writes by default: beside the recorder's `run.mcap`, which it
/// never replaces.
pub const EXPORT_FILE: &str = "export.mcap";

/// What an export (or the recorder) wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct McapExport {
    /// The MCAP file.
    pub path: PathBuf,
    /// Size of the file in bytes.
    pub bytes: u64,
    /// Every topic written: (topic, schema, messages), by topic.
    pub topics: Vec<(String, &'static str, u64)>,
    /// Inputs that were missing, and what that left out.
    pub notes: Vec<String>,
}

impl McapExport {
    /// Messages on `topic` (0 when it is absent).
    pub fn count(&self, topic: &str) -> u64 {
        self.topics.iter().find(|t| t.0 == topic).map_or(0, |t| t.2)
    }

    /// The path, the size, one line per topic and the notes.
    pub fn text(&self) -> String {
        let mut out = format!(
            "{} ({:.1} MB)\n",
            self.path.display(),
            self.bytes as f64 / 1e6
        );
        for (topic, schema, n) in &self.topics {
            out += &format!("  {topic:<28} {n:>7}  {schema}\n");
        }
        for n in &self.notes {
            out += &format!("  note: {n}\n");
        }
        out.trim_end().to_string()
    }
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The world's record is missing, corrupt or of another version (the message names it).
    #[error(transparent)]
    Record(#[from] RecordError),
    /// A log file or the log directory could not be read.
    #[error("cannot read the log {path}: {source}")]
    Log {
        path: String,
        source: std::io::Error,
    },
    /// The MCAP file could not be written.
    #[error("cannot write {path}: {source}")]
    Mcap {
        path: String,
        source: foxglove::FoxgloveError,
    },
    /// File system error on the output.
    #[error("cannot write {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// The MCAP options of every recording: zstd chunks of 1 MiB, named by this program.
pub fn write_options() -> McapWriteOptions {
    McapWriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(1 << 20))
        .library(concat!(
            "semanticbc-decaf swarm ",
            env!("CARGO_PKG_VERSION")
        ))
}

/// Rebuilds a recording of `run_dir` (its `trajectory.bin` and `logs/`) into `out`
/// (default `run_dir/export.mcap`), through a temporary file so that a failed export leaves
/// no half-written file.
pub fn export_mcap(run_dir: &Path, out: Option<&Path>) -> Result<McapExport, RecordingError> {
    let rec = RunRecord::load(&run_dir.join("trajectory.bin"))?;
    let out = out.map_or_else(|| run_dir.join(EXPORT_FILE), Path::to_path_buf);
    let part = out.with_extension("mcap.part");
    let result = write(run_dir, &rec, &part);
    if let Err(e) = result {
        let _ = std::fs::remove_file(&part);
        return Err(e);
    }
    let (topics, notes) = result.expect("checked");
    std::fs::rename(&part, &out).map_err(|source| RecordingError::Io {
        path: out.display().to_string(),
        source,
    })?;
    let bytes = std::fs::metadata(&out)
        .map_err(|source| RecordingError::Io {
            path: out.display().to_string(),
            source,
        })?
        .len();
    Ok(McapExport {
        path: out,
        bytes,
        topics,
        notes,
    })
}

/// One message to log, at its log time.
enum Item<'a> {
    Tick(&'a world::record::Frame),
    Action(FollowerAction),
    Log(super::logs::LogEntry),
}

type Written = (Vec<(String, &'static str, u64)>, Vec<String>);

fn write(run_dir: &Path, rec: &RunRecord, part: &Path) -> Result<Written, RecordingError> {
    let mcap_error = |source| RecordingError::Mcap {
        path: part.display().to_string(),
        source,
    };
    let ctx = Context::new();
    let writer = ctx
        .mcap_writer_with_options(write_options())
        .create_new_buffered_file(part)
        .map_err(mcap_error)?;
    let mut channels = Channels::new(&ctx, &rec.config);
    let mut items: Vec<(u64, Item)> = Vec::new();
    for f in &rec.frames {
        items.push((f.stamp_ns, Item::Tick(f)));
        for id in (0..f.alive.len()).filter(|&i| f.alive[i]) {
            let mut a = FollowerAction::new(
                id as u32,
                f.tick,
                f.accel.get(id).copied().unwrap_or_default(),
                f.modes.get(id).copied().unwrap_or(0),
            );
            a.stamp_ns = f.stamp_ns;
            a.safety_correction = f.corrections.get(id).copied().unwrap_or(0.0);
            items.push((f.stamp_ns, Item::Action(a)));
        }
    }
    let mut notes = Vec::new();
    let log_dir = run_dir.join("logs");
    let entries = read_logs(&log_dir)?;
    if entries.is_empty() {
        notes.push(format!(
            "no log lines in {}: no {}",
            log_dir.display(),
            super::TOPIC_LOG
        ));
    }
    items.extend(entries.into_iter().map(|e| (e.time_ns, Item::Log(e))));
    notes.push("images are recorded live only (run.mcap): none here".to_string());
    // Log-time order over the whole file (stable: each topic keeps its order).
    items.sort_by_key(|(t, _)| *t);
    for (t, item) in &items {
        match item {
            Item::Tick(f) => channels.tick(&Snapshot::of_frame(rec, f), *t),
            Item::Action(a) => channels.action(a, *t),
            Item::Log(e) => channels.log(e, *t),
        }
    }
    let counts = channels.counts();
    writer.close().map_err(mcap_error)?;
    Ok((counts, notes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use world::record::{EndReason, Frame, LockstepTiming, WorldSummary, RECORD_FORMAT};

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("export-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("logs")).unwrap();
        d
    }

    /// Three followers over four ticks, follower 2 dead from tick 2, and a log line.
    fn synthetic_run(dir: &Path) -> RunRecord {
        let config = ipc_types::SwarmConfig::default_config();
        let scenario = world::Scenario::generate(&config, 5, 3).unwrap();
        let frames = (0..4u64)
            .map(|t| Frame {
                tick: t,
                stamp_ns: 1_800_000_000_000_000_000 + t * 10_000_000,
                pos: scenario.start.clone(),
                vel: vec![[0.1, 0.0]; 3],
                alive: vec![true, true, t < 2],
                formation_error: 1.0,
                modes: vec![ipc_types::ActionMode::POLICY; 3],
                reward: 0.0,
                accel: vec![[1.0, -2.0]; 3],
                corrections: vec![0.0; 3],
            })
            .collect();
        let summary = WorldSummary {
            ticks: 3,
            n_followers: 3,
            alive_at_end: 2,
            end: EndReason::MaxTicks,
            wall_s: 0.1,
            ticks_per_s: 30.0,
            round_trip_us_mean: 0.0,
            round_trip_us_p50: 0.0,
            round_trip_us_p99: 0.0,
            timing: LockstepTiming::default(),
            stats: world::Sim::new(&config, scenario.clone()).stats,
            fallback_ticks: 0,
            rejected_actions: 0,
            follower_rejected_frames: vec![0; 3],
            follower_dropped_frames: vec![0; 3],
        };
        let rec = RunRecord {
            format: RECORD_FORMAT,
            instance: "synthetic".into(),
            config,
            scenario,
            frames,
            deaths: vec![],
            returns: vec![],
            leader_events: vec![],
            summary,
        };
        rec.save(&dir.join("trajectory.bin")).unwrap();
        std::fs::write(
            dir.join("logs/world.log"),
            "2027-01-15T08:00:00.005Z  INFO world up\n",
        )
        .unwrap();
        rec
    }

    #[test]
    fn a_record_exports_every_world_topic_and_the_logs_in_time_order() {
        let dir = scratch("ok");
        synthetic_run(&dir);
        let e = export_mcap(&dir, None).unwrap();
        assert_eq!(e.path, dir.join(EXPORT_FILE));
        assert_eq!(e.count(super::super::TOPIC_STATE), 4);
        assert_eq!(e.count(super::super::TOPIC_SCENE), 4);
        // One action per live follower and frame: 3 + 3 + 2 + 2.
        assert_eq!(e.count(super::super::TOPIC_ACTIONS), 10);
        assert_eq!(e.count(super::super::TOPIC_LOG), 1);
        let bytes = std::fs::read(&e.path).unwrap();
        let times: Vec<u64> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap().log_time)
            .collect();
        // Scene, poses, transform and state per frame, the actions, the log line.
        assert_eq!(times.len(), 4 * 4 + 10 + 1);
        assert!(times.windows(2).all(|w| w[0] <= w[1]));
        assert!(!dir.join("export.mcap.part").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_missing_or_corrupt_record_is_an_error_naming_it() {
        let dir = scratch("bad");
        let e = export_mcap(&dir, None).unwrap_err().to_string();
        assert!(e.contains("trajectory.bin"), "{e}");
        std::fs::write(dir.join("trajectory.bin"), b"not a record").unwrap();
        let e = export_mcap(&dir, None).unwrap_err().to_string();
        assert!(e.contains("trajectory.bin"), "{e}");
        assert!(!dir.join(EXPORT_FILE).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
