//! Convolution and transposed convolution against candle's own ops (forward to 1e-5, all
//! gradients to 1e-4) and against central finite differences in f64, on random and edge-case
//! shapes, in both the batch-parallel and the within-item-parallel code paths.

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, rand_t, rng};
use rand::Rng;

/// One convolution case: (batch, cin, cout, h, w, k, stride, padding, dilation, out_pad).
#[derive(Clone, Copy, Debug)]
struct Case {
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    d: usize,
    op: usize,
}

/// Hand-picked edge cases: batch 1, odd and non-square sizes, kernel larger than the input,
/// stride larger than the kernel, zero padding, single channel in or out, dilation.
const EDGE: &[Case] = &[
    Case {
        n: 1,
        cin: 1,
        cout: 1,
        h: 5,
        w: 7,
        k: 3,
        s: 1,
        p: 0,
        d: 1,
        op: 0,
    },
    Case {
        n: 1,
        cin: 3,
        cout: 1,
        h: 9,
        w: 8,
        k: 3,
        s: 1,
        p: 1,
        d: 1,
        op: 0,
    },
    Case {
        n: 2,
        cin: 1,
        cout: 4,
        h: 7,
        w: 7,
        k: 4,
        s: 2,
        p: 1,
        d: 1,
        op: 1,
    },
    // kernel 5 on a 3x3 input (legal for conv with padding 1; always legal transposed)
    Case {
        n: 2,
        cin: 2,
        cout: 3,
        h: 3,
        w: 3,
        k: 5,
        s: 1,
        p: 1,
        d: 1,
        op: 0,
    },
    // stride 3 > kernel 2
    Case {
        n: 3,
        cin: 2,
        cout: 2,
        h: 8,
        w: 11,
        k: 2,
        s: 3,
        p: 0,
        d: 1,
        op: 2,
    },
    Case {
        n: 1,
        cin: 4,
        cout: 3,
        h: 6,
        w: 5,
        k: 3,
        s: 2,
        p: 2,
        d: 2,
        op: 1,
    },
    Case {
        n: 2,
        cin: 3,
        cout: 2,
        h: 4,
        w: 4,
        k: 1,
        s: 1,
        p: 0,
        d: 1,
        op: 0,
    },
    // the codec's shapes, scaled down
    Case {
        n: 2,
        cin: 8,
        cout: 4,
        h: 8,
        w: 8,
        k: 3,
        s: 2,
        p: 1,
        d: 1,
        op: 1,
    },
];

fn random_cases(seed: u64, count: usize) -> Vec<Case> {
    let mut r = rng(seed);
    (0..count)
        .map(|_| {
            let s = r.random_range(1..4);
            Case {
                n: r.random_range(1..4),
                cin: r.random_range(1..5),
                cout: r.random_range(1..5),
                h: r.random_range(3..10),
                w: r.random_range(3..10),
                k: r.random_range(1..5),
                s,
                p: r.random_range(0..3),
                d: r.random_range(1..3),
                op: r.random_range(0..s),
            }
        })
        .collect()
}

fn conv_ok(c: &Case) -> bool {
    c.h + 2 * c.p > c.d * (c.k - 1) && c.w + 2 * c.p > c.d * (c.k - 1)
}

/// candle 0.11.1's conv2d backward derives the output padding of its input gradient from the
/// height alone and applies it to both axes (`backprop.rs`), so its gradient has the wrong
/// width when the two axes leave different remainders. Those cases are checked against
/// finite differences only.
fn candle_conv_grad_ok(c: &Case) -> bool {
    let rem = |n: usize| (n + 2 * c.p - c.d * (c.k - 1) - 1) % c.s;
    rem(c.h) == rem(c.w)
}

fn convt_ok(c: &Case) -> bool {
    let out = |n: usize| ((n - 1) * c.s + c.d * (c.k - 1) + 1 + c.op) as isize - 2 * c.p as isize;
    out(c.h) > 0 && out(c.w) > 0
}

/// Forward output and gradients (x, w, b) of `sum(f(x, w, b) * r)` for a fixed random `r`.
fn run(
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    seed: u64,
) -> Result<(Tensor, [Tensor; 3])> {
    let (xv, wv, bv) = (
        Var::from_tensor(x)?,
        Var::from_tensor(w)?,
        Var::from_tensor(b)?,
    );
    let y = f(xv.as_tensor(), wv.as_tensor(), bv.as_tensor())?;
    let r = rand_t(&mut rng(seed), y.shape(), y.dtype())?;
    let g = (&y * r)?.sum_all()?.backward()?;
    let grads =
        [xv.as_tensor(), wv.as_tensor(), bv.as_tensor()].map(|v| g.get(v).expect("grad").clone());
    Ok((y, grads))
}

fn candle_conv(c: Case) -> impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor> {
    move |x, w, b| {
        x.conv2d(w, c.p, c.s, c.d, 1)?
            .broadcast_add(&b.reshape((1, (), 1, 1))?)
    }
}
fn nn_conv(c: Case) -> impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor> {
    move |x, w, b| nn::ops::conv2d(x, w, Some(b), c.p, c.s, c.d)
}
fn candle_convt(c: Case) -> impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor> {
    move |x, w, b| {
        x.conv_transpose2d(w, c.p, c.op, c.s, c.d)?
            .broadcast_add(&b.reshape((1, (), 1, 1))?)
    }
}
fn nn_convt(c: Case) -> impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor> {
    move |x, w, b| nn::ops::conv_transpose2d(x, w, Some(b), c.p, c.op, c.s, c.d)
}

fn inputs(c: &Case, transposed: bool, dtype: DType, seed: u64) -> Result<(Tensor, Tensor, Tensor)> {
    let mut r = rng(seed);
    let x = rand_t(&mut r, (c.n, c.cin, c.h, c.w), dtype)?;
    let (w, b) = if transposed {
        (
            rand_t(&mut r, (c.cin, c.cout, c.k, c.k), dtype)?,
            rand_t(&mut r, c.cout, dtype)?,
        )
    } else {
        (
            rand_t(&mut r, (c.cout, c.cin, c.k, c.k), dtype)?,
            rand_t(&mut r, c.cout, dtype)?,
        )
    };
    Ok((x, w, b))
}

fn check_against_candle(cases: &[Case]) -> Result<()> {
    for (i, c) in cases.iter().enumerate() {
        let seed = 100 + i as u64;
        if conv_ok(c) {
            // f32 forward to 1e-5; f64 gradients to 1e-4 (f32 ones too, to catch dtype slips).
            for dtype in [DType::F32, DType::F64] {
                let (x, w, b) = inputs(c, false, dtype, seed)?;
                if !candle_conv_grad_ok(c) {
                    let y0 = candle_conv(*c)(&x, &w, &b)?;
                    assert_close(
                        &format!("conv2d fwd {c:?} {dtype:?}"),
                        &nn_conv(*c)(&x, &w, &b)?,
                        &y0,
                        1e-5,
                    );
                    continue;
                }
                let (y0, g0) = run(candle_conv(*c), &x, &w, &b, seed)?;
                let (y1, g1) = run(nn_conv(*c), &x, &w, &b, seed)?;
                assert_close(&format!("conv2d fwd {c:?} {dtype:?}"), &y1, &y0, 1e-5);
                for (name, a, e) in [
                    ("dx", &g1[0], &g0[0]),
                    ("dw", &g1[1], &g0[1]),
                    ("db", &g1[2], &g0[2]),
                ] {
                    assert_close(&format!("conv2d {name} {c:?} {dtype:?}"), a, e, 1e-4);
                }
            }
        }
        if convt_ok(c) {
            for dtype in [DType::F32, DType::F64] {
                let (x, w, b) = inputs(c, true, dtype, seed)?;
                let (y0, g0) = run(candle_convt(*c), &x, &w, &b, seed)?;
                let (y1, g1) = run(nn_convt(*c), &x, &w, &b, seed)?;
                assert_close(&format!("conv_t fwd {c:?} {dtype:?}"), &y1, &y0, 1e-5);
                for (name, a, e) in [
                    ("dx", &g1[0], &g0[0]),
                    ("dw", &g1[1], &g0[1]),
                    ("db", &g1[2], &g0[2]),
                ] {
                    assert_close(&format!("conv_t {name} {c:?} {dtype:?}"), a, e, 1e-4);
                }
            }
        }
    }
    Ok(())
}

#[test]
fn conv_ops_match_candle_on_edge_cases() -> Result<()> {
    check_against_candle(EDGE)
}

#[test]
fn conv_ops_match_candle_on_random_shapes() -> Result<()> {
    check_against_candle(&random_cases(7, 40))
}

/// Both thread layouts (one thread; more threads than batch items, and fewer) give the same
/// result as candle.
#[test]
fn conv_ops_match_candle_in_every_thread_layout() -> Result<()> {
    let cases: Vec<Case> = EDGE
        .iter()
        .chain(random_cases(11, 6).iter())
        .copied()
        .collect();
    for t in [1, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap();
        pool.install(|| check_against_candle(&cases))?;
    }
    Ok(())
}

/// Directional central differences in f64: for random directions v of x, w and b,
/// `(L(t + e v) - L(t - e v)) / 2e` against `<grad L, v>`.
fn finite_difference_check(
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    seed: u64,
    what: &str,
) -> Result<()> {
    let (y, grads) = run(&f, x, w, b, seed)?;
    let r = rand_t(&mut rng(seed), y.shape(), DType::F64)?;
    let loss = |x: &Tensor, w: &Tensor, b: &Tensor| -> Result<f64> {
        (f(x, w, b)? * &r)?.sum_all()?.to_scalar::<f64>()
    };
    let mut dr = rng(seed + 1);
    let eps = 1e-5;
    for (i, g) in grads.iter().enumerate() {
        for _ in 0..2 {
            let v = rand_t(&mut dr, g.shape(), DType::F64)?;
            let mut plus = [x.clone(), w.clone(), b.clone()];
            let mut minus = plus.clone();
            plus[i] = (&plus[i] + (&v * eps)?)?;
            minus[i] = (&minus[i] - (&v * eps)?)?;
            let fd = (loss(&plus[0], &plus[1], &plus[2])? - loss(&minus[0], &minus[1], &minus[2])?)
                / (2.0 * eps);
            let an = (g * &v)?.sum_all()?.to_scalar::<f64>()?;
            let rel = (fd - an).abs() / an.abs().max(fd.abs()).max(1e-6);
            assert!(
                rel < 1e-4,
                "{what} arg {i}: finite difference {fd} vs analytic {an} (rel {rel:.2e})"
            );
        }
    }
    Ok(())
}

#[test]
fn conv_gradients_match_finite_differences() -> Result<()> {
    for (i, c) in EDGE.iter().chain(random_cases(23, 12).iter()).enumerate() {
        let seed = 500 + i as u64;
        if conv_ok(c) {
            let (x, w, b) = inputs(c, false, DType::F64, seed)?;
            finite_difference_check(nn_conv(*c), &x, &w, &b, seed, &format!("conv2d {c:?}"))?;
        }
        if convt_ok(c) {
            let (x, w, b) = inputs(c, true, DType::F64, seed)?;
            finite_difference_check(nn_convt(*c), &x, &w, &b, seed, &format!("conv_t {c:?}"))?;
        }
    }
    Ok(())
}

#[test]
fn conv_without_bias_matches_candle() -> Result<()> {
    let c = EDGE[2];
    let (x, w, _) = inputs(&c, false, DType::F64, 3)?;
    let y0 = x.conv2d(&w, c.p, c.s, c.d, 1)?;
    let y1 = nn::ops::conv2d(&x, &w, None, c.p, c.s, c.d)?;
    assert_close("conv2d no bias", &y1, &y0, 1e-12);
    let (x, w, _) = inputs(&c, true, DType::F64, 3)?;
    let y0 = x.conv_transpose2d(&w, c.p, c.op, c.s, c.d)?;
    let y1 = nn::ops::conv_transpose2d(&x, &w, None, c.p, c.op, c.s, c.d)?;
    assert_close("conv_t no bias", &y1, &y0, 1e-12);
    Ok(())
}

#[test]
fn non_contiguous_inputs_are_accepted() -> Result<()> {
    let mut r = rng(9);
    let x = rand_t(&mut r, (2, 3, 6, 5), DType::F32)?.transpose(2, 3)?; // (2, 3, 5, 6), strided
    let w = rand_t(&mut r, (4, 3, 3, 3), DType::F32)?;
    let y0 = x.contiguous()?.conv2d(&w, 1, 1, 1, 1)?;
    let y1 = nn::ops::conv2d(&x, &w, None, 1, 1, 1)?;
    assert_close("strided conv2d", &y1, &y0, 1e-5);
    Ok(())
}

#[test]
fn illegal_shapes_are_errors_not_panics() -> Result<()> {
    let mut r = rng(1);
    let x = rand_t(&mut r, (1, 2, 3, 3), DType::F32)?;
    let w5 = rand_t(&mut r, (1, 2, 5, 5), DType::F32)?;
    assert!(
        nn::ops::conv2d(&x, &w5, None, 0, 1, 1).is_err(),
        "kernel larger than unpadded input"
    );
    let w3 = rand_t(&mut r, (1, 3, 3, 3), DType::F32)?;
    assert!(
        nn::ops::conv2d(&x, &w3, None, 1, 1, 1).is_err(),
        "channel mismatch"
    );
    let wt = rand_t(&mut r, (2, 1, 3, 3), DType::F32)?;
    assert!(
        nn::ops::conv_transpose2d(&x, &wt, None, 1, 2, 2, 1).is_err(),
        "output_padding >= stride"
    );
    assert!(nn::ops::conv2d(&x, &w5, None, 1, 0, 1).is_err(), "stride 0");
    let xi = x.to_dtype(DType::U32)?;
    assert!(
        nn::ops::conv2d(&xi, &w3.to_dtype(DType::U32)?, None, 1, 1, 1).is_err(),
        "integer dtype"
    );
    Ok(())
}

#[test]
fn relu_matches_candle() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        let x = rand_t(&mut rng(13), (3, 5, 7, 9), dtype)?;
        let xv = Var::from_tensor(&x)?;
        let r = rand_t(&mut rng(14), x.shape(), dtype)?;
        let g0 = (xv.as_tensor().relu()? * &r)?.sum_all()?.backward()?;
        let dx0 = g0.get(xv.as_tensor()).unwrap().clone();
        let y1 = nn::ops::relu(xv.as_tensor())?;
        assert_close("relu fwd", &y1, &x.relu()?, 0.0);
        let g1 = (y1 * &r)?.sum_all()?.backward()?;
        assert_close("relu bwd", g1.get(xv.as_tensor()).unwrap(), &dx0, 0.0);
    }
    Ok(())
}

#[test]
fn silu_matches_candle() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        // Inputs over [-100, 100]: the exp's clamp at both ends is exercised too.
        let x = (rand_t(&mut rng(17), (4, 6, 33), dtype)? * 100.0)?;
        let x = Tensor::cat(&[&x, &(rand_t(&mut rng(18), (4, 6, 33), dtype)? * 4.0)?], 0)?;
        let xv = Var::from_tensor(&x)?;
        let r = rand_t(&mut rng(19), x.shape(), dtype)?;
        let g0 = (xv.as_tensor().silu()? * &r)?.sum_all()?.backward()?;
        let dx0 = g0.get(xv.as_tensor()).unwrap().clone();
        let y1 = nn::ops::silu(xv.as_tensor())?;
        assert_close("silu fwd", &y1, &x.silu()?, 1e-6);
        let g1 = (y1 * &r)?.sum_all()?.backward()?;
        assert_close("silu bwd", g1.get(xv.as_tensor()).unwrap(), &dx0, 1e-5);
    }
    // Relative precision over the range the detector sees, element by element.
    let xs: Vec<f32> = (-2000..=2000).map(|k| k as f32 / 100.0).collect();
    let y: Vec<f32> = nn::ops::silu(&Tensor::new(xs.as_slice(), &Device::Cpu)?)?.to_vec1()?;
    for (a, x) in y.iter().zip(&xs) {
        let want = (*x as f64) / (1.0 + (-(*x as f64)).exp());
        let err = ((*a as f64 - want) / want.abs().max(1e-30)).abs();
        assert!(
            err < 1e-6 || want.abs() < 1e-30,
            "silu({x}) = {a}, want {want}"
        );
    }
    Ok(())
}

#[test]
fn tanh_matches_candle() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        // Inputs spread over [-12, 12] so the small, middle and saturated ranges all occur.
        let x = (rand_t(&mut rng(15), (4, 6, 33), dtype)? * 12.0)?;
        let xv = Var::from_tensor(&x)?;
        let r = rand_t(&mut rng(16), x.shape(), dtype)?;
        let g0 = (xv.as_tensor().tanh()? * &r)?.sum_all()?.backward()?;
        let dx0 = g0.get(xv.as_tensor()).unwrap().clone();
        let y1 = nn::ops::tanh(xv.as_tensor())?;
        assert_close("tanh fwd", &y1, &x.tanh()?, 1e-6);
        let g1 = (y1 * &r)?.sum_all()?.backward()?;
        assert_close("tanh bwd", g1.get(xv.as_tensor()).unwrap(), &dx0, 1e-5);
    }
    // Tiny inputs keep their relative precision (the Taylor branch).
    let tiny = Tensor::new(&[1e-6f32, -3e-4, 5e-3], &Device::Cpu)?;
    let y: Vec<f32> = nn::ops::tanh(&tiny)?.to_vec1()?;
    for (a, b) in y.iter().zip([1e-6f32, -3e-4, 5e-3]) {
        assert!(((a - b.tanh()) / b).abs() < 1e-6, "{a} vs {}", b.tanh());
    }
    Ok(())
}
