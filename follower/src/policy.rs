//! The learned formation policy (the actor of MAPPO), as in CI-HRL's lower level: a
//! formation-and-navigation part, an obstacle-avoidance part and an output part.
//!
//! Shapes (B = batch, H = [`HIDDEN`]):
//! - formation part: `x[:, FORMATION_RANGE]` (B, 44) -> Linear -> tanh -> Linear -> tanh -> (B, H)
//! - obstacle part: `[x[:, 0..2], x[:, OBSTACLE_RANGE]]` (B, 26), vectors turned into the
//!   follower's heading frame mirrored so the nearest obstacle is on the left
//!   ([`ObstacleFrame`]) -> same shape -> (B, H) -> Linear (`obstacle.out`) -> correction
//!   (B, 2), turned back to the world frame, times the nearest obstacle's proximity
//!   `clamp(1 - gap / GAP_CLIP, 0, 1)`; in training stage (a) it is held at zero
//! - output part: formation features (B, H) -> Linear -> tanh -> Linear -> (B, 2), norm
//!   clipped to 1 (the physics' action range), plus the obstacle correction = mean (B, 2)
//!
//! Why the obstacle part adds to the output instead of feeding the output part's tanh: after
//! stage (a) the formation part drives that tanh into saturation (full thrust toward the slot),
//! so an obstacle input entering it had no gradient and no effect; measured with N = 4, 100
//! episodes, stages 20/15/25: contacts in 13-16% of episodes with the concatenation whether
//! the obstacle part was switched on or off. Why the proximity gate: without it the
//! correction acts on every sample, so the far larger formation signal of the samples far
//! from any obstacle trains the obstacle part as a second formation controller, and the few
//! samples near an obstacle barely move it.
//! - `log_std` (2): state-independent log standard deviation of the Gaussian.
//!
//! The action is the Gaussian's sample (training) or mean (deployed) times `accel_scale`
//! (m/s^2). Weights are a safetensors file with a JSON manifest beside it.

use crate::observation::{
    FORMATION_RANGE, GAP_CLIP, MAX_OBSTACLES, OBSTACLE_FEATURES, OBSTACLE_RANGE, OBS_DIM,
};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, Init, Linear, VarBuilder, VarMap};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Hidden width of every part.
pub const HIDDEN: usize = 64;
/// Inputs of the obstacle part: own velocity plus the obstacle block.
pub const OBSTACLE_INPUTS: usize = 2 + (OBSTACLE_RANGE.end - OBSTACLE_RANGE.start);
/// The actor's forward pass as this build computes it, recorded in every manifest: weights
/// of another version have the same tensor names and shapes but mean something else (the
/// fourth session's world-frame, unclipped actor flies straight into obstacles here).
pub const ACTOR_VERSION: &str =
    "heading-frame-obstacle-part, unit-norm-steering, routed-slot-features";
/// Initial log standard deviation of the action.
pub const INITIAL_LOG_STD: f64 = -0.5;

/// A policy file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The manifest is missing or unreadable.
    #[error("policy manifest {path}: {detail}")]
    Manifest { path: String, detail: String },
    /// The manifest describes another network.
    #[error("policy {path} was built for {what}; this build expects {expected}")]
    Incompatible {
        path: String,
        what: String,
        expected: String,
    },
    /// The weights are missing, corrupt or of the wrong shape.
    #[error("policy weights {path}: {detail}")]
    Weights { path: String, detail: String },
    /// A tensor operation failed.
    #[error("policy forward: {0}")]
    Candle(#[from] candle_core::Error),
    /// The network produced NaN or infinity.
    #[error("policy produced a non-finite action")]
    NonFinite,
}

/// What the manifest beside the weights says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyManifest {
    /// `hybrid` or `teacher-<N>`.
    pub kind: String,
    /// Observation length the network reads.
    pub obs_dim: usize,
    /// Hidden width.
    pub hidden: usize,
    /// Acceleration per unit of network output, m/s^2.
    pub accel_scale: f64,
    /// [`ACTOR_VERSION`] of the build that trained it (empty in files from before it
    /// existed, which this build refuses).
    #[serde(default)]
    pub actor: String,
    /// The training configuration (free-form, recorded for reproduction).
    pub training: serde_json::Value,
    /// Final metrics (free-form).
    pub metrics: serde_json::Value,
}

struct Part {
    l1: Linear,
    l2: Linear,
}

/// The obstacle part: features, then the acceleration correction it adds to the output.
struct ObstaclePart {
    features: Part,
    out: Linear,
}

impl Part {
    fn new(vb: VarBuilder, inputs: usize) -> candle_core::Result<Self> {
        Ok(Self {
            l1: linear(inputs, HIDDEN, vb.pp("l1"))?,
            l2: linear(HIDDEN, HIDDEN, vb.pp("l2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        nn::ops::tanh(&self.l2.forward(&nn::ops::tanh(&self.l1.forward(x)?)?)?)
    }
}

/// Rows of `v` (B, 2) scaled down to norm 1 where longer: the physics clips the action's
/// norm at `accel_scale` anyway, so a longer mean only hides the obstacle correction added to
/// it. Measured before this clip (teacher 6, 200 episodes): at every contact the formation
/// part's mean had norm 1.8-2.4 pointing at the obstacle, so a sideways correction of 0.7
/// turned the executed action by less than 20 degrees.
pub(crate) fn clip_unit_norm(v: &Tensor) -> candle_core::Result<Tensor> {
    let norm = (v.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    v.broadcast_div(&norm.maximum(1.0)?)
}

/// Weight (per metre of slot offset) of the slot direction in the obstacle part's heading:
/// it only matters at rest, where the velocity has no direction; at full speed it tilts the
/// frame by at most 6 degrees.
const HEADING_SLOT_WEIGHT: f64 = 0.05;

/// The frame the obstacle part sees and acts in, per row: x along the follower's heading
/// (its velocity, or its slot direction at rest), y mirrored so the nearest obstacle lies on
/// the left (y >= 0; dead ahead counts as left).
///
/// Why: in the world frame, a dead-on approach is symmetric: swerving left and right are
/// equally good, so the policy gradient on the Gaussian's *mean* cancels there and the
/// deployed (deterministic) policy ran straight in: every contact measured in the fourth
/// session was within a few degrees of dead-on, while the stochastic policy avoided by its
/// noise. In this frame a dead-on approach is the limit of "obstacle slightly to the left",
/// so the learnt swerve has one sign (to the right) and no cancellation; it is also
/// rotation-equivariant, so one situation learnt at one heading serves every heading.
struct ObstacleFrame {
    /// Heading unit vector (B, 1) each.
    cos: Tensor,
    sin: Tensor,
    /// +1 or -1 (B, 1): the mirror of y.
    mirror: Tensor,
}

impl ObstacleFrame {
    fn new(x: &Tensor) -> candle_core::Result<Self> {
        let col = |i: usize| x.narrow(1, i, 1);
        // Own velocity (columns 0, 1) and slot offset (4, 5): see `observation`'s layout.
        let hx = (col(0)? + (col(4)? * HEADING_SLOT_WEIGHT)?)?;
        let hy = (col(1)? + (col(5)? * HEADING_SLOT_WEIGHT)?)?;
        let norm = ((hx.sqr()? + hy.sqr()?)? + 1e-8)?.sqrt()?;
        let (cos, sin) = (hx.div(&norm)?, hy.div(&norm)?);
        let (ox, oy) = (col(OBSTACLE_RANGE.start)?, col(OBSTACLE_RANGE.start + 1)?);
        let lateral = ((oy * &cos)? - (ox * &sin)?)?;
        let mirror = ((lateral.ge(0.0)?.to_dtype(x.dtype())? * 2.0)? - 1.0)?;
        Ok(Self { cos, sin, mirror })
    }

    /// World-frame vectors (x, y) (B, k) each -> this frame.
    fn world_to_frame(&self, x: &Tensor, y: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let along = (x.broadcast_mul(&self.cos)? + y.broadcast_mul(&self.sin)?)?;
        let across = (y.broadcast_mul(&self.cos)? - x.broadcast_mul(&self.sin)?)?;
        Ok((along, across.broadcast_mul(&self.mirror)?))
    }

    /// The obstacle part's input (B, OBSTACLE_INPUTS): own velocity, then per obstacle its
    /// offset in this frame, its gap and its mask.
    fn input(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let b = x.dim(0)?;
        let (vx, vy) = self.world_to_frame(&x.narrow(1, 0, 1)?, &x.narrow(1, 1, 1)?)?;
        let block = x
            .narrow(1, OBSTACLE_RANGE.start, MAX_OBSTACLES * OBSTACLE_FEATURES)?
            .reshape((b, MAX_OBSTACLES, OBSTACLE_FEATURES))?;
        let feature = |i: usize| block.narrow(2, i, 1)?.squeeze(2);
        let (ox, oy) = self.world_to_frame(&feature(0)?, &feature(1)?)?;
        let obstacles = Tensor::stack(&[ox, oy, feature(2)?, feature(3)?], 2)?
            .reshape((b, MAX_OBSTACLES * OBSTACLE_FEATURES))?;
        Tensor::cat(&[vx, vy, obstacles], 1)
    }

    /// A vector (B, 2) in this frame -> the world frame.
    fn to_world(&self, v: &Tensor) -> candle_core::Result<Tensor> {
        let along = v.narrow(1, 0, 1)?;
        let across = v.narrow(1, 1, 1)?.broadcast_mul(&self.mirror)?;
        let x = (along.broadcast_mul(&self.cos)? - across.broadcast_mul(&self.sin)?)?;
        let y = (along.broadcast_mul(&self.sin)? + across.broadcast_mul(&self.cos)?)?;
        Tensor::cat(&[x, y], 1)
    }
}

/// The actor.
pub struct FormationPolicy {
    formation: Part,
    obstacle: ObstaclePart,
    head: Linear,
    mean: Linear,
    /// Log standard deviation (2).
    pub log_std: Tensor,
    /// Acceleration per unit of output.
    pub accel_scale: f64,
}

/// Variable-name prefixes of the three parts, for stage-wise training.
pub mod parts {
    /// Formation-and-navigation part.
    pub const FORMATION: &str = "formation.";
    /// Obstacle-avoidance part.
    pub const OBSTACLE: &str = "obstacle.";
    /// Output part (including `log_std`).
    pub const OUTPUT: &[&str] = &["head.", "mean.", "log_std"];
}

impl FormationPolicy {
    /// Builds the network from `vb` (parameters named `formation.l1`, ..., `log_std`).
    pub fn new(vb: VarBuilder, accel_scale: f64) -> candle_core::Result<Self> {
        Ok(Self {
            formation: Part::new(
                vb.pp("formation"),
                FORMATION_RANGE.end - FORMATION_RANGE.start,
            )?,
            obstacle: ObstaclePart {
                features: Part::new(vb.pp("obstacle"), OBSTACLE_INPUTS)?,
                out: linear(HIDDEN, 2, vb.pp("obstacle").pp("out"))?,
            },
            head: linear(HIDDEN, HIDDEN, vb.pp("head"))?,
            mean: linear(HIDDEN, 2, vb.pp("mean"))?,
            log_std: vb.get_with_hints(2, "log_std", Init::Const(INITIAL_LOG_STD))?,
            accel_scale,
        })
    }

    /// Mean action (B, 2) for observations `x` (B, OBS_DIM). With `obstacles_on == false`
    /// the obstacle part's output is zero (training stage a).
    pub fn forward(&self, x: &Tensor, obstacles_on: bool) -> candle_core::Result<Tensor> {
        let f_in = x.narrow(
            1,
            FORMATION_RANGE.start,
            FORMATION_RANGE.end - FORMATION_RANGE.start,
        )?;
        let h_f = self.formation.forward(&f_in)?;
        let steer = clip_unit_norm(
            &self
                .mean
                .forward(&nn::ops::tanh(&self.head.forward(&h_f)?)?)?,
        )?;
        if !obstacles_on {
            return Ok(steer);
        }
        let correction = self.obstacle_correction(x)?;
        // Proximity of the nearest obstacle (the first slot of the block): 1 at its edge,
        // 0 from `GAP_CLIP` on or when there is none.
        let gap = x.narrow(1, OBSTACLE_RANGE.start + 2, 1)?;
        let mask = x.narrow(1, OBSTACLE_RANGE.start + 3, 1)?;
        let gate = ((1.0 - (gap / GAP_CLIP)?)?.clamp(0.0, 1.0)? * mask)?;
        steer + correction.broadcast_mul(&gate)?
    }

    /// The obstacle part's correction (B, 2, world frame, before the gate).
    fn obstacle_correction(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let frame = ObstacleFrame::new(x)?;
        let h_o = self.obstacle.features.forward(&frame.input(x)?)?;
        frame.to_world(&self.obstacle.out.forward(&h_o)?)
    }

    /// The deployed action (the mean) for one observation, in m/s^2.
    pub fn act(&self, obs: &[f32; OBS_DIM]) -> Result<Vector2<f64>, PolicyError> {
        let x = Tensor::from_slice(obs.as_slice(), (1, OBS_DIM), &Device::Cpu)?;
        let m: Vec<f32> = self.forward(&x, true)?.flatten_all()?.to_vec1()?;
        let a = Vector2::new(m[0] as f64, m[1] as f64) * self.accel_scale;
        if a.iter().all(|v| v.is_finite()) {
            Ok(a)
        } else {
            Err(PolicyError::NonFinite)
        }
    }
}

/// Paths of a policy: `<stem>.safetensors` and `<stem>.json`.
pub fn policy_paths(stem: &Path) -> (PathBuf, PathBuf) {
    (
        stem.with_extension("safetensors"),
        stem.with_extension("json"),
    )
}

/// Writes weights and manifest.
pub fn save(varmap: &VarMap, manifest: &PolicyManifest, stem: &Path) -> Result<(), PolicyError> {
    let (w, m) = policy_paths(stem);
    if let Some(dir) = stem.parent() {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::Weights {
            path: dir.display().to_string(),
            detail: e.to_string(),
        })?;
    }
    varmap.save(&w).map_err(|e| PolicyError::Weights {
        path: w.display().to_string(),
        detail: e.to_string(),
    })?;
    let text = serde_json::to_string_pretty(manifest).map_err(|e| PolicyError::Manifest {
        path: m.display().to_string(),
        detail: e.to_string(),
    })?;
    std::fs::write(&m, text).map_err(|e| PolicyError::Manifest {
        path: m.display().to_string(),
        detail: e.to_string(),
    })
}

/// Loads a policy saved by [`save`], checking the manifest against this build.
pub fn load(stem: &Path) -> Result<(FormationPolicy, PolicyManifest, VarMap), PolicyError> {
    let (w, m) = policy_paths(stem);
    let manifest = read_manifest(&m)?;
    if manifest.actor != ACTOR_VERSION {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("actor {:?}", manifest.actor),
            expected: format!("actor {ACTOR_VERSION:?} (retrain with `swarm train policy`)"),
        });
    }
    if manifest.obs_dim != OBS_DIM || manifest.hidden != HIDDEN {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("obs_dim {} hidden {}", manifest.obs_dim, manifest.hidden),
            expected: format!("obs_dim {OBS_DIM} hidden {HIDDEN}"),
        });
    }
    check_accel_scale(&manifest, &m)?;
    let mut varmap = VarMap::new();
    let policy = FormationPolicy::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        manifest.accel_scale,
    )?;
    varmap.load(&w).map_err(|e| PolicyError::Weights {
        path: w.display().to_string(),
        detail: e.to_string(),
    })?;
    Ok((policy, manifest, varmap))
}

/// Reads and parses a policy manifest.
pub(crate) fn read_manifest(m: &Path) -> Result<PolicyManifest, PolicyError> {
    let text = std::fs::read_to_string(m).map_err(|e| PolicyError::Manifest {
        path: m.display().to_string(),
        detail: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| PolicyError::Manifest {
        path: m.display().to_string(),
        detail: e.to_string(),
    })
}

/// A manifest's action scale must be a finite positive number.
pub(crate) fn check_accel_scale(manifest: &PolicyManifest, m: &Path) -> Result<(), PolicyError> {
    if manifest.accel_scale.is_finite() && manifest.accel_scale > 0.0 {
        Ok(())
    } else {
        Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("accel_scale {}", manifest.accel_scale),
            expected: "a finite accel_scale > 0".into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest() -> PolicyManifest {
        PolicyManifest {
            kind: "test".into(),
            obs_dim: OBS_DIM,
            hidden: HIDDEN,
            accel_scale: 5.0,
            actor: ACTOR_VERSION.into(),
            training: serde_json::json!({}),
            metrics: serde_json::json!({}),
        }
    }

    #[test]
    fn shapes_obstacle_switch_and_round_trip() {
        let vm = VarMap::new();
        let p = FormationPolicy::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 5.0)
            .unwrap();
        let x = Tensor::randn(0f32, 1.0, (7, OBS_DIM), &Device::Cpu).unwrap();
        let with = p.forward(&x, true).unwrap();
        assert_eq!(with.dims(), &[7, 2]);
        // The formation part's steering never leaves the physics' action range.
        let big = (Tensor::randn(0f32, 1.0, (64, OBS_DIM), &Device::Cpu).unwrap() * 30.0).unwrap();
        for row in p.forward(&big, false).unwrap().to_vec2::<f32>().unwrap() {
            assert!(row[0].hypot(row[1]) <= 1.0 + 1e-5, "{row:?}");
        }
        // Only the obstacle block changes: the output moves only when the part is on.
        let mut obs = [0.1f32; OBS_DIM];
        let a0 = p.act(&obs).unwrap();
        obs[OBSTACLE_RANGE.start] = 3.0;
        assert_ne!(p.act(&obs).unwrap(), a0);
        let xa = Tensor::from_slice(&obs, (1, OBS_DIM), &Device::Cpu).unwrap();
        let mut obs2 = obs;
        obs2[OBSTACLE_RANGE.start] = -3.0;
        let xb = Tensor::from_slice(&obs2, (1, OBS_DIM), &Device::Cpu).unwrap();
        let off = |x: &Tensor| {
            p.forward(x, false)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(off(&xa), off(&xb));

        let dir = std::env::temp_dir().join(format!("policy-test-{}", std::process::id()));
        let stem = dir.join("p");
        save(&vm, &manifest(), &stem).unwrap();
        let (q, m, _) = load(&stem).unwrap();
        assert_eq!(m, manifest());
        assert_eq!(q.act(&obs).unwrap(), p.act(&obs).unwrap());
    }

    #[test]
    fn obstacle_correction_acts_only_near_an_obstacle() {
        let vm = VarMap::new();
        let p = FormationPolicy::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 5.0)
            .unwrap();
        let mean = |obs: &[f32; OBS_DIM], on: bool| {
            let x = Tensor::from_slice(obs.as_slice(), (1, OBS_DIM), &Device::Cpu).unwrap();
            p.forward(&x, on).unwrap().to_vec2::<f32>().unwrap()[0].clone()
        };
        let mut obs = [0.2f32; OBS_DIM];
        let o = OBSTACLE_RANGE.start;
        // Nearest obstacle 1 m or more from its edge: the same action as with the part off.
        obs[o..o + 4].copy_from_slice(&[1.0, 0.8, GAP_CLIP as f32, 1.0]);
        assert_eq!(mean(&obs, true), mean(&obs, false));
        // No obstacle at all (mask 0): likewise.
        obs[o..o + 4].copy_from_slice(&[0.0, 0.0, 0.0, 0.0]);
        assert_eq!(mean(&obs, true), mean(&obs, false));
        // 0.2 m from the edge: the correction is on.
        obs[o..o + 4].copy_from_slice(&[0.3, 0.3, 0.2, 1.0]);
        assert_ne!(mean(&obs, true), mean(&obs, false));
        // The correction is what the part adds, scaled by the proximity.
        let x = Tensor::from_slice(obs.as_slice(), (1, OBS_DIM), &Device::Cpu).unwrap();
        let c = p.obstacle_correction(&x).unwrap().to_vec2::<f32>().unwrap()[0].clone();
        let gate = 1.0 - 0.2 / GAP_CLIP as f32;
        let (on, off) = (mean(&obs, true), mean(&obs, false));
        for k in 0..2 {
            assert!(
                (on[k] - off[k] - gate * c[k]).abs() < 1e-5,
                "{on:?} {off:?} {c:?}"
            );
        }
    }

    #[test]
    fn obstacle_correction_turns_with_the_scene_and_picks_one_side_dead_on() {
        let vm = VarMap::new();
        let p = FormationPolicy::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 5.0)
            .unwrap();
        let o = OBSTACLE_RANGE.start;
        let correction = |obs: &[f32; OBS_DIM]| {
            let x = Tensor::from_slice(obs.as_slice(), (1, OBS_DIM), &Device::Cpu).unwrap();
            let c = p.obstacle_correction(&x).unwrap().to_vec2::<f32>().unwrap()[0].clone();
            Vector2::new(c[0] as f64, c[1] as f64)
        };
        // Heading +x at 0.8 m/s toward the slot, obstacles ahead at lateral offset `lat` and
        // behind to the right; every vector turned by `angle`.
        let scene = |lat: f32, angle: f32| {
            let (c, s) = (angle.cos(), angle.sin());
            let turn = |v: &mut [f32]| {
                let (x, y) = (v[0], v[1]);
                v[0] = c * x - s * y;
                v[1] = s * x + c * y;
            };
            let mut obs = [0f32; OBS_DIM];
            obs[0..2].copy_from_slice(&[0.8, 0.0]);
            obs[2..4].copy_from_slice(&[0.5, 0.1]);
            obs[4..6].copy_from_slice(&[2.0, 0.0]);
            obs[o..o + 4].copy_from_slice(&[0.6, lat, 0.35, 1.0]);
            obs[o + 4..o + 8].copy_from_slice(&[-0.5, -1.0, 0.87, 1.0]);
            for at in [0, 2, 4, o, o + 4] {
                turn(&mut obs[at..at + 2]);
            }
            obs
        };
        let base = correction(&scene(0.2, 0.0));
        assert!(
            base.norm() > 1e-3,
            "the untrained part still corrects: {base}"
        );
        for angle in [0.7f32, 2.0, -2.9] {
            let r = nalgebra::Rotation2::new(angle as f64);
            let turned = correction(&scene(0.2, angle));
            assert!(
                (turned - r * base).norm() < 1e-4,
                "{turned} vs {}",
                r * base
            );
        }
        // Mirrored scenes (obstacle to the right, the other obstacle on the left) get the
        // mirrored correction.
        let mut mirrored = scene(-0.2, 0.0);
        mirrored[o + 5] = 1.0;
        let m = correction(&mirrored);
        assert!(
            (m - Vector2::new(base.x, -base.y)).norm() < 1e-4,
            "{m} vs {base}"
        );
        // Dead ahead is the limit from the left, not the average of both sides (which would
        // cancel to no swerve at all).
        let dead_on = correction(&scene(0.0, 0.0));
        let from_left = correction(&scene(1e-4, 0.0));
        assert!(
            (dead_on - from_left).norm() < 1e-3,
            "{dead_on} vs {from_left}"
        );
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let dir = std::env::temp_dir().join(format!("policy-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let stem = dir.join("p");
        assert!(matches!(load(&stem), Err(PolicyError::Manifest { .. })));
        let (w, m) = policy_paths(&stem);
        let mut bad = manifest();
        bad.obs_dim = 10;
        std::fs::write(&m, serde_json::to_string(&bad).unwrap()).unwrap();
        assert!(matches!(load(&stem), Err(PolicyError::Incompatible { .. })));
        // A manifest from an older actor (no `actor` field) is refused, naming the version.
        let mut old = serde_json::to_value(manifest()).unwrap();
        old.as_object_mut().unwrap().remove("actor");
        std::fs::write(&m, old.to_string()).unwrap();
        let err = load(&stem).err().unwrap();
        assert!(err.to_string().contains(ACTOR_VERSION), "{err}");
        std::fs::write(&m, serde_json::to_string(&manifest()).unwrap()).unwrap();
        std::fs::write(&w, b"not a safetensors file").unwrap();
        let err = load(&stem).err().unwrap();
        assert!(matches!(err, PolicyError::Weights { .. }), "{err}");
    }
}
