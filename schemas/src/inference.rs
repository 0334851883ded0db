//! Predictions, slip alerts, and the timing attachment of windows.
//!
//! # Predictions: `temu/v1/<robot>/prediction`
//!
//! One [`Prediction`] per window the inference service ran, JSON
//! ([`Prediction::to_json`]), described by [`PREDICTION_JSON_SCHEMA`]
//! (`schemas/json/prediction.schema.json`).
//!
//! # Slip alerts: `temu/v1/<robot>/alert/slip`
//!
//! One [`SlipAlert`] each time a robot's alert policy fires, JSON, described
//! by [`SLIP_ALERT_JSON_SCHEMA`] (`schemas/json/slip_alert.schema.json`).
//! Published with congestion control `Block` at `InteractiveHigh`.
//!
//! # Slipping alerts: `temu/v1/<robot>/alert/slipping`
//!
//! The slip-onset model's alerts ([`SlippingAlert`], JSON, described by
//! [`SLIPPING_ALERT_JSON_SCHEMA`], `schemas/json/slipping_alert.schema.json`):
//! the object is slipping now, at a tactile frame. Their own key and format,
//! so consumers of `alert/slip` see nothing new; the onset model's
//! predictions go on `temu/v1/<robot>/prediction/onset` as [`Prediction`]s
//! (`p_slip` = P(slipping now)).
//!
//! All carry `format` and `version`; a consumer refuses a message whose
//! format differs or whose version is newer than it knows
//! ([`Prediction::from_json`], [`SlipAlert::from_json`]). Unknown fields are
//! refused too: a new field is a new version.
//!
//! # Clocks
//!
//! `window_end_ns` is sensor time (the robot's clock, as every stamp in
//! [`crate::messages`]). Every `*_unix_ns` field is the wall clock of the
//! host that took it (Unix epoch, ns); stage latencies subtract wall clocks
//! of hosts that should share NTP time — on one machine they are exact.
//!
//! # Window timing attachment
//!
//! The windowing service attaches a [`WindowTiming`] (28 bytes, see
//! [`encode_window_timing`]) to every window it puts, as a Zenoh attachment,
//! so downstream stages can measure latency from the moment the sample that
//! completed a window reached the windower. A window without one (e.g. put by
//! another producer) is still valid; its latencies are then unknown.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::messages::Phase;

/// `format` of a [`Prediction`].
pub const PREDICTION_FORMAT: &str = "temu-prediction";
/// `format` of a [`SlipAlert`].
pub const SLIP_ALERT_FORMAT: &str = "temu-slip-alert";
/// `format` of a [`SlippingAlert`].
pub const SLIPPING_ALERT_FORMAT: &str = "temu-slipping-alert";
/// Current version of all three.
pub const INFERENCE_MESSAGE_VERSION: u32 = 1;

/// JSON Schema (draft 2020-12) of a prediction.
pub const PREDICTION_JSON_SCHEMA: &str = include_str!("../json/prediction.schema.json");
/// JSON Schema (draft 2020-12) of a slip alert.
pub const SLIP_ALERT_JSON_SCHEMA: &str = include_str!("../json/slip_alert.schema.json");
/// JSON Schema (draft 2020-12) of a slipping alert.
pub const SLIPPING_ALERT_JSON_SCHEMA: &str = include_str!("../json/slipping_alert.schema.json");

/// Wall-clock stage times of one window through the pipeline (Unix ns).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// Sensor time of the sample that completed the window (its arrival took
    /// the window's last stream past its final point, or the watermark past
    /// the window's end plus the lateness bound), ns;
    /// minus `window_end_ns` it is the window's wait in sensor time.
    pub sample_stamp_ns: Option<i64>,
    /// The sample that completed the window reached the windower.
    pub sample_rx_unix_ns: Option<i64>,
    /// The windower put the window.
    pub window_tx_unix_ns: Option<i64>,
    /// The inference service received the window.
    pub window_rx_unix_ns: i64,
    /// Its batch started running in ONNX Runtime.
    pub infer_start_unix_ns: i64,
    /// The batch finished.
    pub infer_end_unix_ns: i64,
    /// Windows in that batch (micro-batching across robots).
    pub batch_size: u32,
}

/// One window's slip prediction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Prediction {
    pub format: String,
    pub version: u32,
    pub robot: String,
    /// The episode the window ends in, when the robot publishes episode events.
    pub episode: Option<u64>,
    /// The phase at the window's end, when known.
    pub phase: Option<Phase>,
    /// Sensor time of the window's end, ns.
    pub window_end_ns: i64,
    /// Id of the window spec (equal to the model's).
    pub spec_id: String,
    /// Model id: `<name>@<version>#<16 hex digits of the file's FNV-1a>`.
    pub model: String,
    /// P(unstable) from the fused head.
    pub p_slip: f32,
    /// Per-modality probe probabilities P(unstable | modality alone).
    pub probes: BTreeMap<String, f32>,
    /// Modalities missing from the window and replaced by the model's dataset
    /// mean (degraded mode), in the model's modality order.
    pub degraded: Vec<String>,
    /// The window found the pre-contact reference (a grasp is established).
    pub reference_found: bool,
    pub timing: Timing,
    /// Wall clock when the prediction was published.
    pub published_unix_ns: i64,
}

/// A slip alert: the robot's policy fired on this window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlipAlert {
    pub format: String,
    pub version: u32,
    pub robot: String,
    pub episode: Option<u64>,
    /// Sensor time of the end of the window that fired, ns.
    pub window_end_ns: i64,
    pub p_slip: f32,
    /// The policy's threshold.
    pub threshold: f32,
    /// Consecutive windows at or above the threshold when it fired.
    pub consecutive: u32,
    pub model: String,
    /// Modalities imputed in the window that fired (degraded mode).
    pub degraded: Vec<String>,
    /// Last sample at the windower → alert published, ms (wall clock);
    /// `None` when the window carried no timing.
    pub latency_ms: Option<f64>,
    pub timing: Timing,
    /// Wall clock when the alert was published.
    pub published_unix_ns: i64,
}

/// A "slipping now" alert of the slip-onset model ([`crate::keys::Task::Onset`]):
/// the robot's onset policy fired on the window ending at a tactile frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlippingAlert {
    pub format: String,
    pub version: u32,
    pub robot: String,
    pub episode: Option<u64>,
    /// The phase at the frame, when the robot publishes episode events.
    pub phase: Option<Phase>,
    /// Sensor time of the tactile frame that showed the slip, ns (the
    /// window ends at it, inclusive: `window_end_ns - 1`).
    pub frame_stamp_ns: i64,
    /// Sensor time of the end (exclusive) of the window that fired, ns.
    pub window_end_ns: i64,
    /// P(slipping now).
    pub p_slipping: f32,
    /// The policy's threshold.
    pub threshold: f32,
    pub model: String,
    /// Modalities imputed in the window that fired (degraded mode).
    pub degraded: Vec<String>,
    /// Last sample at the windower → alert published, ms (wall clock);
    /// `None` when the window carried no timing.
    pub latency_ms: Option<f64>,
    pub timing: Timing,
    /// Wall clock when the alert was published.
    pub published_unix_ns: i64,
}

impl SlippingAlert {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("an alert always serialises")
    }

    pub fn from_json(bytes: &[u8]) -> Result<SlippingAlert, MessageError> {
        let a: SlippingAlert = serde_json::from_slice(bytes).map_err(|e| MessageError::Json(e.to_string()))?;
        check_header(&a.format, a.version, SLIPPING_ALERT_FORMAT)?;
        Ok(a)
    }
}

/// Why a prediction or alert was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MessageError {
    #[error("not JSON of the expected layout: {0}")]
    Json(String),
    #[error("format is {found:?}, expected {expected:?}")]
    Format { found: String, expected: &'static str },
    #[error("version {found} is newer than the newest this build reads ({newest})")]
    Version { found: u32, newest: u32 },
}

fn check_header(format: &str, version: u32, expected: &'static str) -> Result<(), MessageError> {
    if format != expected {
        return Err(MessageError::Format { found: format.to_owned(), expected });
    }
    if version > INFERENCE_MESSAGE_VERSION {
        return Err(MessageError::Version { found: version, newest: INFERENCE_MESSAGE_VERSION });
    }
    Ok(())
}

impl Prediction {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a prediction always serialises")
    }

    pub fn from_json(bytes: &[u8]) -> Result<Prediction, MessageError> {
        let p: Prediction = serde_json::from_slice(bytes).map_err(|e| MessageError::Json(e.to_string()))?;
        check_header(&p.format, p.version, PREDICTION_FORMAT)?;
        Ok(p)
    }
}

impl SlipAlert {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("an alert always serialises")
    }

    pub fn from_json(bytes: &[u8]) -> Result<SlipAlert, MessageError> {
        let a: SlipAlert = serde_json::from_slice(bytes).map_err(|e| MessageError::Json(e.to_string()))?;
        check_header(&a.format, a.version, SLIP_ALERT_FORMAT)?;
        Ok(a)
    }
}

/// What the windower attaches to a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowTiming {
    /// The sample that completed the window reached the windower (Unix ns).
    pub sample_rx_unix_ns: i64,
    /// The window was put (Unix ns).
    pub window_tx_unix_ns: i64,
    /// Sensor time of that sample, ns.
    pub sample_stamp_ns: i64,
}

/// Magic of a [`WindowTiming`] attachment.
pub const WINDOW_TIMING_MAGIC: [u8; 2] = *b"TT";
/// Its version.
pub const WINDOW_TIMING_VERSION: u16 = 1;
/// Its length, bytes: magic, version (u16 LE), three i64 LE.
pub const WINDOW_TIMING_LEN: usize = 2 + 2 + 3 * 8;

pub fn encode_window_timing(t: &WindowTiming) -> [u8; WINDOW_TIMING_LEN] {
    let mut out = [0u8; WINDOW_TIMING_LEN];
    out[..2].copy_from_slice(&WINDOW_TIMING_MAGIC);
    out[2..4].copy_from_slice(&WINDOW_TIMING_VERSION.to_le_bytes());
    out[4..12].copy_from_slice(&t.sample_rx_unix_ns.to_le_bytes());
    out[12..20].copy_from_slice(&t.window_tx_unix_ns.to_le_bytes());
    out[20..28].copy_from_slice(&t.sample_stamp_ns.to_le_bytes());
    out
}

/// `None` unless `bytes` is exactly a version-1 timing attachment.
pub fn decode_window_timing(bytes: &[u8]) -> Option<WindowTiming> {
    if bytes.len() != WINDOW_TIMING_LEN || bytes[..2] != WINDOW_TIMING_MAGIC {
        return None;
    }
    if u16::from_le_bytes([bytes[2], bytes[3]]) != WINDOW_TIMING_VERSION {
        return None;
    }
    let i = |at: usize| i64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
    Some(WindowTiming { sample_rx_unix_ns: i(4), window_tx_unix_ns: i(12), sample_stamp_ns: i(20) })
}

/// The wall clock now, Unix ns.
pub fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}
