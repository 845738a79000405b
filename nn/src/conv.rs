//! Convolution layers in candle-nn's shape, running on this crate's ops.
//!
//! - [`Conv2d`]: x (N, C, H, W) -> (N, O, OH, OW), weight (O, C, K, K), bias (O),
//!   `OH = (H + 2 p - d (K - 1) - 1) / s + 1`.
//! - [`ConvTranspose2d`]: x (N, Cin, H, W) -> (N, Cout, OH, OW), weight (Cin, Cout, K, K),
//!   bias (Cout), `OH = (H - 1) s - 2 p + d (K - 1) + op + 1`.
//!
//! Parameter names (`weight`, `bias`), shapes and initialisations are candle-nn's, so a
//! checkpoint written with `candle_nn::conv2d` layers loads into these and back.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::ops;
use crate::BatchNorm;

/// `bias` (or 0) through the BatchNorm's eval-mode affine map, and the map's scale `a`:
/// conv then BatchNorm is one convolution with weights scaled by `a` per output channel
/// and this bias.
fn folded_bias(bias: Option<&Tensor>, bn: &BatchNorm) -> Result<(Tensor, Tensor)> {
    let (a, b) = bn.folding_affine()?;
    let bias = match bias {
        Some(b0) => ((b0.detach() * &a)? + b)?,
        None => b,
    };
    Ok((a, bias))
}

/// Padding, stride and dilation of a [`Conv2d`] (candle-nn's fields minus groups and cudnn).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dConfig {
    pub padding: usize,
    pub stride: usize,
    pub dilation: usize,
}

impl Default for Conv2dConfig {
    fn default() -> Self {
        Self {
            padding: 0,
            stride: 1,
            dilation: 1,
        }
    }
}

/// A 2-D convolution (groups 1).
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: Conv2dConfig,
}

impl Conv2d {
    /// From existing tensors, like `candle_nn::Conv2d::new`.
    pub fn new(weight: Tensor, bias: Option<Tensor>, config: Conv2dConfig) -> Self {
        Self {
            weight,
            bias,
            config,
        }
    }
    pub fn config(&self) -> &Conv2dConfig {
        &self.config
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// This convolution followed by `bn` in eval mode, as one convolution (for deployment:
    /// detached, exact up to float rounding).
    pub fn fold_batch_norm(&self, bn: &BatchNorm) -> Result<Self> {
        let (a, bias) = folded_bias(self.bias.as_ref(), bn)?;
        let w = self
            .weight
            .detach()
            .broadcast_mul(&a.reshape((a.dim(0)?, 1, 1, 1))?)?;
        Ok(Self::new(w, Some(bias), self.config))
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = self.config;
        ops::conv2d(
            x,
            &self.weight,
            self.bias.as_ref(),
            c.padding,
            c.stride,
            c.dilation,
        )
    }
}

/// A square-kernel [`Conv2d`] with bias from `vb` (`weight`, `bias`), initialised like
/// `candle_nn::conv2d`.
pub fn conv2d(
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    config: Conv2dConfig,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let mut c = conv2d_no_bias(in_channels, out_channels, kernel, config, vb.clone())?;
    let bound = 1. / (in_channels as f64).sqrt();
    c.bias = Some(vb.get_with_hints(
        out_channels,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?);
    Ok(c)
}

/// A square-kernel [`Conv2d`] without bias (`weight` only), e.g. before a BatchNorm.
pub fn conv2d_no_bias(
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    config: Conv2dConfig,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let weight = vb.get_with_hints(
        (out_channels, in_channels, kernel, kernel),
        "weight",
        candle_nn::init::DEFAULT_KAIMING_NORMAL,
    )?;
    Ok(Conv2d::new(weight, None, config))
}

/// Padding, output padding, stride and dilation of a [`ConvTranspose2d`] (candle-nn's fields).
/// `output_padding` must be below `stride`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvTranspose2dConfig {
    pub padding: usize,
    pub output_padding: usize,
    pub stride: usize,
    pub dilation: usize,
}

impl Default for ConvTranspose2dConfig {
    fn default() -> Self {
        Self {
            padding: 0,
            output_padding: 0,
            stride: 1,
            dilation: 1,
        }
    }
}

/// A 2-D transposed convolution.
#[derive(Clone, Debug)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: ConvTranspose2dConfig,
}

impl ConvTranspose2d {
    /// From existing tensors, like `candle_nn::ConvTranspose2d::new`.
    pub fn new(weight: Tensor, bias: Option<Tensor>, config: ConvTranspose2dConfig) -> Self {
        Self {
            weight,
            bias,
            config,
        }
    }
    pub fn config(&self) -> &ConvTranspose2dConfig {
        &self.config
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// This transposed convolution followed by `bn` in eval mode, as one (weights are
    /// (in, out, k, k): each output channel scaled).
    pub fn fold_batch_norm(&self, bn: &BatchNorm) -> Result<Self> {
        let (a, bias) = folded_bias(self.bias.as_ref(), bn)?;
        let w = self
            .weight
            .detach()
            .broadcast_mul(&a.reshape((1, a.dim(0)?, 1, 1))?)?;
        Ok(Self::new(w, Some(bias), self.config))
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = self.config;
        ops::conv_transpose2d(
            x,
            &self.weight,
            self.bias.as_ref(),
            c.padding,
            c.output_padding,
            c.stride,
            c.dilation,
        )
    }
}

/// candle-nn's initialisation for transposed convolutions (weight and bias alike).
fn conv_t_init(out_channels: usize, kernel: usize) -> Init {
    let bound = 1. / (out_channels as f64).sqrt() / kernel as f64;
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// A square-kernel [`ConvTranspose2d`] with bias from `vb`, initialised like
/// `candle_nn::conv_transpose2d`.
pub fn conv_transpose2d(
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    config: ConvTranspose2dConfig,
    vb: VarBuilder,
) -> Result<ConvTranspose2d> {
    let mut c = conv_transpose2d_no_bias(in_channels, out_channels, kernel, config, vb.clone())?;
    c.bias = Some(vb.get_with_hints(out_channels, "bias", conv_t_init(out_channels, kernel))?);
    Ok(c)
}

/// A square-kernel [`ConvTranspose2d`] without bias.
pub fn conv_transpose2d_no_bias(
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    config: ConvTranspose2dConfig,
    vb: VarBuilder,
) -> Result<ConvTranspose2d> {
    let weight = vb.get_with_hints(
        (in_channels, out_channels, kernel, kernel),
        "weight",
        conv_t_init(out_channels, kernel),
    )?;
    Ok(ConvTranspose2d::new(weight, None, config))
}
