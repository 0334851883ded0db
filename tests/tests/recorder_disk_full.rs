//! A real `temu record` process on a small filesystem (a tmpfs the test
//! mounts, so it needs root — as CI runs) that fills up mid-recording: the
//! recorder says so clearly, holds every message it received, its segment
//! conversions fail and are retried, and once space returns it resumes by
//! itself; after a clean stop the archive checks clean and holds every
//! message published, once, in order.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use temu_archive::Archive;
use temu_runtime::{free_port, ZenohConfig};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, Message, Stream};
use temu_tests::procs::{temu_bin, Proc};

struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Tmpfs {
        std::fs::create_dir_all(at).unwrap();
        let o = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(at).output().unwrap();
        assert!(
            o.status.success(),
            "mounting a {size} tmpfs failed (this test needs root, as CI runs): {}",
            String::from_utf8_lossy(&o.stderr)
        );
        Tmpfs(at.to_path_buf())
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_disk_pauses_recording_and_nothing_received_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let fs = Tmpfs::mount(&dir.path().join("fs"), "6m");
    let out = fs.0.join("archive");
    // The filesystem taken but for 128 KB: filled until the OS refuses, then
    // trimmed, so the first flushes overflow it however fast data arrives
    // (rotations convert and free the logs, so a looser fill is timing-dependent).
    let filler = fs.0.join("filler");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&filler).unwrap();
        let chunk = vec![7u8; 64 << 10];
        let mut len = 0u64;
        while f.write_all(&chunk).is_ok() {
            len += chunk.len() as u64;
        }
        drop(f);
        let f = std::fs::OpenOptions::new().write(true).open(&filler).unwrap();
        f.set_len(len.saturating_sub(128 << 10)).unwrap();
    }

    let logs = dir.path().join("logs");
    let port = free_port().unwrap();
    let rec = Proc::spawn(
        "record",
        &logs,
        &[
            "record", "--out", out.to_str().unwrap(), "--listen", &format!("tcp/127.0.0.1:{port}"), "--no-multicast", "--rotate-secs", "0.5",
        ]
        .map(String::from),
    );

    // Simulated messages of one robot: ~4 MB of payload, more than the space left.
    let mut msgs: Vec<Message> = Vec::new();
    let mut ep = 0;
    while msgs.iter().map(|m| wire::encode(m).len()).sum::<usize>() < 4 << 20 {
        ep += 1;
        msgs = temu_tests::simulate(&temu_tests::short_sim(), 3, 0, ep);
    }
    let session = ZenohConfig::loopback(None, &[port]).open().await.unwrap();
    let robot = RobotId::new("r0").unwrap();
    let mut pubs = std::collections::BTreeMap::new();
    for s in Stream::ALL {
        let p = temu_runtime::qos::declare_stream_publisher(&session, &robot, s, temu_runtime::qos::QosProfile::Lossless).await.unwrap();
        pubs.insert(s, p);
    }
    let deadline = Instant::now() + Duration::from_secs(30);
    for s in Stream::ALL {
        while !pubs[&s].matching_status().await.unwrap().matching() {
            assert!(Instant::now() < deadline, "recorder never subscribed");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    for m in &msgs {
        pubs[&m.stream()].put(wire::encode(m)).await.unwrap();
    }

    // The disk fills: the recorder says so, clearly.
    wait_for("the recorder to report the full disk", Duration::from_secs(60), || rec.log_text().contains("archive write failed"));
    let log = rec.log_text();
    assert!(log.contains("recording paused") && log.contains("No space left on device"), "{log}");
    // Still full when the open logs are due for rotation (every 0.5 s): their fsync and conversion fail.
    wait_for("a rotation to fail", Duration::from_secs(60), || rec.log_text().contains("segment conversion failed"));
    // Space returns: recording resumes by itself.
    std::fs::remove_file(&filler).unwrap();
    wait_for("recording to resume", Duration::from_secs(60), || rec.log_text().contains("recording resumed"));

    session.close().await.unwrap();
    let log = rec.stop(Duration::from_secs(60));
    assert!(!log.contains("left unconverted") && !log.contains("not recorded"), "{log}");

    let check = Command::new(temu_bin()).args(["archive", "check", out.to_str().unwrap()]).output().unwrap();
    assert!(check.status.success(), "archive check: {}", String::from_utf8_lossy(&check.stdout));
    let archive = Archive::open(&out).unwrap();
    for s in Stream::ALL {
        let want: Vec<&Message> = msgs.iter().filter(|m| m.stream() == s).collect();
        let got = archive.read_stream(&robot, s).unwrap();
        assert_eq!(got.len(), want.len(), "{s}: {} of {} messages recorded", got.len(), want.len());
        assert!(got.iter().zip(&want).all(|(g, w)| g == *w), "{s}: recorded messages differ");
    }
}

