//! Zenoh quality of service per stream: the one place it is decided.
//!
//! Zenoh keeps a transmission queue per priority and drains higher
//! priorities first, so priority is what keeps a 2 MB camera frame from
//! delaying a 40-byte F/T reading: images go out at `DataLow`, the small
//! proprioceptive streams at `DataHigh` with `express` in the realtime
//! profile (no batching delay), episode events at `InteractiveHigh`. Congestion control decides what
//! happens when a queue is full:
//!
//! - [`QosProfile::Realtime`] (live sources): images `Drop` — a stale frame
//!   is worth less than a fresh one, and a blocked image put must never hold
//!   up the small messages published after it — while F/T, gripper, joints
//!   and events `Block`, so they are never lost.
//! - [`QosProfile::Lossless`] (replay, and anything feeding the recorder from
//!   an archive): everything `Block`s; the publisher slows down instead of
//!   losing data. Nothing is `express`: throughput matters more than the
//!   latency of one message, and Zenoh's batching saves a syscall per message.
//!
//! Serving outputs ([`output_qos`]): windows and predictions `Block` at
//! `DataHigh`, slip alerts `Block` at `InteractiveHigh`, all `express`.

use serde::{Deserialize, Serialize};
use temu_schemas::Stream;
use zenoh::qos::{CongestionControl, Priority};

/// Which trade-off a publisher makes under congestion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QosProfile {
    #[default]
    Realtime,
    Lossless,
}

impl QosProfile {
    pub const ALL: [QosProfile; 2] = [QosProfile::Realtime, QosProfile::Lossless];

    /// Its name in configs (serde's snake_case, tested) and on the command line (`--qos lossless`).
    pub fn name(self) -> &'static str {
        match self {
            QosProfile::Realtime => "realtime",
            QosProfile::Lossless => "lossless",
        }
    }
}

/// Publisher settings of one stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamQos {
    pub priority: Priority,
    pub congestion: CongestionControl,
    pub express: bool,
}

pub fn stream_qos(stream: Stream, profile: QosProfile) -> StreamQos {
    let lossless = profile == QosProfile::Lossless;
    match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => StreamQos {
            priority: Priority::DataLow,
            congestion: if lossless { CongestionControl::Block } else { CongestionControl::Drop },
            express: false,
        },
        Stream::ForceTorque | Stream::Gripper | Stream::Joints => {
            StreamQos { priority: Priority::DataHigh, congestion: CongestionControl::Block, express: !lossless }
        }
        Stream::Events => StreamQos { priority: Priority::InteractiveHigh, congestion: CongestionControl::Block, express: !lossless },
    }
}

/// What the serving stages publish, beyond the sensor streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Model windows (windowing service).
    Window,
    /// Predictions (inference service).
    Prediction,
    /// Slip alerts, on TEMU's key or as ROS 2 messages (inference service).
    SlipAlert,
}

/// Publisher settings of a serving output: never dropped (`Block`; consumers
/// bound their own queues), sent at once (`express`: a window, prediction or
/// alert never waits in a batch); alerts at `InteractiveHigh`, ahead of data.
pub fn output_qos(output: Output) -> StreamQos {
    let priority = match output {
        Output::Window | Output::Prediction => Priority::DataHigh,
        Output::SlipAlert => Priority::InteractiveHigh,
    };
    StreamQos { priority, congestion: CongestionControl::Block, express: true }
}

/// Declares a publisher of a serving output on `key` with its QoS.
pub async fn declare_output_publisher(
    session: &zenoh::Session,
    key: String,
    output: Output,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    let q = output_qos(output);
    session.declare_publisher(key).priority(q.priority).congestion_control(q.congestion).express(q.express).await.map_err(crate::zerr)
}

/// Declares the publisher of one (robot, stream) with its QoS.
pub async fn declare_stream_publisher(
    session: &zenoh::Session,
    robot: &temu_schemas::keys::RobotId,
    stream: Stream,
    profile: QosProfile,
) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    let q = stream_qos(stream, profile);
    session
        .declare_publisher(temu_schemas::keys::stream_key(robot, stream))
        .priority(q.priority)
        .congestion_control(q.congestion)
        .express(q.express)
        .await
        .map_err(crate::zerr)
}

#[cfg(test)]
mod name_tests {
    use super::QosProfile;

    /// `name` is what a config spells: the command line and the TOML accept the same words.
    #[test]
    fn names_are_the_config_spelling() {
        for q in QosProfile::ALL {
            let back: QosProfile = serde_json::from_value(serde_json::Value::String(q.name().into())).unwrap();
            assert_eq!(back, q);
        }
    }
}
