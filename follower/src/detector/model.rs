//! The network: YOLOv5's blocks (v6.0 layout) scaled down for 64x64 grayscale images, with
//! detection outputs at strides 4 and 8 (or, with `strides = [2, 4]`, at 2 and 4).
//!
//! Blocks (B = batch; every `Conv` is conv (no bias) + BatchNorm + SiLU, padding `k / 2`):
//! - [`Conv`] (c1 -> c2, k, s): (B, c1, H, W) -> (B, c2, H / s, W / s).
//! - [`Bottleneck`] (c -> c): 1x1 Conv to c, 3x3 Conv to c, plus the input when `shortcut`.
//! - [`C3`] (c1 -> c2, n): `cv3(cat(m(cv1(x)), cv2(x)))`, cv1/cv2 1x1 to c2 / 2, m = n
//!   bottlenecks, cv3 1x1 to c2.
//! - [`Sppf`] (c -> c, k = 5): `cv2(cat(x', m(x'), m(m(x')), m(m(m(x')))))`, x' = cv1(x) (1x1
//!   to c / 2), m = 5x5 stride-1 max pool.
//!
//! Network (widths `w = [w0, w1, w2, w3]`, input (B, 1, 64, 64), the inverted image `1 - v`
//! so obstacles are 1 on 0):
//!
//! | layer | op | output (B, C, H, W) | stride |
//! |---|---|---|---|
//! | stem | Conv(1, w0, 6, 2, p 2) | (B, w0, 32, 32) | 2 |
//! | down1, c3_1 | Conv(w0, w1, 3, 2), C3(w1, n0) | (B, w1, 16, 16) | 4 (P2) |
//! | down2, c3_2 | Conv(w1, w2, 3, 2), C3(w2, n1) | (B, w2, 8, 8) | 8 (P3) |
//! | down3, c3_3, sppf | Conv(w2, w3, 3, 2), C3(w3, n2), SPPF | (B, w3, 4, 4) | 16 (P4) |
//! | lat1, td1 | Conv 1x1 to w2, up x2, cat P3, C3(2 w2 -> w2) | (B, w2, 8, 8) | 8 |
//! | lat2, out4 | Conv 1x1 to w1, up x2, cat P2, C3(2 w1 -> w1) | (B, w1, 16, 16) | 4: output |
//! | down4, out8 | Conv(w1, w1, 3, 2), cat lat2, C3(2 w1 -> w2) | (B, w2, 8, 8) | 8: output |
//! | head.0, head.1 | 1x1 conv with bias to na (5 + nc') | (B, na (5 + nc'), H, W) | |
//!
//! With `strides = [2, 4]` down4/out8 are replaced by lat3, out2: Conv 1x1 out4 to w0, up x2,
//! cat the stem's output, C3(2 w0 -> w0), (B, w0, 32, 32), stride 2: output; head.0 reads
//! out2 and head.1 out4. A finer grid for pieces of a wall 4.4 px apart, at about the same
//! cost (the stride-8 path it replaces costs about as much as the stride-2 one adds).
//!
//! `nc'` = 0 for one class (the score is the objectness), nc otherwise. Per anchor the head's
//! channels are (x, y, w, h, objectness, classes...) as logits.

use super::ops::{max_pool_same, upsample2};
use super::DetectorConfig;
use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;

/// YOLOv5's BatchNorm settings (eps 1e-3, momentum 0.03).
fn bn_config() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        eps: 1e-3,
        affine: true,
        momentum: 0.03,
    }
}

/// conv (no bias) + BatchNorm + SiLU.
#[derive(Debug, Clone)]
pub struct Conv {
    conv: nn::Conv2d,
    bn: nn::BatchNorm,
    /// The convolution with the BatchNorm's running statistics folded in (inference only,
    /// [`YoloNet::fold_batch_norm`]).
    folded: Option<nn::Conv2d>,
}

impl Conv {
    /// k x k, stride s, padding k / 2.
    pub fn new(c1: usize, c2: usize, k: usize, s: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_padding(c1, c2, k, s, k / 2, vb)
    }

    /// With an explicit padding (the 6x6 stem uses 2).
    pub fn with_padding(
        c1: usize,
        c2: usize,
        k: usize,
        s: usize,
        p: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cfg = nn::Conv2dConfig {
            padding: p,
            stride: s,
            dilation: 1,
        };
        Ok(Self {
            conv: nn::conv2d_no_bias(c1, c2, k, cfg, vb.pp("conv"))?,
            bn: nn::batch_norm(c2, bn_config(), vb.pp("bn"))?,
            folded: None,
        })
    }

    /// Folds the BatchNorm's running statistics into the convolution (inference only).
    fn fold_batch_norm(&mut self) -> Result<()> {
        self.folded = Some(self.conv.fold_batch_norm(&self.bn)?);
        Ok(())
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match &self.folded {
            Some(_) if train => Err(candle_core::Error::Msg(
                "this detector was folded for inference and cannot train".into(),
            )),
            Some(f) => nn::ops::silu(&f.forward(x)?),
            None => nn::ops::silu(&self.bn.forward_t(&self.conv.forward(x)?, train)?),
        }
    }
}

/// 1x1 Conv + 3x3 Conv, with a residual connection when `shortcut`.
#[derive(Debug, Clone)]
pub struct Bottleneck {
    cv1: Conv,
    cv2: Conv,
    shortcut: bool,
}

impl Bottleneck {
    pub fn new(c: usize, shortcut: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            cv1: Conv::new(c, c, 1, 1, vb.pp("cv1"))?,
            cv2: Conv::new(c, c, 3, 1, vb.pp("cv2"))?,
            shortcut,
        })
    }

    fn fold_batch_norm(&mut self) -> Result<()> {
        self.cv1.fold_batch_norm()?;
        self.cv2.fold_batch_norm()
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.cv2.forward_t(&self.cv1.forward_t(x, train)?, train)?;
        if self.shortcut {
            x + y
        } else {
            Ok(y)
        }
    }
}

/// CSP bottleneck with three convolutions.
#[derive(Debug, Clone)]
pub struct C3 {
    cv1: Conv,
    cv2: Conv,
    cv3: Conv,
    m: Vec<Bottleneck>,
}

impl C3 {
    pub fn new(c1: usize, c2: usize, n: usize, shortcut: bool, vb: VarBuilder) -> Result<Self> {
        let c_ = c2 / 2;
        Ok(Self {
            cv1: Conv::new(c1, c_, 1, 1, vb.pp("cv1"))?,
            cv2: Conv::new(c1, c_, 1, 1, vb.pp("cv2"))?,
            cv3: Conv::new(2 * c_, c2, 1, 1, vb.pp("cv3"))?,
            m: (0..n)
                .map(|i| Bottleneck::new(c_, shortcut, vb.pp(format!("m.{i}"))))
                .collect::<Result<_>>()?,
        })
    }

    fn fold_batch_norm(&mut self) -> Result<()> {
        self.cv1.fold_batch_norm()?;
        self.cv2.fold_batch_norm()?;
        self.cv3.fold_batch_norm()?;
        self.m.iter_mut().try_for_each(Bottleneck::fold_batch_norm)
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut a = self.cv1.forward_t(x, train)?;
        for b in &self.m {
            a = b.forward_t(&a, train)?;
        }
        let b = self.cv2.forward_t(x, train)?;
        self.cv3.forward_t(&Tensor::cat(&[&a, &b], 1)?, train)
    }
}

/// Spatial pyramid pooling, fast: three chained 5x5 max pools.
#[derive(Debug, Clone)]
pub struct Sppf {
    cv1: Conv,
    cv2: Conv,
    k: usize,
}

impl Sppf {
    pub fn new(c1: usize, c2: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        let c_ = c1 / 2;
        Ok(Self {
            cv1: Conv::new(c1, c_, 1, 1, vb.pp("cv1"))?,
            cv2: Conv::new(4 * c_, c2, 1, 1, vb.pp("cv2"))?,
            k,
        })
    }

    fn fold_batch_norm(&mut self) -> Result<()> {
        self.cv1.fold_batch_norm()?;
        self.cv2.fold_batch_norm()
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = self.cv1.forward_t(x, train)?;
        let y1 = max_pool_same(&x, self.k)?;
        let y2 = max_pool_same(&y1, self.k)?;
        let y3 = max_pool_same(&y2, self.k)?;
        self.cv2
            .forward_t(&Tensor::cat(&[&x, &y1, &y2, &y3], 1)?, train)
    }
}

/// Backbone, PAN neck and detection convolutions.
#[derive(Debug, Clone)]
pub struct YoloNet {
    stem: Conv,
    down1: Conv,
    c3_1: C3,
    down2: Conv,
    c3_2: C3,
    down3: Conv,
    c3_3: C3,
    sppf: Sppf,
    lat1: Conv,
    td1: C3,
    lat2: Conv,
    out4: C3,
    second: SecondLevel,
    head: Vec<nn::Conv2d>,
}

/// The neck's path from the stride-4 output to the other output level.
#[derive(Debug, Clone)]
enum SecondLevel {
    /// Strides 4 and 8: down to the stride-8 output.
    Coarse { down4: Conv, out8: C3 },
    /// Strides 2 and 4: up to the stride-2 output, beside the stem's.
    Fine { lat3: Conv, out2: C3 },
}

impl YoloNet {
    /// Builds the network of `cfg` from `vb` (parameter names as the fields, e.g.
    /// `c3_2.m.1.cv2.bn.weight`, `head.0.bias`).
    pub fn new(cfg: &DetectorConfig, vb: VarBuilder) -> Result<Self> {
        let [w0, w1, w2, w3] = cfg.widths;
        let [n0, n1, n2] = cfg.depths;
        let nd = cfg.neck_depth;
        let out = cfg.anchors_per_level() * cfg.outputs_per_anchor();
        let fine = cfg.strides == [2, 4];
        let head_cfg = nn::Conv2dConfig::default();
        Ok(Self {
            stem: Conv::with_padding(1, w0, 6, 2, 2, vb.pp("stem"))?,
            down1: Conv::new(w0, w1, 3, 2, vb.pp("down1"))?,
            c3_1: C3::new(w1, w1, n0, true, vb.pp("c3_1"))?,
            down2: Conv::new(w1, w2, 3, 2, vb.pp("down2"))?,
            c3_2: C3::new(w2, w2, n1, true, vb.pp("c3_2"))?,
            down3: Conv::new(w2, w3, 3, 2, vb.pp("down3"))?,
            c3_3: C3::new(w3, w3, n2, true, vb.pp("c3_3"))?,
            sppf: Sppf::new(w3, w3, 5, vb.pp("sppf"))?,
            lat1: Conv::new(w3, w2, 1, 1, vb.pp("lat1"))?,
            td1: C3::new(2 * w2, w2, nd, false, vb.pp("td1"))?,
            lat2: Conv::new(w2, w1, 1, 1, vb.pp("lat2"))?,
            out4: C3::new(2 * w1, w1, nd, false, vb.pp("out4"))?,
            second: if fine {
                SecondLevel::Fine {
                    lat3: Conv::new(w1, w0, 1, 1, vb.pp("lat3"))?,
                    out2: C3::new(2 * w0, w0, nd, false, vb.pp("out2"))?,
                }
            } else {
                SecondLevel::Coarse {
                    down4: Conv::new(w1, w1, 3, 2, vb.pp("down4"))?,
                    out8: C3::new(2 * w1, w2, nd, false, vb.pp("out8"))?,
                }
            },
            head: if fine {
                vec![
                    nn::conv2d(w0, out, 1, head_cfg, vb.pp("head.0"))?,
                    nn::conv2d(w1, out, 1, head_cfg, vb.pp("head.1"))?,
                ]
            } else {
                vec![
                    nn::conv2d(w1, out, 1, head_cfg, vb.pp("head.0"))?,
                    nn::conv2d(w2, out, 1, head_cfg, vb.pp("head.1"))?,
                ]
            },
        })
    }

    /// Folds every BatchNorm into its convolution for inference: one pass per layer instead
    /// of three, and no per-call arithmetic on the statistics. Exact up to float rounding.
    /// Training the folded network is an error (it would train weights inference ignores).
    pub fn fold_batch_norm(&mut self) -> Result<()> {
        for c in [
            &mut self.stem,
            &mut self.down1,
            &mut self.down2,
            &mut self.down3,
            &mut self.lat1,
            &mut self.lat2,
        ] {
            c.fold_batch_norm()?;
        }
        let (conv, c3) = match &mut self.second {
            SecondLevel::Coarse { down4, out8 } => (down4, out8),
            SecondLevel::Fine { lat3, out2 } => (lat3, out2),
        };
        conv.fold_batch_norm()?;
        c3.fold_batch_norm()?;
        for c3 in [
            &mut self.c3_1,
            &mut self.c3_2,
            &mut self.c3_3,
            &mut self.td1,
            &mut self.out4,
        ] {
            c3.fold_batch_norm()?;
        }
        self.sppf.fold_batch_norm()
    }

    /// Raw head outputs for `x` (B, 1, 64, 64) (already inverted): one (B, na (5 + nc'), H, W)
    /// tensor per stride, strides 4 and 8.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let x = self.stem.forward_t(x, train)?;
        let p2 = self
            .c3_1
            .forward_t(&self.down1.forward_t(&x, train)?, train)?;
        let p3 = self
            .c3_2
            .forward_t(&self.down2.forward_t(&p2, train)?, train)?;
        let p4 = self
            .c3_3
            .forward_t(&self.down3.forward_t(&p3, train)?, train)?;
        let p4 = self.sppf.forward_t(&p4, train)?;
        let l1 = self.lat1.forward_t(&p4, train)?;
        let t3 = self
            .td1
            .forward_t(&Tensor::cat(&[&upsample2(&l1)?, &p3], 1)?, train)?;
        let l2 = self.lat2.forward_t(&t3, train)?;
        let o4 = self
            .out4
            .forward_t(&Tensor::cat(&[&upsample2(&l2)?, &p2], 1)?, train)?;
        match &self.second {
            SecondLevel::Coarse { down4, out8 } => {
                let d4 = down4.forward_t(&o4, train)?;
                let o8 = out8.forward_t(&Tensor::cat(&[&d4, &l2], 1)?, train)?;
                Ok(vec![self.head[0].forward(&o4)?, self.head[1].forward(&o8)?])
            }
            SecondLevel::Fine { lat3, out2 } => {
                let l3 = lat3.forward_t(&o4, train)?;
                let o2 = out2.forward_t(&Tensor::cat(&[&upsample2(&l3)?, &x], 1)?, train)?;
                Ok(vec![self.head[0].forward(&o2)?, self.head[1].forward(&o4)?])
            }
        }
    }
}
