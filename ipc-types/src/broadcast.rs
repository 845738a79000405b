//! The leader's broadcast: a byte slice (the encoded frame) behind this header.
//!
//! The bytes are the scheme's channel input in compact digital form; each follower maps
//! them to channel symbols, passes them through its own channel and decodes. Wire formats:
//! - [`SchemeId::Raw`]: the binarised semantic image, `side * side` bits row-major, most
//!   significant bit first, 1 = obstacle pixel ([`pack_bits`] / [`unpack_bits`]); each bit is
//!   one BPSK symbol (1 -> -1, 0 -> +1).
//! - [`SchemeId::Semantic`]: the semantic encoder's quantised latent ([`SemanticFrame`]): a
//!   4-byte preamble (bits per value, reserved, value count as u16 little-endian), then the
//!   level indices, `bits` each, most significant bit first. The receiver maps index `i` to
//!   the amplitude [`level`]`(i, bits)` in [-1, 1], power-normalises the vector (pairs of
//!   values are the real and imaginary parts of one complex channel symbol) and sends it
//!   through its channel.
//! - [`SchemeId::Digital`] and [`SchemeId::DigitalList`]: [`crate::digital::DigitalFrame`],
//!   the coded bits of the digital chain.

use crate::limits::{FORMAT_VERSION, MAX_BROADCAST_BYTES};
use iceoryx2::prelude::ZeroCopySend;

/// Which encoder produced a frame; the follower picks the matching decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum SchemeId {
    /// The binarised semantic image, 1 bit per pixel, sent as BPSK symbols.
    Raw = 1,
    /// The PPO-trained semantic encoder's latent, quantised to B bits per value.
    Semantic = 2,
    /// The conventional baseline: the semantic image through an image codec, CRC, 5G NR
    /// LDPC and QAM ([`crate::digital::DigitalFrame`] holding a bitstream).
    Digital = 3,
    /// The leader's obstacle list through the same chain ([`crate::digital::DigitalFrame`]
    /// holding an [`crate::digital::ObstacleList`]).
    DigitalList = 4,
}

impl SchemeId {
    /// Every scheme this build knows.
    pub const ALL: &'static [SchemeId] = &[
        SchemeId::Raw,
        SchemeId::Semantic,
        SchemeId::Digital,
        SchemeId::DigitalList,
    ];

    /// Parses the wire value.
    pub fn from_wire(v: u32) -> Option<Self> {
        Self::ALL.iter().copied().find(|s| *s as u32 == v)
    }

    /// The name used in configs, CLIs and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Semantic => "semantic",
            Self::Digital => "digital",
            Self::DigitalList => "digital-list",
        }
    }

    /// Parses a config/CLI name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|id| id.name() == s)
    }
}

/// User header of every broadcast sample.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("sbc::BroadcastHeader")]
pub struct BroadcastHeader {
    /// [`FORMAT_VERSION`] of the sender.
    pub format_version: u32,
    /// [`SchemeId`] as its wire value.
    pub scheme_id: u32,
    /// World tick of the ground truth the frame was rendered from.
    pub tick: u64,
    /// Leader's frame counter, strictly increasing within a leader's life.
    pub frame_id: u64,
    /// Sender's wall clock (ns since the Unix epoch).
    pub stamp_ns: u64,
    /// Payload bytes that follow (must equal the slice length).
    pub len: u32,
    /// Padding kept explicit.
    pub reserved: u32,
}

/// Why a received frame cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The sender speaks another wire format.
    #[error("broadcast frame has format version {got}, this build speaks {FORMAT_VERSION}")]
    Version { got: u32 },
    /// No decoder knows this scheme.
    #[error("broadcast frame uses unknown scheme id {0}")]
    UnknownScheme(u32),
    /// Header length and slice length disagree, or exceed the limit.
    #[error("broadcast frame header says {header} bytes but carries {actual} (limit {MAX_BROADCAST_BYTES})")]
    Length { header: u32, actual: usize },
}

impl crate::rejections::RejectionKind for FrameError {
    fn kind(&self) -> &'static str {
        match self {
            Self::Version { .. } => "version",
            Self::UnknownScheme(_) => "unknown scheme",
            Self::Length { .. } => "length",
        }
    }
}

impl BroadcastHeader {
    /// Checks a received header against its payload; returns the scheme.
    pub fn validate(&self, payload_len: usize) -> Result<SchemeId, FrameError> {
        if self.format_version != FORMAT_VERSION {
            return Err(FrameError::Version {
                got: self.format_version,
            });
        }
        if self.len as usize != payload_len || payload_len > MAX_BROADCAST_BYTES {
            return Err(FrameError::Length {
                header: self.len,
                actual: payload_len,
            });
        }
        SchemeId::from_wire(self.scheme_id).ok_or(FrameError::UnknownScheme(self.scheme_id))
    }
}

/// Packs bits (true = 1) row-major, most significant bit first; the last byte is zero-padded.
pub fn pack_bits(bits: &[bool]) -> Vec<u8> {
    let mut out = vec![0u8; bits.len().div_ceil(8)];
    for (i, &b) in bits.iter().enumerate() {
        if b {
            out[i / 8] |= 0x80 >> (i % 8);
        }
    }
    out
}

/// Unpacks `n` bits written by [`pack_bits`]; `None` when `bytes` is too short.
pub fn unpack_bits(bytes: &[u8], n: usize) -> Option<Vec<bool>> {
    if bytes.len() * 8 < n {
        return None;
    }
    Some(
        (0..n)
            .map(|i| bytes[i / 8] & (0x80 >> (i % 8)) != 0)
            .collect(),
    )
}

/// Most bits per quantised value the semantic wire format carries.
pub const MAX_LEVEL_BITS: u8 = 16;

/// The amplitude of level `index` of a `bits`-bit uniform quantiser over [-1, 1]: the
/// 2^bits levels are evenly spaced and include both ends.
pub fn level(index: u16, bits: u8) -> f32 {
    let top = ((1u32 << bits) - 1) as f32;
    index as f32 / top * 2.0 - 1.0
}

/// The index of the level nearest to `v` (values outside [-1, 1] saturate; NaN maps to the
/// middle so one bad value cannot poison a frame).
pub fn quantise(v: f32, bits: u8) -> u16 {
    let top = ((1u32 << bits) - 1) as f32;
    let v = if v.is_nan() { 0.0 } else { v.clamp(-1.0, 1.0) };
    ((v + 1.0) * 0.5 * top).round() as u16
}

/// A semantic frame: level indices of `bits` bits each.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SemanticFrame {
    /// Bits per value (1..=[`MAX_LEVEL_BITS`]).
    pub bits: u8,
    /// Level indices, each below 2^bits.
    pub indices: Vec<u16>,
}

/// Why a semantic payload cannot be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SemanticFrameError {
    /// Shorter than the preamble or than the values it announces.
    #[error("semantic frame of {got} bytes is too short (need {need})")]
    TooShort { got: usize, need: usize },
    /// The preamble's bits per value is outside 1..=16.
    #[error("semantic frame says {0} bits per value (allowed 1..={MAX_LEVEL_BITS})")]
    Bits(u8),
    /// Bytes beyond the values the preamble announces.
    #[error("semantic frame of {got} bytes is too long (its preamble announces {need})")]
    TooLong { got: usize, need: usize },
}

impl crate::rejections::RejectionKind for SemanticFrameError {
    fn kind(&self) -> &'static str {
        match self {
            Self::TooShort { .. } => "semantic too short",
            Self::Bits(_) => "semantic bits",
            Self::TooLong { .. } => "semantic too long",
        }
    }
}

impl SemanticFrame {
    /// Quantises `values` (the encoder's latent, nominally in [-1, 1]) to `bits` bits.
    pub fn from_values(values: &[f32], bits: u8) -> Self {
        Self {
            bits,
            indices: values.iter().map(|v| quantise(*v, bits)).collect(),
        }
    }

    /// The wire bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let n = self.indices.len();
        let mut bits = Vec::with_capacity(n * self.bits as usize);
        for &i in &self.indices {
            for b in (0..self.bits).rev() {
                bits.push(i >> b & 1 == 1);
            }
        }
        let mut out = vec![self.bits, 0];
        out.extend_from_slice(&(n as u16).to_le_bytes());
        out.extend(pack_bits(&bits));
        out
    }

    /// Parses wire bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, SemanticFrameError> {
        if bytes.len() < 4 {
            return Err(SemanticFrameError::TooShort {
                got: bytes.len(),
                need: 4,
            });
        }
        let bits = bytes[0];
        if bits == 0 || bits > MAX_LEVEL_BITS {
            return Err(SemanticFrameError::Bits(bits));
        }
        let n = u16::from_le_bytes([bytes[2], bytes[3]]) as usize;
        let need_bits = n * bits as usize;
        let need = 4 + need_bits.div_ceil(8);
        // Trailing bytes mean the sender and this reader disagree on the layout.
        if bytes.len() > need {
            return Err(SemanticFrameError::TooLong {
                got: bytes.len(),
                need,
            });
        }
        let flat = unpack_bits(&bytes[4..], need_bits).ok_or(SemanticFrameError::TooShort {
            got: bytes.len(),
            need,
        })?;
        let indices = flat
            .chunks(bits as usize)
            .map(|c| c.iter().fold(0u16, |acc, b| acc << 1 | *b as u16))
            .collect();
        Ok(Self { bits, indices })
    }

    /// The amplitudes of the levels.
    pub fn values(&self) -> Vec<f32> {
        self.indices.iter().map(|i| level(*i, self.bits)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_deliberate() {
        assert_eq!(core::mem::size_of::<BroadcastHeader>(), 40);
    }

    #[test]
    fn validate_checks_version_length_scheme() {
        let h = BroadcastHeader {
            format_version: FORMAT_VERSION,
            scheme_id: SchemeId::Raw as u32,
            len: 512,
            ..Default::default()
        };
        assert_eq!(h.validate(512), Ok(SchemeId::Raw));
        assert!(matches!(h.validate(511), Err(FrameError::Length { .. })));
        let bad = BroadcastHeader { scheme_id: 77, ..h };
        assert_eq!(bad.validate(512), Err(FrameError::UnknownScheme(77)));
        let bits: Vec<bool> = (0..13).map(|i| i % 3 == 0).collect();
        let packed = pack_bits(&bits);
        assert_eq!(packed, vec![0b1001_0010, 0b0100_1000]);
        assert_eq!(unpack_bits(&packed, 13).unwrap(), bits);
        assert!(unpack_bits(&packed, 17).is_none());
        for &s in SchemeId::ALL {
            assert_eq!(SchemeId::from_wire(s as u32), Some(s));
            assert_eq!(SchemeId::from_name(s.name()), Some(s));
        }
    }

    #[test]
    fn semantic_frames_round_trip_and_levels_span_the_range() {
        assert_eq!(level(0, 3), -1.0);
        assert_eq!(level(7, 3), 1.0);
        assert_eq!(quantise(0.0, 1), 1);
        assert_eq!(quantise(-2.0, 8), 0);
        assert_eq!(quantise(f32::NAN, 8), 128);
        for bits in [1u8, 3, 8, 12] {
            let top = (1u32 << bits) - 1;
            for i in 0..=top.min(300) {
                assert_eq!(quantise(level(i as u16, bits), bits), i as u16);
            }
            // Quantisation error is at most half a step.
            let step = 2.0 / top as f32;
            for k in 0..200 {
                let v = -1.0 + k as f32 / 100.0;
                let q = level(quantise(v, bits), bits);
                assert!(
                    (q - v).abs() <= step / 2.0 + 1e-6,
                    "{bits} bits, {v} -> {q}"
                );
            }
        }
        let values: Vec<f32> = (0..37).map(|k| (k as f32 * 0.37).sin()).collect();
        let f = SemanticFrame::from_values(&values, 5);
        let bytes = f.to_bytes();
        assert_eq!(bytes.len(), 4 + (37 * 5usize).div_ceil(8));
        assert_eq!(SemanticFrame::from_bytes(&bytes).unwrap(), f);
        assert!(matches!(
            SemanticFrame::from_bytes(&bytes[..bytes.len() - 1]),
            Err(SemanticFrameError::TooShort { .. })
        ));
        let mut bad = bytes.clone();
        bad[0] = 17;
        assert_eq!(
            SemanticFrame::from_bytes(&bad),
            Err(SemanticFrameError::Bits(17))
        );
        assert!(SemanticFrame::from_bytes(&[8]).is_err());
        let mut long = bytes.clone();
        long.push(0);
        assert_eq!(
            SemanticFrame::from_bytes(&long),
            Err(SemanticFrameError::TooLong {
                got: bytes.len() + 1,
                need: bytes.len()
            })
        );
    }
}
