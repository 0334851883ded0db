//! The recorder over real Zenoh sessions on loopback TCP: what it writes is
//! what was published, rotation keeps every segment whole, and malformed
//! payloads are counted, never written.

use std::time::Duration;

use temu_archive::{repair, Archive};
use temu_recorder::{run, RecorderConfig};
use temu_runtime::{free_port, ServiceContext, Shutdown, ZenohConfig};
use temu_schemas::keys::{self, RobotId};
use temu_schemas::{wire, Message, Stream};

fn episodes(robot: u64, n: usize) -> Vec<Message> {
    temu_tests::simulate(&temu_tests::short_sim(), 4, robot, n)
}

/// Waits until `session` sees a subscriber on `key` (so nothing published is lost).
async fn wait_for_subscriber(publisher: &zenoh::pubsub::Publisher<'_>) {
    for _ in 0..200 {
        if publisher.matching_status().await.map(|s| s.matching()).unwrap_or(false) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("recorder never subscribed");
}

struct Rig {
    out: std::path::PathBuf,
    trigger: temu_runtime::ShutdownTrigger,
    recorder: tokio::task::JoinHandle<anyhow::Result<temu_recorder::RecordSummary>>,
    publisher_session: zenoh::Session,
    _dir: tempfile::TempDir,
}

async fn start(mut cfg: RecorderConfig) -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port().unwrap();
    cfg.zenoh = ZenohConfig::loopback(Some(port), &[]);
    cfg.out = dir.path().join("rec");
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start("recorder", Some("test"), &cfg.zenoh, shutdown).await.unwrap();
    let out = cfg.out.clone();
    let recorder = tokio::spawn(async move {
        let r = run(cfg, &ctx).await;
        ctx.close().await.unwrap();
        r
    });
    let publisher_session = ZenohConfig::loopback(None, &[port]).open().await.unwrap();
    Rig { out, trigger, recorder, publisher_session, _dir: dir }
}

async fn publish_all(session: &zenoh::Session, robot: &RobotId, msgs: &[Message]) {
    let mut pubs = std::collections::BTreeMap::new();
    for s in Stream::ALL {
        let p = temu_runtime::qos::declare_stream_publisher(session, robot, s, temu_runtime::qos::QosProfile::Lossless)
            .await
            .unwrap();
        pubs.insert(s, p);
    }
    wait_for_subscriber(&pubs[&Stream::ForceTorque]).await;
    wait_for_subscriber(&pubs[&Stream::Events]).await;
    for m in msgs {
        pubs[&m.stream()].put(wire::encode(m)).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn records_exactly_what_was_published_with_rotation() {
    let cfg = RecorderConfig { rotate_bytes: 256 * 1024, ..Default::default() };
    let rig = start(cfg).await;
    let r0 = RobotId::new("r0").unwrap();
    let r3 = RobotId::new("r3").unwrap();
    let a = episodes(0, 2);
    let b = episodes(3, 1);
    publish_all(&rig.publisher_session, &r0, &a).await;
    publish_all(&rig.publisher_session, &r3, &b).await;
    rig.trigger.trigger();
    let summary = rig.recorder.await.unwrap().unwrap();
    assert_eq!(summary.messages as usize, a.len() + b.len());
    assert_eq!(summary.malformed, 0);

    let archive = Archive::open(&rig.out).unwrap();
    assert_eq!(archive.robots().unwrap(), vec![r0.clone(), r3.clone()]);
    for (robot, msgs) in [(&r0, &a), (&r3, &b)] {
        for s in Stream::ALL {
            let want: Vec<&Message> = msgs.iter().filter(|m| m.stream() == s).collect();
            let got = archive.read_stream(robot, s).unwrap();
            assert_eq!(got.len(), want.len(), "{robot}/{s}");
            assert!(got.iter().zip(&want).all(|(g, w)| g == *w), "{robot}/{s} differs");
        }
        let eps = archive.read_episodes(robot).unwrap();
        let n = msgs.iter().filter_map(|m| if let Message::Event(e) = m { Some(e.episode) } else { None }).max().unwrap() + 1;
        assert_eq!(eps.len() as u64, n);
    }
    // Size rotation split the big streams; every segment reads back whole.
    assert!(archive.segments(&r0, Stream::Tactile).unwrap().len() > 1);
    let report = repair::check(&rig.out).unwrap();
    assert!(report.findings.is_empty(), "{:?}", report.findings);
    assert_eq!(report.messages as usize, a.len() + b.len());
}

/// Every log rotating at once (tiny `rotate_bytes`) with one conversion at a
/// time: the rest wait their turn, at shutdown too, and nothing is lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rotations_wait_their_turn_with_one_conversion_at_a_time() {
    let cfg = RecorderConfig { rotate_bytes: 16 * 1024, conversions: 1, ..Default::default() };
    let rig = start(cfg).await;
    let robots: Vec<(RobotId, Vec<Message>)> = (0..3).map(|i| (RobotId::new(format!("r{i}")).unwrap(), episodes(i, 1))).collect();
    for (robot, msgs) in &robots {
        publish_all(&rig.publisher_session, robot, msgs).await;
    }
    rig.trigger.trigger();
    let summary = rig.recorder.await.unwrap().unwrap();
    let total: usize = robots.iter().map(|(_, m)| m.len()).sum();
    assert_eq!(summary.messages as usize, total);
    assert_eq!((summary.conversion_failures, summary.unconverted_logs, summary.converting), (0, 0, 0), "{summary:?}");
    let archive = Archive::open(&rig.out).unwrap();
    let mut segments = 0;
    for (robot, msgs) in &robots {
        for s in Stream::ALL {
            let want: Vec<&Message> = msgs.iter().filter(|m| m.stream() == s).collect();
            let got = archive.read_stream(robot, s).unwrap();
            assert!(got.len() == want.len() && got.iter().zip(&want).all(|(g, w)| g == *w), "{robot}/{s} differs");
            segments += archive.segments(robot, s).unwrap().len();
        }
    }
    assert_eq!(segments as u64, summary.segments);
    assert!(summary.segments > 3 * Stream::ALL.len() as u64, "rotation by size made only {} segments", summary.segments);
    let report = repair::check(&rig.out).unwrap();
    assert!(report.findings.is_empty(), "{:?}", report.findings);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn malformed_payloads_are_counted_and_never_written() {
    let rig = start(RecorderConfig::default()).await;
    let robot = RobotId::new("r1").unwrap();
    let good = episodes(1, 1);
    let s = &rig.publisher_session;
    let ft_key = keys::stream_key(&robot, Stream::ForceTorque);
    let bad_pub = s.declare_publisher(ft_key).await.unwrap();
    wait_for_subscriber(&bad_pub).await;
    // Garbage, a truncated message, and a tactile frame on the F/T key.
    let tactile = good.iter().find(|m| m.stream() == Stream::Tactile).unwrap();
    let ft = good.iter().find(|m| m.stream() == Stream::ForceTorque).unwrap();
    bad_pub.put(vec![0xFFu8; 37]).await.unwrap();
    let enc = wire::encode(ft);
    bad_pub.put(enc[..enc.len() - 3].to_vec()).await.unwrap();
    bad_pub.put(wire::encode(tactile)).await.unwrap();
    // A key outside the stream layout under the recorded prefix.
    s.put("temu/v1/r1/sensor/sonar", vec![1u8, 2, 3]).await.unwrap();
    publish_all(s, &robot, &good).await;
    rig.trigger.trigger();
    let summary = rig.recorder.await.unwrap().unwrap();
    assert_eq!(summary.malformed, 4, "{summary:?}");
    assert_eq!(summary.messages as usize, good.len());
    let archive = Archive::open(&rig.out).unwrap();
    let got = archive.read_stream(&robot, Stream::ForceTorque).unwrap();
    let want: Vec<&Message> = good.iter().filter(|m| m.stream() == Stream::ForceTorque).collect();
    assert_eq!(got.len(), want.len());
    assert!(got.iter().zip(&want).all(|(g, w)| g == *w));
}

#[test]
fn invalid_configs_are_refused() {
    let ok = RecorderConfig { out: "x".into(), ..Default::default() };
    ok.validate().unwrap();
    for (cfg, needle) in [
        (RecorderConfig::default(), "out"),
        (RecorderConfig { rotate_secs: 0.0, ..ok.clone() }, "rotate_secs"),
        (RecorderConfig { rotate_bytes: 10, ..ok.clone() }, "rotate_bytes"),
        (RecorderConfig { selectors: vec![], ..ok.clone() }, "selectors"),
        (RecorderConfig { conversions: 0, ..ok.clone() }, "conversions"),
    ] {
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(needle), "{e}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn services_talk_through_a_router_in_client_mode() {
    use temu_runtime::Mode;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port().unwrap();
    let router_cfg = ZenohConfig::loopback(Some(port), &[]).with_mode(Mode::Router);
    let router = router_cfg.open().await.unwrap();
    let client = ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client);
    let cfg = RecorderConfig { zenoh: client.clone(), out: dir.path().join("rec"), ..Default::default() };
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start("recorder", Some("via-router"), &cfg.zenoh, shutdown).await.unwrap();
    let out = cfg.out.clone();
    let recorder = tokio::spawn(async move {
        let r = run(cfg, &ctx).await;
        ctx.close().await.unwrap();
        r
    });
    let publisher = client.open().await.unwrap();
    // The recorder's liveliness token is visible through the router: first as it reaches the router (its
    // declaration and this query travel on different connections, so wait for it, as an event) …
    let selector = keys::liveliness_selector(Some("recorder")).unwrap();
    let announced = publisher.liveliness().declare_subscriber(selector.clone()).history(true).await.unwrap();
    let first = tokio::time::timeout(std::time::Duration::from_secs(20), announced.recv_async()).await.expect("the token through the router").unwrap();
    assert_eq!(first.key_expr().as_str(), keys::liveliness_key("recorder", "via-router").unwrap());
    // … then as the only one a query finds (a query can still reach the router before the token's
    // declaration has been processed there: ask again until it answers, a bounded number of times).
    let mut seen = Vec::new();
    for _ in 0..50 {
        let tokens = publisher.liveliness().get(selector.clone()).await.unwrap();
        while let Ok(reply) = tokens.recv_async().await {
            if let Ok(s) = reply.result() {
                seen.push(s.key_expr().as_str().to_string());
            }
        }
        if !seen.is_empty() {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(seen, vec![keys::liveliness_key("recorder", "via-router").unwrap()]);
    let robot = RobotId::new("r2").unwrap();
    let msgs = episodes(2, 1);
    publish_all(&publisher, &robot, &msgs).await;
    trigger.trigger();
    let summary = recorder.await.unwrap().unwrap();
    assert_eq!(summary.messages as usize, msgs.len());
    let archive = Archive::open(&out).unwrap();
    assert_eq!(archive.read_stream(&robot, Stream::Joints).unwrap().len(), msgs.iter().filter(|m| m.stream() == Stream::Joints).count());
    router.close().await.unwrap();
}
