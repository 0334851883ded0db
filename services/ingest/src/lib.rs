//! # temu-ingest: canonical sensor messages of a robot fleet onto Zenoh
//!
//! [`run`] publishes the sensor streams and episode events of one or many
//! robots from a source, on the keys of [`temu_schemas::keys::stream_key`],
//! wire-encoded ([`temu_schemas::wire`]), with the per-stream QoS of
//! [`temu_runtime::qos`] (`qos`, default [`QosProfile::Realtime`]).
//!
//! # Sources
//!
//! - `sim` (default): robot `i` (0-based) is `RobotId("r{i}")`, simulated by
//!   `Simulator::new(sim.sim, sim.seed, i)`, episodes 0, 1, 2, … from its
//!   plans, event seqs numbered by one [`EventSeq`] per robot. That is
//!   exactly what `temu sim --seed S --robots N` writes offline, so a
//!   recording of the live stream equals the offline archive message for
//!   message (same messages, seqs and stamps). Each episode's messages are
//!   published in the simulator's order (sensor time, then stream tag).
//! - `jpeg_quality`: the sim and ros2 sources publish raw frames as JPEG
//!   at that quality ([`temu_window::image::encode_jpeg`], encoded on the
//!   simulator's blocking thread); a recording then holds the JPEG bytes.
//! - `replay`: [`temu_replay::run`] with `replay` (which has its own `qos`,
//!   default lossless; the top-level `qos` applies to the sim source).
//!
//! # Invariants
//!
//! - Sensor timestamps come from the source (the simulator's clock starts at
//!   0 for each robot); they are never the publication moment.
//! - Pacing: per robot, the first message goes out at once at `t0`, a message
//!   stamped `s` at `t0 + (s − s_first) / rate` ([`Pacer`]); `fast` does
//!   not wait.
//! - One task per robot; it publishes episode `k` while episode `k+1` is
//!   generated on a blocking thread (at most two episodes per robot in
//!   memory).
//! - Stops after `sim.episodes` episodes per robot, or on shutdown (promptly,
//!   mid-sleep included).
//! - A failed put is logged (rate-limited), counted and skipped; a closed
//!   session ends the run with an error.

pub mod cli;
pub mod ros2;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};
use temu_replay::publish::{put_message, Pacer};
use temu_replay::{ReplayConfig, ReplaySummary};
use temu_runtime::qos::{declare_stream_publisher, QosProfile};
use temu_runtime::report::{Exposition, Metrics, Report};
use temu_runtime::telemetry::DropCounter;
use temu_runtime::{ServiceContext, Shutdown, ZenohConfig};
use temu_schemas::keys::RobotId;
use temu_schemas::Stream;
use temu_sim::{Episode, EpisodePlan, EventSeq, SimConfig, Simulator};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use zenoh::pubsub::Publisher;
use zenoh::Session;

/// The service name (liveliness token `temu/v1/@service/ingest/<instance>`).
pub const SERVICE: &str = "ingest";

/// Most robots one ingest instance simulates (as `temu sim --robots`).
pub const MAX_ROBOTS: u64 = 1024;

/// Samples the ros2 source buffers per subscription before Zenoh applies backpressure.
pub const ROS2_QUEUE: usize = 4096;

/// Where the messages come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// The embedded grasp simulator.
    #[default]
    Sim,
    /// An archive, through `temu-replay`.
    Replay,
    /// ROS 2 topics on Zenoh (zenoh-bridge-ros2dds or rmw_zenoh), by the `[ros2]` topic map.
    Ros2,
}

/// The ingest configuration; unknown keys are errors.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    pub zenoh: ZenohConfig,
    pub source: SourceKind,
    /// Settings of the `sim` source.
    pub sim: SimSourceConfig,
    /// Settings of the `replay` source (its `zenoh` table is not used: the
    /// session is the service's).
    pub replay: ReplayConfig,
    /// QoS profile of the sim and ros2 sources' publishers.
    pub qos: QosProfile,
    /// The topic map of the `ros2` source.
    pub ros2: temu_ros2::TopicMap,
    /// Encode raw image frames (rgb8, mono8) as JPEG at this quality (1..=100)
    /// before publishing them: the sim and ros2 sources (a ROS
    /// `CompressedImage` JPEG is passed through as it came either way). The
    /// windowing service decodes them; a fleet's bandwidth and archive size
    /// become a setting. Unset: raw frames as the source gives them.
    pub jpeg_quality: Option<u8>,
    /// Prometheus endpoint (`host:port`); `None` = off.
    pub prometheus: Option<String>,
    /// Summary JSON written at shutdown; `None` = not written.
    pub summary: Option<PathBuf>,
}

/// The simulator source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSourceConfig {
    /// Robots `r{first_robot} … r{first_robot+robots-1}`; 1..=[`MAX_ROBOTS`].
    pub robots: u64,
    /// The first robot's index: one ingest per robot host publishes its own
    /// robot (`first_robot = 3, robots = 1` is robot r3, exactly as robot 3
    /// of a larger run).
    pub first_robot: u64,
    pub seed: u64,
    /// Episodes per robot; `None` = until shutdown.
    pub episodes: Option<u64>,
    /// Speed: 1.0 = real time. Finite, > 0.
    pub rate: f64,
    /// As fast as possible (ignores `rate`).
    pub fast: bool,
    /// Before the first message, wait up to this many seconds for every
    /// publisher to have a subscriber (0 = start at once).
    pub await_subscribers_s: f64,
    /// The simulator's own configuration.
    pub sim: SimConfig,
    /// Fault injection: streams not published during a span of sensor time
    /// (a dead or unplugged sensor), to exercise degraded mode.
    pub mute: Vec<MuteRule>,
}

/// A stream left out between `from_s` and `to_s` (sensor seconds of each
/// robot's clock; `to_s` absent = until the end), for `robots` (empty =
/// every robot).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MuteRule {
    pub stream: Stream,
    pub from_s: f64,
    #[serde(default)]
    pub to_s: Option<f64>,
    #[serde(default)]
    pub robots: Vec<RobotId>,
}

impl MuteRule {
    /// Parses `STREAM@FROM[-TO]` (seconds), e.g. `tactile@20-40`.
    pub fn parse(s: &str) -> Result<MuteRule, String> {
        let (stream, span) = s.split_once('@').ok_or_else(|| format!("`{s}`: expected STREAM@FROM[-TO], e.g. tactile@20-40"))?;
        let stream = Stream::from_name(stream).ok_or_else(|| format!("`{s}`: unknown stream `{stream}`"))?;
        let (from, to) = match span.split_once('-') {
            Some((a, b)) => (a, Some(b)),
            None => (span, None),
        };
        let num = |x: &str| x.trim().parse::<f64>().map_err(|_| format!("`{s}`: `{x}` is not a number of seconds"));
        let rule = MuteRule { stream, from_s: num(from)?, to_s: to.map(num).transpose()?, robots: Vec::new() };
        rule.check().map_err(|e| format!("`{s}`: {e}"))?;
        Ok(rule)
    }

    fn check(&self) -> Result<(), String> {
        if !(self.from_s.is_finite() && self.from_s >= 0.0) {
            return Err(format!("from_s must be a finite number >= 0, got {}", self.from_s));
        }
        if let Some(t) = self.to_s {
            if !(t.is_finite() && t > self.from_s) {
                return Err(format!("to_s must be after from_s, got {t}"));
            }
        }
        Ok(())
    }

    fn mutes(&self, robot: &RobotId, msg: &temu_schemas::Message) -> bool {
        let t = msg.header().stamp_ns as f64 / 1e9;
        msg.stream() == self.stream
            && (self.robots.is_empty() || self.robots.contains(robot))
            && t >= self.from_s
            && self.to_s.is_none_or(|to| t < to)
    }
}

impl Default for SimSourceConfig {
    fn default() -> Self {
        SimSourceConfig {
            robots: 1,
            first_robot: 0,
            seed: 0,
            episodes: None,
            rate: 1.0,
            fast: false,
            await_subscribers_s: 0.0,
            sim: SimConfig::default(),
            mute: Vec::new(),
        }
    }
}

/// An ingest config value that cannot be used; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid ingest config: `{field}` {problem}")]
pub struct InvalidConfig {
    pub field: &'static str,
    pub problem: String,
}

impl SimSourceConfig {
    /// Checks every field (the simulator config included).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, problem: String| Err(InvalidConfig { field, problem }.into());
        if self.robots == 0 || self.robots > MAX_ROBOTS {
            return bad("sim.robots", format!("must be 1..={MAX_ROBOTS}, got {}", self.robots));
        }
        if self.first_robot.checked_add(self.robots).is_none_or(|end| end > MAX_ROBOTS) {
            return bad("sim.first_robot", format!("first_robot + robots must be at most {MAX_ROBOTS}, got {} + {}", self.first_robot, self.robots));
        }
        if self.episodes == Some(0) {
            return bad("sim.episodes", "must be at least 1 (leave it out to run until shutdown)".into());
        }
        if !(self.await_subscribers_s.is_finite() && self.await_subscribers_s >= 0.0) {
            return bad("sim.await_subscribers_s", format!("must be a finite number of seconds >= 0, got {}", self.await_subscribers_s));
        }
        if !(self.rate.is_finite() && self.rate > 0.0) {
            return bad("sim.rate", format!("must be a finite number > 0 (1.0 = real time), got {}", self.rate));
        }
        for (i, m) in self.mute.iter().enumerate() {
            if let Err(problem) = m.check() {
                return Err(InvalidConfig { field: "sim.mute", problem: format!("rule {i}: {problem}") }.into());
            }
        }
        self.sim.validate().map_err(|e| anyhow!(e)).context("invalid ingest config: `sim.sim`")
    }
}

impl IngestConfig {
    /// Checks the settings of the selected source.
    pub fn validate(&self) -> Result<()> {
        if let Some(q) = self.jpeg_quality {
            if !(1..=100).contains(&q) {
                return Err(InvalidConfig { field: "jpeg_quality", problem: format!("must be in 1..=100, got {q}") }.into());
            }
            if self.source == SourceKind::Replay {
                return Err(InvalidConfig {
                    field: "jpeg_quality",
                    problem: "applies to the sim and ros2 sources; replay publishes the archive as it was recorded".into(),
                }
                .into());
            }
        }
        match self.source {
            SourceKind::Sim => self.sim.validate(),
            SourceKind::Replay => self.replay.validate().context("invalid ingest config: `replay`"),
            SourceKind::Ros2 => self.ros2.check().map(|_| ()).context("invalid ingest config: `ros2`"),
        }
    }
}

/// What an ingest run did.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
pub struct IngestSummary {
    /// Messages published (puts that succeeded).
    pub messages: u64,
    /// Episodes published completely (every robot; 0 for the replay source).
    pub episodes: u64,
    /// Wire-encoded size of the published messages.
    pub payload_bytes: u64,
    /// Puts that failed and were skipped.
    pub publish_errors: u64,
    /// Messages left out by `sim.mute` rules.
    pub muted: u64,
    /// Wall time of [`run`], seconds.
    pub wall_s: f64,
    /// The replay's own summary, for the replay source.
    pub replay: Option<ReplaySummary>,
    /// Per ROS topic: received, published, dropped by reason (the ros2 source).
    pub ros2: Option<std::collections::BTreeMap<String, temu_ros2::TopicReport>>,
}

/// Robot `i` of the sim source (as `temu sim` names them).
pub fn robot_id(i: u64) -> RobotId {
    RobotId::new(format!("r{i}")).expect("r<digits> is a valid robot id")
}

/// Publishes from the configured source until it ends or `ctx.shutdown`.
/// `cfg.zenoh` is not used here: the session is the context's.
pub async fn run(cfg: IngestConfig, ctx: &ServiceContext) -> Result<IngestSummary> {
    cfg.validate()?;
    let report = Report::new(IngestSummary::default());
    let exposed = report.expose(ctx, cfg.prometheus.as_deref()).await?;
    let summary = match cfg.source {
        SourceKind::Sim => run_sim(&cfg.sim, cfg.qos, cfg.jpeg_quality, ctx, &report).await?,
        SourceKind::Replay => {
            let r = temu_replay::run(cfg.replay, ctx).await?;
            IngestSummary {
                messages: r.messages,
                episodes: 0,
                payload_bytes: r.payload_bytes,
                publish_errors: r.publish_errors,
                muted: 0,
                wall_s: r.wall_s,
                replay: Some(r),
                ros2: None,
            }
        }
        SourceKind::Ros2 => ros2::run_ros2(&cfg.ros2, ROS2_QUEUE, cfg.qos, cfg.jpeg_quality, ctx, &report).await?,
    };
    report.finish(exposed, &summary, cfg.summary.as_deref())?;
    Ok(summary)
}

impl Exposition for IngestSummary {
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
        m.counter("messages", "Messages published.", self.messages)?;
        m.counter("payload_bytes", "Wire-encoded bytes of the messages published.", self.payload_bytes)?;
        m.counter("episodes", "Episodes published completely (sim source).", self.episodes)?;
        m.counter("publish_errors", "Puts that failed and were skipped.", self.publish_errors)?;
        m.counter("muted", "Messages left out by sim.mute rules.", self.muted)?;
        if let Some(r) = &self.ros2 {
            let topic = |t: &String| vec![("topic", t.clone())];
            m.counters("ros2_received", "ROS 2 samples received, per topic.", r.iter().map(|(t, x)| (topic(t), x.received)))?;
            m.counters("ros2_emitted", "TEMU messages published from a ROS 2 topic.", r.iter().map(|(t, x)| (topic(t), x.emitted)))?;
            m.counters(
                "ros2_dropped",
                "ROS 2 samples refused, per topic and reason.",
                r.iter().flat_map(|(t, x)| x.dropped.iter().map(move |(why, n)| (vec![("topic", t.clone()), ("reason", why.clone())], *n))),
            )?;
        }
        Ok(())
    }
}

async fn run_sim(cfg: &SimSourceConfig, qos: QosProfile, jpeg: Option<u8>, ctx: &ServiceContext, report: &Report<IngestSummary>) -> Result<IngestSummary> {
    let started = Instant::now();
    let drops = Arc::new(DropCounter::new("ingest publish"));
    let mut tasks = tokio::task::JoinSet::new();
    for i in cfg.first_robot..cfg.first_robot + cfg.robots {
        let robot = robot_id(i);
        let sim = Simulator::new(cfg.sim.clone(), cfg.seed, i)
            .map_err(|e| anyhow!(e))
            .context("invalid ingest config: `sim.sim`")?;
        // Indexed by stream tag − 1 (Stream::ALL is in tag order).
        let mut publishers = Vec::with_capacity(Stream::ALL.len());
        for s in Stream::ALL {
            let p = declare_stream_publisher(&ctx.session, &robot, s, qos)
                .await
                .with_context(|| format!("declaring the publisher of robot {robot}, stream {s}"))?;
            publishers.push(p);
        }
        if cfg.await_subscribers_s > 0.0 {
            let wait = std::time::Duration::from_secs_f64(cfg.await_subscribers_s);
            temu_replay::publish::await_subscribers(&publishers, wait, &ctx.shutdown).await;
        }
        let task = RobotTask {
            robot,
            sim: Arc::new(sim),
            publishers,
            episodes: cfg.episodes,
            pacer: Pacer::new(cfg.rate, cfg.fast),
            mute: cfg.mute.clone(),
            jpeg,
            session: ctx.session.clone(),
            shutdown: ctx.shutdown.clone(),
            drops: Arc::clone(&drops),
            report: report.clone(),
        };
        tasks.spawn(task.run());
    }
    tracing::info!(robots = cfg.robots, seed = cfg.seed, episodes = ?cfg.episodes, rate = cfg.rate, fast = cfg.fast, "ingest (sim) started");
    // An error of one robot returns at once; dropping the JoinSet aborts the others.
    while let Some(joined) = tasks.join_next().await {
        joined.context("ingest: robot task failed")??;
    }
    // The robot tasks counted into the report as they published.
    let mut summary = report.get();
    summary.publish_errors = drops.total();
    summary.wall_s = started.elapsed().as_secs_f64();
    tracing::info!(
        messages = summary.messages,
        episodes = summary.episodes,
        publish_errors = summary.publish_errors,
        wall_s = summary.wall_s,
        "ingest (sim) finished"
    );
    Ok(summary)
}

/// One simulated robot: its simulator, publishers and clock.
struct RobotTask {
    robot: RobotId,
    sim: Arc<Simulator>,
    publishers: Vec<Publisher<'static>>,
    episodes: Option<u64>,
    pacer: Pacer,
    mute: Vec<MuteRule>,
    jpeg: Option<u8>,
    session: Session,
    shutdown: Shutdown,
    drops: Arc<DropCounter>,
    /// The service's counts, kept current message by message.
    report: Report<IngestSummary>,
}

/// Simulates one episode on a blocking thread (the physics, rendering and
/// JPEG encoding are CPU-bound).
fn generate(sim: &Arc<Simulator>, plan: EpisodePlan, jpeg: Option<u8>) -> JoinHandle<Episode> {
    let sim = Arc::clone(sim);
    tokio::task::spawn_blocking(move || {
        let mut episode = sim.generate(&plan);
        if let Some(q) = jpeg {
            for m in &mut episode.messages {
                temu_window::image::encode_message(m, q);
            }
        }
        episode
    })
}

impl RobotTask {
    async fn run(mut self) -> Result<()> {
        let limit = self.episodes.unwrap_or(u64::MAX);
        let sim = Arc::clone(&self.sim);
        let mut plans = sim.plans();
        let mut issued = 0u64;
        let mut next_episode = |issued: &mut u64| {
            if *issued >= limit {
                return None;
            }
            *issued += 1;
            plans.next().map(|plan| generate(&sim, plan, self.jpeg))
        };
        let mut pending = next_episode(&mut issued);
        let mut seqs = EventSeq::default();
        'episodes: while let Some(handle) = pending.take() {
            let mut episode = tokio::select! {
                biased;
                _ = self.shutdown.wait() => break 'episodes,
                done = handle => done.with_context(|| format!("robot {}: simulator thread failed", self.robot))?,
            };
            // Pipelining: the next episode is simulated while this one is published.
            pending = next_episode(&mut issued);
            seqs.assign(&mut episode);
            for msg in &episode.messages {
                if self.shutdown.is_triggered() {
                    break 'episodes;
                }
                if let Some(due) = self.pacer.due(msg.header().stamp_ns) {
                    tokio::select! {
                        biased;
                        _ = self.shutdown.wait() => break 'episodes,
                        _ = tokio::time::sleep_until(due) => {}
                    }
                }
                if self.mute.iter().any(|m| m.mutes(&self.robot, msg)) {
                    self.report.update(|s| s.muted += 1);
                    continue;
                }
                let publisher = &self.publishers[usize::from(msg.stream().tag()) - 1];
                match put_message(&self.session, publisher, msg, &self.drops).await? {
                    Some(n) => self.report.update(|s| {
                        s.messages += 1;
                        s.payload_bytes += n as u64;
                    }),
                    None => self.report.update(|s| s.publish_errors += 1),
                }
            }
            self.report.update(|s| s.episodes += 1);
            tracing::debug!(robot = %self.robot, episode = episode.plan.index, "episode published");
        }
        Ok(())
    }
}
