//! # temu-windower: the windowing service
//!
//! Subscribes to the sensor keys of one robot, several, or all
//! (`temu/v1/<robot|*>/sensor/*`), keeps one [`temu_window::Streamer`] per
//! robot — the same core and emit policy the offline dataset builder uses —
//! and publishes every final window on `temu/v1/<robot>/window`
//! ([`temu_schemas::window::encode_window`]; `window/onset` with
//! `task = "onset"`, the slip-onset model's windows) as the spec's emission
//! rule makes it final, with a
//! [`temu_schemas::inference::WindowTiming`] attachment (when the sample that
//! completed it arrived, when it was put) for downstream latency figures.
//! A queryable on `temu/v1/<robot>/window/spec` answers with the spec's JSON,
//! so consumers (inference) can check that they agree with it before using a
//! window (every window also carries the spec id).
//!
//! Bounded: each robot's buffers are evicted as windows are emitted (the spec's
//! span plus the reference history); a robot that sent nothing for
//! `idle_evict_s` is evicted (its last windows emitted first, counted), so
//! ids that come and go never exhaust `max_robots` (samples of robots beyond
//! it are counted and dropped); input is queued per robot and served one
//! robot after another, each robot's lane bounded in messages and bytes, so
//! a robot that floods the service loses its own samples (counted per key)
//! and never delays another's. Undecodable payloads, samples of
//! unused streams, duplicates, late, non-finite and implausibly-ahead samples
//! are counted and logged (rate-limited), never fatal.
//!
//! Clocks ([`temu_window::ClockPolicy`], `[clock]` in the config): a robot
//! whose clock jumps — its stream restarted, a bag replayed again, a clock
//! set forward — is reset onto the new clock (logged, counted in
//! `clock_resets`), and one sample stamped far ahead is refused, not
//! followed; the other robots never notice. A put that fails is logged and
//! counted for its robot; it never stops the service.

pub mod cli;

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use temu_runtime::qos::{declare_output_publisher, Output};
use temu_runtime::report::{by_robot_and_topic, Exposition, Metrics, Report, Unit};
use temu_runtime::{zerr, Intake, ServiceContext, ZenohConfig};
use temu_schemas::inference::{encode_window_timing, unix_now_ns, WindowTiming};
use temu_schemas::keys::{self, RobotId, Task};
use temu_runtime::shm::ShmPool;
use temu_schemas::window::{encode_window, encode_window_into, encoded_window_len, Window, WindowSpec};
use zenoh::bytes::ZBytes;
use temu_runtime::telemetry::DropCounter;
use temu_window::{ClockPolicy, Push, Streamer};

/// The service name (liveliness token `temu/v1/@service/window/<instance>`).
pub const SERVICE: &str = "window";

/// `temu window` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowerConfig {
    pub zenoh: ZenohConfig,
    /// A window spec file (JSON); default: the seeds' spec (`WindowSpec::seeds_default`).
    pub spec: Option<PathBuf>,
    /// Robots to window; empty = every robot seen.
    pub robots: Vec<RobotId>,
    /// Most robots tracked at once.
    pub max_robots: usize,
    /// Samples queued per robot (its input lane); a robot whose lane is full
    /// loses its newest samples (counted per key), never another robot's.
    pub queue: usize,
    /// … and payload bytes per robot.
    pub queue_bytes: u64,
    /// Payload bytes queued over all robots; beyond it the robot holding the
    /// most loses its oldest sample (counted).
    pub queue_total_bytes: u64,
    /// A robot that sent nothing for this long (seconds, wall clock) is
    /// evicted: its last windows are emitted and its state freed.
    pub idle_evict_s: f64,
    /// Clock-jump and wild-stamp rules.
    pub clock: ClockPolicy,
    /// The model task the windows are for, which fixes their keys:
    /// `predictive` (`window`, spec on `window/spec`) or `onset`
    /// (`window/onset`, spec on `window/onset/spec`). Run one windowing
    /// service per model (each with its model's spec).
    pub task: Task,
    /// Publish windows from Zenoh shared memory (subscribers on this host
    /// read them in place; others get the bytes over the network).
    pub shm: bool,
    /// Size of the shared-memory pool, MiB; 0 = room for
    /// [`SHM_AUTO_WINDOWS`] windows of the spec (32 robots × 8 in flight).
    /// A window stays in the pool until every subscriber (the inference
    /// service's queue) has dropped it.
    pub shm_pool_mb: u64,
    /// Prometheus endpoint (`host:port`); `None` = off.
    pub prometheus: Option<String>,
    /// Summary JSON written at shutdown; `None` = not written.
    pub summary: Option<PathBuf>,
}

/// Windows the pool holds when `shm_pool_mb = 0`: 32 robots × 8 in flight.
pub const SHM_AUTO_WINDOWS: usize = 32 * 8;

impl Default for WindowerConfig {
    fn default() -> Self {
        WindowerConfig {
            zenoh: ZenohConfig::default(),
            spec: None,
            robots: Vec::new(),
            max_robots: 256,
            queue: 16 * 1024,
            queue_bytes: 256 << 20,
            queue_total_bytes: 1 << 30,
            idle_evict_s: 300.0,
            clock: ClockPolicy::default(),
            task: Task::Predictive,
            shm: true,
            shm_pool_mb: 0,
            prometheus: None,
            summary: None,
        }
    }
}

impl WindowerConfig {
    pub fn validate(&self) -> Result<()> {
        if self.max_robots == 0 || self.queue == 0 {
            bail!("invalid window config: `max_robots` and `queue` must be positive");
        }
        if self.queue_bytes < 1 << 20 || self.queue_total_bytes < self.queue_bytes {
            bail!(
                "invalid window config: `queue_bytes` must be at least 1048576 and `queue_total_bytes` at least `queue_bytes`, got {} and {}",
                self.queue_bytes,
                self.queue_total_bytes
            );
        }
        if !(self.idle_evict_s.is_finite() && self.idle_evict_s > 0.0) {
            bail!("invalid window config: `idle_evict_s` must be a positive number of seconds, got {}", self.idle_evict_s);
        }
        self.clock.validate().map_err(|e| anyhow::anyhow!("invalid window config: {e}"))?;
        if self.shm_pool_mb > 64 * 1024 {
            bail!("invalid window config: `shm_pool_mb` {} is more than 65536 (64 GiB)", self.shm_pool_mb);
        }
        Ok(())
    }

    /// The spec: the file's, or the seeds' default.
    pub fn load_spec(&self) -> Result<WindowSpec> {
        let spec = match &self.spec {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("reading window spec {}", p.display()))?;
                WindowSpec::from_json(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
            }
            None => WindowSpec::seeds_default(),
        };
        spec.validate().map_err(|e| anyhow::anyhow!("window spec: {e}"))?;
        Ok(spec)
    }
}

/// What a run did (the JSON of `--summary`, `/summary` and the summary queryable).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct WindowerSummary {
    /// Sensor samples received.
    pub samples: u64,
    /// Windows published.
    pub windows: u64,
    /// Robots seen over the run.
    pub robots: u64,
    /// Samples refused: undecodable, unused stream, duplicate, late, non-finite, ahead, beyond `max_robots` (counted and logged).
    pub dropped: u64,
    /// Robots reset onto a new clock (stream restarts, clock jumps).
    pub clock_resets: u64,
    /// Samples refused as stamped implausibly far ahead.
    pub ahead: u64,
    /// Samples accepted after a window holding their stamp had already gone
    /// out (a stream out of its stamp order by more than the spec's
    /// `skew_ns`, or back after the deadline): they count for later windows
    /// only. 0 means every window was what the offline builder makes.
    pub after_emit: u64,
    /// Robots evicted after `idle_evict_s` without a sample.
    pub evicted: u64,
    /// Window puts that failed (logged; the robot's next windows still go out).
    pub put_failed: u64,
    /// Samples dropped because their robot's input lane was full, per key.
    pub input_dropped: BTreeMap<String, u64>,
    /// Windows put from shared memory.
    pub shm_windows: u64,
    /// Windows put from the heap because the shared-memory pool was full
    /// (or shared memory is off: then every window).
    pub shm_fallbacks: u64,
    /// Encoded bytes of the last window (the spec fixes the size).
    pub window_bytes: u64,
    /// Zenoh transports of the service's session that closed during the run: samples and windows in flight on
    /// one are lost (see `temu_runtime::ServiceContext::transports_closed`).
    pub transports_closed: u64,
    /// Samples (and their payload bytes) in the input lanes when the
    /// summary was taken (0 at shutdown).
    pub queued: u64,
    /// … and their payload bytes.
    pub queued_bytes: u64,
}

struct RobotState {
    streamer: Streamer,
    publisher: zenoh::pubsub::Publisher<'static>,
    last_rx: std::time::Instant,
}

/// Where windows are encoded: a shared-memory pool, or the heap.
struct Out {
    pool: Option<ShmPool>,
    full: DropCounter,
}

impl Out {
    /// `w` encoded, in the pool when there is room.
    fn encode(&self, w: &Window, summary: &mut WindowerSummary) -> ZBytes {
        let len = encoded_window_len(w);
        summary.window_bytes = len as u64;
        let Some(pool) = &self.pool else {
            return ZBytes::from(encode_window(w));
        };
        // The buffer is exactly encoded_window_len, so encoding into it cannot fail.
        let (bytes, in_shm) = pool.payload(len, |buf| {
            let _ = encode_window_into(w, buf);
        });
        if !in_shm {
            self.full.record(&format_args!("window {} sent from the heap: the {}-byte shared-memory pool is full (raise shm_pool_mb)", w.end_ns, pool.size()));
        }
        bytes
    }

    /// The pool's counts into the summary: windows from shared memory, and from the heap.
    fn count(&self, summary: &mut WindowerSummary) {
        if let Some(pool) = &self.pool {
            summary.shm_windows = pool.allocated();
            summary.shm_fallbacks = pool.fallbacks();
        } else {
            // Off: every window put (or tried) was encoded on the heap.
            summary.shm_fallbacks = summary.windows + summary.put_failed;
        }
    }
}

/// Publishes a robot's windows; a failed put is logged and counted, never fatal.
async fn publish(st: &RobotState, robot: &RobotId, windows: &mut Vec<Window>, timing: WindowTiming, out: &Out, summary: &mut WindowerSummary, failed: &DropCounter) {
    for w in windows.drain(..) {
        let payload = out.encode(&w, summary);
        let t = WindowTiming { window_tx_unix_ns: unix_now_ns(), ..timing };
        match st.publisher.put(payload).attachment(encode_window_timing(&t).to_vec()).await {
            Ok(()) => summary.windows += 1,
            Err(e) => {
                summary.put_failed += 1;
                failed.record(&format_args!("{robot}: window {} not published: {e}", w.end_ns));
            }
        }
    }
}

/// How long a stopping windowing service goes on windowing the samples already in its input lanes.
const SHUTDOWN_DRAIN: std::time::Duration = std::time::Duration::from_secs(5);

/// Runs until `ctx.shutdown`, then windows (and puts) what its input lanes already hold, for at most
/// [`SHUTDOWN_DRAIN`].
pub async fn run(cfg: WindowerConfig, ctx: &ServiceContext) -> Result<WindowerSummary> {
    cfg.validate()?;
    let spec = cfg.load_spec()?;
    let spec_json = spec.to_json();
    let spec_id = spec.id();
    let intake = Intake::new("window input dropped");
    let out = Out {
        pool: if cfg.shm {
            let window_len = spec.encoded_window_len();
            let bytes = match cfg.shm_pool_mb {
                0 => window_len.saturating_mul(SHM_AUTO_WINDOWS),
                mb => usize::try_from(mb << 20).unwrap_or(usize::MAX),
            };
            let pool = ShmPool::new(bytes)?;
            tracing::info!(pool_bytes = pool.size(), window_bytes = window_len, windows = pool.size() / window_len.max(1), "windows go out from shared memory");
            Some(pool)
        } else {
            None
        },
        full: DropCounter::new("shared-memory pool full"),
    };
    let selectors: Vec<String> = if cfg.robots.is_empty() {
        keys::all_streams(None)
    } else {
        cfg.robots.iter().flat_map(|r| keys::all_streams(Some(r))).collect()
    };
    // The spec queryable: one per served robot, or one for all.
    let spec_keys: Vec<String> = if cfg.robots.is_empty() {
        vec![keys::topic_selector(None, cfg.task.spec_topic())]
    } else {
        cfg.robots.iter().map(|r| keys::key(r, cfg.task.spec_topic())).collect()
    };
    let mut queryables = Vec::new();
    for k in &spec_keys {
        let q = ctx
            .session
            .declare_queryable(k.clone())
            .await
            .map_err(zerr)
            .with_context(|| format!("declaring the spec queryable {k}"))?;
        let json = spec_json.clone();
        queryables.push(tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                // Reply on the concrete key asked for.
                let key = query.key_expr().clone();
                if let Err(e) = query.reply(key, json.clone()).await {
                    tracing::warn!("window spec reply failed: {e}");
                }
            }
        }));
    }
    let bounds = temu_runtime::FairBounds {
        per_lane: temu_runtime::Bounds { messages: cfg.queue, bytes: cfg.queue_bytes },
        total_bytes: cfg.queue_total_bytes,
    };
    let (mut rx, subscriptions) = temu_runtime::subscribe_fair(&ctx.session, &selectors, bounds, "window input dropped (the robot's lane is full)").await?;
    let report = Report::new(WindowerSummary::default());
    let exposed = report.expose(ctx, cfg.prometheus.as_deref()).await?;
    let mut refresh = tokio::time::interval(temu_runtime::report::REFRESH);
    refresh.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tracing::info!(spec = %spec_id, task = %cfg.task, selectors = ?selectors, "windowing");
    let mut robots: BTreeMap<RobotId, RobotState> = BTreeMap::new();
    let mut seen: std::collections::BTreeSet<RobotId> = std::collections::BTreeSet::new();
    let mut summary = WindowerSummary::default();
    let mut windows: Vec<Window> = Vec::new();
    let mut shutdown = ctx.shutdown.clone();
    let failed = DropCounter::new("window put failed");
    let idle_after = std::time::Duration::from_secs_f64(cfg.idle_evict_s);
    let mut sweep = tokio::time::interval(idle_after.min(std::time::Duration::from_secs(1)));
    sweep.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Set at shutdown: the input has stopped, and what it delivered is windowed until then.
    let mut drain_until: Option<std::time::Instant> = None;
    loop {
        let (key, payload) = if let Some(until) = drain_until {
            match rx.try_recv() {
                Some(m) if std::time::Instant::now() < until => m,
                _ => break,
            }
        } else {
            tokio::select! {
                biased;
                _ = shutdown.wait() => {
                    // A sample received before the stop still makes its windows (bounded by SHUTDOWN_DRAIN); what is
                    // left at the deadline is the summary's `queued`.
                    subscriptions.stop();
                    drain_until = Some(std::time::Instant::now() + SHUTDOWN_DRAIN);
                    continue;
                }
                _ = refresh.tick() => {
                    summary.transports_closed = ctx.transports_closed();
                    report.set(&current(&summary, &robots, &seen, &intake, &rx, &out));
                    continue;
                }
                m = rx.recv() => match m { Some(m) => m, None => break },
                _ = sweep.tick() => {
                    let idle: Vec<RobotId> = robots.iter().filter(|(_, st)| st.last_rx.elapsed() >= idle_after).map(|(r, _)| r.clone()).collect();
                    for robot in idle {
                        let mut st = robots.remove(&robot).expect("listed above");
                        st.streamer.flush(&mut windows);
                        let timing = WindowTiming { sample_rx_unix_ns: unix_now_ns(), window_tx_unix_ns: 0, sample_stamp_ns: st.streamer.assembler().watermark().unwrap_or(0) };
                        publish(&st, &robot, &mut windows, timing, &out, &mut summary, &failed).await;
                        summary.ahead += st.streamer.assembler().counters().total().ahead;
                        summary.after_emit += st.streamer.assembler().counters().total().after_emit;
                        summary.evicted += 1;
                        tracing::info!(%robot, idle_s = cfg.idle_evict_s, "robot evicted (idle)");
                    }
                    continue;
                }
            }
        };
        summary.samples += 1;
        let rx_unix_ns = unix_now_ns();
        let Some((robot, msg)) = intake.sensor(&key, &payload) else { continue };
        if !robots.contains_key(&robot) {
            if robots.len() >= cfg.max_robots {
                intake.reject(&format_args!("{robot}: more than max_robots = {} robots", cfg.max_robots));
                continue;
            }
            let publisher = declare_output_publisher(&ctx.session, keys::key(&robot, cfg.task.window_topic()), Output::Window).await?;
            let streamer = Streamer::with_clock(spec.clone(), cfg.clock).map_err(|e| anyhow::anyhow!("window spec: {e}"))?;
            tracing::info!(%robot, "new robot");
            seen.insert(robot.clone());
            robots.insert(robot.clone(), RobotState { streamer, publisher, last_rx: std::time::Instant::now() });
        }
        let st = robots.get_mut(&robot).expect("inserted above");
        st.last_rx = std::time::Instant::now();
        match st.streamer.push(&msg, &mut windows) {
            // Events (subscribed with the sensor keys) and streams the spec does not use.
            Push::Accepted | Push::Unused => {}
            Push::Ahead => intake.reject(&format_args!(
                "{key} seq {}: stamped {} ns, more than {} ms ahead of the robot's other samples (refused)",
                msg.header().seq,
                msg.header().stamp_ns,
                cfg.clock.max_ahead_ms
            )),
            other => intake.reject(&format_args!("{key} seq {}: {other:?}", msg.header().seq)),
        }
        if let Some(jump) = st.streamer.jumped() {
            summary.clock_resets += 1;
            tracing::warn!(%robot, ?jump, stamp_ns = msg.header().stamp_ns, "the robot's clock jumped (stream restarted?): its windowing state is reset onto the new clock");
        }
        let timing = WindowTiming { sample_rx_unix_ns: rx_unix_ns, window_tx_unix_ns: 0, sample_stamp_ns: msg.header().stamp_ns };
        let st = &robots[&robot];
        publish(st, &robot, &mut windows, timing, &out, &mut summary, &failed).await;
    }
    subscriptions.stop();
    for q in &queryables {
        q.abort();
    }
    summary.transports_closed = ctx.transports_closed();
    let summary = current(&summary, &robots, &seen, &intake, &rx, &out);
    report.finish(exposed, &summary, cfg.summary.as_deref())?;
    tracing::info!(
        windows = summary.windows,
        robots = summary.robots,
        dropped = summary.dropped,
        clock_resets = summary.clock_resets,
        ahead = summary.ahead,
        after_emit = summary.after_emit,
        evicted = summary.evicted,
        put_failed = summary.put_failed,
        input_dropped = ?summary.input_dropped,
        shm_windows = summary.shm_windows,
        shm_fallbacks = summary.shm_fallbacks,
        transports_closed = summary.transports_closed,
        "windowing stopped"
    );
    Ok(summary)
}

/// The run's figures so far: the loop's own counts plus what the robots'
/// streamers, the intake, the input lanes and the pool hold.
fn current(
    summary: &WindowerSummary,
    robots: &BTreeMap<RobotId, RobotState>,
    seen: &std::collections::BTreeSet<RobotId>,
    intake: &Intake,
    rx: &temu_runtime::FairInbox<(String, Vec<u8>)>,
    out: &Out,
) -> WindowerSummary {
    let mut s = summary.clone();
    s.input_dropped = rx.dropped();
    (s.queued, s.queued_bytes) = { let (n, b) = rx.held(); (n as u64, b) };
    s.robots = seen.len() as u64;
    s.ahead += robots.values().map(|st| st.streamer.assembler().counters().total().ahead).sum::<u64>();
    s.after_emit += robots.values().map(|st| st.streamer.assembler().counters().total().after_emit).sum::<u64>();
    s.dropped = intake.dropped();
    out.count(&mut s);
    s
}

impl Exposition for WindowerSummary {
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
        m.counter("samples", "Sensor samples received.", self.samples)?;
        m.counter("windows", "Windows published.", self.windows)?;
        m.counter("robots_seen", "Distinct robots seen over the run.", self.robots)?;
        m.counter("dropped", "Samples refused: undecodable, unused stream, duplicate, late, non-finite, ahead, beyond max_robots.", self.dropped)?;
        m.counter("clock_resets", "Robots reset onto a new clock (stream restarts, clock jumps).", self.clock_resets)?;
        m.counter("ahead", "Samples refused as stamped implausibly far ahead.", self.ahead)?;
        m.counter("after_emit", "Samples accepted after a window holding their stamp had gone out.", self.after_emit)?;
        m.counter("evicted", "Robots evicted after idle_evict_s without a sample.", self.evicted)?;
        m.counter("put_failed", "Window puts that failed.", self.put_failed)?;
        m.counter("transports_closed", "Zenoh transports of the session that closed (what was in flight on them is lost).", self.transports_closed)?;
        m.counters("input_dropped", "Samples dropped because their robot's input lane was full, per robot and topic.", by_robot_and_topic(&self.input_dropped))?;
        m.counter("shm_windows", "Windows put from shared memory.", self.shm_windows)?;
        m.counter("shm_fallbacks", "Windows put from the heap (pool full, or shared memory off).", self.shm_fallbacks)?;
        m.gauge("window", "Encoded size of the last window.", Some(Unit::Bytes), self.window_bytes as f64)?;
        m.gauge("queued", "Samples queued in the input lanes now.", None, self.queued as f64)?;
        m.gauge("queued", "Payload bytes queued in the input lanes now.", Some(Unit::Bytes), self.queued_bytes as f64)
    }
}

/// Asks the windowing service of `task` for its spec of `robot` (waits up to `timeout`).
pub async fn query_spec(session: &zenoh::Session, robot: &RobotId, task: Task, timeout: std::time::Duration) -> Result<WindowSpec> {
    let replies = session
        .get(keys::key(robot, task.spec_topic()))
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            let text = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
            return WindowSpec::from_json(&text).map_err(|e| anyhow::anyhow!("window spec from the service: {e}"));
        }
    }
    bail!("no windowing service answered for robot {robot} within {timeout:?}")
}
