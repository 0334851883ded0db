//! The services' summary JSON Schemas (`schemas/json/summary/<service>.schema.json`) are what the summary
//! types say: derived from them by `schemars` (field docs become descriptions), committed for readers in
//! other languages, and checked here so that they never drift. `tests/python/test_prometheus.py` validates
//! real summaries, written by running services, against the committed files.
//!
//! After changing a summary type: `TEMU_BLESS=1 cargo test --release -p temu-tests --test summary_schemas`.

use std::path::PathBuf;

fn check(service: &str, schema: schemars::Schema) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../schemas/json/summary/{service}.schema.json"));
    let mut made = serde_json::to_string_pretty(&schema).unwrap();
    made.push('\n');
    if std::env::var_os("TEMU_BLESS").is_some() {
        std::fs::write(&path, &made).unwrap();
    }
    let shipped = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e} (TEMU_BLESS=1 writes it)", path.display()));
    assert_eq!(shipped, made, "{} is not what the {service} summary type says; regenerate it with TEMU_BLESS=1", path.display());
}

#[test]
fn summary_schemas_are_the_summary_types() {
    check("window", schemars::schema_for!(temu_windower::WindowerSummary));
    check("infer", schemars::schema_for!(temu_infer::InferSummary));
    check("recorder", schemars::schema_for!(temu_recorder::RecordSummary));
    check("ingest", schemars::schema_for!(temu_ingest::IngestSummary));
    check("metrics", schemars::schema_for!(temu_metrics::core::Summary));
}
