//! The windowing service over real Zenoh sessions (loopback TCP, no
//! multicast): a dead sensor yields windows with that modality masked, not a
//! stall; malformed payloads are counted and never fatal.

use std::time::Duration;

use temu_runtime::{free_port, ServiceContext, Shutdown, ZenohConfig};
use temu_schemas::keys::{self, Topic};
use temu_schemas::window::{decode_window, WindowSpec};
use temu_schemas::{wire, Message, Stream};
use temu_window::Streamer;
use temu_windower::{run, WindowerConfig};

fn short_spec() -> WindowSpec {
    let mut spec = WindowSpec::seeds_default();
    spec.timestep_ns = 250_000_000;
    spec.timesteps = 4;
    spec.hop_ns = 250_000_000;
    spec.lateness_ns = 100_000_000;
    spec.history_ns = 2_000_000_000;
    spec
}

/// A windowing service with `short_spec` connected to an in-process hub, and
/// a subscriber of every window on the hub.
struct Running {
    hub: zenoh::Session,
    windows: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    trigger: temu_runtime::ShutdownTrigger,
    service: tokio::task::JoinHandle<anyhow::Result<temu_windower::WindowerSummary>>,
    spec: WindowSpec,
    _dir: tempfile::TempDir,
}

async fn start() -> Running {
    let dir = tempfile::tempdir().unwrap();
    let spec_path = dir.path().join("spec.json");
    let spec = short_spec();
    std::fs::write(&spec_path, spec.to_json()).unwrap();
    let port = free_port().unwrap();
    let hub = ZenohConfig::loopback(Some(port), &[]).open().await.unwrap();
    let windows = hub
        .declare_subscriber(keys::topic_selector(None, Topic::Window))
        .with(zenoh::handlers::FifoChannel::new(4096))
        .await
        .unwrap();
    let zenoh = ZenohConfig::loopback(None, &[port]);
    let cfg = WindowerConfig { zenoh: zenoh.clone(), spec: Some(spec_path), ..Default::default() };
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start("window", Some("test"), &zenoh, shutdown).await.unwrap();
    let service = tokio::spawn(async move {
        let r = run(cfg, &ctx).await;
        ctx.close().await.unwrap();
        r
    });

    Running { hub, windows, trigger, service, spec, _dir: dir }
}

/// Lossless publishers of every stream of `robot` on the hub, once the
/// service's subscription to `first` matches.
async fn publishers(
    hub: &zenoh::Session,
    robot: &keys::RobotId,
    first: Stream,
) -> std::collections::BTreeMap<Stream, zenoh::pubsub::Publisher<'static>> {
    let mut pubs = std::collections::BTreeMap::new();
    for s in Stream::ALL {
        let p = temu_runtime::qos::declare_stream_publisher(hub, robot, s, temu_runtime::qos::QosProfile::Lossless)
            .await
            .unwrap();
        pubs.insert(s, p);
    }
    for _ in 0..400 {
        if pubs[&first].matching_status().await.unwrap().matching() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    pubs
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn dead_tactile_sensor_masks_tactile_and_malformed_input_is_counted() {
    let Running { hub, windows, trigger, service, spec, _dir } = start().await;

    // One simulated episode of robot r3 with the tactile sensor unplugged.
    let robot = keys::RobotId::new("r3").unwrap();
    let msgs: Vec<_> = temu_tests::simulate(&temu_tests::short_sim(), 2, 3, 1)
        .into_iter()
        .filter(|m| m.stream() != Stream::Tactile)
        .collect();
    let pubs = publishers(&hub, &robot, Stream::ForceTorque).await;
    // Garbage and a wrong-stream message on sensor keys first.
    pubs[&Stream::ForceTorque].put(vec![7u8; 11]).await.unwrap();
    let joint = msgs.iter().find(|m| m.stream() == Stream::Joints).unwrap();
    pubs[&Stream::Gripper].put(wire::encode(joint)).await.unwrap();
    for m in &msgs {
        pubs[&m.stream()].put(wire::encode(m)).await.unwrap();
    }
    let span_ns = msgs.last().unwrap().header().stamp_ns - msgs[0].header().stamp_ns;
    let expected = (span_ns - spec.lateness_ns) / spec.hop_ns - 1;
    let mut got = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while (got.len() as i64) < expected {
        let s = tokio::time::timeout_at(deadline, windows.recv_async()).await.expect("windows keep coming").unwrap();
        assert_eq!(keys::parse(s.key_expr().as_str()).unwrap(), (robot.clone(), Topic::Window));
        got.push(decode_window(&s.payload().to_bytes()).unwrap());
    }
    assert!(expected >= 5 && got.len() as i64 >= expected, "{} windows of {expected}", got.len());
    trigger.trigger();
    let summary = service.await.unwrap().unwrap();
    assert!(summary.dropped >= 2, "malformed inputs counted: {summary:?}");
    assert_eq!(summary.robots, 1);
    for w in &got {
        assert_eq!(w.spec_id, spec.id());
        let tactile = w.input("tactile").unwrap();
        assert!(tactile.mask.iter().all(|m| *m == 0), "dead tactile sensor is masked");
        assert!(tactile.values().iter().all(|v| *v == 0.0));
        assert!(!w.reference_found || tactile.mask.iter().all(|m| *m == 0));
    }
    // The other modalities carry data once the window is inside the episode.
    let last = got.last().unwrap();
    assert!(last.input("ft").unwrap().mask.iter().all(|m| *m == 1));
    assert!(last.input("proprio").unwrap().mask.iter().all(|m| *m == 1));
    let ends: Vec<i64> = got.iter().map(|w| w.end_ns).collect();
    assert!(ends.windows(2).all(|e| e[1] - e[0] == spec.hop_ns), "one window per hop, in order: {ends:?}");
    hub.close().await.unwrap();
}

#[test]
fn bad_configs_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.json");
    std::fs::write(&p, "{\"format\": \"temu-window-spec\"}").unwrap();
    let cfg = WindowerConfig { spec: Some(p), ..Default::default() };
    let e = format!("{:#}", cfg.load_spec().unwrap_err());
    assert!(e.contains("bad.json"), "{e}");
    let cfg = WindowerConfig { spec: Some(dir.path().join("missing.json")), ..Default::default() };
    assert!(format!("{:#}", cfg.load_spec().unwrap_err()).contains("missing.json"));
    assert!(WindowerConfig { max_robots: 0, ..Default::default() }.validate().is_err());
}

/// JPEG frames are decoded by the service; one that does not decode is
/// counted and the windows are those of the stream without it (its slots
/// masked or filled by its neighbours, as for a frame never sent), and the
/// service goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn jpeg_frames_are_decoded_and_a_corrupt_one_is_counted_and_masked() {
    let Running { hub, windows, trigger, service, spec, _dir } = start().await;
    let robot = keys::RobotId::new("r4").unwrap();
    let mut msgs: Vec<Message> = temu_tests::simulate(&temu_tests::short_sim(), 2, 4, 1);
    for m in &mut msgs {
        temu_window::image::encode_message(m, 90);
    }
    // The main camera's frame nearest the middle of the episode: its JPEG cut short.
    let mid = msgs.last().unwrap().header().stamp_ns / 2;
    let bad = msgs
        .iter()
        .enumerate()
        .filter(|(_, m)| m.stream() == Stream::Rgb)
        .min_by_key(|(_, m)| (m.header().stamp_ns - mid).abs())
        .map(|(i, _)| i)
        .unwrap();
    if let Message::Rgb(f) = &mut msgs[bad] {
        f.data.truncate(f.data.len() / 3);
    }
    let pubs = publishers(&hub, &robot, Stream::Rgb).await;
    // Paced in real time, as a robot sends them (unpaced, Zenoh's priority queues would reorder the
    // streams by more than the lateness bound).
    let t0 = tokio::time::Instant::now();
    let s0 = msgs[0].header().stamp_ns;
    for m in &msgs {
        tokio::time::sleep_until(t0 + Duration::from_nanos((m.header().stamp_ns - s0) as u64)).await;
        pubs[&m.stream()].put(wire::encode(m)).await.unwrap();
    }
    // Offline: the same stream without the corrupt frame, streamed the same way.
    let without: Vec<Message> = msgs.iter().enumerate().filter(|(i, _)| *i != bad).map(|(_, m)| m.clone()).collect();
    let mut offline = Streamer::new(spec.clone()).unwrap();
    let mut want = Vec::new();
    for m in &without {
        offline.push(m, &mut want);
    }
    assert!(want.len() >= 6, "{}", want.len());
    let mut got = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while got.len() < want.len() {
        let s = tokio::time::timeout_at(deadline, windows.recv_async()).await.expect("windows keep coming").unwrap();
        got.push(decode_window(&s.payload().to_bytes()).unwrap());
    }
    trigger.trigger();
    let summary = service.await.unwrap().unwrap();
    assert_eq!(summary.dropped, 1, "the corrupt frame, counted: {summary:?}");
    let bad_stamp = msgs[bad].header().stamp_ns;
    let mut around_bad = 0;
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g.end_ns, w.end_ns);
        assert_eq!(g, w, "window {} is the one without the corrupt frame", g.end_ns);
        around_bad += usize::from(g.end_ns > bad_stamp && g.end_ns - spec.span_ns() <= bad_stamp);
        // JPEG pixels reached the tensors.
        let rgb = g.input("rgb").unwrap();
        assert!(rgb.mask.iter().any(|m| *m == 1) && rgb.values().iter().any(|v| *v > 0.0));
    }
    assert!(around_bad >= 3, "{around_bad} windows span the corrupt frame");
    hub.close().await.unwrap();
}
