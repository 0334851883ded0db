//! Shared test helpers: proptest strategies for every message type and a
//! bit-exact message comparison (`Message: PartialEq` says NaN != NaN).
#![allow(dead_code)]

use proptest::prelude::*;
use temu_schemas::*;

/// Any f32 bit pattern: NaNs with payloads, infinities, subnormals, -0.0.
pub fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => any::<u32>().prop_map(f32::from_bits),
        1 => prop::sample::select(vec![0.0, -0.0, f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE, f32::MAX, f32::MIN]),
    ]
}

pub fn header() -> impl Strategy<Value = Header> {
    (any::<i64>(), any::<u64>()).prop_map(|(stamp_ns, seq)| Header { stamp_ns, seq })
}

pub fn encoding() -> impl Strategy<Value = ImageEncoding> {
    prop::sample::select(ImageEncoding::ALL.to_vec())
}

/// Valid frames: small raw frames of the exact length, JPEG payloads of any
/// small length with any dimension up to the wire limit.
pub fn image_frame() -> impl Strategy<Value = ImageFrame> {
    let raw = (header(), 0u32..6, 0u32..6, prop::sample::select(vec![ImageEncoding::Rgb8, ImageEncoding::Mono8]))
        .prop_flat_map(|(header, width, height, encoding)| {
            let len = width as usize * height as usize * encoding.bytes_per_pixel().unwrap_or(0);
            prop::collection::vec(any::<u8>(), len).prop_map(move |data| ImageFrame {
                header,
                width,
                height,
                encoding,
                data,
            })
        });
    let jpeg = (
        header(),
        0..=temu_schemas::wire::MAX_IMAGE_DIM,
        0..=temu_schemas::wire::MAX_IMAGE_DIM,
        prop::collection::vec(any::<u8>(), 0..64),
    )
        .prop_map(|(header, width, height, data)| ImageFrame {
            header,
            width,
            height,
            encoding: ImageEncoding::Jpeg,
            data,
        });
    prop_oneof![raw, jpeg]
}

pub fn force_torque() -> impl Strategy<Value = ForceTorque> {
    (header(), [any_f32(), any_f32(), any_f32()], [any_f32(), any_f32(), any_f32()])
        .prop_map(|(header, force, torque)| ForceTorque { header, force, torque })
}

pub fn gripper() -> impl Strategy<Value = GripperState> {
    (header(), any_f32(), any_f32(), any_f32()).prop_map(|(header, width_m, force_n, command_force_n)| GripperState {
        header,
        width_m,
        force_n,
        command_force_n,
    })
}

pub fn joints() -> impl Strategy<Value = JointState> {
    (header(), prop::array::uniform6(any_f32()), prop::array::uniform6(any_f32()))
        .prop_map(|(header, position, velocity)| JointState { header, position, velocity })
}

pub fn phase() -> impl Strategy<Value = Phase> {
    prop::sample::select(Phase::ALL.to_vec())
}

pub fn outcome() -> impl Strategy<Value = Outcome> {
    prop::sample::select(Outcome::ALL.to_vec())
}

pub fn event_kind() -> impl Strategy<Value = EventKind> {
    prop_oneof![
        phase().prop_map(|phase| EventKind::PhaseStart { phase }),
        (phase(), outcome()).prop_map(|(phase, outcome)| EventKind::PhaseOutcome { phase, outcome }),
        (
            any::<Option<bool>>(),
            any::<Option<i64>>(),
            proptest::option::of(any_f32()),
            proptest::option::of(any_f32())
        )
            .prop_map(|(unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable)| {
                EventKind::GroundTruth { unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable }
            }),
        any::<bool>().prop_map(|slipping| EventKind::SlipState { slipping }),
    ]
}

/// Object names: any Unicode up to a length that stays within MAX_NAME_LEN
/// bytes, plus names of exactly MAX_NAME_LEN bytes.
pub fn object_name() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => "\\PC{0,60}",
        1 => "[a-z]{255}",
        1 => Just(String::new()),
    ]
}

pub fn event() -> impl Strategy<Value = EpisodeEvent> {
    (header(), any::<u64>(), object_name(), any_f32(), any::<u8>(), event_kind()).prop_map(
        |(header, episode, object, force_level_n, pose, kind)| EpisodeEvent {
            header,
            episode,
            object,
            force_level_n,
            pose,
            kind,
        },
    )
}

/// A valid message of `stream`.
pub fn message_of(stream: Stream) -> BoxedStrategy<Message> {
    match stream {
        Stream::Tactile => image_frame().prop_map(Message::Tactile).boxed(),
        Stream::Rgb => image_frame().prop_map(Message::Rgb).boxed(),
        Stream::SideCam => image_frame().prop_map(Message::SideCam).boxed(),
        Stream::TopCam => image_frame().prop_map(Message::TopCam).boxed(),
        Stream::ForceTorque => force_torque().prop_map(Message::ForceTorque).boxed(),
        Stream::Gripper => gripper().prop_map(Message::Gripper).boxed(),
        Stream::Joints => joints().prop_map(Message::Joints).boxed(),
        Stream::Events => event().prop_map(Message::Event).boxed(),
    }
}

/// A valid message of any stream.
pub fn message() -> impl Strategy<Value = Message> {
    prop::sample::select(Stream::ALL.to_vec()).prop_flat_map(message_of)
}

fn f32s_same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn kind_same(a: &EventKind, b: &EventKind) -> bool {
    match (a, b) {
        (
            EventKind::GroundTruth {
                unstable: u1,
                slip_onset_ns: s1,
                oracle_p_unstable: o1,
                observable_oracle_p_unstable: v1,
            },
            EventKind::GroundTruth {
                unstable: u2,
                slip_onset_ns: s2,
                oracle_p_unstable: o2,
                observable_oracle_p_unstable: v2,
            },
        ) => {
            u1 == u2
                && s1 == s2
                && o1.map(f32::to_bits) == o2.map(f32::to_bits)
                && v1.map(f32::to_bits) == v2.map(f32::to_bits)
        }
        _ => a == b,
    }
}

/// Equality with floats compared by bits.
pub fn same(a: &Message, b: &Message) -> bool {
    if a.stream() != b.stream() || a.header() != b.header() {
        return false;
    }
    match (a, b) {
        (Message::ForceTorque(x), Message::ForceTorque(y)) => {
            f32s_same(&x.force, &y.force) && f32s_same(&x.torque, &y.torque)
        }
        (Message::Gripper(x), Message::Gripper(y)) => {
            f32s_same(&[x.width_m, x.force_n, x.command_force_n], &[y.width_m, y.force_n, y.command_force_n])
        }
        (Message::Joints(x), Message::Joints(y)) => {
            f32s_same(&x.position, &y.position) && f32s_same(&x.velocity, &y.velocity)
        }
        (Message::Event(x), Message::Event(y)) => {
            x.episode == y.episode
                && x.object == y.object
                && x.force_level_n.to_bits() == y.force_level_n.to_bits()
                && x.pose == y.pose
                && kind_same(&x.kind, &y.kind)
        }
        _ => a.as_image() == b.as_image(),
    }
}

pub fn all_same(a: &[Message], b: &[Message]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(x, y))
}

/// One hand-written message of each stream, with edge values.
pub fn samples(stream: Stream) -> Vec<Message> {
    let h = |seq: u64, stamp_ns: i64| Header { stamp_ns, seq };
    match stream {
        s if s.is_image() => {
            let frames = vec![
                ImageFrame {
                    header: h(0, 0),
                    width: 2,
                    height: 1,
                    encoding: ImageEncoding::Rgb8,
                    data: vec![1, 2, 3, 4, 5, 6],
                },
                ImageFrame {
                    header: h(1, -1),
                    width: 3,
                    height: 2,
                    encoding: ImageEncoding::Mono8,
                    data: vec![0, 255, 7, 8, 9, 10],
                },
                ImageFrame {
                    header: h(2, i64::MAX),
                    width: 640,
                    height: 480,
                    encoding: ImageEncoding::Jpeg,
                    data: vec![0xFF, 0xD8, 0xFF, 0xD9],
                },
                ImageFrame {
                    header: h(u64::MAX, i64::MIN),
                    width: 0,
                    height: 0,
                    encoding: ImageEncoding::Rgb8,
                    data: vec![],
                },
                ImageFrame { header: h(4, 4), width: 1, height: 1, encoding: ImageEncoding::Jpeg, data: vec![] },
            ];
            frames.into_iter().filter_map(|f| Message::image(s, f)).collect()
        }
        Stream::ForceTorque => vec![
            Message::ForceTorque(ForceTorque {
                header: h(0, 10),
                force: [1.0, -2.5, 9.81],
                torque: [0.0, -0.0, 1e-30],
            }),
            Message::ForceTorque(ForceTorque {
                header: h(1, 20),
                force: [f32::NAN, f32::from_bits(0x7FC0_1234), f32::from_bits(0xFF80_0001)],
                torque: [f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE / 2.0],
            }),
        ],
        Stream::Gripper => vec![
            Message::Gripper(GripperState { header: h(0, 0), width_m: 0.085, force_n: 15.0, command_force_n: 15.0 }),
            Message::Gripper(GripperState {
                header: h(1, 1),
                width_m: -0.0,
                force_n: f32::NAN,
                command_force_n: f32::MAX,
            }),
        ],
        Stream::Joints => vec![
            Message::Joints(JointState {
                header: h(0, 0),
                position: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
                velocity: [0.0; 6],
            }),
            Message::Joints(JointState {
                header: h(1, 5),
                position: [f32::NAN, -1.0, 1.0, f32::from_bits(1), 3.14, -3.14],
                velocity: [1.0, 2.0, 3.0, 4.0, 5.0, f32::NEG_INFINITY],
            }),
            Message::Joints(JointState { header: h(2, 9), position: [6.0; 6], velocity: [-6.0; 6] }),
        ],
        Stream::Events => {
            let ev = |seq: u64, object: &str, kind: EventKind| {
                Message::Event(EpisodeEvent {
                    header: h(seq, seq as i64 * 1_000_000),
                    episode: 42,
                    object: object.into(),
                    force_level_n: 40.0,
                    pose: 7,
                    kind,
                })
            };
            vec![
                ev(0, "mug", EventKind::PhaseStart { phase: Phase::Grasping }),
                ev(1, "mug", EventKind::PhaseOutcome { phase: Phase::Stability, outcome: Outcome::Slip }),
                ev(2, "tasse à café ☕", EventKind::PhaseStart { phase: Phase::Done }),
                ev(
                    3,
                    "",
                    EventKind::GroundTruth {
                        unstable: Some(true),
                        slip_onset_ns: Some(-5),
                        oracle_p_unstable: Some(f32::NAN),
                        observable_oracle_p_unstable: Some(0.5),
                    },
                ),
                ev(
                    4,
                    &"x".repeat(MAX_NAME_LEN),
                    EventKind::GroundTruth {
                        unstable: None,
                        slip_onset_ns: None,
                        oracle_p_unstable: None,
                        observable_oracle_p_unstable: None,
                    },
                ),
                ev(
                    5,
                    "box",
                    EventKind::GroundTruth {
                        unstable: Some(false),
                        slip_onset_ns: None,
                        oracle_p_unstable: Some(0.25),
                        observable_oracle_p_unstable: None,
                    },
                ),
                ev(6, "box", EventKind::PhaseOutcome { phase: Phase::Release, outcome: Outcome::Drop }),
            ]
        }
        _ => unreachable!(),
    }
}
