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
//! reach a file. They are found by `temu_schemas::wire::check`, which
//! refuses exactly what a full decode refuses (a property test says so)
//! without copying the frame: the recorder stores the bytes it received.
//!
//! Faults: a write that fails (a full disk) pauses recording — the message
//! is kept and written again every `flush_ms` until it goes through, and
//! meanwhile nothing more is taken from the subscription (bounded in
//! messages and bytes), so Zenoh applies backpressure and nothing received
//! is dropped; recording resumes by itself when space returns. A segment
//! conversion that fails is logged, counted and retried (backoff up to 60
//! s); its log stays on disk until its Parquet segment is durable. A frame
//! that can never convert — corrupt on disk inside a log (it fails its CRC
//! and the log goes on after it), or a poison message (its CRC holds, its
//! message does not decode) — is kept aside verbatim in
//! `part-<N>.quarantine` beside the segment, counted (`quarantined`) and
//! logged; the rest of the log converts instead of the log being retried
//! forever ([`temu_archive::wal::read_wal_with`]). At
//! shutdown, logs that still cannot be converted are left for the next
//! start (which recovers them) and reported. The recorder never drops:
//! it is lossless by backpressure.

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
use temu_runtime::report::{Exposition, Metrics, Report, Unit};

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
    /// … and its bound in payload bytes.
    pub queue_bytes: u64,
    pub zstd_level: i32,
    /// On shutdown, keep receiving until nothing arrives for this long.
    pub drain_ms: u64,
    /// At most this many segment conversions run at once; the rest wait their
    /// turn (their logs already handed to the OS). Every log of a fleet
    /// rotates on the same tick, and each conversion holds its batches and
    /// Parquet buffers, so this bounds the recorder's memory.
    pub conversions: usize,
    /// Prometheus endpoint (`host:port`); `None` = off.
    pub prometheus: Option<String>,
    /// Summary JSON written at shutdown; `None` = not written.
    pub summary: Option<PathBuf>,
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
            queue_bytes: 256 << 20,
            zstd_level: 1,
            drain_ms: 300,
            conversions: 2,
            prometheus: None,
            summary: None,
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
        if self.conversions == 0 {
            bail!("recorder: `conversions` (segment conversions at once) must be at least 1");
        }
        if self.queue_bytes < 1 << 20 {
            bail!("recorder: `queue_bytes` must be at least 1048576, got {}", self.queue_bytes);
        }
        if self.selectors.is_empty() {
            bail!("recorder: `selectors` must name at least one key expression");
        }
        Ok(())
    }
}

/// What a recording did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RecordSummary {
    /// Messages written to the archive.
    pub messages: u64,
    /// Their payload bytes.
    pub payload_bytes: u64,
    /// Messages refused as malformed (counted and logged, not recorded).
    pub malformed: u64,
    /// Segments converted to Parquet.
    pub segments: u64,
    /// Episodes added to the episodes table at shutdown.
    pub episodes_added: u64,
    /// Messages salvaged at start from an interrupted recording.
    pub recovered_at_start: u64,
    /// Writes that failed (each retried until it went through).
    pub write_errors: u64,
    /// Segment conversions that failed (each retried).
    pub conversion_failures: u64,
    /// Logs left unconverted at shutdown (kept; the next start recovers them).
    pub unconverted_logs: u64,
    /// Frames of finished logs that could never convert (corrupt on disk, or
    /// poison), kept aside in `part-<N>.quarantine` beside their segment.
    pub quarantined: u64,
    /// Messages received but not written when the recorder had to stop
    /// with its disk still failing (never acknowledged as recorded).
    pub unwritten: u64,
    /// Messages (and payload bytes) queued when the summary was taken (0 at shutdown).
    #[serde(default)]
    pub queued: u64,
    /// … and their payload bytes.
    #[serde(default)]
    pub queued_bytes: u64,
    /// Segment conversions running or waiting their turn (or a retry) when
    /// the summary was taken (0 at shutdown).
    #[serde(default)]
    pub converting: u64,
}

impl Exposition for RecordSummary {
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
        m.counter("messages", "Messages written to the archive's logs.", self.messages)?;
        m.counter("payload_bytes", "Payload bytes of the messages written.", self.payload_bytes)?;
        m.counter("malformed", "Messages refused as malformed (counted and logged).", self.malformed)?;
        m.counter("segments", "Segments converted to Parquet.", self.segments)?;
        m.counter("episodes_added", "Episodes added to the episodes table.", self.episodes_added)?;
        m.counter("recovered_at_start", "Messages salvaged from an interrupted recording at start.", self.recovered_at_start)?;
        m.counter("write_errors", "Writes or flushes that failed (each retried).", self.write_errors)?;
        m.counter("conversion_failures", "Segment conversions that failed (each retried).", self.conversion_failures)?;
        m.counter("quarantined", "Log frames that could never convert, kept aside in a quarantine file.", self.quarantined)?;
        m.counter("unwritten", "Messages received but never written (stopped with the disk failing).", self.unwritten)?;
        m.gauge("unconverted_logs", "Logs left unconverted at shutdown.", None, self.unconverted_logs as f64)?;
        m.gauge("queued", "Messages received and not yet written.", None, self.queued as f64)?;
        m.gauge("queued", "Payload bytes received and not yet written.", Some(Unit::Bytes), self.queued_bytes as f64)?;
        m.gauge("converting", "Segment conversions running or waiting their turn.", None, self.converting as f64)
    }
}

/// Closing a log: fsync it, then convert it. What is left to do comes back
/// with the error, so it can be retried.
enum Job {
    Finish(WalWriter),
    Convert(PathBuf),
}

impl Job {
    /// `Ok(frames quarantined)`.
    fn run(self, props: &WriterProperties) -> std::result::Result<u64, (Job, String)> {
        let path = match self {
            Job::Finish(w) => match w.finish() {
                Ok(p) => p,
                Err((w, e)) => return Err((Job::Finish(w), e.to_string())),
            },
            Job::Convert(p) => p,
        };
        match convert_wal(&path, props) {
            Ok((scan, _)) => {
                // A finished log is whole: anything skipped or cut off is corruption, kept aside and reported.
                if let Some(side) = &scan.quarantine_file {
                    tracing::error!(
                        log = %path.display(),
                        frames = scan.quarantined,
                        bytes = scan.quarantined_bytes,
                        side_file = %side.display(),
                        "frames that can never convert were kept aside ({}); the rest of the log converted",
                        scan.quarantine_problem.as_deref().unwrap_or("")
                    );
                }
                if scan.tail_bytes > 0 {
                    tracing::error!(log = %path.display(), bytes = scan.tail_bytes, "a finished log ended in unreadable bytes ({}); they were not converted", scan.tail_problem.as_deref().unwrap_or(""));
                }
                Ok(scan.quarantined)
            }
            Err(e) => Err((Job::Convert(path), e.to_string())),
        }
    }

    fn path(&self) -> &std::path::Path {
        match self {
            Job::Finish(w) => w.path(),
            Job::Convert(p) => p,
        }
    }
}

/// A conversion running, or waiting its turn (`retry` due now) or a retry.
struct Conversion {
    task: Option<JoinHandle<std::result::Result<u64, (Job, String)>>>,
    retry: Option<(Job, Instant)>,
    attempts: u32,
}

struct OpenLog {
    wal: WalWriter,
    opened: Instant,
}

/// The open write-ahead logs, one per (robot, stream).
struct OpenLogs {
    root: PathBuf,
    /// Per robot, per stream (in `Stream::ALL` order): the open log.
    logs: BTreeMap<RobotId, [Option<OpenLog>; Stream::ALL.len()]>,
    robots: BTreeSet<RobotId>,
    rotate_bytes: u64,
}

impl OpenLogs {
    /// Appends a payload; returns the log if it is now due for rotation by size.
    fn append(&mut self, robot: &RobotId, stream: Stream, payload: &[u8]) -> Result<Option<OpenLog>> {
        let slot = Stream::ALL.iter().position(|s| *s == stream).unwrap_or(0);
        // The common case — the robot's log of this stream is open — looks up without allocating.
        if self.logs.get(robot).is_none_or(|l| l[slot].is_none()) {
            let dir = archive::stream_dir(&self.root, robot, stream);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let index = next_free_index(&dir)?;
            let wal = WalWriter::create(dir.join(archive::wal_segment_name(index)), robot, stream)?;
            self.robots.insert(robot.clone());
            self.logs.entry(robot.clone()).or_default()[slot] = Some(OpenLog { wal, opened: Instant::now() });
        }
        let logs = self.logs.get_mut(robot).expect("inserted above");
        let log = logs[slot].as_mut().expect("opened above");
        log.wal.append(payload)?;
        Ok(if log.wal.bytes() >= self.rotate_bytes { logs[slot].take() } else { None })
    }

    /// Removes the logs older than `age`.
    fn take_older_than(&mut self, age: Duration) -> Vec<OpenLog> {
        let now = Instant::now();
        let mut due = Vec::new();
        for logs in self.logs.values_mut() {
            for slot in logs.iter_mut() {
                if slot.as_ref().is_some_and(|l| now.duration_since(l.opened) >= age) {
                    due.extend(slot.take());
                }
            }
        }
        due
    }

    fn open(&mut self) -> impl Iterator<Item = &mut OpenLog> {
        self.logs.values_mut().flat_map(|l| l.iter_mut().flatten())
    }
}

/// The state of a running recording.
struct Recording {
    logs: OpenLogs,
    converting: Vec<Conversion>,
    /// At most this many conversions run at once.
    max_running: usize,
    props: Arc<WriterProperties>,
    summary: RecordSummary,
    intake: Intake,
    progress: Arc<AtomicU64>,
    /// A validated message whose write failed: written again before anything else is taken.
    stalled: Option<(RobotId, Stream, Vec<u8>, Instant)>,
}

impl Recording {
    /// Validates and appends one sample; rotates its log when full.
    fn accept(&mut self, key: &str, payload: &zenoh::bytes::ZBytes) {
        let payload = payload.to_bytes();
        let Some((robot, stream)) = self.intake.sensor_checked(key, &payload) else { return };
        if let Err(e) = self.write(&robot, stream, &payload) {
            let payload = payload.into_owned();
            self.summary.write_errors += 1;
            tracing::error!(
                "archive write failed: {e:#} — recording paused (is the disk full?); the message is kept and \
                 written again every flush interval, nothing received is dropped (senders are held back meanwhile)"
            );
            self.stalled = Some((robot, stream, payload, Instant::now()));
        }
    }

    /// Appends; on failure nothing was taken (the caller keeps the message).
    fn write(&mut self, robot: &RobotId, stream: Stream, payload: &[u8]) -> Result<()> {
        let full = self.logs.append(robot, stream, payload)?;
        self.summary.messages += 1;
        self.summary.payload_bytes += payload.len() as u64;
        self.progress.fetch_add(1, Ordering::Relaxed);
        if let Some(full) = full {
            self.close(full);
        }
        Ok(())
    }

    /// Retries a stalled write; whether recording can go on.
    fn unstall(&mut self) -> bool {
        if let Some((robot, stream, payload, since)) = self.stalled.take() {
            match self.write(&robot, stream, &payload) {
                Ok(()) => tracing::warn!(paused_s = since.elapsed().as_secs_f64(), "archive writes succeed again: recording resumed"),
                Err(_) => {
                    self.summary.write_errors += 1;
                    self.stalled = Some((robot, stream, payload, since));
                }
            }
        }
        self.stalled.is_none()
    }

    /// Queues a log to be fsynced and converted into its Parquet segment on a
    /// blocking thread, at most `max_running` at once. Its buffered frames go
    /// to the OS now, so a kill while it waits loses nothing.
    fn close(&mut self, mut log: OpenLog) {
        self.summary.segments += 1;
        if let Err(e) = log.wal.flush() {
            // `finish` flushes again (and is retried) when its turn comes.
            tracing::warn!(log = %log.wal.path().display(), "handing a rotated log to the OS failed: {e:#} (retried when it converts)");
        }
        self.converting.push(Conversion { task: None, retry: Some((Job::Finish(log.wal), Instant::now())), attempts: 0 });
        self.start_due();
    }

    /// Starts waiting conversions whose time has come, earliest first, while
    /// fewer than `max_running` run.
    fn start_due(&mut self) {
        let now = Instant::now();
        let mut running = self.converting.iter().filter(|c| c.task.is_some()).count();
        while running < self.max_running {
            let next = (self.converting.iter().enumerate())
                .filter_map(|(i, c)| c.retry.as_ref().filter(|(_, due)| *due <= now).map(|(_, due)| (*due, i)))
                .min();
            let Some((_, i)) = next else { break };
            let (job, _) = self.converting[i].retry.take().expect("picked above");
            self.converting[i].attempts += 1;
            self.converting[i].task = Some(self.spawn(job));
            running += 1;
        }
    }

    fn spawn(&self, job: Job) -> JoinHandle<std::result::Result<u64, (Job, String)>> {
        let props = self.props.clone();
        tokio::task::spawn_blocking(move || {
            let done = job.run(&props);
            // A conversion's batches, row group and zstd buffers are freed now; give their pages back.
            temu_runtime::malloc::release_free_memory();
            done
        })
    }

    /// Reaps finished conversions; failed ones are logged, counted and
    /// scheduled again (backoff 1, 2, 4 … 60 s); due ones start (within the cap).
    async fn tend_conversions(&mut self) {
        let mut i = 0;
        while i < self.converting.len() {
            let c = &mut self.converting[i];
            if c.task.as_ref().is_some_and(|t| t.is_finished()) {
                let task = c.task.take().expect("checked");
                match task.await {
                    Ok(Ok(q)) => {
                        self.summary.quarantined += q;
                        self.converting.swap_remove(i);
                        continue;
                    }
                    Ok(Err((job, e))) => {
                        self.summary.conversion_failures += 1;
                        let c = &mut self.converting[i];
                        let wait = Duration::from_secs(1u64 << c.attempts.min(6)).min(Duration::from_secs(60));
                        tracing::error!(log = %job.path().display(), attempt = c.attempts, retry_in_s = wait.as_secs(), "segment conversion failed: {e} (the log is kept)");
                        c.retry = Some((job, Instant::now() + wait));
                    }
                    Err(e) => {
                        // A panic in the converter: the log stays on disk for the next start's recovery.
                        self.summary.conversion_failures += 1;
                        tracing::error!("segment conversion task failed: {e}; its log is left for recovery");
                        self.converting.swap_remove(i);
                        continue;
                    }
                }
            }
            i += 1;
        }
        self.start_due();
    }

    /// Shutdown: every conversion finished (still at most `max_running` at
    /// once), failed ones tried `tries` more times without waiting out their
    /// backoff; returns how many logs are left unconverted.
    async fn finish_conversions(&mut self, tries: u32) -> u64 {
        let mut left = 0;
        let now = Instant::now();
        for c in &mut self.converting {
            c.attempts = 0;
            if let Some((_, due)) = &mut c.retry {
                *due = now;
            }
        }
        loop {
            self.start_due();
            let Some(i) = self.converting.iter().position(|c| c.task.is_some()) else {
                // Nothing running: wait for the earliest retry, or stop.
                match self.converting.iter().filter_map(|c| c.retry.as_ref().map(|(_, due)| *due)).min() {
                    Some(due) => {
                        tokio::time::sleep_until(due.into()).await;
                        continue;
                    }
                    None => break,
                }
            };
            let task = self.converting[i].task.take().expect("found above");
            match task.await {
                Ok(Ok(q)) => {
                    self.summary.quarantined += q;
                    self.converting.swap_remove(i);
                }
                Ok(Err((job, e))) => {
                    self.summary.conversion_failures += 1;
                    let c = &mut self.converting[i];
                    tracing::error!(log = %job.path().display(), attempt = c.attempts, "segment conversion failed at shutdown: {e}");
                    if c.attempts >= tries {
                        left += 1;
                        self.converting.swap_remove(i);
                    } else {
                        c.retry = Some((job, Instant::now() + Duration::from_millis(500)));
                    }
                }
                Err(e) => {
                    tracing::error!("segment conversion task failed: {e}; its log is left for recovery");
                    left += 1;
                    self.converting.swap_remove(i);
                }
            }
        }
        left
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
        // Recording goes on (new logs take the next free indices); what failed stays for `temu archive recover`.
        if !rep.logs_failed.is_empty() {
            tracing::error!(logs = rep.logs_failed.len(), "write-ahead logs of an interrupted recording could not be recovered; they are kept, and `temu archive check` reports them");
        }
        summary.recovered_at_start = rep.messages_salvaged;
    }

    // Bounded in messages and in payload bytes (`queue`, `queue_bytes`): when full, Zenoh holds the senders back.
    let bounds = temu_runtime::Bounds { messages: cfg.queue, bytes: cfg.queue_bytes };
    // The payload stays in Zenoh's buffer until it is written (no copy per message).
    let (mut rx, subscriptions) = temu_runtime::subscribe_bounded(&ctx.session, &cfg.selectors, bounds, |_, s| {
        (s.key_expr().as_str().to_owned(), s.payload().clone())
    })
    .await?;
    tracing::info!(out = %root.display(), selectors = ?cfg.selectors, "recording");

    let mut rec = Recording {
        logs: OpenLogs { root: root.clone(), logs: BTreeMap::new(), robots: BTreeSet::new(), rotate_bytes: cfg.rotate_bytes },
        converting: Vec::new(),
        max_running: cfg.conversions,
        props: props.clone(),
        summary,
        intake: Intake::new("malformed payload"),
        progress,
        stalled: None,
    };
    let report = Report::new(RecordSummary::default());
    let exposed = report.expose(ctx, cfg.prometheus.as_deref()).await?;
    let mut refreshed = Instant::now();
    let mut flush = tokio::time::interval(Duration::from_millis(cfg.flush_ms));
    let mut shutdown = ctx.shutdown.clone();
    let rotate_after = Duration::from_secs_f64(cfg.rotate_secs);
    let mut flush_failing = false;
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            msg = rx.recv(), if rec.stalled.is_none() => {
                let Some((key, payload)) = msg else { break };
                rec.accept(&key, &payload);
            }
            _ = flush.tick() => {
                rec.unstall();
                for log in rec.logs.take_older_than(rotate_after) {
                    rec.close(log);
                }
                let mut failed = None;
                for log in rec.logs.open() {
                    if let Err(e) = log.wal.flush() {
                        failed = Some(e);
                    }
                }
                match failed {
                    Some(e) => {
                        rec.summary.write_errors += 1;
                        if !flush_failing {
                            tracing::error!("archive flush failed: {e:#} — the frames stay buffered and are written again every flush interval (is the disk full?)");
                        }
                        flush_failing = true;
                    }
                    None if flush_failing => {
                        tracing::warn!("archive flushes succeed again");
                        flush_failing = false;
                    }
                    None => {}
                }
                rec.tend_conversions().await;
                if refreshed.elapsed() >= temu_runtime::report::REFRESH {
                    refreshed = Instant::now();
                    let mut now = rec.summary.clone();
                    now.malformed = rec.intake.dropped();
                    let (n, b) = rx.held();
                    (now.queued, now.queued_bytes) = (n as u64, b);
                    now.converting = rec.converting.len() as u64;
                    report.set(&now);
                }
            }
        }
    }

    // Drain: keep what is still in flight until the keys fall quiet for
    // `drain_ms` (at most 5 s), then stop receiving.
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if !rec.unstall() {
            tokio::time::sleep(Duration::from_millis(cfg.flush_ms)).await;
            continue;
        }
        match tokio::time::timeout(Duration::from_millis(cfg.drain_ms), rx.recv()).await {
            Ok(Some((key, payload))) => rec.accept(&key, &payload),
            _ => break,
        }
    }
    subscriptions.stop();
    if rec.stalled.take().is_some() {
        rec.summary.unwritten += 1;
        tracing::error!("stopping with a write still failing: 1 message received was not recorded");
    }
    for log in rec.logs.take_older_than(Duration::ZERO) {
        rec.close(log);
    }
    rec.summary.unconverted_logs = rec.finish_conversions(3).await;
    if rec.summary.unconverted_logs > 0 {
        tracing::error!(
            logs = rec.summary.unconverted_logs,
            "write-ahead logs left unconverted (kept on disk; the next recorder start or `temu archive recover` converts them)"
        );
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
    report.finish(exposed, &summary, cfg.summary.as_deref())?;
    tracing::info!(messages = summary.messages, segments = summary.segments, malformed = summary.malformed, "recording closed");
    Ok(summary)
}

