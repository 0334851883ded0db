//! The slip-onset model served beside today's keys, end to end as real
//! processes (router, `temu window --task onset` with the model's spec,
//! `temu infer` with the shipped onset model, `temu metrics`), fed by
//! `temu replay` of a simulated archive:
//!
//! - a window per tactile frame reaches inference on `window/onset`, a
//!   prediction per window goes out on `prediction/onset`;
//! - slip episodes raise `slipping` alerts on `alert/slipping`, in their own
//!   format, at frames after the ground-truth onset; nothing appears on
//!   `alert/slip` or `prediction` (today's consumers see nothing new);
//! - the metrics service records the onset → alert latency of the detected
//!   episodes and counts the alerts it got.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use temu_archive::Archive;
use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::inference::{Prediction, SlippingAlert};
use temu_schemas::keys::{self, Task, Topic};
use temu_tests::procs::{client_args, onset_model, router, temu_ok, wait_services, Proc};

const ROBOTS: u64 = 2;
const EPISODES: u64 = 4;
const SEED: u64 = 21;

fn s(x: &str) -> String {
    x.to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn slip_episodes_raise_slipping_alerts_whose_latency_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let archive = dir.path().join("archive");
    temu_ok(&["sim", "--robots", &ROBOTS.to_string(), "--episodes", &EPISODES.to_string(), "--seed", &SEED.to_string(), "--out", archive.to_str().unwrap()]);
    let spec = dir.path().join("onset-spec.json");
    std::fs::write(&spec, temu_ok(&["model", "spec", onset_model().to_str().unwrap()]).stdout).unwrap();
    let a = Archive::open(&archive).unwrap();
    // (robot, episode) → (slip onset, end of the stability phase) of the unstable episodes.
    let mut onsets: BTreeMap<(String, u64), (i64, i64)> = BTreeMap::new();
    for r in 0..ROBOTS {
        let robot = temu_tests::robot(&format!("r{r}"));
        for e in a.read_episodes(&robot).unwrap() {
            if let (Some(true), Some(o), Some(end)) = (e.unstable, e.slip_onset_ns, e.phase_start(temu_schemas::Phase::Retract)) {
                onsets.insert((robot.as_str().to_string(), e.episode), (o, end));
            }
        }
    }
    assert!(!onsets.is_empty(), "seed {SEED} has slip episodes");

    let logs = dir.path().join("logs");
    let (router, port) = router(&logs);
    let args = |mut v: Vec<String>| {
        v.extend(client_args(port));
        v
    };
    let window = Proc::spawn("window", &logs, &args(vec![s("window"), s("--spec"), spec.display().to_string(), s("--task"), s("onset")]));
    let summary = dir.path().join("summary.json");
    let metrics = Proc::spawn("metrics", &logs, &args(vec![s("metrics"), s("--summary"), summary.display().to_string(), s("--no-rerun"), s("--no-prometheus")]));
    let infer = Proc::spawn("infer", &logs, &args(vec![s("infer"), s("--model"), onset_model().display().to_string()]));
    let mut cfg = ZenohConfig::loopback(None, &[port]);
    cfg.mode = Some(Mode::Client);
    let session = cfg.open().await.unwrap();
    let fifo = || zenoh::handlers::FifoChannel::new(1 << 16);
    let preds = session.declare_subscriber(keys::topic_selector(None, Topic::OnsetPrediction)).with(fifo()).await.unwrap();
    let slipping = session.declare_subscriber(keys::topic_selector(None, Topic::SlippingAlert)).with(fifo()).await.unwrap();
    let windows = session.declare_subscriber(keys::topic_selector(None, Task::Onset.window_topic())).with(fifo()).await.unwrap();
    let today = session.declare_subscriber(keys::topic_selector(None, Topic::SlipAlert)).with(fifo()).await.unwrap();
    let today_preds = session.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).with(fifo()).await.unwrap();
    wait_services(&session, &["window", "infer", "metrics"], Duration::from_secs(60)).await;
    // Inference subscribes after loading its model: wait for its window subscription.
    let probe = session.declare_publisher(keys::key(&temu_tests::robot("r0"), Topic::OnsetWindow)).await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while !probe.matching_status().await.unwrap().matching() {
        assert!(tokio::time::Instant::now() < deadline, "inference never subscribed to onset windows");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    drop(probe);
    let mut replay = Proc::spawn("replay", &logs, &args(vec![s("replay"), archive.display().to_string(), s("--rate"), s("2"), s("--await-subscribers"), s("10")]));
    let (mut predictions, mut alerts, mut n_windows) = (Vec::new(), Vec::new(), 0usize);
    let mut idle_since = tokio::time::Instant::now();
    let mut replay_done = false;
    loop {
        tokio::select! {
            p = preds.recv_async() => {
                predictions.push(Prediction::from_json(&p.unwrap().payload().to_bytes()).expect("a valid onset prediction"));
                idle_since = tokio::time::Instant::now();
            }
            a = slipping.recv_async() => {
                alerts.push(SlippingAlert::from_json(&a.unwrap().payload().to_bytes()).expect("a valid slipping alert"));
                idle_since = tokio::time::Instant::now();
            }
            w = windows.recv_async() => {
                w.unwrap();
                n_windows += 1;
            }
            _ = tokio::time::sleep(Duration::from_millis(200)) => {
                if !replay_done && !replay.alive() {
                    replay.wait(Duration::from_secs(1));
                    replay_done = true;
                }
                if replay_done && idle_since.elapsed() > Duration::from_secs(3) {
                    break;
                }
                assert!(idle_since.elapsed() < Duration::from_secs(90), "the pipeline went quiet before the replay ended");
            }
        }
    }
    let infer_log = infer.stop(Duration::from_secs(30));
    let metrics_log = metrics.stop(Duration::from_secs(30));
    window.stop(Duration::from_secs(30));

    // A window per tactile frame (30 Hz, ~23 s episodes), each served.
    let frames: usize = (0..ROBOTS).map(|r| a.read_stream(&temu_tests::robot(&format!("r{r}")), temu_schemas::Stream::Tactile).unwrap().len()).sum();
    assert!(n_windows * 100 >= frames * 99, "{n_windows} onset windows for {frames} tactile frames");
    assert_eq!(predictions.len(), n_windows, "one onset prediction per window\n{infer_log}");
    for p in &predictions {
        assert!((0.0..=1.0).contains(&p.p_slip) && p.degraded.is_empty(), "{p:?}");
    }
    // Slipping alerts: their own key and format, on slip episodes after the onset; none on today's keys.
    assert!(today.try_recv().unwrap().is_none() && today_preds.try_recv().unwrap().is_none(), "nothing on alert/slip or prediction");
    let mut detected = BTreeSet::new();
    for al in &alerts {
        assert!(al.p_slipping >= al.threshold && al.frame_stamp_ns == al.window_end_ns - 1, "{al:?}");
        assert!(al.latency_ms.is_some_and(|l| l > 0.0), "{al:?}");
        let key = (al.robot.clone(), al.episode.expect("episode known"));
        if let Some((onset, end)) = onsets.get(&key) {
            if al.frame_stamp_ns >= *onset && al.frame_stamp_ns < *end {
                detected.insert(key);
            }
        }
    }
    println!("slipping alerts: {} ({} of {} slip episodes detected during the slip)", alerts.len(), detected.len(), onsets.len());
    assert!(!detected.is_empty(), "no slip episode detected: {alerts:?}");
    // The metrics service recorded the onset → alert latency of each detected episode.
    let sm: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(sm["slipping_alerts"], alerts.len() as u64, "{sm}");
    let on = &sm["onset"];
    assert_eq!(on["unstable_episodes"], onsets.len() as u64, "{sm}");
    assert_eq!(on["detected"], detected.len() as u64, "{sm}");
    assert_eq!(on["onset_to_alert_ms"]["n"], detected.len() as u64, "{sm}");
    assert!(on["onset_to_alert_ms"]["p50"].as_f64().unwrap() > 0.0, "{sm}");
    assert!(metrics_log.contains("slip onset (slipping alerts"), "metrics prints the onset table:\n{metrics_log}");
    session.close().await.unwrap();
    router.stop(Duration::from_secs(10));
}
