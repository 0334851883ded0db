//! # temu-replay: an archive back onto Zenoh, with its recorded timing
//!
//! [`run`] publishes the messages of a TEMU archive on the keys of
//! [`temu_schemas::keys::stream_key`], wire-encoded
//! ([`temu_schemas::wire`]), one publisher per (published robot, stream)
//! with the QoS of [`temu_runtime::qos`] (profile [`QosProfile::Lossless`]
//! by default: replay slows down rather than lose data).
//!
//! # Selection
//!
//! - `robots` (empty = every robot of the archive) × `streams` (empty =
//!   every stream); `remap` publishes an archive robot under another id.
//!   Two archive robots may not end up on one published id.
//! - The window `[origin + start_s, origin + start_s + duration_s)` of sensor
//!   stamps, where `origin` is the first stamp of the selected robots over
//!   all their streams (replayed or not, so a stream filter does not move
//!   the window).
//!
//! # Order (deterministic)
//!
//! Messages are published in increasing
//! `(stamp_ns, published robot id, stream tag, seq)`: a k-way merge of one
//! reader per (robot, stream), each read batch by batch in its archive
//! order. It relies on the archive invariant that a stream's rows are in
//! source order with non-decreasing stamps (a stream that breaks it is
//! replayed in row order, with a warning). Zenoh keeps the order per
//! publisher; across streams of different priorities (see
//! [`temu_runtime::qos`]) a subscriber may see them interleaved differently.
//!
//! # Timing
//!
//! The first message goes out at once at wall time `t0`; message `i` at
//! `t0 + (stamp_i − stamp_first) / rate` (absolute deadlines: a publisher
//! that fell behind catches up). With `fast`, there is no waiting. Stamps are
//! never rewritten to the publication time.
//!
//! # Loop
//!
//! With `loop`, the selection is replayed again and again until shutdown.
//! Pass k (from 0) shifts every `stamp_ns` by `k × (span + 1 ms)`, where
//! `span` is last − first stamp of the selected window, and every `seq` of a
//! (robot, stream) by `k × n`, where `n` is that stream's message count in
//! the window. So downstream consumers see each stream's stamps strictly
//! increase and its sequence numbers continue without a gap (a window that
//! starts at seq `s0` gives `s0 … s0+n−1`, then `s0+n … s0+2n−1`, …), and
//! pacing continues seamlessly across passes.
//!
//! # Resources
//!
//! Parquet reading and decoding run on a blocking thread that sends chunks
//! of at most 256 messages or 4 MiB over a bounded channel (4 chunks), so
//! memory is one decoded batch per selected (robot, stream) plus a few
//! chunks, whatever the archive's size. A batch that fails to read or decode
//! ends the replay with an error naming the segment file.

pub mod cli;
mod merge;
pub mod publish;

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};
use temu_runtime::qos::{declare_stream_publisher, QosProfile};
use temu_runtime::telemetry::DropCounter;
use temu_runtime::{ServiceContext, ZenohConfig};
use temu_schemas::keys::RobotId;
use temu_schemas::Stream;
use tokio::sync::mpsc;
use tokio::time::Instant;

use crate::merge::Feed;
use crate::publish::{put_message, Pacer};

/// The service name (liveliness token `temu/v1/@service/replay/<instance>`).
pub const SERVICE: &str = "replay";

/// Chunks in flight between the reader thread and the publisher.
const FEED_CHUNKS: usize = 4;

/// A replay configuration. Every field is optional in TOML except `archive`
/// in practice (the CLI sets it); unknown keys are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    pub zenoh: ZenohConfig,
    /// The archive folder.
    pub archive: PathBuf,
    /// Speed: 1.0 = recorded timing, 2.0 = twice as fast. Finite, > 0.
    pub rate: f64,
    /// As fast as possible (ignores timing and `rate`).
    pub fast: bool,
    /// Start over at the end, until shutdown (see the crate docs for the
    /// stamp and seq shifts).
    #[serde(rename = "loop")]
    pub looped: bool,
    /// Skip the first `start_s` seconds of archive time (from its first stamp).
    pub start_s: f64,
    /// Replay only this much archive time after `start_s`.
    pub duration_s: Option<f64>,
    /// Streams to replay, by [`Stream::name`] (`ft`, `side_cam`, `events`, …);
    /// empty = all.
    #[serde(with = "stream_names")]
    pub streams: Vec<Stream>,
    /// Robots to replay; empty = every robot of the archive.
    pub robots: Vec<RobotId>,
    /// Publish archive robot `k` as robot `v`.
    pub remap: BTreeMap<RobotId, RobotId>,
    /// QoS profile of the publishers.
    pub qos: QosProfile,
    /// Before the first message, wait up to this many seconds for every
    /// publisher to have a subscriber (0 = start at once).
    pub await_subscribers_s: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            zenoh: ZenohConfig::default(),
            archive: PathBuf::new(),
            rate: 1.0,
            fast: false,
            looped: false,
            start_s: 0.0,
            duration_s: None,
            streams: Vec::new(),
            robots: Vec::new(),
            remap: BTreeMap::new(),
            qos: QosProfile::Lossless,
            await_subscribers_s: 0.0,
        }
    }
}

/// A replay config value that cannot be used; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid replay config: `{field}` {problem}")]
pub struct InvalidConfig {
    pub field: &'static str,
    pub problem: String,
}

impl ReplayConfig {
    /// Checks what can be checked without the archive (the robots of
    /// `robots` and `remap` are checked against it by [`run`]).
    pub fn validate(&self) -> Result<(), InvalidConfig> {
        let bad = |field: &'static str, problem: String| Err(InvalidConfig { field, problem });
        if self.archive.as_os_str().is_empty() {
            return bad("archive", "is required: the folder of the archive to replay".into());
        }
        if !(self.rate.is_finite() && self.rate > 0.0) {
            return bad("rate", format!("must be a finite number > 0 (1.0 = recorded timing), got {}", self.rate));
        }
        if !(self.await_subscribers_s.is_finite() && self.await_subscribers_s >= 0.0) {
            return bad("await_subscribers_s", format!("must be a finite number of seconds >= 0, got {}", self.await_subscribers_s));
        }
        if !(self.start_s.is_finite() && self.start_s >= 0.0) {
            return bad("start_s", format!("must be a finite number of seconds >= 0, got {}", self.start_s));
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return bad("duration_s", format!("must be a finite number of seconds > 0, got {d}"));
            }
        }
        let robots: BTreeSet<&RobotId> = self.robots.iter().collect();
        let mut targets = BTreeMap::new();
        for (from, to) in &self.remap {
            if !robots.is_empty() && !robots.contains(from) {
                return bad("remap", format!("maps robot `{from}`, which is not among `robots`"));
            }
            if let Some(other) = targets.insert(to, from) {
                return bad("remap", format!("maps both `{other}` and `{from}` to `{to}`"));
            }
        }
        // With an explicit robot list, a target that is also an unmapped
        // replayed robot would merge two robots' streams.
        for (to, from) in &targets {
            if robots.contains(*to) && !self.remap.contains_key(*to) {
                return bad("remap", format!("maps `{from}` to `{to}`, which is also replayed under its own id"));
            }
        }
        Ok(())
    }
}

/// What a replay did.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ReplaySummary {
    /// Messages published (puts that succeeded).
    pub messages: u64,
    /// Their wire-encoded size.
    pub payload_bytes: u64,
    /// Puts that failed and were skipped (logged, see [`publish`]).
    pub publish_errors: u64,
    /// Stamp span of one pass of the selection (last − first stamp), seconds;
    /// 0 until a pass has been read completely.
    pub archive_span_s: f64,
    /// Wall time of [`run`], seconds.
    pub wall_s: f64,
    /// Passes published completely (1 for a whole plain replay; a pass cut
    /// by shutdown does not count).
    pub passes: u64,
}

/// Replays `cfg.archive` on `ctx.session` until the end (or, with `loop`,
/// until `ctx.shutdown`); shutdown stops it promptly, mid-sleep included.
/// `cfg.zenoh` is not used here: the session is the context's.
pub async fn run(cfg: ReplayConfig, ctx: &ServiceContext) -> Result<ReplaySummary> {
    cfg.validate()?;
    let started = Instant::now();
    let mut summary = ReplaySummary::default();
    let cfg = Arc::new(cfg);

    let plan = {
        let cfg = Arc::clone(&cfg);
        tokio::task::spawn_blocking(move || merge::plan(&cfg)).await.context("replay: archive planner failed")?
    }
    .with_context(|| format!("replaying {}", cfg_path(&cfg)))?;
    let Some(plan) = plan else {
        tracing::warn!(archive = %cfg.archive.display(), "the selected robots hold no messages: nothing to replay");
        summary.wall_s = started.elapsed().as_secs_f64();
        return Ok(summary);
    };
    let mut publishers = Vec::with_capacity(plan.sources.len());
    for s in &plan.sources {
        let p = declare_stream_publisher(&ctx.session, &s.published, s.stream, cfg.qos)
            .await
            .with_context(|| format!("declaring the publisher of robot {}, stream {}", s.published, s.stream))?;
        publishers.push(p);
    }
    if cfg.await_subscribers_s > 0.0 {
        publish::await_subscribers(&publishers, std::time::Duration::from_secs_f64(cfg.await_subscribers_s), &ctx.shutdown).await;
    }
    tracing::info!(
        archive = %cfg.archive.display(),
        sources = plan.sources.len(),
        rate = cfg.rate,
        fast = cfg.fast,
        looped = cfg.looped,
        "replay started"
    );

    let (tx, mut rx) = mpsc::channel::<Feed>(FEED_CHUNKS);
    let looped = cfg.looped;
    let reader = tokio::task::spawn_blocking(move || merge::feed(&plan, looped, &tx));

    let drops = DropCounter::new("replay publish");
    let mut shutdown = ctx.shutdown.clone();
    let mut pacer = Pacer::new(cfg.rate, cfg.fast);
    let published: Result<()> = async {
        'feed: loop {
            let feed = tokio::select! {
                biased;
                _ = shutdown.wait() => break 'feed,
                f = rx.recv() => f,
            };
            match feed {
                None => break 'feed,
                Some(Feed::PassEnd { span_ns }) => {
                    summary.passes += 1;
                    summary.archive_span_s = span_ns as f64 * 1e-9;
                }
                Some(Feed::Items(items)) => {
                    for item in items {
                        if shutdown.is_triggered() {
                            break 'feed;
                        }
                        if let Some(due) = pacer.due(item.msg.header().stamp_ns) {
                            tokio::select! {
                                biased;
                                _ = shutdown.wait() => break 'feed,
                                _ = tokio::time::sleep_until(due) => {}
                            }
                        }
                        let publisher = publishers.get(item.source).ok_or_else(|| anyhow!("replay: no publisher for source {} (bug)", item.source))?;
                        if let Some(n) = put_message(&ctx.session, publisher, &item.msg, &drops).await? {
                            summary.messages += 1;
                            summary.payload_bytes += n as u64;
                        }
                    }
                }
            }
        }
        Ok(())
    }
    .await;
    // Closing the channel stops the reader at its next send.
    drop(rx);
    let read = reader.await.context("replay: archive reader failed")?;
    published?;
    read.with_context(|| format!("replaying {}", cfg_path(&cfg)))?;

    summary.publish_errors = drops.total();
    summary.wall_s = started.elapsed().as_secs_f64();
    tracing::info!(
        messages = summary.messages,
        payload_bytes = summary.payload_bytes,
        passes = summary.passes,
        wall_s = summary.wall_s,
        publish_errors = summary.publish_errors,
        "replay finished"
    );
    Ok(summary)
}

fn cfg_path(cfg: &ReplayConfig) -> std::path::Display<'_> {
    cfg.archive.display()
}

/// Serde of a stream list by [`Stream::name`], the names of keys and archive
/// partitions (`ft`, not the enum's `force_torque`).
mod stream_names {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer, Serializer};
    use temu_schemas::Stream;

    pub fn serialize<S: Serializer>(streams: &[Stream], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(streams.iter().map(|st| st.name()))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Stream>, D::Error> {
        let names = Vec::<String>::deserialize(d)?;
        let mut out = Vec::with_capacity(names.len());
        for n in names {
            let s = Stream::from_name(&n).ok_or_else(|| {
                let known: Vec<&str> = Stream::ALL.iter().map(|s| s.name()).collect();
                D::Error::custom(format!("unknown stream `{n}` (streams: {})", known.join(", ")))
            })?;
            if !out.contains(&s) {
                out.push(s);
            }
        }
        Ok(out)
    }
}
