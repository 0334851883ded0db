//! # temu-infer: the inference service
//!
//! Windows (`temu/v1/<robot>/window`) → ONNX Runtime → a [`Prediction`] per
//! window on `temu/v1/<robot>/prediction`, and a [`SlipAlert`] on
//! `temu/v1/<robot>/alert/slip` whenever the robot's [`alert`] policy fires.
//!
//! A slip-onset model (metadata `temu.task = onset`) is served the same way
//! on its own keys: windows from `temu/v1/<robot>/window/onset` (a windowing
//! service started with `--task onset` and the model's spec), predictions on
//! `prediction/onset`, and a [`SlippingAlert`] on `alert/slipping` under its
//! own policy ([`alert::SlippingSettings`]: one window over the threshold, no
//! cooldown). Both models at once = one inference service per model (each
//! with its own windowing service): one model per process keeps hot reload,
//! spec checks and batching exactly as they are, and a slow predictive batch
//! never delays an onset alert.
//!
//! # Flow
//!
//! - At start: loads ONNX Runtime ([`ortlib`]) and the model ([`model`];
//!   validated, dry-run), then asks the windowing service for its spec
//!   (`temu/v1/<robot|*>/window/spec`) and refuses to start, with both ids
//!   and the fix in the message, when it differs from the model's. With
//!   `require_spec = false` it starts without an answer (windows are still
//!   checked one by one).
//! - Windows land in one bounded **drop-oldest** queue (`queue` windows):
//!   when inference stalls, the oldest windows are dropped and counted, so
//!   memory never grows and the newest window is always served.
//! - One inference thread owns the ONNX session: it takes every window
//!   queued (up to `max_batch`, optionally waiting `batch_wait_us` for more)
//!   and runs them as **one batch across robots**; decode and preparation
//!   ([`prepare`]: spec check, degraded-mode imputation) happen there too.
//! - Episode events (`temu/v1/<robot>/episode/events`) tell the episode and
//!   phase each window ends in ([`episodes`]), for predictions, alerts and
//!   the alert policy's arming.
//! - Predictions are published `Block` at `DataHigh`; alerts `Block` at
//!   `InteractiveHigh`, never dropped silently.
//!
//! # Hot reload
//!
//! The model file is polled (`watch_model`, every `watch_interval_ms`; a
//! change of size or mtime triggers a reload once the file is stable), and a
//! query on `temu/v1/@control/infer/<instance>/reload` (payload: an optional
//! model path; empty = the configured one) reloads on demand and answers
//! JSON `{"ok", "model", "error"}`. A new model is loaded and validated
//! (ONNX, metadata, dry run) and must have the spec id of the one serving;
//! only then is it swapped in, between two batches. A corrupt or mismatched
//! model is rejected (logged, counted) and the old one keeps serving.

pub mod alert;
pub mod cli;
pub mod episodes;
pub mod model;
pub mod ortlib;
pub mod prepare;

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, SystemTime};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use temu_runtime::telemetry::DropCounter;
use temu_runtime::qos::{declare_output_publisher, Output};
use temu_runtime::report::{by, Exposition, Metrics, Report, Unit};
use temu_runtime::{zerr, Intake, ServiceContext, ZenohConfig};
use temu_schemas::inference::{
    decode_window_timing, unix_now_ns, Prediction, SlipAlert, SlippingAlert, Timing, INFERENCE_MESSAGE_VERSION,
    PREDICTION_FORMAT, SLIPPING_ALERT_FORMAT, SLIP_ALERT_FORMAT,
};
use temu_schemas::keys::{self, RobotId, Task, Topic};
use temu_schemas::window::{decode_window, WindowSpec};
use temu_schemas::Message;

use crate::alert::{AlertPolicy, AlertState, Decision, Observation, PolicySettings, SlippingSettings};
use crate::episodes::EpisodeTracker;
use crate::model::Model;

/// Slip alerts republished as ROS 2 `std_msgs/msg/String` samples (see
/// [`temu_ros2::alerts`]): one publisher per robot's key, and in the
/// rmw_zenoh layout the attachment its subscribers require (per-publisher
/// sequence number from 1, source time, a 16-byte publisher GID: this
/// session's Zenoh id).
struct Ros2Alerts {
    cfg: temu_ros2::alerts::Ros2AlertsConfig,
    gid: [u8; 16],
    pubs: BTreeMap<String, (zenoh::pubsub::Publisher<'static>, i64)>,
}

impl Ros2Alerts {
    fn new(cfg: temu_ros2::alerts::Ros2AlertsConfig, session: &zenoh::Session) -> Ros2Alerts {
        Ros2Alerts { cfg, gid: session.zid().to_le_bytes(), pubs: BTreeMap::new() }
    }

    async fn publish(&mut self, session: &zenoh::Session, robot: &str, json: &str) -> Result<()> {
        if !self.pubs.contains_key(robot) {
            let p = declare_output_publisher(session, self.cfg.key(robot), Output::SlipAlert).await?;
            tracing::info!(key = %p.key_expr(), "slip alerts also published to ROS 2");
            self.pubs.insert(robot.to_string(), (p, 0));
        }
        let (p, seq) = self.pubs.get_mut(robot).expect("inserted above");
        *seq += 1;
        let put = p.put(temu_ros2::alerts::encode_alert(json));
        if self.cfg.needs_attachment() {
            put.attachment(temu_ros2::zkeys::rmw_attachment(self.cfg.rmw_attachment, *seq, unix_now_ns(), &self.gid)).await.map_err(zerr)
        } else {
            put.await.map_err(zerr)
        }
    }
}

/// The service name (liveliness `temu/v1/@service/infer/<instance>`).
pub const SERVICE: &str = "infer";

/// The shipped default model, relative to the repository root.
pub const DEFAULT_MODEL: &str = "models/default/temu-default.onnx";

/// The shipped slip-onset model, relative to the repository root.
pub const ONSET_MODEL: &str = "models/onset/temu-onset.onnx";

/// `temu infer` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InferConfig {
    pub zenoh: ZenohConfig,
    /// The ONNX model (a `temu-models export`).
    pub model: PathBuf,
    /// libonnxruntime.so.1.31.x; default: found as [`ortlib::locate`] says.
    pub ort_library: Option<PathBuf>,
    /// Robots to serve; empty = every robot.
    pub robots: Vec<RobotId>,
    /// ONNX Runtime intra-op threads.
    pub threads: usize,
    /// Most windows per batch.
    pub max_batch: usize,
    /// How long to wait for more windows once one is queued, µs (0 = run what is queued).
    pub batch_wait_us: u64,
    /// Windows queued per robot; beyond it that robot's oldest window is dropped (counted).
    pub queue: usize,
    /// Bytes queued over all robots; beyond it the oldest window of the robot
    /// holding the most is dropped (counted).
    pub queue_bytes: u64,
    /// A robot that sent no window for this long (seconds, wall clock) is
    /// forgotten: its alert state and episode history are freed (counted).
    pub idle_evict_s: f64,
    /// Ask the windowing service for its spec at start and refuse to start without an answer.
    pub require_spec: bool,
    /// How long to wait for the windowing service's spec, ms.
    pub spec_timeout_ms: u64,
    /// The only folder a reload request may load a model from (default: the
    /// folder of `model`). A path outside it, `..`, or a symlink out of it is refused.
    pub models_dir: Option<PathBuf>,
    /// Reload the model when its file changes.
    pub watch_model: bool,
    pub watch_interval_ms: u64,
    /// The alert policy of every robot that publishes episode events …
    pub alert: PolicySettings,
    /// … of every robot that publishes none (armed by the reference; see [`alert::without_events_default`]) …
    pub alert_without_events: alert::WithoutEventsSettings,
    /// … and whole-block overrides per robot id (predictive models).
    pub alert_robots: BTreeMap<String, PolicySettings>,
    /// The policy of a slip-onset model's `slipping` alerts (every robot).
    pub slipping: SlippingSettings,
    /// Also publish each slip alert as a ROS 2 `std_msgs/msg/String` (the alert JSON).
    pub ros2_alerts: temu_ros2::alerts::Ros2AlertsConfig,
    /// Prometheus endpoint (`host:port`); `None` = off.
    pub prometheus: Option<String>,
    /// Summary JSON written at shutdown; `None` = not written.
    pub summary: Option<PathBuf>,
}

impl Default for InferConfig {
    fn default() -> Self {
        InferConfig {
            zenoh: ZenohConfig::default(),
            model: PathBuf::from(DEFAULT_MODEL),
            ort_library: None,
            robots: Vec::new(),
            threads: 1,
            max_batch: 32,
            batch_wait_us: 0,
            queue: 256,
            queue_bytes: 256 << 20,
            idle_evict_s: 300.0,
            require_spec: true,
            spec_timeout_ms: 10_000,
            models_dir: None,
            watch_model: true,
            watch_interval_ms: 1_000,
            alert: PolicySettings::default(),
            alert_without_events: alert::WithoutEventsSettings::default(),
            alert_robots: BTreeMap::new(),
            slipping: SlippingSettings::default(),
            ros2_alerts: temu_ros2::alerts::Ros2AlertsConfig::default(),
            prometheus: None,
            summary: None,
        }
    }
}

impl InferConfig {
    pub fn validate(&self) -> Result<()> {
        if self.threads == 0 || self.max_batch == 0 || self.queue == 0 {
            bail!("invalid infer config: `threads`, `max_batch` and `queue` must be positive");
        }
        if self.queue_bytes < 1 << 20 {
            bail!("invalid infer config: `queue_bytes` must be at least 1048576, got {}", self.queue_bytes);
        }
        if !(self.idle_evict_s.is_finite() && self.idle_evict_s > 0.0) {
            bail!("invalid infer config: `idle_evict_s` must be a positive number of seconds, got {}", self.idle_evict_s);
        }
        if self.watch_interval_ms == 0 {
            bail!("invalid infer config: `watch_interval_ms` must be positive");
        }
        if self.ros2_alerts.enabled {
            self.ros2_alerts.validate().map_err(|e| anyhow!("invalid infer config: {e}"))?;
        }
        self.slipping.validate()?;
        self.policy().validate()
    }

    /// The folder reload requests may load from: `models_dir`, or the folder of `model`.
    pub fn models_dir(&self) -> PathBuf {
        self.models_dir.clone().unwrap_or_else(|| match self.model.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        })
    }

    /// The predictive model's policy (`[alert]`, `[alert_without_events]`, `[alert_robots.*]`).
    pub fn policy(&self) -> AlertPolicy {
        AlertPolicy {
            default: self.alert.clone(),
            without_events: self.alert_without_events.0.clone(),
            robots: self.alert_robots.clone(),
        }
    }

    /// The policy for the model being served: [`InferConfig::policy`] for a
    /// predictive model, `[slipping]` (with the model's threshold) for a
    /// slip-onset one.
    pub fn policy_for(&self, info: &model::ModelInfo) -> AlertPolicy {
        match info.task {
            Task::Predictive => self.policy(),
            Task::Onset => AlertPolicy::uniform(self.slipping.settings(info.alert_threshold)),
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct InferSummary {
    /// Windows received.
    pub windows: u64,
    /// Predictions published.
    pub predictions: u64,
    /// Alerts published (slip alerts; slipping alerts for a slip-onset model).
    pub alerts: u64,
    /// Model runs.
    pub batches: u64,
    /// Windows dropped by the full queue (the robot's oldest first).
    pub queue_dropped: u64,
    /// … per robot.
    pub queue_dropped_by_robot: BTreeMap<String, u64>,
    /// Windows refused: undecodable, spec mismatch, wrong shapes, bad key.
    pub refused: u64,
    /// Windows ignored by the alert policy as older than one already seen.
    pub out_of_order: u64,
    /// Robots whose windows or episode events jumped back in time (a
    /// restarted stream): their alert state or episode history was reset.
    pub stream_restarts: u64,
    /// Robots forgotten after `idle_evict_s` without a window.
    pub evicted: u64,
    /// Predictions or alerts whose put failed (logged; the others still go out).
    pub put_failed: u64,
    /// Predictions with an imputed modality.
    pub degraded_predictions: u64,
    /// Model reloads that took effect.
    pub reloads: u64,
    /// Model reloads refused (the old model kept serving).
    pub reloads_rejected: u64,
    /// The model being served (`name@version#hash`).
    pub model: String,
    /// Zenoh transports of the service's session that closed during the run: windows in flight on one are
    /// lost (see `temu_runtime::ServiceContext::transports_closed`).
    pub transports_closed: u64,
    /// Windows (and their bytes) queued when the summary was taken (0 at shutdown).
    #[serde(default)]
    pub queued: u64,
    /// … and their bytes.
    #[serde(default)]
    pub queued_bytes: u64,
}

impl Exposition for InferSummary {
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
        m.counter("windows", "Windows received.", self.windows)?;
        m.counter("predictions", "Predictions published.", self.predictions)?;
        m.counter("degraded_predictions", "Predictions with an imputed modality.", self.degraded_predictions)?;
        m.counter("alerts", "Alerts published (slip alerts; slipping alerts for a slip-onset model).", self.alerts)?;
        m.counter("batches", "Model runs.", self.batches)?;
        m.counters("queue_dropped", "Windows dropped by the full queue (the robot's oldest first), per robot.", by("robot", &self.queue_dropped_by_robot))?;
        m.counter("refused", "Windows refused: undecodable, spec mismatch, wrong shapes, bad key.", self.refused)?;
        m.counter("out_of_order", "Windows ignored by the alert policy as older than one already seen.", self.out_of_order)?;
        m.counter("stream_restarts", "Robots whose windows or events jumped back in time (alert state reset).", self.stream_restarts)?;
        m.counter("evicted", "Robots forgotten after idle_evict_s without a window.", self.evicted)?;
        m.counter("put_failed", "Prediction or alert puts that failed.", self.put_failed)?;
        m.counter("transports_closed", "Zenoh transports of the session that closed (what was in flight on them is lost).", self.transports_closed)?;
        m.counter("reloads", "Model reloads that took effect.", self.reloads)?;
        m.counter("reloads_rejected", "Model reloads refused (the old model kept serving).", self.reloads_rejected)?;
        m.gauge("queued", "Windows queued for the model now.", None, self.queued as f64)?;
        m.gauge("queued", "Bytes of the windows queued for the model now.", Some(Unit::Bytes), self.queued_bytes as f64)?;
        m.info("model", "The model being served.", vec![("model", self.model.clone())])
    }
}

struct Queued {
    robot: RobotId,
    /// The window as received: from shared memory when the windowing service
    /// is on this host (decoded where it lies, no copy), else the bytes.
    payload: zenoh::bytes::ZBytes,
    attachment: Option<Vec<u8>>,
    rx_unix_ns: i64,
}

impl Queued {
    fn bytes(&self) -> u64 {
        (self.payload.len() + self.attachment.as_ref().map_or(0, Vec::len)) as u64
    }
}

/// Queued windows, one lane per robot.
#[derive(Default)]
struct Lanes {
    lanes: BTreeMap<RobotId, VecDeque<Queued>>,
    len: usize,
    bytes: u64,
    /// The robot served last; the next batch starts after it.
    cursor: Option<RobotId>,
    closed: bool,
}

impl Lanes {
    fn pop(&mut self, robot: &RobotId) -> Option<Queued> {
        let lane = self.lanes.get_mut(robot)?;
        let q = lane.pop_front()?;
        if lane.is_empty() {
            self.lanes.remove(robot);
        }
        self.len -= 1;
        self.bytes -= q.bytes();
        Some(q)
    }
}

/// The bounded, fair, drop-oldest window queue: one lane per robot, at most
/// `per_robot` windows in a lane (a robot's oldest window goes when its lane
/// is full) and `max_bytes` in all (the oldest window of the robot holding
/// the most bytes goes); batches take one window per robot in turn. So a
/// robot that floods the service loses its own windows, never the others'.
struct WindowQueue {
    inner: Mutex<Lanes>,
    ready: Condvar,
    per_robot: usize,
    max_bytes: u64,
}

impl WindowQueue {
    fn new(per_robot: usize, max_bytes: u64) -> WindowQueue {
        WindowQueue { inner: Mutex::new(Lanes::default()), ready: Condvar::new(), per_robot, max_bytes }
    }

    /// Queues a window; returns the windows dropped to make room.
    fn push(&self, q: Queued) -> Vec<Queued> {
        let mut g = self.inner.lock().expect("queue lock");
        let mut dropped = Vec::new();
        let robot = q.robot.clone();
        if g.lanes.get(&robot).is_some_and(|l| l.len() >= self.per_robot) {
            dropped.extend(g.pop(&robot));
        }
        g.len += 1;
        g.bytes += q.bytes();
        g.lanes.entry(robot).or_default().push_back(q);
        while g.bytes > self.max_bytes && g.len > 1 {
            let heaviest = g
                .lanes
                .iter()
                .max_by_key(|(_, l)| l.iter().map(Queued::bytes).sum::<u64>())
                .map(|(r, _)| r.clone())
                .expect("len > 1");
            dropped.extend(g.pop(&heaviest));
        }
        self.ready.notify_one();
        dropped
    }

    /// (windows, bytes) queued now.
    fn held(&self) -> (usize, u64) {
        let g = self.inner.lock().expect("queue lock");
        (g.len, g.bytes)
    }

    fn close(&self) {
        self.inner.lock().expect("queue lock").closed = true;
        self.ready.notify_all();
    }

    /// Waits (up to `tick`) for windows; takes up to `max` of them, one per
    /// robot in turn, waiting `wait` more for stragglers. `None` once closed.
    fn take(&self, max: usize, wait: Duration, tick: Duration) -> Option<Vec<Queued>> {
        let mut g = self.inner.lock().expect("queue lock");
        if g.len == 0 && !g.closed {
            g = self.ready.wait_timeout(g, tick).expect("queue lock").0;
        }
        if g.closed {
            return None;
        }
        if g.len > 0 && g.len < max && !wait.is_zero() {
            let deadline = std::time::Instant::now() + wait;
            while g.len < max && !g.closed {
                let left = deadline.saturating_duration_since(std::time::Instant::now());
                if left.is_zero() {
                    break;
                }
                g = self.ready.wait_timeout(g, left).expect("queue lock").0;
            }
        }
        let mut out = Vec::with_capacity(max.min(g.len));
        while out.len() < max && g.len > 0 {
            // The next robot after the one served last, wrapping around.
            let next = match &g.cursor {
                Some(c) => g.lanes.range::<RobotId, _>((std::ops::Bound::Excluded(c), std::ops::Bound::Unbounded)).next(),
                None => None,
            }
            .or_else(|| g.lanes.iter().next())
            .map(|(r, _)| r.clone())
            .expect("len > 0");
            out.extend(g.pop(&next));
            g.cursor = Some(next);
        }
        Some(out)
    }
}

/// A reload request: the model path, and where to answer.
struct Reload {
    path: PathBuf,
    reply: Option<tokio::sync::oneshot::Sender<ReloadReply>>,
}

/// The answer to a reload query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReloadReply {
    pub ok: bool,
    /// The model serving after the request.
    pub model: String,
    pub error: Option<String>,
}

enum Out {
    Prediction(Prediction),
    Alert(SlipAlert),
    Slipping(SlippingAlert),
}

/// Asks the windowing service(s) for their spec and checks it against the model's.
async fn check_served_spec(session: &zenoh::Session, cfg: &InferConfig, task: Task, model_spec_id: &str) -> Result<()> {
    let selectors = keys::topic_selectors(&cfg.robots, task.spec_topic());
    let deadline = tokio::time::Instant::now() + Duration::from_millis(cfg.spec_timeout_ms);
    for sel in selectors {
        let mut answered = false;
        while !answered && tokio::time::Instant::now() < deadline {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now()).min(Duration::from_secs(1));
            let replies = session.get(sel.clone()).timeout(left).await.map_err(zerr)?;
            while let Ok(reply) = replies.recv_async().await {
                let Ok(sample) = reply.result() else { continue };
                let text = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
                let spec = WindowSpec::from_json(&text)
                    .map_err(|e| anyhow!("the windowing service on {} answered an invalid spec: {e}", sample.key_expr()))?;
                if spec.id() != model_spec_id {
                    bail!(
                        "the windowing service on {} uses window spec {}, the model was trained on {model_spec_id}; \
                         start it with the model's spec (`temu model spec MODEL > spec.json && temu window --spec spec.json{}`)",
                        sample.key_expr(),
                        spec.id(),
                        if task == Task::Onset { " --task onset" } else { "" }
                    );
                }
                tracing::info!(key = %sample.key_expr(), spec = %model_spec_id, "the windowing service's spec matches the model");
                answered = true;
            }
            if !answered {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
        if !answered {
            if cfg.require_spec {
                bail!(
                    "no windowing service answered on {sel} within {} ms (start `temu window{}` with the model's spec, or set require_spec = false)",
                    cfg.spec_timeout_ms,
                    if task == Task::Onset { " --task onset" } else { "" }
                );
            }
            tracing::warn!(selector = %sel, "no windowing service answered; windows are checked one by one");
        }
    }
    Ok(())
}

fn file_stamp(path: &std::path::Path) -> Option<(u64, SystemTime)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?))
}

/// The run's counts, shared by the subscriber callbacks, the inference
/// thread and the publisher; they are the published summary itself.
struct Counters {
    summary: Report<InferSummary>,
}

impl Counters {
    fn add(&self, f: impl FnOnce(&mut InferSummary)) {
        self.summary.update(f);
    }
}

/// Runs until `ctx.shutdown`.
pub async fn run(cfg: InferConfig, ctx: &ServiceContext) -> Result<InferSummary> {
    cfg.validate()?;
    if let Some(p) = &cfg.ort_library {
        ortlib::init(Some(p))?;
    }
    let (model, threads) = (cfg.model.clone(), cfg.threads);
    let model = tokio::task::spawn_blocking(move || Model::load(&model, threads)).await??;
    let task = model.info.task;
    tracing::info!(model = %model.info.id, %task, spec = %model.info.spec_id, modalities = ?model.info.modalities, ort = ?ortlib::loaded_path(), "model loaded");
    check_served_spec(&ctx.session, &cfg, task, &model.info.spec_id).await?;

    let counters = Arc::new(Counters { summary: Report::new(InferSummary { model: model.info.id.clone(), ..Default::default() }) });
    let exposed = counters.summary.expose(ctx, cfg.prometheus.as_deref()).await?;
    let queue = Arc::new(WindowQueue::new(cfg.queue, cfg.queue_bytes));
    let tracker = Arc::new(Mutex::new(EpisodeTracker::default()));
    let refused = Arc::new(Intake::new("window refused"));

    // Events first: once a window key has a match, the episode events of that robot are heard too.
    let mut subscribers = subscribe_events(ctx, &cfg, &tracker).await?;
    subscribers.extend(subscribe_windows(ctx, &cfg, task, &queue, &counters, &refused).await?);
    let (reload_tx, reload_rx) = std::sync::mpsc::channel::<Reload>();
    let mut tasks = Vec::new();
    if cfg.watch_model {
        tasks.push(watch_model_file(&cfg, reload_tx.clone(), ctx.shutdown.clone()));
    }
    tasks.push(serve_reload_queryable(ctx, &cfg, reload_tx).await?);
    tracing::info!(windows = ?keys::topic_selectors(&cfg.robots, task.window_topic()), "serving");

    // The inference thread: windows from the queue, batches, reloads between batches.
    let (out_tx, out_rx) = tokio::sync::mpsc::channel::<Out>(1024);
    let worker = {
        let (queue, counters, tracker, refused) = (queue.clone(), counters.clone(), tracker.clone(), refused.clone());
        let cfg = cfg.clone();
        std::thread::Builder::new()
            .name("temu-infer".into())
            .spawn(move || inference_loop(model, cfg, queue, reload_rx, out_tx, counters, tracker, refused))
            .context("starting the inference thread")?
    };

    let published = publish_outputs(ctx, &cfg, task, out_rx, &queue, &counters).await;
    queue.close();
    drop(subscribers);
    for t in &tasks {
        t.abort();
    }
    let result = worker.join().map_err(|_| anyhow!("the inference thread panicked"))?;
    published?;
    result?;
    let summary = counters.summary.update(|s| {
        (s.queued, s.queued_bytes) = (0, 0);
        s.transports_closed = ctx.transports_closed();
        s.clone()
    });
    counters.summary.finish(exposed, &summary, cfg.summary.as_deref())?;
    tracing::info!(?summary, "inference stopped");
    Ok(summary)
}

/// Windows → the bounded queue (drop-oldest, counted), one callback
/// subscriber per robot selector; samples on a key that is not a window key
/// are refused and counted.
async fn subscribe_windows(
    ctx: &ServiceContext,
    cfg: &InferConfig,
    task: Task,
    queue: &Arc<WindowQueue>,
    counters: &Arc<Counters>,
    refused: &Arc<Intake>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let queue_drops = Arc::new(DropCounter::new("window dropped (the robot's inference queue lane is full, oldest first)"));
    let mut subscribers = Vec::new();
    let topic = task.window_topic();
    for sel in keys::topic_selectors(&cfg.robots, topic) {
        let (q, c, d, r) = (queue.clone(), counters.clone(), queue_drops.clone(), refused.clone());
        let sub = ctx
            .session
            .declare_subscriber(sel.clone())
            .callback(move |sample| {
                let Some(robot) = r.topic(sample.key_expr().as_str(), topic) else {
                    c.add(|s| s.refused += 1);
                    return;
                };
                c.add(|s| s.windows += 1);
                let item = Queued {
                    robot,
                    payload: sample.payload().clone(),
                    attachment: sample.attachment().map(|a| a.to_bytes().into_owned()),
                    rx_unix_ns: unix_now_ns(),
                };
                for old in q.push(item) {
                    d.record(&format_args!("{}: window dropped", old.robot));
                    c.add(|s| {
                        s.queue_dropped += 1;
                        *s.queue_dropped_by_robot.entry(old.robot.as_str().to_owned()).or_default() += 1;
                    });
                }
            })
            .await
            .map_err(zerr)
            .with_context(|| format!("subscribing to {sel}"))?;
        subscribers.push(sub);
    }
    Ok(subscribers)
}

/// Episode events → the episode tracker (episode and phase of each window).
async fn subscribe_events(
    ctx: &ServiceContext,
    cfg: &InferConfig,
    tracker: &Arc<Mutex<EpisodeTracker>>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let bad_events = Arc::new(Intake::new("episode event dropped"));
    let mut subscribers = Vec::new();
    for sel in keys::topic_selectors(&cfg.robots, Topic::Stream(temu_schemas::Stream::Events)) {
        let (t, bad) = (tracker.clone(), bad_events.clone());
        let sub = ctx
            .session
            .declare_subscriber(sel.clone())
            .callback(move |sample| {
                if let Some((robot, Message::Event(ev))) = bad.sensor(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
                    t.lock().expect("tracker lock").push(robot.as_str(), &ev);
                }
            })
            .await
            .map_err(zerr)
            .with_context(|| format!("subscribing to {sel}"))?;
        subscribers.push(sub);
    }
    Ok(subscribers)
}

/// Polls the model file every `watch_interval_ms`; once a change has held
/// for one more tick (the writer has finished), asks for a reload.
fn watch_model_file(cfg: &InferConfig, tx: std::sync::mpsc::Sender<Reload>, mut shutdown: temu_runtime::Shutdown) -> tokio::task::JoinHandle<()> {
    let (path, every) = (cfg.model.clone(), Duration::from_millis(cfg.watch_interval_ms));
    tokio::spawn(async move {
        let mut last = file_stamp(&path);
        loop {
            tokio::select! {
                _ = shutdown.wait() => break,
                _ = tokio::time::sleep(every) => {}
            }
            let now = file_stamp(&path);
            if now != last {
                // Wait for the writer to finish: the stamp must hold for one more tick.
                tokio::time::sleep(every.min(Duration::from_millis(200))).await;
                let settled = file_stamp(&path);
                if settled != now {
                    continue;
                }
                last = settled;
                tracing::info!(path = %path.display(), "model file changed; reloading");
                if tx.send(Reload { path: path.clone(), reply: None }).is_err() {
                    break;
                }
            }
        }
    })
}

/// The reload queryable `temu/v1/@control/infer/<instance>/reload`: a path
/// (or nothing: the configured model) confined to `models_dir`, handed to the
/// inference thread, its verdict replied as JSON.
async fn serve_reload_queryable(
    ctx: &ServiceContext,
    cfg: &InferConfig,
    tx: std::sync::mpsc::Sender<Reload>,
) -> Result<tokio::task::JoinHandle<()>> {
    let control_key = keys::control_key(SERVICE, &ctx.instance, "reload").context("reload key")?;
    let queryable = ctx.session.declare_queryable(control_key.clone()).await.map_err(zerr)?;
    tracing::info!(reload = %control_key, "reload queryable declared");
    let (default_path, models_dir) = (cfg.model.clone(), cfg.models_dir());
    Ok(tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let asked = query.payload().map(|p| String::from_utf8_lossy(&p.to_bytes()).trim().to_owned()).unwrap_or_default();
            let path = if asked.is_empty() { default_path.clone() } else { PathBuf::from(asked) };
            let reply = match confine(&path, &models_dir) {
                Err(error) => {
                    tracing::warn!(path = %path.display(), "reload refused: {error}");
                    ReloadReply { ok: false, model: String::new(), error: Some(error) }
                }
                Ok(path) => {
                    let (otx, orx) = tokio::sync::oneshot::channel();
                    if tx.send(Reload { path, reply: Some(otx) }).is_ok() {
                        orx.await.unwrap_or(ReloadReply { ok: false, model: String::new(), error: Some("service stopping".into()) })
                    } else {
                        ReloadReply { ok: false, model: String::new(), error: Some("service stopping".into()) }
                    }
                }
            };
            let key = query.key_expr().clone();
            if let Err(e) = query.reply(key, serde_json::to_string(&reply).expect("json")).await {
                tracing::warn!("reload reply failed: {e}");
            }
        }
    }))
}

/// Puts every prediction and alert the inference thread makes (one publisher
/// per robot and kind, declared on first use; alerts also to ROS 2 when
/// configured), until the thread's channel closes. On shutdown it closes the
/// queue so the thread drains and ends, then publishes what is left.
async fn publish_outputs(
    ctx: &ServiceContext,
    cfg: &InferConfig,
    task: Task,
    mut out_rx: tokio::sync::mpsc::Receiver<Out>,
    queue: &Arc<WindowQueue>,
    counters: &Arc<Counters>,
) -> Result<()> {
    let mut pubs: BTreeMap<(String, bool), zenoh::pubsub::Publisher<'static>> = BTreeMap::new();
    // One model, one task: its predictions and its kind of alert.
    let (prediction_topic, alert_topic) = (task.prediction_topic(), task.alert_topic());
    let put_failed = DropCounter::new("output put failed");
    let mut ros2 = cfg.ros2_alerts.enabled.then(|| Ros2Alerts::new(cfg.ros2_alerts.clone(), &ctx.session));
    let mut shutdown = ctx.shutdown.clone();
    let mut stopping = false;
    let mut seen_closed = 0u64;
    loop {
        let out = tokio::select! {
            biased;
            o = out_rx.recv() => match o { Some(o) => o, None => break },
            _ = shutdown.wait(), if !stopping => {
                stopping = true;
                queue.close();
                continue;
            }
        };
        let (robot, is_alert) = match &out {
            Out::Prediction(p) => (p.robot.clone(), false),
            Out::Alert(a) => (a.robot.clone(), true),
            Out::Slipping(a) => (a.robot.clone(), true),
        };
        if !pubs.contains_key(&(robot.clone(), is_alert)) {
            let rid = RobotId::new(robot.clone()).map_err(|e| anyhow!("{e}"))?;
            let (key, output) =
                if is_alert { (keys::key(&rid, alert_topic), Output::SlipAlert) } else { (keys::key(&rid, prediction_topic), Output::Prediction) };
            let p = declare_output_publisher(&ctx.session, key, output).await?;
            pubs.insert((robot.clone(), is_alert), p);
        }
        let publisher = &pubs[&(robot.clone(), is_alert)];
        let out_robot = robot;
        let json = match out {
            Out::Prediction(mut p) => {
                p.published_unix_ns = unix_now_ns();
                p.to_json()
            }
            Out::Alert(mut a) => {
                a.published_unix_ns = unix_now_ns();
                a.latency_ms = a.timing.sample_rx_unix_ns.map(|t| (a.published_unix_ns - t) as f64 / 1e6);
                tracing::info!(robot = %a.robot, episode = ?a.episode, p_slip = a.p_slip, degraded = ?a.degraded, "slip alert");
                a.to_json()
            }
            Out::Slipping(mut a) => {
                a.published_unix_ns = unix_now_ns();
                a.latency_ms = a.timing.sample_rx_unix_ns.map(|t| (a.published_unix_ns - t) as f64 / 1e6);
                tracing::info!(robot = %a.robot, episode = ?a.episode, frame_stamp_ns = a.frame_stamp_ns, p_slipping = a.p_slipping, "slipping alert");
                a.to_json()
            }
        };
        // This service's ROS 2 alert topic carries its model's alerts (the JSON's `format` says which kind).
        if let (true, Some(r)) = (is_alert, &mut ros2) {
            if let Err(e) = r.publish(&ctx.session, &out_robot, &json).await {
                counters.add(|s| s.put_failed += 1);
                put_failed.record(&format_args!("{out_robot}: ROS 2 alert not published: {e:#}"));
            }
        }
        if let Err(e) = publisher.put(json).await {
            counters.add(|s| s.put_failed += 1);
            put_failed.record(&format_args!("{} {}: not published: {e}", out_robot, if is_alert { "alert" } else { "prediction" }));
        }
        let closed = ctx.transports_closed();
        if closed != seen_closed {
            seen_closed = closed;
            counters.add(|s| s.transports_closed = closed);
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn inference_loop(
    mut model: Model,
    cfg: InferConfig,
    queue: Arc<WindowQueue>,
    reloads: std::sync::mpsc::Receiver<Reload>,
    out: tokio::sync::mpsc::Sender<Out>,
    counters: Arc<Counters>,
    tracker: Arc<Mutex<EpisodeTracker>>,
    refused: Arc<Intake>,
) -> Result<()> {
    let policy = cfg.policy_for(&model.info);
    let mut states: BTreeMap<String, (AlertState, std::time::Instant)> = BTreeMap::new();
    let wait = Duration::from_micros(cfg.batch_wait_us);
    let tick = Duration::from_millis(100);
    let idle_after = Duration::from_secs_f64(cfg.idle_evict_s);
    let mut last_sweep = std::time::Instant::now();
    let mut tracker_restarts = 0;
    loop {
        if last_sweep.elapsed() >= idle_after.min(Duration::from_secs(1)) {
            last_sweep = std::time::Instant::now();
            let idle: Vec<String> = states.iter().filter(|(_, (_, seen))| seen.elapsed() >= idle_after).map(|(r, _)| r.clone()).collect();
            for robot in idle {
                states.remove(&robot);
                tracker.lock().expect("tracker lock").forget(&robot);
                counters.add(|s| s.evicted += 1);
                tracing::info!(%robot, idle_s = cfg.idle_evict_s, "robot forgotten (idle)");
            }
            let r = tracker.lock().expect("tracker lock").restarts();
            if r > tracker_restarts {
                counters.add(|s| s.stream_restarts += r - tracker_restarts);
                tracker_restarts = r;
            }
        }
        while let Ok(r) = reloads.try_recv() {
            let reply = reload(&mut model, &r.path, cfg.threads);
            counters.add(|s| {
                if reply.ok {
                    s.reloads += 1;
                    s.model = reply.model.clone();
                } else {
                    s.reloads_rejected += 1;
                }
            });
            if let Some(tx) = r.reply {
                let _ = tx.send(reply);
            }
        }
        let Some(batch) = queue.take(cfg.max_batch, wait, tick) else { break };
        let (n, b) = queue.held();
        counters.add(|s| (s.queued, s.queued_bytes) = (n as u64, b));
        if batch.is_empty() {
            continue;
        }
        // Decode and prepare.
        let mut items = Vec::with_capacity(batch.len());
        for q in batch {
            let w = match decode_window(&q.payload.to_bytes()) {
                Ok(w) => w,
                Err(e) => {
                    refused.reject(&format_args!("{}: undecodable window: {e}", q.robot));
                    counters.add(|s| s.refused += 1);
                    continue;
                }
            };
            match prepare::prepare(&model.info, &w) {
                Ok((p, degraded)) => items.push((q, w, p, degraded)),
                Err(e) => {
                    refused.reject(&format_args!("{}: {e}", q.robot));
                    counters.add(|s| s.refused += 1);
                }
            }
        }
        if items.is_empty() {
            continue;
        }
        let start = unix_now_ns();
        let refs: Vec<&model::Prepared> = items.iter().map(|i| &i.2).collect();
        let outputs = match model.run(&refs) {
            Ok(o) => o,
            Err(e) => {
                // Should not happen with a validated model; never fatal.
                refused.reject(&format_args!("batch of {}: {e:#}", items.len()));
                counters.add(|s| s.refused += items.len() as u64);
                continue;
            }
        };
        let end = unix_now_ns();
        let n = items.len() as u32;
        counters.add(|s| s.batches += 1);
        for ((q, w, _, degraded), o) in items.into_iter().zip(outputs) {
            let robot = q.robot.as_str().to_owned();
            let (episode, phase, events_known) = {
                let t = tracker.lock().expect("tracker lock");
                let (e, p) = t.at(&robot, w.end_ns);
                (e, p, t.knows(&robot))
            };
            let wt = q.attachment.as_deref().and_then(decode_window_timing);
            let timing = Timing {
                sample_stamp_ns: wt.map(|t| t.sample_stamp_ns),
                sample_rx_unix_ns: wt.map(|t| t.sample_rx_unix_ns),
                window_tx_unix_ns: wt.map(|t| t.window_tx_unix_ns),
                window_rx_unix_ns: q.rx_unix_ns,
                infer_start_unix_ns: start,
                infer_end_unix_ns: end,
                batch_size: n,
            };
            let probes: BTreeMap<String, f32> = model.info.modalities.iter().cloned().zip(o.probes.iter().copied()).collect();
            let settings = policy.for_robot(&robot, events_known);
            let (state, seen) = states.entry(robot.clone()).or_insert_with(|| (AlertState::default(), std::time::Instant::now()));
            *seen = std::time::Instant::now();
            let restarts = state.restarts();
            let decision = state.update(
                settings,
                &Observation { episode, phase, events_known, reference_found: w.reference_found, window_end_ns: w.end_ns, p_slip: o.p_slip },
            );
            if state.restarts() > restarts {
                counters.add(|s| s.stream_restarts += 1);
                tracing::warn!(%robot, window_end_ns = w.end_ns, "the robot's windows jumped back in time (stream restarted): its alert state is reset");
            }
            let pred = Prediction {
                format: PREDICTION_FORMAT.into(),
                version: INFERENCE_MESSAGE_VERSION,
                robot: robot.clone(),
                episode,
                phase,
                window_end_ns: w.end_ns,
                spec_id: w.spec_id.clone(),
                model: model.info.id.clone(),
                p_slip: o.p_slip,
                probes,
                degraded: degraded.clone(),
                reference_found: w.reference_found,
                timing: timing.clone(),
                published_unix_ns: 0,
            };
            counters.add(|s| {
                s.predictions += 1;
                if !degraded.is_empty() {
                    s.degraded_predictions += 1;
                }
            });
            if out.blocking_send(Out::Prediction(pred)).is_err() {
                return Ok(());
            }
            match decision {
                Decision::Fire { .. } if model.info.task == Task::Onset => {
                    counters.add(|s| s.alerts += 1);
                    let alert = SlippingAlert {
                        format: SLIPPING_ALERT_FORMAT.into(),
                        version: INFERENCE_MESSAGE_VERSION,
                        robot,
                        episode,
                        phase,
                        frame_stamp_ns: w.end_ns.saturating_sub(1),
                        window_end_ns: w.end_ns,
                        p_slipping: o.p_slip,
                        threshold: settings.threshold,
                        model: model.info.id.clone(),
                        degraded,
                        latency_ms: None,
                        timing,
                        published_unix_ns: 0,
                    };
                    if out.blocking_send(Out::Slipping(alert)).is_err() {
                        return Ok(());
                    }
                }
                Decision::Fire { consecutive } => {
                    counters.add(|s| s.alerts += 1);
                    let alert = SlipAlert {
                        format: SLIP_ALERT_FORMAT.into(),
                        version: INFERENCE_MESSAGE_VERSION,
                        robot,
                        episode,
                        window_end_ns: w.end_ns,
                        p_slip: o.p_slip,
                        threshold: settings.threshold,
                        consecutive,
                        model: model.info.id.clone(),
                        degraded,
                        latency_ms: None,
                        timing,
                        published_unix_ns: 0,
                    };
                    if out.blocking_send(Out::Alert(alert)).is_err() {
                        return Ok(());
                    }
                }
                Decision::OutOfOrder => counters.add(|s| s.out_of_order += 1),
                Decision::Quiet => {}
            }
        }
    }
    Ok(())
}

/// Loads, validates and swaps; the old model keeps serving on any failure.
/// `path` resolved (symlinks followed) if it lies inside `dir`; otherwise
/// why not. A `..` component is refused before anything is resolved.
pub fn confine(path: &std::path::Path, dir: &std::path::Path) -> std::result::Result<PathBuf, String> {
    if path.components().any(|c| matches!(c, std::path::Component::ParentDir)) {
        return Err(format!("{}: `..` is not allowed in a model path", path.display()));
    }
    let root = std::fs::canonicalize(dir).map_err(|e| format!("models_dir {}: {e}", dir.display()))?;
    let full = if path.is_absolute() { path.to_path_buf() } else { root.join(path) };
    let real = std::fs::canonicalize(&full).map_err(|e| format!("{}: {e}", path.display()))?;
    if !real.starts_with(&root) {
        return Err(format!("{}: outside the models folder {} (models_dir)", path.display(), root.display()));
    }
    Ok(real)
}

fn reload(model: &mut Model, path: &std::path::Path, threads: usize) -> ReloadReply {
    match Model::load(path, threads) {
        Ok(new) if new.info.task != model.info.task => {
            let error = format!(
                "rejected {}: it is a {} model, the service serves a {} one (its keys and alerts differ; start another service for it)",
                path.display(),
                new.info.task,
                model.info.task
            );
            tracing::error!("{error}; still serving {}", model.info.id);
            ReloadReply { ok: false, model: model.info.id.clone(), error: Some(error) }
        }
        Ok(new) if new.info.spec_id != model.info.spec_id => {
            let error = format!(
                "rejected {}: its window spec {} differs from the serving model's {} (restart the windowing service with the new spec first)",
                path.display(),
                new.info.spec_id,
                model.info.spec_id
            );
            tracing::error!("{error}; still serving {}", model.info.id);
            ReloadReply { ok: false, model: model.info.id.clone(), error: Some(error) }
        }
        Ok(new) => {
            tracing::info!(old = %model.info.id, new = %new.info.id, "model swapped");
            *model = new;
            ReloadReply { ok: true, model: model.info.id.clone(), error: None }
        }
        Err(e) => {
            let error = format!("rejected: {e:#}");
            tracing::error!("{error}; still serving {}", model.info.id);
            ReloadReply { ok: false, model: model.info.id.clone(), error: Some(error) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reloads_stay_inside_the_models_folder() {
        let dir = tempfile::tempdir().unwrap();
        let models = dir.path().join("models");
        std::fs::create_dir(&models).unwrap();
        std::fs::write(models.join("m.onnx"), "x").unwrap();
        std::fs::write(dir.path().join("outside.onnx"), "x").unwrap();
        std::os::unix::fs::symlink(dir.path().join("outside.onnx"), models.join("link.onnx")).unwrap();
        assert_eq!(confine(&models.join("m.onnx"), &models).unwrap(), std::fs::canonicalize(models.join("m.onnx")).unwrap());
        assert!(confine(std::path::Path::new("m.onnx"), &models).is_ok(), "relative to the folder");
        for bad in [dir.path().join("outside.onnx"), models.join("link.onnx"), models.join("../outside.onnx"), PathBuf::from("/etc/passwd")] {
            let e = confine(&bad, &models).unwrap_err();
            assert!(e.contains("outside") || e.contains(".."), "{}: {e}", bad.display());
        }
    }

    fn q(robot: &str, i: u8) -> Queued {
        Queued { robot: RobotId::new(robot).unwrap(), payload: vec![i; 100].into(), attachment: None, rx_unix_ns: 0 }
    }

    fn taken(queue: &WindowQueue, max: usize) -> Vec<(String, u8)> {
        queue.take(max, Duration::ZERO, Duration::from_millis(1)).unwrap().iter().map(|b| (b.robot.as_str().to_owned(), b.payload.to_bytes()[0])).collect()
    }

    #[test]
    fn the_queue_drops_the_oldest_and_batches_what_is_there() {
        let queue = WindowQueue::new(3, 1 << 20);
        for i in 0..3 {
            assert!(queue.push(q("r0", i)).is_empty());
        }
        let dropped = queue.push(q("r0", 3));
        assert_eq!(dropped.iter().map(|d| d.payload.to_bytes()[0]).collect::<Vec<_>>(), vec![0], "full: the oldest goes");
        assert_eq!(taken(&queue, 2), vec![("r0".into(), 1), ("r0".into(), 2)], "at most max_batch, oldest first");
        assert_eq!(taken(&queue, 8).len(), 1);
        assert!(taken(&queue, 8).is_empty(), "empty after the tick");
        queue.close();
        assert!(queue.take(8, Duration::ZERO, Duration::from_millis(1)).is_none());
    }

    #[test]
    fn a_flooding_robot_loses_its_own_windows_not_the_others() {
        let queue = WindowQueue::new(4, 1 << 20);
        assert!(queue.push(q("quiet", 0)).is_empty());
        let mut dropped = Vec::new();
        for i in 0..50 {
            dropped.extend(queue.push(q("flood", i)));
        }
        assert!(queue.push(q("quiet", 1)).is_empty());
        assert_eq!(dropped.len(), 46);
        assert!(dropped.iter().all(|d| d.robot.as_str() == "flood"));
        // Batches take one window per robot in turn.
        assert_eq!(taken(&queue, 2), vec![("flood".into(), 46), ("quiet".into(), 0)]);
        assert_eq!(taken(&queue, 2), vec![("flood".into(), 47), ("quiet".into(), 1)]);
        // The byte bound drops from the robot holding the most bytes.
        let queue = WindowQueue::new(100, 1000);
        queue.push(q("quiet", 0));
        let dropped: Vec<Queued> = (0..20).flat_map(|i| queue.push(q("flood", i))).collect();
        assert!(!dropped.is_empty() && dropped.iter().all(|d| d.robot.as_str() == "flood"));
        assert!(taken(&queue, 100).contains(&("quiet".into(), 0)));
    }
}
