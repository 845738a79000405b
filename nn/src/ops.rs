//! The candle `CustomOp`s and the functions that apply them.
//!
//! Every op works on contiguous NCHW CPU tensors of dtype f32 or f64 (the public functions
//! make their inputs contiguous first) and has a backward pass built from other ops of this
//! module, so a training step never falls back to candle's slow paths:
//!
//! | op | forward | input grad | weight grad | bias grad |
//! |---|---|---|---|---|
//! | [`conv2d`] | im2col + GEMM | GEMM + col2im (= `conv_transpose2d`) | [`filter_grad`] | channel sum |
//! | [`conv_transpose2d`] | GEMM + col2im | im2col + GEMM (= `conv2d`) | [`filter_grad`] | channel sum |
//! | [`batch_norm_train`] | stats + per-channel affine | two-pass closed form | channel sums | channel sums |
//! | [`channel_affine`] | `x a_c + b_c` | `dy a_c` | `sum dy x` | `sum dy` |
//! | [`relu`] | `max(x, 0)` | `dy [y > 0]` | | |
//! | [`tanh`] | `tanh(x)` via `expf` | `dy (1 - y^2)` | | |
//!
//! [`filter_grad`]: crate::kernels

use candle_core::backend::BackendStorage;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};

use crate::error::{shape_err, NnError};
use crate::kernels::{self, conv_out, Geom};
use crate::Elem;

/// The contiguous slice of `s` that `l` describes, as `T`.
fn slice<'a, T: Elem>(op: &'static str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| shape_err(op, "input is not contiguous"))?;
    let v = T::cpu_storage_as_slice(s).map_err(|_| NnError::DType {
        op,
        dtype: s.dtype(),
    })?;
    Ok(&v[a..b])
}

fn dims4(op: &'static str, l: &Layout) -> Result<(usize, usize, usize, usize)> {
    match *l.dims() {
        [a, b, c, d] => Ok((a, b, c, d)),
        ref d => Err(shape_err(
            op,
            format!("expected a rank-4 tensor, got {d:?}"),
        )),
    }
}

/// Calls `$f::<f32>` or `$f::<f64>` by the dtype of the first storage.
macro_rules! dispatch {
    ($op:expr, $s:expr, $self:ident . $f:ident ( $($arg:expr),* )) => {
        match $s.dtype() {
            DType::F32 => $self.$f::<f32>($($arg),*),
            DType::F64 => $self.$f::<f64>($($arg),*),
            dtype => Err(NnError::DType { op: $op, dtype }.into()),
        }
    };
}

fn check_cpu(op: &'static str, ts: &[&Tensor]) -> Result<()> {
    if ts.iter().all(|t| t.device().is_cpu()) {
        Ok(())
    } else {
        Err(NnError::Device { op }.into())
    }
}

/// Stride, padding and dilation shared by the convolution ops.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvParams {
    pub stride: usize,
    pub pad: usize,
    pub dil: usize,
}

impl ConvParams {
    fn check(&self, op: &'static str) -> Result<()> {
        if self.stride == 0 || self.dil == 0 {
            return Err(NnError::Config {
                op,
                msg: "stride and dilation must be >= 1".into(),
            }
            .into());
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// conv2d

/// `y = conv2d(x, w) (+ b)`: x (N, C, H, W), w (O, C, KH, KW), b (O) -> y (N, O, OH, OW).
struct Conv2dOp(ConvParams);

impl Conv2dOp {
    const NAME: &'static str = "nn-conv2d";

    fn fwd<T: Elem>(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (n, c, h, wd) = dims4(op, x.1)?;
        let (o, c2, kh, kw) = dims4(op, w.1)?;
        if c != c2 {
            return Err(shape_err(
                op,
                format!("input has {c} channels, weight expects {c2}"),
            ));
        }
        let p = self.0;
        let (oh, ow) = match (
            conv_out(h, kh, p.stride, p.pad, p.dil),
            conv_out(wd, kw, p.stride, p.pad, p.dil),
        ) {
            (Some(a), Some(b)) => (a, b),
            _ => {
                return Err(shape_err(
                    op,
                    format!(
                        "kernel {kh}x{kw} (dilation {}) larger than padded input {h}x{wd}",
                        p.dil
                    ),
                ))
            }
        };
        let g = Geom {
            c,
            h,
            w: wd,
            kh,
            kw,
            stride: p.stride,
            pad: p.pad,
            dil: p.dil,
            oh,
            ow,
        };
        let bias = match b {
            Some((s, l)) => {
                let v = slice::<T>(op, s, l)?;
                if v.len() != o {
                    return Err(shape_err(
                        op,
                        format!("bias has {} elements, expected {o}", v.len()),
                    ));
                }
                Some(v)
            }
            None => None,
        };
        let mut out = vec![T::zero(); n * o * oh * ow];
        kernels::im2col_gemm(
            &g,
            slice(op, x.0, x.1)?,
            slice(op, w.0, w.1)?,
            o,
            bias,
            &mut out,
        );
        Ok((T::to_cpu_storage_owned(out), (n, o, oh, ow).into()))
    }

    /// Input and weight gradients, shared by the biased and unbiased forms.
    fn grads(&self, x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, _, h, wd) = x.dims4()?;
        let (_, _, kh, kw) = w.dims4()?;
        let (_, _, oh, ow) = dy.dims4()?;
        let p = self.0;
        // Rows/columns of the input that the last output position does not reach: the
        // transposed convolution recreates them as output padding (zero gradient there).
        let rem =
            |n: usize, k: usize, o: usize| n + 2 * p.pad - p.dil * (k - 1) - 1 - (o - 1) * p.stride;
        let dx = dy.apply_op2_no_bwd(
            w,
            &ConvTranspose2dOp {
                p,
                out_pad: (rem(h, kh, oh), rem(wd, kw, ow)),
            },
        )?;
        let dw = x.apply_op2_no_bwd(dy, &FilterGradOp { p, kh, kw })?;
        Ok((dx, dw))
    }
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), None))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = self.grads(x, w, &dy.contiguous()?)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), Some((s3, l3))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = self.grads(x, w, &dy)?;
        let db = dy.apply_op1_no_bwd(&ChannelSumOp)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

// ---------------------------------------------------------------------------------------------
// conv_transpose2d

/// `y = conv_transpose2d(x, w) (+ b)`: x (N, Cin, H, W), w (Cin, Cout, KH, KW), b (Cout) ->
/// y (N, Cout, OH, OW) with `OH = (H - 1) s - 2 p + d (KH - 1) + 1 + out_pad.0`.
struct ConvTranspose2dOp {
    p: ConvParams,
    out_pad: (usize, usize),
}

impl ConvTranspose2dOp {
    const NAME: &'static str = "nn-conv-transpose2d";

    fn fwd<T: Elem>(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (n, cin, h, wd) = dims4(op, x.1)?;
        let (cin2, cout, kh, kw) = dims4(op, w.1)?;
        if cin != cin2 {
            return Err(shape_err(
                op,
                format!("input has {cin} channels, weight expects {cin2}"),
            ));
        }
        let p = self.p;
        let size = |n: usize, k: usize, op_: usize| -> Option<usize> {
            let full = (n.checked_sub(1)? * p.stride + p.dil * (k - 1) + 1 + op_)
                .checked_sub(2 * p.pad)?;
            (full > 0).then_some(full)
        };
        let (oh, ow) = match (size(h, kh, self.out_pad.0), size(wd, kw, self.out_pad.1)) {
            (Some(a), Some(b)) => (a, b),
            _ => {
                return Err(shape_err(
                    op,
                    format!(
                        "empty output for input {h}x{wd}, kernel {kh}x{kw}, padding {}",
                        p.pad
                    ),
                ))
            }
        };
        let g = Geom {
            c: cout,
            h: oh,
            w: ow,
            kh,
            kw,
            stride: p.stride,
            pad: p.pad,
            dil: p.dil,
            oh: h,
            ow: wd,
        };
        let bias = match b {
            Some((s, l)) => {
                let v = slice::<T>(op, s, l)?;
                if v.len() != cout {
                    return Err(shape_err(
                        op,
                        format!("bias has {} elements, expected {cout}", v.len()),
                    ));
                }
                Some(v)
            }
            None => None,
        };
        let mut out = vec![T::zero(); n * cout * oh * ow];
        kernels::gemm_col2im(
            &g,
            slice(op, x.0, x.1)?,
            slice(op, w.0, w.1)?,
            cin,
            bias,
            &mut out,
        );
        Ok((T::to_cpu_storage_owned(out), (n, cout, oh, ow).into()))
    }

    fn grads(&self, x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, _, kh, kw) = w.dims4()?;
        // The adjoint of a transposed convolution is the convolution with the same weight.
        let dx = dy.apply_op2_no_bwd(w, &Conv2dOp(self.p))?;
        let dw = dy.apply_op2_no_bwd(x, &FilterGradOp { p: self.p, kh, kw })?;
        Ok((dx, dw))
    }
}

impl CustomOp2 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), None))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = self.grads(x, w, &dy.contiguous()?)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), Some((s3, l3))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = self.grads(x, w, &dy)?;
        let db = dy.apply_op1_no_bwd(&ChannelSumOp)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

// ---------------------------------------------------------------------------------------------
// weight gradient and per-channel reductions (forward-only ops used by the backward passes)

/// `(img (N, C, H, W), mat (N, M, OH, OW)) -> (M, C, KH, KW)`, `sum_n mat_n im2col(img_n)^T`.
struct FilterGradOp {
    p: ConvParams,
    kh: usize,
    kw: usize,
}

impl FilterGradOp {
    const NAME: &'static str = "nn-filter-grad";
    fn fwd<T: Elem>(
        &self,
        img: (&CpuStorage, &Layout),
        mat: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (n, c, h, w) = dims4(op, img.1)?;
        let (n2, m, oh, ow) = dims4(op, mat.1)?;
        let p = self.p;
        let expect = (
            conv_out(h, self.kh, p.stride, p.pad, p.dil),
            conv_out(w, self.kw, p.stride, p.pad, p.dil),
        );
        if n != n2 || expect != (Some(oh), Some(ow)) {
            return Err(shape_err(
                op,
                format!(
                    "image {:?} and gradient {:?} do not match",
                    img.1.dims(),
                    mat.1.dims()
                ),
            ));
        }
        let g = Geom {
            c,
            h,
            w,
            kh: self.kh,
            kw: self.kw,
            stride: p.stride,
            pad: p.pad,
            dil: p.dil,
            oh,
            ow,
        };
        let out = kernels::filter_grad(
            &g,
            slice::<T>(op, img.0, img.1)?,
            slice(op, mat.0, mat.1)?,
            m,
        );
        Ok((
            T::to_cpu_storage_owned(out),
            (m, c, self.kh, self.kw).into(),
        ))
    }
}

impl CustomOp2 for FilterGradOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2)))
    }
}

/// `(N, C, ...) -> (C)`: sum over everything but the channel axis (bias gradients).
struct ChannelSumOp;

/// Batch size, channels and spatial size `L` of an `(N, C, ...)` layout.
fn ncl(op: &'static str, l: &Layout) -> Result<(usize, usize, usize)> {
    match l.dims() {
        [n, c, rest @ ..] => Ok((*n, *c, rest.iter().product())),
        d => Err(shape_err(
            op,
            format!("expected at least 2 dimensions, got {d:?}"),
        )),
    }
}

impl ChannelSumOp {
    const NAME: &'static str = "nn-channel-sum";
    fn fwd<T: Elem>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, c, len) = ncl(Self::NAME, l)?;
        let (sum, _) = kernels::channel_sums(slice::<T>(Self::NAME, s, l)?, None, c, len);
        let out: Vec<T> = sum.into_iter().map(T::from_f64).collect();
        Ok((T::to_cpu_storage_owned(out), c.into()))
    }
}

impl CustomOp1 for ChannelSumOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s, self.fwd(s, l))
    }
}

/// `(dy, x) -> (2, C)` in f64: rows `sum dy` and `sum dy x` per channel.
struct ChannelDotOp;

impl ChannelDotOp {
    const NAME: &'static str = "nn-channel-dot";
    fn fwd<T: Elem>(
        &self,
        dy: (&CpuStorage, &Layout),
        x: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, len) = ncl(Self::NAME, dy.1)?;
        if dy.1.dims() != x.1.dims() {
            return Err(shape_err(Self::NAME, "gradient and input shapes differ"));
        }
        let (mut s, sx) = kernels::channel_sums(
            slice::<T>(Self::NAME, dy.0, dy.1)?,
            Some(slice(Self::NAME, x.0, x.1)?),
            c,
            len,
        );
        s.extend(sx);
        Ok((CpuStorage::F64(s), (2, c).into()))
    }
}

impl CustomOp2 for ChannelDotOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2)))
    }
}

/// `x -> (2, C)` in f64: rows mean and biased variance per channel (BatchNorm batch stats).
struct ChannelStatsOp;

impl ChannelStatsOp {
    const NAME: &'static str = "nn-channel-stats";
    fn fwd<T: Elem>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, len) = ncl(Self::NAME, l)?;
        if n * len < 2 {
            return Err(shape_err(
                Self::NAME,
                "batch statistics need at least 2 values per channel",
            ));
        }
        let (mut mean, var) = kernels::channel_stats(slice::<T>(Self::NAME, s, l)?, c, len);
        mean.extend(var);
        Ok((CpuStorage::F64(mean), (2, c).into()))
    }
}

impl CustomOp1 for ChannelStatsOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s, self.fwd(s, l))
    }
}

/// `(a, [b,] coef (3, C) f64) -> a p_c [+ b q_c] + r_c`, forward only.
struct ChannelLinearOp;

impl ChannelLinearOp {
    const NAME: &'static str = "nn-channel-linear";
    fn fwd<T: Elem>(
        &self,
        a: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
        coef: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (_, c, len) = ncl(op, a.1)?;
        let coef = slice::<f64>(op, coef.0, coef.1)?;
        if coef.len() != 3 * c {
            return Err(shape_err(op, "coefficients must be (3, C)"));
        }
        let to_t = |r: usize| -> Vec<T> {
            coef[r * c..(r + 1) * c]
                .iter()
                .map(|v| T::from_f64(*v))
                .collect()
        };
        let b = match b {
            Some((s, l)) => {
                if l.dims() != a.1.dims() {
                    return Err(shape_err(op, "operand shapes differ"));
                }
                Some(slice::<T>(op, s, l)?)
            }
            None => None,
        };
        let out = kernels::channel_affine(
            slice::<T>(op, a.0, a.1)?,
            b,
            &to_t(0),
            &to_t(1),
            &to_t(2),
            c,
            len,
        );
        Ok((T::to_cpu_storage_owned(out), a.1.shape().clone()))
    }
}

impl CustomOp2 for ChannelLinearOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), None, (s2, l2)))
    }
}

impl CustomOp3 for ChannelLinearOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), Some((s2, l2)), (s3, l3)))
    }
}

/// A (C) or (k, C) tensor as f64 values.
fn to_f64s(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

fn coef_tensor(rows: [&[f64]; 3], dev: &candle_core::Device) -> Result<Tensor> {
    let c = rows[0].len();
    let v: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(v, (3, c), dev)
}

// ---------------------------------------------------------------------------------------------
// BatchNorm (training mode) and the per-channel affine map (eval mode)

/// `(x (N, C, ...), gb (2, C) = [gamma; beta], stats (2, C) f64 = [mean; var]) ->
/// (x - mean) / sqrt(var + eps) gamma + beta`, where `stats` must be the batch statistics of
/// `x`: the backward pass differentiates through them (the training-mode gradient).
struct BnTrainOp {
    eps: f64,
}

impl BnTrainOp {
    const NAME: &'static str = "nn-batch-norm-train";
    fn fwd<T: Elem>(
        &self,
        x: (&CpuStorage, &Layout),
        gb: (&CpuStorage, &Layout),
        st: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (_, c, len) = ncl(op, x.1)?;
        let gb = slice::<T>(op, gb.0, gb.1)?;
        let st = slice::<f64>(op, st.0, st.1)?;
        if gb.len() != 2 * c || st.len() != 2 * c {
            return Err(shape_err(
                op,
                format!("parameters and statistics must be (2, {c})"),
            ));
        }
        let mut p = Vec::with_capacity(c);
        let mut r = Vec::with_capacity(c);
        for ch in 0..c {
            let a = gb[ch].to_f64() / (st[c + ch] + self.eps).sqrt();
            p.push(T::from_f64(a));
            r.push(T::from_f64(gb[c + ch].to_f64() - st[ch] * a));
        }
        let out = kernels::channel_affine(slice::<T>(op, x.0, x.1)?, None, &p, &p, &r, c, len);
        Ok((T::to_cpu_storage_owned(out), x.1.shape().clone()))
    }
}

impl CustomOp3 for BnTrainOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), (s3, l3)))
    }

    /// With `xh = (x - mu) istd`, `Sd = sum dy`, `Sx = sum dy xh`, `Nr = N L`:
    /// `dgamma = Sx`, `dbeta = Sd`,
    /// `dx = gamma istd (dy - Sd / Nr - xh Sx / Nr) = p dy + q x + r` per channel.
    fn bwd(
        &self,
        x: &Tensor,
        gb: &Tensor,
        st: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let c = x.dim(1)?;
        let nr = (x.elem_count() / c) as f64;
        let sums = to_f64s(&dy.apply_op2_no_bwd(x, &ChannelDotOp)?)?;
        let (gb_v, st_v) = (to_f64s(gb)?, to_f64s(st)?);
        let (mut dgb, mut p, mut q, mut r) =
            (vec![0.0; 2 * c], vec![0.0; c], vec![0.0; c], vec![0.0; c]);
        for ch in 0..c {
            let (mu, istd, gamma) = (st_v[ch], 1.0 / (st_v[c + ch] + self.eps).sqrt(), gb_v[ch]);
            let (sd, sdx) = (sums[ch], sums[c + ch]);
            let sx = istd * (sdx - mu * sd);
            dgb[ch] = sx;
            dgb[c + ch] = sd;
            p[ch] = gamma * istd;
            q[ch] = -gamma * istd * istd * sx / nr;
            r[ch] = -p[ch] * sd / nr - q[ch] * mu;
        }
        let coef = coef_tensor([&p, &q, &r], x.device())?;
        let dx = dy.apply_op3_no_bwd(x, &coef, &ChannelLinearOp)?;
        let dgb = Tensor::from_vec(dgb, (2, c), x.device())?.to_dtype(gb.dtype())?;
        Ok((Some(dx), Some(dgb), None))
    }
}

/// `(x (N, C, ...), a (C), b (C)) -> x a_c + b_c` (BatchNorm in eval mode).
struct ChannelAffineOp;

impl ChannelAffineOp {
    const NAME: &'static str = "nn-channel-affine";
    fn fwd<T: Elem>(
        &self,
        x: (&CpuStorage, &Layout),
        a: (&CpuStorage, &Layout),
        b: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let op = Self::NAME;
        let (_, c, len) = ncl(op, x.1)?;
        let (a, b) = (slice::<T>(op, a.0, a.1)?, slice::<T>(op, b.0, b.1)?);
        if a.len() != c || b.len() != c {
            return Err(shape_err(
                op,
                format!("scale and shift must have {c} elements"),
            ));
        }
        let out = kernels::channel_affine(slice::<T>(op, x.0, x.1)?, None, a, a, b, c, len);
        Ok((T::to_cpu_storage_owned(out), x.1.shape().clone()))
    }
}

impl CustomOp3 for ChannelAffineOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(Self::NAME, s1, self.fwd((s1, l1), (s2, l2), (s3, l3)))
    }
    fn bwd(
        &self,
        x: &Tensor,
        a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let c = x.dim(1)?;
        let sums = dy.apply_op2_no_bwd(x, &ChannelDotOp)?.to_dtype(a.dtype())?;
        let (db, da) = (sums.get(0)?, sums.get(1)?);
        let zeros = vec![0.0; c];
        let coef = coef_tensor([&to_f64s(a)?, &zeros, &zeros], x.device())?;
        let dx = dy.apply_op2_no_bwd(&coef, &ChannelLinearOp)?;
        Ok((Some(dx), Some(da), Some(db)))
    }
}

// ---------------------------------------------------------------------------------------------
// activations (ReLU, tanh, SiLU): one parallel pass each way

/// The activations: the gradient of ReLU and tanh is a function of the output, SiLU's of
/// the input ([`Activation::saves_input`]).
#[derive(Clone, Copy)]
enum Activation {
    /// `max(x, 0)`, backward `dy [y > 0]`. candle's own relu backward builds a zeros tensor,
    /// a comparison, a dtype cast and a product (four full-resolution passes and
    /// allocations), which at (32, 8, 64, 64) costs more than the convolution next to it.
    Relu,
    /// `tanh(x)`, backward `dy (1 - y^2)`; the forward via `expf` (see `Sealed::tanh_elem`).
    Tanh,
    /// `x sigmoid(x)`, backward `dy s (1 + x (1 - s))` from the input.
    Silu,
}

impl Activation {
    /// Whether the backward reads the input rather than the output.
    fn saves_input(self) -> bool {
        matches!(self, Activation::Silu)
    }
}

struct ActivationOp(Activation);

impl ActivationOp {
    fn fwd<T: Elem>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(self.name(), s, l)?;
        let out = match self.0 {
            Activation::Relu => kernels::relu(x),
            Activation::Tanh => kernels::tanh(x),
            Activation::Silu => kernels::silu(x),
        };
        Ok((T::to_cpu_storage_owned(out), l.shape().clone()))
    }
}

impl CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        match self.0 {
            Activation::Relu => "nn-relu",
            Activation::Tanh => "nn-tanh",
            Activation::Silu => "nn-silu",
        }
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        dispatch!(self.name(), s, self.fwd(s, l))
    }
    fn bwd(&self, x: &Tensor, y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let saved = if self.0.saves_input() { x } else { y };
        Ok(Some(
            dy.contiguous()?
                .apply_op2_no_bwd(saved, &ActivationBwdOp(self.0))?,
        ))
    }
}

/// `(dy, y) -> dx` (`(dy, x) -> dx` for SiLU), forward only.
struct ActivationBwdOp(Activation);

impl ActivationBwdOp {
    fn fwd<T: Elem>(
        &self,
        dy: (&CpuStorage, &Layout),
        y: (&CpuStorage, &Layout),
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        if dy.1.dims() != y.1.dims() {
            return Err(shape_err(op, "gradient and saved tensor shapes differ"));
        }
        let (d, y) = (slice::<T>(op, dy.0, dy.1)?, slice(op, y.0, y.1)?);
        let out = match self.0 {
            Activation::Relu => kernels::relu_bwd(d, y),
            Activation::Tanh => kernels::tanh_bwd(d, y),
            Activation::Silu => kernels::silu_bwd(d, y),
        };
        Ok((T::to_cpu_storage_owned(out), dy.1.shape().clone()))
    }
}

impl CustomOp2 for ActivationBwdOp {
    fn name(&self) -> &'static str {
        match self.0 {
            Activation::Relu => "nn-relu-bwd",
            Activation::Tanh => "nn-tanh-bwd",
            Activation::Silu => "nn-silu-bwd",
        }
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(self.name(), s1, self.fwd((s1, l1), (s2, l2)))
    }
}

// ---------------------------------------------------------------------------------------------
// public functions

/// `tanh(x)` elementwise, any shape: `Tensor::tanh`'s values within 1e-7 (f32; f64 is libm's)
/// at a quarter of its cost, with a one-pass parallel backward.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    check_cpu("nn-tanh", &[x])?;
    x.contiguous()?.apply_op1(ActivationOp(Activation::Tanh))
}

/// `x sigmoid(x)` (SiLU) elementwise, any shape: `Tensor::silu`'s values within 1e-6
/// relative (f32, through a vectorisable exp; f64 is libm's), with a one-pass parallel
/// backward from the input.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    check_cpu("nn-silu", &[x])?;
    x.contiguous()?.apply_op1(ActivationOp(Activation::Silu))
}

/// `max(x, 0)` elementwise, any shape, with a one-pass parallel backward (same values and
/// gradient as `Tensor::relu`, whose gradient at exactly 0 is 1 where this one's is 0).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    check_cpu("nn-relu", &[x])?;
    x.contiguous()?.apply_op1(ActivationOp(Activation::Relu))
}

/// 2-D convolution, the same maths and shapes as `Tensor::conv2d` (groups 1):
/// x (N, C, H, W), w (O, C, KH, KW), optional bias (O) -> (N, O, OH, OW) with
/// `OH = (H + 2 padding - dilation (KH - 1) - 1) / stride + 1`.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    padding: usize,
    stride: usize,
    dilation: usize,
) -> Result<Tensor> {
    let p = ConvParams {
        stride,
        pad: padding,
        dil: dilation,
    };
    p.check(Conv2dOp::NAME)?;
    check_cpu(Conv2dOp::NAME, &[x, w])?;
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, Conv2dOp(p)),
        None => x.apply_op2(&w, Conv2dOp(p)),
    }
}

/// 2-D transposed convolution, the same maths and shapes as `Tensor::conv_transpose2d`:
/// x (N, Cin, H, W), w (Cin, Cout, KH, KW), optional bias (Cout) -> (N, Cout, OH, OW) with
/// `OH = (H - 1) stride - 2 padding + dilation (KH - 1) + output_padding + 1`.
/// `output_padding` must be below `stride` (as in PyTorch for dilation 1).
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    padding: usize,
    output_padding: usize,
    stride: usize,
    dilation: usize,
) -> Result<Tensor> {
    let op = ConvTranspose2dOp::NAME;
    let p = ConvParams {
        stride,
        pad: padding,
        dil: dilation,
    };
    p.check(op)?;
    if output_padding >= stride {
        return Err(NnError::Config {
            op,
            msg: format!("output_padding {output_padding} must be < stride {stride}"),
        }
        .into());
    }
    check_cpu(op, &[x, w])?;
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let o = ConvTranspose2dOp {
        p,
        out_pad: (output_padding, output_padding),
    };
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, o),
        None => x.apply_op2(&w, o),
    }
}

/// Per-channel mean and biased variance over all axes but axis 1, as two (C) f64 tensors
/// (no gradient: used for running statistics and by [`batch_norm_train`]).
pub fn channel_stats(x: &Tensor) -> Result<(Tensor, Tensor)> {
    check_cpu(ChannelStatsOp::NAME, &[x])?;
    let st = x.detach().contiguous()?.apply_op1_no_bwd(&ChannelStatsOp)?;
    Ok((st.get(0)?, st.get(1)?))
}

/// BatchNorm with batch statistics: `(x - mean) / sqrt(var + eps) gamma + beta` per channel
/// of x (N, C, ...), differentiable in x, gamma and beta (C). Returns the output and the batch
/// mean and biased variance (f64, (C)) for the running statistics.
pub fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    check_cpu(BnTrainOp::NAME, &[x, gamma, beta])?;
    let x = x.contiguous()?;
    let st = x.detach().apply_op1_no_bwd(&ChannelStatsOp)?;
    let gb = Tensor::stack(&[gamma, beta], 0)?;
    let y = x.apply_op3(&gb, &st, BnTrainOp { eps })?;
    Ok((y, st.get(0)?, st.get(1)?))
}

/// `x a_c + b_c` per channel of x (N, C, ...), differentiable in all three (a, b are (C)).
pub fn channel_affine(x: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    check_cpu(ChannelAffineOp::NAME, &[x, a, b])?;
    x.contiguous()?
        .apply_op3(&a.contiguous()?, &b.contiguous()?, ChannelAffineOp)
}
