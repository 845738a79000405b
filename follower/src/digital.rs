//! The digital schemes' receiver (issue 18): coded bits -> this follower's QAM symbols ->
//! its channel -> max-log LLRs -> 5G NR LDPC decoding -> CRC -> a BPG file or a WebP
//! bitstream (`digital`: BPG's magic tells which, [`decode_source`]) or the leader's obstacle
//! list (`digital-list`).
//!
//! Failure rule: a frame with a block that fails its syndrome or CRC is dropped
//! ([`DecodeError::Dropped`]): the follower keeps what it believed, as for a lost frame,
//! and counts the drop apart from malformed frames. So is a frame that passed its CRC but
//! whose content does not parse: its bits came through the channel, and a CRC16 passes
//! about one wrong block in 65536, which `swarm eval codec`'s 10^5 failing frames do meet.
//! Only the frame's preamble, which does not cross the channel, can make it malformed.

use crate::channel::Channel;
use crate::receive::{DecodeError, Decoded, ReceiveScheme, Received};
use image_webp::WebPDecoder;
use ipc_types::config::SwarmConfig;
use ipc_types::digital::{unpack_bitstream, DigitalFrame, ObstacleList};
use ipc_types::{GrayImage, SchemeId, IMAGE_SIDE};
use phy::{Budget, FrameCodec, Pair, PhyError};
use std::io::Cursor;

/// The VP8 bitstream in the simple lossy container the decoder reads (the leader strips
/// it: `leader::digital::RIFF_HEADER_BYTES`).
fn riff(vp8: &[u8]) -> Vec<u8> {
    let pad = vp8.len() % 2;
    let mut out = Vec::with_capacity(20 + vp8.len() + pad);
    out.extend_from_slice(b"RIFF");
    out.extend_from_slice(&((4 + 8 + vp8.len() + pad) as u32).to_le_bytes());
    out.extend_from_slice(b"WEBPVP8 ");
    out.extend_from_slice(&(vp8.len() as u32).to_le_bytes());
    out.extend_from_slice(vp8);
    out.resize(out.len() + pad, 0);
    out
}

/// Decodes the image the leader's source coder sent, BPG (by its magic) or WebP, and scales
/// it to `side` pixels.
pub fn decode_source(bytes: &[u8], side: usize) -> Result<GrayImage, DecodeError> {
    if ipc_types::bpg::is_bpg(bytes) {
        decode_bpg(bytes, side)
    } else {
        decode_webp(bytes, side)
    }
}

/// Decodes a BPG file the leader sent and scales it to `side` pixels.
pub fn decode_bpg(bytes: &[u8], side: usize) -> Result<GrayImage, DecodeError> {
    let picture =
        crate::bpg::decode(bytes).map_err(|e| DecodeError::Malformed(format!("BPG file: {e}")))?;
    let (w, h) = (picture.width, picture.height);
    if w != h || w > side {
        return Err(DecodeError::Malformed(format!(
            "BPG file: a {w}x{h} image, not square within {side} px"
        )));
    }
    gray_at_side(picture.samples, w, side)
}

/// Grey samples of a `w` px square scaled to `side` (the scaler the leader reduces with).
fn gray_at_side(grey: Vec<u8>, w: usize, side: usize) -> Result<GrayImage, DecodeError> {
    let buf = image::ImageBuffer::<image::Luma<u8>, _>::from_raw(w as u32, w as u32, grey)
        .ok_or_else(|| DecodeError::Malformed("decoded buffer of the wrong size".into()))?;
    let full = if w == side {
        buf
    } else {
        image::imageops::resize(
            &buf,
            side as u32,
            side as u32,
            image::imageops::FilterType::Triangle,
        )
    };
    Ok(GrayImage {
        side,
        pixels: full.into_raw().iter().map(|&v| v as f32 / 255.0).collect(),
    })
}

/// Decodes a VP8 bitstream the leader sent and scales it to `side` pixels.
pub fn decode_webp(vp8: &[u8], side: usize) -> Result<GrayImage, DecodeError> {
    let bad = |e: String| DecodeError::Malformed(format!("WebP bitstream: {e}"));
    let mut decoder = WebPDecoder::new(Cursor::new(riff(vp8))).map_err(|e| bad(e.to_string()))?;
    let (w, h) = decoder.dimensions();
    if w != h || w == 0 || w as usize > side {
        return Err(bad(format!("a {w}x{h} image, not square within {side} px")));
    }
    let size = decoder
        .output_buffer_size()
        .ok_or_else(|| bad("image too large".into()))?;
    let mut buf = vec![0u8; size];
    decoder
        .read_image(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    let channels = size / (w as usize * h as usize);
    // Lossy WebP decodes to RGB; the image was grey, so the channels agree up to rounding.
    let grey: Vec<u8> = buf
        .chunks_exact(channels)
        .map(|p| (p.iter().map(|&v| v as u32).sum::<u32>() / channels as u32) as u8)
        .collect();
    gray_at_side(grey, w as usize, side)
}

/// The receiver of `digital` or `digital-list`.
#[derive(Debug, Clone)]
pub struct DigitalReceiver {
    id: SchemeId,
    codec: FrameCodec,
}

impl DigitalReceiver {
    /// The receiver of `pair` within `budget` for scheme `id`.
    pub fn new(id: SchemeId, pair: Pair, budget: Budget) -> Result<Self, PhyError> {
        Ok(Self {
            id,
            codec: FrameCodec::new(pair, budget)?,
        })
    }

    /// The configured receiver of `id` (`broadcast.digital`).
    pub fn from_config(cfg: &SwarmConfig, id: SchemeId) -> Result<Self, PhyError> {
        let d = &cfg.broadcast.digital;
        if id == SchemeId::DigitalList {
            Self::new(
                id,
                Pair::from_config(d.list_qam, &d.list_rate)?,
                Budget::ChannelUses(d.list_channel_uses as usize),
            )
        } else {
            Self::new(
                id,
                Pair::from_config(d.qam, &d.rate)?,
                Budget::from_config(&d.budget)?,
            )
        }
    }

    /// The frame codec.
    pub fn codec(&self) -> &FrameCodec {
        &self.codec
    }

    /// The payload as a frame of this receiver's chain.
    fn frame(&self, payload: &[u8]) -> Result<DigitalFrame, DecodeError> {
        let frame =
            DigitalFrame::from_bytes(payload).map_err(|e| DecodeError::Malformed(e.to_string()))?;
        let c = &frame.chain;
        let pair = self.codec.pair();
        if *c != self.codec.chain_id() || frame.coded.len() != self.codec.coded_bits() {
            return Err(DecodeError::Malformed(format!(
                "frame of the chain {c:?} with {} coded bits; this follower decodes {} in {} \
                 ({} coded bits)",
                frame.coded.len(),
                pair.label(),
                self.codec.budget().name(),
                self.codec.coded_bits()
            )));
        }
        Ok(frame)
    }
}

impl ReceiveScheme for DigitalReceiver {
    fn id(&self) -> SchemeId {
        self.id
    }

    fn check(&self, payload: &[u8]) -> Result<(), DecodeError> {
        self.frame(payload).map(|_| ())
    }

    fn receive(&mut self, payload: &[u8], channel: &mut Channel) -> Result<Received, DecodeError> {
        let frame = self.frame(payload)?;
        let (equalised, fade) = channel.transmit(&self.codec.modulate(&frame.coded));
        Ok(Received::Symbols {
            equalised,
            fade,
            noise_variance: channel.noise_variance(),
        })
    }

    fn reconstruct(&mut self, received: &Received) -> Result<Decoded, DecodeError> {
        let Received::Symbols {
            equalised,
            fade,
            noise_variance,
        } = received
        else {
            return Err(DecodeError::Malformed(
                "the digital receiver reconstructs from symbols, got real values".into(),
            ));
        };
        let bits = match self.codec.decode(equalised, *fade, *noise_variance) {
            Ok(bits) => bits,
            Err(e @ phy::DecodeError::Failed { .. }) => {
                return Err(DecodeError::Dropped(e.to_string()))
            }
            Err(phy::DecodeError::Input(e)) => return Err(DecodeError::Malformed(e.to_string())),
        };
        let undetected =
            |e: String| DecodeError::Dropped(format!("undetected error, passed its CRC but {e}"));
        match self.id {
            SchemeId::DigitalList => Ok(Decoded::List(
                ObstacleList::from_bits(&bits, IMAGE_SIDE)
                    .map_err(|e| undetected(e.to_string()))?
                    .obstacles,
            )),
            _ => {
                let coded = unpack_bitstream(&bits).map_err(|e| undetected(e.to_string()))?;
                // Not the channel's doing: this build cannot read what the leader sends.
                if ipc_types::bpg::is_bpg(&coded) && !crate::bpg::AVAILABLE {
                    let e = crate::bpg::BpgDecodeError::Unavailable;
                    return Err(DecodeError::Malformed(e.to_string()));
                }
                let image =
                    decode_source(&coded, IMAGE_SIDE).map_err(|e| undetected(e.to_string()))?;
                Ok(Decoded::Image(image))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::config::ChannelKind;
    use ipc_types::digital::{pack_bitstream, ListedObstacle};

    #[test]
    fn a_list_decodes_at_high_snr_and_is_dropped_at_very_low_snr() {
        let mut rx = DigitalReceiver::new(
            SchemeId::DigitalList,
            Pair::from_config(4, "1/3").unwrap(),
            Budget::EQUAL_BANDWIDTH,
        )
        .unwrap();
        let list = ObstacleList {
            obstacles: vec![ListedObstacle {
                center_px: [20.0, 30.0],
                radius_px: 2.0,
            }],
        };
        let bits = list.to_bits(IMAGE_SIDE, rx.codec().payload_bits());
        let frame = DigitalFrame {
            chain: rx.codec().chain_id(),
            coded: rx.codec().encode_bits(&bits).unwrap(),
        }
        .to_bytes();
        let mut clean = Channel::new(ChannelKind::Awgn, 20.0, 1);
        match rx.decode(&frame, &mut clean).unwrap() {
            Decoded::List(got) => {
                assert_eq!(got.len(), 1);
                // Within half a quantisation step (64 px / 512 / 2).
                assert!((got[0].center_px[0] - 20.0).abs() <= 0.0625 + 1e-9);
            }
            other => panic!("{other:?}"),
        }
        let mut awful = Channel::new(ChannelKind::Awgn, -10.0, 1);
        assert!(matches!(
            rx.decode(&frame, &mut awful),
            Err(DecodeError::Dropped(_))
        ));
        // Another chain's frame, truncated and oversized frames: refused, never a panic.
        let other = DigitalReceiver::new(
            SchemeId::DigitalList,
            Pair::from_config(16, "1/3").unwrap(),
            Budget::EQUAL_BANDWIDTH,
        )
        .unwrap();
        assert!(matches!(
            other.check(&frame),
            Err(DecodeError::Malformed(_))
        ));
        assert!(rx.check(&frame[..frame.len() - 1]).is_err());
        let mut long = frame.clone();
        long.push(0);
        assert!(rx.check(&long).is_err());
    }

    #[test]
    fn a_corrupted_bitstream_behind_a_valid_crc_is_dropped_not_a_panic() {
        let mut rx = DigitalReceiver::new(
            SchemeId::Digital,
            Pair::from_config(4, "2/3").unwrap(),
            Budget::EQUAL_BANDWIDTH,
        )
        .unwrap();
        let garbage: Vec<u8> = (0..30).map(|i| (i * 91 % 256) as u8).collect();
        let bits = pack_bitstream(&garbage, rx.codec().payload_bits()).unwrap();
        let frame = DigitalFrame {
            chain: rx.codec().chain_id(),
            coded: rx.codec().encode_bits(&bits).unwrap(),
        }
        .to_bytes();
        let mut clean = Channel::new(ChannelKind::Awgn, 30.0, 1);
        // As an undetected channel error would be: lost, counted as a drop.
        match rx.decode(&frame, &mut clean) {
            Err(e @ DecodeError::Dropped(_)) => {
                assert!(e.to_string().contains("passed its CRC"), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }
}
