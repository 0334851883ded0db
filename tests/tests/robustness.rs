//! Unattended operation, with real processes, real Zenoh and the shipped
//! model:
//!
//! - a robot's ingest is SIGKILLed and started again (its clock and seqs
//!   start again at 0) while windowing and inference keep running: that
//!   robot's predictions resume within 5 s, the other robot never misses a
//!   window, and the reset is counted; then one sample stamped an hour ahead
//!   is refused and counted and changes nothing;
//! - a robot flooding the pipeline at 10× its rate does not cost another
//!   robot a single prediction;
//! - `temu router` SIGKILLed and started again on the same endpoint: every
//!   service reconnects and predictions resume within 10 s, no service
//!   restarted.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use temu_runtime::supervise::Signal;
use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::inference::Prediction;
use temu_schemas::keys::{self, Topic};
use temu_schemas::{wire, ForceTorque, Header, Message, Stream};
use temu_tests::procs::{client_args, default_model, router, temu_ok, wait_services, Proc};

/// The seeds' hop.
const HOP_NS: i64 = 250_000_000;

/// One pipeline at a time: each runs several services on the 2-core machine.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn s(x: &str) -> String {
    x.to_string()
}

fn ingest_args(port: u16, robot: u64, rate: f64) -> Vec<String> {
    let mut v = vec![
        s("ingest"),
        s("--robots"),
        s("1"),
        s("--first-robot"),
        robot.to_string(),
        s("--seed"),
        s("11"),
        s("--episodes"),
        s("1000"),
        s("--rate"),
        rate.to_string(),
        s("--await-subscribers"),
        s("10"),
    ];
    v.extend(client_args(port));
    v
}

struct Pipeline {
    _router: Proc,
    port: u16,
    window: Proc,
    infer: Proc,
    session: zenoh::Session,
    preds: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    logs: std::path::PathBuf,
    _dir: tempfile::TempDir,
}

async fn pipeline(infer_extra: &[&str]) -> Pipeline {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let (router, port) = router(&logs);
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, temu_ok(&["model", "spec", default_model().to_str().unwrap()]).stdout).unwrap();
    let mut w = vec![s("window"), s("--spec"), spec.display().to_string()];
    w.extend(client_args(port));
    let window = Proc::spawn("window", &logs, &w);
    let mut i = vec![s("infer"), s("--model"), default_model().display().to_string()];
    i.extend(infer_extra.iter().map(|x| s(x)));
    i.extend(client_args(port));
    let infer = Proc::spawn("infer", &logs, &i);
    let session = ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client).open().await.unwrap();
    let preds = session.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).await.unwrap();
    wait_services(&session, &["window", "infer"], Duration::from_secs(60)).await;
    Pipeline { _router: router, port, window, infer, session, preds, logs, _dir: dir }
}

impl Pipeline {
    /// The next prediction (panics after `timeout` without one).
    async fn next(&self, timeout: Duration) -> Prediction {
        let sample = tokio::time::timeout(timeout, self.preds.recv_async())
            .await
            .unwrap_or_else(|_| {
                for e in std::fs::read_dir(&self.logs).unwrap() {
                    let p = e.unwrap().path();
                    let t = std::fs::read_to_string(&p).unwrap_or_default();
                    let tail: Vec<&str> = t.lines().rev().take(25).collect();
                    eprintln!("==== {}\n{}", p.display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n"));
                }
                panic!("no prediction for {timeout:?}")
            })
            .unwrap();
        Prediction::from_json(&sample.payload().to_bytes()).unwrap()
    }
}

/// Window ends of one robot must be consecutive hops: no window lost.
fn assert_every_hop(robot: &str, ends: &[i64]) {
    assert!(ends.len() > 8, "{robot}: only {} predictions", ends.len());
    for p in ends.windows(2) {
        assert_eq!(p[1] - p[0], HOP_NS, "{robot}: a window is missing between {} and {} (ends {ends:?})", p[0], p[1]);
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_restarted_robot_resumes_and_a_wild_stamp_changes_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let p = pipeline(&[]).await;
    let r0 = Proc::spawn("ingest-r0", &p.logs, &ingest_args(p.port, 0, 2.0));
    let _r1 = Proc::spawn("ingest-r1", &p.logs, &ingest_args(p.port, 1, 2.0));
    let mut ends: BTreeMap<String, Vec<i64>> = BTreeMap::new();
    // Both robots well into their run (12 s of sensor time: longer than a window).
    while ends.values().filter(|e| e.last().is_some_and(|&t| t > 12_000_000_000)).count() < 2 {
        let pr = p.next(Duration::from_secs(60)).await;
        ends.entry(pr.robot.clone()).or_default().push(pr.window_end_ns);
    }
    let before = *ends["r0"].last().unwrap();

    // SIGKILL r0's ingest and start it again: its clock starts at 0 again.
    r0.0.signal(Signal::SIGKILL).unwrap();
    drop(r0);
    let restarted = Instant::now();
    let _r0b = Proc::spawn("ingest-r0-again", &p.logs, &ingest_args(p.port, 0, 2.0));
    let mut r1_after: Vec<i64> = ends["r1"].clone();
    let resumed = loop {
        let pr = p.next(Duration::from_secs(30)).await;
        if pr.robot == "r1" {
            r1_after.push(pr.window_end_ns);
        } else if pr.window_end_ns < before - 2_000_000_000 {
            break restarted.elapsed();
        }
        assert!(restarted.elapsed() < Duration::from_secs(30), "r0 never resumed");
    };
    assert!(resumed < Duration::from_secs(5), "r0's predictions resumed after {resumed:?}");
    println!("r0's ingest restarted: its predictions resumed after {resumed:?}");

    // r0 keeps going on its new clock, while one F/T sample stamped an hour ahead arrives.
    let wild = Message::ForceTorque(ForceTorque {
        header: Header { stamp_ns: before + 3_600_000_000_000, seq: 1 << 40 },
        force: [0.0, 0.0, 1.0],
        torque: [0.0; 3],
    });
    p.session.put(keys::key(&temu_tests::robot("r0"), Topic::Stream(Stream::ForceTorque)), wire::encode(&wild)).await.unwrap();
    let mut r0_after = Vec::new();
    while r0_after.len() < 24 {
        let pr = p.next(Duration::from_secs(30)).await;
        assert!(pr.window_end_ns < before + 60_000_000_000, "a window followed the wild stamp: {pr:?}");
        if pr.robot == "r0" {
            r0_after.push(pr.window_end_ns);
        } else {
            r1_after.push(pr.window_end_ns);
        }
    }
    assert_every_hop("r0 after its restart", &r0_after);
    assert_every_hop("r1, through r0's restart", &r1_after);

    let wlog = p.window.stop(Duration::from_secs(30));
    assert!(wlog.contains("1 clock resets, 1 samples refused as ahead"), "{wlog}");
    assert!(wlog.contains("the robot's clock jumped"), "the reset is logged:\n{wlog}");
    let ilog = p.infer.stop(Duration::from_secs(30));
    assert!(!ilog.contains(" 0 stream restarts"), "inference counted r0's restart:\n{ilog}");
    p.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_flooding_robot_costs_another_robot_nothing() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    // A short per-robot inference queue, so that a flood would show.
    let p = pipeline(&["--queue", "4"]).await;
    let _calm = Proc::spawn("ingest-calm", &p.logs, &ingest_args(p.port, 0, 1.0));
    let _flood = Proc::spawn("ingest-flood", &p.logs, &ingest_args(p.port, 1, 10.0));
    let mut ends: BTreeMap<String, Vec<i64>> = BTreeMap::new();
    let start = Instant::now();
    // 12 s of the calm robot's sensor time; the flood makes 10× as many windows meanwhile.
    while ends.get("r0").is_none_or(|e| e.len() < 48) {
        let pr = p.next(Duration::from_secs(60)).await;
        ends.entry(pr.robot.clone()).or_default().push(pr.window_end_ns);
        assert!(start.elapsed() < Duration::from_secs(120), "too slow: {:?}", ends.iter().map(|(r, e)| (r, e.len())).collect::<Vec<_>>());
    }
    let flood = ends.get("r1").map_or(0, Vec::len);
    assert!(flood >= 5 * ends["r0"].len(), "the flooding robot flooded: {flood} windows vs {}", ends["r0"].len());
    assert_every_hop("the calm robot", &ends["r0"]);
    println!("flood: {flood} windows of the flooding robot while the calm one got all {} of its hops", ends["r0"].len());
    p.window.stop(Duration::from_secs(30));
    let ilog = p.infer.stop(Duration::from_secs(30));
    assert!(!ilog.contains("\"r0\""), "the calm robot lost no window in the queue:\n{ilog}");
    println!("{}", ilog.lines().filter(|l| l.contains("queue drops by robot")).collect::<Vec<_>>().join("\n"));
    p.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn predictions_resume_after_the_router_restarts() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut p = pipeline(&[]).await;
    let _ingest = Proc::spawn("ingest", &p.logs, &ingest_args(p.port, 0, 1.0));
    for _ in 0..8 {
        p.next(Duration::from_secs(60)).await;
    }
    // SIGKILL the router; start a new one on the same port.
    p._router.0.signal(Signal::SIGKILL).unwrap();
    // Its port is free only once it is gone: reap it (a killed process's exit is an error here) before the
    // new router binds the same endpoint, else the new one can find the port still in use and exit.
    let _ = p._router.0.wait(Duration::from_secs(10));
    p._router = Proc::spawn("router-again", &p.logs, &[s("router"), s("--listen"), format!("tcp/127.0.0.1:{}", p.port), s("--no-multicast")]);
    let restarted = Instant::now();
    // Drain what was in flight, then wait for predictions made after the restart.
    let mut fresh = 0;
    while fresh < 4 {
        let pr = p.next(Duration::from_secs(30)).await;
        if pr.timing.sample_rx_unix_ns.is_some_and(|t| t > temu_schemas::inference::unix_now_ns() - restarted.elapsed().as_nanos() as i64) {
            fresh += 1;
        }
    }
    let took = restarted.elapsed();
    assert!(took < Duration::from_secs(10), "predictions resumed {took:?} after the router restarted");
    println!("router restarted: predictions resumed after {took:?}");
    assert!(p.window.alive() && p.infer.alive(), "no service restarted");
    p.window.stop(Duration::from_secs(30));
    p.infer.stop(Duration::from_secs(30));
    p.session.close().await.unwrap();
}
