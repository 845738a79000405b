//! `cargo bench -p nn --bench metrics`: what SSIM costs per 64x64 image on one thread, alone
//! and in a batch of 32 (`ssim_batch`, as the codec's evaluation and the PPO reward use it).
//! Prints a Markdown table of the median, minimum and maximum over 9 runs. A benchmark, not
//! a test: the time depends on the machine and its load, so it asserts nothing.

use nn::metrics::{ssim, ssim_batch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

const SIDE: usize = 64;
const RUNS: usize = 9;

/// A sparse semantic-like image (white background, dark discs) and a noisy copy of it.
fn pair(rng: &mut ChaCha8Rng) -> (Vec<f32>, Vec<f32>) {
    let mut a = vec![1.0f32; SIDE * SIDE];
    for _ in 0..6 {
        let (cx, cy) = (rng.random_range(4.0..60.0), rng.random_range(4.0..60.0));
        for y in 0..SIDE {
            for x in 0..SIDE {
                if (x as f32 - cx).hypot(y as f32 - cy) < 2.5 {
                    a[y * SIDE + x] = 0.0;
                }
            }
        }
    }
    let b = a
        .iter()
        .map(|v| (v + rng.random_range(-0.1f32..0.1)).clamp(0.0, 1.0))
        .collect();
    (a, b)
}

/// Median, minimum and maximum of `RUNS` timings of `f`, each divided by `per`, in us.
fn time(per: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    let mut t: Vec<f64> = (0..RUNS)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e6 / per as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[RUNS / 2], t[0], t[RUNS - 1])
}

fn main() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pairs: Vec<(Vec<f32>, Vec<f32>)> = (0..32).map(|_| pair(&mut rng)).collect();
    let (a, b): (Vec<f32>, Vec<f32>) = pairs
        .iter()
        .flat_map(|(a, b)| a.iter().copied().zip(b.iter().copied()))
        .unzip();
    let reps = 50;
    let single = time(reps, || {
        for _ in 0..reps {
            std::hint::black_box(ssim(&pairs[0].0, &pairs[0].1, SIDE, 1.0).expect("ssim"));
        }
    });
    let batch = time(32, || {
        pool.install(|| std::hint::black_box(ssim_batch(&a, &b, SIDE, 1.0).expect("ssim_batch")));
    });
    println!("SSIM of a 64x64 image, one thread ({RUNS} runs):");
    println!();
    println!("| call | median (us/image) | min | max |");
    println!("|---|---:|---:|---:|");
    for (name, (med, lo, hi)) in [
        ("ssim, one image", single),
        ("ssim_batch, 32 images", batch),
    ] {
        println!("| {name} | {med:.1} | {lo:.1} | {hi:.1} |");
    }
}
