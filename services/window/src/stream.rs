//! The hop grid and the streaming driver shared by the live service and the
//! offline builder.

use temu_schemas::window::{SpecError, Window, WindowSpec};
use temu_schemas::Message;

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
#[derive(Debug, Clone)]
pub struct Streamer {
    asm: Assembler,
    next_end: Option<i64>,
    /// The grid ran past i64; nothing more is emitted.
    exhausted: bool,
}

impl Streamer {
    pub fn new(spec: WindowSpec) -> Result<Streamer, SpecError> {
        Ok(Streamer { asm: Assembler::new(spec)?, next_end: None, exhausted: false })
    }

    pub fn assembler(&self) -> &Assembler {
        &self.asm
    }

    /// The end of the next window to be emitted, once known.
    pub fn next_end(&self) -> Option<i64> {
        self.next_end
    }

    /// Offers a message; appends every window that became final to `out`.
    pub fn push(&mut self, msg: &Message, out: &mut Vec<Window>) -> Push {
        let p = self.asm.push(msg);
        if p == Push::Accepted {
            if self.next_end.is_none() && !self.exhausted {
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

    /// End of input: appends the remaining non-empty windows, final or not,
    /// up to the last one that can hold the newest sample.
    pub fn flush(&mut self, out: &mut Vec<Window>) {
        self.drain(out, true);
    }

    fn drain(&mut self, out: &mut Vec<Window>, flushing: bool) {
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
