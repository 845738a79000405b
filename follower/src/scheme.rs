//! Receive side of the broadcast schemes: frame bytes -> channel -> reconstructed image.

use crate::channel::Channel;
use crate::codec::{receivers, SemanticReceiver};
use ipc_types::broadcast::unpack_bits;
use ipc_types::{GrayImage, SchemeId, IMAGE_SIDE};
use nalgebra::Complex;
use nn::store::StoreError;
use std::path::Path;

/// A frame that cannot be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// The payload is shorter than the scheme needs.
    #[error("{scheme} frame of {got} bytes is too short (need {need})")]
    TooShort {
        scheme: &'static str,
        got: usize,
        need: usize,
    },
    /// The payload does not fit the receiver (preamble, bit depth, length).
    #[error("malformed frame: {0}")]
    Malformed(String),
    /// The decoder's network failed (or produced non-finite values).
    #[error("decoder failed: {0}")]
    Model(String),
}

/// A decoder on a follower.
pub trait ReceiveScheme {
    /// Which scheme this decodes.
    fn id(&self) -> SchemeId;
    /// Passes the frame's channel input through `channel` and reconstructs the image.
    fn decode(&mut self, payload: &[u8], channel: &mut Channel) -> Result<GrayImage, DecodeError>;
}

/// The raw scheme's receiver: BPSK per bit (1 -> -1, 0 -> +1), hard decision after
/// equalisation. Its bit errors become salt-and-pepper noise in the image.
#[derive(Debug, Default, Clone, Copy)]
pub struct RawReceiver;

impl ReceiveScheme for RawReceiver {
    fn id(&self) -> SchemeId {
        SchemeId::Raw
    }

    fn decode(&mut self, payload: &[u8], channel: &mut Channel) -> Result<GrayImage, DecodeError> {
        let n = IMAGE_SIDE * IMAGE_SIDE;
        let bits = unpack_bits(payload, n).ok_or(DecodeError::TooShort {
            scheme: "raw",
            got: payload.len(),
            need: n / 8,
        })?;
        let symbols: Vec<Complex<f64>> = bits
            .iter()
            .map(|&b| Complex::new(if b { -1.0 } else { 1.0 }, 0.0))
            .collect();
        let (received, _h) = channel.transmit(&symbols);
        Ok(GrayImage {
            side: IMAGE_SIDE,
            pixels: received
                .iter()
                .map(|y| if y.re < 0.0 { 0.0 } else { 1.0 })
                .collect(),
        })
    }
}

/// The receiver of a scheme for follower `follower_id`: for `semantic`, decoder
/// `follower_id mod K` of the codec directory `codec_dir` (K decoders were trained).
pub fn decoder(
    id: SchemeId,
    codec_dir: &Path,
    follower_id: usize,
) -> Result<Box<dyn ReceiveScheme>, StoreError> {
    Ok(match id {
        SchemeId::Raw => Box::new(RawReceiver),
        SchemeId::Semantic => {
            let k = receivers(codec_dir)?.max(1);
            Box::new(SemanticReceiver::load(codec_dir, follower_id % k)?)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::broadcast::pack_bits;
    use ipc_types::config::ChannelKind;

    #[test]
    fn raw_bit_error_rate_matches_bpsk_theory() {
        // BPSK over AWGN: BER = Q(sqrt(2 Es/N0)); at 0 dB that is 0.0786.
        let bits: Vec<bool> = (0..4096).map(|i| i % 5 == 0).collect();
        let payload = pack_bits(&bits);
        let mut ch = Channel::new(ChannelKind::Awgn, 0.0, 11);
        let mut errors = 0usize;
        let frames = 50;
        for _ in 0..frames {
            let img = RawReceiver.decode(&payload, &mut ch).unwrap();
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
        let img = RawReceiver.decode(&payload, &mut clean).unwrap();
        assert!(img.pixels.iter().zip(&bits).all(|(p, b)| (*p == 0.0) == *b));
        assert!(matches!(
            RawReceiver.decode(&payload[..10], &mut clean),
            Err(DecodeError::TooShort { .. })
        ));
    }
}
