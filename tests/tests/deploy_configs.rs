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
    assert_eq!(cfg.zenoh.mode, temu_runtime::Mode::Client);
    assert_eq!(cfg.selectors, temu_schemas::keys::all_streams(None));
}
