//! The learned formation policy (the actor of MAPPO), as in CI-HRL's lower level: a
//! formation-and-navigation part, an obstacle-avoidance part and an output part.
//!
//! Shapes (B = batch, H = [`HIDDEN`]):
//! - formation part: `x[:, FORMATION_RANGE]` (B, 44) -> Linear -> tanh -> Linear -> tanh -> (B, H)
//! - obstacle part: `[x[:, 0..2], x[:, OBSTACLE_RANGE]]` (B, 26) -> same shape -> (B, H)
//!   -> Linear (`obstacle.out`) -> correction (B, 2), times the nearest obstacle's proximity
//!   `clamp(1 - gap / GAP_CLIP, 0, 1)`; in training stage (a) it is held at zero
//! - output part: formation features (B, H) -> Linear -> tanh -> Linear -> (B, 2), plus the
//!   obstacle correction = mean (B, 2)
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

use crate::observation::{FORMATION_RANGE, GAP_CLIP, OBSTACLE_RANGE, OBS_DIM};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, Init, Linear, VarBuilder, VarMap};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Hidden width of every part.
pub const HIDDEN: usize = 64;
/// Inputs of the obstacle part: own velocity plus the obstacle block.
pub const OBSTACLE_INPUTS: usize = 2 + (OBSTACLE_RANGE.end - OBSTACLE_RANGE.start);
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
        let steer = self
            .mean
            .forward(&nn::ops::tanh(&self.head.forward(&h_f)?)?)?;
        if !obstacles_on {
            return Ok(steer);
        }
        let o_in = Tensor::cat(
            &[
                &x.narrow(1, 0, 2)?,
                &x.narrow(
                    1,
                    OBSTACLE_RANGE.start,
                    OBSTACLE_RANGE.end - OBSTACLE_RANGE.start,
                )?,
            ],
            1,
        )?;
        let correction = self
            .obstacle
            .out
            .forward(&self.obstacle.features.forward(&o_in)?)?;
        // Proximity of the nearest obstacle (the first slot of the block): 1 at its edge,
        // 0 from `GAP_CLIP` on or when there is none.
        let gap = x.narrow(1, OBSTACLE_RANGE.start + 2, 1)?;
        let mask = x.narrow(1, OBSTACLE_RANGE.start + 3, 1)?;
        let gate = ((1.0 - (gap / GAP_CLIP)?)?.clamp(0.0, 1.0)? * mask)?;
        steer + correction.broadcast_mul(&gate)?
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
    let text = std::fs::read_to_string(&m).map_err(|e| PolicyError::Manifest {
        path: m.display().to_string(),
        detail: e.to_string(),
    })?;
    let manifest: PolicyManifest =
        serde_json::from_str(&text).map_err(|e| PolicyError::Manifest {
            path: m.display().to_string(),
            detail: e.to_string(),
        })?;
    if manifest.obs_dim != OBS_DIM || manifest.hidden != HIDDEN {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("obs_dim {} hidden {}", manifest.obs_dim, manifest.hidden),
            expected: format!("obs_dim {OBS_DIM} hidden {HIDDEN}"),
        });
    }
    if !(manifest.accel_scale.is_finite() && manifest.accel_scale > 0.0) {
        return Err(PolicyError::Incompatible {
            path: m.display().to_string(),
            what: format!("accel_scale {}", manifest.accel_scale),
            expected: "a finite accel_scale > 0".into(),
        });
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest() -> PolicyManifest {
        PolicyManifest {
            kind: "test".into(),
            obs_dim: OBS_DIM,
            hidden: HIDDEN,
            accel_scale: 5.0,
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
        std::fs::write(&m, serde_json::to_string(&manifest()).unwrap()).unwrap();
        std::fs::write(&w, b"not a safetensors file").unwrap();
        let err = load(&stem).err().unwrap();
        assert!(matches!(err, PolicyError::Weights { .. }), "{err}");
    }
}
