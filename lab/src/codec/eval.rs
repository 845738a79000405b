//! `swarm eval codec`: the paper's transmission figures on the held-out test set.
//!
//! - Figures 6 and 8: SSIM and PSNR vs SNR over AWGN and Rayleigh fading for the PPO-trained
//!   codec (`semantic`), the w/t MSE baseline (`mse`) and the `raw` scheme. Image `i` is
//!   decoded by receiver `i mod K`, through noise seeded by (image, SNR, channel), so every
//!   scheme sees the same images and the two codecs the same noise.
//! - Figure 7: SSIM of each decoder at -2 dB AWGN (every image through every decoder).
//! - Figure 9: encoder reward per epoch (AWGN, Rayleigh) and decoder loss per epoch for the
//!   receiver-count study, from the training CSVs.
//! - `grid.png`: originals and reconstructions at a few SNRs.
//! - `paired.csv`: SemanticBC - w/t MSE per channel and SNR, mean and 95% CI of the per-image
//!   differences (same image, same noise), the comparison the criterion is about.
//! - `export/index.csv` + 8-bit PNGs: the first `--export-images` test images of every
//!   (scheme, channel, SNR), so the metrics can be recomputed with another tool.
//!
//! PSNR: an image's MSE is floored at (0.5/255)^2, half an 8-bit step (PSNR <= 54.15 dB),
//! so a perfect reconstruction (the raw scheme at high SNR) has a finite value.

use crate::codec::train::{reconstruct, Codec, ImageSet};
use crate::csv::{plain, to_text, write_rows, Fixed};
use crate::plot::{line_chart, register_font, ChartSpec, Curve};
use crate::stats::mean_ci;
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use follower::channel::Channel;
use follower::scheme::{RawReceiver, ReceiveScheme};
use ipc_types::config::ChannelKind;
use ipc_types::{GrayImage, SwarmConfig, IMAGE_SIDE};
use leader::scheme::{BroadcastScheme, RawScheme};
use plotters::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The PSNR floor's MSE: half an 8-bit quantisation step, squared.
pub const MSE_FLOOR: f64 = (0.5 / 255.0) * (0.5 / 255.0);

/// The command line of `swarm eval codec`.
#[derive(Debug, Clone, clap::Args)]
pub struct CodecEvalArgs {
    /// Directory with `semantic/` and `mse/` codecs.
    #[arg(long, default_value = "models/codec")]
    pub models: PathBuf,
    /// Test images per SNR point (the first ones of the held-out split; default all 1000:
    /// the two codecs differ by a few thousandths of SSIM at the low-SNR end, which 100
    /// images cannot resolve).
    #[arg(long, default_value_t = 1000)]
    pub images: usize,
    /// Of those, how many go into the PNG export (per scheme, channel and SNR).
    #[arg(long, default_value_t = 100)]
    pub export_images: usize,
    /// Lowest, highest SNR and the step (dB).
    #[arg(long, value_delimiter = ',', default_value = "-8,16,2")]
    pub snr_sweep: Vec<f64>,
    /// Training CSVs (Figure 9).
    #[arg(long, default_value = "results/codec/training")]
    pub training: PathBuf,
    /// Output directory.
    #[arg(long, default_value = "results/codec")]
    pub out: PathBuf,
    /// Skip writing the PNG export of every reconstruction.
    #[arg(long)]
    pub no_export: bool,
    /// Of the exported images, how many per digital scheme, channel and SNR (nine digital
    /// configurations would otherwise quintuple the export).
    #[arg(long, default_value_t = 10)]
    pub export_digital_images: usize,
}

/// One digital configuration of the sweep: the leader's frames of every test image (coded
/// once: the source and channel coding do not depend on the noise) and a receiver.
struct DigitalSetup {
    /// Name in CSVs and the export (no spaces).
    name: String,
    /// Legend label, with the bandwidth ratio to the semantic scheme.
    label: String,
    /// The frame of each image; `None` where no image fit the budget.
    frames: Vec<Option<Vec<u8>>>,
    /// The follower's receiver.
    rx: follower::digital::DigitalReceiver,
    /// The source coder's outcome for `source.csv`.
    source: SourceRow,
}

/// A row of `source.csv`: what the source coder made of the test images under one digital
/// configuration, with no channel.
#[derive(Debug, Clone, Default, Serialize)]
struct SourceRow {
    scheme: String,
    pair: String,
    budget: String,
    channel_uses: usize,
    #[serde(serialize_with = "Fixed::<3>::serialize")]
    bandwidth_ratio: f64,
    payload_bits: usize,
    bitstream_capacity_bytes: usize,
    images_fitted: usize,
    images: usize,
    side64: usize,
    side32: usize,
    side16: usize,
    #[serde(serialize_with = "Fixed::<1>::serialize")]
    mean_bytes: f64,
    #[serde(serialize_with = "Fixed::<1>::serialize")]
    mean_quality: f64,
    /// Mean SSIM of the codec alone over the images that fit (NaN when none does).
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_codec_alone: f64,
    /// Empty, or why no image fits the budget.
    note: String,
}

/// A row of `export/index.csv`: one exported reconstruction and its scores.
#[derive(Debug, Clone, Default, Serialize)]
struct IndexRow {
    scheme: String,
    channel: &'static str,
    #[serde(serialize_with = "plain")]
    snr_db: f64,
    decoder: usize,
    original: String,
    reconstructed: String,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    psnr: f64,
}

/// A row of `sweep.csv`: one scheme, channel and SNR over the test images.
#[derive(Debug, Clone, Default, Serialize)]
struct SweepRow {
    scheme: String,
    channel: &'static str,
    #[serde(serialize_with = "plain")]
    snr_db: f64,
    images: usize,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_mean: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_ci95: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    psnr_mean: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    psnr_ci95: f64,
    /// Share of the frames dropped on a failed CRC (0 for the non-digital schemes).
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    frame_loss: f64,
}

/// A row of `paired.csv`: the per-image differences at one channel and SNR.
#[derive(Debug, Clone, Default, Serialize)]
struct PairedRow {
    channel: &'static str,
    #[serde(serialize_with = "plain")]
    snr_db: f64,
    images: usize,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_diff_mean: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_diff_ci95: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    psnr_diff_mean: f64,
    #[serde(serialize_with = "Fixed::<4>::serialize")]
    psnr_diff_ci95: f64,
}

/// A row of `fig7-decoders.csv`: one decoder's SSIM.
#[derive(Debug, Clone, Default, Serialize)]
struct DecoderRow {
    scheme: &'static str,
    decoder: usize,
    images: usize,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_mean: f64,
    #[serde(serialize_with = "Fixed::<6>::serialize")]
    ssim_ci95: f64,
}

/// A row of `fig9-convergence.csv`: one epoch of one training run, as its CSV read.
#[derive(Debug, Clone, Default, Serialize)]
struct ConvergenceRow {
    run: String,
    #[serde(serialize_with = "plain")]
    epoch: f64,
    #[serde(serialize_with = "plain")]
    reward_awgn: f64,
    #[serde(serialize_with = "plain")]
    reward_rayleigh: f64,
    #[serde(serialize_with = "plain")]
    decoder_loss: f64,
}

/// Every (modulation, rate) pair in both budgets, and the obstacle list.
fn digital_setups(cfg: &SwarmConfig, originals: &[GrayImage]) -> Result<Vec<DigitalSetup>> {
    use leader::digital::DigitalScheme;
    let semantic_uses = phy::frame::SEMANTIC_CHANNEL_USES as f64;
    let mut out = Vec::new();
    for c in crate::codec::digital_configs(cfg)? {
        let (id, pair, budget, list) = (c.id, c.pair, c.budget, c.list_radius_px);
        let mut tx = DigitalScheme::new(pair, budget, list, c.source)?;
        let rx = follower::digital::DigitalReceiver::new(id, pair, budget)?;
        let uses = tx.codec().channel_uses();
        let name = c.name();
        let what = c.what();
        let label = format!(
            "{what} + LDPC {}, {} uses (BW x{:.1})",
            pair.label(),
            uses,
            uses as f64 / semantic_uses
        );
        let capacity = ipc_types::digital::bitstream_capacity(tx.codec().payload_bits());
        let (mut fitted, mut bytes, mut quality, mut ssim) = (0usize, 0usize, 0usize, 0.0);
        let mut sides = [0usize; 3];
        let mut smallest = usize::MAX;
        let mut frames = Vec::with_capacity(originals.len());
        for img in originals {
            match tx.payload(img) {
                Ok(payload) => {
                    fitted += 1;
                    // The codec alone: what the follower makes of exactly the bits sent
                    // (the list quantised and cut to fit the frame), no channel.
                    let alone = match list {
                        Some(_) => follower::scheme::Decoded::List(
                            ipc_types::digital::ObstacleList::from_bits(&payload, IMAGE_SIDE)?
                                .obstacles,
                        )
                        .into_image(),
                        None => {
                            // What the source coder just sent (no second encoding).
                            let (side, q, n) =
                                tx.stats().last_image.expect("an image was just coded");
                            bytes += n;
                            quality += q as usize;
                            if let Some(k) = leader::digital::SOURCE_SIDES
                                .iter()
                                .position(|s| *s == side)
                            {
                                sides[k] += 1;
                            }
                            let coded = ipc_types::digital::unpack_bitstream(&payload)?;
                            follower::digital::decode_source(&coded, IMAGE_SIDE)?
                        }
                    };
                    ssim += score(img, &quantise8(&alone))?.0;
                    frames.push(Some(tx.frame_of_payload(&payload)?));
                }
                Err(leader::digital::DigitalError::NoImageFits { smallest: b, .. }) => {
                    smallest = smallest.min(b);
                    frames.push(None);
                }
                Err(e) => return Err(e.into()),
            }
        }
        let n = fitted.max(1) as f64;
        let source = SourceRow {
            scheme: name.clone(),
            pair: pair.label(),
            budget: budget.name(),
            channel_uses: uses,
            bandwidth_ratio: uses as f64 / semantic_uses,
            payload_bits: tx.codec().payload_bits(),
            bitstream_capacity_bytes: capacity,
            images_fitted: fitted,
            images: originals.len(),
            side64: sides[0],
            side32: sides[1],
            side16: sides[2],
            mean_bytes: bytes as f64 / n,
            mean_quality: quality as f64 / n,
            ssim_codec_alone: if fitted > 0 { ssim / n } else { f64::NAN },
            note: if fitted == 0 {
                format!("no image fits: the smallest takes {smallest} bytes")
            } else {
                String::new()
            },
        };
        out.push(DigitalSetup {
            name,
            label,
            frames,
            rx,
            source,
        });
    }
    Ok(out)
}

/// Reconstructions of the test images through `setup` at `snr`: image `i` through noise
/// seeded as the raw scheme's. A dropped frame (failed CRC) or a budget no image fits
/// leaves the follower with nothing from this frame: scored as a blank (all-background)
/// image. Returns the images and the count of dropped frames.
fn digital_images(
    setup: &DigitalSetup,
    kind: ChannelKind,
    snr: f64,
) -> Result<(Vec<GrayImage>, usize)> {
    use rayon::prelude::*;
    let out: Vec<(GrayImage, bool)> = setup
        .frames
        .par_iter()
        .enumerate()
        .map_init(
            || setup.rx.clone(),
            |rx, (i, frame)| -> Result<(GrayImage, bool)> {
                let blank = GrayImage::filled(IMAGE_SIDE, 1.0);
                let Some(frame) = frame else {
                    return Ok((blank, false));
                };
                let mut ch = Channel::new(kind, snr, noise_seed(kind, snr) ^ i as u64);
                match rx.decode(frame, &mut ch) {
                    Ok(d) => Ok((d.into_image(), false)),
                    Err(e) if e.is_drop() => Ok((blank, true)),
                    Err(e) => Err(e.into()),
                }
            },
        )
        .collect::<Result<_>>()?;
    let drops = out.iter().filter(|(_, d)| *d).count();
    Ok((out.into_iter().map(|(img, _)| img).collect(), drops))
}

/// PSNR with the MSE floored at [`MSE_FLOOR`].
pub fn psnr_floored(a: &[f32], b: &[f32]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    10.0 * (1.0 / mse.max(MSE_FLOOR)).log10()
}

/// One reconstruction's scores.
#[derive(Debug, Clone)]
struct Row {
    scheme: String,
    image: usize,
    channel: ChannelKind,
    snr_db: f64,
    ssim: f64,
    psnr: f64,
}

fn channel_name(k: ChannelKind) -> &'static str {
    match k {
        ChannelKind::Awgn => "awgn",
        ChannelKind::Rayleigh => "rayleigh",
    }
}

fn noise_seed(kind: ChannelKind, snr_db: f64) -> u64 {
    0x5eed_0000
        ^ ((snr_db * 10.0).round() as i64 as u64).wrapping_mul(7919)
        ^ ((kind == ChannelKind::Rayleigh) as u64) << 40
}

fn to_gray(t: &Tensor) -> Result<GrayImage> {
    Ok(GrayImage {
        side: IMAGE_SIDE,
        pixels: t.flatten_all()?.to_vec1()?,
    })
}

/// Reconstructions of the test images by `codec`, image `i` by decoder `i mod K`.
fn codec_images(
    codec: &Codec,
    bits: u8,
    x: &Tensor,
    kind: ChannelKind,
    snr: f64,
) -> Result<Vec<GrayImage>> {
    let all = reconstruct(codec, bits, x, kind, snr, noise_seed(kind, snr))?;
    let k = all.len();
    (0..x.dim(0)?)
        .map(|i| to_gray(&all[i % k].get(i)?))
        .collect()
}

fn raw_images(originals: &[GrayImage], kind: ChannelKind, snr: f64) -> Result<Vec<GrayImage>> {
    originals
        .iter()
        .enumerate()
        .map(|(i, img)| {
            let payload = RawScheme.encode(img)?;
            let mut ch = Channel::new(kind, snr, noise_seed(kind, snr) ^ i as u64);
            Ok(RawReceiver.decode_image(&payload, &mut ch)?)
        })
        .collect()
}

fn save_png(path: &Path, img: &GrayImage) -> Result<()> {
    let bytes: Vec<u8> = img
        .pixels
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    let buf = image::GrayImage::from_raw(img.side as u32, img.side as u32, bytes)
        .context("image buffer size")?;
    buf.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// The 8-bit version of an image (what the export holds), so the CSV's metrics are exactly
/// those of the exported files.
fn quantise8(img: &GrayImage) -> GrayImage {
    GrayImage {
        side: img.side,
        pixels: img
            .pixels
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() / 255.0)
            .collect(),
    }
}

fn score(a: &GrayImage, b: &GrayImage) -> Result<(f64, f64)> {
    Ok((
        nn::metrics::ssim(&a.pixels, &b.pixels, a.side, 1.0)?,
        psnr_floored(&a.pixels, &b.pixels),
    ))
}

/// The share of walls both codecs were trained on (0 in manifests from before the option),
/// which the test images then get. A baseline trained on another mix would be compared on
/// images it was not trained for, so different shares are an error.
fn shared_wall_fraction(semantic: &serde_json::Value, mse: &serde_json::Value) -> Result<f64> {
    let walls_of = |m: &serde_json::Value| m["config"]["wall_fraction"].as_f64().unwrap_or(0.0);
    let (s, m) = (walls_of(semantic), walls_of(mse));
    if s != m {
        bail!(
            "the PPO codec was trained with wall_fraction {s}, the MSE baseline with {m}: \
             train both on the same dataset (swarm train codec --wall-fraction)"
        );
    }
    Ok(s)
}

/// Runs the evaluation; returns the files written.
pub fn run(cfg: &SwarmConfig, args: &CodecEvalArgs) -> Result<Vec<PathBuf>> {
    if args.snr_sweep.len() != 3
        || args.snr_sweep[2] <= 0.0
        || args.snr_sweep[0] > args.snr_sweep[1]
    {
        bail!("--snr-sweep takes low,high,step with low <= high and step > 0");
    }
    if args.images == 0 {
        bail!("--images must be >= 1");
    }
    let mut snrs = Vec::new();
    let mut s = args.snr_sweep[0];
    while s <= args.snr_sweep[1] + 1e-9 {
        snrs.push(s);
        s += args.snr_sweep[2];
    }
    let (semantic, sm) = Codec::load(&args.models.join("semantic"))
        .with_context(|| format!("loading the PPO codec from {}", args.models.display()))?;
    let (mse, mm) = Codec::load(&args.models.join("mse"))
        .with_context(|| format!("loading the MSE codec from {}", args.models.display()))?;
    let test_first = sm.training["test_seeds"][0]
        .as_u64()
        .context("the semantic manifest has no test_seeds")?;
    let test_end = sm.training["test_seeds"][1].as_u64().unwrap_or(u64::MAX);
    if test_first + args.images as u64 > test_end {
        bail!(
            "--images {} exceeds the {} held-out test images",
            args.images,
            test_end - test_first
        );
    }
    let wall_fraction = shared_wall_fraction(&sm.training, &mm.training)?;
    let test = ImageSet::render(cfg, test_first, args.images, wall_fraction)?;
    let originals: Vec<GrayImage> = (0..test.len()).map(|i| test.image(i)).collect();
    let idx: Vec<usize> = (0..test.len()).collect();
    let x = test.batch(&idx)?;
    std::fs::create_dir_all(&args.out)?;
    let export = args.out.join("export");
    if !args.no_export {
        std::fs::create_dir_all(export.join("original"))?;
        for (i, img) in originals.iter().enumerate().take(args.export_images) {
            save_png(
                &export.join(format!("original/{:06}.png", test_first + i as u64)),
                img,
            )?;
        }
    }

    // The digital schemes' frames, and the source coder alone.
    let digital = digital_setups(cfg, &originals)?;
    let source_rows: Vec<SourceRow> = digital.iter().map(|d| d.source.clone()).collect();
    // (scheme, channel, snr) -> frames dropped on a failed CRC.
    let mut losses: Vec<(String, ChannelKind, f64, usize)> = Vec::new();

    // The sweep.
    let mut rows: Vec<Row> = Vec::new();
    let mut index: Vec<IndexRow> = Vec::new();
    let codecs: [(&'static str, &Codec, u8); 2] =
        [("semantic", &semantic, sm.bits), ("mse", &mse, mm.bits)];
    for kind in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
        for &snr in &snrs {
            // (name, receivers, reconstructions, images exported)
            let mut sets: Vec<(String, usize, Vec<GrayImage>, usize)> = Vec::new();
            for (name, codec, bits) in codecs {
                sets.push((
                    name.to_string(),
                    codec.decoders.len(),
                    codec_images(codec, bits, &x, kind, snr)?,
                    args.export_images,
                ));
            }
            sets.push(("raw".into(), 1, raw_images(&originals, kind, snr)?, 0));
            for d in &digital {
                let (imgs, drops) = digital_images(d, kind, snr)?;
                losses.push((d.name.clone(), kind, snr, drops));
                sets.push((
                    d.name.clone(),
                    1,
                    imgs,
                    args.export_digital_images.min(args.export_images),
                ));
            }
            for (name, k, imgs, exported) in sets {
                let dir = format!("{name}/{}/{snr:+05.1}", channel_name(kind));
                if !args.no_export && exported > 0 {
                    std::fs::create_dir_all(export.join(&dir))?;
                }
                for (i, img) in imgs.iter().enumerate() {
                    let img8 = quantise8(img);
                    let (ssim, psnr) = score(&originals[i], &img8)?;
                    let decoder = i % k;
                    rows.push(Row {
                        scheme: name.clone(),
                        image: i,
                        channel: kind,
                        snr_db: snr,
                        ssim,
                        psnr,
                    });
                    if !args.no_export && i < exported {
                        let seed = test_first + i as u64;
                        let rel = format!("{dir}/{seed:06}-d{decoder}.png");
                        save_png(&export.join(&rel), &img8)?;
                        index.push(IndexRow {
                            scheme: name.clone(),
                            channel: channel_name(kind),
                            snr_db: snr,
                            decoder,
                            original: format!("original/{seed:06}.png"),
                            reconstructed: rel,
                            ssim,
                            psnr,
                        });
                    }
                }
            }
        }
    }
    let mut files = Vec::new();
    if !args.no_export {
        let p = export.join("index.csv");
        write_rows(&p, &index)?;
        files.push(p);
    }

    let p = args.out.join("source.csv");
    write_rows(&p, &source_rows)?;
    files.push(p);

    // Summary CSV and Figures 6 and 8.
    let mut schemes: Vec<(String, String)> = vec![
        (
            "semantic".into(),
            format!("SemanticBC (PPO), CBR {:.4}", cbr(&sm)),
        ),
        ("mse".into(), format!("w/t MSE, CBR {:.4}", cbr(&mm))),
        ("raw".into(), "raw (1 bit/pixel BPSK), CBR 1".into()),
    ];
    // A budget no image fits has no curve (source.csv says so).
    schemes.extend(
        digital
            .iter()
            .filter(|d| d.frames.iter().any(|f| f.is_some()))
            .map(|d| (d.name.clone(), d.label.clone())),
    );
    let mut summary: Vec<SweepRow> = Vec::new();
    let mut curves: Vec<Vec<(Curve, Curve)>> = Vec::new();
    for kind in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
        let mut per_kind = Vec::new();
        for (scheme, label) in &schemes {
            let mut ssim_pts = Vec::new();
            let mut psnr_pts = Vec::new();
            for &snr in &snrs {
                let sel: Vec<&Row> = rows
                    .iter()
                    .filter(|r| &r.scheme == scheme && r.channel == kind && r.snr_db == snr)
                    .collect();
                let (sm_, sc) = mean_ci(&sel.iter().map(|r| r.ssim).collect::<Vec<_>>());
                let (pm, pc) = mean_ci(&sel.iter().map(|r| r.psnr).collect::<Vec<_>>());
                // Frames lost to a failed CRC (digital schemes; 0 for the others).
                let lost = losses
                    .iter()
                    .find(|(n, k, s, _)| n == scheme && *k == kind && *s == snr)
                    .map_or(0, |l| l.3);
                summary.push(SweepRow {
                    scheme: scheme.clone(),
                    channel: channel_name(kind),
                    snr_db: snr,
                    images: sel.len(),
                    ssim_mean: sm_,
                    ssim_ci95: sc,
                    psnr_mean: pm,
                    psnr_ci95: pc,
                    frame_loss: lost as f64 / sel.len().max(1) as f64,
                });
                ssim_pts.push((snr, sm_, sc));
                psnr_pts.push((snr, pm, pc));
            }
            let label = label.clone();
            per_kind.push((
                Curve {
                    label: label.clone(),
                    points: ssim_pts,
                },
                Curve {
                    label,
                    points: psnr_pts,
                },
            ));
        }
        curves.push(per_kind);
    }
    let p = args.out.join("sweep.csv");
    write_rows(&p, &summary)?;
    files.push(p);
    let p = args.out.join("paired.csv");
    std::fs::write(&p, paired_differences(&rows, "semantic", "mse", &snrs)?)?;
    files.push(p);
    for (ki, (kind, fig)) in [(ChannelKind::Awgn, 6), (ChannelKind::Rayleigh, 8)]
        .into_iter()
        .enumerate()
    {
        let path = args
            .out
            .join(format!("fig{fig}-{}.png", channel_name(kind)));
        let root = BitMapBackend::new(&path, (1600, 900)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let (l, r) = root.split_horizontally(800);
        let (ss, ps): (Vec<Curve>, Vec<Curve>) = curves[ki]
            .iter()
            .map(|(a, b)| (clone_curve(a), clone_curve(b)))
            .unzip();
        let title_s = format!("SSIM vs SNR, {}", channel_name(kind).to_uppercase());
        let title_p = format!("PSNR vs SNR, {}", channel_name(kind).to_uppercase());
        line_chart(
            &l,
            &ChartSpec {
                title: &title_s,
                x_desc: "SNR (dB)",
                y_desc: "SSIM",
                y_range: Some((0.0, 1.0)),
            },
            &ss,
        )
        .map_err(|e| anyhow::anyhow!(e))?;
        line_chart(
            &r,
            &ChartSpec {
                title: &title_p,
                x_desc: "SNR (dB)",
                y_desc: "PSNR (dB)",
                y_range: None,
            },
            &ps,
        )
        .map_err(|e| anyhow::anyhow!(e))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        files.push(path.clone());
    }

    files.extend(figure7(&semantic, sm.bits, &mse, mm.bits, &x, &args.out)?);
    files.extend(figure9(&args.training, semantic.decoders.len(), &args.out)?);
    files.push(grid(
        &semantic, sm.bits, &mse, mm.bits, &originals, &x, &args.out,
    )?);
    Ok(files)
}

/// `a - b` per channel and SNR: mean and 95% CI of the per-image differences of SSIM and
/// PSNR (rows of the same image share the image and the noise draw).
fn paired_differences(rows: &[Row], a: &str, b: &str, snrs: &[f64]) -> Result<String> {
    let mut out: Vec<PairedRow> = Vec::new();
    for kind in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
        for &snr in snrs {
            let of = |scheme: &str| -> Vec<&Row> {
                let mut v: Vec<&Row> = rows
                    .iter()
                    .filter(|r| r.scheme == scheme && r.channel == kind && r.snr_db == snr)
                    .collect();
                v.sort_by_key(|r| r.image);
                v
            };
            let (ra, rb) = (of(a), of(b));
            if ra.len() != rb.len() || ra.iter().zip(&rb).any(|(x, y)| x.image != y.image) {
                bail!("{a} and {b} were not scored on the same images at {snr} dB");
            }
            let ds: Vec<f64> = ra.iter().zip(&rb).map(|(x, y)| x.ssim - y.ssim).collect();
            let dp: Vec<f64> = ra.iter().zip(&rb).map(|(x, y)| x.psnr - y.psnr).collect();
            let (sm, sc) = mean_ci(&ds);
            let (pm, pc) = mean_ci(&dp);
            out.push(PairedRow {
                channel: channel_name(kind),
                snr_db: snr,
                images: ds.len(),
                ssim_diff_mean: sm,
                ssim_diff_ci95: sc,
                psnr_diff_mean: pm,
                psnr_diff_ci95: pc,
            });
        }
    }
    to_text(&out)
}

fn cbr(m: &leader::codec::EncoderManifest) -> f64 {
    (m.symbols / 2) as f64 / (IMAGE_SIDE * IMAGE_SIDE) as f64
}

fn clone_curve(c: &Curve) -> Curve {
    Curve {
        label: c.label.clone(),
        points: c.points.clone(),
    }
}

/// Figure 7: every decoder's SSIM at -2 dB AWGN over all test images.
fn figure7(
    semantic: &Codec,
    sbits: u8,
    mse: &Codec,
    mbits: u8,
    x: &Tensor,
    out: &Path,
) -> Result<Vec<PathBuf>> {
    let snr = -2.0;
    let kind = ChannelKind::Awgn;
    let mut csv: Vec<DecoderRow> = Vec::new();
    let mut bars: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for (name, codec, bits) in [("semantic", semantic, sbits), ("mse", mse, mbits)] {
        let recs = reconstruct(codec, bits, x, kind, snr, noise_seed(kind, snr))?;
        let mut pts = Vec::new();
        for (k, rec) in recs.iter().enumerate() {
            let mut ss = Vec::new();
            for i in 0..x.dim(0)? {
                let a = to_gray(&x.get(i)?)?;
                let b = quantise8(&to_gray(&rec.get(i)?)?);
                ss.push(nn::metrics::ssim(&a.pixels, &b.pixels, IMAGE_SIDE, 1.0)?);
            }
            let (m, c) = mean_ci(&ss);
            csv.push(DecoderRow {
                scheme: name,
                decoder: k,
                images: ss.len(),
                ssim_mean: m,
                ssim_ci95: c,
            });
            pts.push((m, c));
        }
        bars.push((name.to_string(), pts));
    }
    let csv_path = out.join("fig7-decoders.csv");
    write_rows(&csv_path, &csv)?;
    let path = out.join("fig7-decoders.png");
    register_font();
    let root = BitMapBackend::new(&path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let k = bars.iter().map(|b| b.1.len()).max().unwrap_or(1);
    let lo = bars
        .iter()
        .flat_map(|b| b.1.iter().map(|p| p.0 - p.1))
        .fold(1.0f64, f64::min);
    let y0 = (lo - 0.05).clamp(0.0, 0.95);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "SSIM per decoder, AWGN -2 dB (mean, 95% CI)",
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(-0.5f64..(k as f64 - 0.5), y0..1.0f64)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("decoder (receiver)")
        .y_desc("SSIM")
        .x_labels(k)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (s, (name, pts)) in bars.iter().enumerate() {
        let color = Palette99::pick(s).to_rgba();
        let off = -0.2 + 0.4 * s as f64;
        chart
            .draw_series(pts.iter().enumerate().map(|(d, (m, _))| {
                let x = d as f64 + off;
                Rectangle::new([(x - 0.18, y0), (x + 0.18, *m)], color.filled())
            }))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(name.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], color.filled()));
        chart
            .draw_series(pts.iter().enumerate().map(|(d, (m, c))| {
                let x = d as f64 + off;
                ErrorBar::new_vertical(x, m - c, *m, m + c, BLACK.filled(), 6)
            }))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(vec![csv_path, path.clone()])
}

/// Reads columns `cols` of a training CSV.
fn read_columns(path: &Path, cols: &[&str]) -> Result<Vec<Vec<f64>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let pos: Vec<usize> = cols
        .iter()
        .map(|c| {
            header
                .iter()
                .position(|h| h == c)
                .with_context(|| format!("{} has no column {c}", path.display()))
        })
        .collect::<Result<_>>()?;
    let mut out = vec![Vec::new(); cols.len()];
    for line in lines.filter(|l| !l.is_empty()) {
        let f: Vec<&str> = line.split(',').collect();
        for (o, p) in out.iter_mut().zip(&pos) {
            let v: f64 = f
                .get(*p)
                .and_then(|s| s.parse().ok())
                .with_context(|| format!("{}: bad row {line:?}", path.display()))?;
            o.push(v);
        }
    }
    Ok(out)
}

/// The rows of `fig9-convergence.csv` of one run: `cols` are its epoch, AWGN and Rayleigh
/// reward and decoder loss columns.
fn convergence_rows(run: &str, cols: &[Vec<f64>]) -> Vec<ConvergenceRow> {
    (0..cols[0].len())
        .map(|i| ConvergenceRow {
            run: run.to_string(),
            epoch: cols[0][i],
            reward_awgn: cols[1][i],
            reward_rayleigh: cols[2][i],
            decoder_loss: cols[3][i],
        })
        .collect()
}

/// Figure 9: (a) encoder reward per epoch, AWGN and Rayleigh images; (b) decoder loss per
/// epoch for each receiver count that was trained.
fn figure9(training: &Path, shipped_receivers: usize, out: &Path) -> Result<Vec<PathBuf>> {
    let main = training.join("semantic.csv");
    let cols = read_columns(
        &main,
        &["epoch", "reward_awgn", "reward_rayleigh", "decoder_loss"],
    )?;
    let series = |ys: &[f64]| -> Vec<(f64, f64, f64)> {
        cols[0].iter().zip(ys).map(|(e, y)| (*e, *y, 0.0)).collect()
    };
    let a = vec![
        Curve {
            label: "AWGN".into(),
            points: series(&cols[1]),
        },
        Curve {
            label: "Rayleigh".into(),
            points: series(&cols[2]),
        },
    ];
    let mut b = Vec::new();
    let mut csv = convergence_rows("semantic", &cols);
    // (b): the shipped run and the receiver-count study runs.
    let shipped_k = shipped_receivers;
    b.push(Curve {
        label: format!("K = {shipped_k} (shipped)"),
        points: series(&cols[3]),
    });
    let mut studies: Vec<(usize, PathBuf)> = std::fs::read_dir(training)?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let k = name
                .strip_prefix("receivers-")?
                .strip_suffix(".csv")?
                .parse()
                .ok()?;
            Some((k, e.path()))
        })
        .filter(|(k, _)| *k != shipped_k)
        .collect();
    studies.sort();
    for (k, path) in &studies {
        let c = read_columns(
            path,
            &["epoch", "reward_awgn", "reward_rayleigh", "decoder_loss"],
        )?;
        csv.extend(convergence_rows(&format!("receivers-{k}"), &c));
        b.push(Curve {
            label: format!("K = {k}"),
            points: c[0].iter().zip(&c[3]).map(|(e, y)| (*e, *y, 0.0)).collect(),
        });
    }
    let csv_path = out.join("fig9-convergence.csv");
    write_rows(&csv_path, &csv)?;
    let path = out.join("fig9-convergence.png");
    let root = BitMapBackend::new(&path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (l, r) = root.split_horizontally(700);
    line_chart(
        &l,
        &ChartSpec {
            title: "(a) encoder mean reward (SSIM) per epoch",
            x_desc: "epoch",
            y_desc: "mean reward",
            y_range: None,
        },
        &a,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    line_chart(
        &r,
        &ChartSpec {
            title: "(b) decoder loss per epoch",
            x_desc: "epoch",
            y_desc: "weighted MSE + BCE",
            y_range: None,
        },
        &b,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(vec![csv_path, path.clone()])
}

/// Originals and reconstructions: rows are test images, columns the original and each
/// scheme at each SNR (AWGN).
fn grid(
    semantic: &Codec,
    sbits: u8,
    mse: &Codec,
    mbits: u8,
    originals: &[GrayImage],
    x: &Tensor,
    out: &Path,
) -> Result<PathBuf> {
    let snrs = [-4.0, 0.0, 4.0, 10.0];
    let rows = originals.len().min(4);
    let kind = ChannelKind::Awgn;
    let mut columns: Vec<(String, Vec<GrayImage>)> =
        vec![("original".into(), originals[..rows].to_vec())];
    for (name, codec, bits) in [("PPO", semantic, sbits), ("MSE", mse, mbits)] {
        for &s in &snrs {
            let imgs = codec_images(codec, bits, x, kind, s)?;
            columns.push((format!("{name} {s:+} dB"), imgs[..rows].to_vec()));
        }
    }
    for &s in &snrs {
        let imgs = raw_images(&originals[..rows], kind, s)?;
        columns.push((format!("raw {s:+} dB"), imgs));
    }
    let scale = 2u32;
    let cell = IMAGE_SIDE as u32 * scale + 8;
    let top = 30u32;
    let path = out.join("grid.png");
    register_font();
    let w = cell * columns.len() as u32;
    let h = top + cell * rows as u32;
    let root = BitMapBackend::new(&path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    for (c, (label, imgs)) in columns.iter().enumerate() {
        let x0 = c as i32 * cell as i32 + 4;
        root.draw(&Text::new(
            label.clone(),
            (x0, 8),
            ("sans-serif", 12).into_font(),
        ))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
        for (r, img) in imgs.iter().enumerate() {
            let y0 = top as i32 + r as i32 * cell as i32;
            for row in 0..IMAGE_SIDE {
                for col in 0..IMAGE_SIDE {
                    let v = (img.get(col, row).clamp(0.0, 1.0) * 255.0).round() as u8;
                    let px = x0 + col as i32 * scale as i32;
                    let py = y0 + row as i32 * scale as i32;
                    root.draw(&Rectangle::new(
                        [(px, py), (px + scale as i32, py + scale as i32)],
                        RGBColor(v, v, v).filled(),
                    ))
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                }
            }
        }
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(path.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;

    /// The obstacle list's "no channel" SSIM is that of exactly the bits sent (quantised and
    /// cut to fit the frame): the same as its decoded frames at an SNR far above its cliff.
    #[test]
    fn the_obstacle_list_is_scored_as_sent() {
        let cfg = SwarmConfig::default_config();
        let set = ImageSet::render(&cfg, 5_021_000, 6, 0.0).unwrap();
        let originals: Vec<GrayImage> = (0..set.len()).map(|i| set.image(i)).collect();
        let setups = digital_setups(&cfg, &originals).unwrap();
        let list = setups
            .iter()
            .find(|d| d.name.starts_with("digital-list"))
            .unwrap();
        // `ssim_codec_alone` of its source.csv row, as written (6 decimals).
        let alone: f64 = format!("{:.6}", list.source.ssim_codec_alone)
            .parse()
            .unwrap();
        let (received, drops) = digital_images(list, ChannelKind::Awgn, 30.0).unwrap();
        assert_eq!(drops, 0);
        let sent = originals
            .iter()
            .zip(&received)
            .map(|(o, r)| score(o, &quantise8(r)).unwrap().0)
            .sum::<f64>()
            / originals.len() as f64;
        assert!(
            (alone - sent).abs() < 1e-6,
            "alone {alone} vs as sent {sent}"
        );
        // And that is below the unquantised list's: what the old figure scored.
        let unquantised = originals
            .iter()
            .map(|o| {
                let img = follower::scheme::Decoded::List(leader::digital::list_obstacles(
                    o,
                    crate::codec::digital_configs(&cfg)
                        .unwrap()
                        .iter()
                        .find_map(|c| c.list_radius_px)
                        .unwrap(),
                ))
                .into_image();
                score(o, &quantise8(&img)).unwrap().0
            })
            .sum::<f64>()
            / originals.len() as f64;
        assert!(
            sent < unquantised,
            "as sent {sent} vs unquantised {unquantised}"
        );
    }

    #[test]
    fn paired_differences_match_images_and_refuse_unpaired_sets() {
        let row = |scheme: &str, image, ssim| Row {
            scheme: scheme.to_string(),
            image,
            channel: ChannelKind::Awgn,
            snr_db: -8.0,
            ssim,
            psnr: 10.0 * ssim,
        };
        // Out of order on purpose: the pairing is by image, not by position.
        let rows = vec![
            row("semantic", 1, 0.9),
            row("semantic", 0, 0.5),
            row("mse", 0, 0.4),
            row("mse", 1, 0.9),
        ];
        let csv = paired_differences(&rows, "semantic", "mse", &[-8.0]).unwrap();
        let awgn = csv.lines().nth(1).unwrap();
        let f: Vec<&str> = awgn.split(',').collect();
        assert_eq!(&f[..3], &["awgn", "-8", "2"]);
        let mean: f64 = f[3].parse().unwrap();
        assert!((mean - 0.05).abs() < 1e-6, "{awgn}");
        let psnr: f64 = f[5].parse().unwrap();
        assert!((psnr - 0.5).abs() < 1e-4, "{awgn}");
        let mut unpaired = rows.clone();
        unpaired.pop();
        let err = paired_differences(&unpaired, "semantic", "mse", &[-8.0]).unwrap_err();
        assert!(err.to_string().contains("same images"), "{err}");
    }

    #[test]
    fn codecs_trained_on_different_wall_shares_are_refused() {
        let with = |f: f64| serde_json::json!({"config": {"wall_fraction": f}});
        let before = serde_json::json!({"config": {}});
        assert_eq!(
            shared_wall_fraction(&with(0.25), &with(0.25)).unwrap(),
            0.25
        );
        assert_eq!(shared_wall_fraction(&before, &with(0.0)).unwrap(), 0.0);
        let err = shared_wall_fraction(&with(0.25), &before)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("wall_fraction 0.25") && err.contains("with 0"),
            "{err}"
        );
    }

    /// Awkward floats for the byte-identity tests: signs, zeros, rounding edges, values
    /// `Display` writes without an exponent where the `csv` crate's float writer would not.
    const AWKWARD: [f64; 10] = [
        -8.0,
        -0.0,
        0.5,
        2.25,
        1.0 / 3.0,
        -2.0 / 3.0,
        1e-7,
        0.00049999,
        12345678901234567890.0,
        f64::NAN,
    ];

    fn awkward(i: usize, j: usize) -> f64 {
        AWKWARD[(i + j) % AWKWARD.len()]
    }

    /// `source.csv` reads as the hand-made line did, header, `NaN` and the note included.
    #[test]
    fn source_csv_is_byte_identical_to_the_hand_made_lines() {
        let rows: Vec<SourceRow> = (0..AWKWARD.len())
            .map(|i| SourceRow {
                scheme: format!("digital-webp-16qam-1of2-{i}"),
                pair: "16-QAM 1/2".into(),
                budget: format!("{}-uses", 1000 + i),
                channel_uses: 1000 + i,
                bandwidth_ratio: awkward(i, 0),
                payload_bits: 4096 * i,
                bitstream_capacity_bytes: 500 + i,
                images_fitted: i,
                images: 10,
                side64: i,
                side32: 2 * i,
                side16: 3 * i,
                mean_bytes: awkward(i, 1),
                mean_quality: awkward(i, 2),
                ssim_codec_alone: if i == 0 { f64::NAN } else { awkward(i, 3) },
                note: if i == 0 {
                    format!("no image fits: the smallest takes {} bytes", 700 + i)
                } else {
                    String::new()
                },
            })
            .collect();
        // The old writer, verbatim.
        let mut expected = String::from(
            "scheme,pair,budget,channel_uses,bandwidth_ratio,payload_bits,bitstream_capacity_bytes,\
             images_fitted,images,side64,side32,side16,mean_bytes,mean_quality,ssim_codec_alone,note\n",
        );
        for r in &rows {
            let (name, uses, capacity, fitted) = (
                &r.scheme,
                r.channel_uses,
                r.bitstream_capacity_bytes,
                r.images_fitted,
            );
            let line = format!(
                "{name},{},{},{uses},{:.3},{},{capacity},{fitted},{},{},{},{},{:.1},{:.1},{:.6}",
                r.pair,
                r.budget,
                r.bandwidth_ratio,
                r.payload_bits,
                r.images,
                r.side64,
                r.side32,
                r.side16,
                r.mean_bytes,
                r.mean_quality,
                r.ssim_codec_alone,
            ) + &if fitted == 0 {
                format!(",no image fits: the smallest takes {} bytes", 700)
            } else {
                ",".to_string()
            };
            writeln!(expected, "{line}").unwrap();
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
    }

    /// `export/index.csv`, with and without rows.
    #[test]
    fn index_csv_is_byte_identical_to_the_hand_made_lines() {
        let header = "scheme,channel,snr_db,decoder,original,reconstructed,ssim,psnr\n";
        assert_eq!(to_text::<IndexRow>(&[]).unwrap(), header);
        let mut rows = Vec::new();
        let mut expected = String::from(header);
        for (i, &snr) in AWKWARD.iter().enumerate() {
            let (name, kind, decoder, seed) = ("semantic", ChannelKind::Rayleigh, i % 3, 5_000 + i);
            let (ssim, psnr) = (awkward(i, 1), awkward(i, 2));
            let dir = format!("{name}/{}/{snr:+05.1}", channel_name(kind));
            let rel = format!("{dir}/{seed:06}-d{decoder}.png");
            writeln!(
                expected,
                "{name},{},{snr},{decoder},original/{seed:06}.png,{rel},{ssim:.6},{psnr:.4}",
                channel_name(kind)
            )
            .unwrap();
            rows.push(IndexRow {
                scheme: name.into(),
                channel: channel_name(kind),
                snr_db: snr,
                decoder,
                original: format!("original/{seed:06}.png"),
                reconstructed: rel,
                ssim,
                psnr,
            });
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
    }

    /// `sweep.csv`.
    #[test]
    fn sweep_csv_is_byte_identical_to_the_hand_made_lines() {
        let mut rows = Vec::new();
        let mut expected = String::from(
            "scheme,channel,snr_db,images,ssim_mean,ssim_ci95,psnr_mean,psnr_ci95,frame_loss\n",
        );
        for (i, &snr) in AWKWARD.iter().enumerate() {
            let (scheme, kind, n, lost) = ("raw", ChannelKind::Awgn, 7 * i, i);
            let (sm_, sc, pm, pc) = (awkward(i, 1), awkward(i, 2), awkward(i, 3), awkward(i, 4));
            writeln!(
                expected,
                "{scheme},{},{snr},{},{sm_:.6},{sc:.6},{pm:.4},{pc:.4},{:.4}",
                channel_name(kind),
                n,
                lost as f64 / n.max(1) as f64
            )
            .unwrap();
            rows.push(SweepRow {
                scheme: scheme.into(),
                channel: channel_name(kind),
                snr_db: snr,
                images: n,
                ssim_mean: sm_,
                ssim_ci95: sc,
                psnr_mean: pm,
                psnr_ci95: pc,
                frame_loss: lost as f64 / n.max(1) as f64,
            });
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
    }

    /// `paired.csv`, through [`paired_differences`] itself and row by row.
    #[test]
    fn paired_csv_is_byte_identical_to_the_hand_made_lines() {
        let header =
            "channel,snr_db,images,ssim_diff_mean,ssim_diff_ci95,psnr_diff_mean,psnr_diff_ci95\n";
        let mut rows = Vec::new();
        let mut expected = String::from(header);
        for (i, &snr) in AWKWARD.iter().enumerate() {
            let kind = ChannelKind::Rayleigh;
            let (sm, sc, pm, pc) = (awkward(i, 1), awkward(i, 2), awkward(i, 3), awkward(i, 4));
            writeln!(
                expected,
                "{},{snr},{},{sm:.6},{sc:.6},{pm:.4},{pc:.4}",
                channel_name(kind),
                i
            )
            .unwrap();
            rows.push(PairedRow {
                channel: channel_name(kind),
                snr_db: snr,
                images: i,
                ssim_diff_mean: sm,
                ssim_diff_ci95: sc,
                psnr_diff_mean: pm,
                psnr_diff_ci95: pc,
            });
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
        // One image per scheme: the mean is the difference, the CI that of one sample.
        let row = |scheme: &str, ssim: f64| Row {
            scheme: scheme.to_string(),
            image: 0,
            channel: ChannelKind::Awgn,
            snr_db: -0.5,
            ssim,
            psnr: 10.0 * ssim,
        };
        let text = paired_differences(&[row("a", 0.75), row("b", 0.5)], "a", "b", &[-0.5]).unwrap();
        let (_, c) = mean_ci(&[0.25]);
        let (_, pc) = mean_ci(&[2.5]);
        assert_eq!(
            text,
            format!(
                "{header}awgn,-0.5,1,{:.6},{c:.6},{:.4},{pc:.4}\nrayleigh,-0.5,0,{:.6},{:.6},{:.4},{:.4}\n",
                0.25,
                2.5,
                mean_ci(&[]).0,
                mean_ci(&[]).1,
                mean_ci(&[]).0,
                mean_ci(&[]).1
            )
        );
    }

    /// `fig7-decoders.csv`.
    #[test]
    fn decoder_csv_is_byte_identical_to_the_hand_made_lines() {
        let mut rows = Vec::new();
        let mut expected = String::from("scheme,decoder,images,ssim_mean,ssim_ci95\n");
        for (k, &m) in AWKWARD.iter().enumerate() {
            let (name, c, n) = ("mse", awkward(k, 1), 1000);
            writeln!(expected, "{name},{k},{},{m:.6},{c:.6}", n).unwrap();
            rows.push(DecoderRow {
                scheme: name,
                decoder: k,
                images: n,
                ssim_mean: m,
                ssim_ci95: c,
            });
        }
        assert_eq!(to_text(&rows).unwrap(), expected);
    }

    /// `fig9-convergence.csv` through [`figure9`] from training CSVs on disk: the values as
    /// read, in `Display`'s shortest form.
    #[test]
    fn convergence_csv_is_byte_identical_to_the_hand_made_lines() {
        let dir = std::env::temp_dir().join(format!("fig9-csv-{}", std::process::id()));
        let training = dir.join("training");
        std::fs::create_dir_all(&training).unwrap();
        let header = "epoch,batches,reward,reward_awgn,reward_rayleigh,decoder_loss,policy_loss,\
                      value_loss,policy_std,seconds,val_ssim\n";
        let run = |rows: &[[f64; 4]]| -> String {
            let mut t = String::from(header);
            for r in rows {
                writeln!(
                    t,
                    "{},1,0.5,{},{},{},0,0,0.1,1.00,0.5;0.6",
                    r[0], r[1], r[2], r[3]
                )
                .unwrap();
            }
            t
        };
        let semantic: Vec<[f64; 4]> = (0..AWKWARD.len())
            .map(|i| [i as f64 + 1.0, awkward(i, 0), awkward(i, 1), awkward(i, 2)])
            .collect();
        let study = [
            [1.0, 1e-7, -0.0, 2.5e-3],
            [2.0, 0.1, 0.2, 0.30000000000000004],
        ];
        std::fs::write(training.join("semantic.csv"), run(&semantic)).unwrap();
        std::fs::write(training.join("receivers-2.csv"), run(&study)).unwrap();
        // The shipped receiver count: left out of the study.
        std::fs::write(training.join("receivers-4.csv"), run(&study)).unwrap();
        figure9(&training, 4, &dir).unwrap();
        let written = std::fs::read_to_string(dir.join("fig9-convergence.csv")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        // The old writer, verbatim, over the columns as read.
        let mut csv = String::from("run,epoch,reward_awgn,reward_rayleigh,decoder_loss\n");
        for (k, rows) in [(None, &semantic[..]), (Some(2), &study[..])] {
            let c: Vec<Vec<f64>> = (0..4)
                .map(|j| rows.iter().map(|r| r[j]).collect())
                .collect();
            for (i, e) in c[0].iter().enumerate() {
                match k {
                    None => writeln!(csv, "semantic,{e},{},{},{}", c[1][i], c[2][i], c[3][i]),
                    Some(k) => {
                        writeln!(csv, "receivers-{k},{e},{},{},{}", c[1][i], c[2][i], c[3][i])
                    }
                }
                .unwrap();
            }
        }
        assert_eq!(written, csv);
        assert!(written.contains("12345678901234567000"), "{written}");
    }

    #[test]
    fn psnr_floor_by_hand() {
        let a = vec![0.5f32; 16];
        assert!((psnr_floored(&a, &a) - 10.0 * (255.0f64 * 2.0).powi(2).log10()).abs() < 1e-9);
        let mut b = a.clone();
        b[0] = 0.0;
        // MSE = 0.25 / 16.
        assert!((psnr_floored(&a, &b) - 10.0 * (64.0f64).log10()).abs() < 1e-9);
    }
}
