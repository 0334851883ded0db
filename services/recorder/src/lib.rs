//! # temu-recorder: Zenoh → archive
//!
//! Subscribes to sensor and event keys (default: every stream of every robot)
//! and writes the archive layout of [`temu_schemas::archive`].
//!
//! Crash safety: each (robot, stream) appends to a write-ahead log
//! (`.part-<N>.wal`, CRC-framed wire messages). Logs are handed to the OS every
//! `flush_ms`, so a SIGKILL loses at most that much; on rotation (every
//! `rotate_secs` or `rotate_bytes`) a log is fsynced and converted, on a
//! blocking thread, into the Parquet segment `part-<N>.parquet`, which appears
//! under its final name only once complete (so every final file opens
//! cleanly). A power loss can lose at most one rotation interval. After a
//! crash `temu archive recover` (or the next recorder start on the same
//! folder, which runs it first) salvages every log's valid prefix. Segment
//! numbers continue after the highest existing one: a segment is never
//! overwritten.
//!
//! Malformed payloads — undecodable bytes, or a message whose type differs
//! from its key's stream — are counted and logged (rate-limited) and never
//! reach a file.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use temu_archive::wal::{convert_wal, WalWriter};
use parquet::file::properties::WriterProperties;
use temu_archive::{next_free_index, repair, writer_properties};
use temu_runtime::{Intake, ServiceContext, ZenohConfig};
use temu_schemas::keys::{self, RobotId};
use temu_schemas::{archive, Stream};
use tokio::task::JoinHandle;

pub mod cli;

/// `[recorder]` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderConfig {
    pub zenoh: ZenohConfig,
    /// Archive folder (created if missing; an existing archive is appended to).
    pub out: PathBuf,
    /// Key expressions to record; default: all sensor and event keys of all robots.
    pub selectors: Vec<String>,
    /// Close and convert a segment after this many seconds.
    pub rotate_secs: f64,
    /// … or once its log reaches this many bytes.
    pub rotate_bytes: u64,
    /// Hand buffered log frames to the OS this often (bounds what a kill loses).
    pub flush_ms: u64,
    /// Subscriber queue length (messages); when full, Zenoh applies backpressure.
    pub queue: usize,
    pub zstd_level: i32,
    /// On shutdown, keep receiving until nothing arrives for this long.
    pub drain_ms: u64,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            zenoh: ZenohConfig::default(),
            out: PathBuf::new(),
            selectors: keys::all_streams(None),
            rotate_secs: 60.0,
            rotate_bytes: 256 << 20,
            flush_ms: 100,
            queue: 16 * 1024,
            zstd_level: 1,
            drain_ms: 300,
        }
    }
}

impl RecorderConfig {
    pub fn validate(&self) -> Result<()> {
        if self.out.as_os_str().is_empty() {
            bail!("recorder: `out` (the archive folder) is required");
        }
        if !(self.rotate_secs.is_finite() && self.rotate_secs > 0.0) {
            bail!("recorder: `rotate_secs` must be a positive number of seconds, got {}", self.rotate_secs);
        }
        if self.rotate_bytes < 4096 {
            bail!("recorder: `rotate_bytes` must be at least 4096, got {}", self.rotate_bytes);
        }
        if self.flush_ms == 0 || self.queue == 0 {
            bail!("recorder: `flush_ms` and `queue` must be positive");
        }
        if self.selectors.is_empty() {
            bail!("recorder: `selectors` must name at least one key expression");
        }
        Ok(())
    }
}

/// What a recording did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct RecordSummary {
    pub messages: u64,
    pub payload_bytes: u64,
    pub malformed: u64,
    pub segments: u64,
    pub episodes_added: u64,
    pub recovered_at_start: u64,
}

struct OpenLog {
    wal: WalWriter,
    opened: Instant,
}

/// The open write-ahead logs, one per (robot, stream).
struct OpenLogs {
    root: PathBuf,
    logs: BTreeMap<(RobotId, Stream), OpenLog>,
    robots: BTreeSet<RobotId>,
    rotate_bytes: u64,
}

impl OpenLogs {
    /// Appends a payload; returns the log if it is now due for rotation by size.
    fn append(&mut self, robot: RobotId, stream: Stream, payload: &[u8]) -> Result<Option<OpenLog>> {
        let k = (robot, stream);
        if !self.logs.contains_key(&k) {
            let dir = archive::stream_dir(&self.root, &k.0, stream);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let index = next_free_index(&dir)?;
            let wal = WalWriter::create(dir.join(archive::wal_segment_name(index)), &k.0, stream)?;
            self.robots.insert(k.0.clone());
            self.logs.insert(k.clone(), OpenLog { wal, opened: Instant::now() });
        }
        let log = self.logs.get_mut(&k).expect("inserted above");
        log.wal.append(payload)?;
        Ok(if log.wal.bytes() >= self.rotate_bytes { self.logs.remove(&k) } else { None })
    }

    /// Removes the logs older than `age`.
    fn take_older_than(&mut self, age: Duration) -> Vec<OpenLog> {
        let now = Instant::now();
        let due: Vec<_> =
            self.logs.iter().filter(|(_, l)| now.duration_since(l.opened) >= age).map(|(k, _)| k.clone()).collect();
        due.into_iter().filter_map(|k| self.logs.remove(&k)).collect()
    }
}

/// The state of a running recording.
struct Recording {
    logs: OpenLogs,
    converting: Vec<JoinHandle<Result<()>>>,
    props: Arc<WriterProperties>,
    summary: RecordSummary,
    intake: Intake,
    progress: Arc<AtomicU64>,
}

impl Recording {
    /// Validates and appends one sample; rotates its log when full.
    fn accept(&mut self, key: &str, payload: &[u8]) -> Result<()> {
        let Some((robot, msg)) = self.intake.sensor(key, payload) else { return Ok(()) };
        let stream = msg.stream();
        self.summary.messages += 1;
        self.summary.payload_bytes += payload.len() as u64;
        self.progress.fetch_add(1, Ordering::Relaxed);
        if let Some(full) = self.logs.append(robot, stream, payload)? {
            self.close(full);
        }
        Ok(())
    }

    /// Fsyncs a log and converts it into its Parquet segment on a blocking thread.
    fn close(&mut self, log: OpenLog) {
        let props = self.props.clone();
        self.converting.push(tokio::task::spawn_blocking(move || {
            let path = log.wal.finish()?;
            convert_wal(&path, &props)?;
            Ok(())
        }));
        self.summary.segments += 1;
    }
}

/// Records until `ctx.shutdown`; then closes every segment, adds the episodes
/// and writes the manifest.
pub async fn run(cfg: RecorderConfig, ctx: &ServiceContext) -> Result<RecordSummary> {
    run_with_progress(cfg, ctx, Arc::new(AtomicU64::new(0))).await
}

/// [`run`], counting recorded messages into `progress` as they arrive (for
/// benchmarks and supervisors).
pub async fn run_with_progress(cfg: RecorderConfig, ctx: &ServiceContext, progress: Arc<AtomicU64>) -> Result<RecordSummary> {
    cfg.validate()?;
    let root = cfg.out.clone();
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let props = Arc::new(writer_properties(cfg.zstd_level, 8192)?);
    let mut summary = RecordSummary::default();
    // Whatever an earlier crash left is salvaged before anything new is written.
    if std::fs::read_dir(&root)?.next().is_some() {
        let p = props.clone();
        let r = root.clone();
        let rep = tokio::task::spawn_blocking(move || repair::recover(&r, &p)).await??;
        if rep.logs_converted > 0 {
            tracing::warn!(logs = rep.logs_converted, messages = rep.messages_salvaged, "recovered an interrupted recording");
        }
        summary.recovered_at_start = rep.messages_salvaged;
    }

    let (mut rx, subscriptions) = temu_runtime::subscribe_all(&ctx.session, &cfg.selectors, cfg.queue).await?;
    tracing::info!(out = %root.display(), selectors = ?cfg.selectors, "recording");

    let mut rec = Recording {
        logs: OpenLogs { root: root.clone(), logs: BTreeMap::new(), robots: BTreeSet::new(), rotate_bytes: cfg.rotate_bytes },
        converting: Vec::new(),
        props: props.clone(),
        summary,
        intake: Intake::new("malformed payload"),
        progress,
    };
    let mut flush = tokio::time::interval(Duration::from_millis(cfg.flush_ms));
    let mut shutdown = ctx.shutdown.clone();
    let rotate_after = Duration::from_secs_f64(cfg.rotate_secs);
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            msg = rx.recv() => {
                let Some((key, payload)) = msg else { break };
                rec.accept(&key, &payload)?;
            }
            _ = flush.tick() => {
                for log in rec.logs.take_older_than(rotate_after) {
                    rec.close(log);
                }
                for log in rec.logs.logs.values_mut() {
                    log.wal.flush()?;
                }
                rec.converting.retain(|h| !h.is_finished());
            }
        }
    }

    // Drain: keep what is still in flight until the keys fall quiet for
    // `drain_ms` (at most 5 s), then stop receiving.
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_millis(cfg.drain_ms), rx.recv()).await {
            Ok(Some((key, payload))) => rec.accept(&key, &payload)?,
            _ => break,
        }
    }
    subscriptions.stop();
    for log in rec.logs.take_older_than(Duration::ZERO) {
        rec.close(log);
    }
    for h in std::mem::take(&mut rec.converting) {
        h.await.context("segment conversion task")??;
    }
    let robots = std::mem::take(&mut rec.logs.robots);
    let r = root.clone();
    let added = tokio::task::spawn_blocking(move || -> Result<u64> {
        let mut added = 0;
        for robot in &robots {
            added += repair::sync_episodes(&r, robot, &props)?;
        }
        repair::refresh_manifest(&r, serde_json::json!({"kind": "record"}))?;
        Ok(added)
    })
    .await??;
    let mut summary = rec.summary;
    summary.episodes_added = added;
    summary.malformed = rec.intake.dropped();
    tracing::info!(messages = summary.messages, segments = summary.segments, malformed = summary.malformed, "recording closed");
    Ok(summary)
}

