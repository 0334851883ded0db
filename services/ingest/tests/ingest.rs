//! Ingest over real Zenoh sessions (loopback TCP): the sim source equals the
//! offline simulator message for message, paces against sensor stamps, stops
//! on shutdown; the replay source delegates; bad configs name the field.

use temu_tests as common;

use std::collections::BTreeMap;
use std::time::Duration;

use common::*;
use temu_archive::WriterOptions;
use temu_ingest::{IngestConfig, SimSourceConfig, SourceKind};
use temu_replay::ReplayConfig;
use temu_runtime::qos::QosProfile;
use temu_schemas::{Message, Stream};
use tokio::time::Instant;

const T: Duration = Duration::from_secs(30);

fn sim_source(robots: u64, episodes: Option<u64>) -> SimSourceConfig {
    SimSourceConfig { robots, seed: 3, episodes, sim: short_sim(), ..SimSourceConfig::default() }
}

#[tokio::test(flavor = "multi_thread")]
async fn sim_fast_two_robots_equal_the_offline_simulator() {
    let expected: BTreeMap<_, _> = (0..2).map(|i| (robot(&format!("r{i}")), simulate(&short_sim(), 3, i, 1))).collect();
    let total: usize = expected.values().map(Vec::len).sum();
    let net = net("ingest").await;
    let cfg = IngestConfig {
        sim: SimSourceConfig { fast: true, ..sim_source(2, Some(1)) },
        // Lossless so that the comparison can be exact.
        qos: QosProfile::Lossless,
        ..IngestConfig::default()
    };
    let summary = temu_ingest::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, total, T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;

    assert_eq!(summary.messages as usize, total);
    assert_eq!(summary.episodes, 2);
    assert_eq!(summary.publish_errors, 0);
    for (r, want) in &expected {
        for s in Stream::ALL {
            let want_s: Vec<Message> = want.iter().filter(|m| m.stream() == s).cloned().collect();
            assert!(!want_s.is_empty());
            assert_eq!(of_stream(&got, r, s), want_s, "robot {r}, stream {s}: same messages, seqs and stamps");
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn sim_real_time_pacing_at_rate_10_uses_sensor_stamps() {
    let want = simulate(&short_sim(), 3, 0, 1);
    let span_s = (want.last().unwrap().header().stamp_ns - want[0].header().stamp_ns) as f64 * 1e-9;
    let expected_s = span_s / 10.0;
    let net = net("ingest").await;
    // Default QoS (realtime): images may in principle be dropped, the rest may not.
    let cfg = IngestConfig { sim: SimSourceConfig { rate: 10.0, ..sim_source(1, Some(1)) }, ..IngestConfig::default() };
    let (summary, (got, spread_s)) = tokio::join!(temu_ingest::run(cfg, &net.ctx), async {
        let mut got = collect(&net.sub, 1, T).await;
        let (t0, mut t_last) = (Instant::now(), Instant::now());
        // Paced messages are milliseconds apart: half a second of silence is the end.
        while let Ok(s) = tokio::time::timeout(Duration::from_millis(500), net.sub.recv_async()).await {
            got.push(decode(&s.unwrap()));
            t_last = Instant::now();
        }
        (got, (t_last - t0).as_secs_f64())
    });
    let summary = summary.unwrap();
    assert!(span_s > 2.0);
    assert!(spread_s >= 0.5 * expected_s, "messages spread over {spread_s} s, expected about {expected_s} s");
    assert!(summary.wall_s < expected_s + 10.0, "{summary:?}");
    assert_eq!(summary.episodes, 1);
    // Stamps are the simulator's (its clock starts at 0), not the wall clock:
    // every received message is the simulated one with its (stream, seq).
    assert_eq!(got[0].1.header().stamp_ns, 0);
    let by_key: BTreeMap<(u8, u64), &Message> = want.iter().map(|m| ((m.stream().tag(), m.header().seq), m)).collect();
    for (r, m) in &got {
        assert_eq!(*r, robot("r0"));
        assert_eq!(Some(&m), by_key.get(&(m.stream().tag(), m.header().seq)), "received a message the simulator did not make");
    }
    for s in [Stream::ForceTorque, Stream::Gripper, Stream::Joints, Stream::Events] {
        let want_s: Vec<Message> = want.iter().filter(|m| m.stream() == s).cloned().collect();
        assert_eq!(of_stream(&got, &robot("r0"), s), want_s, "stream {s} is complete and in order");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn sim_until_shutdown_stops_promptly() {
    let net = net("ingest").await;
    let cfg = IngestConfig { sim: sim_source(2, None), ..IngestConfig::default() };
    let (summary, stopped_at) = tokio::join!(temu_ingest::run(cfg, &net.ctx), async {
        collect(&net.sub, 50, T).await;
        net.trigger.trigger();
        Instant::now()
    });
    let summary = summary.unwrap();
    assert!(stopped_at.elapsed() < Duration::from_secs(2), "ingest took {:?} to stop", stopped_at.elapsed());
    // Real time: 50 messages of 2 robots take a fraction of a second of the 2.5 s episode.
    assert_eq!(summary.episodes, 0, "{summary:?}");
    assert!(summary.messages >= 50, "{summary:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn replay_source_delegates_to_temu_replay() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 1, 1, WriterOptions::default());
    let want = &all[&robot("r0")];
    let net = net("ingest").await;
    let cfg = IngestConfig {
        source: SourceKind::Replay,
        replay: ReplayConfig { archive: path, fast: true, streams: vec![Stream::Joints], ..ReplayConfig::default() },
        ..IngestConfig::default()
    };
    let want_joints: Vec<Message> = want.iter().filter(|m| m.stream() == Stream::Joints).cloned().collect();
    let summary = temu_ingest::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, want_joints.len(), T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;
    assert_eq!(of_stream(&got, &robot("r0"), Stream::Joints), want_joints);
    assert_eq!(summary.messages as usize, want_joints.len());
    assert_eq!(summary.replay.unwrap().passes, 1);
}

#[test]
fn bad_configs_are_refused_naming_the_field() {
    let ok = IngestConfig::default();
    ok.validate().unwrap();
    let err = |c: IngestConfig| format!("{:#}", c.validate().unwrap_err());
    let e = err(IngestConfig { sim: SimSourceConfig { rate: 0.0, ..SimSourceConfig::default() }, ..ok.clone() });
    assert!(e.contains("`sim.rate`"), "{e}");
    let e = err(IngestConfig { sim: SimSourceConfig { rate: f64::NAN, ..SimSourceConfig::default() }, ..ok.clone() });
    assert!(e.contains("`sim.rate`"), "{e}");
    let e = err(IngestConfig { sim: SimSourceConfig { robots: 0, ..SimSourceConfig::default() }, ..ok.clone() });
    assert!(e.contains("`sim.robots`"), "{e}");
    let e = err(IngestConfig { sim: SimSourceConfig { episodes: Some(0), ..SimSourceConfig::default() }, ..ok.clone() });
    assert!(e.contains("`sim.episodes`"), "{e}");
    let mut bad_sim = SimSourceConfig::default();
    bad_sim.sim.rates.ft_hz = -5.0;
    let e = err(IngestConfig { sim: bad_sim, ..ok.clone() });
    assert!(e.contains("`sim.sim`") && e.contains("rates.ft_hz"), "{e}");
    // The replay source checks the replay settings (and not the sim ones).
    let replay = ReplayConfig { archive: "a".into(), ..ReplayConfig::default() };
    let e = err(IngestConfig { source: SourceKind::Replay, replay: ReplayConfig { start_s: -1.0, ..replay.clone() }, ..ok.clone() });
    assert!(e.contains("`replay`") && e.contains("`start_s`"), "{e}");
    let e = err(IngestConfig { source: SourceKind::Replay, replay: ReplayConfig { rate: 0.0, ..replay.clone() }, ..ok.clone() });
    assert!(e.contains("`rate`"), "{e}");
    for q in [0u8, 101] {
        let e = err(IngestConfig { jpeg_quality: Some(q), ..ok.clone() });
        assert!(e.contains("`jpeg_quality`") && e.contains("1..=100"), "{e}");
    }
    let e = err(IngestConfig { source: SourceKind::Replay, replay: replay.clone(), jpeg_quality: Some(90), ..ok.clone() });
    assert!(e.contains("`jpeg_quality`") && e.contains("as it was recorded"), "{e}");
}

#[tokio::test(flavor = "multi_thread")]
async fn jpeg_quality_publishes_every_frame_as_the_jpeg_of_the_offline_frame() {
    let want = simulate(&short_sim(), 3, 0, 1);
    let net = net("ingest").await;
    let cfg = IngestConfig {
        sim: SimSourceConfig { fast: true, ..sim_source(1, Some(1)) },
        qos: QosProfile::Lossless,
        jpeg_quality: Some(90),
        ..IngestConfig::default()
    };
    let summary = temu_ingest::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, want.len(), T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;
    assert_eq!(summary.messages as usize, want.len());
    let raw_bytes: usize = want.iter().map(|m| temu_schemas::wire::encode(m).len()).sum();
    assert!((summary.payload_bytes as usize) < raw_bytes, "JPEG is smaller: {} vs {raw_bytes}", summary.payload_bytes);
    let r = robot("r0");
    let mut frames = 0;
    for s in Stream::ALL {
        let want_s: Vec<Message> = want
            .iter()
            .filter(|m| m.stream() == s)
            .map(|m| {
                let mut m = m.clone();
                temu_window::image::encode_message(&mut m, 90);
                m
            })
            .collect();
        let got_s = of_stream(&got, &r, s);
        if s.is_image() {
            for m in &got_s {
                let (Message::Tactile(f) | Message::Rgb(f) | Message::SideCam(f) | Message::TopCam(f)) = m else { unreachable!() };
                assert_eq!(f.encoding, temu_schemas::ImageEncoding::Jpeg);
                frames += 1;
            }
        }
        assert_eq!(got_s, want_s, "stream {s}: the offline messages, frames as their JPEG");
    }
    assert!(frames > 100, "{frames}");
}

#[test]
fn toml_config() {
    let c: IngestConfig = toml::from_str(
        "source = \"sim\"\nqos = \"lossless\"\n[sim]\nrobots = 4\nseed = 9\nepisodes = 2\nrate = 5.0\n[sim.sim.phases]\npose_s = 1.0\n[zenoh]\nmode = \"client\"\n",
    )
    .unwrap();
    assert_eq!((c.sim.robots, c.sim.seed, c.sim.episodes, c.sim.rate), (4, 9, Some(2), 5.0));
    assert_eq!(c.sim.sim.phases.pose_s, 1.0);
    assert_eq!(c.qos, QosProfile::Lossless);
    c.validate().unwrap();
    assert_eq!(IngestConfig::default().qos, QosProfile::Realtime);
    let c: IngestConfig = toml::from_str("source = \"replay\"\n[replay]\narchive = \"out/a\"\nloop = true\n").unwrap();
    assert_eq!(c.source, SourceKind::Replay);
    assert!(c.replay.looped);
    c.validate().unwrap();
    let e = toml::from_str::<IngestConfig>("[sim]\nrobot = 2\n").unwrap_err().to_string();
    assert!(e.contains("robot"), "{e}");
    let e = toml::from_str::<IngestConfig>("source = \"camera\"\n").unwrap_err().to_string();
    assert!(e.contains("camera"), "{e}");
}

#[test]
fn mute_rules_parse_and_validate() {
    use temu_ingest::MuteRule;
    let r = MuteRule::parse("tactile@20-40").unwrap();
    assert_eq!((r.stream, r.from_s, r.to_s), (temu_schemas::Stream::Tactile, 20.0, Some(40.0)));
    assert_eq!(MuteRule::parse("ft@5").unwrap().to_s, None);
    for bad in ["tactile", "nose@1-2", "rgb@x", "rgb@5-1", "rgb@-1"] {
        assert!(MuteRule::parse(bad).is_err(), "{bad}");
    }
    let mut cfg = SimSourceConfig::default();
    cfg.mute.push(MuteRule { to_s: Some(1.0), ..MuteRule::parse("rgb@3").unwrap() });
    let e = format!("{:#}", cfg.validate().unwrap_err());
    assert!(e.contains("sim.mute"), "{e}");
}

/// The shipped ROS 2 example is a valid ingest config, and the importer reads the same file's topic map.
#[test]
fn the_ros2_example_config_is_valid() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/config/ingest-ros2.toml");
    let cfg: IngestConfig = temu_runtime::load_toml(&path).unwrap();
    assert_eq!(cfg.source, SourceKind::Ros2);
    cfg.validate().unwrap();
    let map = cfg.ros2.check().unwrap();
    assert_eq!(map.robots.ids().len(), 2);
    assert_eq!(temu_ros2::cli::load_map(&path).unwrap(), cfg.ros2);
    // A map that names an unknown stream is refused at start, naming the key.
    let mut bad = cfg.clone();
    bad.ros2.topics[2].stream = "cam".into();
    let e = format!("{:#}", bad.validate().unwrap_err());
    assert!(e.contains("ros2.topics[2].stream"), "{e}");
}
