//! `nn::metrics` against scikit-image: SSIM and PSNR of the fixed 64x64 pairs in
//! `fixtures/ssim_skimage.json` (written by `fixtures/gen_ssim_fixture.py`, which records the
//! versions it used) to 1e-6 absolute; `ssim_batch` against per-image `ssim`; identical
//! images; and every input error. Needs no Python.

use nn::metrics::{psnr, ssim, ssim_batch};
use nn::NnError;
use serde_json::Value;

const TOL: f64 = 1e-6;

struct Pair {
    name: String,
    data_range: f64,
    ssim: f64,
    psnr: f64,
    a: Vec<f32>,
    b: Vec<f32>,
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .expect("image is a list")
        .iter()
        // The generator checked that f64 parsing then a cast to f32 gives its float32.
        .map(|x| x.as_f64().expect("pixel is a number") as f32)
        .collect()
}

fn fixture() -> (usize, Vec<Pair>) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/ssim_skimage.json"
    );
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let side = doc["side"].as_u64().unwrap() as usize;
    let pairs = doc["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| Pair {
            name: p["name"].as_str().unwrap().to_owned(),
            data_range: p["data_range"].as_f64().unwrap(),
            ssim: p["ssim"].as_f64().unwrap(),
            psnr: p["psnr"].as_f64().unwrap(),
            a: floats(&p["a"]),
            b: floats(&p["b"]),
        })
        .collect::<Vec<_>>();
    assert!(pairs.len() >= 8, "fixture has {} pairs", pairs.len());
    for p in &pairs {
        assert_eq!(p.a.len(), side * side, "{}", p.name);
        assert_eq!(p.b.len(), side * side, "{}", p.name);
    }
    (side, pairs)
}

#[test]
fn ssim_and_psnr_match_scikit_image() {
    let (side, pairs) = fixture();
    let (mut worst_ssim, mut worst_psnr) = (0.0f64, 0.0f64);
    for p in &pairs {
        let s = ssim(&p.a, &p.b, side, p.data_range).unwrap();
        let q = psnr(&p.a, &p.b, p.data_range).unwrap();
        eprintln!(
            "{:30} ssim {s:.12} (skimage {:.12}, diff {:.1e})  psnr {q:.9} (diff {:.1e})",
            p.name,
            p.ssim,
            (s - p.ssim).abs(),
            (q - p.psnr).abs()
        );
        assert!(
            (s - p.ssim).abs() <= TOL,
            "{}: ssim {s} vs {}",
            p.name,
            p.ssim
        );
        assert!(
            (q - p.psnr).abs() <= TOL,
            "{}: psnr {q} vs {}",
            p.name,
            p.psnr
        );
        // SSIM is symmetric in its arguments, PSNR too.
        assert!((ssim(&p.b, &p.a, side, p.data_range).unwrap() - s).abs() <= 1e-12);
        assert_eq!(psnr(&p.b, &p.a, p.data_range).unwrap(), q);
        worst_ssim = worst_ssim.max((s - p.ssim).abs());
        worst_psnr = worst_psnr.max((q - p.psnr).abs());
    }
    eprintln!("max |diff|: ssim {worst_ssim:.1e}, psnr {worst_psnr:.1e}");
}

#[test]
fn ssim_batch_equals_per_image_ssim() {
    let (side, pairs) = fixture();
    // One data range for the whole batch: the [0, 1] pairs.
    let unit: Vec<&Pair> = pairs.iter().filter(|p| p.data_range == 1.0).collect();
    let a: Vec<f32> = unit.iter().flat_map(|p| p.a.iter().copied()).collect();
    let b: Vec<f32> = unit.iter().flat_map(|p| p.b.iter().copied()).collect();
    let batch = ssim_batch(&a, &b, side, 1.0).unwrap();
    assert_eq!(batch.len(), unit.len());
    for (s, p) in batch.iter().zip(&unit) {
        assert_eq!(*s, ssim(&p.a, &p.b, side, 1.0).unwrap(), "{}", p.name);
    }
    assert!(ssim_batch(&[], &[], side, 1.0).unwrap().is_empty());
}

#[test]
fn identical_images() {
    let (side, pairs) = fixture();
    for p in &pairs {
        let s = ssim(&p.a, &p.a, side, p.data_range).unwrap();
        assert!((s - 1.0).abs() <= 1e-12, "{}: ssim(a, a) = {s}", p.name);
        assert_eq!(psnr(&p.a, &p.a, p.data_range).unwrap(), f64::INFINITY);
    }
    // The smallest allowed side: one interior pixel.
    let img: Vec<f32> = (0..121).map(|i| (i % 7) as f32 / 7.0).collect();
    assert!((ssim(&img, &img, 11, 1.0).unwrap() - 1.0).abs() <= 1e-12);
}

/// The error of a call that must fail.
fn err<T: std::fmt::Debug>(r: Result<T, NnError>) -> NnError {
    r.expect_err("the call should have failed")
}

#[test]
fn errors() {
    let img = vec![0.5f32; 16 * 16];
    let short = vec![0.5f32; 16 * 16 - 1];
    let is_len = |e: NnError| matches!(e, NnError::MetricLength { .. });
    assert!(is_len(err(ssim(&img, &short, 16, 1.0))));
    assert!(is_len(err(ssim(&short, &img, 16, 1.0))));
    assert!(is_len(err(ssim(&img, &img, 15, 1.0))));
    assert!(is_len(err(ssim_batch(&img, &short, 16, 1.0))));
    assert!(is_len(err(ssim_batch(&short, &short, 16, 1.0))));
    assert!(is_len(err(psnr(&img, &short, 1.0))));
    assert!(is_len(err(psnr(&[], &[], 1.0))));

    let small = vec![0.5f32; 10 * 10];
    let too_small = |e: NnError| {
        matches!(
            e,
            NnError::ImageTooSmall {
                side: 10,
                min: 11,
                ..
            }
        )
    };
    assert!(too_small(err(ssim(&small, &small, 10, 1.0))));
    assert!(too_small(err(ssim_batch(&small, &small, 10, 1.0))));

    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut b = img.clone();
        b[37] = bad;
        let non_finite = |e: NnError, which: &str| matches!(e, NnError::NonFinite { index: 37, input, .. } if input == which);
        assert!(non_finite(err(ssim(&img, &b, 16, 1.0)), "b"));
        assert!(non_finite(err(ssim(&b, &img, 16, 1.0)), "a"));
        assert!(non_finite(err(ssim_batch(&img, &b, 16, 1.0)), "b"));
        assert!(non_finite(err(psnr(&b, &img, 1.0)), "a"));
    }

    for l in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let range = |e: NnError| matches!(e, NnError::DataRange { .. });
        assert!(range(err(ssim(&img, &img, 16, l))), "data_range {l}");
        assert!(range(err(ssim_batch(&img, &img, 16, l))), "data_range {l}");
        assert!(range(err(psnr(&img, &img, l))), "data_range {l}");
    }

    // The messages name the problem.
    let msg = err(ssim(&img, &short, 16, 1.0)).to_string();
    assert!(
        msg.contains("ssim") && msg.contains("255") && msg.contains("256"),
        "{msg}"
    );
    let msg = err(psnr(&img, &img, 0.0)).to_string();
    assert!(msg.contains("data_range"), "{msg}");
}
