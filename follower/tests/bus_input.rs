//! Bad input on the bus, at the follower: random and adversarial broadcast frames (headers
//! and payloads of every scheme, alone and several taken off the bus at once) through the
//! receive path as the follower runs it, and world states at the extremes of what
//! validation lets through into the sensor model.
//! Nothing may panic; every refused frame says why.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use follower::channel::Channel;
use follower::codec::{decoder_stem, Decoder, DecoderManifest, DECODER_CHANNELS};
use follower::extract::ObstacleFinder;
use follower::scheme::{DecodeError, FrameReceiver, FrameRejection, RawReceiver, ReceiveScheme};
use follower::sensor::{observe, SensorError};
use follower::timing::StageClock;
use ipc_types::broadcast::{pack_bits, SemanticFrame};
use ipc_types::config::ChannelKind;
use ipc_types::digital::DigitalFrame;
use ipc_types::rejections::RejectionKind;
use ipc_types::{
    BroadcastHeader, Footprint, SchemeId, SwarmConfig, WorldState, FORMAT_VERSION, IMAGE_SIDE,
    MAX_BROADCAST_BYTES, MAX_FOLLOWERS, MAX_OBSTACLES,
};
use nalgebra::Vector2;
use proptest::prelude::*;
use std::path::PathBuf;
use std::sync::OnceLock;

/// Values per semantic frame and bits per value of the test codec.
const SYMBOLS: usize = 16;
const BITS: u8 = 4;
const RAW_BYTES: usize = IMAGE_SIDE * IMAGE_SIDE / 8;

/// A codec directory with one untrained decoder (the shipped weights are not the point:
/// what a malformed frame does to the receive path is).
fn codec_dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("follower-bus-input-{}", std::process::id()));
        let vm = VarMap::new();
        Decoder::new(
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
            SYMBOLS,
        )
        .unwrap();
        let manifest = DecoderManifest {
            index: 0,
            receivers: 1,
            symbols: SYMBOLS,
            bits: BITS,
            channels: DECODER_CHANNELS.to_vec(),
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
        };
        nn::store::save(&vm, &manifest, &decoder_stem(&dir, 0)).unwrap();
        dir
    })
}

fn channel(seed: u64) -> Channel {
    Channel::new(ChannelKind::Awgn, 5.0, seed)
}

fn config() -> SwarmConfig {
    SwarmConfig::default_config()
}

/// A well-formed digital frame of `scheme`'s configured chain with arbitrary coded bits.
fn digital_frame(scheme: SchemeId, seed: u64) -> Vec<u8> {
    let rx = follower::digital::DigitalReceiver::from_config(&config(), scheme).unwrap();
    let codec = rx.codec();
    DigitalFrame {
        chain: codec.chain_id(),
        coded: (0..codec.coded_bits())
            .map(|k| (seed.rotate_left(k as u32 % 64) & 1) as u8)
            .collect(),
    }
    .to_bytes()
}

fn finder() -> ObstacleFinder {
    let mut cfg = SwarmConfig::default_config();
    cfg.extraction.method = "components".into();
    ObstacleFinder::from_config(&cfg).unwrap()
}

/// Payloads: random, of the right length for each scheme, or well-formed semantic frames
/// with a wrong bit depth or count.
fn payload() -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..1200),
        proptest::collection::vec(any::<u8>(), RAW_BYTES),
        proptest::collection::vec(any::<u8>(), RAW_BYTES - 1..=RAW_BYTES + 1),
        (1u8..=16, 0usize..40, any::<u64>()).prop_map(|(bits, n, seed)| {
            let values: Vec<f32> = (0..n).map(|k| ((seed >> (k % 64)) as f32).sin()).collect();
            SemanticFrame::from_values(&values, bits).to_bytes()
        }),
        proptest::collection::vec(-1.5f32..1.5, SYMBOLS)
            .prop_map(|v| SemanticFrame::from_values(&v, BITS).to_bytes()),
        (
            prop_oneof![Just(SchemeId::Digital), Just(SchemeId::DigitalList)],
            any::<u64>()
        )
            .prop_map(|(scheme, seed)| digital_frame(scheme, seed)),
        (any::<u64>(), 0usize..40).prop_map(|(seed, cut)| {
            let f = digital_frame(SchemeId::Digital, seed);
            f[..f.len().saturating_sub(cut)].to_vec()
        }),
    ]
}

/// Headers: random, or right but for one field.
fn header() -> impl Strategy<Value = (BroadcastHeader, bool)> {
    (
        prop_oneof![3 => Just(FORMAT_VERSION), 1 => any::<u32>()],
        prop_oneof![
            Just(SchemeId::Raw as u32),
            Just(SchemeId::Semantic as u32),
            Just(SchemeId::Digital as u32),
            Just(SchemeId::DigitalList as u32),
            any::<u32>()
        ],
        prop_oneof![0u64..200, Just(u64::MAX)],
        any::<u64>(),
        prop_oneof![3 => Just(None), 1 => prop_oneof![Just(u32::MAX), any::<u32>()].prop_map(Some)],
    )
        .prop_map(|(format_version, scheme_id, tick, frame_id, len)| {
            let h = BroadcastHeader {
                format_version,
                scheme_id,
                tick,
                frame_id,
                stamp_ns: 0,
                len: len.unwrap_or(0),
                reserved: 0,
            };
            // `None`: the header's length is set from the payload, as the leader's sender does.
            (h, len.is_none())
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(384))]

    #[test]
    fn raw_frames_of_any_bytes_decode_or_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..1200), seed in any::<u64>()) {
        match RawReceiver.decode_image(&bytes, &mut channel(seed)) {
            Ok(img) => {
                prop_assert_eq!(bytes.len(), RAW_BYTES);
                prop_assert_eq!(img.pixels.len(), IMAGE_SIDE * IMAGE_SIDE);
                prop_assert!(img.pixels.iter().all(|p| *p == 0.0 || *p == 1.0));
            }
            Err(e) => {
                prop_assert_ne!(bytes.len(), RAW_BYTES);
                let length_named = matches!(e, DecodeError::Length { got, need: RAW_BYTES, .. } if got == bytes.len());
                prop_assert!(length_named, "{:?}", e);
                prop_assert!(e.to_string().contains("bytes"), "{}", e);
            }
        }
    }

    #[test]
    fn frames_off_the_bus_decode_or_are_refused_naming_why(
        (mut h, set_len) in header(),
        bytes in payload(),
        tick in 0u64..200,
        seed in any::<u64>(),
        configured in prop_oneof![
            Just(SchemeId::Raw),
            Just(SchemeId::Semantic),
            Just(SchemeId::Digital),
            Just(SchemeId::DigitalList)
        ],
    ) {
        if set_len {
            h.len = bytes.len() as u32;
        }
        let mut rx = FrameReceiver::new(configured, codec_dir(), 0, &config()).unwrap();
        let mut ch = channel(seed);
        let checked = rx.check(&h, &bytes, tick);
        let decoded = rx.decode(&h, &bytes, tick, &mut ch, &mut StageClock::new());
        // The check short of decoding refuses what decoding refuses, for the same reason
        // (the test decoder's model never fails); past the check a digital frame may still
        // be lost to the channel.
        match (&checked, &decoded) {
            (Ok(_), Ok(_)) => {}
            (Ok(_), Err(FrameRejection::Decode(d))) if d.is_drop() => {}
            (Err(c), Err(d)) => prop_assert_eq!(c.kind(), d.kind()),
            _ => prop_assert!(false, "check {:?} but decode {:?}", checked, decoded.map(|_| ())),
        }
        match decoded {
            Ok(decoded) => {
                let img = decoded.to_image();
                prop_assert_eq!(h.format_version, FORMAT_VERSION);
                prop_assert_eq!(h.len as usize, bytes.len());
                prop_assert!(h.tick <= tick);
                let scheme = SchemeId::from_wire(h.scheme_id).expect("a known scheme");
                let want = match scheme {
                    SchemeId::Raw => RAW_BYTES,
                    SchemeId::Semantic => 4 + (SYMBOLS * BITS as usize).div_ceil(8),
                    SchemeId::Digital | SchemeId::DigitalList => digital_frame(scheme, 0).len(),
                };
                prop_assert_eq!(bytes.len(), want);
                prop_assert_eq!(img.pixels.len(), IMAGE_SIDE * IMAGE_SIDE);
                prop_assert!(img.pixels.iter().all(|p| p.is_finite()));
                let found = finder().find(&img, &Footprint::new(Vector2::zeros(), 4.0)).unwrap();
                prop_assert!(found.iter().all(|o| o.center.iter().all(|x| x.is_finite())));
            }
            Err(e) => {
                let message = e.to_string();
                let named = match &e {
                    FrameRejection::Header(_) => {
                        message.contains("format version")
                            || message.contains("unknown scheme")
                            || message.contains(&format!("carries {}", bytes.len()))
                    }
                    FrameRejection::TickAhead { frame_tick, .. } => {
                        *frame_tick > tick && message.contains("ahead")
                    }
                    FrameRejection::Decode(DecodeError::Length { got, .. }) => *got == bytes.len(),
                    FrameRejection::Decode(DecodeError::Malformed(m)) => !m.is_empty(),
                    FrameRejection::Decode(DecodeError::Dropped(m)) => m.contains("block"),
                    other => return Err(TestCaseError::fail(format!("unexpected {other:?}"))),
                };
                prop_assert!(named, "{}: {}", e.kind(), message);
                prop_assert!(!e.kind().is_empty());
            }
        }
        // The header's own length check holds for lengths beyond the limit too.
        let huge = BroadcastHeader { len: u32::MAX, ..h };
        prop_assert!(rx.decode(&huge, &bytes, tick, &mut ch, &mut StageClock::new()).is_err());
    }

    #[test]
    fn of_the_frames_taken_at_once_the_newest_good_one_is_picked_and_every_bad_one_counted(
        frames in proptest::collection::vec(
            prop_oneof![
                // Whatever may come off the bus.
                (header(), payload()).prop_map(|((mut h, set_len), bytes)| {
                    if set_len {
                        h.len = bytes.len() as u32;
                    }
                    (h, bytes)
                }),
                // A good raw frame of some tick.
                (0u64..200, proptest::collection::vec(any::<u8>(), RAW_BYTES)).prop_map(|(tick, bytes)| {
                    let h = BroadcastHeader {
                        format_version: FORMAT_VERSION,
                        scheme_id: SchemeId::Raw as u32,
                        tick,
                        len: bytes.len() as u32,
                        ..Default::default()
                    };
                    (h, bytes)
                }),
            ],
            0..12,
        ),
        tick in 0u64..200,
    ) {
        // Frame ids say where each frame was in the order handed out.
        let frames: Vec<(BroadcastHeader, Vec<u8>)> = frames
            .into_iter()
            .enumerate()
            .map(|(k, (h, b))| (BroadcastHeader { frame_id: k as u64, ..h }, b))
            .collect();
        let mut rx = FrameReceiver::new(SchemeId::Semantic, codec_dir(), 0, &config()).unwrap();
        let good: Vec<&(BroadcastHeader, Vec<u8>)> = frames
            .iter()
            .filter(|(h, b)| rx.check(h, b, tick).is_ok())
            .collect();
        let mut rejected = Vec::new();
        let picked = rx.pick(frames.clone(), tick, |e| rejected.push(e.kind()), |_| {});
        prop_assert_eq!(rejected.len(), frames.len() - good.len());
        let newest = good.iter().map(|(h, _)| h.tick).max();
        let last_of_newest = good.iter().rev().find(|(h, _)| Some(h.tick) == newest);
        prop_assert_eq!(
            picked.as_ref().map(|(h, _)| h.frame_id),
            last_of_newest.map(|(h, _)| h.frame_id)
        );
        // What is picked decodes, or (a digital frame of arbitrary coded bits) is lost to
        // the channel.
        if let Some((h, b)) = picked {
            match rx.decode(&h, &b, tick, &mut channel(1), &mut StageClock::new()) {
                Ok(_) => {}
                Err(FrameRejection::Decode(e)) if e.is_drop() => {}
                Err(e) => prop_assert!(false, "picked but refused: {}", e),
            }
        }
    }

    #[test]
    fn states_at_the_extremes_validation_allows_are_observed_without_panic(
        n in 1..=MAX_FOLLOWERS,
        no in 0..=MAX_OBSTACLES,
        values in proptest::collection::vec(
            prop_oneof![
                Just(0.0f64),
                Just(f64::MAX),
                Just(-f64::MAX),
                Just(f64::MIN_POSITIVE),
                Just(1e-300),
                -5.0..5.0f64
            ],
            2 * MAX_FOLLOWERS * 2 + MAX_OBSTACLES * 3 + 2,
        ),
        alive in any::<u64>(),
    ) {
        let mut s = WorldState {
            n_followers: n as u32,
            n_obstacles: no as u32,
            ..Default::default()
        };
        let mut v = values.into_iter();
        let mut next = || v.next().unwrap();
        for i in 0..MAX_FOLLOWERS {
            s.pos[i] = [next(), next()];
            s.vel[i] = [next(), next()];
        }
        for o in s.obstacles.iter_mut() {
            *o = [next(), next(), next().abs()];
        }
        s.target = [next(), next()];
        for i in 0..n {
            s.alive[i] = (alive >> (i % 64) & 1) as u8;
        }
        s.formation_size = s.alive.iter().map(|a| *a as u32).sum();
        prop_assert!(s.validate().is_ok());
        let cfg = SwarmConfig::default_config();
        for id in 0..n {
            match observe(&cfg, &s, id) {
                Ok(o) => prop_assert!(s.is_alive(id) && o.rank < n),
                Err(SensorError::NotAlive { .. }) => prop_assert!(!s.is_alive(id)),
                Err(e) => prop_assert!(false, "{}", e),
            }
        }
    }
}

#[test]
fn the_limit_and_the_schemes_frames_are_as_the_tests_assume() {
    // The raw scheme's frame is one packed image; the header's length limit is far above it.
    assert_eq!(
        pack_bits(&[false; IMAGE_SIDE * IMAGE_SIDE]).len(),
        RAW_BYTES
    );
    const { assert!(RAW_BYTES < MAX_BROADCAST_BYTES) };
}
