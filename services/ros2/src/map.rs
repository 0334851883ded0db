//! The topic map: which ROS 2 topics feed which TEMU stream, and how.
//!
//! It is the `[ros2]` table of `temu ingest --source ros2 --config FILE`, and
//! `temu import rosbag --map FILE` reads the same file. Example (the complete
//! one is `deploy/config/ingest-ros2.toml`):
//!
//! ```toml
//! [ros2]
//! layout = "bridge"            # zenoh-bridge-ros2dds keys, or "rmw_zenoh"
//! robot = "arm1"               # every topic belongs to this robot …
//! # robots = ["arm1", "arm2"]  # … or topics are /<robot>/<topic> for each of these
//!
//! [[ros2.topics]]
//! topic = "/gelsight/image_raw"
//! type = "sensor_msgs/msg/Image"
//! stream = "tactile"
//!
//! [[ros2.topics]]
//! topic = "/joint_states"
//! type = "sensor_msgs/msg/JointState"
//! stream = "joints"
//! joints = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
//!           "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
//!
//! [[ros2.topics]]
//! topic = "/joint_states"             # the same topic can feed two streams
//! type = "sensor_msgs/msg/JointState"
//! stream = "gripper"
//! width_joint = "finger_joint"        # position → gripper width (m)
//! force_joint = "finger_joint"        # effort → gripper force (N); optional
//!
//! [[ros2.topics]]
//! topic = "/gripper/force_command"
//! type = "std_msgs/msg/Float64"
//! stream = "gripper"
//! field = "command"                   # the grasp-force command (N)
//! stamp = "receive"                   # Float64 has no header
//! ```
//!
//! A stream fed by several topics (the gripper: width and force from a
//! `JointState`, the command from a `Float64`) holds each field's latest
//! value (0 until the first arrives) and publishes when its *completing*
//! topic arrives, stamped by it: the topic marked `completes = true`, or by
//! default the stream's only topic with a header. Every other stream has
//! exactly one topic.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};
use temu_schemas::keys::RobotId;
use temu_schemas::Stream;

/// How ROS 2 topics appear as Zenoh keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// zenoh-bridge-ros2dds: the topic without its leading `/`, under the
    /// bridge's `namespace` when it has one.
    #[default]
    Bridge,
    /// rmw_zenoh (Jazzy and later): `<domain>/<topic>/<type>/RIHS01_<hash>`.
    RmwZenoh,
}

/// The ROS 2 message types TEMU reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RosType {
    #[serde(rename = "sensor_msgs/msg/Image")]
    Image,
    #[serde(rename = "sensor_msgs/msg/CompressedImage")]
    CompressedImage,
    #[serde(rename = "geometry_msgs/msg/WrenchStamped")]
    WrenchStamped,
    #[serde(rename = "sensor_msgs/msg/JointState")]
    JointState,
    #[serde(rename = "std_msgs/msg/Float64")]
    Float64,
}

impl RosType {
    pub const ALL: [RosType; 5] =
        [RosType::Image, RosType::CompressedImage, RosType::WrenchStamped, RosType::JointState, RosType::Float64];

    /// `pkg/msg/Type`, as in bags and the topic map.
    pub const fn name(self) -> &'static str {
        match self {
            RosType::Image => "sensor_msgs/msg/Image",
            RosType::CompressedImage => "sensor_msgs/msg/CompressedImage",
            RosType::WrenchStamped => "geometry_msgs/msg/WrenchStamped",
            RosType::JointState => "sensor_msgs/msg/JointState",
            RosType::Float64 => "std_msgs/msg/Float64",
        }
    }

    /// Parses `pkg/msg/Type` (or ROS 1 style `pkg/Type`).
    pub fn from_name(name: &str) -> Option<RosType> {
        RosType::ALL.into_iter().find(|t| t.name() == name || t.name().replace("/msg/", "/") == name)
    }

    /// Whether the type has a `std_msgs/Header` (and so a sensor stamp).
    pub const fn has_header(self) -> bool {
        !matches!(self, RosType::Float64)
    }
}

/// Where a sample's sensor time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StampSource {
    /// `header.stamp`; a zero stamp is refused (counted).
    #[default]
    Header,
    /// The moment TEMU received the sample (live: the Unix clock; a bag: the
    /// recorder's receive time), for drivers that leave the stamp zero and
    /// types without a header.
    Receive,
}

/// The gripper field a `Float64` topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperField {
    Width,
    Force,
    Command,
}

/// One `[[ros2.topics]]` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicEntry {
    /// The ROS name, e.g. `/wrist/ft` (relative to the robot's namespace
    /// when the map has `robots`).
    pub topic: String,
    #[serde(rename = "type")]
    pub ty: String,
    /// The TEMU stream it feeds (`tactile`, `rgb`, `side_cam`, `top_cam`,
    /// `ft`, `gripper`, `joints`).
    pub stream: String,
    #[serde(default)]
    pub stamp: StampSource,
    /// `joints`: the six arm joints, in TEMU's order.
    #[serde(default)]
    pub joints: Vec<String>,
    /// `gripper` from a `JointState`: the joint whose position is the width (m).
    #[serde(default)]
    pub width_joint: Option<String>,
    /// `gripper` from a `JointState`: the joint whose effort is the force (N).
    #[serde(default)]
    pub force_joint: Option<String>,
    /// `gripper` from a `JointState`: the joint whose effort is the
    /// grasp-force command (N), where the driver reports it there.
    #[serde(default)]
    pub command_joint: Option<String>,
    /// `gripper` from a `Float64`: the field it carries.
    #[serde(default)]
    pub field: Option<GripperField>,
    /// Whether this topic publishes its (multi-topic) stream; see the module doc.
    #[serde(default)]
    pub completes: Option<bool>,
}

/// The `[ros2]` table.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TopicMap {
    pub layout: Layout,
    /// zenoh-bridge-ros2dds `namespace` (empty: none).
    pub bridge_namespace: String,
    /// rmw_zenoh `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    /// The robot every topic belongs to (exclusive with `robots`).
    pub robot: Option<String>,
    /// A fleet: topics are `/<robot><topic>` for each robot listed.
    pub robots: Vec<String>,
    pub topics: Vec<TopicEntry>,
}

/// What one topic entry extracts, checked.
#[derive(Debug, Clone, PartialEq)]
pub enum Extract {
    /// An image stream from `Image` or `CompressedImage`.
    Image,
    /// `ft` from `WrenchStamped`.
    Wrench,
    /// `joints` from `JointState`: the six names in order.
    Joints([String; 6]),
    /// `gripper` fields from `JointState`.
    GripperJoints { width: Option<String>, force: Option<String>, command: Option<String> },
    /// One `gripper` field from `Float64`.
    GripperScalar(GripperField),
}

/// A checked topic entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// Index into the map's `topics` (for reports).
    pub index: usize,
    /// The ROS name with a leading `/`.
    pub topic: String,
    pub ty: RosType,
    pub stream: Stream,
    pub stamp: StampSource,
    pub extract: Extract,
    /// Publishes its stream (see the module doc).
    pub completes: bool,
}

/// The map, checked: routes, and who the robots are.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedMap {
    pub layout: Layout,
    pub bridge_namespace: String,
    pub domain_id: u32,
    /// `Fixed(id)`: every topic is that robot's; `Namespaced(ids)`: topics
    /// are under `/<id>/`.
    pub robots: Robots,
    pub routes: Vec<Route>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Robots {
    Fixed(RobotId),
    Namespaced(Vec<RobotId>),
}

impl Robots {
    pub fn ids(&self) -> Vec<RobotId> {
        match self {
            Robots::Fixed(r) => vec![r.clone()],
            Robots::Namespaced(v) => v.clone(),
        }
    }
}

/// A topic map that cannot be used; names the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}`: {problem}")]
pub struct MapError {
    pub key: String,
    pub problem: String,
}

fn err(key: impl Into<String>, problem: impl Into<String>) -> MapError {
    MapError { key: key.into(), problem: problem.into() }
}

/// Checks a ROS name: `/`-separated tokens of `[A-Za-z0-9_]`, not starting with a digit.
pub(crate) fn check_ros_name(name: &str) -> Result<String, String> {
    let trimmed = name.strip_prefix('/').unwrap_or(name);
    if trimmed.is_empty() {
        return Err("is empty".into());
    }
    for tok in trimmed.split('/') {
        let ok = !tok.is_empty()
            && tok.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !tok.starts_with(|c: char| c.is_ascii_digit());
        if !ok {
            return Err(format!("`{name}` is not a ROS name (tokens of [A-Za-z0-9_], not starting with a digit)"));
        }
    }
    Ok(format!("/{trimmed}"))
}

impl TopicMap {
    /// Checks the map; every error names the key (`ros2.topics[2].stream`).
    pub fn check(&self) -> Result<CheckedMap, MapError> {
        let robots = match (&self.robot, self.robots.is_empty()) {
            (Some(_), false) => return Err(err("ros2.robots", "give either `robot` or `robots`, not both")),
            (None, true) => return Err(err("ros2.robot", "missing: name the robot (`robot`) or the fleet (`robots`)")),
            (Some(r), true) => Robots::Fixed(RobotId::new(r.clone()).map_err(|e| err("ros2.robot", e.to_string()))?),
            (None, false) => {
                let mut ids = Vec::new();
                for (i, r) in self.robots.iter().enumerate() {
                    let id = RobotId::new(r.clone()).map_err(|e| err(format!("ros2.robots[{i}]"), e.to_string()))?;
                    check_ros_name(r).map_err(|e| err(format!("ros2.robots[{i}]"), format!("must also be a ROS namespace: {e}")))?;
                    if ids.contains(&id) {
                        return Err(err(format!("ros2.robots[{i}]"), format!("`{r}` is listed twice")));
                    }
                    ids.push(id);
                }
                Robots::Namespaced(ids)
            }
        };
        if !self.bridge_namespace.is_empty() {
            check_ros_name(&self.bridge_namespace).map_err(|e| err("ros2.bridge_namespace", e))?;
        }
        if self.topics.is_empty() {
            return Err(err("ros2.topics", "no topics: the map must name at least one"));
        }
        let mut routes = Vec::new();
        for (i, t) in self.topics.iter().enumerate() {
            routes.push(check_entry(i, t)?);
        }
        // Per stream: one completing topic; single-topic streams complete themselves.
        let streams: BTreeSet<Stream> = routes.iter().map(|r| r.stream).collect();
        for s in streams {
            let idx: Vec<usize> = routes.iter().enumerate().filter(|(_, r)| r.stream == s).map(|(i, _)| i).collect();
            if s != Stream::Gripper && idx.len() > 1 {
                return Err(err(format!("ros2.topics[{}].stream", idx[1]), format!("stream `{s}` is already fed by ros2.topics[{}]; only `gripper` can be built from several topics", idx[0])));
            }
            let explicit: Vec<usize> = idx.iter().copied().filter(|&i| self.topics[i].completes == Some(true)).collect();
            let chosen = match explicit.len() {
                1 => explicit[0],
                0 => {
                    let with_header: Vec<usize> = idx.iter().copied().filter(|&i| routes[i].ty.has_header() && self.topics[i].completes != Some(false)).collect();
                    match (idx.len(), with_header.len()) {
                        (1, _) if self.topics[idx[0]].completes != Some(false) => idx[0],
                        (_, 1) => with_header[0],
                        _ => return Err(err(format!("ros2.topics[{}].completes", idx[0]), format!("stream `{s}` is fed by {} topics: mark the one that publishes it with `completes = true`", idx.len()))),
                    }
                }
                _ => return Err(err(format!("ros2.topics[{}].completes", explicit[1]), format!("stream `{s}` has more than one completing topic"))),
            };
            routes[chosen].completes = true;
        }
        Ok(CheckedMap {
            layout: self.layout,
            bridge_namespace: self.bridge_namespace.trim_matches('/').to_string(),
            domain_id: self.domain_id,
            robots,
            routes,
        })
    }
}

fn check_entry(i: usize, t: &TopicEntry) -> Result<Route, MapError> {
    let k = |f: &str| format!("ros2.topics[{i}].{f}");
    let topic = check_ros_name(&t.topic).map_err(|e| err(k("topic"), e))?;
    let ty = RosType::from_name(&t.ty).ok_or_else(|| {
        err(k("type"), format!("unknown type `{}` (known: {})", t.ty, RosType::ALL.map(|t| t.name()).join(", ")))
    })?;
    let stream = Stream::from_name(&t.stream)
        .filter(|s| *s != Stream::Events)
        .ok_or_else(|| err(k("stream"), format!("unknown stream `{}` (tactile, rgb, side_cam, top_cam, ft, gripper, joints)", t.stream)))?;
    if t.stamp == StampSource::Header && !ty.has_header() {
        return Err(err(k("stamp"), format!("{} has no header: set `stamp = \"receive\"`", ty.name())));
    }
    let unused = |name: &str, set: bool| if set { Err(err(k(name), format!("not used by a {} topic feeding `{}`", ty.name(), stream))) } else { Ok(()) };
    let gripper_keys = t.width_joint.is_some() || t.force_joint.is_some() || t.command_joint.is_some();
    let extract = match (ty, stream) {
        (RosType::Image | RosType::CompressedImage, s) if s.is_image() => Extract::Image,
        (RosType::WrenchStamped, Stream::ForceTorque) => Extract::Wrench,
        (RosType::JointState, Stream::Joints) => {
            let names: [String; 6] = t.joints.clone().try_into().map_err(|v: Vec<String>| {
                err(k("joints"), format!("must name the six arm joints in order, got {}", v.len()))
            })?;
            let distinct: BTreeSet<&String> = names.iter().collect();
            if distinct.len() != 6 || names.iter().any(|n| n.is_empty()) {
                return Err(err(k("joints"), "the six joint names must be distinct and non-empty"));
            }
            unused("width_joint", gripper_keys)?;
            Extract::Joints(names)
        }
        (RosType::JointState, Stream::Gripper) => {
            if !t.joints.is_empty() {
                return Err(err(k("joints"), "for the gripper, name `width_joint` (and `force_joint`, `command_joint`)"));
            }
            if t.width_joint.is_none() && t.force_joint.is_none() && t.command_joint.is_none() {
                return Err(err(k("width_joint"), "a JointState feeding `gripper` must name `width_joint`, `force_joint` or `command_joint`"));
            }
            Extract::GripperJoints { width: t.width_joint.clone(), force: t.force_joint.clone(), command: t.command_joint.clone() }
        }
        (RosType::Float64, Stream::Gripper) => {
            let f = t.field.ok_or_else(|| err(k("field"), "a Float64 feeding `gripper` must say which field: width, force or command"))?;
            Extract::GripperScalar(f)
        }
        _ => return Err(err(k("stream"), format!("a {} topic cannot feed `{}`", ty.name(), stream))),
    };
    if !matches!(extract, Extract::Joints(_)) {
        unused("joints", !t.joints.is_empty())?;
    }
    if !matches!(extract, Extract::GripperJoints { .. }) {
        unused("width_joint", gripper_keys)?;
    }
    if !matches!(extract, Extract::GripperScalar(_)) {
        unused("field", t.field.is_some())?;
    }
    Ok(Route { index: i, topic, ty, stream, stamp: t.stamp, extract, completes: false })
}

impl CheckedMap {
    /// The distinct ROS topics (with their type) to subscribe to, per robot:
    /// `(robot, full ROS name, type, route indices)`.
    pub fn subscriptions(&self) -> Vec<(RobotId, String, RosType, Vec<usize>)> {
        let mut by: BTreeMap<(RobotId, String, RosType), Vec<usize>> = BTreeMap::new();
        for robot in self.robots.ids() {
            for (i, r) in self.routes.iter().enumerate() {
                let full = match &self.robots {
                    Robots::Fixed(_) => r.topic.clone(),
                    Robots::Namespaced(_) => format!("/{}{}", robot.as_str(), r.topic),
                };
                by.entry((robot.clone(), full, r.ty)).or_default().push(i);
            }
        }
        by.into_iter().map(|((robot, t, ty), v)| (robot, t, ty, v)).collect()
    }

    /// Full ROS topic name (`/arm1/wrist/ft`) → its robot, type and routes.
    pub fn topic_index(&self) -> BTreeMap<String, (RobotId, RosType, Vec<usize>)> {
        self.subscriptions().into_iter().map(|(r, t, ty, v)| (t, (r, ty, v))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<CheckedMap, MapError> {
        #[derive(Deserialize)]
        struct F {
            ros2: TopicMap,
        }
        let f: F = toml::from_str(s).map_err(|e| err("toml", e.to_string()))?;
        f.ros2.check()
    }

    const BASE: &str = r#"
[ros2]
robot = "arm1"
[[ros2.topics]]
topic = "/wrist/ft"
type = "geometry_msgs/msg/WrenchStamped"
stream = "ft"
"#;

    #[test]
    fn a_minimal_map_checks() {
        let m = parse(BASE).unwrap();
        assert_eq!(m.routes.len(), 1);
        assert!(m.routes[0].completes);
        assert_eq!(m.subscriptions()[0].1, "/wrist/ft");
    }

    #[test]
    fn errors_name_the_key() {
        let cases = [
            (BASE.replace("WrenchStamped\"", "Wrenchy\""), "ros2.topics[0].type"),
            (BASE.replace("\"ft\"", "\"smell\""), "ros2.topics[0].stream"),
            (BASE.replace("\"ft\"", "\"joints\""), "ros2.topics[0].stream"),
            (BASE.replace("robot = \"arm1\"", ""), "ros2.robot"),
            (BASE.replace("/wrist/ft", "/wrist/9ft"), "ros2.topics[0].topic"),
            (format!("{BASE}\n[[ros2.topics]]\ntopic = \"/g\"\ntype = \"std_msgs/msg/Float64\"\nstream = \"gripper\"\nfield = \"command\"\n"), "ros2.topics[1].stamp"),
            (format!("{BASE}\n[[ros2.topics]]\ntopic = \"/j\"\ntype = \"sensor_msgs/msg/JointState\"\nstream = \"joints\"\njoints = [\"a\"]\n"), "ros2.topics[1].joints"),
            (format!("{BASE}\n[[ros2.topics]]\ntopic = \"/f2\"\ntype = \"geometry_msgs/msg/WrenchStamped\"\nstream = \"ft\"\n"), "ros2.topics[1].stream"),
        ];
        for (text, key) in cases {
            let e = parse(&text).unwrap_err();
            assert!(e.to_string().contains(key), "{key}: {e}");
        }
        assert!(parse(&BASE.replace("stream = \"ft\"", "stream = \"ft\"\nbogus = 1")).unwrap_err().to_string().contains("bogus"));
    }

    #[test]
    fn the_gripper_is_completed_by_its_header_topic() {
        let m = parse(&format!(
            "{BASE}\n[[ros2.topics]]\ntopic = \"/g/cmd\"\ntype = \"std_msgs/msg/Float64\"\nstream = \"gripper\"\nfield = \"command\"\nstamp = \"receive\"\n\
             [[ros2.topics]]\ntopic = \"/g/js\"\ntype = \"sensor_msgs/msg/JointState\"\nstream = \"gripper\"\nwidth_joint = \"finger\"\n"
        ))
        .unwrap();
        assert_eq!(m.routes.iter().map(|r| r.completes).collect::<Vec<_>>(), vec![true, false, true]);
    }

    #[test]
    fn a_fleet_map_prefixes_each_robot() {
        let m = parse(&BASE.replace("robot = \"arm1\"", "robots = [\"arm1\", \"arm2\"]")).unwrap();
        let topics: Vec<String> = m.subscriptions().into_iter().map(|s| s.1).collect();
        assert_eq!(topics, vec!["/arm1/wrist/ft", "/arm2/wrist/ft"]);
        let index = m.topic_index();
        assert_eq!(index["/arm2/wrist/ft"].0.as_str(), "arm2");
        assert!(!index.contains_key("/arm3/wrist/ft"));
    }
}
