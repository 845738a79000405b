//! `swarm eval detector`: the trained obstacle detector on the held-out test scenes
//! (paper Figures 10-12), its position estimates in metres, the comparison with the
//! classical connected-components extractor, and the COCO JSON export.
//!
//! Writes under `--out` (PNG with a CSV beside each figure):
//! - `fig10-confusion.png/.csv`: confusion matrix (obstacle vs background, YOLOv5's rule
//!   on the deployed detections: score above the threshold (`--conf`, default the
//!   manifest's), the detector's NMS, pairs above IoU 0.5) pooled over the transmitted
//!   conditions without sensor noise; the CSV also has each condition's counts.
//! - `fig11-training.png/.csv`: mAP@0.5, mAP@0.5:0.95, precision and recall per epoch
//!   on the validation scenes (from the training CSV), noise-free vs AWGN.
//! - `fig12-sensor-noise.png/.csv`: mAP@0.5:0.95 per epoch with and without sensor noise.
//! - `position-error.png/.csv`: error of the estimated obstacle positions (m; mean and 95th
//!   percentile of matched obstacles, plus misses and false estimates) vs SNR, detector and
//!   classical, AWGN and Rayleigh.
//! - `comparison.csv` (+ the table printed): detector vs classical per condition.
//! - `gt.json`, `dets-<condition>.json`: COCO ground truth of the test scenes (image id =
//!   index + 1) and the detector's detections (every candidate above 0.001, as mAP uses).
//! - `summary.json`: everything above in one file.

use crate::detector::train::{
    detect_all, images_under, layout_indices, metrics_of, pick, scenes, scheme_reconstruction,
    Condition, ConditionMetrics, DetectorTrainArgs, Reconstruct, Scene, SensorNoise,
};
use crate::plot::{line_chart, register_font, ChartSpec, Curve};
use anyhow::{Context, Result};
use follower::detector::metrics::{coco_dets, coco_gt, ConfusionMatrix};
use follower::detector::{positions, BBox, Detection, Detector};
use follower::extract::extract_obstacles;
use ipc_types::config::ChannelKind;
use ipc_types::{Footprint, GrayImage, SwarmConfig};
use nalgebra::Vector2;
use plotters::prelude::*;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Settings of `swarm eval detector`.
#[derive(clap::Args, Debug, Clone)]
pub struct DetectorEvalArgs {
    /// Detector stem (`<stem>.safetensors` + `<stem>.json`).
    #[arg(long, default_value = "models/detector/detector")]
    pub detector: PathBuf,
    /// The training's per-epoch CSV (Figures 11 and 12).
    #[arg(long, default_value = "results/detector/training/detector.csv")]
    pub training_csv: PathBuf,
    /// Test scenes (from the training's test seed range, which it never saw).
    #[arg(long, default_value_t = 300)]
    pub test_images: usize,
    /// Conditions of the comparison table and the COCO export.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "clean,awgn-m2db,awgn-0db,awgn-5db,awgn-10db,rayleigh-5db,clean-sensor,awgn-5db-sensor"
    )]
    pub conditions: Vec<String>,
    /// SNRs (dB) of the position-error curves (AWGN and Rayleigh each).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "-2,0,2,5,10,15",
        allow_negative_numbers = true
    )]
    pub snr_db: Vec<f64>,
    /// An estimate within this distance (m) of a true obstacle can be its estimate.
    #[arg(long, default_value_t = 0.5)]
    pub match_radius: f64,
    /// Score threshold of the confusion matrix, precision/recall and positions (default:
    /// the manifest's deployment threshold).
    #[arg(long)]
    pub conf: Option<f64>,
    /// Broadcast scheme of the reconstructions: raw or semantic (default: the training's).
    #[arg(long)]
    pub scheme: Option<String>,
    /// Share of wall-layout test scenes. A quarter by default, whatever the training's
    /// mix (detectors trained on a quarter and on half wall scenes meet the same 300 test
    /// scenes); every metric is also reported per layout.
    #[arg(long, default_value = "0.25")]
    pub wall_fraction: Option<f64>,
    /// Threads for candle and the kernels.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Output directory.
    #[arg(long, default_value = "results/detector")]
    pub out: PathBuf,
}

/// Position error statistics of one method and condition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PositionStats {
    pub method: String,
    pub condition: String,
    /// Obstacles in the test scenes.
    pub obstacles: usize,
    /// Obstacles with an estimate within the match radius (one-to-one, nearest first).
    pub matched: usize,
    /// Estimates with no obstacle.
    pub false_estimates: usize,
    /// Error of the matched estimates (m): mean and 95th percentile (nearest rank).
    pub mean_m: f64,
    pub p95_m: f64,
}

/// Matches estimates to true positions one-to-one, nearest pairs first, within `radius`;
/// returns the matched distances and the number of unmatched estimates.
pub fn match_positions(
    truth: &[Vector2<f64>],
    est: &[Vector2<f64>],
    radius: f64,
) -> (Vec<f64>, usize) {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, t) in truth.iter().enumerate() {
        for (j, e) in est.iter().enumerate() {
            let d = (t - e).norm();
            if d <= radius {
                pairs.push((d, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut ti, mut ej) = (vec![false; truth.len()], vec![false; est.len()]);
    let mut dists = Vec::new();
    for (d, i, j) in pairs {
        if !ti[i] && !ej[j] {
            ti[i] = true;
            ej[j] = true;
            dists.push(d);
        }
    }
    (dists, ej.iter().filter(|m| !**m).count())
}

/// Mean and nearest-rank 95th percentile (NaN for none).
pub fn mean_p95(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let k = ((0.95 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    (v.iter().sum::<f64>() / v.len() as f64, v[k])
}

fn position_stats(
    method: &str,
    condition: &str,
    scenes: &[Scene],
    estimates: &[Vec<Vector2<f64>>],
    radius: f64,
) -> PositionStats {
    let mut all = Vec::new();
    let (mut obstacles, mut false_estimates) = (0, 0);
    for (s, est) in scenes.iter().zip(estimates) {
        let truth: Vec<Vector2<f64>> = s.obstacles.iter().map(|o| o.0).collect();
        obstacles += truth.len();
        let (d, f) = match_positions(&truth, est, radius);
        all.extend(d);
        false_estimates += f;
    }
    let (mean_m, p95_m) = mean_p95(&all);
    PositionStats {
        method: method.into(),
        condition: condition.into(),
        obstacles,
        matched: all.len(),
        false_estimates,
        mean_m,
        p95_m,
    }
}

/// The classical extractor's obstacles as detections (score 1, box = centre +- radius).
fn classical(cfg: &SwarmConfig, fp: &Footprint, img: &GrayImage) -> Vec<Detection> {
    let mpp = fp.metres_per_pixel();
    extract_obstacles(
        img,
        fp,
        cfg.extraction.threshold,
        cfg.extraction.min_component_pixels,
    )
    .into_iter()
    .map(|o| {
        let uv = fp.world_to_pixel(o.center);
        let d = 2.0 * o.radius / mpp;
        Detection {
            bbox: BBox::from_cxcywh(uv.x, uv.y, d, d),
            score: 1.0,
            class: 0,
        }
    })
    .collect()
}

/// One row of the comparison table.
#[derive(Debug, Clone, Serialize)]
pub struct ComparisonRow {
    pub method: String,
    /// The scenes it is over: `all`, `scattered` or `wall`.
    pub layout: String,
    #[serde(flatten)]
    pub metrics: ConditionMetrics,
    pub position: PositionStats,
    /// Mean time per frame (ms) at batch 1.
    pub ms_per_frame: f64,
}

struct MethodResult {
    row: ComparisonRow,
    /// The same over the scattered scenes and over the wall scenes alone.
    by_layout: Vec<ComparisonRow>,
    confusion: ConfusionMatrix,
    /// The confusion matrix over each layout's scenes alone.
    confusion_by_layout: Vec<(&'static str, ConfusionMatrix)>,
    /// mAP-setting detections (detector) for the COCO export.
    dets: Vec<Vec<Detection>>,
}

fn evaluate_condition(
    cfg: &SwarmConfig,
    det: &Detector,
    scenes: &[Scene],
    cond: &Condition,
    recon: &mut Reconstruct,
    noise: &SensorNoise,
    radius: f64,
) -> Result<[MethodResult; 2]> {
    let fp = *leader::broadcaster::camera(cfg).footprint();
    let name = cond.name();
    let images = images_under(scenes, cond, recon, noise)?;
    let (dets, deployed) = detect_all(det, &images)?;
    let metrics = metrics_of(&name, scenes, &dets, &deployed);
    // Timing as deployed: batch 1, one image at a time.
    let t0 = Instant::now();
    for img in &images {
        std::hint::black_box(det.detect(img)?);
    }
    let det_ms = t0.elapsed().as_secs_f64() * 1e3 / images.len().max(1) as f64;
    let est: Vec<Vec<Vector2<f64>>> = deployed.iter().map(|d| positions(d, &fp)).collect();
    let mut cm = ConfusionMatrix::default();
    for (s, d) in scenes.iter().zip(&deployed) {
        cm.add(&s.boxes, d, f64::NEG_INFINITY, 0.5);
    }
    let layouts = layout_indices(scenes);
    let confusion_of =
        |dets: &[Vec<Detection>], conf: f64| -> Vec<(&'static str, ConfusionMatrix)> {
            layouts
                .iter()
                .map(|(layout, keep)| {
                    let mut m = ConfusionMatrix::default();
                    for &i in keep {
                        m.add(&scenes[i].boxes, &dets[i], conf, 0.5);
                    }
                    (*layout, m)
                })
                .collect()
        };
    let t0 = Instant::now();
    let cdets: Vec<Vec<Detection>> = images.iter().map(|i| classical(cfg, &fp, i)).collect();
    let cl_ms = t0.elapsed().as_secs_f64() * 1e3 / images.len().max(1) as f64;
    let cest: Vec<Vec<Vector2<f64>>> = cdets.iter().map(|d| positions(d, &fp)).collect();
    let mut ccm = ConfusionMatrix::default();
    for (s, d) in scenes.iter().zip(&cdets) {
        ccm.add(&s.boxes, d, 0.5, 0.5);
    }
    // The same metrics over each layout's scenes alone, from the same detections.
    let split = |method: &str,
                 map_dets: &[Vec<Detection>],
                 deployed: &[Vec<Detection>],
                 est: &[Vec<Vector2<f64>>],
                 ms: f64|
     -> Vec<ComparisonRow> {
        layouts
            .iter()
            .map(|(layout, keep)| {
                let sc = pick(scenes, keep);
                ComparisonRow {
                    method: method.into(),
                    layout: layout.to_string(),
                    metrics: metrics_of(&name, &sc, &pick(map_dets, keep), &pick(deployed, keep)),
                    position: position_stats(method, &name, &sc, &pick(est, keep), radius),
                    ms_per_frame: ms,
                }
            })
            .collect()
    };
    let det_by_layout = split("detector", &dets, &deployed, &est, det_ms);
    let cl_by_layout = split("classical", &cdets, &cdets, &cest, cl_ms);
    Ok([
        MethodResult {
            row: ComparisonRow {
                method: "detector".into(),
                layout: "all".into(),
                metrics,
                position: position_stats("detector", &name, scenes, &est, radius),
                ms_per_frame: det_ms,
            },
            by_layout: det_by_layout,
            confusion: cm,
            confusion_by_layout: confusion_of(&deployed, f64::NEG_INFINITY),
            dets,
        },
        MethodResult {
            row: ComparisonRow {
                method: "classical".into(),
                layout: "all".into(),
                metrics: metrics_of(&name, scenes, &cdets, &cdets),
                position: position_stats("classical", &name, scenes, &cest, radius),
                ms_per_frame: cl_ms,
            },
            by_layout: cl_by_layout,
            confusion: ccm,
            confusion_by_layout: confusion_of(&cdets, 0.5),
            dets: cdets,
        },
    ])
}

/// The training CSV as rows of column -> value.
fn read_csv(path: &Path) -> Result<Vec<HashMap<String, String>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .with_context(|| format!("{}: empty", path.display()))?
        .split(',')
        .map(String::from)
        .collect();
    Ok(lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect())
}

/// Points of a [`Curve`]: (x, y, error half-width).
type Points = Vec<(f64, f64, f64)>;

/// The layout a training-CSV row is over (`all` in CSVs from before the layout split).
fn row_layout(r: &HashMap<String, String>) -> &str {
    r.get("layout").map_or("all", String::as_str)
}

/// Curves `metric` vs epoch of the CSV rows over `layout`'s scenes, one per condition
/// accepted by `keep`; the label names the layout unless it is `all`.
fn epoch_curves(
    rows: &[HashMap<String, String>],
    metric: &str,
    label: &str,
    layout: &str,
    keep: &dyn Fn(&Condition) -> bool,
) -> Vec<Curve> {
    let label = if layout == "all" {
        label.to_string()
    } else {
        format!("{label} {layout}")
    };
    let mut by: Vec<(String, Points)> = Vec::new();
    for r in rows.iter().filter(|r| row_layout(r) == layout) {
        let (Some(c), Some(e), Some(v)) = (r.get("condition"), r.get("epoch"), r.get(metric))
        else {
            continue;
        };
        let Ok(cond) = Condition::parse(c) else {
            continue;
        };
        if !keep(&cond) {
            continue;
        }
        let (Ok(e), Ok(v)) = (e.parse::<f64>(), v.parse::<f64>()) else {
            continue;
        };
        match by.iter_mut().find(|b| &b.0 == c) {
            Some(b) => b.1.push((e, v, 0.0)),
            None => by.push((c.clone(), vec![(e, v, 0.0)])),
        }
    }
    by.into_iter()
        .map(|(c, points)| Curve {
            label: format!("{label} {c}"),
            points,
        })
        .collect()
}

fn write_curves_csv(path: &Path, curves: &[(&str, &[Curve])]) -> Result<()> {
    let mut f = csv::Writer::from_path(path).with_context(|| format!("{}", path.display()))?;
    f.write_record(["panel", "curve", "epoch", "value"])?;
    for (panel, cs) in curves {
        for c in cs.iter() {
            for p in &c.points {
                f.write_record([
                    panel.to_string(),
                    c.label.to_string(),
                    p.0.to_string(),
                    format!("{:.6}", p.1),
                ])?;
            }
        }
    }
    f.flush()?;
    Ok(())
}

/// Figures 11 and 12 from the training CSV; returns the written files.
pub fn training_figures(csv: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    let rows = read_csv(csv)?;
    let no_sensor_awgn_or_clean =
        |c: &Condition| !c.sensor && matches!(c.channel, None | Some((ChannelKind::Awgn, _)));
    let keep = &no_sensor_awgn_or_clean;
    let mut map_curves = epoch_curves(&rows, "map50", "mAP@0.5", "all", keep);
    map_curves.extend(epoch_curves(&rows, "map50_95", "mAP@0.5:0.95", "all", keep));
    let mut pr_curves = epoch_curves(&rows, "precision", "precision", "all", keep);
    pr_curves.extend(epoch_curves(&rows, "recall", "recall", "all", keep));
    // (c): mAP@0.5 over each layout's scenes alone (training CSVs from before the split
    // have none: the panel is then left out).
    let mut layout_curves = epoch_curves(&rows, "map50", "mAP@0.5", "scattered", keep);
    layout_curves.extend(epoch_curves(&rows, "map50", "mAP@0.5", "wall", keep));
    let f11 = out.join("fig11-training.png");
    {
        let height = if layout_curves.is_empty() { 600 } else { 1200 };
        let root = BitMapBackend::new(&f11, (1500, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(600);
        let (a, b) = top.split_horizontally(750);
        line_chart(
            &a,
            &ChartSpec {
                title: "(a) validation mAP per epoch",
                x_desc: "epoch",
                y_desc: "mAP",
                y_range: Some((0.0, 1.02)),
            },
            &map_curves,
        )
        .map_err(anyhow::Error::msg)?;
        line_chart(
            &b,
            &ChartSpec {
                title: "(b) validation precision and recall per epoch",
                x_desc: "epoch",
                y_desc: "precision / recall",
                y_range: Some((0.0, 1.02)),
            },
            &pr_curves,
        )
        .map_err(anyhow::Error::msg)?;
        if !layout_curves.is_empty() {
            line_chart(
                &bottom,
                &ChartSpec {
                    title: "(c) validation mAP@0.5 per epoch, scattered and wall scenes apart",
                    x_desc: "epoch",
                    y_desc: "mAP@0.5",
                    y_range: Some((0.0, 1.02)),
                },
                &layout_curves,
            )
            .map_err(anyhow::Error::msg)?;
        }
        root.present()?;
    }
    write_curves_csv(
        &out.join("fig11-training.csv"),
        &[
            ("map", &map_curves),
            ("precision_recall", &pr_curves),
            ("map_by_layout", &layout_curves),
        ],
    )?;
    // Figure 12: every condition that has a sensor-noise twin, with and without.
    let names: Vec<String> = rows
        .iter()
        .filter_map(|r| r.get("condition").cloned())
        .collect();
    let twins = |c: &Condition| {
        let mut other = *c;
        other.sensor = !c.sensor;
        names.contains(&other.name())
    };
    let f12_curves: Vec<Curve> = ["all", "scattered", "wall"]
        .into_iter()
        .flat_map(|layout| epoch_curves(&rows, "map50_95", "mAP@0.5:0.95", layout, &twins))
        .collect();
    let f12 = out.join("fig12-sensor-noise.png");
    {
        let root = BitMapBackend::new(&f12, (900, 600)).into_drawing_area();
        root.fill(&WHITE)?;
        line_chart(
            &root,
            &ChartSpec {
                title:
                    "mAP@0.5:0.95 with and without sensor background noise (all, scattered, wall)",
                x_desc: "epoch",
                y_desc: "mAP@0.5:0.95",
                y_range: Some((0.0, 1.02)),
            },
            &f12_curves,
        )
        .map_err(anyhow::Error::msg)?;
        root.present()?;
    }
    write_curves_csv(
        &out.join("fig12-sensor-noise.csv"),
        &[("map50_95", &f12_curves)],
    )?;
    Ok(vec![f11, f12])
}

/// Figure 10: the 2x2 confusion matrix, columns normalised (YOLOv5's plot), counts beside.
pub fn draw_confusion(cm: &ConfusionMatrix, title: &str, path: &Path) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (640, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = cm.normalised();
    let labels = ["obstacle", "background"];
    let (x0, y0, cell) = (170i32, 110i32, 200i32);
    root.draw(&Text::new(
        title.to_string(),
        (20, 20),
        ("sans-serif", 22).into_font(),
    ))?;
    root.draw(&Text::new(
        "true",
        (x0 + cell - 20, y0 - 45),
        ("sans-serif", 18).into_font(),
    ))?;
    root.draw(&Text::new(
        "predicted",
        (10, y0 + cell - 10),
        ("sans-serif", 18).into_font(),
    ))?;
    for (t, label) in labels.iter().enumerate() {
        root.draw(&Text::new(
            *label,
            (x0 + t as i32 * cell + 50, y0 - 22),
            ("sans-serif", 16).into_font(),
        ))?;
        root.draw(&Text::new(
            *label,
            (x0 - 95, y0 + t as i32 * cell + cell / 2 + 25),
            ("sans-serif", 16).into_font(),
        ))?;
    }
    for (p, row) in n.iter().enumerate() {
        for (t, &v) in row.iter().enumerate() {
            // Blues: white to dark blue.
            let c = RGBColor(
                (247.0 - v * 239.0) as u8,
                (251.0 - v * 203.0) as u8,
                (255.0 - v * 148.0) as u8,
            );
            let (x, y) = (x0 + t as i32 * cell, y0 + p as i32 * cell);
            root.draw(&Rectangle::new([(x, y), (x + cell, y + cell)], c.filled()))?;
            root.draw(&Rectangle::new([(x, y), (x + cell, y + cell)], BLACK))?;
            let ink = if v > 0.5 { WHITE } else { BLACK };
            let defined = !(p == 1 && t == 1);
            let text = if defined {
                format!("{v:.3}")
            } else {
                "-".into()
            };
            root.draw(&Text::new(
                text,
                (x + 70, y + 80),
                ("sans-serif", 26).into_font().color(&ink),
            ))?;
            if defined {
                root.draw(&Text::new(
                    format!("n = {}", cm.matrix[p][t]),
                    (x + 70, y + 115),
                    ("sans-serif", 16).into_font().color(&ink),
                ))?;
            }
        }
    }
    root.present()?;
    Ok(())
}

fn draw_positions(rows: &[(PositionStats, ChannelKind, f64)], path: &Path) -> Result<()> {
    let root = BitMapBackend::new(path, (1500, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let (a, b) = root.split_horizontally(750);
    for (area, stat, title) in [
        (&a, 0usize, "(a) mean position error"),
        (&b, 1, "(b) 95th percentile position error"),
    ] {
        let mut curves: Vec<Curve> = Vec::new();
        for (s, kind, snr) in rows {
            let label = format!(
                "{} {}",
                s.method,
                match kind {
                    ChannelKind::Awgn => "AWGN",
                    ChannelKind::Rayleigh => "Rayleigh",
                }
            );
            let v = if stat == 0 { s.mean_m } else { s.p95_m };
            match curves.iter_mut().find(|c| c.label == label) {
                Some(c) => c.points.push((*snr, v, 0.0)),
                None => curves.push(Curve {
                    label,
                    points: vec![(*snr, v, 0.0)],
                }),
            }
        }
        line_chart(
            area,
            &ChartSpec {
                title,
                x_desc: "SNR (dB)",
                y_desc: "error of matched obstacles (m)",
                y_range: None,
            },
            &curves,
        )
        .map_err(anyhow::Error::msg)?;
    }
    root.present()?;
    Ok(())
}

/// Everything `swarm eval detector` computes.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub detector: String,
    pub test_scene_seeds: [u64; 2],
    pub conf: f64,
    pub comparison: Vec<ComparisonRow>,
    /// The same over the scattered scenes and over the wall scenes alone.
    pub comparison_by_layout: Vec<ComparisonRow>,
    pub confusion_pooled: ConfusionMatrix,
    pub confusion_conditions: Vec<String>,
    pub positions: Vec<PositionStats>,
}

/// Runs the evaluation with the reconstruction `recon`; returns the summary and the
/// markdown comparison table.
pub fn evaluate(
    args: &DetectorEvalArgs,
    cfg: &SwarmConfig,
    recon: &mut Reconstruct,
) -> Result<(EvalSummary, Vec<String>)> {
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // As the followers run it: BatchNorm folded (outputs within 1e-4 of the trained form).
    let (mut det, manifest) = Detector::load_for_inference(&args.detector)?;
    let conf = args.conf.unwrap_or(det.params.conf);
    anyhow::ensure!((0.0..1.0).contains(&conf), "--conf must be in [0, 1)");
    det.params.conf = conf;
    anyhow::ensure!(
        args.wall_fraction.is_none_or(|w| (0.0..=1.0).contains(&w)),
        "--wall-fraction must be in [0, 1]"
    );
    let targs: DetectorTrainArgs = serde_json::from_value(manifest.training["args"].clone())
        .unwrap_or_else(|_| DetectorTrainArgs::defaults());
    // The training's test range: never generated by the training, which chose its epoch and
    // threshold on validation scenes of their own (`SceneSeeds`).
    let test_first = targs.scene_seeds().test;
    let n = args.test_images;
    anyhow::ensure!(
        (1..=1_000_000).contains(&n),
        "--test-images must be in 1..=1000000, got {n}"
    );
    let noise = SensorNoise {
        sigma: targs.sensor_sigma,
        specks: targs.sensor_specks,
    };
    let test = scenes(
        cfg,
        test_first,
        n,
        (targs.min_obstacles, targs.max_obstacles),
        args.wall_fraction.unwrap_or(targs.wall_fraction),
    )?;
    let conditions: Vec<Condition> = args
        .conditions
        .iter()
        .map(|c| Condition::parse(c))
        .collect::<Result<_>>()?;

    // COCO ground truth, shared by every condition's detections.
    let gt = coco_gt(
        &test
            .iter()
            .enumerate()
            .map(|(i, s)| {
                (
                    i as u64 + 1,
                    format!("scene-{}.png", s.seed),
                    s.boxes.clone(),
                )
            })
            .collect::<Vec<_>>(),
        det.config.image_side,
    );
    std::fs::write(out.join("gt.json"), serde_json::to_string(&gt)?)?;

    let mut comparison = Vec::new();
    let mut by_layout = Vec::new();
    // Pooled over the channel conditions: all scenes, then each layout's.
    let mut pooled = ConfusionMatrix::default();
    let mut pooled_by_layout: Vec<(&'static str, ConfusionMatrix)> = Vec::new();
    let mut pooled_names = Vec::new();
    let mut cm_csv = csv::Writer::from_path(out.join("fig10-confusion.csv"))?;
    cm_csv.write_record([
        "condition",
        "method",
        "layout",
        "tp",
        "fn_pred_background",
        "fp_true_background",
    ])?;
    for cond in &conditions {
        let name = cond.name();
        let [d, c] = evaluate_condition(cfg, &det, &test, cond, recon, &noise, args.match_radius)?;
        let ids: Vec<(u64, Vec<Detection>)> = d
            .dets
            .iter()
            .enumerate()
            .map(|(i, v)| (i as u64 + 1, v.clone()))
            .collect();
        std::fs::write(
            out.join(format!("dets-{name}.json")),
            serde_json::to_string(&coco_dets(&ids))?,
        )?;
        for m in [&d, &c] {
            let all = std::iter::once(("all", &m.confusion));
            for (layout, cm) in all.chain(m.confusion_by_layout.iter().map(|(l, c)| (*l, c))) {
                let x = cm.matrix;
                cm_csv.write_record([
                    name.to_string(),
                    m.row.method.to_string(),
                    layout.to_string(),
                    x[0][0].to_string(),
                    x[1][0].to_string(),
                    x[0][1].to_string(),
                ])?;
            }
        }
        if cond.channel.is_some() && !cond.sensor {
            let add = |into: &mut ConfusionMatrix, from: &ConfusionMatrix| {
                for p in 0..2 {
                    for t in 0..2 {
                        into.matrix[p][t] += from.matrix[p][t];
                    }
                }
            };
            add(&mut pooled, &d.confusion);
            for (layout, cm) in &d.confusion_by_layout {
                match pooled_by_layout.iter_mut().find(|(l, _)| l == layout) {
                    Some((_, p)) => add(p, cm),
                    None => pooled_by_layout.push((layout, *cm)),
                }
            }
            pooled_names.push(name.clone());
        }
        comparison.push(d.row);
        comparison.push(c.row);
        by_layout.extend(d.by_layout);
        by_layout.extend(c.by_layout);
    }
    let x = pooled.matrix;
    cm_csv.write_record([
        "pooled".to_string(),
        "detector".to_string(),
        "all".to_string(),
        x[0][0].to_string(),
        x[1][0].to_string(),
        x[0][1].to_string(),
    ])?;
    draw_confusion(
        &pooled,
        &format!("Detector confusion matrix ({})", pooled_names.join(", ")),
        &out.join("fig10-confusion.png"),
    )?;
    for (layout, cm) in &pooled_by_layout {
        let x = cm.matrix;
        cm_csv.write_record([
            "pooled".to_string(),
            "detector".to_string(),
            layout.to_string(),
            x[0][0].to_string(),
            x[1][0].to_string(),
            x[0][1].to_string(),
        ])?;
        draw_confusion(
            cm,
            &format!(
                "Detector confusion matrix, {layout} scenes ({})",
                pooled_names.join(", ")
            ),
            &out.join(format!("fig10-confusion-{layout}.png")),
        )?;
    }

    // Position error vs SNR, both channels, both methods.
    let mut pos_rows = Vec::new();
    for kind in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
        for &snr in &args.snr_db {
            let cond = Condition::channel(kind, snr);
            let [d, c] =
                evaluate_condition(cfg, &det, &test, &cond, recon, &noise, args.match_radius)?;
            pos_rows.push((d.row.position, kind, snr));
            pos_rows.push((c.row.position, kind, snr));
        }
    }
    cm_csv.flush()?;
    let mut pcsv = csv::Writer::from_path(out.join("position-error.csv"))?;
    pcsv.write_record([
        "method",
        "channel",
        "snr_db",
        "obstacles",
        "matched",
        "false_estimates",
        "mean_m",
        "p95_m",
    ])?;
    for (s, kind, snr) in &pos_rows {
        pcsv.write_record([
            s.method.to_string(),
            match kind {
                ChannelKind::Awgn => "awgn",
                ChannelKind::Rayleigh => "rayleigh",
            }
            .to_string(),
            snr.to_string(),
            s.obstacles.to_string(),
            s.matched.to_string(),
            s.false_estimates.to_string(),
            format!("{:.5}", s.mean_m),
            format!("{:.5}", s.p95_m),
        ])?;
    }
    pcsv.flush()?;
    if !pos_rows.is_empty() {
        draw_positions(&pos_rows, &out.join("position-error.png"))?;
    }

    let mut ccsv = csv::Writer::from_path(out.join("comparison.csv"))?;
    ccsv.write_record([
        "method",
        "layout",
        "condition",
        "images",
        "precision",
        "recall",
        "map50",
        "map50_95",
        "obstacles",
        "matched",
        "false_estimates",
        "position_mean_m",
        "position_p95_m",
        "ms_per_frame",
    ])?;
    let mut table = vec![
        "| method | scenes | condition | precision | recall | mAP@0.5 | mAP@0.5:0.95 | position error mean / p95 (m) | missed | false | ms/frame |".to_string(),
        "|---|---|---|---|---|---|---|---|---|---|---|".to_string(),
    ];
    for r in comparison.iter().chain(&by_layout) {
        let (m, p) = (&r.metrics, &r.position);
        ccsv.write_record([
            r.method.to_string(),
            r.layout.to_string(),
            m.condition.to_string(),
            m.images.to_string(),
            format!("{:.5}", m.precision),
            format!("{:.5}", m.recall),
            format!("{:.5}", m.map50),
            format!("{:.5}", m.map50_95),
            p.obstacles.to_string(),
            p.matched.to_string(),
            p.false_estimates.to_string(),
            format!("{:.5}", p.mean_m),
            format!("{:.5}", p.p95_m),
            format!("{:.4}", r.ms_per_frame),
        ])?;
        table.push(format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} / {:.3} | {} | {} | {:.2} |",
            r.method,
            r.layout,
            m.condition,
            m.precision,
            m.recall,
            m.map50,
            m.map50_95,
            p.mean_m,
            p.p95_m,
            p.obstacles - p.matched,
            p.false_estimates,
            r.ms_per_frame
        ));
    }
    ccsv.flush()?;
    if args.training_csv.exists() {
        training_figures(&args.training_csv, out)?;
    } else {
        eprintln!(
            "{} not found: Figures 11 and 12 skipped",
            args.training_csv.display()
        );
    }
    let summary = EvalSummary {
        detector: args.detector.display().to_string(),
        test_scene_seeds: [test_first, test_first + n as u64],
        conf,
        comparison,
        comparison_by_layout: by_layout,
        confusion_pooled: pooled,
        confusion_conditions: pooled_names,
        positions: pos_rows.into_iter().map(|r| r.0).collect(),
    };
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok((summary, table))
}

/// `swarm eval detector`: runs [`evaluate`] with the `--scheme` reconstructions (default:
/// the training's) and prints the comparison table. Sets the thread count itself.
pub fn run(args: &DetectorEvalArgs, cfg: &SwarmConfig) -> Result<()> {
    nn::set_threads(args.threads)?;
    let manifest = follower::detector::DetectorManifest::read(&args.detector)?;
    let scheme = args.scheme.clone().unwrap_or_else(|| {
        manifest.training["args"]["scheme"]
            .as_str()
            .unwrap_or("raw")
            .to_string()
    });
    let (_, table) = nn::install(|| {
        let mut recon = scheme_reconstruction(cfg, &scheme)?;
        evaluate(args, cfg, recon.as_mut())
    })?;
    for l in table {
        println!("{l}");
    }
    println!("results in {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::train::raw_reconstruction;

    #[test]
    fn position_matching_and_percentiles_by_hand() {
        let truth = [Vector2::new(0.0, 0.0), Vector2::new(2.0, 0.0)];
        let est = [
            Vector2::new(0.1, 0.0),
            Vector2::new(2.0, 0.3),
            Vector2::new(0.05, 0.0),
            Vector2::new(5.0, 5.0),
        ];
        let (d, f) = match_positions(&truth, &est, 0.5);
        // Nearest first: (0, 0.05) then (2, 0.3); 0.1 and (5, 5) are false.
        assert_eq!(d.len(), 2);
        assert!((d[0] - 0.05).abs() < 1e-12 && (d[1] - 0.3).abs() < 1e-12);
        assert_eq!(f, 2);
        let (m, p) = mean_p95(&(1..=20).map(|i| i as f64).collect::<Vec<_>>());
        assert_eq!((m, p), (10.5, 19.0));
        assert!(mean_p95(&[]).0.is_nan());
    }

    #[test]
    fn evaluation_writes_every_file() {
        let cfg = SwarmConfig::default_config();
        let dir = std::env::temp_dir().join(format!("eval-detector-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // An untrained detector: the files and their shapes are what is tested.
        let det = Detector::new(Default::default(), 2).unwrap();
        let mut m = follower::detector::DetectorManifest::new(det.config.clone());
        // Scattered scenes: the classical extractor cannot split a wall's bar.
        let targs = DetectorTrainArgs {
            wall_fraction: 0.0,
            ..DetectorTrainArgs::defaults()
        };
        m.training = serde_json::json!({ "args": targs });
        let stem = dir.join("det");
        det.save(&stem, &m).unwrap();
        let csv = dir.join("train.csv");
        std::fs::write(
            &csv,
            format!(
                "{}\n0,1,1e-3,0.1,0.01,0,1.0,clean,all,3,0.5,0.4,0.3,0.1\n0,1,1e-3,0.1,0.01,0,1.0,clean,wall,1,0.4,0.3,0.2,0.1\n0,1,1e-3,0.1,0.01,0,1.0,awgn-5db,all,3,0.4,0.3,0.2,0.1\n0,1,1e-3,0.1,0.01,0,1.0,awgn-5db-sensor,all,3,0.3,0.3,0.1,0.05\n1,2,1e-3,0.1,0.01,0,1.0,clean,all,3,0.6,0.5,0.4,0.2\n1,2,1e-3,0.1,0.01,0,1.0,clean,wall,1,0.5,0.4,0.3,0.2\n1,2,1e-3,0.1,0.01,0,1.0,awgn-5db,all,3,0.5,0.4,0.3,0.2\n1,2,1e-3,0.1,0.01,0,1.0,awgn-5db-sensor,all,3,0.4,0.4,0.2,0.1\n",
                crate::csv::header::<crate::detector::train::EpochCsvRow>().unwrap()
            ),
        )
        .unwrap();
        let args = DetectorEvalArgs {
            detector: stem,
            training_csv: csv,
            test_images: 3,
            conditions: vec!["clean".into(), "awgn-0db".into()],
            snr_db: vec![0.0, 10.0],
            match_radius: 0.5,
            conf: None,
            scheme: None,
            wall_fraction: None,
            threads: 2,
            out: dir.join("out"),
        };
        let (s, table) = evaluate(&args, &cfg, &mut raw_reconstruction()).unwrap();
        // Three test scenes (of the training's test range), two conditions x two methods.
        assert_eq!(s.comparison.len(), 4);
        assert_eq!(s.comparison[0].metrics.images, 3);
        assert_eq!(s.positions.len(), 8);
        assert_eq!(table.len(), 10, "header, all scenes, then by layout");
        // Only scattered scenes: the split has one layout, equal to the whole.
        assert_eq!(s.comparison_by_layout.len(), 4);
        for (all, part) in s.comparison.iter().zip(&s.comparison_by_layout) {
            assert_eq!(
                (all.layout.as_str(), part.layout.as_str()),
                ("all", "scattered")
            );
            assert_eq!(all.method, part.method);
            // Through Debug: an untrained detector's empty errors are NaN, and NaN != NaN.
            assert_eq!(format!("{:?}", all.metrics), format!("{:?}", part.metrics));
            assert_eq!(
                format!("{:?}", all.position),
                format!("{:?}", part.position)
            );
        }
        // The classical extractor finds every obstacle of a clean image at its centre.
        let cl = &s.comparison[1];
        assert_eq!(cl.method, "classical");
        assert_eq!(cl.position.matched, cl.position.obstacles);
        assert!(cl.position.p95_m < 0.1, "{:?}", cl.position);
        for f in [
            "gt.json",
            "dets-clean.json",
            "dets-awgn-0db.json",
            "fig10-confusion.png",
            "fig10-confusion.csv",
            "fig11-training.png",
            "fig11-training.csv",
            "fig12-sensor-noise.png",
            "fig12-sensor-noise.csv",
            "position-error.png",
            "position-error.csv",
            "comparison.csv",
            "summary.json",
        ] {
            assert!(dir.join("out").join(f).exists(), "{f} missing");
        }
        let gt: follower::detector::metrics::CocoGt =
            serde_json::from_str(&std::fs::read_to_string(dir.join("out/gt.json")).unwrap())
                .unwrap();
        assert_eq!(gt.images.len(), 3);
        let f12 = std::fs::read_to_string(dir.join("out/fig12-sensor-noise.csv")).unwrap();
        assert!(
            f12.contains("awgn-5db-sensor") && !f12.contains("clean"),
            "{f12}"
        );
        // Every scene here is scattered: the scattered split equals the whole, and no wall
        // figure is drawn.
        let f10 = std::fs::read_to_string(dir.join("out/fig10-confusion.csv")).unwrap();
        let pooled = |layout: &str| {
            f10.lines()
                .find(|l| l.starts_with(&format!("pooled,detector,{layout},")))
                .map(|l| l.splitn(4, ',').nth(3).unwrap().to_string())
        };
        assert_eq!(pooled("scattered"), pooled("all"), "{f10}");
        assert!(pooled("all").is_some() && pooled("wall").is_none(), "{f10}");
        assert!(dir.join("out/fig10-confusion-scattered.png").exists());
        assert!(!dir.join("out/fig10-confusion-wall.png").exists());
        // Figure 11's third panel holds the wall rows, and only those.
        let f11 = std::fs::read_to_string(dir.join("out/fig11-training.csv")).unwrap();
        let by_layout: Vec<&str> = f11
            .lines()
            .filter(|l| l.starts_with("map_by_layout,"))
            .collect();
        assert_eq!(by_layout.len(), 2, "{f11}");
        assert!(
            by_layout.iter().all(|l| l.contains("mAP@0.5 wall clean")),
            "{f11}"
        );
        assert!(f11.contains("map,mAP@0.5 clean,1,0.400000"), "{f11}");
        // KEEP_EVAL=1 keeps the files for a look at the figures.
        if std::env::var_os("KEEP_EVAL").is_none() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}
