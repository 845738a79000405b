//! BPG's container (issue 34) for the `digital` scheme's grey picture: the bytes the leader's
//! BPG source coder puts on the link and every follower reads, written from libbpg's
//! specification (`doc/bpg_spec.txt`, version 0.9.5).
//!
//! A BPG file is a small header (magic, pixel format, size, data length), then a compact
//! `hevc_header` that stands in for the HEVC VPS and SPS (the few SPS fields an intra picture
//! needs; the decoder rebuilds both parameter sets from it and the spec's fixed assumptions),
//! then the remaining HEVC NAL units (PPS, slices) as an Annex B byte stream without its first
//! start code.
//!
//! What this module reads: grey (pixel format 0), no alpha, colour space 0, 8 to 14 bits,
//! extensions skipped, the animation flag accepted (its first picture is the picture). What it
//! refuses, by name ([`BpgError`]): a wrong magic, other pixel formats or an alpha plane, a
//! non-shortest `ue7`, a zero size, lengths that run past the bytes or leave bytes over, and
//! an `hevc_header` that does not fill its length with zero padding. The leader writes exactly
//! one picture; every field it writes reads back ([`BpgPicture::to_bytes`] / [`parse`]).
//!
//! [`bits`] holds the bit-level tools both ends need for HEVC headers: MSB-first bits,
//! Exp-Golomb codes, and the emulation prevention of NAL unit payloads.

/// The first four bytes of every BPG file.
pub const BPG_MAGIC: [u8; 4] = [0x42, 0x50, 0x47, 0xfb];

/// The largest `bit_depth_minus_8` the specification allows.
pub const MAX_BIT_DEPTH_MINUS_8: u8 = 6;

/// Why BPG bytes do not read as one grey picture.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BpgError {
    /// The bytes end inside a field.
    #[error("BPG truncated: the bytes end inside {0}")]
    Truncated(&'static str),
    /// Not a BPG file.
    #[error("not a BPG file: magic {0:02x?}")]
    Magic([u8; 4]),
    /// A field holds a value this reader does not take.
    #[error("BPG {field} = {value}: {why}")]
    Unsupported {
        /// The field.
        field: &'static str,
        /// Its value.
        value: u64,
        /// Why it is refused.
        why: &'static str,
    },
    /// A `ue7` field written longer than needed (the spec accepts only the shortest).
    #[error("BPG {0}: ue7 not in its shortest form")]
    NotShortest(&'static str),
    /// A length that does not match the bytes.
    #[error("BPG {field} says {said} bytes, {left} are left")]
    Length {
        /// The length field.
        field: &'static str,
        /// What it says.
        said: usize,
        /// Bytes after it.
        left: usize,
    },
    /// The picture data is empty.
    #[error("BPG picture with no HEVC data")]
    NoData,
}

/// The PCM fields of the SPS, when PCM is enabled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PcmFields {
    /// `pcm_sample_bit_depth_luma_minus1`, 4 bits.
    pub bit_depth_luma_minus1: u8,
    /// `pcm_sample_bit_depth_chroma_minus1`, 4 bits.
    pub bit_depth_chroma_minus1: u8,
    /// `log2_min_pcm_luma_coding_block_size_minus3`.
    pub log2_min_size_minus3: u32,
    /// `log2_diff_max_min_pcm_luma_coding_block_size`.
    pub log2_diff_max_min_size: u32,
    /// `pcm_loop_filter_disabled_flag`.
    pub loop_filter_disabled: bool,
}

/// The compact `hevc_header`: the SPS fields a BPG decoder cannot assume (spec 3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HevcHeader {
    /// `log2_min_luma_coding_block_size_minus3`.
    pub log2_min_cb_minus3: u32,
    /// `log2_diff_max_min_luma_coding_block_size`.
    pub log2_diff_max_min_cb: u32,
    /// `log2_min_luma_transform_block_size_minus2`.
    pub log2_min_tb_minus2: u32,
    /// `log2_diff_max_min_luma_transform_block_size`.
    pub log2_diff_max_min_tb: u32,
    /// `max_transform_hierarchy_depth_intra` (the inter depth is assumed equal).
    pub max_transform_hierarchy_depth_intra: u32,
    /// `sample_adaptive_offset_enabled_flag`.
    pub sao: bool,
    /// The PCM fields, `None` when `pcm_enabled_flag` is 0.
    pub pcm: Option<PcmFields>,
    /// `strong_intra_smoothing_enabled_flag`.
    pub strong_intra_smoothing: bool,
    /// `sps_extension_present_flag`.
    pub sps_extension: bool,
    /// The nine range-extension flags (`transform_skip_rotation_enabled_flag` first, in the
    /// most significant of the 9 bits), `None` when `sps_range_extension_flag` is 0.
    pub range_extension: Option<u16>,
}

impl HevcHeader {
    /// HEVC's full block range for an intra picture: coding blocks 8 to 64, transforms 4 to
    /// 32, transform depth 3, SAO on, no PCM, no SPS extension (what x265's slower presets
    /// write).
    pub const FULL_RANGE_INTRA: HevcHeader = HevcHeader {
        log2_min_cb_minus3: 0,
        log2_diff_max_min_cb: 3,
        log2_min_tb_minus2: 0,
        log2_diff_max_min_tb: 3,
        max_transform_hierarchy_depth_intra: 3,
        sao: true,
        pcm: None,
        strong_intra_smoothing: true,
        sps_extension: false,
        range_extension: None,
    };

    /// The luma coding block size the picture is padded to.
    pub fn min_cb_size(&self) -> u32 {
        1 << (self.log2_min_cb_minus3 + 3).min(16)
    }

    fn write(&self, w: &mut bits::BitWriter) {
        w.ue(self.log2_min_cb_minus3);
        w.ue(self.log2_diff_max_min_cb);
        w.ue(self.log2_min_tb_minus2);
        w.ue(self.log2_diff_max_min_tb);
        w.ue(self.max_transform_hierarchy_depth_intra);
        w.flag(self.sao);
        self.write_pcm(w);
        w.flag(self.strong_intra_smoothing);
        self.write_sps_extension(w);
    }

    /// `pcm_enabled_flag` and, when set, the PCM fields: the same syntax in the SPS and in
    /// this header.
    pub fn write_pcm(&self, w: &mut bits::BitWriter) {
        w.flag(self.pcm.is_some());
        if let Some(p) = self.pcm {
            w.put(p.bit_depth_luma_minus1 as u32, 4);
            w.put(p.bit_depth_chroma_minus1 as u32, 4);
            w.ue(p.log2_min_size_minus3);
            w.ue(p.log2_diff_max_min_size);
            w.flag(p.loop_filter_disabled);
        }
    }

    /// `sps_extension_present_flag`, then the range-extension flag, seven zero bits (the
    /// SPS's multilayer, 3D, SCC and 4 reserved bits) and the nine range-extension flags:
    /// the same syntax in the SPS and in this header.
    pub fn write_sps_extension(&self, w: &mut bits::BitWriter) {
        w.flag(self.sps_extension);
        if self.sps_extension {
            w.flag(self.range_extension.is_some());
            w.put(0, 7);
            if let Some(flags) = self.range_extension {
                w.put(flags as u32 & 0x1ff, 9);
            }
        }
    }

    /// Reads what [`Self::write_pcm`] writes.
    pub fn read_pcm(r: &mut bits::BitReader) -> Result<Option<PcmFields>, bits::OutOfBits> {
        if !r.flag()? {
            return Ok(None);
        }
        Ok(Some(PcmFields {
            bit_depth_luma_minus1: r.get(4)? as u8,
            bit_depth_chroma_minus1: r.get(4)? as u8,
            log2_min_size_minus3: r.ue()?,
            log2_diff_max_min_size: r.ue()?,
            loop_filter_disabled: r.flag()?,
        }))
    }

    /// Reads what [`Self::write_sps_extension`] writes: (`sps_extension`,
    /// `range_extension`, the seven bits after the range flag, which must be zero).
    pub fn read_sps_extension(
        r: &mut bits::BitReader,
    ) -> Result<(bool, Option<u16>, u32), bits::OutOfBits> {
        if !r.flag()? {
            return Ok((false, None, 0));
        }
        let range = r.flag()?;
        let seven = r.get(7)?;
        let flags = if range { Some(r.get(9)? as u16) } else { None };
        Ok((true, flags, seven))
    }

    fn read(r: &mut bits::BitReader) -> Result<Self, BpgError> {
        let t = |_| BpgError::Truncated("hevc_header");
        let log2_min_cb_minus3 = r.ue().map_err(t)?;
        let log2_diff_max_min_cb = r.ue().map_err(t)?;
        let log2_min_tb_minus2 = r.ue().map_err(t)?;
        let log2_diff_max_min_tb = r.ue().map_err(t)?;
        let max_transform_hierarchy_depth_intra = r.ue().map_err(t)?;
        // HEVC's own bounds (CTBs up to 64, transforms up to 32): anything larger is not a
        // picture a decoder can be asked to make.
        if log2_min_cb_minus3 + log2_diff_max_min_cb > 3 {
            return Err(BpgError::Unsupported {
                field: "log2 coding block size",
                value: (log2_min_cb_minus3 + log2_diff_max_min_cb + 3) as u64,
                why: "HEVC coding tree blocks are at most 64 (log2 6)",
            });
        }
        if log2_min_tb_minus2 + log2_diff_max_min_tb > 3 {
            return Err(BpgError::Unsupported {
                field: "log2 transform block size",
                value: (log2_min_tb_minus2 + log2_diff_max_min_tb + 2) as u64,
                why: "HEVC transforms are at most 32 (log2 5)",
            });
        }
        if max_transform_hierarchy_depth_intra > 4 {
            return Err(BpgError::Unsupported {
                field: "max_transform_hierarchy_depth_intra",
                value: max_transform_hierarchy_depth_intra as u64,
                why: "HEVC allows at most 4",
            });
        }
        let sao = r.flag().map_err(t)?;
        let pcm = Self::read_pcm(r).map_err(t)?;
        let strong_intra_smoothing = r.flag().map_err(t)?;
        let (sps_extension, range_extension, seven) = Self::read_sps_extension(r).map_err(t)?;
        if seven != 0 {
            return Err(BpgError::Unsupported {
                field: "sps_extension_7bits",
                value: seven as u64,
                why: "only the range extension is defined",
            });
        }
        Ok(Self {
            log2_min_cb_minus3,
            log2_diff_max_min_cb,
            log2_min_tb_minus2,
            log2_diff_max_min_tb,
            max_transform_hierarchy_depth_intra,
            sao,
            pcm,
            strong_intra_smoothing,
            sps_extension,
            range_extension,
        })
    }
}

/// One grey BPG picture: its header fields and its HEVC data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BpgPicture<'a> {
    /// Picture width in pixels, not 0.
    pub width: u32,
    /// Picture height in pixels, not 0.
    pub height: u32,
    /// `bit_depth_minus_8`, 0..=6.
    pub bit_depth_minus_8: u8,
    /// `limited_range_flag`.
    pub limited_range: bool,
    /// The compact stand-in for the VPS and SPS.
    pub hevc: HevcHeader,
    /// The HEVC NAL units after the parameter sets (PPS, slices), Annex B, without the first
    /// start code.
    pub data: &'a [u8],
}

impl BpgPicture<'_> {
    /// The file's bytes: `picture_data_length` is written (never the "to the end" zero), no
    /// extension, no animation.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut header = bits::BitWriter::default();
        self.hevc.write(&mut header);
        let header = header.into_bytes();
        let mut hevc = Vec::with_capacity(header.len() + 5 + self.data.len());
        put_ue7(&mut hevc, header.len() as u32);
        hevc.extend_from_slice(&header);
        hevc.extend_from_slice(self.data);
        let mut out = Vec::with_capacity(hevc.len() + 16);
        out.extend_from_slice(&BPG_MAGIC);
        // pixel_format 0 (grey) u(3), alpha1_flag u(1), bit_depth_minus_8 u(4).
        out.push(self.bit_depth_minus_8 & 0x0f);
        // color_space 0 u(4), extension_present_flag, alpha2_flag, limited_range_flag,
        // animation_flag.
        out.push((self.limited_range as u8) << 1);
        put_ue7(&mut out, self.width);
        put_ue7(&mut out, self.height);
        put_ue7(&mut out, hevc.len() as u32);
        out.extend_from_slice(&hevc);
        out
    }
}

/// Whether `bytes` start like a BPG file (its magic).
pub fn is_bpg(bytes: &[u8]) -> bool {
    bytes.starts_with(&BPG_MAGIC)
}

/// Reads one grey BPG picture that fills `bytes` exactly (module docs say what is refused).
pub fn parse(bytes: &[u8]) -> Result<BpgPicture<'_>, BpgError> {
    if bytes.len() < 6 {
        if bytes.len() >= 4 && !is_bpg(bytes) {
            return Err(BpgError::Magic(bytes[..4].try_into().expect("4 bytes")));
        }
        return Err(BpgError::Truncated("the file header"));
    }
    let magic: [u8; 4] = bytes[..4].try_into().expect("4 bytes");
    if magic != BPG_MAGIC {
        return Err(BpgError::Magic(magic));
    }
    let (b4, b5) = (bytes[4], bytes[5]);
    let pixel_format = b4 >> 5;
    let alpha1 = (b4 >> 4) & 1 == 1;
    let bit_depth_minus_8 = b4 & 0x0f;
    let color_space = b5 >> 4;
    let extension = (b5 >> 3) & 1 == 1;
    let alpha2 = (b5 >> 2) & 1 == 1;
    let limited_range = (b5 >> 1) & 1 == 1;
    if pixel_format != 0 {
        return Err(BpgError::Unsupported {
            field: "pixel_format",
            value: pixel_format as u64,
            why: "the semantic image is grey (0)",
        });
    }
    if alpha1 || alpha2 {
        return Err(BpgError::Unsupported {
            field: "alpha1_flag/alpha2_flag",
            value: ((alpha1 as u64) << 1) | alpha2 as u64,
            why: "the semantic image has no alpha plane",
        });
    }
    if bit_depth_minus_8 > MAX_BIT_DEPTH_MINUS_8 {
        return Err(BpgError::Unsupported {
            field: "bit_depth_minus_8",
            value: bit_depth_minus_8 as u64,
            why: "the specification allows at most 6",
        });
    }
    if color_space != 0 {
        return Err(BpgError::Unsupported {
            field: "color_space",
            value: color_space as u64,
            why: "must be 0 for a grey picture",
        });
    }
    let mut at = 6;
    let width = get_ue7(bytes, &mut at, "picture_width")?;
    let height = get_ue7(bytes, &mut at, "picture_height")?;
    for (field, v) in [("picture_width", width), ("picture_height", height)] {
        if v == 0 {
            return Err(BpgError::Unsupported {
                field,
                value: 0,
                why: "a picture is at least one pixel",
            });
        }
    }
    let data_len = get_ue7(bytes, &mut at, "picture_data_length")? as usize;
    if extension {
        let ext_len = get_ue7(bytes, &mut at, "extension_data_length")? as usize;
        let left = bytes.len() - at;
        if ext_len > left {
            return Err(BpgError::Length {
                field: "extension_data_length",
                said: ext_len,
                left,
            });
        }
        // Tags (EXIF, ICC, XMP, thumbnail, animation control) say nothing the picture
        // needs: skipped, as the spec lets a decoder do.
        at += ext_len;
    }
    let left = bytes.len() - at;
    if data_len != 0 && data_len != left {
        return Err(BpgError::Length {
            field: "picture_data_length",
            said: data_len,
            left,
        });
    }
    let header_len = get_ue7(bytes, &mut at, "hevc_header_length")? as usize;
    let left = bytes.len() - at;
    if header_len > left {
        return Err(BpgError::Length {
            field: "hevc_header_length",
            said: header_len,
            left,
        });
    }
    let header_bytes = &bytes[at..at + header_len];
    let mut r = bits::BitReader::new(header_bytes);
    let hevc = HevcHeader::read(&mut r)?;
    // trailing_bits: 0 to 7 zero bits up to the byte, and the length ends there.
    let consumed = r.position().div_ceil(8);
    if consumed != header_len || !r.rest_of_byte_is_zero() {
        return Err(BpgError::Length {
            field: "hevc_header_length",
            said: header_len,
            left: consumed,
        });
    }
    at += header_len;
    let data = &bytes[at..];
    if data.is_empty() {
        return Err(BpgError::NoData);
    }
    Ok(BpgPicture {
        width,
        height,
        bit_depth_minus_8,
        limited_range,
        hevc,
        data,
    })
}

/// Appends `v` as `ue7(32)`: 7-bit groups, most significant first, every byte but the last
/// with its top bit set.
pub fn put_ue7(out: &mut Vec<u8>, v: u32) {
    let groups = (32 - v.leading_zeros()).div_ceil(7).max(1);
    for g in (0..groups).rev() {
        let byte = ((v >> (7 * g)) & 0x7f) as u8;
        out.push(if g > 0 { byte | 0x80 } else { byte });
    }
}

fn get_ue7(bytes: &[u8], at: &mut usize, field: &'static str) -> Result<u32, BpgError> {
    let mut v: u64 = 0;
    for k in 0..5 {
        let Some(&b) = bytes.get(*at) else {
            return Err(BpgError::Truncated(field));
        };
        *at += 1;
        if k == 0 && b == 0x80 {
            return Err(BpgError::NotShortest(field));
        }
        v = (v << 7) | (b & 0x7f) as u64;
        if b & 0x80 == 0 {
            return u32::try_from(v).map_err(|_| BpgError::Unsupported {
                field,
                value: v,
                why: "ue7(32) holds at most 32 bits",
            });
        }
    }
    Err(BpgError::Unsupported {
        field,
        value: v,
        why: "ue7(32) takes at most 5 bytes",
    })
}

/// Bit-level tools for HEVC headers (H.265 7.2, 9.2, 7.4.2).
pub mod bits {
    /// The bytes ended inside a field.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct OutOfBits;

    /// Reads bits most significant first.
    #[derive(Debug, Clone)]
    pub struct BitReader<'a> {
        bytes: &'a [u8],
        pos: usize,
    }

    impl<'a> BitReader<'a> {
        /// A reader at the first bit of `bytes`.
        pub fn new(bytes: &'a [u8]) -> Self {
            Self { bytes, pos: 0 }
        }

        /// Bits read so far.
        pub fn position(&self) -> usize {
            self.pos
        }

        /// Whether the bits up to the next byte boundary are all zero.
        pub fn rest_of_byte_is_zero(&self) -> bool {
            let end = self.pos.div_ceil(8) * 8;
            (self.pos..end).all(|p| self.bit_at(p) == Some(false))
        }

        fn bit_at(&self, p: usize) -> Option<bool> {
            self.bytes.get(p / 8).map(|b| (b >> (7 - p % 8)) & 1 == 1)
        }

        /// One bit.
        pub fn flag(&mut self) -> Result<bool, OutOfBits> {
            let b = self.bit_at(self.pos).ok_or(OutOfBits)?;
            self.pos += 1;
            Ok(b)
        }

        /// `n` bits (up to 32) as an unsigned number.
        pub fn get(&mut self, n: u32) -> Result<u32, OutOfBits> {
            debug_assert!(n <= 32);
            let mut v: u64 = 0;
            for _ in 0..n {
                v = (v << 1) | self.flag()? as u64;
            }
            Ok(v as u32)
        }

        /// Skips `n` bits.
        pub fn skip(&mut self, n: usize) -> Result<(), OutOfBits> {
            if self.pos + n > self.bytes.len() * 8 {
                return Err(OutOfBits);
            }
            self.pos += n;
            Ok(())
        }

        /// An unsigned 0-th order Exp-Golomb code, `ue(v)` (at most 32 bits of value).
        pub fn ue(&mut self) -> Result<u32, OutOfBits> {
            let mut zeros = 0;
            while !self.flag()? {
                zeros += 1;
                if zeros > 31 {
                    return Err(OutOfBits);
                }
            }
            let rest = self.get(zeros)? as u64;
            Ok(((1u64 << zeros) - 1 + rest).min(u32::MAX as u64) as u32)
        }

        /// A signed Exp-Golomb code, `se(v)`.
        pub fn se(&mut self) -> Result<i32, OutOfBits> {
            let k = self.ue()? as i64;
            Ok(if k % 2 == 1 { (k + 1) / 2 } else { -(k / 2) } as i32)
        }
    }

    /// Writes bits most significant first.
    #[derive(Debug, Clone, Default)]
    pub struct BitWriter {
        bytes: Vec<u8>,
        bits: usize,
    }

    impl BitWriter {
        /// One bit.
        pub fn flag(&mut self, b: bool) {
            if self.bits % 8 == 0 {
                self.bytes.push(0);
            }
            if b {
                *self.bytes.last_mut().expect("pushed above") |= 1 << (7 - self.bits % 8);
            }
            self.bits += 1;
        }

        /// The low `n` bits of `v`, most significant first.
        pub fn put(&mut self, v: u32, n: u32) {
            for k in (0..n).rev() {
                self.flag((v >> k) & 1 == 1);
            }
        }

        /// `v` as `ue(v)`.
        pub fn ue(&mut self, v: u32) {
            let code = v as u64 + 1;
            let len = 64 - code.leading_zeros();
            for _ in 1..len {
                self.flag(false);
            }
            for k in (0..len).rev() {
                self.flag((code >> k) & 1 == 1);
            }
        }

        /// Bits written so far.
        pub fn len_bits(&self) -> usize {
            self.bits
        }

        /// H.265's `rbsp_trailing_bits()`: a one, then zeros to the byte.
        pub fn rbsp_trailing_bits(&mut self) {
            self.flag(true);
            while self.bits % 8 != 0 {
                self.flag(false);
            }
        }

        /// The bytes, the last one padded with zeros.
        pub fn into_bytes(self) -> Vec<u8> {
            self.bytes
        }
    }

    /// A NAL unit's payload with the emulation prevention bytes inserted (H.265 7.4.2): after
    /// two zero bytes, a byte of 0..=3 is preceded by 0x03.
    pub fn escape(rbsp: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(rbsp.len() + rbsp.len() / 64 + 2);
        let mut zeros = 0;
        for &b in rbsp {
            if zeros >= 2 && b <= 3 {
                out.push(3);
                zeros = 0;
            }
            out.push(b);
            zeros = if b == 0 { zeros + 1 } else { 0 };
        }
        out
    }

    /// A NAL unit's payload with its emulation prevention bytes removed.
    pub fn unescape(nal: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(nal.len());
        let mut zeros = 0;
        for &b in nal {
            if zeros >= 2 && b == 3 {
                zeros = 0;
                continue;
            }
            out.push(b);
            zeros = if b == 0 { zeros + 1 } else { 0 };
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> HevcHeader {
        HevcHeader::FULL_RANGE_INTRA
    }

    #[test]
    fn ue7_matches_the_spec_examples_and_refuses_long_forms() {
        for (v, bytes) in [
            (8u32, vec![0x08]),
            (542, vec![0x84, 0x1e]),
            (728855, vec![0xac, 0xbe, 0x17]),
            (0, vec![0x00]),
            (u32::MAX, vec![0x8f, 0xff, 0xff, 0xff, 0x7f]),
        ] {
            let mut out = Vec::new();
            put_ue7(&mut out, v);
            assert_eq!(out, bytes, "{v}");
            let mut at = 0;
            assert_eq!(get_ue7(&bytes, &mut at, "x"), Ok(v));
            assert_eq!(at, bytes.len());
        }
        let mut at = 0;
        assert_eq!(
            get_ue7(&[0x80, 0x08], &mut at, "x"),
            Err(BpgError::NotShortest("x"))
        );
        let mut at = 0;
        assert!(get_ue7(&[0x90, 0x80, 0x80, 0x80, 0x00], &mut at, "x").is_err());
        let mut at = 0;
        assert_eq!(
            get_ue7(&[0x84], &mut at, "x"),
            Err(BpgError::Truncated("x"))
        );
    }

    #[test]
    fn every_field_written_reads_back() {
        let data = [0x40, 0x01, 0x0c, 0x01, 0xff, 0xff, 0x00, 0x00, 0x01, 0x26];
        let mut with_pcm = header();
        with_pcm.pcm = Some(PcmFields {
            bit_depth_luma_minus1: 7,
            bit_depth_chroma_minus1: 5,
            log2_min_size_minus3: 0,
            log2_diff_max_min_size: 2,
            loop_filter_disabled: true,
        });
        with_pcm.sps_extension = true;
        with_pcm.range_extension = Some(0b1_0100_0001);
        let mut ext_only = header();
        ext_only.sps_extension = true;
        for (w, h, hevc) in [(64, 64, header()), (300, 17, with_pcm), (1, 1, ext_only)] {
            let pic = BpgPicture {
                width: w,
                height: h,
                bit_depth_minus_8: 0,
                limited_range: false,
                hevc,
                data: &data,
            };
            let bytes = pic.to_bytes();
            assert!(is_bpg(&bytes));
            assert_eq!(bytes[4], 0, "grey, no alpha, 8 bits");
            assert_eq!(parse(&bytes), Ok(pic));
        }
    }

    #[test]
    fn truncated_oversized_and_corrupted_files_are_refused_by_name() {
        let data = [0x40, 0x01, 0x0c, 0x01];
        let pic = BpgPicture {
            width: 64,
            height: 64,
            bit_depth_minus_8: 0,
            limited_range: false,
            hevc: header(),
            data: &data,
        };
        let bytes = pic.to_bytes();
        for n in 0..bytes.len() {
            assert!(parse(&bytes[..n]).is_err(), "{n} bytes");
        }
        let mut long = bytes.clone();
        long.push(0);
        assert!(matches!(
            parse(&long),
            Err(BpgError::Length {
                field: "picture_data_length",
                ..
            })
        ));
        let mut magic = bytes.clone();
        magic[3] = 0xfc;
        assert!(matches!(parse(&magic), Err(BpgError::Magic(_))));
        let mut colour = bytes.clone();
        colour[4] |= 1 << 5;
        assert!(matches!(
            parse(&colour),
            Err(BpgError::Unsupported {
                field: "pixel_format",
                ..
            })
        ));
        // Every single-byte corruption either reads as some picture or is refused: never
        // a panic.
        for i in 0..bytes.len() {
            for v in [0u8, 0x80, 0xff, bytes[i] ^ 0x10] {
                let mut c = bytes.clone();
                c[i] = v;
                let _ = parse(&c);
            }
        }
    }

    #[test]
    fn exp_golomb_and_emulation_prevention_round_trip() {
        let mut w = bits::BitWriter::default();
        let values = [0u32, 1, 2, 3, 7, 8, 255, 65535, 1 << 20];
        for v in values {
            w.ue(v);
        }
        w.put(0b101, 3);
        w.rbsp_trailing_bits();
        let bytes = w.into_bytes();
        let mut r = bits::BitReader::new(&bytes);
        for v in values {
            assert_eq!(r.ue(), Ok(v));
        }
        assert_eq!(r.get(3), Ok(0b101));
        let raw = [0, 0, 0, 0, 0, 1, 0, 0, 3, 0, 0, 2, 7, 0, 0];
        let escaped = bits::escape(&raw);
        assert!(!escaped
            .windows(3)
            .any(|w| w[0] == 0 && w[1] == 0 && w[2] <= 2));
        assert_eq!(bits::unescape(&escaped), raw);
    }
}
