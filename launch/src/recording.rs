//! `run.mcap`: a run directory exported as one MCAP file that Foxglove opens
//! (docs/recording.md).
//!
//! Sources: the world's record (`trajectory.bin`: one scene, poses, state and actions
//! message per tick), the image logs of the leader and follower 0 (`images/*.bin`: one image
//! per broadcast frame) and every process's log (`logs/*.log`: one message per log line,
//! continuation lines included). Every message is JSON; Foxglove's well-known schemas
//! (`foxglove.SceneUpdate`, `foxglove.PosesInFrame`, `foxglove.RawImage`, `foxglove.Log`) and
//! ours (`sbc.WorldState`, `sbc.FollowerActions`) are given as JSON Schema documents. Log
//! and publish times are wall-clock ns since the Unix epoch, so world, images and logs line
//! up; the messages are written in log-time order.
//!
//! A missing or corrupt record is an error naming the file; missing image logs or logs are
//! not: their topics are then absent, and [`McapExport::notes`] says so.

use crate::supervisor::image_log_path;
use base64::Engine as _;
use ipc_types::image_log::{ImageLog, ImageLogError, ImageRecord};
use ipc_types::ActionMode;
use nalgebra::Vector2;
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use world::formation::Shape;
use world::record::{Frame, RecordError, RunRecord};

/// The recording's file name inside a run directory.
pub const MCAP_FILE: &str = "run.mcap";

/// The scene: followers, obstacles, the target pattern (`foxglove.SceneUpdate`, per tick).
pub const TOPIC_SCENE: &str = "/world/scene";
/// Every follower's pose (`foxglove.PosesInFrame`, per tick).
pub const TOPIC_POSES: &str = "/world/poses";
/// The world's state (`sbc.WorldState`, per tick).
pub const TOPIC_STATE: &str = "/world/state";
/// The accelerations the world stepped with (`sbc.FollowerActions`, per tick).
pub const TOPIC_ACTIONS: &str = "/followers/action";
/// The leader's semantic image as encoded (`foxglove.RawImage`, per broadcast frame).
pub const TOPIC_LEADER_IMAGE: &str = "/leader/semantic_image";
/// Follower 0's reconstruction as decoded (`foxglove.RawImage`, per decoded frame).
pub const TOPIC_FOLLOWER_IMAGE: &str = "/follower/0/reconstruction";
/// Every process's log lines (`foxglove.Log`).
pub const TOPIC_LOG: &str = "/log";

/// The frame every scene and pose message is in: the arena, metres, z up, ground at z = 0.
const WORLD_FRAME: &str = "world";
/// The frame of both image topics: the leader's downward camera.
const CAMERA_FRAME: &str = "leader_camera";
/// Height of an obstacle's cylinder (m): the world is flat; this makes it visible in 3-D.
const OBSTACLE_HEIGHT: f64 = 0.4;
/// Side of a pattern slot's marker (m).
const SLOT_MARKER: f64 = 0.08;

/// The schema of a topic's messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schema {
    /// Foxglove's 3-D scene update.
    SceneUpdate,
    /// Foxglove's list of poses.
    PosesInFrame,
    /// Foxglove's uncompressed image.
    RawImage,
    /// Foxglove's log line.
    Log,
    /// Ours: the world's state of one tick.
    WorldState,
    /// Ours: the accelerations and mode bits of one tick.
    FollowerActions,
}

impl Schema {
    /// The schema's name in the MCAP file (Foxglove picks its panels by it).
    pub fn name(self) -> &'static str {
        match self {
            Self::SceneUpdate => "foxglove.SceneUpdate",
            Self::PosesInFrame => "foxglove.PosesInFrame",
            Self::RawImage => "foxglove.RawImage",
            Self::Log => "foxglove.Log",
            Self::WorldState => "sbc.WorldState",
            Self::FollowerActions => "sbc.FollowerActions",
        }
    }
}

/// How many messages one topic got.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicCount {
    /// Topic name.
    pub topic: &'static str,
    /// Its messages' schema.
    pub schema: Schema,
    /// Messages written.
    pub messages: u64,
}

/// What the export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct McapExport {
    /// The MCAP file.
    pub path: PathBuf,
    /// Size of the file in bytes.
    pub bytes: u64,
    /// Every topic written, in a fixed order (absent sources have no entry).
    pub topics: Vec<TopicCount>,
    /// Inputs that were missing or incomplete, and what that left out.
    pub notes: Vec<String>,
}

impl McapExport {
    /// Messages on `topic` (0 when it is absent).
    pub fn count(&self, topic: &str) -> u64 {
        self.topics
            .iter()
            .find(|t| t.topic == topic)
            .map_or(0, |t| t.messages)
    }

    /// The path, the size, one line per topic and the notes.
    pub fn text(&self) -> String {
        let mut out = format!(
            "{} ({:.1} MB)\n",
            self.path.display(),
            self.bytes as f64 / 1e6
        );
        for t in &self.topics {
            out += &format!("  {:<28} {:>7}  {}\n", t.topic, t.messages, t.schema.name());
        }
        for n in &self.notes {
            out += &format!("  note: {n}\n");
        }
        out.trim_end().to_string()
    }
}

/// Why the recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The world's record is missing, corrupt or of another version (the message names it).
    #[error(transparent)]
    Record(#[from] RecordError),
    /// An image log exists but is malformed (the message names it).
    #[error(transparent)]
    ImageLog(#[from] ImageLogError),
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
        source: mcap::McapError,
    },
    /// File system error on the output.
    #[error("cannot write {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// A message could not be encoded as JSON.
    #[error("cannot encode a {topic} message of {path}: {detail}")]
    Encode {
        path: String,
        topic: &'static str,
        detail: String,
    },
}

/// Exports `run_dir` (its `trajectory.bin`, `images/*.bin`, `logs/*.log`) to
/// `run_dir/run.mcap`; returns the per-topic message counts.
pub fn export_mcap(run_dir: &Path) -> Result<McapExport, RecordingError> {
    let rec = RunRecord::load(&run_dir.join("trajectory.bin"))?;
    export_mcap_of(run_dir, &rec)
}

/// [`export_mcap`] with the run's record already loaded (as `swarm run` has it).
pub fn export_mcap_of(run_dir: &Path, rec: &RunRecord) -> Result<McapExport, RecordingError> {
    let mut notes = Vec::new();
    let out = run_dir.join(MCAP_FILE);

    let mut export = Export {
        out: &out,
        topics: Vec::new(),
        pending: Vec::new(),
    };
    export.per_frame(rec, TOPIC_SCENE, Schema::SceneUpdate, |f| {
        scene_update(rec, f)
    })?;
    export.per_frame(rec, TOPIC_POSES, Schema::PosesInFrame, poses)?;
    export.per_frame(rec, TOPIC_STATE, Schema::WorldState, |f| {
        world_state(rec, f)
    })?;
    export.per_frame(
        rec,
        TOPIC_ACTIONS,
        Schema::FollowerActions,
        follower_actions,
    )?;

    for (topic, process) in [
        (TOPIC_LEADER_IMAGE, "leader"),
        (TOPIC_FOLLOWER_IMAGE, "follower-0"),
    ] {
        let path = image_log_path(run_dir, process);
        if !path.is_file() {
            notes.push(format!("{} is missing: no {topic}", path.display()));
            continue;
        }
        let log = ImageLog::read(&path)?;
        if log.truncated_tail_bytes > 0 {
            notes.push(format!(
                "{}: the last record was cut short ({} bytes, the process was killed while \
                 writing it); read the {} complete ones",
                path.display(),
                log.truncated_tail_bytes,
                log.records.len()
            ));
        }
        export.add(
            topic,
            Schema::RawImage,
            log.records.iter().map(|r| (r.stamp_ns, raw_image(r))),
        )?;
    }

    let log_dir = run_dir.join("logs");
    let entries = read_logs(&log_dir)?;
    if entries.is_empty() {
        notes.push(format!(
            "no log lines in {}: no {TOPIC_LOG}",
            log_dir.display()
        ));
    } else {
        export.add(
            TOPIC_LOG,
            Schema::Log,
            entries.iter().map(|e| (e.time_ns, log_message(e))),
        )?;
    }

    let Export {
        mut topics,
        mut pending,
        ..
    } = export;
    // Log-time order over the whole file (stable: each topic keeps its own order), so a
    // player streams it front to back.
    pending.sort_by_key(|p| p.log_time);
    write_mcap(&out, rec, &mut topics, &pending)?;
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

/// One message waiting to be written.
struct Pending {
    log_time: u64,
    channel: usize,
    data: Vec<u8>,
}

/// The topics and their encoded messages, before they are ordered and written.
struct Export<'a> {
    out: &'a Path,
    topics: Vec<TopicCount>,
    pending: Vec<Pending>,
}

impl Export<'_> {
    /// Adds `topic` with one message per (log time, message).
    fn add<T: Serialize>(
        &mut self,
        topic: &'static str,
        schema: Schema,
        messages: impl Iterator<Item = (u64, T)>,
    ) -> Result<(), RecordingError> {
        let channel = self.topics.len();
        self.topics.push(TopicCount {
            topic,
            schema,
            messages: 0,
        });
        for (log_time, message) in messages {
            let data = serde_json::to_vec(&message).map_err(|e| RecordingError::Encode {
                path: self.out.display().to_string(),
                topic,
                detail: e.to_string(),
            })?;
            self.pending.push(Pending {
                log_time,
                channel,
                data,
            });
        }
        Ok(())
    }

    /// Adds `topic` with one message per recorded frame, at the frame's state stamp.
    fn per_frame<T: Serialize>(
        &mut self,
        rec: &RunRecord,
        topic: &'static str,
        schema: Schema,
        message: impl Fn(&Frame) -> T,
    ) -> Result<(), RecordingError> {
        self.add(
            topic,
            schema,
            rec.frames.iter().map(|f| (f.stamp_ns, message(f))),
        )
    }
}

/// Writes the schemas, channels, the run's metadata and `pending` to `out`, through a
/// temporary file so that a failed export leaves no half-written recording.
fn write_mcap(
    out: &Path,
    rec: &RunRecord,
    topics: &mut [TopicCount],
    pending: &[Pending],
) -> Result<(), RecordingError> {
    let part = out.with_extension("mcap.part");
    if let Err(e) = write_part(&part, rec, topics, pending) {
        let _ = std::fs::remove_file(&part);
        return Err(e);
    }
    std::fs::rename(&part, out).map_err(|source| RecordingError::Io {
        path: out.display().to_string(),
        source,
    })
}

fn write_part(
    part: &Path,
    rec: &RunRecord,
    topics: &mut [TopicCount],
    pending: &[Pending],
) -> Result<(), RecordingError> {
    let io = |source| RecordingError::Io {
        path: part.display().to_string(),
        source,
    };
    let mcap_error = |source| RecordingError::Mcap {
        path: part.display().to_string(),
        source,
    };
    let file = std::fs::File::create(part).map_err(io)?;
    let options = mcap::WriteOptions::new().compression(None).library(concat!(
        "semanticbc-decaf swarm ",
        env!("CARGO_PKG_VERSION")
    ));
    let mut writer = options
        .create(std::io::BufWriter::new(file))
        .map_err(mcap_error)?;
    let mut channel_ids = Vec::with_capacity(topics.len());
    for t in topics.iter() {
        let schema =
            serde_json::to_vec(&json_schema(t.schema)).map_err(|e| RecordingError::Encode {
                path: part.display().to_string(),
                topic: t.topic,
                detail: e.to_string(),
            })?;
        let schema_id = writer
            .add_schema(t.schema.name(), "jsonschema", &schema)
            .map_err(mcap_error)?;
        channel_ids.push(
            writer
                .add_channel(schema_id, t.topic, "json", &BTreeMap::new())
                .map_err(mcap_error)?,
        );
    }
    let c = &rec.config;
    let metadata = [
        ("instance", rec.instance.clone()),
        ("followers", rec.summary.n_followers.to_string()),
        ("seed", rec.scenario.seed.to_string()),
        ("ticks", rec.summary.ticks.to_string()),
        ("end", format!("{:?}", rec.summary.end)),
        ("scheme", c.broadcast.scheme.clone()),
        (
            "channel",
            format!("{:?} {} dB", c.channel.kind, c.channel.snr_db),
        ),
        ("controller", c.controller.kind.clone()),
    ];
    writer
        .write_metadata(&mcap::records::Metadata {
            name: "run".into(),
            metadata: metadata
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        })
        .map_err(mcap_error)?;
    for p in pending {
        let t = &mut topics[p.channel];
        let header = mcap::records::MessageHeader {
            channel_id: channel_ids[p.channel],
            sequence: t.messages as u32,
            log_time: p.log_time,
            publish_time: p.log_time,
        };
        writer
            .write_to_known_channel(&header, &p.data)
            .map_err(mcap_error)?;
        t.messages += 1;
    }
    writer.finish().map_err(mcap_error)?;
    std::io::Write::flush(&mut writer.into_inner()).map_err(io)
}

// ---- Foxglove's message types (the fields we send) ----

#[derive(Serialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

fn time(ns: u64) -> Time {
    Time {
        sec: ns / 1_000_000_000,
        nsec: (ns % 1_000_000_000) as u32,
    }
}

#[derive(Serialize)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

fn v3(x: f64, y: f64, z: f64) -> Vector3 {
    Vector3 { x, y, z }
}

#[derive(Serialize)]
struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct Pose {
    position: Vector3,
    orientation: Quaternion,
}

/// A pose at `position` with the identity orientation (the world has no headings).
fn pose_at(position: Vector3) -> Pose {
    Pose {
        position,
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        },
    }
}

#[derive(Serialize, Clone, Copy)]
struct Color {
    r: f64,
    g: f64,
    b: f64,
    a: f64,
}

const fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// Live followers: the camera's blue markers.
const LIVE_FOLLOWER: Color = rgba(0.15, 0.4, 1.0, 1.0);
/// Dead followers, frozen where they died.
const DEAD_FOLLOWER: Color = rgba(0.5, 0.5, 0.5, 1.0);
/// Obstacles: the camera's red roofs.
const OBSTACLE: Color = rgba(0.8, 0.2, 0.15, 1.0);
/// The target pattern's slots.
const SLOT: Color = rgba(0.1, 0.75, 0.3, 0.9);
/// The arena floor, translucent.
const GROUND: Color = rgba(0.55, 0.65, 0.45, 0.35);
/// Follower id labels.
const LABEL: Color = rgba(1.0, 1.0, 1.0, 1.0);

#[derive(Serialize)]
struct KeyValuePair {
    key: String,
    value: String,
}

#[derive(Serialize)]
struct Primitive {
    pose: Pose,
    size: Vector3,
    color: Color,
}

#[derive(Serialize)]
struct CylinderPrimitive {
    pose: Pose,
    size: Vector3,
    bottom_scale: f64,
    top_scale: f64,
    color: Color,
}

#[derive(Serialize)]
struct TextPrimitive {
    pose: Pose,
    billboard: bool,
    font_size: f64,
    scale_invariant: bool,
    color: Color,
    text: String,
}

/// A `foxglove.SceneEntity`; the kinds of primitive we do not use are sent empty (the 3-D
/// panel expects every list).
#[derive(Serialize)]
struct SceneEntity {
    timestamp: Time,
    frame_id: &'static str,
    id: &'static str,
    lifetime: Time,
    frame_locked: bool,
    metadata: Vec<KeyValuePair>,
    arrows: Vec<Value>,
    cubes: Vec<Primitive>,
    spheres: Vec<Primitive>,
    cylinders: Vec<CylinderPrimitive>,
    lines: Vec<Value>,
    triangles: Vec<Value>,
    texts: Vec<TextPrimitive>,
    models: Vec<Value>,
}

impl SceneEntity {
    fn new(f: &Frame, id: &'static str) -> Self {
        Self {
            timestamp: time(f.stamp_ns),
            frame_id: WORLD_FRAME,
            id,
            // Zero: shown until the next update replaces it.
            lifetime: time(0),
            frame_locked: false,
            metadata: vec![KeyValuePair {
                key: "tick".into(),
                value: f.tick.to_string(),
            }],
            arrows: Vec::new(),
            cubes: Vec::new(),
            spheres: Vec::new(),
            cylinders: Vec::new(),
            lines: Vec::new(),
            triangles: Vec::new(),
            texts: Vec::new(),
            models: Vec::new(),
        }
    }
}

#[derive(Serialize)]
struct SceneUpdate {
    deletions: Vec<Value>,
    entities: Vec<SceneEntity>,
}

/// The arena floor, the obstacles, the pattern's slots for the current formation size and
/// the followers (live ones coloured, dead ones grey, each labelled with its id).
fn scene_update(rec: &RunRecord, f: &Frame) -> SceneUpdate {
    let c = &rec.config;
    let r = c.physics.agent_radius;
    let half = c.arena.half_size;

    let mut ground = SceneEntity::new(f, "arena");
    ground.cubes.push(Primitive {
        pose: pose_at(v3(0.0, 0.0, -0.005)),
        size: v3(2.0 * half, 2.0 * half, 0.01),
        color: GROUND,
    });

    let mut obstacles = SceneEntity::new(f, "obstacles");
    obstacles.cylinders = rec
        .scenario
        .obstacles
        .iter()
        .map(|o| CylinderPrimitive {
            pose: pose_at(v3(o.pos[0], o.pos[1], OBSTACLE_HEIGHT / 2.0)),
            size: v3(2.0 * o.radius, 2.0 * o.radius, OBSTACLE_HEIGHT),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: OBSTACLE,
        })
        .collect();

    let size = formation_size(f);
    let target = Vector2::new(rec.scenario.target[0], rec.scenario.target[1]);
    let mut slots = SceneEntity::new(f, "pattern");
    slots.metadata.push(KeyValuePair {
        key: "formation_size".into(),
        value: size.to_string(),
    });
    slots.cubes = world::formation::pattern(size, target, Shape::of(&c.formation))
        .iter()
        .map(|p| Primitive {
            pose: pose_at(v3(p.x, p.y, SLOT_MARKER / 4.0)),
            size: v3(SLOT_MARKER, SLOT_MARKER, SLOT_MARKER / 2.0),
            color: SLOT,
        })
        .collect();

    let mut followers = SceneEntity::new(f, "followers");
    for (id, p) in f.pos.iter().enumerate() {
        let alive = f.alive.get(id).copied().unwrap_or(false);
        followers.spheres.push(Primitive {
            // Resting on the ground: the centre one radius up.
            pose: pose_at(v3(p[0], p[1], r)),
            size: v3(2.0 * r, 2.0 * r, 2.0 * r),
            color: if alive { LIVE_FOLLOWER } else { DEAD_FOLLOWER },
        });
        followers.texts.push(TextPrimitive {
            pose: pose_at(v3(p[0], p[1], 2.0 * r + 0.1)),
            billboard: true,
            font_size: 0.15,
            scale_invariant: false,
            color: LABEL,
            text: id.to_string(),
        });
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![ground, obstacles, slots, followers],
    }
}

fn formation_size(f: &Frame) -> usize {
    f.alive.iter().filter(|a| **a).count()
}

#[derive(Serialize)]
struct PosesInFrame {
    timestamp: Time,
    frame_id: &'static str,
    poses: Vec<Pose>,
}

/// Every follower's position on the ground plane (dead ones where they died).
fn poses(f: &Frame) -> PosesInFrame {
    PosesInFrame {
        timestamp: time(f.stamp_ns),
        frame_id: WORLD_FRAME,
        poses: f.pos.iter().map(|p| pose_at(v3(p[0], p[1], 0.0))).collect(),
    }
}

#[derive(Serialize)]
struct Vector2Json {
    x: f64,
    y: f64,
}

fn v2(p: &[f64; 2]) -> Vector2Json {
    Vector2Json { x: p[0], y: p[1] }
}

#[derive(Serialize)]
struct WorldStateJson {
    timestamp: Time,
    tick: u64,
    formation_size: usize,
    formation_error: f64,
    reward: f64,
    target: Vector2Json,
    alive: Vec<bool>,
    positions: Vec<Vector2Json>,
    velocities: Vec<Vector2Json>,
}

fn world_state(rec: &RunRecord, f: &Frame) -> WorldStateJson {
    WorldStateJson {
        timestamp: time(f.stamp_ns),
        tick: f.tick,
        formation_size: formation_size(f),
        formation_error: f.formation_error,
        reward: f.reward,
        target: v2(&rec.scenario.target),
        alive: f.alive.clone(),
        positions: f.pos.iter().map(v2).collect(),
        velocities: f.vel.iter().map(v2).collect(),
    }
}

#[derive(Serialize)]
struct ActionJson {
    id: usize,
    alive: bool,
    accel: Vector2Json,
    mode: u32,
    mode_names: Vec<String>,
    /// |a_sent - a_commanded| of the follower's safety layer, m/s^2.
    safety_correction: f32,
}

#[derive(Serialize)]
struct FollowerActionsJson {
    timestamp: Time,
    tick: u64,
    actions: Vec<ActionJson>,
}

fn follower_actions(f: &Frame) -> FollowerActionsJson {
    FollowerActionsJson {
        timestamp: time(f.stamp_ns),
        tick: f.tick,
        actions: f
            .accel
            .iter()
            .enumerate()
            .map(|(id, a)| {
                let mode = f.modes.get(id).copied().unwrap_or(0);
                ActionJson {
                    id,
                    alive: f.alive.get(id).copied().unwrap_or(false),
                    accel: v2(a),
                    mode,
                    mode_names: ActionMode(mode).names(),
                    safety_correction: f.corrections.get(id).copied().unwrap_or(0.0),
                }
            })
            .collect(),
    }
}

#[derive(Serialize)]
struct RawImage {
    timestamp: Time,
    frame_id: &'static str,
    width: u32,
    height: u32,
    encoding: &'static str,
    step: u32,
    data: String,
}

fn raw_image(r: &ImageRecord) -> RawImage {
    RawImage {
        timestamp: time(r.stamp_ns),
        frame_id: CAMERA_FRAME,
        width: r.width,
        height: r.height,
        encoding: "mono8",
        step: r.width,
        data: base64::engine::general_purpose::STANDARD.encode(&r.pixels),
    }
}

// ---- Logs ----

/// One log message: a line that starts with a timestamp and the lines after it that do not.
#[derive(Debug, Clone, PartialEq)]
struct LogEntry {
    time_ns: u64,
    /// foxglove.LogLevel: 0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
    level: u8,
    message: String,
    /// The process (the file's stem).
    name: String,
    /// The file, relative to the run directory.
    file: String,
    /// 1-based line of the message's first line.
    line: u32,
}

#[derive(Serialize)]
struct LogJson<'a> {
    timestamp: Time,
    level: u8,
    message: &'a str,
    name: &'a str,
    file: &'a str,
    line: u32,
}

fn log_message(e: &LogEntry) -> LogJson<'_> {
    LogJson {
        timestamp: time(e.time_ns),
        level: e.level,
        message: &e.message,
        name: &e.name,
        file: &e.file,
        line: e.line,
    }
}

/// Every entry of every `*.log` in `dir`, merged in time order (none if `dir` is missing).
fn read_logs(dir: &Path) -> Result<Vec<LogEntry>, RecordingError> {
    let log_error = |path: &Path| {
        let path = path.display().to_string();
        move |source| RecordingError::Log { path, source }
    };
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(log_error(dir))? {
        let path = entry.map_err(log_error(dir))?.path();
        if path.extension().is_some_and(|e| e == "log") && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    let mut entries = Vec::new();
    for path in files {
        let bytes = std::fs::read(&path).map_err(log_error(&path))?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let file = format!(
            "logs/{}",
            path.file_name().unwrap_or_default().to_string_lossy()
        );
        // A file with no timestamp at all (e.g. only a panic on stderr) is placed at its
        // modification time.
        let modified_ns = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos() as u64);
        entries.extend(parse_log(
            &String::from_utf8_lossy(&bytes),
            &name,
            &file,
            modified_ns,
        ));
    }
    // Stable: lines of one file with equal stamps keep their order.
    entries.sort_by_key(|e| e.time_ns);
    Ok(entries)
}

/// Splits one log file into entries. A line that does not start with an RFC 3339 timestamp
/// continues the previous entry's message; lines before the first timestamp (stderr output
/// of a starting process) form an entry of unknown level at the first timestamp.
fn parse_log(text: &str, name: &str, file: &str, fallback_ns: u64) -> Vec<LogEntry> {
    let mut entries: Vec<LogEntry> = Vec::new();
    let mut leading: Option<LogEntry> = None;
    for (k, line) in text.lines().enumerate() {
        let line_no = k as u32 + 1;
        match parse_log_line(line) {
            Some((time_ns, level, message)) => entries.push(LogEntry {
                time_ns,
                level,
                message: message.to_string(),
                name: name.to_string(),
                file: file.to_string(),
                line: line_no,
            }),
            None => match entries.last_mut().or(leading.as_mut()) {
                Some(e) => {
                    e.message.push('\n');
                    e.message.push_str(line);
                }
                None => {
                    leading = Some(LogEntry {
                        time_ns: fallback_ns,
                        level: 0,
                        message: line.to_string(),
                        name: name.to_string(),
                        file: file.to_string(),
                        line: line_no,
                    })
                }
            },
        }
    }
    if let Some(mut first) = leading {
        if let Some(e) = entries.first() {
            first.time_ns = e.time_ns;
        }
        entries.insert(0, first);
    }
    for e in &mut entries {
        e.message.truncate(e.message.trim_end().len());
    }
    entries
}

/// `2026-12-17T14:33:25.123456Z  INFO tick{tick=3}: message k=v` (tracing-subscriber's
/// default format) -> (ns since the epoch, foxglove level, the rest after the level).
fn parse_log_line(line: &str) -> Option<(u64, u8, &str)> {
    let (stamp, rest) = line.split_once(' ')?;
    let time = humantime::parse_rfc3339(stamp).ok()?;
    let time_ns = time.duration_since(std::time::UNIX_EPOCH).ok()?.as_nanos() as u64;
    let rest = rest.trim_start();
    let (word, message) = rest.split_once(' ').unwrap_or((rest, ""));
    let level = match word {
        "TRACE" | "DEBUG" => 1,
        "INFO" => 2,
        "WARN" => 3,
        "ERROR" => 4,
        _ => return Some((time_ns, 0, rest)),
    };
    Some((time_ns, level, message.trim_start()))
}

// ---- JSON Schemas of what we send ----

fn schema_time() -> Value {
    json!({
        "type": "object",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
        }
    })
}

fn schema_vector(axes: &[&str]) -> Value {
    let props: serde_json::Map<String, Value> = axes
        .iter()
        .map(|a| (a.to_string(), json!({"type": "number"})))
        .collect();
    json!({"type": "object", "properties": props})
}

fn schema_pose() -> Value {
    json!({
        "type": "object",
        "properties": {
            "position": schema_vector(&["x", "y", "z"]),
            "orientation": schema_vector(&["x", "y", "z", "w"])
        }
    })
}

fn schema_color() -> Value {
    schema_vector(&["r", "g", "b", "a"])
}

fn schema_array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

fn schema_primitive(extra: &[(&str, Value)]) -> Value {
    let mut props = serde_json::Map::new();
    props.insert("pose".into(), schema_pose());
    props.insert("size".into(), schema_vector(&["x", "y", "z"]));
    props.insert("color".into(), schema_color());
    for (k, v) in extra {
        props.insert(k.to_string(), v.clone());
    }
    json!({"type": "object", "properties": props})
}

/// The JSON Schema document of `schema`: the fields we send.
fn json_schema(schema: Schema) -> Value {
    let number = json!({"type": "number"});
    let integer = json!({"type": "integer", "minimum": 0});
    let string = json!({"type": "string"});
    let boolean = json!({"type": "boolean"});
    let any_object = json!({"type": "object"});
    let body = match schema {
        Schema::SceneUpdate => json!({
            "deletions": schema_array(json!({
                "type": "object",
                "properties": {"timestamp": schema_time(), "type": integer, "id": string}
            })),
            "entities": schema_array(json!({
                "type": "object",
                "properties": {
                    "timestamp": schema_time(),
                    "frame_id": string,
                    "id": string,
                    "lifetime": schema_time(),
                    "frame_locked": boolean,
                    "metadata": schema_array(json!({
                        "type": "object",
                        "properties": {"key": string, "value": string}
                    })),
                    "arrows": schema_array(any_object.clone()),
                    "cubes": schema_array(schema_primitive(&[])),
                    "spheres": schema_array(schema_primitive(&[])),
                    "cylinders": schema_array(schema_primitive(&[
                        ("bottom_scale", number.clone()),
                        ("top_scale", number.clone()),
                    ])),
                    "lines": schema_array(any_object.clone()),
                    "triangles": schema_array(any_object.clone()),
                    "texts": schema_array(json!({
                        "type": "object",
                        "properties": {
                            "pose": schema_pose(),
                            "billboard": boolean,
                            "font_size": number,
                            "scale_invariant": boolean,
                            "color": schema_color(),
                            "text": string
                        }
                    })),
                    "models": schema_array(any_object)
                }
            }))
        }),
        Schema::PosesInFrame => json!({
            "timestamp": schema_time(),
            "frame_id": string,
            "poses": schema_array(schema_pose())
        }),
        Schema::RawImage => json!({
            "timestamp": schema_time(),
            "frame_id": string,
            "width": integer,
            "height": integer,
            "encoding": string,
            "step": integer,
            "data": {"type": "string", "contentEncoding": "base64"}
        }),
        Schema::Log => json!({
            "timestamp": schema_time(),
            "level": {
                "type": "integer",
                "description": "0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal"
            },
            "message": string,
            "name": string,
            "file": string,
            "line": integer
        }),
        Schema::WorldState => json!({
            "timestamp": schema_time(),
            "tick": integer,
            "formation_size": integer,
            "formation_error": {"type": "number", "description": "Hausdorff error of the live followers against the pattern at the target, m"},
            "reward": {"type": "number", "description": "sum over live followers of the reward terms"},
            "target": schema_vector(&["x", "y"]),
            "alive": schema_array(boolean),
            "positions": schema_array(schema_vector(&["x", "y"])),
            "velocities": schema_array(schema_vector(&["x", "y"]))
        }),
        Schema::FollowerActions => json!({
            "timestamp": schema_time(),
            "tick": integer,
            "actions": schema_array(json!({
                "type": "object",
                "properties": {
                    "id": integer,
                    "alive": boolean,
                    "accel": schema_vector(&["x", "y"]),
                    "mode": {"type": "integer", "description": "ActionMode bits: 1 fallback, 2 classical, 4 policy, 8 safety layer changed it, 16 no admissible action"},
                    "mode_names": schema_array(string),
                    "safety_correction": {"type": "number", "description": "how much the follower's safety layer changed the action, m/s^2"}
                }
            }))
        }),
    };
    json!({"title": schema.name(), "type": "object", "properties": body})
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::image_log::{ImageLogWriter, LinkSide};
    use ipc_types::{GrayImage, SwarmConfig};
    use std::collections::HashMap;
    use world::record::{Death, DeathReason, EndReason, WorldSummary, RECORD_FORMAT};
    use world::scenario::Scenario;

    const T0: u64 = 1_800_000_000_000_000_000;
    const TICK_NS: u64 = 10_000_000;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("recording-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Three followers over four ticks; follower 2 dies at tick 2.
    fn synthetic_record() -> RunRecord {
        let config = SwarmConfig::default_config();
        let scenario = Scenario::generate(&config, 5, 3).unwrap();
        let frames = (0..4u64)
            .map(|t| {
                let alive = vec![true, true, t < 2];
                Frame {
                    tick: t,
                    stamp_ns: T0 + t * TICK_NS,
                    pos: scenario
                        .start
                        .iter()
                        .map(|p| [p[0] + 0.01 * t as f64, p[1]])
                        .collect(),
                    vel: vec![[0.1, 0.0]; 3],
                    formation_error: 2.0 - 0.1 * t as f64,
                    modes: alive
                        .iter()
                        .map(|a| if *a { ActionMode::POLICY } else { 0 })
                        .collect(),
                    accel: alive
                        .iter()
                        .map(|a| if *a { [1.0, -2.0] } else { [0.0, 0.0] })
                        .collect(),
                    corrections: vec![0.0, if t == 0 { 0.5 } else { 0.0 }, 0.0],
                    alive,
                    reward: -1.0,
                }
            })
            .collect();
        RunRecord {
            format: RECORD_FORMAT,
            instance: "synthetic".into(),
            config,
            scenario,
            frames,
            deaths: vec![Death {
                id: 2,
                tick: 2,
                reason: DeathReason::NodeDead,
            }],
            returns: vec![],
            leader_events: vec![],
            summary: WorldSummary {
                ticks: 3,
                n_followers: 3,
                alive_at_end: 2,
                end: EndReason::MaxTicks,
                wall_s: 0.03,
                ticks_per_s: 100.0,
                round_trip_us_mean: 100.0,
                round_trip_us_p50: 90.0,
                round_trip_us_p99: 300.0,
                timing: Default::default(),
                stats: world::sim::SimStats {
                    agent_collisions: 0,
                    obstacle_collisions: 0,
                    min_separation: 0.5,
                    min_obstacle_gap: 0.3,
                },
                fallback_ticks: 0,
                rejected_actions: 0,
                follower_rejected_frames: vec![0; 3],
                follower_dropped_frames: vec![0; 3],
            },
        }
    }

    fn stamp(ns: u64) -> String {
        humantime::format_rfc3339_micros(
            std::time::UNIX_EPOCH + std::time::Duration::from_nanos(ns),
        )
        .to_string()
    }

    /// A run directory with the record, two logs (with a continuation and a stderr line) and
    /// both image logs (the follower's last record cut short).
    fn synthetic_run(dir: &Path) -> RunRecord {
        let rec = synthetic_record();
        rec.save(&dir.join("trajectory.bin")).unwrap();
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).unwrap();
        std::fs::write(
            logs.join("world.log"),
            format!(
                "{}  INFO world up; waiting for followers followers=3\n\
                 {}  WARN tick{{tick=2}}: follower declared dead agent=2\n\
                 {}  INFO run summary\n  formation for 3: 2 ticks\n  result: OK\n",
                stamp(T0),
                stamp(T0 + 2 * TICK_NS + 5_000),
                stamp(T0 + 4 * TICK_NS),
            ),
        )
        .unwrap();
        std::fs::write(
            logs.join("follower-0.log"),
            format!(
                "a line on stderr before logging started\n\
                 {} DEBUG tick{{tick=0 agent=0}}: frame decoded frame=0\n\
                 {} ERROR follower failed agent=0\n\
                 error: the world is gone\n",
                stamp(T0 + TICK_NS),
                stamp(T0 + 3 * TICK_NS),
            ),
        )
        .unwrap();
        let image = |v: f32| {
            let mut g = GrayImage::filled(64, 1.0);
            g.set(10, 20, v);
            g
        };
        let mut leader = ImageLogWriter::create(&image_log_path(dir, "leader")).unwrap();
        for t in 0..3 {
            let r =
                ImageRecord::from_gray(t, t, T0 + t * TICK_NS + 1, LinkSide::Leader, &image(0.0));
            leader.append(&r).unwrap();
        }
        let follower_path = image_log_path(dir, "follower-0");
        let mut follower = ImageLogWriter::create(&follower_path).unwrap();
        for t in 0..3 {
            let side = LinkSide::Follower { id: 0 };
            let r = ImageRecord::from_gray(t, t, T0 + t * TICK_NS + 2, side, &image(0.2));
            follower.append(&r).unwrap();
        }
        let bytes = std::fs::read(&follower_path).unwrap();
        std::fs::write(&follower_path, &bytes[..bytes.len() - 100]).unwrap();
        rec
    }

    struct ReadBack {
        /// topic -> (schema name, schema encoding, message encoding, schema document).
        channels: HashMap<String, (String, String, String, Value)>,
        /// topic -> (log time, JSON) in file order.
        messages: HashMap<String, Vec<(u64, Value)>>,
        /// Every message's log time in file order.
        file_order: Vec<u64>,
    }

    fn read_back(path: &Path) -> ReadBack {
        let bytes = std::fs::read(path).unwrap();
        let mut rb = ReadBack {
            channels: HashMap::new(),
            messages: HashMap::new(),
            file_order: Vec::new(),
        };
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let schema = m
                .channel
                .schema
                .as_ref()
                .expect("every channel has a schema");
            rb.channels.insert(
                m.channel.topic.clone(),
                (
                    schema.name.clone(),
                    schema.encoding.clone(),
                    m.channel.message_encoding.clone(),
                    serde_json::from_slice(&schema.data).expect("schema is JSON"),
                ),
            );
            let json: Value = serde_json::from_slice(&m.data)
                .unwrap_or_else(|e| panic!("{} message is not JSON: {e}", m.channel.topic));
            assert_eq!(m.publish_time, m.log_time);
            rb.file_order.push(m.log_time);
            rb.messages
                .entry(m.channel.topic.clone())
                .or_default()
                .push((m.log_time, json));
        }
        // The summary section agrees with the messages.
        let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
        let stats = summary.stats.expect("statistics");
        for (id, n) in &stats.channel_message_counts {
            let topic = &summary.channels[id].topic;
            assert_eq!(*n as usize, rb.messages[topic].len(), "{topic}");
        }
        rb
    }

    #[test]
    fn a_synthetic_run_exports_every_topic_and_reads_back() {
        let dir = scratch("full");
        let rec = synthetic_run(&dir);
        let export = export_mcap(&dir).unwrap();
        assert_eq!(export.path, dir.join(MCAP_FILE));
        assert!(!dir.join("run.mcap.part").exists());
        let rb = read_back(&export.path);

        let expected = [
            (TOPIC_SCENE, "foxglove.SceneUpdate", 4),
            (TOPIC_POSES, "foxglove.PosesInFrame", 4),
            (TOPIC_STATE, "sbc.WorldState", 4),
            (TOPIC_ACTIONS, "sbc.FollowerActions", 4),
            (TOPIC_LEADER_IMAGE, "foxglove.RawImage", 3),
            (TOPIC_FOLLOWER_IMAGE, "foxglove.RawImage", 2),
            // 3 world entries, the stderr line before logging started, 2 follower entries.
            (TOPIC_LOG, "foxglove.Log", 6),
        ];
        assert_eq!(rb.channels.len(), expected.len());
        for (topic, schema, n) in expected {
            let (name, schema_encoding, message_encoding, doc) = &rb.channels[topic];
            assert_eq!(
                (
                    name.as_str(),
                    schema_encoding.as_str(),
                    message_encoding.as_str()
                ),
                (schema, "jsonschema", "json"),
                "{topic}"
            );
            assert_eq!(doc["title"], schema);
            assert_eq!(doc["type"], "object");
            assert_eq!(rb.messages[topic].len(), n, "{topic}");
            assert_eq!(export.count(topic), n as u64, "{topic}");
        }
        assert!(rb.file_order.windows(2).all(|w| w[0] <= w[1]));
        let text = export.text();
        assert!(
            text.contains("/log") && text.contains("foxglove.Log"),
            "{text}"
        );
        assert_eq!(export.notes.len(), 1, "{:?}", export.notes);
        assert!(
            export.notes[0].contains("follower-0.bin") && export.notes[0].contains("2 complete"),
            "{:?}",
            export.notes
        );

        // World topics: at the frames' stamps, with what the frames hold.
        for topic in [TOPIC_SCENE, TOPIC_POSES, TOPIC_STATE, TOPIC_ACTIONS] {
            let times: Vec<u64> = rb.messages[topic].iter().map(|m| m.0).collect();
            let stamps: Vec<u64> = rec.frames.iter().map(|f| f.stamp_ns).collect();
            assert_eq!(times, stamps, "{topic}");
        }
        let last_scene = &rb.messages[TOPIC_SCENE][3].1;
        let entity = |id: &str| {
            last_scene["entities"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["id"] == id)
                .unwrap_or_else(|| panic!("no entity {id}"))
                .clone()
        };
        assert_eq!(entity("followers")["frame_id"], "world");
        let spheres = entity("followers")["spheres"].as_array().unwrap().clone();
        assert_eq!(spheres.len(), 3);
        let grey = &spheres[2]["color"];
        assert!(grey["r"] == grey["g"] && grey["g"] == grey["b"], "{grey}");
        assert_ne!(spheres[0]["color"], spheres[2]["color"]);
        assert_eq!(
            spheres[0]["size"]["x"].as_f64().unwrap(),
            2.0 * rec.config.physics.agent_radius
        );
        let cylinders = entity("obstacles")["cylinders"].as_array().unwrap().clone();
        assert_eq!(cylinders.len(), rec.scenario.obstacles.len());
        assert_eq!(
            cylinders[0]["size"]["x"].as_f64().unwrap(),
            2.0 * rec.scenario.obstacles[0].radius
        );
        assert!(cylinders[0]["pose"]["position"]["z"].as_f64().unwrap() > 0.0);
        // Two live followers at the end: the pattern for two.
        assert_eq!(entity("pattern")["cubes"].as_array().unwrap().len(), 2);
        let first_scene = &rb.messages[TOPIC_SCENE][0].1["entities"];
        let first_pattern = first_scene
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["id"] == "pattern")
            .unwrap();
        assert_eq!(first_pattern["cubes"].as_array().unwrap().len(), 3);
        let poses = &rb.messages[TOPIC_POSES][1].1;
        assert_eq!(poses["poses"].as_array().unwrap().len(), 3);
        assert_eq!(poses["poses"][0]["orientation"]["w"], 1.0);
        assert_eq!(poses["timestamp"]["sec"], T0 / 1_000_000_000);
        assert_eq!(poses["timestamp"]["nsec"], TICK_NS);
        let state = &rb.messages[TOPIC_STATE][3].1;
        assert_eq!(state["tick"], 3);
        assert_eq!(state["formation_size"], 2);
        assert_eq!(state["alive"], json!([true, true, false]));
        assert!((state["formation_error"].as_f64().unwrap() - 1.7).abs() < 1e-12);
        let actions = &rb.messages[TOPIC_ACTIONS][0].1["actions"];
        assert_eq!(actions[1]["accel"], json!({"x": 1.0, "y": -2.0}));
        assert_eq!(actions[1]["mode_names"], json!(["policy"]));
        assert_eq!(actions[1]["safety_correction"], json!(0.5));
        assert_eq!(actions[0]["safety_correction"], json!(0.0));
        let dead = &rb.messages[TOPIC_ACTIONS][3].1["actions"][2];
        assert_eq!(dead["accel"], json!({"x": 0.0, "y": 0.0}));
        assert_eq!(dead["alive"], false);

        // Images: 64x64 mono8 whose pixels are the recorded ones.
        for (topic, dark) in [(TOPIC_LEADER_IMAGE, 0u8), (TOPIC_FOLLOWER_IMAGE, 51)] {
            let img = &rb.messages[topic][0].1;
            assert_eq!(
                (
                    &img["width"],
                    &img["height"],
                    &img["step"],
                    &img["encoding"]
                ),
                (&json!(64), &json!(64), &json!(64), &json!("mono8"))
            );
            let data = base64::engine::general_purpose::STANDARD
                .decode(img["data"].as_str().unwrap())
                .unwrap();
            assert_eq!(data.len(), 64 * 64);
            assert_eq!((data[20 * 64 + 10], data[0]), (dark, 255), "{topic}");
        }

        // Logs: merged in time order, continuation lines kept, levels and names mapped.
        let logs = &rb.messages[TOPIC_LOG];
        assert!(logs.windows(2).all(|w| w[0].0 <= w[1].0));
        let summary = logs
            .iter()
            .find(|m| m.1["message"].as_str().unwrap().starts_with("run summary"))
            .unwrap();
        assert_eq!(
            summary.1["message"],
            "run summary\n  formation for 3: 2 ticks\n  result: OK"
        );
        assert_eq!(summary.1["name"], "world");
        assert_eq!(summary.1["file"], "logs/world.log");
        assert_eq!(summary.1["line"], 3);
        assert_eq!(summary.0, T0 + 4 * TICK_NS);
        let levels: Vec<(String, u64)> = logs
            .iter()
            .map(|m| {
                (
                    m.1["name"].as_str().unwrap().to_string(),
                    m.1["level"].as_u64().unwrap(),
                )
            })
            .collect();
        let names = |v: &[(&str, u64)]| -> Vec<(String, u64)> {
            v.iter().map(|(n, l)| (n.to_string(), *l)).collect()
        };
        // In time order: world INFO at T0, then follower-0's stderr line (placed at its
        // first stamp) and DEBUG at T0 + 1 tick, world WARN, follower ERROR, world summary.
        assert_eq!(
            levels,
            names(&[
                ("world", 2),
                ("follower-0", 0),
                ("follower-0", 1),
                ("world", 3),
                ("follower-0", 4),
                ("world", 2),
            ])
        );
        assert_eq!(
            logs[4].1["message"],
            "follower failed agent=0\nerror: the world is gone"
        );
        assert_eq!(
            logs[3].1["message"],
            "tick{tick=2}: follower declared dead agent=2"
        );
        assert_eq!(logs[3].0, T0 + 2 * TICK_NS + 5_000);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn missing_images_and_logs_leave_their_topics_out() {
        let dir = scratch("bare");
        synthetic_record()
            .save(&dir.join("trajectory.bin"))
            .unwrap();
        let export = export_mcap(&dir).unwrap();
        let topics: Vec<_> = export.topics.iter().map(|t| t.topic).collect();
        assert_eq!(
            topics,
            [TOPIC_SCENE, TOPIC_POSES, TOPIC_STATE, TOPIC_ACTIONS]
        );
        assert_eq!(export.notes.len(), 3, "{:?}", export.notes);
        let notes = export.notes.join("\n");
        for needle in ["leader.bin", "follower-0.bin", "logs"] {
            assert!(notes.contains(needle), "{notes}");
        }
        assert_eq!(read_back(&export.path).channels.len(), 4);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_missing_or_corrupt_record_is_an_error_naming_it() {
        let dir = scratch("corrupt");
        let record = dir.join("trajectory.bin");
        let e = export_mcap(&dir).unwrap_err().to_string();
        assert!(e.contains(&record.display().to_string()), "{e}");

        synthetic_record().save(&record).unwrap();
        let good = std::fs::read(&record).unwrap();
        // Bytes from a fixed xorshift: not a record.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let random: Vec<u8> = (0..4096)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x as u8
            })
            .collect();
        for bytes in [
            &random[..],
            &good[..good.len() / 3],
            &good[..good.len() - 1],
        ] {
            std::fs::write(&record, bytes).unwrap();
            let e = export_mcap(&dir).unwrap_err();
            assert!(matches!(e, RecordingError::Record(_)), "{e}");
            assert!(e.to_string().contains(&record.display().to_string()), "{e}");
            assert!(!dir.join(MCAP_FILE).exists());
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_malformed_image_log_is_an_error_naming_it() {
        let dir = scratch("badimages");
        synthetic_run(&dir);
        let leader = image_log_path(&dir, "leader");
        std::fs::write(&leader, b"not an image log").unwrap();
        let e = export_mcap(&dir).unwrap_err().to_string();
        assert!(e.contains(&leader.display().to_string()), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn log_lines_parse_tracing_s_default_format() {
        let (ns, level, rest) =
            parse_log_line("2026-12-17T14:33:25.123456Z  INFO tick{tick=3}: message k=v").unwrap();
        assert_eq!(level, 2);
        assert_eq!(rest, "tick{tick=3}: message k=v");
        assert_eq!(ns % 1_000_000_000, 123_456_000);
        assert_eq!(
            ns,
            humantime::parse_rfc3339("2026-12-17T14:33:25.123456Z")
                .unwrap()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        );
        assert_eq!(parse_log_line("2026-12-17T14:33:25Z ERROR x").unwrap().1, 4);
        assert_eq!(parse_log_line("2026-12-17T14:33:25Z TRACE x").unwrap().1, 1);
        // A stamp without a level word: unknown level, the whole rest is the message.
        assert_eq!(
            parse_log_line("2026-12-17T14:33:25Z plain text").unwrap(),
            (1_797_518_005_000_000_000, 0, "plain text")
        );
        for continuation in [
            "  formation for 8: 69 ticks",
            "",
            "error: x",
            "thread 'main' panicked",
        ] {
            assert!(parse_log_line(continuation).is_none(), "{continuation:?}");
        }
    }
}
