//! Where ROS 2 topics live on Zenoh, in the two layouts, and what an rmw_zenoh
//! publisher attaches to each sample.
//!
//! - zenoh-bridge-ros2dds (`ros2_utils.rs`): the ROS name without its leading
//!   `/` (`/wrist/ft` → `wrist/ft`), under the bridge's namespace when it has
//!   one (`ns/wrist/ft`).
//! - rmw_zenoh (`liveliness_utils.cpp`, `TopicInfo`):
//!   `<domain>/<name without leading and trailing '/'>/<pkg>::msg::dds_::<Type>_/RIHS01_<hash>`;
//!   slashes inside the name stay key separators. TEMU subscribes with `*`
//!   in place of the hash (any version of the type definition), and
//!   publishes on the exact key, hash included, because rmw_zenoh subscribers
//!   declare exact keys.

use crate::map::Layout;

/// The DDS type name rmw_zenoh puts in keys: `sensor_msgs/msg/Image` → `sensor_msgs::msg::dds_::Image_`.
pub fn dds_type_name(ros_type: &str) -> String {
    let mut parts: Vec<&str> = ros_type.split('/').collect();
    let name = parts.pop().unwrap_or_default();
    format!("{}::dds_::{name}_", parts.join("::"))
}

/// The RIHS01 type hash (ROS 2 Jazzy) of the one type TEMU publishes, from
/// `share/std_msgs/msg/String.json` (`type_hashes[0].hash_string`; the same as
/// `rosbags`' `hash_rihs01`). Subscriptions match any hash, so the types TEMU
/// reads need none.
pub const STRING_TYPE: &str = "std_msgs/msg/String";
pub const STRING_RIHS01: &str = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";

/// Key settings shared by the ingest source and the alert publisher.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeySpace {
    pub layout: Layout,
    pub bridge_namespace: String,
    pub domain_id: u32,
}

impl KeySpace {
    fn bridge_key(&self, topic: &str) -> String {
        let name = topic.trim_matches('/');
        let ns = self.bridge_namespace.trim_matches('/');
        if ns.is_empty() { name.to_string() } else { format!("{ns}/{name}") }
    }

    /// The key expression to subscribe to for `topic` (a full ROS name) of `ros_type`.
    pub fn subscribe_key(&self, topic: &str, ros_type: &str) -> String {
        match self.layout {
            Layout::Bridge => self.bridge_key(topic),
            Layout::RmwZenoh => format!("{}/{}/{}/*", self.domain_id, topic.trim_matches('/'), dds_type_name(ros_type)),
        }
    }

    /// The exact key to publish `topic` of `ros_type` with type hash `hash` on.
    pub fn publish_key(&self, topic: &str, ros_type: &str, hash: &str) -> String {
        match self.layout {
            Layout::Bridge => self.bridge_key(topic),
            Layout::RmwZenoh => format!("{}/{}/{}/{hash}", self.domain_id, topic.trim_matches('/'), dds_type_name(ros_type)),
        }
    }
}

/// The attachment layouts rmw_zenoh has used since its Zenoh 1.0 port.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttachmentFormat {
    /// rmw_zenoh ≥ 0.2.4 (Jazzy) / 0.6.0 (Rolling), `attachment_helpers.cpp`:
    /// `i64 LE sequence_number | i64 LE source_timestamp | 0x10 | 16-byte gid`
    /// (zenoh-ext serialization: fixed-width little-endian integers, a LEB128
    /// length before the GID array): 33 bytes.
    #[default]
    Positional,
    /// rmw_zenoh 0.2.0–0.2.3: each field preceded by its name as a
    /// LEB128-length-prefixed string (`sequence_number`, `source_timestamp`,
    /// `source_gid`): 77 bytes.
    Keyed,
}

/// What an rmw_zenoh publisher attaches to a sample: its per-publisher
/// sequence number (from 1), the source time (ns since the Unix epoch) and
/// the publisher's 16-byte GID.
pub fn rmw_attachment(format: AttachmentFormat, seq: i64, source_timestamp_ns: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(77);
    let label = |out: &mut Vec<u8>, name: &str| {
        out.push(name.len() as u8); // < 128: a one-byte LEB128 length
        out.extend_from_slice(name.as_bytes());
    };
    if format == AttachmentFormat::Keyed {
        label(&mut out, "sequence_number");
    }
    out.extend_from_slice(&seq.to_le_bytes());
    if format == AttachmentFormat::Keyed {
        label(&mut out, "source_timestamp");
    }
    out.extend_from_slice(&source_timestamp_ns.to_le_bytes());
    if format == AttachmentFormat::Keyed {
        label(&mut out, "source_gid");
    }
    out.push(16);
    out.extend_from_slice(gid);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_in_both_layouts() {
        let bridge = KeySpace { layout: Layout::Bridge, bridge_namespace: String::new(), domain_id: 0 };
        assert_eq!(bridge.subscribe_key("/wrist/ft", "geometry_msgs/msg/WrenchStamped"), "wrist/ft");
        let ns = KeySpace { bridge_namespace: "/robot7".into(), ..bridge.clone() };
        assert_eq!(ns.subscribe_key("/wrist/ft", "geometry_msgs/msg/WrenchStamped"), "robot7/wrist/ft");
        let rmw = KeySpace { layout: Layout::RmwZenoh, bridge_namespace: String::new(), domain_id: 0 };
        assert_eq!(
            rmw.subscribe_key("/wrist/ft", "geometry_msgs/msg/WrenchStamped"),
            "0/wrist/ft/geometry_msgs::msg::dds_::WrenchStamped_/*"
        );
        // rmw_zenoh's design doc example key.
        assert_eq!(
            rmw.publish_key("/temu/slip_alert", STRING_TYPE, STRING_RIHS01),
            "0/temu/slip_alert/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
    }

    #[test]
    fn attachments_match_rmw_zenohs_layouts() {
        let gid: [u8; 16] = std::array::from_fn(|i| i as u8);
        let mut want = vec![1, 0, 0, 0, 0, 0, 0, 0, 0xe8, 0x03, 0, 0, 0, 0, 0, 0, 0x10];
        want.extend(0u8..16);
        assert_eq!(rmw_attachment(AttachmentFormat::Positional, 1, 1000, &gid), want);
        let keyed = rmw_attachment(AttachmentFormat::Keyed, 1, 1000, &gid);
        assert_eq!(keyed.len(), 77);
        assert_eq!(&keyed[..16], b"\x0fsequence_number");
        assert_eq!(&keyed[24..41], b"\x10source_timestamp");
        assert_eq!(&keyed[49..60], b"\x0asource_gid");
        assert_eq!(keyed[60], 0x10);
        assert_eq!(&keyed[61..], &gid);
    }
}
