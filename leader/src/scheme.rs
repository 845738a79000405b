//! Broadcast schemes: how the leader turns the semantic image into frame bytes.
//!
//! Each scheme has a wire format fixed in `ipc_types::broadcast` and a decoder on the
//! follower side. `semantic` is the trained encoder ([`crate::codec`]); `raw` is the
//! uncompressed reference: one bit per pixel.

use crate::codec::SemanticScheme;
use ipc_types::broadcast::pack_bits;
use ipc_types::{GrayImage, SchemeId};
use nn::store::StoreError;
use std::path::Path;

/// An encoder on the leader.
pub trait BroadcastScheme {
    /// Which scheme this is (goes into the frame header).
    fn id(&self) -> SchemeId;
    /// Encodes one semantic image into frame bytes.
    fn encode(&mut self, image: &GrayImage) -> candle_core::Result<Vec<u8>>;
}

/// The binarised image packed 1 bit per pixel (1 = obstacle, i.e. value < 0.5).
#[derive(Debug, Default, Clone, Copy)]
pub struct RawScheme;

impl BroadcastScheme for RawScheme {
    fn id(&self) -> SchemeId {
        SchemeId::Raw
    }

    fn encode(&mut self, image: &GrayImage) -> candle_core::Result<Vec<u8>> {
        let bits: Vec<bool> = image.pixels.iter().map(|v| *v < 0.5).collect();
        Ok(pack_bits(&bits))
    }
}

impl BroadcastScheme for SemanticScheme {
    fn id(&self) -> SchemeId {
        SchemeId::Semantic
    }

    fn encode(&mut self, image: &GrayImage) -> candle_core::Result<Vec<u8>> {
        Ok(self.frame(image)?.to_bytes())
    }
}

/// The encoder of a scheme; `codec_dir` holds the semantic codec's files.
pub fn encoder(id: SchemeId, codec_dir: &Path) -> Result<Box<dyn BroadcastScheme>, StoreError> {
    Ok(match id {
        SchemeId::Raw => Box::new(RawScheme),
        SchemeId::Semantic => Box::new(SemanticScheme::load(codec_dir)?),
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
