//! `swarm eval phy`: BER and BLER against Es/N0 of the digital baseline's physical layer
//! (issue 18) over AWGN, for the four (modulation, rate) pairs and both budgets, through the
//! follower's own channel (`follower::channel`), so the SNR axis is the one of every other
//! curve in `results/codec/`.
//!
//! Writes `phy-ber.csv` (one row per point, with the SNR where the curve falls below BLER 0.1
//! and the finite-length reference), `phy-ber.png` and `phy-ber-sionna.csv`, and prints the
//! BLER-0.1 SNRs.
//!
//! Published curve: NVIDIA Sionna's notebook "From GSM to 5G - The Evolution of Forward Error
//! Correction" (examples/Evolution_of_FEC.ipynb, run of 2024-09-27) prints the BLER of the
//! 5G NR LDPC code with k = 512, n = 1024 (BG2, Z = 64) on QPSK over AWGN, 40 flooding
//! belief-propagation iterations, exact demapping; [`SIONNA_5G_LDPC_512_1024`] holds its
//! points, and [`published_comparison`] measures the same code through this chain (its B and
//! E are those of our 16-QAM equal-bandwidth frames).
//!
//! Reference: the normal approximation of Polyanskiy, Poor and Verdu ("Channel coding rate
//! in the finite blocklength regime", IEEE Trans. Inf. Theory 56(5), 2010, eq. (296) with the
//! complex AWGN capacity and dispersion), the benchmark 5G NR code-design papers plot their
//! BLER curves against: the SNR at which the best code of B information bits in n channel
//! uses reaches BLER 0.1 (Gaussian input, so for 16-QAM it is optimistic by the shaping gap).

use crate::plot::{line_chart, register_font, ChartSpec, Curve};
use anyhow::{Context, Result};
use follower::channel::Channel;
use ipc_types::config::ChannelKind;
use phy::curves::{measure, snr_at_bler, CurvePoint, CurveSettings};
use phy::{Budget, FrameCodec, Pair};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// The BLER the fall-off SNR is read at.
pub const TARGET_BLER: f64 = 0.1;

/// Q^-1(0.1), the standard normal's upper 10% point.
const Q_INV_TARGET: f64 = 1.281_551_565_545;

/// Sionna's 5G LDPC (k = 512, n = 1024) on QPSK: (Eb/N0 dB, BLER). With R Q_m = 1,
/// Es/N0 = Eb/N0.
pub const SIONNA_5G_LDPC_512_1024: [(f64, f64); 6] = [
    (0.8, 0.4336),
    (1.0, 0.2407),
    (1.2, 0.10285),
    (1.4, 0.036433),
    (1.6, 0.010637),
    (1.8, 0.0023694),
];

/// The command line of `swarm eval phy`.
#[derive(Debug, Clone, clap::Args)]
pub struct PhyCurvesArgs {
    /// Lowest, highest SNR and the step (dB). Each curve stops two points after its last
    /// block error; 0.25 dB because the 4608-bit codes fall from BLER 0.5 to 0.001 within
    /// half a dB.
    #[arg(long, value_delimiter = ',', default_value = "-4,14,0.25")]
    pub snr_sweep: Vec<f64>,
    /// Frames at most per point (BLER resolved down to about 1/frames).
    #[arg(long, default_value_t = 2000)]
    pub max_frames: usize,
    /// A point ends once this many blocks failed.
    #[arg(long, default_value_t = 100)]
    pub min_block_errors: usize,
    /// Seed of payloads and channel noise.
    #[arg(long, default_value_t = 18)]
    pub seed: u64,
    /// Output directory.
    #[arg(long, default_value = "results/codec")]
    pub out: PathBuf,
}

/// One measured curve.
struct MeasuredCurve {
    codec: FrameCodec,
    points: Vec<CurvePoint>,
    falls_below: Option<f64>,
    reference: Option<f64>,
}

/// The SNR (dB) at which the normal approximation for B information bits in `uses` complex
/// channel uses reaches block error `Q(Q_INV_TARGET)` = 0.1: the root of
/// n C - sqrt(n V) Q^-1(eps) + log2(n) / 2 = B, C = log2(1 + snr),
/// V = snr (snr + 2) / (snr + 1)^2 log2(e)^2.
pub fn normal_approximation_snr_db(information_bits: usize, uses: usize) -> Option<f64> {
    let n = uses as f64;
    let rate = |snr_db: f64| {
        let s = 10f64.powf(snr_db / 10.0);
        let c = (1.0 + s).log2();
        let v = s * (s + 2.0) / (s + 1.0).powi(2) * std::f64::consts::LOG2_E.powi(2);
        n * c - (n * v).sqrt() * Q_INV_TARGET + 0.5 * n.log2() - information_bits as f64
    };
    let (mut lo, mut hi) = (-30.0, 40.0);
    if rate(lo) > 0.0 || rate(hi) < 0.0 {
        return None;
    }
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if rate(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

fn snr_axis(sweep: &[f64]) -> Result<Vec<f64>> {
    let [lo, hi, step] = sweep else {
        anyhow::bail!("--snr-sweep takes lowest,highest,step, got {sweep:?}");
    };
    anyhow::ensure!(
        lo.is_finite() && hi.is_finite() && *step > 0.0 && hi >= lo,
        "--snr-sweep: need finite lowest <= highest and step > 0, got {sweep:?}"
    );
    let count = ((hi - lo) / step + 1e-9).floor() as usize + 1;
    Ok((0..count).map(|i| lo + i as f64 * step).collect())
}

fn curve_label(codec: &FrameCodec) -> String {
    format!(
        "{} (CBR {:.3}, B = {})",
        codec.pair().label(),
        codec.bandwidth_ratio(),
        codec.code_params().k_prime
    )
}

/// Runs every pair and budget; returns the files written.
pub fn run(args: &PhyCurvesArgs) -> Result<Vec<PathBuf>> {
    let snrs = snr_axis(&args.snr_sweep)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let settings = CurveSettings {
        max_frames: args.max_frames,
        min_block_errors: args.min_block_errors,
        clean_points_to_stop: 2,
        seed: args.seed,
    };
    let mut curves = Vec::new();
    for budget in [Budget::EQUAL_BANDWIDTH, Budget::PaperCodewords(1)] {
        for pair in Pair::ALL {
            let codec = FrameCodec::new(pair, budget)?;
            let started = std::time::Instant::now();
            // The follower's channel, seeded per frame as the curve asks.
            let points = measure(&codec, &snrs, &settings, |snr, frame_seed, x| {
                Channel::new(ChannelKind::Awgn, snr, frame_seed ^ 0x5eed).transmit(x)
            })?;
            let falls_below = snr_at_bler(&points, TARGET_BLER);
            let reference = normal_approximation_snr_db(
                codec.code_params().k_prime,
                codec.channel_uses() / codec.blocks(),
            );
            let shown =
                |v: Option<f64>| v.map_or("not bracketed".to_string(), |s| format!("{s:.2} dB"));
            let line = format!(
                "{} {}: BLER < {TARGET_BLER} from {} (normal approximation {}), {} points, {:.0} s",
                budget.name(),
                curve_label(&codec),
                shown(falls_below),
                shown(reference),
                points.len(),
                started.elapsed().as_secs_f64()
            );
            tracing::info!("{line}");
            println!("{line}");
            curves.push(MeasuredCurve {
                codec,
                points,
                falls_below,
                reference,
            });
        }
    }
    let csv_path = args.out.join("phy-ber.csv");
    write_csv(&curves, &csv_path).with_context(|| format!("writing {}", csv_path.display()))?;
    let png_path = args.out.join("phy-ber.png");
    figure(&curves, &png_path)?;
    let sionna_path = args.out.join("phy-ber-sionna.csv");
    let mut table = csv::Writer::from_path(&sionna_path)
        .with_context(|| format!("writing {}", sionna_path.display()))?;
    table.write_record(["es_n0_db", "blocks", "block_errors", "bler", "sionna_bler"])?;
    for (snr, blocks, errors, published) in published_comparison(args.max_frames, args.seed)? {
        let bler = errors as f64 / blocks as f64;
        let line = format!(
            "5G LDPC k = 512, n = 1024, QPSK at {snr:.1} dB: BLER {bler:.4} ({errors} of {blocks}), Sionna {published:.4}"
        );
        tracing::info!("{line}");
        println!("{line}");
        table.write_record([
            format!("{snr:.2}"),
            blocks.to_string(),
            errors.to_string(),
            format!("{bler:.6}"),
            published.to_string(),
        ])?;
    }
    table.flush()?;
    Ok(vec![csv_path, png_path, sionna_path])
}

/// Sionna's code (k = 512 information bits, no CRC, n = 1024 rate-matched bits, QPSK)
/// through this crate's encoder, rate matching, mapping and decoder over the follower's
/// channel, a block counted wrong when any information bit is (Sionna's BLER). Returns
/// (Es/N0, blocks, block errors, Sionna's BLER) at each of its points.
pub fn published_comparison(blocks: usize, seed: u64) -> Result<Vec<(f64, usize, usize, f64)>> {
    use phy::ldpc::{BaseGraph, CodeParams, LdpcCode, MAX_ITERATIONS};
    use phy::rate_match::RateMatcher;
    use rand::{Rng, SeedableRng};
    let (k, n) = (512, 1024);
    let modulation = phy::Modulation::Qam4;
    let code = LdpcCode::new(CodeParams::new(BaseGraph::select(k, 0.5), k)?)?;
    let matcher = RateMatcher::new(code.params(), n, modulation.bits_per_symbol())?;
    let decoder = code.decoder(matcher.decoder_rows());
    let mut out = Vec::new();
    for (i, &(snr, published)) in SIONNA_5G_LDPC_512_1024.iter().enumerate() {
        let mut errors = 0;
        for b in 0..blocks {
            let frame_seed = seed ^ ((i as u64 + 1) << 40) ^ b as u64;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(frame_seed);
            let info: Vec<u8> = (0..k).map(|_| rng.random_range(0..2u8)).collect();
            let symbols = modulation.modulate(&matcher.transmit(&code.encode(&info)?)?);
            let (y, _) =
                Channel::new(ChannelKind::Awgn, snr, frame_seed ^ 0x5eed).transmit(&symbols);
            let llrs = modulation.demodulate(&y, phy::channel::noise_variance(snr));
            let decoded = decoder.decode(&matcher.receive(&llrs)?, MAX_ITERATIONS)?;
            errors += usize::from(decoded.bits[..k] != info[..]);
        }
        out.push((snr, blocks, errors, published));
    }
    Ok(out)
}

fn write_csv(curves: &[MeasuredCurve], path: &Path) -> Result<()> {
    let mut w = csv::Writer::from_path(path)?;
    w.write_record([
        "budget",
        "pair",
        "modulation",
        "rate",
        "code_block_bits",
        "payload_bits",
        "coded_bits",
        "channel_uses",
        "bandwidth_ratio",
        "lifting_size",
        "snr_db",
        "frames",
        "blocks",
        "bit_errors",
        "ber",
        "block_errors",
        "bler",
        "mean_iterations",
        "snr_bler_0_1_db",
        "normal_approximation_snr_db",
    ])?;
    let opt = |v: Option<f64>| v.map_or(String::new(), |s| format!("{s:.3}"));
    for c in curves {
        let codec = &c.codec;
        for p in &c.points {
            w.write_record([
                codec.budget().name().to_string(),
                codec.pair().label().to_string(),
                codec.pair().modulation.name().to_string(),
                codec.pair().rate.label().to_string(),
                codec.code_params().k_prime.to_string(),
                codec.payload_per_block().to_string(),
                codec.coded_bits_per_block().to_string(),
                codec.channel_uses().to_string(),
                format!("{:.5}", codec.bandwidth_ratio()),
                codec.code_params().z.to_string(),
                format!("{:.2}", p.snr_db),
                p.frames.to_string(),
                p.blocks.to_string(),
                p.bit_errors.to_string(),
                format!("{:.6e}", p.ber()),
                p.block_errors.to_string(),
                format!("{:.6e}", p.bler()),
                format!("{:.2}", p.mean_iterations),
                opt(c.falls_below),
                opt(c.reference),
            ])?;
        }
    }
    w.flush()?;
    Ok(())
}

/// Two rows (budgets) of two panels (BLER, BER), log10 on the y axis; points with no error
/// are left out (log 0).
fn figure(curves: &[MeasuredCurve], path: &Path) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1400, 1100)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let rows = root.split_evenly((2, 2));
    for (row, budget) in [Budget::EQUAL_BANDWIDTH, Budget::PaperCodewords(1)]
        .into_iter()
        .enumerate()
    {
        let of_budget: Vec<&MeasuredCurve> = curves
            .iter()
            .filter(|c| c.codec.budget() == budget)
            .collect();
        let title_budget = match budget {
            Budget::ChannelUses(u) => format!("{u} channel uses (equal bandwidth)"),
            Budget::PaperCodewords(_) => "one 4608-bit codeword".to_string(),
        };
        // Down to one error in 2000 blocks (BLER) or in 2000 x 1520 bits (BER).
        for (col, (metric, value, floor)) in [
            ("BLER", CurvePoint::bler as fn(&CurvePoint) -> f64, -3.5),
            ("BER", CurvePoint::ber as fn(&CurvePoint) -> f64, -6.5),
        ]
        .into_iter()
        .enumerate()
        {
            let shown: Vec<Curve> = of_budget
                .iter()
                .map(|c| Curve {
                    label: curve_label(&c.codec),
                    points: c
                        .points
                        .iter()
                        .map(|p| (p.snr_db, value(p).log10(), 0.0))
                        .collect(),
                })
                .collect();
            let title = format!("{metric} vs Es/N0, AWGN, {title_budget}");
            let y_desc = format!("log10 {metric}");
            line_chart(
                &rows[row * 2 + col],
                &ChartSpec {
                    title: &title,
                    x_desc: "Es/N0 = SNR per complex symbol (dB)",
                    y_desc: &y_desc,
                    y_range: Some((floor, 0.1)),
                },
                &shown,
            )
            .map_err(|e| anyhow::anyhow!(e))?;
        }
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phy_and_the_follower_channel_share_one_snr_definition() {
        for snr in [-8.0, 0.0, 3.5, 16.0] {
            let sigma = Channel::new(ChannelKind::Awgn, snr, 1).noise_sigma();
            let n0 = phy::channel::noise_variance(snr);
            assert!((2.0 * sigma * sigma - n0).abs() < 1e-12 * n0, "{snr} dB");
        }
    }

    #[test]
    fn normal_approximation_sits_above_capacity_and_approaches_it_with_length() {
        // Rate 1/3 on 4-QAM: 2/3 bit per use, Shannon limit 2^(2/3) - 1 = -2.31 dB.
        let shannon = 10.0 * (2f64.powf(2.0 / 3.0) - 1.0).log10();
        let short = normal_approximation_snr_db(170, 256).unwrap();
        let long = normal_approximation_snr_db(1536, 2304).unwrap();
        let longer = normal_approximation_snr_db(15360, 23040).unwrap();
        assert!(
            short > long && long > longer && longer > shannon,
            "{short} {long} {longer} {shannon}"
        );
        assert!(longer - shannon < 0.3);
        assert_eq!(normal_approximation_snr_db(10_000, 10), None);
    }

    #[test]
    fn sweep_axis_is_checked() {
        assert_eq!(snr_axis(&[-1.0, 0.0, 0.5]).unwrap(), vec![-1.0, -0.5, 0.0]);
        assert!(snr_axis(&[0.0, 1.0]).is_err());
        assert!(snr_axis(&[1.0, 0.0, 0.5]).is_err());
        assert!(snr_axis(&[0.0, 1.0, 0.0]).is_err());
    }
}
