//! The one safe wrapper around `gemm::gemm`, and the only `unsafe` in this crate.
//!
//! `gemm::gemm` computes `dst := alpha dst + beta lhs rhs` on raw pointers with element
//! strides. [`matmul`] takes slices plus a shape and strides for each matrix, checks that every
//! element the shape and strides can address lies inside its slice, and only then calls it.
//! A matrix of `rows x cols` with row stride `rs` and column stride `cs` addresses offsets
//! `i rs + j cs` for `i < rows`, `j < cols`, whose maximum is `(rows-1) rs + (cols-1) cs`.

use gemm::Parallelism;

use crate::Elem;

/// A read-only strided matrix view: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct MatRef<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

/// A writable strided matrix view: element `(i, j)` is `data[i * rs + j * cs]`.
pub(crate) struct MatMut<'a, T> {
    pub data: &'a mut [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A row-major `rows x cols` matrix.
    pub fn rows(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
    /// The transpose of the row-major `cols x rows` matrix in `data` (no copy: swapped strides).
    pub fn transposed(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: 1,
            cs: rows,
        }
    }
}

impl<'a, T> MatMut<'a, T> {
    /// A row-major `rows x cols` matrix.
    pub fn rows(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
}

/// Largest offset a non-empty `rows x cols` view addresses, or `None` on overflow.
fn max_offset(rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    (rows - 1)
        .checked_mul(rs)?
        .checked_add((cols - 1).checked_mul(cs)?)
}

fn in_bounds(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    // The offsets are passed to gemm as isize, so the extent must also fit in isize (it does
    // whenever it is below a slice length, which is at most isize::MAX).
    matches!(max_offset(rows, cols, rs, cs), Some(m) if m < len)
}

/// `dst = lhs rhs` (or `dst += lhs rhs` when `accumulate`), multi-threaded with `threads > 1`.
///
/// Panics (a bug in this crate, never a user error) if the shapes disagree, a view addresses
/// past the end of its slice, or `dst`'s strides make two elements share one address.
pub(crate) fn matmul<T: Elem>(
    dst: MatMut<'_, T>,
    accumulate: bool,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    threads: usize,
) {
    let (m, n, k) = (dst.rows, dst.cols, lhs.cols);
    assert!(
        lhs.rows == m && rhs.cols == n && rhs.rows == k,
        "matmul shape mismatch"
    );
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        in_bounds(dst.data.len(), m, n, dst.rs, dst.cs),
        "dst view out of bounds"
    );
    // Distinct (i, j) must map to distinct offsets, or gemm's threads would race on one
    // element: either rows are at least a full row of columns apart, or the reverse.
    let disjoint = (dst.cs >= 1 && dst.rs >= n * dst.cs) || (dst.rs >= 1 && dst.cs >= m * dst.rs);
    assert!(disjoint, "dst view overlaps itself");
    if k == 0 {
        // An empty sum; gemm would not read lhs/rhs, but their views cannot be checked.
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst.data[i * dst.rs + j * dst.cs] = T::zero();
                }
            }
        }
        return;
    }
    assert!(
        in_bounds(lhs.data.len(), m, k, lhs.rs, lhs.cs),
        "lhs view out of bounds"
    );
    assert!(
        in_bounds(rhs.data.len(), k, n, rhs.rs, rhs.cs),
        "rhs view out of bounds"
    );
    let parallelism = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: gemm reads lhs at offsets i*lhs.rs + l*lhs.cs (i < m, l < k), rhs at
    // l*rhs.rs + j*rhs.cs (l < k, j < n) and reads/writes dst at i*dst.rs + j*dst.cs; the
    // asserts above prove each maximum offset is inside its slice (all strides are
    // non-negative, so the minimum is 0), and every stride fits in isize because it is at most
    // a slice length. `dst` is a unique borrow, so it aliases neither input, and its offsets
    // are pairwise distinct (checked), so gemm's threads write disjoint elements. `T` is f32
    // or f64 (the only `Elem` impls), both supported by gemm, so it does not panic on type.
    // With read_dst = false gemm never reads dst, so uninitialised-looking zeros are fine.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.data.as_mut_ptr(),
            dst.cs as isize,
            dst.rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            parallelism,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_matches_naive_with_transposed_views() {
        let (m, n, k) = (3, 5, 4);
        let a: Vec<f64> = (0..m * k).map(|v| v as f64 * 0.5 - 2.0).collect();
        let bt: Vec<f64> = (0..n * k).map(|v| (v as f64).sin()).collect(); // (n, k) row-major
        let mut c = vec![1.0; m * n];
        matmul(
            MatMut::rows(&mut c, m, n),
            true,
            MatRef::rows(&a, m, k),
            MatRef::transposed(&bt, k, n),
            1,
        );
        for i in 0..m {
            for j in 0..n {
                let want: f64 = 1.0 + (0..k).map(|l| a[i * k + l] * bt[j * k + l]).sum::<f64>();
                assert!((c[i * n + j] - want).abs() < 1e-12);
            }
        }
    }

    #[test]
    #[should_panic(expected = "out of bounds")]
    fn matmul_rejects_short_slices() {
        let a = vec![0f32; 5];
        let b = vec![0f32; 6];
        let mut c = vec![0f32; 4];
        matmul(
            MatMut::rows(&mut c, 2, 2),
            false,
            MatRef::rows(&a, 2, 3),
            MatRef::rows(&b, 3, 2),
            1,
        );
    }
}
