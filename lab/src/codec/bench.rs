//! `swarm bench codec`: the per-frame cost of the broadcast schemes as the processes run them.

use anyhow::Result;
use std::path::Path;

/// Per-frame cost of the semantic codec as the processes run it, on one thread at batch 1:
/// the leader's encode (network + quantiser + packing) and a follower's decode (unpacking,
/// power normalisation, its channel, network), plus the raw scheme for reference, and the
/// digital schemes (issue 18): the leader's source coding (WebP bisection) + CRC + LDPC
/// encoding, and a follower's QAM + channel + LDPC decoding + CRC + WebP decoding, for every
/// (modulation, rate) pair in both budgets and for the obstacle list, at an SNR above each
/// one's cliff (20 dB) and at 0 dB, where the long codes run into the iteration cap.
pub fn codec(cfg: &ipc_types::SwarmConfig, codec_dir: &Path, frames: usize) -> Result<String> {
    use follower::channel::Channel;
    use follower::scheme::ReceiveScheme;
    use ipc_types::config::ChannelKind;
    use leader::scheme::BroadcastScheme;
    use std::time::Instant;
    anyhow::ensure!(frames >= 1, "--frames must be >= 1");
    let images: Vec<ipc_types::GrayImage> = (0..16)
        .map(|s| {
            let walls = crate::codec::train::CodecTrainConfig::default().wall_fraction;
            crate::codec::train::dataset_image(cfg, 900_000 + s, walls)
        })
        .collect::<Result<_>>()?;
    let mut enc = leader::codec::SemanticScheme::load(codec_dir)?;
    let mut dec = follower::scheme::SemanticReceiver::load(codec_dir, 0)?;
    let mut ch = Channel::new(ChannelKind::Awgn, 5.0, 1);
    let time = |f: &mut dyn FnMut(usize) -> Result<()>| -> Result<[f64; 3]> {
        for i in 0..frames.min(20) {
            f(i)?;
        }
        let mut us: Vec<f64> = (0..frames)
            .map(|i| {
                let t = Instant::now();
                f(i).map(|_| t.elapsed().as_secs_f64() * 1e6)
            })
            .collect::<Result<_>>()?;
        us.sort_by(f64::total_cmp);
        let mean = us.iter().sum::<f64>() / us.len() as f64;
        Ok([
            mean,
            us[us.len() / 2],
            us[(us.len() * 99 / 100).min(us.len() - 1)],
        ])
    };
    let payloads: Vec<Vec<u8>> = images
        .iter()
        .map(|i| enc.encode(i))
        .collect::<Result<_, _>>()?;
    let raw_payloads: Vec<Vec<u8>> = images
        .iter()
        .map(|i| leader::scheme::RawScheme.encode(i))
        .collect::<Result<_, _>>()?;
    let rows = [
        (
            "semantic encode (leader)",
            time(&mut |i| {
                enc.encode(&images[i % 16])?;
                Ok(())
            })?,
        ),
        (
            "semantic decode (follower)",
            time(&mut |i| {
                dec.decode(&payloads[i % 16], &mut ch)?;
                Ok(())
            })?,
        ),
        (
            "raw decode (follower)",
            time(&mut |i| {
                follower::scheme::RawReceiver.decode(&raw_payloads[i % 16], &mut ch)?;
                Ok(())
            })?,
        ),
    ];
    let mut rows: Vec<(String, [f64; 3])> =
        rows.into_iter().map(|(n, r)| (n.to_string(), r)).collect();
    for c in crate::codec::digital_configs(cfg)? {
        let (id, pair, budget, list) = (c.id, c.pair, c.budget, c.list_radius_px);
        let mut tx = leader::digital::DigitalScheme::new(pair, budget, list, c.source)?;
        let mut rx = follower::digital::DigitalReceiver::new(id, pair, budget)?;
        let name = format!(
            "{} ({}) {} {}",
            id.name(),
            c.what(),
            pair.label(),
            budget.name()
        );
        // The 4-QAM 1/3 frame at 256 uses holds no image: its source coder fails at once.
        let Ok(frames_of) = images
            .iter()
            .map(|i| tx.frame(i))
            .collect::<Result<Vec<_>, _>>()
        else {
            rows.push((format!("{name}: no image fits"), [f64::NAN; 3]));
            continue;
        };
        rows.push((
            format!("{name} encode (leader)"),
            time(&mut |i| {
                tx.frame(&images[i % 16])?;
                Ok(())
            })?,
        ));
        for snr in [20.0, 0.0] {
            let mut ch = Channel::new(ChannelKind::Awgn, snr, 1);
            let mut drops = 0usize;
            let timing = time(&mut |i| {
                match rx.decode(&frames_of[i % 16], &mut ch) {
                    Ok(_) => {}
                    Err(e) if e.is_drop() => drops += 1,
                    Err(e) => return Err(e.into()),
                }
                Ok(())
            })?;
            rows.push((
                format!(
                    "{name} decode at {snr} dB (follower; {:.0}% dropped)",
                    100.0 * drops as f64 / (frames + frames.min(20)) as f64
                ),
                timing,
            ));
        }
    }
    let mut t = String::from(
        "| per frame, batch 1, 1 thread | mean us | p50 us | p99 us |\n|---|---|---|---|\n",
    );
    for (name, [m, p50, p99]) in rows {
        t += &format!("| {name} | {m:.0} | {p50:.0} | {p99:.0} |\n");
    }
    t += &format!(
        "\nframe: {} bytes semantic, {} bytes raw ({frames} frames each)\n",
        payloads[0].len(),
        raw_payloads[0].len()
    );
    Ok(t)
}
