//! The [`Assembler`]: per-stream sample buffers and the window function.
//! The invariants are the crate docs'.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Bound;

use serde::Serialize;
use temu_schemas::window::{
    ContactRule, ImageInput, SpecError, Tensor, Window, WindowInput, WindowSpec, FT_DIM, FT_INPUT, PROPRIO_DIM, PROPRIO_INPUT,
};
use temu_schemas::{Message, Stream};

use crate::image::{self, ImageError};

/// What [`Assembler::push`] did with a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Push {
    /// Buffered; it counts for every window whose range holds its stamp.
    Accepted,
    /// Same stream and same `seq`, or same adjusted stamp, as a sample already
    /// buffered (or already dropped as non-finite): ignored.
    Duplicate,
    /// Adjusted stamp older than `watermark - lateness_ns`, or older than what
    /// [`Assembler::evict`] has already let go: dropped.
    TooLate,
    /// An F/T, joint or gripper value is NaN or infinite: dropped (and counted
    /// in the `dropped_non_finite` of windows holding its stamp).
    NonFinite,
    /// Adjusted stamp implausibly far ahead of the watermark (the
    /// [`crate::ClockPolicy`] of a [`crate::Streamer`]): refused, so one
    /// sample stamped in the future cannot move the watermark. Only a
    /// `Streamer` returns it; the [`Assembler`] itself accepts any stamp.
    Ahead,
    /// The stream is not used by the spec (events, or a stream the spec has
    /// no input for): ignored.
    Unused,
    /// The message cannot be used: dropped.
    Undecodable(Undecodable),
}

/// Why a message is [`Push::Undecodable`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Undecodable {
    /// The frame cannot be turned into a tensor (JPEG, empty, wrong length).
    #[error("image: {0}")]
    Image(#[from] ImageError),
    /// `stamp_ns + clock offset` overflows i64.
    #[error("stamp {stamp_ns} plus the clock offset {offset_ns} overflows")]
    StampOverflow { stamp_ns: i64, offset_ns: i64 },
}

/// What happened to one stream's messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StreamCounters {
    pub accepted: u64,
    pub duplicates: u64,
    pub too_late: u64,
    pub non_finite: u64,
    pub undecodable: u64,
    pub unused: u64,
    pub ahead: u64,
    /// Accepted after a window it could have changed had already been
    /// emitted — stamped at or before its stream's final point of the last
    /// window out (the stream broke its stamp order by more than `skew_ns`,
    /// or came back after the deadline): it counts for later windows only,
    /// so that window may differ from what the offline builder makes.
    /// Counted by a [`crate::Streamer`] (the [`Assembler`] emits nothing).
    pub after_emit: u64,
}

impl StreamCounters {
    fn add(&mut self, o: &StreamCounters) {
        self.accepted += o.accepted;
        self.duplicates += o.duplicates;
        self.too_late += o.too_late;
        self.non_finite += o.non_finite;
        self.undecodable += o.undecodable;
        self.unused += o.unused;
        self.ahead += o.ahead;
        self.after_emit += o.after_emit;
    }
}

/// Per-stream [`StreamCounters`] of an [`Assembler`].
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    /// Indexed like [`Stream::ALL`].
    streams: [StreamCounters; 8],
}

impl Counters {
    pub fn stream(&self, s: Stream) -> &StreamCounters {
        &self.streams[stream_index(s)]
    }

    /// Every stream, in [`Stream::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (Stream, &StreamCounters)> {
        Stream::ALL.into_iter().zip(self.streams.iter())
    }

    /// The sum over streams.
    pub fn total(&self) -> StreamCounters {
        let mut t = StreamCounters::default();
        for c in &self.streams {
            t.add(c);
        }
        t
    }

    pub(crate) fn count_after_emit(&mut self, s: Stream) {
        self.streams[stream_index(s)].after_emit += 1;
    }

    pub(crate) fn count(&mut self, s: Stream, p: &Push) {
        let c = &mut self.streams[stream_index(s)];
        match p {
            Push::Accepted => c.accepted += 1,
            Push::Duplicate => c.duplicates += 1,
            Push::TooLate => c.too_late += 1,
            Push::NonFinite => c.non_finite += 1,
            Push::Ahead => c.ahead += 1,
            Push::Unused => c.unused += 1,
            Push::Undecodable(_) => c.undecodable += 1,
        }
    }
}

/// Mean absolute difference of two frames' pixels as a fraction of full scale
/// (0..=1; 0 when empty or of different sizes): exactly Σ|a − b| / (255 · n),
/// the sum taken in integers.
///
/// The tactile contact rule computes it for every frame of a window's
/// reference history (30 s of frames, for every window: 0.8 ms a window at
/// the onset spec's 16×16 when it was summed in f32, a dependent chain of
/// additions; two thirds of the onset windowing service's CPU). Summed as
/// integers it vectorises (a few µs). For 16×16 frames the decisions are
/// those of the f32 sum it replaced: d is k / 65,280 for an integer k, the
/// nearest such values lie ≥ 3·10⁻⁶ from 0.02 and 0.01 (the shipped onset
/// spec's `change` and half of it), and the f32 sum erred by < 5·10⁻⁷.
fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    if a.is_empty() || a.len() != b.len() {
        return 0.0;
    }
    // 2^24 pixels × 255 fits a u32: chunks keep the inner sum in u32 (what vectorises), whatever the frame size.
    let sum: u64 = a
        .chunks(1 << 24)
        .zip(b.chunks(1 << 24))
        .map(|(x, y)| u64::from(x.iter().zip(y).map(|(&p, &q)| u32::from(p.abs_diff(q))).sum::<u32>()))
        .sum();
    sum as f64 / (255.0 * a.len() as f64)
}

fn stream_index(s: Stream) -> usize {
    // Tags are 1..=8 in Stream::ALL order.
    usize::from(s.tag()).saturating_sub(1).min(7)
}

/// The pre-contact reference of a window (see the crate docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reference {
    /// Stamp of the gripper sample where the force rose to the contact force.
    pub edge_ns: i64,
    /// Stamp of the tactile frame used as the reference (<= `edge_ns`).
    pub frame_ns: i64,
}

/// One buffered sample.
#[derive(Debug, Clone)]
struct Entry<T> {
    seq: u64,
    value: T,
}

/// A stream's samples, keyed by adjusted stamp (unique: a second sample at
/// the same stamp is a duplicate), with the seq index for duplicate checks
/// and the (stamp, seq) of dropped non-finite samples.
#[derive(Debug, Clone)]
struct Buffer<T> {
    samples: BTreeMap<i64, Entry<T>>,
    seqs: BTreeMap<u64, i64>,
    non_finite: BTreeSet<(i64, u64)>,
    /// Samples older than this were evicted; later arrivals there are too late.
    floor: Option<i64>,
}

impl<T> Default for Buffer<T> {
    fn default() -> Self {
        Buffer { samples: BTreeMap::new(), seqs: BTreeMap::new(), non_finite: BTreeSet::new(), floor: None }
    }
}

impl<T> Buffer<T> {
    fn is_duplicate(&self, stamp: i64, seq: u64) -> bool {
        self.samples.contains_key(&stamp) || self.seqs.contains_key(&seq) || self.non_finite.contains(&(stamp, seq))
    }

    fn below_floor(&self, stamp: i64) -> bool {
        self.floor.is_some_and(|f| stamp < f)
    }

    fn insert(&mut self, stamp: i64, seq: u64, value: T) {
        self.samples.insert(stamp, Entry { seq, value });
        self.seqs.insert(seq, stamp);
    }

    /// Drops everything stamped before `cutoff`.
    fn evict(&mut self, cutoff: i64) {
        let kept = self.samples.split_off(&cutoff);
        let gone = std::mem::replace(&mut self.samples, kept);
        for e in gone.values() {
            self.seqs.remove(&e.seq);
        }
        self.non_finite = self.non_finite.split_off(&(cutoff, 0));
        self.floor = Some(self.floor.map_or(cutoff, |f| f.max(cutoff)));
    }

    fn range(&self, lo: i128, hi: i128) -> impl DoubleEndedIterator<Item = (&i64, &Entry<T>)> {
        let b = bounds(lo, hi);
        let empty = b.is_none();
        // An empty map range stands in for an empty interval (BTreeMap::range
        // panics on inverted bounds, which `bounds` never returns).
        let (l, h) = b.unwrap_or((Bound::Excluded(0), Bound::Excluded(1)));
        self.samples.range((l, h)).filter(move |_| !empty)
    }

    /// The sample nearest `target` among those stamped in `[lo, hi)`, with its
    /// stamp; ties go to the earlier stamp.
    fn nearest_entry(&self, lo: i128, hi: i128, target: i128) -> Option<(i64, &T)> {
        let before = self.range(lo, target + 1).next_back();
        let after = self.range(target + 1, hi).next();
        match (before, after) {
            (Some((&sb, b)), Some((&sa, a))) => {
                Some(if i128::from(sa) - target < target - i128::from(sb) { (sa, &a.value) } else { (sb, &b.value) })
            }
            (Some((&sb, b)), None) => Some((sb, &b.value)),
            (None, Some((&sa, a))) => Some((sa, &a.value)),
            (None, None) => None,
        }
    }

    /// [`Buffer::nearest_entry`]'s sample.
    fn nearest(&self, lo: i128, hi: i128, target: i128) -> Option<&T> {
        self.nearest_entry(lo, hi, target).map(|(_, v)| v)
    }

    /// The latest sample stamped in `[lo, hi)`.
    fn latest(&self, lo: i128, hi: i128) -> Option<&T> {
        self.range(lo, hi).next_back().map(|(_, e)| &e.value)
    }

    fn any_in(&self, lo: i128, hi: i128) -> bool {
        self.range(lo, hi).next().is_some()
    }

    fn first_in(&self, lo: i128, hi: i128) -> Option<i64> {
        self.range(lo, hi).next().map(|(s, _)| *s)
    }

    fn non_finite_in(&self, lo: i128, hi: i128) -> usize {
        match bounds(lo, hi) {
            None => 0,
            Some((l, h)) => {
                let l = match l {
                    Bound::Included(v) => Bound::Included((v, 0)),
                    _ => Bound::Unbounded,
                };
                let h = match h {
                    Bound::Excluded(v) => Bound::Excluded((v, 0)),
                    Bound::Included(v) => Bound::Included((v, u64::MAX)),
                    Bound::Unbounded => Bound::Unbounded,
                };
                self.non_finite.range((l, h)).count()
            }
        }
    }
}

/// `[lo, hi)` in i128 as i64 bounds for `BTreeMap::range`; `None` when empty.
fn bounds(lo: i128, hi: i128) -> Option<(Bound<i64>, Bound<i64>)> {
    let lo = lo.max(i128::from(i64::MIN));
    let hi = hi.min(i128::from(i64::MAX) + 1);
    if hi <= lo {
        return None;
    }
    // lo <= i64::MAX and hi - 1 >= i64::MIN here.
    let l = Bound::Included(lo as i64);
    let h = if hi == i128::from(i64::MAX) + 1 { Bound::Included(i64::MAX) } else { Bound::Excluded(hi as i64) };
    Some((l, h))
}

/// An image input and its stream's prepared frames (planar `[3, H, W]` `u8`).
#[derive(Debug, Clone)]
struct ImageSlot {
    stream: Stream,
    input: ImageInput,
    frames: Buffer<Vec<u8>>,
}

/// Turns pushed sensor messages into windows. Pure: no I/O, no clocks, no
/// threads. See the crate docs for the invariants.
#[derive(Debug, Clone)]
pub struct Assembler {
    spec: WindowSpec,
    spec_id: String,
    span: i64,
    /// In the order of `Stream::IMAGES` (= the window's input order).
    images: Vec<ImageSlot>,
    ft: Buffer<[f32; FT_DIM]>,
    gripper: Buffer<[f32; 3]>,
    joints: Buffer<[f32; 12]>,
    use_gripper: bool,
    watermark: Option<i64>,
    /// Per stream (indexed like [`Stream::ALL`]): the largest adjusted stamp
    /// the stream has delivered — accepted, non-finite or an undecodable
    /// frame: each shows the stream has got that far.
    progress: [Option<i64>; 8],
    counters: Counters,
}

impl Assembler {
    /// An assembler for a spec; the spec is validated first.
    pub fn new(spec: WindowSpec) -> Result<Assembler, SpecError> {
        spec.validate()?;
        let images = Stream::IMAGES
            .into_iter()
            .filter_map(|s| spec.image(s).map(|i| ImageSlot { stream: s, input: *i, frames: Buffer::default() }))
            .collect();
        // The reference's force and width rules read the gripper; the tactile rule reads tactile only.
        let use_gripper = spec.proprio
            || (spec.image(Stream::Tactile).is_some()
                && matches!(spec.reference.contact, ContactRule::Force | ContactRule::Width { .. }));
        Ok(Assembler {
            spec_id: spec.id(),
            span: spec.span_ns(),
            images,
            ft: Buffer::default(),
            gripper: Buffer::default(),
            joints: Buffer::default(),
            use_gripper,
            watermark: None,
            progress: [None; 8],
            counters: Counters::default(),
            spec,
        })
    }

    pub fn spec(&self) -> &WindowSpec {
        &self.spec
    }

    /// [`WindowSpec::id`] of the spec, as every window carries it.
    pub fn spec_id(&self) -> &str {
        &self.spec_id
    }

    /// Whether the spec uses messages of this stream.
    pub fn uses(&self, s: Stream) -> bool {
        match s {
            Stream::ForceTorque => self.spec.ft.is_some(),
            Stream::Joints => self.spec.proprio,
            Stream::Gripper => self.use_gripper,
            Stream::Events => false,
            image => self.images.iter().any(|i| i.stream == image),
        }
    }

    /// Offers a message; see [`Push`]. Never panics.
    pub fn push(&mut self, msg: &Message) -> Push {
        let stream = msg.stream();
        let p = self.admit(msg, stream);
        self.counters.count(stream, &p);
        p
    }

    fn admit(&mut self, msg: &Message, stream: Stream) -> Push {
        if !self.uses(stream) {
            return Push::Unused;
        }
        let h = *msg.header();
        let offset = self.spec.clock_offset_ns(stream);
        let Some(stamp) = h.stamp_ns.checked_add(offset) else {
            return Push::Undecodable(Undecodable::StampOverflow { stamp_ns: h.stamp_ns, offset_ns: offset });
        };
        if let Some(w) = self.watermark {
            if i128::from(stamp) < i128::from(w) - i128::from(self.spec.lateness_ns) {
                return Push::TooLate;
            }
        }
        let seq = h.seq;
        let p = match msg {
            Message::Tactile(f) | Message::Rgb(f) | Message::SideCam(f) | Message::TopCam(f) => {
                let Some(slot) = self.images.iter_mut().find(|i| i.stream == stream) else {
                    return Push::Unused;
                };
                let b = &mut slot.frames;
                if b.below_floor(stamp) {
                    return Push::TooLate;
                }
                if b.is_duplicate(stamp, seq) {
                    return Push::Duplicate;
                }
                match image::prepare(f, slot.input.width, slot.input.height) {
                    Ok(px) => {
                        b.insert(stamp, seq, px);
                        Push::Accepted
                    }
                    Err(e) => Push::Undecodable(e.into()),
                }
            }
            Message::ForceTorque(m) => {
                let v = [m.force[0], m.force[1], m.force[2], m.torque[0], m.torque[1], m.torque[2]];
                admit_values(&mut self.ft, stamp, seq, v)
            }
            Message::Gripper(m) => {
                admit_values(&mut self.gripper, stamp, seq, [m.width_m, m.force_n, m.command_force_n])
            }
            Message::Joints(m) => {
                let mut v = [0.0f32; 12];
                v[..6].copy_from_slice(&m.position);
                v[6..].copy_from_slice(&m.velocity);
                admit_values(&mut self.joints, stamp, seq, v)
            }
            Message::Event(_) => Push::Unused,
        };
        if p == Push::Accepted {
            self.watermark = Some(self.watermark.map_or(stamp, |w| w.max(stamp)));
        }
        if matches!(p, Push::Accepted | Push::NonFinite | Push::Undecodable(Undecodable::Image(_))) {
            let w = &mut self.progress[stream_index(stream)];
            *w = Some(w.map_or(stamp, |w| w.max(stamp)));
        }
        p
    }

    /// The largest adjusted stamp of an accepted sample, over all streams.
    pub fn watermark(&self) -> Option<i64> {
        self.watermark
    }

    /// How far a stream has got: the largest adjusted stamp it delivered
    /// (accepted, non-finite, or an undecodable frame), if any.
    pub fn stream_watermark(&self, s: Stream) -> Option<i64> {
        self.progress[stream_index(s)]
    }

    /// The streams the spec uses, in [`Stream::ALL`] order.
    pub fn used_streams(&self) -> impl Iterator<Item = Stream> + '_ {
        Stream::ALL.into_iter().filter(|s| self.uses(*s))
    }

    /// The last adjusted stamp at which a sample of `s` can still change the
    /// window ending at `end_ns`, given that the stream arrives in stamp
    /// order: once the stream has delivered a sample at or after it, no later
    /// sample of that stream can change the window. (`None`: the spec does
    /// not use the stream.)
    ///
    /// - nearest-sampled slots (image frames, F/T readings): the target of
    ///   the last slot of the last timestep — a sample after it is farther
    ///   from every target than the one already there (ties go to the
    ///   earlier stamp), and the timestep's mask is then known;
    /// - `tactile` and `gripper` (the pre-contact reference reads their whole
    ///   history up to the end), and `joints` (`proprio` takes the latest
    ///   sample of a timestep): the window's last nanosecond, `end_ns - 1`.
    pub fn final_point(&self, s: Stream, end_ns: i64) -> Option<i128> {
        let last = i128::from(end_ns) - 1;
        let ts = i128::from(self.spec.timestep_ns);
        let lo = i128::from(end_ns) - ts;
        let slots = match s {
            Stream::Events => return None,
            Stream::Tactile | Stream::Gripper | Stream::Joints => return self.uses(s).then_some(last),
            Stream::ForceTorque => self.spec.ft?.readings as usize,
            image => self.images.iter().find(|i| i.stream == image)?.input.frames as usize,
        };
        Some(target(lo, ts, slots.saturating_sub(1), slots.max(1)))
    }

    /// Whether the window ending at `end_ns` is final and can be emitted:
    ///
    /// - every stream the spec uses has got (its [`Assembler::stream_watermark`])
    ///   `skew_ns` past its [`Assembler::final_point`] for that window; with
    ///   streams arriving in stamp order (give or take `skew_ns`), nothing
    ///   still to come can change it; or
    /// - the deadline: some stream is `lateness_ns` past `end_ns` (sensor
    ///   time). Streams still short of their final point then — gone quiet,
    ///   dead, or lagging by more than the lateness bound — are not waited
    ///   for: the window holds what they delivered, and the rest is masked.
    ///
    /// Both judge sensor time only, never arrival order or a wall clock.
    pub fn ready(&self, end_ns: i64) -> bool {
        let lateness = i128::from(self.spec.lateness_ns);
        let Some(w) = self.watermark else { return false };
        if i128::from(w) >= i128::from(end_ns) + lateness {
            return true;
        }
        let skew = i128::from(self.spec.skew_ns);
        self.used_streams().all(|s| match (self.final_point(s, end_ns), self.stream_watermark(s)) {
            (Some(point), Some(got)) => i128::from(got) >= point + skew,
            _ => false,
        })
    }

    /// Drops samples that no window ending at or after `before_ns` needs:
    /// stamps before `before_ns - span` (gripper and tactile: before
    /// `before_ns - history_ns`). Later arrivals stamped there are
    /// [`Push::TooLate`]. Windows ending before `before_ns` are no longer
    /// guaranteed to be what they were.
    pub fn evict(&mut self, before_ns: i64) {
        let cut = |keep: i64| {
            (i128::from(before_ns) - i128::from(keep)).clamp(i128::from(i64::MIN), i128::from(i64::MAX)) as i64
        };
        let span_cut = cut(self.span);
        let history_cut = cut(self.spec.history_ns);
        for slot in &mut self.images {
            slot.frames.evict(if slot.stream == Stream::Tactile { history_cut } else { span_cut });
        }
        self.ft.evict(span_cut);
        self.joints.evict(span_cut);
        self.gripper.evict(history_cut);
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    pub(crate) fn counters_mut(&mut self) -> &mut Counters {
        &mut self.counters
    }

    /// Forgets every buffered sample and the watermark, as if new (the
    /// counters are kept): a clock restart (see [`crate::Streamer`]).
    pub fn reset(&mut self) {
        for slot in &mut self.images {
            slot.frames = Buffer::default();
        }
        self.ft = Buffer::default();
        self.gripper = Buffer::default();
        self.joints = Buffer::default();
        self.watermark = None;
        self.progress = [None; 8];
    }

    /// A message's adjusted stamp (its stamp plus the spec's clock offset
    /// for its stream); `None` when that overflows.
    pub fn adjusted_stamp(&self, msg: &Message) -> Option<i64> {
        msg.header().stamp_ns.checked_add(self.spec.clock_offset_ns(msg.stream()))
    }

    /// Samples currently buffered, over all streams (for memory accounting).
    pub fn buffered(&self) -> usize {
        self.images.iter().map(|i| i.frames.samples.len()).sum::<usize>()
            + self.ft.samples.len()
            + self.gripper.samples.len()
            + self.joints.samples.len()
    }

    /// Whether any accepted sample of a used stream is stamped in
    /// `[end_ns - span, end_ns)`.
    pub fn has_samples(&self, end_ns: i64) -> bool {
        let (lo, hi) = (i128::from(end_ns) - i128::from(self.span), i128::from(end_ns));
        self.images.iter().any(|i| i.frames.any_in(lo, hi))
            || self.ft.any_in(lo, hi)
            || self.joints.any_in(lo, hi)
            || (self.use_gripper && self.gripper.any_in(lo, hi))
    }

    /// The smallest stamp of an accepted sample `>= from_ns`, over used streams.
    pub fn next_stamp(&self, from_ns: i64) -> Option<i64> {
        let (lo, hi) = (i128::from(from_ns), i128::from(i64::MAX) + 1);
        let gripper = if self.use_gripper { self.gripper.first_in(lo, hi) } else { None };
        self.images
            .iter()
            .filter_map(|i| i.frames.first_in(lo, hi))
            .chain(self.ft.first_in(lo, hi))
            .chain(self.joints.first_in(lo, hi))
            .chain(gripper)
            .min()
    }

    /// The pre-contact reference for a window ending at `end_ns`, if any:
    /// the latest rising edge of the gripper force through
    /// `reference.contact_force_n` among gripper samples stamped in
    /// `[end - history_ns, end)` (an edge is a sample with force >= the
    /// threshold whose previous sample in that set has force < it), and the
    /// latest tactile frame stamped in `[end - history_ns, edge]`.
    /// `None` when the spec has no tactile input, or no edge or frame exists.
    pub fn reference(&self, end_ns: i64) -> Option<Reference> {
        let tactile = self.images.iter().find(|i| i.stream == Stream::Tactile)?;
        let hi = i128::from(end_ns);
        let lo = hi - i128::from(self.spec.history_ns);
        let edge = match self.spec.reference.contact {
            ContactRule::Force => {
                let c = self.spec.reference.contact_force_n;
                let mut it = self.gripper.range(lo, hi).rev();
                let mut cur = it.next()?;
                loop {
                    let prev = it.next()?;
                    if cur.1.value[1] >= c && prev.1.value[1] < c {
                        break *cur.0;
                    }
                    cur = prev;
                }
            }
            ContactRule::Width { closing_m } => {
                // Forward over the history: the widest width since the gripper last opened; contact when
                // the width falls `closing_m` below it; reopening to within half of that re-arms.
                let (mut open, mut closed, mut edge) = (f32::NEG_INFINITY, false, None);
                for (&stamp, e) in self.gripper.range(lo, hi) {
                    let w = e.value[0];
                    if closed {
                        if w > open - closing_m / 2.0 {
                            closed = false;
                            open = w;
                        }
                    } else {
                        open = open.max(w);
                        if open - w >= closing_m {
                            closed = true;
                            edge = Some(stamp);
                        }
                    }
                }
                edge?
            }
            ContactRule::Tactile { change } => {
                // Forward over the history's frames: contact at the first frame whose mean absolute
                // difference from the baseline (the first frame since the last release) reaches `change`;
                // the reference is the frame before it.
                let mut baseline: Option<&[u8]> = None;
                let (mut touching, mut prev, mut found) = (false, None, None);
                for (&stamp, e) in tactile.frames.range(lo, hi) {
                    let f = e.value.as_slice();
                    let b = *baseline.get_or_insert(f);
                    let d = mean_abs_diff(f, b);
                    let change = f64::from(change);
                    if touching {
                        if d < change / 2.0 {
                            touching = false;
                            baseline = Some(f);
                        }
                    } else if d >= change {
                        touching = true;
                        found = prev.map(|p| (stamp, p));
                    }
                    prev = Some(stamp);
                }
                let (edge_ns, frame_ns) = found?;
                return Some(Reference { edge_ns, frame_ns });
            }
        };
        let (&frame_ns, _) = tactile.frames.range(lo, i128::from(edge) + 1).next_back()?;
        Some(Reference { edge_ns: edge, frame_ns })
    }

    /// The window ending at `end_ns`: a pure function of the accepted samples
    /// stamped in `[end_ns - span, end_ns)` plus, for the tactile reference,
    /// the gripper and tactile samples in `[end_ns - history_ns, end_ns)`.
    /// [`Assembler::refs`] made concrete: the frames it names copied in,
    /// `ft` and `proprio` standardised when the spec says so.
    pub fn window(&self, end_ns: i64) -> Window {
        self.materialize(self.refs(end_ns))
    }

    /// Which samples the window ending at `end_ns` is made of, without
    /// copying a frame: per image slot the stamp of its frame, the tactile
    /// reference frame's stamp, and `ft` / `proprio` as raw values (before
    /// the spec's normalisation). The dataset builder stores this and the
    /// frames once; [`Assembler::window`] is `materialize(refs(end))`, so the
    /// two cannot disagree.
    pub fn refs(&self, end_ns: i64) -> WindowRefs {
        let spec = &self.spec;
        let t_count = spec.timesteps as usize;
        let ts = i128::from(spec.timestep_ns);
        let start = i128::from(end_ns) - i128::from(self.span);
        let step = |t: usize| start + t as i128 * ts;
        let reference = self.reference(end_ns);
        let mut images = Vec::with_capacity(self.images.len());
        for slot in &self.images {
            let f = slot.input.frames as usize;
            let mut slots = vec![None; t_count * f];
            let mut mask = vec![0u8; t_count];
            for (t, m) in mask.iter_mut().enumerate() {
                let (lo, hi) = (step(t), step(t) + ts);
                for j in 0..f {
                    let Some(stamp) = slot.frames.nearest_entry(lo, hi, target(lo, ts, j, f)).map(|(s, _)| s) else { break };
                    *m = 1;
                    slots[t * f + j] = Some(stamp);
                }
            }
            let subtract = match (&reference, slot.stream) {
                (Some(r), Stream::Tactile) if spec.reference.subtract => Some(r.frame_ns),
                _ => None,
            };
            images.push(ImageRefs { stream: slot.stream, slots, mask, reference_ns: subtract });
        }

        let ft = spec.ft.map(|ft| {
            let f = ft.readings as usize;
            let mut data = vec![0.0f32; t_count * f * FT_DIM];
            let mut mask = vec![0u8; t_count];
            for (t, m) in mask.iter_mut().enumerate() {
                let (lo, hi) = (step(t), step(t) + ts);
                for j in 0..f {
                    let Some(v) = self.ft.nearest(lo, hi, target(lo, ts, j, f)) else { break };
                    *m = 1;
                    data[(t * f + j) * FT_DIM..(t * f + j + 1) * FT_DIM].copy_from_slice(v);
                }
            }
            (data, mask)
        });

        let proprio = spec.proprio.then(|| {
            let mut data = vec![0.0f32; t_count * PROPRIO_DIM];
            let mut mask = vec![0u8; t_count];
            for (t, m) in mask.iter_mut().enumerate() {
                let (lo, hi) = (step(t), step(t) + ts);
                let (Some(j), Some(g)) = (self.joints.latest(lo, hi), self.gripper.latest(lo, hi)) else { continue };
                *m = 1;
                let dst = &mut data[t * PROPRIO_DIM..(t + 1) * PROPRIO_DIM];
                dst[..12].copy_from_slice(j);
                dst[12..].copy_from_slice(g);
            }
            (data, mask)
        });

        let (lo, hi) = (start, i128::from(end_ns));
        let mut dropped = self.images.iter().map(|i| i.frames.non_finite_in(lo, hi)).sum::<usize>()
            + self.ft.non_finite_in(lo, hi)
            + self.joints.non_finite_in(lo, hi);
        if self.use_gripper {
            dropped += self.gripper.non_finite_in(lo, hi);
        }
        WindowRefs {
            end_ns,
            images,
            ft,
            proprio,
            reference,
            dropped_non_finite: u32::try_from(dropped).unwrap_or(u32::MAX),
        }
    }

    /// The prepared frame (planar `[3, H, W]` `u8` at the spec's size) of an
    /// image stream at an adjusted stamp, while it is buffered.
    pub fn frame(&self, stream: Stream, stamp_ns: i64) -> Option<&[u8]> {
        let slot = self.images.iter().find(|i| i.stream == stream)?;
        slot.frames.samples.get(&stamp_ns).map(|e| e.value.as_slice())
    }

    /// The window `refs` describes, from the frames buffered now (`refs` must
    /// come from this assembler's [`Assembler::refs`] with nothing evicted
    /// since; a frame no longer buffered leaves its slot zero). Takes `refs`
    /// so that its masks and numeric inputs move into the window uncopied.
    pub fn materialize(&self, refs: WindowRefs) -> Window {
        let spec = &self.spec;
        let mut inputs = Vec::with_capacity(refs.images.len() + 2);
        let reference_found = refs.reference.is_some();
        for (slot, r) in self.images.iter().zip(refs.images) {
            let ImageInput { frames, width, height } = slot.input;
            let plane = 3 * width as usize * height as usize;
            let mut data = vec![0u8; r.slots.len() * plane];
            for (i, stamp) in r.slots.iter().enumerate() {
                if let Some(px) = stamp.and_then(|s| slot.frames.samples.get(&s)) {
                    data[i * plane..(i + 1) * plane].copy_from_slice(&px.value);
                }
            }
            // The raw reference travels with the window; the model's
            // preparation subtracts it (`WindowInput::values`).
            let reference = r.reference_ns.and_then(|s| slot.frames.samples.get(&s)).map(|e| e.value.clone());
            inputs.push(WindowInput {
                name: slot.stream.name().to_string(),
                shape: vec![spec.timesteps, 3 * frames, height, width],
                data: Tensor::U8(data),
                mask: r.mask,
                reference,
            });
        }
        if let (Some(ft), Some((mut data, mask))) = (spec.ft, refs.ft) {
            if let Some(n) = &spec.normalization {
                standardize(&mut data, &mask, &n.ft_mean, &n.ft_std);
            }
            inputs.push(WindowInput {
                name: FT_INPUT.to_string(),
                shape: vec![spec.timesteps, ft.readings, FT_DIM as u32],
                data: Tensor::F32(data),
                mask,
                reference: None,
            });
        }
        if let Some((mut data, mask)) = refs.proprio {
            if let Some(n) = &spec.normalization {
                standardize(&mut data, &mask, &n.proprio_mean, &n.proprio_std);
            }
            inputs.push(WindowInput {
                name: PROPRIO_INPUT.to_string(),
                shape: vec![spec.timesteps, PROPRIO_DIM as u32],
                data: Tensor::F32(data),
                mask,
                reference: None,
            });
        }
        Window {
            end_ns: refs.end_ns,
            spec_id: self.spec_id.clone(),
            inputs,
            reference_found,
            dropped_non_finite: refs.dropped_non_finite,
        }
    }
}

/// What a window is made of, by reference ([`Assembler::refs`]).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowRefs {
    pub end_ns: i64,
    /// Per image input, in the window's input order.
    pub images: Vec<ImageRefs>,
    /// `ft` `[T, readings, 6]` raw (before normalisation; masked timesteps 0) and its mask `[T]`.
    pub ft: Option<(Vec<f32>, Vec<u8>)>,
    /// `proprio` `[T, 15]` raw and its mask.
    pub proprio: Option<(Vec<f32>, Vec<u8>)>,
    /// The pre-contact reference found for this window (with a tactile input).
    pub reference: Option<Reference>,
    pub dropped_non_finite: u32,
}

/// An image input's frames, by adjusted stamp.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageRefs {
    pub stream: Stream,
    /// `[T * frames]`: the stamp of the frame in each slot (timestep-major), `None` where the timestep is
    /// masked (a timestep has all its slots or none).
    pub slots: Vec<Option<i64>>,
    pub mask: Vec<u8>,
    /// The frame subtracted from this input's frames at present timesteps (tactile with `subtract`).
    pub reference_ns: Option<i64>,
}

/// `(v - mean) / std` per channel over the unmasked timesteps of `[T, …, N]` values, in f32 — the
/// arithmetic every reader of raw values (the dataset loader) repeats.
fn standardize<const N: usize>(data: &mut [f32], mask: &[u8], mean: &[f32; N], std: &[f32; N]) {
    let per_t = data.len() / mask.len().max(1);
    for (t, chunk) in data.chunks_mut(per_t.max(1)).enumerate() {
        if mask.get(t).copied().unwrap_or(0) == 0 {
            continue;
        }
        for (k, d) in chunk.iter_mut().enumerate() {
            *d = (*d - mean[k % N]) / std[k % N];
        }
    }
}

/// Target time of slot `j` of `f` in the timestep starting at `lo`:
/// `lo + floor((2j+1) * ts / (2f))`, strictly inside `[lo, lo + ts)`.
fn target(lo: i128, ts: i128, j: usize, f: usize) -> i128 {
    lo + ((2 * j as i128 + 1) * ts).div_euclid(2 * f as i128)
}

fn admit_values<const N: usize>(b: &mut Buffer<[f32; N]>, stamp: i64, seq: u64, v: [f32; N]) -> Push {
    if b.below_floor(stamp) {
        return Push::TooLate;
    }
    if b.is_duplicate(stamp, seq) {
        return Push::Duplicate;
    }
    if v.iter().any(|x| !x.is_finite()) {
        b.non_finite.insert((stamp, seq));
        return Push::NonFinite;
    }
    b.insert(stamp, seq, v);
    Push::Accepted
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_abs_diff_is_exact_and_does_not_overflow() {
        assert_eq!(mean_abs_diff(&[0, 255, 10, 10], &[255, 255, 0, 20]), (255.0 + 0.0 + 10.0 + 10.0) / (255.0 * 4.0));
        assert_eq!(mean_abs_diff(&[], &[]), 0.0);
        assert_eq!(mean_abs_diff(&[1, 2], &[1]), 0.0, "frames of different sizes are never compared");
        // More than 2^24 pixels at full difference: the chunked sum must not wrap.
        let n = (1 << 24) + 3;
        assert_eq!(mean_abs_diff(&vec![255u8; n], &vec![0u8; n]), 1.0);
        // 16×16 frames: Σ|a − b| = 1306 is the least sum at or above the onset spec's 0.02, 1305 the largest below.
        let a = [0u8; 256];
        let mut b = [0u8; 256];
        b[..5].fill(255);
        b[5] = 31; // 5 × 255 + 31 = 1306
        assert!(mean_abs_diff(&a, &b) >= f64::from(0.02f32));
        b[5] -= 1;
        assert!(mean_abs_diff(&a, &b) < f64::from(0.02f32));
    }

    #[test]
    fn targets_are_slot_centres_inside_the_timestep() {
        assert_eq!(target(0, 1000, 0, 1), 500);
        assert_eq!(target(0, 1000, 0, 4), 125);
        assert_eq!(target(0, 1000, 3, 4), 875);
        assert_eq!(target(-1000, 3, 2, 3), -1000 + 2); // floor(5*3/6) = 2
        for f in 1..50 {
            for j in 0..f {
                let t = target(7, 10, j, f);
                assert!((7..17).contains(&t));
            }
        }
    }

    #[test]
    fn bounds_handle_the_i64_edges() {
        assert_eq!(bounds(5, 5), None);
        assert_eq!(bounds(6, 5), None);
        assert_eq!(bounds(i128::from(i64::MIN) - 10, i128::from(i64::MIN)), None);
        assert_eq!(bounds(0, i128::from(i64::MAX) + 10), Some((Bound::Included(0), Bound::Included(i64::MAX))));
        assert_eq!(bounds(-3, 4), Some((Bound::Included(-3), Bound::Excluded(4))));
    }

    #[test]
    fn nearest_prefers_the_earlier_stamp_on_ties() {
        let mut b: Buffer<u8> = Buffer::default();
        b.insert(10, 0, 1);
        b.insert(20, 1, 2);
        assert_eq!(b.nearest(0, 100, 15), Some(&1));
        assert_eq!(b.nearest(0, 100, 16), Some(&2));
        assert_eq!(b.nearest(0, 100, 14), Some(&1));
        assert_eq!(b.nearest(11, 100, 14), Some(&2));
        assert_eq!(b.nearest(11, 20, 14), None);
        assert_eq!(b.nearest(0, 100, 20), Some(&2));
        assert_eq!(b.latest(0, 20), Some(&1));
    }
}
