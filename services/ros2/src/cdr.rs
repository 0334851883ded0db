//! The ROS 2 message types TEMU reads (and the one it writes), as plain CDR.
//!
//! A ROS 2 sample on Zenoh (through zenoh-bridge-ros2dds or rmw_zenoh) or in
//! a rosbag2 bag is the DDS serialized payload: a 4-byte encapsulation header
//! (`00 00` big-endian CDR, `00 01` little-endian CDR, then two option bytes)
//! and the CDR body, aligned relative to the end of that header. The body is
//! (de)serialized by the `cdr-encoding` crate (RustDDS's CDR); the structs
//! below mirror the message definitions field for field, in order, which is
//! all plain CDR needs.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the clock's epoch.
    pub fn to_ns(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    pub fn from_ns(ns: i64) -> Time {
        Time { sec: ns.div_euclid(1_000_000_000) as i32, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image` (borrows its pixels from the payload).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Wrench`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Wrench {
    pub force: Vector3,
    pub torque: Vector3,
}

/// `geometry_msgs/msg/WrenchStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct WrenchStamped {
    pub header: Header,
    pub wrench: Wrench,
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// `std_msgs/msg/Float64`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Float64 {
    pub data: f64,
}

/// `std_msgs/msg/String`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RosString {
    pub data: String,
}

/// Why a payload is not a valid sample of its declared type.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("shorter than the 4-byte CDR encapsulation header ({0} bytes)")]
    NoHeader(usize),
    #[error("unsupported CDR encapsulation {0:#06x} (plain CDR only: 0x0000 big-endian, 0x0001 little-endian)")]
    Encapsulation(u16),
    #[error("not a valid {ty}: {detail}")]
    Body { ty: &'static str, detail: String },
    #[error("{ty}: {trailing} bytes after the message")]
    Trailing { ty: &'static str, trailing: usize },
}

impl CdrError {
    /// A short, stable reason for per-topic counts.
    pub fn reason(&self) -> &'static str {
        match self {
            CdrError::NoHeader(_) => "truncated",
            CdrError::Encapsulation(_) => "unsupported_encapsulation",
            CdrError::Body { .. } => "invalid_cdr",
            CdrError::Trailing { .. } => "invalid_cdr",
        }
    }
}

/// Decodes a serialized payload (encapsulation header + body) as `T`.
///
/// CDR pads the end of a sample to 4 bytes, so up to 3 bytes after the
/// message are accepted; more is an error (a payload of another type).
pub fn decode<'de, T: Deserialize<'de>>(payload: &'de [u8], ty: &'static str) -> Result<T, CdrError> {
    if payload.len() < 4 {
        return Err(CdrError::NoHeader(payload.len()));
    }
    let kind = u16::from_be_bytes([payload[0], payload[1]]);
    let body = &payload[4..];
    let result = match kind {
        0x0000 => cdr_encoding::from_bytes::<T, BigEndian>(body),
        0x0001 => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        other => return Err(CdrError::Encapsulation(other)),
    };
    let (value, used) = result.map_err(|e| CdrError::Body { ty, detail: e.to_string() })?;
    let trailing = body.len().saturating_sub(used);
    if trailing > 3 {
        return Err(CdrError::Trailing { ty, trailing });
    }
    Ok(value)
}

/// Serializes `value` as little-endian CDR with its encapsulation header
/// (what every ROS 2 middleware on x86 and ARM sends).
pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(value).expect("the ROS message types serialize infallibly");
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    out.extend_from_slice(&body);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn string_layout_matches_the_cdr_spec() {
        // length (incl. NUL) as u32 LE, bytes, NUL.
        assert_eq!(encode(&RosString { data: "hi".into() }), vec![0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0]);
        let back: RosString = decode(&encode(&RosString { data: "hi".into() }), "String").unwrap();
        assert_eq!(back.data, "hi");
    }

    #[test]
    fn big_endian_and_bad_payloads() {
        // Float64 1.5, big-endian.
        let mut be = vec![0, 0, 0, 0];
        be.extend_from_slice(&1.5f64.to_be_bytes());
        assert_eq!(decode::<Float64>(&be, "Float64").unwrap().data, 1.5);
        assert_eq!(decode::<Float64>(&be[..6], "Float64").unwrap_err().reason(), "invalid_cdr");
        assert_eq!(decode::<Float64>(&be[..2], "Float64").unwrap_err().reason(), "truncated");
        let mut pl = be.clone();
        pl[1] = 0x03;
        assert_eq!(decode::<Float64>(&pl, "Float64").unwrap_err().reason(), "unsupported_encapsulation");
        // A JointState is not a Float64 (and vice versa).
        let js = encode(&JointState { name: vec!["a".into()], position: vec![1.0], ..Default::default() });
        assert!(decode::<Float64>(&js, "Float64").is_err());
    }

    #[test]
    fn time_round_trips() {
        for ns in [0i64, 1, 999_999_999, 1_700_000_000_123_456_789, -5] {
            assert_eq!(Time::from_ns(ns).to_ns(), ns);
        }
    }
}
