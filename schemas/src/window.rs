//! Feature windows: the [`WindowSpec`] (a versioned JSON document that fixes
//! how sensor streams become model inputs) and the [`Window`] message (what
//! the windowing service publishes on `temu/v1/<robot>/window` and the dataset
//! builder stores), with its compact binary encoding.
//!
//! One implementation (the `temu-window` crate) turns samples into windows for
//! both the live service and the offline dataset builder, so training and
//! serving cannot skew; this module is the contract both sides read.
//!
//! # Tensor layout (what Python users read)
//!
//! A window ending at `end_ns` (sensor clock, exclusive) covers
//! `[end_ns - span_ns, end_ns)`, `span_ns = timesteps * timestep_ns`, split into
//! `T = timesteps` timesteps; timestep `t` (0 = oldest) covers
//! `[end - span + t*timestep, end - span + (t+1)*timestep)`.
//!
//! [`Window::inputs`] holds one [`WindowInput`] per input of the spec, in this
//! fixed order ([`INPUT_ORDER`]), skipping inputs the spec does not have:
//! `tactile`, `rgb`, `side_cam`, `top_cam`, `ft`, `proprio`. Every `data` is a
//! row-major (C order) tensor of `shape`; `mask[t]` is 1 when timestep `t`
//! has data for that input, 0 otherwise. **Masked timesteps hold zeros.**
//!
//! Images travel as `u8` pixels ([`Tensor::U8`], a quarter of the bytes of
//! `f32`), F/T and proprio as `f32`. What a model reads is always `f32`:
//! [`WindowInput::values`] (the inference service's preparation step, the
//! dataset builder's columns) scales the pixels by `1/255` and, for `tactile`
//! with `reference.subtract` and a reference found, subtracts the raw
//! reference frame the window carries with the input
//! ([`WindowInput::reference`], `[3, H, W]` `u8`) from each frame of each
//! present timestep. [`Window::to_f32`] is the same window as `f32` tensors
//! (what version 1 of the encoding carried; in version 2 it is a valid window
//! too, with `dtype` f32 images, and it serves the same predictions).
//!
//! | input | shape | content (model values) |
//! |---|---|---|
//! | image (`tactile` `rgb` `side_cam` `top_cam`) | `[T, 3*F1, H, W]` | F1 frames per timestep stacked on channels in time order: channels `3j..3j+3` are R, G, B of frame `j`. On the wire `u8` pixels of the resized frame (rounded to nearest, see `temu-window`); values `pixel/255` in `[0, 1]`; for `tactile` with `reference.subtract` and a reference found, `pixel/255 - reference/255`, so in `[-1, 1]`. Mono8 sources give R = G = B. |
//! | `ft` | `[T, F2, 6]` | F2 readings per timestep: Fx Fy Fz (N), Tx Ty Tz (N·m), standardised `(v - ft_mean) / ft_std` when `normalization` is set |
//! | `proprio` | `[T, 15]` | joint positions 0..6 (rad), joint velocities 0..6 (rad/s), gripper width (m), gripper force (N), command force (N); standardised with `proprio_mean/std` when `normalization` is set |
//!
//! Sampling ([`Sampling::Nearest`]): the `j`-th of `F` samples of timestep `t`
//! targets `start_t + floor((2j+1) * timestep_ns / (2F))` (the centre of the
//! j-th of F equal sub-intervals); the sample of the stream nearest the target
//! *within that timestep* is taken (ties: the earlier stamp). A timestep with
//! no sample of a stream is masked for the inputs that use it; a timestep with
//! at least one sample fills every slot (several slots may take the same
//! sample). `proprio` takes, per stream (joints, gripper), the sample nearest
//! the timestep's end — the latest one in the timestep — and is masked unless
//! both streams have one.
//!
//! The images are resized from their source resolution to `W x H` (see the
//! `temu-window` crate for the exact, bit-reproducible arithmetic: area
//! averaging for integer downscale factors, else bilinear with pixel centres
//! at `+0.5`, as `torch.nn.functional.interpolate(mode="bilinear",
//! align_corners=False)`).
//!
//! # Invariants of the spec
//!
//! - The JSON is versioned ([`WINDOW_SPEC_FORMAT`], [`WINDOW_SPEC_VERSION`])
//!   and strict (unknown fields are errors); [`WindowSpec::from_json`] checks
//!   the format and version first, then every field ([`WindowSpec::validate`],
//!   which names the field). [`WINDOW_SPEC_JSON_SCHEMA`] describes the same
//!   document as JSON Schema.
//! - [`WindowSpec::id`] is a hash of the canonical (compact) JSON: two specs
//!   with the same id produce the same windows; consumers compare ids, and
//!   every [`Window`] carries the id of the spec that made it.
//!
//! # Wire encoding of a window
//!
//! Little-endian, like [`crate::wire`]; floats are their IEEE bit patterns.
//!
//! ```text
//! magic              [u8; 2] = "TW"
//! version            u16     = WINDOW_WIRE_VERSION
//! flags              u8      = 0 (0xFF: the producer encoded an invalid window)
//! end_ns             i64
//! reference_found    u8      0 | 1
//! dropped_non_finite u32
//! spec_id length     u8      <= MAX_SPEC_ID_LEN, then the UTF-8 bytes
//! input count        u8      <= MAX_WINDOW_INPUTS, then per input:
//!   name length      u8      <= MAX_INPUT_NAME_LEN, then the UTF-8 bytes
//!   rank             u8      1..=MAX_RANK
//!   shape            rank x u32; product <= MAX_WINDOW_FLOATS
//!   dtype            u8      0 = f32 | 1 = u8
//!   data             product(shape) x (f32 | u8)
//!   mask             shape[0] x u8, each 0 | 1
//!   reference        u8      0 | 1 (u8 inputs of shape [T, 3*F, H, W] only), then
//!     frame          3 * H * W x u8, planar like one frame of data
//! ```
//!
//! Version 2 added `dtype` and `reference`; version 1 (every input `f32`, no
//! reference) is refused with [`WindowDecodeError::UnsupportedVersion`]:
//! windows are never stored in this encoding (the dataset builder writes
//! Arrow), so only a mixed deployment meets one, and it is told so.
//!
//! Decoding is strict and total, as in [`crate::wire`]: it never panics, never
//! allocates more than the input's length (every declared size is checked
//! against its limit and the remaining input before allocating), accepts
//! only canonical encodings (`encode_window(&decode_window(b)?) == b`), and
//! rejects the encoding of a window [`validate_window`] rejects.
#![forbid(unsafe_code)]

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::messages::Stream;

/// `format` of every window spec document.
pub const WINDOW_SPEC_FORMAT: &str = "temu-window-spec";
/// `version` of the window spec layout this build reads and writes.
pub const WINDOW_SPEC_VERSION: u32 = 1;

/// The order of [`Window::inputs`] (inputs the spec lacks are skipped).
pub const INPUT_ORDER: [&str; 6] = ["tactile", "rgb", "side_cam", "top_cam", "ft", "proprio"];
/// Name of the force/torque input.
pub const FT_INPUT: &str = "ft";
/// Name of the proprioceptive input.
pub const PROPRIO_INPUT: &str = "proprio";
/// Values per F/T reading: Fx Fy Fz Tx Ty Tz.
pub const FT_DIM: usize = 6;
/// Values per proprio timestep: 6 joint positions, 6 joint velocities,
/// gripper width, gripper force, command force.
pub const PROPRIO_DIM: usize = 15;

/// Longest duration any spec field may hold: 24 h.
pub const MAX_DURATION_NS: i64 = 24 * 3600 * 1_000_000_000;
/// Most timesteps per window.
pub const MAX_TIMESTEPS: u32 = 4096;
/// Most frames (F1) or readings (F2) per timestep.
pub const MAX_SAMPLES_PER_TIMESTEP: u32 = 4096;
/// Largest image width or height of an input, pixels.
pub const MAX_INPUT_SIDE: u32 = 1024;
/// Most values (of either element type) in one input of one window: 64 Mi.
pub const MAX_WINDOW_FLOATS: u64 = 1 << 26;

/// Why a spec cannot be used. Names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SpecError {
    /// The document is not JSON of the spec's shape (serde's message names the
    /// field or position).
    #[error("window spec is not a valid document: {0}")]
    Json(String),
    /// A field holds a value the spec does not allow.
    #[error("invalid window spec: `{field}` {problem}")]
    Invalid { field: String, problem: String },
}

fn invalid(field: impl Into<String>, problem: impl Into<String>) -> SpecError {
    SpecError::Invalid { field: field.into(), problem: problem.into() }
}

/// How an image stream becomes an input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInput {
    /// Frames per timestep (the seeds' F1).
    pub frames: u32,
    /// Output width, pixels.
    pub width: u32,
    /// Output height, pixels.
    pub height: u32,
}

/// How the F/T stream becomes an input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FtInput {
    /// Readings per timestep (the seeds' F2).
    pub readings: u32,
}

/// How samples are picked within a timestep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sampling {
    /// The sample nearest each target time, within the timestep (module docs).
    Nearest,
}

/// The pre-contact tactile reference (Li et al. 2018).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceRule {
    /// Gripper force at which contact starts, newtons (the `force` rule).
    pub contact_force_n: f32,
    /// Subtract the reference frame from every tactile frame.
    pub subtract: bool,
    /// How the moment of contact is found. Absent means [`ContactRule::Force`]
    /// and is left out of the canonical JSON, so specs that predate the rule
    /// (the shipped model's) keep their id.
    #[serde(default, skip_serializing_if = "ContactRule::is_force")]
    pub contact: ContactRule,
}

/// How the windowing core finds the grasp's moment of contact, for the
/// pre-contact reference. Robots without a measured gripper force (PoseIt's
/// files, many ROS grippers) use `width` or `tactile`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum ContactRule {
    /// The gripper force rises through `contact_force_n`.
    #[default]
    Force,
    /// The gripper closes: its width falls `closing_m` below the widest it
    /// was since it last opened (reopening by half that re-arms the rule).
    Width { closing_m: f32 },
    /// The tactile image changes: a frame's mean absolute difference from the
    /// first frame since the last release (values `pixel/255`) reaches
    /// `change`; falling back below half of it is a release.
    Tactile { change: f32 },
}

impl ContactRule {
    pub fn is_force(&self) -> bool {
        matches!(self, ContactRule::Force)
    }

    /// The rule's name in the spec (`force`, `width`, `tactile`).
    pub fn name(&self) -> &'static str {
        match self {
            ContactRule::Force => "force",
            ContactRule::Width { .. } => "width",
            ContactRule::Tactile { .. } => "tactile",
        }
    }
}

/// Where a streaming window ends ([`WindowSpec::ends`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum Ends {
    /// On the hop grid `k * hop_ns`.
    #[default]
    Grid,
    /// At each accepted frame of `stream` (an image input of the spec):
    /// the window ends at the frame's stamp + 1 ns, so it is *end-inclusive*
    /// of that frame, and it is final on the frame's arrival as soon as the
    /// spec's other streams have reached their final points (a stream
    /// faster than the frame rate delays it by under one of its periods; a
    /// slower stream by up to one of its periods, so onset specs leave slow
    /// streams out). `hop_ns` is then the least spacing of two window ends:
    /// a frame stamped less than `hop_ns` after the last window's frame ends
    /// no window (`hop_ns` = 1: every frame).
    Frames { stream: Stream },
}

impl Ends {
    pub fn is_grid(&self) -> bool {
        matches!(self, Ends::Grid)
    }

    /// The stream whose frames end windows, for [`Ends::Frames`].
    pub fn frame_stream(&self) -> Option<Stream> {
        match self {
            Ends::Grid => None,
            Ends::Frames { stream } => Some(*stream),
        }
    }
}

/// Standardisation constants, computed on a training split by the dataset
/// builder: `(v - mean) / std`, per channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub ft_mean: [f32; FT_DIM],
    pub ft_std: [f32; FT_DIM],
    pub proprio_mean: [f32; PROPRIO_DIM],
    pub proprio_std: [f32; PROPRIO_DIM],
}

/// How sensor streams become a window. See the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowSpec {
    /// Always [`WINDOW_SPEC_FORMAT`].
    pub format: String,
    /// Always [`WINDOW_SPEC_VERSION`].
    pub version: u32,
    /// Length of a timestep, ns (seeds: 1 s).
    pub timestep_ns: i64,
    /// Timesteps per window (seeds: 9, the last 9 s of grasp + pose).
    pub timesteps: u32,
    /// Streaming hop between window ends, ns (window ends lie on `k * hop_ns`;
    /// with [`Ends::Frames`], the least spacing of two ends).
    pub hop_ns: i64,
    /// How late (in sensor time, behind the newest sample seen) a sample may
    /// arrive and still count, ns — and the emission deadline: a window is
    /// emitted as soon as every stream it uses has passed the last point at
    /// which it could still change the window (per-stream watermarks, see the
    /// `temu-window` crate), and at the latest once any stream is
    /// `lateness_ns` past its end (a stream that has gone quiet is then
    /// masked rather than waited for).
    pub lateness_ns: i64,
    /// How far a stream's own samples may arrive out of stamp order (sensor
    /// time, ns): a stream counts as past a point once its newest sample is
    /// `skew_ns` beyond it. 0 (the default, and left out of the JSON) when
    /// each stream arrives in stamp order, as one publisher per key over
    /// Zenoh delivers it. At most `lateness_ns`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub skew_ns: i64,
    /// Where windows end when streaming: on the hop grid (the default, left
    /// out of the JSON, so existing specs keep their id) or at each frame of
    /// one image stream (the slip-onset model's windows).
    #[serde(default, skip_serializing_if = "Ends::is_grid")]
    pub ends: Ends,
    /// How far back gripper and tactile history is kept for the pre-contact
    /// reference, ns (>= the window span).
    pub history_ns: i64,
    /// Image inputs by stream name (`tactile` `rgb` `side_cam` `top_cam`).
    pub images: BTreeMap<String, ImageInput>,
    /// The F/T input, if any.
    pub ft: Option<FtInput>,
    /// Whether the window has the `proprio` input (joints + gripper).
    pub proprio: bool,
    pub sampling: Sampling,
    pub reference: ReferenceRule,
    /// Added to a stream's stamps before anything else (aligns sensor clocks),
    /// by stream name (any sensor stream), ns.
    pub clock_offsets_ns: BTreeMap<String, i64>,
    /// Standardisation of `ft` and `proprio`; `None`: raw values.
    pub normalization: Option<Normalization>,
}

impl WindowSpec {
    /// The seeds' setup: 9 timesteps of 1 s; tactile and main RGB camera at the
    /// simulator's default resolutions, 3 frames per timestep; F/T with 10
    /// readings per timestep; proprio; pre-contact subtraction at 1 N; a
    /// 250 ms hop, 200 ms lateness, 30 s of reference history; raw values.
    pub fn seeds_default() -> Self {
        let mut images = BTreeMap::new();
        images.insert("tactile".to_string(), ImageInput { frames: 3, width: 32, height: 32 });
        images.insert("rgb".to_string(), ImageInput { frames: 3, width: 32, height: 24 });
        WindowSpec {
            format: WINDOW_SPEC_FORMAT.to_string(),
            version: WINDOW_SPEC_VERSION,
            timestep_ns: 1_000_000_000,
            timesteps: 9,
            hop_ns: 250_000_000,
            lateness_ns: 200_000_000,
            skew_ns: 0,
            ends: Ends::Grid,
            history_ns: 30_000_000_000,
            images,
            ft: Some(FtInput { readings: 10 }),
            proprio: true,
            sampling: Sampling::Nearest,
            reference: ReferenceRule { contact_force_n: 1.0, subtract: true, contact: ContactRule::Force },
            clock_offsets_ns: BTreeMap::new(),
            normalization: None,
        }
    }

    /// `timesteps * timestep_ns` (saturating; a valid spec never saturates).
    pub fn span_ns(&self) -> i64 {
        self.timestep_ns.saturating_mul(i64::from(self.timesteps))
    }

    /// The image input of a stream, if the spec has one.
    pub fn image(&self, stream: Stream) -> Option<&ImageInput> {
        self.images.get(stream.name())
    }

    /// The clock offset of a stream (0 when not set).
    pub fn clock_offset_ns(&self, stream: Stream) -> i64 {
        self.clock_offsets_ns.get(stream.name()).copied().unwrap_or(0)
    }

    /// Checks every field; the first problem is returned, naming the field.
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.format != WINDOW_SPEC_FORMAT {
            return Err(invalid("format", format!("must be {WINDOW_SPEC_FORMAT:?}, got {:?}", self.format)));
        }
        if self.version != WINDOW_SPEC_VERSION {
            return Err(invalid(
                "version",
                format!("{} is not supported (this build reads {WINDOW_SPEC_VERSION})", self.version),
            ));
        }
        if !(1..=MAX_DURATION_NS).contains(&self.timestep_ns) {
            return Err(invalid(
                "timestep_ns",
                format!("must be in 1..={MAX_DURATION_NS} ns, got {}", self.timestep_ns),
            ));
        }
        if !(1..=MAX_TIMESTEPS).contains(&self.timesteps) {
            return Err(invalid("timesteps", format!("must be in 1..={MAX_TIMESTEPS}, got {}", self.timesteps)));
        }
        let span = match self.timestep_ns.checked_mul(i64::from(self.timesteps)) {
            Some(s) if s <= MAX_DURATION_NS => s,
            _ => {
                return Err(invalid(
                    "timesteps",
                    format!("timesteps * timestep_ns must be at most {MAX_DURATION_NS} ns (24 h)"),
                ))
            }
        };
        if !(1..=MAX_DURATION_NS).contains(&self.hop_ns) {
            return Err(invalid("hop_ns", format!("must be in 1..={MAX_DURATION_NS} ns, got {}", self.hop_ns)));
        }
        if !(0..span).contains(&self.lateness_ns) {
            return Err(invalid(
                "lateness_ns",
                format!("must be >= 0 and less than the span {span} ns, got {}", self.lateness_ns),
            ));
        }
        if !(0..=self.lateness_ns).contains(&self.skew_ns) {
            return Err(invalid(
                "skew_ns",
                format!("must be >= 0 and at most lateness_ns ({} ns), got {}", self.lateness_ns, self.skew_ns),
            ));
        }
        if let Ends::Frames { stream } = self.ends {
            if !self.images.contains_key(stream.name()) {
                return Err(invalid(
                    "ends.stream",
                    format!("{:?} is not an image input of the spec (windows end at its frames)", stream.name()),
                ));
            }
        }
        if !(span..=MAX_DURATION_NS).contains(&self.history_ns) {
            return Err(invalid(
                "history_ns",
                format!(
                    "must be at least the span {span} ns and at most {MAX_DURATION_NS} ns, got {}",
                    self.history_ns
                ),
            ));
        }
        let t = u64::from(self.timesteps);
        for (name, input) in &self.images {
            let field = |f: &str| format!("images.{name}.{f}");
            match Stream::from_name(name) {
                Some(s) if s.is_image() => {}
                _ => {
                    return Err(invalid(
                        format!("images.{name}"),
                        "is not an image stream (tactile, rgb, side_cam, top_cam)",
                    ))
                }
            }
            if !(1..=MAX_SAMPLES_PER_TIMESTEP).contains(&input.frames) {
                return Err(invalid(
                    field("frames"),
                    format!("must be in 1..={MAX_SAMPLES_PER_TIMESTEP}, got {}", input.frames),
                ));
            }
            for (f, v) in [("width", input.width), ("height", input.height)] {
                if !(1..=MAX_INPUT_SIDE).contains(&v) {
                    return Err(invalid(field(f), format!("must be in 1..={MAX_INPUT_SIDE} pixels, got {v}")));
                }
            }
            let floats = t * 3 * u64::from(input.frames) * u64::from(input.width) * u64::from(input.height);
            if floats > MAX_WINDOW_FLOATS {
                return Err(invalid(
                    field("frames"),
                    format!("the input would hold {floats} values per window, more than {MAX_WINDOW_FLOATS}"),
                ));
            }
        }
        if let Some(ft) = &self.ft {
            if !(1..=MAX_SAMPLES_PER_TIMESTEP).contains(&ft.readings) {
                return Err(invalid(
                    "ft.readings",
                    format!("must be in 1..={MAX_SAMPLES_PER_TIMESTEP}, got {}", ft.readings),
                ));
            }
            let floats = t * u64::from(ft.readings) * FT_DIM as u64;
            if floats > MAX_WINDOW_FLOATS {
                return Err(invalid(
                    "ft.readings",
                    format!("the input would hold {floats} values per window, more than {MAX_WINDOW_FLOATS}"),
                ));
            }
        }
        if self.images.is_empty() && self.ft.is_none() && !self.proprio {
            return Err(invalid("images", "the spec has no inputs: give images, ft or proprio"));
        }
        let r = &self.reference;
        if !(r.contact_force_n.is_finite() && r.contact_force_n > 0.0) {
            return Err(invalid(
                "reference.contact_force_n",
                format!("must be a finite force > 0 N, got {}", r.contact_force_n),
            ));
        }
        match r.contact {
            ContactRule::Force => {}
            ContactRule::Width { closing_m } => {
                if !(closing_m.is_finite() && closing_m > 0.0) {
                    return Err(invalid("reference.contact.closing_m", format!("must be a finite width > 0 m, got {closing_m}")));
                }
            }
            ContactRule::Tactile { change } => {
                if !(change.is_finite() && change > 0.0 && change <= 1.0) {
                    return Err(invalid("reference.contact.change", format!("must be in (0, 1] (pixel/255), got {change}")));
                }
            }
        }
        for name in self.clock_offsets_ns.keys() {
            match Stream::from_name(name) {
                Some(s) if s != Stream::Events => {}
                _ => return Err(invalid(format!("clock_offsets_ns.{name}"), "is not a sensor stream")),
            }
        }
        if let Some(n) = &self.normalization {
            let check = |field: &str, means: &[f32], stds: &[f32]| -> Result<(), SpecError> {
                for (i, m) in means.iter().enumerate() {
                    if !m.is_finite() {
                        return Err(invalid(
                            format!("normalization.{field}_mean[{i}]"),
                            format!("must be finite, got {m}"),
                        ));
                    }
                }
                for (i, s) in stds.iter().enumerate() {
                    if !(s.is_finite() && *s > 0.0) {
                        return Err(invalid(
                            format!("normalization.{field}_std[{i}]"),
                            format!("must be finite and > 0, got {s}"),
                        ));
                    }
                }
                Ok(())
            };
            check("ft", &n.ft_mean, &n.ft_std)?;
            check("proprio", &n.proprio_mean, &n.proprio_std)?;
        }
        Ok(())
    }

    /// Parses and validates a spec document. The format and version are
    /// checked before the fields, so a document of another version is refused
    /// as such rather than for its unknown fields.
    pub fn from_json(json: &str) -> Result<WindowSpec, SpecError> {
        let value: serde_json::Value = serde_json::from_str(json).map_err(|e| SpecError::Json(e.to_string()))?;
        let obj = value.as_object().ok_or_else(|| SpecError::Json("the document is not a JSON object".into()))?;
        match obj.get("format").and_then(|f| f.as_str()) {
            Some(WINDOW_SPEC_FORMAT) => {}
            Some(other) => return Err(invalid("format", format!("must be {WINDOW_SPEC_FORMAT:?}, got {other:?}"))),
            None => return Err(invalid("format", format!("missing: must be {WINDOW_SPEC_FORMAT:?}"))),
        }
        match obj.get("version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(WINDOW_SPEC_VERSION) => {}
            Some(v) => {
                return Err(invalid(
                    "version",
                    format!("{v} is not supported (this build reads {WINDOW_SPEC_VERSION})"),
                ))
            }
            None => return Err(invalid("version", "missing or not a non-negative integer")),
        }
        let spec: WindowSpec = serde_json::from_value(value).map_err(|e| SpecError::Json(e.to_string()))?;
        spec.validate()?;
        Ok(spec)
    }

    /// Pretty JSON with a stable field order (declaration order; maps sorted).
    pub fn to_json(&self) -> String {
        // Serialising plain structs, strings, integers, finite-or-not floats
        // and string-keyed maps cannot fail; non-finite floats become `null`.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The canonical JSON: compact, stable field order. [`WindowSpec::id`]
    /// hashes it.
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Stable id: FNV-1a 64 of [`WindowSpec::canonical_json`], 16 lowercase
    /// hex digits.
    pub fn id(&self) -> String {
        format!("{:016x}", fnv1a64(self.canonical_json().as_bytes()))
    }

    /// The input names of windows made under this spec, in [`INPUT_ORDER`].
    pub fn input_names(&self) -> Vec<&'static str> {
        INPUT_ORDER
            .into_iter()
            .filter(|n| match *n {
                FT_INPUT => self.ft.is_some(),
                PROPRIO_INPUT => self.proprio,
                image => self.images.contains_key(image),
            })
            .collect()
    }

    /// The shape of an input of this spec's windows; `None` for a name the
    /// spec has no input for.
    pub fn input_shape(&self, name: &str) -> Option<Vec<u32>> {
        let t = self.timesteps;
        match name {
            FT_INPUT => self.ft.map(|f| vec![t, f.readings, FT_DIM as u32]),
            PROPRIO_INPUT => self.proprio.then(|| vec![t, PROPRIO_DIM as u32]),
            image => self.images.get(image).map(|i| vec![t, 3 * i.frames, i.height, i.width]),
        }
    }

    /// Bytes of the encoding of a window of this spec as the windowing core
    /// makes it (images `u8`, the rest `f32`), with the tactile reference
    /// frame when the spec subtracts one: the largest window it makes (one
    /// without a reference found is `3 * H * W` bytes shorter).
    pub fn encoded_window_len(&self) -> usize {
        let mut n = window_header_len(self.id().len());
        for name in self.input_names() {
            let shape = self.input_shape(name).unwrap_or_default();
            let elems: usize = shape.iter().map(|&d| d as usize).product();
            let (dtype, reference) = match self.images.get(name) {
                Some(i) if name == "tactile" && self.reference.subtract => (DType::U8, 3 * i.width as usize * i.height as usize),
                Some(_) => (DType::U8, 0),
                None => (DType::F32, 0),
            };
            n += input_encoded_len(name.len(), shape.len(), shape.first().map_or(0, |&t| t as usize), elems, dtype, reference);
        }
        n
    }
}

fn is_zero(v: &i64) -> bool {
    *v == 0
}

/// FNV-1a, 64 bit.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// JSON Schema (draft 2020-12) of the window spec document.
pub const WINDOW_SPEC_JSON_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "$id": "urn:temu:window-spec:1",
  "title": "TEMU window spec, version 1",
  "description": "How sensor streams become a feature window (temu_schemas::window::WindowSpec). Durations are nanoseconds of sensor time.",
  "type": "object",
  "additionalProperties": false,
  "required": ["format", "version", "timestep_ns", "timesteps", "hop_ns", "lateness_ns", "history_ns", "images", "proprio", "sampling", "reference", "clock_offsets_ns"],
  "properties": {
    "format": { "const": "temu-window-spec" },
    "version": { "const": 1 },
    "timestep_ns": { "type": "integer", "minimum": 1, "maximum": 86400000000000, "description": "length of a timestep" },
    "timesteps": { "type": "integer", "minimum": 1, "maximum": 4096, "description": "timesteps per window; timesteps * timestep_ns <= 24 h" },
    "hop_ns": { "type": "integer", "minimum": 1, "maximum": 86400000000000, "description": "streaming hop; window ends lie on k * hop_ns" },
    "lateness_ns": { "type": "integer", "minimum": 0, "description": "how late a sample may arrive and still count, and the emission deadline (a window is emitted at the latest once any stream is this far past its end); less than the span" },
    "skew_ns": { "type": "integer", "minimum": 0, "description": "how far a stream's own samples may arrive out of stamp order; at most lateness_ns; absent means 0" },
    "ends": {
      "description": "where streaming windows end; absent = grid (on k * hop_ns)",
      "oneOf": [
        { "type": "object", "additionalProperties": false, "required": ["rule"], "properties": { "rule": { "const": "grid" } } },
        { "type": "object", "additionalProperties": false, "required": ["rule", "stream"],
          "properties": { "rule": { "const": "frames" }, "stream": { "enum": ["tactile", "rgb", "side_cam", "top_cam"], "description": "an image input of the spec; each accepted frame ends a window at its stamp + 1 ns (hop_ns: least spacing of two ends)" } } }
      ]
    },
    "history_ns": { "type": "integer", "minimum": 1, "maximum": 86400000000000, "description": "gripper/tactile history kept for the pre-contact reference; at least the span" },
    "images": {
      "type": "object",
      "propertyNames": { "enum": ["tactile", "rgb", "side_cam", "top_cam"] },
      "additionalProperties": { "$ref": "#/$defs/image_input" }
    },
    "ft": { "oneOf": [ { "type": "null" }, { "$ref": "#/$defs/ft_input" } ] },
    "proprio": { "type": "boolean" },
    "sampling": { "enum": ["nearest"] },
    "reference": { "$ref": "#/$defs/reference" },
    "clock_offsets_ns": {
      "type": "object",
      "propertyNames": { "enum": ["tactile", "rgb", "side_cam", "top_cam", "ft", "gripper", "joints"] },
      "additionalProperties": { "type": "integer" }
    },
    "normalization": { "oneOf": [ { "type": "null" }, { "$ref": "#/$defs/normalization" } ] }
  },
  "$defs": {
    "image_input": {
      "type": "object",
      "additionalProperties": false,
      "required": ["frames", "width", "height"],
      "properties": {
        "frames": { "type": "integer", "minimum": 1, "maximum": 4096, "description": "F1, frames per timestep" },
        "width": { "type": "integer", "minimum": 1, "maximum": 1024 },
        "height": { "type": "integer", "minimum": 1, "maximum": 1024 }
      }
    },
    "ft_input": {
      "type": "object",
      "additionalProperties": false,
      "required": ["readings"],
      "properties": {
        "readings": { "type": "integer", "minimum": 1, "maximum": 4096, "description": "F2, readings per timestep" }
      }
    },
    "reference": {
      "type": "object",
      "additionalProperties": false,
      "required": ["contact_force_n", "subtract"],
      "properties": {
        "contact_force_n": { "type": "number", "exclusiveMinimum": 0 },
        "subtract": { "type": "boolean" },
        "contact": {
          "description": "how contact is found; absent = force (gripper force through contact_force_n)",
          "oneOf": [
            { "type": "object", "additionalProperties": false, "required": ["rule"], "properties": { "rule": { "const": "force" } } },
            { "type": "object", "additionalProperties": false, "required": ["rule", "closing_m"],
              "properties": { "rule": { "const": "width" }, "closing_m": { "type": "number", "exclusiveMinimum": 0 } } },
            { "type": "object", "additionalProperties": false, "required": ["rule", "change"],
              "properties": { "rule": { "const": "tactile" }, "change": { "type": "number", "exclusiveMinimum": 0, "maximum": 1 } } }
          ]
        }
      }
    },
    "normalization": {
      "type": "object",
      "additionalProperties": false,
      "required": ["ft_mean", "ft_std", "proprio_mean", "proprio_std"],
      "properties": {
        "ft_mean": { "$ref": "#/$defs/vec6" },
        "ft_std": { "$ref": "#/$defs/pos6" },
        "proprio_mean": { "$ref": "#/$defs/vec15" },
        "proprio_std": { "$ref": "#/$defs/pos15" }
      }
    },
    "vec6": { "type": "array", "items": { "type": "number" }, "minItems": 6, "maxItems": 6 },
    "pos6": { "type": "array", "items": { "type": "number", "exclusiveMinimum": 0 }, "minItems": 6, "maxItems": 6 },
    "vec15": { "type": "array", "items": { "type": "number" }, "minItems": 15, "maxItems": 15 },
    "pos15": { "type": "array", "items": { "type": "number", "exclusiveMinimum": 0 }, "minItems": 15, "maxItems": 15 }
  }
}"##;

// ---------------------------------------------------------------------------
// The Window message

/// Element type of a window input on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    U8,
}

impl DType {
    /// Its tag in the window encoding.
    pub fn tag(self) -> u8 {
        match self {
            DType::F32 => 0,
            DType::U8 => 1,
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::U8 => 1,
        }
    }
}

/// The values of a window input as they travel: `f32` (F/T, proprio, and
/// images of a window converted with [`Window::to_f32`]) or `u8` pixels
/// (images as the windowing core makes them). [`WindowInput::values`] gives
/// the `f32` tensor a model reads either way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tensor {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl Tensor {
    pub fn dtype(&self) -> DType {
        match self {
            Tensor::F32(_) => DType::F32,
            Tensor::U8(_) => DType::U8,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Tensor::F32(v) => v.len(),
            Tensor::U8(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The `f32` values, if that is the element type.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match self {
            Tensor::F32(v) => Some(v),
            Tensor::U8(_) => None,
        }
    }
}

/// One input of a window. See the module docs for the layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowInput {
    /// One of [`INPUT_ORDER`].
    pub name: String,
    /// Tensor shape; `shape[0]` is the number of timesteps.
    pub shape: Vec<u32>,
    /// Row-major values, `product(shape)` of them.
    pub data: Tensor,
    /// Per timestep: 1 = the timestep has data, 0 = masked (data zeros).
    pub mask: Vec<u8>,
    /// `u8` image inputs only: a planar `[3, H, W]` frame subtracted from
    /// every frame of every present timestep when the values are read
    /// ([`WindowInput::values`]) — the pre-contact reference of `tactile`
    /// when the spec subtracts it and one was found.
    pub reference: Option<Vec<u8>>,
}

impl WindowInput {
    /// The `f32` tensor a model reads (see the module docs): `f32` data as
    /// they are; `u8` pixels as `p as f32 / 255.0`, or with a reference
    /// `p as f32 / 255.0 - r as f32 / 255.0` at present timesteps (masked
    /// timesteps stay 0) — the arithmetic the windowing core used when it
    /// carried `f32` images, so the values are bit-identical to it.
    pub fn values(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.data.len());
        self.extend_values(&mut out);
        out
    }

    /// [`WindowInput::values`], appended to `out`.
    pub fn extend_values(&self, out: &mut Vec<f32>) {
        match &self.data {
            Tensor::F32(v) => out.extend_from_slice(v),
            Tensor::U8(px) => match &self.reference {
                None => out.extend(px.iter().map(|&p| f32::from(p) / 255.0)),
                Some(r) if !r.is_empty() && !self.mask.is_empty() => {
                    let per_t = px.len() / self.mask.len();
                    for (t, chunk) in px.chunks(per_t.max(1)).enumerate() {
                        if self.mask.get(t).copied().unwrap_or(0) == 0 {
                            out.extend(std::iter::repeat_n(0.0f32, chunk.len()));
                            continue;
                        }
                        for frame in chunk.chunks(r.len()) {
                            out.extend(frame.iter().zip(r).map(|(&p, &q)| f32::from(p) / 255.0 - f32::from(q) / 255.0));
                        }
                    }
                }
                Some(_) => out.extend(px.iter().map(|&p| f32::from(p) / 255.0)),
            },
        }
    }
}

/// A feature window: model inputs for the time range `[end_ns - span, end_ns)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Window {
    /// End of the window (exclusive), sensor clock ns.
    pub end_ns: i64,
    /// [`WindowSpec::id`] of the spec that made it.
    pub spec_id: String,
    /// The spec's inputs, in [`INPUT_ORDER`].
    pub inputs: Vec<WindowInput>,
    /// Whether a pre-contact tactile reference was found (and, with
    /// `reference.subtract`, subtracted).
    pub reference_found: bool,
    /// Non-finite samples of the spec's streams, stamped inside the window,
    /// that were dropped.
    pub dropped_non_finite: u32,
}

impl Window {
    /// The input of that name, if the window has one.
    pub fn input(&self, name: &str) -> Option<&WindowInput> {
        self.inputs.iter().find(|i| i.name == name)
    }

    /// The same window with every input as the `f32` values a model reads
    /// ([`WindowInput::values`]) and no reference: what the `u8` encoding
    /// replaces, 4x its image bytes. Both serve the same predictions.
    pub fn to_f32(&self) -> Window {
        let inputs = self
            .inputs
            .iter()
            .map(|i| WindowInput {
                name: i.name.clone(),
                shape: i.shape.clone(),
                data: Tensor::F32(i.values()),
                mask: i.mask.clone(),
                reference: None,
            })
            .collect();
        Window {
            end_ns: self.end_ns,
            spec_id: self.spec_id.clone(),
            inputs,
            reference_found: self.reference_found,
            dropped_non_finite: self.dropped_non_finite,
        }
    }
}

/// First two bytes of every window encoding.
pub const WINDOW_MAGIC: [u8; 2] = *b"TW";
/// Version of the window wire layout; bump on any change.
pub const WINDOW_WIRE_VERSION: u16 = 2;
/// Flags byte [`encode_window`] writes for a window [`validate_window`] rejects.
pub const WINDOW_INVALID_FLAGS: u8 = 0xFF;
/// Longest spec id, bytes.
pub const MAX_SPEC_ID_LEN: usize = 64;
/// Longest input name, bytes.
pub const MAX_INPUT_NAME_LEN: usize = 32;
/// Most inputs in a window.
pub const MAX_WINDOW_INPUTS: usize = 16;
/// Highest tensor rank.
pub const MAX_RANK: usize = 8;

/// Why bytes are not a valid window encoding (or, from [`validate_window`],
/// why a window has none).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum WindowDecodeError {
    #[error("truncated window: {field} needs {needed} bytes, {available} left")]
    Truncated { needed: usize, available: usize, field: &'static str },
    #[error("bad magic {found:02x?}, expected \"TW\"")]
    BadMagic { found: [u8; 2] },
    #[error("unsupported window wire version {0} (this build speaks {WINDOW_WIRE_VERSION})")]
    UnsupportedVersion(u16),
    #[error("non-zero flags byte {0:#04x}")]
    NonZeroFlags(u8),
    #[error("invalid value {value} for {field}")]
    InvalidEnum { field: &'static str, value: u8 },
    #[error("{field} is {len}, more than the limit {max}")]
    TooLarge { field: &'static str, len: u64, max: u64 },
    #[error("{field} is {found}, expected {expected}")]
    LengthMismatch { field: &'static str, expected: u64, found: u64 },
    #[error("input rank must be 1..={MAX_RANK}, got {0}")]
    BadRank(usize),
    #[error("{field} is not valid UTF-8")]
    InvalidUtf8 { field: &'static str },
    #[error("{0} trailing bytes after the window")]
    TrailingBytes(usize),
    #[error("input {name}: a reference frame needs a u8 input of shape [T, 3*F, H, W] and 3*H*W bytes")]
    BadReference { name: String },
}

/// Number of elements of a shape, if it is within [`MAX_WINDOW_FLOATS`].
fn shape_len(shape: &[u32]) -> Result<u64, WindowDecodeError> {
    let mut n: u64 = 1;
    for &d in shape {
        n = n.saturating_mul(u64::from(d));
        if n > MAX_WINDOW_FLOATS {
            // Keep going would only saturate; the first excess is the answer.
            return Err(WindowDecodeError::TooLarge { field: "input.shape", len: n, max: MAX_WINDOW_FLOATS });
        }
    }
    Ok(n)
}

/// Length of the reference frame a `u8` input of rank 4 whose channels are
/// frames of 3 (`[T, 3*F, H, W]`) may carry: `3 * H * W`; `None` for any
/// other input.
fn reference_len(i: &WindowInput) -> Option<usize> {
    match (&i.data, i.shape.as_slice()) {
        (Tensor::U8(_), &[_, c, h, w]) if c > 0 && c % 3 == 0 => {
            usize::try_from(u64::from(h) * u64::from(w) * 3).ok().filter(|&n| n > 0)
        }
        _ => None,
    }
}

/// Checks that `w` has a valid encoding: the limits [`decode_window`]
/// enforces. Linear in the masks, O(1) in the data.
pub fn validate_window(w: &Window) -> Result<(), WindowDecodeError> {
    if w.spec_id.len() > MAX_SPEC_ID_LEN {
        return Err(WindowDecodeError::TooLarge {
            field: "spec_id",
            len: w.spec_id.len() as u64,
            max: MAX_SPEC_ID_LEN as u64,
        });
    }
    if w.inputs.len() > MAX_WINDOW_INPUTS {
        return Err(WindowDecodeError::TooLarge {
            field: "inputs",
            len: w.inputs.len() as u64,
            max: MAX_WINDOW_INPUTS as u64,
        });
    }
    for i in &w.inputs {
        if i.name.len() > MAX_INPUT_NAME_LEN {
            return Err(WindowDecodeError::TooLarge {
                field: "input.name",
                len: i.name.len() as u64,
                max: MAX_INPUT_NAME_LEN as u64,
            });
        }
        if i.shape.is_empty() || i.shape.len() > MAX_RANK {
            return Err(WindowDecodeError::BadRank(i.shape.len()));
        }
        let n = shape_len(&i.shape)?;
        if let Some(r) = &i.reference {
            let frame = reference_len(i);
            if frame != Some(r.len()) {
                return Err(WindowDecodeError::BadReference { name: i.name.clone() });
            }
        }
        if n != i.data.len() as u64 {
            return Err(WindowDecodeError::LengthMismatch {
                field: "input.data",
                expected: n,
                found: i.data.len() as u64,
            });
        }
        if i.mask.len() as u64 != u64::from(i.shape[0]) {
            return Err(WindowDecodeError::LengthMismatch {
                field: "input.mask",
                expected: u64::from(i.shape[0]),
                found: i.mask.len() as u64,
            });
        }
        if let Some(&value) = i.mask.iter().find(|&&m| m > 1) {
            return Err(WindowDecodeError::InvalidEnum { field: "input.mask", value });
        }
    }
    Ok(())
}

/// The exact length of `encode_window(w)`.
pub fn encoded_window_len(w: &Window) -> usize {
    let mut n = window_header_len(w.spec_id.len());
    for i in &w.inputs {
        n += input_encoded_len(i.name.len(), i.shape.len(), i.mask.len(), i.data.len(), i.data.dtype(), i.reference.as_ref().map_or(0, Vec::len));
    }
    n
}

/// Bytes of the encoding before the inputs: magic, version, flags, `end_ns`,
/// `reference_found`, `dropped_non_finite`, the spec id and the input count.
fn window_header_len(spec_id_len: usize) -> usize {
    2 + 2 + 1 + 8 + 1 + 4 + 1 + spec_id_len + 1
}

/// Bytes of one input's encoding: name, rank and `rank` dims, dtype,
/// `elems` values, `mask_len` mask bytes, the reference flag and frame.
fn input_encoded_len(name_len: usize, rank: usize, mask_len: usize, elems: usize, dtype: DType, reference_len: usize) -> usize {
    1 + name_len + 1 + 4 * rank + 1 + elems * dtype.size() + mask_len + 1 + reference_len
}

/// Encodes a window. Never fails; an invalid window is written with the flags
/// byte [`WINDOW_INVALID_FLAGS`], so decoding it fails (as in [`crate::wire`]).
pub fn encode_window(w: &Window) -> Vec<u8> {
    let mut out = vec![0u8; encoded_window_len(w)];
    let written = write_window(w, &mut out);
    debug_assert_eq!(written, out.len());
    out
}

/// Encodes a window into `out`, which must be exactly
/// [`encoded_window_len`] bytes (a buffer allocated for it: the windowing
/// service encodes into shared memory this way, without a copy). The same
/// bytes as [`encode_window`]; `Err` (and `out` untouched) when the length
/// differs.
pub fn encode_window_into(w: &Window, out: &mut [u8]) -> Result<(), WindowDecodeError> {
    let len = encoded_window_len(w);
    if out.len() != len {
        return Err(WindowDecodeError::LengthMismatch { field: "output buffer", expected: len as u64, found: out.len() as u64 });
    }
    write_window(w, out);
    Ok(())
}

/// A cursor over a buffer sized by [`encoded_window_len`].
struct Sink<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Sink<'_> {
    #[inline]
    fn put(&mut self, bytes: &[u8]) {
        // Sized by encoded_window_len, which counts every byte written below.
        let end = (self.pos + bytes.len()).min(self.buf.len());
        let n = end - self.pos;
        self.buf[self.pos..end].copy_from_slice(&bytes[..n]);
        self.pos = end;
    }

    /// `n` bytes to fill in place.
    #[inline]
    fn space(&mut self, n: usize) -> &mut [u8] {
        let end = (self.pos + n).min(self.buf.len());
        let s = &mut self.buf[self.pos..end];
        self.pos = end;
        s
    }
}

fn write_window(w: &Window, buf: &mut [u8]) -> usize {
    let mut out = Sink { buf, pos: 0 };
    let flags = if validate_window(w).is_ok() { 0 } else { WINDOW_INVALID_FLAGS };
    out.put(&WINDOW_MAGIC);
    out.put(&WINDOW_WIRE_VERSION.to_le_bytes());
    out.put(&[flags]);
    out.put(&w.end_ns.to_le_bytes());
    out.put(&[u8::from(w.reference_found)]);
    out.put(&w.dropped_non_finite.to_le_bytes());
    // Saturating lengths: an over-long field makes the window invalid, and the
    // flags byte already says so.
    out.put(&[u8::try_from(w.spec_id.len()).unwrap_or(u8::MAX)]);
    out.put(w.spec_id.as_bytes());
    out.put(&[u8::try_from(w.inputs.len()).unwrap_or(u8::MAX)]);
    for i in &w.inputs {
        out.put(&[u8::try_from(i.name.len()).unwrap_or(u8::MAX)]);
        out.put(i.name.as_bytes());
        out.put(&[u8::try_from(i.shape.len()).unwrap_or(u8::MAX)]);
        for d in &i.shape {
            out.put(&d.to_le_bytes());
        }
        out.put(&[i.data.dtype().tag()]);
        match &i.data {
            Tensor::F32(v) => {
                for (dst, x) in out.space(4 * v.len()).chunks_exact_mut(4).zip(v) {
                    dst.copy_from_slice(&x.to_bits().to_le_bytes());
                }
            }
            Tensor::U8(v) => out.put(v),
        }
        out.put(&i.mask);
        match &i.reference {
            None => out.put(&[0]),
            Some(r) => {
                out.put(&[1]);
                out.put(r);
            }
        }
    }
    out.pos
}

/// The bounds-checked cursor of [`crate::wire`], raising [`WindowDecodeError`].
type Reader<'a> = crate::wire::Reader<'a, WindowDecodeError>;

impl From<crate::wire::Truncated> for WindowDecodeError {
    fn from(t: crate::wire::Truncated) -> Self {
        WindowDecodeError::Truncated { needed: t.needed, available: t.available, field: t.field }
    }
}

impl Reader<'_> {
    fn string(
        &mut self,
        max: usize,
        len_field: &'static str,
        field: &'static str,
    ) -> Result<String, WindowDecodeError> {
        let len = usize::from(self.u8(len_field)?);
        if len > max {
            return Err(WindowDecodeError::TooLarge { field, len: len as u64, max: max as u64 });
        }
        let bytes = self.take(len, field)?;
        std::str::from_utf8(bytes).map(str::to_owned).map_err(|_| WindowDecodeError::InvalidUtf8 { field })
    }
}

/// Decodes one complete window encoding.
pub fn decode_window(bytes: &[u8]) -> Result<Window, WindowDecodeError> {
    let mut r = Reader::new(bytes);
    let magic = r.array::<2>("magic")?;
    if magic != WINDOW_MAGIC {
        return Err(WindowDecodeError::BadMagic { found: magic });
    }
    let version = u16::from_le_bytes(r.array("version")?);
    if version != WINDOW_WIRE_VERSION {
        return Err(WindowDecodeError::UnsupportedVersion(version));
    }
    match r.u8("flags")? {
        0 => {}
        f => return Err(WindowDecodeError::NonZeroFlags(f)),
    }
    let end_ns = i64::from_le_bytes(r.array("end_ns")?);
    let reference_found = match r.u8("reference_found")? {
        0 => false,
        1 => true,
        value => return Err(WindowDecodeError::InvalidEnum { field: "reference_found", value }),
    };
    let dropped_non_finite = r.u32("dropped_non_finite")?;
    let spec_id = r.string(MAX_SPEC_ID_LEN, "spec_id_len", "spec_id")?;
    let count = usize::from(r.u8("input_count")?);
    if count > MAX_WINDOW_INPUTS {
        return Err(WindowDecodeError::TooLarge { field: "inputs", len: count as u64, max: MAX_WINDOW_INPUTS as u64 });
    }
    let mut inputs = Vec::new();
    for _ in 0..count {
        let name = r.string(MAX_INPUT_NAME_LEN, "input.name_len", "input.name")?;
        let rank = usize::from(r.u8("input.rank")?);
        if rank == 0 || rank > MAX_RANK {
            return Err(WindowDecodeError::BadRank(rank));
        }
        let mut shape = Vec::with_capacity(rank);
        for _ in 0..rank {
            shape.push(r.u32("input.shape")?);
        }
        let n = shape_len(&shape)?;
        // n <= MAX_WINDOW_FLOATS, so n * 4 fits usize on every supported
        // target; `take` checks it against the remaining input before the
        // allocation below, which is therefore bounded by the input's length.
        let data = match r.u8("input.dtype")? {
            0 => {
                let raw = r.take(n as usize * 4, "input.data")?;
                Tensor::F32(raw.chunks_exact(4).map(|c| f32::from_bits(u32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect())
            }
            1 => Tensor::U8(r.take(n as usize, "input.data")?.to_vec()),
            value => return Err(WindowDecodeError::InvalidEnum { field: "input.dtype", value }),
        };
        let mask = r.take(shape[0] as usize, "input.mask")?;
        if let Some(&value) = mask.iter().find(|&&m| m > 1) {
            return Err(WindowDecodeError::InvalidEnum { field: "input.mask", value });
        }
        let mut input = WindowInput { name, shape, data, mask: mask.to_vec(), reference: None };
        match r.u8("input.reference")? {
            0 => {}
            1 => {
                let len = reference_len(&input).ok_or_else(|| WindowDecodeError::BadReference { name: input.name.clone() })?;
                input.reference = Some(r.take(len, "input.reference_frame")?.to_vec());
            }
            value => return Err(WindowDecodeError::InvalidEnum { field: "input.reference", value }),
        }
        inputs.push(input);
    }
    if !r.rest.is_empty() {
        return Err(WindowDecodeError::TrailingBytes(r.rest.len()));
    }
    Ok(Window { end_ns, spec_id, inputs, reference_found, dropped_non_finite })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_spec_is_valid_and_round_trips() {
        let s = WindowSpec::seeds_default();
        s.validate().unwrap();
        assert_eq!(s.span_ns(), 9_000_000_000);
        let back = WindowSpec::from_json(&s.to_json()).unwrap();
        assert_eq!(back, s);
        assert_eq!(back.id(), s.id());
        assert_eq!(s.id().len(), 16);
        assert_eq!(s.input_names(), vec!["tactile", "rgb", "ft", "proprio"]);
        assert_eq!(s.input_shape("tactile"), Some(vec![9, 9, 32, 32]));
        assert_eq!(s.input_shape("ft"), Some(vec![9, 10, 6]));
        assert_eq!(s.input_shape("proprio"), Some(vec![9, 15]));
        assert_eq!(s.input_shape("top_cam"), None);
    }

    #[test]
    fn frame_ends_round_trip_and_name_an_image_input() {
        let grid = WindowSpec::seeds_default();
        assert!(!grid.canonical_json().contains("\"ends\""), "grid ends are left out, so ids stay");
        let mut s = grid.clone();
        s.ends = Ends::Frames { stream: Stream::Tactile };
        s.validate().unwrap();
        assert!(s.canonical_json().contains(r#""ends":{"rule":"frames","stream":"tactile"}"#));
        assert_eq!(WindowSpec::from_json(&s.to_json()).unwrap(), s);
        assert_ne!(s.id(), grid.id());
        s.ends = Ends::Frames { stream: Stream::TopCam };
        let e = s.validate().unwrap_err();
        assert!(e.to_string().contains("ends.stream"), "{e}");
        let bad = grid.to_json().replacen("\"history_ns\"", "\"ends\": {\"rule\": \"frames\", \"stream\": \"ft\"},\n  \"history_ns\"", 1);
        assert!(matches!(WindowSpec::from_json(&bad), Err(SpecError::Invalid { .. }) | Err(SpecError::Json(_))));
    }

    #[test]
    fn id_changes_with_any_field() {
        let a = WindowSpec::seeds_default();
        let mut b = a.clone();
        b.hop_ns += 1;
        assert_ne!(a.id(), b.id());
        let mut c = a.clone();
        c.reference.subtract = false;
        assert_ne!(a.id(), c.id());
    }
}
