//! Bad input on the bus: random and adversarial bytes and headers at every validation and
//! decode path of the wire types (world state, follower action, broadcast header, semantic
//! frame, image frame). Nothing may panic; every rejection names its problem; and each validator accepts
//! exactly what an independent statement of the rules accepts.

use ipc_types::broadcast::{
    unpack_bits, FrameError, SemanticFrame, SemanticFrameError, MAX_LEVEL_BITS,
};
use ipc_types::image_frame::{ImageFrame, IMAGE_PIXELS};
use ipc_types::rejections::RejectionKind;
use ipc_types::IMAGE_SIDE;
use ipc_types::{
    BroadcastHeader, FollowerAction, SchemeId, WorldState, FORMAT_VERSION, MAX_BROADCAST_BYTES,
    MAX_FOLLOWERS, MAX_OBSTACLES,
};
use proptest::prelude::*;

/// Reads a `#[repr(C)]` message field by field from bytes, as a corrupt sample would be
/// read from shared memory (the layouts have no implicit padding).
struct Fields<'a>(&'a [u8]);

impl Fields<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.0.split_at(N);
        self.0 = rest;
        head.try_into().unwrap()
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
}

const STATE_BYTES: usize = std::mem::size_of::<WorldState>();
const ACTION_BYTES: usize = std::mem::size_of::<FollowerAction>();
const HEADER_BYTES: usize = std::mem::size_of::<BroadcastHeader>();

fn state_from_bytes(bytes: &[u8]) -> WorldState {
    let mut f = Fields(bytes);
    let mut s = WorldState {
        format_version: f.u32(),
        n_followers: f.u32(),
        tick: f.u64(),
        stamp_ns: f.u64(),
        scenario_seed: f.u64(),
        formation_size: f.u32(),
        n_obstacles: f.u32(),
        flags: f.u32(),
        reserved: f.u32(),
        ..Default::default()
    };
    s.alive = f.take();
    for p in s.pos.iter_mut().chain(s.vel.iter_mut()) {
        *p = [f.f64(), f.f64()];
    }
    for o in s.obstacles.iter_mut() {
        *o = [f.f64(), f.f64(), f.f64()];
    }
    s.target = [f.f64(), f.f64()];
    assert!(f.0.is_empty(), "every byte of the state read");
    s
}

fn action_from_bytes(bytes: &[u8]) -> FollowerAction {
    let mut f = Fields(bytes);
    let a = FollowerAction {
        format_version: f.u32(),
        id: f.u32(),
        tick: f.u64(),
        stamp_ns: f.u64(),
        accel: [f.f64(), f.f64()],
        mode: f.u32(),
        n_obstacles_seen: f.u32(),
        safety_correction: f.f32(),
        rejected_frames: f.u32(),
        dropped_frames: f.u32(),
        incarnation: f.u32(),
    };
    assert!(f.0.is_empty(), "every byte of the action read");
    a
}

fn image_from_bytes(bytes: &[u8]) -> ImageFrame {
    let mut f = Fields(bytes);
    let img = ImageFrame {
        format_version: f.u32(),
        side: f.u32(),
        follower_id: f.u32(),
        width: f.u32(),
        tick: f.u64(),
        frame_id: f.u64(),
        stamp_ns: f.u64(),
        pixels: f.take(),
    };
    assert!(f.0.is_empty(), "every byte of the image read");
    img
}

fn header_from_bytes(bytes: &[u8]) -> BroadcastHeader {
    let mut f = Fields(bytes);
    let h = BroadcastHeader {
        format_version: f.u32(),
        scheme_id: f.u32(),
        tick: f.u64(),
        frame_id: f.u64(),
        stamp_ns: f.u64(),
        len: f.u32(),
        reserved: f.u32(),
    };
    assert!(f.0.is_empty(), "every byte of the header read");
    h
}

/// The state rules, stated independently of `WorldState::validate`.
fn state_is_valid(s: &WorldState) -> bool {
    let n = s.n_followers as usize;
    let no = s.n_obstacles as usize;
    s.format_version == FORMAT_VERSION
        && n <= MAX_FOLLOWERS
        && no <= MAX_OBSTACLES
        && s.alive[..n].iter().all(|&a| a <= 1)
        && s.alive[n..].iter().all(|&a| a == 0)
        && s.formation_size as usize == s.alive[..n].iter().filter(|&&a| a == 1).count()
        && s.pos[..n]
            .iter()
            .chain(&s.vel[..n])
            .flatten()
            .all(|x| x.is_finite())
        && s.obstacles[..no].iter().flatten().all(|x| x.is_finite())
        && s.obstacles[..no].iter().all(|o| o[2] >= 0.0)
        && s.target.iter().all(|x| x.is_finite())
}

/// Floats a corrupt sample is made of: anything, and the values that break arithmetic.
fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        any::<u64>().prop_map(f64::from_bits),
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(f64::MAX),
        Just(-0.0),
        Just(f64::MIN_POSITIVE / 2.0),
        -10.0..10.0f64,
    ]
}

/// Counts around and far beyond the limits.
fn any_count(limit: usize) -> impl Strategy<Value = u32> {
    prop_oneof![
        0..=limit as u32,
        Just(limit as u32 + 1),
        Just(u32::MAX),
        any::<u32>(),
    ]
}

/// A valid state of `n` followers and `no` obstacles.
fn valid_state() -> impl Strategy<Value = WorldState> {
    (
        0..=MAX_FOLLOWERS,
        0..=MAX_OBSTACLES,
        any::<u64>(),
        any::<u64>(),
    )
        .prop_map(|(n, no, tick, bits)| {
            let mut s = WorldState {
                n_followers: n as u32,
                n_obstacles: no as u32,
                tick,
                target: [3.0, -3.0],
                ..Default::default()
            };
            for i in 0..n {
                s.alive[i] = ((bits >> (i % 64)) & 1) as u8;
                s.pos[i] = [i as f64 * 0.1, -1.0];
                s.vel[i] = [0.5, 0.0];
            }
            s.formation_size = s.alive.iter().filter(|&&a| a == 1).count() as u32;
            for (k, o) in s.obstacles[..no].iter_mut().enumerate() {
                *o = [k as f64 - 3.0, 2.0, 0.25];
            }
            s
        })
}

/// One way to corrupt a state.
#[derive(Debug, Clone)]
enum StateEdit {
    Version(u32),
    Followers(u32),
    Obstacles(u32),
    Alive(usize, u8),
    FormationSize(u32),
    Pos(usize, usize, f64),
    Vel(usize, usize, f64),
    Obstacle(usize, usize, f64),
    Target(usize, f64),
}

/// An index below `live` (the entries a receiver reads) three times in four, else anywhere
/// in the array of `len`.
fn index(live: usize, len: usize) -> impl Strategy<Value = usize> {
    prop_oneof![3 => 0..live.max(1), 1 => 0..len]
}

/// Edits of a state with `n` followers and `no` obstacles.
fn state_edit(n: usize, no: usize) -> impl Strategy<Value = StateEdit> {
    let f = || index(n, MAX_FOLLOWERS);
    prop_oneof![
        prop_oneof![Just(0u32), Just(FORMAT_VERSION + 1), any::<u32>()]
            .prop_map(StateEdit::Version),
        any_count(MAX_FOLLOWERS).prop_map(StateEdit::Followers),
        any_count(MAX_OBSTACLES).prop_map(StateEdit::Obstacles),
        (f(), prop_oneof![Just(0u8), Just(1u8), any::<u8>()])
            .prop_map(|(i, v)| StateEdit::Alive(i, v)),
        any_count(MAX_FOLLOWERS).prop_map(StateEdit::FormationSize),
        (f(), 0..2usize, any_f64()).prop_map(|(i, k, v)| StateEdit::Pos(i, k, v)),
        (f(), 0..2usize, any_f64()).prop_map(|(i, k, v)| StateEdit::Vel(i, k, v)),
        (index(no, MAX_OBSTACLES), 0..3usize, any_f64())
            .prop_map(|(i, k, v)| StateEdit::Obstacle(i, k, v)),
        (0..2usize, any_f64()).prop_map(|(k, v)| StateEdit::Target(k, v)),
    ]
}

/// A valid state and a few edits of it.
fn corrupted_state() -> impl Strategy<Value = (WorldState, Vec<StateEdit>)> {
    valid_state().prop_flat_map(|s| {
        let edits = proptest::collection::vec(
            state_edit(s.n_followers as usize, s.n_obstacles as usize),
            1..4,
        );
        (Just(s), edits)
    })
}

fn apply(s: &mut WorldState, e: &StateEdit) {
    match *e {
        StateEdit::Version(v) => s.format_version = v,
        StateEdit::Followers(n) => s.n_followers = n,
        StateEdit::Obstacles(n) => s.n_obstacles = n,
        StateEdit::Alive(i, v) => s.alive[i] = v,
        StateEdit::FormationSize(n) => s.formation_size = n,
        StateEdit::Pos(i, k, v) => s.pos[i][k] = v,
        StateEdit::Vel(i, k, v) => s.vel[i][k] = v,
        StateEdit::Obstacle(i, k, v) => s.obstacles[i][k] = v,
        StateEdit::Target(k, v) => s.target[k] = v,
    }
}

/// What the message of a rejection of each kind must name.
fn names_its_problem(kind: &str, message: &str) -> bool {
    let needle = match kind {
        "version" => "format version",
        "counts" => "counts out of range",
        "alive mask" => "alive mask",
        "formation size" => "formation size",
        "non-finite pos" => "non-finite value in pos",
        "non-finite vel" => "non-finite value in vel",
        "non-finite obstacles" => "non-finite value in obstacles",
        "non-finite target" => "non-finite value in target",
        "obstacle radius" => "radius",
        "id" => "follower id",
        "non-finite" => "non-finite",
        "unknown scheme" => "unknown scheme",
        "length" => "bytes",
        "semantic too short" => "too short",
        "semantic too long" => "too long",
        "semantic bits" => "bits per value",
        "side" => "not the leader",
        "width" => "pixels wide",
        _ => return false,
    };
    message.contains(needle)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2048))]

    /// An image frame from random bytes (its header fields drawn near the limits) is
    /// accepted exactly when the rules say, and a valid one's pixels are in bounds.
    #[test]
    fn image_frames_with_any_header_are_checked(
        mut bytes in proptest::collection::vec(any::<u8>(), 40 + IMAGE_PIXELS),
        version in prop_oneof![Just(FORMAT_VERSION), any::<u32>()],
        side in prop_oneof![0u32..3, any::<u32>()],
        id in prop_oneof![0u32..70, any::<u32>()],
        width in prop_oneof![0u32..70, any::<u32>()],
    ) {
        bytes[..4].copy_from_slice(&version.to_le_bytes());
        bytes[4..8].copy_from_slice(&side.to_le_bytes());
        bytes[8..12].copy_from_slice(&id.to_le_bytes());
        bytes[12..16].copy_from_slice(&width.to_le_bytes());
        let img = image_from_bytes(&bytes);
        let valid = version == FORMAT_VERSION
            && side <= 1
            && (id as usize) < MAX_FOLLOWERS
            && width >= 1
            && width as usize <= IMAGE_SIDE;
        match img.validate() {
            Ok(()) => {
                prop_assert!(valid);
                prop_assert_eq!(img.image().len(), (width * width) as usize);
            }
            Err(e) => {
                prop_assert!(!valid);
                prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}", e);
            }
        }
    }

    #[test]
    fn random_bytes_as_a_world_state_never_panic(bytes in proptest::collection::vec(any::<u8>(), STATE_BYTES)) {
        let mut s = state_from_bytes(&bytes);
        prop_assert_eq!(s.validate().is_ok(), state_is_valid(&s));
        // The same garbage behind the right version: now the other checks must hold.
        s.format_version = FORMAT_VERSION;
        match s.validate() {
            Ok(()) => prop_assert!(state_is_valid(&s)),
            Err(e) => {
                prop_assert!(!state_is_valid(&s));
                prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}: {}", e.kind(), e);
            }
        }
    }

    #[test]
    fn corrupted_world_states_are_refused_naming_the_problem((base, edits) in corrupted_state()) {
        prop_assert!(base.validate().is_ok());
        let mut s = base;
        for e in &edits {
            apply(&mut s, e);
        }
        match s.validate() {
            Ok(()) => prop_assert!(state_is_valid(&s), "accepted {:?}", edits),
            Err(e) => {
                prop_assert!(!state_is_valid(&s), "refused a valid state: {}", e);
                prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}: {}", e.kind(), e);
            }
        }
        // Accepted states are safe to read as the receivers do.
        if s.validate().is_ok() {
            prop_assert_eq!(s.alive_ids().count() as u32, s.formation_size);
        }
    }

    #[test]
    fn random_and_corrupted_actions_are_refused_naming_the_problem(
        bytes in proptest::collection::vec(any::<u8>(), ACTION_BYTES),
        right_version in any::<bool>(),
        id in any_count(MAX_FOLLOWERS),
        accel in (any_f64(), any_f64()),
        correction in prop_oneof![any::<u32>().prop_map(f32::from_bits), Just(f32::NAN), Just(0.5f32)],
        n_followers in any_count(MAX_FOLLOWERS),
    ) {
        let mut a = action_from_bytes(&bytes);
        if right_version {
            a.format_version = FORMAT_VERSION;
            a.id = id;
            a.accel = [accel.0, accel.1];
            a.safety_correction = correction;
        }
        let valid = a.format_version == FORMAT_VERSION
            && a.id < n_followers
            && (a.id as usize) < MAX_FOLLOWERS
            && a.accel.iter().all(|x| x.is_finite())
            && a.safety_correction.is_finite();
        match a.validate(n_followers) {
            Ok(()) => prop_assert!(valid),
            Err(e) => {
                prop_assert!(!valid);
                prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}: {}", e.kind(), e);
            }
        }
    }

    #[test]
    fn broadcast_headers_with_any_length_version_or_scheme_are_checked(
        bytes in proptest::collection::vec(any::<u8>(), HEADER_BYTES),
        right_version in any::<bool>(),
        scheme in prop_oneof![Just(1u32), Just(2u32), Just(0u32), any::<u32>()],
        len in prop_oneof![0..=MAX_BROADCAST_BYTES as u32 + 1, Just(u32::MAX), any::<u32>()],
        payload_len in prop_oneof![0..=MAX_BROADCAST_BYTES + 1, Just(usize::MAX), any::<usize>()],
        len_matches in any::<bool>(),
    ) {
        let mut h = header_from_bytes(&bytes);
        if right_version {
            h.format_version = FORMAT_VERSION;
            h.scheme_id = scheme;
            h.len = len;
        }
        let payload_len = if len_matches { h.len as usize } else { payload_len };
        let expected = if h.format_version != FORMAT_VERSION {
            Err("version")
        } else if h.len as usize != payload_len || payload_len > MAX_BROADCAST_BYTES {
            Err("length")
        } else {
            SchemeId::from_wire(h.scheme_id).ok_or("unknown scheme")
        };
        let got = h.validate(payload_len);
        match (&got, expected) {
            (Ok(s), Ok(want)) => prop_assert_eq!(*s, want),
            (Err(e), Err(kind)) => {
                prop_assert_eq!(e.kind(), kind);
                prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}", e);
            }
            _ => prop_assert!(false, "{:?}: got {:?}, expected {:?}", h, got, expected),
        }
    }

    #[test]
    fn random_bytes_as_a_semantic_frame_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        check_semantic(&bytes)?;
    }

    #[test]
    fn semantic_frames_with_adversarial_preambles_are_checked(
        bits in prop_oneof![0u8..=MAX_LEVEL_BITS + 1, Just(255u8)],
        count in prop_oneof![0u16..300, Just(u16::MAX)],
        reserved in any::<u8>(),
        // How far the body is from what the preamble announces, in bytes.
        off_by in -3i64..=3,
        fill in any::<u8>(),
    ) {
        let need = (count as usize * bits as usize).div_ceil(8) as i64;
        let body = (need + off_by).clamp(0, 70_000) as usize;
        let mut bytes = vec![bits, reserved];
        bytes.extend_from_slice(&count.to_le_bytes());
        bytes.extend(std::iter::repeat_n(fill, body));
        check_semantic(&bytes)?;
    }

    #[test]
    fn unpacking_never_reads_past_the_end(bytes in proptest::collection::vec(any::<u8>(), 0..100), n in 0usize..2000) {
        match unpack_bits(&bytes, n) {
            Some(bits) => prop_assert!(bits.len() == n && n <= bytes.len() * 8),
            None => prop_assert!(n > bytes.len() * 8),
        }
    }
}

/// A semantic payload is accepted exactly when its preamble's bit depth is allowed and its
/// length is what the preamble announces; what is accepted re-encodes to the same values.
fn check_semantic(bytes: &[u8]) -> Result<(), TestCaseError> {
    let announced = (bytes.len() >= 4).then(|| {
        let bits = bytes[0] as usize;
        let n = u16::from_le_bytes([bytes[2], bytes[3]]) as usize;
        (bits, 4 + (n * bits).div_ceil(8))
    });
    match SemanticFrame::from_bytes(bytes) {
        Ok(f) => {
            let (bits, need) = announced.expect("accepted frames have a preamble");
            prop_assert!((1..=MAX_LEVEL_BITS as usize).contains(&bits) && bytes.len() == need);
            prop_assert!(f.indices.iter().all(|&i| (i as u32) < 1 << f.bits));
            prop_assert!(f.values().iter().all(|v| v.is_finite() && v.abs() <= 1.0));
            let again = SemanticFrame::from_bytes(&f.to_bytes());
            prop_assert_eq!(again, Ok(f));
        }
        Err(e) => {
            match (&e, announced) {
                (SemanticFrameError::TooShort { .. }, None) => {}
                (SemanticFrameError::Bits(b), Some((bits, _))) => {
                    prop_assert_eq!(*b as usize, bits);
                    prop_assert!(bits == 0 || bits > MAX_LEVEL_BITS as usize);
                }
                (SemanticFrameError::TooShort { got, need }, Some((_, want))) => {
                    prop_assert!(*got < *need && *need == want)
                }
                (SemanticFrameError::TooLong { got, need }, Some((_, want))) => {
                    prop_assert!(*got > *need && *need == want)
                }
                _ => prop_assert!(false, "unexpected {:?}", e),
            }
            prop_assert!(names_its_problem(e.kind(), &e.to_string()), "{}", e);
        }
    }
    Ok(())
}

#[test]
fn every_error_kind_has_a_name_its_message_matches() {
    let cases: Vec<Box<dyn RejectionKind>> = vec![
        Box::new(FrameError::Version { got: 9 }),
        Box::new(FrameError::UnknownScheme(9)),
        Box::new(FrameError::Length {
            header: u32::MAX,
            actual: 3,
        }),
        Box::new(SemanticFrameError::Bits(0)),
    ];
    for e in cases {
        assert!(names_its_problem(e.kind(), &e.to_string()), "{}", e);
    }
}
