//! ROS 2 samples → TEMU's canonical messages, by the topic map.
//!
//! [`Converter`] is pure (no I/O): the live source (`temu ingest --source
//! ros2`) and the bag importer (`temu import rosbag`) feed it the same way —
//! a sample's robot, ROS topic, payload and receive time — and publish or
//! write what it returns. Everything it refuses is counted per topic and
//! reason in its [`TopicReport`]s, and logged at a bounded rate.
//!
//! Per (robot, stream) it keeps:
//! - the sequence number (from 0, +1 per message it emits);
//! - the last emitted stamp: a sample stamped before it is refused
//!   (`stamp_backwards`) so a stream's messages stay in sensor-time order;
//! - for `gripper`, the latest width, force and command (0 until the first
//!   arrives); the completing topic emits the message with its stamp.
//!
//! Reasons (the keys of [`TopicReport::dropped`]): `truncated`,
//! `unsupported_encapsulation`, `invalid_cdr` (not valid CDR for the type),
//! `unsupported_encoding` (an image encoding TEMU does not take),
//! `invalid_image` (sizes that do not add up, an undecodable JPEG/PNG),
//! `missing_joint` (a named joint absent), `invalid_joint_state` (arrays of
//! the wrong length), `zero_stamp`, `stamp_backwards`, `non_finite`.
//! `no_velocity` (a `JointState` with an empty `velocity`, published with
//! zero velocities) is counted in [`TopicReport::notes`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState, Message, Stream};

use crate::cdr::{self, CdrError};
use crate::map::{CheckedMap, Extract, GripperField, RosType, StampSource};

/// What happened to one ROS topic's samples.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TopicReport {
    pub ty: String,
    /// Samples received (live) or read (bag).
    pub received: u64,
    /// Messages emitted (published or written) from this topic.
    pub emitted: u64,
    /// Samples that only updated a held field of a multi-topic stream.
    pub held: u64,
    /// Refused samples by reason.
    pub dropped: BTreeMap<String, u64>,
    /// Accepted with a caveat, by kind (`no_velocity`).
    pub notes: BTreeMap<String, u64>,
}

impl TopicReport {
    pub fn dropped_total(&self) -> u64 {
        self.dropped.values().sum()
    }
}

/// One line per topic: `  TOPIC (TYPE): N received, N <emitted>[, N held for the stream][, N dropped (why)]…`
/// (`emitted` is "published" live, "written" for a bag).
pub fn report_lines(reports: &BTreeMap<String, TopicReport>, emitted: &str) -> String {
    let mut s = String::new();
    for (topic, r) in reports {
        s += &format!("  {topic} ({}): {} received, {} {emitted}", r.ty, r.received, r.emitted);
        if r.held > 0 {
            s += &format!(", {} held for the stream", r.held);
        }
        for (why, n) in &r.dropped {
            s += &format!(", {n} dropped ({why})");
        }
        for (what, n) in &r.notes {
            s += &format!(", {n} {what}");
        }
        s += "\n";
    }
    s
}

#[derive(Debug, Default)]
struct StreamState {
    next_seq: u64,
    last_stamp: Option<i64>,
    width: f32,
    force: f32,
    command: f32,
}

/// A decoded sample of one of the map's types.
enum Decoded<'a> {
    Image(cdr::Image<'a>),
    Compressed(cdr::CompressedImage<'a>),
    Wrench(cdr::WrenchStamped),
    Joints(cdr::JointState),
    Float(cdr::Float64),
}

impl Decoded<'_> {
    fn stamp(&self) -> Option<i64> {
        match self {
            Decoded::Image(m) => Some(m.header.stamp.to_ns()),
            Decoded::Compressed(m) => Some(m.header.stamp.to_ns()),
            Decoded::Wrench(m) => Some(m.header.stamp.to_ns()),
            Decoded::Joints(m) => Some(m.header.stamp.to_ns()),
            Decoded::Float(_) => None,
        }
    }
}

/// A refused sample: a reason for the counts and a detail for the log.
#[derive(Debug)]
struct Refusal {
    reason: &'static str,
    detail: String,
}

fn refuse(reason: &'static str, detail: impl Into<String>) -> Refusal {
    Refusal { reason, detail: detail.into() }
}

impl From<CdrError> for Refusal {
    fn from(e: CdrError) -> Refusal {
        Refusal { reason: e.reason(), detail: e.to_string() }
    }
}

/// Decodes and converts ROS 2 samples; see the module doc.
pub struct Converter {
    map: CheckedMap,
    streams: BTreeMap<(RobotId, Stream), StreamState>,
    reports: BTreeMap<String, TopicReport>,
    log: LogLimiter,
}

impl Converter {
    pub fn new(map: CheckedMap) -> Converter {
        Converter { map, streams: BTreeMap::new(), reports: BTreeMap::new(), log: LogLimiter::default() }
    }

    pub fn map(&self) -> &CheckedMap {
        &self.map
    }

    /// Reports per ROS topic (full name), so far.
    pub fn reports(&self) -> &BTreeMap<String, TopicReport> {
        &self.reports
    }

    /// Converts one sample of `topic` (full ROS name) of `robot`, received at
    /// `receive_ns`, through the map's `routes`; appends what it emits to `out`.
    pub fn accept(
        &mut self,
        robot: &RobotId,
        topic: &str,
        ty: RosType,
        routes: &[usize],
        payload: &[u8],
        receive_ns: i64,
        out: &mut Vec<Message>,
    ) {
        if !self.reports.contains_key(topic) {
            self.reports.insert(topic.to_string(), TopicReport { ty: ty.name().into(), ..Default::default() });
        }
        self.report(topic).received += 1;
        let decoded = match decode(ty, payload) {
            Ok(d) => d,
            Err(r) => return self.drop(topic, r),
        };
        for &i in routes {
            match self.convert(robot, topic, i, &decoded, receive_ns) {
                Ok(Some(msg)) => {
                    out.push(msg);
                    self.report(topic).emitted += 1;
                }
                Ok(None) => self.report(topic).held += 1,
                Err(r) => self.drop(topic, r),
            }
        }
    }

    /// The report of `topic`, made on its first sample (no allocation per sample after that).
    fn report(&mut self, topic: &str) -> &mut TopicReport {
        report_of(&mut self.reports, topic)
    }

    fn drop(&mut self, topic: &str, r: Refusal) {
        *self.report(topic).dropped.entry(r.reason.to_string()).or_default() += 1;
        self.log.warn(topic, r.reason, &r.detail);
    }


    /// Route `index` of the map applied to one decoded sample (the route is borrowed from the map, not copied).
    fn convert(&mut self, robot: &RobotId, topic: &str, index: usize, d: &Decoded, receive_ns: i64) -> Result<Option<Message>, Refusal> {
        let route = &self.map.routes[index];
        let stamp = match route.stamp {
            StampSource::Receive => receive_ns,
            StampSource::Header => match d.stamp() {
                Some(0) => return Err(refuse("zero_stamp", "header.stamp is zero (set `stamp = \"receive\"` for this topic if its driver never stamps)")),
                Some(s) => s,
                None => receive_ns,
            },
        };
        let key = (robot.clone(), route.stream);
        let st = self.streams.entry(key.clone()).or_default();
        // Build the message (or update held fields) first; the stamp and seq are checked only for what is emitted.
        let body: Option<Message> = match (&route.extract, d) {
            (Extract::Image, Decoded::Image(img)) => Some(image_frame(route.stream, img)?),
            (Extract::Image, Decoded::Compressed(img)) => Some(compressed_frame(route.stream, img)?),
            (Extract::Wrench, Decoded::Wrench(w)) => {
                let f = &w.wrench.force;
                let t = &w.wrench.torque;
                let v = [f.x, f.y, f.z, t.x, t.y, t.z];
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(refuse("non_finite", "wrench has a non-finite value"));
                }
                Some(Message::ForceTorque(ForceTorque {
                    header: Header::default(),
                    force: [f.x as f32, f.y as f32, f.z as f32],
                    torque: [t.x as f32, t.y as f32, t.z as f32],
                }))
            }
            (Extract::Joints(names), Decoded::Joints(js)) => {
                check_joint_state(js)?;
                let mut position = [0f32; 6];
                let mut velocity = [0f32; 6];
                for (k, name) in names.iter().enumerate() {
                    let j = js.name.iter().position(|n| n == name).ok_or_else(|| refuse("missing_joint", format!("no joint `{name}` in {:?}", js.name)))?;
                    position[k] = js.position[j] as f32;
                    if !js.velocity.is_empty() {
                        velocity[k] = js.velocity[j] as f32;
                    }
                }
                if position.iter().chain(&velocity).any(|x| !x.is_finite()) {
                    return Err(refuse("non_finite", "joint state has a non-finite value"));
                }
                if js.velocity.is_empty() {
                    *report_of(&mut self.reports, topic).notes.entry("no_velocity".to_string()).or_default() += 1;
                }
                Some(Message::Joints(JointState { header: Header::default(), position, velocity }))
            }
            (Extract::GripperJoints { width, force, command }, Decoded::Joints(js)) => {
                check_joint_state(js)?;
                let find = |name: &String, values: &Vec<f64>, what: &str| -> Result<f32, Refusal> {
                    let j = js.name.iter().position(|n| n == name).ok_or_else(|| refuse("missing_joint", format!("no joint `{name}` in {:?}", js.name)))?;
                    let v = *values.get(j).ok_or_else(|| refuse("missing_joint", format!("joint `{name}` has no {what}")))?;
                    if !v.is_finite() {
                        return Err(refuse("non_finite", format!("joint `{name}` {what} is not finite")));
                    }
                    Ok(v as f32)
                };
                let w = width.as_ref().map(|n| find(n, &js.position, "position")).transpose()?;
                let f = force.as_ref().map(|n| find(n, &js.effort, "effort")).transpose()?;
                let c = command.as_ref().map(|n| find(n, &js.effort, "effort")).transpose()?;
                let st = self.streams.get_mut(&key).expect("made above");
                if let Some(w) = w {
                    st.width = w;
                }
                if let Some(f) = f {
                    st.force = f;
                }
                if let Some(c) = c {
                    st.command = c;
                }
                route.completes.then(|| gripper(st))
            }
            (Extract::GripperScalar(field), Decoded::Float(x)) => {
                if !x.data.is_finite() {
                    return Err(refuse("non_finite", "Float64 is not finite"));
                }
                let v = x.data as f32;
                match field {
                    GripperField::Width => st.width = v,
                    GripperField::Force => st.force = v,
                    GripperField::Command => st.command = v,
                }
                route.completes.then(|| gripper(st))
            }
            _ => unreachable!("the map checks that each route's type matches its extraction"),
        };
        let Some(mut msg) = body else { return Ok(None) };
        let st = self.streams.get_mut(&key).expect("made above");
        if let Some(last) = st.last_stamp {
            if stamp < last {
                return Err(refuse("stamp_backwards", format!("stamp {stamp} ns is before the stream's last {last} ns")));
            }
        }
        wire::validate(&msg).map_err(|e| refuse("invalid_image", e.to_string()))?;
        *msg.header_mut() = Header { stamp_ns: stamp, seq: st.next_seq };
        st.next_seq += 1;
        st.last_stamp = Some(stamp);
        Ok(Some(msg))
    }
}

fn report_of<'a>(reports: &'a mut BTreeMap<String, TopicReport>, topic: &str) -> &'a mut TopicReport {
    if !reports.contains_key(topic) {
        reports.insert(topic.to_string(), TopicReport::default());
    }
    reports.get_mut(topic).expect("inserted above")
}

fn gripper(st: &StreamState) -> Message {
    Message::Gripper(GripperState { header: Header::default(), width_m: st.width, force_n: st.force, command_force_n: st.command })
}

fn check_joint_state(js: &cdr::JointState) -> Result<(), Refusal> {
    let n = js.name.len();
    let ok = js.position.len() == n && (js.velocity.is_empty() || js.velocity.len() == n) && (js.effort.is_empty() || js.effort.len() == n);
    if !ok {
        return Err(refuse(
            "invalid_joint_state",
            format!("{n} names but {} positions, {} velocities, {} efforts", js.position.len(), js.velocity.len(), js.effort.len()),
        ));
    }
    Ok(())
}

fn decode(ty: RosType, payload: &[u8]) -> Result<Decoded<'_>, Refusal> {
    Ok(match ty {
        RosType::Image => Decoded::Image(cdr::decode(payload, ty.name())?),
        RosType::CompressedImage => Decoded::Compressed(cdr::decode(payload, ty.name())?),
        RosType::WrenchStamped => Decoded::Wrench(cdr::decode(payload, ty.name())?),
        RosType::JointState => Decoded::Joints(cdr::decode(payload, ty.name())?),
        RosType::Float64 => Decoded::Float(cdr::decode(payload, ty.name())?),
    })
}

/// A raw `sensor_msgs/Image` as an rgb8 or mono8 frame (rows repacked when
/// `step` pads them; BGR swapped; alpha dropped).
fn image_frame(stream: Stream, img: &cdr::Image) -> Result<Message, Refusal> {
    let (channels, order): (usize, [usize; 3]) = match img.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        other => return Err(refuse("unsupported_encoding", format!("image encoding `{other}` (rgb8, bgr8, rgba8, bgra8, mono8)"))),
    };
    let (w, h) = (img.width as usize, img.height as usize);
    if img.width > wire::MAX_IMAGE_DIM || img.height > wire::MAX_IMAGE_DIM || w == 0 || h == 0 {
        return Err(refuse("invalid_image", format!("{}x{} image", img.width, img.height)));
    }
    let row = w * channels;
    let step = img.step as usize;
    if step < row || img.data.len() < step * (h - 1) + row {
        return Err(refuse("invalid_image", format!("{}x{} {} needs step >= {row} and {} bytes; step {step}, {} bytes", w, h, img.encoding, step * (h - 1) + row, img.data.len())));
    }
    let (encoding, data) = if channels == 1 {
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            data.extend_from_slice(&img.data[y * step..y * step + w]);
        }
        (ImageEncoding::Mono8, data)
    } else if channels == 3 && order == [0, 1, 2] && step == row {
        (ImageEncoding::Rgb8, img.data[..w * h * 3].to_vec())
    } else {
        let mut data = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            let r = &img.data[y * step..y * step + row];
            for px in r.chunks_exact(channels) {
                data.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
            }
        }
        (ImageEncoding::Rgb8, data)
    };
    let frame = ImageFrame { header: Header::default(), width: img.width, height: img.height, encoding, data };
    Ok(Message::image(stream, frame).expect("image routes feed image streams"))
}

/// A `sensor_msgs/CompressedImage` (JPEG or PNG, told by its bytes). A JPEG
/// is passed through as it came — `ImageEncoding::Jpeg`, its size read from
/// its header (no decode here: the windowing core decodes it once, and
/// counts one whose body does not decode); a PNG is decoded to rgb8 (the
/// wire format has no PNG encoding yet).
fn compressed_frame(stream: Stream, img: &cdr::CompressedImage) -> Result<Message, Refusal> {
    let format = match image::guess_format(img.data) {
        Ok(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        _ => {
            let f = img.format.to_ascii_lowercase();
            let reason = if f.contains("jpeg") || f.contains("jpg") || f.contains("png") { "invalid_image" } else { "unsupported_encoding" };
            return Err(refuse(reason, format!("compressed image format `{}` is not a JPEG or PNG stream", img.format)));
        }
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(img.data), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(wire::MAX_IMAGE_DIM);
    limits.max_image_height = Some(wire::MAX_IMAGE_DIM);
    limits.max_alloc = Some(wire::MAX_IMAGE_BYTES as u64 * 2);
    reader.limits(limits);
    if format == image::ImageFormat::Jpeg {
        let (width, height) =
            reader.into_dimensions().map_err(|e| refuse("invalid_image", format!("{format:?} header: {e}")))?;
        if width == 0 || height == 0 || img.data.len() > wire::MAX_IMAGE_BYTES {
            return Err(refuse("invalid_image", format!("{width}x{height} JPEG of {} bytes", img.data.len())));
        }
        let frame = ImageFrame { header: Header::default(), width, height, encoding: ImageEncoding::Jpeg, data: img.data.to_vec() };
        return Ok(Message::image(stream, frame).expect("image routes feed image streams"));
    }
    let decoded = reader.decode().map_err(|e| refuse("invalid_image", format!("{format:?}: {e}")))?;
    let rgb = decoded.to_rgb8();
    let frame = ImageFrame { header: Header::default(), width: rgb.width(), height: rgb.height(), encoding: ImageEncoding::Rgb8, data: rgb.into_raw() };
    Ok(Message::image(stream, frame).expect("image routes feed image streams"))
}

/// At most one log line per (topic, reason) every 5 s, saying how many were
/// suppressed in between.
#[derive(Default)]
struct LogLimiter {
    last: BTreeMap<(String, &'static str), (std::time::Instant, u64)>,
}

impl LogLimiter {
    fn warn(&mut self, topic: &str, reason: &'static str, detail: &str) {
        let now = std::time::Instant::now();
        match self.last.get_mut(&(topic.to_string(), reason)) {
            Some((t, n)) if now.duration_since(*t) < std::time::Duration::from_secs(5) => *n += 1,
            Some((t, n)) => {
                tracing::warn!(topic, reason, suppressed = *n, "ROS 2 sample dropped: {detail}");
                *t = now;
                *n = 0;
            }
            None => {
                tracing::warn!(topic, reason, "ROS 2 sample dropped: {detail}");
                self.last.insert((topic.to_string(), reason), (now, 0));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cdr::{encode, Float64 as RosF64, Header as RosHeader, JointState as RosJs, Time};
    use crate::map::TopicMap;

    fn fleet_map() -> CheckedMap {
        let text = r#"
robots = ["a1", "a2"]
[[topics]]
topic = "/js"
type = "sensor_msgs/msg/JointState"
stream = "joints"
joints = ["j1", "j2", "j3", "j4", "j5", "j6"]
[[topics]]
topic = "/js"
type = "sensor_msgs/msg/JointState"
stream = "gripper"
width_joint = "f"
force_joint = "f"
[[topics]]
topic = "/cmd"
type = "std_msgs/msg/Float64"
stream = "gripper"
field = "command"
stamp = "receive"
"#;
        toml::from_str::<TopicMap>(text).unwrap().check().unwrap()
    }

    fn js(ns: i64, names: &[&str], pos: Vec<f64>, vel: Vec<f64>, eff: Vec<f64>) -> Vec<u8> {
        encode(&RosJs {
            header: RosHeader { stamp: Time::from_ns(ns), frame_id: String::new() },
            name: names.iter().map(|s| s.to_string()).collect(),
            position: pos,
            velocity: vel,
            effort: eff,
        })
    }

    #[test]
    fn one_topic_feeds_two_streams_and_the_gripper_holds_its_command() {
        let map = fleet_map();
        let index = map.topic_index();
        let mut c = Converter::new(map);
        let a2 = RobotId::new("a2").unwrap();
        let (_, ty, routes) = index["/a2/js"].clone();
        let names = ["j6", "f", "j1", "j2", "j3", "j4", "j5", "extra"];
        let pos = vec![6.0, 0.04, 1.0, 2.0, 3.0, 4.0, 5.0, 9.0];
        let mut out = Vec::new();
        // No velocities: zero velocities, noted.
        c.accept(&a2, "/a2/js", ty, &routes, &js(10, &names, pos.clone(), vec![], vec![0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0, &mut out);
        let (_, fty, froutes) = index["/a2/cmd"].clone();
        c.accept(&a2, "/a2/cmd", fty, &froutes, &encode(&RosF64 { data: 12.5 }), 15, &mut out);
        c.accept(&a2, "/a2/js", ty, &routes, &js(20, &names, pos, vec![0.5; 8], vec![0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0, &mut out);
        assert_eq!(out.len(), 4);
        match (&out[0], &out[1], &out[3]) {
            (Message::Joints(j), Message::Gripper(g0), Message::Gripper(g1)) => {
                assert_eq!(j.position, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
                assert_eq!(j.velocity, [0.0; 6]);
                assert_eq!((j.header.stamp_ns, j.header.seq), (10, 0));
                assert_eq!((g0.width_m, g0.force_n, g0.command_force_n), (0.04, 3.0, 0.0));
                assert_eq!((g1.force_n, g1.command_force_n, g1.header.seq, g1.header.stamp_ns), (4.0, 12.5, 1, 20));
            }
            other => panic!("{other:?}"),
        }
        let r = &c.reports()["/a2/js"];
        assert_eq!((r.received, r.emitted, r.notes["no_velocity"]), (2, 4, 1));
        assert_eq!(c.reports()["/a2/cmd"].held, 1);
        // Arrays of different lengths; a missing joint: refused for each stream, counted.
        c.accept(&a2, "/a2/js", ty, &routes, &js(30, &names, vec![1.0], vec![], vec![]), 0, &mut out);
        c.accept(&a2, "/a2/js", ty, &routes, &js(40, &["x"], vec![1.0], vec![], vec![]), 0, &mut out);
        let r = &c.reports()["/a2/js"];
        assert_eq!((r.dropped["invalid_joint_state"], r.dropped["missing_joint"], r.emitted), (2, 2, 4));
    }
}
