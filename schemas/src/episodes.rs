//! The episodes table of an archive: one row per grasp.
//!
//! Stored at `episodes/robot=<id>/part-*.parquet` (see [`crate::archive`]).
//! It summarises a robot's `events` stream — phase start times and per-phase
//! outcomes — so that the dataset builder and analysts can select episodes and
//! their time ranges without replaying events. [`EpisodeRecord::from_events`]
//! derives it from events alone, so a live recording (which only has events)
//! and an offline simulator run produce the same table. Columns under "hidden
//! physics" are filled only by the simulator and are null otherwise.
//!
//! | column | type | meaning |
//! |---|---|---|
//! | `episode` | uint64 | episode number, unique per robot |
//! | `object` | utf8 | object name |
//! | `force_level_n` | float32 | grasp-force level (PoseIt F5…F80) |
//! | `pose` | uint8 | holding-pose index |
//! | `start_ns` / `end_ns` | int64 | first / last event time |
//! | `<phase>_start_ns` | int64, null | start of grasping, pose, stability, retract, release |
//! | `<phase>_outcome` | utf8, null | pass / slip / drop for grasping, pose, stability, retract |
//! | `unstable` | bool, null | the seeds' label (stability slip or drop); null without a stability outcome |
//! | `slip_onset_ns` | int64, null | start of the gross slip of an unstable episode |
//! | `oracle_p_unstable` | float32, null | P(unstable \| hidden physics) from the simulator's full-information oracle |
//! | `observable_oracle_p_unstable` | float32, null | P(unstable \| what sensors observe) from the simulator's observable oracle |
//! | `mass_kg`, `friction`, `lever_arm_m`, `shake_accel_mps2`, `actual_force_n` | float32, null | hidden physics (simulator only) |
//! | `slip_starts_ns`, `slip_ends_ns` | list<int64>, null | the intervals `[start, end)` in which the object slipped in the hand, from `slip_state` events (simulator only; null: not reported, empty: never slipped) |
//!
//! `observable_oracle_p_unstable`, `actual_force_n` and the slip intervals
//! came later: a table written without them reads with them unknown.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, BooleanBuilder, Float32Array, Float32Builder, Int64Array, Int64Builder, ListArray,
    ListBuilder, RecordBatch, StringArray, StringBuilder, UInt64Array, UInt64Builder, UInt8Array, UInt8Builder,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::error::ArrowError;
use serde::{Deserialize, Serialize};

use crate::batches::BatchError;
use crate::messages::{EpisodeEvent, EventKind, Outcome, Phase};

/// Version of the episodes-table layout.
pub const EPISODES_SCHEMA_VERSION: u16 = 1;

/// Phases that carry a start time in the table.
pub const TIMED_PHASES: [Phase; 5] = [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract, Phase::Release];
/// Phases that carry an outcome in the table (as in PoseIt's `label.csv`).
pub const LABELLED_PHASES: [Phase; 4] = [Phase::Grasping, Phase::Pose, Phase::Stability, Phase::Retract];

/// Simulator-only hidden state of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct HiddenPhysics {
    pub mass_kg: f32,
    pub friction: f32,
    pub lever_arm_m: f32,
    pub shake_accel_mps2: f32,
    /// The grip force the fingers actually applied (the command is `force_level_n`).
    pub actual_force_n: Option<f32>,
}

/// One row of the episodes table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub object: String,
    pub force_level_n: f32,
    pub pose: u8,
    pub start_ns: i64,
    pub end_ns: i64,
    /// Start times, indexed like [`TIMED_PHASES`].
    pub phase_start_ns: [Option<i64>; 5],
    /// Outcomes, indexed like [`LABELLED_PHASES`].
    pub outcomes: [Option<Outcome>; 4],
    pub unstable: Option<bool>,
    pub slip_onset_ns: Option<i64>,
    pub oracle_p_unstable: Option<f32>,
    pub observable_oracle_p_unstable: Option<f32>,
    pub hidden: Option<HiddenPhysics>,
    /// When the object slipped in the hand (`slip_state` events); `None`
    /// when the source does not report it.
    pub slips: Option<Vec<SlipInterval>>,
}

/// An interval `[start_ns, end_ns)` in which the object slipped in the hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlipInterval {
    pub start_ns: i64,
    pub end_ns: i64,
}

impl EpisodeRecord {
    /// Whether the object was slipping at `t` (`None`: not reported).
    pub fn slipping_at(&self, t: i64) -> Option<bool> {
        self.slips.as_ref().map(|s| s.iter().any(|i| i.start_ns <= t && t < i.end_ns))
    }

    /// How long before `t` the object last slipped: 0 while slipping at `t`,
    /// `t − end` of the latest interval that ended at or before `t`; `None`
    /// when not reported or when it had not slipped by `t`.
    pub fn since_slip_ns(&self, t: i64) -> Option<i64> {
        let slips = self.slips.as_ref()?;
        let mut best: Option<i64> = None;
        for i in slips {
            if i.start_ns > t {
                continue;
            }
            let since = if t < i.end_ns { 0 } else { t - i.end_ns };
            best = Some(best.map_or(since, |b| b.min(since)));
        }
        best
    }
}

/// Slip intervals from `(stamp, slipping)` states in any order: a `true`
/// opens an interval, the next `false` closes it, and one still open at the
/// episode's last event closes there. Equal stamps keep their given order.
fn slip_intervals(mut states: Vec<(i64, bool)>, end_ns: i64) -> Vec<SlipInterval> {
    states.sort_by_key(|s| s.0);
    let mut out = Vec::new();
    let mut open: Option<i64> = None;
    for (t, slipping) in states {
        match (slipping, open) {
            (true, None) => open = Some(t),
            (false, Some(start)) => {
                if t > start {
                    out.push(SlipInterval { start_ns: start, end_ns: t });
                }
                open = None;
            }
            _ => {}
        }
    }
    if let Some(start) = open {
        if end_ns > start {
            out.push(SlipInterval { start_ns: start, end_ns });
        }
    }
    out
}

/// Why events could not be summarised into a record.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpisodeError {
    #[error("no events for the episode")]
    Empty,
    #[error("events of episodes {0} and {1} mixed in one summary")]
    MixedEpisodes(u64, u64),
}

impl EpisodeRecord {
    /// Start time of a phase, if it started.
    pub fn phase_start(&self, phase: Phase) -> Option<i64> {
        TIMED_PHASES.iter().position(|p| *p == phase).and_then(|i| self.phase_start_ns[i])
    }

    /// Outcome of a phase, if it was labelled.
    pub fn outcome(&self, phase: Phase) -> Option<Outcome> {
        LABELLED_PHASES.iter().position(|p| *p == phase).and_then(|i| self.outcomes[i])
    }

    /// Summarises the events of one episode (in any order). A ground-truth
    /// event, when present, sets the label; otherwise the label follows the
    /// stability outcome.
    pub fn from_events(events: &[EpisodeEvent]) -> Result<EpisodeRecord, EpisodeError> {
        let first = events.first().ok_or(EpisodeError::Empty)?;
        let mut rec = EpisodeRecord {
            episode: first.episode,
            object: first.object.clone(),
            force_level_n: first.force_level_n,
            pose: first.pose,
            start_ns: i64::MAX,
            end_ns: i64::MIN,
            phase_start_ns: [None; 5],
            outcomes: [None; 4],
            unstable: None,
            slip_onset_ns: None,
            oracle_p_unstable: None,
            observable_oracle_p_unstable: None,
            hidden: None,
            slips: None,
        };
        let mut truth_seen = false;
        let mut slip_states: Option<Vec<(i64, bool)>> = None;
        for ev in events {
            if ev.episode != rec.episode {
                return Err(EpisodeError::MixedEpisodes(rec.episode, ev.episode));
            }
            rec.start_ns = rec.start_ns.min(ev.header.stamp_ns);
            rec.end_ns = rec.end_ns.max(ev.header.stamp_ns);
            match ev.kind {
                EventKind::PhaseStart { phase } => {
                    if let Some(i) = TIMED_PHASES.iter().position(|p| *p == phase) {
                        rec.phase_start_ns[i] = Some(ev.header.stamp_ns);
                    }
                }
                EventKind::PhaseOutcome { phase, outcome } => {
                    if let Some(i) = LABELLED_PHASES.iter().position(|p| *p == phase) {
                        rec.outcomes[i] = Some(outcome);
                    }
                }
                EventKind::GroundTruth { unstable, slip_onset_ns, oracle_p_unstable, observable_oracle_p_unstable } => {
                    truth_seen = true;
                    rec.unstable = unstable;
                    rec.slip_onset_ns = slip_onset_ns;
                    rec.oracle_p_unstable = oracle_p_unstable;
                    rec.observable_oracle_p_unstable = observable_oracle_p_unstable;
                }
                EventKind::SlipState { slipping } => {
                    slip_states.get_or_insert_with(Vec::new).push((ev.header.stamp_ns, slipping));
                }
            }
        }
        rec.slips = slip_states.map(|s| slip_intervals(s, rec.end_ns));
        if !truth_seen {
            rec.unstable = rec.outcome(Phase::Stability).map(Outcome::is_unstable);
        }
        Ok(rec)
    }
}

fn phase_col(phase: Phase, suffix: &str) -> String {
    format!("{}_{suffix}", phase.name())
}

/// The Arrow schema of the episodes table.
pub fn episodes_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("episode", DataType::UInt64, false),
        Field::new("object", DataType::Utf8, false),
        Field::new("force_level_n", DataType::Float32, false),
        Field::new("pose", DataType::UInt8, false),
        Field::new("start_ns", DataType::Int64, false),
        Field::new("end_ns", DataType::Int64, false),
    ];
    for p in TIMED_PHASES {
        fields.push(Field::new(phase_col(p, "start_ns"), DataType::Int64, true));
    }
    for p in LABELLED_PHASES {
        fields.push(Field::new(phase_col(p, "outcome"), DataType::Utf8, true));
    }
    fields.extend([
        Field::new("unstable", DataType::Boolean, true),
        Field::new("slip_onset_ns", DataType::Int64, true),
        Field::new("oracle_p_unstable", DataType::Float32, true),
        Field::new("observable_oracle_p_unstable", DataType::Float32, true),
        Field::new("mass_kg", DataType::Float32, true),
        Field::new("friction", DataType::Float32, true),
        Field::new("lever_arm_m", DataType::Float32, true),
        Field::new("shake_accel_mps2", DataType::Float32, true),
        Field::new("actual_force_n", DataType::Float32, true),
        Field::new("slip_starts_ns", slip_list_type(), true),
        Field::new("slip_ends_ns", slip_list_type(), true),
    ]);
    let meta = [
        ("temu.table".to_string(), "episodes".to_string()),
        ("temu.schema_version".to_string(), EPISODES_SCHEMA_VERSION.to_string()),
    ];
    Arc::new(Schema::new(fields).with_metadata(meta.into_iter().collect()))
}

fn slip_list_type() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Int64, false)))
}

/// Episodes → one RecordBatch.
pub fn episodes_to_batch(recs: &[EpisodeRecord]) -> Result<RecordBatch, ArrowError> {
    let n = recs.len();
    let mut episode = UInt64Builder::with_capacity(n);
    let mut object = StringBuilder::new();
    let mut force = Float32Builder::with_capacity(n);
    let mut pose = UInt8Builder::with_capacity(n);
    let mut start = Int64Builder::with_capacity(n);
    let mut end = Int64Builder::with_capacity(n);
    let mut starts: Vec<Int64Builder> = (0..TIMED_PHASES.len()).map(|_| Int64Builder::with_capacity(n)).collect();
    let mut outcomes: Vec<StringBuilder> = (0..LABELLED_PHASES.len()).map(|_| StringBuilder::new()).collect();
    let mut unstable = BooleanBuilder::with_capacity(n);
    let mut onset = Int64Builder::with_capacity(n);
    let mut oracle = Float32Builder::with_capacity(n);
    let mut observable = Float32Builder::with_capacity(n);
    let mut actual_force = Float32Builder::with_capacity(n);
    let mut hidden: Vec<Float32Builder> = (0..4).map(|_| Float32Builder::with_capacity(n)).collect();
    let item = Arc::new(Field::new("item", DataType::Int64, false));
    let mut slip_starts = ListBuilder::new(Int64Builder::new()).with_field(item.clone());
    let mut slip_ends = ListBuilder::new(Int64Builder::new()).with_field(item);
    for r in recs {
        match &r.slips {
            Some(slips) => {
                slip_starts.values().append_slice(&slips.iter().map(|s| s.start_ns).collect::<Vec<_>>());
                slip_ends.values().append_slice(&slips.iter().map(|s| s.end_ns).collect::<Vec<_>>());
                slip_starts.append(true);
                slip_ends.append(true);
            }
            None => {
                slip_starts.append_null();
                slip_ends.append_null();
            }
        }
        episode.append_value(r.episode);
        object.append_value(&r.object);
        force.append_value(r.force_level_n);
        pose.append_value(r.pose);
        start.append_value(r.start_ns);
        end.append_value(r.end_ns);
        for (b, v) in starts.iter_mut().zip(r.phase_start_ns) {
            b.append_option(v);
        }
        for (b, v) in outcomes.iter_mut().zip(r.outcomes) {
            b.append_option(v.map(Outcome::name));
        }
        unstable.append_option(r.unstable);
        onset.append_option(r.slip_onset_ns);
        oracle.append_option(r.oracle_p_unstable);
        observable.append_option(r.observable_oracle_p_unstable);
        actual_force.append_option(r.hidden.and_then(|h| h.actual_force_n));
        let h = r.hidden.map(|h| [h.mass_kg, h.friction, h.lever_arm_m, h.shake_accel_mps2]);
        for (i, b) in hidden.iter_mut().enumerate() {
            b.append_option(h.map(|h| h[i]));
        }
    }
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(episode.finish()),
        Arc::new(object.finish()),
        Arc::new(force.finish()),
        Arc::new(pose.finish()),
        Arc::new(start.finish()),
        Arc::new(end.finish()),
    ];
    cols.extend(starts.iter_mut().map(|b| Arc::new(b.finish()) as ArrayRef));
    cols.extend(outcomes.iter_mut().map(|b| Arc::new(b.finish()) as ArrayRef));
    cols.push(Arc::new(unstable.finish()));
    cols.push(Arc::new(onset.finish()));
    cols.push(Arc::new(oracle.finish()));
    cols.push(Arc::new(observable.finish()));
    cols.extend(hidden.iter_mut().map(|b| Arc::new(b.finish()) as ArrayRef));
    cols.push(Arc::new(actual_force.finish()));
    cols.push(Arc::new(slip_starts.finish()));
    cols.push(Arc::new(slip_ends.finish()));
    RecordBatch::try_new(episodes_schema(), cols)
}

fn col<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> Result<&'a T, BatchError> {
    let expected = episodes_schema().field_with_name(name).map(|f| f.data_type().clone()).unwrap_or(DataType::Null);
    let c = batch.column_by_name(name).ok_or_else(|| BatchError::MissingColumn(name.into()))?;
    c.as_any().downcast_ref::<T>().ok_or_else(|| BatchError::ColumnType {
        column: name.into(),
        expected,
        found: c.data_type().clone(),
    })
}

/// A column older writers may leave out.
fn optional_col<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> Result<Option<&'a T>, BatchError> {
    match batch.column_by_name(name) {
        None => Ok(None),
        Some(_) => col(batch, name).map(Some),
    }
}

fn required<A: Array>(a: &A, name: &str, row: usize) -> Result<(), BatchError> {
    if a.is_null(row) {
        Err(BatchError::UnexpectedNull { column: name.into(), row })
    } else {
        Ok(())
    }
}

/// One RecordBatch → episodes. Validates column types, nulls and outcome names.
pub fn episodes_from_batch(batch: &RecordBatch) -> Result<Vec<EpisodeRecord>, BatchError> {
    let episode: &UInt64Array = col(batch, "episode")?;
    let object: &StringArray = col(batch, "object")?;
    let force: &Float32Array = col(batch, "force_level_n")?;
    let pose: &UInt8Array = col(batch, "pose")?;
    let start: &Int64Array = col(batch, "start_ns")?;
    let end: &Int64Array = col(batch, "end_ns")?;
    let starts: Vec<&Int64Array> =
        TIMED_PHASES.iter().map(|p| col(batch, &phase_col(*p, "start_ns"))).collect::<Result<_, _>>()?;
    let outcome_names: Vec<String> = LABELLED_PHASES.iter().map(|p| phase_col(*p, "outcome")).collect();
    let outcomes: Vec<&StringArray> = outcome_names.iter().map(|n| col(batch, n)).collect::<Result<_, _>>()?;
    let unstable: &BooleanArray = col(batch, "unstable")?;
    let onset: &Int64Array = col(batch, "slip_onset_ns")?;
    let oracle: &Float32Array = col(batch, "oracle_p_unstable")?;
    let observable: Option<&Float32Array> = optional_col(batch, "observable_oracle_p_unstable")?;
    let actual_force: Option<&Float32Array> = optional_col(batch, "actual_force_n")?;
    let slip_starts: Option<&ListArray> = optional_col(batch, "slip_starts_ns")?;
    let slip_ends: Option<&ListArray> = optional_col(batch, "slip_ends_ns")?;
    let hidden_names = ["mass_kg", "friction", "lever_arm_m", "shake_accel_mps2"];
    let hidden: Vec<&Float32Array> = hidden_names.iter().map(|n| col(batch, n)).collect::<Result<_, _>>()?;

    let opt_i64 = |a: &Int64Array, i: usize| (!a.is_null(i)).then(|| a.value(i));
    let opt_f32 = |a: &Float32Array, i: usize| (!a.is_null(i)).then(|| a.value(i));
    let mut out = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        required(episode, "episode", i)?;
        required(object, "object", i)?;
        required(force, "force_level_n", i)?;
        required(pose, "pose", i)?;
        required(start, "start_ns", i)?;
        required(end, "end_ns", i)?;
        let mut phase_start_ns = [None; 5];
        for (k, a) in starts.iter().enumerate() {
            phase_start_ns[k] = opt_i64(a, i);
        }
        let mut outs = [None; 4];
        for (k, a) in outcomes.iter().enumerate() {
            if !a.is_null(i) {
                let v = a.value(i);
                outs[k] = Some(Outcome::from_name(v).ok_or_else(|| BatchError::InvalidValue {
                    column: outcome_names[k].clone(),
                    row: i,
                    detail: format!("unknown outcome `{v}`"),
                })?);
            }
        }
        let h: Vec<Option<f32>> = hidden.iter().map(|a| opt_f32(a, i)).collect();
        let hidden = match (h[0], h[1], h[2], h[3]) {
            (Some(mass_kg), Some(friction), Some(lever_arm_m), Some(shake_accel_mps2)) => {
                Some(HiddenPhysics {
                    mass_kg,
                    friction,
                    lever_arm_m,
                    shake_accel_mps2,
                    actual_force_n: actual_force.and_then(|a| opt_f32(a, i)),
                })
            }
            _ => None,
        };
        let slips = slips_at(slip_starts, slip_ends, i)?;
        out.push(EpisodeRecord {
            episode: episode.value(i),
            object: object.value(i).to_string(),
            force_level_n: force.value(i),
            pose: pose.value(i),
            start_ns: start.value(i),
            end_ns: end.value(i),
            phase_start_ns,
            outcomes: outs,
            unstable: (!unstable.is_null(i)).then(|| unstable.value(i)),
            slip_onset_ns: opt_i64(onset, i),
            oracle_p_unstable: opt_f32(oracle, i),
            observable_oracle_p_unstable: observable.and_then(|a| opt_f32(a, i)),
            hidden,
            slips,
        });
    }
    Ok(out)
}

/// The slip intervals of row `i`: both lists null (or both columns absent)
/// is unknown; otherwise both must be set, of equal length, each interval
/// non-empty and the intervals in order without overlap.
fn slips_at(starts: Option<&ListArray>, ends: Option<&ListArray>, i: usize) -> Result<Option<Vec<SlipInterval>>, BatchError> {
    let bad = |detail: String| BatchError::InvalidValue { column: "slip_starts_ns".into(), row: i, detail };
    let (starts, ends) = match (starts, ends) {
        (None, None) => return Ok(None),
        (Some(s), Some(e)) => (s, e),
        _ => return Err(bad("slip_starts_ns and slip_ends_ns come together".into())),
    };
    match (starts.is_null(i), ends.is_null(i)) {
        (true, true) => return Ok(None),
        (false, false) => {}
        _ => return Err(bad("one of slip_starts_ns / slip_ends_ns is null".into())),
    }
    let (s, e) = (starts.value(i), ends.value(i));
    let as_i64 = |a: &ArrayRef, name: &str| -> Result<Int64Array, BatchError> {
        let v = a.as_any().downcast_ref::<Int64Array>().ok_or_else(|| BatchError::ColumnType {
            column: name.into(),
            expected: slip_list_type(),
            found: a.data_type().clone(),
        })?;
        if v.null_count() > 0 {
            return Err(BatchError::UnexpectedNull { column: name.into(), row: i });
        }
        Ok(v.clone())
    };
    let (s, e) = (as_i64(&s, "slip_starts_ns")?, as_i64(&e, "slip_ends_ns")?);
    if s.len() != e.len() {
        return Err(bad(format!("{} starts but {} ends", s.len(), e.len())));
    }
    let mut out = Vec::with_capacity(s.len());
    let mut last_end = i64::MIN;
    for k in 0..s.len() {
        let (a, b) = (s.value(k), e.value(k));
        if a >= b || a < last_end {
            return Err(bad(format!("interval {k} [{a}, {b}) is empty or overlaps the one before")));
        }
        last_end = b;
        out.push(SlipInterval { start_ns: a, end_ns: b });
    }
    Ok(Some(out))
}
