//! Fast CPU convolutions for candle: the neural building blocks shared by the leader, the
//! followers and the training code.
//!
//! candle 0.11's CPU `conv_transpose2d` is a direct kernel parallel only over output channels,
//! conv2d's input gradient goes through it, and its reductions over non-last axes (every
//! conv-bias and BatchNorm backward) are single-threaded. This crate replaces those paths with
//! candle [`CustomOp`](candle_core::CustomOp2)s built on im2col/col2im and the `gemm` crate
//! (the version candle's own matmul uses), parallel over batch and space with rayon, in f32
//! and f64, each with a backward pass; and wraps them in layers with candle-nn's API and
//! parameter names, so model code reads as with candle-nn and loads the same safetensors.
//!
//! # Layout
//! - [`conv`]: [`Conv2d`], [`ConvTranspose2d`] and their configs and `VarBuilder` constructors.
//! - [`batch_norm`]: [`BatchNorm`] (training mode with batch statistics and running-stat
//!   updates, eval mode with running statistics).
//! - [`ops`]: the `CustomOp`s and the functions applying them (`conv2d`, `conv_transpose2d`,
//!   `batch_norm_train`, `channel_affine`, `channel_stats`, `relu`).
//! - `kernels`: slice-level im2col/col2im, the GEMM-based primitives, per-channel reductions.
//! - `gemm`: the one safe wrapper around `gemm::gemm`, which holds all of the crate's `unsafe`.
//! - [`metrics`]: image quality metrics, [`metrics::ssim`] (scikit-image's Gaussian SSIM),
//!   [`metrics::ssim_batch`] and [`metrics::psnr`].
//! - [`error`]: the error type, [`NnError`].
//!
//! # Invariant
//! Knows nothing of the swarm: depends only on candle, gemm, rayon, serde and thiserror;
//! all `unsafe` is the one checked wrapper in `gemm`.
//!
//! # Threads
//! The ops use the current rayon pool; candle's own ops read `RAYON_NUM_THREADS` on every
//! matmul and, when it is unset, re-read `/proc/cpuinfo` each time (70-120 us per call). Call
//! [`set_threads`] at the start of `main`, before any other thread exists, or set
//! `RAYON_NUM_THREADS` in the environment; then run the model inside [`install`] so that the
//! pool's threads are the only busy ones (on 2 shared cores, three runs each of the codec's
//! training step: 79-102 ms inside, 109-136 ms outside).
//!
//! # Speed (`cargo bench -p nn --bench codec`, 2 shared cores)
//! The 64x64 codec of issue 6 (two runs on a quiet machine): training step at batch 32 on 2
//! threads 350-436 ms with candle's layers, 59-71 ms with these (PyTorch 63 ms); decoder
//! forward at batch 1 on 1 thread 2.5-2.6 ms vs 0.31 ms (PyTorch 0.87 ms); encoder 0.71-0.74
//! ms vs 0.29 ms. Under load from other processes every number can double.
//!
//! # Example
//! ```
//! use candle_core::{DType, Device, Module, ModuleT, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//!
//! let vm = VarMap::new();
//! let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
//! let cfg = nn::Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
//! let conv = nn::conv2d_no_bias(1, 16, 4, cfg, vb.pp("c0"))?;
//! let bn = nn::batch_norm(16, Default::default(), vb.pp("bn0"))?;
//! let x = Tensor::zeros((2, 1, 64, 64), DType::F32, &Device::Cpu)?;
//! let y = nn::ops::relu(&bn.forward_t(&conv.forward(&x)?, true)?)?;
//! assert_eq!(y.dims(), &[2, 16, 32, 32]);
//! # Ok::<(), candle_core::Error>(())
//! ```

pub mod batch_norm;
pub mod conv;
pub mod error;
mod gemm;
mod kernels;
pub mod metrics;
pub mod ops;
pub mod store;

pub use batch_norm::{batch_norm, BatchNorm, BatchNormConfig};
pub use conv::{
    conv2d, conv2d_no_bias, conv_transpose2d, conv_transpose2d_no_bias, Conv2d, Conv2dConfig,
    ConvTranspose2d, ConvTranspose2dConfig,
};
pub use error::NnError;

/// The element types the kernels support: f32 (training and inference) and f64 (gradient
/// checks by finite differences). Sealed: `gemm::gemm` panics on any other type.
pub trait Elem: candle_core::WithDType + sealed::Sealed {}
impl Elem for f32 {}
impl Elem for f64 {}
mod sealed {
    use std::cell::RefCell;
    use std::thread::LocalKey;

    thread_local! {
        static SCRATCH_F32: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
        static SCRATCH_F64: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
    }

    pub trait Sealed: Sized + 'static {
        /// This thread's reusable im2col buffer for the type.
        fn scratch() -> &'static LocalKey<RefCell<Vec<Self>>>;
        /// The hyperbolic tangent, as [`crate::ops::tanh`] computes it.
        fn tanh_elem(self) -> Self;
        /// `x / (1 + exp(-x))`, as [`crate::ops::silu`] computes it.
        fn silu_elem(self) -> Self;
        /// The logistic sigmoid, as [`crate::ops::silu`]'s backward computes it.
        fn sigmoid_elem(self) -> Self;
    }
    /// `exp(x)` for f32 without a libm call, so that a loop of it vectorises: 2^(x log2 e)
    /// split into 2^n (built in the exponent bits) times 2^f, |f| <= 1/2, by its Taylor
    /// polynomial of degree 7 (truncation < 6e-9 relative, below f32's rounding). Inputs
    /// are clamped to [-87, 88], where 2^n stays a normal float. Why by hand: libm's `expf`
    /// is a call per element (the detector's SiLU spent 18% of a follower's CPU in it), and no
    /// maintained crate offers a vectorisable f32 exp on stable Rust.
    #[inline(always)]
    fn exp_f32(x: f32) -> f32 {
        let t = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
        // Round to nearest with the 1.5 * 2^23 trick (branch-free, vectorises).
        let n = (t + 12_582_912.0) - 12_582_912.0;
        let f = t - n;
        const C: [f32; 7] = [
            std::f32::consts::LN_2,
            0.240_226_5,
            0.055_504_11,
            0.009_618_129,
            0.001_333_356,
            1.540_353e-4,
            1.525_273e-5,
        ];
        let p = 1.0
            + f * (C[0]
                + f * (C[1] + f * (C[2] + f * (C[3] + f * (C[4] + f * (C[5] + f * C[6]))))));
        f32::from_bits(((n as i32 + 127) as u32) << 23) * p
    }
    impl Sealed for f32 {
        fn scratch() -> &'static LocalKey<RefCell<Vec<f32>>> {
            &SCRATCH_F32
        }
        /// `(1 - e) / (1 + e)` with `e = exp(-2 |x|)`: libm's `tanhf` goes through `expm1f`
        /// and is ~4x slower than `expf` (14 vs 3.3 ns per element measured here), which made
        /// it 42% of the MAPPO training's profile. Within 1e-7 of the exact value; below
        /// |x| = 1e-2 the odd Taylor pair `x - x^3 / 3` (error < 2e-11) keeps small inputs exact
        /// in relative terms.
        fn tanh_elem(self) -> f32 {
            let a = self.abs();
            if a < 1e-2 {
                return self - self * self * self / 3.0;
            }
            let e = (-2.0 * a.min(10.0)).exp();
            ((1.0 - e) / (1.0 + e)).copysign(self)
        }
        #[inline(always)]
        fn silu_elem(self) -> f32 {
            self / (1.0 + exp_f32(-self))
        }
        #[inline(always)]
        fn sigmoid_elem(self) -> f32 {
            1.0 / (1.0 + exp_f32(-self))
        }
    }
    impl Sealed for f64 {
        fn scratch() -> &'static LocalKey<RefCell<Vec<f64>>> {
            &SCRATCH_F64
        }
        fn tanh_elem(self) -> f64 {
            self.tanh()
        }
        fn silu_elem(self) -> f64 {
            self / (1.0 + (-self).exp())
        }
        fn sigmoid_elem(self) -> f64 {
            1.0 / (1.0 + (-self).exp())
        }
    }
}

/// Fixes the thread count of candle and of this crate to `n`: sets `RAYON_NUM_THREADS` (read
/// by candle on every matmul), `CANDLE_NUM_THREADS` to 1 unless set (see below), and builds
/// rayon's global pool with `n` threads.
///
/// Call it first thing in `main`, before any thread is spawned: changing the environment
/// while other threads may read it is a data race in libc. Fails if the global pool already
/// exists with another size (rayon's pool can be built only once per process).
pub fn set_threads(n: usize) -> Result<(), NnError> {
    let n = n.max(1);
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    // candle 0.11 runs large element-wise ops on its own "barrier pool" of pinned threads
    // that spin between jobs (`CANDLE_NUM_THREADS`, default: RAYON_NUM_THREADS). On 2 cores
    // they fight rayon's workers for the cores: a batch-32 detector step took 0.8-1.1 s with
    // it and 0.24-0.37 s without. The convolutions, the expensive part, are ours and use
    // rayon; candle's element-wise ops run on the calling thread.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    match rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
    {
        Ok(()) => Ok(()),
        Err(_) if rayon::current_num_threads() == n => Ok(()),
        Err(e) => Err(NnError::ThreadPool {
            requested: n,
            msg: e.to_string(),
        }),
    }
}

/// Runs `f` on a thread of rayon's global pool and waits for it.
///
/// On 2 cores with a 2-thread pool, a model run from `main` has three busy threads: `main`
/// doing candle's serial ops and two workers that spin for a while after each parallel op,
/// taking a core from `main`. Inside `install` the model runs on a worker itself, so the pool
/// is the only set of threads. Already on a worker, `f` just runs.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        // `join` called from outside the pool moves the whole call onto a worker and blocks
        // the caller until it is done.
        rayon::join(f, || ()).0
    }
}

/// Threads the ops of this crate will use (the size of the current rayon pool).
pub fn threads() -> usize {
    rayon::current_num_threads()
}
