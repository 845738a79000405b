//! Detection metrics: IoU, COCO mAP (pycocotools' `COCOeval` for one category, area range
//! "all", maxDets 100), precision and recall at a score threshold, YOLOv5's confusion matrix,
//! and COCO JSON export.
//!
//! COCO AP, as pycocotools computes it (cocoeval.py `evaluateImg`, `accumulate`,
//! `summarize`):
//! 1. Per image, detections sorted by score (stable), the best 100 kept. For each IoU
//!    threshold t in 0.50:0.05:0.95, detections in that order take the ground-truth box of
//!    highest IoU >= t among those not yet taken (greedy; a later box wins an exact IoU
//!    tie).
//! 2. Over all images (in image order) the detections are sorted by score (stable);
//!    cumulative TP and FP give recall `TP / nGT` and precision `TP / (TP + FP + eps)`.
//! 3. Precision is made monotone from the right (the envelope); at each of the 101 recall
//!    points 0:0.01:1 the precision of the first detection reaching that recall (0 if none).
//! 4. AP = mean over the recall points; mAP@0.5 = AP at t = 0.5; mAP@0.5:0.95 = mean over
//!    the ten thresholds. Without any ground truth both are -1 (pycocotools' "undefined").
//!
//! Everything here is one category (obstacle): classes are not compared.

use super::{BBox, Detection};
use serde::{Deserialize, Serialize};

/// COCO's IoU of two boxes given as [x, y, w, h] (pycocotools `bbIou`, non-crowd).
pub fn iou_xywh(d: [f64; 4], g: [f64; 4]) -> f64 {
    let w = (d[0] + d[2]).min(g[0] + g[2]) - d[0].max(g[0]);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (d[1] + d[3]).min(g[1] + g[3]) - d[1].max(g[1]);
    if h <= 0.0 {
        return 0.0;
    }
    let i = w * h;
    let u = d[2] * d[3] + g[2] * g[3] - i;
    i / u
}

/// numpy's `linspace(start, stop, num)`, bit for bit (`i * step + start`, last = stop).
fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    let step = (stop - start) / (num - 1) as f64;
    (0..num)
        .map(|i| {
            if i == num - 1 {
                stop
            } else {
                i as f64 * step + start
            }
        })
        .collect()
}

/// COCO's IoU thresholds 0.50:0.05:0.95.
pub fn iou_thresholds() -> Vec<f64> {
    linspace(0.5, 0.95, 10)
}

/// COCO's 101 recall points 0:0.01:1.
pub fn recall_points() -> Vec<f64> {
    linspace(0.0, 1.0, 101)
}

/// Ground truth and detections of one image.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalImage {
    pub gt: Vec<BBox>,
    pub dets: Vec<Detection>,
}

/// COCO summary of a set of images.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CocoStats {
    /// mAP@0.5:0.95 (pycocotools `stats[0]`).
    pub map50_95: f64,
    /// mAP@0.5 (`stats[1]`).
    pub map50: f64,
    /// AP per IoU threshold.
    pub ap: Vec<f64>,
    /// Final recall per IoU threshold (at most 100 detections per image).
    pub recall: Vec<f64>,
}

/// Maximum detections per image that COCO's summary uses.
pub const MAX_DETS: usize = 100;

/// Score-ordered indices (stable), truncated to `max`.
fn by_score(dets: &[Detection], max: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..dets.len()).collect();
    idx.sort_by(|&a, &b| dets[b].score.total_cmp(&dets[a].score));
    idx.truncate(max);
    idx
}

/// For each of `dets` in `order`, whether it matches a ground-truth box at IoU >= `t`
/// (pycocotools' greedy matching).
fn match_image(gt: &[BBox], dets: &[Detection], order: &[usize], t: f64) -> Vec<bool> {
    let mut taken = vec![false; gt.len()];
    order
        .iter()
        .map(|&d| {
            let mut best = t.min(1.0 - 1e-10);
            let mut m = None;
            for (g, gb) in gt.iter().enumerate() {
                if taken[g] {
                    continue;
                }
                let iou = iou_xywh(dets[d].bbox.xywh(), gb.xywh());
                if iou < best {
                    continue;
                }
                best = iou;
                m = Some(g);
            }
            if let Some(g) = m {
                taken[g] = true;
            }
            m.is_some()
        })
        .collect()
}

/// COCO mAP of `images` (in image-id order).
pub fn coco_map(images: &[EvalImage]) -> CocoStats {
    let thresholds = iou_thresholds();
    let rec_points = recall_points();
    let n_gt: usize = images.iter().map(|i| i.gt.len()).sum();
    // (score, matched per threshold) for every kept detection, image by image.
    let mut rows: Vec<(f64, Vec<bool>)> = Vec::new();
    for img in images {
        let order = by_score(&img.dets, MAX_DETS);
        let per_t: Vec<Vec<bool>> = thresholds
            .iter()
            .map(|&t| match_image(&img.gt, &img.dets, &order, t))
            .collect();
        for (k, &d) in order.iter().enumerate() {
            rows.push((img.dets[d].score, per_t.iter().map(|m| m[k]).collect()));
        }
    }
    if n_gt == 0 {
        return CocoStats {
            map50_95: -1.0,
            map50: -1.0,
            ap: vec![-1.0; thresholds.len()],
            recall: vec![-1.0; thresholds.len()],
        };
    }
    // Stable sort by score over the concatenation (numpy's mergesort of -score).
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by(|&a, &b| rows[b].0.total_cmp(&rows[a].0));
    let mut ap = Vec::with_capacity(thresholds.len());
    let mut recall = Vec::with_capacity(thresholds.len());
    let mut all = Vec::with_capacity(thresholds.len() * rec_points.len());
    for t in 0..thresholds.len() {
        let (mut tp, mut fp) = (0usize, 0usize);
        let mut rc = Vec::with_capacity(order.len());
        let mut pr = Vec::with_capacity(order.len());
        for &i in &order {
            if rows[i].1[t] {
                tp += 1;
            } else {
                fp += 1;
            }
            rc.push(tp as f64 / n_gt as f64);
            pr.push(tp as f64 / (fp as f64 + tp as f64 + f64::EPSILON));
        }
        recall.push(rc.last().copied().unwrap_or(0.0));
        for i in (1..pr.len()).rev() {
            if pr[i] > pr[i - 1] {
                pr[i - 1] = pr[i];
            }
        }
        let q: Vec<f64> = rec_points
            .iter()
            .map(|&r| {
                // numpy searchsorted(side = "left"): first index with rc >= r.
                let k = rc.partition_point(|&v| v < r);
                pr.get(k).copied().unwrap_or(0.0)
            })
            .collect();
        ap.push(q.iter().sum::<f64>() / q.len() as f64);
        all.extend(q);
    }
    CocoStats {
        map50_95: all.iter().sum::<f64>() / all.len() as f64,
        map50: ap[0],
        ap,
        recall,
    }
}

/// Detection counts at one score threshold.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Counts {
    pub tp: usize,
    pub fp: usize,
    pub fn_: usize,
}

impl Counts {
    /// TP / (TP + FP); 1 when nothing was detected and nothing was there, 0 when nothing
    /// was detected but something was.
    pub fn precision(&self) -> f64 {
        if self.tp + self.fp == 0 {
            if self.fn_ == 0 {
                1.0
            } else {
                0.0
            }
        } else {
            self.tp as f64 / (self.tp + self.fp) as f64
        }
    }

    /// TP / (TP + FN); 1 without ground truth.
    pub fn recall(&self) -> f64 {
        if self.tp + self.fn_ == 0 {
            1.0
        } else {
            self.tp as f64 / (self.tp + self.fn_) as f64
        }
    }
}

/// Counts of detections with a score >= `conf`, matched greedily by score at IoU >= `iou`
/// (the COCO matching of one threshold).
pub fn counts_at(images: &[EvalImage], conf: f64, iou: f64) -> Counts {
    let mut c = Counts::default();
    for img in images {
        let order: Vec<usize> = by_score(&img.dets, usize::MAX)
            .into_iter()
            .filter(|&d| img.dets[d].score >= conf)
            .collect();
        let m = match_image(&img.gt, &img.dets, &order, iou);
        let tp = m.iter().filter(|v| **v).count();
        c.tp += tp;
        c.fp += m.len() - tp;
        c.fn_ += img.gt.len() - tp;
    }
    c
}

/// YOLOv5's confusion matrix for one class plus background: `matrix[pred][true]`, index 0
/// obstacle, 1 background. [0][0] matched obstacles, [1][0] missed obstacles (predicted
/// background), [0][1] detections of nothing (true background); [1][1] is not defined for
/// detection and stays 0.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ConfusionMatrix {
    pub matrix: [[u64; 2]; 2],
}

impl ConfusionMatrix {
    /// Adds one image: detections with a score above `conf`; pairs with IoU above `iou`;
    /// each detection keeps its best pair, then each ground truth its best (YOLOv5's two
    /// unique passes). Detections without a pair count as background false positives in
    /// every image (YOLOv5 v6.0 skipped them when an image had no pair at all).
    pub fn add(&mut self, gt: &[BBox], dets: &[Detection], conf: f64, iou: f64) {
        let dets: Vec<&Detection> = dets.iter().filter(|d| d.score > conf).collect();
        let mut pairs: Vec<(usize, usize, f64)> = Vec::new();
        for (g, gb) in gt.iter().enumerate() {
            for (d, db) in dets.iter().enumerate() {
                let v = gb.iou(&db.bbox);
                if v > iou {
                    pairs.push((g, d, v));
                }
            }
        }
        pairs.sort_by(|a, b| b.2.total_cmp(&a.2));
        let mut det_seen = vec![false; dets.len()];
        let per_det: Vec<(usize, usize, f64)> = pairs
            .into_iter()
            .filter(|p| !std::mem::replace(&mut det_seen[p.1], true))
            .collect();
        let mut gt_seen = vec![false; gt.len()];
        let matches: Vec<(usize, usize, f64)> = per_det
            .into_iter()
            .filter(|p| !std::mem::replace(&mut gt_seen[p.0], true))
            .collect();
        for g in 0..gt.len() {
            if matches.iter().any(|m| m.0 == g) {
                self.matrix[0][0] += 1;
            } else {
                self.matrix[1][0] += 1;
            }
        }
        for d in 0..dets.len() {
            if !matches.iter().any(|m| m.1 == d) {
                self.matrix[0][1] += 1;
            }
        }
    }

    /// Columns normalised to sum 1 (YOLOv5's plot): [pred][true] fractions of each true
    /// class; a column without counts is 0.
    pub fn normalised(&self) -> [[f64; 2]; 2] {
        let m = &self.matrix;
        let col = |t: usize| (m[0][t] + m[1][t]) as f64;
        let f = |p: usize, t: usize| {
            if col(t) > 0.0 {
                m[p][t] as f64 / col(t)
            } else {
                0.0
            }
        };
        [[f(0, 0), f(0, 1)], [f(1, 0), f(1, 1)]]
    }
}

/// COCO ground-truth file (`instances_*.json` layout, boxes only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoGt {
    pub images: Vec<CocoImage>,
    pub annotations: Vec<CocoAnnotation>,
    pub categories: Vec<CocoCategory>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoImage {
    pub id: u64,
    pub width: usize,
    pub height: usize,
    pub file_name: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    /// [x, y, w, h] in pixels.
    pub bbox: [f64; 4],
    pub area: f64,
    pub iscrowd: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoCategory {
    pub id: u64,
    pub name: String,
}

/// One detection in COCO's results format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoDet {
    pub image_id: u64,
    pub category_id: u64,
    /// [x, y, w, h] in pixels.
    pub bbox: [f64; 4],
    pub score: f64,
}

/// COCO category id of the obstacle class.
pub const OBSTACLE_CATEGORY: u64 = 1;

/// Ground truth of images `(id, file name, boxes)` of side `side` as COCO JSON data.
pub fn coco_gt(images: &[(u64, String, Vec<BBox>)], side: usize) -> CocoGt {
    let mut annotations = Vec::new();
    for (id, _, boxes) in images {
        for b in boxes {
            annotations.push(CocoAnnotation {
                id: annotations.len() as u64 + 1,
                image_id: *id,
                category_id: OBSTACLE_CATEGORY,
                bbox: b.xywh(),
                area: b.area(),
                iscrowd: 0,
            });
        }
    }
    CocoGt {
        images: images
            .iter()
            .map(|(id, name, _)| CocoImage {
                id: *id,
                width: side,
                height: side,
                file_name: name.clone(),
            })
            .collect(),
        annotations,
        categories: vec![CocoCategory {
            id: OBSTACLE_CATEGORY,
            name: super::CLASS_NAMES[0].into(),
        }],
    }
}

/// Detections of images `(id, detections)` in COCO's results format.
pub fn coco_dets(images: &[(u64, Vec<Detection>)]) -> Vec<CocoDet> {
    images
        .iter()
        .flat_map(|(id, dets)| {
            dets.iter().map(|d| CocoDet {
                image_id: *id,
                category_id: OBSTACLE_CATEGORY + d.class as u64,
                bbox: d.bbox.xywh(),
                score: d.score,
            })
        })
        .collect()
}

/// The images of COCO data in ascending id order (pycocotools' order), each with its ground
/// truth and detections in file order.
pub fn from_coco(gt: &CocoGt, dets: &[CocoDet]) -> Vec<EvalImage> {
    let mut ids: Vec<u64> = gt.images.iter().map(|i| i.id).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.iter()
        .map(|&id| EvalImage {
            gt: gt
                .annotations
                .iter()
                .filter(|a| a.image_id == id)
                .map(|a| BBox::from_xywh(a.bbox[0], a.bbox[1], a.bbox[2], a.bbox[3]))
                .collect(),
            dets: dets
                .iter()
                .filter(|d| d.image_id == id)
                .map(|d| Detection {
                    bbox: BBox::from_xywh(d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3]),
                    score: d.score,
                    class: 0,
                })
                .collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: f64, y: f64) -> BBox {
        BBox::from_xywh(x, y, 4.0, 4.0)
    }

    fn d(x: f64, y: f64, s: f64) -> Detection {
        Detection {
            bbox: b(x, y),
            score: s,
            class: 0,
        }
    }

    #[test]
    fn iou_by_hand() {
        assert_eq!(iou_xywh([0.0, 0.0, 4.0, 4.0], [0.0, 0.0, 4.0, 4.0]), 1.0);
        // Shift by 1: 12 / 20.
        assert!((iou_xywh([0.0, 0.0, 4.0, 4.0], [1.0, 0.0, 4.0, 4.0]) - 0.6).abs() < 1e-15);
        // Corner overlap 2x2: 4 / 28.
        assert!((iou_xywh([0.0, 0.0, 4.0, 4.0], [2.0, 2.0, 4.0, 4.0]) - 4.0 / 28.0).abs() < 1e-15);
        // Touching edges: 0.
        assert_eq!(iou_xywh([0.0, 0.0, 4.0, 4.0], [4.0, 0.0, 4.0, 4.0]), 0.0);
        assert_eq!(iou_thresholds().len(), 10);
        assert_eq!(recall_points()[100], 1.0);
    }

    #[test]
    fn map_of_hand_made_cases() {
        // Perfect: every AP is 1.
        let perfect = vec![EvalImage {
            gt: vec![b(0.0, 0.0), b(10.0, 10.0)],
            dets: vec![d(0.0, 0.0, 0.9), d(10.0, 10.0, 0.8)],
        }];
        let s = coco_map(&perfect);
        assert!((s.map50 - 1.0).abs() < 1e-12 && (s.map50_95 - 1.0).abs() < 1e-12);
        // One of two found, no false positive: precision 1 up to recall 0.5, so 51 of the
        // 101 recall points have precision 1.
        let half = vec![EvalImage {
            gt: vec![b(0.0, 0.0), b(10.0, 10.0)],
            dets: vec![d(0.0, 0.0, 0.9)],
        }];
        assert!((coco_map(&half).map50 - 51.0 / 101.0).abs() < 1e-12);
        // A false positive ranked above the true one: precision 1/2 at recall 1 (envelope
        // 0.5 everywhere).
        let fp_first = vec![EvalImage {
            gt: vec![b(0.0, 0.0)],
            dets: vec![d(30.0, 30.0, 0.9), d(0.0, 0.0, 0.5)],
        }];
        assert!((coco_map(&fp_first).map50 - 0.5).abs() < 1e-12);
        // Ranked below: no effect on AP.
        let fp_last = vec![EvalImage {
            gt: vec![b(0.0, 0.0)],
            dets: vec![d(30.0, 30.0, 0.1), d(0.0, 0.0, 0.5)],
        }];
        assert!((coco_map(&fp_last).map50 - 1.0).abs() < 1e-12);
        // A box shifted by 1 px (IoU 0.6) is a hit at 0.5, 0.55, 0.6 and a miss above:
        // mAP@0.5:0.95 = 3 / 10.
        let shifted = vec![EvalImage {
            gt: vec![b(0.0, 0.0)],
            dets: vec![d(1.0, 0.0, 0.7)],
        }];
        let s = coco_map(&shifted);
        assert!((s.map50 - 1.0).abs() < 1e-12);
        assert!((s.map50_95 - 0.3).abs() < 1e-12, "{s:?}");
        // No ground truth anywhere: undefined, -1 as in pycocotools.
        let none = vec![EvalImage {
            gt: vec![],
            dets: vec![d(1.0, 0.0, 0.7)],
        }];
        assert_eq!(coco_map(&none).map50, -1.0);
        // Duplicates: the second detection of the same object is a false positive.
        let dup = vec![EvalImage {
            gt: vec![b(0.0, 0.0)],
            dets: vec![d(0.0, 0.0, 0.9), d(0.0, 0.0, 0.8)],
        }];
        let c = counts_at(&dup, 0.5, 0.5);
        assert_eq!((c.tp, c.fp, c.fn_), (1, 1, 0));
        assert!((coco_map(&dup).map50 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn precision_recall_and_confusion_matrix() {
        let images = vec![
            EvalImage {
                gt: vec![b(0.0, 0.0), b(10.0, 10.0), b(20.0, 20.0)],
                dets: vec![d(0.0, 0.0, 0.9), d(11.0, 10.0, 0.6), d(40.0, 40.0, 0.7)],
            },
            EvalImage {
                gt: vec![],
                dets: vec![d(5.0, 50.0, 0.8), d(50.0, 5.0, 0.1)],
            },
        ];
        // At 0.5: TP 2 (the shifted box has IoU 0.6), FP 2 (40,40 and 5,50), FN 1.
        let c = counts_at(&images, 0.5, 0.5);
        assert_eq!((c.tp, c.fp, c.fn_), (2, 2, 1));
        assert!((c.precision() - 0.5).abs() < 1e-12 && (c.recall() - 2.0 / 3.0).abs() < 1e-12);
        // At 0.65 the shifted one drops out.
        let c = counts_at(&images, 0.65, 0.5);
        assert_eq!((c.tp, c.fp, c.fn_), (1, 2, 2));
        let mut cm = ConfusionMatrix::default();
        for i in &images {
            cm.add(&i.gt, &i.dets, 0.25, 0.5);
        }
        // Image 2 has no ground truth: its detection above 0.25 is a background FP.
        assert_eq!(cm.matrix, [[2, 2], [1, 0]]);
        let n = cm.normalised();
        assert!((n[0][0] - 2.0 / 3.0).abs() < 1e-12 && n[0][1] == 1.0);
        // A detection overlapping two objects counts for the closer one only.
        let mut cm = ConfusionMatrix::default();
        cm.add(&[b(0.0, 0.0), b(1.0, 0.0)], &[d(0.8, 0.0, 0.9)], 0.25, 0.5);
        assert_eq!(cm.matrix, [[1, 0], [1, 0]]);
    }

    #[test]
    fn coco_json_round_trip() {
        let gt = coco_gt(
            &[
                (1, "a.png".into(), vec![b(0.0, 0.0)]),
                (2, "b.png".into(), vec![]),
            ],
            64,
        );
        let dets = coco_dets(&[(1, vec![d(1.0, 0.0, 0.7)]), (2, vec![d(9.0, 9.0, 0.2)])]);
        let text = serde_json::to_string(&gt).unwrap();
        assert!(text.contains("\"name\":\"obstacle\""));
        let back: CocoGt = serde_json::from_str(&text).unwrap();
        assert_eq!(back, gt);
        let images = from_coco(&back, &dets);
        assert_eq!(images.len(), 2);
        assert_eq!(images[0].gt, vec![b(0.0, 0.0)]);
        assert_eq!(images[1].dets.len(), 1);
        assert_eq!(gt.annotations[0].area, 16.0);
    }
}
