//! Element-wise ops the detector needs that candle 0.11 lacks or gets wrong.
//!
//! - [`atan`]: candle has no arctangent; CIoU's aspect term needs one (a `CustomOp1` with the
//!   backward `dy / (1 + x^2)`).
//! - [`bce_with_logits`]: candle-nn's version is sigmoid-then-log and gives inf/NaN for large
//!   logits; this is the stable form `max(x, 0) - x t + log(1 + exp(-|x|))`.
//! - [`max_pool_same`]: a k x k, stride-1 max pool with `k / 2` padding (SPPF's). candle's
//!   `max_pool2d` has no padding and no backward when kernel != stride, so this one is made of
//!   shifted views and `maximum`, which both differentiate.
//! - [`upsample2`]: nearest-neighbour x2 as a broadcast, whose backward is a plain sum (candle's
//!   `upsample_nearest2d` backward is a grouped convolution).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

struct Atan;

impl CustomOp1 for Atan {
    fn name(&self) -> &'static str {
        "atan"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, b) = l
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("atan: input is not contiguous".into()))?;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(v[a..b].iter().map(|x| x.atan()).collect()),
            CpuStorage::F64(v) => CpuStorage::F64(v[a..b].iter().map(|x| x.atan()).collect()),
            _ => candle_core::bail!("atan: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.div(&(arg.sqr()? + 1.0)?)?))
    }
}

/// Element-wise arctangent, differentiable.
pub fn atan(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Atan)
}

/// Element-wise binary cross-entropy of logits `x` against targets `t` (same shape), in the
/// stable form; no reduction.
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let relu = x.relu()?;
    let soft = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (relu - (x * t)?)? + soft
}

/// Logistic sigmoid (candle-nn's op, which has a backward).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(x)
}

/// k x k max pool, stride 1, padding k / 2 (k odd), on (N, C, H, W): output has the input's
/// shape. Separable: a running maximum over k shifted views along W, then along H.
pub fn max_pool_same(x: &Tensor, k: usize) -> Result<Tensor> {
    if k % 2 == 0 || k == 0 {
        candle_core::bail!("max_pool_same: kernel {k} must be odd");
    }
    let p = k / 2;
    if p == 0 {
        return Ok(x.clone());
    }
    let pooled_w = pool_axis(x, 3, p, k)?;
    pool_axis(&pooled_w, 2, p, k)
}

fn pool_axis(x: &Tensor, axis: usize, p: usize, k: usize) -> Result<Tensor> {
    let n = x.dim(axis)?;
    let mut pad_shape = x.dims().to_vec();
    pad_shape[axis] = p;
    // Below any finite activation, so padding never wins a maximum (and is never a tie).
    let low = match x.dtype() {
        DType::F64 => f64::MIN,
        _ => f32::MIN as f64,
    };
    let pad = Tensor::full(low, pad_shape.as_slice(), x.device())?.to_dtype(x.dtype())?;
    let padded = Tensor::cat(&[&pad, x, &pad], axis)?;
    let mut m = padded.narrow(axis, 0, n)?;
    for s in 1..k {
        m = m.maximum(&padded.narrow(axis, s, n)?)?;
    }
    Ok(m)
}

/// Nearest-neighbour upsampling by 2 of (N, C, H, W) -> (N, C, 2H, 2W).
pub fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h, 1, w, 1))?
        .broadcast_as((n, c, h, 2, w, 2))?
        .contiguous()?
        .reshape((n, c, 2 * h, 2 * w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn atan_matches_std_and_its_gradient() {
        let x = Var::new(&[-2.0f64, 0.0, 0.5, 3.0], &Device::Cpu).unwrap();
        let y = atan(x.as_tensor()).unwrap();
        let v: Vec<f64> = y.to_vec1().unwrap();
        for (a, b) in v.iter().zip([-2.0f64, 0.0, 0.5, 3.0]) {
            assert!((a - b.atan()).abs() < 1e-15);
        }
        let g = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f64> = g.get(x.as_tensor()).unwrap().to_vec1().unwrap();
        for (a, b) in g.iter().zip([-2.0f64, 0.0, 0.5, 3.0]) {
            assert!((a - 1.0 / (1.0 + b * b)).abs() < 1e-15);
        }
    }

    #[test]
    fn stable_bce_is_finite_and_correct() {
        let x = Tensor::new(&[-200.0f32, -1.0, 0.0, 2.0, 200.0], &Device::Cpu).unwrap();
        let t = Tensor::new(&[0.0f32, 1.0, 0.5, 0.0, 1.0], &Device::Cpu).unwrap();
        let l: Vec<f32> = bce_with_logits(&x, &t).unwrap().to_vec1().unwrap();
        let reference = |x: f64, t: f64| {
            let p = 1.0 / (1.0 + (-x).exp());
            -(t * p.ln() + (1.0 - t) * (1.0 - p).ln())
        };
        assert!(l[0].abs() < 1e-6 && l[4].abs() < 1e-6, "{l:?}");
        assert!((l[1] as f64 - reference(-1.0, 1.0)).abs() < 1e-6);
        assert!((l[2] as f64 - reference(0.0, 0.5)).abs() < 1e-6);
        assert!((l[3] as f64 - reference(2.0, 0.0)).abs() < 1e-6);
    }

    #[test]
    fn max_pool_and_upsample_shapes_values_and_gradients() {
        let data: Vec<f32> = (0..16).map(|i| ((i * 7) % 16) as f32).collect();
        let x = Var::from_vec(data.clone(), (1, 1, 4, 4), &Device::Cpu).unwrap();
        let y = max_pool_same(x.as_tensor(), 3).unwrap();
        assert_eq!(y.dims(), &[1, 1, 4, 4]);
        let yv: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        for r in 0..4usize {
            for c in 0..4usize {
                let mut m = f32::MIN;
                for rr in r.saturating_sub(1)..=(r + 1).min(3) {
                    for cc in c.saturating_sub(1)..=(c + 1).min(3) {
                        m = m.max(data[rr * 4 + cc]);
                    }
                }
                assert_eq!(yv[r * 4 + c], m);
            }
        }
        // The gradient lands on the maxima only and sums to the number of outputs.
        let g = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((g.iter().sum::<f32>() - 16.0).abs() < 1e-5);
        let u = upsample2(x.as_tensor()).unwrap();
        assert_eq!(u.dims(), &[1, 1, 8, 8]);
        let uv: Vec<f32> = u.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(uv[3 * 8 + 5], data[4 + 2]);
        let g = u.sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(g.iter().all(|v| *v == 4.0));
    }
}
