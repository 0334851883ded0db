//! Predictions and alerts: JSON round trip, refusals, and agreement with
//! their JSON Schemas (checked by the `jsonschema` crate).

use std::collections::BTreeMap;

use serde_json::Value;
use temu_schemas::inference::*;
use temu_schemas::messages::Phase;

fn timing() -> Timing {
    Timing {
        sample_stamp_ns: Some(9_950_000_000),
        sample_rx_unix_ns: Some(1_700_000_000_000_000_000),
        window_tx_unix_ns: None,
        window_rx_unix_ns: 1_700_000_000_000_100_000,
        infer_start_unix_ns: 1_700_000_000_000_200_000,
        infer_end_unix_ns: 1_700_000_000_001_200_000,
        batch_size: 3,
    }
}

fn prediction() -> Prediction {
    Prediction {
        format: PREDICTION_FORMAT.into(),
        version: 1,
        robot: "r0".into(),
        episode: Some(4),
        phase: Some(Phase::Pose),
        window_end_ns: 9_750_000_000,
        spec_id: "e339c359859c7d1a".into(),
        model: "temu-default@1#0123456789abcdef".into(),
        p_slip: 0.83,
        probes: BTreeMap::from([("tactile".to_string(), 0.9f32), ("rgb".to_string(), 0.4)]),
        degraded: vec!["tactile".into()],
        reference_found: true,
        timing: timing(),
        published_unix_ns: 1_700_000_000_001_300_000,
    }
}

fn alert() -> SlipAlert {
    SlipAlert {
        format: SLIP_ALERT_FORMAT.into(),
        version: 1,
        robot: "r0".into(),
        episode: None,
        window_end_ns: 9_750_000_000,
        p_slip: 0.83,
        threshold: 0.7,
        consecutive: 3,
        model: "temu-default@1#0123456789abcdef".into(),
        degraded: vec![],
        latency_ms: Some(1.3),
        timing: timing(),
        published_unix_ns: 1_700_000_000_001_300_000,
    }
}

fn slipping() -> SlippingAlert {
    SlippingAlert {
        format: SLIPPING_ALERT_FORMAT.into(),
        version: 1,
        robot: "r0".into(),
        episode: Some(3),
        phase: Some(Phase::Stability),
        frame_stamp_ns: 14_033_333_332,
        window_end_ns: 14_033_333_333,
        p_slipping: 0.91,
        threshold: 0.5,
        model: "temu-onset@0.1.0#0123456789abcdef".into(),
        degraded: vec![],
        latency_ms: Some(2.1),
        timing: timing(),
        published_unix_ns: 1_700_000_000_001_300_000,
    }
}

/// Every violation of `schema` by `v` (`temu_schemas::json_schemas`: the `jsonschema` crate, draft 2020-12).
fn validate(schema: &Value, v: &Value, path: &str) -> Vec<String> {
    temu_schemas::json_schemas::violations(&schema.to_string(), v)
        .unwrap_or_else(|e| panic!("{path}: {e}"))
        .into_iter()
        .map(|e| format!("{path} {e}"))
        .collect()
}

#[test]
fn messages_validate_against_their_schemas() {
    let ps: Value = serde_json::from_str(PREDICTION_JSON_SCHEMA).unwrap();
    let als: Value = serde_json::from_str(SLIP_ALERT_JSON_SCHEMA).unwrap();
    let p: Value = serde_json::from_str(&prediction().to_json()).unwrap();
    let a: Value = serde_json::from_str(&alert().to_json()).unwrap();
    assert_eq!(validate(&ps, &p, "prediction"), Vec::<String>::new());
    assert_eq!(validate(&als, &a, "alert"), Vec::<String>::new());
    // Every serialised field is required by the schema, and nothing more.
    for (schema, msg) in [(&ps, &p), (&als, &a)] {
        let mut req: Vec<&str> = schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        let mut keys: Vec<&str> = msg.as_object().unwrap().keys().map(String::as_str).collect();
        req.sort();
        keys.sort();
        assert_eq!(req, keys);
    }
    // The schemas refuse what consumers must not get: out of range, unknown, missing, and a robot id
    // the key grammar does not allow (`pattern`).
    let mut bad = a.clone();
    bad["p_slip"] = Value::from(1.5);
    bad["extra"] = Value::from(1);
    bad.as_object_mut().unwrap().remove("model");
    let errs = validate(&als, &bad, "alert");
    assert_eq!(errs.len(), 3, "{errs:?}");
    for (schema, msg, what) in [(&ps, &p, "prediction"), (&als, &a, "alert")] {
        let mut bad = msg.clone();
        bad["robot"] = Value::from("r0/../r1");
        let errs = validate(schema, &bad, what);
        assert!(errs.len() == 1 && errs[0].contains("/robot"), "{what}: {errs:?}");
    }
}

#[test]
fn slipping_alerts_have_their_own_schema_and_format() {
    let ss: Value = serde_json::from_str(SLIPPING_ALERT_JSON_SCHEMA).unwrap();
    let als: Value = serde_json::from_str(SLIP_ALERT_JSON_SCHEMA).unwrap();
    let a = slipping();
    let v: Value = serde_json::from_str(&a.to_json()).unwrap();
    assert_eq!(validate(&ss, &v, "slipping"), Vec::<String>::new());
    let mut req: Vec<&str> = ss["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    req.sort();
    keys.sort();
    assert_eq!(req, keys);
    assert_eq!(SlippingAlert::from_json(a.to_json().as_bytes()).unwrap(), a);
    // Neither kind passes for the other: a consumer of `alert/slip` written against today's schema refuses
    // a slipping alert, and the other way round.
    assert!(!validate(&als, &v, "slipping as slip").is_empty());
    assert!(SlipAlert::from_json(a.to_json().as_bytes()).is_err());
    assert!(SlippingAlert::from_json(alert().to_json().as_bytes()).is_err());
}

#[test]
fn round_trip_and_refusals() {
    let p = prediction();
    assert_eq!(Prediction::from_json(p.to_json().as_bytes()).unwrap(), p);
    let a = alert();
    assert_eq!(SlipAlert::from_json(a.to_json().as_bytes()).unwrap(), a);
    assert!(matches!(SlipAlert::from_json(p.to_json().as_bytes()), Err(MessageError::Json(_))));
    let mut wrong = a.clone();
    wrong.format = "something-else".into();
    assert!(matches!(SlipAlert::from_json(wrong.to_json().as_bytes()), Err(MessageError::Format { .. })));
    wrong.format = SLIP_ALERT_FORMAT.into();
    wrong.version = 2;
    assert!(matches!(SlipAlert::from_json(wrong.to_json().as_bytes()), Err(MessageError::Version { found: 2, .. })));
    assert!(Prediction::from_json(b"\xff\x00garbage").is_err());
}

#[test]
fn window_timing_attachment() {
    let t = WindowTiming { sample_rx_unix_ns: 11, window_tx_unix_ns: -12, sample_stamp_ns: i64::MAX };
    let b = encode_window_timing(&t);
    assert_eq!(decode_window_timing(&b), Some(t));
    assert_eq!(decode_window_timing(&b[..27]), None);
    let mut v = b;
    v[2] = 9;
    assert_eq!(decode_window_timing(&v), None, "another version");
    v = b;
    v[0] = b'X';
    assert_eq!(decode_window_timing(&v), None);
}
