//! Windows over Zenoh shared memory and over TCP are the same windows.
//!
//! Real processes: `temu router`, `temu window` (shared memory on, its
//! default) and `temu replay` of a simulated archive, all on loopback TCP.
//! Two subscribers in this process take every window: one session with
//! shared memory on (it gets each window as a reference into the windowing
//! service's pool, through the router), one with it off (what a subscriber
//! on another host is to Zenoh: it gets the bytes over TCP). Both get every
//! window, byte for byte the same, in the same order; the windowing service
//! reports every window sent from shared memory and none from the heap.

use std::time::Duration;

use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::keys::{self, Topic};
use temu_schemas::window::{decode_window, DType};
use temu_tests::procs::{client_args, router, temu_ok, wait_services, Proc};

fn s(x: &str) -> String {
    x.to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn shared_memory_and_tcp_deliver_identical_windows() {
    let dir = tempfile::tempdir().unwrap();
    let archive = dir.path().join("archive");
    temu_ok(&["sim", "--robots", "1", "--episodes", "1", "--seed", "8", "--out", archive.to_str().unwrap()]);
    let logs = dir.path().join("logs");
    let (router, port) = router(&logs);
    let args = |mut v: Vec<String>| {
        v.extend(client_args(port));
        v
    };
    let window = Proc::spawn("window", &logs, &args(vec![s("window")]));
    let open = |shm: bool| {
        let mut c = ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client);
        c.shared_memory = Some(shm);
        c
    };
    let (local, remote) = (open(true).open().await.unwrap(), open(false).open().await.unwrap());
    let fifo = || zenoh::handlers::FifoChannel::new(1 << 12);
    let sel = keys::topic_selector(None, Topic::Window);
    let via_shm = local.declare_subscriber(sel.clone()).with(fifo()).await.unwrap();
    let via_tcp = remote.declare_subscriber(sel.clone()).with(fifo()).await.unwrap();
    wait_services(&local, &["window"], Duration::from_secs(60)).await;
    let mut replay = Proc::spawn("replay", &logs, &args(vec![s("replay"), archive.display().to_string(), s("--rate"), s("4"), s("--await-subscribers"), s("10")]));
    replay.wait(Duration::from_secs(120));
    // The windowing service emits the rest of the robot's windows on a clean stop.
    let log = window.stop(Duration::from_secs(30));

    let drain = |sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>| {
        let mut v = Vec::new();
        while let Ok(Some(s)) = sub.try_recv() {
            v.push(s);
        }
        v
    };
    // Every window put has reached both subscribers once the service has stopped
    // (its session closes after its last put; Zenoh keeps a link's order).
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    loop {
        a.extend(drain(&via_shm));
        b.extend(drain(&via_tcp));
        let summary = log.lines().find(|l| l.contains("windows of")).unwrap_or_default();
        let sent: Option<usize> = summary.split(" into ").nth(1).and_then(|r| r.split(' ').next()).and_then(|n| n.parse().ok());
        let sent = sent.unwrap_or_else(|| panic!("no window summary in the log:\n{log}"));
        if a.len() >= sent && b.len() >= sent {
            assert_eq!((a.len(), b.len()), (sent, sent), "each subscriber got each window once");
            break;
        }
        assert!(tokio::time::Instant::now() < deadline, "{} and {} of {sent} windows arrived\n{log}", a.len(), b.len());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(a.len() > 50, "{} windows", a.len());
    assert!(log.contains(&format!("{} windows of", a.len())) && log.contains(" 0 from the heap"), "every window from shared memory:\n{log}");
    for (x, y) in a.iter().zip(&b) {
        assert!(x.payload().as_shm().is_some(), "the local subscriber got a window as a shared-memory reference");
        assert!(y.payload().as_shm().is_none(), "the subscriber with shared memory off got bytes");
        assert_eq!(x.key_expr().as_str(), y.key_expr().as_str());
        let (bx, by) = (x.payload().to_bytes(), y.payload().to_bytes());
        assert_eq!(bx.as_ref(), by.as_ref(), "the same window bytes");
        assert_eq!(x.attachment().map(|t| t.to_bytes().into_owned()), y.attachment().map(|t| t.to_bytes().into_owned()));
        let w = decode_window(&bx).expect("a valid window");
        assert!(w.inputs.iter().filter(|i| i.name == "tactile" || i.name == "rgb").all(|i| i.data.dtype() == DType::U8));
    }
    let ends: Vec<i64> = a.iter().map(|x| decode_window(&x.payload().to_bytes()).unwrap().end_ns).collect();
    assert!(ends.windows(2).all(|p| p[0] < p[1]), "in order");
    drop(router);
}
