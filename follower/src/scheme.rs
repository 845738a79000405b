//! Receive side of the broadcast schemes: frame bytes -> channel -> reconstructed image.
//! `raw` ([`RawReceiver`]), `semantic` ([`SemanticReceiver`], around [`crate::codec`]'s
//! decoder), `digital` and `digital-list` ([`crate::digital::DigitalReceiver`]); [`decoder`] picks a follower's receiver; [`FrameReceiver`] picks the frame to
//! decode from those taken off the bus at once and takes it (header and bytes) to an image or
//! to the reason it was refused.

use crate::channel::Channel;
use crate::codec::{decoder_stem, load_decoder, power_normalise, receivers, Decoder};
use crate::timing::{Stage, StageClock};
use ipc_types::broadcast::{unpack_bits, FrameError, SemanticFrame};
use ipc_types::rejections::RejectionKind;
use ipc_types::{BroadcastHeader, GrayImage, SchemeId, SwarmConfig, IMAGE_SIDE};
use nalgebra::Complex;
use nn::store::StoreError;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub use crate::receive::{DecodeError, Decoded, ReceiveScheme, Received};

/// The raw scheme's receiver: BPSK per bit (1 -> -1, 0 -> +1), hard decision after
/// equalisation. Its bit errors become salt-and-pepper noise in the image.
#[derive(Debug, Default, Clone, Copy)]
pub struct RawReceiver;

impl ReceiveScheme for RawReceiver {
    fn id(&self) -> SchemeId {
        SchemeId::Raw
    }

    fn check(&self, payload: &[u8]) -> Result<(), DecodeError> {
        let need = (IMAGE_SIDE * IMAGE_SIDE).div_ceil(8);
        // Exactly one image: a longer frame was packed for another image size.
        if payload.len() != need {
            return Err(DecodeError::Length {
                scheme: "raw",
                got: payload.len(),
                need,
            });
        }
        Ok(())
    }

    fn receive(&mut self, payload: &[u8], channel: &mut Channel) -> Result<Received, DecodeError> {
        self.check(payload)?;
        let n = IMAGE_SIDE * IMAGE_SIDE;
        let Some(bits) = unpack_bits(payload, n) else {
            return Err(DecodeError::Malformed(
                "raw frame shorter than its image".into(),
            ));
        };
        let symbols: Vec<Complex<f64>> = bits
            .iter()
            .map(|&b| Complex::new(if b { -1.0 } else { 1.0 }, 0.0))
            .collect();
        let (received, _h) = channel.transmit(&symbols);
        Ok(Received::Values(
            received.iter().map(|y| y.re as f32).collect(),
        ))
    }

    fn reconstruct(&mut self, received: &Received) -> Result<Decoded, DecodeError> {
        let received = received.values()?;
        if received.len() != IMAGE_SIDE * IMAGE_SIDE {
            return Err(DecodeError::Malformed(format!(
                "{} received values for an image of {} pixels",
                received.len(),
                IMAGE_SIDE * IMAGE_SIDE
            )));
        }
        Ok(Decoded::Image(GrayImage {
            side: IMAGE_SIDE,
            pixels: received
                .iter()
                .map(|&y| if y < 0.0 { 0.0 } else { 1.0 })
                .collect(),
        }))
    }
}

/// The `semantic` scheme's receiver: frame -> levels -> power normalisation -> this
/// follower's channel -> its decoder.
pub struct SemanticReceiver {
    decoder: Decoder,
    bits: u8,
}

impl SemanticReceiver {
    /// Loads decoder `index` of the codec directory `dir`.
    pub fn load(dir: &Path, index: usize) -> Result<Self, StoreError> {
        let mut l = load_decoder(dir, index)?;
        l.decoder.fold_batch_norm().map_err(|e| {
            nn::store::incompatible(
                &decoder_stem(dir, index),
                e.to_string(),
                "a decoder whose BatchNorms fold".into(),
            )
        })?;
        Ok(Self {
            decoder: l.decoder,
            bits: l.manifest.bits,
        })
    }

    /// The decoder.
    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// The payload as a frame of the decoder's size and bit depth.
    fn frame(&self, payload: &[u8]) -> Result<SemanticFrame, DecodeError> {
        let frame = SemanticFrame::from_bytes(payload)
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
        let n = self.decoder.symbols();
        if frame.bits != self.bits || frame.indices.len() != n {
            return Err(DecodeError::Malformed(format!(
                "frame of {} values of {} bits, this decoder reads {n} of {}",
                frame.indices.len(),
                frame.bits,
                self.bits
            )));
        }
        Ok(frame)
    }
}

impl ReceiveScheme for SemanticReceiver {
    fn id(&self) -> SchemeId {
        SchemeId::Semantic
    }

    fn check(&self, payload: &[u8]) -> Result<(), DecodeError> {
        self.frame(payload).map(|_| ())
    }

    fn receive(&mut self, payload: &[u8], channel: &mut Channel) -> Result<Received, DecodeError> {
        let frame = self.frame(payload)?;
        let n = self.decoder.symbols();
        let sent = power_normalise(&frame.values());
        let noise = channel.equalised_noise_real(n);
        Ok(Received::Values(
            sent.iter().zip(&noise).map(|(s, z)| s + z).collect(),
        ))
    }

    fn reconstruct(&mut self, received: &Received) -> Result<Decoded, DecodeError> {
        self.decoder
            .reconstruct(received.values()?)
            .map(Decoded::Image)
            .map_err(|e| DecodeError::Model(e.to_string()))
    }
}

/// Why a scheme's receiver could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReceiverError {
    /// The semantic decoder's files are missing or unusable.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The digital chain's configuration is unusable.
    #[error(transparent)]
    Phy(#[from] phy::PhyError),
}

/// The receiver of a scheme for follower `follower_id`: for `semantic`, decoder
/// `follower_id mod K` of the codec directory `codec_dir` (K decoders were trained); for the
/// digital schemes, the chain `cfg.broadcast.digital` names.
pub fn decoder(
    id: SchemeId,
    codec_dir: &Path,
    follower_id: usize,
    cfg: &SwarmConfig,
) -> Result<Box<dyn ReceiveScheme>, ReceiverError> {
    Ok(match id {
        SchemeId::Raw => Box::new(RawReceiver),
        SchemeId::Semantic => {
            let k = receivers(codec_dir)?.max(1);
            Box::new(SemanticReceiver::load(codec_dir, follower_id % k)?)
        }
        SchemeId::Digital | SchemeId::DigitalList => {
            Box::new(crate::digital::DigitalReceiver::from_config(cfg, id)?)
        }
    })
}

/// Why a broadcast frame was not used.
#[derive(Debug, thiserror::Error)]
pub enum FrameRejection {
    /// The header is wrong (version, scheme, length).
    #[error(transparent)]
    Header(#[from] FrameError),
    /// Rendered from a tick the world has not reached (the world waits for this follower
    /// before it steps, so no leader can have seen that tick).
    #[error(
        "broadcast frame {frame_id} is for tick {frame_tick}, ahead of the world's tick {tick}"
    )]
    TickAhead {
        frame_id: u64,
        frame_tick: u64,
        tick: u64,
    },
    /// The scheme's receiver could not be loaded.
    #[error("no receiver for scheme {scheme}: {detail}")]
    Receiver {
        scheme: &'static str,
        detail: String,
    },
    /// The payload does not decode.
    #[error(transparent)]
    Decode(#[from] DecodeError),
    /// The obstacle finder failed on the reconstruction (the follower's next step).
    #[error("obstacle finder: {0}")]
    Finder(String),
}

impl RejectionKind for FrameRejection {
    fn kind(&self) -> &'static str {
        match self {
            Self::Header(e) => e.kind(),
            Self::TickAhead { .. } => "tick ahead",
            Self::Receiver { .. } => "no receiver",
            Self::Decode(e) => e.kind(),
            Self::Finder(_) => "obstacle finder",
        }
    }
}

/// One follower's receivers, one per scheme, loaded when a scheme is first seen.
pub struct FrameReceiver {
    codec_dir: PathBuf,
    follower_id: usize,
    cfg: SwarmConfig,
    receivers: HashMap<SchemeId, Box<dyn ReceiveScheme>>,
}

impl FrameReceiver {
    /// Loads the configured scheme's receiver now, so a bad weight file is a start-up error;
    /// a frame of another scheme gets its receiver when it first arrives.
    pub fn new(
        configured: SchemeId,
        codec_dir: &Path,
        follower_id: usize,
        cfg: &SwarmConfig,
    ) -> Result<Self, ReceiverError> {
        let mut receivers = HashMap::new();
        receivers.insert(
            configured,
            decoder(configured, codec_dir, follower_id, cfg)?,
        );
        Ok(Self {
            codec_dir: codec_dir.to_path_buf(),
            follower_id,
            cfg: cfg.clone(),
            receivers,
        })
    }

    /// The header's checks: its version, scheme and length against the payload's, and the
    /// frame's tick against the world's `tick`. Returns the scheme.
    pub fn check_header(
        header: &BroadcastHeader,
        payload_len: usize,
        tick: u64,
    ) -> Result<SchemeId, FrameRejection> {
        let scheme = header.validate(payload_len)?;
        if header.tick > tick {
            return Err(FrameRejection::TickAhead {
                frame_id: header.frame_id,
                frame_tick: header.tick,
                tick,
            });
        }
        Ok(scheme)
    }

    /// The receiver of `scheme`, loaded if this is its first frame.
    fn receiver(&mut self, scheme: SchemeId) -> Result<&mut dyn ReceiveScheme, FrameRejection> {
        let rx =
            match self.receivers.entry(scheme) {
                std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => {
                    let rx = decoder(scheme, &self.codec_dir, self.follower_id, &self.cfg)
                        .map_err(|e| FrameRejection::Receiver {
                            scheme: scheme.name(),
                            detail: e.to_string(),
                        })?;
                    v.insert(rx)
                }
            };
        Ok(rx.as_mut())
    }

    /// Every check short of decoding ([`Self::check_header`], then the scheme's
    /// [`ReceiveScheme::check`]): what [`Self::decode`] refuses, except a failing model or
    /// what comes after it. Returns the scheme.
    pub fn check(
        &mut self,
        header: &BroadcastHeader,
        payload: &[u8],
        tick: u64,
    ) -> Result<SchemeId, FrameRejection> {
        let scheme = Self::check_header(header, payload.len(), tick)?;
        self.receiver(scheme)?.check(payload)?;
        Ok(scheme)
    }

    /// Checks a frame off the bus against the world's `tick` ([`Self::check`]) and decodes
    /// it through `channel`, charging the channel and the reconstruction to their stages of
    /// `clock`.
    pub fn decode(
        &mut self,
        header: &BroadcastHeader,
        payload: &[u8],
        tick: u64,
        channel: &mut Channel,
        clock: &mut StageClock,
    ) -> Result<Decoded, FrameRejection> {
        let scheme = Self::check_header(header, payload.len(), tick)?;
        let rx = self.receiver(scheme)?;
        clock.lap(Stage::Ipc);
        let received = rx.receive(payload, channel)?;
        clock.lap(Stage::Channel);
        let image = rx.reconstruct(&received)?;
        clock.lap(Stage::Decode);
        Ok(image)
    }

    /// Of the frames taken off the bus at once, the one to decode: the newest by the world
    /// tick it was rendered from (the later one handed out on a tie) among those that pass
    /// [`Self::check`] (each goes to `accepted`, for the delivery counts); each frame that
    /// fails it goes to `rejected`. Every frame is checked,
    /// not only the last one handed out: with several publishers the last one is any
    /// publisher's (`ipc_types::services::FrameInbox::drain`), and a malformed frame must
    /// neither hide the leader's nor go uncounted.
    pub fn pick(
        &mut self,
        frames: impl IntoIterator<Item = (BroadcastHeader, Vec<u8>)>,
        tick: u64,
        mut rejected: impl FnMut(FrameRejection),
        mut accepted: impl FnMut(&BroadcastHeader),
    ) -> Option<(BroadcastHeader, Vec<u8>)> {
        let mut newest: Option<(BroadcastHeader, Vec<u8>)> = None;
        for (header, payload) in frames {
            match self.check(&header, &payload, tick) {
                Err(e) => rejected(e),
                Ok(_) => {
                    accepted(&header);
                    if newest.as_ref().is_none_or(|(h, _)| header.tick >= h.tick) {
                        newest = Some((header, payload));
                    }
                }
            }
        }
        newest
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decoder_stem, DecoderManifest, DECODER_CHANNELS};
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};
    use ipc_types::broadcast::pack_bits;
    use ipc_types::config::ChannelKind;
    use nn::store;

    #[test]
    fn raw_bit_error_rate_matches_bpsk_theory() {
        // BPSK over AWGN: BER = Q(sqrt(2 Es/N0)); at 0 dB that is 0.0786.
        let bits: Vec<bool> = (0..4096).map(|i| i % 5 == 0).collect();
        let payload = pack_bits(&bits);
        let mut ch = Channel::new(ChannelKind::Awgn, 0.0, 11);
        let mut errors = 0usize;
        let frames = 50;
        for _ in 0..frames {
            let img = RawReceiver.decode_image(&payload, &mut ch).unwrap();
            errors += img
                .pixels
                .iter()
                .zip(&bits)
                .filter(|(p, b)| (**p == 0.0) != **b)
                .count();
        }
        let ber = errors as f64 / (frames * 4096) as f64;
        assert!((ber - 0.0786).abs() < 0.005, "BER {ber}");
        // High SNR: exact.
        let mut clean = Channel::new(ChannelKind::Awgn, 30.0, 1);
        let img = RawReceiver.decode_image(&payload, &mut clean).unwrap();
        assert!(img.pixels.iter().zip(&bits).all(|(p, b)| (*p == 0.0) == *b));
        assert!(matches!(
            RawReceiver.decode_image(&payload[..10], &mut clean),
            Err(DecodeError::Length { .. })
        ));
        let mut long = payload.clone();
        long.push(0);
        assert_eq!(
            RawReceiver.decode_image(&long, &mut clean),
            Err(DecodeError::Length {
                scheme: "raw",
                got: 513,
                need: 512
            })
        );
    }

    #[test]
    fn receiver_checks_frames_and_decodes_through_its_channel() {
        let dir = std::env::temp_dir().join(format!("follower-codec-{}", std::process::id()));
        let vm = VarMap::new();
        let d = Decoder::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), 16).unwrap();
        let manifest = DecoderManifest {
            index: 1,
            receivers: 2,
            symbols: 16,
            bits: 4,
            channels: DECODER_CHANNELS.to_vec(),
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
        };
        store::save(&vm, &manifest, &decoder_stem(&dir, 1)).unwrap();
        let mut rx = SemanticReceiver::load(&dir, 1).unwrap();
        let values: Vec<f32> = (0..16).map(|i| (i as f32 / 8.0) - 1.0).collect();
        let frame = SemanticFrame::from_values(&values, 4);
        // At 100 dB the receiver decodes exactly what the decoder makes of the clean frame.
        let mut ch = Channel::new(ChannelKind::Awgn, 100.0, 3);
        let got = rx.decode_image(&frame.to_bytes(), &mut ch).unwrap();
        let want = d.reconstruct(&power_normalise(&frame.values())).unwrap();
        let diff = got
            .pixels
            .iter()
            .zip(&want.pixels)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-4, "{diff}");
        // Wrong bit depth, wrong length, garbage: errors, not panics.
        let other = SemanticFrame::from_values(&values, 5).to_bytes();
        assert!(matches!(
            rx.decode(&other, &mut ch),
            Err(DecodeError::Malformed(_))
        ));
        let short = SemanticFrame::from_values(&values[..8], 4).to_bytes();
        assert!(rx.decode(&short, &mut ch).is_err());
        assert!(rx.decode(&[1, 2], &mut ch).is_err());
        // Wrong index in the manifest, missing files.
        assert!(SemanticReceiver::load(&dir, 0).is_err());
        store::save(&vm, &manifest, &decoder_stem(&dir, 0)).unwrap();
        let e = SemanticReceiver::load(&dir, 0).err().unwrap().to_string();
        assert!(e.contains("decoder 1"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
