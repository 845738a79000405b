//! Wire formats of the digital broadcast schemes (issue 18): `digital` (an image codec's
//! bitstream through CRC + 5G NR LDPC + QAM) and `digital-list` (the leader's obstacle list
//! through the same chain).
//!
//! Two layers, both fixed here because the leader writes and every follower reads them:
//! - [`DigitalFrame`]: the frame bytes on the bus. A 12-byte preamble naming the chain
//!   (bits per QAM symbol, code rate, budget) and the number of coded bits, then the
//!   rate-matched coded bits packed most significant bit first. These are the bits the
//!   leader's transmitter puts on the air; each follower maps them to QAM symbols, passes
//!   them through its own channel and decodes (`phy::FrameCodec`; this crate does not depend
//!   on the physical layer: `phy` names its chains as [`ChainId`]).
//! - The information bits inside the chain (bits as `u8` 0/1, as `phy` takes them), of
//!   exactly the chain's payload length: [`pack_bitstream`] (a 16-bit byte count, then the
//!   image codec's bytes, then zeros) or [`ObstacleList`] (a 5-bit count, then per obstacle
//!   9 + 9 bits of centre and 5 bits of radius, then zeros: six obstacles in 143 bits, inside
//!   the 154 information bits of 4-QAM 1/3 at the semantic scheme's 256 channel uses).

use crate::limits::MAX_OBSTACLES;

/// How the frame's channel budget is counted (`phy::Budget`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BudgetKind {
    /// A number of complex channel uses.
    ChannelUses = 0,
    /// A number of 4608-bit codewords.
    Codewords = 1,
}

/// The chain a digital frame was coded with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChainId {
    /// Bits per QAM symbol: 2 (4-QAM) or 4 (16-QAM).
    pub bits_per_symbol: u8,
    /// Code rate numerator and denominator (1/3 or 2/3).
    pub rate: (u8, u8),
    /// How the budget is counted.
    pub budget_kind: BudgetKind,
    /// Channel uses or codewords.
    pub budget: u16,
}

impl ChainId {
    /// The chain of `bits_per_symbol`, code rate `rate` (numerator, denominator) and
    /// `budget` of `budget_kind`, as the wire holds it (`phy::FrameCodec::chain_id` names a
    /// codec's: the leader writes it into each frame, each follower checks it against its
    /// own codec). Values beyond the fields saturate.
    pub fn new(
        bits_per_symbol: usize,
        rate: (usize, usize),
        budget_kind: BudgetKind,
        budget: usize,
    ) -> Self {
        let byte = |v: usize| v.min(u8::MAX as usize) as u8;
        Self {
            bits_per_symbol: byte(bits_per_symbol),
            rate: (byte(rate.0), byte(rate.1)),
            budget_kind,
            budget: budget.min(u16::MAX as usize) as u16,
        }
    }
}

/// Bytes before the coded bits.
pub const DIGITAL_PREAMBLE_BYTES: usize = 12;

/// A digital frame: the chain and its rate-matched coded bits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DigitalFrame {
    /// The chain.
    pub chain: ChainId,
    /// Coded bits, each 0 or 1.
    pub coded: Vec<u8>,
}

/// Why digital bytes or bits cannot be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DigitalWireError {
    /// Shorter than its preamble or than the bits the preamble announces.
    #[error("digital frame of {got} bytes is too short (need {need})")]
    TooShort { got: usize, need: usize },
    /// Bytes beyond the bits the preamble announces.
    #[error("digital frame of {got} bytes is too long (its preamble announces {need})")]
    TooLong { got: usize, need: usize },
    /// A preamble field outside what the format allows.
    #[error("digital frame preamble: {0}")]
    Preamble(String),
    /// The information bits do not hold what their header announces.
    #[error("digital payload: {0}")]
    Payload(String),
}

impl crate::rejections::RejectionKind for DigitalWireError {
    fn kind(&self) -> &'static str {
        match self {
            Self::TooShort { .. } => "digital too short",
            Self::TooLong { .. } => "digital too long",
            Self::Preamble(_) => "digital preamble",
            Self::Payload(_) => "digital payload",
        }
    }
}

impl DigitalFrame {
    /// The wire bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let c = &self.chain;
        let mut out = vec![c.bits_per_symbol, c.rate.0, c.rate.1, c.budget_kind as u8];
        out.extend_from_slice(&c.budget.to_le_bytes());
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&(self.coded.len() as u32).to_le_bytes());
        let bits: Vec<bool> = self.coded.iter().map(|b| *b != 0).collect();
        out.extend(crate::broadcast::pack_bits(&bits));
        out
    }

    /// Parses wire bytes; the preamble's fields are checked against the format, not
    /// against any receiver's chain (the receiver does that).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, DigitalWireError> {
        if bytes.len() < DIGITAL_PREAMBLE_BYTES {
            return Err(DigitalWireError::TooShort {
                got: bytes.len(),
                need: DIGITAL_PREAMBLE_BYTES,
            });
        }
        let bits_per_symbol = bytes[0];
        if ![2, 4].contains(&bits_per_symbol) {
            return Err(DigitalWireError::Preamble(format!(
                "{bits_per_symbol} bits per symbol (4-QAM has 2, 16-QAM 4)"
            )));
        }
        let rate = (bytes[1], bytes[2]);
        if rate.0 == 0 || rate.0 >= rate.1 {
            return Err(DigitalWireError::Preamble(format!(
                "code rate {}/{} is not in (0, 1)",
                rate.0, rate.1
            )));
        }
        let budget_kind = match bytes[3] {
            0 => BudgetKind::ChannelUses,
            1 => BudgetKind::Codewords,
            k => {
                return Err(DigitalWireError::Preamble(format!(
                    "budget kind {k} (0: channel uses, 1: codewords)"
                )))
            }
        };
        let budget = u16::from_le_bytes([bytes[4], bytes[5]]);
        let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
        let need = DIGITAL_PREAMBLE_BYTES + n.div_ceil(8);
        if bytes.len() > need {
            return Err(DigitalWireError::TooLong {
                got: bytes.len(),
                need,
            });
        }
        let coded = crate::broadcast::unpack_bits(&bytes[DIGITAL_PREAMBLE_BYTES..], n)
            .ok_or(DigitalWireError::TooShort {
                got: bytes.len(),
                need,
            })?
            .into_iter()
            .map(u8::from)
            .collect();
        Ok(Self {
            chain: ChainId {
                bits_per_symbol,
                rate,
                budget_kind,
                budget,
            },
            coded,
        })
    }
}

fn push_bits(out: &mut Vec<u8>, value: u32, width: usize) {
    out.extend((0..width).rev().map(|b| (value >> b & 1) as u8));
}

fn read_bits(bits: &[u8], at: usize, width: usize) -> u32 {
    bits[at..at + width]
        .iter()
        .fold(0u32, |acc, b| acc << 1 | u32::from(*b & 1))
}

/// Bits of the byte count in front of an image bitstream.
pub const BITSTREAM_LENGTH_BITS: usize = 16;

/// The most bitstream bytes `payload_bits` information bits hold.
pub fn bitstream_capacity(payload_bits: usize) -> usize {
    payload_bits.saturating_sub(BITSTREAM_LENGTH_BITS) / 8
}

/// `bytes` as exactly `payload_bits` information bits: the count, the bytes, zeros.
pub fn pack_bitstream(bytes: &[u8], payload_bits: usize) -> Result<Vec<u8>, DigitalWireError> {
    if bytes.len() > bitstream_capacity(payload_bits) || bytes.len() > u16::MAX as usize {
        return Err(DigitalWireError::Payload(format!(
            "{} bytes do not fit {payload_bits} information bits (at most {})",
            bytes.len(),
            bitstream_capacity(payload_bits)
        )));
    }
    let mut out = Vec::with_capacity(payload_bits);
    push_bits(&mut out, bytes.len() as u32, BITSTREAM_LENGTH_BITS);
    for &b in bytes {
        push_bits(&mut out, u32::from(b), 8);
    }
    out.resize(payload_bits, 0);
    Ok(out)
}

/// The bitstream [`pack_bitstream`] wrote.
pub fn unpack_bitstream(bits: &[u8]) -> Result<Vec<u8>, DigitalWireError> {
    if bits.len() < BITSTREAM_LENGTH_BITS {
        return Err(DigitalWireError::Payload(format!(
            "{} information bits cannot hold the {BITSTREAM_LENGTH_BITS}-bit length",
            bits.len()
        )));
    }
    let n = read_bits(bits, 0, BITSTREAM_LENGTH_BITS) as usize;
    if n > bitstream_capacity(bits.len()) {
        return Err(DigitalWireError::Payload(format!(
            "length {n} bytes exceeds the {} that {} bits hold",
            bitstream_capacity(bits.len()),
            bits.len()
        )));
    }
    Ok((0..n)
        .map(|i| read_bits(bits, BITSTREAM_LENGTH_BITS + 8 * i, 8) as u8)
        .collect())
}

/// Bits of the obstacle count.
pub const LIST_COUNT_BITS: usize = 5;
/// Bits of each centre coordinate: [0, side) pixels in 512 steps (0.125 px, 1.6 cm at the
/// default 0.125 m per pixel; the error is at most half of that).
pub const LIST_COORDINATE_BITS: usize = 9;
/// Bits of each radius: [0, [`LIST_MAX_RADIUS_PX`]) pixels in 32 steps (0.25 px).
pub const LIST_RADIUS_BITS: usize = 5;
/// Largest radius a list entry holds, pixels.
pub const LIST_MAX_RADIUS_PX: f64 = 8.0;
/// Bits per list entry.
pub const LIST_ENTRY_BITS: usize = 2 * LIST_COORDINATE_BITS + LIST_RADIUS_BITS;

/// One obstacle of a list, in the leader's image coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ListedObstacle {
    /// Centre (column, row) in pixels, in [0, side).
    pub center_px: [f64; 2],
    /// Radius in pixels.
    pub radius_px: f64,
}

/// The leader's obstacle list: what `digital-list` sends instead of an image.
#[derive(Debug, Clone, PartialEq)]
pub struct ObstacleList {
    /// The obstacles (at most [`MAX_OBSTACLES`]).
    pub obstacles: Vec<ListedObstacle>,
}

fn quantise_unit(v: f64, bits: usize) -> u32 {
    let steps = (1u32 << bits) as f64;
    (v.clamp(0.0, 1.0) * steps).floor().min(steps - 1.0) as u32
}

fn dequantise_unit(q: u32, bits: usize) -> f64 {
    (q as f64 + 0.5) / (1u32 << bits) as f64
}

impl ObstacleList {
    /// Entries `payload_bits` information bits hold.
    pub fn capacity(payload_bits: usize) -> usize {
        (payload_bits.saturating_sub(LIST_COUNT_BITS) / LIST_ENTRY_BITS).min(MAX_OBSTACLES)
    }

    /// Exactly `payload_bits` bits for an image of `side` pixels: the first
    /// [`Self::capacity`] obstacles (the caller orders them and counts what is left out).
    pub fn to_bits(&self, side: usize, payload_bits: usize) -> Vec<u8> {
        let n = self.obstacles.len().min(Self::capacity(payload_bits));
        let mut out = Vec::with_capacity(payload_bits);
        push_bits(&mut out, n as u32, LIST_COUNT_BITS);
        for o in &self.obstacles[..n] {
            for c in o.center_px {
                push_bits(
                    &mut out,
                    quantise_unit(c / side as f64, LIST_COORDINATE_BITS),
                    LIST_COORDINATE_BITS,
                );
            }
            push_bits(
                &mut out,
                quantise_unit(o.radius_px / LIST_MAX_RADIUS_PX, LIST_RADIUS_BITS),
                LIST_RADIUS_BITS,
            );
        }
        out.resize(payload_bits.max(out.len()), 0);
        out
    }

    /// The list [`Self::to_bits`] wrote (centres and radii at their quantisation cells'
    /// middles).
    pub fn from_bits(bits: &[u8], side: usize) -> Result<Self, DigitalWireError> {
        if bits.len() < LIST_COUNT_BITS {
            return Err(DigitalWireError::Payload(format!(
                "{} information bits cannot hold the list's count",
                bits.len()
            )));
        }
        let n = read_bits(bits, 0, LIST_COUNT_BITS) as usize;
        if n > Self::capacity(bits.len()) {
            return Err(DigitalWireError::Payload(format!(
                "list of {n} obstacles: {} bits hold at most {} (limit {MAX_OBSTACLES})",
                bits.len(),
                Self::capacity(bits.len())
            )));
        }
        let obstacles = (0..n)
            .map(|i| {
                let at = LIST_COUNT_BITS + i * LIST_ENTRY_BITS;
                let coord = |k: usize| {
                    let q = read_bits(bits, at + k * LIST_COORDINATE_BITS, LIST_COORDINATE_BITS);
                    dequantise_unit(q, LIST_COORDINATE_BITS) * side as f64
                };
                let r = read_bits(bits, at + 2 * LIST_COORDINATE_BITS, LIST_RADIUS_BITS);
                ListedObstacle {
                    center_px: [coord(0), coord(1)],
                    radius_px: dequantise_unit(r, LIST_RADIUS_BITS) * LIST_MAX_RADIUS_PX,
                }
            })
            .collect();
        Ok(Self { obstacles })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn chain() -> ChainId {
        ChainId {
            bits_per_symbol: 4,
            rate: (2, 3),
            budget_kind: BudgetKind::ChannelUses,
            budget: 256,
        }
    }

    #[test]
    fn frame_round_trips_and_refuses_bad_preambles() {
        let f = DigitalFrame {
            chain: chain(),
            coded: (0..1024).map(|i| (i * 7 % 3 == 0) as u8).collect(),
        };
        let bytes = f.to_bytes();
        assert_eq!(bytes.len(), DIGITAL_PREAMBLE_BYTES + 128);
        assert_eq!(DigitalFrame::from_bytes(&bytes).unwrap(), f);
        let mut long = bytes.clone();
        long.push(0);
        assert!(matches!(
            DigitalFrame::from_bytes(&long),
            Err(DigitalWireError::TooLong { .. })
        ));
        assert!(matches!(
            DigitalFrame::from_bytes(&bytes[..100]),
            Err(DigitalWireError::TooShort { .. })
        ));
        for (at, v) in [(0, 3u8), (1, 0), (1, 3), (3, 2)] {
            let mut bad = bytes.clone();
            bad[at] = v;
            assert!(
                matches!(
                    DigitalFrame::from_bytes(&bad),
                    Err(DigitalWireError::Preamble(_))
                ),
                "byte {at} = {v}"
            );
        }
    }

    #[test]
    fn bitstream_round_trips_within_its_capacity_only() {
        let data: Vec<u8> = (0..40).map(|i| (i * 37 % 251) as u8).collect();
        let bits = pack_bitstream(&data, 341).unwrap();
        assert_eq!(bits.len(), 341);
        assert_eq!(unpack_bitstream(&bits).unwrap(), data);
        assert_eq!(bitstream_capacity(341), 40);
        assert!(pack_bitstream(&[0; 41], 341).is_err());
        // A corrupted length that points past the payload is an error, not a panic.
        let mut bad = bits.clone();
        bad[0] = 1;
        assert!(unpack_bitstream(&bad).is_err());
    }

    #[test]
    fn list_quantisation_error_is_within_half_a_step() {
        let list = ObstacleList {
            obstacles: vec![
                ListedObstacle {
                    center_px: [12.3, 40.9],
                    radius_px: 2.0,
                },
                ListedObstacle {
                    center_px: [0.0, 63.99],
                    radius_px: 7.99,
                },
            ],
        };
        let bits = list.to_bits(64, 170);
        assert_eq!(bits.len(), 170);
        let back = ObstacleList::from_bits(&bits, 64).unwrap();
        assert_eq!(back.obstacles.len(), 2);
        for (a, b) in list.obstacles.iter().zip(&back.obstacles) {
            for k in 0..2 {
                assert!((a.center_px[k] - b.center_px[k]).abs() <= 64.0 / 1024.0 + 1e-9);
            }
            assert!((a.radius_px - b.radius_px).abs() <= 8.0 / 64.0 + 1e-9);
        }
        // The scenarios' six obstacles fit 4-QAM 1/3 at 256 channel uses (154 bits).
        assert_eq!(ObstacleList::capacity(154), 6);
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_and_bits_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..300),
            bits in proptest::collection::vec(0u8..2, 0..700),
        ) {
            let _ = DigitalFrame::from_bytes(&bytes);
            let _ = unpack_bitstream(&bits);
            let _ = ObstacleList::from_bits(&bits, 64);
        }
    }
}
