//! Replay over real Zenoh sessions (loopback TCP): content, order,
//! selection, window, loop, timing, shutdown and errors.

use temu_tests as common;

use std::collections::BTreeMap;
use std::time::Duration;

use common::*;
use temu_archive::WriterOptions;
use temu_replay::ReplayConfig;
use temu_runtime::qos::{stream_qos, QosProfile};
use temu_schemas::{wire, Message, Stream};
use tokio::time::Instant;

const T: Duration = Duration::from_secs(30);

/// Zenoh keeps publication order within one priority queue: the order a
/// subscriber can check across streams.
fn priority_class(s: Stream) -> u8 {
    stream_qos(s, QosProfile::Lossless).priority as u8
}

#[tokio::test(flavor = "multi_thread")]
async fn fast_replay_publishes_exactly_the_archive_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 2, 2, WriterOptions::default());
    let expected = documented_order(flatten(&all));
    let net = net("replay").await;

    let cfg = ReplayConfig { archive: path, fast: true, ..ReplayConfig::default() };
    let summary = temu_replay::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, expected.len(), T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;

    assert_eq!(summary.messages, expected.len() as u64);
    assert_eq!(summary.passes, 1);
    assert_eq!(summary.publish_errors, 0);
    assert_eq!(summary.payload_bytes, expected.iter().map(|(_, m)| wire::encoded_len(m) as u64).sum::<u64>());
    let (first, last) = (expected[0].1.header().stamp_ns, expected.last().unwrap().1.header().stamp_ns);
    assert_eq!(summary.archive_span_s, (last - first) as f64 * 1e-9);

    // Exactly the archive's messages.
    assert_eq!(documented_order(got.clone()), expected);
    // Per (robot, stream): the archive's rows in seq order.
    for (r, msgs) in &all {
        for s in Stream::ALL {
            let want: Vec<Message> = msgs.iter().filter(|m| m.stream() == s).cloned().collect();
            assert!(!want.is_empty());
            assert_eq!(of_stream(&got, r, s), want, "robot {r}, stream {s}");
        }
    }
    // The publication order, as far as a subscriber sees it: within each
    // priority class the arrival order is the documented merge order (the
    // two robots' equal stamps interleave by robot id, then stream tag).
    for class in Stream::ALL.map(priority_class) {
        let arrived: Vec<_> = got.iter().filter(|(_, m)| priority_class(m.stream()) == class).collect();
        let want: Vec<_> = expected.iter().filter(|(_, m)| priority_class(m.stream()) == class).collect();
        assert_eq!(arrived.len(), want.len());
        assert!(arrived == want, "arrival order of priority class {class} is not the documented order");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn remap_and_stream_filter_publish_only_the_selection() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 2, 1, WriterOptions::default());
    let net = net("replay").await;
    let cfg = ReplayConfig {
        archive: path,
        fast: true,
        robots: vec![robot("r0")],
        remap: BTreeMap::from([(robot("r0"), robot("r7"))]),
        streams: vec![Stream::ForceTorque, Stream::Events],
        ..ReplayConfig::default()
    };
    let r0 = &all[&robot("r0")];
    let want_ft: Vec<Message> = r0.iter().filter(|m| m.stream() == Stream::ForceTorque).cloned().collect();
    let want_ev: Vec<Message> = r0.iter().filter(|m| m.stream() == Stream::Events).cloned().collect();
    let summary = temu_replay::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, want_ft.len() + want_ev.len(), T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;

    assert_eq!(summary.messages as usize, want_ft.len() + want_ev.len());
    assert!(got.iter().all(|(r, _)| *r == robot("r7")), "a message was not published on r7's keys");
    assert_eq!(of_stream(&got, &robot("r7"), Stream::ForceTorque), want_ft);
    assert_eq!(of_stream(&got, &robot("r7"), Stream::Events), want_ev);
}

#[tokio::test(flavor = "multi_thread")]
async fn start_and_duration_select_the_stamp_window() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 2, 1, WriterOptions::default());
    let everything = documented_order(flatten(&all));
    let origin = everything[0].1.header().stamp_ns;
    let (lo, hi) = (origin + 1_000_000_000, origin + 1_750_000_000);
    let expected: Vec<_> =
        everything.iter().filter(|(_, m)| (lo..hi).contains(&m.header().stamp_ns)).cloned().collect();
    assert!(!expected.is_empty() && expected.len() < everything.len() / 2);
    // The window's edges are populated: stamps at lo exist and some just before hi.
    assert_eq!(expected[0].1.header().stamp_ns, lo);

    let net = net("replay").await;
    let cfg = ReplayConfig { archive: path, fast: true, start_s: 1.0, duration_s: Some(0.75), ..ReplayConfig::default() };
    let summary = temu_replay::run(cfg, &net.ctx).await.unwrap();
    let got = collect(&net.sub, expected.len(), T).await;
    assert_no_more(&net.sub, Duration::from_millis(300)).await;
    assert_eq!(summary.messages as usize, expected.len());
    assert_eq!(documented_order(got), expected);
}

#[tokio::test(flavor = "multi_thread")]
async fn loop_shifts_stamps_and_continues_seqs() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 1, 1, WriterOptions::default());
    let r0 = robot("r0");
    let streams = [Stream::ForceTorque, Stream::Gripper, Stream::Events];
    let (lo, hi) = (500_000_000i64, 1_500_000_000i64);
    let window: BTreeMap<Stream, Vec<Message>> = streams
        .iter()
        .map(|&s| {
            let v: Vec<Message> =
                all[&r0].iter().filter(|m| m.stream() == s && (lo..hi).contains(&m.header().stamp_ns)).cloned().collect();
            (s, v)
        })
        .collect();
    assert!(window.values().all(|v| !v.is_empty()));
    let stamps = window.values().flatten().map(|m| m.header().stamp_ns);
    let span = stamps.clone().max().unwrap() - stamps.min().unwrap();

    let net = net("replay").await;
    let cfg = ReplayConfig {
        archive: path,
        fast: true,
        looped: true,
        start_s: 0.5,
        duration_s: Some(1.0),
        streams: streams.to_vec(),
        ..ReplayConfig::default()
    };
    let run = temu_replay::run(cfg, &net.ctx);
    let watch = async {
        // Until every stream has shown two passes.
        let mut got: BTreeMap<Stream, Vec<Message>> = BTreeMap::new();
        let deadline = Instant::now() + T;
        while window.iter().any(|(s, w)| got.get(s).map_or(0, Vec::len) < 2 * w.len()) {
            let s = tokio::time::timeout_at(deadline, net.sub.recv_async()).await.expect("two passes in time").unwrap();
            let (r, m) = decode(&s);
            assert_eq!(r, r0);
            got.entry(m.stream()).or_default().push(m);
        }
        net.trigger.trigger();
        got
    };
    let (summary, got) = tokio::join!(run, watch);
    let summary = summary.unwrap();
    assert!(summary.passes >= 1, "{summary:?}");
    assert_eq!(summary.archive_span_s, span as f64 * 1e-9);

    for (s, w) in &window {
        let n = w.len() as u64;
        let g = &got[s][..2 * w.len()];
        assert_eq!(&g[..w.len()], &w[..], "pass 0 of {s} is the window as archived");
        for (a, b) in w.iter().zip(&g[w.len()..]) {
            let mut shifted = a.clone();
            shifted.header_mut().stamp_ns += span + 1_000_000;
            shifted.header_mut().seq += n;
            assert_eq!(b, &shifted, "pass 1 of {s}");
        }
        for pair in g.windows(2) {
            let (a, b) = (pair[0].header(), pair[1].header());
            assert_eq!(b.seq, a.seq + 1, "seqs of {s} continue without a gap");
            assert!(b.stamp_ns >= a.stamp_ns, "stamps of {s} are monotonic");
            if *s != Stream::Events {
                assert!(b.stamp_ns > a.stamp_ns, "sensor stamps of {s} strictly increase");
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn rate_20_takes_a_twentieth_of_the_span() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    let all = write_archive(&path, 1, 2, WriterOptions::default());
    let n = all[&robot("r0")].len();
    let net = net("replay").await;
    let cfg = ReplayConfig { archive: path, rate: 20.0, ..ReplayConfig::default() };
    let (summary, arrivals) = tokio::join!(temu_replay::run(cfg, &net.ctx), async {
        let first = collect(&net.sub, 1, T).await;
        let t0 = Instant::now();
        let rest = collect(&net.sub, n - 1, T).await;
        (first.len() + rest.len(), t0.elapsed().as_secs_f64())
    });
    let summary = summary.unwrap();
    let expected = summary.archive_span_s / 20.0;
    assert!(summary.archive_span_s > 4.0, "{summary:?}");
    assert_eq!(arrivals.0, n);
    // Generous bounds: this is about pacing, not timer precision.
    assert!(arrivals.1 >= 0.5 * expected, "messages spread over {} s, expected about {expected} s", arrivals.1);
    assert!(summary.wall_s >= 0.5 * expected && summary.wall_s < expected + 10.0, "{summary:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn shutdown_interrupts_a_long_sleep() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    write_archive(&path, 1, 1, WriterOptions::default());
    let net = net("replay").await;
    // At rate 0.001 the second message is due seconds after the first.
    let cfg = ReplayConfig { archive: path, rate: 0.001, ..ReplayConfig::default() };
    let (summary, stopped_at) = tokio::join!(temu_replay::run(cfg, &net.ctx), async {
        collect(&net.sub, 1, T).await;
        net.trigger.trigger();
        Instant::now()
    });
    let summary = summary.unwrap();
    assert!(stopped_at.elapsed() < Duration::from_secs(2), "replay took {:?} to stop", stopped_at.elapsed());
    assert!(summary.messages < 20, "{summary:?}");
    assert_eq!(summary.passes, 0);
}

#[test]
fn bad_configs_are_refused_naming_the_field() {
    let ok = ReplayConfig { archive: "x".into(), ..ReplayConfig::default() };
    ok.validate().unwrap();
    let err = |c: ReplayConfig| c.validate().unwrap_err().to_string();
    for rate in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = err(ReplayConfig { rate, ..ok.clone() });
        assert!(e.contains("`rate`"), "{e}");
    }
    let e = err(ReplayConfig { start_s: -1.0, ..ok.clone() });
    assert!(e.contains("`start_s`") && e.contains("-1"), "{e}");
    let e = err(ReplayConfig { duration_s: Some(0.0), ..ok.clone() });
    assert!(e.contains("`duration_s`"), "{e}");
    let e = err(ReplayConfig { archive: "".into(), ..ok.clone() });
    assert!(e.contains("`archive`"), "{e}");
    let e = err(ReplayConfig {
        robots: vec![robot("r0")],
        remap: BTreeMap::from([(robot("r5"), robot("r6"))]),
        ..ok.clone()
    });
    assert!(e.contains("`remap`") && e.contains("r5"), "{e}");
    let e = err(ReplayConfig {
        remap: BTreeMap::from([(robot("r0"), robot("r9")), (robot("r1"), robot("r9"))]),
        ..ok.clone()
    });
    assert!(e.contains("`remap`") && e.contains("r9"), "{e}");
    let e = err(ReplayConfig {
        robots: vec![robot("r0"), robot("r1")],
        remap: BTreeMap::from([(robot("r0"), robot("r1"))]),
        ..ok.clone()
    });
    assert!(e.contains("`remap`"), "{e}");
}

#[test]
fn toml_config_uses_stream_names_and_refuses_unknown_keys() {
    let c: ReplayConfig = toml::from_str(
        "archive = \"a\"\nloop = true\nrate = 2.0\nstreams = [\"ft\", \"side_cam\", \"events\"]\nrobots = [\"r0\"]\nqos = \"lossless\"\n[remap]\nr0 = \"r7\"\n",
    )
    .unwrap();
    assert!(c.looped);
    assert_eq!(c.streams, vec![Stream::ForceTorque, Stream::SideCam, Stream::Events]);
    assert_eq!(c.remap[&robot("r0")], robot("r7"));
    assert_eq!(ReplayConfig::default().qos, QosProfile::Lossless);
    let e = toml::from_str::<ReplayConfig>("archive = \"a\"\nstreams = [\"force\"]\n").unwrap_err().to_string();
    assert!(e.contains("unknown stream `force`"), "{e}");
    let e = toml::from_str::<ReplayConfig>("archive = \"a\"\nspeed = 2.0\n").unwrap_err().to_string();
    assert!(e.contains("speed"), "{e}");
    let e = toml::from_str::<ReplayConfig>("robots = [\"r/0\"]\n").unwrap_err().to_string();
    assert!(e.contains("r/0"), "{e}");
}

#[tokio::test(flavor = "multi_thread")]
async fn robots_not_in_the_archive_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    write_archive(&path, 1, 1, WriterOptions::default());
    let (ctx, _t) = lonely_ctx("replay").await;
    let cfg = ReplayConfig { archive: path.clone(), robots: vec![robot("r3")], ..ReplayConfig::default() };
    let e = format!("{:#}", temu_replay::run(cfg, &ctx).await.unwrap_err());
    assert!(e.contains("`robots`") && e.contains("r3"), "{e}");
    let cfg = ReplayConfig { archive: path, remap: BTreeMap::from([(robot("r4"), robot("r0"))]), ..ReplayConfig::default() };
    let e = format!("{:#}", temu_replay::run(cfg, &ctx).await.unwrap_err());
    assert!(e.contains("`remap`") && e.contains("r4"), "{e}");
    let cfg = ReplayConfig { archive: dir.path().join("missing"), ..ReplayConfig::default() };
    let e = format!("{:#}", temu_replay::run(cfg, &ctx).await.unwrap_err());
    assert!(e.contains("missing"), "{e}");
}

/// Small segments, so a stream spans many files.
fn many_segments() -> WriterOptions {
    WriterOptions { max_segment_bytes: 1, batch_rows: 32, ..WriterOptions::default() }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_corrupt_segment_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    write_archive(&path, 1, 1, many_segments());
    let archive = temu_archive::Archive::open(&path).unwrap();
    let segs = archive.segments(&robot("r0"), Stream::ForceTorque).unwrap();
    assert!(segs.len() > 3);
    // Garbage in the last segment: the replay starts, then fails mid-stream.
    let bad = segs.last().unwrap();
    std::fs::write(bad, b"this is not parquet").unwrap();
    let (ctx, _t) = lonely_ctx("replay").await;
    let cfg = ReplayConfig { archive: path.clone(), fast: true, ..ReplayConfig::default() };
    let e = format!("{:#}", temu_replay::run(cfg, &ctx).await.unwrap_err());
    assert!(e.contains(&bad.display().to_string()), "{e}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_batch_that_does_not_decode_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a");
    write_archive(&path, 1, 1, many_segments());
    let archive = temu_archive::Archive::open(&path).unwrap();
    // A valid Parquet file of another stream where an F/T segment should be.
    let ft = archive.segments(&robot("r0"), Stream::ForceTorque).unwrap();
    let gripper = archive.segments(&robot("r0"), Stream::Gripper).unwrap();
    let bad = &ft[1];
    std::fs::remove_file(bad).unwrap();
    std::fs::copy(&gripper[0], bad).unwrap();
    let (ctx, _t) = lonely_ctx("replay").await;
    let cfg = ReplayConfig { archive: path, fast: true, ..ReplayConfig::default() };
    let e = format!("{:#}", temu_replay::run(cfg, &ctx).await.unwrap_err());
    assert!(e.contains(&bad.display().to_string()), "{e}");
}
