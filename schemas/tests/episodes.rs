//! The episodes table: derived from events, round-tripped through Arrow, and
//! validated on the way back.

use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray};
use temu_schemas::batches::BatchError;
use temu_schemas::episodes::{episodes_from_batch, episodes_schema, episodes_to_batch, EpisodeRecord, HiddenPhysics};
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
