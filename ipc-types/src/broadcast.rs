//! The leader's broadcast: a byte slice (the encoded frame) behind this header.
//!
//! The bytes are the scheme's channel input in compact digital form; each follower maps
//! them to channel symbols, passes them through its own channel and decodes. Wire formats:
//! - [`SchemeId::Raw`]: the binarised semantic image, `side * side` bits row-major, most
//!   significant bit first, 1 = obstacle pixel ([`pack_bits`] / [`unpack_bits`]); each bit is
//!   one BPSK symbol (1 -> -1, 0 -> +1).

use crate::limits::{FORMAT_VERSION, MAX_BROADCAST_BYTES};
use iceoryx2::prelude::ZeroCopySend;

/// Which encoder produced a frame; the follower picks the matching decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum SchemeId {
    /// The binarised semantic image, 1 bit per pixel, sent as BPSK symbols.
    Raw = 1,
}

impl SchemeId {
    /// Every scheme this build knows.
    pub const ALL: &'static [SchemeId] = &[SchemeId::Raw];

    /// Parses the wire value.
    pub fn from_wire(v: u32) -> Option<Self> {
        Self::ALL.iter().copied().find(|s| *s as u32 == v)
    }

    /// The name used in configs, CLIs and logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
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
            assert_eq!(SchemeId::from_name(s.name()), Some(s));
        }
    }
}
