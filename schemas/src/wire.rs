//! Compact binary wire encoding of [`Message`]s, as published on Zenoh.
//!
//! # Invariants
//!
//! - Every encoding starts with the same 6-byte prefix, so a subscriber can
//!   route or drop a payload with [`peek_stream`] without decoding it.
//! - Decoding is strict and total: [`decode`] accepts exactly the bytes that
//!   [`encode`] produces for a valid message and nothing else (no trailing
//!   bytes, no unknown tags, no non-canonical booleans or option flags), so
//!   `encode(&decode(b)?) == b` for every accepted `b`.
//! - Decoding untrusted bytes never panics and never allocates more than the
//!   input's length: every declared length is checked against its limit and
//!   against the remaining input before anything is allocated.
//! - Floats are carried bit-exactly. NaN and infinities are legal on the wire;
//!   consumers drop non-finite samples and count them.
//! - A message is *valid* when [`validate`] accepts it: image dimensions at
//!   most [`MAX_IMAGE_DIM`], image data at most [`MAX_IMAGE_BYTES`], raw image
//!   data exactly [`ImageFrame::expected_len`] bytes, object names at most
//!   [`MAX_NAME_LEN`] bytes. [`encode`] is infallible and does not refuse an
//!   invalid message (producers are trusted code and the hot path stays
//!   branch-light), but it writes one with the flags byte set to
//!   [`INVALID_FLAGS`], so **decoding the encoding of an invalid message always
//!   fails** (with [`DecodeError::NonZeroFlags`]) and never yields a different
//!   message. Producers that want the reason up front call [`validate`].
//!
//! # Layout
//!
//! All integers are little-endian; `f32`/`i64`/`u64` are their IEEE / two's
//! complement bit patterns.
//!
//! ```text
//! prefix (6 bytes)
//!   magic            [u8; 2] = "TM"
//!   schema version   u16     = messages::SCHEMA_VERSION
//!   stream tag       u8      = Stream::tag (1..=8); fixes the body's type
//!   flags            u8      = 0 (reserved; 0xFF marks an invalid message)
//! header (16 bytes, every stream)
//!   stamp_ns         i64
//!   seq              u64
//! body, by stream
//!   image streams (tactile, rgb, side_cam, top_cam)
//!     width          u32     <= MAX_IMAGE_DIM
//!     height         u32     <= MAX_IMAGE_DIM
//!     encoding       u8      = ImageEncoding::tag (1 rgb8, 2 mono8, 3 jpeg)
//!     data length    u32     <= MAX_IMAGE_BYTES; raw encodings: = width*height*bpp
//!     data           [u8; data length]
//!   ft               6 x f32  fx fy fz tx ty tz
//!   gripper          3 x f32  width_m force_n command_force_n
//!   joints           12 x f32 position[0..6] velocity[0..6]
//!   events
//!     episode        u64
//!     object length  u8      <= MAX_NAME_LEN
//!     object         [u8; object length], UTF-8
//!     force_level_n  f32
//!     pose           u8
//!     kind tag       u8, then
//!       1 phase start      phase u8 (Phase::tag)
//!       2 phase outcome    phase u8, outcome u8 (Outcome::tag)
//!       3 ground truth     unstable u8 (0 false, 1 true, 255 none)
//!                          slip_onset flag u8 (0 none, 1 some), then i64 only if 1
//!                          oracle flags u8: bit 0 full-information oracle,
//!                            bit 1 observable oracle (no other bits), then
//!                            one f32 per set bit, full first (flags 0 and 1
//!                            are the encoding before the observable oracle)
//!       4 slip state       slipping u8 (0 false, 1 true; added after 1–3,
//!                          under the same schema version: an older decoder
//!                          rejects it as an unknown kind)
//! ```
//!
//! Fixed sizes: prefix 6, header 16, ft body 24, gripper body 12, joints body
//! 48; see [`encoded_len`] for the rest.
#![forbid(unsafe_code)]

use crate::messages::{
    EpisodeEvent, EventKind, ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState, Message,
    Outcome, Phase, Stream, MAX_NAME_LEN, SCHEMA_VERSION,
};

/// First two bytes of every encoding.
pub const MAGIC: [u8; 2] = *b"TM";

/// Largest image width or height accepted, pixels.
pub const MAX_IMAGE_DIM: u32 = 8192;

/// Largest image payload accepted, bytes (64 MiB).
pub const MAX_IMAGE_BYTES: usize = 64 << 20;

/// Length of the prefix read by [`peek_stream`].
pub const PREFIX_LEN: usize = 6;

/// Flags byte [`encode`] writes for a message [`validate`] rejects. Any
/// non-zero flags byte is rejected by [`decode`]; this value only tells a
/// consumer that the producer encoded an invalid message.
pub const INVALID_FLAGS: u8 = 0xFF;

const HEADER_LEN: usize = 16;
const GT_UNSTABLE_NONE: u8 = 255;
const KIND_PHASE_START: u8 = 1;
const KIND_PHASE_OUTCOME: u8 = 2;
const KIND_GROUND_TRUTH: u8 = 3;
const KIND_SLIP_STATE: u8 = 4;

/// Why bytes are not a valid encoding (or, from [`validate`], why a message
/// has no valid encoding). Cheap to build and compare: no allocation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The input ended inside `field`.
    #[error("truncated message: {field} needs {needed} bytes, {available} left")]
    Truncated { needed: usize, available: usize, field: &'static str },
    /// The first two bytes are not [`MAGIC`].
    #[error("bad magic {found:02x?}, expected \"TM\"")]
    BadMagic { found: [u8; 2] },
    /// The schema version is not [`SCHEMA_VERSION`].
    #[error("unsupported schema version {0} (this build speaks {SCHEMA_VERSION})")]
    UnsupportedVersion(u16),
    /// The stream tag names no [`Stream`].
    #[error("unknown stream tag {0}")]
    UnknownStream(u8),
    /// The reserved flags byte is not 0 ([`INVALID_FLAGS`]: the producer
    /// encoded a message that [`validate`] rejects).
    #[error("non-zero flags byte {0:#04x}")]
    NonZeroFlags(u8),
    /// A tag, boolean or option flag has a value outside its set.
    #[error("invalid value {value} for {field}")]
    InvalidEnum { field: &'static str, value: u8 },
    /// A dimension or declared length exceeds its limit.
    #[error("{field} is {len}, more than the limit {max}")]
    TooLarge { field: &'static str, len: usize, max: usize },
    /// A raw image's data length does not match its size and encoding.
    #[error("{encoding:?} image {width}x{height} needs {expected} bytes, has {found}")]
    ImageSizeMismatch { width: u32, height: u32, encoding: ImageEncoding, expected: usize, found: usize },
    /// A string field is not UTF-8.
    #[error("{field} is not valid UTF-8")]
    InvalidUtf8 { field: &'static str },
    /// Bytes remain after a complete message.
    #[error("{0} trailing bytes after the message")]
    TrailingBytes(usize),
}

// ---------------------------------------------------------------------------
// Encoding

/// The exact length of `encode(msg)`.
pub fn encoded_len(msg: &Message) -> usize {
    PREFIX_LEN
        + HEADER_LEN
        + match msg {
            Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => 13 + m.data.len(),
            Message::ForceTorque(_) => 24,
            Message::Gripper(_) => 12,
            Message::Joints(_) => 48,
            Message::Event(e) => {
                let kind = match e.kind {
                    EventKind::PhaseStart { .. } => 1,
                    EventKind::PhaseOutcome { .. } => 2,
                    EventKind::GroundTruth { slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable, .. } => {
                        3 + if slip_onset_ns.is_some() { 8 } else { 0 }
                            + if oracle_p_unstable.is_some() { 4 } else { 0 }
                            + if observable_oracle_p_unstable.is_some() { 4 } else { 0 }
                    }
                    EventKind::SlipState { .. } => 1,
                };
                8 + 1 + e.object.len() + 4 + 1 + 1 + kind
            }
        }
}

/// Encodes `msg` into a new buffer of exactly [`encoded_len`] bytes.
pub fn encode(msg: &Message) -> Vec<u8> {
    let mut out = Vec::new();
    encode_into(msg, &mut out);
    out
}

/// Appends the encoding of `msg` to `out`, reserving the space once.
///
/// Never fails; an invalid message is marked so that [`decode`] rejects it
/// (see the module docs).
pub fn encode_into(msg: &Message, out: &mut Vec<u8>) {
    out.reserve(encoded_len(msg));
    let flags = if validate(msg).is_ok() { 0 } else { INVALID_FLAGS };
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    out.push(msg.stream().tag());
    out.push(flags);
    let h = msg.header();
    out.extend_from_slice(&h.stamp_ns.to_le_bytes());
    out.extend_from_slice(&h.seq.to_le_bytes());
    match msg {
        Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => {
            out.extend_from_slice(&m.width.to_le_bytes());
            out.extend_from_slice(&m.height.to_le_bytes());
            out.push(m.encoding.tag());
            // Saturating: a > 4 GiB frame is invalid anyway (flags say so).
            let len = u32::try_from(m.data.len()).unwrap_or(u32::MAX);
            out.extend_from_slice(&len.to_le_bytes());
            out.extend_from_slice(&m.data);
        }
        Message::ForceTorque(m) => put_f32s(out, m.force.iter().chain(&m.torque)),
        Message::Gripper(m) => put_f32s(out, [m.width_m, m.force_n, m.command_force_n].iter()),
        Message::Joints(m) => put_f32s(out, m.position.iter().chain(&m.velocity)),
        Message::Event(e) => {
            out.extend_from_slice(&e.episode.to_le_bytes());
            out.push(u8::try_from(e.object.len()).unwrap_or(u8::MAX));
            out.extend_from_slice(e.object.as_bytes());
            out.extend_from_slice(&e.force_level_n.to_bits().to_le_bytes());
            out.push(e.pose);
            match e.kind {
                EventKind::PhaseStart { phase } => {
                    out.push(KIND_PHASE_START);
                    out.push(phase.tag());
                }
                EventKind::PhaseOutcome { phase, outcome } => {
                    out.push(KIND_PHASE_OUTCOME);
                    out.push(phase.tag());
                    out.push(outcome.tag());
                }
                EventKind::GroundTruth { unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable } => {
                    out.push(KIND_GROUND_TRUTH);
                    out.push(match unstable {
                        Some(false) => 0,
                        Some(true) => 1,
                        None => GT_UNSTABLE_NONE,
                    });
                    match slip_onset_ns {
                        Some(t) => {
                            out.push(1);
                            out.extend_from_slice(&t.to_le_bytes());
                        }
                        None => out.push(0),
                    }
                    out.push(
                        oracle_p_unstable.map_or(0, |_| ORACLE_FULL) | observable_oracle_p_unstable.map_or(0, |_| ORACLE_OBSERVABLE),
                    );
                    for p in [oracle_p_unstable, observable_oracle_p_unstable].into_iter().flatten() {
                        out.extend_from_slice(&p.to_bits().to_le_bytes());
                    }
                }
                EventKind::SlipState { slipping } => {
                    out.push(KIND_SLIP_STATE);
                    out.push(u8::from(slipping));
                }
            }
        }
    }
}

fn put_f32s<'a>(out: &mut Vec<u8>, values: impl Iterator<Item = &'a f32>) {
    for v in values {
        out.extend_from_slice(&v.to_bits().to_le_bytes());
    }
}

/// Checks that `msg` has a valid encoding: the limits [`decode`] enforces.
/// O(1): it looks at lengths and dimensions only.
pub fn validate(msg: &Message) -> Result<(), DecodeError> {
    match msg {
        Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => {
            check_image(m.width, m.height, m.encoding, m.data.len())
        }
        Message::Event(e) => check_name_len(e.object.len()),
        Message::ForceTorque(_) | Message::Gripper(_) | Message::Joints(_) => Ok(()),
    }
}

fn check_dim(field: &'static str, v: u32) -> Result<(), DecodeError> {
    if v > MAX_IMAGE_DIM {
        return Err(DecodeError::TooLarge { field, len: v as usize, max: MAX_IMAGE_DIM as usize });
    }
    Ok(())
}

/// The image checks shared by [`validate`] and [`decode`], in decode's order.
fn check_image(width: u32, height: u32, encoding: ImageEncoding, len: usize) -> Result<(), DecodeError> {
    check_dim("image.width", width)?;
    check_dim("image.height", height)?;
    check_image_len(width, height, encoding, len)
}

fn check_image_len(width: u32, height: u32, encoding: ImageEncoding, len: usize) -> Result<(), DecodeError> {
    if len > MAX_IMAGE_BYTES {
        return Err(DecodeError::TooLarge { field: "image.data", len, max: MAX_IMAGE_BYTES });
    }
    if let Some(bpp) = encoding.bytes_per_pixel() {
        // Dimensions are <= MAX_IMAGE_DIM here, so this cannot overflow u64.
        let expected = u64::from(width) * u64::from(height) * bpp as u64;
        if expected != len as u64 {
            return Err(DecodeError::ImageSizeMismatch {
                width,
                height,
                encoding,
                expected: usize::try_from(expected).unwrap_or(usize::MAX),
                found: len,
            });
        }
    }
    Ok(())
}

fn check_name_len(len: usize) -> Result<(), DecodeError> {
    if len > MAX_NAME_LEN {
        return Err(DecodeError::TooLarge { field: "event.object", len, max: MAX_NAME_LEN });
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Decoding

/// Bounds-checked cursor over untrusted input. Every read checks the
/// remaining length first and names the field it was reading.
pub(crate) struct Reader<'a, E = DecodeError> {
    pub(crate) rest: &'a [u8],
    error: std::marker::PhantomData<E>,
}

/// The one error the bounds-checked [`Reader`] raises; each decoder's error
/// type converts it into its own `Truncated` variant.
pub(crate) struct Truncated {
    pub(crate) needed: usize,
    pub(crate) available: usize,
    pub(crate) field: &'static str,
}

impl From<Truncated> for DecodeError {
    fn from(t: Truncated) -> Self {
        DecodeError::Truncated { needed: t.needed, available: t.available, field: t.field }
    }
}

impl<'a, E: From<Truncated>> Reader<'a, E> {
    pub(crate) fn new(bytes: &'a [u8]) -> Self {
        Reader { rest: bytes, error: std::marker::PhantomData }
    }

    pub(crate) fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], E> {
        let (head, tail) =
            self.rest.split_at_checked(n).ok_or(Truncated { needed: n, available: self.rest.len(), field })?;
        self.rest = tail;
        Ok(head)
    }

    pub(crate) fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], E> {
        let (head, tail) =
            self.rest.split_first_chunk::<N>().ok_or(Truncated { needed: N, available: self.rest.len(), field })?;
        self.rest = tail;
        Ok(*head)
    }

    pub(crate) fn u8(&mut self, field: &'static str) -> Result<u8, E> {
        Ok(self.array::<1>(field)?[0])
    }

    pub(crate) fn u16(&mut self, field: &'static str) -> Result<u16, E> {
        self.array(field).map(u16::from_le_bytes)
    }

    pub(crate) fn u32(&mut self, field: &'static str) -> Result<u32, E> {
        self.array(field).map(u32::from_le_bytes)
    }

    pub(crate) fn u64(&mut self, field: &'static str) -> Result<u64, E> {
        self.array(field).map(u64::from_le_bytes)
    }

    pub(crate) fn i64(&mut self, field: &'static str) -> Result<i64, E> {
        self.array(field).map(i64::from_le_bytes)
    }

    pub(crate) fn f32(&mut self, field: &'static str) -> Result<f32, E> {
        self.array(field).map(|b| f32::from_bits(u32::from_le_bytes(b)))
    }

    pub(crate) fn f32s<const N: usize>(&mut self, field: &'static str) -> Result<[f32; N], E> {
        let mut v = [0.0; N];
        for x in &mut v {
            *x = self.f32(field)?;
        }
        Ok(v)
    }
}

impl Reader<'_, DecodeError> {
    fn tag<T>(&mut self, field: &'static str, from: impl FnOnce(u8) -> Option<T>) -> Result<T, DecodeError> {
        let value = self.u8(field)?;
        from(value).ok_or(DecodeError::InvalidEnum { field, value })
    }

    fn finish(self) -> Result<(), DecodeError> {
        match self.rest.len() {
            0 => Ok(()),
            n => Err(DecodeError::TrailingBytes(n)),
        }
    }
}

/// Reads and checks the prefix; returns the stream it announces.
fn read_prefix(r: &mut Reader<'_>) -> Result<Stream, DecodeError> {
    let magic = r.array::<2>("magic")?;
    if magic != MAGIC {
        return Err(DecodeError::BadMagic { found: magic });
    }
    let version = r.u16("version")?;
    if version != SCHEMA_VERSION {
        return Err(DecodeError::UnsupportedVersion(version));
    }
    let tag = r.u8("stream")?;
    let stream = Stream::from_tag(tag).ok_or(DecodeError::UnknownStream(tag))?;
    match r.u8("flags")? {
        0 => Ok(stream),
        flags => Err(DecodeError::NonZeroFlags(flags)),
    }
}

/// Reads the 6-byte prefix of an encoding and returns its stream, without
/// looking at the rest (which may be absent).
pub fn peek_stream(bytes: &[u8]) -> Result<Stream, DecodeError> {
    read_prefix(&mut Reader::new(bytes))
}

/// Decodes one complete message. `bytes` must hold exactly one encoding.
pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    let mut r = Reader::new(bytes);
    let stream = read_prefix(&mut r)?;
    let header = Header { stamp_ns: r.i64("header.stamp_ns")?, seq: r.u64("header.seq")? };
    let msg = match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => {
            let frame = read_image(&mut r, header)?;
            match stream {
                Stream::Tactile => Message::Tactile(frame),
                Stream::Rgb => Message::Rgb(frame),
                Stream::SideCam => Message::SideCam(frame),
                _ => Message::TopCam(frame),
            }
        }
        Stream::ForceTorque => {
            Message::ForceTorque(ForceTorque { header, force: r.f32s("ft.force")?, torque: r.f32s("ft.torque")? })
        }
        Stream::Gripper => Message::Gripper(GripperState {
            header,
            width_m: r.f32("gripper.width_m")?,
            force_n: r.f32("gripper.force_n")?,
            command_force_n: r.f32("gripper.command_force_n")?,
        }),
        Stream::Joints => Message::Joints(JointState {
            header,
            position: r.f32s("joints.position")?,
            velocity: r.f32s("joints.velocity")?,
        }),
        Stream::Events => Message::Event(read_event(&mut r, header)?),
    };
    r.finish()?;
    Ok(msg)
}

/// Checks that `bytes` hold exactly one valid encoding — accepting exactly
/// what [`decode`] accepts, with the same error — without building the
/// message: no copy of the image data, no allocation at all. What the
/// recorder runs on every sample (it stores the bytes, not the message).
pub fn check(bytes: &[u8]) -> Result<(Stream, Header), DecodeError> {
    let mut r = Reader::new(bytes);
    let stream = read_prefix(&mut r)?;
    let header = Header { stamp_ns: r.i64("header.stamp_ns")?, seq: r.u64("header.seq")? };
    match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => {
            read_image_parts(&mut r)?;
        }
        Stream::ForceTorque => {
            r.f32s::<3>("ft.force")?;
            r.f32s::<3>("ft.torque")?;
        }
        Stream::Gripper => {
            r.f32("gripper.width_m")?;
            r.f32("gripper.force_n")?;
            r.f32("gripper.command_force_n")?;
        }
        Stream::Joints => {
            r.f32s::<6>("joints.position")?;
            r.f32s::<6>("joints.velocity")?;
        }
        // Events are small and rare: the decoder itself (it allocates the object name).
        Stream::Events => {
            read_event(&mut r, header)?;
        }
    }
    r.finish()?;
    Ok((stream, header))
}

/// An image body's fields, the data borrowed.
fn read_image_parts<'a>(r: &mut Reader<'a>) -> Result<(u32, u32, ImageEncoding, &'a [u8]), DecodeError> {
    let width = r.u32("image.width")?;
    check_dim("image.width", width)?;
    let height = r.u32("image.height")?;
    check_dim("image.height", height)?;
    let encoding = r.tag("image.encoding", ImageEncoding::from_tag)?;
    let len = r.u32("image.data_len")?;
    let len = usize::try_from(len).unwrap_or(usize::MAX);
    // Limits before the read: the declared length is untrusted.
    check_image_len(width, height, encoding, len)?;
    Ok((width, height, encoding, r.take(len, "image.data")?))
}

fn read_image(r: &mut Reader<'_>, header: Header) -> Result<ImageFrame, DecodeError> {
    // `take` checked the length against the remaining input, so the
    // allocation below is bounded by the input's length.
    let (width, height, encoding, data) = read_image_parts(r)?;
    Ok(ImageFrame { header, width, height, encoding, data: data.to_vec() })
}

fn read_event(r: &mut Reader<'_>, header: Header) -> Result<EpisodeEvent, DecodeError> {
    let episode = r.u64("event.episode")?;
    let name_len = usize::from(r.u8("event.object_len")?);
    check_name_len(name_len)?;
    let name = r.take(name_len, "event.object")?;
    let object = std::str::from_utf8(name).map_err(|_| DecodeError::InvalidUtf8 { field: "event.object" })?.to_owned();
    let force_level_n = r.f32("event.force_level_n")?;
    let pose = r.u8("event.pose")?;
    let kind = match r.u8("event.kind")? {
        KIND_PHASE_START => EventKind::PhaseStart { phase: r.tag("event.phase", Phase::from_tag)? },
        KIND_PHASE_OUTCOME => EventKind::PhaseOutcome {
            phase: r.tag("event.phase", Phase::from_tag)?,
            outcome: r.tag("event.outcome", Outcome::from_tag)?,
        },
        KIND_GROUND_TRUTH => {
            let unstable = r.tag("event.unstable", |v| match v {
                0 => Some(Some(false)),
                1 => Some(Some(true)),
                GT_UNSTABLE_NONE => Some(None),
                _ => None,
            })?;
            let slip_onset_ns = match r.tag("event.slip_onset_flag", flag)? {
                true => Some(r.i64("event.slip_onset_ns")?),
                false => None,
            };
            let oracles = r.tag("event.oracle_flags", |v| (v & !(ORACLE_FULL | ORACLE_OBSERVABLE) == 0).then_some(v))?;
            let oracle_p_unstable = match oracles & ORACLE_FULL != 0 {
                true => Some(r.f32("event.oracle_p_unstable")?),
                false => None,
            };
            let observable_oracle_p_unstable = match oracles & ORACLE_OBSERVABLE != 0 {
                true => Some(r.f32("event.observable_oracle_p_unstable")?),
                false => None,
            };
            EventKind::GroundTruth { unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable }
        }
        KIND_SLIP_STATE => EventKind::SlipState { slipping: r.tag("event.slipping", flag)? },
        value => return Err(DecodeError::InvalidEnum { field: "event.kind", value }),
    };
    Ok(EpisodeEvent { header, episode, object, force_level_n, pose, kind })
}

/// An option flag: exactly 0 or 1, so that every message has one encoding.
/// Ground truth's oracle flag bits.
const ORACLE_FULL: u8 = 1;
const ORACLE_OBSERVABLE: u8 = 2;

fn flag(v: u8) -> Option<bool> {
    match v {
        0 => Some(false),
        1 => Some(true),
        _ => None,
    }
}
