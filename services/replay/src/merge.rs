//! The reading side of replay: which (robot, stream)s to read, the stamp
//! window, the k-way merge and the loop shifts. Everything here is blocking
//! file I/O and Parquet decoding; [`crate::run`] calls it on a blocking thread
//! and receives the messages in chunks over a bounded channel.
//!
//! Memory: one decoded batch per selected (robot, stream) (the archive
//! reader's batch) plus the chunks in flight — never the whole archive.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};

use anyhow::{anyhow, bail, Context, Result};
use temu_archive::{Archive, ArchiveError, SegmentReader};
use temu_schemas::keys::RobotId;
use temu_schemas::{wire, Message, Stream};
use tokio::sync::mpsc;

use crate::ReplayConfig;

/// Gap between the last message of a pass and the first of the next, added
/// to the span so that a looped stream's stamps strictly increase.
pub(crate) const LOOP_GAP_NS: i64 = 1_000_000;
/// A chunk is sent once it holds this many messages…
const CHUNK_MESSAGES: usize = 256;
/// …or this many payload bytes (wire size), whichever comes first.
const CHUNK_BYTES: usize = 4 << 20;

/// One selected (robot, stream) of the archive and the robot id it is
/// published as.
#[derive(Debug, Clone)]
pub(crate) struct Source {
    pub robot: RobotId,
    pub published: RobotId,
    pub stream: Stream,
}

/// What to read: the sources, sorted by (published robot id, stream tag), and
/// the stamp window `[lo, hi)` in archive time.
#[derive(Debug)]
pub(crate) struct Plan {
    pub archive: Archive,
    pub sources: Vec<Source>,
    pub lo: i64,
    pub hi: i64,
}

/// A message of source `source`, already shifted for its pass.
#[derive(Debug)]
pub(crate) struct Item {
    pub source: usize,
    pub msg: Message,
}

/// What the reader thread sends.
#[derive(Debug)]
pub(crate) enum Feed {
    Items(Vec<Item>),
    /// The pass's last message has been sent; `span_ns` is the stamp span of
    /// one pass (last − first stamp of the selected window).
    PassEnd { span_ns: i64 },
}

fn seconds_to_ns(s: f64) -> i64 {
    // `as` saturates on overflow; the config checks finiteness and sign.
    (s * 1e9).round() as i64
}

/// An archive error as one message. Its `Display` already includes the
/// underlying cause (file name and all), so it is not kept as a separate
/// source: `{:#}` would print the cause twice.
fn archive_err(e: ArchiveError) -> anyhow::Error {
    anyhow!("{e}")
}

fn robot_list(robots: &[RobotId]) -> String {
    robots.iter().map(RobotId::as_str).collect::<Vec<_>>().join(", ")
}

/// Opens the archive and resolves the selection. `Ok(None)` when the
/// selected robots hold no messages at all.
pub(crate) fn plan(cfg: &ReplayConfig) -> Result<Option<Plan>> {
    let archive = Archive::open(&cfg.archive).map_err(archive_err).context("opening the archive")?;
    let in_archive = archive.robots().map_err(archive_err).context("listing the archive's robots")?;
    let robots: Vec<RobotId> = if cfg.robots.is_empty() {
        in_archive.clone()
    } else {
        let selected: BTreeSet<&RobotId> = cfg.robots.iter().collect();
        for r in &selected {
            if !in_archive.contains(r) {
                bail!("`robots`: robot `{r}` is not in archive {} (it has: {})", cfg.archive.display(), robot_list(&in_archive));
            }
        }
        selected.into_iter().cloned().collect()
    };
    for from in cfg.remap.keys() {
        if !robots.contains(from) {
            bail!(
                "`remap`: robot `{from}` is not among the replayed robots of {} ({})",
                cfg.archive.display(),
                robot_list(&robots)
            );
        }
    }
    // Two archive robots on one published id would interleave two sources in
    // one sequence space: refuse.
    let mut published: BTreeMap<RobotId, RobotId> = BTreeMap::new();
    for r in &robots {
        let p = cfg.remap.get(r).unwrap_or(r).clone();
        if let Some(other) = published.insert(p.clone(), r.clone()) {
            bail!("`remap`: robots `{other}` and `{r}` would both be published as `{p}`");
        }
    }

    // Time origin: the first stamp of the selected robots, over all their
    // streams (replayed or not), so that a stream filter does not move the
    // window; read from the segments' statistics, not their rows.
    let mut origin: Option<i64> = None;
    for r in &robots {
        for s in archive.streams(r) {
            let first = archive.first_stamp(r, s).map_err(archive_err).with_context(|| format!("reading robot {r}, stream {s}"))?;
            if let Some(first) = first {
                origin = Some(origin.map_or(first, |o| o.min(first)));
            }
        }
    }
    let Some(origin) = origin else { return Ok(None) };
    let lo = origin.saturating_add(seconds_to_ns(cfg.start_s));
    let hi = cfg.duration_s.map_or(i64::MAX, |d| lo.saturating_add(seconds_to_ns(d)));

    let wanted: Vec<Stream> = if cfg.streams.is_empty() { Stream::ALL.to_vec() } else { cfg.streams.clone() };
    let mut sources = Vec::new();
    for (published, robot) in &published {
        for s in archive.streams(robot) {
            if wanted.contains(&s) {
                sources.push(Source { robot: robot.clone(), published: published.clone(), stream: s });
            }
        }
    }
    // `published` is a BTreeMap and `streams` is in tag order, so `sources`
    // is sorted by (published id, tag): the source index is the merge's
    // (robot, stream) tie-breaker.
    Ok(Some(Plan { archive, sources, lo, hi }))
}

/// Reads one source: batch by batch, within the window.
struct Cursor {
    reader: SegmentReader,
    batch: std::vec::IntoIter<Message>,
    done: bool,
    last_stamp: i64,
    warned_order: bool,
}

impl Cursor {
    /// The next message of the source inside `[lo, hi)`. A stream's rows are
    /// in source order with non-decreasing stamps (every TEMU writer keeps
    /// this), so the first stamp at or past `hi` ends the source.
    fn next(&mut self, src: &Source, lo: i64, hi: i64) -> Result<Option<Message>> {
        while !self.done {
            if let Some(m) = self.batch.next() {
                let t = m.header().stamp_ns;
                if t < self.last_stamp && !self.warned_order {
                    self.warned_order = true;
                    tracing::warn!(robot = %src.robot, stream = %src.stream, "stamps go backwards in the archive; replay order follows the rows");
                }
                self.last_stamp = t;
                if t < lo {
                    continue;
                }
                if t >= hi {
                    self.done = true;
                    break;
                }
                return Ok(Some(m));
            }
            match self.reader.next() {
                None => self.done = true,
                Some(Ok(batch)) => self.batch = batch.into_iter(),
                Some(Err(e)) => {
                    self.done = true;
                    return Err(archive_err(e)).with_context(|| format!("reading robot {}, stream {}", src.robot, src.stream));
                }
            }
        }
        Ok(None)
    }
}

/// The k-way merge of every source of a plan, in the order
/// (stamp_ns, published robot id, stream tag, seq).
struct Merge<'a> {
    plan: &'a Plan,
    cursors: Vec<Cursor>,
    heads: Vec<Option<Message>>,
    heap: BinaryHeap<Reverse<(i64, usize, u64)>>,
}

impl<'a> Merge<'a> {
    fn new(plan: &'a Plan) -> Result<Merge<'a>> {
        let mut m = Merge { plan, cursors: Vec::new(), heads: Vec::new(), heap: BinaryHeap::new() };
        for (i, src) in plan.sources.iter().enumerate() {
            let reader = plan
                .archive
                .stream_reader(&src.robot, src.stream)
                .map_err(archive_err)
                .with_context(|| format!("robot {}, stream {}", src.robot, src.stream))?;
            m.cursors.push(Cursor {
                reader,
                batch: Vec::new().into_iter(),
                done: false,
                last_stamp: i64::MIN,
                warned_order: false,
            });
            m.heads.push(None);
            m.refill(i)?;
        }
        Ok(m)
    }

    fn refill(&mut self, i: usize) -> Result<()> {
        let src = &self.plan.sources[i];
        if let Some(msg) = self.cursors[i].next(src, self.plan.lo, self.plan.hi)? {
            let h = msg.header();
            self.heap.push(Reverse((h.stamp_ns, i, h.seq)));
            self.heads[i] = Some(msg);
        }
        Ok(())
    }

    fn next(&mut self) -> Result<Option<(usize, Message)>> {
        let Some(Reverse((_, i, _))) = self.heap.pop() else { return Ok(None) };
        let msg = self.heads[i].take().ok_or_else(|| anyhow!("replay merge: source {i} has no head (bug)"))?;
        self.refill(i)?;
        Ok(Some((i, msg)))
    }
}

/// Sends the plan's messages, pass after pass, until the end (or forever
/// with `looped`), or until the receiver is gone. Pass k ≥ 1 shifts stamps by
/// k × (span + [`LOOP_GAP_NS`]) and each source's seqs by k × (its message
/// count in the window), both learnt in pass 0.
pub(crate) fn feed(plan: &Plan, looped: bool, tx: &mpsc::Sender<Feed>) -> Result<()> {
    let n = plan.sources.len();
    let mut counts = vec![0u64; n];
    let mut span: Option<(i64, i64)> = None;
    let mut stamp_step = 0i64;
    for pass in 0u64.. {
        let k = i64::try_from(pass).map_err(|_| anyhow!("too many loop passes"))?;
        let stamp_shift = stamp_step.checked_mul(k).ok_or_else(|| anyhow!("loop pass {pass}: stamps overflow i64 ns"))?;
        let mut merge = Merge::new(plan)?;
        let mut chunk = Vec::with_capacity(CHUNK_MESSAGES);
        let mut chunk_bytes = 0usize;
        while let Some((i, mut msg)) = merge.next()? {
            let h = msg.header_mut();
            if pass == 0 {
                counts[i] += 1;
                span = Some(span.map_or((h.stamp_ns, h.stamp_ns), |(a, b)| (a.min(h.stamp_ns), b.max(h.stamp_ns))));
            } else {
                h.stamp_ns = h
                    .stamp_ns
                    .checked_add(stamp_shift)
                    .ok_or_else(|| anyhow!("loop pass {pass}: stamps overflow i64 ns"))?;
                h.seq = counts[i]
                    .checked_mul(pass)
                    .and_then(|s| h.seq.checked_add(s))
                    .ok_or_else(|| anyhow!("loop pass {pass}: seq overflows u64"))?;
            }
            chunk_bytes += wire::encoded_len(&msg);
            chunk.push(Item { source: i, msg });
            if chunk.len() >= CHUNK_MESSAGES || chunk_bytes >= CHUNK_BYTES {
                chunk_bytes = 0;
                let full = std::mem::replace(&mut chunk, Vec::with_capacity(CHUNK_MESSAGES));
                if tx.blocking_send(Feed::Items(full)).is_err() {
                    return Ok(()); // the publisher stopped (shutdown)
                }
            }
        }
        if !chunk.is_empty() && tx.blocking_send(Feed::Items(chunk)).is_err() {
            return Ok(());
        }
        let span_ns = span.map_or(0, |(first, last)| last - first);
        // An empty window has nothing to loop over.
        if tx.blocking_send(Feed::PassEnd { span_ns }).is_err() || !looped || span.is_none() {
            return Ok(());
        }
        stamp_step = span_ns.checked_add(LOOP_GAP_NS).ok_or_else(|| anyhow!("archive span overflows i64 ns"))?;
    }
    Ok(())
}
