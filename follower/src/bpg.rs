//! Decoding the `digital` scheme's BPG frames (issue 34): BPG's container read
//! (`ipc_types::bpg`), the HEVC VPS and SPS rebuilt from its compact header and the
//! specification's assumptions, the picture decoded by libde265.
//!
//! libde265 (Debian's `libde265-dev` 1.0.11, LGPL, through the MIT-licensed `libde265-rs`) is
//! linked only in a build with the cargo feature `bpg`; without it [`decode`] says so
//! ([`BpgDecodeError::Unavailable`]). Each thread keeps one decoder, reset per picture and
//! replaced after any failure.
//!
//! What is refused, by name, and never a panic: a container that does not parse, a decoder
//! that reports an error or a warning (a damaged slice: libde265 conceals it and warns; the
//! frame is lost rather than believed), no picture, or a picture of another size or format
//! than the header says.

use ipc_types::bpg::{bits::BitWriter, BpgError, BpgPicture, HevcHeader};

/// Whether this build can decode BPG (cargo feature `bpg`).
pub const AVAILABLE: bool = cfg!(feature = "bpg");

/// Why BPG bytes gave no picture.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BpgDecodeError {
    /// Built without the feature.
    #[error(
        "a BPG frame, and this follower was built without the cargo feature `bpg` (it needs \
         libde265-dev: `cargo build --release --features launch/bpg`)"
    )]
    Unavailable,
    /// The container does not parse.
    #[error(transparent)]
    Container(#[from] BpgError),
    /// libde265 refused or warned about the stream.
    #[error("libde265: {0}")]
    Decoder(String),
    /// The decoded picture is not the one the header announces.
    #[error("decoded picture: {0}")]
    Picture(String),
}

/// A decoded grey picture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Picture {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// 8-bit samples, row by row.
    pub samples: Vec<u8>,
}

/// The picture in `bytes` (one BPG file, exactly).
pub fn decode(bytes: &[u8]) -> Result<Picture, BpgDecodeError> {
    if !AVAILABLE {
        return Err(BpgDecodeError::Unavailable);
    }
    let pic = ipc_types::bpg::parse(bytes)?;
    if pic.bit_depth_minus_8 != 0 {
        return Err(BpgDecodeError::Picture(format!(
            "{} bits per sample; the semantic image has 8",
            pic.bit_depth_minus_8 + 8
        )));
    }
    let stream = annex_b(&pic);
    let picture = de265::decode(&stream)?;
    if (picture.width, picture.height) != (pic.width as usize, pic.height as usize) {
        return Err(BpgDecodeError::Picture(format!(
            "{}x{}, the header says {}x{}",
            picture.width, picture.height, pic.width, pic.height
        )));
    }
    Ok(picture)
}

/// The HEVC byte stream of `pic`: the rebuilt VPS and SPS, then its data, each behind a
/// four-byte start code.
pub fn annex_b(pic: &BpgPicture) -> Vec<u8> {
    let mut out = Vec::with_capacity(pic.data.len() + 64);
    for nal in [vps(), sps(pic)] {
        out.extend_from_slice(&[0, 0, 0, 1]);
        out.extend_from_slice(&ipc_types::bpg::bits::escape(&nal));
    }
    out.extend_from_slice(&[0, 0, 0, 1]);
    out.extend_from_slice(pic.data);
    out
}

/// A NAL unit header of `kind`, layer 0, temporal id 0.
fn nal_header(w: &mut BitWriter, kind: u32) {
    w.put(0, 1);
    w.put(kind, 6);
    w.put(0, 6);
    w.put(1, 3);
}

/// `profile_tier_level(1, 0)`: format range extensions (4), monochrome 8-bit still-picture
/// constraints, level 8.5 (BPG's, spec 3.3). Decoders do not gate on it.
fn profile_tier_level(w: &mut BitWriter) {
    w.put(0, 2); // general_profile_space
    w.flag(false); // general_tier_flag
    w.put(4, 5); // general_profile_idc
    w.put(1 << (31 - 4), 32); // general_profile_compatibility_flag[4]
    w.put(0b1001, 4); // progressive, not interlaced, not non-packed, frame only
                      // max_12bit .. lower_bit_rate (9 flags), then 34 reserved zero bits, then
                      // general_inbld_flag.
    w.put(0b1_1111_1111, 9);
    w.put(0, 32);
    w.put(0, 2);
    w.flag(false);
    w.put(255, 8); // general_level_idc: 8.5 * 30
}

/// BPG's VPS (spec 3.2: id 0, one sub-layer).
fn vps() -> Vec<u8> {
    let mut w = BitWriter::default();
    nal_header(&mut w, 32);
    w.put(0, 4); // vps_video_parameter_set_id
    w.flag(true); // vps_base_layer_internal_flag
    w.flag(true); // vps_base_layer_available_flag
    w.put(0, 6); // vps_max_layers_minus1
    w.put(0, 3); // vps_max_sub_layers_minus1
    w.flag(true); // vps_temporal_id_nesting_flag
    w.put(0xffff, 16);
    profile_tier_level(&mut w);
    w.flag(true); // vps_sub_layer_ordering_info_present_flag
    w.ue(0); // vps_max_dec_pic_buffering_minus1
    w.ue(0); // vps_max_num_reorder_pics
    w.ue(0); // vps_max_latency_increase_plus1
    w.put(0, 6); // vps_max_layer_id
    w.ue(0); // vps_num_layer_sets_minus1
    w.flag(false); // vps_timing_info_present_flag
    w.flag(false); // vps_extension_flag
    w.rbsp_trailing_bits();
    w.into_bytes()
}

/// The SPS of `pic`: its `hevc_header` and the specification's assumptions (3.2).
fn sps(pic: &BpgPicture) -> Vec<u8> {
    let h: &HevcHeader = &pic.hevc;
    let cb = h.min_cb_size();
    let (pw, ph) = (pic.width.div_ceil(cb) * cb, pic.height.div_ceil(cb) * cb);
    let mut w = BitWriter::default();
    nal_header(&mut w, 33);
    w.put(0, 4); // sps_video_parameter_set_id
    w.put(0, 3); // sps_max_sub_layers_minus1
    w.flag(true); // sps_temporal_id_nesting_flag
    profile_tier_level(&mut w);
    w.ue(0); // sps_seq_parameter_set_id
    w.ue(0); // chroma_format_idc: grey
    w.ue(pw);
    w.ue(ph);
    // The conformance window crops the padding (offsets in luma samples for 4:0:0).
    let cropped = pw != pic.width || ph != pic.height;
    w.flag(cropped);
    if cropped {
        w.ue(0);
        w.ue(pw - pic.width);
        w.ue(0);
        w.ue(ph - pic.height);
    }
    w.ue(pic.bit_depth_minus_8 as u32);
    w.ue(pic.bit_depth_minus_8 as u32);
    w.ue(4); // log2_max_pic_order_cnt_lsb_minus4
    w.flag(true); // sps_sub_layer_ordering_info_present_flag
    w.ue(0);
    w.ue(0);
    w.ue(0);
    w.ue(h.log2_min_cb_minus3);
    w.ue(h.log2_diff_max_min_cb);
    w.ue(h.log2_min_tb_minus2);
    w.ue(h.log2_diff_max_min_tb);
    w.ue(h.max_transform_hierarchy_depth_intra); // inter = intra
    w.ue(h.max_transform_hierarchy_depth_intra);
    w.flag(false); // scaling_list_enabled_flag
    w.flag(true); // amp_enabled_flag
    w.flag(h.sao);
    h.write_pcm(&mut w);
    w.ue(0); // num_short_term_ref_pic_sets
    w.flag(false); // long_term_ref_pics_present_flag
    w.flag(true); // sps_temporal_mvp_enabled_flag
    w.flag(h.strong_intra_smoothing);
    w.flag(false); // vui_parameters_present_flag
    h.write_sps_extension(&mut w);
    w.rbsp_trailing_bits();
    w.into_bytes()
}

#[cfg(feature = "bpg")]
mod de265 {
    //! libde265 on the calling thread. Making a decoder costs 1.3 ms (measured: more than
    //! decoding a 64 px picture), so each thread keeps one, reset before every picture and
    //! thrown away after any error or warning: no state of a damaged frame reaches the next.
    use super::{BpgDecodeError, Picture};
    use libde265_rs::{Channel, ChromaFormat, DecodeResult, DecoderInput, DecoderOutput};
    use std::cell::RefCell;

    /// Enough calls to decode one intra picture; more means the stream never completes.
    const MAX_DECODE_CALLS: usize = 64;

    thread_local! {
        static DECODER: RefCell<Option<(DecoderInput, DecoderOutput)>> = const { RefCell::new(None) };
    }

    pub fn decode(stream: &[u8]) -> Result<Picture, BpgDecodeError> {
        static QUIET: std::sync::Once = std::sync::Once::new();
        // libde265 would print its warnings to stderr; they are read and reported instead.
        QUIET.call_once(libde265_rs::disable_logging);
        let kept = DECODER.with(|d| d.borrow_mut().take());
        let (mut input, mut output) = match kept {
            Some(mut d) => {
                d.0.reset();
                d
            }
            None => {
                libde265_rs::new_decoder().map_err(|e| BpgDecodeError::Decoder(e.to_string()))?
            }
        };
        let picture = decode_with(&mut input, &mut output, stream)?;
        DECODER.with(|d| *d.borrow_mut() = Some((input, output)));
        Ok(picture)
    }

    fn decode_with(
        input: &mut DecoderInput,
        output: &mut DecoderOutput,
        stream: &[u8],
    ) -> Result<Picture, BpgDecodeError> {
        let err = |e: libde265_rs::DeError| BpgDecodeError::Decoder(e.to_string());
        input.push_data(stream, 0, 0).map_err(err)?;
        input.flush_data().map_err(err)?;
        let mut picture = None;
        for _ in 0..MAX_DECODE_CALLS {
            let more = input.decode().map_err(err)?;
            if let Some(img) = output.next_picture() {
                if img.chroma_format() != ChromaFormat::Mono {
                    return Err(BpgDecodeError::Picture("not a grey picture".into()));
                }
                if img.bits_per_pixel(Channel::Y) != 8 {
                    return Err(BpgDecodeError::Picture(format!(
                        "{} bits per sample",
                        img.bits_per_pixel(Channel::Y)
                    )));
                }
                let (w, h) = (
                    img.width(Channel::Y) as usize,
                    img.height(Channel::Y) as usize,
                );
                let (plane, stride) = img.plane(Channel::Y);
                if stride < w || plane.len() < stride * h {
                    return Err(BpgDecodeError::Picture(
                        "plane smaller than its size".into(),
                    ));
                }
                let mut samples = Vec::with_capacity(w * h);
                for row in plane.chunks(stride).take(h) {
                    samples.extend_from_slice(&row[..w]);
                }
                picture = Some(Picture {
                    width: w,
                    height: h,
                    samples,
                });
                break;
            }
            if matches!(more, DecodeResult::Done) {
                break;
            }
        }
        if let Err(warning) = input.get_warning() {
            return Err(BpgDecodeError::Decoder(format!(
                "damaged stream ({warning})"
            )));
        }
        // A second picture would be left in the queue for the next frame: none is expected
        // from one intra picture, and a stream that holds more is refused.
        if output.next_picture().is_some() {
            return Err(BpgDecodeError::Picture("more than one picture".into()));
        }
        picture.ok_or_else(|| BpgDecodeError::Decoder("the stream holds no picture".into()))
    }
}

#[cfg(not(feature = "bpg"))]
mod de265 {
    use super::{BpgDecodeError, Picture};

    pub fn decode(_: &[u8]) -> Result<Picture, BpgDecodeError> {
        Err(BpgDecodeError::Unavailable)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::bpg::bits::BitReader;

    fn header() -> HevcHeader {
        HevcHeader {
            strong_intra_smoothing: false,
            ..HevcHeader::FULL_RANGE_INTRA
        }
    }

    #[test]
    fn the_rebuilt_sps_carries_the_header_and_the_padded_size() {
        let pic = BpgPicture {
            width: 60,
            height: 64,
            bit_depth_minus_8: 0,
            limited_range: false,
            hevc: header(),
            data: &[0x44, 0x01],
        };
        let sps = sps(&pic);
        let mut r = BitReader::new(&sps);
        assert_eq!(r.get(16).unwrap(), 0x4201);
        r.skip(8 + 96).unwrap();
        assert_eq!(r.ue().unwrap(), 0); // sps id
        assert_eq!(r.ue().unwrap(), 0); // grey
        assert_eq!((r.ue().unwrap(), r.ue().unwrap()), (64, 64));
        assert!(r.flag().unwrap(), "60 px pads to 64: a conformance window");
        assert_eq!(
            [
                r.ue().unwrap(),
                r.ue().unwrap(),
                r.ue().unwrap(),
                r.ue().unwrap()
            ],
            [0, 4, 0, 0]
        );
        // Both parameter sets start with their NAL unit headers, behind start codes.
        let stream = annex_b(&pic);
        assert_eq!(&stream[..6], &[0, 0, 0, 1, 0x40, 0x01]);
        assert!(stream.ends_with(&[0, 0, 0, 1, 0x44, 0x01]));
    }

    #[test]
    fn without_the_feature_a_bpg_frame_names_it() {
        let e = BpgDecodeError::Unavailable.to_string();
        assert!(e.contains("feature `bpg`"), "{e}");
        if !AVAILABLE {
            let got = decode(&[0x42, 0x50, 0x47, 0xfb]);
            assert_eq!(got, Err(BpgDecodeError::Unavailable));
        }
    }

    #[cfg(feature = "bpg")]
    #[test]
    fn garbage_behind_a_valid_container_is_refused_not_a_panic() {
        // A header that parses, then bytes that are no PPS or slice.
        for data in [&[0u8; 1][..], &[0xff; 40], &[0, 0, 1, 0x44, 0x01, 0xc1]] {
            let pic = BpgPicture {
                width: 64,
                height: 64,
                bit_depth_minus_8: 0,
                limited_range: false,
                hevc: header(),
                data,
            };
            assert!(decode(&pic.to_bytes()).is_err());
        }
    }
}
