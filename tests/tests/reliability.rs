//! `make reliability` (ignored by `make test`: minutes of machine time).
//!
//! The recorder SIGKILLed `TEMU_KILLS` (default 100) times at random moments
//! while a publisher streams simulated sensor data through a router at a
//! steady rate; each restart on the same folder recovers what the last one
//! left. Then: every finalised file opens and reads, `temu archive check`
//! is clean, no message is recorded twice, and every message published while
//! a recorder was subscribed — except those of the last flush interval
//! before each kill — is in the archive. Prints the figures RELIABILITY.md
//! holds.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use temu_archive::Archive;
use temu_runtime::supervise::Signal;
use temu_runtime::{Mode, ZenohConfig};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, Message, Stream};
use temu_tests::procs::{client_args, router, temu_bin, Proc};

/// The recorder's flush interval (its default).
const FLUSH_MS: u64 = 100;
/// Transport and scheduling slack on top of it.
const SLACK_MS: u64 = 100;
const RATE_PER_S: f64 = 2_000.0;

/// xorshift64*: random kill moments without a dependency.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "minutes of machine time: run by `make reliability`"]
async fn recorder_sigkilled_at_random_moments_loses_at_most_a_flush_interval() {
    let kills: usize = std::env::var("TEMU_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(100);
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let out = dir.path().join("archive");
    let (_router, port) = router(&logs);
    // Nothing but the recorder subscribes to these keys here.
    let record_args = || {
        let mut a: Vec<String> = ["record", "--out", out.to_str().unwrap()].map(String::from).to_vec();
        a.extend(client_args(port));
        a
    };

    // The publisher: simulated messages of r0, paced; each put stamped with when it went out.
    let msgs: Vec<Message> = temu_tests::simulate(&temu_tests::short_sim(), 5, 0, 400);
    let published: Arc<Mutex<Vec<(Instant, Stream, u64)>>> = Arc::new(Mutex::new(Vec::new()));
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let session = ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client).open().await.unwrap();
    let robot = RobotId::new("r0").unwrap();
    let mut pubs = BTreeMap::new();
    for s in Stream::ALL {
        let p = temu_runtime::qos::declare_stream_publisher(&session, &robot, s, temu_runtime::qos::QosProfile::Lossless).await.unwrap();
        pubs.insert(s, p);
    }
    let pubs = Arc::new(pubs);
    let publisher = {
        let (published, stop, pubs) = (published.clone(), stop.clone(), pubs.clone());
        tokio::spawn(async move {
            let start = Instant::now();
            for (i, m) in msgs.iter().cycle().take(usize::MAX).enumerate() {
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                // Later laps: the same messages, later stamps and seqs (a longer recording).
                let lap = (i / msgs.len()) as i64;
                let mut m = m.clone();
                m.header_mut().stamp_ns += lap * 1_000_000_000_000;
                m.header_mut().seq += lap as u64 * 10_000_000;
                pubs[&m.stream()].put(wire::encode(&m)).await.unwrap();
                published.lock().unwrap().push((Instant::now(), m.stream(), m.header().seq));
                let due = start + Duration::from_secs_f64(i as f64 / RATE_PER_S);
                if let Some(w) = due.checked_duration_since(Instant::now()) {
                    tokio::time::sleep(w).await;
                }
            }
        })
    };

    let mut rng = Rng(0x5EED_7E3A);
    // (subscribed, killed) per run.
    let mut runs: Vec<(Instant, Instant)> = Vec::new();
    let mut recovered_runs = 0;
    for k in 0..=kills {
        let name = format!("record-{k}");
        let rec = Proc::spawn(&name, &logs, &record_args());
        // Subscribed: the publishers match it (the previous one is dead by now).
        let deadline = Instant::now() + Duration::from_secs(30);
        while !matching(&pubs).await {
            assert!(Instant::now() < deadline, "recorder {k} never subscribed:\n{}", rec.log_text());
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let up = Instant::now();
        tokio::time::sleep(Duration::from_secs_f64(0.2 + 1.3 * rng.next_f64())).await;
        if k == kills {
            // The last run stops cleanly.
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            publisher.await.unwrap();
            let log = rec.stop(Duration::from_secs(60));
            recovered_runs += usize::from(log.contains("recovered an interrupted recording"));
            runs.push((up, Instant::now() + Duration::from_secs(3600)));
            break;
        }
        let killed = Instant::now();
        rec.0.signal(Signal::SIGKILL).unwrap();
        let log = {
            let mut rec = rec;
            let _ = rec.0.wait(Duration::from_secs(10));
            rec.log_text()
        };
        recovered_runs += usize::from(log.contains("recovered an interrupted recording"));
        runs.push((up, killed));
        // The router has dropped the dead recorder's subscription before the next one starts.
        let deadline = Instant::now() + Duration::from_secs(30);
        while any_matching(&pubs).await {
            assert!(Instant::now() < deadline, "the killed recorder's subscription never went away");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    session.close().await.unwrap();

    let files = temu_tests::assert_final_segments_open(&out);
    let check = Command::new(temu_bin()).args(["archive", "check", out.to_str().unwrap()]).output().unwrap();
    assert!(check.status.success(), "archive check after the clean stop: {}", String::from_utf8_lossy(&check.stdout));
    let archive = Archive::open(&out).unwrap();
    let mut recorded: BTreeSet<(u8, u64)> = BTreeSet::new();
    let mut total = 0usize;
    for s in Stream::ALL {
        let got = archive.read_stream(&robot, s).unwrap();
        total += got.len();
        for m in &got {
            assert!(recorded.insert((s.tag(), m.header().seq)), "{s} seq {} recorded twice", m.header().seq);
        }
    }
    let published = published.lock().unwrap().clone();
    let grace = Duration::from_millis(FLUSH_MS + SLACK_MS);
    let (mut should, mut lost, mut in_window, mut lost_in_window) = (0usize, 0usize, 0usize, 0usize);
    for (at, s, seq) in &published {
        let Some((_, killed)) = runs.iter().find(|(up, killed)| at >= up && at < killed) else { continue };
        let have = recorded.contains(&(s.tag(), *seq));
        if *at + grace < *killed {
            should += 1;
            lost += usize::from(!have);
        } else {
            in_window += 1;
            lost_in_window += usize::from(!have);
        }
    }
    println!(
        "reliability: {kills} SIGKILLs; {} messages published ({should} while a recorder was up, before its last flush \
         interval), {total} recorded; lost {lost} of those, {lost_in_window} of {in_window} in the last {} ms before a kill; \
         {files} finalised files all open; {recovered_runs} starts recovered an interrupted recording; archive check clean",
        published.len(),
        FLUSH_MS + SLACK_MS
    );
    assert_eq!(lost, 0, "messages published while a recorder was up, more than one flush interval before its kill, were lost");
    assert!(recovered_runs >= kills / 2, "only {recovered_runs} of {kills} restarts recovered anything");
}

type Pubs = BTreeMap<Stream, zenoh::pubsub::Publisher<'static>>;

/// Whether a recorder is subscribed to every stream of r0.
async fn matching(pubs: &Pubs) -> bool {
    for p in pubs.values() {
        if !p.matching_status().await.is_ok_and(|m| m.matching()) {
            return false;
        }
    }
    true
}

async fn any_matching(pubs: &Pubs) -> bool {
    for p in pubs.values() {
        if p.matching_status().await.is_ok_and(|m| m.matching()) {
            return true;
        }
    }
    false
}
