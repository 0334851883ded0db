//! The episodes table: derived from events, round-tripped through Arrow, and
//! validated on the way back.

use std::sync::Arc;

use arrow::array::{ArrayRef, Int64Builder, ListBuilder, RecordBatch, StringArray};
use temu_schemas::batches::BatchError;
use temu_schemas::episodes::{episodes_from_batch, episodes_schema, episodes_to_batch, EpisodeRecord, HiddenPhysics, SlipInterval};
use temu_schemas::{EpisodeEvent, EventKind, Header, Outcome, Phase};

fn ev(t: i64, kind: EventKind) -> EpisodeEvent {
    EpisodeEvent { header: Header { stamp_ns: t, seq: 0 }, episode: 4, object: "tvRemote".into(), force_level_n: 15.0, pose: 7, kind }
}

fn events(stability: Option<Outcome>, truth: bool) -> Vec<EpisodeEvent> {
    let mut v = vec![
        ev(0, EventKind::PhaseStart { phase: Phase::Grasping }),
        ev(10, EventKind::PhaseOutcome { phase: Phase::Grasping, outcome: Outcome::Pass }),
        ev(10, EventKind::PhaseStart { phase: Phase::Pose }),
        ev(20, EventKind::PhaseOutcome { phase: Phase::Pose, outcome: Outcome::Pass }),
        ev(20, EventKind::PhaseStart { phase: Phase::Stability }),
    ];
    if let Some(o) = stability {
        v.push(ev(30, EventKind::PhaseOutcome { phase: Phase::Stability, outcome: o }));
    }
    v.push(ev(30, EventKind::PhaseStart { phase: Phase::Retract }));
    if truth {
        v.push(ev(40, EventKind::GroundTruth {
            unstable: Some(true),
            slip_onset_ns: Some(25),
            oracle_p_unstable: Some(0.75),
            observable_oracle_p_unstable: Some(0.625),
        }));
    }
    v
}

#[test]
fn summary_follows_the_events() {
    let r = EpisodeRecord::from_events(&events(Some(Outcome::Slip), false)).unwrap();
    assert_eq!((r.episode, r.object.as_str(), r.pose, r.start_ns, r.end_ns), (4, "tvRemote", 7, 0, 30));
    assert_eq!(r.phase_start(Phase::Stability), Some(20));
    assert_eq!(r.phase_start(Phase::Release), None);
    assert_eq!(r.outcome(Phase::Stability), Some(Outcome::Slip));
    assert_eq!(r.unstable, Some(true), "label from the stability outcome without ground truth");
    let r = EpisodeRecord::from_events(&events(None, false)).unwrap();
    assert_eq!(r.unstable, None, "no stability outcome, no label");
    let r = EpisodeRecord::from_events(&events(Some(Outcome::Drop), true)).unwrap();
    assert_eq!((r.unstable, r.slip_onset_ns, r.oracle_p_unstable), (Some(true), Some(25), Some(0.75)));
    assert_eq!(r.observable_oracle_p_unstable, Some(0.625));
    assert!(EpisodeRecord::from_events(&[]).is_err());
    let mut mixed = events(None, false);
    mixed[1].episode = 5;
    assert!(EpisodeRecord::from_events(&mixed).is_err());
}

#[test]
fn round_trip_through_arrow() {
    let mut a = EpisodeRecord::from_events(&events(Some(Outcome::Pass), false)).unwrap();
    a.hidden = Some(HiddenPhysics { mass_kg: 0.11, friction: 0.6, lever_arm_m: 0.06, shake_accel_mps2: 28.0, actual_force_n: Some(13.5) });
    let b = EpisodeRecord::from_events(&events(None, true)).unwrap();
    let batch = episodes_to_batch(&[a.clone(), b.clone()]).unwrap();
    assert_eq!(batch.schema(), episodes_schema());
    assert_eq!(episodes_from_batch(&batch).unwrap(), vec![a, b]);
    assert!(episodes_from_batch(&episodes_to_batch(&[]).unwrap()).unwrap().is_empty());
}

#[test]
fn bad_tables_are_rejected() {
    let r = EpisodeRecord::from_events(&events(Some(Outcome::Pass), false)).unwrap();
    let batch = episodes_to_batch(&[r]).unwrap();
    let i = batch.schema().index_of("stability_outcome").unwrap();
    let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
    cols[i] = Arc::new(StringArray::from(vec![Some("wobble")]));
    let bad = RecordBatch::try_new(batch.schema(), cols).unwrap();
    assert!(matches!(episodes_from_batch(&bad), Err(BatchError::InvalidValue { ref column, .. }) if column == "stability_outcome"));
    let no_label = batch.project(&(0..batch.num_columns()).filter(|c| *c != 0).collect::<Vec<_>>()).unwrap();
    assert!(matches!(episodes_from_batch(&no_label), Err(BatchError::MissingColumn(ref c)) if c == "episode"));
}

fn slip(slipping: bool) -> EventKind {
    EventKind::SlipState { slipping }
}

fn iv(start_ns: i64, end_ns: i64) -> SlipInterval {
    SlipInterval { start_ns, end_ns }
}

#[test]
fn slip_states_become_intervals() {
    // Without slip_state events the intervals are unknown, not empty.
    let r = EpisodeRecord::from_events(&events(Some(Outcome::Slip), true)).unwrap();
    assert_eq!(r.slips, None);
    assert_eq!((r.slipping_at(25), r.since_slip_ns(25)), (None, None));

    // The state at the start, changes in any order, one still open at the end (30, the last event).
    let mut v = events(Some(Outcome::Slip), false);
    v.extend([ev(26, slip(false)), ev(0, slip(false)), ev(22, slip(true)), ev(28, slip(true)), ev(29, slip(true))]);
    let r = EpisodeRecord::from_events(&v).unwrap();
    assert_eq!(r.slips, Some(vec![iv(22, 26), iv(28, 30)]));
    assert_eq!(r.slipping_at(21), Some(false));
    assert_eq!(r.slipping_at(22), Some(true), "intervals include their start");
    assert_eq!(r.slipping_at(26), Some(false), "and exclude their end");
    assert_eq!(r.since_slip_ns(21), None, "no slip yet");
    assert_eq!(r.since_slip_ns(24), Some(0));
    assert_eq!(r.since_slip_ns(27), Some(1), "the latest slip ended at 26");
    assert_eq!(r.since_slip_ns(29), Some(0));

    // Reported, never slipped: known and empty.
    let mut v = events(Some(Outcome::Pass), false);
    v.push(ev(0, slip(false)));
    let r = EpisodeRecord::from_events(&v).unwrap();
    assert_eq!(r.slips, Some(vec![]));
    assert_eq!((r.slipping_at(25), r.since_slip_ns(25)), (Some(false), None));
}

#[test]
fn slip_intervals_round_trip_and_older_tables_read_without_them() {
    let mut a = EpisodeRecord::from_events(&events(Some(Outcome::Slip), true)).unwrap();
    a.slips = Some(vec![iv(21, 23), iv(25, 29)]);
    let mut b = a.clone();
    b.slips = Some(vec![]);
    let c = EpisodeRecord::from_events(&events(None, false)).unwrap();
    let batch = episodes_to_batch(&[a.clone(), b.clone(), c.clone()]).unwrap();
    assert_eq!(episodes_from_batch(&batch).unwrap(), vec![a.clone(), b, c]);

    let keep: Vec<usize> = (0..batch.num_columns())
        .filter(|&i| !batch.schema().field(i).name().starts_with("slip_") || batch.schema().field(i).name() == "slip_onset_ns")
        .collect();
    let old = batch.project(&keep).unwrap();
    assert!(old.column_by_name("slip_starts_ns").is_none());
    assert!(episodes_from_batch(&old).unwrap().iter().all(|r| r.slips.is_none()));

    // Lists that disagree, or intervals out of order, are refused.
    let lists = |rows: &[Option<Vec<i64>>]| -> ArrayRef {
        let mut b = ListBuilder::new(Int64Builder::new())
            .with_field(Arc::new(arrow::datatypes::Field::new("item", arrow::datatypes::DataType::Int64, false)));
        for r in rows {
            match r {
                Some(v) => {
                    b.values().append_slice(v);
                    b.append(true);
                }
                None => b.append_null(),
            }
        }
        Arc::new(b.finish())
    };
    let one = episodes_to_batch(&[a]).unwrap();
    let with = |starts: Option<Vec<i64>>, ends: Option<Vec<i64>>| {
        let mut cols: Vec<ArrayRef> = one.columns().to_vec();
        cols[one.schema().index_of("slip_starts_ns").unwrap()] = lists(&[starts]);
        cols[one.schema().index_of("slip_ends_ns").unwrap()] = lists(&[ends]);
        episodes_from_batch(&RecordBatch::try_new(one.schema(), cols).unwrap())
    };
    assert_eq!(with(None, None).unwrap()[0].slips, None);
    assert_eq!(with(Some(vec![1]), Some(vec![2])).unwrap()[0].slips, Some(vec![iv(1, 2)]));
    for (starts, ends) in [
        (Some(vec![1]), None),
        (Some(vec![1, 5]), Some(vec![2])),
        (Some(vec![3]), Some(vec![3])),
        (Some(vec![1, 2]), Some(vec![4, 6])),
    ] {
        let r = with(starts.clone(), ends.clone());
        assert!(matches!(r, Err(BatchError::InvalidValue { ref column, .. }) if column == "slip_starts_ns"), "{starts:?} {ends:?}: {r:?}");
    }
}
