//! Test kit shared by the service crates' tests and the cross-service tests in
//! `tests/tests/`: short simulated archives, loopback Zenoh session pairs
//! (the subscriber side listens, the service side connects; no multicast), and
//! collecting what arrives; [`procs`]: real `temu` processes.

pub mod procs;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use temu_archive::{ArchiveWriter, WriterOptions};
use temu_runtime::{free_port, ServiceContext, Shutdown, ShutdownTrigger, ZenohConfig};
use temu_schemas::keys::{self, RobotId, Topic};
use temu_schemas::{wire, Message, Stream};
use temu_sim::{EventSeq, SimConfig, Simulator};
use tokio::time::Instant;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

pub fn robot(id: &str) -> RobotId {
    RobotId::new(id).unwrap()
}

/// A fast simulator: 0.5 s phases (2.5 s episodes), no jitter, one oracle rollout.
pub fn short_sim() -> SimConfig {
    let mut c = SimConfig::default();
    c.phases.grasping_s = 0.5;
    c.phases.pose_s = 0.5;
    c.phases.stability_s = 0.5;
    c.phases.retract_s = 0.5;
    c.phases.release_s = 0.5;
    c.phases.jitter_s = 0.0;
    c.oracle_rollouts = 1;
    c
}

/// The messages robot `i` produces in its first `episodes` episodes, as
/// `temu sim` numbers them.
pub fn simulate(cfg: &SimConfig, seed: u64, i: u64, episodes: usize) -> Vec<Message> {
    let sim = Simulator::new(cfg.clone(), seed, i).unwrap();
    let mut seq = EventSeq::default();
    let mut out = Vec::new();
    for plan in sim.plans().take(episodes) {
        let mut ep = sim.generate(&plan);
        seq.assign(&mut ep);
        out.extend(ep.messages);
    }
    out
}

/// Writes robots r0…r{robots-1} × `episodes` into a new archive at `dir`
/// (as `temu sim` does); returns every robot's messages in production order.
pub fn write_archive(dir: &Path, robots: u64, episodes: usize, opts: WriterOptions) -> BTreeMap<RobotId, Vec<Message>> {
    let cfg = short_sim();
    let mut w = ArchiveWriter::create(dir, opts, serde_json::json!({"kind": "sim", "seed": 7})).unwrap();
    let mut all = BTreeMap::new();
    for i in 0..robots {
        let r = robot(&format!("r{i}"));
        let msgs = simulate(&cfg, 7, i, episodes);
        for m in &msgs {
            w.write(&r, m.clone()).unwrap();
        }
        all.insert(r, msgs);
    }
    w.finish().unwrap();
    all
}

/// The order replay documents: (stamp_ns, robot id, stream tag, seq).
pub fn order_key(r: &RobotId, m: &Message) -> (i64, RobotId, u8, u64) {
    (m.header().stamp_ns, r.clone(), m.stream().tag(), m.header().seq)
}

pub fn documented_order(mut v: Vec<(RobotId, Message)>) -> Vec<(RobotId, Message)> {
    v.sort_by_key(|(r, m)| order_key(r, m));
    v
}

pub fn flatten(all: &BTreeMap<RobotId, Vec<Message>>) -> Vec<(RobotId, Message)> {
    all.iter().flat_map(|(r, ms)| ms.iter().map(move |m| (r.clone(), m.clone()))).collect()
}

pub struct Net {
    pub ctx: ServiceContext,
    pub trigger: ShutdownTrigger,
    pub sub_session: Session,
    pub sub: Subscriber<FifoChannelHandler<Sample>>,
}

/// Opens the subscriber session (listening on a free port, subscribed to the
/// whole fleet) and the service's context (connecting to it), and waits until
/// the service side knows the subscription.
pub async fn net(service: &str) -> Net {
    let port = free_port().unwrap();
    let sub_session = ZenohConfig::loopback(Some(port), &[]).open().await.unwrap();
    let sub = sub_session.declare_subscriber(keys::fleet()).with(FifoChannel::new(1 << 16)).await.unwrap();
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start(service, Some("test"), &ZenohConfig::loopback(None, &[port]), shutdown).await.unwrap();
    wait_matching(&ctx.session).await;
    Net { ctx, trigger, sub_session, sub }
}

/// A session with no peers (for runs that must fail before publishing).
pub async fn lonely_ctx(service: &str) -> (ServiceContext, ShutdownTrigger) {
    let (trigger, shutdown) = Shutdown::new();
    let ctx = ServiceContext::start(service, Some("test"), &ZenohConfig::loopback(None, &[]), shutdown).await.unwrap();
    (ctx, trigger)
}

/// Polls a probe publisher's matching status until the remote subscriber is
/// known here (publishers declared afterwards then reach it).
pub async fn wait_matching(session: &Session) {
    let probe = session.declare_publisher(keys::stream_key(&robot("probe"), Stream::ForceTorque)).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !probe.matching_status().await.unwrap().matching() {
        assert!(Instant::now() < deadline, "the subscriber never became visible to the publishing session");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Decodes a sample and checks that its key names the message's stream.
pub fn decode(sample: &Sample) -> (RobotId, Message) {
    let (r, topic) = keys::parse(sample.key_expr().as_str()).unwrap();
    let msg = wire::decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(topic, Topic::Stream(msg.stream()), "message on the wrong key {}", sample.key_expr());
    (r, msg)
}

/// Receives exactly `n` messages (in arrival order) or fails after `timeout`.
pub async fn collect(sub: &Subscriber<FifoChannelHandler<Sample>>, n: usize, timeout: Duration) -> Vec<(RobotId, Message)> {
    let deadline = Instant::now() + timeout;
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        match tokio::time::timeout_at(deadline, sub.recv_async()).await {
            Ok(s) => out.push(decode(&s.unwrap())),
            Err(_) => panic!("received {} of {n} messages in {timeout:?}", out.len()),
        }
    }
    out
}

/// Asserts that nothing more arrives within `grace`.
pub async fn assert_no_more(sub: &Subscriber<FifoChannelHandler<Sample>>, grace: Duration) {
    if let Ok(s) = tokio::time::timeout(grace, sub.recv_async()).await {
        let (r, m) = decode(&s.unwrap());
        panic!("unexpected extra message: robot {r}, stream {}, seq {}", m.stream(), m.header().seq);
    }
}

/// Messages of one (robot, stream), in the given order.
pub fn of_stream(v: &[(RobotId, Message)], r: &RobotId, s: Stream) -> Vec<Message> {
    v.iter().filter(|(rr, m)| rr == r && m.stream() == s).map(|(_, m)| m.clone()).collect()
}

/// Every finalised segment of robot `r0` under an archive root (each
/// stream's `part-*.parquet`).
pub fn final_segments(root: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for s in Stream::ALL {
        out.extend(temu_archive::list_segments(&root.join("robot=r0").join(format!("stream={}", s.name()))).unwrap());
    }
    out
}

/// Opens and reads every finalised segment of `r0` (panics naming the first
/// that does not); returns how many there are.
pub fn assert_final_segments_open(root: &Path) -> usize {
    let files = final_segments(root);
    for f in &files {
        let file = std::fs::File::open(f).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .unwrap_or_else(|e| panic!("{} does not open: {e}", f.display()));
        for b in reader {
            b.unwrap_or_else(|e| panic!("{} does not read: {e}", f.display()));
        }
    }
    files.len()
}
