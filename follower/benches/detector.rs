//! Detector speed at batch 1 on one thread (what a follower runs per frame):
//! `cargo bench -p follower --bench detector`. Prints the network's size and a table of
//! forward (network only) and detect (network + decode + NMS) times, as trained and with the
//! BatchNorms folded into the convolutions (what a follower runs,
//! `Detector::load_for_inference`).
//!
//! Set `DETECTOR_STEM=models/detector/<name>` to time a trained detector instead of a fresh
//! one (the forward cost is the same; NMS sees realistic candidate counts).
//! Set `DETECTOR_FINE=1` to time a fresh network with heads at strides 2 and 4.

use follower::detector::{Detector, DetectorConfig};
use ipc_types::GrayImage;
use std::time::Instant;

fn scene() -> GrayImage {
    let mut img = GrayImage::filled(64, 1.0);
    for (c, r) in [(5, 7), (20, 40), (33, 12), (50, 50), (44, 28), (12, 56)] {
        for dr in 0..4 {
            for dc in 0..4 {
                img.set(c + dc, r + dr, 0.0);
            }
        }
    }
    img
}

fn stats(mut t: Vec<f64>) -> (f64, f64, f64) {
    t.sort_by(f64::total_cmp);
    let mean = t.iter().sum::<f64>() / t.len() as f64;
    (t[0], t[t.len() / 2], mean)
}

fn main() -> anyhow::Result<()> {
    nn::set_threads(1)?;
    let det = match std::env::var("DETECTOR_STEM") {
        Ok(stem) => Detector::load(std::path::Path::new(&stem))?.0,
        // DETECTOR_FINE: a fresh network with heads at strides 2 and 4.
        Err(_) => match std::env::var("DETECTOR_FINE") {
            Ok(_) => Detector::new(DetectorConfig::with_strides([2, 4]), 1)?,
            Err(_) => Detector::new(DetectorConfig::default(), 1)?,
        },
    };
    let stem = std::env::temp_dir().join(format!("detector-bench-{}", std::process::id()));
    det.save(
        &stem,
        &follower::detector::DetectorManifest::new(det.config.clone()),
    )?;
    let bytes = std::fs::metadata(stem.with_extension("safetensors"))?.len();
    println!(
        "detector {:?}: {} parameters, {:.2} MB safetensors",
        det.config.widths,
        det.parameter_count(),
        bytes as f64 / 1e6
    );
    let img = scene();
    let x = det.input(&[&img])?;
    let iters = 300;
    let time = |det: &Detector| {
        nn::install(|| -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
            for _ in 0..30 {
                det.net.forward_t(&x, false)?;
            }
            let mut fwd = Vec::with_capacity(iters);
            for _ in 0..iters {
                let t0 = Instant::now();
                let o = det.net.forward_t(&x, false)?;
                std::hint::black_box(o);
                fwd.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            let mut full = Vec::with_capacity(iters);
            for _ in 0..iters {
                let t0 = Instant::now();
                std::hint::black_box(det.detect(&img)?);
                full.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            Ok((fwd, full))
        })
    };
    let (fwd, full) = time(&det)?;
    let (folded, _) = Detector::load_for_inference(&stem)?;
    let _ = std::fs::remove_file(stem.with_extension("safetensors"));
    let _ = std::fs::remove_file(stem.with_extension("json"));
    let (fwd_folded, full_folded) = time(&folded)?;
    println!("| batch 1, 1 thread | min ms | median ms | mean ms |");
    println!("|---|---|---|---|");
    for (name, t) in [
        ("forward", fwd),
        ("detect (forward + decode + NMS)", full),
        ("forward, BatchNorm folded", fwd_folded),
        ("detect, BatchNorm folded", full_folded),
    ] {
        let (min, med, mean) = stats(t);
        println!("| {name} | {min:.3} | {med:.3} | {mean:.3} |");
    }
    Ok(())
}
