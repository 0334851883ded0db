//! What every subscribing service does with a sample before its own work:
//! parse the key, decode a sensor payload, check that the message is of the
//! stream its key names, and count (rate-limited log) whatever fails.
//!
//! [`Intake`] is that step, one per service loop: the recorder, the
//! windowing service, the metrics service and the inference service (and the
//! ROS 2 source for TEMU's own keys) call it instead of writing their own
//! `parse → decode → check → count` chain. A sample it refuses is counted
//! once, in [`Intake::dropped`], with the key and the reason in the log line.

use temu_schemas::keys::{self, RobotId, Topic};
use temu_schemas::{wire, Message, Stream};

use crate::telemetry::DropCounter;

/// One sample on a TEMU key, parsed and (for sensor streams) decoded.
#[derive(Debug)]
pub enum Inbound {
    /// A sensor or episode-event message whose decoded stream matches its key.
    Sensor { robot: RobotId, msg: Message },
    /// Any other topic (windows, predictions, alerts, …): the payload is the
    /// caller's to decode.
    Other { robot: RobotId, topic: Topic },
}

/// Key parsing, decoding, stream checking and counted drops of one service.
#[derive(Debug)]
pub struct Intake {
    dropped: DropCounter,
}

impl Intake {
    /// `what` names the drops in the log (e.g. "malformed payload").
    pub const fn new(what: &'static str) -> Intake {
        Intake { dropped: DropCounter::new(what) }
    }

    /// The robot and topic of `key`, or `None` (counted) when it is not a TEMU key.
    pub fn key(&self, key: &str) -> Option<(RobotId, Topic)> {
        match keys::parse(key) {
            Ok(x) => Some(x),
            Err(e) => {
                self.reject(&format_args!("{key}: not a TEMU key: {e}"));
                None
            }
        }
    }

    /// The robot of `key` when it is a key of `topic`; otherwise `None` (counted).
    pub fn topic(&self, key: &str, topic: Topic) -> Option<RobotId> {
        let (robot, t) = self.key(key)?;
        if t != topic {
            self.reject(&format_args!("{key}: not a {} key", topic.suffix()));
            return None;
        }
        Some(robot)
    }

    /// Parses the key and, for a stream key, decodes the payload and checks
    /// that the message is of that stream. `None` (counted) on any failure.
    pub fn classify(&self, key: &str, payload: &[u8]) -> Option<Inbound> {
        let (robot, topic) = self.key(key)?;
        let Topic::Stream(stream) = topic else { return Some(Inbound::Other { robot, topic }) };
        let msg = self.decode(key, stream, payload)?;
        Some(Inbound::Sensor { robot, msg })
    }

    /// The robot and message of a sensor/event sample; `None` (counted) when
    /// the key is not a stream key or the payload is not a valid message of
    /// its stream.
    pub fn sensor(&self, key: &str, payload: &[u8]) -> Option<(RobotId, Message)> {
        match self.classify(key, payload)? {
            Inbound::Sensor { robot, msg } => Some((robot, msg)),
            Inbound::Other { .. } => {
                self.reject(&format_args!("{key}: not a sensor stream key"));
                None
            }
        }
    }

    /// The robot and stream of a sensor/event sample whose payload is a
    /// valid message of its key's stream, checked by [`wire::check`] (it
    /// refuses exactly what [`Intake::sensor`] refuses, without decoding):
    /// for a consumer that stores the bytes (the recorder). `None` (counted)
    /// otherwise.
    pub fn sensor_checked(&self, key: &str, payload: &[u8]) -> Option<(RobotId, Stream)> {
        let (robot, topic) = self.key(key)?;
        let Topic::Stream(stream) = topic else {
            self.reject(&format_args!("{key}: not a sensor stream key"));
            return None;
        };
        let found = wire::check(payload).map(|(s, _)| s);
        self.is_of(key, stream, found.as_ref().copied()).then_some((robot, stream))
    }

    /// Decodes `payload` as a message of `stream`; `None` (counted) otherwise.
    pub fn decode(&self, key: &str, stream: Stream, payload: &[u8]) -> Option<Message> {
        let msg = wire::decode(payload);
        let ok = self.is_of(key, stream, msg.as_ref().map(Message::stream));
        msg.ok().filter(|_| ok)
    }

    /// Whether a payload found to be of stream `found` (or not decodable)
    /// belongs on `key`, a key of `stream`; counts it otherwise.
    fn is_of(&self, key: &str, stream: Stream, found: Result<Stream, &wire::DecodeError>) -> bool {
        match found {
            Ok(s) if s == stream => true,
            Ok(s) => {
                self.reject(&format_args!("{key}: carries a {s} message"));
                false
            }
            Err(e) => {
                self.reject(&format_args!("{key}: {e}"));
                false
            }
        }
    }

    /// Counts a sample the caller refused for its own reason (a JSON payload
    /// that does not parse, a robot over a limit).
    pub fn reject(&self, detail: &dyn std::fmt::Display) {
        self.dropped.record(detail);
    }

    /// Samples refused so far, for any reason.
    pub fn dropped(&self) -> u64 {
        self.dropped.total()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use temu_schemas::messages::{ForceTorque, Header};

    fn ft() -> Message {
        Message::ForceTorque(ForceTorque { header: Header { stamp_ns: 5, seq: 0 }, force: [1.0; 3], torque: [0.0; 3] })
    }

    #[test]
    fn accepts_a_matching_message_and_counts_every_kind_of_refusal() {
        let intake = Intake::new("test");
        let good = wire::encode(&ft());
        let (robot, msg) = intake.sensor("temu/v1/r1/sensor/ft", &good).expect("valid sample");
        assert_eq!((robot.as_str(), msg), ("r1", ft()));
        assert_eq!(intake.dropped(), 0);
        // Wrong stream for the key, garbage payload, not a TEMU key, not a stream key.
        assert!(intake.sensor("temu/v1/r1/sensor/joints", &good).is_none());
        assert!(intake.sensor("temu/v1/r1/sensor/ft", b"garbage").is_none());
        assert!(intake.sensor("other/r1/sensor/ft", &good).is_none());
        assert!(intake.sensor("temu/v1/r1/prediction", b"{}").is_none());
        assert_eq!(intake.dropped(), 4);
        // Non-stream topics pass through undecoded; a topic check counts a mismatch.
        assert!(matches!(intake.classify("temu/v1/r1/prediction", b"{}"), Some(Inbound::Other { topic: Topic::Prediction, .. })));
        assert_eq!(intake.topic("temu/v1/r2/window", Topic::Window).map(|r| r.into_string()), Some("r2".to_string()));
        assert!(intake.topic("temu/v1/r2/prediction", Topic::Window).is_none());
        assert_eq!(intake.dropped(), 5);
    }
}
