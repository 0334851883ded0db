//! Arrow schemas and message <-> RecordBatch conversion.

mod common;

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, StringArray, UInt32Array,
    UInt64Array,
};
use arrow::buffer::NullBuffer;
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use common::*;
use proptest::prelude::*;
use temu_schemas::batches::{self, BatchError, META_SCHEMA_VERSION, META_STREAM};
use temu_schemas::*;

fn column_names(stream: Stream) -> Vec<String> {
    batches::arrow_schema(stream).fields().iter().map(|f| f.name().clone()).collect()
}

/// `batch` with column `name` replaced by `array` (its field made nullable
/// so that Arrow accepts the nulls we inject).
fn replace(batch: &RecordBatch, name: &str, array: ArrayRef) -> RecordBatch {
    let schema = batch.schema();
    let i = schema.index_of(name).unwrap();
    let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields[i] = Field::new(name, array.data_type().clone(), true);
    let mut cols = batch.columns().to_vec();
    cols[i] = array;
    RecordBatch::try_new(Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone())), cols).unwrap()
}

fn without(batch: &RecordBatch, name: &str) -> RecordBatch {
    let i = batch.schema().index_of(name).unwrap();
    let mut b = batch.clone();
    b.remove_column(i);
    b
}

fn with_metadata(batch: &RecordBatch, metadata: HashMap<String, String>) -> RecordBatch {
    let schema = batch.schema().as_ref().clone().with_metadata(metadata);
    RecordBatch::try_new(Arc::new(schema), batch.columns().to_vec()).unwrap()
}

fn sample_batch(stream: Stream) -> RecordBatch {
    batches::to_record_batch(stream, &samples(stream)).unwrap()
}

fn back(stream: Stream, batch: &RecordBatch) -> Result<Vec<Message>, BatchError> {
    batches::from_record_batch(stream, batch)
}

// ---------------------------------------------------------------------------
// Schemas

#[test]
fn schemas_have_the_documented_columns() {
    let names = |s| column_names(s).join(" ");
    for s in Stream::IMAGES {
        assert_eq!(names(s), "stamp_ns seq width height encoding data");
    }
    assert_eq!(names(Stream::ForceTorque), "stamp_ns seq fx fy fz tx ty tz");
    assert_eq!(names(Stream::Gripper), "stamp_ns seq width_m force_n command_force_n");
    assert_eq!(names(Stream::Joints), "stamp_ns seq position velocity");
    assert_eq!(
        names(Stream::Events),
        "stamp_ns seq episode object force_level_n pose kind phase outcome unstable slip_onset_ns oracle_p_unstable \
         observable_oracle_p_unstable slipping"
    );
}

#[test]
fn schema_types_nullability_and_metadata() {
    for s in Stream::ALL {
        let schema = batches::arrow_schema(s);
        assert!(Arc::ptr_eq(&schema, &batches::arrow_schema(s)), "cached");
        assert_eq!(schema.metadata().get(META_STREAM).map(String::as_str), Some(s.name()));
        assert_eq!(schema.metadata().get(META_SCHEMA_VERSION), Some(&SCHEMA_VERSION.to_string()));
        assert_eq!(schema.field_with_name("stamp_ns").unwrap().data_type(), &DataType::Int64);
        assert_eq!(schema.field_with_name("seq").unwrap().data_type(), &DataType::UInt64);
        let nullable: Vec<&str> =
            schema.fields().iter().filter(|f| f.is_nullable()).map(|f| f.name().as_str()).collect();
        let want: &[&str] = if s == Stream::Events {
            &["phase", "outcome", "unstable", "slip_onset_ns", "oracle_p_unstable", "observable_oracle_p_unstable", "slipping"]
        } else {
            &[]
        };
        assert_eq!(nullable, want, "{s}");
    }
    let img = batches::arrow_schema(Stream::Rgb);
    let types: Vec<&DataType> = img.fields().iter().map(|f| f.data_type()).collect();
    assert_eq!(
        types,
        [&DataType::Int64, &DataType::UInt64, &DataType::UInt32, &DataType::UInt32, &DataType::Utf8, &DataType::Binary]
    );
    let joints = batches::arrow_schema(Stream::Joints);
    match joints.field_with_name("position").unwrap().data_type() {
        DataType::FixedSizeList(item, 6) => {
            assert_eq!(item.data_type(), &DataType::Float32);
            assert!(!item.is_nullable());
        }
        t => panic!("{t}"),
    }
    let ev = batches::arrow_schema(Stream::Events);
    for (name, t) in [
        ("episode", DataType::UInt64),
        ("object", DataType::Utf8),
        ("force_level_n", DataType::Float32),
        ("pose", DataType::UInt8),
        ("kind", DataType::Utf8),
        ("phase", DataType::Utf8),
        ("outcome", DataType::Utf8),
        ("unstable", DataType::Boolean),
        ("slip_onset_ns", DataType::Int64),
        ("oracle_p_unstable", DataType::Float32),
        ("observable_oracle_p_unstable", DataType::Float32),
    ] {
        assert_eq!(ev.field_with_name(name).unwrap().data_type(), &t, "{name}");
    }
}

// ---------------------------------------------------------------------------
// Round trips

#[test]
fn samples_of_every_stream_round_trip() {
    for s in Stream::ALL {
        let msgs = samples(s);
        let batch = batches::to_record_batch(s, &msgs).unwrap();
        assert_eq!(batch.num_rows(), msgs.len());
        assert_eq!(batch.schema(), batches::arrow_schema(s));
        let got = back(s, &batch).unwrap();
        assert!(all_same(&msgs, &got), "{s}: {msgs:?} != {got:?}");
    }
}

#[test]
fn empty_batches_round_trip() {
    for s in Stream::ALL {
        let batch = batches::to_record_batch(s, &[]).unwrap();
        assert_eq!(batch.num_rows(), 0);
        assert_eq!(batch.num_columns(), column_names(s).len());
        assert!(back(s, &batch).unwrap().is_empty());
    }
}

#[test]
fn sliced_batches_convert_their_rows_only() {
    for s in Stream::ALL {
        let msgs = samples(s);
        if msgs.len() < 3 {
            continue;
        }
        let batch = batches::to_record_batch(s, &msgs).unwrap();
        let got = back(s, &batch.slice(1, 2)).unwrap();
        assert!(all_same(&msgs[1..3], &got), "{s}");
    }
}

#[test]
fn event_columns_are_as_documented() {
    let batch = sample_batch(Stream::Events);
    let col = |n: &str| batch.column_by_name(n).unwrap().clone();
    let kind = col("kind");
    let kind = kind.as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!(kind.value(0), "phase_start");
    assert_eq!(kind.value(1), "phase_outcome");
    assert_eq!(kind.value(3), "ground_truth");
    let phase = col("phase");
    let phase = phase.as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!((phase.value(0), phase.value(1), phase.is_null(3)), ("grasping", "stability", true));
    let outcome = col("outcome");
    let outcome = outcome.as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!((outcome.is_null(0), outcome.value(1)), (true, "slip"));
    let unstable = col("unstable");
    let unstable = unstable.as_any().downcast_ref::<BooleanArray>().unwrap();
    assert_eq!(
        (unstable.is_null(0), unstable.value(3), unstable.is_null(4), unstable.value(5)),
        (true, true, true, false)
    );
    let oracle = col("oracle_p_unstable");
    let oracle = oracle.as_any().downcast_ref::<Float32Array>().unwrap();
    assert!(oracle.value(3).is_nan() && oracle.is_null(4) && oracle.value(5) == 0.25);
    let observable = col("observable_oracle_p_unstable");
    let observable = observable.as_any().downcast_ref::<Float32Array>().unwrap();
    assert!(observable.value(3) == 0.5 && observable.is_null(4) && observable.is_null(5));
    let slip = col("slip_onset_ns");
    let slip = slip.as_any().downcast_ref::<Int64Array>().unwrap();
    assert_eq!((slip.value(3), slip.is_null(5)), (-5, true));
}

#[test]
fn image_columns_are_as_documented() {
    let batch = sample_batch(Stream::Tactile);
    let enc = batch.column_by_name("encoding").unwrap();
    let enc = enc.as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!([enc.value(0), enc.value(1), enc.value(2)], ["rgb8", "mono8", "jpeg"]);
    let data = batch.column_by_name("data").unwrap();
    assert_eq!(data.as_any().downcast_ref::<BinaryArray>().unwrap().value(0), &[1, 2, 3, 4, 5, 6]);
}

#[test]
fn extra_columns_and_missing_metadata_are_accepted() {
    for s in Stream::ALL {
        let batch = sample_batch(s);
        // A hive-partitioned reader adds the robot as a column.
        let robot: ArrayRef = Arc::new(StringArray::from(vec!["r1"; batch.num_rows()]));
        let mut fields: Vec<Field> = batch.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
        fields.insert(0, Field::new("robot", DataType::Utf8, false));
        let mut cols = batch.columns().to_vec();
        cols.insert(0, robot);
        let wide = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap();
        assert!(all_same(&samples(s), &back(s, &wide).unwrap()), "{s}");
        let bare = with_metadata(&batch, HashMap::new());
        assert!(all_same(&samples(s), &back(s, &bare).unwrap()), "{s}");
    }
}

#[test]
fn joint_lists_with_another_item_name_are_accepted() {
    let batch = sample_batch(Stream::Joints);
    let mut b = batch.clone();
    for name in ["position", "velocity"] {
        let col = b.column_by_name(name).unwrap().clone();
        let list = col.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
        let item = Arc::new(Field::new("element", DataType::Float32, true));
        let renamed = FixedSizeListArray::try_new(item, 6, list.values().clone(), None).unwrap();
        b = replace(&b, name, Arc::new(renamed));
    }
    assert!(all_same(&samples(Stream::Joints), &back(Stream::Joints, &b).unwrap()));
}

// ---------------------------------------------------------------------------
// Rejections

#[test]
fn messages_of_another_stream_are_rejected() {
    let mut msgs = samples(Stream::Gripper);
    msgs.insert(1, samples(Stream::ForceTorque)[0].clone());
    assert!(matches!(
        batches::to_record_batch(Stream::Gripper, &msgs),
        Err(BatchError::WrongStream { expected: Stream::Gripper, found: Stream::ForceTorque, row: 1 })
    ));
    // Image streams share a frame type but not a stream.
    assert!(matches!(
        batches::to_record_batch(Stream::Rgb, &samples(Stream::Tactile)),
        Err(BatchError::WrongStream { expected: Stream::Rgb, found: Stream::Tactile, row: 0 })
    ));
}

#[test]
fn batches_of_another_stream_are_rejected() {
    // Same columns, other stream: caught by the metadata.
    let tactile = sample_batch(Stream::Tactile);
    assert!(matches!(
        back(Stream::Rgb, &tactile),
        Err(BatchError::WrongStream { expected: Stream::Rgb, found: Stream::Tactile, .. })
    ));
    // Without metadata, image streams are interchangeable (same columns);
    // other streams are caught by their columns.
    let bare = with_metadata(&sample_batch(Stream::Gripper), HashMap::new());
    assert!(matches!(back(Stream::ForceTorque, &bare), Err(BatchError::MissingColumn(c)) if c == "fx"));
}

#[test]
fn bad_metadata_is_rejected() {
    let batch = sample_batch(Stream::Gripper);
    let meta = |k: &str, v: &str| HashMap::from([(k.to_owned(), v.to_owned())]);
    assert!(matches!(
        back(Stream::Gripper, &with_metadata(&batch, meta(META_SCHEMA_VERSION, "2"))),
        Err(BatchError::Metadata { key: META_SCHEMA_VERSION, found }) if found == "2"
    ));
    assert!(matches!(
        back(Stream::Gripper, &with_metadata(&batch, meta(META_STREAM, "lidar"))),
        Err(BatchError::Metadata { key: META_STREAM, found }) if found == "lidar"
    ));
}

#[test]
fn missing_columns_are_rejected() {
    for s in Stream::ALL {
        let batch = sample_batch(s);
        for name in column_names(s) {
            if name == "observable_oracle_p_unstable" || name == "slipping" {
                continue; // optional: see the next test and slip_state_events_use_only_their_column
            }
            match back(s, &without(&batch, &name)) {
                Err(BatchError::MissingColumn(c)) => assert_eq!(c, name),
                r => panic!("{s} without {name}: {r:?}"),
            }
        }
    }
}

#[test]
fn events_written_before_the_observable_oracle_still_read() {
    // Archives written before the column existed: every row reads with the
    // observable oracle unknown and everything else unchanged.
    let batch = sample_batch(Stream::Events);
    let old = back(Stream::Events, &without(&batch, "observable_oracle_p_unstable")).unwrap();
    let new = back(Stream::Events, &batch).unwrap();
    assert_eq!(old.len(), new.len());
    let mut saw_one = false;
    for (o, n) in old.iter().zip(&new) {
        match (o, n) {
            (Message::Event(o), Message::Event(n)) => match (&o.kind, &n.kind) {
                (
                    EventKind::GroundTruth { observable_oracle_p_unstable: None, oracle_p_unstable: a, .. },
                    EventKind::GroundTruth { observable_oracle_p_unstable: v, oracle_p_unstable: b, .. },
                ) => {
                    saw_one |= v.is_some();
                    assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits));
                }
                (EventKind::GroundTruth { .. }, _) => panic!("{o:?}"),
                (a, b) => assert_eq!(a, b),
            },
            _ => unreachable!(),
        }
    }
    assert!(saw_one, "the sample has an observable oracle to lose");
}

#[test]
fn slip_state_events_use_only_their_column() {
    let ev = |t: i64, kind: EventKind| {
        Message::Event(EpisodeEvent {
            header: Header { stamp_ns: t, seq: t as u64 },
            episode: 3,
            object: "mug".into(),
            force_level_n: 15.0,
            pose: 2,
            kind,
        })
    };
    let msgs = vec![
        ev(0, EventKind::SlipState { slipping: false }),
        ev(1, EventKind::PhaseStart { phase: Phase::Stability }),
        ev(2, EventKind::SlipState { slipping: true }),
    ];
    let batch = batches::to_record_batch(Stream::Events, &msgs).unwrap();
    let kinds = batch.column_by_name("kind").unwrap().as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!(kinds.value(2), "slip_state");
    assert_eq!(back(Stream::Events, &batch).unwrap(), msgs);
    // Null on a slip_state row, set on another kind's row, another kind's column set on a slip_state row.
    let slipping = |v: Vec<Option<bool>>| Arc::new(BooleanArray::from(v)) as ArrayRef;
    assert!(matches!(
        back(Stream::Events, &replace(&batch, "slipping", slipping(vec![Some(false), None, None]))),
        Err(BatchError::UnexpectedNull { column, row: 2 }) if column == "slipping"
    ));
    assert!(matches!(
        back(Stream::Events, &replace(&batch, "slipping", slipping(vec![Some(false), Some(true), Some(true)]))),
        Err(BatchError::InvalidValue { column, row: 1, .. }) if column == "slipping"
    ));
    let unstable = Arc::new(BooleanArray::from(vec![Some(true), None, None]));
    assert!(matches!(
        back(Stream::Events, &replace(&batch, "unstable", unstable)),
        Err(BatchError::InvalidValue { column, row: 0, .. }) if column == "unstable"
    ));
    // Archives written before the column read as before; a slip_state row cannot be read without it.
    let old = sample_batch(Stream::Events);
    let bytes = |m: Vec<Message>| m.iter().map(temu_schemas::wire::encode).collect::<Vec<_>>(); // NaN oracles: compare bits
    assert_eq!(bytes(back(Stream::Events, &without(&old, "slipping")).unwrap()), bytes(back(Stream::Events, &old).unwrap()));
    assert!(matches!(
        back(Stream::Events, &without(&batch, "slipping")),
        Err(BatchError::UnexpectedNull { column, row: 0 }) if column == "slipping"
    ));
}

#[test]
fn wrong_column_types_are_rejected() {
    let ft = sample_batch(Stream::ForceTorque);
    let n = ft.num_rows();
    let cases: Vec<(Stream, &str, ArrayRef)> = vec![
        (Stream::ForceTorque, "seq", Arc::new(Int64Array::from(vec![0; n]))),
        (Stream::ForceTorque, "stamp_ns", Arc::new(UInt64Array::from(vec![0; n]))),
        (Stream::ForceTorque, "fx", Arc::new(arrow::array::Float64Array::from(vec![0.0; n]))),
        (Stream::Rgb, "width", Arc::new(UInt64Array::from(vec![0; 5]))),
        (Stream::Rgb, "encoding", Arc::new(arrow::array::LargeStringArray::from(vec!["rgb8"; 5]))),
        (Stream::Rgb, "data", Arc::new(StringArray::from(vec!["x"; 5]))),
        (Stream::Events, "unstable", Arc::new(StringArray::from(vec![None::<&str>; 7]))),
        (Stream::Events, "pose", Arc::new(UInt32Array::from(vec![0; 7]))),
    ];
    for (s, name, array) in cases {
        let found = array.data_type().clone();
        let batch = replace(&sample_batch(s), name, array);
        match back(s, &batch) {
            Err(BatchError::ColumnType { column, found: f, .. }) => {
                assert_eq!((column.as_str(), f), (name, found));
            }
            r => panic!("{s}.{name}: {r:?}"),
        }
    }
    // A joint list of the wrong size or item type.
    let wrong_size = FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        3,
        Arc::new(Float32Array::from(vec![0.0; 9])),
        None,
    )
    .unwrap();
    let batch = replace(&sample_batch(Stream::Joints), "velocity", Arc::new(wrong_size));
    assert!(matches!(back(Stream::Joints, &batch), Err(BatchError::ColumnType { column, .. }) if column == "velocity"));
    let wrong_item = FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float64, false)),
        6,
        Arc::new(arrow::array::Float64Array::from(vec![0.0; 18])),
        None,
    )
    .unwrap();
    let batch = replace(&sample_batch(Stream::Joints), "position", Arc::new(wrong_item));
    assert!(matches!(back(Stream::Joints, &batch), Err(BatchError::ColumnType { column, .. }) if column == "position"));
}

#[test]
fn nulls_in_non_null_columns_are_rejected() {
    let null_at = |s: Stream, name: &str, row: usize| {
        let batch = sample_batch(s);
        let col = batch.column_by_name(name).unwrap();
        let mask: Vec<bool> = (0..col.len()).map(|i| i != row).collect();
        let data = col.to_data().into_builder().nulls(Some(NullBuffer::from(mask))).build().unwrap();
        let batch = replace(&batch, name, arrow::array::make_array(data));
        back(s, &batch)
    };
    for s in Stream::ALL {
        for name in column_names(s) {
            let schema = batches::arrow_schema(s);
            if schema.field_with_name(&name).unwrap().is_nullable() {
                continue;
            }
            match null_at(s, &name, 1) {
                Err(BatchError::UnexpectedNull { column, row }) => {
                    assert_eq!((column.as_str(), row), (name.as_str(), 1))
                }
                r => panic!("{s}.{name}: {r:?}"),
            }
        }
    }
    // A null item inside a joint list: reported at its row.
    let batch = sample_batch(Stream::Joints);
    let mut values: Vec<Option<f32>> = vec![Some(1.0); 18];
    values[14] = None; // row 2, joint 2
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    let list = FixedSizeListArray::try_new(item, 6, Arc::new(Float32Array::from(values)), None).unwrap();
    let batch = replace(&batch, "position", Arc::new(list));
    assert!(matches!(
        back(Stream::Joints, &batch),
        Err(BatchError::UnexpectedNull { column, row: 2 }) if column == "position"
    ));
}

#[test]
fn event_kind_requires_and_forbids_the_right_columns() {
    let batch = sample_batch(Stream::Events); // rows: start, outcome, start, gt, gt, gt, outcome
    let n = batch.num_rows();
    let set_str = |name: &str, row: usize, v: Option<&str>| {
        let col = batch.column_by_name(name).unwrap();
        let col = col.as_any().downcast_ref::<StringArray>().unwrap();
        let vals: Vec<Option<&str>> =
            (0..n).map(|i| if i == row { v } else { col.is_valid(i).then(|| col.value(i)) }).collect();
        replace(&batch, name, Arc::new(StringArray::from(vals)))
    };
    let invalid = |r: Result<Vec<Message>, BatchError>, col: &str, at: usize| match r {
        Err(BatchError::InvalidValue { column, row, .. }) => assert_eq!((column.as_str(), row), (col, at)),
        r => panic!("{col}@{at}: {r:?}"),
    };
    let null = |r: Result<Vec<Message>, BatchError>, col: &str, at: usize| match r {
        Err(BatchError::UnexpectedNull { column, row }) => assert_eq!((column.as_str(), row), (col, at)),
        r => panic!("{col}@{at}: {r:?}"),
    };
    // Unknown enum names.
    invalid(back(Stream::Events, &set_str("kind", 2, Some("phase_end"))), "kind", 2);
    invalid(back(Stream::Events, &set_str("phase", 0, Some("Grasping"))), "phase", 0);
    invalid(back(Stream::Events, &set_str("outcome", 1, Some("fail"))), "outcome", 1);
    // Required by the kind but null.
    null(back(Stream::Events, &set_str("phase", 0, None)), "phase", 0);
    null(back(Stream::Events, &set_str("phase", 1, None)), "phase", 1);
    null(back(Stream::Events, &set_str("outcome", 1, None)), "outcome", 1);
    // Set but unused by the kind.
    invalid(back(Stream::Events, &set_str("outcome", 0, Some("pass"))), "outcome", 0);
    invalid(back(Stream::Events, &set_str("phase", 3, Some("pose"))), "phase", 3);
    invalid(back(Stream::Events, &set_str("outcome", 4, Some("pass"))), "outcome", 4);
    let unstable = Arc::new(BooleanArray::from(vec![Some(true); n]));
    invalid(back(Stream::Events, &replace(&batch, "unstable", unstable)), "unstable", 0);
    let slip = Arc::new(Int64Array::from(vec![None, Some(1), None, None, None, None, None]));
    invalid(back(Stream::Events, &replace(&batch, "slip_onset_ns", slip)), "slip_onset_ns", 1);
    let oracle = Arc::new(Float32Array::from(vec![None, None, None, None, None, None, Some(0.5)]));
    invalid(back(Stream::Events, &replace(&batch, "oracle_p_unstable", oracle.clone())), "oracle_p_unstable", 6);
    invalid(
        back(Stream::Events, &replace(&batch, "observable_oracle_p_unstable", oracle)),
        "observable_oracle_p_unstable",
        6,
    );
    // Over-long object names.
    let long = "o".repeat(MAX_NAME_LEN + 1);
    invalid(back(Stream::Events, &set_str("object", 5, Some(&long))), "object", 5);
}

#[test]
fn image_values_are_checked() {
    let batch = sample_batch(Stream::SideCam); // rows: rgb8 2x1, mono8 3x2, jpeg, rgb8 0x0, jpeg
    let n = batch.num_rows();
    let enc = |row: usize, v: &str| {
        let vals: Vec<&str> =
            (0..n).map(|i| if i == row { v } else { ["rgb8", "mono8", "jpeg", "rgb8", "jpeg"][i] }).collect();
        replace(&batch, "encoding", Arc::new(StringArray::from(vals)))
    };
    match back(Stream::SideCam, &enc(2, "png")) {
        Err(BatchError::InvalidValue { column, row: 2, .. }) => assert_eq!(column, "encoding"),
        r => panic!("{r:?}"),
    }
    // rgb8 -> mono8 changes the expected size: 2x1x1 != 6 bytes.
    match back(Stream::SideCam, &enc(0, "mono8")) {
        Err(BatchError::InvalidValue { column, row: 0, detail }) => {
            assert_eq!(column, "data");
            assert!(detail.contains("needs 2 bytes, has 6"), "{detail}");
        }
        r => panic!("{r:?}"),
    }
    // Row 3 becomes a 1x1 rgb8 frame with no data.
    let widths = Arc::new(UInt32Array::from(vec![2, 3, 1, 1, 1]));
    let heights = Arc::new(UInt32Array::from(vec![1, 2, 1, 1, 1]));
    match back(Stream::SideCam, &replace(&replace(&batch, "width", widths), "height", heights)) {
        Err(BatchError::InvalidValue { column, row: 3, .. }) => assert_eq!(column, "data"),
        r => panic!("{r:?}"),
    }
}

#[test]
fn invalid_messages_are_not_archived() {
    let bad_image = Message::Rgb(ImageFrame {
        header: Header::default(),
        width: 4,
        height: 4,
        encoding: ImageEncoding::Rgb8,
        data: vec![0; 47],
    });
    let msgs = [samples(Stream::Rgb)[0].clone(), bad_image];
    assert!(matches!(
        batches::to_record_batch(Stream::Rgb, &msgs),
        Err(BatchError::InvalidValue { column, row: 1, .. }) if column == "data"
    ));
    let mut long = samples(Stream::Events);
    if let Message::Event(e) = &mut long[2] {
        e.object = "p".repeat(MAX_NAME_LEN + 1);
    }
    assert!(matches!(
        batches::to_record_batch(Stream::Events, &long),
        Err(BatchError::InvalidValue { column, row: 2, .. }) if column == "object"
    ));
}

// ---------------------------------------------------------------------------
// Properties

fn stream_and_messages() -> impl Strategy<Value = (Stream, Vec<Message>)> {
    prop::sample::select(Stream::ALL.to_vec()).prop_flat_map(|s| (Just(s), prop::collection::vec(message_of(s), 0..12)))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn prop_round_trip((s, msgs) in stream_and_messages()) {
        let batch = batches::to_record_batch(s, &msgs).unwrap();
        prop_assert_eq!(batch.num_rows(), msgs.len());
        let got = batches::from_record_batch(s, &batch).unwrap();
        prop_assert!(all_same(&msgs, &got), "{:?} != {:?}", msgs, got);
    }
}
