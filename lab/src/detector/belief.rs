//! `swarm eval belief`: what a follower flies on is not one frame's detections but its
//! belief after several frames (`follower::sensor::BroadcastTracks`). For each held-out test
//! scene, layout (scattered, walls), channel (AWGN, Rayleigh) and SNR, one follower's
//! receiver decodes K = 1..10 frames of the same broadcast, each through fresh channel
//! noise, runs the deployed detector on each and updates its tracks; after K frames the
//! believed obstacles are matched one-to-one to the true ones (nearest first, within
//! `--match-radius`). Precision, recall and the centre error of the matched, pooled over
//! the scenes, go to `belief.csv` and `belief.png` (Figure: recall and precision vs SNR per
//! K; p95 centre error vs SNR per K).
//!
//! The leader encodes each scene once (the scene is static; its frames differ only by the
//! channel). Follower `i` of a scene uses decoder `i mod K` like the processes; the scene's
//! index picks `i`, so every decoder is represented.

use super::eval::{match_positions, mean_p95};
use super::train::{scenes, semantic_codec, DetectorTrainArgs};
use crate::plot::{line_chart, ChartSpec, Curve};
use anyhow::{Context, Result};
use follower::channel::Channel;
use follower::detector::DetectorManifest;
use follower::extract::ObstacleFinder;
use follower::sensor::BroadcastTracks;
use ipc_types::config::ChannelKind;
use ipc_types::{Footprint, SwarmConfig};
use nalgebra::Vector2;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Settings of `swarm eval belief`.
#[derive(clap::Args, Debug, Clone)]
pub struct BeliefEvalArgs {
    /// Test scenes per layout (from the detector's held-out seed range).
    #[arg(long, default_value_t = 100)]
    pub scenes: usize,
    /// SNRs (dB).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "-2,0,2,5,10",
        allow_negative_numbers = true
    )]
    pub snr_db: Vec<f64>,
    /// Frames after which the belief is measured.
    #[arg(long, value_delimiter = ',', default_value = "1,2,5,10")]
    pub frames: Vec<usize>,
    /// A believed obstacle farther than this (m) from every true one is a false belief.
    #[arg(long, default_value_t = 0.25)]
    pub match_radius: f64,
    /// Output directory (`belief.csv`, `belief.png`).
    #[arg(long, default_value = "results/detector")]
    pub out: PathBuf,
}

/// One point: a layout, channel, SNR and number of frames, pooled over the scenes.
#[derive(Debug, Clone, PartialEq)]
pub struct BeliefRow {
    pub layout: &'static str,
    pub channel: ChannelKind,
    pub snr_db: f64,
    pub frames: usize,
    /// True obstacles, believed obstacles, matched pairs.
    pub truth: usize,
    pub believed: usize,
    pub matched: usize,
    /// Centre error of the matched (m): mean, 95th percentile (nearest rank).
    pub mean_m: f64,
    pub p95_m: f64,
}

impl BeliefRow {
    /// Matched / believed (1 when nothing is believed: no false belief).
    pub fn precision(&self) -> f64 {
        if self.believed == 0 {
            1.0
        } else {
            self.matched as f64 / self.believed as f64
        }
    }
    /// Matched / true.
    pub fn recall(&self) -> f64 {
        self.matched as f64 / self.truth.max(1) as f64
    }
}

fn channel_name(c: ChannelKind) -> &'static str {
    match c {
        ChannelKind::Awgn => "awgn",
        ChannelKind::Rayleigh => "rayleigh",
    }
}

/// Runs the evaluation; returns every row (layouts x channels x SNRs x frames).
pub fn evaluate(cfg: &SwarmConfig, args: &BeliefEvalArgs) -> Result<Vec<BeliefRow>> {
    anyhow::ensure!(args.scenes > 0, "--scenes must be >= 1");
    anyhow::ensure!(
        !args.frames.is_empty() && args.frames.iter().all(|&k| k >= 1),
        "--frames must list counts >= 1"
    );
    anyhow::ensure!(
        args.snr_db.iter().all(|s| s.is_finite()),
        "--snr-db must be finite"
    );
    anyhow::ensure!(
        args.match_radius.is_finite() && args.match_radius > 0.0,
        "--match-radius must be > 0"
    );
    let max_frames = *args.frames.iter().max().unwrap_or(&1);
    let (mut enc, mut decoders) = semantic_codec(cfg)?;
    let k = decoders.len();
    // The follower's own finder (the detector folded for inference, as deployed).
    let finder = ObstacleFinder::from_config(cfg)?;
    let footprint = Footprint::new(Vector2::zeros(), cfg.arena.half_size);
    // The test scenes of the shipped detector's own training run (it chose on others).
    let manifest = DetectorManifest::read(Path::new(&cfg.extraction.detector))?;
    let targs: DetectorTrainArgs = serde_json::from_value(manifest.training["args"].clone())
        .unwrap_or_else(|_| DetectorTrainArgs::defaults());
    let test_first = targs.scene_seeds().test;
    let fd = cfg.extraction.fusion_distance;
    let mut rows = Vec::new();
    for (layout, wall_fraction) in [("scattered", 0.0), ("walls", 1.0)] {
        let test = scenes(
            cfg,
            test_first,
            args.scenes,
            (targs.min_obstacles, targs.max_obstacles),
            wall_fraction,
        )?;
        let payloads: Vec<Vec<u8>> = test
            .iter()
            .map(|s| enc.encode(&s.image))
            .collect::<Result<_, _>>()?;
        for channel in [ChannelKind::Awgn, ChannelKind::Rayleigh] {
            for (si, &snr) in args.snr_db.iter().enumerate() {
                // Per frame count: (true, believed, matched, errors).
                let mut acc: Vec<(usize, usize, usize, Vec<f64>)> =
                    vec![(0, 0, 0, Vec::new()); args.frames.len()];
                for (i, (scene, payload)) in test.iter().zip(&payloads).enumerate() {
                    let truth: Vec<Vector2<f64>> = scene.obstacles.iter().map(|o| o.0).collect();
                    let seed = scene.seed.wrapping_mul(1_000_003)
                        ^ ((si as u64) << 40)
                        ^ ((channel as u64) << 48);
                    let mut ch = Channel::new(channel, snr, seed);
                    let mut tracks = BroadcastTracks::default();
                    for frame in 1..=max_frames {
                        let img = decoders[i % k].decode_image(payload, &mut ch)?;
                        let found = finder.find(&img, &footprint)?;
                        tracks.update(&found, fd);
                        if let Some(j) = args.frames.iter().position(|&f| f == frame) {
                            let believed: Vec<Vector2<f64>> =
                                tracks.confirmed().iter().map(|o| o.center).collect();
                            let (d, _) = match_positions(&truth, &believed, args.match_radius);
                            let a = &mut acc[j];
                            a.0 += truth.len();
                            a.1 += believed.len();
                            a.2 += d.len();
                            a.3.extend(d);
                        }
                    }
                }
                for (j, &frames) in args.frames.iter().enumerate() {
                    let (truth, believed, matched, errs) = &acc[j];
                    let (mean_m, p95_m) = mean_p95(errs);
                    rows.push(BeliefRow {
                        layout,
                        channel,
                        snr_db: snr,
                        frames,
                        truth: *truth,
                        believed: *believed,
                        matched: *matched,
                        mean_m,
                        p95_m,
                    });
                }
            }
        }
    }
    Ok(rows)
}

/// Writes `belief.csv`.
pub fn write_csv(rows: &[BeliefRow], path: &Path) -> Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
    w.write_record([
        "layout",
        "channel",
        "snr_db",
        "frames",
        "true_obstacles",
        "believed",
        "matched",
        "precision",
        "recall",
        "mean_error_m",
        "p95_error_m",
    ])?;
    for r in rows {
        w.write_record([
            r.layout.to_string(),
            channel_name(r.channel).to_string(),
            r.snr_db.to_string(),
            r.frames.to_string(),
            r.truth.to_string(),
            r.believed.to_string(),
            r.matched.to_string(),
            format!("{:.4}", r.precision()),
            format!("{:.4}", r.recall()),
            format!("{:.4}", r.mean_m),
            format!("{:.4}", r.p95_m),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// `belief.png`: for each layout and channel, recall and precision vs SNR per K (top) and
/// the p95 centre error (bottom).
pub fn draw(rows: &[BeliefRow], frames: &[usize], path: &Path) -> Result<()> {
    let root = BitMapBackend::new(path, (1800, 1100)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(550);
    let tops = top.split_evenly((1, 4));
    let bottoms = bottom.split_evenly((1, 4));
    let panels = [
        ("scattered", ChannelKind::Awgn),
        ("scattered", ChannelKind::Rayleigh),
        ("walls", ChannelKind::Awgn),
        ("walls", ChannelKind::Rayleigh),
    ];
    for (p, (layout, channel)) in panels.iter().enumerate() {
        let of = |k: usize| -> Vec<&BeliefRow> {
            rows.iter()
                .filter(|r| r.layout == *layout && r.channel == *channel && r.frames == k)
                .collect()
        };
        let mut rates = Vec::new();
        let mut errors = Vec::new();
        for &k in frames {
            let pts = of(k);
            rates.push(Curve {
                label: format!("recall, K = {k}"),
                points: pts.iter().map(|r| (r.snr_db, r.recall(), 0.0)).collect(),
            });
            rates.push(Curve {
                label: format!("precision, K = {k}"),
                points: pts.iter().map(|r| (r.snr_db, r.precision(), 0.0)).collect(),
            });
            errors.push(Curve {
                label: format!("K = {k}"),
                points: pts.iter().map(|r| (r.snr_db, r.p95_m, 0.0)).collect(),
            });
        }
        let title = format!("{layout}, {}", channel_name(*channel));
        line_chart(
            &tops[p],
            &ChartSpec {
                title: &format!("belief after K frames: {title}"),
                x_desc: "SNR (dB)",
                y_desc: "recall / precision",
                y_range: Some((0.0, 1.02)),
            },
            &rates,
        )
        .map_err(anyhow::Error::msg)?;
        line_chart(
            &bottoms[p],
            &ChartSpec {
                title: &format!("p95 centre error: {title}"),
                x_desc: "SNR (dB)",
                y_desc: "m",
                y_range: None,
            },
            &errors,
        )
        .map_err(anyhow::Error::msg)?;
    }
    root.present()?;
    Ok(())
}

/// `swarm eval belief`: runs, writes `belief.csv` and `belief.png`, prints a table.
pub fn run(cfg: &SwarmConfig, args: &BeliefEvalArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let rows = nn::install(|| evaluate(cfg, args))?;
    write_csv(&rows, &args.out.join("belief.csv"))?;
    draw(&rows, &args.frames, &args.out.join("belief.png"))?;
    println!("| layout | channel | SNR (dB) | K | recall | precision | centre error mean / p95 (m) |\n|---|---|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} / {:.3} |",
            r.layout,
            channel_name(r.channel),
            r.snr_db,
            r.frames,
            r.recall(),
            r.precision(),
            r.mean_m,
            r.p95_m
        );
    }
    println!(
        "files: {}, {}",
        args.out.join("belief.csv").display(),
        args.out.join("belief.png").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_count_what_was_matched() {
        let r = BeliefRow {
            layout: "walls",
            channel: ChannelKind::Awgn,
            snr_db: 0.0,
            frames: 5,
            truth: 10,
            believed: 8,
            matched: 6,
            mean_m: 0.05,
            p95_m: 0.1,
        };
        assert_eq!(r.recall(), 0.6);
        assert_eq!(r.precision(), 0.75);
        let none = BeliefRow {
            believed: 0,
            matched: 0,
            ..r.clone()
        };
        assert_eq!(none.precision(), 1.0, "nothing believed: nothing false");
        assert_eq!(none.recall(), 0.0);
    }

    #[test]
    fn a_short_run_on_the_shipped_models_believes_the_obstacles() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut cfg = SwarmConfig::default_config();
        cfg.broadcast.codec = root.join(&cfg.broadcast.codec).display().to_string();
        cfg.extraction.detector = root.join(&cfg.extraction.detector).display().to_string();
        let args = BeliefEvalArgs {
            scenes: 3,
            snr_db: vec![10.0],
            frames: vec![1, 3],
            match_radius: 0.25,
            out: std::env::temp_dir(),
        };
        let rows = evaluate(&cfg, &args).unwrap();
        assert_eq!(rows.len(), 2 * 2 * 2, "layouts x channels x frame counts");
        for r in &rows {
            assert!(r.truth > 0);
            if r.frames == 1 {
                // Two frames confirm a track: after one, nothing is believed yet.
                assert_eq!(r.believed, 0, "{r:?}");
            }
        }
        let awgn3 = rows
            .iter()
            .filter(|r| r.channel == ChannelKind::Awgn && r.frames == 3)
            .collect::<Vec<_>>();
        for r in awgn3 {
            assert!(r.recall() > 0.8, "{r:?}");
            assert!(r.precision() > 0.8, "{r:?}");
        }
    }
}
