//! The swarm configuration: `config/default.toml` as typed structs, every default the paper
//! leaves open in one file. A configuration is built in layers over those defaults
//! ([`layers`]: files, then `--set key=value`), so a file holds only what it changes.
//! Unknown keys are errors (a typo must not silently fall back to a default), and every
//! error names the key and the layer its value came from ([`SwarmConfig::validate`] names
//! the key; [`layers`] adds where it was set).

pub mod layers;

use crate::limits::{MAX_FOLLOWERS, MAX_OBSTACLES};
pub use layers::{ConfigArgs, LayeredConfig, Layers, Origin};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A configuration that cannot be used; the message names the key and where it was set.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    /// The file is not valid TOML (the message names the line).
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    /// A key the configuration does not have (`known`: the keys beside it).
    #[error("config key `{key}`{}: unknown key; known here: {known}", .origin.note())]
    UnknownKey {
        key: String,
        origin: Origin,
        known: String,
    },
    /// A value of the wrong type (or a table where a value belongs, or the reverse).
    #[error("config key `{key}`{}: {message}", .origin.note())]
    BadValue {
        key: String,
        origin: Origin,
        message: String,
    },
    /// A `--set` argument that is not `key=value`.
    #[error("--set {arg}: {message}")]
    BadSet { arg: String, message: String },
    /// A value is out of its range. `origin`: where it was set (when it was layered);
    /// `related`: the other layered keys the message names, with theirs.
    #[error("config key `{key}`{}: {message}{}", origin_note(.origin), related_note(.related))]
    Invalid {
        key: &'static str,
        message: String,
        origin: Option<Origin>,
        related: Vec<(String, Origin)>,
    },
}

fn origin_note(origin: &Option<Origin>) -> String {
    origin.as_ref().map_or(String::new(), Origin::note)
}

fn related_note(related: &[(String, Origin)]) -> String {
    related
        .iter()
        .map(|(key, origin)| format!("; {key} is from {origin}"))
        .collect()
}

/// Arena and the leader's view of it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArenaConfig {
    /// The arena is `[-half_size, half_size]^2` metres; the leader's 64x64 image covers it.
    pub half_size: f64,
}

/// The seeded scenario generator.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Followers start uniformly in `[-start_half_size, start_half_size]^2`.
    pub start_half_size: f64,
    /// Minimum distance between two start positions.
    pub min_start_separation: f64,
    /// Static obstacles per scenario.
    pub n_obstacles: usize,
    /// Obstacle radius in metres.
    pub obstacle_radius: f64,
    /// Obstacle centres are drawn in `[-obstacle_half_size, obstacle_half_size]^2`.
    pub obstacle_half_size: f64,
    /// Minimum free gap between an obstacle's edge and the start box, the target pattern
    /// and every other obstacle.
    pub obstacle_clearance: f64,
    /// The target is drawn from these points.
    pub targets: Vec<[f64; 2]>,
    /// Where the obstacles go.
    pub layout: Layout,
    /// The `wall` layout's geometry.
    pub wall: WallConfig,
}

/// How the scenario generator places the obstacles.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Uniformly, clear of the start box and the pattern: off the followers' paths.
    #[default]
    Scattered,
    /// In a row across the line from the start box to the target, too tight to pass
    /// between, shifted sideways so one way round is shorter: a follower that sees only
    /// its surroundings cannot tell which.
    Wall,
}

impl Layout {
    /// The layout called `name` (as in the config file).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "scattered" => Some(Self::Scattered),
            "wall" => Some(Self::Wall),
            _ => None,
        }
    }

    /// The name used in the config file and in CSVs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Scattered => "scattered",
            Self::Wall => "wall",
        }
    }
}

/// Geometry of the `wall` layout.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WallConfig {
    /// Followers start in `[-start_half_size, start_half_size]^2` (smaller than the
    /// scattered layout's box, to leave room for the wall before the pattern).
    pub start_half_size: f64,
    /// Distance from the arena centre to the wall's centre line, along the line to the
    /// target.
    pub distance: f64,
    /// Free gap between neighbouring obstacles (less than a follower's diameter).
    pub gap: f64,
    /// The wall's centre is shifted sideways by a uniform amount in `[-max_shift, max_shift]`.
    pub max_shift: f64,
}

/// Integration order of the point-mass physics.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Integration {
    /// Original MPE: damp, add force, clip speed, then move with the NEW velocity.
    Original,
    /// PettingZoo >= v3 / MPE2: move with the OLD velocity, then damp, add force, clip.
    PettingzooV3,
}

/// MPE-style physics constants.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PhysicsConfig {
    /// Time step in seconds.
    pub dt: f64,
    /// Velocity damping per step.
    pub damping: f64,
    /// Contact force gain.
    pub contact_force: f64,
    /// Softness of the contact (softplus width), metres.
    pub contact_margin: f64,
    /// Follower mass in kg.
    pub mass: f64,
    /// Follower radius in metres.
    pub agent_radius: f64,
    /// Speed clip in m/s.
    pub max_speed: f64,
    /// Norm clip of the commanded acceleration in m/s^2 (MPE's action sensitivity).
    pub max_accel: f64,
    /// Integration order.
    pub integration: Integration,
}

/// The desired pattern and the success test.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FormationConfig {
    /// Radius of the regular polygon around the target.
    pub radius: f64,
    /// Success when the Hausdorff error is at most this, in metres.
    pub success_error: f64,
    /// Least distance between two slots, metres: beyond what one ring of `radius` holds,
    /// the pattern becomes concentric rings (`world::formation`). At least what the safety
    /// layer keeps between two followers (`2 * physics.agent_radius + safety.margin`).
    pub min_slot_spacing: f64,
}

/// Weights of the per-agent reward terms (used by the MAPPO training).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of `-hausdorff_error`.
    pub formation: f64,
    /// Weight of `-distance(agent, its slot)`.
    pub navigation: f64,
    /// Weight of the obstacle-proximity penalty.
    pub avoidance: f64,
    /// Distance from an obstacle's edge below which the proximity penalty grows.
    pub avoidance_margin: f64,
    /// Weight of the closing-speed penalty: speed toward an obstacle (per `max_speed`) times
    /// its proximity, so the step that turns away is rewarded at once.
    pub approach: f64,
    /// Penalty per contact (agent-agent or agent-obstacle) per step.
    pub collision: f64,
    /// Bonus per agent per step while the swarm is in formation (Hausdorff error at most
    /// `formation.success_error`): the precision the success test asks for.
    pub formed_bonus: f64,
    /// Weight of the speed penalty (per `max_speed`) while an agent is within
    /// `formation.success_error` of its slot: a formed follower should hold still.
    pub hover: f64,
}

/// Episode and lockstep timing.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockstepConfig {
    /// Episode cap in ticks.
    pub max_ticks: u64,
    /// The world waits this long for the actions of a tick before counting a miss (and
    /// re-publishing the state as a heartbeat).
    pub action_deadline_ms: u64,
    /// A follower that misses this many deadlines in a row is declared dead.
    pub missed_deadlines_to_dead: u32,
    /// How long the world waits for every follower's first action.
    pub startup_timeout_ms: u64,
    /// Leader and followers exit with an error when no state arrives for this long.
    pub world_timeout_ms: u64,
    /// Ticks per second to pace the world at; 0 runs as fast as the followers answer.
    pub pace_hz: f64,
    /// A follower that returns (a restarted process for a dead id) takes off at rest in the
    /// start box at least this far from every live follower (metres; the nearest such spot
    /// to its own start).
    pub return_clearance: f64,
}

/// The followers' local sensing.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Neighbours and obstacles within this distance are observed directly.
    pub observation_radius: f64,
}

/// The leader's broadcast and the followers' use of it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BroadcastConfig {
    /// Scheme name: `semantic` (the PPO-trained codec) or `raw` (1 bit per pixel).
    pub scheme: String,
    /// Directory of the semantic codec: `encoder.safetensors/.json` for the leader,
    /// `decoder-<k>.safetensors/.json` for the followers (follower i uses decoder i mod K).
    pub codec: String,
    /// The leader broadcasts every this many ticks.
    pub every_ticks: u64,
    /// A follower falls back to local sensing when its newest frame is older than
    /// `stale_ticks` ticks AND arrived more than `stale_ms` ago: the tick rule matters when
    /// the world is paced, the wall-clock rule when it runs faster than the leader renders.
    pub stale_ticks: u64,
    /// See `stale_ticks`.
    pub stale_ms: u64,
    /// A follower's obstacle belief is settled after this many decoded frames in a row
    /// left it unchanged (see `follower::sensor::DecodeGate`).
    pub settle_frames: u32,
    /// Metres a believed obstacle may move between frames and still count as unchanged.
    pub settle_distance: f64,
    /// Once settled, a follower decodes one frame in this many ticks (1: every frame).
    pub settled_decode_every: u64,
    /// Seed of the leader's ground texture.
    pub texture_seed: u64,
    /// The digital schemes' chains (`digital`, `digital-list`).
    pub digital: DigitalConfig,
}

/// The conventional digital baseline's chain (`digital`: the semantic image through a WebP
/// bitstream) and the obstacle list's (`digital-list`): CRC + 5G NR LDPC + QAM, `phy`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DigitalConfig {
    /// The source coder of `digital`: "bpg" (the paper's), "webp", or "auto": BPG in a build
    /// with the `bpg` feature, WebP otherwise (`leader::digital::configured_source`).
    pub source: String,
    /// QAM order of `digital`: 4 or 16.
    pub qam: u32,
    /// LDPC code rate of `digital`: "1/3" or "2/3".
    pub rate: String,
    /// Channel budget of `digital`: "equal-bandwidth" (the semantic scheme's 256 channel
    /// uses per frame) or "paper" (one 4608-bit codeword, the paper's code lengths).
    pub budget: String,
    /// QAM order of `digital-list`.
    pub list_qam: u32,
    /// Code rate of `digital-list`.
    pub list_rate: String,
    /// Complex channel uses of a `digital-list` frame.
    pub list_channel_uses: u32,
}

/// The image codec of the `digital` scheme.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum DigitalSource {
    /// BPG: HEVC intra (x265) in BPG's container, the paper's codec (cargo feature `bpg`).
    Bpg,
    /// Lossy WebP (VP8 intra), pure Rust.
    Webp,
}

impl DigitalSource {
    /// The source `broadcast.digital.source` names; `None` for "auto" (the build's choice).
    pub fn configured(d: &DigitalConfig) -> Option<Self> {
        Self::from_name(&d.source)
    }

    /// Both, the paper's first.
    pub const ALL: [DigitalSource; 2] = [DigitalSource::Bpg, DigitalSource::Webp];

    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DigitalSource::Bpg => "bpg",
            DigitalSource::Webp => "webp",
        }
    }

    /// The source of `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// What it is called in tables and figures.
    pub fn label(self) -> &'static str {
        match self {
            DigitalSource::Bpg => "BPG",
            DigitalSource::Webp => "WebP",
        }
    }
}

/// The code rates the digital chains know.
pub const DIGITAL_RATES: [&str; 2] = ["1/3", "2/3"];
/// The budgets the digital chain knows.
pub const DIGITAL_BUDGETS: [&str; 2] = ["equal-bandwidth", "paper"];

/// Channel model.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ChannelKind {
    /// Additive white Gaussian noise.
    Awgn,
    /// Rayleigh block fading (one h ~ CN(0,1) per frame), equalised with known h, plus AWGN.
    Rayleigh,
}

/// Each follower's receive channel.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ChannelConfig {
    /// AWGN or Rayleigh.
    pub kind: ChannelKind,
    /// SNR per complex symbol in dB (signal power 1).
    pub snr_db: f64,
    /// Base seed; follower `k` draws its noise from `seed + k`.
    pub seed: u64,
}

/// Obstacle extraction from the reconstructed image.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExtractionConfig {
    /// How a follower finds obstacles in its reconstruction: `detector` (the YOLOv5-style
    /// network in `detector`) or `components` (threshold + connected components).
    pub method: String,
    /// Weights of the detector: `<stem>.safetensors` + `<stem>.json`.
    pub detector: String,
    /// Pixels darker than this are obstacle pixels.
    pub threshold: f32,
    /// Connected components smaller than this many pixels are noise.
    pub min_component_pixels: usize,
    /// A broadcast obstacle within this distance of a locally seen one is the same obstacle.
    pub fusion_distance: f64,
}

/// The classical formation + obstacle-avoidance controller (the non-learned baseline).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// `classical` (the non-learned baseline), `policy` (the learned formation policy) or
    /// `masia` (the MASIA (MAPPO port) baseline: followers that exchange messages).
    pub kind: String,
    /// Weights of the learned policy: `<stem>.safetensors` + `<stem>.json`.
    pub policy: String,
    /// Weights of the MASIA policy (`swarm train policy --method masia`), the same way.
    pub masia_policy: String,
    /// A MASIA policy trained on same-tick messages (a two-phase tick) waits at most this
    /// long (ms) for the live peers' messages of the tick before it acts without the
    /// missing ones; below `lockstep.action_deadline_ms`.
    pub masia_peer_wait_ms: u64,
    /// Obstacles the learned policy is given: `broadcast` (SemanticBC-DecAF: global
    /// estimates fused with local sensing) or `local` (DecAF: local sensing only).
    pub obstacle_source: String,
    /// Desired speed towards the slot per metre of distance (1/s), capped at `cruise_speed`.
    pub kp: f64,
    /// Fraction of the velocity error corrected per tick, in (0, 1] (1 = deadbeat).
    pub velocity_gain: f64,
    /// Cruise speed towards a far slot, m/s.
    pub cruise_speed: f64,
    /// Obstacles repel within this distance of their edge, metres.
    pub obstacle_influence: f64,
    /// Obstacle repulsion gain.
    pub obstacle_gain: f64,
    /// Neighbours repel within this centre distance, metres.
    pub separation: f64,
    /// Neighbour repulsion gain.
    pub separation_gain: f64,
}

/// Which safety layer the followers apply to every action before publishing it.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum SafetyKind {
    /// No layer: the controller's action is published as it is.
    None,
    /// The reciprocal discrete-time barrier on the next velocity (`follower::safety`).
    #[default]
    Barrier,
}

/// The follower's safety layer (`follower::safety`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// `barrier` or `none`.
    pub kind: SafetyKind,
    /// Kept free beyond touching: followers' centres stay `2 * agent_radius + margin`
    /// apart, and `margin` from an obstacle's edge (m).
    pub margin: f64,
    /// Share of the braking the pair (or the follower, for an obstacle) could do that the
    /// barrier counts on, in (0, 1]: the rest is left for the other constraints.
    pub brake_share: f64,
    /// Sideways velocity (m/s) added to the objective, to the right of a neighbour the
    /// command heads straight into: breaks the symmetric stalls of reciprocal avoidance.
    pub sidestep: f64,
}

/// The launcher's demo run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LaunchConfig {
    /// Tick at which the launcher SIGKILLs one follower; 0 disables the kill.
    pub kill_at_tick: u64,
    /// Scenario seed of the demo.
    pub seed: u64,
    /// Restart a follower's process when it ends before the episode does (killed, crashed,
    /// declared dead); the world lets it fly its id again (`swarm run --restart-dead`).
    pub restart_dead: bool,
    /// How long after the exit the restart comes (ms).
    pub restart_delay_ms: u64,
}

/// What the recorder takes and where it serves it (`launch::recorder`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RecordingConfig {
    /// Serve the run live over the Foxglove WebSocket protocol (`swarm run --live`).
    pub live: bool,
    /// Where the live server listens, `host:port`.
    pub live_address: String,
    /// The followers that publish their reconstructions for the recording
    /// (`--record-follower K`); each costs a 4 kB image per decoded frame on the bus.
    pub follower_images: Vec<usize>,
    /// The recorder finishes its chunk and flushes `run.mcap` this often (ms): what a
    /// SIGKILL can lose.
    pub flush_ms: u64,
}

/// The whole configuration.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SwarmConfig {
    pub arena: ArenaConfig,
    pub scenario: ScenarioConfig,
    pub physics: PhysicsConfig,
    pub formation: FormationConfig,
    pub reward: RewardConfig,
    pub lockstep: LockstepConfig,
    pub sensor: SensorConfig,
    pub broadcast: BroadcastConfig,
    pub channel: ChannelConfig,
    pub extraction: ExtractionConfig,
    pub controller: ControllerConfig,
    pub safety: SafetyConfig,
    pub launch: LaunchConfig,
    pub recording: RecordingConfig,
}

/// The shipped defaults, compiled in so tests and tools need no file.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");

fn invalid(key: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        message: message.into(),
        origin: None,
        related: Vec::new(),
    }
}

fn positive(key: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be a finite number > 0, got {v}"),
        ))
    }
}

/// A start box half size: positive and inside the arena.
fn start_box(key: &'static str, half_size: f64, arena_half_size: f64) -> Result<(), ConfigError> {
    positive(key, half_size)?;
    if half_size >= arena_half_size {
        return Err(invalid(key, "the start box must lie inside the arena"));
    }
    Ok(())
}

fn non_negative(key: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be a finite number >= 0, got {v}"),
        ))
    }
}

impl SwarmConfig {
    /// The shipped defaults.
    pub fn default_config() -> Self {
        Layers::new()
            .finish()
            .expect("the shipped config/default.toml is valid (tested)")
            .config()
            .clone()
    }

    /// TOML text merged over the defaults, validated; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let mut layers = Layers::new();
        layers.text(text, Origin::File(origin.into()))?;
        Ok(layers.finish()?.config().clone())
    }

    /// A file merged over the defaults, validated.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Ok(LayeredConfig::load(&[path.to_path_buf()], &[])?
            .config()
            .clone())
    }

    /// Checks every range; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let a = &self.arena;
        positive("arena.half_size", a.half_size)?;
        let s = &self.scenario;
        start_box("scenario.start_half_size", s.start_half_size, a.half_size)?;
        non_negative("scenario.min_start_separation", s.min_start_separation)?;
        if s.n_obstacles > MAX_OBSTACLES {
            return Err(invalid(
                "scenario.n_obstacles",
                format!(
                    "at most {MAX_OBSTACLES} (the wire limit), got {}",
                    s.n_obstacles
                ),
            ));
        }
        positive("scenario.obstacle_radius", s.obstacle_radius)?;
        positive("scenario.obstacle_half_size", s.obstacle_half_size)?;
        if s.obstacle_half_size + s.obstacle_radius > a.half_size {
            return Err(invalid(
                "scenario.obstacle_half_size",
                "obstacles must fit inside the arena (half size + radius <= arena.half_size)",
            ));
        }
        non_negative("scenario.obstacle_clearance", s.obstacle_clearance)?;
        let w = &s.wall;
        start_box(
            "scenario.wall.start_half_size",
            w.start_half_size,
            a.half_size,
        )?;
        positive("scenario.wall.distance", w.distance)?;
        non_negative("scenario.wall.gap", w.gap)?;
        non_negative("scenario.wall.max_shift", w.max_shift)?;
        if s.targets.is_empty() {
            return Err(invalid(
                "scenario.targets",
                "needs at least one target point",
            ));
        }
        for t in &s.targets {
            let r = t[0].abs().max(t[1].abs()) + self.formation.radius;
            if !(t[0].is_finite() && t[1].is_finite()) || r >= a.half_size {
                return Err(invalid(
                    "scenario.targets",
                    format!("target {t:?} with its pattern must lie inside the arena"),
                ));
            }
        }
        let p = &self.physics;
        positive("physics.dt", p.dt)?;
        if !(0.0..1.0).contains(&p.damping) {
            return Err(invalid(
                "physics.damping",
                format!("must be in [0, 1), got {}", p.damping),
            ));
        }
        non_negative("physics.contact_force", p.contact_force)?;
        positive("physics.contact_margin", p.contact_margin)?;
        positive("physics.mass", p.mass)?;
        positive("physics.agent_radius", p.agent_radius)?;
        positive("physics.max_speed", p.max_speed)?;
        positive("physics.max_accel", p.max_accel)?;
        let f = &self.formation;
        positive("formation.radius", f.radius)?;
        positive("formation.success_error", f.success_error)?;
        let held_apart = 2.0 * p.agent_radius + self.safety.margin;
        if !(f.min_slot_spacing.is_finite() && f.min_slot_spacing >= held_apart) {
            return Err(invalid(
                "formation.min_slot_spacing",
                format!(
                    "must be at least 2 * physics.agent_radius + safety.margin = {held_apart}, got {}",
                    f.min_slot_spacing
                ),
            ));
        }
        let r = &self.reward;
        for (k, v) in [
            ("reward.formation", r.formation),
            ("reward.navigation", r.navigation),
            ("reward.avoidance", r.avoidance),
            ("reward.avoidance_margin", r.avoidance_margin),
            ("reward.approach", r.approach),
            ("reward.collision", r.collision),
            ("reward.formed_bonus", r.formed_bonus),
            ("reward.hover", r.hover),
        ] {
            non_negative(k, v)?;
        }
        let l = &self.lockstep;
        if l.max_ticks == 0 {
            return Err(invalid("lockstep.max_ticks", "must be >= 1"));
        }
        if l.action_deadline_ms == 0 {
            return Err(invalid("lockstep.action_deadline_ms", "must be >= 1"));
        }
        if l.missed_deadlines_to_dead == 0 {
            return Err(invalid("lockstep.missed_deadlines_to_dead", "must be >= 1"));
        }
        if l.world_timeout_ms <= l.action_deadline_ms {
            return Err(invalid(
                "lockstep.world_timeout_ms",
                "must exceed lockstep.action_deadline_ms (the world re-publishes once per deadline)",
            ));
        }
        non_negative("lockstep.pace_hz", l.pace_hz)?;
        positive("lockstep.return_clearance", l.return_clearance)?;
        if l.pace_hz > 0.0 && 1000.0 / l.pace_hz >= l.world_timeout_ms as f64 {
            return Err(invalid(
                "lockstep.pace_hz",
                "a paced tick must be shorter than lockstep.world_timeout_ms",
            ));
        }
        positive("sensor.observation_radius", self.sensor.observation_radius)?;
        let b = &self.broadcast;
        if crate::SchemeId::from_name(&b.scheme).is_none() {
            return Err(invalid(
                "broadcast.scheme",
                format!(
                    "unknown scheme {:?} (known: semantic, raw, digital, digital-list)",
                    b.scheme
                ),
            ));
        }
        if b.scheme == "semantic" && b.codec.is_empty() {
            return Err(invalid(
                "broadcast.codec",
                "the semantic scheme needs the codec's model directory",
            ));
        }
        if b.every_ticks == 0 {
            return Err(invalid("broadcast.every_ticks", "must be >= 1"));
        }
        if b.stale_ticks < b.every_ticks {
            return Err(invalid(
                "broadcast.stale_ticks",
                "must be >= broadcast.every_ticks, or every frame would be stale",
            ));
        }
        if b.settle_frames == 0 {
            return Err(invalid("broadcast.settle_frames", "must be >= 1"));
        }
        if !(b.settle_distance.is_finite() && b.settle_distance >= 0.0) {
            return Err(invalid(
                "broadcast.settle_distance",
                format!(
                    "must be a finite distance >= 0 m, got {}",
                    b.settle_distance
                ),
            ));
        }
        if b.settled_decode_every == 0 {
            return Err(invalid(
                "broadcast.settled_decode_every",
                "must be >= 1 (1 decodes every frame)",
            ));
        }
        if b.stale_ms == 0 {
            return Err(invalid("broadcast.stale_ms", "must be >= 1"));
        }
        let d = &b.digital;
        for (key, qam) in [
            ("broadcast.digital.qam", d.qam),
            ("broadcast.digital.list_qam", d.list_qam),
        ] {
            if qam != 4 && qam != 16 {
                return Err(invalid(key, format!("QAM order {qam}: known 4 and 16")));
            }
        }
        for (key, rate) in [
            ("broadcast.digital.rate", &d.rate),
            ("broadcast.digital.list_rate", &d.list_rate),
        ] {
            if !DIGITAL_RATES.contains(&rate.as_str()) {
                return Err(invalid(
                    key,
                    format!("code rate {rate:?}: known {DIGITAL_RATES:?}"),
                ));
            }
        }
        if d.source != "auto" && DigitalSource::from_name(&d.source).is_none() {
            return Err(invalid(
                "broadcast.digital.source",
                format!(
                    "source coder {:?}: known \"auto\", \"bpg\", \"webp\"",
                    d.source
                ),
            ));
        }
        if !DIGITAL_BUDGETS.contains(&d.budget.as_str()) {
            return Err(invalid(
                "broadcast.digital.budget",
                format!("budget {:?}: known {DIGITAL_BUDGETS:?}", d.budget),
            ));
        }
        if d.list_channel_uses == 0 || d.list_channel_uses > u32::from(u16::MAX) {
            return Err(invalid(
                "broadcast.digital.list_channel_uses",
                format!("must be 1..=65535, got {}", d.list_channel_uses),
            ));
        }
        if !self.channel.snr_db.is_finite() {
            return Err(invalid("channel.snr_db", "must be finite"));
        }
        let e = &self.extraction;
        if e.method != "detector" && e.method != "components" {
            return Err(invalid(
                "extraction.method",
                format!(
                    "unknown method {:?} (known: detector, components)",
                    e.method
                ),
            ));
        }
        if e.method == "detector" && e.detector.is_empty() {
            return Err(invalid(
                "extraction.detector",
                "the detector method needs a weight file stem",
            ));
        }
        if !(e.threshold > 0.0 && e.threshold < 1.0) {
            return Err(invalid(
                "extraction.threshold",
                format!("must be in (0, 1), got {}", e.threshold),
            ));
        }
        if e.min_component_pixels == 0 {
            return Err(invalid("extraction.min_component_pixels", "must be >= 1"));
        }
        non_negative("extraction.fusion_distance", e.fusion_distance)?;
        let c = &self.controller;
        if !["classical", "policy", "masia"].contains(&c.kind.as_str()) {
            return Err(invalid(
                "controller.kind",
                format!(
                    "unknown controller {:?} (known: classical, policy, masia)",
                    c.kind
                ),
            ));
        }
        let deadline = self.lockstep.action_deadline_ms;
        if c.masia_peer_wait_ms == 0 || c.masia_peer_wait_ms >= deadline {
            return Err(invalid(
                "controller.masia_peer_wait_ms",
                format!(
                    "must be in 1..{deadline} (below lockstep.action_deadline_ms), got {}",
                    c.masia_peer_wait_ms
                ),
            ));
        }
        if c.kind == "masia" && c.masia_policy.is_empty() {
            return Err(invalid(
                "controller.masia_policy",
                "a masia controller needs a weight file stem",
            ));
        }
        if c.kind == "policy" && c.policy.is_empty() {
            return Err(invalid(
                "controller.policy",
                "a policy controller needs a weight file stem",
            ));
        }
        if c.obstacle_source != "broadcast" && c.obstacle_source != "local" {
            return Err(invalid(
                "controller.obstacle_source",
                format!(
                    "unknown source {:?} (known: broadcast, local)",
                    c.obstacle_source
                ),
            ));
        }
        for (k, v) in [
            ("controller.kp", c.kp),
            ("controller.cruise_speed", c.cruise_speed),
            ("controller.obstacle_influence", c.obstacle_influence),
            ("controller.separation", c.separation),
        ] {
            positive(k, v)?;
        }
        if !(c.velocity_gain > 0.0 && c.velocity_gain <= 1.0) {
            return Err(invalid(
                "controller.velocity_gain",
                format!("must be in (0, 1], got {}", c.velocity_gain),
            ));
        }
        non_negative("controller.obstacle_gain", c.obstacle_gain)?;
        non_negative("controller.separation_gain", c.separation_gain)?;
        let sf = &self.safety;
        non_negative("safety.margin", sf.margin)?;
        if !(sf.brake_share > 0.0 && sf.brake_share <= 1.0) {
            return Err(invalid(
                "safety.brake_share",
                format!("must be in (0, 1], got {}", sf.brake_share),
            ));
        }
        non_negative("safety.sidestep", sf.sidestep)?;
        let r = &self.recording;
        if r.live_address.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "recording.live_address",
                format!(
                    "must be an IP address and port such as 127.0.0.1:8765, got {:?}",
                    r.live_address
                ),
            ));
        }
        if let Some(k) = r.follower_images.iter().find(|&&k| k >= MAX_FOLLOWERS) {
            return Err(invalid(
                "recording.follower_images",
                format!("follower {k} is beyond the wire limit of {MAX_FOLLOWERS}"),
            ));
        }
        if r.flush_ms < 10 {
            return Err(invalid("recording.flush_ms", "must be >= 10"));
        }
        Ok(())
    }

    /// Checks a follower count against the config and the wire limit.
    pub fn check_followers(&self, n: usize) -> Result<(), ConfigError> {
        if n == 0 || n > MAX_FOLLOWERS {
            return Err(invalid(
                "followers",
                format!("must be in 1..={MAX_FOLLOWERS}, got {n}"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_raw_classical_config_changes_three_keys_and_equals_the_old_full_file() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let path = root.join("config/raw-classical.toml");
        let c = LayeredConfig::load(std::slice::from_ref(&path), &[]).unwrap();
        let changed: Vec<&str> = c.changed().map(|(k, _)| k).collect();
        assert_eq!(
            changed,
            ["broadcast.scheme", "controller.kind", "extraction.method"]
        );
        assert!(c.changed().all(|(_, o)| *o == Origin::File(path.clone())));
        assert_eq!(c.broadcast.scheme, "raw");
        // The file as it was before layering, every key spelled out (a fixture).
        let old = root.join("ipc-types/tests/fixtures/raw-classical.full.toml");
        let old: SwarmConfig = toml::from_str(&std::fs::read_to_string(old).unwrap()).unwrap();
        assert_eq!(*c, old);
    }

    #[test]
    fn the_shipped_default_file_is_the_built_in_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/default.toml");
        let c = LayeredConfig::load(&[path], &[]).unwrap();
        assert_eq!(*c, SwarmConfig::default_config());
    }

    #[test]
    fn shipped_defaults_are_valid() {
        let c = SwarmConfig::default_config();
        assert_eq!(c.arena.half_size, 4.0);
        assert_eq!(c.physics.dt, 0.1);
        assert_eq!(c.scenario.n_obstacles, 6);
    }

    fn with(edit: impl Fn(&mut toml::Table)) -> Result<SwarmConfig, ConfigError> {
        let mut t: toml::Table = toml::from_str(DEFAULT_TOML).unwrap();
        edit(&mut t);
        SwarmConfig::from_toml_str(&toml::to_string(&t).unwrap(), "test")
    }

    fn set(t: &mut toml::Table, section: &str, key: &str, v: toml::Value) {
        t.get_mut(section)
            .unwrap()
            .as_table_mut()
            .unwrap()
            .insert(key.into(), v);
    }

    #[test]
    fn bad_values_name_their_key() {
        let cases: Vec<(&str, &str, toml::Value, &str)> = vec![
            ("physics", "dt", toml::Value::Float(-0.1), "physics.dt"),
            (
                "physics",
                "damping",
                toml::Value::Float(1.5),
                "physics.damping",
            ),
            (
                "scenario",
                "n_obstacles",
                toml::Value::Integer(99),
                "scenario.n_obstacles",
            ),
            (
                "broadcast",
                "scheme",
                toml::Value::String("jpeg".into()),
                "broadcast.scheme",
            ),
            (
                "broadcast",
                "settled_decode_every",
                toml::Value::Integer(0),
                "broadcast.settled_decode_every",
            ),
            (
                "broadcast",
                "settle_distance",
                toml::Value::Float(f64::NAN),
                "broadcast.settle_distance",
            ),
            (
                "broadcast",
                "settle_frames",
                toml::Value::Integer(0),
                "broadcast.settle_frames",
            ),
            (
                "lockstep",
                "world_timeout_ms",
                toml::Value::Integer(1),
                "lockstep.world_timeout_ms",
            ),
            (
                "extraction",
                "threshold",
                toml::Value::Float(2.0),
                "extraction.threshold",
            ),
            (
                "controller",
                "kind",
                toml::Value::String("magic".into()),
                "controller.kind",
            ),
        ];
        for (section, key, v, name) in cases {
            let err = with(|t| set(t, section, key, v.clone())).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(name), "{msg} should name {name}");
        }
    }

    #[test]
    fn unknown_keys_are_errors_and_missing_keys_take_the_default() {
        let err = with(|t| set(t, "physics", "dtt", toml::Value::Float(0.1))).unwrap_err();
        assert!(err.to_string().contains("physics.dtt"), "{err}");
        let c = with(|t| {
            t.get_mut("physics")
                .unwrap()
                .as_table_mut()
                .unwrap()
                .remove("dt");
        })
        .unwrap();
        assert_eq!(c, SwarmConfig::default_config());
        let err = with(|t| {
            set(
                t,
                "physics",
                "integration",
                toml::Value::String("euler".into()),
            )
        })
        .unwrap_err();
        assert!(
            err.to_string().contains("physics.integration") && err.to_string().contains("euler"),
            "{err}"
        );
    }

    #[test]
    fn the_issue_35_partial_files_load() {
        // Refused before layering: "missing field `damping`", then "missing field `arena`".
        let c = SwarmConfig::from_toml_str("[physics]\ndt = 0.05\n", "partial.toml").unwrap();
        assert_eq!(c.physics.dt, 0.05);
        let e = SwarmConfig::from_toml_str("[physics]\ndt = -1.0\n", "partial.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`physics.dt` (in partial.toml)") && e.contains("> 0"),
            "{e}"
        );
    }

    #[test]
    fn missing_file_is_a_clear_error() {
        let err = SwarmConfig::load(Path::new("/nonexistent/x.toml")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/x.toml"));
    }
}
