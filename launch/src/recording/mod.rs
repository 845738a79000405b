//! The run for Foxglove: the messages of a run, built once for the recorder process
//! ([`crate::recorder`]: live from the bus into `run.mcap` and, with `--live`, the Foxglove
//! WebSocket server) and for `swarm export mcap` (from a run's `trajectory.bin` and logs).
//!
//! Foxglove's own schemas come from the official SDK (`foxglove::messages`: SceneUpdate,
//! PosesInFrame, RawImage, Log), ours (`SbcWorldState`, `SbcFollowerAction`) are derived
//! with `foxglove::Encode`; everything is protobuf and every channel carries its schema (a
//! FileDescriptorSet), in the file as on the wire. docs/recording.md lists the topics.

pub mod export;
pub mod logs;

use ipc_types::image_frame::{ImageFrame, LinkSide};
use ipc_types::{ActionMode, FollowerAction, SwarmConfig, WorldState};
use nalgebra::Vector2;
use std::collections::BTreeMap;
use std::sync::Arc;
use world::formation::Shape;
use world::physics::Obstacle;

pub use export::{export_mcap, McapExport, RecordingError};
use foxglove::messages::{
    Color, CubePrimitive, CylinderPrimitive, FrameTransform, FrameTransforms, KeyValuePair, Log,
    Pose, PosesInFrame, Quaternion, RawImage, SceneEntity, SceneEntityDeletion, SceneUpdate,
    SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, PartialMetadata};

/// The recording's file name inside a run directory.
pub const MCAP_FILE: &str = "run.mcap";

/// The scene: followers, obstacles, the target pattern (`foxglove.SceneUpdate`, per tick).
pub const TOPIC_SCENE: &str = "/world/scene";
/// Every follower's pose (`foxglove.PosesInFrame`, per tick).
pub const TOPIC_POSES: &str = "/world/poses";
/// The world's state (`sbc.WorldState`, per tick).
pub const TOPIC_STATE: &str = "/world/state";
/// Every follower's answer, one message per follower and tick (`sbc.FollowerAction`).
pub const TOPIC_ACTIONS: &str = "/followers/action";
/// The leader's semantic image as encoded (`foxglove.RawImage`, per broadcast frame).
pub const TOPIC_LEADER_IMAGE: &str = "/leader/semantic_image";
/// Every process's log lines (`foxglove.Log`).
pub const TOPIC_LOG: &str = "/log";
/// Where the leader's camera is in the world frame (`foxglove.FrameTransforms`, per tick:
/// a client that connects late gets it at once).
pub const TOPIC_TF: &str = "/tf";

/// The schema names of our two messages.
pub const SCHEMA_STATE: &str = "sbcworldstate.SbcWorldState";
pub const SCHEMA_ACTION: &str = "sbcfolloweraction.SbcFollowerAction";

/// Follower `k`'s reconstructions as decoded (`foxglove.RawImage`, per decoded frame).
pub fn follower_image_topic(k: u32) -> String {
    format!("/follower/{k}/reconstruction")
}

/// The frame every scene and pose message is in: the arena, metres, z up, ground at z = 0.
const WORLD_FRAME: &str = "world";
/// The frame of the image topics: the leader's downward camera.
const CAMERA_FRAME: &str = "leader_camera";
/// Where the 3-D view draws the leader's camera, looking straight down at the arena's centre
/// (m; the world is flat and the camera's footprint is the arena, so this is for the eye).
const CAMERA_ALTITUDE: f64 = 8.0;
/// Height of an obstacle's cylinder (m): the world is flat; this makes it visible in 3-D.
const OBSTACLE_HEIGHT: f64 = 0.4;
/// Side of a pattern slot's marker (m).
const SLOT_MARKER: f64 = 0.08;

const LIVE_FOLLOWER: Color = rgba(0.15, 0.4, 1.0, 1.0);
const DEAD_FOLLOWER: Color = rgba(0.5, 0.5, 0.5, 1.0);
const OBSTACLE: Color = rgba(0.8, 0.2, 0.15, 1.0);
const SLOT: Color = rgba(0.1, 0.75, 0.3, 0.9);
const GROUND: Color = rgba(0.55, 0.65, 0.45, 0.35);
const LABEL: Color = rgba(1.0, 1.0, 1.0, 1.0);

/// Ours: the world's state of one tick (schema `sbcworldstate.SbcWorldState`: the SDK's
/// derive names the package after the type).
#[derive(Debug, Clone, PartialEq, foxglove::Encode)]
pub struct SbcWorldState {
    /// The world's stamp of the state (ns since the Unix epoch).
    pub stamp_ns: u64,
    pub tick: u64,
    pub formation_size: u32,
    /// Hausdorff distance of the live followers to their pattern (m).
    pub formation_error: f64,
    /// Sum of the live followers' rewards (the training's terms).
    pub reward: f64,
    pub target_x: f64,
    pub target_y: f64,
    /// Per follower id.
    pub alive: Vec<bool>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub vx: Vec<f64>,
    pub vy: Vec<f64>,
}

/// Ours: one follower's answer to the state of a tick (`sbcfolloweraction.SbcFollowerAction`).
#[derive(Debug, Clone, PartialEq, foxglove::Encode)]
pub struct SbcFollowerAction {
    /// The follower's stamp (ns since the Unix epoch).
    pub stamp_ns: u64,
    pub tick: u64,
    pub id: u32,
    /// Commanded acceleration (m/s^2).
    pub accel_x: f64,
    pub accel_y: f64,
    /// `ActionMode` bits, and their names comma separated.
    pub mode: u32,
    pub mode_names: String,
    /// |a_sent - a_commanded| of its safety layer (m/s^2).
    pub safety_correction: f32,
}

/// One tick of the world as the recording shows it, from a wire state (live) or a record
/// frame (export): the same messages either way.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub tick: u64,
    pub stamp_ns: u64,
    pub pos: Vec<[f64; 2]>,
    pub vel: Vec<[f64; 2]>,
    pub alive: Vec<bool>,
    pub obstacles: Vec<Obstacle>,
    pub target: [f64; 2],
}

impl Snapshot {
    /// The snapshot of a validated wire state.
    pub fn of_state(s: &WorldState) -> Self {
        let n = s.n_followers as usize;
        Self {
            tick: s.tick,
            stamp_ns: s.stamp_ns,
            pos: s.pos[..n].to_vec(),
            vel: s.vel[..n].to_vec(),
            alive: s.alive[..n].iter().map(|a| *a != 0).collect(),
            obstacles: s.obstacles[..s.n_obstacles as usize]
                .iter()
                .map(|o| Obstacle {
                    pos: [o[0], o[1]],
                    radius: o[2],
                })
                .collect(),
            target: s.target,
        }
    }

    /// The snapshot of one recorded frame.
    pub fn of_frame(rec: &world::RunRecord, f: &world::record::Frame) -> Self {
        Self {
            tick: f.tick,
            stamp_ns: f.stamp_ns,
            pos: f.pos.clone(),
            vel: f.vel.clone(),
            alive: f.alive.clone(),
            obstacles: rec.scenario.obstacles.clone(),
            target: rec.scenario.target,
        }
    }

    fn live(&self) -> Vec<usize> {
        (0..self.alive.len()).filter(|&i| self.alive[i]).collect()
    }
}

const fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn v3(x: f64, y: f64, z: f64) -> Option<Vector3> {
    Some(Vector3 { x, y, z })
}

fn pose_at(position: Option<Vector3>) -> Option<Pose> {
    Some(Pose {
        position,
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    })
}

/// Nanoseconds since the epoch as Foxglove's timestamp (saturating at its 2106 limit).
pub fn timestamp(ns: u64) -> Option<Timestamp> {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Some(Timestamp::new(sec, (ns % 1_000_000_000) as u32))
}

fn entity(s: &Snapshot, id: &str) -> SceneEntity {
    SceneEntity {
        timestamp: timestamp(s.stamp_ns),
        frame_id: WORLD_FRAME.into(),
        id: id.into(),
        ..Default::default()
    }
}

/// The arena floor, the obstacles, the pattern's slots for the current formation size and
/// the followers (live ones coloured, dead ones grey, each labelled with its id).
pub fn scene_update(cfg: &SwarmConfig, s: &Snapshot) -> SceneUpdate {
    let r = cfg.physics.agent_radius;
    let half = cfg.arena.half_size;
    let mut ground = entity(s, "arena");
    ground.cubes.push(CubePrimitive {
        pose: pose_at(v3(0.0, 0.0, -0.005)),
        size: v3(2.0 * half, 2.0 * half, 0.01),
        color: Some(GROUND),
    });
    let mut obstacles = entity(s, "obstacles");
    obstacles.cylinders = s
        .obstacles
        .iter()
        .map(|o| CylinderPrimitive {
            pose: pose_at(v3(o.pos[0], o.pos[1], OBSTACLE_HEIGHT / 2.0)),
            size: v3(2.0 * o.radius, 2.0 * o.radius, OBSTACLE_HEIGHT),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(OBSTACLE),
        })
        .collect();
    let size = s.live().len();
    let target = Vector2::new(s.target[0], s.target[1]);
    let mut slots = entity(s, "pattern");
    slots.metadata.push(KeyValuePair {
        key: "formation_size".into(),
        value: size.to_string(),
    });
    slots.cubes = world::formation::pattern(size, target, Shape::of(&cfg.formation))
        .iter()
        .map(|p| CubePrimitive {
            pose: pose_at(v3(p.x, p.y, SLOT_MARKER / 4.0)),
            size: v3(SLOT_MARKER, SLOT_MARKER, SLOT_MARKER / 2.0),
            color: Some(SLOT),
        })
        .collect();
    // One entity per live follower (`follower-<k>`): a follower that dies leaves the scene
    // (a deletion of its id every tick it is dead) and a grey marker (`fallen-<k>`) stays
    // where it fell.
    let mut entities = vec![ground, obstacles, slots];
    let mut deletions = Vec::new();
    for (id, p) in s.pos.iter().enumerate() {
        let alive = s.alive.get(id).copied().unwrap_or(false);
        let mut e = entity(
            s,
            &format!("{}-{id}", if alive { "follower" } else { "fallen" }),
        );
        e.spheres.push(SpherePrimitive {
            // Resting on the ground: the centre one radius up.
            pose: pose_at(v3(p[0], p[1], r)),
            size: v3(2.0 * r, 2.0 * r, 2.0 * r),
            color: Some(if alive { LIVE_FOLLOWER } else { DEAD_FOLLOWER }),
        });
        e.texts.push(TextPrimitive {
            pose: pose_at(v3(p[0], p[1], 2.0 * r + 0.1)),
            billboard: true,
            font_size: 0.15,
            scale_invariant: false,
            color: Some(LABEL),
            text: id.to_string(),
        });
        let gone = if alive { "fallen" } else { "follower" };
        deletions.push(SceneEntityDeletion {
            timestamp: timestamp(s.stamp_ns),
            r#type: foxglove::messages::scene_entity_deletion::Type::MatchingId as i32,
            id: format!("{gone}-{id}"),
        });
        entities.push(e);
    }
    SceneUpdate {
        deletions,
        entities,
    }
}

/// The leader's camera frame in the world: above the arena's centre, looking down (z of
/// the camera along -z of the world: half a turn about x).
pub fn camera_transform(s: &Snapshot) -> FrameTransforms {
    FrameTransforms {
        transforms: vec![FrameTransform {
            timestamp: timestamp(s.stamp_ns),
            parent_frame_id: WORLD_FRAME.into(),
            child_frame_id: CAMERA_FRAME.into(),
            translation: v3(0.0, 0.0, CAMERA_ALTITUDE),
            rotation: Some(Quaternion {
                x: 1.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            }),
        }],
    }
}

/// Every follower's position on the ground plane (dead ones where they died).
pub fn poses(s: &Snapshot) -> PosesInFrame {
    PosesInFrame {
        timestamp: timestamp(s.stamp_ns),
        frame_id: WORLD_FRAME.into(),
        poses: s
            .pos
            .iter()
            .filter_map(|p| pose_at(v3(p[0], p[1], 0.0)))
            .collect(),
    }
}

/// The state message: positions, velocities, who lives, and the formation error and reward
/// computed from them as the world does.
pub fn world_state(cfg: &SwarmConfig, s: &Snapshot) -> SbcWorldState {
    let live = s.live();
    let at = |p: &[f64; 2]| Vector2::new(p[0], p[1]);
    let live_pos: Vec<Vector2<f64>> = live.iter().map(|&i| at(&s.pos[i])).collect();
    let live_vel: Vec<Vector2<f64>> = live.iter().map(|&i| at(&s.vel[i])).collect();
    let target = at(&s.target);
    SbcWorldState {
        stamp_ns: s.stamp_ns,
        tick: s.tick,
        formation_size: live.len() as u32,
        formation_error: world::formation::formation_error(
            &live_pos,
            target,
            Shape::of(&cfg.formation),
        ),
        reward: world::reward::rewards(cfg, &live_pos, &live_vel, &s.obstacles, target)
            .iter()
            .map(|r| r.total())
            .sum(),
        target_x: s.target[0],
        target_y: s.target[1],
        alive: s.alive.clone(),
        x: s.pos.iter().map(|p| p[0]).collect(),
        y: s.pos.iter().map(|p| p[1]).collect(),
        vx: s.vel.iter().map(|v| v[0]).collect(),
        vy: s.vel.iter().map(|v| v[1]).collect(),
    }
}

/// One follower's answer.
pub fn follower_action(a: &FollowerAction) -> SbcFollowerAction {
    SbcFollowerAction {
        stamp_ns: a.stamp_ns,
        tick: a.tick,
        id: a.id,
        accel_x: a.accel[0],
        accel_y: a.accel[1],
        mode: a.mode,
        mode_names: ActionMode(a.mode).names().join(","),
        safety_correction: a.safety_correction,
    }
}

/// A gray image of the leader's camera.
pub fn raw_image(stamp_ns: u64, width: u32, pixels: &[u8]) -> RawImage {
    RawImage {
        timestamp: timestamp(stamp_ns),
        frame_id: CAMERA_FRAME.into(),
        width,
        height: width,
        encoding: "mono8".into(),
        step: width,
        data: foxglove::bytes::Bytes::copy_from_slice(pixels),
    }
}

/// The run's channels in one context, each message counted by topic. Logging goes to every
/// sink of the context: the MCAP writer, and the live server if there is one.
pub struct Channels {
    ctx: Arc<Context>,
    cfg: SwarmConfig,
    scene: Channel<SceneUpdate>,
    poses: Channel<PosesInFrame>,
    tf: Channel<FrameTransforms>,
    state: Channel<SbcWorldState>,
    actions: Channel<SbcFollowerAction>,
    leader_image: Channel<RawImage>,
    follower_images: BTreeMap<u32, Channel<RawImage>>,
    log: Channel<Log>,
    counts: BTreeMap<String, (&'static str, u64)>,
}

impl Channels {
    /// Every fixed channel in `ctx` (a follower's image channel comes with its first image).
    pub fn new(ctx: &Arc<Context>, cfg: &SwarmConfig) -> Self {
        Self {
            ctx: Arc::clone(ctx),
            cfg: cfg.clone(),
            scene: ctx.channel_builder(TOPIC_SCENE).build(),
            poses: ctx.channel_builder(TOPIC_POSES).build(),
            tf: ctx.channel_builder(TOPIC_TF).build(),
            state: ctx.channel_builder(TOPIC_STATE).build(),
            actions: ctx.channel_builder(TOPIC_ACTIONS).build(),
            leader_image: ctx.channel_builder(TOPIC_LEADER_IMAGE).build(),
            follower_images: BTreeMap::new(),
            log: ctx.channel_builder(TOPIC_LOG).build(),
            counts: BTreeMap::new(),
        }
    }

    fn count(&mut self, topic: &str, schema: &'static str) {
        self.counts
            .entry(topic.to_string())
            .or_insert((schema, 0))
            .1 += 1;
    }

    /// Scene, poses, the camera's transform and state of one tick, logged at `log_time` (ns since the epoch).
    pub fn tick(&mut self, s: &Snapshot, log_time: u64) {
        let at = PartialMetadata::with_log_time(log_time);
        self.scene.log_with_meta(&scene_update(&self.cfg, s), at);
        self.poses.log_with_meta(&poses(s), at);
        self.tf.log_with_meta(&camera_transform(s), at);
        self.state.log_with_meta(&world_state(&self.cfg, s), at);
        self.count(TOPIC_SCENE, "foxglove.SceneUpdate");
        self.count(TOPIC_POSES, "foxglove.PosesInFrame");
        self.count(TOPIC_TF, "foxglove.FrameTransforms");
        self.count(TOPIC_STATE, SCHEMA_STATE);
    }

    /// One follower's answer.
    pub fn action(&mut self, a: &FollowerAction, log_time: u64) {
        self.actions.log_with_meta(
            &follower_action(a),
            PartialMetadata::with_log_time(log_time),
        );
        self.count(TOPIC_ACTIONS, SCHEMA_ACTION);
    }

    /// One validated image, on the leader's topic or its follower's.
    pub fn image(&mut self, f: &ImageFrame, log_time: u64) {
        let msg = raw_image(f.stamp_ns, f.width, f.image());
        let at = PartialMetadata::with_log_time(log_time);
        let topic = match f.link_side() {
            LinkSide::Leader => {
                self.leader_image.log_with_meta(&msg, at);
                TOPIC_LEADER_IMAGE.to_string()
            }
            LinkSide::Follower { id } => {
                let topic = follower_image_topic(id);
                let ctx = &self.ctx;
                self.follower_images
                    .entry(id)
                    .or_insert_with(|| ctx.channel_builder(topic.clone()).build())
                    .log_with_meta(&msg, at);
                topic
            }
        };
        self.count(&topic, "foxglove.RawImage");
    }

    /// One log line (or entry of continued lines).
    pub fn log(&mut self, e: &logs::LogEntry, log_time: u64) {
        self.log
            .log_with_meta(&e.message(), PartialMetadata::with_log_time(log_time));
        self.count(TOPIC_LOG, "foxglove.Log");
    }

    /// Messages per topic so far: (topic, schema, messages), by topic.
    pub fn counts(&self) -> Vec<(String, &'static str, u64)> {
        self.counts
            .iter()
            .map(|(t, (s, n))| (t.clone(), *s, *n))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn the_scene_has_one_sphere_per_follower_and_the_pattern_of_the_live_ones() {
        let cfg = SwarmConfig::default_config();
        let sc = world::Scenario::generate(&cfg, 1, 4).unwrap();
        let mut sim = world::Sim::new(&cfg, sc);
        sim.kill(2);
        let state = world::lockstep::wire_state(&sim, 0);
        let s = Snapshot::of_state(&state);
        let scene = scene_update(&cfg, &s);
        let by_id = |id: &str| scene.entities.iter().find(|e| e.id == id).unwrap();
        let live = scene
            .entities
            .iter()
            .filter(|e| e.id.starts_with("follower-"));
        assert_eq!(live.count(), 3);
        assert_eq!(by_id("fallen-2").spheres[0].color, Some(DEAD_FOLLOWER));
        assert!(scene.deletions.iter().any(|d| d.id == "follower-2"));
        assert_eq!(by_id("pattern").cubes.len(), 3);
        assert_eq!(by_id("obstacles").cylinders.len(), cfg.scenario.n_obstacles);
        // Protobuf on the wire: it decodes back as itself.
        let bytes = scene.encode_to_vec();
        assert_eq!(SceneUpdate::decode(bytes.as_slice()).unwrap(), scene);
        let st = world_state(&cfg, &s);
        assert_eq!((st.formation_size, st.alive.len()), (3, 4));
        assert!((st.formation_error - sim.formation_error()).abs() < 1e-12);
        let reward: f64 = sim.rewards().iter().map(|r| r.total()).sum();
        assert!((st.reward - reward).abs() < 1e-9);
    }

    #[test]
    fn timestamps_split_nanoseconds() {
        let t = timestamp(1_700_000_000_123_456_789).unwrap();
        assert_eq!((t.sec(), t.nsec()), (1_700_000_000, 123_456_789));
    }
}
