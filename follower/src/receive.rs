//! What every receive scheme is ([`ReceiveScheme`]) and what it yields or refuses
//! ([`Received`], [`Decoded`], [`DecodeError`]): apart from `scheme`, which picks the
//! receivers, so that a receiver (`digital`) depends on this and not on the module that
//! constructs it.

use crate::channel::Channel;
use ipc_types::digital::ListedObstacle;
use ipc_types::{GrayImage, SchemeId, IMAGE_SIDE};
use nalgebra::Complex;

/// A frame that cannot be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// The payload is not as long as the scheme's frames are.
    #[error("{scheme} frame of {got} bytes, the scheme's frames have {need}")]
    Length {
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
    /// A digital frame that did not survive the channel (a block failed its syndrome or
    /// CRC): dropped, like a lost frame. Not malformed input: counted apart.
    #[error("dropped: {0}")]
    Dropped(String),
}

impl DecodeError {
    /// Whether this is the channel's loss rather than a refused frame.
    pub fn is_drop(&self) -> bool {
        matches!(self, Self::Dropped(_))
    }
}

/// What a receiver hands from its channel to its reconstruction.
#[derive(Debug, Clone, PartialEq)]
pub enum Received {
    /// Equalised real values (raw's BPSK, semantic's latent).
    Values(Vec<f32>),
    /// Equalised complex symbols y / h with the frame's fading coefficient and the noise
    /// variance per symbol before equalisation (the digital chain's LLRs need both).
    Symbols {
        equalised: Vec<Complex<f64>>,
        fade: Complex<f64>,
        noise_variance: f64,
    },
}

impl Received {
    /// The real values, or an error for a receiver that needs them.
    pub(crate) fn values(&self) -> Result<&[f32], DecodeError> {
        match self {
            Self::Values(v) => Ok(v),
            Self::Symbols { .. } => Err(DecodeError::Malformed(
                "this receiver reconstructs from real values, got symbols".into(),
            )),
        }
    }
}

/// A reconstruction: the semantic image, or (`digital-list`) the leader's obstacles.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    /// The image, obstacles dark on white.
    Image(GrayImage),
    /// Obstacles in the leader's image coordinates.
    List(Vec<ListedObstacle>),
}

impl Decoded {
    /// As an image: a list is drawn as dark discs (pixels whose centre lies inside), so
    /// logs, pictures and image metrics treat every scheme alike.
    pub fn into_image(self) -> GrayImage {
        match self {
            Self::Image(img) => img,
            list => list.to_image(),
        }
    }

    /// [`Self::into_image`] of a borrowed reconstruction.
    pub fn to_image(&self) -> GrayImage {
        match self {
            Self::Image(img) => img.clone(),
            Self::List(list) => {
                let mut img = GrayImage::filled(IMAGE_SIDE, 1.0);
                for o in list {
                    for row in 0..IMAGE_SIDE {
                        for col in 0..IMAGE_SIDE {
                            let (dx, dy) = (
                                col as f64 + 0.5 - o.center_px[0],
                                row as f64 + 0.5 - o.center_px[1],
                            );
                            if dx * dx + dy * dy <= o.radius_px * o.radius_px {
                                img.set(col, row, 0.0);
                            }
                        }
                    }
                }
                img
            }
        }
    }
}

impl ipc_types::rejections::RejectionKind for DecodeError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Length { .. } => "length for the scheme",
            Self::Malformed(_) => "malformed payload",
            Self::Model(_) => "decoder failed",
            Self::Dropped(_) => "dropped (CRC)",
        }
    }
}

/// A decoder on a follower.
pub trait ReceiveScheme {
    /// Which scheme this decodes.
    fn id(&self) -> SchemeId;
    /// Whether the payload is a frame this receiver can decode (its length and structure),
    /// without decoding it: cheap, so a follower checks every frame it takes off the bus.
    /// [`Self::decode`] refuses exactly what this refuses, and may fail later only in its
    /// model or (digital schemes) in the channel ([`DecodeError::Dropped`]).
    fn check(&self, payload: &[u8]) -> Result<(), DecodeError>;
    /// Passes the frame's channel input through `channel`: the equalised real values the
    /// receiver reconstructs from.
    fn receive(&mut self, payload: &[u8], channel: &mut Channel) -> Result<Received, DecodeError>;
    /// Reconstructs the image (or list) from what [`Self::receive`] returned.
    fn reconstruct(&mut self, received: &Received) -> Result<Decoded, DecodeError>;
    /// [`Self::receive`], then [`Self::reconstruct`].
    fn decode(&mut self, payload: &[u8], channel: &mut Channel) -> Result<Decoded, DecodeError> {
        let received = self.receive(payload, channel)?;
        self.reconstruct(&received)
    }
    /// [`Self::decode`] as an image ([`Decoded::into_image`]).
    fn decode_image(
        &mut self,
        payload: &[u8],
        channel: &mut Channel,
    ) -> Result<GrayImage, DecodeError> {
        Ok(self.decode(payload, channel)?.into_image())
    }
}
