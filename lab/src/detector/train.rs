//! `swarm train detector`: the YOLOv5-style obstacle detector (issue 4) on images of seeded
//! scenarios as the followers receive them.
//!
//! Data: each scenario seed gives a scene (the leader's semantic image, noise-free, and the
//! obstacles' boxes from the world's scenario: the circle's bounding square). Train and test
//! seeds, validation seeds and test seeds are disjoint ranges ([`SceneSeeds`]) recorded in
//! the manifest. A training sample is a scene under a
//! condition drawn afresh every epoch (so the channel noise never repeats): the noise-free
//! original with probability `clean_fraction`, otherwise the reconstruction after one
//! channel use (AWGN or Rayleigh, SNR uniform in `[snr_min, snr_max]`), and with probability
//! `sensor_fraction` sensor background noise on top ([`SensorNoise`]). The reconstruction
//! step is a parameter ([`Reconstruct`]; [`scheme_reconstruction`] gives the raw scheme's
//! or the semantic codec's). No geometric augmentation: the generator draws unlimited fresh
//! scenes from the deployment distribution, so flips or mosaics would add nothing it cannot.
//!
//! Validation: every condition of `val_conditions` on the same validation scenes, noise
//! fixed by seed, evaluated after every epoch: precision and recall at the deployment score
//! threshold (IoU 0.5), COCO mAP@0.5 and mAP@0.5:0.95 ([`follower::detector::metrics`]).
//! The validation scenes choose the shipped epoch and the deployment score threshold; the
//! test scenes are never generated here: only `swarm eval detector` and `swarm eval belief`
//! score them, once the choice is made.
//!
//! Optimiser: AdamW (beta1 0.937 = YOLOv5's momentum, weight decay on convolution weights
//! only, as YOLOv5 groups it), linear warm-up, YOLOv5's linear decay to `lrf lr`, gradient
//! norm clipped at 10; YOLOv5's moving average of the weights ([`Ema`]) is what is evaluated
//! and shipped. Every epoch writes a checkpoint (weights, their average, optimiser moments,
//! state); the same command resumes. The best epoch by YOLOv5's fitness (0.1 mAP@0.5 + 0.9
//! mAP@0.5:0.95, averaged over the validation conditions) is shipped as
//! `<out>/<name>.safetensors` + `.json`.

use crate::csv::{append_row, Fixed, Sci};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use follower::channel::Channel;
use follower::detector::loss::{compute_loss, Loss, LossConfig, Target};
use follower::detector::metrics::{coco_map, counts_at, Counts, EvalImage};
use follower::detector::{
    decode, gt_boxes, nms, BBox, DetectParams, Detection, Detector, DetectorConfig,
    DetectorManifest,
};
use follower::scheme::{RawReceiver, ReceiveScheme};
use ipc_types::config::{ChannelKind, Layout};
use ipc_types::{GrayImage, SwarmConfig};
use leader::preprocess::semantic_image;
use leader::render::AerialCamera;
use nalgebra::Vector2;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use world::Scenario;

/// The reconstruction a follower makes of `image` after one channel use of `kind` at
/// `snr_db` dB, with the channel noise drawn from `seed`.
pub type Reconstruct<'a> = dyn FnMut(&GrayImage, ChannelKind, f64, u64) -> Result<GrayImage> + 'a;

/// The raw scheme's round trip: 1 bit per pixel (`< 0.5` is obstacle, as the leader's
/// `RawScheme` packs it), BPSK through the channel, hard decision.
pub fn raw_reconstruction() -> impl FnMut(&GrayImage, ChannelKind, f64, u64) -> Result<GrayImage> {
    |img, kind, snr, seed| {
        let bits: Vec<bool> = img.pixels.iter().map(|v| *v < 0.5).collect();
        let payload = ipc_types::broadcast::pack_bits(&bits);
        let mut ch = Channel::new(kind, snr, seed);
        Ok(RawReceiver.decode_image(&payload, &mut ch)?)
    }
}

/// Sensor background noise on a received image (the paper's Figure 12: "background noise
/// induced by sensor estimation uncertainties"): Gaussian grain of standard deviation
/// `sigma` on every pixel, plus `specks` dark clutter specks (1x1 to 2x2 px, value in [0,
/// 0.4]) at uniform positions; clamped to [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorNoise {
    pub sigma: f64,
    pub specks: usize,
}

impl SensorNoise {
    /// Adds the noise drawn from `rng` to `img`.
    pub fn apply(&self, img: &mut GrayImage, rng: &mut ChaCha8Rng) {
        let side = img.side;
        for _ in 0..self.specks {
            let (c, r) = (rng.random_range(0..side), rng.random_range(0..side));
            let (w, h) = (rng.random_range(1..=2), rng.random_range(1..=2));
            let v = rng.random_range(0.0..0.4) as f32;
            for rr in r..(r + h).min(side) {
                for cc in c..(c + w).min(side) {
                    img.set(cc, rr, v);
                }
            }
        }
        for p in img.pixels.iter_mut() {
            let n: f64 = StandardNormal.sample(rng);
            *p = (*p as f64 + self.sigma * n).clamp(0.0, 1.0) as f32;
        }
    }
}

/// How a test image reaches the detector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    /// `None`: the noise-free semantic image; otherwise one channel use at this SNR (dB).
    pub channel: Option<(ChannelKind, f64)>,
    /// Sensor background noise on top.
    pub sensor: bool,
}

fn kind_name(k: ChannelKind) -> &'static str {
    match k {
        ChannelKind::Awgn => "awgn",
        ChannelKind::Rayleigh => "rayleigh",
    }
}

impl Condition {
    /// The noise-free original.
    pub const CLEAN: Condition = Condition {
        channel: None,
        sensor: false,
    };

    /// Over `kind` at `snr_db`, without sensor noise.
    pub fn channel(kind: ChannelKind, snr_db: f64) -> Self {
        Self {
            channel: Some((kind, snr_db)),
            sensor: false,
        }
    }

    /// `clean`, `awgn-5db`, `rayleigh-m2db` (m for minus), `awgn-2.5db`, with `-sensor`
    /// appended for sensor noise.
    pub fn name(&self) -> String {
        let base = match self.channel {
            None => "clean".to_string(),
            Some((k, s)) => {
                let v = if s < 0.0 {
                    format!("m{}", -s)
                } else {
                    format!("{s}")
                };
                format!("{}-{v}db", kind_name(k))
            }
        };
        if self.sensor {
            format!("{base}-sensor")
        } else {
            base
        }
    }

    /// Inverse of [`Condition::name`].
    pub fn parse(name: &str) -> Result<Self> {
        let (base, sensor) = match name.strip_suffix("-sensor") {
            Some(b) => (b, true),
            None => (name, false),
        };
        if base == "clean" {
            return Ok(Self {
                channel: None,
                sensor,
            });
        }
        let bad = || {
            anyhow::anyhow!(
                "condition {name:?}: expected clean, awgn-<snr>db or rayleigh-<snr>db \
                 (m for minus, e.g. awgn-m2db), optionally with -sensor"
            )
        };
        let (kind, rest) = base.split_once('-').ok_or_else(bad)?;
        let kind = match kind {
            "awgn" => ChannelKind::Awgn,
            "rayleigh" => ChannelKind::Rayleigh,
            _ => return Err(bad()),
        };
        let v = rest.strip_suffix("db").ok_or_else(bad)?;
        let snr: f64 = match v.strip_prefix('m') {
            Some(neg) => -neg.parse::<f64>().map_err(|_| bad())?,
            None => v.parse().map_err(|_| bad())?,
        };
        if !snr.is_finite() {
            return Err(bad());
        }
        Ok(Self {
            channel: Some((kind, snr)),
            sensor,
        })
    }
}

/// A scenario as the leader sees it.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Scenario seed.
    pub seed: u64,
    /// The noise-free semantic image.
    pub image: GrayImage,
    /// Obstacle centres and radii (m).
    pub obstacles: Vec<(Vector2<f64>, f64)>,
    /// Their boxes in pixels.
    pub boxes: Vec<BBox>,
    /// How the obstacles were laid out.
    pub layout: Layout,
}

/// Followers drawn (as markers) in every scene: the swarm's size in the demo.
const SCENE_FOLLOWERS: usize = 8;

/// The scene of scenario `seed` with `n_obstacles` obstacles laid out by `layout`, seen by
/// `cam`.
pub fn scene(
    cfg: &SwarmConfig,
    cam: &AerialCamera,
    seed: u64,
    n_obstacles: usize,
    layout: Layout,
) -> Result<Scene> {
    let sc = Scenario::generate_layout(cfg, seed, SCENE_FOLLOWERS, n_obstacles, layout)?;
    let obstacles: Vec<(Vector2<f64>, f64)> = sc
        .obstacles
        .iter()
        .map(|o| (o.center(), o.radius))
        .collect();
    let (discs, markers) = crate::render::scenario_discs(cfg, &sc);
    let image = semantic_image(&cam.render(&discs, &markers));
    let boxes = gt_boxes(obstacles.iter().copied(), cam.footprint());
    Ok(Scene {
        seed,
        image,
        obstacles,
        boxes,
        layout,
    })
}

/// Scenes of seeds `first .. first + n`; the obstacle count of each drawn from its seed in
/// `[min_obstacles, max_obstacles]`, and with probability `wall_fraction` the `wall` layout
/// (at most the config's obstacle count in the row: longer rows leave the arena).
pub fn scenes(
    cfg: &SwarmConfig,
    first: u64,
    n: usize,
    (min_obstacles, max_obstacles): (usize, usize),
    wall_fraction: f64,
) -> Result<Vec<Scene>> {
    let cam = leader::broadcaster::camera(cfg);
    (0..n as u64)
        .map(|i| {
            let seed = first + i;
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0B57_AC1E);
            let k = rng.random_range(min_obstacles..=max_obstacles.max(min_obstacles));
            if rng.random::<f64>() < wall_fraction {
                scene(
                    cfg,
                    &cam,
                    seed,
                    k.min(cfg.scenario.n_obstacles),
                    Layout::Wall,
                )
            } else {
                scene(cfg, &cam, seed, k, cfg.scenario.layout)
            }
        })
        .collect()
}

/// `scene` under `cond`: the noise drawn from `seed`.
pub fn observe(
    scene: &Scene,
    cond: &Condition,
    recon: &mut Reconstruct,
    noise: &SensorNoise,
    seed: u64,
) -> Result<GrayImage> {
    let mut img = match cond.channel {
        None => scene.image.clone(),
        Some((kind, snr)) => recon(&scene.image, kind, snr, seed)?,
    };
    if cond.sensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5E45_0A15);
        noise.apply(&mut img, &mut rng);
    }
    Ok(img)
}

/// The first scenario seeds of a training run's three disjoint scene sets, each as long as
/// its count (`train_images`, `val_images`; the test set: `swarm eval detector
/// --test-images`). The ranges are 2.5 million seeds apart, far more than any set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneSeeds {
    /// What the network learns from.
    pub train: u64,
    /// What chooses: the shipped epoch (fitness after every epoch) and the deployment score
    /// threshold.
    pub validation: u64,
    /// What scores, after the choice: `swarm eval detector` and `swarm eval belief`. The
    /// training never generates these scenes.
    pub test: u64,
}

/// Every setting of `swarm train detector`; recorded in the manifest.
#[derive(clap::Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorTrainArgs {
    /// Model name: writes `<out>/<name>.safetensors` and `.json`.
    #[arg(long, default_value = "detector")]
    pub name: String,
    /// Epochs.
    #[arg(long, default_value_t = 40)]
    pub epochs: usize,
    /// Training scenes. 8000 (the shipped detector, 38 min on 2 cores with 40 epochs): with
    /// 4000 and the same 40 epochs walls reached mAP@0.5 0.81 / 0.88 / 0.90 at AWGN 0 / 5 /
    /// 10 dB, with 8000 0.90 / 0.97 / 0.98 (docs/experiments/detector.md).
    #[arg(long, default_value_t = 8000)]
    pub train_images: usize,
    /// Validation scenes (each evaluated under every validation condition after every
    /// epoch; they choose the epoch and the score threshold).
    #[arg(long, default_value_t = 300)]
    #[serde(alias = "test_images")]
    pub val_images: usize,
    /// Batch size.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Stop each epoch after this many steps (smoke runs; default: the whole train set).
    #[arg(long)]
    pub steps_per_epoch: Option<usize>,
    /// Peak learning rate (YOLOv5's Adam lr0).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Final learning rate as a fraction of `lr` (YOLOv5's lrf).
    #[arg(long, default_value_t = 0.01)]
    pub lrf: f64,
    /// Decoupled weight decay of convolution weights.
    #[arg(long, default_value_t = 5e-4)]
    pub weight_decay: f64,
    /// Linear warm-up steps.
    #[arg(long, default_value_t = 100)]
    pub warmup_steps: usize,
    /// Decay of the weights' exponential moving average (YOLOv5's ModelEMA, ramped by
    /// `1 - exp(-step / 2000)`); the average is what is evaluated and shipped. 0: no average
    /// (the detectors shipped before it).
    #[arg(long, default_value_t = 0.9999)]
    #[serde(default)]
    pub ema_decay: f64,
    /// Seed of everything (scene seeds, initialisation, conditions, order).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Fewest and most obstacles per scene.
    #[arg(long, default_value_t = 0)]
    pub min_obstacles: usize,
    #[arg(long, default_value_t = 8)]
    pub max_obstacles: usize,
    /// Share of scenes with the obstacles in a wall (a bar in the image that must be split
    /// into its discs; 0 in detectors trained before the layout existed). Half: with a
    /// quarter (the shipped detector before issue 21) walls reached mAP@0.5 0.61-0.67 at AWGN
    /// 0-10 dB, with half 0.70-0.82, scattered scenes within 0.01 (docs/experiments/detector.md).
    #[arg(long, default_value_t = 0.5)]
    #[serde(default)]
    pub wall_fraction: f64,
    /// Share of noise-free originals among training samples.
    #[arg(long, default_value_t = 0.25)]
    pub clean_fraction: f64,
    /// Share of Rayleigh among the transmitted training samples (the rest AWGN).
    #[arg(long, default_value_t = 0.5)]
    pub rayleigh_fraction: f64,
    /// Training SNR range (dB), uniform.
    #[arg(long, default_value_t = -2.0, allow_negative_numbers = true)]
    pub snr_min: f64,
    #[arg(long, default_value_t = 15.0, allow_negative_numbers = true)]
    pub snr_max: f64,
    /// Share of training samples with sensor background noise.
    #[arg(long, default_value_t = 0.2)]
    pub sensor_fraction: f64,
    /// Sensor noise: Gaussian grain (standard deviation) and clutter specks per image.
    #[arg(long, default_value_t = 0.1)]
    pub sensor_sigma: f64,
    #[arg(long, default_value_t = 6)]
    pub sensor_specks: usize,
    /// Validation conditions (see `Condition::parse`).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "clean,awgn-0db,awgn-5db,awgn-10db,rayleigh-5db,clean-sensor,awgn-5db-sensor"
    )]
    #[serde(alias = "test_conditions")]
    pub val_conditions: Vec<String>,
    /// Channel widths at strides 2, 4, 8, 16.
    #[arg(long, value_delimiter = ',', default_value = "16,32,64,128")]
    pub widths: Vec<usize>,
    /// Output strides: 4,8 (the shipped network) or 2,4 (a stride-2 head beside the stem).
    #[arg(long, value_delimiter = ',', default_value = "4,8")]
    #[serde(default = "default_strides")]
    pub strides: Vec<usize>,
    /// Broadcast scheme whose reconstructions are trained on: `raw` or `semantic` (the codec
    /// in `broadcast.codec` of the config).
    #[arg(long, default_value = "raw")]
    pub scheme: String,
    /// Threads for candle and the kernels.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Start afresh even if a checkpoint exists.
    #[arg(long)]
    pub fresh: bool,
    /// Where the shipped weights go.
    #[arg(long, default_value = "models/detector")]
    pub out: PathBuf,
    /// Checkpoints (resume by running the same command again).
    #[arg(long, default_value = "runs/train-detector")]
    pub work: PathBuf,
    /// Per-epoch CSV (`<results>/<name>.csv`).
    #[arg(long, default_value = "results/detector/training")]
    pub results: PathBuf,
}

fn default_strides() -> Vec<usize> {
    vec![4, 8]
}

impl DetectorTrainArgs {
    /// The defaults (as the CLI has them).
    pub fn defaults() -> Self {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Wrap {
            #[command(flatten)]
            a: DetectorTrainArgs,
        }
        Wrap::parse_from(["detector"]).a
    }

    /// The first seeds of the three scene sets.
    pub fn scene_seeds(&self) -> SceneSeeds {
        let base = self
            .seed
            .wrapping_mul(10_000_000)
            .wrapping_add(1_000_000_000);
        SceneSeeds {
            train: base,
            validation: base + 7_500_000,
            test: base + 5_000_000,
        }
    }

    /// The network of these arguments.
    pub fn detector_config(&self) -> Result<DetectorConfig> {
        let w: [usize; 4] = self
            .widths
            .clone()
            .try_into()
            .map_err(|w| anyhow::anyhow!("--widths takes 4 values, got {w:?}"))?;
        let strides: [usize; 2] = self
            .strides
            .clone()
            .try_into()
            .map_err(|s| anyhow::anyhow!("--strides takes 2 values, got {s:?}"))?;
        let c = DetectorConfig {
            widths: w,
            ..DetectorConfig::with_strides(strides)
        };
        c.validate()
            .map_err(|e| anyhow::anyhow!("--widths / --strides: {e}"))?;
        Ok(c)
    }

    fn sensor_noise(&self) -> SensorNoise {
        SensorNoise {
            sigma: self.sensor_sigma,
            specks: self.sensor_specks,
        }
    }

    fn check(&self) -> Result<()> {
        anyhow::ensure!(self.epochs > 0, "--epochs must be >= 1");
        anyhow::ensure!(self.batch > 0, "--batch must be >= 1");
        anyhow::ensure!(self.train_images > 0, "--train-images must be >= 1");
        anyhow::ensure!(self.val_images > 0, "--val-images must be >= 1");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.wall_fraction),
            "--wall-fraction must be in [0, 1], got {}",
            self.wall_fraction
        );
        anyhow::ensure!(
            self.min_obstacles <= self.max_obstacles,
            "--min-obstacles must be <= --max-obstacles"
        );
        for (k, v) in [
            ("--clean-fraction", self.clean_fraction),
            ("--rayleigh-fraction", self.rayleigh_fraction),
            ("--sensor-fraction", self.sensor_fraction),
        ] {
            anyhow::ensure!((0.0..=1.0).contains(&v), "{k} must be in [0, 1], got {v}");
        }
        anyhow::ensure!(
            self.snr_min.is_finite() && self.snr_max.is_finite() && self.snr_min <= self.snr_max,
            "--snr-min must be <= --snr-max (finite)"
        );
        anyhow::ensure!(
            self.lr.is_finite() && self.lr > 0.0,
            "--lr must be a finite number > 0"
        );
        anyhow::ensure!(
            (0.0..1.0).contains(&self.ema_decay),
            "--ema-decay must be in [0, 1), got {}",
            self.ema_decay
        );
        anyhow::ensure!(
            self.sensor_sigma.is_finite() && self.sensor_sigma >= 0.0,
            "--sensor-sigma must be >= 0"
        );
        for c in &self.val_conditions {
            Condition::parse(c).with_context(|| "--val-conditions".to_string())?;
        }
        self.detector_config()?;
        Ok(())
    }

    /// The training condition of sample `i` in `epoch`, and its noise seed.
    fn train_condition(&self, epoch: usize, i: usize) -> (Condition, u64) {
        let seed = self
            .seed
            .wrapping_mul(0x9E37_79B9)
            .wrapping_add((epoch as u64) << 32)
            .wrapping_add(i as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let channel = if rng.random_bool(self.clean_fraction) {
            None
        } else {
            let kind = if rng.random_bool(self.rayleigh_fraction) {
                ChannelKind::Rayleigh
            } else {
                ChannelKind::Awgn
            };
            Some((kind, rng.random_range(self.snr_min..=self.snr_max)))
        };
        let sensor = rng.random_bool(self.sensor_fraction);
        (Condition { channel, sensor }, rng.random())
    }
}

/// AdamW with decoupled weight decay on a subset of the parameters and moments that can be
/// saved (candle-nn's keeps them private).
pub struct AdamW {
    params: Vec<(String, Var, bool)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl AdamW {
    /// Over every learnable parameter of `det` (BatchNorm running statistics excluded);
    /// weight decay on convolution weights only.
    pub fn new(det: &Detector, weight_decay: f64) -> Result<Self> {
        let data = det.varmap.data().lock().expect("var map lock");
        let mut params: Vec<(String, Var, bool)> = data
            .iter()
            .filter(|(k, _)| !k.contains("running_"))
            .map(|(k, v)| (k.clone(), v.clone(), k.ends_with("conv.weight")))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params
            .iter()
            .map(|p| p.1.zeros_like())
            .collect::<candle_core::Result<_>>()?;
        let v = params
            .iter()
            .map(|p| p.1.zeros_like())
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            params,
            m,
            v,
            t: 0,
            beta1: 0.937,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// One update with learning rate `lr`; gradients scaled so their global norm is at
    /// most `max_norm`. Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, max_norm: f64) -> Result<f64> {
        let mut sq = 0f64;
        for (_, var, _) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            bail!("non-finite gradient norm {norm}");
        }
        let scale = if norm > max_norm {
            max_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (k, (_, var, decay)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = (g * scale)?;
            let m = ((&self.m[k] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[k] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            let mut w = var.as_tensor().clone();
            if *decay {
                w = (w * (1.0 - lr * self.weight_decay))?;
            }
            var.set(&(w - (update * lr)?)?)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        Ok(norm)
    }

    /// Writes the moments to `path` (safetensors) .
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (k, (name, _, _)) in self.params.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[k].clone());
            map.insert(format!("v.{name}"), self.v[k].clone());
        }
        candle_core::safetensors::save(&map, path)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Reads moments written by [`AdamW::save`]; `steps` is the step count to resume at.
    pub fn load(&mut self, path: &Path, steps: usize) -> Result<()> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading {}", path.display()))?;
        for (k, (name, var, _)) in self.params.iter().enumerate() {
            let get = |p: &str| -> Result<Tensor> {
                let t = map
                    .get(&format!("{p}.{name}"))
                    .with_context(|| format!("{}: no {p}.{name}", path.display()))?;
                anyhow::ensure!(
                    t.dims() == var.dims(),
                    "{}: {p}.{name} has shape {:?}, expected {:?}",
                    path.display(),
                    t.dims(),
                    var.dims()
                );
                Ok(t.clone())
            };
            self.m[k] = get("m")?;
            self.v[k] = get("v")?;
        }
        self.t = steps;
        Ok(())
    }
}

/// YOLOv5's ModelEMA: a copy of the network whose every tensor (BatchNorm running statistics
/// too) follows the trained one as `a <- d a + (1 - d) w` after each step, with
/// `d = decay (1 - exp(-updates / 2000))` so the early, fast-changing weights are forgotten
/// quickly. The average smooths the step-to-step jitter of the last epochs, which is what
/// sub-pixel box centres are sensitive to.
pub struct Ema {
    /// The averaged network (evaluated and shipped).
    pub det: Detector,
    /// (trained, averaged) tensors, by name.
    pairs: Vec<(Var, Var)>,
    decay: f64,
    updates: usize,
}

impl Ema {
    /// The average of `live` after `updates` steps (0 for a fresh run), starting as a copy of
    /// `avg` (the live network for a fresh run, the saved average when resuming).
    pub fn new(live: &Detector, avg: Detector, decay: f64, updates: usize) -> Result<Self> {
        let pairs = {
            let l = live.varmap.data().lock().expect("var map lock");
            let a = avg.varmap.data().lock().expect("var map lock");
            let mut names: Vec<&String> = l.keys().collect();
            names.sort();
            names
                .into_iter()
                .map(|k| {
                    let av = a
                        .get(k)
                        .with_context(|| format!("the averaged network has no {k}"))?;
                    anyhow::ensure!(
                        av.dims() == l[k].dims(),
                        "averaged {k} has shape {:?}, expected {:?}",
                        av.dims(),
                        l[k].dims()
                    );
                    Ok((l[k].clone(), av.clone()))
                })
                .collect::<Result<Vec<_>>>()?
        };
        Ok(Self {
            det: avg,
            pairs,
            decay,
            updates,
        })
    }

    /// A fresh average: a copy of `live`.
    pub fn copy_of(live: &Detector, decay: f64) -> Result<Self> {
        let ema = Self::new(live, Detector::new(live.config.clone(), 0)?, decay, 0)?;
        for (l, a) in &ema.pairs {
            a.set(l.as_tensor())?;
        }
        Ok(ema)
    }

    /// The decay of the next update.
    pub fn current_decay(&self) -> f64 {
        self.decay * (1.0 - (-((self.updates + 1) as f64) / 2000.0).exp())
    }

    /// One step of the average, after an optimiser step.
    pub fn update(&mut self) -> Result<()> {
        let d = self.current_decay();
        self.updates += 1;
        for (live, avg) in &self.pairs {
            avg.set(&((avg.as_tensor() * d)? + (live.as_tensor() * (1.0 - d))?)?)?;
        }
        Ok(())
    }
}

/// Network input and loss targets of a batch.
pub fn batch_targets(boxes: &[&[BBox]]) -> Vec<Target> {
    boxes
        .iter()
        .enumerate()
        .flat_map(|(image, bs)| {
            bs.iter().map(move |b| Target {
                image,
                class: 0,
                bbox: *b,
            })
        })
        .collect()
}

/// One optimisation step on `images` with their boxes.
pub fn train_step(
    det: &Detector,
    opt: &mut AdamW,
    lc: &LossConfig,
    images: &[&GrayImage],
    boxes: &[&[BBox]],
    lr: f64,
) -> Result<Loss> {
    let x = det.input(images)?;
    let outputs = det.net.forward_t(&x, true)?;
    let loss = compute_loss(&outputs, &batch_targets(boxes), &det.config, lc)?;
    let grads = loss.total.backward()?;
    opt.step(&grads, lr, 10.0)?;
    Ok(loss)
}

/// The images of `scenes` under one condition, noise fixed by the scene seed.
pub fn images_under(
    scenes: &[Scene],
    cond: &Condition,
    recon: &mut Reconstruct,
    noise: &SensorNoise,
) -> Result<Vec<GrayImage>> {
    scenes
        .iter()
        .map(|s| observe(s, cond, recon, noise, s.seed ^ 0x7E57_0000))
        .collect()
}

/// Detections per image.
pub type PerImage = Vec<Vec<Detection>>;

/// Detections of `images` (batched, one forward pass each): for mAP (every candidate above
/// 0.001, YOLOv5 val's NMS at IoU 0.6) and as deployed (the detector's `params`).
pub fn detect_all(det: &Detector, images: &[GrayImage]) -> Result<(PerImage, PerImage)> {
    let (map_p, p) = (DetectParams::for_map(), det.params);
    let (mut map, mut deployed) = (Vec::new(), Vec::new());
    for chunk in images.chunks(64) {
        let refs: Vec<&GrayImage> = chunk.iter().collect();
        let outputs = det.net.forward_t(&det.input(&refs)?, false)?;
        for cands in decode(&outputs, &det.config, map_p.conf.min(p.conf))? {
            let kept: Vec<Detection> = cands.iter().filter(|d| d.score > p.conf).copied().collect();
            deployed.push(nms(kept, p.iou, p.max_det));
            map.push(nms(cands, map_p.iou, map_p.max_det));
        }
    }
    Ok((map, deployed))
}

/// Test metrics of one condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionMetrics {
    pub condition: String,
    pub images: usize,
    /// Of the deployed detections (score threshold and NMS of the detector's params), IoU
    /// 0.5.
    pub precision: f64,
    pub recall: f64,
    pub map50: f64,
    pub map50_95: f64,
}

impl ConditionMetrics {
    /// YOLOv5's fitness.
    pub fn fitness(&self) -> f64 {
        0.1 * self.map50 + 0.9 * self.map50_95
    }
}

/// Metrics against `scenes` under the name `condition`: mAP of `map_dets`, precision and
/// recall (IoU 0.5) of the `deployed` detections.
pub fn metrics_of(
    condition: &str,
    scenes: &[Scene],
    map_dets: &[Vec<Detection>],
    deployed: &[Vec<Detection>],
) -> ConditionMetrics {
    let images = |dets: &[Vec<Detection>]| -> Vec<EvalImage> {
        scenes
            .iter()
            .zip(dets)
            .map(|(s, d)| EvalImage {
                gt: s.boxes.clone(),
                dets: d.clone(),
            })
            .collect()
    };
    let stats = coco_map(&images(map_dets));
    let c = counts_at(&images(deployed), f64::NEG_INFINITY, 0.5);
    ConditionMetrics {
        condition: condition.to_string(),
        images: scenes.len(),
        precision: c.precision(),
        recall: c.recall(),
        map50: stats.map50,
        map50_95: stats.map50_95,
    }
}

/// Checkpoint state beside the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    epochs_done: usize,
    steps: usize,
    best_fitness: f64,
    best_epoch: Option<usize>,
    best_metrics: Vec<ConditionMetrics>,
    args: DetectorTrainArgs,
    /// What the training images were reconstructed by ([`reconstruction_id`]); a checkpoint
    /// of another codec must not be resumed as if it were this one's.
    #[serde(default)]
    reconstruction: Option<String>,
    /// Which scenes chose the best epoch ([`SELECTED_ON`]); none in checkpoints written
    /// before the validation split.
    #[serde(default)]
    selected_on: Option<String>,
}

/// A row of the per-epoch CSV: one per test condition and layout (`all`, `scattered`,
/// `wall`) per epoch; CSVs written before the layout split have no `layout` column (every
/// row is `all`).
#[derive(Debug, Default, Serialize)]
pub(crate) struct EpochCsvRow<'a> {
    epoch: usize,
    steps: usize,
    #[serde(serialize_with = "Sci::<6>::serialize")]
    lr: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    box_loss: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    obj_loss: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    cls_loss: f64,
    #[serde(serialize_with = "Fixed::<1>::serialize")]
    train_s: f64,
    condition: &'a str,
    layout: &'a str,
    images: usize,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    precision: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    recall: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    map50: f64,
    #[serde(serialize_with = "Fixed::<5>::serialize")]
    map50_95: f64,
}

impl<'a> EpochCsvRow<'a> {
    /// The row of `r` (test condition, `layout`) after epoch `epoch`: `steps` so far, the
    /// last learning rate, the epoch's mean losses and training time.
    fn new(
        epoch: usize,
        steps: usize,
        lr: f64,
        losses: [f64; 3],
        train_s: f64,
        layout: &'a str,
        r: &'a ConditionMetrics,
    ) -> Self {
        Self {
            epoch,
            steps,
            lr,
            box_loss: losses[0],
            obj_loss: losses[1],
            cls_loss: losses[2],
            train_s,
            condition: &r.condition,
            layout,
            images: r.images,
            precision: r.precision,
            recall: r.recall,
            map50: r.map50,
            map50_95: r.map50_95,
        }
    }
}

/// The indices of each layout's scenes, scattered then wall, layouts with no scene left out:
/// what every per-layout metric (training CSV, evaluation rows, confusion) is taken over.
pub fn layout_indices(scenes: &[Scene]) -> Vec<(&'static str, Vec<usize>)> {
    use ipc_types::config::Layout;
    [Layout::Scattered, Layout::Wall]
        .into_iter()
        .map(|layout| {
            let keep: Vec<usize> = (0..scenes.len())
                .filter(|&i| scenes[i].layout == layout)
                .collect();
            (layout.name(), keep)
        })
        .filter(|(_, keep)| !keep.is_empty())
        .collect()
}

/// `v[i]` for every `i` of `keep`.
pub fn pick<T: Clone>(v: &[T], keep: &[usize]) -> Vec<T> {
    keep.iter().map(|&i| v[i].clone()).collect()
}

/// `metrics_of` over the scenes of each layout alone ([`layout_indices`]).
pub fn metrics_by_layout(
    condition: &str,
    scenes: &[Scene],
    map_dets: &[Vec<Detection>],
    deployed: &[Vec<Detection>],
) -> Vec<(&'static str, ConditionMetrics)> {
    layout_indices(scenes)
        .into_iter()
        .map(|(layout, keep)| {
            let m = metrics_of(
                condition,
                &pick(scenes, &keep),
                &pick(map_dets, &keep),
                &pick(deployed, &keep),
            );
            (layout, m)
        })
        .collect()
}

/// What a training run produced.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// The shipped stem (`<out>/<name>`).
    pub stem: PathBuf,
    /// Best epoch's metrics per validation condition.
    pub best: Vec<ConditionMetrics>,
    /// Mean training loss (box + obj + cls) of each epoch run in this call.
    pub epoch_losses: Vec<f64>,
}

/// Trains with the reconstruction `recon` (the raw scheme's or the semantic codec's).
pub fn train(
    args: &DetectorTrainArgs,
    cfg: &SwarmConfig,
    recon: &mut Reconstruct,
    recon_id: &str,
    progress: &Progress,
) -> Result<TrainOutcome> {
    args.check()?;
    let config = args.detector_config()?;
    let noise = args.sensor_noise();
    let seeds = args.scene_seeds();
    let t_data = Instant::now();
    let train_scenes = scenes(
        cfg,
        seeds.train,
        args.train_images,
        (args.min_obstacles, args.max_obstacles),
        args.wall_fraction,
    )?;
    let val_scenes = scenes(
        cfg,
        seeds.validation,
        args.val_images,
        (args.min_obstacles, args.max_obstacles),
        args.wall_fraction,
    )?;
    let conditions: Vec<Condition> = args
        .val_conditions
        .iter()
        .map(|c| Condition::parse(c))
        .collect::<Result<_>>()?;
    let validation: Vec<(String, Vec<GrayImage>)> = conditions
        .iter()
        .map(|c| Ok((c.name(), images_under(&val_scenes, c, recon, &noise)?)))
        .collect::<Result<_>>()?;
    progress.println(&format!(
        "detector {}: {} train / {} validation scenes, {} validation conditions, data in {:.1} s",
        args.name,
        train_scenes.len(),
        val_scenes.len(),
        validation.len(),
        t_data.elapsed().as_secs_f64()
    ));

    let work = args.work.join(&args.name);
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let last = work.join("last");
    let last_ema = work.join("last-ema");
    let best_stem = work.join("best");
    let opt_path = work.join("last-optimizer.safetensors");
    let state_path = work.join("state.json");
    let csv = args.results.join(format!("{}.csv", args.name));

    let mut det = Detector::new(config.clone(), args.seed)?;
    let mut opt = AdamW::new(&det, args.weight_decay)?;
    let mut state = TrainState {
        epochs_done: 0,
        steps: 0,
        best_fitness: f64::NEG_INFINITY,
        best_epoch: None,
        best_metrics: Vec::new(),
        args: args.clone(),
        reconstruction: Some(recon_id.to_string()),
        selected_on: Some(SELECTED_ON.to_string()),
    };
    if !args.fresh && state_path.exists() {
        let st: TrainState = serde_json::from_str(
            &std::fs::read_to_string(&state_path)
                .with_context(|| format!("reading {}", state_path.display()))?,
        )
        .with_context(|| format!("parsing {}", state_path.display()))?;
        if st.args.detector_config()? != config {
            bail!(
                "{}: the checkpoint is of another network (--widths, --strides); use --fresh",
                state_path.display()
            );
        }
        if st.selected_on.as_deref() != Some(SELECTED_ON) {
            bail!(
                "{}: the checkpoint chose its best epoch on the test scenes (trained before \
                 the validation split); use --fresh",
                state_path.display()
            );
        }
        if st.reconstruction.as_deref() != Some(recon_id) {
            bail!(
                "{}: the checkpoint was trained on reconstructions by {}, this run uses {recon_id} \
                 (the codec changed?); use --fresh",
                state_path.display(),
                st.reconstruction.as_deref().unwrap_or("an unrecorded scheme")
            );
        }
        if st.args.ema_decay != args.ema_decay {
            bail!(
                "{}: the checkpoint was trained with --ema-decay {}, this run asks {}; use --fresh",
                state_path.display(),
                st.args.ema_decay,
                args.ema_decay
            );
        }
        det = Detector::load(&last)
            .with_context(|| format!("resuming {}", last.display()))?
            .0;
        opt = AdamW::new(&det, args.weight_decay)?;
        opt.load(&opt_path, st.steps)?;
        progress.println(&format!(
            "detector {}: resumed after epoch {} ({} steps)",
            args.name, st.epochs_done, st.steps
        ));
        state = TrainState {
            args: args.clone(),
            reconstruction: Some(recon_id.to_string()),
            selected_on: Some(SELECTED_ON.to_string()),
            ..st
        };
    } else if csv.exists() {
        std::fs::remove_file(&csv).with_context(|| format!("removing {}", csv.display()))?;
    }
    // The evaluated and shipped network: the moving average, or the trained one itself.
    let mut ema = match args.ema_decay > 0.0 {
        false => None,
        true if state.steps > 0 => {
            let avg = Detector::load(&last_ema)
                .with_context(|| format!("resuming {}", last_ema.display()))?
                .0;
            Some(Ema::new(&det, avg, args.ema_decay, state.steps)?)
        }
        true => Some(Ema::copy_of(&det, args.ema_decay)?),
    };
    let lc = LossConfig::yolov5(&config);
    let full_steps = args.train_images.div_ceil(args.batch);
    let steps_per_epoch = args.steps_per_epoch.unwrap_or(full_steps).min(full_steps);
    let mut epoch_losses = Vec::new();
    for epoch in state.epochs_done..args.epochs {
        let t0 = Instant::now();
        let mut order: Vec<usize> = (0..train_scenes.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            args.seed ^ (epoch as u64).wrapping_mul(0xA24B_AED4_963E_E407),
        ));
        // YOLOv5's linear schedule: lr (1 - e / E) (1 - lrf) + lr lrf.
        let lf = (1.0 - epoch as f64 / args.epochs as f64) * (1.0 - args.lrf) + args.lrf;
        let (mut sums, mut n) = ([0f64; 3], 0usize);
        let mut lr = args.lr * lf;
        for chunk in order.chunks(args.batch).take(steps_per_epoch) {
            let mut images = Vec::with_capacity(chunk.len());
            for &i in chunk {
                let (cond, seed) = args.train_condition(epoch, i);
                images.push(observe(&train_scenes[i], &cond, recon, &noise, seed)?);
            }
            let refs: Vec<&GrayImage> = images.iter().collect();
            let boxes: Vec<&[BBox]> = chunk
                .iter()
                .map(|&i| train_scenes[i].boxes.as_slice())
                .collect();
            let warm = ((state.steps + 1) as f64 / args.warmup_steps.max(1) as f64).min(1.0);
            lr = args.lr * lf * warm;
            let l = train_step(&det, &mut opt, &lc, &refs, &boxes, lr)?;
            if let Some(e) = ema.as_mut() {
                e.update()?;
            }
            state.steps += 1;
            sums[0] += l.box_loss;
            sums[1] += l.obj_loss;
            sums[2] += l.cls_loss;
            n += 1;
            progress.tick(&format!(
                "detector epoch {epoch} step {}: box {:.4} obj {:.4} lr {lr:.2e}",
                state.steps, l.box_loss, l.obj_loss
            ));
        }
        let train_s = t0.elapsed().as_secs_f64();
        let mean = sums.map(|s| s / n.max(1) as f64);
        epoch_losses.push(mean.iter().sum());
        let mut rows = Vec::new();
        let mut csv_rows = Vec::new();
        let evaluated = ema.as_ref().map_or(&det, |e| &e.det);
        for (name, images) in &validation {
            let (map, deployed) = detect_all(evaluated, images)?;
            let all = metrics_of(name, &val_scenes, &map, &deployed);
            csv_rows.push(("all", all.clone()));
            csv_rows.extend(metrics_by_layout(name, &val_scenes, &map, &deployed));
            rows.push(all);
        }
        for (layout, r) in &csv_rows {
            append_row(
                &csv,
                &EpochCsvRow::new(epoch, state.steps, lr, mean, train_s, layout, r),
            )?;
        }
        let fitness = rows.iter().map(|r| r.fitness()).sum::<f64>() / rows.len().max(1) as f64;
        let summary: Vec<String> = rows
            .iter()
            .map(|r| format!("{} {:.3}/{:.3}", r.condition, r.map50, r.map50_95))
            .collect();
        progress.println(&format!(
            "detector epoch {epoch}: loss {:.4}, {train_s:.0} s; mAP@0.5/0.5:0.95 {}",
            mean.iter().sum::<f64>(),
            summary.join(", ")
        ));
        state.epochs_done = epoch + 1;
        if fitness > state.best_fitness {
            state.best_fitness = fitness;
            state.best_epoch = Some(epoch);
            state.best_metrics = rows.clone();
            evaluated.save(&best_stem, &manifest(args, &state))?;
        }
        det.save(&last, &manifest(args, &state))?;
        if let Some(e) = &ema {
            e.det.save(&last_ema, &manifest(args, &state))?;
        }
        opt.save(&opt_path)?;
        std::fs::write(&state_path, serde_json::to_string_pretty(&state)?)
            .with_context(|| format!("writing {}", state_path.display()))?;
    }
    let (mut best, _) =
        Detector::load(&best_stem).with_context(|| format!("{}", best_stem.display()))?;
    // The deployment threshold: the score of maximal F1 (YOLOv5 reports P and R there) on
    // the validation scenes, under the validation conditions pooled.
    let mut val = Vec::new();
    for (_, images) in &validation {
        let mut params = best.params;
        params.conf = 0.001;
        for (s, img) in val_scenes.iter().zip(images) {
            val.push(EvalImage {
                gt: s.boxes.clone(),
                dets: best.detect_batch_with(&[img], &params)?.remove(0),
            });
        }
    }
    let (conf, counts) = best_f1_conf(&val);
    best.params.conf = conf;
    progress.println(&format!(
        "detector {}: deployment score threshold {conf:.2} (validation F1 {:.3}, precision {:.3}, recall {:.3})",
        args.name,
        f1(&counts),
        counts.precision(),
        counts.recall()
    ));
    let stem = args.out.join(&args.name);
    let mut m = manifest(args, &state);
    m.metrics["deployment"] = serde_json::json!({
        "conf": conf,
        "iou": best.params.iou,
        "f1": f1(&counts),
        "precision": counts.precision(),
        "recall": counts.recall(),
        "chosen_on": "validation_scene_seeds",
        "conditions": args.val_conditions,
    });
    best.save(&stem, &m)?;
    Ok(TrainOutcome {
        stem,
        best: state.best_metrics,
        epoch_losses,
    })
}

fn f1(c: &Counts) -> f64 {
    let (p, r) = (c.precision(), c.recall());
    if p + r > 0.0 {
        2.0 * p * r / (p + r)
    } else {
        0.0
    }
}

/// The score threshold in 0.05, 0.10, ..., 0.95 of maximal F1 at IoU 0.5 (the lower on
/// ties), and its counts. Greedy NMS keeps a box or not by the boxes scored above it only,
/// so thresholding NMS output at `c` equals NMS of the candidates above `c`.
pub fn best_f1_conf(images: &[EvalImage]) -> (f64, Counts) {
    let mut best = (0.25, counts_at(images, 0.25, 0.5));
    let mut best_f1 = f64::NEG_INFINITY;
    for k in 1..20 {
        let c = k as f64 / 20.0;
        let n = counts_at(images, c, 0.5);
        if f1(&n) > best_f1 + 1e-12 {
            best_f1 = f1(&n);
            best = (c, n);
        }
    }
    best
}

/// What `TrainState::selected_on` says of a run that chooses on validation scenes; older
/// checkpoints (no such field) chose on the test scenes and are not resumed.
const SELECTED_ON: &str = "validation";

fn manifest(args: &DetectorTrainArgs, state: &TrainState) -> DetectorManifest {
    let seeds = args.scene_seeds();
    let mut m = DetectorManifest::new(args.detector_config().unwrap_or_default());
    let mut recorded = serde_json::to_value(args).unwrap_or_default();
    for key in ["out", "work", "results"] {
        if let Some(v) = recorded.get_mut(key) {
            *v = crate::manifest::repo_relative_json(v);
        }
    }
    m.training = serde_json::json!({
        "args": recorded,
        "train_scene_seeds": [seeds.train, seeds.train + args.train_images as u64],
        "validation_scene_seeds": [seeds.validation, seeds.validation + args.val_images as u64],
        "test_scene_seeds_first": seeds.test,
        "selection": "the epoch of best YOLOv5 fitness and the deployment score threshold, both on \
                      validation_scene_seeds; the test scenes (from test_scene_seeds_first, \
                      as many as `swarm eval detector --test-images`) are scored only by \
                      `swarm eval detector` and `swarm eval belief`",
        "loss": LossConfig::yolov5(&m.config),
        "reconstruction": state.reconstruction.as_deref().unwrap_or(&args.scheme),
    });
    m.metrics = serde_json::json!({
        "best_epoch": state.best_epoch,
        "epochs_done": state.epochs_done,
        "steps": state.steps,
        "fitness": state.best_fitness,
        "validation": state.best_metrics,
    });
    m
}

/// The reconstruction of broadcast scheme `scheme` (`raw`, or `semantic`: the leader's
/// encoder and the followers' decoders of `cfg.broadcast.codec`, decoder `seed mod K` for a
/// sample, so all K receivers are represented).
pub fn scheme_reconstruction(cfg: &SwarmConfig, scheme: &str) -> Result<Box<Reconstruct<'static>>> {
    match scheme {
        "raw" => Ok(Box::new(raw_reconstruction())),
        "semantic" => {
            let (mut enc, mut decoders) = semantic_codec(cfg)?;
            let k = decoders.len();
            Ok(Box::new(move |img: &GrayImage, kind, snr, seed| {
                let payload = enc.encode(img)?;
                let mut ch = Channel::new(kind, snr, seed);
                Ok(decoders[(seed % k as u64) as usize].decode_image(&payload, &mut ch)?)
            }))
        }
        other => bail!("--scheme {other:?}: raw or semantic"),
    }
}

/// The leader's semantic encoder and the followers' K receivers.
pub type SemanticCodec = (
    Box<dyn leader::scheme::BroadcastScheme>,
    Vec<Box<dyn follower::scheme::ReceiveScheme>>,
);

/// The [`SemanticCodec`] of `cfg.broadcast.codec` (decoder i of the K at index i).
pub fn semantic_codec(cfg: &SwarmConfig) -> Result<SemanticCodec> {
    use ipc_types::SchemeId;
    let dir = PathBuf::from(&cfg.broadcast.codec);
    let enc = leader::scheme::encoder(SchemeId::Semantic, &dir, cfg)
        .with_context(|| format!("semantic encoder in {}", dir.display()))?;
    let k = follower::codec::receivers(&dir)?.max(1);
    let decoders = (0..k)
        .map(|i| follower::scheme::decoder(SchemeId::Semantic, &dir, i, cfg))
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("semantic decoders in {}", dir.display()))?;
    Ok((enc, decoders))
}

/// Names what `scheme` reconstructs with: `raw`, or `semantic:<hash>` over the codec's
/// weight files, so a changed codec is noticed on resume. FNV-1a by hand: a change check,
/// not security, and not worth a dependency.
pub fn reconstruction_id(cfg: &SwarmConfig, scheme: &str) -> Result<String> {
    if scheme != "semantic" {
        return Ok(scheme.to_string());
    }
    let dir = PathBuf::from(&cfg.broadcast.codec);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in &files {
        for b in std::fs::read(f).with_context(|| format!("reading {}", f.display()))? {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(format!("semantic:{h:016x}"))
}

/// `swarm train detector`: trains on the `--scheme` reconstructions and prints the shipped
/// stem and its test metrics. Sets the thread count (`nn::set_threads`) itself.
pub fn run(args: &DetectorTrainArgs, cfg: &SwarmConfig) -> Result<()> {
    nn::set_threads(args.threads)?;
    let full_steps = args.train_images.div_ceil(args.batch.max(1));
    let steps = args.steps_per_epoch.unwrap_or(full_steps).min(full_steps);
    let progress = Progress::new((args.epochs * steps) as u64);
    let out = nn::install(|| {
        let mut recon = scheme_reconstruction(cfg, &args.scheme)?;
        let id = reconstruction_id(cfg, &args.scheme)?;
        train(args, cfg, recon.as_mut(), &id, &progress)
    });
    progress.finish();
    let out = out?;
    println!("detector: {}", out.stem.display());
    for r in &out.best {
        println!(
            "  {}: precision {:.3}, recall {:.3}, mAP@0.5 {:.3}, mAP@0.5:0.95 {:.3}",
            r.condition, r.precision, r.recall, r.map50, r.map50_95
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-epoch CSV through `append_row` reads as the hand-made header and lines did.
    #[test]
    fn epoch_csv_is_byte_identical_to_the_hand_made_lines() {
        let path = std::env::temp_dir().join(format!("detector-epoch-{}.csv", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let v = [
            -0.0,
            1.0 / 3.0,
            -2.0 / 3.0,
            1e-7,
            0.0049999,
            12345.678915,
            f64::NAN,
            2.0,
        ];
        let mut expected = String::from("epoch,steps,lr,box_loss,obj_loss,cls_loss,train_s,condition,layout,images,precision,recall,map50,map50_95\n");
        for i in 0..v.len() {
            let at = |j: usize| v[(i + j) % v.len()];
            let r = ConditionMetrics {
                condition: if i % 2 == 0 {
                    "clean".into()
                } else {
                    "awgn-5db-sensor".into()
                },
                images: 3 * i,
                precision: at(0),
                recall: at(1),
                map50: at(2),
                map50_95: at(3),
            };
            let (epoch, steps, lr, mean, train_s) = (
                i,
                40 * i,
                at(4) * 1e-3,
                [at(5), at(6), at(7)],
                at(1) * 100.0,
            );
            let layout = ["all", "scattered", "wall"][i % 3];
            append_row(
                &path,
                &EpochCsvRow::new(epoch, steps, lr, mean, train_s, layout, &r),
            )
            .unwrap();
            // The old writer, verbatim.
            expected += &format!(
                "{epoch},{},{lr:.6e},{:.6},{:.6},{:.6},{train_s:.1},{},{layout},{},{:.5},{:.5},{:.5},{:.5}\n",
                steps,
                mean[0],
                mean[1],
                mean[2],
                r.condition,
                r.images,
                r.precision,
                r.recall,
                r.map50,
                r.map50_95
            );
        }
        let written = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(written, expected);
    }

    #[test]
    fn strides_select_the_network_and_bad_ones_are_named() {
        let mut args = DetectorTrainArgs::defaults();
        assert_eq!(args.detector_config().unwrap(), DetectorConfig::default());
        args.strides = vec![2, 4];
        let c = args.detector_config().unwrap();
        assert_eq!(c.strides, [2, 4]);
        assert_eq!(c.anchors[1], c.anchors[0]);
        for bad in [vec![3, 6], vec![4]] {
            args.strides = bad;
            let err = args.check().unwrap_err().to_string();
            assert!(err.contains("--strides"), "{err}");
        }
    }

    #[test]
    fn condition_names_round_trip() {
        for name in [
            "clean",
            "awgn-0db",
            "awgn-5db",
            "awgn-m2db",
            "rayleigh-2.5db",
            "awgn-5db-sensor",
            "clean-sensor",
        ] {
            assert_eq!(Condition::parse(name).unwrap().name(), name);
        }
        assert_eq!(
            Condition::parse("awgn-m2db").unwrap(),
            Condition::channel(ChannelKind::Awgn, -2.0)
        );
        for bad in ["", "awgn", "awgn-5", "foo-5db", "awgn-xdb", "clean-noise"] {
            assert!(Condition::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_deployment_threshold_maximises_f1() {
        let b = |x: f64| BBox::from_xywh(x, 0.0, 4.0, 4.0);
        let d = |x: f64, s: f64| Detection {
            bbox: b(x),
            score: s,
            class: 0,
        };
        // Two objects found at 0.9 and 0.6, false positives at 0.3 and 0.55: a detection
        // counts when its score is >= the threshold, so 0.6 keeps both hits and drops both
        // false ones (F1 1); 0.35 to 0.55 keep one false one (F1 0.8).
        let images = vec![EvalImage {
            gt: vec![b(0.0), b(20.0)],
            dets: vec![d(0.0, 0.9), d(20.0, 0.6), d(40.0, 0.3), d(50.0, 0.55)],
        }];
        let (c, n) = best_f1_conf(&images);
        assert!((c - 0.6).abs() < 1e-9, "{c}");
        assert_eq!((n.tp, n.fp, n.fn_), (2, 0, 0));
    }

    #[test]
    fn scenes_have_boxes_on_their_dark_blobs_and_noise_is_seeded() {
        let cfg = SwarmConfig::default_config();
        let sc = scenes(&cfg, 100, 3, (2, 6), 0.0).unwrap();
        for s in &sc {
            assert!((2..=6).contains(&s.boxes.len()));
            for b in &s.boxes {
                let c = b.center();
                assert_eq!(s.image.get(c.x as usize, c.y as usize), 0.0);
                assert!((b.width() - 4.0).abs() < 1e-9);
            }
        }
        let mut recon = raw_reconstruction();
        let noise = SensorNoise {
            sigma: 0.1,
            specks: 6,
        };
        let c = Condition {
            channel: Some((ChannelKind::Awgn, 0.0)),
            sensor: true,
        };
        let a = observe(&sc[0], &c, &mut recon, &noise, 9).unwrap();
        let b = observe(&sc[0], &c, &mut recon, &noise, 9).unwrap();
        let d = observe(&sc[0], &c, &mut recon, &noise, 10).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, d);
        assert!(a.pixels.iter().all(|v| (0.0..=1.0).contains(v)));
        let clean = observe(&sc[0], &Condition::CLEAN, &mut recon, &noise, 9).unwrap();
        assert_eq!(clean, sc[0].image);
    }

    #[test]
    fn wall_scenes_are_rows_and_the_share_follows_the_fraction() {
        let cfg = SwarmConfig::default_config();
        let is_row = |s: &Scene| {
            s.obstacles.len() >= 2
                && s.obstacles.windows(2).all(|w| {
                    let d = (w[1].0 - w[0].0).norm();
                    (d - (2.0 * w[0].1 + cfg.scenario.wall.gap)).abs() < 1e-9
                })
        };
        let all = scenes(&cfg, 300, 20, (2, 8), 1.0).unwrap();
        assert!(all.iter().all(|s| is_row(s) && s.obstacles.len() <= 6));
        let none = scenes(&cfg, 300, 20, (2, 8), 0.0).unwrap();
        assert!(none.iter().all(|s| !is_row(s)));
        // The obstacle counts do not depend on the fraction (same seeds, same draws).
        for (a, b) in all.iter().zip(&none) {
            assert_eq!(a.obstacles.len(), b.obstacles.len().min(6));
        }
    }

    #[test]
    fn a_few_dozen_steps_lower_the_loss() {
        let cfg = SwarmConfig::default_config();
        let sc = scenes(&cfg, 7, 8, (4, 6), 0.0).unwrap();
        let det = Detector::new(DetectorConfig::default(), 5).unwrap();
        let mut opt = AdamW::new(&det, 5e-4).unwrap();
        let lc = LossConfig::yolov5(&det.config);
        let images: Vec<&GrayImage> = sc.iter().map(|s| &s.image).collect();
        let boxes: Vec<&[BBox]> = sc.iter().map(|s| s.boxes.as_slice()).collect();
        let mut losses = Vec::new();
        for _ in 0..40 {
            let l = train_step(&det, &mut opt, &lc, &images, &boxes, 3e-3).unwrap();
            losses.push(l.box_loss + l.obj_loss + l.cls_loss);
        }
        let first = losses[..3].iter().sum::<f64>() / 3.0;
        let last = losses[losses.len() - 3..].iter().sum::<f64>() / 3.0;
        println!("tiny training: loss {first:.4} -> {last:.4}");
        assert!(
            last < 0.6 * first,
            "loss {first:.4} -> {last:.4}: {losses:?}"
        );
        assert_eq!(opt.steps(), 40);
    }

    /// Every tensor of `det` by name.
    fn tensors(det: &Detector) -> Vec<(String, Vec<f32>)> {
        crate::varmap_values(&det.varmap)
    }

    #[test]
    fn the_moving_average_follows_the_trained_weights_with_a_ramped_decay() {
        let live = Detector::new(DetectorConfig::default(), 3).unwrap();
        let mut ema = Ema::copy_of(&live, 0.9999).unwrap();
        assert_eq!(tensors(&ema.det), tensors(&live), "starts as a copy");
        // The ramp: tiny decay at first (the average follows closely), YOLOv5's at the end.
        assert!((ema.current_decay() - 0.9999 * (1.0 - (-1.0f64 / 2000.0).exp())).abs() < 1e-12);
        let before = tensors(&live);
        // Move every trained tensor by +1; each update pulls the average by (1 - d).
        {
            let data = live.varmap.data().lock().unwrap();
            for v in data.values() {
                v.set(&(v.as_tensor() + 1.0).unwrap()).unwrap();
            }
        }
        let d = ema.current_decay();
        ema.update().unwrap();
        for ((k, b), (_, a)) in before.iter().zip(tensors(&ema.det)) {
            for (x, y) in b.iter().zip(&a) {
                let want = d * *x as f64 + (1.0 - d) * (*x as f64 + 1.0);
                assert!((*y as f64 - want).abs() < 1e-4, "{k}: {y} vs {want}");
            }
        }
        // Many updates later the average sits on the (now constant) trained weights.
        ema.updates += 20_000;
        assert!(ema.current_decay() > 0.9998);
        let mut far = Ema::new(&live, ema.det, 0.5, 0).unwrap();
        for _ in 0..60 {
            far.update().unwrap();
        }
        for ((k, l), (_, a)) in tensors(&live).iter().zip(tensors(&far.det)) {
            for (x, y) in l.iter().zip(&a) {
                assert!((x - y).abs() < 1e-4, "{k}: {y} vs {x}");
            }
        }
    }

    #[test]
    fn a_tiny_run_writes_checkpoint_csv_model_and_resumes() {
        let cfg = SwarmConfig::default_config();
        let dir = std::env::temp_dir().join(format!("train-detector-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let args = DetectorTrainArgs {
            epochs: 1,
            train_images: 4,
            val_images: 2,
            batch: 2,
            val_conditions: vec!["clean".into(), "awgn-m2db-sensor".into()],
            out: dir.join("models"),
            work: dir.join("work"),
            results: dir.join("results"),
            ..DetectorTrainArgs::defaults()
        };
        let progress = Progress::new(0);
        let mut recon = raw_reconstruction();
        let out = train(&args, &cfg, &mut recon, "raw", &progress).unwrap();
        assert_eq!(out.epoch_losses.len(), 1);
        assert_eq!(out.best.len(), 2);
        // One epoch, so the best is the last: what is shipped is the checkpointed average, not
        // the trained weights.
        let work = dir.join("work/detector");
        let shipped = tensors(&Detector::load(&out.stem).unwrap().0);
        let trained = tensors(&Detector::load(&work.join("last")).unwrap().0);
        let averaged = tensors(&Detector::load(&work.join("last-ema")).unwrap().0);
        assert_eq!(shipped, averaged);
        assert_ne!(
            shipped, trained,
            "the average must differ from the trained weights"
        );
        let (det, m) = Detector::load(&out.stem).unwrap();
        assert_eq!(det.config, DetectorConfig::default());
        assert_eq!(m.training["args"]["train_images"], 4);
        let csv = std::fs::read_to_string(dir.join("results/detector.csv")).unwrap();
        // Per condition one `all` row and one per layout present, whose images add up.
        let rows_of = |csv: &str, epoch: &str| -> Vec<Vec<String>> {
            csv.lines()
                .skip(1)
                .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
                .filter(|r| r[0] == epoch)
                .collect()
        };
        let rows = rows_of(&csv, "0");
        for cond in ["clean", "awgn-m2db-sensor"] {
            let of: Vec<&Vec<String>> = rows.iter().filter(|r| r[7] == cond).collect();
            let all: Vec<&&Vec<String>> = of.iter().filter(|r| r[8] == "all").collect();
            assert_eq!(all.len(), 1, "{csv}");
            let parts: usize = of
                .iter()
                .filter(|r| r[8] == "scattered" || r[8] == "wall")
                .map(|r| r[9].parse::<usize>().unwrap())
                .sum();
            assert_eq!(parts, all[0][9].parse::<usize>().unwrap(), "{csv}");
        }
        // Resume with one more epoch: one more epoch of rows, steps continue.
        let args2 = DetectorTrainArgs { epochs: 2, ..args };
        let out2 = train(&args2, &cfg, &mut recon, "raw", &progress).unwrap();
        // A checkpoint of other reconstructions is refused, naming the problem.
        let err = train(&args2, &cfg, &mut recon, "semantic:0123", &progress)
            .expect_err("another codec's checkpoint must not resume");
        assert!(format!("{err:#}").contains("use --fresh"), "{err:#}");
        // So is one with another moving average.
        let no_ema = DetectorTrainArgs {
            ema_decay: 0.0,
            ..args2.clone()
        };
        let err = train(&no_ema, &cfg, &mut recon, "raw", &progress)
            .expect_err("another average's checkpoint must not resume");
        assert!(format!("{err:#}").contains("--ema-decay"), "{err:#}");
        assert_eq!(out2.epoch_losses.len(), 1);
        let csv = std::fs::read_to_string(dir.join("results/detector.csv")).unwrap();
        let again = rows_of(&csv, "1");
        assert_eq!(again.len(), rows.len(), "{csv}");
        assert!(again.iter().all(|r| r[1] == "4"), "{csv}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A short real training learns: on the raw scheme's images (no codec: the test is
    /// about the trainer), four epochs of 40 steps lower the loss and lift clean validation
    /// mAP@0.5 from nothing (the initial network finds no obstacle) to a useful level; the
    /// evaluation of the result then runs on test scenes the training never generated.
    /// `cargo test -p lab --lib a_short_training_learns -- --nocapture` prints the numbers.
    #[test]
    fn a_short_training_learns_to_find_obstacles() {
        nn::set_threads(2).unwrap();
        let cfg = SwarmConfig::default_config();
        let dir = std::env::temp_dir().join(format!("short-detector-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let args = DetectorTrainArgs {
            epochs: 4,
            train_images: 640,
            val_images: 40,
            batch: 16,
            warmup_steps: 10,
            lr: 3e-3,
            val_conditions: vec!["clean".into()],
            out: dir.join("models"),
            work: dir.join("work"),
            results: dir.join("results"),
            ..DetectorTrainArgs::defaults()
        };
        let progress = Progress::new(0);
        let mut recon = raw_reconstruction();
        let untrained = {
            let det = Detector::new(args.detector_config().unwrap(), args.seed).unwrap();
            let seeds = args.scene_seeds();
            let val = scenes(&cfg, seeds.validation, 40, (0, 8), 0.5).unwrap();
            let imgs =
                images_under(&val, &Condition::CLEAN, &mut recon, &args.sensor_noise()).unwrap();
            let (map, dep) = detect_all(&det, &imgs).unwrap();
            metrics_of("clean", &val, &map, &dep).map50
        };
        let out = nn::install(|| train(&args, &cfg, &mut recon, "raw", &progress)).unwrap();
        println!(
            "losses {:?}; untrained mAP@0.5 {untrained:.3}; trained {:?}",
            out.epoch_losses, out.best
        );
        assert!(
            out.epoch_losses[3] < out.epoch_losses[0],
            "{:?}",
            out.epoch_losses
        );
        let trained = out.best[0].map50;
        assert!(untrained < 0.05, "untrained mAP@0.5 {untrained}");
        assert!(trained > SHORT_TRAINING_MAP50, "trained mAP@0.5 {trained}");
        let eval = crate::detector::eval::DetectorEvalArgs {
            detector: out.stem.clone(),
            // Figures 11 and 12 need the full validation conditions: not drawn here.
            training_csv: dir.join("no-such-training.csv"),
            test_images: 20,
            conditions: vec!["clean".into()],
            snr_db: vec![10.0],
            match_radius: 0.5,
            conf: None,
            scheme: None,
            wall_fraction: None,
            threads: 2,
            out: dir.join("eval"),
        };
        let (summary, _) =
            nn::install(|| crate::detector::eval::evaluate(&eval, &cfg, &mut raw_reconstruction()))
                .unwrap();
        assert_eq!(summary.test_scene_seeds[0], args.scene_seeds().test);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// What four short epochs must reach on clean validation scenes (measured 0.891; the
    /// seeds fix the data, the margin is for arithmetic that differs between machines).
    const SHORT_TRAINING_MAP50: f64 = 0.6;

    /// The state of a run that has trained nothing yet.
    fn fresh_state(args: &DetectorTrainArgs) -> TrainState {
        TrainState {
            epochs_done: 0,
            steps: 0,
            best_fitness: 0.0,
            best_epoch: None,
            best_metrics: Vec::new(),
            args: args.clone(),
            reconstruction: None,
            selected_on: Some(SELECTED_ON.into()),
        }
    }

    #[test]
    fn the_three_scene_sets_are_disjoint() {
        let args = DetectorTrainArgs::defaults();
        let s = args.scene_seeds();
        let sets = [
            (s.train, args.train_images as u64),
            (s.validation, args.val_images as u64),
            (s.test, 1_000_000),
        ];
        for (i, a) in sets.iter().enumerate() {
            for b in &sets[i + 1..] {
                assert!(a.0 + a.1 <= b.0 || b.0 + b.1 <= a.0, "{a:?} overlaps {b:?}");
            }
        }
        // The manifest records them, and chooses on validation only.
        let m = manifest(&args, &fresh_state(&args));
        assert_eq!(m.training["validation_scene_seeds"][0], s.validation);
        assert_eq!(m.training["test_scene_seeds_first"], s.test);
        assert!(m.metrics.get("test").is_none());
    }

    #[test]
    fn recorded_paths_are_repository_relative() {
        let cwd = std::env::current_dir().unwrap();
        let args = DetectorTrainArgs {
            out: cwd.join("models/detector"),
            work: PathBuf::from("/somewhere/else/work"),
            ..DetectorTrainArgs::defaults()
        };
        let m = manifest(&args, &fresh_state(&args));
        assert_eq!(m.training["args"]["out"], "models/detector");
        assert_eq!(m.training["args"]["work"], serde_json::Value::Null);
        assert_eq!(m.training["args"]["results"], "results/detector/training");
        assert!(crate::manifest::absolute_paths(&serde_json::to_value(&m).unwrap()).is_empty());
    }
}
