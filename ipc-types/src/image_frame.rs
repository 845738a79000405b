//! An image a process really had, on the bus for the recorder: the leader's semantic image
//! as it went into its encoder (`leader/image`), a follower's reconstruction as its decoder
//! produced it (`followers/image`, published only by the followers
//! `recording.follower_images` names).

use crate::footprint::GrayImage;
use crate::limits::{FORMAT_VERSION, IMAGE_SIDE, MAX_FOLLOWERS};
use iceoryx2::prelude::ZeroCopySend;

/// Pixels of the largest image (a square of [`IMAGE_SIDE`]).
pub const IMAGE_PIXELS: usize = IMAGE_SIDE * IMAGE_SIDE;

/// Which end of the broadcast link an image was taken at ([`ImageFrame::side`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkSide {
    /// The leader's semantic image as it went into the encoder.
    Leader,
    /// A follower's reconstruction as its decoder produced it.
    Follower {
        /// Follower id.
        id: u32,
    },
}

/// One square gray image, 8 bits per pixel, row-major (0 black .. 255 white).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sbc::ImageFrame")]
pub struct ImageFrame {
    /// [`FORMAT_VERSION`] of the sender.
    pub format_version: u32,
    /// 0: the leader's; 1: a follower's.
    pub side: u32,
    /// The follower's id (0 for the leader's).
    pub follower_id: u32,
    /// Side of the square in pixels, `1..=IMAGE_SIDE`; `pixels[..width * width]` hold it.
    pub width: u32,
    /// World tick of the ground truth the frame was rendered from.
    pub tick: u64,
    /// The leader's frame counter (the broadcast header's `frame_id`).
    pub frame_id: u64,
    /// Wall clock (ns since the Unix epoch) when the image existed: the leader's broadcast
    /// stamp, or the moment the follower's decoder finished.
    pub stamp_ns: u64,
    /// The pixels.
    pub pixels: [u8; IMAGE_PIXELS],
}

impl Default for ImageFrame {
    fn default() -> Self {
        Self {
            format_version: FORMAT_VERSION,
            side: 0,
            follower_id: 0,
            width: 0,
            tick: 0,
            frame_id: 0,
            stamp_ns: 0,
            pixels: [0; IMAGE_PIXELS],
        }
    }
}

/// Why a received image cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageFrameError {
    /// The sender speaks another wire format.
    #[error("image frame has format version {got}, this build speaks {FORMAT_VERSION}")]
    Version { got: u32 },
    /// The side is neither the leader's nor a follower's, or the follower id is out of range.
    #[error("image frame names side {side}, follower {id}: not the leader (0) or a follower (1) below {MAX_FOLLOWERS}")]
    Side { side: u32, id: u32 },
    /// The width is zero or larger than the wire's square.
    #[error("image frame of tick {tick} is {width} pixels wide: 1..={IMAGE_SIDE} fit")]
    Width { tick: u64, width: u32 },
}

impl crate::rejections::RejectionKind for ImageFrameError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::Side { .. } => "side",
            Self::Width { .. } => "width",
        }
    }
}

impl ImageFrame {
    /// The frame of `image` (values in [0, 1], quantised to 0..=255: out-of-range values
    /// clamped, NaN to 0); `None` if it is larger than the wire's square.
    pub fn from_gray(
        tick: u64,
        frame_id: u64,
        stamp_ns: u64,
        side: LinkSide,
        image: &GrayImage,
    ) -> Option<Self> {
        if image.side == 0 || image.side > IMAGE_SIDE || image.pixels.len() != image.side.pow(2) {
            return None;
        }
        let (side, follower_id) = match side {
            LinkSide::Leader => (0, 0),
            LinkSide::Follower { id } => (1, id),
        };
        let mut f = Self {
            side,
            follower_id,
            width: image.side as u32,
            tick,
            frame_id,
            stamp_ns,
            ..Self::default()
        };
        for (p, v) in f.pixels.iter_mut().zip(&image.pixels) {
            *p = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
        Some(f)
    }

    /// Checks version, side and width.
    pub fn validate(&self) -> Result<(), ImageFrameError> {
        if self.format_version != FORMAT_VERSION {
            return Err(ImageFrameError::Version {
                got: self.format_version,
            });
        }
        if self.side > 1 || self.follower_id as usize >= MAX_FOLLOWERS {
            return Err(ImageFrameError::Side {
                side: self.side,
                id: self.follower_id,
            });
        }
        if self.width == 0 || self.width as usize > IMAGE_SIDE {
            return Err(ImageFrameError::Width {
                tick: self.tick,
                width: self.width,
            });
        }
        Ok(())
    }

    /// Who had the image (of a validated frame).
    pub fn link_side(&self) -> LinkSide {
        match self.side {
            0 => LinkSide::Leader,
            _ => LinkSide::Follower {
                id: self.follower_id,
            },
        }
    }

    /// The image's pixels (of a validated frame), row-major.
    pub fn image(&self) -> &[u8] {
        let n = (self.width as usize).pow(2).min(IMAGE_PIXELS);
        &self.pixels[..n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_deliberate() {
        assert_eq!(core::mem::size_of::<ImageFrame>(), 40 + IMAGE_PIXELS);
    }

    #[test]
    fn an_image_round_trips_quantised_and_bad_frames_name_their_problem() {
        let mut img = GrayImage::filled(32, 0.5);
        img.pixels[0] = f32::NAN;
        img.pixels[1] = 2.0;
        let f = ImageFrame::from_gray(7, 3, 11, LinkSide::Follower { id: 5 }, &img).unwrap();
        assert!(f.validate().is_ok());
        assert_eq!(f.link_side(), LinkSide::Follower { id: 5 });
        assert_eq!(f.image().len(), 32 * 32);
        assert_eq!(&f.image()[..3], &[0, 255, 128]);
        assert!(
            ImageFrame::from_gray(0, 0, 0, LinkSide::Leader, &GrayImage::filled(65, 0.0)).is_none()
        );
        let wide = ImageFrame { width: 65, ..f };
        assert!(wide
            .validate()
            .unwrap_err()
            .to_string()
            .contains("65 pixels wide"));
        let old = ImageFrame {
            format_version: 4,
            ..f
        };
        assert!(matches!(
            old.validate(),
            Err(ImageFrameError::Version { got: 4 })
        ));
        let odd = ImageFrame { side: 2, ..f };
        assert!(matches!(odd.validate(), Err(ImageFrameError::Side { .. })));
    }
}
