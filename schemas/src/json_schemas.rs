//! Every JSON Schema TEMU publishes, by name, and a validator for them (the
//! `jsonschema` crate, draft 2020-12: `pattern`, `format` annotations and
//! all). `temu schema validate NAME FILE…` checks messages or summaries a
//! consumer captured; the tests check TEMU's own output with it.
//!
//! | name | what | file |
//! |---|---|---|
//! | `prediction` | `temu/v1/<robot>/prediction` | `schemas/json/prediction.schema.json` |
//! | `slip_alert` | `temu/v1/<robot>/alert/slip` | `schemas/json/slip_alert.schema.json` |
//! | `slipping_alert` | `temu/v1/<robot>/alert/slipping` | `schemas/json/slipping_alert.schema.json` |
//! | `window_spec` | a window spec (`temu model spec`, `…/window/spec`) | [`crate::window::WINDOW_SPEC_JSON_SCHEMA`] |
//! | `summary/<service>` | a service's summary (`--summary`, `/summary`, the control queryable) | `schemas/json/summary/<service>.schema.json` |

use serde_json::Value;

/// `(name, schema text)` of every schema.
pub const SCHEMAS: [(&str, &str); 9] = [
    ("prediction", crate::inference::PREDICTION_JSON_SCHEMA),
    ("slip_alert", crate::inference::SLIP_ALERT_JSON_SCHEMA),
    ("slipping_alert", crate::inference::SLIPPING_ALERT_JSON_SCHEMA),
    ("window_spec", crate::window::WINDOW_SPEC_JSON_SCHEMA),
    ("summary/ingest", include_str!("../json/summary/ingest.schema.json")),
    ("summary/window", include_str!("../json/summary/window.schema.json")),
    ("summary/infer", include_str!("../json/summary/infer.schema.json")),
    ("summary/recorder", include_str!("../json/summary/recorder.schema.json")),
    ("summary/metrics", include_str!("../json/summary/metrics.schema.json")),
];

/// The schema called `name` (see the table above).
pub fn schema(name: &str) -> Option<&'static str> {
    SCHEMAS.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

/// Every way `instance` breaks `schema` (a JSON Schema text), each as
/// `<path in the instance>: <why>`; empty when it is valid. An invalid schema
/// is an error.
pub fn violations(schema: &str, instance: &Value) -> Result<Vec<String>, String> {
    let schema: Value = serde_json::from_str(schema).map_err(|e| format!("the schema is not JSON: {e}"))?;
    let validator = jsonschema::draft202012::new(&schema).map_err(|e| format!("the schema is invalid: {e}"))?;
    Ok(validator.iter_errors(instance).map(|e| format!("{}: {e}", display_path(&e.instance_path().to_string()))).collect())
}

fn display_path(p: &str) -> String {
    if p.is_empty() {
        "(the document)".into()
    } else {
        p.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_is_valid_draft_2020_12() {
        for (name, s) in SCHEMAS {
            violations(s, &Value::Null).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        assert!(schema("summary/window").is_some() && schema("nope").is_none());
    }
}
