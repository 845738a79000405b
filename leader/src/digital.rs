//! The digital schemes' transmitter (issue 18): `digital`, the paper's conventional
//! baseline (the semantic image through an image codec, CRC, 5G NR LDPC and QAM), and
//! `digital-list`, the leader's obstacle list through the same chain.
//!
//! Source coding (`broadcast.digital.source`): the paper's BPG (HEVC intra by x265 in BPG's
//! container, [`crate::bpg`], cargo feature `bpg`) or lossy WebP (VP8 intra, `image-webp`,
//! pure Rust). WebP goes without its 20-byte RIFF container (the receiver rebuilds it from
//! the length); a BPG file goes whole (its magic tells the receiver which decoder to use).
//! The leader picks the largest image that fits the frame's information bits: full
//! resolution first, then 32 and 16 pixels a side (the receiver scales back up), each at the
//! best setting that fits, by bisection: the highest WebP quality, the lowest BPG QP. A
//! frame no image fits is an error ([`DigitalError::NoImageFits`]), never an invented
//! frame.
//!
//! The obstacle list: the 8-connected components of the leader's noise-free semantic
//! image. Obstacles of a wall touch (0.05 m gaps are under a pixel) and merge into one
//! component; a component longer than one obstacle along its principal axis is split into
//! `round(length / diameter)` obstacles of the configured radius spaced evenly along that
//! axis (the leader knows the obstacles' size, as it knows the arena's).

use crate::bpg::{BpgEncodeError, MAX_QP};
use image_webp::{ColorType, EncoderParams, WebPEncoder};
use ipc_types::config::DigitalSource;
use ipc_types::digital::{
    bitstream_capacity, pack_bitstream, ChainId, DigitalFrame, ListedObstacle, ObstacleList,
};
use ipc_types::{GrayImage, SchemeId, SwarmConfig};
use phy::{Budget, FrameCodec, Pair, PhyError};

/// Sides the source coder tries, largest first.
pub const SOURCE_SIDES: [usize; 3] = [64, 32, 16];

/// Bytes of the RIFF container in front of a simple lossy WebP's VP8 bitstream.
pub const RIFF_HEADER_BYTES: usize = 20;

/// Why a digital frame could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DigitalError {
    /// Even the smallest image at the lowest quality is larger than the frame holds.
    #[error(
        "no image fits {capacity} bytes: the smallest ({side} px, coarsest setting) takes \
         {smallest}"
    )]
    NoImageFits {
        /// Bitstream bytes the frame holds.
        capacity: usize,
        /// The smallest image's side.
        side: usize,
        /// Its bytes.
        smallest: usize,
    },
    /// The WebP encoder refused the image.
    #[error("WebP encoder: {0}")]
    Webp(String),
    /// The BPG encoder refused the image, or this build has none.
    #[error(transparent)]
    Bpg(#[from] BpgEncodeError),
    /// A coded image larger than the frame (a source coder broke its budget).
    #[error("bitstream does not fit its frame: {0}")]
    Unfit(String),
    /// The chain refused the payload.
    #[error(transparent)]
    Phy(#[from] PhyError),
}

/// One image as the source coder sent it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceCoded {
    /// The VP8 bitstream or the BPG file.
    pub bytes: Vec<u8>,
    /// Side of the coded image.
    pub side: usize,
    /// WebP quality 0..=100 (higher is finer) or BPG QP 0..=51 (lower is finer).
    pub quality: u8,
}

/// The source coder `cfg` names, or this build's default (BPG with the `bpg` feature, WebP
/// without); BPG in a build without the feature is an error that names it.
pub fn configured_source(cfg: &SwarmConfig) -> Result<DigitalSource, BpgEncodeError> {
    source_in_build(cfg, crate::bpg::AVAILABLE)
}

/// [`configured_source`] in a build that has BPG (`bpg_built`) or not.
fn source_in_build(cfg: &SwarmConfig, bpg_built: bool) -> Result<DigitalSource, BpgEncodeError> {
    match DigitalSource::configured(&cfg.broadcast.digital) {
        Some(DigitalSource::Bpg) if !bpg_built => Err(BpgEncodeError::Unavailable),
        Some(s) => Ok(s),
        None if bpg_built => Ok(DigitalSource::Bpg),
        None => Ok(DigitalSource::Webp),
    }
}

/// The best image of `source` that fits `capacity` bytes.
pub fn fit_source(
    source: DigitalSource,
    image: &GrayImage,
    capacity: usize,
) -> Result<SourceCoded, DigitalError> {
    match source {
        DigitalSource::Bpg => fit_bpg(image, capacity),
        DigitalSource::Webp => fit_webp(image, capacity),
    }
}

/// The 8-bit samples of `image` scaled to `side` (area filter), row by row: what the source
/// coders code.
pub fn samples_at(image: &GrayImage, side: usize) -> Vec<u8> {
    let full: Vec<u8> = image
        .pixels
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    if side == image.side {
        return full;
    }
    let buf = image::ImageBuffer::<image::Luma<u8>, _>::from_raw(
        image.side as u32,
        image.side as u32,
        full,
    )
    .expect("side * side pixels");
    // Triangle on a 2x or 4x reduction averages each block: the area filter a codec's
    // scaler would use.
    image::imageops::resize(
        &buf,
        side as u32,
        side as u32,
        image::imageops::FilterType::Triangle,
    )
    .into_raw()
}

/// The VP8 bitstream of `image` scaled to `side`, at `quality`.
pub fn encode_webp(image: &GrayImage, side: usize, quality: u8) -> Result<Vec<u8>, DigitalError> {
    let pixels = samples_at(image, side);
    let mut out = Vec::new();
    let mut encoder = WebPEncoder::new(&mut out);
    let mut params = EncoderParams::default();
    params.use_lossy = true;
    params.lossy_quality = quality;
    encoder.set_params(params);
    encoder
        .encode(&pixels, side as u32, side as u32, ColorType::L8)
        .map_err(|e| DigitalError::Webp(e.to_string()))?;
    if out.len() < RIFF_HEADER_BYTES || &out[12..16] != b"VP8 " {
        return Err(DigitalError::Webp(
            "the encoder did not write a simple lossy container".into(),
        ));
    }
    let len = u32::from_le_bytes([out[16], out[17], out[18], out[19]]) as usize;
    let end = (RIFF_HEADER_BYTES + len).min(out.len());
    Ok(out[RIFF_HEADER_BYTES..end].to_vec())
}

/// The largest, then best, WebP image that fits `capacity` bytes ([`fit_by_bisection`] over
/// the quality, 0 the coarsest, 100 the finest).
pub fn fit_webp(image: &GrayImage, capacity: usize) -> Result<SourceCoded, DigitalError> {
    fit_by_bisection(image, capacity, (0, 100), encode_webp)
}

/// The BPG file of `image` scaled to `side`, at `qp`.
pub fn encode_bpg(image: &GrayImage, side: usize, qp: u8) -> Result<Vec<u8>, DigitalError> {
    Ok(crate::bpg::encode(&samples_at(image, side), side, qp)?.bytes)
}

/// The largest, then finest, BPG image that fits `capacity` bytes ([`fit_by_bisection`] over
/// the QP, 51 the coarsest, 0 the finest).
pub fn fit_bpg(image: &GrayImage, capacity: usize) -> Result<SourceCoded, DigitalError> {
    fit_by_bisection(image, capacity, (MAX_QP, 0), encode_bpg)
}

/// The largest side of [`SOURCE_SIDES`] whose coarsest setting fits `capacity`, at the
/// finest setting found to fit by bisection between `settings` = (coarsest, finest); the
/// size grows towards the finest but not strictly, so the answer is the finest that was seen
/// to fit.
fn fit_by_bisection(
    image: &GrayImage,
    capacity: usize,
    (coarsest, finest): (u8, u8),
    encode: impl Fn(&GrayImage, usize, u8) -> Result<Vec<u8>, DigitalError>,
) -> Result<SourceCoded, DigitalError> {
    // Step t of 0..=span is the setting t steps from the coarsest towards the finest.
    let span = coarsest.abs_diff(finest) as i32;
    let setting = |t: i32| {
        if finest > coarsest {
            coarsest + t as u8
        } else {
            coarsest - t as u8
        }
    };
    let mut smallest = (0, usize::MAX);
    for side in SOURCE_SIDES.into_iter().filter(|s| *s <= image.side) {
        let floor = encode(image, side, coarsest)?;
        if floor.len() > capacity {
            smallest = (side, floor.len());
            continue;
        }
        let mut best = (0, floor);
        let (mut lo, mut hi) = (1, span);
        while lo <= hi {
            let t = lo + (hi - lo) / 2;
            let bytes = encode(image, side, setting(t))?;
            if bytes.len() <= capacity {
                if t > best.0 {
                    best = (t, bytes);
                }
                lo = t + 1;
            } else {
                hi = t - 1;
            }
        }
        return Ok(SourceCoded {
            bytes: best.1,
            side,
            quality: setting(best.0),
        });
    }
    Err(DigitalError::NoImageFits {
        capacity,
        side: smallest.0,
        smallest: smallest.1,
    })
}

/// The obstacles of a noise-free semantic image (module docs): centre and radius in pixels,
/// in raster order of each component's first pixel.
pub fn list_obstacles(image: &GrayImage, disc_radius_px: f64) -> Vec<ListedObstacle> {
    let diameter = 2.0 * disc_radius_px;
    let mut out = Vec::new();
    for component in image.dark_components(0.5) {
        let n = component.len() as f64;
        let pts: Vec<[f64; 2]> = component
            .iter()
            .map(|&(c, r)| [c as f64 + 0.5, r as f64 + 0.5])
            .collect();
        let mean = pts
            .iter()
            .fold([0.0, 0.0], |m, p| [m[0] + p[0], m[1] + p[1]]);
        let mean = [mean[0] / n, mean[1] / n];
        // Principal axis of the pixel scatter (2x2 symmetric eigenvector, closed form).
        let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
        for p in &pts {
            let (dx, dy) = (p[0] - mean[0], p[1] - mean[1]);
            sxx += dx * dx;
            syy += dy * dy;
            sxy += dx * dy;
        }
        let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let axis = [angle.cos(), angle.sin()];
        let along: Vec<f64> = pts
            .iter()
            .map(|p| (p[0] - mean[0]) * axis[0] + (p[1] - mean[1]) * axis[1])
            .collect();
        let lo = along.iter().copied().fold(f64::INFINITY, f64::min) - 0.5;
        let hi = along.iter().copied().fold(f64::NEG_INFINITY, f64::max) + 0.5;
        let k = ((hi - lo) / diameter).round().max(1.0) as usize;
        if k == 1 {
            out.push(ListedObstacle {
                center_px: mean,
                radius_px: (n / std::f64::consts::PI).sqrt(),
            });
            continue;
        }
        let (first, last) = (lo + disc_radius_px, hi - disc_radius_px);
        for j in 0..k {
            let t = first + (last - first) * j as f64 / (k - 1) as f64;
            out.push(ListedObstacle {
                center_px: [mean[0] + t * axis[0], mean[1] + t * axis[1]],
                radius_px: disc_radius_px,
            });
        }
    }
    out
}

/// What a digital frame carries.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Content {
    /// The semantic image through a source coder.
    Image(DigitalSource),
    /// The obstacle list, objects of `disc_radius_px`.
    List { disc_radius_px: f64 },
}

/// What the last frame sent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DigitalStats {
    /// Side, quality and bytes of the last image sent (`digital`).
    pub last_image: Option<(usize, u8, usize)>,
    /// Lists that left obstacles out, so far.
    pub truncated_lists: u64,
}

/// The transmitter of `digital` or `digital-list`.
pub struct DigitalScheme {
    id: SchemeId,
    codec: FrameCodec,
    chain: ChainId,
    content: Content,
    stats: DigitalStats,
    /// The last image coded and its payload: the coders are deterministic, and the leader's
    /// semantic image of a still arena is the same frame after frame (a BPG fit is several
    /// x265 runs).
    last: Option<(Vec<f32>, Vec<u8>)>,
}

impl DigitalScheme {
    /// The transmitter of `pair` within `budget`: `source`'s bitstream of the image (`list`
    /// `None`) or the obstacle list of objects `disc_radius_px` in radius.
    pub fn new(
        pair: Pair,
        budget: Budget,
        list: Option<f64>,
        source: DigitalSource,
    ) -> Result<Self, PhyError> {
        let codec = FrameCodec::new(pair, budget)?;
        Ok(Self {
            id: if list.is_some() {
                SchemeId::DigitalList
            } else {
                SchemeId::Digital
            },
            chain: codec.chain_id(),
            codec,
            content: match list {
                Some(disc_radius_px) => Content::List { disc_radius_px },
                None => Content::Image(source),
            },
            stats: DigitalStats::default(),
            last: None,
        })
    }

    /// The configured transmitter of `id` (`digital` or `digital-list`).
    pub fn from_config(cfg: &SwarmConfig, id: SchemeId) -> Result<Self, DigitalError> {
        let d = &cfg.broadcast.digital;
        Ok(match id {
            SchemeId::DigitalList => {
                let mpp = 2.0 * cfg.arena.half_size / ipc_types::IMAGE_SIDE as f64;
                Self::new(
                    Pair::from_config(d.list_qam, &d.list_rate)?,
                    Budget::ChannelUses(d.list_channel_uses as usize),
                    Some(cfg.scenario.obstacle_radius / mpp),
                    DigitalSource::Webp,
                )?
            }
            _ => Self::new(
                Pair::from_config(d.qam, &d.rate)?,
                Budget::from_config(&d.budget)?,
                None,
                configured_source(cfg)?,
            )?,
        })
    }

    /// The source coder of the image (`None` for the obstacle list).
    pub fn source(&self) -> Option<DigitalSource> {
        match self.content {
            Content::Image(s) => Some(s),
            Content::List { .. } => None,
        }
    }

    /// The frame codec.
    pub fn codec(&self) -> &FrameCodec {
        &self.codec
    }

    /// What the frames so far sent.
    pub fn stats(&self) -> &DigitalStats {
        &self.stats
    }

    /// The information bits of one frame for `image`.
    pub fn payload(&mut self, image: &GrayImage) -> Result<Vec<u8>, DigitalError> {
        let bits = self.codec.payload_bits();
        match self.content {
            Content::Image(source) => {
                if let Some((pixels, payload)) = &self.last {
                    if *pixels == image.pixels {
                        return Ok(payload.clone());
                    }
                }
                let coded = fit_source(source, image, bitstream_capacity(bits))?;
                self.stats.last_image = Some((coded.side, coded.quality, coded.bytes.len()));
                let payload = pack_bitstream(&coded.bytes, bits)
                    .map_err(|e| DigitalError::Unfit(e.to_string()))?;
                self.last = Some((image.pixels.clone(), payload.clone()));
                Ok(payload)
            }
            Content::List { disc_radius_px } => {
                let list = ObstacleList {
                    obstacles: list_obstacles(image, disc_radius_px),
                };
                let left_out = list
                    .obstacles
                    .len()
                    .saturating_sub(ObstacleList::capacity(bits));
                if left_out > 0 {
                    self.stats.truncated_lists += 1;
                    // Followers will not know of these obstacles from this frame: say so
                    // (the first time and every 100th after).
                    if self.stats.truncated_lists % 100 == 1 {
                        tracing::warn!(
                            obstacles = list.obstacles.len(),
                            left_out,
                            truncated_lists = self.stats.truncated_lists,
                            "obstacle list longer than the frame holds; the last ones left out"
                        );
                    }
                }
                Ok(list.to_bits(image.side, bits))
            }
        }
    }

    /// Which scheme this is (`digital` or `digital-list`).
    pub fn id(&self) -> SchemeId {
        self.id
    }

    /// The frame bytes for `image`.
    pub fn frame(&mut self, image: &GrayImage) -> Result<Vec<u8>, DigitalError> {
        let payload = self.payload(image)?;
        self.frame_of_payload(&payload)
    }

    /// The frame bytes carrying the information bits `payload` ([`Self::payload`]'s).
    pub fn frame_of_payload(&self, payload: &[u8]) -> Result<Vec<u8>, DigitalError> {
        Ok(DigitalFrame {
            chain: self.chain,
            coded: self.codec.encode_bits(payload)?,
        }
        .to_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::semantic_image;
    use crate::render::{AerialCamera, Disc};
    use ipc_types::Footprint;
    use nalgebra::Vector2;

    fn scene(obstacles: &[[f64; 2]]) -> GrayImage {
        let cam = AerialCamera::new(Footprint::new(Vector2::zeros(), 4.0), 7);
        let discs: Vec<Disc> = obstacles
            .iter()
            .map(|c| Disc {
                center: Vector2::new(c[0], c[1]),
                radius: 0.25,
            })
            .collect();
        semantic_image(&cam.render(&discs, &[]))
    }

    fn wall() -> Vec<[f64; 2]> {
        // Six obstacles 0.55 m apart (0.05 m gaps) on a diagonal, as `scenario.wall` builds.
        let dir = Vector2::new(0.8, 0.6);
        (0..6)
            .map(|k| {
                let p = Vector2::new(-0.5, 1.0) + dir * (0.55 * (k as f64 - 2.5));
                [p.x, p.y]
            })
            .collect()
    }

    #[test]
    fn the_source_coder_fits_every_budget_it_can_and_says_when_it_cannot() {
        let img = scene(&[[-2.0, 1.5], [1.0, -1.0], [2.5, 2.5], [-3.0, -3.0]]);
        let mut last = 0;
        for capacity in [30, 40, 83, 189, 381] {
            let coded = fit_webp(&img, capacity).unwrap();
            assert!(coded.bytes.len() <= capacity, "{capacity}: {coded:?}");
            // A larger budget never buys a smaller image or a lower quality at one side.
            let rank = coded.side * 1000 + coded.quality as usize;
            assert!(rank >= last, "{capacity}: {coded:?}");
            last = rank;
        }
        assert_eq!(fit_webp(&img, 381).unwrap().side, 64);
        match fit_webp(&img, 10) {
            Err(DigitalError::NoImageFits {
                side: 16,
                smallest,
                capacity: 10,
            }) => {
                assert!(smallest > 10)
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_configured_source_is_the_builds_and_bpg_without_the_feature_is_refused() {
        let mut cfg = SwarmConfig::default_config();
        for (source, with, without) in [
            ("auto", Ok(DigitalSource::Bpg), Ok(DigitalSource::Webp)),
            (
                "bpg",
                Ok(DigitalSource::Bpg),
                Err(BpgEncodeError::Unavailable),
            ),
            ("webp", Ok(DigitalSource::Webp), Ok(DigitalSource::Webp)),
        ] {
            cfg.broadcast.digital.source = source.into();
            assert_eq!(source_in_build(&cfg, true), with, "{source}");
            assert_eq!(source_in_build(&cfg, false), without, "{source}");
        }
        let e = BpgEncodeError::Unavailable.to_string();
        assert!(e.contains("feature `bpg`") && e.contains("webp"), "{e}");
        cfg.broadcast.digital.source = "auto".into();
        let this_build = configured_source(&cfg).unwrap();
        assert_eq!(this_build == DigitalSource::Bpg, crate::bpg::AVAILABLE);
    }

    #[test]
    fn a_repeated_image_reuses_its_frame_and_a_new_one_is_coded() {
        let pair = Pair::from_config(16, "2/3").unwrap();
        let mut s =
            DigitalScheme::new(pair, Budget::EQUAL_BANDWIDTH, None, DigitalSource::Webp).unwrap();
        let (a, b) = (scene(&wall()), scene(&[[1.0, 1.0]]));
        let first = s.payload(&a).unwrap();
        assert_eq!(s.payload(&a).unwrap(), first);
        let other = s.payload(&b).unwrap();
        assert_ne!(other, first);
        let fresh = DigitalScheme::new(pair, Budget::EQUAL_BANDWIDTH, None, DigitalSource::Webp)
            .unwrap()
            .payload(&b)
            .unwrap();
        assert_eq!(other, fresh);
    }

    #[test]
    fn the_list_finds_scattered_obstacles_and_splits_walls() {
        let f = Footprint::new(Vector2::zeros(), 4.0);
        let r_px = 0.25 / f.metres_per_pixel();
        for truth in [
            vec![[-2.0, 1.5], [1.0, -1.0], [2.5, 2.5], [-3.0, -3.0]],
            wall(),
        ] {
            let found = list_obstacles(&scene(&truth), r_px);
            assert_eq!(found.len(), truth.len(), "{found:?}");
            for t in &truth {
                let t = Vector2::new(t[0], t[1]);
                let err = found
                    .iter()
                    .map(|o| {
                        (f.pixel_to_world(Vector2::new(o.center_px[0], o.center_px[1])) - t).norm()
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!(err < 0.1, "obstacle {t:?}: nearest listed {err:.3} m away");
            }
        }
    }

    #[test]
    fn frames_carry_the_chain_and_its_coded_bits() {
        let img = scene(&wall());
        for (pair, budget, list) in [
            (
                Pair::from_config(16, "2/3").unwrap(),
                Budget::EQUAL_BANDWIDTH,
                None,
            ),
            (
                Pair::from_config(4, "1/3").unwrap(),
                Budget::PaperCodewords(1),
                None,
            ),
            (
                Pair::from_config(4, "1/3").unwrap(),
                Budget::EQUAL_BANDWIDTH,
                Some(2.0),
            ),
        ] {
            let mut s = DigitalScheme::new(pair, budget, list, DigitalSource::Webp).unwrap();
            let bytes = s.frame(&img).unwrap();
            let frame = DigitalFrame::from_bytes(&bytes).unwrap();
            assert_eq!(frame.coded.len(), s.codec().coded_bits());
            assert_eq!(frame.chain, s.codec().chain_id());
        }
    }
}
