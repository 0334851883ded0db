//! Wire encoding: round trips, the documented byte layout, and decoding of
//! hostile input (random, truncated, mutated, oversized).

mod common;

use std::time::{Duration, Instant};

use common::*;
use proptest::prelude::*;
use temu_schemas::wire::{self, DecodeError, MAGIC, MAX_IMAGE_BYTES, MAX_IMAGE_DIM};
use temu_schemas::*;

fn prefix(stream: Stream) -> Vec<u8> {
    let mut b = MAGIC.to_vec();
    b.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    b.push(stream.tag());
    b.push(0);
    b
}

/// Prefix and a zero header: the start of every hand-made encoding below.
fn start(stream: Stream) -> Vec<u8> {
    let mut b = prefix(stream);
    b.extend_from_slice(&[0; 16]);
    b
}

fn image_head(width: u32, height: u32, encoding: u8, len: u32) -> Vec<u8> {
    let mut b = start(Stream::Rgb);
    b.extend_from_slice(&width.to_le_bytes());
    b.extend_from_slice(&height.to_le_bytes());
    b.push(encoding);
    b.extend_from_slice(&len.to_le_bytes());
    b
}

fn event_msg(object: &str, kind: EventKind) -> Message {
    Message::Event(EpisodeEvent {
        header: Header { stamp_ns: 1, seq: 2 },
        episode: 3,
        object: object.into(),
        force_level_n: 5.0,
        pose: 6,
        kind,
    })
}

fn assert_round_trip(m: &Message) {
    let bytes = wire::encode(m);
    assert_eq!(bytes.len(), wire::encoded_len(m), "encoded_len of {m:?}");
    assert_eq!(wire::validate(m), Ok(()));
    assert_eq!(wire::peek_stream(&bytes), Ok(m.stream()));
    let back = wire::decode(&bytes).unwrap_or_else(|e| panic!("decode of {m:?}: {e}"));
    assert!(same(m, &back), "{m:?} came back as {back:?}");
}

// ---------------------------------------------------------------------------
// Round trips and layout

#[test]
fn samples_of_every_stream_round_trip() {
    for s in Stream::ALL {
        for m in samples(s) {
            assert_round_trip(&m);
        }
    }
}

#[test]
fn encode_into_appends() {
    let m = &samples(Stream::Gripper)[0];
    let mut out = b"xyz".to_vec();
    wire::encode_into(m, &mut out);
    assert_eq!(&out[..3], b"xyz");
    assert_eq!(&out[3..], wire::encode(m).as_slice());
}

#[test]
fn force_torque_layout_is_as_documented() {
    let m = Message::ForceTorque(ForceTorque {
        header: Header { stamp_ns: -2, seq: 0x0102_0304_0506_0708 },
        force: [1.0, 2.0, 3.0],
        torque: [-1.0, f32::from_bits(0x7FC0_0001), 0.0],
    });
    let mut want = vec![b'T', b'M', 1, 0, 5, 0];
    want.extend_from_slice(&[0xFE, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF]);
    want.extend_from_slice(&[8, 7, 6, 5, 4, 3, 2, 1]);
    for bits in [0x3F80_0000u32, 0x4000_0000, 0x4040_0000, 0xBF80_0000, 0x7FC0_0001, 0] {
        want.extend_from_slice(&bits.to_le_bytes());
    }
    assert_eq!(wire::encode(&m), want);
    assert_eq!(want.len(), 6 + 16 + 24);
}

#[test]
fn image_layout_is_as_documented() {
    let m = Message::TopCam(ImageFrame {
        header: Header { stamp_ns: 0, seq: 0 },
        width: 2,
        height: 1,
        encoding: ImageEncoding::Mono8,
        data: vec![0xAA, 0xBB],
    });
    let mut want = prefix(Stream::TopCam);
    want.extend_from_slice(&[0; 16]);
    want.extend_from_slice(&[2, 0, 0, 0, 1, 0, 0, 0, 2, 2, 0, 0, 0, 0xAA, 0xBB]);
    assert_eq!(wire::encode(&m), want);
}

#[test]
fn event_layout_is_as_documented() {
    let gt =
        event_msg("ab", EventKind::GroundTruth { unstable: None, slip_onset_ns: Some(-1), oracle_p_unstable: None, observable_oracle_p_unstable: None });
    let mut want = prefix(Stream::Events);
    want.extend_from_slice(&1i64.to_le_bytes());
    want.extend_from_slice(&2u64.to_le_bytes());
    want.extend_from_slice(&3u64.to_le_bytes());
    want.extend_from_slice(&[2, b'a', b'b']);
    want.extend_from_slice(&5.0f32.to_le_bytes());
    want.extend_from_slice(&[6, 3, 255, 1]);
    want.extend_from_slice(&(-1i64).to_le_bytes());
    want.push(0);
    assert_eq!(wire::encode(&gt), want);

    // Oracle flags: bit 0 full, bit 1 observable, values in that order.
    let both = event_msg(
        "",
        EventKind::GroundTruth {
            unstable: Some(true),
            slip_onset_ns: None,
            oracle_p_unstable: Some(0.75),
            observable_oracle_p_unstable: Some(0.5),
        },
    );
    let bytes = wire::encode(&both);
    let tail = &bytes[bytes.len() - 12..];
    assert_eq!(&tail[..4], &[3, 1, 0, 3], "kind, unstable, onset flag, oracle flags");
    assert_eq!(&tail[4..8], &0.75f32.to_le_bytes());
    assert_eq!(&tail[8..], &0.5f32.to_le_bytes());
    assert_eq!(wire::decode(&bytes).unwrap(), both);
    let only_observable = event_msg(
        "",
        EventKind::GroundTruth {
            unstable: None,
            slip_onset_ns: None,
            oracle_p_unstable: None,
            observable_oracle_p_unstable: Some(0.25),
        },
    );
    let bytes = wire::encode(&only_observable);
    assert_eq!(&bytes[bytes.len() - 5..], &[2, 0, 0, 0x80, 0x3E]);
    assert_eq!(wire::decode(&bytes).unwrap(), only_observable);
    // Any other flag bit is refused, not skipped.
    let mut bad = wire::encode(&only_observable);
    let at = bad.len() - 5;
    bad[at] = 6;
    assert!(matches!(wire::decode(&bad), Err(DecodeError::InvalidEnum { field: "event.oracle_flags", value: 6 })));

    // Slip state: kind 4, then 0 or 1; anything else is refused.
    for (slipping, byte) in [(false, 0u8), (true, 1)] {
        let m = event_msg("", EventKind::SlipState { slipping });
        let bytes = wire::encode(&m);
        assert_eq!(bytes.len(), wire::encoded_len(&m));
        assert_eq!(&bytes[bytes.len() - 2..], &[4, byte]);
        assert_eq!(wire::decode(&bytes).unwrap(), m);
    }
    let mut bad = wire::encode(&event_msg("", EventKind::SlipState { slipping: true }));
    *bad.last_mut().unwrap() = 2;
    assert!(matches!(wire::decode(&bad), Err(DecodeError::InvalidEnum { field: "event.slipping", value: 2 })));

    let po = event_msg("", EventKind::PhaseOutcome { phase: Phase::Stability, outcome: Outcome::Drop });
    let bytes = wire::encode(&po);
    // episode, empty name, force 5.0, pose 6, kind 2, phase 3 (stability), outcome 2 (drop)
    let mut tail = 3u64.to_le_bytes().to_vec();
    tail.extend_from_slice(&[0, 0, 0, 0xA0, 0x40, 6, 2, 3, 2]);
    assert_eq!(&bytes[6 + 16..], tail.as_slice());
}

// ---------------------------------------------------------------------------
// Specific rejections

#[test]
fn empty_and_short_prefixes_are_truncated() {
    assert_eq!(wire::decode(&[]), Err(DecodeError::Truncated { needed: 2, available: 0, field: "magic" }));
    assert_eq!(wire::peek_stream(b"T"), Err(DecodeError::Truncated { needed: 2, available: 1, field: "magic" }));
    assert_eq!(wire::peek_stream(b"TM\x01"), Err(DecodeError::Truncated { needed: 2, available: 1, field: "version" }));
    assert_eq!(
        wire::peek_stream(b"TM\x01\x00\x05"),
        Err(DecodeError::Truncated { needed: 1, available: 0, field: "flags" })
    );
}

#[test]
fn peek_stream_reads_only_the_prefix() {
    for s in Stream::ALL {
        assert_eq!(wire::peek_stream(&prefix(s)), Ok(s));
        let full = wire::encode(&samples(s)[0]);
        assert_eq!(wire::peek_stream(&full[..6]), Ok(s));
    }
}

#[test]
fn wrong_magic_version_stream_and_flags_are_rejected() {
    let good = wire::encode(&samples(Stream::Joints)[0]);
    let patched = |i: usize, v: u8| {
        let mut b = good.clone();
        b[i] = v;
        b
    };
    assert_eq!(wire::decode(&patched(0, b'X')), Err(DecodeError::BadMagic { found: *b"XM" }));
    assert_eq!(wire::decode(&patched(1, b't')), Err(DecodeError::BadMagic { found: *b"Tt" }));
    assert_eq!(wire::decode(&patched(2, 2)), Err(DecodeError::UnsupportedVersion(2)));
    assert_eq!(wire::decode(&patched(3, 1)), Err(DecodeError::UnsupportedVersion(0x0101)));
    assert_eq!(wire::decode(&patched(2, 0)), Err(DecodeError::UnsupportedVersion(0)));
    assert_eq!(wire::decode(&patched(4, 0)), Err(DecodeError::UnknownStream(0)));
    assert_eq!(wire::decode(&patched(4, 9)), Err(DecodeError::UnknownStream(9)));
    assert_eq!(wire::decode(&patched(5, 1)), Err(DecodeError::NonZeroFlags(1)));
    assert_eq!(wire::peek_stream(&patched(2, 2)), Err(DecodeError::UnsupportedVersion(2)));
    assert_eq!(wire::peek_stream(&patched(5, 0x80)), Err(DecodeError::NonZeroFlags(0x80)));
}

#[test]
fn a_valid_body_under_another_stream_tag_is_rejected() {
    // A joints body (48 bytes) is not a gripper body (12 bytes).
    let mut b = wire::encode(&samples(Stream::Joints)[0]);
    b[4] = Stream::Gripper.tag();
    assert_eq!(wire::decode(&b), Err(DecodeError::TrailingBytes(36)));
    b[4] = Stream::ForceTorque.tag();
    assert_eq!(wire::decode(&b), Err(DecodeError::TrailingBytes(24)));
}

#[test]
fn trailing_bytes_are_rejected() {
    for s in Stream::ALL {
        for m in samples(s) {
            let mut b = wire::encode(&m);
            b.push(0);
            assert_eq!(wire::decode(&b), Err(DecodeError::TrailingBytes(1)), "{m:?}");
            b.extend_from_slice(&[1, 2, 3]);
            assert_eq!(wire::decode(&b), Err(DecodeError::TrailingBytes(4)));
        }
    }
}

#[test]
fn oversized_declared_image_length_fails_fast() {
    let mut b = image_head(1, 1, ImageEncoding::Jpeg.tag(), u32::MAX);
    b.extend_from_slice(&[0; 8]);
    let t = Instant::now();
    for _ in 0..10_000 {
        assert_eq!(
            wire::decode(&b),
            Err(DecodeError::TooLarge { field: "image.data", len: u32::MAX as usize, max: MAX_IMAGE_BYTES })
        );
    }
    // Allowed by the limit but not present: truncated, nothing allocated.
    let mut b = image_head(1, 1, ImageEncoding::Jpeg.tag(), MAX_IMAGE_BYTES as u32);
    b.extend_from_slice(&[0; 8]);
    for _ in 0..10_000 {
        assert_eq!(
            wire::decode(&b),
            Err(DecodeError::Truncated { needed: MAX_IMAGE_BYTES, available: 8, field: "image.data" })
        );
    }
    // 20 000 64-MiB allocations and copies would take far longer than this.
    assert!(t.elapsed() < Duration::from_secs(2), "took {:?}", t.elapsed());
}

#[test]
fn image_limits_are_enforced() {
    let dim = MAX_IMAGE_DIM + 1;
    assert_eq!(
        wire::decode(&image_head(dim, 1, 3, 0)),
        Err(DecodeError::TooLarge { field: "image.width", len: dim as usize, max: MAX_IMAGE_DIM as usize })
    );
    assert_eq!(
        wire::decode(&image_head(1, u32::MAX, 3, 0)),
        Err(DecodeError::TooLarge { field: "image.height", len: u32::MAX as usize, max: MAX_IMAGE_DIM as usize })
    );
    // Maximum raw size (8192² × 3) is over the byte limit: rejected on the length, not the mismatch.
    let len = MAX_IMAGE_DIM * MAX_IMAGE_DIM * 3;
    assert_eq!(
        wire::decode(&image_head(MAX_IMAGE_DIM, MAX_IMAGE_DIM, 1, len)),
        Err(DecodeError::TooLarge { field: "image.data", len: len as usize, max: MAX_IMAGE_BYTES })
    );
    let mut b = image_head(2, 2, ImageEncoding::Rgb8.tag(), 4);
    b.extend_from_slice(&[0; 4]);
    assert_eq!(
        wire::decode(&b),
        Err(DecodeError::ImageSizeMismatch {
            width: 2,
            height: 2,
            encoding: ImageEncoding::Rgb8,
            expected: 12,
            found: 4
        })
    );
    assert_eq!(
        wire::decode(&image_head(1, 1, 0, 0)),
        Err(DecodeError::InvalidEnum { field: "image.encoding", value: 0 })
    );
    assert_eq!(
        wire::decode(&image_head(1, 1, 4, 0)),
        Err(DecodeError::InvalidEnum { field: "image.encoding", value: 4 })
    );
    // Dimensions at the limit are fine for a JPEG.
    let m = Message::Rgb(ImageFrame {
        header: Header::default(),
        width: MAX_IMAGE_DIM,
        height: MAX_IMAGE_DIM,
        encoding: ImageEncoding::Jpeg,
        data: vec![1, 2, 3],
    });
    assert_round_trip(&m);
}

/// Event bytes up to and including the kind tag, for a one-letter object.
fn event_head(kind: u8) -> Vec<u8> {
    let mut b = start(Stream::Events);
    b.extend_from_slice(&7u64.to_le_bytes());
    b.extend_from_slice(&[1, b'o']);
    b.extend_from_slice(&15.0f32.to_le_bytes());
    b.push(3);
    b.push(kind);
    b
}

#[test]
fn event_tags_and_flags_are_strict() {
    let with = |kind: u8, rest: &[u8]| {
        let mut b = event_head(kind);
        b.extend_from_slice(rest);
        wire::decode(&b)
    };
    let bad = |field, value| Err(DecodeError::InvalidEnum { field, value });
    assert_eq!(with(0, &[]), bad("event.kind", 0));
    assert_eq!(with(5, &[]), bad("event.kind", 5));
    assert_eq!(with(4, &[2]), bad("event.slipping", 2));
    assert_eq!(with(1, &[0]), bad("event.phase", 0));
    assert_eq!(with(1, &[7]), bad("event.phase", 7));
    assert_eq!(with(2, &[1, 3]), bad("event.outcome", 3));
    assert_eq!(with(3, &[2, 0, 0]), bad("event.unstable", 2));
    assert_eq!(with(3, &[254, 0, 0]), bad("event.unstable", 254));
    assert_eq!(with(3, &[0, 2, 0]), bad("event.slip_onset_flag", 2));
    assert_eq!(with(3, &[0, 0, 255]), bad("event.oracle_flags", 255));
    assert_eq!(with(3, &[0, 0, 4]), bad("event.oracle_flags", 4));
    // Absent options carry no value bytes.
    assert!(with(3, &[255, 0, 0]).is_ok());
    assert_eq!(with(3, &[255, 0, 0, 0]), Err(DecodeError::TrailingBytes(1)));
    assert!(with(1, &[6]).is_ok());
    assert!(with(2, &[1, 0]).is_ok());
}

#[test]
fn event_names_must_be_utf8() {
    let mut b = start(Stream::Events);
    b.extend_from_slice(&7u64.to_le_bytes());
    b.extend_from_slice(&[2, 0xC3, 0x28]);
    b.extend_from_slice(&15.0f32.to_le_bytes());
    b.extend_from_slice(&[3, 1, 1]);
    assert_eq!(wire::decode(&b), Err(DecodeError::InvalidUtf8 { field: "event.object" }));
    // A name length past the input is truncation, not a giant allocation.
    let mut b = start(Stream::Events);
    b.extend_from_slice(&7u64.to_le_bytes());
    b.extend_from_slice(&[255, b'a']);
    assert_eq!(wire::decode(&b), Err(DecodeError::Truncated { needed: 255, available: 1, field: "event.object" }));
}

#[test]
fn invalid_messages_validate_err_and_their_encoding_is_rejected() {
    let long = "é".repeat(MAX_NAME_LEN); // 2 bytes per char
    let invalid = [
        (
            event_msg(&long, EventKind::PhaseStart { phase: Phase::Pose }),
            DecodeError::TooLarge { field: "event.object", len: 2 * MAX_NAME_LEN, max: MAX_NAME_LEN },
        ),
        (
            Message::Rgb(ImageFrame {
                header: Header::default(),
                width: 2,
                height: 2,
                encoding: ImageEncoding::Mono8,
                data: vec![0; 3],
            }),
            DecodeError::ImageSizeMismatch {
                width: 2,
                height: 2,
                encoding: ImageEncoding::Mono8,
                expected: 4,
                found: 3,
            },
        ),
        (
            Message::Tactile(ImageFrame {
                header: Header::default(),
                width: MAX_IMAGE_DIM + 1,
                height: 1,
                encoding: ImageEncoding::Jpeg,
                data: vec![],
            }),
            DecodeError::TooLarge {
                field: "image.width",
                len: MAX_IMAGE_DIM as usize + 1,
                max: MAX_IMAGE_DIM as usize,
            },
        ),
        (
            Message::SideCam(ImageFrame {
                header: Header::default(),
                width: 1,
                height: 1,
                encoding: ImageEncoding::Jpeg,
                data: vec![0; MAX_IMAGE_BYTES + 1],
            }),
            DecodeError::TooLarge { field: "image.data", len: MAX_IMAGE_BYTES + 1, max: MAX_IMAGE_BYTES },
        ),
    ];
    for (m, why) in invalid {
        assert_eq!(wire::validate(&m), Err(why));
        let bytes = wire::encode(&m);
        assert_eq!(bytes.len(), wire::encoded_len(&m));
        assert_eq!(wire::decode(&bytes), Err(DecodeError::NonZeroFlags(wire::INVALID_FLAGS)));
    }
}

#[test]
fn errors_display_their_context() {
    let e = DecodeError::Truncated { needed: 4, available: 1, field: "image.width" };
    assert_eq!(e.to_string(), "truncated message: image.width needs 4 bytes, 1 left");
    assert!(DecodeError::BadMagic { found: *b"XY" }.to_string().contains("TM"));
    assert!(DecodeError::UnsupportedVersion(9).to_string().contains('9'));
}

// ---------------------------------------------------------------------------
// Properties

/// A valid 6-byte prefix for an arbitrary stream, so that random bodies get
/// past the prefix checks and exercise the body decoders.
fn valid_prefix() -> impl Strategy<Value = Vec<u8>> {
    prop::sample::select(Stream::ALL.to_vec()).prop_map(prefix)
}

/// Decoding is canonical: whatever decodes re-encodes to the same bytes.
/// And the recorder's cheap [`wire::check`] accepts exactly what `decode`
/// accepts, failing with the same error.
fn check_decode(bytes: &[u8]) -> Result<(), TestCaseError> {
    let decoded = wire::decode(bytes);
    prop_assert_eq!(wire::check(bytes), decoded.as_ref().map(|m| (m.stream(), *m.header())).map_err(|e| e.clone()));
    if let Ok(m) = decoded {
        prop_assert_eq!(wire::encode(&m), bytes.to_vec());
        prop_assert_eq!(wire::validate(&m), Ok(()));
    }
    Ok(())
}

proptest! {
    #[test]
    fn prop_round_trip(m in message()) {
        let bytes = wire::encode(&m);
        prop_assert_eq!(bytes.len(), wire::encoded_len(&m));
        prop_assert_eq!(wire::peek_stream(&bytes), Ok(m.stream()));
        let back = wire::decode(&bytes);
        prop_assert!(back.as_ref().is_ok_and(|b| same(&m, b)), "{:?} -> {:?}", m, back);
    }

    #[test]
    fn prop_random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        check_decode(&bytes)?;
        let _ = wire::peek_stream(&bytes);
    }

    #[test]
    fn prop_random_bodies_never_panic(p in valid_prefix(), body in prop::collection::vec(any::<u8>(), 0..128)) {
        let mut bytes = p;
        bytes.extend_from_slice(&body);
        check_decode(&bytes)?;
    }

    #[test]
    fn prop_every_strict_prefix_is_truncated(m in message()) {
        let bytes = wire::encode(&m);
        check_decode(&bytes)?;
        for n in 0..bytes.len() {
            check_decode(&bytes[..n])?;
            let r = wire::decode(&bytes[..n]);
            prop_assert!(matches!(r, Err(DecodeError::Truncated { .. })), "prefix {} of {:?}: {:?}", n, m, r);
        }
    }

    #[test]
    fn prop_mutations_never_panic(
        m in message(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..4), 1..6),
    ) {
        let mut bytes = wire::encode(&m);
        for (at, value, op) in edits {
            match op {
                // overwrite, flip bits, insert, delete
                0 if !bytes.is_empty() => { let i = at.index(bytes.len()); bytes[i] = value; }
                1 if !bytes.is_empty() => { let i = at.index(bytes.len()); bytes[i] ^= value | 1; }
                2 => { let i = at.index(bytes.len() + 1); bytes.insert(i, value); }
                _ if !bytes.is_empty() => { let i = at.index(bytes.len()); bytes.remove(i); }
                _ => {}
            }
        }
        check_decode(&bytes)?;
    }

    #[test]
    fn prop_trailing_bytes_rejected(m in message(), extra in prop::collection::vec(any::<u8>(), 1..16)) {
        let mut bytes = wire::encode(&m);
        bytes.extend_from_slice(&extra);
        prop_assert_eq!(wire::decode(&bytes), Err(DecodeError::TrailingBytes(extra.len())));
        check_decode(&bytes)?;
    }

    #[test]
    fn prop_wrong_version_or_magic_rejected(m in message(), version in any::<u16>(), magic in any::<[u8; 2]>()) {
        let bytes = wire::encode(&m);
        let mut v = bytes.clone();
        v[2..4].copy_from_slice(&version.to_le_bytes());
        if version == SCHEMA_VERSION {
            prop_assert!(wire::decode(&v).is_ok());
        } else {
            prop_assert_eq!(wire::decode(&v), Err(DecodeError::UnsupportedVersion(version)));
        }
        let mut g = bytes;
        g[..2].copy_from_slice(&magic);
        if magic == MAGIC {
            prop_assert!(wire::decode(&g).is_ok());
        } else {
            prop_assert_eq!(wire::decode(&g), Err(DecodeError::BadMagic { found: magic }));
        }
    }

    /// `validate` predicts exactly whether an encoding decodes, for frames
    /// of any (often wrong) size and dimension.
    #[test]
    fn prop_validate_matches_decode(
        width in prop_oneof![0u32..5, Just(MAX_IMAGE_DIM), Just(MAX_IMAGE_DIM + 1), any::<u32>()],
        height in prop_oneof![0u32..5, Just(MAX_IMAGE_DIM), any::<u32>()],
        encoding in encoding(),
        len in 0usize..80,
    ) {
        let m = Message::Rgb(ImageFrame { header: Header::default(), width, height, encoding, data: vec![7; len] });
        let valid = wire::validate(&m);
        let decoded = wire::decode(&wire::encode(&m));
        prop_assert_eq!(valid.is_ok(), decoded.is_ok(), "{:?} vs {:?}", valid, decoded);
        check_decode(&wire::encode(&m))?;
    }
}
