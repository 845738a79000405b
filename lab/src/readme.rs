//! `swarm readme`: the README's result tables, written from the results files that the
//! evaluations leave, so that no number in them is typed by hand.
//!
//! Each table sits in README.md between `<!-- table NAME: ... -->` and `<!-- end table -->`.
//! [`render`] draws table NAME from its CSVs; `swarm readme` rewrites every block, `swarm
//! readme --check` (and the test `readme_tables_are_the_results`) fails when a block is not
//! what its CSVs give: after a rerun of an evaluation, a stale README is a failing test.

use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The tables README.md holds, and the files each is drawn from.
pub const TABLES: [(&str, &[&str]); 7] = [
    ("codec", &["results/codec/sweep.csv"]),
    (
        "digital",
        &["results/codec/source.csv", "results/codec/sweep.csv"],
    ),
    ("detector", &["results/detector/comparison.csv"]),
    (
        "formation",
        &[
            "results/formation/summary.csv",
            "results/formation/paired.csv",
        ],
    ),
    (
        "masia",
        &[
            "results/formation/summary.csv",
            "results/formation/paired-masia.csv",
        ],
    ),
    (
        "masia-reform",
        &["results/formation/fig14-reform-paired.csv"],
    ),
    ("masia-radio", &["results/formation/masia-radio.csv"]),
];

/// The settings of `swarm readme`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReadmeArgs {
    /// Only check: exit with an error naming each table that differs from its results.
    #[arg(long)]
    pub check: bool,
    /// The repository root (README.md and results/).
    #[arg(long, default_value = ".")]
    pub root: PathBuf,
}

/// One CSV's rows, each a map from column name to its text.
fn rows(path: &Path) -> Result<Vec<HashMap<String, String>>> {
    let mut r =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let headers = r.headers()?.clone();
    r.records()
        .map(|rec| {
            let rec = rec.with_context(|| format!("{}", path.display()))?;
            Ok(headers
                .iter()
                .zip(rec.iter())
                .map(|(h, v)| (h.to_string(), v.to_string()))
                .collect())
        })
        .collect()
}

/// The one row of `rows` whose columns equal `keys`, and its column `col` as a number.
fn value(
    rows: &[HashMap<String, String>],
    keys: &[(&str, &str)],
    col: &str,
    file: &str,
) -> Result<f64> {
    let hit: Vec<_> = rows
        .iter()
        .filter(|r| {
            keys.iter()
                .all(|(k, v)| r.get(*k).map(String::as_str) == Some(*v))
        })
        .collect();
    let [row] = hit.as_slice() else {
        bail!("{file}: {} rows with {keys:?} (want one)", hit.len());
    };
    let text = row
        .get(col)
        .with_context(|| format!("{file}: no column {col}"))?;
    text.parse()
        .with_context(|| format!("{file}: {col} = {text:?} of {keys:?} is not a number"))
}

/// Table `name` drawn from its results files under `root`, as README lines.
pub fn render(root: &Path, name: &str) -> Result<Vec<String>> {
    match name {
        "codec" => codec(root),
        "detector" => detector(root),
        "digital" => digital(root),
        "formation" => formation(root),
        "masia" => masia(root),
        "masia-reform" => masia_reform(root),
        "masia-radio" => masia_radio(root),
        _ => bail!("no README table {name:?}"),
    }
}

fn codec(root: &Path) -> Result<Vec<String>> {
    let file = "results/codec/sweep.csv";
    let r = rows(&root.join(file))?;
    let snrs = ["-8", "-4", "-2", "0", "4", "10", "16"];
    let mut out = vec![
        format!(
            "| SSIM (PSNR dB) | {} |",
            snrs.map(|s| format!("{s} dB")).join(" | ")
        ),
        format!("|---|{}", "---:|".repeat(snrs.len())),
    ];
    for (channel, label) in [("awgn", "AWGN"), ("rayleigh", "Rayleigh")] {
        for (scheme, name) in [
            ("semantic", "PPO (SemanticBC)"),
            ("mse", "w/t MSE"),
            ("raw", "raw"),
        ] {
            let mut cells = Vec::new();
            for snr in snrs {
                let keys = [("scheme", scheme), ("channel", channel), ("snr_db", snr)];
                let ssim = value(&r, &keys, "ssim_mean", file)?;
                let psnr = value(&r, &keys, "psnr_mean", file)?;
                cells.push(format!("{ssim:.3} ({psnr:.1})"));
            }
            out.push(format!("| {name}, {label} | {} |", cells.join(" | ")));
        }
    }
    Ok(out)
}

/// The digital baseline per source coder and chain (`swarm eval codec`): what a frame
/// carries, the codec alone, the AWGN SNR from which the sweep loses at most 10% of frames,
/// Rayleigh SSIM at 0 and 10 dB.
fn digital(root: &Path) -> Result<Vec<String>> {
    let (source_file, sweep_file) = ("results/codec/source.csv", "results/codec/sweep.csv");
    let sources = rows(&root.join(source_file))?;
    let sweep = rows(&root.join(sweep_file))?;
    let mut out = vec![
        "| source coder + chain (channel uses, x semantic) | what one frame carries | SSIM, no channel | AWGN: <= 10% frames lost from | Rayleigh SSIM 0 / 10 dB |".to_string(),
        "|---|---|---:|---:|---:|".to_string(),
    ];
    for r in &sources {
        let get = |col: &str| {
            r.get(col)
                .with_context(|| format!("{source_file}: no column {col}"))
        };
        let scheme = get("scheme")?;
        let num = |col: &str| -> Result<f64> {
            get(col)?
                .parse::<f64>()
                .with_context(|| format!("{source_file}: {scheme} {col}"))
        };
        let what = if scheme.starts_with("digital-list") {
            "obstacle list"
        } else if scheme.starts_with("digital-bpg") {
            "BPG"
        } else {
            "WebP"
        };
        let name = format!(
            "{what} + {} ({}, x{:.1})",
            get("pair")?,
            num("channel_uses")?,
            num("bandwidth_ratio")?
        );
        let fitted = num("images_fitted")?;
        if fitted == 0.0 {
            // The note says why: "no image fits: the smallest takes N bytes".
            out.push(format!("| {name} | {} | - | - | - |", get("note")?));
            continue;
        }
        let carries = if what == "obstacle list" {
            format!(
                "23 bits per obstacle in {} information bits",
                get("payload_bits")?
            )
        } else {
            let n = num("images")?;
            let sides: Vec<String> = [("side64", 64), ("side32", 32), ("side16", 16)]
                .iter()
                .filter_map(|(col, px)| {
                    let k = num(col).ok()?;
                    (k > 0.0).then(|| format!("{px} px {:.0}%", 100.0 * k / n))
                })
                .collect();
            let setting = if what == "BPG" { "QP" } else { "quality" };
            format!(
                "{}; {setting} {:.1}, {:.1} bytes",
                sides.join(", "),
                num("mean_quality")?,
                num("mean_bytes")?
            )
        };
        let at = |channel: &str, snr: &str, col: &str| {
            value(
                &sweep,
                &[("scheme", scheme), ("channel", channel), ("snr_db", snr)],
                col,
                sweep_file,
            )
        };
        // The lowest swept SNR from which every higher one loses at most 10% of frames.
        let mut kept_from = None;
        let snrs: Vec<String> = sweep
            .iter()
            .filter(|x| {
                x.get("scheme") == Some(scheme)
                    && x.get("channel").map(String::as_str) == Some("awgn")
            })
            .filter_map(|x| x.get("snr_db").cloned())
            .collect();
        for snr in snrs.iter().rev() {
            if at("awgn", snr, "frame_loss")? <= 0.1 {
                kept_from = Some(snr.clone());
            } else {
                break;
            }
        }
        out.push(format!(
            "| {name} | {carries} | {:.3} | {} | {:.3} / {:.3} |",
            num("ssim_codec_alone")?,
            kept_from.map_or("never".to_string(), |s| format!("{s} dB")),
            at("rayleigh", "0", "ssim_mean")?,
            at("rayleigh", "10", "ssim_mean")?,
        ));
    }
    Ok(out)
}

fn detector(root: &Path) -> Result<Vec<String>> {
    let file = "results/detector/comparison.csv";
    let r = rows(&root.join(file))?;
    let mut out = vec![
        "| condition | detector mAP@0.5 (scattered / wall) | mAP@0.5:0.95 | position error mean / p95 | classical mAP@0.5 | classical false estimates |".to_string(),
        "|---|---:|---:|---:|---:|---:|".to_string(),
    ];
    for (cond, label) in [
        ("clean", "noise-free"),
        ("awgn-m2db", "AWGN -2 dB"),
        ("awgn-0db", "AWGN 0 dB"),
        ("awgn-5db", "AWGN 5 dB"),
        ("awgn-10db", "AWGN 10 dB"),
        ("rayleigh-5db", "Rayleigh 5 dB"),
        ("clean-sensor", "noise-free + sensor noise"),
    ] {
        let v = |method: &str, layout: &str, col: &str| {
            value(
                &r,
                &[("method", method), ("layout", layout), ("condition", cond)],
                col,
                file,
            )
        };
        out.push(format!(
            "| {label} | {:.3} ({:.3} / {:.3}) | {:.3} | {:.3} / {:.3} m | {:.3} | {} |",
            v("detector", "all", "map50")?,
            v("detector", "scattered", "map50")?,
            v("detector", "wall", "map50")?,
            v("detector", "all", "map50_95")?,
            v("detector", "all", "position_mean_m")?,
            v("detector", "all", "position_p95_m")?,
            v("classical", "all", "map50")?,
            v("classical", "all", "false_estimates")?,
        ));
    }
    Ok(out)
}

fn formation(root: &Path) -> Result<Vec<String>> {
    let (sfile, pfile) = (
        "results/formation/summary.csv",
        "results/formation/paired.csv",
    );
    let s = rows(&root.join(sfile))?;
    let p = rows(&root.join(pfile))?;
    let mut sizes: Vec<u32> = s.iter().filter_map(|r| r.get("n")?.parse().ok()).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut snrs: Vec<f64> = p
        .iter()
        .filter_map(|r| r.get("snr_db")?.parse().ok())
        .collect();
    snrs.sort_by(f64::total_cmp);
    snrs.dedup();
    let snr_text: Vec<String> = snrs.iter().map(|x| x.to_string()).collect();
    let top = snr_text.last().cloned().unwrap_or_default();
    let mut out = vec![
        format!(
            "| N | DecAF ticks | SemanticBC 5 dB ticks | classical ticks | paired SemanticBC - DecAF, {} dB |",
            snr_text.join(" / ")
        ),
        "|---:|---:|---:|---:|---:|".to_string(),
    ];
    for n in sizes {
        let n_text = n.to_string();
        let ticks = |method: &str, snr: &str| -> Result<String> {
            let keys = [("method", method), ("snr_db", snr), ("n", n_text.as_str())];
            Ok(format!(
                "{:.1} ± {:.1}",
                value(&s, &keys, "mean_steps", sfile)?,
                value(&s, &keys, "ci95_steps", sfile)?
            ))
        };
        let paired = snr_text
            .iter()
            .map(|snr| {
                let keys = [("snr_db", snr.as_str()), ("n", n_text.as_str())];
                Ok(format!(
                    "{:.1} ± {:.1}",
                    value(&p, &keys, "mean_diff_steps", pfile)?,
                    value(&p, &keys, "ci95", pfile)?
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        out.push(format!(
            "| {n} | {} | {} | {} | {} |",
            ticks("DecAF", "")?,
            ticks("SemanticBC-DecAF", "5")?,
            ticks("classical", &top)?,
            paired.join(" / ")
        ));
    }
    Ok(out)
}

const MASIA: &str = "MASIA (MAPPO port)";

/// Figure 13 with MASIA: its ticks to formation and the paired differences.
fn masia(root: &Path) -> Result<Vec<String>> {
    let (sfile, pfile) = (
        "results/formation/summary.csv",
        "results/formation/paired-masia.csv",
    );
    let s = rows(&root.join(sfile))?;
    let p = rows(&root.join(pfile))?;
    let mut sizes: Vec<u32> = p.iter().filter_map(|r| r.get("n")?.parse().ok()).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut out = vec![
        format!("| N | {MASIA} ticks | success | paired {MASIA} - DecAF | paired {MASIA} - SemanticBC 5 dB |"),
        "|---:|---:|---:|---:|---:|".to_string(),
    ];
    for n in sizes {
        let n_text = n.to_string();
        let keys = [("method", MASIA), ("snr_db", ""), ("n", n_text.as_str())];
        let pair = |versus: &str, snr: &str| -> Result<String> {
            let keys = [("versus", versus), ("snr_db", snr), ("n", n_text.as_str())];
            Ok(format!(
                "{:+.1} ± {:.1}",
                value(&p, &keys, "mean_diff_steps", pfile)?,
                value(&p, &keys, "ci95", pfile)?
            ))
        };
        out.push(format!(
            "| {n} | {:.1} ± {:.1} | {:.2} | {} | {} |",
            value(&s, &keys, "mean_steps", sfile)?,
            value(&s, &keys, "ci95_steps", sfile)?,
            value(&s, &keys, "success_rate", sfile)?,
            pair("DecAF", "")?,
            pair("SemanticBC-DecAF", "5")?,
        ));
    }
    Ok(out)
}

/// Figure 14's claim: ticks to re-form after each removal, MASIA minus the others, paired.
fn masia_reform(root: &Path) -> Result<Vec<String>> {
    let file = "results/formation/fig14-reform-paired.csv";
    let r = rows(&root.join(file))?;
    let mut n0s: Vec<u32> = r.iter().filter_map(|x| x.get("n0")?.parse().ok()).collect();
    n0s.sort_unstable_by(|a, b| b.cmp(a));
    n0s.dedup();
    let mut noises: Vec<String> = r.iter().filter_map(|x| x.get("noise_m").cloned()).collect();
    noises.sort();
    noises.dedup();
    let mut out = vec![
        "| start N | estimate noise | removals | MASIA - SemanticBC-DecAF (ticks to re-form) | MASIA - DecAF |".to_string(),
        "|---:|---:|---:|---:|---:|".to_string(),
    ];
    for n0 in n0s {
        let n_text = n0.to_string();
        for noise in &noises {
            let cell = |versus: &str| -> Result<(String, f64)> {
                let keys = [
                    ("n0", n_text.as_str()),
                    ("noise_m", noise.as_str()),
                    ("removal", "all"),
                ];
                let hit: Vec<_> = r
                    .iter()
                    .filter(|x| {
                        keys.iter()
                            .all(|(k, v)| x.get(*k).map(String::as_str) == Some(*v))
                            && x.get("versus").is_some_and(|v| v.starts_with(versus))
                    })
                    .collect();
                let [row] = hit.as_slice() else {
                    bail!(
                        "{file}: {} rows for {versus} with {keys:?} (want one)",
                        hit.len()
                    );
                };
                let num = |c: &str| -> Result<f64> {
                    row.get(c)
                        .with_context(|| format!("{file}: no column {c}"))?
                        .parse()
                        .with_context(|| format!("{file}: {c} is not a number"))
                };
                Ok((
                    format!("{:+.1} ± {:.1}", num("mean_diff_ticks")?, num("ci95")?),
                    num("pairs")?,
                ))
            };
            let (sem, pairs) = cell("SemanticBC-DecAF")?;
            let (dec, _) = cell("DecAF")?;
            out.push(format!("| {n0} | {noise} m | {pairs:.0} | {sem} | {dec} |"));
        }
    }
    Ok(out)
}

/// MASIA under a real radio, trained once on the ideal link.
fn masia_radio(root: &Path) -> Result<Vec<String>> {
    let file = "results/formation/masia-radio.csv";
    let r = rows(&root.join(file))?;
    let mut out = vec![
        "| message loss | range | N = 3 ticks (success) | N = 8 ticks (success) | messages delivered, N = 8 | contacts |".to_string(),
        "|---:|---:|---:|---:|---:|---:|".to_string(),
    ];
    let mut radios: Vec<(String, String)> = Vec::new();
    for x in &r {
        let key = (x["loss"].clone(), x["range_m"].clone());
        if !radios.contains(&key) {
            radios.push(key);
        }
    }
    for (loss, range) in radios {
        let at = |n: &str, col: &str| -> Result<f64> {
            value(
                &r,
                &[("loss", &loss), ("range_m", &range), ("n", n)],
                col,
                file,
            )
        };
        let contacts: f64 = ["3", "4", "5", "6", "7", "8"]
            .iter()
            .filter_map(|n| Some(at(n, "agent_contacts").ok()? + at(n, "obstacle_contacts").ok()?))
            .sum();
        let loss_pct: f64 = loss
            .parse()
            .with_context(|| format!("{file}: loss {loss:?}"))?;
        let range_text = if range == "inf" {
            "unlimited".to_string()
        } else {
            format!("{range} m")
        };
        out.push(format!(
            "| {:.0}% | {range_text} | {:.1} ({:.2}) | {:.1} ({:.2}) | {:.0}% | {contacts:.0} |",
            100.0 * loss_pct,
            at("3", "mean_steps")?,
            at("3", "success_rate")?,
            at("8", "mean_steps")?,
            at("8", "success_rate")?,
            100.0 * at("8", "delivered_share")?,
        ));
    }
    Ok(out)
}

/// README.md's text with every table block replaced by what its results give, and the names
/// of the blocks that changed.
pub fn rewrite(root: &Path, readme: &str) -> Result<(String, Vec<String>)> {
    let mut out = String::with_capacity(readme.len());
    let mut changed = Vec::new();
    let mut found = Vec::new();
    let mut lines = readme.lines();
    while let Some(line) = lines.next() {
        out.push_str(line);
        out.push('\n');
        let Some(rest) = line.strip_prefix("<!-- table ") else {
            continue;
        };
        let name = rest
            .split(':')
            .next()
            .unwrap_or_default()
            .trim()
            .trim_end_matches("-->")
            .trim()
            .to_string();
        let mut old = Vec::new();
        loop {
            let Some(l) = lines.next() else {
                bail!("README.md: table {name:?} has no `<!-- end table -->`");
            };
            if l.trim() == "<!-- end table -->" {
                break;
            }
            old.push(l.to_string());
        }
        let new = render(root, &name).with_context(|| format!("README table {name:?}"))?;
        if new != old {
            changed.push(name.clone());
        }
        for l in &new {
            out.push_str(l);
            out.push('\n');
        }
        out.push_str("<!-- end table -->\n");
        found.push(name);
    }
    for (name, _) in TABLES {
        if !found.iter().any(|f| f == name) {
            bail!("README.md has no table {name:?} (`<!-- table {name}: ... -->`)");
        }
    }
    if !readme.ends_with('\n') {
        out.pop();
    }
    Ok((out, changed))
}

/// `swarm readme`.
pub fn run(args: &ReadmeArgs) -> Result<()> {
    let path = args.root.join("README.md");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let (new, changed) = rewrite(&args.root, &text)?;
    if args.check {
        if !changed.is_empty() {
            bail!(
                "README.md: tables {changed:?} differ from their results (`swarm readme` rewrites them)"
            );
        }
        println!("README.md: every table is what its results give");
        return Ok(());
    }
    std::fs::write(&path, new).with_context(|| format!("writing {}", path.display()))?;
    println!("README.md: rewrote {changed:?}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    /// Every README table is what the shipped results files give.
    #[test]
    fn readme_tables_are_the_results() {
        let text = std::fs::read_to_string(root().join("README.md")).unwrap();
        let (new, changed) = rewrite(&root(), &text).unwrap();
        assert!(
            changed.is_empty(),
            "stale README tables {changed:?}: run `swarm readme`"
        );
        assert_eq!(new, text);
    }

    /// A number changed by hand is caught, and named.
    #[test]
    fn a_hand_edited_number_is_caught() {
        let shipped = std::fs::read_to_string(root().join("README.md")).unwrap();
        let (text, _) = rewrite(&root(), &shipped).unwrap();
        let lines = render(&root(), "formation").unwrap();
        let row = &lines[2];
        let edited = text.replacen(row.as_str(), &row.replacen('|', "| 9", 1), 1);
        assert_ne!(edited, text);
        let (fixed, changed) = rewrite(&root(), &edited).unwrap();
        assert_eq!(changed, vec!["formation".to_string()]);
        assert_eq!(fixed, text);
    }

    #[test]
    fn a_missing_row_is_an_error_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("readme-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("results/formation")).unwrap();
        std::fs::write(
            dir.join("results/formation/summary.csv"),
            "method,snr_db,n,mean_steps,ci95_steps\nDecAF,,3,80,2\n",
        )
        .unwrap();
        std::fs::write(
            dir.join("results/formation/paired.csv"),
            "snr_db,n,mean_diff_steps,ci95\n5,3,-1,1\n",
        )
        .unwrap();
        let err = format!("{:#}", render(&dir, "formation").unwrap_err());
        assert!(
            err.contains("summary.csv") && err.contains("SemanticBC-DecAF"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
