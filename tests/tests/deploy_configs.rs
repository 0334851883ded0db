//! The example configs in deploy/ are valid: they parse with the same code the
//! services use, and unknown keys in them would be errors.

use std::path::PathBuf;

fn deploy(p: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("deploy").join(p)
}

#[test]
fn zenoh_configs_load() {
    for f in ["zenoh/router.json5", "zenoh/peer.json5", "zenoh/client.json5"] {
        zenoh::Config::from_file(deploy(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let z = temu_runtime::ZenohConfig { config_file: Some(deploy(f)), ..Default::default() };
        z.to_zenoh().unwrap_or_else(|e| panic!("{f}: {e}"));
    }
}

#[test]
fn recorder_config_loads_and_validates() {
    let cfg: temu_recorder::RecorderConfig = temu_runtime::load_toml(&deploy("config/recorder.toml")).unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.zenoh.mode, Some(temu_runtime::Mode::Client));
    assert_eq!(cfg.selectors, temu_schemas::keys::all_streams(None));
}

#[test]
fn serving_configs_load_and_validate() {
    let w: temu_windower::WindowerConfig = temu_runtime::load_toml(&deploy("config/window.toml")).unwrap();
    w.validate().unwrap();
    let i: temu_infer::InferConfig = temu_runtime::load_toml(&deploy("config/infer.toml")).unwrap();
    i.validate().unwrap();
    assert_eq!(i.policy().for_robot("r7").threshold, 0.8);
    assert_eq!(i.policy().for_robot("r0"), &temu_infer::alert::PolicySettings::default());
    let m: temu_metrics::MetricsConfig = temu_runtime::load_toml(&deploy("config/metrics.toml")).unwrap();
    m.validate().unwrap();
    // A typo is refused, naming the key.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("infer.toml");
    std::fs::write(&bad, "model = \"m.onnx\"\n[alert]\nthreshhold = 0.5\n").unwrap();
    let e = temu_runtime::load_toml::<temu_infer::InferConfig>(&bad).unwrap_err().to_string();
    assert!(e.contains("threshhold"), "{e}");
}
