//! The Zenoh key-expression layout of a TEMU fleet. No other code writes a
//! key string by hand: publishers use [`key`] / [`stream_key`], subscribers
//! the selectors below, and anything that receives a sample parses its key
//! with [`parse`].
//!
//! # Invariants
//!
//! - Every key is `temu/v1/...` ([`ROOT`], [`VERSION`]); the version chunk
//!   changes only with an incompatible change of this layout (not with
//!   [`crate::messages::SCHEMA_VERSION`], which the wire prefix carries).
//! - Robot ids, service names and instance names are single, wildcard-free
//!   chunks (see [`RobotId`] and [`liveliness_key`]), so a key built here is
//!   a concrete Zenoh key and [`parse`] ∘ [`key`] is the identity.
//! - Robot ids cannot start with `@`, so no robot key collides with the
//!   service chunk `@service`. Zenoh treats a chunk starting with `@` as
//!   *verbatim*: `*` and `**` never match it, so the fleet selectors below do
//!   not see liveliness tokens and vice versa.
//!
//! # Layout
//!
//! ```text
//! temu/v1/<robot>/sensor/<stream>        the 7 sensor streams: tactile rgb side_cam
//!                                        top_cam ft gripper joints (Stream::name)
//! temu/v1/<robot>/episode/events         Stream::Events
//! temu/v1/<robot>/window                 feature windows
//! temu/v1/<robot>/prediction             slip predictions
//! temu/v1/<robot>/alert/slip             slip alerts (the predictive model, Task::Predictive)
//! temu/v1/<robot>/window/onset           the slip-onset model's windows (Task::Onset)
//! temu/v1/<robot>/prediction/onset       its predictions
//! temu/v1/<robot>/alert/slipping         its "slipping now" alerts
//! temu/v1/@service/<service>/<instance>  liveliness token of a running service
//! ```
//!
//! # Selectors
//!
//! - [`fleet`]: `temu/v1/**` — every robot key (not the liveliness tokens).
//! - [`topic_selector`]: `temu/v1/<robot or *>/<topic>`, e.g. `temu/v1/*/prediction`.
//! - [`all_streams`]: the sensor and event keys of one or all robots. No single
//!   key expression matches exactly those: `temu/v1/*/*/*` also matches
//!   `alert/slip`, so it returns two selectors, `.../sensor/*` and
//!   `.../episode/events`; declare one subscriber per selector.
//! - [`liveliness_selector`]: `temu/v1/@service/**` or `temu/v1/@service/<service>/*`.
#![forbid(unsafe_code)]

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::messages::Stream;

/// First chunk of every key.
pub const ROOT: &str = "temu";
/// Second chunk of every key: the version of this key layout.
pub const VERSION: &str = "v1";
/// The chunk under which services declare liveliness tokens.
pub const SERVICE_CHUNK: &str = "@service";

/// The chunk after the version of a service's control queryables.
pub const CONTROL_CHUNK: &str = "@control";

/// Why a key, key chunk or name is not what the layout allows.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum KeyError {
    /// The first chunk is not [`ROOT`].
    #[error("key does not start with {ROOT:?}: found {found:?}")]
    WrongRoot { found: String },
    /// The second chunk is not [`VERSION`].
    #[error("key layout version {found:?}, this build speaks {VERSION:?}")]
    WrongVersion { found: String },
    /// A robot id, service or instance name breaks the chunk rules.
    #[error("invalid {what} {name:?}: {problem}")]
    InvalidName { what: &'static str, name: String, problem: NameProblem },
    /// `sensor/<stream>` names no sensor stream.
    #[error("unknown sensor stream {found:?}")]
    UnknownStream { found: String },
    /// A chunk is not one the layout allows at this position (0-based).
    #[error("unexpected chunk {found:?} at position {position}, expected {expected}")]
    UnexpectedChunk { position: usize, found: String, expected: &'static str },
    /// The key ends before the chunk at this position (0-based).
    #[error("key ends before chunk {position}, expected {expected}")]
    MissingChunk { position: usize, expected: &'static str },
    /// The key goes on after a complete topic.
    #[error("unexpected trailing chunks {extra:?} from position {position}")]
    TrailingChunks { position: usize, extra: String },
}

/// What is wrong with a name (see [`KeyError::InvalidName`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NameProblem {
    #[error("empty")]
    Empty,
    #[error("{len} bytes, more than {max}")]
    TooLong { len: usize, max: usize },
    #[error("character {0:?} not allowed")]
    BadChar(char),
}

/// Longest robot id, service name or instance name, bytes.
pub const MAX_ID_LEN: usize = 64;

/// Checks a name chunk: 1..=[`MAX_ID_LEN`] bytes, each accepted by `ok`.
/// The allowed sets exclude `/` and every Zenoh special character
/// (`*`, `$`, `?`, `#`, `@`), so the name is one concrete chunk.
fn check_name(what: &'static str, name: &str, ok: fn(char) -> bool) -> Result<(), KeyError> {
    let problem = if name.is_empty() {
        Some(NameProblem::Empty)
    } else if name.len() > MAX_ID_LEN {
        Some(NameProblem::TooLong { len: name.len(), max: MAX_ID_LEN })
    } else {
        name.chars().find(|&c| !ok(c)).map(NameProblem::BadChar)
    };
    match problem {
        None => Ok(()),
        Some(problem) => Err(KeyError::InvalidName { what, name: name.to_owned(), problem }),
    }
}

fn robot_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_' || c == '-'
}

/// Service and instance names also allow `.`, for host names.
fn service_char(c: char) -> bool {
    robot_char(c) || c == '.'
}

/// A robot's id: 1..=64 characters of `[A-Za-z0-9_-]`. It is one key chunk
/// and the archive's `robot=<id>` partition value. Serialized as a string,
/// validated on deserialization.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct RobotId(String);

impl RobotId {
    /// Validates `id`.
    pub fn new(id: impl Into<String>) -> Result<RobotId, KeyError> {
        let id = id.into();
        check_name("robot id", &id, robot_char)?;
        Ok(RobotId(id))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn into_string(self) -> String {
        self.0
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl AsRef<str> for RobotId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl FromStr for RobotId {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RobotId::new(s)
    }
}

impl TryFrom<&str> for RobotId {
    type Error = KeyError;
    fn try_from(s: &str) -> Result<Self, Self::Error> {
        RobotId::new(s)
    }
}

impl TryFrom<String> for RobotId {
    type Error = KeyError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        RobotId::new(s)
    }
}

impl From<RobotId> for String {
    fn from(id: RobotId) -> String {
        id.0
    }
}

/// What a robot publishes: one key per (robot, topic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// A sensor stream, or [`Stream::Events`].
    Stream(Stream),
    /// Feature windows.
    Window,
    /// Slip predictions.
    Prediction,
    /// Slip alerts.
    SlipAlert,
    /// The windowing service's queryable answering with its window spec.
    WindowSpec,
    /// Feature windows of the slip-onset model ([`Task::Onset`]).
    OnsetWindow,
    /// The spec queryable of a windowing service making onset windows.
    OnsetWindowSpec,
    /// Predictions of the slip-onset model.
    OnsetPrediction,
    /// "Slipping now" alerts of the slip-onset model.
    SlippingAlert,
}

/// What a model predicts, and so which keys its windows, predictions and
/// alerts use. Today's keys belong to [`Task::Predictive`]; the slip-onset
/// model's go beside them, so consumers of `alert/slip` see nothing new.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Instability foreseen from the window ending where the shake starts
    /// (the seeds' task): `window`, `prediction`, `alert/slip`.
    #[default]
    Predictive,
    /// Slipping now, at each tactile frame: `window/onset`,
    /// `prediction/onset`, `alert/slipping`.
    Onset,
}

impl Task {
    pub const ALL: [Task; 2] = [Task::Predictive, Task::Onset];

    /// The task's name (`predictive`, `onset`), as in model metadata.
    pub const fn name(self) -> &'static str {
        match self {
            Task::Predictive => "predictive",
            Task::Onset => "onset",
        }
    }

    pub fn from_name(name: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.name() == name)
    }

    pub const fn window_topic(self) -> Topic {
        match self {
            Task::Predictive => Topic::Window,
            Task::Onset => Topic::OnsetWindow,
        }
    }

    pub const fn spec_topic(self) -> Topic {
        match self {
            Task::Predictive => Topic::WindowSpec,
            Task::Onset => Topic::OnsetWindowSpec,
        }
    }

    pub const fn prediction_topic(self) -> Topic {
        match self {
            Task::Predictive => Topic::Prediction,
            Task::Onset => Topic::OnsetPrediction,
        }
    }

    pub const fn alert_topic(self) -> Topic {
        match self {
            Task::Predictive => Topic::SlipAlert,
            Task::Onset => Topic::SlippingAlert,
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Topic {
    /// Every topic: the streams in tag order, then window, prediction, alert.
    pub const ALL: [Topic; 16] = [
        Topic::Stream(Stream::Tactile),
        Topic::Stream(Stream::Rgb),
        Topic::Stream(Stream::SideCam),
        Topic::Stream(Stream::TopCam),
        Topic::Stream(Stream::ForceTorque),
        Topic::Stream(Stream::Gripper),
        Topic::Stream(Stream::Joints),
        Topic::Stream(Stream::Events),
        Topic::Window,
        Topic::Prediction,
        Topic::SlipAlert,
        Topic::WindowSpec,
        Topic::OnsetWindow,
        Topic::OnsetWindowSpec,
        Topic::OnsetPrediction,
        Topic::SlippingAlert,
    ];

    /// The chunks after the robot id, joined by `/`.
    pub const fn suffix(self) -> &'static str {
        match self {
            Topic::Stream(Stream::Tactile) => "sensor/tactile",
            Topic::Stream(Stream::Rgb) => "sensor/rgb",
            Topic::Stream(Stream::SideCam) => "sensor/side_cam",
            Topic::Stream(Stream::TopCam) => "sensor/top_cam",
            Topic::Stream(Stream::ForceTorque) => "sensor/ft",
            Topic::Stream(Stream::Gripper) => "sensor/gripper",
            Topic::Stream(Stream::Joints) => "sensor/joints",
            Topic::Stream(Stream::Events) => "episode/events",
            Topic::Window => "window",
            Topic::Prediction => "prediction",
            Topic::SlipAlert => "alert/slip",
            Topic::WindowSpec => "window/spec",
            Topic::OnsetWindow => "window/onset",
            Topic::OnsetWindowSpec => "window/onset/spec",
            Topic::OnsetPrediction => "prediction/onset",
            Topic::SlippingAlert => "alert/slipping",
        }
    }
}

impl From<Stream> for Topic {
    fn from(s: Stream) -> Topic {
        Topic::Stream(s)
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.suffix())
    }
}

fn prefix_chunk(robot: Option<&RobotId>) -> &str {
    robot.map_or("*", RobotId::as_str)
}

/// The key `robot` publishes `topic` on.
pub fn key(robot: &RobotId, topic: Topic) -> String {
    format!("{ROOT}/{VERSION}/{robot}/{}", topic.suffix())
}

/// The key `robot` publishes `stream` on.
pub fn stream_key(robot: &RobotId, stream: Stream) -> String {
    key(robot, Topic::Stream(stream))
}

/// Parses a concrete robot key (as on a received sample) into its robot and
/// topic. Rejects wildcards, liveliness keys and anything outside the layout.
pub fn parse(key: &str) -> Result<(RobotId, Topic), KeyError> {
    let mut chunks = key.split('/');
    check_root(&mut chunks)?;
    let robot = chunks.next().ok_or(KeyError::MissingChunk { position: 2, expected: "a robot id" })?;
    let robot = RobotId::new(robot)?;
    let expected_topic = "sensor, episode, window, prediction or alert";
    let kind = chunks.next().ok_or(KeyError::MissingChunk { position: 3, expected: expected_topic })?;
    let mut next = |expected: &'static str| chunks.next().ok_or(KeyError::MissingChunk { position: 4, expected });
    let topic = match kind {
        "sensor" => {
            let name = next("a sensor stream name")?;
            match Stream::from_name(name) {
                Some(s) if s != Stream::Events => Topic::Stream(s),
                _ => return Err(KeyError::UnknownStream { found: name.to_owned() }),
            }
        }
        "episode" => match next("events")? {
            "events" => Topic::Stream(Stream::Events),
            found => {
                return Err(KeyError::UnexpectedChunk { position: 4, found: found.to_owned(), expected: "events" })
            }
        },
        "alert" => match next("slip or slipping")? {
            "slip" => Topic::SlipAlert,
            "slipping" => Topic::SlippingAlert,
            found => {
                return Err(KeyError::UnexpectedChunk {
                    position: 4,
                    found: found.to_owned(),
                    expected: "slip or slipping",
                })
            }
        },
        "window" => match chunks.next() {
            None => return Ok((robot, Topic::Window)),
            Some("spec") => Topic::WindowSpec,
            Some("onset") => match chunks.next() {
                None => return Ok((robot, Topic::OnsetWindow)),
                Some("spec") => Topic::OnsetWindowSpec,
                Some(found) => {
                    return Err(KeyError::UnexpectedChunk {
                        position: 5,
                        found: found.to_owned(),
                        expected: "spec or nothing",
                    })
                }
            },
            Some(found) => {
                return Err(KeyError::UnexpectedChunk {
                    position: 4,
                    found: found.to_owned(),
                    expected: "spec, onset or nothing",
                })
            }
        },
        "prediction" => match chunks.next() {
            None => return Ok((robot, Topic::Prediction)),
            Some("onset") => Topic::OnsetPrediction,
            Some(found) => {
                return Err(KeyError::UnexpectedChunk { position: 4, found: found.to_owned(), expected: "onset or nothing" })
            }
        },
        found => {
            return Err(KeyError::UnexpectedChunk { position: 3, found: found.to_owned(), expected: expected_topic })
        }
    };
    check_end(chunks, 3 + topic.suffix().split('/').count())?;
    Ok((robot, topic))
}

/// The robot chunk of a TEMU key (`temu/v1/<robot>/…`), borrowed and not
/// validated: what routes a sample to its robot's queue before it is parsed
/// ([`parse`] checks it). `None` when the key is not under `temu/v1`.
pub fn robot_chunk(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?.strip_prefix(VERSION)?.strip_prefix('/')?;
    Some(rest.split('/').next().unwrap_or(rest))
}

fn check_root<'a>(chunks: &mut impl Iterator<Item = &'a str>) -> Result<(), KeyError> {
    // `split` yields at least one chunk, so the root is never "missing".
    match chunks.next().unwrap_or("") {
        ROOT => {}
        found => return Err(KeyError::WrongRoot { found: found.to_owned() }),
    }
    match chunks.next() {
        Some(VERSION) => Ok(()),
        Some(found) => Err(KeyError::WrongVersion { found: found.to_owned() }),
        None => Err(KeyError::MissingChunk { position: 1, expected: VERSION }),
    }
}

fn check_end<'a>(chunks: impl Iterator<Item = &'a str>, position: usize) -> Result<(), KeyError> {
    let extra: Vec<&str> = chunks.collect();
    if extra.is_empty() {
        Ok(())
    } else {
        Err(KeyError::TrailingChunks { position, extra: extra.join("/") })
    }
}

/// The liveliness token of one running service instance:
/// `temu/v1/@service/<service>/<instance>`. Both names are 1..=64 characters
/// of `[A-Za-z0-9_.-]`.
pub fn liveliness_key(service: &str, instance: &str) -> Result<String, KeyError> {
    check_name("service name", service, service_char)?;
    check_name("instance name", instance, service_char)?;
    Ok(format!("{ROOT}/{VERSION}/{SERVICE_CHUNK}/{service}/{instance}"))
}

/// A control queryable of one running service instance:
/// `temu/v1/@control/<service>/<instance>/<command>` (e.g. the inference
/// service's `reload`). Names as in [`liveliness_key`]; the command too.
pub fn control_key(service: &str, instance: &str, command: &str) -> Result<String, KeyError> {
    check_name("service name", service, service_char)?;
    check_name("instance name", instance, service_char)?;
    check_name("command name", command, service_char)?;
    Ok(format!("{ROOT}/{VERSION}/{CONTROL_CHUNK}/{service}/{instance}/{command}"))
}

/// Selector of one command of every instance of a service
/// (`temu/v1/@control/<service>/*/<command>`).
pub fn control_selector(service: &str, command: &str) -> Result<String, KeyError> {
    check_name("service name", service, service_char)?;
    check_name("command name", command, service_char)?;
    Ok(format!("{ROOT}/{VERSION}/{CONTROL_CHUNK}/{service}/*/{command}"))
}

/// Inverse of [`liveliness_key`]: `(service, instance)`.
pub fn parse_liveliness(key: &str) -> Result<(String, String), KeyError> {
    let mut chunks = key.split('/');
    check_root(&mut chunks)?;
    match chunks.next() {
        Some(SERVICE_CHUNK) => {}
        Some(found) => {
            return Err(KeyError::UnexpectedChunk { position: 2, found: found.to_owned(), expected: SERVICE_CHUNK })
        }
        None => return Err(KeyError::MissingChunk { position: 2, expected: SERVICE_CHUNK }),
    }
    let service = chunks.next().ok_or(KeyError::MissingChunk { position: 3, expected: "a service name" })?;
    let instance = chunks.next().ok_or(KeyError::MissingChunk { position: 4, expected: "an instance name" })?;
    check_name("service name", service, service_char)?;
    check_name("instance name", instance, service_char)?;
    check_end(chunks, 5)?;
    Ok((service.to_owned(), instance.to_owned()))
}

/// Selector of the liveliness tokens of every service, or of every instance
/// of one service.
pub fn liveliness_selector(service: Option<&str>) -> Result<String, KeyError> {
    match service {
        None => Ok(format!("{ROOT}/{VERSION}/{SERVICE_CHUNK}/**")),
        Some(s) => {
            check_name("service name", s, service_char)?;
            Ok(format!("{ROOT}/{VERSION}/{SERVICE_CHUNK}/{s}/*"))
        }
    }
}

/// Selectors matching exactly the keys of the sensor streams and episode
/// events ([`Stream::ALL`]) of one robot, or of every robot with `None`.
/// Two selectors, because no single key expression matches `sensor/<s>` and
/// `episode/events` without also matching `alert/slip`.
pub fn all_streams(robot: Option<&RobotId>) -> Vec<String> {
    let r = prefix_chunk(robot);
    vec![format!("{ROOT}/{VERSION}/{r}/sensor/*"), format!("{ROOT}/{VERSION}/{r}/episode/events")]
}

/// Selector of one topic of one robot, or of every robot with `None`
/// (e.g. `temu/v1/*/prediction`).
pub fn topic_selector(robot: Option<&RobotId>, topic: Topic) -> String {
    format!("{ROOT}/{VERSION}/{}/{}", prefix_chunk(robot), topic.suffix())
}

/// Selectors of one topic for these robots: one key per robot, or the
/// every-robot selector when `robots` is empty (a service's `robots = []`).
pub fn topic_selectors(robots: &[RobotId], topic: Topic) -> Vec<String> {
    if robots.is_empty() {
        vec![topic_selector(None, topic)]
    } else {
        robots.iter().map(|r| key(r, topic)).collect()
    }
}

/// Selector of every key of one robot (`temu/v1/<robot>/**`).
pub fn robot_selector(robot: &RobotId) -> String {
    format!("{ROOT}/{VERSION}/{robot}/**")
}

/// Selector of every robot key of the fleet: `temu/v1/**`. It does not match
/// the liveliness tokens (`@service` is a verbatim chunk).
pub fn fleet() -> String {
    format!("{ROOT}/{VERSION}/**")
}
