//! Broadcast schemes: how the leader turns the semantic image into frame bytes.
//!
//! Each scheme has a wire format fixed in `ipc_types::broadcast` and a decoder on the
//! follower side. `semantic` is the trained encoder ([`crate::codec`]); `raw` is the
//! uncompressed reference: one bit per pixel; `digital` and `digital-list` are the
//! conventional chain's ([`crate::digital`]).

use crate::codec::SemanticScheme;
use ipc_types::broadcast::pack_bits;
use ipc_types::SwarmConfig;
use ipc_types::{GrayImage, SchemeId};
use nn::store::StoreError;
use std::path::Path;

/// Why a scheme's encoder could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SchemeError {
    /// The semantic codec's files are missing or unusable.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The digital chain's configuration is unusable (or names a source coder this build
    /// has not).
    #[error(transparent)]
    Digital(#[from] crate::digital::DigitalError),
}

/// Why one frame could not be encoded (the frame is skipped).
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The semantic encoder's network failed.
    #[error(transparent)]
    Model(#[from] candle_core::Error),
    /// The digital chain could not code this image.
    #[error(transparent)]
    Digital(#[from] crate::digital::DigitalError),
}

/// An encoder on the leader.
pub trait BroadcastScheme {
    /// Which scheme this is (goes into the frame header).
    fn id(&self) -> SchemeId;
    /// Encodes one semantic image into frame bytes.
    fn encode(&mut self, image: &GrayImage) -> Result<Vec<u8>, EncodeError>;
}

/// The binarised image packed 1 bit per pixel (1 = obstacle, i.e. value < 0.5).
#[derive(Debug, Default, Clone, Copy)]
pub struct RawScheme;

impl BroadcastScheme for RawScheme {
    fn id(&self) -> SchemeId {
        SchemeId::Raw
    }

    fn encode(&mut self, image: &GrayImage) -> Result<Vec<u8>, EncodeError> {
        let bits: Vec<bool> = image.pixels.iter().map(|v| *v < 0.5).collect();
        Ok(pack_bits(&bits))
    }
}

// The digital chain knows nothing of this trait (no module cycle): its frames are its own.
impl BroadcastScheme for crate::digital::DigitalScheme {
    fn id(&self) -> SchemeId {
        crate::digital::DigitalScheme::id(self)
    }

    fn encode(&mut self, image: &GrayImage) -> Result<Vec<u8>, EncodeError> {
        Ok(self.frame(image)?)
    }
}

impl BroadcastScheme for SemanticScheme {
    fn id(&self) -> SchemeId {
        SchemeId::Semantic
    }

    fn encode(&mut self, image: &GrayImage) -> Result<Vec<u8>, EncodeError> {
        Ok(self.frame(image)?.to_bytes())
    }
}

/// The encoder of a scheme; `codec_dir` holds the semantic codec's files, `cfg` the
/// digital chains' settings (`broadcast.digital`).
pub fn encoder(
    id: SchemeId,
    codec_dir: &Path,
    cfg: &SwarmConfig,
) -> Result<Box<dyn BroadcastScheme>, SchemeError> {
    Ok(match id {
        SchemeId::Raw => Box::new(RawScheme),
        SchemeId::Semantic => Box::new(SemanticScheme::load(codec_dir)?),
        SchemeId::Digital | SchemeId::DigitalList => {
            Box::new(crate::digital::DigitalScheme::from_config(cfg, id)?)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_packs_one_bit_per_pixel() {
        let mut img = GrayImage::filled(64, 1.0);
        img.set(0, 0, 0.0);
        img.set(9, 0, 0.2);
        let bytes = RawScheme.encode(&img).unwrap();
        assert_eq!(bytes.len(), 512);
        assert_eq!(bytes[0], 0x80);
        assert_eq!(bytes[1], 0x40);
        assert!(bytes[2..].iter().all(|b| *b == 0));
    }
}
