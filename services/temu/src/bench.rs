//! `temu bench`: throughput of the simulator and the archive, as a table.
//!
//! Numbers are measured here and now, on this machine; compare ratios taken
//! in one run rather than figures from different machines.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use rayon::prelude::*;
use temu_archive::{Archive, ArchiveWriter, WriterOptions};
use temu_schemas::{wire, Message, Stream};
use temu_sim::{EventSeq, SimConfig, Simulator};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Episodes to simulate for the measurements.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub episodes: u64,
    /// A short run (8 episodes, 2 capacity steps of 8 s) for a quick look: under a minute.
    #[arg(long)]
    pub quick: bool,
    /// Write the results as BENCH.md and bench.json into this folder.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
    /// Skip the serving pipeline (floors, latency, capacity).
    #[arg(long)]
    pub no_pipeline: bool,
    /// Measure only the recorder (the default 32×32 mix and the full-resolution raw mix) and stop.
    #[arg(long)]
    pub recorder_only: bool,
    /// Measure only `replay --fast` of this archive to a counting subscriber (× real time over the
    /// archive's span of episodes, MB/s payload) and stop.
    #[arg(long, value_name = "ARCHIVE")]
    pub replay_archive: Option<std::path::PathBuf>,
}

/// The results as a Markdown table (2 decimals under 10, 1 under 100, else none).
fn results_table(rows: &[(String, f64, &str)]) -> String {
    let mut md = String::from("| benchmark | value | unit |\n|---|---:|---|\n");
    for (name, v, unit) in rows {
        let digits = if *v < 10.0 { 2 } else if *v < 100.0 { 1 } else { 0 };
        md.push_str(&format!("| {name} | {v:.digits$} | {unit} |\n"));
    }
    md
}

/// The recorder rows: payload MB/s taken (publish → written to the log) and
/// durable (→ every segment converted and fsynced, the recorder stopped), for
/// the default 32×32 mix of `default` episodes and for one short episode at
/// PoseIt's resolutions (tactile and side/top cameras 640×480, main camera
/// 1280×720, raw rgb8).
fn recorder_rows(rt: &tokio::runtime::Runtime, default: &[(Stream, Vec<u8>)], dir: &std::path::Path) -> Result<Vec<(String, f64, &'static str)>> {
    let payload: u64 = default.iter().map(|(_, b)| b.len() as u64).sum();
    let small = rt.block_on(recorder_throughput(default, payload, &dir.join("recorded-default")))?;
    let full = full_resolution_mix()?;
    let full_payload: u64 = full.iter().map(|(_, b)| b.len() as u64).sum();
    let big = rt.block_on(recorder_throughput(&full, full_payload, &dir.join("recorded-full")))?;
    let small_floor = rt.block_on(transport_floor(default, payload))?;
    let big_floor = rt.block_on(transport_floor(&full, full_payload))?;
    let mb = |b: u64| b as f64 / 1e6;
    Ok(vec![
        ("floor: the same puts to a counting subscriber, default 32×32 mix".into(), small_floor, "MB/s payload"),
        ("floor: the same puts to a counting subscriber, full-resolution raw mix".into(), big_floor, "MB/s payload"),
        (format!("recorder, default 32×32 mix ({} messages, {:.0} MB): publish → log", default.len(), mb(payload)), small.taken_mbs, "MB/s payload"),
        ("recorder, default 32×32 mix: publish → durable segments".into(), small.durable_mbs, "MB/s payload"),
        (format!("recorder, full-resolution raw mix ({} messages, {:.0} MB): publish → log", full.len(), mb(full_payload)), big.taken_mbs, "MB/s payload"),
        ("recorder, full-resolution raw mix: publish → durable segments".into(), big.durable_mbs, "MB/s payload"),
    ])
}

/// One short simulated episode (5 s) at PoseIt's resolutions, wire-encoded.
fn full_resolution_mix() -> Result<Vec<(Stream, Vec<u8>)>> {
    use temu_sim::config::{ImageSize, Phases, Resolutions};
    let vga = ImageSize { width: 640, height: 480 };
    let cfg = SimConfig {
        resolutions: Resolutions { tactile: vga, rgb: ImageSize { width: 1280, height: 720 }, side_cam: vga, top_cam: vga },
        phases: Phases { grasping_s: 1.0, pose_s: 1.0, stability_s: 2.0, retract_s: 0.5, release_s: 0.5, jitter_s: 0.0 },
        oracle_rollouts: 1,
        ..SimConfig::default()
    };
    let sim = Simulator::new(cfg, 0, 0)?;
    let plan = sim.plans().next().expect("the simulator plans episodes");
    Ok(sim.generate(&plan).messages.iter().map(|m| (m.stream(), wire::encode(m))).collect())
}

pub fn run(args: BenchArgs) -> Result<()> {
    let n = if args.quick { 8 } else { args.episodes } as usize;
    if let Some(path) = &args.replay_archive {
        let archive = Archive::open(path)?;
        let counts = archive.manifest().robots.values().flat_map(|r| r.streams.values());
        let (total, payload) = counts.fold((0u64, 0u64), |(n, b), c| (n + c.messages, b + c.payload_bytes));
        let mut span = (i64::MAX, i64::MIN);
        for robot in archive.robots()? {
            for e in archive.read_episodes(&robot)? {
                span = (span.0.min(e.start_ns), span.1.max(e.end_ns));
            }
        }
        anyhow::ensure!(span.1 > span.0, "{}: no episodes, so no span of time to compare with", path.display());
        let seconds = (span.1 - span.0) as f64 * 1e-9;
        let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
        let (x, mbs) = rt.block_on(replay_speed(path, total, payload, seconds))?;
        let what = format!("replay --fast of {} ({total} messages, {:.0} MB, {seconds:.1} s of episodes)", path.display(), payload as f64 / 1e6);
        print!("{}", results_table(&[(what.clone(), x, "× real time"), (what, mbs, "MB/s payload")]));
        return Ok(());
    }
    if args.recorder_only {
        let sim = Simulator::new(SimConfig::default(), 0, 0)?;
        let plans: Vec<_> = sim.plans().take(n).collect();
        let msgs: Vec<(Stream, Vec<u8>)> =
            plans.par_iter().flat_map_iter(|p| sim.generate(p).messages).map(|m| (m.stream(), wire::encode(&m))).collect();
        let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
        let dir = tempfile::tempdir()?;
        print!("{}", results_table(&recorder_rows(&rt, &msgs, dir.path())?));
        return Ok(());
    }
    let cfg = SimConfig::default();
    let sim = Simulator::new(cfg, 0, 0)?;
    let plans: Vec<_> = sim.plans().take(n).collect();
    let threads = rayon::current_num_threads();

    let t = Instant::now();
    let one: Vec<_> = plans.iter().take(n.min(16)).map(|p| sim.generate(p)).collect();
    let single_eps = one.len() as f64 / t.elapsed().as_secs_f64();
    drop(one);

    let t = Instant::now();
    let mut episodes: Vec<_> = plans.par_iter().map(|p| sim.generate(p)).collect();
    let par_eps = n as f64 / t.elapsed().as_secs_f64();
    let mut seq = EventSeq::default();
    for ep in &mut episodes {
        seq.assign(ep);
    }
    let records: Vec<_> = episodes.iter().map(|e| e.record.clone()).collect();
    let messages: Vec<Message> = episodes.into_iter().flat_map(|e| e.messages).collect();
    let messages_total = messages.len() as u64;
    let payload: u64 = messages.iter().map(|m| wire::encoded_len(m) as u64).sum();
    let sim_seconds: f64 = plans.iter().map(|p| p.timing.duration_ns() as f64 * 1e-9).sum();

    let t = Instant::now();
    let mut buf = Vec::with_capacity(1 << 16);
    for m in &messages {
        buf.clear();
        wire::encode_into(m, &mut buf);
        std::hint::black_box(&buf);
    }
    let enc_mbs = payload as f64 / 1e6 / t.elapsed().as_secs_f64();
    let encoded: Vec<Vec<u8>> = messages.iter().map(wire::encode).collect();
    let t = Instant::now();
    for b in &encoded {
        std::hint::black_box(wire::decode(b)?);
    }
    let dec_mbs = payload as f64 / 1e6 / t.elapsed().as_secs_f64();
    drop(encoded);

    let encoded_all: Vec<(Stream, Vec<u8>)> = messages.iter().map(|m| (m.stream(), wire::encode(m))).collect();
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("archive");
    let robot = crate::sim_cmd::robot_id(0);
    let t = Instant::now();
    let mut w = ArchiveWriter::create(&root, WriterOptions::default(), serde_json::json!({"kind": "bench"}))?;
    for m in messages {
        w.write(&robot, m)?;
    }
    for r in records {
        w.add_episode(&robot, r);
    }
    w.finish()?;
    let write_s = t.elapsed().as_secs_f64();
    let disk: u64 = walk_size(&root);

    let t = Instant::now();
    let archive = Archive::open(&root)?;
    let mut read = 0usize;
    for s in Stream::ALL {
        for batch in archive.stream_reader(&robot, s)? {
            read += batch?.len();
        }
    }
    let read_s = t.elapsed().as_secs_f64();
    std::hint::black_box(read);

    let (cdr_image_mbs, cdr_wrench_mbs, cdr_wrench_per_s) = ros2_decode_rates(if args.quick { 200 } else { 2_000 })?;
    let (dataset, emit_p50_us, emit_p99_us) = window_costs(&root, &dir.path().join("dataset"))?;
    let jpeg = jpeg_costs(if args.quick { 20 } else { 100 })?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let recorder = recorder_rows(&rt, &encoded_all, dir.path())?;
    let (replay_x, replay_mbs) = rt.block_on(replay_speed(&root, messages_total, payload, sim_seconds))?;
    drop(encoded_all);

    let rows: Vec<(String, f64, &str)> = vec![
        ("simulator, 1 thread".into(), single_eps, "episodes/s"),
        (format!("simulator, {threads} threads"), par_eps, "episodes/s"),
        (format!("simulator speed, {threads} threads"), par_eps * sim_seconds / n as f64, "× real time"),
        ("wire encode".into(), enc_mbs, "MB/s payload"),
        ("wire decode".into(), dec_mbs, "MB/s payload"),
        ("archive write (Parquet zstd-1, 1 thread)".into(), payload as f64 / 1e6 / write_s, "MB/s payload"),
        ("archive read".into(), payload as f64 / 1e6 / read_s, "MB/s payload"),
        ("archive size".into(), disk as f64 / payload as f64, "bytes on disk per payload byte"),
        ("replay --fast over Zenoh loopback TCP (archive → subscriber)".into(), replay_x, "× real time"),
        ("replay --fast".into(), replay_mbs, "MB/s payload"),
        (format!("dataset build, frames layout (seeds' spec, decision + sliding windows, {threads} threads)"), dataset.frames_per_s, "windows/s"),
        ("dataset size, frames layout".into(), dataset.frames_kb, "kB per window"),
        (format!("dataset build, rows layout (f32 tensors per window, {threads} threads)"), dataset.rows_per_s, "windows/s"),
        ("dataset size, rows layout".into(), dataset.rows_kb, "kB per window"),
        ("window assembly at emit (Streamer, seeds' spec), p50".into(), emit_p50_us, "µs per window"),
        ("window assembly at emit (Streamer, seeds' spec), p99".into(), emit_p99_us, "µs per window"),
        ("ROS 2 CDR decode → TEMU frame, sensor_msgs/Image 640×480 rgb8 (GelSight-size)".into(), cdr_image_mbs, "MB/s CDR payload"),
        ("ROS 2 CDR decode → TEMU F/T, geometry_msgs/WrenchStamped".into(), cdr_wrench_mbs, "MB/s CDR payload"),
        ("ROS 2 CDR decode → TEMU F/T, geometry_msgs/WrenchStamped, message rate".into(), cdr_wrench_per_s / 1e6, "M messages/s"),
        ("JPEG encode q90, 640×480 tactile frame (ingest --jpeg-quality)".into(), jpeg.encode_per_s, "frames/s"),
        ("JPEG decode + resize 640×480 → 32×32 (windowing core, per frame)".into(), jpeg.decode_per_s, "frames/s"),
        ("JPEG q90 size of a 640×480 tactile frame".into(), jpeg.ratio * 100.0, "% of rgb8"),
        ("payload".into(), payload as f64 / 1e6 / n as f64, "MB per episode"),
    ];
    // After the archive rows: the recorder over Zenoh loopback TCP, both mixes.
    let at = rows.iter().position(|r| r.0.starts_with("replay --fast over")).unwrap_or(rows.len());
    let mut rows = rows;
    for (i, r) in recorder.into_iter().enumerate() {
        rows.insert(at + i, r);
    }
    let mut md = String::new();
    md.push_str(&results_table(&rows));
    md.push_str(&format!("\n{n} episodes ({sim_seconds:.0} s of simulated time), {threads} CPU threads\n"));
    print!("{md}");
    let pipeline = if args.no_pipeline {
        None
    } else {
        let b = rt.block_on(crate::bench_pipeline::run(&dir.path().join("pipeline"), args.quick))?;
        let text = crate::bench_pipeline::markdown(&b);
        println!("\n{text}");
        md.push('\n');
        md.push_str(&text);
        Some(b)
    };
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out)?;
        let machine = machine();
        std::fs::write(out.join("BENCH.md"), format!("{machine}\n\n{md}"))?;
        let json = serde_json::json!({
            "machine": machine,
            "quick": args.quick,
            "episodes": n,
            "rows": rows.iter().map(|(k, v, u)| serde_json::json!({"benchmark": k, "value": v, "unit": u})).collect::<Vec<_>>(),
            "pipeline": pipeline,
        });
        std::fs::write(out.join("bench.json"), serde_json::to_string_pretty(&json)?)?;
        println!("\nwrote {} and {}", out.join("BENCH.md").display(), out.join("bench.json").display());
    }
    Ok(())
}

/// What the ROS 2 source costs per sample: CDR decode and conversion to the
/// canonical message through [`temu_ros2::Converter`] (the live source's and
/// the bag importer's path), for a 640×480 rgb8 `Image` (`images` samples)
/// and a `WrenchStamped` (50× as many). Returns (image MB/s, wrench MB/s,
/// wrench messages/s), MB of CDR payload.
fn ros2_decode_rates(images: usize) -> Result<(f64, f64, f64)> {
    use temu_ros2::cdr::{self, Header, Image, Time, Vector3, Wrench, WrenchStamped};
    use temu_ros2::map::{TopicEntry, TopicMap};
    let entry = |topic: &str, ty: &str, stream: &str| TopicEntry {
        topic: topic.into(),
        ty: ty.into(),
        stream: stream.into(),
        stamp: Default::default(),
        joints: vec![],
        width_joint: None,
        force_joint: None,
        command_joint: None,
        field: None,
        completes: None,
    };
    let map = TopicMap {
        robot: Some("bench".into()),
        topics: vec![entry("/gelsight", "sensor_msgs/msg/Image", "tactile"), entry("/ft", "geometry_msgs/msg/WrenchStamped", "ft")],
        ..Default::default()
    }
    .check()?;
    let header = Header { stamp: Time { sec: 1_760_000_000, nanosec: 0 }, frame_id: "gelsight".into() };
    let pixels: Vec<u8> = (0..640 * 480 * 3).map(|i| (i % 251) as u8).collect();
    let image = cdr::encode(&Image { header: header.clone(), height: 480, width: 640, encoding: "rgb8".into(), is_bigendian: 0, step: 640 * 3, data: &pixels });
    let f = Vector3 { x: 1.0, y: -2.0, z: 30.0 };
    let wrench = cdr::encode(&WrenchStamped { header, wrench: Wrench { force: f, torque: f } });
    let robot = temu_schemas::keys::RobotId::new("bench")?;
    let mut conv = temu_ros2::Converter::new(map);
    let mut out = Vec::new();
    let mut rate = |topic: &str, ty: temu_ros2::RosType, route: usize, payload: &[u8], n: usize| -> Result<(f64, f64)> {
        let t = Instant::now();
        for _ in 0..n {
            conv.accept(&robot, topic, ty, &[route], payload, 1, &mut out);
            anyhow::ensure!(out.len() == 1, "the benchmark sample was refused: {:?}", conv.reports());
            std::hint::black_box(out.pop());
        }
        let s = t.elapsed().as_secs_f64();
        Ok(((payload.len() * n) as f64 / 1e6 / s, n as f64 / s))
    };
    let (img_mbs, _) = rate("/gelsight", temu_ros2::RosType::Image, 0, &image, images)?;
    let (wr_mbs, wr_per_s) = rate("/ft", temu_ros2::RosType::WrenchStamped, 1, &wrench, images * 50)?;
    Ok((img_mbs, wr_mbs, wr_per_s))
}

/// One line describing this machine: CPU model, cores, memory, date.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| c.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let mem_gb = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| m.lines().find(|l| l.starts_with("MemTotal:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0 / 1024.0);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    let date = std::process::Command::new("date").arg("-u").arg("+%Y-%m-%d %H:%M UTC").output().ok().map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default();
    format!("Machine: {cpu}, {cores} cores available, {mem_gb:.0} GB RAM; measured {date}.")
}

fn walk_size(dir: &std::path::Path) -> u64 {
    let mut total = 0;
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            total += if p.is_dir() { walk_size(&p) } else { e.metadata().map(|m| m.len()).unwrap_or(0) };
        }
    }
    total
}

/// Payload MB/s the recorder sustains: one publisher session pushes every
/// message (lossless QoS, so it is paced by the recorder's backpressure) to a
/// recorder in this process over loopback TCP; timed from the first put until
/// the recorder has taken the last message.
struct RecorderRate {
    taken_mbs: f64,
    durable_mbs: f64,
}

async fn recorder_throughput(msgs: &[(Stream, Vec<u8>)], payload: u64, out: &std::path::Path) -> Result<RecorderRate> {
    use std::sync::atomic::AtomicU64;
    use std::sync::Arc;
    use temu_runtime::{free_port, ServiceContext, Shutdown, ZenohConfig};

    let port = free_port()?;
    let zenoh = ZenohConfig::loopback(Some(port), &[]);
    // Nothing is in flight once the last message is taken: a short drain, so that "durable" is the conversion.
    let cfg = temu_recorder::RecorderConfig { zenoh: zenoh.clone(), out: out.to_path_buf(), drain_ms: 20, ..Default::default() };
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start("recorder", Some("bench"), &zenoh, shutdown).await?;
    let progress = Arc::new(AtomicU64::new(0));
    let p = progress.clone();
    let recorder = tokio::spawn(async move {
        let r = temu_recorder::run_with_progress(cfg, &ctx, p).await;
        let _ = ctx.close().await;
        r
    });
    let (session, t) = publish_all(port, msgs, &progress, "the recorder").await?;
    let secs = t.elapsed().as_secs_f64();
    trigger.trigger();
    let summary = recorder.await??;
    let durable = t.elapsed().as_secs_f64();
    anyhow::ensure!(summary.messages == msgs.len() as u64 && summary.unconverted_logs == 0, "the recorder did not record everything: {summary:?}");
    session.close().await.map_err(temu_runtime::zerr)?;
    Ok(RecorderRate { taken_mbs: payload as f64 / 1e6 / secs, durable_mbs: payload as f64 / 1e6 / durable })
}

/// One session connected to `port` puts every message (one lossless stream
/// publisher per stream, once each has a subscriber) and waits until `taken`
/// has counted them all; returns the session and when the first put went out.
async fn publish_all(
    port: u16,
    msgs: &[(Stream, Vec<u8>)],
    taken: &std::sync::atomic::AtomicU64,
    who: &str,
) -> Result<(zenoh::Session, Instant)> {
    use temu_runtime::qos::{declare_stream_publisher, QosProfile};
    let session = temu_runtime::ZenohConfig::loopback(None, &[port]).open().await?;
    let robot = crate::sim_cmd::robot_id(0);
    let mut pubs = std::collections::BTreeMap::new();
    for s in Stream::ALL {
        pubs.insert(s, declare_stream_publisher(&session, &robot, s, QosProfile::Lossless).await?);
    }
    let deadline = Instant::now() + std::time::Duration::from_secs(10);
    for p in pubs.values() {
        while !p.matching_status().await.map_err(temu_runtime::zerr)?.matching() {
            anyhow::ensure!(Instant::now() < deadline, "{who} did not subscribe");
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
    }
    let t = Instant::now();
    for (s, bytes) in msgs {
        pubs[s].put(bytes.clone()).await.map_err(temu_runtime::zerr)?;
    }
    while taken.load(std::sync::atomic::Ordering::Relaxed) < msgs.len() as u64 {
        anyhow::ensure!(t.elapsed().as_secs() < 300, "{who} stalled");
        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
    }
    Ok((session, t))
}

/// The recorder's floor: the same publisher loop (one session, lossless QoS,
/// one put per message) into a session that only counts what arrives — what
/// Zenoh over loopback TCP carries of this mix on this machine. MB/s payload.
async fn transport_floor(msgs: &[(Stream, Vec<u8>)], payload: u64) -> Result<f64> {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;
    use temu_runtime::{free_port, ZenohConfig};

    let port = free_port()?;
    let sink = ZenohConfig::loopback(Some(port), &[]).open().await?;
    let got = Arc::new(AtomicU64::new(0));
    let mut subs = Vec::new();
    for sel in temu_schemas::keys::all_streams(None) {
        let g = got.clone();
        subs.push(sink.declare_subscriber(sel).callback(move |_| {
            g.fetch_add(1, Ordering::Relaxed);
        }).await.map_err(temu_runtime::zerr)?);
    }
    let (session, t) = publish_all(port, msgs, &got, "the counting subscriber").await?;
    let secs = t.elapsed().as_secs_f64();
    drop(subs);
    session.close().await.map_err(temu_runtime::zerr)?;
    sink.close().await.map_err(temu_runtime::zerr)?;
    Ok(payload as f64 / 1e6 / secs)
}

/// Replay `--fast` of the bench archive to a subscriber in this process:
/// (× real time, MB/s payload), timed until the subscriber has every message.
async fn replay_speed(archive: &std::path::Path, total: u64, payload: u64, sim_seconds: f64) -> Result<(f64, f64)> {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;
    use temu_runtime::{free_port, ServiceContext, Shutdown, ZenohConfig};

    let port = free_port()?;
    let sub_session = ZenohConfig::loopback(Some(port), &[]).open().await?;
    let got = Arc::new(AtomicU64::new(0));
    let mut subs = Vec::new();
    for sel in temu_schemas::keys::all_streams(None) {
        let g = got.clone();
        subs.push(
            sub_session
                .declare_subscriber(sel)
                .callback(move |_| {
                    g.fetch_add(1, Ordering::Relaxed);
                })
                .await
                .map_err(temu_runtime::zerr)?,
        );
    }
    let zenoh = ZenohConfig::loopback(None, &[port]);
    let (_trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start("replay", Some("bench"), &zenoh, shutdown).await?;
    let cfg = temu_replay::ReplayConfig {
        zenoh,
        archive: archive.to_path_buf(),
        fast: true,
        await_subscribers_s: 10.0,
        ..Default::default()
    };
    let t = Instant::now();
    temu_replay::run(cfg, &ctx).await?;
    while got.load(Ordering::Relaxed) < total {
        anyhow::ensure!(t.elapsed().as_secs() < 300, "subscriber stalled at {} of {total}", got.load(Ordering::Relaxed));
        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
    }
    let secs = t.elapsed().as_secs_f64();
    ctx.close().await?;
    drop(subs);
    sub_session.close().await.map_err(temu_runtime::zerr)?;
    Ok((sim_seconds / secs, payload as f64 / 1e6 / secs))
}

/// What JPEG frames cost: encode and decode + resize rates, size vs rgb8.
struct JpegCosts {
    encode_per_s: f64,
    decode_per_s: f64,
    ratio: f64,
}

/// `frames` tactile frames of a simulated grasp rendered at 640×480 (PoseIt's
/// GelSight size), from the middle of the episode (in contact), encoded at
/// quality 90 as `temu ingest --jpeg-quality 90` does, then decoded and
/// resized to the seeds' 32×32 input as the windowing core does on push.
fn jpeg_costs(frames: usize) -> Result<JpegCosts> {
    let mut cfg = SimConfig::default();
    cfg.resolutions.tactile = temu_sim::config::ImageSize { width: 640, height: 480 };
    // A short episode (≈ 5 s, ≈ 150 frames of 0.9 MB): enough frames, bounded memory.
    cfg.phases.grasping_s = 1.5;
    cfg.phases.pose_s = 1.0;
    cfg.phases.stability_s = 1.5;
    cfg.phases.retract_s = 0.5;
    cfg.phases.release_s = 0.5;
    cfg.phases.jitter_s = 0.0;
    let sim = Simulator::new(cfg, 0, 0)?;
    let plan = sim.plans().next().expect("plans are infinite");
    let ep = sim.generate(&plan);
    let tactile: Vec<temu_schemas::ImageFrame> = ep
        .messages
        .iter()
        .filter_map(|m| match m {
            Message::Tactile(f) => Some(f.clone()),
            _ => None,
        })
        .collect();
    let start = tactile.len().saturating_sub(frames) / 2;
    let raw: Vec<_> = tactile.into_iter().skip(start).take(frames).collect();
    anyhow::ensure!(!raw.is_empty(), "the simulator rendered no tactile frame");
    let t = Instant::now();
    let jpegs = raw.iter().map(|f| temu_window::image::encode_jpeg(f, 90)).collect::<Result<Vec<_>, _>>()?;
    let encode_per_s = raw.len() as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    for j in &jpegs {
        std::hint::black_box(temu_window::image::prepare(j, 32, 32)?);
    }
    let decode_per_s = jpegs.len() as f64 / t.elapsed().as_secs_f64();
    let ratio = jpegs.iter().map(|j| j.data.len()).sum::<usize>() as f64 / raw.iter().map(|f| f.data.len()).sum::<usize>() as f64;
    Ok(JpegCosts { encode_per_s, decode_per_s, ratio })
}

/// Dataset-build windows/s over the bench archive, and the time a streaming
/// push takes when it completes a window (assembly of the window), p50/p99.
fn window_costs(archive: &std::path::Path, out: &std::path::Path) -> Result<(DatasetCosts, f64, f64)> {
    use temu_schemas::window::WindowSpec;
    let spec = WindowSpec::seeds_default();
    let rate = |layout: temu_dataset::Layout| -> Result<(f64, f64)> {
        let dir = out.join(layout.name());
        let opts = temu_dataset::BuildOptions { sliding: true, layout, ..temu_dataset::BuildOptions::new(archive, spec.clone(), &dir) };
        let t = Instant::now();
        let summary = temu_dataset::build(&opts, |_, _| {})?;
        let per_s = summary.windows as f64 / t.elapsed().as_secs_f64();
        Ok((per_s, walk_size(&dir) as f64 / summary.windows.max(1) as f64 / 1e3))
    };
    let (frames_per_s, frames_kb) = rate(temu_dataset::Layout::Frames)?;
    let (rows_per_s, rows_kb) = rate(temu_dataset::Layout::Rows)?;
    let costs = DatasetCosts { frames_per_s, frames_kb, rows_per_s, rows_kb };

    let a = Archive::open(archive)?;
    let robot = crate::sim_cmd::robot_id(0);
    let mut streamer = temu_window::Streamer::new(spec).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut out_windows = Vec::new();
    let mut emit_us = Vec::new();
    for msg in temu_archive::MergedReader::new(&a, &robot, &Stream::ALL)? {
        let msg = msg?;
        let t = Instant::now();
        streamer.push(&msg, &mut out_windows);
        if !out_windows.is_empty() {
            emit_us.push(t.elapsed().as_secs_f64() * 1e6 / out_windows.len() as f64);
            out_windows.clear();
        }
    }
    let d = crate::bench_pipeline::Dist::of(emit_us);
    Ok((costs, d.p50, d.p99))
}

/// `temu dataset build --sliding` over the bench archive in both layouts: windows/s and kB on disk per window.
struct DatasetCosts {
    frames_per_s: f64,
    frames_kb: f64,
    rows_per_s: f64,
    rows_kb: f64,
}
