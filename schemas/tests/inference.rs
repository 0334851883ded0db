//! Predictions and alerts: JSON round trip, refusals, and agreement with
//! their JSON Schemas (checked by a small validator of the keywords the
//! schemas use: type, const, enum, required, properties,
//! additionalProperties, items, minimum, maximum).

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

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_i64() || v.is_u64(),
        "number" => v.is_number(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        other => panic!("validator does not know type {other}"),
    }
}

fn validate(schema: &Value, v: &Value, path: &str) -> Vec<String> {
    let mut errs = Vec::new();
    let s = schema.as_object().unwrap();
    for k in s.keys() {
        assert!(
            ["$schema", "$id", "title", "description", "type", "const", "enum", "required", "properties", "additionalProperties", "items", "minimum", "maximum", "pattern"]
                .contains(&k.as_str()),
            "the validator does not know keyword {k} at {path}"
        );
    }
    if let Some(t) = s.get("type") {
        let ok = match t {
            Value::String(t) => type_ok(t, v),
            Value::Array(ts) => ts.iter().any(|t| type_ok(t.as_str().unwrap(), v)),
            _ => panic!("bad type"),
        };
        if !ok {
            errs.push(format!("{path}: {v} is not {t}"));
            return errs;
        }
    }
    if let Some(c) = s.get("const") {
        if c != v {
            errs.push(format!("{path}: {v} != const {c}"));
        }
    }
    if let Some(Value::Array(e)) = s.get("enum") {
        if !e.contains(v) {
            errs.push(format!("{path}: {v} not in enum"));
        }
    }
    if let (Some(min), Some(x)) = (s.get("minimum").and_then(Value::as_f64), v.as_f64()) {
        if x < min {
            errs.push(format!("{path}: {x} < {min}"));
        }
    }
    if let (Some(max), Some(x)) = (s.get("maximum").and_then(Value::as_f64), v.as_f64()) {
        if x > max {
            errs.push(format!("{path}: {x} > {max}"));
        }
    }
    if let Value::Object(o) = v {
        let props = s.get("properties").and_then(Value::as_object);
        if let Some(Value::Array(req)) = s.get("required") {
            for r in req {
                if !o.contains_key(r.as_str().unwrap()) {
                    errs.push(format!("{path}: missing required {r}"));
                }
            }
        }
        for (k, x) in o {
            match props.and_then(|p| p.get(k)) {
                Some(ps) => errs.extend(validate(ps, x, &format!("{path}.{k}"))),
                None => match s.get("additionalProperties") {
                    Some(Value::Bool(false)) => errs.push(format!("{path}: unexpected property {k}")),
                    Some(ap @ Value::Object(_)) => errs.extend(validate(ap, x, &format!("{path}.{k}"))),
                    _ => {}
                },
            }
        }
    }
    if let (Value::Array(items), Some(is)) = (v, s.get("items")) {
        for (i, x) in items.iter().enumerate() {
            errs.extend(validate(is, x, &format!("{path}[{i}]")));
        }
    }
    errs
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
    // The validator catches what it should.
    let mut bad = a.clone();
    bad["p_slip"] = Value::from(1.5);
    bad["extra"] = Value::from(1);
    bad.as_object_mut().unwrap().remove("robot");
    let errs = validate(&als, &bad, "alert");
    assert_eq!(errs.len(), 3, "{errs:?}");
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
