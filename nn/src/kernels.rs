//! Slice-level kernels: im2col/col2im, the three GEMM-based convolution primitives, and the
//! per-channel reductions. No candle types here: everything is `&[T]` in NCHW order.
//!
//! # Geometry
//! A convolution relates an *image* of shape `(C, H, W)` and a *column grid* of shape
//! `(OH, OW)` through kernel offsets `(ki, kj)`:
//!
//! `ih = oh * s - p + ki * d`,  `iw = ow * s - p + kj * d`
//!
//! For `conv2d` the image is the input and the grid the output; for `conv_transpose2d` the
//! image is the *output* and the grid the input (the transposed convolution is the adjoint of
//! the convolution). `im2col` builds the `(C KH KW) x (OH OW)` matrix of image values at those
//! offsets (zero outside the image); `col2im` is its adjoint (scatter-add back into the image).
//!
//! # The three primitives (per batch item `n`, `L = OH OW`, `R = C KH KW`)
//! - [`im2col_gemm`]: `out_n (M x L) = A (M x R) im2col(img_n)` (+ bias per row):
//!   conv2d forward, conv_transpose2d input gradient.
//! - [`gemm_col2im`]: `img_n = col2im(A^T (R x M) mat_n (M x L))` (+ bias per channel):
//!   conv_transpose2d forward, conv2d input gradient.
//! - [`filter_grad`]: `dA (M x R) = sum_n mat_n im2col(img_n)^T`: both weight gradients.
//!
//! Work is split over the batch when there are at least as many items as threads (each item
//! is single-threaded, buffers reused per worker), otherwise inside each item (im2col rows,
//! col2im channels and the GEMM itself run in parallel): batch 32 trains on 2 threads, batch 1
//! infers on 1 or 2.

use rayon::prelude::*;

use crate::gemm::{matmul, MatMut, MatRef};
use crate::Elem;

/// Shapes of one convolution (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub dil: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    /// Rows of the im2col matrix, `C KH KW`.
    pub fn r(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Columns of the im2col matrix, `OH OW`.
    pub fn l(&self) -> usize {
        self.oh * self.ow
    }
    pub fn img_len(&self) -> usize {
        self.c * self.h * self.w
    }
    /// The grid positions `o` in `0..n_out` whose image index `o s + off` lies in `0..n_img`,
    /// as a half-open range.
    fn valid(&self, off: isize, n_img: usize, n_out: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = if off >= 0 {
            0
        } else {
            ((-off) as usize).div_ceil(s)
        };
        let room = n_img as isize - off;
        let hi = if room <= 0 {
            0
        } else {
            (room as usize).div_ceil(s).min(n_out)
        };
        (lo.min(hi), hi)
    }
}

/// Output size of a convolution along one axis: `(n + 2p - d (k - 1) - 1) / s + 1`, or `None`
/// when the (dilated) kernel does not fit in the padded input.
pub(crate) fn conv_out(n: usize, k: usize, s: usize, p: usize, d: usize) -> Option<usize> {
    let span = d * (k - 1) + 1;
    (n + 2 * p).checked_sub(span).map(|r| r / s + 1)
}

/// One im2col row: image channel `img_c` (H x W) sampled at kernel offset `(ki, kj)` over the
/// whole grid, into `dst` (length OH OW).
fn im2col_row<T: Elem>(g: &Geom, img_c: &[T], ki: usize, kj: usize, dst: &mut [T]) {
    let s = g.stride;
    let (oh_lo, oh_hi) = g.valid((ki * g.dil) as isize - g.pad as isize, g.h, g.oh);
    let off_w = (kj * g.dil) as isize - g.pad as isize;
    let (ow_lo, ow_hi) = g.valid(off_w, g.w, g.ow);
    dst[..oh_lo * g.ow].fill(T::zero());
    dst[oh_hi * g.ow..].fill(T::zero());
    for oh in oh_lo..oh_hi {
        let ih = oh * s + ki * g.dil - g.pad;
        let src = &img_c[ih * g.w..(ih + 1) * g.w];
        let row = &mut dst[oh * g.ow..(oh + 1) * g.ow];
        row[..ow_lo].fill(T::zero());
        row[ow_hi..].fill(T::zero());
        if ow_lo < ow_hi {
            // ow_lo * s + off_w >= 0 by construction of `valid`.
            let iw0 = (ow_lo as isize * s as isize + off_w) as usize;
            if s == 1 {
                row[ow_lo..ow_hi].copy_from_slice(&src[iw0..iw0 + (ow_hi - ow_lo)]);
            } else {
                for (o, v) in row[ow_lo..ow_hi].iter_mut().enumerate() {
                    *v = src[iw0 + o * s];
                }
            }
        }
    }
}

/// The adjoint of [`im2col_row`]: adds `col` (length OH OW) into image channel `img_c`.
fn col2im_row<T: Elem>(g: &Geom, col: &[T], ki: usize, kj: usize, img_c: &mut [T]) {
    let s = g.stride;
    let (oh_lo, oh_hi) = g.valid((ki * g.dil) as isize - g.pad as isize, g.h, g.oh);
    let off_w = (kj * g.dil) as isize - g.pad as isize;
    let (ow_lo, ow_hi) = g.valid(off_w, g.w, g.ow);
    if ow_lo >= ow_hi {
        return;
    }
    let iw0 = (ow_lo as isize * s as isize + off_w) as usize;
    for oh in oh_lo..oh_hi {
        let ih = oh * s + ki * g.dil - g.pad;
        let dst = &mut img_c[ih * g.w..(ih + 1) * g.w];
        let src = &col[oh * g.ow + ow_lo..oh * g.ow + ow_hi];
        if s == 1 {
            for (d, v) in dst[iw0..iw0 + src.len()].iter_mut().zip(src) {
                *d += *v;
            }
        } else {
            for (o, v) in src.iter().enumerate() {
                dst[iw0 + o * s] += *v;
            }
        }
    }
}

/// `col (R x L) = im2col(img)`; parallel over rows when `par`.
fn im2col<T: Elem>(g: &Geom, img: &[T], col: &mut [T], par: bool) {
    let (l, kk, hw) = (g.l(), g.kh * g.kw, g.h * g.w);
    let row = |(r, dst): (usize, &mut [T])| {
        let (ci, kij) = (r / kk, r % kk);
        im2col_row(g, &img[ci * hw..(ci + 1) * hw], kij / g.kw, kij % g.kw, dst);
    };
    if par {
        col.par_chunks_mut(l).enumerate().for_each(row);
    } else {
        col.chunks_mut(l).enumerate().for_each(row);
    }
}

/// `img += col2im(col)`; parallel over channels when `par` (each channel's rows touch only
/// that channel, so channels are independent).
fn col2im<T: Elem>(g: &Geom, col: &[T], img: &mut [T], par: bool) {
    let (l, kk, hw) = (g.l(), g.kh * g.kw, g.h * g.w);
    let chan = |(img_c, col_c): (&mut [T], &[T])| {
        for (kij, src) in col_c.chunks(l).enumerate() {
            col2im_row(g, src, kij / g.kw, kij % g.kw, img_c);
        }
    };
    if par {
        img.par_chunks_mut(hw)
            .zip(col.par_chunks(kk * l))
            .for_each(chan);
    } else {
        img.chunks_mut(hw).zip(col.chunks(kk * l)).for_each(chan);
    }
}

/// Runs `f` on a buffer of `len` elements with arbitrary contents, reusing this thread's
/// scratch allocation: a fresh multi-megabyte `Vec` per call is an mmap, page faults and an
/// munmap with TLB shootdowns every time (seen as ~15% of a training step). If the buffer is
/// already borrowed (a nested call on the same thread), a temporary one is used instead.
fn with_scratch<T: Elem, R>(len: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
    T::scratch().with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, T::zero());
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![T::zero(); len]),
    })
}

fn threads() -> usize {
    rayon::current_num_threads()
}

/// `out_n = a (m x R) im2col(img_n) + bias` for every batch item; `out` is `(N, m, L)`.
pub(crate) fn im2col_gemm<T: Elem>(
    g: &Geom,
    img: &[T],
    a: &[T],
    m: usize,
    bias: Option<&[T]>,
    out: &mut [T],
) {
    let (r, l) = (g.r(), g.l());
    let nb = out.len() / (m * l).max(1);
    let item = |img_n: &[T], out_n: &mut [T], nt: usize| {
        if let Some(b) = bias {
            for (row, bv) in out_n.chunks_mut(l).zip(b) {
                row.fill(*bv);
            }
        }
        let gemm = |colv: &[T], out_n: &mut [T]| {
            matmul(
                MatMut::rows(out_n, m, l),
                bias.is_some(),
                MatRef::rows(a, m, r),
                MatRef::rows(colv, r, l),
                nt,
            )
        };
        // A 1x1, stride-1, unpadded convolution's im2col is the image itself.
        if g.kh == 1 && g.kw == 1 && g.stride == 1 && g.pad == 0 {
            gemm(img_n, out_n);
        } else {
            with_scratch(r * l, |col| {
                im2col(g, img_n, col, nt > 1);
                gemm(col, out_n);
            });
        }
    };
    let nt = threads();
    if nb >= nt && nt > 1 {
        img.par_chunks(g.img_len())
            .zip(out.par_chunks_mut(m * l))
            .for_each(|(i, o)| item(i, o, 1));
    } else {
        for (i, o) in img.chunks(g.img_len()).zip(out.chunks_mut(m * l)) {
            item(i, o, nt);
        }
    }
}

/// `img_n = col2im(a^T mat_n) + bias` for every batch item; `a` is `(m x R)`, `mat` is
/// `(N, m, L)`, `img` is `(N, C, H, W)` and fully overwritten.
pub(crate) fn gemm_col2im<T: Elem>(
    g: &Geom,
    mat: &[T],
    a: &[T],
    m: usize,
    bias: Option<&[T]>,
    img: &mut [T],
) {
    let (r, l, hw) = (g.r(), g.l(), g.h * g.w);
    let item = |mat_n: &[T], img_n: &mut [T], nt: usize| {
        match bias {
            Some(b) => img_n.chunks_mut(hw).zip(b).for_each(|(c, bv)| c.fill(*bv)),
            None => img_n.fill(T::zero()),
        }
        with_scratch(r * l, |col| {
            matmul(
                MatMut::rows(col, r, l),
                false,
                MatRef::transposed(a, r, m),
                MatRef::rows(mat_n, m, l),
                nt,
            );
            col2im(g, col, img_n, nt > 1);
        });
    };
    let nb = img.len() / g.img_len().max(1);
    let nt = threads();
    if nb >= nt && nt > 1 {
        mat.par_chunks(m * l)
            .zip(img.par_chunks_mut(g.img_len()))
            .for_each(|(x, y)| item(x, y, 1));
    } else {
        for (x, y) in mat.chunks(m * l).zip(img.chunks_mut(g.img_len())) {
            item(x, y, nt);
        }
    }
}

/// `sum_n mat_n (m x L) im2col(img_n)^T`, an `(m x R)` matrix (a weight gradient).
pub(crate) fn filter_grad<T: Elem>(g: &Geom, img: &[T], mat: &[T], m: usize) -> Vec<T> {
    let (r, l) = (g.r(), g.l());
    let nb = mat.len() / (m * l).max(1);
    // Accumulate items [lo, hi) into `acc`; `first` decides whether gemm overwrites.
    let run = |lo: usize, hi: usize, acc: &mut [T], nt: usize| {
        let direct = g.kh == 1 && g.kw == 1 && g.stride == 1 && g.pad == 0;
        with_scratch(if direct { 0 } else { r * l }, |col| {
            for n in lo..hi {
                let img_n = &img[n * g.img_len()..(n + 1) * g.img_len()];
                let colv: &[T] = if direct {
                    img_n
                } else {
                    im2col(g, img_n, col, nt > 1);
                    col
                };
                matmul(
                    MatMut::rows(acc, m, r),
                    n > lo,
                    MatRef::rows(&mat[n * m * l..(n + 1) * m * l], m, l),
                    MatRef::transposed(colv, l, r),
                    nt,
                );
            }
        })
    };
    let nt = threads();
    let mut out = vec![T::zero(); m * r];
    if nb >= nt && nt > 1 {
        // One partial sum per thread, then a sum of the partials (m R is small).
        let parts: Vec<Vec<T>> = (0..nt)
            .into_par_iter()
            .map(|t| {
                let mut acc = vec![T::zero(); m * r];
                run(t * nb / nt, (t + 1) * nb / nt, &mut acc, 1);
                acc
            })
            .collect();
        for p in parts {
            out.iter_mut().zip(p).for_each(|(o, v)| *o += v);
        }
    } else {
        run(0, nb, &mut out, nt);
    }
    out
}

/// `(sum f(a_i, b_i).0, sum f(a_i, b_i).1)` in f64 with 8 independent accumulators per sum:
/// one sequential f64 sum is bound by the add latency (~4 cycles an element, 3 ms for a
/// (32, 8, 64, 64) BatchNorm backward); eight lanes let the compiler vectorise it.
fn lane_sums<T: Elem>(a: &[T], b: &[T], f: impl Fn(f64, f64) -> (f64, f64)) -> (f64, f64) {
    let (mut s, mut q) = ([0.0f64; 8], [0.0f64; 8]);
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (ca, cb) in ac.zip(bc) {
        for k in 0..8 {
            let (u, v) = f(ca[k].to_f64(), cb[k].to_f64());
            s[k] += u;
            q[k] += v;
        }
    }
    let (mut s, mut q) = (s.iter().sum::<f64>(), q.iter().sum::<f64>());
    for (x, y) in ar.iter().zip(br) {
        let (u, v) = f(x.to_f64(), y.to_f64());
        s += u;
        q += v;
    }
    (s, q)
}

/// Per-channel sums over batch and space of `dy` and, with `x`, of `dy * x`, for `(N, C, L)`
/// tensors. Accumulated in f64 (an f32 sum over 10^5 elements would lose digits).
pub(crate) fn channel_sums<T: Elem>(
    dy: &[T],
    x: Option<&[T]>,
    c: usize,
    l: usize,
) -> (Vec<f64>, Vec<f64>) {
    // One (n, c) slab per task: parallel over batch and channels alike, so a single-channel
    // layer is as parallel as a wide one.
    let slabs = dy.len() / l.max(1);
    let per_slab: Vec<(f64, f64)> = (0..slabs)
        .into_par_iter()
        .with_min_len(4)
        .map(|i| {
            let d = &dy[i * l..(i + 1) * l];
            match x {
                Some(x) => lane_sums(d, &x[i * l..(i + 1) * l], |a, b| (a, a * b)),
                None => lane_sums(d, d, |a, _| (a, 0.0)),
            }
        })
        .collect();
    let (mut s, mut sx) = (vec![0.0; c], vec![0.0; c]);
    for (i, (a, b)) in per_slab.into_iter().enumerate() {
        s[i % c] += a;
        sx[i % c] += b;
    }
    (s, sx)
}

/// Per-channel mean and biased variance of an `(N, C, L)` tensor (sum and sum of squares in
/// f64, so no second pass and no cancellation worth the name at these sizes).
pub(crate) fn channel_stats<T: Elem>(x: &[T], c: usize, l: usize) -> (Vec<f64>, Vec<f64>) {
    let slabs = x.len() / l.max(1);
    let per_slab: Vec<(f64, f64)> = (0..slabs)
        .into_par_iter()
        .with_min_len(4)
        .map(|i| {
            let x = &x[i * l..(i + 1) * l];
            lane_sums(x, x, |a, _| (a, a * a))
        })
        .collect();
    let count = (slabs / c.max(1) * l) as f64;
    let (mut mean, mut var) = (vec![0.0; c], vec![0.0; c]);
    for (i, (s, q)) in per_slab.into_iter().enumerate() {
        mean[i % c] += s;
        var[i % c] += q;
    }
    for (m, v) in mean.iter_mut().zip(var.iter_mut()) {
        *m /= count;
        *v = (*v / count - *m * *m).max(0.0);
    }
    (mean, var)
}

/// `out = a * p_c + b * q_c + r_c` per channel for `(N, C, L)` tensors (`b` optional): the
/// BatchNorm forward (`b` absent) and its input gradient (`a = dy`, `b = x`).
pub(crate) fn channel_affine<T: Elem>(
    a: &[T],
    b: Option<&[T]>,
    p: &[T],
    q: &[T],
    r: &[T],
    c: usize,
    l: usize,
) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    out.par_chunks_mut(l)
        .enumerate()
        .with_min_len(4)
        .for_each(|(i, o)| {
            let ch = i % c;
            let (pc, qc, rc) = (p[ch], q[ch], r[ch]);
            let av = &a[i * l..(i + 1) * l];
            match b {
                Some(b) => {
                    let bv = &b[i * l..(i + 1) * l];
                    for ((o, x), y) in o.iter_mut().zip(av).zip(bv) {
                        *o = *x * pc + *y * qc + rc;
                    }
                }
                None => {
                    for (o, x) in o.iter_mut().zip(av) {
                        *o = *x * pc + rc;
                    }
                }
            }
        });
    out
}

/// Elements per parallel task of the elementwise kernels (big enough to amortise a task).
const CHUNK: usize = 1 << 14;

/// `f` of every element, in parallel chunks.
fn map<T: Elem>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(o, x)| {
            for (o, x) in o.iter_mut().zip(x) {
                *o = f(*x);
            }
        });
    out
}

/// `f` of every pair of elements, in parallel chunks.
fn map2<T: Elem>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(o, (a, b))| {
            for ((o, a), b) in o.iter_mut().zip(a).zip(b) {
                *o = f(*a, *b);
            }
        });
    out
}

/// `max(x, 0)`.
pub(crate) fn relu<T: Elem>(x: &[T]) -> Vec<T> {
    map(x, |x| if x > T::zero() { x } else { T::zero() })
}

/// `dy` where the ReLU output `y` is positive, else 0.
pub(crate) fn relu_bwd<T: Elem>(dy: &[T], y: &[T]) -> Vec<T> {
    map2(dy, y, |d, y| if y > T::zero() { d } else { T::zero() })
}

/// `tanh(x)` elementwise (see `Sealed::tanh_elem` for why not libm's).
pub(crate) fn tanh<T: Elem>(x: &[T]) -> Vec<T> {
    map(x, T::tanh_elem)
}

/// `x sigmoid(x)`.
pub(crate) fn silu<T: Elem>(x: &[T]) -> Vec<T> {
    map(x, T::silu_elem)
}

/// `dy s (1 + x (1 - s))` with `s = sigmoid(x)`, the gradient through `silu(x)`.
pub(crate) fn silu_bwd<T: Elem>(dy: &[T], x: &[T]) -> Vec<T> {
    map2(dy, x, |d, x| {
        let s = x.sigmoid_elem();
        d * s * (T::one() + x * (T::one() - s))
    })
}

/// `dy (1 - y^2)`, the gradient through `y = tanh(x)`.
pub(crate) fn tanh_bwd<T: Elem>(dy: &[T], y: &[T]) -> Vec<T> {
    map2(dy, y, |d, y| d * (T::one() - y * y))
}
