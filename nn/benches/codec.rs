//! The issue-6 benchmark: the 64x64 codec (encoder 4x[Conv k4 s2 p1 + BN + ReLU]
//! 1->16->32->64->64 + Linear 1024->256; decoder Linear 256->64x4x4, 4x[ConvTranspose k3 s2 p1
//! op1 + BN + ReLU] 64->64->32->16->8, Conv 8->1 k3 p1 + sigmoid) built once from candle-nn's
//! layers and once from this crate's, side by side:
//!
//! - a training step at batch 32 on 2 threads (AdamW, MSE on the sigmoid + stable BCE with
//!   logits, weights 1 and 1),
//! - decoder and encoder forward at batch 1 on 1 thread (BatchNorm in eval mode),
//! - per layer at batch 32 on 2 threads: forward, and backward (forward + backward minus
//!   forward) of `sum(layer(x) * r)`.
//!
//! Usage: `cargo bench -p nn --bench codec [-- --quick]`. Each part runs in a child
//! process of its own with `RAYON_NUM_THREADS` set, because rayon's pool size is fixed per
//! process and candle reads that variable on every matmul. Prints Markdown tables.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Module, ModuleT, Tensor, Var};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};

/// Which implementation the layers use.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Candle,
    Nn,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Candle => "candle 0.11",
            Kind::Nn => "nn",
        }
    }
}

enum Conv {
    C(candle_nn::Conv2d),
    N(nn::Conv2d),
}

impl Conv {
    fn new(
        kind: Kind,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(match kind {
            Kind::Candle => {
                let cfg = candle_nn::Conv2dConfig {
                    padding: pad,
                    stride,
                    ..Default::default()
                };
                Conv::C(candle_nn::conv2d(cin, cout, k, cfg, vb)?)
            }
            Kind::Nn => Conv::N(nn::conv2d(
                cin,
                cout,
                k,
                nn::Conv2dConfig {
                    padding: pad,
                    stride,
                    dilation: 1,
                },
                vb,
            )?),
        })
    }
}

impl Module for Conv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Conv::C(c) => c.forward(x),
            Conv::N(c) => c.forward(x),
        }
    }
}

enum ConvT {
    C(candle_nn::ConvTranspose2d),
    N(nn::ConvTranspose2d),
}

impl ConvT {
    fn new(kind: Kind, cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(match kind {
            Kind::Candle => {
                let cfg = candle_nn::ConvTranspose2dConfig {
                    padding: 1,
                    output_padding: 1,
                    stride: 2,
                    dilation: 1,
                };
                ConvT::C(candle_nn::conv_transpose2d(cin, cout, 3, cfg, vb)?)
            }
            Kind::Nn => {
                let cfg = nn::ConvTranspose2dConfig {
                    padding: 1,
                    output_padding: 1,
                    stride: 2,
                    dilation: 1,
                };
                ConvT::N(nn::conv_transpose2d(cin, cout, 3, cfg, vb)?)
            }
        })
    }
}

impl Module for ConvT {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            ConvT::C(c) => c.forward(x),
            ConvT::N(c) => c.forward(x),
        }
    }
}

enum Bn {
    C(candle_nn::BatchNorm),
    N(nn::BatchNorm),
}

impl Bn {
    fn new(kind: Kind, c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(match kind {
            Kind::Candle => Bn::C(candle_nn::batch_norm(
                c,
                candle_nn::BatchNormConfig::default(),
                vb,
            )?),
            Kind::Nn => Bn::N(nn::batch_norm(c, nn::BatchNormConfig::default(), vb)?),
        })
    }
}

impl ModuleT for Bn {
    fn forward_t(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match self {
            Bn::C(b) => b.forward_t(x, train),
            Bn::N(b) => b.forward_t(x, train),
        }
    }
}

/// ReLU: candle's for the candle model, this crate's for the nn one.
fn relu(kind: Kind, x: &Tensor) -> candle_core::Result<Tensor> {
    match kind {
        Kind::Candle => x.relu(),
        Kind::Nn => nn::ops::relu(x),
    }
}

struct Encoder {
    kind: Kind,
    convs: Vec<(Conv, Bn)>,
    fc: candle_nn::Linear,
}

impl Encoder {
    fn new(kind: Kind, vb: VarBuilder) -> Result<Self> {
        let ch = [1, 16, 32, 64, 64];
        let convs = (0..4)
            .map(|i| {
                Ok((
                    Conv::new(kind, ch[i], ch[i + 1], 4, 2, 1, vb.pp(format!("c{i}")))?,
                    Bn::new(kind, ch[i + 1], vb.pp(format!("bn{i}")))?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            kind,
            convs,
            fc: candle_nn::linear(1024, 256, vb.pp("fc"))?,
        })
    }
    fn forward_t(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (c, b) in &self.convs {
            h = relu(self.kind, &b.forward_t(&c.forward(&h)?, train)?)?;
        }
        self.fc.forward(&h.flatten_from(1)?)
    }
}

struct Decoder {
    kind: Kind,
    fc: candle_nn::Linear,
    ups: Vec<(ConvT, Bn)>,
    out: Conv,
}

impl Decoder {
    fn new(kind: Kind, vb: VarBuilder) -> Result<Self> {
        let ch = [64, 64, 32, 16, 8];
        let ups = (0..4)
            .map(|i| {
                Ok((
                    ConvT::new(kind, ch[i], ch[i + 1], vb.pp(format!("t{i}")))?,
                    Bn::new(kind, ch[i + 1], vb.pp(format!("bn{i}")))?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            kind,
            fc: candle_nn::linear(256, 1024, vb.pp("fc"))?,
            ups,
            out: Conv::new(kind, 8, 1, 3, 1, 1, vb.pp("out"))?,
        })
    }
    /// Logits (N, 1, 64, 64).
    fn forward_t(&self, z: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mut h = self.fc.forward(z)?.reshape(((), 64, 4, 4))?;
        for (t, b) in &self.ups {
            h = relu(self.kind, &b.forward_t(&t.forward(&h)?, train)?)?;
        }
        self.out.forward(&h)
    }
}

struct Codec {
    vm: VarMap,
    enc: Encoder,
    dec: Decoder,
}

impl Codec {
    fn new(kind: Kind) -> Result<Self> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let enc = Encoder::new(kind, vb.pp("enc"))?;
        let dec = Decoder::new(kind, vb.pp("dec"))?;
        Ok(Self { vm, enc, dec })
    }
}

/// Stable BCE with logits, `relu(x) - x t + log(1 + exp(-|x|))`, averaged.
fn bce_with_logits(x: &Tensor, t: &Tensor) -> candle_core::Result<Tensor> {
    let l = ((x.relu()? - (x * t)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    l.mean_all()
}

/// Random binary 64x64 masks (obstacle-like blobs), seeded.
fn masks(n: usize, seed: u64) -> Result<Tensor> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut v = vec![0f32; n * 64 * 64];
    for img in v.chunks_mut(64 * 64) {
        for _ in 0..6 {
            let (cy, cx, rad) = (
                r.random_range(0..64) as f32,
                r.random_range(0..64) as f32,
                r.random_range(2.0..6.0f32),
            );
            for (i, p) in img.iter_mut().enumerate() {
                let (y, x) = ((i / 64) as f32, (i % 64) as f32);
                if (y - cy).powi(2) + (x - cx).powi(2) <= rad * rad {
                    *p = 1.0;
                }
            }
        }
    }
    Ok(Tensor::from_vec(v, (n, 1, 64, 64), &Device::Cpu)?)
}

/// Median wall time of `f` in ms over `iters` runs after `warm` unmeasured ones.
fn median_ms(warm: usize, iters: usize, f: impl FnMut() -> Result<()>) -> Result<f64> {
    Ok(times_ms(warm, iters, f)?[iters / 2])
}

/// Fastest run (the per-layer rows: on 2 shared cores a median of a few runs still moves by
/// 2x when another process wakes up; the minimum is the layer's own cost).
fn min_ms(warm: usize, iters: usize, f: impl FnMut() -> Result<()>) -> Result<f64> {
    Ok(times_ms(warm, iters, f)?[0])
}

/// Sorted wall times of `f` in ms.
fn times_ms(warm: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..warm {
        f()?;
    }
    let mut t: Vec<f64> = (0..iters)
        .map(|_| {
            let s = Instant::now();
            f().map(|_| s.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_>>()?;
    t.sort_by(|a, b| a.total_cmp(b));
    Ok(t)
}

fn train_step_ms(kind: Kind, quick: bool) -> Result<f64> {
    let m = Codec::new(kind)?;
    let mut opt = candle_nn::AdamW::new(
        m.vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-3,
            ..Default::default()
        },
    )?;
    let x = masks(32, 1)?;
    let iters = match (kind, quick) {
        (_, true) => 2,
        (Kind::Candle, false) => 5,
        (Kind::Nn, false) => 20,
    };
    median_ms(1, iters, || {
        let logits = m.dec.forward_t(&m.enc.forward_t(&x, true)?, true)?;
        let mse = (candle_nn::ops::sigmoid(&logits)? - &x)?
            .sqr()?
            .mean_all()?;
        let loss = (mse + bce_with_logits(&logits, &x)?)?;
        opt.backward_step(&loss)?;
        Ok(())
    })
}

fn infer_ms(kind: Kind, quick: bool) -> Result<(f64, f64)> {
    let m = Codec::new(kind)?;
    let x = masks(1, 2)?;
    let z = m.enc.forward_t(&x, false)?;
    let iters = if quick {
        5
    } else if kind == Kind::Candle {
        60
    } else {
        400
    };
    let dec = median_ms(3, iters, || {
        candle_nn::ops::sigmoid(&m.dec.forward_t(&z, false)?)?;
        Ok(())
    })?;
    let enc = median_ms(3, iters, || {
        m.enc.forward_t(&x, false)?;
        Ok(())
    })?;
    Ok((dec, enc))
}

/// Forward and backward ms of one layer on input shape `shape` (train mode).
fn layer_ms(
    f: &dyn Fn(&Tensor) -> candle_core::Result<Tensor>,
    shape: (usize, usize, usize, usize),
    quick: bool,
) -> Result<(f64, f64)> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let n = shape.0 * shape.1 * shape.2 * shape.3;
    let x = Var::from_vec(
        (0..n)
            .map(|_| r.random_range(-1.0..1.0f32))
            .collect::<Vec<_>>(),
        shape,
        &Device::Cpu,
    )?;
    let y = f(x.as_tensor())?;
    let rr = Tensor::rand(-1f32, 1f32, y.shape(), &Device::Cpu)?;
    let iters = if quick { 2 } else { 9 };
    let fwd = min_ms(1, iters, || {
        f(x.as_tensor())?;
        Ok(())
    })?;
    let both = min_ms(1, iters, || {
        (f(x.as_tensor())? * &rr)?.sum_all()?.backward()?;
        Ok(())
    })?;
    // The cost of the probe loss itself (product, sum and their backward), paid by both
    // implementations alike, is measured on a leaf of the output's shape and subtracted.
    let z = Var::from_tensor(&y.detach())?;
    let probe = min_ms(1, iters, || {
        (z.as_tensor() * &rr)?.sum_all()?.backward()?;
        Ok(())
    })?;
    Ok((fwd, (both - fwd - probe).max(0.0)))
}

fn part_train(quick: bool) -> Result<()> {
    if std::env::args().any(|a| a == "--only-nn") {
        println!(
            "nn training step: {:.1} ms",
            train_step_ms(Kind::Nn, quick)?
        );
        return Ok(());
    }
    let c = train_step_ms(Kind::Candle, quick)?;
    let n = train_step_ms(Kind::Nn, quick)?;
    println!(
        "| training step, batch 32, 2 threads | {c:.1} ms | {n:.1} ms | {:.1}x | 63 ms |",
        c / n
    );
    Ok(())
}

fn part_infer(quick: bool) -> Result<()> {
    let (cd, ce) = infer_ms(Kind::Candle, quick)?;
    let (nd, ne) = infer_ms(Kind::Nn, quick)?;
    println!(
        "| decoder forward, batch 1, 1 thread | {cd:.2} ms | {nd:.2} ms | {:.1}x | 0.87 ms |",
        cd / nd
    );
    println!(
        "| encoder forward, batch 1, 1 thread | {ce:.2} ms | {ne:.2} ms | {:.1}x | 0.74 ms |",
        ce / ne
    );
    Ok(())
}

fn part_layers(quick: bool) -> Result<()> {
    let (mc, mn) = (Codec::new(Kind::Candle)?, Codec::new(Kind::Nn)?);
    let b = 32;
    let mut rows: Vec<(String, [(f64, f64); 2])> = Vec::new();
    let ench = [1, 16, 32, 64, 64];
    let mut side = 64;
    for i in 0..4 {
        let s = (b, ench[i], side, side);
        let conv = |m: &Codec| -> (f64, f64) {
            layer_ms(&|x| m.enc.convs[i].0.forward(x), s, quick).unwrap()
        };
        rows.push((
            format!("enc conv{i} {}->{} k4 s2 @{side}", ench[i], ench[i + 1]),
            [conv(&mc), conv(&mn)],
        ));
        side /= 2;
        let s = (b, ench[i + 1], side, side);
        let bn = |m: &Codec| layer_ms(&|x| m.enc.convs[i].1.forward_t(x, true), s, quick).unwrap();
        rows.push((
            format!("enc bn{i} {}@{side}", ench[i + 1]),
            [bn(&mc), bn(&mn)],
        ));
    }
    let dech = [64, 64, 32, 16, 8];
    let mut side = 4;
    for i in 0..4 {
        let s = (b, dech[i], side, side);
        let t = |m: &Codec| layer_ms(&|x| m.dec.ups[i].0.forward(x), s, quick).unwrap();
        rows.push((
            format!(
                "dec convT{i} {}->{} k3 s2 @{side}->{}",
                dech[i],
                dech[i + 1],
                side * 2
            ),
            [t(&mc), t(&mn)],
        ));
        side *= 2;
        let s = (b, dech[i + 1], side, side);
        let bn = |m: &Codec| layer_ms(&|x| m.dec.ups[i].1.forward_t(x, true), s, quick).unwrap();
        rows.push((
            format!("dec bn{i} {}@{side}", dech[i + 1]),
            [bn(&mc), bn(&mn)],
        ));
    }
    let o = |m: &Codec| layer_ms(&|x| m.dec.out.forward(x), (b, 8, 64, 64), quick).unwrap();
    rows.push(("dec out conv 8->1 k3 @64".into(), [o(&mc), o(&mn)]));
    let mut tot = [0.0; 4];
    for (name, [(cf, cb), (nf, nb)]) in &rows {
        println!("| {name} | {cf:.2} | {cb:.2} | {nf:.2} | {nb:.2} |");
        for (t, v) in tot.iter_mut().zip([cf, cb, nf, nb]) {
            *t += v;
        }
    }
    println!(
        "| **sum** | {:.1} | {:.1} | {:.1} | {:.1} |",
        tot[0], tot[1], tot[2], tot[3]
    );
    Ok(())
}

fn child(part: &str, threads: usize, quick: bool) -> Result<()> {
    let exe = std::env::current_exe()?;
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("--part")
        .arg(part)
        .env("RAYON_NUM_THREADS", threads.to_string());
    if quick {
        cmd.arg("--quick");
    }
    let status = cmd.status().context("spawning the bench child")?;
    if !status.success() {
        bail!("bench part {part} failed: {status}");
    }
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    if let Some(i) = args.iter().position(|a| a == "--part") {
        let threads: usize = std::env::var("RAYON_NUM_THREADS")?.parse()?;
        nn::set_threads(threads)?;
        // Run on a pool thread so the pool's threads are the only busy ones (see nn::install).
        let part = args.get(i + 1).cloned();
        let install = !args.iter().any(|a| a == "--no-install");
        let run = move || match part.as_deref() {
            Some("train") => part_train(quick),
            Some("infer") => part_infer(quick),
            Some("layers") => part_layers(quick),
            p => bail!("unknown part {p:?}"),
        };
        return if install { nn::install(run) } else { run() };
    }
    println!(
        "| | {} | {} | speed-up | PyTorch 2.15 |",
        Kind::Candle.name(),
        Kind::Nn.name()
    );
    println!("|---|---|---|---|---|");
    child("train", 2, quick)?;
    child("infer", 1, quick)?;
    println!();
    println!("Per layer, batch 32, 2 threads, training mode (fastest of 9 runs, ms; backward = forward+backward of sum(layer(x) r), minus forward, minus that probe loss alone):");
    println!();
    println!("| layer | candle fwd | candle bwd | nn fwd | nn bwd |");
    println!("|---|---|---|---|---|");
    child("layers", 2, quick)?;
    Ok(())
}
