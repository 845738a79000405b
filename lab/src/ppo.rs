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
