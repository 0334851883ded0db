//! Bad setups of the inference service give clear errors, never a panic:
//! a missing or wrong ONNX Runtime library, a missing or corrupt model, a
//! windowing service with another spec, no windowing service at all. And
//! `temu alerts` prints what arrives.

use std::process::Command;
use std::time::Duration;

use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::keys::{self, Topic};
use temu_tests::procs::{client_args, default_model, repo_root, router, temu_bin, Proc};

fn temu(args: &[&str]) -> (bool, String) {
    let o = Command::new(temu_bin()).args(args).current_dir(repo_root()).env("RUST_LOG", "warn").output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(!text.contains("panicked"), "{args:?} panicked:\n{text}");
    (o.status.success(), text)
}

#[test]
fn missing_or_wrong_onnx_runtime_library_is_a_clear_error() {
    let model = default_model();
    let m = model.to_str().unwrap();
    let (ok, out) = temu(&["model", "info", m, "--ort-lib", "/nonexistent/libonnxruntime.so.1.31.1"]);
    assert!(!ok && out.contains("does not exist"), "{out}");
    // A real shared library that is not ONNX Runtime.
    let libz = ["/lib/x86_64-linux-gnu/libz.so.1", "/usr/lib/x86_64-linux-gnu/libz.so.1", "/lib64/libz.so.1"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists());
    if let Some(libz) = libz {
        let (ok, out) = temu(&["model", "info", m, "--ort-lib", libz]);
        assert!(!ok && out.contains("loading ONNX Runtime from"), "{out}");
    }
    // Not a library at all.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("libonnxruntime.so.1.31.1");
    std::fs::write(&junk, b"not an ELF file").unwrap();
    let (ok, out) = temu(&["model", "info", m, "--ort-lib", junk.to_str().unwrap()]);
    assert!(!ok && out.contains("loading ONNX Runtime from"), "{out}");
    // The found library works.
    let (ok, out) = temu(&["model", "info", m]);
    assert!(ok && out.contains("temu-default-bottleneck@") && out.contains("libonnxruntime.so.1.31"), "{out}");
    assert!(out.contains("task       predictive (windows on window, alerts on alert/slip)"), "{out}");
    // The slip-onset model says its task and its threshold.
    let onset = temu_tests::procs::onset_model();
    let (ok, out) = temu(&["model", "info", onset.to_str().unwrap()]);
    assert!(ok && out.contains("task       onset (windows on window/onset, alerts on alert/slipping)") && out.contains("threshold  0."), "{out}");
}

#[test]
fn missing_or_corrupt_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, out) = temu(&["infer", "--model", dir.path().join("nope.onnx").to_str().unwrap()]);
    assert!(!ok && out.contains("does not exist"), "{out}");
    let bad = dir.path().join("bad.onnx");
    std::fs::write(&bad, b"\x08\x07garbage").unwrap();
    let (ok, out) = temu(&["model", "info", bad.to_str().unwrap()]);
    assert!(!ok && out.contains("ONNX Runtime refused it"), "{out}");
    let empty = dir.path().join("empty.onnx");
    std::fs::write(&empty, b"").unwrap();
    let (ok, out) = temu(&["model", "info", empty.to_str().unwrap()]);
    assert!(!ok && out.contains("empty"), "{out}");
    // Truncated: half of the real model.
    let bytes = std::fs::read(default_model()).unwrap();
    let half = dir.path().join("half.onnx");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let (ok, out) = temu(&["model", "info", half.to_str().unwrap()]);
    assert!(!ok && out.contains("model"), "{out}");
    // Bad config values name the key.
    let cfg = dir.path().join("infer.toml");
    std::fs::write(&cfg, "[alert]\nthreshold = 1.5\n").unwrap();
    let (ok, out) = temu(&["infer", "--config", cfg.to_str().unwrap()]);
    assert!(!ok && out.contains("threshold"), "{out}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_windowing_service_with_another_spec_or_none_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let (router, port) = router(&logs);
    let mut args = vec!["infer".to_string(), "--model".into(), default_model().display().to_string()];
    args.extend(client_args(port));
    // Nobody serves a spec: refused after the timeout (short, from the config).
    let cfg = dir.path().join("infer.toml");
    std::fs::write(&cfg, "spec_timeout_ms = 1500\n").unwrap();
    let mut a = args.clone();
    a.extend(["--config".into(), cfg.display().to_string()]);
    let o = Command::new(temu_bin()).args(&a).current_dir(repo_root()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no windowing service answered"), "{err}");
    // A windower with the seeds' default spec (not the model's, which has normalisation).
    let mut w = vec!["window".to_string()];
    w.extend(client_args(port));
    let window = Proc::spawn("window", &logs, &w);
    std::thread::sleep(Duration::from_secs(1));
    let o = Command::new(temu_bin()).args(&args).current_dir(repo_root()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("uses window spec") && err.contains("temu model spec"), "{err}");
    window.stop(Duration::from_secs(20));
    // `temu alerts` prints an alert published on a robot's key.
    let mut al = vec!["alerts".to_string(), "--count".into(), "1".into()];
    al.extend(client_args(port));
    let mut alerts = Proc::spawn("alerts", &logs, &al);
    let mut c = ZenohConfig::loopback(None, &[port]);
    c.mode = Some(Mode::Client);
    let s = c.open().await.unwrap();
    let alert = r#"{"format":"temu-slip-alert","version":1,"robot":"r4","episode":2,"window_end_ns":7250000000,"p_slip":0.93,"threshold":0.7,"consecutive":3,"model":"m@1#0","degraded":["rgb"],"latency_ms":6.5,"timing":{"sample_stamp_ns":0,"sample_rx_unix_ns":1,"window_tx_unix_ns":2,"window_rx_unix_ns":3,"infer_start_unix_ns":4,"infer_end_unix_ns":5,"batch_size":1},"published_unix_ns":6}"#;
    let key = keys::key(&temu_tests::robot("r4"), Topic::SlipAlert);
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while alerts.alive() {
        assert!(std::time::Instant::now() < deadline, "temu alerts never got the alert");
        s.put(&key, alert).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let log = alerts.wait(Duration::from_secs(5));
    assert!(log.contains("SLIP ALERT  robot r4") && log.contains("p_slip 0.930") && log.contains("DEGRADED: rgb"), "{log}");
    s.close().await.unwrap();
    router.stop(Duration::from_secs(10));
}
