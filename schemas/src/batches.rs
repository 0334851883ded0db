//! The Arrow schema of each stream, and conversion between messages and
//! Arrow `RecordBatch`es. This is the documented archive format: the columns
//! below are what pyarrow, polars and DuckDB users read.
//!
//! # Invariants
//!
//! - One schema per [`Stream`]; one row per message, in message order.
//! - The robot is not a column: it is the archive's hive partition
//!   (`robot=<id>`). Readers that add partition columns (DuckDB, polars,
//!   pyarrow datasets) are fine: [`from_record_batch`] looks columns up by name
//!   and ignores extra ones.
//! - Columns are non-null unless marked *nullable*. Floats are stored
//!   bit-exactly (NaN and infinities included, as on the wire).
//! - Raw image rows (`rgb8`, `mono8`) hold exactly `width * height * bpp`
//!   bytes; event object names are at most [`MAX_NAME_LEN`] bytes. Both
//!   directions enforce this.
//! - Schema metadata: `temu.stream` = [`Stream::name`], `temu.schema_version`
//!   = [`SCHEMA_VERSION`] (decimal). When a batch carries either key,
//!   [`from_record_batch`] checks it; a batch without metadata (e.g. from a
//!   query engine) is accepted on its columns alone.
//!
//! # Columns
//!
//! Every stream starts with
//!
//! | column     | type   | meaning                          |
//! |------------|--------|----------------------------------|
//! | `stamp_ns` | int64  | sensor time, ns                  |
//! | `seq`      | uint64 | per-(robot, stream) sequence no. |
//!
//! then, by stream:
//!
//! - `tactile`, `rgb`, `side_cam`, `top_cam`: `width` uint32, `height` uint32
//!   (pixels), `encoding` utf8 (`rgb8` | `mono8` | `jpeg`), `data` binary
//!   (row-major pixels for raw encodings, the JPEG file for `jpeg`).
//! - `ft`: `fx fy fz` float32 (N), `tx ty tz` float32 (N·m).
//! - `gripper`: `width_m` float32 (m), `force_n` float32 (N),
//!   `command_force_n` float32 (N).
//! - `joints`: `position` (rad) and `velocity` (rad/s), each
//!   fixed_size_list<float32 not null>[6], joint 0 first.
//! - `events`: `episode` uint64, `object` utf8, `force_level_n` float32 (N),
//!   `pose` uint8, `kind` utf8 (`phase_start` | `phase_outcome` |
//!   `ground_truth` | `slip_state`), then nullable columns, set only for the kinds listed:
//!   `phase` utf8 (`grasping` `pose` `stability` `retract` `release` `done`;
//!   phase_start, phase_outcome), `outcome` utf8 (`pass` `slip` `drop`;
//!   phase_outcome), `unstable` bool, `slip_onset_ns` int64,
//!   `oracle_p_unstable` float32 and `observable_oracle_p_unstable` float32
//!   (ground_truth; each null when unknown; the last may be absent, as in
//!   archives written before the observable oracle), `slipping` bool
//!   (slip_state; absent in archives written before it).
//!   A value in a column its kind does not use is rejected.
#![forbid(unsafe_code)]

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use arrow::array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, StringArray, UInt32Array,
    UInt64Array, UInt8Array,
};
use arrow::datatypes::{DataType, Field, FieldRef, Schema, SchemaRef};
use arrow::error::ArrowError;
use arrow::record_batch::{RecordBatch, RecordBatchOptions};

use crate::messages::{
    EpisodeEvent, EventKind, ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState, Message,
    Outcome, Phase, Stream, MAX_NAME_LEN, SCHEMA_VERSION,
};

/// Schema metadata key holding [`Stream::name`].
pub const META_STREAM: &str = "temu.stream";
/// Schema metadata key holding [`SCHEMA_VERSION`].
pub const META_SCHEMA_VERSION: &str = "temu.schema_version";

/// Number of joints in the `position` / `velocity` lists.
pub const JOINTS: usize = 6;

const KIND_PHASE_START: &str = "phase_start";
const KIND_PHASE_OUTCOME: &str = "phase_outcome";
const KIND_GROUND_TRUTH: &str = "ground_truth";
const KIND_SLIP_STATE: &str = "slip_state";

/// Why messages cannot become a batch, or a batch cannot become messages.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BatchError {
    /// A message (at `row`) or the batch's `temu.stream` metadata is of another stream.
    #[error("row {row}: expected a {expected} message, found {found}")]
    WrongStream { expected: Stream, found: Stream, row: usize },
    /// The batch lacks a column of the stream's schema.
    #[error("missing column {0:?}")]
    MissingColumn(String),
    /// A column has the wrong Arrow type.
    #[error("column {column:?} has type {found}, expected {expected}")]
    ColumnType { column: String, expected: DataType, found: DataType },
    /// A null where the schema has none.
    #[error("unexpected null in column {column:?}, row {row}")]
    UnexpectedNull { column: String, row: usize },
    /// A value outside its column's domain (unknown enum name, image size
    /// mismatch, over-long name, value in a column its event kind does not use).
    #[error("invalid value in column {column:?}, row {row}: {detail}")]
    InvalidValue { column: String, row: usize, detail: String },
    /// The batch's schema metadata names an unknown stream or another schema version.
    #[error("schema metadata {key}={found:?} is not supported")]
    Metadata { key: &'static str, found: String },
    /// The images' data exceeds what one Arrow `binary` column can hold
    /// (2 GiB minus one); split the messages into smaller batches.
    #[error("{bytes} bytes of image data exceed one binary column's {max}-byte limit; split the batch")]
    DataTooLarge { bytes: usize, max: usize },
    #[error(transparent)]
    Arrow(#[from] ArrowError),
}

// ---------------------------------------------------------------------------
// Schemas

fn joint_item() -> FieldRef {
    Arc::new(Field::new("item", DataType::Float32, false))
}

fn joint_list_type() -> DataType {
    DataType::FixedSizeList(joint_item(), JOINTS as i32)
}

fn build_schema(stream: Stream) -> Schema {
    let mut fields = vec![Field::new("stamp_ns", DataType::Int64, false), Field::new("seq", DataType::UInt64, false)];
    let f32_field = |name: &str| Field::new(name, DataType::Float32, false);
    match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => fields.extend([
            Field::new("width", DataType::UInt32, false),
            Field::new("height", DataType::UInt32, false),
            Field::new("encoding", DataType::Utf8, false),
            Field::new("data", DataType::Binary, false),
        ]),
        Stream::ForceTorque => fields.extend(["fx", "fy", "fz", "tx", "ty", "tz"].map(f32_field)),
        Stream::Gripper => fields.extend(["width_m", "force_n", "command_force_n"].map(f32_field)),
        Stream::Joints => fields.extend([
            Field::new("position", joint_list_type(), false),
            Field::new("velocity", joint_list_type(), false),
        ]),
        Stream::Events => fields.extend([
            Field::new("episode", DataType::UInt64, false),
            Field::new("object", DataType::Utf8, false),
            Field::new("force_level_n", DataType::Float32, false),
            Field::new("pose", DataType::UInt8, false),
            Field::new("kind", DataType::Utf8, false),
            Field::new("phase", DataType::Utf8, true),
            Field::new("outcome", DataType::Utf8, true),
            Field::new("unstable", DataType::Boolean, true),
            Field::new("slip_onset_ns", DataType::Int64, true),
            Field::new("oracle_p_unstable", DataType::Float32, true),
            Field::new("observable_oracle_p_unstable", DataType::Float32, true),
            Field::new("slipping", DataType::Boolean, true),
        ]),
    }
    let metadata = HashMap::from([
        (META_STREAM.to_owned(), stream.name().to_owned()),
        (META_SCHEMA_VERSION.to_owned(), SCHEMA_VERSION.to_string()),
    ]);
    Schema::new_with_metadata(fields, metadata)
}

/// The Arrow schema of `stream`'s archive files. Built once, then shared.
pub fn arrow_schema(stream: Stream) -> SchemaRef {
    static SCHEMAS: OnceLock<Vec<SchemaRef>> = OnceLock::new();
    let schemas = SCHEMAS.get_or_init(|| Stream::ALL.into_iter().map(|s| Arc::new(build_schema(s))).collect());
    // `Stream::ALL` is in tag order and tags are 1-based.
    Arc::clone(&schemas[usize::from(stream.tag() - 1)])
}

// ---------------------------------------------------------------------------
// Messages -> batch

/// Converts messages of `stream` into one batch with [`arrow_schema`]`(stream)`.
/// Fails if a message is of another stream or breaks a message invariant
/// (raw image size, object name length).
pub fn to_record_batch(stream: Stream, msgs: &[Message]) -> Result<RecordBatch, BatchError> {
    if let Some((row, m)) = msgs.iter().enumerate().find(|(_, m)| m.stream() != stream) {
        return Err(BatchError::WrongStream { expected: stream, found: m.stream(), row });
    }
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(msgs.iter().map(|m| m.header().stamp_ns))),
        Arc::new(UInt64Array::from_iter_values(msgs.iter().map(|m| m.header().seq))),
    ];
    match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => {
            let frames: Vec<&ImageFrame> = msgs.iter().filter_map(Message::as_image).collect();
            image_columns(&frames, &mut columns)?;
        }
        Stream::ForceTorque => {
            let ft: Vec<&ForceTorque> =
                msgs.iter().filter_map(|m| if let Message::ForceTorque(x) = m { Some(x) } else { None }).collect();
            for i in 0..3 {
                columns.push(Arc::new(Float32Array::from_iter_values(ft.iter().map(|m| m.force[i]))));
            }
            for i in 0..3 {
                columns.push(Arc::new(Float32Array::from_iter_values(ft.iter().map(|m| m.torque[i]))));
            }
        }
        Stream::Gripper => {
            let g: Vec<&GripperState> =
                msgs.iter().filter_map(|m| if let Message::Gripper(x) = m { Some(x) } else { None }).collect();
            columns.push(Arc::new(Float32Array::from_iter_values(g.iter().map(|m| m.width_m))));
            columns.push(Arc::new(Float32Array::from_iter_values(g.iter().map(|m| m.force_n))));
            columns.push(Arc::new(Float32Array::from_iter_values(g.iter().map(|m| m.command_force_n))));
        }
        Stream::Joints => {
            let j: Vec<&JointState> =
                msgs.iter().filter_map(|m| if let Message::Joints(x) = m { Some(x) } else { None }).collect();
            columns.push(joint_list(j.iter().flat_map(|m| m.position))?);
            columns.push(joint_list(j.iter().flat_map(|m| m.velocity))?);
        }
        Stream::Events => {
            let e: Vec<&EpisodeEvent> =
                msgs.iter().filter_map(|m| if let Message::Event(x) = m { Some(x) } else { None }).collect();
            event_columns(&e, &mut columns)?;
        }
    }
    // Explicit row count: a batch may have zero rows.
    let options = RecordBatchOptions::new().with_row_count(Some(msgs.len()));
    Ok(RecordBatch::try_new_with_options(arrow_schema(stream), columns, &options)?)
}

fn image_columns(frames: &[&ImageFrame], columns: &mut Vec<ArrayRef>) -> Result<(), BatchError> {
    for (row, f) in frames.iter().enumerate() {
        check_image_row(f, row)?;
    }
    // i32 offsets: the builder would panic past this, so refuse first.
    let max = i32::MAX as usize;
    let bytes = frames.iter().try_fold(0usize, |acc, f| acc.checked_add(f.data.len())).unwrap_or(usize::MAX);
    if bytes > max {
        return Err(BatchError::DataTooLarge { bytes, max });
    }
    columns.push(Arc::new(UInt32Array::from_iter_values(frames.iter().map(|f| f.width))));
    columns.push(Arc::new(UInt32Array::from_iter_values(frames.iter().map(|f| f.height))));
    columns.push(Arc::new(StringArray::from_iter_values(frames.iter().map(|f| f.encoding.name()))));
    columns.push(Arc::new(BinaryArray::from_iter_values(frames.iter().map(|f| f.data.as_slice()))));
    Ok(())
}

fn check_image_row(f: &ImageFrame, row: usize) -> Result<(), BatchError> {
    match f.expected_len() {
        Some(expected) if expected != f.data.len() => Err(BatchError::InvalidValue {
            column: "data".into(),
            row,
            detail: format!(
                "{} image {}x{} needs {expected} bytes, has {}",
                f.encoding.name(),
                f.width,
                f.height,
                f.data.len()
            ),
        }),
        None if f.encoding.bytes_per_pixel().is_some() => Err(BatchError::InvalidValue {
            column: "data".into(),
            row,
            detail: format!("{}x{} overflows the address space", f.width, f.height),
        }),
        _ => Ok(()),
    }
}

fn joint_list(values: impl Iterator<Item = f32>) -> Result<ArrayRef, BatchError> {
    let values = Arc::new(Float32Array::from_iter_values(values));
    Ok(Arc::new(FixedSizeListArray::try_new(joint_item(), JOINTS as i32, values, None)?))
}

fn event_columns(events: &[&EpisodeEvent], columns: &mut Vec<ArrayRef>) -> Result<(), BatchError> {
    for (row, e) in events.iter().enumerate() {
        check_object(&e.object, row)?;
    }
    columns.push(Arc::new(UInt64Array::from_iter_values(events.iter().map(|e| e.episode))));
    columns.push(Arc::new(StringArray::from_iter_values(events.iter().map(|e| e.object.as_str()))));
    columns.push(Arc::new(Float32Array::from_iter_values(events.iter().map(|e| e.force_level_n))));
    columns.push(Arc::new(UInt8Array::from_iter_values(events.iter().map(|e| e.pose))));
    columns.push(Arc::new(StringArray::from_iter_values(events.iter().map(|e| kind_name(&e.kind)))));
    let phase = |k: &EventKind| match *k {
        EventKind::PhaseStart { phase } | EventKind::PhaseOutcome { phase, .. } => Some(phase.name()),
        EventKind::GroundTruth { .. } | EventKind::SlipState { .. } => None,
    };
    columns.push(Arc::new(events.iter().map(|e| phase(&e.kind)).collect::<StringArray>()));
    let outcome = |k: &EventKind| match *k {
        EventKind::PhaseOutcome { outcome, .. } => Some(outcome.name()),
        _ => None,
    };
    columns.push(Arc::new(events.iter().map(|e| outcome(&e.kind)).collect::<StringArray>()));
    let gt = |e: &&EpisodeEvent| match e.kind {
        EventKind::GroundTruth { unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable } => {
            (unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable)
        }
        _ => (None, None, None, None),
    };
    columns.push(Arc::new(events.iter().map(|e| gt(e).0).collect::<BooleanArray>()));
    columns.push(Arc::new(events.iter().map(|e| gt(e).1).collect::<Int64Array>()));
    columns.push(Arc::new(events.iter().map(|e| gt(e).2).collect::<Float32Array>()));
    columns.push(Arc::new(events.iter().map(|e| gt(e).3).collect::<Float32Array>()));
    let slipping = |e: &&EpisodeEvent| match e.kind {
        EventKind::SlipState { slipping } => Some(slipping),
        _ => None,
    };
    columns.push(Arc::new(events.iter().map(slipping).collect::<BooleanArray>()));
    Ok(())
}

fn kind_name(k: &EventKind) -> &'static str {
    match k {
        EventKind::PhaseStart { .. } => KIND_PHASE_START,
        EventKind::PhaseOutcome { .. } => KIND_PHASE_OUTCOME,
        EventKind::GroundTruth { .. } => KIND_GROUND_TRUTH,
        EventKind::SlipState { .. } => KIND_SLIP_STATE,
    }
}

fn check_object(object: &str, row: usize) -> Result<(), BatchError> {
    if object.len() > MAX_NAME_LEN {
        return Err(BatchError::InvalidValue {
            column: "object".into(),
            row,
            detail: format!("{} bytes, more than {MAX_NAME_LEN}", object.len()),
        });
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Batch -> messages

/// Converts a batch of `stream` back into messages, one per row.
///
/// Checks every column of the stream's schema by name and Arrow type (extra
/// columns are ignored; the item field of a joint list may have any name),
/// rejects nulls in non-null columns and list items, unknown enum names, raw
/// images whose data length does not match their size, and event values in
/// columns their kind does not use.
pub fn from_record_batch(stream: Stream, batch: &RecordBatch) -> Result<Vec<Message>, BatchError> {
    check_metadata(stream, batch)?;
    let cols = Columns { batch };
    let stamp = cols.get::<Int64Array>("stamp_ns", &DataType::Int64)?;
    let seq = cols.get::<UInt64Array>("seq", &DataType::UInt64)?;
    let header = |i: usize| Header { stamp_ns: stamp.value(i), seq: seq.value(i) };
    let n = batch.num_rows();
    match stream {
        Stream::Tactile | Stream::Rgb | Stream::SideCam | Stream::TopCam => {
            let width = cols.get::<UInt32Array>("width", &DataType::UInt32)?;
            let height = cols.get::<UInt32Array>("height", &DataType::UInt32)?;
            let encoding = cols.get::<StringArray>("encoding", &DataType::Utf8)?;
            let data = cols.get::<BinaryArray>("data", &DataType::Binary)?;
            (0..n)
                .map(|i| {
                    let enc = encoding.value(i);
                    let encoding = ImageEncoding::from_name(enc).ok_or_else(|| invalid("encoding", i, enc))?;
                    let frame = ImageFrame {
                        header: header(i),
                        width: width.value(i),
                        height: height.value(i),
                        encoding,
                        data: data.value(i).to_vec(),
                    };
                    check_image_row(&frame, i)?;
                    Ok(match stream {
                        Stream::Tactile => Message::Tactile(frame),
                        Stream::Rgb => Message::Rgb(frame),
                        Stream::SideCam => Message::SideCam(frame),
                        _ => Message::TopCam(frame),
                    })
                })
                .collect()
        }
        Stream::ForceTorque => {
            let c = ["fx", "fy", "fz", "tx", "ty", "tz"].map(|name| cols.get::<Float32Array>(name, &DataType::Float32));
            let [fx, fy, fz, tx, ty, tz] = c;
            let [fx, fy, fz, tx, ty, tz] = [fx?, fy?, fz?, tx?, ty?, tz?];
            Ok((0..n)
                .map(|i| {
                    Message::ForceTorque(ForceTorque {
                        header: header(i),
                        force: [fx.value(i), fy.value(i), fz.value(i)],
                        torque: [tx.value(i), ty.value(i), tz.value(i)],
                    })
                })
                .collect())
        }
        Stream::Gripper => {
            let w = cols.get::<Float32Array>("width_m", &DataType::Float32)?;
            let f = cols.get::<Float32Array>("force_n", &DataType::Float32)?;
            let c = cols.get::<Float32Array>("command_force_n", &DataType::Float32)?;
            Ok((0..n)
                .map(|i| {
                    Message::Gripper(GripperState {
                        header: header(i),
                        width_m: w.value(i),
                        force_n: f.value(i),
                        command_force_n: c.value(i),
                    })
                })
                .collect())
        }
        Stream::Joints => {
            let pos = cols.joint_values("position")?;
            let vel = cols.joint_values("velocity")?;
            let row =
                |v: &Float32Array, i: usize| -> [f32; JOINTS] { std::array::from_fn(|j| v.value(i * JOINTS + j)) };
            Ok((0..n)
                .map(|i| {
                    Message::Joints(JointState { header: header(i), position: row(pos, i), velocity: row(vel, i) })
                })
                .collect())
        }
        Stream::Events => events_from(&cols, n, header),
    }
}

fn invalid(column: &str, row: usize, found: &str) -> BatchError {
    BatchError::InvalidValue { column: column.into(), row, detail: format!("unknown value {found:?}") }
}

fn check_metadata(stream: Stream, batch: &RecordBatch) -> Result<(), BatchError> {
    let meta = batch.schema_ref().metadata();
    if let Some(found) = meta.get(META_STREAM) {
        match Stream::from_name(found) {
            Some(s) if s == stream => {}
            Some(s) => return Err(BatchError::WrongStream { expected: stream, found: s, row: 0 }),
            None => return Err(BatchError::Metadata { key: META_STREAM, found: found.clone() }),
        }
    }
    if let Some(found) = meta.get(META_SCHEMA_VERSION) {
        if found.parse::<u16>() != Ok(SCHEMA_VERSION) {
            return Err(BatchError::Metadata { key: META_SCHEMA_VERSION, found: found.clone() });
        }
    }
    Ok(())
}

/// Typed, checked access to a batch's columns.
struct Columns<'a> {
    batch: &'a RecordBatch,
}

impl<'a> Columns<'a> {
    fn column(&self, name: &str) -> Result<&'a ArrayRef, BatchError> {
        self.batch.column_by_name(name).ok_or_else(|| BatchError::MissingColumn(name.into()))
    }

    /// A column of exactly type `expected`, downcast to `A`.
    fn typed<A: Array + 'static>(&self, name: &str, expected: &DataType) -> Result<&'a A, BatchError> {
        let col = self.column(name)?;
        let wrong = || BatchError::ColumnType {
            column: name.into(),
            expected: expected.clone(),
            found: col.data_type().clone(),
        };
        if col.data_type() != expected {
            return Err(wrong());
        }
        col.as_any().downcast_ref::<A>().ok_or_else(wrong)
    }

    /// A column of exactly type `expected` that older writers may leave out.
    fn optional<A: Array + 'static>(&self, name: &str, expected: &DataType) -> Result<Option<&'a A>, BatchError> {
        match self.batch.column_by_name(name) {
            None => Ok(None),
            Some(_) => self.typed(name, expected).map(Some),
        }
    }

    /// A non-null column.
    fn get<A: Array + 'static>(&self, name: &str, expected: &DataType) -> Result<&'a A, BatchError> {
        let col = self.typed::<A>(name, expected)?;
        no_nulls(name, col, 1)?;
        Ok(col)
    }

    /// The flat float values of a non-null fixed_size_list<float32>[6]
    /// column, row `i` at `i * JOINTS ..`. Any item field name or
    /// nullability is accepted (writers differ), but no item may be null.
    fn joint_values(&self, name: &str) -> Result<&'a Float32Array, BatchError> {
        let col = self.column(name)?;
        let wrong = || BatchError::ColumnType {
            column: name.into(),
            expected: joint_list_type(),
            found: col.data_type().clone(),
        };
        match col.data_type() {
            DataType::FixedSizeList(item, size) if *size == JOINTS as i32 && item.data_type() == &DataType::Float32 => {
            }
            _ => return Err(wrong()),
        }
        let list = col.as_any().downcast_ref::<FixedSizeListArray>().ok_or_else(wrong)?;
        no_nulls(name, list, 1)?;
        let values = list.values().as_any().downcast_ref::<Float32Array>().ok_or_else(wrong)?;
        // The list is sliced with its values (arrow-rs), so row i starts at i * JOINTS.
        no_nulls(name, values, JOINTS)?;
        Ok(values)
    }
}

/// Fails with the first null of `col`; `per_row` values make one row.
fn no_nulls(name: &str, col: &dyn Array, per_row: usize) -> Result<(), BatchError> {
    match col.logical_nulls() {
        Some(nulls) if nulls.null_count() > 0 => {
            let i = (0..nulls.len()).find(|&i| nulls.is_null(i)).unwrap_or(0);
            Err(BatchError::UnexpectedNull { column: name.into(), row: i / per_row })
        }
        _ => Ok(()),
    }
}

fn events_from(cols: &Columns<'_>, n: usize, header: impl Fn(usize) -> Header) -> Result<Vec<Message>, BatchError> {
    let episode = cols.get::<UInt64Array>("episode", &DataType::UInt64)?;
    let object = cols.get::<StringArray>("object", &DataType::Utf8)?;
    let force = cols.get::<Float32Array>("force_level_n", &DataType::Float32)?;
    let pose = cols.get::<UInt8Array>("pose", &DataType::UInt8)?;
    let kind = cols.get::<StringArray>("kind", &DataType::Utf8)?;
    let phase = cols.typed::<StringArray>("phase", &DataType::Utf8)?;
    let outcome = cols.typed::<StringArray>("outcome", &DataType::Utf8)?;
    let unstable = cols.typed::<BooleanArray>("unstable", &DataType::Boolean)?;
    let slip = cols.typed::<Int64Array>("slip_onset_ns", &DataType::Int64)?;
    let oracle = cols.typed::<Float32Array>("oracle_p_unstable", &DataType::Float32)?;
    let none = Float32Array::new_null(n);
    let observable = cols.optional::<Float32Array>("observable_oracle_p_unstable", &DataType::Float32)?.unwrap_or(&none);
    let no_state = BooleanArray::new_null(n);
    let slipping = cols.optional::<BooleanArray>("slipping", &DataType::Boolean)?.unwrap_or(&no_state);

    let phase_at = |i: usize| -> Result<Phase, BatchError> {
        let s = required(phase, "phase", i)?;
        Phase::from_name(s).ok_or_else(|| invalid("phase", i, s))
    };
    // A value in a column the row's kind does not use would be lost on the
    // way back; refuse it rather than drop it silently.
    let unused = |col: &dyn Array, name: &str, i: usize, k: &str| -> Result<(), BatchError> {
        if col.is_valid(i) {
            return Err(BatchError::InvalidValue {
                column: name.into(),
                row: i,
                detail: format!("set on a {k} event, which does not use it"),
            });
        }
        Ok(())
    };

    (0..n)
        .map(|i| {
            let k = kind.value(i);
            let kind = match k {
                KIND_PHASE_START => {
                    for (col, name) in [
                        (outcome as &dyn Array, "outcome"),
                        (unstable, "unstable"),
                        (slip, "slip_onset_ns"),
                        (oracle, "oracle_p_unstable"),
                        (observable, "observable_oracle_p_unstable"),
                        (slipping, "slipping"),
                    ] {
                        unused(col, name, i, k)?;
                    }
                    EventKind::PhaseStart { phase: phase_at(i)? }
                }
                KIND_PHASE_OUTCOME => {
                    for (col, name) in [
                        (unstable as &dyn Array, "unstable"),
                        (slip, "slip_onset_ns"),
                        (oracle, "oracle_p_unstable"),
                        (observable, "observable_oracle_p_unstable"),
                        (slipping, "slipping"),
                    ] {
                        unused(col, name, i, k)?;
                    }
                    let s = required(outcome, "outcome", i)?;
                    let o = Outcome::from_name(s).ok_or_else(|| invalid("outcome", i, s))?;
                    EventKind::PhaseOutcome { phase: phase_at(i)?, outcome: o }
                }
                KIND_GROUND_TRUTH => {
                    unused(phase, "phase", i, k)?;
                    unused(outcome, "outcome", i, k)?;
                    unused(slipping, "slipping", i, k)?;
                    EventKind::GroundTruth {
                        unstable: unstable.is_valid(i).then(|| unstable.value(i)),
                        slip_onset_ns: slip.is_valid(i).then(|| slip.value(i)),
                        oracle_p_unstable: oracle.is_valid(i).then(|| oracle.value(i)),
                        observable_oracle_p_unstable: observable.is_valid(i).then(|| observable.value(i)),
                    }
                }
                KIND_SLIP_STATE => {
                    for (col, name) in [
                        (phase as &dyn Array, "phase"),
                        (outcome, "outcome"),
                        (unstable, "unstable"),
                        (slip, "slip_onset_ns"),
                        (oracle, "oracle_p_unstable"),
                        (observable, "observable_oracle_p_unstable"),
                    ] {
                        unused(col, name, i, k)?;
                    }
                    if slipping.is_null(i) {
                        return Err(BatchError::UnexpectedNull { column: "slipping".into(), row: i });
                    }
                    EventKind::SlipState { slipping: slipping.value(i) }
                }
                other => return Err(invalid("kind", i, other)),
            };
            let object = object.value(i);
            check_object(object, i)?;
            Ok(Message::Event(EpisodeEvent {
                header: header(i),
                episode: episode.value(i),
                object: object.to_owned(),
                force_level_n: force.value(i),
                pose: pose.value(i),
                kind,
            }))
        })
        .collect()
}

/// The value of a nullable string column at a row whose kind requires it.
fn required<'b>(col: &'b StringArray, name: &str, i: usize) -> Result<&'b str, BatchError> {
    if col.is_null(i) {
        return Err(BatchError::UnexpectedNull { column: name.into(), row: i });
    }
    Ok(col.value(i))
}
