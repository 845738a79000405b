//! BatchNorm over the channel axis (axis 1) of (N, C, ...) tensors, in candle-nn's shape.
//!
//! Training (`forward_t(x, true)`): with the batch mean `mu_c` and biased variance `var_c`
//! over all axes but 1, `y = (x - mu_c) / sqrt(var_c + eps) gamma_c + beta_c`, and the running
//! statistics move by `momentum`: `rm = (1 - m) rm + m mu`, `rv = (1 - m) rv + m var n/(n-1)`
//! (`n = N H W`, the unbiased variance, as candle-nn and PyTorch do). Eval
//! (`forward_t(x, false)`): the same with the running statistics, as one per-channel affine
//! map. Parameters `weight` (gamma), `bias` (beta), `running_mean`, `running_var` are named
//! and initialised as in `candle_nn::batch_norm`; the running statistics are `Var`s of the
//! `VarMap`, updated in place and saved with it.

use candle_core::{ModuleT, Result, Tensor, Var};
use candle_nn::{Init, VarBuilder};

use crate::ops;

/// BatchNorm settings (candle-nn's, minus `remove_mean`, which is always true here).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchNormConfig {
    pub eps: f64,
    /// `false`: no learnable parameters (gamma 1, beta 0), as in candle-nn.
    pub affine: bool,
    /// Weight of the new batch statistic in the running averages.
    pub momentum: f64,
}

impl Default for BatchNormConfig {
    fn default() -> Self {
        Self {
            eps: 1e-5,
            affine: true,
            momentum: 0.1,
        }
    }
}

/// BatchNorm2d (any rank >= 2 works; statistics are per axis-1 channel).
#[derive(Clone, Debug)]
pub struct BatchNorm {
    running_mean: Var,
    running_var: Var,
    weight_and_bias: Option<(Tensor, Tensor)>,
    config: BatchNormConfig,
}

impl BatchNorm {
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }
    pub fn weight_and_bias(&self) -> Option<(&Tensor, &Tensor)> {
        self.weight_and_bias.as_ref().map(|(w, b)| (w, b))
    }
    pub fn config(&self) -> &BatchNormConfig {
        &self.config
    }

    /// gamma and beta, or the constants 1 and 0 when not affine.
    fn gamma_beta(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        match &self.weight_and_bias {
            Some((w, b)) => Ok((w.clone(), b.clone())),
            None => {
                let c = self.running_mean.dim(0)?;
                Ok((
                    Tensor::ones(c, x.dtype(), x.device())?,
                    Tensor::zeros(c, x.dtype(), x.device())?,
                ))
            }
        }
    }

    fn forward_train(&self, x: &Tensor) -> Result<Tensor> {
        let (gamma, beta) = self.gamma_beta(x)?;
        let (y, mean, var) = ops::batch_norm_train(x, &gamma, &beta, self.config.eps)?;
        let n = (x.elem_count() / x.dim(1)?) as f64;
        let m = self.config.momentum;
        let dt = self.running_mean.dtype();
        let rm = ((self.running_mean.as_tensor() * (1.0 - m))? + (mean.to_dtype(dt)? * m)?)?;
        let rv = ((self.running_var.as_tensor() * (1.0 - m))?
            + (var.to_dtype(dt)? * (m * n / (n - 1.0)))?)?;
        self.running_mean.set(&rm)?;
        self.running_var.set(&rv)?;
        Ok(y)
    }

    /// Eval mode as a per-channel affine map y = a x + b in `x`'s dtype: a = gamma /
    /// sqrt(running var + eps), b = beta - running mean a (differentiable in gamma and beta,
    /// for updates made in eval mode).
    fn eval_affine(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (gamma, beta) = self.gamma_beta(x)?;
        let rm = self.running_mean.as_detached_tensor().to_dtype(x.dtype())?;
        let rv = self.running_var.as_detached_tensor().to_dtype(x.dtype())?;
        let a = gamma.broadcast_div(&(rv + self.config.eps)?.sqrt()?)?;
        let b = (beta - (rm * &a)?)?;
        Ok((a, b))
    }

    /// [`Self::eval_affine`] for folding into the layer before it at deployment: detached,
    /// in the running statistics' dtype.
    pub fn folding_affine(&self) -> Result<(Tensor, Tensor)> {
        let like = self.running_mean.as_detached_tensor();
        let (a, b) = self.eval_affine(&like)?;
        Ok((a.detach(), b.detach()))
    }

    fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        // One pass over x.
        let (a, b) = self.eval_affine(x)?;
        ops::channel_affine(x, &a, &b)
    }
}

impl ModuleT for BatchNorm {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train {
            self.forward_train(x)
        } else {
            self.forward_eval(x)
        }
    }
}

/// A [`BatchNorm`] over `num_features` channels from `vb`, like `candle_nn::batch_norm`.
pub fn batch_norm(
    num_features: usize,
    config: BatchNormConfig,
    vb: VarBuilder,
) -> Result<BatchNorm> {
    if config.eps < 0. {
        candle_core::bail!("batch-norm eps cannot be negative {}", config.eps)
    }
    let running_mean = vb.get_with_hints(num_features, "running_mean", Init::Const(0.))?;
    let running_var = vb.get_with_hints(num_features, "running_var", Init::Const(1.))?;
    let weight_and_bias = if config.affine {
        Some((
            vb.get_with_hints(num_features, "weight", Init::Const(1.))?,
            vb.get_with_hints(num_features, "bias", Init::Const(0.))?,
        ))
    } else {
        None
    };
    Ok(BatchNorm {
        // From a VarMap these are already variables, so `from_tensor` shares their storage
        // and the in-place updates land in the map (and in its checkpoints).
        running_mean: Var::from_tensor(&running_mean)?,
        running_var: Var::from_tensor(&running_var)?,
        weight_and_bias,
        config,
    })
}
