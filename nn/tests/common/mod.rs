//! Helpers shared by the integration tests: seeded random tensors and relative comparisons.
#![allow(dead_code)]

use candle_core::{DType, Device, Result, Shape, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Uniform(-1, 1) values of `shape` in `dtype`, drawn from `rng` (the CPU device's own
/// generator cannot be seeded).
pub fn rand_t<S: Into<Shape>>(rng: &mut ChaCha8Rng, shape: S, dtype: DType) -> Result<Tensor> {
    let shape = shape.into();
    let v: Vec<f64> = (0..shape.elem_count())
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)
}

/// max |a - b| / max(max |b|, 1e-3): relative to the scale of the reference.
pub fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let a = a.to_dtype(DType::F64)?.flatten_all()?;
    let b = b.to_dtype(DType::F64)?.flatten_all()?;
    let diff = (&a - &b)?.abs()?.max(0)?.to_scalar::<f64>()?;
    let scale = b.abs()?.max(0)?.to_scalar::<f64>()?.max(1e-3);
    Ok(diff / scale)
}

pub fn assert_close(what: &str, a: &Tensor, b: &Tensor, tol: f64) {
    let e = rel_err(a, b).unwrap();
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
}
