//! BatchNorm against candle-nn's (train and eval: outputs, gradients, running statistics),
//! its gradients against finite differences in f64, and checkpoints shared with candle-nn
//! layers through `VarMap` safetensors in both directions.

mod common;

use candle_core::{DType, Device, Module, ModuleT, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::{assert_close, rand_t, rng};

/// A candle-nn BatchNorm and ours over the same VarMap contents.
fn bn_pair(
    c: usize,
    dtype: DType,
    seed: u64,
) -> Result<(candle_nn::BatchNorm, nn::BatchNorm, VarMap, VarMap)> {
    let (vm0, vm1) = (VarMap::new(), VarMap::new());
    let dev = Device::Cpu;
    let b0 = candle_nn::batch_norm(
        c,
        candle_nn::BatchNormConfig::default(),
        VarBuilder::from_varmap(&vm0, dtype, &dev),
    )?;
    let b1 = nn::batch_norm(
        c,
        nn::BatchNormConfig::default(),
        VarBuilder::from_varmap(&vm1, dtype, &dev),
    )?;
    // Non-trivial gamma, beta and running statistics, identical in both maps.
    let mut r = rng(seed);
    for name in ["weight", "bias", "running_mean", "running_var"] {
        let v = (rand_t(&mut r, c, dtype)?
            + if name.contains("var") || name == "weight" {
                1.5
            } else {
                0.0
            })?;
        vm0.data().lock().unwrap()[name].set(&v)?;
        vm1.data().lock().unwrap()[name].set(&v)?;
    }
    Ok((b0, b1, vm0, vm1))
}

fn grads_of(
    f: impl Fn(&Tensor) -> Result<Tensor>,
    x: &Tensor,
    vm: &VarMap,
    r: &Tensor,
) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
    let xv = Var::from_tensor(x)?;
    let y = f(xv.as_tensor())?;
    let g = (&y * r)?.sum_all()?.backward()?;
    let data = vm.data().lock().unwrap();
    let gw = g.get(data["weight"].as_tensor()).expect("dgamma").clone();
    let gb = g.get(data["bias"].as_tensor()).expect("dbeta").clone();
    Ok((y, g.get(xv.as_tensor()).expect("dx").clone(), gw, gb))
}

#[test]
fn batch_norm_matches_candle_nn_in_train_and_eval() -> Result<()> {
    for (i, &(n, c, h, w)) in [
        (1, 1, 3, 5),
        (2, 3, 4, 4),
        (4, 8, 7, 3),
        (3, 2, 1, 1),
        (32, 4, 8, 8),
    ]
    .iter()
    .enumerate()
    {
        for dtype in [DType::F32, DType::F64] {
            let seed = 40 + i as u64;
            let (b0, b1, vm0, vm1) = bn_pair(c, dtype, seed)?;
            let mut r = rng(seed + 1);
            let x = ((rand_t(&mut r, (n, c, h, w), dtype)? * 3.0)? + 0.7)?;
            let dy = rand_t(&mut r, (n, c, h, w), dtype)?;
            for train in [true, false] {
                let what = format!("bn {:?} train={train} {dtype:?}", (n, c, h, w));
                let (y0, dx0, dg0, db0) = grads_of(|x| b0.forward_t(x, train), &x, &vm0, &dy)?;
                let (y1, dx1, dg1, db1) = grads_of(|x| b1.forward_t(x, train), &x, &vm1, &dy)?;
                assert_close(&format!("{what} fwd"), &y1, &y0, 1e-5);
                assert_close(&format!("{what} dx"), &dx1, &dx0, 1e-4);
                assert_close(&format!("{what} dgamma"), &dg1, &dg0, 1e-4);
                assert_close(&format!("{what} dbeta"), &db1, &db0, 1e-4);
                assert_close(
                    &format!("{what} running mean"),
                    b1.running_mean(),
                    b0.running_mean(),
                    1e-5,
                );
                assert_close(
                    &format!("{what} running var"),
                    b1.running_var(),
                    b0.running_var(),
                    1e-5,
                );
            }
        }
    }
    Ok(())
}

#[test]
fn batch_norm_without_affine_matches_candle_nn() -> Result<()> {
    let dev = Device::Cpu;
    let (vm0, vm1) = (VarMap::new(), VarMap::new());
    let cfg0 = candle_nn::BatchNormConfig {
        affine: false,
        ..Default::default()
    };
    let cfg1 = nn::BatchNormConfig {
        affine: false,
        ..Default::default()
    };
    let b0 = candle_nn::batch_norm(3, cfg0, VarBuilder::from_varmap(&vm0, DType::F32, &dev))?;
    let b1 = nn::batch_norm(3, cfg1, VarBuilder::from_varmap(&vm1, DType::F32, &dev))?;
    let x = rand_t(&mut rng(3), (2, 3, 4, 5), DType::F32)?;
    for train in [true, false] {
        assert_close(
            "bn no affine",
            &b1.forward_t(&x, train)?,
            &b0.forward_t(&x, train)?,
            1e-5,
        );
    }
    Ok(())
}

/// Directional central differences of `sum(BN(x) * r)` in x, gamma and beta (train mode: the
/// batch statistics depend on x, so this checks the full closed-form gradient).
#[test]
fn batch_norm_gradients_match_finite_differences() -> Result<()> {
    for (i, &shape) in [(1, 2, 3, 3), (3, 4, 5, 2), (2, 1, 1, 7)]
        .iter()
        .enumerate()
    {
        let seed = 70 + i as u64;
        let mut r = rng(seed);
        let c = shape.1;
        let x = ((rand_t(&mut r, shape, DType::F64)? * 2.0)? + 0.3)?;
        let gamma = (rand_t(&mut r, c, DType::F64)? + 1.5)?;
        let beta = rand_t(&mut r, c, DType::F64)?;
        let dy = rand_t(&mut r, shape, DType::F64)?;
        let f = |x: &Tensor, g: &Tensor, b: &Tensor| -> Result<Tensor> {
            Ok(nn::ops::batch_norm_train(x, g, b, 1e-5)?.0)
        };
        let eval = |x: &Tensor, g: &Tensor, b: &Tensor| -> Result<Tensor> {
            let a = (g * 0.7)?;
            nn::ops::channel_affine(x, &a, b)
        };
        for (name, op) in [
            (
                "train",
                &f as &dyn Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
            ),
            ("affine", &eval),
        ] {
            let vars = [
                Var::from_tensor(&x)?,
                Var::from_tensor(&gamma)?,
                Var::from_tensor(&beta)?,
            ];
            let y = op(
                vars[0].as_tensor(),
                vars[1].as_tensor(),
                vars[2].as_tensor(),
            )?;
            let g = (&y * &dy)?.sum_all()?.backward()?;
            let loss = |a: &[Tensor; 3]| -> Result<f64> {
                (op(&a[0], &a[1], &a[2])? * &dy)?
                    .sum_all()?
                    .to_scalar::<f64>()
            };
            for k in 0..3 {
                let grad = g.get(vars[k].as_tensor()).expect("grad");
                let v = rand_t(&mut r, grad.shape(), DType::F64)?;
                let eps = 1e-5;
                let mut plus = [x.clone(), gamma.clone(), beta.clone()];
                let mut minus = plus.clone();
                plus[k] = (&plus[k] + (&v * eps)?)?;
                minus[k] = (&minus[k] - (&v * eps)?)?;
                let fd = (loss(&plus)? - loss(&minus)?) / (2.0 * eps);
                let an = (grad * &v)?.sum_all()?.to_scalar::<f64>()?;
                let rel = (fd - an).abs() / an.abs().max(fd.abs()).max(1e-6);
                assert!(
                    rel < 1e-4,
                    "bn {name} {shape:?} arg {k}: fd {fd} vs analytic {an} ({rel:.2e})"
                );
            }
        }
    }
    Ok(())
}

/// Encoder block of the codec built from one set of layers, keyed like the model code.
struct Block<C, B> {
    conv: C,
    bn: B,
}

fn candle_block(vb: VarBuilder) -> Result<Block<candle_nn::Conv2d, candle_nn::BatchNorm>> {
    let cfg = candle_nn::Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    Ok(Block {
        conv: candle_nn::conv2d(2, 4, 4, cfg, vb.pp("conv"))?,
        bn: candle_nn::batch_norm(4, candle_nn::BatchNormConfig::default(), vb.pp("bn"))?,
    })
}

fn nn_block(vb: VarBuilder) -> Result<Block<nn::Conv2d, nn::BatchNorm>> {
    let cfg = nn::Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    Ok(Block {
        conv: nn::conv2d(2, 4, 4, cfg, vb.pp("conv"))?,
        bn: nn::batch_norm(4, Default::default(), vb.pp("bn"))?,
    })
}

fn candle_t(vb: VarBuilder) -> Result<candle_nn::ConvTranspose2d> {
    let cfg = candle_nn::ConvTranspose2dConfig {
        padding: 1,
        output_padding: 1,
        stride: 2,
        dilation: 1,
    };
    candle_nn::conv_transpose2d(4, 3, 3, cfg, vb.pp("up"))
}

fn nn_t(vb: VarBuilder) -> Result<nn::ConvTranspose2d> {
    let cfg = nn::ConvTranspose2dConfig {
        padding: 1,
        output_padding: 1,
        stride: 2,
        dilation: 1,
    };
    nn::conv_transpose2d(4, 3, 3, cfg, vb.pp("up"))
}

#[test]
fn checkpoints_round_trip_between_candle_nn_and_nn() -> Result<()> {
    let dev = Device::Cpu;
    let dir = std::env::temp_dir().join(format!("nn-roundtrip-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let x = rand_t(&mut rng(5), (2, 2, 8, 8), DType::F32)?;

    // candle-nn writes (after a training-mode pass, so the running statistics are not the
    // initial ones), nn reads.
    let vm0 = VarMap::new();
    let vb0 = VarBuilder::from_varmap(&vm0, DType::F32, &dev);
    let (b0, t0) = (candle_block(vb0.clone())?, candle_t(vb0)?);
    b0.bn.forward_t(&b0.conv.forward(&x)?, true)?;
    let y0 = t0.forward(&b0.bn.forward_t(&b0.conv.forward(&x)?, false)?)?;
    let p0 = dir.join("candle.safetensors");
    vm0.save(&p0)?;
    let mut vm1 = VarMap::new();
    let vb1 = VarBuilder::from_varmap(&vm1, DType::F32, &dev);
    let (b1, t1) = (nn_block(vb1.clone())?, nn_t(vb1)?);
    vm1.load(&p0)?;
    let y1 = t1.forward(&b1.bn.forward_t(&b1.conv.forward(&x)?, false)?)?;
    assert_close("candle-nn checkpoint in nn layers", &y1, &y0, 1e-5);

    // nn trains a step's worth of statistics and writes; candle-nn reads (also straight from the file's bytes).
    b1.bn.forward_t(&b1.conv.forward(&x)?, true)?;
    let y1 = t1.forward(&b1.bn.forward_t(&b1.conv.forward(&x)?, false)?)?;
    let p1 = dir.join("nn.safetensors");
    vm1.save(&p1)?;
    let mut vm2 = VarMap::new();
    let vb2 = VarBuilder::from_varmap(&vm2, DType::F32, &dev);
    let (b2, t2) = (candle_block(vb2.clone())?, candle_t(vb2)?);
    vm2.load(&p1)?;
    let y2 = t2.forward(&b2.bn.forward_t(&b2.conv.forward(&x)?, false)?)?;
    assert_close("nn checkpoint in candle-nn layers", &y2, &y1, 1e-5);
    let vb3 = VarBuilder::from_buffered_safetensors(std::fs::read(&p1)?, DType::F32, &dev)?;
    let (b3, t3) = (nn_block(vb3.clone())?, nn_t(vb3)?);
    let y3 = t3.forward(&b3.bn.forward_t(&b3.conv.forward(&x)?, false)?)?;
    assert_close("nn checkpoint from bytes", &y3, &y1, 0.0);
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
