//! The message types of every PoseIt stream.
//!
//! Invariants every producer keeps and every consumer may rely on:
//! - `Header::stamp_ns` is the *sensor* time of the sample, in nanoseconds on the
//!   source's clock (the simulator's clock starts at 0 for each robot; a real
//!   robot uses its own monotonic or wall clock). It is never the moment the
//!   message was published.
//! - `Header::seq` counts messages of one (robot, stream) from 0 without gaps at
//!   the source; a gap seen downstream means a lost message.
//! - Raw image encodings (`Rgb8`, `Mono8`) carry exactly
//!   `width * height * bytes_per_pixel` bytes, row-major, top row first.
//!
//! Units are SI: newtons, newton-metres, metres, radians, radians per second.

use serde::{Deserialize, Serialize};

/// Version of the message layouts in this module. It is written into every
/// wire message and into the archive manifest; bump it on any layout change.
pub const SCHEMA_VERSION: u16 = 1;

/// One archived / published stream of a robot. The stream of a message fixes
/// its type: it is the wire message tag and the archive partition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stream {
    /// GelSight tactile frames.
    Tactile,
    /// Main (full-view) RGB camera.
    Rgb,
    /// Side RGB camera.
    SideCam,
    /// Top RGB camera.
    TopCam,
    /// Wrist force/torque sensor.
    #[serde(rename = "ft")]
    ForceTorque,
    /// Gripper width, measured force and grasp-force command.
    Gripper,
    /// Arm joint positions and velocities.
    Joints,
    /// Episode events: phase starts, per-phase outcomes, ground truth.
    Events,
}

impl Stream {
    /// Every stream, in tag order.
    pub const ALL: [Stream; 8] = [
        Stream::Tactile,
        Stream::Rgb,
        Stream::SideCam,
        Stream::TopCam,
        Stream::ForceTorque,
        Stream::Gripper,
        Stream::Joints,
        Stream::Events,
    ];

    /// The image streams.
    pub const IMAGES: [Stream; 4] = [Stream::Tactile, Stream::Rgb, Stream::SideCam, Stream::TopCam];

    /// The stream's name in keys, archive partitions and configs.
    pub const fn name(self) -> &'static str {
        match self {
            Stream::Tactile => "tactile",
            Stream::Rgb => "rgb",
            Stream::SideCam => "side_cam",
            Stream::TopCam => "top_cam",
            Stream::ForceTorque => "ft",
            Stream::Gripper => "gripper",
            Stream::Joints => "joints",
            Stream::Events => "events",
        }
    }

    /// Inverse of [`Stream::name`].
    pub fn from_name(name: &str) -> Option<Stream> {
        Stream::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The wire message-type tag (1-based; 0 is never valid).
    pub const fn tag(self) -> u8 {
        match self {
            Stream::Tactile => 1,
            Stream::Rgb => 2,
            Stream::SideCam => 3,
            Stream::TopCam => 4,
            Stream::ForceTorque => 5,
            Stream::Gripper => 6,
            Stream::Joints => 7,
            Stream::Events => 8,
        }
    }

    /// Inverse of [`Stream::tag`].
    pub fn from_tag(tag: u8) -> Option<Stream> {
        Stream::ALL.into_iter().find(|s| s.tag() == tag)
    }

    /// Whether messages of this stream are [`ImageFrame`]s.
    pub const fn is_image(self) -> bool {
        matches!(self, Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam)
    }
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Sensor timestamp and per-stream sequence number, carried by every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct Header {
    /// Sensor time of the sample, nanoseconds.
    pub stamp_ns: i64,
    /// Per-(robot, stream) sequence number, from 0.
    pub seq: u64,
}

/// Pixel encoding of an [`ImageFrame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoding {
    /// 3 bytes per pixel, R G B.
    Rgb8,
    /// 1 byte per pixel.
    Mono8,
    /// A JPEG file (as PoseIt stores its frames); `width`/`height` are the decoded size.
    Jpeg,
}

impl ImageEncoding {
    pub const ALL: [ImageEncoding; 3] = [ImageEncoding::Rgb8, ImageEncoding::Mono8, ImageEncoding::Jpeg];

    pub const fn name(self) -> &'static str {
        match self {
            ImageEncoding::Rgb8 => "rgb8",
            ImageEncoding::Mono8 => "mono8",
            ImageEncoding::Jpeg => "jpeg",
        }
    }

    pub fn from_name(name: &str) -> Option<ImageEncoding> {
        ImageEncoding::ALL.into_iter().find(|e| e.name() == name)
    }

    pub const fn tag(self) -> u8 {
        match self {
            ImageEncoding::Rgb8 => 1,
            ImageEncoding::Mono8 => 2,
            ImageEncoding::Jpeg => 3,
        }
    }

    pub fn from_tag(tag: u8) -> Option<ImageEncoding> {
        ImageEncoding::ALL.into_iter().find(|e| e.tag() == tag)
    }

    /// Bytes per pixel of a raw encoding; `None` for compressed ones.
    pub const fn bytes_per_pixel(self) -> Option<usize> {
        match self {
            ImageEncoding::Rgb8 => Some(3),
            ImageEncoding::Mono8 => Some(1),
            ImageEncoding::Jpeg => None,
        }
    }
}

/// A camera or GelSight frame. Which camera is given by the stream.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageFrame {
    pub header: Header,
    pub width: u32,
    pub height: u32,
    pub encoding: ImageEncoding,
    pub data: Vec<u8>,
}

impl ImageFrame {
    /// The byte length a raw frame of this size must have, or `None` for a
    /// compressed encoding or a size that overflows `usize`.
    pub fn expected_len(&self) -> Option<usize> {
        let bpp = self.encoding.bytes_per_pixel()?;
        (self.width as usize).checked_mul(self.height as usize)?.checked_mul(bpp)
    }
}

/// One reading of the wrist force/torque sensor, in the sensor frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ForceTorque {
    pub header: Header,
    /// Fx, Fy, Fz in newtons.
    pub force: [f32; 3],
    /// Tx, Ty, Tz in newton-metres.
    pub torque: [f32; 3],
}

/// Gripper state and the grasp-force command (PoseIt's GF).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GripperState {
    pub header: Header,
    /// Opening between the fingers, metres.
    pub width_m: f32,
    /// Measured grip (normal) force, newtons.
    pub force_n: f32,
    /// Commanded grasp force, newtons.
    pub command_force_n: f32,
}

/// Arm joint state of a 6-DoF arm.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    /// Joint positions, radians.
    pub position: [f32; 6],
    /// Joint velocities, radians per second.
    pub velocity: [f32; 6],
}

/// The phases of a PoseIt grasp, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Grasping,
    Pose,
    Stability,
    Retract,
    Release,
    /// The episode is over (PoseIt's `fin`).
    Done,
}

impl Phase {
    pub const ALL: [Phase; 6] =
        [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract, Phase::Release, Phase::Done];

    pub const fn name(self) -> &'static str {
        match self {
            Phase::Grasping => "grasping",
            Phase::Pose => "pose",
            Phase::Stability => "stability",
            Phase::Retract => "retract",
            Phase::Release => "release",
            Phase::Done => "done",
        }
    }

    pub fn from_name(name: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.name() == name)
    }

    pub const fn tag(self) -> u8 {
        match self {
            Phase::Grasping => 1,
            Phase::Pose => 2,
            Phase::Stability => 3,
            Phase::Retract => 4,
            Phase::Release => 5,
            Phase::Done => 6,
        }
    }

    pub fn from_tag(tag: u8) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.tag() == tag)
    }
}

/// Result of a phase, as PoseIt labels it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Pass,
    Slip,
    Drop,
}

impl Outcome {
    pub const ALL: [Outcome; 3] = [Outcome::Pass, Outcome::Slip, Outcome::Drop];

    pub const fn name(self) -> &'static str {
        match self {
            Outcome::Pass => "pass",
            Outcome::Slip => "slip",
            Outcome::Drop => "drop",
        }
    }

    pub fn from_name(name: &str) -> Option<Outcome> {
        Outcome::ALL.into_iter().find(|o| o.name() == name)
    }

    pub const fn tag(self) -> u8 {
        match self {
            Outcome::Pass => 0,
            Outcome::Slip => 1,
            Outcome::Drop => 2,
        }
    }

    pub fn from_tag(tag: u8) -> Option<Outcome> {
        Outcome::ALL.into_iter().find(|o| o.tag() == tag)
    }

    /// The seeds' binary label: pass = 0 (stable), slip or drop = 1 (unstable).
    pub const fn is_unstable(self) -> bool {
        !matches!(self, Outcome::Pass)
    }
}

/// What an [`EpisodeEvent`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum EventKind {
    /// A phase started at `header.stamp_ns`.
    PhaseStart { phase: Phase },
    /// A phase ended with this outcome (published when the phase ends).
    PhaseOutcome { phase: Phase, outcome: Outcome },
    /// Ground truth of the episode, published once at its end when the source
    /// knows it (the simulator does; a real robot may not).
    GroundTruth {
        /// The seeds' label: stability outcome slip/drop = true, pass = false;
        /// `None` when the episode ended before the stability phase.
        unstable: Option<bool>,
        /// Start of the gross slip that made the episode unstable, sensor ns.
        slip_onset_ns: Option<i64>,
        /// P(unstable | hidden physics), estimated by the simulator's
        /// full-information oracle.
        oracle_p_unstable: Option<f32>,
        /// P(unstable | what the sensors could observe), estimated by the
        /// simulator's observable oracle (friction and actual grip force
        /// redrawn from their priors in each rollout).
        observable_oracle_p_unstable: Option<f32>,
    },
    /// Ground truth of the object's slip in the hand: from `header.stamp_ns`
    /// on, the object is slipping (`true`: gross slip at the contact, the
    /// load beyond what friction holds) or not (`false`: stuck, dropped, or
    /// not held). A source that knows it (the simulator) reports the state
    /// when the episode starts and at every change, in real time; the
    /// episodes table summarises the changes as slip intervals. A real robot
    /// has no such sensor and sends none.
    SlipState { slipping: bool },
}

/// An episode event. Every event repeats the episode's identity so a consumer
/// that joins mid-episode still knows what it is looking at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEvent {
    pub header: Header,
    /// Episode number, unique per robot.
    pub episode: u64,
    /// Object name (at most [`MAX_NAME_LEN`] bytes of UTF-8).
    pub object: String,
    /// Grasp-force level, newtons (PoseIt: 5, 15, 40 or 80).
    pub force_level_n: f32,
    /// Holding-pose index (PoseIt: 0..16).
    pub pose: u8,
    pub kind: EventKind,
}

/// Longest object name a message may carry, bytes.
pub const MAX_NAME_LEN: usize = 255;

/// A message of any stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    Tactile(ImageFrame),
    Rgb(ImageFrame),
    SideCam(ImageFrame),
    TopCam(ImageFrame),
    ForceTorque(ForceTorque),
    Gripper(GripperState),
    Joints(JointState),
    Event(EpisodeEvent),
}

impl Message {
    pub fn stream(&self) -> Stream {
        match self {
            Message::Tactile(_) => Stream::Tactile,
            Message::Rgb(_) => Stream::Rgb,
            Message::SideCam(_) => Stream::SideCam,
            Message::TopCam(_) => Stream::TopCam,
            Message::ForceTorque(_) => Stream::ForceTorque,
            Message::Gripper(_) => Stream::Gripper,
            Message::Joints(_) => Stream::Joints,
            Message::Event(_) => Stream::Events,
        }
    }

    pub fn header(&self) -> &Header {
        match self {
            Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => &m.header,
            Message::ForceTorque(m) => &m.header,
            Message::Gripper(m) => &m.header,
            Message::Joints(m) => &m.header,
            Message::Event(m) => &m.header,
        }
    }

    pub fn header_mut(&mut self) -> &mut Header {
        match self {
            Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => &mut m.header,
            Message::ForceTorque(m) => &mut m.header,
            Message::Gripper(m) => &mut m.header,
            Message::Joints(m) => &mut m.header,
            Message::Event(m) => &mut m.header,
        }
    }

    /// Wraps an image frame as a message of the given image stream; `None` if
    /// `stream` is not an image stream.
    pub fn image(stream: Stream, frame: ImageFrame) -> Option<Message> {
        Some(match stream {
            Stream::Tactile => Message::Tactile(frame),
            Stream::Rgb => Message::Rgb(frame),
            Stream::SideCam => Message::SideCam(frame),
            Stream::TopCam => Message::TopCam(frame),
            _ => return None,
        })
    }

    /// The image frame, for messages of an image stream.
    pub fn as_image(&self) -> Option<&ImageFrame> {
        match self {
            Message::Tactile(m) | Message::Rgb(m) | Message::SideCam(m) | Message::TopCam(m) => Some(m),
            _ => None,
        }
    }
}
