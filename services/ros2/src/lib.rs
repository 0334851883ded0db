//! # temu-ros2: ROS 2 in and out
//!
//! What TEMU needs to run on a ROS 2 robot, without a ROS installation:
//!
//! - [`cdr`]: the ROS 2 message types TEMU reads (`sensor_msgs/Image`,
//!   `CompressedImage`, `JointState`, `geometry_msgs/WrenchStamped`,
//!   `std_msgs/Float64`) and writes (`std_msgs/String`), as CDR with the
//!   encapsulation header (both byte orders), through the `cdr-encoding` crate;
//! - [`map`]: the topic map (TOML) — which topic feeds which TEMU stream and
//!   which fields it supplies — checked at start, errors naming the key;
//! - [`convert`]: samples → canonical TEMU messages ([`convert::Converter`],
//!   pure: the live source and the bag importer share it), with per-topic,
//!   per-reason counts of what it refuses;
//! - [`zkeys`]: the two Zenoh key layouts (zenoh-bridge-ros2dds, rmw_zenoh)
//!   and rmw_zenoh's sample attachment;
//! - [`bag`]: rosbag2 bags (MCAP or sqlite3) → a TEMU archive.
//!
//! The live source is `temu ingest --source ros2` (`temu-ingest`); slip
//! alerts go back to ROS 2 from `temu infer` (`[ros2_alerts]`).

pub mod alerts;
pub mod bag;
pub mod cdr;
pub mod cli;
pub mod convert;
pub mod map;
pub mod zkeys;

pub use convert::{Converter, TopicReport};
pub use map::{CheckedMap, Layout, RosType, TopicMap};
