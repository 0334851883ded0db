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

/// Both shipped router configs keep the router from copying payloads that
/// came as bytes into a shared-memory pool of its own (which every local
/// subscriber would then map: the soak's one-time step, RELIABILITY.md).
#[test]
fn shipped_routers_do_not_promote_payloads_into_shared_memory() {
    let (key, value) = temu_runtime::config::NO_SHM_PROMOTION;
    for f in ["zenoh/router.json5", "secure/router.json5"] {
        let c = zenoh::Config::from_file(deploy(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(c.get_json(key).unwrap(), value.to_string(), "{f}: `{key}`");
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
    assert_eq!(i.policy().for_robot("r7", true).threshold, 0.4);
    assert_eq!(i.policy().for_robot("r0", true), &temu_infer::alert::PolicySettings::default());
    assert_eq!(i.policy().for_robot("r0", false), &temu_infer::alert::without_events_default());
    // The slip-onset model's pair: its windows on window/onset, its own policy.
    let wo: temu_windower::WindowerConfig = temu_runtime::load_toml(&deploy("config/window-onset.toml")).unwrap();
    wo.validate().unwrap();
    assert_eq!(wo.task, temu_schemas::keys::Task::Onset);
    let io: temu_infer::InferConfig = temu_runtime::load_toml(&deploy("config/infer-onset.toml")).unwrap();
    io.validate().unwrap();
    assert_eq!(io.slipping.threshold, None, "the model's own threshold");
    assert_eq!(io.slipping.settings(Some(0.9)).consecutive, 1);
    let m: temu_metrics::MetricsConfig = temu_runtime::load_toml(&deploy("config/metrics.toml")).unwrap();
    m.validate().unwrap();
    // A typo is refused, naming the key.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("infer.toml");
    std::fs::write(&bad, "model = \"m.onnx\"\n[alert]\nthreshhold = 0.5\n").unwrap();
    let e = temu_runtime::load_toml::<temu_infer::InferConfig>(&bad).unwrap_err().to_string();
    assert!(e.contains("threshhold"), "{e}");
}

/// The secure profile's service configs parse and validate, every one a client of the router with its own
/// identity and no multicast.
#[test]
fn secure_service_configs_load() {
    let check = |z: &temu_runtime::ZenohConfig, cn: &str| {
        assert_eq!(z.mode, Some(temu_runtime::Mode::Client), "{cn}: only the router listens");
        assert_eq!(z.multicast_scouting, Some(false), "{cn}");
        assert_eq!(z.listen, Some(vec![]), "{cn}");
        let tls = z.tls.as_ref().unwrap_or_else(|| panic!("{cn}: no TLS identity"));
        assert!(tls.cert.ends_with(format!("{cn}/cert.pem")), "{cn}: {tls:?}");
    };
    let w: temu_windower::WindowerConfig = temu_runtime::load_toml(&deploy("secure/config/window.toml")).unwrap();
    check(&w.zenoh, "temu-window");
    let i: temu_infer::InferConfig = temu_runtime::load_toml(&deploy("secure/config/infer.toml")).unwrap();
    i.validate().unwrap();
    check(&i.zenoh, "temu-infer");
    let m: temu_metrics::MetricsConfig = temu_runtime::load_toml(&deploy("secure/config/metrics.toml")).unwrap();
    m.validate().unwrap();
    assert_eq!(m.prometheus.as_deref(), Some("127.0.0.1:9464"));
    check(&m.zenoh, "temu-metrics");
    let r: temu_recorder::RecorderConfig = temu_runtime::load_toml(&deploy("secure/config/recorder.toml")).unwrap();
    r.validate().unwrap();
    check(&r.zenoh, "temu-recorder");
    let g: temu_ingest::IngestConfig = temu_runtime::load_toml(&deploy("secure/config/ingest-r0.toml")).unwrap();
    g.validate().unwrap();
    check(&g.zenoh, "temu-ingest-r0");
}

/// deploy/secure/router.json5 is what `temu certs --robot r0 --robot r1 --router-host router.lab` writes
/// (paths under /etc/temu/fleet), and Zenoh accepts it.
#[test]
fn secure_router_config_is_what_temu_certs_writes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fleet");
    temu_tests::procs::temu_ok(&["certs", "--out", out.to_str().unwrap(), "--robot", "r0", "--robot", "r1", "--router-host", "router.lab"]);
    let made = std::fs::read_to_string(out.join("router.json5")).unwrap().replace(out.to_str().unwrap(), "/etc/temu/fleet");
    let made: serde_json::Value = serde_json::from_str(&made).unwrap();
    let shipped: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(deploy("secure/router.json5")).unwrap()).unwrap();
    assert_eq!(made, shipped, "regenerate deploy/secure/router.json5 with temu certs");
    zenoh::Config::from_file(out.join("router.json5")).unwrap();
}

/// The secure profile's systemd units pass `systemd-analyze verify` with the binary they name present.
#[test]
fn secure_systemd_units_verify() {
    if std::process::Command::new("systemd-analyze").arg("--version").output().is_err() {
        assert!(std::env::var("CI").as_deref() != Ok("true"), "systemd-analyze is missing on CI");
        eprintln!("skipped: systemd-analyze is not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let bin = temu_tests::procs::temu_bin();
    let mut units = Vec::new();
    for e in std::fs::read_dir(deploy("secure/systemd")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_str().unwrap().replace("@.service", "@r0.service");
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("User=temu") && text.contains("NoNewPrivileges=yes") && text.contains("ProtectSystem=strict"), "{name}");
        let dest = dir.path().join(&name);
        std::fs::write(&dest, text.replace("/usr/local/bin/temu", bin.to_str().unwrap())).unwrap();
        if name.contains('@') {
            // A template is verified through an instance; the template file itself must exist beside it.
            std::fs::write(dir.path().join(p.file_name().unwrap()), std::fs::read_to_string(&dest).unwrap()).unwrap();
        }
        units.push(dest);
    }
    assert!(units.len() >= 6);
    let out = std::process::Command::new("systemd-analyze").arg("verify").args(&units).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "systemd-analyze verify failed:\n{err}");
}

/// The shipped router unit listens on the Unix socket that the serving services' configs connect to (and on TCP
/// for the robots and the recorder); the zenohd config listens on the same two.
#[test]
fn services_on_the_routers_host_connect_to_the_socket_it_listens_on() {
    let unit = std::fs::read_to_string(deploy("systemd/temu-router.service")).unwrap();
    let exec = unit.lines().find_map(|l| l.strip_prefix("ExecStart=")).expect("ExecStart");
    let args: Vec<&str> = exec.split_whitespace().collect();
    let listen: Vec<&str> = args.windows(2).filter(|w| w[0] == "--listen").map(|w| w[1]).collect();
    let unix = *listen.iter().find(|e| e.starts_with("unixsock-stream/")).expect("a Unix socket listener");
    assert!(listen.iter().any(|e| e.starts_with("tcp/")), "a TCP listener for the robots: {listen:?}");
    let dir = unix.trim_start_matches("unixsock-stream/").rsplit_once('/').unwrap().0;
    assert_eq!(dir, "/run/temu");
    assert!(unit.lines().any(|l| l == "RuntimeDirectory=temu"), "the unit makes {dir}");
    let z = zenoh::Config::from_file(deploy("zenoh/router.json5")).unwrap();
    let zl = z.get_json("listen/endpoints").unwrap();
    assert!(zl.contains(unix) && zl.contains("tcp/0.0.0.0:7447"), "zenohd listens on {zl}");
    let connects = |z: &temu_runtime::ZenohConfig| z.connect.clone().unwrap_or_default();
    let w: temu_windower::WindowerConfig = temu_runtime::load_toml(&deploy("config/window.toml")).unwrap();
    let wo: temu_windower::WindowerConfig = temu_runtime::load_toml(&deploy("config/window-onset.toml")).unwrap();
    let i: temu_infer::InferConfig = temu_runtime::load_toml(&deploy("config/infer.toml")).unwrap();
    let io: temu_infer::InferConfig = temu_runtime::load_toml(&deploy("config/infer-onset.toml")).unwrap();
    let m: temu_metrics::MetricsConfig = temu_runtime::load_toml(&deploy("config/metrics.toml")).unwrap();
    let r: temu_recorder::RecorderConfig = temu_runtime::load_toml(&deploy("config/recorder.toml")).unwrap();
    for (name, c) in [
        ("window", connects(&w.zenoh)),
        ("window-onset", connects(&wo.zenoh)),
        ("infer", connects(&i.zenoh)),
        ("infer-onset", connects(&io.zenoh)),
        ("metrics", connects(&m.zenoh)),
    ] {
        assert_eq!(c, vec![unix.to_string()], "{name}");
    }
    // The recorder takes bulk, which loopback TCP carries faster (BENCHMARKS.md): it connects over TCP.
    assert!(connects(&r.zenoh).iter().all(|e| e.starts_with("tcp/")), "recorder: {:?}", r.zenoh.connect);
}
