//! YOLOv5's training loss (utils/loss.py `ComputeLoss`), for the detector's two output
//! strides.
//!
//! `L = B (g_box L_box + g_obj L_obj + g_cls L_cls)`, B the batch size:
//! - **Targets** ([`build_targets`]): per stride, a ground-truth box (in grid units) is
//!   assigned to every anchor whose width and height ratios satisfy `max(r, 1/r) < anchor_t`
//!   (4.0), in its own cell and the two neighbouring cells nearest to its centre (left or
//!   right, up or down; only when the centre is more than one cell from that border).
//! - **Box**: `L_box = mean over assignments of (1 - CIoU(pred, target))`, with the
//!   prediction `xy = 2 sigmoid(t_xy) - 0.5` (cell-relative), `wh = (2 sigmoid(t_wh))^2
//!   anchor`.
//! - **Objectness**: BCE over every anchor and cell against 0, or at assigned ones the
//!   detached CIoU clamped at 0 (YOLOv5's `gr = 1`; a cell assigned twice keeps the last
//!   write, as PyTorch's indexed assignment does); summed over strides with the per-stride
//!   `balance` ([4.0, 1.0]: YOLOv5's list for other than three levels, first two entries).
//! - **Class**: BCE of the class logits against one-hot targets, only with more than one
//!   class (YOLOv5 skips it for one class; this detector then has no class logits at all).
//!
//! Gains: YOLOv5's hyp.scratch (box 0.05, obj 1.0, cls 0.5) rescaled as train.py does:
//! box x 3 / nl, cls x nc / 80 x 3 / nl, obj x 3 / nl x (cells / cells of a 640 image). train.py
//! writes the last factor as `(imgsz / 640)^2`, which is the ratio of grid cells for its
//! strides 8/16/32; with strides 4 and 8 the same ratio of cells is `((64/4)^2 + (64/8)^2) /
//! ((640/8)^2 + (640/16)^2 + (640/32)^2) = 320 / 8400`, so the objectness term keeps the
//! weight per cell it has in YOLOv5 (see [`LossConfig::yolov5`]).

use super::ops::{atan, bce_with_logits, sigmoid};
use super::{BBox, DetectorConfig};
use candle_core::{Device, Tensor};

/// Small constant of YOLOv5's `bbox_iou`.
pub const EPS: f64 = 1e-7;

/// One ground-truth object of a training batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Index of the image in the batch.
    pub image: usize,
    /// Class index.
    pub class: usize,
    /// Box in pixels.
    pub bbox: BBox,
}

/// Gains and assignment settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossConfig {
    pub box_gain: f64,
    pub obj_gain: f64,
    pub cls_gain: f64,
    /// Width/height ratio limit of an anchor match.
    pub anchor_t: f64,
    /// Objectness weight per output stride.
    pub balance: Vec<f64>,
}

impl LossConfig {
    /// YOLOv5's defaults rescaled to this detector (module docs).
    pub fn yolov5(cfg: &DetectorConfig) -> Self {
        let nl = cfg.strides.len() as f64;
        let cells: usize = (0..cfg.strides.len()).map(|l| cfg.grid(l).pow(2)).sum();
        let cells_640: usize = [8usize, 16, 32].iter().map(|s| (640 / s) * (640 / s)).sum();
        Self {
            box_gain: 0.05 * 3.0 / nl,
            obj_gain: 1.0 * 3.0 / nl * cells as f64 / cells_640 as f64,
            cls_gain: 0.5 * cfg.classes as f64 / 80.0 * 3.0 / nl,
            anchor_t: 4.0,
            balance: vec![4.0, 1.0],
        }
    }
}

/// One positive assignment at one stride.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Assignment {
    /// Image in the batch.
    pub image: usize,
    /// Anchor index at this stride.
    pub anchor: usize,
    /// Cell row and column.
    pub gj: usize,
    pub gi: usize,
    /// Target box in grid units: centre relative to the cell's corner, width, height.
    pub tbox: [f64; 4],
    /// The anchor in grid units.
    pub anchor_wh: [f64; 2],
    /// Target class.
    pub class: usize,
}

/// YOLOv5's target assignment at one stride (grid `gh` x `gw`, anchors in grid units), in
/// its order: offsets (own cell, left, up, right, down), then anchors, then targets.
pub fn build_targets(
    targets: &[Target],
    stride: f64,
    gh: usize,
    gw: usize,
    anchors: &[[f64; 2]],
    anchor_t: f64,
) -> Vec<Assignment> {
    const G: f64 = 0.5;
    let offsets = [(0.0, 0.0), (G, 0.0), (0.0, G), (-G, 0.0), (0.0, -G)];
    let mut out = Vec::new();
    for (k, &(ox, oy)) in offsets.iter().enumerate() {
        for (a, anc) in anchors.iter().enumerate() {
            for t in targets {
                let c = t.bbox.center();
                let (gx, gy) = (c.x / stride, c.y / stride);
                let (w, h) = (t.bbox.width() / stride, t.bbox.height() / stride);
                let (rw, rh) = (w / anc[0], h / anc[1]);
                if rw.max(1.0 / rw).max(rh.max(1.0 / rh)) >= anchor_t {
                    continue;
                }
                let (gxi, gyi) = (gw as f64 - gx, gh as f64 - gy);
                let use_it = match k {
                    0 => true,
                    1 => gx % 1.0 < G && gx > 1.0,
                    2 => gy % 1.0 < G && gy > 1.0,
                    3 => gxi % 1.0 < G && gxi > 1.0,
                    _ => gyi % 1.0 < G && gyi > 1.0,
                };
                if !use_it {
                    continue;
                }
                // `.long()` truncates towards zero; then clamp to the grid (in place, so the
                // box offset below uses the clamped cell, as in YOLOv5).
                let gi = ((gx - ox).trunc().max(0.0) as usize).min(gw - 1);
                let gj = ((gy - oy).trunc().max(0.0) as usize).min(gh - 1);
                out.push(Assignment {
                    image: t.image,
                    anchor: a,
                    gj,
                    gi,
                    tbox: [gx - gi as f64, gy - gj as f64, w, h],
                    anchor_wh: *anc,
                    class: t.class,
                });
            }
        }
    }
    out
}

/// Complete IoU of two boxes given as (cx, cy, w, h), YOLOv5's formula and epsilons:
/// `IoU - (rho^2 / c^2 + v alpha)`, `v = 4 / pi^2 (atan(w2 / h2) - atan(w1 / h1))^2`,
/// `alpha = v / (v - IoU + 1 + eps)`.
pub fn ciou(b1: [f64; 4], b2: [f64; 4]) -> f64 {
    let (b1x1, b1x2) = (b1[0] - b1[2] / 2.0, b1[0] + b1[2] / 2.0);
    let (b1y1, b1y2) = (b1[1] - b1[3] / 2.0, b1[1] + b1[3] / 2.0);
    let (b2x1, b2x2) = (b2[0] - b2[2] / 2.0, b2[0] + b2[2] / 2.0);
    let (b2y1, b2y2) = (b2[1] - b2[3] / 2.0, b2[1] + b2[3] / 2.0);
    let inter =
        (b1x2.min(b2x2) - b1x1.max(b2x1)).max(0.0) * (b1y2.min(b2y2) - b1y1.max(b2y1)).max(0.0);
    let union = b1[2] * b1[3] + b2[2] * b2[3] - inter + EPS;
    let iou = inter / union;
    let cw = b1x2.max(b2x2) - b1x1.min(b2x1);
    let ch = b1y2.max(b2y2) - b1y1.min(b2y1);
    let c2 = cw * cw + ch * ch + EPS;
    let rho2 = ((b2x1 + b2x2 - b1x1 - b1x2).powi(2) + (b2y1 + b2y2 - b1y1 - b1y2).powi(2)) / 4.0;
    let v = 4.0 / std::f64::consts::PI.powi(2)
        * ((b2[2] / b2[3]).atan() - (b1[2] / b1[3]).atan()).powi(2);
    let alpha = v / (v - iou + (1.0 + EPS));
    iou - (rho2 / c2 + v * alpha)
}

/// [`ciou`] on tensors: predictions `p` and targets `t` (n, 4) as (cx, cy, w, h) -> (n).
/// Differentiable in `p` (alpha is detached, as in YOLOv5).
pub fn ciou_tensor(p: &Tensor, t: &Tensor) -> candle_core::Result<Tensor> {
    let col = |x: &Tensor, i: usize| x.narrow(1, i, 1)?.squeeze(1);
    let (x1, y1, w1, h1) = (col(p, 0)?, col(p, 1)?, col(p, 2)?, col(p, 3)?);
    let (x2, y2, w2, h2) = (col(t, 0)?, col(t, 1)?, col(t, 2)?, col(t, 3)?);
    let half = |v: &Tensor| v * 0.5;
    let (b1x1, b1x2) = ((&x1 - half(&w1)?)?, (&x1 + half(&w1)?)?);
    let (b1y1, b1y2) = ((&y1 - half(&h1)?)?, (&y1 + half(&h1)?)?);
    let (b2x1, b2x2) = ((&x2 - half(&w2)?)?, (&x2 + half(&w2)?)?);
    let (b2y1, b2y2) = ((&y2 - half(&h2)?)?, (&y2 + half(&h2)?)?);
    let iw = (b1x2.minimum(&b2x2)? - b1x1.maximum(&b2x1)?)?.relu()?;
    let ih = (b1y2.minimum(&b2y2)? - b1y1.maximum(&b2y1)?)?.relu()?;
    let inter = (iw * ih)?;
    let union = ((((&w1 * &h1)? + (&w2 * &h2)?)? - &inter)? + EPS)?;
    let iou = (&inter / union)?;
    let cw = (b1x2.maximum(&b2x2)? - b1x1.minimum(&b2x1)?)?;
    let ch = (b1y2.maximum(&b2y2)? - b1y1.minimum(&b2y1)?)?;
    let c2 = ((cw.sqr()? + ch.sqr()?)? + EPS)?;
    let dx = (((&b2x1 + &b2x2)? - &b1x1)? - &b1x2)?;
    let dy = (((&b2y1 + &b2y2)? - &b1y1)? - &b1y2)?;
    let rho2 = ((dx.sqr()? + dy.sqr()?)? * 0.25)?;
    let v = ((atan(&(&w2 / &h2)?)? - atan(&(&w1 / &h1)?)?)?.sqr()?
        * (4.0 / std::f64::consts::PI.powi(2)))?;
    let alpha = (&v / ((&v - &iou)? + (1.0 + EPS))?)?.detach();
    iou - ((rho2 / c2)? + (v * alpha)?)?
}

/// The loss of a batch and its parts (the parts after their gains, before the batch factor,
/// as YOLOv5 logs them).
pub struct Loss {
    /// `B (box + obj + cls)`, to differentiate.
    pub total: Tensor,
    pub box_loss: f64,
    pub obj_loss: f64,
    pub cls_loss: f64,
    /// Positive assignments over all strides.
    pub assignments: usize,
}

/// YOLOv5's loss of head `outputs` (one (B, na no, H, W) tensor per stride) against
/// `targets`.
pub fn compute_loss(
    outputs: &[Tensor],
    targets: &[Target],
    cfg: &DetectorConfig,
    lc: &LossConfig,
) -> candle_core::Result<Loss> {
    let dev = Device::Cpu;
    let na = cfg.anchors_per_level();
    let no = cfg.outputs_per_anchor();
    let nc = cfg.class_outputs();
    let batch = outputs[0].dim(0)?;
    let zero = || Tensor::zeros((), candle_core::DType::F32, &dev);
    let (mut lbox, mut lobj, mut lcls) = (zero()?, zero()?, zero()?);
    let mut assignments = 0;
    for (l, o) in outputs.iter().enumerate() {
        let (b, _, h, w) = o.dims4()?;
        let stride = cfg.strides[l] as f64;
        // (B, na, no, H, W) -> (B, na, H, W, no) -> rows of `no`.
        let flat = o
            .reshape((b, na, no, h, w))?
            .permute((0, 1, 3, 4, 2))?
            .contiguous()?
            .reshape((b * na * h * w, no))?;
        let anchors: Vec<[f64; 2]> = cfg.anchors[l]
            .iter()
            .map(|a| [a[0] / stride, a[1] / stride])
            .collect();
        let asg = build_targets(targets, stride, h, w, &anchors, lc.anchor_t);
        let mut tobj = vec![0f32; b * na * h * w];
        if !asg.is_empty() {
            assignments += asg.len();
            let rows: Vec<u32> = asg
                .iter()
                .map(|m| (((m.image * na + m.anchor) * h + m.gj) * w + m.gi) as u32)
                .collect();
            let n = rows.len();
            let sel = flat.index_select(&Tensor::new(rows.as_slice(), &dev)?, 0)?;
            let pxy = ((sigmoid(&sel.narrow(1, 0, 2)?)? * 2.0)? - 0.5)?;
            let anc: Vec<f32> = asg
                .iter()
                .flat_map(|m| [m.anchor_wh[0] as f32, m.anchor_wh[1] as f32])
                .collect();
            let anc = Tensor::from_vec(anc, (n, 2), &dev)?;
            let pwh = ((sigmoid(&sel.narrow(1, 2, 2)?)? * 2.0)?.sqr()? * anc)?;
            let pbox = Tensor::cat(&[&pxy, &pwh], 1)?;
            let tb: Vec<f32> = asg.iter().flat_map(|m| m.tbox.map(|v| v as f32)).collect();
            let tbox = Tensor::from_vec(tb, (n, 4), &dev)?;
            let iou = ciou_tensor(&pbox, &tbox)?;
            lbox = (lbox + (1.0 - &iou)?.mean_all()?)?;
            let iou_v: Vec<f32> = iou.to_vec1()?;
            for (r, v) in rows.iter().zip(iou_v) {
                tobj[*r as usize] = v.max(0.0);
            }
            if nc > 0 {
                let mut t = vec![0f32; n * nc];
                for (i, m) in asg.iter().enumerate() {
                    t[i * nc + m.class] = 1.0;
                }
                let t = Tensor::from_vec(t, (n, nc), &dev)?;
                lcls = (lcls + bce_with_logits(&sel.narrow(1, 5, nc)?, &t)?.mean_all()?)?;
            }
        }
        let tobj = Tensor::from_vec(tobj, b * na * h * w, &dev)?;
        let obj = bce_with_logits(&flat.narrow(1, 4, 1)?.squeeze(1)?, &tobj)?.mean_all()?;
        lobj = (lobj + (obj * lc.balance[l])?)?;
    }
    let lbox = (lbox * lc.box_gain)?;
    let lobj = (lobj * lc.obj_gain)?;
    let lcls = (lcls * lc.cls_gain)?;
    let scalar = |t: &Tensor| -> candle_core::Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
    let (box_loss, obj_loss, cls_loss) = (scalar(&lbox)?, scalar(&lobj)?, scalar(&lcls)?);
    let total = (((lbox + lobj)? + lcls)? * batch as f64)?;
    Ok(Loss {
        total,
        box_loss,
        obj_loss,
        cls_loss,
        assignments,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    #[test]
    fn ciou_of_known_boxes() {
        // Identical boxes: 1 (up to the epsilons).
        assert!((ciou([5.0, 5.0, 4.0, 4.0], [5.0, 5.0, 4.0, 4.0]) - 1.0).abs() < 1e-6);
        // Two 2x2 squares shifted by 1 along x: IoU 2/6; enclosing box 3x2, c^2 = 13,
        // rho^2 = 1, same aspect (v = 0): 1/3 - 1/13.
        let c = ciou([0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 2.0, 2.0]);
        assert!((c - (1.0 / 3.0 - 1.0 / 13.0)).abs() < 1e-6, "{c}");
        // Same centre, 2x2 inside 4x2: IoU 4/8; rho = 0; v = 4/pi^2 (atan 2 - atan 1)^2,
        // alpha = v / (v + 0.5).
        let c = ciou([0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 4.0, 2.0]);
        let v = 4.0 / std::f64::consts::PI.powi(2) * (2f64.atan() - 1f64.atan()).powi(2);
        let want = 0.5 - v * v / (v + 0.5);
        assert!((c - want).abs() < 1e-6, "{c} vs {want}");
        // Disjoint: IoU 0; centres 4 apart on x, enclosing 6x2: -(16 / 40).
        let c = ciou([0.0, 0.0, 2.0, 2.0], [4.0, 0.0, 2.0, 2.0]);
        assert!((c + 0.4).abs() < 1e-6, "{c}");
    }

    #[test]
    fn ciou_tensor_matches_the_scalar_form_and_differentiates() {
        let boxes = [
            ([0.3, 0.7, 1.2, 0.9], [0.5, 0.5, 1.0, 1.0]),
            ([0.0, 0.0, 2.0, 2.0], [0.1, 0.05, 4.0, 2.2]),
            ([1.5, 0.2, 0.5, 2.5], [0.4, 0.6, 1.1, 0.8]),
        ];
        let p: Vec<f64> = boxes.iter().flat_map(|b| b.0).collect();
        let t: Vec<f64> = boxes.iter().flat_map(|b| b.1).collect();
        let pv = Var::from_vec(p.clone(), (3, 4), &Device::Cpu).unwrap();
        let tt = Tensor::from_vec(t, (3, 4), &Device::Cpu).unwrap();
        let c = ciou_tensor(pv.as_tensor(), &tt).unwrap();
        let cv: Vec<f64> = c.to_vec1().unwrap();
        for (i, (a, b)) in boxes.iter().enumerate() {
            assert!((cv[i] - ciou(*a, *b)).abs() < 1e-12, "{i}");
        }
        // The gradient against central differences of the scalar form with alpha held at
        // its value (YOLOv5 detaches it).
        let g = c.sum_all().unwrap().backward().unwrap();
        let g: Vec<f64> = g
            .get(pv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let fixed_alpha = |b1: [f64; 4], b2: [f64; 4], alpha: f64| {
            let v = 4.0 / std::f64::consts::PI.powi(2)
                * ((b2[2] / b2[3]).atan() - (b1[2] / b1[3]).atan()).powi(2);
            // ciou = iou - rho2 / c2 - v alpha(b1): swap alpha(b1) for the fixed one.
            ciou(b1, b2) + v * alpha_of(b1, b2) - v * alpha
        };
        for (i, (a, b)) in boxes.iter().enumerate() {
            let alpha = alpha_of(*a, *b);
            for k in 0..4 {
                let h = 1e-6;
                let (mut up, mut dn) = (*a, *a);
                up[k] += h;
                dn[k] -= h;
                let fd = (fixed_alpha(up, *b, alpha) - fixed_alpha(dn, *b, alpha)) / (2.0 * h);
                assert!(
                    (fd - g[4 * i + k]).abs() < 1e-6,
                    "box {i} coord {k}: {fd} vs {}",
                    g[4 * i + k]
                );
            }
        }
    }

    /// YOLOv5's alpha for boxes (cx, cy, w, h).
    fn alpha_of(b1: [f64; 4], b2: [f64; 4]) -> f64 {
        let (b1x1, b1x2) = (b1[0] - b1[2] / 2.0, b1[0] + b1[2] / 2.0);
        let (b1y1, b1y2) = (b1[1] - b1[3] / 2.0, b1[1] + b1[3] / 2.0);
        let (b2x1, b2x2) = (b2[0] - b2[2] / 2.0, b2[0] + b2[2] / 2.0);
        let (b2y1, b2y2) = (b2[1] - b2[3] / 2.0, b2[1] + b2[3] / 2.0);
        let inter =
            (b1x2.min(b2x2) - b1x1.max(b2x1)).max(0.0) * (b1y2.min(b2y2) - b1y1.max(b2y1)).max(0.0);
        let iou = inter / (b1[2] * b1[3] + b2[2] * b2[3] - inter + EPS);
        let v = 4.0 / std::f64::consts::PI.powi(2)
            * ((b2[2] / b2[3]).atan() - (b1[2] / b1[3]).atan()).powi(2);
        v / (v - iou + (1.0 + EPS))
    }

    #[test]
    fn anchor_matching_on_a_hand_made_target() {
        // Stride 4, 16x16 grid. Target A centred at pixel (10, 22) -> grid (2.5, 5.5), 4x4 px
        // -> 1x1 grid. Target B at pixel (62, 2) -> grid (15.5, 0.5), 18x4 px -> 4.5x1.
        let t = |image, cx, cy, w, h| Target {
            image,
            class: 0,
            bbox: BBox::from_cxcywh(cx, cy, w, h),
        };
        let targets = [t(0, 10.0, 22.0, 4.0, 4.0), t(1, 62.0, 2.0, 18.0, 4.0)];
        // Anchors (grid units): 1x1 matches A (ratio 1) and not B (4.5 >= 4); 2x1 matches
        // both (A: max(1/2, 2) = 2; B: 2.25).
        let anchors = [[1.0, 1.0], [2.0, 1.0]];
        let m = build_targets(&targets, 4.0, 16, 16, &anchors, 4.0);
        let cells: Vec<(usize, usize, usize, usize)> =
            m.iter().map(|a| (a.image, a.anchor, a.gj, a.gi)).collect();
        // Fractions are exactly 0.5: neither "< 0.5" neighbour test passes for A (x 2.5: 0.5
        // is not < 0.5). Inverse coordinates: 16 - 2.5 = 13.5 (frac 0.5, no); 16 - 5.5 =
        // 10.5 (no). So A gets only its own cell, on both anchors. B: x 15.5 (frac .5, no),
        // inverse 0.5 (not > 1); y 0.5 (not > 1), inverse 15.5 (no): own cell only.
        assert_eq!(cells, vec![(0, 0, 5, 2), (0, 1, 5, 2), (1, 1, 0, 15)]);
        assert_eq!(m[0].tbox, [0.5, 0.5, 1.0, 1.0]);
        assert_eq!(m[2].tbox, [0.5, 0.5, 4.5, 1.0]);

        // Off-centre target at grid (3.2, 7.8), 1x1: left neighbour (3.2 % 1 < 0.5, > 1) and
        // down neighbour (16 - 7.8 = 8.2 -> frac 0.2 < 0.5): cells (gj, gi) own (7, 3), left
        // (7, 2), down (8, 3); no up (0.8) and no right (12.8 -> frac 0.8).
        let m = build_targets(
            &[t(0, 12.8, 31.2, 4.0, 4.0)],
            4.0,
            16,
            16,
            &[[1.0, 1.0]],
            4.0,
        );
        let cells: Vec<(usize, usize)> = m.iter().map(|a| (a.gj, a.gi)).collect();
        assert_eq!(cells, vec![(7, 3), (7, 2), (8, 3)]);
        // Box offsets relative to each cell: in [-0.5, 1.5], as 2 sigmoid - 0.5 can reach.
        let offs: Vec<[f64; 2]> = m.iter().map(|a| [a.tbox[0], a.tbox[1]]).collect();
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() + (a[1] - b[1]).abs() < 1e-9;
        assert!(close(offs[0], [0.2, 0.8]));
        assert!(close(offs[1], [1.2, 0.8]));
        assert!(close(offs[2], [0.2, -0.2]));
    }

    #[test]
    fn loss_parts_are_finite_and_objectness_only_without_targets() {
        let cfg = DetectorConfig::default();
        let lc = LossConfig::yolov5(&cfg);
        assert!((lc.box_gain - 0.075).abs() < 1e-12);
        assert!((lc.obj_gain - 1.5 * 320.0 / 8400.0).abs() < 1e-12);
        let no = cfg.outputs_per_anchor();
        let outs: Vec<Tensor> = (0..2)
            .map(|l| {
                let g = cfg.grid(l);
                Tensor::zeros((2, 3 * no, g, g), candle_core::DType::F32, &Device::Cpu).unwrap()
            })
            .collect();
        let l = compute_loss(&outs, &[], &cfg, &lc).unwrap();
        // All logits 0 against 0: BCE log 2 per cell; balance 4 + 1.
        assert!((l.obj_loss - 5.0 * 2f64.ln() * lc.obj_gain).abs() < 1e-6);
        assert_eq!((l.box_loss, l.cls_loss, l.assignments), (0.0, 0.0, 0));
        let t = Target {
            image: 1,
            class: 0,
            bbox: BBox::from_cxcywh(30.0, 30.0, 4.0, 4.0),
        };
        let l = compute_loss(&outs, &[t], &cfg, &lc).unwrap();
        assert!(l.box_loss > 0.0 && l.assignments > 0);
        assert!(l.total.to_scalar::<f32>().unwrap().is_finite());
    }
}
