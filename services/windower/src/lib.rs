//! # temu-windower: the windowing service
//!
//! Subscribes to the sensor keys of one robot, several, or all
//! (`temu/v1/<robot|*>/sensor/*`), keeps one [`temu_window::Streamer`] per
//! robot — the same core and emit policy the offline dataset builder uses —
//! and publishes every final window on `temu/v1/<robot>/window`
//! ([`temu_schemas::window::encode_window`]) on the spec's hop grid, with a
//! [`temu_schemas::inference::WindowTiming`] attachment (when the sample that
//! completed it arrived, when it was put) for downstream latency figures.
//! A queryable on `temu/v1/<robot>/window/spec` answers with the spec's JSON,
//! so consumers (inference) can check that they agree with it before using a
//! window (every window also carries the spec id).
//!
//! Bounded: each robot's buffers are evicted as windows are emitted (the spec's
//! span plus the reference history); at most `max_robots` robots are tracked
//! (samples of further robots are counted and dropped); the subscriber queue
//! is bounded (Zenoh backpressure beyond it). Undecodable payloads, samples of
//! unused streams, duplicates, late and non-finite samples are counted and
//! logged (rate-limited), never fatal.

pub mod cli;

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use temu_runtime::qos::{declare_output_publisher, Output};
use temu_runtime::{zerr, Intake, ServiceContext, ZenohConfig};
use temu_schemas::inference::{encode_window_timing, unix_now_ns, WindowTiming};
use temu_schemas::keys::{self, RobotId, Topic};
use temu_schemas::window::{encode_window, Window, WindowSpec};
use temu_window::{Push, Streamer};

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
    /// Subscriber queue length (samples).
    pub queue: usize,
}

impl Default for WindowerConfig {
    fn default() -> Self {
        WindowerConfig { zenoh: ZenohConfig::default(), spec: None, robots: Vec::new(), max_robots: 256, queue: 16 * 1024 }
    }
}

impl WindowerConfig {
    pub fn validate(&self) -> Result<()> {
        if self.max_robots == 0 || self.queue == 0 {
            bail!("invalid window config: `max_robots` and `queue` must be positive");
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

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct WindowerSummary {
    pub samples: u64,
    pub windows: u64,
    pub robots: u64,
    pub dropped: u64,
}

struct RobotState {
    streamer: Streamer,
    publisher: zenoh::pubsub::Publisher<'static>,
}

/// Runs until `ctx.shutdown`.
pub async fn run(cfg: WindowerConfig, ctx: &ServiceContext) -> Result<WindowerSummary> {
    cfg.validate()?;
    let spec = cfg.load_spec()?;
    let spec_json = spec.to_json();
    let spec_id = spec.id();
    let intake = Intake::new("window input dropped");
    let selectors: Vec<String> = if cfg.robots.is_empty() {
        keys::all_streams(None)
    } else {
        cfg.robots.iter().flat_map(|r| keys::all_streams(Some(r))).collect()
    };
    // The spec queryable: one per served robot, or one for all.
    let spec_keys: Vec<String> = if cfg.robots.is_empty() {
        vec![keys::topic_selector(None, Topic::WindowSpec)]
    } else {
        cfg.robots.iter().map(|r| keys::key(r, Topic::WindowSpec)).collect()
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
    let (mut rx, subscriptions) = temu_runtime::subscribe_all(&ctx.session, &selectors, cfg.queue).await?;
    tracing::info!(spec = %spec_id, selectors = ?selectors, "windowing");
    let mut robots: BTreeMap<RobotId, RobotState> = BTreeMap::new();
    let mut summary = WindowerSummary::default();
    let mut out: Vec<Window> = Vec::new();
    let mut shutdown = ctx.shutdown.clone();
    loop {
        let (key, payload) = tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            m = rx.recv() => match m { Some(m) => m, None => break },
        };
        summary.samples += 1;
        let rx_unix_ns = unix_now_ns();
        let Some((robot, msg)) = intake.sensor(&key, &payload) else { continue };
        if !robots.contains_key(&robot) {
            if robots.len() >= cfg.max_robots {
                intake.reject(&format_args!("{robot}: more than max_robots = {} robots", cfg.max_robots));
                continue;
            }
            let publisher = declare_output_publisher(&ctx.session, keys::key(&robot, Topic::Window), Output::Window).await?;
            let streamer = Streamer::new(spec.clone()).map_err(|e| anyhow::anyhow!("window spec: {e}"))?;
            tracing::info!(%robot, "new robot");
            robots.insert(robot.clone(), RobotState { streamer, publisher });
        }
        let st = robots.get_mut(&robot).expect("inserted above");
        match st.streamer.push(&msg, &mut out) {
            // Events (subscribed with the sensor keys) and streams the spec does not use.
            Push::Accepted | Push::Unused => {}
            other => intake.reject(&format_args!("{key} seq {}: {other:?}", msg.header().seq)),
        }
        for w in out.drain(..) {
            let timing = WindowTiming { sample_rx_unix_ns: rx_unix_ns, window_tx_unix_ns: unix_now_ns(), sample_stamp_ns: msg.header().stamp_ns };
            st.publisher.put(encode_window(&w)).attachment(encode_window_timing(&timing).to_vec()).await.map_err(zerr)?;
            summary.windows += 1;
        }
    }
    subscriptions.stop();
    for q in &queryables {
        q.abort();
    }
    summary.robots = robots.len() as u64;
    summary.dropped = intake.dropped();
    tracing::info!(windows = summary.windows, robots = summary.robots, dropped = summary.dropped, "windowing stopped");
    Ok(summary)
}

/// Asks the windowing service for its spec of `robot` (waits up to `timeout`).
pub async fn query_spec(session: &zenoh::Session, robot: &RobotId, timeout: std::time::Duration) -> Result<WindowSpec> {
    let replies = session
        .get(keys::key(robot, Topic::WindowSpec))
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
