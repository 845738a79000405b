//! What both PPO trainers share (the codec's encoder and the formation policy's MAPPO): the
//! clipped surrogate and gradient-norm clipping over a set of variables.

use candle_core::{Tensor, Var};

/// PPO's clipped surrogate as a loss: `-mean(min(r A, clip(r, 1 - c, 1 + c) A))`.
pub fn clipped_surrogate_loss(
    ratio: &Tensor,
    adv: &Tensor,
    clip: f64,
) -> candle_core::Result<Tensor> {
    let s1 = (ratio * adv)?;
    let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * adv)?;
    s1.minimum(&s2)?.mean_all()?.neg()
}

/// Dual-clip PPO (Ye et al., "Mastering Complex Control in MOBA Games with Deep
/// Reinforcement Learning", AAAI 2020): the clipped surrogate, and for negative advantages
/// the objective bounded below by `dual * A`. Why here: the formation policy trains on the
/// actions the safety layer flew, which can lie many standard deviations from the sampling
/// mean; once the policy's spread is small their ratios reach 1e3 and more, and with a
/// negative advantage the plain surrogate passes them on unbounded (a teacher's policy loss
/// went from 0.01 to 1e4 and then NaN in one training).
pub fn dual_clipped_surrogate_loss(
    ratio: &Tensor,
    adv: &Tensor,
    clip: f64,
    dual: f64,
) -> candle_core::Result<Tensor> {
    let s1 = (ratio * adv)?;
    let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * adv)?;
    let clipped = s1.minimum(&s2)?;
    let floor = (adv * dual)?;
    let negative = adv.lt(0.0)?;
    let bounded = negative.where_cond(&clipped.maximum(&floor)?, &clipped)?;
    bounded.mean_all()?.neg()
}

/// Scales the gradients of `vars` down so that their joint norm is at most `max_norm`.
pub fn clip_grads(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[Var],
    max_norm: f64,
) -> candle_core::Result<()> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    if norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * s)?);
            }
        }
    }
    Ok(())
}

/// The 2-D diagonal Gaussian a rollout samples actions from (both MAPPO learners): the
/// sampled action with its log-probability, and the log-probability of the action the
/// safety layer flew instead.
pub struct Gaussian2 {
    std: [f32; 2],
    logp_const: f64,
}

impl Gaussian2 {
    /// From the actor's log standard deviations.
    pub fn new(log_std: &[f32]) -> Self {
        const LN_2PI: f64 = 1.837_877_066_409_345_5;
        Self {
            std: [log_std[0].exp(), log_std[1].exp()],
            logp_const: -(log_std.iter().sum::<f32>() as f64) - LN_2PI,
        }
    }

    /// An action around `mean` (2 values) and its log-probability.
    pub fn sample(&self, rng: &mut impl rand::Rng, mean: &[f32]) -> ([f32; 2], f32) {
        let mut a = [0f32; 2];
        let mut z2 = 0f64;
        for d in 0..2 {
            let z: f32 = rng.sample(rand_distr::StandardNormal);
            a[d] = mean[d] + self.std[d] * z;
            z2 += (z * z) as f64;
        }
        (a, (-0.5 * z2 + self.logp_const) as f32)
    }

    /// The log-probability of `a` around `mean`.
    pub fn logp(&self, a: &[f32; 2], mean: &[f32]) -> f32 {
        let z2: f64 = (0..2)
            .map(|d| (((a[d] - mean[d]) / self.std[d]) as f64).powi(2))
            .sum();
        (-0.5 * z2 + self.logp_const) as f32
    }
}
