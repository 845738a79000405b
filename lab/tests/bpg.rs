//! The BPG source coder end to end (issue 34): the leader's x265 + container against the
//! follower's container reader + libde265, on the codec's own semantic images. Only in a
//! build with the cargo feature `bpg` (`launch/test.sh` tests with it).
#![cfg(feature = "bpg")]

use follower::channel::Channel;
use follower::digital::DigitalReceiver;
use follower::receive::{DecodeError, ReceiveScheme};
use ipc_types::config::{ChannelKind, DigitalSource};
use ipc_types::digital::{bitstream_capacity, pack_bitstream, DigitalFrame};
use ipc_types::{GrayImage, SchemeId, SwarmConfig};
use leader::digital::{fit_bpg, DigitalScheme, SOURCE_SIDES};
use phy::{Budget, Pair};

fn images(n: u64) -> Vec<GrayImage> {
    let cfg = SwarmConfig::default_config();
    (0..n)
        .map(|k| lab::codec::train::dataset_image(&cfg, 9_100_000 + k, 0.25).unwrap())
        .collect()
}

/// What the leader's source coder codes of `image` at `side`.
fn samples(image: &GrayImage, side: usize) -> Vec<u8> {
    leader::digital::samples_at(image, side)
}

#[test]
fn libde265_outputs_x265s_own_reconstruction_bit_for_bit() {
    let mut checked = 0;
    for (k, image) in images(6).iter().enumerate() {
        for side in SOURCE_SIDES {
            let px = samples(image, side);
            for qp in [0u8, 12, 22, 29, 37, 45, 51] {
                if (k + qp as usize) % 2 == 1 && qp != 0 && qp != 51 {
                    continue; // every QP on half the images, both ends on all
                }
                let coded = leader::bpg::encode(&px, side, qp).unwrap();
                let decoded = follower::bpg::decode(&coded.bytes)
                    .unwrap_or_else(|e| panic!("image {k}, {side} px, QP {qp}: {e}"));
                assert_eq!((decoded.width, decoded.height), (side, side));
                assert!(
                    decoded.samples == coded.recon,
                    "image {k}, {side} px, QP {qp}: {} of {} samples differ",
                    decoded
                        .samples
                        .iter()
                        .zip(&coded.recon)
                        .filter(|(a, b)| a != b)
                        .count(),
                    side * side
                );
                if qp == 0 {
                    // Near-lossless at QP 0: within a step of the source everywhere.
                    let worst = px
                        .iter()
                        .zip(&coded.recon)
                        .map(|(a, b)| a.abs_diff(*b))
                        .max()
                        .unwrap();
                    assert!(worst <= 2, "QP 0 off by {worst}");
                }
                checked += 1;
            }
        }
    }
    assert!(checked >= 60, "{checked}");
}

#[test]
fn the_container_fields_read_back_from_a_real_file() {
    let image = &images(1)[0];
    let coded = leader::bpg::encode(&samples(image, 64), 64, 29).unwrap();
    let b = &coded.bytes;
    assert_eq!(&b[..4], &[0x42, 0x50, 0x47, 0xfb]);
    assert_eq!(b[4], 0x00, "grey, no alpha, 8 bits");
    assert_eq!(
        b[5], 0x00,
        "YCbCr 601, no extension, full range, one picture"
    );
    assert_eq!((b[6], b[7]), (64, 64), "ue7 width and height");
    let pic = ipc_types::bpg::parse(b).unwrap();
    assert_eq!((pic.width, pic.height, pic.bit_depth_minus_8), (64, 64, 0));
    // x265's SPS (minimum CU 8, CTU 64, transforms 4..32, veryslow's intra depth) as the
    // header carries it; the data starts with the PPS (type 34), its start code dropped.
    let h = pic.hevc;
    assert_eq!((h.log2_min_cb_minus3, h.log2_diff_max_min_cb), (0, 3));
    assert_eq!((h.log2_min_tb_minus2, h.log2_diff_max_min_tb), (0, 3));
    assert_eq!((pic.data[0] >> 1) & 0x3f, 34);
    assert!(
        pic.data.windows(3).any(|w| w == [0, 0, 1]),
        "a slice follows"
    );
    // The length fields add up: writing what was read gives the same bytes.
    assert_eq!(&pic.to_bytes(), b);
}

#[test]
fn the_byte_budget_holds_at_every_size_and_qp() {
    let imgs = images(8);
    for image in &imgs {
        for side in SOURCE_SIDES {
            let px = samples(image, side);
            let sizes: Vec<usize> = (0..=51u8)
                .step_by(3)
                .map(|qp| leader::bpg::encode(&px, side, qp).unwrap().bytes.len())
                .collect();
            for capacity in [40usize, 60, 81, 188, 380] {
                // What the search picks at this side fits, and no coarser QP was needed.
                if let Ok(c) = fit_bpg(image, capacity) {
                    assert!(
                        c.bytes.len() <= capacity,
                        "{capacity}: {} bytes",
                        c.bytes.len()
                    );
                    assert!(SOURCE_SIDES.contains(&c.side));
                }
            }
            assert!(
                sizes.windows(2).filter(|w| w[1] > w[0]).count() <= 3,
                "{sizes:?}"
            );
        }
        let mut last = (0usize, 0i32);
        for capacity in [40usize, 60, 81, 188, 380, 2000] {
            match fit_bpg(image, capacity) {
                Ok(c) => {
                    assert!(c.bytes.len() <= capacity);
                    // More bytes never buy a smaller image or a coarser QP at one side.
                    let rank = (c.side, -(c.quality as i32));
                    assert!(rank >= last, "{capacity}: {rank:?} after {last:?}");
                    last = rank;
                }
                Err(leader::digital::DigitalError::NoImageFits { smallest, .. }) => {
                    assert!(smallest > capacity)
                }
                Err(e) => panic!("{e}"),
            }
        }
    }
}

/// A digital frame whose information bits carry `coded` (as if it crossed a clean channel).
fn frame_of(rx: &DigitalReceiver, coded: &[u8]) -> Vec<u8> {
    let bits = pack_bitstream(coded, rx.codec().payload_bits()).unwrap();
    DigitalFrame {
        chain: rx.codec().chain_id(),
        coded: rx.codec().encode_bits(&bits).unwrap(),
    }
    .to_bytes()
}

#[test]
fn truncated_corrupted_and_oversized_bpg_frames_are_dropped_never_a_panic() {
    let pair = Pair::from_config(4, "1/3").unwrap();
    let budget = Budget::PaperCodewords(1);
    let mut rx = DigitalReceiver::new(SchemeId::Digital, pair, budget).unwrap();
    let mut tx = DigitalScheme::new(pair, budget, None, DigitalSource::Bpg).unwrap();
    let image = &images(1)[0];
    // What the leader sends fills the frame; a coarser file leaves room to oversize.
    let sent = ipc_types::digital::unpack_bitstream(&tx.payload(image).unwrap()).unwrap();
    assert!(ipc_types::bpg::is_bpg(&sent));
    let want = follower::digital::decode_source(&sent, ipc_types::IMAGE_SIDE).unwrap();
    let mut clean = Channel::new(ChannelKind::Awgn, 30.0, 1);
    assert!(rx.decode(&frame_of(&rx, &sent), &mut clean).is_ok());
    let good = leader::bpg::encode(&samples(image, 64), 64, 45)
        .unwrap()
        .bytes;
    let capacity = bitstream_capacity(rx.codec().payload_bits());
    assert!(sent.len() <= capacity && good.len() + 3 <= capacity);
    assert!(rx.decode(&frame_of(&rx, &good), &mut clean).is_ok());
    let mut bad: Vec<(String, Vec<u8>)> = Vec::new();
    for n in [5, 9, 12, good.len() / 2, good.len() - 1] {
        bad.push((format!("truncated to {n}"), good[..n].to_vec()));
    }
    let mut long = good.clone();
    long.extend_from_slice(&[0x26, 0x01, 0xaf]);
    bad.push(("3 bytes over".into(), long));
    for at in [4, 5, 6, 8, 9] {
        let mut c = good.clone();
        c[at] ^= 0x5a;
        bad.push((format!("header byte {at} corrupted"), c));
    }
    let mut dropped = 0;
    for (what, coded) in &bad {
        match rx.decode(&frame_of(&rx, coded), &mut clean) {
            Err(e @ DecodeError::Dropped(_)) => {
                assert!(e.to_string().contains("passed its CRC"), "{what}: {e}");
                dropped += 1;
            }
            other => panic!("{what}: {other:?}"),
        }
    }
    assert_eq!(dropped, bad.len());
    // Flipped bits inside the coded slice: a picture (HEVC conceals nothing it cannot parse)
    // or a drop, never a panic or a wrong-sized image.
    for at in (good.len() / 2..good.len()).step_by(3) {
        let mut c = good.clone();
        c[at] ^= 0x10;
        match rx.decode(&frame_of(&rx, &c), &mut clean) {
            Ok(d) => assert_eq!(d.into_image().side, ipc_types::IMAGE_SIDE),
            Err(e) => assert!(e.is_drop(), "{e}"),
        }
    }
    // After all of them the thread's decoder (kept between pictures) still decodes the good
    // file exactly.
    match rx.decode(&frame_of(&rx, &sent), &mut clean) {
        Ok(d) => assert_eq!(d.into_image(), want),
        other => panic!("{other:?}"),
    }
}
