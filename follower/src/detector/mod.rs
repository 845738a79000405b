//! The learned obstacle detector (paper section 3.2): a YOLOv5-style single-stage detector for
//! the 64x64 reconstructed semantic image, and the projection of its boxes to world positions.
//!
//! Pipeline: image (obstacles dark on white) -> `1 - v` -> [`model::YoloNet`] -> per stride
//! (4 and 8) and anchor the logits (x, y, w, h, objectness[, classes]) -> [`decode`] (YOLOv5:
//! `xy = (2 sigmoid(t) - 0.5 + cell) stride`, `wh = (2 sigmoid(t))^2 anchor`, score =
//! sigmoid(objectness) [x sigmoid(class)]) -> score threshold -> greedy [`nms`] ->
//! [`Detection`]s in pixels -> [`positions`] (box centres through the camera's
//! [`Footprint`]).
//!
//! Why strides 4 and 8: obstacles are 4 px across (radius 0.25 m at 0.125 m/px) and their
//! centres at least 0.8 m = 6.4 px apart (`2 r + clearance`). A stride-4 cell (4 px, diagonal
//! 5.7 px) can never hold two centres, so every obstacle owns its cells; stride 8 (8x8 grid)
//! adds context and a second vote, and the PAN neck feeds both from a stride-16 SPPF level.
//! YOLOv5's strides 8/16/32 would put several obstacles in one cell and see 4 px objects
//! only after the receptive field has blurred them.
//! Strides 2 and 4 (`strides = [2, 4]`, trained with `swarm train detector --strides 2,4`)
//! trade the stride-8 vote for a 32x32 grid, for the pieces of a wall 4.4 px apart.
//!
//! Layout: [`model`] (blocks and network), [`loss`] (YOLOv5 loss, target assignment, CIoU),
//! [`metrics`] (IoU, COCO mAP, precision/recall, confusion matrix, COCO JSON), [`ops`]
//! (atan, stable BCE, padded max pool, upsampling), this file (configuration, files,
//! inference).

pub mod loss;
pub mod metrics;
pub mod model;
pub mod ops;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ipc_types::{Footprint, GrayImage};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the weight-file layout this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the one class.
pub const CLASS_NAMES: [&str; 1] = ["obstacle"];

/// The network's shape. Saved in the manifest; loading rebuilds exactly this network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorConfig {
    /// Input side in pixels (64; a multiple of 16).
    pub image_side: usize,
    /// Channels at strides 2, 4, 8, 16.
    pub widths: [usize; 4],
    /// Bottlenecks in the backbone's C3 blocks at strides 4, 8, 16.
    pub depths: [usize; 3],
    /// Bottlenecks in each neck C3 block.
    pub neck_depth: usize,
    /// Output strides: [4, 8] (the shipped detector) or [2, 4] (a stride-2 head beside the
    /// stem; see [`model`]).
    pub strides: [usize; 2],
    /// Anchors (w, h) in pixels, three per output stride.
    pub anchors: [[[f64; 2]; 3]; 2],
    /// Classes (1: obstacle).
    pub classes: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            image_side: ipc_types::IMAGE_SIDE,
            widths: [16, 32, 64, 128],
            depths: [1, 2, 1],
            neck_depth: 1,
            strides: [4, 8],
            // Around the 4-5 px boxes of the obstacles: every anchor matches them (ratio < 4),
            // so each obstacle gets positives on three anchors at both strides.
            anchors: [
                [[3.0, 3.0], [4.0, 4.0], [5.0, 5.0]],
                [[4.0, 4.0], [6.0, 6.0], [8.0, 8.0]],
            ],
            classes: 1,
        }
    }
}

impl DetectorConfig {
    /// The default network with output `strides` ([4, 8] or [2, 4]; [`Self::validate`]
    /// says which are built). At [2, 4] both levels take the stride-4 anchors around the 4 px
    /// obstacles.
    pub fn with_strides(strides: [usize; 2]) -> Self {
        let mut c = Self {
            strides,
            ..Default::default()
        };
        if strides == [2, 4] {
            c.anchors[1] = c.anchors[0];
        }
        c
    }

    /// Anchors per output stride.
    pub fn anchors_per_level(&self) -> usize {
        3
    }

    /// Class logits per anchor: none for one class (YOLOv5 trains no class loss then, so a
    /// class output would be an untrained factor in the score).
    pub fn class_outputs(&self) -> usize {
        if self.classes > 1 {
            self.classes
        } else {
            0
        }
    }

    /// Channels per anchor: x, y, w, h, objectness, class logits.
    pub fn outputs_per_anchor(&self) -> usize {
        5 + self.class_outputs()
    }

    /// Grid side at output level `l`.
    pub fn grid(&self, l: usize) -> usize {
        self.image_side / self.strides[l]
    }

    /// A description of what is wrong, if anything.
    pub fn validate(&self) -> Result<(), String> {
        if self.strides != [4, 8] && self.strides != [2, 4] {
            return Err(format!(
                "strides {:?} (the neck has [4, 8] or [2, 4])",
                self.strides
            ));
        }
        if self.image_side == 0 || self.image_side % 16 != 0 {
            return Err(format!(
                "image_side {} (must be a positive multiple of 16)",
                self.image_side
            ));
        }
        if self.widths.iter().any(|w| *w < 2 || w % 2 != 0) {
            return Err(format!("widths {:?} (even, >= 2)", self.widths));
        }
        if self.classes == 0 {
            return Err("classes 0".into());
        }
        if self
            .anchors
            .iter()
            .flatten()
            .flatten()
            .any(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(format!("anchors {:?} (finite, > 0)", self.anchors));
        }
        Ok(())
    }
}

/// Inference settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DetectParams {
    /// Keep candidates with a score above this (YOLOv5 detect.py: 0.25; its mAP evaluation
    /// uses 0.001).
    pub conf: f64,
    /// NMS suppresses a box overlapping a kept one by more than this IoU. YOLOv5 uses 0.45;
    /// here 0.2: obstacles are 4 px wide and their centres at least 4.4 px apart (a wall's
    /// pieces), so the boxes of two real obstacles never overlap, while a duplicate shifted
    /// by 1.5 px still has IoU 0.45 with the kept box and would survive YOLOv5's threshold.
    pub iou: f64,
    /// At most this many detections per image.
    pub max_det: usize,
}

impl Default for DetectParams {
    fn default() -> Self {
        Self {
            conf: 0.25,
            iou: 0.2,
            max_det: 100,
        }
    }
}

impl DetectParams {
    /// The settings for computing mAP (YOLOv5 val.py: every candidate down to 0.001).
    pub fn for_map() -> Self {
        Self {
            conf: 0.001,
            iou: 0.6,
            max_det: 100,
        }
    }
}

/// An axis-aligned box in continuous pixel coordinates (u right, v down), corners.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl BBox {
    /// From COCO's [x, y, w, h] (top-left corner and size).
    pub fn from_xywh(x: f64, y: f64, w: f64, h: f64) -> Self {
        Self {
            x1: x,
            y1: y,
            x2: x + w,
            y2: y + h,
        }
    }

    /// From centre and size.
    pub fn from_cxcywh(cx: f64, cy: f64, w: f64, h: f64) -> Self {
        Self::from_xywh(cx - w / 2.0, cy - h / 2.0, w, h)
    }

    /// COCO's [x, y, w, h].
    pub fn xywh(&self) -> [f64; 4] {
        [self.x1, self.y1, self.x2 - self.x1, self.y2 - self.y1]
    }

    pub fn width(&self) -> f64 {
        self.x2 - self.x1
    }

    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }

    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }

    /// Centre in pixel coordinates.
    pub fn center(&self) -> Vector2<f64> {
        Vector2::new((self.x1 + self.x2) / 2.0, (self.y1 + self.y2) / 2.0)
    }

    /// Intersection over union, computed as pycocotools does (from [x, y, w, h]; 0 when the
    /// boxes do not overlap).
    pub fn iou(&self, other: &BBox) -> f64 {
        metrics::iou_xywh(self.xywh(), other.xywh())
    }
}

/// One detected object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Box in pixels.
    pub bbox: BBox,
    /// Confidence in [0, 1].
    pub score: f64,
    /// Class index (0: obstacle).
    pub class: usize,
}

/// Ground-truth boxes of circular obstacles (centre, radius in metres) in the image of
/// `footprint`: the circle's bounding square.
pub fn gt_boxes(
    obstacles: impl IntoIterator<Item = (Vector2<f64>, f64)>,
    footprint: &Footprint,
) -> Vec<BBox> {
    let mpp = footprint.metres_per_pixel();
    obstacles
        .into_iter()
        .map(|(c, r)| {
            let uv = footprint.world_to_pixel(c);
            let d = 2.0 * r / mpp;
            BBox::from_cxcywh(uv.x, uv.y, d, d)
        })
        .collect()
}

/// World positions (metres) of the detections' box centres.
pub fn positions(dets: &[Detection], footprint: &Footprint) -> Vec<Vector2<f64>> {
    dets.iter()
        .map(|d| footprint.pixel_to_world(d.bbox.center()))
        .collect()
}

/// Greedy non-maximum suppression per class: highest score first, drop every box whose IoU
/// with a kept box of its class exceeds `iou`; at most `max_det` kept, best first.
pub fn nms(mut dets: Vec<Detection>, iou: f64, max_det: usize) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept.len() >= max_det {
            break;
        }
        if kept
            .iter()
            .all(|k| k.class != d.class || k.bbox.iou(&d.bbox) <= iou)
        {
            kept.push(d);
        }
    }
    kept
}

fn sigmoid(x: f32) -> f64 {
    1.0 / (1.0 + (-(x as f64)).exp())
}

/// Candidates (before NMS) with a score above `conf`, per image, from the head outputs.
pub fn decode(
    outputs: &[Tensor],
    cfg: &DetectorConfig,
    conf: f64,
) -> candle_core::Result<Vec<Vec<Detection>>> {
    let na = cfg.anchors_per_level();
    let no = cfg.outputs_per_anchor();
    let nc = cfg.class_outputs();
    let batch = outputs.first().map(|o| o.dim(0)).transpose()?.unwrap_or(0);
    let mut out = vec![Vec::new(); batch];
    for (l, o) in outputs.iter().enumerate() {
        let (b_n, _, h, w) = o.dims4()?;
        let v: Vec<f32> = o.flatten_all()?.to_vec1()?;
        let stride = cfg.strides[l] as f64;
        let hw = h * w;
        for (b, dets) in out.iter_mut().enumerate().take(b_n) {
            for a in 0..na {
                let base = (b * na + a) * no * hw;
                let [aw, ah] = cfg.anchors[l][a];
                for gy in 0..h {
                    for gx in 0..w {
                        let at = |c: usize| v[base + c * hw + gy * w + gx];
                        let obj = sigmoid(at(4));
                        if obj <= conf {
                            continue;
                        }
                        let (score, class) = if nc == 0 {
                            (obj, 0)
                        } else {
                            (0..nc)
                                .map(|c| (obj * sigmoid(at(5 + c)), c))
                                .fold((f64::NEG_INFINITY, 0), |m, x| if x.0 > m.0 { x } else { m })
                        };
                        if score <= conf {
                            continue;
                        }
                        let cx = (2.0 * sigmoid(at(0)) - 0.5 + gx as f64) * stride;
                        let cy = (2.0 * sigmoid(at(1)) - 0.5 + gy as f64) * stride;
                        let bw = (2.0 * sigmoid(at(2))).powi(2) * aw;
                        let bh = (2.0 * sigmoid(at(3))).powi(2) * ah;
                        dets.push(Detection {
                            bbox: BBox::from_cxcywh(cx, cy, bw, bh),
                            score,
                            class,
                        });
                    }
                }
            }
        }
    }
    Ok(out)
}

/// A detector file that cannot be used, or a failed inference.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    /// The manifest is missing or unreadable.
    #[error("detector manifest {path}: {detail}")]
    Manifest { path: String, detail: String },
    /// The manifest describes a network this build cannot run.
    #[error("detector {path}: {detail}")]
    Incompatible { path: String, detail: String },
    /// The weights are missing, corrupt or of the wrong shape.
    #[error("detector weights {path}: {detail}")]
    Weights { path: String, detail: String },
    /// An input image of the wrong size.
    #[error("detector input is {got}x{got} pixels; the network takes {want}x{want}")]
    ImageSize { got: usize, want: usize },
    /// A tensor operation failed.
    #[error("detector forward: {0}")]
    Candle(#[from] candle_core::Error),
}

/// What the manifest beside the weights says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorManifest {
    /// [`FORMAT_VERSION`] of the writer.
    pub format: u32,
    /// The network.
    pub config: DetectorConfig,
    /// Deployment inference settings.
    pub params: DetectParams,
    /// Class names.
    pub classes: Vec<String>,
    /// The training configuration and data seeds (free-form, for reproduction).
    pub training: serde_json::Value,
    /// Final metrics (free-form).
    pub metrics: serde_json::Value,
}

impl DetectorManifest {
    /// A manifest for `config` with default inference settings and empty records.
    pub fn new(config: DetectorConfig) -> Self {
        Self {
            format: FORMAT_VERSION,
            config,
            params: DetectParams::default(),
            classes: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
            training: serde_json::json!({}),
            metrics: serde_json::json!({}),
        }
    }

    /// Reads and checks `<stem>.json` alone (format, config, inference settings), without
    /// the weights.
    pub fn read(stem: &Path) -> Result<Self, DetectorError> {
        let (_, m) = detector_paths(stem);
        let mpath = m.display().to_string();
        let text = std::fs::read_to_string(&m).map_err(|e| DetectorError::Manifest {
            path: mpath.clone(),
            detail: e.to_string(),
        })?;
        let manifest: DetectorManifest =
            serde_json::from_str(&text).map_err(|e| DetectorError::Manifest {
                path: mpath.clone(),
                detail: e.to_string(),
            })?;
        if manifest.format != FORMAT_VERSION {
            return Err(DetectorError::Incompatible {
                path: mpath,
                detail: format!(
                    "format {} (this build reads {FORMAT_VERSION})",
                    manifest.format
                ),
            });
        }
        manifest
            .config
            .validate()
            .map_err(|detail| DetectorError::Incompatible {
                path: mpath.clone(),
                detail,
            })?;
        let p = manifest.params;
        let conf_ok = p.conf.is_finite() && (0.0..1.0).contains(&p.conf);
        let iou_ok = p.iou.is_finite() && (0.0..=1.0).contains(&p.iou);
        if !(conf_ok && iou_ok) {
            return Err(DetectorError::Incompatible {
                path: mpath,
                detail: format!("params {p:?} (conf in [0, 1), iou in [0, 1])"),
            });
        }
        Ok(manifest)
    }
}

/// Paths of a detector: `<stem>.safetensors` and `<stem>.json`.
pub fn detector_paths(stem: &Path) -> (PathBuf, PathBuf) {
    (
        stem.with_extension("safetensors"),
        stem.with_extension("json"),
    )
}

/// Seeded initialisation of every parameter (candle's CPU generator cannot be seeded):
/// convolution weights uniform in +-1/sqrt(fan_in) (PyTorch's default), head biases uniform
/// in the same range plus YOLOv5's priors (objectness `log(8 / (side / stride)^2)`, i.e. 8
/// objects per image; classes `log(0.6 / (nc - 0.99))`), BatchNorm gamma 1, beta 0, running
/// statistics 0 and 1.
pub fn init_weights(vm: &VarMap, cfg: &DetectorConfig, seed: u64) -> candle_core::Result<()> {
    let data = vm.data().lock().expect("var map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n = var.elem_count();
        let values: Vec<f32> = if name.ends_with("running_mean") || name.ends_with("bn.bias") {
            vec![0.0; n]
        } else if name.ends_with("running_var") || name.ends_with("bn.weight") {
            vec![1.0; n]
        } else if name.ends_with("weight") {
            let fan_in: usize = dims[1..].iter().product();
            let b = 1.0 / (fan_in.max(1) as f64).sqrt();
            (0..n).map(|_| rng.random_range(-b..b) as f32).collect()
        } else if let Some(level) = name
            .strip_prefix("head.")
            .and_then(|r| r.strip_suffix(".bias"))
        {
            let l: usize = level.parse().unwrap_or(0);
            let fan_in = [cfg.widths[1], cfg.widths[2]][l.min(1)];
            let b = 1.0 / (fan_in as f64).sqrt();
            let no = cfg.outputs_per_anchor();
            let cells = cfg.grid(l.min(1)).pow(2) as f64;
            let nc = cfg.class_outputs();
            (0..n)
                .map(|i| {
                    let mut v = rng.random_range(-b..b);
                    match i % no {
                        4 => v += (8.0 / cells).ln(),
                        c if c >= 5 && nc > 0 => v += (0.6 / (nc as f64 - 0.99)).ln(),
                        _ => {}
                    }
                    v as f32
                })
                .collect()
        } else {
            candle_core::bail!("init_weights: unexpected parameter {name}");
        };
        var.set(&Tensor::from_vec(values, dims.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}

/// The detector: network, its parameters and the inference settings.
pub struct Detector {
    /// The network.
    pub net: model::YoloNet,
    /// Its shape.
    pub config: DetectorConfig,
    /// Inference settings used by [`Detector::detect`].
    pub params: DetectParams,
    /// The parameters (for training and saving).
    pub varmap: VarMap,
}

impl Detector {
    /// A fresh network of `config`, initialised from `seed` (see [`init_weights`]).
    pub fn new(config: DetectorConfig, seed: u64) -> Result<Self, DetectorError> {
        config
            .validate()
            .map_err(|detail| DetectorError::Incompatible {
                path: "(new)".into(),
                detail,
            })?;
        let varmap = VarMap::new();
        let net = model::YoloNet::new(
            &config,
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        )?;
        init_weights(&varmap, &config, seed)?;
        Ok(Self {
            net,
            config,
            params: DetectParams::default(),
            varmap,
        })
    }

    /// Number of learnable parameters (BatchNorm running statistics excluded).
    pub fn parameter_count(&self) -> usize {
        let data = self.varmap.data().lock().expect("var map lock");
        data.iter()
            .filter(|(k, _)| !k.contains("running_"))
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    /// Loads `<stem>.json` and `<stem>.safetensors` written by [`Detector::save`].
    pub fn load(stem: &Path) -> Result<(Self, DetectorManifest), DetectorError> {
        let manifest = DetectorManifest::read(stem)?;
        let (w, _) = detector_paths(stem);
        let mut varmap = VarMap::new();
        let net = model::YoloNet::new(
            &manifest.config,
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        )?;
        varmap.load(&w).map_err(|e| DetectorError::Weights {
            path: w.display().to_string(),
            detail: e.to_string(),
        })?;
        Ok((
            Self {
                net,
                config: manifest.config.clone(),
                params: manifest.params,
                varmap,
            },
            manifest,
        ))
    }

    /// [`Self::load`] for inference: every BatchNorm folded into its convolution
    /// ([`model::YoloNet::fold_batch_norm`]); the result cannot train.
    pub fn load_for_inference(stem: &Path) -> Result<(Self, DetectorManifest), DetectorError> {
        let (mut d, m) = Self::load(stem)?;
        d.net.fold_batch_norm()?;
        Ok((d, m))
    }

    /// Writes `<stem>.safetensors` and `<stem>.json` (the manifest's config and params are
    /// this detector's).
    pub fn save(&self, stem: &Path, manifest: &DetectorManifest) -> Result<(), DetectorError> {
        let (w, m) = detector_paths(stem);
        if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| DetectorError::Weights {
                path: dir.display().to_string(),
                detail: e.to_string(),
            })?;
        }
        self.varmap.save(&w).map_err(|e| DetectorError::Weights {
            path: w.display().to_string(),
            detail: e.to_string(),
        })?;
        let mut manifest = manifest.clone();
        manifest.format = FORMAT_VERSION;
        manifest.config = self.config.clone();
        manifest.params = self.params;
        let text =
            serde_json::to_string_pretty(&manifest).map_err(|e| DetectorError::Manifest {
                path: m.display().to_string(),
                detail: e.to_string(),
            })?;
        std::fs::write(&m, text).map_err(|e| DetectorError::Manifest {
            path: m.display().to_string(),
            detail: e.to_string(),
        })
    }

    /// The network input (B, 1, side, side) for `images`: `1 - v`, obstacles bright.
    pub fn input(&self, images: &[&GrayImage]) -> Result<Tensor, DetectorError> {
        let side = self.config.image_side;
        let mut data = Vec::with_capacity(images.len() * side * side);
        for img in images {
            if img.side != side || img.pixels.len() != side * side {
                return Err(DetectorError::ImageSize {
                    got: img.side,
                    want: side,
                });
            }
            data.extend(img.pixels.iter().map(|v| 1.0 - v));
        }
        Ok(Tensor::from_vec(
            data,
            (images.len(), 1, side, side),
            &Device::Cpu,
        )?)
    }

    /// Detections per image with `params` (eval mode).
    pub fn detect_batch_with(
        &self,
        images: &[&GrayImage],
        params: &DetectParams,
    ) -> Result<Vec<Vec<Detection>>, DetectorError> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let x = self.input(images)?;
        let outputs = self.net.forward_t(&x, false)?;
        Ok(decode(&outputs, &self.config, params.conf)?
            .into_iter()
            .map(|c| nms(c, params.iou, params.max_det))
            .collect())
    }

    /// Detections in one image with the detector's own settings.
    pub fn detect(&self, image: &GrayImage) -> Result<Vec<Detection>, DetectorError> {
        Ok(self
            .detect_batch_with(&[image], &self.params)?
            .pop()
            .unwrap_or_default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x: f64, y: f64, s: f64) -> Detection {
        Detection {
            bbox: BBox::from_xywh(x, y, 4.0, 4.0),
            score: s,
            class: 0,
        }
    }

    #[test]
    fn nms_keeps_the_best_of_overlapping_boxes() {
        // Three boxes: a and b overlap with IoU 12/20 = 0.6 (shifted by 1 px), c is apart.
        let a = det(10.0, 10.0, 0.9);
        let b = det(11.0, 10.0, 0.95);
        let c = det(30.0, 30.0, 0.5);
        let kept = nms(vec![a, b, c], 0.45, 100);
        assert_eq!(kept, vec![b, c]);
        // Above the overlap threshold both survive.
        assert_eq!(nms(vec![a, b, c], 0.7, 100).len(), 3);
        // max_det caps, best first.
        assert_eq!(nms(vec![a, b, c], 0.7, 2), vec![b, a]);
        // Other classes never suppress each other.
        let mut a2 = a;
        a2.class = 1;
        assert_eq!(nms(vec![a2, b], 0.45, 100).len(), 2);
    }

    #[test]
    fn box_centres_map_to_world_metres() {
        let f = Footprint::new(Vector2::zeros(), 4.0);
        // Obstacle at (1.0, -2.0), radius 0.25 m: pixel centre (40, 48), 4 px across.
        let boxes = gt_boxes([(Vector2::new(1.0, -2.0), 0.25)], &f);
        assert_eq!(boxes[0], BBox::from_xywh(38.0, 46.0, 4.0, 4.0));
        let d = Detection {
            bbox: boxes[0],
            score: 1.0,
            class: 0,
        };
        let p = positions(&[d], &f);
        assert!((p[0] - Vector2::new(1.0, -2.0)).norm() < 1e-12);
        // Top-left pixel's centre is (-4 + 1/16, 4 - 1/16).
        let d = Detection {
            bbox: BBox::from_xywh(0.0, 0.0, 1.0, 1.0),
            ..d
        };
        let p = positions(&[d], &f);
        assert!((p[0] - Vector2::new(-3.9375, 3.9375)).norm() < 1e-12);
        // An offset footprint shifts the world positions.
        let g = Footprint::new(Vector2::new(2.0, 1.0), 4.0);
        let p = positions(
            &[Detection {
                bbox: boxes[0],
                ..d
            }],
            &g,
        );
        assert!((p[0] - Vector2::new(3.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn decode_follows_yolov5() {
        let cfg = DetectorConfig::default();
        let no = cfg.outputs_per_anchor();
        // All logits 0 except one anchor (level 0, anchor 1, cell (gx 3, gy 5)) with a high
        // objectness: sigmoid(0) = 0.5 gives xy = (0.5 + cell) stride, wh = anchor.
        let mut outs = Vec::new();
        for l in 0..2 {
            let g = cfg.grid(l);
            let mut v = vec![0f32; 3 * no * g * g];
            for a in 0..3 {
                for cell in 0..g * g {
                    v[(a * no + 4) * g * g + cell] = -20.0;
                }
            }
            if l == 0 {
                v[(no + 4) * g * g + 5 * g + 3] = 3.0;
                v[(no + 2) * g * g + 5 * g + 3] = 1.0;
            }
            outs.push(Tensor::from_vec(v, (1, 3 * no, g, g), &Device::Cpu).unwrap());
        }
        let d = decode(&outs, &cfg, 0.25).unwrap();
        assert_eq!(d[0].len(), 1);
        let b = d[0][0].bbox;
        let s = 1.0 / (1.0 + (-1.0f64).exp());
        assert!((b.center() - Vector2::new(14.0, 22.0)).norm() < 1e-9);
        assert!((b.width() - (2.0 * s).powi(2) * 4.0).abs() < 1e-9);
        assert!((b.height() - 4.0).abs() < 1e-9);
        assert!((d[0][0].score - 1.0 / (1.0 + (-3.0f64).exp())).abs() < 1e-9);
    }

    #[test]
    fn a_stride_2_network_outputs_grids_of_32_and_16_and_folds_exactly() {
        let cfg = DetectorConfig::with_strides([2, 4]);
        cfg.validate().unwrap();
        let mut det = Detector::new(cfg.clone(), 5).unwrap();
        let img = GrayImage::filled(64, 1.0);
        let x = det.input(&[&img, &img]).unwrap();
        let plain = det.net.forward_t(&x, false).unwrap();
        let dims: Vec<Vec<usize>> = plain.iter().map(|t| t.dims().to_vec()).collect();
        assert_eq!(dims, vec![vec![2, 15, 32, 32], vec![2, 15, 16, 16]]);
        det.net.fold_batch_norm().unwrap();
        let folded = det.net.forward_t(&x, false).unwrap();
        for (a, b) in plain.iter().zip(&folded) {
            let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
            assert!(a
                .iter()
                .zip(&b)
                .all(|(p, q)| (p - q).abs() <= 1e-4 * (1.0 + p.abs())));
        }
    }

    #[test]
    fn folding_batch_norm_changes_no_output_and_forbids_training() {
        let stem = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/detector/detector");
        let (plain, _) = Detector::load(&stem).unwrap();
        let (folded, _) = Detector::load_for_inference(&stem).unwrap();
        // A few obstacles on an empty scene (the network's input is the inverted image).
        let mut img = GrayImage::filled(64, 1.0);
        for (r0, c0) in [(10, 12), (30, 40), (50, 20), (33, 44)] {
            for r in r0..r0 + 4 {
                for c in c0..c0 + 4 {
                    img.set(c, r, 0.0);
                }
            }
        }
        let x = plain.input(&[&img]).unwrap();
        let a = plain.net.forward_t(&x, false).unwrap();
        let b = folded.net.forward_t(&x, false).unwrap();
        for (a, b) in a.iter().zip(&b) {
            let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
            let worst = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs() / (1.0 + p.abs()))
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "folded outputs differ by {worst}");
        }
        let (p, q) = (plain.detect(&img).unwrap(), folded.detect(&img).unwrap());
        assert_eq!(p.len(), 4, "{p:?}");
        assert_eq!(p.len(), q.len());
        for (p, q) in p.iter().zip(&q) {
            assert!(
                (p.bbox.center() - q.bbox.center()).norm() < 1e-4,
                "{p:?} vs {q:?}"
            );
            assert!((p.score - q.score).abs() < 1e-5, "{p:?} vs {q:?}");
        }
        let err = folded.net.forward_t(&x, true).unwrap_err().to_string();
        assert!(err.contains("folded for inference"), "{err}");
    }

    #[test]
    fn save_load_round_trip_and_bad_files() {
        let dir = std::env::temp_dir().join(format!("detector-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let stem = dir.join("det");
        let mut d = Detector::new(DetectorConfig::default(), 3).unwrap();
        d.params.conf = 0.01;
        let mut img = GrayImage::filled(64, 1.0);
        for r in 20..24 {
            for c in 30..34 {
                img.set(c, r, 0.0);
            }
        }
        let mut m = DetectorManifest::new(d.config.clone());
        m.metrics = serde_json::json!({"map50": 0.5});
        d.save(&stem, &m).unwrap();
        let (e, m2) = Detector::load(&stem).unwrap();
        assert_eq!(m2.metrics, m.metrics);
        assert_eq!(m2.params.conf, 0.01);
        assert_eq!(d.detect(&img).unwrap(), e.detect(&img).unwrap());
        // Same seed, same network; another seed, another.
        let x = d.input(&[&img]).unwrap();
        let out = |d: &Detector| -> Vec<f32> {
            d.net.forward_t(&x, false).unwrap()[0]
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        assert_eq!(
            out(&Detector::new(DetectorConfig::default(), 3).unwrap()),
            out(&d)
        );
        assert_ne!(
            out(&Detector::new(DetectorConfig::default(), 4).unwrap()),
            out(&d)
        );
        assert!(matches!(
            d.detect(&GrayImage::filled(32, 1.0)),
            Err(DetectorError::ImageSize { got: 32, want: 64 })
        ));

        let (w, mp) = detector_paths(&stem);
        std::fs::write(&w, b"not safetensors").unwrap();
        let err = Detector::load(&stem).err().unwrap();
        assert!(matches!(err, DetectorError::Weights { .. }), "{err}");
        assert!(err.to_string().contains("det.safetensors"), "{err}");
        std::fs::remove_file(&w).unwrap();
        assert!(matches!(
            Detector::load(&stem),
            Err(DetectorError::Weights { .. })
        ));
        let mut bad = m.clone();
        bad.config.strides = [8, 16];
        std::fs::write(&mp, serde_json::to_string(&bad).unwrap()).unwrap();
        assert!(matches!(
            Detector::load(&stem),
            Err(DetectorError::Incompatible { .. })
        ));
        std::fs::write(&mp, "{ not json").unwrap();
        assert!(matches!(
            Detector::load(&stem),
            Err(DetectorError::Manifest { .. })
        ));
        std::fs::remove_file(&mp).unwrap();
        let err = Detector::load(&stem).err().unwrap();
        assert!(matches!(err, DetectorError::Manifest { .. }));
        assert!(err.to_string().contains("det.json"), "{err}");
        // A manifest for a wider network than the weights: a shape error naming the file.
        let d2 = Detector::new(DetectorConfig::default(), 1).unwrap();
        d2.save(&stem, &m).unwrap();
        let mut wide = m.clone();
        wide.config.widths = [16, 32, 64, 256];
        std::fs::write(&mp, serde_json::to_string(&wide).unwrap()).unwrap();
        assert!(matches!(
            Detector::load(&stem),
            Err(DetectorError::Weights { .. })
        ));
    }
}
