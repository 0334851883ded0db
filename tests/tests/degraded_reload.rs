//! Degraded mode and hot reload, with real processes and the shipped model:
//!
//! - the main camera is dead through an unstable episode (`temu ingest
//!   --mute rgb@…`): its slip alert comes, flagged `degraded: ["rgb"]`;
//! - the tactile stream dies mid-run (`--mute tactile@…`): the pipeline
//!   keeps predicting — one prediction per hop — flags `degraded:
//!   ["tactile"]` while it is gone, and recovers when it returns. (The
//!   shipped model predicts "stable" without tactile: see the README's
//!   degraded mode.)
//! - the model file is overwritten with garbage: the reload is rejected and
//!   the old model keeps serving; a reload query for a valid model is
//!   accepted; a reload query for the corrupt file is refused with a reason.

use std::time::Duration;

use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::inference::{Prediction, SlipAlert};
use temu_schemas::keys::{self, Topic};
use temu_tests::procs::{client_args, default_model, router, temu_bin, temu_ok, wait_services, Proc};

/// Tactile is gone from 28 s to 42 s (inside episode 1, stable; the camera is back by then).
const MUTE_FROM_S: f64 = 28.0;
const MUTE_TO_S: f64 = 42.0;
/// The main camera is gone through episode 0 (unstable, slip onset ≈ 10 s).
const RGB_DEAD_UNTIL_S: f64 = 22.0;

fn s(x: &str) -> String {
    x.to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn dead_tactile_sensor_degrades_and_a_corrupt_model_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let model = dir.path().join("model.onnx");
    std::fs::copy(default_model(), &model).unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, temu_ok(&["model", "spec", model.to_str().unwrap()]).stdout).unwrap();

    let (router, port) = router(&logs);
    let args = |mut v: Vec<String>| {
        v.extend(client_args(port));
        v
    };
    let window = Proc::spawn("window", &logs, &args(vec![s("window"), s("--spec"), spec.display().to_string()]));
    let infer = Proc::spawn("infer", &logs, &args(vec![s("infer"), s("--model"), model.display().to_string(), s("--instance"), s("t1")]));
    let mut cfg = ZenohConfig::loopback(None, &[port]);
    cfg.mode = Some(Mode::Client);
    let session = cfg.open().await.unwrap();
    let preds = session.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).await.unwrap();
    let alerts = session.declare_subscriber(keys::topic_selector(None, Topic::SlipAlert)).await.unwrap();
    wait_services(&session, &["window", "infer"], Duration::from_secs(60)).await;
    // Seed 7, robot r0: episode 0 is unstable (slip onset ≈ 10 s), episode 1 stable.
    // Episodes are ≈ 22 s; 3 of them at ×3 take ≈ 22 s.
    let mut ingest = Proc::spawn(
        "ingest",
        &logs,
        &args(vec![
            s("ingest"),
            s("--robots"),
            s("1"),
            s("--seed"),
            s("7"),
            s("--episodes"),
            s("3"),
            s("--rate"),
            s("3"),
            s("--mute"),
            format!("tactile@{MUTE_FROM_S}-{MUTE_TO_S}"),
            s("--mute"),
            format!("rgb@0-{RGB_DEAD_UNTIL_S}"),
            s("--await-subscribers"),
            s("10"),
        ]),
    );

    let mut predictions: Vec<Prediction> = Vec::new();
    let mut got_alerts: Vec<SlipAlert> = Vec::new();
    let mut corrupted = false;
    let mut ingest_done = false;
    let mut idle = tokio::time::Instant::now();
    loop {
        tokio::select! {
            p = preds.recv_async() => {
                predictions.push(Prediction::from_json(&p.unwrap().payload().to_bytes()).unwrap());
                idle = tokio::time::Instant::now();
            }
            a = alerts.recv_async() => {
                got_alerts.push(SlipAlert::from_json(&a.unwrap().payload().to_bytes()).unwrap());
                idle = tokio::time::Instant::now();
            }
            _ = tokio::time::sleep(Duration::from_millis(200)) => {
                if !ingest_done && !ingest.alive() {
                    ingest.wait(Duration::from_secs(1));
                    ingest_done = true;
                }
                if ingest_done && idle.elapsed() > Duration::from_secs(3) {
                    break;
                }
                assert!(idle.elapsed() < Duration::from_secs(60), "predictions stopped arriving");
            }
        }
        // Mid-run (sensor time ≈ 20 s), a bad deploy
        // overwrites the model file.
        if !corrupted && predictions.last().is_some_and(|p| p.window_end_ns > 20_000_000_000) {
            std::fs::write(&model, b"this is not an ONNX model").unwrap();
            corrupted = true;
        }
    }
    assert!(corrupted, "the run reached 20 s of sensor time");
    let first_model = predictions[0].model.clone();

    // Degraded while tactile was gone, recovered after.
    let span_ns = 9_000_000_000i64; // the model's window
    // A window is degraded once its newest 1 s timestep holds no tactile frame.
    let mut in_outage = 0;
    let rgb_back = RGB_DEAD_UNTIL_S + span_ns as f64 / 2e9 + 0.5;
    for p in &predictions {
        let end = p.window_end_ns as f64 / 1e9;
        if end > 1.25 && end <= RGB_DEAD_UNTIL_S {
            assert_eq!(p.degraded, vec!["rgb".to_string()], "window ending at {end} s, the camera dead: {p:?}");
        } else if end > MUTE_FROM_S + 1.25 && end <= MUTE_TO_S {
            assert_eq!(p.degraded, vec!["tactile".to_string()], "window ending at {end} s, during the outage: {p:?}");
            in_outage += 1;
        } else if (end >= rgb_back && end <= MUTE_FROM_S) || end >= MUTE_TO_S + span_ns as f64 / 2e9 + 0.5 {
            assert!(p.degraded.is_empty(), "window ending at {end} s, every stream present: {p:?}");
        }
        assert_eq!(p.model, first_model, "the corrupt model never served");
    }
    assert!(predictions.iter().any(|p| p.window_end_ns as f64 / 1e9 >= MUTE_TO_S + 5.0), "the run went past the recovery");
    // One prediction per 250 ms hop through the outage: it kept predicting.
    let expected = ((MUTE_TO_S - MUTE_FROM_S - 1.25) / 0.25) as usize;
    assert!(in_outage + 2 >= expected, "{in_outage} predictions during the outage, expected about {expected}");
    for a in &got_alerts {
        let end = a.window_end_ns as f64 / 1e9;
        if end > MUTE_FROM_S + 1.25 && end <= MUTE_TO_S {
            assert_eq!(a.degraded, vec!["tactile".to_string()], "{a:?}");
        }
    }
    println!(
        "{} predictions ({in_outage} in the outage), alerts at {:?}",
        predictions.len(),
        got_alerts.iter().map(|a| (a.window_end_ns as f64 / 1e9, a.degraded.clone())).collect::<Vec<_>>()
    );
    assert!(
        got_alerts.iter().any(|a| a.episode == Some(0) && a.degraded == vec!["rgb".to_string()]),
        "the unstable episode 0 raised its alert, flagged degraded, with the camera dead"
    );

    // Reload queries: the corrupt file is refused, a valid model is taken.
    let reload = |extra: &[&str]| {
        let mut a = vec![s("model"), s("reload"), s("--instance"), s("t1")];
        a.extend(extra.iter().map(|x| s(x)));
        a.extend(client_args(port));
        std::process::Command::new(temu_bin()).args(&a).env("RUST_LOG", "warn").output().unwrap()
    };
    let bad = reload(&[]);
    let out = String::from_utf8_lossy(&bad.stdout).to_string() + &String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && out.contains("rejected") && out.contains(&first_model), "{out}");
    // Only the models folder (here: the serving model's folder) can be loaded from.
    let outside = reload(&["--model", default_model().to_str().unwrap()]);
    let out = String::from_utf8_lossy(&outside.stdout).to_string() + &String::from_utf8_lossy(&outside.stderr);
    assert!(!outside.status.success() && out.contains("outside the models folder"), "{out}");
    let sneaky = dir.path().join("..").join(dir.path().file_name().unwrap()).join("good.onnx");
    let out = reload(&["--model", sneaky.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stdout).contains("`..` is not allowed"), "{out:?}");
    std::fs::copy(default_model(), dir.path().join("good.onnx")).unwrap();
    let good = reload(&["--model", dir.path().join("good.onnx").to_str().unwrap()]);
    let out = String::from_utf8_lossy(&good.stdout).to_string();
    assert!(good.status.success() && out.contains(&first_model), "{out}{}", String::from_utf8_lossy(&good.stderr));

    let log = infer.stop(Duration::from_secs(30));
    assert!(log.contains("rejected"), "the watcher's reload was rejected and logged:\n{log}");
    // The file watcher's and the query's rejections, then the accepted query.
    assert!(log.contains("1 reloads (2 rejected)"), "{log}");
    assert!(log.contains("reload refused"), "the out-of-folder requests never reached the model loader:\n{log}");
    window.stop(Duration::from_secs(30));
    session.close().await.unwrap();
    router.stop(Duration::from_secs(10));
}
