//! A real `temu record` process, SIGKILLed mid-recording: every file with a
//! final name still opens, `temu archive check` reports what the crash left,
//! `temu archive recover` (or the next recorder start) salvages it, and
//! nothing recorded is ever overwritten or duplicated.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use temu_archive::Archive;
use temu_runtime::{free_port, ZenohConfig};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, Message, Stream};

use temu_tests::procs::temu_bin;

fn messages(n_episodes: usize) -> Vec<Message> {
    temu_tests::simulate(&temu_tests::short_sim(), 8, 0, n_episodes)
}

fn spawn_recorder(out: &Path, port: u16) -> Child {
    Command::new(temu_bin())
        .args(["record", "--out", out.to_str().unwrap(), "--listen", &format!("tcp/127.0.0.1:{port}"), "--no-multicast"])
        .args(["--rotate-secs", "0.3"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn temu record")
}

/// Connects to the recorder and publishes `msgs` at about `per_sec` messages/s.
async fn publish(port: u16, msgs: &[Message], per_sec: f64) {
    let session = ZenohConfig::loopback(None, &[port]).open().await.unwrap();
    let robot = RobotId::new("r0").unwrap();
    let mut pubs = std::collections::BTreeMap::new();
    for s in Stream::ALL {
        let p = temu_runtime::qos::declare_stream_publisher(&session, &robot, s, temu_runtime::qos::QosProfile::Lossless)
            .await
            .unwrap();
        pubs.insert(s, p);
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while !pubs[&Stream::Events].matching_status().await.unwrap().matching()
        || !pubs[&Stream::ForceTorque].matching_status().await.unwrap().matching()
    {
        assert!(Instant::now() < deadline, "recorder never subscribed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let start = Instant::now();
    for (i, m) in msgs.iter().enumerate() {
        pubs[&m.stream()].put(wire::encode(m)).await.unwrap();
        let due = start + Duration::from_secs_f64(i as f64 / per_sec);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            tokio::time::sleep(wait).await;
        }
    }
    session.close().await.unwrap();
}

fn temu(args: &[&str]) -> std::process::Output {
    Command::new(temu_bin()).args(args).env("RUST_LOG", "warn").output().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigkill_leaves_readable_files_and_recover_salvages_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    let msgs = messages(3);
    let (first, second) = msgs.split_at(msgs.len() / 2);

    // Run 1: killed mid-recording.
    let port = free_port().unwrap();
    let mut rec = spawn_recorder(&out, port);
    publish(port, first, 2500.0).await;
    tokio::time::sleep(Duration::from_millis(150)).await;
    rec.kill().unwrap(); // SIGKILL
    rec.wait().unwrap();
    temu_tests::assert_final_segments_open(&out);
    assert!(!temu_tests::final_segments(&out).is_empty(), "rotation every 0.3 s published segments before the kill");
    let check = temu(&["archive", "check", out.to_str().unwrap()]);
    let report = String::from_utf8_lossy(&check.stdout).into_owned();
    assert_eq!(check.status.code(), Some(1), "check reports the crash: {report}");
    assert!(report.contains("write-ahead log") && report.contains("no manifest"), "{report}");

    // Run 2 on the same folder: the recorder salvages run 1 first, never
    // overwrites its segments, and is killed again.
    let before: Vec<(PathBuf, Vec<u8>)> = temu_tests::final_segments(&out).into_iter().map(|f| { let b = std::fs::read(&f).unwrap(); (f, b) }).collect();
    let port = free_port().unwrap();
    let mut rec = spawn_recorder(&out, port);
    publish(port, second, 2500.0).await;
    tokio::time::sleep(Duration::from_millis(150)).await;
    rec.kill().unwrap();
    rec.wait().unwrap();
    for (f, bytes) in &before {
        assert_eq!(&std::fs::read(f).unwrap(), bytes, "{} was changed", f.display());
    }
    temu_tests::assert_final_segments_open(&out);

    let o = temu(&["archive", "recover", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = temu(&["archive", "check", out.to_str().unwrap()]);
    assert!(o.status.success(), "after recover: {}", String::from_utf8_lossy(&o.stdout));

    // Everything published while a recorder was up is there, once, in order.
    let archive = Archive::open(&out).unwrap();
    let robot = RobotId::new("r0").unwrap();
    for s in Stream::ALL {
        let want: Vec<&Message> = msgs.iter().filter(|m| m.stream() == s).collect();
        let got = archive.read_stream(&robot, s).unwrap();
        assert_eq!(got.len(), want.len(), "{s}: recovered {} of {} messages", got.len(), want.len());
        assert!(got.iter().zip(&want).all(|(g, w)| g == *w), "{s}: recovered messages differ");
    }
    assert_eq!(archive.read_episodes(&robot).unwrap().len(), 3);
}
