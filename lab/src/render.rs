//! `swarm render`: what the leader sees and what followers reconstruct, as pictures.
//! Writes the aerial image, the semantic image, and the raw scheme's reconstruction at a few
//! SNRs (with the obstacles the follower extracts marked), each upscaled for viewing.

use anyhow::{Context, Result};
use follower::channel::Channel;
use follower::extract::extract_obstacles;
use follower::scheme::{RawReceiver, ReceiveScheme};
use ipc_types::config::ChannelKind;
use ipc_types::{GrayImage, SwarmConfig};
use leader::preprocess::semantic_image;
use leader::render::{Disc, RgbImage};
use leader::scheme::{BroadcastScheme, RawScheme};
use nalgebra::Vector2;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use world::Scenario;

/// What the leader's camera sees of a scenario at tick 0: the obstacles (roofs) and the
/// followers at their start positions (markers).
pub fn scenario_discs(cfg: &SwarmConfig, sc: &Scenario) -> (Vec<Disc>, Vec<Disc>) {
    let obstacles = sc
        .obstacles
        .iter()
        .map(|o| Disc {
            center: o.center(),
            radius: o.radius,
        })
        .collect();
    let followers = sc
        .start
        .iter()
        .map(|p| Disc {
            center: Vector2::new(p[0], p[1]),
            radius: cfg.physics.agent_radius,
        })
        .collect();
    (obstacles, followers)
}

/// Pixels per image pixel in the written PNGs.
const SCALE: u32 = 6;

fn save(
    path: &Path,
    side: usize,
    pixel: impl Fn(usize, usize) -> [f32; 3],
    marks: &[(f64, f64)],
) -> Result<()> {
    let size = side as u32 * SCALE;
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    let to8 = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    for row in 0..side {
        for col in 0..side {
            let p = pixel(col, row);
            let c = RGBColor(to8(p[0]), to8(p[1]), to8(p[2]));
            let (x, y) = (col as i32 * SCALE as i32, row as i32 * SCALE as i32);
            root.draw(&Rectangle::new(
                [(x, y), (x + SCALE as i32, y + SCALE as i32)],
                c.filled(),
            ))
            .map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
        }
    }
    for &(u, v) in marks {
        let c = ((u * SCALE as f64) as i32, (v * SCALE as f64) as i32);
        root.draw(&Cross::new(c, 8, RGBColor(0, 160, 255).stroke_width(3)))
            .map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))?;
    }
    root.present()
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}

fn save_gray(path: &Path, img: &GrayImage, marks: &[(f64, f64)]) -> Result<()> {
    save(path, img.side, |c, r| [img.get(c, r); 3], marks)
}

fn save_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    save(path, img.side, |c, r| img.pixels[r * img.side + c], &[])
}

/// Renders the scenario of `seed` with `followers` at their start positions; returns the
/// written files.
pub fn render(
    cfg: &SwarmConfig,
    seed: u64,
    followers: usize,
    snrs: &[f64],
    out: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let sc = Scenario::generate(cfg, seed, followers)?;
    let cam = leader::broadcaster::camera(cfg);
    let (obstacles, agents) = scenario_discs(cfg, &sc);
    let aerial = cam.render(&obstacles, &agents);
    let sem = semantic_image(&aerial);
    let mut files = vec![out.join("aerial.png"), out.join("semantic.png")];
    save_rgb(&files[0], &aerial)?;
    save_gray(&files[1], &sem, &[])?;
    let payload = RawScheme.encode(&sem)?;
    let fp = *cam.footprint();
    for (k, &snr) in snrs.iter().enumerate() {
        let mut ch = Channel::new(ChannelKind::Awgn, snr, cfg.channel.seed + k as u64);
        let rx = RawReceiver.decode_image(&payload, &mut ch)?;
        let found = extract_obstacles(
            &rx,
            &fp,
            cfg.extraction.threshold,
            cfg.extraction.min_component_pixels,
        );
        let marks: Vec<(f64, f64)> = found
            .iter()
            .map(|o| {
                let uv = fp.world_to_pixel(o.center);
                (uv.x, uv.y)
            })
            .collect();
        let path = out.join(format!("raw-awgn-{snr}db.png"));
        save_gray(&path, &rx, &marks)?;
        files.push(path);
    }
    Ok(files)
}
