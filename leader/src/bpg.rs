//! BPG source coding (issue 34): the semantic image as HEVC intra, coded by x265 with
//! bpgenc's settings, in BPG's container (`ipc_types::bpg`).
//!
//! x265 (Debian's `libx265-dev` 3.5, GPL) is linked only in a build with the cargo feature
//! `bpg`; without it [`encode`] says so ([`BpgEncodeError::Unavailable`]) and the default
//! build stays MIT/Apache.
//!
//! Encoder settings, as libbpg's `x265_glue.c` sets them: preset "veryslow" (bpgenc's default
//! compression level 8), tune "ssim", monochrome (I400), 8 bits, one intra-only frame,
//! constant QP, rectangular and asymmetric partitions on (the container assumes
//! `amp_enabled_flag`), no info SEI, 25 fps. Ours besides: a coding tree unit no larger than
//! the picture (x265 needs one whole CTU in a frame: 64, 32 or 16 for our sides), and one
//! thread (no pools, one frame thread: two cores run a whole swarm).
//!
//! The container: x265's VPS and SPS are replaced by the compact `hevc_header`, which needs
//! the SPS to satisfy the specification's assumptions (ids 0, one sub-layer, POC LSBs of 8
//! bits, no scaling lists, AMP and temporal MVP on, no short- or long-term reference sets in
//! the SPS, inter transform depth = intra); the SPS is parsed and any other value is an error
//! ([`BpgEncodeError::Sps`]), never a file that decodes to another picture. The remaining NAL
//! units follow without the first start code.

use ipc_types::bpg::{bits::BitReader, BpgPicture, HevcHeader};

/// Whether this build can encode BPG (cargo feature `bpg`).
pub const AVAILABLE: bool = cfg!(feature = "bpg");

/// The highest (coarsest) HEVC QP.
pub const MAX_QP: u8 = 51;

/// Why a picture could not be coded as BPG.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BpgEncodeError {
    /// Built without the feature.
    #[error(
        "the BPG source coder needs a build with the cargo feature `bpg` (x265 is GPL: \
         `cargo build --release --features launch/bpg`, with libx265-dev and libde265-dev \
         installed); or set broadcast.digital.source = \"webp\""
    )]
    Unavailable,
    /// Bad arguments.
    #[error("BPG encoder input: {0}")]
    Input(String),
    /// x265 refused a setting or the picture.
    #[error("x265: {0}")]
    X265(String),
    /// x265's SPS breaks an assumption of BPG's header.
    #[error("x265's SPS does not fit BPG's header: {0}")]
    Sps(String),
}

/// One picture coded as BPG.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BpgEncoded {
    /// The BPG file: the bytes on the link.
    pub bytes: Vec<u8>,
    /// x265's own reconstruction, `side * side` 8-bit samples, row by row: what every
    /// conforming decoder outputs (HEVC decoding is normative).
    pub recon: Vec<u8>,
}

/// `pixels` (`side * side` 8-bit grey samples, row by row) coded at `qp` (0..=51).
pub fn encode(pixels: &[u8], side: usize, qp: u8) -> Result<BpgEncoded, BpgEncodeError> {
    if qp > MAX_QP {
        return Err(BpgEncodeError::Input(format!("QP {qp} above {MAX_QP}")));
    }
    if side == 0 || side % 8 != 0 || side > 4096 || pixels.len() != side * side {
        return Err(BpgEncodeError::Input(format!(
            "{} samples for a {side} px square (a multiple of 8, at most 4096)",
            pixels.len()
        )));
    }
    let (nals, recon) = x265::encode(pixels, side, qp)?;
    container(&nals, side as u32, recon)
}

/// The BPG file of x265's NAL units (each with its start code) for a `side` px picture.
fn container(nals: &[Vec<u8>], side: u32, recon: Vec<u8>) -> Result<BpgEncoded, BpgEncodeError> {
    let sps_err = |m: String| BpgEncodeError::Sps(m);
    let body = |nal: &[u8]| -> Option<usize> {
        match nal {
            [0, 0, 1, ..] => Some(3),
            [0, 0, 0, 1, ..] => Some(4),
            _ => None,
        }
    };
    let kind = |nal: &[u8]| body(nal).and_then(|s| nal.get(s)).map(|h| (h >> 1) & 0x3f);
    let [vps, sps, rest @ ..] = nals else {
        return Err(sps_err(format!(
            "{} NAL units, want VPS, SPS, ...",
            nals.len()
        )));
    };
    if kind(vps) != Some(32) || kind(sps) != Some(33) || rest.is_empty() {
        return Err(sps_err(format!(
            "NAL unit types {:?}, want 32 (VPS), 33 (SPS), then the picture",
            nals.iter().map(|n| kind(n)).collect::<Vec<_>>()
        )));
    }
    let start = body(sps).expect("kind() found a start code");
    let hevc = parse_sps(&ipc_types::bpg::bits::unescape(&sps[start + 2..]), side)?;
    let first = body(&rest[0]).expect("kind() found a start code");
    let mut data = rest[0][first..].to_vec();
    for nal in &rest[1..] {
        data.extend_from_slice(nal);
    }
    let bytes = BpgPicture {
        width: side,
        height: side,
        bit_depth_minus_8: 0,
        limited_range: false,
        hevc,
        data: &data,
    }
    .to_bytes();
    Ok(BpgEncoded { bytes, recon })
}

/// The `hevc_header` of an SPS payload (after its NAL unit header, emulation prevention
/// removed) of a grey 8-bit `side` px picture, checking BPG's assumptions.
fn parse_sps(rbsp: &[u8], side: u32) -> Result<HevcHeader, BpgEncodeError> {
    let mut r = BitReader::new(rbsp);
    sps_fields(&mut r, side).map_err(|e| match e {
        SpsError::OutOfBits => BpgEncodeError::Sps("the SPS ends early".into()),
        SpsError::Breaks(m) => BpgEncodeError::Sps(m),
    })
}

enum SpsError {
    OutOfBits,
    Breaks(String),
}

impl From<ipc_types::bpg::bits::OutOfBits> for SpsError {
    fn from(_: ipc_types::bpg::bits::OutOfBits) -> Self {
        SpsError::OutOfBits
    }
}

fn want(field: &str, got: u32, wanted: u32) -> Result<(), SpsError> {
    if got == wanted {
        Ok(())
    } else {
        Err(SpsError::Breaks(format!(
            "{field} = {got}, BPG assumes {wanted}"
        )))
    }
}

/// H.265 7.3.2.2 up to the range extension, for one sub-layer.
fn sps_fields(r: &mut BitReader, side: u32) -> Result<HevcHeader, SpsError> {
    want("sps_video_parameter_set_id", r.get(4)?, 0)?;
    want("sps_max_sub_layers_minus1", r.get(3)?, 0)?;
    r.skip(1)?; // sps_temporal_id_nesting_flag
                // profile_tier_level(1, 0): profile space, tier, profile, 32 compatibility flags, 4
                // source flags, 43 + 1 reserved or constraint bits, level.
    r.skip(2 + 1 + 5 + 32 + 4 + 43 + 1 + 8)?;
    want("sps_seq_parameter_set_id", r.ue()?, 0)?;
    want("chroma_format_idc", r.ue()?, 0)?;
    let (w, h) = (r.ue()?, r.ue()?);
    let conformance = r.flag()?;
    let window = if conformance {
        [r.ue()?, r.ue()?, r.ue()?, r.ue()?]
    } else {
        [0; 4]
    };
    want("bit_depth_luma_minus8", r.ue()?, 0)?;
    want("bit_depth_chroma_minus8", r.ue()?, 0)?;
    want("log2_max_pic_order_cnt_lsb_minus4", r.ue()?, 4)?;
    r.skip(1)?; // sps_sub_layer_ordering_info_present_flag: one sub-layer either way
    for _ in 0..3 {
        r.ue()?; // max_dec_pic_buffering_minus1, max_num_reorder_pics, max_latency_increase_plus1
    }
    let log2_min_cb_minus3 = r.ue()?;
    let log2_diff_max_min_cb = r.ue()?;
    let log2_min_tb_minus2 = r.ue()?;
    let log2_diff_max_min_tb = r.ue()?;
    let inter = r.ue()?;
    let intra = r.ue()?;
    want("max_transform_hierarchy_depth_inter", inter, intra)?;
    // The decoder pads to the minimum coding block and crops back by the picture size.
    let cb = 1u32 << (log2_min_cb_minus3 + 3).min(16);
    let padded = side.div_ceil(cb) * cb;
    want("pic_width_in_luma_samples", w, padded)?;
    want("pic_height_in_luma_samples", h, padded)?;
    want(
        "conformance window right + bottom offset",
        window[1] + window[3],
        2 * (padded - side),
    )?;
    want("scaling_list_enabled_flag", r.flag()? as u32, 0)?;
    want("amp_enabled_flag", r.flag()? as u32, 1)?;
    let sao = r.flag()?;
    let pcm = HevcHeader::read_pcm(r)?;
    want("num_short_term_ref_pic_sets", r.ue()?, 0)?;
    want("long_term_ref_pics_present_flag", r.flag()? as u32, 0)?;
    want("sps_temporal_mvp_enabled_flag", r.flag()? as u32, 1)?;
    let strong_intra_smoothing = r.flag()?;
    if r.flag()? {
        skip_vui(r)?;
    }
    let (sps_extension, range_extension, seven) = HevcHeader::read_sps_extension(r)?;
    want("sps_multilayer/3d/scc/4bits", seven, 0)?;
    Ok(HevcHeader {
        log2_min_cb_minus3,
        log2_diff_max_min_cb,
        log2_min_tb_minus2,
        log2_diff_max_min_tb,
        max_transform_hierarchy_depth_intra: intra,
        sao,
        pcm,
        strong_intra_smoothing,
        sps_extension,
        range_extension,
    })
}

/// H.265 E.2.1 without HRD parameters (which x265 writes only when asked): nothing in the
/// VUI changes the decoded samples, so it is read past, not kept.
fn skip_vui(r: &mut BitReader) -> Result<(), SpsError> {
    if r.flag()? && r.get(8)? == 255 {
        r.skip(32)?; // sar_width, sar_height
    }
    if r.flag()? {
        r.skip(1)?; // overscan_appropriate_flag
    }
    if r.flag()? {
        r.skip(4)?; // video_format, video_full_range_flag
        if r.flag()? {
            r.skip(24)?; // colour primaries, transfer, matrix
        }
    }
    if r.flag()? {
        r.ue()?;
        r.ue()?;
    }
    r.skip(3)?; // neutral_chroma, field_seq, frame_field_info_present
    if r.flag()? {
        for _ in 0..4 {
            r.ue()?; // default display window
        }
    }
    if r.flag()? {
        r.skip(64)?; // num_units_in_tick, time_scale
        if r.flag()? {
            r.ue()?;
        }
        if r.flag()? {
            return Err(SpsError::Breaks(
                "vui_hrd_parameters_present_flag = 1 (x265 was asked for HRD info)".into(),
            ));
        }
    }
    if r.flag()? {
        r.skip(3)?;
        for _ in 0..5 {
            r.ue()?;
        }
    }
    Ok(())
}

#[cfg(feature = "bpg")]
mod x265 {
    //! The x265 calls (its C API, bound by `build.rs`), each owned value freed on every path.
    use super::BpgEncodeError;
    use std::ffi::CString;

    #[allow(
        non_camel_case_types,
        non_snake_case,
        non_upper_case_globals,
        dead_code
    )]
    #[allow(clippy::all)]
    mod x {
        include!(concat!(env!("OUT_DIR"), "/x265.rs"));
    }

    struct Param(*mut x::x265_param);
    impl Drop for Param {
        fn drop(&mut self) {
            // SAFETY: allocated by x265_param_alloc, freed once.
            unsafe { x::x265_param_free(self.0) }
        }
    }
    struct Encoder(*mut x::x265_encoder);
    impl Drop for Encoder {
        fn drop(&mut self) {
            // SAFETY: opened by x265_encoder_open, closed once.
            unsafe { x::x265_encoder_close(self.0) }
        }
    }
    struct Picture(*mut x::x265_picture);
    impl Drop for Picture {
        fn drop(&mut self) {
            // SAFETY: allocated by x265_picture_alloc, freed once.
            unsafe { x::x265_picture_free(self.0) }
        }
    }

    fn parse(p: &Param, key: &str, value: &str) -> Result<(), BpgEncodeError> {
        let (k, v) = (CString::new(key).unwrap(), CString::new(value).unwrap());
        // SAFETY: p is a live param; k and v outlive the call.
        match unsafe { x::x265_param_parse(p.0, k.as_ptr(), v.as_ptr()) } {
            0 => Ok(()),
            e => Err(BpgEncodeError::X265(format!("{key}={value} refused ({e})"))),
        }
    }

    /// x265's NAL units (start codes included) and its reconstruction of one picture.
    pub fn encode(
        pixels: &[u8],
        side: usize,
        qp: u8,
    ) -> Result<(Vec<Vec<u8>>, Vec<u8>), BpgEncodeError> {
        // SAFETY (the block): every pointer comes from x265's own allocators and is checked
        // for null; the input plane outlives the encode calls; NAL payloads and the
        // reconstruction are copied out before the next call may reuse them.
        unsafe {
            let p = Param(x::x265_param_alloc());
            if p.0.is_null() {
                return Err(BpgEncodeError::X265("x265_param_alloc failed".into()));
            }
            let (preset, tune) = (
                CString::new("veryslow").unwrap(),
                CString::new("ssim").unwrap(),
            );
            if x::x265_param_default_preset(p.0, preset.as_ptr(), tune.as_ptr()) != 0 {
                return Err(BpgEncodeError::X265(
                    "preset veryslow / tune ssim refused".into(),
                ));
            }
            parse(&p, "pools", "none")?;
            parse(&p, "frame-threads", "1")?;
            parse(&p, "ctu", &side.min(64).to_string())?;
            let q = &mut *p.0;
            q.bRepeatHeaders = 1;
            q.sourceWidth = side as i32;
            q.sourceHeight = side as i32;
            q.internalCsp = x::X265_CSP_I400 as i32;
            q.keyframeMax = 1;
            q.totalFrames = 1;
            q.bEnableRectInter = 1;
            q.bEnableAMP = 1;
            q.internalBitDepth = 8;
            q.bEmitInfoSEI = 0;
            q.decodedPictureHashSEI = 0;
            q.logLevel = x::X265_LOG_NONE;
            q.fpsNum = 25;
            q.fpsDenom = 1;
            q.rc.rateControlMode = x::X265_RC_METHODS_X265_RC_CQP as i32;
            q.rc.qp = qp as i32;
            let enc = Encoder(x::x265_encoder_open(p.0));
            if enc.0.is_null() {
                return Err(BpgEncodeError::X265(format!(
                    "x265_encoder_open refused a {side} px I400 picture at QP {qp}"
                )));
            }
            let (pic, out) = (
                Picture(x::x265_picture_alloc()),
                Picture(x::x265_picture_alloc()),
            );
            if pic.0.is_null() || out.0.is_null() {
                return Err(BpgEncodeError::X265("x265_picture_alloc failed".into()));
            }
            x::x265_picture_init(p.0, pic.0);
            x::x265_picture_init(p.0, out.0);
            (*pic.0).planes[0] = pixels.as_ptr() as *mut _;
            (*pic.0).stride[0] = side as i32;
            (*pic.0).bitDepth = 8;
            (*pic.0).colorSpace = x::X265_CSP_I400 as i32;
            let mut nal_ptr: *mut x::x265_nal = std::ptr::null_mut();
            let mut count: u32 = 0;
            let mut nals = Vec::new();
            let mut recon = Vec::new();
            let mut input = pic.0;
            // The picture in, then flushes until x265 has nothing left (it may hold the
            // frame one call).
            for _ in 0..8 {
                let r = x::x265_encoder_encode(enc.0, &mut nal_ptr, &mut count, input, out.0);
                input = std::ptr::null_mut();
                if r < 0 {
                    return Err(BpgEncodeError::X265(format!("x265_encoder_encode: {r}")));
                }
                for i in 0..count as usize {
                    let nal = &*nal_ptr.add(i);
                    nals.push(
                        std::slice::from_raw_parts(nal.payload, nal.sizeBytes as usize).to_vec(),
                    );
                }
                if r > 0 && recon.is_empty() {
                    let o = &*out.0;
                    let stride = o.stride[0] as usize;
                    let base = o.planes[0] as *const u8;
                    if base.is_null() || stride < side {
                        return Err(BpgEncodeError::X265("no reconstructed picture".into()));
                    }
                    for y in 0..side {
                        recon.extend_from_slice(std::slice::from_raw_parts(
                            base.add(y * stride),
                            side,
                        ));
                    }
                }
                if r == 0 && !recon.is_empty() {
                    break;
                }
            }
            if recon.is_empty() {
                return Err(BpgEncodeError::X265("no picture came out".into()));
            }
            Ok((nals, recon))
        }
    }
}

#[cfg(not(feature = "bpg"))]
mod x265 {
    use super::BpgEncodeError;

    pub fn encode(_: &[u8], _: usize, _: u8) -> Result<(Vec<Vec<u8>>, Vec<u8>), BpgEncodeError> {
        Err(BpgEncodeError::Unavailable)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_input_is_refused_by_name() {
        assert!(matches!(
            encode(&[0; 64], 8, 52),
            Err(BpgEncodeError::Input(_))
        ));
        assert!(matches!(
            encode(&[0; 100], 10, 30),
            Err(BpgEncodeError::Input(_))
        ));
        assert!(matches!(
            encode(&[0; 63], 8, 30),
            Err(BpgEncodeError::Input(_))
        ));
    }

    #[test]
    fn without_the_feature_the_encoder_names_it() {
        let e = BpgEncodeError::Unavailable.to_string();
        assert!(e.contains("feature `bpg`"), "{e}");
        if !AVAILABLE {
            assert_eq!(encode(&[0; 64], 8, 30), Err(BpgEncodeError::Unavailable));
        }
    }

    #[cfg(feature = "bpg")]
    #[test]
    fn x265s_sps_fits_the_header_at_every_side() {
        for side in [64usize, 32, 16] {
            let px: Vec<u8> = (0..side * side).map(|i| (i * 37 % 251) as u8).collect();
            let e = encode(&px, side, 30).unwrap();
            let pic = ipc_types::bpg::parse(&e.bytes).unwrap();
            assert_eq!((pic.width, pic.height), (side as u32, side as u32));
            assert_eq!(pic.hevc.min_cb_size(), 8);
            assert_eq!(e.recon.len(), side * side);
            // The first NAL unit left is the PPS, its start code dropped.
            assert_eq!((pic.data[0] >> 1) & 0x3f, 34);
        }
    }
}
