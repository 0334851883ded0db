//! The services as real processes over Zenoh on loopback TCP (multicast off,
//! free ports) and a router's Unix socket: a live simulation recorded equals
//! `temu sim` offline with the same seed, message for message; an archive
//! replayed and recorded comes back the same.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use temu_archive::{repair, Archive};
use temu_runtime::free_port;
use temu_runtime::supervise::{send_signal, Signal};
use temu_schemas::Stream;

use temu_tests::procs::temu_bin;

fn temu(args: &[&str]) -> Output {
    Command::new(temu_bin()).args(args).env("RUST_LOG", "warn").output().unwrap()
}

fn spawn(args: &[&str]) -> Child {
    Command::new(temu_bin()).args(args).env("RUST_LOG", "warn").stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().unwrap()
}

fn recorder(out: &Path, port: u16) -> Child {
    spawn(&["record", "--out", out.to_str().unwrap(), "--listen", &format!("tcp/127.0.0.1:{port}"), "--no-multicast"])
}

/// SIGTERM, then wait (bounded) for a clean exit.
fn stop(mut child: Child) -> Output {
    send_signal(child.id(), Signal::SIGTERM).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        assert!(Instant::now() < deadline, "service did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn run_to_end(child: Child, what: &str) -> Output {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{what} failed");
    out
}

/// Every stream and the episodes of `a` equal those of `b` (ignoring the
/// simulator-only hidden physics columns, which live events cannot carry).
fn assert_same_archive(a: &Path, b: &Path) {
    let a = Archive::open(a).unwrap();
    let b = Archive::open(b).unwrap();
    let robots = a.robots().unwrap();
    assert_eq!(robots, b.robots().unwrap());
    for robot in &robots {
        for s in Stream::ALL {
            let x = a.read_stream(robot, s).unwrap();
            let y = b.read_stream(robot, s).unwrap();
            assert_eq!(x.len(), y.len(), "{robot}/{s}: message count");
            assert!(x == y, "{robot}/{s}: messages differ");
        }
        let strip = |mut v: Vec<temu_schemas::episodes::EpisodeRecord>| {
            v.iter_mut().for_each(|r| r.hidden = None);
            v
        };
        assert_eq!(strip(a.read_episodes(robot).unwrap()), strip(b.read_episodes(robot).unwrap()), "{robot}: episodes");
    }
}

#[test]
fn live_simulation_recorded_equals_offline_simulation() {
    recorded_equals_offline(&[]);
}

/// Frames published as JPEG (`temu ingest --jpeg-quality`) are recorded as
/// the same bytes `temu sim --jpeg-quality` writes offline: nothing on the
/// way (wire, Zenoh, WAL, Parquet) re-encodes them.
#[test]
fn live_jpeg_frames_are_recorded_byte_for_byte() {
    recorded_equals_offline(&["--jpeg-quality", "90"]);
}

/// `temu sim` of 2 robots × 2 episodes with `seed` (and `extra` flags) into `out`.
fn sim_offline(out: &Path, seed: &str, extra: &[&str]) {
    let mut args = vec!["sim", "--episodes", "2", "--robots", "2", "--seed", seed, "--out", out.to_str().unwrap()];
    args.extend(extra);
    assert!(temu(&args).status.success());
}

/// The same 2 × 2 episodes published live, lossless and as fast as the subscribers take them (once one is there),
/// with the Zenoh flags `zenoh` (and `extra`), run to the end.
fn ingest_to_end(seed: &str, zenoh: &[&str], extra: &[&str]) {
    let mut args = vec!["ingest", "--robots", "2", "--seed", seed, "--episodes", "2", "--fast", "--qos", "lossless", "--await-subscribers", "20"];
    args.extend(zenoh);
    args.extend(extra);
    let out = run_to_end(spawn(&args), "temu ingest");
    assert!(String::from_utf8_lossy(&out.stdout).contains("4 episodes"), "{}", String::from_utf8_lossy(&out.stdout));
}

fn recorded_equals_offline(extra: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let offline = tmp.path().join("offline");
    let live = tmp.path().join("live");
    sim_offline(&offline, "5", extra);

    let port = free_port().unwrap();
    let rec = recorder(&live, port);
    let connect = format!("tcp/127.0.0.1:{port}");
    ingest_to_end("5", &["--connect", &connect, "--no-multicast"], extra);
    let out = stop(rec);
    assert!(out.status.success(), "recorder exit");
    assert_same_archive(&offline, &live);
    if !extra.is_empty() {
        let a = Archive::open(&live).unwrap();
        let r0 = a.robots().unwrap()[0].clone();
        let frames = a.read_stream(&r0, Stream::Tactile).unwrap();
        assert!(!frames.is_empty() && frames.iter().all(|m| m.as_image().is_some_and(|f| f.encoding == temu_schemas::ImageEncoding::Jpeg)));
    }
    let report = repair::check(&live).unwrap();
    assert!(report.findings.is_empty(), "{:?}", report.findings);
}

/// The shipped layout (deploy/systemd/temu-router.service): a router listening on TCP for robots and on a
/// Unix socket for the services on its own host. A robot's ingest over TCP, a service over the Unix socket
/// (the recorder, which shows every message): every message arrives, as `temu sim` writes it offline.
#[test]
fn services_on_the_routers_host_connect_over_its_unix_socket() {
    let tmp = tempfile::tempdir().unwrap();
    let offline = tmp.path().join("offline");
    let live = tmp.path().join("live");
    sim_offline(&offline, "7", &[]);
    let sock = tmp.path().join("router.sock");
    let unix = format!("unixsock-stream/{}", sock.display());
    let port = free_port().unwrap();
    let tcp = format!("tcp/127.0.0.1:{port}");
    let router = spawn(&["router", "--listen", &tcp, "--listen", &unix, "--no-multicast"]);
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::os::unix::net::UnixStream::connect(&sock).is_err() || std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "the router never listened on {unix} and {tcp}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let rec = spawn(&["record", "--out", live.to_str().unwrap(), "--mode", "client", "--connect", &unix, "--no-multicast"]);
    ingest_to_end("7", &["--mode", "client", "--connect", &tcp, "--no-multicast"], &[]);
    assert!(stop(rec).status.success(), "recorder exit");
    assert!(stop(router).status.success(), "router exit");
    assert_same_archive(&offline, &live);
}

#[test]
fn archive_replayed_and_recorded_comes_back_the_same() {
    let tmp = tempfile::tempdir().unwrap();
    let original = tmp.path().join("original");
    let again = tmp.path().join("again");
    sim_offline(&original, "6", &[]);
    let port = free_port().unwrap();
    let rec = recorder(&again, port);
    let connect = format!("tcp/127.0.0.1:{port}");
    let replay = spawn(&[
        "replay", original.to_str().unwrap(), "--fast", "--await-subscribers", "20", "--connect", &connect, "--no-multicast",
    ]);
    let out = run_to_end(replay, "temu replay");
    assert!(String::from_utf8_lossy(&out.stdout).contains("replayed"), "{}", String::from_utf8_lossy(&out.stdout));
    let out = stop(rec);
    assert!(out.status.success());
    assert_same_archive(&original, &again);
}

#[test]
fn replay_remaps_robots_and_filters_streams() {
    let tmp = tempfile::tempdir().unwrap();
    let original = tmp.path().join("original");
    let again = tmp.path().join("again");
    let o = temu(&["sim", "--episodes", "1", "--robots", "2", "--seed", "7", "--out", original.to_str().unwrap()]);
    assert!(o.status.success());
    let port = free_port().unwrap();
    let rec = recorder(&again, port);
    let connect = format!("tcp/127.0.0.1:{port}");
    let replay = spawn(&[
        "replay", original.to_str().unwrap(), "--fast", "--robot", "r1", "--remap", "r1=r7", "--stream", "ft", "--stream", "events",
        "--await-subscribers", "20", "--connect", &connect, "--no-multicast",
    ]);
    run_to_end(replay, "temu replay");
    stop(rec);
    let a = Archive::open(&original).unwrap();
    let b = Archive::open(&again).unwrap();
    let r1 = temu_schemas::keys::RobotId::new("r1").unwrap();
    let r7 = temu_schemas::keys::RobotId::new("r7").unwrap();
    assert_eq!(b.robots().unwrap(), vec![r7.clone()]);
    assert_eq!(b.streams(&r7), vec![Stream::ForceTorque, Stream::Events]);
    assert_eq!(a.read_stream(&r1, Stream::ForceTorque).unwrap(), b.read_stream(&r7, Stream::ForceTorque).unwrap());
}

#[test]
fn bad_service_flags_are_refused_clearly() {
    let o = temu(&["replay", "/nonexistent/archive", "--fast"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/archive"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = temu(&["ingest", "--rate", "0"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("sim.rate"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = temu(&["replay", "x", "--stream", "sonar"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("sonar"));
    let o = temu(&["record"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("out"), "{}", String::from_utf8_lossy(&o.stderr));
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("rec.toml");
    std::fs::write(&cfg, "out = \"x\"\nrotate_sec = 5\n").unwrap();
    let o = temu(&["record", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("rec.toml") && e.contains("rotate_sec"), "{e}");
}

/// A service that finds no one says so once, naming its mode, its scouting and the flag that connects it.
#[test]
fn a_lonely_service_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, temu_tests::procs::temu_ok(&["dataset", "default-spec"]).stdout).unwrap();
    let p = temu_tests::procs::Proc::spawn(
        "window",
        &dir.path().join("logs"),
        &["window".into(), "--spec".into(), spec.display().to_string(), "--no-multicast".into()],
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while !p.log_text().contains("found no peer or router") {
        assert!(Instant::now() < deadline, "no warning:\n{}", p.log_text());
        std::thread::sleep(Duration::from_millis(100));
    }
    let log = p.stop(Duration::from_secs(30));
    assert!(log.contains("mode peer, multicast scouting off") && log.contains("--connect tcp/ROUTER_HOST:7447"), "{log}");
    assert_eq!(log.matches("found no peer or router").count(), 1, "said once");
}
