//! Slip alerts as ROS 2 messages: `std_msgs/msg/String` carrying the alert
//! JSON (`schemas/json/slip_alert.schema.json`), on a configured topic, in
//! either key layout, so a ROS 2 controller subscribes through the bridge or
//! rmw_zenoh with no TEMU code. `temu infer` publishes them (`[ros2_alerts]`).

use serde::{Deserialize, Serialize};

use crate::cdr::{self, RosString};
use crate::map::Layout;
use crate::zkeys::{self, AttachmentFormat, KeySpace};

/// The `[ros2_alerts]` table of `temu infer`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2AlertsConfig {
    /// Publish alerts to ROS 2 at all.
    pub enabled: bool,
    /// The ROS topic; `{robot}` is replaced by the alert's robot id
    /// (`/{robot}/temu/slip_alert` puts each robot's alerts in its namespace).
    pub topic: String,
    pub layout: Layout,
    /// zenoh-bridge-ros2dds `namespace` (empty: none).
    pub bridge_namespace: String,
    /// rmw_zenoh `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    /// The attachment layout of the rmw_zenoh release the robot runs.
    pub rmw_attachment: AttachmentFormat,
}

impl Default for Ros2AlertsConfig {
    fn default() -> Self {
        Ros2AlertsConfig {
            enabled: false,
            topic: "/temu/slip_alert".into(),
            layout: Layout::Bridge,
            bridge_namespace: String::new(),
            domain_id: 0,
            rmw_attachment: AttachmentFormat::Positional,
        }
    }
}

impl Ros2AlertsConfig {
    /// Checks the topic (with a sample robot id in place of `{robot}`).
    pub fn validate(&self) -> Result<(), String> {
        let t = self.topic.replace("{robot}", "r0");
        if !t.starts_with('/') {
            return Err(format!("`ros2_alerts.topic`: `{}` is not an absolute ROS name (e.g. /temu/slip_alert)", self.topic));
        }
        crate::map::check_ros_name(&t).map_err(|e| format!("`ros2_alerts.topic`: {e}"))?;
        Ok(())
    }

    fn space(&self) -> KeySpace {
        KeySpace { layout: self.layout, bridge_namespace: self.bridge_namespace.clone(), domain_id: self.domain_id }
    }

    /// The Zenoh key of `robot`'s alerts.
    pub fn key(&self, robot: &str) -> String {
        let topic = self.topic.replace("{robot}", robot);
        self.space().publish_key(&topic, zkeys::STRING_TYPE, zkeys::STRING_RIHS01)
    }

    /// Whether samples need rmw_zenoh's attachment.
    pub fn needs_attachment(&self) -> bool {
        self.layout == Layout::RmwZenoh
    }
}

/// The CDR payload of a `std_msgs/msg/String` holding `json`.
pub fn encode_alert(json: &str) -> Vec<u8> {
    cdr::encode(&RosString { data: json.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_per_robot_and_layout() {
        let mut c = Ros2AlertsConfig { topic: "/{robot}/temu/slip_alert".into(), ..Default::default() };
        c.validate().unwrap();
        assert_eq!(c.key("arm1"), "arm1/temu/slip_alert");
        c.layout = Layout::RmwZenoh;
        assert!(c.key("arm1").starts_with("0/arm1/temu/slip_alert/std_msgs::msg::dds_::String_/RIHS01_df668c74"));
        assert!(Ros2AlertsConfig { topic: "temu/x".into(), ..Default::default() }.validate().is_err());
        assert!(Ros2AlertsConfig { topic: "/temu/9x".into(), ..Default::default() }.validate().is_err());
    }
}
