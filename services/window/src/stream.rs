//! The hop grid and the streaming driver shared by the live service and the
//! offline builder.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use temu_schemas::window::{SpecError, Window, WindowSpec};
use temu_schemas::{Message, Stream};

use crate::core::{Assembler, Push};

/// Window ends on the hop grid `k * hop_ns` (sensor clock) in `[from_ns,
/// to_ns]`, ascending. Empty when `hop_ns <= 0` or `from_ns > to_ns`; stops
/// before overflowing i64.
pub fn hop_ends(from_ns: i64, to_ns: i64, hop_ns: i64) -> HopEnds {
    let next = if hop_ns > 0 { grid_ceil(from_ns, hop_ns).filter(|&e| e <= to_ns) } else { None };
    HopEnds { next, to: to_ns, hop: hop_ns }
}

/// The smallest `k * hop_ns >= t`, if it fits in i64 (`hop_ns > 0`).
pub fn grid_ceil(t: i64, hop_ns: i64) -> Option<i64> {
    if hop_ns <= 0 {
        return None;
    }
    let k = t.div_euclid(hop_ns) + i64::from(t.rem_euclid(hop_ns) != 0);
    k.checked_mul(hop_ns)
}

/// Iterator of [`hop_ends`].
#[derive(Debug, Clone)]
pub struct HopEnds {
    next: Option<i64>,
    to: i64,
    hop: i64,
}

impl Iterator for HopEnds {
    type Item = i64;

    fn next(&mut self) -> Option<i64> {
        let e = self.next?;
        self.next = e.checked_add(self.hop).filter(|&n| n <= self.to);
        Some(e)
    }
}

/// Where windows end with [`Ends::Frames`](temu_schemas::window::Ends::Frames): each frame of that
/// stream the assembler accepted, stamped at least `hop_ns` after the last one taken, ends a window at its
/// stamp + 1 (end-inclusive). One rule for the live [`Streamer`] and the offline dataset builder, so both
/// find the same frames. Off (never an end) for grid specs.
#[derive(Debug, Clone)]
pub struct FrameEnds {
    stream: Option<Stream>,
    hop_ns: i64,
    last: Option<i64>,
}

impl FrameEnds {
    pub fn new(spec: &WindowSpec) -> FrameEnds {
        FrameEnds { stream: spec.ends.frame_stream(), hop_ns: spec.hop_ns, last: None }
    }

    /// Never an end (a grid spec, or the builder without sliding windows).
    pub fn off() -> FrameEnds {
        FrameEnds { stream: None, hop_ns: 1, last: None }
    }

    pub fn is_on(&self) -> bool {
        self.stream.is_some()
    }

    /// The end `msg` starts, given the assembler's verdict on it, if any. A frame behind the last end (out
    /// of order within the skew) or closer to it than the hop ends none.
    pub fn offer(&mut self, asm: &Assembler, msg: &Message, verdict: &Push) -> Option<i64> {
        if *verdict != Push::Accepted || Some(msg.stream()) != self.stream {
            return None;
        }
        let end = asm.adjusted_stamp(msg)?.checked_add(1)?;
        if self.last.is_some_and(|l| i128::from(end) - i128::from(l) < i128::from(self.hop_ns)) {
            return None;
        }
        self.last = Some(end);
        Some(end)
    }

    /// The earliest end a later frame can start (a hop after the last), once one was taken.
    pub fn next_possible(&self) -> Option<i64> {
        self.last.map(|l| l.saturating_add(self.hop_ns))
    }

    pub fn reset(&mut self) {
        self.last = None;
    }
}

/// How a [`Streamer`] treats a robot's clock: what is implausibly far ahead,
/// and how many refused samples make a clock jump (a stream restart).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockPolicy {
    /// A sample stamped more than this ahead of the watermark (sensor time,
    /// ms) is refused ([`Push::Ahead`]) instead of moving it.
    pub max_ahead_ms: u64,
    /// This many consecutive refused samples — all too late, or all ahead —
    /// from at least two streams, stamped within one window span of each
    /// other, with no sample accepted in between, are a clock jump: the
    /// robot's state is reset onto the new clock.
    pub confirm: u32,
}

impl Default for ClockPolicy {
    /// 30 s ahead (the seeds' reference history: a gap that long leaves no
    /// window and no reference spanning it anyway); 8 samples (at the
    /// simulator's rates, under 30 ms of a restarted stream).
    fn default() -> Self {
        ClockPolicy { max_ahead_ms: 30_000, confirm: 8 }
    }
}

impl ClockPolicy {
    pub fn validate(&self) -> Result<(), String> {
        if self.confirm < 2 {
            return Err(format!("`clock.confirm` must be at least 2 (samples from two streams), got {}", self.confirm));
        }
        if self.max_ahead_ms == 0 || self.max_ahead_ms > 365 * 86_400_000 {
            return Err(format!("`clock.max_ahead_ms` must be in 1..=31536000000, got {}", self.max_ahead_ms));
        }
        Ok(())
    }
}

/// Which way a robot's clock jumped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Jump {
    /// Stamps went back by more than the lateness bound (a restarted stream,
    /// a replayed bag, a clock set back).
    Backward,
    /// Stamps went forward by more than `max_ahead_ms` and stayed there.
    Forward,
}

/// What the clock rules of a [`Streamer`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ClockCounters {
    /// Resets onto a clock that went back.
    pub backward_resets: u64,
    /// Resets onto a clock that went forward.
    pub forward_resets: u64,
    /// Refused samples re-offered to the reset state (counted again there).
    pub replayed: u64,
}

/// The streaming policy on top of an [`Assembler`], so that the live service
/// and an offline replay emit the same windows for the same samples:
///
/// - ends lie on the hop grid; the first is the first grid point after the
///   first accepted sample;
/// - a window is emitted once it is final ([`Assembler::ready`]), in end order,
///   and each end at most once; after emitting, samples no later window needs
///   are evicted;
/// - ends whose window holds no accepted sample are skipped (a silent stretch
///   or a clock jump emits nothing rather than a flood of empty windows).
///
/// With frame ends ([`Ends::Frames`](temu_schemas::window::Ends::Frames), the
/// slip-onset model's windows) the grid is replaced by the frames: each
/// accepted frame of that stream stamped at least `hop_ns` after the last one
/// taken ends a window at its stamp + 1, emitted in order once final — on
/// the frame's own arrival when the other streams are already past their
/// final points, else on the arrival that takes the last of them there.
///
/// # Clock rules ([`ClockPolicy`])
///
/// A robot's clock can restart (its driver or `temu ingest` restarted, a bag
/// replayed again) or a single sample can carry a wild stamp. Without rules,
/// one sample an hour ahead would make everything after it too late, and a
/// restarted stream would be too late forever.
///
/// - A sample stamped more than `max_ahead_ms` past the watermark is
///   [`Push::Ahead`]: refused and counted; the watermark does not move.
/// - `confirm` consecutive refused samples in the same direction (too late,
///   or ahead), from at least two streams (or `4 × confirm` of one, when it
///   is the only one left alive), within one span of each other,
///   with no accepted sample in between, are a **clock jump**. Then the
///   windows the old clock can still make are emitted (as [`Streamer::flush`]
///   would; unless the old clock had fewer than `confirm` accepted samples —
///   a lone wild first sample), the assembler is [`Assembler::reset`], the
///   hop grid restarts, and the refused samples are offered again, in arrival
///   order, to the fresh state. Nothing of the new clock is lost.
///
/// A too-late sample counts toward a backward jump only when it is stamped
/// before what its own stream had already delivered (the stream went back on
/// itself, as every stream of a restarted robot does). A stream that lags the
/// others but keeps its own order — a camera behind the F/T, its frames
/// delivered in a burst after the faster streams' samples, at start-up or
/// under load — is only ever too late, and accepted samples break a streak.
/// Input in stamp order within the lateness bound — everything the offline
/// builder reads — never triggers either rule, so the equivalence with
/// [`Assembler`] holds unchanged.
#[derive(Debug, Clone)]
pub struct Streamer {
    asm: Assembler,
    /// Grid ends: the next end on the grid. Frame ends: unused (`pending`).
    next_end: Option<i64>,
    /// [`Ends::Frames`](temu_schemas::window::Ends::Frames): which frames end windows.
    frames: FrameEnds,
    /// Frame ends not yet emitted, ascending.
    pending: VecDeque<i64>,
    /// The grid ran past i64; nothing more is emitted.
    exhausted: bool,
    clock: ClockPolicy,
    /// Refused samples of a possible jump: (message, adjusted stamp).
    candidates: Vec<(Message, i64)>,
    candidate_jump: Option<Jump>,
    /// Accepted samples since the last reset.
    accepted_since_reset: u64,
    /// The end of the last window emitted since the last reset.
    emitted_end: Option<i64>,
    clock_counters: ClockCounters,
    last_jump: Option<Jump>,
}

impl Streamer {
    pub fn new(spec: WindowSpec) -> Result<Streamer, SpecError> {
        Streamer::with_clock(spec, ClockPolicy::default())
    }

    /// A streamer with its own clock rules (`clock` is assumed valid: see
    /// [`ClockPolicy::validate`]).
    pub fn with_clock(spec: WindowSpec, clock: ClockPolicy) -> Result<Streamer, SpecError> {
        let frames = FrameEnds::new(&spec);
        Ok(Streamer {
            asm: Assembler::new(spec)?,
            next_end: None,
            frames,
            pending: VecDeque::new(),
            exhausted: false,
            clock,
            candidates: Vec::new(),
            candidate_jump: None,
            accepted_since_reset: 0,
            emitted_end: None,
            clock_counters: ClockCounters::default(),
            last_jump: None,
        })
    }

    pub fn assembler(&self) -> &Assembler {
        &self.asm
    }

    /// The end of the next window to be emitted, once known.
    pub fn next_end(&self) -> Option<i64> {
        if self.frames.is_on() {
            self.pending.front().copied()
        } else {
            self.next_end
        }
    }

    pub fn clock_counters(&self) -> &ClockCounters {
        &self.clock_counters
    }

    /// The jump the last [`Streamer::push`] reset onto, if it did.
    pub fn jumped(&self) -> Option<Jump> {
        self.last_jump
    }

    /// Offers a message; appends every window that became final to `out`.
    pub fn push(&mut self, msg: &Message, out: &mut Vec<Window>) -> Push {
        self.last_jump = None;
        let stream = msg.stream();
        if self.asm.uses(stream) {
            if let (Some(w), Some(s)) = (self.asm.watermark(), self.asm.adjusted_stamp(msg)) {
                if i128::from(s) > i128::from(w) + i128::from(self.clock.max_ahead_ms) * 1_000_000 {
                    self.asm.counters_mut().count(stream, &Push::Ahead);
                    return self.refused(msg, s, Jump::Forward, Push::Ahead, out);
                }
            }
        }
        let own = self.asm.stream_watermark(stream);
        let p = self.offer(msg, out);
        if p == Push::TooLate {
            if let Some(s) = self.asm.adjusted_stamp(msg) {
                // Only a stream that went back on itself can be restarting. One that lags the others but keeps
                // its own order (frames delivered in a burst after the faster streams, at start-up or under
                // load) is late, not a new clock.
                if own.is_some_and(|o| s < o) {
                    return self.refused(msg, s, Jump::Backward, p, out);
                }
            }
        }
        p
    }

    /// The assembler's verdict and the hop grid, without the clock rules.
    fn offer(&mut self, msg: &Message, out: &mut Vec<Window>) -> Push {
        let p = self.asm.push(msg);
        if matches!(p, Push::NonFinite | Push::Undecodable(_)) {
            // The stream got this far: a window waiting on it may be final now.
            self.drain(out, false);
        }
        if p == Push::Accepted {
            // Could it have changed the last window out? Only up to its stream's final point there (a later
            // sample of an in-order stream never could).
            if let (Some(e), Some(s)) = (self.emitted_end, self.asm.adjusted_stamp(msg)) {
                if self.asm.final_point(msg.stream(), e).is_some_and(|p| i128::from(s) <= p) {
                    self.asm.counters_mut().count_after_emit(msg.stream());
                }
            }
            self.candidates.clear();
            self.candidate_jump = None;
            self.accepted_since_reset += 1;
            if self.frames.is_on() {
                self.pending.extend(self.frames.offer(&self.asm, msg, &p));
            } else if self.next_end.is_none() && !self.exhausted {
                // The first accepted sample set the watermark to its stamp.
                self.next_end = self
                    .asm
                    .watermark()
                    .and_then(|w| w.checked_add(1))
                    .and_then(|t| grid_ceil(t, self.asm.spec().hop_ns));
                self.exhausted = self.next_end.is_none();
            }
            self.drain(out, false);
        }
        p
    }

    /// A sample refused as too late or ahead: one more for the streak, and
    /// the reset once the streak confirms a jump.
    fn refused(&mut self, msg: &Message, stamp: i64, jump: Jump, verdict: Push, out: &mut Vec<Window>) -> Push {
        let span = i128::from(self.asm.spec().span_ns());
        let coherent = self.candidates.iter().all(|(_, s)| (i128::from(*s) - i128::from(stamp)).abs() <= span);
        if self.candidate_jump != Some(jump) || !coherent {
            self.candidates.clear();
            self.candidate_jump = Some(jump);
        }
        self.candidates.push((msg.clone(), stamp));
        let mut streams: Vec<Stream> = self.candidates.iter().map(|(m, _)| m.stream()).collect();
        streams.sort_by_key(|s| s.tag());
        streams.dedup();
        let n = self.candidates.len();
        let confirm = self.clock.confirm as usize;
        if n < confirm || (streams.len() < 2 && n < 4 * confirm) {
            return verdict;
        }
        // A jump: what the old clock can still give, then a fresh state for the new one.
        if self.accepted_since_reset >= u64::from(self.clock.confirm) {
            self.drain(out, true);
        }
        let replay = std::mem::take(&mut self.candidates);
        self.candidate_jump = None;
        self.asm.reset();
        self.next_end = None;
        self.pending.clear();
        self.frames.reset();
        self.exhausted = false;
        self.accepted_since_reset = 0;
        self.emitted_end = None;
        match jump {
            Jump::Backward => self.clock_counters.backward_resets += 1,
            Jump::Forward => self.clock_counters.forward_resets += 1,
        }
        self.clock_counters.replayed += replay.len() as u64;
        let mut last = verdict;
        for (m, _) in &replay {
            last = self.offer(m, out);
        }
        self.last_jump = Some(jump);
        last
    }

    /// End of input: appends the remaining non-empty windows, final or not,
    /// up to the last one that can hold the newest sample.
    pub fn flush(&mut self, out: &mut Vec<Window>) {
        self.drain(out, true);
    }

    fn drain(&mut self, out: &mut Vec<Window>, flushing: bool) {
        if self.frames.is_on() {
            return self.drain_frames(out, flushing);
        }
        let hop = self.asm.spec().hop_ns;
        let span = self.asm.spec().span_ns();
        let start = self.next_end;
        while let Some(e) = self.next_end {
            if flushing {
                let Some(w) = self.asm.watermark() else { break };
                if i128::from(e) - i128::from(span) > i128::from(w) {
                    break;
                }
            } else if !self.asm.ready(e) {
                break;
            }
            let next = if self.asm.has_samples(e) {
                out.push(self.asm.window(e));
                self.emitted_end = Some(e);
                e.checked_add(hop)
            } else {
                match self.asm.next_stamp(e) {
                    // s >= e: the first grid end after s is the first window
                    // that can hold it.
                    Some(s) => s.checked_add(1).and_then(|t| grid_ceil(t, hop)).map(|g| g.max(e.saturating_add(hop))),
                    None => {
                        // Only when flushing: no sample at or after e at all.
                        break;
                    }
                }
            };
            self.next_end = next;
            if next.is_none() {
                self.exhausted = true;
            }
        }
        if let Some(e) = self.next_end {
            if self.next_end != start {
                self.asm.evict(e);
            }
        }
    }
}

impl Streamer {
    /// [`Ends::Frames`](temu_schemas::window::Ends::Frames): each pending frame end, in order, once final (or
    /// when flushing). A frame end's window always holds its frame.
    fn drain_frames(&mut self, out: &mut Vec<Window>, flushing: bool) {
        let mut emitted = false;
        while let Some(&e) = self.pending.front() {
            if !flushing && !self.asm.ready(e) {
                break;
            }
            out.push(self.asm.window(e));
            self.emitted_end = Some(e);
            self.pending.pop_front();
            emitted = true;
        }
        if emitted {
            // The earliest end still to come: the oldest pending one, else the next frame's.
            if let Some(n) = self.pending.front().copied().or(self.frames.next_possible()) {
                self.asm.evict(n);
            }
        }
    }
}

/// Offline: the windows of a set of messages at the given ends (every message
/// pushed first, in the given order). Benchmark entry point, and the
/// reference the live path is tested against.
pub fn windows_at(
    spec: WindowSpec,
    messages: &[Message],
    ends: impl IntoIterator<Item = i64>,
) -> Result<Vec<Window>, SpecError> {
    let mut asm = Assembler::new(spec)?;
    for m in messages {
        asm.push(m);
    }
    Ok(ends.into_iter().map(|e| asm.window(e)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hop_ends_lie_on_the_grid() {
        assert_eq!(hop_ends(0, 1000, 250).collect::<Vec<_>>(), vec![0, 250, 500, 750, 1000]);
        assert_eq!(hop_ends(1, 999, 250).collect::<Vec<_>>(), vec![250, 500, 750]);
        assert_eq!(hop_ends(-600, -100, 250).collect::<Vec<_>>(), vec![-500, -250]);
        assert_eq!(hop_ends(5, 4, 1).count(), 0);
        assert_eq!(hop_ends(0, 10, 0).count(), 0);
        assert_eq!(hop_ends(0, 10, -3).count(), 0);
        assert_eq!(hop_ends(i64::MAX - 5, i64::MAX, 2).count(), 3);
        assert_eq!(hop_ends(i64::MIN, i64::MIN + 4, 2).collect::<Vec<_>>(), vec![i64::MIN, i64::MIN + 2, i64::MIN + 4]);
        assert_eq!(hop_ends(i64::MAX, i64::MAX, 7).count(), usize::from(i64::MAX % 7 == 0));
    }

    #[test]
    fn grid_ceil_rounds_up() {
        assert_eq!(grid_ceil(0, 10), Some(0));
        assert_eq!(grid_ceil(1, 10), Some(10));
        assert_eq!(grid_ceil(-1, 10), Some(0));
        assert_eq!(grid_ceil(-10, 10), Some(-10));
        assert_eq!(grid_ceil(-11, 10), Some(-10));
        assert_eq!(grid_ceil(i64::MAX, 10), None);
    }
}
